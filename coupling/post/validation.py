"""Statement-by-statement check of a sweep against the paper (``pdnscd figures DIR --validate``).

:func:`case_numbers` reduces each run to the numbers ``pdnscd figures`` draws and tabulates
(φ_m of Fig. 3 and ``runs.csv``, εv of Fig. 5, the fractal dimension D of Fig. 6, the crushing
rate of Fig. 9, the breakage ratio of Fig. 12, Z_m of Fig. 13, the weak share of Fig. 14, the
network membership of Fig. 15, the strong-network anisotropy, the particle count), with the
same functions. :data:`CLAIMS` holds one :class:`Claim` per statement of the paper; each
claim's ``judge`` turns the case numbers into a :class:`Verdict`: ``agree``, ``disagree`` or
``not measurable`` with its reason. A claim that the runs cannot test (too little strain, no
crushable run, no non-crushable twin, too few b values or events) is ``not measurable``, never
``agree``. :func:`write_report` writes the markdown table (docs/figures.md, "Validation").
"""

from __future__ import annotations

import functools
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from coupling.post import analysis as an
from coupling.post.rundata import _measures, run_summary

AGREE, DISAGREE, NOT_MEASURABLE = "agree", "disagree", "not measurable"

#: σ3 of the paper's high-confinement claims (Pa) and the relative tolerance to call a run "at" it
SIGMA3_HIGH = 12e6
SIGMA3_TOL = 0.01
#: fewest breakage events a run needs for a breakage ratio or a crushing-rate peak
MIN_EVENTS = 20
#: fewest distinct b values for a trend with b (rank correlation)
MIN_B_VALUES = 3
#: rank correlation (Spearman) a monotonic trend with b must reach
MIN_RANK_CORRELATION = 0.8


@dataclass
class Verdict:
    """The outcome of one claim: ``verdict`` in {agree, disagree, not measurable}."""

    verdict: str
    ours: str
    reason: str
    runs: list = field(default_factory=list)  #: the case numbers the verdict used


@dataclass
class Claim:
    """One statement of the paper, its value, the tolerance used and the judge."""

    key: str
    statement: str
    paper: str
    tolerance: str
    figure: str
    judge: Callable
    #: what the runs show of the claim's measure where it is not measurable (at the strain reached)
    observe: Callable | None = None


# --------------------------------------------------------------------------- numbers per run


def case_numbers(run) -> dict:
    """The numbers of one run (a :class:`coupling.post.rundata.RunData`) the claims need."""
    summ = run_summary(run)
    s = run.series
    ms = _measures(run)
    held = np.array([sn.held for sn in run.snapshots], bool)
    x = np.array([m["strain"] for m in ms], float)

    def series(key):
        y = np.array([m.get(key, np.nan) for m in ms], float)
        ok = np.isfinite(y) & ~held
        return x[ok].tolist(), y[ok].tolist()

    nos = np.array([m.get("N_os/N_T", np.nan) for m in ms], float)
    now = np.array([m.get("N_ow/N_T", np.nan) for m in ms], float)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = nos / (nos + now)
    ok = np.isfinite(frac) & ~held
    out = {
        "name": run.name,
        "b": float(run.b),
        "sigma3": float(run.sigma3),
        "crushable": bool(run.crushable),
        "strain": float(summ["final_axial_strain"]),
        "partial": run.partial,
        "n_initial": int(summ["n_grains_initial"]),
        "n_final": int(summ["n_grains_final"]),
        "originals_final": int(np.sum(run.snapshots[-1].generation == 0)),
        "phi_m_deg": float(summ["phi_m_deg"]),
        "phi_m_rule": summ["phi_m_rule"],
        "eps_v": (np.asarray(s["axial_strain"], float).tolist(), np.asarray(s["volumetric_strain"], float).tolist()),
        "D": float(summ["fractal_D_final"]),
        "events": int(summ["events"]),
        "breakage_ratio": float(summ.get("breakage_ratio", float("nan"))),
        "Z_m": _zm_series(run) or series("Z_m"),
        "weak_share": series("weak_share"),
        "A_c_strong": series("A_c_strong"),
        "original_strong_fraction": (x[ok].tolist(), frac[ok].tolist()),
        "device": _device_of(run),
    }
    if run.events is not None and len(run.events):
        end = float(np.max(s["axial_strain"]))
        c, counts, edges = an.events_per_strain_increment(run.events.strain, increment=0.02, end=end)
        if c.size > 1 and edges[-1] > end + 1e-9:  # the last 2 % increment was not completed: no rate
            c, counts = c[:-1], counts[:-1]
        out["rate"] = (c.tolist(), counts.tolist())
    else:
        out["rate"] = ([], [])
    return out


