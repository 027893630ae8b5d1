"""State-based peridynamics of sand grains in Warp (issue 2; docs/pd.md).

Submodules (imported on use, so ``import pd`` stays light):
``pd.strength`` (eq. 2, 3, 4), ``pd.model`` (Material, Discretisation, ModelBuilder, Model),
``pd.state`` (State), ``pd.solver`` (ADROptions: physics and numerics, SolverADR),
``pd.tuning`` (ADRTuning: the bond kernels' per-device tuning, same results), ``pd.loads``
(PlatenLoad, PointForceLoad), ``pd.fragments`` (fragment_labels, find_fragments),
``pd.crushing`` (CrushOptions, crush_grains, GrainAnalysisOptions), ``pd.stress`` (host-side
stress checks).
"""

__all__ = ["strength", "model", "state", "solver", "tuning", "loads", "fragments", "crushing", "stress"]
