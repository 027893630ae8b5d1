"""Rigid bodies and their shapes: :class:`ModelBuilder` (host, numpy) → :class:`Model` (device, Warp).

Conventions (SI units; docs/design.md, docs/nscd.md):

- Pose: ``wp.transform`` = position (m) + unit quaternion (x, y, z, w), body frame → world.
  The body frame origin is the centre of mass; ``body_inv_inertia`` is in the body frame.
- Body kinds (``body_flags``): ``BODY_DYNAMIC`` (free rigid body, feels gravity),
  ``BODY_KINEMATIC`` (prescribed velocity, infinite mass to the solver) and
  ``BODY_FORCE_CONTROLLED`` (finite mass, applied force ``State.body_f``, translation
  limited by ``body_dof_mask``, rotation locked, no gravity — servo walls).
- Shapes: ``SHAPE_SPHERE`` (radius), ``SHAPE_CONVEX`` (convex polyhedron, hull data below,
  ``shape_radius`` = bounding radius about the shape-frame origin) and ``SHAPE_PLANE``
  (half-space: boundary through the shape-frame origin, outward normal = shape-frame +z,
  solid where z < 0). Several shapes on one body form a compound.
- Convex hull data: flat arrays in the layout of :func:`nscd.convex.pack_convex_hulls`
  (``shape_vertex_start/count``, ``shape_face_start/count``, ``shape_edge_start/count``,
  ``convex_vertices``, ``convex_face_planes`` (n, w) with n·x = w on the face,
  ``convex_face_vertex_start/count``, ``convex_face_vertices`` (local indices, CCW seen
  from outside), ``convex_edges`` (vec4i: v0, v1, face_left, face_right)); hull
  construction and its conventions are owned by :mod:`nscd.convex`.
- Friction: each shape has a material group ``shape_material``; the pair friction is
  μ(a, b) = ``material_friction[shape_material[a] * material_count + shape_material[b]]``
  (symmetric table). Defaults are the paper's: group ``MATERIAL_GRAIN`` = 0 and
  ``MATERIAL_WALL`` = 1 with μ grain–grain 0.3, grain–wall 0, wall–wall 0.

Rebuild speed: every ``add_*`` call has a batch form taking arrays (``add_bodies``,
``add_spheres``, ``add_shapes_sphere``, ``add_shapes_convex``); ``finalize`` concatenates
chunks with numpy only, so a model of 80,000 bodies builds in well under a second.
:func:`carry_state` copies poses and velocities to a rebuilt model by ``body_key``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from geometry.checks import ConfigError, check_positive, check_range
from nscd.constants import (
    BODY_DYNAMIC,
    BODY_FORCE_CONTROLLED,
    BODY_KINEMATIC,
    SHAPE_CONVEX,
    SHAPE_HULL_RANGES,
    SHAPE_PLANE,
    SHAPE_SPHERE,
)

__all__ = [
    "BODY_DYNAMIC",
    "BODY_KINEMATIC",
    "BODY_FORCE_CONTROLLED",
    "SHAPE_SPHERE",
    "SHAPE_CONVEX",
    "SHAPE_PLANE",
    "MATERIAL_GRAIN",
    "MATERIAL_WALL",
    "convex_hull_data",
    "hull_mass_properties",
    "ModelBuilder",
    "Model",
    "carry_state",
    "quat_from_z_to",
]

_BODY_KINDS = (BODY_DYNAMIC, BODY_KINEMATIC, BODY_FORCE_CONTROLLED)

MATERIAL_GRAIN = 0
MATERIAL_WALL = 1

_IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- convex hulls


def _tet_mass_properties(vertices: np.ndarray, triangles: np.ndarray):
    """Volume, centroid and inertia (per unit density, about the centroid) of a closed
    outward-oriented triangle surface, by summing signed tetrahedra from the origin."""
    a = vertices[triangles[:, 0]]
    b = vertices[triangles[:, 1]]
    c = vertices[triangles[:, 2]]
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    vol = det.sum() / 6.0
    centroid = ((a + b + c) * det[:, None]).sum(axis=0) / (24.0 * vol)
    # second moments ∫ x_i x_j dV over each tetrahedron (0, a, b, c)
    s = a + b + c
    second = (
        np.einsum("n,ni,nj->ij", det, s, s)
        + np.einsum("n,ni,nj->ij", det, a, a)
        + np.einsum("n,ni,nj->ij", det, b, b)
        + np.einsum("n,ni,nj->ij", det, c, c)
    ) / 120.0
    second -= vol * np.outer(centroid, centroid)
    inertia = np.trace(second) * np.eye(3) - second
    return float(vol), centroid, inertia


def convex_hull_data(vertices, *, key: str = "convex shape", max_vertices: int = 32):
    """Convex hull data of ``vertices`` (n, 3, m, shape frame): :func:`nscd.convex.build_convex_hull`.

    Raises :class:`ConfigError` naming ``key`` for fewer than 4 or flat (coplanar/collinear) vertices.
    """
    from nscd.convex import build_convex_hull

    return build_convex_hull(vertices, max_vertices=max_vertices, name=key)


def hull_mass_properties(hull):
    """(volume m³, centroid m, inertia about the centroid per unit density m⁵) of a hull
    with outward CCW face loops (``nscd.convex.ConvexHullData``), by signed tetrahedra."""
    tris = []
    for f in range(hull.face_count):
        loop = hull.face_loop(f)
        for k in range(1, loop.size - 1):
            tris.append((loop[0], loop[k], loop[k + 1]))
    return _tet_mass_properties(np.asarray(hull.vertices, dtype=np.float64), np.array(tris, dtype=np.int64))


# ----------------------------------------------------------------------------- helpers


def quat_from_z_to(normal) -> np.ndarray:
    """Unit quaternion (x, y, z, w) rotating +z onto the unit vector ``normal``."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ n)
    if c < -1.0 + 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    axis = np.cross(z, n)
    q = np.r_[axis, 1.0 + c]
    return q / np.linalg.norm(q)


