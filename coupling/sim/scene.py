"""Scene configuration: one TOML file → one :class:`Scene` (nested ``@dataclass(kw_only=True)``).

A scene file has top-level keys ``name``, ``seed``, ``effects = [...]`` and the tables
``[specimen]``, ``[material]``, ``[nscd]``, ``[triaxial]``, ``[output]``, ``[checkpoint]``; crushable scenes
also carry ``[crushing]`` and ``[pd]``. Those two are kept here as raw dicts: they are
validated by the coupling's breakage dataclasses (``coupling/breakage/hook.py``) when
``"crushing"`` is in ``effects``, so a non-crushable run never imports :mod:`pd`.

Units are SI (m, kg, s, Pa). Every range check names the key (``section.key``) and the
allowed range; :func:`load_scene` adds the file name.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coupling.io.config_io import from_dict, load_toml, to_dict
from geometry.checks import ConfigError, check_choice, check_positive, check_range

__all__ = [
    "KNOWN_EFFECTS",
    "SpecimenConfig",
    "MaterialConfig",
    "NscdConfig",
    "TriaxialConfig",
    "OutputConfig",
    "CheckpointConfig",
    "Scene",
    "load_scene",
    "scene_from_dict",
    "scene_to_dict",
    "PAPER_BOX_WIDTH",
    "PAPER_GRAIN_COUNT",
    "PAPER_SOLID_VOLUME",
    "grain_diameters",
    "grading_diameters",
    "solid_volume",
    "estimate_box",
    "RESUME_FREE_KEYS",
    "comparable_scene",
    "changed_scene_keys",
]

#: effects a scene may switch on, with what each does
KNOWN_EFFECTS = {
    "friction": "Coulomb friction between grains (material.friction) and with walls (material.wall_friction)",
    "servo_walls": "x walls hold sigma3, y walls hold b (triaxial servo); without it lateral walls are fixed",
    "crushing": "PD breakage exchange (coupling/breakage/hook.py validates [crushing] and [pd])",
    "concave_fragments": "non-convex fragments decomposed into convex pieces (CoACD compounds)",
    "gravity": "gravity -9.81 m/s^2 along z on the grains",
    "contact_output": "contacts (body pair, point, normal, force) written with each snapshot",
}

#: file names a run directory uses for itself (docs/run_directory.md): ``output.file`` may not be one
RESERVED_OUTPUT_NAMES = ("checkpoint.h5", "specimen.h5", "scene.json", "manifest.json", "run.log")

#: the fewest grains of a scene (two across the box in each direction)
MIN_GRAINS = 8

#: the paper's specimen: 5000 grains in a 16 x 16 mm cross-section
PAPER_GRAIN_COUNT = 5000
PAPER_BOX_WIDTH = 16.0e-3
#: its solid volume (m³): 5000 grains of 1 mm
PAPER_SOLID_VOLUME = PAPER_GRAIN_COUNT * math.pi / 6.0 * (1.0e-3) ** 3


def _check_grading(sizes, passing) -> None:
    """A grading curve: ≥ 2 sieve sizes (m) strictly increasing, percentages passing by mass
    in [0, 100], non-decreasing, the last 100 (the largest sieve passes everything)."""
    if (
        not isinstance(sizes, (list, tuple))
        or not isinstance(passing, (list, tuple))
        or len(sizes) < 2
        or len(sizes) != len(passing)
    ):
        raise ConfigError(
            "specimen.sieve_sizes and specimen.percent_passing must be lists of equal length >= 2 "
            "when size_distribution = 'grading'"
        )
    for d in sizes:
        check_positive("specimen.sieve_sizes[]", d)
    for p in passing:
        check_range("specimen.percent_passing[]", p, low=0.0, high=100.0)
    if any(b <= a for a, b in zip(sizes, sizes[1:])):
        raise ConfigError(f"specimen.sieve_sizes = {list(sizes)!r} must increase strictly")
    if any(b < a for a, b in zip(passing, passing[1:])):
        raise ConfigError(f"specimen.percent_passing = {list(passing)!r} must not decrease")
    if passing[-1] != 100:
        raise ConfigError(f"specimen.percent_passing ends at {passing[-1]!r}; allowed: 100 at the largest sieve")
    if passing[-1] - passing[0] <= 0:
        raise ConfigError("specimen.percent_passing must rise between the smallest and the largest sieve")


@dataclass(kw_only=True)
class SpecimenConfig:
    """Random packing and isotropic consolidation ([specimen]).

    Grain diameters: ``size_distribution = "mono"`` (all ``diameter``), ``"uniform"``
    (uniform in ``[d_min, d_max]``), ``"list"`` (``diameters`` cycled) or ``"grading"`` (a
    grading curve, ``sieve_sizes`` and ``percent_passing`` by mass: grading_diameters). The cross-section
    ``box_width`` defaults (0) to the paper's 16 mm scaled with the solid volume,
    ``16 mm · (V_s / V_s,paper)^(1/3)``. Placement: random sequential addition without
    overlap in a box of ``initial_packing_fraction``; consolidation by five (bottom held) or
    six force-controlled frictionless walls at ``triaxial.sigma3`` with grain friction
    ``prep_friction`` (the preparation friction sets the void ratio: lower → denser;
    μ_prep = 0, the default, gives an interior e ≈ 0.59–0.60 at 1000–2000 grains and a
    whole-box e ≈ 0.636 extrapolated to the paper's 16 mm box, μ_prep = 0.01 an interior e ≈ 0.61
    (mid-range of the paper's 0.593–0.636) and ≈ 0.65 extrapolated: docs/triaxial.md,
    "Specimen void ratio").
    ``fixed_bottom`` (default true) holds the bottom wall during consolidation; the other five
    walls close at up to ``consolidation_wall_speed`` each, so the lateral pairs close twice as
    fast as the height and the specimen ends ~1.18 W tall; false makes all six walls
    force-controlled and keeps the box at ``aspect``. ``agitation_cycles`` > 0 (default 0)
    densifies the consolidated packing: each cycle gives every grain a random velocity of rms
    ``agitation_speed`` (m/s) and runs ``agitation_steps`` steps with the walls loaded at
    ``agitation_stress_fraction`` · σ3; then the consolidation to σ3 is run again (20 cycles:
    whole-box e −0.02 to −0.03 at 100–1000 grains, ≈ 0.61 extrapolated to the 16 mm box).
    """

    count: int = 300  # number of grains
    diameter: float = 1.0e-3  # grain diameter (size_distribution = "mono")
    size_distribution: str = "mono"  # "mono": all `diameter`; "uniform": uniform in [d_min, d_max]; "list": `diameters` cycled; "grading": a grading curve (`sieve_sizes`, `percent_passing`)
    d_min: float = 0.0  # smallest diameter ("uniform")
    d_max: float = 0.0  # largest diameter ("uniform")
    diameters: list = field(default_factory=list)  # diameters cycled over the grains ("list")
    sieve_sizes: list = field(default_factory=list)  # sieve openings, increasing ("grading")
    #: % of the mass passing each sieve, non-decreasing, last 100 ("grading")
    percent_passing: list = field(default_factory=list)
    #: mesh files (e.g. CT-scanned grains): grain i takes the convex hull of file i mod N, scaled to its drawn diameter (equal volume); paths relative to the working directory; empty: spheres
    grain_meshes: list = field(default_factory=list)
    box_width: float = 0.0  # cross-section width; 0: 16 mm scaled with the solid volume
    aspect: float = 1.025  # initial box height / width
    initial_packing_fraction: float = 0.30  # solid fraction of the random placement box
    prep_friction: float = 0.0  # grain friction during consolidation (lower: denser)
    stress_tolerance: float = 0.01  # consolidated when the wall stresses are within this share of sigma3
    unbalanced_tolerance: float = 0.02  # ... and the unbalanced force ratio is below this
    max_consolidation_steps: int = 40000  # give up (error) after this many steps
    min_consolidation_steps: int = 500  # at least this many steps
    consolidation_wall_speed: float = 0.5  # wall speed limit during consolidation
    fixed_bottom: bool = True  # bottom wall held during consolidation (else six force-controlled walls)
    agitation_cycles: int = 0  # densifying agitation cycles after consolidation (0 = off)
    agitation_speed: float = 1.0  # rms random grain speed given at each cycle
    agitation_stress_fraction: float = 0.1  # wall load during agitation, share of sigma3
    agitation_steps: int = 100  # steps per agitation cycle
    file: str = ""  # load this consolidated specimen (specimen.h5 of an earlier run) instead of preparing one

    def __post_init__(self):
        # at least two grains across the box in each direction (2 x 2 x 2): with fewer, single
        # grains span wall to wall and the wall stresses (phi_m, eta, b) measure no assembly
        check_range("specimen.count", self.count, low=MIN_GRAINS, high=10_000_000, integer=True)
        check_positive("specimen.diameter", self.diameter)
        check_choice("specimen.size_distribution", self.size_distribution, {"mono", "uniform", "list", "grading"})
        if self.size_distribution == "uniform":
            check_positive("specimen.d_min", self.d_min)
            check_range("specimen.d_max", self.d_max, low=self.d_min)
        if self.size_distribution == "list":
            if not self.diameters:
                raise ConfigError("specimen.diameters must be a non-empty list when size_distribution = 'list'")
            for d in self.diameters:
                check_positive("specimen.diameters[]", d)
        if self.size_distribution == "grading":
            _check_grading(self.sieve_sizes, self.percent_passing)
        if not isinstance(self.grain_meshes, (list, tuple)) or not all(
            isinstance(m, str) and m for m in self.grain_meshes
        ):
            raise ConfigError(f"specimen.grain_meshes = {self.grain_meshes!r} must be a list of mesh file names")
        check_range("specimen.box_width", self.box_width, low=0.0)
        check_range("specimen.aspect", self.aspect, low=0.2, high=5.0)
        check_range("specimen.initial_packing_fraction", self.initial_packing_fraction, low=0.01, high=0.40)
        check_range("specimen.prep_friction", self.prep_friction, low=0.0, high=2.0)
        check_range("specimen.stress_tolerance", self.stress_tolerance, low=0.0, high=0.5, low_inclusive=False)
        check_range("specimen.unbalanced_tolerance", self.unbalanced_tolerance, low=0.0, high=1.0, low_inclusive=False)
        check_range("specimen.max_consolidation_steps", self.max_consolidation_steps, low=1, integer=True)
        check_range(
            "specimen.min_consolidation_steps",
            self.min_consolidation_steps,
            low=0,
            high=self.max_consolidation_steps,
            integer=True,
        )
        check_range(
            "specimen.consolidation_wall_speed", self.consolidation_wall_speed, low=0.0, high=100.0, low_inclusive=False
        )
        check_range("specimen.agitation_cycles", self.agitation_cycles, low=0, high=100_000, integer=True)
        check_range("specimen.agitation_speed", self.agitation_speed, low=0.0, high=100.0)
        check_range(
            "specimen.agitation_stress_fraction", self.agitation_stress_fraction, low=0.0, high=1.0, low_inclusive=False
        )
        check_range("specimen.agitation_steps", self.agitation_steps, low=1, high=1_000_000, integer=True)
        if not isinstance(self.fixed_bottom, bool):
            raise ConfigError(
                f"specimen.fixed_bottom must be true or false (allowed: true, false), got {self.fixed_bottom!r}"
            )

    @property
    def d_max_effective(self) -> float:
        """Largest diameter the distribution can give (m)."""
        if self.size_distribution == "uniform":
            return float(self.d_max)
        if self.size_distribution == "list":
            return float(max(self.diameters))
        if self.size_distribution == "grading":
            return float(max(self.sieve_sizes))
        return float(self.diameter)


def grain_diameters(cfg, rng: np.random.Generator) -> np.ndarray:
    """N grain diameters (m) from ``[specimen]`` (``cfg``: SpecimenConfig)."""
    n = int(cfg.count)
    if cfg.size_distribution == "mono":
        return np.full(n, float(cfg.diameter))
    if cfg.size_distribution == "uniform":
        return rng.uniform(cfg.d_min, cfg.d_max, size=n)
    if cfg.size_distribution == "grading":
        return grading_diameters(cfg.sieve_sizes, cfg.percent_passing, n, rng)
    lst = np.asarray(cfg.diameters, dtype=np.float64)
    return np.resize(lst, n)


def grading_diameters(sieve_sizes, percent_passing, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` sphere diameters (m) whose mass grading follows a sieve curve.

    ``sieve_sizes`` (m, increasing) and ``percent_passing`` (% of the mass finer than each
    sieve, non-decreasing, last 100). Between two sieves the mass is spread uniformly in
    log d; the mass finer than the smallest sieve is left out (the curve is renormalised
    between the smallest and the largest sieve). The number of grains per size follows from
    the mass, ∝ d⁻³: draws are stratified over the number distribution (one per quantile
    slice (k + U)/n), so even a small specimen holds the curve's coarse end.
    """
    d = np.asarray(sieve_sizes, np.float64)
    p = np.asarray(percent_passing, np.float64)
    w = np.diff(p) / (p[-1] - p[0])  # mass fraction of each interval
    inv3 = d**-3.0
    dln = np.diff(np.log(d))
    # number of grains per unit mass in interval i: ∫ d⁻³ dln d / Δln d over it (constant factors drop)
    count = w * (inv3[:-1] - inv3[1:]) / (3.0 * dln)
    cdf = np.concatenate([[0.0], np.cumsum(count)]) / count.sum()
    u = (np.arange(n) + rng.random(n)) / n
    i = np.clip(np.searchsorted(cdf, u, side="right") - 1, 0, d.size - 2)
    v = (u - cdf[i]) / np.where(cdf[i + 1] > cdf[i], cdf[i + 1] - cdf[i], 1.0)  # position inside interval i
    x = inv3[i] - v * (inv3[i] - inv3[i + 1])  # inverse of the d⁻³ number CDF
    out = x ** (-1.0 / 3.0)
    rng.shuffle(out)
    return out


def solid_volume(d: np.ndarray) -> float:
    """Σ π/6 d³ (m³) of sphere diameters ``d`` (m)."""
    return float(np.sum(math.pi / 6.0 * np.asarray(d) ** 3))


def estimate_box(cfg, material=None, diameters=None) -> tuple[float, float]:
    """(width, height) in m of the consolidated box: 16 mm·(V_s/V_s,paper)^(1/3) scaled, or
    ``specimen.box_width`` when given; height = ``aspect`` · width."""
    if cfg.box_width > 0:
        w = float(cfg.box_width)
    else:
        if diameters is None:
            if cfg.size_distribution == "uniform":
                d3 = (
                    (cfg.d_max**4 - cfg.d_min**4) / (4.0 * (cfg.d_max - cfg.d_min))
                    if cfg.d_max > cfg.d_min
                    else cfg.d_min**3
                )
                vs = cfg.count * math.pi / 6.0 * d3
            else:
                vs = solid_volume(grain_diameters(cfg, np.random.default_rng(0)))
        else:
            vs = solid_volume(diameters)
        w = PAPER_BOX_WIDTH * (vs / PAPER_SOLID_VOLUME) ** (1.0 / 3.0)
    return w, cfg.aspect * w


@dataclass(kw_only=True)
class MaterialConfig:
    """Grain and wall material ([material]); density is the true one, scaled by ``density_scale``."""

    density: float = 2650.0  # true grain density
    density_scale: float = 30.0  # density scaling of the NSCD dynamics (quasi-static shear at a larger time step)
    friction: float = 0.3  # grain-grain Coulomb friction (with the "friction" effect)
    wall_friction: float = 0.0  # grain-wall friction (with the "friction" effect)
    young_modulus: float = 100.0e9  # grain Young's modulus (PD analyses; NSCD contacts are rigid)
    poisson_ratio: float = 0.15  # grain Poisson's ratio (PD analyses)

    def __post_init__(self):
        check_positive("material.density", self.density)
        check_range("material.density_scale", self.density_scale, low=1.0, high=1.0e6)
        check_range("material.friction", self.friction, low=0.0, high=2.0)
        check_range("material.wall_friction", self.wall_friction, low=0.0, high=2.0)
        check_positive("material.young_modulus", self.young_modulus)
        check_range(
            "material.poisson_ratio", self.poisson_ratio, low=-1.0, high=0.5, low_inclusive=False, high_inclusive=False
        )

    @property
    def scaled_density(self) -> float:
        """ρ used in the dynamics (kg/m³): density · density_scale (79 500 in the paper)."""
        return self.density * self.density_scale


@dataclass(kw_only=True)
class NscdConfig:
    """Contact solver settings ([nscd]): time step, PGS iterations, tolerance, over-relaxation,
    PGS variant (``method``: "auto" = sequential Gauss–Seidel on the CPU, contact-coloured
    on CUDA; see nscd.solver.SolverOptions and docs/nscd.md)."""

    dt: float = 1.0e-5  # NSCD time step
    iterations: int = 100  # PGS sweeps per step
    tolerance: float = 1.0e-6  # PGS stops early below this velocity change
    sor: float = 1.0  # over-relaxation factor of the PGS sweeps
    contact_capacity_per_body: int = 16  # contact buffer size per body (overflow raises)
    method: str = "auto"  # PGS variant; auto: sequential on the CPU, contact-coloured on CUDA (docs/nscd.md)
    device: str = "cpu"  # Warp device: cpu or cuda:N (--device overrides)

    def __post_init__(self):
        from nscd.solver import METHODS  # the solver's list (imports warp; every scene runs NSCD)

        check_range("nscd.dt", self.dt, low=1.0e-9, high=1.0e-2)
        check_choice("nscd.method", self.method, METHODS)
        check_range("nscd.iterations", self.iterations, low=1, high=100_000, integer=True)
        check_range("nscd.tolerance", self.tolerance, low=0.0, high=1.0)
        check_range("nscd.sor", self.sor, low=0.0, high=2.0, low_inclusive=False, high_inclusive=False)
        check_range("nscd.contact_capacity_per_body", self.contact_capacity_per_body, low=2, high=1000, integer=True)


@dataclass(kw_only=True)
class TriaxialConfig:
    """True triaxial constant-b shear ([triaxial]); see docs/triaxial.md for the servo law.

    Top platen moves down at ``platen_velocity`` (m/s) until ``ln(H0/H) = target_strain``.
    x walls carry σ3; y walls carry σ2 = σ3 + b(σ1 − σ3) with σ1 the platen stress smoothed
    over ``stress_smoothing_steps`` steps. Walls are rigid bodies of areal mass
    ``wall_density · wall_thickness`` (kg/m²) loaded by σ·A (force-controlled).
    """

    sigma3: float = 1.5e6  # confining stress on the x walls (and consolidation stress)
    b: float = 0.5  # intermediate principal stress ratio (sigma2 - sigma3) / (sigma1 - sigma3)
    platen_velocity: float = 0.05  # top platen speed
    target_strain: float = 0.60  # axial strain ln(H0/H) at which the shear ends
    wall_density: float = 79500.0  # wall areal mass = wall_density * wall_thickness
    wall_thickness: float = 1.0e-3  # (see wall_density)
    stress_smoothing_steps: int = 1  # sigma1 smoothed over this many steps for the sigma2 target
    stress_sample_steps: int = 5  # wall stresses sampled every this many steps
    stress_integral_gain: float = 0.1  # integral gain of the servo (docs/triaxial.md)
    wall_speed_limit: float = 0.25  # servo wall speed limit
    relax_steps_before_shear: int = 0  # steps at rest between consolidation and shear

    def __post_init__(self):
        check_range("triaxial.sigma3", self.sigma3, low=1.0, high=1.0e10)
        check_range("triaxial.b", self.b, low=0.0, high=1.0)
        check_range("triaxial.platen_velocity", self.platen_velocity, low=0.0, high=100.0, low_inclusive=False)
        check_range("triaxial.target_strain", self.target_strain, low=0.0, high=1.5, low_inclusive=False)
        check_positive("triaxial.wall_density", self.wall_density)
        check_positive("triaxial.wall_thickness", self.wall_thickness)
        check_range("triaxial.stress_smoothing_steps", self.stress_smoothing_steps, low=1, high=100_000, integer=True)
        check_range("triaxial.stress_integral_gain", self.stress_integral_gain, low=0.0, high=1.0)
        check_range("triaxial.stress_sample_steps", self.stress_sample_steps, low=1, high=100_000, integer=True)
        check_range("triaxial.wall_speed_limit", self.wall_speed_limit, low=0.0, high=100.0, low_inclusive=False)
        check_range("triaxial.relax_steps_before_shear", self.relax_steps_before_shear, low=0, integer=True)


@dataclass(kw_only=True)
class OutputConfig:
    """Records ([output]): time-series interval, snapshot interval, file name."""

    interval_steps: int = 100  # one series row (averaged) every this many steps
    snapshot_steps: int = 2000  # one snapshot (bodies, contacts, restart state) every this many steps
    file: str = "run.h5"  # records file name in the output directory
    progress_seconds: float = 1.0  # progress line refresh on a terminal

    def __post_init__(self):
        check_range("output.interval_steps", self.interval_steps, low=1, integer=True)
        check_range("output.snapshot_steps", self.snapshot_steps, low=1, integer=True)
        if self.snapshot_steps % self.interval_steps:
            raise ConfigError(
                f"output.snapshot_steps = {self.snapshot_steps} must be a multiple of output.interval_steps = "
                f"{self.interval_steps}"
            )
        check_path_component("output.file", self.file, what="a plain file name (the directory is --out)")
        if (
            self.file in RESERVED_OUTPUT_NAMES
            or self.file.startswith(".")
            or self.file.endswith((".tmp", ".viz.h5", ".xdmf"))
        ):
            raise ConfigError(
                f"output.file = {self.file!r} is a name the run directory uses itself; choose another "
                f"(reserved: {', '.join(RESERVED_OUTPUT_NAMES)}, names starting with '.' or ending "
                f"in '.tmp', '.viz.h5', '.xdmf')"
            )
        check_range("output.progress_seconds", self.progress_seconds, low=0.0)


@dataclass(kw_only=True)
class CheckpointConfig:
    """``[checkpoint]`` of a scene: interval in axial strain and/or wall seconds (0 = off)."""

    every_strain: float = 0.01  # a checkpoint every this much axial strain (0 = off)
    every_seconds: float = 600.0  # ... and every this many wall seconds (0 = off)
    enabled: bool = True  # false: no checkpoints (a killed run resumes from its last snapshot)

    def __post_init__(self):
        check_range("checkpoint.every_strain", self.every_strain, low=0.0, high=1.0)
        check_range("checkpoint.every_seconds", self.every_seconds, low=0.0)
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"checkpoint.enabled = {self.enabled!r} must be true or false")


