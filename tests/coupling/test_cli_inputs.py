"""Inputs around the run commands that must be refused in one line (exit 2): --points beyond what
the lattice spacing allows, bad devices of `pdnscd crush` and `pdnscd batch` (before anything
is written), another sweep's manifest in --out."""

from __future__ import annotations

import json

import pytest

from coupling.cli.main import main
from coupling.jobs.batch import run_sweep
from geometry.checks import ConfigError
from test_batch import _write_sweep


def _err(capsys, *argv):
    code = main(list(map(str, argv)))
    return code, capsys.readouterr().err


def test_points_beyond_the_spacing_range_name_points(capsys):
    code, err = _err(capsys, "crush", "--points", "100000000", "--json")
    assert code == 2 and "--points = 100000000 is outside the allowed range [20, 4188790]" in err
    assert "spacing_ratio" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("dev", ["gpu", "cuda:5"])
def test_crush_bad_device(capsys, tmp_path, dev):
    code, err = _err(capsys, "crush", "--device", dev, "--out", tmp_path / "c")
    assert code == 2 and f"--device = '{dev}' is not a device of this machine (available: cpu" in err
    assert not (tmp_path / "c").exists()


def test_batch_bad_device_writes_nothing(capsys, tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0,))
    code, err = _err(capsys, "batch", sweep, "--out", tmp_path / "out", "--device", "cuda:3")
    assert code == 2 and "--device = 'cuda:3' is not a device of this machine (available: cpu" in err
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_another_sweeps_manifest_in_out_is_refused(tmp_path):
    sweep = _write_sweep(tmp_path, bs=(0.0,))
    out = tmp_path / "out"
    run_sweep(sweep, out_dir=out, device="cpu")
    before = (out / "manifest.json").read_text()
    other = tmp_path / "other.toml"
    other.write_text(sweep.read_text().replace('name = "toy"', 'name = "other"'))
    with pytest.raises(ConfigError, match=r"holds the manifest of another sweep \('toy'"):
        run_sweep(other, out_dir=out, device="cpu")
    assert (out / "manifest.json").read_text() == before
    assert set(json.loads(before)["cases"]) == {"b0_NC"}


def test_one_grain_scene_is_refused(tmp_path, capsys):
    cfg = tmp_path / "one.toml"
    cfg.write_text('name = "one"\n[specimen]\ncount = 1\n')
    code, err = _err(capsys, "run", cfg, "--out", tmp_path / "o", "--no-progress")
    assert code == 2 and "specimen.count = 1 is outside the allowed range [8, " in err
    assert len(err.strip().splitlines()) == 1


def test_consolidation_at_one_pascal_is_a_one_line_error(tmp_path, capsys):
    cfg = tmp_path / "s1.toml"
    cfg.write_text('name = "s1"\n[specimen]\ncount = 8\nmax_consolidation_steps = 600\n[triaxial]\nsigma3 = 1.0\n')
    code, err = _err(capsys, "run", cfg, "--out", tmp_path / "o", "--no-progress")
    assert code == 2 and "consolidation did not converge in specimen.max_consolidation_steps = 600" in err
    assert "triaxial.sigma3 = 1 Pa" in err and len(err.strip().splitlines()) == 1


def test_figures_flags_a_partial_run(tmp_path, capsys):
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import scene_from_dict
    from test_checkpoint import tiny_scene_dict, tiny_specimen

    spec = tiny_specimen(tmp_path / "sp.h5")
    done = run_scene(
        scene_from_dict(tiny_scene_dict(spec, target_strain=0.004)), out_dir=tmp_path / "done", progress=False
    )
    cut = run_scene(scene_from_dict(tiny_scene_dict(spec)), out_dir=tmp_path / "cut", progress=False, max_steps=40)
    assert done["finished"] and not cut["finished"]
    for name, partial in (("done", False), ("cut", True)):
        out = tmp_path / f"fig_{name}"
        assert main(["figures", str(tmp_path / name), "--out", str(out), "--only", "fig04"]) == 0
        printed = capsys.readouterr().out
        assert ("is a partial run (stopped (max_steps) at ε1 = " in printed) is partial
        runs = json.loads((out / "runs.json").read_text())
        assert bool(runs[0]["partial"]) is partial
        assert (
            "(partial)" in json.dumps(json.loads((out / "figures.json").read_text()), ensure_ascii=False)
        ) is partial


