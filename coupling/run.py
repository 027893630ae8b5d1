"""The run loop of a scene: :class:`Simulation` (bodies + NSCD) and :func:`run_scene`.

:class:`Simulation` owns the host-side body table and the NSCD model built from it:

- body table (:class:`BodyTable`): per grain ``id`` (stable, never reused), ``parent``
  (−1 for original grains), ``generation`` (0 for original grains), ``radius`` (sphere, m;
  0 for polyhedral bodies), ``pieces`` (None for a sphere, else a list of convex pieces
  ``(vertices (n, 3) m in the body frame, faces (m, 3))``), ``volume`` (m³), ``mass`` (kg),
  ``inertia`` (3×3, body frame, kg·m²); per convex piece a cache of its NSCD hull data
  (:meth:`BodyTable.piece_hulls`, ``nscd.convex.ConvexHullData``): a model rebuild after a
  breakage computes hull data for the new children only, all of them in one batch
  (:meth:`BodyTable.ensure_hulls`, ``nscd.convex.build_convex_hulls``: ≈ 0.26 ms a piece on
  the CPU, bit for bit the hulls of the per-piece code before it, which took ≈ 4–5 ms);
- six walls, model bodies 0..5 (x−, x+, y−, y+, z−, z+), grains follow in table order;
  the model's ``body_key`` is the grain id (walls −1..−6);
- :meth:`Simulation.replace_body` swaps one grain for several new bodies
  (:class:`NewBody`, new ids, parent/generation set, zero velocity) and rebuilds the model,
  carrying every other body's pose and velocity by id.

:func:`run_scene` runs the triaxial protocol (coupling/triaxial.py) with hooks: objects with
``every_steps`` (int) and ``__call__(run)`` called after every ``every_steps`` steps of shear
with the :class:`TriaxialRun` (optional ``state() -> dict`` of arrays/scalars, saved with each
snapshot, and ``load_state(dict)``, called on resume); a hook reads ``run.sim`` (bodies, contacts), may call
``run.sim.replace_body(...)``, ``run.pause_platen(K)`` (K relaxation steps without platen
motion) and ``run.records.append_event(...)``. A hook that may run long and cannot be
interrupted declares ``may_run_long = True`` (and ``call_name``, e.g. ``"screening"``): a
run with a wall-clock deadline does not start it when it would not fit (:class:`ShearLoop`).

The shear loop itself is :class:`ShearLoop` (step, hooks, series rows, snapshots,
checkpoints, optional deadline, :class:`ShearObserver` callbacks): ``run_scene`` and
benchmarks/paper_case.py both shear with it.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coupling.jsonio import dumps
from geometry.checks import ConfigError

__all__ = ["quiet_warp", "BodyTable", "NewBody", "ContactsView", "HULL_STATS", "piece_hull_data", "pieces_hull_data", "Simulation",
           "TriaxialRun", "ShearLoop", "ShearObserver", "hooks_due", "hooks_due_next", "run_scene", "WALL_NAMES"]

WALL_NAMES = ("x-", "x+", "y-", "y+", "z-", "z+")
NWALLS = 6


def quiet_warp() -> None:
    """No Warp banner or module-load lines on stdout (warp 1.19: ``config.log_level``)."""
    import warp as wp

    level = getattr(wp, "LOG_WARNING", None)
    if level is not None and hasattr(wp.config, "log_level"):
        wp.config.log_level = max(int(wp.config.log_level), int(level))
    else:  # older Warp
        wp.config.quiet = True


@dataclass(kw_only=True)
class NewBody:
    """A body that replaces a broken grain (coupling breakage exchange).

    ``position`` (3,) world centre of mass (m); ``orientation`` (4,) quaternion x, y, z, w
    (body → world); either ``radius`` (sphere, m) or ``pieces`` (list of ``(vertices (n,3) m in
    the body frame about the centre of mass, faces (m,3) int)``); ``volume`` (m³);
    ``inertia_per_density`` (3×3 body frame, m⁵) — mass and inertia are ρ times these.
    ``hulls``: optional NSCD hull data of the pieces (one ``nscd.convex.ConvexHullData`` per
    piece, built from exactly these vertices with ``convex_hull_data``); None: computed at the
    next model build and cached in the body table.
    """

    position: np.ndarray
    volume: float
    inertia_per_density: np.ndarray
    orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    radius: float = 0.0
    pieces: list | None = None
    hulls: list | None = None

    def __post_init__(self):
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        self.orientation = np.asarray(self.orientation, dtype=np.float64).reshape(4)
        self.inertia_per_density = np.asarray(self.inertia_per_density, dtype=np.float64).reshape(3, 3)
        if (self.radius > 0) == (self.pieces is not None and len(self.pieces) > 0):
            raise ConfigError("NewBody needs exactly one of radius > 0 (sphere) or pieces (convex pieces)")
        if not self.volume > 0:
            raise ConfigError(f"NewBody.volume = {self.volume!r} must be > 0 m^3")
        if self.hulls is not None and (self.pieces is None or len(self.hulls) != len(self.pieces)):
            raise ConfigError("NewBody.hulls must have one hull per piece")


#: hull data computations since import (``computed``) and cached hulls reused by model builds
#: (``reused``): tests and benchmarks read it (coupling/run.py BodyTable.piece_hulls)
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

    def __init__(self, *, ids, parent, generation, radius, volume, mass, inertia, pieces=None, next_id=None,
                 hulls=None):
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
            if cached is not None and len(cached) == len(pcs) and all(cv is v for (cv, _h), (v, _f) in zip(cached, pcs)):
                continue
            need.append(row)
            for k, (v, _f) in enumerate(pcs):
                if not (cached is not None and k < len(cached) and cached[k][0] is v):
                    todo.append((row, k, v))
        fresh = dict(zip(((r, k) for r, k, _v in todo), pieces_hull_data([v for _r, _k, v in todo]))) if todo else {}
        for row in need:
            cached = self.hulls[row]
            self.hulls[row] = [(v, fresh[(row, k)]) if (row, k) in fresh else cached[k]
                               for k, (v, _f) in enumerate(self.pieces[row])]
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
        return cls(ids=np.arange(n), parent=np.full(n, -1), generation=np.zeros(n), radius=r, volume=vol,
                   mass=mass, inertia=inertia)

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
            "piece_body": np.asarray(pb, dtype=np.int64), "vertex_start": np.asarray(vs, dtype=np.int64),
            "vertex_count": np.asarray(vc, dtype=np.int64), "face_start": np.asarray(fs, dtype=np.int64),
            "face_count": np.asarray(fc, dtype=np.int64),
            "vertices": np.concatenate(verts) if verts else np.zeros((0, 3)),
            "faces": np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64),
        }
        shapes.update(hull_cache_to_arrays(self))
        return {"id": self.ids, "parent": self.parent, "generation": self.generation, "radius": self.radius,
                "volume": self.volume, "mass": self.mass, "inertia": self.inertia, "shapes": shapes,
                "next_id": np.int64(self.next_id)}

    @classmethod
    def from_dict(cls, d: dict) -> "BodyTable":
        n = np.asarray(d["id"]).size
        pieces = [None] * n
        sh = d.get("shapes", {})
        for k in range(np.asarray(sh.get("piece_body", [])).size):
            row = int(sh["piece_body"][k])
            v = sh["vertices"][sh["vertex_start"][k]: sh["vertex_start"][k] + sh["vertex_count"][k]]
            f = sh["faces"][sh["face_start"][k]: sh["face_start"][k] + sh["face_count"][k]]
            if pieces[row] is None:
                pieces[row] = []
            pieces[row].append((np.array(v), np.array(f)))
        return cls(ids=d["id"], parent=d["parent"], generation=d["generation"], radius=d["radius"],
                   volume=d["volume"], mass=d["mass"], inertia=d["inertia"], pieces=pieces,
                   next_id=int(np.asarray(d["next_id"])), hulls=hull_cache_from_arrays(sh, pieces))


#: prefix of the hull cache datasets in a snapshot's ``shapes/`` group (docs/records.md)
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
    by_piece = dict(zip((int(k) for k in np.asarray(shapes[HULL_PREFIX + "piece"]).reshape(-1)),
                        hulls_from_arrays(shapes, HULL_PREFIX)))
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


class ContactsView(dict):
    """The contacts of one NSCD step as a dict of numpy arrays (``count`` and the fields of
    ``nscd.contacts.Contacts.numpy()``), each field copied from the device on first access and
    only its valid rows. ``owner``/``generation``: the Simulation and its step counter at
    creation; reading a not yet copied field after the owner stepped or rebuilt raises."""

    FIELDS = ("shape_a", "shape_b", "body_a", "body_b", "point", "normal", "gap", "feature", "impulse", "force")

    def __init__(self, contacts, *, owner=None, generation=None):
        super().__init__()
        self._contacts = contacts
        self._owner = owner
        self._generation = generation
        dict.__setitem__(self, "count", contacts.contact_count())

    def __missing__(self, key):
        if key not in self.FIELDS:
            raise KeyError(key)
        if self._owner is not None and self._owner._contacts_gen != self._generation:
            raise RuntimeError(f"contacts view of an earlier step: field {key!r} was not read before the next step")
        n = int(dict.__getitem__(self, "count"))
        value = getattr(self._contacts, key)[:n].numpy().copy()
        dict.__setitem__(self, key, value)
        return value

    def get(self, key, default=None):
        return self[key] if key in self else default

    def __contains__(self, key):
        return key == "count" or key in self.FIELDS

    def keys(self):
        return ["count", *self.FIELDS]

    def __iter__(self):
        return iter(self.keys())

    def __len__(self):
        return 1 + len(self.FIELDS)

    def items(self):
        return [(k, self[k]) for k in self.keys()]

    def values(self):
        return [self[k] for k in self.keys()]

    def copy(self) -> dict:
        """A plain dict with every field (all copied from the device)."""
        return dict(self.items())


def _make_solver(model, cfg, contact_capacity: int):
    """The NSCD PGS solver with the scene's [nscd] settings."""
    from nscd.solver import SolverOptions, SolverPGS

    opts = SolverOptions(iterations_max=int(cfg.iterations), tolerance=float(cfg.tolerance), omega=float(cfg.sor),
                         method=str(cfg.method))
    return SolverPGS(model, options=opts, contact_capacity=int(contact_capacity))


