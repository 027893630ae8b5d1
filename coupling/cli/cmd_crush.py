"""``pdnscd crush``: single-grain crushing check between rigid platens (PD).

Prints peak force, strength σ = F/d², fragment count and volumes, fines fraction and wall time;
writes ``crush.h5`` and ``crush.png`` to the output directory; progress on stderr. ``--json``
prints one JSON object on stdout. ``--weibull N`` crushes N grains with eq. 3 toughness in one
batch and fits the Weibull modulus and characteristic strength by mean rank.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from coupling.io.jsonio import dumps
from geometry.checks import ConfigError, check_positive, check_range

#: the packaged default (installed with the package: coupling/data/crush_default.toml)
DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "data" / "crush_default.toml"


def add_arguments(parser) -> None:
    parser.add_argument("config", nargs="?", default=None, help=f"TOML config (default {DEFAULT_CONFIG.name})")
    parser.add_argument("--diameter", type=float, help="grain diameter (m)")
    parser.add_argument("--gc", type=float, help="critical energy release rate G_c (J/m²)")
    parser.add_argument(
        "--points",
        type=int,
        help="target number of material points, 20 to 4188790 (sets spacing_ratio = (pi/6N)^(1/3))",
    )
    parser.add_argument("--spacing-ratio", type=float, help="lattice spacing h/d")
    parser.add_argument(
        "--horizon-ratio", type=float, help="horizon δ/h (m-convergence: keep δ = m h fixed while h shrinks)"
    )
    parser.add_argument(
        "--calibrate-strength",
        type=float,
        metavar="SIGMA0",
        help="find the G_c0 whose Weibull population has this characteristic strength (Pa)",
    )
    parser.add_argument("--weibull-modulus", type=float, help="Weibull modulus ψ of eq. 3 (weibull.weibull_modulus)")
    parser.add_argument(
        "--grains", type=int, default=64, help="grains of the --calibrate-strength population (default 64)"
    )
    parser.add_argument("--mesh", help="watertight grain mesh file (instead of a sphere)")
    parser.add_argument("--seed", type=int, help="random seed (Weibull draws)")
    parser.add_argument("--device", help="Warp device (cpu, cuda:0)")
    parser.add_argument("--weibull", type=int, default=0, metavar="N", help="crush N grains with eq. 3 strengths")
    parser.add_argument("--out", help="output directory")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def load_config(path=None, overrides: dict | None = None):
    """CrushConfig from a TOML file (default coupling/data/crush_default.toml) and CLI overrides."""
    from coupling.io.config_io import from_dict, load_toml
    from coupling.io.crush_records import CrushConfig

    from coupling.io.crush_records import apply_deprecated_keys

    path = Path(path) if path else DEFAULT_CONFIG
    data = apply_deprecated_keys(load_toml(path), source=str(path))
    for dotted, value in (overrides or {}).items():
        if value is None:
            continue
        sect, _, key = dotted.rpartition(".")
        d = data
        if sect:
            d = data.setdefault(sect, {})
        d[key] = value
    return from_dict(CrushConfig, data, source=str(path)), str(path)


def _grain_mesh(cfg, source):
    from geometry.mesh import load_mesh, sphere_mesh

    if cfg.grain.mesh:
        mesh = load_mesh(cfg.grain.mesh, key="grain.mesh")
        d_eq = (6.0 * mesh.volume / math.pi) ** (1.0 / 3.0)
        if cfg.grain.diameter > 0:
            mesh.apply_scale(cfg.grain.diameter / d_eq)
            d_eq = cfg.grain.diameter
        c = mesh.center_mass
        mesh.apply_translation(-c)
        return mesh, d_eq
    return sphere_mesh(cfg.grain.diameter, cfg.grain.sphere_subdivisions), cfg.grain.diameter


def run_crush(cfg, *, n_grains: int = 0, progress: bool = True, source: str | None = None, flat_platens: bool = False):
    """Build, crush and summarise. Returns (summary dict, model, state, results, gcs).

    A sphere's platens meet its surface (``pd.crushing.crush_grains(surface_radius=)``);
    ``flat_platens`` (and a mesh grain) makes them meet the lattice points instead."""
    import warp as wp

    from coupling.sim.simulation import quiet_warp

    quiet_warp()
    wp.init()
    from geometry.lattice import lattice_points
    from pd.crushing import crush_grains
    from pd.model import ModelBuilder
    from pd.strength import weibull_fit_mean_rank, weibull_gc

    t0 = time.perf_counter()
    mesh, d = _grain_mesh(cfg, source)
    h = cfg.discretisation.spacing_ratio * d
    delta = cfg.discretisation.horizon_ratio * h
    pts = lattice_points(mesh, h)
    if len(pts) < 20:
        raise ConfigError(
            f"discretisation.spacing_ratio = {cfg.discretisation.spacing_ratio!r} gives only {len(pts)} points "
            "in the grain; allowed range needs >= 20 points (use a smaller spacing_ratio)"
        )
    n = max(1, int(n_grains))
    rng = np.random.default_rng(cfg.seed)
    gc0 = cfg.material.critical_energy_release_rate
    if n_grains:
        v = float(len(pts) * h**3)
        v0 = math.pi * cfg.weibull.reference_diameter**3 / 6.0
        gcs = np.atleast_1d(weibull_gc(gc0, cfg.weibull.weibull_modulus, v, v0, rng, size=n))
    else:
        gcs = np.array([gc0])
    b = ModelBuilder()
    for g in range(n):
        mat = cfg.material.to_pd(critical_energy_release_rate=float(gcs[g]))
        b.add_grain(pts, spacing=h, horizon=delta, material=mat, partial_volume=cfg.discretisation.partial_volume)
    model = b.finalize(cfg.device)
    t_build = time.perf_counter() - t0

    from coupling.io.progress import ProgressLine

    line = ProgressLine("crush", enabled=progress, every=0.2, log_seconds=10.0)

    def prog(step, running, forces):
        line.update(f"load step {step + 1:4d}  running {running:4d}/{n}  max force {np.max(forces):9.3f} N")

    results, state, info = crush_grains(
        model,
        adr=cfg.solver,
        options=cfg.loading,
        progress=prog,
        surface_radius=None if cfg.grain.mesh or flat_platens else 0.5 * d,
    )
    line.close()
    wall = time.perf_counter() - t0
    for r in results:
        r.extra["strength"] = r.peak_force / d**2
    r0 = results[0]
    fr = r0.fragments
    summary = {
        "diameter": d,
        "spacing": h,
        "horizon": delta,
        "critical_energy_release_rate": float(gcs[0]),
        "critical_stretch": float(model.host_grain_critical_stretch[0]),
        "peak_force": r0.peak_force,
        "peak_closure": r0.peak_closure,
        "strength": r0.peak_force / d**2,
        "failed": r0.failed,
        "stop_reason": r0.stop_reason,
        "n_fragments": fr.n_fragments,
        "fragment_volumes": [float(v) for v in fr.fragment_volumes],
        "fines_volume": fr.fines_volume,
        "split": bool(r0.split),
        "splitting_force": float(r0.splitting_force),
        "fines_count": fr.fines_count,
        "fines_fraction": fr.fines_fraction,
        "grain_volume": fr.grain_volume,
        "n_points": int(len(pts)),
        "n_bonds_per_grain": int(model.bond_count // n),
        "n_grains": n,
        "load_steps": info["load_steps"],
        "adr_iterations": info["adr_iterations"],
        "build_time": t_build,
        "wall_time": wall,
        "device": str(model.device),
    }
    if n_grains:
        strengths = np.array([r.extra["strength"] for r in results])
        summary["strengths"] = [float(s) for s in strengths]
        summary["critical_energy_release_rates"] = [float(g) for g in gcs]
        summary["n_fragments_all"] = [r.fragments.n_fragments for r in results]
        split = np.array([r.broken for r in results])
        summary["split_all"] = [bool(x) for x in split]
        if split.sum() >= 2:  # a grain that did not split (or, with "load_drop", fail) has no crushing strength
            m, s0 = weibull_fit_mean_rank(strengths[split])
            summary["weibull_modulus_fit"] = m
            summary["characteristic_strength_fit"] = s0
    return summary, model, state, results, gcs


def main(args) -> int:
    from coupling.io.config_io import to_dict
    from coupling.io.crush_records import export_crush_xdmf, write_hdf5, write_plot

    if args.points is not None:
        # --points N sets spacing_ratio = (π / 6N)^(1/3): its range is the spacing's, in points
        from pd.model import SPACING_RATIO_RANGE

        most = int(math.pi / (6.0 * SPACING_RATIO_RANGE[0] ** 3))
        check_range("--points", args.points, low=20, high=most, integer=True)
    if args.diameter is not None:
        check_positive("--diameter (grain.diameter)", args.diameter)
    if args.gc is not None:
        check_positive("--gc (material.critical_energy_release_rate)", args.gc)
    check_range("--weibull", args.weibull, low=0, high=100000, integer=True)
    overrides = {
        "grain.diameter": args.diameter,
        "grain.mesh": args.mesh,
        "material.critical_energy_release_rate": args.gc,
        "discretisation.spacing_ratio": args.spacing_ratio,
        "discretisation.horizon_ratio": args.horizon_ratio,
        "weibull.weibull_modulus": args.weibull_modulus,
        "seed": args.seed,
        "device": args.device,
        "output_dir": args.out,
    }
    if args.points is not None:
        overrides["discretisation.spacing_ratio"] = (math.pi / (6.0 * args.points)) ** (1.0 / 3.0)
    if args.calibrate_strength is not None and args.diameter is not None:
        overrides["weibull.reference_diameter"] = args.diameter  # G_c0 is the calibrated grain's
    cfg, source = load_config(args.config, overrides)
    if Path(cfg.output_dir).exists() and not Path(cfg.output_dir).is_dir():
        raise ConfigError(f"--out {cfg.output_dir} is an existing file, not a directory")
    if cfg.device:
        from coupling.jobs.run import check_device

        check_device("--device" if args.device else "device", cfg.device)
    import contextlib

    if args.calibrate_strength is not None:
        from coupling.breakage.calibrate import calibrate_strength

        with contextlib.redirect_stdout(sys.stderr):
            import warp as wp

            wp.config.quiet = True
            cal = calibrate_strength(cfg, target=args.calibrate_strength, grains=args.grains, run=run_crush)
        if args.json:
            print(dumps(cal))
        else:
            print(
                f"calibrated at h/d = {cal['spacing_ratio']:.4g}, delta/h = {cal['horizon_ratio']:.4g} "
                f"({cal['grains']} grains, {cal['split']} split, {len(cal['rounds'])} rounds, {cal['device']})"
            )
            print(
                f"characteristic strength {cal['characteristic_strength'] / 1e6:.4g} MPa "
                f"(target {cal['target_strength'] / 1e6:.4g}), Weibull modulus fit {cal['weibull_modulus_fit']:.3g}"
            )
            print("[crushing] values for a scene:")
            print(f"gc0 = {cal['gc0']:.4g}                 # J/m^2")
            print(f"reference_diameter = {cal['reference_diameter']:.4g}  # m")
            print(
                f"crushing_coefficient = {cal['crushing_coefficient']:.4g}  # F_c = kappa d^1.5 sqrt(E G_c); "
                f"0.8 F_c of a 1 mm grain = {cal['screening_force_1mm']:.3g} N"
            )
        return 0

    # Warp prints its banner and module loads on stdout: keep stdout for the summary only
    with contextlib.redirect_stdout(sys.stderr):
        summary, model, state, results, gcs = run_crush(
            cfg, n_grains=args.weibull, progress=not args.quiet, source=source
        )
    out = Path(cfg.output_dir)
    write_hdf5(out / "crush.h5", to_dict(cfg), summary, model, state, results, gcs)
    write_plot(out / "crush.png", results, summary["diameter"])
    summary["hdf5"] = str(out / "crush.h5")
    summary["xdmf"] = str(export_crush_xdmf(out / "crush.h5"))
    summary["plot"] = str(out / "crush.png")
    if args.json:
        print(dumps(summary))
    else:
        s = summary
        print(
            f"grain: d = {s['diameter'] * 1e3:.4g} mm, {s['n_points']} points, h = {s['spacing'] * 1e6:.1f} um, "
            f"delta = {s['horizon'] * 1e6:.1f} um, G_c = {s['critical_energy_release_rate']:.4g} J/m^2, "
            f"s_c = {s['critical_stretch']:.4g}"
        )
        print(f"peak force      {s['peak_force']:.4g} N at closure {s['peak_closure'] * 1e6:.3g} um")
        print(f"strength F/d^2  {s['strength'] / 1e6:.4g} MPa   ({s['stop_reason']})")
        vols = ", ".join(f"{v * 1e9:.4g}" for v in s["fragment_volumes"])
        print(f"fragments       {s['n_fragments']} (volumes mm^3: {vols})")
        print(
            f"fines           {s['fines_count']} pieces, {100 * s['fines_fraction']:.2f} % of {s['grain_volume'] * 1e9:.4g} mm^3"
        )
        if "weibull_modulus_fit" in s:
            print(
                f"weibull fit     m = {s['weibull_modulus_fit']:.3g}, sigma0 = {s['characteristic_strength_fit'] / 1e6:.4g} MPa "
                f"({s['n_grains']} grains, psi = {cfg.weibull.weibull_modulus})"
            )
        print(
            f"wall time       {s['wall_time']:.2f} s ({s['load_steps']} load steps, {s['adr_iterations']} ADR iterations, {s['device']})"
        )
        print(f"wrote           {summary['hdf5']}, {summary['plot']}")
    return 0
