"""JSON output of the ``pdnscd`` commands: strict JSON, NaN and ±inf written as ``null``.

Python's :func:`json.dumps` writes ``NaN`` and ``Infinity``, which are not JSON and which
``jq``, JavaScript and many JSON readers reject. :func:`dumps` converts them (and numpy
scalars/arrays, tuples, paths, dataclasses) first and then refuses any that remain.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

__all__ = ["json_safe", "dumps"]


def json_safe(obj: Any) -> Any:
    """Numpy scalars/arrays, tuples, paths and dataclasses → plain JSON types (NaN, ±inf → None)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: json_safe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist") and callable(obj.tolist):  # numpy arrays and scalars
        return json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return repr(obj)


def dumps(obj: Any, **kwargs) -> str:
    """``json.dumps`` of :func:`json_safe` ``(obj)`` with ``allow_nan=False`` (strict JSON)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)
