"""Crush run configuration (TOML → dataclasses) and its records: HDF5 result and PNG plot.

HDF5 layout (``crush.h5``): root attrs ``config`` (JSON), ``summary`` (JSON); group
``grain_<g>`` per grain with datasets ``closure`` (m), ``force`` (N), ``iterations``,
``broken_bonds``, ``points`` (reference positions, m), ``fragment`` (per point: fragment index,
−1 = fines), ``damage``, ``displacement`` (m), ``fragment_volumes`` (m³) and attrs
``peak_force`` (N), ``strength`` (Pa), ``fines_volume`` (m³), ``grain_volume`` (m³),
``critical_energy_release_rate`` (J/m²), ``stop_reason``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geometry.checks import check_positive, check_range
from pd.crushing import CrushOptions
from pd.model import Discretisation, Material
from pd.solver import ADROptions

__all__ = ["GrainConfig", "WeibullConfig", "CrushConfig", "write_hdf5", "write_plot"]


@dataclass(kw_only=True)
class GrainConfig:
    """The grain: a sphere of ``diameter`` (m), or a watertight ``mesh`` file scaled to that
    equivalent diameter (``diameter`` = 0 keeps the mesh's own size)."""

    diameter: float = 1.7e-3
    mesh: str = ""
    sphere_subdivisions: int = 3

    def __post_init__(self):
        if self.mesh:
            check_range("diameter", self.diameter, low=0.0)
        else:
            check_positive("diameter", self.diameter)
        check_range("sphere_subdivisions", self.sphere_subdivisions, low=1, high=6, integer=True)


@dataclass(kw_only=True)
class WeibullConfig:
    """eq. 3 for ``--weibull N``: G_c = G_c0 [−ln U]^(2/ψ) (V/V_0)^(−2/ψ); V_0 of ``reference_diameter``."""

    weibull_modulus: float = 3.0  # ψ (paper text: 3.0)
    reference_diameter: float = 1.7e-3  # m

    def __post_init__(self):
        check_range("weibull_modulus", self.weibull_modulus, low=0.5, high=50.0)
        check_positive("reference_diameter", self.reference_diameter)


@dataclass(kw_only=True)
class CrushConfig:
    """``pdnscd crush`` configuration (coupling/data/crush_default.toml)."""

    grain: GrainConfig = field(default_factory=GrainConfig)
    material: Material = field(default_factory=Material)
    discretisation: Discretisation = field(default_factory=Discretisation)
    solver: ADROptions = field(default_factory=ADROptions)
    loading: CrushOptions = field(default_factory=CrushOptions)
    weibull: WeibullConfig = field(default_factory=WeibullConfig)
    seed: int = 0
    device: str = "cpu"
    output_dir: str = "crush_out"

    def __post_init__(self):
        check_range("seed", self.seed, low=0, high=2**63 - 1, integer=True)


def write_hdf5(path, config_dict: dict, summary: dict, model, state, results, gcs) -> None:
    """Write the crush result (layout in the module docstring)."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    u = state.u.numpy().astype(np.float64)
    dmg = state.damage.numpy()
    with h5py.File(path, "w") as f:
        f.attrs["config"] = json.dumps(config_dict)
        f.attrs["summary"] = json.dumps(summary)
        for g, r in enumerate(results):
            grp = f.create_group(f"grain_{g}")
            sl = model.grain_slice(g)
            grp.create_dataset("closure", data=r.closure)
            grp.create_dataset("force", data=r.force)
            grp.create_dataset("iterations", data=r.iterations)
            grp.create_dataset("broken_bonds", data=r.broken_bonds)
            grp.create_dataset("points", data=model.host_point_x[sl], compression="gzip")
            grp.create_dataset("displacement", data=u[sl], compression="gzip")
            grp.create_dataset("damage", data=dmg[sl], compression="gzip")
            grp.create_dataset("fragment", data=r.fragments.point_fragment.astype(np.int32), compression="gzip")
            grp.create_dataset("fragment_volumes", data=r.fragments.fragment_volumes)
            grp.attrs["peak_force"] = r.peak_force
            grp.attrs["strength"] = r.extra.get("strength", np.nan)
            grp.attrs["fines_volume"] = r.fragments.fines_volume
            grp.attrs["grain_volume"] = r.fragments.grain_volume
            grp.attrs["critical_energy_release_rate"] = float(gcs[g])
            grp.attrs["stop_reason"] = r.stop_reason


def write_plot(path, results, diameter: float) -> None:
    """Force–displacement curve(s) of the crush run (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    for g, r in enumerate(results):
        ax.plot(np.r_[0.0, r.closure] * 1e6, np.r_[0.0, r.force], lw=1.2, label=None if len(results) > 8 else f"grain {g}")
    ax.set_xlabel("platen closure (µm)")
    ax.set_ylabel("platen force (N)")
    ax.set_title(f"PD crushing, d = {diameter * 1e3:.3g} mm")
    if len(results) <= 8:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
