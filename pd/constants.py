"""Defaults of the PD method written once, importable without Warp (``coupling.breakage``
validates a scene's ``[pd]`` table without loading the kernels)."""

from __future__ import annotations

__all__ = ["HORIZON_RATIO"]

#: the paper's horizon δ / h, the default of every horizon ratio (pd.model.Discretisation, the scene's [pd])
HORIZON_RATIO = 3.015
