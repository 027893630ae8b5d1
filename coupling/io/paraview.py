"""ParaView output: an XDMF 3 file beside a run's HDF5, bodies as their real shapes.

For every snapshot, four grids in a spatial collection, all in one temporal collection:

- ``bodies``: triangle surfaces of every grain — spheres as icospheres, convex pieces
  (fragments, compound pieces) as their hull polygons split into triangles — with cell data
  ``body`` (index), ``generation`` and ``breakages`` (number of breakages in the grain's
  lineage) so ParaView colours by either;
- ``centres``: one vertex per grain with ``radius``, ``generation``, ``breakages`` (for
  Glyph → Sphere, scale by radius);
- ``contacts``: the force network, one line per contact from the centre of body a to the
  centre of body b (to the contact point for a wall), cell data ``force`` (|f|, N) and
  ``normal_force`` (N);
- ``walls``: the six walls of the box as quads (cell data ``wall``: 0..5 = x−, x+, y−, y+,
  z−, z+).

The geometry is written into a sibling file ``<run>.viz.h5`` (group ``/steps/<k>/...``) so
the run's records stay untouched; ``<run>.xdmf`` references its datasets. Open the ``.xdmf``
in ParaView with the "XDMF Reader" (docs/paraview.md). :func:`read_step` reads one grid of
one step with meshio.

Inputs are plain numpy arrays named like the :class:`nscd.model.Model` attributes
(``shape_body``, ``shape_type``, ``shape_transform`` (s, 7: p, quat xyzw), ``shape_radius``,
``shape_vertex_start/count``, ``shape_face_start/count``, ``convex_vertices``,
``convex_face_vertex_start/count``, ``convex_face_vertices``) and per snapshot
``body_q`` (n, 7).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from coupling.io.atomic import atomic_write_text
from geometry.checks import check_range

__all__ = [
    "ShapeSurfaces",
    "polygons_to_triangles",
    "quat_rotate",
    "snapshot_geometry",
    "write_step",
    "write_xdmf",
    "read_step",
    "xdmf_times",
    "placeholder_contacts",
    "export_run",
    "snapshot_to_viz",
    "surfaces_from_snapshot",
    "hull_triangles",
    "box_walls",
    "has_snapshots",
    "SHAPE_SPHERE",
    "SHAPE_CONVEX",
    "SHAPE_PLANE",
]

SHAPE_SPHERE, SHAPE_CONVEX, SHAPE_PLANE = 0, 1, 2
PARTS = ("bodies", "centres", "contacts", "walls")


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (n, 3) by unit quaternions ``q`` (n, 4, x y z w)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def polygons_to_triangles(loops: Iterable[np.ndarray]) -> np.ndarray:
    """Polygon vertex loops (counter-clockwise from outside) → triangle fans (m, 3), same orientation."""
    out = []
    for loop in loops:
        loop = np.asarray(loop, dtype=np.int64)
        if loop.size < 3:
            raise ValueError(f"polygon face with {loop.size} vertices")
        k = np.arange(1, loop.size - 1)
        out.append(np.stack([np.full(k.size, loop[0]), loop[k], loop[k + 1]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


@dataclass(kw_only=True)
class ShapeSurfaces:
    """Triangle surfaces of every grain, in body frames, built once per set of shapes.

    ``points`` (P, 3) body-frame vertices, ``point_body`` (P,) body index, ``triangles``
    (T, 3) into ``points``, ``triangle_body`` (T,).
    """

    points: np.ndarray
    point_body: np.ndarray
    triangles: np.ndarray
    triangle_body: np.ndarray

    @classmethod
    def from_parts(
        cls,
        *,
        sphere_body=(),
        sphere_radius=(),
        sphere_offset=None,
        piece_body=(),
        piece_vertices=None,
        piece_vertex_start=(),
        piece_vertex_count=(),
        piece_triangles=None,
        piece_triangle_start=(),
        piece_triangle_count=(),
        subdivisions: int = 1,
    ) -> "ShapeSurfaces":
        """Spheres (body, radius, body-frame offset) and convex pieces (body, body-frame vertices,
        triangles with indices local to the piece) → one surface set."""
        check_range("viz.sphere_subdivisions", subdivisions, low=0, high=5, integer=True)
        pts, pbody, tris, tbody = [], [], [], []
        sb = np.asarray(sphere_body, dtype=np.int64).reshape(-1)
        if sb.size:
            r = np.asarray(sphere_radius, dtype=np.float64).reshape(-1)
            off = (
                np.zeros((sb.size, 3))
                if sphere_offset is None
                else np.asarray(sphere_offset, np.float64).reshape(-1, 3)
            )
            tv, tf = _icosphere(subdivisions)
            pts.append((tv[None, :, :] * r[:, None, None] + off[:, None, :]).reshape(-1, 3))
            pbody.append(np.repeat(sb, tv.shape[0]))
            tris.append((tf[None, :, :] + (np.arange(sb.size) * tv.shape[0])[:, None, None]).reshape(-1, 3))
            tbody.append(np.repeat(sb, tf.shape[0]))
        pb = np.asarray(piece_body, dtype=np.int64).reshape(-1)
        if pb.size:
            verts = np.asarray(piece_vertices, dtype=np.float64).reshape(-1, 3)
            vs = np.asarray(piece_vertex_start, dtype=np.int64)
            vc = np.asarray(piece_vertex_count, dtype=np.int64)
            tri = np.asarray(piece_triangles, dtype=np.int64).reshape(-1, 3)
            ts = np.asarray(piece_triangle_start, dtype=np.int64)
            tc = np.asarray(piece_triangle_count, dtype=np.int64)
            base = sum(p.shape[0] for p in pts)
            # piece vertices are copied in piece order, so local index k of piece j → new index
            new_start = base + np.concatenate(([0], np.cumsum(vc)[:-1]))
            pts.append(np.concatenate([verts[vs[j] : vs[j] + vc[j]] for j in range(pb.size)]))
            pbody.append(np.repeat(pb, vc))
            rows = np.concatenate([np.arange(ts[j], ts[j] + tc[j]) for j in range(pb.size)])
            owner = np.repeat(np.arange(pb.size), tc)
            local = tri[rows]
            if local.size and (local.min() < 0 or np.any(local.max(axis=1) >= vc[owner])):
                raise ValueError("convex piece triangles index outside their piece's vertices")
            tris.append(local + new_start[owner][:, None])
            tbody.append(pb[owner])
        if not pts:
            return cls(
                points=np.zeros((0, 3)),
                point_body=np.zeros(0, np.int64),
                triangles=np.zeros((0, 3), np.int64),
                triangle_body=np.zeros(0, np.int64),
            )
        return cls(
            points=np.concatenate(pts),
            point_body=np.concatenate(pbody),
            triangles=np.concatenate(tris),
            triangle_body=np.concatenate(tbody),
        )

    @classmethod
    def from_tables(cls, tables: dict, *, subdivisions: int = 1, bodies: np.ndarray | None = None) -> "ShapeSurfaces":
        """Surfaces from nscd-model shape tables (planes skipped); ``bodies`` (indices) limits them to grains."""
        shape_body = np.asarray(tables["shape_body"], dtype=np.int64)
        shape_type = np.asarray(tables["shape_type"], dtype=np.int64)
        xf = np.asarray(tables["shape_transform"], dtype=np.float64).reshape(-1, 7)
        radius = np.asarray(tables["shape_radius"], dtype=np.float64)
        keep = shape_type != SHAPE_PLANE
        if bodies is not None:
            keep &= np.isin(shape_body, np.asarray(bodies, dtype=np.int64))
        sph = np.flatnonzero(keep & (shape_type == SHAPE_SPHERE))
        cvx = np.flatnonzero(keep & (shape_type == SHAPE_CONVEX))
        verts, vstart, vcount, tris, tstart, tcount = [], [], [], [], [], []
        nv = nt = 0
        if cvx.size:
            vs = np.asarray(tables["shape_vertex_start"], dtype=np.int64)
            vc = np.asarray(tables["shape_vertex_count"], dtype=np.int64)
            fs = np.asarray(tables["shape_face_start"], dtype=np.int64)
            fc = np.asarray(tables["shape_face_count"], dtype=np.int64)
            cverts = np.asarray(tables["convex_vertices"], dtype=np.float64).reshape(-1, 3)
            fvs = np.asarray(tables["convex_face_vertex_start"], dtype=np.int64)
            fvc = np.asarray(tables["convex_face_vertex_count"], dtype=np.int64)
            fv = np.asarray(tables["convex_face_vertices"], dtype=np.int64)
            for s in cvx:
                if vc[s] < 4 or fc[s] < 4:
                    raise ValueError(f"convex shape {s} has {vc[s]} vertices and {fc[s]} faces: not a closed hull")
                v = cverts[vs[s] : vs[s] + vc[s]]
                verts.append(quat_rotate(np.broadcast_to(xf[s, 3:], (v.shape[0], 4)), v) + xf[s, :3])
                loops = [fv[fvs[f] : fvs[f] + fvc[f]] for f in range(fs[s], fs[s] + fc[s])]
                t = polygons_to_triangles(loops)
                tris.append(t)
                vstart.append(nv), vcount.append(v.shape[0]), tstart.append(nt), tcount.append(t.shape[0])
                nv += v.shape[0]
                nt += t.shape[0]
        return cls.from_parts(
            sphere_body=shape_body[sph],
            sphere_radius=radius[sph],
            sphere_offset=xf[sph, :3],
            piece_body=shape_body[cvx],
            piece_vertices=np.concatenate(verts) if verts else None,
            piece_vertex_start=vstart,
            piece_vertex_count=vcount,
            piece_triangles=np.concatenate(tris) if tris else None,
            piece_triangle_start=tstart,
            piece_triangle_count=tcount,
            subdivisions=subdivisions,
        )

    def world_points(self, body_q: np.ndarray) -> np.ndarray:
        """World coordinates of the surface vertices for body poses ``body_q`` (n, 7)."""
        bq = np.asarray(body_q, dtype=np.float64).reshape(-1, 7)
        return quat_rotate(bq[self.point_body, 3:], self.points) + bq[self.point_body, :3]


def snapshot_geometry(
    surfaces: ShapeSurfaces,
    *,
    body_q: np.ndarray,
    grains: np.ndarray,
    radius: np.ndarray,
    generation: np.ndarray | None = None,
    breakages: np.ndarray | None = None,
    contact_body_a: np.ndarray | None = None,
    contact_body_b: np.ndarray | None = None,
    contact_point: np.ndarray | None = None,
    contact_force: np.ndarray | None = None,
    contact_normal: np.ndarray | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """The three grids of one snapshot as arrays: ``{part: {"points", "cells", <data>...}}``.

    ``grains`` are the body indices shown as centres (walls excluded); ``radius`` their
    bounding or equivalent radius (m); contact arrays are per contact (forces in N, world).
    """
    bq = np.asarray(body_q, dtype=np.float64).reshape(-1, 7)
    n = bq.shape[0]
    gen = np.zeros(n, np.int32) if generation is None else np.asarray(generation, np.int32)
    brk = np.zeros(n, np.int32) if breakages is None else np.asarray(breakages, np.int32)
    grains = np.asarray(grains, dtype=np.int64)
    tb = surfaces.triangle_body
    out = {
        "bodies": {
            "points": surfaces.world_points(bq),
            "cells": surfaces.triangles.astype(np.int64),
            "body": tb.astype(np.int32),
            "generation": gen[tb],
            "breakages": brk[tb],
        },
        "centres": {
            "points": bq[grains, :3],
            "cells": np.arange(grains.size, dtype=np.int64)[:, None],
            "body": grains.astype(np.int32),
            "radius": np.asarray(radius, dtype=np.float64).reshape(-1),
            "generation": gen[grains],
            "breakages": brk[grains],
        },
    }
    if contact_body_a is not None and len(contact_body_a):
        a = np.asarray(contact_body_a, np.int64)
        b = np.asarray(contact_body_b, np.int64)
        p = np.asarray(contact_point, np.float64).reshape(-1, 3)
        f = np.asarray(contact_force, np.float64).reshape(-1, 3)
        is_grain = np.zeros(n, dtype=bool)
        is_grain[grains] = True
        end_a = np.where(is_grain[a][:, None], bq[a, :3], p)
        end_b = np.where(is_grain[b][:, None], bq[b, :3], p)
        pts = np.empty((2 * a.size, 3))
        pts[0::2], pts[1::2] = end_a, end_b
        fn = (
            np.einsum("ij,ij->i", f, np.asarray(contact_normal, np.float64).reshape(-1, 3))
            if contact_normal is not None
            else np.linalg.norm(f, axis=1)
        )
        out["contacts"] = {
            "points": pts,
            "cells": np.arange(2 * a.size, dtype=np.int64).reshape(-1, 2),
            "body_a": a.astype(np.int32),
            "body_b": b.astype(np.int32),
            "force": np.linalg.norm(f, axis=1),
            "normal_force": fn,
        }
    return out


# --------------------------------------------------------------------------- HDF5 + XDMF
def write_step(
    viz, index: int, *, time: float, strain: float | None, geometry: dict, previous: dict | None = None
) -> dict:
    """Write one snapshot's grids (from :func:`snapshot_geometry`) to ``/steps/<index>`` of an
    open h5py file: points float32 (m), cells int32, data float32/int32.

    ``previous`` is what the call for the previous step returned: arrays equal to that step's
    (the cells and ids of a run whose bodies did not change) become HDF5 hard links to its
    datasets instead of copies. Returns ``{(part, key): (array, dataset)}`` for the next call.
    """
    name = f"steps/{index:06d}"
    if name in viz:
        del viz[name]
    g = viz.create_group(name)
    g.attrs["time"] = float(time)
    g.attrs["strain"] = float("nan") if strain is None else float(strain)
    previous = previous or {}
    written: dict = {}
    for part, arrays in geometry.items():
        if part not in PARTS:
            raise ValueError(f"unknown viz part {part!r}; parts are {PARTS}")
        if arrays["cells"].shape[0] == 0:
            continue  # empty grids confuse readers: leave them out
        pg = g.create_group(part)
        for key, arr in arrays.items():
            arr = np.asarray(arr)
            if arr.dtype.kind == "f":
                arr = arr.astype(np.float32)
            elif arr.dtype.kind in "iub":
                arr = arr.astype(np.int32)
            prev = previous.get((part, key))
            if (
                prev is not None
                and prev[0].shape == arr.shape
                and prev[0].dtype == arr.dtype
                and np.array_equal(prev[0], arr)
            ):
                pg[key] = prev[1]  # hard link: same data, no copy
                written[(part, key)] = prev
                continue
            ds = pg.create_dataset(key, data=arr, compression="gzip", compression_opts=1, shuffle=True)
            written[(part, key)] = (arr, ds)
    return written


_TOPOLOGY = {
    "bodies": ("Triangle", 3),
    "centres": ("Polyvertex", 1),
    "contacts": ("Polyline", 2),
    "walls": ("Quadrilateral", 4),
}


def box_walls(wall_position, axes=None) -> dict[str, np.ndarray]:
    """The six walls as quads from their plane coordinates x−, x+, y−, y+, z−, z+ (m) along the
    unit wall-pair ``axes`` (3, 3) (default x, y, z): corner c solves e_k · c = w_k."""
    w = np.asarray(wall_position, dtype=np.float64).reshape(6)
    E = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64).reshape(3, 3)
    x, y, z = w[0:2], w[2:4], w[4:6]
    rhs = np.array([[x[i], y[j], z[k]] for k in (0, 1) for j in (0, 1) for i in (0, 1)])  # corner ijk → 4k+2j+i
    pts = np.linalg.solve(E, rhs.T).T
    quads = np.array(
        [
            [0, 4, 6, 2],
            [1, 3, 7, 5],  # x−, x+
            [0, 1, 5, 4],
            [2, 6, 7, 3],  # y−, y+
            [0, 2, 3, 1],
            [4, 5, 7, 6],
        ],  # z−, z+
        dtype=np.int64,
    )
    return {"points": pts, "cells": quads, "wall": np.arange(6, dtype=np.int32)}


def _data_item(parent, h5name: str, ds) -> None:
    kind = ds.dtype.kind
    nt = {"f": "Float", "i": "Int", "u": "UInt"}[kind]
    di = ET.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(map(str, ds.shape)),
        NumberType=nt,
        Precision=str(ds.dtype.itemsize),
        Format="HDF",
    )
    di.text = f"{h5name}:{ds.name}"


def write_xdmf(viz_path: str | Path, xdmf_path: str | Path | None = None) -> Path:
    """Write the XDMF 3 file describing every step of the viz HDF5 (atomically); returns its path.

    Layout: ``Domain/Grid[Name=run]`` is a spatial collection of one temporal collection per
    part (``bodies``, ``centres``, ``contacts``, ``walls``), each holding one uniform grid per
    snapshot with its ``Time``. ParaView and VTK's XDMF readers then show one block per part
    under the same name at every time (a temporal collection of spatial collections makes
    them ``bodies``, ``bodies[1]``, ...). Every grid carries field data (``Center="Grid"``):
    ``time`` (s), ``axial_strain`` (ε1 = ln(H0/H), NaN when the series lacks it) and ``step``.
    """
    import h5py

    viz_path = Path(viz_path)
    xdmf_path = (
        Path(xdmf_path) if xdmf_path is not None else viz_path.with_name(viz_path.name.replace(".viz.h5", "") + ".xdmf")
    )
    rel = os.path.relpath(viz_path, xdmf_path.parent)
    root = ET.Element("Xdmf", Version="3.0", attrib={"xmlns:xi": "http://www.w3.org/2001/XInclude"})
    domain = ET.SubElement(root, "Domain")
    run = ET.SubElement(domain, "Grid", Name="run", GridType="Collection", CollectionType="Spatial")
    with h5py.File(viz_path, "r") as f:
        steps = sorted(f["steps"].keys()) if "steps" in f else []
        present = [p for p in PARTS if any(p in f["steps"][k] for k in steps)]
        series = {
            p: ET.SubElement(run, "Grid", Name=p, GridType="Collection", CollectionType="Temporal") for p in present
        }
        for key in steps:
            g = f["steps"][key]
            fields = {
                "time": float(g.attrs["time"]),
                "axial_strain": float(g.attrs.get("strain", np.nan)),
                "step": int(g.attrs.get("step", int(key))),
            }
            for part in present:
                if part not in g:
                    continue
                pg = g[part]
                ttype, npe = _TOPOLOGY[part]
                grid = ET.SubElement(series[part], "Grid", Name=part, GridType="Uniform")
                ET.SubElement(grid, "Time", Value=repr(fields["time"]))
                topo = ET.SubElement(
                    grid,
                    "Topology",
                    TopologyType=ttype,
                    NumberOfElements=str(pg["cells"].shape[0]),
                    NodesPerElement=str(npe),
                )
                _data_item(topo, rel, pg["cells"])
                geo = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
                _data_item(geo, rel, pg["points"])
                for name in pg.keys():
                    if name in ("points", "cells"):
                        continue
                    ds = pg[name]
                    center = "Node" if part == "centres" else "Cell"
                    at = ET.SubElement(
                        grid,
                        "Attribute",
                        Name=name,
                        AttributeType="Scalar" if ds.ndim == 1 else "Vector",
                        Center=center,
                    )
                    _data_item(at, rel, ds)
                for name, value in fields.items():  # field data (one value per grid): time (s), ε1, step
                    at = ET.SubElement(grid, "Attribute", Name=name, AttributeType="Scalar", Center="Grid")
                    di = ET.SubElement(
                        at,
                        "DataItem",
                        Dimensions="1",
                        Format="XML",
                        NumberType="Int" if isinstance(value, int) else "Float",
                        Precision="4" if isinstance(value, int) else "8",
                    )
                    di.text = repr(value) if math.isfinite(value) else "nan"
    ET.indent(root)
    atomic_write_text(xdmf_path, '<?xml version="1.0" ?>\n' + ET.tostring(root, encoding="unicode") + "\n")
    return xdmf_path


def xdmf_times(xdmf_path: str | Path, part: str = "bodies") -> list[float]:
    """The snapshot times (s) of one part's series in an XDMF file from :func:`write_xdmf`."""
    series = ET.parse(xdmf_path).getroot().find(f"Domain/Grid/Grid[@Name='{part}']")
    if series is None:
        raise KeyError(f"{xdmf_path} has no {part!r} series")
    return [float(g.find("Time").get("Value")) for g in series.findall("Grid")]


