"""coupling.jobs.batch and CUDA MPS: detection by the control pipe, the warning for a shared device, starting and stopping the daemon, one-line errors, the CLI flag."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from coupling.jobs import batch
from geometry.checks import ConfigError
from test_batch import _write_sweep

ROOT = Path(__file__).resolve().parents[2]
MPI_TIMEOUT = 120


# ------------------------------------------------------------------ toy runner and work function


FAKE_MPS_CONTROL = """#!/bin/sh
# stand-in for nvidia-cuda-mps-control: -d creates the control pipe, "quit" on stdin removes it
echo "$@" >> "$CUDA_MPS_PIPE_DIRECTORY/calls"
if [ "$1" = "-d" ]; then : > "$CUDA_MPS_PIPE_DIRECTORY/control"; exit 0; fi
read cmd
[ "$cmd" = quit ] && rm -f "$CUDA_MPS_PIPE_DIRECTORY/control"
exit 0
"""


@pytest.fixture
def fake_mps(tmp_path, monkeypatch):
    """A fake nvidia-cuda-mps-control first on PATH and an empty pipe directory."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    exe = bindir / batch.MPS_CONTROL
    exe.write_text(FAKE_MPS_CONTROL)
    exe.chmod(0o755)
    pipe = tmp_path / "mps"
    pipe.mkdir()
    monkeypatch.setenv("PATH", f"{bindir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("CUDA_MPS_PIPE_DIRECTORY", str(pipe))
    logs = []
    monkeypatch.setattr(batch, "_log", logs.append)
    return pipe, logs


def test_mps_detection_follows_the_control_pipe(tmp_path, monkeypatch):
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    assert batch.mps_pipe_directory() == Path("/tmp/nvidia-mps")
    monkeypatch.setenv("CUDA_MPS_PIPE_DIRECTORY", str(tmp_path))
    assert batch.mps_pipe_directory() == tmp_path
    assert not batch.mps_running()
    (tmp_path / "control").write_text("")
    assert batch.mps_running()
    assert batch.mps_running({"CUDA_MPS_PIPE_DIRECTORY": str(tmp_path / "other")}) is False


def test_mps_warning_only_for_a_shared_cuda_device_without_mps():
    shared = ["cuda:0", "cuda:0", "cuda:1"]
    msg = batch.mps_warning(shared, "cuda:0", running=False)
    assert msg is not None and "2 ranks share cuda:0" in msg and "--mps" in msg and "\n" not in msg
    assert batch.mps_warning(shared, "cuda:0", running=True) is None
    assert batch.mps_warning(shared, "cuda:1", running=False) is None  # alone on its GPU
    assert batch.mps_warning(["cpu", "cpu"], "cpu", running=False) is None


def test_mps_warns_then_starts_and_stops_the_daemon(fake_mps):
    import contextlib

    pipe, logs = fake_mps
    devices = ["cuda:0", "cuda:0"]
    batch._warn_mps(devices, "cuda:0", 0)  # no --mps: a warning, nothing started
    batch._warn_mps(devices, "cuda:0", 1)  # the second rank stays quiet
    assert len(logs) == 1 and "without CUDA MPS" in logs[0]
    assert not (pipe / "calls").exists()
    logs.clear()
    with contextlib.ExitStack() as stack:  # --mps: started, no warning, quit at the end of the job
        batch._start_mps("cuda", 0, None, stack)
        assert batch.mps_running()
        batch._warn_mps(devices, "cuda:0", 0)
        assert any("MPS control daemon started" in m for m in logs)
        assert not any("without CUDA MPS" in m for m in logs)
    assert not batch.mps_running()
    assert (pipe / "calls").read_text().split("\n")[:2] == ["-d", ""]
    # a daemon already running is left alone (not started again, not stopped)
    (pipe / "control").write_text("")
    (pipe / "calls").unlink()
    with contextlib.ExitStack() as stack:
        batch._start_mps("cuda:0", 0, None, stack)
    assert batch.mps_running() and not (pipe / "calls").exists()


def test_mps_starts_before_any_cuda_context(fake_mps, monkeypatch, tmp_path):
    """--mps: the daemon runs before rank_device (the first CUDA context of a rank) is called; a
    context made earlier is no MPS client."""
    pipe, logs = fake_mps
    seen = []

    def spy(requested="auto", *, local_rank=0):
        seen.append(batch.mps_running())
        raise ConfigError("stop here")

    monkeypatch.setattr(batch, "rank_device", spy)
    with pytest.raises(ConfigError, match="stop here"):
        batch.run_sweep(_write_sweep(tmp_path), out_dir=tmp_path / "out", device="cuda", mps=True, progress=False)
    assert seen == [True]
    assert not batch.mps_running()  # quit when the job ended


def test_mps_start_errors_are_one_line(fake_mps, monkeypatch, tmp_path):
    import contextlib

    pipe, logs = fake_mps
    monkeypatch.setenv("PATH", str(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match=r"^--mps: nvidia-cuda-mps-control is not on PATH[^\n]*$"):
        batch.start_mps()
    with contextlib.ExitStack() as stack, pytest.raises(ConfigError, match="not on PATH"):
        batch._start_mps("cuda", 0, None, stack)  # CUDA asked for: the missing daemon is an error
    with contextlib.ExitStack() as stack:  # CPU ranks (or auto without the daemon): --mps is a no-op, said once
        batch._start_mps("cpu", 0, None, stack)
        batch._start_mps("auto", 0, None, stack)
        batch._start_mps("cpu", 1, None, stack)
    assert logs == ["--mps: no rank of this host uses a CUDA device, MPS not started"] * 2


def test_cli_batch_has_the_mps_flag():
    import argparse

    from coupling.cli import cmd_batch

    p = argparse.ArgumentParser()
    cmd_batch.add_arguments(p)
    assert p.parse_args(["s.toml", "--mps"]).mps is True
    assert p.parse_args(["s.toml"]).mps is False
