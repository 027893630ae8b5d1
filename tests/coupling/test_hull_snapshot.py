"""Snapshots carry the body table's cached NSCD hull data (coupling/sim/simulation.py BodyTable.to_dict /
from_dict, shapes/hull_*): a restart reuses it bit for bit instead of recomputing every hull;
snapshots without the hull datasets still load and compute hulls on demand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import coupling.sim.simulation as R
from coupling.io.records import RecordsWriter, read_snapshot
from coupling.sim.simulation import BodyTable
from nscd.convex import HULL_ARRAY_GROUPS, HULL_PER_HULL_FIELDS, ConvexHullData

D = 1.0e-3


def _piece(rng, radius, shift=(0.0, 0.0, 0.0), n=16):
    """A convex piece (vertices on its hull, outward triangles) of random points on a sphere."""
    from scipy.spatial import ConvexHull

    u = rng.normal(size=(n, 3))
    v = radius * u / np.linalg.norm(u, axis=1)[:, None] + np.asarray(shift)
    v = np.ascontiguousarray(v[ConvexHull(v).vertices], dtype=np.float64)
    f = ConvexHull(v).simplices.astype(np.int64)
    c = v.mean(axis=0)
    for j in range(len(f)):
        a, b, cc = v[f[j]]
        if np.cross(b - a, cc - a) @ (a - c) < 0:
            f[j] = f[j][[0, 2, 1]]
    return v, f


def _table():
    """Rows: a sphere, a one-piece convex body, a two-piece compound, another sphere."""
    rng = np.random.default_rng(3)
    r = 0.5 * D
    pieces = [
        None,
        [_piece(rng, 0.8 * r)],
        [_piece(rng, 0.4 * r, (-0.4 * r, 0, 0)), _piece(rng, 0.4 * r, (0.4 * r, 0, 0))],
        None,
    ]
    n = len(pieces)
    return BodyTable(
        ids=[0, 5, 7, 3],
        parent=[-1, 2, 2, -1],
        generation=[0, 1, 1, 0],
        radius=[r, 0, 0, r],
        volume=np.full(n, 1e-10),
        mass=np.full(n, 2.6e-7),
        inertia=np.tile(np.eye(3) * 1e-14, (n, 1, 1)),
        pieces=pieces,
        next_id=9,
    )


def _filled():
    bt = _table()
    hulls = {row: bt.piece_hulls(row) for row in range(len(bt)) if bt.pieces[row]}
    return bt, hulls


def _assert_same_hull(a: ConvexHullData, b: ConvexHullData):
    for f in dataclasses.fields(ConvexHullData):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert type(x) is type(y), f.name
        assert np.array_equal(x, y), f.name
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name


def _check_restored(bt2: BodyTable, hulls: dict):
    c0, u0 = R.HULL_STATS["computed"], R.HULL_STATS["reused"]
    for row, hs in hulls.items():
        got = bt2.piece_hulls(row)
        assert len(got) == len(hs)
        for a, b in zip(hs, got):
            _assert_same_hull(a, b)
    assert R.HULL_STATS["computed"] == c0  # nothing recomputed
    assert R.HULL_STATS["reused"] == u0 + sum(len(h) for h in hulls.values())


def test_layout_covers_every_hull_field():
    names = [n for _g, fields in HULL_ARRAY_GROUPS for n, _dt, _t in fields] + [
        n for n, _dt, _t in HULL_PER_HULL_FIELDS
    ]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(ConvexHullData))


def test_hull_cache_round_trips_through_dict_and_hdf5(tmp_path):
    bt, hulls = _filled()
    d = bt.to_dict()
    sh = d["shapes"]
    assert sh["hull_piece"].tolist() == [0, 1, 2]
    assert sh["hull_vertices"].dtype == np.float64 and sh["hull_edges"].dtype == np.int32
    assert sh["hull_vertex_count"].sum() == sh["hull_vertices"].shape[0]

    # in memory
    _check_restored(BodyTable.from_dict(d), hulls)

    # through an HDF5 snapshot, as Simulation.snapshot / restore do it
    shapes = d.pop("shapes")
    with RecordsWriter(tmp_path / "run.h5") as w:
        w.write_snapshot(10, {"bodies": d, "shapes": shapes})
    snap = read_snapshot(tmp_path / "run.h5")
    for k, v in shapes.items():
        assert np.asarray(snap["shapes"][k]).dtype == v.dtype and np.array_equal(snap["shapes"][k], v), k
    bt2 = BodyTable.from_dict(dict(snap["bodies"], shapes=snap["shapes"]))
    for row in hulls:  # piece vertices restored exactly; the hull is paired with that very array
        for (v, f), (v2, f2), (hv, _h) in zip(bt.pieces[row], bt2.pieces[row], bt2.hulls[row]):
            assert np.array_equal(v, v2) and np.array_equal(f, f2) and hv is v2
    _check_restored(bt2, hulls)

    # and once more: the restored table writes the same datasets
    sh3 = bt2.to_dict()["shapes"]
    assert sorted(sh3) == sorted(shapes)
    for k in shapes:
        assert sh3[k].dtype == shapes[k].dtype and np.array_equal(sh3[k], shapes[k]), k


def test_snapshot_without_hull_data_computes_on_demand():
    bt, hulls = _filled()
    d = bt.to_dict()
    d["shapes"] = {k: v for k, v in d["shapes"].items() if not k.startswith("hull_")}  # an older file
    bt2 = BodyTable.from_dict(d)
    assert bt2.hulls == [None] * len(bt2)
    c0 = R.HULL_STATS["computed"]
    for row, hs in hulls.items():
        for a, b in zip(hs, bt2.piece_hulls(row)):
            _assert_same_hull(a, b)
    assert R.HULL_STATS["computed"] == c0 + 3


def test_stale_and_missing_hulls_are_not_written():
    bt = _table()
    assert not any(k.startswith("hull_") for k in bt.to_dict()["shapes"])  # nothing cached: nothing written
    bt.piece_hulls(1)
    bt.piece_hulls(2)
    v, f = bt.pieces[1][0]
    bt.pieces[1] = [(v * 0.9, f)]  # row 1's cached hull no longer belongs to its piece
    sh = bt.to_dict()["shapes"]
    assert sh["hull_piece"].tolist() == [1, 2]
    bt2 = BodyTable.from_dict(bt.to_dict())
    assert bt2.hulls[1] is None and bt2.hulls[2] is not None
    bad = bt.to_dict()
    bad["shapes"]["hull_piece"] = np.array([1, 7])
    with pytest.raises(ValueError, match="outside"):
        BodyTable.from_dict(bad)
