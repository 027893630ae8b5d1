"""Warp kernels of the PD model build: bond-family sums (weighted volume, stiffness bound)
over the slot (ELL) bond layout of :mod:`pd.model`, in float64.

Bond b = k · s_k + i · s_i (slot k of point i; strides pd.model.Model.bond_slot_stride, bond_point_stride), neighbour j = ``bond_neighbor[b]`` (−1: empty slot).
Lattice grains take ξ = h · ``slot_offset[k]`` (integer lattice offset of slot k), other
grains ξ = X_j − X_i — the rule of the solver kernels (pd.solver_kernels.bond_vector).
"""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.func
def influence_weight64(
    xi: wp.vec3d, length: wp.float64, horizon: wp.float64, spacing: wp.float64, partial_volume: int, aniso: wp.float64
):
    """ω β in float64 (pd.solver_kernels.influence_weight)."""
    n = xi / length
    one = wp.float64(1.0)
    w = one + aniso * (
        n[0] * n[0] * n[0] * n[0] + n[1] * n[1] * n[1] * n[1] + n[2] * n[2] * n[2] * n[2] - wp.float64(0.6)
    )
    if partial_volume != 0:
        if length > horizon - wp.float64(0.5) * spacing:
            w = w * (horizon + wp.float64(0.5) * spacing - length) / spacing
    return w


@wp.func
def bond_vector64(
    lattice: int,
    k: int,
    slot_offset: wp.array(dtype=wp.vec3),
    spacing: wp.float64,
    x: wp.array(dtype=wp.vec3d),
    i: int,
    j: int,
):
    """ξ_ij in float64: h · offset_k on a lattice grain, X_j − X_i otherwise."""
    if lattice != 0:
        o = slot_offset[k]
        return wp.vec3d(wp.float64(o[0]), wp.float64(o[1]), wp.float64(o[2])) * spacing
    return x[j] - x[i]


@wp.struct
class Family64:
    """The bond families of a model under construction as one kernel argument, float64
    (pd.model.ModelBuilder.finalize): slot layout (strides, slot count, neighbours, lattice
    offsets), per point grain, position and volume, per grain lattice flag, horizon δ, spacing h,
    partial-volume flag and influence anisotropy."""

    slot_stride: int
    point_stride: int
    slot_count: int
    point_grain: wp.array(dtype=wp.int32)
    point_x: wp.array(dtype=wp.vec3d)
    point_volume: wp.array(dtype=wp.float64)
    bond_neighbor: wp.array(dtype=wp.int32)
    slot_offset: wp.array(dtype=wp.vec3)
    grain_lattice: wp.array(dtype=wp.int32)
    grain_horizon: wp.array(dtype=wp.float64)
    grain_spacing: wp.array(dtype=wp.float64)
    grain_partial_volume: wp.array(dtype=wp.int32)
    grain_influence_aniso: wp.array(dtype=wp.float64)


@wp.func
def family_bond64(fam: Family64, g: int, k: int, i: int, j: int):
    """(|ξ|, w = ω β V_j) of slot k of point i (neighbour j) of grain g."""
    h = fam.grain_spacing[g]
    xi = bond_vector64(fam.grain_lattice[g], k, fam.slot_offset, h, fam.point_x, i, j)
    length = wp.length(xi)
    w = influence_weight64(
        xi, length, fam.grain_horizon[g], h, fam.grain_partial_volume[g], fam.grain_influence_aniso[g]
    )
    return length, w * fam.point_volume[j]


@wp.func
def slot_neighbor(fam: Family64, i: int, k: int):
    """Neighbour of slot k of point i (−1: empty slot)."""
    return fam.bond_neighbor[k * fam.slot_stride + i * fam.point_stride]


@wp.kernel
def family_sums_kernel(
    # Model:
    fam: Family64,
    # Data out:
    weighted_volume: wp.array(dtype=wp.float64),
    family_area: wp.array(dtype=wp.float64),
):
    """m_i = Σ_j ω β |ξ|² V_j (weighted volume), A_i = Σ_j ω β |ξ| V_j."""
    i = wp.tid()
    g = fam.point_grain[i]
    m = wp.float64(0.0)
    a = wp.float64(0.0)
    for k in range(fam.slot_count):
        j = slot_neighbor(fam, i, k)
        if j >= 0:
            length, w = family_bond64(fam, g, k, i, j)
            m += w * length * length
            a += w * length
    weighted_volume[i] = m
    family_area[i] = a


