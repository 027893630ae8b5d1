"""Hard cases of the NSCD contact solver (issue 8).

Cases: mass ratio 10⁴ between touching bodies; a grain squeezed by 26 contacts; initial
overlaps of 10 % of a diameter (spheres and cubes, free and boxed); a column of 20
polyhedra; thin sliver / near-flat fragment bodies (through geometry.fragments) resting and
squeezed; the time step at the largest value a scene accepts (nscd.dt ≤ 1e-2 s: the solver
states no stability limit of its own, contacts are implicit at velocity level).

Each: positions and velocities finite; kinetic energy bounded by a stated bound; every body
inside its box. The bound for overlaps: the solver separates an overlap at most at
``recovery_speed_max`` v_rec (0.01 m/s), so a body with z overlapping contacts leaves at
|v| ≤ z·v_rec and E_k ≤ ½ Σ m (z v_rec)² (restitution 0, no gravity: nothing else adds
energy). Resting cases: E_k at the end ≤ ½ M (g·dt)² ·10 (what one step of gravity can
leave unbalanced), displacement < 1e-3 of the size.
"""

from __future__ import annotations

import numpy as np
import pytest

from geometry.fragments import fragment_polyhedron
from nscd.collision import CollisionPipeline
from nscd.model import ModelBuilder, convex_hull_data, hull_mass_properties
from nscd.solver import SolverOptions, SolverPGS

G = 9.81
R = 0.5e-3  # sphere radius (m)
RHO = 79500.0  # paper's scaled density (kg/m³)


def _kinetic(model, state):
    m = model.body_mass
    dyn = model.body_flags_np == 0
    v = state.body_v.numpy().astype(np.float64)
    w = state.body_w.numpy().astype(np.float64)
    ke = 0.5 * m * np.einsum("ij,ij->i", v, v)
    # rotational part with the body-frame inertia (spheres, cubes: isotropic enough for a bound)
    I = np.array(
        [
            np.trace(np.linalg.inv(Ii)) / 3.0 if np.all(np.isfinite(Ii)) and np.linalg.det(Ii) > 0 else 0.0
            for Ii in model.body_inv_inertia.numpy().astype(np.float64)
        ]
    )
    ke += 0.5 * I * np.einsum("ij,ij->i", w, w)
    return float(ke[dyn].sum())


def _simulate(model, steps, dt, *, every=50, state=None, box=None, **options):
    """Step the model (collide with the step's sweep, ``dt=``, as docs/nscd.md says); return
    (state, contacts, solver, E_k history). ``box`` = (body ids, half width): assert at
    every check that no centre of those bodies is outside the box."""
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity, options=SolverOptions(**options))
    state = state or model.state()
    hist = []
    for k in range(steps):
        pipeline.collide(state, contacts, dt=dt, check=False)
        solver.step(state, state, contacts, dt)
        if (k + 1) % every == 0 or k == steps - 1:
            q = state.body_q.numpy()
            assert np.all(np.isfinite(q)) and np.all(np.isfinite(state.body_v.numpy())), f"non-finite at step {k}"
            if box is not None:
                assert np.all(np.abs(q[box[0], :3]) <= box[1]), f"a body left the box at step {k}"
            hist.append(_kinetic(model, state))
    pipeline.check_overflow(contacts)
    return state, contacts, solver, np.array(hist)


def _box(b, half):
    """Six kinematic walls enclosing [−half, half]³; returns their body ids."""
    ids = []
    for axis in range(3):
        for s in (-1.0, 1.0):
            p = np.zeros(3)
            p[axis] = s * half
            n = np.zeros(3)
            n[axis] = -s
            ids.append(b.add_wall(point=p, normal=n))
    return ids


def _inside(state, ids, half, tol=0.0):
    x = state.body_q.numpy()[ids, :3]
    return bool(np.all(np.abs(x) <= half + tol))


def _cube_hull(side):
    h = 0.5 * side
    return convex_hull_data(np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)]))


def _add_convex(b, hull, positions, density, orientations=None):
    vol, _, inertia = hull_mass_properties(hull)
    n = len(positions)
    ids = b.add_bodies(
        positions=positions,
        masses=np.full(n, density * vol),
        inertias=np.broadcast_to(density * inertia, (n, 3, 3)),
        orientations=orientations,
    )
    b.add_shapes_convex(bodies=ids, hulls=[hull] * n)
    return ids


