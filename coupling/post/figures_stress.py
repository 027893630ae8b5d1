"""Figs 3-5: the stress-strain response: mobilised friction angle against b, stress ratio and
volumetric strain against axial strain."""

from __future__ import annotations

import math


import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import cm  # noqa: E402

from coupling.post import analysis as an  # noqa: E402
from coupling.post.figures_common import (  # noqa: E402
    FigureTable,
    _highest_sigma3,
    _legend,
    _pct,
    _plot,
    _plot_strain,
    _save,
    _sorted,
    _style,
)
from coupling.post.rundata import ULTIMATE_STRAIN  # noqa: E402


def fig03_friction_angle(runs, out_dir):
    """Fig. 3: φ_m against b, one line per σ3, NC dashed (peak or mean after 40 %)."""
    t = FigureTable("fig03_friction_angle")
    fig, ax = plt.subplots(figsize=(5, 4))
    keys = sorted({(r.sigma3, r.crushable) for r in runs})
    for s3, crush in keys:
        grp = sorted([r for r in runs if r.sigma3 == s3 and r.crushable == crush], key=lambda r: r.b)
        bs, phis = [], []
        for r in grp:
            phi, rule = an.friction_angle_of_run(
                r.series["axial_strain"],
                r.series["sigma1"],
                r.series["sigma3"],
                after_strain=ULTIMATE_STRAIN,
                held=r.series.get("held"),
            )
            bs.append(r.b)
            phis.append(math.degrees(phi))
            t.notes.append(f"{r.name}: {rule}")
        _plot(
            t,
            ax,
            "a",
            bs,
            phis,
            series=f"σ3={s3 / 1e6:g} MPa{'' if crush else ' NC'}",
            xname="b",
            yname="phi_m_deg",
            marker="o",
            ls="-" if crush else "--",
        )
    ax.set_xlabel("b")
    ax.set_ylabel("mobilised friction angle φm (°)")
    _legend(ax, fontsize=7)
    return _save(fig, t, out_dir, t.figure)


def _panel_by_sigma3(runs):
    s3s = sorted({r.sigma3 for r in runs})
    fig, axes = plt.subplots(1, len(s3s), figsize=(4.2 * len(s3s), 3.6), squeeze=False)
    return fig, dict(zip(s3s, axes[0]))


def fig04_stress_ratio(runs, out_dir):
    """Fig. 4: η = q/p' (eq. 9-10) against ε1, one panel per σ3, NC dashed; rows recorded
    while the platen was held as open markers off the line."""
    t = FigureTable("fig04_stress_ratio")
    fig, axes = _panel_by_sigma3(runs)
    for r in _sorted(runs):
        s = r.series
        eta = an.stress_ratio(s["sigma1"], s["sigma2"], s["sigma3"])
        ax = axes[r.sigma3]
        moved = an.sheared_rows(s.get("held"), eta.size)
        _plot_strain(
            t,
            ax,
            f"σ3={r.sigma3 / 1e6:g} MPa",
            s["axial_strain"][moved],
            eta[moved],
            series=r.label,
            yname="eta",
            **_style(r),
        )
        if not moved.all():  # rows with the platen held: apart, as open markers, no line, no legend
            x, y = _pct(s["axial_strain"][~moved]), eta[~moved]
            ax.plot(x, y, ls="none", marker="o", ms=2.5, mfc="none", color=_style(r)["color"], label="_nolegend_")
            t.add(f"σ3={r.sigma3 / 1e6:g} MPa", r.label + " (platen held)", "axial_strain_pct", "eta", x, y)
    for s3, ax in axes.items():
        ax.set_title(f"σ3 = {s3 / 1e6:g} MPa")
        ax.set_xlabel("axial strain ε1 (%)")
        ax.set_ylabel("stress ratio η = q/p'")
        _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig05_volumetric(runs, out_dir):
    """Fig. 5: (a) εv against ε1 for each b and σ3, (b) εv at the smallest b for each σ3,
    (c) dεv/dε1 at the highest σ3 (contraction positive)."""
    t = FigureTable("fig05_volumetric")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(runs):
        s = r.series
        _plot_strain(
            t,
            a,
            "a",
            s["axial_strain"],
            _pct(s["volumetric_strain"]),
            series=r.label,
            yname="volumetric_strain_pct",
            **_style(r),
        )
    bmin = min(r.b for r in runs)
    for r in _sorted([r for r in runs if r.b == bmin]):
        s = r.series
        _plot_strain(
            t,
            bax,
            "b",
            s["axial_strain"],
            _pct(s["volumetric_strain"]),
            series=r.label,
            yname="volumetric_strain_pct",
            color=cm.plasma(0.8 * r.sigma3 / max(x.sigma3 for x in runs)),
            ls="-" if r.crushable else "--",
        )
    for r in _sorted(_highest_sigma3(runs)):
        s = r.series
        rate = an.dilatancy_rate(s["axial_strain"], s["volumetric_strain"], window=0.01)
        _plot_strain(t, c, "c", s["axial_strain"], rate, series=r.label, yname="dev_de1", **_style(r))
    for ax, yl in ((a, "εv (%)"), (bax, "εv (%)"), (c, "dεv/dε1")):
        ax.set_xlabel("axial strain ε1 (%)")
        ax.set_ylabel(yl + "  (contraction +)")
        _legend(ax, fontsize=6)
    a.set_title("(a) all cases")
    bax.set_title(f"(b) b = {bmin:g}")
    c.set_title("(c) dilatancy rate, highest σ3")
    return _save(fig, t, out_dir, t.figure)
