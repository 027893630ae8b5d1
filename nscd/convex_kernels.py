"""Warp kernels of the convex narrow phase (launcher: :mod:`nscd.convex`).

One thread per broad-phase pair; geometry is done in float64 in the frame of shape a.

- convex–convex: bounding-sphere reject, then the signed distance and contact type of
  :func:`nscd.convex_distance_kernels.convex_convex_axis` (GJK, separating axes). A face
  contact (normal = a face normal) gets a multi-point manifold by clipping the incident face
  against the side planes of the reference face; the clipped points with gap < margin are
  reduced to at most 4 well-spread points. Edge–edge and vertex contacts give one point.
- sphere–convex: exact closest point on the hull (face, edge or vertex region).
- convex–plane: hull vertices with gap < margin, reduced to at most 4 well-spread points.

Contacts follow :mod:`nscd.contacts` (normal a → b, gap, point midway, feature in [0, 65535]:
a hash of the contact's features, stable while the touching features stay the same).
"""

from __future__ import annotations

import warp as wp

from nscd.broadphase_kernels import BroadPhaseData, ShapeData, pair_total, pair_types
from nscd.collision_kernels import append_contact
from nscd.constants import SHAPE_CONVEX, SHAPE_PLANE, SHAPE_SPHERE
from nscd.contacts import ContactData
from nscd.convex_distance_kernels import (
    D0,
    D1,
    DBIG,
    KIND_FACE_A,
    KIND_FACE_B,
    KIND_NONE,
    KIND_POINT,
    convex_convex_axis,
    plane_n,
    quat_d,
    support_x,
    v3d,
    v3f,
    vert_a,
)

# forward-only kernels: no adjoint code (halves the compile time of this large module)
wp.set_module_options({"enable_backward": False})


MAX_CLIP = 64  # clipping buffer rows (face loop <= 32 vertices, + <= 32 reference side planes)

clip_points_t = wp.types.matrix(shape=(2 * MAX_CLIP, 3), dtype=wp.float64)
clip_ints_t = wp.types.vector(length=2 * MAX_CLIP, dtype=wp.int32)
clip_floats_t = wp.types.vector(length=MAX_CLIP, dtype=wp.float64)
manifold_points_t = wp.types.matrix(shape=(4, 3), dtype=wp.float64)

DHALF = wp.constant(wp.float64(0.5))


@wp.struct
class ConvexHulls:
    """The model's convex hull arrays as one kernel argument (nscd.model.Model, docs/design.md;
    built once per model by :func:`nscd.convex.convex_hulls`): per shape its bounding radius and
    the ranges of its vertices, faces and edges in the flat hull arrays."""

    shape_radius: wp.array(dtype=wp.float32)
    shape_vertex_start: wp.array(dtype=wp.int32)
    shape_vertex_count: wp.array(dtype=wp.int32)
    shape_face_start: wp.array(dtype=wp.int32)
    shape_face_count: wp.array(dtype=wp.int32)
    shape_edge_start: wp.array(dtype=wp.int32)
    shape_edge_count: wp.array(dtype=wp.int32)
    convex_vertices: wp.array(dtype=wp.vec3)
    convex_face_planes: wp.array(dtype=wp.vec4)
    convex_face_vertex_start: wp.array(dtype=wp.int32)
    convex_face_vertex_count: wp.array(dtype=wp.int32)
    convex_face_vertices: wp.array(dtype=wp.int32)
    convex_edges: wp.array(dtype=wp.vec4i)


# multipliers of feature_hash, typed constants (a literal above 2³¹ would pass through int32)
_HASH_KIND = wp.constant(wp.uint32(2654435761))
_HASH_REF = wp.constant(wp.uint32(2246822519))
_HASH_A = wp.constant(wp.uint32(3266489917))