def read_step(xdmf_path: str | Path, step: int, part: str = "bodies"):
    """One grid (``bodies``, ``centres``, ``contacts`` or ``walls``) of step ``step`` (position in the series) as a meshio Mesh."""
    import tempfile

    import meshio

    xdmf_path = Path(xdmf_path)
    tree = ET.parse(xdmf_path)
    series = tree.getroot().find(f"Domain/Grid/Grid[@Name='{part}']")
    if series is None:
        raise KeyError(f"step {step} of {xdmf_path} has no {part!r} grid")
    steps = series.findall("Grid")
    if not -len(steps) <= step < len(steps):
        raise IndexError(f"{xdmf_path} has {len(steps)} steps, asked for step {step}")
    import copy

    grid = copy.deepcopy(steps[step])
    for child in list(grid):  # meshio reads neither a grid's Time nor field data (Center="Grid")
        if child.tag == "Time" or (child.tag == "Attribute" and child.get("Center") == "Grid"):
            grid.remove(child)
    root = ET.Element("Xdmf", Version="3.0")
    ET.SubElement(root, "Domain").append(grid)
    fd, tmp = tempfile.mkstemp(suffix=".xdmf", dir=xdmf_path.parent)  # HDF paths are relative to the XDMF
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(ET.tostring(root, encoding="unicode"))
        return meshio.read(tmp, file_format="xdmf")
    finally:
        os.unlink(tmp)


