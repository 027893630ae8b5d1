"""Non-smooth contact dynamics of rigid grains (``../shared/docs/METHOD.md`` §3).

Public API (docs/nscd.md): :class:`nscd.model.ModelBuilder` → :class:`nscd.model.Model`,
:class:`nscd.state.State`, :class:`nscd.contacts.Contacts`,
:class:`nscd.collision.CollisionPipeline`, :class:`nscd.solver.SolverPGS` (options
:class:`nscd.solver.SolverOptions`, per-device tuning :class:`nscd.tuning.SolverTuning`).
Submodules are imported on use so that ``import nscd`` stays cheap.
"""
