"""Shared helpers of the figure modules: the table of every plotted number, plot, legend and
panel-letter helpers, run selection, saving (PNG and PDF) and the ``figures.json`` and
``figures.csv`` tables."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.colors  # noqa: E402,F401
import matplotlib.ticker  # noqa: E402,F401
from matplotlib import cm  # noqa: E402

from coupling.io.jsonio import dumps  # noqa: E402
from coupling.post.rundata import MissingData  # noqa: E402

#: resolution of the PNG files (dots per inch)
DPI = 150


# ---------------------------------------------------------------------------
# Plot helpers: every plotted number is recorded
# ---------------------------------------------------------------------------


@dataclass
class FigureTable:
    """The numbers behind one figure: rows of (panel, series, x name, y name, x, y)."""

    figure: str
    files: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def add(self, panel, series, xname, yname, x, y):
        self.rows.append(
            {
                "panel": panel,
                "series": series,
                "x_name": xname,
                "y_name": yname,
                "x": [float(v) for v in np.ravel(x)],
                "y": [float(v) for v in np.ravel(y)],
            }
        )

    def to_json(self) -> dict:
        return {"figure": self.figure, "files": self.files, "notes": self.notes, "series": self.rows}


def _plot(table, ax, panel, x, y, *, series, xname, yname, **kw):
    ax.plot(x, y, label=series, **kw)
    table.add(panel, series, xname, yname, x, y)


def _plot_strain(table, ax, panel, strain, y, *, series, yname, **kw):
    """:func:`_plot` of ``y`` against the axial strain ``strain`` (a fraction), drawn in per cent."""
    _plot(table, ax, panel, _pct(strain), y, series=series, xname="axial_strain_pct", yname=yname, **kw)


def _legend(ax, **kw):
    """A legend with each label once (several curves of one case share a label)."""
    handles, labels = ax.get_legend_handles_labels()
    seen = {}
    for h, lab in zip(handles, labels):
        if lab and not lab.startswith("_") and lab not in seen:
            seen[lab] = h
    if seen:
        ax.legend(list(seen.values()), list(seen), **kw)


def _panel_letters(fig) -> None:
    """(a), (b), (c) ... in the titles of a figure's panels (colour bars excluded), in order;
    a title's own leading letter is replaced so that the letters never repeat."""
    axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and ax.get_visible() and ax.axison]
    if len(axes) < 2:
        return
    for k, ax in enumerate(axes):
        title = re.sub(r"^\([a-z]\)\s*", "", ax.get_title())
        ax.set_title(f"({chr(ord('a') + k)}) {title}".rstrip(), fontsize=ax.title.get_fontsize())


def _b_colour(b):
    return cm.viridis(0.9 * float(b))


def _style(run):
    return {"color": _b_colour(run.b), "ls": "-" if run.crushable else "--"}


def _save(fig, table, out_dir, stem):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _panel_letters(fig)
    if not any(getattr(ax, "name", "") == "3d" for ax in fig.axes):
        fig.tight_layout()
    for ext in ("png", "pdf"):
        p = out / f"{stem}.{ext}"
        fig.savefig(p, dpi=DPI, bbox_inches="tight")
        table.files.append(str(p))
    plt.close(fig)
    return table


def _crushable(runs):
    return [r for r in runs if r.crushable]


def _highest_sigma3(runs):
    s = max(r.sigma3 for r in runs)
    return [r for r in runs if r.sigma3 == s]


def _reference_case(runs):
    """The paper's showcase case: crushable, smallest b, highest σ3 (b = 0, 12 MPa)."""
    cr = _crushable(runs)
    if not cr:
        raise MissingData("no crushable run")
    top = _highest_sigma3(cr)
    return min(top, key=lambda r: r.b)


def _sorted(runs):
    return sorted(runs, key=lambda r: (r.sigma3, not r.crushable, r.b))


def _contact_runs(runs):
    out = [r for r in runs if any(s.has_contacts for s in r.snapshots)]
    if not out:
        raise MissingData("no run recorded contacts")
    return out


def _pct(x):
    return 100.0 * np.asarray(x, float)


def _size_ticks(ax):
    """Plain-number ticks (0.1, 0.2, 0.5, 1 ...) on a logarithmic size axis."""
    lo, hi = ax.get_xlim()
    cand = np.array([m * 10.0**e for e in range(-4, 3) for m in (1, 2, 3, 5)])
    ticks = cand[(cand >= lo) & (cand <= hi)]
    if ticks.size >= 2:
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def _strain_labels(strains) -> list[str]:
    """``ε1=6%`` labels for several snapshots, with as many decimals as make them distinct."""
    pct = 100.0 * np.asarray(strains, float)
    for digits in range(0, 4):
        labels = [f"ε1={v:.{digits}f}%" for v in pct]
        if len(set(labels)) == len(labels):
            return labels
    return labels


def _snap_indices(run, n=4):
    """Up to ``n`` snapshots evenly spread in strain, always including first and last."""
    k = len(run.snapshots)
    return sorted(set(np.linspace(0, k - 1, min(n, k)).round().astype(int).tolist()))


def write_tables(tables, out_dir):
    """Write ``figures.json`` (every plotted series) and ``figures.csv`` (long format:
    figure, panel, series, x_name, y_name, x, y)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures.json").write_text(dumps([t.to_json() for t in tables], indent=1, ensure_ascii=False))
    lines = ["figure,panel,series,x_name,y_name,x,y"]
    for t in tables:
        for row in t.rows:
            x, y = row["x"], row["y"]
            if len(x) != len(y):  # rose data: x holds the two axes, y the grid
                x = [float("nan")] * len(y)
            for xi, yi in zip(x, y):
                cells = [t.figure, row["panel"], row["series"], row["x_name"], row["y_name"]]
                cells = ['"' + str(c).replace('"', "'") + '"' for c in cells]
                lines.append(",".join(cells + [repr(xi), repr(yi)]))
    (out / "figures.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out / "figures.json", out / "figures.csv"
