"""Run-loop contract for the coupling: hooks, body replacement, platen pause, CLI summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coupling.io.records import read_series, read_snapshot
from coupling.sim.new_body import NewBody
from coupling.jobs.run import run_scene
from coupling.triaxial.specimen import prepare_specimen, save_specimen
from scenes import recorded_triaxial_scene

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("triaxial_hooks")


def _scene(specimen_file="", **tri):
    specimen = {"count": 40, "min_consolidation_steps": 200, "max_consolidation_steps": 6000, "file": specimen_file}
    return recorded_triaxial_scene("hooks", 5, specimen, iterations=200, target_strain=0.01, **tri)


@pytest.fixture(scope="module")
def specimen_file(tmp_path_factory):
    sp = prepare_specimen(_scene())
    return str(save_specimen(tmp_path_factory.mktemp("sp") / "specimen.h5", sp))


class SplitHook:
    """Replaces the most loaded grain by two half-volume spheres once, then pauses the platen."""

    every_steps = 30

    def __init__(self):
        self.calls = []
        self.done = None

    def __call__(self, run):
        self.calls.append(run.step)
        if self.done is not None:
            return
        sim = run.sim
        c = sim.contacts_numpy()
        fn = np.linalg.norm(c["force"], axis=1)
        load = np.bincount(c["body_b"], weights=fn, minlength=sim.model.body_count)[6:]
        row = int(np.argmax(load))
        bid = int(sim.bodies.ids[row])
        pos, _ = sim.grain_poses()
        r = sim.bodies.radius[row] * 0.5 ** (1 / 3)
        vol = 4 / 3 * np.pi * r**3
        off = np.array([0.5 * r, 0.0, 0.0])
        kids = [
            NewBody(position=pos[row] + s * off, radius=r, volume=vol, inertia_per_density=0.4 * vol * r**2 * np.eye(3))
            for s in (-1, 1)
        ]
        # the two halves overlap each other: the solver pushes them apart (recovery speed cap)
        new = sim.replace_body(bid, kids)
        run.pause_platen(40)
        run.records.append_event(
            "breakage",
            {"time": sim.time, "axial_strain": run.strain, "parent": bid, "children": new, "fines_volume": 0.0},
        )
        self.done = (bid, new, run.step)


def test_hook_replaces_a_body_and_pauses_the_platen(specimen_file, tmp_path):
    hook = SplitHook()
    out = run_scene(_scene(specimen_file), out_dir=tmp_path, progress=False, hooks=[hook])
    assert out["finished"] and out["particles"] == 41
    # hooks count shear steps: called at step 30, then 40 steps with the platen held (31–70),
    # then every 30 shear steps again (100, 130), not at 60 and 90 in the middle of the pause
    assert hook.calls[:3] == [30, 100, 130]
    bid, new, step = hook.done
    assert new == [40, 41]  # fresh ids after the 40 originals
    snap = read_snapshot(tmp_path / "run.h5")
    ids = list(snap["bodies"]["id"])
    assert bid not in ids and set(new) <= set(ids)
    k = ids.index(new[0])
    assert snap["bodies"]["parent"][k] == bid and snap["bodies"]["generation"][k] == 1
    s = read_series(tmp_path / "run.h5")
    paused = s["paused"] > 0
    assert paused.any()
    # while paused the platen did not move
    i = np.nonzero(paused)[0]
    assert i.size >= 2 and np.all(s["Lz"][i] == s["Lz"][i[0]])
    # the held flag marks every interval with a held step (steps 31–70: rows at 40, 60, 80)
    held = s["held"] > 0
    assert s["held_steps"].sum() == 40
    assert s["step"][held].tolist() == [40.0, 60.0, 80.0] and s["held_steps"][held].tolist() == [10.0, 20.0, 10.0]
    assert np.all(s["held_steps"][~held] == 0)
    assert "contacts" in snap and snap["contacts"]["force"].shape[1] == 3
    import h5py

    with h5py.File(tmp_path / "run.h5") as f:
        assert f["events/breakage"].attrs["rows"] == 1
        assert json.loads(f["events/breakage/children"][0]) == new


class CountingHook:
    """Counts its calls; its count is saved with snapshots and restored on resume."""

    every_steps = 10

    def __init__(self):
        self.count = 0

    def __call__(self, run):
        self.count += 1

    def state(self):
        return {"count": np.int64(self.count)}

    def load_state(self, d):
        self.count = int(d["count"])


def test_hook_state_survives_resume(specimen_file, tmp_path):
    full = CountingHook()
    a = run_scene(_scene(specimen_file), out_dir=tmp_path / "a", progress=False, hooks=[full])
    first = CountingHook()
    run_scene(_scene(specimen_file), out_dir=tmp_path / "b", progress=False, hooks=[first], max_steps=50)
    second = CountingHook()
    b = run_scene(_scene(specimen_file), out_dir=tmp_path / "b", progress=False, hooks=[second], resume=True)
    assert a["steps"] == b["steps"] and second.count == full.count == a["steps"] // 10


def test_cli_run_json_summary(specimen_file, tmp_path, capsys):
    from coupling.cli.main import main

    cfg = tmp_path / "s.toml"
    cfg.write_text(f'''name = "cli"
seed = 5
[specimen]
count = 40
file = "{specimen_file}"
[nscd]
iterations = 200
[triaxial]
b = 0.0
target_strain = 0.005
[output]
interval_steps = 20
snapshot_steps = 40
''')
    assert main(["run", str(cfg), "--json", "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "output",
        "peak_phi_m_deg",
        "final_phi_m_deg",
        "peak_eta",
        "final_eta",
        "final_eps_v",
        "max_b_deviation_after_2pct",
        "max_sigma3_deviation_after_2pct",
        "particles",
        "wall_time_s",
        "inertia_number",
    ):
        assert key in out
    assert out["output"].endswith("run.h5") and out["particles"] == 40


def test_cli_bad_config_names_key(tmp_path, capsys):
    from coupling.cli.main import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text("[triaxial]\nsigma3 = -5.0\n")
    assert main(["run", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "triaxial.sigma3" in err and str(cfg) in err