def _warm_start_names(solver) -> list[str]:
    """Persistent warm-start arrays of the PGS solver: its ``prev_*`` arrays (impulses of the
    last step and their flags) and the hash table mapping (shape pair, feature) to them."""
    import warp as wp

    return sorted(k for k, v in vars(solver).items()
                  if isinstance(v, wp.array) and (k.startswith("prev_") or k in ("table_key", "table_index")))


class Simulation:
    """Grains and six walls in NSCD, stepped one ``dt`` at a time (module docstring).

    Walls: ``force_controlled[w]`` walls are finite-mass bodies moving along their axis under
    an inward load ``F_w`` (:meth:`set_wall_loads`), their speed clamped to
    ``wall_speed_limit``; the other walls are kinematic with inward speed set by
    :meth:`set_wall_velocities` (the platen). :attr:`reaction` holds the outward normal force
    on each wall from the last step's contacts (N).
    """

    def __init__(self, *, scene, bodies: BodyTable, positions, orientations, velocities, angular_velocities,
                 wall_position, wall_velocity, force_controlled, grain_friction: float, wall_friction: float,
                 wall_speed_limit: float, wall_axes=None, symmetric_pairs=(False, False, False), device=None):
        import warp as wp

        quiet_warp()
        wp.init()
        self.scene = scene
        self.device = wp.get_device(device or scene.nscd.device)
        self.dt = float(scene.nscd.dt)
        self.bodies = bodies
        self.grain_friction = float(grain_friction)
        self.wall_friction = float(wall_friction)
        self.wall_speed_limit = float(wall_speed_limit)
        self.force_controlled = np.asarray(force_controlled, dtype=np.int32).reshape(NWALLS)
        self.density = scene.material.scaled_density
        self.gravity = np.array([0.0, 0.0, -9.81]) if scene.has("gravity") else np.zeros(3)
        self.step_index = 0
        self.time = 0.0
        self._wall_loads = np.zeros(NWALLS)
        self._wall_speeds = np.zeros(NWALLS)
        self.reaction = np.zeros(NWALLS)
        self.wall_mass = None
        axes = np.eye(3) if wall_axes is None else np.asarray(wall_axes, dtype=np.float64).reshape(3, 3)
        self.wall_axes = axes / np.linalg.norm(axes, axis=1)[:, None]
        self.symmetric_pairs = np.asarray(symmetric_pairs, dtype=np.int32).reshape(3)
        self._build(np.asarray(positions, dtype=np.float64), np.asarray(orientations, dtype=np.float64),
                    np.asarray(velocities, dtype=np.float64), np.asarray(angular_velocities, dtype=np.float64),
                    np.asarray(wall_position, dtype=np.float64), np.asarray(wall_velocity, dtype=np.float64))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_specimen(cls, scene, specimen, *, device=None, grain_friction=None, platen_kinematic=True,
                      wall_speed_limit=None, wall_axes=None, symmetric_pairs=(False, False, False)):
        from coupling.specimen import specimen_bodies

        n = specimen.count
        bodies = specimen_bodies(specimen, scene.material.scaled_density)
        quat = specimen.orientations if specimen.orientations is not None else np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        fc = np.array([1, 1, 1, 1, 0, 0 if platen_kinematic else 1], dtype=np.int32)
        if not scene.has("servo_walls") and platen_kinematic:
            fc[:4] = 0
        return cls(scene=scene, bodies=bodies, positions=specimen.positions, orientations=quat,
                   velocities=np.zeros((n, 3)), angular_velocities=np.zeros((n, 3)),
                   wall_position=specimen.wall_position, wall_velocity=np.zeros(NWALLS), force_controlled=fc,
                   grain_friction=scene.grain_friction if grain_friction is None else grain_friction,
                   wall_friction=scene.wall_friction,
                   wall_speed_limit=scene.triaxial.wall_speed_limit if wall_speed_limit is None else wall_speed_limit,
                   wall_axes=wall_axes, symmetric_pairs=symmetric_pairs, device=device)

    def _box(self, wall_position) -> tuple[np.ndarray, np.ndarray, float]:
        """(gaps (3,), face areas (3,), volume) of the parallelepiped bounded by the walls:
        V = d1 d2 d3 / |det(e1, e2, e3)|, A_k = V / d_k (orthogonal box: A_x = L_y L_z)."""
        w = np.asarray(wall_position, dtype=np.float64)
        d = np.array([w[1] - w[0], w[3] - w[2], w[5] - w[4]])
        cache = getattr(self, "_axes_det", None)
        if cache is None or cache[0] is not self.wall_axes:  # the axes are fixed: one det per Simulation
            cache = self._axes_det = (self.wall_axes, abs(float(np.linalg.det(self.wall_axes))))
        V = float(np.prod(d) / cache[1])
        return d, V / d, V

    def wall_normal(self, w: int) -> np.ndarray:
        """Inward unit normal of wall ``w``."""
        return self.wall_axes[w // 2] * (1.0 if w % 2 == 0 else -1.0)

    def _wall_masses(self, wall_position) -> np.ndarray:
        areas = self._box(wall_position)[1]
        t = self.scene.triaxial
        return np.repeat(t.wall_density * t.wall_thickness * areas, 2)

    def _build(self, pos, quat, vel, avel, wall_position, wall_velocity):
        import warp as wp

        from nscd.collision import CollisionPipeline
        from nscd.contacts import Contacts
        from nscd.model import BODY_FORCE_CONTROLLED, BODY_KINEMATIC, MATERIAL_GRAIN, ModelBuilder
        from nscd.state import State

        from coupling import triaxial_kernels as TK

        mu, muw = self.grain_friction, self.wall_friction
        b = ModelBuilder(gravity=self.gravity, friction=np.array([[mu, muw], [muw, 0.0]]))
        mid = np.array([0.5 * (wall_position[0] + wall_position[1]), 0.5 * (wall_position[2] + wall_position[3]),
                        0.5 * (wall_position[4] + wall_position[5])])
        centre = np.linalg.solve(self.wall_axes, mid)  # e_k · centre = mid_k
        # wall masses are fixed at the first build (areas of the initial box) and kept across rebuilds
        if getattr(self, "wall_mass", None) is None:
            self.wall_mass = self._wall_masses(wall_position)
        masses = self.wall_mass
        for w in range(NWALLS):
            e = self.wall_axes[w // 2]
            normal = self.wall_normal(w)
            point = centre + (wall_position[w] - e @ centre) * e
            vel_w = normal * wall_velocity[w]
            if self.force_controlled[w]:
                # the solver masks translation per component; an oblique wall gets the components of
                # its axis, and wall_limit_kernel projects its velocity back onto the axis each step
                # (frictionless contacts and a normal load give it no tangential push anyway)
                mask = (np.abs(e) > 1e-12).astype(np.float64)
                b.add_wall(point=point, normal=normal, flags=BODY_FORCE_CONTROLLED, mass=float(masses[w]),
                           dof_mask=mask, velocity=vel_w, key=-(w + 1))
            else:
                b.add_wall(point=point, normal=normal, flags=BODY_KINEMATIC, velocity=vel_w, key=-(w + 1))
        t = self.bodies
        sph = t.is_sphere
        n = len(t)
        if n:
            ids = b.add_bodies(positions=pos, masses=t.mass, inertias=t.inertia, orientations=quat, velocities=vel,
                               angular_velocities=avel, keys=t.ids)
            if sph.any():
                b.add_shapes_sphere(bodies=ids[sph], radii=t.radius[sph], material=MATERIAL_GRAIN)
            # convex pieces in table order (one batch); hull data from the body table's cache
            shape_body, hulls = [], []
            rows = np.nonzero(~sph)[0]
            computed = t.ensure_hulls(rows.tolist())  # the new pieces' hull data in one batch
            for row in rows.tolist():
                hs = [h for _v, h in t.hulls[row]] if t.pieces[row] else []
                hulls.extend(hs)
                shape_body.extend([int(ids[row])] * len(hs))
            HULL_STATS["reused"] += len(hulls) - computed
            if hulls:
                b.add_shapes_convex(bodies=np.asarray(shape_body, dtype=np.int64), hulls=hulls,
                                    material=MATERIAL_GRAIN)
        self.model = b.finalize(self.device)
        self.state_in = State.from_model(self.model)
        self.state_out = State.from_model(self.model)
        cap = max(self.scene.nscd.contact_capacity_per_body * (n + NWALLS), 64)
        self.pipeline = CollisionPipeline(self.model, contact_capacity=cap * (4 if self.model.has_convex else 1),
                                          pair_capacity=cap)
        self.contacts = self.pipeline.contacts()
        self.solver = _make_solver(self.model, self.scene.nscd, self.contacts.capacity)
        dev = self.device
        self._fc = wp.array(self.force_controlled, dtype=wp.int32, device=dev)
        self._sym = wp.array(self.symmetric_pairs, dtype=wp.int32, device=dev)
        self._axes = wp.array(np.repeat(self.wall_axes, 2, axis=0).astype(np.float32), dtype=wp.vec3, device=dev)
        # per-step wall exchange: one host→device copy in (loads, speeds), one device→host copy out
        # (reactions, positions, velocities); rows of two small 2-D arrays
        self._wall_in = wp.zeros((2, NWALLS), dtype=wp.float32, device=dev)
        self._wall_out = wp.zeros((3, NWALLS), dtype=wp.float32, device=dev)
        self._load, self._speed = self._wall_in[0], self._wall_in[1]
        self._react, self._wpos, self._wvel = self._wall_out[0], self._wall_out[1], self._wall_out[2]
        self._wall_plans = {}  # recorded wall launches per (state_in, state_out, speed limit)
        self._TK = TK
        self._wall_pos_np = np.asarray(wall_position, dtype=np.float64).copy()
        self._wall_vel_np = np.asarray(wall_velocity, dtype=np.float64).copy()
        self._contacts_np = None
        self._contacts_gen = getattr(self, "_contacts_gen", 0) + 1

    # ------------------------------------------------------------------ walls
    def set_wall_loads(self, inward_force) -> None:
        """Inward load (N) on each force-controlled wall for the next step."""
        self._wall_loads[:] = inward_force

    def set_wall_velocities(self, inward_speed) -> None:
        """Inward speed (m/s) of each kinematic wall for the next step (platen: index 5)."""
        self._wall_speeds[:] = inward_speed

    def wall_positions(self) -> np.ndarray:
        """Plane coordinates of the six walls (m), order x−, x+, y−, y+, z−, z+."""
        return self._wall_pos_np.copy()

    def gaps(self) -> np.ndarray:
        """(L_x, L_y, L_z) inner distances between opposite walls (m)."""
        return self._box(self._wall_pos_np)[0]

    def wall_areas(self) -> np.ndarray:
        """Areas (m²) of the x, y, z wall faces of the box."""
        return self._box(self._wall_pos_np)[1]

    def box_volume(self) -> float:
        return self._box(self._wall_pos_np)[2]

    # ------------------------------------------------------------------ stepping
    #: steps between reads of the (sticky) contact/pair overflow flags; they are also read before
    #: any host view of the contacts, a snapshot and a body exchange
    overflow_check_steps = 10
    #: collide with the step's dt (swept speculative margin h(|v| + |ω| r): no tunnelling of
    #: fast or thin bodies); False: the static margin only; None (default): swept once the
    #: model holds convex bodies (fragments), static for spheres only, so sphere-only runs (the
    #: NC runs, specimens, a crushable run up to its first breakage) keep their trajectories
    #: (docs/coupling.md, "Known limits": the swept margin reshuffles chaotic sphere runs)
    swept_margin = None

    def _wall_plan(self, s_in, s_out):
        """Recorded launches (wall loads before the collision; speed limit, symmetry and reactions
        after the solve) for one ping-pong direction and the current wall speed limit."""
        import warp as wp

        key = (id(s_in), id(s_out), float(self.wall_speed_limit))
        entry = self._wall_plans.get(key)
        if entry is not None:
            return entry[2], entry[3]
        TK = self._TK
        dev = self.device

        def rec(kernel, dim, inputs, outputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, record_cmd=True).launch

        pre = [rec(TK.wall_load_kernel, NWALLS, [self._fc, self._axes, self._load, self._speed],
                   [s_in.body_f, s_in.body_v])]
        post = []
        if self.symmetric_pairs.any():
            post.append(rec(TK.wall_pair_symmetry_kernel, 3, [self._sym, self._axes], [s_out.body_v]))
        post.append(rec(TK.wall_limit_kernel, NWALLS, [self._fc, self._axes, float(self.wall_speed_limit), s_out.body_q],
                        [s_out.body_v, s_out.body_w, self._wpos, self._wvel]))
        post.append(self._react.zero_)
        c = self.contacts
        post.append(rec(TK.wall_reaction_kernel, c.capacity,
                        [self._axes, c.count, c.capacity, c.body_a, c.body_b, c.force], [self._react]))
        if len(self._wall_plans) > 8:
            self._wall_plans.clear()
        self._wall_plans[key] = (s_in, s_out, pre, post)  # keeps the states alive: ids stay unique
        return pre, post

    def check_overflow(self) -> None:
        """Raise ``ContactOverflowError`` / ``PairOverflowError`` if a buffer overflowed since the
        last build (sticky flags; one host read each)."""
        self.pipeline.check_overflow(self.contacts)

    def step(self) -> None:
        """One NSCD step: wall loads → collision (swept margin over ``dt``, :attr:`swept_margin`)
        → PGS → wall speed limit → wall reactions. Host traffic per step: the wall loads/speeds in, the wall
        reactions/positions/velocities out (12 and 18 floats); the overflow flags every
        :attr:`overflow_check_steps` steps."""
        s_in, s_out = self.state_in, self.state_out
        pre, post = self._wall_plan(s_in, s_out)
        wall_in = np.stack([self._wall_loads, self._wall_speeds]).astype(np.float32)
        if self.device.is_cpu:
            self._wall_in.numpy()[...] = wall_in  # a view of the host array: no copy
        else:
            self._wall_in.assign(wall_in)
        for op in pre:
            op()
        check = (self.step_index + 1) % int(self.overflow_check_steps) == 0
        swept = self.model.has_convex if self.swept_margin is None else bool(self.swept_margin)
        self.pipeline.collide(s_in, self.contacts, dt=self.dt if swept else None, check=check)
        self.solver.step(s_in, s_out, self.contacts, self.dt)
        for op in post:
            op()
        self.state_in, self.state_out = s_out, s_in
        out = self._wall_out.numpy().astype(np.float64)
        self.reaction = out[0]
        self._wall_pos_np = out[1]
        self._wall_vel_np = out[2]
        self._contacts_np = None
        self._contacts_gen += 1
        self.step_index += 1
        self.time += self.dt

    # ------------------------------------------------------------------ host views
    @property
    def state(self):
        """The current state (after the last step)."""
        return self.state_in

    def grain_poses(self, rows=None) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n,3) m, quaternions (n,4)) of the grains, float64 copies; ``rows``
        (body-table rows): only those grains (a device gather: the rest is not copied)."""
        q = self._grain_rows(self.state_in.body_q, rows)
        return q[:, :3].copy(), q[:, 3:].copy()

    def grain_velocities(self, rows=None) -> tuple[np.ndarray, np.ndarray]:
        return (self._grain_rows(self.state_in.body_v, rows), self._grain_rows(self.state_in.body_w, rows))

    def _grain_rows(self, arr, rows) -> np.ndarray:
        import warp as wp

        if rows is None:
            return arr.numpy()[NWALLS:].astype(np.float64)
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size == 0:
            return arr[:0].numpy().astype(np.float64)
        if rows.min() < 0 or rows.max() >= len(self.bodies):
            raise IndexError(f"grain rows must be in [0, {len(self.bodies) - 1}]")
        idx = wp.array((rows + NWALLS).astype(np.int32), dtype=wp.int32, device=self.device)
        return arr[idx].numpy().astype(np.float64)

    def contacts_numpy(self) -> dict:
        """The last step's contacts (the fields of nscd.contacts.Contacts.numpy(); forces on body
        b, N). Each field is copied from the device on first access, valid contacts only; the
        view belongs to the step it was taken at (a field read after the next step raises)."""
        if self._contacts_np is None:
            self.check_overflow()
            self._contacts_np = ContactsView(self.contacts, owner=self, generation=self._contacts_gen)
        return self._contacts_np

    def gather_contacts(self, name: str, index) -> np.ndarray:
        """Field ``name`` of the last step's contacts ``index`` (host copy of those rows only)."""
        import warp as wp

        index = np.asarray(index, dtype=np.int64).reshape(-1)
        arr = getattr(self.contacts, name)
        if index.size == 0:
            return arr[:0].numpy().copy()
        n = self.contacts.contact_count()
        if index.min() < 0 or index.max() >= n:
            raise IndexError(f"contact index must be in [0, {n - 1}]")
        return arr[wp.array(index.astype(np.int32), dtype=wp.int32, device=self.device)].numpy().copy()

    def solid_volume(self) -> float:
        return float(self.bodies.volume.sum())

    # ------------------------------------------------------------------ body exchange
    def replace_body(self, body_id: int, children: list) -> list[int]:
        """Replace grain ``body_id`` by ``children`` (list of :class:`NewBody`) and rebuild the
        model; returns the new ids. Other bodies keep their poses and velocities; children start
        at rest (no inherited kinetic energy)."""
        return self.replace_bodies({body_id: children})[body_id]

    def replace_bodies(self, replacements: dict) -> dict:
        """Several replacements at once (one model rebuild): ``{body_id: [NewBody, ...]}``.
        Convex pieces of the bodies kept reuse their cached hull data (BodyTable.piece_hulls);
        the new pieces' hull data is computed in one batch (BodyTable.ensure_hulls). The new
        model's solver starts without warm-start impulses (docs/nscd.md: not carried across a
        rebuild)."""
        self.check_overflow()
        t = self.bodies
        pos, quat = self.grain_poses()
        vel, avel = self.grain_velocities()
        keep = np.ones(len(t), dtype=bool)
        new_ids = {}
        add = dict(ids=[], parent=[], generation=[], radius=[], volume=[], mass=[], inertia=[], pieces=[],
                   hulls=[], pos=[], quat=[])
        index = {}  # id -> row, built once (t.row_of scans the whole table per call)
        if replacements:
            index = dict(zip(t.ids.tolist(), range(len(t))))
        for bid, children in replacements.items():
            row = index.get(bid) if isinstance(bid, (int, np.integer)) else None
            if row is None:
                row = t.row_of(bid)  # any other key type, or the KeyError of a missing id
            keep[row] = False
            new_ids[bid] = []
            for c in children:
                if not isinstance(c, NewBody):
                    raise TypeError("replace_body children must be coupling.run.NewBody")
                nid = t.next_id
                t.next_id += 1
                new_ids[bid].append(nid)
                add["ids"].append(nid)
                add["parent"].append(bid)
                add["generation"].append(t.generation[row] + 1)
                add["radius"].append(c.radius)
                add["volume"].append(c.volume)
                add["mass"].append(self.density * c.volume)
                add["inertia"].append(self.density * c.inertia_per_density)
                pcs = None if c.radius > 0 else list(c.pieces)
                add["pieces"].append(pcs)
                add["hulls"].append(None if c.hulls is None or pcs is None
                                    else [(v, h) for (v, _f), h in zip(pcs, c.hulls)])
                add["pos"].append(c.position)
                add["quat"].append(c.orientation)
        m = len(add["ids"])
        self.bodies = BodyTable(
            ids=np.r_[t.ids[keep], np.asarray(add["ids"], dtype=np.int64)],
            parent=np.r_[t.parent[keep], np.asarray(add["parent"], dtype=np.int64)],
            generation=np.r_[t.generation[keep], np.asarray(add["generation"], dtype=np.int64)],
            radius=np.r_[t.radius[keep], np.asarray(add["radius"], dtype=np.float64)],
            volume=np.r_[t.volume[keep], np.asarray(add["volume"], dtype=np.float64)],
            mass=np.r_[t.mass[keep], np.asarray(add["mass"], dtype=np.float64)],
            inertia=np.concatenate([t.inertia[keep], np.asarray(add["inertia"]).reshape(m, 3, 3)]),
            pieces=[p for p, k in zip(t.pieces, keep) if k] + add["pieces"], next_id=t.next_id,
            hulls=[h for h, k in zip(t.hulls, keep) if k] + add["hulls"])
        newpos = np.concatenate([pos[keep], np.asarray(add["pos"]).reshape(m, 3)])
        newquat = np.concatenate([quat[keep], np.asarray(add["quat"]).reshape(m, 4)])
        newvel = np.concatenate([vel[keep], np.zeros((m, 3))])
        newavel = np.concatenate([avel[keep], np.zeros((m, 3))])
        wv = self.state_in.body_v.numpy()[:NWALLS].astype(np.float64)
        wall_vel = np.array([wv[w] @ self.wall_normal(w) for w in range(NWALLS)])
        self._build(newpos, newquat, newvel, newavel, self._wall_pos_np.copy(), wall_vel)
        return new_ids

    # ------------------------------------------------------------------ snapshot / restart
    def snapshot(self) -> dict:
        """Exact state (float32 device values) for records and restart."""
        self.check_overflow()
        q = self.state_in.body_q.numpy()
        v = self.state_in.body_v.numpy()
        w = self.state_in.body_w.numpy()
        bt = self.bodies.to_dict()
        shapes = bt.pop("shapes")
        d = {
            "bodies": dict(bt, position=q[NWALLS:, :3], orientation=q[NWALLS:, 3:],
                           velocity=v[NWALLS:], angular_velocity=w[NWALLS:]),
            "shapes": shapes,
            "walls": {"axes": self.wall_axes.copy(), "position": self._wall_pos_np.copy(), "velocity": self._wall_vel_np.copy(),
                      "body_q": q[:NWALLS], "body_v": v[:NWALLS], "force_controlled": self.force_controlled.copy(), "mass": self.wall_mass.copy(),
                      "load": self._wall_loads.copy(), "speed": self._wall_speeds.copy()},
            "solver": self._solver_state(),
            "clock": {"step": np.int64(self.step_index), "time": np.float64(self.time)},
        }
        return d

    def _solver_state(self) -> dict:
        """The PGS warm-start cache (previous impulses keyed by shape pair and feature)."""
        return {k: getattr(self.solver, k).numpy().copy() for k in _warm_start_names(self.solver)}

    def restore(self, snap: dict) -> None:
        """Load a :meth:`snapshot` (same scene): bodies, exact poses, velocities, walls, warm start."""
        import warp as wp

        bd = snap["bodies"]
        self.bodies = BodyTable.from_dict(dict(bd, shapes=snap.get("shapes", {})))
        wl = snap["walls"]
        self.force_controlled = np.asarray(wl["force_controlled"], dtype=np.int32)
        self.wall_mass = np.asarray(wl["mass"], dtype=np.float64)
        self._build(np.asarray(bd["position"], np.float64), np.asarray(bd["orientation"], np.float64),
                    np.asarray(bd["velocity"], np.float64), np.asarray(bd["angular_velocity"], np.float64),
                    np.asarray(wl["position"], np.float64), np.asarray(wl["velocity"], np.float64))
        q = np.concatenate([np.asarray(wl["body_q"], np.float32),
                            np.concatenate([bd["position"], bd["orientation"]], axis=1).astype(np.float32)])
        v = np.concatenate([np.asarray(wl["body_v"], np.float32), np.asarray(bd["velocity"], np.float32)])
        w = np.concatenate([np.zeros((NWALLS, 3), np.float32), np.asarray(bd["angular_velocity"], np.float32)])
        for st in (self.state_in, self.state_out):
            st.body_q.assign(wp.array(q, dtype=wp.transform, device=self.device))
            st.body_v.assign(wp.array(v, dtype=wp.vec3, device=self.device))
            st.body_w.assign(wp.array(w, dtype=wp.vec3, device=self.device))
        self._wall_pos_np = np.asarray(wl["position"], np.float64).copy()
        self._wall_vel_np = np.asarray(wl["velocity"], np.float64).copy()
        self._wall_loads = np.asarray(wl["load"], np.float64).copy()
        self._wall_speeds = np.asarray(wl["speed"], np.float64).copy()
        for k in _warm_start_names(self.solver):
            if k in snap.get("solver", {}):
                arr = getattr(self.solver, k)
                arr.assign(wp.array(np.asarray(snap["solver"][k]), dtype=arr.dtype, device=self.device))
        self.step_index = int(np.asarray(snap["clock"]["step"]))
        self.time = float(np.asarray(snap["clock"]["time"]))


