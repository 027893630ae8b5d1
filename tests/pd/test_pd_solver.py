"""ADR solver, loads and fragment labelling on small models."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp

from geometry.mesh import sphere_mesh
from pd.fragments import component_summary, find_fragments, fragment_labels
from pd.loads import PlatenLoad, PointForceLoad
from pd.model import HORIZON_RATIO, Material, ModelBuilder
from pd.solver import ADROptions, SolverADR
from pd.state import State
from pd.tuning import ADRTuning

_TUNING_FIELDS = {f.name for f in dataclasses.fields(ADRTuning)}


def _adr(**kw) -> dict:
    """SolverADR's ``options`` (ADROptions) and ``tuning`` (ADRTuning) of the keywords ``kw``,
    each keyword to the class that has the field."""
    return {
        "options": ADROptions(**{k: v for k, v in kw.items() if k not in _TUNING_FIELDS}),
        "tuning": ADRTuning(**{k: v for k, v in kw.items() if k in _TUNING_FIELDS}),
    }


def _sphere_model(device, n_grains=1, ratio=0.15, d=1.7e-3):
    h = ratio * d
    b = ModelBuilder()
    for _ in range(n_grains):
        b.add_grain(mesh=sphere_mesh(d), spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    return b.finalize(device)


def test_platen_elastic_step_converges_and_batch_matches_single(device):
    single = _sphere_model(device, 1)
    batch = _sphere_model(device, 3)
    forces = []
    for model in (single, batch):
        state = State(model)
        solver = SolverADR(model, ADROptions(tolerance=1e-4, max_iterations=3000))
        solver.allow_breaking = False
        platen = PlatenLoad(model)
        platen.begin_step(1e-4 * platen.initial_height)
        solver.allow_breaking = False
        res = solver.solve_load_step(state, platen)
        assert np.all(res.converged)
        assert np.all(np.isfinite(state.u.numpy()))
        # equilibrium: the two platen reactions agree
        np.testing.assert_allclose(res.top_force, res.bottom_force, rtol=2e-3)
        forces.append(res.platen_force)
    # each grain of a batch is its own problem: same answer as alone
    np.testing.assert_allclose(forces[1], forces[0][0], rtol=1e-4)


def test_point_forces_balanced_pull_converges(device):
    h = 1e-4
    g = (np.arange(6) - 2.5) * h
    x = np.stack(np.meshgrid(g, g, (np.arange(12) - 5.5) * h, indexing="ij"), axis=-1).reshape(-1, 3)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    model = b.finalize(device)
    load = PointForceLoad(model)
    f = 2.0  # N on each end, pulling apart
    top, bot = (0.0, 0.0, x[:, 2].max()), (0.0, 0.0, x[:, 2].min())
    load.set_contact_forces(0, [top, bot], [(0.0, 0.0, f), (0.0, 0.0, -f)], points_per_contact=9)
    dens = load.host_density
    np.testing.assert_allclose((dens * model.host_point_volume[:, None]).sum(axis=0), 0.0, atol=1e-9)
    load.begin_step(0.0, 1.0)
    state = State(model)
    solver = SolverADR(model, ADROptions(tolerance=1e-4, max_iterations=5000))
    solver.allow_breaking = False
    solver.options.breaking = "equilibrium"  # relax without breaking, then no bond exceeds s_c
    res = solver.solve_load_step(state, forces=load)
    assert res.converged[0]
    assert res.broken_bonds[0] == 0
    u = state.u.numpy()
    # the bar stretches: ends move apart, symmetric about the mid plane
    assert u[x[:, 2] > 0, 2].mean() > 0 > u[x[:, 2] < 0, 2].mean()
    assert u[x[:, 2] > 0, 2].mean() == pytest.approx(-u[x[:, 2] < 0, 2].mean(), rel=1e-3)
    # rough magnitude: end displacement ≈ F L / (2 E A) (within a factor 2: surface layer is soft)
    expect = f * 12 * h / (2 * 100e9 * (6 * h) ** 2)
    assert 0.5 * expect < u[:, 2].max() < 2.5 * expect


def test_fragment_labels_cut_plane(device):
    h = 1e-4
    g = (np.arange(8) - 3.5) * h
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=2.015 * h, material=Material())
    b.add_grain(x + 1.0, spacing=h, horizon=2.015 * h, material=Material())
    model = b.finalize(device)
    state = State(model)
    # break every bond of grain 0 crossing x = 0 and isolate one point of grain 1
    src, nbr, _slot = model.bond_list()
    xs = model.host_point_x
    intact = np.ones(model.bond_count, dtype=np.uint8)
    cut = (model.host_point_grain[src] == 0) & (np.sign(xs[src, 0]) != np.sign(xs[nbr, 0]))
    lone = model.grain_slice(1).start
    intact[cut | (src == lone) | (nbr == lone)] = 0
    state.set_bond_intact_list(intact)
    labels = fragment_labels(model, state)
    frags = find_fragments(model, state, fines_fraction=0.03)
    assert frags[0].n_fragments == 2 and frags[0].fines_count == 0
    np.testing.assert_allclose(frags[0].fragment_volumes, 256 * h**3, rtol=1e-12)
    assert frags[1].n_fragments == 1 and frags[1].fines_count == 1
    assert frags[1].fines_volume == pytest.approx(h**3, rel=1e-12)
    for fr in frags:
        assert fr.fragment_volumes.sum() + fr.fines_volume == pytest.approx(fr.grain_volume, rel=1e-12)
    assert len(np.unique(labels)) == 2 + 2
    # the device summary of the PD batch loop: same decisions, only for the grains asked for
    summary = component_summary(model, state, [0, 1], fines_fraction=0.03)
    assert list(summary.major_count) == [2, 1] and list(summary.minor_points) == [0, 1]
    assert summary.sweeps >= 2  # one that lowers labels, the last one finds nothing to change
    masks = summary.major_masks([1])
    assert masks[1].sum() == 511 and not masks[1][0]  # the lone point is grain 1's first
    only1 = component_summary(model, state, [1], fines_fraction=0.03)
    assert list(only1.major_count) == [0, 1] and list(only1.minor_points) == [0, 1]
    # the lone point is major at f = 1/512 (a component of f · n points is major), not just above
    assert list(component_summary(model, state, [1], fines_fraction=1 / 512).major_count) == [0, 2]
    assert list(component_summary(model, state, [1], fines_fraction=1.01 / 512).major_count) == [0, 1]
    # comminuted points (damage ≥ crushed_damage < 1) link to nothing: two middle planes of grain 1
    # (wider than the horizon) so crushed cut it in two; crushed_damage = 1 reads no damage
    dmg = np.zeros(model.point_count, dtype=np.float32)
    sl = model.grain_slice(1)
    mid = np.abs(xs[sl, 0] - 1.0) < 1.01 * h
    assert mid.sum() == 128
    dmg[sl.start + np.flatnonzero(mid)] = 0.6
    state.damage.assign(dmg)
    crushed = find_fragments(model, state, fines_fraction=0.03, crushed_damage=0.5)[1]
    # the two pieces are the 191 + 192 points on either side; each comminuted point then joins
    # the piece it holds the most intact bonds to (here all of its bonds are intact): nothing
    # but the lone point is left as fines, and the volume balance is exact
    assert crushed.n_fragments == 2 and crushed.fines_count == 1
    assert crushed.fragment_volumes.sum() == pytest.approx(511 * h**3, rel=1e-12)
    assert np.all(crushed.fragment_volumes >= 191 * h**3 + 0.4 * 128 * h**3)  # both sides took crack-band points
    assert crushed.fragment_volumes.sum() + crushed.fines_volume == pytest.approx(crushed.grain_volume, rel=1e-12)
    assert find_fragments(model, state, fines_fraction=0.03)[1].n_fragments == 1
    assert list(component_summary(model, state, [1], fines_fraction=0.03, crushed_damage=0.5).major_count) == [0, 2]


def test_compliant_platen_is_softer_and_balanced(device):
    model = _sphere_model(device, 1)
    out = []
    for k in (0.0, 1e-2 * 100e9 * 0.15 * 1.7e-3):  # rigid, then k_p = E h / 100
        state = State(model)
        solver = SolverADR(model, ADROptions(tolerance=1e-4, max_iterations=4000))
        platen = PlatenLoad(model, stiffness=k)
        platen.begin_step(2e-4 * platen.initial_height)
        res = solver.solve_load_step(state, platen)
        assert res.converged[0] and res.broken_bonds[0] == 0
        np.testing.assert_allclose(res.top_force, res.bottom_force, rtol=2e-3)
        out.append(res.platen_force[0])
    assert 0 < out[1] < out[0]


def _platen_setup(model, options, lattice_only, fast_math, closure):
    """Solver of ``options`` (an ADROptions or :func:`_adr`'s dict; kernel choice forced by
    ``lattice_only`` / ``fast_math`` when not None), a fresh state and platens closing by
    ``closure`` of the grain height in the first load step."""
    solver = SolverADR(model, **options) if isinstance(options, dict) else SolverADR(model, options)
    if lattice_only is not None:
        solver._lattice_only = lattice_only
    if fast_math is not None:
        solver._fast_math = fast_math
    state = State(model)
    platen = PlatenLoad(model)
    platen.begin_step(closure * platen.initial_height)
    return solver, state, platen


def _platen_iterates(model, options, iterations, lattice_only=None, fast_math=None, closure=0.06, breaking=True):
    """u, bond flags, θ and f after ``iterations`` ADR steps of a platen closure (default 6 %,
    bonds break) ramped over 50 iterations; ``lattice_only`` and ``fast_math`` force the
    solver's kernel choice; ``breaking`` = False: no bond breaks."""
    solver, state, platen = _platen_setup(model, options, lattice_only, fast_math, closure)
    solver.allow_breaking = breaking
    for it in range(iterations):
        solver.step(state, state, platen, ramp=min(1.0, it / 50))
    return {k: getattr(state, k).numpy() for k in ("u", "bond_intact", "dilatation", "force")}


