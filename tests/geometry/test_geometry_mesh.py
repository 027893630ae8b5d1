"""geometry.mesh and geometry.lattice: loading, generators, lattice points inside meshes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from geometry.checks import ConfigError
from geometry.lattice import lattice_indices, lattice_points
from geometry.mesh import box_mesh, load_mesh, sphere_mesh


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (Van Oosterom–Strackee solid angles / 4π): 1 inside, 0 outside."""
    tri = np.asarray(mesh.triangles)
    out = np.zeros(len(points))
    for start in range(0, len(points), 512):
        p = points[start : start + 512]
        a, b, c = (tri[None, :, k, :] - p[:, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
        den += np.einsum("pfi,pfi->pf", c, a) * lb
        out[start : start + 512] = 2.0 * np.arctan2(num, den).sum(axis=1) / (4.0 * np.pi)
    return out


@pytest.mark.parametrize("ratio", [0.055, 0.03])
def test_sphere_lattice_count_and_symmetry(ratio):
    d = 1.7e-3
    h = ratio * d
    mesh = sphere_mesh(d, subdivisions=3)
    pts = lattice_points(mesh, h)
    expected = np.pi / 6.0 * (d / h) ** 3
    assert abs(len(pts) / expected - 1.0) < 0.03
    # symmetric under each reflection x_k -> -x_k
    key = {tuple(np.rint(p / h * 2).astype(int)) for p in pts}
    for k in range(3):
        mirrored = pts.copy()
        mirrored[:, k] *= -1
        assert {tuple(np.rint(p / h * 2).astype(int)) for p in mirrored} == key
    np.testing.assert_allclose(pts.mean(axis=0), 0.0, atol=1e-12 * d)
    if ratio > 0.05:
        _check_against_face_planes(mesh, pts, d, h)


def _check_against_face_planes(mesh, pts, d, h):
    """Exact for a convex polyhedron: a grid point is returned iff it is inside every face plane."""
    m = int(np.ceil(d / h)) // 2 + 1
    grid = np.stack(np.meshgrid(*[np.arange(-m, m) + 0.5] * 3, indexing="ij"), axis=-1).reshape(-1, 3) * h
    offsets = np.einsum("fi,fi->f", mesh.face_normals, mesh.triangles[:, 0])
    inside = np.all(grid @ mesh.face_normals.T < offsets, axis=1)
    assert len(pts) == int(inside.sum())
    got = {tuple(np.rint(p / h * 2).astype(int)) for p in pts}
    assert got == {tuple(np.rint(p / h * 2).astype(int)) for p in grid[inside]}


def test_lattice_matches_brute_force_on_box_and_torus():
    h = 0.1
    box = box_mesh([1.05, 0.73, 0.52], center=(0.011, -0.02, 0.03))
    pts = lattice_points(box, h)
    g = lattice_indices(pts, h)
    # analytic count: lattice points (i + 1/2) h inside [lo, hi]
    lo, hi = box.bounds
    n_axis = [int(np.floor(hi[k] / h - 0.5) - np.ceil(lo[k] / h - 0.5) + 1) for k in range(3)]
    assert len(pts) == np.prod(n_axis)
    np.testing.assert_allclose(pts, (g + 0.5) * h, atol=1e-12)
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.45, major_sections=32, minor_sections=16)
    ht = 0.2
    tp = lattice_points(torus, ht)
    axes = [np.arange(-8, 8) + 0.5, np.arange(-8, 8) + 0.5, np.arange(-3, 3) + 0.5]  # torus |z| <= 0.45
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) * ht
    w = winding_number(torus, grid)
    assert np.all((w > 0.99) | (w < 0.01))  # no grid point on the surface
    inside = grid[w > 0.5]
    assert len(tp) == len(inside) > 0
    assert {tuple(k) for k in np.rint(tp / ht * 2).astype(int)} == {
        tuple(k) for k in np.rint(inside / ht * 2).astype(int)
    }
    # the hole of the torus is empty
    assert not np.any(np.linalg.norm(tp[:, :2], axis=1) < 0.55)


def test_lattice_custom_origin_and_bad_spacing():
    pts = lattice_points(box_mesh([1.0, 1.0, 1.0]), 0.25, origin=(0.0, 0.0, 0.0))
    # lattice through the origin: 3 interior planes per axis; the nodes on the faces (±0.5)
    # are surface points and may go either way, so count only strictly interior nodes
    interior = pts[np.all(np.abs(pts) < 0.5 - 1e-9, axis=1)]
    assert len(interior) == 3**3
    assert np.all(np.abs(pts) <= 0.5 + 1e-12)
    np.testing.assert_allclose(np.rint(pts / 0.25) * 0.25, pts, atol=1e-12)
    with pytest.raises(ConfigError, match="spacing"):
        lattice_points(box_mesh([1.0, 1.0, 1.0]), -1.0)


def test_load_mesh_roundtrip_and_errors(tmp_path):
    path = tmp_path / "grain.obj"
    sphere_mesh(1e-3, subdivisions=2).export(path)
    mesh = load_mesh(path)
    assert mesh.is_watertight and mesh.volume > 0
    with pytest.raises(ConfigError, match="missing.stl"):
        load_mesh(tmp_path / "missing.stl")
    open_mesh = trimesh.creation.box()
    open_mesh.update_faces(np.arange(len(open_mesh.faces) - 2))
    bad = tmp_path / "open_box.stl"
    open_mesh.export(bad)
    with pytest.raises(ConfigError, match="open_box.stl.*not watertight"):
        load_mesh(bad)
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh\n")
    with pytest.raises(ConfigError, match="junk.stl"):
        load_mesh(junk)


def test_sphere_mesh_checks():
    with pytest.raises(ConfigError, match="diameter"):
        sphere_mesh(0.0)
    m = sphere_mesh(2.0, subdivisions=3)
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 1.0, rtol=1e-12)
