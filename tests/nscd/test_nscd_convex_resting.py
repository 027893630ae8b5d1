"""General convex polyhedra (fragment-like hulls) resting face to face under the PGS solver.

Proves that the clipped multi-point manifolds of nscd.convex hold irregular polyhedra at rest
(a single contact point per pair would let them rock). Uses nscd.collision / nscd.solver.
"""

from __future__ import annotations

import numpy as np

from nscd.collision import CollisionPipeline
from nscd.convex import build_convex_hull
from nscd.model import ModelBuilder, hull_mass_properties
from nscd.solver import SolverOptions, SolverPGS

G = 9.81


def _slab_fragment(rng, size, height, n=60):
    """An irregular convex polyhedron with flat bottom (z = 0) and top (z = height) faces,
    vertices relative to its centroid; returns (hull, centroid height above its bottom)."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = size * rng.uniform(0.35, 0.5, n)
    z = np.where(rng.random(n) < 0.5, 0.0, height)
    z[rng.random(n) < 0.3] = rng.uniform(0.2, 0.8) * height
    p = np.c_[rad * np.cos(ang), rad * np.sin(ang), z]
    hull = build_convex_hull(p, max_vertices=32)
    _, centroid, _ = hull_mass_properties(hull)
    hull = build_convex_hull(hull.vertices - centroid, max_vertices=32)
    return hull, float(centroid[2])


def test_stack_of_irregular_fragments_stays_at_rest(device, rng):
    """Three irregular 1 mm fragments (~20–32 hull vertices, polygon faces) stacked face to face
    on a wall, paper density and dt: after 10,000 steps each has moved < 1e-4 of its size and
    turned < 1e-4 rad; the wall carries the stack's weight (0.1 %)."""
    s, h, rho, dt = 1.0e-3, 0.6e-3, 79500.0, 1.0e-5
    b = ModelBuilder(friction=[[0.3, 0.0], [0.0, 0.0]])
    pos = []
    z0 = 0.0
    hulls = []
    for _ in range(3):
        hull, cz = _slab_fragment(rng, s, h)
        hulls.append(hull)
        pos.append([0.0, 0.0, z0 + cz])
        z0 += h
    pos = np.asarray(pos)
    for hull, p in zip(hulls, pos):
        vol, _, inertia = hull_mass_properties(hull)
        body = b.add_body(position=p, mass=rho * vol, inertia=rho * inertia)
        b.add_shape_convex(body=body, hull=hull)
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    assert all(20 <= hh.vertex_count <= 32 for hh in hulls)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = SolverPGS(
        model, contact_capacity=pipeline.contact_capacity, options=SolverOptions(iterations=300, tolerance=1e-7)
    )
    state = model.state()
    for _ in range(10_000):
        pipeline.collide(state, contacts, check=False)
        solver.step(state, state, contacts, dt)
    pipeline.check_overflow(contacts)
    q = state.body_q.numpy()[:3]
    assert np.all(np.isfinite(q))
    assert np.abs(q[:, :3] - pos).max() < 1e-4 * s
    angle = 2.0 * np.arccos(np.clip(np.abs(q[:, 6]), 0.0, 1.0))
    assert angle.max() < 1e-4
    r = contacts.numpy()
    per_pair = np.unique(np.c_[r["shape_a"], r["shape_b"]], axis=0, return_counts=True)[1]
    assert len(per_pair) == 3 and np.all(per_pair >= 3)  # face manifolds, not single points
    weight = model.body_mass[:3].sum() * G
    assert abs(solver.wall_reactions(contacts, [floor])[0, 2] + weight) < 1e-3 * weight
