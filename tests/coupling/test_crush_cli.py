"""`pdnscd crush`: bad input stops with messages naming the key and the allowed range; a
coarse run prints the JSON summary and writes the HDF5 and PNG records."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from coupling.cli.main import main as cli_main


def _run(argv, capsys):
    rc = cli_main(["crush", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_negative_diameter(capsys, tmp_path):
    rc, _, err = _run(["--diameter=-1e-3", "--out", str(tmp_path), "--quiet"], capsys)
    assert rc == 2
    assert "diameter" in err and "allowed range (0.0, inf)" in err


def _refused_config(text, capsys, tmp_path):
    """(the config file, stderr) of a crush run of the config ``text``, which must stop with status 2."""
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    rc, _, err = _run([str(cfg), "--quiet"], capsys)
    assert rc == 2
    return cfg, err


def test_poisson_ratio_too_large(capsys, tmp_path):
    cfg, err = _refused_config("[material]\npoisson_ratio = 0.5\n", capsys, tmp_path)
    assert "material.poisson_ratio" in err and "(-1.0, 0.5)" in err and str(cfg) in err


def test_unknown_config_key(capsys, tmp_path):
    cfg, err = _refused_config("[material]\nyoung = 1e9\n", capsys, tmp_path)
    assert "material.young" in err and "young_modulus" in err and str(cfg) in err


def test_horizon_smaller_than_spacing(capsys, tmp_path):
    _, err = _refused_config("[discretisation]\nhorizon_ratio = 0.8\n", capsys, tmp_path)
    assert "discretisation.horizon_ratio" in err and "(1.0, 8.0]" in err


def test_non_watertight_mesh(capsys, tmp_path):
    box = trimesh.creation.box(extents=(1e-3, 1e-3, 1e-3))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    path = tmp_path / "open.stl"
    open_box.export(path)
    rc, _, err = _run(["--mesh", str(path), "--quiet"], capsys)
    assert rc == 2
    assert "grain.mesh" in err and "not watertight" in err


def test_coarse_crush_json_and_records(capsys, tmp_path):
    import h5py

    rc, out, _ = _run(["--spacing-ratio", "0.11", "--out", str(tmp_path), "--json", "--quiet"], capsys)
    assert rc == 0
    s = json.loads(out)
    for key in (
        "peak_force",
        "strength",
        "n_fragments",
        "fragment_volumes",
        "fines_volume",
        "grain_volume",
        "n_points",
        "wall_time",
    ):
        assert key in s
    assert s["peak_force"] > 0 and np.isfinite(s["peak_force"])
    assert s["strength"] == pytest.approx(s["peak_force"] / 1.7e-3**2, rel=1e-12)
    assert s["grain_volume"] == pytest.approx(s["n_points"] * s["spacing"] ** 3, rel=1e-9)
    total = sum(s["fragment_volumes"]) + s["fines_volume"]
    assert total == pytest.approx(s["grain_volume"], rel=1e-9)
    with h5py.File(tmp_path / "crush.h5") as f:
        g = f["grain_0"]
        assert len(g["force"]) == len(g["closure"]) > 2
        assert np.all(np.isfinite(g["displacement"][...]))
    assert (tmp_path / "crush.png").stat().st_size > 1000


def test_weibull_batch_fit(capsys, tmp_path):
    # strengths only: stop each grain at its load drop (the default closes on until the grain collapses)
    from coupling.cli.cmd_crush import DEFAULT_CONFIG

    cfg = tmp_path / "weibull.toml"
    text = DEFAULT_CONFIG.read_text()
    assert 'stop_on = "collapse"' in text
    cfg.write_text(text.replace('stop_on = "collapse"', 'stop_on = "load_drop"'))
    rc, out, _ = _run(
        [
            str(cfg),
            "--weibull",
            "4",
            "--spacing-ratio",
            "0.11",
            "--seed",
            "3",
            "--out",
            str(tmp_path),
            "--json",
            "--quiet",
        ],
        capsys,
    )
    assert rc == 0
    s = json.loads(out)
    assert s["n_grains"] == 4 and len(s["strengths"]) == 4
    gcs = np.array(s["critical_energy_release_rates"])
    assert len(np.unique(gcs)) == 4  # eq. 3 draws differ
    # strength ∝ sqrt(G_c): the order of strengths follows the order of G_c
    assert np.all(np.argsort(s["strengths"]) == np.argsort(gcs))
    assert np.isfinite(s["weibull_modulus_fit"]) and s["characteristic_strength_fit"] > 0
