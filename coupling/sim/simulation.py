"""The simulation of a scene: the body table, the six walls and the NSCD model built from them.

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
  (:class:`coupling.sim.new_body.NewBody`, new ids, parent/generation set, zero velocity) and rebuilds the model,
  carrying every other body's pose and velocity by id.
"""

from __future__ import annotations


import numpy as np

from coupling.sim.bodies import (  # noqa: F401 - the body table's names, handed on
    HULL_PREFIX,
    HULL_STATS,
    BodyTable,
    hull_cache_from_arrays,
    hull_cache_to_arrays,
    piece_hull_data,
    pieces_hull_data,
    specimen_bodies,
)
from coupling.sim.new_body import NewBody

__all__ = [
    "quiet_warp",
    "BodyTable",
    "specimen_bodies",
    "ContactsView",
    "HULL_STATS",
    "piece_hull_data",
    "pieces_hull_data",
    "Simulation",
    "WALL_NAMES",
    "NWALLS",
]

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


#: hull data computations since import (``computed``) and cached hulls reused by model builds
#: (``reused``): tests and benchmarks read it (BodyTable.piece_hulls)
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

    opts = SolverOptions(
        iterations=int(cfg.iterations), tolerance=float(cfg.tolerance), omega=float(cfg.sor), method=str(cfg.method)
    )
    return SolverPGS(model, options=opts, contact_capacity=int(contact_capacity))


def _warm_start_names(solver) -> list[str]:
    """Persistent warm-start arrays of the PGS solver: its ``prev_*`` arrays (impulses of the
    last step and their flags) and the hash table mapping (shape pair, feature) to them."""
    import warp as wp

    return sorted(
        k
        for k, v in vars(solver).items()
        if isinstance(v, wp.array) and (k.startswith("prev_") or k in ("table_key", "table_index"))
    )


