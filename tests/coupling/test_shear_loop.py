"""coupling.jobs.run.ShearLoop: the one shear loop of run_scene and benchmarks/paper_case.py.

Its deadline (no step starts after it), the guard before a hook that may run long (no
screening is started when its PD batch would not fit in the time left), the observer
callbacks, and run_scene's ``wall_limit_s`` (stop with a row, a snapshot and a checkpoint;
``resume=True`` goes on to exactly the uninterrupted run's final state), on the 27-sphere
CPU scene of tests/coupling/test_checkpoint.py.
"""

from __future__ import annotations

import json
import time
import types

import h5py
import numpy as np
import pytest

import coupling.jobs.run as R
from coupling.jobs.checkpoint import load_state
from coupling.io.records import RecordsWriter, read_series, read_snapshot
from coupling.jobs.run import ShearLoop, ShearObserver, TriaxialRun, run_scene
from coupling.sim.simulation import Simulation
from coupling.sim.scene import scene_from_dict
from coupling.triaxial.specimen import load_specimen
from coupling.triaxial.protocol import ShearProtocol
from test_checkpoint import tiny_scene_dict, tiny_specimen, tiny_toml


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return tiny_specimen(tmp_path_factory.mktemp("sp") / "sp.h5")


def _run(spec, out_dir, hooks, **scene_kw):
    scene = scene_from_dict(tiny_scene_dict(spec, **scene_kw))
    records = RecordsWriter(out_dir / "run.h5", mode="w", scene_dict={"name": scene.name})
    sim = Simulation.from_specimen(scene, load_specimen(scene.specimen.file), device="cpu")
    return TriaxialRun(scene=scene, sim=sim, protocol=ShearProtocol(scene, sim), records=records, hooks=hooks)


class Screening:
    """Stands for the breakage hook: may run long, reports its PD work as ``candidates``.
    Its first call takes half the time left to the deadline (``run.deadline``), so a second
    one (1.5 x as long by the guard's rule) cannot fit, though the deadline is still far."""

    every_steps = 10
    may_run_long = True
    call_name = "screening"

    def __init__(self, candidates=1):
        self.calls = []
        self.candidates = candidates

    def __call__(self, run):
        self.calls.append(run.step)
        if len(self.calls) == 1 and run.deadline is not None:
            time.sleep(0.5 * (run.deadline - time.perf_counter()))
        return {"candidates": self.candidates, "broken": 0, "children": 0}


class Log(ShearObserver):
    def __init__(self):
        self.events = []

    def stepped(self, loop, step_s):
        assert step_s > 0
        self.events.append(("step", loop.steps))

    def hook_started(self, loop, hook):
        self.events.append(("start", loop.run.step))

    def hook_done(self, loop, hook, info, wall_s):
        self.events.append(("done", loop.run.step, info["candidates"], wall_s))

    def step_done(self, loop):
        self.events.append(("end", loop.steps))


def _warm(run):
    """Two steps first, so that the deadline runs do not time the first kernel launches."""
    assert ShearLoop(run, hooks=[], max_steps=2).shear() == "max_steps"


def test_guard_does_not_start_a_screening_that_would_not_fit(spec, tmp_path):
    run = _run(spec, tmp_path, [])
    _warm(run)
    hook = Screening()
    log = Log()
    loop = ShearLoop(run, hooks=[hook], deadline=time.perf_counter() + 3.0, observer=log)
    reason = loop.shear()
    left = loop.deadline - time.perf_counter()
    # called at shear step 10; the next one (step 20) would need 1.5 x the first's ~1.5 s
    assert hook.calls == [10]
    assert reason.startswith("before the screening at step 20 (last PD screening took 1."), reason
    assert reason == loop.stopped and loop.stopped_early
    assert left > 0.5  # stopped by the guard, well before the deadline itself
    assert run.sim.step_index == 19 and loop.steps == 17 and loop.held_steps == 0
    wall = [e for e in log.events if e[0] == "done"][0][3]
    assert loop.long_call_s == {id(hook): wall} and wall >= 1.0
    assert loop.wall_s >= loop.step_s + wall
    # the callbacks, in loop order
    assert log.events[:2] == [("step", 1), ("end", 1)]
    i = log.events.index(("step", 8))  # shear step 10 is this loop's 8th step
    assert log.events[i + 1] == ("start", 10) and log.events[i + 2][:3] == ("done", 10, 1)
    assert log.events[i + 3] == ("end", 8) and log.events[-1] == ("end", 17)
    loop.finish()  # a row at step 19, the final snapshot (no checkpoint given: none written)
    assert run.records.series_rows() == 2 and read_snapshot(tmp_path / "run.h5")["attrs"]["step"] == 19
    run.records.close()


def test_guard_uses_the_first_estimate_and_ignores_calls_without_pd_work(spec, tmp_path):
    run = _run(spec, tmp_path, [])
    _warm(run)
    # no PD work in the first call: its time is no basis; the first estimate still holds
    hook = Screening(candidates=0)
    loop = ShearLoop(run, hooks=[hook], deadline=time.perf_counter() + 3.0, first_pd_estimate=2.0)
    reason = loop.shear()
    assert hook.calls == [10] and loop.long_call_s == {}
    assert reason.startswith("before the screening at step 20 (first PD batch estimated at 2 s, 1."), reason
    # an estimate above the time left: not even the first screening starts
    hook2 = Screening()
    loop = ShearLoop(run, hooks=[hook2], deadline=time.perf_counter() + 30.0, first_pd_estimate=60.0)
    assert loop.shear().startswith(f"before the screening at step {run.step + 1} (first PD batch estimated at 60 s")
    assert hook2.calls == [] and loop.steps == 0
    run.records.close()


