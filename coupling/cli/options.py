"""Options that several ``pdnscd`` commands share: the same flag, type and default, with each
command's own help text."""

from __future__ import annotations


def add_run_options(parser, *, no_progress: str, no_viz: str, wall_limit: str) -> None:
    """``--no-progress``, ``--no-viz`` and ``--wall-limit S`` (s, default None) of a command that runs scenes."""
    parser.add_argument("--no-progress", action="store_true", help=no_progress)
    parser.add_argument("--no-viz", action="store_true", help=no_viz)
    parser.add_argument("--wall-limit", type=float, default=None, metavar="S", help=wall_limit)
