"""PD–NSCD breakage exchange: configs of the ``[crushing]`` / ``[pd]`` tables and the hook.

:class:`BreakageHook` is called by the run loop (coupling/jobs/run.py) every
``crushing.screening_interval_steps`` steps (paper: 600). One call:

1. **screening** (coupling/breakage/screening.py): contact forces per grain from the last NSCD step,
   unbalanced force ratios, candidates with max contact force > 0.8 F_c, d ≥ 0.25 mm,
   grain and system unbalanced ratios < 0.02;
2. **PD** (coupling/breakage/pd_exchange.py): all candidates in ONE PD model under their current
   contact forces, ramped at ``pd.loading_rate``;
3. **geometry** (coupling/breakage/replacement.py): fragments → child bodies (hull or CoACD compound),
   eq. 4 toughness, mass from the PD material volume, shrunk so nothing new overlaps; the
   broken grains in worker processes (``crushing.geometry_workers``, coupling/breakage/geometry_pool.py:
   the same children as serially);
4. **exchange**: ``sim.replace_bodies`` (one NSCD model rebuild, children at rest), events
   written to ``/events/breakage`` (one row per broken grain) and ``/events/screening`` (one
   row per screening), then ``crushing.relax_steps`` (paper: 600) steps with the platen held.

Toughness of the original grains, eq. 3: G_c = G_c0 [−ln U]^(2/ψ) (V/V_0)^(−2/ψ), V_0 the
volume of a sphere of ``reference_diameter`` (1 mm unless stated: Table 1 gives G_c0 = 15 J/m²
without a reference size; the text's base case is 30 J/m² at 1.7 mm). U is drawn per
original grain id from ``numpy.random.default_rng(scene.seed + 7919)``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numpy as np

from coupling.io.config_io import from_dict
from geometry.checks import ConfigError, check_choice, check_positive, check_range
from pd.constants import HORIZON_RATIO  # no Warp: this module validates [pd] without the kernels

__all__ = ["CrushingConfig", "PdConfig", "crushing_configs", "BreakageHook", "crushing_summary", "initial_gc", "NWALLS"]

NWALLS = 6

#: κ of F_c = κ d^(3/2) sqrt(E G_c) for this PD at the default [pd] settings (h = 0.055 d,
#: contact forces over δ/2, 4 N per load step, 500 iterations): a 1 mm sphere at 15 J/m² under
#: a diametral pair stays whole at κ = 2.0 and splits at 2.8 (calibrate_contact_coefficient,
#: 2026-12-13, docs/coupling.md); 2.4 ≈ their geometric mean. The paper's own 30 MPa for
#: 1.7 mm at 30 J/m² gives 0.714 (screening.PAPER_CRUSHING_COEFFICIENT).
DEFAULT_CRUSHING_COEFFICIENT = 2.4


@dataclass(kw_only=True)
class CrushingConfig:
    """``[crushing]``: screening, strength statistics and fragment rules (Table 1 defaults)."""

    screening_interval_steps: int = 600  #: NSCD steps between screenings (paper: 600)
    relax_steps: int = 600  #: platen held this many steps after a breakage exchange (paper: 600)
    force_threshold_fraction: float = 0.8  #: candidates: max contact force > this × F_c
    crushing_coefficient: float = DEFAULT_CRUSHING_COEFFICIENT  #: κ in F_c = κ d^1.5 sqrt(E G_c)
    min_diameter: float = 0.25e-3  #: m, smaller grains are not crushable (Table 1: 0.25 mm)
    unbalanced_limit: float = 0.02  #: grain and system unbalanced force ratio limit
    gc0: float = 15.0  #: J/m², Table 1
    reference_diameter: float = 1.0e-3  #: m, diameter of V_0 in eq. 3
    weibull_modulus: float = 3.1  #: ψ, Table 1
    weibull_draw: bool = True  #: false: U = 1/e for every grain (G_c = G_c0 (V/V0)^(-2/ψ))
    fines_fraction: float = 0.03  #: fragments below this share of the parent are fines
    convexity_threshold: float = 0.85
    convex_diameter: float = 1.0e-3  #: m, smaller fragments are taken convex
    decomposition_threshold: float = 0.1  #: CoACD concavity threshold (docs/study.md: 0.1)
    decomposition_smoothing: int = 15  #: Taubin rounds on the voxel surface before CoACD (study: 10-20)
    decomposition_time_limit: float = 30.0  #: s per fragment, then the hull (0: unbounded)
    max_pieces: int = 8  #: CoACD pieces per compound
    max_hull_vertices: int = 32  #: per convex piece (the NSCD hull budget)
    max_candidates: int = 0  #: > 0: at most this many PD analyses per screening (highest load first)
    #: processes for the child shapes of a screening's broken grains (coupling.breakage.geometry_pool):
    #: 0 = automatic, min(broken grains, usable CPUs // MPI ranks on this node, 8); 1 = serial (in this
    #: process); N > 1 = at most N
    geometry_workers: int = 0

    def __post_init__(self):
        check_range("screening_interval_steps", self.screening_interval_steps, low=1, high=10**7, integer=True)
        check_range("relax_steps", self.relax_steps, low=0, high=10**7, integer=True)
        check_range("force_threshold_fraction", self.force_threshold_fraction, low=0.0, high=10.0, low_inclusive=False)
        check_range("crushing_coefficient", self.crushing_coefficient, low=1e-3, high=1e3)
        check_range("min_diameter", self.min_diameter, low=0.0, high=1.0)
        check_range("unbalanced_limit", self.unbalanced_limit, low=0.0, high=1e6, low_inclusive=False)
        check_range("gc0", self.gc0, low=1e-6, high=1e6)
        check_range("reference_diameter", self.reference_diameter, low=1e-9, high=1.0)
        check_range("weibull_modulus", self.weibull_modulus, low=0.1, high=100.0)
        if not isinstance(self.weibull_draw, bool):
            raise ConfigError(f"weibull_draw must be true or false, got {self.weibull_draw!r}")
        check_range("fines_fraction", self.fines_fraction, low=0.0, high=0.5)
        check_range("convexity_threshold", self.convexity_threshold, low=0.0, high=1.0)
        check_range("convex_diameter", self.convex_diameter, low=0.0, high=1.0)
        check_range("decomposition_threshold", self.decomposition_threshold, low=0.01, high=1.0)
        check_range("decomposition_smoothing", self.decomposition_smoothing, low=0, high=200, integer=True)
        check_range("decomposition_time_limit", self.decomposition_time_limit, low=0.0, high=3600.0)
        check_range("max_pieces", self.max_pieces, low=1, high=64, integer=True)
        check_range("max_hull_vertices", self.max_hull_vertices, low=8, high=128, integer=True)
        check_range("max_candidates", self.max_candidates, low=0, high=10**7, integer=True)
        check_range("geometry_workers", self.geometry_workers, low=0, high=256, integer=True)

    @property
    def reference_volume(self) -> float:
        """V_0 = π d_ref³ / 6 (m³)."""
        return math.pi / 6.0 * self.reference_diameter**3


@dataclass(kw_only=True)
class PdConfig:
    """``[pd]``: discretisation and quasi-static loading of the breakage analyses (Table 1).

    E, ν and ρ are the scene's ``[material]`` values (100 GPa, 0.15, 2650 kg/m³ in Table 1;
    the ×30 density scaling is NSCD's only). ``load_step_time`` (s) is this code's choice:
    the force increment per load step is ``loading_rate · load_step_time`` (4 N by default).
    """

    spacing_ratio: float = 0.055  #: h / d_eq (paper: 0.055, ~3000 points per grain)
    horizon_ratio: float = HORIZON_RATIO  #: δ / h
    loading_rate: float = 1.6e6  #: N/s (Table 1)
    load_step_time: float = 2.5e-6  #: s per load step
    iterations_per_load_step: int = 500  #: ADR iterations per load step (Table 1)
    min_load_steps: int = 2
    max_load_steps: int = 2000
    contact_radius_ratio: float = 0.5  #: contact force spread over points within this × δ
    min_points_per_contact: int = 4
    tolerance: float = 1.0e-3  #: ADR relative residual
    check_interval: int = 25  #: ADR iterations between convergence / bond-breaking checks
    ramp_iterations: int = 50
    break_localisation: float = 0.0  #: at each check break bonds with s ≥ max(1, α max s/s_c) s_c
    partial_volume: bool = True
    fast_math: bool = True  #: CUDA bond kernels built with fast math (pd.solver.ADROptions.fast_math; CPU: ignored)
    #: after a grain split: "stop" loading it, or relax its "largest_piece" under the load reached
    #: to the end of that load step (pd.crushing.GrainAnalysisOptions.after_split)
    after_split: str = "stop"
    #: damage from which points are crack-band material in the fragment count (1 = off;
    #: pd.fragments.find_fragments)
    crushed_damage: float = 1.0
    #: no-fail zone under the contacts: points within this × δ of a contact point keep their
    #: bonds, so a contact cannot chip the grain before it splits (0 = off;
    #: pd.crushing.GrainAnalysisOptions.contact_no_fail_ratio)
    contact_no_fail_ratio: float = 0.0
    #: at most this many lattice points per PD model: a screening's candidates run in blocks
    #: (coupling.breakage.pd_exchange.analyse_grains_bounded; 4 M ≈ 1270 grains at h = 0.055 d, about 3 GB
    #: on the device); 0 = every candidate in one model
    max_batch_points: int = 4_000_000
    device: str = "cpu"

    def __post_init__(self):
        check_range("spacing_ratio", self.spacing_ratio, low=0.01, high=0.4)
        check_range("horizon_ratio", self.horizon_ratio, low=1.0, high=6.0, low_inclusive=False)
        check_positive("loading_rate", self.loading_rate)
        check_positive("load_step_time", self.load_step_time)
        check_range("iterations_per_load_step", self.iterations_per_load_step, low=1, high=10**6, integer=True)
        check_range("min_load_steps", self.min_load_steps, low=1, high=10**5, integer=True)
        check_range("max_load_steps", self.max_load_steps, low=self.min_load_steps, high=10**6, integer=True)
        check_range("contact_radius_ratio", self.contact_radius_ratio, low=0.0, high=10.0, low_inclusive=False)
        check_range("min_points_per_contact", self.min_points_per_contact, low=1, high=1000, integer=True)
        check_range("tolerance", self.tolerance, low=0.0, high=1.0, low_inclusive=False)
        check_range("check_interval", self.check_interval, low=1, high=10**5, integer=True)
        check_range("ramp_iterations", self.ramp_iterations, low=1, high=10**6, integer=True)
        check_range("break_localisation", self.break_localisation, low=0.0, high=1.0)
        if not isinstance(self.partial_volume, bool):
            raise ConfigError(f"partial_volume must be true or false, got {self.partial_volume!r}")
        if not isinstance(self.fast_math, bool):
            raise ConfigError(f"fast_math must be true or false, got {self.fast_math!r}")
        check_range("max_batch_points", self.max_batch_points, low=0, high=10**9, integer=True)
        check_choice("after_split", self.after_split, {"stop", "largest_piece"})
        check_range("crushed_damage", self.crushed_damage, low=0.5, high=1.0)
        check_range("contact_no_fail_ratio", self.contact_no_fail_ratio, low=0.0, high=10.0)
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            check_choice("device", self.device, {"cpu", "cuda", "cuda:0"})

    def analysis_options(self, *, young_modulus: float, poisson_ratio: float, density: float, fines_fraction: float):
        """The one :class:`pd.crushing.GrainAnalysisOptions` of these settings, with the scene's
        ``[material]`` E (Pa), ν, ρ (kg/m³) and ``[crushing] fines_fraction``
        (coupling.breakage.pd_exchange.analyse_grains; ``device`` and ``max_batch_points`` decide where
        and in how many blocks it runs, not its results)."""
        from pd.crushing import GrainAnalysisOptions
        from pd.model import Discretisation, Material
        from pd.solver import ADROptions

        return GrainAnalysisOptions(
            material=Material(
                youngs_modulus=float(young_modulus), poisson_ratio=float(poisson_ratio), density=float(density)
            ),
            discretisation=Discretisation(
                spacing_ratio=self.spacing_ratio, horizon_ratio=self.horizon_ratio, partial_volume=self.partial_volume
            ),
            adr=ADROptions(
                max_iterations=int(self.iterations_per_load_step),
                tolerance=float(self.tolerance),
                check_interval=int(self.check_interval),
                ramp_iterations=int(self.ramp_iterations),
                break_localisation=float(self.break_localisation),
                fast_math=bool(self.fast_math),
            ),
            loading_rate=self.loading_rate,
            load_step_time=self.load_step_time,
            min_load_steps=self.min_load_steps,
            max_load_steps=self.max_load_steps,
            contact_radius_ratio=self.contact_radius_ratio,
            min_points_per_contact=self.min_points_per_contact,
            fines_fraction=float(fines_fraction),
            after_split=self.after_split,
            crushed_damage=float(self.crushed_damage),
            contact_no_fail_ratio=float(self.contact_no_fail_ratio),
        )


def crushing_configs(scene, *, source: str | None = None) -> tuple[CrushingConfig, PdConfig]:
    """Validate the scene's raw ``[crushing]`` and ``[pd]`` tables (unknown keys and out-of-range
    values raise :class:`ConfigError` naming ``crushing.<key>`` / ``pd.<key>`` and ``source``)."""
    if not scene.has("crushing"):
        raise ConfigError("crushing_configs: the scene has no 'crushing' effect")
    c = from_dict(CrushingConfig, scene.crushing, source=source, prefix="crushing.")
    p = from_dict(PdConfig, scene.pd, source=source, prefix="pd.")
    return c, p


def initial_gc(ids, volumes, cfg: CrushingConfig, seed: int) -> np.ndarray:
    """Eq. 3 for original grains: U drawn per grain id (the id-th draw of the seeded stream)."""
    ids = np.asarray(ids, dtype=np.int64)
    vol = np.asarray(volumes, dtype=np.float64)
    size = (vol / cfg.reference_volume) ** (-2.0 / cfg.weibull_modulus)
    if not cfg.weibull_draw:
        return cfg.gc0 * size
    rng = np.random.default_rng(int(seed) + 7919)
    u = rng.uniform(np.finfo(np.float64).tiny, 1.0, size=int(ids.max()) + 1 if ids.size else 0)
    return cfg.gc0 * (-np.log(u[ids])) ** (2.0 / cfg.weibull_modulus) * size


def _equivalent_diameter(bodies) -> np.ndarray:
    return np.where(bodies.radius > 0, 2.0 * bodies.radius, np.cbrt(6.0 * bodies.volume / math.pi))


class BreakageHook:
    """The crushing coupling as a run-loop hook (module docstring)."""

    is_breakage_hook = True
    #: a screening's PD batch cannot be interrupted: a run with a deadline starts one only when
    #: it fits (coupling.jobs.run.ShearLoop; the call returns ``candidates``, the PD analyses it ran)
    may_run_long = True
    call_name = "screening"

    def __init__(
        self,
        *,
        crushing: CrushingConfig,
        pd: PdConfig,
        young_modulus: float,
        poisson_ratio: float,
        density: float,
        seed: int = 0,
        concave_fragments: bool = True,
    ):
        self.cfg = crushing
        self.pd = pd
        self.E = float(young_modulus)
        self.nu = float(poisson_ratio)
        self.density = float(density)
        self.seed = int(seed)
        #: the PD analyses' settings ([pd], [material], [crushing] fines_fraction) as one object
        self.analysis = pd.analysis_options(
            young_modulus=self.E, poisson_ratio=self.nu, density=self.density, fines_fraction=crushing.fines_fraction
        )
        self.concave = bool(concave_fragments)
        self.every_steps = int(crushing.screening_interval_steps)
        self.gc: dict[int, float] = {}
        self.timings = {"nscd": 0.0, "screening": 0.0, "pd": 0.0, "geometry": 0.0, "rebuild": 0.0}
        self.counts = {
            "screenings": 0,
            "candidates": 0,
            "analysed": 0,
            "broken": 0,
            "children": 0,
            "pd_points": 0,
            "pd_iterations": 0,
            "pd_point_iterations": 0,
            "pd_active_point_iterations": 0,
        }
        #: s, the PD batches' time split summed over the screenings (coupling.breakage.pd_exchange.BATCH_TIME_PARTS)
        self.pd_time_split: dict[str, float] = {}
        self.fines_volume = 0.0
        self.fines_mass = 0.0
        self.volume_gap = 0.0
        self._last_end = time.perf_counter()
        from coupling.breakage.geometry_pool import GeometryPool

        #: worker processes of the geometry phase (started on first use, see :meth:`close`)
        self.geometry_pool = GeometryPool(crushing.geometry_workers)

    def close(self) -> None:
        """Stop the geometry worker processes (run_scene calls this when the run ends; a later
        screening starts new ones)."""
        self.geometry_pool.close()

    @classmethod
    def from_scene(cls, scene, *, source: str | None = None) -> "BreakageHook":
        c, p = crushing_configs(scene, source=source)
        m = scene.material
        return cls(
            crushing=c,
            pd=p,
            young_modulus=m.young_modulus,
            poisson_ratio=m.poisson_ratio,
            density=m.density,
            seed=scene.seed,
            concave_fragments=scene.has("concave_fragments"),
        )

    # -- toughness bookkeeping
    def _ensure_gc(self, bodies, records=None) -> None:
        missing = [int(i) for i in bodies.ids if int(i) not in self.gc]
        if not missing:
            return
        if records is not None and "breakage" in records.h5["events"]:
            g = records.h5["events"]["breakage"]
            for ch, gcs in zip(g["children"][()], g["child_gc"][()]):
                for i, v in zip(json.loads(ch), json.loads(gcs)):
                    self.gc[int(i)] = float(v)
        rows = [bodies.row_of(i) for i in missing if i not in self.gc]
        orig = [r for r in rows if bodies.generation[r] == 0]
        if orig:
            vals = initial_gc(bodies.ids[orig], bodies.volume[orig], self.cfg, self.seed)
            for r, v in zip(orig, vals):
                self.gc[int(bodies.ids[r])] = float(v)
        left = [int(i) for i in bodies.ids if int(i) not in self.gc]
        if left:
            raise RuntimeError(f"no G_c known for child bodies {left[:5]} (records lack their breakage events)")

    def gc_of(self, bodies, records=None) -> np.ndarray:
        """G_c (J/m²) of every body-table row."""
        self._ensure_gc(bodies, records)
        return np.array([self.gc[int(i)] for i in bodies.ids])

    # -- one screening + exchange
    def __call__(self, run) -> dict:
        from coupling.breakage.pd_exchange import BATCH_TIME_PARTS, GrainLoadCase
        from coupling.breakage.replacement import ReplacementOptions
        from coupling.breakage.screening import grain_contact_forces, screen_grains

        t0 = time.perf_counter()
        if self._last_end is not None:
            self.timings["nscd"] += t0 - self._last_end
        sim = run.sim
        bt = sim.bodies
        n = len(bt)
        c = sim.contacts_numpy()  # fields copied on first use: body_a, body_b, force here
        gather = getattr(sim, "gather_contacts", None)
        loads = grain_contact_forces(c, n_walls=NWALLS, n_grains=n, points=gather is None)
        ext = bt.mass[:, None] * sim.gravity[None, :] if np.any(sim.gravity) else None
        ratio, system = loads.unbalanced_ratio(ext)
        d = _equivalent_diameter(bt)
        gc = self.gc_of(bt, run.records)
        scr = screen_grains(
            diameter=d,
            critical_energy_release_rate=gc,
            max_force=loads.max_force,
            unbalanced_ratio=ratio,
            system_unbalanced=system,
            youngs_modulus=self.E,
            coefficient=self.cfg.crushing_coefficient,
            threshold_fraction=self.cfg.force_threshold_fraction,
            min_diameter=self.cfg.min_diameter,
            unbalanced_limit=self.cfg.unbalanced_limit,
            max_candidates=self.cfg.max_candidates,
        )
        # candidates only: their poses and contact points (a device gather, not the whole assembly)
        rows = np.asarray(scr.candidates, dtype=np.int64)
        pos, quat = sim.grain_poses(rows)
        if gather is not None and rows.size:
            idx = [loads.contacts_of(row) for row in rows]
            pts = np.split(
                gather("point", np.concatenate(idx)).astype(np.float64), np.cumsum([len(i) for i in idx])[:-1]
            )
        cases = []
        for k, row in enumerate(rows):
            if gather is not None:
                s, e = int(loads.start[row]), int(loads.start[row] + loads.count[row])
                p, f = pts[k].reshape(-1, 3), loads.force[s:e]
            else:
                p, f = loads.of(row)
            cases.append(
                GrainLoadCase(
                    body_id=int(bt.ids[row]),
                    volume=float(bt.volume[row]),
                    gc=float(gc[row]),
                    position=pos[k],
                    orientation=quat[k],
                    points=p,
                    forces=f,
                    radius=float(bt.radius[row]),
                    pieces=bt.pieces[row],
                )
            )
        t1 = time.perf_counter()
        self.timings["screening"] += t1 - t0
        info = {"candidates": len(cases), "broken": 0, "children": 0}
        batch = None
        replacements = {}
        events = []
        if cases:
            batch = self.analyse(cases)
            t2 = time.perf_counter()
            self.timings["pd"] += t2 - t1
            self.counts["pd_points"] += batch.points
            self.counts["pd_iterations"] += batch.iterations
            self.counts["pd_point_iterations"] += batch.points * batch.iterations  # PD work at full activity
            self.counts["pd_active_point_iterations"] += batch.active_point_iterations
            for key, v in batch.time_split.items():
                self.pd_time_split[key] = self.pd_time_split.get(key, 0.0) + float(v)
            opts = ReplacementOptions(
                convexity_threshold=self.cfg.convexity_threshold,
                convex_diameter=self.cfg.convex_diameter,
                concave_fragments=self.concave,
                decomposition_threshold=self.cfg.decomposition_threshold,
                decomposition_smoothing=self.cfg.decomposition_smoothing,
                decomposition_time_limit=self.cfg.decomposition_time_limit,
                max_pieces=self.cfg.max_pieces,
                max_hull_vertices=self.cfg.max_hull_vertices,
                weibull_modulus=self.cfg.weibull_modulus,
                seed=self.seed,
            )
            broken = [(case, res, row) for case, res, row in zip(cases, batch.grains, scr.candidates) if res.broken]
            # each broken grain's children depend on its own fragments and pose alone: the grains
            # with fragments go to the worker processes (coupling/breakage/geometry_pool.py), same result
            jobs = [
                dict(
                    fragments=res.fragments,
                    parent_position=case.position,
                    parent_orientation=case.orientation,
                    parent_volume=case.volume,
                    parent_gc=case.gc,
                    parent_radius=case.radius,
                    parent_pieces=case.pieces,
                    options=opts,
                )
                for case, res, _row in broken
                if res.fragments
            ]
            shaped = iter(self.geometry_pool.map(jobs))
            for case, res, row in broken:
                kids = next(shaped) if res.fragments else []
                replacements[case.body_id] = kids
                events.append((case, res, row, kids))
            self.timings["geometry"] += time.perf_counter() - t2
        if replacements:
            t3 = time.perf_counter()
            new_ids = sim.replace_bodies({bid: [k.new_body() for k in kids] for bid, kids in replacements.items()})
            self.timings["rebuild"] += time.perf_counter() - t3
            for case, res, row, kids in events:
                ids = new_ids[case.body_id]
                for i, k in zip(ids, kids):
                    self.gc[int(i)] = k.gc
                self._record(run, case, res, row, kids, ids, scr, batch)
            run.pause_platen(self.cfg.relax_steps)
            info["broken"] = len(events)
            info["children"] = sum(len(e[3]) for e in events)
        self.counts["screenings"] += 1
        self.counts["candidates"] += len(scr.candidates)
        self.counts["analysed"] += len(cases)
        self.counts["broken"] += info["broken"]
        self.counts["children"] += info["children"]
        run.records.append_event(
            "screening",
            {
                "step": int(sim.step_index),
                "time": float(sim.time),
                "strain": float(run.strain),
                "grains": int(n),
                "candidates": int(len(cases)),
                "broken": int(info["broken"]),
                "children": int(info["children"]),
                "system_unbalanced": float(system),
                "pd_points": int(batch.points if batch else 0),
                "pd_iterations": int(batch.iterations if batch else 0),
                "pd_time": float(batch.wall_time if batch else 0.0),
                "pd_activity": (
                    float(batch.active_point_iterations) / (batch.points * batch.iterations)
                    if batch and batch.points and batch.iterations
                    else 0.0
                ),
                "max_load_ratio": float(scr.load_ratio.max()) if n else 0.0,
                **{f"pd_time_{k}": float(batch.time_split.get(k, 0.0) if batch else 0.0) for k in BATCH_TIME_PARTS},
                **{f"time_{k}": float(v) for k, v in self.timings.items()},
            },
        )
        self._last_end = time.perf_counter()
        return info

    def analyse(self, cases: list):
        """The PD batch of one screening's candidates (coupling.breakage.pd_exchange.analyse_grains_bounded
        with this hook's :attr:`analysis` options, on [pd] device in blocks of [pd] max_batch_points): a
        BatchResult."""
        from coupling.breakage.pd_exchange import analyse_grains_bounded

        return analyse_grains_bounded(
            cases, options=self.analysis, max_batch_points=self.pd.max_batch_points, device=self.pd.device
        )

    def _record(self, run, case, res, row, kids, ids, scr, batch) -> None:
        sim = run.sim
        vmat = [k.material_volume for k in kids]
        vgeo = [k.geometric_volume for k in kids]
        gap = float(sum(vmat) - sum(vgeo))
        fines_v = float(res.fines_volume)
        self.fines_volume += fines_v
        self.fines_mass += fines_v * sim.density
        self.volume_gap += gap
        run.records.append_event(
            "breakage",
            {
                "step": int(sim.step_index),
                "time": float(sim.time),
                "strain": float(run.strain),
                "parent": int(case.body_id),
                "parent_volume": float(case.volume),
                "parent_diameter": float(case.equivalent_diameter),
                "parent_gc": float(case.gc),
                "max_contact_force": float(res.max_contact_force),
                "crushing_force": float(scr.crushing_force[row]),
                "load_factor": float(res.load_factor),
                "n_children": int(len(kids)),
                "children": [int(i) for i in ids],
                "child_volumes": vmat,
                "child_geometric_volumes": vgeo,
                "child_gc": [k.gc for k in kids],
                "child_compound": [int(k.compound) for k in kids],
                "child_pieces": [len(k.pieces) for k in kids],
                "child_convexity": [k.convexity for k in kids],
                "child_shrink": [k.shrink for k in kids],
                "volume_gap": gap,
                "fines_volume": fines_v,
                "fines_count": int(res.fines_count),
                "fines_mass": float(fines_v * sim.density),
                "pd_points": int(res.points),
                "pd_spacing": float(res.spacing),
                "pd_iterations": int(res.iterations),
                "pd_load_steps": int(res.load_steps),
                "pd_broken_bonds": int(res.broken_bonds),
                "pd_batch_grains": int(len(batch.grains)),
                "pd_batch_time": float(batch.wall_time),
            },
        )

    # -- restart (coupling/jobs/run.py saves state() with each snapshot, load_state() on resume)
    def state(self) -> dict:
        """G_c of every body id seen, timers, counters and fines / gap totals (arrays, scalars)."""
        ids = np.array(sorted(self.gc), dtype=np.int64)
        return {
            "gc_ids": ids,
            "gc_values": np.array([self.gc[int(i)] for i in ids], dtype=np.float64),
            "timing_names": np.bytes_(json.dumps(list(self.timings)).encode()),
            "timings": np.array(list(self.timings.values()), dtype=np.float64),
            "counts_json": np.bytes_(json.dumps(self.counts).encode()),
            "pd_time_split_json": np.bytes_(json.dumps(self.pd_time_split).encode()),
            "fines_volume": float(self.fines_volume),
            "fines_mass": float(self.fines_mass),
            "volume_gap": float(self.volume_gap),
        }

    def load_state(self, st: dict) -> None:
        """Inverse of :meth:`state`."""

        def text(x):
            x = np.asarray(x).item() if hasattr(x, "shape") else x
            return x.decode() if isinstance(x, bytes) else str(x)

        self.gc = {
            int(i): float(v) for i, v in zip(np.asarray(st["gc_ids"]).ravel(), np.asarray(st["gc_values"]).ravel())
        }
        self.timings = dict(zip(json.loads(text(st["timing_names"])), map(float, np.asarray(st["timings"]).ravel())))
        self.counts = {k: int(v) for k, v in json.loads(text(st["counts_json"])).items()}
        self.pd_time_split = (
            {k: float(v) for k, v in json.loads(text(st["pd_time_split_json"])).items()}
            if "pd_time_split_json" in st
            else {}
        )  # absent in restarts of older runs
        self.fines_volume = float(np.asarray(st["fines_volume"]))
        self.fines_mass = float(np.asarray(st["fines_mass"]))
        self.volume_gap = float(np.asarray(st["volume_gap"]))
        self._last_end = time.perf_counter()

    def summary(self) -> dict:
        """Totals of this hook (time split in s)."""
        return {"crushing_timings_s": dict(self.timings), **{f"crushing_{k}": v for k, v in self.counts.items()}}


def crushing_summary(h5, *, bodies_end: int | None = None, hooks=()) -> dict:
    """Summary keys of a crushable run from its ``/events`` (an open h5py File or group root):
    crushing events, broken grains, children, breakage ratio (children / broken grains), fines
    volume (m³) and mass (kg), Σ geometric-vs-material volume gap (m³), PD totals, time split."""
    ev = h5["events"]
    out = {
        "crushing_events": 0,
        "broken_grains": 0,
        "children_created": 0,
        "breakage_ratio": None,
        "fines_volume_m3": 0.0,
        "fines_mass_kg": 0.0,
        "volume_gap_sum_m3": 0.0,
        "screenings": 0,
        "pd_grains_analysed": 0,
        "pd_time_s": 0.0,
    }
    if "breakage" in ev and int(ev["breakage"].attrs.get("rows", 0)):
        g = ev["breakage"]
        nrow = int(g.attrs["rows"])
        nch = g["n_children"][:nrow]
        out["crushing_events"] = nrow
        out["broken_grains"] = nrow
        out["children_created"] = int(nch.sum())
        out["breakage_ratio"] = float(nch.sum() / nrow)
        out["fines_volume_m3"] = float(g["fines_volume"][:nrow].sum())
        out["fines_mass_kg"] = float(g["fines_mass"][:nrow].sum())
        out["volume_gap_sum_m3"] = float(g["volume_gap"][:nrow].sum())
    if "screening" in ev and int(ev["screening"].attrs.get("rows", 0)):
        g = ev["screening"]
        nrow = int(g.attrs["rows"])
        out["screenings"] = nrow
        out["pd_grains_analysed"] = int(g["candidates"][:nrow].sum())
        out["pd_time_s"] = float(g["pd_time"][:nrow].sum())
        out["time_split_s"] = {k[5:]: float(g[k][nrow - 1]) for k in g if k.startswith("time_")}
    if bodies_end is not None:
        out["bodies_end"] = int(bodies_end)
    for h in hooks:  # this process's hook: the exact time split and counters
        out.update(h.summary())
    return out
