"""True triaxial constant-b shear of a small non-crushable specimen (paper settings).

One specimen of 120 grains (σ3 = 1.5 MPa, frictionless preparation) is consolidated once and
sheared at b = 0, 0.5 and 1 to 3.5 % axial strain with μ = 0.3, walls frictionless,
dt = 1e-5 s, ρ = 79 500 kg/m³, platen 0.05 m/s. Checks: b within ±0.02 of target and σ3
within ±2 % after 2 % strain (output-interval averages); wall and contact (eq. 15) stresses
agree within 3 %; inertia number (eq. 7) reported and < 2.5e-3; a run resumed from a
snapshot ends in exactly the state of the uninterrupted run (CPU, fixed seed).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from coupling.io.records import read_series, read_snapshot
from coupling.jobs.run import run_scene
from coupling.sim.scene import scene_from_dict
from coupling.triaxial.specimen import prepare_specimen, save_specimen

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("triaxial")


def _scene(b, specimen_file="", **tri):
    return scene_from_dict(
        {
            "name": f"t_b{b}",
            "seed": 4,
            "specimen": {
                "count": 120,
                "min_consolidation_steps": 200,
                "max_consolidation_steps": 8000,
                "file": specimen_file,
            },
            "nscd": {"iterations": 300},
            "triaxial": {"sigma3": 1.5e6, "b": b, "platen_velocity": 0.05, "target_strain": 0.035, **tri},
            "output": {"interval_steps": 50, "snapshot_steps": 100},
        }
    )


@pytest.fixture(scope="module")
def specimen_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("specimen")
    sp = prepare_specimen(_scene(0.5), out_dir=None)
    return str(save_specimen(d / "specimen.h5", sp))


@pytest.fixture(scope="module")
def runs(specimen_file, tmp_path_factory):
    out = {}
    for b in (0.0, 0.5, 1.0):
        d = tmp_path_factory.mktemp(f"b{b}")
        summary = run_scene(_scene(b, specimen_file), out_dir=d, progress=False)
        out[b] = (summary, read_series(d / "run.h5"))
    return out


@pytest.mark.parametrize("b", [0.0, 0.5, 1.0])
def test_b_and_sigma3_held_after_2_percent(runs, b):
    summary, s = runs[b]
    assert summary["finished"] and summary["final_axial_strain"] >= 0.035
    after = (s["eps1"] >= 0.02) & (s["steps_averaged"] == 50)
    assert after.sum() >= 3
    assert np.max(np.abs(s["b"][after] - b)) <= 0.02
    assert np.max(np.abs(s["sigma3"][after] / 1.5e6 - 1.0)) <= 0.02
    assert summary["max_b_deviation_after_2pct"] <= 0.02
    assert summary["max_sigma3_deviation_after_2pct"] <= 0.02
    # the specimen is being sheared: σ1 well above σ3
    assert np.all(s["sigma1"][after] > 1.5 * 1.5e6)


@pytest.mark.parametrize("b", [0.0, 0.5, 1.0])
def test_wall_and_contact_stresses_agree(runs, b):
    """Christoffersen σ_ii (eq. 15) vs wall stresses, both sampled every 5 steps and averaged
    over each output interval, after 1 % strain (past the platen's start-up transient)."""
    _, s = runs[b]
    rows = s["eps1"] >= 0.01
    assert rows.sum() >= 4
    for wall, cont in (
        ("sigma_xx_wall_sampled", "sigma_xx_contact"),
        ("sigma_yy_wall_sampled", "sigma_yy_contact"),
        ("sigma_zz_wall_sampled", "sigma_zz_contact"),
    ):
        rel = np.abs(s[cont][rows] / s[wall][rows] - 1.0)
        assert rel.max() < 0.03, (wall, rel.max())


def test_inertia_number_reported_and_quasi_static(runs):
    for b, (summary, s) in runs.items():
        I = s["inertia_number"]
        assert np.all(np.isfinite(I)) and I.max() < 2.5e-3
        # eq. 7 by hand: I = (v/H) d / sqrt(σ3/ρ)
        assert I[-1] == pytest.approx(0.05 / s["Lz"][-1] * 1.0e-3 / np.sqrt(1.5e6 / 79500.0), rel=1e-9)
        assert summary["inertia_number"] < 2.5e-3


def test_strain_measures(runs):
    _, s = runs[0.5]
    H0 = s["Lz"][0] * np.exp(s["eps1"][0])
    assert np.allclose(s["eps1"], np.log(H0 / s["Lz"]), rtol=1e-9)
    V = s["Lx"] * s["Ly"] * s["Lz"]
    V0 = V[0] * np.exp(s["eps_v"][0])
    assert np.allclose(s["eps_v"], np.log(V0 / V), rtol=1e-9, atol=1e-12)
    assert np.all(s["void_ratio"] > 0.3) and np.all(s["Z"] > 2.0)


def test_restart_from_snapshot_continues_the_same_run(runs, specimen_file, tmp_path):
    """Stop after 150 steps (last snapshot at step 100), resume: the same final state, bit for
    bit, as the uninterrupted b = 0.5 run of the ``runs`` fixture (same scene, same specimen)."""
    full = runs[0.5][0]
    part = run_scene(_scene(0.5, specimen_file), out_dir=tmp_path / "cut", progress=False, max_steps=150)
    assert not part["finished"]
    resumed = run_scene(_scene(0.5, specimen_file), out_dir=tmp_path / "cut", resume=True, progress=False)
    assert resumed["finished"] and resumed["steps"] == full["steps"]
    a = read_snapshot(full["output"])
    c = read_snapshot(tmp_path / "cut" / "run.h5")
    assert a["attrs"]["step"] == c["attrs"]["step"]
    for key in ("position", "velocity", "orientation", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], c["bodies"][key]), key
    sa = read_series(full["output"])
    sc_ = read_series(tmp_path / "cut" / "run.h5")
    assert np.array_equal(sa["step"], sc_["step"])
    assert np.array_equal(sa["sigma1"], sc_["sigma1"]) and np.array_equal(sa["b"], sc_["b"])


def test_summary_names_the_output(runs, tmp_path):
    summary, _ = runs[0.5]
    assert summary["output"].endswith("run.h5") and summary["particles"] == 120
    json.dumps(summary)


def test_servo_sigma1_passes_the_quasi_static_rise_and_caps_a_jam_spike():
    """coupling.triaxial.protocol.servo_sigma1: a platen stress rising from σ3 to 2.3 σ3 over 400 steps
    with ±15 % step-to-step scatter passes unchanged (cap never reached); the jam spike seen
    at b = 1 in a 300-grain box (3.1 → 33.7 MPa in 14 steps, docs/triaxial.md) is held
    below 1.5 × its 50-step average, which itself creeps up 1 % a step: the y walls see at most
    1.7 × the pre-spike 3.1 MPa instead of 33.7 MPa."""
    from coupling.triaxial.protocol import SPIKE_CAP, servo_sigma1

    s3 = 1.5e6
    rng = np.random.default_rng(2)
    slow = s3
    for k in range(400):
        s1 = s3 * (1.0 + 1.3 * k / 400) * (1.0 + rng.uniform(-0.15, 0.15))
        out, slow = servo_sigma1(s1, slow, s3)
        assert out == s1
    slow = 3.1e6
    followed = []
    for s1 in np.linspace(3.1e6, 33.7e6, 14):
        out, slow = servo_sigma1(s1, slow, s3)
        followed.append(out)
    assert followed[1] == (1 + SPIKE_CAP) * 3.1e6
    assert max(followed) < 1.7 * 3.1e6