def _zm_series(run):
    """Z_m as Fig. 13 draws it: the records' ``Zm`` series (rows recorded with the platen held
    left out), or None for records without it (then the snapshots' Z_m)."""
    zm = run.series.get("Zm")
    if zm is None or not np.isfinite(zm).any():
        return None
    ok = np.isfinite(zm) & an.sheared_rows(run.series.get("held"), zm.size)
    return np.asarray(run.series["axial_strain"], float)[ok].tolist(), np.asarray(zm, float)[ok].tolist()


def _device_of(run) -> str:
    """The device a run used: its summary's ``device_name`` / ``device``, else the scene's
    ``nscd.device``, else "not recorded"."""
    import json

    import h5py

    try:
        with h5py.File(run.source, "r") as f:
            summary = json.loads(f.attrs["summary_json"]) if "summary_json" in f.attrs else {}
            scene = json.loads(f.attrs["scene_json"]) if "scene_json" in f.attrs else {}
    except (OSError, ValueError, TypeError):
        return "not recorded"
    dev = summary.get("device") or scene.get("nscd", {}).get("device")
    name = summary.get("device_name")
    if dev and name and str(name).lower() != str(dev).lower():
        return f"{dev} ({name})"
    return str(dev or name) if (dev or name) else "not recorded"


# --------------------------------------------------------------------------- helpers


def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def _at_high(cases, crushable=True):
    return sorted(
        [c for c in cases if c["crushable"] == crushable and abs(c["sigma3"] / SIGMA3_HIGH - 1.0) <= SIGMA3_TOL],
        key=lambda c: c["b"],
    )


def _short_of(cases, need):
    """Runs that did not reach axial strain ``need``."""
    return [c for c in cases if c["strain"] < need - 1e-9]


def _strain_reason(cases, need):
    low = min(c["strain"] for c in cases)
    return f"strain reached {100 * low:.3g} % < {100 * need:.3g} % needed"


def _spearman(x, y) -> float:
    """Spearman rank correlation with average ranks for ties; NaN when either is constant."""
    from scipy.stats import rankdata

    rx, ry = rankdata(x), rankdata(y)
    if np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def _mean_from(xy, start):
    x, y = (np.asarray(v, float) for v in xy)
    late = x >= start - 1e-9
    return float(y[late].mean()) if late.any() else float("nan")


def _at_strain(xy, strain):
    x, y = (np.asarray(v, float) for v in xy)
    if x.size == 0:
        return float("nan")
    return float(np.interp(strain, x, y))


def _bs(cases):
    return _at_b([c["b"] for c in cases])


def _at_b(bs) -> str:
    """The b values ``bs`` as a list: "0, 0.5, 1"."""
    return ", ".join(f"{b:g}" for b in bs)


def _need_high(cases, crushable=True, *, strain=0.0, n_b=1):
    """The runs at 12 MPa of the kind asked, or the reason they cannot test a claim."""
    kind = "crushable" if crushable else "non-crushable (NC)"
    runs = _at_high(cases, crushable)
    if not runs:
        return None, f"no {kind} run at σ3 = {SIGMA3_HIGH / 1e6:g} MPa"
    if len({c["b"] for c in runs}) < n_b:
        return None, f"{kind} runs at {len({c['b'] for c in runs})} b value(s) ({_bs(runs)}); {n_b} needed"
    if strain and _short_of(runs, strain):
        return None, _strain_reason(runs, strain)
    return runs, ""


def _per_b_verdict(runs, values: dict, missing: str | None, ours: str, ok, outside: str, within: str) -> Verdict:
    """The verdict on one value per b (``values``, b → value): not measurable (``missing``) when
    a value is not finite (no such test where ``missing`` is None), else DISAGREE naming the b
    values where ``ok(value)`` fails (``outside`` at b = ...), else AGREE (``within``)."""
    if missing is not None and not all(_finite(v) for v in values.values()):
        return Verdict(NOT_MEASURABLE, "—", missing, runs)
    bad = [b for b, v in values.items() if not ok(v)]
    if bad:
        return Verdict(DISAGREE, ours, f"{outside} at b = {_at_b(bad)}", runs)
    return Verdict(AGREE, ours, within, runs)


