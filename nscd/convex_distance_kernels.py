"""Signed distance of convex hull pairs (float64, frame of hull a): GJK for separated pairs,
the separating-axis test for touching or overlapping ones (:func:`convex_convex_axis`). Warp
functions of the convex narrow phase (:mod:`nscd.convex_kernels`, launcher :mod:`nscd.convex`).

- GJK distance (exact for separated pairs, early out beyond the margin);
- for touching / penetrating pairs the separating-axis test over face normals of both hulls
  and over edge pairs that form a face of the Minkowski difference (Gauss-map test, candidate
  edges pruned to the contact region) gives the exact signed distance and normal, and whether
  the contact is a face contact (normal = a face normal of a or b) or a single point.
"""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (halves the compile time of the convex modules)
wp.set_module_options({"enable_backward": False})


MAX_EDGE_WORDS = 12  # bit mask words for candidate edges (<= 384 edges per hull)
edge_mask_t = wp.types.vector(length=MAX_EDGE_WORDS, dtype=wp.uint32)
simplex_t = wp.types.matrix(shape=(4, 3), dtype=wp.float64)
EDGE_BUFFER = 32  # candidate edges of b kept with their data in registers / local memory
edge_buf_t = wp.types.matrix(shape=(EDGE_BUFFER, 3), dtype=wp.float64)
edge_ids_t = wp.types.vector(length=EDGE_BUFFER, dtype=wp.int32)

D0 = wp.constant(wp.float64(0.0))
D1 = wp.constant(wp.float64(1.0))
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


@wp.func
def plane_n(pl: wp.vec4) -> wp.vec3d:
    """float64 unit normal of a face plane (n, offset)."""
    return wp.vec3d(wp.float64(pl[0]), wp.float64(pl[1]), wp.float64(pl[2]))


@wp.func
def vert_a(convex_vertices: wp.array(dtype=wp.vec3), start: int, k: int) -> wp.vec3d:
    return v3d(convex_vertices[start + k])


@wp.func
def vert_x(convex_vertices: wp.array(dtype=wp.vec3), start: int, k: int, R: wp.mat33d, t: wp.vec3d) -> wp.vec3d:
    return R * v3d(convex_vertices[start + k]) + t


@wp.func
def support_x(
    convex_vertices: wp.array(dtype=wp.vec3), start: int, count: int, R: wp.mat33d, t: wp.vec3d, direction: wp.vec3d
):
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
        w3 = closest_triangle(
            wp.vec3d(W[0, 0], W[0, 1], W[0, 2]),
            wp.vec3d(W[1, 0], W[1, 1], W[1, 2]),
            wp.vec3d(W[2, 0], W[2, 1], W[2, 2]),
        )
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
            degenerate = wp.abs(vol) <= wp.float64(1.0e-14) * (
                wp.dot(p1 - p0, p1 - p0) + wp.dot(p2 - p0, p2 - p0)
            ) * wp.length(p3 - p0)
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
    va0: int,
    vac: int,
    vb0: int,
    vbc: int,
    R: wp.mat33d,
    t: wp.vec3d,
    margin: wp.float64,
    tol: wp.float64,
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
    f0: int,
    fc: int,
    w0: int,
    wc: int,
    R: wp.mat33d,
    t: wp.vec3d,
    margin: wp.float64,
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
        n = R * plane_n(pl)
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
        n = R * plane_n(pl)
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
def edge_normals_b(convex_face_planes: wp.array(dtype=wp.vec4), f0: int, ed: wp.vec4i, R: wp.mat33d):
    """Negated normals (frame of a) of the two faces of edge ``ed`` of hull b (mapped by R):
    the ends of the edge's arc on the Gauss map of −b."""
    return -(R * plane_n(convex_face_planes[f0 + ed[2]])), -(R * plane_n(convex_face_planes[f0 + ed[3]]))


@wp.func
def edge_axis(ea: wp.vec3d, la: wp.float64, eb: wp.vec3d, na: wp.vec3d, nb: wp.vec3d, q0: wp.vec3d, p0: wp.vec3d):
    """Axis m = ±(e_a × e_b)/|e_a × e_b| of an edge pair, oriented along a's outward normals
    na + nb, and the separation m·(q0 − p0) of the edges through p0 (a) and q0 (b). Returns
    (valid, m, separation); not valid for (nearly) parallel edges."""
    m = wp.cross(ea, eb)
    mm = wp.length(m)
    if mm <= wp.float64(1.0e-9) * la * wp.length(eb):
        return False, m, D0
    m = m / mm
    if wp.dot(m, na + nb) < D0:
        m = -m
    return True, m, wp.dot(m, q0 - p0)


