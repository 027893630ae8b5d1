"""Quasi-static PD solver: adaptive dynamic relaxation (Kilic & Madenci 2010), batched over grains.

Fictitious time step Δt = 1 (any Δt gives the same iterates: λ ∝ Δt²). Diagonal density
λ_ii = ¼ Δt² S_i · ``stiffness_safety`` from the Gershgorin bound S_i (pd.model.stiffness_bound).
Damping c = 2 sqrt(uᵀK̃u / uᵀu), K̃_ii = −(f_iⁿ − f_iⁿ⁻¹)/(λ_ii Δt v_iⁿ⁻½), clipped to
[0, ``damping_max``], is one *global reduction per grain*: each grain is its own quasi-static
problem (so a batch of grains gives the same answer as each grain alone), never a per-block
value.

Convergence test of a load step (checked on the host every ``check_interval`` iterations,
the only host syncs in the loop), per grain, after the load ramp:
    ‖r‖₂ ≤ tolerance · max(‖f_ext‖₂, 10⁻³ · max over the run of ‖f_ext‖₂)
with r the unbalanced nodal force (f V) on the free degrees of freedom and f_ext the platen
reactions / applied forces (N); an unloaded grain (r = 0 exactly) is converged at once. Converged grains are frozen for the rest of the step (their
kernels return at once); a step ends when all are converged or after ``max_iterations``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from geometry.checks import ConfigError, check_choice, check_range
from geometry.plans import PlanCache
from pd import slot_kernels as SK
from pd import solver_kernels as K
from pd.loads import platen_data, point_force_data
from pd.tuning import ADRTuning

__all__ = ["ADROptions", "ADRTuning", "SolverADR", "LoadStepResult"]


def _require_contiguous(*arrays):
    """The bond kernels' unchecked loads (pd.slot_kernels.load_*) index ``a.data`` directly."""
    for a in arrays:
        if not a.is_contiguous:
            raise ValueError(
                f"PD bond kernels need contiguous arrays, got one of shape {a.shape} with strides {a.strides}"
            )


def _require_aligned16(*arrays):
    """The packed bond kernels' 128-bit loads (geometry.warp_funcs.load_vec4) need contiguous,
    16-byte aligned vec4 arrays."""
    _require_contiguous(*arrays)
    for a in arrays:
        if a.ptr % 16 != 0:
            raise ValueError(
                f"PD packed loads need 16-byte aligned arrays, got one of shape {a.shape} "
                f"at address {a.ptr:#x} (address % 16 = {a.ptr % 16})"
            )


def _pack_deltas(model):
    """(bond_delta, word point stride) of the "compact_prefetch" slot loads (:class:`ADRTuning`): d = j − i of
    slots 4w … 4w + 3 of point i in the 16-bit fields of uint64 word w (0 = empty slot), one launch
    on the model's device (pd.slot_kernels.pack_deltas_kernel); ValueError when some |d| >
    32767."""
    words, _, point_stride = model.slot_word_layout(4)
    n = model.point_count
    d = model.device
    delta = wp.empty(words * n, dtype=wp.uint64, device=d)
    overflow = wp.zeros(1, dtype=wp.int32, device=d)
    wp.launch(
        SK.pack_deltas_kernel,
        dim=(words, n),
        inputs=[
            model.bond_slot_stride,
            model.bond_point_stride,
            model.bond_slot_count,
            model.bond_neighbor,
            point_stride,
        ],
        outputs=[delta, overflow],
        device=d,
    )
    worst = int(overflow.numpy()[0])
    if worst > 0:
        raise ValueError(
            f"ADRTuning slot loads 'compact_prefetch' need every bond's neighbour index within 32767 of its point's "
            f"(16-bit deltas), but some bond spans |j - i| = {worst}: a grain's points are numbered far apart "
            f"(an unstructured grain of more than 32,767 points); set ADRTuning.dilatation_slot_loads and "
            f"force_slot_loads to 'plain' or 'prefetch' for this model"
        )
    _require_contiguous(delta)
    if delta.ptr % 8 != 0:
        raise ValueError(f"PD compact slots need an 8-byte aligned delta array, got address {delta.ptr:#x}")
    return delta, point_stride


