"""TOML scene files → nested ``@dataclass(kw_only=True)`` configs.

:func:`from_dict` builds a dataclass (and its nested dataclass fields) from a plain dict,
rejecting unknown keys with the list of known ones and naming the file, so a typo in a
scene never passes silently. Range checks live in each dataclass's ``__post_init__``
(:mod:`geometry.checks`); a :class:`~geometry.checks.ConfigError` raised there is re-raised
with the key's full dotted path and the file name.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

from geometry.checks import ConfigError

T = TypeVar("T")

__all__ = ["ConfigError", "from_dict", "load_toml", "to_dict"]


def load_toml(path: str | Path) -> dict:
    """Read a TOML file into a dict; a syntax error names the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:  # pragma: no cover - message passthrough
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from exc


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def from_dict(cls: type[T], data: dict | None, *, source: str | None = None, prefix: str = "") -> T:
    """Build ``cls`` from ``data``; unknown keys and bad values raise :class:`ConfigError`.

    ``prefix`` is the dotted path of ``data`` inside the file (for messages); ``source`` the
    file name. Nested dataclass fields are built recursively from sub-tables; a missing
    sub-table gives the field's default.
    """
    data = dict(data or {})
    where = f" in {source}" if source else ""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        sect = prefix.rstrip(".") or "top level"
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + k for k in unknown)}{where}; "
            f"known keys in [{sect}]: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        tp = hints.get(name)
        if _is_dataclass_type(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{name}{where} must be a table, got {value!r}")
            kwargs[name] = from_dict(tp, value, source=source, prefix=f"{prefix}{name}.")
        else:
            origin = typing.get_origin(tp)
            if origin in (tuple, list) and isinstance(value, list):
                value = tuple(value) if origin is tuple else list(value)
            if tp is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        if prefix and not msg.startswith(prefix):
            msg = prefix + msg
        if source and source not in msg:
            msg = f"{msg} (in {source})"
        raise ConfigError(msg) from None
    except TypeError as exc:
        raise ConfigError(f"[{prefix.rstrip('.') or 'top level'}]{where}: {exc}") from None


def to_dict(obj: Any) -> Any:
    """A dataclass config back to plain dicts (for HDF5 attributes and JSON)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    return obj