@wp.func
def feature_hash(kind: int, ref: int, a: int, b: int) -> int:
    """16-bit hash of a contact's features (stable for the same features)."""
    h = wp.uint32(kind + 1) * _HASH_KIND
    h = h ^ (wp.uint32(ref + 7) * _HASH_REF)
    h = h ^ (wp.uint32(a + 13) * _HASH_A)
    h = h ^ (wp.uint32(b + 17) * wp.uint32(668265263))
    h = h ^ (h >> wp.uint32(16))
    return int(h & wp.uint32(65535))


# ----------------------------------------------------------------------------- manifolds


@wp.func
def ccw_sign(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, normal: wp.vec3d) -> wp.float64:
    """+1 if p0 p1 p2 run counter-clockwise about ``normal``, else −1."""
    sgn = D1
    if wp.dot(wp.cross(p1 - p0, p2 - p0), normal) < D0:
        sgn = -D1
    return sgn


@wp.func
def outside_triangle(
    p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, sgn: wp.float64, q: wp.vec3d, normal: wp.vec3d
) -> wp.float64:
    """How far q lies outside triangle p0 p1 p2 (orientation ``sgn`` about ``normal``): the
    largest of its (scaled) distances beyond the three edges, ≤ 0 inside."""
    o1 = -sgn * wp.dot(wp.cross(p1 - p0, q - p0), normal)
    o2 = -sgn * wp.dot(wp.cross(p2 - p1, q - p1), normal)
    o3 = -sgn * wp.dot(wp.cross(p0 - p2, q - p2), normal)
    return wp.max(o1, wp.max(o2, o3))


@wp.func
def reduce_manifold(P: clip_points_t, G: clip_ints_t, base: int, count: int, normal: wp.vec3d, gaps: clip_floats_t):
    """Indices (vec4i, -1 unused) of up to 4 well-spread points of P[base : base+count]:
    the deepest, the farthest from it, the largest triangle, the point farthest outside it."""
    sel = wp.vec4i(-1, -1, -1, -1)
    if count <= 0:
        return sel
    i0 = int(0)
    for i in range(count):
        if gaps[i] < gaps[i0]:
            i0 = i
    sel[0] = i0
    if count == 1:
        return sel
    p0 = wp.vec3d(P[base + i0, 0], P[base + i0, 1], P[base + i0, 2])
    i1 = int(-1)
    dmax = D0
    for i in range(count):
        d = wp.length(wp.vec3d(P[base + i, 0], P[base + i, 1], P[base + i, 2]) - p0)
        if d > dmax:
            dmax = d
            i1 = i
    if i1 < 0:
        return sel
    sel[1] = i1
    p1 = wp.vec3d(P[base + i1, 0], P[base + i1, 1], P[base + i1, 2])
    i2 = int(-1)
    amax = D0
    for i in range(count):
        a = wp.dot(wp.cross(p1 - p0, wp.vec3d(P[base + i, 0], P[base + i, 1], P[base + i, 2]) - p0), normal)
        if wp.abs(a) > amax:
            amax = wp.abs(a)
            i2 = i
    if i2 < 0 or amax <= wp.float64(1.0e-9) * dmax * dmax:
        return sel
    sel[2] = i2
    p2 = wp.vec3d(P[base + i2, 0], P[base + i2, 1], P[base + i2, 2])
    sgn = ccw_sign(p0, p1, p2, normal)
    i3 = int(-1)
    omax = wp.float64(1.0e-9) * dmax * dmax
    for i in range(count):
        o = outside_triangle(p0, p1, p2, sgn, wp.vec3d(P[base + i, 0], P[base + i, 1], P[base + i, 2]), normal)
        if o > omax:
            omax = o
            i3 = i
    sel[3] = i3
    return sel


@wp.func
def clip_point(p: wp.vec3d, q: wp.vec3d, dp: wp.float64, dq: wp.float64) -> wp.vec3d:
    """Where segment pq crosses a side plane, from the signed distances dp, dq of its ends."""
    return p + (q - p) * (dp / (dp - dq))


@wp.func
def crossing_tag(carrier: int, rvid: int) -> int:
    """Feature tag of a clipped point on the side plane leaving reference vertex rvid: incident
    edge × reference side (carrier ≥ 0: the incident edge starting at vertex ``carrier``), or the
    reference corner (the segment lies on an earlier side plane, carrier < 0)."""
    if carrier >= 0:
        return 1000 + carrier * 128 + rvid
    return 20000 + rvid


