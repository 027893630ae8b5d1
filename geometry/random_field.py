"""Smooth random fields on point sets (pure functions, SI units).

:func:`gaussian_random_field` samples a stationary Gaussian field of unit variance and Gaussian
covariance C(r) = exp(−r² / (2ℓ²)) by random Fourier modes (Rahimi & Recht): with wave vectors
k_m ~ N(0, I/ℓ²) and phases ψ_m ~ U(0, 2π),

    F(x) = sqrt(2/K) Σ_m cos(k_m · x + ψ_m).

The field is a function of position alone, so two point sets of the same body (a coarse and a
fine lattice) sample the same field: a property carried by it does not change with resolution.
"""

from __future__ import annotations

import numpy as np

from geometry.checks import check_positive, check_range

__all__ = ["gaussian_random_field"]


def gaussian_random_field(points, *, correlation_length: float, rng: np.random.Generator, modes: int = 256):
    """Values (n,) float64 of one draw of the field at ``points`` (n, 3) (m).

    ``correlation_length`` ℓ (m) > 0; ``modes`` K ≥ 1 random Fourier modes (the marginal is
    Gaussian in the limit of many modes; 256 give a unit variance within a few per cent)."""
    check_positive("correlation_length", correlation_length)
    check_range("modes", modes, low=1, high=1 << 20, integer=True)
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    k = rng.standard_normal((int(modes), 3)) / float(correlation_length)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=int(modes))
    return np.sqrt(2.0 / modes) * np.cos(x @ k.T + phase).sum(axis=1)
