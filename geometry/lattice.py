"""Cubic lattices of material points inside closed surfaces (PD discretisation).

The lattice is cell-centred: points sit at ``origin + (i, j, k)·h`` and, by default,
``origin = (h/2, h/2, h/2)`` so the cells ``[i h, (i+1) h]³`` tile space with a cell corner at
the world origin. A sphere (or any shape symmetric about the coordinate planes) centred at
the origin then gets a point set symmetric under x→−x, y→−y, z→−z, and n·h³ approaches the
enclosed volume as h → 0.

Inside test: exact ray parity along lattice columns parallel to z. Each triangle is
intersected with the vertical lines through the (x, y) columns it covers; the z values of the
crossings, sorted per column, bracket the inside intervals. Cost is O(faces·columns_per_face
+ points), a few milliseconds for 30 000 points.
"""

from __future__ import annotations

import numpy as np
import trimesh

from geometry.checks import ConfigError, check_positive

__all__ = ["lattice_points", "lattice_indices"]

# Columns are cast at a tiny irrational shift (fraction of h) so a ray never runs exactly
# through a mesh vertex or edge of a mesh built on the same lattice; points themselves are
# not moved.
_RAY_SHIFT = np.array([1.0 / np.pi, 1.0 / np.e]) * 1.0e-7


def lattice_points(mesh: trimesh.Trimesh, spacing: float, *, origin=None) -> np.ndarray:
    """Points (n, 3) float64 of the cubic lattice of spacing ``spacing`` (m) inside ``mesh``.

    ``origin``: one lattice point (3,); default ``(h/2, h/2, h/2)`` (see module docstring).
    Points are ordered by x, then y, then z index. The mesh must be watertight.
    """
    check_positive("spacing", spacing)
    h = float(spacing)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigError("lattice_points: mesh must be a non-empty trimesh.Trimesh")
    origin = np.full(3, 0.5 * h) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    tri = np.asarray(mesh.triangles, dtype=np.float64) - origin  # (F, 3, 3) in lattice frame
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    ilo = np.ceil(lo / h).astype(np.int64)
    ihi = np.floor(hi / h).astype(np.int64)
    if np.any(ihi < ilo):
        return np.zeros((0, 3), dtype=np.float64)
    shift = _RAY_SHIFT * h

    # candidate (triangle, column) pairs from each triangle's xy bounding box
    txy = tri[:, :, :2]
    cmin = np.ceil((txy.min(axis=1) - shift) / h).astype(np.int64)
    cmax = np.floor((txy.max(axis=1) - shift) / h).astype(np.int64)
    nx = np.maximum(cmax[:, 0] - cmin[:, 0] + 1, 0)
    ny = np.maximum(cmax[:, 1] - cmin[:, 1] + 1, 0)
    counts = nx * ny
    total = int(counts.sum())
    if total == 0:
        return np.zeros((0, 3), dtype=np.float64)
    fid = np.repeat(np.arange(len(tri)), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    cx = cmin[fid, 0] + local // ny[fid]
    cy = cmin[fid, 1] + local % ny[fid]
    px = cx * h + shift[0]
    py = cy * h + shift[1]

    # 2D barycentric test of the column (px, py) against each triangle's xy projection
    a, b, c = tri[fid, 0], tri[fid, 1], tri[fid, 2]
    d1x, d1y = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    d2x, d2y = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    det = d1x * d2y - d2x * d1y
    rx, ry = px - a[:, 0], py - a[:, 1]
    nondegenerate = det != 0.0
    safe_det = np.where(nondegenerate, det, 1.0)
    u = (rx * d2y - d2x * ry) / safe_det
    v = (d1x * ry - rx * d1y) / safe_det
    hit = nondegenerate & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
    if not np.any(hit):
        return np.zeros((0, 3), dtype=np.float64)
    u, v = u[hit], v[hit]
    zc = a[hit, 2] + u * (b[hit, 2] - a[hit, 2]) + v * (c[hit, 2] - a[hit, 2])
    cx, cy = cx[hit], cy[hit]

    # group crossings by column, sorted by z
    ncx = int(ihi[0] - ilo[0] + 3)
    col = (cx - ilo[0] + 1) + ncx * (cy - ilo[1] + 1)
    order = np.lexsort((zc, col))
    col, zc, cx, cy = col[order], zc[order], cx[order], cy[order]
    starts = np.flatnonzero(np.r_[True, col[1:] != col[:-1]])
    ends = np.r_[starts[1:], len(col)]

    out = []
    count = ends - starts
    odd = count % 2 == 1
    odd_columns = list(zip(cx[starts[odd]], cy[starts[odd]]))
    # crossings of even columns: entries at even rank, exits at odd rank within the column
    member = np.repeat(~odd, count)
    rank = np.arange(len(col)) - np.repeat(starts, count)
    z_in = zc[member & (rank % 2 == 0)]
    z_out = zc[member & (rank % 2 == 1)]
    x_in, y_in = cx[member & (rank % 2 == 0)], cy[member & (rank % 2 == 0)]
    # points exactly on the surface are included (ceil/floor are inclusive)
    k0 = np.ceil(z_in / h).astype(np.int64)
    k1 = np.floor(z_out / h).astype(np.int64)
    n = np.maximum(k1 - k0 + 1, 0)
    if n.sum() > 0:
        seg = np.repeat(np.arange(len(n)), n)
        ks = k0[seg] + (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n))
        out.append(np.column_stack([x_in[seg], y_in[seg], ks]))
    if odd_columns:  # degenerate crossings (non-manifold input): fall back to trimesh.contains
        for ix, iy in odd_columns:
            ks = np.arange(ilo[2], ihi[2] + 1)
            pts = np.column_stack([np.full(len(ks), ix), np.full(len(ks), iy), ks]) * h + origin
            inside = mesh.contains(pts)
            if np.any(inside):
                out.append(np.column_stack([np.full(inside.sum(), ix), np.full(inside.sum(), iy), ks[inside]]))
    if not out:
        return np.zeros((0, 3), dtype=np.float64)
    ijk = np.concatenate(out).astype(np.int64)
    ijk = ijk[np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))]
    return ijk.astype(np.float64) * h + origin


def lattice_indices(points, spacing: float, *, origin=None) -> np.ndarray:
    """Integer lattice indices (n, 3) int64 of points on the lattice (inverse of :func:`lattice_points`).

    ``round((x − origin)/h)``; default origin ``(h/2, h/2, h/2)``. Use on reference positions.
    """
    check_positive("spacing", spacing)
    h = float(spacing)
    origin = np.full(3, 0.5 * h) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.rint((pts - origin) / h).astype(np.int64)