# ====================================================================== the run


def _due_at(hooks, shear_steps: int) -> list:
    return [h for h in hooks if shear_steps % int(h.every_steps) == 0]


def hooks_due(hooks, protocol, shear_steps_before: int) -> list:
    """The hooks to call after this step. Hooks count steps of shear
    (``protocol.shear_steps``): relaxation steps with the platen held (``run.pause_platen``)
    do not advance them, so screening every 600 steps with 600 relaxation steps after each
    breakage analysis (paper) still shears 600 steps between two screenings. (Counting every
    step held the platen for good once each screening broke a grain.)"""
    if protocol.shear_steps == shear_steps_before:
        return []
    return _due_at(hooks, protocol.shear_steps)


def hooks_due_next(hooks, protocol) -> list:
    """The hooks :func:`hooks_due` will give after the next step (asked before it: the
    :class:`ShearLoop` deadline guard)."""
    if not protocol.shears_next_step():
        return []
    return _due_at(hooks, protocol.shear_steps + 1)


class TriaxialRun:
    """What a hook sees: ``sim`` (:class:`Simulation`), ``protocol``
    (coupling.triaxial.ShearProtocol), ``records`` (:class:`coupling.records.RecordsWriter`),
    ``scene``, ``hooks`` (their states go with each snapshot), ``strain`` (ε1), ``step``,
    ``deadline`` (the running :class:`ShearLoop`'s wall-clock deadline, a
    ``time.perf_counter()`` value, or None) and :meth:`pause_platen`."""

    def __init__(self, *, scene, sim, protocol, records, hooks=()):
        self.scene = scene
        self.sim = sim
        self.protocol = protocol
        self.records = records
        self.hooks = list(hooks)
        self.deadline = None

    @property
    def strain(self) -> float:
        return self.protocol.axial_strain()

    @property
    def step(self) -> int:
        return self.sim.step_index

    def pause_platen(self, steps: int) -> None:
        """Hold the platen still for ``steps`` relaxation steps (lateral servo stays on)."""
        self.protocol.pause(int(steps))


