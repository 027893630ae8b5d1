"""pdnscd: crushable sand, state-based peridynamics (PD) coupled with non-smooth contact dynamics (NSCD).

The ``pdnscd`` command line.

Each subcommand lives in its own module ``coupling/cli/cmd_<name>.py`` exposing
``add_arguments(parser)`` and ``main(args) -> int``. Modules import their heavy
dependencies (Warp kernels, PD, CoACD) inside ``main`` so that a command pays only for
what it uses: ``pdnscd run`` of a non-crushable scene never imports :mod:`pd`.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from geometry.checks import ConfigError

#: subcommand name → (module, one-line help)
COMMANDS = {
    "crush": ("coupling.cli.cmd_crush", "single-grain crushing check between rigid platens (PD)"),
    "shape": ("coupling.cli.cmd_shape", "shape measures of a mesh file (volume, sphericity, convexity ...)"),
    "run": ("coupling.cli.cmd_run", "run one scene (true triaxial test, crushable or not)"),
    "thornton": ("coupling.cli.cmd_thornton", "regular-packing triaxial benchmark against Thornton (1979)"),
    "figures": ("coupling.cli.cmd_figures", "paper figures and tables from a run or a sweep directory"),
    "batch": ("coupling.cli.cmd_batch", "run a sweep of cases (serial or under mpirun)"),
    "export": ("coupling.cli.cmd_export", "ParaView files (XDMF) of a run or crush output directory"),
}


#: commands that run on several MPI ranks; the others are one process each
MPI_COMMANDS = {"batch"}

#: environment variables through which MPI launchers (MPICH/Hydra, Intel MPI, Open MPI,
#: MVAPICH, PMIx) give each process the size of the job
_MPI_SIZE_VARS = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE", "PMIX_SIZE", "MPI_LOCALNRANKS")


def package_version() -> str:
    """The installed distribution's version (``unknown`` when run from a source tree without metadata)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pdnscd")
    except PackageNotFoundError:  # pragma: no cover - source tree, never installed
        return "unknown"


def mpi_world_size(environ=None) -> int:
    """The MPI job size an MPI launcher announced to this process (1 when not under mpirun)."""
    import os

    env = os.environ if environ is None else environ
    sizes = []
    for var in _MPI_SIZE_VARS:
        try:
            sizes.append(int(env.get(var, "")))
        except ValueError:
            continue
    return max(sizes, default=1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pdnscd", description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("--version", action="version", version=f"pdnscd {package_version()}")
    parser.add_argument(
        "--log-level",
        default="info",
        choices=("debug", "info", "warning", "error"),
        help="messages on stderr (default info; progress lines are info)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, (modname, helptext) in COMMANDS.items():
        mod = importlib.import_module(modname)
        p = sub.add_parser(name, help=helptext, description=helptext)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from coupling.io.progress import setup_logging

    setup_logging(args.log_level)
    size = mpi_world_size()
    if size > 1 and args.command not in MPI_COMMANDS:
        print(
            f"pdnscd {args.command}: error: started as one of {size} MPI processes, but '{args.command}' runs "
            f"in one process (allowed under mpirun: {', '.join(sorted(MPI_COMMANDS))}); run it without mpirun, "
            "or sweep cases with 'mpirun -n K pdnscd batch SWEEP.toml'",
            file=sys.stderr,
        )
        return 2
    try:
        return int(args._module.main(args) or 0)
    except ConfigError as exc:
        print(f"pdnscd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
