"""Convex polyhedra for the NSCD solver: hull data (host) and the convex narrow-phase launchers.

Host side (numpy/scipy, float64):

- :func:`build_convex_hull` turns a vertex cloud into a :class:`ConvexHullData`: hull vertices
  (simplified to a vertex budget with the volume kept), polygon faces (coplanar triangles
  merged) with unit outward planes ``n·x = d``, face vertex loops counter-clockwise seen from
  outside, and the edge table (two vertices, the faces left and right of the edge).
- :func:`build_convex_hulls` does the same for many clouds at once, bit for bit: only the
  qhull calls stay per cloud, the rest (orientation, volumes, coplanar groups, face loops,
  edge tables) runs in numpy batches over all of them (a breakage exchange's children).
- :func:`pack_convex_hulls` concatenates many hulls into the flat arrays named in
  ``docs/design.md`` (``convex_vertices``, ``convex_face_planes``, ...).
- :func:`hulls_to_arrays` / :func:`hulls_from_arrays` flatten hulls into a dict of arrays and
  back, bit for bit (run snapshots carry the body table's hull cache this way).

Device side (Warp, kernels in :mod:`nscd.convex_kernels`):

- :func:`launch_convex_narrow_phase` — every broad-phase pair with a CONVEX shape
  (convex–convex, sphere–convex, convex–plane) appends its contacts to a
  :class:`nscd.contacts.Contacts` buffer.

Index conventions of the packed arrays (all int32):

- ``shape_vertex_start[s]`` / ``shape_face_start[s]`` / ``shape_edge_start[s]`` index the global
  arrays ``convex_vertices`` / ``convex_face_planes`` / ``convex_edges``.
- ``convex_face_vertex_start[f]`` indexes ``convex_face_vertices`` globally; the entries of
  ``convex_face_vertices`` and of ``convex_edges`` are *local* to the shape (vertex ``k`` of
  shape ``s`` is ``convex_vertices[shape_vertex_start[s] + k]``; face ``j`` is
  ``shape_face_start[s] + j``).
- ``convex_edges[e] = (v0, v1, face_left, face_right)``: the loop of ``face_left`` runs
  ``v0 -> v1``, the loop of ``face_right`` runs ``v1 -> v0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from geometry.checks import ConfigError, check_range
from nscd.constants import CONVEX_ARRAYS, HULL_MODEL_ARRAYS, SHAPE_CONVEX, SHAPE_HULL_RANGES

__all__ = [
    "ConvexHullData",
    "build_convex_hull",
    "build_convex_hulls",
    "pack_convex_hulls",
    "hulls_to_arrays",
    "hulls_from_arrays",
    "SHAPE_HULL_RANGES",
    "CONVEX_ARRAYS",
    "HULL_MODEL_ARRAYS",
    "edges_from_faces",
    "launch_convex_narrow_phase",
    "convex_pair_distance",
    "MAX_MANIFOLD_POINTS",
]

#: Contact points per convex face contact (a well-spread subset of the clipped polygon).
MAX_MANIFOLD_POINTS = 4

#: Largest vertex budget the narrow-phase kernels accept per hull.
MAX_HULL_VERTICES = 128
#: Largest vertex count of one face loop (clipping buffers are sized from it).
MAX_FACE_VERTICES = 32


@dataclass(frozen=True)
class ConvexHullData:
    """One convex polyhedron in its shape frame (m, float64).

    ``face_planes[f] = (nx, ny, nz, d)``: unit outward normal and offset, points inside satisfy
    ``n·x <= d``. ``face_vertices[face_vertex_start[f] : +face_vertex_count[f]]`` is the loop of
    face ``f``, counter-clockwise seen from outside. ``edges[e] = (v0, v1, face_left, face_right)``.
    """

    vertices: np.ndarray
    face_planes: np.ndarray
    face_vertex_start: np.ndarray
    face_vertex_count: np.ndarray
    face_vertices: np.ndarray
    edges: np.ndarray
    volume: float
    centroid: np.ndarray
    bounding_radius: float
    source_hull_volume: float

    @property
    def vertex_count(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def face_count(self) -> int:
        return int(self.face_planes.shape[0])

    @property
    def edge_count(self) -> int:
        return int(self.edges.shape[0])

    def face_loop(self, face: int) -> np.ndarray:
        """Vertex indices of one face, counter-clockwise seen from outside."""
        s = int(self.face_vertex_start[face])
        return self.face_vertices[s : s + int(self.face_vertex_count[face])]

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance (m) of points inside (negative) or the max face-plane distance outside.

        Exact inside; outside it is a lower bound of the Euclidean distance (exact in face regions).
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return np.max(p @ self.face_planes[:, :3].T - self.face_planes[:, 3], axis=1)


def _hull(points: np.ndarray, name: str):
    from scipy.spatial import ConvexHull
    from scipy.spatial import QhullError

    try:
        return ConvexHull(points)
    except QhullError as exc:  # pragma: no cover - rank check above catches the usual cases
        raise ConfigError(f"{name}: cannot build a convex hull of the vertices ({str(exc).splitlines()[0]})") from exc


def _cloud_or_error(vertices, name: str):
    """(vertices as float64 (n, 3), None) or (None, the ConfigError of a malformed cloud):
    shape, finite coordinates, at least 4 vertices (the rank is checked by :func:`_rank_errors`)."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        return None, ConfigError(f"{name}: vertices must be an (n, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        return None, ConfigError(f"{name}: vertices contain NaN or infinite coordinates")
    if v.shape[0] < 4:
        return None, ConfigError(
            f"{name}: a convex shape needs at least 4 non-coplanar vertices, got {v.shape[0]} vertices"
        )
    return v, None


def _rank_errors(clouds: list, names: list) -> list:
    """Per cloud None or the ConfigError of coinciding, collinear or coplanar vertices: the
    centred cloud's singular values (clouds of one size in one stacked SVD)."""
    out = [None] * len(clouds)
    by_size = {}
    for i, v in enumerate(clouds):
        if v is not None:
            by_size.setdefault(v.shape[0], []).append(i)
    for n, idx in by_size.items():
        V = np.stack([clouds[i] for i in idx])
        centred = V - V.mean(axis=1)[:, None, :]
        scale = np.max(np.linalg.norm(centred, axis=2), axis=1)
        ok = scale != 0.0
        sv = np.zeros((len(idx), 3))
        if ok.any():
            sv[ok] = np.linalg.svd(centred[ok] / scale[ok][:, None, None], compute_uv=False)
        for k, i in enumerate(idx):
            if not ok[k]:
                out[i] = ConfigError(f"{names[i]}: all {n} vertices coincide; a convex shape needs volume")
            elif sv[k, -1] < 1.0e-6 * sv[k, 0]:
                kind = "collinear" if sv[k, 1] < 1.0e-6 * sv[k, 0] else "coplanar (a flat shape)"
                out[i] = ConfigError(
                    f"{names[i]}: the {n} vertices are {kind}; a convex shape needs at least 4 "
                    f"non-coplanar vertices (singular values of the centred cloud {np.array2string(sv[k], precision=3)})"
                )
    return out


def _simplify(points: np.ndarray, max_vertices: int, name: str, hull=None) -> np.ndarray:
    """Greedy farthest-point hull: start from a big tetrahedron, add the point farthest outside.
    ``hull``: the hull of ``points`` when the caller has it (qhull is deterministic)."""
    hull = _hull(points, name) if hull is None else hull
    pts = points[hull.vertices]
    if pts.shape[0] <= max_vertices:
        return pts
    # initial tetrahedron: extreme along x, farthest from it, farthest from the line, from the plane
    i0 = int(np.argmin(pts[:, 0]))
    i1 = int(np.argmax(np.linalg.norm(pts - pts[i0], axis=1)))
    d = pts[i1] - pts[i0]
    d /= np.linalg.norm(d)
    r = pts - pts[i0]
    perp = r - np.outer(r @ d, d)
    i2 = int(np.argmax(np.linalg.norm(perp, axis=1)))
    n = np.cross(d, pts[i2] - pts[i0])
    n /= np.linalg.norm(n)
    i3 = int(np.argmax(np.abs(r @ n)))
    chosen = [i0, i1, i2, i3]
    if len(set(chosen)) < 4:  # pragma: no cover - non-degenerate clouds always give 4
        raise ConfigError(f"{name}: could not find 4 non-coplanar hull vertices")
    while len(chosen) < max_vertices:
        sub = _hull(pts[chosen], name)
        dist = np.max(pts @ sub.equations[:, :3].T + sub.equations[:, 3], axis=1)
        dist[chosen] = -np.inf
        k = int(np.argmax(dist))
        if dist[k] <= 0.0:
            break
        chosen.append(k)
    return pts[chosen]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays: the arithmetic of ``np.cross`` (each component
    a_i b_j − a_j b_i, the two products rounded apart), without its axis bookkeeping."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _volume_centroid(vertices: np.ndarray, triangles: np.ndarray) -> tuple[float, np.ndarray]:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    ref = vertices.mean(axis=0)
    vol6 = np.einsum("ij,ij->i", a - ref, _cross(b - ref, c - ref))
    volume = float(vol6.sum() / 6.0)
    centroid = ref + ((a + b + c - 3 * ref) / 4.0 * vol6[:, None]).sum(axis=0) / (vol6.sum())
    return volume, centroid


def _directed_edges(face_vertex_count, face_vertices, group=None):
    """Directed edges of face loops laid end to end: (v0, v1, face, group key, key base) with
    one edge per loop entry (``face_vertices[k]`` → the next entry of its loop); ``group`` (per
    face): edges of different groups never pair (a batch of hulls)."""
    count = np.asarray(face_vertex_count, dtype=np.int64).reshape(-1)
    fv = np.asarray(face_vertices, dtype=np.int64).reshape(-1)
    face = np.repeat(np.arange(count.size, dtype=np.int64), count)
    first = np.repeat(np.cumsum(count) - count, count)  # position of each loop's first entry
    k = np.arange(fv.size, dtype=np.int64) - first
    a = fv
    b = fv[first + (k + 1) % np.repeat(count, count)]
    base = int(max(a.max(), b.max())) + 1 if fv.size else 1
    g = np.zeros(fv.size, dtype=np.int64) if group is None else np.repeat(np.asarray(group, dtype=np.int64), count)
    return a, b, face, g * base * base, base


def _pair_edges(a, b, gkey, base):
    """(argsort order of the edge keys, position of each edge's reverse among the sorted keys,
    reverse found, a later use of an already used directed edge) of directed edges
    (:func:`_directed_edges`)."""
    key = gkey + a * base + b
    order = np.argsort(key, kind="stable")
    sk = key[order]
    dup = np.zeros(key.size, dtype=bool)
    same = np.flatnonzero(sk[1:] == sk[:-1])
    dup[order[same + 1]] = True  # the later uses of a directed edge (in loop order)
    rkey = gkey + b * base + a
    at = np.clip(np.searchsorted(sk, rkey), 0, max(sk.size - 1, 0))
    twin = sk[at] == rkey if sk.size else np.zeros(0, dtype=bool)
    return order, at, twin, dup


def edges_from_faces(face_vertex_start, face_vertex_count, face_vertices) -> np.ndarray:
    """Edge table ``(v0, v1, face_left, face_right)`` from face loops; raises if not a closed 2-manifold.

    Edges are listed in the order their ``v0 < v1`` direction first appears in the loops
    (face order, then loop order); numpy only (no per-edge Python loop)."""
    start = np.asarray(face_vertex_start, dtype=np.int64).reshape(-1)
    count = np.asarray(face_vertex_count, dtype=np.int64).reshape(-1)
    fv = np.asarray(face_vertices, dtype=np.int64).reshape(-1)
    if int(count.sum()) == 0:
        return np.zeros((0, 4), dtype=np.int32)
    loops = fv[np.repeat(start, count) + np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)]
    a, b, face, gkey, base = _directed_edges(count, loops)
    order, at, twin, dup = _pair_edges(a, b, gkey, base)
    if dup.any():  # the first directed edge (in loop order) seen a second time
        pos = int(np.flatnonzero(dup)[0])
        raise ConfigError(f"convex hull faces are inconsistent: directed edge {(int(a[pos]), int(b[pos]))} used twice")
    if not twin.all():
        lone = ~twin
        up = np.flatnonzero(lone & (a < b))
        pos = int(up[0]) if up.size else int(np.flatnonzero(lone & (a > b))[0])
        raise ConfigError(f"convex hull faces are not closed: edge ({int(a[pos])}, {int(b[pos])}) has one face")
    up = np.flatnonzero(a < b)
    return np.stack([a[up], b[up], face[up], face[order[at[up]]]], axis=1).astype(np.int32).reshape(-1, 4)


