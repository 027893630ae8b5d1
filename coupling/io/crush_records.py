"""Crush run configuration (TOML → dataclasses) and its records: HDF5 result and PNG plot.

HDF5 layout (``crush.h5``): root attrs ``config`` (JSON), ``summary`` (JSON); group
``grain_<g>`` per grain with datasets ``closure`` (m), ``force`` (N), ``iterations``,
``broken_bonds``, ``points`` (reference positions, m), ``fragment`` (per point: fragment index,
−1 = fines), ``damage``, ``displacement`` (m), ``fragment_volumes`` (m³) and attrs
``peak_force`` (N), ``strength`` (Pa), ``fines_volume`` (m³), ``grain_volume`` (m³),
``critical_energy_release_rate`` (J/m²), ``stop_reason``. Every dataset has a ``units``
attribute (:data:`CRUSH_UNITS`). ``crush.xdmf`` (:func:`export_crush_xdmf`) shows the points.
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

__all__ = [
    "GrainConfig",
    "WeibullConfig",
    "CrushMaterialConfig",
    "CrushConfig",
    "DEPRECATED_KEYS",
    "write_hdf5",
    "write_plot",
    "is_crush_file",
    "export_crush_xdmf",
    "CRUSH_UNITS",
]

#: ``units`` attribute of every dataset of a grain group in ``crush.h5`` ("1": dimensionless, "count": a number)
CRUSH_UNITS = {
    "closure": "m",
    "force": "N",
    "iterations": "count",
    "broken_bonds": "count",
    "points": "m",
    "displacement": "m",
    "damage": "1",
    "fragment": "index",
    "fragment_volumes": "m^3",
}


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
class CrushMaterialConfig:
    """Grain material of a crush file ([material]); the same key names as a scene's [material]."""

    young_modulus: float = 100.0e9  # Pa
    poisson_ratio: float = 0.15
    density: float = 2650.0  # kg/m³
    critical_energy_release_rate: float = 30.0  # J/m², G_c0

    def __post_init__(self):
        check_positive("young_modulus", self.young_modulus)
        check_range("poisson_ratio", self.poisson_ratio, low=-1.0, high=0.5, low_inclusive=False, high_inclusive=False)
        check_positive("density", self.density)
        check_positive("critical_energy_release_rate", self.critical_energy_release_rate)

    @property
    def youngs_modulus(self) -> float:
        """E (Pa) under the PD material's name (:class:`pd.model.Material`)."""
        return self.young_modulus

    def to_pd(self, **changes) -> Material:
        """The :class:`pd.model.Material` of these values, with ``changes`` (e.g. a drawn G_c)."""
        from geometry.checks import ConfigError

        kw = dict(
            youngs_modulus=self.young_modulus,
            poisson_ratio=self.poisson_ratio,
            density=self.density,
            critical_energy_release_rate=self.critical_energy_release_rate,
        )
        kw.update(changes)
        try:
            return Material(**kw)
        except ConfigError as exc:
            raise ConfigError(str(exc).replace("youngs_modulus", "young_modulus")) from None


#: (section, old key) → new key: old names still read, with a warning (crush files before the
#: scene's names were adopted)
DEPRECATED_KEYS = {("material", "youngs_modulus"): "young_modulus"}


def apply_deprecated_keys(data: dict, *, source: str) -> dict:
    """Rename the :data:`DEPRECATED_KEYS` in a crush file's dict (in place), warning once per key;
    both names at once is an error."""
    import warnings

    from geometry.checks import ConfigError

    for (sect, old), new in DEPRECATED_KEYS.items():
        table = data.get(sect)
        if isinstance(table, dict) and old in table:
            if new in table:
                raise ConfigError(f"{sect}.{old} and {sect}.{new} both given in {source}; keep {sect}.{new}")
            table[new] = table.pop(old)
            warnings.warn(
                f"{source}: {sect}.{old} is deprecated, use {sect}.{new} (as in scene files)",
                DeprecationWarning,
                stacklevel=3,
            )
            from coupling.io.progress import get_logger

            get_logger("config").warning(
                "%s: %s.%s is deprecated, use %s.%s (as in scene files)", source, sect, old, sect, new
            )
    return data


