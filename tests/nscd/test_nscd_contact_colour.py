"""Contact-parallel coloured Gauss–Seidel (``method="contact_colored"``): the per-step greedy
colouring of the contacts is valid (no two contacts of a colour share a dynamic body, every
contact coloured once, walls add no conflicts, colour count near the largest dynamic degree),
and the solve converges like the sequential Gauss–Seidel to the same velocities and impulses.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from geometry.checks import ConfigError
from nscd.collision import CollisionPipeline
from nscd.model import BODY_DYNAMIC, BODY_FORCE_CONTROLLED, BODY_KINEMATIC, ModelBuilder
from nscd.solver import SolverOptions, SolverPGS
from nscd.tuning import SolverTuning
from scenes import sphere_stack

R = 0.5e-3


def _packing(device, rng, n_side=5, servo_mass=0.0):
    """Dense FCC block of 4 n_side³ spheres (1 mm, radii ±1 %, 12 neighbours inside, about
    half of them overlapping) in six kinematic walls, paper material (μ 0.3, walls 0);
    servo_mass > 0 (kg): the top wall (the last body) is force-controlled along z instead."""
    a = 2.0 * np.sqrt(2.0) * R
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    ijk = np.stack(np.meshgrid(*(np.arange(n_side),) * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = ((ijk[:, None, :] + base[None]) * a).reshape(-1, 3) + R
    pts += rng.uniform(-0.01 * R, 0.01 * R, size=pts.shape)
    b = ModelBuilder()
    b.add_spheres(positions=pts, radii=rng.uniform(0.99 * R, 1.01 * R, size=len(pts)), density=79500.0)
    lo, hi = pts.min(0) - 0.999 * R, pts.max(0) + 0.999 * R  # walls touch the outer layer
    for axis in range(3):
        for side, point in ((1.0, lo), (-1.0, hi)):
            nrm = np.zeros(3)
            nrm[axis] = side
            servo = servo_mass > 0.0 and axis == 2 and side < 0.0
            b.add_wall(
                point=point,
                normal=nrm,
                flags=BODY_FORCE_CONTROLLED if servo else BODY_KINEMATIC,
                mass=servo_mass if servo else 0.0,
                dof_mask=(0.0, 0.0, 1.0) if servo else (0.0, 0.0, 0.0),
            )
    return b.finalize(device)


def _solve_once(model, method, *, state=None, dt=1.0e-5, record_residuals=False, **options):
    """One step from ``state`` (default: the model's) with ``method`` and the SolverOptions
    keywords ``options``; returns (solver, contacts, state after the step)."""
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = state or model.state()
    pipeline.collide(state, contacts, dt=dt)
    solver = SolverPGS(
        model,
        contact_capacity=pipeline.contact_capacity,
        options=SolverOptions(method=method, **options),
        record_residuals=record_residuals,
    )
    out = model.state()
    solver.step(state, out, contacts, dt)
    return solver, contacts, out


def _check_colouring(model, solver, contacts):
    """Assert the colouring invariants; return (colours, max dynamic degree, stats)."""
    c = contacts.numpy()
    n = c["count"]
    a, b = c["body_a"][:n], c["body_b"][:n]
    dyn = model.body_flags_np == BODY_DYNAMIC
    colour = solver.c_colour.numpy()[:n]
    stats = solver.colour_stats()
    cap = solver.options.contact_colours_max
    overflow = colour == cap - 1
    assert overflow.sum() == stats["overflow_contacts"]
    parallel = colour[~overflow]
    assert parallel.size == 0 or (parallel.min() >= 0 and parallel.max() == stats["parallel_colours"] - 1)
    for k in range(stats["parallel_colours"]):
        sel = colour == k
        bodies = np.concatenate([a[sel][dyn[a[sel]]], b[sel][dyn[b[sel]]]])
        assert np.unique(bodies).size == bodies.size, f"colour {k} has two contacts on one dynamic body"
    # bucketed: every contact exactly once, in its colour's range
    order = solver.sort_values.numpy()[:n]
    assert np.array_equal(np.sort(order), np.arange(n))
    begin, end = solver.colour_begin.numpy(), solver.colour_end.numpy()
    for k in np.unique(colour):
        assert np.all(colour[order[begin[k] : end[k]]] == k) and end[k] - begin[k] == (colour == k).sum()
    deg = np.bincount(np.concatenate([a[dyn[a]], b[dyn[b]]]), minlength=model.body_count)
    return stats["colours"], int(deg.max()), stats


def test_colouring_is_valid_and_close_to_the_degree(device, rng):
    """Dense FCC packing, 500 spheres, ~2,800 contacts (with ~300 wall contacts): the colouring
    is valid, the greedy bound colours ≤ 2Δ − 1 holds and, measured, colours ≤ Δ + 5 (Δ = 12:
    15–17 colours); no overflow; the same colouring twice (deterministic)."""
    model = _packing(device, rng)
    solver, contacts, _ = _solve_once(model, "contact_colored", iterations=5, tolerance=0.0)
    colours, degree, stats = _check_colouring(model, solver, contacts)
    c = contacts.numpy()
    walls = np.flatnonzero(model.body_flags_np != BODY_DYNAMIC)
    assert np.isin(c["body_b"][: c["count"]], walls).sum() > 200  # walls touch hundreds of contacts
    assert degree == 12
    assert stats["overflow_contacts"] == 0 and not stats["rounds_capped"]
    assert colours <= 2 * degree - 1 and colours <= degree + 5
    again, contacts2, _ = _solve_once(model, "contact_colored", iterations=5, tolerance=0.0)
    # the same colour for the same contact: by contact key, since on CUDA the narrow phase
    # appends contacts in no fixed order (the priorities hash the key, not the list position)
    n = int(c["count"])
    assert int(contacts2.numpy()["count"]) == n
    k1, k2 = solver.c_key.numpy()[:n], again.c_key.numpy()[:n]
    o1, o2 = np.argsort(k1, kind="stable"), np.argsort(k2, kind="stable")
    assert np.array_equal(k1[o1], k2[o2]) and np.unique(k1).size == n
    assert np.array_equal(solver.c_colour.numpy()[:n][o1], again.c_colour.numpy()[:n][o2])


def test_walls_add_no_conflicts(device):
    """Ten separate spheres between a kinematic floor and a force-controlled lid: each wall
    touches all ten spheres, each sphere two walls; only the spheres conflict: two colours
    (with the walls as conflicts it would take twenty)."""
    r = 0.005
    b = ModelBuilder(friction=[[0.3, 0.3], [0.3, 0.3]])
    b.add_spheres(positions=[[3 * r * i, 0.0, r] for i in range(10)], radii=r, density=2650.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    b.add_wall(point=(0, 0, 2 * r), normal=(0, 0, -1), flags=BODY_FORCE_CONTROLLED, mass=0.05, dof_mask=(0, 0, 1))
    model = b.finalize(device)
    solver, contacts, _ = _solve_once(model, "contact_colored", dt=1e-3)
    assert contacts.contact_count() == 20
    colours, degree, stats = _check_colouring(model, solver, contacts)
    assert degree == 2 and colours == 2


def _max_rel(x, y):
    return float(np.abs(x - y).max() / max(np.abs(y).max(), 1e-30))


@pytest.mark.parametrize(
    "options",
    [{}, {"contact_colours_max": 4}, {"contact_colour_rounds_max": 3}],
    ids=["default", "colour_cap_4", "rounds_cap_3"],
)
def test_converges_to_the_sequential_solution(device, rng, options):
    """A collapsing 4×4×4 stack (frictional, 20 steps of 1e-4 s with the sequential solver,
    speeds up to 2 cm/s, ~140 contacts) then one step from zero impulses solved to 1e-9 m/s
    by gauss_seidel and contact_colored: the velocities (unique: the CCP is strictly
    convex in them) agree to 1e-7 m/s (measured 5e-9), the net contact force on every body to
    1e-5 of the largest (measured 2e-7), in under 3× the sequential sweeps; with a cap
    of 4 colours (3 parallel, the rest in the sequential overflow colour) or 3 colouring
    rounds (the uncoloured rest overflows) the contacts are all still solved, the colouring
    still valid."""
    r = 0.001
    model, pts = sphere_stack(device, rng, r)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    pre = SolverPGS(model, contact_capacity=pipeline.contact_capacity, options=SolverOptions(iterations=200))
    for _ in range(20):
        pipeline.collide(state, contacts, dt=1e-4)
        pre.step(state, state, contacts, 1e-4)
    out = {}
    for method in ("gauss_seidel", "contact_colored"):
        opts = options if method == "contact_colored" else {}
        solver, contacts, after = _solve_once(
            model,
            method,
            state=state,
            dt=1e-4,
            iterations=20000,
            tolerance=1e-9,
            warm_start_factor=0.0,
            local_sweeps=0,
            record_residuals=True,
            **opts,
        )
        assert solver.residual_last() < 1e-9, method
        out[method] = (
            after.body_v.numpy(),
            after.body_w.numpy(),
            solver.body_contact_forces(contacts),
            solver.iterations(),
        )
        if method == "contact_colored":
            _, _, stats = _check_colouring(model, solver, contacts)
            if options:
                assert stats["overflow_contacts"] > 0
                assert stats["rounds_capped"] == ("contact_colour_rounds_max" in options)
            res = solver.residuals()
            assert res[-1] < 1e-3 * res[:10].max()
    v, w, f, its = out["gauss_seidel"]
    vm, wm, fm, itm = out["contact_colored"]
    assert np.abs(vm - v).max() < 1e-7 and np.abs(wm - w).max() * r < 1e-7
    assert np.abs(fm - f).max() < 1e-5 * np.abs(f).max()
    assert itm < 3 * its


def test_dense_packing_converges_per_sweep_like_gauss_seidel(device, rng):
    """Cold start on the dense packing (256 spheres, tolerance 0, 150 sweeps): the residual
    after 10, 50 and 150 sweeps is within 1.5× of the sequential Gauss–Seidel's (measured:
    within 2 %) and falls (to half the first sweep's at 150: PGS on a hyperstatic packing
    from zero impulses is slow either way)."""
    model = _packing(device, rng, n_side=4)
    res = {}
    for method in ("gauss_seidel", "contact_colored"):
        solver, _, _ = _solve_once(
            model, method, iterations=150, tolerance=0.0, record_residuals=True, warm_start_factor=0.0, local_sweeps=0
        )
        res[method] = solver.residuals()
    gs, cc = res["gauss_seidel"], res["contact_colored"]
    assert cc.size == gs.size == 150
    for k in (10, 50, 150):
        assert cc[k - 1] < 1.5 * gs[k - 1]
    assert cc[-1] < 0.6 * cc[0]


@pytest.mark.parametrize("colours_max", [64, 6])
def test_colour_tail_gives_the_same_steps(device, rng, colours_max):
    """SolverTuning.contact_colour_tail_max: the last tiny colours swept by one thread in
    order with the overflow colour give the steps of one launch per colour (no two contacts of
    a colour share a dynamic body), in lockstep as above: off (0), the default (4) and 200
    (most colours sequential), with all 64 colours and with a cap of 6 (an overflow colour
    besides the tail)."""
    stats = _lockstep_variants(
        device,
        rng,
        {"off": {"contact_colour_tail_max": 0}, "default": {}, "long": {"contact_colour_tail_max": 200}},
        colours_max=colours_max,
    )
    assert stats["off"]["tail_colours"] == 0 and stats["off"]["tail_contacts"] == 0
    assert stats["default"]["tail_contacts"] <= 4
    if colours_max == 64:  # the greedy colouring ends in colours of a few contacts
        assert stats["default"]["tail_colours"] >= 1
    assert stats["long"]["tail_colours"] >= 2 and 4 < stats["long"]["tail_contacts"] <= 200
    tails = ("tail_colours", "tail_contacts")
    same = [{k: v for k, v in st.items() if k not in tails} for st in stats.values()]
    assert same[0] == same[1] == same[2]
    assert (stats["off"]["overflow_contacts"] > 0) == (colours_max == 6)


def _lockstep_variants(device, rng, variants: dict, *, colours_max: int) -> dict:
    """contact_colored solvers with the tunings ``variants`` (name → SolverTuning keywords) in
    lockstep over 4 warm-started steps of the dense packing (108 spheres, μ 0.3, ~500
    contacts) under gravity with a force-controlled top wall pushed down with 5 N: every step
    from the same state and contacts, each solver with its own warm-start history. CPU: the
    same impulses, forces, velocities, poses, residual histories and sweep counts bit for bit
    (tolerance 6e-3 m/s: some steps stop at 20–25 sweeps, some run all 40). cuda: the atomic
    adds onto the wall within a colour come in any order, so the same to float rounding.
    Returns each variant's last colour_stats."""
    model = _packing(device, rng, n_side=3, servo_mass=0.05)
    servo = model.body_count - 1
    assert model.body_flags_np[servo] == BODY_FORCE_CONTROLLED
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    f = np.zeros((model.body_count, 3), np.float32)
    f[servo] = [0.0, 0.0, -5.0]
    state.body_f.assign(f)
    options = SolverOptions(method="contact_colored", contact_colours_max=colours_max, iterations=40, tolerance=6e-3)
    solvers = {
        p: SolverPGS(
            model,
            contact_capacity=pipeline.contact_capacity,
            options=options,
            tuning=SolverTuning(residual_check_every=5, **kw),
            record_residuals=True,
        )
        for p, kw in variants.items()
    }
    outs = {p: model.state() for p in variants}
    exact = not wp.get_device(device).is_cuda
    dt = 1.0e-5
    first = next(iter(variants))
    for step in range(4):
        pipeline.collide(state, contacts, dt=dt, check=False)
        got = {}
        for p in variants:  # the solvers take turns on the same contacts (prepare rewrites the impulses)
            solvers[p].step(state, outs[p], contacts, dt)
            c = contacts.numpy()
            got[p] = {
                "impulse": c["impulse"],
                "force": c["force"],
                "v": outs[p].body_v.numpy(),
                "w": outs[p].body_w.numpy(),
                "q": outs[p].body_q.numpy(),
                "res": solvers[p].residuals(),
                "its": solvers[p].iterations(),
            }
        a = got[first]
        assert np.abs(a["impulse"][:, 0]).max() > 0.0 and a["its"] >= 5
        for p in variants:
            b = got[p]
            if exact:
                for name in ("impulse", "force", "v", "w", "q", "res"):
                    assert np.array_equal(a[name], b[name]), (step, p, name)
                assert a["its"] == b["its"], (step, p)
            else:
                for name in ("impulse", "force", "v", "w"):
                    assert np.allclose(a[name], b[name], rtol=0.0, atol=1e-4 * np.abs(a[name]).max() + 1e-30), (
                        step,
                        p,
                        name,
                    )
                n = min(a["res"].size, b["res"].size)
                assert np.allclose(a["res"][:n], b["res"][:n], rtol=1e-3, atol=1e-9) and abs(a["its"] - b["its"]) <= 5
        state.copy_from(outs[first])
    assert np.abs(state.body_v.numpy()[servo]).max() > 0.0  # the wall moved
    return {p: solvers[p].colour_stats() for p in variants}


def test_contact_colour_options_are_validated():
    with pytest.raises(ConfigError, match="solver.contact_colours_max"):
        SolverOptions(contact_colours_max=65)
    with pytest.raises(ConfigError, match="solver.contact_colours_max"):
        SolverOptions(contact_colours_max=1)
    with pytest.raises(ConfigError, match="solver.contact_colour_rounds_max"):
        SolverOptions(contact_colour_rounds_max=0)
    assert SolverOptions(method="contact_colored").method == "contact_colored"
    assert SolverTuning().contact_colour_tail_max == 4
    with pytest.raises(ConfigError, match="tuning.contact_colour_tail_max"):
        SolverTuning(contact_colour_tail_max=-1)