def _as_rows(name: str, value, n: int, width: int, default=None) -> np.ndarray:
    if value is None:
        if default is None:
            raise ConfigError(f"{name} is required")
        value = default
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == width:
        arr = np.broadcast_to(arr, (n, width))
    if arr.shape != (n, width):
        raise ConfigError(f"{name} must have shape ({n}, {width}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ConfigError(f"{name} contains non-finite values")
    return np.array(arr)


def _as_scalars(name: str, value, n: int, dtype=np.float64) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim == 0:
        arr = np.full(n, arr, dtype=dtype)
    if arr.shape != (n,):
        raise ConfigError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}")
    if dtype == np.float64 and not np.isfinite(arr).all():
        raise ConfigError(f"{name} contains non-finite values")
    return arr


# ----------------------------------------------------------------------------- builder


class ModelBuilder:
    """Collects bodies and shapes on the host (numpy chunks) and builds a :class:`Model`.

    ``gravity`` (m/s², vec3) acts on dynamic bodies only. ``friction`` (G×G symmetric,
    default the paper's 2×2 grain/wall table) gives μ per pair of material groups.
    """

    def __init__(self, *, gravity=(0.0, 0.0, -9.81), friction=None):
        self.gravity = np.asarray(gravity, dtype=np.float64).reshape(3)
        if not np.isfinite(self.gravity).all():
            raise ConfigError("gravity must be a finite 3-vector (m/s^2)")
        if friction is None:
            friction = np.array([[0.3, 0.0], [0.0, 0.0]])
        self.set_friction_table(friction)
        self._bodies = []  # chunks of dicts
        self._shapes = []
        self._convex = []  # list of (shape_local_index_in_chunk... ) stored as hull objects in order
        self.body_count = 0
        self.shape_count = 0

    # -- materials
    def set_friction_table(self, friction) -> None:
        """Set the symmetric μ table over material groups (entries in [0, 10])."""
        tab = np.asarray(friction, dtype=np.float64)
        if tab.ndim != 2 or tab.shape[0] != tab.shape[1] or tab.shape[0] < 1:
            raise ConfigError(f"friction must be a square (G, G) table, got shape {tab.shape}")
        if not np.allclose(tab, tab.T):
            raise ConfigError("friction table must be symmetric (mu(a, b) == mu(b, a))")
        for (i, j), mu in np.ndenumerate(tab):
            check_range(f"friction[{i}][{j}]", float(mu), low=0.0, high=10.0)
        self.friction = tab

    def set_friction(self, group_a: int, group_b: int, mu: float) -> None:
        """Set μ between material groups ``group_a`` and ``group_b`` (grows the table)."""
        check_range("friction.group", group_a, low=0, integer=True)
        check_range("friction.group", group_b, low=0, integer=True)
        check_range(f"friction[{group_a}][{group_b}]", mu, low=0.0, high=10.0)
        g = max(group_a, group_b) + 1
        if g > self.friction.shape[0]:
            tab = np.zeros((g, g))
            k = self.friction.shape[0]
            tab[:k, :k] = self.friction
            self.friction = tab
        self.friction[group_a, group_b] = mu
        self.friction[group_b, group_a] = mu

    def _append_rows(self, table: list, counter: str, n: int, **columns) -> np.ndarray:
        """Append one block of ``n`` rows (``columns``) to ``table`` (the body or shape blocks)
        and count them into the ``counter`` attribute; returns the new rows' indices."""
        table.append(columns)
        start = getattr(self, counter)
        setattr(self, counter, start + n)
        return np.arange(start, start + n, dtype=np.int64)

    # -- bodies
    def add_bodies(
        self,
        *,
        positions,
        masses,
        inertias,
        orientations=None,
        flags=BODY_DYNAMIC,
        dof_masks=(1.0, 1.0, 1.0),
        velocities=(0.0, 0.0, 0.0),
        angular_velocities=(0.0, 0.0, 0.0),
        keys=None,
    ) -> np.ndarray:
        """Add n bodies at once; returns their indices (int64 array).

        positions (n,3) m of the centres of mass; masses (n,) kg (> 0; ignored for kinematic
        bodies); inertias (n,3,3) or (n,3) principal/diagonal kg·m², body frame;
        orientations (n,4) quaternions (x, y, z, w); flags BODY_*; dof_masks (n,3) of 0/1
        (translation DOFs of force-controlled bodies); velocities m/s; angular_velocities
        rad/s (world frame); keys (n,) int64 stable ids (default: the body index).
        """
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ConfigError(f"positions must have shape (n, 3), got {pos.shape}")
        n = pos.shape[0]
        if not np.isfinite(pos).all():
            raise ConfigError("positions contains non-finite values")
        mass = _as_scalars("masses", masses, n)
        flag = _as_scalars("flags", flags, n, dtype=np.int32)
        bad = ~np.isin(flag, _BODY_KINDS)
        if bad.any():
            raise ConfigError(
                f"flags = {flag[bad][0]} is not one of {list(_BODY_KINDS)} (BODY_DYNAMIC, BODY_KINEMATIC, BODY_FORCE_CONTROLLED)"
            )
        finite_mass = flag != BODY_KINEMATIC
        if (finite_mass & ~(mass > 0.0)).any():
            i = int(np.nonzero(finite_mass & ~(mass > 0.0))[0][0])
            raise ConfigError(f"masses[{i}] = {mass[i]!r} is outside the allowed range (0, inf) kg")
        inert = np.asarray(inertias, dtype=np.float64)
        if inert.ndim == 1 and inert.shape == (3,):
            inert = np.broadcast_to(np.diag(inert), (n, 3, 3))
        elif inert.ndim == 2 and inert.shape == (n, 3):
            inert = inert[:, :, None] * np.eye(3)[None]
        elif inert.ndim == 2 and inert.shape == (3, 3):
            inert = np.broadcast_to(inert, (n, 3, 3))
        if inert.shape != (n, 3, 3) or not np.isfinite(inert).all():
            raise ConfigError(f"inertias must be (n, 3, 3) or (n, 3) finite, got shape {inert.shape}")
        dyn = flag == BODY_DYNAMIC
        if dyn.any():
            ev = np.linalg.eigvalsh(0.5 * (inert[dyn] + np.transpose(inert[dyn], (0, 2, 1))))
            if (ev <= 0.0).any():
                raise ConfigError("inertias of dynamic bodies must be symmetric positive definite (kg m^2)")
        quat = _as_rows("orientations", orientations, n, 4, default=_IDENTITY_QUAT)
        qn = np.linalg.norm(quat, axis=1)
        if (qn < 1e-12).any():
            raise ConfigError("orientations must be non-zero quaternions (x, y, z, w)")
        quat /= qn[:, None]
        mask = _as_rows("dof_masks", dof_masks, n, 3)
        vel = _as_rows("velocities", velocities, n, 3)
        avel = _as_rows("angular_velocities", angular_velocities, n, 3)
        if keys is None:
            key = np.arange(self.body_count, self.body_count + n, dtype=np.int64)
        else:
            key = _as_scalars("keys", keys, n, dtype=np.int64)
        return self._append_rows(
            self._bodies,
            "body_count",
            n,
            pos=pos.copy(),
            quat=quat,
            mass=mass,
            inertia=np.array(inert),
            flags=flag,
            mask=mask,
            vel=vel,
            avel=avel,
            key=key,
        )

    def add_body(
        self,
        *,
        position,
        mass=0.0,
        inertia=(0.0, 0.0, 0.0),
        orientation=None,
        flags=BODY_DYNAMIC,
        dof_mask=(1.0, 1.0, 1.0),
        velocity=(0.0, 0.0, 0.0),
        angular_velocity=(0.0, 0.0, 0.0),
        key=None,
    ) -> int:
        """Add one body (see :meth:`add_bodies`); returns its index."""
        ids = self.add_bodies(
            positions=[position],
            masses=[mass],
            inertias=np.asarray(inertia, dtype=np.float64)[None] if np.asarray(inertia).shape == (3, 3) else [inertia],
            orientations=None if orientation is None else [orientation],
            flags=[flags],
            dof_masks=[dof_mask],
            velocities=[velocity],
            angular_velocities=[angular_velocity],
            keys=None if key is None else [key],
        )
        return int(ids[0])

    # -- shapes
    def _check_bodies(self, name, bodies, n=None):
        b = np.asarray(bodies, dtype=np.int64)
        if b.ndim == 0:
            b = np.full(1 if n is None else n, b)
        if b.size and (b.min() < 0 or b.max() >= self.body_count):
            raise ConfigError(f"{name} must be body indices in [0, {self.body_count - 1}]")
        return b

    def _append_shapes(self, *, body, stype, pos, quat, radius, material, hulls=None):
        n = body.size
        mat = _as_scalars("material", material, n, dtype=np.int32)
        if n and (mat.min() < 0 or mat.max() >= self.friction.shape[0]):
            raise ConfigError(
                f"material must be a material group in [0, {self.friction.shape[0] - 1}] (see set_friction)"
            )
        return self._append_rows(
            self._shapes,
            "shape_count",
            n,
            body=body,
            type=np.full(n, stype, dtype=np.int32),
            pos=pos,
            quat=quat,
            radius=radius,
            material=mat,
            hulls=hulls,
        )

    def add_shapes_sphere(self, *, bodies, radii, offsets=None, material=MATERIAL_GRAIN) -> np.ndarray:
        """Add spheres of ``radii`` (m) to ``bodies`` at body-frame ``offsets`` (m); returns shape ids."""
        body = self._check_bodies("bodies", bodies)
        n = body.size
        rad = _as_scalars("radii", radii, n)
        if n and not (rad > 0.0).all():
            raise ConfigError(f"radii = {rad[~(rad > 0.0)][0]!r} is outside the allowed range (0, inf) m")
        pos = _as_rows("offsets", offsets, n, 3, default=np.zeros(3))
        quat = np.broadcast_to(_IDENTITY_QUAT, (n, 4)).copy()
        return self._append_shapes(body=body, stype=SHAPE_SPHERE, pos=pos, quat=quat, radius=rad, material=material)

    def add_shape_sphere(self, *, body: int, radius: float, offset=(0.0, 0.0, 0.0), material=MATERIAL_GRAIN) -> int:
        """Add one sphere shape (m) to ``body``; returns the shape id."""
        check_positive("sphere.radius", radius)
        return int(self.add_shapes_sphere(bodies=[body], radii=[radius], offsets=[offset], material=material)[0])

    def add_shape_plane(
        self, *, body: int, point=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), material=MATERIAL_WALL
    ) -> int:
        """Add a half-space to ``body``: boundary through body-frame ``point`` (m) with
        outward unit ``normal`` (body frame); the solid is on the side opposite ``normal``."""
        nrm = np.asarray(normal, dtype=np.float64)
        if nrm.shape != (3,) or not np.isfinite(nrm).all() or np.linalg.norm(nrm) < 1e-12:
            raise ConfigError(f"plane.normal must be a non-zero finite 3-vector, got {normal!r}")
        body_arr = self._check_bodies("body", [body])
        return int(
            self._append_shapes(
                body=body_arr,
                stype=SHAPE_PLANE,
                pos=_as_rows("plane.point", [point], 1, 3),
                quat=quat_from_z_to(nrm)[None],
                radius=np.zeros(1),
                material=material,
            )[0]
        )

    def add_shapes_convex(
        self, *, bodies, hulls, offsets=None, orientations=None, material=MATERIAL_GRAIN
    ) -> np.ndarray:
        """Add convex polyhedra (list of ``nscd.convex.ConvexHullData``, shape frame) to ``bodies``
        at body-frame ``offsets`` (m) and ``orientations`` (quaternions); returns shape ids."""
        body = self._check_bodies("bodies", bodies)
        n = body.size
        hulls = list(hulls)
        if len(hulls) != n:
            raise ConfigError(f"hulls must have one hull per body ({n}), got {len(hulls)}")
        for h in hulls:
            if not (hasattr(h, "vertices") and hasattr(h, "face_planes") and hasattr(h, "bounding_radius")):
                raise ConfigError(
                    "hulls must be nscd.convex.ConvexHullData (use nscd.model.convex_hull_data(vertices))"
                )
        pos = _as_rows("offsets", offsets, n, 3, default=np.zeros(3))
        quat = _as_rows("orientations", orientations, n, 4, default=_IDENTITY_QUAT)
        quat /= np.linalg.norm(quat, axis=1)[:, None]
        rad = np.array([h.bounding_radius for h in hulls], dtype=np.float64)
        return self._append_shapes(
            body=body, stype=SHAPE_CONVEX, pos=pos, quat=quat, radius=rad, material=material, hulls=hulls
        )

    def add_shape_convex(
        self, *, body: int, vertices=None, hull=None, offset=(0.0, 0.0, 0.0), orientation=None, material=MATERIAL_GRAIN
    ) -> int:
        """Add one convex polyhedron (hull of ``vertices`` in the shape frame, m, or a given ``hull``)."""
        if hull is None:
            hull = convex_hull_data(vertices)
        return int(
            self.add_shapes_convex(
                bodies=[body],
                hulls=[hull],
                offsets=[offset],
                orientations=None if orientation is None else [orientation],
                material=material,
            )[0]
        )

    # -- convenience
    def add_spheres(
        self, *, positions, radii, density, velocities=(0.0, 0.0, 0.0), material=MATERIAL_GRAIN, keys=None
    ) -> np.ndarray:
        """Add dynamic solid spheres: m = ρ 4/3 π r³, I = 2/5 m r² (ρ in kg/m³). Returns body ids."""
        check_positive("density", density)
        pos = np.asarray(positions, dtype=np.float64)
        n = pos.shape[0] if pos.ndim == 2 else 0
        rad = _as_scalars("radii", radii, n)
        if n and not (rad > 0.0).all():
            raise ConfigError("radii must be > 0 m")
        mass = density * 4.0 / 3.0 * np.pi * rad**3
        inertia = (0.4 * mass * rad**2)[:, None] * np.ones(3)
        ids = self.add_bodies(positions=pos, masses=mass, inertias=inertia, velocities=velocities, keys=keys)
        self.add_shapes_sphere(bodies=ids, radii=rad, material=material)
        return ids

    def add_wall(
        self,
        *,
        point,
        normal,
        flags=BODY_KINEMATIC,
        mass=0.0,
        dof_mask=(0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        material=MATERIAL_WALL,
        key=None,
    ) -> int:
        """Add a wall body (plane through world ``point`` with outward ``normal``, pointing
        into the specimen); kinematic by default, or force-controlled with ``mass`` (kg) and
        ``dof_mask``. Walls get unit inertia (rotation is locked). Returns the body id."""
        body = self.add_body(
            position=point,
            mass=mass,
            inertia=(1.0, 1.0, 1.0),
            flags=flags,
            dof_mask=dof_mask,
            velocity=velocity,
            key=key,
        )
        self.add_shape_plane(body=body, normal=normal, material=material)
        return body

    # -- build
    def finalize(self, device=None) -> "Model":
        """Concatenate all chunks (numpy only) and upload to ``device``."""
        return Model._from_builder(self, device)


# ----------------------------------------------------------------------------- model


def _cat(chunks, name, empty_shape, dtype):
    if not chunks:
        return np.zeros(empty_shape, dtype=dtype)
    return np.concatenate([c[name] for c in chunks]).astype(dtype)


class Model:
    """Static description of all bodies and shapes on one device (see module docstring).

    Device arrays (Warp) are listed in docs/design.md; host copies (numpy, float64):
    ``body_mass``, ``body_inertia``, ``body_key``, ``body_flags_np``, ``shape_body_np``,
    ``shape_type_np``, ``shape_radius_np``, ``shape_material_np``, ``friction_table``.
    """

    def __init__(self):
        raise TypeError("build a Model with ModelBuilder.finalize(device)")

    @classmethod
    def _from_builder(cls, b: ModelBuilder, device) -> "Model":
        m = object.__new__(cls)
        device = wp.get_device(device)
        m.device = device
        m.gravity = wp.vec3(*b.gravity)
        m.gravity_np = b.gravity.copy()
        # bodies
        B = b.body_count
        m.body_count = B
        pos = _cat(b._bodies, "pos", (0, 3), np.float64)
        quat = _cat(b._bodies, "quat", (0, 4), np.float64)
        mass = _cat(b._bodies, "mass", (0,), np.float64)
        inertia = _cat(b._bodies, "inertia", (0, 3, 3), np.float64)
        flags = _cat(b._bodies, "flags", (0,), np.int32)
        mask = _cat(b._bodies, "mask", (0, 3), np.float64)
        vel = _cat(b._bodies, "vel", (0, 3), np.float64)
        avel = _cat(b._bodies, "avel", (0, 3), np.float64)
        key = _cat(b._bodies, "key", (0,), np.int64)
        kin = flags == BODY_KINEMATIC
        inv_mass = np.where(kin, 0.0, 1.0 / np.where(mass > 0.0, mass, 1.0))
        inv_inertia = np.zeros((B, 3, 3))
        dyn = flags == BODY_DYNAMIC
        if dyn.any():
            inv_inertia[dyn] = np.linalg.inv(inertia[dyn])
        mask = np.where((flags == BODY_FORCE_CONTROLLED)[:, None], (mask != 0.0).astype(np.float64), 1.0)
        mask[kin] = 0.0
        m.body_mass = mass
        m.body_inertia = inertia
        m.body_key = key
        m.body_flags_np = flags
        m.body_q_np = np.concatenate([pos, quat], axis=1)
        m.body_v_np = vel
        m.body_w_np = avel
        m.body_q = wp.array(m.body_q_np.astype(np.float32), dtype=wp.transform, device=device)
        m.body_v = wp.array(vel.astype(np.float32), dtype=wp.vec3, device=device)
        m.body_w = wp.array(avel.astype(np.float32), dtype=wp.vec3, device=device)
        m.body_inv_mass = wp.array(inv_mass.astype(np.float32), dtype=wp.float32, device=device)
        m.body_inv_inertia = wp.array(inv_inertia.astype(np.float32), dtype=wp.mat33, device=device)
        m.body_flags = wp.array(flags, dtype=wp.int32, device=device)
        m.body_dof_mask = wp.array(mask.astype(np.float32), dtype=wp.vec3, device=device)
        # shapes
        S = b.shape_count
        m.shape_count = S
        sbody = _cat(b._shapes, "body", (0,), np.int32)
        stype = _cat(b._shapes, "type", (0,), np.int32)
        spos = _cat(b._shapes, "pos", (0, 3), np.float64)
        squat = _cat(b._shapes, "quat", (0, 4), np.float64)
        srad = _cat(b._shapes, "radius", (0,), np.float64)
        smat = _cat(b._shapes, "material", (0,), np.int32)
        m.shape_body_np = sbody
        m.shape_type_np = stype
        m.shape_radius_np = srad
        m.shape_material_np = smat
        m.shape_transform_np = np.concatenate([spos, squat], axis=1)
        m.shape_body = wp.array(sbody, dtype=wp.int32, device=device)
        m.shape_type = wp.array(stype, dtype=wp.int32, device=device)
        m.shape_transform = wp.array(m.shape_transform_np.astype(np.float32), dtype=wp.transform, device=device)
        m.shape_radius = wp.array(srad.astype(np.float32), dtype=wp.float32, device=device)
        m.shape_material = wp.array(smat, dtype=wp.int32, device=device)
        m.body_shape_count_np = np.bincount(sbody, minlength=B).astype(np.int32) if B else np.zeros(0, np.int32)
        # convex hull data (flat, global indices)
        hulls = []
        for c in b._shapes:
            if c["hulls"] is not None:
                hulls.extend(c["hulls"])
        convex_ids = np.nonzero(stype == SHAPE_CONVEX)[0]
        if hulls:  # nscd.convex (the convex narrow phase's host side) only when a scene has hulls
            from nscd.convex import pack_convex_hulls

            per_shape = [None] * S
            for sid, h in zip(convex_ids, hulls):
                per_shape[sid] = h
            packed = pack_convex_hulls(per_shape)
        else:  # what pack_convex_hulls gives for no hull: zero ranges, empty arrays
            packed = {k: np.zeros(S, np.int32) for k in SHAPE_HULL_RANGES}
            packed.update(
                convex_vertices=np.zeros((0, 3)),
                convex_face_planes=np.zeros((0, 4)),
                convex_face_vertex_start=np.zeros(0, np.int32),
                convex_face_vertex_count=np.zeros(0, np.int32),
                convex_face_vertices=np.zeros(0, np.int32),
                convex_edges=np.zeros((0, 4), np.int32),
            )
        m.convex_hulls = hulls
        for name in SHAPE_HULL_RANGES + (
            "convex_face_vertex_start",
            "convex_face_vertex_count",
            "convex_face_vertices",
        ):
            setattr(m, name, wp.array(np.asarray(packed[name], dtype=np.int32), dtype=wp.int32, device=device))
        m.convex_vertices = wp.array(packed["convex_vertices"].astype(np.float32), dtype=wp.vec3, device=device)
        m.convex_face_planes = wp.array(packed["convex_face_planes"].astype(np.float32), dtype=wp.vec4, device=device)
        m.convex_edges = wp.array(packed["convex_edges"].astype(np.int32), dtype=wp.vec4i, device=device)
        # materials
        G = b.friction.shape[0]
        m.material_count = G
        m.friction_table = b.friction.copy()
        m.material_friction = wp.array(b.friction.ravel().astype(np.float32), dtype=wp.float32, device=device)
        m.has_convex = bool(convex_ids.size)
        m.plane_shapes_np = np.nonzero(stype == SHAPE_PLANE)[0].astype(np.int32)
        m.plane_shapes = wp.array(m.plane_shapes_np, dtype=wp.int32, device=device)
        solid = stype != SHAPE_PLANE
        m.max_shape_radius = float(srad[solid].max()) if solid.any() else 0.0
        return m

    def pair_friction(self, shape_a: int, shape_b: int) -> float:
        """μ(a, b) from the material table (host)."""
        return float(self.friction_table[self.shape_material_np[shape_a], self.shape_material_np[shape_b]])

    def state(self):
        """A fresh :class:`nscd.state.State` holding the initial poses and velocities."""
        from nscd.state import State

        return State.from_model(self)


def carry_state(old_model: Model, old_state, new_model: Model, new_state) -> np.ndarray:
    """Copy poses and velocities of bodies present in both models (matched by ``body_key``)
    from ``old_state`` into ``new_state``; returns the new-model indices that were matched.
    Bodies only in the new model keep their initial pose/velocity."""
    old_keys = old_model.body_key
    new_keys = new_model.body_key
    order = np.argsort(old_keys, kind="stable")
    sorted_keys = old_keys[order]
    pos = np.searchsorted(sorted_keys, new_keys)
    pos = np.clip(pos, 0, max(sorted_keys.size - 1, 0))
    hit = sorted_keys.size > 0
    found = (sorted_keys[pos] == new_keys) if hit else np.zeros(new_keys.size, bool)
    new_idx = np.nonzero(found)[0]
    old_idx = order[pos[found]]
    for name in ("body_q", "body_v", "body_w"):
        src = getattr(old_state, name).numpy()
        dst = getattr(new_state, name).numpy()
        dst[new_idx] = src[old_idx]
        getattr(new_state, name).assign(dst)
    return new_idx
