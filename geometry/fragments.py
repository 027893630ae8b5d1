"""PD fragments (point sets on the lattice) → rigid-body shapes.

A fragment is n material points of one connected component, each owning a lattice cell of
volume h³, so its material volume is V = n·h³. From the points this module builds

- the **convex body**: the convex hull of the points' cells (Minkowski sum of the point
  hull with the cube [−h/2, h/2]³ — for a lattice box exactly the box of its cells),
  optionally simplified to a vertex budget, then scaled about its centroid so its volume
  equals V exactly;
- the **convexity** V / V_hull (see :func:`fragment_polyhedron` for the discrete definition);
- a watertight **surface mesh** of the union of the cells (voxel boundary) for CoACD.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError

from geometry.checks import ConfigError, check_positive, check_range
from geometry.properties import equivalent_diameter

__all__ = ["FragmentShape", "fragment_polyhedron", "simplify_convex", "voxel_surface", "lattice_convexity"]

_CUBE_CORNERS = np.array(
    [[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)], dtype=np.float64
)


def _hull_or_none(points: np.ndarray):
    """scipy ConvexHull of points, or None for degenerate sets (< 4 points, coplanar, collinear)."""
    if len(points) < 4:
        return None
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0 or sv[2] <= 1e-9 * sv[0]:
        return None
    try:
        return ConvexHull(points)
    except QhullError:
        return None


def _convex_mesh(points: np.ndarray) -> trimesh.Trimesh:
    """Outward-oriented convex hull mesh (triangles of qhull facets) of a non-degenerate point set."""
    hull = ConvexHull(points)
    simplices = hull.simplices.copy()
    tri = points[simplices]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    simplices[flip] = simplices[flip][:, ::-1]
    used, faces = np.unique(simplices, return_inverse=True)
    return trimesh.Trimesh(vertices=points[used], faces=faces.reshape(-1, 3), process=False)


def _scale_to_volume(mesh: trimesh.Trimesh, volume: float) -> trimesh.Trimesh:
    """Scale ``mesh`` about its centroid so its volume is ``volume``: x' = c + s (x − c), s = (V/V₀)^(1/3)."""
    c = mesh.center_mass
    s = (volume / mesh.volume) ** (1.0 / 3.0)
    verts = c + s * (np.asarray(mesh.vertices) - c)
    return trimesh.Trimesh(vertices=verts, faces=np.asarray(mesh.faces), process=False)


def simplify_convex(vertices: np.ndarray, max_vertices: int) -> np.ndarray:
    """Subset (≤ max_vertices, ≥ 4) of the convex hull vertices of ``vertices`` keeping its shape.

    Support-point selection: for K directions on a Fibonacci sphere the vertex farthest
    along each is kept; K is bisected for the largest vertex count ≤ ``max_vertices``. The
    result spans the body in every sampled direction (no long axis is lost).
    """
    check_range("max_hull_vertices", max_vertices, low=4, integer=True)
    pts = np.asarray(vertices, dtype=np.float64)
    hull = _hull_or_none(pts)
    if hull is None:
        return pts
    hv = pts[hull.vertices]
    if len(hv) <= max_vertices:
        return hv
    c = hv.mean(axis=0)
    r = hv - c

    def support(k: int) -> np.ndarray:
        i = np.arange(k) + 0.5
        phi = np.arccos(1.0 - 2.0 * i / k)
        theta = np.pi * (1.0 + 5.0**0.5) * i
        d = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
        return np.unique(np.argmax(r @ d.T, axis=0))

    lo, hi = 4, 8 * max_vertices
    best = support(lo)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        sel = support(mid)
        if len(sel) <= max_vertices:
            lo, best = mid, sel
        else:
            hi = mid - 1
    out = hv[best]
    if _hull_or_none(out) is None:  # pathological: keep the 4+ most spread vertices
        out = hv[: max(4, max_vertices)]
    return out


