"""Checkpoints: exact round trip, atomic replacement, due policy, record rewind, SIGKILL + resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from coupling.jobs.checkpoint import (
    CheckpointConfig,
    CheckpointError,
    Checkpointer,
    load_state,
    rewind_records,
    save_state,
)
from coupling.io.records import record_position
from geometry.checks import ConfigError
from _sigkill import sigkill_when


# ------------------------------------------------------------------ a toy run loop using the hook
def toy_run(out_dir: Path, *, resume: bool, steps: int = 400, sleep: float = 0.0, every_strain: float = 0.01) -> dict:
    """Seeded random dynamics with rare events, a time series and snapshots; checkpoints on strain."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec_path = out_dir / "records.h5"
    ck = Checkpointer(out_dir / "checkpoint.h5", every_strain=every_strain, every_seconds=0.0)
    rec = h5py.File(rec_path, "a" if resume and rec_path.exists() else "w")
    st = ck.load(records=rec) if resume else None
    if st is None:
        rng = np.random.default_rng(2024)
        st = {
            "x": rng.random((20, 3)).astype(np.float32),
            "v": np.zeros((20, 3), np.float32),
            "rng": rng,
            "step": 0,
            "servo": {"gain": 0.5, "integral": 0.0},
        }
        rec.create_dataset("events", shape=(0, 3), maxshape=(None, 3), dtype="f8")
        rec.create_dataset("series", shape=(0, 2), maxshape=(None, 2), dtype="f8")
        rec.create_group("snapshots")
    rng = st["rng"]
    x, v = st["x"], st["v"]
    while st["step"] < steps:
        s = st["step"]
        v += (rng.normal(size=v.shape) * 1e-2).astype(np.float32)
        x += v * np.float32(1e-2)
        st["servo"]["integral"] += float(x[:, 2].mean()) * st["servo"]["gain"]
        if rng.random() < 0.08:
            ev = rec["events"]
            ev.resize(ev.shape[0] + 1, axis=0)
            ev[-1] = (s, float(x[0, 0]), st["servo"]["integral"])
        if s % 10 == 0:
            se = rec["series"]
            se.resize(se.shape[0] + 1, axis=0)
            se[-1] = (s, float(v.sum()))
        if s % 50 == 0:
            rec["snapshots"].create_dataset(f"{s:06d}", data=x)
        st["step"] = s + 1
        strain = 0.1 * st["step"] / steps
        if ck.due(strain=strain):
            st["x"], st["v"] = x, v
            ck.save(st, strain=strain, step=st["step"], records=rec)
        if sleep:
            time.sleep(sleep)
    result = {
        "x": x.copy(),
        "v": v.copy(),
        "integral": st["servo"]["integral"],
        "events": rec["events"][()],
        "series": rec["series"][()],
        "snapshots": sorted(rec["snapshots"].keys()),
        "saves": ck.saves,
    }
    rec.close()
    return result


