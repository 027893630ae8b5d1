"""Work items spread over a group of MPI ranks, results in item order.

:func:`map_ordered` and :func:`map_chunked` split a list of work items (the PD analyses of
screening candidates) over the ranks of a communicator, or of the active :class:`WorkPool`,
and gather the results in item order, so a run gives the same answer for any number of
ranks. The receive and barrier helpers sleep between probes instead of spinning a core.
Without ``mpi4py`` or a communicator everything runs serially.
"""

from __future__ import annotations

import time
import traceback
from typing import Any, Callable, Iterable, Sequence

__all__ = [
    "map_ordered",
    "map_chunked",
    "WorkPool",
    "RemoteError",
    "current_pool",
    "mpi",
    "recv_polling",
    "barrier_polling",
]


def mpi():
    """``mpi4py.MPI`` or None when it is not importable (plain serial runs)."""
    try:
        from mpi4py import MPI
    except ImportError:  # pragma: no cover - mpi4py is a dependency
        return None
    return MPI


_POLL_S = 0.02


def recv_polling(comm, *, source: int, tag: int):
    """``comm.recv`` that sleeps between probes: a blocking MPICH receive spins a core, which
    would slow the case running beside the dispatcher thread (and every idle rank)."""
    status = mpi().Status()
    while not comm.iprobe(source=source, tag=tag, status=status):
        time.sleep(_POLL_S)
    return comm.recv(source=status.Get_source(), tag=tag)


def barrier_polling(comm) -> None:
    """``comm.Barrier`` that sleeps between tests (no spinning core while others finish)."""
    req = comm.Ibarrier()
    while not req.Test():
        time.sleep(_POLL_S)


class RemoteError(RuntimeError):
    """A work item raised on some rank; the message carries the item index and its traceback."""


def _run_items(func: Callable, items: Sequence, indices: Iterable[int]) -> list[tuple[int, bool, Any]]:
    out = []
    for i in indices:
        try:
            out.append((i, True, func(items[i])))
        except Exception:  # noqa: BLE001 - shipped to every rank, re-raised there
            out.append((i, False, traceback.format_exc()))
    return out


def _block(n: int, rank: int, size: int) -> range:
    """Contiguous block ``rank`` of ``size`` nearly equal blocks of ``range(n)`` (first ones larger)."""
    q, r = divmod(n, size)
    start = rank * q + min(rank, r)
    return range(start, start + q + (1 if rank < r else 0))


def _run_chunk(func: Callable, items: Sequence, block: range) -> list[tuple[int, bool, Any]]:
    if len(block) == 0:
        return []
    try:
        out = func([items[i] for i in block])
        out = list(out)
        if len(out) != len(block):
            raise ValueError(f"chunk function returned {len(out)} results for {len(block)} items")
    except Exception:  # noqa: BLE001 - shipped to every rank, re-raised there
        return [(block.start, False, traceback.format_exc())]
    return [(i, True, v) for i, v in zip(block, out)]


def _share(func: Callable, items: Sequence, rank: int, size: int, chunked: bool) -> list[tuple[int, bool, Any]]:
    """This rank's part: items ``i ≡ rank (mod size)``, or (chunked) contiguous block ``rank``."""
    if chunked:
        return _run_chunk(func, items, _block(len(items), rank, size))
    return _run_items(func, items, range(rank, len(items), size))


def _assemble(parts: Iterable[list[tuple[int, bool, Any]]], n: int) -> list:
    results: list[Any] = [None] * n
    failures = []
    for part in parts:
        for i, ok, value in part:
            if ok:
                results[i] = value
            else:
                failures.append((i, value))
    if failures:
        i, tb = min(failures)
        raise RemoteError(f"work item {i} (of {n}) raised:\n{tb}")
    return results


def map_ordered(func: Callable, items: Sequence, *, comm=None) -> list:
    """``[func(x) for x in items]`` spread over the ranks of ``comm``, results in item order.

    Collective: every rank of ``comm`` calls it with the same ``items`` and gets the full
    result list. Item ``i`` runs on rank ``i mod size`` and ``func`` must depend only on
    its item (seed per item, not per rank), so the answer is the same for any number of
    ranks. If any item raises, every rank raises :class:`RemoteError` for the lowest such
    index. ``comm=None`` uses the active :class:`WorkPool` if any (leader side), else runs
    serially.
    """
    return _map(func, items, comm=comm, chunked=False)