class ShearObserver:
    """Callbacks of a :class:`ShearLoop` (timing, progress displays); every method is a no-op
    here: subclass and override what you need. They run in the loop's thread, every step."""

    def stepped(self, loop: "ShearLoop", step_s: float) -> None:
        """After the NSCD step of each loop step, before its hooks; ``step_s``: wall time of
        ``protocol.before_step(); sim.step(); protocol.after_step()``."""

    def hook_started(self, loop: "ShearLoop", hook) -> None:
        """Right before ``hook(run)``."""

    def hook_done(self, loop: "ShearLoop", hook, info, wall_s: float) -> None:
        """After ``hook(run)`` returned ``info`` (whatever the hook returns) in ``wall_s`` s."""

    def step_done(self, loop: "ShearLoop") -> None:
        """At the end of each loop step: after its hooks, series row, snapshot and checkpoint."""


#: :attr:`ShearLoop.stopped` when the loop ended at its deadline (benchmarks/paper_case.py: wall-time budget)
STOP_DEADLINE = "budget"


class ShearLoop:
    """The shear run loop: :func:`run_scene` and benchmarks/paper_case.py run their shear with it.

    Each step: ``protocol.before_step(); sim.step(); protocol.after_step()``, then the hooks
    due (:func:`hooks_due`), a series row every ``output.interval_steps`` steps (a snapshot
    every ``output.snapshot_steps``), ``checkpoint.maybe_save`` and ``progress.show``.

    Options (keyword-only):

    - ``hooks``: the hooks to call (default ``run.hooks``);
    - ``checkpoint``: a :class:`coupling.checkpoint.RunCheckpoint` (or None);
    - ``progress``: an object with ``show(strain=, row=)``, called with each series row;
    - ``max_steps``: stop after this many loop steps (``stopped`` = ``"max_steps"``);
    - ``deadline``: a ``time.perf_counter()`` value; no step starts after it (``stopped`` =
      :data:`STOP_DEADLINE`). Before a step after which a hook that declares
      ``may_run_long = True`` (the breakage hook: a PD batch cannot be interrupted) is due,
      the loop stops when the time left is below ``pd_guard`` × the wall time of that hook's
      last call that did PD work (its return value has ``candidates`` > 0), or below
      ``first_pd_estimate`` s before such a call: ``stopped`` = ``"before the <call_name> at
      step N (...)"`` (``call_name``: the hook's, default its class name). Every stop comes
      between two steps, after all hooks of the last one: the state is one a resumed run can
      go on from;
    - ``observer``: a :class:`ShearObserver`.

    Counters: ``steps`` (loop steps), ``held_steps`` (of them with the platen held),
    ``step_s`` (wall time of the steps proper), ``records_s`` (series rows: measure and
    append), ``wall_s`` (the whole :meth:`shear`), ``stopped``. They stay valid when a step or
    a hook raises (the exception goes on to the caller).
    """

    def __init__(self, run: TriaxialRun, *, hooks=None, checkpoint=None, progress=None, max_steps: int | None = None,
                 deadline: float | None = None, pd_guard: float = 1.5, first_pd_estimate: float = 0.0,
                 observer: ShearObserver | None = None):
        self.run = run
        self.hooks = list(run.hooks if hooks is None else hooks)
        self.checkpoint = checkpoint
        self.progress = progress
        self.max_steps = max_steps
        self.deadline = deadline
        self.pd_guard = float(pd_guard)
        self.first_pd_estimate = float(first_pd_estimate)
        self.observer = observer or ShearObserver()
        self.steps = 0
        self.step_s = 0.0
        self.records_s = 0.0
        self.wall_s = 0.0
        self.stopped: str | None = None
        self.long_call_s: dict[int, float] = {}  # id(hook) -> wall time of its last call with PD work
        self._shear0 = run.protocol.shear_steps

    @property
    def held_steps(self) -> int:
        """Loop steps with the platen held (relaxation after a breakage, ``run.pause_platen``)."""
        return self.steps - (self.run.protocol.shear_steps - self._shear0)

    @property
    def stopped_early(self) -> bool:
        """Stopped by the deadline or its guard (not at the target strain nor by ``max_steps``)."""
        return self.stopped is not None and self.stopped not in ("target_strain", "max_steps")

    def _stop_before_step(self) -> str | None:
        """The deadline's reason to stop before the next step, or None."""
        if self.deadline is None:
            return None
        left = self.deadline - time.perf_counter()
        if left <= 0:
            return STOP_DEADLINE
        for h in hooks_due_next(self.hooks, self.run.protocol):
            if not getattr(h, "may_run_long", False):
                continue
            last = self.long_call_s.get(id(h))
            need = self.pd_guard * last if last is not None else self.first_pd_estimate
            if left < need:
                name = getattr(h, "call_name", type(h).__name__)
                basis = (f"last PD {name} took {last:.1f} s" if last is not None
                         else f"first PD batch estimated at {self.first_pd_estimate:.0f} s")
                return f"before the {name} at step {self.run.sim.step_index + 1} ({basis}, {left:.1f} s left)"
        return None

    def _call(self, hook) -> None:
        self.observer.hook_started(self, hook)
        t0 = time.perf_counter()
        info = hook(self.run)
        wall = time.perf_counter() - t0
        if getattr(hook, "may_run_long", False) and isinstance(info, dict) and info.get("candidates", 0):
            self.long_call_s[id(hook)] = wall
        self.observer.hook_done(self, hook, info, wall)

    def shear(self) -> str:
        """Shear until the target strain, ``max_steps`` or the deadline; returns :attr:`stopped`
        (``"target_strain"``, ``"max_steps"``, :data:`STOP_DEADLINE` or ``"before the ..."``)."""
        run = self.run
        sim, protocol, records = run.sim, run.protocol, run.records
        out = run.scene.output
        obs = self.observer
        run.deadline = self.deadline
        t_start = time.perf_counter()
        self.stopped = None
        try:
            while not protocol.finished():
                reason = self._stop_before_step()
                if reason is not None:
                    self.stopped = reason
                    return reason
                sheared = protocol.shear_steps
                t0 = time.perf_counter()
                protocol.before_step()
                sim.step()
                protocol.after_step()
                dt = time.perf_counter() - t0
                self.step_s += dt
                self.steps += 1
                obs.stepped(self, dt)
                for h in hooks_due(self.hooks, protocol, sheared):
                    self._call(h)
                if sim.step_index % out.interval_steps == 0:
                    t0 = time.perf_counter()
                    row = protocol.measure()
                    records.append_series(row)
                    self.records_s += time.perf_counter() - t0
                    if self.progress is not None:
                        self.progress.show(strain=row["eps1"], row=row)
                    if sim.step_index % out.snapshot_steps == 0:
                        _write_snapshot(run)
                if self.checkpoint is not None:
                    self.checkpoint.maybe_save(run, self.hooks)  # when due, at an output-interval boundary
                obs.step_done(self)
                if self.max_steps is not None and self.steps >= self.max_steps:
                    self.stopped = "max_steps"
                    return self.stopped
            self.stopped = "target_strain"
            return self.stopped
        finally:
            self.wall_s += time.perf_counter() - t_start

    def finish(self) -> None:
        """The end of the records after :meth:`shear`. After a stop before the target strain
        (deadline or ``max_steps``) with a checkpoint: only the checkpoint (it holds the running sums of the unfinished output
        interval, ShearProtocol.state), so the records end at the last full interval and a
        resumed run writes exactly the uninterrupted run's rows and snapshots. Otherwise a
        last series row unless the run ended on an output-interval boundary (or has no row
        yet) and a snapshot unless one was written at this step."""
        run = self.run
        sim, out = run.sim, run.scene.output
        if self.stopped != "target_strain" and self.checkpoint is not None and self.checkpoint.enabled:
            self.checkpoint.save(run, self.hooks)
            return
        if sim.step_index % out.interval_steps != 0 or run.records.series_rows() == 0:
            run.records.append_series(run.protocol.measure())
        if sim.step_index % out.snapshot_steps != 0:
            _write_snapshot(run)


