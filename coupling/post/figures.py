"""The paper's figures (Figs 3-18 of ``shared/reference/001_*.txt``) from run records.

:class:`RunData` (in :mod:`coupling.post.rundata`) holds what one run recorded (time series,
body and contact snapshots, breakage events) as numpy arrays; :meth:`RunData.from_path` reads a
record written by :mod:`coupling.io.records`. Each ``fig_NN_*`` function takes a list of runs
(one run, or a sweep over b and σ3 with non-crushable "NC" twins) and an output directory,
writes ``figNN_<name>.png`` and ``.pdf`` in the paper's layout, and returns a
:class:`FigureTable` of every plotted number. A figure whose data is absent from the records raises
:class:`MissingData` (the command prints it and goes on). All measures come from
:mod:`coupling.post.analysis`; nothing here re-runs physics.

The figures live by group: Figs 3-5 (stress-strain) in :mod:`coupling.post.figures_stress`,
Figs 6-12 (grading and breakage) in :mod:`coupling.post.figures_grading`, Figs 13-18 and S1
(contacts and fabric) in :mod:`coupling.post.figures_contacts`, with their shared helpers in
:mod:`coupling.post.figures_common`. This module lists them (:data:`FIGURES`) and hands on the
public names.
"""

from __future__ import annotations

from coupling.post.figures_common import FigureTable, write_tables  # noqa: F401
from coupling.post.figures_contacts import (  # noqa: F401
    fig13_coordination,
    fig14_networks,
    fig15_network_grains,
    fig16_rose,
    fig17_stress_decomposition,
    fig18_fabric,
    figS1_friction_utilisation,
)
from coupling.post.figures_grading import (  # noqa: F401
    fig06_psd,
    fig07_hardin,
    fig08_sphericity,
    fig09_crushing_rate,
    fig10_size_groups,
    fig11_cushioning,
    fig12_breakage_ratio,
    cushioning,
)
from coupling.post.figures_stress import fig03_friction_angle, fig04_stress_ratio, fig05_volumetric  # noqa: F401
from coupling.post.rundata import (  # noqa: F401
    ULTIMATE_STRAIN,
    Events,
    MissingData,
    RunData,
    Snapshot,
    find_runs,
    is_run_record,
    read_run,
    snapshot_measures,
)

__all__ = [
    "MissingData",
    "Snapshot",
    "Events",
    "RunData",
    "FigureTable",
    "FIGURES",
    "snapshot_measures",
    "write_tables",
    "ULTIMATE_STRAIN",
    "read_run",
    "find_runs",
    "is_run_record",
]

#: figure name → function, in the paper's order
FIGURES = {
    "fig03": fig03_friction_angle,
    "fig04": fig04_stress_ratio,
    "fig05": fig05_volumetric,
    "fig06": fig06_psd,
    "fig07": fig07_hardin,
    "fig08": fig08_sphericity,
    "fig09": fig09_crushing_rate,
    "fig10": fig10_size_groups,
    "fig11": fig11_cushioning,
    "fig12": fig12_breakage_ratio,
    "fig13": fig13_coordination,
    "fig14": fig14_networks,
    "fig15": fig15_network_grains,
    "fig16": fig16_rose,
    "fig17": fig17_stress_decomposition,
    "fig18": fig18_fabric,
    "figS1": figS1_friction_utilisation,
}
