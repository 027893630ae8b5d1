"""Bond-slot readers of the PD bond kernels (:mod:`pd.solver_kernels`, launcher :mod:`pd.solver`).

A point's bonds are the slots of the model's slot (ELL) layout (:mod:`pd.model`): slot k of
point i is bond b = k · s_k + i · s_i, its neighbour ``bond_neighbor[b]`` (−1 = empty slot)
and its intact flag ``State.bond_intact[b]`` — or, for the compact slots, a 16-bit delta
d = j − i, four slots to a 64-bit word (``SolverADR.bond_delta``, :func:`pack_deltas_kernel`;
0 = empty slot) and one bit of ``State.bond_intact_bits`` (one uint32 per 32 slots). Word w of
point i sits at w · s_w + i · p_w (:meth:`pd.model.Model.slot_word_layout`).

How a bond kernel reads a slot (:data:`SLOT_LOADS`, ``ADROptions.dilatation_slot_loads`` /
``force_slot_loads``): "plain", an int32 and a uint8 load per slot (the reference); "prefetch",
the same loads of slot k + 1 issued while slot k's neighbour is gathered; "compact_prefetch",
slot k + 1's 16-bit delta and the byte holding its bit, loaded during slot k (:func:`load_delta`,
:func:`load_bit`). :func:`slot_reader` gives each mode's functions. The flags ``bond_intact``
stay the reference for every other reader: every dilatation kernel clears both the flag and
the bit of a bond it breaks (:func:`break_slot`), so the mask is never stale.
"""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})

#: how a bond kernel reads a slot's neighbour index and intact flag (``bond_kernels``)
SLOT_LOADS = ("plain", "prefetch", "compact_prefetch")
#: the modes that read compact slots (``bond_delta``, ``bond_intact_bits``)
COMPACT_SLOT_LOADS = ("compact_prefetch",)
#: the software-pipelined modes (slot k + 1's loads during slot k)
PREFETCH_SLOT_LOADS = ("prefetch", "compact_prefetch")


@wp.struct
class SlotTable:
    """The bond-slot layout as one kernel argument (built once by :class:`pd.solver.SolverADR`):
    slot and point strides of ``bond_neighbor`` (pd.model), slot count, the compact slots'
    delta words (``bond_delta``, None-like when no kernel reads them) and the word point strides
    of the deltas and of ``State.bond_intact_bits``."""

    slot_stride: int
    point_stride: int
    slot_count: int
    bond_neighbor: wp.array(dtype=wp.int32)
    bond_delta: wp.array(dtype=wp.uint64)
    delta_point_stride: int
    bits_point_stride: int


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


@wp.func
def load_slot(bond_neighbor: wp.array(dtype=wp.int32), bond_intact: wp.array(dtype=wp.uint8), b: int):
    """(neighbour index, intact flag) of bond slot b (unchecked loads)."""
    return load_i32(bond_neighbor, b), load_u8(bond_intact, b)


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
    """The signed 16-bit field q ∈ {0, 1, 2, 3} (bits 16q … 16q + 15) of delta word a[i] alone:
    one 16-bit read-only load of a contiguous array, little-endian words as on CUDA and x86/ARM
    hosts."""
    ...


@wp.func_native(
    "return (wp::uint8)((reinterpret_cast<const unsigned char*>(a.data)[4 * i + (q >> 3)] >> (q & 7)) & 1u);"
)
def load_bit(a: wp.array(dtype=wp.uint32), i: int, q: int) -> wp.uint8:
    """Bit q ∈ [0, 32) of intact word a[i] as 0 or 1 from one byte load of a contiguous array
    (little-endian words)."""
    ...


@wp.func_native("return w & ~(1u << q);")
def word_without_bit(w: wp.uint32, q: int) -> wp.uint32:
    """w with bit q ∈ [0, 32) cleared."""
    ...


@wp.func
def break_slot(
    slots: SlotTable, bond_intact: wp.array(dtype=wp.uint8), bond_intact_bits: wp.array(dtype=wp.uint32), i: int, k: int
):
    """μ = 0 for slot k of point i: its flag and its bit of ``bond_intact_bits`` (read-modify-
    write without atomics: only point i's thread writes point i's words)."""
    bond_intact[k * slots.slot_stride + i * slots.point_stride] = wp.uint8(0)
    w = (k >> 5) * slots.slot_stride + i * slots.bits_point_stride
    bond_intact_bits[w] = word_without_bit(bond_intact_bits[w], k & 31)