# ------------------------------------------------------------------ unit tests
def test_round_trip_exact(tmp_path):
    rng = np.random.default_rng(5)
    rng.random(3)
    state = {
        "q": np.arange(12, dtype=np.float32).reshape(3, 4),
        "ids": np.array([3, 1], np.int32),
        "rng": rng,
        "step": 17,
        "t": 1.25e-3,
        "name": "a",
        "none": None,
        "servo": {"b": 0.5, "hist": [1.0, 2.0]},
        "empty": np.zeros((0, 3), np.float64),
        "flag": np.bool_(True),
        "gc": {12: 1.5, 3: 2.25, 100: 4.0},
    }
    state["counts"] = [np.int64(3), np.float32(0.5), "x"]  # numpy scalars in a list: stored as JSON numbers
    big = {"groups": {f"/snapshots/{i:010d}": ["bodies", "shapes", "walls"] for i in range(5000)}}  # > 64 KiB
    save_state(tmp_path / "c.h5", state, meta={"strain": 0.02, "records": big})
    got, meta = load_state(tmp_path / "c.h5")
    assert meta == {"strain": 0.02, "records": big}
    assert got["counts"] == [3, 0.5, "x"]
    assert got["q"].dtype == np.float32 and np.array_equal(got["q"], state["q"])
    assert got["ids"].dtype == np.int32 and got["empty"].shape == (0, 3)
    assert got["step"] == 17 and got["t"] == 1.25e-3 and got["name"] == "a" and got["none"] is None
    assert got["servo"] == {"b": 0.5, "hist": [1.0, 2.0]} and bool(got["flag"]) is True
    assert np.array_equal(got["rng"].random(10), rng.random(10))  # same stream continues
    assert got["gc"] == {3: 2.25, 12: 1.5, 100: 4.0} and all(type(k) is int for k in got["gc"])
    with pytest.raises(TypeError, match="must be a str"):
        save_state(tmp_path / "e.h5", {"mixed": {1: 1.0, "a": 2.0}})
    with pytest.raises(TypeError, match="not storable"):
        save_state(tmp_path / "d.h5", {"bad": object()})
    assert not list(tmp_path.glob(".d.h5.tmp*"))  # no temporary left behind


def test_atomic_replace_keeps_last_good(tmp_path, monkeypatch):
    path = tmp_path / "c.h5"
    save_state(path, {"a": np.ones(3)})
    # a failure while writing the new one leaves the old checkpoint intact
    with pytest.raises(TypeError):
        save_state(path, {"a": np.zeros(3), "bad": object()})
    got, _ = load_state(path)
    assert np.array_equal(got["a"], np.ones(3))
    # a crash between write and rename (os.replace never reached) also keeps it
    import coupling.jobs.checkpoint as ckm

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ckm.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        save_state(path, {"a": np.full(3, 2.0)})
    monkeypatch.undo()
    assert np.array_equal(load_state(path)[0]["a"], np.ones(3))
    path.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="c.h5 is unreadable"):
        load_state(path)


def test_due_policy_strain_and_wall_time(tmp_path):
    now = [0.0]
    ck = Checkpointer(tmp_path / "c.h5", every_strain=0.01, every_seconds=60.0, clock=lambda: now[0])
    assert not ck.due(strain=0.0)
    assert not ck.due(strain=0.0099)
    assert ck.due(strain=0.0100)
    ck.save({"a": 1}, strain=0.0100, step=10)
    assert not ck.due(strain=0.015)
    now[0] = 61.0
    assert ck.due(strain=0.015)
    off = Checkpointer.from_config(tmp_path / "o.h5", CheckpointConfig(enabled=False))
    assert not off.due(strain=0.5)
    with pytest.raises(ConfigError, match=r"checkpoint.every_strain = 2.0 is outside the allowed range \[0.0, 1.0\]"):
        CheckpointConfig(every_strain=2.0)
    with pytest.raises(ConfigError, match="checkpoint.every_seconds"):
        Checkpointer(tmp_path / "x.h5", every_seconds=-1.0)
    assert Checkpointer(tmp_path / "none.h5").load() is None
    assert ck.exists
    ck.clear()
    assert not ck.exists and ck.load() is None
    ck.clear()  # no checkpoint: nothing to do


def test_rewind_records(tmp_path):
    with h5py.File(tmp_path / "r.h5", "w") as f:
        f.create_dataset("events", data=np.arange(8.0).reshape(4, 2), maxshape=(None, 2))
        f.create_group("snapshots").create_dataset("000000", data=[1.0])
        f.create_group("tables/breakage").attrs["rows"] = 4
        pos = record_position(f)
        f["tables/breakage"].attrs["rows"] = 6
        f["events"].resize(6, axis=0)
        f["snapshots"].create_dataset("000050", data=[2.0])
        f.create_group("late")
        removed = rewind_records(f, pos)
        assert removed["rows"] == {"/events": 2} and sorted(removed["objects"]) == ["/late", "/snapshots/000050"]
        assert f["events"].shape == (4, 2) and list(f["snapshots"]) == ["000000"]
        assert f["tables/breakage"].attrs["rows"] == 4
        f["events"].resize(2, axis=0)
        f.create_group("later")
        with pytest.raises(CheckpointError, match="older than the checkpoint"):
            rewind_records(f, pos)
        assert "later" in f and f["events"].shape == (2, 2)  # checked first: nothing was changed


