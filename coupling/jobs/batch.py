"""Sweeps of cases under MPI: expansion, dynamic scheduling, a crash-safe manifest.

A sweep TOML names a base scene file, fixed values for some scene keys (``[set]``, applied
to every case, not part of the names) and lists of values for others (``[parameters]``); every
combination (``mode = "product"``) or every position (``mode = "zip"``) becomes one *case*
with a stable name built from its values (``b0.25_s3-1.5MPa_NC_seed1``). Cases run one per
rank: rank 0 hands them out (a dispatcher thread beside its own worker), a rank that
finishes takes the next. Each case writes its own directory ``<out>/cases/<name>/``; the
sweep manifest ``<out>/manifest.json`` (written atomically by rank 0 after every change)
records each case's state: ``pending``, ``running`` (rank, start), ``done`` (summary) or
``failed`` (traceback). Re-running the same command (or ``--resume``) skips done cases and
continues the others from their last checkpoint. The same code runs with K = 1 and without
``mpirun`` (no threads, no messages).

A case with ``[sweep] ranks_per_case > 1`` runs on a rank group whose leader runs the case
and whose other ranks serve its PD work (:class:`coupling.parallel.WorkPool`). The sweep
file, its cases and the manifest are :mod:`coupling.jobs.sweep`'s.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import shutil
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Callable, Sequence

from coupling.io.atomic import atomic_write_text
from coupling.io.jsonio import json_safe
from coupling.jobs.sweep import MANIFEST_NAME, Manifest, Sweep, _now, load_sweep, validate_cases
from coupling.parallel import WorkPool, barrier_polling, mpi, recv_polling
from geometry.checks import ConfigError

__all__ = [
    "run_sweep",
    "sweep_lock",
    "rank_device",
    "local_device",
    "mps_pipe_directory",
    "mps_running",
    "mps_warning",
    "start_mps",
    "stop_mps",
]

#: no case starts in the last share of a --wall-limit (specimen preparation is never cut)
WALL_LIMIT_START_SHARE = 0.9


# --------------------------------------------------------------------------- runners
def run_scene_case(
    scene: dict,
    *,
    out_dir: Path,
    resume: bool,
    progress: bool,
    device: str,
    source: str,
    wall_limit_s: float | None = None,
) -> dict:
    """Default runner: build :class:`coupling.sim.scene.Scene` and call :func:`coupling.jobs.run.run_scene`."""
    from coupling.io.config_io import from_dict
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import Scene

    sc = from_dict(Scene, scene, source=source)
    # the manifest owns the case directories: a case that has not run yet replaces whatever is there
    return run_scene(
        sc,
        out_dir=out_dir,
        resume=resume,
        progress=progress,
        device=device,
        overwrite=not resume,
        wall_limit_s=wall_limit_s,
    )


def _resolve(spec: str) -> Callable:
    modname, _, attr = spec.partition(":")
    try:
        mod = importlib.import_module(modname)
        return getattr(mod, attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"sweep.runner = {spec!r} cannot be imported: {exc}") from None


# --------------------------------------------------------------------------- devices
_LOCAL_DEVICE = "cpu"


def rank_device(requested: str = "auto", *, local_rank: int = 0) -> str:
    """The Warp device of one rank: ``cpu``, ``cuda:<local_rank mod device count>``, or as given.

    ``requested`` is ``auto`` (CUDA if present, else CPU), ``cpu``, ``cuda`` or ``cuda:N``.
    """
    if requested == "cpu" or requested.startswith("cuda:"):
        from coupling.jobs.run import check_device

        return check_device("--device", requested)  # a one-line error listing the devices there are
    if requested not in ("auto", "cuda"):
        raise ConfigError(f"--device = {requested!r} must be one of auto, cpu, cuda, cuda:N")
    import warp as wp

    wp.config.quiet = True
    wp.init()
    n = wp.get_cuda_device_count()
    if n == 0:
        if requested == "cuda":
            raise ConfigError("--device cuda: no CUDA device on this host (use --device cpu or auto)")
        return "cpu"
    return f"cuda:{local_rank % n}"


def local_device() -> str:
    """The device :func:`run_sweep` chose for this rank (``cpu`` outside a sweep)."""
    return _LOCAL_DEVICE


# --------------------------------------------------------------------------- CUDA MPS
#: default pipe directory of the CUDA MPS control daemon (``nvidia-cuda-mps-control -d``)
MPS_DEFAULT_PIPE_DIRECTORY = "/tmp/nvidia-mps"
MPS_CONTROL = "nvidia-cuda-mps-control"


def mps_pipe_directory(env=None) -> Path:
    """The MPS pipe directory the CUDA processes of this job would connect through:
    ``CUDA_MPS_PIPE_DIRECTORY``, else /tmp/nvidia-mps."""
    env = os.environ if env is None else env
    return Path(env.get("CUDA_MPS_PIPE_DIRECTORY") or MPS_DEFAULT_PIPE_DIRECTORY)


def mps_running(env=None) -> bool:
    """Whether a CUDA MPS control daemon serves this job: its ``control`` pipe exists in
    :func:`mps_pipe_directory` (the daemon creates it on start and removes it on quit)."""
    return (mps_pipe_directory(env) / "control").exists()


def mps_warning(devices: Sequence[str], mine: str, *, running: bool) -> str | None:
    """A one-line warning when ``mine`` is a CUDA device that several ranks of this host share
    (``devices``: the device of every rank on the host) and MPS is not ``running``; else None.

    Without MPS the kernels of the processes on one GPU time-slice: at 1,000 grains (H100)
    two processes took 37.4 and 53.5 ms a step against 25.6 ms alone, three under MPS
    26.6–29.1 ms (docs/benchmarks.md)."""
    if not str(mine).startswith("cuda") or running:
        return None
    k = sum(1 for d in devices if d == mine)
    if k < 2:
        return None
    return (
        f"warning: {k} ranks share {mine} without CUDA MPS (no control pipe in {mps_pipe_directory()}): "
        f"their kernels time-slice; start it with 'nvidia-cuda-mps-control -d' or run pdnscd batch --mps"
    )


def start_mps(env=None, *, wait_s: float = 10.0) -> bool:
    """Start the CUDA MPS control daemon (``nvidia-cuda-mps-control -d``) unless one runs;
    returns True when this call started it. Waits up to ``wait_s`` s for its control pipe.
    Raises ConfigError (one line) when the program is missing or the daemon does not come up."""
    import shutil
    import subprocess

    env = dict(os.environ if env is None else env)
    if mps_running(env):
        return False
    exe = shutil.which(MPS_CONTROL, path=env.get("PATH"))
    if exe is None:
        raise ConfigError(f"--mps: {MPS_CONTROL} is not on PATH (install the NVIDIA driver utilities or drop --mps)")
    mps_pipe_directory(env).mkdir(parents=True, exist_ok=True)
    res = subprocess.run([exe, "-d"], env=env, capture_output=True, text=True, timeout=60)
    if res.returncode != 0:
        msg = (res.stderr or res.stdout).strip().splitlines()
        raise ConfigError(f"--mps: '{MPS_CONTROL} -d' exited {res.returncode}" + (f": {msg[-1]}" if msg else ""))
    t0 = time.monotonic()
    while not mps_running(env):
        if time.monotonic() - t0 > wait_s:
            raise ConfigError(
                f"--mps: no MPS control pipe in {mps_pipe_directory(env)} {wait_s:g} s after '{MPS_CONTROL} -d'"
            )
        time.sleep(0.05)
    return True


def stop_mps(env=None) -> None:
    """Quit the MPS control daemon (``echo quit | nvidia-cuda-mps-control``), if one runs."""
    import shutil
    import subprocess

    env = dict(os.environ if env is None else env)
    exe = shutil.which(MPS_CONTROL, path=env.get("PATH"))
    if exe is None or not mps_running(env):
        return
    subprocess.run([exe], input="quit\n", env=env, capture_output=True, text=True, timeout=60)


# --------------------------------------------------------------------------- running cases
_TAG_REQ = 11
_TAG_ASSIGN = 12


def _batch_logger():
    """The ``pdnscd.batch`` logger: to the process's original stderr (the job's log), never to a
    case's redirected stderr (its run.log), whichever thread logs."""
    import logging

    log = logging.getLogger("pdnscd.batch")
    if not log.handlers:
        h = logging.StreamHandler(sys.__stderr__)
        h.setFormatter(logging.Formatter("%(asctime)s pdnscd.batch: %(message)s", datefmt="%H:%M:%S"))
        log.addHandler(h)
        log.propagate = False
    if logging.getLogger("pdnscd").level == logging.NOTSET:  # no --log-level (library use): info
        log.setLevel(logging.INFO)
    else:
        log.setLevel(logging.NOTSET)  # the pdnscd logger's level (pdnscd --log-level)
    return log


