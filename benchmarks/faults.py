"""Fault injection: SIGKILL a small crushable run at random moments, resume each, compare.

The scene is configs/triaxial_crush_small.toml cut down to a few seconds on a CPU (40 grains,
1.5 % axial strain, 100 PGS iterations, a series row every 50 steps and a snapshot every 100,
screening every 100 steps with one PD analysis; one grain breaks at the first screening),
sheared from one consolidated specimen prepared first. The uninterrupted run is the
reference. Then, for each of ``--kills`` moments drawn at random (seed ``--seed``): a step of
the shear, uniform over its steps (the kill comes as the run reaches it, however loaded the
machine is), or, for about one in eleven, a time in the first second (start-up: imports,
specimen, the first records), a run of the same scene (checkpoints every
``--checkpoint-strain`` of axial strain) is started in its own process group and the whole
group (the run and its geometry workers, as a job scheduler would) is killed with SIGKILL at
that moment; the run is then resumed (``run_scene(..., resume=True)``: from the
checkpoint, else the last intact snapshot, or fresh when nothing was written yet) and its
end compared with the reference, bit for bit: the final snapshot's bodies (ids, shapes'
radius, masses, inertias, poses, velocities) and walls, every series row, every event column
but the wall-time ones, the snapshot steps and every summary key but wall times. It prints
one line per kill and the count that matched.

    python benchmarks/faults.py [--kills 10] [--seed 1] [--work runs/faults]

Exit status 0 when every resumed run matched, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if not __package__:  # run as a script (python benchmarks/faults.py): this checkout's packages first
    sys.path.insert(0, str(ROOT))

CONFIG = ROOT / "configs" / "triaxial_crush_small.toml"
#: summary keys that are wall times (or hold them), and the output path
TIME_KEYS = ("wall_time_s", "output", "pd_time_s", "time_split_s", "crushing_timings_s")
#: event columns that are wall times
TIME_COLUMNS = ("pd_batch_time", "pd_time", "time_geometry", "time_nscd", "time_pd", "time_rebuild", "time_screening")

CHILD = """
import json, os, sys
import coupling.jobs.run as R
import coupling.sim.simulation as S
from coupling.sim.scene import scene_from_dict
S.quiet_warp()
step = S.Simulation.step
def paced(self, *a, **k):  # the step reached, for the parent to kill at (written before the step)
    with open(sys.argv[4] + ".tmp", "w") as fh:
        fh.write(str(self.step_index))
    os.replace(sys.argv[4] + ".tmp", sys.argv[4])
    return step(self, *a, **k)