@wp.func
def face_manifold(
    hulls: ConvexHulls,
    rv0: int,
    rf0: int,
    ref_face: int,
    Rr: wp.mat33d,
    tr: wp.vec3d,
    iv0: int,
    if0: int,
    ifc: int,
    Ri: wp.mat33d,
    ti: wp.vec3d,
    margin: wp.float64,
):
    """Clip the incident face of hull i against the reference face of hull r (frame of a).

    Returns (count, points, gaps, tags, reference normal): up to 4 well-spread clipped points
    (on the incident surface, frame of a) with gap to the reference plane < margin, and their
    feature tags."""
    P = clip_points_t()
    G = clip_ints_t()
    C = clip_ints_t()
    pl = hulls.convex_face_planes[rf0 + ref_face]
    nr = Rr * plane_n(pl)
    dr = wp.float64(pl[3]) + wp.dot(nr, tr)
    # incident face: most anti-parallel to the reference normal
    fi = int(0)
    cmin = DBIG
    for f in range(ifc):
        qpl = hulls.convex_face_planes[if0 + f]
        c = wp.dot(Ri * plane_n(qpl), nr)
        if c < cmin:
            cmin = c
            fi = f
    s0 = hulls.convex_face_vertex_start[if0 + fi]
    sc = hulls.convex_face_vertex_count[if0 + fi]
    n_in = int(0)
    base = int(0)
    for k in range(sc):
        vid = hulls.convex_face_vertices[s0 + k]
        P[k] = Ri * v3d(hulls.convex_vertices[iv0 + vid]) + ti
        G[k] = vid  # tag: incident vertex
        C[k] = vid  # carrier of the segment leaving this point: incident edge starting at vid
        n_in += 1
    rs0 = hulls.convex_face_vertex_start[rf0 + ref_face]
    rsc = hulls.convex_face_vertex_count[rf0 + ref_face]
    for j in range(rsc):
        rvid = hulls.convex_face_vertices[rs0 + j]
        rvid_next = hulls.convex_face_vertices[rs0 + (j + 1) % rsc]
        a = Rr * v3d(hulls.convex_vertices[rv0 + rvid]) + tr
        b = Rr * v3d(hulls.convex_vertices[rv0 + rvid_next]) + tr
        side = wp.cross(b - a, nr)
        out = MAX_CLIP - base  # write to the other half
        n_out = int(0)
        for k in range(n_in):
            kp = base + k
            kq = base + (k + 1) % n_in
            p = wp.vec3d(P[kp, 0], P[kp, 1], P[kp, 2])
            q = wp.vec3d(P[kq, 0], P[kq, 1], P[kq, 2])
            dp = wp.dot(side, p - a)
            dq = wp.dot(side, q - a)
            if dp <= D0 and dq <= D0:
                if n_out < MAX_CLIP:
                    P[out + n_out] = q
                    G[out + n_out] = G[kq]
                    C[out + n_out] = C[kq]
                    n_out += 1
            elif dp <= D0 and dq > D0:
                if n_out < MAX_CLIP:
                    P[out + n_out] = clip_point(p, q, dp, dq)
                    G[out + n_out] = crossing_tag(C[kp], rvid)
                    C[out + n_out] = -1 - rvid
                    n_out += 1
            elif dp > D0 and dq <= D0:
                if n_out < MAX_CLIP:
                    P[out + n_out] = clip_point(p, q, dp, dq)
                    G[out + n_out] = crossing_tag(C[kp], rvid)
                    C[out + n_out] = C[kp]
                    n_out += 1
                if n_out < MAX_CLIP:
                    P[out + n_out] = q
                    G[out + n_out] = G[kq]
                    C[out + n_out] = C[kq]
                    n_out += 1
        base = out
        n_in = n_out
        if n_in == 0:
            break
    # keep points within the margin, packed at the front of the current half
    gaps = clip_floats_t()
    m = int(0)
    for k in range(n_in):
        x = wp.vec3d(P[base + k, 0], P[base + k, 1], P[base + k, 2])
        g = wp.dot(nr, x) - dr
        if g < margin:
            P[base + m] = x
            G[base + m] = G[base + k]
            gaps[m] = g
            m += 1
    sel = reduce_manifold(P, G, base, m, nr, gaps)
    pts = manifold_points_t()
    g4 = wp.vec4d(D0, D0, D0, D0)
    tags = wp.vec4i(0, 0, 0, 0)
    cnt = int(0)
    for s in range(4):
        i = sel[s]
        if i >= 0:
            pts[cnt] = wp.vec3d(P[base + i, 0], P[base + i, 1], P[base + i, 2])
            g4[cnt] = gaps[i]
            tags[cnt] = G[base + i]
            cnt += 1
    return cnt, pts, g4, tags, nr


