"""Broad phase and exact sphere–sphere / sphere–plane narrow phase against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from nscd.collision import CollisionPipeline
from nscd.model import BODY_KINEMATIC, ModelBuilder


def _random_spheres(rng, n, box):
    pos = rng.uniform(0.0, box, size=(n, 3))
    radii = rng.uniform(0.5e-3, 1.0e-3, size=n)
    return pos, radii


def test_sphere_pairs_match_brute_force(device, rng):
    """Every pair with gap = |c_b − c_a| − r_a − r_b < margin is found exactly once, with the
    exact gap, unit normal a → b and the midpoint between the surfaces."""
    n, box, margin = 400, 0.02, 1.0e-4
    pos, radii = _random_spheres(rng, n, box)
    b = ModelBuilder()
    b.add_spheres(positions=pos, radii=radii, density=2650.0)
    model = b.finalize(device)
    pipeline = CollisionPipeline(model, margin=margin)
    contacts = pipeline.collide(model.state(), pipeline.contacts())
    c = contacts.numpy()
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) - radii[:, None] - radii[None]
    iu = np.triu_indices(n, 1)
    expected = {(int(i), int(j)) for i, j in zip(*iu) if d[i, j] < margin}
    found = list(zip(c["shape_a"].tolist(), c["shape_b"].tolist()))
    assert len(found) == len(set(found))
    assert set(found) == expected
    assert len(expected) > 50
    a, bb = c["shape_a"], c["shape_b"]
    np.testing.assert_allclose(c["gap"], d[a, bb], atol=2e-8)
    nrm = (pos[bb] - pos[a]) / np.linalg.norm(pos[bb] - pos[a], axis=1)[:, None]
    np.testing.assert_allclose(c["normal"], nrm, atol=1e-5)
    mid = pos[a] + nrm * (radii[a] + 0.5 * d[a, bb])[:, None]
    np.testing.assert_allclose(c["point"], mid, atol=1e-7)


def test_sphere_plane_contacts(device, rng):
    """Tilted plane: gap = (c − p0)·n − r, normal = −n (sphere → plane), plane is shape b."""
    n, margin = 200, 2.0e-4
    pos, radii = _random_spheres(rng, n, 0.01)
    nrm = np.array([0.3, -0.2, 1.0])
    nrm /= np.linalg.norm(nrm)
    p0 = np.array([0.005, 0.005, 0.004])
    b = ModelBuilder()
    b.add_spheres(positions=pos, radii=radii, density=2650.0)
    wall = b.add_wall(point=p0, normal=nrm)
    model = b.finalize(device)
    pipeline = CollisionPipeline(model, margin=margin)
    c = pipeline.collide(model.state(), pipeline.contacts()).numpy()
    gap = (pos - p0) @ nrm - radii
    plane_contacts = c["shape_b"] == model.shape_count - 1
    assert set(c["shape_a"][plane_contacts].tolist()) == set(np.nonzero(gap < margin)[0].tolist())
    assert (c["body_b"][plane_contacts] == wall).all()
    a = c["shape_a"][plane_contacts]
    np.testing.assert_allclose(c["gap"][plane_contacts], gap[a], atol=2e-8)
    np.testing.assert_allclose(c["normal"][plane_contacts], np.broadcast_to(-nrm, (a.size, 3)), atol=1e-6)


def test_compound_and_kinematic_pairs_are_skipped(device):
    """Shapes of one body never collide; two walls never collide with each other."""
    b = ModelBuilder()
    body = b.add_body(position=(0, 0, 0), mass=1.0, inertia=(1, 1, 1))
    b.add_shapes_sphere(bodies=[body, body], radii=[0.01, 0.01], offsets=[[0, 0, 0], [0.015, 0, 0]])
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1), flags=BODY_KINEMATIC)
    b.add_wall(point=(0, 0, 0), normal=(1, 0, 0), flags=BODY_KINEMATIC)
    model = b.finalize(device)
    pipeline = CollisionPipeline(model, margin=0.001)
    c = pipeline.collide(model.state(), pipeline.contacts()).numpy()
    pairs = set(zip(c["shape_a"].tolist(), c["shape_b"].tolist()))
    assert pairs == {(0, 2), (1, 2), (0, 3)}  # both spheres touch the floor, sphere 0 the x wall


@pytest.mark.parametrize("n", [3000])
def test_broadphase_scales_to_many_bodies(device, rng, n):
    """Dense random cloud: the pair count equals the brute-force count (grid misses nothing)."""
    box = 0.03
    pos, radii = _random_spheres(rng, n, box)
    b = ModelBuilder()
    b.add_spheres(positions=pos, radii=radii, density=2650.0)
    model = b.finalize(device)
    pipeline = CollisionPipeline(model, margin=0.0)
    c = pipeline.collide(model.state(), pipeline.contacts())
    from scipy.spatial import cKDTree

    tree = cKDTree(pos)
    cand = tree.query_pairs(2.0e-3, output_type="ndarray")
    d = np.linalg.norm(pos[cand[:, 0]] - pos[cand[:, 1]], axis=1) - radii[cand[:, 0]] - radii[cand[:, 1]]
    assert c.contact_count() == int((d < 0.0).sum())