def _agree_if(ok: bool, ours: str, reason: str, runs) -> Verdict:
    """AGREE where ``ok``, else DISAGREE, with ``ours`` and ``reason``."""
    return Verdict(AGREE if ok else DISAGREE, ours, reason, runs)


def _too_few_events(runs) -> Verdict | None:
    """NOT_MEASURABLE where a run has fewer than :data:`MIN_EVENTS` breakage events, else None."""
    few = [c for c in runs if c["events"] < MIN_EVENTS]
    if not few:
        return None
    return Verdict(
        NOT_MEASURABLE, "—", f"{min(c['events'] for c in few)} breakage event(s) in a run < {MIN_EVENTS} needed", runs
    )


def _judges_high(crushable=True, *, strain=0.0, n_b=1):
    """A judge of the runs at 12 MPa that :func:`_need_high` picks: the decorated function takes
    those runs, and the judge of the cases is NOT_MEASURABLE, with the reason, where they cannot
    test the claim."""

    def wrap(judge):
        @functools.wraps(judge)
        def judge_cases(cases) -> Verdict:
            runs, why = _need_high(cases, crushable, strain=strain, n_b=n_b)
            return Verdict(NOT_MEASURABLE, "—", why) if runs is None else judge(runs)

        return judge_cases

    return wrap


# --------------------------------------------------------------------------- the claims


@_judges_high(strain=0.40, n_b=MIN_B_VALUES)
def judge_phi_peak(runs) -> Verdict:
    if not (min(c["b"] for c in runs) < 0.5 < max(c["b"] for c in runs)):
        return Verdict(NOT_MEASURABLE, "—", f"b values {_bs(runs)} do not bracket 0.5", runs)
    best = max(runs, key=lambda c: c["phi_m_deg"])
    ours = (
        f"max φ_m = {best['phi_m_deg']:.2f}° at b = {best['b']:g} ("
        + ", ".join(f"b={c['b']:g}: {c['phi_m_deg']:.2f}°" for c in runs)
        + ")"
    )
    ok = abs(best["b"] - 0.5) <= 0.125
    return _agree_if(ok, ours, f"peak at b = {best['b']:g}, {'within' if ok else 'outside'} 0.5 ± 0.125", runs)


def judge_phi_below_nc(cases) -> Verdict:
    crush, why = _need_high(cases, strain=0.40)
    if crush is None:
        return Verdict(NOT_MEASURABLE, "—", why)
    nc, why = _need_high(cases, crushable=False, strain=0.40)
    if nc is None:
        return Verdict(NOT_MEASURABLE, "—", why)
    pairs = [(c, n) for c in crush for n in nc if abs(c["b"] - n["b"]) < 1e-9]
    if not pairs:
        return Verdict(NOT_MEASURABLE, "—", "no crushable run has an NC twin at the same b", crush + nc)
    ours = "; ".join(f"b={c['b']:g}: {c['phi_m_deg']:.2f}° vs NC {n['phi_m_deg']:.2f}°" for c, n in pairs)
    bad = [c["b"] for c, n in pairs if not c["phi_m_deg"] < n["phi_m_deg"]]
    if bad:
        return Verdict(
            DISAGREE, ours, f"crushable φ_m not below NC at b = {_at_b(bad)}", [p for pr in pairs for p in pr]
        )
    return Verdict(AGREE, ours, f"below NC in all {len(pairs)} pair(s)", [p for pr in pairs for p in pr])


@_judges_high(strain=0.10)
def judge_contracts(runs) -> Verdict:
    at = min(c["strain"] for c in runs)
    ev = {c["b"]: _at_strain(c["eps_v"], at) for c in runs}
    ours = f"εv at ε1 = {100 * at:.3g} %: " + ", ".join(f"b={b:g}: {100 * v:+.2f} %" for b, v in ev.items())
    return _per_b_verdict(
        runs, ev, None, ours, lambda v: v > 0.0, "dilative (εv ≤ 0)", f"εv > 0 (contraction) in all {len(runs)} run(s)"
    )


