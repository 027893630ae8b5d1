"""ParaView output: XDMF 3 + HDF5 read back with meshio, shapes and counts exact."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from coupling.io import paraview as pv

ICO1_POINTS, ICO1_FACES = 42, 80  # icosphere, subdivisions = 1
CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)


def test_quat_rotate_matches_matrix():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    v = rng.normal(size=(20, 3))
    from scipy.spatial.transform import Rotation

    assert np.allclose(pv.quat_rotate(q, v), Rotation.from_quat(q).apply(v))


def test_hull_triangles_outward_and_closed():
    tri = pv.hull_triangles(CUBE * 0.5 + 3.0)
    assert tri.shape == (12, 3)
    v = CUBE * 0.5 + 3.0
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    assert (np.einsum("ij,ij->i", n, v[tri].mean(axis=1) - 3.0) > 0).all()
    # closed: every edge used twice, in opposite directions
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    assert len({tuple(e) for e in edges}) == 36 and all((b, a) in {tuple(e) for e in edges} for a, b in edges)


def test_surfaces_from_nscd_model_tables():
    from nscd.model import ModelBuilder

    mb = ModelBuilder()
    mb.add_spheres(positions=[[0, 0, 0], [3e-3, 0, 0]], radii=[5e-4, 6e-4], density=2650.0)
    body = mb.add_body(position=[0, 3e-3, 0], mass=1e-6, inertia=(1e-12, 1e-12, 1e-12))
    mb.add_shape_convex(body=body, vertices=CUBE * 4e-4, offset=(1e-4, 0, 0))
    mb.add_wall(point=[0, 0, -1e-2], normal=[0, 0, 1])
    model = mb.finalize(device="cpu")
    tables = {
        k: getattr(model, k).numpy()
        for k in (
            "shape_body",
            "shape_type",
            "shape_transform",
            "shape_radius",
            "shape_vertex_start",
            "shape_vertex_count",
            "shape_face_start",
            "shape_face_count",
            "convex_vertices",
            "convex_face_vertex_start",
            "convex_face_vertex_count",
            "convex_face_vertices",
        )
    }
    surf = pv.ShapeSurfaces.from_tables(tables, subdivisions=1)
    assert surf.points.shape[0] == 2 * ICO1_POINTS + 8  # the wall plane is not drawn
    assert surf.triangles.shape[0] == 2 * ICO1_FACES + 12
    assert set(np.unique(surf.triangle_body)) == {0, 1, 2}
    # body frame: the cube piece sits at its offset; a pose moves it
    bq = np.zeros((4, 7))
    bq[:, 6] = 1.0
    bq[2, :3] = [1.0, 2.0, 3.0]
    w = surf.world_points(bq)[surf.point_body == 2]
    assert np.allclose(w.mean(axis=0), [1.0 + 1e-4, 2.0, 3.0])
    r = np.linalg.norm(surf.world_points(bq)[surf.point_body == 1] - [0, 0, 0], axis=1)
    assert np.allclose(r, 6e-4)


def _snapshot(n_spheres, *, step, with_piece=True):
    """A records snapshot: spheres, one two-piece compound, one cube fragment, contacts."""
    rng = np.random.default_rng(step)
    ids = np.arange(10, 10 + n_spheres + (2 if with_piece else 0))
    n = ids.size
    bodies = {
        "id": ids,
        "parent": np.full(n, -1),
        "generation": np.zeros(n, np.int64),
        "radius": np.full(n, 5e-4),
        "position": rng.random((n, 3)) * 1e-2,
        "orientation": np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        "velocity": np.zeros((n, 3)),
        "volume": np.full(n, 5e-10),
    }
    snap = {"bodies": bodies}
    if with_piece:
        bodies["generation"][-2:] = [1, 2]
        bodies["parent"][-2:] = [3, 11]
        half = CUBE * [2e-4, 4e-4, 4e-4]
        verts = np.concatenate([half + [-2e-4, 0, 0], half + [2e-4, 0, 0], CUBE * 3e-4])
        snap["shapes"] = {
            "piece_body": np.array([n - 2, n - 2, n - 1]),
            "vertex_start": np.array([0, 8, 16]),
            "vertex_count": np.array([8, 8, 8]),
            "vertices": verts,
        }
    # contacts: grain pairs and one grain-wall contact (wall id not a body id)
    a = np.array([ids[0], ids[1], ids[-1]])
    b = np.array([ids[1], ids[2], 99999])
    snap["contacts"] = {
        "body_a": a,
        "body_b": b,
        "point": rng.random((3, 3)),
        "normal": np.tile([0, 0, 1.0], (3, 1)),
        "force": np.array([[0, 0, 2.0], [0, 1.0, 1.0], [0, 0, 5.0]]),
    }
    snap["walls"] = {"position": np.array([0.0, 1e-2, 0.0, 1e-2, 0.0, 1.2e-2]), "velocity": np.zeros(6)}
    return snap


def _records(tmp_path, snaps):
    from coupling.io.records import RecordsWriter

    path = tmp_path / "run.h5"
    with RecordsWriter(path, scene_dict={"name": "viz-test"}) as w:
        for k, snap in enumerate(snaps):
            w.append_series({"step": 100 * k, "time": 1e-3 * k, "axial_strain": 0.01 * k})
            w.write_snapshot(100 * k, snap, attrs={"time": 1e-3 * k})
    return path


def test_export_run_opens_in_meshio_with_expected_counts(tmp_path):
    import meshio

    snaps = [_snapshot(5, step=0, with_piece=False), _snapshot(7, step=1)]
    path = _records(tmp_path, snaps)
    assert pv.has_snapshots(path)
    xdmf = pv.export_run(path, subdivisions=1)
    assert xdmf == tmp_path / "run.xdmf" and (tmp_path / "run.viz.h5").is_file()
    root = ET.parse(xdmf).getroot()
    assert root.get("Version") == "3.0"
    run = root.find("Domain/Grid")
    assert run.get("CollectionType") == "Spatial"
    assert [g.get("Name") for g in run.findall("Grid")] == ["bodies", "centres", "contacts", "walls"]
    for series in run.findall("Grid"):  # one temporal series per part, one grid per snapshot, one name
        assert series.get("CollectionType") == "Temporal" and len(series.findall("Grid")) == 2
        assert {g.get("Name") for g in series.findall("Grid")} == {series.get("Name")}
    assert pv.xdmf_times(xdmf) == pv.xdmf_times(xdmf, "walls") == [0.0, 1e-3]
    # axial strain, time and step as field data of every grid
    fields = {
        a.get("Name"): float(a.find("DataItem").text)
        for a in run.find("Grid[@Name='contacts']").findall("Grid")[1].findall("Attribute[@Center='Grid']")
    }
    assert fields == {"time": 1e-3, "axial_strain": 0.01, "step": 100.0}
    # every HDF reference resolves inside the viz file
    with h5py.File(tmp_path / "run.viz.h5", "r") as f:
        for di in root.iter("DataItem"):
            if di.get("Format") == "XML":  # inline field data
                continue
            fname, dpath = di.text.strip().split(":")
            assert fname == "run.viz.h5"
            assert list(f[dpath].shape) == [int(x) for x in di.get("Dimensions").split()]

    # step 0: 5 spheres
    m = pv.read_step(xdmf, 0, "bodies")
    assert isinstance(m, meshio.Mesh)
    assert m.points.shape == (5 * ICO1_POINTS, 3)
    assert [(c.type, len(c.data)) for c in m.cells] == [("triangle", 5 * ICO1_FACES)]
    # step 1: 7 spheres + a compound of two cube pieces + one cube fragment
    m = pv.read_step(xdmf, 1, "bodies")
    assert m.points.shape == (7 * ICO1_POINTS + 3 * 8, 3)
    assert [(c.type, len(c.data)) for c in m.cells] == [("triangle", 7 * ICO1_FACES + 3 * 12)]
    gen = m.cell_data["generation"][0]
    assert (gen == 0).sum() == 7 * ICO1_FACES and (gen == 1).sum() == 24 and (gen == 2).sum() == 12
    assert np.array_equal(m.cell_data["breakages"][0], gen)
    ids = m.cell_data["id"][0]
    assert set(np.unique(ids)) == set(range(10, 19))
    # real shapes: the fragment's vertices are the cube's, moved to its position
    frag_pts = m.points[np.unique(m.cells[0].data[ids == 18])]
    assert np.allclose(
        np.sort(frag_pts - snaps[1]["bodies"]["position"][-1], axis=0), np.sort(CUBE * 3e-4, axis=0), atol=1e-8
    )  # float32 points
    c = pv.read_step(xdmf, 1, "centres")
    assert c.points.shape == (9, 3) and [(b.type, len(b.data)) for b in c.cells] == [("vertex", 9)]
    assert list(c.point_data["generation"][-2:]) == [1, 2]
    assert np.allclose(c.point_data["radius"][:7], 5e-4)  # spheres; polyhedra: equal-volume sphere radius
    snaps[1]["bodies"]["radius"][-2:] = 0.0
    geo = pv.snapshot_to_viz(snaps[1])
    assert np.allclose(geo["centres"]["radius"][-2:], np.cbrt(3 * 5e-10 / (4 * np.pi)))
    net = pv.read_step(xdmf, 1, "contacts")
    assert net.points.shape == (6, 3) and [(b.type, len(b.data)) for b in net.cells] == [("line", 3)]
    assert np.allclose(net.cell_data["force"][0], [2.0, np.sqrt(2.0), 5.0])
    assert np.allclose(net.cell_data["normal_force"][0], [2.0, 1.0, 5.0])
    # line ends: centre to centre for grains; grain centre to contact point for the wall
    P = snaps[1]["bodies"]["position"]
    assert np.allclose(net.points[0], P[0]) and np.allclose(net.points[1], P[1])
    assert np.allclose(net.points[4], P[-1]) and np.allclose(net.points[5], snaps[1]["contacts"]["point"][2])
    w = pv.read_step(xdmf, 1, "walls")
    assert w.points.shape == (8, 3) and [(b.type, len(b.data)) for b in w.cells] == [("quad", 6)]
    with pytest.raises(KeyError, match="no 'nothing' grid"):
        pv.read_step(xdmf, 0, "nothing")
    with pytest.raises(IndexError, match="has 2 steps"):
        pv.read_step(xdmf, 5)


def test_pieces_follow_their_body_rows():
    """piece_body is the row in bodies (docs/records.md), not the id: ids need not be rows."""
    snap = _snapshot(2, step=3)  # ids 10..13, rows 0..3; pieces on rows 2 (two) and 3
    geo = pv.snapshot_to_viz(snap)
    b = geo["bodies"]
    assert set(np.unique(b["id"][b["generation"] == 0])) == {10, 11}  # spheres
    assert (b["id"] == 12).sum() == 24 and (b["id"] == 13).sum() == 12  # compound of 2 cubes, 1 cube


def test_snapshot_in_the_run_body_table_layout():
    """A snapshot as coupling.sim.simulation.Simulation.snapshot() lays it out (BodyTable.to_dict)."""
    from coupling.sim.simulation import BodyTable

    tri = pv.hull_triangles(CUBE)
    bt = BodyTable(
        ids=[5, 9, 20],
        parent=[-1, -1, 7],
        generation=[0, 0, 1],
        radius=[5e-4, 4e-4, 0.0],
        volume=[5e-10, 3e-10, 2e-10],
        mass=[1.0, 1.0, 1.0],
        inertia=np.tile(np.eye(3), (3, 1, 1)),
        pieces=[None, None, [(CUBE * 2e-4, tri), (CUBE * 1e-4 + 3e-4, tri)]],
    )
    d = bt.to_dict()
    shapes = d.pop("shapes")
    pos = np.array([[0, 0, 0], [2e-3, 0, 0], [0, 2e-3, 0]], dtype=np.float32)
    snap = {"bodies": dict(d, position=pos, orientation=np.tile(np.float32([0, 0, 0, 1]), (3, 1))), "shapes": shapes}
    b = pv.snapshot_to_viz(snap)["bodies"]
    assert (b["id"] == 5).sum() == (b["id"] == 9).sum() == 80 and (b["id"] == 20).sum() == 24
    pts = b["points"][np.unique(b["cells"][b["id"] == 20])]
    assert np.allclose(pts.min(axis=0), [-2e-4, 2e-3 - 2e-4, -2e-4]) and np.allclose(
        pts.max(axis=0), [4e-4, 2e-3 + 4e-4, 4e-4]
    )


def test_box_walls_skewed_axes():
    c, s_ = np.cos(0.3), np.sin(0.3)
    axes = np.array([[1.0, 0.0, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])  # y walls tilted
    q = pv.box_walls([0, 1, 0, 2, 0, 3], axes)
    for k, (lo, hi) in enumerate([(0, 1), (0, 2), (0, 3)]):
        proj = q["points"] @ axes[k]
        assert set(np.round(proj, 12)) == {lo, hi}
    wall_of_corner = q["points"][q["cells"][3]] @ axes[1]  # the y+ quad lies on e_y · x = 2
    assert np.allclose(wall_of_corner, 2.0)


def test_box_walls_outward_quads():
    q = pv.box_walls([0, 1, 0, 2, 0, 3])
    p, c = q["points"], q["cells"]
    centre = np.array([0.5, 1.0, 1.5])
    for quad in c:
        v = p[quad]
        n = np.cross(v[1] - v[0], v[2] - v[0])
        assert np.dot(n, v.mean(axis=0) - centre) > 0  # outward, counter-clockwise from outside
        assert np.isclose(np.abs(n).max(), np.linalg.norm(n))  # axis-aligned face


def test_static_topology_linked_faces_used_glyph_mode_and_every(tmp_path):
    snaps = [_snapshot(4, step=0, with_piece=True) for _ in range(3)]
    for k, sn in enumerate(snaps):  # same bodies, moving
        sn["bodies"]["position"] = sn["bodies"]["position"] + 1e-4 * k
    # recorded triangles (coupling.sim.simulation.BodyTable.to_dict layout): a cube split into 12, reversed
    tri = pv.hull_triangles(CUBE)[:, ::-1]
    snaps[0]["shapes"]["faces"] = np.concatenate([tri, tri, tri])
    for sn in snaps:
        sn["shapes"]["faces"] = snaps[0]["shapes"]["faces"]
        sn["shapes"]["face_start"] = np.array([0, 12, 24])
        sn["shapes"]["face_count"] = np.array([12, 12, 12])
    path = _records(tmp_path, snaps)
    xdmf = pv.export_run(path)
    with h5py.File(tmp_path / "run.viz.h5", "r") as f:
        a, b = f["steps/000000/bodies"], f["steps/000002/bodies"]
        assert a["cells"].id == b["cells"].id and a["id"].id == b["id"].id  # hard links, stored once
        assert a["points"].id != b["points"].id and a["points"].dtype == np.float32
        assert a["cells"].dtype == np.int32
    m = pv.read_step(xdmf, 2, "bodies")
    cube_cells = m.cells[0].data[m.cell_data["id"][0] == 15]
    assert cube_cells.shape == (12, 3)
    v = m.points
    n = np.cross(v[cube_cells[:, 1]] - v[cube_cells[:, 0]], v[cube_cells[:, 2]] - v[cube_cells[:, 0]])
    c = v[np.unique(cube_cells)].mean(axis=0)
    assert (np.einsum("ij,ij->i", n, v[cube_cells].mean(axis=1) - c) < 0).all()  # the recorded (reversed) faces
    # glyph mode: spheres only as centres; every=2 keeps steps 0 and 2 (the last always)
    xdmf = pv.export_run(path, spheres="glyph", every=2)
    ET.parse(xdmf).getroot()  # well-formed XML
    assert len(pv.xdmf_times(xdmf)) == 2
    m = pv.read_step(xdmf, 1, "bodies")
    assert m.points.shape == (3 * 8, 3) and len(m.cells[0].data) == 36
    assert pv.read_step(xdmf, 1, "centres").points.shape == (6, 3)
    from geometry.checks import ConfigError

    with pytest.raises(ConfigError, match="viz.spheres"):
        pv.export_run(path, spheres="points")
    with pytest.raises(ConfigError, match="viz.every"):
        pv.export_run(path, every=0)


def test_unknown_contact_body_id_raises(tmp_path):
    snap = _snapshot(3, step=0, with_piece=False)
    snap["contacts"]["body_a"][0] = 99998
    snap["contacts"]["body_b"][0] = 10
    geo = pv.snapshot_to_viz(snap)  # an id outside the grains is a wall: drawn to the contact point
    assert geo["contacts"]["cells"].shape == (3, 2)
    snap["shapes"] = {
        "piece_body": np.array([3]),
        "vertex_start": np.array([0]),
        "vertex_count": np.array([8]),
        "vertices": CUBE,
    }
    with pytest.raises(ValueError, match=r"shapes/piece_body holds rows \[3\] outside the 3 rows of bodies"):
        pv.snapshot_to_viz(snap)


def test_vtk_reads_every_step_with_the_same_block_names(tmp_path):
    """VTK's XDMF reader (the one in the vtk wheel): four blocks named alike at every time; contacts
    at t = 0 (a placeholder when none carries force); zero-force contacts left out; ε1 as field data."""
    vtk = pytest.importorskip("vtk")
    snaps = [_snapshot(5, step=0, with_piece=False), _snapshot(7, step=1)]
    snaps[0]["contacts"]["force"][:] = 0.0  # speculative contacts only, as after consolidation
    snaps[1]["contacts"]["force"][1] = 0.0
    xdmf = pv.export_run(_records(tmp_path, snaps))
    r = vtk.vtkXdmfReader()
    r.SetFileName(str(xdmf))
    r.UpdateInformation()
    assert tuple(r.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())) == (0.0, 1e-3)
    seen = []
    for t, n_contacts, strain in ((0.0, 1, 0.0), (1e-3, 2, 0.01)):
        r.UpdateTimeStep(t)
        out = r.GetOutputDataObject(0)
        names = [out.GetMetaData(i).Get(vtk.vtkCompositeDataSet.NAME()) for i in range(out.GetNumberOfBlocks())]
        seen.append(names)
        blocks = dict(zip(names, (out.GetBlock(i) for i in range(out.GetNumberOfBlocks()))))
        assert blocks["contacts"].GetNumberOfCells() == n_contacts
        assert blocks["bodies"].GetFieldData().GetArray("axial_strain").GetValue(0) == pytest.approx(strain)
    assert seen[0] == seen[1] == ["bodies", "centres", "contacts", "walls"]
