"""ModelBuilder: batch building, validation messages, state carry-over by key."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.checks import ConfigError
from nscd.model import (
    BODY_FORCE_CONTROLLED,
    BODY_KINEMATIC,
    SHAPE_PLANE,
    SHAPE_SPHERE,
    ModelBuilder,
    carry_state,
    convex_hull_data,
    hull_mass_properties,
)


def test_spheres_mass_properties_and_arrays(device):
    """m = ρ 4/3 π r³, I = 2/5 m r²; walls are kinematic (inverse mass 0) planes."""
    b = ModelBuilder()
    ids = b.add_spheres(positions=[[0, 0, 1], [0, 0, 2]], radii=[0.5, 0.25], density=1000.0)
    wall = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    m = b.finalize(device)
    assert m.body_count == 3 and m.shape_count == 3
    np.testing.assert_allclose(m.body_mass[ids], 1000.0 * 4 / 3 * np.pi * np.array([0.5, 0.25]) ** 3)
    np.testing.assert_allclose(m.body_inertia[0], 0.4 * m.body_mass[0] * 0.25 * np.eye(3))
    assert m.body_inv_mass.numpy()[wall] == 0.0
    assert m.body_flags.numpy()[wall] == BODY_KINEMATIC
    assert list(m.shape_type.numpy()) == [SHAPE_SPHERE, SHAPE_SPHERE, SHAPE_PLANE]
    assert m.pair_friction(0, 1) == pytest.approx(0.3) and m.pair_friction(0, 2) == 0.0


def test_plane_orientation_maps_z_to_normal(device):
    b = ModelBuilder()
    b.add_wall(point=(1, 2, 3), normal=(0, -1, 0))
    m = b.finalize(device)
    import warp as wp

    X = m.shape_transform.numpy()[0]
    q = wp.quat(*X[3:])
    n = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))
    np.testing.assert_allclose(np.array(n), [0, -1, 0], atol=1e-6)


def test_bad_input_messages():
    b = ModelBuilder()
    with pytest.raises(ConfigError, match=r"masses\[0\].*\(0, inf\)"):
        b.add_bodies(positions=[[0, 0, 0]], masses=[0.0], inertias=[[1, 1, 1]])
    with pytest.raises(ConfigError, match="radii"):
        b.add_spheres(positions=[[0, 0, 0]], radii=-1.0, density=1.0)
    with pytest.raises(ConfigError, match="density"):
        b.add_spheres(positions=[[0, 0, 0]], radii=1.0, density=0.0)
    with pytest.raises(ConfigError, match="flags"):
        b.add_bodies(positions=[[0, 0, 0]], masses=[1.0], inertias=[[1, 1, 1]], flags=[7])
    with pytest.raises(ConfigError, match="body indices"):
        b.add_shapes_sphere(bodies=[3], radii=[1.0])
    with pytest.raises(ConfigError, match=r"friction\[0\]\[1\]"):
        b.set_friction(0, 1, -0.1)
    with pytest.raises(ConfigError, match="symmetric"):
        ModelBuilder(friction=[[0.3, 0.1], [0.2, 0.0]])
    with pytest.raises(ConfigError, match="positive definite"):
        b.add_bodies(positions=[[0, 0, 0]], masses=[1.0], inertias=[[1, -1, 1]])


def test_flat_convex_shape_rejected():
    with pytest.raises(ConfigError, match="4 non-coplanar"):
        convex_hull_data(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0.5, 0.5, 0]], float))
    with pytest.raises(ConfigError, match="at least 4"):
        convex_hull_data(np.eye(3))


def test_cube_hull_mass_properties():
    """Unit cube: V = 1, I = 1/6 per unit density about the centroid."""
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    vol, c, inertia = hull_mass_properties(convex_hull_data(v))
    assert vol == pytest.approx(1.0)
    np.testing.assert_allclose(c, 0.0, atol=1e-12)
    np.testing.assert_allclose(inertia, np.eye(3) / 6.0, atol=1e-12)


def test_rebuild_80000_bodies_is_fast_and_carries_state(device, rng):
    """80,000 spheres build through the batch API (numpy only; the build time is in
    benchmarks/bench_nscd.py); carry_state copies poses/velocities of surviving bodies by
    key after a rebuild that drops, reorders and adds bodies."""
    n = 80000
    pos = rng.uniform(0, 0.1, size=(n, 3))
    b = ModelBuilder()
    b.add_spheres(positions=pos, radii=rng.uniform(2e-4, 5e-4, n), density=79500.0, keys=np.arange(n) * 3)
    m1 = b.finalize(device)
    assert m1.body_count == n
    s1 = m1.state()
    v = rng.normal(size=(n, 3)).astype(np.float32)
    s1.body_v.assign(v)
    # rebuild: drop body 5, add two new bodies with new keys, reorder
    keep = np.delete(np.arange(n), 5)[::-1]
    b2 = ModelBuilder()
    b2.add_spheres(
        positions=np.vstack([pos[keep], [[1, 1, 1], [2, 2, 2]]]),
        radii=3e-4,
        density=79500.0,
        keys=np.r_[keep * 3, [1, 4]],
    )
    m2 = b2.finalize(device)
    s2 = m2.state()
    matched = carry_state(m1, s1, m2, s2)
    assert matched.size == n - 1
    np.testing.assert_array_equal(s2.body_v.numpy()[: n - 1], v[keep])
    np.testing.assert_array_equal(s2.body_v.numpy()[n - 1 :], 0.0)


def test_force_controlled_wall_mask(device):
    b = ModelBuilder()
    w = b.add_wall(point=(0, 0, 0), normal=(1, 0, 0), flags=BODY_FORCE_CONTROLLED, mass=2.0, dof_mask=(1, 0, 0))
    m = b.finalize(device)
    np.testing.assert_array_equal(m.body_dof_mask.numpy()[w], [1, 0, 0])
    assert m.body_inv_mass.numpy()[w] == pytest.approx(0.5)
