"""Per-device performance tuning of the PD bond kernels (:class:`pd.solver.SolverADR`).

:class:`pd.solver.ADROptions` holds what changes the results (physics and numerics, fast
math included: it changes the CUDA results bit-wise); :class:`ADRTuning` holds what only
changes how fast they come: every field here gives the same iterates bit for bit
(tests/pd/test_pd_solver.py). ``SolverADR`` takes ``tuning=None`` as :meth:`ADRTuning.for_device`
of the model's device; the register caps left automatic (None) follow the batch size.
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from geometry.checks import ConfigError, check_choice, check_range
from pd import slot_kernels as SK

__all__ = [
    "ADRTuning",
    "AUTO_REGISTERS_POINTS",
    "AUTO_REGISTERS_NON_PLAIN",
    "AUTO_REGISTERS_COMPACT_PREFETCH",
    "AUTO_SLOT_LOADS",
    "auto_slot_loads",
    "auto_max_registers",
]

#: batches from this many PD points get the register cap 32 when both bond kernels use "plain"
#: slot loads, smaller ones 40 (auto_max_registers)
AUTO_REGISTERS_POINTS = 800_000
#: register cap of the automatic choice for a bond kernel whose slot loads are "prefetch"
AUTO_REGISTERS_NON_PLAIN = 40
#: register cap of the automatic choice for a bond kernel with "compact_prefetch" slot loads
AUTO_REGISTERS_COMPACT_PREFETCH = 48

#: ``ADRTuning`` "auto" slot loads per device kind: (dilatation, force)
AUTO_SLOT_LOADS = {"cuda": ("prefetch", "compact_prefetch"), "cpu": ("plain", "plain")}


def auto_slot_loads(device) -> tuple:
    """(dilatation, force) slot loads of ``ADRTuning`` "auto" on ``device``. CUDA: the
    dilatation kernel prefetches slot k + 1's index and flag, the force kernel reads compact
    slots one ahead ("compact_prefetch") — the faster mode of each kernel on an H100 (fast math,
    packed, each at its best cap, docs/benchmarks.md), ms per launch at 512 grains:
    dilatation plain 1.12, prefetch 0.79 (cap 40), compact_prefetch 0.82; force plain 0.79,
    prefetch 0.80, compact_prefetch 0.69 (cap 48; CHANGELOG.md). The CPU: plain (the compact
    kernels were 12 % slower there; every mode gives the same results bit for bit)."""
    return AUTO_SLOT_LOADS["cuda" if wp.get_device(device).is_cuda else "cpu"]


def auto_max_registers(point_count: int, slot_loads: tuple = ("plain", "plain")) -> tuple:
    """(dilatation, force) register caps of the bond kernels for a batch of ``point_count`` points
    (``ADRTuning.max_registers`` = None) and their (dilatation, force) ``slot_loads``; each kernel
    is its own module, so each takes the cap of its own mode:

    - both "plain": 32 from :data:`AUTO_REGISTERS_POINTS` points, else 40 (with packed loads and
      fast math 32 is faster for large batches and slower for small ones; the measured figures are
      in docs/benchmarks.md and CHANGELOG.md); a "plain" kernel beside a non-plain one: 40;
    - "prefetch": :data:`AUTO_REGISTERS_NON_PLAIN` = 40;
    - "compact_prefetch": :data:`AUTO_REGISTERS_COMPACT_PREFETCH` = 48 (no spills at 48 on sm_90,
      8–16 B at 40)."""
    plain_only = all(mode == "plain" for mode in slot_loads)

    def cap(mode):
        if mode == "compact_prefetch":
            return AUTO_REGISTERS_COMPACT_PREFETCH
        if mode != "plain":
            return AUTO_REGISTERS_NON_PLAIN
        return 32 if plain_only and int(point_count) >= AUTO_REGISTERS_POINTS else 40

    return tuple(cap(mode) for mode in slot_loads)


@dataclass(kw_only=True)
class ADRTuning:
    """How the bond kernels of :class:`pd.solver.SolverADR` are built and read their slots
    (no field changes the results).

    Slot loads, how a bond kernel reads a slot's neighbour index and intact flag
    (pd.slot_kernels.SLOT_LOADS): "plain", an int32 and a uint8 load per slot; "prefetch",
    slot k + 1's two loads issued while slot k's neighbour is gathered (software pipelining, 2
    registers); "compact_prefetch", the neighbour as a 16-bit delta d = j − i (four slots to a
    64-bit word, built by the solver at init; 0 = empty slot) and the flag as one bit of
    ``State.bond_intact_bits`` (32 slots to a uint32), slot k + 1's delta and its bit's byte
    loaded during slot k: streamed bytes per slot 2 + 1/8 instead of 4 + 1 (SolverADR raises
    ValueError if some |j − i| > 32767: an unstructured grain of > 32,767 points). "auto":
    :func:`auto_slot_loads` (CUDA: dilatation "prefetch", force "compact_prefetch"; CPU: "plain").
    """

    #: registers per CUDA thread of each bond kernel, at most: None = auto_max_registers (by slot loads and batch size, 32 to 48), 0 = the compiler's choice, else 16..255
    max_registers: int | None = None
    packed_loads: bool = True  #: neighbour state gathered as vec4, one 128-bit load per bond ((u, 0), then (u, θ); lattice slot offset + length in one vec4)
    #: slot loads of the dilatation kernel: auto, plain, prefetch, compact_prefetch (class doc)
    dilatation_slot_loads: str = "auto"
    #: slot loads of the force kernel: auto, plain, prefetch, compact_prefetch (class doc)
    force_slot_loads: str = "auto"

    def __post_init__(self):
        if self.max_registers is not None and self.max_registers != 0:
            check_range("tuning.max_registers", self.max_registers, low=16, high=255, integer=True)
        for name in ("dilatation_slot_loads", "force_slot_loads"):
            mode = getattr(self, name)
            check_choice(f"tuning.{name}", mode, ("auto",) + SK.SLOT_LOADS)
        if not isinstance(self.packed_loads, bool):
            raise ConfigError(f"tuning.packed_loads = {self.packed_loads!r}: must be true or false")

    @classmethod
    def for_device(cls, device) -> "ADRTuning":
        """The tuning of ``device`` (a Warp device or its name): the slot loads of
        :func:`auto_slot_loads`, packed loads; the register caps stay automatic (they follow the
        batch size, :func:`auto_max_registers`)."""
        dilatation, force = auto_slot_loads(device)
        return cls(dilatation_slot_loads=dilatation, force_slot_loads=force)

    def slot_loads(self, device) -> tuple:
        """(dilatation, force) slot loads on ``device``: "auto" resolved by :func:`auto_slot_loads`."""
        auto = auto_slot_loads(device)
        return tuple(
            a if mode == "auto" else mode for mode, a in zip((self.dilatation_slot_loads, self.force_slot_loads), auto)
        )

    def register_caps(self, point_count: int, slot_loads: tuple) -> tuple:
        """(dilatation, force) register caps for a batch of ``point_count`` points read with
        ``slot_loads``: :func:`auto_max_registers` when ``max_registers`` is None."""
        cap = self.max_registers
        return auto_max_registers(point_count, slot_loads) if cap is None else (int(cap), int(cap))
