"""Single-grain crushing between rigid platens (PD only), batched: N grains crushed at once.

Procedure (displacement control): in every load step each platen of every still-loaded grain
travels ``platen_step_ratio · H_g`` (H_g = the grain's initial point-to-point height), ramped
over the first ADR iterations; ADR relaxes to convergence (or ``max_iterations``, paper: 500)
with bond breaking on; the platen closure and the reaction force are recorded. A grain has
*failed* when some bonds broke and the force fell below ``failure_drop`` × its peak.
``stop_on = "fragments"`` (default): after the failure the platens keep closing (each step
``post_failure_step_factor`` × longer) until the intact-bond graph has ≥ 2 major fragments
(checked after every step) or the strain limit closure/H ≥ ``max_strain`` — a failed sphere
first splits along the axis with the outer rim still whole; further closure wedges the
pieces apart and tears the rim. ``stop_on = "load_drop"``: stop at the failure. Then
fragments are extracted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from geometry.checks import ConfigError, check_choice, check_positive, check_range
from pd.fragments import GrainFragments, find_fragments
from pd.loads import PlatenLoad
from pd.model import Discretisation, Material
from pd.solver import ADROptions, SolverADR
from pd.state import State
from pd.tuning import ADRTuning

__all__ = ["CrushOptions", "GrainAnalysisOptions", "GrainCrushResult", "crush_grains", "has_split", "flaw_field"]


@dataclass(kw_only=True)
class CrushOptions:
    """Platen crushing protocol. The field defaults are the plain protocol (flat platens, no
    flaws, no no-fail zone); the shaped-platen, flaw-field, collapse protocol whose strength
    converges at fixed horizon (docs/pd.md) is the crush config's (coupling/data/crush_default.toml)."""

    platen_step_ratio: float = 2.5e-4  # platen travel per load step / grain height (each platen)
    failure_drop: float = 0.5  # failed when F < failure_drop · F_peak after bonds broke
    max_strain: float = 0.15  # stop at closure / height
    max_load_steps: int = 2000
    fines_fraction: float = 0.03  # fragments below this fraction of the parent volume are fines
    no_fail_depth: float = 0.0  # no-fail zone: points within no_fail_depth·δ of a platen keep their bonds
    platen_compliance: float = 0.0  # compliant platens: k_p = E h / platen_compliance per point (0 = rigid)
    crushed_damage: float = 1.0  # points with damage ≥ this are crack-band material: cut from the fragment graph, then joined to the fragment they hold most intact bonds to (1 = off)
    stop_on: str = "fragments"  # "collapse": after failure close on until F < collapse_fraction·F_peak; "fragments": until ≥ 2 major fragments; "load_drop"
    collapse_fraction: float = 0.1  # "collapse": the grain carries no load any more below this fraction of its peak
    #: the grain has split when ≥ 2 fragments each hold ≥ this fraction of its volume (a chip is no failure)
    split_fraction: float = 0.1
    post_failure_step_factor: float = 25.0  # platen step multiplier after the load drop ("fragments" mode)
    #: platens shaped to the grain within this fraction of its height of the axis (0 = flat)
    contact_patch_ratio: float = 0.0
    flaw_amplitude: float = 0.0  # A: bond s_c × (1 + (φ_i + φ_j)/2), φ = A·F(x) clipped to ±min(3A, 0.9) (0 = off)
    flaw_length: float = 0.0  # correlation length ℓ of the Gaussian field F (m); > 0 when flaw_amplitude > 0
    flaw_seed: int = 0  # seed of grain g's field: flaw_seed + g

    def __post_init__(self):
        check_range("platen_step_ratio", self.platen_step_ratio, low=1e-7, high=0.05)
        check_range("failure_drop", self.failure_drop, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False)
        check_range("max_strain", self.max_strain, low=0.0, high=0.9, low_inclusive=False)
        check_range("max_load_steps", self.max_load_steps, low=1, high=10**6, integer=True)
        check_range("fines_fraction", self.fines_fraction, low=0.0, high=1.0)
        check_range("no_fail_depth", self.no_fail_depth, low=0.0, high=10.0)
        check_range("platen_compliance", self.platen_compliance, low=0.0, high=1e6)
        check_range("crushed_damage", self.crushed_damage, low=0.0, high=1.0, low_inclusive=False)
        check_choice("stop_on", self.stop_on, ("collapse", "fragments", "load_drop"))
        check_range(
            "collapse_fraction", self.collapse_fraction, low=0.0, high=1.0, low_inclusive=False, high_inclusive=False
        )
        check_range("split_fraction", self.split_fraction, low=0.0, high=0.5, low_inclusive=False)
        check_range("post_failure_step_factor", self.post_failure_step_factor, low=1.0, high=1000.0)
        check_range("contact_patch_ratio", self.contact_patch_ratio, low=0.0, high=0.5)
        check_range("flaw_amplitude", self.flaw_amplitude, low=0.0, high=0.3)
        if self.flaw_amplitude > 0:
            check_range("flaw_length", self.flaw_length, low=0.0, high=1.0, low_inclusive=False)
        check_range("flaw_seed", self.flaw_seed, low=0, high=2**31 - 1, integer=True)


