"""geometry.fragments and geometry.decompose: PD fragments → convex bodies / convex pieces."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from geometry.checks import ConfigError
from geometry.decompose import convex_decomposition
from geometry.fragments import fragment_polyhedron, lattice_convexity, simplify_convex, voxel_surface
from geometry.lattice import lattice_points
from geometry.mesh import sphere_mesh

H = 1.0e-4  # lattice spacing, m


def _grid(nx, ny, nz):
    return np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)


def _l_cells(size=19, arm=7, thickness=3):
    return np.array([c for c in _grid(size, size, thickness) if c[0] < arm or c[1] < arm])


def test_lattice_cube_is_convex_with_exact_volume():
    pts = _grid(6, 5, 4) * H + np.array([0.3e-3, -0.1e-3, 2e-3])
    f = fragment_polyhedron(pts, H)
    n = len(pts)
    assert f.material_volume == pytest.approx(n * H**3, rel=1e-12)
    assert f.convexity == pytest.approx(1.0, abs=1e-9)
    assert f.hull_volume == pytest.approx(n * H**3, rel=1e-9)
    assert f.hull.volume == pytest.approx(n * H**3, rel=1e-9)
    assert f.hull.is_watertight and f.hull.is_convex
    # the body is exactly the box of the cells
    np.testing.assert_allclose(f.hull.bounds, [pts.min(0) - H / 2, pts.max(0) + H / 2], atol=1e-12)
    assert f.equivalent_diameter == pytest.approx((6 * n * H**3 / np.pi) ** (1 / 3), rel=1e-12)
    assert f.is_convex() and not f.degenerate and f.convexity_method == "lattice"


def test_l_shape_convexity_matches_analytic():
    size, arm = 19, 7
    cells = _l_cells(size, arm)
    f = fragment_polyhedron(cells * H, H)
    analytic = (size**2 - (size - arm) ** 2) / (size**2 - 0.5 * (size - arm) ** 2)  # area / hull area = 0.751
    assert f.convexity == pytest.approx(analytic, rel=0.05)
    assert f.hull_volume == pytest.approx(f.material_volume / f.convexity, rel=1e-12)
    assert f.hull.volume == pytest.approx(f.material_volume, rel=1e-9)
    assert f.hull.is_convex
    # d_eq = 2.4 mm > 1 mm and convexity < 0.85: decomposed in the paper's rule
    assert not f.is_convex()
    assert f.is_convex(small_diameter=3e-3)
    surf = f.surface_mesh()
    assert surf.is_watertight and surf.is_winding_consistent
    assert surf.volume == pytest.approx(f.material_volume, rel=1e-12)


def test_l_shape_decomposition_volume_and_pieces():
    f = fragment_polyhedron(_l_cells() * H, H)
    result = f.decompose(threshold=0.05, seed=0)
    assert not result.fallback
    assert len(result.pieces) >= 2
    assert result.total_volume == pytest.approx(f.material_volume, rel=1e-9)
    for p in result.pieces:
        assert p.is_watertight and p.is_convex and p.volume > 0
        assert len(p.vertices) <= 48  # max_piece_vertices default
    # the pieces cover the L, not its hull: few of their vertices lie in the missing quadrant
    verts = np.vstack([p.vertices for p in result.pieces]) / H
    inside_notch = (verts[:, 0] > 7.5) & (verts[:, 1] > 7.5)
    assert inside_notch.mean() < 0.1


def test_convex_decomposition_generic_mesh_target_volume():
    surf, filled = voxel_surface(_l_cells(12, 4, 2), 1.0)
    assert filled == 0
    result = convex_decomposition(surf, threshold=0.05, target_volume=123.0, max_pieces=4)
    assert 0 < len(result.pieces) <= 4
    assert result.total_volume == pytest.approx(123.0, rel=1e-9)
    with pytest.raises(ConfigError, match="threshold"):
        convex_decomposition(surf, threshold=5.0)


@pytest.mark.parametrize(
    "cells",
    [
        np.array([[0, 0, 0]]),
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]]),
        _grid(5, 4, 1),  # coplanar
        _grid(6, 1, 1),  # collinear
        np.array([[0, 0, 0], [1, 1, 0]]),  # cells touching along an edge
        np.array([c for c in _grid(5, 5, 1) if c[0] < 2 or c[1] < 2]),  # flat L
    ],
    ids=["one", "three", "coplanar", "collinear", "diagonal", "flat-L"],
)
def test_degenerate_fragments_do_not_crash(cells):
    pts = cells * H + 1e-3
    f = fragment_polyhedron(pts, H)
    n = len(cells)
    assert f.degenerate or n >= 4
    assert 0 < f.convexity <= 1.0
    assert f.hull.volume == pytest.approx(n * H**3, rel=1e-9)
    assert f.hull.is_watertight
    surf = f.surface_mesh()
    assert surf.is_watertight and surf.volume == pytest.approx(n * H**3, rel=1e-12)
    r = f.decompose()
    assert r.total_volume == pytest.approx(n * H**3, rel=1e-9)
    if n <= 6 and cells[:, 1].max() == 0:  # a row of cells is a box
        assert f.convexity == pytest.approx(1.0, abs=1e-12)


def test_flat_l_uses_cell_hull_convexity():
    cells = np.array([c for c in _grid(4, 4, 1) if c[0] < 2 or c[1] < 2])  # 12 cells, hull of cells 14
    f = fragment_polyhedron(cells * H, H)
    assert f.degenerate and f.convexity_method == "cells"
    assert f.convexity == pytest.approx(12.0 / 14.0, rel=1e-9)


def test_sphere_fragment_vertex_budget_and_deformed_points(rng):
    d = 1.0e-3
    h = 0.055 * d
    pts = lattice_points(sphere_mesh(d), h)
    f = fragment_polyhedron(pts, h, max_hull_vertices=32)
    assert f.convexity == pytest.approx(1.0, abs=0.02)
    assert len(f.hull.vertices) <= 32
    assert f.hull.volume == pytest.approx(len(pts) * h**3, rel=1e-9)
    # the simplified body still spans the grain in every direction
    assert np.ptp(f.hull.vertices, axis=0).min() > 0.9 * d
    # deformed configuration: small random displacements keep the lattice match
    moved = pts + rng.normal(scale=0.05 * h, size=pts.shape) + 1.0e-2
    g = fragment_polyhedron(moved, h)
    assert g.convexity_method == "lattice"
    assert g.convexity == pytest.approx(f.convexity, abs=1e-12)
    # heavily distorted points: continuous fallback, no crash
    sheared = pts.copy()
    sheared[:, 0] += 0.8 * pts[:, 2]
    s = fragment_polyhedron(sheared, h)
    assert s.convexity_method == "cells" and 0.5 < s.convexity <= 1.0
    with pytest.raises(ConfigError):
        s.surface_mesh()
    assert s.decompose().fallback


def test_simplify_convex_keeps_extremes():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    sel = simplify_convex(v, 40)
    assert 4 <= len(sel) <= 40
    assert trimesh.Trimesh(sel).convex_hull.volume > 0.75 * (4 / 3) * np.pi


def test_bad_input_messages():
    with pytest.raises(ConfigError, match="spacing"):
        fragment_polyhedron(np.zeros((3, 3)), 0.0)
    with pytest.raises(ConfigError, match="points"):
        fragment_polyhedron(np.zeros((0, 3)), H)
    with pytest.raises(ConfigError, match="max_hull_vertices"):
        fragment_polyhedron(_grid(2, 2, 2) * H, H, max_hull_vertices=3)


def test_lattice_convexity_of_lattice_ball_is_one():
    ijk = np.rint(lattice_points(sphere_mesh(12.0), 1.0) - 0.5).astype(int)
    conv, n_hull = lattice_convexity(ijk)
    assert conv == pytest.approx(1.0, abs=0.01)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.2, 0.8))
def test_voxel_surface_watertight_exact_volume(seed, fill):
    occ = np.random.default_rng(seed).random((5, 5, 4)) < fill
    cells = np.argwhere(occ)
    if len(cells) == 0:
        cells = np.zeros((1, 3), dtype=int)
    mesh, filled = voxel_surface(cells, 0.5)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx((len(cells) + filled) * 0.125, rel=1e-12)
    assert filled == 0


def test_coacd_failure_falls_back_to_hull(monkeypatch):
    import coacd

    def broken(*args, **kwargs):
        raise RuntimeError("simulated CoACD crash")

    monkeypatch.setattr(coacd, "run_coacd", broken)
    f = fragment_polyhedron(_l_cells(10, 4, 2) * H, H)
    r = f.decompose()
    assert r.fallback and "simulated CoACD crash" in r.message
    assert len(r.pieces) == 1 and r.pieces[0].is_convex
    assert r.total_volume == pytest.approx(f.material_volume, rel=1e-9)
    monkeypatch.setattr(coacd, "run_coacd", lambda *a, **k: [])
    r = convex_decomposition(f.surface_mesh(), target_volume=f.material_volume)
    assert r.fallback and "no usable piece" in r.message


def test_fragment_sphericity_and_sizes():
    d = 1.7e-3
    h = 0.055 * d
    f = fragment_polyhedron(lattice_points(sphere_mesh(d), h), h)
    assert f.sphericity() == pytest.approx(1.0, abs=0.03)
    assert f.sphericity(surface="hull") == pytest.approx(1.0, abs=0.03)
    assert f.sphericity(surface="voxel") == pytest.approx(0.67, abs=0.02)  # staircase area of the cells
    box = fragment_polyhedron(_grid(10, 6, 3) * H, H)
    assert box.sphericity(surface="hull") == pytest.approx(
        (36 * np.pi * (180 * H**3) ** 2) ** (1 / 3) / (2 * (60 + 18 + 30) * H * H), rel=1e-9
    )
    np.testing.assert_allclose(box.principal_sizes(), [10 * H, 6 * H, 3 * H], rtol=1e-9)
    with pytest.raises(ConfigError, match="surface"):
        f.sphericity(surface="bogus")