def lattice_convexity(ijk: np.ndarray) -> tuple[float, int] | None:
    """Discrete convexity n / N_hull of integer lattice cells ``ijk`` (n, 3).

    N_hull = number of lattice sites inside (or on) the convex hull of the n sites. 1 for any
    lattice-convex set (a box, a lattice ball); for an L-shape it tends to the continuum
    area ratio. Returns ``(convexity, N_hull)`` or None when the hull is degenerate.
    """
    ijk = np.asarray(ijk, dtype=np.int64)
    pts = ijk.astype(np.float64)
    hull = _hull_or_none(pts)
    if hull is None:
        return None
    eq = hull.equations  # (F, 4): n·x + d ≤ 0 inside
    lo, hi = ijk.min(axis=0), ijk.max(axis=0)
    tol = 1e-9 * max(1.0, float(np.abs(hi - lo).max()))
    # per (x, y) column the hull is an interval in z: count its integer sites
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    gx, gy = gx.ravel().astype(np.float64), gy.ravel().astype(np.float64)
    rhs = -(eq[:, 3][None, :] + gx[:, None] * eq[:, 0][None, :] + gy[:, None] * eq[:, 1][None, :])  # nz z <= rhs
    nz = eq[:, 2]
    up, down, flat = nz > 1e-12, nz < -1e-12, np.abs(nz) <= 1e-12
    zmax = np.min(rhs[:, up] / nz[up], axis=1) if np.any(up) else np.full(len(gx), np.inf)
    zmin = np.max(rhs[:, down] / nz[down], axis=1) if np.any(down) else np.full(len(gx), -np.inf)
    ok = np.all(rhs[:, flat] >= -tol, axis=1) if np.any(flat) else np.ones(len(gx), dtype=bool)
    zmax = np.minimum(zmax, hi[2])
    zmin = np.maximum(zmin, lo[2])
    n_col = np.floor(zmax + tol) - np.ceil(zmin - tol) + 1
    count = int(np.sum(np.where(ok, np.maximum(n_col, 0), 0)))
    count = max(count, len(ijk))
    return len(ijk) / count, count


def voxel_surface(ijk: np.ndarray, spacing: float, origin=None, *, max_fill: int = 64):
    """Watertight surface of the union of lattice cells ``ijk`` (n, 3) int of size h.

    Returns ``(mesh, filled)``: the closed triangle mesh of the cell union (cell of index i
    occupies origin + (i ± 1/2)·h) and the number of extra cells that had to be filled.
    Cells touching only along an edge are separated by duplicating the edge's vertices (each
    cell keeps its own copy; where that fails, each empty cell keeps its own copy), which
    makes every edge shared by exactly two faces. Where both fail, one empty cell at that
    edge is filled; ``filled`` counts them (usually 0), and the mesh volume is
    (n + filled)·h³ exactly.
    """
    check_positive("spacing", spacing)
    h = float(spacing)
    origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    ijk = np.unique(np.asarray(ijk, dtype=np.int64).reshape(-1, 3), axis=0)
    if len(ijk) == 0:
        raise ConfigError("voxel_surface: empty cell set")
    base = ijk.min(axis=0) - 2
    occ = np.zeros(tuple(ijk.max(axis=0) - base + 3), dtype=bool)
    occ[tuple((ijk - base).T)] = True
    filled = 0
    flipped: set[tuple[int, int]] = set()
    for _ in range(4 * max_fill + 4):
        verts, faces, bad_edges = _voxel_boundary(occ, flipped)
        if not bad_edges:
            break
        fresh = [e for e in bad_edges if e[2] not in flipped]
        if fresh:  # first try pairing the faces of these edges by empty cell instead
            flipped.update(e[2] for e in fresh)
            continue
        if filled >= max_fill:
            raise ConfigError(f"voxel_surface: could not make a watertight surface after filling {filled} cells")
        # both pairings fail: fill one empty cell of the first self-touching edge
        axis, corner, key = bad_edges[0]
        flipped.discard(key)
        b, c = (axis + 1) % 3, (axis + 2) % 3
        for db, dc in ((-1, -1), (-1, 0), (0, -1), (0, 0)):
            cell = np.array(corner)
            cell[b] += db
            cell[c] += dc
            if not occ[tuple(cell)]:
                occ[tuple(cell)] = True
                filled += 1
                break
    # cell index i spans [i - 1/2, i + 1/2]; grid corner g of occ-array corresponds to index g + base - 1/2
    positions = (verts + base - 0.5) * h + origin
    mesh = trimesh.Trimesh(vertices=positions, faces=faces, process=False)
    return mesh, filled


