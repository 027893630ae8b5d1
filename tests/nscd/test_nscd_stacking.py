"""Convex bodies under the PGS solver: a resting column of cubes, a cube on an incline.

Uses the convex narrow phase of :mod:`nscd.convex` (multi-point face manifolds).
"""

from __future__ import annotations

import numpy as np
import pytest

from nscd.collision import CollisionPipeline
from nscd.model import ModelBuilder, convex_hull_data, hull_mass_properties
from nscd.solver import SolverOptions, SolverPGS

G = 9.81


def _cube(side):
    h = 0.5 * side
    return convex_hull_data(np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)]))


def _add_cubes(b, hull, positions, density):
    vol, _, inertia = hull_mass_properties(hull)
    n = len(positions)
    ids = b.add_bodies(
        positions=positions, masses=np.full(n, density * vol), inertias=np.broadcast_to(density * inertia, (n, 3, 3))
    )
    b.add_shapes_convex(bodies=ids, hulls=[hull] * n)
    return ids


def _simulate(model, steps, dt, *, state=None, **options):
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity, options=SolverOptions(**options))
    state = state or model.state()
    for _ in range(steps):
        pipeline.collide(state, contacts, dt=dt, check=False)
        solver.step(state, state, contacts, dt)
    pipeline.check_overflow(contacts)
    return state, contacts, solver


def test_column_of_ten_cubes_stays_at_rest(device):
    """Ten 1 mm cubes (paper density and dt) stacked face to face on a plane: after 10,000
    steps every cube has moved < 1e-4 of its size and has not rotated; the plane carries the
    column's weight."""
    s = 1.0e-3
    hull = _cube(s)
    b = ModelBuilder(friction=[[0.3, 0.0], [0.0, 0.0]])
    pos = np.array([[0.0, 0.0, 0.5 * s + k * s] for k in range(10)])
    _add_cubes(b, hull, pos, 79500.0)
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    state, contacts, solver = _simulate(model, 10000, 1.0e-5, iterations=300, tolerance=1e-7)
    q = state.body_q.numpy()[:10]
    assert np.all(np.isfinite(q))
    assert np.abs(q[:, :3] - pos).max() < 1e-4 * s
    assert np.abs(np.abs(q[:, 6]) - 1.0).max() < 1e-6
    weight = model.body_mass[:10].sum() * G
    assert solver.wall_reactions(contacts, [floor])[0, 2] == pytest.approx(-weight, rel=1e-3)


@pytest.mark.parametrize("angle_deg, slides", [(12.0, False), (22.0, True)])
def test_cube_on_incline_slides_above_friction_angle(device, angle_deg, slides):
    """A cube on a plane with μ = 0.3 (friction angle atan 0.3 = 16.7°) under gravity tilted
    by θ: below the friction angle it sticks (moves < 1e-4 of its size), above it slides with
    the block-on-incline acceleration a = g (sin θ − μ cos θ), within 1 %.

    While sliding, the cone complementarity relaxation (Anitescu & Tasora) lets a sliding
    contact separate at u_n = μ‖u_t‖; with the φ/h bias the gap settles at φ ≈ μ‖u_t‖h (a
    known O(h) artifact, 3e-8 m at the paper's h = 1e-5 s and 1 cm/s). The test bounds it."""
    mu, s, dt, steps = 0.3, 0.01, 1.0e-3, 300
    th = np.radians(angle_deg)
    b = ModelBuilder(gravity=(G * np.sin(th), 0.0, -G * np.cos(th)), friction=[[mu, mu], [mu, mu]])
    _add_cubes(b, _cube(s), [[0.0, 0.0, 0.5 * s]], 2650.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    state, _, _ = _simulate(model, steps, dt, iterations=200, tolerance=1e-9)
    q = state.body_q.numpy()[0]
    v = state.body_v.numpy()[0]
    assert np.all(np.isfinite(q))
    lift = q[2] - 0.5 * s
    assert -1e-4 * s < lift < 1.2 * mu * np.linalg.norm(v[:2]) * dt + 1e-5 * s  # stays on the plane
    assert abs(q[1]) < 1e-6 * s
    if slides:
        a = G * (np.sin(th) - mu * np.cos(th))
        assert v[0] == pytest.approx(a * steps * dt, rel=1e-2)
        assert np.abs(state.body_w.numpy()[0]).max() < 1e-3  # slides flat, no tumbling
    else:
        assert abs(q[0]) < 1e-4 * s
        assert np.abs(v).max() < 1e-5