def _contact_adr() -> ADROptions:
    """The ADR settings of a contact-load analysis by default: the scene's [pd] defaults
    (every over-stretched bond breaks at a check, α = 0)."""
    return ADROptions(break_localisation=0.0)


#: what a grain under contact loads does after it split (GrainAnalysisOptions.after_split)
AFTER_SPLIT = ("stop", "largest_piece")


@dataclass(kw_only=True)
class GrainAnalysisOptions:
    """Breakage analysis of grains under their contact forces (coupling.breakage.pd_exchange.analyse_grains),
    everything that changes its results, in one object: built once from a scene's ``[pd]`` and
    ``[material]`` (coupling.breakage.hook.PdConfig.analysis_options); the defaults are the scene's.

    Each grain: a cubic lattice of spacing h = ``discretisation.spacing_ratio`` · d_eq and
    horizon δ = ``horizon_ratio`` · h, of ``material`` (its G_c per grain, eq. 3 and 4); each
    contact force spread over the points within ``contact_radius_ratio`` · δ of its point (at
    least ``min_points_per_contact``); the load ramped at ``loading_rate`` in load steps of
    ``loading_rate · load_step_time`` (N) per grain, each relaxed by ADR (``adr``:
    ``max_iterations`` per load step, ``tolerance``, ``check_interval`` between the checks
    where bonds over max(1, α max s/s_c) s_c break, α = ``break_localisation``,
    ``ramp_iterations``, ``fast_math``; ``breaking`` and ``max_break_rounds`` are not used:
    bonds break at the checks); fragments under ``fines_fraction`` of the grain are fines.
    """

    #: E (Pa), ν, ρ (kg/m³) of the grains; G_c comes with each grain
    material: Material = field(default_factory=Material)
    discretisation: Discretisation = field(default_factory=Discretisation)  # h / d_eq, δ / h, partial volumes
    adr: ADROptions = field(default_factory=_contact_adr)  # ADR per load step (break_localisation 0 by default)
    loading_rate: float = 1.6e6  # N/s, rise of each grain's largest contact force (Table 1)
    load_step_time: float = 2.5e-6  # s per load step: loading_rate · this N of force per step
    min_load_steps: int = 2  # load steps per grain, at least
    max_load_steps: int = 2000  # load steps per grain, at most (more needed: ConfigError)
    contact_radius_ratio: float = 0.5  # contact force spread over the points within this × δ of its point
    min_points_per_contact: int = 4  # ... and over at least this many nearest points
    fines_fraction: float = 0.03  # fragments under this share of the grain's volume are fines
    #: after a grain splits into ≥ 2 major pieces: "stop" (it stops loading at once) or
    #: "largest_piece" (its largest piece carries on the contact forces that act on it,
    #: self-equilibrated, at the load reached, to the end of that load step, and may split again;
    #: the other pieces come to rest, as chips do)
    after_split: str = "stop"
    #: crack-band rule of the fragment count (pd.fragments.find_fragments): points with damage ≥
    #: this are cut from the fragment graph, then join the fragment they hold most bonds to (1 = off)
    crushed_damage: float = 1.0
    #: no-fail zone under the contacts: bonds of the points within this × δ of a contact point
    #: never break, so a contact cannot chip the grain before it splits (0 = off)
    contact_no_fail_ratio: float = 0.0

    def __post_init__(self):
        check_choice("after_split", self.after_split, AFTER_SPLIT)
        check_range("contact_no_fail_ratio", self.contact_no_fail_ratio, low=0.0, high=10.0)
        check_range("crushed_damage", self.crushed_damage, low=0.5, high=1.0)
        for name, cls in (("material", Material), ("discretisation", Discretisation), ("adr", ADROptions)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"{name} = {getattr(self, name)!r} must be a pd {cls.__name__}")
        check_positive("loading_rate", self.loading_rate)
        check_positive("load_step_time", self.load_step_time)
        check_range("min_load_steps", self.min_load_steps, low=1, high=10**5, integer=True)
        check_range("max_load_steps", self.max_load_steps, low=self.min_load_steps, high=10**6, integer=True)
        check_range("contact_radius_ratio", self.contact_radius_ratio, low=0.0, high=10.0, low_inclusive=False)
        check_range("min_points_per_contact", self.min_points_per_contact, low=1, high=1000, integer=True)
        check_range("fines_fraction", self.fines_fraction, low=0.0, high=0.5)


