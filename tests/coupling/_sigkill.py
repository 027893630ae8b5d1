"""Killing a run mid-way for the resume tests: the CLI command of a sweep and a SIGKILL once the run
has reached a given point."""

from __future__ import annotations

import os
import signal
import sys
import time


def batch_command(sweep, out, *extra) -> list[str]:
    """``python -m coupling.cli.main batch SWEEP --out OUT --device cpu EXTRA...``."""
    return [
        sys.executable,
        "-m",
        "coupling.cli.main",
        "batch",
        str(sweep),
        "--out",
        str(out),
        "--device",
        "cpu",
        *extra,
    ]


def sigkill_when(proc, ready, *, timeout, poll, settle=0.0, group=False, what="the run"):
    """Polls ``ready()`` every ``poll`` s until it holds or the process ``proc`` ends (at most ``timeout`` s),
    waits ``settle`` s more, asserts the process still runs and kills it with SIGKILL: its whole process
    group with ``group`` (a process started with ``start_new_session``), else the process alone. The
    process is killed whatever fails on the way."""

    def kill():
        if group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            os.kill(proc.pid, signal.SIGKILL)

    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and proc.poll() is None:
            if ready():
                break
            time.sleep(poll)
        if settle:
            time.sleep(settle)
        assert proc.poll() is None, f"{what} finished before it could be killed"
        kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            kill()