def _face_loops(vertices: np.ndarray, ids: np.ndarray, normals: np.ndarray):
    """Planes (G, 4) and loops (G, m) of G faces of m vertices each: ``ids`` (G, m) the sorted
    vertex ids of each face, ``normals`` (G, 3) unit outward normals. Face by face this is the
    arithmetic of the per-face loop it replaces (tests/_convex_reference.py: the same numpy
    kernels, BLAS dot/gemv per face through stacked matmul, the same reductions), so the
    results are the same bit for bit whatever the batch."""
    G = ids.shape[0]
    p = vertices[ids]  # (G, m, 3)
    c = p.mean(axis=1)
    rel = p - c[:, None, :]
    far = np.argmax(np.linalg.norm(rel, axis=2), axis=1)
    u = p[np.arange(G), far] - c
    u -= np.matmul(u[:, None, :], normals[:, :, None])[:, 0] * normals
    u /= np.sqrt(np.matmul(u[:, None, :], u[:, :, None])[:, 0])
    w = _cross(normals, u)
    ang = np.arctan2(np.matmul(rel, w[:, :, None])[:, :, 0], np.matmul(rel, u[:, :, None])[:, :, 0])
    loops = np.take_along_axis(ids, np.argsort(ang, axis=1), axis=1)  # CCW about +n (outward)
    d = np.matmul(vertices[loops], normals[:, :, None])[:, :, 0].mean(axis=1)
    return np.concatenate([normals, d[:, None]], axis=1), loops