def test_toy_resume_in_process_equals_uninterrupted(tmp_path):
    ref = toy_run(tmp_path / "ref", resume=False, steps=200)
    assert ref["saves"] >= 8 and len(ref["events"]) > 5
    # stop half-way by running fewer steps, then resume to the end
    part = toy_run(tmp_path / "half", resume=False, steps=95)
    assert part["saves"] >= 1
    # the 'half' run's last checkpoint is before step 95 and its records go to 95: rewind
    assert load_state(tmp_path / "half" / "checkpoint.h5")[1]["step"] < 95
    res = toy_run(tmp_path / "half", resume=True, steps=200)
    for k in ("x", "v", "events", "series"):
        assert np.array_equal(res[k], ref[k]), k
    assert res["integral"] == ref["integral"] and res["snapshots"] == ref["snapshots"]


def test_sigkill_midway_resumes_to_same_final_state(tmp_path):
    ref = toy_run(tmp_path / "ref", resume=False, steps=300)
    run_dir = tmp_path / "killed"
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); from test_checkpoint import toy_run; "
        f"toy_run({str(run_dir)!r}, resume=False, steps=300, sleep=0.01)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).parents[2])

    def checkpointed():
        if not (run_dir / "checkpoint.h5").exists():
            return False
        try:
            return load_state(run_dir / "checkpoint.h5")[1]["step"] >= 120
        except CheckpointError:
            return False

    # settle: land between checkpoints, after more records were written
    sigkill_when(proc, checkpointed, timeout=60, poll=0.05, settle=0.07, what="toy run")
    assert proc.returncode == -signal.SIGKILL
    killed_at = load_state(run_dir / "checkpoint.h5")[1]["step"]
    assert 120 <= killed_at < 300
    res = toy_run(run_dir, resume=True, steps=300)
    for k in ("x", "v", "events", "series"):
        assert np.array_equal(res[k], ref[k]), k
    assert res["integral"] == ref["integral"] and res["snapshots"] == ref["snapshots"]


if __name__ == "__main__":  # pragma: no cover - manual use
    print(
        json.dumps(
            {
                k: (v.tolist() if hasattr(v, "tolist") else v)
                for k, v in toy_run(Path(sys.argv[1]), resume="--resume" in sys.argv).items()
            }
        )[:200]
    )


# ------------------------------------------------------------------ the triaxial run's state through RunCheckpoint
def tiny_specimen(path, *, n_side=3, d=1.0e-3, seed=0):
    """A slightly perturbed simple-cubic packing touching the walls (no consolidation needed)."""
    from coupling.triaxial.specimen import Specimen, save_specimen

    g = (np.arange(n_side) + 0.5) * d
    P = np.array([[x, y, z] for x in g for y in g for z in g])
    P += np.random.default_rng(seed).normal(scale=2e-5, size=P.shape)
    L = n_side * d
    sp = Specimen(
        positions=P, diameters=np.full(P.shape[0], d), wall_position=np.array([0, L, 0, L, 0, L]), sigma3=1.5e6
    )
    save_specimen(path, sp)
    return path


def tiny_scene_dict(specimen_file, *, target_strain=0.03, b=0.5):
    return {
        "name": "tiny",
        "seed": 3,
        "effects": ["friction", "servo_walls", "contact_output"],
        "specimen": {"count": 27, "file": str(specimen_file)},
        "triaxial": {"b": b, "sigma3": 1.5e6, "target_strain": target_strain},
        "nscd": {"iterations": 30},
        "output": {"interval_steps": 10, "snapshot_steps": 50},
    }


