"""Warp kernels of the state-based PD solver with adaptive dynamic relaxation (ADR).

Point-parallel over the slot bond layout of :mod:`pd.model` (bond b = k · n + i: a warp's 32
threads read 32 consecutive neighbour indices and intact flags, coalesced), all grains in one
launch. Lattice grains take ξ = h · ``slot_offset[k]`` (no gather of X_j). Three launches per ADR
iteration: dilatation (+ bond breaking), force state (+ ADR stiffness sums), ADR update
(+ platen constraints, residual and reaction sums). Per-grain reductions are atomic adds
(warp-aggregated on CUDA, :func:`grain_sum_add`) into ``grain_sums[buffer * G + g, k]`` (three rotating buffers, so no host sync or memset is
needed inside the loop); the row layout is given by the ``SUM_*`` constants.

Intact flags are updated in place (a bond's flag is written only when it breaks). How a bond
kernel reads a slot's neighbour and flag (plain, prefetched, compact slots) is
:mod:`pd.slot_kernels`.

Packed loads (``bond_kernels(packed=True)``, ``ADROptions.packed_loads``): the neighbour state
is gathered as vec4 with one 128-bit load per bond (:func:`geometry.warp_funcs.load_vec4`): u_j from
``u4`` = (u, 0) (written by the previous iteration's ADR update, or by
:func:`pack_displacement_kernel` when u changed otherwise: ``SolverADR`` tracks it with
``State.u_version``), u_j and θ_j from ``u_theta`` = (u, θ) written by the dilatation kernel;
lattice slot offsets and lengths from one vec4 table. Same floats, same arithmetic: the same
results bit for bit.

Bond kinematics (float32, exact zero for zero displacement):
  ξ = X_j − X_i, η = u_j − u_i, e = |ξ+η| − |ξ| = (2ξ + η)·η / (|ξ+η| + |ξ|).
"""

from __future__ import annotations

import functools

import warp as wp

from geometry.warp_funcs import load_vec4
from pd.loads_kernels import PlatenData, PointForceData, load_scale
from pd.slot_kernels import (
    COMPACT_SLOT_LOADS,
    PREFETCH_SLOT_LOADS,
    SLOT_LOADS,
    SlotTable,
    break_slot,
    load_f32,
    load_u8,
    load_vec3,
    slot_reader,
)

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})

__all__ = ["SLOT_LOADS", "COMPACT_SLOT_LOADS", "PREFETCH_SLOT_LOADS", "BondFamily", "bond_kernels"]

# rows of grain_sums
SUM_STIFF_NUM = 0  # Σ u·K̃u  (K̃ = local ADR stiffness estimate, already divided by λ)
SUM_STIFF_DEN = 1  # Σ u·u
SUM_RESIDUAL = 2  # Σ |r_i V_i|²  (N²), r = unbalanced force density on free degrees of freedom
SUM_EXTERNAL = 3  # Σ |f_ext,i V_i|² (N²)
SUM_TOP_FORCE = 4  # reaction on the top platen (N, > 0 in compression)
SUM_BOTTOM_FORCE = 5  # reaction on the bottom platen (N, > 0 in compression)
SUM_TOP_CONTACTS = 6  # number of points held by the top platen
SUM_BOTTOM_CONTACTS = 7
SUM_COUNT = 8


@wp.struct
class BondFamily:
    """The model's bond-family geometry as one kernel argument (pd.model.Model; built once by
    :class:`pd.solver.SolverADR`): per point its grain, position, volume and 1/m_i, per slot
    the lattice offset and length (and both as one vec4 for the packed kernels), per grain and
    slot the lattice weight ω β V_j, per grain the lattice flag, horizon δ, spacing h,
    partial-volume flag and influence anisotropy."""

    point_grain: wp.array(dtype=wp.int32)
    point_x: wp.array(dtype=wp.vec3)
    point_volume: wp.array(dtype=wp.float32)
    point_inv_weighted_volume: wp.array(dtype=wp.float32)
    slot_offset: wp.array(dtype=wp.vec3)
    slot_length: wp.array(dtype=wp.float32)
    slot_offset_length: wp.array(dtype=wp.vec4)
    grain_slot_weight: wp.array(dtype=wp.float32)
    grain_lattice: wp.array(dtype=wp.int32)
    grain_horizon: wp.array(dtype=wp.float32)
    grain_spacing: wp.array(dtype=wp.float32)
    grain_partial_volume: wp.array(dtype=wp.int32)
    grain_influence_aniso: wp.array(dtype=wp.float32)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    float* p = sums.data + row * sums.shape[1] + col;
    const unsigned int mask = __activemask();
    if (mask == 0xffffffffu && __all_sync(mask, row == __shfl_sync(mask, row, 0))) {
        float v = value;
        for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(mask, v, o);
        if ((threadIdx.x & 31) == 0) atomicAdd(p, v);
    } else {
        atomicAdd(p, value);
    }
