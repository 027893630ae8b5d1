"""Warp kernels of the state-based PD solver with adaptive dynamic relaxation (ADR).

Point-parallel over the slot bond layout of :mod:`pd.model` (bond b = k · n + i: a warp's 32
threads read 32 consecutive neighbour indices and intact flags, coalesced), all grains in one
launch. Lattice grains take ξ = h · ``slot_offset[k]`` (no gather of X_j). Three launches per ADR
iteration: dilatation (+ bond breaking), force state (+ ADR stiffness sums), ADR update
(+ platen constraints, residual and reaction sums). Per-grain reductions are atomic adds
(warp-aggregated on CUDA, :func:`grain_sum_add`) into ``grain_sums[buffer * G + g, k]`` (three rotating buffers, so no host sync or memset is
needed inside the loop); the row layout is given by the ``SUM_*`` constants.

Intact flags are updated in place (a bond's flag is written only when it breaks).

Packed loads (``bond_kernels(packed=True)``, ``ADROptions.packed_loads``): the neighbour state
is gathered as vec4 with one 128-bit load per bond (:func:`load_vec4`): u_j from ``u4`` = (u, 0)
(written by the previous iteration's ADR update, or by :func:`pack_displacement_kernel` when
u changed otherwise: ``SolverADR`` tracks it with ``State.u_version``), u_j and θ_j from
``u_theta`` = (u, θ) written by the dilatation kernel; lattice slot offsets and lengths from one
vec4 table. Same floats, same arithmetic: the same results bit for bit.

Compact slots (``bond_kernels(compact=True)``, ``ADROptions.compact_slots``): a slot's neighbour
comes from a 16-bit delta d = j − i, four slots to a 64-bit word (:func:`pack_deltas_kernel`,
built once by the solver; 0 = empty slot), and its intact flag from the bit mask
``State.bond_intact_bits`` (one uint32 per 32 slots): a word load every 4th and every 32nd slot
instead of an int32 and a uint8 load per slot (2 + 1/8 streamed bytes per slot instead of 5).
Word w of point i sits at w · s_w + i · p_w (:meth:`pd.model.Model.slot_word_layout`). The
flags ``bond_intact`` stay the reference for every other reader: every dilatation kernel, compact
or not, clears both the flag and the bit of a bond it breaks (:func:`break_slot`), so the mask is
never stale; code that rewrites ``bond_intact`` itself calls ``State.sync_intact_bits``. Same
neighbours and flags, same arithmetic: the same results bit for bit. "compact_prefetch" reads
the same arrays slot by slot instead of word by word (:func:`load_delta`, :func:`load_bit`), slot
k + 1's during slot k.

Bond kinematics (float32, exact zero for zero displacement):
  ξ = X_j − X_i, η = u_j − u_i, e = |ξ+η| − |ξ| = (2ξ + η)·η / (|ξ+η| + |ξ|).
"""
from __future__ import annotations

import functools

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})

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


# Unchecked loads of contiguous 1-D arrays for the bond loops: ``a.data[i]`` is one 32 × 32 → 64-bit
# multiply-add per address, where ``a[i]`` also wraps negative indices and multiplies a 64-bit
# byte stride (about 7 more instructions per load in the PTX; the bond kernels are issue-bound,
# ncu on an H100: 67 % SM throughput against 26 % of DRAM bandwidth). Only for arrays that
# :class:`pd.solver.SolverADR` checks to be contiguous, with 0 ≤ i < len(a).
@wp.func_native("return a.data[i];")
def load_i32(a: wp.array(dtype=wp.int32), i: int) -> int:
    """a[i] of a contiguous int32 array, no index wrap."""
    ...


@wp.func_native("return a.data[i];")
def load_u8(a: wp.array(dtype=wp.uint8), i: int) -> wp.uint8:
    """a[i] of a contiguous uint8 array, no index wrap."""
    ...


@wp.func_native("return a.data[i];")
def load_f32(a: wp.array(dtype=wp.float32), i: int) -> float:
    """a[i] of a contiguous float32 array, no index wrap."""
    ...


@wp.func_native("return a.data[i];")
def load_vec3(a: wp.array(dtype=wp.vec3), i: int) -> wp.vec3:
    """a[i] of a contiguous vec3 array, no index wrap."""
    ...


# 128-bit loads for the packed bond kernels (``bond_kernels(packed=True)``): a vec4 (16 B,
# 16-byte aligned, which :class:`pd.solver.SolverADR` checks) is one LDG.128 through the
# read-only cache on CUDA, where a vec3 is three 32-bit loads. Only for arrays not written
# during the launch (``__ldg``).
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const float4 t = __ldg(reinterpret_cast<const float4*>(a.data) + i);
    return wp::vec4(t.x, t.y, t.z, t.w);
#else
    return a.data[i];
#endif
""")
def load_vec4(a: wp.array(dtype=wp.vec4), i: int) -> wp.vec4:
    """a[i] of a contiguous, 16-byte aligned, read-only vec4 array, no index wrap (CUDA: one
    128-bit read-only load)."""
    ...


@wp.func
def load_slot(bond_neighbor: wp.array(dtype=wp.int32), bond_intact: wp.array(dtype=wp.uint8), b: int):
    """(neighbour index, intact flag) of bond slot b (unchecked loads)."""
    return load_i32(bond_neighbor, b), load_u8(bond_intact, b)


# Compact slots (``bond_kernels(compact=True)``): 16-bit neighbour deltas four to a 64-bit word,
# intact bits 32 to a 32-bit word (module doc).
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (wp::uint64)__ldg(reinterpret_cast<const unsigned long long*>(a.data) + i);
#else
    return a.data[i];
#endif
""")
def load_u64(a: wp.array(dtype=wp.uint64), i: int) -> wp.uint64:
    """a[i] of a contiguous, read-only uint64 array, no index wrap (CUDA: one 64-bit read-only
    load)."""
    ...