# ----------------------------------------------------------------------------- mass ratio 10⁴


def test_mass_ratio_1e4_heavy_sphere_on_light_sphere(device):
    """A sphere 10⁴ times heavier (same radius, ρ × 10⁴) resting on a light one on a floor:
    after 300 steps (dt = 1e-5 s, PGS up to 1e5 sweeps, warm started) the floor carries the
    total weight (rel 1e-3), the pair has sunk by < 1e-4 r, E_k < ½ M (g dt)²·10, finite."""
    b = ModelBuilder(gravity=(0.0, 0.0, -G))
    light = b.add_spheres(positions=[[0.0, 0.0, R]], radii=[R], density=RHO)
    heavy = b.add_spheres(positions=[[0.0, 0.0, 3 * R]], radii=[R], density=RHO * 1.0e4)
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    assert model.body_mass[heavy[0]] / model.body_mass[light[0]] == pytest.approx(1.0e4)
    dt = 1.0e-5
    state, contacts, solver, ke = _simulate(model, 300, dt, iterations=100000, tolerance=1e-9)
    z = state.body_q.numpy()[[light[0], heavy[0]], 2]
    assert z[0] > R * (1 - 1e-4) and z[1] > 3 * R * (1 - 1e-4)
    M = model.body_mass[[light[0], heavy[0]]].sum()
    assert solver.wall_reactions(contacts, [floor])[0, 2] == pytest.approx(-M * G, rel=1e-3)
    assert ke[-1] < 0.5 * M * (G * dt) ** 2 * 10


def _heavy_on_light_rise(device, options=None, *, tuning=None, with_solver=False):
    """A sphere 10³ × heavier resting on a light one on the floor, 2000 steps of 1e-5 s with the
    solver ``options`` and ``tuning`` (None: the defaults): the heavy grain's largest upward
    speed and rise, sampled every 10 steps (``with_solver``: and the solver)."""
    b = ModelBuilder(gravity=(0.0, 0.0, -G))
    b.add_spheres(positions=[[0.0, 0.0, R]], radii=[R], density=RHO)
    heavy = b.add_spheres(positions=[[0.0, 0.0, 3 * R]], radii=[R], density=RHO * 1.0e3)[0]
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity, options=options, tuning=tuning)
    state = model.state()
    vmax = zmax = 0.0
    for k in range(2000):
        pipeline.collide(state, contacts, check=False)
        solver.step(state, state, contacts, 1.0e-5)
        if k % 10 == 0:
            vmax = max(vmax, float(state.body_v.numpy()[heavy, 2]))
            zmax = max(zmax, float(state.body_q.numpy()[heavy, 2]) - 3 * R)
    return (vmax, zmax, solver) if with_solver else (vmax, zmax)


def test_mass_ratio_1e3_at_default_sweeps_does_not_hop(device):
    """(Was docs/hard_cases.md bug 3, fixed in c7ddf1e.) Heavy (10³ ×) sphere resting on a
    light one at the default 200 sweeps: with restitution 0 the heavy grain must never move up
    faster than v_rec = 0.01 m/s nor rise by 1e-3 r. Measured before the fix (cpu, 2000
    steps): it hopped by 0.076 r at 0.031 m/s."""
    vmax, zmax = _heavy_on_light_rise(device)  # solver defaults: 200 sweeps
    assert vmax <= 0.01
    assert zmax <= 1e-3 * R


@pytest.mark.parametrize("method", ["auto", "gauss_seidel", "contact_colored", "jacobi"])
def test_mass_ratio_1e3_at_the_scene_default_sweeps_does_not_hop_with_any_method(device, method):
    """The same heavy (10³ ×) sphere on a light one, at the scene default of 100 sweeps
    (``[nscd] iterations``), with every PGS variant: without their light-contact sweeps the
    CUDA default (contact_colored) and jacobi hop by 0.065 r and 0.029 r at up to 0.025 m/s
    on both devices (the sweeps: nscd.colour_kernels.contact_colour_sweep_kernel for
    contact_colored, nscd.solver_kernels.light_polish_kernel for jacobi); gauss_seidel does
    not.
    Upward speed ≤ v_rec / 10 (the speed below which a contact counts as resting), no rise
    above 1e-3 r."""
    vmax, zmax = _heavy_on_light_rise(device, SolverOptions(iterations=100, method=method))
    assert vmax <= 0.001, vmax
    assert zmax <= 1e-3 * R, zmax / R


