"""Damaged run files (docs/run_directory.md): a truncated or zeroed records file, garbage in a
series chunk, a non-HDF5 specimen file give a one-line error naming the file; a truncated,
empty or edited checkpoint, or a records file older than its checkpoint, falls back to the
last intact snapshot with a note and still ends equal to the uninterrupted run; a kill
between the records and the checkpoint writes loses nothing. The 27-sphere CPU scene of
tests/coupling/test_checkpoint.py."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from coupling.cli.main import main
from coupling.io.records import read_series, read_snapshot
from coupling.jobs.checkpoint import load_state
from coupling.jobs.run import run_scene
from coupling.sim.scene import scene_from_dict
from geometry.checks import ConfigError
from test_checkpoint import tiny_scene_dict, tiny_specimen, tiny_toml

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("run_faults")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return tiny_specimen(tmp_path_factory.mktemp("sp") / "sp.h5")


def _scene(spec):
    d = tiny_scene_dict(spec)
    d["output"]["snapshot_steps"] = 20
    return scene_from_dict(d)


@pytest.fixture(scope="module")
def ref(spec, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    return run_scene(_scene(spec), out_dir=out, progress=False), out


@pytest.fixture(scope="module")
def cut(spec, tmp_path_factory):
    """A run stopped at step 73 (checkpoint at 73, snapshots at 0, 20, 40, 60), kept pristine."""
    out = tmp_path_factory.mktemp("cut")
    run_scene(_scene(spec), out_dir=out, progress=False, max_steps=73)
    assert load_state(out / "checkpoint.h5")[1]["step"] == 73
    return out


def _copy(cut, tmp_path) -> Path:
    d = tmp_path / "run"
    shutil.copytree(cut, d)
    return d


def _assert_equal_to_ref(ref, out):
    summary, rdir = ref
    a, b = read_snapshot(rdir / "run.h5"), read_snapshot(out / "run.h5")
    assert a["attrs"]["step"] == b["attrs"]["step"]
    for key in ("position", "orientation", "velocity", "angular_velocity"):
        assert np.array_equal(a["bodies"][key], b["bodies"][key]), key
    sa, sb = read_series(rdir / "run.h5"), read_series(out / "run.h5")
    assert sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
    with h5py.File(rdir / "run.h5") as fa, h5py.File(out / "run.h5") as fb:
        assert sorted(fa["snapshots"]) == sorted(fb["snapshots"])


# ------------------------------------------------------------------ damaged records and specimen files
def _cli_resume(spec, tmp_path, out, capsys):
    cfg = tiny_toml(
        tmp_path / "s.toml",
        spec,
        effects=("friction", "servo_walls", "contact_output"),
        sigma3=1.5e6,
        target_strain=0.03,
        snapshot_steps=20,
    )
    code = main(["run", str(cfg), "--out", str(out), "--resume", "--no-progress", "--json"])
    return code, capsys.readouterr().err


def test_truncated_records_file_is_a_one_line_error(spec, cut, tmp_path, capsys):
    d = _copy(cut, tmp_path)
    p = d / "run.h5"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    code, err = _cli_resume(spec, tmp_path, d, capsys)
    assert code == 2 and f"records file {p} is not a readable HDF5 file" in err
    assert len(err.strip().splitlines()) == 1


def test_zeroed_superblock_is_a_one_line_error(spec, cut, tmp_path, capsys):
    d = _copy(cut, tmp_path)
    p = d / "run.h5"
    raw = bytearray(p.read_bytes())
    raw[:512] = bytes(512)
    p.write_bytes(bytes(raw))
    code, err = _cli_resume(spec, tmp_path, d, capsys)
    assert code == 2 and f"records file {p} is not a readable HDF5 file" in err and "signature" in err
    assert len(err.strip().splitlines()) == 1


def test_garbage_in_a_series_chunk_is_detected(spec, cut, tmp_path):
    d = _copy(cut, tmp_path)
    p = d / "run.h5"
    with h5py.File(p, "r") as f:
        ds = f["series/sigma1"]
        assert ds.fletcher32  # every chunked dataset carries a checksum
        info = ds.id.get_chunk_info(0)
    raw = bytearray(p.read_bytes())
    raw[info.byte_offset : info.byte_offset + 16] = b"\xff" * 16
    p.write_bytes(bytes(raw))
    with pytest.raises(ConfigError, match=r"run\.h5: /series/sigma1 is damaged"):
        run_scene(_scene(spec), out_dir=d, progress=False, resume=True)


def test_non_hdf5_specimen_file_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "specimen.txt"
    bad.write_text("not a specimen\n")
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'name = "x"\n[specimen]\ncount = 27\nfile = "{bad}"\n')
    code = main(["run", str(cfg), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and f"specimen.file = '{bad}' is not a readable HDF5 specimen file" in err
    assert len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ damaged checkpoints: the last intact snapshot
@pytest.mark.parametrize("damage", ["truncated", "empty", "shifted"])
def test_damaged_checkpoint_falls_back_to_the_last_snapshot(spec, ref, cut, tmp_path, capsys, damage):
    d = _copy(cut, tmp_path)
    ck = d / "checkpoint.h5"
    if damage == "truncated":
        ck.write_bytes(ck.read_bytes()[: ck.stat().st_size // 3])
    elif damage == "empty":
        ck.write_bytes(b"")
    else:  # positions moved by 20 µm with h5py: valid HDF5 (its chunk checksums recomputed), wrong content
        with h5py.File(ck, "r+") as f:
            f["state/sim/bodies/position"][...] = f["state/sim/bodies/position"][()] + np.float32(20e-6)
    res = run_scene(_scene(spec), out_dir=d, progress=False, resume=True)
    err = capsys.readouterr().err
    assert "resuming from the last intact snapshot instead" in err
    assert {"truncated": "unreadable", "empty": "empty (0 bytes)", "shifted": "SHA-256"}[damage] in err
    assert res["finished"] and res["steps"] == ref[0]["steps"]
    _assert_equal_to_ref(ref, d)


def test_damaged_last_snapshot_is_skipped(spec, ref, cut, tmp_path, capsys):
    d = _copy(cut, tmp_path)
    (d / "checkpoint.h5").unlink()
    with h5py.File(d / "run.h5", "r") as f:
        info = f["snapshots/0000000060/bodies/position"].id.get_chunk_info(0)
    raw = bytearray((d / "run.h5").read_bytes())
    raw[info.byte_offset : info.byte_offset + 8] = b"\x00\x01" * 4
    (d / "run.h5").write_bytes(bytes(raw))
    run_scene(_scene(spec), out_dir=d, progress=False, resume=True)
    assert "snapshot at step 60 is damaged" in capsys.readouterr().err
    _assert_equal_to_ref(ref, d)


def test_older_records_beside_a_newer_checkpoint_resume_from_their_snapshot(spec, ref, tmp_path, capsys):
    d = tmp_path / "run"
    run_scene(_scene(spec), out_dir=d, progress=False, max_steps=45)  # checkpoint at 45
    old = (d / "run.h5").read_bytes()
    run_scene(_scene(spec), out_dir=d, progress=False, max_steps=30, resume=True)  # checkpoint at 75
    (d / "run.h5").write_bytes(old)  # the records of step 45 beside the checkpoint of step 75
    res = run_scene(_scene(spec), out_dir=d, progress=False, resume=True)
    assert "older than the checkpoint" in capsys.readouterr().err
    assert res["finished"]
    _assert_equal_to_ref(ref, d)


def test_records_without_a_snapshot_resume_fresh(spec, ref, tmp_path, capsys):
    from coupling.io.records import RecordsWriter

    d = tmp_path / "run"
    from coupling.sim.scene import scene_to_dict

    RecordsWriter(d / "run.h5", mode="w", scene_dict=scene_to_dict(_scene(spec))).close()  # killed before a snapshot
    res = run_scene(_scene(spec), out_dir=d, progress=False, resume=True)
    assert "holds no snapshot yet" in capsys.readouterr().err and res["finished"]
    _assert_equal_to_ref(ref, d)


# ------------------------------------------------------------------ a kill between the records and the checkpoint
def test_kill_between_records_and_checkpoint_loses_nothing(spec, ref, tmp_path):
    d = tmp_path / "run"
    code = f"""
import os, signal, sys
sys.path.insert(0, {str(ROOT / "tests" / "coupling")!r})
import coupling.jobs.checkpoint as C
from coupling.jobs.run import run_scene
from test_run_faults import _scene
calls = [0]
orig = C.Checkpointer.save
def save(self, *a, **k):
    calls[0] += 1
    if calls[0] == 2:  # the records of this interval are written and fsync'ed; the checkpoint is not
        os.kill(os.getpid(), signal.SIGKILL)
    return orig(self, *a, **k)
C.Checkpointer.save = save
run_scene(_scene({str(spec)!r}), out_dir={str(d)!r}, progress=False)
"""
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    ck_step = load_state(d / "checkpoint.h5")[1]["step"]
    rows = read_series(d / "run.h5")["step"]
    assert rows[-1] > ck_step  # the records went past the checkpoint before the kill
    res = run_scene(_scene(spec), out_dir=d, progress=False, resume=True)
    assert res["finished"] and not (d / "checkpoint.h5").exists()
    _assert_equal_to_ref(ref, d)