def _voxel_boundary(occ: np.ndarray, flipped=frozenset()):
    """Boundary quads of a boolean grid → (corner coords (V,3) float, faces (F,3), bad edges).

    Faces meeting at an edge shared by four faces are paired by their solid cell, or, for
    edges in ``flipped`` (keys ``(lo, hi)`` of grid-corner ids), by their empty cell.
    Bad edges (still shared by ≠ 2 faces) are returned as ``(axis, low corner, key)``.
    """
    dims = np.array(occ.shape)
    quads, cells, empties = [], [], []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        for s in (1, -1):
            nb = np.roll(occ, -s, axis=a)
            exposed = np.argwhere(occ & ~nb)
            if len(exposed) == 0:
                continue
            offs = np.zeros((4, 3), dtype=np.int64)
            # corners in (b, c): CCW seen from +a since e_b × e_c = e_a
            offs[:, b] = [0, 1, 1, 0]
            offs[:, c] = [0, 0, 1, 1]
            offs[:, a] = 1 if s > 0 else 0
            if s < 0:
                offs = offs[::-1]
            quads.append(exposed[:, None, :] + offs[None, :, :])
            cells.append(exposed)
            step = np.zeros(3, dtype=np.int64)
            step[a] = s
            empties.append(exposed + step)
    corners = np.concatenate(quads)  # (Q, 4, 3) grid corners
    cell_of = np.concatenate(cells)  # (Q, 3)
    nq = len(corners)
    cdims = dims + 1
    gid = np.ravel_multi_index(corners.reshape(-1, 3).T, cdims).reshape(nq, 4)
    cell_id = np.ravel_multi_index(cell_of.T, dims)
    empty_id = np.ravel_multi_index(np.concatenate(empties).T, dims)
    # quad edges (q, i) from local corner i to i+1
    e0 = gid
    e1 = np.roll(gid, -1, axis=1)
    key_lo = np.minimum(e0, e1).ravel()
    key_hi = np.maximum(e0, e1).ravel()
    qidx = np.repeat(np.arange(nq), 4)
    lidx = np.tile(np.arange(4), nq)
    pair_by = cell_id[qidx]
    if flipped:
        fl = np.array(sorted(flipped), dtype=np.int64)
        is_flipped = np.isin(key_lo * (cdims.prod() + 1) + key_hi, fl[:, 0] * (cdims.prod() + 1) + fl[:, 1])
        pair_by = np.where(is_flipped, empty_id[qidx], pair_by)
    order = np.lexsort((pair_by, key_hi, key_lo))
    key_lo, key_hi, qidx, lidx = key_lo[order], key_hi[order], qidx[order], lidx[order]
    # consecutive pairs within a key group (groups have 2 or 4 members, sorted by cell)
    p, q = np.arange(0, len(order), 2), np.arange(1, len(order), 2)
    if not (np.all(key_lo[p] == key_lo[q]) and np.all(key_hi[p] == key_hi[q])):
        raise ConfigError("voxel_surface: internal error, open boundary")  # cannot happen for a closed grid
    # union face-corners: corner (q, i) with the matching corner of the partner quad
    qa, la, qb, lb = qidx[p], lidx[p], qidx[q], lidx[q]
    a_start, a_end = qa * 4 + la, qa * 4 + (la + 1) % 4
    b_start, b_end = qb * 4 + lb, qb * 4 + (lb + 1) % 4
    g_flat = gid.ravel()
    same = g_flat[a_start] == g_flat[b_start]
    src = np.concatenate([a_start, a_end])
    dst = np.concatenate([np.where(same, b_start, b_end), np.where(same, b_end, b_start)])
    n_fc = nq * 4
    graph = coo_matrix((np.ones(len(src)), (src, dst)), shape=(n_fc, n_fc))
    _, label = connected_components(graph, directed=False)
    first = np.zeros(label.max() + 1, dtype=np.int64)
    first[label[::-1]] = np.arange(n_fc)[::-1]
    verts = corners.reshape(-1, 3)[first].astype(np.float64)
    lab = label.reshape(nq, 4)
    faces = np.concatenate([lab[:, [0, 1, 2]], lab[:, [0, 2, 3]]])
    # edges still shared by more than two faces
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    bad = []
    if np.any(counts != 2):
        for e in uniq[counts != 2]:
            va, vb = verts[e[0]].astype(np.int64), verts[e[1]].astype(np.int64)
            axis = int(np.argmax(np.abs(vb - va)))
            ga, gb = np.ravel_multi_index(va, cdims), np.ravel_multi_index(vb, cdims)
            bad.append((axis, tuple(np.minimum(va, vb)), (int(min(ga, gb)), int(max(ga, gb)))))
    return verts, faces, bad