# ----------------------------------------------------------------------------- kernels


@wp.func
def plane_manifold(
    convex_vertices: wp.array(dtype=wp.vec3),
    v0: int,
    vc: int,
    npl: wp.vec3d,
    off: wp.float64,
    margin: wp.float64,
    margin_base: wp.float64,
):
    """Hull vertices with gap g = npl·x + off < margin (hull frame), reduced to at most 4 well-spread
    ones (deepest, farthest from it, largest triangle, farthest outside it) by passes over the
    vertices. Returns (count, points, gaps, vertex ids).

    ``margin`` = ``margin_base`` + the shapes' sweeps: when the swept margin reaches beyond
    the deepest vertex g_min by more than ``margin_base``, only vertices with
    g < g_min + margin_base (the nearest features, e.g. the 4 corners of the face closing
    in) are candidates, so far vertices (the back face) do not displace them from the 4
    spread points; without sweeps the window is ``margin``."""
    pts = manifold_points_t()
    g4 = wp.vec4d(D0, D0, D0, D0)
    tags = wp.vec4i(-1, -1, -1, -1)
    i0 = int(-1)
    gmin = DBIG
    for k in range(vc):
        g = wp.dot(npl, vert_a(convex_vertices, v0, k)) + off
        if g < margin and g < gmin:
            gmin = g
            i0 = k
    if i0 < 0:
        return 0, pts, g4, tags
    margin = wp.min(margin, wp.max(margin_base, gmin + margin_base + wp.float64(1.0e-6) * wp.abs(gmin)))
    p0 = vert_a(convex_vertices, v0, i0)
    i1 = int(-1)
    dmax = D0
    for k in range(vc):
        x = vert_a(convex_vertices, v0, k)
        if wp.dot(npl, x) + off < margin:
            d = wp.length(x - p0)
            if d > dmax:
                dmax = d
                i1 = k
    i2 = int(-1)
    i3 = int(-1)
    if i1 >= 0:
        p1 = vert_a(convex_vertices, v0, i1)
        amax = wp.float64(1.0e-9) * dmax * dmax
        for k in range(vc):
            x = vert_a(convex_vertices, v0, k)
            if wp.dot(npl, x) + off < margin:
                a = wp.abs(wp.dot(wp.cross(p1 - p0, x - p0), npl))
                if a > amax:
                    amax = a
                    i2 = k
        if i2 >= 0:
            p2 = vert_a(convex_vertices, v0, i2)
            sgn = ccw_sign(p0, p1, p2, npl)
            omax = wp.float64(1.0e-9) * dmax * dmax
            for k in range(vc):
                x = vert_a(convex_vertices, v0, k)
                if wp.dot(npl, x) + off < margin:
                    o = outside_triangle(p0, p1, p2, sgn, x, npl)
                    if o > omax:
                        omax = o
                        i3 = k
    sel = wp.vec4i(i0, i1, i2, i3)
    cnt = int(0)
    for s in range(4):
        k = sel[s]
        if k >= 0:
            x = vert_a(convex_vertices, v0, k)
            pts[cnt] = x
            g4[cnt] = wp.dot(npl, x) + off
            tags[cnt] = k
            cnt += 1
    return cnt, pts, g4, tags


