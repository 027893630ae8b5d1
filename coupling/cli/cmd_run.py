"""``pdnscd run CONFIG [--json] [--out DIR] [--device DEV] [--resume | --overwrite] [--wall-limit S]``: one scene.

Prepares (or loads, ``specimen.file``) the consolidated specimen, shears it to
``triaxial.target_strain`` and writes the records file (docs/records.md). A progress bar on
stderr shows ε1, σ1, σ2, σ3, b, εv and the ETA; the summary (stdout, ``--json`` for JSON)
names the output file (and the ParaView ``run.xdmf`` written beside it, unless ``--no-viz``) and gives peak and final φ_m, η, εv, the largest deviations of b and
σ3 from target after 2 % axial strain, the particle count and the wall time.
``--wall-limit S`` (a cluster job's time limit less a margin): no shear step starts after S
wall seconds, nor a screening whose PD batch would not fit; the run ends with a checkpoint
(``stopped`` in the summary, exit status 1) and ``--resume`` goes on from there to exactly the
uninterrupted run.
A fresh run into a directory that already holds a run is refused unless ``--overwrite``
(docs/run_directory.md).
"""

from __future__ import annotations

import sys
from pathlib import Path

from coupling.cli.options import add_run_options
from coupling.io.jsonio import dumps


def add_arguments(parser) -> None:
    parser.add_argument("config", help="scene TOML file (configs/triaxial_*.toml)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--out", default=None, help="output directory (default runs/<scene name>)")
    parser.add_argument("--device", default=None, help="Warp device (cpu, cuda:0); default [nscd].device")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last checkpoint (else its last intact snapshot); "
        "a finished run is left as it is; an empty --out starts fresh",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run --out already holds (without it a fresh run into such a directory is refused)",
    )
    add_run_options(
        parser,
        no_progress="no progress bar on stderr",
        no_viz="do not write the ParaView run.xdmf at the end",
        wall_limit="stop cleanly (with a checkpoint) before S wall seconds; --resume goes on",
    )


def main(args) -> int:
    from coupling.sim.simulation import quiet_warp

    quiet_warp()  # keep stdout clean for --json
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import load_scene
    from geometry.checks import ConfigError

    scene = load_scene(args.config)
    out = Path(args.out) if args.out else Path("runs") / scene.name
    if args.resume and args.overwrite:
        raise ConfigError("--resume and --overwrite exclude each other (continue the run, or replace it)")
    summary = run_scene(
        scene,
        out_dir=out,
        resume=args.resume,
        progress=not args.no_progress,
        device=args.device,
        wall_limit_s=args.wall_limit,
        overwrite=args.overwrite,
    )
    if not args.no_viz:
        from coupling.io import paraview

        try:
            if paraview.has_snapshots(summary["output"]):
                summary["viz"] = str(paraview.export_run(summary["output"]))
        except Exception as exc:  # the run is done: a ParaView problem is reported, not fatal
            from coupling.io.progress import get_logger

            summary["viz_error"] = f"{type(exc).__name__}: {exc}"
            get_logger("run").warning("ParaView export failed: %s (retry with 'pdnscd export %s')", exc, out)
    if args.json:
        print(dumps(summary, indent=2))
    else:
        for k, v in summary.items():
            print(f"{k:40s} {v}")
    return 0 if summary.get("finished", False) else 1


if __name__ == "__main__":  # pragma: no cover
    from coupling.cli.main import main as cli_main

    sys.exit(cli_main(["run", *sys.argv[1:]]))
