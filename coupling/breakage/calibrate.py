"""Strength calibration of the PD grains (``pdnscd crush --calibrate-strength``).

Finds the G_c0 (J/m², at the crush config's resolution and horizon) whose population of
``grains`` spheres with eq. 3 toughness draws gives a mean-rank Weibull fit (``pd.strength.
weibull_fit_mean_rank``, over the grains that split) with the target characteristic strength
σ0 (Pa) within ``tolerance``. The crushing strength of the PD grain scales as sqrt(G_c) (the
critical stretch of eq. 2 does; tested), so each round rescales G_c0 by (σ_target/σ0)²; the
draws U of eq. 3 and the flaw fields are the same every round (one seed), so the rounds differ
in G_c0 alone. It also returns what a scene's ``[crushing]`` table needs: ``gc0``,
``reference_diameter`` and the screening coefficient κ of F_c = κ d^(3/2) sqrt(E G_c)
(``coupling.breakage.screening.crushing_force``) that gives F_c/d² = σ0 at d = reference_diameter.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from geometry.checks import ConfigError, check_positive, check_range

__all__ = ["calibrate_strength"]

log = logging.getLogger("pdnscd.crush")


def population_fit(results, diameter: float) -> dict:
    """Mean-rank Weibull fit of the split grains of a crush batch: {"characteristic_strength" (Pa),
    "weibull_modulus_fit", "split", "grains", "strengths" (Pa, every grain; 0 = did not split)}."""
    from pd.strength import weibull_fit_mean_rank

    split = np.array([r.broken for r in results])
    strength = np.array([r.peak_force for r in results]) / diameter**2
    out = {
        "grains": len(results),
        "split": int(split.sum()),
        "strengths": [float(s) if ok else 0.0 for s, ok in zip(strength, split)],
    }
    if split.sum() >= 2:
        m, s0 = weibull_fit_mean_rank(strength[split])
        out.update(characteristic_strength=s0, weibull_modulus_fit=m)
    return out


def calibrate_strength(cfg, *, target: float, grains: int, run, tolerance: float = 0.03, max_rounds: int = 8) -> dict:
    """Calibrate ``cfg.material.critical_energy_release_rate`` (G_c0) to the characteristic
    strength ``target`` (Pa); see the module doc. ``run(cfg, n_grains=, progress=)`` crushes a
    population and returns ``(summary, model, state, results, gcs)`` (``pdnscd crush`` passes
    its ``run_crush``). Returns the summary dict (SI units)."""
    from coupling.breakage.screening import crushing_coefficient_from_strength, crushing_force

    check_positive("--calibrate-strength", target)
    check_range("--grains", grains, low=8, high=100000, integer=True)
    check_range("tolerance", tolerance, low=0.0, high=0.5, low_inclusive=False)
    gc = float(cfg.material.critical_energy_release_rate)
    rounds = []
    fit = None
    summary = None
    for k in range(max_rounds):
        cfg_k = replace(cfg, material=replace(cfg.material, critical_energy_release_rate=gc))
        summary, _model, _state, results, _gcs = run(cfg_k, n_grains=grains, progress=False)
        fit = population_fit(results, summary["diameter"])
        rounds.append(
            {
                "gc0": gc,
                "characteristic_strength": fit.get("characteristic_strength"),
                "weibull_modulus_fit": fit.get("weibull_modulus_fit"),
                "split": fit["split"],
                "wall_time": summary["wall_time"],
            }
        )
        s0 = fit.get("characteristic_strength")
        log.info(
            "calibration round %d: G_c0 = %.4g J/m^2 -> sigma0 = %s MPa (%d of %d grains split)",
            k + 1,
            gc,
            "-" if s0 is None else f"{s0 / 1e6:.4g}",
            fit["split"],
            grains,
        )
        if s0 is None:
            raise ConfigError(
                f"--calibrate-strength: only {fit['split']} of {grains} grains split at G_c0 = {gc:.4g} "
                "J/m^2; raise loading.max_strain or check the grain"
            )
        if abs(s0 / target - 1.0) <= tolerance:
            break
        gc *= (target / s0) ** 2
    else:
        raise ConfigError(
            f"--calibrate-strength: no G_c0 within {100 * tolerance:.0f} % of {target:.4g} Pa after "
            f"{max_rounds} rounds (last {rounds[-1]['characteristic_strength']:.4g} Pa)"
        )
    d = float(summary["diameter"])
    d_ref = float(cfg.weibull.reference_diameter)
    e = float(cfg.material.youngs_modulus)
    s0 = float(fit["characteristic_strength"])
    psi = float(cfg.weibull.weibull_modulus)
    gc_d = gc * (d / d_ref) ** (-6.0 / psi)  # the characteristic G_c of a grain of diameter d (eq. 3, U = 1/e)
    kappa = crushing_coefficient_from_strength(s0, d, gc_d, e)
    # screening threshold of a 1 mm grain: 0.8 F_c with its characteristic G_c (eq. 3 with U = 1/e)
    d1 = 1.0e-3
    gc_1mm = gc * (d1 / d_ref) ** (-6.0 / psi)  # eq. 3 size effect (V/V0)^(-2/psi) at U = 1/e
    threshold_1mm = 0.8 * crushing_force(d1, gc_1mm, e, kappa)
    return {
        "gc0": gc,
        "characteristic_strength": s0,
        "weibull_modulus_fit": float(fit["weibull_modulus_fit"]),
        "target_strength": float(target),
        "weibull_modulus": psi,
        "reference_diameter": d_ref,
        "diameter": d,
        "crushing_coefficient": kappa,
        "screening_force_1mm": float(threshold_1mm),
        "split": fit["split"],
        "grains": int(grains),
        "rounds": rounds,
        "spacing_ratio": float(cfg.discretisation.spacing_ratio),
        "horizon_ratio": float(cfg.discretisation.horizon_ratio),
        "device": summary["device"],
        "strengths": fit["strengths"],
    }
