"""Hard cases of the PD grain solver (issue 8): very stiff and very soft grains, ADR at its
stated stability limit, a grain loaded exactly at its strength, fragments of a handful of
points, invalid loads.

Analytic answers used:

- ADR's fictitious density λ ∝ stiffness bound ∝ E, so the iterates of a linear elastic
  problem under displacement control are independent of E and every force scales with E
  exactly: F(E₁)/F(E₂) = E₁/E₂ (to float32 round-off, rel 1e-4 here);
- the undamped explicit iteration with λ_ii = ¼ Δt² S_i (``stiffness_safety`` = 1, the
  documented stable limit: S_i is a Gershgorin bound of the stiffness row) stays bounded:
  a ramped load gives an oscillation about the static solution of at most twice its size;
- under the affine strain u_z = ε z every bond's stretch is ε n_z² (n the bond direction, to
  first order in ε): at ε < s_c no bond breaks, at ε slightly above s_c exactly the axial
  bonds (n_z² ≈ 1) break.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from geometry.checks import ConfigError
from geometry.lattice import lattice_points
from geometry.mesh import sphere_mesh
from pd.crushing import CrushOptions, crush_grains
from pd.fragments import find_fragments
from pd.loads import PlatenLoad, PointForceLoad
from pd.model import HORIZON_RATIO, Material, ModelBuilder
from pd.solver import ADROptions, SolverADR
from pd.state import State

wp.config.quiet = True

D = 1.0e-3


def _sphere_model(device, E, *, ratio=0.2, gc=1.0e6, grains=1):
    """Grains of a lattice sphere d = 1 mm, h = ratio·d, δ = 3.015 h (G_c large: elastic)."""
    h = ratio * D
    pts = lattice_points(sphere_mesh(D, 2), h, origin=(0.0, 0.0, 0.0))
    b = ModelBuilder()
    for _ in range(grains):
        b.add_grain(
            pts,
            spacing=h,
            horizon=HORIZON_RATIO * h,
            material=Material(youngs_modulus=E, critical_energy_release_rate=gc),
        )
    return b.finalize(device), pts, h


def _platen_steps(model, opts, steps, step_ratio):
    state = State(model)
    solver = SolverADR(model, opts)
    platen = PlatenLoad(model)
    H = platen.initial_height.copy()
    forces, conv, iters = [], [], []
    for _ in range(steps):
        platen.begin_step(step_ratio * H)
        r = solver.solve_load_step(state, platen)
        platen.end_step()
        forces.append(r.platen_force.copy())
        conv.append(r.converged.copy())
        iters.append(r.iterations.copy())
    return state, np.array(forces), np.array(conv), np.array(iters)


def test_very_stiff_and_very_soft_grains_converge_and_scale_with_E(device):
    """E = 1, 100, 500 GPa, same platen closure (3 steps of 1e-3 H per platen): every step
    converges, no NaN/inf, and F ∝ E (ratios within 1e-4), u identical (1e-4 of max |u|)."""
    out = {}
    for E in (1.0e9, 100.0e9, 500.0e9):
        model, _, _ = _sphere_model(device, E)
        state, f, conv, iters = _platen_steps(model, ADROptions(tolerance=1e-4), 3, 1.0e-3)
        u = state.u.numpy()
        assert np.all(np.isfinite(u)) and np.all(np.isfinite(f))
        assert conv.all(), f"E = {E:g}: ADR did not converge (iterations {iters.ravel()})"
        assert np.all(f > 0)
        out[E] = (f[:, 0], u)
    f_ref, u_ref = out[100.0e9]
    for E in (1.0e9, 500.0e9):
        f, u = out[E]
        np.testing.assert_allclose(f / f_ref, E / 100.0e9, rtol=1e-4)
        np.testing.assert_allclose(u, u_ref, atol=1e-4 * np.abs(u_ref).max())


def test_undamped_adr_at_the_stability_limit_stays_bounded(device):
    """stiffness_safety = 1 (the stated limit) with damping switched off (damping_max = 0):
    2000 undamped iterations of a stiff (500 GPa) grain under a ramped self-equilibrated pinch
    keep max|u| ≤ 2.05 × the static (damped, converged) solution and finite."""
    model, pts, h = _sphere_model(device, 500.0e9)
    top = pts[:, 2].max()
    contact_pts = [[0.0, 0.0, top], [0.0, 0.0, -top]]
    contact_f = [[0.0, 0.0, -5.0], [0.0, 0.0, 5.0]]

    def run(opts):
        state = State(model)
        solver = SolverADR(model, opts)
        load = PointForceLoad(model)
        load.set_contact_forces(0, contact_pts, contact_f, points_per_contact=5)
        load.begin_step(0.0, 1.0)
        peaks = []
        r = solver.solve_load_step(
            state, forces=load, progress=lambda k, a: peaks.append(np.abs(state.u.numpy()).max())
        )
        return state, r, np.array(peaks)

    state, r, _ = run(ADROptions(tolerance=1e-5, max_iterations=5000))
    assert r.converged.all()
    u_static = np.abs(state.u.numpy()).max()
    assert u_static > 0
    opts = ADROptions(
        stiffness_safety=1.0,
        damping_max=0.0,
        tolerance=1e-12,
        max_iterations=2000,
        check_interval=20,
        ramp_iterations=50,
    )
    state, r, peaks = run(opts)
    assert np.all(np.isfinite(state.u.numpy()))
    assert peaks.max() <= 2.05 * u_static
    assert peaks.max() >= 0.5 * u_static  # it did move: the undamped run oscillates about the solution


def test_stiffness_safety_below_the_limit_is_refused():
    with pytest.raises(ConfigError, match="stiffness_safety"):
        ADROptions(stiffness_safety=0.99)
    with pytest.raises(ConfigError, match="damping_max"):
        ADROptions(damping_max=2.0)


def _cube_model(device, n=6, *, E=100.0e9, gc=30.0):
    h = D / n
    g = (np.arange(n) - (n - 1) / 2.0) * h
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    b = ModelBuilder()
    b.add_grain(
        x, spacing=h, horizon=HORIZON_RATIO * h, material=Material(youngs_modulus=E, critical_energy_release_rate=gc)
    )
    return b.finalize(device), x


@pytest.mark.parametrize("factor, expect", [(0.99, "none"), (1.0, "between"), (1.01, "axial")])
def test_grain_strained_exactly_at_its_critical_stretch(device, factor, expect):
    """u_z = ε z with ε = factor · s_c: below s_c nothing breaks; at s_c exactly (float32) at
    most the axial bonds break; 1 % above s_c exactly the bonds with ε n_z² > s_c break (the
    axial ones, counted on the host in float64). No NaN in the damage."""
    model, x = _cube_model(device)
    sc = float(model.host_grain_critical_stretch[0])
    eps = factor * sc
    state = State(model)
    u = np.zeros_like(x)
    u[:, 2] = eps * x[:, 2]
    state.u.assign(u.astype(np.float32))
    solver = SolverADR(model, ADROptions(break_localisation=0.0))
    broken = int(solver.break_bonds(state)[0])
    # host count of bonds whose exact stretch exceeds s_c
    src, nbr, _slot = model.bond_list()
    xi = x[nbr] - x[src]
    eta = u[nbr] - u[src]
    s = (np.linalg.norm(xi + eta, axis=1) - np.linalg.norm(xi, axis=1)) / np.linalg.norm(xi, axis=1)
    axial = s > sc * (1 - 1e-4)
    assert np.all(np.isfinite(state.damage.numpy()))
    gone = state.bond_intact.numpy()[_slot] == 0  # the bonds that broke, one flag per bond
    assert int(gone.sum()) == broken
    if expect == "none":
        assert broken == 0
    elif expect == "between":
        # at s_c exactly only bonds stretched to s_c (the axial ones, within float32) may break:
        # none with a smaller stretch, whatever the float32 rounding of the axial ones does
        assert axial.any() and not np.any(gone & ~axial)
    else:
        assert np.array_equal(gone, s > sc)  # exactly the bonds stretched beyond s_c
        assert broken > 0


def test_grain_loaded_exactly_to_its_peak_force(device):
    """Crush a grain to failure, then load a fresh identical grain exactly to the closure of
    the first one's peak (max_strain = peak closure / H): the second run is deterministic,
    stops at that closure with the same peak force (rel 1e-5), all finite."""
    model, _, _ = _sphere_model(device, 100.0e9, ratio=0.25, gc=30.0)
    opts = CrushOptions(platen_step_ratio=2.0e-3, no_fail_depth=0.0, max_strain=0.1)
    adr = ADROptions(tolerance=1e-3, max_break_rounds=50)
    res, _, _ = crush_grains(model, adr=adr, options=opts)
    r = res[0]
    assert r.failed, r.stop_reason
    assert np.all(np.isfinite(r.force))
    k = int(np.argmax(r.force))
    model2, _, _ = _sphere_model(device, 100.0e9, ratio=0.25, gc=30.0)
    opts2 = CrushOptions(platen_step_ratio=2.0e-3, no_fail_depth=0.0, max_strain=r.closure[k] / r.height * (1 - 1e-9))
    res2, state2, _ = crush_grains(model2, adr=adr, options=opts2)
    r2 = res2[0]
    assert np.all(np.isfinite(state2.u.numpy()))
    assert len(r2.force) == k + 1
    assert r2.peak_force == pytest.approx(r.peak_force, rel=1e-5)
    assert r2.stop_reason in ("strain limit", "failure (load drop)")


def test_single_point_grain_is_refused():
    b = ModelBuilder()
    with pytest.raises(ConfigError, match="at least 2 points"):
        b.add_grain(np.zeros((1, 3)), spacing=1e-4, horizon=3.015e-4, material=Material())


def test_isolated_points_are_refused():
    b = ModelBuilder()
    b.add_grain(np.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]]), spacing=1e-4, horizon=3.015e-4, material=Material())
    with pytest.raises(ConfigError, match="no bonds"):
        b.finalize("cpu")


@pytest.mark.parametrize("shape", [(2, 1, 2), (2, 2, 2), (3, 2, 1), (2, 2, 3)])
def test_fragment_of_a_handful_of_points_under_platens_and_forces(device, shape):
    """Grains of 2–8 points (a fragment's size at the comminution limit): platen closure
    converges with a finite positive force, a balanced pinch converges, no NaN, one fragment."""
    h = 1.0e-4
    x = np.array([[i, j, k] for i in range(shape[0]) for j in range(shape[1]) for k in range(shape[2])], float) * h
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    model = b.finalize(device)
    state = State(model)
    solver = SolverADR(model, ADROptions(tolerance=1e-4, max_iterations=2000))
    if shape[2] > 1:
        platen = PlatenLoad(model)
        platen.begin_step(1e-4 * platen.initial_height)
        r = solver.solve_load_step(state, platen)
        platen.end_step()
        assert r.converged.all() and r.platen_force[0] > 0
    load = PointForceLoad(model)
    load.set_contact_forces(0, [x[0], x[-1]], [x[0] - x[-1], x[-1] - x[0]], points_per_contact=1)
    load.begin_step(0.0, 1.0)
    r = solver.solve_load_step(state, forces=load)
    assert r.converged.all()
    assert np.all(np.isfinite(state.u.numpy()))
    frags = find_fragments(model, state)
    assert frags[0].n_fragments == 1


def test_point_forces_on_a_collinear_fragment(device):
    """(Was docs/hard_cases.md bug 1, fixed in f3d8d55.) A fragment of points on one line
    (2 points, a needle): the balancing body force needs J⁻¹ with J singular about the line; the load must still be set (pseudo-inverse: the
    moment about the line cannot be carried and is zero for forces at the points) and ADR
    must converge."""
    h = 1.0e-4
    for n in (2, 4):
        x = np.column_stack([np.zeros(n), np.zeros(n), np.arange(n) * h])
        b = ModelBuilder()
        b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
        model = b.finalize(device)
        load = PointForceLoad(model)
        load.set_contact_forces(0, [x[0], x[-1]], [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], points_per_contact=1)
        load.begin_step(0.0, 1.0)
        state = State(model)
        r = SolverADR(model, ADROptions(tolerance=1e-4, max_iterations=2000)).solve_load_step(state, forces=load)
        assert r.converged.all() and np.all(np.isfinite(state.u.numpy()))


def test_unloaded_grain_converges_at_once(device):
    """(Was docs/hard_cases.md bug 2, fixed in f3d8d55.) A grain with no load has residual
    exactly 0: it should be converged at the first check
    (not run max_iterations and report converged = False)."""
    model, _ = _cube_model(device, n=3)
    state = State(model)
    solver = SolverADR(model, ADROptions(max_iterations=500, check_interval=25))
    load = PointForceLoad(model)
    load.begin_step(0.0, 1.0)
    r = solver.solve_load_step(state, forces=load)
    assert np.all(state.u.numpy() == 0.0)
    assert r.converged.all() and r.iterations.max() <= 50


def test_non_finite_contact_force_gives_a_clear_error(device):
    """A NaN contact force is refused when it is set (ConfigError naming the grain and the
    row), and a non-finite load density that gets past it stops ADR with FloatingPointError
    naming the loads; never a silent NaN state."""
    model, x = _cube_model(device, n=3)
    state = State(model)
    solver = SolverADR(model)
    load = PointForceLoad(model)
    with pytest.raises(ConfigError, match=r"contact forces of grain 0 must be finite: row 0 is \[0.0, 0.0, nan\]"):
        load.set_contact_forces(0, [x[0]], [[0.0, 0.0, np.nan]])
    dens = np.zeros((model.point_count, 3))
    dens[0, 2] = np.inf
    load.set_density(dens)
    load.begin_step(0.0, 1.0)
    with pytest.raises(FloatingPointError, match=r"non-finite value \(check loads and time step\)"):
        solver.solve_load_step(state, forces=load)