@wp.func_native("return a.data[i];")
def load_u32(a: wp.array(dtype=wp.uint32), i: int) -> wp.uint32:
    """a[i] of a contiguous uint32 array, no index wrap (a coherent load: the dilatation kernel
    writes the intact bits it reads)."""
    ...


@wp.func_native("return (int)(short)(unsigned short)(w >> (16 * q));")
def word_delta(w: wp.uint64, q: int) -> int:
    """The signed 16-bit field q ∈ {0, 1, 2, 3} of a delta word (bits 16q … 16q + 15, sign-extended)."""
    ...


@wp.func_native("return w | ((wp::uint64)(unsigned short)d << (16 * q));")
def word_with_delta(w: wp.uint64, d: int, q: int) -> wp.uint64:
    """w with d (−32768 ≤ d ≤ 32767, as 16 bits) or-ed into field q of a delta word (field q zero)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (int)__ldg(reinterpret_cast<const short*>(a.data) + 4 * i + q);
#else
    return (int)reinterpret_cast<const short*>(a.data)[4 * i + q];
#endif
""")
def load_delta(a: wp.array(dtype=wp.uint64), i: int, q: int) -> int:
    """Field q of delta word a[i] alone (:func:`word_delta` of a[i], q by q: one 16-bit
    read-only load of a contiguous array, little-endian words as on CUDA and x86/ARM hosts)."""
    ...


@wp.func_native("return (wp::uint8)((reinterpret_cast<const unsigned char*>(a.data)[4 * i + (q >> 3)] >> (q & 7)) & 1u);")
def load_bit(a: wp.array(dtype=wp.uint32), i: int, q: int) -> wp.uint8:
    """Bit q ∈ [0, 32) of intact word a[i] as 0 or 1 (:func:`word_bit` of a[i]) from one byte
    load of a contiguous array (little-endian words)."""
    ...


@wp.func_native("return (wp::uint8)((w >> q) & 1u);")
def word_bit(w: wp.uint32, q: int) -> wp.uint8:
    """Bit q ∈ [0, 32) of an intact word as 0 or 1."""
    ...


@wp.func_native("return w & ~(1u << q);")
def word_without_bit(w: wp.uint32, q: int) -> wp.uint32:
    """w with bit q ∈ [0, 32) cleared."""
    ...


@wp.func
def load_compact_words(bond_delta: wp.array(dtype=wp.uint64), bond_intact_bits: wp.array(dtype=wp.uint32),
                       slot_stride: int, delta_point_stride: int, bits_point_stride: int, i: int, k: int, kc: int,
                       delta_word: wp.uint64, intact_word: wp.uint32):
    """(delta word, intact word) for slot k of point i (read at kc = min(k, last slot)): each
    reloaded where slot k starts one (k % 4 = 0, k % 32 = 0), else the ones passed in."""
    if (k & 3) == 0:
        delta_word = load_u64(bond_delta, (kc >> 2) * slot_stride + i * delta_point_stride)
    if (k & 31) == 0:
        intact_word = load_u32(bond_intact_bits, (kc >> 5) * slot_stride + i * bits_point_stride)
    return delta_word, intact_word


@wp.func
def compact_slot(delta_word: wp.uint64, intact_word: wp.uint32, i: int, kc: int):
    """(neighbour j, slot holds a bond, intact flag) of slot kc of point i from its words: an
    empty slot (d = 0) gives j = i, as :func:`load_slot`'s callers take it."""
    d = word_delta(delta_word, kc & 3)
    return i + d, d != 0, word_bit(intact_word, kc & 31)


@wp.func
def break_slot(bond_intact: wp.array(dtype=wp.uint8), bond_intact_bits: wp.array(dtype=wp.uint32), slot_stride: int,
               point_stride: int, bits_point_stride: int, i: int, k: int):
    """μ = 0 for slot k of point i: its flag and its bit of ``bond_intact_bits`` (read-modify-
    write without atomics: only point i's thread writes point i's words)."""
    bond_intact[k * slot_stride + i * point_stride] = wp.uint8(0)
    w = (k >> 5) * slot_stride + i * bits_point_stride
    bond_intact_bits[w] = word_without_bit(bond_intact_bits[w], k & 31)


