"""HDF5 records: series, snapshots, events round trip; truncation for resume."""

from __future__ import annotations

import numpy as np

from coupling.io.records import RecordsWriter, list_snapshots, read_scene_dict, read_series, read_snapshot


def test_round_trip(tmp_path):
    path = tmp_path / "run.h5"
    with RecordsWriter(path, scene_dict={"name": "t", "triaxial": {"b": 0.5}}) as w:
        for i in range(5):
            w.append_series({"step": 10 * i, "eps1": 0.01 * i, "sigma1": 1e6 + i})
        w.append_series({"step": 50, "eps1": 0.05, "new_column": 3.0})
        w.write_snapshot(
            50,
            {"bodies": {"id": np.arange(3), "position": np.ones((3, 3))}, "walls": {"position": np.arange(6.0)}},
            attrs={"time": 5e-4},
        )
        w.append_event("breakage", {"time": 1e-4, "parent": 7, "children": [8, 9, 10], "fines_volume": 0.0})
        w.append_event("breakage", {"time": 2e-4, "parent": 3, "children": [11, 12], "fines_volume": 1e-12})
    s = read_series(path)
    assert np.allclose(s["step"], [0, 10, 20, 30, 40, 50])
    assert np.isnan(s["sigma1"][-1]) and np.isnan(s["new_column"][0]) and s["new_column"][-1] == 3.0
    assert list_snapshots(path) == [50]
    snap = read_snapshot(path)
    assert snap["attrs"]["series_rows"] == 6 and snap["attrs"]["time"] == 5e-4
    assert np.array_equal(snap["bodies"]["id"], np.arange(3))
    assert read_scene_dict(path)["triaxial"]["b"] == 0.5
    import h5py

    with h5py.File(path) as f:
        assert f["events/breakage"].attrs["rows"] == 2
        assert list(f["events/breakage/parent"][()]) == [7, 3]


def test_truncate_for_resume(tmp_path):
    path = tmp_path / "run.h5"
    with RecordsWriter(path) as w:
        for i in range(4):
            w.append_series({"step": i})
            w.write_snapshot(i, {"x": np.array([i])})
    with RecordsWriter(path, mode="a") as w:
        w.truncate_series(2)
        w.delete_snapshots_after(1)
    assert read_series(path)["step"].size == 2
    assert list_snapshots(path) == [0, 1]
