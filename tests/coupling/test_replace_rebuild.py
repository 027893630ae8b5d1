"""``Simulation.replace_bodies`` (one model rebuild, the new pieces' hull data in one batch)
leaves the simulation a fresh build of the same bodies would have, with every hull computed
one piece at a time by the code before the batch (tests/_convex_reference.py): body table
(ids, parents, generations, sizes, masses, inertia, pieces), model arrays, state (kept bodies'
poses and velocities by id, children at rest where they were put), walls, a solver without
warm-start impulses (docs/nscd.md: not carried across a rebuild), and the same steps after."""

from __future__ import annotations

import math

import numpy as np
import pytest

import _convex_reference as REF
import coupling.sim.simulation as R
from coupling.sim.new_body import NewBody
from coupling.sim.simulation import NWALLS, BodyTable, Simulation
from coupling.sim.scene import scene_from_dict
from coupling.triaxial.specimen import Specimen

D = 1.0e-3
BODY_FIELDS = ("ids", "parent", "generation", "radius", "volume", "mass", "inertia")


def _scene(device):
    return scene_from_dict(
        {"name": "replace", "seed": 1, "effects": ["friction", "gravity"], "nscd": {"iterations": 30, "device": device}}
    )


def _split(sim, row, rng):
    """Two children of grain ``row`` as the breakage hook makes them (lattice split by a random
    plane through the centre, ChildShape.new_body)."""
    from coupling.breakage.pd_exchange import FragmentPoints, grain_lattice
    from coupling.breakage.replacement import ReplacementOptions, children_from_fragments

    bt = sim.bodies
    p, q = sim.grain_poses([row])
    pts, h = grain_lattice(volume=bt.volume[row], spacing_ratio=0.15, radius=bt.radius[row], pieces=bt.pieces[row])
    n = rng.normal(size=3)
    s = pts @ (n / np.linalg.norm(n))
    frs = [FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3) for m in (s <= 0, s > 0)]
    kids = children_from_fragments(
        frs,
        parent_position=p[0],
        parent_orientation=q[0],
        parent_volume=bt.volume[row],
        parent_gc=15.0,
        parent_radius=bt.radius[row],
        parent_pieces=bt.pieces[row],
        options=ReplacementOptions(concave_fragments=False),
    )
    return [k.new_body() for k in kids]


def _sim(device, rng):
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pos = (g + 0.5) * 1.02 * D
    L = 3 * 1.02 * D
    sp = Specimen(
        positions=pos, diameters=np.full(27, D) * rng.uniform(0.9, 1.0, 27), wall_position=np.array([0, L, 0, L, 0, L])
    )
    sim = Simulation.from_specimen(_scene(device), sp, device=device)
    # a first exchange: convex bodies, a compound, then some steps (velocities, warm-start table)
    reps = {int(sim.bodies.ids[r]): _split(sim, r, rng) for r in (1, 4, 13)}
    kid = reps[int(sim.bodies.ids[4])][0]
    v, f = kid.pieces[0]
    kid.pieces = [(0.5 * v + [0.2 * D, 0, 0], f), (0.5 * v - [0.2 * D, 0, 0], f)]  # a two-piece compound
    sim.replace_bodies(reps)
    for _ in range(5):
        sim.set_wall_velocities(np.zeros(NWALLS))
        sim.step()
    return sim


def _model_arrays(model) -> dict:
    import warp as wp

    out = {}
    for k, v in vars(model).items():
        if isinstance(v, wp.array):
            out[k] = v.numpy().copy()
        elif isinstance(v, np.ndarray):
            out[k] = v.copy()
        elif isinstance(v, (int, float, bool)):
            out[k] = v
    return out


def _assert_same(a: dict, b: dict, what: str):
    assert sorted(a) == sorted(b), what
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f"{what}: {k}"


