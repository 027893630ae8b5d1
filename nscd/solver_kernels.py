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

Here: the bodies' free velocities and poses, the contact rows (:class:`ContactRows`), the
sequential Gauss–Seidel (the reference), the Jacobi variant, the light-body sweeps and the
contact forces; the contact-parallel coloured sweep (and its light polish) is
:mod:`nscd.colour_kernels`.
"""

from __future__ import annotations

import warp as wp

from nscd.constants import BODY_DYNAMIC, BODY_FORCE_CONTROLLED
from nscd.contacts import ContactData

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})

EMPTY_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
HASH_MULT = wp.constant(wp.uint64(11400714819323198485))


@wp.struct
class ContactRows:
    """The contact rows of one step as one kernel argument (built once per step plan by
    :class:`nscd.solver.SolverPGS`): capacity and count, the contacts' bodies and normal
    (from :class:`nscd.contacts.Contacts`) and the solver's per-contact data written by
    :func:`prepare_contacts_kernel`: tangents t1, t2, lever arms r_a, r_b (m), step ω/W̄
    (s/kg), friction μ, bias b_n (m/s) and the warm-start key."""

    capacity: int
    count: wp.array(dtype=wp.int32)
    body_a: wp.array(dtype=wp.int32)
    body_b: wp.array(dtype=wp.int32)
    normal: wp.array(dtype=wp.vec3)
    t1: wp.array(dtype=wp.vec3)
    t2: wp.array(dtype=wp.vec3)
    ra: wp.array(dtype=wp.vec3)
    rb: wp.array(dtype=wp.vec3)
    step: wp.array(dtype=wp.float32)
    mu: wp.array(dtype=wp.float32)
    bias: wp.array(dtype=wp.float32)
    key: wp.array(dtype=wp.uint64)


@wp.struct
class SolverBodies:
    """Per body, the solver's inverse mass (vec3: masked per axis, kg⁻¹) and world inverse
    inertia (mat33), written by :func:`integrate_velocity_kernel`, one kernel argument."""

    inv_mass_vec: wp.array(dtype=wp.vec3)
    inv_inertia_world: wp.array(dtype=wp.mat33)


@wp.struct
class LightContacts:
    """The light bodies of a step and their contacts (the slow PGS modes), one kernel argument
    built once by :class:`nscd.solver.SolverPGS`: per body the light flag, the list of the
    contacts touching a light body and its length, and the largest mass ratio across a contact."""

    body_light: wp.array(dtype=wp.int32)
    stiff_list: wp.array(dtype=wp.int32)
    stiff_count: wp.array(dtype=wp.int32)
    mass_ratio_max: wp.array(dtype=wp.float32)


# ----------------------------------------------------------------------------- helpers


@wp.func
def contact_total(rows: ContactRows):
    """Number of valid contacts: the count capped at the capacity."""
    return wp.min(rows.count[0], rows.capacity)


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
def _relative_velocity(c: int, rows: ContactRows, body_v: wp.array(dtype=wp.vec3), body_w: wp.array(dtype=wp.vec3)):
    """Velocity of b's contact point relative to a's for contact c: (v_b + ω_b × r_b) − (v_a + ω_a × r_a)."""
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    return _point_velocity_difference(body_v[ba], body_w[ba], body_v[bb], body_w[bb], rows.ra[c], rows.rb[c])


@wp.func
def _inverse_mass_delta(inv_mass: wp.vec3, inv_inertia: wp.mat33, r: wp.vec3, P: wp.vec3):
    """(Δv m/s, Δω rad/s) = (M⁻¹ P, I⁻¹ (r × P)) for impulse P (N·s) at lever arm r (m)."""
    return wp.cw_mul(inv_mass, P), inv_inertia * wp.cross(r, P)


@wp.func
def _body_delta(b: int, r: wp.vec3, P: wp.vec3, bodies: SolverBodies):
    """Velocity change (Δv, Δω) = (M⁻¹ P, I⁻¹ (r × P)) of body b under impulse P at lever arm r."""
    return _inverse_mass_delta(bodies.inv_mass_vec[b], bodies.inv_inertia_world[b], r, P)


@wp.func
def _scatter_impulse(
    c: int,
    P: wp.vec3,
    rows: ContactRows,
    bodies: SolverBodies,
    dv: wp.array(dtype=wp.vec3),
    dw: wp.array(dtype=wp.vec3),
):
    """Atomic dv/dw −= a's (Δv, Δω), += b's for impulse P on b (−P on a) of contact c."""
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    dva, dwa = _body_delta(ba, rows.ra[c], P, bodies)
    dvb, dwb = _body_delta(bb, rows.rb[c], P, bodies)
    wp.atomic_sub(dv, ba, dva)
    wp.atomic_sub(dw, ba, dwa)
    wp.atomic_add(dv, bb, dvb)
    wp.atomic_add(dw, bb, dwb)


@wp.func
def _contact_world(c: int, g: wp.vec3, rows: ContactRows):
    """World vector of contact c's frame components g: g_n n + g_u t1 + g_w t2."""
    return _frame_to_world(g, rows.normal[c], rows.t1[c], rows.t2[c])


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
    # Data in:
    body_q: wp.array(dtype=wp.transform),
    body_v_in: wp.array(dtype=wp.vec3),
    body_w_in: wp.array(dtype=wp.vec3),
    body_f_in: wp.array(dtype=wp.vec3),
    body_torque_in: wp.array(dtype=wp.vec3),
    # Data out:
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    body_f_out: wp.array(dtype=wp.vec3),
    body_torque_out: wp.array(dtype=wp.vec3),
    bodies: SolverBodies,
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
        bodies.inv_mass_vec[i] = wp.vec3(im, im, im)
        bodies.inv_inertia_world[i] = Iinv
    elif flag == BODY_FORCE_CONTROLLED:
        mask = body_dof_mask[i]
        v = wp.cw_mul(mask, v + dt * im * f)
        w = wp.vec3(0.0, 0.0, 0.0)
        bodies.inv_mass_vec[i] = im * mask
        bodies.inv_inertia_world[i] = wp.mat33(0.0)
    else:
        bodies.inv_mass_vec[i] = wp.vec3(0.0, 0.0, 0.0)
        bodies.inv_inertia_world[i] = wp.mat33(0.0)
    body_v[i] = v
    body_w[i] = w