#else
    sums.data[row * sums.shape[1] + col] += value;
#endif
""")
def grain_sum_add(sums: wp.array2d(dtype=wp.float32), row: int, col: int, value: float):
    """sums[row, col] += value (contiguous ``sums``). CUDA: a full warp whose lanes share ``row``
    (one grain: its points are consecutive) adds its butterfly sum with one atomic, else one
    atomic per lane — 32× fewer same-address atomics on the per-grain ADR sums, which every
    point of a grain hits; the CPU runs a launch's threads in turn, so a plain add is exact."""
    ...


@wp.func
def influence_weight(xi: wp.vec3, length: float, horizon: float, spacing: float, partial_volume: int, aniso: float):
    """ω β: ω = 1 + a (n_x⁴ + n_y⁴ + n_z⁴ − 3/5), n = ξ/|ξ| (a: lattice-isotropy correction, see
    pd.model.lattice_isotropy_coefficient); β = (δ + h/2 − |ξ|)/h for |ξ| > δ − h/2, else 1."""
    n = xi / length
    w = 1.0 + aniso * (n[0] * n[0] * n[0] * n[0] + n[1] * n[1] * n[1] * n[1] + n[2] * n[2] * n[2] * n[2] - 0.6)
    if partial_volume != 0:
        if length > horizon - 0.5 * spacing:
            w = w * (horizon + 0.5 * spacing - length) / spacing
    return w


@wp.func
def bond_extension(xi: wp.vec3, eta: wp.vec3, length: float):
    """e = |ξ+η| − |ξ| without cancellation; exactly 0 for η = 0."""
    y = xi + eta
    ly = wp.length(y)
    return wp.dot(xi * 2.0 + eta, eta) / (ly + length)


@wp.func
def bond_force(
    xi: wp.vec3,
    length: float,
    w: float,
    eta: wp.vec3,
    intact: bool,
    a_ij: float,
    b_ij: float,
    c_contact: float,
    vj: float,
):
    """Force density of one bond on point i (eq. 1): intact, (t_ij + t_ji) M V_j with
    t_ij + t_ji = ω β V_j [a_ij |ξ| + b_ij e] along y = ξ + η, a_ij = (3K − 5G)(θ_i/m_i + θ_j/m_j),
    b_ij = 15G (1/m_i + 1/m_j); broken and in compression (e < 0), the contact force
    c_bb (e/|ξ|) V_j along y (``c_contact`` = κ c_bb, 0 = off); else 0."""
    y = xi + eta
    ly = wp.length(y)
    e = wp.dot(xi * 2.0 + eta, eta) / (ly + length)
    if intact:
        t = w * (a_ij * length + b_ij * e)
        return y * (t / wp.max(ly, 1.0e-30))
    if e < 0.0:
        return y * (c_contact * e / length * vj / wp.max(ly, 1.0e-30))
    return wp.vec3(0.0)


@wp.func
def adr_stiffness_term(u: wp.vec3, v: wp.vec3, f: wp.vec3, f_old: wp.vec3, lam: float, dt: float):
    """u·K̃u of one point, K̃_cc = −(f − f_old)_c/(λ Δt v_c) (the ADR local stiffness estimate,
    Kilic & Madenci 2010; components with v_c = 0 left out)."""
    num = float(0.0)
    for c in range(3):
        if v[c] != 0.0:
            num += u[c] * u[c] * (-(f[c] - f_old[c]) / (lam * dt * v[c]))
    return num


