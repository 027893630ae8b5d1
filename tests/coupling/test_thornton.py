r"""Regular-packing triaxial benchmark (Thornton 1979; paper Table 2).

Derivation of the peak ratio. Take a sliding contact whose normal n makes the angle θ with the
plane normal to the load axis z: n = (cosθ cosα, cosθ sinα, sinθ), α its azimuth. At the
Coulomb limit the tangential force is T = μN = N tanφ and, for the upper grain sliding down
the lower one, the resultant F lies in the vertical plane of n at the angle θ + φ to the
horizontal: F = F (cos(θ+φ) cosα, cos(θ+φ) sinα, sin(θ+φ)). With the branch vector d = 2R n,
the Christoffersen stress (eq. 15) of the array is

    σ_zz = (1/V) Σ F sin(θ+φ) 2R sinθ,    σ_xx = (1/V) Σ F cos(θ+φ) 2R cosθ cos²α.

The sliding contacts of a sphere sit at evenly spaced azimuths (4 in FCC along a cube axis,
3 in the rhombic array), so Σ cos²α = (number of contacts)/2 and

    σ1/σ3 = σ_zz/σ_xx = 2 tanθ tan(θ + φ),  tanφ = μ.

Contacts with θ = 0 (normal to the load axis) are opened by the wedging of the layer above and
carry no force. FCC along a cube axis: θ = 45°, 2 tan(45° + φ) = 2(1+μ)/(1−μ). Rhombic (FCC
along a body diagonal, each sphere in a pocket of three): tanθ = √2,
2√2 (√2 + μ)/(1 − √2μ) = (4 + 2√2μ)/(1 − √2μ).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from coupling.triaxial.thornton import contact_inclination, fcc_packing, rhombic_packing, run_thornton, theory_ratio


@pytest.mark.parametrize("mu", [0.1, 0.25, 0.4])
def test_theory_formulas(mu):
    assert theory_ratio("fcc", mu) == pytest.approx(2 * (1 + mu) / (1 - mu), rel=1e-12)
    assert theory_ratio("rhombic", mu) == pytest.approx(
        (4 + 2 * math.sqrt(2) * mu) / (1 - math.sqrt(2) * mu), rel=1e-12
    )
    assert theory_ratio("fcc", 0.3) == pytest.approx(3.714, abs=5e-4)
    assert theory_ratio("rhombic", 0.3) == pytest.approx(8.421, abs=5e-4)


@pytest.mark.parametrize("packing", ["fcc", "rhombic"])
def test_packings_have_exactly_the_contact_inclinations(packing):
    R = 0.5e-3
    if packing == "fcc":
        pos, walls = fcc_packing(4, R)
        axes = np.eye(3)
    else:
        pos, walls, axes = rhombic_packing(9, 5, R)
    tree = cKDTree(pos)
    d, _ = tree.query(pos, k=2)
    assert d[:, 1].min() == pytest.approx(2 * R, rel=1e-9)  # touching, no overlap
    pairs = tree.query_pairs(2 * R * (1 + 1e-9), output_type="ndarray")
    v = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    incl = np.degrees(np.arcsin(np.abs(v[:, 2]) / np.linalg.norm(v, axis=1)))
    assert set(np.round(incl, 6)) == {0.0, round(math.degrees(contact_inclination(packing)), 6)}
    # the walls touch the outermost spheres
    s = pos @ axes.T
    assert np.allclose(s.min(axis=0) - R, walls[0::2], atol=1e-12)
    assert np.allclose(s.max(axis=0) + R, walls[1::2], atol=1e-12)


# Run sizes (peak error against theory, measured on the CPU; the limit is 0.5 %). Solver sweeps a
# step: μ = 0.1 converges in 300, μ = 0.4 needs 1000 (600: FCC 0.36 %). The FCC platen load is
# ramped over 120 steps (0.15 % at μ = 0.1, 0.24 % at μ = 0.4; 100-200 steps give 0.24-0.34 % at
# μ = 0.4), the rhombic one over the default 200 (150 steps: 0.51 % at μ = 0.4). The rhombic array is
# checked at size 4 at μ = 0.1 (162 spheres, the smallest with interior contacts: 0.09 %) and at
# size 6 at μ = 0.4 (451 spheres: 0.40 %; size 5: 0.47 %).
# Each pair runs on one xdist worker (--dist loadgroup), groups being scheduled before single tests.
@pytest.mark.xdist_group("thornton_fcc")
@pytest.mark.parametrize("mu, iterations", [(0.1, 300), (0.4, 1000)])
def test_fcc_peak_ratio_matches_thornton(mu, iterations):
    """FCC loaded along a cube axis, σ3 = 1.5 MPa on frictionless lateral walls: peak σ1/σ3
    within 0.5 % of 2(1+μ)/(1−μ), and the array slides once it is passed."""
    out = run_thornton(packing="fcc", friction=mu, size=6, iterations=iterations, ramp_steps=120)
    assert out["relative_error"] < 0.005, out["peak_ratio"]
    assert out["peak_ratio"] <= out["theory"] * 1.001  # an upper bound for sliding contacts at 45°
    assert out["final_axial_strain"] > 0.005  # it failed after the limit


@pytest.mark.xdist_group("thornton_rhombic")
@pytest.mark.parametrize("mu, size, iterations", [(0.1, 4, 300), (0.4, 6, 1000)])
def test_rhombic_peak_ratio_matches_thornton(mu, size, iterations):
    """FCC loaded along a body diagonal (the rhombic array, θ = arctan√2), spheres that slide
    without rolling (rotation locked: Thornton's limit is the sliding one; with free rotation
    this array has a rolling mechanism and fails early): peak σ1/σ3 within 0.5 % of
    (4 + 2√2μ)/(1 − √2μ), and the array slides once it is passed."""
    out = run_thornton(packing="rhombic", friction=mu, size=size, iterations=iterations)
    assert out["rotation_locked"]
    assert out["relative_error"] < 0.005, out["peak_ratio"]
    assert out["peak_ratio"] <= out["theory"] * 1.001
    assert out["final_axial_strain"] > 0.005
