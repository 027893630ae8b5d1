"""docs/tutorial.md runs: its Python blocks, in order, in a fresh directory."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "tutorial.md"


def test_tutorial_blocks_run(tmp_path, monkeypatch, capsys):
    pytest.importorskip("pandas")
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "tutorial"}
    for k, code in enumerate(blocks):
        exec(compile(code, f"{DOC.name}[block {k}]", "exec"), ns)  # noqa: S102 - our own documentation
    out = capsys.readouterr().out
    assert "sigma1 in Pa" in out
    assert (tmp_path / "tutorial_run" / "run.xdmf").is_file()
    assert len(ns["net"]) >= 4 and ns["series"]["eps1"].iloc[-1] >= 0.006 - 1e-3
