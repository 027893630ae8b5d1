"""Recorded launch plans (pd and nscd solvers, nscd collision), cached by the identity of the
arrays' owners they were built for."""

from __future__ import annotations

from typing import Callable

__all__ = ["PlanCache"]


class PlanCache:
    """Plans (lists of recorded ``wp.launch(record_cmd=True)`` commands) keyed by the ``id()`` of
    the objects whose arrays they bind (states, contacts) and by plain values (dt, ...).

    An entry keeps its objects alive, so their ids cannot be reused while it is cached; past
    ``size`` entries the cache is emptied (then ``on_clear()``, for anything that holds the
    plans' arrays, such as CUDA graphs of them) before the new plan is stored.
    """

    def __init__(self, size: int = 8, *, on_clear: Callable[[], None] | None = None):
        self.size = int(size)
        self.on_clear = on_clear
        self._entries: dict = {}

    def get(self, objects: tuple, values: tuple, build: Callable[[], object]):
        """(plan, key) for ``objects`` and ``values``; ``build()`` makes the plan on a miss."""
        key = tuple(id(o) for o in objects) + tuple(values)
        entry = self._entries.get(key)
        if entry is None:
            if len(self._entries) > self.size:
                self._entries.clear()
                if self.on_clear is not None:
                    self.on_clear()
            entry = self._entries[key] = (objects, build())
        return entry[1], key

    def __len__(self) -> int:
        return len(self._entries)