@_judges_high(strain=0.10, n_b=MIN_B_VALUES)
def judge_contracts_more_with_b(runs) -> Verdict:
    at = min(c["strain"] for c in runs)
    ev = [_at_strain(c["eps_v"], at) for c in runs]
    rho = _spearman([c["b"] for c in runs], ev)
    ours = (
        f"rank correlation of εv (at ε1 = {100 * at:.3g} %) with b: {rho:.2f} ("
        + ", ".join(f"b={c['b']:g}: {100 * v:+.2f} %" for c, v in zip(runs, ev))
        + ")"
    )
    ok = _finite(rho) and rho >= MIN_RANK_CORRELATION
    return _agree_if(ok, ours, f"ρ = {rho:.2f} {'≥' if ok else '<'} {MIN_RANK_CORRELATION}", runs)


@_judges_high(strain=0.58, n_b=2)
def judge_fractal(runs) -> Verdict:
    lo, hi = runs[0], runs[-1]
    if lo["b"] > 0.125 or hi["b"] < 0.875:
        return Verdict(NOT_MEASURABLE, "—", f"b values {_bs(runs)} do not include b ≈ 0 and b ≈ 1", runs)
    missing = [c["b"] for c in runs if not _finite(c["D"])]
    if missing:
        return Verdict(
            NOT_MEASURABLE, "—", f"no fractal fit (too few broken-size grains) at b = {_at_b(missing)}", runs
        )
    ours = ", ".join(f"b={c['b']:g}: D={c['D']:.2f}" for c in runs)
    fails = []
    if abs(lo["D"] - 2.3) > 0.15:
        fails.append(f"D(b={lo['b']:g}) = {lo['D']:.2f} not within 2.3 ± 0.15")
    if abs(hi["D"] - 2.7) > 0.15:
        fails.append(f"D(b={hi['b']:g}) = {hi['D']:.2f} not within 2.7 ± 0.15")
    if len(runs) >= MIN_B_VALUES:
        rho = _spearman([c["b"] for c in runs], [c["D"] for c in runs])
        if not (_finite(rho) and rho >= MIN_RANK_CORRELATION):
            fails.append(f"rank correlation with b {rho:.2f} < {MIN_RANK_CORRELATION}")
    elif not hi["D"] > lo["D"]:
        fails.append("D does not rise from the smallest to the largest b")
    if fails:
        return Verdict(DISAGREE, ours, "; ".join(fails), runs)
    return Verdict(AGREE, ours, "both ends within ± 0.15 and D rises with b", runs)


def judge_breakage_ratio(cases) -> Verdict:
    runs = sorted(
        [c for c in cases if c["crushable"] and c["sigma3"] >= 6e6 * (1 - SIGMA3_TOL)],
        key=lambda c: (c["sigma3"], c["b"]),
    )
    if not runs:
        return Verdict(NOT_MEASURABLE, "—", "no crushable run at σ3 ≥ 6 MPa")
    if few := _too_few_events(runs):
        return few
    if len({c["b"] for c in runs}) < 2:
        return Verdict(NOT_MEASURABLE, "—", "one b value: 'whatever b' needs two or more", runs)
    ours = ", ".join(f"b={c['b']:g}, {c['sigma3'] / 1e6:g} MPa: {c['breakage_ratio']:.2f}" for c in runs)
    bad = [c for c in runs if not abs(c["breakage_ratio"] / 3.4 - 1.0) <= 0.15]
    if bad:
        return Verdict(DISAGREE, ours, f"{len(bad)} of {len(runs)} run(s) outside 3.4 ± 15 %", runs)
    return Verdict(AGREE, ours, f"all {len(runs)} run(s) within 3.4 ± 15 %", runs)


def _zm_verdict(runs, ok, band: str, nc: bool = False) -> Verdict:
    """The verdict on Z_m (mean over ε1 ≥ 40 %) per b of crushable or ``nc`` runs: AGREE where
    ``ok(Z_m)`` holds for every b (all within ``band``)."""
    zm = {c["b"]: _mean_from(c["Z_m"], 0.40) for c in runs}
    tag = "NC " if nc else ""
    ours = ", ".join(f"{tag}b={b:g}: {v:.2f}" for b, v in zm.items())
    missing = f"no contact snapshot at ε1 ≥ 40 % in some {tag}run"
    return _per_b_verdict(runs, zm, missing, ours, ok, f"outside {band}", f"all within {band}")