class _Progress:
    """The shear's progress line (:class:`coupling.progress.ProgressLine`: in place on a
    terminal, a log line every 30 s in a log file)."""

    def __init__(self, *, enabled: bool, target: float, every: float):
        from coupling.progress import ProgressLine

        self.enabled = enabled
        self.target = target
        self.line = ProgressLine("shear", enabled=enabled, every=every)
        self.t0 = time.perf_counter()
        self.strain0 = None

    def show(self, *, strain, row, force=False):
        if not self.enabled:
            return
        from coupling.progress import format_eta

        now = time.perf_counter()
        if self.strain0 is None:
            self.strain0 = strain
        done = max(strain - self.strain0, 0.0)
        frac = min(max(strain / self.target, 0.0), 1.0)
        el = now - self.t0
        eta = el * (self.target - strain) / done if done > 0 else None
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        self.line.update(f"[{bar}] e1 {strain:6.2%}  s1 {row['sigma1'] / 1e6:7.3f}  s2 {row['sigma2'] / 1e6:7.3f}  "
                         f"s3 {row['sigma3'] / 1e6:7.3f} MPa  b {row['b']:+.3f}  ev {row['eps_v']:+.3%}  "
                         f"elapsed {el:6.0f} s  {format_eta(eta)}", force=force)

    def note(self, text: str) -> None:
        self.line.note(text)

    def close(self) -> None:
        self.line.close()