def _log(msg: str) -> None:
    _batch_logger().info(msg)


def _execute(
    runner: Callable,
    sweep: Sweep,
    name: str,
    out_dir: Path,
    resume: bool,
    device: str,
    progress: bool,
    log_to_file: bool,
    deadline: float | None = None,
):
    """Run one case; returns ``("done", summary, elapsed)``, ``("stopped", summary, elapsed)`` (its
    wall limit, ``deadline`` on :func:`time.monotonic`, stopped it) or ``("failed", traceback, elapsed)``."""
    case = sweep.case(name)
    case_dir = out_dir / "cases" / name
    case_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(case_dir / "scene.json", json.dumps(case.scene, indent=1))
    t0 = time.monotonic()
    source = f"{sweep.base_path} (case {name} of {sweep.source})"
    with contextlib.ExitStack() as stack:
        if log_to_file:
            fh = stack.enter_context(open(case_dir / "run.log", "a", encoding="utf-8"))
            stack.enter_context(contextlib.redirect_stdout(fh))
            stack.enter_context(contextlib.redirect_stderr(fh))
        try:
            kw = {} if deadline is None else {"wall_limit_s": max(deadline - time.monotonic(), 0.0)}
            summary = runner(
                case.scene, out_dir=case_dir, resume=resume, progress=progress, device=device, source=source, **kw
            )
        except Exception:  # a failing case must not stop the sweep
            tb = traceback.format_exc()
            if log_to_file:
                print(tb, file=sys.stderr)
            return "failed", tb, time.monotonic() - t0
        summary = json_safe(summary if summary is not None else {})
        if not isinstance(summary, dict):
            summary = {"result": summary}
        if sweep.config.viz:
            try:
                summary["viz"] = [str(p.relative_to(case_dir)) for p in _write_viz(case_dir)]
            except Exception:  # the run itself is done: a viz problem is reported, not fatal
                summary["viz_error"] = traceback.format_exc()
                _log(f"case {name}: ParaView export failed (see the manifest's viz_error)")
        if deadline is not None and summary.get("finished") is False:
            return "stopped", summary, time.monotonic() - t0
        return "done", summary, time.monotonic() - t0


