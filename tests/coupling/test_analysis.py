"""Known-answer tests of coupling.post.analysis (paper eq. 9-19; 002 Weibull; 003 fractal)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coupling.post import analysis as an


def _uniform_normals(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _sample_anisotropic(rng, a, n):
    """Normals drawn from E(n) = (1 + a_ij n_i n_j)/(4π) by rejection."""
    bound = 1.0 + np.max(np.abs(np.linalg.eigvalsh(a)))
    out = []
    while sum(len(o) for o in out) < n:
        v = _uniform_normals(rng, 4 * n)
        dens = 1.0 + np.einsum("ci,ij,cj->c", v, a, v)
        out.append(v[rng.random(v.shape[0]) * bound < dens])
    return np.concatenate(out)[:n]


# --- stress and strain -------------------------------------------------------


def test_p_q_eta_phi_hand_values():
    s1, s2, s3 = 9.0e6, 5.0e6, 3.0e6
    assert an.mean_stress(s1, s2, s3) == pytest.approx(17.0e6 / 3.0, rel=1e-12)
    q = math.sqrt(((4.0) ** 2 + 2.0**2 + 6.0**2) / 2.0) * 1e6  # eq. 10
    assert an.deviatoric_stress(s1, s2, s3) == pytest.approx(q, rel=1e-12)
    assert an.stress_ratio(s1, s2, s3) == pytest.approx(q / (17.0e6 / 3.0), rel=1e-12)
    assert an.mobilised_friction_angle(s1, s3) == pytest.approx(math.asin(6.0 / 12.0), rel=1e-12)
    # eq. 17 from a tensor agrees with eq. 9-10 from principal values
    p, q17 = an.tensor_invariants(np.diag([s3, s2, s1]))
    assert p == pytest.approx(17.0e6 / 3.0, rel=1e-12)
    assert q17 == pytest.approx(q, rel=1e-12)


def test_friction_angle_rule_peak_and_mean_after():
    eps = np.linspace(0.0, 0.6, 601)
    s3 = np.full_like(eps, 1.5e6)
    # softening: peak ratio 4 at 5 %, then 3 after 20 %
    ratio = np.where(eps < 0.05, 1.0 + 60.0 * eps, np.maximum(3.0, 4.0 - 10.0 * (eps - 0.05)))
    phi, rule = an.friction_angle_of_run(eps, ratio * s3, s3)
    assert rule == "peak"
    assert phi == pytest.approx(math.asin(3.0 / 5.0), abs=1e-3)
    # hardening: no peak; mean of φ_m over ε1 ≥ 0.4
    ratio_h = 1.0 + 2.0 * np.sqrt(eps)
    phi_h, rule_h = an.friction_angle_of_run(eps, ratio_h * s3, s3)
    late = eps >= 0.4
    expect = np.mean(np.arcsin((ratio_h[late] - 1) / (ratio_h[late] + 1)))
    assert rule_h == "mean_after"
    assert phi_h == pytest.approx(expect, rel=1e-12)


def test_dilatancy_rate_of_a_piecewise_linear_curve():
    e1 = np.linspace(0.0, 0.2, 201)
    ev = np.where(e1 < 0.1, -0.4 * e1, -0.04 + 0.25 * (e1 - 0.1))
    rate = an.dilatancy_rate(e1, ev, window=0.01)
    assert np.allclose(rate[e1 < 0.09], -0.4, atol=1e-9)
    assert np.allclose(rate[e1 > 0.11], 0.25, atol=1e-9)


# --- grading ------------------------------------------------------------------


def test_fractal_dimension_of_sampled_power_law_number_based(rng):
    # N(d > d0) = N (d0/d_min)^-D exactly in expectation for a Pareto law (no upper cut)
    for dim in (2.3, 2.7):
        d = 0.1e-3 * rng.random(50_000) ** (-1.0 / dim)
        got, k, d0, n = an.fractal_dimension_number(d)
        assert abs(got - dim) < 0.05, (dim, got)


def test_fractal_dimension_mass_based_exact_grading():
    # volumes so that M(R<r)/M_T = (r/r_L)^(3-D) at every size of a log grid
    dim = 2.5
    r = np.geomspace(1e-5, 1e-3, 60)
    frac = (r / r[-1]) ** (3.0 - dim)
    vol = np.diff(np.concatenate([[0.0], frac]))
    got, rr, ff = an.fractal_dimension_mass(r, vol, d_min=r[0])
    assert got == pytest.approx(dim, abs=0.05)


def test_grading_curve_and_sieve_size():
    d, f = an.grading_curve([2e-3, 1e-3], [1e-9, 3e-9], fines_volume=1e-9)
    assert np.allclose(d, [1e-3, 2e-3])
    assert np.allclose(f, [0.8, 1.0])
    ps = np.array([[1.0, 3.0, 2.0], [0.5, 0.4, 0.3]]) * 1e-3
    assert np.allclose(an.sieve_size(ps), [2e-3, 0.4e-3])
    assert np.allclose(an.sieve_size(ps, axis="major"), [3e-3, 0.5e-3])
    assert an.equivalent_diameter(math.pi / 6.0 * 1e-9) == pytest.approx(1e-3, rel=1e-12)
    assert list(an.number_exceeding([1, 2, 3, 4], [0.5, 2, 4])) == [4, 2, 0]


def test_hardin_zero_for_unchanged_grading_and_hand_case():
    d0 = np.full(100, 1.0e-3)
    v0 = np.full(100, math.pi / 6.0 * 1e-9)
    assert an.hardin_breakage(d0, v0, d0, v0) == pytest.approx(0.0, abs=1e-15)
    # half the mass broken into 0.5 mm pieces (8 per grain, same volume):
    # B_p = log10(1/0.074) = 1.130768; B_p' = 0.5*1.130768 + 0.5*log10(0.5/0.074)
    # B_t = 0.5*log10(2) = 0.150515; B_r = 0.150515/1.130768 = 0.133109
    d1 = np.concatenate([np.full(50, 1.0e-3), np.full(400, 0.5e-3)])
    v1 = np.concatenate([np.full(50, v0[0]), np.full(400, v0[0] / 8.0)])
    assert an.breakage_potential(d0, v0) == pytest.approx(1.130768, abs=1e-6)
    assert an.hardin_breakage(d0, v0, d1, v1) == pytest.approx(0.133109, abs=1e-6)
    # all mass gone to fines below the cut-off: B_r = 1
    assert an.hardin_breakage(d0, v0, [], [], fines_volume=v0.sum()) == pytest.approx(1.0)


# --- breakage statistics -------------------------------------------------------


def test_events_breakage_ratio_and_crushing_probability_hand_case():
    strain = np.array([0.005, 0.015, 0.025, 0.031, 0.059])
    children = np.array([3, 4, 2, 5, 3])
    c, counts, edges = an.events_per_strain_increment(strain, increment=0.02)
    assert np.allclose(edges, [0.0, 0.02, 0.04, 0.06])
    assert list(counts) == [2, 2, 1]
    _, ratio, _ = an.breakage_ratio(strain, children, increment=0.02)
    assert np.allclose(ratio, [3.5, 3.5, 3.0])
    _, ratio2, _ = an.breakage_ratio([0.01], [3], increment=0.02, end=0.06)
    assert ratio2[0] == 3.0 and np.isnan(ratio2[1:]).all()
    # sizes of parents, snapshots at 0 and 0.02
    parent_size = np.array([1.0, 1.0, 0.6, 0.3, 0.6]) * 1e-3
    snaps = [np.full(10, 1.0e-3), np.concatenate([np.full(8, 1e-3), np.full(4, 0.6e-3), np.full(2, 0.3e-3)])]
    _, prob, _ = an.crushing_probability(
        strain, parent_size, [0.0, 0.02], snaps, size_edges=np.array([0.0, 0.5, 0.9, 2.0]) * 1e-3, increment=0.02
    )
    assert np.isnan(prob[0, 0]) and np.isnan(prob[0, 1]) and prob[0, 2] == pytest.approx(0.2)
    assert np.allclose(prob[1], [0.5, 0.25, 0.0])
    assert np.allclose(prob[2], [0.0, 0.25, 0.0])


# --- contact network -----------------------------------------------------------


def test_mechanical_coordination_removes_rattlers_iteratively():
    # triangle 0-1-2; 3 touches 0 and 5; 5 touches only 3 (rattler) -> then 3 has one
    # contact and goes too; 4 has none; 1 also touches a wall (id 100), which is ignored
    a = np.array([0, 1, 2, 3, 5, 1])
    b = np.array([1, 2, 0, 0, 3, 100])
    ids = np.arange(6)
    kept, live = an.remove_rattlers(ids, a, b)
    assert list(kept) == [True, True, True, False, False, False]
    assert list(live) == [True, True, True, False, False, False]
    z, nc, npart = an.mechanical_coordination(ids, a, b)
    assert (nc, npart) == (3, 3) and z == pytest.approx(2.0)
    # counting the wall contact of grain 1 changes nothing here; a grain held by one grain
    # and one wall stays when walls count
    assert an.mechanical_coordination(ids, a, b, count_walls=True)[:3] == (2.0, 3, 3)
    a_w, b_w = np.r_[a, 3], np.r_[b, 100]
    z_w, nc_w, np_w = an.mechanical_coordination(ids, a_w, b_w, count_walls=True)
    assert (nc_w, np_w) == (4, 4) and z_w == pytest.approx(2.0)
    assert an.mechanical_coordination(ids, a_w, b_w)[1:] == (3, 3)
    # a 4-clique: Z = 3 with nobody removed
    a4, b4 = np.array([0, 0, 0, 1, 1, 2]), np.array([1, 2, 3, 2, 3, 3])
    assert an.mechanical_coordination(np.arange(4), a4, b4)[0] == pytest.approx(3.0)
    groups = an.mean_coordination_by_group(ids, [1, 1, 1, 0.4, 0.4, 0.4], a, b, size_edges=[0, 0.5, 2])
    assert np.allclose(groups, [(2 + 0 + 1) / 3.0, (3 + 2 + 2) / 3.0])


def test_merge_contact_points_per_pair():
    a = np.array([0, 0, 1, 2])
    b = np.array([1, 1, 0, 3])
    n = np.array([[1, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1.0]])
    f = np.array([[2, 0.5, 0], [1, 0, 0], [-3, 0, 0], [0, 0, 4.0]])
    p = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [5, 5, 5.0]])
    ma, mb, mn, mf, mp = an.merge_contact_points(a, b, n, f, p)
    assert list(ma) == [0, 2] and list(mb) == [1, 3]
    assert np.allclose(mf[0], [6, 0.5, 0]) and np.allclose(mn[0], [1, 0, 0])
    assert np.allclose(mp[0], [0, (0 * 2 + 1 * 1 + 2 * 3) / 6.0, 0])


def test_strong_weak_networks_hand_case():
    fn = np.array([1.0, 1.0, 1.0, 5.0])  # mean 2: one strong contact
    a = np.array([0, 1, 2, 0])
    b = np.array([1, 2, 3, 4])
    net = an.strong_weak_networks(fn, a, b, original_ids=[0, 1, 2], child_ids=[3, 4, 5])
    assert net.mean_force == pytest.approx(2.0)
    assert net.strong_share == pytest.approx(0.25) and net.weak_share == pytest.approx(0.75)
    assert net.strong_mean_force == pytest.approx(5.0) and net.weak_mean_force == pytest.approx(1.0)
    assert net.particles == {"os": 1, "ow": 2, "cs": 1, "cw": 1}
    assert net.particles_total == 5  # grain 5 is not in contact


# --- fabric -------------------------------------------------------------------


def test_fabric_anisotropy_isotropic_sample_near_zero(rng):
    # E[A_c^2] = 56.25/N for isotropic normals; A_c^2 N / 56.25 ~ chi2(5)/5, so
    # 15.2/sqrt(N) bounds it with probability 0.999: tolerance 16/sqrt(N)
    n = 20_000
    ac = an.fabric_anisotropy(_uniform_normals(rng, n))
    assert ac < 16.0 / math.sqrt(n)
    # exactly isotropic fabric: the six ±axis normals
    assert an.fabric_anisotropy(np.vstack([np.eye(3), -np.eye(3)])) == pytest.approx(0.0, abs=1e-12)


def test_fabric_anisotropy_known_sets(rng):
    # all normals along z: Φ = diag(0,0,1), a = diag(-2.5,-2.5,5), A_c = sqrt(1.5*37.5) = 7.5
    assert an.fabric_anisotropy(np.tile([0.0, 0.0, 1.0], (10, 1))) == pytest.approx(7.5)
    # density 1 + a:nn with a = diag(-0.2, -0.2, 0.4): A_c = sqrt(1.5*0.24) = 0.6;
    # sampling noise for N = 100 000 is about 7.5/sqrt(N) = 0.024 spread over 5 components
    a = np.diag([-0.2, -0.2, 0.4])
    normals = _sample_anisotropic(rng, a, 100_000)
    assert an.fabric_anisotropy(normals) == pytest.approx(0.6, abs=0.03)
    phi = an.fabric_tensor(normals)
    assert np.allclose(phi, np.eye(3) / 3.0 + 2.0 / 15.0 * a, atol=0.005)
    # uniform forces: the force-weighted fabric is the fabric
    assert an.force_fabric_anisotropy(normals, np.ones(len(normals))) == pytest.approx(
        an.fabric_anisotropy(normals), rel=1e-12
    )


def test_rose_diagram_isotropic_density_is_one(rng):
    normals = _uniform_normals(rng, 50_000)
    rose = an.rose_diagram(normals, np.ones(len(normals)), n_polar=6, n_azimuth=8)
    # 96 000 samples in 48 cells: 2000 per cell, relative noise 1/sqrt(2000) = 0.022
    assert np.allclose(rose["density"], 1.0, atol=0.1)
    assert np.allclose(rose["mean_force"], 1.0)
    assert rose["density"].mean() == pytest.approx(1.0, rel=1e-12)


# --- stress from contacts ------------------------------------------------------


def test_contact_stress_hand_built_set_and_decomposition():
    force = np.array([[0.0, 0.0, 10.0], [2.0, 0.0, 0.0], [0.0, 3.0, 1.0]])
    branch = np.array([[0.0, 0.0, 1e-3], [1e-3, 0.0, 0.0], [0.0, 1e-3, 1e-3]])
    vol = 1e-9
    sigma = an.contact_stress(force, branch, vol)
    expect = np.zeros((3, 3))
    expect[2, 2] = (10.0 * 1e-3 + 1.0 * 1e-3) / vol
    expect[0, 0] = 2.0 * 1e-3 / vol
    expect[1, 1] = 3.0 * 1e-3 / vol
    expect[1, 2] = 3.0 * 1e-3 / vol
    expect[2, 1] = 1.0 * 1e-3 / vol
    assert np.allclose(sigma, expect, rtol=1e-12)
    # groups: bodies 0-2 original, 3 child; mean normal force 13/3: only 10 N is strong
    a, b = np.array([0, 1, 2]), np.array([1, 2, 3])
    fn = np.array([10.0, 2.0, 1.0])  # f·n with n along the branch of each contact
    labels = an.contact_groups(a, b, fn, original_ids=[0, 1, 2])
    assert list(labels) == ["os", "ow", "cw"]
    parts = an.stress_decomposition(force, branch, vol, labels)
    assert np.allclose(sum(parts[g] for g in an.GROUPS), parts["total"], rtol=1e-12)
    assert np.allclose(parts["total"], expect, rtol=1e-12)
    assert np.allclose(parts["cs"], 0.0)


def test_decomposition_parts_sum_on_random_set(rng):
    nc = 500
    normals = _uniform_normals(rng, nc)
    fn = rng.exponential(size=nc)
    force = normals * fn[:, None] + 0.2 * rng.normal(size=(nc, 3))
    branch = normals * rng.uniform(0.5e-3, 1e-3, size=(nc, 1))
    a = rng.integers(0, 100, nc)
    b = rng.integers(100, 200, nc)
    labels = an.contact_groups(a, b, fn, original_ids=np.arange(150))
    parts = an.stress_decomposition(force, branch, 1e-6, labels)
    total = parts["total"]
    assert np.allclose(sum(parts[g] for g in an.GROUPS), total, rtol=1e-10, atol=1e-6)
    p, q = an.tensor_invariants(total)
    qs = [an.projected_deviator(parts[g], total) for g in an.GROUPS]
    assert sum(qs) == pytest.approx(q, rel=1e-10)
    fab = an.fabric_decomposition(normals, labels)
    a_total = an.deviatoric_anisotropy(an.fabric_tensor(normals))
    assert np.allclose(sum(fab[g][1] for g in an.GROUPS), a_total, atol=1e-12)
    acs = [an.projected_deviator(fab[g][1], a_total) for g in an.GROUPS]
    assert sum(acs) == pytest.approx(an.fabric_anisotropy(normals), rel=1e-10)


def test_friction_utilisation_hand_case():
    force = np.array([[0.3, 0.0, 1.0], [0.0, 0.1, 2.0], [0.0, 0.0, -1.0]])
    normal = np.tile([0.0, 0.0, 1.0], (3, 1))
    u = an.friction_utilisation(force, normal, 0.3)
    assert u[0] == pytest.approx(1.0) and u[1] == pytest.approx(0.1 / 0.6) and np.isnan(u[2])


def test_weibull_fit_recovers_sampled_parameters(rng):
    # mean-rank regression on N = 1000 strengths: over 50 seeds the spread of m is 0.09
    # (3 %) and of sigma0 1.2 %; tolerances are about 3 sigma
    m, sigma0 = 3.0, 30.0e6
    strengths = sigma0 * rng.weibull(m, 1000)
    fit = an.weibull_fit(strengths)
    assert fit.m == pytest.approx(m, rel=0.10)
    assert fit.sigma0 == pytest.approx(sigma0, rel=0.04)
    assert fit.survival[0] == pytest.approx(1.0 - 1.0 / 1001.0)
