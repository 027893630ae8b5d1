"""What ``pdnscd run`` leaves in its directory: strict JSON summary, records with units, a ParaView
``run.xdmf`` that VTK's XDMF reader opens (and that passes a structural check without VTK)."""

from __future__ import annotations

import json
import textwrap
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

# the module's tests share an expensive module fixture: one xdist worker runs them all, so it is
# built once (pyproject addopts: --dist loadgroup)
pytestmark = pytest.mark.xdist_group("run_outputs")

SCENE = """
name = "tiny"
seed = 3
effects = ["friction", "servo_walls", "contact_output"]
[specimen]
count = 40
min_consolidation_steps = 100
max_consolidation_steps = 6000
[nscd]
iterations = 60
[triaxial]
sigma3 = 1.5e6
b = 0.5
target_strain = 0.006
[output]
interval_steps = 20
snapshot_steps = 200
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from coupling.cli.main import main

    d = tmp_path_factory.mktemp("run")
    (d / "tiny.toml").write_text(textwrap.dedent(SCENE))
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", str(d / "tiny.toml"), "--out", str(d / "out"), "--json", "--no-progress"])
    return d / "out", rc, buf.getvalue()


def test_summary_is_strict_json_naming_the_xdmf(run_dir):
    out, rc, text = run_dir
    assert rc == 0
    assert "NaN" not in text and "Infinity" not in text
    s = json.loads(text)
    assert s["finished"] is True and s["viz"].endswith("run.xdmf")


def test_run_xdmf_structure(run_dir):
    """Every HDF reference resolves with the stated shape; the four parts are temporal series of
    the same length; contacts carry force from the first snapshot on; ε1 is field data."""
    out, _, _ = run_dir
    xdmf = out / "run.xdmf"
    root = ET.parse(xdmf).getroot()
    run = root.find("Domain/Grid")
    series = {g.get("Name"): g.findall("Grid") for g in run.findall("Grid")}
    assert set(series) == {"bodies", "centres", "contacts", "walls"}
    n = len(series["bodies"])
    assert n >= 2 and all(len(v) == n for v in series.values())
    with h5py.File(out / "run.viz.h5", "r") as f:
        for di in root.iter("DataItem"):
            if di.get("Format") == "XML":
                continue
            fname, path = di.text.strip().split(":")
            assert (out / fname).is_file()
            assert list(f[path].shape) == [int(x) for x in di.get("Dimensions").split()]
        for g in series["contacts"]:
            force = f[g.find("Attribute[@Name='force']/DataItem").text.split(":")[1]][()]
            body_a = f[g.find("Attribute[@Name='body_a']/DataItem").text.split(":")[1]][()]
            # zero-force (speculative) contacts are not drawn; a step without loaded contacts
            # (the consolidated specimen, before the first shear step) has one placeholder line
            assert np.all(force > 0) or (body_a.tolist() == [-1] and force.tolist() == [0.0])
        for g in (series["contacts"][0], series["contacts"][-1]):  # t = 0: consolidation's network
            force = g.find("Attribute[@Name='force']/DataItem").text.split(":")[1]
            assert f[force].shape[0] > 20
    strains = [float(g.find("Attribute[@Name='axial_strain']/DataItem").text) for g in series["bodies"]]
    assert strains[0] == pytest.approx(0.0, abs=1e-9) and strains[-1] > 0.005


def test_run_xdmf_opens_in_vtk(run_dir):
    vtk = pytest.importorskip("vtk")
    out, _, _ = run_dir
    r = vtk.vtkXdmfReader()
    r.SetFileName(str(out / "run.xdmf"))
    r.UpdateInformation()
    times = r.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    assert len(times) >= 2
    for t in (times[0], times[-1]):
        r.UpdateTimeStep(t)
        o = r.GetOutputDataObject(0)
        names = [o.GetMetaData(i).Get(vtk.vtkCompositeDataSet.NAME()) for i in range(o.GetNumberOfBlocks())]
        assert names == ["bodies", "centres", "contacts", "walls"]
        assert o.GetBlock(1).GetNumberOfPoints() == 40 and o.GetBlock(2).GetNumberOfCells() > 0


def test_first_snapshot_holds_the_consolidated_network(run_dir):
    out, _, _ = run_dir
    from coupling.io.records import list_snapshots, read_snapshot

    snap = read_snapshot(out / "run.h5", list_snapshots(out / "run.h5")[0])
    ids = set(snap["bodies"]["id"].tolist()) | set(range(-6, 0))
    c = snap["contacts"]
    assert c["body_a"].size > 20 and set(c["body_a"].tolist()) | set(c["body_b"].tolist()) <= ids
    assert np.all(np.linalg.norm(c["force"], axis=1) > 0)


def test_every_dataset_has_units(run_dir):
    out, _, _ = run_dir
    missing = []

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and obj.attrs.get("units", "unspecified") == "unspecified":
            missing.append(name)

    with h5py.File(out / "run.h5", "r") as f:
        f.visititems(visit)
        assert f["series/sigma1"].attrs["units"] == "Pa" and f["series/time"].attrs["units"] == "s"
        snap = sorted(f["snapshots"])[-1]
        assert f[f"snapshots/{snap}/bodies/position"].attrs["units"] == "m"
        assert f[f"snapshots/{snap}/contacts/force"].attrs["units"] == "N"
    assert missing == []


def test_units_of_event_and_unknown_names():
    from coupling.io.units import units_of

    assert units_of("events/breakage/parent_volume") == "m^3" and units_of("events/screening/pd_time_build") == "s"
    assert units_of("snapshots/0000000100/shapes/hull_vertices") == "m"
    assert units_of("series/new_quantity") == "unspecified"