def _coplanar_groups(
    vertices: np.ndarray,
    simplices: np.ndarray,
    normals: np.ndarray,
    hull_of_tri: np.ndarray,
    tri_start: np.ndarray,
    scale: np.ndarray,
):
    """Coplanar hull triangles in groups, for any hulls at once: (index of each group's first
    triangle (G,), vertex counts (G,), the sorted vertex ids of each group laid end to end),
    groups hull after hull, each hull's in the order of their first triangle. ``simplices`` (T, 3) ids into ``vertices``, ``normals`` (T, 3) unit,
    ``hull_of_tri`` (T,), ``tri_start`` (H,) each hull's first triangle, ``scale`` (H,).

    In each hull triangle t joins the first earlier group whose first triangle s has
    n_t · n_s > 1 − 1e-9 and |n_t · c_t − n_s · c_s| < 1e-9 scale (all pairs of a hull at once;
    the greedy pass stays in order and visits only the triangles coplanar with an earlier one
    that is not a group's first)."""
    offsets = np.einsum("ij,ij->i", normals, vertices[simplices].mean(axis=1))  # n_t · centroid_t
    T = simplices.shape[0]
    rows = np.sort(simplices, axis=1)
    ntri = np.diff(np.r_[tri_start, T])
    ti_l, si_l = [], []
    for k in np.unique(ntri).tolist():  # hulls of k triangles: stacked products (≤ 256 hulls, ≤ 130 MB)
        same_k = np.flatnonzero(ntri == k)
        for c in range(0, same_k.size, 256):
            hs = same_k[c : c + 256]
            N = normals[tri_start[hs][:, None] + np.arange(k)]
            h, t, s = np.nonzero(N @ N.transpose(0, 2, 1) > 1.0 - 1.0e-9)  # row-major: s increasing per t
            ti_l.append(tri_start[hs][h] + t)
            si_l.append(tri_start[hs][h] + s)
    ti, si = np.concatenate(ti_l), np.concatenate(si_l)
    keep = (si < ti) & (np.abs(offsets[ti] - offsets[si]) < 1.0e-9 * scale[hull_of_tri[ti]])
    if not keep.any():
        return np.arange(T), np.full(T, 3, dtype=np.int64), rows.ravel()
    ti, si = ti[keep], si[keep]
    order = np.lexsort((si, ti))  # by t, then s (the stacked products came hull size by size)
    ti, si = ti[order], si[order]
    has = np.zeros(T, dtype=bool)
    has[ti] = True
    rep = ~has  # first triangle of its group (so far: those coplanar with no earlier one)
    owner = np.arange(T)  # the first triangle of each triangle's group
    lead = np.r_[True, ti[1:] != ti[:-1]]
    cand, first = ti[lead], si[lead]  # each triangle's first earlier coplanar one
    direct = ~has[first]  # that one starts a group: the greedy pass takes it
    owner[cand[direct]] = first[direct]
    if not direct.all():
        slow = cand[~direct]
        pairs = np.isin(ti, slow)
        earlier = {}
        for t, s in zip(ti[pairs].tolist(), si[pairs].tolist()):
            earlier.setdefault(t, []).append(s)
        for t in slow.tolist():  # in order: rep of every earlier triangle is final
            hit = [s for s in earlier[t] if rep[s]]
            if hit:
                owner[t] = hit[0]
            else:
                rep[t] = True
    reps = np.flatnonzero(rep)
    group = np.cumsum(rep) - 1  # group index of each first triangle
    gid = group[owner]  # group of each triangle
    sizes = np.full(reps.size, 3, dtype=np.int64)
    multi = np.bincount(gid, minlength=reps.size) > 1
    # sorted distinct vertex ids of the merged groups: one sort of (group, vertex) keys
    in_multi = multi[gid]
    base = int(simplices.max()) + 1
    key = np.unique((gid[in_multi][:, None] * base + simplices[in_multi]).ravel())
    kg = key // base
    sizes[multi] = np.bincount(kg, minlength=reps.size)[multi]
    start = np.cumsum(sizes) - sizes
    ids = np.empty(int(sizes.sum()), dtype=simplices.dtype)
    single = np.flatnonzero(~multi)
    ids[start[single][:, None] + np.arange(3)] = rows[reps[single]]
    ids[start[kg] + np.arange(key.size) - (np.cumsum(sizes[multi]) - sizes[multi]).repeat(sizes[multi])] = key % base
    return reps, sizes, ids


