"""A CPU-size crushable b-sweep (configs/sweep_crush_ci.toml: two b values, 60 crushable grains,
3 % axial strain, contacts recorded) run through ``coupling.jobs.batch.run_sweep``: Figs 6-12 and
17 are drawn from its crushable records, εv in the figures is the fines-corrected one, and both
cases hold b within 0.02 after 2 % axial strain over the rows of shear; ``pdnscd figures --validate``
on the sweep writes one row per claim of the paper and labels the claims that 3 % of strain cannot
test "not measurable"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coupling.io.records import read_series
from coupling.jobs.batch import run_sweep
from coupling.jobs.sweep import load_sweep
from coupling.post import figures as fg
from coupling.post import figures_common
from test_validation import UNTESTABLE_AT_3PCT

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("figures_crush")

ROOT = Path(__file__).resolve().parents[2]
SWEEP = ROOT / "configs" / "sweep_crush_ci.toml"
#: the crushable figures of the paper that the records of this sweep must feed
CRUSH_FIGURES = [n for n in ("fig06", "fig07", "fig08", "fig09", "fig10", "fig11", "fig12", "fig17") if n in fg.FIGURES]


@pytest.fixture(autouse=True)
def _low_dpi(monkeypatch):
    monkeypatch.setattr(figures_common, "DPI", 50)


@pytest.fixture(scope="module")
def sweep_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep_crush_ci")
    sweep = load_sweep(SWEEP)
    data = run_sweep(sweep, out_dir=out, device="cpu", progress=False)
    assert all(e["state"] == "done" for e in data["cases"].values()), data
    files = [f for f in fg.find_runs(out) if fg.is_run_record(f)]
    return data, [fg.read_run(f) for f in files], files


def test_sweep_cases_are_crushable_and_break_grains(sweep_runs):
    data, runs, _files = sweep_runs
    assert sorted(r.b for r in runs) == [0.0, 0.5]
    for r in runs:
        assert r.crushable and r.events is not None and len(r.events) >= 1
        assert any((s.generation > 0).any() for s in r.snapshots)  # child grains in the records
        assert r.snapshots[-1].has_contacts


@pytest.mark.parametrize("name", CRUSH_FIGURES)
def test_crushable_figures_draw_from_the_sweep(sweep_runs, tmp_path, name):
    _data, runs, _files = sweep_runs
    t = fg.FIGURES[name](runs, tmp_path)  # MissingData here: the records do not feed the figure
    assert t.rows, f"{name}: nothing plotted"
    for p in t.files:
        assert Path(p).stat().st_size > 0
    for row in t.rows:
        assert len(row["x"]) == len(row["y"]) and len(row["y"]) > 0
    if name in ("fig06", "fig08"):  # one curve per b at the highest σ3
        assert {"b=0", "b=0.5"} <= {r["series"] for r in t.rows}
    if name in ("fig07", "fig09", "fig12"):  # one line per crushable run
        assert len({r["series"] for r in t.rows}) == len(runs)


def test_b_held_within_0p02_after_2pct(sweep_runs):
    data, _runs, _files = sweep_runs
    for name, e in data["cases"].items():
        s = e["summary"]
        assert s["finished"] and s["final_axial_strain"] >= 0.03 - 1e-3
        assert s["max_b_deviation_after_2pct"] is not None
        assert s["max_b_deviation_after_2pct"] <= 0.02, (name, s["max_b_deviation_after_2pct"])
        assert s["max_sigma3_deviation_after_2pct"] <= 0.02
        if s["max_sigma2_error_held_after_2pct"] is not None:  # held rows: σ2 on its b target within 0.5 % of σ3
            assert s["max_sigma2_error_held_after_2pct"] <= 0.005


def test_figures_use_the_fines_corrected_volumetric_strain(sweep_runs):
    _data, runs, files = sweep_runs
    for r, f in zip(runs, files):
        raw = read_series(f)
        np.testing.assert_array_equal(r.series["volumetric_strain"], raw["eps_v_corrected"])
        assert raw["fines_volume"][-1] > 0  # fines left the simulation: the two measures differ
        assert raw["eps_v_corrected"][-1] < raw["eps_v"][-1]


def _sweep_dir(files):
    return Path(files[0]).parents[2]  # OUT/cases/<case>/run.h5


def test_validate_writes_one_row_per_claim(sweep_runs, tmp_path, capsys, monkeypatch):
    from coupling.cli.main import main
    from coupling.post import validation as va

    _data, _runs, files = sweep_runs
    report = tmp_path / "validation.md"
    rc = main(
        [
            "figures",
            str(_sweep_dir(files)),
            "--out",
            str(tmp_path / "fig"),
            "--only",
            "fig09",
            "--validate",
            "--validation-out",
            str(report),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    md = report.read_text(encoding="utf-8")
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| #")]
    assert len(rows) == len(va.CLAIMS)
    for claim, row in zip(va.CLAIMS, rows):
        assert claim.statement in row and claim.paper in row
    verdicts = [row.rsplit("| **", 1)[1].split("**")[0] for row in rows]
    assert set(verdicts) <= {va.AGREE, va.DISAGREE, va.NOT_MEASURABLE}
    n_agree = verdicts.count(va.AGREE)
    assert f"validation: {n_agree} of {len(va.CLAIMS)} claims agree" in out
    assert f"**{n_agree} of {len(va.CLAIMS)} claims agree**" in md
    assert "60 grains" in md and "σ3 = 12 MPa" in md and "device cpu" in md
    # without --validation-out: OUT/validation.md; with it but no path: docs/validation.md (under the cwd)
    assert (
        main(["figures", str(_sweep_dir(files)), "--out", str(tmp_path / "f2"), "--only", "fig09", "--validate"]) == 0
    )
    assert (tmp_path / "f2" / "validation.md").read_text(encoding="utf-8").count("\n| ") == len(va.CLAIMS) + 1
    monkeypatch.chdir(tmp_path)
    assert (
        main(["figures", str(_sweep_dir(files)), "--out", str(tmp_path / "f3"), "--only", "fig09", "--validation-out"])
        == 0
    )
    assert (tmp_path / "docs" / "validation.md").is_file() and not (tmp_path / "f3" / "validation.md").exists()


def test_validate_labels_what_3pct_strain_cannot_test(sweep_runs, tmp_path):
    from coupling.post import validation as va

    _data, runs, _files = sweep_runs
    path, results = va.write_report(runs, tmp_path / "v.md", commit="test")
    v = {c.key: r for c, r in results}
    # 3 % strain, no NC twin: every claim about large strain, the ultimate state or NC is untestable
    for key in UNTESTABLE_AT_3PCT:
        assert v[key].verdict == va.NOT_MEASURABLE, (key, v[key])
    assert "strain reached 3 % < 40 % needed" in v["zm_crushable"].reason
    assert "non-crushable" in v["zm_nc"].reason
    # a few events a run: too few for the breakage ratio, so no verdict other than not measurable
    assert v["breakage_ratio"].verdict == va.NOT_MEASURABLE
    assert sum(r.verdict == va.AGREE for r in v.values()) == 0
    assert "**0 of" in path.read_text(encoding="utf-8")


def test_cushioning_measure_from_the_sweep(sweep_runs):
    _data, runs, _files = sweep_runs
    for r in runs:
        s = next(s for s in reversed(r.snapshots) if s.has_contacts)
        chi, ratio, count = fg.cushioning(r, s)
        assert chi.size > 0 and chi.size == ratio.size == count.size
        assert np.all((chi >= 0) & (chi <= 1)) and np.all(ratio > 0) and np.all(count >= 1)
    t = fg.FIGURES["fig11"](runs, Path(_files[0]).parent / "fig11")
    assert {r["panel"] for r in t.rows} == {"a", "b", "c"}
