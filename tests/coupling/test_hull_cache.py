"""Rebuilds after a body exchange reuse the body table's hull data (coupling/sim/simulation.py
BodyTable.piece_hulls), the run loop's host views copy only what is asked for, the collision
uses the step's dt, and a CoACD decomposition over its time limit falls back to the hull."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import coupling.sim.simulation as R
from coupling.sim.new_body import NewBody
from coupling.sim.simulation import NWALLS, Simulation
from coupling.sim.scene import scene_from_dict
from coupling.triaxial.specimen import Specimen
from nscd.convex import HULL_MODEL_ARRAYS

D = 1.0e-3
CONVEX_ARRAYS = ("shape_body", "shape_type", "shape_radius", "shape_transform") + HULL_MODEL_ARRAYS


def _scene(device="cpu"):
    return scene_from_dict(
        {"name": "cache", "seed": 1, "effects": ["friction"], "nscd": {"iterations": 20, "device": device}}
    )


def _body_of(pieces_vertices, position):
    """A NewBody of convex pieces (vertex arrays, m) about their common centroid at ``position``."""
    from scipy.spatial import ConvexHull

    from coupling.breakage.replacement import compound_mass_properties

    out = []
    for v in pieces_vertices:
        v = v[ConvexHull(v).vertices]
        f = ConvexHull(v).simplices
        c = v.mean(axis=0)
        for j in range(len(f)):
            a, b, cc = v[f[j]]
            if np.cross(b - a, cc - a) @ (a - c) < 0:
                f[j] = f[j][[0, 2, 1]]
        out.append((v, f))
    vol, cen, inertia = compound_mass_properties(out)
    return NewBody(position=position, volume=vol, inertia_per_density=inertia, pieces=[(v - cen, f) for v, f in out])


def _convex(rng, radius, position, pieces=1):
    """A convex body (random 16-vertex hulls inside a sphere of ``radius``; ``pieces`` > 1: a
    compound of shifted copies) at ``position``."""
    vs = []
    for k in range(pieces):
        u = rng.normal(size=(16, 3))
        vs.append(
            0.8 * radius / pieces * u / np.linalg.norm(u, axis=1)[:, None]
            + [(k - 0.5 * (pieces - 1)) * 0.8 * radius / pieces, 0.0, 0.0]
        )
    return _body_of(vs, position)


def _assembly(device="cpu", n=27, n_convex=6, seed=0, spacing=1.1):
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n]
    pos = (g + 0.5) * spacing * D
    L = 3 * spacing * D
    sp = Specimen(positions=pos, diameters=np.full(n, D), wall_position=np.array([0, L, 0, L, 0, L]))
    sim = Simulation.from_specimen(_scene(device), sp, device=device)
    rows = rng.choice(n, n_convex, replace=False)
    sim.replace_bodies(
        {int(sim.bodies.ids[r]): [_convex(rng, 0.5 * D, pos[r], pieces=1 + (k == 0))] for k, r in enumerate(rows)}
    )
    return sim, rng


def _arrays(model):
    return {k: getattr(model, k).numpy().copy() for k in CONVEX_ARRAYS}


def test_rebuild_computes_hulls_of_new_children_only(device):
    sim, rng = _assembly(device)
    bt = sim.bodies
    cached_pieces = sum(len(p) for p in bt.pieces if p)  # 7: five convex bodies and a 2-piece compound
    assert cached_pieces == 7
    # one sphere → two convex children; one convex body (cached) → a sphere and a convex child
    pos, _ = sim.grain_poses()
    srow = int(np.flatnonzero(bt.radius > 0)[0])
    crow = int(np.flatnonzero(bt.radius == 0)[-1])
    kids_s = [_convex(rng, 0.25 * D, pos[srow] + [s * 0.25 * D, 0, 0]) for s in (-1, 1)]
    kids_c = [
        NewBody(
            position=pos[crow],
            radius=0.2 * D,
            volume=math.pi / 6 * (0.4 * D) ** 3,
            inertia_per_density=np.eye(3) * 1e-18,
        ),
        _convex(rng, 0.2 * D, pos[crow] + [0.25 * D, 0, 0]),
    ]
    c0, r0 = R.HULL_STATS["computed"], R.HULL_STATS["reused"]
    sim.replace_bodies({int(bt.ids[srow]): kids_s, int(bt.ids[crow]): kids_c})
    assert R.HULL_STATS["computed"] - c0 == 3  # the three new convex children, nothing else
    assert R.HULL_STATS["reused"] - r0 == cached_pieces - 1  # the kept bodies' pieces
    cached = _arrays(sim.model)
    # the same model from scratch (every hull recomputed) is identical
    sim.bodies.clear_hull_cache()
    pos, quat = sim.grain_poses()
    vel, avel = sim.grain_velocities()
    sim._build(pos, quat, vel, avel, sim.wall_positions(), np.zeros(NWALLS))
    assert R.HULL_STATS["computed"] - c0 == 3 + sum(len(p) for p in sim.bodies.pieces if p)
    fresh = _arrays(sim.model)
    for k in CONVEX_ARRAYS:
        np.testing.assert_array_equal(cached[k], fresh[k], err_msg=k)
    # and each cached hull equals a fresh computation of its vertices (host float64 data)
    for row, pcs in enumerate(sim.bodies.pieces):
        for (v, _f), h in zip(pcs or [], sim.bodies.piece_hulls(row)):
            ref = R.piece_hull_data(v)
            np.testing.assert_allclose(h.vertices, ref.vertices, rtol=0, atol=1e-12 * D)
            np.testing.assert_allclose(h.face_planes, ref.face_planes, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(h.edges, ref.edges)


def test_new_body_hulls_and_changed_pieces():
    """Hulls handed in with a NewBody are used as they are; a row whose pieces were replaced
    gets fresh hull data (the cache is keyed by the vertex arrays themselves)."""
    sim, rng = _assembly(n_convex=1)
    bt = sim.bodies
    row = int(np.flatnonzero(bt.radius > 0)[0])
    kid = _convex(rng, 0.3 * D, sim.grain_poses()[0][row])
    kid.hulls = [R.piece_hull_data(v) for v, _f in kid.pieces]
    c0 = R.HULL_STATS["computed"]
    new = sim.replace_bodies({int(bt.ids[row]): [kid]})
    assert R.HULL_STATS["computed"] == c0
    nrow = sim.bodies.row_of(new[int(bt.ids[row])][0])
    assert sim.bodies.piece_hulls(nrow)[0] is kid.hulls[0]
    with pytest.raises(Exception, match="one hull per piece"):
        NewBody(position=np.zeros(3), volume=1e-9, inertia_per_density=np.eye(3), pieces=kid.pieces, hulls=[])
    v, f = sim.bodies.pieces[nrow][0]
    sim.bodies.pieces[nrow] = [(v * 0.9, f)]
    h = sim.bodies.piece_hulls(nrow)[0]
    assert R.HULL_STATS["computed"] == c0 + 1
    assert h.volume == pytest.approx(kid.hulls[0].volume * 0.9**3, rel=1e-9)


def test_restored_snapshot_continues_bitwise(device):
    """A snapshot restored into a fresh Simulation (hull data restored from the snapshot) steps like the original
    (cached hulls): the cache changes nothing in the model."""
    sim, _rng = _assembly(device)
    for _ in range(3):
        sim.step()
    snap = sim.snapshot()
    sim2, _ = _assembly(device, n_convex=0)
    sim2.restore(snap)
    for k in CONVEX_ARRAYS:
        np.testing.assert_array_equal(getattr(sim.model, k).numpy(), getattr(sim2.model, k).numpy(), err_msg=k)
    for s in (sim, sim2):
        for _ in range(5):
            s.step()
    np.testing.assert_array_equal(sim.state.body_q.numpy(), sim2.state.body_q.numpy())
    np.testing.assert_array_equal(sim.reaction, sim2.reaction)


def test_host_views_copy_what_is_asked(device):
    sim, _rng = _assembly(device, spacing=0.999)  # touching spheres: contacts
    for _ in range(2):
        sim.step()
    full = sim.contacts.numpy()
    view = sim.contacts_numpy()
    assert view["count"] == full["count"] > 0
    assert not dict.__contains__(view, "normal")  # nothing copied before it is read
    for k in ("body_a", "body_b", "force", "point"):
        np.testing.assert_array_equal(view[k], full[k])
    assert not dict.__contains__(view, "normal")
    assert set(view.keys()) == set(full.keys())
    idx = np.array([0, full["count"] - 1, 1])
    np.testing.assert_array_equal(sim.gather_contacts("point", idx), full["point"][idx])
    rows = np.array([4, 0, 7])
    pos, quat = sim.grain_poses()
    p2, q2 = sim.grain_poses(rows)
    np.testing.assert_array_equal(p2, pos[rows])
    np.testing.assert_array_equal(q2, quat[rows])
    assert sim.grain_poses(np.zeros(0, int))[0].shape == (0, 3)
    # the screening's per-grain loads without the points, then the candidates' points gathered
    from coupling.breakage.screening import grain_contact_forces

    with_pts = grain_contact_forces(view, n_walls=NWALLS, n_grains=len(sim.bodies))
    no_pts = grain_contact_forces(view, n_walls=NWALLS, n_grains=len(sim.bodies), points=False)
    assert no_pts.point is None
    np.testing.assert_array_equal(no_pts.max_force, with_pts.max_force)
    for row in np.flatnonzero(with_pts.count)[:5]:
        np.testing.assert_array_equal(sim.gather_contacts("point", no_pts.contacts_of(row)), with_pts.of(row)[0])
    sim.step()
    with pytest.raises(RuntimeError, match="earlier step"):
        view["normal"]
    np.testing.assert_array_equal(view["force"], full["force"])  # what was read stays readable


def test_collision_uses_the_step_dt(device):
    """A sphere at 20 m/s, 0.1 mm from a wall (2 mm per step at dt = 1e-5 s, 4x the static
    margin): the swept margin gives a speculative contact before it reaches the wall, so it
    stops at the wall instead of entering it by most of a step."""
    import warp as wp

    r = 0.5 * D
    sp = Specimen(
        positions=np.array([[r + 1e-4, 2 * D, 2 * D]]),
        diameters=np.array([D]),
        wall_position=np.array([0, 4 * D, 0, 4 * D, 0, 4 * D]),
    )
    sim = Simulation.from_specimen(_scene(device), sp, device=device)
    sim.swept_margin = True
    v = sim.state.body_v.numpy()
    v[NWALLS] = [-20.0, 0.0, 0.0]
    sim.state.body_v.assign(wp.array(v, dtype=wp.vec3, device=sim.device))
    sim.step()
    assert sim.contacts_numpy()["count"] >= 1
    x = sim.grain_poses()[0][0, 0]
    assert x > r - 1e-6  # without the sweep: x = r + 1e-4 - 2e-4 = r - 0.1 mm
    # default (swept_margin None): swept once the model holds convex bodies (fragments)
    sim = Simulation.from_specimen(_scene(device), sp, device=device)
    assert sim.swept_margin is None
    box = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-r, r)]) * [0.5, 1.0, 1.0]
    kid = _body_of([box], np.array([0.5 * r + 1e-4, 2 * D, 2 * D]))  # a face 0.1 mm from the wall
    sim.replace_bodies({int(sim.bodies.ids[0]): [kid]})
    xmin0 = kid.pieces[0][0][:, 0].min()
    v = sim.state.body_v.numpy()
    v[NWALLS] = [-20.0, 0.0, 0.0]
    sim.state.body_v.assign(wp.array(v, dtype=wp.vec3, device=sim.device))
    sim.step()
    # stopped at the wall (without the sweep its lowest vertex ends 0.1 mm inside it)
    assert sim.grain_poses()[0][0, 0] + xmin0 > -1e-6


def test_decomposition_time_limit_falls_back_to_the_hull(monkeypatch):
    import coacd

    from coupling.breakage.pd_exchange import FragmentPoints, grain_lattice
    from coupling.breakage.replacement import ReplacementOptions, children_from_fragments
    from geometry.decompose import convex_decomposition
    from geometry.fragments import fragment_polyhedron

    d = 1.6e-3
    V = math.pi / 6 * d**3
    pts, h = grain_lattice(volume=V, spacing_ratio=0.12, radius=0.5 * d)
    L = (pts[:, 0] < 0) | (pts[:, 1] < 0)
    fr = FragmentPoints(points=pts[L], spacing=h, volume=np.count_nonzero(L) * h**3)
    fs = fragment_polyhedron(fr.points, h)
    monkeypatch.setattr(coacd, "run_coacd", lambda *a, **k: time.sleep(60))  # a CoACD that never ends
    t0 = time.perf_counter()
    mesh = fs.surface_mesh(smoothing_iterations=15)
    res = convex_decomposition(mesh, threshold=0.1, time_limit=0.5, target_volume=fr.volume)
    assert time.perf_counter() - t0 < 10.0
    assert res.fallback and "time limit" in res.message
    assert len(res.pieces) == 1 and res.pieces[0].is_convex
    assert res.total_volume == pytest.approx(fr.volume, rel=1e-9)
    # through the breakage geometry: the concave fragment becomes one convex body, flagged
    kids = children_from_fragments(
        [fr],
        parent_position=np.zeros(3),
        parent_orientation=np.array([0, 0, 0, 1.0]),
        parent_volume=V,
        parent_gc=15.0,
        parent_radius=0.5 * d,
        options=ReplacementOptions(decomposition_time_limit=0.5),
    )
    assert len(kids) == 1 and kids[0].decomposition_fallback and len(kids[0].pieces) == 1
    assert kids[0].material_volume == pytest.approx(fr.volume, rel=1e-12)
    # the CoACD process is gone: a real decomposition in a child works right after
    monkeypatch.undo()
    ok = convex_decomposition(mesh, threshold=0.1, time_limit=30.0, target_volume=fr.volume)
    assert not ok.fallback and len(ok.pieces) >= 2
