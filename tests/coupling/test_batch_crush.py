"""A sweep with a crushable case (docs/batch.md): a good crushable case beside a bad one (contact
capacity 2: it overflows), the batch killed (SIGKILL, whole process group) after the crushable
case's snapshot that follows its breakage, then re-run with --resume: the manifest is right (the good case done
on its second attempt, the bad one failed, with its traceback) and the crushable case ends bit
for bit as in an uninterrupted sweep (state, series, events, summary but wall times)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import h5py
import numpy as np

from coupling.io.records import read_series, read_snapshot
from coupling.jobs.batch import run_sweep
from coupling.jobs.sweep import Manifest
from _sigkill import batch_command, sigkill_when

ROOT = Path(__file__).resolve().parents[2]
TIMES = ("wall_time_s", "output", "pd_time_s", "time_split_s", "crushing_timings_s", "viz")


def _sweep(tmp: Path) -> Path:
    text = (ROOT / "configs" / "triaxial_crush_small.toml").read_text()
    text = (
        text.replace("count = 200", "count = 40")
        .replace("target_strain = 0.10", "target_strain = 0.015")
        .replace("iterations = 300", "iterations = 100")
        .replace("snapshot_steps = 1000", "snapshot_steps = 100")
        .replace("screening_interval_steps = 200", "screening_interval_steps = 100")
        .replace("relax_steps = 200", "relax_steps = 50")
        .replace("max_candidates = 6", "max_candidates = 1")
    )
    assert "count = 40" in text and "max_candidates = 1" in text
    (tmp / "base.toml").write_text(text)
    (tmp / "sweep.toml").write_text(
        '[sweep]\nname = "crush"\nbase = "base.toml"\nmode = "zip"\nviz = false\n'
        '[parameters]\nb = [0.5, 0.0]\n"nscd.contact_capacity_per_body" = [16, 2]\n'
    )
    return tmp / "sweep.toml"


def _has_snapshot(path: Path, step: int) -> bool:
    """Whether the records file another process is writing holds the snapshot of ``step``
    (read without HDF5's file lock; a read caught between two writes is retried)."""
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r", locking=False) as f:
            return f"{step:010d}" in f["snapshots"]
    except (OSError, KeyError):
        return False


def _events(path):
    with h5py.File(path, "r") as f:
        return {
            f"{t}/{c}": f["events"][t][c][()]
            for t in f["events"]
            for c in f["events"][t]
            if not c.startswith(("pd_time", "time_")) and c != "pd_batch_time"
        }


def test_killed_sweep_with_a_crushable_case_resumes_exactly(tmp_path):
    sweep = _sweep(tmp_path)
    ref = run_sweep(sweep, out_dir=tmp_path / "ref", device="cpu", progress=False)
    good, bad = ref["order"]
    assert ref["cases"][good]["state"] == "done" and ref["cases"][bad]["state"] == "failed"
    assert ref["cases"][good]["summary"]["crushing_events"] >= 1
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = batch_command(sweep, out, "--no-progress")
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    sigkill_when(
        proc,
        lambda: _has_snapshot(out / "cases" / good / "run.h5", 100),  # the one after the breakage at step 100
        timeout=120,
        poll=0.02,
        group=True,
        what="the sweep",
    )
    killed = Manifest.read(out)
    assert killed["cases"][good]["state"] == "running" and killed["cases"][bad]["state"] == "pending"
    res = subprocess.run([*cmd, "--resume"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr  # the bad case fails again
    done = Manifest.read(out)
    e, r = done["cases"][good], ref["cases"][good]
    assert e["state"] == "done" and e["attempts"] == 2 and e["summary"]["finished"]
    assert done["cases"][bad]["state"] == "failed" and "overflow" in done["cases"][bad]["traceback"].lower()
    assert {k: v for k, v in e["summary"].items() if k not in TIMES} == {
        k: v for k, v in r["summary"].items() if k not in TIMES
    }
    pa, pb = tmp_path / "ref" / "cases" / good / "run.h5", out / "cases" / good / "run.h5"
    a, b = read_snapshot(pa), read_snapshot(pb)
    for key in ("id", "radius", "mass", "position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], b["bodies"][key]), key
    sa, sb = read_series(pa), read_series(pb)
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
    ea, eb = _events(pa), _events(pb)
    assert ea.keys() == eb.keys() and all(np.array_equal(ea[k], eb[k]) for k in ea)
