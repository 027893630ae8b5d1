"""Figs 13-18 and S1: contacts and fabric: coordination, strong and weak networks, rose
diagrams, the stress decomposition (eq. 19), fabric anisotropy, friction utilisation."""

from __future__ import annotations

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.colors  # noqa: E402,F401
from matplotlib import cm  # noqa: E402

from coupling.post import analysis as an  # noqa: E402
from coupling.post.figures_common import (  # noqa: E402
    FigureTable,
    _b_colour,
    _contact_runs,
    _crushable,
    _highest_sigma3,
    _legend,
    _plot,
    _plot_strain,
    _save,
    _sorted,
    _style,
)
from coupling.post.rundata import ULTIMATE_STRAIN, MissingData, _measure_series, _ultimate  # noqa: E402


def fig13_coordination(runs, out_dir):
    """Fig. 13: mechanical coordination number Z_m (eq. 14, rattlers removed) against ε1."""
    t = FigureTable("fig13_coordination")
    fig, ax = plt.subplots(figsize=(5, 4))
    with_series = [r for r in runs if np.isfinite(r.series.get("Zm", np.full(1, np.nan))).any()]
    for r in _sorted(with_series or _contact_runs(runs)):
        if r in with_series:  # every output interval, as recorded during the run
            zm = r.series["Zm"]
            ok = np.isfinite(zm)
            x, y = r.series["axial_strain"][ok], zm[ok]
            kw = {}
        else:  # older records without the series: from the snapshots' contacts
            x, y = _measure_series(r, "Z_m")
            kw = {"marker": "o", "ms": 3}
        _plot_strain(t, ax, "a", x, y, series=r.label, yname="Z_m", **kw, **_style(r))
    if with_series:
        t.notes.append("Z_m from the records' Zm series (one row per output interval)")
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("mechanical coordination number Zm")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig14_networks(runs, out_dir):
    """Fig. 14: mean contact force, mean force in strong and weak networks, weak share."""
    t = FigureTable("fig14_networks")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(_contact_runs(runs)):
        st = _style(r)
        x, y = _measure_series(r, "mean_force")
        _plot_strain(t, a, "a", x, y, series=r.label, yname="mean_force_N", **st)
        x, y = _measure_series(r, "strong_mean_force")
        _plot_strain(t, bax, "b", x, y, series=r.label + " strong", yname="strong_mean_force_N", marker="^", ms=3, **st)
        x, y = _measure_series(r, "weak_mean_force")
        _plot_strain(t, bax, "b", x, y, series=r.label + " weak", yname="weak_mean_force_N", marker="v", ms=3, **st)
        x, y = _measure_series(r, "weak_share")
        _plot_strain(t, c, "c", x, 100 * y, series=r.label, yname="weak_share_pct", **st)
    a.set_ylabel("mean normal contact force fn (N)")
    bax.set_ylabel("mean force in network (N)")
    bax.set_yscale("log")
    c.set_ylabel("weak contacts / all contacts (%)")
    for ax in (a, bax, c):
        ax.set_xlabel("axial strain ε1 (%)")
        _legend(ax, fontsize=5)
    return _save(fig, t, out_dir, t.figure)


