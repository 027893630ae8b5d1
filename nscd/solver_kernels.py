"""Warp kernels of the projected Gauss–Seidel / Jacobi solver (launcher: :mod:`nscd.solver`).

Cone complementarity problem (Anitescu & Tasora 2010), per contact c with frame
D_c = [n, t1, t2] and impulses γ_c = (γ_n, γ_u, γ_w) (N·s; eq. 5–6 of the paper):

    g_c = D_cᵀ u + b_c,   u = (v_b + ω_b × r_b) − (v_a + ω_a × r_a),
    b_c = ((φ_c − ε)/h, 0, 0) for φ_c > ε (speculative), (max((φ_c + ε)/h, −v_rec), 0, 0)
          for φ_c < −ε (overlap), 0 for |φ_c| ≤ ε (resting; ε = gap_tolerance absorbs the
          float32 rounding of positions, which φ/h would turn into velocity noise),
    γ_c ← Π_K(γ_c − (ω/W̄_c) g_c),

with W̄_c = trace(W_cc)/3 the averaged diagonal of the contact's 3×3 Delassus block
W_cc = D_cᵀ M⁻¹ D_c (Chrono's choice, keeps the cone projection Euclidean), or W_nn for a
frictionless contact (normal row only, tangential solve skipped). Π_K is Chrono's projection
onto the Coulomb cone ‖γ_t‖ ≤ μ γ_n.
"""
from __future__ import annotations

import warp as wp

from nscd.constants import BODY_DYNAMIC, BODY_FORCE_CONTROLLED

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})

EMPTY_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
HASH_MULT = wp.constant(wp.uint64(11400714819323198485))


# ----------------------------------------------------------------------------- helpers


@wp.func
def contact_tangents(n: wp.vec3):
    """Orthonormal tangents (t1, t2) of unit normal n, continuous away from n ≈ ±x."""
    a = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.8:
        a = wp.vec3(0.0, 1.0, 0.0)
    t1 = wp.normalize(wp.cross(n, a))
    t2 = wp.cross(n, t1)
    return t1, t2


@wp.func
def project_cone(g: wp.vec3, mu: float):
    """Chrono's projection onto ‖(γ_u, γ_w)‖ ≤ μ γ_n."""
    gn = g[0]
    gt = wp.sqrt(g[1] * g[1] + g[2] * g[2])
    if mu <= 0.0:
        return wp.vec3(wp.max(gn, 0.0), 0.0, 0.0)
    if gt <= mu * gn:
        return g
    if mu * gt <= -gn:
        return wp.vec3(0.0, 0.0, 0.0)
    gn_new = (mu * gt + gn) / (mu * mu + 1.0)
    s = mu * gn_new / gt
    return wp.vec3(gn_new, g[1] * s, g[2] * s)


@wp.func
def contact_key(sa: int, sb: int, feature: int, shape_count: int):
    """(shape pair, feature) → uint64 key for warm-start matching."""
    return (wp.uint64(sa) * wp.uint64(shape_count) + wp.uint64(sb)) * wp.uint64(65536) + wp.uint64(feature & 65535)


@wp.func
def key_slot(key: wp.uint64, mask: int):
    return int((key * HASH_MULT) >> wp.uint64(33)) & mask


@wp.func
def _row_w(d: wp.vec3, ra: wp.vec3, rb: wp.vec3, ima: wp.vec3, imb: wp.vec3, Ia: wp.mat33, Ib: wp.mat33):
    """dᵀ (M_a⁻¹ + M_b⁻¹) d including rotation: Σ dᵀ D d + (r × d)ᵀ I⁻¹ (r × d)."""
    ca = wp.cross(ra, d)
    cb = wp.cross(rb, d)
    lin = d[0] * d[0] * (ima[0] + imb[0]) + d[1] * d[1] * (ima[1] + imb[1]) + d[2] * d[2] * (ima[2] + imb[2])
    return lin + wp.dot(ca, Ia * ca) + wp.dot(cb, Ib * cb)


@wp.func
def _frame_to_world(g: wp.vec3, n: wp.vec3, t1: wp.vec3, t2: wp.vec3):
    """Contact-frame vector (normal, t1, t2 components) → world: g_n n + g_u t1 + g_w t2."""
    return g[0] * n + g[1] * t1 + g[2] * t2


@wp.func
def _point_velocity_difference(va: wp.vec3, wa: wp.vec3, vb: wp.vec3, wb: wp.vec3, ra: wp.vec3, rb: wp.vec3):
    """(v_b + ω_b × r_b) − (v_a + ω_a × r_a) (m/s) from the bodies' velocities."""
    return (vb + wp.cross(wb, rb)) - (va + wp.cross(wa, ra))


