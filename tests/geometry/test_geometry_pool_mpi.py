"""The geometry worker pool inside MPI ranks (coupling/breakage/geometry_pool.py, docs/batch.md, "Geometry
workers under mpirun"): ``mpirun -n 2`` with a pool of 2 in each rank gives the serial children
bit for bit, the automatic count divides the node's CPUs among its ranks, the workers neither
inherit the launcher's environment nor load MPI, and no process is left behind when the ranks
exit, one of them by an exception; a worker whose owner was SIGKILLed exits by itself."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from coupling.breakage import geometry_pool as gp

from test_batch import MPI_TIMEOUT, _env


def _mpirun_exe() -> str:
    """mpich's ``mpirun`` (the package depends on the PyPI ``mpich``: next to the interpreter),
    else the one on PATH; missing: the test fails, it is not skipped."""
    here = Path(sys.executable).parent / "mpirun"
    exe = str(here) if here.is_file() else shutil.which("mpirun")
    if exe is None:
        pytest.fail(
            f"mpirun not found next to {sys.executable} nor on PATH: the package depends on mpich (pip install -e .)"
        )
    return exe


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (an orphan's zombie may wait for a PID 1 that
    does not reap)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True


def _wait_gone(pids, timeout=10.0) -> list[int]:
    t_end = time.monotonic() + timeout
    left = [p for p in pids if _alive(p)]
    while left and time.monotonic() < t_end:
        time.sleep(0.1)
        left = [p for p in left if _alive(p)]
    return left


RANK_SCRIPT = textwrap.dedent("""
    import json, os, sys, time

    if os.environ.get("GP_TOP_LEVEL_MPI") == "1":
        from mpi4py import MPI  # as a careless script does: the workers import this module too


    def worker_facts(_x=None):
        import os, sys
        from coupling.breakage._forkserver_env import launcher_variables
        return {"pid": os.getpid(), "mpi": "mpi4py.MPI" in sys.modules, "launcher": launcher_variables()}


    if __name__ == "__main__":
        from mpi4py import MPI
        import multiprocessing.forkserver
        from coupling.breakage import geometry_pool as gp
        from coupling.breakage.replacement import children_from_fragments
        from test_geometry_pool import OPTS, _assert_same, _grains

        comm = MPI.COMM_WORLD
        rank = comm.Get_rank()
        node = comm.Split_type(MPI.COMM_TYPE_SHARED, key=rank)
        out = {"rank": rank, "pid": os.getpid(), "node_size": node.Get_size(), "node_ranks": gp.node_ranks(),
               "usable": gp.usable_cpus(), "rank_cpus": gp.rank_cpus(), "auto": gp.automatic_workers()}
        node.Free()
        jobs = [dict(g, options=OPTS) for g in _grains()]
        t0 = time.perf_counter()
        serial = [children_from_fragments(**j) for j in jobs]
        t1 = time.perf_counter()
        pool = gp.GeometryPool(2, min_jobs=1, min_start_jobs=1)
        first = pool.map(jobs)
        pids = set(pool.last_pids)
        t2 = time.perf_counter()
        again = pool.map(jobs[::-1])[::-1]  # the warm pool, both workers idle
        pids |= set(pool.last_pids)
        t3 = time.perf_counter()
        for a, b, c in zip(serial, first, again):
            _assert_same(a, b)
            _assert_same(a, c)
        out.update(same=True, size=pool.size, last_workers=pool.last_workers, worker_pids=sorted(pids),
                   serial_s=t1 - t0, pool_first_s=t2 - t1, pool_warm_s=t3 - t2, start_s=pool.start_time,
                   facts=[pool._executor.submit(worker_facts).result() for _ in range(4)],
                   forkserver=multiprocessing.forkserver._forkserver._forkserver_pid)
        auto = gp.GeometryPool(0, min_jobs=1, min_start_jobs=1)  # the automatic count, in this rank
        for a, b in zip(serial, auto.map(jobs)):
            _assert_same(a, b)
        out["auto_size"] = auto.size if auto.started else 1
        auto.close()
        with open(f"{sys.argv[1]}.{rank}.json", "w") as f:
            json.dump(out, f)
        if rank == int(os.environ.get("GP_RAISE_ON_RANK", "-1")):
            raise RuntimeError("rank raises with its geometry pool running")
        # the pool is left running on purpose: interpreter exit shuts it down, before MPI_Finalize
