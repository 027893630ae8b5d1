"""Child shapes of a screening's broken grains in worker processes (``[crushing] geometry_workers``).

:func:`coupling.breakage.replacement.children_from_fragments` of one broken grain depends on that
grain's fragments, pose, volume, G_c, shape and the [crushing] options alone (CoACD's seed is
``options.seed + fragment index``, no random state is shared between grains), so the grains
of one screening can be done in any process, in any order: :meth:`GeometryPool.map` returns
the same child shapes, bit for bit, in the order of its jobs, as the serial loop.

The pool (a :class:`concurrent.futures.ProcessPoolExecutor`) is made on first use and lives
across screenings; :meth:`GeometryPool.close` (``BreakageHook.close``, called when a run ends)
or, failing that, interpreter exit shuts it down. Workers start from the ``forkserver`` (a
fresh interpreter that never ran Warp or CoACD: the parent's CUDA context and CoACD's OpenMP
pool are not inherited, see geometry/decompose.py; ``spawn`` where there is no forkserver) with
numpy, scipy, trimesh and the replacement code preloaded; they do not import Warp. Each
worker's CoACD runs on ``usable CPUs // workers`` OpenMP threads (unless ``OMP_NUM_THREADS``
is set), so concurrent decompositions do not oversubscribe the cores (CoACD's pieces do not
depend on its thread count: tests/geometry/test_geometry_pool.py compares a compound made in a worker,
on fewer threads, with the serial one; so did OMP_NUM_THREADS = 1, 2, 4 by hand).

BLAS: the shape code's matrix products are tiny (a piece's ~32 vertices against the few
thousand edge-pair axes of a separating-axis test), and a multi-threaded OpenBLAS spends far
longer waking and spinning its threads than computing, the more so on busy cores. The
workers, and the serial loop of :meth:`GeometryPool.map`, run numpy's BLAS on one thread
(:func:`single_blas_thread`): the same result bit for bit (a product's elements are computed
the same way for any thread count); on a 2-core CPU a grain took half the time serially with
the other core busy, and a third to a quarter in a pool of 2 (docs/benchmarks.md, "Geometry
phase"); on idle cores it makes no difference.

Workers: ``geometry_workers = 1`` is the serial loop (no pool); ``0`` (automatic) at most
``min(usable CPUs (os.sched_getaffinity), 8)`` processes, ``N > 1`` at most N; a screening uses
at most one per job. A screening with fewer than :data:`MIN_POOL_JOBS` grains to shape runs
serially, and the pool is first started by one of at least :data:`MIN_START_JOBS` (start-up
about 1 s on a 2-core machine: not worth it for a screening of two or three grains). A pool
whose worker died is shut down and the screening's grains are done serially.

Under MPI (``mpirun -n N``, ``pdnscd batch``; docs/batch.md, "Geometry workers under mpirun"):

- *CPUs are shared among the ranks of a node.* Each rank's affinity mask usually holds all
  the node's CPUs (mpich binds nothing by default), so the automatic count is
  ``min(usable CPUs // ranks on this node, 8)`` (:func:`rank_cpus`, :func:`node_ranks`), at
  least 1 (1 = serial); a worker's CoACD threads are ``rank_cpus() // workers``. An explicit
  ``N > 1`` is N workers per rank. The ranks on this node are known without any MPI call
  here (a communicator split is collective: done lazily, at a rank's first big screening,
  it would deadlock the job): :func:`set_node_ranks` (``coupling.jobs.batch`` sets the size of
  its node communicator, split where every rank takes part), else the launcher's variables
  (``MPI_LOCALNRANKS``: MPICH's Hydra, Intel MPI; ``OMPI_COMM_WORLD_LOCAL_SIZE``: Open
  MPI), else, where ``mpi4py.MPI`` is already imported and initialised, the world size (an
  upper bound). Nothing here imports mpi4py: a serial run does not load MPI for this.
- *Workers never touch the job's MPI.* The forkserver is a fresh interpreter (fork + exec,
  which MPI libraries allow); its first preloaded module, :mod:`coupling.breakage._forkserver_env`,
  drops the launcher's variables (``PMI_*``, ``PMIX_*``, ``OMPI_*``, ``MPI_LOCALNRANKS``,
  ``MPI_LOCALRANKID``) from its environment, so from every worker's. Nothing preloaded or
  run by a job imports mpi4py; a worker does import the program's ``__main__`` module
  (multiprocessing's preparation): a script with ``from mpi4py import MPI`` at its top
  would initialise MPI there, which with the launcher's ``PMI_FD`` inherited aborted the
  worker (and wrote PMI commands to whatever that descriptor was in the worker); without
  them it is a harmless one-process MPI. Keep MPI code under ``if __name__ == "__main__":``
  (the ``pdnscd`` command does) and the workers load no MPI library at all.
- *Exit.* The pool is shut down by :meth:`GeometryPool.close` (``run_scene`` closes its
  hooks in a ``finally``, so a case that raises too), else by ``weakref.finalize`` at
  interpreter exit: Python's atexit handlers, which run before mpi4py's ``MPI_Finalize``
  (registered with ``Py_AtExit``, called after them). A worker whose rank died without
  either (SIGKILL, the OOM killer) exits by itself within about a second
  (:func:`_watch_parent`): nothing is left holding the launcher's output pipes.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import threading
import time
import weakref

__all__ = [
    "GeometryPool",
    "usable_cpus",
    "node_ranks",
    "set_node_ranks",
    "rank_cpus",
    "automatic_workers",
    "children_of_grains",
    "single_blas_thread",
    "MAX_AUTO_WORKERS",
    "MIN_POOL_JOBS",
    "MIN_START_JOBS",
    "LOCAL_SIZE_VARIABLES",
]

#: cap of the automatic worker count (geometry_workers = 0)
MAX_AUTO_WORKERS = 8
#: fewer grains to shape than this: serial (a warm pool costs ~1 ms a grain, a grain ~30-50 ms)
MIN_POOL_JOBS = 2
#: the pool is started by the first screening with at least this many grains to shape
MIN_START_JOBS = 4
#: modules the forkserver imports once, before it forks the workers (the first one drops the
#: MPI launcher's variables from its environment; none imports mpi4py)
PRELOAD = (
    "coupling.breakage._forkserver_env",
    "numpy",
    "scipy.spatial",
    "scipy.sparse.csgraph",
    "trimesh",
    "geometry.fragments",
    "geometry.properties",
    "coupling.breakage.replacement",
    "coupling.breakage.pd_exchange",
    "pd.strength",
    "coupling.breakage.geometry_pool",
)


def usable_cpus() -> int:
    """CPUs this process may run on (``os.sched_getaffinity``; ``os.cpu_count`` where missing)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