@dataclass(kw_only=True)
class FragmentShape:
    """Rigid-body shape of one PD fragment (see :func:`fragment_polyhedron`)."""

    points: np.ndarray  #: (n, 3) m, the fragment's points as given
    spacing: float  #: lattice spacing h, m
    material_volume: float  #: n·h³, m³
    centroid: np.ndarray  #: (3,) mean of the points (material centroid), m
    convexity: float  #: material_volume / hull_volume, in (0, 1]
    hull_volume: float  #: volume of the hull the convexity refers to, m³
    hull: trimesh.Trimesh  #: convex body, volume = material_volume (world coordinates)
    equivalent_diameter: float  #: (6 V/π)^(1/3) from the material volume, m
    degenerate: bool  #: the points are < 4, coplanar or collinear
    convexity_method: str  #: "lattice" (site count) or "cells" (cell-hull volume)
    lattice_index: np.ndarray | None = field(default=None, repr=False)  #: (n, 3) int, None if off-lattice

    def is_convex(
        self, *, convexity_threshold: float = 0.85, small_diameter: float = 1.0e-3, threshold: float | None = None
    ) -> bool:
        """Paper's rule: treat as convex when convexity > threshold or d_eq < small_diameter (m).

        ``threshold`` is an alias of ``convexity_threshold`` (the name in docs/design.md).
        """
        if threshold is not None:
            convexity_threshold = threshold
        check_range("convexity_threshold", convexity_threshold, low=0.0, high=1.0)
        check_positive("small_diameter", small_diameter)
        return bool(self.convexity > convexity_threshold or self.equivalent_diameter < small_diameter)

    def principal_sizes(self) -> np.ndarray:
        """Extents (3,) m along the principal axes of the points, each + h (cells), largest first.

        ``[1]`` (intermediate) is the sieve size used for the PSD, see
        :func:`geometry.properties.principal_sizes`.
        """
        from geometry.properties import principal_sizes

        return principal_sizes(self.points, cell_size=self.spacing)

    def sphericity(self, *, surface: str = "smoothed", smoothing_iterations: int = 20) -> float:
        """Sphericity Ψ = (36πV²)^(1/3)/A (eq. 13) of the fragment, V = n h³.

        ``surface`` picks the area A: "smoothed" (Taubin-smoothed voxel surface; lattice
        sphere of d/h = 18: 0.983, cube: 0.833 vs 0.806 exact), "voxel" (raw cell boundary;
        the staircase gives a sphere 0.67), or "hull" (the convex body; exact for convex
        polyhedra, sphere 0.976, overestimates non-convex fragments). Off-lattice or
        degenerate fragments always use "hull".
        """
        from geometry.checks import check_choice
        from geometry.properties import sphericity

        check_choice("surface", surface, {"smoothed", "voxel", "hull"})
        if surface == "hull" or self.lattice_index is None or self.degenerate:
            mesh = self.hull
        else:
            its = smoothing_iterations if surface == "smoothed" else 0
            mesh = self.surface_mesh(smoothing_iterations=its)
        return sphericity(self.material_volume, float(mesh.area) * (self.material_volume / mesh.volume) ** (2 / 3))

    def surface_mesh(self, *, smoothing_iterations: int = 0) -> trimesh.Trimesh:
        """Watertight surface of the union of the fragment's cells (volume n·h³), for CoACD.

        Built from the lattice indices, so it sits at the positions of the reference lattice
        nearest to the given points (rigidly shifted to the points' centroid). With
        ``smoothing_iterations`` > 0 the voxel staircase is smoothed by Taubin λ|μ filtering
        (λ = 0.5, μ = −0.53) and the mesh rescaled about its centroid to volume n·h³ again;
        this removes the staircase concavity that would otherwise make CoACD cut a smooth
        fragment into many pieces. Raises ConfigError if the points were too distorted to be
        matched to lattice sites.
        """
        check_range("smoothing_iterations", smoothing_iterations, low=0, high=1000, integer=True)
        if self.lattice_index is None:
            raise ConfigError(
                "FragmentShape.surface_mesh: points are not on a lattice of spacing "
                f"{self.spacing!r} m (pass reference positions)"
            )
        mesh, _ = voxel_surface(self.lattice_index, self.spacing)
        shift = self.centroid - self.lattice_index.mean(axis=0) * self.spacing
        mesh.apply_translation(shift)
        if smoothing_iterations > 0:
            trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=int(smoothing_iterations))
            mesh = _scale_to_volume(mesh, self.material_volume)
        return mesh

    def decompose(self, threshold: float = 0.05, *, smoothing_iterations: int = 40, **options):
        """Convex decomposition (CoACD) of the smoothed :meth:`surface_mesh`.

        Pieces are scaled so their total volume is the material volume. Returns
        :class:`geometry.decompose.DecompositionResult`; CoACD failure (or points off the
        lattice) → this fragment's convex ``hull``, ``fallback=True``. ``options`` go to
        :func:`geometry.decompose.convex_decomposition` (max_pieces, max_piece_vertices, seed ...).
        """
        from geometry.decompose import DecompositionResult, convex_decomposition

        if self.lattice_index is None or self.degenerate:
            return DecompositionResult(
                pieces=[self.hull.copy()], fallback=True, message="degenerate or off-lattice fragment: convex hull used"
            )
        mesh = self.surface_mesh(smoothing_iterations=smoothing_iterations)
        return convex_decomposition(mesh, threshold=threshold, target_volume=self.material_volume, **options)