@wp.func
def adr_damping(num: float, den: float, damping_max: float):
    """c = 2 sqrt(uᵀK̃u / uᵀu), clipped to [0, c_max] (0 without a positive estimate)."""
    c = float(0.0)
    if num > 0.0 and den > 0.0:
        c = wp.min(2.0 * wp.sqrt(num / den), damping_max)
    return c


@wp.func
def adr_velocity(v: wp.vec3, f: wp.vec3, c: float, dt: float, lam: float):
    """v⁺ = ((2 − cΔt) v + 2Δt f/λ)/(2 + cΔt) (central-difference ADR update)."""
    return ((2.0 - c * dt) * v + f * (2.0 * dt / lam)) / (2.0 + c * dt)


@wp.func
def bond_strength_factor(i: int, j: int, seed: int, scatter: float):
    """1 + scatter·(2U − 1), U uniform from a hash of the unordered pair (i, j): the same for
    both halves of a bond, reproducible, no storage."""
    lo = wp.min(i, j)
    hi = wp.max(i, j)
    state = wp.rand_init(seed + lo * 7919, hi)
    return 1.0 + scatter * (2.0 * wp.randf(state) - 1.0)


@wp.func
def bond_vector(
    lattice: int,
    k: int,
    slot_offset: wp.array(dtype=wp.vec3),
    spacing: float,
    point_x: wp.array(dtype=wp.vec3),
    x_i: wp.vec3,
    j: int,
):
    """ξ = X_j − X_i: h · offset_k on a lattice grain (exact, no gather), else from positions."""
    if lattice != 0:
        return slot_offset[k] * spacing
    return point_x[j] - x_i


@wp.func
def bond_geometry(
    fam: BondFamily,
    lattice: int,
    k: int,
    g: int,
    slot_count: int,
    spacing: float,
    horizon: float,
    partial_volume: int,
    aniso: float,
    volume_j: float,
    x_i: wp.vec3,
    j: int,
):
    """ξ, |ξ| and ω β V_j of a bond: on a lattice grain from the model's slot tables (ξ = h ·
    offset_k, no gather, no influence-function evaluation), else from the positions."""
    if lattice != 0:
        return fam.slot_offset[k] * spacing, fam.slot_length[k] * spacing, fam.grain_slot_weight[g * slot_count + k]
    xi = fam.point_x[j] - x_i
    length = wp.length(xi)
    return xi, length, influence_weight(xi, length, horizon, spacing, partial_volume, aniso) * volume_j


@wp.func
def grain_family(fam: BondFamily, g: int):
    """(lattice flag, horizon δ, spacing h, partial-volume flag, influence anisotropy) of grain g."""
    return (
        fam.grain_lattice[g],
        fam.grain_horizon[g],
        fam.grain_spacing[g],
        fam.grain_partial_volume[g],
        fam.grain_influence_aniso[g],
    )


@wp.kernel
def max_stretch_ratio_kernel(
    # Model:
    slots: SlotTable,
    fam: BondFamily,
    grain_critical_stretch: wp.array(dtype=wp.float32),
    grain_active: wp.array(dtype=wp.int32),
    point_breakable: wp.array(dtype=wp.uint8),
    point_flaw: wp.array(dtype=wp.float32),
    grain_flaw: wp.array(dtype=wp.float32),
    # Data in:
    u: wp.array(dtype=wp.vec3),
    bond_intact: wp.array(dtype=wp.uint8),
    # Data out:
    grain_max_ratio: wp.array(dtype=wp.float32),
):
    """max over intact bonds of the grain of (e/|ξ|)/(s_c (1 + (φ_i + φ_j)/2)) (φ: the flaw field,
    0 without one)."""
    i = wp.tid()
    g = fam.point_grain[i]
    if grain_active[g] == 0:
        return
    if point_breakable[i] == wp.uint8(0):
        return
    lat = fam.grain_lattice[g]
    h = fam.grain_spacing[g]
    xi_ = fam.point_x[i]
    ui = u[i]
    r = float(0.0)
    for k in range(slots.slot_count):
        b = k * slots.slot_stride + i * slots.point_stride
        j = slots.bond_neighbor[b]
        if j < 0:
            continue
        if bond_intact[b] != wp.uint8(0) and point_breakable[j] != wp.uint8(0):
            xi = bond_vector(lat, k, fam.slot_offset, h, fam.point_x, xi_, j)
            length = wp.length(xi)
            e = bond_extension(xi, u[j] - ui, length)
            f = float(1.0)
            if grain_flaw[g] > 0.0:
                f = 1.0 + 0.5 * (point_flaw[i] + point_flaw[j])
            r = wp.max(r, e / (length * f))
    wp.atomic_max(grain_max_ratio, g, r / grain_critical_stretch[g])


