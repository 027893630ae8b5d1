"""Property-based tests (hypothesis) for geometry and the Coulomb cone projection (issue 8).

Geometry: box mass properties against the analytic formulas under any rigid motion;
fragment bodies keep the material volume and their convexity hull is never smaller than
the material; lattice counts of cell-aligned boxes are exact.

Cone: ``nscd.solver_kernels.project_cone`` (a ``wp.func``) is called through a tiny kernel
defined here. For K = {(γ_n, γ_t): ‖γ_t‖ ≤ μ γ_n} the Euclidean projection p = Π_K(x) is
characterised by p ∈ K, x − p ∈ K° (polar cone: ‖(x−p)_t‖ ≤ −(x−p)_n / μ) and
p·(x − p) = 0 (Moreau); from it: idempotence and p closest among points of K. Tolerances
are float32: 1e-5 relative to |x|.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry.fragments import fragment_polyhedron, voxel_surface
from geometry.lattice import lattice_points
from geometry.mesh import box_mesh
from geometry.properties import mass_properties
from nscd.solver_kernels import project_cone

wp.config.quiet = True
wp.init()

SETTINGS = settings(max_examples=40, deadline=None)
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


# ----------------------------------------------------------------------------- cone projection


@wp.kernel
def _project_kernel(g: wp.array(dtype=wp.vec3), mu: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = project_cone(g[i], mu[i])


def project(g, mu) -> np.ndarray:
    """Π_K row by row on the cpu device (float32), g (n, 3), mu (n,)."""
    g = np.asarray(g, dtype=np.float32).reshape(-1, 3)
    mu = np.broadcast_to(np.asarray(mu, dtype=np.float32), (len(g),)).copy()
    ga = wp.array(g, dtype=wp.vec3, device="cpu")
    ma = wp.array(mu, dtype=wp.float32, device="cpu")
    out = wp.zeros(len(g), dtype=wp.vec3, device="cpu")
    wp.launch(_project_kernel, dim=len(g), inputs=[ga, ma], outputs=[out], device="cpu")
    return out.numpy().astype(np.float64)


def _in_cone(p, mu, tol):
    return np.linalg.norm(p[:, 1:], axis=1) <= mu * p[:, 0] + tol


vec = st.tuples(finite, finite, finite)
mus = st.floats(min_value=0.0, max_value=2.0)


@SETTINGS
@given(x=vec, mu=mus)
def test_projection_is_in_the_cone_and_idempotent(x, mu):
    x = np.array([x])
    tol = 1e-5 * (1.0 + np.linalg.norm(x))
    p = project(x, mu)
    assert np.all(np.isfinite(p))
    assert _in_cone(p, mu, tol).all()
    assert p[0, 0] >= -tol
    np.testing.assert_allclose(project(p, mu), p, atol=tol)


@SETTINGS
@given(x=vec, mu=mus)
def test_projection_satisfies_moreau_decomposition(x, mu):
    """x − p in the polar cone and orthogonal to p: p is the Euclidean projection."""
    x = np.array([x], dtype=np.float64)
    scale = 1.0 + np.linalg.norm(x)
    p = project(x, mu)
    r = x.astype(np.float32).astype(np.float64) - p
    assert abs(float(p[0] @ r[0])) <= 1e-5 * scale * scale
    # polar cone K° = {(a, b): μ‖b‖ ≤ −a}
    assert mu * np.linalg.norm(r[0, 1:]) <= -r[0, 0] + 1e-5 * scale


@SETTINGS
@given(x=vec, mu=st.floats(min_value=0.01, max_value=2.0), seed=st.integers(0, 2**31 - 1))
def test_projection_is_the_closest_point_of_the_cone(x, mu, seed):
    """No point of the cone (200 random ones, some on its surface) is closer to x than Π_K(x)."""
    x = np.array([x], dtype=np.float64)
    scale = 1.0 + np.linalg.norm(x)
    p = project(x, mu)[0]
    rng = np.random.default_rng(seed)
    gn = rng.uniform(0.0, 2.0 * scale, 200)
    ang = rng.uniform(0.0, 2 * np.pi, 200)
    rad = mu * gn * np.where(rng.random(200) < 0.5, 1.0, rng.random(200))
    y = np.column_stack([gn, rad * np.cos(ang), rad * np.sin(ang)])
    y = np.vstack([y, p + 1e-3 * scale * rng.normal(size=(20, 3))])
    y = y[_in_cone(y, mu, 0.0)]
    d_p = np.linalg.norm(x[0] - p)
    d_y = np.linalg.norm(x[0] - y, axis=1)
    assert np.all(d_p <= d_y + 1e-5 * scale)


def test_projection_special_cases():
    """Inside → unchanged; polar cone → 0; μ = 0 → (max(γ_n, 0), 0, 0); γ_t = 0 axis."""
    mu = 0.5
    g = np.array([[1.0, 0.3, -0.2], [-1.0, 0.1, 0.1], [-2.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 4.0]])
    p = project(g, mu)
    np.testing.assert_allclose(p[0], g[0], rtol=1e-6)
    np.testing.assert_allclose(p[1], 0.0, atol=1e-7)
    np.testing.assert_allclose(p[2], 0.0, atol=1e-7)
    np.testing.assert_allclose(p[3], g[3], rtol=1e-6)
    # (0, 3, 4): |t| = 5 → γ_n' = (μ·5 + 0)/(μ²+1) = 2, γ_t' = μ·2 = 1 along (3, 4)/5
    np.testing.assert_allclose(p[4], [2.0, 0.6, 0.8], rtol=1e-6)
    p0 = project(g, 0.0)
    np.testing.assert_allclose(p0, np.column_stack([np.maximum(g[:, 0], 0.0), np.zeros(5), np.zeros(5)]), atol=1e-7)


# ----------------------------------------------------------------------------- geometry

quats = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)
ext = st.floats(min_value=1e-4, max_value=5e-3)


@SETTINGS
@given(a=ext, b=ext, c=ext, q=quats, shift=st.tuples(*[st.floats(-1e-2, 1e-2)] * 3))
def test_box_mass_properties_analytic_under_rigid_motion(a, b, c, q, shift):
    """V = abc, A = 2(ab+bc+ca), principal moments V(b²+c²)/12 ... (rel 1e-9), centroid = shift."""
    mesh = box_mesh((a, b, c))
    q = np.asarray(q) / np.linalg.norm(q)
    T = trimesh.transformations.quaternion_matrix([q[3], q[0], q[1], q[2]])
    T[:3, 3] = shift
    mesh.apply_transform(T)
    mp = mass_properties(mesh)
    v = a * b * c
    assert mp.volume == pytest.approx(v, rel=1e-9)
    assert mp.area == pytest.approx(2 * (a * b + b * c + c * a), rel=1e-9)
    np.testing.assert_allclose(mp.centroid, shift, atol=1e-9 * max(a, b, c) + 1e-15)
    expect = np.sort([v * (b * b + c * c) / 12, v * (a * a + c * c) / 12, v * (a * a + b * b) / 12])
    np.testing.assert_allclose(mp.principal_moments, expect, rtol=1e-7, atol=1e-12 * expect.max())
    axes = mp.principal_axes
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0, abs=1e-9)


cells = st.lists(
    st.tuples(st.integers(0, 5), st.integers(0, 5), st.integers(0, 3)), min_size=1, max_size=60, unique=True
)


@SETTINGS
@given(ijk=cells, h=st.floats(5e-5, 2e-4), offset=st.tuples(*[st.floats(-1e-3, 1e-3)] * 3))
def test_fragment_body_keeps_material_volume_and_hull_covers_it(ijk, h, offset):
    """Any set of lattice cells: body volume = n h³ (rel 1e-9); convexity in (0, 1], i.e. the
    hull volume ≥ the material volume; body convex and watertight; d_eq from n h³."""
    pts = np.asarray(ijk, dtype=np.float64) * h + np.asarray(offset)
    shape = fragment_polyhedron(pts, h)
    n = len(pts)
    assert shape.material_volume == pytest.approx(n * h**3, rel=1e-12)
    assert shape.hull.volume == pytest.approx(n * h**3, rel=1e-9)
    assert 0.0 < shape.convexity <= 1.0 + 1e-12
    assert shape.hull_volume >= shape.material_volume * (1 - 1e-12)
    assert shape.hull.is_watertight and shape.hull.is_convex
    assert shape.equivalent_diameter == pytest.approx((6 * n * h**3 / np.pi) ** (1 / 3), rel=1e-12)
    mp = mass_properties(shape.hull)
    assert np.all(np.isfinite(mp.inertia)) and np.all(mp.principal_moments > 0)


@SETTINGS
@given(ijk=cells)
def test_voxel_surface_volume_counts_cells(ijk):
    """The voxel surface of any cell set is watertight with volume (n + filled) h³."""
    h = 1e-4
    mesh, filled = voxel_surface(np.asarray(ijk), h)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx((len(ijk) + filled) * h**3, rel=1e-9)


@SETTINGS
@given(
    n=st.tuples(st.integers(1, 7), st.integers(1, 7), st.integers(1, 7)),
    k=st.tuples(*[st.integers(-5, 5)] * 3),
    h=st.floats(1e-5, 1e-3),
)
def test_lattice_count_of_a_cell_aligned_box_is_exact(n, k, h):
    """A box covering exactly nx·ny·nz lattice cells (corners on cell corners) holds exactly
    nx·ny·nz points, all strictly inside, and n h³ equals its volume."""
    n = np.asarray(n)
    lo = np.asarray(k) * h
    mesh = box_mesh(n * h, center=lo + 0.5 * n * h)
    pts = lattice_points(mesh, h)
    assert len(pts) == int(np.prod(n))
    assert np.all(pts > lo) and np.all(pts < lo + n * h)
    assert len(pts) * h**3 == pytest.approx(mesh.volume, rel=1e-9)
