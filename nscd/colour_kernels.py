"""Warp kernels of the contact-parallel coloured Gauss–Seidel (``method="contact_colored"``,
launcher: :mod:`nscd.solver`, docs/nscd.md): the per-step greedy edge colouring of the
contact graph, the colour-ordered contact records, one colour of a sweep and one colour of
the light polish (the same sweep over the contacts of light bodies only).

The projected update itself is that of :mod:`nscd.solver_kernels` (:func:`_impulse_step`);
here a contact updates its bodies' velocities at once, without atomics, since no two
contacts of a colour share a dynamic body.
"""

from __future__ import annotations

import warp as wp

from geometry.warp_funcs import load_vec4, load_vec4i  # records: 128-bit loads (SolverPGS checks the alignment)
from nscd.constants import BODY_DYNAMIC, BODY_FORCE_CONTROLLED
from nscd.solver_kernels import (
    HASH_MULT,
    ContactRows,
    LightContacts,
    SolverBodies,
    _impulse_step,
    _inverse_mass_delta,
    _point_velocity_difference,
    contact_total,
)

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.struct
class ContactRecords:
    """The colour-ordered contact records of one step (16-byte aligned vec4 / vec4i arrays,
    slot j = position in the contacts sorted by colour, written by
    :func:`contact_records_gather_kernel`): (body_a, body_b, flag_a, flag_b), (n, ω/W̄),
    (t1, μ), (t2, b_n), (r_a, 0), (r_b, 0); built once by :class:`nscd.solver.SolverPGS`."""

    bodies: wp.array(dtype=wp.vec4i)
    normal_step: wp.array(dtype=wp.vec4)
    t1_mu: wp.array(dtype=wp.vec4)
    t2_bias: wp.array(dtype=wp.vec4)
    ra: wp.array(dtype=wp.vec4)
    rb: wp.array(dtype=wp.vec4)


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
    bodies: SolverBodies,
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
    ima = bodies.inv_mass_vec[ba]
    Ia = bodies.inv_inertia_world[ba]
    imb = bodies.inv_mass_vec[bb]
    Ib = bodies.inv_inertia_world[bb]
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


@wp.func
def _xyz(a: wp.vec4):
    return wp.vec3(a[0], a[1], a[2])


@wp.func
def _colour_slot(
    j: int,
    omega: float,
    records: ContactRecords,
    bodies: SolverBodies,
    slot_impulse: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
):
    """Projected update of the contact in colour-ordered slot j (records of
    :func:`contact_records_gather_kernel`, all loaded at once before any branch, γ in
    slot_impulse[j]) through :func:`_colour_update`; returns its residual (m/s), 0 for step 0."""
    bf = load_vec4i(records.bodies, j)
    ns = load_vec4(records.normal_step, j)
    t1m = load_vec4(records.t1_mu, j)
    t2b = load_vec4(records.t2_bias, j)
    ra = load_vec4(records.ra, j)
    rb = load_vec4(records.rb, j)
    g = slot_impulse[j]
    step = ns[3]
    if step <= 0.0:
        return 0.0
    return _colour_update(
        bf[0],
        bf[1],
        bf[2],
        bf[3],
        _xyz(ns),
        _xyz(t1m),
        _xyz(t2b),
        _xyz(ra),
        _xyz(rb),
        step,
        t1m[3],
        t2b[3],
        g,
        j,
        omega,
        bodies,
        slot_impulse,
        body_v,
        body_w,
    )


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
# largest parallel colour, rounds run, light polish sweeps (light_sweep_count_kernel)
INFO_PENDING = wp.constant(0)
INFO_COLOURS = wp.constant(1)
INFO_OVERFLOW = wp.constant(2)
INFO_SIZE_MAX = wp.constant(3)
INFO_ROUNDS = wp.constant(4)
INFO_LIGHT_SWEEPS = wp.constant(5)


@wp.func
def _contact_priority(key: wp.uint64, c: int):
    """Distinct non-zero priority of contact c: a 32-bit mix of its (shape pair, feature) key
    (so the colouring does not follow the contact list order) above c + 1 (tie-break)."""
    h = key * HASH_MULT
    h = h ^ (h >> wp.uint64(31))
    h = h * HASH_MULT
    return ((h >> wp.uint64(32)) << wp.uint64(32)) | wp.uint64(c + 1)


