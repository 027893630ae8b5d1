"""Smoke test of benchmarks/paper_case.py (issue 9): the budgeted paper-scale crushable case
run at a tiny size (40 grains, a few seconds of consolidation and shear budget) on the CPU.
Checks the JSON keys, that the run sheared, and that the projected time to 60 % strain is
finite and positive."""

from __future__ import annotations

import json
import math
import time

import pytest


def _load():
    from benchmarks import paper_case

    return paper_case


def _tiny_args(*, screening_interval, relax_steps) -> list[str]:
    """The paper_case.py options of a tiny CPU run: a 60 s wall limit (2 s kept in reserve), the
    CI PD resolution, one candidate a screening every ``screening_interval`` steps, the platen held
    ``relax_steps`` steps after a breakage analysis, 5 warm-up steps, progress every 2 s."""
    return [
        "--device",
        "cpu",
        "--wall-limit",
        "60",
        "--reserve",
        "2",
        "--pd-resolution",
        "ci",
        "--max-candidates",
        "1",
        "--screening-interval",
        str(screening_interval),
        "--relax-steps",
        str(relax_steps),
        "--warmup-steps",
        "5",
        "--progress-every",
        "2",
    ]


def test_paper_case_tiny(tmp_path, capsys):
    pc = _load()
    out = tmp_path / "pc"
    t0 = time.perf_counter()
    res = pc.main(
        _tiny_args(screening_interval=30, relax_steps=10)
        + [
            "--grains",
            "40",
            "--prep-budget",
            "3",
            "--budget",
            "4",
            "--nscd-method",
            "contact_colored",
            "--pd-exact-math",
            "--out",
            str(out),
        ]
    )
    wall = time.perf_counter() - t0
    printed = capsys.readouterr().out.strip().splitlines()
    last = json.loads(printed[-1])
    for k in pc.RESULT_KEYS:
        assert k in last, k
        assert k in res, k
    assert last["grains"] == 40 and last["bodies_start"] == 40
    assert last["settings"]["nscd_method"] == "contact_colored" and last["settings"]["pd"]["fast_math"] is False
    assert last["steps"] > 0 and last["strain_reached"] > 0
    for k in ("wall_s_per_1pct_strain", "projected_hours_to_60pct"):
        assert math.isfinite(last[k]) and last[k] > 0, (k, last[k])
    split = last["time_split_s"]
    for k in ("nscd_steps", "screening", "pd", "geometry", "rebuild"):
        assert split[k] >= 0.0
    assert last["screenings"] >= 1  # 30-step screenings fit in the budget
    if last["pd_grains_analysed"]:  # the PD batches' mean share of active grain points
        assert 0.0 < last["pd_activity"] <= 1.0
        # where the PD batches' time went: the parts add up to the hook's PD time
        from coupling.breakage.pd_exchange import BATCH_TIME_PARTS

        assert tuple(last["pd_time_split_s"]) == BATCH_TIME_PARTS
        assert sum(last["pd_time_split_s"].values()) == pytest.approx(split["pd"], rel=0.1, abs=0.05)
    else:
        assert last["pd_activity"] is None
    # screenings count steps of shear: each follows 30 of them; steps with the platen held
    # (10 after a breakage analysis) do not count
    assert last["steps"] - last["held_steps"] >= 30 * last["screenings"]
    assert 0 <= last["held_steps"] <= 10 * last["screenings"]
    assert isinstance(last["consolidation"]["consolidated"], bool)
    # the rate: whole screening cycles from the second screening's start once there are three
    starts = last["screening_starts"]
    assert len(starts) == last["screenings"] and all(a["strain"] < b["strain"] for a, b in zip(starts, starts[1:]))
    if len(starts) >= 3:
        cyc = last["screening_cycles"]["from_second_screening"]
        assert last["rate_basis"] == "screening_cycles_from_second" and cyc["cycles"] == len(starts) - 2
        assert last["wall_s_per_1pct_strain"] == cyc["s_per_1pct_strain"]
    else:
        assert last["wall_s_per_1pct_strain"] == last["rate_after_warmup_s_per_1pct"]
    assert any(line.startswith("[") for line in printed)  # progress lines
    assert (out / "result.json").is_file() and (out / "run.h5").is_file()
    assert not (out / "partial.json").exists()
    assert wall < 60


def test_paper_case_goes_on_from_a_saved_specimen(tmp_path, capsys):
    """--specimen: a second device call shears from the first call's consolidated specimen
    (no packing, no consolidation); a specimen of another grain count is refused."""

    pc = _load()
    common = _tiny_args(screening_interval=50, relax_steps=20)
    first = tmp_path / "first"
    pc.main(common + ["--grains", "40", "--prep-budget", "3", "--budget", "1", "--out", str(first)])
    capsys.readouterr()
    second = tmp_path / "second"
    res = pc.main(
        common + ["--grains", "40", "--budget", "3", "--specimen", str(first / "specimen.h5"), "--out", str(second)]
    )
    assert res["consolidation"]["loaded_from"] == str(first / "specimen.h5")
    assert "rsa_packing_s" not in res["setup_s"]
    assert res["steps"] > 0 and res["strain_reached"] > 0
    assert (second / "specimen.h5").is_file()
    capsys.readouterr()
    res = pc.main(
        common
        + [
            "--grains",
            "41",
            "--budget",
            "1",
            "--specimen",
            str(first / "specimen.h5"),
            "--out",
            str(tmp_path / "third"),
        ]
    )
    assert "41" in res["stopped"] and "40" in res["stopped"]


def test_screening_cycle_rates():
    """The steady rate counts whole cycles from the second screening's start to the last one's
    (this session's H100 run: screenings at 28, 149, 242, 334, 425 s and 1.653 … 8.567 %)."""
    pc = _load()
    starts = [
        (28.0, 0.01653, 599),
        (149.0, 0.03337, 1799),
        (242.0, 0.05050, 2999),
        (334.0, 0.06793, 4199),
        (425.0, 0.08567, 5399),
    ]
    r = pc.screening_cycle_rates(starts)
    steady, whole = r["from_second_screening"], r["from_first_screening"]
    assert steady["cycles"] == 3 and whole["cycles"] == 4
    assert math.isclose(steady["s_per_1pct_strain"], 276.0 / 5.230, rel_tol=1e-9)
    assert math.isclose(whole["s_per_1pct_strain"], 397.0 / 6.914, rel_tol=1e-9)
    assert list(pc.screening_cycle_rates(starts[:2])) == ["from_first_screening"]
    assert pc.screening_cycle_rates(starts[:1]) == {}