@wp.func
def edge_sat(
    convex_vertices: wp.array(dtype=wp.vec3),
    convex_face_planes: wp.array(dtype=wp.vec4),
    convex_edges: wp.array(dtype=wp.vec4i),
    va0: int,
    fa0: int,
    ea0: int,
    eac: int,
    ra: wp.float64,
    vb0: int,
    fb0: int,
    eb0: int,
    ebc: int,
    rb: wp.float64,
    R: wp.mat33d,
    t: wp.vec3d,
    axis: wp.vec3d,
    depth_bound: wp.float64,
    a_max: wp.float64,
    b_min: wp.float64,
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
            nc, nd = edge_normals_b(convex_face_planes, fb0, ed, R)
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
        na = plane_n(pla)
        nb = plane_n(plb)
        bxa = wp.cross(nb, na)
        ea = p1 - p0
        la = wp.length(ea)
        for j in range(nbuf):
            nc = wp.vec3d(bc[j, 0], bc[j, 1], bc[j, 2])
            nd = wp.vec3d(bd[j, 0], bd[j, 1], bd[j, 2])
            dxc = wp.vec3d(bdxc[j, 0], bdxc[j, 1], bdxc[j, 2])
            if not gauss_arcs_cross(na, nb, bxa, nc, nd, dxc):
                continue
            ok, m, sep = edge_axis(
                ea, la, wp.vec3d(be[j, 0], be[j, 1], be[j, 2]), na, nb, wp.vec3d(bq[j, 0], bq[j, 1], bq[j, 2]), p0
            )
            if ok and sep > best:
                best = sep
                bn = m
                bea = e
                beb = bid[j]
        for g in range(ebc):
            if (mask[g >> 5] >> wp.uint32(g & 31)) & wp.uint32(1) == wp.uint32(0):
                continue
            edb = convex_edges[eb0 + g]
            nc, nd = edge_normals_b(convex_face_planes, fb0, edb, R)
            if not gauss_arcs_cross(na, nb, bxa, nc, nd, wp.cross(nd, nc)):
                continue
            q0 = vert_x(convex_vertices, vb0, edb[0], R, t)
            ok, m, sep = edge_axis(ea, la, vert_x(convex_vertices, vb0, edb[1], R, t) - q0, na, nb, q0, p0)
            if ok and sep > best:
                best = sep
                bn = m
                bea = e
                beb = g
    if bea >= 0:
        ed = convex_edges[ea0 + bea]
        edb = convex_edges[eb0 + beb]
        bpa, bpb = closest_segments(
            vert_a(convex_vertices, va0, ed[0]),
            vert_a(convex_vertices, va0, ed[1]),
            vert_x(convex_vertices, vb0, edb[0], R, t),
            vert_x(convex_vertices, vb0, edb[1], R, t),
        )
    return best, bn, bpa, bpb, bea, beb


@wp.func
def hull_extent(convex_vertices: wp.array(dtype=wp.vec3), v0: int, vc: int, R: wp.mat33d, t: wp.vec3d, axis: wp.vec3d):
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
    va0: int,
    vac: int,
    fa0: int,
    fac: int,
    ea0: int,
    eac: int,
    ra: wp.float64,
    vb0: int,
    vbc: int,
    fb0: int,
    fbc: int,
    eb0: int,
    ebc: int,
    rb: wp.float64,
    R: wp.mat33d,
    t: wp.vec3d,
    margin: wp.float64,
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
            c = wp.dot(n, plane_n(pl))
            if c > best_a:
                best_a = c
                fa = f
        best_b = -DBIG
        fb = int(-1)
        for f in range(fbc):
            pl = convex_face_planes[fb0 + f]
            c = -wp.dot(n, R * plane_n(pl))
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
    n = plane_n(pl)
    if sep_b > sep_a + REL_PREFER * wp.float64(0.1) * wp.abs(sep_a) + lin:
        kind = KIND_FACE_B
        sep = sep_b
        face = fb
        pl = convex_face_planes[fb0 + fb]
        n = -(R * plane_n(pl))
    # parallel faces overlapping face to face: the face normal is the minimum axis
    pla = convex_face_planes[fa0 + fa]
    plb = convex_face_planes[fb0 + fb]
    nfa = plane_n(pla)
    nfb = R * plane_n(plb)
    if wp.dot(nfa, nfb) < -FACE_ALIGN and wp.abs(sep_a - sep_b) <= lin:
        return kind, sep, n, face, Z, Z, 0, 0
    b_min, b_max = hull_extent(convex_vertices, vb0, vbc, R, t, n)
    a_min, a_max = hull_extent(convex_vertices, va0, vac, I, Z, n)
    bound = wp.max(-sep, D0) + lin
    esep, en, epa, epb, ea, eb = edge_sat(
        convex_vertices,
        convex_face_planes,
        convex_edges,
        va0,
        fa0,
        ea0,
        eac,
        ra,
        vb0,
        fb0,
        eb0,
        ebc,
        rb,
        R,
        t,
        n,
        bound,
        a_max,
        b_min,
    )
    if ea >= 0 and esep > sep + REL_PREFER * wp.abs(sep) + lin:
        if esep >= margin:
            return KIND_NONE, esep, en, -1, Z, Z, 0, 0
        return KIND_POINT, esep, en, -1, epa, epb, 512 + ea, 512 + eb
    return kind, sep, n, face, Z, Z, 0, 0
