"""Input validation shared by every package.

One place for the messages a user sees when a value is out of range: they name the
key (``section.key``), where it came from (a file, a CLI flag) and the allowed range.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["ConfigError", "check_range", "check_choice", "check_positive"]


class ConfigError(ValueError):
    """A configuration value is invalid. The message names the key, the source and the range."""


def _where(source: str | None) -> str:
    return f" in {source}" if source else ""


def check_range(
    key: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
    source: str | None = None,
    integer: bool = False,
) -> None:
    """Raise :class:`ConfigError` unless ``low <= value <= high`` (bounds optional, inclusive or not)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}{_where(source)} must be a number, got {value!r}")
    if integer and int(value) != value:
        raise ConfigError(f"{key}{_where(source)} must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{key}{_where(source)} must be finite, got {value!r}")
    lo_ok = low is None or (value >= low if low_inclusive else value > low)
    hi_ok = high is None or (value <= high if high_inclusive else value < high)
    if not (lo_ok and hi_ok):
        lo = "-inf" if low is None else repr(low)
        hi = "inf" if high is None else repr(high)
        lb = "[" if (low is not None and low_inclusive) else "("
        hb = "]" if (high is not None and high_inclusive) else ")"
        raise ConfigError(f"{key}{_where(source)} = {value!r} is outside the allowed range {lb}{lo}, {hi}{hb}")


def check_positive(key: str, value: Any, *, source: str | None = None) -> None:
    """Raise :class:`ConfigError` unless ``value > 0``."""
    check_range(key, value, low=0.0, low_inclusive=False, source=source)


def check_choice(key: str, value: Any, choices, *, source: str | None = None) -> None:
    """Raise :class:`ConfigError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ConfigError(f"{key}{_where(source)} = {value!r} is not one of {sorted(choices)!r}")
