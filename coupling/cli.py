"""pdnscd: crushable sand, state-based peridynamics (PD) coupled with non-smooth contact dynamics (NSCD).

The ``pdnscd`` command line.

Each subcommand lives in its own module ``coupling/cmd_<name>.py`` exposing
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
    "crush": ("coupling.cmd_crush", "single-grain crushing check between rigid platens (PD)"),
    "shape": ("coupling.cmd_shape", "shape measures of a mesh file (volume, sphericity, convexity ...)"),
    "run": ("coupling.cmd_run", "run one scene (true triaxial test, crushable or not)"),
    "thornton": ("coupling.cmd_thornton", "regular-packing triaxial benchmark against Thornton (1979)"),
    "figures": ("coupling.cmd_figures", "paper figures and tables from a run or a sweep directory"),
    "batch": ("coupling.cmd_batch", "run a sweep of cases (serial or under mpirun)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pdnscd", description=__doc__.splitlines()[0].split(": ", 1)[1])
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
    try:
        return int(args._module.main(args) or 0)
    except ConfigError as exc:
        print(f"pdnscd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
