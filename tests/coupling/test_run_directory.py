"""A run directory's safety (docs/run_directory.md): reserved output names, the scene name as a
path component, a fresh run over an existing run refused unless --overwrite, --resume of a
finished run, of an empty directory and with a changed scene, --out naming a file, bad
devices, and a resume from a snapshot alone equal to the uninterrupted run (state, records
and every summary key), on the 27-sphere CPU scene of tests/coupling/test_checkpoint.py."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from coupling.cli.main import main
from coupling.io.records import read_series, read_snapshot
from coupling.jobs.run import run_scene
from coupling.sim.scene import scene_from_dict
from geometry.checks import ConfigError
from test_checkpoint import tiny_scene_dict, tiny_specimen, tiny_toml


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return tiny_specimen(tmp_path_factory.mktemp("sp") / "sp.h5")


def _toml(path: Path, spec, *, friction=0.3, strain=0.005, **kw) -> Path:
    return tiny_toml(path, spec, friction=friction, target_strain=strain, snapshot_steps=20, **kw)


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cli(capsys, *args):
    code = main(["run", *map(str, args), "--json", "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def _same_summary(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k in ("wall_time_s", "output"):
            continue
        assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k  # equal, or both NaN


# ------------------------------------------------------------------ names
@pytest.mark.parametrize("name", ["checkpoint.h5", "specimen.h5", ".", "..", "manifest.json", "a/b", ".run.h5"])
def test_reserved_or_invalid_output_file_is_refused(spec, name):
    d = tiny_scene_dict(spec)
    d["output"]["file"] = name
    with pytest.raises(ConfigError, match=r"output\.file"):
        scene_from_dict(d)


@pytest.mark.parametrize("name", ["../../x", "/abs/path", "..", ".", "a\\b", "", " x"])
def test_scene_name_must_be_one_path_component(spec, name):
    d = tiny_scene_dict(spec)
    d["name"] = name
    with pytest.raises(ConfigError, match=r"^name = "):
        scene_from_dict(d)


def test_scene_name_escaping_runs_is_refused_by_the_cli(spec, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = _toml(tmp_path / "s.toml", spec, name="../../escaped")
    code, _out, err = _cli(capsys, cfg)
    assert code == 2 and "name = '../../escaped'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path.parent / "escaped").exists() and not (tmp_path / "runs").exists()


# ------------------------------------------------------------------ fresh, overwrite, resume of a finished run
def test_fresh_run_over_a_finished_run_is_refused_and_resume_does_nothing(spec, tmp_path, capsys):
    cfg = _toml(tmp_path / "s.toml", spec)
    out = tmp_path / "out"
    code, first, _ = _cli(capsys, cfg, "--out", out)
    assert code == 0
    first = json.loads(first)
    before = _digest(out / "run.h5")
    # a fresh run into it: refused, in one line, nothing touched (also with --wall-limit 0)
    for extra in ((), ("--wall-limit", "0")):
        code, _o, err = _cli(capsys, cfg, "--out", out, *extra)
        assert code == 2 and "already holds a run (run.h5" in err and "--overwrite" in err
        assert len(err.strip().splitlines()) == 1
        assert _digest(out / "run.h5") == before
    # --resume of the finished run: nothing done, said so, the stored summary, status 0
    code, again, err = _cli(capsys, cfg, "--out", out, "--resume")
    assert code == 0 and "already finished" in err and "nothing to do" in err
    assert json.loads(again) == first
    assert _digest(out / "run.h5") == before and not (out / "checkpoint.h5").exists()
    s = read_series(out / "run.h5")
    assert np.all(np.isfinite(s["phi_m"])) and np.all(np.isfinite(s["eta"]))
    # --overwrite: the run again, the same result (CPU runs are reproducible)
    code, third, _ = _cli(capsys, cfg, "--out", out, "--overwrite")
    assert code == 0
    _same_summary(json.loads(third), first)
    # both flags at once: refused
    code, _o, err = _cli(capsys, cfg, "--out", out, "--overwrite", "--resume")
    assert code == 2 and "exclude each other" in err


def test_resume_of_an_empty_directory_starts_fresh_and_says_so(spec, tmp_path, capsys):
    cfg = _toml(tmp_path / "s.toml", spec)
    code, out, err = _cli(capsys, cfg, "--out", tmp_path / "new", "--resume")
    assert code == 0 and "holds no run" in err and "starting fresh" in err
    assert json.loads(out)["finished"]


def test_out_naming_an_existing_file_is_a_one_line_error(spec, tmp_path, capsys):
    cfg = _toml(tmp_path / "s.toml", spec)
    (tmp_path / "afile").write_text("x")
    code, _o, err = _cli(capsys, cfg, "--out", tmp_path / "afile")
    assert code == 2 and "is an existing file, not a directory" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ a changed scene
def test_resume_with_a_changed_scene_is_refused_naming_the_keys(spec, tmp_path, capsys):
    out = tmp_path / "out"
    cfg = _toml(tmp_path / "s.toml", spec, strain=0.03)
    code, _o, _e = _cli(capsys, cfg, "--out", out, "--wall-limit", "0")
    assert code == 1 and (out / "checkpoint.h5").exists()
    before = _digest(out / "run.h5")
    changed = _toml(tmp_path / "c.toml", spec, b=0.0, friction=0.8, strain=0.03)
    code, _o, err = _cli(capsys, changed, "--out", out, "--resume")
    assert code == 2 and "material.friction, triaxial.b" in err and len(err.strip().splitlines()) == 1
    assert _digest(out / "run.h5") == before
    with h5py.File(out / "run.h5", "r") as f:
        assert len(f.attrs["scene_sha256"]) == 64 and json.loads(f.attrs["scene_json"])["triaxial"]["b"] == 0.5
    # output settings may change: the resume goes on
    ok = _toml(tmp_path / "o.toml", spec, strain=0.03, extra="progress_seconds = 5.0\n")
    code, res, _e = _cli(capsys, ok, "--out", out, "--resume")
    assert code == 0 and json.loads(res)["finished"] and json.loads(res)["b_target"] == 0.5


# ------------------------------------------------------------------ devices
@pytest.mark.parametrize("dev", ["gpu", "foo", "cuda:7"])
def test_bad_device_option_is_a_one_line_error(spec, tmp_path, capsys, dev):
    cfg = _toml(tmp_path / "s.toml", spec)
    code, _o, err = _cli(capsys, cfg, "--out", tmp_path / "o", "--device", dev)
    assert code == 2 and f"--device = '{dev}' is not a device of this machine (available: cpu" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_bad_scene_device_is_a_one_line_error(spec, tmp_path, capsys):
    cfg = _toml(tmp_path / "s.toml", spec, device="cuda:9")
    code, _o, err = _cli(capsys, cfg, "--out", tmp_path / "o")
    assert code == 2 and "nscd.device = 'cuda:9' is not a device of this machine (available: cpu" in err
    assert len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ resume from a snapshot alone
def test_resume_from_a_snapshot_alone_equals_the_uninterrupted_run(spec, tmp_path):
    scene = lambda: scene_from_dict(tiny_scene_dict(spec))  # noqa: E731 - a fresh scene for each run
    ref = run_scene(scene(), out_dir=tmp_path / "ref", progress=False)
    cut = run_scene(scene(), out_dir=tmp_path / "cut", progress=False, max_steps=73)
    assert not cut["finished"]
    (tmp_path / "cut" / "checkpoint.h5").unlink(missing_ok=True)  # the snapshot at step 50 only
    res = run_scene(scene(), out_dir=tmp_path / "cut", progress=False, resume=True)
    _same_summary(res, ref)
    a, b = read_snapshot(tmp_path / "ref" / "run.h5"), read_snapshot(tmp_path / "cut" / "run.h5")
    for key in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], b["bodies"][key]), key
    sa, sb = read_series(tmp_path / "ref" / "run.h5"), read_series(tmp_path / "cut" / "run.h5")
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
