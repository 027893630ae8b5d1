"""Specimen preparation: random packing without overlap, box scaling, consolidation to sigma3."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from coupling.sim.scene import estimate_box, grain_diameters, scene_from_dict
from coupling.triaxial.specimen import (
    consolidate,
    interior_void_ratio,
    load_specimen,
    loose_specimen,
    prepare_specimen,
    random_packing,
    save_specimen,
    wall_layer_fit,
)
from geometry.checks import ConfigError

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("specimen")


@pytest.mark.parametrize(
    "dist", [{"size_distribution": "mono"}, {"size_distribution": "uniform", "d_min": 0.6e-3, "d_max": 1.2e-3}]
)
def test_random_packing_has_no_overlap_and_stays_in_the_box(dist):
    s = scene_from_dict({"seed": 3, "specimen": {"count": 400, "initial_packing_fraction": 0.3, **dist}})
    sp = loose_specimen(s)
    r = 0.5 * sp.diameters
    tree = cKDTree(sp.positions)
    pairs = tree.query_pairs(3 * r.max(), output_type="ndarray")
    assert pairs.size
    gap = np.linalg.norm(sp.positions[pairs[:, 0]] - sp.positions[pairs[:, 1]], axis=1) - r[pairs].sum(axis=1)
    assert gap.min() >= 0.0
    w = sp.wall_position
    lo = np.array([w[0], w[2], w[4]])
    hi = np.array([w[1], w[3], w[5]])
    assert np.all(sp.positions - r[:, None] >= lo - 1e-15) and np.all(sp.positions + r[:, None] <= hi + 1e-15)
    # packing fraction over the region the centres can reach is the requested one
    inner = np.prod(hi - lo - sp.diameters.max())
    assert np.sum(math.pi / 6 * sp.diameters**3) / inner == pytest.approx(0.3, rel=0.02)


def test_same_seed_same_packing():
    s = scene_from_dict({"seed": 9, "specimen": {"count": 50}})
    assert np.array_equal(loose_specimen(s).positions, loose_specimen(s).positions)


def test_box_scales_with_solid_volume_to_the_paper_box():
    s = scene_from_dict({"specimen": {"count": 5000}})
    w, h = estimate_box(s.specimen)
    assert w == pytest.approx(16.0e-3) and h == pytest.approx(16.4e-3)
    s = scene_from_dict({"specimen": {"count": 625}})
    assert estimate_box(s.specimen)[0] == pytest.approx(8.0e-3)


def test_too_dense_rsa_names_the_key():
    with pytest.raises(ConfigError, match="initial_packing_fraction"):
        random_packing(np.full(200, 1e-3), np.full(3, 5e-3), np.random.default_rng(0), max_tries_per_grain=64)


def test_uniform_diameters_in_range():
    s = scene_from_dict({"specimen": {"count": 1000, "size_distribution": "uniform", "d_min": 0.5e-3, "d_max": 1.0e-3}})
    d = grain_diameters(s.specimen, np.random.default_rng(0))
    assert d.min() >= 0.5e-3 and d.max() <= 1.0e-3


# ----------------------------------------------------------------------------- void ratio (docs/triaxial.md)


def _scene60(**specimen):
    """The 60-grain scene (seed 2) of the void ratio tests; ``specimen``: more [specimen] keys."""
    return scene_from_dict(
        {
            "seed": 2,
            "specimen": {"count": 60, "min_consolidation_steps": 200, "max_consolidation_steps": 5000, **specimen},
            "nscd": {"iterations": 300},
            "output": {"interval_steps": 50, "snapshot_steps": 50},
        }
    )


@pytest.fixture(scope="module")
def frictionless60():
    s = _scene60(prep_friction=0.0)
    return consolidate(s, loose_specimen(s))


@pytest.fixture(scope="module")
def frictional60():
    s = _scene60(prep_friction=FRICTIONAL_MU)
    return consolidate(s, loose_specimen(s))


#: μ_prep of the loosening test and the measured 60-grain void ratios (seed 2, σ3 = 1.5 MPa,
#: 2026-12-13): μ_prep = 0 → e = E60_FRICTIONLESS, μ_prep = 0.6 → E60_FRICTIONAL
FRICTIONAL_MU = 0.6
E60_FRICTIONLESS = 0.903
E60_FRICTIONAL = 0.993
E60_TOLERANCE = 0.03


def test_consolidation_reaches_sigma3_and_balance(frictionless60, tmp_path):
    """Six frictionless walls, σ3 = 1.5 MPa: every wall-pair stress within 1 % of σ3 and the
    system unbalanced force ratio < 0.02 (the convergence test of coupling/triaxial/specimen.py)."""
    sp = frictionless60
    assert np.all(np.abs(sp.stress / 1.5e6 - 1.0) <= 0.01)
    assert sp.unbalanced < 0.02
    assert sp.void_ratio == pytest.approx(sp.box_volume() / sp.solid_volume() - 1.0)
    assert 0.45 < sp.void_ratio < 1.2  # a real packing, looser than RCP in a 4 d box (wall layers)
    save_specimen(tmp_path / "specimen.h5", sp, scene=_scene60(prep_friction=0.0))
    back = load_specimen(tmp_path / "specimen.h5")
    assert np.array_equal(back.positions, sp.positions) and back.void_ratio == sp.void_ratio
    assert np.array_equal(back.void_ratio_history, sp.void_ratio_history)
    # no grain overlaps more than 1 % of d after consolidation
    tree = cKDTree(sp.positions)
    pairs = tree.query_pairs(1.0e-3, output_type="ndarray")
    if pairs.size:
        dist = np.linalg.norm(sp.positions[pairs[:, 0]] - sp.positions[pairs[:, 1]], axis=1)
        assert dist.min() > 0.99e-3


def test_prepare_specimen_writes_the_file(tmp_path):
    """prepare_specimen consolidates and saves ``out_dir/specimen.h5`` (a 20-grain box)."""
    s = scene_from_dict(
        {
            "seed": 4,
            "specimen": {"count": 20, "min_consolidation_steps": 100, "max_consolidation_steps": 5000},
            "output": {"interval_steps": 50, "snapshot_steps": 50},
        }
    )
    sp = prepare_specimen(s, out_dir=tmp_path)
    back = load_specimen(tmp_path / "specimen.h5")
    assert np.array_equal(back.positions, sp.positions) and back.steps == sp.steps


def test_specimen_file_count_mismatch(tmp_path):
    s = scene_from_dict({"specimen": {"count": 20}})
    sp = loose_specimen(s)
    save_specimen(tmp_path / "sp.h5", sp)
    bad = scene_from_dict({"specimen": {"count": 21, "file": str(tmp_path / "sp.h5")}})
    with pytest.raises(ConfigError, match="specimen.count"):
        prepare_specimen(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_specimen(tmp_path / "none.h5")


def test_void_ratio_falls_as_consolidation_completes(frictionless60):
    """The recorded void ratio falls from the loose RSA box to the consolidated one and has
    settled (last two windows within 0.002) when the stress/balance test stops the run."""
    h = frictionless60.void_ratio_history
    assert h.shape[1] == 2 and h.shape[0] >= 4
    assert np.all(np.diff(h[:, 0]) == 50)
    e = h[:, 1]
    assert e[0] > e[-1] + 0.5
    assert e[-1] == pytest.approx(frictionless60.void_ratio)
    # monotone while the walls close in (0.005: a wall may bounce back by a few micrometres)
    assert np.all(np.diff(e) < 0.005)
    assert abs(e[-1] - e[-2]) < 0.002


def test_prep_friction_raises_the_void_ratio(frictionless60, frictional60):
    """μ_prep jams the packing earlier: a looser box, a looser core (inset d_max)."""
    assert frictional60.prep_friction == FRICTIONAL_MU
    assert frictional60.void_ratio > frictionless60.void_ratio + 0.05
    assert frictional60.core_void_ratio() > frictionless60.core_void_ratio()


def test_preparation_reaches_the_stated_void_ratios(frictionless60, frictional60):
    """The documented preparation reproduces its measured 60-grain void ratios within 0.03."""
    assert frictionless60.void_ratio == pytest.approx(E60_FRICTIONLESS, abs=E60_TOLERANCE)
    assert frictional60.void_ratio == pytest.approx(E60_FRICTIONAL, abs=E60_TOLERANCE)
    assert np.all(np.abs(frictional60.stress / 1.5e6 - 1.0) <= 0.01) and frictional60.unbalanced < 0.02


def test_core_is_denser_than_the_whole_box(frictionless60):
    """The wall layers loosen a small box: the core (inset d_max) is denser than the box."""
    assert frictionless60.core_void_ratio() < frictionless60.void_ratio - 0.1
    # 60 grains: no core 1.5 d_max in is a diameter wide, so no interior value
    assert math.isnan(frictionless60.interior_void_ratio())
    assert math.isnan(frictionless60.summary()["interior_void_ratio"])


def _fcc_block(cells, d=1.0e-3):
    a = d * math.sqrt(2.0)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    idx = np.array([(i, j, k) for i in range(cells) for j in range(cells) for k in range(cells)])
    pts = ((idx[:, None, :] + base[None]) * a).reshape(-1, 3)
    lo, hi = pts.min(axis=0) - d / 2, pts.max(axis=0) + d / 2
    return pts, np.full(len(pts), d), np.array([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]])


def test_interior_void_ratio_of_an_fcc_block():
    """A 6³-cell FCC block between walls touching its outer spheres: the interior is the FCC
    fraction π/(3√2) = 0.7405 (within 0.012, the sampling error of 40³ points), the whole box
    (half-empty wall layers) far looser; moving the walls out does not change the interior."""
    pts, d, w = _fcc_block(6)
    e_int = interior_void_ratio(pts, d, w, points_per_axis=40)
    fcc_fraction = math.pi / (3.0 * math.sqrt(2.0))
    solid_int = 1.0 / (1.0 + e_int)
    assert solid_int == pytest.approx(fcc_fraction, abs=0.012)
    e_box = np.prod(w[1::2] - w[0::2]) / np.sum(math.pi / 6.0 * d**3) - 1.0
    assert e_box > e_int + 0.1
    w2 = w + np.array([-1, 1, -1, 1, -1, 1]) * 0.2e-3
    e_int2 = interior_void_ratio(pts, d, w2, points_per_axis=40)
    solid_int2 = 1.0 / (1.0 + e_int2)
    assert solid_int2 == pytest.approx(fcc_fraction, abs=0.012)


def test_wall_layer_fit_recovers_the_layer():
    """φ = φ∞ − k/W fitted to exact data returns φ∞, k and the 16 mm value; one width raises."""
    W = np.array([4e-3, 6e-3, 9e-3])
    phi = 0.64 - 0.5e-3 / W
    f = wall_layer_fit(W, 1.0 / phi - 1.0)
    assert f["phi_inf"] == pytest.approx(0.64) and f["k"] == pytest.approx(0.5e-3)
    assert f["void_ratio"] == pytest.approx(1.0 / (0.64 - 0.5e-3 / 16e-3) - 1.0)
    with pytest.raises(ValueError):
        wall_layer_fit([5e-3], [0.7])


def test_six_force_controlled_walls_keep_the_aspect(frictionless60):
    """With the bottom held the lateral pairs close twice as fast as the height (five walls at
    the same speed limit): the box ends ~1.2 W tall (1.205 measured); ``fixed_bottom = false``
    closes the three pairs alike (1.117 measured: 60 grains jam unevenly, 1.037 at 300)."""
    L = frictionless60.box_gaps()
    held = L[2] / (0.5 * (L[0] + L[1]))
    assert held > 1.15
    s = _scene60(fixed_bottom=False)
    sp = consolidate(s, loose_specimen(s))
    L = sp.box_gaps()
    free = L[2] / (0.5 * (L[0] + L[1]))
    assert free < held - 0.05 and free == pytest.approx(1.025, abs=0.1)
    assert np.all(np.abs(sp.stress / 1.5e6 - 1.0) <= 0.01) and sp.unbalanced < 0.02
    assert sp.wall_position[4] > 0.0  # the bottom moved in too
    with pytest.raises(ConfigError, match="specimen.fixed_bottom"):
        scene_from_dict({"specimen": {"fixed_bottom": "no"}})


def test_agitation_densifies_the_frictionless_packing(frictionless60):
    """specimen.agitation_cycles: random grain velocities (1 m/s rms) at 0.1 σ3, then back to σ3:
    the 60-grain box goes from e = 0.903 to 0.867 (measured, 10 cycles of 100 steps) and is
    consolidated again (stress within 1 %, unbalanced < 0.02)."""
    s = _scene60(agitation_cycles=10)
    sp = consolidate(s, loose_specimen(s))
    assert sp.void_ratio < frictionless60.void_ratio - 0.02
    assert sp.void_ratio == pytest.approx(0.867, abs=E60_TOLERANCE)
    assert sp.steps > frictionless60.steps + 10 * 100
    assert np.all(np.abs(sp.stress / 1.5e6 - 1.0) <= 0.01) and sp.unbalanced < 0.02
    with pytest.raises(ConfigError, match="specimen.agitation_stress_fraction"):
        scene_from_dict({"specimen": {"agitation_stress_fraction": 0.0}})


def test_agitation_is_left_out_when_it_cannot_meet_the_deadline(frictionless60):
    """With a deadline, the agitation cycles run only when they fit in the time left at the step
    rate so far: 100,000 cycles cannot fit in 10 min, so the converged packing before them is
    returned, the same as without agitation (before the fix the cycles ignored the deadline)."""
    import time

    s = _scene60(prep_friction=0.0, agitation_cycles=100_000)
    sp = consolidate(s, loose_specimen(s), deadline=time.perf_counter() + 600.0)
    assert sp.converged
    assert sp.steps == frictionless60.steps and sp.void_ratio == frictionless60.void_ratio


def test_grading_curve_specimen_follows_the_sieve_curve():
    from coupling.sim.scene import scene_from_dict
    from coupling.triaxial.specimen import estimate_box, grain_diameters

    sizes, passing = [0.5e-3, 0.71e-3, 1.0e-3, 1.4e-3], [0.0, 30.0, 70.0, 100.0]
    sc = scene_from_dict(
        {"specimen": {"count": 3000, "size_distribution": "grading", "sieve_sizes": sizes, "percent_passing": passing}}
    )
    d = grain_diameters(sc.specimen, np.random.default_rng(4))
    v = d**3
    finer = [100.0 * v[d <= s].sum() / v.sum() for s in sizes]
    assert np.allclose(finer, passing, atol=1.0)  # % by mass passing each sieve
    assert d.min() >= sizes[0] and d.max() <= sizes[-1] and sc.specimen.d_max_effective == sizes[-1]
    width, height = estimate_box(sc.specimen, sc.material)
    assert width > 0 and height > width
    # the same seed, the same grains; a small specimen still spans the curve
    d2 = grain_diameters(sc.specimen, np.random.default_rng(4))
    assert np.array_equal(d, d2)
    small = scene_from_dict(
        {"specimen": {"count": 20, "size_distribution": "grading", "sieve_sizes": sizes, "percent_passing": passing}}
    ).specimen
    ds = grain_diameters(small, np.random.default_rng(0))
    assert ds.max() > 1.0e-3 and ds.min() < 0.71e-3


@pytest.mark.parametrize(
    "sizes, passing, match",
    [
        ([1e-3, 0.5e-3], [0.0, 100.0], "must increase strictly"),
        ([0.5e-3, 1e-3], [50.0, 40.0], "must not decrease"),
        ([0.5e-3, 1e-3], [0.0, 90.0], "allowed: 100 at the largest sieve"),
        ([0.5e-3, 1e-3], [0.0], "lists of equal length"),
        ([0.5e-3, 1e-3], [0.0, 120.0], "percent_passing"),
    ],
)
def test_bad_grading_curve_names_the_key(sizes, passing, match):
    from coupling.sim.scene import scene_from_dict
    from geometry.checks import ConfigError

    with pytest.raises(ConfigError, match=match):
        scene_from_dict(
            {"specimen": {"size_distribution": "grading", "sieve_sizes": sizes, "percent_passing": passing}}
        )