@wp.kernel
def pack_deltas_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    slot_count: int,
    bond_neighbor: wp.array(dtype=wp.int32),
    delta_point_stride: int,
    # Out:
    bond_delta: wp.array(dtype=wp.uint64),
    delta_overflow: wp.array(dtype=wp.int32),
):
    """Delta word w of point i (2-D launch over words × points): d = j − i of slots 4w … 4w + 3
    in 16 bits each, 0 for an empty slot and past ``slot_count``; ``delta_overflow[0]`` gets the
    largest |d| > 32767 (0: every delta fits)."""
    w, i = wp.tid()
    word = wp.uint64(0)
    for q in range(4):
        k = 4 * w + q
        if k < slot_count:
            j = bond_neighbor[k * slot_stride + i * point_stride]
            if j >= 0:
                d = j - i
                if d > 32767 or d < -32767:
                    wp.atomic_max(delta_overflow, 0, wp.abs(d))
                word = word_with_delta(word, d, q)
    bond_delta[w * slot_stride + i * delta_point_stride] = word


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
def bond_force(xi: wp.vec3, length: float, w: float, eta: wp.vec3, intact: bool, a_ij: float, b_ij: float,
               c_contact: float, vj: float):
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
def bond_vector(lattice: int, k: int, slot_offset: wp.array(dtype=wp.vec3), spacing: float,
                point_x: wp.array(dtype=wp.vec3), x_i: wp.vec3, j: int):
    """ξ = X_j − X_i: h · offset_k on a lattice grain (exact, no gather), else from positions."""
    if lattice != 0:
        return slot_offset[k] * spacing
    return point_x[j] - x_i


@wp.func
def bond_geometry(lattice: int, k: int, g: int, slot_count: int, slot_offset: wp.array(dtype=wp.vec3),
                  slot_length: wp.array(dtype=wp.float32), grain_slot_weight: wp.array(dtype=wp.float32),
                  spacing: float, horizon: float, partial_volume: int, aniso: float, volume_j: float,
                  point_x: wp.array(dtype=wp.vec3), x_i: wp.vec3, j: int):
    """ξ, |ξ| and ω β V_j of a bond: on a lattice grain from the model's slot tables (ξ = h ·
    offset_k, no gather, no influence-function evaluation), else from the positions."""
    if lattice != 0:
        return slot_offset[k] * spacing, slot_length[k] * spacing, grain_slot_weight[g * slot_count + k]
    xi = point_x[j] - x_i
    length = wp.length(xi)
    return xi, length, influence_weight(xi, length, horizon, spacing, partial_volume, aniso) * volume_j


@wp.kernel
def max_stretch_ratio_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    slot_count: int,
    point_grain: wp.array(dtype=wp.int32),
    point_x: wp.array(dtype=wp.vec3),
    bond_neighbor: wp.array(dtype=wp.int32),
    slot_offset: wp.array(dtype=wp.vec3),
    grain_lattice: wp.array(dtype=wp.int32),
    grain_spacing: wp.array(dtype=wp.float32),
    grain_critical_stretch: wp.array(dtype=wp.float32),
    grain_active: wp.array(dtype=wp.int32),
    point_breakable: wp.array(dtype=wp.uint8),
    point_flaw: wp.array(dtype=wp.float32),
    grain_flaw: wp.array(dtype=wp.float32),
    # State in:
    u: wp.array(dtype=wp.vec3),
    bond_intact: wp.array(dtype=wp.uint8),
    # State out:
    grain_max_ratio: wp.array(dtype=wp.float32),
):
    """max over intact bonds of the grain of (e/|ξ|)/(s_c (1 + (φ_i + φ_j)/2)) (φ: the flaw field,
    0 without one)."""
    i = wp.tid()
    g = point_grain[i]
    if grain_active[g] == 0:
        return
    if point_breakable[i] == wp.uint8(0):
        return
    lat = grain_lattice[g]
    h = grain_spacing[g]
    xi_ = point_x[i]
    ui = u[i]
    r = float(0.0)
    for k in range(slot_count):
        b = k * slot_stride + i * point_stride
        j = bond_neighbor[b]
        if j < 0:
            continue
        if bond_intact[b] != wp.uint8(0) and point_breakable[j] != wp.uint8(0):
            xi = bond_vector(lat, k, slot_offset, h, point_x, xi_, j)
            length = wp.length(xi)
            e = bond_extension(xi, u[j] - ui, length)
            f = float(1.0)
            if grain_flaw[g] > 0.0:
                f = 1.0 + 0.5 * (point_flaw[i] + point_flaw[j])
            r = wp.max(r, e / (length * f))
    wp.atomic_max(grain_max_ratio, g, r / grain_critical_stretch[g])


#: slot unrolling factors of the bond kernels (``ADROptions.slot_unroll``)
SLOT_UNROLLS = (1, 2, 4, 8)

#: how a bond kernel reads a slot's neighbour index and intact flag (``bond_kernels``)
SLOT_LOADS = ("plain", "prefetch", "compact", "compact_prefetch")
#: the modes that read compact slots (``bond_delta``, ``bond_intact_bits``)
COMPACT_SLOT_LOADS = ("compact", "compact_prefetch")
#: the software-pipelined modes (slot k + 1's loads during slot k; ``slot_unroll`` = 1 only)
PREFETCH_SLOT_LOADS = ("prefetch", "compact_prefetch")