@_judges_high(strain=0.40)
def judge_zm_crushable(runs) -> Verdict:
    return _zm_verdict(runs, lambda v: 7.5 * 0.95 <= v <= 8.5 * 1.05, "[7.5, 8.5] ± 5 %")


@_judges_high(crushable=False, strain=0.40)
def judge_zm_nc(nc) -> Verdict:
    return _zm_verdict(nc, lambda v: abs(v / 5.0 - 1.0) <= 0.10, "5 ± 10 %", nc=True)


@_judges_high(strain=0.58)
def judge_weak_share(runs) -> Verdict:
    ws = {c["b"]: _at_strain(c["weak_share"], min(c["strain"], 0.60)) for c in runs}
    ours = ", ".join(f"b={b:g}: {100 * v:.1f} %" for b, v in ws.items())
    return _per_b_verdict(
        runs,
        ws,
        "no contact snapshots in some run",
        ours,
        lambda v: v >= 0.76,
        "weak share < 76 %",
        "all ≥ 76 % (78 % less 2 points)",
    )


@_judges_high(strain=0.20)
def judge_originals_strong(runs) -> Verdict:
    fr = {c["b"]: _mean_from(c["original_strong_fraction"], 0.20) for c in runs}
    ours = "mean over ε1 ≥ 20 %: " + ", ".join(f"b={b:g}: {100 * v:.1f} %" for b, v in fr.items())
    return _per_b_verdict(
        runs,
        fr,
        "no contact snapshot at ε1 ≥ 20 % in some run",
        ours,
        lambda v: v >= 0.88,
        "below 88 %",
        "all ≥ 88 % (90 % less 2 points)",
    )


def _peak_strain(xy):
    """Strain of the maximum and whether a lower value follows it (a peak, not a rise)."""
    x, y = (np.asarray(v, float) for v in xy)
    if y.size == 0:
        return float("nan"), False
    i = int(np.argmax(y))
    return float(x[i]), bool(i < y.size - 1 and np.min(y[i + 1 :]) < y[i])


@_judges_high(strain=0.20, n_b=MIN_B_VALUES)
def judge_rate_peak(runs) -> Verdict:
    if few := _too_few_events(runs):
        return few
    peaks = {c["b"]: _peak_strain(c["rate"]) for c in runs}
    rising = [b for b, (_, peaked) in peaks.items() if not peaked]
    if rising:
        why = f"the crushing rate still rises at the end of the run at b = {_at_b(rising)}"
        return Verdict(NOT_MEASURABLE, "—", why, runs)
    rho = _spearman(list(peaks), [p for p, _ in peaks.values()])
    ours = (
        "peak at ε1 = "
        + ", ".join(f"{100 * p:.0f} % (b={b:g})" for b, (p, _) in peaks.items())
        + f"; rank correlation with b {rho:.2f}"
    )
    if not _finite(rho):
        return Verdict(DISAGREE, ours, "the peak lies at the same strain for every b: not earlier with larger b", runs)
    ok = rho <= -MIN_RANK_CORRELATION
    return _agree_if(ok, ours, f"ρ = {rho:.2f} {'≤' if ok else 'not ≤'} −{MIN_RANK_CORRELATION}", runs)


@_judges_high(strain=0.40)
def judge_anisotropy_peak(runs) -> Verdict:
    ref = runs[0]  # the paper's case: triaxial compression (smallest b)
    if ref["b"] > 0.125:
        return Verdict(NOT_MEASURABLE, "—", f"no crushable run at b ≈ 0 (smallest b {ref['b']:g})", runs)
    if len(ref["A_c_strong"][0]) < 5:
        return Verdict(NOT_MEASURABLE, "—", "fewer than 5 contact snapshots", [ref])
    p, peaked = _peak_strain(ref["A_c_strong"])
    ours = f"max A_c of the strong network at ε1 = {100 * p:.1f} % (b={ref['b']:g})"
    if not peaked:
        return Verdict(DISAGREE, ours, "no peak: still at its maximum at the end of the run", [ref])
    ok = 0.18 <= p <= 0.32
    return _agree_if(ok, ours, f"peak {'within' if ok else 'outside'} 20–30 % ± 2 %", [ref])


