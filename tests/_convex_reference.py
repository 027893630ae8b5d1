"""Frozen copy of nscd/convex.py's hull construction as of commit 3676d24 (before the
vectorised face merging and edge table): tests/coupling/test_hull_build.py checks that
nscd.convex.build_convex_hull gives the same hull data bit for bit. Do not edit."""

from __future__ import annotations

import numpy as np

from geometry.checks import ConfigError, check_range
from nscd.convex import MAX_FACE_VERTICES, MAX_HULL_VERTICES, ConvexHullData


def _hull(points: np.ndarray, name: str):
    from scipy.spatial import ConvexHull
    from scipy.spatial import QhullError

    try:
        return ConvexHull(points)
    except QhullError as exc:  # pragma: no cover - rank check above catches the usual cases
        raise ConfigError(f"{name}: cannot build a convex hull of the vertices ({str(exc).splitlines()[0]})") from exc


def _check_vertices(vertices, name: str) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ConfigError(f"{name}: vertices must be an (n, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{name}: vertices contain NaN or infinite coordinates")
    if v.shape[0] < 4:
        raise ConfigError(f"{name}: a convex shape needs at least 4 non-coplanar vertices, got {v.shape[0]} vertices")
    centred = v - v.mean(axis=0)
    scale = float(np.max(np.linalg.norm(centred, axis=1)))
    if scale == 0.0:
        raise ConfigError(f"{name}: all {v.shape[0]} vertices coincide; a convex shape needs volume")
    sv = np.linalg.svd(centred / scale, compute_uv=False)
    if sv[-1] < 1.0e-6 * sv[0]:
        kind = "collinear" if sv[1] < 1.0e-6 * sv[0] else "coplanar (a flat shape)"
        raise ConfigError(
            f"{name}: the {v.shape[0]} vertices are {kind}; a convex shape needs at least 4 "
            f"non-coplanar vertices (singular values of the centred cloud {np.array2string(sv, precision=3)})"
        )
    return v


def _simplify(points: np.ndarray, max_vertices: int, name: str) -> np.ndarray:
    """Greedy farthest-point hull: start from a big tetrahedron, add the point farthest outside."""
    hull = _hull(points, name)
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


def _volume_centroid(vertices: np.ndarray, triangles: np.ndarray) -> tuple[float, np.ndarray]:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    ref = vertices.mean(axis=0)
    vol6 = np.einsum("ij,ij->i", a - ref, np.cross(b - ref, c - ref))
    volume = float(vol6.sum() / 6.0)
    centroid = ref + ((a + b + c - 3 * ref) / 4.0 * vol6[:, None]).sum(axis=0) / (vol6.sum())
    return volume, centroid


def edges_from_faces(face_vertex_start, face_vertex_count, face_vertices) -> np.ndarray:
    """Edge table ``(v0, v1, face_left, face_right)`` from face loops; raises if not a closed 2-manifold."""
    directed: dict[tuple[int, int], int] = {}
    for f, (s, n) in enumerate(zip(face_vertex_start, face_vertex_count)):
        loop = face_vertices[int(s) : int(s) + int(n)]
        for k in range(int(n)):
            key = (int(loop[k]), int(loop[(k + 1) % int(n)]))
            if key in directed:
                raise ConfigError(f"convex hull faces are inconsistent: directed edge {key} used twice")
            directed[key] = f
    edges = []
    for (a, b), f in directed.items():
        if a < b:
            g = directed.get((b, a))
            if g is None:
                raise ConfigError(f"convex hull faces are not closed: edge ({a}, {b}) has one face")
            edges.append((a, b, f, g))
    for a, b in directed:
        if a > b and (b, a) not in directed:
            raise ConfigError(f"convex hull faces are not closed: edge ({a}, {b}) has one face")
    return np.asarray(edges, dtype=np.int32).reshape(-1, 4)


