"""Rows recorded while the platen is held (the relaxation after a breakage exchange) enter no
strength measure: φ_m (peak, mean after 40 %, the auto rule), η and their peaks and final
values are those of the series without them, in the analysis, the run summary and the figures."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from coupling.jobs.run import summarize
from coupling.post import analysis as an
from coupling.post import figures as fg
from coupling.post import rundata

S3 = 12e6


def _sheared(n=60, strain=0.6):
    """A sheared series: σ1 rising to a peak near 10 %, softening, then steady; b = 0.5."""
    e1 = np.linspace(0.0, strain, n)
    s1 = S3 * (1.0 + 2.0 * (1 - np.exp(-e1 / 0.03)) - 0.6 * np.clip(e1 - 0.1, 0, 0.2) / 0.2)
    s2 = S3 + 0.5 * (s1 - S3)
    return {"eps1": e1, "sigma1": s1, "sigma2": s2, "sigma3": np.full(n, S3)}


def _with_held(base, where, s1_values):
    """``base`` with rows inserted after the rows ``where`` (strain repeated: the platen is
    held), σ1 from ``s1_values`` (a relaxation dip or a spike); ``held`` flags them."""
    out = {k: [] for k in base}
    held = []
    extra = dict(zip(where, s1_values))
    for i in range(base["eps1"].size):
        for k in base:
            out[k].append(base[k][i])
        held.append(0.0)
        if i in extra:
            for s1 in extra[i]:
                out["eps1"].append(base["eps1"][i])
                out["sigma1"].append(s1)
                out["sigma2"].append(S3 + 0.5 * (s1 - S3))
                out["sigma3"].append(S3)
                held.append(1.0)
    out = {k: np.asarray(v, float) for k, v in out.items()}
    out["held"] = np.asarray(held)
    return out


#: held rows: a spike above the peak (before 40 %), dips to σ1 ≈ σ3 after 40 %, a spike at the end
HELD_AT = (8, 45, 59)
HELD_S1 = ([4.5 * S3, 1.02 * S3], [1.05 * S3, 1.01 * S3, 1.1 * S3], [5.0 * S3])


@pytest.fixture
def series():
    base = _sheared()
    return base, _with_held(base, HELD_AT, HELD_S1)


def test_sheared_rows_mask():
    assert an.sheared_rows(None, 3).tolist() == [True, True, True]
    assert an.sheared_rows([0, 1, np.nan, 2], 4).tolist() == [True, False, True, False]
    with pytest.raises(ValueError, match="held has 2 rows, the series 3"):
        an.sheared_rows([0, 1], 3)


@pytest.mark.parametrize("mode", ["auto", "peak", "mean_after"])
def test_held_rows_change_no_friction_angle(series, mode):
    base, held = series
    ref = an.friction_angle_of_run(base["eps1"], base["sigma1"], base["sigma3"], mode=mode)
    got = an.friction_angle_of_run(held["eps1"], held["sigma1"], held["sigma3"], mode=mode, held=held["held"])
    assert got == ref
    # the held rows would move it: the exclusion is what keeps it
    raw = an.friction_angle_of_run(held["eps1"], held["sigma1"], held["sigma3"], mode=mode)
    assert abs(raw[0] - ref[0]) > math.radians(0.5)


def _records(s):
    import coupling.triaxial.measure as M

    n = s["eps1"].size
    inv = [M.stress_invariants(a, b, c) for a, b, c in zip(s["sigma1"], s["sigma2"], s["sigma3"])]
    ser = {
        "eps1": s["eps1"],
        "sigma1": s["sigma1"],
        "sigma2": s["sigma2"],
        "sigma3": s["sigma3"],
        "phi_m": np.array([v["phi_m"] for v in inv]),
        "eta": np.array([v["eta"] for v in inv]),
        "b": np.array([v["b"] for v in inv]),
        "eps_v": np.zeros(n),
        "inertia_number": np.zeros(n),
        "unbalanced": np.zeros(n),
        "step": np.arange(n) * 50.0,
        "steps_averaged": np.full(n, 50.0),
    }
    if "held" in s:
        ser["held"] = s["held"]
    return SimpleNamespace(h5={"series": ser})


def test_held_rows_change_no_summary_measure(series):
    base, held = series
    scene = SimpleNamespace(
        name="t", output=SimpleNamespace(interval_steps=50), triaxial=SimpleNamespace(b=0.5, sigma3=S3)
    )
    ref = summarize(_records(base), scene=scene, wall_time=0.0, grains=1)
    got = summarize(_records(held), scene=scene, wall_time=0.0, grains=1)
    for k in ("peak_phi_m_deg", "final_phi_m_deg", "peak_eta", "final_eta"):
        assert got[k] == ref[k], k
    unflagged = dict(held)
    del unflagged["held"]
    raw = summarize(_records(unflagged), scene=scene, wall_time=0.0, grains=1)
    assert raw["peak_phi_m_deg"] > ref["peak_phi_m_deg"] + 1.0 and raw["final_eta"] != ref["final_eta"]


def _run(s, name):
    ser = {
        "time": np.arange(s["eps1"].size) * 5e-4,
        "axial_strain": s["eps1"],
        "volumetric_strain": np.zeros(s["eps1"].size),
        "sigma1": s["sigma1"],
        "sigma2": s["sigma2"],
        "sigma3": s["sigma3"],
    }
    if "held" in s:
        ser["held"] = s["held"]
    return fg.RunData(name=name, b=0.5, sigma3=S3, crushable=True, series=ser, snapshots=[])


def test_held_rows_change_no_figure_value(series, tmp_path):
    base, held = series
    ref3 = fg.fig03_friction_angle([_run(base, "r")], tmp_path / "a")
    got3 = fg.fig03_friction_angle([_run(held, "r")], tmp_path / "b")
    assert got3.rows[0]["y"] == ref3.rows[0]["y"]
    ref4 = fg.fig04_stress_ratio([_run(base, "r")], tmp_path / "a")
    got4 = fg.fig04_stress_ratio([_run(held, "r")], tmp_path / "b")
    line = [r for r in got4.rows if "held" not in r["series"]]
    apart = [r for r in got4.rows if "platen held" in r["series"]]
    assert line[0]["x"] == ref4.rows[0]["x"] and line[0]["y"] == ref4.rows[0]["y"]
    assert len(apart) == 1 and len(apart[0]["y"]) == int(held["held"].sum())  # drawn apart, not dropped


def test_held_snapshots_leave_the_ultimate_mean():
    def snap(strain, held):
        return fg.Snapshot(
            strain=strain,
            time=strain,
            body_id=np.arange(2),
            parent_id=np.full(2, -1),
            generation=np.zeros(2, int),
            volume=np.ones(2),
            principal_sizes=np.ones((2, 3)),
            sphericity=np.ones(2),
            held=held,
        )

    run = fg.RunData(
        name="u",
        b=0.5,
        sigma3=S3,
        crushable=True,
        series={},
        snapshots=[snap(0.3, False), snap(0.45, False), snap(0.5, True), snap(0.55, False)],
    )
    run._measure_cache = [{"strain": s.strain, "Z_m": z} for s, z in zip(run.snapshots, (5.0, 6.0, 99.0, 8.0))]
    assert rundata._ultimate(run, "Z_m") == pytest.approx(7.0)


def test_b_criterion_over_the_rows_of_shear_held_rows_reported_apart(series):
    """A held row after 2 % whose deviator relaxed to 0.1 MPa: its b (0/0-like) stays out of
    max_b_deviation_after_2pct and shows in the held keys, with the σ2 error in stress."""
    base, _held = series
    s = _with_held(base, (30,), ([S3 + 0.1e6],))
    i = int(np.flatnonzero(s["held"])[0])
    s["sigma2"][i] = S3 + 0.5 * 0.1e6 + 12e3  # 12 kPa (0.1 % of σ3) off its target: b = 0.62
    scene = SimpleNamespace(
        name="t", output=SimpleNamespace(interval_steps=50), triaxial=SimpleNamespace(b=0.5, sigma3=S3)
    )
    got = summarize(_records(s), scene=scene, wall_time=0.0, grains=1)
    assert got["max_b_deviation_after_2pct"] < 1e-9  # the rows of shear are on b* exactly
    assert got["max_b_deviation_held_after_2pct"] == pytest.approx(0.12)
    assert got["max_sigma2_error_held_after_2pct"] == pytest.approx(12e3 / S3)
    ref = summarize(_records(base), scene=scene, wall_time=0.0, grains=1)
    assert ref["max_b_deviation_held_after_2pct"] is None and ref["max_sigma2_error_held_after_2pct"] is None