def fig15_network_grains(runs, out_dir):
    """Fig. 15: (a) N_OS, N_OW, N_CS, N_CW / N_T against ε1; (b) size, sphericity and
    contact-number distributions of grains in the strong and weak networks (final state)."""
    t = FigureTable("fig15_network_grains")
    cand = _contact_runs(runs)
    cruns = _sorted(_highest_sigma3(_crushable(cand) or cand))  # the paper: σ3 = 12 MPa
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    marks = {"os": "-", "ow": ":", "cs": "--", "cw": "-."}
    for r in cruns:
        for g in an.GROUPS:
            x, y = _measure_series(r, f"N_{g}/N_T")
            _plot_strain(
                t,
                axes[0],
                "a",
                x,
                y,
                series=f"{r.label} N_{g.upper()}/N_T",
                yname=f"N_{g}/N_T",
                color=_b_colour(r.b),
                ls=marks[g],
            )
    axes[0].set_xlabel("axial strain ε1 (%)")
    axes[0].set_ylabel("N / N_T")
    # compact legend: colour = case, line style = group
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=_b_colour(r.b), label=r.label) for r in cruns]
    handles += [Line2D([], [], color="k", ls=ls, label=f"N_{g.upper()}/N_T") for g, ls in marks.items()]
    axes[0].legend(handles=handles, fontsize=5)
    for r in cruns:
        s = next((s for s in reversed(r.snapshots) if s.has_contacts), None)
        if s is None:
            continue
        a, b, n, f, fn, _ = s.grain_pairs()
        in_c, in_s = an.network_membership(s.body_id, a, b, fn)
        counts = an.contact_counts(s.body_id, a, b)
        d = an.equivalent_diameter(s.volume) * 1e3
        for ax, vals, name in (
            (axes[1], d, "size_mm"),
            (axes[2], s.sphericity, "sphericity"),
            (axes[3], counts, "contact_number"),
        ):
            for mask, tag, ls in ((in_c & in_s, "strong", "-"), (in_c & ~in_s, "weak", "--")):
                if mask.any():
                    x, F = an.cumulative_distribution(vals[mask])
                    _plot(
                        t,
                        ax,
                        "b_" + name,
                        x,
                        F,
                        series=f"{r.label} {tag}",
                        xname=name,
                        yname="cumulative_fraction",
                        color=_b_colour(r.b),
                        ls=ls,
                        drawstyle="steps-post",
                    )
    for ax, xl in zip(axes[1:], ("equivalent diameter (mm)", "sphericity Ψ", "contact number")):
        ax.set_xlabel(xl)
        ax.set_ylabel("cumulative fraction")
        _legend(ax, fontsize=4)
    return _save(fig, t, out_dir, t.figure)


def fig16_rose(runs, out_dir, *, n_polar=12, n_azimuth=24):
    """Fig. 16: 3D rose diagrams of the mean normal force / f_n per direction, strong and
    weak networks, for the reference case at up to three strains."""
    t = FigureTable("fig16_rose")
    cands = _contact_runs(runs)
    cr = _crushable(cands)
    ref = min(_highest_sigma3(cr or cands), key=lambda r: r.b)
    snaps = [s for s in ref.snapshots if s.has_contacts]
    pick = [snaps[i] for i in sorted(set(np.linspace(0, len(snaps) - 1, min(3, len(snaps))).round().astype(int)))]
    cells = []  # (row, column, tag, strain, cos θ centres, azimuth centres, f_i/f_n grid)
    for j, s in enumerate(pick):
        a, b, n, f, fn, _ = s.grain_pairs()
        mean = fn.mean()
        for i, (mask, tag) in enumerate(((fn > mean, "strong"), (fn <= mean, "weak"))):
            if mask.sum() == 0:
                continue
            # coarser cells for small samples: at least about 20 contact directions per cell
            # (2 N directions over n_polar x 2 n_polar cells)
            npol = int(np.clip(np.sqrt(mask.sum() / 20.0), 3, n_polar))
            rose = an.rose_diagram(n[mask], fn[mask], n_polar=npol, n_azimuth=min(2 * npol, n_azimuth))
            # bar length: mean normal force in the direction over the mean of all contacts, f_i/f_n
            rad = np.nan_to_num(rose["mean_force"] * fn[mask].mean() / mean)
            ct = 0.5 * (rose["cos_theta_edges"][1:] + rose["cos_theta_edges"][:-1])
            az = 0.5 * (rose["azimuth_edges"][1:] + rose["azimuth_edges"][:-1])
            cells.append((i, j, tag, s.strain, ct, az, rad))
            t.rows.append(
                {
                    "panel": f"{tag}_eps{100 * s.strain:.0f}_normals",
                    "series": ref.label,
                    "x_name": "cos_theta_centre,azimuth_centre",
                    "y_name": "contact normal density / isotropic (not drawn)",
                    "x": [float(v) for v in ct] + [float(v) for v in az],
                    "y": [float(v) for v in rose["density"].ravel()],
                }
            )
    if not cells:
        raise MissingData("no force-carrying contacts")
    fig = plt.figure(figsize=(4 * len(pick), 7))
    vmax = {
        tag: max(c[6].max() for c in cells if c[2] == tag)
        for tag in ("strong", "weak")
        if any(c[2] == tag for c in cells)
    }
    axes_of = {tag: [] for tag in vmax}
    for i, j, tag, strain, ct, az, rad in cells:
        ax = fig.add_subplot(2, len(pick), i * len(pick) + j + 1, projection="3d")
        axes_of[tag].append(ax)
        # close the surface: azimuth wraps, poles take the mean of the nearest ring
        R = np.concatenate([rad, rad[:, :1]], axis=1)
        R = np.vstack([np.full(R.shape[1], rad[0].mean()), R, np.full(R.shape[1], rad[-1].mean())])
        CT = np.concatenate([[-1.0], ct, [1.0]])
        AZ = np.concatenate([az, az[:1] + 2 * np.pi])
        ST = np.sqrt(np.clip(1 - CT**2, 0.0, 1.0))
        X = R * ST[:, None] * np.cos(AZ)[None, :]
        Y = R * ST[:, None] * np.sin(AZ)[None, :]
        Z = R * CT[:, None]
        lim = max(vmax[tag], 1e-12)
        ax.plot_surface(
            X, Y, Z, facecolors=cm.jet(R / lim), rstride=1, cstride=1, linewidth=0.2, edgecolor="k", shade=False
        )
        ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x (σ3)", fontsize=6)
        ax.set_ylabel("y (σ2)", fontsize=6)
        ax.set_zlabel("z (σ1)", fontsize=6)
        ax.tick_params(labelsize=5)
        ax.set_title(f"{tag}, ε1={100 * strain:.0f}%  (fi/fn, max {rad.max():.2f})", fontsize=8)
        t.rows.append(
            {
                "panel": f"{tag}_eps{100 * strain:.0f}",
                "series": ref.label,
                "x_name": "cos_theta_centre,azimuth_centre",
                "y_name": "f_i/f_n",
                "x": [float(v) for v in ct] + [float(v) for v in az],
                "y": [float(v) for v in rad.ravel()],
            }
        )
    for tag, axs in axes_of.items():
        sm = cm.ScalarMappable(cmap="jet", norm=matplotlib.colors.Normalize(0, vmax[tag]))
        fig.colorbar(sm, ax=axs, shrink=0.6, label=f"fi / fn ({tag})")
    t.notes.append(f"{ref.label}: bar length and colour = mean normal force per direction / mean of all contacts")
    return _save(fig, t, out_dir, t.figure)