def tiny_toml(
    path: Path,
    specimen_file,
    *,
    name: str = "tiny",
    effects: tuple[str, ...] = ("friction", "servo_walls"),
    friction: float | None = None,
    device: str | None = None,
    b: float | None = 0.5,
    sigma3: float | None = None,
    target_strain: float = 0.005,
    snapshot_steps: int = 50,
    extra: str = "",
) -> Path:
    """Writes a tiny scene's TOML file (the 27 grains of ``specimen_file``, 30 sweeps, a row every 10 steps)
    to ``path`` and returns it; a key given ``None`` is left out (its default); ``extra``: lines of [output]."""
    material = "" if friction is None else f"[material]\nfriction = {friction}\n"
    dev = f'device = "{device}"\n' if device else ""
    tri = "".join(f"{k} = {v}\n" for k, v in (("b", b), ("sigma3", sigma3)) if v is not None)
    path.write_text(f'''name = "{name}"
seed = 3
effects = {json.dumps(list(effects))}
[specimen]
count = 27
file = "{specimen_file}"
{material}[nscd]
iterations = 30
{dev}[triaxial]
{tri}target_strain = {target_strain}
[output]
interval_steps = 10
snapshot_steps = {snapshot_steps}
{extra}''')
    return path


class EventHook:
    """Records an event every 7 steps (stands for the breakage coupling's events); has state."""

    every_steps = 1

    def __init__(self):
        self.rng = np.random.default_rng(99)
        self.count = 0

    def __call__(self, run):
        if run.step % 7 == 0:
            self.count += 1
            run.records.append_event(
                "toy", {"step": run.step, "strain": run.strain, "draw": float(self.rng.random()), "count": self.count}
            )

    def state(self):
        return {"rng": self.rng, "count": self.count}

    def load_state(self, d):
        self.rng, self.count = d["rng"], int(d["count"])


def _shear_loop(scene, out_dir, *, resume, max_steps=None, every_strain=0.004, sleep=0.0, progress_file=None):
    """run_scene's shear loop (coupling.jobs.run.ShearLoop) with the RunCheckpoint hook in place."""
    from coupling.io.records import RecordsWriter
    from coupling.jobs.checkpoint import RunCheckpoint
    from coupling.jobs.run import ShearLoop, ShearObserver, TriaxialRun, _write_snapshot
    from coupling.sim.simulation import Simulation
    from coupling.triaxial.protocol import ShearProtocol
    from coupling.triaxial.specimen import load_specimen

    path = Path(out_dir) / scene.output.file
    ckpt = RunCheckpoint(out_dir, scene, every_strain=every_strain, every_seconds=0.0)
    hooks = [EventHook()]
    restored = None
    if resume:
        records = RecordsWriter(path, mode="a")
        restored = ckpt.restore(scene, records, hooks, device="cpu")
        sim, protocol = restored
    else:
        ckpt.clear()
        records = RecordsWriter(path, mode="w", scene_dict={"name": scene.name})
        sim = Simulation.from_specimen(scene, load_specimen(scene.specimen.file), device="cpu")
        protocol = ShearProtocol(scene, sim)
    run = TriaxialRun(scene=scene, sim=sim, protocol=protocol, records=records)  # snapshots without hook state
    if restored is None:
        records.append_series(protocol.measure())
        _write_snapshot(run)

    class Pace(ShearObserver):
        def step_done(self, loop):
            if progress_file:
                tmp = Path(str(progress_file) + ".tmp")
                tmp.write_text(str(sim.step_index))
                os.replace(tmp, progress_file)
            if sleep:
                time.sleep(sleep)

    ShearLoop(run, hooks=hooks, checkpoint=ckpt, max_steps=max_steps, observer=Pace()).shear()
    final = sim.snapshot()
    records.close()
    return final, ckpt