@dataclass
class GrainCrushResult:
    """History and outcome of one grain (SI)."""

    closure: np.ndarray  # platen approach after each load step (m)
    force: np.ndarray  # platen reaction after each load step (N)
    iterations: np.ndarray  # ADR iterations per load step
    converged: np.ndarray  # ADR converged per load step
    broken_bonds: np.ndarray  # cumulative broken bonds after each load step
    peak_force: float  # largest force before the failure (load drop): the crushing force
    peak_closure: float
    failed: bool
    height: float  # initial point-to-point height (m)
    fragments: GrainFragments | None = None
    stop_reason: str = ""
    split: bool = False  # ≥ 2 fragments of ≥ split_fraction of the volume each at the end (a chip is no failure)
    broken: bool = False  # what a strength population counts: split, or with stop_on = "load_drop" the load drop
    splitting_force: float = 0.0  # largest force of the run when it split (N), else 0
    extra: dict = field(default_factory=dict)


def has_split(fragments: GrainFragments, split_fraction: float) -> bool:
    """The splitting criterion: at least two fragments each hold ≥ ``split_fraction`` of the
    grain's volume (a chip, or fines, off an otherwise whole grain is no failure)."""
    return bool(np.count_nonzero(fragments.fragment_volumes >= split_fraction * fragments.grain_volume) >= 2)


def flaw_field(model, *, amplitude: float, length: float, seed: int) -> np.ndarray:
    """Per point φ = A·F(x − c_g) clipped to ±min(3A, 0.9) (F: :func:`geometry.random_field.gaussian_random_field`
    of correlation length ``length``, one draw per grain g with seed ``seed + g``, c_g its centroid)."""
    from geometry.random_field import gaussian_random_field

    out = np.zeros(model.point_count)
    starts = model.host_grain_point_start
    clip = min(3.0 * amplitude, 0.9)
    for g in range(model.grain_count):
        x = model.host_point_x[starts[g] : starts[g + 1]]
        f = gaussian_random_field(x - x.mean(axis=0), correlation_length=length, rng=np.random.default_rng(seed + g))
        out[starts[g] : starts[g + 1]] = np.clip(amplitude * f, -clip, clip)
    return out


