"""coupling.breakage.pd_exchange: the device label propagation and the host scipy components give the
same fragment decisions (the CUDA path, checked here on the CPU)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from coupling.breakage.pd_exchange import analyse_grains, diametral_cases
from geometry.checks import ConfigError
from pd.crushing import GrainAnalysisOptions
from pd.model import Discretisation
from pd.solver import ADROptions


def _options() -> GrainAnalysisOptions:
    """Coarse analyses: h = 0.15 d, 10 N of contact force per load step (1.6e6 N/s × 6.25 µs), 300
    ADR iterations per load step, exact CUDA math (the other settings: the scene's defaults)."""
    return GrainAnalysisOptions(
        discretisation=Discretisation(spacing_ratio=0.15),
        load_step_time=6.25e-6,
        adr=ADROptions(max_iterations=300, break_localisation=0.0, fast_math=False),
    )


def _cases(factors, d=1.0e-3, gc=15.0, E=100.0e9, kappa=1.7):
    return diametral_cases([k * kappa for k in factors], diameter=d, gc=gc, youngs_modulus=E)


def test_device_and_host_components_agree(device):
    kw = dict(options=_options(), device=device)
    out = [analyse_grains(_cases([0.5, 3.0]), labels_on_device=flag, **kw) for flag in (False, True)]
    broken = [[g.broken for g in r.grains] for r in out]
    assert broken[0] == broken[1]
    # the device labelling's sweeps are counted, the host's scipy labels have none
    assert out[0].check_counts["label_sweeps"] == 0 < out[1].check_counts["label_sweeps"]
    assert broken[0][1] and not broken[0][0]  # 3 × the estimate splits, half of it does not
    if device != "cpu":
        # CUDA: float atomics make two runs' break histories differ (an H100 gave 1550 against
        # 1750 iterations, 5 against 2 fragments), so only the decisions above are compared; the
        # labelling itself is compared on one state in tests/pd/test_pd_solver.py
        return
    for a, b in zip(out[0].grains, out[1].grains):
        assert len(a.fragments) == len(b.fragments)
        np.testing.assert_allclose([f.volume for f in a.fragments], [f.volume for f in b.fragments], rtol=1e-12)
    assert out[0].iterations == out[1].iterations


def _old_masked_spread(pts, h, cp, cf, mask, radius, min_points):
    """The spread on a chipped grain as it was done before ContactSpread: the full distance
    matrix, its columns of the piece selected, the k nearest by np.argpartition, then
    self_equilibrate on the piece (0 off it)."""
    from coupling.breakage.pd_exchange import contact_distances2

    d2 = contact_distances2(pts, cp)[:, mask]
    pm = pts[mask]
    dens = np.zeros_like(pm)
    k_min = int(min(max(min_points, 1), len(pm)))
    for row, f in zip(d2, cf):
        sel = np.flatnonzero(row <= radius * radius)
        if sel.size < k_min:
            sel = np.argpartition(row, k_min - 1)[:k_min]
        dens[sel] += f / (sel.size * h**3)
    return dens


def test_contact_spread_on_pieces_equals_fresh_spread(rng):
    """ContactSpread.density on a piece is bit-for-bit the old masked spread (also where a chip
    took every point near a contact: the nearest of the rest), and equilibrated_densities of
    several pieces equals self_equilibrate on each piece to round-off."""
    from coupling.breakage.pd_exchange import (
        ContactSpread,
        contact_distances2,
        equilibrated_densities,
        grain_lattice,
        self_equilibrate,
    )

    spreads, masks, refs = [], [], []
    for k in range(6):
        s = 1 + 0.2 * k
        pts, h = grain_lattice(volume=1e-9 * s, spacing_ratio=0.12, radius=0.62e-3 * s ** (1 / 3))
        cp = pts[rng.choice(len(pts), 4, replace=False)] * 1.05
        cf = rng.normal(size=(4, 3)) * 10.0
        radius = 1.5 * h
        sp = ContactSpread(pts, h**3, cp, cf, radius=radius, min_points=4)
        mask = rng.random(len(pts)) > 0.2 * (k % 3)
        if k == 4:  # a chip took all points near contact 0: its load goes to the nearest of the rest
            mask &= contact_distances2(pts, cp[:1])[0] > (2.5 * h) ** 2
        if k == 5:  # contact 0 on a lattice point whose near shells chipped off: the nearest tie
            cp[0] = pts[np.argmin(np.einsum("ij,ij->i", pts, pts))]
            sp = ContactSpread(pts, h**3, cp, cf, radius=radius, min_points=4)
            mask = contact_distances2(pts, cp[:1])[0] > (1.45 * h) ** 2
        ref = np.zeros_like(pts)
        ref[mask] = _old_masked_spread(pts, h, cp, cf, mask, radius, 4)
        np.testing.assert_array_equal(sp.density(mask), ref)
        np.testing.assert_array_equal(
            sp.density(), _old_masked_spread(pts, h, cp, cf, np.ones(len(pts), bool), radius, 4)
        )
        eq = np.zeros_like(pts)
        eq[mask] = self_equilibrate(pts[mask], h**3, ref[mask])
        spreads.append(sp)
        masks.append(mask)
        refs.append(eq)
    for got, ref in zip(equilibrated_densities(spreads, masks), refs):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    assert equilibrated_densities([], []) == []


def test_bounded_batches_give_the_per_grain_results_of_one_batch():
    """[pd] max_batch_points: candidates run in blocks of at most that many lattice points
    (π/(6 s³) a grain, 155 at s = 0.15); each grain is its own problem, so the per-grain results
    are those of one batch on the CPU, and the totals add up."""
    from coupling.breakage.pd_exchange import analyse_grains_bounded, lattice_points_per_grain

    kw = dict(options=_options(), device="cpu")
    assert lattice_points_per_grain(0.055) == pytest.approx(3147, abs=1)
    cases = _cases([0.5, 3.0, 1.0])
    one = analyse_grains_bounded(cases, **kw)
    blocks = analyse_grains_bounded(cases, max_batch_points=400, **kw)  # 2 grains a block: [2, 1]
    assert [g.body_id for g in blocks.grains] == [0, 1, 2]
    for a, b in zip(one.grains, blocks.grains):
        assert (a.broken, a.iterations, a.load_steps, a.broken_bonds) == (
            b.broken,
            b.iterations,
            b.load_steps,
            b.broken_bonds,
        )
        assert [f.volume for f in a.fragments] == [f.volume for f in b.fragments]
    assert blocks.points == one.points and blocks.bonds == one.bonds
    assert blocks.iterations >= one.iterations  # the blocks run one after another
    # the PD work: each grain's points × its active iterations, the same in blocks
    work = sum(g.points * g.iterations for g in one.grains)
    assert one.active_point_iterations == blocks.active_point_iterations == work > 0
    assert work <= one.points * one.iterations
    # where the time went: every part, none negative, together the batch's wall time (the
    # parts between the timed sections are a few numpy lines); the blocks' parts add up
    from coupling.breakage.pd_exchange import BATCH_TIME_PARTS

    for r in (one, blocks):
        assert tuple(r.time_split) == BATCH_TIME_PARTS
        assert min(r.time_split.values()) >= 0.0 and r.time_split["iterations"] > 0.0
        assert sum(r.time_split.values()) == pytest.approx(r.wall_time, rel=0.05)
    # the checks: one per check_interval (25) iterations or fewer at a load step's end, each of the
    # active grains; the grain that splits (3 × the estimate) lost bonds at some check
    c = one.check_counts
    assert math.ceil(one.iterations / 25) <= c["checks"] <= one.iterations
    assert c["checks"] <= c["grain_checks"] <= 3 * c["checks"]
    assert c["split"] == sum(g.broken for g in one.grains) == 1 and c["grew"] >= 1
    assert blocks.check_counts["split"] == 1
    assert math.ceil(blocks.iterations / 25) <= blocks.check_counts["checks"] <= blocks.iterations


def test_piece_loads_on_the_device_equal_equilibrated_densities(device, rng):
    """PieceLoads (the chip re-spread of a PD batch: contact rows and volume moments kept on the
    host, the balancing body force evaluated on the device) sets the force density that
    equilibrated_densities gives on the same pieces, to float32 round-off, through chips that
    leave a contact's near points alone (moments taken off, rows kept), chips that take them
    (rows found again), a piece that loses every point, and grains without contacts."""
    import warp as wp

    from coupling.breakage.pd_exchange import ContactSpread, PieceLoads, equilibrated_densities, grain_lattice
    from pd.loads import PointForceLoad
    from pd.model import HORIZON_RATIO, Material, ModelBuilder

    lat, spreads = [], []
    b = ModelBuilder()
    for k in range(5):
        s = 1 + 0.25 * k
        pts, h = grain_lattice(volume=1e-9 * s, spacing_ratio=0.12, radius=0.62e-3 * s ** (1 / 3))
        b.add_grain(pts, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
        lat.append((pts, h))
        if k == 3:
            spreads.append(None)  # no contact forces
            continue
        cp = pts[rng.choice(len(pts), 3, replace=False)] * 1.05
        spreads.append(ContactSpread(pts, h**3, cp, rng.normal(size=(3, 3)) * 10.0, radius=1.5 * h, min_points=4))
    model = b.finalize(device)
    for g, (pts, _h) in enumerate(lat):
        np.testing.assert_array_equal(model.host_point_x[model.grain_slice(g)], pts)
    load = PointForceLoad(model)
    pieces = PieceLoads(load, model, spreads)
    masks = [np.ones(len(p), dtype=bool) for p, _h in lat]
    off = np.zeros(model.point_count, dtype=np.uint8)

    def check(grains):
        for g in grains:
            off[model.grain_slice(g)] = ~masks[g]
        pieces.set(grains, [masks[g] for g in grains], wp.array(off, dtype=wp.uint8, device=device))
        got = load.force.numpy()
        for g, (pts, _h) in enumerate(lat):
            ref = np.zeros_like(pts)
            if spreads[g] is not None and masks[g].any():
                ref = equilibrated_densities([spreads[g]], [masks[g]])[0]
            sl = model.grain_slice(g)
            np.testing.assert_allclose(
                got[sl], ref, rtol=0, atol=2e-6 * max(np.abs(ref).max(), 1.0), err_msg=f"grain {g} of {list(grains)}"
            )

    check(range(5))
    far = [
        np.argsort(-np.min([np.einsum("ij,ij->i", p - c, p - c) for c in sp.contact_points], axis=0))
        if sp is not None
        else None
        for sp, (p, _h) in zip(spreads, lat)
    ]
    masks[0][far[0][:7]] = False  # a chip far from every contact: the rows stay, H loses 7 points
    masks[1][far[1][:3]] = False
    rows0 = pieces.rows[0]
    check([0, 1])
    assert pieces.rows[0] is rows0  # the far chip left the contact rows alone: not found again
    near0 = spreads[2].near[spreads[2].near_contact == 0]
    masks[2][near0] = False  # a chip took all of contact 0's near points: the nearest of the rest
    masks[0][far[0][7:20]] = False
    check([2, 0])
    masks[4][:] = False  # the whole piece gone
    check([4, 1])
    # set_grain_densities after a composed set keeps the composed grains (its copies carry gaps)
    load.set_grain_densities([3], [np.ones((len(lat[3][0]), 3))])
    got = load.force.numpy()
    np.testing.assert_allclose(got[model.grain_slice(3)], 1.0)
    ref0 = equilibrated_densities([spreads[0]], [masks[0]])[0]
    np.testing.assert_allclose(got[model.grain_slice(0)], ref0, rtol=0, atol=2e-6 * np.abs(ref0).max())


def test_batch_results_do_not_depend_on_the_candidates_order():
    """analyse_grains orders the grains by load inside (the launches leave out the finished
    ones at the end of the points); each grain is its own problem, so any input order gives
    the same per-grain results on the CPU, bit for bit, in input order."""
    kw = dict(options=_options(), device="cpu")
    cases = _cases([0.5, 3.0, 1.0, 2.0])
    a = analyse_grains(cases, **kw)
    b = analyse_grains(cases[::-1], **kw)
    assert [g.body_id for g in a.grains] == [0, 1, 2, 3] and [g.body_id for g in b.grains] == [3, 2, 1, 0]
    for x, y in zip(a.grains, b.grains[::-1]):
        assert (x.broken, x.iterations, x.load_steps, x.broken_bonds, x.load_factor) == (
            y.broken,
            y.iterations,
            y.load_steps,
            y.broken_bonds,
            y.load_factor,
        )
        assert [f.volume for f in x.fragments] == [f.volume for f in y.fragments]
        np.testing.assert_array_equal(
            np.concatenate([f.points for f in x.fragments] or [np.zeros((0, 3))]),
            np.concatenate([f.points for f in y.fragments] or [np.zeros((0, 3))]),
        )
    assert a.iterations == b.iterations and a.active_point_iterations == b.active_point_iterations
    # the launches covered the active grains, and left out finished ones at the end
    assert a.active_point_iterations <= a.launched_point_iterations < a.points * a.iterations
    assert a.launched_point_iterations == b.launched_point_iterations


def test_after_split_largest_piece_relaxes_at_the_load_reached():
    """after_split = "largest_piece": a split grain's largest piece carries the load reached to
    the end of that load step (the load factor stays the split step's, no further ramp), the
    volume is still all accounted for, and it ends with at least the pieces of "stop"."""
    cases = _cases([3.0])
    stop = analyse_grains(cases, options=_options(), device="cpu")
    go_on = analyse_grains(cases, options=dataclasses.replace(_options(), after_split="largest_piece"), device="cpu")
    a, b = stop.grains[0], go_on.grains[0]
    assert a.broken and b.broken
    assert b.load_factor == pytest.approx(a.load_factor, abs=1e-12) and b.load_factor < 1.0
    assert b.load_steps == a.load_steps
    assert b.iterations >= a.iterations  # the largest piece relaxed on after the split
    assert len(b.fragments) >= len(a.fragments) >= 2
    total = sum(f.volume for f in b.fragments) + b.fines_volume
    assert total == pytest.approx(b.grain_volume, rel=1e-12)
    assert go_on.check_counts["continued"] >= 1 and stop.check_counts["continued"] == 0


def test_after_split_and_crushed_damage_are_checked():
    with pytest.raises(ConfigError, match="after_split"):
        dataclasses.replace(_options(), after_split="all_pieces")
    with pytest.raises(ConfigError, match="crushed_damage"):
        dataclasses.replace(_options(), crushed_damage=0.2)


def test_contact_no_fail_zone_keeps_the_bonds_under_the_contacts():
    """contact_no_fail_ratio: the points within that × δ of a contact point keep their bonds. A
    zone wider than the grain leaves it whole at 3 × its breaking load; one of δ/4 lets it split
    with less of it chipped to fines than without a zone (coarse lattice: 28 % fines → 8 %)."""
    from coupling.breakage.pd_exchange import contact_no_fail_mask

    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    mask = contact_no_fail_mask([(pts, 1.0), (pts, 1.0)], [(np.array([[0.0, 0.0, 0.2]]), None), None], 1.5)
    assert mask.tolist() == [True, True, False, False, False, False]
    cases = _cases([3.0])
    runs = {
        r: analyse_grains(cases, options=dataclasses.replace(_options(), contact_no_fail_ratio=r), device="cpu")
        for r in (0.0, 0.25, 10.0)
    }
    none, quarter, whole = (runs[r].grains[0] for r in (0.0, 0.25, 10.0))
    assert not whole.broken and whole.broken_bonds == 0
    assert len(whole.fragments) == 1 and whole.fines_volume == 0.0
    assert none.broken and quarter.broken and len(quarter.fragments) >= 2
    assert quarter.fines_volume < 0.5 * none.fines_volume
    for g in (none, quarter):
        assert sum(f.volume for f in g.fragments) + g.fines_volume == pytest.approx(g.grain_volume, rel=1e-12)
    with pytest.raises(ConfigError, match="contact_no_fail_ratio"):
        dataclasses.replace(_options(), contact_no_fail_ratio=-1.0)