@wp.kernel
def integrate_pose_kernel(
    # Model:
    dt: float,
    # Data in:
    body_q_in: wp.array(dtype=wp.transform),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    # Data out:
    body_q_out: wp.array(dtype=wp.transform),
):
    """Semi-implicit Euler: p ← p + h v, q ← normalize(q + h/2 (ω, 0) ⊗ q)."""
    i = wp.tid()
    X = body_q_in[i]
    p = wp.transform_get_translation(X) + dt * body_v[i]
    q = wp.transform_get_rotation(X)
    w = body_w[i]
    dq = wp.quat(w[0], w[1], w[2], 0.0) * q
    q = wp.normalize(
        wp.quat(q[0] + 0.5 * dt * dq[0], q[1] + 0.5 * dt * dq[1], q[2] + 0.5 * dt * dq[2], q[3] + 0.5 * dt * dq[3])
    )
    body_q_out[i] = wp.transform(p, q)


# ----------------------------------------------------------------------------- contacts


@wp.func
def _count_pair(c: int, rows: ContactRows, counts: wp.array(dtype=wp.int32)):
    """counts[b] += 1 for both bodies b of contact c."""
    wp.atomic_add(counts, rows.body_a[c], 1)
    wp.atomic_add(counts, rows.body_b[c], 1)


