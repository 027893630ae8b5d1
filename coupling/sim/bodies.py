"""The body table of a simulation (:class:`BodyTable`): per grain its id, parent, generation,
shape (sphere radius or convex pieces), volume, mass and inertia, and per convex piece a cache
of its NSCD hull data (coupling.sim.simulation, module doc); the hull cache as arrays for a
snapshot and back."""

from __future__ import annotations

import numpy as np


__all__ = [
    "BodyTable",
    "specimen_bodies",
    "HULL_STATS",
    "HULL_PREFIX",
    "piece_hull_data",
    "pieces_hull_data",
    "hull_cache_to_arrays",
    "hull_cache_from_arrays",
]


HULL_STATS = {"computed": 0, "reused": 0}


def piece_hull_data(vertices):
    """NSCD hull data of one convex piece (``nscd.model.convex_hull_data``, budget 32 vertices)."""
    from nscd.model import convex_hull_data

    HULL_STATS["computed"] += 1
    return convex_hull_data(vertices)


def pieces_hull_data(vertex_arrays) -> list:
    """:func:`piece_hull_data` of many pieces in one batch (``nscd.convex.build_convex_hulls``:
    the same hull data, bit for bit, at a fraction of the cost per piece)."""
    from nscd.convex import build_convex_hulls

    vertex_arrays = list(vertex_arrays)
    HULL_STATS["computed"] += len(vertex_arrays)
    return build_convex_hulls(vertex_arrays, max_vertices=32)


