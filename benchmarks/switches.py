"""``off``/``on``/``both`` options of the benchmark scripts (``both``: the two variants side by
side): one definition."""

from __future__ import annotations

#: the values each choice of such an option stands for
SWITCH = {"off": (False,), "on": (True,), "both": (False, True)}


def add_switch(parser, flag: str, *, default: str = "off", help: str | None = None) -> None:
    """An ``off``/``on``/``both`` option ``flag``; :data:`SWITCH` gives the values of its choice."""
    parser.add_argument(flag, choices=tuple(SWITCH), default=default, help=help)
