"""nscd.convex.build_convex_hull / build_convex_hulls (numpy-batched face merging, face loops,
edge tables) give the hull data of the code before them (tests/_convex_reference.py, a frozen
copy) bit for bit: fragment pieces as the breakage hook makes them, random clouds, lattice
clouds with coplanar faces, boxes, prisms with faces over the loop limit (the triangle
fallback), nearly coplanar cube tops (the T-junction fallback); the same errors for bad clouds,
and in a batch the first bad cloud's error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import _convex_reference as REF
from geometry.checks import ConfigError
from nscd import convex as C
from nscd.convex import ConvexHullData, build_convex_hull, build_convex_hulls, edges_from_faces

D = 1.0e-3


def _fragment_pieces(n_grains=6, seed=2):
    """Convex child pieces of split spheres (coupling.breakage.replacement.children_from_fragments, as
    the breakage hook builds them)."""
    from benchmarks.bench_geometry import sphere_children
    from coupling.breakage.pd_exchange import FragmentPoints, grain_lattice

    rng = np.random.default_rng(seed)
    out = []
    V = np.pi / 6 * D**3
    for _ in range(n_grains):
        pts, h = grain_lattice(volume=V, spacing_ratio=0.15, radius=0.5 * D)
        n = rng.normal(size=3)
        s = pts @ (n / np.linalg.norm(n))
        frs = [FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3) for m in (s <= 0, s > 0)]
        kids = sphere_children(frs, D)
        out += [v for k in kids for v, _f in k.pieces]
    return out


def _clouds():
    rng = np.random.default_rng(0)
    clouds = _fragment_pieces()
    for n in (4, 5, 8, 16, 32, 33, 40, 64, 150):
        clouds += [rng.normal(size=(n, 3)) * 1e-3 for _ in range(6)]
    g = np.stack(np.meshgrid(*[np.arange(5)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(float)
    for _ in range(40):  # lattice clouds: many coplanar triangles merged into polygons
        sub = g[rng.random(len(g)) < rng.uniform(0.2, 0.9)]
        if len(sub) >= 6:
            clouds.append((sub - sub.mean(0)) * rng.uniform(1e-5, 1e-3) + rng.normal(size=3) * 1e-3)
    for _ in range(15):  # boxes and prisms (a ring of > 32 vertices: the huge-face fallback)
        e = rng.uniform(0.2, 2, 3) * 1e-3
        clouds.append(np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * e)
        th = np.linspace(0, 2 * np.pi, int(rng.integers(3, 40)), endpoint=False)
        ring = np.c_[np.cos(th), np.sin(th), np.zeros_like(th)]
        clouds.append(np.r_[ring, ring + [0, 0, rng.uniform(0.1, 2)]] * 1e-3)
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    for _ in range(30):  # a top face bent by 1e-12..1e-7: merges that leave T-junctions
        k = int(rng.integers(1, 8))
        top = np.c_[rng.uniform(0.05, 0.95, (k, 2)), 1 + 10.0 ** rng.uniform(-12, -7, k)]
        clouds.append(np.r_[cube, top] * 1e-3)
    return clouds


def _same(a: ConvexHullData, b: ConvexHullData) -> str | None:
    for f in dataclasses.fields(ConvexHullData):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if type(x) is not type(y):
            return f.name
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
            return f.name
    return None


@pytest.fixture(scope="module")
def clouds():
    return _clouds()


def test_fallback_paths_are_exercised(clouds, monkeypatch):
    calls = []
    orig = C._triangle_faces
    monkeypatch.setattr(C, "_triangle_faces", lambda *a: calls.append(np.asarray(a[2]).shape) or orig(*a))
    build_convex_hulls(clouds)
    assert len(calls) >= 10  # huge faces and T-junctions both fall back to the triangles


@pytest.mark.parametrize("budget", [32, 8])
def test_same_hulls_as_before_bit_for_bit(clouds, budget):
    refs = [REF.build_convex_hull(v, max_vertices=budget) for v in clouds]
    batch = build_convex_hulls(clouds, max_vertices=budget)
    assert len(batch) == len(refs)
    for k, (r, b) in enumerate(zip(refs, batch)):
        assert _same(b, r) is None, (k, _same(b, r))
    for k in range(0, len(clouds), 7):  # one at a time, and in other batches
        assert _same(build_convex_hull(clouds[k], max_vertices=budget), refs[k]) is None, k
    perm = np.random.default_rng(1).permutation(len(clouds))[:50]
    for k, b in zip(perm, build_convex_hulls([clouds[k] for k in perm], max_vertices=budget)):
        assert _same(b, refs[k]) is None, k
    assert build_convex_hulls([], max_vertices=budget) == []


def test_bad_clouds_raise_the_same_errors(clouds):
    bad = [
        np.zeros((5, 2)),
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]),
        np.full((6, 3), 0.5),
        np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]),
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]),
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]]),
    ]
    for v in bad:
        with pytest.raises(ConfigError) as ref:
            REF.build_convex_hull(v, name="grain 7")
        with pytest.raises(ConfigError) as new:
            build_convex_hull(v, name="grain 7")
        assert str(new.value) == str(ref.value)
    with pytest.raises(ConfigError, match="max_vertices"):
        build_convex_hull(clouds[0], max_vertices=3)
    # in a batch: the first bad cloud (in order) raises, whatever its kind of error
    batch = [clouds[0], bad[4], clouds[1], bad[1]]
    with pytest.raises(ConfigError, match=r"^p1: .*coplanar"):
        build_convex_hulls(batch, names=["p0", "p1", "p2", "p3"])


def test_edge_table_errors_and_order():
    cube = build_convex_hull(np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float))
    args = (cube.face_vertex_start, cube.face_vertex_count, cube.face_vertices)
    assert np.array_equal(edges_from_faces(*args), REF.edges_from_faces(*args))
    n0 = int(cube.face_vertex_count[0])
    flipped = cube.face_vertices.copy()
    flipped[:n0] = flipped[:n0][::-1]  # one face turned inside out: its edges run like its neighbours'
    swapped = cube.face_vertices.copy()
    swapped[[0, 1]] = swapped[[1, 0]]  # a loop out of order
    for f in (flipped, swapped):
        loops = (cube.face_vertex_start, cube.face_vertex_count, f)
        with pytest.raises(ConfigError) as ref:
            REF.edges_from_faces(*loops)
        with pytest.raises(ConfigError) as new:
            edges_from_faces(*loops)
        assert str(new.value) == str(ref.value)
    # an open surface (one face missing): the first lone edge is named
    loops = (
        cube.face_vertex_start[1:] - cube.face_vertex_count[0],
        cube.face_vertex_count[1:],
        cube.face_vertices[cube.face_vertex_count[0] :],
    )
    with pytest.raises(ConfigError) as ref:
        REF.edges_from_faces(*loops)
    with pytest.raises(ConfigError) as new:
        edges_from_faces(*loops)
    assert str(new.value) == str(ref.value)