@dataclass(kw_only=True)
class Scene:
    """A whole run: specimen, material, solver, shear protocol, output, effects.

    ``crushing`` and ``pd`` are raw dicts validated by ``coupling/breakage/hook.py`` when
    ``"crushing"`` is in ``effects`` (they must be absent otherwise).
    """

    name: str = "scene"
    seed: int = 0
    effects: list = field(default_factory=lambda: ["friction", "servo_walls"])
    specimen: SpecimenConfig = field(default_factory=SpecimenConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    nscd: NscdConfig = field(default_factory=NscdConfig)
    triaxial: TriaxialConfig = field(default_factory=TriaxialConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    crushing: dict = field(default_factory=dict)
    pd: dict = field(default_factory=dict)

    def __post_init__(self):
        check_path_component("name", self.name, what="a directory name (runs/<name> when --out is not given)")
        check_range("seed", self.seed, low=0, high=2**63 - 1, integer=True)
        if not isinstance(self.effects, (list, tuple)):
            raise ConfigError(f"effects must be a list of names, got {self.effects!r}")
        unknown = [e for e in self.effects if e not in KNOWN_EFFECTS]
        if unknown:
            raise ConfigError(
                f"effects: unknown effect(s) {', '.join(map(repr, unknown))}; known effects: "
                f"{', '.join(sorted(KNOWN_EFFECTS))}"
            )
        if len(set(self.effects)) != len(self.effects):
            raise ConfigError(f"effects lists an effect twice: {list(self.effects)!r}")
        self.effects = list(self.effects)
        for key in ("crushing", "pd"):
            value = getattr(self, key)
            if not isinstance(value, dict):
                raise ConfigError(f"[{key}] must be a table")
            if value and "crushing" not in self.effects:
                raise ConfigError(f"[{key}] is given but 'crushing' is not in effects")
        if "concave_fragments" in self.effects and "crushing" not in self.effects:
            raise ConfigError("effects: 'concave_fragments' needs 'crushing'")

    def has(self, effect: str) -> bool:
        """True when ``effect`` (one of :data:`KNOWN_EFFECTS`) is switched on."""
        if effect not in KNOWN_EFFECTS:
            raise KeyError(f"unknown effect {effect!r}; known: {sorted(KNOWN_EFFECTS)}")
        return effect in self.effects

    @property
    def grain_friction(self) -> float:
        """μ between grains during shear (0 without the 'friction' effect)."""
        return self.material.friction if self.has("friction") else 0.0

    @property
    def wall_friction(self) -> float:
        """μ between grains and walls (0 without the 'friction' effect)."""
        return self.material.wall_friction if self.has("friction") else 0.0

    def inertia_number(self) -> float:
        """I = ε̇ d_max / sqrt(σ3/ρ) (eq. 7) with ε̇ = v / H0 and H0 estimated from the box."""
        width, height = estimate_box(self.specimen, self.material)
        rate = self.triaxial.platen_velocity / (0.94 * height)  # consolidation shortens H by ~6 %
        return rate * self.specimen.d_max_effective / math.sqrt(self.triaxial.sigma3 / self.material.scaled_density)


def check_path_component(key: str, value, *, what: str = "a single path component") -> None:
    """``value`` must be one file or directory name: a non-empty str without '/', '\\' or NUL,
    not '.' or '..', without leading/trailing blanks, at most 255 characters."""
    if (
        not isinstance(value, str)
        or not value
        or value in (".", "..")
        or value != value.strip()
        or any(c in value for c in "/\\\0")
        or len(value) > 255
    ):
        raise ConfigError(
            f"{key} = {value!r} must be {what}: one name without '/', '\\', NUL or surrounding "
            f"blanks, not '.' or '..', at most 255 characters"
        )


def scene_from_dict(data: dict, *, source: str | None = None) -> Scene:
    """Build a :class:`Scene` from a plain dict (unknown keys raise, naming ``source``)."""
    return from_dict(Scene, data, source=source)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file."""
    path = Path(path)
    return scene_from_dict(load_toml(path), source=str(path))


def scene_to_dict(scene: Scene) -> dict:
    """The scene back to plain dicts (stored in the HDF5 record, reloaded on restart)."""
    return to_dict(scene)


def replace(scene: Scene, **sections) -> Scene:
    """A copy of ``scene`` with whole fields replaced, e.g. ``replace(s, seed=2)``."""
    return dataclasses.replace(scene, **sections)


#: scene settings a resume may change (docs/run_directory.md): the whole ``[output]`` table and
#: the device; anything else changed is refused by :func:`run_scene`, naming the keys
RESUME_FREE_KEYS = ("output", "nscd.device")


def _flatten(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def comparable_scene(scene) -> dict:
    """The scene (a Scene or its dict) as a plain dict without :data:`RESUME_FREE_KEYS`."""
    d = json.loads(json.dumps(scene if isinstance(scene, dict) else scene_to_dict(scene)))
    flat = _flatten(d)
    return {k: v for k, v in flat.items() if not any(k == f or k.startswith(f + ".") for f in RESUME_FREE_KEYS)}


def changed_scene_keys(stored, scene) -> list[str]:
    """Dotted keys (``triaxial.b``) whose values differ between a stored scene dict and ``scene``
    (:data:`RESUME_FREE_KEYS` left out)."""
    a, b = comparable_scene(stored), comparable_scene(scene)
    return sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))