def _ultimate_by_b(runs, keys):
    top = sorted(_crushable(_highest_sigma3(_contact_runs(runs))), key=lambda r: r.b)
    if not top:
        raise MissingData("no crushable run with contacts at the highest σ3")
    bs = np.array([r.b for r in top])
    vals = {k: np.array([_ultimate(r, k) for r in top]) for k in keys}
    return top, bs, vals


def fig17_stress_decomposition(runs, out_dir):
    """Fig. 17: stress decomposition (eq. 19) at the ultimate state against b at the highest
    σ3: (a) q_g/p' stacked (additive projection onto the total deviator), (b) σ1 parts."""
    t = FigureTable("fig17_stress_decomposition")
    keys = [f"q_{g}/p" for g in an.GROUPS] + [f"sigma1_{g}" for g in an.GROUPS]
    top, bs, vals = _ultimate_by_b(runs, keys)
    if not np.isfinite(vals["q_os/p"]).any():
        raise MissingData("contacts lack branch vectors / positions: no contact stress")
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    colours = dict(zip(an.GROUPS, ("#08306b", "#6baed6", "#a50f15", "#fc9272")))
    for ax, prefix, scale, panel in ((a, "q_{}/p", 1.0, "a"), (bax, "sigma1_{}", 1e-6, "b")):
        base = np.zeros(bs.size)
        width = 0.6 * (np.min(np.diff(bs)) if bs.size > 1 else 0.25)
        for g in an.GROUPS:
            y = np.nan_to_num(vals[prefix.format(g)]) * scale
            if bs.size > 2:  # the paper's stacked areas
                ax.fill_between(bs, base, base + y, color=colours[g], alpha=0.8, label=g.upper())
            else:  # one or two b values: stacked bars, clipped to the b range [0, 1]
                left = np.clip(bs - width / 2, 0.0, 1.0)
                right = np.clip(bs + width / 2, 0.0, 1.0)
                ax.bar(
                    left, y, bottom=base, width=right - left, align="edge", color=colours[g], alpha=0.8, label=g.upper()
                )
            t.add(panel, g.upper(), "b", prefix.format(g), bs, y)
            base = base + y
        ax.plot(bs, base, "k-o", ms=3)
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel("b")
        _legend(ax, fontsize=6)
    a.set_ylabel("q_g / p'")
    bax.set_ylabel("σ1 contribution (MPa)")
    t.notes.append(f"ultimate state: mean over ε1 ≥ {ULTIMATE_STRAIN:.0%} where reached, else last snapshot")
    return _save(fig, t, out_dir, t.figure)


