"""Figs 6-12: grading and breakage: grain size distributions, Hardin's breakage, sphericity,
the crushing rate, size groups, the cushioning of large grains, the breakage ratio."""

from __future__ import annotations

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib import cm  # noqa: E402

from coupling.post import analysis as an  # noqa: E402
from coupling.post.figures_common import (  # noqa: E402
    FigureTable,
    _b_colour,
    _contact_runs,
    _crushable,
    _highest_sigma3,
    _legend,
    _pct,
    _plot,
    _plot_strain,
    _reference_case,
    _save,
    _size_ticks,
    _snap_indices,
    _sorted,
    _strain_labels,
    _style,
)
from coupling.post.rundata import (  # noqa: E402
    MIN_FRACTAL_GRAINS,
    SIZE_GROUP_FRACTIONS,
    MissingData,
    RunData,
    Snapshot,
    fractal_fit,
    _measure_series,
    _measures,
)


def fig06_psd(runs, out_dir):
    """Fig. 6: (a) PSD evolution (by principal-axis size, % finer by mass) of the reference
    case; (b) final PSD of each b at the highest σ3, linear and log axes; (c) log N(d > d0)
    against log d with the fitted fractal dimension D."""
    t = FigureTable("fig06_psd")
    ref = _reference_case(runs)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    picked = _snap_indices(ref, 5)
    labels = _strain_labels([ref.snapshots[i].strain for i in picked])
    for i, label in zip(picked, labels):
        s = ref.snapshots[i]
        d, frac = an.grading_curve(an.sieve_size(s.principal_sizes), s.volume, fines_volume=s.fines_volume)
        _plot(
            t,
            axes[0],
            "a",
            d * 1e3,
            100 * frac,
            series=label,
            xname="size_mm",
            yname="percent_finer",
            drawstyle="steps-post",
        )
    s = ref.snapshots[-1]
    d, frac = an.grading_curve(an.equivalent_diameter(s.volume), s.volume, fines_volume=s.fines_volume)
    _plot(
        t,
        axes[0],
        "a",
        d * 1e3,
        100 * frac,
        series=f"{labels[-1]}, equivalent diameter",
        xname="size_mm",
        yname="percent_finer",
        drawstyle="steps-post",
        color="k",
        ls="--",
    )
    axes[0].set_title(f"(a) {ref.label}")
    for r in sorted(_crushable(_highest_sigma3(runs)), key=lambda r: r.b):
        s = r.snapshots[-1]
        d_s = an.sieve_size(s.principal_sizes)
        d, frac = an.grading_curve(d_s, s.volume, fines_volume=s.fines_volume)
        for ax, panel in ((axes[1], "b_linear"), (axes[2], "b_log")):
            _plot(
                t,
                ax,
                panel,
                d * 1e3,
                100 * frac,
                series=f"b={r.b:g}",
                xname="size_mm",
                yname="percent_finer",
                color=_b_colour(r.b),
                drawstyle="steps-post",
            )
        fit = fractal_fit(r, s)
        if fit is not None:
            dim, k, d0, n, d_top = fit
            axes[3].loglog(d0 * 1e3, n, "o", ms=3, color=_b_colour(r.b))
            t.add("c", f"b={r.b:g} data", "d0_mm", "N(d>d0)", d0 * 1e3, n)
            fit = k * d0 ** (-dim)
            _plot(
                t,
                axes[3],
                "c",
                d0 * 1e3,
                fit,
                series=f"b={r.b:g}: D={dim:.2f}",
                xname="d0_mm",
                yname="N_fit",
                color=_b_colour(r.b),
            )
            d_mass, _, _ = an.fractal_dimension_mass(d_s[d_s < d_top], s.volume[d_s < d_top])
            t.notes.append(
                f"{r.name}: fractal dimension D = {dim:.3f} (number based, N(d > d0)); "
                f"mass based (M(R<r)/M_T, sizes below {d_top * 1e3:.2g} mm) {d_mass:.3f}"
            )
        else:
            t.notes.append(f"{r.name}: fewer than {MIN_FRACTAL_GRAINS} broken-size grains: no fractal fit")
    for ax in axes[:3]:
        ax.set_xscale("log")
        ax.set_xlabel("particle size, intermediate principal axis (mm)")
        ax.set_ylabel("percent finer by mass (%)")
        _legend(ax, fontsize=6)
    axes[2].set_yscale("log")
    for ax in axes:
        _size_ticks(ax)
    axes[1].set_title("(b) final, linear")
    axes[2].set_title("(b) final, log")
    axes[3].set_title("(c) N(d > d0), fractal D")
    axes[3].set_xlabel("d0 (mm)")
    axes[3].set_ylabel("N(d > d0)")
    if axes[3].lines:
        _legend(axes[3], fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig07_hardin(runs, out_dir):
    """Fig. 7: Hardin's relative breakage B_r (cut-off 0.074 mm, fines count as passing)
    against ε1 for every crushable run."""
    t = FigureTable("fig07_hardin")
    cr = _crushable(runs)
    if not cr:
        raise MissingData("no crushable run: Hardin's index needs breakage")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(cr):
        x, y = _measure_series(r, "hardin")
        _plot_strain(
            t,
            ax,
            "a",
            x,
            y,
            series=r.label,
            yname="B_r",
            color=_b_colour(r.b),
            marker="o",
            ms=3,
            ls=["-", "--", ":", "-."][sorted({q.sigma3 for q in cr}).index(r.sigma3) % 4],
        )
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("Hardin's relative breakage Br")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig08_sphericity(runs, out_dir):
    """Fig. 8: cumulative sphericity distribution of child grains (originals excluded):
    (a) evolution in the reference case, (b) final for each b at the highest σ3."""
    t = FigureTable("fig08_sphericity")
    ref = _reference_case(runs)
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    picked = _snap_indices(ref, 5)
    for i, label in zip(picked, _strain_labels([ref.snapshots[i].strain for i in picked])):
        s = ref.snapshots[i]
        psi = s.sphericity[s.generation > 0]
        if psi.size:
            x, f = an.cumulative_distribution(psi)
            _plot(
                t, a, "a", x, f, series=label, xname="sphericity", yname="cumulative_fraction", drawstyle="steps-post"
            )
    for r in sorted(_crushable(_highest_sigma3(runs)), key=lambda r: r.b):
        s = r.snapshots[-1]
        psi = s.sphericity[s.generation > 0]
        if psi.size:
            x, f = an.cumulative_distribution(psi)
            _plot(
                t,
                bax,
                "b",
                x,
                f,
                series=f"b={r.b:g}",
                xname="sphericity",
                yname="cumulative_fraction",
                color=_b_colour(r.b),
                drawstyle="steps-post",
            )
    if not a.lines and not bax.lines:
        plt.close(fig)
        raise MissingData("no child grains recorded: no sphericity distribution")
    for ax in (a, bax):
        ax.set_xlabel("sphericity Ψ (eq. 13)")
        ax.set_ylabel("cumulative fraction")
        if ax.lines:
            _legend(ax, fontsize=6)
    a.set_title(f"(a) {ref.label}")
    bax.set_title("(b) final state")
    return _save(fig, t, out_dir, t.figure)


def _events_or_missing(run):
    if run.events is None or len(run.events) == 0:
        raise MissingData(f"{run.name}: no breakage events")
    return run.events


def _event_runs(runs):
    out = [r for r in _crushable(runs) if r.events is not None and len(r.events) > 0]
    if not out:
        raise MissingData("no run with breakage events")
    return out


def fig09_crushing_rate(runs, out_dir):
    """Fig. 9: crushing events per 2 % axial strain against ε1 (runs with events)."""
    t = FigureTable("fig09_crushing_rate")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(_event_runs(runs)):
        end = float(np.max(r.series["axial_strain"]))
        c, counts, _ = an.events_per_strain_increment(r.events.strain, increment=0.02, end=end)
        _plot_strain(
            t, ax, "a", c, counts, series=r.label, yname="events_per_2pct", color=_b_colour(r.b), marker="o", ms=3
        )
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("crushing events per 2 % strain")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def _group_names(run):
    e = np.asarray(SIZE_GROUP_FRACTIONS) * run.initial_diameter * 1e3
    return [f"{lo:.2g}-{hi:.2g} mm" if np.isfinite(hi) else f"≥{lo:.2g} mm" for lo, hi in zip(e[:-1], e[1:])]


def fig10_size_groups(runs, out_dir):
    """Fig. 10: (a) crushing probability (broken / existing grains of the group per 2 %
    strain; shaded) and its cumulative sum (lines), (b) mean contact number per group."""
    t = FigureTable("fig10_size_groups")
    ref = _reference_case(runs)
    ev = _events_or_missing(ref)
    edges = np.asarray(SIZE_GROUP_FRACTIONS) * ref.initial_diameter
    names = _group_names(ref)
    end = float(np.max(ref.series["axial_strain"]))
    c, prob, _ = an.crushing_probability(
        ev.strain,
        an.equivalent_diameter(ev.parent_volume),
        [s.strain for s in ref.snapshots],
        [an.equivalent_diameter(s.volume) for s in ref.snapshots],
        size_edges=edges,
        increment=0.02,
        end=end,
    )
    fig, (a, bax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for g, name in enumerate(names):
        p = np.nan_to_num(prob[:, g])
        col = cm.cividis(g / max(len(names) - 1, 1))
        a.bar(_pct(c), p, width=2.0, color=col, alpha=0.3)  # one bar per 2 % increment
        t.add("a", f"{name} probability", "axial_strain_pct", "crushing_probability", _pct(c), p)
        _plot_strain(t, a, "a", c, np.cumsum(p), series=f"{name} cumulative", yname="cumulative_probability", color=col)
    a.set_xlabel("axial strain ε1 (%)")
    a.set_ylabel("crushing probability")
    _legend(a, fontsize=6)
    a.set_title(f"(a) {ref.label}")
    ms = _measures(ref)
    if any("coordination_by_group" in m for m in ms):
        xs = np.array([m["strain"] for m in ms if "coordination_by_group" in m])
        cg = np.array([m["coordination_by_group"] for m in ms if "coordination_by_group" in m])
        for g, name in enumerate(names):
            _plot_strain(
                t,
                bax,
                "b",
                xs,
                cg[:, g],
                series=name,
                yname="mean_contacts",
                color=cm.cividis(g / max(len(names) - 1, 1)),
                marker="o",
                ms=3,
            )
        _legend(bax, fontsize=6)
    else:
        t.notes.append("no contact snapshots: panel (b) empty")
    bax.set_xlabel("axial strain ε1 (%)")
    bax.set_ylabel("average contact number")
    bax.set_title("(b) coordination per size group")
    return _save(fig, t, out_dir, t.figure)


#: the large grains whose cushioning Fig. 11 measures: equivalent diameter ≥ this fraction of
#: the initial diameter (the original-sized group of Fig. 10)
CUSHION_SIZE_FRACTION = 0.9


def cushioning(run: RunData, snap: Snapshot):
    """Per large grain of one snapshot (Fig. 11): ``(child_fraction, force_ratio, contacts)``.

    Large grains: equivalent diameter ≥ ``CUSHION_SIZE_FRACTION`` × the initial diameter.
    ``child_fraction`` is the share of a large grain's force-carrying grain contacts made with
    child grains (generation ≥ 1); ``force_ratio`` is its largest normal contact force (the
    screening measure of breakage) over the mean normal force f_n of all grain contacts;
    ``contacts`` its number of such contacts. Large grains without contacts are left out.
    """
    a, b, _n, _f, fn, _ = snap.grain_pairs()
    if fn.size == 0:
        raise MissingData("no force-carrying contacts")
    d = an.equivalent_diameter(snap.volume)
    large = snap.body_id[d >= CUSHION_SIZE_FRACTION * run.initial_diameter]
    child = set(snap.child_ids.tolist())
    mean = fn.mean()
    ids = np.concatenate([a, b])
    other = np.concatenate([b, a])
    force = np.concatenate([fn, fn])
    keep = np.isin(ids, large)
    ids, other, force = ids[keep], other[keep], force[keep]
    if ids.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, int)
    grains, inv = np.unique(ids, return_inverse=True)
    count = np.bincount(inv)
    with_child = np.bincount(inv, weights=np.array([o in child for o in other.tolist()], float))
    fmax = np.zeros(grains.size)
    np.maximum.at(fmax, inv, force)
    return with_child / count, fmax / mean, count


def fig11_cushioning(runs, out_dir):
    """Fig. 11, the cushioning effect, as a measure: for the large (original-sized) grains,
    (a) the share of their contacts made with child grains against ε1, (b) their largest normal
    contact force over the mean f_n against ε1 (crushable runs at the highest σ3, NC dashed),
    (c) in the last snapshot of the showcase case, that force ratio per large grain, binned by
    the child share of its contacts (mean and grain count per bin): cushioning shows as a force
    ratio that falls as child grains surround a large grain."""
    t = FigureTable("fig11_cushioning")
    ref = _reference_case(runs)
    cand = [r for r in _highest_sigma3(_contact_runs(runs))]
    if not any(r.crushable for r in cand):
        raise MissingData("no crushable run with contacts at the highest σ3")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(cand):
        xs, chi, ratio = [], [], []
        for s in r.snapshots:
            if not s.has_contacts or s.held:
                continue
            ch, fr, _ = cushioning(r, s)
            if ch.size:
                xs.append(s.strain)
                chi.append(float(ch.mean()))
                ratio.append(float(fr.mean()))
        if xs:
            _plot_strain(
                t,
                a,
                "a",
                xs,
                chi,
                series=r.label,
                yname="child_share_of_large_grain_contacts",
                marker="o",
                ms=3,
                **_style(r),
            )
            _plot_strain(
                t,
                bax,
                "b",
                xs,
                ratio,
                series=r.label,
                yname="large_grain_max_force_over_mean",
                marker="o",
                ms=3,
                **_style(r),
            )
    s = next((s for s in reversed(ref.snapshots) if s.has_contacts), None)
    if s is None:
        plt.close(fig)
        raise MissingData(f"{ref.name}: no contact snapshot")
    ch, fr, _ = cushioning(ref, s)
    edges = np.linspace(0.0, 1.0, 6)
    k = np.clip(np.digitize(ch, edges) - 1, 0, edges.size - 2)
    centres = 0.5 * (edges[1:] + edges[:-1])
    n_bin = np.bincount(k, minlength=centres.size)
    mean_bin = np.bincount(k, weights=fr, minlength=centres.size) / np.maximum(n_bin, 1)
    x_bin = np.bincount(k, weights=ch, minlength=centres.size) / np.maximum(n_bin, 1)  # mean share in the bin
    ok = n_bin > 0
    c.scatter(ch, fr, s=6, color="0.6", label="_nolegend_")
    t.add("c", f"{ref.label} grains", "child_share", "max_force_over_mean", ch, fr)
    _plot(
        t,
        c,
        "c",
        x_bin[ok],
        mean_bin[ok],
        series=f"{ref.label}, ε1={100 * s.strain:.0f}%, bin mean",
        xname="child_share",
        yname="max_force_over_mean",
        color="k",
        marker="s",
    )
    t.add("c", "grains per bin (bin centres)", "child_share", "count", centres, n_bin)
    if ch.size >= 3 and np.ptp(ch) > 0:
        slope = float(np.polyfit(ch, fr, 1)[0])
        t.notes.append(
            f"{ref.name}: slope of max force / f_n on the child share of contacts {slope:.3f} "
            f"over {ch.size} large grains at ε1 = {100 * s.strain:.1f} % (negative: cushioning)"
        )
    a.set_ylabel("child share of large-grain contacts")
    bax.set_ylabel("large grains: max fn / mean fn")
    c.set_xlabel("child share of the grain's contacts")
    c.set_ylabel("max fn / mean fn")
    c.set_title(f"(c) {ref.label}, per large grain")
    for ax in (a, bax):
        ax.set_xlabel("axial strain ε1 (%)")
    for ax in (a, bax, c):
        _legend(ax, fontsize=6)
    t.notes.append(f"large grains: equivalent diameter ≥ {CUSHION_SIZE_FRACTION:g} × the initial diameter")
    return _save(fig, t, out_dir, t.figure)


def fig12_breakage_ratio(runs, out_dir):
    """Fig. 12: breakage ratio = child grains / broken grains per 2 % strain."""
    t = FigureTable("fig12_breakage_ratio")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(_event_runs(runs)):
        end = float(np.max(r.series["axial_strain"]))
        c, ratio, _ = an.breakage_ratio(r.events.strain, r.events.n_children, increment=0.02, end=end)
        ok = np.isfinite(ratio)
        _plot_strain(
            t, ax, "a", c[ok], ratio[ok], series=r.label, yname="breakage_ratio", color=_b_colour(r.b), marker="o", ms=3
        )
        allr = float(np.sum(r.events.n_children) / len(r.events))
        t.notes.append(f"{r.name}: overall breakage ratio {allr:.2f}")
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("breakage ratio (children / broken)")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)
