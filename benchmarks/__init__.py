"""Benchmark and study scripts (docs/benchmarks.md). Each runs as ``python -m benchmarks.NAME``
from the repository root (or ``python benchmarks/NAME.py``) and imports as
``from benchmarks import NAME``."""