@dataclass(kw_only=True)
class ADROptions:
    """Adaptive dynamic relaxation settings (per load step): physics and numerics, every field
    changes the results. SI units.

    How fast the results come (slot loads, packed loads, register caps) is
    :class:`pd.tuning.ADRTuning`. ``fast_math`` is numerics: approximate ÷ and √ change the CUDA
    iterates bit-wise (10 % more bond evaluations per s for 512 grains, 18 % for 64, on an
    H100); the CPU ignores it."""

    max_iterations: int = 500  #: ADR iterations per load step, at most (paper: 500)
    tolerance: float = 1.0e-3  #: relative residual ‖r‖/‖f_ext‖ of convergence (module doc)
    check_interval: int = 25  #: iterations between convergence checks (host syncs)
    ramp_iterations: int = 50  #: the step's load increment is ramped linearly over these iterations
    damping_max: float = 1.9  #: upper clip of the damping c Δt (< 2)
    stiffness_safety: float = 1.0  #: multiplier of the diagonal density λ (≥ 1 is stable)
    #: "iteration": bonds break in every iteration; "equilibrium": after convergence, then re-relax
    breaking: str = "iteration"
    max_break_rounds: int = 200  #: break/re-relax rounds per load step ("equilibrium" mode), at most
    strength_scatter: float = 0.0  #: bond critical stretch s_c·(1 ± scatter), uniform, hashed per bond
    seed: int = 0  #: seed of the bond strength scatter
    break_localisation: float = 0.95  #: α: per round break only bonds with s/s_c ≥ max(1, α·max s/s_c)
    broken_contact: float = 1.0  #: κ: broken bonds in compression push back with κ·18K/(πδ⁴)·s (0 = off)
    fast_math: bool = True  #: CUDA bond kernels built with fast math (approximate ÷ and √, flush to zero; changes results bit-wise); the CPU ignores it

    def __post_init__(self):
        check_range("max_iterations", self.max_iterations, low=1, high=10**7, integer=True)
        check_range("tolerance", self.tolerance, low=0.0, high=1.0, low_inclusive=False)
        check_range("check_interval", self.check_interval, low=1, high=10**6, integer=True)
        check_range("ramp_iterations", self.ramp_iterations, low=1, high=10**6, integer=True)
        check_range("damping_max", self.damping_max, low=0.0, high=2.0, high_inclusive=False)
        check_range("stiffness_safety", self.stiffness_safety, low=1.0, high=100.0)
        check_choice("breaking", self.breaking, ("equilibrium", "iteration"))
        check_range("max_break_rounds", self.max_break_rounds, low=1, high=10**6, integer=True)
        check_range("strength_scatter", self.strength_scatter, low=0.0, high=0.5)
        check_range("seed", self.seed, low=0, high=2**31 - 1, integer=True)
        check_range("break_localisation", self.break_localisation, low=0.0, high=1.0)
        check_range("broken_contact", self.broken_contact, low=0.0, high=1.0)
        if not isinstance(self.fast_math, bool):
            raise ConfigError(f"fast_math = {self.fast_math!r}: must be true or false")


@dataclass
class LoadStepResult:
    """Per grain: iterations used, converged flag, residual and reference norms (N), platen forces (N)."""

    iterations: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    external: np.ndarray
    top_force: np.ndarray
    bottom_force: np.ndarray
    broken_bonds: np.ndarray
    sums: np.ndarray = field(repr=False)
    break_rounds: np.ndarray = None

    @property
    def platen_force(self) -> np.ndarray:
        """Mean of top and bottom reactions (N)."""
        return 0.5 * (self.top_force + self.bottom_force)


