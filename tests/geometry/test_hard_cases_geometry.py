"""Hard geometric inputs (issue 8): thin slivers, near-flat and degenerate fragments,
degenerate hulls, CoACD failures.

Each case either gives a body of the right (material) volume with finite mass properties,
or a :class:`geometry.checks.ConfigError` whose message says what is wrong with the input.
Analytic answers: the cell hull of a row/slab/box of lattice points is the box of its cells,
volume n·h³, inertia per unit density V (a² + b²)/12 about the centroid.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from geometry.checks import ConfigError
from geometry.decompose import convex_decomposition
from geometry.fragments import fragment_polyhedron, voxel_surface
from geometry.lattice import lattice_points
from geometry.mesh import box_mesh, sphere_mesh
from geometry.properties import mass_properties

H = 1.0e-4  # lattice spacing (m)


def _grid(nx, ny, nz, h=H):
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    return np.column_stack([i.ravel(), j.ravel(), k.ravel()]).astype(np.float64) * h


def _box_inertia(a, b, c):
    v = a * b * c
    return np.sort(np.array([b * b + c * c, a * a + c * c, a * a + b * b]) * v / 12.0)


@pytest.mark.parametrize(
    "dims, degenerate",
    [
        ((1, 1, 1), True),  # a single point
        ((2, 1, 1), True),  # two points
        ((12, 1, 1), True),  # needle (collinear)
        ((10, 10, 1), True),  # one-layer plate (coplanar)
        ((20, 2, 1), True),  # flat sliver of two rows (coplanar)
        ((30, 3, 2), False),  # thin sliver with volume, aspect 15
        ((16, 12, 2), False),  # near-flat plate, aspect 8
    ],
)
def test_sliver_and_flat_fragments_are_their_cell_box(dims, degenerate):
    """Row, slab and sliver fragments: the convex body is the box of their cells, volume n h³
    exactly (rel 1e-9), inertia that of the box (rel 1e-6), convexity 1, centroid at the mean
    of the points."""
    pts = _grid(*dims) + np.array([3.1e-3, -2.0e-3, 0.7e-3])
    shape = fragment_polyhedron(pts, H)
    n = len(pts)
    assert shape.degenerate is degenerate
    assert shape.material_volume == pytest.approx(n * H**3, rel=1e-12)
    mp = mass_properties(shape.hull)
    assert mp.volume == pytest.approx(n * H**3, rel=1e-9)
    assert shape.convexity == pytest.approx(1.0, abs=1e-9)
    assert shape.hull_volume == pytest.approx(n * H**3, rel=1e-9)
    np.testing.assert_allclose(mp.centroid, pts.mean(axis=0), atol=1e-9 * H)
    a, b, c = (d * H for d in dims)
    np.testing.assert_allclose(mp.principal_moments, _box_inertia(a, b, c), rtol=1e-6)
    assert shape.hull.is_watertight and shape.hull.is_convex
    assert np.all(np.isfinite(shape.hull.vertices))
    ps = shape.principal_sizes()
    np.testing.assert_allclose(ps, sorted((a, b, c), reverse=True), rtol=1e-9)


def test_square_rod_principal_sizes_are_bounded():
    """A rod of square cross-section has two equal principal moments, so its cross axes are
    any pair in that plane: the reported cross extents lie between the side a and the
    diagonal √2·a (documented in docs/hard_cases.md), the long extent is exact."""
    shape = fragment_polyhedron(_grid(30, 2, 2), H)
    ps = shape.principal_sizes()
    assert ps[0] == pytest.approx(30 * H, rel=1e-9)
    assert np.all(ps[1:] >= 2 * H * (1 - 1e-9)) and np.all(ps[1:] <= 2 * H * np.sqrt(2) * (1 + 1e-9))


def test_degenerate_fragment_decompose_falls_back_to_hull():
    """A flat fragment is never sent to CoACD: decompose() returns its box, flagged."""
    shape = fragment_polyhedron(_grid(8, 8, 1), H)
    res = shape.decompose()
    assert res.fallback and "degenerate" in res.message
    assert len(res.pieces) == 1
    assert res.total_volume == pytest.approx(64 * H**3, rel=1e-9)


def test_tilted_flat_fragment_off_lattice():
    """A one-layer plate rotated off the lattice axes (no lattice fit): the body is the hull of
    its rotated cells, its volume still n h³, convexity ≤ 1 and finite."""
    rot = trimesh.transformations.rotation_matrix(0.37, [1.0, 2.0, 0.5])[:3, :3]
    pts = _grid(9, 7, 1) @ rot.T
    shape = fragment_polyhedron(pts, H)
    assert shape.degenerate
    assert shape.hull.volume == pytest.approx(63 * H**3, rel=1e-9)
    assert 0.0 < shape.convexity <= 1.0


@pytest.mark.parametrize(
    "verts, words",
    [
        (np.zeros((0, 3)), "at least 4"),
        (np.eye(3), "at least 4"),
        (np.zeros((6, 3)), "coincide"),
        (np.outer(np.arange(6.0), [1.0, 2.0, 3.0]) * 1e-4, "collinear"),
        (np.column_stack([np.cos(np.arange(8.0)), np.sin(np.arange(8.0)), np.zeros(8)]) * 1e-3, "coplanar"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.nan]], dtype=float), "NaN"),
        (np.ones((4, 2)), "(n, 3)"),
    ],
)
def test_degenerate_convex_shapes_raise_clear_errors(verts, words):
    """nscd refuses a convex shape without volume, naming the reason (coplanar/collinear/...)."""
    from nscd.convex import build_convex_hull

    with pytest.raises(ConfigError, match="grain 7") as exc:
        build_convex_hull(verts, name="grain 7")
    assert words in str(exc.value)


def test_nearly_flat_convex_shape_is_accepted_with_exact_mass():
    """A plate of aspect 1000 (1 mm × 1 mm × 1 µm) is a valid convex body: volume and
    inertia from nscd match the box within 1e-9 / 1e-6."""
    from nscd.model import convex_hull_data, hull_mass_properties

    a, b, c = 1e-3, 1e-3, 1e-6
    v = np.array([[x, y, z] for x in (-a / 2, a / 2) for y in (-b / 2, b / 2) for z in (-c / 2, c / 2)])
    hull = convex_hull_data(v)
    vol, cen, inertia = hull_mass_properties(hull)
    assert vol == pytest.approx(a * b * c, rel=1e-9)
    np.testing.assert_allclose(cen, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(inertia)), _box_inertia(a, b, c), rtol=1e-6)


def test_flat_mesh_mass_properties_error():
    """A closed but flat mesh (two coincident triangles) encloses no volume: ConfigError."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 1]])
    with pytest.raises(ConfigError, match="no volume"):
        mass_properties((v, f))