@functools.lru_cache(maxsize=None)
def bond_kernels(slot_unroll: int, max_registers: int = 0, lattice_only: bool = False, scatter: bool = True,
                 fast_math: bool = False, packed: bool = False, dilatation_loads: str = "plain",
                 force_loads: str = "plain"):
    """(dilatation_kernel, force_kernel) that walk the bond slots of a point ``slot_unroll`` at a
    time: each group first loads every slot's neighbour index, intact flag and neighbour state
    (an empty slot, j < 0, or one past ``slot_count`` reads point i and adds nothing), then does the
    arithmetic. A GPU thread then has ``slot_unroll`` independent gathers in flight instead of one
    dependent chain per bond; results are bit for bit those of ``slot_unroll`` = 1 (same order of
    the sums). Bond breaking writes its flags after the group's loads. ``max_registers`` > 0
    (one cap for both kernels, or a (dilatation, force) pair: each kernel is its own module) caps
    the registers per CUDA thread (``__maxnreg__``: more resident warps, maybe spills; the
    CPU ignores it). Pay only for what the model uses: ``lattice_only`` drops the
    unstructured-grain path of :func:`bond_geometry` (ξ from positions, influence function per
    bond; 15 registers per thread on sm_90), ``scatter`` = False the hashed bond-strength
    scatter (3 registers); the arithmetic of the paths kept is unchanged, so results are the same
    bit for bit. ``fast_math`` builds the pair with fast math (approximate division and square
    root, denormals flushed; on the CPU too, so :class:`pd.solver.SolverADR` asks for it on CUDA
    only): results then differ from the exact build by rounding. ``packed`` gathers the
    neighbour state with one 128-bit load (:func:`load_vec4`) per bond: the dilatation kernel
    u_j from ``u4`` = (u, 0) (:func:`pack_displacement_kernel`, launched before it) and writes
    ``u_theta`` = (u, θ), from which the force kernel takes u_j and θ_j; with ``lattice_only``
    a slot's offset and length come from the one vec4 table ``slot_offset_length``. The same
    floats reach the same arithmetic, so results are the same bit for bit; without ``packed``
    the four arrays are not read (None is fine). ``dilatation_loads`` and ``force_loads`` (each
    one of :data:`SLOT_LOADS`) say how each kernel reads a slot's neighbour index and intact
    flag: "plain", one int32 and one uint8 load per slot (``bond_neighbor``, ``bond_intact``);
    "prefetch", the same loads of slot k + 1 issued while slot k's neighbour is gathered
    (software pipelining, 2 registers; ``slot_unroll`` = 1 only); "compact", the neighbour from
    the 16-bit deltas ``bond_delta`` (:func:`pack_deltas_kernel`; a 64-bit word load every 4th
    slot) and the flag from ``bond_intact_bits`` (a 32-bit word every 32nd slot; module doc);
    "compact_prefetch", the same arrays read like "prefetch": slot k + 1's 16-bit delta and the
    byte of its bit loaded during slot k (:func:`load_delta`, :func:`load_bit`; no word held in
    registers; ``slot_unroll`` = 1 only). The same neighbours and flags reach the same arithmetic, so every combination gives the
    same results bit for bit; without a compact kernel ("compact", "compact_prefetch")
    ``bond_delta`` is not read (None is fine). Every dilatation kernel clears a broken bond's bit in ``bond_intact_bits`` as well
    as its flag (:func:`break_slot`), so the kernels may mix modes."""
    if slot_unroll not in SLOT_UNROLLS:
        raise ValueError(f"slot_unroll = {slot_unroll!r}: allowed {SLOT_UNROLLS}")
    for name, mode in (("dilatation_loads", dilatation_loads), ("force_loads", force_loads)):
        if mode not in SLOT_LOADS:
            raise ValueError(f"{name} = {mode!r}: allowed {SLOT_LOADS}")
        if mode in PREFETCH_SLOT_LOADS and slot_unroll != 1:
            raise ValueError(f"{name} = {mode!r} needs slot_unroll = 1, got {slot_unroll!r}")
    d_prefetch = dilatation_loads in PREFETCH_SLOT_LOADS
    d_compact = dilatation_loads in COMPACT_SLOT_LOADS
    f_prefetch = force_loads in PREFETCH_SLOT_LOADS
    f_compact = force_loads in COMPACT_SLOT_LOADS
    U = int(slot_unroll)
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

    def slot_reader(compact: bool, prefetch: bool):
        """A kernel's slot reads in its slot-load mode: three functions over one read state
        (``jr_next``, ``flag_next``: the prefetch modes' next slot — "prefetch" its index and flag,
        "compact_prefetch" its delta d = j − i and intact bit; ``delta_word``, ``intact_word``:
        "compact"'s current words):

        - ``first_slot(...)``: the state before slot 0 (the prefetch modes load slot 0's);
        - ``read_slot(...)``: slot k of point i: (neighbour j — i for an empty slot —, slot holds a
          bond, intact flag, delta word, intact word). "compact": from the words, reloaded
          where slot k starts one (k % 4 = 0, k % 32 = 0, :func:`load_compact_words`);
          the prefetch modes: from the state alone, no load; "plain": :func:`load_slot`. Slots
          past the last (slot_unroll > 1) read the last one;
        - ``next_slot(...)``: after slot k's neighbour gather was issued, the state for slot
          k + 1: "prefetch" loads its index and flag, "compact_prefetch" its 16-bit delta and
          its bit's byte (:func:`load_delta`, :func:`load_bit`: no word kept live, one register
          each), so no load is on the chain slot → neighbour → gather; the other modes pass it
          on. Slot k's flag may still be written after ``next_slot`` (bond breaking): only slot
          k + 1's value is taken from what was read."""

        @wp.func
        def first_slot(bond_neighbor: wp.array(dtype=wp.int32), bond_intact: wp.array(dtype=wp.uint8),
                       bond_delta: wp.array(dtype=wp.uint64), bond_intact_bits: wp.array(dtype=wp.uint32),
                       slot_stride: int, point_stride: int, delta_point_stride: int, bits_point_stride: int, i: int):
            jr_next, flag_next = int(-1), wp.uint8(0)
            delta_word, intact_word = wp.uint64(0), wp.uint32(0)
            if wp.static(prefetch and compact):
                jr_next = load_delta(bond_delta, i * delta_point_stride, 0)
                flag_next = load_bit(bond_intact_bits, i * bits_point_stride, 0)
            if wp.static(prefetch and not compact):
                jr_next, flag_next = load_slot(bond_neighbor, bond_intact, i * point_stride)
            return jr_next, flag_next, delta_word, intact_word

        @wp.func
        def read_slot(bond_neighbor: wp.array(dtype=wp.int32), bond_intact: wp.array(dtype=wp.uint8),
                      bond_delta: wp.array(dtype=wp.uint64), bond_intact_bits: wp.array(dtype=wp.uint32),
                      slot_stride: int, point_stride: int, delta_point_stride: int, bits_point_stride: int,
                      last: int, i: int, k: int, delta_word: wp.uint64, intact_word: wp.uint32, jr_next: int,
                      flag_next: wp.uint8):
            if wp.static(compact and prefetch):  # jr_next: the delta d = j − i
                return i + jr_next, jr_next != 0, flag_next, delta_word, intact_word
            if wp.static(compact):
                kc = k  # slot_unroll 1: k ≤ last
                if wp.static(U > 1):
                    kc = wp.min(k, last)
                dw, iw = load_compact_words(bond_delta, bond_intact_bits, slot_stride, delta_point_stride,
                                            bits_point_stride, i, k, kc, delta_word, intact_word)
                j, bonded, flag = compact_slot(dw, iw, i, kc)
                return j, bonded, flag, dw, iw
            else:
                jr = jr_next
                flag = flag_next
                if wp.static(not prefetch):
                    jr, flag = load_slot(bond_neighbor, bond_intact, wp.min(k, last) * slot_stride + i * point_stride)
                return wp.where(jr < 0, i, jr), jr >= 0, flag, delta_word, intact_word

        @wp.func
        def next_slot(bond_neighbor: wp.array(dtype=wp.int32), bond_intact: wp.array(dtype=wp.uint8),
                      bond_delta: wp.array(dtype=wp.uint64), bond_intact_bits: wp.array(dtype=wp.uint32),
                      slot_stride: int, point_stride: int, delta_point_stride: int, bits_point_stride: int,
                      last: int, i: int, k: int, delta_word: wp.uint64, intact_word: wp.uint32, jr_next: int,
                      flag_next: wp.uint8):
            jr, flag, dw, iw = jr_next, flag_next, delta_word, intact_word
            if wp.static(prefetch and compact):
                kn = wp.min(k + 1, last)
                jr = load_delta(bond_delta, (kn >> 2) * slot_stride + i * delta_point_stride, kn & 3)
                flag = load_bit(bond_intact_bits, (kn >> 5) * slot_stride + i * bits_point_stride, kn & 31)
            if wp.static(prefetch and not compact):
                jr, flag = load_slot(bond_neighbor, bond_intact, wp.min(k + 1, last) * slot_stride + i * point_stride)
            return jr, flag, dw, iw

        return first_slot, read_slot, next_slot

    dilatation_first, dilatation_slot, dilatation_next = slot_reader(d_compact, d_prefetch)
    force_first, force_slot, force_next = slot_reader(f_compact, f_prefetch)

    @wp.func
    def slot_geometry(lat: int, k: int, g: int, slot_count: int, slot_offset: wp.array(dtype=wp.vec3),
                      slot_length: wp.array(dtype=wp.float32), slot_offset_length: wp.array(dtype=wp.vec4),
                      grain_slot_weight: wp.array(dtype=wp.float32), h: float, delta: float, pv: int, aniso: float,
                      vj: float, point_x: wp.array(dtype=wp.vec3), x_i: wp.vec3, j: int):
        """ξ, |ξ|, ω β V_j of slot k: :func:`bond_geometry`, or with ``lattice_only`` its
        lattice branch alone (no unstructured-grain path compiled in; with ``packed`` offset
        and length in one load from ``slot_offset_length``)."""
        if wp.static(lattice_only):
            if wp.static(packed):
                ol = load_vec4(slot_offset_length, k)
                return (wp.vec3(ol[0], ol[1], ol[2]) * h, ol[3] * h,
                        load_f32(grain_slot_weight, g * slot_count + k))
            return (load_vec3(slot_offset, k) * h, load_f32(slot_length, k) * h,
                    load_f32(grain_slot_weight, g * slot_count + k))
        return bond_geometry(lat, k, g, slot_count, slot_offset, slot_length, grain_slot_weight, h, delta, pv,
                             aniso, vj, point_x, x_i, j)

    @wp.kernel(**kernel_options(caps[0]))
    def dilatation_kernel(
        # Model:
        slot_stride: int,
        point_stride: int,
        slot_count: int,
        point_grain: wp.array(dtype=wp.int32),
        point_x: wp.array(dtype=wp.vec3),
        point_volume: wp.array(dtype=wp.float32),
        point_inv_weighted_volume: wp.array(dtype=wp.float32),
        bond_neighbor: wp.array(dtype=wp.int32),
        bond_delta: wp.array(dtype=wp.uint64),  # 16-bit j − i, four slots a word, read with ``compact``
        delta_point_stride: int,
        bits_point_stride: int,
        slot_offset: wp.array(dtype=wp.vec3),
        slot_length: wp.array(dtype=wp.float32),
        slot_offset_length: wp.array(dtype=wp.vec4),  # (slot_offset, slot_length), read with ``packed``
        grain_slot_weight: wp.array(dtype=wp.float32),
        grain_lattice: wp.array(dtype=wp.int32),
        grain_horizon: wp.array(dtype=wp.float32),
        grain_spacing: wp.array(dtype=wp.float32),
        grain_partial_volume: wp.array(dtype=wp.int32),
        grain_influence_aniso: wp.array(dtype=wp.float32),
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
        # State in:
        u: wp.array(dtype=wp.vec3),
        u4: wp.array(dtype=wp.vec4),  # (u, 0), gathered with ``packed``
        # State in/out:
        bond_intact: wp.array(dtype=wp.uint8),
        bond_intact_bits: wp.array(dtype=wp.uint32),  # bit k % 32 of word k // 32: slot k's flag, read with ``compact``
        # State out:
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
        g = point_grain[i]
        if grain_active[g] == 0:
            return
        lat = grain_lattice[g]
        delta = grain_horizon[g]
        h = grain_spacing[g]
        pv = grain_partial_volume[g]
        aniso = grain_influence_aniso[g]
        sc = grain_critical_stretch[g] * grain_break_factor[g]
        flaw_max = grain_flaw[g]
        flaw_i = float(0.0)
        if flaw_max > 0.0:
            flaw_i = point_flaw[i]
        # no bond breaks below this stretch (the smallest factor the scatter and the flaws allow)
        sc_floor = sc * (1.0 - strength_scatter) * (1.0 - flaw_max)
        brk_i = point_breakable[i] != wp.uint8(0) and allow_breaking != 0
        far_ends = brk_i and grain_no_fail[g] != 0  # some bond end may be unbreakable: read each
        xi_ = point_x[i]
        ui = u[i]
        vj = point_volume[i]  # every point of a grain has the volume h³ (pd.model): V_j = V_i, no gather
        last = slot_count - 1
        acc = float(0.0)
        w_all = float(0.0)
        w_intact = float(0.0)
        nbroken = int(0)
        # slot read state (slot_reader): the prefetched index and flag, the compact modes' words
        jr_next, flag_next, delta_word, intact_word = dilatation_first(
            bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride, delta_point_stride,
            bits_point_stride, i)
        for k0 in range(0, slot_count, wp.static(U)):
            broke = int(0)  # bit q: slot k0 + q breaks now
            for q in range(wp.static(U)):
                k = k0 + q
                j, bonded, flag, delta_word, intact_word = dilatation_slot(
                    bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride,
                    delta_point_stride, bits_point_stride, last, i, k, delta_word, intact_word, jr_next, flag_next)
                if wp.static(packed):
                    uj4 = load_vec4(u4, j)
                    uj = wp.vec3(uj4[0], uj4[1], uj4[2])
                else:
                    uj = load_vec3(u, j)
                jr_next, flag_next, delta_word, intact_word = dilatation_next(  # slot k's flag may be written below
                    bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride, delta_point_stride,
                    bits_point_stride, last, i, k, delta_word, intact_word, jr_next, flag_next)
                brk_j = wp.uint8(1)
                if far_ends:  # uniform over a grain: no gather while bonds may not break or none is held
                    brk_j = load_u8(point_breakable, j)
                if k < slot_count and bonded:
                    xi, length, w = slot_geometry(lat, k, g, slot_count, slot_offset, slot_length, slot_offset_length,
                                                  grain_slot_weight, h, delta, pv, aniso, vj, point_x, xi_, j)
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
                            broke = broke | (1 << q)
                            nbroken += 1
                        else:
                            acc += w * length * e
                            w_intact += w
            if broke != 0:
                for q in range(wp.static(U)):
                    if (broke >> q) & 1 != 0:
                        break_slot(bond_intact, bond_intact_bits, slot_stride, point_stride, bits_point_stride, i, k0 + q)
        theta = 3.0 * point_inv_weighted_volume[i] * acc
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
        slot_stride: int,
        point_stride: int,
        slot_count: int,
        point_grain: wp.array(dtype=wp.int32),
        point_x: wp.array(dtype=wp.vec3),
        point_volume: wp.array(dtype=wp.float32),
        point_inv_weighted_volume: wp.array(dtype=wp.float32),
        point_stiffness: wp.array(dtype=wp.float32),
        bond_neighbor: wp.array(dtype=wp.int32),
        bond_delta: wp.array(dtype=wp.uint64),  # 16-bit j − i, four slots a word, read with ``compact``
        delta_point_stride: int,
        bits_point_stride: int,
        slot_offset: wp.array(dtype=wp.vec3),
        slot_length: wp.array(dtype=wp.float32),
        slot_offset_length: wp.array(dtype=wp.vec4),  # (slot_offset, slot_length), read with ``packed``
        grain_slot_weight: wp.array(dtype=wp.float32),
        grain_lattice: wp.array(dtype=wp.int32),
        grain_horizon: wp.array(dtype=wp.float32),
        grain_spacing: wp.array(dtype=wp.float32),
        grain_partial_volume: wp.array(dtype=wp.int32),
        grain_influence_aniso: wp.array(dtype=wp.float32),
        grain_bulk_modulus: wp.array(dtype=wp.float32),
        grain_shear_modulus: wp.array(dtype=wp.float32),
        grain_active: wp.array(dtype=wp.int32),
        mass_scale: float,
        dt: float,
        broken_contact: float,
        # Loads:
        ext_force: wp.array(dtype=wp.vec3),
        ext_scale0: wp.array(dtype=wp.float32),
        ext_dscale: wp.array(dtype=wp.float32),
        ramp: float,
        # State in:
        u: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        force_old: wp.array(dtype=wp.vec3),
        bond_intact: wp.array(dtype=wp.uint8),
        bond_intact_bits: wp.array(dtype=wp.uint32),  # bit k % 32 of word k // 32: slot k's flag, read with ``compact``
        dilatation: wp.array(dtype=wp.float32),
        u_theta: wp.array(dtype=wp.vec4),  # (u, θ) of the dilatation kernel, gathered with ``packed``
        # State out:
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
        g = point_grain[i]
        if grain_active[g] == 0:
            return
        lat = grain_lattice[g]
        delta = grain_horizon[g]
        h = grain_spacing[g]
        pv = grain_partial_volume[g]
        aniso = grain_influence_aniso[g]
        kk = grain_bulk_modulus[g]
        gg = grain_shear_modulus[g]
        ck = 3.0 * kk - 5.0 * gg
        cb = 15.0 * gg
        c_contact = broken_contact * 18.0 * kk / (3.14159265 * delta * delta * delta * delta)
        inv_mi = point_inv_weighted_volume[i]
        ai = ck * dilatation[i] * inv_mi
        bi = cb * inv_mi
        xi_ = point_x[i]
        ui = u[i]
        vj = point_volume[i]  # V_j = V_i = h³ (one volume per grain, pd.model)
        last = slot_count - 1
        f = wp.vec3(0.0)
        # slot read state (slot_reader): the prefetched index and flag, the compact modes' words
        jr_next, flag_next, delta_word, intact_word = force_first(
            bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride, delta_point_stride,
            bits_point_stride, i)
        for k0 in range(0, slot_count, wp.static(U)):
            for q in range(wp.static(U)):
                k = k0 + q
                j, bonded, flag, delta_word, intact_word = force_slot(
                    bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride,
                    delta_point_stride, bits_point_stride, last, i, k, delta_word, intact_word, jr_next, flag_next)
                intact = flag != wp.uint8(0)
                if wp.static(packed):
                    pj = load_vec4(u_theta, j)
                    uj = wp.vec3(pj[0], pj[1], pj[2])
                    theta_j = pj[3]
                else:
                    uj = load_vec3(u, j)
                    theta_j = load_f32(dilatation, j)
                inv_mj = load_f32(point_inv_weighted_volume, j)
                jr_next, flag_next, delta_word, intact_word = force_next(
                    bond_neighbor, bond_intact, bond_delta, bond_intact_bits, slot_stride, point_stride, delta_point_stride,
                    bits_point_stride, last, i, k, delta_word, intact_word, jr_next, flag_next)
                if k < slot_count and bonded and (intact or c_contact > 0.0):
                    xi, length, w = slot_geometry(lat, k, g, slot_count, slot_offset, slot_length, slot_offset_length,
                                                  grain_slot_weight, h, delta, pv, aniso, vj, point_x, xi_, j)
                    f += bond_force(xi, length, w, uj - ui, intact, ai + ck * theta_j * inv_mj, bi + cb * inv_mj,
                                    c_contact, vj)
        f += ext_force[i] * (ext_scale0[g] + ramp * ext_dscale[g])
        force[i] = f
        # ADR local stiffness estimate (Kilic & Madenci 2010)
        num = adr_stiffness_term(ui, v[i], f, force_old[i], mass_scale * point_stiffness[i], dt)
        grain_sum_add(grain_sums, sum_row0 + g, SUM_STIFF_NUM, num)
        grain_sum_add(grain_sums, sum_row0 + g, SUM_STIFF_DEN, wp.dot(ui, ui))

    return dilatation_kernel, force_kernel


@wp.kernel
def pack_displacement_kernel(
    # State in:
    u: wp.array(dtype=wp.vec3),
    # State out:
    u4: wp.array(dtype=wp.vec4),
):
    """u4 = (u, 0): the packed dilatation kernel's 128-bit neighbour gathers (``bond_kernels``
    with ``packed``)."""
    i = wp.tid()
    ui = u[i]
    u4[i] = wp.vec4(ui[0], ui[1], ui[2], 0.0)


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
    # Loads:
    platen_active: wp.array(dtype=wp.int32),
    platen_top0: wp.array(dtype=wp.float32),
    platen_bottom0: wp.array(dtype=wp.float32),
    platen_step: wp.array(dtype=wp.float32),
    platen_stiffness: wp.array(dtype=wp.float32),
    platen_gap_top: wp.array(dtype=wp.float32),  # per point: the top platen meets it at z_top − gap (contact patch)
    platen_gap_bottom: wp.array(dtype=wp.float32),  # per point: the bottom platen meets it at z_bottom + gap
    ext_force: wp.array(dtype=wp.vec3),
    ext_scale0: wp.array(dtype=wp.float32),
    ext_dscale: wp.array(dtype=wp.float32),
    ramp: float,
    # State in:
    u_in: wp.array(dtype=wp.vec3),
    v_in: wp.array(dtype=wp.vec3),
    force: wp.array(dtype=wp.vec3),
    sum_row0: int,
    sum_row_next: int,
    pack_u4: int,
    # State out:
    u_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
    force_old: wp.array(dtype=wp.vec3),
    grain_sums: wp.array2d(dtype=wp.float32),
    u4: wp.array(dtype=wp.vec4),  # (u⁺, 0) for the next packed dilatation launch, written when pack_u4 != 0
):
    """ADR: c = 2 sqrt(uᵀK̃u/uᵀu) ∈ [0, c_max] per grain; v⁺ = ((2 − cΔt) v + 2Δt f/λ)/(2 + cΔt);
    u⁺ = u + Δt v⁺; ``pack_u4`` ≠ 0 also writes ``u4`` = (u⁺, 0), the packed dilatation kernel's
    gather array, so the next iteration needs no :func:`pack_displacement_kernel` launch. Platens: planes z = z_top, z_bottom moving by ``ramp · platen_step`` this
    load step; with platen_stiffness k_p = 0 points crossing a platen are held on it
    (frictionless, one-sided constraint), with k_p > 0 each penetrating point feels k_p·depth (N).
    A point with a platen gap (the surface points of the platen's contact patch,
    :class:`pd.loads.PlatenLoad`) meets that platen ``gap`` earlier: the platen is shaped to the
    grain over the patch, so contact over the whole patch starts at once."""
    i = wp.tid()
    g = point_grain[i]
    if i == grain_point_start[g]:
        for k in range(8):
            grain_sums[sum_row_next + g, k] = 0.0
    if grain_active[g] == 0:
        return
    c = adr_damping(grain_sums[sum_row0 + g, 0], grain_sums[sum_row0 + g, 1], damping_max)
    vol = point_volume[i]
    kp = platen_stiffness[g]
    lam = mass_scale * (point_stiffness[i] + kp / vol)
    f = force[i]
    if platen_active[g] != 0 and kp > 0.0:
        # compliant platens: contact force k_p · penetration (N) on every penetrating point
        z0 = point_x[i][2] + u_in[i][2]
        ztop_p = platen_top0[g] - ramp * platen_step[g] - platen_gap_top[i]
        zbot_p = platen_bottom0[g] + ramp * platen_step[g] + platen_gap_bottom[i]
        if z0 > ztop_p:
            fc = kp * (z0 - ztop_p)
            f = f - wp.vec3(0.0, 0.0, fc / vol)
            wp.atomic_add(grain_sums, sum_row0 + g, 4, fc)
            wp.atomic_add(grain_sums, sum_row0 + g, 3, fc * fc)
            wp.atomic_add(grain_sums, sum_row0 + g, 6, 1.0)
        elif z0 < zbot_p:
            fc = kp * (zbot_p - z0)
            f = f + wp.vec3(0.0, 0.0, fc / vol)
            wp.atomic_add(grain_sums, sum_row0 + g, 5, fc)
            wp.atomic_add(grain_sums, sum_row0 + g, 3, fc * fc)
            wp.atomic_add(grain_sums, sum_row0 + g, 7, 1.0)
    vn = adr_velocity(v_in[i], f, c, dt, lam)
    un = u_in[i] + vn * dt
    r = f
    if platen_active[g] != 0 and kp <= 0.0:
        z = point_x[i][2] + un[2]
        ztop = platen_top0[g] - ramp * platen_step[g] - platen_gap_top[i]
        zbot = platen_bottom0[g] + ramp * platen_step[g] + platen_gap_bottom[i]
        if z > ztop:
            un = wp.vec3(un[0], un[1], ztop - point_x[i][2])
            vn = wp.vec3(vn[0], vn[1], 0.0)
            if f[2] > 0.0:
                r = wp.vec3(f[0], f[1], 0.0)
                wp.atomic_add(grain_sums, sum_row0 + g, 4, f[2] * vol)
                wp.atomic_add(grain_sums, sum_row0 + g, 3, f[2] * f[2] * vol * vol)
                wp.atomic_add(grain_sums, sum_row0 + g, 6, 1.0)
        elif z < zbot:
            un = wp.vec3(un[0], un[1], zbot - point_x[i][2])
            vn = wp.vec3(vn[0], vn[1], 0.0)
            if f[2] < 0.0:
                r = wp.vec3(f[0], f[1], 0.0)
                wp.atomic_add(grain_sums, sum_row0 + g, 5, -f[2] * vol)
                wp.atomic_add(grain_sums, sum_row0 + g, 3, f[2] * f[2] * vol * vol)
                wp.atomic_add(grain_sums, sum_row0 + g, 7, 1.0)
    b = ext_force[i] * ((ext_scale0[g] + ramp * ext_dscale[g]) * vol)
    bb = wp.dot(b, b)
    if bb > 0.0:
        wp.atomic_add(grain_sums, sum_row0 + g, 3, bb)
    grain_sum_add(grain_sums, sum_row0 + g, SUM_RESIDUAL, wp.dot(r, r) * vol * vol)
    u_out[i] = un
    v_out[i] = vn
    force_old[i] = f
    if pack_u4 != 0:
        u4[i] = wp.vec4(un[0], un[1], un[2], 0.0)
