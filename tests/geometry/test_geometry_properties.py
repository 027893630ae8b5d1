"""geometry.properties: mass properties and shape measures against analytic values."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geometry.checks import ConfigError
from geometry.mesh import box_mesh, sphere_mesh
from geometry.properties import (
    convexity,
    equivalent_diameter,
    mass_properties,
    principal_sizes,
    shape_measures,
    sieve_size,
    sphericity,
)

TETRA_V = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
TETRA_F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])


def _tetra():
    m = trimesh.Trimesh(TETRA_V, TETRA_F, process=False)
    if m.volume < 0:
        m.invert()
    return m


def test_sphericity_of_sphere_cube_tetrahedron():
    s = shape_measures(sphere_mesh(1.0e-3, subdivisions=3))
    assert s["sphericity"] >= 0.99
    cube = shape_measures(box_mesh([2e-3, 2e-3, 2e-3]))
    assert cube["sphericity"] == pytest.approx((np.pi / 6.0) ** (1.0 / 3.0), rel=1e-12)  # 0.806
    assert cube["sphericity"] == pytest.approx(0.806, rel=0.01)
    tet = shape_measures(_tetra())
    assert tet["sphericity"] == pytest.approx(0.671, rel=0.01)
    # regular tetrahedron of edge a: V = a³/(6√2), A = √3 a² → Ψ = (π/(6√3))^(1/3)·... = 0.67113
    a = np.sqrt(8.0)
    exact = (36 * np.pi * (a**3 / (6 * np.sqrt(2))) ** 2) ** (1 / 3) / (np.sqrt(3) * a * a)
    assert tet["sphericity"] == pytest.approx(exact, rel=1e-12)
    assert tet["equivalent_diameter"] == pytest.approx((6 * (8 / 3) / np.pi) ** (1 / 3), rel=1e-12)


def test_box_mass_properties_analytic():
    a, b, c = 1.0e-3, 2.0e-3, 3.5e-3
    centre = np.array([0.1, -0.2, 0.05])
    mp = mass_properties(box_mesh([a, b, c], center=centre))
    v = a * b * c
    assert mp.volume == pytest.approx(v, rel=1e-6)
    assert mp.area == pytest.approx(2 * (a * b + b * c + a * c), rel=1e-6)
    np.testing.assert_allclose(mp.centroid, centre, rtol=0, atol=1e-9)
    expected = v / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(mp.inertia, expected, rtol=1e-6, atol=1e-6 * expected.max())
    np.testing.assert_allclose(mp.principal_moments, np.sort(np.diag(expected)), rtol=1e-6)
    # axes: smallest moment about the longest side (z)
    assert abs(mp.principal_axes[2, 0]) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.det(mp.principal_axes) == pytest.approx(1.0)
    np.testing.assert_allclose(principal_sizes(box_mesh([a, b, c])), [c, b, a], rtol=1e-9)
    assert sieve_size(box_mesh([a, b, c])) == pytest.approx(b, rel=1e-9)


def test_sphere_mass_properties_analytic():
    r = 0.85e-3
    mp = mass_properties(sphere_mesh(2 * r, subdivisions=4))
    v = 4.0 / 3.0 * np.pi * r**3
    assert mp.volume == pytest.approx(v, rel=0.01)
    assert mp.area == pytest.approx(4 * np.pi * r * r, rel=0.01)
    np.testing.assert_allclose(mp.inertia, np.eye(3) * 0.4 * v * r * r, rtol=0.01, atol=0.01 * 0.4 * v * r * r)
    assert equivalent_diameter(mp.volume) == pytest.approx(2 * r, rel=0.01)


def test_point_principal_sizes_and_convexity():
    h = 1e-4
    g = np.stack(np.meshgrid(np.arange(10), np.arange(4), np.arange(2), indexing="ij"), -1).reshape(-1, 3) * h
    np.testing.assert_allclose(principal_sizes(g, cell_size=h), [10 * h, 4 * h, 2 * h], rtol=1e-9)
    # L-shaped prism (2x2 square minus one quadrant): V/V_hull = 3 / 3.5
    Lm = _l_prism()
    assert Lm.is_watertight
    assert mass_properties(Lm).volume == pytest.approx(3.0, rel=1e-12)
    assert convexity(Lm) == pytest.approx(3.0 / 3.5, rel=1e-9)
    assert convexity(box_mesh([1, 2, 3])) == pytest.approx(1.0, rel=1e-12)


def _l_prism() -> trimesh.Trimesh:
    """Closed L-shaped prism (unit thickness) from six quads of the outline plus two caps."""
    poly = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)
    verts = np.vstack([np.column_stack([poly, np.zeros(6)]), np.column_stack([poly, np.ones(6)])])
    cap = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]  # fan from vertex 0 is valid: the L is star-shaped from 0
    faces = [[f[0], f[2], f[1]] for f in cap] + [[f[0] + 6, f[1] + 6, f[2] + 6] for f in cap]
    for i in range(6):
        j = (i + 1) % 6
        faces += [[i, j, j + 6], [i, j + 6, i + 6]]
    m = trimesh.Trimesh(verts, np.array(faces), process=False)
    if m.volume < 0:
        m.invert()
    return m


def test_sphericity_input_checks():
    with pytest.raises(ConfigError):
        sphericity(0.0, 1.0)
    with pytest.raises(ConfigError):
        equivalent_diameter(-1.0)


_bodies = {"box": box_mesh([1.0e-3, 1.7e-3, 0.6e-3]), "tetra": _tetra(), "L": _l_prism()}


@settings(max_examples=40, deadline=None)
@given(
    name=st.sampled_from(sorted(_bodies)),
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    shift=st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3),
)
def test_mass_properties_invariant_under_rigid_motion(name, quat, shift):
    base = _bodies[name]
    R = Rotation.from_quat(np.asarray(quat) / np.linalg.norm(quat)).as_matrix()
    t = np.asarray(shift)
    moved = trimesh.Trimesh(base.vertices @ R.T + t, base.faces, process=False)
    a, b = mass_properties(base), mass_properties(moved)
    scale = float(np.ptp(base.vertices, axis=0).max())
    assert b.volume == pytest.approx(a.volume, rel=1e-9)
    assert b.area == pytest.approx(a.area, rel=1e-9)
    np.testing.assert_allclose(b.centroid, R @ a.centroid + t, atol=1e-9 * scale + 1e-12)
    np.testing.assert_allclose(b.inertia, R @ a.inertia @ R.T, atol=1e-8 * np.abs(a.inertia).max())
    np.testing.assert_allclose(
        b.principal_moments, a.principal_moments, rtol=1e-8, atol=1e-10 * a.principal_moments.max()
    )
    sa, sb = shape_measures(base), shape_measures(moved)
    assert sb["sphericity"] == pytest.approx(sa["sphericity"], rel=1e-9)
    assert sb["convexity"] == pytest.approx(sa["convexity"], rel=1e-7)
    if name != "tetra":  # the regular tetrahedron's inertia is isotropic: its principal axes are arbitrary
        np.testing.assert_allclose(sb["principal_sizes"], sa["principal_sizes"], rtol=1e-6)
