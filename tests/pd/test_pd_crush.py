"""Sphere crushed between platens (batched PD crushing procedure)."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.lattice import lattice_points
from geometry.mesh import sphere_mesh
from pd.crushing import CrushOptions, crush_grains
from pd.model import HORIZON_RATIO, Material, ModelBuilder
from pd.solver import ADROptions

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("pd_crush")

D = 1.7e-3


def _model(device, gcs, ratio):
    h = ratio * D
    pts = lattice_points(sphere_mesh(D), h)
    b = ModelBuilder()
    for gc in gcs:
        b.add_grain(pts, spacing=h, horizon=HORIZON_RATIO * h, material=Material(critical_energy_release_rate=gc))
    return b.finalize(device)


ADR = ADROptions(breaking="iteration", strength_scatter=0.05)
OPTS = CrushOptions(platen_step_ratio=2.0e-4, failure_drop=0.5, no_fail_depth=0.0)


@pytest.fixture(scope="module")
def crushed_pair():
    """G_c and 4 G_c crushed in ONE batch (0.11 d lattice, 360 points each)."""
    import warp as wp

    wp.init()
    model = _model("cpu", [30.0, 120.0], 0.11)
    res, state, info = crush_grains(model, adr=ADR, options=OPTS)
    return model, res, state


def test_peak_force_scales_with_sqrt_gc(crushed_pair):
    _, res, _ = crushed_pair
    assert all(r.failed for r in res)
    ratio = res[1].peak_force / res[0].peak_force
    assert ratio == pytest.approx(2.0, rel=0.15)


def test_crush_no_nan_and_volume_conserved(crushed_pair):
    model, res, state = crushed_pair
    assert np.all(np.isfinite(state.u.numpy()))
    for g, r in enumerate(res):
        assert np.all(np.isfinite(r.force)) and r.peak_force > 0
        fr = r.fragments
        assert fr.grain_volume == pytest.approx(model.grain_volume(g), rel=1e-12)
        assert (fr.fragment_volumes.sum() + fr.fines_volume) == pytest.approx(fr.grain_volume, rel=1e-9)
        # the force–closure curve rises, peaks, then drops below half the peak
        k = int(np.argmax(r.force))
        assert k > 2 and r.force[-1] < 0.5 * r.peak_force


def test_sphere_breaks_into_2_to_8_major_fragments(device):
    """The main must-show: crushed between platens, the sphere fails (load drop) and, closed on
    past the drop, breaks into 2-8 major fragments (>= 3 % of the volume each); no NaN, volume
    of fragments + fines = PD volume to 1e-9."""
    model = _model(device, [30.0], 0.11)
    res, state, _ = crush_grains(model, adr=ADR, options=CrushOptions(platen_step_ratio=4e-4, failure_drop=0.5))
    r = res[0]
    fr = r.fragments
    assert np.all(np.isfinite(state.u.numpy())) and np.all(np.isfinite(r.force))
    assert r.failed and r.stop_reason == "fragmented"
    assert 2 <= fr.n_fragments <= 8
    assert np.all(fr.fragment_volumes >= 0.03 * fr.grain_volume)
    assert (fr.fragment_volumes.sum() + fr.fines_volume) == pytest.approx(model.grain_volume(0), rel=1e-9)
    # the fragments are real pieces: each is one component of the intact-bond graph and the
    # largest is far from the whole grain
    assert fr.fragment_volumes[0] < 0.9 * fr.grain_volume


def test_without_broken_bond_contact_the_sphere_stays_one_body(device):
    """Control: with broken bonds carrying no compression (broken_contact = 0) the platens
    punch through the crushed contact zone at ~zero force and the sphere stays one body up to
    the strain limit — the contact of broken bonds is what makes the fragments."""
    model = _model(device, [30.0], 0.11)
    adr = ADROptions(breaking="iteration", strength_scatter=0.05, broken_contact=0.0)
    res, _, _ = crush_grains(
        model, adr=adr, options=CrushOptions(platen_step_ratio=4e-4, post_failure_step_factor=5.0, max_strain=0.06)
    )
    assert res[0].failed and res[0].stop_reason == "strain limit"
    assert res[0].fragments.n_fragments == 1


# --- the converged protocol (docs/pd.md, "Fracture model"): shaped platens, no-fail zone,
# flaw field, loading kept on until the grain collapses, crack-band points rejoin fragments
PROTOCOL = CrushOptions(
    stop_on="collapse",
    failure_drop=0.9,
    post_failure_step_factor=1.0,
    max_strain=0.05,
    no_fail_depth=0.25,
    contact_patch_ratio=0.10,
    flaw_amplitude=0.15,
    flaw_length=0.1 * D,
    crushed_damage=0.9,
)


@pytest.fixture(scope="module")
def protocol_pair():
    """G_c and 9 G_c crushed in one batch with the protocol (0.11 d, 360 points each)."""
    import warp as wp

    wp.init()
    model = _model("cpu", [10.0, 90.0], 0.11)
    opts = CrushOptions(**{**PROTOCOL.__dict__, "max_strain": 0.02})  # both fail within 1.1 % closure
    res, state, info = crush_grains(model, adr=ADR, options=opts, surface_radius=0.5 * D)
    return model, res, state


def test_protocol_strength_scales_as_sqrt_gc_over_a_factor_of_9(protocol_pair):
    _, res, _ = protocol_pair
    assert all(r.failed for r in res)
    assert res[1].peak_force / res[0].peak_force == pytest.approx(3.0, rel=0.10)


def test_protocol_volume_conserved_with_fines(protocol_pair):
    model, res, _ = protocol_pair
    for g, r in enumerate(res):
        fr = r.fragments
        assert fr.grain_volume == pytest.approx(model.grain_volume(g), rel=1e-12)
        assert fr.fragment_volumes.sum() + fr.fines_volume == pytest.approx(fr.grain_volume, rel=1e-9)
        assert np.all(fr.point_fragment >= -1) and fr.point_fragment.max() < max(fr.n_fragments, 1)


def test_grain_at_half_its_strength_does_not_break(protocol_pair):
    """Platens stopped where the first grain carried half its crushing force: the grain stays
    whole (a few bonds at the contact may break, under 0.1 % of them, but nothing splits or chips)."""
    import warp as wp

    _, res, _ = protocol_pair
    r = res[0]
    k = int(np.argmax(r.force >= 0.5 * r.peak_force))
    assert 0 < k
    model = _model("cpu", [10.0], 0.11)
    opts = CrushOptions(**{**PROTOCOL.__dict__, "max_strain": r.closure[k] / r.height * (1 - 1e-9)})
    again, state, _ = crush_grains(model, adr=ADR, options=opts, surface_radius=0.5 * D)
    assert again[0].force[-1] == pytest.approx(r.force[k], rel=1e-6)
    assert again[0].force[-1] <= 0.65 * r.peak_force
    assert again[0].broken_bonds[-1] < 1e-3 * model.bond_count
    assert not again[0].failed and not again[0].split
    assert again[0].fragments.n_fragments == 1 and again[0].fragments.fines_volume == 0.0
    wp.synchronize()


def test_a_chip_is_no_failure():
    from pd.crushing import has_split
    from pd.fragments import GrainFragments

    def frags(vols):
        v = np.asarray(vols, dtype=float)
        return GrainFragments(
            grain=0,
            grain_volume=1.0,
            point_fragment=np.zeros(1, int),
            point_component=np.zeros(1, int),
            component_volumes=v,
            fragment_volumes=v,
            fines_volume=1.0 - v.sum(),
            fines_count=0,
        )

    assert not has_split(frags([0.92, 0.05]), 0.1)  # a chip of 5 % (a major fragment by the 3 % rule)
    assert not has_split(frags([0.97]), 0.1)
    assert has_split(frags([0.55, 0.4]), 0.1)
    assert has_split(frags([0.3, 0.3, 0.2, 0.15]), 0.1)
    assert not has_split(frags([0.85, 0.09, 0.04]), 0.1)
