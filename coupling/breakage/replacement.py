"""Broken grain → child bodies (METHOD.md §2, §5).

Each major fragment (reference points in the parent's body frame, from
:mod:`coupling.breakage.pd_exchange`) becomes one rigid body:

- **shape**: ``geometry.fragments.fragment_polyhedron`` (hull of the points' cells, ≤
  ``max_hull_vertices`` vertices, volume = material volume). Convex when convexity >
  ``convexity_threshold`` (0.85) or d_eq < ``convex_diameter`` (1.0 mm), or when the scene
  lacks the ``concave_fragments`` effect; otherwise a CoACD decomposition (pieces scaled to the
  material volume) that moves as ONE compound body (threshold 0.1, 15 Taubin rounds on the
  voxel surface first, at most ``decomposition_time_limit`` s, else the hull: docs/study.md);
- **no new overlap**: (a) every vertex of a child that lies outside the parent's shape
  (sphere, or the union of the parent's convex pieces) is moved towards its piece's centroid
  until it is inside, and the hull is rebuilt (a uniform shrink about the child's centroid
  follows if a concave parent still leaves a vertex outside) — the neighbours did not overlap
  the parent, so they do not overlap the children; (b) two children whose convex pieces
  overlap (exact separating-axis test: face normals of both and all edge-pair cross products)
  are both shrunk about their centroids until they do not. Overlap of the pieces *within* one
  compound is allowed (one rigid body). The linear shrink factor of (a)+(b) is recorded
  (``shrink``); what the clipping removes shows in the geometric-vs-material volume gap;
- **mass** from the PD material volume V_k = n_k h³ (N h³ equals the parent's body volume, so
  Σ V_k + V_fines = V_parent to round-off): ``NewBody.volume = V_k`` (mass = ρ V_k); the
  **inertia** is the geometric shape's, scaled to that mass: I = ρ I_geom/ρ · V_k / V_geom;
- **pose**: body origin at the shape's centroid c, body axes = its principal axes A (diagonal
  inertia: the NSCD inverts inertia tensors in float32, and a diagonal one of a sub-mm
  fragment stays finite there); world position p_parent + R_parent c, orientation
  R_parent A; zero velocity (set by the run loop);
- **toughness** by eq. 4: G_ch = G_pr (V_ch / V_pr)^(−2/ψ).

Fines (components < 3 % of the parent) are dropped here; their volume is recorded by the hook.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coupling.sim.new_body import NewBody
from geometry.checks import check_range
from geometry.rotation import quat_from_matrix, quat_to_matrix

__all__ = [
    "ChildShape",
    "ReplacementOptions",
    "children_from_fragments",
    "convex_penetration",
    "pieces_inside_parent",
    "compound_mass_properties",
]


@dataclass(kw_only=True)
class ReplacementOptions:
    """Fragment → body rules (values come from the scene's [crushing] table)."""

    convexity_threshold: float = 0.85
    convex_diameter: float = 1.0e-3
    concave_fragments: bool = True
    decomposition_threshold: float = 0.1
    decomposition_smoothing: int = 15  #: Taubin rounds on the voxel surface before CoACD
    decomposition_time_limit: float = 30.0  #: s per fragment (0: unbounded); then the hull
    max_pieces: int = 8
    max_hull_vertices: int = 32
    weibull_modulus: float = 3.1
    seed: int = 0

    def __post_init__(self):
        check_range("crushing.convexity_threshold", self.convexity_threshold, low=0.0, high=1.0)
        check_range("crushing.convex_diameter", self.convex_diameter, low=0.0)
        check_range("crushing.decomposition_threshold", self.decomposition_threshold, low=0.01, high=1.0)
        check_range("crushing.decomposition_smoothing", self.decomposition_smoothing, low=0, high=200, integer=True)
        check_range("crushing.decomposition_time_limit", self.decomposition_time_limit, low=0.0, high=3600.0)
        check_range("crushing.max_pieces", self.max_pieces, low=1, high=64, integer=True)
        check_range("crushing.max_hull_vertices", self.max_hull_vertices, low=8, high=128, integer=True)
        check_range("crushing.weibull_modulus", self.weibull_modulus, low=0.1, high=100.0)


@dataclass
class ChildShape:
    """One child body (parent body frame quantities and the world pose)."""

    pieces: list  #: [(vertices (n,3) m about the child's centroid, faces (m,3))]
    position: np.ndarray  #: world centre (m)
    orientation: np.ndarray  #: (x, y, z, w): parent's rotation times the principal axes
    centroid_parent_frame: np.ndarray
    material_volume: float  #: n h³ (m³)
    geometric_volume: float  #: Σ piece volumes after shrinking (m³)
    inertia_per_density: np.ndarray  #: (3,3) m⁵, geometric inertia scaled to the material volume
    gc: float  #: eq. 4 (J/m²)
    convexity: float
    equivalent_diameter: float  #: from the material volume (m)
    compound: bool
    shrink: float  #: linear shrink factor applied (1 = none)
    decomposition_fallback: bool = False
    points: int = 0
    extra: dict = field(default_factory=dict)

    def new_body(self):
        """The simulation's :class:`coupling.sim.new_body.NewBody` (mass = ρ · material volume)."""
        return NewBody(
            position=self.position,
            orientation=self.orientation,
            volume=self.material_volume,
            inertia_per_density=self.inertia_per_density,
            pieces=[(v.copy(), f.copy()) for v, f in self.pieces],
        )


def compound_mass_properties(pieces) -> tuple[float, np.ndarray, np.ndarray]:
    """(Σ volume m³, centroid (3,) m, inertia about it per unit density (3,3) m⁵) of convex pieces
    ``[(vertices, faces)]`` (outward faces), pieces summed as separate solids."""
    from geometry.properties import mass_properties

    props = [mass_properties((np.asarray(v), np.asarray(f))) for v, f in pieces]
    vol = sum(p.volume for p in props)
    c = sum(p.volume * p.centroid for p in props) / vol
    inertia = np.zeros((3, 3))
    for p in props:
        r = p.centroid - c
        inertia += p.inertia + p.volume * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    return float(vol), c, inertia


def _hull_features(v: np.ndarray):
    from scipy.spatial import ConvexHull

    hull = ConvexHull(v)
    normals = hull.equations[:, :3]
    e = np.unique(np.sort(hull.simplices[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    dirs = v[e[:, 1]] - v[e[:, 0]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # drop near-duplicate normals / edge directions (triangulated coplanar faces)
    normals = np.unique(np.round(normals, 9), axis=0)
    return normals, dirs


def _sat(va, vb):
    """(depth, axis, cut): smallest projection overlap over the SAT axes, its axis oriented
    from a to b, and the mid-plane offset of the overlap along it. Face normals are tried
    first; edge-pair cross products only when no face normal separates the two."""
    na, ea = _hull_features(va)
    nb, eb = _hull_features(vb)

    def best(axes):
        pa = va @ axes.T
        pb = vb @ axes.T
        o1 = pa.max(axis=0) - pb.min(axis=0)  # a below b along +axis
        o2 = pb.max(axis=0) - pa.min(axis=0)  # a above b
        k1, k2 = int(np.argmin(o1)), int(np.argmin(o2))
        if o1[k1] <= o2[k2]:
            return float(o1[k1]), axes[k1], 0.5 * (pa.max(axis=0)[k1] + pb.min(axis=0)[k1])
        return float(o2[k2]), -axes[k2], -0.5 * (pb.max(axis=0)[k2] + pa.min(axis=0)[k2])

    faces = best(np.concatenate([na, nb]))
    if faces[0] <= 0.0:
        return faces
    cross = np.cross(ea[:, None, :], eb[None, :, :]).reshape(-1, 3)
    ln = np.linalg.norm(cross, axis=1)
    cross = cross[ln > 1e-6] / ln[ln > 1e-6, None]
    if len(cross) == 0:
        return faces
    edges = best(cross)
    return edges if edges[0] < faces[0] else faces


def convex_penetration(va, vb) -> float:
    """Penetration depth (m) of two convex vertex sets by the separating-axis theorem: the
    smallest overlap of their projections over all face normals and edge-pair cross
    products; ≤ 0 means separated (−gap along the best axis)."""
    return _sat(np.asarray(va, dtype=np.float64), np.asarray(vb, dtype=np.float64))[0]


def clip_convex(vertices, normal, offset):
    """Vertices of the convex polytope hull(vertices) ∩ {x · normal ≤ offset} (exact: kept
    vertices plus the edge–plane intersections), or None when nothing is left."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, dtype=np.float64)
    s = v @ normal - offset
    if np.all(s <= 0):
        return v
    if np.all(s >= 0):
        return None
    hull = ConvexHull(v)
    e = np.unique(np.sort(hull.simplices[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    si, sj = s[e[:, 0]], s[e[:, 1]]
    cut = (si < 0) != (sj < 0)
    ei, ej = e[cut, 0], e[cut, 1]
    t = si[cut] / (si[cut] - sj[cut])
    inter = v[ei] + t[:, None] * (v[ej] - v[ei])
    return np.concatenate([v[s <= 0], inter])


def _inside_parent(points, parent_radius: float, parent_planes) -> np.ndarray:
    """Signed violation per point (> 0: outside the parent), parent body frame."""
    if parent_radius > 0:
        return np.linalg.norm(points, axis=1) - parent_radius
    viol = np.full(len(points), np.inf)
    for eq in parent_planes:
        viol = np.minimum(viol, (points @ eq[:, :3].T + eq[:, 3]).max(axis=1))
    return viol


def pieces_inside_parent(pieces, *, parent_radius: float = 0.0, parent_pieces=None, tolerance: float = 0.0) -> bool:
    """True when every vertex of ``pieces`` lies inside the parent (sphere or union of pieces)."""
    planes = None
    if parent_radius <= 0:
        from scipy.spatial import ConvexHull

        planes = [ConvexHull(np.asarray(v)).equations for v, _f in parent_pieces]
    v = np.concatenate([np.asarray(p[0]) for p in pieces])
    return bool(_inside_parent(v, parent_radius, planes).max() <= tolerance)


def _clip_to_parent(v: np.ndarray, c: np.ndarray, parent_radius, parent_planes, scale_ref: float) -> np.ndarray:
    """Move each vertex outside the parent towards ``c`` (bisection on the ray c → v) until it
    is inside; vertices already inside stay. The hull of the result is inside a convex parent."""
    margin = -1e-9 * scale_ref
    viol = _inside_parent(v, parent_radius, parent_planes)
    out = v.copy()
    bad = np.flatnonzero(viol > margin)
    if bad.size == 0:
        return out
    lo = np.zeros(bad.size)
    hi = np.ones(bad.size)
    d = v[bad] - c
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ok = _inside_parent(c + mid[:, None] * d, parent_radius, parent_planes) <= margin
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    out[bad] = c + lo[:, None] * d
    return out


def _fit_inside_parent(verts: list, faces: list, parent_radius, parent_planes, scale_ref: float):
    """Pieces clipped into the parent (:func:`_clip_to_parent` per piece about the piece's
    centroid, hull rebuilt), then, if a vertex still sticks out (a concave parent), a uniform
    shrink about the child's centroid found by bisection. Returns (verts, faces, shrink)."""
    import trimesh

    new_v, new_f = [], []
    for v, f in zip(verts, faces):
        c = v.mean(axis=0)
        cv = _clip_to_parent(v, c, parent_radius, parent_planes, scale_ref)
        if np.array_equal(cv, v):
            new_v.append(v)
            new_f.append(f)
            continue
        m = trimesh.Trimesh(vertices=cv, process=False).convex_hull
        new_v.append(np.asarray(m.vertices, dtype=np.float64))
        new_f.append(np.asarray(m.faces, dtype=np.int64))
    allv = np.concatenate(new_v)
    c = allv.mean(axis=0)

    def ok(s):
        return _inside_parent(c + s * (allv - c), parent_radius, parent_planes).max() <= -1e-9 * scale_ref

    s = 1.0
    if not ok(1.0):
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        s = lo
        new_v = [c + s * (v - c) for v in new_v]
    return new_v, new_f, s


def _vertex_budget(v: np.ndarray, f: np.ndarray, max_vertices: int):
    """A piece with ≤ max_vertices vertices by keeping a subset of its hull vertices
    (geometry.fragments.simplify_convex, no rescaling): the smaller hull lies inside the
    original, so clipping and separation stay valid, and the NSCD hull builder (which
    rescales hulls it has to simplify) leaves it unchanged."""
    import trimesh

    from geometry.fragments import simplify_convex

    if len(v) <= max_vertices:
        return v, f
    sub = simplify_convex(v, int(max_vertices))
    m = trimesh.Trimesh(vertices=sub, process=False).convex_hull
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _simplify_piece(mesh, max_vertices: int):
    """A convex trimesh with ≤ max_vertices vertices and the same volume (scaled about its centroid)."""
    import trimesh

    from geometry.fragments import simplify_convex

    if len(mesh.vertices) <= max_vertices:
        return mesh
    v = simplify_convex(np.asarray(mesh.vertices), int(max_vertices))
    m = trimesh.Trimesh(vertices=v, process=False).convex_hull
    c = m.center_mass
    s = (mesh.volume / m.volume) ** (1.0 / 3.0)
    return trimesh.Trimesh(vertices=c + s * (np.asarray(m.vertices) - c), faces=np.asarray(m.faces), process=False)


def children_from_fragments(
    fragments,
    *,
    parent_position,
    parent_orientation,
    parent_volume: float,
    parent_gc: float,
    parent_radius: float = 0.0,
    parent_pieces=None,
    options: ReplacementOptions | None = None,
) -> list[ChildShape]:
    """Child bodies of one broken grain (module docstring). ``fragments``: list of
    :class:`coupling.breakage.pd_exchange.FragmentPoints` (parent body frame)."""
    from scipy.spatial import ConvexHull

    from geometry.fragments import fragment_polyhedron
    from pd.strength import child_gc

    o = options or ReplacementOptions()
    R = quat_to_matrix(parent_orientation)
    parent_planes = None
    if parent_radius <= 0:
        parent_planes = [ConvexHull(np.asarray(v, dtype=np.float64)).equations for v, _f in parent_pieces]
    scale_ref = (6.0 * parent_volume / np.pi) ** (1.0 / 3.0)
    shapes = []
    for k, fr in enumerate(fragments):
        fs = fragment_polyhedron(fr.points, fr.spacing, max_hull_vertices=int(o.max_hull_vertices))
        convex = (not o.concave_fragments) or fs.is_convex(
            convexity_threshold=o.convexity_threshold, small_diameter=max(o.convex_diameter, 1e-12)
        )
        fallback = False
        if convex or fs.degenerate:
            meshes = [fs.hull]
        else:
            dec = fs.decompose(
                o.decomposition_threshold,
                max_pieces=int(o.max_pieces),
                max_piece_vertices=int(o.max_hull_vertices),
                seed=int(o.seed) + k,
                smoothing_iterations=int(o.decomposition_smoothing),
                time_limit=float(o.decomposition_time_limit) or None,
            )
            meshes = [_simplify_piece(m, o.max_hull_vertices) for m in dec.pieces]
            fallback = bool(dec.fallback)
        verts = [np.asarray(m.vertices, dtype=np.float64) for m in meshes]
        faces = [np.asarray(m.faces, dtype=np.int64) for m in meshes]
        verts, faces, s_fit = _fit_inside_parent(verts, faces, parent_radius, parent_planes, scale_ref)
        _v, c0, _ = compound_mass_properties(list(zip(verts, faces)))
        shapes.append(
            {
                "verts": verts,
                "faces": faces,
                "c": c0,
                "s": 1.0,
                "s_fit": s_fit,
                "fs": fs,
                "fallback": fallback,
                "volume": fr.volume,
                "n": len(fr.points),
                "compound": len(meshes) > 1,
            }
        )
    _separate_children(shapes, scale_ref)
    out = []
    for sh in shapes:
        s = sh["s"]
        pieces = [_vertex_budget(v, f, o.max_hull_vertices) for v, f in zip(sh["verts"], sh["faces"])]
        vgeo, c, inertia = compound_mass_properties(pieces)
        vmat = float(sh["volume"])
        # body frame = principal axes (diagonal inertia): x_world = p + R_parent A x_body
        moments, A = np.linalg.eigh(0.5 * (inertia + inertia.T))
        if np.linalg.det(A) < 0:
            A[:, 2] = -A[:, 2]
        out.append(
            ChildShape(
                pieces=[((v - c) @ A, f) for v, f in pieces],
                position=np.asarray(parent_position, dtype=np.float64) + R @ c,
                orientation=quat_from_matrix(R @ A),
                centroid_parent_frame=c,
                material_volume=vmat,
                geometric_volume=vgeo,
                inertia_per_density=np.diag(moments) * (vmat / vgeo),
                gc=float(child_gc(parent_gc, vmat, parent_volume, o.weibull_modulus)),
                convexity=float(sh["fs"].convexity),
                equivalent_diameter=float(sh["fs"].equivalent_diameter),
                compound=bool(sh["compound"]),
                shrink=float(s * sh["s_fit"]),
                decomposition_fallback=bool(sh["fallback"]),
                points=int(sh["n"]),
            )
        )
    return out


def _separate_children(shapes: list, scale_ref: float, *, max_rounds: int = 20) -> None:
    """Cut overlapping pieces of different children at the mid-plane of their overlap (SAT
    axis of least penetration): each keeps its side, so only the overlap lens is removed."""
    import trimesh

    def radius(sh):
        return max(float(np.linalg.norm(v - sh["c"], axis=1).max()) for v in sh["verts"])

    tol = 1e-9 * scale_ref
    n = len(shapes)
    for _ in range(max_rounds):
        changed = False
        for i in range(n):
            for j in range(i + 1, n):
                A, B = shapes[i], shapes[j]
                if np.linalg.norm(A["c"] - B["c"]) > radius(A) + radius(B):
                    continue
                for pa in range(len(A["verts"])):
                    for pb in range(len(B["verts"])):
                        va, vb = A["verts"][pa], B["verts"][pb]
                        depth, axis, cut = _sat(va, vb)
                        if depth <= tol:
                            continue
                        ca = clip_convex(va, axis, cut - tol)
                        cb = clip_convex(vb, -axis, -cut - tol)
                        for sh, k, cv in ((A, pa, ca), (B, pb, cb)):
                            if cv is None or len(cv) < 4:
                                continue
                            m = trimesh.Trimesh(vertices=cv, process=False).convex_hull
                            if m.volume > 0:
                                sh["verts"][k] = np.asarray(m.vertices, dtype=np.float64)
                                sh["faces"][k] = np.asarray(m.faces, dtype=np.int64)
                        changed = True
        if not changed:
            return
    # last resort: uniform shrink of what still overlaps
    for i in range(n):
        for j in range(i + 1, n):
            A, B = shapes[i], shapes[j]
            for _ in range(50):
                pen = max(convex_penetration(a, b) for a in A["verts"] for b in B["verts"])
                if pen <= tol:
                    break
                for sh in (A, B):
                    f = 1.0 - pen / radius(sh)
                    sh["verts"] = [sh["c"] + f * (v - sh["c"]) for v in sh["verts"]]
                    sh["s"] *= f