@functools.lru_cache(maxsize=None)
def bond_kernels(
    max_registers: int = 0,
    lattice_only: bool = False,
    scatter: bool = True,
    fast_math: bool = False,
    packed: bool = False,
    dilatation_loads: str = "plain",
    force_loads: str = "plain",
):
    """(dilatation_kernel, force_kernel) that walk the bond slots of a point in order: per slot
    the neighbour index, intact flag and neighbour state are loaded (an empty slot, j < 0, reads
    point i and adds nothing), then the arithmetic. ``max_registers`` > 0 (one cap for both
    kernels, or a (dilatation, force) pair: each kernel is its own module) caps the registers per
    CUDA thread (``__maxnreg__``: more resident warps, maybe spills; the CPU ignores it). Pay only
    for what the model uses: ``lattice_only`` drops the unstructured-grain path of
    :func:`bond_geometry` (ξ from positions, influence function per bond; 15 registers per thread
    on sm_90), ``scatter`` = False the hashed bond-strength scatter (3 registers); the arithmetic
    of the paths kept is unchanged, so results are the same bit for bit. ``fast_math`` builds the
    pair with fast math (approximate division and square root, denormals flushed; on the CPU too,
    so :class:`pd.solver.SolverADR` asks for it on CUDA only): results then differ from the exact
    build by rounding. ``packed`` gathers the neighbour state with one 128-bit load
    (:func:`geometry.warp_funcs.load_vec4`) per bond: the dilatation kernel u_j from ``u4`` = (u, 0)
    (:func:`pack_displacement_kernel`, launched before it) and writes ``u_theta`` = (u, θ), from
    which the force kernel takes u_j and θ_j; with ``lattice_only`` a slot's offset and length
    come from the one vec4 table ``slot_offset_length``. The same floats reach the same
    arithmetic, so results are the same bit for bit; without ``packed`` the four arrays are not
    read (None is fine). ``dilatation_loads`` and ``force_loads`` (each one of
    :data:`pd.slot_kernels.SLOT_LOADS`, :func:`pd.slot_kernels.slot_reader`) say how each kernel
    reads a slot's neighbour index and intact flag; every combination gives the same results bit
    for bit; without a "compact_prefetch" kernel ``bond_delta`` is not read (None is fine). Every
    dilatation kernel clears a broken bond's bit in ``bond_intact_bits`` as well as its flag
    (:func:`pd.slot_kernels.break_slot`), so the kernels may mix modes."""
    for name, mode in (("dilatation_loads", dilatation_loads), ("force_loads", force_loads)):
        if mode not in SLOT_LOADS:
            raise ValueError(f"{name} = {mode!r}: allowed {SLOT_LOADS}")
    caps = tuple(max_registers) if isinstance(max_registers, (tuple, list)) else (max_registers, max_registers)
    if len(caps) != 2:
        raise ValueError(f"max_registers = {max_registers!r}: one cap or (dilatation, force)")

    def kernel_options(cap) -> dict:
        """wp.kernel options of one bond kernel (its own module: each kernel may take its own cap)."""
        opts = {"module": "unique", "enable_backward": False}
        if cap:
            opts["cuda_max_registers"] = int(cap)
        if fast_math:
            opts["module_options"] = {"fast_math": True}
        return opts

    dilatation_first, dilatation_slot, dilatation_next = slot_reader(dilatation_loads)
    force_first, force_slot, force_next = slot_reader(force_loads)

    @wp.func
    def slot_geometry(
        fam: BondFamily,
        lat: int,
        k: int,
        g: int,
        slot_count: int,
        h: float,
        delta: float,
        pv: int,
        aniso: float,
        vj: float,
        x_i: wp.vec3,
        j: int,
    ):
        """ξ, |ξ|, ω β V_j of slot k: :func:`bond_geometry`, or with ``lattice_only`` its
        lattice branch alone (no unstructured-grain path compiled in; with ``packed`` offset
        and length in one load from ``slot_offset_length``)."""
        if wp.static(lattice_only):
            if wp.static(packed):
                ol = load_vec4(fam.slot_offset_length, k)
                return (
                    wp.vec3(ol[0], ol[1], ol[2]) * h,
                    ol[3] * h,
                    load_f32(fam.grain_slot_weight, g * slot_count + k),
                )
            return (
                load_vec3(fam.slot_offset, k) * h,
                load_f32(fam.slot_length, k) * h,
                load_f32(fam.grain_slot_weight, g * slot_count + k),
            )
        return bond_geometry(fam, lat, k, g, slot_count, h, delta, pv, aniso, vj, x_i, j)

    @wp.kernel(**kernel_options(caps[0]))
    def dilatation_kernel(
        # Model:
        slots: SlotTable,
        fam: BondFamily,
        grain_critical_stretch: wp.array(dtype=wp.float32),
        grain_active: wp.array(dtype=wp.int32),
        allow_breaking: int,
        grain_break_factor: wp.array(dtype=wp.float32),
        point_breakable: wp.array(dtype=wp.uint8),
        grain_no_fail: wp.array(dtype=wp.int32),
        strength_scatter: float,
        seed: int,
        point_flaw: wp.array(dtype=wp.float32),  # φ_i of the flaw field: bond s_c × (1 + (φ_i + φ_j)/2)
        grain_flaw: wp.array(dtype=wp.float32),  # per grain max |φ| (0: no flaw field, point_flaw not read)
        # Data in:
        u: wp.array(dtype=wp.vec3),
        u4: wp.array(dtype=wp.vec4),  # (u, 0), gathered with ``packed``
        # Data out:
        bond_intact: wp.array(dtype=wp.uint8),  # read, and cleared where a bond breaks
        bond_intact_bits: wp.array(dtype=wp.uint32),  # bit k % 32 of word k // 32: slot k's flag, likewise
        dilatation: wp.array(dtype=wp.float32),
        damage: wp.array(dtype=wp.float32),
        grain_broken_bonds: wp.array(dtype=wp.int32),
        u_theta: wp.array(dtype=wp.vec4),  # (u, θ) for the force kernel's gathers, written with ``packed``
    ):
        """θ_i = (3/m_i) Σ_j μ ω β |ξ| e V_j after breaking bonds with e/|ξ| > s_c · factor_g
        (irreversible; factor_g = 1 except in the localised breaking rounds, where it is
        max(1, α · max stretch ratio)); bonds with an end flagged unbreakable (no-fail zone next
        to a platen) never break."""
        i = wp.tid()
        g = fam.point_grain[i]
        if grain_active[g] == 0:
            return
        lat, delta, h, pv, aniso = grain_family(fam, g)
        sc = grain_critical_stretch[g] * grain_break_factor[g]
        flaw_max = grain_flaw[g]
        flaw_i = float(0.0)
        if flaw_max > 0.0:
            flaw_i = point_flaw[i]
        # no bond breaks below this stretch (the smallest factor the scatter and the flaws allow)
        sc_floor = sc * (1.0 - strength_scatter) * (1.0 - flaw_max)
        brk_i = point_breakable[i] != wp.uint8(0) and allow_breaking != 0
        far_ends = brk_i and grain_no_fail[g] != 0  # some bond end may be unbreakable: read each
        xi_ = fam.point_x[i]
        ui = u[i]
        vj = fam.point_volume[i]  # every point of a grain has the volume h³ (pd.model): V_j = V_i, no gather
        slot_count = slots.slot_count
        acc = float(0.0)
        w_all = float(0.0)
        w_intact = float(0.0)
        nbroken = int(0)
        # slot read state (pd.slot_kernels.slot_reader): the prefetched index or delta and flag
        jr_next, flag_next = dilatation_first(slots, bond_intact, bond_intact_bits, i)
        for k in range(slot_count):
            j, bonded, flag = dilatation_slot(slots, bond_intact, i, k, jr_next, flag_next)
            if wp.static(packed):
                uj4 = load_vec4(u4, j)
                uj = wp.vec3(uj4[0], uj4[1], uj4[2])
            else:
                uj = load_vec3(u, j)
            # slot k's flag may be written below
            jr_next, flag_next = dilatation_next(slots, bond_intact, bond_intact_bits, i, k, jr_next, flag_next)
            brk_j = wp.uint8(1)
            if far_ends:  # uniform over a grain: no gather while bonds may not break or none is held
                brk_j = load_u8(point_breakable, j)
            if bonded:
                xi, length, w = slot_geometry(fam, lat, k, g, slot_count, h, delta, pv, aniso, vj, xi_, j)
                w_all += w
                if flag != wp.uint8(0):
                    e = bond_extension(xi, uj - ui, length)
                    breaks = False
                    if brk_i and brk_j != wp.uint8(0) and e > sc_floor * length:
                        scb = sc
                        if wp.static(scatter):
                            if strength_scatter > 0.0:
                                scb = sc * bond_strength_factor(i, j, seed, strength_scatter)
                        if flaw_max > 0.0:
                            scb = scb * (1.0 + 0.5 * (flaw_i + load_f32(point_flaw, j)))
                        breaks = e > scb * length
                    if breaks:
                        nbroken += 1
                        break_slot(slots, bond_intact, bond_intact_bits, i, k)
                    else:
                        acc += w * length * e
                        w_intact += w
        theta = 3.0 * fam.point_inv_weighted_volume[i] * acc
        dilatation[i] = theta
        if wp.static(packed):
            u_theta[i] = wp.vec4(ui[0], ui[1], ui[2], theta)
        if w_all > 0.0:
            damage[i] = 1.0 - w_intact / w_all
        if nbroken > 0:
            wp.atomic_add(grain_broken_bonds, g, nbroken)

    @wp.kernel(**kernel_options(caps[1]))
    def force_kernel(
        # Model:
        slots: SlotTable,
        fam: BondFamily,
        point_stiffness: wp.array(dtype=wp.float32),
        grain_bulk_modulus: wp.array(dtype=wp.float32),
        grain_shear_modulus: wp.array(dtype=wp.float32),
        grain_active: wp.array(dtype=wp.int32),
        mass_scale: float,
        dt: float,
        broken_contact: float,
        # Data in:
        forces: PointForceData,
        ramp: float,
        u: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        force_old: wp.array(dtype=wp.vec3),
        bond_intact: wp.array(dtype=wp.uint8),
        bond_intact_bits: wp.array(dtype=wp.uint32),  # bit k % 32 of word k // 32: slot k's flag
        dilatation: wp.array(dtype=wp.float32),
        u_theta: wp.array(dtype=wp.vec4),  # (u, θ) of the dilatation kernel, gathered with ``packed``
        # Data out:
        force: wp.array(dtype=wp.vec3),
        grain_sums: wp.array2d(dtype=wp.float32),
        sum_row0: int,
    ):
        """f_i = Σ_j μ (t_ij + t_ji) M V_j + b_i, t_ij = ω[(3K − 5G) θ_i/m_i |ξ| + 15G/m_i e] (eq. 1);
        adds Σ u K̃ u and Σ u u of the ADR damping estimate (K̃_ii = −(f − f_old)/(λ Δt v)).

        Broken bonds in compression (e < 0) keep a unilateral contact force
        κ c_bb (e/|ξ|) M V_j, c_bb = 18K/(π δ⁴) (bond-based micromodulus), κ = ``broken_contact``
        (0 = off): crushed material under a platen stays confined and transmits load instead of
        letting the platen pass through it (the short-range contact of PD codes, on the family)."""
        i = wp.tid()
        g = fam.point_grain[i]
        if grain_active[g] == 0:
            return
        lat, delta, h, pv, aniso = grain_family(fam, g)
        kk = grain_bulk_modulus[g]
        gg = grain_shear_modulus[g]
        ck = 3.0 * kk - 5.0 * gg
        cb = 15.0 * gg
        c_contact = broken_contact * 18.0 * kk / (3.14159265 * delta * delta * delta * delta)
        inv_mi = fam.point_inv_weighted_volume[i]
        ai = ck * dilatation[i] * inv_mi
        bi = cb * inv_mi
        xi_ = fam.point_x[i]
        ui = u[i]
        vj = fam.point_volume[i]  # V_j = V_i = h³ (one volume per grain, pd.model)
        slot_count = slots.slot_count
        f = wp.vec3(0.0)
        # slot read state (pd.slot_kernels.slot_reader): the prefetched index or delta and flag
        jr_next, flag_next = force_first(slots, bond_intact, bond_intact_bits, i)
        for k in range(slot_count):
            j, bonded, flag = force_slot(slots, bond_intact, i, k, jr_next, flag_next)
            intact = flag != wp.uint8(0)
            if wp.static(packed):
                pj = load_vec4(u_theta, j)
                uj = wp.vec3(pj[0], pj[1], pj[2])
                theta_j = pj[3]
            else:
                uj = load_vec3(u, j)
                theta_j = load_f32(dilatation, j)
            inv_mj = load_f32(fam.point_inv_weighted_volume, j)
            jr_next, flag_next = force_next(slots, bond_intact, bond_intact_bits, i, k, jr_next, flag_next)
            if bonded and (intact or c_contact > 0.0):
                xi, length, w = slot_geometry(fam, lat, k, g, slot_count, h, delta, pv, aniso, vj, xi_, j)
                f += bond_force(
                    xi, length, w, uj - ui, intact, ai + ck * theta_j * inv_mj, bi + cb * inv_mj, c_contact, vj
                )
        f += forces.force[i] * load_scale(forces, g, ramp)
        force[i] = f
        # ADR local stiffness estimate (Kilic & Madenci 2010)
        num = adr_stiffness_term(ui, v[i], f, force_old[i], mass_scale * point_stiffness[i], dt)
        grain_sum_add(grain_sums, sum_row0 + g, SUM_STIFF_NUM, num)
        grain_sum_add(grain_sums, sum_row0 + g, SUM_STIFF_DEN, wp.dot(ui, ui))

    return dilatation_kernel, force_kernel