@wp.func
def _uncoloured(c: int, rows: ContactRows, c_colour: wp.array(dtype=wp.int32), body_flags: wp.array(dtype=wp.int32)):
    """(contact c is a valid uncoloured contact, its priority, body_a, body_b, a dynamic,
    b dynamic): the graph vertices it joins in this colouring round."""
    if c >= contact_total(rows):
        return False, wp.uint64(0), 0, 0, False, False
    if c_colour[c] != COLOUR_NONE:
        return False, wp.uint64(0), 0, 0, False, False
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    return (
        True,
        _contact_priority(rows.key[c], c),
        ba,
        bb,
        body_flags[ba] == BODY_DYNAMIC,
        body_flags[bb] == BODY_DYNAMIC,
    )


@wp.kernel
def colour_init_kernel(
    # Data in:
    rows: ContactRows,
    # Data out:
    c_colour: wp.array(dtype=wp.int32),
    colour_info: wp.array(dtype=wp.int32),
):
    """All contacts uncoloured; pending count = contact count, other counters 0 (light polish
    sweeps too: none unless :func:`light_sweep_count_kernel` follows)."""
    c = wp.tid()
    n = contact_total(rows)
    c_colour[c] = COLOUR_NONE
    if c == 0:
        colour_info[INFO_PENDING] = n
        colour_info[INFO_COLOURS] = 0
        colour_info[INFO_OVERFLOW] = 0
        colour_info[INFO_SIZE_MAX] = 0
        colour_info[INFO_ROUNDS] = 0
        colour_info[INFO_LIGHT_SWEEPS] = 0


@wp.kernel
def colour_claim_kernel(
    # Model:
    body_flags: wp.array(dtype=wp.int32),
    # Data in:
    rows: ContactRows,
    c_colour: wp.array(dtype=wp.int32),
    # Data out:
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
    todo, p, ba, bb, dyn_a, dyn_b = _uncoloured(c, rows, c_colour, body_flags)
    if not todo:
        return
    if dyn_a:
        wp.atomic_max(body_claim, ba, p)
    if dyn_b:
        wp.atomic_max(body_claim, bb, p)


@wp.kernel
def colour_commit_kernel(
    # Model:
    colours_max: int,
    body_flags: wp.array(dtype=wp.int32),
    # Data in:
    rows: ContactRows,
    body_claim: wp.array(dtype=wp.uint64),
    # Data out:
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
    todo, p, ba, bb, dyn_a, dyn_b = _uncoloured(c, rows, c_colour, body_flags)
    if not todo:
        return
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
    colours_max: int,
    # Data in:
    rows: ContactRows,
    # Data out:
    c_colour: wp.array(dtype=wp.int32),
    sort_keys: wp.array(dtype=wp.int32),
    sort_values: wp.array(dtype=wp.int32),
    colour_info: wp.array(dtype=wp.int32),
):
    """Sort key = colour; a contact still uncoloured after the last round goes to the
    overflow colour (colours_max − 1, swept sequentially): no contact is dropped."""
    c = wp.tid()
    sort_values[c] = c
    if c >= contact_total(rows):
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
    # Data in:
    rows: ContactRows,
    sort_keys: wp.array(dtype=wp.int32),
    # Data out:
    colour_begin: wp.array(dtype=wp.int32),
    colour_end: wp.array(dtype=wp.int32),
):
    """Range [begin, end) of each colour in the contacts sorted by colour (empty: 0, 0)."""
    i = wp.tid()
    n = contact_total(rows)
    if i >= n:
        return
    k = sort_keys[i]
    if i == 0 or sort_keys[i - 1] != k:
        colour_begin[k] = i
    if i == n - 1 or sort_keys[i + 1] != k:
        colour_end[k] = i + 1


@wp.func
def _vec4(v: wp.vec3, w: float):
    return wp.vec4(v[0], v[1], v[2], w)


@wp.kernel
def contact_records_gather_kernel(
    # Model:
    body_flags: wp.array(dtype=wp.int32),
    # Data in:
    rows: ContactRows,
    sort_values: wp.array(dtype=wp.int32),
    contact_impulse: wp.array(dtype=wp.vec3),
    body_light: wp.array(dtype=wp.int32),
    # Data out:
    records: ContactRecords,
    slot_impulse: wp.array(dtype=wp.vec3),
    slot_light: wp.array(dtype=wp.int32),
):
    """Colour-ordered contact records: slot j (position in the contacts sorted by colour)
    gets contact c = sort_values[j]'s (body_a, body_b, flag_a, flag_b), (n, ω/W̄ s/kg),
    (t1, μ), (t2, b_n m/s), (r_a m, 0), (r_b m, 0) and its (warm-start) impulse γ (N·s), so
    that a sweep thread reads its contact with a few 128-bit loads and no index level; and
    slot_light[j] = 1 when either body is light (body_light of
    :func:`nscd.solver_kernels.mark_light_bodies_kernel`, all 0 without the light polish)."""
    j = wp.tid()
    if j >= contact_total(rows):
        return
    c = sort_values[j]
    ba = rows.body_a[c]
    bb = rows.body_b[c]
    lit = int(0)
    if body_light[ba] != 0 or body_light[bb] != 0:
        lit = 1
    slot_light[j] = lit
    records.bodies[j] = wp.vec4i(ba, bb, body_flags[ba], body_flags[bb])
    records.normal_step[j] = _vec4(rows.normal[c], rows.step[c])
    records.t1_mu[j] = _vec4(rows.t1[c], rows.mu[c])
    records.t2_bias[j] = _vec4(rows.t2[c], rows.bias[c])
    records.ra[j] = _vec4(rows.ra[c], 0.0)
    records.rb[j] = _vec4(rows.rb[c], 0.0)
    slot_impulse[j] = contact_impulse[c]