def test_truncated_binary_stl_names_the_sizes(tmp_path, capsys):
    import trimesh

    whole = tmp_path / "g.stl"
    trimesh.creation.icosphere(subdivisions=2).export(whole)
    raw = whole.read_bytes()
    cut = tmp_path / "cut.stl"
    cut.write_bytes(raw[: len(raw) // 2])
    code, err = _err(capsys, "shape", cut, "--json")
    assert (
        code == 2 and f"binary STL file '{cut}' is truncated: its header gives 320 triangles ({len(raw)} bytes)" in err
    )
    assert len(err.strip().splitlines()) == 1
    assert main(["shape", str(whole), "--json"]) == 0  # the whole file reads


def test_two_overlapping_cubes_in_one_mesh_are_refused(tmp_path, capsys):
    import trimesh

    a, b = trimesh.creation.box((1e-3,) * 3), trimesh.creation.box((1e-3,) * 3)
    b.apply_translation((0.5e-3, 0.3e-3, 0.2e-3))
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(path)
    code, err = _err(capsys, "shape", path, "--json")
    assert code == 2 and "holds 2 separate surfaces" in err and len(err.strip().splitlines()) == 1


def test_a_scene_too_large_for_the_memory_is_refused_before_it_starts(tmp_path, capsys, monkeypatch):
    import coupling.jobs.run as R
    from coupling.sim.scene import scene_from_dict

    monkeypatch.setattr(R, "_available_memory", lambda device: {"host": 2 * 2**30, "device": None})
    small, big = (scene_from_dict({"specimen": {"count": n}}) for n in (300, 1_000_000))
    R.check_memory(small)  # 300 grains fit in 2 GiB
    need = R.estimate_memory(big)["host"]
    assert need > 2 * 2**30
    cfg = tmp_path / "big.toml"
    cfg.write_text('name = "big"\n[specimen]\ncount = 1000000\n')
    code, err = _err(capsys, "run", cfg, "--out", tmp_path / "o", "--no-progress")
    assert code == 2 and f"specimen.count = 1000000 needs at least {need / 2**30:.1f} GiB of host memory" in err
    assert "2.0 GiB are free" in err and not (tmp_path / "o").exists()


def test_batch_out_naming_an_existing_file_is_a_one_line_error(tmp_path, capsys):
    sweep = _write_sweep(tmp_path, bs=(0.0,))
    (tmp_path / "afile").write_text("x")
    code, err = _err(capsys, "batch", sweep, "--out", tmp_path / "afile", "--device", "cpu")
    assert code == 2 and f"--out {tmp_path / 'afile'} is an existing file, not a directory" in err
    assert len(err.strip().splitlines()) == 1


def test_crush_out_naming_an_existing_file_is_refused_before_the_crush(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    code, err = _err(capsys, "crush", "--out", tmp_path / "afile", "--json")
    assert code == 2 and f"--out {tmp_path / 'afile'} is an existing file, not a directory" in err


def test_a_surface_that_passes_through_itself_is_refused(tmp_path, capsys):
    """One closed, consistently wound surface (a cube with a corner pushed through the opposite
    faces) that crosses itself: refused with the crossing faces named; the cube itself reads."""
    import numpy as np
    import trimesh

    from geometry.intersect import crossing_face_pairs

    box = trimesh.creation.box((1e-3,) * 3)
    v = box.vertices.copy()
    v[np.argmax(v.sum(axis=1))] = (-0.9e-3, -0.9e-3, 0.9e-3)
    folded = trimesh.Trimesh(v, box.faces, process=False)
    assert folded.body_count == 1 and folded.is_watertight and folded.is_winding_consistent and folded.volume > 0
    assert len(crossing_face_pairs(folded)) >= 1 and len(crossing_face_pairs(box)) == 0
    path = tmp_path / "folded.stl"
    folded.export(path)
    code, err = _err(capsys, "shape", path, "--json")
    assert code == 2 and "intersects itself" in err and len(err.strip().splitlines()) == 1
    ok = tmp_path / "box.stl"
    box.export(ok)
    assert main(["shape", str(ok), "--json"]) == 0


def test_no_crossing_faces_on_valid_grains():
    from geometry.intersect import crossing_face_pairs
    from geometry.mesh import sphere_mesh

    assert len(crossing_face_pairs(sphere_mesh(1e-3, 3))) == 0