def _write_viz(case_dir: Path) -> list[Path]:
    """ParaView XDMF for every records file of a finished case; returns the XDMF paths."""
    from coupling.io import paraview

    out = []
    for h5 in sorted(case_dir.glob("*.h5")):
        if h5.name.endswith(".viz.h5") or h5.name.startswith("checkpoint"):
            continue
        if paraview.has_snapshots(h5):
            out.append(paraview.export_run(h5))
    return out


def _report(manifest: Manifest, name: str, status: str, payload, elapsed: float, rank: int) -> None:
    if status == "done":
        manifest.mark_done(name, payload, elapsed)
    elif status == "stopped":
        manifest.mark_stopped(name, payload, elapsed)
    else:
        manifest.mark_failed(name, payload, elapsed)
    c = manifest.counts()
    _log(
        f"case {name} {status} on rank {rank} in {elapsed:.1f} s "
        f"[{c['done']} done, {c['failed']} failed, {c['stopped']} stopped, {c['running']} running, "
        f"{c['pending']} pending]"
    )


def run_sweep(
    sweep: Sweep | str | Path,
    *,
    out_dir: str | Path,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    comm=None,
    mps: bool = False,
    wall_limit_s: float | None = None,
) -> dict:
    """Run every case of ``sweep`` not yet done; returns the manifest dict (on every rank).

    Under ``mpirun -n K`` rank 0 runs a dispatcher thread that hands out cases one at a
    time while its main thread works on cases like every other rank. With one rank no
    thread or message is used. ``resume=True`` requires an existing manifest in ``out_dir``;
    either way done cases are skipped and interrupted or failed ones continue from their
    checkpoint. ``progress`` passes the runner's progress display through: to the terminal
    with one rank, to ``cases/<name>/run.log`` (with the rest of the case's output) with several.
    Ranks of one host that share a CUDA device want CUDA MPS (:func:`mps_warning` warns
    when it is missing); ``mps=True`` starts its control daemon for the job (:func:`start_mps`).
    ``wall_limit_s`` (a job's time limit less a margin): each case runs with the time left
    (the runner gets ``wall_limit_s=``; :func:`coupling.jobs.run.run_scene` stops with a checkpoint),
    a case so stopped is ``stopped`` in the manifest, and no case starts after
    :data:`WALL_LIMIT_START_SHARE` of the limit; re-run with ``resume=True`` to go on.
    """
    if wall_limit_s is not None and not float(wall_limit_s) > 0:
        raise ConfigError(f"--wall-limit = {wall_limit_s!r} must be > 0 s")
    with contextlib.ExitStack() as stack:
        return _run_sweep(
            sweep,
            out_dir=out_dir,
            resume=resume,
            device=device,
            progress=progress,
            comm=comm,
            stack=stack,
            mps=mps,
            wall_limit_s=wall_limit_s,
        )


