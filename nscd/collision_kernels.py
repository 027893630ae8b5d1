"""Exact narrow phase for sphere–sphere and sphere–plane pairs (launcher: :mod:`nscd.collision`).

Contacts follow :mod:`nscd.contacts`: normal from a to b, gap = signed surface distance,
point midway between the surfaces, feature 0 (one contact per pair).
"""

from __future__ import annotations

import warp as wp

from nscd.broadphase_kernels import BroadPhaseData, ShapeData, pair_total, pair_types, plane_normal
from nscd.constants import SHAPE_PLANE, SHAPE_SPHERE
from nscd.contacts import ContactData

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.func
def append_contact(
    contacts: ContactData, sa: int, sb: int, ba: int, bb: int, point: wp.vec3, normal: wp.vec3, gap: float, feature: int
):
    """Append one contact (slot from ``wp.atomic_add(contacts.count)``); on a full buffer set
    ``contacts.overflow`` and write nothing. Returns 1 if written, 0 on overflow (the caller
    stops appending). Shared by every narrow phase (this module and nscd.convex_kernels)."""
    slot = wp.atomic_add(contacts.count, 0, 1)
    if slot >= contacts.capacity:
        contacts.overflow[0] = 1
        return 0
    contacts.shape_a[slot] = sa
    contacts.shape_b[slot] = sb
    contacts.body_a[slot] = ba
    contacts.body_b[slot] = bb
    contacts.point[slot] = point
    contacts.normal[slot] = normal
    contacts.gap[slot] = gap
    contacts.feature[slot] = feature
    return 1


@wp.kernel
def sphere_narrow_kernel(
    # Model:
    shapes: ShapeData,
    margin: float,
    # Data in:
    bp: BroadPhaseData,
    # Data out:
    contacts: ContactData,
):
    """Sphere–sphere: n = (c_b − c_a)/|c_b − c_a|, gap = |c_b − c_a| − r_a − r_b.
    Sphere–plane (plane = b, outward normal n_p): gap = (c − p0)·n_p − r, n = −n_p.
    Contacts are kept for gap < margin + s_a + s_b (sweeps of the coming step).
    Pairs involving other shape types are left to their own narrow phase."""
    tid = wp.tid()
    if tid >= pair_total(bp):
        return
    sa, sb, ta, tb = pair_types(bp, shapes, tid)
    if ta != SHAPE_SPHERE:
        return
    ca = wp.transform_get_translation(bp.shape_world_q[sa])
    ra = shapes.shape_radius[sa]
    normal = wp.vec3(0.0, 0.0, 1.0)
    gap = float(0.0)
    point = wp.vec3()
    if tb == SHAPE_SPHERE:
        cb = wp.transform_get_translation(bp.shape_world_q[sb])
        rb = shapes.shape_radius[sb]
        d = cb - ca
        dist = wp.length(d)
        if dist > 1.0e-12:
            normal = d / dist
        gap = dist - ra - rb
        point = ca + normal * (ra + 0.5 * gap)
    elif tb == SHAPE_PLANE:
        Xp = bp.shape_world_q[sb]
        n_p = plane_normal(Xp)
        dist = wp.dot(ca - wp.transform_get_translation(Xp), n_p)
        gap = dist - ra
        normal = -n_p
        point = ca + normal * (ra + 0.5 * gap)
    else:
        return
    if gap >= margin + bp.shape_sweep[sa] + bp.shape_sweep[sb]:
        return
    append_contact(contacts, sa, sb, shapes.shape_body[sa], shapes.shape_body[sb], point, normal, gap, 0)
