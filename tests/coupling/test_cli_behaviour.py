"""The command line as a user meets it: --version, strict JSON, progress in log files, mpirun misuse."""

from __future__ import annotations

import io
import json
import logging
import math
import subprocess
import sys

import pytest

from coupling.cli.main import main, mpi_world_size
from coupling.io import progress as pg
from coupling.io.jsonio import dumps


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("pdnscd ") and out.split()[1][0].isdigit()


def test_json_has_null_not_nan():
    import numpy as np

    text = dumps(
        {"a": float("nan"), "b": [1.0, float("inf"), np.float32(2.5)], "c": np.array([np.nan, 3.0]), "d": (1, 2)}
    )
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": [1.0, None, 2.5], "c": [None, 3.0], "d": [1, 2]}


def test_eta_never_nan():
    assert pg.format_eta(float("nan")) == "ETA --" and pg.format_eta(None) == "ETA --"
    assert pg.format_eta(math.inf) == "ETA --" and pg.format_eta(42.0) == "ETA 42 s"
    assert pg.format_eta(600.0) == "ETA 10.0 min" and pg.format_eta(9000.0) == "ETA 2.5 h"


def test_progress_in_a_log_file_has_no_carriage_returns(monkeypatch):
    buf = io.StringIO()  # not a terminal
    monkeypatch.setattr(sys, "stderr", buf)
    pg.setup_logging(logging.INFO)
    line = pg.ProgressLine("shear", log_seconds=3600.0)
    assert not line.terminal
    for k in range(50):
        line.update(f"step {k}")
    line.note("something happened")
    line.close()
    text = buf.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # the first update, the note and the last state: not one line per update
    assert len(lines) == 3 and lines[0].endswith("shear: step 0") and lines[-1].endswith("shear: step 49")
    assert "something happened" in lines[1]


def test_progress_on_a_terminal_redraws_in_place(monkeypatch):
    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    line = pg.ProgressLine("crush", every=0.0, terminal=True)
    line.update("a")
    line.update("b")
    line.close()
    assert buf.getvalue() == "\rcrush: a\x1b[K\rcrush: b\x1b[K\n"


def test_mpi_world_size_from_launcher_variables():
    assert mpi_world_size({}) == 1
    assert mpi_world_size({"PMI_SIZE": "4"}) == 4
    assert mpi_world_size({"OMPI_COMM_WORLD_SIZE": "2", "PMI_SIZE": "x"}) == 2


def test_run_under_mpirun_is_a_clear_error(monkeypatch, capsys):
    monkeypatch.setenv("PMI_SIZE", "2")
    assert main(["run", "configs/triaxial_nc_small.toml"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "2 MPI processes" in err and "pdnscd batch" in err


def test_log_level_option():
    res = subprocess.run(
        [sys.executable, "-m", "coupling.cli.main", "--log-level", "loud", "figures", "x"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "--log-level" in res.stderr


def test_pd_screening_progress_reaches_the_shear_line(monkeypatch):
    """During a long hook (the breakage screening), the PD batch's load steps are shown on the
    shear progress line; afterwards a summary line; outside a screening reports go nowhere."""
    from types import SimpleNamespace

    from coupling.jobs.run import _Progress, _ProgressObserver

    buf = io.StringIO()
    monkeypatch.setattr(sys, "stderr", buf)
    pg.setup_logging(logging.INFO)
    bar = _Progress(enabled=True, target=0.1, every=0.0)
    bar.line.log_seconds = 0.0  # every update logged (a log file: no terminal)
    obs = _ProgressObserver(bar)
    hook = SimpleNamespace(may_run_long=True, call_name="screening")
    loop = SimpleNamespace(run=SimpleNamespace(sim=SimpleNamespace(step_index=600)))
    pg.report_activity("not shown")
    obs.hook_started(loop, hook)
    pg.report_activity("PD load step 3 (of at most 40): 5 of 6 grain(s) loading, 1 broken")
    obs.hook_done(loop, hook, {"candidates": 6, "broken": 2, "children": 7}, 12.5)
    pg.report_activity("not shown either")
    text = buf.getvalue()
    assert "\r" not in text and "not shown" not in text
    assert "screening at step 600: PD load step 3 (of at most 40): 5 of 6 grain(s) loading" in text
    assert "6 grain(s) analysed by PD, 2 broken into 7 piece(s), 12.5 s" in text
