"""``pdnscd shape``: shape measures of a mesh file, in-process through coupling.cli.main.main."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import trimesh

from coupling.cli.main import main


@pytest.mark.parametrize("suffix", ["stl", "obj"])
def test_shape_json_of_cube(tmp_path, capsys, suffix):
    a = 2.0e-3
    path = tmp_path / f"cube.{suffix}"
    trimesh.creation.box(extents=[a, a, a]).export(path)
    assert main(["shape", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"volume", "area", "sphericity", "convexity", "equivalent_diameter", "principal_sizes"}
    rel = 1e-6  # STL stores float32
    assert out["volume"] == pytest.approx(a**3, rel=rel)
    assert out["area"] == pytest.approx(6 * a * a, rel=rel)
    assert out["sphericity"] == pytest.approx((np.pi / 6) ** (1 / 3), rel=rel)  # 0.806
    assert out["convexity"] == pytest.approx(1.0, rel=rel)
    assert out["equivalent_diameter"] == pytest.approx((6 * a**3 / np.pi) ** (1 / 3), rel=rel)
    np.testing.assert_allclose(out["principal_sizes"], [a, a, a], rtol=rel)


def test_shape_table(tmp_path, capsys):
    path = tmp_path / "box.obj"
    trimesh.creation.box(extents=[1e-3, 2e-3, 3e-3]).export(path)
    assert main(["shape", str(path)]) == 0
    text = capsys.readouterr().out
    assert "sphericity" in text and "0.7258" in text
    assert "6.000000e-09" in text  # volume, m^3
    assert re.search(r"^sieve_size\s+2\.000000e-03\s+m", text, flags=re.M)


def test_shape_bad_files(tmp_path, capsys):
    assert main(["shape", str(tmp_path / "nope.stl")]) == 2
    assert "nope.stl" in capsys.readouterr().err
    m = trimesh.creation.box()
    m.update_faces(np.arange(len(m.faces) - 1))
    path = tmp_path / "open.obj"
    m.export(path)
    assert main(["shape", str(path), "--json"]) == 2
    err = capsys.readouterr()
    assert "open.obj" in err.err and "not watertight" in err.err and err.out == ""
