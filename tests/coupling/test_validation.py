"""The verdict logic of ``pdnscd figures --validate`` (coupling/post/validation.py) on synthetic case
numbers: every claim reaches agree with numbers as the paper gives them, disagree with numbers
against it, and not measurable with too little strain, no NC twin or no crushable run."""

from __future__ import annotations

import numpy as np
import pytest

from coupling.post import validation as va

BS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: the claims that a run to 3 % of axial strain cannot test (every one about large strain or the ultimate
#: state; breakage_ratio has no strain condition)
UNTESTABLE_AT_3PCT = (
    "phi_peak",
    "phi_below_nc",
    "contracts",
    "contracts_with_b",
    "fractal_D",
    "zm_crushable",
    "zm_nc",
    "weak_share",
    "originals_strong",
    "rate_peak",
    "anisotropy_peak",
    "particle_count",
    "originals_survive",
)


def _case(
    b,
    *,
    crushable=True,
    strain=0.60,
    sigma3=12e6,
    phi=None,
    ev_end=None,
    D=None,
    ratio=3.4,
    zm=None,
    weak=0.80,
    orig_strong=0.93,
    rate_peak=None,
    ac_peak=0.25,
    n_final=40000,
    events=500,
    survive=0.6,
):
    """One run's numbers shaped as the paper reports them (arguments override)."""
    x = np.linspace(0.0, strain, 31)
    phi = (30.0 + 4.0 * (1.0 - abs(b - 0.5) * 2.0)) if phi is None else phi
    ev_end = (0.05 + 0.05 * b) if ev_end is None else ev_end
    D = (2.3 + 0.4 * b) if D is None else D
    zm = (7.5 + b) if zm is None else zm
    rate_peak = (0.10 - 0.06 * b) if rate_peak is None else rate_peak
    centres = np.arange(0.01, strain, 0.02)
    rate = 100.0 * np.exp(-(((centres - rate_peak) / 0.05) ** 2))
    ac = 0.5 * np.exp(-(((x - ac_peak) / 0.1) ** 2))
    return {
        "name": f"b{b:g}{'' if crushable else '_nc'}",
        "b": b,
        "sigma3": sigma3,
        "crushable": crushable,
        "strain": strain,
        "partial": "",
        "n_initial": 5000,
        "n_final": n_final if crushable else 5000,
        "originals_final": int(5000 * (survive if crushable else 1.0)),
        "phi_m_deg": phi,
        "phi_m_rule": "mean_after",
        "eps_v": (x.tolist(), (ev_end * x / strain).tolist()),
        "D": D if crushable else float("nan"),
        "events": events if crushable else 0,
        "breakage_ratio": ratio if crushable else float("nan"),
        "Z_m": (x.tolist(), np.full(x.size, zm).tolist()),
        "weak_share": (x.tolist(), np.full(x.size, weak).tolist()),
        "A_c_strong": (x.tolist(), ac.tolist()),
        "original_strong_fraction": (x.tolist(), np.full(x.size, orig_strong).tolist()),
        "rate": (centres.tolist(), rate.tolist()),
        "device": "cuda:0",
    }


def _paper_sweep(**kw):
    crush = [_case(b, **kw) for b in BS]
    nc = [_case(b, crushable=False, phi=40.0, zm=5.0) for b in BS]
    return crush + nc


def _verdicts(cases):
    return {c.key: v for c, v in va.evaluate(cases)}


def test_every_claim_agrees_with_the_papers_numbers():
    v = _verdicts(_paper_sweep())
    assert {k: x.verdict for k, x in v.items()} == {c.key: va.AGREE for c in va.CLAIMS}
    assert len(va.CLAIMS) >= 12 and len({c.key for c in va.CLAIMS}) == len(va.CLAIMS)


@pytest.mark.parametrize(
    "key, kw",
    [
        ("phi_peak", {"phi": 33.0}),  # flat: the first (b = 0) is the largest
        ("contracts", {"ev_end": -0.02}),
        ("fractal_D", {"D": 2.5}),
        ("breakage_ratio", {"ratio": 2.0}),
        ("zm_crushable", {"zm": 6.0}),
        ("weak_share", {"weak": 0.60}),
        ("originals_strong", {"orig_strong": 0.70}),
        ("rate_peak", {"rate_peak": 0.10}),  # the same peak for every b: not earlier
        ("anisotropy_peak", {"ac_peak": 0.45}),
        ("particle_count", {"n_final": 6000}),
        ("originals_survive", {"survive": 0.3}),
    ],
)
def test_numbers_against_the_paper_disagree(key, kw):
    v = _verdicts(_paper_sweep(**kw))
    assert v[key].verdict == va.DISAGREE, (key, v[key])


def test_trends_against_b_disagree():
    crush = [_case(b, ev_end=0.10 - 0.05 * b, D=2.3 + 0.4 * (1.0 - b)) for b in BS]
    cases = crush + [_case(b, crushable=False, phi=20.0, zm=9.0) for b in BS]
    v = _verdicts(cases)
    assert v["contracts_with_b"].verdict == va.DISAGREE
    assert v["fractal_D"].verdict == va.DISAGREE
    assert v["phi_below_nc"].verdict == va.DISAGREE  # NC at 20° is below the crushable runs
    assert v["zm_nc"].verdict == va.DISAGREE


def test_three_percent_strain_is_not_measurable():
    cases = [_case(b, strain=0.03) for b in BS] + [_case(b, crushable=False, strain=0.03) for b in BS]
    v = _verdicts(cases)
    for key in UNTESTABLE_AT_3PCT:
        assert v[key].verdict == va.NOT_MEASURABLE, (key, v[key])
        assert "strain reached 3 %" in v[key].reason
    assert v["breakage_ratio"].verdict == va.AGREE  # no strain condition: 500 events a run


def test_missing_twins_runs_and_events_are_not_measurable():
    v = _verdicts([_case(b) for b in BS])  # no NC twin
    assert v["phi_below_nc"].verdict == va.NOT_MEASURABLE and "non-crushable" in v["phi_below_nc"].reason
    assert v["zm_nc"].verdict == va.NOT_MEASURABLE
    v = _verdicts([_case(b, crushable=False) for b in BS])  # no crushable run
    assert all(x.verdict == va.NOT_MEASURABLE for k, x in v.items() if k != "zm_nc")
    v = _verdicts([_case(b, events=5) for b in BS])
    assert v["breakage_ratio"].verdict == va.NOT_MEASURABLE and "5 breakage event" in v["breakage_ratio"].reason
    assert v["rate_peak"].verdict == va.NOT_MEASURABLE
    v = _verdicts([_case(b) for b in (0.0, 0.25)])  # b values do not bracket 0.5 / too few for a trend
    assert v["phi_peak"].verdict == va.NOT_MEASURABLE
    assert v["contracts_with_b"].verdict == va.NOT_MEASURABLE
    v = _verdicts([_case(b, sigma3=1.5e6) for b in BS])  # the claims at 12 MPa need runs there
    assert v["contracts"].verdict == va.NOT_MEASURABLE and "12 MPa" in v["contracts"].reason


def test_a_rate_still_rising_is_no_peak():
    v = _verdicts(_paper_sweep(rate_peak=0.9))
    assert v["rate_peak"].verdict == va.NOT_MEASURABLE and "still rises" in v["rate_peak"].reason


def test_report_has_one_row_per_claim_and_the_agree_count(tmp_path):
    cases = _paper_sweep(ratio=2.0)
    results = va.evaluate(cases)
    md = va.report_markdown(results, cases, source="runs/x", commit="abc1234")
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| #")]
    assert len(rows) == len(va.CLAIMS)
    n = len(va.CLAIMS)
    assert f"**{n - 1} of {n} claims agree**, 1 disagree, 0 not measurable" in md
    assert all("commit abc1234" in r and "device cuda:0" in r and "5000 grains" in r for r in rows)


def test_cushioning_measure_by_hand():
    """Fig. 11's measure on a hand-made snapshot: large grains 1 and 4 (1 mm, original), child
    grains 2 and 3 (0.5 mm); contacts 1-2 (2 N), 1-3 (1 N), 1-4 (3 N), 2-3 (2 N): mean 2 N."""
    from coupling.post import figures as fg

    vol = np.pi / 6 * np.array([1.0, 0.5, 0.5, 1.0]) ** 3 * 1e-9
    ids = np.array([1, 2, 3, 4])
    snap = fg.Snapshot(
        strain=0.1,
        time=0.0,
        body_id=ids,
        parent_id=np.array([-1, 9, 9, -1]),
        generation=np.array([0, 1, 1, 0]),
        volume=vol,
        principal_sizes=np.zeros((4, 3)),
        sphericity=np.ones(4),
        position=np.zeros((4, 3)),
        contact_a=np.array([1, 1, 1, 2]),
        contact_b=np.array([2, 3, 4, 3]),
        normal=np.tile([0.0, 0.0, 1.0], (4, 1)),
        force=np.array([[0, 0, 2.0], [0, 0, 1.0], [0, 0, 3.0], [0, 0, 2.0]]),
        point=np.zeros((4, 3)),
    )
    first = fg.Snapshot(
        strain=0.0,
        time=0.0,
        body_id=np.array([1, 4]),
        parent_id=np.array([-1, -1]),
        generation=np.zeros(2, int),
        volume=np.full(2, vol[0]),
        principal_sizes=np.zeros((2, 3)),
        sphericity=np.ones(2),
    )
    run = fg.RunData(name="hand", b=0.0, sigma3=12e6, crushable=True, series={}, snapshots=[first, snap])
    chi, ratio, count = fg.cushioning(run, snap)  # grains 1 and 4, in id order
    np.testing.assert_allclose(chi, [2.0 / 3.0, 0.0])
    np.testing.assert_allclose(ratio, [1.5, 1.5])
    np.testing.assert_array_equal(count, [3, 1])