@_judges_high(strain=0.58)
def judge_particle_count(runs) -> Verdict:
    best = max(runs, key=lambda c: c["n_final"] / c["n_initial"])
    g = best["n_final"] / best["n_initial"]
    ours = f"{best['n_initial']} → {best['n_final']} (×{g:.1f}) at b = {best['b']:g}"
    ok = g >= 3.0
    return _agree_if(ok, ours, f"growth ×{g:.1f} {'≥' if ok else '<'} ×3", runs)


@_judges_high(strain=0.58)
def judge_originals_survive(runs) -> Verdict:
    fr = {c["b"]: c["originals_final"] / c["n_initial"] for c in runs}
    ours = ", ".join(f"b={b:g}: {100 * v:.0f} %" for b, v in fr.items())
    return _per_b_verdict(
        runs, fr, None, ours, lambda v: v > 0.5, "half or fewer survive", "more than half survive in every run"
    )


def _last(xy):
    y = np.asarray(xy[1], float)
    return float(y[-1]) if y.size else float("nan")


def _each(cases, fmt, crushable=True):
    sel = sorted([c for c in cases if c["crushable"] == crushable], key=lambda c: (c["sigma3"], c["b"]))
    return "; ".join(f"b={c['b']:g}, {c['sigma3'] / 1e6:g} MPa{'' if crushable else ' NC'}: {fmt(c)}" for c in sel)


def _pct_or_dash(v, digits=1):
    return f"{100 * v:.{digits}f} %" if _finite(v) else "—"


OBSERVE = {
    "phi_peak": lambda cs: _each(cs, lambda c: f"φ_m {c['phi_m_deg']:.1f}° ({c['phi_m_rule']})"),
    "phi_below_nc": lambda cs: "; ".join(
        x
        for x in (
            _each(cs, lambda c: f"φ_m {c['phi_m_deg']:.1f}°"),
            _each(cs, lambda c: f"φ_m {c['phi_m_deg']:.1f}°", False),
        )
        if x
    ),
    "contracts": lambda cs: _each(cs, lambda c: f"εv {100 * _last(c['eps_v']):+.2f} %"),
    "contracts_with_b": lambda cs: _each(cs, lambda c: f"εv {100 * _last(c['eps_v']):+.2f} %"),
    "fractal_D": lambda cs: _each(cs, lambda c: f"D {c['D']:.2f}" if _finite(c["D"]) else "no fit"),
    "breakage_ratio": lambda cs: _each(cs, lambda c: f"{c['breakage_ratio']:.2f} over {c['events']} event(s)"),
    "zm_crushable": lambda cs: _each(cs, lambda c: f"Z_m {_last(c['Z_m']):.2f}"),
    "zm_nc": lambda cs: _each(cs, lambda c: f"Z_m {_last(c['Z_m']):.2f}", False),
    "weak_share": lambda cs: _each(cs, lambda c: f"weak share {_pct_or_dash(_last(c['weak_share']))}"),
    "originals_strong": lambda cs: _each(cs, lambda c: _pct_or_dash(_last(c["original_strong_fraction"]))),
    "rate_peak": lambda cs: _each(cs, lambda c: f"max at ε1 = {_pct_or_dash(_peak_strain(c['rate'])[0], 0)}"),
    "anisotropy_peak": lambda cs: _each(cs, lambda c: f"max at ε1 = {_pct_or_dash(_peak_strain(c['A_c_strong'])[0])}"),
    "particle_count": lambda cs: _each(cs, lambda c: f"{c['n_initial']} → {c['n_final']}"),
    "originals_survive": lambda cs: _each(cs, lambda c: f"{_pct_or_dash(c['originals_final'] / c['n_initial'], 0)}"),
}


