"""ADROptions.grain_block (pd/block_kernels.py, the issue-9 candidate: one ADR iteration in one
launch, one grain per block, the grain in shared memory) against the three-launch iteration
of pd/solver_kernels.py: θ and f of an iteration bit for bit on the CPU (one lane per block,
same order of operations), the iterates to float rounding (the per-grain damping sums are
added once per block, so c differs by rounding); the solver falls back to the three launches
where the block iteration does not apply (bonds breaking inside the iteration, platens)."""
from __future__ import annotations

import numpy as np

from geometry.mesh import sphere_mesh
from pd.loads import PlatenLoad, PointForceLoad
from pd.model import Material, ModelBuilder
from pd.solver import ADROptions, SolverADR
from pd.state import State


def _model(device):
    d = 1.0e-3
    b = ModelBuilder()
    for k, ratio in enumerate((0.12, 0.15, 0.12)):
        b.add_grain(mesh=sphere_mesh(d * (1 + 0.1 * k)), spacing=ratio * d, horizon=3.015 * ratio * d, material=Material())
    return b.finalize(device)


def _pull(model, grain_block, iterations, first_only=False):
    """u, θ, f and the sums after ``iterations`` ADR steps of a balanced diametral pull."""
    solver = SolverADR(model, ADROptions(grain_block=grain_block))
    solver.allow_breaking = False
    state = State(model)
    load = PointForceLoad(model)
    x = model.host_point_x
    dens = np.zeros((model.point_count, 3))
    for g in range(model.grain_count):
        sl = model.grain_slice(g)
        z = x[sl, 2]
        dens[sl.start + np.argmax(z), 2] = 2e14
        dens[sl.start + np.argmin(z), 2] = -2e14
    load.set_density(dens)
    load.begin_step(0.0, 1.0)
    out = []
    for it in range(iterations):
        solver.step(state, state, None, load, ramp=min(1.0, (it + 1) / 20))
        if first_only:
            break
    assert solver.uses_grain_block() == grain_block
    return {"u": state.u.numpy(), "theta": state.dilatation.numpy(), "f": state.force.numpy(),
            "sums": solver.last_sums()[:, :4]}


def test_grain_block_iteration_matches_the_three_launches(device):
    model = _model(device)
    ref1, blk1 = _pull(model, False, 1, True), _pull(model, True, 1, True)
    exact = device == "cpu"
    for k in ("theta", "f"):
        if exact:
            np.testing.assert_array_equal(blk1[k], ref1[k], err_msg=k)
        else:
            np.testing.assert_allclose(blk1[k], ref1[k], rtol=1e-5, atol=1e-5 * np.abs(ref1[k]).max(), err_msg=k)
    np.testing.assert_allclose(blk1["sums"], ref1["sums"], rtol=1e-5, atol=1e-5 * np.abs(ref1["sums"]).max())
    ref, blk = _pull(model, False, 200), _pull(model, True, 200)
    assert np.abs(ref["u"]).max() > 0
    for k in ("u", "theta", "f"):
        np.testing.assert_allclose(blk[k], ref[k], rtol=1e-4, atol=1e-4 * np.abs(ref[k]).max(), err_msg=k)


def test_grain_block_steps_out_of_place(device):
    """state_in → state_out (two states, as SolverADR.step allows): the same as in place."""
    model = _model(device)
    load = PointForceLoad(model)
    load.set_density(np.random.default_rng(2).normal(size=(model.point_count, 3)) * 1e12)
    load.begin_step(0.0, 1.0)
    out = []
    for block in (False, True):
        solver = SolverADR(model, ADROptions(grain_block=block))
        solver.allow_breaking = False
        a, b = State(model), State(model)
        for _ in range(10):
            solver.step(a, b, None, load)
            solver.step(b, a, None, load)
        out.append(a.u.numpy())
    assert np.abs(out[0]).max() > 0
    np.testing.assert_allclose(out[1], out[0], rtol=1e-4, atol=1e-4 * np.abs(out[0]).max())


def test_grain_block_falls_back_where_it_does_not_apply(device):
    model = _model(device)
    solver = SolverADR(model, ADROptions(grain_block=True))
    assert not solver.uses_grain_block()  # bonds break inside the iteration by default
    solver.allow_breaking = False
    assert solver.uses_grain_block() and not solver.uses_grain_block(PlatenLoad(model))
    assert not SolverADR(model, ADROptions()).uses_grain_block()
    x = np.random.default_rng(1).uniform(-0.5e-3, 0.5e-3, (300, 3))
    b = ModelBuilder()
    b.add_grain(x, spacing=1.5e-4, horizon=3.015 * 1.5e-4, material=Material())
    other = SolverADR(b.finalize(device), ADROptions(grain_block=True))
    other.allow_breaking = False
    assert not other.uses_grain_block()  # not a lattice grain