@dataclass(kw_only=True)
class CrushConfig:
    """``pdnscd crush`` configuration (coupling/data/crush_default.toml)."""

    grain: GrainConfig = field(default_factory=GrainConfig)
    material: CrushMaterialConfig = field(default_factory=CrushMaterialConfig)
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
            for name, unit in CRUSH_UNITS.items():
                grp[name].attrs["units"] = unit
        f.attrs["format"] = "pdnscd-crush-1"


def is_crush_file(path) -> bool:
    """Whether ``path`` is a ``crush.h5`` written by :func:`write_hdf5`."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return "summary" in f.attrs and "config" in f.attrs and "grain_0" in f
    except OSError:
        return False


def export_crush_xdmf(h5_path, xdmf_path=None) -> Path:
    """``crush.xdmf`` beside ``crush.h5``: one point cloud per grain (``grain_<g>``) at the
    deformed positions (``points`` + ``displacement``, m, computed into ``crush.viz.h5``)
    with point data ``damage`` (broken share of each point's bonds), ``fragment`` (index,
    −1 = fines) and ``displacement`` (m). Open it in ParaView; Glyph → Sphere shows the points."""
    import os
    import xml.etree.ElementTree as ET

    import h5py

    from coupling.io.atomic import atomic_write_text
    from coupling.io.paraview import _data_item

    h5_path = Path(h5_path)
    viz_path = h5_path.with_name(h5_path.stem + ".viz.h5")
    xdmf_path = Path(xdmf_path) if xdmf_path is not None else h5_path.with_suffix(".xdmf")
    rel_viz = os.path.relpath(viz_path, xdmf_path.parent)
    rel_h5 = os.path.relpath(h5_path, xdmf_path.parent)
    root = ET.Element("Xdmf", Version="3.0")
    coll = ET.SubElement(
        ET.SubElement(root, "Domain"), "Grid", Name="crush", GridType="Collection", CollectionType="Spatial"
    )

    with h5py.File(h5_path, "r") as f, h5py.File(viz_path, "w") as viz:
        grains = sorted((k for k in f if k.startswith("grain_")), key=lambda k: int(k.split("_")[1]))
        for name in grains:
            g = f[name]
            n = g["points"].shape[0]
            vg = viz.create_group(name)
            cur = vg.create_dataset("points", data=(g["points"][()] + g["displacement"][()]).astype(np.float64))
            cur.attrs["units"] = "m"
            cells = vg.create_dataset("cells", data=np.arange(n, dtype=np.int32))
            grid = ET.SubElement(coll, "Grid", Name=name, GridType="Uniform")
            topo = ET.SubElement(
                grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(n), NodesPerElement="1"
            )
            _data_item(topo, rel_viz, cells)
            _data_item(ET.SubElement(grid, "Geometry", GeometryType="XYZ"), rel_viz, cur)
            for name in ("damage", "fragment", "displacement"):
                ds = g[name]
                at = ET.SubElement(
                    grid, "Attribute", Name=name, AttributeType="Scalar" if ds.ndim == 1 else "Vector", Center="Node"
                )
                _data_item(at, rel_h5, ds)
    ET.indent(root)
    atomic_write_text(xdmf_path, '<?xml version="1.0" ?>\n' + ET.tostring(root, encoding="unicode") + "\n")
    return xdmf_path


def write_plot(path, results, diameter: float) -> None:
    """Force–displacement curve(s) of the crush run (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    for g, r in enumerate(results):
        ax.plot(
            np.r_[0.0, r.closure] * 1e6, np.r_[0.0, r.force], lw=1.2, label=None if len(results) > 8 else f"grain {g}"
        )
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