CLAIMS = [
    Claim(
        "phi_peak",
        "φ_m of crushable sand peaks near b = 0.5 (σ3 = 12 MPa, mean after 40 %)",
        "peak at b ≈ 0.5",
        "agree if the b of the largest φ_m is within 0.5 ± 0.125; needs ≥ 3 b values bracketing 0.5 and ε1 ≥ 40 %",
        "Fig. 3",
        judge_phi_peak,
    ),
    Claim(
        "phi_below_nc",
        "crushable φ_m lies below that of the NC twin (σ3 = 12 MPa)",
        "crushable < NC at every b",
        "agree if below in every crushable/NC pair at equal b; needs ε1 ≥ 40 %",
        "Fig. 3",
        judge_phi_below_nc,
    ),
    Claim(
        "contracts",
        "at σ3 = 12 MPa the crushable specimen contracts",
        "εv > 0 (dominantly contractive)",
        "agree if εv > 0 at the smallest strain all runs reached; needs ε1 ≥ 10 %",
        "Fig. 5",
        judge_contracts,
    ),
    Claim(
        "contracts_with_b",
        "the contraction grows with b (σ3 = 12 MPa)",
        "εv increases with b",
        f"agree if the Spearman rank correlation of εv with b is ≥ {MIN_RANK_CORRELATION}; needs "
        f"≥ {MIN_B_VALUES} b values and ε1 ≥ 10 %",
        "Fig. 5",
        judge_contracts_more_with_b,
    ),
    Claim(
        "fractal_D",
        "the fractal dimension D rises with b (σ3 = 12 MPa, 60 %)",
        "2.3 (b = 0) → 2.7 (b = 1)",
        "agree if D(b≈0) = 2.3 ± 0.15, D(b≈1) = 2.7 ± 0.15 and D rises with b (ρ ≥ 0.8 with ≥ 3 b values); "
        "needs ε1 ≥ 58 %",
        "Fig. 6",
        judge_fractal,
    ),
    Claim(
        "breakage_ratio",
        "the breakage ratio is about 3.4 whatever b (σ3 = 6 and 12 MPa)",
        "≈ 3.4",
        f"agree if every run's children / broken grains is within 3.4 ± 15 %; needs ≥ {MIN_EVENTS} events "
        "a run and ≥ 2 b values",
        "Fig. 12",
        judge_breakage_ratio,
    ),
    Claim(
        "zm_crushable",
        "Z_m of crushable sand is 7.5–8.5 (σ3 = 12 MPa, ultimate state)",
        "7.5–8.5",
        "agree if the mean Z_m over ε1 ≥ 40 % is within [7.5, 8.5] ± 5 % in every run; needs ε1 ≥ 40 %",
        "Fig. 13",
        judge_zm_crushable,
    ),
    Claim(
        "zm_nc",
        "Z_m of non-crushable sand is about 5 (σ3 = 12 MPa)",
        "≈ 5",
        "agree if the mean Z_m over ε1 ≥ 40 % is within 5 ± 10 % in every NC run; needs an NC run and ε1 ≥ 40 %",
        "Fig. 13",
        judge_zm_nc,
    ),
    Claim(
        "weak_share",
        "the weak network holds more than 78 % of the contacts at 60 % (σ3 = 12 MPa)",
        "> 78 %",
        "agree if ≥ 76 % (2 points for sampling) in every run at ε1 = 60 %; needs ε1 ≥ 58 %",
        "Fig. 14",
        judge_weak_share,
    ),
    Claim(
        "originals_strong",
        "more than 90 % of the original grains in contact are in the strong network (σ3 = 12 MPa)",
        "> 90 %",
        "N_OS/(N_OS + N_OW) averaged over ε1 ≥ 20 %; agree if ≥ 88 % in every run; needs ε1 ≥ 20 %",
        "Fig. 15",
        judge_originals_strong,
    ),
    Claim(
        "rate_peak",
        "the crushing rate (events per 2 % strain) peaks earlier with larger b (σ3 = 12 MPa)",
        "peak strain falls with b",
        f"agree if the Spearman rank correlation of the peak strain with b is "
        f"≤ −{MIN_RANK_CORRELATION}; needs ≥ {MIN_B_VALUES} b values, ε1 ≥ 20 %, ≥ {MIN_EVENTS} events a run "
        "and a fall after each peak",
        "Fig. 9",
        judge_rate_peak,
    ),
    Claim(
        "anisotropy_peak",
        "the anisotropy of the strong contact network peaks at 20–30 % axial strain (b = 0, σ3 = 12 MPa)",
        "peak at ε1 = 20–30 %",
        "A_c (eq. 18) of the contacts above the mean normal "
        "force; agree if its maximum lies at ε1 in [18 %, 32 %] and falls after; needs ε1 ≥ 40 %",
        "Fig. 16",
        judge_anisotropy_peak,
    ),
    Claim(
        "particle_count",
        "the particle count grows several-fold (most crushed case, σ3 = 12 MPa, 60 %)",
        "5 000 → > 80 000 (× 16)",
        "agree if the largest growth is ≥ × 3; needs ε1 ≥ 58 %",
        "§ specimen",
        judge_particle_count,
    ),
    Claim(
        "originals_survive",
        "over half of the original grains survive to 60 % (σ3 = 12 MPa)",
        "> 50 %",
        "agree if more than half of the original grains are unbroken in every run; needs ε1 ≥ 58 %",
        "Fig. 6",
        judge_originals_survive,
    ),
]