def test_fragment_bad_points_errors():
    with pytest.raises(ConfigError, match="non-empty"):
        fragment_polyhedron(np.zeros((0, 3)), H)
    with pytest.raises(ConfigError, match="NaN"):
        fragment_polyhedron(np.array([[0.0, 0.0, np.inf]]), H)
    with pytest.raises(ConfigError, match="spacing"):
        fragment_polyhedron(np.zeros((3, 3)), 0.0)


def test_lattice_of_a_grain_smaller_than_the_spacing_is_empty():
    """A 0.5 h sphere away from lattice points gets 0 points (documented: an empty (0, 3) array),
    and PD refuses to build a grain from it with a clear error."""
    pts = lattice_points(sphere_mesh(0.5 * H, subdivisions=1), H, origin=(0.5 * H, 0.5 * H, 0.5 * H))
    assert pts.shape == (0, 3)
    from pd.model import HORIZON_RATIO, Material, ModelBuilder

    b = ModelBuilder()
    with pytest.raises(ConfigError, match=r"grain has 0 material points; spacing = 0.0001 m is too coarse"):
        b.add_grain(pts, spacing=H, horizon=HORIZON_RATIO * H, material=Material())
        b.finalize("cpu")


def _l_mesh():
    ijk = np.array([[i, j, k] for i in range(6) for j in range(6) for k in range(3) if i < 2 or j < 2])
    mesh, _ = voxel_surface(ijk, H)
    return mesh, len(ijk)


def test_coacd_raising_falls_back_to_hull(monkeypatch):
    """CoACD raising (monkeypatched) → the convex hull, fallback=True, message names the
    failure, volume rescaled to the target exactly."""
    import coacd

    def boom(*_a, **_k):
        raise RuntimeError("simulated CoACD crash")

    monkeypatch.setattr(coacd, "run_coacd", boom)
    mesh, n = _l_mesh()
    res = convex_decomposition(mesh, target_volume=n * H**3)
    assert res.fallback
    assert "simulated CoACD crash" in res.message
    assert len(res.pieces) == 1 and res.pieces[0].is_convex
    assert res.total_volume == pytest.approx(n * H**3, rel=1e-9)


@pytest.mark.parametrize(
    "parts",
    [
        [],  # nothing returned
        [(np.zeros((3, 3)), np.array([[0, 1, 2]]))],  # a triangle: no volume
        [(np.full((5, 3), np.nan), np.zeros((0, 3), dtype=int))],  # garbage vertices
    ],
)
def test_coacd_returning_unusable_parts_falls_back(monkeypatch, parts):
    import coacd

    monkeypatch.setattr(coacd, "run_coacd", lambda *_a, **_k: parts)
    mesh, n = _l_mesh()
    res = convex_decomposition(mesh, target_volume=n * H**3)
    assert res.fallback and "no usable piece" in res.message
    assert res.total_volume == pytest.approx(n * H**3, rel=1e-9)


def test_coacd_import_failure_falls_back(monkeypatch):
    """coacd missing (import raises) is handled like a CoACD failure."""
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *a, **k):
        if name == "coacd":
            raise ImportError("no coacd here")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    mesh, n = _l_mesh()
    res = convex_decomposition(mesh)
    assert res.fallback and "no coacd here" in res.message
    assert res.total_volume == pytest.approx(n * H**3, rel=1e-9)


def test_decomposition_bad_input_errors():
    with pytest.raises(ConfigError, match="threshold"):
        convex_decomposition(box_mesh((1e-3, 1e-3, 1e-3)), threshold=0.0)
    v = np.zeros((3, 3))
    with pytest.raises(ConfigError, match="zero extent"):
        convex_decomposition((v, np.array([[0, 1, 2]])), target_volume=1e-9)
