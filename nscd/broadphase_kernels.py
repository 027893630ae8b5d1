"""Warp kernels of the broad phase (launcher: :mod:`nscd.broadphase`)."""

from __future__ import annotations

import warp as wp

from nscd.constants import BODY_DYNAMIC, SHAPE_PLANE

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.struct
class ShapeData:
    """The model's shapes as one kernel argument (nscd.model.Model; built once by
    :class:`nscd.broadphase.BroadPhaseGrid`): per shape its body, type, pose in the body frame
    and (bounding) radius, and per body its kind (``Model.body_flags``)."""

    shape_body: wp.array(dtype=wp.int32)
    shape_type: wp.array(dtype=wp.int32)
    shape_transform: wp.array(dtype=wp.transform)
    shape_radius: wp.array(dtype=wp.float32)
    body_flags: wp.array(dtype=wp.int32)


@wp.struct
class BroadPhaseData:
    """The broad phase's arrays as one kernel argument (built once by
    :class:`nscd.broadphase.BroadPhaseGrid`, which owns them): per shape its world pose, origin
    (grid point) and sweep over the coming step, the largest sweep, and the candidate pairs
    (a, b) in a fixed-capacity buffer with count and sticky overflow flag. The narrow phases
    read the poses, sweeps and pairs."""

    shape_world_q: wp.array(dtype=wp.transform)
    shape_center: wp.array(dtype=wp.vec3)
    shape_sweep: wp.array(dtype=wp.float32)
    sweep_max: wp.array(dtype=wp.float32)
    pair_capacity: int
    pair_shape: wp.array(dtype=wp.vec2i)
    pair_count: wp.array(dtype=wp.int32)
    pair_overflow: wp.array(dtype=wp.int32)


@wp.func
def pair_total(bp: BroadPhaseData):
    """Number of valid pairs: the pair count capped at the capacity."""
    return wp.min(bp.pair_count[0], bp.pair_capacity)


@wp.func
def pair_types(bp: BroadPhaseData, shapes: ShapeData, k: int):
    """(shape a, shape b, type of a, type of b) of pair k."""
    pr = bp.pair_shape[k]
    return pr[0], pr[1], shapes.shape_type[pr[0]], shapes.shape_type[pr[1]]


@wp.func
def plane_normal(X: wp.transform):
    """World outward normal of a plane shape with world pose X: its +z axis."""
    return wp.transform_vector(X, wp.vec3(0.0, 0.0, 1.0))


@wp.func
def _append_pair(bp: BroadPhaseData, a: int, b: int):
    """Append pair (a, b); on a full buffer set the overflow flag and write nothing."""
    slot = wp.atomic_add(bp.pair_count, 0, 1)
    if slot < bp.pair_capacity:
        bp.pair_shape[slot] = wp.vec2i(a, b)
    else:
        bp.pair_overflow[0] = 1


@wp.func
def _pair_allowed(shapes: ShapeData, a: int, b: int):
    """Shapes a, b may collide: not of one body, not both of non-dynamic bodies (walls)."""
    body_a = shapes.shape_body[a]
    body_b = shapes.shape_body[b]
    if body_a == body_b:
        return False
    if shapes.body_flags[body_a] != BODY_DYNAMIC and shapes.body_flags[body_b] != BODY_DYNAMIC:
        return False
    return True


@wp.kernel
def shape_world_kernel(
    # Model:
    shapes: ShapeData,
    dt: float,
    # Data in:
    body_q: wp.array(dtype=wp.transform),
    body_v: wp.array(dtype=wp.vec3),
    body_w: wp.array(dtype=wp.vec3),
    # Data out:
    bp: BroadPhaseData,
):
    """World pose X_s = X_body · X_shape and its origin (grid point; planes are skipped in
    queries); sweep = h (|v| + |ω| (|offset| + r)), how far the shape's surface can move in
    the coming step (speculative margin against tunnelling)."""
    s = wp.tid()
    b = shapes.shape_body[s]
    Xs = shapes.shape_transform[s]
    X = wp.transform_multiply(body_q[b], Xs)
    bp.shape_world_q[s] = X
    bp.shape_center[s] = wp.transform_get_translation(X)
    sweep = dt * wp.length(body_v[b])
    if shapes.shape_type[s] != SHAPE_PLANE:
        sweep = sweep + dt * wp.length(body_w[b]) * (
            wp.length(wp.transform_get_translation(Xs)) + shapes.shape_radius[s]
        )
    bp.shape_sweep[s] = sweep
    if sweep > 0.0:
        wp.atomic_max(bp.sweep_max, 0, sweep)


@wp.kernel
def grid_pairs_kernel(
    # Model:
    grid: wp.uint64,
    shapes: ShapeData,
    max_radius: float,
    margin: float,
    # Data out:
    bp: BroadPhaseData,
):
    """Pairs (a < b) of non-plane shapes whose bounding spheres are closer than the margin
    plus both sweeps: |c_a − c_b| < r_a + r_b + margin + s_a + s_b (exact for spheres)."""
    a = wp.tid()
    if shapes.shape_type[a] == SHAPE_PLANE:
        return
    ca = bp.shape_center[a]
    ra = shapes.shape_radius[a]
    sa = bp.shape_sweep[a]
    reach = ra + max_radius + margin + sa + bp.sweep_max[0]
    query = wp.hash_grid_query(grid, ca, reach)
    b = int(0)
    while wp.hash_grid_query_next(query, b):
        if b <= a:
            continue
        if shapes.shape_type[b] == SHAPE_PLANE:
            continue
        if not _pair_allowed(shapes, a, b):
            continue
        d = wp.length(bp.shape_center[b] - ca)
        if d < ra + shapes.shape_radius[b] + margin + sa + bp.shape_sweep[b]:
            _append_pair(bp, a, b)


@wp.kernel
def plane_pairs_kernel(
    # Model:
    plane_shapes: wp.array(dtype=wp.int32),
    shapes: ShapeData,
    margin: float,
    # Data out:
    bp: BroadPhaseData,
):
    """Pairs (shape, plane) where the shape's bounding sphere comes within ``margin`` of the
    half-space: (c − p0)·n < r + margin + s_shape + s_plane. The plane is always shape b."""
    s, k = wp.tid()
    if shapes.shape_type[s] == SHAPE_PLANE:
        return
    p = plane_shapes[k]
    if not _pair_allowed(shapes, s, p):
        return
    Xp = bp.shape_world_q[p]
    c = wp.transform_get_translation(bp.shape_world_q[s])
    dist = wp.dot(c - wp.transform_get_translation(Xp), plane_normal(Xp))
    if dist < shapes.shape_radius[s] + margin + bp.shape_sweep[s] + bp.shape_sweep[p]:
        _append_pair(bp, s, p)