class _ProgressObserver(ShearObserver):
    """Shows the long hook calls (the breakage screening's PD batch) on the progress line."""

    def __init__(self, bar: _Progress):
        self.bar = bar
        self._activity = None

    def hook_started(self, loop, hook) -> None:
        if getattr(hook, "may_run_long", False):
            from coupling.progress import activity

            name = getattr(hook, "call_name", type(hook).__name__)
            self.bar.line.update(f"{name} at step {loop.run.sim.step_index} (PD batch of the loaded grains) ...",
                                 force=self.bar.line.terminal)
            # the PD batch's load steps report here (coupling.pd_exchange: report_activity)
            if self._activity is not None:  # a previous call that raised
                self._activity.__exit__(None, None, None)
            self._activity = activity(self.bar.line, f"{name} at step {loop.run.sim.step_index}").__enter__()

    def hook_done(self, loop, hook, info, wall_s: float) -> None:
        if self._activity is not None:
            self._activity.__exit__(None, None, None)
            self._activity = None
        if getattr(hook, "may_run_long", False) and isinstance(info, dict) and info.get("candidates", 0):
            name = getattr(hook, "call_name", type(hook).__name__)
            self.bar.note(f"{name} at step {loop.run.sim.step_index}: {info['candidates']} grain(s) analysed by PD, "
                          f"{info.get('broken', 0)} broken into {info.get('children', 0)} piece(s), {wall_s:.1f} s")


def _scene_dict(scene) -> dict:
    from coupling.scene import scene_to_dict

    return scene_to_dict(scene)


#: scene settings a resume may change (docs/run_directory.md): the whole ``[output]`` table and
#: the device; anything else changed is refused by :func:`run_scene`, naming the keys
RESUME_FREE_KEYS = ("output", "nscd.device")