@contextlib.contextmanager
def sweep_lock(out_dir: Path):
    """Exclusive lock on a sweep directory (``.lock``, fcntl): two jobs never run one sweep at once.

    Held by an open file: a killed job releases it with its process."""
    import fcntl
    import socket

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / ".lock"
    fh = open(path, "a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise ConfigError(
                f"another pdnscd batch is running on {out_dir} ({holder}); wait for it to end or use another --out"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()} since {_now()}\n")
        fh.flush()
        yield path
    finally:
        fh.close()


def _run_sweep(sweep, *, out_dir, resume, device, progress, comm, stack, mps=False, wall_limit_s=None) -> dict:
    global _LOCAL_DEVICE
    t_start = time.monotonic()
    deadline = None if wall_limit_s is None else t_start + float(wall_limit_s)
    start_by = None if wall_limit_s is None else t_start + WALL_LIMIT_START_SHARE * float(wall_limit_s)
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    out_dir = Path(out_dir).resolve()
    MPI = mpi()
    if comm is None and MPI is not None:
        comm = MPI.COMM_WORLD
    size = comm.Get_size() if comm is not None else 1
    rank = comm.Get_rank() if comm is not None else 0
    local_rank, node_size, node = 0, 1, None
    if size > 1 and MPI is not None:
        node = comm.Split_type(MPI.COMM_TYPE_SHARED, key=rank)
        local_rank, node_size = node.Get_rank(), node.Get_size()
    if mps:  # before rank_device below makes the first CUDA context
        _start_mps(device, local_rank, node, stack)

    # rank 0 validates and opens the manifest; errors reach every rank
    err = None
    if rank == 0:
        try:
            if out_dir.exists() and not out_dir.is_dir():
                raise ConfigError(f"--out {out_dir} is an existing file, not a directory")
            if resume and not (out_dir / MANIFEST_NAME).is_file():
                raise ConfigError(f"--resume: no sweep manifest {out_dir / MANIFEST_NAME} to resume")
            validate_cases(sweep)
            rank_device(device, local_rank=0)  # a bad --device is refused before anything is written
            runner = _resolve(sweep.config.runner)
            stack.enter_context(sweep_lock(out_dir))
            manifest = Manifest.open(out_dir, sweep)
        except Exception as exc:  # noqa: BLE001 - re-raised on all ranks
            err = exc
    if size > 1:
        err = comm.bcast(err, root=0)
    if err is not None:
        raise err
    runner = _resolve(sweep.config.runner)

    _LOCAL_DEVICE = dev = rank_device(device, local_rank=local_rank)
    devices = node.allgather(dev) if node is not None else [dev]
    _warn_mps(devices, dev, local_rank)
    if node is not None:
        node.Free()
    # the automatic geometry worker count divides the node's CPUs among its ranks
    # (coupling/breakage/geometry_pool.py: known here, where every rank takes part in the split)
    from coupling.breakage.geometry_pool import set_node_ranks

    stack.callback(set_node_ranks, set_node_ranks(node_size))

    if size == 1:
        todo = manifest.todo([c.name for c in sweep.cases])
        _log(f"sweep {sweep.config.name}: {len(sweep.cases)} cases, {len(todo)} to run, 1 rank")
        for k, name in enumerate(todo):
            if start_by is not None and time.monotonic() >= start_by:
                _log(f"wall limit: {len(todo) - k} case(s) not started; re-run with --resume")
                break
            resumed = manifest.mark_running(name, 0)
            _log(f"case {name} {'resumes' if resumed else 'starts'} on rank 0 ({dev})")
            status, payload, elapsed = _execute(
                runner, sweep, name, out_dir, resumed, dev, progress, False, deadline=deadline
            )
            _report(manifest, name, status, payload, elapsed, 0)
        return manifest.data

    bcomm = comm.Dup()
    G = int(sweep.config.ranks_per_case)
    group = bcomm.Split(color=rank // G, key=rank)
    leader = group.Get_rank() == 0
    n_groups = (size + G - 1) // G
    thread = None
    if rank == 0:
        todo = manifest.todo([c.name for c in sweep.cases])
        _log(
            f"sweep {sweep.config.name}: {len(sweep.cases)} cases, {len(todo)} to run, {size} ranks"
            + (f" in {n_groups} groups of up to {G}" if G > 1 else "")
        )
        thread = threading.Thread(
            target=_dispatch, args=(bcomm, manifest, todo, n_groups, start_by), name="pdnscd-dispatch", daemon=True
        )
        thread.start()
    if not leader:
        WorkPool(group).serve()  # PD work of the cases this group's leader runs
    else:
        with contextlib.ExitStack() as stack:
            if group.Get_size() > 1:
                stack.enter_context(WorkPool(group))
            result = None
            while True:
                bcomm.send(("ready", rank, result), dest=0, tag=_TAG_REQ)
                msg = recv_polling(bcomm, source=0, tag=_TAG_ASSIGN)
                if msg[0] == "stop":
                    break
                _, name, resumed = msg
                status, payload, elapsed = _execute(
                    runner, sweep, name, out_dir, resumed, dev, progress, True, deadline=deadline
                )
                result = (name, status, payload, elapsed)
    if thread is not None:
        thread.join()
    barrier_polling(bcomm)  # ranks done early wait here without spinning
    data = bcomm.bcast(manifest.data if rank == 0 else None, root=0)
    group.Free()
    bcomm.Free()
    return data


def _start_mps(device: str, local_rank: int, node, stack) -> None:
    """``--mps``: the host's first rank starts the CUDA MPS control daemon unless one runs (and
    quits it when the job ends, :func:`stop_mps`); the other ranks of the host wait for it.
    Called before any rank makes a CUDA context: a process whose context predates the daemon is
    no MPS client, and its kernels time-slice with the others as without MPS. ``device`` "cpu"
    (or "auto" on a host without :data:`MPS_CONTROL`) starts nothing."""
    if device == "cpu" or (device == "auto" and shutil.which(MPS_CONTROL) is None):
        if local_rank == 0:
            _log("--mps: no rank of this host uses a CUDA device, MPS not started")
        return
    err = None
    if local_rank == 0:
        try:
            if start_mps():
                _log(f"CUDA MPS control daemon started (pipe directory {mps_pipe_directory()})")
                stack.callback(stop_mps)
        except Exception as exc:  # noqa: BLE001 - re-raised on all ranks of the host
            err = exc
    if node is not None:
        err = node.bcast(err, root=0)
    if err is not None:
        raise err


def _warn_mps(devices: list, dev: str, local_rank: int) -> None:
    """The first rank of each CUDA device shared by several ranks of the host (``devices``: each
    local rank's device) warns when no MPS daemon serves it (:func:`mps_warning`)."""
    if devices.index(dev) == local_rank:
        msg = mps_warning(devices, dev, running=mps_running())
        if msg is not None:
            _log(msg)


def _dispatch(bcomm, manifest: Manifest, todo: list[str], size: int, start_by: float | None = None) -> None:
    """Rank 0's dispatcher: answer each ``ready`` with the next case, record results, stop all
    ``size`` workers (the group leaders). If it fails (manifest not writable ...), the job is
    aborted: the manifest keeps its last good state for a later re-run, no rank waits forever."""
    try:
        _dispatch_loop(bcomm, manifest, todo, size, start_by)
    except BaseException:  # noqa: BLE001 - nothing may leave the ranks waiting
        _log("dispatcher failed, aborting the job:\n" + traceback.format_exc())
        bcomm.Abort(3)


def _dispatch_loop(bcomm, manifest: Manifest, todo: list[str], size: int, start_by: float | None = None) -> None:
    any_source = mpi().ANY_SOURCE
    queue = list(todo)
    said = False
    active = size
    while active:
        _, src, result = recv_polling(bcomm, source=any_source, tag=_TAG_REQ)
        if result is not None:
            name, status, payload, elapsed = result
            _report(manifest, name, status, payload, elapsed, src)
        if queue and start_by is not None and time.monotonic() >= start_by:
            if not said:
                _log(f"wall limit: {len(queue)} case(s) not started; re-run with --resume")
                said = True
            queue = []
        if queue:
            name = queue.pop(0)
            resumed = manifest.mark_running(name, src)
            _log(f"case {name} {'resumes' if resumed else 'starts'} on rank {src}")
            bcomm.send(("run", name, resumed), dest=src, tag=_TAG_ASSIGN)
        else:
            bcomm.send(("stop",), dest=src, tag=_TAG_ASSIGN)
            active -= 1