#: launcher variables holding the number of ranks on this node: MPICH's Hydra (also Intel
#: MPI, MVAPICH), Open MPI
LOCAL_SIZE_VARIABLES = ("MPI_LOCALNRANKS", "OMPI_COMM_WORLD_LOCAL_SIZE")

_NODE_RANKS: int | None = None


def set_node_ranks(n: int | None) -> int | None:
    """Ranks of this MPI job on this node, as an MPI program knows them (``coupling.jobs.batch``:
    the size of ``comm.Split_type(COMM_TYPE_SHARED)``, split where every rank takes part);
    ``None``: unknown again (:func:`node_ranks` falls back to the launcher's variables).
    Returns the value it replaces."""
    global _NODE_RANKS
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ValueError(f"set_node_ranks: {n!r} is not a rank count >= 1")
    prev, _NODE_RANKS = _NODE_RANKS, n
    return prev


def node_ranks() -> int:
    """Processes of this MPI job on this node (1 outside MPI): :func:`set_node_ranks`'s value,
    else the first of :data:`LOCAL_SIZE_VARIABLES` set by the launcher, else the world size
    where ``mpi4py.MPI`` is already imported and initialised (an upper bound: without a
    collective call, which could not be made here, the node's share is unknown). Never
    imports mpi4py nor calls a collective."""
    if _NODE_RANKS is not None:
        return _NODE_RANKS
    for var in LOCAL_SIZE_VARIABLES:
        try:
            n = int(os.environ.get(var, ""))
        except ValueError:
            continue
        if n >= 1:
            return n
    MPI = sys.modules.get("mpi4py.MPI")
    if MPI is not None:
        try:
            if MPI.Is_initialized() and not MPI.Is_finalized():
                return max(1, MPI.COMM_WORLD.Get_size())
        except Exception:  # noqa: BLE001 - a broken MPI module: counted as no MPI
            pass
    return 1