@wp.func
def sphere_convex(hulls: ConvexHulls, v0: int, f0: int, fc: int, c: wp.vec3d, r: wp.float64, margin: wp.float64):
    """Exact signed distance of a sphere (centre c, radius r, hull frame) to a hull.

    Returns (hit, gap, normal hull→sphere, point on the hull surface, face)."""
    best = -DBIG
    bf = int(0)
    for f in range(fc):
        pl = hulls.convex_face_planes[f0 + f]
        s = wp.dot(plane_n(pl), c) - wp.float64(pl[3])
        if s > best:
            best = s
            bf = f
    pl = hulls.convex_face_planes[f0 + bf]
    nf = plane_n(pl)
    if best - r >= margin:
        return 0, best - r, nf, c, bf
    if best <= D0:
        return 1, best - r, nf, c - nf * best, bf
    # outside: closest point over the faces the centre sees
    dmin = DBIG
    xc = c
    for f in range(fc):
        pl = hulls.convex_face_planes[f0 + f]
        n = plane_n(pl)
        s = wp.dot(n, c) - wp.float64(pl[3])
        if s <= D0:
            continue
        proj = c - n * s
        s0 = hulls.convex_face_vertex_start[f0 + f]
        sc = hulls.convex_face_vertex_count[f0 + f]
        inside = int(1)
        for k in range(sc):
            a = v3d(hulls.convex_vertices[v0 + hulls.convex_face_vertices[s0 + k]])
            b = v3d(hulls.convex_vertices[v0 + hulls.convex_face_vertices[s0 + (k + 1) % sc]])
            if wp.dot(wp.cross(b - a, proj - a), n) < D0:
                inside = 0
        if inside == 1:
            if s < dmin:
                dmin = s
                xc = proj
                bf = f
        else:
            for k in range(sc):
                a = v3d(hulls.convex_vertices[v0 + hulls.convex_face_vertices[s0 + k]])
                b = v3d(hulls.convex_vertices[v0 + hulls.convex_face_vertices[s0 + (k + 1) % sc]])
                e = b - a
                u = wp.clamp(wp.dot(c - a, e) / wp.dot(e, e), D0, D1)
                x = a + e * u
                d = wp.length(c - x)
                if d < dmin:
                    dmin = d
                    xc = x
                    bf = f
    n = nf
    if dmin > wp.float64(1.0e-12) * r:
        n = (c - xc) / dmin
    if dmin - r >= margin:
        return 0, dmin - r, n, xc, bf
    return 1, dmin - r, n, xc, bf


@wp.func
def pair_frames(Xa: wp.transform, Xb: wp.transform):
    """float64 world frames of two shapes and b's pose in the frame of a.

    Returns (Ra, pa, Rb, pb, R, t): rotation matrices from renormalised float64 quaternions,
    world origins, and R = Raᵀ Rb, t = Raᵀ (pb − pa)."""
    pa = v3d(wp.transform_get_translation(Xa))
    pb = v3d(wp.transform_get_translation(Xb))
    Ra = wp.quat_to_matrix(quat_d(wp.transform_get_rotation(Xa)))
    Rb = wp.quat_to_matrix(quat_d(wp.transform_get_rotation(Xb)))
    return Ra, pa, Rb, pb, wp.transpose(Ra) * Rb, wp.transpose(Ra) * (pb - pa)


@wp.func
def shape_pair_axis(hulls: ConvexHulls, sa: int, sb: int, R: wp.mat33d, t: wp.vec3d, margin: wp.float64):
    """:func:`convex_convex_axis` of CONVEX shapes sa (identity) and sb (R, t), hull ranges
    looked up from the packed model arrays."""
    return convex_convex_axis(
        hulls.convex_vertices,
        hulls.convex_face_planes,
        hulls.convex_edges,
        hulls.shape_vertex_start[sa],
        hulls.shape_vertex_count[sa],
        hulls.shape_face_start[sa],
        hulls.shape_face_count[sa],
        hulls.shape_edge_start[sa],
        hulls.shape_edge_count[sa],
        wp.float64(hulls.shape_radius[sa]),
        hulls.shape_vertex_start[sb],
        hulls.shape_vertex_count[sb],
        hulls.shape_face_start[sb],
        hulls.shape_face_count[sb],
        hulls.shape_edge_start[sb],
        hulls.shape_edge_count[sb],
        wp.float64(hulls.shape_radius[sb]),
        R,
        t,
        margin,
    )


