"""A small crushable true triaxial run (configs/triaxial_crush_small.toml, fewer grains and a
shorter shear for CI) against its non-crushable (NC) twin sheared from the same specimen:
grains break, the number of bodies grows, mass is kept (bodies + fines), εv is more
contractive than the NC twin's, the summary reports the breakage ratio, εv puts the removed
fines back, and b holds within 0.02 after 2 % over the rows of shear."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from coupling.jobs.run import run_scene
from coupling.sim.scene import load_scene

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("crush_triaxial")

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "triaxial_crush_small.toml"
GRAINS = 80
STRAIN = 0.04
#: CI-size departures from the config (which already departs from the paper, see its header):
#: screenings every 100 steps with 50 relaxation steps, at most 1 PD analysis each (the config's PD settings: fewer ADR
#: iterations per load step leave the grains damaged but whole). The unbalanced-force limit
#: is the paper's 0.02 (system ratios 0.008-0.028 at the screenings of this run since the
#: ratio counts only contacts carrying force).
CRUSHING_CI = {"screening_interval_steps": 100, "relax_steps": 50, "max_candidates": 1}
PD_CI = {}


@pytest.fixture(scope="module")
def twin_runs(tmp_path_factory):
    base = load_scene(CONFIG)
    base.specimen.count = GRAINS
    base.triaxial.target_strain = STRAIN
    base.output.snapshot_steps = 2000
    base.crushing.update(CRUSHING_CI)
    base.pd.update(PD_CI)
    out = tmp_path_factory.mktemp("crush")
    crush = run_scene(base, out_dir=out / "crush", progress=False)
    nc = dataclasses.replace(
        base,
        name="nc_twin",
        effects=["friction", "servo_walls"],
        crushing={},
        pd={},
        specimen=dataclasses.replace(base.specimen, file=str(out / "crush" / "specimen.h5")),
    )
    nc_summary = run_scene(nc, out_dir=out / "nc", progress=False)
    return crush, nc_summary, out


def test_crushable_run_breaks_grains(twin_runs):
    crush, nc, out = twin_runs
    assert crush["finished"] and nc["finished"]
    assert crush["crushing_events"] > 0
    assert crush["bodies_end"] > GRAINS and nc["particles"] == GRAINS
    assert crush["breakage_ratio"] == pytest.approx(crush["children_created"] / crush["broken_grains"])
    assert crush["breakage_ratio"] >= 2.0
    assert crush["volume_gap_sum_m3"] >= 0.0
    with h5py.File(out / "crush" / "run.h5", "r") as f:
        ev = f["events"]["breakage"]
        n = int(ev.attrs["rows"])
        assert n == crush["crushing_events"]
        assert float(ev["volume_gap"][:n].sum()) == pytest.approx(crush["volume_gap_sum_m3"], rel=1e-12)
        # every child's G_c follows eq. 4 from its parent
        for pv, pg, vols, gcs in zip(
            ev["parent_volume"][:n], ev["parent_gc"][:n], ev["child_volumes"][:n], ev["child_gc"][:n]
        ):
            v = np.array(json.loads(vols))
            np.testing.assert_allclose(json.loads(gcs), pg * (v / pv) ** (-2 / 3.1), rtol=1e-12)
        # mass: bodies at the end + fines = the initial specimen
        snaps = sorted(f["snapshots"], key=int)
        m0 = f["snapshots"][snaps[0]]["bodies"]["mass"][()].sum()
        m1 = f["snapshots"][snaps[-1]]["bodies"]["mass"][()].sum()
        assert (m1 + crush["fines_mass_kg"]) / m0 == pytest.approx(1.0, rel=1e-9)
        assert np.all(np.isfinite(f["snapshots"][snaps[-1]]["bodies"]["position"][()]))


def test_crushable_is_more_contractive_than_nc_twin(twin_runs):
    crush, nc, _out = twin_runs
    # contraction positive: crushing (void filling by fragments) gives a larger eps_v
    assert crush["final_eps_v"] > nc["final_eps_v"]


def test_volumetric_strain_puts_the_removed_fines_back(twin_runs):
    from coupling.io.records import read_series

    crush, nc, out = twin_runs
    s = read_series(out / "crush" / "run.h5")
    V = s["Lx"] * s["Ly"] * s["Lz"]
    # fines_volume: the solid volume removed so far, the events' fines summed
    with h5py.File(out / "crush" / "run.h5", "r") as f:
        ev = f["events"]["breakage"]
        n = int(ev.attrs["rows"])
        fines_total = float(ev["fines_volume"][:n].sum())
        first_step = float(ev["step"][0])
    assert fines_total > 0 and s["fines_volume"][-1] == pytest.approx(fines_total, rel=1e-9)
    assert np.all(s["fines_volume"][s["step"] < first_step] == 0) and np.all(np.diff(s["fines_volume"]) >= 0)
    # eps_v_corrected = ln(V0 / (V + V_f)) = ln(V0/V) - ln(1 + V_f/V); raw eps_v = ln(V0/V) kept
    np.testing.assert_allclose(s["eps_v_corrected"], s["eps_v"] - np.log1p(s["fines_volume"] / V), rtol=0, atol=1e-12)
    assert s["eps_v_corrected"][-1] < s["eps_v"][-1]
    assert crush["final_eps_v"] == s["eps_v_corrected"][-1] and crush["final_eps_v_raw"] == s["eps_v"][-1]
    # the NC twin removes nothing: both measures are one
    t = read_series(out / "nc" / "run.h5")
    assert np.all(t["fines_volume"] == 0) and np.array_equal(t["eps_v_corrected"], t["eps_v"])


def test_b_held_after_2pct_in_the_crushable_run(twin_runs):
    crush, nc, out = twin_runs
    from coupling.io.records import read_series

    s = read_series(out / "crush" / "run.h5")
    assert np.any((s["held"] > 0) & (s["eps1"] >= 0.02))  # relaxation rows after 2 %: left out of b
    for summary in (crush, nc):
        assert summary["max_b_deviation_after_2pct"] <= 0.02
        assert summary["max_sigma3_deviation_after_2pct"] <= 0.02
    assert crush["max_sigma2_error_held_after_2pct"] <= 0.005
