"""A non-editable install has what the commands need: the crush defaults as package data, the
licence, the entry point, honest Python and dependency metadata."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_metadata():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["requires-python"] == ">=3.11"  # tomllib
    deps = " ".join(meta["dependencies"])
    assert "python-fcl" not in deps and "mpich" not in deps and "meshio" in deps
    extras = meta["optional-dependencies"]
    assert any(d.startswith("mpich") for d in extras["mpi"])
    assert any(d.startswith("python-fcl") for d in extras["test"])
    assert (ROOT / "LICENSE").read_text().startswith("BSD 3-Clause License")
    assert meta["license"] == {"text": "BSD-3-Clause"}


def test_nothing_at_runtime_imports_fcl():
    hits = [
        p
        for pkg in ("coupling", "pd", "nscd", "geometry")
        for p in (ROOT / pkg).rglob("*.py")
        if "import fcl" in p.read_text(encoding="utf-8")
    ]
    assert hits == []


def test_built_package_holds_the_crush_defaults(tmp_path):
    pytest.importorskip("setuptools")
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for pkg in ("coupling", "pd", "nscd", "geometry"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    # setuptools' build_py (what a wheel build copies): offline, no wheel package needed
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            "from setuptools import setup; setup()",
            "-q",
            "build_py",
            "--build-lib",
            str(tmp_path / "lib"),
        ],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    lib = tmp_path / "lib"
    assert (lib / "coupling" / "data" / "crush_default.toml").read_text() == (
        ROOT / "coupling" / "data" / "crush_default.toml"
    ).read_text()
    assert {p.name for p in lib.iterdir()} >= {"coupling", "pd", "nscd", "geometry"}
    # the installed copy finds its defaults beside itself
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            "from coupling.cli.cmd_crush import DEFAULT_CONFIG, load_config; "
            "cfg, path = load_config(None); print(path)",
        ],
        cwd=tmp_path,
        env={"PYTHONPATH": str(lib), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == str(lib / "coupling" / "data" / "crush_default.toml")
    from coupling.cli.cmd_crush import DEFAULT_CONFIG

    assert DEFAULT_CONFIG.parent == ROOT / "coupling" / "data"  # read from the installed package, not configs/
