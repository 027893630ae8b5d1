"""eq. 2, 3, 4 and the mean-rank Weibull fit against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geometry.checks import ConfigError
from pd.strength import child_gc, critical_stretch, weibull_fit_mean_rank, weibull_gc


def test_critical_stretch_eq2_hand_value():
    # E = 100 GPa, ν = 0.15: K = 100e9/(3·0.7) = 47.619 GPa, G = 100e9/2.3 = 43.478 GPa
    # 3G + (3/4)^4 (K − 5G/3) = 130.435e9 + 0.31640625·(47.619e9 − 72.464e9) = 122.574e9 Pa
    # δ = 1e-3 m, G_c = 30 J/m²: s_c = sqrt(30 / 122.574e6) = 4.9472e-4
    assert critical_stretch(30.0, 100e9, 0.15, 1e-3) == pytest.approx(4.9472e-4, rel=1e-4)
    # bond-based sqrt(5Gc/(9Kδ)) would be 5.906e-4: the state-based value must differ (16 %)
    assert abs(critical_stretch(30.0, 100e9, 0.15, 1e-3) / math.sqrt(5 * 30 / (9 * 47.619e9 * 1e-3)) - 1) > 0.1


def test_critical_stretch_scales_as_sqrt_gc_over_delta():
    a = critical_stretch(30.0, 100e9, 0.15, 1e-3)
    assert critical_stretch(120.0, 100e9, 0.15, 1e-3) == pytest.approx(2 * a, rel=1e-12)
    assert critical_stretch(30.0, 100e9, 0.15, 4e-3) == pytest.approx(a / 2, rel=1e-12)


def test_weibull_gc_eq3_hand_value():
    rng = np.random.default_rng(7)
    u = np.random.default_rng(7).uniform(np.finfo(float).tiny, 1.0)
    # G_c = 30 (−ln U)^(2/3) (V/V0)^(−2/3) with V/V0 = 8 → factor 8^(−2/3) = 1/4
    expect = 30.0 * (-math.log(u)) ** (2 / 3) / 4.0
    assert weibull_gc(30.0, 3.0, 8.0, 1.0, rng) == pytest.approx(expect, rel=1e-12)


def test_weibull_gc_distribution_median():
    # median of (−ln U)^(2/ψ) is (ln 2)^(2/ψ)
    rng = np.random.default_rng(1)
    gc = weibull_gc(30.0, 3.0, 1.0, 1.0, rng, size=20000)
    assert np.median(gc) == pytest.approx(30.0 * math.log(2) ** (2 / 3), rel=0.02)


def test_child_gc_eq4_hand_value():
    # V_ch/V_pr = 1/8, ψ = 3: (1/8)^(−2/3) = 4
    assert child_gc(15.0, 1.0, 8.0, 3.0) == pytest.approx(60.0, rel=1e-12)
    np.testing.assert_allclose(child_gc(15.0, np.array([1.0, 8.0]), 8.0, 3.0), [60.0, 15.0])


def test_weibull_fit_recovers_modulus():
    # exact quantiles of a Weibull law with m = 3, σ0 = 30 MPa at the mean ranks
    n = 50
    ps = 1 - np.arange(1, n + 1) / (n + 1)
    s = 30e6 * (np.log(1 / ps)) ** (1 / 3)
    m, s0 = weibull_fit_mean_rank(s[::-1])
    assert m == pytest.approx(3.0, rel=1e-9)
    assert s0 == pytest.approx(30e6, rel=1e-9)


@pytest.mark.parametrize("nu", [0.5, 0.6, -1.0])
def test_bad_poisson_ratio_names_key_and_range(nu):
    with pytest.raises(ConfigError, match=r"poisson_ratio.*allowed range \(-1.0, 0.5\)"):
        critical_stretch(30.0, 100e9, nu, 1e-3)