@wp.kernel
def pack_displacement_kernel(
    # Data in:
    u: wp.array(dtype=wp.vec3),
    # Data out:
    u4: wp.array(dtype=wp.vec4),
):
    """u4 = (u, 0): the packed dilatation kernel's 128-bit neighbour gathers (``bond_kernels``
    with ``packed``)."""
    i = wp.tid()
    ui = u[i]
    u4[i] = wp.vec4(ui[0], ui[1], ui[2], 0.0)


@wp.func
def _platen_planes(platen: PlatenData, g: int, i: int, ramp: float):
    """Heights (m) at which the top and the bottom platen of grain g meet point i in this
    iteration: z_top − ramp · step − gap_top, z_bottom + ramp · step + gap_bottom."""
    return (
        platen.top0[g] - ramp * platen.step[g] - platen.gap_top[i],
        platen.bottom0[g] + ramp * platen.step[g] + platen.gap_bottom[i],
    )


@wp.func
def _platen_reaction(
    grain_sums: wp.array2d(dtype=wp.float32), row: int, col_force: int, col_count: int, fc: float, fc_sq: float
):
    """A point held by a platen: its reaction fc (N) into the platen's force column, fc² into
    the external-force sum and one held point into the platen's count column."""
    wp.atomic_add(grain_sums, row, col_force, fc)
    wp.atomic_add(grain_sums, row, SUM_EXTERNAL, fc_sq)
    wp.atomic_add(grain_sums, row, col_count, 1.0)