@wp.func
def _relative_velocity(
    ba: int,
    bb: int,
    ra: wp.vec3,
    rb: wp.vec3,
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Velocity of b's contact point relative to a's: (v_b + ω_b × r_b) − (v_a + ω_a × r_a)."""
    return _point_velocity_difference(body_v[ba], body_w[ba], body_v[bb], body_w[bb], ra, rb)


@wp.func
def _inverse_mass_delta(inv_mass: wp.vec3, inv_inertia: wp.mat33, r: wp.vec3, P: wp.vec3):
    """(Δv m/s, Δω rad/s) = (M⁻¹ P, I⁻¹ (r × P)) for impulse P (N·s) at lever arm r (m)."""
    return wp.cw_mul(inv_mass, P), inv_inertia * wp.cross(r, P)


@wp.func
def _body_delta(
    b: int,
    r: wp.vec3,
    P: wp.vec3,
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
):
    """Velocity change (Δv, Δω) = (M⁻¹ P, I⁻¹ (r × P)) of body b under impulse P at lever arm r."""
    return _inverse_mass_delta(body_inv_mass_vec[b], body_inv_inertia_world[b], r, P)


@wp.func
def _scatter_impulse(
    ba: int,
    bb: int,
    ra: wp.vec3,
    rb: wp.vec3,
    P: wp.vec3,
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    dv: wp.array(dtype=wp.vec3),
    dw: wp.array(dtype=wp.vec3),
):
    """Atomic dv/dw −= a's (Δv, Δω), += b's for impulse P on b (−P on a)."""
    dva, dwa = _body_delta(ba, ra, P, body_inv_mass_vec, body_inv_inertia_world)
    dvb, dwb = _body_delta(bb, rb, P, body_inv_mass_vec, body_inv_inertia_world)
    wp.atomic_sub(dv, ba, dva)
    wp.atomic_sub(dw, ba, dwa)
    wp.atomic_add(dv, bb, dvb)
    wp.atomic_add(dw, bb, dwb)


# ----------------------------------------------------------------------------- bodies


@wp.kernel
def integrate_velocity_kernel(
    # Model:
    body_flags: wp.array(dtype=wp.int32),
    body_inv_mass: wp.array(dtype=wp.float32),
    body_inv_inertia: wp.array(dtype=wp.mat33),
    body_dof_mask: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    dt: float,
    # State in:
    body_q: wp.array(dtype=wp.transform),
    body_v_in: wp.array(dtype=wp.vec3),
    body_w_in: wp.array(dtype=wp.vec3),
    body_f_in: wp.array(dtype=wp.vec3),
    body_torque_in: wp.array(dtype=wp.vec3),
    # State out:
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    body_f_out: wp.array(dtype=wp.vec3),
    body_torque_out: wp.array(dtype=wp.vec3),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
):
    """Free velocities v* = v + h M⁻¹ (f + m g), ω* = ω + h I⁻¹(τ − ω × Iω) (eq. 6 without
    contacts), and the solver's per-body inverse mass (masked) and world inverse inertia."""
    i = wp.tid()
    flag = body_flags[i]
    v = body_v_in[i]
    w = body_w_in[i]
    f = body_f_in[i]
    tau = body_torque_in[i]
    body_f_out[i] = f
    body_torque_out[i] = tau
    im = body_inv_mass[i]
    R = wp.quat_to_matrix(wp.transform_get_rotation(body_q[i]))
    if flag == BODY_DYNAMIC:
        Iinv = R * body_inv_inertia[i] * wp.transpose(R)
        v = v + dt * (gravity + im * f)
        # I_w = R I_b Rᵀ; gyroscopic term with the world inertia
        # invert a scaled copy: for sub-millimetre grains the entries of I⁻¹ reach 1e16 and
        # det(I⁻¹) overflows float32 (wp.inverse then returns zeros or NaN)
        Ib_inv = body_inv_inertia[i]
        scale = float(0.0)
        for r in range(3):
            for c in range(3):
                scale = wp.max(scale, wp.abs(Ib_inv[r, c]))
        Iw = wp.mat33(0.0)
        if scale > 0.0:
            Iw = R * (wp.inverse(Ib_inv * (1.0 / scale)) * (1.0 / scale)) * wp.transpose(R)
        w = w + dt * (Iinv * (tau - wp.cross(w, Iw * w)))
        body_inv_mass_vec[i] = wp.vec3(im, im, im)
        body_inv_inertia_world[i] = Iinv
    elif flag == BODY_FORCE_CONTROLLED:
        mask = body_dof_mask[i]
        v = wp.cw_mul(mask, v + dt * im * f)
        w = wp.vec3(0.0, 0.0, 0.0)
        body_inv_mass_vec[i] = im * mask
        body_inv_inertia_world[i] = wp.mat33(0.0)
    else:
        body_inv_mass_vec[i] = wp.vec3(0.0, 0.0, 0.0)
        body_inv_inertia_world[i] = wp.mat33(0.0)
    body_v[i] = v
    body_w[i] = w


@wp.kernel
def integrate_pose_kernel(
    # Model:
    dt: float,
    # State in:
    body_q_in: wp.array(dtype=wp.transform),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    # State out:
    body_q_out: wp.array(dtype=wp.transform),
):
    """Semi-implicit Euler: p ← p + h v, q ← normalize(q + h/2 (ω, 0) ⊗ q)."""
    i = wp.tid()
    X = body_q_in[i]
    p = wp.transform_get_translation(X) + dt * body_v[i]
    q = wp.transform_get_rotation(X)
    w = body_w[i]
    dq = wp.quat(w[0], w[1], w[2], 0.0) * q
    q = wp.normalize(wp.quat(q[0] + 0.5 * dt * dq[0], q[1] + 0.5 * dt * dq[1], q[2] + 0.5 * dt * dq[2],
                             q[3] + 0.5 * dt * dq[3]))
    body_q_out[i] = wp.transform(p, q)


# ----------------------------------------------------------------------------- contacts


@wp.kernel
def count_body_contacts_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    # State out:
    body_contact_count: wp.array(dtype=wp.int32),
):
    """Contacts per body (mass splitting of the Jacobi variant)."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    wp.atomic_add(body_contact_count, contact_body_a[c], 1)
    wp.atomic_add(body_contact_count, contact_body_b[c], 1)


@wp.kernel
def prepare_contacts_kernel(
    # Model:
    shape_material: wp.array(dtype=wp.int32),
    material_friction: wp.array(dtype=wp.float32),
    material_count: int,
    shape_count: int,
    contact_capacity: int,
    dt: float,
    recovery_speed_max: float,
    gap_tolerance: float,
    omega: float,
    split_masses: int,
    warm_start_factor: float,
    warm_start_separating: float,
    table_mask: int,
    # State in:
    body_q: wp.array(dtype=wp.transform),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    body_contact_count: wp.array(dtype=wp.int32),
    contact_count: wp.array(dtype=wp.int32),
    contact_shape_a: wp.array(dtype=wp.int32),
    contact_shape_b: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_point: wp.array(dtype=wp.vec3),
    contact_normal: wp.array(dtype=wp.vec3),
    contact_gap: wp.array(dtype=wp.float32),
    contact_feature: wp.array(dtype=wp.int32),
    table_key: wp.array(dtype=wp.uint64),
    table_index: wp.array(dtype=wp.int32),
    prev_impulse: wp.array(dtype=wp.vec3),
    prev_separating: wp.array(dtype=wp.int32),
    # State out:
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    c_key: wp.array(dtype=wp.uint64),
    contact_impulse: wp.array(dtype=wp.vec3),
):
    """Per-contact frame, lever arms, friction μ(a, b), step ω/W̄, bias b_n and the
    warm-start impulse: ws × the previous step's γ of the same (shape pair, feature), else 0;
    ws = warm_start_factor, × warm_start_separating for a contact that ended the previous
    step pushing its bodies apart faster than its bias asks (γ_n > 0 and u_n + b_n > 0.1
    v_rec: the wound-up impulse of a truncated solve, which makes heavy grains hop)."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    sa = contact_shape_a[c]
    sb = contact_shape_b[c]
    ba = contact_body_a[c]
    bb = contact_body_b[c]
    n = contact_normal[c]
    t1, t2 = contact_tangents(n)
    p = contact_point[c]
    ra = p - wp.transform_get_translation(body_q[ba])
    rb = p - wp.transform_get_translation(body_q[bb])
    ima = body_inv_mass_vec[ba]
    imb = body_inv_mass_vec[bb]
    Ia = body_inv_inertia_world[ba]
    Ib = body_inv_inertia_world[bb]
    if split_masses != 0:
        na = float(wp.max(body_contact_count[ba], 1))
        nb = float(wp.max(body_contact_count[bb], 1))
        ima = ima * na
        imb = imb * nb
        Ia = Ia * na
        Ib = Ib * nb
    mu = material_friction[shape_material[sa] * material_count + shape_material[sb]]
    wn = _row_w(n, ra, rb, ima, imb, Ia, Ib)
    wbar = wn
    if mu > 0.0:
        wbar = (wn + _row_w(t1, ra, rb, ima, imb, Ia, Ib) + _row_w(t2, ra, rb, ima, imb, Ia, Ib)) / 3.0
    step = float(0.0)
    if wbar > 0.0:
        step = omega / wbar
    phi = contact_gap[c]
    bias = float(0.0)
    if phi > gap_tolerance:
        bias = (phi - gap_tolerance) / dt
    elif phi < -gap_tolerance:
        bias = wp.max((phi + gap_tolerance) / dt, -recovery_speed_max)
    key = contact_key(sa, sb, contact_feature[c], shape_count)
    g0 = wp.vec3(0.0, 0.0, 0.0)
    ws = warm_start_factor
    if ws > 0.0:
        slot = key_slot(key, table_mask)
        for probe in range(64):
            k = table_key[slot]
            if k == key:
                j = table_index[slot]
                g0 = prev_impulse[j] * ws
                if prev_separating[j] != 0:
                    g0 = g0 * warm_start_separating
                break
            if k == EMPTY_KEY:
                break
            slot = (slot + 1) & table_mask
        g0 = project_cone(g0, mu)
    c_t1[c] = t1
    c_t2[c] = t2
    c_ra[c] = ra
    c_rb[c] = rb
    c_step[c] = step
    c_mu[c] = mu
    c_bias[c] = bias
    c_key[c] = key
    contact_impulse[c] = g0