def _platen_equilibrium(model, options, lattice_only=None, fast_math=None):
    """Dilatation θ and top-platen reaction at ADR equilibrium (tolerance 1e-6) under a 0.02 %
    platen closure that breaks no bond (not u: between frictionless platens a grain's lateral
    rigid motion is free, and rounding picks it)."""
    solver, state, platen = _platen_setup(model, options, lattice_only, fast_math, 2e-4)
    res = solver.solve_load_step(state, platen)
    assert res.converged[res.external > 0].all() and res.broken_bonds.sum() == 0  # a grain off the platen: u = 0
    return state.dilatation.numpy(), res.top_force


def _assert_variants_agree(model, device, run, variants, equilibrium=None):
    """Kernel variants that only reorder work give the same iterates: ``run(variant)`` →
    iterates. CPU: bit for bit, bonds breaking (> 100 of them). CUDA: the per-grain damping sums
    are float atomics in any order (and fast math rounds each build its own way), so runs differ
    by rounding; a bond at its threshold may break an iteration earlier or later in one of them,
    and ADR's damping estimate c = 2 sqrt(uK̃u/uu) (a quotient of velocity differences) carries
    rounding into the trajectory (0.7 % of max |u| after 120 iterations, seen on an H100). There
    the broken-bond counts agree to 2 % and ``equilibrium(variant)`` (θ and the platen force of a
    converged elastic load step) to 1e-4 of max |θ| and 1e-4 relative."""
    results = [run(v) for v in variants]
    empty = int((model.bond_neighbor.numpy() < 0).sum())
    broken = [int((r["bond_intact"] == 0).sum()) - empty for r in results]
    assert broken[0] > 100  # the comparison covers breaking
    if device != "cpu":
        assert max(abs(n - broken[0]) for n in broken) <= 0.02 * broken[0], broken
        eq = [equilibrium(v) for v in variants]
        for theta, force in eq[1:]:
            np.testing.assert_allclose(theta, eq[0][0], rtol=0, atol=1e-4 * np.abs(eq[0][0]).max())
            np.testing.assert_allclose(force, eq[0][1], rtol=1e-4)
        return
    for r in results[1:]:
        for k, ref in results[0].items():
            np.testing.assert_array_equal(r[k], ref, err_msg=k)


