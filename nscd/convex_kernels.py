"""Warp kernels of the convex narrow phase (launcher: :mod:`nscd.convex`).

One thread per broad-phase pair; geometry is done in float64 in the frame of shape a.

- convex–convex: bounding-sphere reject; GJK distance (exact for separated pairs, early out
  beyond the margin); for touching / penetrating pairs the separating-axis test over face
  normals of both hulls and over edge pairs that form a face of the Minkowski difference
  (Gauss-map test, candidate edges pruned to the contact region) gives the exact signed
  distance and normal. A face contact (normal = a face normal) gets a multi-point manifold by
  clipping the incident face against the side planes of the reference face; the clipped points
  with gap < margin are reduced to at most 4 well-spread points. Edge–edge and vertex contacts
  give one point.
- sphere–convex: exact closest point on the hull (face, edge or vertex region).
- convex–plane: hull vertices with gap < margin, reduced to at most 4 well-spread points.

Contacts follow :mod:`nscd.contacts` (normal a → b, gap, point midway, feature in [0, 65535]:
a hash of the contact's features, stable while the touching features stay the same).
"""
from __future__ import annotations

import warp as wp

from nscd.collision_kernels import append_contact
from nscd.constants import SHAPE_CONVEX, SHAPE_PLANE, SHAPE_SPHERE

# forward-only kernels: no adjoint code (halves the compile time of this large module)
wp.set_module_options({"enable_backward": False})


MAX_CLIP = 64  # clipping buffer rows (face loop <= 32 vertices, + <= 32 reference side planes)
MAX_EDGE_WORDS = 12  # bit mask words for candidate edges (<= 384 edges per hull)
MAX_HULL_VERTICES = 128

clip_points_t = wp.types.matrix(shape=(2 * MAX_CLIP, 3), dtype=wp.float64)
clip_ints_t = wp.types.vector(length=2 * MAX_CLIP, dtype=wp.int32)
clip_floats_t = wp.types.vector(length=MAX_CLIP, dtype=wp.float64)
edge_mask_t = wp.types.vector(length=MAX_EDGE_WORDS, dtype=wp.uint32)
simplex_t = wp.types.matrix(shape=(4, 3), dtype=wp.float64)
manifold_points_t = wp.types.matrix(shape=(4, 3), dtype=wp.float64)
EDGE_BUFFER = 32  # candidate edges of b kept with their data in registers / local memory
edge_buf_t = wp.types.matrix(shape=(EDGE_BUFFER, 3), dtype=wp.float64)
edge_ids_t = wp.types.vector(length=EDGE_BUFFER, dtype=wp.int32)

D0 = wp.constant(wp.float64(0.0))
D1 = wp.constant(wp.float64(1.0))
DHALF = wp.constant(wp.float64(0.5))
DBIG = wp.constant(wp.float64(1.0e300))
# relative tolerances (of the smaller bounding radius)
REL_TOUCH = wp.constant(wp.float64(1.0e-5))  # GJK distance below this: touching -> SAT
REL_LIN = wp.constant(wp.float64(1.0e-6))  # linear tolerance for feature preference
FACE_ALIGN = wp.constant(wp.float64(1.0 - 1.0e-6))  # cos angle: GJK normal is a face normal
REL_PREFER = wp.constant(wp.float64(1.0e-2))  # an edge axis must beat faces by 1 % (+ REL_LIN)

GJK_MAX_ITER = 64

KIND_NONE = wp.constant(0)
KIND_FACE_A = wp.constant(1)
KIND_FACE_B = wp.constant(2)
KIND_POINT = wp.constant(3)


# ----------------------------------------------------------------------------- small helpers


@wp.func
def v3d(v: wp.vec3) -> wp.vec3d:
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def v3f(v: wp.vec3d) -> wp.vec3:
    return wp.vec3(float(v[0]), float(v[1]), float(v[2]))


@wp.func
def quat_d(q: wp.quat) -> wp.quatd:
    """float64 copy of a float32 quaternion, renormalised (its rounding would scale rotations)."""
    return wp.normalize(wp.quatd(wp.float64(q[0]), wp.float64(q[1]), wp.float64(q[2]), wp.float64(q[3])))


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


@wp.func
def vert_a(convex_vertices: wp.array(dtype=wp.vec3), start: int, k: int) -> wp.vec3d:
    return v3d(convex_vertices[start + k])


@wp.func
def vert_x(convex_vertices: wp.array(dtype=wp.vec3), start: int, k: int, R: wp.mat33d, t: wp.vec3d) -> wp.vec3d:
    return R * v3d(convex_vertices[start + k]) + t


@wp.func
def support_x(convex_vertices: wp.array(dtype=wp.vec3), start: int, count: int, R: wp.mat33d, t: wp.vec3d,
              direction: wp.vec3d):
    """Support point (frame of a) of a hull mapped by (R, t), and its local vertex index."""
    dl = wp.transpose(R) * direction
    best = -DBIG
    bi = int(0)
    for k in range(count):
        s = wp.dot(v3d(convex_vertices[start + k]), dl)
        if s > best:
            best = s
            bi = k
    return R * v3d(convex_vertices[start + bi]) + t, bi


# ----------------------------------------------------------------------------- GJK (float64)


@wp.func
def closest_segment(p0: wp.vec3d, p1: wp.vec3d):
    """Barycentric weights of the point of segment p0p1 closest to the origin."""
    e = p1 - p0
    ee = wp.dot(e, e)
    t = D0
    if ee > D0:
        t = wp.clamp(-wp.dot(p0, e) / ee, D0, D1)
    return D1 - t, t