@wp.kernel
def apply_impulse_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    contact_impulse: wp.array(dtype=wp.vec3),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    # State out:
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """v += M⁻¹ D γ for the warm-start impulses (atomic scatter)."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    P = _frame_to_world(contact_impulse[c], contact_normal[c], c_t1[c], c_t2[c])
    _scatter_impulse(contact_body_a[c], contact_body_b[c], c_ra[c], c_rb[c], P, body_inv_mass_vec,
                     body_inv_inertia_world, body_v, body_w)


@wp.func
def _contact_update(
    u: wp.vec3,
    n: wp.vec3,
    t1: wp.vec3,
    t2: wp.vec3,
    step: float,
    mu: float,
    bias: float,
    g: wp.vec3,
):
    """One projected step γ' = Π_K(γ − (ω/W̄) g) of a contact with relative contact-point
    velocity u (m/s); returns γ'."""
    gn = wp.dot(n, u) + bias
    if mu > 0.0:
        g_new = project_cone(g - step * wp.vec3(gn, wp.dot(t1, u), wp.dot(t2, u)), mu)
    else:
        g_new = wp.vec3(wp.max(g[0] - step * gn, 0.0), 0.0, 0.0)
    return g_new


@wp.func
def _impulse_step(
    u: wp.vec3,
    n: wp.vec3,
    t1: wp.vec3,
    t2: wp.vec3,
    step: float,
    mu: float,
    bias: float,
    g: wp.vec3,
):
    """Projected update of one contact from its data (step = ω/W̄ > 0, s/kg; bias m/s; γ N·s)
    and its relative contact-point velocity u (m/s): (γ', ‖γ' − γ‖ (N·s), P = D (γ' − γ), the
    world impulse change on b (N·s; 0 if unchanged)). Stores nothing."""
    g_new = _contact_update(u, n, t1, t2, step, mu, bias, g)
    d = g_new - g
    dn = wp.length(d)
    P = wp.vec3(0.0, 0.0, 0.0)
    if dn > 0.0:
        P = _frame_to_world(d, n, t1, t2)
    return g_new, dn, P


@wp.func
def _contact_impulse_change(
    c: int,
    step: float,
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of contact c (step = ω/W̄ > 0) from the current body velocities, the
    part shared by the sequential, coloured and Jacobi sweeps: stores γ' when it differs from
    γ and returns ‖γ' − γ‖ and the world impulse change P = D (γ' − γ) on b (0 if unchanged).
    The caller applies P to the bodies its own way."""
    n = contact_normal[c]
    t1 = c_t1[c]
    t2 = c_t2[c]
    g = contact_impulse[c]
    u = _relative_velocity(contact_body_a[c], contact_body_b[c], c_ra[c], c_rb[c], body_v, body_w)
    g_new, dn, P = _impulse_step(u, n, t1, t2, step, c_mu[c], c_bias[c], g)
    if dn > 0.0:
        contact_impulse[c] = g_new
    return dn, P


@wp.func
def _gs_contact(
    c: int,
    omega: float,
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of contact c with immediate velocity update; returns its residual."""
    step = c_step[c]
    if step <= 0.0:
        return 0.0
    dn, P = _contact_impulse_change(c, step, contact_body_a, contact_body_b, contact_normal, c_t1, c_t2, c_ra, c_rb,
                                    c_mu, c_bias, contact_impulse, body_v, body_w)
    if dn > 0.0:
        ba = contact_body_a[c]
        bb = contact_body_b[c]
        dva, dwa = _body_delta(ba, c_ra[c], P, body_inv_mass_vec, body_inv_inertia_world)
        dvb, dwb = _body_delta(bb, c_rb[c], P, body_inv_mass_vec, body_inv_inertia_world)
        body_v[ba] = body_v[ba] - dva
        body_w[ba] = body_w[ba] - dwa
        body_v[bb] = body_v[bb] + dvb
        body_w[bb] = body_w[bb] + dwb
    return dn * omega / step