def map_chunked(func: Callable, items: Sequence, *, comm=None) -> list:
    """Like :func:`map_ordered`, but each rank gets one contiguous block of the items and
    ``func(list_of_items) -> list of results`` (same length) handles its block in one call,
    so a rank can batch its share (many grains in one PD model). The answer is the same for
    any number of ranks when each item's result does not depend on the other items of its
    block; a block that raises is reported at its first item's index.
    """
    return _map(func, items, comm=comm, chunked=True)


def _map(func: Callable, items: Sequence, *, comm, chunked: bool) -> list:
    items = list(items)
    if comm is None:
        pool = current_pool()
        if pool is not None:
            return pool.map(func, items, chunked=chunked)
        return _assemble([_share(func, items, 0, 1, chunked)], len(items))
    size, rank = comm.Get_size(), comm.Get_rank()
    mine = _share(func, items, rank, size, chunked)
    parts = comm.allgather(mine) if size > 1 else [mine]
    return _assemble(parts, len(items))


_POOL: "WorkPool | None" = None


def current_pool() -> "WorkPool | None":
    """The :class:`WorkPool` active on this rank (leader side), or None."""
    return _POOL


class WorkPool:
    """A rank group where the leader (rank 0 of ``comm``) runs the simulation and the other
    ranks only serve work: ``pool.map(func, items)`` on the leader sends ``func`` (a
    module-level, picklable function) and the items to the group, every rank takes items
    ``i ≡ rank (mod size)``, and the leader gets the results in item order.

    Leader::

        with WorkPool(comm) as pool:      # also makes map_ordered(func, items) use it
            results = pool.map(analyse, candidates)

    Other ranks: ``WorkPool(comm).serve()`` returns when the leader leaves its ``with``.
    """

    _TAG = 21

    def __init__(self, comm):
        self.comm = comm
        self.size = comm.Get_size()
        self.rank = comm.Get_rank()
        self._prev = None

    @property
    def is_leader(self) -> bool:
        return self.rank == 0

    def map(self, func: Callable, items: Sequence, *, chunked: bool = False) -> list:
        """Results of ``func`` over ``items`` in item order (``chunked``: see :func:`map_chunked`)."""
        if not self.is_leader:
            raise RuntimeError("WorkPool.map is called on the leader (rank 0 of the group) only; others call serve()")
        items = list(items)
        if self.size == 1:
            return _assemble([_share(func, items, 0, 1, chunked)], len(items))
        for r in range(1, self.size):
            self.comm.send(("map", func, items, chunked), dest=r, tag=self._TAG)
        parts = [_share(func, items, 0, self.size, chunked)]
        for r in range(1, self.size):
            parts.append(recv_polling(self.comm, source=r, tag=self._TAG + 1))
        return _assemble(parts, len(items))

    def serve(self) -> int:
        """Serve the leader's maps until it closes the pool; returns the number of maps served.

        Waiting ranks sleep between probes (no spinning core while the leader runs NSCD)."""
        if self.is_leader:
            raise RuntimeError("WorkPool.serve is for the non-leader ranks")
        served = 0
        while True:
            msg = recv_polling(self.comm, source=0, tag=self._TAG)
            if msg[0] == "close":
                return served
            _, func, items, chunked = msg
            mine = _share(func, items, self.rank, self.size, chunked)
            self.comm.send(mine, dest=0, tag=self._TAG + 1)
            served += 1

    def close(self) -> None:
        if self.is_leader and self.size > 1:
            for r in range(1, self.size):
                self.comm.send(("close",), dest=r, tag=self._TAG)

    def __enter__(self) -> "WorkPool":
        global _POOL
        if not self.is_leader:
            raise RuntimeError("use WorkPool as a context manager on the leader; other ranks call serve()")
        self._prev, _POOL = _POOL, self
        return self

    def __exit__(self, *exc) -> None:
        global _POOL
        _POOL = self._prev
        self.close()