def _fresh_copy(sim, monkeypatch, pos, quat, vel, avel):
    """A Simulation built from scratch from ``sim``'s bodies and the given poses and velocities
    (float64, as replace_bodies hands them to the model), its hull data computed piece by
    piece by the reference (pre-batch) code."""
    bt = sim.bodies
    table = BodyTable(
        **{k: getattr(bt, k).copy() for k in BODY_FIELDS},
        pieces=[None if p is None else [(v.copy(), f.copy()) for v, f in p] for p in bt.pieces],
        next_id=bt.next_id,
    )
    monkeypatch.setattr(R, "pieces_hull_data", lambda vs: [REF.build_convex_hull(v, max_vertices=32) for v in vs])
    wv = sim.state.body_v.numpy()[:NWALLS].astype(np.float64)
    fresh = Simulation(
        scene=sim.scene,
        bodies=table,
        positions=pos,
        orientations=quat,
        velocities=vel,
        angular_velocities=avel,
        wall_position=sim.wall_positions(),
        wall_velocity=np.array([wv[w] @ sim.wall_normal(w) for w in range(NWALLS)]),
        force_controlled=sim.force_controlled,
        grain_friction=sim.grain_friction,
        wall_friction=sim.wall_friction,
        wall_speed_limit=sim.wall_speed_limit,
        wall_axes=sim.wall_axes,
        symmetric_pairs=sim.symmetric_pairs,
        device=str(sim.device),
    )
    monkeypatch.undo()
    return fresh


