"""pd.loads: the moment form of the load balancing equals the per-point lstsq form it replaced,
and grouped uploads (assign_ranges, PointForceLoad.set_grain_densities) equal per-grain ones."""

from __future__ import annotations

import numpy as np
import pytest

from pd.loads import assign_ranges, balancing_density, balancing_matrix, homogeneous, load_resultants, volume_moments


def _lstsq_balancing(x, vol, dens):
    """The per-point form (r = x − x̄ first, J α = −t by np.linalg.lstsq at rcond 1e-10)."""
    vol = np.broadcast_to(np.asarray(vol, dtype=np.float64), (len(x),))
    mass = vol.sum()
    r = x - (vol @ x) / mass
    bv = dens * vol[:, None]
    t = np.cross(r, bv).sum(axis=0)
    J = np.einsum("i,ij,ik->jk", vol, r, r)
    J = np.eye(3) * np.trace(J) - J
    alpha = np.linalg.lstsq(J, -t, rcond=1e-10)[0]
    return -bv.sum(axis=0) / mass + np.cross(alpha, r)


def _random_load(rng, n, offset):
    x = rng.normal(size=(n, 3)) * 1e-3 + offset
    b = np.zeros((n, 3))
    k = rng.choice(n, size=min(n, 12), replace=False)
    b[k] = rng.normal(size=(len(k), 3)) * 1e9
    return x, b


@pytest.mark.parametrize("offset", [0.0, 2e-3])
def test_balancing_density_matches_lstsq(rng, offset):
    for trial in range(50):
        n = int(rng.integers(4, 300))
        x, b = _random_load(rng, n, offset)
        vol = 1e-9 if trial % 2 else rng.uniform(0.5, 2.0, n) * 1e-9
        ref = _lstsq_balancing(x, vol, b)
        got = balancing_density(x, vol, b)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
        e = (b + got) * np.broadcast_to(vol, (n,))[:, None]
        scale = np.abs(b * np.broadcast_to(vol, (n,))[:, None]).sum()
        assert np.abs(e.sum(axis=0)).max() < 1e-13 * scale
        assert np.abs(np.cross(x - x.mean(axis=0), e).sum(axis=0)).max() < 1e-13 * scale * 1e-3


def test_balancing_collinear_points_pseudo_inverse():
    # no inertia about the line: lstsq's minimum-norm solution leaves that rotation out
    x = np.zeros((10, 3))
    x[:, 0] = np.arange(10) * 1e-3
    b = np.zeros((10, 3))
    b[0] = [0, 1, 0]
    b[9] = [0, 0, 1]
    np.testing.assert_allclose(balancing_density(x, 1e-9, b), _lstsq_balancing(x, 1e-9, b), rtol=0, atol=1e-14)
    one = np.zeros((1, 3))
    np.testing.assert_allclose(balancing_density(one, 1e-9, [[1.0, 2.0, 3.0]]), [[-1.0, -2.0, -3.0]])


def test_batched_balancing_equals_one_at_a_time(rng):
    """A stack of sets in one balancing_matrix call: each set's A as alone, A x̃ the lstsq form."""
    sets = [_random_load(rng, int(rng.integers(5, 200)), 0.0) for _ in range(7)]
    H = [volume_moments(homogeneous(x), 1e-9) for x, _b in sets]
    L = [load_resultants(x, 1e-9, b) for x, b in sets]
    A = balancing_matrix(np.array(H), *(np.array(v) for v in zip(*L)))
    for k, (x, b) in enumerate(sets):
        one = balancing_matrix(H[k], *L[k])
        np.testing.assert_allclose(A[k], one, rtol=0, atol=1e-14 * np.abs(one).max())
        np.testing.assert_allclose(
            (A[k] @ homogeneous(x)).T, _lstsq_balancing(x, 1e-9, b), rtol=0, atol=1e-12 * np.abs(b).max()
        )


def test_moments_and_resultants():
    x = np.array([[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]])
    H = volume_moments(homogeneous(x), [1.0, 2.0, 0.0])  # the third point has no volume
    np.testing.assert_allclose(H, [[1, 0, 0, 1], [0, 8, 0, 4], [0, 0, 0, 0], [1, 4, 0, 3]])
    F, T = load_resultants(x, 2.0, [[0, 1.0, 0], [0, 0, 0], [1.0, 0, 0]], origin=[0, 0, 1.0])
    np.testing.assert_allclose(F, [2, 2, 0])
    np.testing.assert_allclose(T, np.cross([1, 0, -1.0], [0, 2, 0]) + np.cross([0, 0, 2.0], [2, 0, 0]))


def test_assign_ranges_groups_close_ranges(device):
    import warp as wp

    src = np.arange(100, dtype=np.float32)
    dst = wp.zeros(100, dtype=wp.float32, device=device)
    # [0,10) and [12,20) are 2 apart: one copy; [60,70) is 40 further: a second copy
    assert assign_ranges(dst, src, [12, 0, 60], [20, 10, 70], max_gap=5) == 2
    got = dst.numpy()
    on = np.zeros(100, dtype=bool)
    on[0:20] = on[60:70] = True  # the gap [10,12) travels too
    np.testing.assert_array_equal(got[on], src[on])
    assert np.all(got[~on] == 0)
    assert assign_ranges(dst, src, [], []) == 0
    assert assign_ranges(dst, src, [0, 50], [10, 60], max_gap=0) == 2
    assert assign_ranges(dst, src, [0, 2], [10, 5], max_gap=0) == 1  # nested


def test_set_grain_densities_equals_one_by_one(device, rng):
    from pd.loads import PointForceLoad
    from pd.model import Material, ModelBuilder

    builder = ModelBuilder()
    for k in range(5):
        g = np.stack(np.meshgrid(*[np.arange(3 + k % 2) * 1e-4] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        builder.add_grain(g, spacing=1e-4, horizon=3.015e-4, material=Material())
    model = builder.finalize(device)
    a, b = PointForceLoad(model), PointForceLoad(model)
    grains = [3, 0, 4]
    dens = [rng.normal(size=(model.grain_slice(g).stop - model.grain_slice(g).start, 3)) for g in grains]
    assert a.set_grain_densities(grains, dens) == 1  # small grains: one copy
    for g, d in zip(grains, dens):
        b.set_grain_density(g, d)
    np.testing.assert_array_equal(a.host_density, b.host_density)
    np.testing.assert_array_equal(a.force.numpy(), b.force.numpy())
    np.testing.assert_array_equal(a.force.numpy(), a.host_density.astype(np.float32))
