"""Strength rules of the paper: critical stretch (eq. 2) and Weibull toughness (eq. 3, eq. 4).

All in SI units: G_c in J/m², moduli in Pa, lengths in m, volumes in m³.
"""

from __future__ import annotations

import numpy as np

from geometry.checks import check_positive, check_range

__all__ = ["bulk_modulus", "shear_modulus", "critical_stretch", "weibull_gc", "child_gc", "weibull_fit_mean_rank"]


def bulk_modulus(youngs_modulus: float, poisson_ratio: float) -> float:
    """K = E / (3 (1 − 2ν)) (Pa)."""
    return youngs_modulus / (3.0 * (1.0 - 2.0 * poisson_ratio))


def shear_modulus(youngs_modulus: float, poisson_ratio: float) -> float:
    """G = E / (2 (1 + ν)) (Pa)."""
    return youngs_modulus / (2.0 * (1.0 + poisson_ratio))


def critical_stretch(
    critical_energy_release_rate: float, youngs_modulus: float, poisson_ratio: float, horizon: float
) -> float:
    """Critical stretch of the state-based model, eq. 2 (Madenci & Oterkus 2014).

    s_c = sqrt( G_c / ( (3G + (3/4)^4 (K − 5G/3)) δ ) )

    (not the bond-based sqrt(5 G_c / (9 K δ))). Raises ConfigError when the denominator is
    not positive (ν too close to −1 or 0.5).
    """
    check_positive("critical_energy_release_rate", critical_energy_release_rate)
    check_positive("youngs_modulus", youngs_modulus)
    check_range("poisson_ratio", poisson_ratio, low=-1.0, high=0.5, low_inclusive=False, high_inclusive=False)
    check_positive("horizon", horizon)
    k = bulk_modulus(youngs_modulus, poisson_ratio)
    g = shear_modulus(youngs_modulus, poisson_ratio)
    denom = (3.0 * g + (0.75**4) * (k - 5.0 * g / 3.0)) * horizon
    if not denom > 0.0:
        check_range("poisson_ratio (3G + (3/4)^4 (K - 5G/3) > 0)", poisson_ratio, low=0.5, high=0.5)
    return float(np.sqrt(critical_energy_release_rate / denom))


def _positive_array(name: str, values) -> np.ndarray:
    """``values`` as float64, every entry checked > 0 (the error names ``name`` and the smallest)."""
    v = np.asarray(values, dtype=np.float64)
    if np.any(~(v > 0)):
        check_positive(name, float(np.min(v)))
    return v


def weibull_gc(gc0, weibull_modulus, volume, reference_volume, rng: np.random.Generator, size=None):
    """Weibull-distributed critical energy release rate of an initial grain, eq. 3.

    G_c = G_c0 [−ln U]^(2/ψ) (V/V_0)^(−2/ψ), U ~ U(0, 1) drawn from ``rng``.
    ``size`` None → float; otherwise an array of that shape.
    """
    check_positive("gc0", gc0)
    check_positive("weibull_modulus", weibull_modulus)
    check_positive("reference_volume", reference_volume)
    vol = _positive_array("volume", volume)
    u = rng.uniform(np.finfo(np.float64).tiny, 1.0, size=size)
    gc = gc0 * (-np.log(u)) ** (2.0 / weibull_modulus) * (vol / reference_volume) ** (-2.0 / weibull_modulus)
    return float(gc) if size is None and np.ndim(gc) == 0 else gc


def child_gc(parent_gc, child_volume, parent_volume, weibull_modulus):
    """Critical energy release rate of a child grain, eq. 4: G_ch = G_pr (V_ch/V_pr)^(−2/ψ)."""
    check_positive("parent_gc", parent_gc)
    check_positive("parent_volume", parent_volume)
    check_positive("weibull_modulus", weibull_modulus)
    v = _positive_array("child_volume", child_volume)
    out = parent_gc * (v / parent_volume) ** (-2.0 / weibull_modulus)
    return float(out) if np.ndim(out) == 0 else out


def weibull_fit_mean_rank(strengths) -> tuple[float, float]:
    """Weibull modulus m and characteristic strength σ0 by mean rank.

    Sorted σ_1 ≤ … ≤ σ_N, survival P_s,i = 1 − i/(N+1); least squares of
    ln ln(1/P_s) = m ln σ − m ln σ0. Returns (m, σ0) (σ0 in the unit of ``strengths``).
    """
    s = np.sort(np.asarray(strengths, dtype=np.float64).ravel())
    if s.size < 2 or np.any(~(s > 0)):
        raise ValueError("weibull_fit_mean_rank needs at least two positive strengths")
    n = s.size
    ps = 1.0 - np.arange(1, n + 1) / (n + 1.0)
    y = np.log(np.log(1.0 / ps))
    x = np.log(s)
    m, b = np.polyfit(x, y, 1)
    return float(m), float(np.exp(-b / m))