@wp.kernel
def mark_light_bodies_kernel(
    # Model:
    contact_capacity: int,
    light_mass_ratio: float,
    body_inv_mass: wp.array(dtype=wp.float32),
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    # State out:
    body_light: wp.array(dtype=wp.int32),
    mass_ratio_max: wp.array(dtype=wp.float32),
):
    """A body is light when it touches a finite-mass body more than light_mass_ratio × heavier;
    also the largest mass ratio across a contact."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    ia = body_inv_mass[contact_body_a[c]]
    ib = body_inv_mass[contact_body_b[c]]
    if ia > 0.0 and ib > 0.0:
        wp.atomic_max(mass_ratio_max, 0, wp.max(ia / ib, ib / ia))
        if ia > light_mass_ratio * ib:
            body_light[contact_body_a[c]] = 1
        elif ib > light_mass_ratio * ia:
            body_light[contact_body_b[c]] = 1


@wp.kernel
def stiff_list_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    body_light: wp.array(dtype=wp.int32),
    # State out:
    stiff_list: wp.array(dtype=wp.int32),
    stiff_count: wp.array(dtype=wp.int32),
):
    """Contacts of light bodies: the slow modes of PGS (rate ≈ 1 − m_light/m_heavy per sweep)."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    if body_light[contact_body_a[c]] != 0 or body_light[contact_body_b[c]] != 0:
        k = wp.atomic_add(stiff_count, 0, 1)
        stiff_list[k] = c


@wp.kernel
def gauss_seidel_kernel(
    # Model:
    contact_capacity: int,
    iterations: int,
    tolerance: float,
    omega: float,
    record_residuals: int,
    local_sweeps: int,
    local_sweeps_max: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    stiff_list: wp.array(dtype=wp.int32),
    stiff_count: wp.array(dtype=wp.int32),
    mass_ratio_max: wp.array(dtype=wp.float32),
    # State out:
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    solve_stats: wp.array(dtype=wp.float32),
    residual_history: wp.array(dtype=wp.float32),
):
    """True sequential projected Gauss–Seidel (SOR), one thread: sweeps all contacts in
    order, updating body velocities after each contact, until the residual
    r = max_c ‖Δγ_c‖ W̄_c/ω (m/s, the projected velocity error) < tolerance. After each
    sweep, extra sweeps over the contacts of light bodies (stiff_list): local_sweeps, raised
    to ratio_max/iterations (capped at local_sweeps_max) so that the light contacts get
    about as many sweeps as the mass ratio their slow mode needs."""
    nc = wp.min(contact_count[0], contact_capacity)
    ns = wp.min(stiff_count[0], contact_capacity)
    local = local_sweeps
    if ns > 0 and local_sweeps > 0:
        need = int(wp.min(mass_ratio_max[0] / float(iterations), float(local_sweeps_max))) + 1
        local = wp.max(local, wp.min(need, local_sweeps_max))
    res = float(0.0)
    it = int(0)
    while it < iterations:
        res = float(0.0)
        for c in range(nc):
            r = _gs_contact(c, omega, contact_body_a, contact_body_b, contact_normal, c_t1, c_t2, c_ra, c_rb,
                            c_step, c_mu, c_bias, body_inv_mass_vec, body_inv_inertia_world, contact_impulse,
                            body_v, body_w)
            res = wp.max(res, r)
        for l in range(local):
            for k in range(ns):
                _gs_contact(stiff_list[k], omega, contact_body_a, contact_body_b, contact_normal, c_t1, c_t2, c_ra,
                            c_rb, c_step, c_mu, c_bias, body_inv_mass_vec, body_inv_inertia_world,
                            contact_impulse, body_v, body_w)
        if record_residuals != 0:
            residual_history[it] = res
        it += 1
        if res < tolerance:
            break
    solve_stats[0] = float(it)
    solve_stats[1] = res