def test_lattice_only_kernels_give_the_same_iterates(device):
    """A model of lattice grains only gets bond kernels without the unstructured-grain path
    (and a dilatation kernel without the strength scatter when it is 0): the same iterates bit
    for bit on the CPU as the general kernels, with and without scatter (CUDA: as
    :func:`_assert_variants_agree`)."""
    d = 1.7e-3
    h = 0.2 * d
    b = ModelBuilder()
    b.add_grain(mesh=sphere_mesh(d), spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    b.add_grain(mesh=sphere_mesh(0.8 * d), spacing=0.8 * h, horizon=HORIZON_RATIO * 0.8 * h, material=Material())
    model = b.finalize(device)
    for scatter in (0.0, 0.1):
        assert SolverADR(model, ADROptions(strength_scatter=scatter))._lattice_only  # every grain on the lattice
        # lattice-only kernels against the general ones (forced) on the same model
        _assert_variants_agree(
            model,
            device,
            lambda flag: _platen_iterates(model, ADROptions(strength_scatter=scatter), 80, lattice_only=flag),
            (True, False),
            lambda flag: _platen_equilibrium(model, ADROptions(tolerance=1e-6, max_iterations=5000), lattice_only=flag),
        )


def test_fast_math_bond_kernels(device):
    """ADROptions.fast_math: CUDA bond kernels built with fast math. The CPU solver ignores the
    option (the exact kernels, bit for bit); the fast-math build itself (forced, on any device)
    gives the elastic iterates of the exact one to 1e-4 relative (1 % closure, breaking off)."""
    d = 1.7e-3
    h = 0.2 * d
    b = ModelBuilder()
    b.add_grain(mesh=sphere_mesh(d), spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    model = b.finalize(device)
    solver = SolverADR(model, ADROptions(fast_math=True))
    assert solver._fast_math == wp.get_device(device).is_cuda
    kw = {"closure": 0.01, "breaking": False}
    exact = _platen_iterates(model, ADROptions(), 80, fast_math=False, **kw)
    fast = _platen_iterates(model, ADROptions(fast_math=True), 80, fast_math=True, **kw)
    assert np.abs(exact["u"]).max() > 0.0
    for k in ("u", "dilatation", "force"):
        np.testing.assert_allclose(fast[k], exact[k], rtol=1e-4, atol=1e-4 * np.abs(exact[k]).max(), err_msg=k)
    if device == "cpu":
        ignored = _platen_iterates(model, ADROptions(fast_math=True), 80, **kw)
        for k, ref in exact.items():
            np.testing.assert_array_equal(ignored[k], ref, err_msg=k)
    with pytest.raises(ValueError, match="fast_math"):
        ADROptions(fast_math="yes")


def test_state_zero_motion_touches_only_the_listed_points(device):
    """State.zero_motion zeroes u and v of the listed points on the device and nothing else."""
    model = _sphere_model(device, 2, ratio=0.3)
    state = State(model)
    rng = np.random.default_rng(3)
    u0 = rng.normal(size=(model.point_count, 3)).astype(np.float32)
    v0 = rng.normal(size=(model.point_count, 3)).astype(np.float32)
    state.u.assign(u0)
    state.v.assign(v0)
    idx = rng.choice(model.point_count, size=model.point_count // 3, replace=False)
    state.zero_motion(idx)
    state.zero_motion([])  # nothing to do
    u, v = state.u.numpy(), state.v.numpy()
    keep = np.ones(model.point_count, dtype=bool)
    keep[idx] = False
    assert np.all(u[idx] == 0.0) and np.all(v[idx] == 0.0)
    np.testing.assert_array_equal(u[keep], u0[keep])
    np.testing.assert_array_equal(v[keep], v0[keep])


def test_no_fail_points_keep_their_bonds(device):
    """SolverADR.set_no_fail_points: a bond with an end in a no-fail zone never breaks. Three
    grains under the same 6 % platen closure that breaks > 100 bonds in each: grain 0 free,
    grain 1 held where z > 0 (its broken bonds all lie in z ≤ 0), grain 2 held everywhere
    (none breaks); the dilatation kernel reads the far end's flag only in grains with held
    points (SolverADR.grain_no_fail)."""
    model = _sphere_model(device, n_grains=3, ratio=0.2)
    solver, state, platen = _platen_setup(model, ADROptions(), None, None, 0.06)
    x = model.point_x.numpy()
    grain = model.point_grain.numpy()
    held = ((grain == 1) & (x[:, 2] > 0.0)) | (grain == 2)
    solver.set_no_fail_points(held)
    assert list(solver.grain_no_fail.numpy()) == [0, 1, 1]
    for it in range(120):
        solver.step(state, state, platen, ramp=min(1.0, it / 50))
    intact = state.bond_intact.numpy()
    nb = model.bond_neighbor.numpy()
    stride, pstride = model.bond_slot_stride, model.bond_point_stride
    broken = np.zeros(3, dtype=int)
    for k in range(model.bond_slot_count):
        b = k * stride + np.arange(model.point_count) * pstride
        j = nb[b]
        cut = (j >= 0) & (intact[b] == 0)
        i = np.flatnonzero(cut)
        assert not held[i].any() and not held[j[cut]].any()  # no broken bond touches a held point
        np.add.at(broken, grain[i], 1)
    assert broken[0] > 100 and broken[1] > 0 and broken[2] == 0, broken


def _loaded_solve(model, options, no_fail=None):
    """A 6 % platen closure solved as a load step (ramped, bonds breaking): u, θ, damage, intact
    flags, platen reactions, broken bonds and iterations per grain, then the forces of a second
    state stepped from the first (state_in ≠ state_out) and of :meth:`SolverADR.compute_forces`."""
    solver, state, platen = _platen_setup(model, options, None, None, 0.06)
    if no_fail is not None:
        solver.set_no_fail_points(no_fail)
    res = solver.solve_load_step(state, platen)
    out = {
        k: getattr(state, k).numpy().copy() for k in ("u", "dilatation", "damage", "bond_intact", "bond_intact_bits")
    }  # CPU: views
    out.update(
        top_force=res.top_force, bottom_force=res.bottom_force, broken_bonds=res.broken_bonds, iterations=res.iterations
    )
    other = State(model)
    for _ in range(3):
        solver.step(state, other, platen)
        solver.step(other, state, platen)
    out.update(stepped_u=state.u.numpy().copy(), stepped_force=state.force.numpy().copy(), other_u=other.u.numpy())
    solver.compute_forces(state)
    out.update(computed_dilatation=state.dilatation.numpy(), computed_force=state.force.numpy())
    return out


def _variant_models(device, slot_major=None):
    """(mixed, held, lattice) for the kernel-variant tests: a lattice sphere plus an unstructured
    grain with a no-fail cap ``held`` on the sphere's top (general kernels), and two lattice
    spheres (lattice-only kernels); both break > 100 bonds under the 6 % platen closure
    (``slot_major``: the slot layout, default the device's)."""
    d = 1.7e-3
    h = 0.2 * d
    b = ModelBuilder()
    b.add_grain(mesh=sphere_mesh(d), spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    x = np.random.default_rng(1).uniform(-0.5e-3, 0.5e-3, (300, 3))
    b.add_grain(x, spacing=1.5e-4, horizon=HORIZON_RATIO * 1.5e-4, material=Material())
    mixed = b.finalize(device, slot_major=slot_major)
    held = (mixed.point_grain.numpy() == 0) & (mixed.point_x.numpy()[:, 2] > 0.5 * d - 2 * h)
    b = ModelBuilder()
    b.add_grain(mesh=sphere_mesh(d), spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    b.add_grain(mesh=sphere_mesh(0.8 * d), spacing=0.8 * h, horizon=HORIZON_RATIO * 0.8 * h, material=Material())
    return mixed, held, b.finalize(device, slot_major=slot_major)


def test_packed_loads_give_the_same_results(device):
    """ADRTuning.packed_loads: the bond kernels gather neighbour state as vec4 (one 128-bit load
    on CUDA) and read the lattice slot table as one vec4; the same floats reach the same
    arithmetic, so a loaded solve with bonds breaking gives the unpacked u, θ, damage, intact
    flags and platen forces bit for bit on the CPU (CUDA: as :func:`_assert_variants_agree`):
    general kernels (a lattice and an unstructured grain, scattered strengths, a no-fail zone,
    bonds breaking every iteration) and lattice-only kernels (the packed slot table; breaking
    at equilibrium, so :meth:`SolverADR.break_bonds` packs u outside the recorded launches)."""
    mixed, held, lattice = _variant_models(device)
    kw = {"max_iterations": 150, "check_interval": 25}
    _assert_variants_agree(
        mixed,
        device,
        lambda flag: _loaded_solve(mixed, _adr(strength_scatter=0.1, packed_loads=flag, **kw), no_fail=held),
        (False, True),
        lambda flag: _platen_equilibrium(mixed, _adr(packed_loads=flag, tolerance=1e-6, max_iterations=5000)),
    )
    assert SolverADR(lattice, tuning=ADRTuning(packed_loads=True))._lattice_only
    _assert_variants_agree(
        lattice,
        device,
        lambda flag: _loaded_solve(lattice, _adr(packed_loads=flag, breaking="equilibrium", max_break_rounds=3, **kw)),
        (False, True),
        lambda flag: _platen_equilibrium(lattice, _adr(packed_loads=flag, tolerance=1e-6, max_iterations=5000)),
    )
    assert ADRTuning().packed_loads and ADRTuning.for_device(device).packed_loads  # default on
    with pytest.raises(ValueError, match="packed_loads"):
        ADRTuning(packed_loads=1)


def test_packed_u_follows_every_write_of_u(device):
    """The ADR update packs u4 = (u⁺, 0) for the next packed dilatation launch, and the solver
    repacks only when u changed otherwise (State.u_version, pd.solver.SolverADR._ensure_u4).
    Iterates of packed and unpacked solvers stay bit for bit equal on the CPU (CUDA: to 1e-6)
    across every way u changes between steps: State.zero_motion / zero_motion_where / copy_from,
    a direct u.assign with State.note_u_written, out-of-place steps ping-ponging two states, a
    second state stepped by the same solver, and grains switched off and on."""
    model = _sphere_model(device, 3, ratio=0.2)
    n = model.point_count
    rng = np.random.default_rng(7)
    some = rng.choice(n, size=n // 5, replace=False)
    mask = wp.array((rng.random(n) < 0.1).astype(np.uint8), dtype=wp.uint8, device=model.device)
    kick = (1e-7 * rng.normal(size=(n, 3))).astype(np.float32)

    def run(packed):
        solver, a, platen = _platen_setup(model, _adr(packed_loads=packed), None, None, 0.02)
        b, c = State(model), State(model)
        solver.allow_breaking = False
        out = []

        def steps(k, s_in, s_out):
            for _ in range(k):
                solver.step(s_in, s_out, platen, ramp=0.5)

        steps(5, a, a)
        a.zero_motion(some)
        steps(3, a, a)
        a.zero_motion_where(mask)
        steps(3, a, a)
        a.u.assign(a.u.numpy() + kick)
        a.note_u_written()
        steps(3, a, a)
        for _ in range(2):  # out of place: a -> b -> a
            steps(1, a, b)
            steps(1, b, a)
        c.copy_from(a)
        steps(2, c, c)  # another state through the same solver
        c.zero_motion(some[:10])
        steps(1, c, b)  # out of place from a state whose u changed since its last step
        steps(1, b, c)
        steps(2, a, a)
        active = np.array([1, 0, 1], dtype=np.int32)
        solver.grain_active.assign(active)
        steps(3, a, a)
        solver.grain_active.assign(np.ones(3, dtype=np.int32))
        steps(3, a, a)
        for s in (a, c):
            out += [s.u.numpy(), s.dilatation.numpy(), s.force.numpy()]
        return out

    ref, got = run(False), run(True)
    for r, g in zip(ref, got):
        assert np.all(np.isfinite(g))
        if device == "cpu":
            np.testing.assert_array_equal(g, r)
        else:
            # float atomics (damping sums) part the iterates by rounding; a stale u4 is off by
            # the whole change of u (a zeroed or kicked point)
            np.testing.assert_allclose(g, r, rtol=0.0, atol=2e-2 * float(np.abs(r).max()))


def _loads(modes) -> dict:
    """ADRTuning slot-load fields of ``modes``: one mode for both kernels or (dilatation, force)."""
    d, f = (modes, modes) if isinstance(modes, str) else modes
    return {"dilatation_slot_loads": d, "force_slot_loads": f}


def test_prefetched_slots_give_the_same_results(device):
    """Slot loads "prefetch" (ADRTuning.dilatation_slot_loads / force_slot_loads): the bond
    kernels load slot k + 1's neighbour index and intact flag during slot k (software
    pipelining); same loads, same arithmetic, so the same iterates as "plain", bit for bit on the
    CPU (CUDA: as :func:`_assert_variants_agree`), with bonds breaking every iteration (a slot's
    flag is written after the next one was prefetched), a no-fail zone and scattered strengths,
    packed and unpacked, and with each kernel prefetching alone."""
    mixed, held, lattice = _variant_models(device)
    kw = {"max_iterations": 150, "check_interval": 25}
    modes = ("plain", "prefetch", ("prefetch", "plain"), ("plain", "prefetch"))
    for packed in (False, True):
        _assert_variants_agree(
            mixed,
            device,
            lambda m: _loaded_solve(
                mixed, _adr(strength_scatter=0.1, packed_loads=packed, **_loads(m), **kw), no_fail=held
            ),
            modes,
            lambda m: _platen_equilibrium(
                mixed, _adr(packed_loads=packed, **_loads(m), tolerance=1e-6, max_iterations=5000)
            ),
        )
    _assert_variants_agree(
        lattice,
        device,
        lambda m: _loaded_solve(lattice, _adr(**_loads(m), breaking="equilibrium", max_break_rounds=3, **kw)),
        ("plain", "prefetch"),
        lambda m: _platen_equilibrium(lattice, _adr(**_loads(m), tolerance=1e-6, max_iterations=5000)),
    )
    with pytest.raises(ValueError, match="dilatation_slot_loads"):
        ADRTuning(dilatation_slot_loads="fetch")


def _host_intact_bits(model, flags):
    """State.bond_intact_bits computed on the host from the flags ``flags`` (slot array order)."""
    words, slot_stride, point_stride = model.slot_word_layout(32)
    n, S = model.point_count, model.bond_slot_count
    grid = np.zeros((32 * words, n), dtype=np.uint64)
    grid[:S] = flags[model.slot_index(np.arange(S)[:, None], np.arange(n)[None, :])] != 0
    bits = (grid.reshape(words, 32, n) << np.arange(32, dtype=np.uint64)[None, :, None]).sum(axis=1)
    out = np.zeros(words * n, dtype=np.uint32)
    out[np.arange(words)[:, None] * slot_stride + np.arange(n)[None, :] * point_stride] = bits
    return out


def test_compact_slots_give_the_same_results(device):
    """Slot loads "compact_prefetch" (ADRTuning.dilatation_slot_loads / force_slot_loads; also
    mixed with "prefetch", CUDA's "auto" pair, and with "plain"): the bond kernels take a slot's
    neighbour from 16-bit deltas j − i (four to a 64-bit word) and its intact flag from
    State.bond_intact_bits (32 to a word): the same neighbours and flags, so the same u, θ,
    damage, intact flags and bits, platen forces and broken bonds bit for bit on the CPU (CUDA: as
    :func:`_assert_variants_agree`). General kernels (a lattice grain and an unstructured one,
    scattered strengths, a no-fail zone, bonds breaking every iteration, out-of-place steps),
    packed and not; lattice-only kernels breaking at equilibrium (SolverADR.break_bonds, then
    relaxation: the compact kernels must see those bonds broken); on the CPU also in the
    slot-major (CUDA) layout. Every run's intact bits match its flags."""
    kw = {"max_iterations": 150, "check_interval": 25}
    modes = (
        "plain",
        "compact_prefetch",
        ("prefetch", "compact_prefetch"),
        ("compact_prefetch", "plain"),
        ("compact_prefetch", "prefetch"),
    )
    layouts = (None, True) if device == "cpu" else (None,)
    for slot_major in layouts:
        mixed, held, lattice = _variant_models(device, slot_major)
        checked = []

        def run(model, **options):
            out = _loaded_solve(model, _adr(**options, **kw), no_fail=held if model is mixed else None)
            np.testing.assert_array_equal(out["bond_intact_bits"], _host_intact_bits(model, out["bond_intact"]))
            checked.append(options)
            return out

        for packed in (False, True) if slot_major is None else (True,):
            _assert_variants_agree(
                mixed,
                device,
                lambda m: run(mixed, strength_scatter=0.1, packed_loads=packed, **_loads(m)),
                modes,
                lambda m: _platen_equilibrium(
                    mixed, _adr(packed_loads=packed, **_loads(m), tolerance=1e-6, max_iterations=5000)
                ),
            )
        assert SolverADR(lattice, tuning=ADRTuning(**_loads("compact_prefetch")))._lattice_only
        _assert_variants_agree(
            lattice,
            device,
            lambda m: run(lattice, **_loads(m), breaking="equilibrium", max_break_rounds=3),
            modes,
            lambda m: _platen_equilibrium(lattice, _adr(**_loads(m), tolerance=1e-6, max_iterations=5000)),
        )
        assert len(checked) >= 4


def test_intact_bits_follow_every_writer(device):
    """State.bond_intact_bits is never stale: after State init, set_bond_intact_list, copy_from,
    reset, the solver's in-kernel breaking (compact or not), out-of-place steps and
    SolverADR.break_bonds, the bits equal the flags (bit k % 32 of word k // 32)."""
    model = _variant_models(device)[2]

    def check(state):
        np.testing.assert_array_equal(
            state.bond_intact_bits.numpy(), _host_intact_bits(model, state.bond_intact.numpy())
        )

    state = State(model)
    check(state)
    flags = (np.random.default_rng(5).uniform(size=model.bond_count) > 0.3).astype(np.uint8)
    state.set_bond_intact_list(flags)
    check(state)
    other = State(model)
    other.copy_from(state)
    check(other)
    np.testing.assert_array_equal(other.bond_intact_list(), flags)
    other.reset()
    check(other)
    assert other.bond_intact.numpy().sum() == model.bond_count
    for modes in ("plain", ("prefetch", "compact_prefetch"), "compact_prefetch"):
        solver, state, platen = _platen_setup(model, _adr(**_loads(modes)), None, None, 0.06)
        for it in range(60):
            solver.step(state, state, platen, ramp=min(1.0, it / 50))
        check(state)
        assert (state.bond_intact.numpy() == 0).sum() > (model.bond_neighbor.numpy() < 0).sum() + 50  # bonds broke
        out = State(model)
        solver.step(state, out, platen)
        check(out)
        solver.allow_breaking = False
        platen.begin_step(0.03 * platen.initial_height)
        for it in range(30):
            solver.step(out, out, platen, ramp=min(1.0, it / 20))
        assert solver.break_bonds(out).sum() > 0
        check(out)


def test_compact_slots_delta_words_and_range(device):
    """The compact-slot delta words hold d = j − i of slots 4w … 4w + 3 in their 16-bit fields
    (little-endian: field q is the q-th int16; 0 = empty slot), laid out like the slots; a bond
    spanning |j − i| > 32767 (points of a grain numbered far apart) is refused at solver init
    with a ValueError naming the slot-load options."""
    model = _variant_models(device)[0]
    solver = SolverADR(model, tuning=ADRTuning(**_loads(("plain", "compact_prefetch"))))
    words, slot_stride, point_stride = model.slot_word_layout(4)
    n, S = model.point_count, model.bond_slot_count
    fields = solver.bond_delta.numpy().view(np.int16).reshape(-1, 4)  # (word index, q)
    k = np.arange(S)[:, None]
    i = np.arange(n)[None, :]
    got = fields[(k // 4) * slot_stride + i * point_stride, k % 4]
    j = model.host_bond_neighbor_slots
    np.testing.assert_array_equal(got, np.where(j >= 0, j - i, 0))
    assert got.min() < 0 < got.max()  # both signs
    assert SolverADR(model, tuning=ADRTuning(**_loads("prefetch"))).bond_delta is None  # built only for compact slots
    # a line of 40,000 points whose second point is numbered last: point 0 bonds to point 39,999
    h = 1.0e-4
    x = np.zeros((40_000, 3))
    x[:, 0] = np.arange(40_000) * h
    x[[1, -1]] = x[[-1, 1]]
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=1.5 * h, material=Material())
    far = b.finalize(device)
    with pytest.raises(ValueError, match=r"'compact_prefetch'.*39999.*force_slot_loads"):
        SolverADR(far, tuning=ADRTuning(**_loads(("compact_prefetch", "plain"))))
    SolverADR(far, tuning=ADRTuning(**_loads("plain")))  # the general kernels take it


def test_slot_loads_are_resolved_and_checked(monkeypatch):
    """ADRTuning slot loads: "auto" by default, resolved per device (CUDA: dilatation
    "prefetch", force "compact_prefetch"; CPU: "plain"; ADRTuning.for_device and SolverADR
    without ``tuning=`` give the resolved pair); the register cap follows them (40 with prefetch
    loads, 48 with compact_prefetch at any batch size, the plain rule else); bad modes are
    refused by ADRTuning and bond_kernels."""
    from pd import solver_kernels as K
    from pd.tuning import AUTO_REGISTERS_POINTS, auto_max_registers, auto_slot_loads

    o = ADRTuning()
    assert (o.dilatation_slot_loads, o.force_slot_loads) == ("auto", "auto")
    assert auto_slot_loads("cpu") == ("plain", "plain")
    assert ADRTuning.for_device("cpu") == ADRTuning(dilatation_slot_loads="plain", force_slot_loads="plain")
    model = _variant_models("cpu")[2]
    assert SolverADR(model).slot_loads == ("plain", "plain")
    assert SolverADR(model).tuning == ADRTuning.for_device("cpu")
    solver = SolverADR(model, tuning=ADRTuning(**_loads(("prefetch", "compact_prefetch"))))
    assert solver.slot_loads == ("prefetch", "compact_prefetch") and solver.bond_delta is not None
    assert solver.max_registers == (40, 48)
    big = AUTO_REGISTERS_POINTS
    assert auto_max_registers(big) == (32, 32) and auto_max_registers(big - 1) == (40, 40)
    assert auto_max_registers(big, ("prefetch", "plain")) == (40, 40)
    assert auto_max_registers(big, ("compact_prefetch", "plain")) == (48, 40)
    assert auto_max_registers(big, ("prefetch", "compact_prefetch")) == (40, 48)
    solver = SolverADR(model, tuning=ADRTuning(**_loads(("plain", "compact_prefetch"))))
    assert solver.slot_loads == ("plain", "compact_prefetch") and solver.bond_delta is not None
    import pd.tuning as T

    monkeypatch.setitem(T.AUTO_SLOT_LOADS, "cpu", ("compact_prefetch", "prefetch"))
    assert SolverADR(model, tuning=ADRTuning()).slot_loads == ("compact_prefetch", "prefetch")
    assert ADRTuning.for_device("cpu").slot_loads("cpu") == ("compact_prefetch", "prefetch")
    with pytest.raises(ValueError, match="force_slot_loads"):
        ADRTuning(force_slot_loads="compact")
    with pytest.raises(ValueError, match="force_loads = 'packed'"):
        K.bond_kernels(0, False, True, False, False, "plain", "packed")


def test_packed_loads_refuse_misaligned_or_strided_arrays(device):
    """The packed kernels' 128-bit loads need contiguous, 16-byte aligned vec4 arrays: the solver
    refuses others with a clear error instead of launching."""
    model = _sphere_model(device, 1, ratio=0.3)
    n = model.point_count
    base = wp.zeros(4 * n + 4, dtype=wp.float32, device=device)
    misaligned = wp.array(ptr=base.ptr + 4, dtype=wp.vec4, shape=(n,), device=device)
    assert misaligned.is_contiguous and misaligned.ptr % 16 == 4
    strided = wp.zeros(2 * n, dtype=wp.vec4, device=device)[::2]
    for name, bad, match in (
        ("point_u4", misaligned, "16-byte aligned"),
        ("point_u_theta", misaligned, "16-byte aligned"),
        ("point_u_theta", strided, "contiguous"),
    ):
        solver, state, platen = _platen_setup(model, _adr(packed_loads=True), None, None, 0.01)
        setattr(solver, name, bad)
        with pytest.raises(ValueError, match=match):
            solver.step(state, state, platen)
        with pytest.raises(ValueError, match=match):
            solver.compute_forces(state)
    # without packed loads the solver has no such arrays and launches nothing packed
    solver = SolverADR(model, tuning=ADRTuning(packed_loads=False))
    assert solver.point_u4 is None and solver.point_u_theta is None and solver.slot_offset_length is None


def test_fragment_labels_of_a_long_bar_are_its_smallest_indices(device):
    """Labels are each component's smallest point index, whatever the sweep order: a bar of 60
    lattice columns along x, column 0 numbered first and the others from the far end (so a sweep
    in index order carries label 0 one horizon, two columns, on), whole and then cut in two; the
    hooking sweeps need far fewer than the ~30 of a plain min-label propagation."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    h = 1e-4
    ix = np.r_[0, np.arange(59, 0, -1)]  # column x/h of the points in index order, 4 a column
    x = np.stack(np.meshgrid(ix, np.arange(2), np.arange(2), indexing="ij"), axis=-1).reshape(-1, 3) * h
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=2.015 * h, material=Material())
    model = b.finalize(device)
    state = State(model)
    src, nbr, _slot = model.bond_list()
    for cut in (False, True):
        intact = np.ones(model.bond_count, dtype=np.uint8)
        if cut:
            intact[np.sign(x[src, 0] - 29.5 * h) != np.sign(x[nbr, 0] - 29.5 * h)] = 0
        state.set_bond_intact_list(intact)
        labels = fragment_labels(model, state)
        keep = intact != 0
        _k, lab = connected_components(
            coo_matrix((np.ones(int(keep.sum())), (src[keep], nbr[keep])), shape=(len(x), len(x))), directed=False
        )
        smallest = np.array([np.flatnonzero(lab == c).min() for c in lab])
        np.testing.assert_array_equal(labels, smallest)
        summary = component_summary(model, state, [0], fines_fraction=0.03)
        assert list(summary.major_count) == [2 if cut else 1]
        assert summary.sweeps <= 12


def test_launch_points_leave_out_the_inactive_grains_at_the_end(device):
    """SolverADR.set_launch_points(n): step's launches cover points [0, n) only; with the grains
    past n inactive the iterates are those of full launches (bit for bit on the CPU), and the
    extent is checked against the model's points."""
    model = _sphere_model(device, 3)
    n0 = int(model.host_grain_point_start[1])
    out = []
    for points in (None, n0):
        state = State(model)
        solver = SolverADR(model, ADROptions())
        platen = PlatenLoad(model)
        platen.begin_step(2e-4 * platen.initial_height)
        solver.grain_active.assign(np.array([1, 0, 0], dtype=np.int32))
        solver.set_launch_points(points)
        for k in range(30):
            solver.step(state, state, platen, ramp=min(1.0, (k + 1) / 10))
        out.append((state.u.numpy(), state.dilatation.numpy(), solver.last_sums()[0]))
    for a, b in zip(out[0], out[1]):
        np.testing.assert_array_equal(a, b) if device == "cpu" else np.testing.assert_allclose(
            a, b, rtol=1e-5, atol=1e-12
        )
    assert np.abs(out[0][0][n0:]).max() == 0.0 and np.abs(out[0][0][:n0]).max() > 0.0
    # the launches do stop at n: an active grain past it is not moved (outside the contract)
    state = State(model)
    solver = SolverADR(model, ADROptions())
    solver.grain_active.assign(np.array([1, 1, 0], dtype=np.int32))
    solver.set_launch_points(n0)
    for k in range(30):
        solver.step(state, state, platen, ramp=1.0)
    u = state.u.numpy()
    assert np.abs(u[:n0]).max() > 0.0 and np.abs(u[n0:]).max() == 0.0
    with pytest.raises(ValueError, match="set_launch_points"):
        SolverADR(model, ADROptions()).set_launch_points(model.point_count + 1)
