"""Screening of crushing candidates (coupling/breakage/screening.py): the crushing-force estimate,
contact grouping per grain, unbalanced force ratios and the four criteria."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coupling.triaxial import measure as M
from coupling.breakage.screening import PAPER_CRUSHING_COEFFICIENT, crushing_force, grain_contact_forces, screen_grains


def test_paper_base_case_gives_30_MPa():
    # paper: G_c0 = 30 J/m^2 for a 1.7 mm sphere gives a characteristic strength of 30 MPa (F/d^2)
    d = 1.7e-3
    f = crushing_force(d, 30.0, 100.0e9, PAPER_CRUSHING_COEFFICIENT)
    assert f / d**2 == pytest.approx(30.0e6, rel=1e-12)
    # Table 1 threshold: 0.8 F_c of a 1 mm grain at 15 J/m^2 is close to the listed 20 N
    f1 = crushing_force(1.0e-3, 15.0, 100.0e9, PAPER_CRUSHING_COEFFICIENT)
    assert 0.8 * f1 == pytest.approx(20.0, rel=0.15)


def test_lefm_scaling():
    f = lambda d, g: crushing_force(d, g, 100.0e9, 1.0)  # noqa: E731
    assert f(2e-3, 15.0) / f(1e-3, 15.0) == pytest.approx(2.0**1.5, rel=1e-12)
    assert f(1e-3, 60.0) / f(1e-3, 15.0) == pytest.approx(2.0, rel=1e-12)
    # strength sigma = F/d^2 falls as d^-1/2 at fixed G_c
    assert (f(4e-3, 15.0) / 16e-6) / (f(1e-3, 15.0) / 1e-6) == pytest.approx(0.5, rel=1e-12)


def _contacts(rng, n_walls=6, n_grains=5, k=30):
    a = rng.integers(0, n_walls + n_grains, size=k)
    b = rng.integers(n_walls, n_walls + n_grains, size=k)
    b = np.where(a == b, (b - n_walls + 1) % n_grains + n_walls, b)
    return {
        "body_a": a.astype(np.int32),
        "body_b": b.astype(np.int32),
        "point": rng.normal(size=(k, 3)),
        "force": rng.normal(size=(k, 3)),
        "count": k,
    }


def test_contact_grouping_matches_measure(rng):
    c = _contacts(rng)
    loads = grain_contact_forces(c, n_walls=6, n_grains=5)
    nb = 11
    is_grain = np.arange(nb) >= 6
    ratio_ref, system_ref = M.unbalanced_force_ratio(nb, c["body_a"], c["body_b"], c["force"], is_grain)
    ratio, system = loads.unbalanced_ratio()
    np.testing.assert_allclose(ratio, ratio_ref[6:], rtol=1e-12, atol=1e-15)
    assert system == pytest.approx(system_ref, rel=1e-12)
    # largest force per grain, and forces *on* the grain (+f on b, -f on a)
    for g in range(5):
        pts, frc = loads.of(g)
        sel_b = c["body_b"] == g + 6
        sel_a = c["body_a"] == g + 6
        want = np.concatenate([c["force"][sel_b], -c["force"][sel_a]])
        assert len(frc) == len(want)
        np.testing.assert_allclose(frc.sum(axis=0), want.sum(axis=0), atol=1e-12)
        assert loads.max_force[g] == pytest.approx(np.linalg.norm(want, axis=1).max() if len(want) else 0.0)


def test_screening_criteria():
    E, kappa = 100.0e9, 1.0
    d = np.array([1e-3, 1e-3, 0.24e-3, 1e-3, 0.5e-3])
    gc = np.full(5, 15.0)
    fc = crushing_force(d, gc, E, kappa)
    fmax = np.array([0.81, 0.79, 2.0, 2.0, 1.5]) * fc
    unb = np.array([0.0, 0.0, 0.0, 0.03, 0.01])

    def screen(system_unbalanced, **kw):
        return screen_grains(
            diameter=d,
            critical_energy_release_rate=gc,
            max_force=fmax,
            unbalanced_ratio=unb,
            system_unbalanced=system_unbalanced,
            youngs_modulus=E,
            coefficient=kappa,
            **kw,
        )

    r = screen(0.01)
    # 0: above 80 %; 1: below; 2: too small; 3: unbalanced; 4: yes (highest ratio first)
    assert r.candidates.tolist() == [4, 0]
    np.testing.assert_allclose(r.load_ratio, fmax / fc)
    r2 = screen(0.021)
    assert r2.candidates.size == 0 and not r2.system_ok
    r3 = screen(0.0, max_candidates=1)
    assert r3.candidates.tolist() == [4]


def test_stronger_grain_needs_more_force():
    E = 100.0e9
    d = np.full(2, 1e-3)
    gc = np.array([15.0, 60.0])
    f = np.full(2, 1.2 * crushing_force(1e-3, 15.0, E, 0.7))
    r = screen_grains(
        diameter=d,
        critical_energy_release_rate=gc,
        max_force=f,
        unbalanced_ratio=np.zeros(2),
        system_unbalanced=0.0,
        youngs_modulus=E,
        coefficient=0.7,
    )
    assert r.candidates.tolist() == [0]
    assert r.load_ratio[1] == pytest.approx(r.load_ratio[0] / math.sqrt(4.0))


def test_unbalanced_ratio_ignores_speculative_contacts_and_rattlers(rng):
    """Zero-force (speculative) contacts leave every ratio unchanged; a grain held by one
    vanishing force (a rattler, ratio 1) stays out of the system mean."""
    c = _contacts(rng)
    ref_r, ref_s = grain_contact_forces(c, n_walls=6, n_grains=5).unbalanced_ratio()
    k = 12
    spec = {
        "body_a": np.concatenate([c["body_a"], rng.integers(0, 11, size=k).astype(np.int32)]),
        "body_b": np.concatenate([c["body_b"], rng.integers(6, 11, size=k).astype(np.int32)]),
        "point": np.concatenate([c["point"], rng.normal(size=(k, 3))]),
        "force": np.concatenate([c["force"], np.zeros((k, 3))]),
        "count": c["count"] + k,
    }
    r, s = grain_contact_forces(spec, n_walls=6, n_grains=5).unbalanced_ratio()
    np.testing.assert_allclose(r, ref_r, rtol=1e-12)
    assert s == pytest.approx(ref_s, rel=1e-12)
    nb = 11
    is_grain = np.arange(nb) >= 6
    r_m, s_m = M.unbalanced_force_ratio(nb, spec["body_a"], spec["body_b"], spec["force"], is_grain)
    np.testing.assert_allclose(r_m[6:], ref_r, rtol=1e-12)
    # a sixth grain (body 11) touched once by a wall with a force 1e-6 of the others
    rat = {
        "body_a": np.append(c["body_a"], 0).astype(np.int32),
        "body_b": np.append(c["body_b"], 11).astype(np.int32),
        "point": np.vstack([c["point"], np.zeros((1, 3))]),
        "force": np.vstack([c["force"], [[0.0, 0.0, 1e-6]]]),
        "count": c["count"] + 1,
    }
    r6, s6 = grain_contact_forces(rat, n_walls=6, n_grains=6).unbalanced_ratio()
    assert r6[5] == pytest.approx(1.0)
    assert s6 == pytest.approx(ref_s, rel=1e-12)