@wp.kernel
def light_polish_kernel(
    # Model:
    contact_capacity: int,
    sweeps_min: int,
    sweeps_max: int,
    tolerance: float,
    omega: float,
    # State in:
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    stiff_list: wp.array(dtype=wp.int32),
    stiff_count: wp.array(dtype=wp.int32),
    mass_ratio_max: wp.array(dtype=wp.float32),
    # State out:
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """The parallel PGS variants' counterpart of gauss_seidel_kernel's light sweeps, one
    thread, after their sweeps: sequential sweeps over the contacts of light bodies
    (stiff_list) until their residual is below tolerance, at least sweeps_min and at most
    min(mass ratio + 1, sweeps_max) of them (a light body's slow PGS mode needs about as many
    sweeps as the mass ratio across its contacts)."""
    ns = wp.min(stiff_count[0], contact_capacity)
    if ns == 0:
        return
    n = wp.max(sweeps_min, wp.min(int(wp.min(mass_ratio_max[0], float(sweeps_max))) + 1, sweeps_max))
    for l in range(n):
        res = float(0.0)
        for k in range(ns):
            r = _gs_contact(stiff_list[k], omega, contact_body_a, contact_body_b, contact_normal, c_t1, c_t2, c_ra,
                            c_rb, c_step, c_mu, c_bias, body_inv_mass_vec, body_inv_inertia_world,
                            contact_impulse, body_v, body_w)
            res = wp.max(res, r)
        if res < tolerance and l + 1 >= sweeps_min:
            break


@wp.kernel
def jacobi_contacts_kernel(
    # Model:
    contact_capacity: int,
    omega: float,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    solve_done: wp.array(dtype=wp.int32),
    # State out:
    contact_impulse: wp.array(dtype=wp.vec3),
    body_dv: wp.array(dtype=wp.vec3),
    body_dw: wp.array(dtype=wp.vec3),
    residual: wp.array(dtype=wp.float32),
):
    """One Jacobi sweep with mass splitting (W̄ built with n_body·M⁻¹, Tonge et al. 2012):
    every contact steps from the same velocities; velocity changes M⁻¹ D Δγ are summed."""
    c = wp.tid()
    if solve_done[0] != 0:
        return
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    step = c_step[c]
    if step <= 0.0:
        return
    dn, P = _contact_impulse_change(c, step, contact_body_a, contact_body_b, contact_normal, c_t1, c_t2, c_ra, c_rb,
                                    c_mu, c_bias, contact_impulse, body_v, body_w)
    if dn > 0.0:
        _scatter_impulse(contact_body_a[c], contact_body_b[c], c_ra[c], c_rb[c], P, body_inv_mass_vec,
                         body_inv_inertia_world, body_dv, body_dw)
        wp.atomic_max(residual, 0, dn * omega / step)


@wp.kernel
def jacobi_bodies_kernel(
    # State in:
    solve_done: wp.array(dtype=wp.int32),
    # State out:
    body_dv: wp.array(dtype=wp.vec3),
    body_dw: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Apply and clear the summed velocity changes of one Jacobi sweep."""
    i = wp.tid()
    if solve_done[0] != 0:
        return
    body_v[i] = body_v[i] + body_dv[i]
    body_w[i] = body_w[i] + body_dw[i]
    body_dv[i] = wp.vec3(0.0, 0.0, 0.0)
    body_dw[i] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def jacobi_check_kernel(
    # Model:
    tolerance: float,
    iterations: int,
    record_residuals: int,
    # State out:
    residual: wp.array(dtype=wp.float32),
    solve_done: wp.array(dtype=wp.int32),
    solve_stats: wp.array(dtype=wp.float32),
    residual_history: wp.array(dtype=wp.float32),
):
    """Record the sweep's residual (sweep count kept on device in solve_stats[0]) and stop
    further sweeps once it is below tolerance."""
    if solve_done[0] != 0:
        return
    r = residual[0]
    iteration = int(solve_stats[0])
    if iteration >= iterations:
        return
    solve_stats[0] = float(iteration + 1)
    solve_stats[1] = r
    if record_residuals != 0:
        residual_history[iteration] = r
    if r < tolerance:
        solve_done[0] = 1
    residual[0] = 0.0


@wp.kernel
def finish_contacts_kernel(
    # Model:
    contact_capacity: int,
    table_mask: int,
    inv_dt: float,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_key: wp.array(dtype=wp.uint64),
    contact_impulse: wp.array(dtype=wp.vec3),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_bias: wp.array(dtype=wp.float32),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    separating_speed: float,
    # State out:
    contact_force: wp.array(dtype=wp.vec3),
    table_key: wp.array(dtype=wp.uint64),
    table_index: wp.array(dtype=wp.int32),
    prev_impulse: wp.array(dtype=wp.vec3),
    prev_separating: wp.array(dtype=wp.int32),
):
    """Contact force on b, f = (γ_n n + γ_u t1 + γ_w t2)/h, and this step's impulses into
    the warm-start hash table (open addressing, linear probing)."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    g = contact_impulse[c]
    contact_force[c] = _frame_to_world(g, contact_normal[c], c_t1[c], c_t2[c]) * inv_dt
    prev_impulse[c] = g
    u = _relative_velocity(contact_body_a[c], contact_body_b[c], c_ra[c], c_rb[c], body_v, body_w)
    sep = int(0)
    if g[0] > 0.0 and wp.dot(u, contact_normal[c]) + c_bias[c] > separating_speed:
        sep = 1
    prev_separating[c] = sep
    key = c_key[c]
    slot = key_slot(key, table_mask)
    for probe in range(64):
        old = wp.atomic_cas(table_key, slot, EMPTY_KEY, key)
        if old == EMPTY_KEY or old == key:
            table_index[slot] = c
            break
        slot = (slot + 1) & table_mask


@wp.kernel
def body_contact_sums_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_force: wp.array(dtype=wp.vec3),
    # State out:
    body_force_sum: wp.array(dtype=wp.vec3),
    body_force_abs_sum: wp.array(dtype=wp.float32),
    body_active_contacts: wp.array(dtype=wp.int32),
):
    """Per body: Σ contact forces (N), Σ |f_c| and the number of contacts with f ≠ 0."""
    c = wp.tid()
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    f = contact_force[c]
    fm = wp.length(f)
    if fm <= 0.0:
        return
    ba = contact_body_a[c]
    bb = contact_body_b[c]
    wp.atomic_sub(body_force_sum, ba, f)
    wp.atomic_add(body_force_sum, bb, f)
    wp.atomic_add(body_force_abs_sum, ba, fm)
    wp.atomic_add(body_force_abs_sum, bb, fm)
    wp.atomic_add(body_active_contacts, ba, 1)
    wp.atomic_add(body_active_contacts, bb, 1)


# ----------------------------------------------------------------------------- contact-parallel Gauss–Seidel (cuda)

@wp.func
def _apply_body_delta(
    flag: int,
    b: int,
    v: wp.vec3,
    w: wp.vec3,
    dv: wp.vec3,
    dw: wp.vec3,
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Velocity change (Δv m/s, Δω rad/s) of body b with flag ``flag`` and velocities (v, w)
    read at the start of its contact's update: a dynamic body belongs to one contact of a
    colour, so (v, w) are still current: plain write of v + Δv, w + Δω; force-controlled walls
    touch many contacts of a colour (atomic add, chaotic relaxation on that body only);
    kinematic: none."""
    if flag == BODY_DYNAMIC:
        body_v[b] = v + dv
        body_w[b] = w + dw
    elif flag == BODY_FORCE_CONTROLLED:
        wp.atomic_add(body_v, b, dv)


@wp.func
def _colour_update(
    ba: int,
    bb: int,
    flag_a: int,
    flag_b: int,
    n: wp.vec3,
    t1: wp.vec3,
    t2: wp.vec3,
    ra: wp.vec3,
    rb: wp.vec3,
    step: float,
    mu: float,
    bias: float,
    g: wp.vec3,
    k: int,
    omega: float,
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of one contact inside a colour from its data (bodies, their flags,
    frame, lever arms (m), step ω/W̄ (s/kg) > 0, μ, bias (m/s), γ = impulse[k] (N·s)): stores
    γ' in impulse[k] when it changed and updates the velocities of its bodies at once through
    :func:`_apply_body_delta`; returns its residual ‖Δγ‖ W̄/ω (m/s); called by
    :func:`_colour_slot`. The bodies'
    velocities and inverse masses are all loaded first, before any store (a store to
    ``impulse`` or a velocity could alias them for the compiler, which would then reload
    them one round trip at a time)."""
    va = body_v[ba]
    wa = body_w[ba]
    vb = body_v[bb]
    wb = body_w[bb]
    ima = body_inv_mass_vec[ba]
    Ia = body_inv_inertia_world[ba]
    imb = body_inv_mass_vec[bb]
    Ib = body_inv_inertia_world[bb]
    u = _point_velocity_difference(va, wa, vb, wb, ra, rb)
    g_new, dn, P = _impulse_step(u, n, t1, t2, step, mu, bias, g)
    if dn <= 0.0:
        return 0.0
    impulse[k] = g_new
    dva, dwa = _inverse_mass_delta(ima, Ia, ra, P)
    dvb, dwb = _inverse_mass_delta(imb, Ib, rb, P)
    _apply_body_delta(flag_a, ba, va, wa, -dva, -dwa, body_v, body_w)
    _apply_body_delta(flag_b, bb, vb, wb, dvb, dwb, body_v, body_w)
    return dn * omega / step


# 128-bit loads of the colour-ordered contact records (a vec4 / vec4i, 16 B, 16-byte aligned,
# which :class:`nscd.solver.SolverPGS` checks): one LDG.128 through the read-only cache on
# CUDA, where Warp's a[i] of a vec4 is four 32-bit loads. Only for arrays not written during
# the launch (``__ldg``). pd.solver_kernels.load_vec4 is the same native load: kept in both,
# since nscd does not import pd and geometry (the shared package) holds no Warp code.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const float4 t = __ldg(reinterpret_cast<const float4*>(a.data) + i);
    return wp::vec4(t.x, t.y, t.z, t.w);
#else
    return a.data[i];
#endif
""")
def _load_vec4(a: wp.array(dtype=wp.vec4), i: int) -> wp.vec4:
    """a[i] of a contiguous, 16-byte aligned, read-only vec4 array, no index wrap."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const int4 t = __ldg(reinterpret_cast<const int4*>(a.data) + i);
    return wp::vec4i(t.x, t.y, t.z, t.w);
#else
    return a.data[i];
#endif
""")
def _load_vec4i(a: wp.array(dtype=wp.vec4i), i: int) -> wp.vec4i:
    """a[i] of a contiguous, 16-byte aligned, read-only vec4i array, no index wrap."""
    ...


@wp.func
def _xyz(a: wp.vec4):
    return wp.vec3(a[0], a[1], a[2])


@wp.func
def _colour_slot(
    j: int,
    omega: float,
    record_bodies: wp.array(dtype=wp.vec4i),
    record_normal_step: wp.array(dtype=wp.vec4),
    record_t1_mu: wp.array(dtype=wp.vec4),
    record_t2_bias: wp.array(dtype=wp.vec4),
    record_ra: wp.array(dtype=wp.vec4),
    record_rb: wp.array(dtype=wp.vec4),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    slot_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of the contact in colour-ordered slot j (records of
    :func:`contact_records_gather_kernel`, all loaded at once before any branch, γ in
    slot_impulse[j]) through :func:`_colour_update`; returns its residual (m/s), 0 for step 0."""
    bodies = _load_vec4i(record_bodies, j)
    ns = _load_vec4(record_normal_step, j)
    t1m = _load_vec4(record_t1_mu, j)
    t2b = _load_vec4(record_t2_bias, j)
    ra = _load_vec4(record_ra, j)
    rb = _load_vec4(record_rb, j)
    g = slot_impulse[j]
    step = ns[3]
    if step <= 0.0:
        return 0.0
    return _colour_update(bodies[0], bodies[1], bodies[2], bodies[3], _xyz(ns), _xyz(t1m), _xyz(t2b), _xyz(ra),
                          _xyz(rb), step, t1m[3], t2b[3], g, j, omega, body_inv_mass_vec, body_inv_inertia_world,
                          slot_impulse, body_v, body_w)


# ----------------------------------------------------------------------------- contact-parallel colouring
#
# Edge colouring of the contact graph (vertices: dynamic bodies; kinematic and
# force-controlled bodies are not vertices, see _apply_body_delta), greedy in priority order,
# computed in parallel rounds (Jones & Plassmann 1993 on the line graph): in each round every
# uncoloured contact claims its dynamic bodies with atomic_max of its priority; a contact that
# holds the claim of all its dynamic bodies takes the lowest colour free in both bodies'
# used-colour masks. No two winners of a round share a dynamic body, so the masks are updated
# with plain writes and the result is the sequential greedy colouring in priority order,
# independent of thread order. Colour colours_max − 1 is the overflow colour, swept by one
# thread (contacts that found no free colour, or still uncoloured after the last round).

COLOUR_NONE = wp.constant(-1)
COLOUR_KEY_INVALID = wp.constant(2147483647)
# colour_info slots: uncoloured contacts, parallel colours used, overflow contacts,
# largest parallel colour, rounds run
INFO_PENDING = wp.constant(0)
INFO_COLOURS = wp.constant(1)
INFO_OVERFLOW = wp.constant(2)
INFO_SIZE_MAX = wp.constant(3)
INFO_ROUNDS = wp.constant(4)


@wp.func
def _contact_priority(key: wp.uint64, c: int):
    """Distinct non-zero priority of contact c: a 32-bit mix of its (shape pair, feature) key
    (so the colouring does not follow the contact list order) above c + 1 (tie-break)."""
    h = key * HASH_MULT
    h = h ^ (h >> wp.uint64(31))
    h = h * HASH_MULT
    return ((h >> wp.uint64(32)) << wp.uint64(32)) | wp.uint64(c + 1)


@wp.kernel
def colour_init_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    # State out:
    c_colour: wp.array(dtype=wp.int32),
    colour_info: wp.array(dtype=wp.int32),
):
    """All contacts uncoloured; pending count = contact count, other counters 0."""
    c = wp.tid()
    n = wp.min(contact_count[0], contact_capacity)
    c_colour[c] = COLOUR_NONE
    if c == 0:
        colour_info[INFO_PENDING] = n
        colour_info[INFO_COLOURS] = 0
        colour_info[INFO_OVERFLOW] = 0
        colour_info[INFO_SIZE_MAX] = 0
        colour_info[INFO_ROUNDS] = 0


@wp.kernel
def colour_claim_kernel(
    # Model:
    contact_capacity: int,
    body_flags: wp.array(dtype=wp.int32),
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    c_key: wp.array(dtype=wp.uint64),
    c_colour: wp.array(dtype=wp.int32),
    # State out:
    body_claim: wp.array(dtype=wp.uint64),
    colour_info: wp.array(dtype=wp.int32),
):
    """Round step 1: every uncoloured contact claims its dynamic bodies,
    claim_b = max over the uncoloured contacts at b of their priority."""
    c = wp.tid()
    if colour_info[INFO_PENDING] == 0:
        return
    if c == 0:
        colour_info[INFO_ROUNDS] = colour_info[INFO_ROUNDS] + 1
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    if c_colour[c] != COLOUR_NONE:
        return
    p = _contact_priority(c_key[c], c)
    ba = contact_body_a[c]
    bb = contact_body_b[c]
    if body_flags[ba] == BODY_DYNAMIC:
        wp.atomic_max(body_claim, ba, p)
    if body_flags[bb] == BODY_DYNAMIC:
        wp.atomic_max(body_claim, bb, p)


@wp.kernel
def colour_commit_kernel(
    # Model:
    contact_capacity: int,
    colours_max: int,
    body_flags: wp.array(dtype=wp.int32),
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    c_key: wp.array(dtype=wp.uint64),
    body_claim: wp.array(dtype=wp.uint64),
    # State out:
    c_colour: wp.array(dtype=wp.int32),
    body_used: wp.array(dtype=wp.uint64),
    body_claim_next: wp.array(dtype=wp.uint64),
    colour_size: wp.array(dtype=wp.int32),
    colour_info: wp.array(dtype=wp.int32),
):
    """Round step 2: a contact holding the claims of all its dynamic bodies takes colour
    k = lowest bit clear in used_a | used_b below colours_max − 1 (else the overflow colour
    colours_max − 1, not recorded in the masks) and sets bit k of its dynamic bodies' masks;
    the others clear their bodies' claims for the next round (claims alternate between two
    arrays, so no separate reset launch)."""
    c = wp.tid()
    if colour_info[INFO_PENDING] == 0:
        return
    if c >= wp.min(contact_count[0], contact_capacity):
        return
    if c_colour[c] != COLOUR_NONE:
        return
    p = _contact_priority(c_key[c], c)
    ba = contact_body_a[c]
    bb = contact_body_b[c]
    dyn_a = body_flags[ba] == BODY_DYNAMIC
    dyn_b = body_flags[bb] == BODY_DYNAMIC
    win = True
    used = wp.uint64(0)
    if dyn_a:
        if body_claim[ba] != p:
            win = False
        used = used | body_used[ba]
    if dyn_b:
        if body_claim[bb] != p:
            win = False
        used = used | body_used[bb]
    if not win:
        if dyn_a:
            body_claim_next[ba] = wp.uint64(0)
        if dyn_b:
            body_claim_next[bb] = wp.uint64(0)
        return
    k = int(0)
    while k < colours_max - 1 and ((used >> wp.uint64(k)) & wp.uint64(1)) != wp.uint64(0):
        k += 1
    c_colour[c] = k
    wp.atomic_sub(colour_info, INFO_PENDING, 1)
    if k == colours_max - 1:
        wp.atomic_add(colour_info, INFO_OVERFLOW, 1)
        return
    bit = wp.uint64(1) << wp.uint64(k)
    if dyn_a:
        body_used[ba] = body_used[ba] | bit
    if dyn_b:
        body_used[bb] = body_used[bb] | bit
    size = wp.atomic_add(colour_size, k, 1) + 1
    wp.atomic_max(colour_info, INFO_SIZE_MAX, size)
    wp.atomic_max(colour_info, INFO_COLOURS, k + 1)


@wp.kernel
def colour_keys_kernel(
    # Model:
    contact_capacity: int,
    colours_max: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    # State out:
    c_colour: wp.array(dtype=wp.int32),
    sort_keys: wp.array(dtype=wp.int32),
    sort_values: wp.array(dtype=wp.int32),
    colour_info: wp.array(dtype=wp.int32),
):
    """Sort key = colour; a contact still uncoloured after the last round goes to the
    overflow colour (colours_max − 1, swept sequentially): no contact is dropped."""
    c = wp.tid()
    sort_values[c] = c
    if c >= wp.min(contact_count[0], contact_capacity):
        sort_keys[c] = COLOUR_KEY_INVALID
        return
    k = c_colour[c]
    if k == COLOUR_NONE:
        k = colours_max - 1
        c_colour[c] = k
        wp.atomic_sub(colour_info, INFO_PENDING, 1)
        wp.atomic_add(colour_info, INFO_OVERFLOW, 1)
    sort_keys[c] = k


@wp.kernel
def colour_bounds_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    sort_keys: wp.array(dtype=wp.int32),
    # State out:
    colour_begin: wp.array(dtype=wp.int32),
    colour_end: wp.array(dtype=wp.int32),
):
    """Range [begin, end) of each colour in the contacts sorted by colour (empty: 0, 0)."""
    i = wp.tid()
    n = wp.min(contact_count[0], contact_capacity)
    if i >= n:
        return
    k = sort_keys[i]
    if i == 0 or sort_keys[i - 1] != k:
        colour_begin[k] = i
    if i == n - 1 or sort_keys[i + 1] != k:
        colour_end[k] = i + 1