def _flatten(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def comparable_scene(scene) -> dict:
    """The scene (a Scene or its dict) as a plain dict without :data:`RESUME_FREE_KEYS`."""
    d = json.loads(json.dumps(scene if isinstance(scene, dict) else _scene_dict(scene)))
    flat = _flatten(d)
    return {k: v for k, v in flat.items()
            if not any(k == f or k.startswith(f + ".") for f in RESUME_FREE_KEYS)}


def changed_scene_keys(stored, scene) -> list[str]:
    """Dotted keys (``triaxial.b``) whose values differ between a stored scene dict and ``scene``
    (:data:`RESUME_FREE_KEYS` left out)."""
    a, b = comparable_scene(stored), comparable_scene(scene)
    return sorted(k for k in set(a) | set(b) if a.get(k, "<absent>") != b.get(k, "<absent>"))


#: device bytes per grain of the NSCD arrays (model, states, collision pipeline, contacts,
#: solver) at 16 contact slots per body, measured on the CPU for 64-4096 spheres (3.7-4.0 kB);
#: convex bodies (fragments) get 4x the contact slots
DEVICE_BYTES_PER_GRAIN = 3800
#: host bytes per grain besides the device arrays: body table, poses, snapshot copies, the
#: specimen (a lower bound)
HOST_BYTES_PER_GRAIN = 1000


def estimate_memory(scene) -> dict:
    """Lower bounds (bytes) of the memory a run of ``scene`` needs: ``device`` (the NSCD
    arrays on ``nscd.device``) and ``host`` (host-side copies; on the CPU device the device
    arrays too), for ``specimen.count`` grains with ``nscd.contact_capacity_per_body`` slots
    (x4 with crushing: fragments are convex)."""
    n = int(scene.specimen.count) + NWALLS
    slots = scene.nscd.contact_capacity_per_body / 16.0 * (4.0 if scene.has("crushing") else 1.0)
    device = int(n * DEVICE_BYTES_PER_GRAIN * max(slots, 0.25))
    host = int(n * HOST_BYTES_PER_GRAIN)
    if not str(scene.nscd.device).startswith("cuda"):
        host += device
    return {"device": device, "host": host}


def _available_memory(device: str) -> dict:
    """Bytes free now: ``host`` (MemAvailable of /proc/meminfo; None where unknown) and
    ``device`` (free memory of a CUDA device; None on the CPU)."""
    host = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                host = int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    dev = None
    if str(device).startswith("cuda"):
        import warp as wp

        dev = int(wp.get_device(device).free_memory)
    return {"host": host, "device": dev}


def check_memory(scene) -> None:
    """ConfigError, before anything is built, when :func:`estimate_memory` exceeds the memory
    free on the host or the device, with the estimate and what is free."""
    need = estimate_memory(scene)
    free = _available_memory(scene.nscd.device)
    for where in ("host", "device"):
        if free[where] is not None and need[where] > free[where]:
            raise ConfigError(
                f"specimen.count = {scene.specimen.count} needs at least {need[where] / 2**30:.1f} GiB of {where} "
                f"memory ({'nscd.device = ' + repr(scene.nscd.device) if where == 'device' else 'RAM'}), "
                f"{free[where] / 2**30:.1f} GiB are free: use fewer grains or a larger machine")


def available_devices() -> list[str]:
    """Warp device names of this machine (``cpu``, ``cuda:0`` ...)."""
    import warp as wp

    quiet_warp()
    wp.init()
    return [str(d.alias) for d in wp.get_devices()]


def check_device(key: str, value) -> str:
    """``value`` when it names a Warp device of this machine (``cpu``, ``cuda``, ``cuda:N``), else
    a one-line ConfigError naming ``key`` (``--device``, ``nscd.device``) and the devices there are."""
    names = available_devices()
    v = str(value)
    ok = v in names or (v == "cuda" and any(n.startswith("cuda:") for n in names))
    if not ok:
        raise ConfigError(f"{key} = {v!r} is not a device of this machine (available: {', '.join(names)})")
    return v


def _note(msg: str) -> None:
    """A one-line message to the user on stderr (resume decisions, fall-backs), through the
    ``pdnscd.run`` logger (shown at the default level and at ``--log-level warning``)."""
    from coupling.progress import get_logger

    get_logger("run").warning(msg)


def _stored_run(path: Path) -> tuple[dict | None, dict | None, int]:
    """``(scene dict, summary dict, snapshot count)`` stored in a records file (None where
    absent); an unreadable or foreign file raises coupling.records.RecordsError naming it."""
    from coupling.records import FORMAT, RecordsError, open_h5

    with open_h5(path) as f:
        if f.attrs.get("format") != FORMAT:
            raise RecordsError(f"records file {path} is not a pdnscd records file ({FORMAT})")
        scene = json.loads(f.attrs["scene_json"]) if "scene_json" in f.attrs else None
        summary = json.loads(f.attrs["summary_json"]) if "summary_json" in f.attrs else None
        snapshots = len(f["snapshots"]) if "snapshots" in f else 0
    return scene, summary, snapshots


def _restore_from_snapshot(scene, records, hooks, device):
    """``(sim, protocol)`` from the newest intact snapshot of ``records`` (records rewound to
    it); damaged snapshots are skipped with a note. ConfigError when none is intact."""
    from coupling.checkpoint import restore_run, snapshot_run_state
    from coupling.records import RecordsError, read_snapshot

    steps = sorted((int(k) for k in records.h5["snapshots"]), reverse=True)
    for step in steps:
        try:
            snap = read_snapshot(records.path, step, h5=records.h5)
        except RecordsError as exc:
            _note(f"--resume: {exc}; trying an earlier snapshot")
            continue
        state, position = snapshot_run_state(snap)
        if position is None:  # a snapshot written before snapshots carried the records position
            records.truncate_series(int(snap["attrs"]["series_rows"]))
            records.delete_snapshots_after(step)
        return restore_run(scene, state, records, hooks, device=device, position=position)
    raise ConfigError(f"--resume: {records.path} holds no intact snapshot to resume from; --overwrite starts the "
                      "run again")


def run_scene(scene, *, out_dir, resume: bool = False, progress: bool = True, device=None, hooks=(),
              max_steps: int | None = None, wall_limit_s: float | None = None, overwrite: bool = False) -> dict:
    """Run one scene: specimen (prepared or loaded) → shear to ``triaxial.target_strain``.

    Output ``out_dir/<output.file>`` (records, docs/records.md) and ``out_dir/specimen.h5``;
    docs/run_directory.md says what a run directory holds. A directory that already holds a
    run (its records file, ``checkpoint.h5`` or a prepared ``specimen.h5``) is refused
    (ConfigError) unless ``resume`` or ``overwrite`` (the old run's files are removed first).
    ``resume``: continue from the last checkpoint, else the last intact snapshot (a damaged
    checkpoint or snapshot is reported on stderr and skipped), the records rewound to it; a
    scene that differs from the stored one in anything but :data:`RESUME_FREE_KEYS` is refused,
    naming the keys; a finished run is left as it is (its stored summary is returned); an
    empty directory starts fresh (said on stderr). ``hooks``: objects with ``every_steps`` and
    ``__call__(run)``; a hook's ``close()``, if it has one, is called when the run ends (the
    breakage hook's geometry worker processes). ``max_steps`` stops early (restart tests). ``wall_limit_s``: wall
    seconds from this call (specimen preparation included, though never cut) after which no
    shear step starts, and no screening whose PD batch would not fit (:class:`ShearLoop`); the
    run then ends with a checkpoint (the records end at the last full output interval), and
    ``resume=True`` goes on from there to exactly the uninterrupted run's state, records and
    summary (CPU). Leave a margin below a job's hard limit for that last write. Returns the
    summary dict (docs/triaxial.md); ``stopped`` says why the shear ended (:attr:`ShearLoop.stopped`).
    """
    from coupling.records import RecordsWriter, verify_records
    from coupling.specimen import prepare_specimen
    from coupling.triaxial import ShearProtocol

    t_start = time.perf_counter()
    if wall_limit_s is not None and not float(wall_limit_s) >= 0:
        raise ConfigError(f"run_scene: wall_limit_s = {wall_limit_s!r} must be >= 0 s")
    deadline = None if wall_limit_s is None else t_start + float(wall_limit_s)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is an existing file, not a directory")
    if device is not None:
        scene.nscd.device = check_device("--device", device)
    else:
        check_device("nscd.device", scene.nscd.device)
    check_memory(scene)  # refuse early a scene that cannot fit
    path = out_dir / scene.output.file
    from coupling.checkpoint import CheckpointError, RunCheckpoint, scene_hash

    ckpt = RunCheckpoint(out_dir, scene)  # out_dir/checkpoint.h5: every 1 % strain or 600 s
    own_specimen = out_dir / "specimen.h5"
    specimen_source = Path(scene.specimen.file).resolve() if scene.specimen.file else None
    held = [p for p in (path, ckpt.path) if p.exists()]
    if own_specimen.exists() and own_specimen.resolve() != specimen_source and not scene.specimen.file:
        held.append(own_specimen)
    if resume and not path.exists():
        if ckpt.exists:
            raise ConfigError(f"--resume: {out_dir} holds {ckpt.path.name} but not its records file "
                              f"{scene.output.file}; --overwrite starts the run again")
        _note(f"--resume: {out_dir} holds no run ({scene.output.file}); starting fresh")
        resume = False
    elif not resume and held:
        if not overwrite:
            raise ConfigError(f"--out {out_dir} already holds a run ({', '.join(p.name for p in held)}): --resume "
                              "continues it, --overwrite replaces it, or choose another --out")
        for p in (path, ckpt.path, path.with_suffix(".xdmf"), path.with_name(path.stem + ".viz.h5"), own_specimen):
            if p.exists() and p.resolve() != specimen_source:
                p.unlink()
    if resume:
        stored_scene, stored_summary, snapshots = _stored_run(path)
        if stored_scene is not None:
            changed = changed_scene_keys(stored_scene, scene)
            if changed:
                keys = ", ".join(changed[:10]) + (f" and {len(changed) - 10} more" if len(changed) > 10 else "")
                raise ConfigError(f"--resume: the scene differs from the one {path} was run with in "
                                  f"{keys} (a resume may change only [output] and the device); "
                                  "--overwrite starts the run again, or choose another --out")
        if stored_summary is not None and stored_summary.get("finished"):
            _note(f"--resume: the run in {out_dir} is already finished (step {stored_summary.get('steps')}); "
                  "nothing to do")
            return stored_summary
        if snapshots == 0 and not ckpt.exists:  # stopped before its first snapshot: nothing to go on from
            _note(f"--resume: {path} holds no snapshot yet (the run stopped before its first); starting fresh")
            path.unlink()
            resume = False
    hooks = list(hooks)
    # --- crushing coupling (coupling/breakage.py, coupling engineer): imported only when
    # "crushing" is in effects, so a non-crushable run never imports pd or coacd
    if scene.has("crushing") and not any(getattr(h, "is_breakage_hook", False) for h in hooks):
        from coupling.breakage import BreakageHook

        hooks.append(BreakageHook.from_scene(scene))
    # --- end crushing coupling
    out_dir.mkdir(parents=True, exist_ok=True)
    restored = False
    if resume:
        # the last atomic checkpoint, else the last intact snapshot: exact state, records
        # (series, snapshots, events) rewound to it
        specimen = None
        records = RecordsWriter(path, mode="a")
        try:
            verify_records(records.h5, path)
            out = None
            resumed_from = f"checkpoint {ckpt.path}"
            if ckpt.exists:
                try:
                    out = ckpt.restore(scene, records, hooks, device=device)
                except CheckpointError as exc:
                    _note(f"--resume: {exc}; resuming from the last intact snapshot instead")
            if out is None:
                resumed_from = f"snapshot of {path}"
                out = _restore_from_snapshot(scene, records, hooks, device)
        except BaseException:
            records.close()
            for h in hooks:  # the breakage hook's geometry workers
                if callable(getattr(h, "close", None)):
                    h.close()
            raise
        sim, protocol = out
        restored = True
    else:
        ckpt.clear()  # a fresh start never resumes from an older run's checkpoint
        specimen = prepare_specimen(scene, out_dir=out_dir, device=device, progress=progress)
        records = RecordsWriter(path, mode="w", scene_dict=_scene_dict(scene))
        records.h5.attrs["scene_sha256"] = scene_hash(scene)
        g = records.h5.require_group("specimen")
        for k, v in specimen.summary().items():
            g.attrs[k] = json.dumps(v)
        sim = Simulation.from_specimen(scene, specimen, device=device)
        protocol = ShearProtocol(scene, sim)
    run = TriaxialRun(scene=scene, sim=sim, protocol=protocol, records=records, hooks=hooks)
    if restored:
        _log_resume(records, sim, source=resumed_from)
    bar = _Progress(enabled=progress, target=scene.triaxial.target_strain, every=scene.output.progress_seconds)
    loop = ShearLoop(run, checkpoint=ckpt, progress=bar, max_steps=max_steps, deadline=deadline,
                     observer=_ProgressObserver(bar) if progress else None)
    try:
        if not restored:
            # the consolidated specimen (series row 0 is written after one interval), with the
            # contact network consolidation ended with (no shear step has solved one yet)
            _write_snapshot(run, contacts=getattr(specimen, "contacts", None))
        loop.shear()
        loop.finish()
        summary = summarize(records, scene=scene, wall_time=time.perf_counter() - t_start,
                            grains=len(sim.bodies), specimen=specimen, steps=sim.step_index)
        summary["output"] = str(path)
        summary["finished"] = bool(protocol.finished())
        summary["stopped"] = loop.stopped
        # the device of this (last) segment of the run: a resume may move a run to another device
        summary["device"] = str(scene.nscd.device)
        summary["device_name"] = _device_name(scene.nscd.device)
        if scene.has("crushing"):  # --- crushing coupling: events, bodies, breakage ratio, fines, volume gap
            from coupling.breakage import crushing_summary

            summary.update(crushing_summary(records.h5, bodies_end=len(sim.bodies),
                                            hooks=[h for h in hooks if getattr(h, "is_breakage_hook", False)]))
        records.h5.attrs["summary_json"] = dumps(summary)
        if summary["finished"]:
            ckpt.clear()  # the records end with the final snapshot: nothing left to resume
    finally:
        records.close()
        for h in hooks:  # worker processes of a hook (the breakage hook's geometry pool)
            close = getattr(h, "close", None)
            if callable(close):
                close()
        bar.close()
    return summary


def _device_name(device) -> str:
    """The Warp device's name (the GPU model for ``cuda:N``), else ``device`` as given."""
    try:
        import warp as wp

        return str(wp.get_device(str(device)).name)
    except Exception:  # noqa: BLE001 - a name for the record only
        return str(device)


def _log_resume(records, sim, *, source: str) -> None:
    """Say where a resumed run goes on from (step, time, axial strain of the last series row)."""
    from coupling.progress import get_logger

    g = records.h5["series"]
    rows = records.series_rows()
    eps1 = float(g["eps1"][rows - 1]) if rows and "eps1" in g else float("nan")
    get_logger("run").info("resumed from the %s at step %d (t = %.6g s, e1 = %.4f %%, %d series rows)",
                           source, int(sim.step_index), float(sim.time), 100.0 * eps1, rows)


def _write_snapshot(run: TriaxialRun, *, contacts: dict | None = None) -> None:
    from coupling.checkpoint import _solver_extra

    snap = run.sim.snapshot()
    # what a checkpoint holds besides the snapshot: a resume from this snapshot alone is exact too
    snap["solver_extra"] = _solver_extra(run.sim.solver, snap["solver"])
    states = {str(i): h.state() for i, h in enumerate(getattr(run, "hooks", ())) if callable(getattr(h, "state", None))}
    if states:
        snap["hooks"] = states  # hook state (dicts of arrays/scalars), given back by load_state on resume
    if run.scene.has("contact_output") and contacts is not None:
        snap["contacts"] = {k: np.asarray(contacts[k]) for k in ("body_a", "body_b", "point", "normal", "force")}
    elif run.scene.has("contact_output"):
        c = run.sim.contacts_numpy()
        keys = run.sim.model.body_key
        snap["contacts"] = {"body_a": keys[c["body_a"]], "body_b": keys[c["body_b"]], "point": c["point"],
                            "normal": c["normal"], "force": c["force"]}
    run.records.write_snapshot(run.sim.step_index, snap,
                               attrs={"time": run.sim.time, "protocol_json": json.dumps(run.protocol.state())})


def summarize(records, *, scene, wall_time: float, grains: int, specimen=None, steps: int | None = None) -> dict:
    """Summary of a run from its series: peak (after 1 % strain) and final φ_m (deg) and η (rows
    recorded while the platen was held left out), εv (fines put back; raw as ``final_eps_v_raw``),
    largest |b − b_target| over the rows of shear and |σ3/σ3,target − 1| over all rows after 2 %
    axial strain, for the held rows the largest |b − b_target| and |σ2 − σ3 − b(σ1 − σ3)|/σ3,target,
    inertia number, grains, wall time; ``steps`` (default: the last row's) the steps run. The
    initial void ratio is the specimen's (given, or stored with the records). A run without a
    series row yet (stopped in its first output interval) has None for every series value."""
    g = records.h5["series"]
    s = {k: g[k][()] for k in g}
    if "eps1" not in s or s["eps1"].size == 0:
        keys = ("final_axial_strain", "peak_phi_m_deg", "final_phi_m_deg", "peak_eta", "final_eta", "peak_eps_v",
                "min_eps_v", "final_eps_v", "max_b_deviation_after_2pct", "max_sigma3_deviation_after_2pct",
                "inertia_number", "max_unbalanced_force_ratio_after_2pct")
        t = scene.triaxial
        out = {"scene": scene.name, "b_target": t.b, "sigma3_target_Pa": t.sigma3, **{k: None for k in keys},
               "particles": int(grains), "wall_time_s": float(wall_time), "steps": int(steps or 0)}
        e0 = _stored_void_ratio(records, specimen)
        if e0 is not None:
            out["initial_void_ratio"] = e0
        return out
    eps1 = s["eps1"]
    # b and sigma3 deviations over full output intervals only (a short last interval is noisy)
    full = s["steps_averaged"] >= 0.99 * scene.output.interval_steps if "steps_averaged" in s else np.ones(eps1.size, bool)
    after = (eps1 >= 0.02) & full
    phi = np.degrees(s["phi_m"])
    t = scene.triaxial
    # peaks after 1 % strain: the platen's start-up transient (first intervals) is not strength;
    # rows recorded while the platen was held (relaxation after a breakage) are no strength either
    from coupling.analysis import sheared_rows

    moved = sheared_rows(s.get("held"), eps1.size)
    b_rows, held_rows = after & moved, after & ~moved
    if not moved.any():
        moved[:] = True
    sheared = (eps1 >= 0.01) & moved if np.any((eps1 >= 0.01) & moved) else moved
    last = int(np.flatnonzero(moved)[-1])
    # εv with the removed fines' solid volume put back (docs/coupling.md); raw ln(V0/V) as final_eps_v_raw
    ev = s["eps_v_corrected"] if "eps_v_corrected" in s else s["eps_v"]
    out = {
        "scene": scene.name,
        "b_target": t.b,
        "sigma3_target_Pa": t.sigma3,
        "final_axial_strain": float(eps1[-1]),
        "peak_phi_m_deg": float(np.nanmax(phi[sheared])),
        "final_phi_m_deg": float(phi[last]),
        "peak_eta": float(np.nanmax(s["eta"][sheared])),
        "final_eta": float(s["eta"][last]),
        "peak_eps_v": float(np.nanmax(ev)),
        "min_eps_v": float(np.nanmin(ev)),
        "final_eps_v": float(ev[-1]),
        "final_eps_v_raw": float(s["eps_v"][-1]),
        # b over the rows of shear: with the platen held the deviator relaxes, in a small box to
        # |σ1 − σ3| < 1 % of σ3, and b = (σ2 − σ3)/(σ1 − σ3) is 0/0 there (docs/triaxial.md,
        # "b in crushable runs"); the held rows' σ2 error is reported on its own, below
        "max_b_deviation_after_2pct": float(np.nanmax(np.abs(s["b"][b_rows] - t.b))) if b_rows.any() else None,
        "max_b_deviation_held_after_2pct": float(np.nanmax(np.abs(s["b"][held_rows] - t.b)))
        if held_rows.any() else None,
        "max_sigma2_error_held_after_2pct": float(np.nanmax(np.abs(
            s["sigma2"][held_rows] - s["sigma3"][held_rows] - t.b * (s["sigma1"][held_rows] - s["sigma3"][held_rows])))
            / t.sigma3) if held_rows.any() else None,
        "max_sigma3_deviation_after_2pct": float(np.nanmax(np.abs(s["sigma3"][after] / t.sigma3 - 1.0)))
        if after.any() else None,
        "inertia_number": float(np.nanmax(s["inertia_number"])),
        "max_unbalanced_force_ratio_after_2pct": float(np.nanmax(s["unbalanced"][after])) if after.any() else None,
        "particles": int(grains),
        "wall_time_s": float(wall_time),
        "steps": int(s["step"][-1]) if steps is None else int(steps),
    }
    e0 = _stored_void_ratio(records, specimen)
    if e0 is not None:
        out["initial_void_ratio"] = e0
    elif "void_ratio" in s:
        out["initial_void_ratio"] = float(s["void_ratio"][0])
    return out


def _stored_void_ratio(records, specimen) -> float | None:
    """The specimen's void ratio: of ``specimen``, else as stored with the records (``/specimen``
    attributes, written by a fresh run), else None."""
    if specimen is not None:
        return float(specimen.void_ratio)
    g = records.h5.get("specimen")
    if g is not None and "void_ratio" in g.attrs:
        return float(json.loads(g.attrs["void_ratio"]))
    return None