def rank_cpus() -> int:
    """This process's share of the usable CPUs: ``usable_cpus() // node_ranks()``, at least 1."""
    return max(1, usable_cpus() // node_ranks())


def automatic_workers() -> int:
    """Worker count of ``geometry_workers = 0``: ``min(rank_cpus(), MAX_AUTO_WORKERS)``, i.e.
    min(usable CPUs, 8) in a serial run and min(usable CPUs // ranks on this node, 8) under
    MPI (:func:`node_ranks`); 1 means serial."""
    return min(rank_cpus(), MAX_AUTO_WORKERS)


_BLAS_SYMBOLS = (
    ("openblas_get_num_threads", "openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
)


def _openblas_controls() -> list:
    """(get, set) ctypes functions of every OpenBLAS loaded in this process (Linux: from
    /proc/self/maps; elsewhere none)."""
    import ctypes

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ".so" in ln.split()[-1]})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, set_ in _BLAS_SYMBOLS:
            g, s = getattr(lib, get, None), getattr(lib, set_, None)
            if g is not None and s is not None:
                g.restype, g.argtypes = ctypes.c_int, []
                s.restype, s.argtypes = None, [ctypes.c_int]
                out.append((g, s))
                break
    return out


@contextlib.contextmanager
def single_blas_thread():
    """BLAS (numpy's OpenBLAS) on one thread inside the block, then as before.

    The geometry's matrix products are tiny (32 vertices × a few thousand SAT axes), and a
    multi-threaded OpenBLAS spends far longer waking and spinning its threads than computing
    when the other cores are busy: on a 2-core CPU with the other core busy a broken grain
    took 23 ms with one BLAS thread and 46 ms with two, with the same result bit for bit (each
    output element of a product is computed the same way whatever the thread count).
    threadpoolctl is used where installed, else OpenBLAS's own ``openblas_set_num_threads``;
    without either this does nothing."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
        return
    ctl = _openblas_controls()
    before = [g() for g, _s in ctl]
    for _g, s in ctl:
        s(1)
    try:
        yield
    finally:
        for (_g, s), n in zip(ctl, before):
            s(n)


def _children_job(job: dict):
    """One broken grain: ``children_from_fragments(**job)`` (module level: picklable)."""
    from coupling.breakage.replacement import children_from_fragments

    return children_from_fragments(**job)


def _watch_parent(pid: int, poll_s: float = 1.0) -> None:
    """Exit this worker once process ``pid`` (the pool's owner) is gone: a worker is the
    forkserver's child, blocked on a queue whose write end it holds itself, so it would
    outlive an owner killed without shutting the pool down. Waits on a pidfd (Linux),
    else polls every ``poll_s`` seconds."""
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        import select

        select.select([fd], [], [])
    else:
        while True:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            except PermissionError:  # a pid taken by another user's process: the owner is gone
                break
            time.sleep(poll_s)
    os._exit(1)


def _pooled_job(job: dict):
    """:func:`_children_job` in a worker: ``(worker pid, children)``."""
    return os.getpid(), _children_job(job)


def _worker_init(omp_threads: int, owner_pid: int | None = None) -> None:
    if owner_pid is not None:
        threading.Thread(target=_watch_parent, args=(int(owner_pid),), name="geometry-pool-owner", daemon=True).start()
    # CoACD (imported later, in this worker) reads OMP_NUM_THREADS when its libgomp loads
    if omp_threads > 0 and "OMP_NUM_THREADS" not in os.environ:
        os.environ["OMP_NUM_THREADS"] = str(int(omp_threads))
    # numpy's BLAS on one thread for good (a worker does nothing else: single_blas_thread)
    global _WORKER_BLAS
    _WORKER_BLAS = single_blas_thread()
    _WORKER_BLAS.__enter__()


_WORKER_BLAS = None


def _context():
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if ctx.get_start_method() == "forkserver":
        # takes effect when the forkserver (one per process) starts; __main__ is imported by
        # each worker anyway (multiprocessing's preparation), so it is not preloaded here
        ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def _shutdown(executor) -> None:
    try:
        executor.shutdown(wait=True, cancel_futures=True)
    except Exception:  # noqa: BLE001 - at exit, nothing left to report to
        pass


class GeometryPool:
    """Worker processes for :func:`coupling.breakage.replacement.children_from_fragments` (module doc).

    ``workers``: 0 automatic (:func:`automatic_workers`: the CPUs are divided among the MPI
    ranks of the node), 1 serial, N > 1 at most N processes. ``min_jobs`` /
    ``min_start_jobs``: :data:`MIN_POOL_JOBS` / :data:`MIN_START_JOBS` (tests set them to 1).
    ``start_time`` (s): what starting the pool took (the forkserver and one worker; the other
    workers start on demand); ``last_workers``: processes the last :meth:`map` could use
    (1 when it ran serially); ``last_pids``: the worker processes that did its jobs (empty
    when it ran serially).
    """

    def __init__(self, workers: int = 0, *, min_jobs: int = MIN_POOL_JOBS, min_start_jobs: int = MIN_START_JOBS):
        self.workers = int(workers)
        self.min_jobs = max(2, int(min_jobs))
        self.min_start_jobs = max(self.min_jobs, int(min_start_jobs))
        self.size = 0
        self.start_time = 0.0
        self.last_workers = 1
        self.last_pids: list[int] = []
        self.serial_fallbacks = 0
        self._executor = None
        self._finalizer = None
        self._lock = threading.Lock()

    @property
    def started(self) -> bool:
        return self._executor is not None

    def _pool_size(self) -> int:
        return automatic_workers() if self.workers == 0 else self.workers

    def _start(self):
        from concurrent.futures import ProcessPoolExecutor

        t0 = time.perf_counter()
        size = self._pool_size()
        omp = max(1, rank_cpus() // size)
        ex = ProcessPoolExecutor(
            max_workers=size, mp_context=_context(), initializer=_worker_init, initargs=(omp, os.getpid())
        )
        self._executor, self.size = ex, size
        self._finalizer = weakref.finalize(self, _shutdown, ex)
        ex.submit(os.getpid).result()  # the forkserver and a first worker
        self.start_time = time.perf_counter() - t0
        return ex

    def map(self, jobs: list) -> list:
        """``[children_from_fragments(**job) for job in jobs]``, in worker processes when worth it."""
        jobs = list(jobs)
        n = len(jobs)
        size = self._pool_size()
        use = n >= self.min_jobs and size > 1 and (self.started or n >= self.min_start_jobs)
        if not use:
            self.last_workers = 1
            self.last_pids = []
            with single_blas_thread():
                return [_children_job(j) for j in jobs]
        from concurrent.futures.process import BrokenProcessPool

        with self._lock:
            try:  # a worker that dies at start-up (its first job) breaks the pool too
                ex = self._executor if self.started else self._start()
                self.last_workers = min(n, self.size)
                done = list(ex.map(_pooled_job, jobs))
            except BrokenProcessPool as exc:
                from coupling.io.progress import get_logger

                get_logger("geometry_pool").warning("a worker died (%s); this screening's geometry runs serially", exc)
                self.close()
                self.serial_fallbacks += 1
                self.last_workers = 1
                self.last_pids = []
                with single_blas_thread():
                    return [_children_job(j) for j in jobs]
            self.last_pids = sorted({pid for pid, _kids in done})
            return [kids for _pid, kids in done]

    def close(self) -> None:
        """Shut the workers down (a later :meth:`map` starts new ones)."""
        fin, self._finalizer = self._finalizer, None
        self._executor = None
        if fin is not None:
            fin()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):  # a hook that is copied or pickled leaves its processes behind
        st = self.__dict__.copy()
        st.update(_executor=None, _finalizer=None, _lock=None)
        return st

    def __setstate__(self, st):
        self.__dict__.update(st)
        self._lock = threading.Lock()


def children_of_grains(jobs: list, pool: GeometryPool | None = None) -> list:
    """Child shapes of several broken grains: ``jobs`` are keyword dicts of
    :func:`coupling.breakage.replacement.children_from_fragments`; in ``pool`` when given (same result;
    without one: the plain loop, BLAS threads as they are)."""
    if pool is None:
        return [_children_job(j) for j in jobs]
    return pool.map(jobs)
