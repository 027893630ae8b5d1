"""``pdnscd batch SWEEP.toml [--resume] [--out DIR] [--device D] [--mps] [--wall-limit S]``: run a sweep, serial or under mpirun.

``mpirun -n K pdnscd batch sweep.toml`` spreads the cases over K ranks (dynamic: a rank
that finishes takes the next case); re-running the same command skips done cases and
continues interrupted ones from their checkpoints. Exit status 0 when every case is done,
1 when some failed (their tracebacks are in the manifest) or were stopped by ``--wall-limit``
(state ``stopped``, or not started: ``--resume`` goes on), 2 for a bad sweep file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from coupling.cli.options import add_run_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sweep", type=Path, help="sweep TOML ([sweep] base = scene file, [parameters] lists)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="sweep output directory (default: runs/<sweep.name> in the current directory)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue a sweep in --out (requires its manifest); done cases are skipped",
    )
    parser.add_argument(
        "--device", default="auto", help="auto (CUDA if present), cpu, cuda (cuda:<local rank mod devices>) or cuda:N"
    )
    parser.add_argument(
        "--mps",
        action="store_true",
        help="start the CUDA MPS control daemon for this job unless one runs (several ranks on "
        "one GPU); without it a missing daemon is only warned about",
    )
    add_run_options(
        parser,
        no_progress="no progress bar per case (with several ranks it goes to cases/<name>/run.log)",
        no_viz="do not write ParaView XDMF files for finished cases",
        wall_limit="a job's time limit less a margin (s): cases stop cleanly with a checkpoint before S "
        "seconds, none starts in the last 10 %%; re-run with --resume to go on",
    )
    parser.add_argument(
        "--status",
        action="store_true",
        help="print the state of every case from the manifest in --out and exit (runs nothing)",
    )


def print_status(sweep, out: Path) -> int:
    """One line per case of ``sweep``: state, attempts, rank, elapsed time, first error line."""
    from coupling.jobs.sweep import MANIFEST_NAME, Manifest
    from geometry.checks import ConfigError

    if not (Path(out) / MANIFEST_NAME).is_file():
        raise ConfigError(f"--status: no sweep manifest {Path(out) / MANIFEST_NAME} (run the sweep first)")
    data = Manifest.read(out)
    counts: dict[str, int] = {}
    for case in sweep.cases:
        e = data["cases"].get(case.name, {"state": "pending", "attempts": 0})
        counts[e["state"]] = counts.get(e["state"], 0) + 1
        el = e.get("elapsed_s")
        line = f"{case.name:40s} {e['state']:8s} attempts {e.get('attempts', 0)}"
        if e.get("rank") is not None:
            line += f"  rank {e['rank']}"
        if el is not None:
            line += f"  {el:9.1f} s"
        if e["state"] == "failed" and e.get("traceback"):
            line += "  " + e["traceback"].strip().splitlines()[-1][:100]
        print(line)
    print(", ".join(f"{n} {s}" for s, n in sorted(counts.items())) + f" of {len(sweep.cases)}")
    return 0


def main(args: argparse.Namespace) -> int:
    from coupling.jobs.batch import run_sweep
    from coupling.jobs.sweep import load_sweep

    sweep = load_sweep(args.sweep)
    if args.no_viz:
        sweep.config.viz = False
    out = args.out if args.out is not None else Path("runs") / sweep.config.name
    if args.status:
        return print_status(sweep, out)
    data = run_sweep(
        sweep,
        out_dir=out,
        resume=args.resume,
        device=args.device,
        progress=not args.no_progress,
        mps=args.mps,
        wall_limit_s=args.wall_limit,
    )
    states = [e["state"] for e in data["cases"].values()]
    failed = [n for n, e in data["cases"].items() if e["state"] == "failed"]
    left = len(states) - states.count("done") - len(failed)
    from mpi4py import MPI

    if MPI.COMM_WORLD.Get_rank() == 0:
        print(
            f"sweep {sweep.config.name}: {states.count('done')} done, {len(failed)} failed"
            + (f", {left} not finished" if left else "")
            + f" of {len(states)} -> {Path(out) / 'manifest.json'}"
        )
        for n in failed:
            print(f"  failed: {n} (traceback in the manifest)")
        if left:
            print(
                f"  {left} case(s) stopped or not started (wall limit): go on with "
                f"'pdnscd batch {args.sweep} --out {out} --resume'"
            )
    return 1 if failed or left else 0
