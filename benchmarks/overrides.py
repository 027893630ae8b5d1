"""``--set KEY=VALUE`` options of the benchmark scripts: one parser."""

from __future__ import annotations


def parse_value(text: str):
    """An int, else a float, else true/false as a bool, else the text."""
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text, text)


def parse_overrides(items, *, tool: str) -> dict:
    """{"solver.max_iterations": 1500, ...} from ["solver.max_iterations=1500", ...]; an item
    without "=" stops ``tool`` with a one-line message."""
    out = {}
    for it in items or []:
        key, sep, val = it.partition("=")
        if not sep or not key:
            raise SystemExit(f"{tool}: --set {it!r}: expected KEY=VALUE")
        out[key] = parse_value(val)
    return out