@pytest.mark.parametrize("tail_max", [None, 0])
def test_contact_colored_light_polish_is_colour_parallel(device, tail_max):
    """contact_colored sweeps the light contacts colour by colour (one launch per colour of
    contact_colour_sweep_kernel over the light slots, then light_check_kernel), never in
    the one thread of light_polish_kernel; the 10³ × heavy sphere on the light one still does
    not hop (as above: upward speed ≤ v_rec / 10, rise ≤ 1e-3 r), with min(10³ + 1, 1,000)
    light sweeps allowed a step. ``tail_max`` 0: no colour joins the sequential tail, so both
    colours get a parallel launch (the default tuning sweeps these tiny colours in one)."""
    from nscd import colour_kernels as CK
    from nscd import solver_kernels as K
    from nscd.tuning import SolverTuning

    options = SolverOptions(iterations=100, method="contact_colored")
    tuning = None if tail_max is None else SolverTuning(contact_colour_tail_max=tail_max)
    vmax, zmax, solver = _heavy_on_light_rise(device, options, tuning=tuning, with_solver=True)
    assert vmax <= 0.001, vmax
    assert zmax <= 1e-3 * R, zmax / R
    assert solver.colour_stats()["light_sweeps"] == 1000
    n = int(solver.stiff_count.numpy()[0])
    assert n == 2  # the light sphere's contacts: the heavy one and the floor
    assert int(solver.slot_light.numpy()[:n].sum()) == n
    kernels = [op.__self__.kernel for op in solver._light_solve]
    assert kernels[-1] is CK.light_check_kernel
    assert len(kernels) >= 2 and all(k is CK.contact_colour_sweep_kernel for k in kernels[:-1])
    if tail_max == 0:
        assert solver.colour_stats()["tail_colours"] == 0
        assert len(kernels) == solver.colour_stats()["parallel_colours"] + 1
    for _objects, plan in solver._plans._entries.values():
        for ops in plan:
            for op in ops:
                assert getattr(getattr(op, "__self__", None), "kernel", None) is not K.light_polish_kernel


def test_mass_ratio_1e4_light_grain_pinched_between_heavy_ones(device):
    """A light sphere between two 10⁴× heavier ones pushed together by 1 N each (no gravity):
    the light one carries 1 N on both sides (rel 1e-3), nobody moves > 1e-4 r, finite."""
    b2 = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    m = RHO * 4 / 3 * np.pi * R**3
    masses = np.array([1e4 * m, m, 1e4 * m])
    ids = b2.add_bodies(
        positions=[[-2 * R, 0, 0], [0, 0, 0], [2 * R, 0, 0]],
        masses=masses,
        inertias=(masses * 0.4 * R**2)[:, None] * np.ones(3),
    )
    b2.add_shapes_sphere(bodies=ids, radii=[R] * 3)
    model = b2.finalize(device)
    state = model.state()
    state.body_f.assign(np.array([[1.0, 0, 0], [0, 0, 0], [-1.0, 0, 0]], dtype=np.float32))
    state, contacts, solver, ke = _simulate(model, 300, 1.0e-5, state=state, iterations=100000, tolerance=1e-9)
    c = contacts.numpy()
    k = int(contacts.count.numpy()[0])
    f = np.linalg.norm(c["force"][:k], axis=1)
    assert k == 2
    np.testing.assert_allclose(f, 1.0, rtol=1e-3)
    x = state.body_q.numpy()[ids, 0]
    np.testing.assert_allclose(x, [-2 * R, 0, 2 * R], atol=1e-4 * R)
    assert ke[-1] < 0.5 * masses.sum() * (1.0 / masses[0] * 1e-5) ** 2 * 10


# ----------------------------------------------------------------------------- many contacts


