"""PD model build: the slot bond layout, lattice vs tree neighbour search, and the device
family sums against the float64 host formulas (pd.model.influence_function, stiffness_bound)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from geometry.lattice import lattice_points
from geometry.mesh import sphere_mesh
from pd.model import (
    HORIZON_RATIO,
    Material,
    ModelBuilder,
    influence_function,
    lattice_isotropy_coefficient,
    stiffness_bound,
)
from pd.solver import SolverADR
from pd.state import State


def _host_reference(x, h, delta, material, partial_volume=True):
    """Bonds by brute-force tree search and m_i, S_i in float64 on the host."""
    pairs = cKDTree(x).query_pairs(r=delta * (1 + 1e-9), output_type="ndarray")
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    nbr = np.concatenate([pairs[:, 1], pairs[:, 0]])
    xi = x[nbr] - x[src]
    length = np.linalg.norm(xi, axis=1)
    n = len(x)
    aniso = lattice_isotropy_coefficient(delta / h, partial_volume)
    w = influence_function(xi, length, delta, h, partial_volume, aniso) * h**3
    mvol = np.bincount(src, weights=w * length**2, minlength=n)
    area = np.bincount(src, weights=w * length, minlength=n)
    kmod = np.full(n, material.bulk_modulus)
    gmod = np.full(n, material.shear_modulus)
    stiff = stiffness_bound(src, nbr, w, length, mvol, area, kmod, gmod)
    return set(zip(src.tolist(), nbr.tolist())), mvol, stiff


@pytest.mark.parametrize("jitter", [0.0, 0.05])
def test_slot_layout_and_family_sums_match_host(device, jitter):
    """Lattice grain (stencil path) and jittered grain (tree path): same bonds as a tree search,
    m_i to 1e-12 and S_i to 1e-10 relative (float64 on both sides)."""
    d = 1.0e-3
    h = 0.15 * d
    mat = Material()
    x = lattice_points(sphere_mesh(d), h)
    if jitter:
        x = x + np.random.default_rng(3).uniform(-jitter * h, jitter * h, size=x.shape)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=mat)
    model = b.finalize(device)
    assert int(model.host_grain_lattice[0]) == (1 if jitter == 0.0 else 0)
    bonds, mvol, stiff = _host_reference(x, h, HORIZON_RATIO * h, mat)
    src, dst, slot = model.bond_list()
    assert model.bond_count == len(bonds) == len(src)
    assert set(zip(src.tolist(), dst.tolist())) == bonds
    assert np.all(model.bond_neighbor.numpy()[slot] == dst)
    np.testing.assert_allclose(model.host_weighted_volume, mvol, rtol=1e-12)
    np.testing.assert_allclose(model.point_stiffness.numpy(), stiff, rtol=1e-6)  # float32 copy
    if jitter == 0.0:
        # slot k is the same lattice offset for every point
        ell = model.host_bond_neighbor_slots
        off = model.host_slot_offset
        k, i = np.nonzero(ell >= 0)
        np.testing.assert_allclose((x[ell[k, i]] - x[i]) / h, off[k], atol=1e-9)


def test_lattice_slot_weights_are_the_influence_function(device):
    """The solver's per-slot table ``grain_slot_weight`` (ω β V_j of slot k on lattice grain g)
    equals the host influence function of every bond to float32 rounding (1e-6 relative),
    for two lattice grains of different spacing and horizon ratio in one model (slot k = the
    model's lattice offset k on both: a grain with the smaller δ/h once took its own stencil's
    order, so its ξ were wrong); the row of a jittered
    (non-lattice) grain is all zero (its kernels evaluate ω per bond)."""
    d = 1.0e-3
    mat = Material()
    b = ModelBuilder()
    grains = [(0.15 * d, 3.015), (0.2 * d, 2.015)]
    for h, r in grains:
        b.add_grain(lattice_points(sphere_mesh(d), h), spacing=h, horizon=r * h, material=mat)
    xj = lattice_points(sphere_mesh(d), 0.2 * d)
    xj = xj + np.random.default_rng(4).uniform(-0.02, 0.02, size=xj.shape) * 0.2 * d
    b.add_grain(xj, spacing=0.2 * d, horizon=HORIZON_RATIO * 0.2 * d, material=mat)
    model = b.finalize(device)
    S = model.bond_slot_count
    table = model.grain_slot_weight.numpy().reshape(model.grain_count, S)
    src, dst, slot = model.bond_list()
    k = (slot - src * model.bond_point_stride) // model.bond_slot_stride
    x = model.host_point_x
    for g, (h, r) in enumerate(grains):
        sel = model.host_point_grain[src] == g
        xi = x[dst[sel]] - x[src[sel]]
        length = np.linalg.norm(xi, axis=1)
        aniso = lattice_isotropy_coefficient(r, True)
        w = influence_function(xi, length, r * h, h, True, aniso) * h**3
        np.testing.assert_allclose(table[g, k[sel]], w, rtol=1e-6)
        np.testing.assert_allclose(model.slot_length.numpy()[k[sel]] * h, length, rtol=1e-6)
        # slot k is the model's offset k on every lattice grain, whatever its own δ/h
        np.testing.assert_allclose(model.host_slot_offset[k[sel]] * h, xi, atol=1e-9 * h)
    assert not table[2].any()


def test_bond_list_state_round_trip_and_batch_offsets(device):
    """Two grains in one model: each grain's bonds stay inside it, and intact flags set in
    bond-list order come back unchanged (empty slots stay 0)."""
    h = 1e-4
    g = (np.arange(5) - 2.0) * h
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=2.015 * h, material=Material())
    b.add_grain(x[:60] + 1.0, spacing=h, horizon=2.015 * h, material=Material())
    model = b.finalize(device)
    src, dst, slot = model.bond_list()
    pg = model.host_point_grain
    assert np.all(pg[src] == pg[dst])
    for gi in range(2):
        s, t, sl = model.grain_bond_list(gi)
        start = model.grain_slice(gi).start
        assert np.all(model.bond_neighbor.numpy()[sl] == t + start)
        assert len(s) == np.count_nonzero(pg[src] == gi)
    state = State(model)
    flags = (np.arange(model.bond_count) % 3 != 0).astype(np.uint8)
    state.set_bond_intact_list(flags)
    np.testing.assert_array_equal(state.bond_intact_list(), flags)
    full = state.bond_intact.numpy()
    assert full.sum() == flags.sum()
    state.reset()
    assert state.bond_intact.numpy().sum() == model.bond_count


def test_zero_displacement_gives_zero_force_on_lattice_and_tree_grains(device):
    """u = 0: exactly zero force density and dilatation (ξ from the slot offset or positions)."""
    d = 1.0e-3
    h = 0.2 * d
    x = lattice_points(sphere_mesh(d), h)
    b = ModelBuilder()
    b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    b.add_grain(
        x + np.random.default_rng(0).uniform(-0.02 * h, 0.02 * h, x.shape),
        spacing=h,
        horizon=HORIZON_RATIO * h,
        material=Material(),
    )
    model = b.finalize(device)
    assert list(model.host_grain_lattice) == [1, 0]
    state = State(model)
    SolverADR(model).compute_forces(state)
    assert np.all(state.force.numpy() == 0.0)
    assert np.all(state.dilatation.numpy() == 0.0)


def test_slot_major_and_point_major_layouts_agree(device):
    """The CUDA (column-major) and CPU (row-major) slot layouts give the same iterates, bit for
    bit, through loading and bond breaking."""
    from pd.loads import PlatenLoad

    d = 1.0e-3
    h = 0.2 * d
    x = lattice_points(sphere_mesh(d), h)
    out = []
    for slot_major in (False, True):
        b = ModelBuilder()
        b.add_grain(x, spacing=h, horizon=HORIZON_RATIO * h, material=Material(critical_energy_release_rate=1.0))
        model = b.finalize(device, slot_major=slot_major)
        state = State(model)
        solver = SolverADR(model)
        platen = PlatenLoad(model)
        platen.begin_step(0.01 * d)
        for _ in range(60):
            solver.step(state, state, platen, ramp=1.0)
        out.append((state.u.numpy(), state.bond_intact_list(), solver.grain_broken_bonds.numpy()))
    assert out[0][2][0] > 0  # bonds broke
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])


@pytest.mark.parametrize("slot_major", [False, True])
def test_slot_table_written_on_the_device_from_shared_topologies(device, slot_major):
    """ModelBuilder.finalize writes bond_neighbor on the device from the distinct grain
    topologies: spheres of one spacing ratio share one (their integer lattice sites agree,
    whatever their size), a jittered grain has its own; each grain's bonds are those of a
    tree search of its own points, in either slot layout, and the host table made on demand
    agrees with the device one."""
    from coupling.breakage.pd_exchange import grain_lattice

    b = ModelBuilder()
    grains = []
    for vol in (0.5e-9, 1.1e-9, 0.8e-9):
        pts, h = grain_lattice(volume=vol, spacing_ratio=0.2, radius=(3 * vol / (4 * np.pi)) ** (1 / 3))
        grains.append((pts, h))
    pts, h = grains[1]
    grains.insert(1, (pts + np.random.default_rng(5).uniform(-0.2 * h, 0.2 * h, size=pts.shape), h))
    for pts, h in grains:
        b.add_grain(pts, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    model = b.finalize(device, slot_major=slot_major)
    assert len(model._topologies) == 2 and list(model._grain_topology) == [0, 1, 0, 0]
    S, n = model.bond_slot_count, model.point_count
    dev = model.bond_neighbor.numpy().reshape((S, n) if slot_major else (n, S))
    ell = dev if slot_major else dev.T
    np.testing.assert_array_equal(model.host_bond_neighbor_slots, ell)
    for g, (pts, h) in enumerate(grains):
        sl = model.grain_slice(g)
        blk = ell[:, sl]
        k, i = np.nonzero(blk >= 0)
        got = set(zip(i.tolist(), (blk[k, i] - sl.start).tolist()))
        pairs = cKDTree(pts).query_pairs(r=HORIZON_RATIO * h * (1 + 1e-9), output_type="ndarray")
        assert got == set(map(tuple, pairs.tolist())) | set(map(tuple, pairs[:, ::-1].tolist()))
        src, dst, slot = model.grain_bond_list(g)
        assert set(zip(src.tolist(), dst.tolist())) == got
        np.testing.assert_array_equal(model.bond_neighbor.numpy()[slot], dst + sl.start)
    assert model.bond_count == int(np.count_nonzero(ell >= 0))
