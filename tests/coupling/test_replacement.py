"""Fragments → child bodies (coupling/breakage/replacement.py) and the load mapping of
coupling/breakage/pd_exchange.py on numpy arrays: lattice volume, self-equilibration, masses from the
material volume, eq. 4, containment in the parent, no overlap between children, compounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.bench_geometry import sphere_children
from coupling.breakage.pd_exchange import (
    FragmentPoints,
    contact_distances2,
    contact_force_density,
    grain_lattice,
    self_equilibrate,
    world_to_body,
)
from coupling.breakage.replacement import (
    ReplacementOptions,
    children_from_fragments,
    clip_convex,
    convex_penetration,
    pieces_inside_parent,
)
from geometry.rotation import quat_to_matrix
from pd.strength import child_gc

PSI = 3.1


def _world_pieces(child):
    R = quat_to_matrix(child.orientation)
    return [child.position + v @ R.T for v, _f in child.pieces]


def test_lattice_volume_is_body_volume():
    d = 1.3e-3
    V = math.pi / 6 * d**3
    pts, h = grain_lattice(volume=V, spacing_ratio=0.1, radius=0.5 * d)
    assert len(pts) * h**3 == pytest.approx(V, rel=1e-12)
    assert abs(h / (0.1 * d) - 1.0) < 0.03  # the volume correction of the spacing is small
    # compound: two unit-ish boxes sharing a face; union volume = 2 a^3
    a = 1e-3
    box = np.array([[x, y, z] for x in (0, a) for y in (0, a) for z in (0, a)]) - 0.5 * a
    pieces = [(box, None), (box + [a, 0, 0], None)]
    pts2, h2 = grain_lattice(volume=2 * a**3, spacing_ratio=0.1, pieces=pieces)
    assert len(pts2) * h2**3 == pytest.approx(2 * a**3, rel=1e-12)
    assert pts2[:, 0].max() > 0.9 * a and pts2[:, 0].min() < -0.4 * a


def test_self_equilibrated_loads(rng):
    pts, h = grain_lattice(volume=1e-9, spacing_ratio=0.12, radius=(6e-9 / math.pi) ** (1 / 3) / 2 * 2 / 2)
    cp = pts[rng.choice(len(pts), 5, replace=False)]
    cf = rng.normal(size=(5, 3)) * 10.0
    b = contact_force_density(pts, h**3, cp, cf, radius=3 * h, min_points=4)
    np.testing.assert_allclose((b * h**3).sum(axis=0), cf.sum(axis=0), rtol=1e-12, atol=1e-12)
    # a grain that lost chips: the kept distances of its full lattice, masked, give the same spread
    keep = rng.random(len(pts)) > 0.3
    d2 = contact_distances2(pts, cp)
    np.testing.assert_array_equal(
        contact_force_density(pts[keep], h**3, cp, cf, radius=3 * h, min_points=4, distances2=d2[:, keep]),
        contact_force_density(pts[keep], h**3, cp, cf, radius=3 * h, min_points=4),
    )
    be = self_equilibrate(pts, h**3, b)
    c = pts.mean(axis=0)
    scale = np.abs(cf).sum()
    assert np.abs((be * h**3).sum(axis=0)).max() < 1e-12 * scale
    assert np.abs(np.cross(pts - c, be * h**3).sum(axis=0)).max() < 1e-12 * scale * 1e-3
    # an already balanced pair is left alone
    pair = contact_force_density(
        pts, h**3, [[0, 0, pts[:, 2].max()], [0, 0, pts[:, 2].min()]], [[0, 0, -5.0], [0, 0, 5.0]], radius=2 * h
    )
    np.testing.assert_allclose(self_equilibrate(pts, h**3, pair), pair, atol=1e-9 * np.abs(pair).max())


def test_world_to_body_round_trip(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    p = rng.normal(size=3)
    x = rng.normal(size=(4, 3))
    xb, vb = world_to_body(p, q, points=x, vectors=x)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(p + xb @ R.T, x, atol=1e-12)
    np.testing.assert_allclose(vb @ R.T, x, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_clip_convex_is_exact():
    cube = np.array([[x, y, z] for x in (0, 1.0) for y in (0, 1.0) for z in (0, 1.0)])
    half = clip_convex(cube, np.array([1.0, 0, 0]), 0.25)
    from scipy.spatial import ConvexHull

    assert ConvexHull(half).volume == pytest.approx(0.25, rel=1e-12)
    assert convex_penetration(cube, cube + [0.9, 0, 0]) == pytest.approx(0.1, rel=1e-9)
    assert convex_penetration(cube, cube + [1.2, 0.1, 0]) == pytest.approx(-0.2, rel=1e-9)


def _sphere_split(d, ratio=0.1, planes=((1, 0, 0, 0.1),)):
    V = math.pi / 6 * d**3
    pts, h = grain_lattice(volume=V, spacing_ratio=ratio, radius=0.5 * d)
    label = np.zeros(len(pts), dtype=int)
    for k, (nx, ny, nz, off) in enumerate(planes):
        label[(pts @ np.array([nx, ny, nz]) > off * d) & (label == 0)] = k + 1
    frs = [
        FragmentPoints(points=pts[label == k], spacing=h, volume=np.count_nonzero(label == k) * h**3)
        for k in np.unique(label)
    ]
    return V, frs


def test_children_of_split_sphere():
    d = 0.9e-3
    V, frs = _sphere_split(d, planes=((1, 0, 0, 0.1), (0, 1, 0, -0.05)))
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    pos = np.array([1e-3, 2e-3, -1e-3])
    kids = children_from_fragments(
        frs,
        parent_position=pos,
        parent_orientation=q,
        parent_volume=V,
        parent_gc=15.0,
        parent_radius=0.5 * d,
        options=ReplacementOptions(weibull_modulus=PSI),
    )
    assert len(kids) == 3
    # masses from the PD material volume: they add up to the parent
    assert sum(k.material_volume for k in kids) == pytest.approx(V, rel=1e-12)
    for k, f in zip(kids, frs):
        assert k.material_volume == pytest.approx(f.volume, rel=1e-14)
        assert not k.compound  # d_eq < 1 mm: convex
        assert k.gc == pytest.approx(15.0 * (f.volume / V) ** (-2 / PSI), rel=1e-12)  # eq. 4
        assert 0.6 < k.geometric_volume / k.material_volume <= 1.0 + 1e-9
        # inertia of the geometric shape, scaled to the material volume
        from coupling.breakage.replacement import compound_mass_properties

        vg, c, ig = compound_mass_properties(k.pieces)
        np.testing.assert_allclose(c, 0.0, atol=1e-12)
        np.testing.assert_allclose(
            k.inertia_per_density, ig * k.material_volume / vg, rtol=1e-10, atol=1e-12 * np.abs(ig).max()
        )
        # inside the parent sphere (world frame)
        for v in _world_pieces(k):
            assert np.linalg.norm(v - pos, axis=1).max() <= 0.5 * d * (1 + 1e-9)
    # no two children overlap
    W = [_world_pieces(k) for k in kids]
    for i in range(3):
        for j in range(i + 1, 3):
            assert max(convex_penetration(a, b) for a in W[i] for b in W[j]) <= 1e-9 * d


def test_concave_fragment_becomes_compound_and_children_of_children_obey_eq4():
    d = 1.6e-3  # above the 1 mm convex limit
    V = math.pi / 6 * d**3
    pts, h = grain_lattice(volume=V, spacing_ratio=0.09, radius=0.5 * d)
    L = (pts[:, 0] < 0) | (pts[:, 1] < 0)  # an L-shaped (concave) fragment and a quarter
    frs = [FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3) for m in (L, ~L)]
    kids = sphere_children(frs, d, gc=12.0, options=ReplacementOptions(weibull_modulus=PSI, max_pieces=4))
    concave, quarter = kids
    assert concave.convexity < 0.85 and concave.compound and len(concave.pieces) >= 2
    assert not quarter.compound
    assert pieces_inside_parent([(v, None) for v in _world_pieces(concave)], parent_radius=0.5 * d, tolerance=1e-9 * d)
    # body frame = principal axes: diagonal inertia
    assert (
        np.abs(concave.inertia_per_density - np.diag(np.diag(concave.inertia_per_density))).max()
        < 1e-9 * np.abs(concave.inertia_per_density).max()
    )
    # the compound child breaks again: its children obey eq. 4 with the child as parent
    Vc = concave.material_volume
    pts2, h2 = grain_lattice(volume=Vc, spacing_ratio=0.12, pieces=concave.pieces)
    assert len(pts2) * h2**3 == pytest.approx(Vc, rel=1e-12)
    cut = pts2[:, 2] > 0.0
    frs2 = [FragmentPoints(points=pts2[m], spacing=h2, volume=np.count_nonzero(m) * h2**3) for m in (cut, ~cut)]
    grand = children_from_fragments(
        frs2,
        parent_position=concave.position,
        parent_orientation=concave.orientation,
        parent_volume=Vc,
        parent_gc=concave.gc,
        parent_pieces=concave.pieces,
        options=ReplacementOptions(weibull_modulus=PSI, max_pieces=4),
    )
    assert sum(g.material_volume for g in grand) == pytest.approx(Vc, rel=1e-12)
    for g in grand:
        assert g.gc == pytest.approx(child_gc(concave.gc, g.material_volume, Vc, PSI), rel=1e-12)
        # eq. 4 twice = eq. 4 from the grandparent
        assert g.gc == pytest.approx(12.0 * (g.material_volume / V) ** (-2 / PSI), rel=1e-12)
        gw = _world_pieces(g)
        local = [(v - concave.position) @ quat_to_matrix(concave.orientation) for v in gw]
        assert pieces_inside_parent([(v, None) for v in local], parent_pieces=concave.pieces, tolerance=1e-9 * d)
