"""PD breakage analysis of the candidates of one screening, all in ONE PD model.

The settings named below are the fields of one :class:`pd.crushing.GrainAnalysisOptions`
(``discretisation.spacing_ratio``, ``adr.check_interval``, …), built once from the scene's
``[pd]`` (coupling.breakage.hook.PdConfig.analysis_options) and passed down as ``options=``.
For every candidate grain (sphere, convex polyhedron or compound of convex pieces):

1. **Lattice** (body frame, origin at the centre of mass): cubic lattice of spacing
   h₀ = ``spacing_ratio`` · d_eq centred on the origin, points kept when inside the sphere or
   inside any convex piece (half-space test of each piece's hull: the union of pieces).
   The lattice is then scaled by h/h₀ with h = (V/N)^(1/3), so the material volume N·h³
   equals the body volume V exactly (|h/h₀ − 1| is the lattice's volume error, < 1 % at the
   paper's 0.055 d); children's masses then come straight from n·h³.
2. **Loads**: each contact force F_c (world, on the grain) is rotated into the body frame and
   spread evenly over the points within ``contact_radius_ratio`` · δ (default δ/2 ≈ 1.5 h)
   of its contact point, b_i += F_c / (n_c V_i) (at least ``min_points_per_contact`` nearest points).
   The set is made **self-equilibrated**: the residual net force F_r and moment M_r (the
   assembly is never exactly balanced) are removed by a d'Alembert body force density
   b_i += a + α × (x_i − x̄), a = −F_r/V, α = −J⁻¹ M_r (J the volume inertia tensor of the
   points), so Σ b V = 0 and Σ (x − x̄) × b V = 0 to round-off.
   With ``contact_no_fail_ratio`` > 0 the points within that · δ of a contact point keep all
   their bonds (a no-fail zone, as under a platen in pd.crushing), so a contact cannot chip
   the grain before it splits.
3. **Rigid-body motion**: nothing is fixed. The load is exactly self-equilibrated, so the
   rigid modes (zero stiffness) are not driven; what float32 round-off puts into them does not
   stretch bonds (the bond kinematics are exact for rigid motion) and is not used.
4. **Ramp**: the loads are ramped at ``loading_rate`` (Table 1: 1.6×10⁶ N/s): grain g's load
   factor rises by ``loading_rate · load_step_time / F_max,g`` per load step (F_max,g its
   largest contact force; at least ``min_load_steps`` steps), each step relaxed by ADR
   (pd.solver.SolverADR.step) for at most ``adr.max_iterations`` iterations (the scene's
   ``iterations_per_load_step``, Table 1: 500). Every ``adr.check_interval`` (25) iterations,
   per grain: bonds with stretch above max(1, α·max s/s_c)·s_c break (eq. 2; α =
   ``adr.break_localisation``, 0: every over-stretched bond; breaking at every single iteration lets the ADR transient pulverise the grain);
   converged (‖r‖ ≤ tolerance·‖f_ext‖ after the ramp, no bond broken) → frozen for the rest
   of the step; bonds broke → the grain's intact-bond graph is split into components (on
   CUDA by label propagation over those grains only, pd.fragments.component_summary; on the
   CPU scipy per grain) and a grain split into ≥ 2 major fragments stops loading for good (dead loads on a split grain have no
   equilibrium: going on would only pulverise it), or with ``after_split = "largest_piece"``
   its largest piece carries on the contact forces on that piece at the load reached, with no
   further ramp, to the end of that load step, splitting again where it must (the other pieces
   come to rest; pd.crushing.GrainAnalysisOptions); a grain whose major piece lost chips is
   loaded on what is left (:class:`PieceLoads`: contact rows and moments on the host, the
   balancing body force evaluated on the device). All candidates advance in the same
   launches; frozen grains cost little (their threads return at once).
5. **Breakage**: components of the intact-bond graph (pd.fragments; with ``crushed_damage`` < 1
   the crack-band rule of pd.fragments.find_fragments); components under
   ``fines_fraction`` (3 %) of the grain volume are fines. Broken = at least two major
   fragments (or none: the grain turned to fines, all of its volume is then fines).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from coupling.parallel import current_pool, map_chunked
from geometry.checks import ConfigError, check_positive
from geometry.rotation import quat_to_matrix

from coupling.breakage.contact_loads import (
    ContactSpread,
    PieceLoads,
    contact_distances2,
    contact_force_density,
    equilibrated_densities,
    self_equilibrate,
)

__all__ = [
    "GrainLoadCase",
    "diametral_cases",
    "FragmentPoints",
    "GrainBreakage",
    "BatchResult",
    "grain_lattice",
    "contact_no_fail_mask",
    "contact_distances2",
    "contact_force_density",
    "ContactSpread",
    "self_equilibrate",
    "equilibrated_densities",
    "PieceLoads",
    "BATCH_TIME_PARTS",
    "world_to_body",
    "analyse_grains",
    "analyse_grains_bounded",
]


def world_to_body(position, orientation, points=None, vectors=None):
    """Points x_b = Rᵀ(x − p) and vectors v_b = Rᵀ v in the body frame (R from ``orientation``)."""
    R = quat_to_matrix(orientation)
    p = np.asarray(position, dtype=np.float64).reshape(3)
    out = []
    if points is not None:
        out.append((np.asarray(points, dtype=np.float64).reshape(-1, 3) - p) @ R)
    if vectors is not None:
        out.append(np.asarray(vectors, dtype=np.float64).reshape(-1, 3) @ R)
    return out[0] if len(out) == 1 else tuple(out)


@dataclass(kw_only=True)
class GrainLoadCase:
    """One candidate: ``body_id``; shape in the body frame (``radius`` > 0 sphere, else
    ``pieces`` = list of (vertices (n,3) m, faces)); ``volume`` (m³, the body's); pose
    ``position`` (3,) m and ``orientation`` (x, y, z, w); ``gc`` (J/m²); contact
    ``points`` (k,3) m and ``forces`` (k,3) N on the grain, both world."""

    body_id: int
    volume: float
    gc: float
    position: np.ndarray
    orientation: np.ndarray
    points: np.ndarray
    forces: np.ndarray
    radius: float = 0.0
    pieces: list | None = None

    def __post_init__(self):
        check_positive("grain.volume", self.volume)
        check_positive("grain.gc", self.gc)
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        self.orientation = np.asarray(self.orientation, dtype=np.float64).reshape(4)
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.forces = np.asarray(self.forces, dtype=np.float64).reshape(-1, 3)
        if len(self.points) != len(self.forces):
            raise ConfigError(f"grain {self.body_id}: {len(self.points)} contact points but {len(self.forces)} forces")
        if (self.radius > 0) == bool(self.pieces):
            raise ConfigError(f"grain {self.body_id}: give exactly one of radius > 0 (sphere) or pieces")

    @property
    def equivalent_diameter(self) -> float:
        return (6.0 * self.volume / math.pi) ** (1.0 / 3.0)


def diametral_cases(coefficients, *, diameter: float, gc: float, youngs_modulus: float) -> list[GrainLoadCase]:
    """Spheres of ``diameter`` (m) at the origin, body ids 0, 1, ..., each loaded by a diametral
    pair of contact forces F_k = κ_k d^(3/2) sqrt(E G_c) along z (``coefficients`` κ_k)."""
    r = 0.5 * diameter
    unit = diameter**1.5 * math.sqrt(youngs_modulus * gc)
    return [
        GrainLoadCase(
            body_id=i,
            volume=math.pi / 6.0 * diameter**3,
            gc=gc,
            position=np.zeros(3),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
            points=[[0.0, 0.0, r], [0.0, 0.0, -r]],
            forces=[[0.0, 0.0, -k * unit], [0.0, 0.0, k * unit]],
            radius=r,
        )
        for i, k in enumerate(coefficients)
    ]


def _piece_planes(pieces) -> list[np.ndarray]:
    from scipy.spatial import ConvexHull

    return [ConvexHull(np.asarray(v, dtype=np.float64)).equations for v, _f in pieces]


def grain_lattice(*, volume: float, spacing_ratio: float, radius: float = 0.0, pieces=None) -> tuple[np.ndarray, float]:
    """Lattice points (N, 3) m (body frame) and spacing h (m) with N·h³ = ``volume`` (module doc, 1)."""
    check_positive("volume", volume)
    d_eq = (6.0 * volume / math.pi) ** (1.0 / 3.0)
    h0 = spacing_ratio * d_eq
    if radius > 0:
        lo, hi = np.full(3, -radius), np.full(3, radius)
        planes = None
    else:
        verts = np.concatenate([np.asarray(v, dtype=np.float64) for v, _f in pieces])
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        planes = _piece_planes(pieces)
    i0 = np.floor(lo / h0).astype(int)
    i1 = np.ceil(hi / h0).astype(int)
    axes = [np.arange(i0[k], i1[k] + 1) * h0 for k in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    if planes is None:
        inside = np.einsum("ij,ij->i", g, g) <= radius * radius
    else:
        inside = np.zeros(len(g), dtype=bool)
        for eq in planes:
            inside |= np.all(g @ eq[:, :3].T + eq[:, 3] <= 1e-12 * h0, axis=1)
    pts = g[inside]
    n = len(pts)
    if n < 8:
        raise ConfigError(
            f"pd.spacing_ratio = {spacing_ratio!r} gives only {n} lattice points for a grain of "
            f"d_eq = {d_eq:.3e} m (allowed range: spacing_ratio small enough for >= 8 points)"
        )
    h = (volume / n) ** (1.0 / 3.0)
    return pts * (h / h0), float(h)


@dataclass
class FragmentPoints:
    """One major fragment: reference ``points`` (n, 3) m in the parent's body frame, lattice
    ``spacing`` h (m) and material ``volume`` n·h³ (m³)."""

    points: np.ndarray
    spacing: float
    volume: float


@dataclass
class GrainBreakage:
    """PD outcome for one candidate (SI)."""

    body_id: int
    broken: bool
    fragments: list  #: list[FragmentPoints], largest first (all major pieces; one when intact)
    fines_volume: float  #: Σ volume of components < fines_fraction · grain volume (m³)
    fines_count: int
    grain_volume: float  #: N·h³ = body volume (m³)
    spacing: float  #: h (m)
    points: int
    iterations: int  #: ADR iterations spent on this grain
    load_steps: int
    load_factor: float  #: load factor reached (1 = the full current contact forces)
    max_contact_force: float  #: N
    broken_bonds: int


#: parts of :attr:`BatchResult.time_split`
BATCH_TIME_PARTS = ("iterations", "breaking", "components", "respread", "checks", "load_steps", "build", "fragments")


@dataclass
class BatchResult:
    """All candidates of one screening: per grain results and batch totals."""

    grains: list = field(default_factory=list)  #: list[GrainBreakage] in input order
    points: int = 0
    bonds: int = 0
    iterations: int = 0  #: ADR iterations of the batch (launch count / 3)
    #: Σ over grains of the grain's points × its ADR iterations while active (not converged,
    #: broken or done): the PD work; ÷ (points × iterations) = the batch's mean activity
    active_point_iterations: int = 0
    #: Σ over the batch's iterations of the points its launches covered (the finished grains at
    #: the end of the points are left out, SolverADR.set_launch_points); ≤ points × iterations
    launched_point_iterations: int = 0
    load_steps: int = 0
    wall_time: float = 0.0  #: s, PD model build + solve + fragments
    build_time: float = 0.0
    solve_time: float = 0.0
    #: s, where the batch's time went (:data:`BATCH_TIME_PARTS`; filled by :func:`analyse_grains`):
    #: ADR iterations to the sums read at each check (the device time of the bond kernels),
    #: bond breaking, component labels, re-spread loads of chipped grains, the rest of the checks,
    #: load steps, model build, fragments
    time_split: dict = field(default_factory=dict)
    #: what the checks did: checks (every ``check_interval`` iterations), grain checks (active grains
    #: summed over the checks), grew (grains that lost bonds at a check, labelled again), chipped
    #: (grains whose loads were re-spread on their major piece), split, label_sweeps (launches of
    #: the device labelling, pd.fragments.component_summary; 0 with host labels)
    check_counts: dict = field(default_factory=dict)


def _component_labels(model, bond_intact: np.ndarray, g: int) -> np.ndarray:
    """Per-point component label of grain g's intact-bond graph (host side, scipy)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    sl = model.grain_slice(g)
    n = sl.stop - sl.start
    src, dst, slot = model.grain_bond_list(g)
    keep = bond_intact[slot] != 0
    graph = coo_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _components(model, bond_intact: np.ndarray, g: int, fines_fraction: float):
    """(number of major components, per-point mask of major components) of grain g's
    intact-bond graph (the rule of pd.fragments.find_fragments: a component is major when its
    volume is ≥ fines_fraction of the grain's)."""
    lab = _component_labels(model, bond_intact, g)
    vol = np.bincount(lab, weights=model.host_point_volume[model.grain_slice(g)])
    major = vol >= fines_fraction * vol.sum()
    return int(np.count_nonzero(major)), major[lab]


def _largest_piece(model, bond_intact: np.ndarray, g: int, loaded: np.ndarray) -> np.ndarray:
    """Per-point mask of grain g's largest intact-bond component among the points ``loaded``
    (bonds never heal, so every component lies inside or outside the loaded piece)."""
    lab = _component_labels(model, bond_intact, g)
    vol = np.bincount(
        lab[loaded], weights=model.host_point_volume[model.grain_slice(g)][loaded], minlength=int(lab.max()) + 1
    )
    return lab == int(np.argmax(vol))


def _split_or_chipped(
    model,
    state,
    grains,
    fines_fraction: float,
    on_device,
    broken: np.ndarray,
    loaded_on: list,
    detached_count: np.ndarray,
    counts: dict | None = None,
) -> dict:
    """After new bonds broke in ``grains``: set ``broken[g]`` where grain g no longer has one
    major component; return {g: major-piece point mask} for the grains still whole that lost
    chips since the last call (their major piece shrank from ``loaded_on[g]``, which leaves
    ``detached_count[g]`` of the grain's points out). On the device
    (default on CUDA) from :func:`pd.fragments.component_summary`: 2·G counts come back, and
    the point masks only for the chipped grains (the major piece only ever shrinks, bonds
    never heal, so a changed count is a changed mask); else scipy per grain on the host."""
    if on_device is None:
        on_device = bool(getattr(model.device, "is_cuda", False))
    if not on_device:
        out = {}
        intact = state.bond_intact.numpy()
        for g in (int(g) for g in grains):
            nmaj, major = _components(model, intact, g, fines_fraction)
            if nmaj != 1:
                broken[g] = True
            elif not major.all() and not np.array_equal(major, loaded_on[g]):
                out[g] = major
        return out
    from pd.fragments import component_summary

    s = component_summary(model, state, grains, fines_fraction=fines_fraction)
    if counts is not None:
        counts["label_sweeps"] = counts.get("label_sweeps", 0) + s.sweeps
    grains = np.asarray(grains, dtype=np.int64)
    split = grains[s.major_count[grains] != 1]
    broken[split] = True
    whole = grains[s.major_count[grains] == 1]
    return s.major_masks(whole[s.minor_points[whole] != detached_count[whole]])


def contact_no_fail_mask(lattices, body_loads, radius_ratio: float) -> np.ndarray:
    """No-fail zone under the contacts (bool over all points of the batch, grain after grain):
    the points within ``radius_ratio`` · h of a contact point of their grain (``lattices``:
    per grain (points (n, 3) m, spacing h m) in the body frame; ``body_loads``: per grain
    (contact points (k, 3) m, forces) in the same frame, or None for an unloaded grain)."""
    masks = []
    for (pts, h), bl in zip(lattices, body_loads):
        m = np.zeros(len(pts), dtype=bool)
        if bl is not None and len(bl[0]):
            m = (contact_distances2(pts, bl[0]) <= (radius_ratio * h) ** 2).any(axis=0)
        masks.append(m)
    return np.concatenate(masks) if masks else np.zeros(0, dtype=bool)


def analyse_grains(cases: list, *, options, device: str = "cpu", labels_on_device: bool | None = None) -> BatchResult:
    """PD analysis of ``cases`` (list of :class:`GrainLoadCase`) in one PD model on ``device``
    (module doc) with ``options``, a :class:`pd.crushing.GrainAnalysisOptions` (the scene's:
    coupling.breakage.hook.PdConfig.analysis_options). ``labels_on_device``: components by label
    propagation on the device (None: on CUDA) or with scipy on the host, the same decisions."""
    import dataclasses

    import warp as wp

    from pd.fragments import find_fragments
    from pd.loads import PointForceLoad, assign_ranges
    from pd.model import ModelBuilder
    from pd.solver import SolverADR
    from pd.solver_kernels import SUM_EXTERNAL, SUM_RESIDUAL
    from pd.state import State

    out = BatchResult()
    if not cases:
        return out
    disc, adr = options.discretisation, options.adr
    spacing_ratio, horizon_ratio = disc.spacing_ratio, disc.horizon_ratio
    iterations_per_load_step, check_interval = int(adr.max_iterations), int(adr.check_interval)
    ramp_iterations, tolerance = int(adr.ramp_iterations), float(adr.tolerance)
    loading_rate, load_step_time = options.loading_rate, options.load_step_time
    min_load_steps, max_load_steps = options.min_load_steps, options.max_load_steps
    fines_fraction = options.fines_fraction
    go_on = options.after_split == "largest_piece"  # a split grain goes on loading its largest piece
    wp.config.quiet = True
    wp.init()
    t0 = time.perf_counter()
    # the grains in descending order of their largest contact force (= of their load steps): the
    # ones that finish first gather at the end of the points, which the launches then leave out
    # (SolverADR.set_launch_points); each grain is its own problem, results go back in input order
    order = np.argsort(
        [-float(np.linalg.norm(c.forces, axis=1).max()) if len(c.forces) else 0.0 for c in cases], kind="stable"
    )
    cases = [cases[k] for k in order]
    builder = ModelBuilder()
    lattices = []
    for c in cases:
        pts, h = grain_lattice(volume=c.volume, spacing_ratio=spacing_ratio, radius=c.radius, pieces=c.pieces)
        mat = dataclasses.replace(options.material, critical_energy_release_rate=float(c.gc))
        builder.add_grain(pts, spacing=h, horizon=horizon_ratio * h, material=mat, partial_volume=disc.partial_volume)
        lattices.append((pts, h))
    model = builder.finalize(device)
    G = model.grain_count
    fmax = np.zeros(G)
    body_loads = []
    for c in cases:
        if len(c.forces):
            body_loads.append(world_to_body(c.position, c.orientation, points=c.points, vectors=c.forces))
            fmax[len(body_loads) - 1] = float(np.linalg.norm(c.forces, axis=1).max())
        else:
            body_loads.append(None)

    spreads = [
        None
        if bl is None
        else ContactSpread(
            pts,
            h**3,
            *bl,
            radius=options.contact_radius_ratio * horizon_ratio * h,
            min_points=options.min_points_per_contact,
        )
        for (pts, h), bl in zip(lattices, body_loads)
    ]

    loaded_on = [np.ones(len(p), dtype=bool) for p, _h in lattices]
    load = PointForceLoad(model)
    detached = np.zeros(model.point_count, dtype=np.uint8)  # points cut off the loaded piece (host copy)
    detached_dev = wp.zeros(model.point_count, dtype=wp.uint8, device=model.device)
    pieces = PieceLoads(load, model, spreads)  # self-equilibrated contact loads (module doc 2)
    pieces.set(range(G), loaded_on, detached_dev)
    detached_count = np.zeros(G, dtype=np.int64)
    state = State(model)
    solver = SolverADR(model, adr)
    solver.allow_breaking = False  # bonds break only at the checks (solver.break_bonds, localised)
    if options.contact_no_fail_ratio > 0:
        solver.set_no_fail_points(
            contact_no_fail_mask(lattices, body_loads, options.contact_no_fail_ratio * horizon_ratio)
        )
    out.build_time = time.perf_counter() - t0
    split = dict.fromkeys(BATCH_TIME_PARTS, 0.0)
    split["build"] = out.build_time
    counts = {"checks": 0, "grain_checks": 0, "grew": 0, "chipped": 0, "split": 0, "label_sweeps": 0, "continued": 0}
    # per-grain ramp: factor increment per load step dF / F_max (at least min_load_steps steps)
    df = loading_rate * load_step_time
    nsteps = np.maximum(np.ceil(fmax / df), min_load_steps).astype(np.int64)
    nsteps[fmax <= 0] = 0
    if nsteps.max() > max_load_steps:
        raise ConfigError(
            f"pd: {int(nsteps.max())} load steps needed (largest contact force {fmax.max():.3g} N at "
            f"loading_rate * load_step_time = {df:.3g} N per step) > pd.max_load_steps = {max_load_steps}"
        )
    point_end = np.asarray(model.host_grain_point_start[1:], dtype=np.int64)

    extent = [model.point_count]

    def activate(mask):
        """grain_active = ``mask``; the launches end with the last active grain's points."""
        solver.grain_active.assign(mask.astype(np.int32))
        on = np.flatnonzero(mask)
        extent[0] = int(point_end[on[-1]]) if on.size else model.point_count
        solver.set_launch_points(extent[0])

    factor = np.zeros(G)
    iters = np.zeros(G, dtype=np.int64)
    steps_done = np.zeros(G, dtype=np.int64)
    broken = np.zeros(G, dtype=bool)
    halted = broken if not go_on else np.zeros(G, dtype=bool)  # grains that stop loading before their ramp ends
    bonds_checked = np.zeros(G, dtype=np.int64)
    t1 = time.perf_counter()
    k = 0
    total_iters = 0
    peak_ext = np.zeros(G)
    from coupling.io.progress import report_activity

    while True:
        running = (~halted) & (steps_done < nsteps)
        if not running.any():
            break
        report_activity(
            f"PD load step {k + 1} (of at most {int(nsteps.max())}): {int(running.sum())} of {G} grain(s) "
            f"loading, {int(broken.sum())} broken"
        )
        tc = time.perf_counter()
        new = np.where(running, np.minimum(1.0, (steps_done + 1) / np.maximum(nsteps, 1)), factor)
        load.begin_step(factor, new)
        active = running.copy()
        solver.reset_sums()
        activate(active)
        it = 0
        split["load_steps"] += time.perf_counter() - tc
        while it < iterations_per_load_step and active.any():
            tc = time.perf_counter()
            nrun = min(check_interval, iterations_per_load_step - it)
            for _ in range(nrun):
                solver.step(state, state, None, load, ramp=min(1.0, (it + 1) / ramp_iterations))
                it += 1
            iters[active] += nrun
            total_iters += nrun
            out.launched_point_iterations += extent[0] * nrun
            sums = solver.last_sums()  # host sync: the iterations' device time ends here
            td = time.perf_counter()
            split["iterations"] += td - tc
            counts["checks"] += 1
            counts["grain_checks"] += int(np.count_nonzero(active))
            if not np.all(np.isfinite(sums[active])):
                raise FloatingPointError("PD ADR produced a non-finite value under contact loads")
            # break the most stretched bonds (s > max(1, α max s/s_c) · s_c); split grains
            # stop loading (dead loads on a split grain have no equilibrium)
            nbk = solver.break_bonds(state, np.flatnonzero(active))
            tc = time.perf_counter()
            split["breaking"] += tc - td
            activate(active)
            nb = bonds_checked + nbk
            grew = active & (nbk > 0)
            if grew.any():
                counts["grew"] += int(np.count_nonzero(grew))
                bonds_checked[grew] = nb[grew]
                chips = _split_or_chipped(
                    model,
                    state,
                    np.flatnonzero(grew),
                    fines_fraction,
                    labels_on_device,
                    broken,
                    loaded_on,
                    detached_count,
                    counts,
                )
                counts["chipped"] += len(chips)
                if go_on and (grew & broken).any():
                    # split grains: their largest piece (of what was loaded) carries the load still
                    # on it, no more (this load step is their last): it relaxes under that load to
                    # the end of the step, splitting again where it must
                    nsteps[grew & broken] = np.minimum(nsteps[grew & broken], steps_done[grew & broken] + 1)
                    intact = state.bond_intact.numpy()
                    for g in np.flatnonzero(grew & broken):
                        piece = _largest_piece(model, intact, int(g), loaded_on[g])
                        if not np.array_equal(piece, loaded_on[g]):
                            chips[int(g)] = piece
                            counts["continued"] += 1
                td = time.perf_counter()
                split["components"] += td - tc
                tc = td
                if chips:
                    # chips broke off: the contacts now push on what is left of each grain (the
                    # neighbour follows the surface), detached points come to rest; all chipped
                    # grains of the check at once, their slices uploaded in few copies
                    cg = sorted(chips)
                    sls = [model.grain_slice(g) for g in cg]
                    for g, sl in zip(cg, sls):
                        loaded_on[g] = chips[g]
                        detached[sl] = ~chips[g]
                        detached_count[g] = len(chips[g]) - int(np.count_nonzero(chips[g]))
                    assign_ranges(detached_dev, detached, [sl.start for sl in sls], [sl.stop for sl in sls])
                    pieces.set(cg, [chips[g] for g in cg], detached_dev)
                    state.zero_motion_where(detached_dev)  # every detached point of the batch (one launch)
                    td = time.perf_counter()
                    split["respread"] += td - tc
                    tc = td
                active &= ~halted
            res = np.sqrt(np.maximum(sums[:, SUM_RESIDUAL], 0.0))
            ext = np.sqrt(np.maximum(sums[:, SUM_EXTERNAL], 0.0))
            peak_ext = np.maximum(peak_ext, np.where(active, ext, 0.0))
            ref = np.maximum(ext, 1e-3 * peak_ext)
            done = active & (it >= ramp_iterations) & (res <= tolerance * ref) & (ref > 0) & ~grew
            active &= ~done
            activate(active)
            split["checks"] += time.perf_counter() - tc
        tc = time.perf_counter()
        load.end_step()
        factor = new
        steps_done[running] += 1
        k += 1
        split["load_steps"] += time.perf_counter() - tc
    solver.grain_active.assign(np.ones(G, dtype=np.int32))
    solver.set_launch_points(None)
    bonds = solver.grain_broken_bonds.numpy().astype(np.int64)
    out.solve_time = time.perf_counter() - t1
    tc = time.perf_counter()
    frs = find_fragments(model, state, fines_fraction=fines_fraction, crushed_damage=options.crushed_damage)
    for g, (c, (pts, h)) in enumerate(zip(cases, lattices)):
        fr = frs[g]
        vol_pt = h**3
        frags = []
        for j in range(fr.n_fragments):
            p = pts[fr.point_fragment == j]
            frags.append(FragmentPoints(points=p, spacing=h, volume=len(p) * vol_pt))
        out.grains.append(
            GrainBreakage(
                body_id=int(c.body_id),
                broken=bool(fr.n_fragments != 1),
                fragments=frags,
                fines_volume=float(np.count_nonzero(fr.point_fragment < 0) * vol_pt),
                fines_count=int(fr.fines_count),
                grain_volume=float(len(pts) * vol_pt),
                spacing=float(h),
                points=int(len(pts)),
                iterations=int(iters[g]),
                load_steps=int(steps_done[g]),
                load_factor=float(factor[g]),
                max_contact_force=float(fmax[g]),
                broken_bonds=int(bonds[g]),
            )
        )
    back = np.empty_like(order)
    back[order] = np.arange(len(order))
    out.grains = [out.grains[k] for k in back]  # input order
    out.points = int(model.point_count)
    out.bonds = int(model.bond_count)
    out.iterations = total_iters
    out.active_point_iterations = int((iters * np.diff(model.host_grain_point_start)).sum())
    out.load_steps = k
    out.wall_time = time.perf_counter() - t0
    split["fragments"] = time.perf_counter() - tc
    out.time_split = split
    counts["split"] = int(np.count_nonzero(broken))
    out.check_counts = counts
    return out


def _analyse_chunk(chunk, *, options, device: str = "cpu", labels_on_device: bool | None = None) -> list:
    """One rank's contiguous block of candidates in one PD model (module level: picklable)."""
    return analyse_grains(list(chunk), options=options, device=device, labels_on_device=labels_on_device).grains


def analyse_grains_shared(
    cases: list, *, options, device: str = "cpu", labels_on_device: bool | None = None
) -> BatchResult:
    """:func:`analyse_grains`, spread over the case's MPI rank group when one serves it.

    Inside a :class:`coupling.parallel.WorkPool` (``[sweep] ranks_per_case > 1``) each rank of
    the group takes one contiguous block of the candidates (``coupling.parallel.map_chunked``)
    and analyses it in one batched PD model on its own device; results come back in input
    order, so the breakage events are the same for any number of ranks (each grain's ADR
    damping is its own reduction). Without a pool this is :func:`analyse_grains` itself.
    ``iterations`` of a shared batch is the largest per-grain count (ranks run concurrently).
    """
    if current_pool() is None or len(cases) < 2:
        return analyse_grains(cases, options=options, device=device, labels_on_device=labels_on_device)
    t0 = time.perf_counter()
    grains = map_chunked(
        partial(_analyse_chunk, options=options, device=device, labels_on_device=labels_on_device), cases
    )
    return BatchResult(
        grains=grains,
        points=int(sum(g.points for g in grains)),
        iterations=int(max(g.iterations for g in grains)),
        wall_time=time.perf_counter() - t0,
        active_point_iterations=int(sum(g.points * g.iterations for g in grains)),
    )


def lattice_points_per_grain(spacing_ratio: float) -> float:
    """Expected lattice points of one grain, any size: N = V/h³ = (π/6) d³ / (s d)³ = π/(6 s³)
    (3147 at the paper's s = h/d = 0.055)."""
    return math.pi / (6.0 * spacing_ratio**3)


def analyse_grains_bounded(
    cases: list, *, options, max_batch_points: int = 0, device: str = "cpu", labels_on_device: bool | None = None
) -> BatchResult:
    """:func:`analyse_grains_shared` in consecutive blocks of candidates of at most
    ``max_batch_points`` lattice points each (estimated, :func:`lattice_points_per_grain`; 0 = one
    block), one after another: the device memory of a PD model (about 1 kB a point: 122 bond
    slots of 5 B, on CUDA their 16-bit deltas for the compact slot loads, 2 B a slot, and the
    state) and the host slot table of its build (0.5 kB a point) stay bounded
    when a screening of a large assembly hands over thousands of grains. Each grain is its own
    problem in a batch, so the per-grain results are those of one block; the totals add up
    (``iterations``: the blocks' sum, they run in turn; ``load_steps``: the largest)."""
    per_block = len(cases)
    if max_batch_points > 0:
        per_block = max(1, int(max_batch_points // lattice_points_per_grain(options.discretisation.spacing_ratio)))
    shared = partial(analyse_grains_shared, options=options, device=device, labels_on_device=labels_on_device)
    if len(cases) <= per_block:
        return shared(cases)
    out = BatchResult()
    for k in range(0, len(cases), per_block):
        r = shared(cases[k : k + per_block])
        out.grains.extend(r.grains)
        out.points += r.points
        out.bonds += r.bonds
        out.iterations += r.iterations
        out.active_point_iterations += r.active_point_iterations
        out.launched_point_iterations += r.launched_point_iterations
        out.load_steps = max(out.load_steps, r.load_steps)
        out.wall_time += r.wall_time
        out.build_time += r.build_time
        out.solve_time += r.solve_time
        for key, v in r.time_split.items():
            out.time_split[key] = out.time_split.get(key, 0.0) + v
        for key, v in r.check_counts.items():
            out.check_counts[key] = out.check_counts.get(key, 0) + v
    return out