S.Simulation.step = paced
scene = scene_from_dict(json.loads(open(sys.argv[1]).read()))
scene.checkpoint = {"every_strain": float(sys.argv[3]), "every_seconds": 0.0}  # RunCheckpoint reads it
R.run_scene(scene, out_dir=sys.argv[2], progress=False)
"""


def crush_scene():
    """The scene of the module docstring: configs/triaxial_crush_small.toml cut down (40 grains,
    1.5 % axial strain, 100 PGS iterations, a snapshot every 100 steps, screening every 100 steps
    with one PD analysis)."""
    from coupling.sim.scene import load_scene

    s = load_scene(CONFIG)
    s.specimen.count = 40
    s.triaxial.target_strain = 0.015
    s.nscd.iterations = 100
    s.output.snapshot_steps = 100
    s.crushing.update({"screening_interval_steps": 100, "relax_steps": 50, "max_candidates": 1})
    return s


def scene_dict(specimen_file: str | None) -> dict:
    from coupling.sim.scene import scene_to_dict

    s = crush_scene()
    if specimen_file:
        s.specimen.file = str(specimen_file)
    return scene_to_dict(s)


def end_state(out_dir: Path) -> dict:
    """What is compared: the final snapshot, series, events, snapshot steps, summary."""
    import h5py

    from coupling.io.records import read_series, read_snapshot

    path = out_dir / "run.h5"
    snap = read_snapshot(path)
    state = {
        f"bodies/{k}": snap["bodies"][k]
        for k in ("id", "radius", "mass", "inertia", "position", "orientation", "velocity", "angular_velocity")
    }
    state["walls/position"] = snap["walls"]["position"]
    state["snapshot_step"] = np.int64(snap["attrs"]["step"])
    state.update({f"series/{k}": v for k, v in read_series(path).items()})
    with h5py.File(path, "r") as f:
        state["snapshots"] = np.array(sorted(int(k) for k in f["snapshots"]))
        for t in f["events"]:
            for c in f["events"][t]:
                if c not in TIME_COLUMNS and not c.startswith("pd_time"):
                    state[f"events/{t}/{c}"] = f["events"][t][c][()]
        summary = json.loads(f.attrs["summary_json"])
    for k, v in summary.items():
        if k not in TIME_KEYS:
            state[f"summary/{k}"] = v
    return state


def differences(a: dict, b: dict) -> list[str]:
    out = sorted(set(a) ^ set(b))
    for k in sorted(set(a) & set(b)):
        x, y = a[k], b[k]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            same = x.shape == y.shape and (np.array_equal(x, y, equal_nan=x.dtype.kind == "f" and y.dtype.kind == "f"))
        else:
            same = x == y or (x != x and y != y)
        if not same:
            out.append(k)
    return out


def what_was_left(run_dir: Path) -> str:
    """The restart files a kill left: checkpoint step, last snapshot step."""
    import h5py

    from coupling.jobs.checkpoint import CheckpointError, load_state

    parts = []
    try:
        parts.append(f"checkpoint at step {load_state(run_dir / 'checkpoint.h5')[1]['step']}")
    except (CheckpointError, OSError):
        parts.append("no checkpoint")
    try:
        with h5py.File(run_dir / "run.h5", "r") as f:
            steps = sorted(int(k) for k in f["snapshots"])
        parts.append(f"snapshots {steps}")
    except (OSError, KeyError):
        parts.append("no records" if not (run_dir / "run.h5").exists() else "records unreadable")
    return ", ".join(parts)


def start(scene_file: Path, out_dir: Path, every_strain: float, pace: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(scene_file), str(out_dir), str(every_strain), str(pace)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=10, help="number of kill moments (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the kill moments")
    ap.add_argument("--work", default=str(ROOT / "runs" / "faults"), help="work directory (emptied first)")
    ap.add_argument(
        "--checkpoint-strain",
        type=float,
        default=0.001,
        help="axial strain between checkpoints (default 0.001: at every output interval from the "
        "second on, so that kills leave checkpoints as well as snapshots to resume from)",
    )
    a = ap.parse_args(argv)
    from coupling.jobs.run import run_scene
    from coupling.sim.simulation import quiet_warp
    from coupling.sim.scene import scene_from_dict
    from coupling.triaxial.specimen import prepare_specimen, save_specimen

    quiet_warp()
    work = Path(a.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    # one consolidated specimen for every run
    spec = work / "specimen_in.h5"
    save_specimen(spec, prepare_specimen(scene_from_dict(scene_dict(None)), device="cpu"))
    scene_file = work / "scene.json"
    scene_file.write_text(json.dumps(scene_dict(str(spec))))
    scene = scene_from_dict(scene_dict(str(spec)))
    scene.checkpoint = {"every_strain": a.checkpoint_strain, "every_seconds": 0.0}
    ref = run_scene(scene, out_dir=work / "ref", progress=False)
    reference = end_state(work / "ref")
    # an uninterrupted run in a fresh process (as the killed ones run): the same end as the reference
    t0 = time.perf_counter()
    p = start(scene_file, work / "timed", a.checkpoint_strain, work / "timed.step")
    err = p.communicate()[1]
    span = time.perf_counter() - t0
    if p.returncode != 0:
        print(err.decode()[-2000:], file=sys.stderr)
        return 1
    timed = differences(reference, end_state(work / "timed"))
    print(
        f"reference: {ref['steps']} steps, {ref.get('crushing_events', 0)} breakage(s), {ref['particles']} bodies at "
        f"the end; an uninterrupted run in a fresh process takes {span:.1f} s"
        f"{'' if not timed else f' (and differs from the reference in {timed[:5]})'}"
    )
    # a moment is a step of the run (uniform over its steps; the kill comes as the run reaches
    # it, so the moments cover the run however loaded the machine is), or, for one in ten, a
    # time during the start (imports, specimen, the first records): uniform over its first second
    rng = np.random.default_rng(a.seed)
    draws = rng.uniform(-0.1, 1.0, size=a.kills) * ref["steps"]
    moments = sorted(("step", int(x)) if x >= 0 else ("time", float(rng.uniform(0.0, 1.0))) for x in draws)
    matched = 0
    for k, (kind, at) in enumerate(moments):
        d = work / f"kill{k:02d}"
        pace = work / f"kill{k:02d}.step"
        p = start(scene_file, d, a.checkpoint_strain, pace)
        when = f"at step {at}" if kind == "step" else f"{at:.2f} s after the start"
        if kind == "time":
            try:
                p.wait(timeout=at)
            except subprocess.TimeoutExpired:
                pass
        else:
            while p.poll() is None:
                try:
                    if int(pace.read_text()) >= at:
                        break
                except (OSError, ValueError):
                    pass
                time.sleep(0.002)
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            state_at_kill = what_was_left(d)
        else:
            state_at_kill = "finished before the kill"
        t1 = time.perf_counter()
        try:
            scene = scene_from_dict(scene_dict(str(spec)))
            scene.checkpoint = {"every_strain": a.checkpoint_strain, "every_seconds": 0.0}
            res = run_scene(scene, out_dir=d, progress=False, resume=True)
            diff = differences(reference, end_state(d))
            ok = not diff and res["finished"]
            detail = "" if ok else f": differs in {', '.join(diff[:8])}{' ...' if len(diff) > 8 else ''}"
        except Exception as exc:  # noqa: BLE001 - a failed resume is a result here
            ok, detail = False, f": resume failed: {type(exc).__name__}: {exc}"
        matched += ok
        print(
            f"kill {k + 1:2d} {when} ({state_at_kill}); resumed in {time.perf_counter() - t1:5.1f} s: "
            f"{'bit-identical' if ok else 'MISMATCH'}{detail}",
            flush=True,
        )
    print(f"{matched} of {len(moments)} killed and resumed runs matched the uninterrupted run bit for bit")
    return 0 if matched == len(moments) else 1


if __name__ == "__main__":
    sys.exit(main())