def _batched_face_loops(vertices: np.ndarray, sizes: np.ndarray, ids: np.ndarray, normals: np.ndarray):
    """Planes (G, 4) and loops (laid end to end like ``ids``) of G faces of any hulls:
    ``sizes`` (G,) vertices per face, ``ids`` their sorted vertex ids into ``vertices`` laid end
    to end, ``normals`` (G, 3). :func:`_face_loops` on the faces of each size in one batch."""
    start = np.cumsum(sizes) - sizes
    planes = np.empty((sizes.size, 4))
    loops = np.empty_like(ids)
    for m in np.unique(sizes).tolist():
        sel = np.flatnonzero(sizes == m)
        at = start[sel][:, None] + np.arange(m)
        planes[sel], loops[at] = _face_loops(vertices, ids[at], normals[sel])
    return planes, loops


def _volumes_centroids(pts: list, tris: list) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_volume_centroid` of many hulls (hulls of one vertex and triangle count stacked:
    the same reductions, row by row)."""
    vol = np.empty(len(pts))
    cen = np.empty((len(pts), 3))
    by_size = {}
    for i, (p, t) in enumerate(zip(pts, tris)):
        by_size.setdefault((p.shape[0], t.shape[0]), []).append(i)
    for idx in by_size.values():
        P = np.stack([pts[i] for i in idx])
        TR = np.stack([tris[i] for i in idx])
        h = np.arange(len(idx))[:, None]
        a, b, c = (P[h, TR[:, :, k]] for k in range(3))
        ref = P.mean(axis=1)[:, None, :]
        vol6 = np.einsum("hij,hij->hi", a - ref, _cross(b - ref, c - ref))
        s6 = vol6.sum(axis=1)
        vol[idx] = s6 / 6.0
        cen[idx] = ref[:, 0] + ((a + b + c - 3 * ref) / 4.0 * vol6[:, :, None]).sum(axis=1) / s6[:, None]
    return vol, cen


def _triangle_faces(pts, tri, planes):
    """(planes, counts, face vertices) of a hull whose faces are its triangles."""
    return (
        np.asarray(planes, dtype=np.float64),
        np.full(tri.shape[0], 3, dtype=np.int32),
        tri.ravel().astype(np.int32),
    )


def build_convex_hulls(clouds, *, max_vertices: int = 32, names=None) -> list[ConvexHullData]:
    """:func:`build_convex_hull` of many vertex clouds at once (the same hull data, bit for bit:
    tests/coupling/test_hull_build.py): everything but the qhull calls runs in numpy batches over all
    hulls (per triangle, per face, per edge, or hulls of one size stacked), so the children of a
    breakage exchange (hundreds to thousands of pieces) cost little more than a qhull call
    each. ``names``: one per cloud for the error messages (default "convex shape"); a bad
    cloud raises the ConfigError :func:`build_convex_hull` raises for it (the first in order)."""
    clouds = list(clouds)
    names = ["convex shape"] * len(clouds) if names is None else list(names)
    for name in dict.fromkeys(names):
        check_range(f"{name}.max_vertices", max_vertices, low=4, high=MAX_HULL_VERTICES, integer=True)
    checked = [_cloud_or_error(v, nm) for v, nm in zip(clouds, names)]
    rank = _rank_errors([v for v, _e in checked], names)
    H = len(clouds)
    if not H:
        return []
    # per hull: qhull of the cloud, the vertex budget, the hull of the kept points
    pts_l, tri_l, eq_l, full_vol = [], [], [], np.empty(H)
    for i, ((v, err), name) in enumerate(zip(checked, names)):
        err = err or rank[i]
        if err is not None:
            raise err
        full = _hull(v, name)
        full_vol[i] = float(full.volume)
        pts = _simplify(v, int(max_vertices), name, hull=full)
        # the hull of the kept points, then of its own vertices in their order; qhull is
        # deterministic, so a hull of the very same points is not computed twice: a cloud that
        # is all hull vertices (fragment pieces) needs one qhull call in all
        same_points = pts.shape[0] == v.shape[0] == full.vertices.size and np.array_equal(
            full.vertices, np.arange(v.shape[0])
        )  # nothing dropped or simplified
        hull = full if same_points else _hull(pts, name)  # same_points: pts is a copy of v
        if not np.array_equal(hull.vertices, np.arange(pts.shape[0])):
            pts = pts[hull.vertices]
            hull = _hull(pts, name)
        pts_l.append(pts)
        tri_l.append(hull.simplices.copy())
        eq_l.append(hull.equations)
    nv = np.array([p.shape[0] for p in pts_l], dtype=np.int64)
    nt = np.array([t.shape[0] for t in tri_l], dtype=np.int64)
    v0, t0 = np.cumsum(nv) - nv, np.cumsum(nt) - nt
    hull_of_tri = np.repeat(np.arange(H), nt)
    eq = np.concatenate(eq_l)
    # orient each triangle outward (all hulls' triangles at once)
    P = np.concatenate(pts_l)
    tri = np.concatenate(tri_l) + v0[hull_of_tri][:, None]
    a, b, c = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
    inward = np.einsum("ij,ij->i", _cross(b - a, c - a), eq[:, :3]) < 0.0
    tri[inward] = tri[inward][:, [0, 2, 1]]
    tri_l = [tri[t0[i] : t0[i] + nt[i]] - v0[i] for i in range(H)]
    volume, centroid = _volumes_centroids(pts_l, tri_l)
    rescale = (volume > 0.0) & (np.abs(volume - full_vol) > 1.0e-12 * full_vol)
    for i in np.flatnonzero(rescale).tolist():  # the budget cut the hull: rescale to the full volume
        pts_l[i] = centroid[i] + (pts_l[i] - centroid[i]) * (full_vol[i] / volume[i]) ** (1.0 / 3.0)
        volume[i], centroid[i] = _volume_centroid(pts_l[i], tri_l[i])
    if rescale.any():
        P = np.concatenate(pts_l)
    scale = np.empty(H)
    for k in np.unique(nv).tolist():
        hs = np.flatnonzero(nv == k)
        Q = np.stack([pts_l[i] for i in hs])
        scale[hs] = np.max(np.linalg.norm(Q - centroid[hs][:, None, :], axis=2), axis=1)
    # coplanar triangles merged into polygon faces, loops CCW from outside (all hulls at once)
    normals = eq[:, :3] / np.linalg.norm(eq[:, :3], axis=1)[:, None]
    reps, sizes, ids = _coplanar_groups(P, tri, normals, hull_of_tri, t0, scale)
    planes, loops = _batched_face_loops(P, sizes, ids, normals[reps])
    hull_of_face = hull_of_tri[reps]
    nf = np.bincount(hull_of_face, minlength=H)
    f0 = np.cumsum(nf) - nf
    ne = np.bincount(hull_of_face, weights=sizes, minlength=H).astype(np.int64)
    e0 = np.cumsum(ne) - ne
    loops = (loops - np.repeat(v0, ne)).astype(np.int32)
    # edge tables of all hulls in one batch (directed edges keyed by hull)
    da, db, face, gkey, base = _directed_edges(sizes, loops, hull_of_face)
    order, at, twin, dup = _pair_edges(da, db, gkey, base)
    hull_of_entry = np.repeat(np.arange(H), ne)
    closed = np.ones(H, dtype=bool)
    closed[hull_of_entry[dup | ~twin]] = False
    up = np.flatnonzero(da < db)
    hu = hull_of_entry[up]
    rows = np.stack([da[up], db[up], face[up] - f0[hu], face[order[at[up]]] - f0[hu]], axis=1).astype(np.int32)
    per_hull_edges = np.split(rows, np.cumsum(np.bincount(hu, minlength=H))[:-1])
    huge = np.maximum.reduceat(sizes, f0) > MAX_FACE_VERTICES
    counts_all = sizes.astype(np.int32)
    out = []
    for i in range(H):
        pts, tri_i, eq_i = pts_l[i], tri_l[i], eq_l[i]
        edges = None
        if huge[i]:
            # a huge flat face: fall back to triangles so clipping buffers stay bounded
            pl = []
            for t in range(tri_i.shape[0]):
                p0, p1, p2 = pts[tri_i[t]]
                n = np.cross(p1 - p0, p2 - p0)
                n /= np.linalg.norm(n)
                pl.append(np.append(n, n @ p0))
            fplanes, counts, fverts = _triangle_faces(pts, tri_i, pl)
            try:
                edges = edges_from_faces(np.arange(0, 3 * tri_i.shape[0], 3, dtype=np.int32), counts, fverts)
            except ConfigError:
                edges = None
        else:
            fplanes = planes[f0[i] : f0[i] + nf[i]].copy()
            counts = counts_all[f0[i] : f0[i] + nf[i]].copy()
            fverts = loops[e0[i] : e0[i] + ne[i]].copy()
            edges = per_hull_edges[i].reshape(-1, 4) if closed[i] else None
        if edges is None:
            # merging left a T-junction (nearly coplanar faces): keep the triangles instead
            pl = np.array([np.append(eq_i[t, :3], -eq_i[t, 3]) for t in range(tri_i.shape[0])])
            pl[:, 3] = np.einsum("ij,ij->i", pl[:, :3], pts[tri_i[:, 0]])
            fplanes, counts, fverts = _triangle_faces(pts, tri_i, pl)
            edges = edges_from_faces(np.arange(0, 3 * tri_i.shape[0], 3, dtype=np.int32), counts, fverts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
        out.append(
            ConvexHullData(
                vertices=pts,
                face_planes=fplanes,
                face_vertex_start=starts,
                face_vertex_count=counts,
                face_vertices=fverts,
                edges=edges,
                volume=float(volume[i]),
                centroid=centroid[i].copy(),
                bounding_radius=float(np.max(np.linalg.norm(pts, axis=1))),
                source_hull_volume=float(full_vol[i]),
            )
        )
    return out


def build_convex_hull(vertices, *, max_vertices: int = 32, name: str = "convex shape") -> ConvexHullData:
    """Convex hull data of a vertex cloud (m, shape frame).

    ``max_vertices``: hull vertex budget (4..128). Larger hulls are simplified by greedy
    farthest-point insertion and then scaled about their centroid so the volume equals the
    volume of the full hull. Flat, collinear or too few vertices raise ``ConfigError``.
    Many clouds: :func:`build_convex_hulls` (same data, faster per hull).
    """
    return build_convex_hulls([vertices], max_vertices=max_vertices, names=[name])[0]


def pack_convex_hulls(hulls: Sequence[ConvexHullData | None]) -> dict[str, np.ndarray]:
    """Concatenate hulls (``None`` for a non-convex shape) into the flat model arrays.

    Returns numpy arrays keyed by the ``nscd.model.Model`` attribute names: per shape
    ``shape_vertex_start/count``, ``shape_face_start/count``, ``shape_edge_start/count``; global
    ``convex_vertices`` (n,3), ``convex_face_planes`` (n,4), ``convex_face_vertex_start/count``,
    ``convex_face_vertices``, ``convex_edges`` (n,4).
    """
    hulls = list(hulls)
    n = len(hulls)
    index = np.array([s for s, h in enumerate(hulls) if h is not None], dtype=np.int64)
    present = [hulls[s] for s in index]

    def per_shape(sizes):
        """Per-shape counts (0 for non-convex shapes) and their exclusive prefix sums (starts)."""
        count = np.zeros(n, dtype=np.int64)
        count[index] = sizes
        start = np.zeros(n, dtype=np.int64)
        np.cumsum(count[:-1], out=start[1:])
        return start, count

    out = {}
    for key, sizes in (
        ("vertex", [h.vertices.shape[0] for h in present]),
        ("face", [h.face_planes.shape[0] for h in present]),
        ("edge", [h.edges.shape[0] for h in present]),
    ):
        start, count = per_shape(np.asarray(sizes, dtype=np.int64))
        out[f"shape_{key}_start"] = start.astype(np.int32)
        out[f"shape_{key}_count"] = count.astype(np.int32)

    def cat(parts, shape, dtype):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype=dtype)

    # face loops index convex_face_vertices globally: shift each hull's starts by the loop
    # entries of the hulls before it
    loop_sizes = np.array([h.face_vertices.shape[0] for h in present], dtype=np.int64)
    loop_offset = np.cumsum(loop_sizes) - loop_sizes
    faces_per_hull = out["shape_face_count"][index].astype(np.int64)
    fvs = cat([h.face_vertex_start for h in present], (0,), np.int64) + np.repeat(loop_offset, faces_per_hull)
    out["convex_vertices"] = cat([h.vertices for h in present], (0, 3), np.float64)
    out["convex_face_planes"] = cat([h.face_planes for h in present], (0, 4), np.float64)
    out["convex_face_vertex_start"] = fvs.astype(np.int32)
    out["convex_face_vertex_count"] = cat([h.face_vertex_count for h in present], (0,), np.int32)
    out["convex_face_vertices"] = cat([h.face_vertices for h in present], (0,), np.int32)
    out["convex_edges"] = cat([h.edges for h in present], (0, 4), np.int32)
    return out


#: Flat layout of :func:`hulls_to_arrays`: per group of :class:`ConvexHullData` array fields
#: sharing their first axis, the group name (``<group>_start``/``<group>_count`` per hull) and
#: the fields with their dtype and trailing shape (used for an empty list); then the per-hull
#: fields (one row per hull). Every dataclass field appears exactly once.
HULL_ARRAY_GROUPS = (
    ("vertex", (("vertices", np.float64, (3,)),)),
    (
        "face",
        (("face_planes", np.float64, (4,)), ("face_vertex_start", np.int32, ()), ("face_vertex_count", np.int32, ())),
    ),
    ("loop", (("face_vertices", np.int32, ()),)),
    ("edge", (("edges", np.int32, (4,)),)),
)
HULL_PER_HULL_FIELDS = (
    ("volume", np.float64, ()),
    ("centroid", np.float64, (3,)),
    ("bounding_radius", np.float64, ()),
    ("source_hull_volume", np.float64, ()),
)


def hulls_to_arrays(hulls: Sequence[ConvexHullData], prefix: str = "") -> dict[str, np.ndarray]:
    """Flatten hulls into a dict of arrays (``prefix`` + name), exactly invertible by
    :func:`hulls_from_arrays` (same values and dtypes, bit for bit).

    For every group of :data:`HULL_ARRAY_GROUPS`: ``<group>_start``, ``<group>_count`` (h,)
    int64, the range of hull ``i`` in the concatenated fields (``vertices`` (V,3),
    ``face_planes`` (F,4), ``face_vertex_start``/``face_vertex_count`` (F,) (local to the
    hull, as in the dataclass), ``face_vertices`` (L,), ``edges`` (E,4)); per hull
    ``volume``, ``bounding_radius``, ``source_hull_volume`` (h,) and ``centroid`` (h,3).
    """
    hulls = list(hulls)
    out = {}
    for group, fields in HULL_ARRAY_GROUPS:
        count = np.array([getattr(h, fields[0][0]).shape[0] for h in hulls], dtype=np.int64)
        out[prefix + f"{group}_start"] = np.cumsum(count) - count
        out[prefix + f"{group}_count"] = count
        for name, dtype, tail in fields:
            parts = [np.asarray(getattr(h, name)) for h in hulls]
            out[prefix + name] = np.concatenate(parts) if parts else np.zeros((0, *tail), dtype=dtype)
    for name, dtype, tail in HULL_PER_HULL_FIELDS:
        rows = [np.asarray(getattr(h, name)) for h in hulls]
        out[prefix + name] = np.stack(rows) if rows else np.zeros((0, *tail), dtype=dtype)
    return out


def hulls_from_arrays(d, prefix: str = "") -> list[ConvexHullData]:
    """The hulls flattened by :func:`hulls_to_arrays` (``d``: a dict or HDF5 group of its arrays)."""
    per_hull = {name: np.asarray(d[prefix + name]) for name, _dt, _t in HULL_PER_HULL_FIELDS}
    n = per_hull["volume"].shape[0]
    cols = {}
    for group, fields in HULL_ARRAY_GROUPS:
        start = np.asarray(d[prefix + f"{group}_start"], dtype=np.int64).reshape(n)
        count = np.asarray(d[prefix + f"{group}_count"], dtype=np.int64).reshape(n)
        for name, _dt, _t in fields:
            arr = np.asarray(d[prefix + name])
            cols[name] = [arr[s : s + c].copy() for s, c in zip(start, count)]
    out = []
    for i in range(n):
        kw = {name: col[i] for name, col in cols.items()}
        for name, _dt, tail in HULL_PER_HULL_FIELDS:
            kw[name] = per_hull[name][i].copy() if tail else float(per_hull[name][i])
        out.append(ConvexHullData(**kw))
    return out


# ----------------------------------------------------------------------------- device launchers


def _check_model(model) -> None:
    missing = [n for n in ("shape_body", "shape_type", "shape_radius") + HULL_MODEL_ARRAYS if not hasattr(model, n)]
    if missing:
        raise ConfigError(f"model lacks the convex hull arrays {missing} (build it with nscd.model.ModelBuilder)")


def convex_hulls(model):
    """The model's hull arrays as one kernel argument (``convex_kernels.ConvexHulls``), built on
    first use and kept on the model."""
    from nscd import convex_kernels as K

    hulls = getattr(model, "_convex_hulls", None)
    if hulls is None:
        _check_model(model)
        hulls = K.ConvexHulls()
        for name in ("shape_radius",) + HULL_MODEL_ARRAYS:
            setattr(hulls, name, getattr(model, name))
        model._convex_hulls = hulls
    return hulls


def convex_narrow_launch(model, bp, contacts, margin: float, *, record: bool = False, shapes=None):
    """Launch of the convex narrow phase over the pairs of ``bp`` (``broadphase_kernels.BroadPhaseData``)
    into ``contacts`` (``record``: the recorded launch's ``launch`` to replay); ``shapes``: the
    model's ``broadphase_kernels.ShapeData`` (None: made here)."""
    import warp as wp

    from nscd import convex_kernels as K

    check_range("collision.margin", margin, low=0.0)
    if shapes is None:
        from nscd.broadphase import shape_data

        shapes = shape_data(model)
    launch = wp.launch(
        K.convex_narrow_kernel,
        dim=int(bp.pair_capacity),
        inputs=[shapes, convex_hulls(model), float(margin), bp],
        outputs=[contacts.data],
        device=model.device,
        record_cmd=record,
    )
    return launch.launch if record else None


def launch_convex_narrow_phase(
    *, model, shape_world_q, pair_shape, pair_count, pair_capacity: int, contacts, margin: float, shape_sweep=None
) -> None:
    """Append the contacts of every broad-phase pair with a CONVEX shape to ``contacts``.

    ``shape_world_q`` (wp.transform per shape, world), ``pair_shape`` (wp.vec2i), ``pair_count``
    (int32[1], device) and ``pair_capacity`` come from the broad phase; pairs that involve no
    convex shape are skipped (sphere–sphere and sphere–plane belong to nscd.collision_kernels).
    ``margin`` (m): contacts with gap < margin + s_a + s_b are reported, s = ``shape_sweep``
    (float32 per shape, m: how far each shape can move in the coming step, the broad phase's
    ``BroadPhaseGrid.shape_sweep``; None: 0, margin only). Face contacts give up to
    ``MAX_MANIFOLD_POINTS`` points. Device-only: no host sync; the caller checks
    ``contacts.overflow``.
    """
    import warp as wp

    from nscd.broadphase_kernels import BroadPhaseData

    _check_model(model)
    check_range("collision.margin", margin, low=0.0)
    if pair_capacity <= 0:
        return
    m = model
    if shape_sweep is None:
        shape_sweep = wp.zeros(max(m.shape_count, 1), dtype=wp.float32, device=m.device)
    bp = BroadPhaseData()
    bp.shape_world_q, bp.shape_sweep, bp.pair_shape, bp.pair_count = shape_world_q, shape_sweep, pair_shape, pair_count
    bp.pair_capacity = int(pair_capacity)
    convex_narrow_launch(m, bp, contacts, margin)


def convex_pair_distance(*, model, shape_world_q, pair_shape):
    """Signed distance (m; negative = penetration depth) and unit normal a→b (world) of convex pairs.

    ``pair_shape``: (n, 2) int array or wp.vec2i array of CONVEX shape ids. Exact GJK distance
    for separated pairs, separating-axis depth for overlapping ones. Returns numpy
    ``(distance (n,), normal (n, 3))``. A diagnostic / test entry point (one host sync).
    """
    import warp as wp

    from nscd import convex_kernels as K

    _check_model(model)
    d = model.device
    if not isinstance(pair_shape, wp.array):
        pairs = np.asarray(pair_shape, dtype=np.int32).reshape(-1, 2)
        stype = model.shape_type.numpy()
        if pairs.size and not np.all(stype[pairs] == SHAPE_CONVEX):
            raise ConfigError("convex_pair_distance: every pair must join two CONVEX shapes")
        pair_shape = wp.array(pairs, dtype=wp.vec2i, device=d)
    n = pair_shape.shape[0]
    kind = wp.zeros(n, dtype=wp.int32, device=d)
    dist = wp.zeros(n, dtype=wp.float64, device=d)
    normal = wp.zeros(n, dtype=wp.vec3d, device=d)
    m = model
    wp.launch(
        K.convex_distance_kernel,
        dim=n,
        inputs=[convex_hulls(m), shape_world_q, pair_shape],
        outputs=[kind, dist, normal],
        device=d,
    )
    return dist.numpy(), normal.numpy()