# --------------------------------------------------------------------------- records → viz
def has_snapshots(h5_path: str | Path) -> bool:
    """Whether a run's records file has snapshots :func:`export_run` can show."""
    import h5py

    try:
        with h5py.File(h5_path, "r") as f:
            return "snapshots" in f and len(f["snapshots"]) > 0
    except OSError:
        return False


def hull_triangles(vertices: np.ndarray) -> np.ndarray:
    """Outward-oriented triangles (m, 3) of the convex hull of ``vertices`` (indices into them)."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    hull = ConvexHull(v)
    tri = hull.simplices.astype(np.int64)
    n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    out = np.einsum("ij,ij->i", n, v[tri].mean(axis=1) - v.mean(axis=0)) < 0
    tri[out] = tri[out][:, ::-1]
    return tri


def surfaces_from_snapshot(snap: dict, *, subdivisions: int = 1, spheres: bool = True) -> ShapeSurfaces:
    """Surfaces of a records snapshot (``coupling.io.records`` layout): bodies without convex
    pieces are spheres of ``bodies/radius`` (left out when ``spheres`` is false); convex
    pieces ``shapes/*`` (``piece_body``: row in ``bodies``; body-frame vertices) are drawn with their recorded triangles
    ``faces`` (rows ``face_start`` .. + ``face_count``, local indices), or as the hull of
    their vertices when the records hold no faces."""
    bodies = snap["bodies"]
    n = np.asarray(bodies["id"]).size
    shapes = snap.get("shapes") or {}
    index = np.asarray(shapes.get("piece_body", np.zeros(0)), dtype=np.int64).reshape(-1)  # rows in bodies
    if index.size and (index.min() < 0 or index.max() >= n):
        bad = index[(index < 0) | (index >= n)][:5]
        raise ValueError(f"shapes/piece_body holds rows {bad.tolist()} outside the {n} rows of bodies")
    has_piece = np.zeros(n, dtype=bool)
    has_piece[index] = True
    piece_body_id = index
    sph = np.flatnonzero(~has_piece) if spheres else np.zeros(0, np.int64)
    kw = {}
    if piece_body_id.size:
        verts = np.asarray(shapes["vertices"], dtype=np.float64).reshape(-1, 3)
        vs = np.asarray(shapes["vertex_start"], dtype=np.int64)
        vc = np.asarray(shapes["vertex_count"], dtype=np.int64)
        faces = np.asarray(shapes.get("faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
        if faces.shape[0] and "face_start" in shapes and "face_count" in shapes:
            ts = np.asarray(shapes["face_start"], dtype=np.int64)
            tc = np.asarray(shapes["face_count"], dtype=np.int64)
            tri_all = faces
        else:
            tris = [hull_triangles(verts[vs[j] : vs[j] + vc[j]]) for j in range(piece_body_id.size)]
            tc = np.array([t.shape[0] for t in tris], dtype=np.int64)
            ts = np.concatenate(([0], np.cumsum(tc)[:-1]))
            tri_all = np.concatenate(tris)
        kw = dict(
            piece_body=index,
            piece_vertices=verts,
            piece_vertex_start=vs,
            piece_vertex_count=vc,
            piece_triangles=tri_all,
            piece_triangle_start=ts,
            piece_triangle_count=tc,
        )
    return ShapeSurfaces.from_parts(
        sphere_body=sph, sphere_radius=np.asarray(bodies["radius"], np.float64)[sph], subdivisions=subdivisions, **kw
    )


def _index_of(ids: np.ndarray, query: np.ndarray, what: str) -> np.ndarray:
    """Positions of body ids ``query`` in ``ids``; unknown ids raise naming ``what``."""
    order = np.argsort(ids, kind="stable")
    pos = np.searchsorted(ids[order], query)
    pos = np.clip(pos, 0, max(ids.size - 1, 0))
    found = ids.size > 0 and np.all(ids[order][pos] == query) if query.size else True
    if not found:
        bad = query[~np.isin(query, ids)][:5]
        raise ValueError(f"{what} refers to body ids {bad.tolist()} that are not in bodies/id")
    return order[pos] if query.size else np.zeros(0, np.int64)


def snapshot_to_viz(
    snap: dict,
    *,
    subdivisions: int = 1,
    surfaces: ShapeSurfaces | None = None,
    spheres: str = "surface",
    zero_force_contacts: bool = False,
) -> dict:
    """The grids of one records snapshot (:func:`snapshot_geometry` output plus walls).

    Contacts that carry no force (speculative contacts of the swept collision margin, the
    gaps not yet closed) are left out unless ``zero_force_contacts``."""
    from geometry.checks import check_choice

    check_choice("viz.spheres", spheres, ("surface", "glyph"))
    bodies = snap["bodies"]
    ids = np.asarray(bodies["id"], dtype=np.int64)
    n = ids.size
    surfaces = surfaces or surfaces_from_snapshot(snap, subdivisions=subdivisions, spheres=spheres == "surface")
    pos = np.asarray(bodies["position"], np.float64).reshape(n, 3)
    quat = np.asarray(bodies.get("orientation", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))), np.float64).reshape(n, 4)
    kw = {}
    c = dict(snap.get("contacts") or {})
    if "force" in c and len(c["force"]) and not zero_force_contacts:
        keep = np.linalg.norm(np.asarray(c["force"], np.float64).reshape(-1, 3), axis=1) > 0.0
        c = {k: np.asarray(v)[keep] for k, v in c.items()}
    if "body_a" in c and len(c["body_a"]):
        a_id = np.asarray(c["body_a"], np.int64)
        b_id = np.asarray(c["body_b"], np.int64)
        # walls (ids not among the grains) end their line at the contact point
        known = np.isin(a_id, ids), np.isin(b_id, ids)
        pad = n  # a virtual body index for walls: never a grain
        a = np.where(known[0], _index_of(ids, np.where(known[0], a_id, ids[0]), "contacts/body_a"), pad)
        b = np.where(known[1], _index_of(ids, np.where(known[1], b_id, ids[0]), "contacts/body_b"), pad)
        kw = dict(
            contact_body_a=a,
            contact_body_b=b,
            contact_point=c["point"],
            contact_force=c["force"],
            contact_normal=c.get("normal"),
        )
        pos = np.vstack([pos, np.zeros((1, 3))])
        quat = np.vstack([quat, [[0.0, 0.0, 0.0, 1.0]]])
    gen = np.asarray(bodies.get("generation", np.zeros(n)), np.int32)
    # breakages in the grain's lineage: the generation, unless the records count them
    brk = np.asarray(bodies.get("breakages", gen), np.int32)
    body_q = np.hstack([pos, quat])
    pad = (lambda a: np.concatenate([a, [0]])) if kw else (lambda a: a)
    radius = np.asarray(bodies["radius"], np.float64)
    if "volume" in bodies:  # polyhedra (radius 0): the equivalent sphere's radius, for glyphs
        radius = np.where(radius > 0, radius, np.cbrt(3.0 * np.asarray(bodies["volume"], np.float64) / (4.0 * np.pi)))
    geo = snapshot_geometry(
        surfaces, body_q=body_q, grains=np.arange(n), radius=radius, generation=pad(gen), breakages=pad(brk), **kw
    )
    geo["bodies"]["id"] = ids[geo["bodies"]["body"]]
    geo["centres"]["id"] = ids
    if "parent" in bodies:
        geo["centres"]["parent"] = np.asarray(bodies["parent"], np.int64)
    if "velocity" in bodies:
        geo["centres"]["velocity"] = np.asarray(bodies["velocity"], np.float64).reshape(n, 3)
    walls = snap.get("walls") or {}
    if "position" in walls and np.asarray(walls["position"]).size == 6:
        geo["walls"] = box_walls(walls["position"], walls.get("axes"))
    if "contacts" in geo:  # report body ids, as the records do
        geo["contacts"]["body_a"] = np.asarray(c["body_a"], np.int64)
        geo["contacts"]["body_b"] = np.asarray(c["body_b"], np.int64)
    return geo


def placeholder_contacts(geo: dict) -> dict[str, np.ndarray]:
    """A ``contacts`` grid for a snapshot without loaded contacts: one zero-length line at the
    centroid of the grains, ``body_a = body_b = -1``, forces 0. Every step then has the same
    four blocks (ParaView keeps block names and colour maps over time; empty grids are not
    read by every XDMF reader)."""
    c = np.asarray(geo["centres"]["points"], np.float64).reshape(-1, 3)
    p = c.mean(axis=0) if c.size else np.zeros(3)
    return {
        "points": np.stack([p, p]),
        "cells": np.array([[0, 1]], np.int64),
        "body_a": np.array([-1], np.int64),
        "body_b": np.array([-1], np.int64),
        "force": np.zeros(1),
        "normal_force": np.zeros(1),
    }


def export_run(
    h5_path: str | Path,
    *,
    subdivisions: int = 1,
    xdmf_path: str | Path | None = None,
    every: int = 1,
    spheres: str = "surface",
    progress: bool = False,
) -> Path:
    """Write ``<run>.viz.h5`` and ``<run>.xdmf`` for the snapshots of a run's records file.

    ``every``: every k-th snapshot (the last always); ``spheres``: ``"surface"`` (icospheres
    of ``subdivisions``) or ``"glyph"`` (left out of ``bodies``, drawn from ``centres`` by
    radius: for runs of many spheres). The viz file is written to a temporary name and
    renamed, so a reader never sees half of it.
    """
    import h5py

    from coupling.io import records

    h5_path = Path(h5_path)
    viz_path = h5_path.with_name(h5_path.stem + ".viz.h5")
    tmp = viz_path.with_name("." + viz_path.name + f".tmp{os.getpid()}")
    steps = records.list_snapshots(h5_path)
    check_range("viz.every", every, low=1, integer=True)
    keep = steps[::every]
    if steps and keep[-1] != steps[-1]:
        keep.append(steps[-1])  # always the final state
    steps = keep
    series = records.read_series(h5_path)
    strain_col = next((series[k] for k in ("axial_strain", "eps1", "strain") if k in series), None)
    try:
        with h5py.File(tmp, "w") as viz:
            previous = None
            for index, step in enumerate(steps):
                snap = records.read_snapshot(h5_path, step)
                at = snap.get("attrs", {})
                row = int(at.get("series_rows", 0)) - 1
                strain = float(strain_col[row]) if strain_col is not None and 0 <= row < strain_col.size else None
                if strain is None and row < 0 and strain_col is not None:
                    strain = 0.0  # before the first series row: the consolidated specimen, not sheared yet
                geo = snapshot_to_viz(snap, subdivisions=subdivisions, spheres=spheres)
                if "contacts" not in geo:
                    geo["contacts"] = placeholder_contacts(geo)
                previous = write_step(
                    viz, index, time=float(at.get("time", step)), strain=strain, geometry=geo, previous=previous
                )
                viz[f"steps/{index:06d}"].attrs["step"] = int(step)
                if progress:
                    from coupling.io.progress import get_logger

                    get_logger("viz").info("snapshot %d/%d (step %d)", index + 1, len(steps), step)
        os.replace(tmp, viz_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return write_xdmf(viz_path, xdmf_path or h5_path.with_suffix(".xdmf"))