# --------------------------------------------------------------------------- the report


def evaluate(cases, claims=None) -> list:
    """``[(claim, verdict), ...]`` for every claim. Where a claim is not measurable, ``ours`` is
    what the runs show of its measure at the strain they reached (marked "not tested"), and the
    conditions are those of every run."""
    out = []
    for c in CLAIMS if claims is None else claims:
        v = c.judge(cases)
        if v.verdict == NOT_MEASURABLE:
            obs = (c.observe or OBSERVE.get(c.key, lambda cs: ""))(cases)
            v.ours = f"{obs} (at the strain reached; not tested)" if obs else "—"
            v.runs = v.runs or list(cases)
        out.append((c, v))
    return out


def git_commit(where=None) -> str:
    """``git rev-parse --short HEAD`` of the checkout holding ``where`` (this package), else "unknown"."""
    where = Path(where) if where else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def _conditions(runs, commit) -> str:
    if not runs:
        return f"commit {commit}"
    grains = sorted({c["n_initial"] for c in runs})
    strains = [c["strain"] for c in runs]
    s3 = sorted({c["sigma3"] / 1e6 for c in runs})
    dev = sorted({c["device"] for c in runs})
    kinds = sorted({"crushable" if c["crushable"] else "NC" for c in runs})
    g = f"{grains[0]}" if len(grains) == 1 else f"{grains[0]}–{grains[-1]}"
    e = (
        f"{100 * min(strains):.3g} %"
        if max(strains) - min(strains) < 1e-4
        else f"{100 * min(strains):.3g}–{100 * max(strains):.3g} %"
    )
    return (
        f"{len(runs)} run(s) ({'/'.join(kinds)}), {g} grains, ε1 reached {e}, σ3 = "
        f"{', '.join(f'{v:g}' for v in s3)} MPa, device {', '.join(dev)}, commit {commit}"
    )


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def report_markdown(results, cases, *, source="", commit="unknown") -> str:
    n_agree = sum(v.verdict == AGREE for _, v in results)
    n_dis = sum(v.verdict == DISAGREE for _, v in results)
    n_nm = sum(v.verdict == NOT_MEASURABLE for _, v in results)
    lines = [
        "# Validation against the paper",
        "",
        f"Generated by `pdnscd figures {source} --validate` (coupling/post/validation.py) from "
        f"{len(cases)} run(s); commit {commit}. Each row is one statement of the paper "
        "(shared/reference/001_*.txt), its value there, ours, the runs it was measured on and the "
        "verdict with its reason. A statement the runs cannot test (too little strain, no crushable "
        "run, no NC twin, too few b values or events) is *not measurable*, never *agree*. "
        "The tolerance of each claim is in its row.",
        "",
        f"**{n_agree} of {len(results)} claims agree**, {n_dis} disagree, {n_nm} not measurable.",
        "",
        "Runs: "
        + (
            "; ".join(
                f"{c['name']} (b = {c['b']:g}, σ3 = {c['sigma3'] / 1e6:g} MPa, "
                f"{'crushable' if c['crushable'] else 'NC'}, {c['n_initial']} grains, ε1 reached "
                f"{100 * c['strain']:.3g} %{', partial' if c['partial'] else ''})"
                for c in cases
            )
            or "none"
        ),
        "",
        "| # | statement | figure | paper | ours | tolerance | conditions | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, (claim, v) in enumerate(results, 1):
        lines.append(
            "| "
            + " | ".join(
                _cell(x)
                for x in (
                    k,
                    claim.statement,
                    claim.figure,
                    claim.paper,
                    v.ours,
                    claim.tolerance,
                    _conditions(v.runs, commit),
                    f"**{v.verdict}**: {v.reason}",
                )
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def write_report(runs, path, *, source="", commit=None) -> tuple[Path, list]:
    """Write the markdown report for ``runs`` (RunData) to ``path``; returns ``(path, results)``."""
    cases = [case_numbers(r) for r in runs]
    commit = commit or git_commit()
    results = evaluate(cases)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(report_markdown(results, cases, source=source, commit=commit), encoding="utf-8")
    return path, results