@wp.func
def closest_triangle(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    """Barycentric weights (u, v, w) of the point of triangle abc closest to the origin (Ericson 5.1.5)."""
    ab = b - a
    ac = c - a
    d1 = -wp.dot(ab, a)
    d2 = -wp.dot(ac, a)
    if d1 <= D0 and d2 <= D0:
        return wp.vec3d(D1, D0, D0)
    d3 = -wp.dot(ab, b)
    d4 = -wp.dot(ac, b)
    if d3 >= D0 and d4 <= d3:
        return wp.vec3d(D0, D1, D0)
    vc = d1 * d4 - d3 * d2
    if vc <= D0 and d1 >= D0 and d3 <= D0:
        v = d1 / (d1 - d3)
        return wp.vec3d(D1 - v, v, D0)
    d5 = -wp.dot(ab, c)
    d6 = -wp.dot(ac, c)
    if d6 >= D0 and d5 <= d6:
        return wp.vec3d(D0, D0, D1)
    vb = d5 * d2 - d1 * d6
    if vb <= D0 and d2 >= D0 and d6 <= D0:
        w = d2 / (d2 - d6)
        return wp.vec3d(D1 - w, D0, w)
    va = d3 * d6 - d5 * d4
    if va <= D0 and (d4 - d3) >= D0 and (d5 - d6) >= D0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3d(D0, D1 - w, w)
    s = va + vb + vc
    if s <= D0:
        # degenerate (collinear) triangle: best of its edges
        u0, u1 = closest_segment(a, b)
        best = wp.vec3d(u0, u1, D0)
        pb = a * u0 + b * u1
        db = wp.dot(pb, pb)
        u0, u1 = closest_segment(b, c)
        p = b * u0 + c * u1
        if wp.dot(p, p) < db:
            best = wp.vec3d(D0, u0, u1)
            db = wp.dot(p, p)
        u0, u1 = closest_segment(a, c)
        p = a * u0 + c * u1
        if wp.dot(p, p) < db:
            best = wp.vec3d(u0, D0, u1)
        return best
    denom = D1 / s
    v = vb * denom
    w = vc * denom
    return wp.vec3d(D1 - v - w, v, w)


@wp.func
def simplex_closest(W: simplex_t, n: int):
    """Closest point to the origin of the simplex W[0:n] (n = 1..4): weights (vec4d) and inside flag."""
    lam = wp.vec4d(D0, D0, D0, D0)
    inside = int(0)
    if n == 1:
        lam[0] = D1
    elif n == 2:
        u0, u1 = closest_segment(wp.vec3d(W[0, 0], W[0, 1], W[0, 2]), wp.vec3d(W[1, 0], W[1, 1], W[1, 2]))
        lam[0] = u0
        lam[1] = u1
    elif n == 3:
        w3 = closest_triangle(wp.vec3d(W[0, 0], W[0, 1], W[0, 2]), wp.vec3d(W[1, 0], W[1, 1], W[1, 2]),
                              wp.vec3d(W[2, 0], W[2, 1], W[2, 2]))
        lam[0] = w3[0]
        lam[1] = w3[1]
        lam[2] = w3[2]
    else:
        p0 = wp.vec3d(W[0, 0], W[0, 1], W[0, 2])
        p1 = wp.vec3d(W[1, 0], W[1, 1], W[1, 2])
        p2 = wp.vec3d(W[2, 0], W[2, 1], W[2, 2])
        p3 = wp.vec3d(W[3, 0], W[3, 1], W[3, 2])
        vol = wp.dot(p1 - p0, wp.cross(p2 - p0, p3 - p0))
        best = DBIG
        any_out = int(0)
        # faces (i, j, k) opposite vertex m
        for f in range(4):
            i = int(0)
            j = int(1)
            k = int(2)
            m = int(3)
            if f == 1:
                i = 0
                j = 1
                k = 3
                m = 2
            elif f == 2:
                i = 0
                j = 2
                k = 3
                m = 1
            elif f == 3:
                i = 1
                j = 2
                k = 3
                m = 0
            pi = wp.vec3d(W[i, 0], W[i, 1], W[i, 2])
            pj = wp.vec3d(W[j, 0], W[j, 1], W[j, 2])
            pk = wp.vec3d(W[k, 0], W[k, 1], W[k, 2])
            pm = wp.vec3d(W[m, 0], W[m, 1], W[m, 2])
            nf = wp.cross(pj - pi, pk - pi)
            so = -wp.dot(nf, pi)  # origin side
            sm = wp.dot(nf, pm - pi)  # opposite vertex side
            degenerate = wp.abs(vol) <= wp.float64(1.0e-14) * (wp.dot(p1 - p0, p1 - p0) + wp.dot(p2 - p0, p2 - p0)) * wp.length(p3 - p0)
            if so * sm < D0 or degenerate:
                any_out = 1
                w3 = closest_triangle(pi, pj, pk)
                q = pi * w3[0] + pj * w3[1] + pk * w3[2]
                dq = wp.dot(q, q)
                if dq < best:
                    best = dq
                    lam = wp.vec4d(D0, D0, D0, D0)
                    lam[i] = w3[0]
                    lam[j] = w3[1]
                    lam[k] = w3[2]
        if any_out == 0:
            inside = 1
            lam = wp.vec4d(D1, D0, D0, D0)
    return lam, inside


@wp.func
def gjk_distance(
    convex_vertices: wp.array(dtype=wp.vec3),
    va0: int, vac: int, vb0: int, vbc: int,
    R: wp.mat33d, t: wp.vec3d, margin: wp.float64, tol: wp.float64,
):
    """GJK distance between hull a (identity) and hull b (mapped by R, t) in the frame of a.

    Returns (status, distance, point_a, point_b, vertex_a, vertex_b): status 0 = separated by
    more than ``margin`` (early out), 1 = separated (exact distance), 2 = touching or
    overlapping (distance < tol).
    """
    I = wp.identity(n=3, dtype=wp.float64)
    Z = wp.vec3d(D0, D0, D0)
    Wm = simplex_t()
    Am = simplex_t()
    Bm = simplex_t()
    ia = wp.vec4i(0, 0, 0, 0)
    ib = wp.vec4i(0, 0, 0, 0)
    n = int(0)
    # first search direction: between the shape origins (-t points from b to a)
    v = -t
    if wp.dot(t, t) == D0:
        v = vert_a(convex_vertices, va0, 0) - (R * vert_a(convex_vertices, vb0, 0) + t)
    status = int(1)
    pa = Z
    pb = Z
    lam = wp.vec4d(D1, D0, D0, D0)
    vv_prev = DBIG
    for it in range(GJK_MAX_ITER):
        vv = wp.dot(v, v)
        if n > 0 and vv <= tol * tol:
            status = 2
            break
        sa, ka = support_x(convex_vertices, va0, vac, I, Z, -v)
        sb, kb = support_x(convex_vertices, vb0, vbc, R, t, v)
        w = sa - sb
        vw = wp.dot(v, w)
        if vw > D0 and vw * vw > vv * margin * margin:
            status = 0  # lower bound of the distance exceeds the margin
            break
        if n > 0 and (vv - vw <= wp.float64(1.0e-12) * vv or vv >= vv_prev):
            break
        # reject a repeated support point
        dup = int(0)
        for i in range(n):
            if ia[i] == ka and ib[i] == kb:
                dup = 1
        if dup == 1:
            break
        if n > 0:
            vv_prev = vv
        Wm[n] = w
        Am[n] = sa
        Bm[n] = sb
        ia[n] = ka
        ib[n] = kb
        n += 1
        lam, inside = simplex_closest(Wm, n)
        if inside == 1:
            status = 2
            break
        # compact the simplex to the support of lam
        m = int(0)
        v = Z
        for i in range(n):
            if lam[i] > D0:
                Wm[m] = wp.vec3d(Wm[i, 0], Wm[i, 1], Wm[i, 2])
                Am[m] = wp.vec3d(Am[i, 0], Am[i, 1], Am[i, 2])
                Bm[m] = wp.vec3d(Bm[i, 0], Bm[i, 1], Bm[i, 2])
                ia[m] = ia[i]
                ib[m] = ib[i]
                lam[m] = lam[i]
                v = v + wp.vec3d(Wm[m, 0], Wm[m, 1], Wm[m, 2]) * lam[m]
                m += 1
        for i in range(m, 4):
            lam[i] = D0
        n = m
    if n == 0:
        # never built a simplex (first point already within tol or beyond margin)
        pa = vert_a(convex_vertices, va0, 0)
        pb = R * vert_a(convex_vertices, vb0, 0) + t
        return status, wp.length(pa - pb), pa, pb, 0, 0
    pa = Z
    pb = Z
    best = int(0)
    for i in range(n):
        pa = pa + wp.vec3d(Am[i, 0], Am[i, 1], Am[i, 2]) * lam[i]
        pb = pb + wp.vec3d(Bm[i, 0], Bm[i, 1], Bm[i, 2]) * lam[i]
        if lam[i] > lam[best]:
            best = i
    return status, wp.length(pa - pb), pa, pb, ia[best], ib[best]


# ----------------------------------------------------------------------------- separating axes


@wp.func
def seg_point_dist2(p: wp.vec3d, q: wp.vec3d, c: wp.vec3d) -> wp.float64:
    e = q - p
    ee = wp.dot(e, e)
    s = D0
    if ee > D0:
        s = wp.clamp(wp.dot(c - p, e) / ee, D0, D1)
    d = p + e * s - c
    return wp.dot(d, d)


@wp.func
def closest_segments(p1: wp.vec3d, q1: wp.vec3d, p2: wp.vec3d, q2: wp.vec3d):
    """Closest points of segments p1q1 and p2q2 (Ericson 5.1.9)."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    s = D0
    tt = D0
    eps = wp.float64(1.0e-30)
    if a <= eps and e <= eps:
        return p1, p2
    if a <= eps:
        tt = wp.clamp(f / e, D0, D1)
    else:
        c = wp.dot(d1, r)
        if e <= eps:
            s = wp.clamp(-c / a, D0, D1)
        else:
            b = wp.dot(d1, d2)
            den = a * e - b * b
            if den > D0:
                s = wp.clamp((b * f - c * e) / den, D0, D1)
            tt = (b * s + f) / e
            if tt < D0:
                tt = D0
                s = wp.clamp(-c / a, D0, D1)
            elif tt > D1:
                tt = D1
                s = wp.clamp((b - c) / a, D0, D1)
    return p1 + d1 * s, p2 + d2 * tt


@wp.func
def face_sat(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    f0: int, fc: int, w0: int, wc: int, R: wp.mat33d, t: wp.vec3d, margin: wp.float64,
):
    """Max over faces of hull P (mapped into the frame of hull Q by x = R x_p + t) of the
    separation of hull Q (unmapped) along the face normal.

    Returns (separation, face, early_out): early_out when a face separates by more than
    ``margin``. Pruned: with c an interior point of Q, n·c − d bounds the separation of face
    (n, d) from above, so only faces whose bound beats the best so far are scanned.
    """
    c = wp.vec3d(D0, D0, D0)
    for k in range(wc):
        c = c + v3d(convex_vertices[w0 + k])
    c = c / wp.float64(wc)
    # the face with the largest bound first
    bf = int(0)
    ub_max = -DBIG
    for f in range(fc):
        pl = convex_face_planes[f0 + f]
        n = R * wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
        ub = wp.dot(n, c) - (wp.float64(pl[3]) + wp.dot(n, t))
        if ub > ub_max:
            ub_max = ub
            bf = f
    best = -DBIG
    f_first = bf
    for it in range(fc + 1):
        f = f_first
        if it > 0:
            f = it - 1
            if f == f_first:
                continue
        pl = convex_face_planes[f0 + f]
        n = R * wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
        off = wp.float64(pl[3]) + wp.dot(n, t)
        if it > 0 and wp.dot(n, c) - off <= best:
            continue
        mn = DBIG
        for k in range(wc):
            mn = wp.min(mn, wp.dot(n, v3d(convex_vertices[w0 + k])))
        sep = mn - off
        if sep > best:
            best = sep
            bf = f
        if sep > margin:
            return best, bf, 1
    return best, bf, 0


@wp.func
def gauss_arcs_cross(na: wp.vec3d, nb: wp.vec3d, bxa: wp.vec3d, nc: wp.vec3d, nd: wp.vec3d, dxc: wp.vec3d) -> bool:
    """Do the Gauss-map arcs (na, nb) of an edge of a and (nc, nd) of an edge of b (normals of b
    negated) cross, i.e. do the two edges form a face of the Minkowski difference (Gregorius 2013)?"""
    cba = wp.dot(nc, bxa)
    dba = wp.dot(nd, bxa)
    adc = wp.dot(na, dxc)
    bdc = wp.dot(nb, dxc)
    return cba * dba < D0 and adc * bdc < D0 and cba * bdc > D0


@wp.func
def edge_sat(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_edges: wp.array(dtype=wp.vec4i),
    va0: int, fa0: int, ea0: int, eac: int, ra: wp.float64,
    vb0: int, fb0: int, eb0: int, ebc: int, rb: wp.float64,
    R: wp.mat33d, t: wp.vec3d, axis: wp.vec3d, depth_bound: wp.float64,
    a_max: wp.float64, b_min: wp.float64,
):
    """Best separation over edge pairs (edge of a × edge of b) that form a Minkowski face.

    Candidate edges must reach the contact slab along ``axis`` and come within the bounding
    sphere of the other hull inflated by ``depth_bound`` (a witness of a better axis does).
    Returns (separation, normal a→b, point_a, point_b, edge_a, edge_b); separation -DBIG if none.
    """
    # candidate edges of b, the first EDGE_BUFFER with their data in the frame of a
    mask = edge_mask_t()
    bc = edge_buf_t()
    bd = edge_buf_t()
    bdxc = edge_buf_t()
    bq = edge_buf_t()
    be = edge_buf_t()
    bid = edge_ids_t()
    nbuf = int(0)
    rr = ra + depth_bound
    for e in range(ebc):
        ed = convex_edges[eb0 + e]
        q0 = vert_x(convex_vertices, vb0, ed[0], R, t)
        q1 = vert_x(convex_vertices, vb0, ed[1], R, t)
        if wp.min(wp.dot(axis, q0), wp.dot(axis, q1)) > a_max + depth_bound:
            continue
        if seg_point_dist2(q0, q1, wp.vec3d(D0, D0, D0)) > rr * rr:
            continue
        if nbuf < EDGE_BUFFER:
            plc = convex_face_planes[fb0 + ed[2]]
            pld = convex_face_planes[fb0 + ed[3]]
            nc = -(R * wp.vec3d(wp.float64(plc[0]), wp.float64(plc[1]), wp.float64(plc[2])))
            nd = -(R * wp.vec3d(wp.float64(pld[0]), wp.float64(pld[1]), wp.float64(pld[2])))
            bc[nbuf] = nc
            bd[nbuf] = nd
            bdxc[nbuf] = wp.cross(nd, nc)
            bq[nbuf] = q0
            be[nbuf] = q1 - q0
            bid[nbuf] = e
            nbuf += 1
        else:
            word = e >> 5
            mask[word] = mask[word] | (wp.uint32(1) << wp.uint32(e & 31))
    best = -DBIG
    bn = axis
    bpa = wp.vec3d(D0, D0, D0)
    bpb = wp.vec3d(D0, D0, D0)
    bea = int(-1)
    beb = int(-1)
    rr = rb + depth_bound
    for e in range(eac):
        ed = convex_edges[ea0 + e]
        p0 = vert_a(convex_vertices, va0, ed[0])
        p1 = vert_a(convex_vertices, va0, ed[1])
        if wp.max(wp.dot(axis, p0), wp.dot(axis, p1)) < b_min - depth_bound:
            continue
        if seg_point_dist2(p0, p1, t) > rr * rr:
            continue
        pla = convex_face_planes[fa0 + ed[2]]
        plb = convex_face_planes[fa0 + ed[3]]
        na = wp.vec3d(wp.float64(pla[0]), wp.float64(pla[1]), wp.float64(pla[2]))
        nb = wp.vec3d(wp.float64(plb[0]), wp.float64(plb[1]), wp.float64(plb[2]))
        bxa = wp.cross(nb, na)
        ea = p1 - p0
        la = wp.length(ea)
        for j in range(nbuf):
            nc = wp.vec3d(bc[j, 0], bc[j, 1], bc[j, 2])
            nd = wp.vec3d(bd[j, 0], bd[j, 1], bd[j, 2])
            dxc = wp.vec3d(bdxc[j, 0], bdxc[j, 1], bdxc[j, 2])
            if not gauss_arcs_cross(na, nb, bxa, nc, nd, dxc):
                continue
            eb = wp.vec3d(be[j, 0], be[j, 1], be[j, 2])
            m = wp.cross(ea, eb)
            mm = wp.length(m)
            if mm <= wp.float64(1.0e-9) * la * wp.length(eb):
                continue
            m = m / mm
            if wp.dot(m, na + nb) < D0:
                m = -m
            sep = wp.dot(m, wp.vec3d(bq[j, 0], bq[j, 1], bq[j, 2]) - p0)
            if sep > best:
                best = sep
                bn = m
                bea = e
                beb = bid[j]
        for g in range(ebc):
            if (mask[g >> 5] >> wp.uint32(g & 31)) & wp.uint32(1) == wp.uint32(0):
                continue
            edb = convex_edges[eb0 + g]
            plc = convex_face_planes[fb0 + edb[2]]
            pld = convex_face_planes[fb0 + edb[3]]
            nc = -(R * wp.vec3d(wp.float64(plc[0]), wp.float64(plc[1]), wp.float64(plc[2])))
            nd = -(R * wp.vec3d(wp.float64(pld[0]), wp.float64(pld[1]), wp.float64(pld[2])))
            if not gauss_arcs_cross(na, nb, bxa, nc, nd, wp.cross(nd, nc)):
                continue
            q0 = vert_x(convex_vertices, vb0, edb[0], R, t)
            q1 = vert_x(convex_vertices, vb0, edb[1], R, t)
            eb = q1 - q0
            m = wp.cross(ea, eb)
            mm = wp.length(m)
            if mm <= wp.float64(1.0e-9) * la * wp.length(eb):
                continue
            m = m / mm
            if wp.dot(m, na + nb) < D0:
                m = -m
            sep = wp.dot(m, q0 - p0)
            if sep > best:
                best = sep
                bn = m
                bea = e
                beb = g
    if bea >= 0:
        ed = convex_edges[ea0 + bea]
        edb = convex_edges[eb0 + beb]
        bpa, bpb = closest_segments(vert_a(convex_vertices, va0, ed[0]), vert_a(convex_vertices, va0, ed[1]),
                                    vert_x(convex_vertices, vb0, edb[0], R, t), vert_x(convex_vertices, vb0, edb[1], R, t))
    return best, bn, bpa, bpb, bea, beb


@wp.func
def hull_extent(convex_vertices: wp.array(dtype=wp.vec3), v0: int, vc: int, R: wp.mat33d, t: wp.vec3d,
                axis: wp.vec3d):
    mn = DBIG
    mx = -DBIG
    for k in range(vc):
        s = wp.dot(axis, vert_x(convex_vertices, v0, k, R, t))
        mn = wp.min(mn, s)
        mx = wp.max(mx, s)
    return mn, mx


@wp.func
def convex_convex_axis(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_edges: wp.array(dtype=wp.vec4i),
    va0: int, vac: int, fa0: int, fac: int, ea0: int, eac: int, ra: wp.float64,
    vb0: int, vbc: int, fb0: int, fbc: int, eb0: int, ebc: int, rb: wp.float64,
    R: wp.mat33d, t: wp.vec3d, margin: wp.float64,
):
    """Signed distance and contact type of hull a (identity) and hull b (R, t), frame of a.

    Returns (kind, separation, normal a→b, face, point_a, point_b, feat_a, feat_b):
    kind 0 = no contact within margin; 1 / 2 = face contact with reference face ``face`` of
    a / b; 3 = single point (witness points point_a, point_b; feature ids feat_a, feat_b).
    """
    Z = wp.vec3d(D0, D0, D0)
    I = wp.identity(n=3, dtype=wp.float64)
    up = wp.vec3d(D0, D0, D1)
    scale = wp.min(ra, rb)
    lin = REL_LIN * scale
    dc = wp.length(t)
    if dc > ra + rb + margin:
        return KIND_NONE, dc - ra - rb, up, -1, Z, Z, 0, 0
    status, dist, pa, pb, ka, kb = gjk_distance(convex_vertices, va0, vac, vb0, vbc, R, t, margin, REL_TOUCH * scale)
    if status == 0 or (status == 1 and dist >= margin):
        return KIND_NONE, dist, up, -1, Z, Z, 0, 0
    Rt = wp.transpose(R)
    if status == 1:
        n = (pb - pa) / dist
        # is the normal a face normal of a or of b?
        best_a = -DBIG
        fa = int(-1)
        for f in range(fac):
            pl = convex_face_planes[fa0 + f]
            c = wp.dot(n, wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2])))
            if c > best_a:
                best_a = c
                fa = f
        best_b = -DBIG
        fb = int(-1)
        for f in range(fbc):
            pl = convex_face_planes[fb0 + f]
            c = -wp.dot(n, R * wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2])))
            if c > best_b:
                best_b = c
                fb = f
        if best_a >= FACE_ALIGN and best_a >= best_b:
            return KIND_FACE_A, dist, n, fa, pa, pb, 0, 0
        if best_b >= FACE_ALIGN:
            return KIND_FACE_B, dist, n, fb, pa, pb, 0, 0
        return KIND_POINT, dist, n, -1, pa, pb, ka, kb
    # touching or overlapping: separating-axis test (exact signed distance)
    sep_a, fa, out_a = face_sat(convex_vertices, convex_face_planes, fa0, fac, vb0, vbc, Rt, -(Rt * t), margin)
    if out_a == 1:
        return KIND_NONE, sep_a, up, -1, Z, Z, 0, 0
    # faces of b: separation of a's vertices below b's face planes (frame of a)
    sep_b, fb, out_b = face_sat(convex_vertices, convex_face_planes, fb0, fbc, va0, vac, R, t, margin)
    if out_b == 1:
        return KIND_NONE, sep_b, up, -1, Z, Z, 0, 0
    kind = KIND_FACE_A
    sep = sep_a
    face = fa
    pl = convex_face_planes[fa0 + fa]
    n = wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
    if sep_b > sep_a + REL_PREFER * wp.float64(0.1) * wp.abs(sep_a) + lin:
        kind = KIND_FACE_B
        sep = sep_b
        face = fb
        pl = convex_face_planes[fb0 + fb]
        n = -(R * wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2])))
    # parallel faces overlapping face to face: the face normal is the minimum axis
    pla = convex_face_planes[fa0 + fa]
    plb = convex_face_planes[fb0 + fb]
    nfa = wp.vec3d(wp.float64(pla[0]), wp.float64(pla[1]), wp.float64(pla[2]))
    nfb = R * wp.vec3d(wp.float64(plb[0]), wp.float64(plb[1]), wp.float64(plb[2]))
    if wp.dot(nfa, nfb) < -FACE_ALIGN and wp.abs(sep_a - sep_b) <= lin:
        return kind, sep, n, face, Z, Z, 0, 0
    b_min, b_max = hull_extent(convex_vertices, vb0, vbc, R, t, n)
    a_min, a_max = hull_extent(convex_vertices, va0, vac, I, Z, n)
    bound = wp.max(-sep, D0) + lin
    esep, en, epa, epb, ea, eb = edge_sat(convex_vertices, convex_face_planes, convex_edges,
                                          va0, fa0, ea0, eac, ra, vb0, fb0, eb0, ebc, rb,
                                          R, t, n, bound, a_max, b_min)
    if ea >= 0 and esep > sep + REL_PREFER * wp.abs(sep) + lin:
        if esep >= margin:
            return KIND_NONE, esep, en, -1, Z, Z, 0, 0
        return KIND_POINT, esep, en, -1, epa, epb, 512 + ea, 512 + eb
    return kind, sep, n, face, Z, Z, 0, 0


# ----------------------------------------------------------------------------- manifolds


@wp.func
def reduce_manifold(P: clip_points_t, G: clip_ints_t, base: int, count: int, normal: wp.vec3d,
                    gaps: clip_floats_t):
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
    # orient p0 p1 p2 counter-clockwise about the normal
    sgn = D1
    if wp.dot(wp.cross(p1 - p0, p2 - p0), normal) < D0:
        sgn = -D1
    i3 = int(-1)
    omax = wp.float64(1.0e-9) * dmax * dmax
    for i in range(count):
        q = wp.vec3d(P[base + i, 0], P[base + i, 1], P[base + i, 2])
        o1 = -sgn * wp.dot(wp.cross(p1 - p0, q - p0), normal)
        o2 = -sgn * wp.dot(wp.cross(p2 - p1, q - p1), normal)
        o3 = -sgn * wp.dot(wp.cross(p0 - p2, q - p2), normal)
        o = wp.max(o1, wp.max(o2, o3))
        if o > omax:
            omax = o
            i3 = i
    sel[3] = i3
    return sel


@wp.func
def face_manifold(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_face_vertex_start: wp.array(dtype=wp.int32),
    convex_face_vertex_count: wp.array(dtype=wp.int32),
    convex_face_vertices: wp.array(dtype=wp.int32),
    rv0: int, rf0: int, ref_face: int, Rr: wp.mat33d, tr: wp.vec3d,
    iv0: int, if0: int, ifc: int, Ri: wp.mat33d, ti: wp.vec3d,
    margin: wp.float64,
):
    """Clip the incident face of hull i against the reference face of hull r (frame of a).

    Returns (count, points, gaps, tags, reference normal): up to 4 well-spread clipped points
    (on the incident surface, frame of a) with gap to the reference plane < margin, and their
    feature tags."""
    P = clip_points_t()
    G = clip_ints_t()
    C = clip_ints_t()
    pl = convex_face_planes[rf0 + ref_face]
    nr = Rr * wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
    dr = wp.float64(pl[3]) + wp.dot(nr, tr)
    # incident face: most anti-parallel to the reference normal
    fi = int(0)
    cmin = DBIG
    for f in range(ifc):
        qpl = convex_face_planes[if0 + f]
        c = wp.dot(Ri * wp.vec3d(wp.float64(qpl[0]), wp.float64(qpl[1]), wp.float64(qpl[2])), nr)
        if c < cmin:
            cmin = c
            fi = f
    s0 = convex_face_vertex_start[if0 + fi]
    sc = convex_face_vertex_count[if0 + fi]
    n_in = int(0)
    base = int(0)
    for k in range(sc):
        vid = convex_face_vertices[s0 + k]
        P[k] = Ri * v3d(convex_vertices[iv0 + vid]) + ti
        G[k] = vid  # tag: incident vertex
        C[k] = vid  # carrier of the segment leaving this point: incident edge starting at vid
        n_in += 1
    rs0 = convex_face_vertex_start[rf0 + ref_face]
    rsc = convex_face_vertex_count[rf0 + ref_face]
    for j in range(rsc):
        rvid = convex_face_vertices[rs0 + j]
        rvid_next = convex_face_vertices[rs0 + (j + 1) % rsc]
        a = Rr * v3d(convex_vertices[rv0 + rvid]) + tr
        b = Rr * v3d(convex_vertices[rv0 + rvid_next]) + tr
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
                    x = p + (q - p) * (dp / (dp - dq))
                    P[out + n_out] = x
                    cp = C[kp]
                    if cp >= 0:
                        G[out + n_out] = 1000 + cp * 128 + rvid
                    else:
                        G[out + n_out] = 20000 + rvid  # reference corner
                    C[out + n_out] = -1 - rvid
                    n_out += 1
            elif dp > D0 and dq <= D0:
                if n_out < MAX_CLIP:
                    x = p + (q - p) * (dp / (dp - dq))
                    P[out + n_out] = x
                    cp = C[kp]
                    if cp >= 0:
                        G[out + n_out] = 1000 + cp * 128 + rvid
                    else:
                        G[out + n_out] = 20000 + rvid
                    C[out + n_out] = cp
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
def plane_manifold(convex_vertices: wp.array(dtype=wp.vec3), v0: int, vc: int, npl: wp.vec3d, off: wp.float64,
                   margin: wp.float64, margin_base: wp.float64):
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
            sgn = D1
            if wp.dot(wp.cross(p1 - p0, p2 - p0), npl) < D0:
                sgn = -D1
            omax = wp.float64(1.0e-9) * dmax * dmax
            for k in range(vc):
                x = vert_a(convex_vertices, v0, k)
                if wp.dot(npl, x) + off < margin:
                    o1 = -sgn * wp.dot(wp.cross(p1 - p0, x - p0), npl)
                    o2 = -sgn * wp.dot(wp.cross(p2 - p1, x - p1), npl)
                    o3 = -sgn * wp.dot(wp.cross(p0 - p2, x - p2), npl)
                    o = wp.max(o1, wp.max(o2, o3))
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
def sphere_convex(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_face_vertex_start: wp.array(dtype=wp.int32),
    convex_face_vertex_count: wp.array(dtype=wp.int32),
    convex_face_vertices: wp.array(dtype=wp.int32),
    v0: int, f0: int, fc: int, c: wp.vec3d, r: wp.float64, margin: wp.float64,
):
    """Exact signed distance of a sphere (centre c, radius r, hull frame) to a hull.

    Returns (hit, gap, normal hull→sphere, point on the hull surface, face)."""
    best = -DBIG
    bf = int(0)
    for f in range(fc):
        pl = convex_face_planes[f0 + f]
        s = wp.dot(wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2])), c) - wp.float64(pl[3])
        if s > best:
            best = s
            bf = f
    pl = convex_face_planes[f0 + bf]
    nf = wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
    if best - r >= margin:
        return 0, best - r, nf, c, bf
    if best <= D0:
        return 1, best - r, nf, c - nf * best, bf
    # outside: closest point over the faces the centre sees
    dmin = DBIG
    xc = c
    for f in range(fc):
        pl = convex_face_planes[f0 + f]
        n = wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))
        s = wp.dot(n, c) - wp.float64(pl[3])
        if s <= D0:
            continue
        proj = c - n * s
        s0 = convex_face_vertex_start[f0 + f]
        sc = convex_face_vertex_count[f0 + f]
        inside = int(1)
        for k in range(sc):
            a = v3d(convex_vertices[v0 + convex_face_vertices[s0 + k]])
            b = v3d(convex_vertices[v0 + convex_face_vertices[s0 + (k + 1) % sc]])
            if wp.dot(wp.cross(b - a, proj - a), n) < D0:
                inside = 0
        if inside == 1:
            if s < dmin:
                dmin = s
                xc = proj
                bf = f
        else:
            for k in range(sc):
                a = v3d(convex_vertices[v0 + convex_face_vertices[s0 + k]])
                b = v3d(convex_vertices[v0 + convex_face_vertices[s0 + (k + 1) % sc]])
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
def shape_pair_axis(
    shape_radius: wp.array(dtype=wp.float32),
    shape_vertex_start: wp.array(dtype=wp.int32),
    shape_vertex_count: wp.array(dtype=wp.int32),
    shape_face_start: wp.array(dtype=wp.int32),
    shape_face_count: wp.array(dtype=wp.int32),
    shape_edge_start: wp.array(dtype=wp.int32),
    shape_edge_count: wp.array(dtype=wp.int32),
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_edges: wp.array(dtype=wp.vec4i),
    sa: int, sb: int, R: wp.mat33d, t: wp.vec3d, margin: wp.float64,
):
    """:func:`convex_convex_axis` of CONVEX shapes sa (identity) and sb (R, t), hull ranges
    looked up from the packed model arrays."""
    return convex_convex_axis(
        convex_vertices, convex_face_planes, convex_edges,
        shape_vertex_start[sa], shape_vertex_count[sa], shape_face_start[sa], shape_face_count[sa],
        shape_edge_start[sa], shape_edge_count[sa], wp.float64(shape_radius[sa]),
        shape_vertex_start[sb], shape_vertex_count[sb], shape_face_start[sb], shape_face_count[sb],
        shape_edge_start[sb], shape_edge_count[sb], wp.float64(shape_radius[sb]), R, t, margin)


@wp.kernel
def convex_narrow_kernel(
    # Model:
    shape_body: wp.array(dtype=wp.int32),
    shape_type: wp.array(dtype=wp.int32),
    shape_radius: wp.array(dtype=wp.float32),
    shape_vertex_start: wp.array(dtype=wp.int32),
    shape_vertex_count: wp.array(dtype=wp.int32),
    shape_face_start: wp.array(dtype=wp.int32),
    shape_face_count: wp.array(dtype=wp.int32),
    shape_edge_start: wp.array(dtype=wp.int32),
    shape_edge_count: wp.array(dtype=wp.int32),
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_face_vertex_start: wp.array(dtype=wp.int32),
    convex_face_vertex_count: wp.array(dtype=wp.int32),
    convex_face_vertices: wp.array(dtype=wp.int32),
    convex_edges: wp.array(dtype=wp.vec4i),
    margin: float,
    pair_capacity: int,
    contact_capacity: int,
    # State in:
    shape_world_q: wp.array(dtype=wp.transform),
    shape_sweep: wp.array(dtype=wp.float32),
    pair_shape: wp.array(dtype=wp.vec2i),
    pair_count: wp.array(dtype=wp.int32),
    # State out:
    contact_count: wp.array(dtype=wp.int32),
    contact_overflow: wp.array(dtype=wp.int32),
    contact_shape_a: wp.array(dtype=wp.int32),
    contact_shape_b: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_point: wp.array(dtype=wp.vec3),
    contact_normal: wp.array(dtype=wp.vec3),
    contact_gap: wp.array(dtype=wp.float32),
    contact_feature: wp.array(dtype=wp.int32),
):
    """Contacts of every pair with a CONVEX shape (convex–convex, sphere–convex, convex–plane)
    with gap < margin + s_a + s_b, s = the shapes' sweeps over the coming step (as the broad
    phase and the sphere narrow phase: speculative contacts against tunnelling)."""
    tid = wp.tid()
    if tid >= wp.min(pair_count[0], pair_capacity):
        return
    pr = pair_shape[tid]
    sa = pr[0]
    sb = pr[1]
    ta = shape_type[sa]
    tb = shape_type[sb]
    if ta != SHAPE_CONVEX and tb != SHAPE_CONVEX:
        return
    mg = wp.float64(margin + shape_sweep[sa] + shape_sweep[sb])
    ba = shape_body[sa]
    bb = shape_body[sb]
    Ra, pa_w, Rb, pb_w, R, t = pair_frames(shape_world_q[sa], shape_world_q[sb])
    if ta == SHAPE_CONVEX and tb == SHAPE_CONVEX:
        va0 = shape_vertex_start[sa]
        vb0 = shape_vertex_start[sb]
        fa0 = shape_face_start[sa]
        fb0 = shape_face_start[sb]
        fac = shape_face_count[sa]
        fbc = shape_face_count[sb]
        kind, sep, n, face, wpa, wpb, ka, kb = shape_pair_axis(
            shape_radius, shape_vertex_start, shape_vertex_count, shape_face_start, shape_face_count,
            shape_edge_start, shape_edge_count, convex_vertices, convex_face_planes, convex_edges, sa, sb, R, t, mg)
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
            m, pts, g4, tags, nr = face_manifold(convex_vertices, convex_face_planes, convex_face_vertex_start,
                                                 convex_face_vertex_count, convex_face_vertices,
                                                 rv0, rf0, face, Rr, tr, iv0, if0, ifc, Ri, ti, mg)
            if m > 0:
                n_ab = nr
                if kind == KIND_FACE_B:
                    n_ab = -nr
                nw = v3f(Ra * n_ab)
                for s in range(m):
                    g = g4[s]
                    x = wp.vec3d(pts[s, 0], pts[s, 1], pts[s, 2]) - nr * (DHALF * g)
                    if append_contact(sa, sb, ba, bb, v3f(Ra * x + pa_w), nw, float(g),
                                      feature_hash(kind, face, tags[s], 0), contact_capacity, contact_count,
                                      contact_overflow, contact_shape_a, contact_shape_b, contact_body_a,
                                      contact_body_b, contact_point, contact_normal, contact_gap,
                                      contact_feature) == 0:
                        return
                return
            # clipping lost every point (grazing contact): the deepest incident vertex
            if kind == KIND_FACE_A:
                kind = KIND_POINT
                q, kq = support_x(convex_vertices, vb0, shape_vertex_count[sb], R, t, -n)
                wpb = q
                wpa = q - n * sep
                ka = face
                kb = kq
            else:
                q, kq = support_x(convex_vertices, va0, shape_vertex_count[sa], I, Z, n)
                wpa = q
                wpb = q + n * sep
                ka = kq
                kb = face
                kind = KIND_POINT
        # single point
        x = (wpa + wpb) * DHALF
        append_contact(sa, sb, ba, bb, v3f(Ra * x + pa_w), v3f(Ra * n), float(sep),
                       feature_hash(KIND_POINT, 0, ka, kb), contact_capacity, contact_count, contact_overflow,
                       contact_shape_a, contact_shape_b, contact_body_a, contact_body_b, contact_point,
                       contact_normal, contact_gap, contact_feature)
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
    v0 = shape_vertex_start[sc]
    vc = shape_vertex_count[sc]
    f0 = shape_face_start[sc]
    fc = shape_face_count[sc]
    Rct = wp.transpose(Rc)
    if to == SHAPE_SPHERE:
        c = Rct * (po_w - pc_w)
        r = wp.float64(shape_radius[so])
        hit, gap, n, xc, face = sphere_convex(convex_vertices, convex_face_planes, convex_face_vertex_start,
                                              convex_face_vertex_count, convex_face_vertices,
                                              v0, f0, fc, c, r, mg)
        if hit == 0:
            return
        x = xc + n * (DHALF * gap)
        n_ab = n
        if flip == 1:
            n_ab = -n
        append_contact(sa, sb, ba, bb, v3f(Rc * x + pc_w), v3f(Rc * n_ab), float(gap), 0, contact_capacity,
                       contact_count, contact_overflow, contact_shape_a, contact_shape_b, contact_body_a,
                       contact_body_b, contact_point, contact_normal, contact_gap, contact_feature)
        return
    if to != SHAPE_PLANE:
        return
    # plane: boundary through its origin, outward normal = its +z axis
    npl = Rct * (Ro * wp.vec3d(D0, D0, D1))
    off = wp.dot(Rct * (pc_w - po_w), npl)
    m, pts, g4, tags = plane_manifold(convex_vertices, v0, vc, npl, off, mg, wp.float64(margin))
    n_ab = -npl  # convex -> plane
    if flip == 1:
        n_ab = npl
    nw = v3f(Rc * n_ab)
    for s in range(m):
        g = g4[s]
        x = wp.vec3d(pts[s, 0], pts[s, 1], pts[s, 2]) - npl * (DHALF * g)
        if append_contact(sa, sb, ba, bb, v3f(Rc * x + pc_w), nw, float(g), feature_hash(KIND_POINT, 1, tags[s], 0),
                          contact_capacity, contact_count, contact_overflow, contact_shape_a, contact_shape_b,
                          contact_body_a, contact_body_b, contact_point, contact_normal, contact_gap,
                          contact_feature) == 0:
            return


@wp.kernel
def convex_distance_kernel(
    # Model:
    shape_radius: wp.array(dtype=wp.float32),
    shape_vertex_start: wp.array(dtype=wp.int32),
    shape_vertex_count: wp.array(dtype=wp.int32),
    shape_face_start: wp.array(dtype=wp.int32),
    shape_face_count: wp.array(dtype=wp.int32),
    shape_edge_start: wp.array(dtype=wp.int32),
    shape_edge_count: wp.array(dtype=wp.int32),
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_edges: wp.array(dtype=wp.vec4i),
    # State in:
    shape_world_q: wp.array(dtype=wp.transform),
    pair_shape: wp.array(dtype=wp.vec2i),
    # State out:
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
    kind, sep, n, face, wpa, wpb, ka, kb = shape_pair_axis(
        shape_radius, shape_vertex_start, shape_vertex_count, shape_face_start, shape_face_count, shape_edge_start,
        shape_edge_count, convex_vertices, convex_face_planes, convex_edges, sa, sb, R, t, wp.float64(1.0e30))
    out_kind[tid] = kind
    out_distance[tid] = sep
    out_normal[tid] = Ra * n