def _directions():
    """The 26 directions to the faces, edges and corners of a cube (antipodal: Σ n = 0
    exactly; smallest angle between two of them 35.3°)."""
    d = np.array(
        [[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float
    )
    return d / np.linalg.norm(d, axis=1)[:, None]


def test_grain_squeezed_by_26_contacts(device):
    """A sphere of radius 3 r touched by 26 spheres of radius r (no two satellites touch),
    each pushed inward by 2 N (antipodal pairs: the net load is exactly 0). After 200 steps:
    26 active contacts, all on the centre grain, each carrying 2 N (rel 1e-3); the centre
    moved < 1e-4 r, nothing flies off, finite."""
    Rc = 3.0 * R
    dirs = _directions()
    sat_pos = dirs * (Rc + R)
    dist = np.linalg.norm(sat_pos[:, None] - sat_pos[None], axis=2) + np.eye(26) * 1e9
    assert dist.min() > 2.2 * R  # precondition: satellites only touch the centre
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    centre = b.add_spheres(positions=[[0, 0, 0]], radii=[Rc], density=RHO)
    sats = b.add_spheres(positions=sat_pos, radii=[R] * 26, density=RHO)
    model = b.finalize(device)
    state = model.state()
    f = np.zeros((model.body_count, 3), dtype=np.float32)
    f[sats] = -2.0 * dirs
    state.body_f.assign(f)
    state, contacts, solver, ke = _simulate(model, 200, 1.0e-5, state=state, iterations=2000, tolerance=1e-9)
    c = contacts.numpy()
    k = int(contacts.count.numpy()[0])
    fn = np.linalg.norm(c["force"][:k], axis=1)
    active = fn > 0
    assert active.sum() == 26
    on_centre = (c["body_a"][:k] == centre[0]) | (c["body_b"][:k] == centre[0])
    assert np.all(on_centre[active])
    np.testing.assert_allclose(fn[active], 2.0, rtol=1e-3)
    q = state.body_q.numpy()
    assert np.linalg.norm(q[centre[0], :3]) < 1e-4 * R
    assert np.all(np.linalg.norm(q[sats, :3], axis=1) < Rc + R * 1.01)


def test_cube_squeezed_by_24_spheres(device):
    """A 2 mm cube with 4 spheres pressed on each face (24 contacts, 1 N each, balanced):
    24 active contacts of 1 N (rel 1e-3), the cube neither moves (< 1e-4 r) nor turns."""
    s = 2.0e-3
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    cube = _add_convex(b, _cube_hull(s), [[0.0, 0.0, 0.0]], RHO)
    pos, push = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            for u in (-0.25 * s, 0.25 * s):
                for v in (-0.25 * s, 0.25 * s):
                    p = np.zeros(3)
                    p[axis] = sign * (0.5 * s + R)
                    p[(axis + 1) % 3] = u
                    p[(axis + 2) % 3] = v
                    pos.append(p)
                    n = np.zeros(3)
                    n[axis] = -sign
                    push.append(n)
    sats = b.add_spheres(positions=np.array(pos), radii=[R] * 24, density=RHO)
    model = b.finalize(device)
    state = model.state()
    f = np.zeros((model.body_count, 3), dtype=np.float32)
    f[sats] = np.array(push)
    state.body_f.assign(f)
    state, contacts, solver, ke = _simulate(model, 200, 1.0e-5, state=state, iterations=2000, tolerance=1e-9)
    c = contacts.numpy()
    k = int(contacts.count.numpy()[0])
    fn = np.linalg.norm(c["force"][:k], axis=1)
    assert (fn > 0).sum() == 24
    np.testing.assert_allclose(fn[fn > 0], 1.0, rtol=1e-3)
    q = state.body_q.numpy()[cube[0]]
    assert np.linalg.norm(q[:3]) < 1e-4 * R
    assert abs(abs(q[6]) - 1.0) < 1e-6


# ----------------------------------------------------------------------------- overlaps


def _overlap_bound(model, state, contacts_per_body, vrec):
    m = model.body_mass
    dyn = model.body_flags_np == 0
    return float(0.5 * np.sum(m[dyn] * (contacts_per_body * vrec) ** 2))


def test_spheres_overlapping_10_percent_separate_without_exploding(device):
    """A 2×2×2 block of spheres of diameter d at spacing 0.9 d (overlap 0.1 d with each of 3
    neighbours) in a box of side 3.2 d, plus one sphere overlapping the floor by 0.1 d: they
    separate at ≤ v_rec per contact. E_k ≤ ½ Σ m (3 v_rec)² at every check; after 2000 steps
    (20 ms at dt 1e-5; 0.1 d / v_rec = 10 ms) no overlap deeper than 1e-3 d is left, all are
    inside the box."""
    d = 2 * R
    g = np.array([-0.45 * d, 0.45 * d])
    pos = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    half = 1.6 * d
    pos = np.vstack([pos, [[d, d, -half + 0.4 * d]]])  # the ninth overlaps the floor by 0.1 d
    ids = b.add_spheres(positions=pos, radii=[R] * 9, density=RHO)
    _box(b, half)
    model = b.finalize(device)
    vrec = 0.01
    state, contacts, solver, ke = _simulate(
        model, 2000, 1.0e-5, every=100, iterations=300, tolerance=1e-8, recovery_speed_max=vrec
    )
    bound = _overlap_bound(model, state, 3, vrec)
    assert ke.max() <= bound
    c = contacts.numpy()
    k = int(contacts.count.numpy()[0])
    assert c["gap"][:k].min() > -1e-3 * d
    assert _inside(state, ids, half)


def test_spheres_overlapping_10_percent_free_leave_at_recovery_speed(device):
    """Two free spheres overlapping by 0.1 d: they push apart at exactly v_rec relative speed
    (each ½ v_rec, rel 1e-3) until the overlap is gone, then coast (no bounce, E_k constant)."""
    d = 2 * R
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    ids = b.add_spheres(positions=[[-0.45 * d, 0, 0], [0.45 * d, 0, 0]], radii=[R, R], density=RHO)
    model = b.finalize(device)
    vrec = 0.01
    state, contacts, solver, ke = _simulate(
        model, 1200, 1.0e-5, every=100, iterations=300, tolerance=1e-9, recovery_speed_max=vrec
    )
    v = state.body_v.numpy()[ids, 0]
    np.testing.assert_allclose(v, [-0.5 * vrec, 0.5 * vrec], rtol=1e-3)
    x = state.body_q.numpy()[ids, 0]
    assert x[1] - x[0] >= d * (1 - 1e-3)
    m = model.body_mass[ids[0]]
    assert ke.max() <= 0.5 * 2 * m * (0.5 * vrec) ** 2 * (1 + 1e-3)
    assert ke[-1] == pytest.approx(ke[-2], rel=1e-4)


def test_cubes_overlapping_10_percent_separate(device):
    """Two 1 mm cubes overlapping face to face by 0.1 mm and turned 10° about z relative to each
    other (edge–face and face–face features), the lower one overlapping the floor by 0.1 mm,
    a lid above: they separate with E_k ≤ ½ Σ m (8 v_rec)² (up to 8 manifold points per body), the
    overlap is gone after 2000 steps, they stay inside the box and upright (< 1e-3 rad)."""
    s = 1.0e-3
    hull = _cube_hull(s)
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    a = np.radians(10.0)
    quat = np.array([[0, 0, 0, 1.0], [0, 0, np.sin(a / 2), np.cos(a / 2)]])
    ids = _add_convex(b, hull, [[0, 0, 0.45 * s], [0, 0, 1.35 * s]], RHO, orientations=quat)
    half = 0.9 * s
    b.add_wall(point=(0, 0, 0.05 * s), normal=(0, 0, 1))
    b.add_wall(point=(0, 0, 2.2 * s), normal=(0, 0, -1))
    model = b.finalize(device)
    vrec = 0.01
    state, contacts, solver, ke = _simulate(
        model, 2000, 1.0e-5, every=100, iterations=300, tolerance=1e-8, recovery_speed_max=vrec
    )
    assert ke.max() <= _overlap_bound(model, state, 8, vrec)
    c = contacts.numpy()
    k = int(contacts.count.numpy()[0])
    assert c["gap"][:k].min() > -1e-3 * s
    q = state.body_q.numpy()[ids]
    assert np.all(q[:, 2] > 0.05 * s) and np.all(q[:, 2] < 2.2 * s)
    assert np.all(np.abs(q[:, :2]) < half)
    # rotation only about z: the x, y quaternion components stay ~0
    assert np.abs(q[:, 3:5]).max() < 5e-4


# ----------------------------------------------------------------------------- columns


def test_column_of_20_polyhedra_stays_standing(device):
    """20 cuboids (1 mm × 1 mm × 0.8 mm, each turned by a random yaw) stacked on a floor,
    μ = 0.3: after 1500 steps (dt = 1e-5 s) every body moved < 1e-3 of its size, the floor
    carries the column's weight (rel 1e-3), E_k < ½ M (g dt)²·10."""
    s, t = 1.0e-3, 0.8e-3
    v = np.array([[x, y, z] for x in (-s / 2, s / 2) for y in (-s / 2, s / 2) for z in (-t / 2, t / 2)])
    hull = convex_hull_data(v)
    rng = np.random.default_rng(5)
    yaw = rng.uniform(0, np.pi / 2, 20)
    quat = np.column_stack([np.zeros(20), np.zeros(20), np.sin(yaw / 2), np.cos(yaw / 2)])
    pos = np.array([[0.0, 0.0, 0.5 * t + k * t] for k in range(20)])
    b = ModelBuilder(friction=[[0.3, 0.0], [0.0, 0.0]])
    ids = _add_convex(b, hull, pos, RHO, orientations=quat)
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    dt = 1.0e-5
    state, contacts, solver, ke = _simulate(model, 1500, dt, every=100, iterations=500, tolerance=1e-8)
    q = state.body_q.numpy()[ids]
    assert np.abs(q[:, :3] - pos).max() < 1e-3 * s
    M = model.body_mass[ids].sum()
    assert solver.wall_reactions(contacts, [floor])[0, 2] == pytest.approx(-M * G, rel=1e-3)
    assert ke[-1] < 0.5 * M * (G * dt) ** 2 * 10


# ----------------------------------------------------------------------------- fragment bodies


def _fragment_body(b, points, h, position, density=RHO):
    shape = fragment_polyhedron(points, h)
    verts = np.asarray(shape.hull.vertices) - np.asarray(shape.hull.center_mass)
    hull = convex_hull_data(verts)
    return _add_convex(b, hull, [position], density)[0], shape


@pytest.mark.parametrize("dims", [(16, 2, 1), (12, 12, 1), (20, 3, 2)])
def test_sliver_and_flat_fragments_rest_on_a_floor(device, dims):
    """Needle, one-layer plate and sliver fragments (geometry.fragments bodies, h = 0.1 mm)
    dropped flat from 0 gap onto a floor under gravity with μ = 0.3: after 1000 steps they
    rest (E_k < ½ m (g dt)²·10), at the height of half their thickness (±1e-3 h), not
    tilted (< 1e-3 rad), the floor carries their weight (rel 1e-3)."""
    h = 1.0e-4
    i, j, k = np.meshgrid(*[np.arange(n) for n in dims], indexing="ij")
    pts = np.column_stack([i.ravel(), j.ravel(), k.ravel()]) * h
    b = ModelBuilder(friction=[[0.3, 0.3], [0.3, 0.0]])
    thick = dims[2] * h
    body, shape = _fragment_body(b, pts, h, [0.0, 0.0, 0.5 * thick])
    floor = b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    model = b.finalize(device)
    dt = 1.0e-5
    state, contacts, solver, ke = _simulate(model, 1000, dt, every=100, iterations=500, tolerance=1e-9)
    q = state.body_q.numpy()[body]
    assert q[2] == pytest.approx(0.5 * thick, abs=1e-3 * h)
    assert np.abs(q[3:5]).max() < 5e-4
    m = model.body_mass[body]
    assert m == pytest.approx(RHO * shape.material_volume, rel=1e-6)
    assert solver.wall_reactions(contacts, [floor])[0, 2] == pytest.approx(-m * G, rel=1e-3)
    assert ke[-1] < 0.5 * m * (G * dt) ** 2 * 10


# ----------------------------------------------------------------------------- time step


def test_largest_scene_time_step_keeps_a_box_of_spheres_stable(device):
    """dt = 1e-2 s (the largest nscd.dt a scene accepts; 1000× the paper's): 27 spheres
    dropped into a box of side 6.4 d under gravity settle without NaN, no centre leaves the
    box at any step, and after 300 steps (3 s) E_k < ½ M (g dt)²·10 — the implicit
    velocity-level contacts are stable at this dt when collide() gets the step's sweep
    (dt=). (In a box of exactly 5 d, 25 spheres jam one tight layer: PGS never converges and
    centres are pushed past the side walls, see docs/hard_cases.md.)"""
    from coupling.sim.scene import NscdConfig
    from geometry.checks import ConfigError

    dt = 1.0e-2
    NscdConfig(dt=dt)
    with pytest.raises(ConfigError, match="nscd.dt"):
        NscdConfig(dt=2.0e-2)
    d = 2 * R
    rng = np.random.default_rng(2)
    g = (np.arange(3) - 1.0) * 1.2 * d
    pos = (
        np.stack(np.meshgrid(g, g, g + 2.0 * d, indexing="ij"), -1).reshape(-1, 3)
        + rng.uniform(-0.05, 0.05, (27, 3)) * d
    )
    b = ModelBuilder(gravity=(0.0, 0.0, -G), friction=[[0.3, 0.0], [0.0, 0.0]])
    ids = b.add_spheres(positions=pos, radii=[R] * 27, density=RHO)
    half = 3.2 * d
    _box(b, half)
    model = b.finalize(device)
    state, contacts, solver, ke = _simulate(model, 300, dt, every=1, box=(ids, half), iterations=1000, tolerance=1e-9)
    assert _inside(state, ids, half)
    M = model.body_mass[ids].sum()
    assert ke[-1] < 0.5 * M * (G * dt) ** 2 * 10
    z = state.body_q.numpy()[ids, 2]
    assert z.min() > -half + R * (1 - 0.05)


# ----------------------------------------------------------------------------- through a scene and run_scene
def _overlapping_specimen(path, overlap=0.1, d=1.0e-3):
    """27 spheres of diameter d on a cubic lattice of pitch (1 − overlap) d: every neighbour
    pair and every sphere on a wall overlaps by ``overlap`` d."""
    from coupling.triaxial.specimen import Specimen, save_specimen

    a = (1.0 - overlap) * d
    g = (np.arange(3) + 0.5) * a
    P = np.array([[x, y, z] for x in g for y in g for z in g])
    L = 3 * a
    return save_specimen(
        path, Specimen(positions=P, diameters=np.full(27, d), wall_position=np.array([0, L, 0, L, 0, L]), sigma3=1.5e6)
    )


def _overlap_run(tmp_path, effects):
    from coupling.io.records import read_series, read_snapshot
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import scene_from_dict

    spec = _overlapping_specimen(tmp_path / "sp.h5")
    scene = scene_from_dict(
        {
            "name": "overlap",
            "effects": effects,
            "specimen": {"count": 27, "file": str(spec)},
            "triaxial": {"target_strain": 0.05},
            "nscd": {"iterations": 100},
            "output": {"interval_steps": 10, "snapshot_steps": 50},
        }
    )
    summary = run_scene(scene, out_dir=tmp_path / "run", progress=False, max_steps=200)
    snap, s = read_snapshot(tmp_path / "run" / "run.h5"), read_series(tmp_path / "run" / "run.h5")
    mass = float(np.sum(snap["bodies"]["mass"]))
    q, w = snap["bodies"]["position"], snap["walls"]["position"]
    inside = np.all(q >= w[0::2] - 1e-9) and np.all(q <= w[1::2] + 1e-9)
    return summary, s, mass, inside, scene


def test_overlapping_specimen_sheared_by_run_scene_between_fixed_walls(tmp_path):
    """A hard case through a scene and run_scene: 10 % overlaps everywhere, lateral walls
    fixed (no servo_walls), the platen at 0.05 m/s. Each of a grain's ≤ 12 overlapping contacts
    (6 neighbours, 3 walls) pushes it apart at ≤ v_rec = 0.01 m/s and the platen adds its speed:
    E_k ≤ ½ M (12 v_rec + v_platen)² at every row; all finite, every grain inside the walls."""
    summary, s, mass, inside, scene = _overlap_run(tmp_path, ["friction"])
    assert summary["steps"] == 200 and inside
    assert np.all(np.isfinite(s["sigma1"])) and np.all(np.isfinite(s["kinetic_energy"]))
    bound = 0.5 * mass * (12 * 0.01 + scene.triaxial.platen_velocity) ** 2
    assert s["kinetic_energy"].max() <= bound, (s["kinetic_energy"].max(), bound)


@pytest.mark.xfail(
    strict=True,
    reason="docs/hard_cases.md open bug 4: with servo walls, overlapping grains are thrown out at metres per second",
)
def test_overlapping_specimen_sheared_by_run_scene_with_servo_walls(tmp_path):
    """The same with servo walls (force-controlled, their speed held to wall_speed_limit =
    0.25 m/s): E_k ≤ ½ M (12 v_rec + wall_speed_limit + v_platen)² = 9.9e-5 J. Measured (CPU):
    grains at 5.4 m/s within 60 steps, 1.9 m/s after 200, E_k up to 2.3e-3 J; between fixed
    walls the same specimen stays below 0.07 m/s."""
    summary, s, mass, inside, scene = _overlap_run(tmp_path, ["friction", "servo_walls"])
    t = scene.triaxial
    bound = 0.5 * mass * (12 * 0.01 + t.wall_speed_limit + t.platen_velocity) ** 2
    assert s["kinetic_energy"].max() <= bound, (s["kinetic_energy"].max(), bound)