def test_replace_bodies_equals_a_fresh_build(device, monkeypatch):
    rng = np.random.default_rng(7)
    sim = _sim(device, rng)
    bt = sim.bodies
    pos0, quat0 = sim.grain_poses()
    vel0, avel0 = sim.grain_velocities()
    old = {k: getattr(bt, k).copy() for k in BODY_FIELDS}
    id_row = {int(i): r for r, i in enumerate(bt.ids)}
    sph = np.flatnonzero(bt.radius > 0)
    cvx = np.flatnonzero(bt.radius == 0)
    compound = int(next(r for r in cvx if len(bt.pieces[r]) > 1))
    reps = {int(bt.ids[r]): _split(sim, r, rng) for r in sph[[0, 5, 9]]}
    kids_c = _split(sim, int(sph[2]), rng)  # a compound's children: a split sphere's, moved to its place
    for k in kids_c:
        k.position = k.position - pos0[sph[2]] + pos0[compound]
    reps[int(bt.ids[compound])] = kids_c
    crow = int(next(r for r in cvx if r != compound))
    given = NewBody(
        position=pos0[crow], radius=0.2 * D, volume=math.pi / 6 * (0.4 * D) ** 3, inertia_per_density=np.eye(3) * 1e-18
    )
    hulled = _split(sim, crow, rng)[0]
    hulled.hulls = [REF.build_convex_hull(v) for v, _f in hulled.pieces]  # handed in: used as they are
    reps[int(bt.ids[crow])] = [given, hulled]
    n_new_pieces = sum(len(c.pieces) for cs in reps.values() for c in cs if c.pieces and c.hulls is None)
    next0 = bt.next_id
    c0 = R.HULL_STATS["computed"]
    new_ids = sim.replace_bodies(reps)
    assert R.HULL_STATS["computed"] - c0 == n_new_pieces

    # ids, parents, generations: kept rows in order, then the children in the order given
    t = sim.bodies
    gone = np.array([id_row[b] for b in reps])
    keep = np.setdiff1d(np.arange(len(old["ids"])), gone)
    kids = [c for cs in reps.values() for c in cs]
    assert [i for b in reps for i in new_ids[b]] == list(range(next0, next0 + len(kids)))
    assert t.next_id == next0 + len(kids)
    np.testing.assert_array_equal(t.ids, np.r_[old["ids"][keep], np.arange(next0, next0 + len(kids))])
    np.testing.assert_array_equal(t.parent[len(keep) :], [b for b, cs in reps.items() for _c in cs])
    np.testing.assert_array_equal(
        t.generation[len(keep) :], [old["generation"][id_row[b]] + 1 for b, cs in reps.items() for _c in cs]
    )
    for k in BODY_FIELDS[1:]:
        np.testing.assert_array_equal(getattr(t, k)[: len(keep)], old[k][keep], err_msg=k)
    rho = sim.density
    np.testing.assert_array_equal(t.mass[len(keep) :], [rho * c.volume for c in kids])
    np.testing.assert_array_equal(t.inertia[len(keep) :], [rho * c.inertia_per_density for c in kids])
    assert t.hulls[t.row_of(new_ids[int(bt.ids[crow])][1])][0][1] is hulled.hulls[0]
    # state: kept bodies where they were, children at rest where they were put
    pos, quat = sim.grain_poses()
    vel, avel = sim.grain_velocities()
    np.testing.assert_array_equal(pos[: len(keep)], pos0[keep])
    np.testing.assert_array_equal(quat[: len(keep)], quat0[keep])
    np.testing.assert_array_equal(vel[: len(keep)], vel0[keep])
    np.testing.assert_array_equal(avel[: len(keep)], avel0[keep])
    np.testing.assert_array_equal(pos[len(keep) :], np.array([c.position for c in kids]).astype(np.float32))
    assert not vel[len(keep) :].any() and not avel[len(keep) :].any()
    np.testing.assert_array_equal(sim.model.body_key[NWALLS:], t.ids)
    # warm start: none carried across the rebuild
    from nscd.solver import _EMPTY

    assert not sim.solver.prev_impulse.numpy().any()
    assert (sim.solver.table_key.numpy() == _EMPTY).all()

    # the same simulation built from scratch, every hull by the code before the batch
    fresh = _fresh_copy(
        sim,
        monkeypatch,
        np.r_[pos0[keep], [c.position for c in kids]],
        np.r_[quat0[keep], [c.orientation for c in kids]],
        np.r_[vel0[keep], np.zeros((len(kids), 3))],
        np.r_[avel0[keep], np.zeros((len(kids), 3))],
    )
    _assert_same(_model_arrays(sim.model), _model_arrays(fresh.model), "model")
    for k in BODY_FIELDS:
        np.testing.assert_array_equal(getattr(fresh.bodies, k), getattr(t, k), err_msg=k)
    for row in range(len(t)):
        for (_v, h), (_v2, h2) in zip(t.hulls[row] or [], fresh.bodies.hulls[row] or []):
            _assert_same(vars(h), vars(h2), f"hull of row {row}")
    _assert_same(sim._solver_state(), fresh._solver_state(), "warm start")
    for s_a, s_b in ((sim.state_in, fresh.state_in), (sim.state_out, fresh.state_out)):
        for k in ("body_q", "body_v", "body_w", "body_f"):
            assert getattr(s_a, k).numpy().tobytes() == getattr(s_b, k).numpy().tobytes(), k
    # and they step alike
    for _ in range(5):
        for s in (sim, fresh):
            s.set_wall_velocities(np.zeros(NWALLS))
            s.step()
    for k in ("body_q", "body_v", "body_w"):
        assert getattr(sim.state, k).numpy().tobytes() == getattr(fresh.state, k).numpy().tobytes(), k
    assert sim.contacts_numpy()["count"] == fresh.contacts_numpy()["count"]
    _assert_same(sim.snapshot()["solver"], fresh.snapshot()["solver"], "warm start after steps")


def test_replace_bodies_errors_leave_the_table(device):
    rng = np.random.default_rng(8)
    sim = _sim(device, rng)
    n = len(sim.bodies)
    with pytest.raises(KeyError, match="no body with id 9999"):
        sim.replace_bodies({9999: []})
    with pytest.raises(TypeError, match="NewBody"):
        sim.replace_bodies({int(sim.bodies.ids[0]): [object()]})
    assert len(sim.bodies) == n
    assert sim.replace_bodies({}) == {} and len(sim.bodies) == n