def crush_grains(
    model,
    *,
    adr: ADROptions | None = None,
    options: CrushOptions | None = None,
    progress=None,
    surface_radius=None,
    tuning: ADRTuning | None = None,
):
    """Crush every grain of ``model`` between its own pair of platens, all in the same launches.

    Returns (list of :class:`GrainCrushResult`, final :class:`pd.state.State`, info dict with
    total ADR iterations, load steps and wall time). ``progress(step, n_running, forces)`` is
    called after each load step. ``surface_radius`` (m, scalar or per grain): the grains are
    spheres of this radius, and the platens meet the sphere's surface, not the lattice points
    under it (:class:`pd.loads.PlatenLoad`). ``tuning``: the ADR solver's
    :class:`pd.tuning.ADRTuning` (None: that of the model's device).
    """
    adr = adr or ADROptions()
    options = options or CrushOptions()
    t0 = time.perf_counter()
    G = model.grain_count
    state = State(model)
    solver = SolverADR(model, adr, tuning=tuning)
    kp = 0.0
    if options.platen_compliance > 0:
        e_mod = np.array([mt.youngs_modulus for mt in model.grain_materials])
        kp = e_mod * model.host_grain_spacing / options.platen_compliance
    patch = 0.0
    if options.contact_patch_ratio > 0:
        x = model.host_point_x
        patch = np.array([options.contact_patch_ratio * np.ptp(x[model.grain_slice(g), 2]) for g in range(G)])
    platen = PlatenLoad(model, stiffness=kp, patch_radius=patch, surface_radius=surface_radius)
    height = platen.initial_height.copy()
    if options.no_fail_depth > 0:
        z = model.host_point_x[:, 2]
        g = model.host_point_grain
        depth = options.no_fail_depth * model.host_grain_horizon[g]
        solver.set_no_fail_points((z > platen.host_top[g] - depth) | (z < platen.host_bottom[g] + depth))
    if options.flaw_amplitude > 0:
        solver.set_point_flaws(
            flaw_field(model, amplitude=options.flaw_amplitude, length=options.flaw_length, seed=options.flaw_seed)
        )
    running = np.ones(G, dtype=bool)
    hist_c = [[] for _ in range(G)]
    hist_f = [[] for _ in range(G)]
    hist_i = [[] for _ in range(G)]
    hist_ok = [[] for _ in range(G)]
    hist_b = [[] for _ in range(G)]
    peak = np.zeros(G)
    peak_c = np.zeros(G)
    broken_total = np.zeros(G, dtype=np.int64)
    failed = np.zeros(G, dtype=bool)
    reason = [""] * G
    total_iters = 0
    nsteps = 0
    frags_mode = options.stop_on == "fragments"
    collapse_mode = options.stop_on == "collapse"
    fmax = np.zeros(G)
    for step in range(options.max_load_steps):
        if not running.any():
            break
        factor = np.where(failed, options.post_failure_step_factor, 1.0)
        platen.begin_step(np.where(running, options.platen_step_ratio * factor * height, 0.0))
        res = solver.solve_load_step(state, platen, grains=np.flatnonzero(running))
        platen.end_step()
        nsteps += 1
        total_iters += int(res.iterations.max())
        f = res.platen_force
        broken_total += res.broken_bonds
        for g in np.flatnonzero(running):
            hist_c[g].append(platen.closure[g])
            hist_f[g].append(f[g])
            hist_i[g].append(res.iterations[g])
            hist_ok[g].append(bool(res.converged[g]))
            hist_b[g].append(broken_total[g])
            fmax[g] = max(fmax[g], f[g])
            if f[g] > peak[g] and not failed[g]:  # the strength is the peak before the failure
                peak[g] = f[g]
                peak_c[g] = platen.closure[g]
            if not failed[g] and broken_total[g] > 0 and f[g] < options.failure_drop * peak[g]:
                failed[g] = True
                if not (frags_mode or collapse_mode):
                    running[g] = False
                    reason[g] = "failure (load drop)"
            if collapse_mode and failed[g] and f[g] < options.collapse_fraction * fmax[g]:
                running[g] = False
                reason[g] = "collapsed"
        if frags_mode and np.any(failed & running):
            now = find_fragments(
                model, state, fines_fraction=options.fines_fraction, crushed_damage=options.crushed_damage
            )
            for g in np.flatnonzero(failed & running):
                if now[g].n_fragments >= 2:
                    running[g] = False
                    reason[g] = "fragmented"
        for g in np.flatnonzero(running):
            if platen.closure[g] >= options.max_strain * height[g]:
                running[g] = False
                reason[g] = "strain limit"
        if progress is not None:
            progress(step, int(running.sum()), f)
    for g in np.flatnonzero(running):
        reason[g] = "max load steps"
    frags = find_fragments(model, state, fines_fraction=options.fines_fraction, crushed_damage=options.crushed_damage)
    out = []
    for g in range(G):
        fr = frags[g]
        split = has_split(fr, options.split_fraction)
        out.append(
            GrainCrushResult(
                closure=np.asarray(hist_c[g]),
                force=np.asarray(hist_f[g]),
                iterations=np.asarray(hist_i[g], dtype=np.int64),
                converged=np.asarray(hist_ok[g], dtype=bool),
                broken_bonds=np.asarray(hist_b[g], dtype=np.int64),
                peak_force=float(peak[g]),
                peak_closure=float(peak_c[g]),
                failed=bool(failed[g]),
                height=float(height[g]),
                fragments=frags[g],
                stop_reason=reason[g],
                split=split,
                splitting_force=float(fmax[g]) if split else 0.0,
                broken=bool(failed[g]) if options.stop_on == "load_drop" else split,
            )
        )
    info = {"load_steps": nsteps, "adr_iterations": total_iters, "wall_time": time.perf_counter() - t0}
    return out, state, info