@wp.kernel
def contact_records_gather_kernel(
    # Model:
    contact_capacity: int,
    body_flags: wp.array(dtype=wp.int32),
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    sort_values: wp.array(dtype=wp.int32),
    contact_body_a: wp.array(dtype=wp.int32),
    contact_body_b: wp.array(dtype=wp.int32),
    contact_normal: wp.array(dtype=wp.vec3),
    c_t1: wp.array(dtype=wp.vec3),
    c_t2: wp.array(dtype=wp.vec3),
    c_ra: wp.array(dtype=wp.vec3),
    c_rb: wp.array(dtype=wp.vec3),
    c_step: wp.array(dtype=wp.float32),
    c_mu: wp.array(dtype=wp.float32),
    c_bias: wp.array(dtype=wp.float32),
    contact_impulse: wp.array(dtype=wp.vec3),
    # State out:
    record_bodies: wp.array(dtype=wp.vec4i),
    record_normal_step: wp.array(dtype=wp.vec4),
    record_t1_mu: wp.array(dtype=wp.vec4),
    record_t2_bias: wp.array(dtype=wp.vec4),
    record_ra: wp.array(dtype=wp.vec4),
    record_rb: wp.array(dtype=wp.vec4),
    slot_impulse: wp.array(dtype=wp.vec3),
):
    """Colour-ordered contact records: slot j (position in the contacts sorted by colour)
    gets contact c = sort_values[j]'s (body_a, body_b, flag_a, flag_b), (n, ω/W̄ s/kg),
    (t1, μ), (t2, b_n m/s), (r_a m, 0), (r_b m, 0) and its (warm-start) impulse γ (N·s), so
    that a sweep thread reads its contact with a few 128-bit loads and no index level."""
    j = wp.tid()
    if j >= wp.min(contact_count[0], contact_capacity):
        return
    c = sort_values[j]
    ba = contact_body_a[c]
    bb = contact_body_b[c]
    n = contact_normal[c]
    t1 = c_t1[c]
    t2 = c_t2[c]
    ra = c_ra[c]
    rb = c_rb[c]
    record_bodies[j] = wp.vec4i(ba, bb, body_flags[ba], body_flags[bb])
    record_normal_step[j] = wp.vec4(n[0], n[1], n[2], c_step[c])
    record_t1_mu[j] = wp.vec4(t1[0], t1[1], t1[2], c_mu[c])
    record_t2_bias[j] = wp.vec4(t2[0], t2[1], t2[2], c_bias[c])
    record_ra[j] = wp.vec4(ra[0], ra[1], ra[2], 0.0)
    record_rb[j] = wp.vec4(rb[0], rb[1], rb[2], 0.0)
    slot_impulse[j] = contact_impulse[c]


