"""Per-device performance tuning of :class:`nscd.solver.SolverPGS`.

:class:`nscd.solver.SolverOptions` holds what changes the results (physics and numerics);
:class:`SolverTuning` holds what only changes how fast they come: every field here gives the
same steps bit for bit on the CPU, and on CUDA the same steps up to the order of the atomic
adds onto force-controlled walls, which no launch shape fixes (docs/nscd.md). ``SolverPGS``
takes ``tuning=None`` as :meth:`SolverTuning.for_device` of the model's device.
"""

from __future__ import annotations

from dataclasses import dataclass

from geometry.checks import ConfigError, check_range

__all__ = ["SolverTuning"]


@dataclass(kw_only=True)
class SolverTuning:
    """How :class:`nscd.solver.SolverPGS` runs its sweeps (no field changes the results)."""

    #: contact_colored, jacobi: host reads of the on-device converged flag, one every this many sweeps (0: never)
    residual_check_every: int = 10
    #: contact_colored, jacobi on CUDA: the sweeps between two host checks replayed as one CUDA graph
    graph_sweeps: bool = True
    #: contact_colored: the last colours holding at most this many contacts in all swept by one thread (0: off)
    contact_colour_tail_max: int = 4

    def __post_init__(self):
        check_range("tuning.residual_check_every", self.residual_check_every, low=0, high=100000, integer=True)
        if not isinstance(self.graph_sweeps, bool):
            raise ConfigError(f"tuning.graph_sweeps = {self.graph_sweeps!r} must be true or false")
        check_range("tuning.contact_colour_tail_max", self.contact_colour_tail_max, low=0, high=100000, integer=True)

    @classmethod
    def for_device(cls, device) -> "SolverTuning":
        """The tuning of ``device`` (a Warp device or its name): CUDA graphs on CUDA only (the
        CPU has none); the check interval and the colour tail are the defaults on every device
        (docs/nscd.md)."""
        import warp as wp

        return cls(graph_sweeps=bool(wp.get_device(device).is_cuda))
