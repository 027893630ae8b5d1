"""A crushed run resumed from a snapshot alone (no checkpoint): the snapshot after the first
breakage holds polyhedral fragments (radius 0), and the one restore path of
coupling.jobs.checkpoint.restore_run brings them back with their masses and inertias; the resumed
run ends equal to the uninterrupted one, bit for bit on the CPU: state, series, events and
every summary key but wall times. configs/triaxial_crush_small.toml with 40 grains to 1.5 %
axial strain, screening every 100 steps (one grain breaks at step 100)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from benchmarks.faults import TIME_KEYS, crush_scene
from coupling.io.records import read_series, read_snapshot
from coupling.jobs.run import run_scene

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("crush_resume")


def _events(path):
    with h5py.File(path, "r") as f:
        return {
            t: {
                c: f["events"][t][c][()]
                for c in f["events"][t]
                if not c.startswith("pd_time")
                and c
                not in ("pd_batch_time", "time_geometry", "time_nscd", "time_pd", "time_rebuild", "time_screening")
            }
            for t in f["events"]
        }


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("crush_resume")
    ref = run_scene(crush_scene(), out_dir=base / "ref", progress=False)
    cut = run_scene(crush_scene(), out_dir=base / "cut", progress=False, max_steps=130)
    (base / "cut" / "checkpoint.h5").unlink()  # the snapshot at step 100 only
    return ref, cut, base


def test_snapshot_after_the_breakage_holds_fragments(runs):
    ref, cut, base = runs
    assert ref["crushing_events"] >= 1 and not cut["finished"]
    snap = read_snapshot(base / "cut" / "run.h5")
    assert snap["attrs"]["step"] == 100
    frag = snap["bodies"]["radius"] == 0
    assert frag.any() and np.all(snap["bodies"]["mass"][frag] > 0)


def test_crushed_run_resumed_from_a_snapshot_alone_equals_the_uninterrupted_run(runs):
    ref, _cut, base = runs
    res = run_scene(crush_scene(), out_dir=base / "cut", progress=False, resume=True)
    assert res["finished"]
    assert res.keys() == ref.keys()
    for k in ref:
        if k not in TIME_KEYS:  # wall times (or keys that hold them)
            assert res[k] == ref[k] or (res[k] != res[k] and ref[k] != ref[k]), k
    a, b = read_snapshot(base / "ref" / "run.h5"), read_snapshot(base / "cut" / "run.h5")
    assert a["attrs"]["step"] == b["attrs"]["step"]
    for key in ("id", "radius", "mass", "inertia", "position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], b["bodies"][key]), key
    sa, sb = read_series(base / "ref" / "run.h5"), read_series(base / "cut" / "run.h5")
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
    ea, eb = _events(base / "ref" / "run.h5"), _events(base / "cut" / "run.h5")
    assert ea.keys() == eb.keys()
    for t in ea:
        assert ea[t].keys() == eb[t].keys()
        for c in ea[t]:
            assert np.array_equal(ea[t][c], eb[t][c]), (t, c)