@wp.func
def append_manifold(
    contacts: ContactData,
    sa: int,
    sb: int,
    ba: int,
    bb: int,
    count: int,
    pts: manifold_points_t,
    g4: wp.vec4d,
    tags: wp.vec4i,
    nr: wp.vec3d,
    R: wp.mat33d,
    p: wp.vec3d,
    nw: wp.vec3,
    kind: int,
    ref: int,
):
    """Append the ``count`` manifold points (gaps g4 along the reference normal nr, frame
    (R, p) → world, world normal a → b ``nw``), each midway between the surfaces: x − nr g/2,
    feature hash (kind, ref, tag); stops at a full buffer."""
    for s in range(count):
        g = g4[s]
        x = wp.vec3d(pts[s, 0], pts[s, 1], pts[s, 2]) - nr * (DHALF * g)
        if (
            append_contact(contacts, sa, sb, ba, bb, v3f(R * x + p), nw, float(g), feature_hash(kind, ref, tags[s], 0))
            == 0
        ):
            return


@wp.kernel
def convex_narrow_kernel(
    # Model:
    shapes: ShapeData,
    hulls: ConvexHulls,
    margin: float,
    # Data in:
    bp: BroadPhaseData,
    # Data out:
    contacts: ContactData,
):
    """Contacts of every pair with a CONVEX shape (convex–convex, sphere–convex, convex–plane)
    with gap < margin + s_a + s_b, s = the shapes' sweeps over the coming step (as the broad
    phase and the sphere narrow phase: speculative contacts against tunnelling)."""
    tid = wp.tid()
    if tid >= pair_total(bp):
        return
    sa, sb, ta, tb = pair_types(bp, shapes, tid)
    if ta != SHAPE_CONVEX and tb != SHAPE_CONVEX:
        return
    mg = wp.float64(margin + bp.shape_sweep[sa] + bp.shape_sweep[sb])
    ba = shapes.shape_body[sa]
    bb = shapes.shape_body[sb]
    Ra, pa_w, Rb, pb_w, R, t = pair_frames(bp.shape_world_q[sa], bp.shape_world_q[sb])
    if ta == SHAPE_CONVEX and tb == SHAPE_CONVEX:
        va0 = hulls.shape_vertex_start[sa]
        vb0 = hulls.shape_vertex_start[sb]
        fa0 = hulls.shape_face_start[sa]
        fb0 = hulls.shape_face_start[sb]
        fac = hulls.shape_face_count[sa]
        fbc = hulls.shape_face_count[sb]
        kind, sep, n, face, wpa, wpb, ka, kb = shape_pair_axis(hulls, sa, sb, R, t, mg)
        if kind == KIND_NONE:
            return
        I = wp.identity(n=3, dtype=wp.float64)
        Z = wp.vec3d(D0, D0, D0)
        if kind == KIND_FACE_A or kind == KIND_FACE_B:
            # reference hull r, incident hull i (frames mapped into the frame of a)
            rv0 = va0
            rf0 = fa0
            Rr = I
            tr = Z
            iv0 = vb0
            if0 = fb0
            ifc = fbc
            Ri = R
            ti = t
            if kind == KIND_FACE_B:
                rv0 = vb0
                rf0 = fb0
                Rr = R
                tr = t
                iv0 = va0
                if0 = fa0
                ifc = fac
                Ri = I
                ti = Z
            m, pts, g4, tags, nr = face_manifold(hulls, rv0, rf0, face, Rr, tr, iv0, if0, ifc, Ri, ti, mg)
            if m > 0:
                n_ab = nr
                if kind == KIND_FACE_B:
                    n_ab = -nr
                append_manifold(contacts, sa, sb, ba, bb, m, pts, g4, tags, nr, Ra, pa_w, v3f(Ra * n_ab), kind, face)
                return
            # clipping lost every point (grazing contact): the deepest incident vertex
            if kind == KIND_FACE_A:
                kind = KIND_POINT
                q, kq = support_x(hulls.convex_vertices, vb0, hulls.shape_vertex_count[sb], R, t, -n)
                wpb = q
                wpa = q - n * sep
                ka = face
                kb = kq
            else:
                q, kq = support_x(hulls.convex_vertices, va0, hulls.shape_vertex_count[sa], I, Z, n)
                wpa = q
                wpb = q + n * sep
                ka = kq
                kb = face
                kind = KIND_POINT
        # single point
        x = (wpa + wpb) * DHALF
        append_contact(
            contacts, sa, sb, ba, bb, v3f(Ra * x + pa_w), v3f(Ra * n), float(sep), feature_hash(KIND_POINT, 0, ka, kb)
        )
        return

    # sphere–convex or plane–convex: work in the frame of the convex shape c
    flip = int(0)
    sc = sa
    so = sb
    Rc = Ra
    pc_w = pa_w
    Ro = Rb
    po_w = pb_w
    to = tb
    if tb == SHAPE_CONVEX:
        flip = 1
        sc = sb
        so = sa
        Rc = Rb
        pc_w = pb_w
        Ro = Ra
        po_w = pa_w
        to = ta
    v0 = hulls.shape_vertex_start[sc]
    vc = hulls.shape_vertex_count[sc]
    f0 = hulls.shape_face_start[sc]
    fc = hulls.shape_face_count[sc]
    Rct = wp.transpose(Rc)
    if to == SHAPE_SPHERE:
        c = Rct * (po_w - pc_w)
        r = wp.float64(hulls.shape_radius[so])
        hit, gap, n, xc, face = sphere_convex(hulls, v0, f0, fc, c, r, mg)
        if hit == 0:
            return
        x = xc + n * (DHALF * gap)
        n_ab = n
        if flip == 1:
            n_ab = -n
        append_contact(contacts, sa, sb, ba, bb, v3f(Rc * x + pc_w), v3f(Rc * n_ab), float(gap), 0)
        return
    if to != SHAPE_PLANE:
        return
    # plane: boundary through its origin, outward normal = its +z axis
    npl = Rct * (Ro * wp.vec3d(D0, D0, D1))
    off = wp.dot(Rct * (pc_w - po_w), npl)
    m, pts, g4, tags = plane_manifold(hulls.convex_vertices, v0, vc, npl, off, mg, wp.float64(margin))
    n_ab = -npl  # convex -> plane
    if flip == 1:
        n_ab = npl
    append_manifold(contacts, sa, sb, ba, bb, m, pts, g4, tags, npl, Rc, pc_w, v3f(Rc * n_ab), KIND_POINT, 1)


@wp.kernel
def convex_distance_kernel(
    # Model:
    hulls: ConvexHulls,
    # Data in:
    shape_world_q: wp.array(dtype=wp.transform),
    pair_shape: wp.array(dtype=wp.vec2i),
    # Data out:
    out_kind: wp.array(dtype=wp.int32),
    out_distance: wp.array(dtype=wp.float64),
    out_normal: wp.array(dtype=wp.vec3d),
):
    """Signed distance (m, negative = penetration depth) and unit normal a→b (world) of convex pairs."""
    tid = wp.tid()
    pr = pair_shape[tid]
    sa = pr[0]
    sb = pr[1]
    Ra, pa_w, Rb, pb_w, R, t = pair_frames(shape_world_q[sa], shape_world_q[sb])
    kind, sep, n, face, wpa, wpb, ka, kb = shape_pair_axis(hulls, sa, sb, R, t, wp.float64(1.0e30))
    out_kind[tid] = kind
    out_distance[tid] = sep
    out_normal[tid] = Ra * n