class BodyTable:
    """Host-side table of the grains (module docstring); rows in model order after the walls."""

    def __init__(
        self, *, ids, parent, generation, radius, volume, mass, inertia, pieces=None, next_id=None, hulls=None
    ):
        self.ids = np.asarray(ids, dtype=np.int64)
        n = self.ids.size
        self.parent = np.asarray(parent, dtype=np.int64).reshape(n)
        self.generation = np.asarray(generation, dtype=np.int64).reshape(n)
        self.radius = np.asarray(radius, dtype=np.float64).reshape(n)
        self.volume = np.asarray(volume, dtype=np.float64).reshape(n)
        self.mass = np.asarray(mass, dtype=np.float64).reshape(n)
        self.inertia = np.asarray(inertia, dtype=np.float64).reshape(n, 3, 3)
        self.pieces = list(pieces) if pieces is not None else [None] * n
        # per row None (not built yet / sphere) or [(vertices array the hull was built from, hull data)]
        self.hulls = list(hulls) if hulls is not None else [None] * n
        if len(self.pieces) != n or len(self.hulls) != n:
            raise ValueError(f"BodyTable: {len(self.pieces)} piece rows and {len(self.hulls)} hull rows for {n} bodies")
        self.next_id = int(self.ids.max() + 1 if n else 0) if next_id is None else int(next_id)

    def piece_hulls(self, row: int) -> list:
        """NSCD hull data (``nscd.convex.ConvexHullData``) of each convex piece of ``row``,
        from the cache when it was built from the same vertex arrays, else computed and cached."""
        pcs = self.pieces[row]
        if not pcs:
            return []
        cached = self.hulls[row]
        if cached is not None and len(cached) == len(pcs) and all(cv is v for (cv, _h), (v, _f) in zip(cached, pcs)):
            HULL_STATS["reused"] += len(pcs)
            return [h for _v, h in cached]
        fresh = []
        for k, (v, _f) in enumerate(pcs):
            if cached is not None and k < len(cached) and cached[k][0] is v:
                fresh.append(cached[k])
                HULL_STATS["reused"] += 1
            else:
                fresh.append((v, piece_hull_data(v)))
        self.hulls[row] = fresh
        return [h for _v, h in fresh]

    def ensure_hulls(self, rows) -> int:
        """Bring the hull cache of ``rows`` (body-table rows) to what :meth:`piece_hulls` would
        leave there, computing every missing hull of all those rows in one batch
        (:func:`pieces_hull_data`); returns how many hulls were computed. Afterwards each
        convex row's cache holds one ``(vertex array, hull)`` per piece, in piece order."""
        need, todo = [], []  # rows whose cache is not their pieces'; (row, piece, vertices) to compute
        for row in rows:
            pcs = self.pieces[row]
            if not pcs:
                continue
            cached = self.hulls[row]
            if (
                cached is not None
                and len(cached) == len(pcs)
                and all(cv is v for (cv, _h), (v, _f) in zip(cached, pcs))
            ):
                continue
            need.append(row)
            for k, (v, _f) in enumerate(pcs):
                if not (cached is not None and k < len(cached) and cached[k][0] is v):
                    todo.append((row, k, v))
        fresh = dict(zip(((r, k) for r, k, _v in todo), pieces_hull_data([v for _r, _k, v in todo]))) if todo else {}
        for row in need:
            cached = self.hulls[row]
            self.hulls[row] = [
                (v, fresh[(row, k)]) if (row, k) in fresh else cached[k] for k, (v, _f) in enumerate(self.pieces[row])
            ]
        return len(todo)

    def clear_hull_cache(self) -> None:
        """Forget all cached hull data (the next model build recomputes every hull)."""
        self.hulls = [None] * len(self)

    @classmethod
    def spheres(cls, diameters, density) -> "BodyTable":
        d = np.asarray(diameters, dtype=np.float64)
        r = 0.5 * d
        vol = 4.0 / 3.0 * np.pi * r**3
        mass = density * vol
        inertia = (0.4 * mass * r**2)[:, None, None] * np.eye(3)[None]
        n = d.size
        return cls(
            ids=np.arange(n),
            parent=np.full(n, -1),
            generation=np.zeros(n),
            radius=r,
            volume=vol,
            mass=mass,
            inertia=inertia,
        )

    def __len__(self) -> int:
        return int(self.ids.size)

    def row_of(self, body_id: int) -> int:
        hit = np.nonzero(self.ids == body_id)[0]
        if hit.size != 1:
            raise KeyError(f"no body with id {body_id}")
        return int(hit[0])

    @property
    def is_sphere(self) -> np.ndarray:
        return self.radius > 0

    def to_dict(self) -> dict:
        """Arrays for a snapshot (pieces flattened: shapes/*; the cached hull data of the pieces
        as shapes/hull_*, :func:`hull_cache_to_arrays`)."""
        pb, vs, vc, fs, fc, verts, faces = [], [], [], [], [], [], []
        nv = nf = 0
        for row, pcs in enumerate(self.pieces):
            if not pcs:
                continue
            for v, f in pcs:
                v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
                f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
                pb.append(row)
                vs.append(nv)
                vc.append(v.shape[0])
                fs.append(nf)
                fc.append(f.shape[0])
                verts.append(v)
                faces.append(f)
                nv += v.shape[0]
                nf += f.shape[0]
        shapes = {
            "piece_body": np.asarray(pb, dtype=np.int64),
            "vertex_start": np.asarray(vs, dtype=np.int64),
            "vertex_count": np.asarray(vc, dtype=np.int64),
            "face_start": np.asarray(fs, dtype=np.int64),
            "face_count": np.asarray(fc, dtype=np.int64),
            "vertices": np.concatenate(verts) if verts else np.zeros((0, 3)),
            "faces": np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64),
        }
        shapes.update(hull_cache_to_arrays(self))
        return {
            "id": self.ids,
            "parent": self.parent,
            "generation": self.generation,
            "radius": self.radius,
            "volume": self.volume,
            "mass": self.mass,
            "inertia": self.inertia,
            "shapes": shapes,
            "next_id": np.int64(self.next_id),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "BodyTable":
        n = np.asarray(d["id"]).size
        pieces = [None] * n
        sh = d.get("shapes", {})
        for k in range(np.asarray(sh.get("piece_body", [])).size):
            row = int(sh["piece_body"][k])
            v = sh["vertices"][sh["vertex_start"][k] : sh["vertex_start"][k] + sh["vertex_count"][k]]
            f = sh["faces"][sh["face_start"][k] : sh["face_start"][k] + sh["face_count"][k]]
            if pieces[row] is None:
                pieces[row] = []
            pieces[row].append((np.array(v), np.array(f)))
        return cls(
            ids=d["id"],
            parent=d["parent"],
            generation=d["generation"],
            radius=d["radius"],
            volume=d["volume"],
            mass=d["mass"],
            inertia=d["inertia"],
            pieces=pieces,
            next_id=int(np.asarray(d["next_id"])),
            hulls=hull_cache_from_arrays(sh, pieces),
        )


#: prefix of the hull cache datasets in a snapshot's ``shapes/`` group (docs/records.md)
def specimen_bodies(specimen, density: float):
    """The :class:`BodyTable` of a :class:`coupling.triaxial.specimen.Specimen`: spheres, or convex grains of
    its ``shapes``."""
    table = BodyTable.spheres(specimen.diameters, density)
    if not specimen.shapes:
        return table
    from geometry.properties import mass_properties

    for i, shape in enumerate(specimen.shapes):
        if shape is None:
            continue
        v, f = shape
        mp = mass_properties((np.asarray(v, np.float64), np.asarray(f, np.int64)))
        table.radius[i] = 0.0
        table.volume[i] = mp.volume
        table.mass[i] = density * mp.volume
        table.inertia[i] = density * mp.inertia
        table.pieces[i] = [(np.asarray(v, np.float64), np.asarray(f, np.int64))]
    return table


HULL_PREFIX = "hull_"


def hull_cache_to_arrays(table: BodyTable) -> dict:
    """The body table's cached hull data as ``shapes/`` arrays: ``hull_piece`` (h,) int64, the
    piece (index in ``shapes/piece_body`` order) each hull belongs to, and the hulls flattened by
    ``nscd.convex.hulls_to_arrays`` (prefix ``hull_``). Only hulls still valid for their piece
    (built from the piece's own vertex array) are written; nothing when no hull is cached
    (a sphere-only run never imports nscd.convex)."""
    piece_index, hulls = [], []
    k = 0
    for row, pcs in enumerate(table.pieces):
        if not pcs:
            continue
        cached = table.hulls[row]
        for j, (v, _f) in enumerate(pcs):
            if cached is not None and j < len(cached) and cached[j] is not None and cached[j][0] is v:
                piece_index.append(k + j)
                hulls.append(cached[j][1])
        k += len(pcs)
    if not hulls:
        return {}
    from nscd.convex import hulls_to_arrays

    return {HULL_PREFIX + "piece": np.asarray(piece_index, dtype=np.int64), **hulls_to_arrays(hulls, HULL_PREFIX)}


def hull_cache_from_arrays(shapes, pieces: list) -> list:
    """Hull cache rows of :class:`BodyTable` (``[(piece vertex array, hull)]`` per row; None
    for a sphere or a row with a piece lacking its hull) from the ``shapes/`` arrays of :func:`hull_cache_to_arrays`;
    ``pieces``: the rows' pieces as rebuilt from the same ``shapes/``. Each hull is paired with
    its piece's own vertex array, so :meth:`BodyTable.piece_hulls` reuses it as it is. Older
    snapshots without ``hull_piece``: all None (computed on demand)."""
    hulls = [None] * len(pieces)
    if HULL_PREFIX + "piece" not in shapes:
        return hulls
    from nscd.convex import hulls_from_arrays

    flat = [(row, v) for row, pcs in enumerate(pieces) if pcs for v, _f in pcs]
    by_piece = dict(
        zip(
            (int(k) for k in np.asarray(shapes[HULL_PREFIX + "piece"]).reshape(-1)),
            hulls_from_arrays(shapes, HULL_PREFIX),
        )
    )
    if any(not 0 <= k < len(flat) for k in by_piece):
        raise ValueError(f"shapes/{HULL_PREFIX}piece names pieces outside the {len(flat)} pieces of the snapshot")
    start = 0
    for row, pcs in enumerate(pieces):
        if not pcs:
            continue
        idx = range(start, start + len(pcs))
        start += len(pcs)
        if all(k in by_piece for k in idx):  # a row is cached whole or not at all
            hulls[row] = [(flat[k][1], by_piece[k]) for k in idx]
    return hulls
