"""Exact narrow phase for sphere–sphere and sphere–plane pairs (launcher: :mod:`nscd.collision`).

Contacts follow :mod:`nscd.contacts`: normal from a to b, gap = signed surface distance,
point midway between the surfaces, feature 0 (one contact per pair).
"""
from __future__ import annotations

import warp as wp

from nscd.constants import SHAPE_PLANE, SHAPE_SPHERE

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})



@wp.func
def append_contact(
    sa: int,
    sb: int,
    ba: int,
    bb: int,
    point: wp.vec3,
    normal: wp.vec3,
    gap: float,
    feature: int,
    contact_capacity: int,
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
    """Append one contact (slot from ``wp.atomic_add(contact_count)``); on a full buffer set
    ``contact_overflow`` and write nothing. Returns 1 if written, 0 on overflow (the caller
    stops appending). Shared by every narrow phase (this module and nscd.convex_kernels)."""
    slot = wp.atomic_add(contact_count, 0, 1)
    if slot >= contact_capacity:
        contact_overflow[0] = 1
        return 0
    contact_shape_a[slot] = sa
    contact_shape_b[slot] = sb
    contact_body_a[slot] = ba
    contact_body_b[slot] = bb
    contact_point[slot] = point
    contact_normal[slot] = normal
    contact_gap[slot] = gap
    contact_feature[slot] = feature
    return 1


@wp.kernel
def sphere_narrow_kernel(
    # Model:
    shape_body: wp.array(dtype=wp.int32),
    shape_type: wp.array(dtype=wp.int32),
    shape_radius: wp.array(dtype=wp.float32),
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
    """Sphere–sphere: n = (c_b − c_a)/|c_b − c_a|, gap = |c_b − c_a| − r_a − r_b.
    Sphere–plane (plane = b, outward normal n_p): gap = (c − p0)·n_p − r, n = −n_p.
    Contacts are kept for gap < margin + s_a + s_b (sweeps of the coming step).
    Pairs involving other shape types are left to their own narrow phase."""
    tid = wp.tid()
    if tid >= wp.min(pair_count[0], pair_capacity):
        return
    pr = pair_shape[tid]
    sa = pr[0]
    sb = pr[1]
    ta = shape_type[sa]
    tb = shape_type[sb]
    if ta != SHAPE_SPHERE:
        return
    ca = wp.transform_get_translation(shape_world_q[sa])
    ra = shape_radius[sa]
    normal = wp.vec3(0.0, 0.0, 1.0)
    gap = float(0.0)
    point = wp.vec3()
    if tb == SHAPE_SPHERE:
        cb = wp.transform_get_translation(shape_world_q[sb])
        rb = shape_radius[sb]
        d = cb - ca
        dist = wp.length(d)
        if dist > 1.0e-12:
            normal = d / dist
        gap = dist - ra - rb
        point = ca + normal * (ra + 0.5 * gap)
    elif tb == SHAPE_PLANE:
        Xp = shape_world_q[sb]
        n_p = wp.transform_vector(Xp, wp.vec3(0.0, 0.0, 1.0))
        dist = wp.dot(ca - wp.transform_get_translation(Xp), n_p)
        gap = dist - ra
        normal = -n_p
        point = ca + normal * (ra + 0.5 * gap)
    else:
        return
    if gap >= margin + shape_sweep[sa] + shape_sweep[sb]:
        return
    append_contact(sa, sb, shape_body[sa], shape_body[sb], point, normal, gap, 0, contact_capacity, contact_count,
                   contact_overflow, contact_shape_a, contact_shape_b, contact_body_a, contact_body_b, contact_point,
                   contact_normal, contact_gap, contact_feature)