""")


def _run_ranks(tmp_path, name, **env):
    script = tmp_path / "pool_ranks.py"
    script.write_text(RANK_SCRIPT)
    e = _env()
    e.pop("OMP_NUM_THREADS", None)  # the workers' CoACD threads come from rank_cpus()
    e.update(env)
    t0 = time.monotonic()
    res = subprocess.run(
        [_mpirun_exe(), "-n", "2", sys.executable, str(script), str(tmp_path / name)],
        cwd=tmp_path,
        env=e,
        capture_output=True,
        text=True,
        timeout=MPI_TIMEOUT,
    )
    wall = time.monotonic() - t0
    outs = []
    for r in range(2):
        f = tmp_path / f"{name}.{r}.json"
        assert f.is_file(), f"rank {r} wrote no result (rc {res.returncode}):\n{res.stdout}{res.stderr}"
        outs.append(json.loads(f.read_text()))
    print(
        f"{name}: mpirun -n 2 took {wall:.1f} s;",
        "; ".join(
            f"rank {o['rank']}: serial {o['serial_s']:.2f} s, pool of 2 {o['pool_first_s']:.2f} s "
            f"(start {o['start_s']:.2f} s), warm {o['pool_warm_s']:.2f} s"
            for o in outs
        ),
    )
    return res, outs


def _check_ranks(outs):
    assert sorted(o["rank"] for o in outs) == [0, 1]
    for o in outs:
        assert o["same"]
        # the node's CPUs are divided among its ranks (both ranks run on this machine)
        assert o["node_size"] == 2 and o["node_ranks"] == 2, o
        assert o["rank_cpus"] == max(1, o["usable"] // 2), o
        assert o["auto"] == min(max(1, o["usable"] // 2), gp.MAX_AUTO_WORKERS) == o["auto_size"], o
        # the pool was used: two workers of this rank, neither the rank itself, did the grains
        assert o["size"] == 2 and o["last_workers"] == 2
        assert len(o["worker_pids"]) == 2 and o["pid"] not in o["worker_pids"], o
        assert {f["pid"] for f in o["facts"]} <= set(o["worker_pids"])
        assert all(f["launcher"] == [] for f in o["facts"]), o["facts"]  # no PMI_FD & co. in the workers
    assert not set(outs[0]["worker_pids"]) & set(outs[1]["worker_pids"])


def test_pool_in_two_ranks_matches_serial_and_divides_the_cpus(tmp_path):
    res, outs = _run_ranks(tmp_path, "guarded")
    assert res.returncode == 0, res.stdout + res.stderr
    _check_ranks(outs)
    for o in outs:  # MPI code under the __main__ guard: no MPI library in the workers
        assert not any(f["mpi"] for f in o["facts"]), o["facts"]
    left = _wait_gone([p for o in outs for p in (*o["worker_pids"], o["forkserver"])])
    assert not left, f"processes left behind after mpirun: {left}"


def test_pool_in_a_script_importing_mpi_at_top_and_a_rank_that_raises(tmp_path):
    """``from mpi4py import MPI`` at the script's top runs in every worker (multiprocessing
    imports ``__main__``): before coupling.breakage._forkserver_env it aborted the workers (PMI_Init on
    the rank's stale PMI_FD), the pool broke at its start and the rank with it. Rank 1 raises
    with its pool running: its workers go with it, rank 0 ends normally."""
    res, outs = _run_ranks(tmp_path, "toplevel", GP_TOP_LEVEL_MPI="1", GP_RAISE_ON_RANK="1")
    assert res.returncode != 0 and "rank raises with its geometry pool running" in res.stderr, res.stdout + res.stderr
    assert "PMI" not in res.stderr and "worker died" not in res.stderr, res.stderr
    _check_ranks(outs)
    left = _wait_gone([p for o in outs for p in (*o["worker_pids"], o["forkserver"])])
    assert not left, f"processes left behind after mpirun: {left}"


KILLED_SCRIPT = textwrap.dedent("""
    import json, os, signal, sys
    import multiprocessing.forkserver
    from coupling.breakage.geometry_pool import GeometryPool
    from test_geometry_pool import OPTS, _grains

    if __name__ == "__main__":
        pool = GeometryPool(2, min_jobs=1, min_start_jobs=1)
        pool.map([dict(g, options=OPTS) for g in _grains()[:2]])
        with open(sys.argv[1], "w") as f:
            json.dump({"workers": pool.last_pids + list(pool._executor._processes),
                       "forkserver": multiprocessing.forkserver._forkserver._forkserver_pid}, f)
        os.kill(os.getpid(), signal.SIGKILL)  # no close, no atexit
""")


def test_workers_of_a_killed_owner_exit(tmp_path):
    script = tmp_path / "killed.py"
    script.write_text(KILLED_SCRIPT)
    log = tmp_path / "killed.log"
    with open(log, "w") as out:  # not a pipe: workers left behind would keep run() waiting on it
        res = subprocess.run(
            [sys.executable, str(script), str(tmp_path / "killed.json")],
            cwd=tmp_path,
            env=_env(),
            stdout=out,
            stderr=subprocess.STDOUT,
            timeout=MPI_TIMEOUT,
        )
    assert res.returncode == -signal.SIGKILL, log.read_text()
    info = json.loads((tmp_path / "killed.json").read_text())
    pids = sorted(set(info["workers"])) + [info["forkserver"]]
    assert len(pids) >= 2
    left = _wait_gone(pids)
    assert not left, f"workers/forkserver of a SIGKILLed owner still running: {left}"


def test_node_ranks_and_the_automatic_count(monkeypatch):
    for var in gp.LOCAL_SIZE_VARIABLES:
        monkeypatch.delenv(var, raising=False)
    prev = gp.set_node_ranks(None)
    try:
        monkeypatch.setattr(gp, "usable_cpus", lambda: 12)
        if "mpi4py.MPI" not in sys.modules:  # a serial run: nothing to divide, mpi4py not imported
            assert gp.node_ranks() == 1 and gp.automatic_workers() == 8
            assert "mpi4py.MPI" not in sys.modules
        monkeypatch.setenv("MPI_LOCALNRANKS", "4")  # MPICH's Hydra
        assert gp.node_ranks() == 4 and gp.rank_cpus() == 3 and gp.automatic_workers() == 3
        monkeypatch.delenv("MPI_LOCALNRANKS")
        monkeypatch.setenv("OMPI_COMM_WORLD_LOCAL_SIZE", "24")  # Open MPI; more ranks than CPUs
        assert gp.node_ranks() == 24 and gp.rank_cpus() == 1 and gp.automatic_workers() == 1
        monkeypatch.setenv("OMPI_COMM_WORLD_LOCAL_SIZE", "junk")
        gp.set_node_ranks(5)  # what coupling.jobs.batch split: before the variables
        assert gp.node_ranks() == 5 and gp.automatic_workers() == 2
        assert gp.set_node_ranks(None) == 5
        for bad in (0, -1, 1.5, True, "2"):
            with pytest.raises(ValueError, match="set_node_ranks"):
                gp.set_node_ranks(bad)
    finally:
        gp.set_node_ranks(prev)


def test_forkserver_env_only_acts_in_the_forkserver(monkeypatch):
    monkeypatch.setenv("PMI_FD", "9")
    import importlib

    import coupling.breakage._forkserver_env as fe

    import multiprocessing.forkserver  # noqa: F401 - as in a pytest-xdist worker that started a pool

    monkeypatch.setattr(sys, "argv", ["-c"])  # xdist workers run as `python -c`, like the forkserver
    importlib.reload(fe)  # this is no forkserver: nothing removed
    assert os.environ["PMI_FD"] == "9"
    env = {
        "PMI_FD": "9",
        "PMI_RANK": "1",
        "PMIX_RANK": "0",
        "OMPI_COMM_WORLD_SIZE": "2",
        "MPI_LOCALNRANKS": "2",
        "MPI_LOCALRANKID": "1",
        "MPIR_CVAR_CH4_NETMOD": "ofi",
        "OMP_NUM_THREADS": "2",
        "PATH": "/bin",
    }
    assert fe.launcher_variables(env) == [
        "MPI_LOCALNRANKS",
        "MPI_LOCALRANKID",
        "OMPI_COMM_WORLD_SIZE",
        "PMIX_RANK",
        "PMI_FD",
        "PMI_RANK",
    ]
    assert gp.PRELOAD[0] == "coupling.breakage._forkserver_env"
    assert not any(m.startswith("mpi4py") for m in gp.PRELOAD)