@wp.kernel
def pack_deltas_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    slot_count: int,
    bond_neighbor: wp.array(dtype=wp.int32),
    delta_point_stride: int,
    # Data out:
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


def slot_reader(mode: str):
    """The slot reads of a bond kernel in slot-load ``mode`` (one of :data:`SLOT_LOADS`): three
    functions over one read state (``jr_next``, ``flag_next``: the prefetch modes' next slot —
    "prefetch" its index and flag, "compact_prefetch" its delta d = j − i and intact bit; unused
    by "plain"):

    - ``first_slot(slots, bond_intact, bond_intact_bits, i)``: the state before slot 0 (the
      prefetch modes load slot 0's);
    - ``read_slot(slots, bond_intact, i, k, jr_next, flag_next)``: slot k of point i as
      (neighbour j — i for an empty slot —, slot holds a bond, intact flag): the prefetch modes
      from the state alone, no load; "plain" with :func:`load_slot`;
    - ``next_slot(slots, bond_intact, bond_intact_bits, i, k, jr_next, flag_next)``: after slot
      k's neighbour gather was issued, the state for slot k + 1 (the last slot's for k + 1 past
      it): "prefetch" loads its index and flag, "compact_prefetch" its 16-bit delta and its bit's
      byte (no word kept live, one register each), so no load is on the chain slot → neighbour
      → gather; "plain" passes it on. Slot k's flag may still be written after ``next_slot``
      (bond breaking): only slot k + 1's value is taken from what was read."""
    if mode not in SLOT_LOADS:
        raise ValueError(f"slot loads {mode!r}: allowed {SLOT_LOADS}")
    prefetch = mode in PREFETCH_SLOT_LOADS
    compact = mode in COMPACT_SLOT_LOADS

    @wp.func
    def first_slot(
        slots: SlotTable, bond_intact: wp.array(dtype=wp.uint8), bond_intact_bits: wp.array(dtype=wp.uint32), i: int
    ):
        jr_next, flag_next = int(-1), wp.uint8(0)
        if wp.static(compact):
            jr_next = load_delta(slots.bond_delta, i * slots.delta_point_stride, 0)
            flag_next = load_bit(bond_intact_bits, i * slots.bits_point_stride, 0)
        if wp.static(prefetch and not compact):
            jr_next, flag_next = load_slot(slots.bond_neighbor, bond_intact, i * slots.point_stride)
        return jr_next, flag_next

    @wp.func
    def read_slot(
        slots: SlotTable, bond_intact: wp.array(dtype=wp.uint8), i: int, k: int, jr_next: int, flag_next: wp.uint8
    ):
        if wp.static(compact):  # jr_next: the delta d = j − i
            return i + jr_next, jr_next != 0, flag_next
        jr = jr_next
        flag = flag_next
        if wp.static(not prefetch):
            jr, flag = load_slot(slots.bond_neighbor, bond_intact, k * slots.slot_stride + i * slots.point_stride)
        return wp.where(jr < 0, i, jr), jr >= 0, flag

    @wp.func
    def next_slot(
        slots: SlotTable,
        bond_intact: wp.array(dtype=wp.uint8),
        bond_intact_bits: wp.array(dtype=wp.uint32),
        i: int,
        k: int,
        jr_next: int,
        flag_next: wp.uint8,
    ):
        jr, flag = jr_next, flag_next
        if wp.static(compact):
            kn = wp.min(k + 1, slots.slot_count - 1)
            jr = load_delta(slots.bond_delta, (kn >> 2) * slots.slot_stride + i * slots.delta_point_stride, kn & 3)
            flag = load_bit(bond_intact_bits, (kn >> 5) * slots.slot_stride + i * slots.bits_point_stride, kn & 31)
        if wp.static(prefetch and not compact):
            kn = wp.min(k + 1, slots.slot_count - 1)
            jr, flag = load_slot(slots.bond_neighbor, bond_intact, kn * slots.slot_stride + i * slots.point_stride)
        return jr, flag

    return first_slot, read_slot, next_slot