@wp.kernel
def count_body_contacts_kernel(
    # Data in:
    rows: ContactRows,
    # Data out:
    body_contact_count: wp.array(dtype=wp.int32),
):
    """Contacts per body (mass splitting of the Jacobi variant)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    _count_pair(c, rows, body_contact_count)


@wp.func
def _warm_start(
    key: wp.uint64,
    mu: float,
    warm_start_factor: float,
    warm_start_separating: float,
    table_mask: int,
    table_key: wp.array(dtype=wp.uint64),
    table_index: wp.array(dtype=wp.int32),
    prev_impulse: wp.array(dtype=wp.vec3),
    prev_separating: wp.array(dtype=wp.int32),
):
    """Warm-start impulse of the contact with ``key``: ws × the previous step's γ of the same
    key (found by linear probing in the hash table), projected onto the cone of μ; 0 if none."""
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
    return g0


@wp.kernel
def prepare_contacts_kernel(
    # Model:
    shape_material: wp.array(dtype=wp.int32),
    material_friction: wp.array(dtype=wp.float32),
    material_count: int,
    shape_count: int,
    dt: float,
    recovery_speed_max: float,
    gap_tolerance: float,
    omega: float,
    split_masses: int,
    warm_start_factor: float,
    warm_start_separating: float,
    table_mask: int,
    # Data in:
    contacts: ContactData,
    body_q: wp.array(dtype=wp.transform),
    bodies: SolverBodies,
    body_contact_count: wp.array(dtype=wp.int32),
    table_key: wp.array(dtype=wp.uint64),
    table_index: wp.array(dtype=wp.int32),
    prev_impulse: wp.array(dtype=wp.vec3),
    prev_separating: wp.array(dtype=wp.int32),
    # Data out:
    rows: ContactRows,
    contact_impulse: wp.array(dtype=wp.vec3),
):
    """Per-contact frame, lever arms, friction μ(a, b), step ω/W̄, bias b_n and the
    warm-start impulse: ws × the previous step's γ of the same (shape pair, feature), else 0;
    ws = warm_start_factor, × warm_start_separating for a contact that ended the previous
    step pushing its bodies apart faster than its bias asks (γ_n > 0 and u_n + b_n > 0.1
    v_rec: the wound-up impulse of a truncated solve, which makes heavy grains hop)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    sa = contacts.shape_a[c]
    sb = contacts.shape_b[c]
    ba = contacts.body_a[c]
    bb = contacts.body_b[c]
    n = contacts.normal[c]
    t1, t2 = contact_tangents(n)
    p = contacts.point[c]
    ra = p - wp.transform_get_translation(body_q[ba])
    rb = p - wp.transform_get_translation(body_q[bb])
    ima = bodies.inv_mass_vec[ba]
    imb = bodies.inv_mass_vec[bb]
    Ia = bodies.inv_inertia_world[ba]
    Ib = bodies.inv_inertia_world[bb]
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
    phi = contacts.gap[c]
    bias = float(0.0)
    if phi > gap_tolerance:
        bias = (phi - gap_tolerance) / dt
    elif phi < -gap_tolerance:
        bias = wp.max((phi + gap_tolerance) / dt, -recovery_speed_max)
    key = contact_key(sa, sb, contacts.feature[c], shape_count)
    rows.t1[c] = t1
    rows.t2[c] = t2
    rows.ra[c] = ra
    rows.rb[c] = rb
    rows.step[c] = step
    rows.mu[c] = mu
    rows.bias[c] = bias
    rows.key[c] = key
    contact_impulse[c] = _warm_start(
        key,
        mu,
        warm_start_factor,
        warm_start_separating,
        table_mask,
        table_key,
        table_index,
        prev_impulse,
        prev_separating,
    )


@wp.kernel
def apply_impulse_kernel(
    # Data in:
    rows: ContactRows,
    bodies: SolverBodies,
    contact_impulse: wp.array(dtype=wp.vec3),
    # Data out:
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """v += M⁻¹ D γ for the warm-start impulses (atomic scatter)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    _scatter_impulse(c, _contact_world(c, contact_impulse[c], rows), rows, bodies, body_v, body_w)


@wp.func
def _impulse_step(u: wp.vec3, n: wp.vec3, t1: wp.vec3, t2: wp.vec3, step: float, mu: float, bias: float, g: wp.vec3):
    """Projected update γ' = Π_K(γ − (ω/W̄) g) of one contact from its data (step = ω/W̄ > 0,
    s/kg; bias m/s; γ N·s) and its relative contact-point velocity u (m/s), the normal row
    alone for μ = 0: (γ', ‖γ' − γ‖ (N·s), P = D (γ' − γ), the world impulse change on b (N·s;
    0 if unchanged)). Stores nothing."""
    gn = wp.dot(n, u) + bias
    if mu > 0.0:
        g_new = project_cone(g - step * wp.vec3(gn, wp.dot(t1, u), wp.dot(t2, u)), mu)
    else:
        g_new = wp.vec3(wp.max(g[0] - step * gn, 0.0), 0.0, 0.0)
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
    rows: ContactRows,
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of contact c (step = ω/W̄ > 0) from the current body velocities, the
    part shared by the sequential and Jacobi sweeps: stores γ' when it differs from γ and
    returns ‖γ' − γ‖ and the world impulse change P = D (γ' − γ) on b (0 if unchanged). The
    caller applies P to the bodies its own way."""
    n = rows.normal[c]
    t1 = rows.t1[c]
    t2 = rows.t2[c]
    g = contact_impulse[c]
    u = _relative_velocity(c, rows, body_v, body_w)
    g_new, dn, P = _impulse_step(u, n, t1, t2, step, rows.mu[c], rows.bias[c], g)
    if dn > 0.0:
        contact_impulse[c] = g_new
    return dn, P