@wp.kernel
def contact_records_scatter_kernel(
    # Data in:
    rows: ContactRows,
    sort_values: wp.array(dtype=wp.int32),
    slot_impulse: wp.array(dtype=wp.vec3),
    # Data out:
    contact_impulse: wp.array(dtype=wp.vec3),
):
    """Solved impulses (N·s) of the colour-ordered slots back to their contacts."""
    j = wp.tid()
    if j >= contact_total(rows):
        return
    contact_impulse[sort_values[j]] = slot_impulse[j]


@wp.kernel
def contact_colour_sweep_kernel(
    # Model:
    colour: int,
    colour_last: int,
    sequential: int,
    omega: float,
    masked: int,
    # Data in:
    colour_begin: wp.array(dtype=wp.int32),
    colour_end: wp.array(dtype=wp.int32),
    solve_done: wp.array(dtype=wp.int32),
    slot_mask: wp.array(dtype=wp.int32),
    records: ContactRecords,
    bodies: SolverBodies,
    # Data out:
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
    launches pass colour_last = colour). ``masked`` != 0: only the slots with slot_mask[j] != 0
    (the light polish: slot_light of :func:`contact_records_gather_kernel`, with its own done
    flag and residual; masked = 0 never reads slot_mask). The converged flag, the range and the
    running residual are loaded together before any branch."""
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
            if masked != 0:
                if slot_mask[j] == 0:
                    continue
            r = _colour_slot(j, omega, records, bodies, slot_impulse, body_v, body_w)
            res = wp.max(res, r)
    else:
        j = begin + t
        if j >= end:
            return
        if masked != 0:
            if slot_mask[j] == 0:
                return
        res = _colour_slot(j, omega, records, bodies, slot_impulse, body_v, body_w)
    # most threads do not raise the running maximum, so few atomics contend
    if res > running:
        wp.atomic_max(residual, 0, res)


# ----------------------------------------------------------------------------- light polish (colour-parallel)
#
# The contacts of light bodies (a free partner more than LIGHT_MASS_RATIO × heavier; their PGS
# modes converge at ≈ 1 − m_light/m_heavy per sweep) get extra sweeps after the main ones:
# the same colours and records, only the slots with slot_light set (contact_colour_sweep_kernel
# with masked = 1), so each light sweep is again a Gauss–Seidel sweep (no two contacts of a
# colour share a dynamic body). The launches check light_done first, so the host may queue a
# fixed number of them.


@wp.kernel
def light_sweep_count_kernel(
    # Model:
    sweeps_max: int,
    # Data in:
    light: LightContacts,
    # Data out:
    colour_info: wp.array(dtype=wp.int32),
):
    """Light polish sweeps of the step (one thread, after mark_light_bodies_kernel and
    stiff_list_kernel): 0 without light contacts, else
    max(1, min(int(min(mass ratio, sweeps_max)) + 1, sweeps_max)) (a light body's slow PGS mode
    needs about as many sweeps as the mass ratio across its contacts), read by the host with
    the colouring state (colour_info[INFO_LIGHT_SWEEPS])."""
    n = int(0)
    if light.stiff_count[0] > 0:
        n = wp.max(1, wp.min(int(wp.min(light.mass_ratio_max[0], float(sweeps_max))) + 1, sweeps_max))
    colour_info[INFO_LIGHT_SWEEPS] = n


@wp.kernel
def light_check_kernel(
    # Model:
    tolerance: float,
    # Data out:
    light_residual: wp.array(dtype=wp.float32),
    light_done: wp.array(dtype=wp.int32),
):
    """After each light polish sweep: stop the polish once its residual (m/s) is below
    tolerance, else clear the residual for the next sweep."""
    if light_done[0] != 0:
        return
    if light_residual[0] < tolerance:
        light_done[0] = 1
    light_residual[0] = 0.0