@wp.kernel
def adr_update_kernel(
    # Model:
    point_grain: wp.array(dtype=wp.int32),
    point_x: wp.array(dtype=wp.vec3),
    point_volume: wp.array(dtype=wp.float32),
    point_stiffness: wp.array(dtype=wp.float32),
    grain_point_start: wp.array(dtype=wp.int32),
    grain_active: wp.array(dtype=wp.int32),
    grain_count: int,
    mass_scale: float,
    dt: float,
    damping_max: float,
    # Data in:
    platen: PlatenData,  # per point gaps: the top (bottom) platen meets it at z_top − gap (z_bottom + gap)
    forces: PointForceData,
    ramp: float,
    u_in: wp.array(dtype=wp.vec3),
    v_in: wp.array(dtype=wp.vec3),
    force: wp.array(dtype=wp.vec3),
    sum_row0: int,
    sum_row_next: int,
    pack_u4: int,
    # Data out:
    u_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
    force_old: wp.array(dtype=wp.vec3),
    grain_sums: wp.array2d(dtype=wp.float32),
    u4: wp.array(dtype=wp.vec4),  # (u⁺, 0) for the next packed dilatation launch, written when pack_u4 != 0
):
    """ADR: c = 2 sqrt(uᵀK̃u/uᵀu) ∈ [0, c_max] per grain; v⁺ = ((2 − cΔt) v + 2Δt f/λ)/(2 + cΔt);
    u⁺ = u + Δt v⁺; ``pack_u4`` ≠ 0 also writes ``u4`` = (u⁺, 0), the packed dilatation kernel's
    gather array, so the next iteration needs no :func:`pack_displacement_kernel` launch. Platens: planes z = z_top, z_bottom moving by ``ramp · platen.step`` this
    load step; with platen.stiffness k_p = 0 points crossing a platen are held on it
    (frictionless, one-sided constraint), with k_p > 0 each penetrating point feels k_p·depth (N).
    A point with a platen gap (the surface points of the platen's contact patch,
    :class:`pd.loads.PlatenLoad`) meets that platen ``gap`` earlier: the platen is shaped to the
    grain over the patch, so contact over the whole patch starts at once."""
    i = wp.tid()
    g = point_grain[i]
    if i == grain_point_start[g]:
        for k in range(SUM_COUNT):
            grain_sums[sum_row_next + g, k] = 0.0
    if grain_active[g] == 0:
        return
    c = adr_damping(grain_sums[sum_row0 + g, SUM_STIFF_NUM], grain_sums[sum_row0 + g, SUM_STIFF_DEN], damping_max)
    vol = point_volume[i]
    kp = platen.stiffness[g]
    lam = mass_scale * (point_stiffness[i] + kp / vol)
    f = force[i]
    held = platen.active[g] != 0
    if held and kp > 0.0:
        # compliant platens: contact force k_p · penetration (N) on every penetrating point
        z0 = point_x[i][2] + u_in[i][2]
        ztop, zbot = _platen_planes(platen, g, i, ramp)
        if z0 > ztop:
            fc = kp * (z0 - ztop)
            f = f - wp.vec3(0.0, 0.0, fc / vol)
            _platen_reaction(grain_sums, sum_row0 + g, SUM_TOP_FORCE, SUM_TOP_CONTACTS, fc, fc * fc)
        elif z0 < zbot:
            fc = kp * (zbot - z0)
            f = f + wp.vec3(0.0, 0.0, fc / vol)
            _platen_reaction(grain_sums, sum_row0 + g, SUM_BOTTOM_FORCE, SUM_BOTTOM_CONTACTS, fc, fc * fc)
    vn = adr_velocity(v_in[i], f, c, dt, lam)
    un = u_in[i] + vn * dt
    r = f
    if held and kp <= 0.0:
        z = point_x[i][2] + un[2]
        ztop, zbot = _platen_planes(platen, g, i, ramp)
        if z > ztop:
            un = wp.vec3(un[0], un[1], ztop - point_x[i][2])
            vn = wp.vec3(vn[0], vn[1], 0.0)
            if f[2] > 0.0:
                r = wp.vec3(f[0], f[1], 0.0)
                _platen_reaction(
                    grain_sums, sum_row0 + g, SUM_TOP_FORCE, SUM_TOP_CONTACTS, f[2] * vol, f[2] * f[2] * vol * vol
                )
        elif z < zbot:
            un = wp.vec3(un[0], un[1], zbot - point_x[i][2])
            vn = wp.vec3(vn[0], vn[1], 0.0)
            if f[2] < 0.0:
                r = wp.vec3(f[0], f[1], 0.0)
                _platen_reaction(
                    grain_sums,
                    sum_row0 + g,
                    SUM_BOTTOM_FORCE,
                    SUM_BOTTOM_CONTACTS,
                    -f[2] * vol,
                    f[2] * f[2] * vol * vol,
                )
    b = forces.force[i] * (load_scale(forces, g, ramp) * vol)
    bb = wp.dot(b, b)
    if bb > 0.0:
        wp.atomic_add(grain_sums, sum_row0 + g, SUM_EXTERNAL, bb)
    grain_sum_add(grain_sums, sum_row0 + g, SUM_RESIDUAL, wp.dot(r, r) * vol * vol)
    u_out[i] = un
    v_out[i] = vn
    force_old[i] = f
    if pack_u4 != 0:
        u4[i] = wp.vec4(un[0], un[1], un[2], 0.0)
