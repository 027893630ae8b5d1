"""Self-intersection of a closed triangle mesh (pure functions).

:func:`crossing_face_pairs` lists the pairs of faces that share no vertex and intersect: an
AABB tree (rtree, through ``trimesh``) gives the candidate pairs, then an exact separating-axis
test decides each one (two triangles are disjoint iff one of 17 axes separates them: the two
normals, the 9 cross products of their edges, and the 6 in-plane edge normals that settle
coplanar pairs). A valid grain surface has none; a surface that passes through itself (a grain
that folds into itself, two overlapping bodies stitched into one) has some.
"""

from __future__ import annotations

import numpy as np

__all__ = ["crossing_face_pairs"]


def _triangles_intersect(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    """(P,) bool: triangles a[p] (3, 3) and b[p] intersect (overlap by more than ``eps`` along
    every separating-axis candidate)."""
    ea = np.roll(a, -1, axis=1) - a  # (P, 3, 3) edges
    eb = np.roll(b, -1, axis=1) - b
    na = np.cross(ea[:, 0], ea[:, 1])
    nb = np.cross(eb[:, 0], eb[:, 1])
    axes = [na, nb]
    axes += [np.cross(ea[:, i], eb[:, j]) for i in range(3) for j in range(3)]
    axes += [np.cross(na, ea[:, i]) for i in range(3)] + [np.cross(nb, eb[:, i]) for i in range(3)]
    ax = np.stack(axes, axis=1)  # (P, 17, 3)
    norm = np.linalg.norm(ax, axis=2, keepdims=True)
    usable = norm[..., 0] > 1e-30
    ax = np.where(usable[..., None], ax / np.maximum(norm, 1e-300), 0.0)
    pa = np.einsum("pkd,pvd->pkv", ax, a)  # (P, 17, 3) projections
    pb = np.einsum("pkd,pvd->pkv", ax, b)
    separated = (pa.max(axis=2) < pb.min(axis=2) + eps) | (pb.max(axis=2) < pa.min(axis=2) + eps)
    return ~np.any(separated & usable, axis=1)


def crossing_face_pairs(mesh, *, rel_tol: float = 1e-9) -> np.ndarray:
    """(k, 2) int64 face index pairs (i < j) of ``mesh`` (a ``trimesh.Trimesh``) that share no
    vertex and intersect by more than ``rel_tol`` × the mesh's bounding-box diagonal."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    scale = float(np.linalg.norm(np.ptp(tri.reshape(-1, 3), axis=0)))
    eps = rel_tol * scale
    tree = mesh.triangles_tree
    lo = tri.min(axis=1) - eps
    hi = tri.max(axis=1) + eps
    pairs = []
    for i in range(len(faces)):
        hits = np.fromiter(tree.intersection(np.concatenate([lo[i], hi[i]])), dtype=np.int64)
        hits = hits[hits > i]
        if hits.size:
            pairs.append(np.stack([np.full(hits.size, i), hits], axis=1))
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    cand = np.concatenate(pairs)
    fi, fj = faces[cand[:, 0]], faces[cand[:, 1]]
    shared = (fi[:, :, None] == fj[:, None, :]).any(axis=(1, 2))
    cand = cand[~shared]
    if cand.size == 0:
        return cand.reshape(0, 2)
    hit = _triangles_intersect(tri[cand[:, 0]], tri[cand[:, 1]], eps)
    return cand[hit]
