"""Elastic checks of the state-based PD kernels: zero force at zero deformation; interior
stress (force flux) under affine strain reproduces E and ν within 5 %."""

from __future__ import annotations

import numpy as np
import pytest

from pd.model import HORIZON_RATIO, Material, ModelBuilder
from pd.solver import SolverADR
from pd.state import State
from pd.stress import force_flux_traction

E, NU = 100.0e9, 0.15


def _cube(device, n=14, h=1.0e-4):
    g = (np.arange(n) - (n - 1) / 2.0) * h  # points at (k + ½) h, planes x = 0 between layers
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material(youngs_modulus=E, poisson_ratio=NU))
    return b.finalize(device), h


@pytest.fixture(scope="module")
def cube_cpu():
    import warp as wp

    wp.init()
    return _cube("cpu")


def test_zero_deformation_gives_exactly_zero_force(device):
    model, h = _cube(device, n=8)
    state = State(model)
    SolverADR(model).compute_forces(state)
    assert np.all(state.force.numpy() == 0.0)
    assert np.all(state.dilatation.numpy() == 0.0)


def test_affine_strain_interior_stress_gives_E_and_nu(device):
    model, h = _cube(device)
    strain = 2.0e-4
    x = model.host_point_x
    solver = SolverADR(model)
    # uniaxial strain ε_zz = ε: σ_zz = (λ + 2μ) ε, σ_xx = λ ε
    state = State(model)
    u = np.zeros_like(x)
    u[:, 2] = strain * x[:, 2]
    state.u.assign(u.astype(np.float32))
    solver.compute_forces(state)
    # interior points (farther than δ from every face) are in equilibrium and have θ = tr ε
    interior = np.all(np.abs(x) < x.max() - 3.1 * h, axis=1)
    assert interior.sum() > 0
    theta = state.dilatation.numpy()[interior]
    np.testing.assert_allclose(theta, strain, rtol=0.02)
    half = 1.5 * h  # patch well inside (≥ δ from the faces)
    szz = force_flux_traction(model, state, axis=2, position=0.0, patch_center=(0.0, 0.0), patch_half_width=half)[2]
    sxx = force_flux_traction(model, state, axis=0, position=0.0, patch_center=(0.0, 0.0), patch_half_width=half)[0]
    lam = sxx / strain
    mu = 0.5 * (szz - sxx) / strain
    e_pd = mu * (3 * lam + 2 * mu) / (lam + mu)
    nu_pd = lam / (2 * (lam + mu))
    assert e_pd == pytest.approx(E, rel=0.05)
    assert nu_pd == pytest.approx(NU, rel=0.05)


def test_pure_shear_interior_stress_gives_shear_modulus(device):
    model, h = _cube(device)
    gamma = 2.0e-4
    x = model.host_point_x
    state = State(model)
    u = np.zeros_like(x)
    u[:, 0] = gamma * x[:, 2]  # simple shear γ_xz: σ_xz = G γ
    state.u.assign(u.astype(np.float32))
    SolverADR(model).compute_forces(state)
    t = force_flux_traction(model, state, axis=2, position=0.0, patch_center=(0.0, 0.0), patch_half_width=1.5 * h)
    g_mod = E / (2 * (1 + NU))
    assert t[0] / gamma == pytest.approx(g_mod, rel=0.05)