def fig18_fabric(runs, out_dir):
    """Fig. 18: (a) A_c (eq. 18) against ε1 for each σ3 at the smallest b, NC dashed;
    (b) A_c^OS, A_c^OW, A_c^CS, A_c^CW at the ultimate state against b (highest σ3)."""
    t = FigureTable("fig18_fabric")
    cruns = _contact_runs(runs)
    try:  # panel (b) needs crushable runs (original/child groups): skipped, not left empty, without them
        ult = _ultimate_by_b(runs, [f"A_c_{g}" for g in an.GROUPS] + ["A_c"])
    except MissingData as exc:
        ult = None
        t.notes.append(f"panel (b) skipped: {exc}")
    if ult is None:
        fig, a = plt.subplots(figsize=(5, 3.8))
        bax = None
    else:
        fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    bmin = min(r.b for r in cruns)
    for r in _sorted([r for r in cruns if r.b == bmin]):
        x, y = _measure_series(r, "A_c")
        _plot_strain(
            t,
            a,
            "a",
            x,
            y,
            series=r.label,
            yname="A_c",
            color=cm.plasma(0.8 * r.sigma3 / max(q.sigma3 for q in cruns)),
            ls="-" if r.crushable else "--",
            marker="o",
            ms=3,
        )
    a.set_xlabel("axial strain ε1 (%)")
    a.set_ylabel("contact normal anisotropy Ac")
    _legend(a, fontsize=6)
    if ult is not None:
        top, bs, vals = ult
        for g in an.GROUPS:
            _plot(
                t,
                bax,
                "b",
                bs,
                vals[f"A_c_{g}"],
                series=f"Ac^{g.upper()}",
                xname="b",
                yname=f"A_c_{g}",
                marker="o",
                ms=3,
            )
        _plot(t, bax, "b", bs, vals["A_c"], series="Ac total", xname="b", yname="A_c", color="k", marker="s")
        _legend(bax, fontsize=6)
        bax.set_xlabel("b")
        bax.set_ylabel("Ac contribution")
    return _save(fig, t, out_dir, t.figure)


def figS1_friction_utilisation(runs, out_dir):
    """Supporting paper 004: friction utilisation ratio F_t/(μ F_n) of grain contacts,
    (a) its distribution in the last snapshot, (b) its mean against ε1."""
    t = FigureTable("figS1_friction_utilisation")
    cruns = [r for r in _sorted(_contact_runs(runs)) if r.friction > 0]
    if not cruns:
        raise MissingData("no frictional run with contacts")
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    bins = np.linspace(0.0, 1.0, 21)
    for r in cruns:
        s = next(s for s in reversed(r.snapshots) if s.has_contacts)
        _, _, n, f, fn, _ = s.grain_pairs()
        u = an.friction_utilisation(f, n, r.friction)
        u = u[np.isfinite(u)]
        if u.size:
            dens, _ = np.histogram(np.clip(u, 0.0, 1.0), bins=bins, density=True)
            _plot(
                t,
                a,
                "a",
                0.5 * (bins[1:] + bins[:-1]),
                dens,
                series=f"{r.label}, ε1={100 * s.strain:.0f}%",
                xname="friction_utilisation",
                yname="probability_density",
                drawstyle="steps-mid",
                **_style(r),
            )
        x, y = _measure_series(r, "friction_utilisation_mean")
        _plot_strain(
            t, bax, "b", x, y, series=r.label, yname="mean_friction_utilisation", marker="o", ms=3, **_style(r)
        )
    a.set_xlabel("friction utilisation Ft / (μ Fn)")
    a.set_ylabel("probability density")
    bax.set_xlabel("axial strain ε1 (%)")
    bax.set_ylabel("mean friction utilisation")
    for ax in (a, bax):
        _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)