def _lattice_fit(points: np.ndarray, h: float, tolerance: float = 0.25):
    """Integer indices of points near a lattice of spacing h (any offset), or None if they are not."""
    rel = (points - points[0]) / h
    ijk = np.rint(rel).astype(np.int64)
    resid = rel - ijk
    resid -= resid.mean(axis=0)
    if np.abs(resid).max() > tolerance:
        return None
    if len(np.unique(ijk, axis=0)) != len(ijk):
        return None
    return ijk


def fragment_polyhedron(points, spacing: float, *, max_hull_vertices: int | None = 48) -> FragmentShape:
    """Rigid-body shape of one fragment from its points (n, 3) m on a lattice of spacing h (m).

    - material volume V = n h³; equivalent diameter (6V/π)^(1/3);
    - convexity: if the points match a lattice of spacing h (reference configuration, or
      deformed by less than h/4) and are not degenerate, the discrete convexity
      n / N_hull with N_hull the number of lattice sites inside the convex hull of the
      fragment's sites (exactly 1 for a lattice box or ball; an L-shape gives its area
      ratio). Otherwise (degenerate hull: < 4, coplanar or collinear points; or points off
      the lattice) convexity = V / V_cells with V_cells the volume of the convex hull of
      the points' cells (a single point or a row of points gives 1);
    - hull_volume = V / convexity;
    - convex body (``hull``): convex hull of the points' cells (each point's cube of side h),
      simplified to ≤ ``max_hull_vertices`` vertices (None: no limit) and scaled about its
      centroid so its volume is exactly V. For a degenerate point set this is a box/slab of
      the cells, i.e. a body of the material volume.
    """
    check_positive("spacing", spacing)
    if max_hull_vertices is not None:
        check_range("max_hull_vertices", max_hull_vertices, low=8, integer=True)
    h = float(spacing)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ConfigError(f"fragment_polyhedron: points must be a non-empty (n, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ConfigError("fragment_polyhedron: points contain NaN or inf")
    n = len(pts)
    volume = n * h**3
    centroid = pts.mean(axis=0)

    # convex hull of the cells = Minkowski sum of the point hull with the cube of side h
    phull = _hull_or_none(pts)
    support = pts[phull.vertices] if phull is not None else pts
    cell_corners = (support[:, None, :] + h * _CUBE_CORNERS[None, :, :]).reshape(-1, 3)
    cells_hull = _convex_mesh(cell_corners)
    cells_volume = float(cells_hull.volume)

    ijk = _lattice_fit(pts, h)
    result = lattice_convexity(ijk) if (ijk is not None and phull is not None) else None
    if result is not None:
        conv, n_hull = result
        method = "lattice"
        hull_volume = n_hull * h**3
    else:
        conv = min(1.0, volume / cells_volume)
        method = "cells"
        hull_volume = volume / conv

    body = cells_hull
    if max_hull_vertices is not None and len(body.vertices) > max_hull_vertices:
        body = _convex_mesh(simplify_convex(np.asarray(body.vertices), int(max_hull_vertices)))
    body = _scale_to_volume(body, volume)
    return FragmentShape(
        points=pts,
        spacing=h,
        material_volume=volume,
        centroid=centroid,
        convexity=float(conv),
        hull_volume=float(hull_volume),
        hull=body,
        equivalent_diameter=equivalent_diameter(volume),
        degenerate=phull is None,
        convexity_method=method,
        lattice_index=ijk,
    )