class SolverADR:
    """Batched ADR for a :class:`pd.model.Model`; all grains advance in the same launches.

    ``options``: :class:`ADROptions` (None: the defaults); ``tuning``:
    :class:`pd.tuning.ADRTuning` (None: :meth:`ADRTuning.for_device` of the model's device)."""

    def __init__(self, model, options: ADROptions | None = None, *, tuning: ADRTuning | None = None):
        self.model = model
        self.options = options or ADROptions()
        self.tuning = ADRTuning.for_device(model.device) if tuning is None else tuning
        #: every grain on the cubic lattice: the bond kernels drop the unstructured-grain path
        self._lattice_only = bool(np.all(model.grain_lattice.numpy() != 0))
        #: fast-math bond kernels: on CUDA when asked (Warp would build the CPU ones with fast math too)
        self._fast_math = bool(self.options.fast_math) and model.device.is_cuda
        #: packed bond kernels (ADRTuning.packed_loads): 128-bit gathers of the vec4 arrays below
        self._packed = bool(self.tuning.packed_loads)
        #: (dilatation, force) slot loads of the bond kernels (ADRTuning, "auto" resolved per device)
        self.slot_loads = self.tuning.slot_loads(model.device)
        #: some bond kernel reads compact slots: neighbours from bond_delta below
        self._compact = any(mode in SK.COMPACT_SLOT_LOADS for mode in self.slot_loads)
        #: (dilatation, force) register caps of the bond kernels (ADRTuning.max_registers, None
        #: resolved per kernel by its slot loads and the batch size)
        self.max_registers = self.tuning.register_caps(model.point_count, self.slot_loads)
        G = model.grain_count
        d = model.device
        self.grain_sums = wp.zeros((3 * G, K.SUM_COUNT), dtype=wp.float32, device=d)
        self.grain_active = wp.array(np.ones(G, dtype=np.int32), dtype=wp.int32, device=d)
        self.grain_broken_bonds = wp.zeros(G, dtype=wp.int32, device=d)
        self._iteration = 0  # global counter selecting the sums buffer
        self._plan_dims = {}  # plan key -> the point count its launches run over now
        self._plans = PlanCache(on_clear=self._plan_dims.clear)  # recorded launches of step(), see _plan
        self._plan_key = None  # key of the plan _plan returned last
        self._launch_points = None  # set_launch_points: step's launches cover points [0, this)
        self._ext_peak = np.zeros(G)
        # empty loads (no platen, no point force) as defaults
        zero_g = wp.zeros(G, dtype=wp.float32, device=d)
        zero_p = wp.zeros(model.point_count, dtype=wp.float32, device=d)
        self._no_platen = platen_data(
            wp.zeros(G, dtype=wp.int32, device=d), zero_g, zero_g, zero_g, zero_g, zero_p, zero_p
        )
        self._no_forces = point_force_data(wp.zeros(model.point_count, dtype=wp.vec3, device=d), zero_g, zero_g)
        self.allow_breaking = True
        self._ones_g = wp.array(np.ones(G, dtype=np.float32), dtype=wp.float32, device=d)
        self._break_factor = wp.array(np.ones(G, dtype=np.float32), dtype=wp.float32, device=d)
        self._max_ratio = wp.zeros(G, dtype=wp.float32, device=d)
        #: per point 1 = bonds may break, 0 = no-fail zone (see :meth:`set_no_fail_points`)
        self.point_breakable = wp.array(np.ones(model.point_count, dtype=np.uint8), dtype=wp.uint8, device=d)
        #: per grain 1 = some point of it is in a no-fail zone (the dilatation kernel then reads
        #: point_breakable of every bond's far end; 0: no such gather)
        self.grain_no_fail = wp.zeros(G, dtype=wp.int32, device=d)
        #: per point φ_i of the flaw field (bond critical stretch × (1 + (φ_i + φ_j)/2), see
        #: :meth:`set_point_flaws`) and per grain max |φ| (0 = no field: point_flaw is not read)
        self.point_flaw = wp.zeros(model.point_count, dtype=wp.float32, device=d)
        self.grain_flaw = wp.zeros(G, dtype=wp.float32, device=d)
        #: packed loads: per slot (slot_offset, slot_length) in one vec4 (model constant; None without)
        self.slot_offset_length = None
        #: packed loads: per point (u, 0), gathered by the dilatation kernel, and (u, θ), written by
        #: it for the force kernel (scratch reused by every state; None without). u4 is written by
        #: each ADR update; :meth:`_ensure_u4` repacks it only when ``_u4_of`` (the state, its
        #: ``u`` array and ``u_version`` it was packed from) is not the state about to be read
        self.point_u4 = None
        self._u4_of = None
        self.point_u_theta = None
        if self._packed:
            table = np.concatenate([model.slot_offset.numpy(), model.slot_length.numpy()[:, None]], axis=1)
            self.slot_offset_length = wp.array(table, dtype=wp.vec4, device=d)
            self.point_u4 = wp.empty(model.point_count, dtype=wp.vec4, device=d)
            self.point_u_theta = wp.empty(model.point_count, dtype=wp.vec4, device=d)
            _require_aligned16(self.slot_offset_length, self.point_u4, self.point_u_theta)
        #: word point stride of State.bond_intact_bits (every dilatation kernel clears broken bonds' bits)
        self.bits_point_stride = model.slot_word_layout(32)[2]
        #: compact slots: per point 16-bit neighbour deltas j − i, four slots to a uint64 word
        #: (model constant, built here; None without) and the word point stride
        self.bond_delta = None
        self.delta_point_stride = 0
        if self._compact:
            self.bond_delta, self.delta_point_stride = _pack_deltas(model)
        # the bond kernels read these without strides or index checks (pd.slot_kernels.load_*)
        _require_contiguous(
            model.bond_neighbor,
            model.slot_offset,
            model.slot_length,
            model.grain_slot_weight,
            model.point_inv_weighted_volume,
            self.point_breakable,
            self.grain_sums,
        )
        #: the bond-slot layout and the bond-family geometry as kernel arguments (pd.slot_kernels.SlotTable,
        #: pd.solver_kernels.BondFamily)
        self.slots = SK.SlotTable()
        self.slots.slot_stride, self.slots.point_stride = model.bond_slot_stride, model.bond_point_stride
        self.slots.slot_count, self.slots.bond_neighbor = model.bond_slot_count, model.bond_neighbor
        self.slots.bond_delta, self.slots.delta_point_stride = self.bond_delta, self.delta_point_stride
        self.slots.bits_point_stride = self.bits_point_stride
        self.family = K.BondFamily()
        for name in (
            "point_grain",
            "point_x",
            "point_volume",
            "point_inv_weighted_volume",
            "slot_offset",
            "slot_length",
            "grain_slot_weight",
            "grain_lattice",
            "grain_horizon",
            "grain_spacing",
            "grain_partial_volume",
            "grain_influence_aniso",
        ):
            setattr(self.family, name, getattr(model, name))
        self.family.slot_offset_length = self.slot_offset_length

    def set_no_fail_points(self, mask):
        """Flag points (bool (n,), True = unbreakable) whose bonds never break (no-fail zone)."""
        mask = np.asarray(mask, dtype=bool).reshape(self.model.point_count)
        self.point_breakable.assign((~mask).astype(np.uint8))
        starts = self.model.host_grain_point_start
        held = np.concatenate([[0], np.cumsum(mask, dtype=np.int64)])  # unbreakable points before each index
        self.grain_no_fail.assign((held[starts[1:]] > held[starts[:-1]]).astype(np.int32))

    def set_point_flaws(self, flaw):
        """Flaw field φ (float (n,), |φ| < 1): bond i–j breaks at s_c (1 + (φ_i + φ_j)/2)
        (symmetric in i, j; φ = 0 everywhere switches it off)."""
        flaw = np.asarray(flaw, dtype=np.float64).reshape(self.model.point_count)
        if not np.all(np.isfinite(flaw)) or np.any(np.abs(flaw) >= 1.0):
            raise ValueError("set_point_flaws: the flaw field must be finite with |φ| < 1")
        self.point_flaw.assign(flaw.astype(np.float32))
        starts = np.asarray(self.model.host_grain_point_start, dtype=np.int64)
        peak = np.zeros(self.model.grain_count)
        for g in range(self.model.grain_count):
            if starts[g + 1] > starts[g]:
                peak[g] = float(np.abs(flaw[starts[g] : starts[g + 1]]).max())
        self.grain_flaw.assign(peak.astype(np.float32))

    # -- kernel launches ---------------------------------------------------------------------
    def _bond_kernels(self, scatter: bool = True):
        """(dilatation, force) kernels for the current tuning and this model (cached; the force
        kernel has no scatter, so it is always taken from the ``scatter = True`` pair)."""
        return K.bond_kernels(
            self.max_registers, self._lattice_only, bool(scatter), self._fast_math, self._packed, *self.slot_loads
        )

    @staticmethod
    def _u4_key(state) -> tuple:
        return (state, state.u, state.u_version)

    def _u4_current(self, state) -> bool:
        """u4 was last written from ``state``'s current u (same state, same array, no write since)."""
        k = self._u4_of
        return k is not None and k[0] is state and k[1] is state.u and k[2] == state.u_version

    def _ensure_u4(self, state) -> None:
        """u4 = (u, 0) of ``state`` for the packed dilatation kernel, one pack launch unless the
        last ADR update (or pack) already wrote it from this state's current u; nothing
        without packed loads."""
        if not self._packed:
            return
        if self._u4_current(state):
            return
        m = self.model
        _require_aligned16(self.point_u4)
        wp.launch(
            K.pack_displacement_kernel, dim=m.point_count, inputs=[state.u], outputs=[self.point_u4], device=m.device
        )
        self._u4_of = self._u4_key(state)

    def _launch_dilatation(
        self, state, *, active, allow_breaking: int, break_factor, scatter: float, seed: int, record: bool = False
    ):
        """Bond breaking (in place) and dilatation θ, damage φ of ``state`` (``record``: return
        the recorded launch instead of running it; packed loads: a recorded launch's caller calls
        :meth:`_ensure_u4` before each replay, unrecorded it is called here)."""
        m = self.model
        _require_contiguous(state.u, state.bond_intact, state.bond_intact_bits)
        if self._packed:
            _require_aligned16(self.slot_offset_length, self.point_u4, self.point_u_theta)
            if not record:
                self._ensure_u4(state)
        return wp.launch(
            self._bond_kernels(float(scatter) > 0.0)[0],
            dim=m.point_count,
            inputs=[
                self.slots,
                self.family,
                m.grain_critical_stretch,
                active,
                int(allow_breaking),
                break_factor,
                self.point_breakable,
                self.grain_no_fail,
                float(scatter),
                int(seed),
                self.point_flaw,
                self.grain_flaw,
                state.u,
                self.point_u4,
            ],
            outputs=[
                state.bond_intact,
                state.bond_intact_bits,
                state.dilatation,
                state.damage,
                self.grain_broken_bonds,
                self.point_u_theta,
            ],
            device=m.device,
            record_cmd=record,
        )

    def _launch_force(
        self,
        state_in,
        state_out,
        *,
        active,
        mass_scale: float,
        dt: float,
        forces,
        ramp: float,
        sums,
        row0: int,
        record: bool = False,
    ):
        """Force density of ``state_out``'s bonds and dilatation at ``state_in``'s displacement
        (``record``: return the recorded launch; packed loads: after the dilatation launch of
        ``state_out``, whose u equals ``state_in``'s, which wrote the (u, θ) it gathers)."""
        m = self.model
        _require_contiguous(state_in.u, state_out.bond_intact, state_out.bond_intact_bits, state_out.dilatation)
        if self._packed:
            _require_aligned16(self.slot_offset_length, self.point_u_theta)
        return wp.launch(
            self._bond_kernels()[1],
            dim=m.point_count,
            inputs=[
                self.slots,
                self.family,
                m.point_stiffness,
                m.grain_bulk_modulus,
                m.grain_shear_modulus,
                active,
                float(mass_scale),
                float(dt),
                self.options.broken_contact,
                self._forces(forces),
                float(ramp),
                state_in.u,
                state_in.v,
                state_in.force_old,
                state_out.bond_intact,
                state_out.bond_intact_bits,
                state_out.dilatation,
                self.point_u_theta,
            ],
            outputs=[state_out.force, sums, int(row0)],
            device=m.device,
            record_cmd=record,
        )

    def _platen(self, platen):
        """The kernel argument of ``platen`` (``pd.loads_kernels.PlatenData``), zeros without."""
        return self._no_platen if platen is None else platen.data

    def _forces(self, forces):
        """The kernel argument of the point forces ``forces`` (``pd.loads_kernels.PointForceData``), zeros without."""
        return self._no_forces if forces is None else forces.data

    # -- one iteration -------------------------------------------------------------------
    def _plan(self, state_in, state_out, platen, forces, dt):
        """Recorded launches (``wp.launch(record_cmd=True)``) of one iteration for these states,
        loads and Δt: (dilatation, force, ADR update; the update also packs u4 with packed
        loads); :meth:`step` only updates the scalars that change (ramp, sum rows, breaking flag) and
        replays them — packing ~30 arguments per fresh launch costs more host time than a small
        batch's kernels take on the GPU."""
        o = self.options
        objs = (state_in, state_out, self._platen(platen), self._forces(forces))
        values = (
            dt,
            o.strength_scatter,
            o.seed,
            o.broken_contact,
            o.damping_max,
            o.stiffness_safety,
            self.max_registers,
            self._lattice_only,
            self._fast_math,
            self._packed,
            self.slot_loads,
        )
        plan, self._plan_key = self._plans.get(
            objs, values, lambda: self._build_plan(state_in, state_out, platen, forces, dt)
        )
        return plan

    def _build_plan(self, state_in, state_out, platen, forces, dt):
        """The recorded (dilatation, force, ADR update) launches of :meth:`_plan`."""
        m = self.model
        o = self.options
        G = m.grain_count
        mass_scale = 0.25 * o.stiffness_safety * dt * dt
        dil = self._launch_dilatation(
            state_out,
            active=self.grain_active,
            allow_breaking=1,
            break_factor=self._ones_g,
            scatter=o.strength_scatter,
            seed=o.seed,
            record=True,
        )
        frc = self._launch_force(
            state_in,
            state_out,
            active=self.grain_active,
            mass_scale=mass_scale,
            dt=dt,
            forces=forces,
            ramp=1.0,
            sums=self.grain_sums,
            row0=0,
            record=True,
        )
        upd = wp.launch(
            K.adr_update_kernel,
            dim=m.point_count,
            inputs=[
                m.point_grain,
                m.point_x,
                m.point_volume,
                m.point_stiffness,
                m.grain_point_start,
                self.grain_active,
                G,
                float(mass_scale),
                float(dt),
                o.damping_max,
                self._platen(platen),
                self._forces(forces),
                1.0,
                state_in.u,
                state_in.v,
                state_out.force,
                0,
                0,
                1 if self._packed else 0,
            ],
            outputs=[state_out.u, state_out.v, state_out.force_old, self.grain_sums, self.point_u4],
            device=m.device,
            record_cmd=True,
        )
        return dil, frc, upd

    def step(self, state_in, state_out, platen=None, forces=None, *, ramp: float = 1.0, dt: float = 1.0):
        """One ADR iteration state_in → state_out (the same object is allowed: updates are per point)."""
        G = self.model.grain_count
        it = self._iteration
        row0 = (it % 3) * G
        row_next = ((it + 1) % 3) * G
        if state_out is not state_in:
            wp.copy(state_out.bond_intact, state_in.bond_intact)
            wp.copy(state_out.bond_intact_bits, state_in.bond_intact_bits)  # the flags' bit mask (State)
            wp.copy(state_out.u, state_in.u)  # the dilatation launch reads state_out.u
            if self._u4_current(state_in):
                self._u4_of = self._u4_key(state_out)  # u4 holds state_in's u, now also state_out's
        dil, frc, upd = self._plan(state_in, state_out, platen, forces, float(dt))
        n = self.model.point_count if self._launch_points is None else self._launch_points
        if self._plan_dims.get(self._plan_key, self.model.point_count) != n:
            for launch in (dil, frc, upd):
                launch.set_dim(n)
            self._plan_dims[self._plan_key] = n
        self._ensure_u4(state_out)
        dil.set_param_by_name("allow_breaking", int(self.allow_breaking))
        dil.launch()
        frc.set_param_by_name("ramp", float(ramp))
        frc.set_param_by_name("sum_row0", row0)
        frc.launch()
        upd.set_param_by_name("ramp", float(ramp))
        upd.set_param_by_name("sum_row0", row0)
        upd.set_param_by_name("sum_row_next", row_next)
        upd.launch()
        if self._packed:
            self._u4_of = self._u4_key(state_out)  # the update wrote u4 = (u⁺, 0)
        self._iteration += 1

    def set_launch_points(self, count: int | None) -> None:
        """Run :meth:`step`'s three launches over points [0, ``count``) only (None: all points).
        Every grain with points at or past ``count`` must be inactive (``grain_active`` = 0, so
        their threads would return at once anyway) and stay so until the extent grows again, and
        the sums of such a grain are stale until :meth:`reset_sums` (its leader thread, which clears
        its next sums row, does not run): a batch whose finished grains gather at the end of the
        point range (pd_exchange.analyse_grains orders grains by load) launches only the rest."""
        n = self.model.point_count
        if count is not None and not 0 < int(count) <= n:
            raise ValueError(f"set_launch_points: count = {count} outside (0, {n}] (the model's points)")
        self._launch_points = None if count is None or int(count) == n else int(count)

    def last_sums(self) -> np.ndarray:
        """Per-grain sums (G, SUM_COUNT) of the last finished iteration (host sync)."""
        G = self.model.grain_count
        row = ((self._iteration - 1) % 3) * G
        return self.grain_sums.numpy()[row : row + G].astype(np.float64)

    def reset_sums(self):
        self.grain_sums.zero_()

    def compute_forces(self, state):
        """Dilatation and force density of ``state`` without moving it (no breaking, no ADR update)."""
        m = self.model
        active = wp.array(np.ones(m.grain_count, dtype=np.int32), dtype=wp.int32, device=m.device)
        self._launch_dilatation(state, active=active, allow_breaking=0, break_factor=self._ones_g, scatter=0.0, seed=0)
        scratch = wp.zeros((m.grain_count, K.SUM_COUNT), dtype=wp.float32, device=m.device)
        self._launch_force(
            state, state, active=active, mass_scale=0.25, dt=1.0, forces=None, ramp=1.0, sums=scratch, row0=0
        )

    # -- bond breaking at equilibrium ---------------------------------------------------
    def break_bonds(self, state, grains=None) -> np.ndarray:
        """Break (irreversibly) every bond of ``grains`` with stretch > s_c in ``state``; returns
        the number broken per grain. Also refreshes dilatation and damage."""
        m = self.model
        G = m.grain_count
        act = np.zeros(G, dtype=np.int32)
        if grains is None:
            act[:] = 1
        else:
            act[np.asarray(grains, dtype=np.int64)] = 1
        self.grain_active.assign(act)
        before = self.grain_broken_bonds.numpy().copy()
        alpha = self.options.break_localisation
        if alpha > 0.0:
            self._max_ratio.zero_()
            wp.launch(
                K.max_stretch_ratio_kernel,
                dim=m.point_count,
                inputs=[
                    self.slots,
                    self.family,
                    m.grain_critical_stretch,
                    self.grain_active,
                    self.point_breakable,
                    self.point_flaw,
                    self.grain_flaw,
                    state.u,
                    state.bond_intact,
                ],
                outputs=[self._max_ratio],
                device=m.device,
            )
            factor = np.maximum(1.0, alpha * self._max_ratio.numpy()).astype(np.float32)
            self._break_factor.assign(factor)
        else:
            self._break_factor.fill_(1.0)
        self._launch_dilatation(
            state,
            active=self.grain_active,
            allow_breaking=1,
            break_factor=self._break_factor,
            scatter=self.options.strength_scatter,
            seed=self.options.seed,
        )
        self.grain_active.assign(np.ones(G, dtype=np.int32))
        return (self.grain_broken_bonds.numpy() - before).astype(np.int64)

    # -- one load step -------------------------------------------------------------------
    def _relax(self, state, platen, forces, want, ramped: bool, iters, conv, final, progress):
        """ADR iterations for the grains in ``want`` until converged or max_iterations."""
        o = self.options
        G = self.model.grain_count
        active = want.copy()
        conv[want] = False
        self.reset_sums()
        self.grain_active.assign(active.astype(np.int32))
        k = 0
        ramp_len = o.ramp_iterations if ramped else 0
        while k < o.max_iterations and active.any():
            nrun = min(o.check_interval, o.max_iterations - k)
            for _ in range(nrun):
                ramp = min(1.0, (k + 1) / o.ramp_iterations) if ramped else 1.0
                self.step(state, state, platen, forces, ramp=ramp)
                k += 1
            s = self.last_sums()
            iters[active] += nrun
            final[active] = s[active]
            if not np.all(np.isfinite(s[active])):
                raise FloatingPointError("PD ADR produced a non-finite value (check loads and time step)")
            res = np.sqrt(np.maximum(s[:, K.SUM_RESIDUAL], 0.0))
            ext = np.sqrt(np.maximum(s[:, K.SUM_EXTERNAL], 0.0))
            self._ext_peak = np.maximum(self._ext_peak, np.where(active, ext, 0.0))
            ref = np.maximum(ext, 1e-3 * self._ext_peak)
            ok = active & (k >= ramp_len) & (((res <= o.tolerance * ref) & (ref > 0)) | (res == 0.0))
            if ok.any():
                conv |= ok
                active &= ~ok
                self.grain_active.assign(active.astype(np.int32))
            if progress is not None:
                progress(k, active)
        self.grain_active.assign(np.ones(G, dtype=np.int32))

    def solve_load_step(self, state, platen=None, forces=None, grains=None, *, progress=None) -> LoadStepResult:
        """Relax ``state`` in place under the loads' current step (ramped) until every grain in
        ``grains`` (default: all) converges or ``max_iterations`` is reached.

        ``breaking = "equilibrium"``: bonds do not break during the iterations; at convergence
        every bond with stretch > s_c breaks and the grains that lost bonds are relaxed again
        at the same load, until no bond breaks (quasi-static crack growth, at most
        ``max_break_rounds`` rounds). ``"iteration"``: bonds break in every iteration."""
        o = self.options
        G = self.model.grain_count
        want = np.zeros(G, dtype=bool)
        if grains is None:
            want[:] = True
        else:
            want[np.asarray(grains, dtype=np.int64)] = True
        iters = np.zeros(G, dtype=np.int64)
        conv = np.zeros(G, dtype=bool)
        final = np.zeros((G, K.SUM_COUNT))
        broken0 = self.grain_broken_bonds.numpy().copy()
        rounds = np.zeros(G, dtype=np.int64)
        if o.breaking == "iteration":
            self.allow_breaking = True
            self._relax(state, platen, forces, want, True, iters, conv, final, progress)
        else:
            self.allow_breaking = False
            self._relax(state, platen, forces, want, True, iters, conv, final, progress)
            redo = want.copy()
            for _ in range(o.max_break_rounds):
                nb = self.break_bonds(state, np.flatnonzero(redo))
                redo = redo & (nb > 0)
                if not redo.any():
                    break
                rounds[redo] += 1
                self._relax(state, platen, forces, redo, False, iters, conv, final, progress)
            self.allow_breaking = True
        broken = self.grain_broken_bonds.numpy() - broken0
        return LoadStepResult(
            iterations=iters,
            converged=conv,
            residual=np.sqrt(np.maximum(final[:, K.SUM_RESIDUAL], 0.0)),
            external=np.sqrt(np.maximum(final[:, K.SUM_EXTERNAL], 0.0)),
            top_force=final[:, K.SUM_TOP_FORCE],
            bottom_force=final[:, K.SUM_BOTTOM_FORCE],
            broken_bonds=broken.astype(np.int64),
            sums=final,
            break_rounds=rounds,
        )