def test_run_checkpoint_restores_triaxial_state_exactly(tmp_path):
    from coupling.io.records import list_snapshots, read_series
    from coupling.sim.scene import scene_from_dict

    scene = scene_from_dict(tiny_scene_dict(tiny_specimen(tmp_path / "sp.h5")))
    ref, _ = _shear_loop(scene, tmp_path / "ref", resume=False)
    part, ck = _shear_loop(scene, tmp_path / "cut", resume=False, max_steps=95)
    saved = load_state(ck.path)[1]
    assert saved["step"] % 10 == 0 and 0 < saved["step"] < 95  # at an interval boundary, before the cut
    res, _ = _shear_loop(scene, tmp_path / "cut", resume=True)
    for key in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(res["bodies"][key], ref["bodies"][key]), key
    assert np.array_equal(res["walls"]["position"], ref["walls"]["position"])
    for k in res["solver"]:
        assert np.array_equal(res["solver"][k], ref["solver"][k]), k
    a, b = read_series(tmp_path / "ref" / "run.h5"), read_series(tmp_path / "cut" / "run.h5")
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    assert list_snapshots(tmp_path / "ref" / "run.h5") == list_snapshots(tmp_path / "cut" / "run.h5")


def _events(path):
    with h5py.File(path, "r") as f:
        g = f["events"]["toy"]
        assert g.attrs["rows"] == g["step"].shape[0]
        return {k: g[k][()] for k in g}


def test_sigkill_triaxial_run_resumes_exactly(tmp_path):
    from coupling.io.records import list_snapshots, read_series
    from coupling.sim.scene import scene_from_dict

    spec = tiny_specimen(tmp_path / "sp.h5")
    scene = scene_from_dict(tiny_scene_dict(spec))
    ref, _ = _shear_loop(scene, tmp_path / "ref", resume=False)
    run_dir = tmp_path / "killed"
    progress = tmp_path / "step.txt"
    code = (
        "import sys; sys.path.insert(0, %r); import test_checkpoint as t; "
        "from coupling.sim.scene import scene_from_dict; "
        "t._shear_loop(scene_from_dict(t.tiny_scene_dict(%r)), %r, resume=False, sleep=0.02, progress_file=%r)"
        % (str(Path(__file__).parent), str(spec), str(run_dir), str(progress))
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).parents[2])

    def past_a_checkpoint():
        # kill 8-20 steps past a checkpoint at step >= 60 (checkpoints come every 30 steps):
        # events and series rows written after it must be rolled back on resume
        try:
            step = int(progress.read_text())
            ck_step = load_state(run_dir / "checkpoint.h5")[1]["step"]
        except (OSError, ValueError, CheckpointError):
            return False
        return ck_step >= 60 and 8 <= step - ck_step <= 20

    sigkill_when(proc, past_a_checkpoint, timeout=90, poll=0.005)
    killed_step = load_state(run_dir / "checkpoint.h5")[1]["step"]
    ev_before = _events(run_dir / "run.h5")
    assert ev_before["step"].max() > killed_step  # events were recorded after the checkpoint
    res, _ = _shear_loop(scene, run_dir, resume=True)
    for key in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(res["bodies"][key], ref["bodies"][key]), key
    a, b = read_series(tmp_path / "ref" / "run.h5"), read_series(run_dir / "run.h5")
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    ea, eb = _events(tmp_path / "ref" / "run.h5"), _events(run_dir / "run.h5")
    assert ea.keys() == eb.keys() and all(np.array_equal(ea[k], eb[k]) for k in ea)  # none lost, none twice
    assert list(eb["count"]) == list(range(1, len(eb["count"]) + 1))
    assert list_snapshots(tmp_path / "ref" / "run.h5") == list_snapshots(run_dir / "run.h5")