def test_no_guard_for_hooks_that_do_not_run_long_and_the_deadline_itself(spec, tmp_path):
    run = _run(spec, tmp_path, [], target_strain=0.5)  # far: the deadline comes first
    _warm(run)
    hook = Screening()
    hook.may_run_long = False  # the same hook, not declared long: called until the deadline
    loop = ShearLoop(run, hooks=[hook], deadline=time.perf_counter() + 2.0)
    assert loop.shear() == "budget"
    assert time.perf_counter() >= loop.deadline and hook.calls[:2] == [10, 20] and loop.long_call_s == {}
    run.records.close()


def test_without_deadline_the_loop_runs_to_the_target_strain(spec, tmp_path):
    run = _run(spec, tmp_path, [], target_strain=0.005)
    hook = Screening()
    loop = ShearLoop(run, hooks=[hook])
    assert loop.shear() == "target_strain" and not loop.stopped_early and run.deadline is None
    assert hook.calls == list(range(10, run.step + 1, 10)) and len(hook.calls) >= 2
    assert run.records.series_rows() == run.step // 10
    run.records.close()


class JumpAt:
    """At shear step ``at``, moves coupling.jobs.run's clock past any deadline (a job time limit
    reached in the middle of a run, at a step known in advance)."""

    every_steps = 1

    def __init__(self, at, jump):
        self.at, self.jump = at, jump

    def __call__(self, run):
        if run.protocol.shear_steps == self.at:
            self.jump[0] += 1.0e6


def test_run_scene_wall_limit_stops_with_a_checkpoint_and_resumes_exactly(spec, tmp_path, monkeypatch):
    jump = [0.0]
    monkeypatch.setattr(R, "time", types.SimpleNamespace(perf_counter=lambda: time.perf_counter() + jump[0]))
    scene = lambda: scene_from_dict(tiny_scene_dict(spec))  # noqa: E731 - a fresh scene for each run
    ref = run_scene(scene(), out_dir=tmp_path / "ref", progress=False, hooks=[JumpAt(-1, jump)], wall_limit_s=1.0e5)
    assert ref["finished"] and ref["stopped"] == "target_strain"
    cut = run_scene(scene(), out_dir=tmp_path / "cut", progress=False, hooks=[JumpAt(45, jump)], wall_limit_s=1.0e5)
    assert not cut["finished"] and cut["stopped"] == "budget" and cut["steps"] == 45
    # the end of the cut run: the records end at the last full interval (step 40), no partial
    # row nor snapshot at the stop; the checkpoint at step 45 holds the interval's running sums
    s = read_series(tmp_path / "cut" / "run.h5")
    assert s["step"][-1] == 40 and s["steps_averaged"][-1] == 10
    assert read_snapshot(tmp_path / "cut" / "run.h5")["attrs"]["step"] < 45
    st, meta = load_state(tmp_path / "cut" / "checkpoint.h5")
    assert meta["step"] == 45 and st["protocol"]["acc"]["avg_n"] == 5
    with h5py.File(tmp_path / "cut" / "run.h5") as f:
        assert json.loads(f.attrs["summary_json"])["stopped"] == "budget"
    res = run_scene(scene(), out_dir=tmp_path / "cut", progress=False, hooks=[JumpAt(-1, jump)], resume=True)
    assert res["finished"] and res["steps"] == ref["steps"]
    a, b = read_snapshot(tmp_path / "ref" / "run.h5"), read_snapshot(tmp_path / "cut" / "run.h5")
    assert a["attrs"]["step"] == b["attrs"]["step"]
    for key in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], b["bodies"][key]), key
    assert np.array_equal(a["walls"]["position"], b["walls"]["position"])
    # the records match the uninterrupted run's: every series row, every snapshot, every summary key
    sa, sb = read_series(tmp_path / "ref" / "run.h5"), read_series(tmp_path / "cut" / "run.h5")
    assert sa.keys() == sb.keys()
    for k in sa:
        assert np.array_equal(sa[k], sb[k], equal_nan=True), k
    with h5py.File(tmp_path / "ref" / "run.h5") as fa, h5py.File(tmp_path / "cut" / "run.h5") as fb:
        assert sorted(fa["snapshots"]) == sorted(fb["snapshots"])
    assert res.keys() == ref.keys()
    for k in ref:
        if k not in ("wall_time_s", "output"):  # the output names its own directory
            assert res[k] == ref[k] or (res[k] != res[k] and ref[k] != ref[k]), k  # equal, or both NaN


@pytest.mark.filterwarnings("ignore:All-NaN slice")  # the summary of a run without a shear step
def test_cli_wall_limit(spec, tmp_path, capsys):
    from coupling.cli.main import main

    cfg = tiny_toml(tmp_path / "s.toml", spec)
    out = tmp_path / "out"
    # a limit already passed once the run is set up: no shear step, a row, a checkpoint, status 1
    assert main(["run", str(cfg), "--json", "--out", str(out), "--no-progress", "--wall-limit", "0"]) == 1
    first = json.loads(capsys.readouterr().out)
    assert first["stopped"] == "budget" and not first["finished"] and first["steps"] == 0
    assert (out / "checkpoint.h5").is_file()
    assert main(["run", str(cfg), "--json", "--out", str(out), "--no-progress", "--resume"]) == 0
    done = json.loads(capsys.readouterr().out)
    assert done["finished"] and done["stopped"] == "target_strain"
    assert not (out / "checkpoint.h5").exists()
