"""Screening of grains for PD breakage analysis (METHOD.md §5; the paper's coupling scheme).

Every ``crushing.screening_interval_steps`` NSCD steps each grain is checked. A grain is a
*candidate* when all of these hold:

- its largest contact force (norm of the total force of one contact, walls included)
  exceeds ``force_threshold_fraction`` (0.8) of its estimated uniaxial crushing force F_c;
- its equivalent diameter is at least ``min_diameter`` (0.25 mm, comminution limit);
- its own unbalanced force ratio and the system's are below ``unbalanced_limit`` (0.02).

Estimated uniaxial crushing force (LEFM scaling, σ_c = F_c/d² ∝ sqrt(E G_c / d)):

    F_c = κ d^(3/2) sqrt(E G_c)

κ (``crushing.crushing_coefficient``) is calibrated once from a PD platen crush of a sphere
(:func:`calibrate_crushing_coefficient`). The paper's own numbers give the same form:
G_c0 = 30 J/m², d = 1.7 mm, characteristic strength F/d² = 30 MPa → κ = 0.714.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from geometry.checks import check_positive

__all__ = [
    "crushing_force",
    "crushing_coefficient_from_strength",
    "PAPER_CRUSHING_COEFFICIENT",
    "grain_contact_forces",
    "ContactLoads",
    "ScreeningResult",
    "screen_grains",
    "calibrate_crushing_coefficient",
    "calibrate_contact_coefficient",
]


def crushing_force(diameter, critical_energy_release_rate, youngs_modulus: float, coefficient: float):
    """Estimated uniaxial crushing force F_c = κ d^(3/2) sqrt(E G_c) (N); d in m, G_c in J/m², E in Pa."""
    d = np.asarray(diameter, dtype=np.float64)
    gc = np.asarray(critical_energy_release_rate, dtype=np.float64)
    out = coefficient * d**1.5 * np.sqrt(youngs_modulus * gc)
    return float(out) if np.ndim(out) == 0 else out


def crushing_coefficient_from_strength(
    strength: float, diameter: float, critical_energy_release_rate: float, youngs_modulus: float
) -> float:
    """κ = σ_c / sqrt(E G_c / d) from a characteristic strength σ_c = F_c/d² (Pa)."""
    check_positive("strength", strength)
    check_positive("diameter", diameter)
    return float(strength / math.sqrt(youngs_modulus * critical_energy_release_rate / diameter))


#: κ from the paper's base case: 30 MPa for a 1.7 mm grain with G_c0 = 30 J/m², E = 100 GPa
PAPER_CRUSHING_COEFFICIENT = crushing_coefficient_from_strength(30.0e6, 1.7e-3, 30.0, 100.0e9)


@dataclass
class ContactLoads:
    """Contact forces on grains, grouped per grain (rows of the body table).

    ``start``/``count`` (n_grains,) index into ``point`` (k, 3) m (world), ``force`` (k, 3) N
    (force *on the grain*, world) and ``other`` (k,) the other body's model index.
    ``max_force`` (n_grains,) the largest |f| per grain (0 without contacts), ``net`` (n, 3)
    Σ f per grain, ``mean_force`` (n,) mean |f| per grain over the contacts carrying force
    (``active_count``). ``contact`` (k,) the index of each
    entry's contact in the contact arrays; ``point`` is None when the points were not read
    (``grain_contact_forces(..., points=False)``: fetch the candidates' with ``contact``).
    """

    start: np.ndarray
    count: np.ndarray
    point: np.ndarray | None
    force: np.ndarray
    other: np.ndarray
    max_force: np.ndarray
    net: np.ndarray
    mean_force: np.ndarray
    contact: np.ndarray | None = None
    active_count: np.ndarray | None = None  #: (n,) contacts with |f| > 0 per grain

    def of(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (k,3), forces (k,3)) of grain ``row``."""
        s = int(self.start[row])
        e = s + int(self.count[row])
        if self.point is None:
            raise ValueError("ContactLoads without points (grain_contact_forces(points=False)): use contacts_of")
        return self.point[s:e], self.force[s:e]

    def contacts_of(self, row: int) -> np.ndarray:
        """Indices (into the contact arrays) of the contacts of grain ``row``."""
        s = int(self.start[row])
        return self.contact[s : s + int(self.count[row])]

    def unbalanced_ratio(self, external=None) -> tuple[np.ndarray, float]:
        """Per-grain |Σ f + f_ext| / mean |f| and the system value, the paper's unbalanced force
        ratios, by the rule of :func:`coupling.triaxial.measure.unbalanced_ratio_from_sums` (contacts
        carrying force only; rattlers out of the system mean)."""
        from coupling.triaxial.measure import unbalanced_ratio_from_sums

        net = self.net if external is None else self.net + np.asarray(external, dtype=np.float64)
        active = self.active_count if self.active_count is not None else self.count
        return unbalanced_ratio_from_sums(
            net, self.mean_force * np.maximum(active, 1), active, np.ones(self.count.size, dtype=bool)
        )


def grain_contact_forces(contacts: dict, *, n_walls: int, n_grains: int, points: bool = True) -> ContactLoads:
    """Group NSCD contacts (``nscd.contacts.Contacts.numpy()``: ``body_a``, ``body_b``,
    ``point``, ``force`` = force on body b) per grain; model bodies ``n_walls..`` are the grains.
    ``points=False``: ``point`` is not read (ContactLoads.point None; ``contact`` indexes them)."""
    a = np.asarray(contacts["body_a"], dtype=np.int64)
    b = np.asarray(contacts["body_b"], dtype=np.int64)
    f = np.asarray(contacts["force"], dtype=np.float64).reshape(-1, 3)
    # each contact loads b with +f and a with −f
    body = np.concatenate([b, a])
    frc = np.concatenate([f, -f])
    cid = np.concatenate([np.arange(a.size), np.arange(a.size)])
    oth = np.concatenate([a, b])
    keep = body >= n_walls
    body, frc, cid, oth = body[keep] - n_walls, frc[keep], cid[keep], oth[keep]
    order = np.argsort(body, kind="stable")
    body, frc, cid, oth = body[order], frc[order], cid[order], oth[order]
    pts = None
    if points:
        pts = np.asarray(contacts["point"], dtype=np.float64).reshape(-1, 3)[cid]
    count = np.bincount(body, minlength=n_grains)[:n_grains]
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    mag = np.linalg.norm(frc, axis=1)
    maxf = np.zeros(n_grains)
    if mag.size:
        np.maximum.at(maxf, body, mag)
    net = np.zeros((n_grains, 3))
    np.add.at(net, body, frc)
    active = np.bincount(body[mag > 0.0], minlength=n_grains)[:n_grains].astype(np.int64)
    mean = np.bincount(body, weights=mag, minlength=n_grains)[:n_grains] / np.maximum(active, 1)
    return ContactLoads(
        start=start,
        count=count.astype(np.int64),
        point=pts,
        force=frc,
        other=oth,
        max_force=maxf,
        net=net,
        mean_force=mean,
        contact=cid,
        active_count=active,
    )


@dataclass
class ScreeningResult:
    """Outcome of one screening: ``candidates`` (rows, largest load ratio first) and per grain
    ``crushing_force`` (N), ``load_ratio`` = max contact force / F_c, the masks of each
    criterion, and the system unbalanced force ratio."""

    candidates: np.ndarray
    crushing_force: np.ndarray
    load_ratio: np.ndarray
    force_ok: np.ndarray
    size_ok: np.ndarray
    balance_ok: np.ndarray
    system_unbalanced: float
    system_ok: bool


def screen_grains(
    *,
    diameter,
    critical_energy_release_rate,
    max_force,
    unbalanced_ratio,
    system_unbalanced: float,
    youngs_modulus: float,
    coefficient: float,
    threshold_fraction: float = 0.8,
    min_diameter: float = 0.25e-3,
    unbalanced_limit: float = 0.02,
    max_candidates: int = 0,
) -> ScreeningResult:
    """Candidates of one screening (module docstring); per-grain arrays of equal length.

    ``max_candidates`` > 0 keeps only that many (largest ``max_force / F_c`` first).
    """
    d = np.asarray(diameter, dtype=np.float64)
    fc = crushing_force(d, critical_energy_release_rate, youngs_modulus, coefficient)
    fc = np.atleast_1d(fc)
    fmax = np.asarray(max_force, dtype=np.float64)
    ratio = fmax / fc
    force_ok = fmax > threshold_fraction * fc
    size_ok = d >= min_diameter
    balance_ok = np.asarray(unbalanced_ratio, dtype=np.float64) < unbalanced_limit
    system_ok = bool(system_unbalanced < unbalanced_limit)
    sel = force_ok & size_ok & balance_ok & system_ok
    rows = np.flatnonzero(sel)
    rows = rows[np.argsort(-ratio[rows], kind="stable")]
    if max_candidates > 0:
        rows = rows[:max_candidates]
    return ScreeningResult(
        candidates=rows,
        crushing_force=fc,
        load_ratio=ratio,
        force_ok=force_ok,
        size_ok=size_ok,
        balance_ok=balance_ok,
        system_unbalanced=float(system_unbalanced),
        system_ok=system_ok,
    )


def calibrate_crushing_coefficient(
    *,
    diameter: float = 1.0e-3,
    critical_energy_release_rate: float = 15.0,
    youngs_modulus: float = 100.0e9,
    poisson_ratio: float = 0.15,
    spacing_ratio: float = 0.055,
    horizon_ratio: float | None = None,
    platen_step_ratio: float = 2.5e-4,
    max_iterations: int = 500,
    device: str = "cpu",
) -> dict:
    """κ from a PD platen crush of one sphere: κ = F_peak / (d^(3/2) sqrt(E G_c)) (``horizon_ratio``
    None: pd.model.HORIZON_RATIO).

    Returns ``{"coefficient", "peak_force", "strength" (F/d², Pa), "points", "wall_time"}``.
    """
    import time

    import warp as wp

    from geometry.lattice import lattice_points
    from geometry.mesh import sphere_mesh
    from pd.crushing import CrushOptions, crush_grains
    from pd.model import HORIZON_RATIO, Material, ModelBuilder
    from pd.solver import ADROptions

    if horizon_ratio is None:
        horizon_ratio = HORIZON_RATIO
    wp.config.quiet = True
    wp.init()
    t0 = time.perf_counter()
    h = spacing_ratio * diameter
    pts = lattice_points(sphere_mesh(diameter, subdivisions=4), h)
    mat = Material(
        youngs_modulus=youngs_modulus,
        poisson_ratio=poisson_ratio,
        critical_energy_release_rate=critical_energy_release_rate,
    )
    b = ModelBuilder()
    b.add_grain(pts, spacing=h, horizon=horizon_ratio * h, material=mat)
    model = b.finalize(device)
    res, _state, _info = crush_grains(
        model,
        adr=ADROptions(max_iterations=max_iterations),
        options=CrushOptions(platen_step_ratio=platen_step_ratio, stop_on="load_drop"),
    )
    peak = res[0].peak_force
    return {
        "coefficient": peak / (diameter**1.5 * math.sqrt(youngs_modulus * critical_energy_release_rate)),
        "peak_force": float(peak),
        "strength": float(peak / diameter**2),
        "points": int(len(pts)),
        "failed": bool(res[0].failed),
        "wall_time": time.perf_counter() - t0,
    }


def calibrate_contact_coefficient(
    *,
    diameter: float = 1.0e-3,
    critical_energy_release_rate: float = 15.0,
    coefficients=None,
    options=None,
    device: str = "cpu",
) -> dict:
    """κ under the coupling's own loading: one PD batch of spheres, each loaded by a diametral
    pair of contact forces F_k = κ_k d^(3/2) sqrt(E G_c) (``coefficients`` κ_k, ascending) with
    :func:`coupling.breakage.pd_exchange.analyse_grains` and ``options`` (a
    :class:`pd.crushing.GrainAnalysisOptions`; None: its defaults, the scene's, with exact CUDA
    math, ``fast_math`` off). Returns ``{"coefficient"`` (smallest κ_k that breaks the sphere,
    or None), ``"intact_below"`` (largest κ_k below it that did not), ``"broken"`` per κ_k,
    ``"wall_time"``, ``"points"``}."""
    import time

    from coupling.breakage.pd_exchange import analyse_grains, diametral_cases

    if options is None:
        from pd.crushing import GrainAnalysisOptions
        from pd.solver import ADROptions

        options = GrainAnalysisOptions(adr=ADROptions(break_localisation=0.0, fast_math=False))
    youngs_modulus = options.material.youngs_modulus
    t0 = time.perf_counter()
    ks = np.asarray(coefficients if coefficients is not None else np.geomspace(0.5, 16.0, 11), dtype=np.float64)
    cases = diametral_cases(ks, diameter=diameter, gc=critical_energy_release_rate, youngs_modulus=youngs_modulus)
    res = analyse_grains(cases, options=options, device=device)
    broken = [g.broken for g in res.grains]
    first = next((i for i, b in enumerate(broken) if b), None)
    return {
        "coefficient": None if first is None else float(ks[first]),
        "intact_below": None if not first else float(ks[first - 1]),
        "coefficients": ks.tolist(),
        "broken": broken,
        "fragments": [len(g.fragments) for g in res.grains],
        "points": res.grains[0].points,
        "wall_time": time.perf_counter() - t0,
        "batch_points": res.points,
        "batch_iterations": res.iterations,
    }