@wp.kernel
def stiffness_bound_kernel(
    # Model:
    fam: Family64,
    grain_bulk_modulus: wp.array(dtype=wp.float64),
    grain_shear_modulus: wp.array(dtype=wp.float64),
    weighted_volume: wp.array(dtype=wp.float64),
    family_area: wp.array(dtype=wp.float64),
    # Data out:
    stiffness: wp.array(dtype=wp.float64),
):
    """S_i = 2 Σ_j w_ij (b_i + b_j) + 6 |c_i| A_i²/m_i + 6 Σ_j w_ij |ξ| |c_j| A_j/m_j
    (pd.model.stiffness_bound), b = 15G/m, c = |3K − 5G|/m, w = ω β V_j."""
    i = wp.tid()
    g = fam.point_grain[i]
    kk = grain_bulk_modulus[g]
    gg = grain_shear_modulus[g]
    cb = wp.float64(15.0) * gg
    cc = wp.abs(wp.float64(3.0) * kk - wp.float64(5.0) * gg)
    mi = weighted_volume[i]
    bi = cb / mi
    s = wp.float64(6.0) * cc / mi * family_area[i] * family_area[i] / mi
    for k in range(fam.slot_count):
        j = slot_neighbor(fam, i, k)
        if j >= 0:
            length, w = family_bond64(fam, g, k, i, j)
            mj = weighted_volume[j]
            s += wp.float64(2.0) * w * (bi + cb / mj) + wp.float64(6.0) * w * length * cc / mj * family_area[j] / mj
    stiffness[i] = s


@wp.kernel
def init_intact_kernel(
    # Model:
    bond_neighbor: wp.array(dtype=wp.int32),
    # Data out:
    bond_intact: wp.array(dtype=wp.uint8),
):
    """μ_b = 1 on a bond, 0 on an empty slot."""
    b = wp.tid()
    if bond_neighbor[b] >= 0:
        bond_intact[b] = wp.uint8(1)
    else:
        bond_intact[b] = wp.uint8(0)


@wp.kernel
def intact_bits_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    slot_count: int,
    bits_point_stride: int,
    # Data in:
    bond_intact: wp.array(dtype=wp.uint8),
    # Data out:
    bond_intact_bits: wp.array(dtype=wp.uint32),
):
    """Intact word w of point i (2-D launch over words × points): bit q = μ of slot 32w + q
    (0 past ``slot_count``), word at w · s_w + i · p_w (pd.model.Model.slot_word_layout)."""
    w, i = wp.tid()
    word = wp.uint32(0)
    for q in range(32):
        k = 32 * w + q
        if k < slot_count:
            if bond_intact[k * slot_stride + i * point_stride] != wp.uint8(0):
                word = word | (wp.uint32(1) << wp.uint32(q))
    bond_intact_bits[w * slot_stride + i * bits_point_stride] = word


@wp.kernel
def zero_motion_kernel(
    # Model:
    points: wp.array(dtype=wp.int32),
    # Data out:
    u: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """u_i = v_i = 0 for the listed points i."""
    i = points[wp.tid()]
    u[i] = wp.vec3(0.0)
    v[i] = wp.vec3(0.0)


@wp.kernel
def zero_motion_masked_kernel(
    # Model:
    point_mask: wp.array(dtype=wp.uint8),
    # Data out:
    u: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """u_i = v_i = 0 where point_mask_i ≠ 0."""
    i = wp.tid()
    if point_mask[i] != wp.uint8(0):
        u[i] = wp.vec3(0.0)
        v[i] = wp.vec3(0.0)


@wp.kernel
def fill_slots_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    point_grain: wp.array(dtype=wp.int32),
    grain_point_start: wp.array(dtype=wp.int32),
    grain_topology: wp.array(dtype=wp.int32),
    topology_start: wp.array(dtype=wp.int64),
    topology_slots: wp.array(dtype=wp.int32),
    topology_points: wp.array(dtype=wp.int32),
    topology_local: wp.array(dtype=wp.int32),
    # Data out:
    bond_neighbor: wp.array(dtype=wp.int32),
):
    """Slot k of point i: its grain's topology t holds the local neighbour l of slot k of local
    point i − start_g at topology_local[topology_start[t] + k · n_t + (i − start_g)] (k < the
    topology's slot count S_t = ``topology_slots[t]``, n_t = ``topology_points[t]``); the model's
    neighbour is l + start_g, −1 where l < 0 or k ≥ S_t (pd.model.ModelBuilder.finalize)."""
    k, i = wp.tid()
    g = point_grain[i]
    s0 = grain_point_start[g]
    t = grain_topology[g]
    j = int(-1)
    if k < topology_slots[t]:
        local = topology_local[topology_start[t] + wp.int64(k) * wp.int64(topology_points[t]) + wp.int64(i - s0)]
        if local >= 0:
            j = local + s0
    bond_neighbor[k * slot_stride + i * point_stride] = j
