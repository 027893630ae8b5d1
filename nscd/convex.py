"""Convex polyhedra for the NSCD solver: hull data (host) and the convex narrow-phase launchers.

Host side (numpy/scipy, float64):

- :func:`build_convex_hull` turns a vertex cloud into a :class:`ConvexHullData`: hull vertices
  (simplified to a vertex budget with the volume kept), polygon faces (coplanar triangles
  merged) with unit outward planes ``n·x = d``, face vertex loops counter-clockwise seen from
  outside, and the edge table (two vertices, the faces left and right of the edge).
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

__all__ = [
    "ConvexHullData",
    "build_convex_hull",
    "pack_convex_hulls",
    "hulls_to_arrays",
    "hulls_from_arrays",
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


def _check_vertices(vertices, name: str) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ConfigError(f"{name}: vertices must be an (n, 3) array, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{name}: vertices contain NaN or infinite coordinates")
    if v.shape[0] < 4:
        raise ConfigError(
            f"{name}: a convex shape needs at least 4 non-coplanar vertices, got {v.shape[0]} vertices"
        )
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
    for (a, b) in directed:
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
    for key, sizes in (("vertex", [h.vertices.shape[0] for h in present]),
                       ("face", [h.face_planes.shape[0] for h in present]),
                       ("edge", [h.edges.shape[0] for h in present])):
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
    ("face", (("face_planes", np.float64, (4,)), ("face_vertex_start", np.int32, ()),
              ("face_vertex_count", np.int32, ()))),
    ("loop", (("face_vertices", np.int32, ()),)),
    ("edge", (("edges", np.int32, (4,)),)),
)
HULL_PER_HULL_FIELDS = (("volume", np.float64, ()), ("centroid", np.float64, (3,)),
                        ("bounding_radius", np.float64, ()), ("source_hull_volume", np.float64, ()))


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
            cols[name] = [arr[s: s + c].copy() for s, c in zip(start, count)]
    out = []
    for i in range(n):
        kw = {name: col[i] for name, col in cols.items()}
        for name, _dt, tail in HULL_PER_HULL_FIELDS:
            kw[name] = per_hull[name][i].copy() if tail else float(per_hull[name][i])
        out.append(ConvexHullData(**kw))
    return out


# ----------------------------------------------------------------------------- device launchers

_MODEL_ARRAYS = (
    "shape_vertex_start", "shape_vertex_count", "shape_face_start", "shape_face_count",
    "shape_edge_start", "shape_edge_count", "convex_vertices", "convex_face_planes",
    "convex_face_vertex_start", "convex_face_vertex_count", "convex_face_vertices", "convex_edges",
)


def _check_model(model) -> None:
    missing = [n for n in ("shape_body", "shape_type", "shape_radius") + _MODEL_ARRAYS if not hasattr(model, n)]
    if missing:
        raise ConfigError(f"model lacks the convex hull arrays {missing} (build it with nscd.model.ModelBuilder)")


def launch_convex_narrow_phase(*, model, shape_world_q, pair_shape, pair_count, pair_capacity: int,
                               contacts, margin: float, shape_sweep=None) -> None:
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

    from nscd import convex_kernels as K

    _check_model(model)
    check_range("collision.margin", margin, low=0.0)
    if pair_capacity <= 0:
        return
    m = model
    if shape_sweep is None:
        shape_sweep = wp.zeros(max(m.shape_count, 1), dtype=wp.float32, device=m.device)
    wp.launch(
        K.convex_narrow_kernel,
        dim=int(pair_capacity),
        inputs=[m.shape_body, m.shape_type, m.shape_radius,
                m.shape_vertex_start, m.shape_vertex_count, m.shape_face_start, m.shape_face_count,
                m.shape_edge_start, m.shape_edge_count, m.convex_vertices, m.convex_face_planes,
                m.convex_face_vertex_start, m.convex_face_vertex_count, m.convex_face_vertices, m.convex_edges,
                float(margin), int(pair_capacity), int(contacts.capacity),
                shape_world_q, shape_sweep, pair_shape, pair_count],
        outputs=[contacts.count, contacts.overflow, contacts.shape_a, contacts.shape_b, contacts.body_a,
                 contacts.body_b, contacts.point, contacts.normal, contacts.gap, contacts.feature],
        device=m.device,
    )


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
        if pairs.size and not np.all(stype[pairs] == 1):
            raise ConfigError("convex_pair_distance: every pair must join two CONVEX shapes")
        pair_shape = wp.array(pairs, dtype=wp.vec2i, device=d)
    n = pair_shape.shape[0]
    kind = wp.zeros(n, dtype=wp.int32, device=d)
    dist = wp.zeros(n, dtype=wp.float64, device=d)
    normal = wp.zeros(n, dtype=wp.vec3d, device=d)
    m = model
    wp.launch(K.convex_distance_kernel, dim=n,
              inputs=[m.shape_radius, m.shape_vertex_start, m.shape_vertex_count, m.shape_face_start,
                      m.shape_face_count, m.shape_edge_start, m.shape_edge_count, m.convex_vertices,
                      m.convex_face_planes, m.convex_edges, shape_world_q, pair_shape],
              outputs=[kind, dist, normal], device=d)
    return dist.numpy(), normal.numpy()