@wp.kernel
def contact_records_scatter_kernel(
    # Model:
    contact_capacity: int,
    # State in:
    contact_count: wp.array(dtype=wp.int32),
    sort_values: wp.array(dtype=wp.int32),
    slot_impulse: wp.array(dtype=wp.vec3),
    # State out:
    contact_impulse: wp.array(dtype=wp.vec3),
):
    """Solved impulses (N·s) of the colour-ordered slots back to their contacts."""
    j = wp.tid()
    if j >= wp.min(contact_count[0], contact_capacity):
        return
    contact_impulse[sort_values[j]] = slot_impulse[j]


@wp.kernel
def contact_colour_sweep_kernel(
    # Model:
    colour: int,
    colour_last: int,
    sequential: int,
    omega: float,
    # State in:
    colour_begin: wp.array(dtype=wp.int32),
    colour_end: wp.array(dtype=wp.int32),
    solve_done: wp.array(dtype=wp.int32),
    record_bodies: wp.array(dtype=wp.vec4i),
    record_normal_step: wp.array(dtype=wp.vec4),
    record_t1_mu: wp.array(dtype=wp.vec4),
    record_t2_bias: wp.array(dtype=wp.vec4),
    record_ra: wp.array(dtype=wp.vec4),
    record_rb: wp.array(dtype=wp.vec4),
    body_inv_mass_vec: wp.array(dtype=wp.vec3),
    body_inv_inertia_world: wp.array(dtype=wp.mat33),
    # State out:
    slot_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    residual: wp.array(dtype=wp.float32),
):
    """One colour of a contact-coloured Gauss–Seidel sweep over the colour-ordered records
    (:func:`contact_records_gather_kernel`; slot j, impulse in slot_impulse[j]): one thread
    per contact of the colour (no two share a dynamic body, so velocities are read and written
    without atomics); sequential != 0: one thread loops in order over the contacts of the
    colours ``colour`` … ``colour_last``, contiguous in sort order (the overflow colour and
    the tail of tiny colours; both must hold contacts, the ones between may be empty; parallel
    launches pass colour_last = colour). The converged flag, the range and the running
    residual are loaded together before any branch."""
    t = wp.tid()
    done = solve_done[0]
    begin = colour_begin[colour]
    end = colour_end[colour_last]
    running = residual[0]  # may be raised meanwhile: only costs an atomic, the maximum is the same
    if done != 0:
        return
    res = float(0.0)
    if sequential != 0:
        for j in range(begin, end):
            r = _colour_slot(j, omega, record_bodies, record_normal_step, record_t1_mu, record_t2_bias, record_ra,
                             record_rb, body_inv_mass_vec, body_inv_inertia_world, slot_impulse, body_v, body_w)
            res = wp.max(res, r)
    else:
        j = begin + t
        if j >= end:
            return
        res = _colour_slot(j, omega, record_bodies, record_normal_step, record_t1_mu, record_t2_bias, record_ra,
                           record_rb, body_inv_mass_vec, body_inv_inertia_world, slot_impulse, body_v, body_w)
    # most threads do not raise the running maximum, so few atomics contend
    if res > running:
        wp.atomic_max(residual, 0, res)
