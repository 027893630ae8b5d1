"""NSCD solver physics: resting, rolling, mass ratio, settling pile, warm start, overflow.

Analytic references are stated per test; all tests run on the ``device`` fixture.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from geometry.checks import ConfigError
from nscd.collision import CollisionPipeline
from nscd.contacts import ContactOverflowError
from nscd.model import BODY_FORCE_CONTROLLED, BODY_KINEMATIC, ModelBuilder
from nscd.solver import SolverOptions, SolverPGS
from nscd.tuning import SolverTuning
from scenes import sphere_stack

G = 9.81


def _run(model, steps, dt, *, pipeline=None, solver=None, state=None, every=None, tuning=None, **options):
    """``steps`` steps of ``dt``; ``options``: SolverOptions keywords, ``tuning``: a SolverTuning."""
    pipeline = pipeline or CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = solver or SolverPGS(
        model, contact_capacity=pipeline.contact_capacity, options=SolverOptions(**options), tuning=tuning
    )
    state = state or model.state()
    history = []
    for i in range(steps):
        pipeline.collide(state, contacts, dt=dt, check=False)
        solver.step(state, state, contacts, dt)
        if every and (i + 1) % every == 0:
            history.append((state.body_q.numpy().copy(), state.body_v.numpy().copy(), state.body_w.numpy().copy()))
    pipeline.check_overflow(contacts)
    return state, contacts, solver, history


def test_sphere_rests_on_plane(device):
    """A 1 mm grain (paper: ρ = 79,500 kg/m³, dt = 1e-5 s) on a plane under gravity stays
    put: |drift| < 1e-4 d over 10,000 steps; the contact carries its weight m g."""
    r = 0.5e-3
    b = ModelBuilder(friction=[[0.3, 0.3], [0.3, 0.3]])
    b.add_spheres(positions=[[0.0, 0.0, r]], radii=r, density=79500.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    state, contacts, solver, _ = _run(model, 10000, 1.0e-5)
    p = state.body_q.numpy()[0, :3]
    assert np.all(np.isfinite(p))
    assert np.linalg.norm(p - [0.0, 0.0, r]) < 1.0e-4 * 2 * r
    weight = model.body_mass[0] * G
    f = solver.wall_reactions(contacts, [1])[0]
    assert f == pytest.approx([0.0, 0.0, -weight], rel=1e-4, abs=1e-6 * weight)
    ub = solver.unbalanced_force(state, contacts)
    assert ub.system < 1e-4


@pytest.mark.parametrize("method", ["gauss_seidel", "contact_colored", "jacobi"])
def test_rolling_without_slip_keeps_v_equal_omega_r(device, method):
    """A sphere rolling on a plane (μ = 0.5) with v = ω r: friction stays zero, so v and
    ω r stay equal (and constant) to 1e-4 relative."""
    r, v0 = 0.01, 0.2
    b = ModelBuilder(friction=[[0.5, 0.5], [0.5, 0.5]])
    b.add_spheres(positions=[[0.0, 0.0, r]], radii=r, density=2650.0, velocities=[[v0, 0.0, 0.0]])
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    state = model.state()
    state.body_w.assign(np.array([[0.0, v0 / r, 0.0], [0.0, 0.0, 0.0]], dtype=np.float32))
    state, *_ = _run(model, 500, 1.0e-3, state=state, method=method, iterations=50)
    v = state.body_v.numpy()[0]
    w = state.body_w.numpy()[0]
    assert v[0] == pytest.approx(v0, rel=1e-4)
    assert w[1] * r == pytest.approx(v[0], rel=1e-4)
    assert abs(state.body_q.numpy()[0, 2] - r) < 1e-4 * r


def test_sliding_sphere_starts_rolling_at_five_sevenths(device):
    """A sphere launched without spin (v0, μ = 0.2) slides, friction μ m g decelerates it and
    spins it up; pure rolling starts at t* = 2 v0 / (7 μ g) with v = 5/7 v0 (solid sphere,
    I = 2/5 m r²), and v = ω r afterwards."""
    r, v0, mu, dt = 0.01, 0.5, 0.2, 1.0e-4
    b = ModelBuilder(friction=[[mu, mu], [mu, mu]])
    b.add_spheres(positions=[[0.0, 0.0, r]], radii=r, density=2650.0, velocities=[[v0, 0.0, 0.0]])
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    t_star = 2 * v0 / (7 * mu * G)
    half = int(0.5 * t_star / dt)
    state, _, _, _ = _run(model, half, dt)
    v_half = state.body_v.numpy()[0, 0]
    assert v_half == pytest.approx(v0 - mu * G * half * dt, rel=2e-3)
    state, _, _, _ = _run(model, int(1.5 * t_star / dt), dt)
    v = state.body_v.numpy()[0, 0]
    w = state.body_w.numpy()[0, 1]
    assert v == pytest.approx(5.0 / 7.0 * v0, rel=2e-3)
    assert w * r == pytest.approx(v, rel=1e-3)


def test_heavy_grain_on_light_fragment(device):
    """A grain 10⁴ times heavier than the fragment below it (same size, on a plane) neither
    sinks through nor explodes: overlaps stay < 1 % of r, speeds < 1e-5 m/s, and the plane
    carries the total weight. PGS converges at a rate ≈ 1 − m_light/m_heavy per sweep here,
    so the first step needs ~10⁵ sweeps; warm starting makes later steps cheap."""
    r = 0.5e-3
    b = ModelBuilder(friction=[[0.3, 0.3], [0.3, 0.3]])
    light = b.add_spheres(positions=[[0.0, 0.0, r]], radii=r, density=7.95)
    heavy = b.add_spheres(positions=[[0.0, 0.0, 3 * r]], radii=r, density=79500.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    assert model.body_mass[heavy[0]] / model.body_mass[light[0]] == pytest.approx(1e4)
    state, contacts, solver, hist = _run(model, 2000, 1.0e-5, every=100, iterations=100000, tolerance=1e-8)
    for q, v, _ in hist:
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(v))
        assert np.abs(v).max() < 1e-5
        assert q[0, 2] > r * 0.99
        assert q[1, 2] - q[0, 2] > 2 * r * 0.99
    f = solver.wall_reactions(contacts, [2])[0]
    total = (model.body_mass[0] + model.body_mass[1]) * G
    assert -f[2] == pytest.approx(total, rel=1e-2)


@pytest.mark.parametrize("method", ["auto", "contact_colored"])
def test_pile_of_spheres_settles_in_a_box(device, rng, method):
    """~100 spheres dropped into a box of 5 walls come to rest: no NaN, total energy
    (kinetic + potential) never rises above its start (dissipative contacts), the
    translational kinetic energy at the end is < 1e-6 of the potential energy released (the
    total, with free spins on the frictionless floor, < 1e-3), every sphere stays in the
    box and overlaps stay < 1 % of r."""
    r, L = 0.005, 0.05
    n_side = 4
    b = ModelBuilder(friction=[[0.3, 0.0], [0.0, 0.0]])
    grid = (np.arange(n_side) + 0.5) * (L / n_side) - L / 2
    pts = np.array([[x, y, 0.02 + 2.2 * r * k] for k in range(7) for x in grid for y in grid])
    pts[:, :2] += rng.uniform(-0.2 * r, 0.2 * r, size=(len(pts), 2))
    b.add_spheres(positions=pts, radii=r, density=2650.0)
    for point, normal in [
        ((0, 0, 0), (0, 0, 1)),
        ((-L / 2, 0, 0), (1, 0, 0)),
        ((L / 2, 0, 0), (-1, 0, 0)),
        ((0, -L / 2, 0), (0, 1, 0)),
        ((0, L / 2, 0), (0, -1, 0)),
    ]:
        b.add_wall(point=point, normal=normal)
    model = b.finalize(device)
    n = len(pts)
    mass = model.body_mass[:n]
    dt = 1.0e-3

    def energy(q, v, w):
        kin = 0.5 * (mass * (v[:n] ** 2).sum(1)).sum() + 0.5 * (0.4 * mass * r * r * (w[:n] ** 2).sum(1)).sum()
        return kin, (mass * G * q[:n, 2]).sum()

    e0 = sum(energy(model.body_q_np, model.body_v_np, model.body_w_np))
    pe0 = energy(model.body_q_np, model.body_v_np, model.body_w_np)[1]
    state, contacts, solver, hist = _run(model, 1500, dt, every=50, iterations=100, tolerance=1e-6, method=method)
    for q, v, w in hist:
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(v))
        kin, pot = energy(q, v, w)
        assert kin + pot <= e0 * (1 + 1e-6)
    q, v, w = hist[-1]
    kin, pot = energy(q, v, w)
    kin_translation = 0.5 * (mass * (v[:n] ** 2).sum(1)).sum()
    assert kin_translation < 1e-6 * (pe0 - pot)
    # a sphere left spinning about the vertical on the frictionless floor keeps its spin
    # (nothing dissipates it), so the rotational part is bounded loosely
    assert kin < 1e-3 * (pe0 - pot)
    assert np.all(np.abs(q[:n, :2]) < L / 2 - r * 0.99)
    assert np.all(q[:n, 2] > r * 0.99)
    c = contacts.numpy()
    assert c["gap"].min() > -0.01 * r
    assert solver.unbalanced_force(state, contacts).system < 0.05


def test_kinematic_wall_pushes_sphere(device):
    """A kinematic wall moving at u pushes a frictionless sphere (no gravity) at exactly u."""
    r, u = 0.01, 0.05
    b = ModelBuilder(gravity=(0, 0, 0), friction=[[0.0, 0.0], [0.0, 0.0]])
    b.add_spheres(positions=[[r, 0.0, 0.0]], radii=r, density=1000.0)
    b.add_wall(point=(0, 0, 0), normal=(1, 0, 0), flags=BODY_KINEMATIC, velocity=(u, 0, 0))
    model = b.finalize(device)
    state, *_ = _run(model, 200, 1.0e-3)
    assert state.body_v.numpy()[0, 0] == pytest.approx(u, rel=1e-5)
    assert state.body_q.numpy()[1, 0] == pytest.approx(u * 0.2, rel=1e-4)
    assert state.body_q.numpy()[0, 0] - state.body_q.numpy()[1, 0] == pytest.approx(r, rel=1e-3)


def test_contact_overflow_raises(device):
    """A contact buffer smaller than the contact count raises ContactOverflowError (no NaN)."""
    r = 0.01
    b = ModelBuilder()
    b.add_spheres(positions=[[2 * r * i, 0.0, r] for i in range(10)], radii=r, density=1000.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    pipeline = CollisionPipeline(model, contact_capacity=5)
    contacts = pipeline.contacts()
    with pytest.raises(ContactOverflowError, match="capacity is 5"):
        pipeline.collide(model.state(), contacts)
    pipeline = CollisionPipeline(model, pair_capacity=3)
    with pytest.raises(ContactOverflowError, match="pair_capacity"):
        pipeline.collide(model.state(), pipeline.contacts())


def test_warm_start_reduces_iterations(device):
    """A column of 5 resting spheres: with warm starting the solver converges in far fewer
    sweeps than from zero impulses (same tolerance)."""
    r = 0.005
    b = ModelBuilder(friction=[[0.3, 0.3], [0.3, 0.3]])
    b.add_spheres(positions=[[0.0, 0.0, r + 2 * r * i] for i in range(5)], radii=r, density=2650.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    its = {}
    for ws in (0.0, 1.0):
        _, _, solver, _ = _run(model, 200, 1e-3, warm_start_factor=ws, iterations=1000, tolerance=1e-8)
        its[ws] = solver.iterations()
    assert its[1.0] * 5 < its[0.0]


def test_options_reject_bad_values():
    with pytest.raises(ConfigError, match=r"solver.omega .*\(0.0, 2.0\)"):
        SolverOptions(omega=2.5)
    with pytest.raises(ConfigError, match="solver.method"):
        SolverOptions(method="newton")
    with pytest.raises(ConfigError, match=r"solver.iterations = 0 .*\[1, 100000\]"):
        SolverOptions(iterations=0)
    with pytest.raises(ConfigError, match=r"tuning.residual_check_every = -1 .*\[0, 100000\]"):
        SolverTuning(residual_check_every=-1)
    with pytest.raises(ConfigError, match="tuning.graph_sweeps"):
        SolverTuning(graph_sweeps=1)


def test_tuning_is_resolved_for_the_device(device):
    """SolverPGS without ``tuning=`` takes SolverTuning.for_device: CUDA graphs on CUDA only."""
    b = ModelBuilder()
    b.add_spheres(positions=[[0.0, 0.0, 0.001]], radii=0.001, density=2650.0)
    model = b.finalize(device)
    solver = SolverPGS(model, contact_capacity=8)
    assert solver.tuning == SolverTuning.for_device(device)
    assert solver.tuning.graph_sweeps == wp.get_device(device).is_cuda
    assert SolverTuning.for_device("cpu") == SolverTuning(graph_sweeps=False)
    assert solver.options == SolverOptions() and not solver.record_residuals


@pytest.mark.parametrize("method", ["auto", "contact_colored"])
def test_force_controlled_wall_transmits_its_load(device, method):
    """A force-controlled wall (servo) pushing with F on a frictionless column of 3 spheres
    (no gravity) onto a fixed wall: at rest the fixed wall's reaction equals F (statics) and
    the servo moves only along its free DOF."""
    r, F = 0.005, 2.0
    b = ModelBuilder(gravity=(0, 0, 0), friction=[[0.0, 0.0], [0.0, 0.0]])
    b.add_spheres(positions=[[0.0, 0.0, r + 2 * r * i] for i in range(3)], radii=r, density=2650.0)
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    servo = b.add_wall(
        point=(0, 0, 6 * r + 1e-4), normal=(0, 0, -1), flags=BODY_FORCE_CONTROLLED, mass=0.05, dof_mask=(0, 0, 1)
    )
    model = b.finalize(device)
    state = model.state()
    f = np.zeros((model.body_count, 3), np.float32)
    f[servo] = [0.3, 0.0, -F]
    state.body_f.assign(f)
    state, contacts, solver, _ = _run(model, 600, 1e-3, state=state, iterations=500, tolerance=1e-9, method=method)
    react = solver.wall_reactions(contacts, [floor, servo])
    assert react[0] == pytest.approx([0.0, 0.0, -F], abs=1e-3 * F)
    assert react[1] == pytest.approx([0.0, 0.0, F], abs=1e-3 * F)
    q = state.body_q.numpy()
    assert q[servo, 0] == 0.0 and q[servo, 2] == pytest.approx(6 * r, abs=1e-3 * r)
    assert np.abs(state.body_v.numpy()[servo]).max() < 1e-6


@pytest.mark.parametrize("method", ["contact_colored", "jacobi"])
def test_servo_wall_makes_no_light_body_for_the_parallel_polish(device, method):
    """A grain 36 × lighter than the servo wall it touches is no "light body" of the parallel
    variants' polish (contact_colored: colour by colour; jacobi: one thread,
    nscd.solver_kernels.light_polish_kernel): only contacts between two free bodies are
    listed, so a triaxial box's heavy servo walls put none of their wall contacts into it (with them a 5,000-grain step on an H100 took 3.1 s, not 0.12 s). A heavy
    free grain on a light one is still listed."""
    r = 0.005
    b = ModelBuilder(gravity=(0, 0, 0), friction=[[0.0, 0.0], [0.0, 0.0]])
    b.add_spheres(positions=[[0.0, 0.0, r + 2 * r * i] for i in range(3)], radii=r, density=2650.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    servo = b.add_wall(
        point=(0, 0, 6 * r - 1e-5), normal=(0, 0, -1), flags=BODY_FORCE_CONTROLLED, mass=0.05, dof_mask=(0, 0, 1)
    )
    model = b.finalize(device)
    assert model.body_mass[servo] / model.body_mass[0] > 10.0
    _state, contacts, solver, _ = _run(model, 3, 1e-3, method=method)
    assert int(contacts.count.numpy()[0]) >= 4  # floor, two grain pairs, servo
    assert int(solver.stiff_count.numpy()[0]) == 0
    # a free sphere 1000 × heavier on top: its contact with the light one is listed
    b = ModelBuilder(gravity=(0, 0, -G), friction=[[0.0, 0.0], [0.0, 0.0]])
    b.add_spheres(positions=[[0.0, 0.0, r]], radii=r, density=2650.0)
    b.add_spheres(positions=[[0.0, 0.0, 3 * r]], radii=r, density=2650.0e3)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    _state, contacts, solver, _ = _run(b.finalize(device), 3, 1e-3, method=method)
    assert int(solver.stiff_count.numpy()[0]) >= 1


def _without_and_with_graphs(model, steps, **kw):
    """Two ``_run``s of ``steps`` steps of 1e-4 s (``kw``: its keywords), host convergence checks every 10
    sweeps: the sweeps launched one by one, then replayed as CUDA graphs (``graph_sweeps``)."""
    return [
        _run(model, steps, 1e-4, tuning=SolverTuning(residual_check_every=10, graph_sweeps=graph), **kw)
        for graph in (False, True)
    ]


@pytest.mark.parametrize("method", ["contact_colored", "jacobi"])
def test_graph_sweeps_stop_at_convergence(device, rng, method):
    """A solve that converges after a few graph blocks stops there: the sweep count is that of
    the host loop (the device counts only sweeps before convergence; with graphs the host reads
    the flag one block late, so at most one block of no-op sweeps follows) and far below
    iterations; bit for bit the same step on the CPU, where both take the host loop."""
    r = 0.001
    model, _ = sphere_stack(device, rng, r)
    runs = _without_and_with_graphs(model, 10, iterations=300, tolerance=1e-5, method=method)
    out = [
        (state.body_q.numpy(), contacts.numpy()["impulse"], solver.iterations()) for state, contacts, solver, _ in runs
    ]
    for q, impulse, iterations in out:
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(impulse))
        assert 0 < iterations < 150
    if not wp.get_device(device).is_cuda:
        assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
        assert out[0][2] == out[1][2]


@pytest.mark.parametrize("method", ["contact_colored", "jacobi"])
def test_graph_sweeps_give_the_same_step(device, rng, method):
    """The sweeps between two host convergence checks replayed as one CUDA graph
    (``graph_sweeps``, cuda only) give bit-identical poses, velocities and impulses and the
    same sweep count as launching them one by one; on the CPU both take the host loop
    (iterations = 25 with checks every 10: two graph blocks and a 5-sweep remainder).
    On cuda the contact list order comes from atomic slot counters, so two runs of the same
    scene are not bit-identical even without graphs (measured on an H200: 1.4 mm apart after
    20 steps of this drop, graph vs no graph 0.18 mm); there the test checks that both paths
    keep the stack finite and above the floor."""
    r = 0.001
    model, pts = sphere_stack(device, rng, r)
    runs = _without_and_with_graphs(model, 20, every=5, iterations=25, tolerance=1e-9, method=method)
    out = [(hist, contacts.numpy()["impulse"], solver.iterations()) for _, contacts, solver, hist in runs]
    if wp.get_device(device).is_cuda:
        for hist, impulse, iterations in out:
            q = hist[-1][0]
            assert np.all(np.isfinite(q)) and np.all(np.isfinite(impulse))
            assert q[: len(pts), 2].min() > 0.99 * r and 1 <= iterations <= 25
        return
    for (qa, va, wa), (qb, vb, wb) in zip(out[0][0], out[1][0]):
        assert np.array_equal(qa, qb) and np.array_equal(va, vb) and np.array_equal(wa, wb)
    assert np.array_equal(out[0][1], out[1][1])
    assert out[0][2] == out[1][2]