@wp.func
def _gs_contact(
    c: int,
    omega: float,
    rows: ContactRows,
    bodies: SolverBodies,
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of contact c with immediate velocity update; returns its residual."""
    step = rows.step[c]
    if step <= 0.0:
        return 0.0
    dn, P = _contact_impulse_change(c, step, rows, contact_impulse, body_v, body_w)
    if dn > 0.0:
        ba = rows.body_a[c]
        bb = rows.body_b[c]
        dva, dwa = _body_delta(ba, rows.ra[c], P, bodies)
        dvb, dwb = _body_delta(bb, rows.rb[c], P, bodies)
        body_v[ba] = body_v[ba] - dva
        body_w[ba] = body_w[ba] - dwa
        body_v[bb] = body_v[bb] + dvb
        body_w[bb] = body_w[bb] + dwb
    return dn * omega / step


@wp.func
def _light_count(rows: ContactRows, light: LightContacts):
    """Number of listed contacts of light bodies (capped at the capacity)."""
    return wp.min(light.stiff_count[0], rows.capacity)


@wp.func
def _light_sweep(
    rows: ContactRows,
    bodies: SolverBodies,
    omega: float,
    light: LightContacts,
    ns: int,
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """One sequential sweep over the ``ns`` contacts of light bodies (stiff_list); returns its residual."""
    res = float(0.0)
    for k in range(ns):
        r = _gs_contact(light.stiff_list[k], omega, rows, bodies, contact_impulse, body_v, body_w)
        res = wp.max(res, r)
    return res


@wp.kernel
def mark_light_bodies_kernel(
    # Model:
    light_mass_ratio: float,
    body_inv_mass: wp.array(dtype=wp.float32),
    body_flags: wp.array(dtype=wp.int32),
    dynamic_only: int,
    # Data in:
    rows: ContactRows,
    # Data out:
    light: LightContacts,
):
    """A body is light when it touches a finite-mass body more than light_mass_ratio × heavier;
    also the largest mass ratio across a contact. With dynamic_only ≠ 0 only contacts between
    two free (BODY_DYNAMIC) bodies count: a grain against a heavy servo wall is no light body
    (the wall's motion is its own control loop, not a PGS mode to polish)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    if dynamic_only != 0 and (body_flags[ba] != BODY_DYNAMIC or body_flags[bb] != BODY_DYNAMIC):
        return
    ia = body_inv_mass[ba]
    ib = body_inv_mass[bb]
    if ia > 0.0 and ib > 0.0:
        wp.atomic_max(light.mass_ratio_max, 0, wp.max(ia / ib, ib / ia))
        if ia > light_mass_ratio * ib:
            light.body_light[ba] = 1
        elif ib > light_mass_ratio * ia:
            light.body_light[bb] = 1


@wp.kernel
def stiff_list_kernel(
    # Data in:
    rows: ContactRows,
    # Data out:
    light: LightContacts,
):
    """Contacts of light bodies: the slow modes of PGS (rate ≈ 1 − m_light/m_heavy per sweep)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    if light.body_light[rows.body_a[c]] != 0 or light.body_light[rows.body_b[c]] != 0:
        k = wp.atomic_add(light.stiff_count, 0, 1)
        light.stiff_list[k] = c


@wp.kernel
def gauss_seidel_kernel(
    # Model:
    iterations: int,
    tolerance: float,
    omega: float,
    record_residuals: int,
    local_sweeps: int,
    local_sweeps_max: int,
    # Data in:
    rows: ContactRows,
    bodies: SolverBodies,
    light: LightContacts,
    # Data out:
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
    nc = contact_total(rows)
    ns = _light_count(rows, light)
    local = local_sweeps
    if ns > 0 and local_sweeps > 0:
        need = int(wp.min(light.mass_ratio_max[0] / float(iterations), float(local_sweeps_max))) + 1
        local = wp.max(local, wp.min(need, local_sweeps_max))
    res = float(0.0)
    it = int(0)
    while it < iterations:
        res = float(0.0)
        for c in range(nc):
            r = _gs_contact(c, omega, rows, bodies, contact_impulse, body_v, body_w)
            res = wp.max(res, r)
        for l in range(local):
            _light_sweep(rows, bodies, omega, light, ns, contact_impulse, body_v, body_w)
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
    sweeps_min: int,
    sweeps_max: int,
    tolerance: float,
    omega: float,
    # Data in:
    rows: ContactRows,
    bodies: SolverBodies,
    light: LightContacts,
    # Data out:
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """jacobi's counterpart of gauss_seidel_kernel's light sweeps, one thread, after its
    sweeps (contact_colored sweeps them colour by colour instead:
    nscd.colour_kernels.contact_colour_sweep_kernel with masked = 1): sequential sweeps over the
    contacts of light bodies (stiff_list) until their residual is below tolerance, at least
    sweeps_min and at most
    min(mass ratio + 1, sweeps_max) of them (a light body's slow PGS mode needs about as many
    sweeps as the mass ratio across its contacts)."""
    ns = _light_count(rows, light)
    if ns == 0:
        return
    n = wp.max(sweeps_min, wp.min(int(wp.min(light.mass_ratio_max[0], float(sweeps_max))) + 1, sweeps_max))
    for l in range(n):
        res = _light_sweep(rows, bodies, omega, light, ns, contact_impulse, body_v, body_w)
        if res < tolerance and l + 1 >= sweeps_min:
            break


@wp.kernel
def jacobi_contacts_kernel(
    # Model:
    omega: float,
    # Data in:
    rows: ContactRows,
    bodies: SolverBodies,
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    solve_done: wp.array(dtype=wp.int32),
    # Data out:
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
    if c >= contact_total(rows):
        return
    step = rows.step[c]
    if step <= 0.0:
        return
    dn, P = _contact_impulse_change(c, step, rows, contact_impulse, body_v, body_w)
    if dn > 0.0:
        _scatter_impulse(c, P, rows, bodies, body_dv, body_dw)
        wp.atomic_max(residual, 0, dn * omega / step)


@wp.kernel
def jacobi_bodies_kernel(
    # Data in:
    solve_done: wp.array(dtype=wp.int32),
    # Data out:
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
    # Data out:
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
    table_mask: int,
    inv_dt: float,
    separating_speed: float,
    # Data in:
    rows: ContactRows,
    contact_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    # Data out:
    contact_force: wp.array(dtype=wp.vec3),
    table_key: wp.array(dtype=wp.uint64),
    table_index: wp.array(dtype=wp.int32),
    prev_impulse: wp.array(dtype=wp.vec3),
    prev_separating: wp.array(dtype=wp.int32),
):
    """Contact force on b, f = (γ_n n + γ_u t1 + γ_w t2)/h, and this step's impulses into
    the warm-start hash table (open addressing, linear probing)."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    g = contact_impulse[c]
    contact_force[c] = _contact_world(c, g, rows) * inv_dt
    prev_impulse[c] = g
    u = _relative_velocity(c, rows, body_v, body_w)
    sep = int(0)
    if g[0] > 0.0 and wp.dot(u, rows.normal[c]) + rows.bias[c] > separating_speed:
        sep = 1
    prev_separating[c] = sep
    key = rows.key[c]
    slot = key_slot(key, table_mask)
    for probe in range(64):
        old = wp.atomic_cas(table_key, slot, EMPTY_KEY, key)
        if old == EMPTY_KEY or old == key:
            table_index[slot] = c
            break
        slot = (slot + 1) & table_mask


@wp.kernel
def body_contact_sums_kernel(
    # Data in:
    rows: ContactRows,
    contact_force: wp.array(dtype=wp.vec3),
    # Data out:
    body_force_sum: wp.array(dtype=wp.vec3),
    body_force_abs_sum: wp.array(dtype=wp.float32),
    body_active_contacts: wp.array(dtype=wp.int32),
):
    """Per body: Σ contact forces (N), Σ |f_c| and the number of contacts with f ≠ 0."""
    c = wp.tid()
    if c >= contact_total(rows):
        return
    f = contact_force[c]
    fm = wp.length(f)
    if fm <= 0.0:
        return
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    wp.atomic_sub(body_force_sum, ba, f)
    wp.atomic_add(body_force_sum, bb, f)
    wp.atomic_add(body_force_abs_sum, ba, fm)
    wp.atomic_add(body_force_abs_sum, bb, fm)
    _count_pair(c, rows, body_active_contacts)
