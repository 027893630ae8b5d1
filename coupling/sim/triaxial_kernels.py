"""Warp kernels of the triaxial box: wall loads, wall speed limit, wall reactions.

The six walls are bodies 0..5 of the NSCD model, order x−, x+, y−, y+, z−, z+ (pairs k = w // 2);
``wall_axis[w]`` is the pair's unit axis e_k and the inward normal of wall w is +e_k (even w)
or −e_k (odd w). Axis-aligned boxes have e_k = x, y, z; the rhombic Thornton prism has oblique
lateral pairs.
"""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.func
def _inward(wall_axis: wp.array(dtype=wp.vec3), w: int):
    s = 1.0
    if w % 2 == 1:
        s = -1.0
    return s * wall_axis[w]


@wp.kernel
def wall_load_kernel(
    # Model:
    wall_force_controlled: wp.array(dtype=wp.int32),
    wall_axis: wp.array(dtype=wp.vec3),
    # Data in:
    inward_force: wp.array(dtype=wp.float32),
    inward_velocity: wp.array(dtype=wp.float32),
    # Data out:
    body_f: wp.array(dtype=wp.vec3),
    body_v: wp.array(dtype=wp.vec3),
):
    """Force-controlled walls: body_f = F_w n_w (inward); kinematic walls: body_v = v_w n_w."""
    w = wp.tid()
    n = _inward(wall_axis, w)
    if wall_force_controlled[w] == 1:
        body_f[w] = inward_force[w] * n
    else:
        body_v[w] = inward_velocity[w] * n
        body_f[w] = wp.vec3(0.0, 0.0, 0.0)


@wp.kernel
def wall_limit_kernel(
    # Model:
    wall_force_controlled: wp.array(dtype=wp.int32),
    wall_axis: wp.array(dtype=wp.vec3),
    speed_limit: float,
    # Data in:
    body_q: wp.array(dtype=wp.transform),
    # Data out: (body_v, body_w updated in place)
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    wall_position: wp.array(dtype=wp.float32),
    wall_velocity: wp.array(dtype=wp.float32),
):
    """Clamp a force-controlled wall's speed along its axis to ``speed_limit`` (m/s), zero the
    other components and the spin; gather wall positions (coordinate along e_k, m) and inward
    velocities (m/s)."""
    w = wp.tid()
    n = _inward(wall_axis, w)
    v = body_v[w]
    vn = wp.dot(v, n)
    if wall_force_controlled[w] == 1:
        vn = wp.clamp(vn, -speed_limit, speed_limit)
        body_v[w] = vn * n
        body_w[w] = wp.vec3(0.0, 0.0, 0.0)
    p = wp.transform_get_translation(body_q[w])
    wall_position[w] = wp.dot(p, wall_axis[w])
    wall_velocity[w] = vn


@wp.kernel
def wall_reaction_kernel(
    # Model:
    wall_axis: wp.array(dtype=wp.vec3),
    # Data in:
    count: wp.array(dtype=wp.int32),
    capacity: int,
    body_a: wp.array(dtype=wp.int32),
    body_b: wp.array(dtype=wp.int32),
    force: wp.array(dtype=wp.vec3),
    # Data out:
    wall_reaction: wp.array(dtype=wp.float32),
):
    """Outward normal force on each wall (N) from the contact forces (force acts on body b)."""
    i = wp.tid()
    if i >= wp.min(count[0], capacity):
        return
    a = body_a[i]
    b = body_b[i]
    f = force[i]
    if a < 6:
        wp.atomic_add(wall_reaction, a, -wp.dot(-f, _inward(wall_axis, a)))
    if b < 6:
        wp.atomic_add(wall_reaction, b, -wp.dot(f, _inward(wall_axis, b)))


@wp.kernel
def wall_pair_symmetry_kernel(
    # Model:
    pair_symmetric: wp.array(dtype=wp.int32),
    wall_axis: wp.array(dtype=wp.vec3),
    # Data out: (body_v updated in place)
    body_v: wp.array(dtype=wp.vec3),
):
    """Walls 2k and 2k+1 of a symmetric pair move as one rigid frame: both get the mean inward
    speed (the momentum of the two equal-mass walls merged), so the pair stays centred."""
    k = wp.tid()
    if pair_symmetric[k] == 0:
        return
    e = wall_axis[2 * k]
    v0 = wp.dot(body_v[2 * k], e)
    v1 = -wp.dot(body_v[2 * k + 1], e)
    m = 0.5 * (v0 + v1)
    body_v[2 * k] = m * e
    body_v[2 * k + 1] = -m * e


@wp.kernel
def contact_stress_kernel(
    # Data in:
    contact_count: wp.array(dtype=wp.int32),
    body_a: wp.array(dtype=wp.int32),
    body_b: wp.array(dtype=wp.int32),
    point: wp.array(dtype=wp.vec3),
    force: wp.array(dtype=wp.vec3),
    body_q: wp.array(dtype=wp.transform),
    first_grain: int,
    # Data out:
    sigma_sum: wp.array2d(dtype=wp.float64),
):
    """Σ_p Σ_c f_on_p ⊗ (x_p − x_c) over the grains p of each contact (body ≥ first_grain;
    walls carry no branch), the sum of the Christoffersen stress (eq. 15) before 1/V."""
    c = wp.tid()
    if c >= contact_count[0]:
        return
    a = body_a[c]
    b = body_b[c]
    f = force[c]
    p = point[c]
    m = wp.mat33(0.0)
    if b >= first_grain:
        m += wp.outer(f, wp.transform_get_translation(body_q[b]) - p)
    if a >= first_grain:
        m -= wp.outer(f, wp.transform_get_translation(body_q[a]) - p)
    for i in range(3):
        for j in range(3):
            wp.atomic_add(sigma_sum, i, j, wp.float64(m[i, j]))