def _polygon_faces(vertices: np.ndarray, simplices: np.ndarray, equations: np.ndarray, scale: float):
    """Merge coplanar hull triangles into polygon loops (CCW from outside)."""
    normals = equations[:, :3] / np.linalg.norm(equations[:, :3], axis=1)[:, None]
    offsets = np.einsum("ij,ij->i", normals, vertices[simplices].mean(axis=1))  # n_t · centroid_t
    # triangle t joins the first earlier group whose first triangle s has n_t · n_s > 1 − 1e-9
    # and |n_t · c_t − n_s · c_s| < 1e-9 scale (all pairs at once; the greedy pass stays in order)
    same = (normals @ normals.T > 1.0 - 1.0e-9) & (np.abs(offsets[:, None] - offsets[None, :]) < 1.0e-9 * scale)
    groups: list[list[int]] = []
    reps: list[np.ndarray] = []
    rep_ids = np.zeros(simplices.shape[0], dtype=bool)
    group_of = {}
    for t in range(simplices.shape[0]):
        hit = np.flatnonzero(same[t, :t] & rep_ids[:t])
        if hit.size:
            groups[group_of[int(hit[0])]].append(t)
        else:
            group_of[t] = len(groups)
            rep_ids[t] = True
            groups.append([t])
            reps.append(np.append(normals[t], offsets[t]))
    planes, loops = [], []
    for g, rep in zip(groups, reps):
        n = rep[:3]
        ids = np.unique(simplices[g].ravel())
        p = vertices[ids]
        c = p.mean(axis=0)
        u = p[np.argmax(np.linalg.norm(p - c, axis=1))] - c
        u -= (u @ n) * n
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        ang = np.arctan2((p - c) @ w, (p - c) @ u)
        loop = ids[np.argsort(ang)]  # CCW about +n (outward)
        d = float(np.mean(vertices[loop] @ n))
        planes.append(np.append(n, d))
        loops.append(loop)
    return np.asarray(planes), loops


def build_convex_hull(vertices, *, max_vertices: int = 32, name: str = "convex shape") -> ConvexHullData:
    """Convex hull data of a vertex cloud (m, shape frame).

    ``max_vertices``: hull vertex budget (4..128). Larger hulls are simplified by greedy
    farthest-point insertion and then scaled about their centroid so the volume equals the
    volume of the full hull. Flat, collinear or too few vertices raise ``ConfigError``.
    """
    check_range(f"{name}.max_vertices", max_vertices, low=4, high=MAX_HULL_VERTICES, integer=True)
    v = _check_vertices(vertices, name)
    full = _hull(v, name)
    full_volume = float(full.volume)
    pts = _simplify(v, int(max_vertices), name)
    hull = _hull(pts, name)
    pts = pts[hull.vertices]
    hull = _hull(pts, name)
    tri = hull.simplices
    # orient each triangle outward
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), hull.equations[:, :3]) < 0.0
    tri[inward] = tri[inward][:, [0, 2, 1]]
    volume, centroid = _volume_centroid(pts, tri)
    if volume > 0.0 and abs(volume - full_volume) > 1.0e-12 * full_volume:
        pts = centroid + (pts - centroid) * (full_volume / volume) ** (1.0 / 3.0)
        volume, centroid = _volume_centroid(pts, tri)
    scale = float(np.max(np.linalg.norm(pts - centroid, axis=1)))
    planes, loops = _polygon_faces(pts, tri, hull.equations, scale)
    if max(len(l) for l in loops) > MAX_FACE_VERTICES:
        # a huge flat face: fall back to triangles so clipping buffers stay bounded
        planes = []
        loops = []
        for t in range(tri.shape[0]):
            a, b, c = pts[tri[t]]
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            planes.append(np.append(n, n @ a))
            loops.append(tri[t].copy())
        planes = np.asarray(planes)
    counts = np.array([len(l) for l in loops], dtype=np.int32)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    face_vertices = np.concatenate(loops).astype(np.int32)
    try:
        edges = edges_from_faces(starts, counts, face_vertices)
    except ConfigError:
        # merging left a T-junction (nearly coplanar faces): keep the triangles instead
        planes = np.array([np.append(hull.equations[t, :3], -hull.equations[t, 3]) for t in range(tri.shape[0])])
        counts = np.full(tri.shape[0], 3, dtype=np.int32)
        starts = np.arange(0, 3 * tri.shape[0], 3, dtype=np.int32)
        face_vertices = tri.ravel().astype(np.int32)
        planes[:, 3] = np.einsum("ij,ij->i", planes[:, :3], pts[tri[:, 0]])
        edges = edges_from_faces(starts, counts, face_vertices)
    return ConvexHullData(
        vertices=pts,
        face_planes=np.asarray(planes, dtype=np.float64),
        face_vertex_start=starts,
        face_vertex_count=counts,
        face_vertices=face_vertices,
        edges=edges,
        volume=float(volume),
        centroid=np.asarray(centroid),
        bounding_radius=float(np.max(np.linalg.norm(pts, axis=1))),
        source_hull_volume=full_volume,
    )