class Simulation:
    """Grains and six walls in NSCD, stepped one ``dt`` at a time (module docstring).

    Walls: ``force_controlled[w]`` walls are finite-mass bodies moving along their axis under
    an inward load ``F_w`` (:meth:`set_wall_loads`), their speed clamped to
    ``wall_speed_limit``; the other walls are kinematic with inward speed set by
    :meth:`set_wall_velocities` (the platen). :attr:`reaction` holds the outward normal force
    on each wall from the last step's contacts (N).
    """

    def __init__(
        self,
        *,
        scene,
        bodies: BodyTable,
        positions,
        orientations,
        velocities,
        angular_velocities,
        wall_position,
        wall_velocity,
        force_controlled,
        grain_friction: float,
        wall_friction: float,
        wall_speed_limit: float,
        wall_axes=None,
        symmetric_pairs=(False, False, False),
        device=None,
    ):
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
        self._build(
            np.asarray(positions, dtype=np.float64),
            np.asarray(orientations, dtype=np.float64),
            np.asarray(velocities, dtype=np.float64),
            np.asarray(angular_velocities, dtype=np.float64),
            np.asarray(wall_position, dtype=np.float64),
            np.asarray(wall_velocity, dtype=np.float64),
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_specimen(
        cls,
        scene,
        specimen,
        *,
        device=None,
        grain_friction=None,
        platen_kinematic=True,
        wall_speed_limit=None,
        wall_axes=None,
        symmetric_pairs=(False, False, False),
        force_controlled=None,
    ):
        """The simulation of ``specimen`` at rest. Walls 0-3 are force-controlled (servo) and walls
        4 and 5 kinematic; ``platen_kinematic=False`` makes wall 5 force-controlled, and without the
        ``servo_walls`` effect (kinematic platens) walls 0-3 are kinematic too. ``force_controlled``
        (one flag per wall) replaces that choice."""
        n = specimen.count
        bodies = specimen_bodies(specimen, scene.material.scaled_density)
        quat = specimen.orientations if specimen.orientations is not None else np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        if force_controlled is not None:
            fc = np.asarray(force_controlled, dtype=np.int32)
        else:
            fc = np.array([1, 1, 1, 1, 0, 0 if platen_kinematic else 1], dtype=np.int32)
            if not scene.has("servo_walls") and platen_kinematic:
                fc[:4] = 0
        return cls(
            scene=scene,
            bodies=bodies,
            positions=specimen.positions,
            orientations=quat,
            velocities=np.zeros((n, 3)),
            angular_velocities=np.zeros((n, 3)),
            wall_position=specimen.wall_position,
            wall_velocity=np.zeros(NWALLS),
            force_controlled=fc,
            grain_friction=scene.grain_friction if grain_friction is None else grain_friction,
            wall_friction=scene.wall_friction,
            wall_speed_limit=scene.triaxial.wall_speed_limit if wall_speed_limit is None else wall_speed_limit,
            wall_axes=wall_axes,
            symmetric_pairs=symmetric_pairs,
            device=device,
        )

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
        from nscd.model import BODY_FORCE_CONTROLLED, BODY_KINEMATIC, MATERIAL_GRAIN, ModelBuilder
        from nscd.state import State

        from coupling.sim import triaxial_kernels as TK

        mu, muw = self.grain_friction, self.wall_friction
        b = ModelBuilder(gravity=self.gravity, friction=np.array([[mu, muw], [muw, 0.0]]))
        mid = np.array(
            [
                0.5 * (wall_position[0] + wall_position[1]),
                0.5 * (wall_position[2] + wall_position[3]),
                0.5 * (wall_position[4] + wall_position[5]),
            ]
        )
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
                b.add_wall(
                    point=point,
                    normal=normal,
                    flags=BODY_FORCE_CONTROLLED,
                    mass=float(masses[w]),
                    dof_mask=mask,
                    velocity=vel_w,
                    key=-(w + 1),
                )
            else:
                b.add_wall(point=point, normal=normal, flags=BODY_KINEMATIC, velocity=vel_w, key=-(w + 1))
        t = self.bodies
        sph = t.is_sphere
        n = len(t)
        if n:
            ids = b.add_bodies(
                positions=pos,
                masses=t.mass,
                inertias=t.inertia,
                orientations=quat,
                velocities=vel,
                angular_velocities=avel,
                keys=t.ids,
            )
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
                b.add_shapes_convex(bodies=np.asarray(shape_body, dtype=np.int64), hulls=hulls, material=MATERIAL_GRAIN)
        self.model = b.finalize(self.device)
        self.state_in = State.from_model(self.model)
        self.state_out = State.from_model(self.model)
        cap = max(self.scene.nscd.contact_capacity_per_body * (n + NWALLS), 64)
        self.pipeline = CollisionPipeline(
            self.model, contact_capacity=cap * (4 if self.model.has_convex else 1), pair_capacity=cap
        )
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

        pre = [
            rec(
                TK.wall_load_kernel, NWALLS, [self._fc, self._axes, self._load, self._speed], [s_in.body_f, s_in.body_v]
            )
        ]
        post = []
        if self.symmetric_pairs.any():
            post.append(rec(TK.wall_pair_symmetry_kernel, 3, [self._sym, self._axes], [s_out.body_v]))
        post.append(
            rec(
                TK.wall_limit_kernel,
                NWALLS,
                [self._fc, self._axes, float(self.wall_speed_limit), s_out.body_q],
                [s_out.body_v, s_out.body_w, self._wpos, self._wvel],
            )
        )
        post.append(self._react.zero_)
        c = self.contacts
        post.append(
            rec(
                TK.wall_reaction_kernel,
                c.capacity,
                [self._axes, c.count, c.capacity, c.body_a, c.body_b, c.force],
                [self._react],
            )
        )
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
        add = dict(
            ids=[],
            parent=[],
            generation=[],
            radius=[],
            volume=[],
            mass=[],
            inertia=[],
            pieces=[],
            hulls=[],
            pos=[],
            quat=[],
        )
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
                    raise TypeError("replace_body children must be coupling.sim.new_body.NewBody")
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
                add["hulls"].append(
                    None if c.hulls is None or pcs is None else [(v, h) for (v, _f), h in zip(pcs, c.hulls)]
                )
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
            pieces=[p for p, k in zip(t.pieces, keep) if k] + add["pieces"],
            next_id=t.next_id,
            hulls=[h for h, k in zip(t.hulls, keep) if k] + add["hulls"],
        )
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
            "bodies": dict(
                bt,
                position=q[NWALLS:, :3],
                orientation=q[NWALLS:, 3:],
                velocity=v[NWALLS:],
                angular_velocity=w[NWALLS:],
            ),
            "shapes": shapes,
            "walls": {
                "axes": self.wall_axes.copy(),
                "position": self._wall_pos_np.copy(),
                "velocity": self._wall_vel_np.copy(),
                "body_q": q[:NWALLS],
                "body_v": v[:NWALLS],
                "force_controlled": self.force_controlled.copy(),
                "mass": self.wall_mass.copy(),
                "load": self._wall_loads.copy(),
                "speed": self._wall_speeds.copy(),
            },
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
        self._build(
            np.asarray(bd["position"], np.float64),
            np.asarray(bd["orientation"], np.float64),
            np.asarray(bd["velocity"], np.float64),
            np.asarray(bd["angular_velocity"], np.float64),
            np.asarray(wl["position"], np.float64),
            np.asarray(wl["velocity"], np.float64),
        )
        q = np.concatenate(
            [
                np.asarray(wl["body_q"], np.float32),
                np.concatenate([bd["position"], bd["orientation"]], axis=1).astype(np.float32),
            ]
        )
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
