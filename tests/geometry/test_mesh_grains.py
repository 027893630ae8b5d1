"""Grains from mesh files (specimen.grain_meshes): convex polyhedra of equal volume in the NSCD
specimen, saved and loaded with it, sheared and resumed."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from geometry.checks import ConfigError
from scenes import recorded_triaxial_scene


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    trimesh.creation.box(extents=(1.0, 0.8, 0.6)).export(d / "box.stl")
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).export(d / "round.stl")  # 162 vertices: simplified
    return [str(d / "box.stl"), str(d / "round.stl")]


def _scene(meshes, **spec):
    specimen = {
        "count": 14,
        "diameter": 1.0e-3,
        "grain_meshes": meshes,
        "min_consolidation_steps": 100,
        "max_consolidation_steps": 8000,
        **spec,
    }
    return recorded_triaxial_scene("mesh", 2, specimen, iterations=60, target_strain=0.004)


def test_grain_shapes_have_the_drawn_volume(meshes):
    from coupling.triaxial.specimen import MESH_GRAIN_MAX_VERTICES, grain_shapes, specimen_bodies, loose_specimen
    from geometry.properties import mass_properties

    sc = _scene(meshes, size_distribution="uniform", d_min=0.8e-3, d_max=1.2e-3)
    sp = loose_specimen(sc)
    assert len(sp.shapes) == 14 and sp.orientations.shape == (14, 4)
    for i, (v, f) in enumerate(sp.shapes):
        mp = mass_properties((v, f))
        assert mp.volume == pytest.approx(math.pi / 6 * sp.diameters[i] ** 3, rel=1e-9)
        assert np.allclose(mp.centroid, 0.0, atol=1e-12) and len(v) <= MESH_GRAIN_MAX_VERTICES
        assert np.allclose(mp.inertia, np.diag(np.diag(mp.inertia)), atol=1e-6 * np.abs(mp.inertia).max())
    assert len(sp.shapes[0][0]) == 8 and 8 < len(sp.shapes[1][0]) <= MESH_GRAIN_MAX_VERTICES  # box; simplified sphere
    table = specimen_bodies(sp, 2650.0)
    assert np.all(table.radius == 0) and all(p is not None for p in table.pieces)
    assert np.allclose(table.mass, 2650.0 * math.pi / 6 * sp.diameters**3)
    assert grain_shapes(_scene([]).specimen, sp.diameters) is None
    with pytest.raises(ConfigError, match="specimen.grain_meshes"):
        grain_shapes(_scene(["no_such_grain.stl"]).specimen, sp.diameters)
    with pytest.raises(ConfigError, match="specimen.grain_meshes"):
        _scene("box.stl")


def test_mesh_grain_specimen_shears_saves_and_resumes(meshes, tmp_path):
    from coupling.io.records import read_snapshot
    from coupling.jobs.run import run_scene
    from coupling.triaxial.specimen import load_specimen

    sc = _scene(meshes)
    part = run_scene(sc, out_dir=tmp_path / "run", progress=False, max_steps=20)
    assert part["particles"] == 14
    sp = load_specimen(tmp_path / "run" / "specimen.h5")  # the consolidated polyhedra
    assert len(sp.shapes) == 14 and len(sp.shapes[0][0]) == 8
    done = run_scene(_scene(meshes), out_dir=tmp_path / "run", progress=False, resume=True)
    assert done["finished"] and done["particles"] == 14
    snap = read_snapshot(tmp_path / "run" / "run.h5")
    assert snap["shapes"]["piece_body"].size == 14 and np.all(snap["bodies"]["radius"] == 0)
    # the same specimen from the file, as a new run
    again = run_scene(
        _scene(meshes, file=str(tmp_path / "run" / "specimen.h5")), out_dir=tmp_path / "again", progress=False
    )
    assert again["finished"]
