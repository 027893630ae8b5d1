"""Specimen preparation: random packing without overlap, isotropic consolidation, HDF5 file.

1. :func:`coupling.sim.scene.grain_diameters` draws N diameters (mono, uniform, a list or a
   grading curve, :func:`coupling.sim.scene.grading_diameters`) from the seed.
2. :func:`coupling.sim.scene.estimate_box` sizes the box: the paper's 16 mm cross-section scaled with the solid
   volume, W = 16 mm · (V_s / V_s,paper)^(1/3), V_s,paper = 5000 · π/6 · (1 mm)³, height
   ``aspect`` · W (16.4/16 = 1.025 in the paper), at an expected consolidated packing
   fraction 0.625 (void ratio 0.6).
3. :func:`random_packing` places the grains by random sequential addition (uniform random
   centres, rejected on overlap with a cell grid, largest first) in a loose box of packing
   fraction ``initial_packing_fraction`` (over the region the centres can reach, the box less
   d_max in each direction) with the consolidated box's proportions.
4. :func:`consolidate` compresses the loose packing with five force-controlled frictionless
   walls (bottom fixed; ``specimen.fixed_bottom = false``: all six, which keeps the box's
   aspect; servo law in docs/triaxial.md) to σ3 until every wall-pair stress,
   averaged over the last ``output.interval_steps`` steps, is within ``stress_tolerance`` of
   σ3 and the system unbalanced force ratio is below ``unbalanced_tolerance``. The walls start
   at rest and the target stress ramps linearly from 0 to σ3 over the first
   ``min_consolidation_steps`` steps. The void ratio after every window is kept in
   :attr:`Specimen.void_ratio_history`.
5. :func:`save_specimen` / :func:`load_specimen` write and read the consolidated specimen
   (records layout, docs/records.md) so shear runs start from it.

Void ratio (docs/triaxial.md, "Specimen void ratio"). The grains have friction
``specimen.prep_friction`` (μ_prep) during consolidation: the documented way to set the void
ratio. μ_prep = 0 jams in an isostatic frictionless packing (contacts = 3 N + 5 wall
degrees of freedom, less 2–24 at N = 100–1000; contact gaps of nanometres) whose interior, two
diameters and more from the walls, is at random close packing (φ ≈ 0.63, e ≈ 0.59 at
N = 1000); a ten times slower wall (0.05 m/s) or a denser start (radii grown to φ = 0.52)
changed the whole-box e by under 0.01. What keeps small specimens loose is the wall zone:
the first layer against each rigid wall and the layering behind it, about two diameters
thick, so the whole-box void ratio of 100–1000 grains (0.70–0.94) is far above the interior
one. :meth:`Specimen.interior_void_ratio` measures the interior (core inset 1.5–2.5 d_max,
averaged over one layer spacing); :func:`wall_layer_fit` extrapolates whole-box void ratios to
the paper's 16 mm box. μ_prep > 0 jams the packing earlier and raises both.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coupling.sim.scene import estimate_box, grain_diameters, scene_to_dict, solid_volume
from coupling.sim.simulation import NWALLS, Simulation, specimen_bodies  # noqa: F401 (specimen_bodies: re-exported)
from geometry.checks import ConfigError

__all__ = [
    "random_packing",
    "Specimen",
    "consolidate",
    "save_specimen",
    "load_specimen",
    "prepare_specimen",
    "interior_void_ratio",
    "wall_layer_fit",
    "INTERIOR_INSETS",
]

_EXPECTED_PACKING_FRACTION = 0.625

#: insets (in d_max) of the cores whose solid fractions :func:`interior_void_ratio` averages: one
#: layer spacing (~0.9 d) from 1.5 d_max, past the first wall layer and the loose band behind
#: it; averaging over a layer spacing removes most of the layering oscillation of a single inset
INTERIOR_INSETS = (1.5, 1.75, 2.0, 2.25, 2.5)


def interior_void_ratio(
    positions, diameters, wall_position, *, insets=INTERIOR_INSETS, min_core: float = 2.0, points_per_axis: int = 40
) -> float:
    """Void ratio of a specimen's interior, away from the wall zone (dimensionless).

    For each inset a (in d_max) of ``insets`` the solid fraction φ_a of the core — the box
    [x−, x+] × [y−, y+] × [z−, z+] of ``wall_position`` shrunk by a·d_max on every face — is
    sampled with :func:`coupling.triaxial.measure.core_void_ratio`; cores narrower than ``min_core``
    d_max are left out (a 300-grain box, 6.2 d across, keeps the insets 1.5–2.0). Returns
    1/mean(φ_a) − 1, NaN when no core is wide enough (a box under 5 d_max across, e.g. 100
    grains of one size).
    """
    from coupling.triaxial.measure import core_void_ratio

    d = np.asarray(diameters, dtype=np.float64)
    r = 0.5 * d
    dm = float(d.max())
    w = np.asarray(wall_position, dtype=np.float64)
    lo, hi = w[0::2], w[1::2]
    phis = []
    for a in insets:
        if np.min(hi - lo) - 2.0 * a * dm < min_core * dm:
            continue
        e = core_void_ratio(positions, r, lo, hi, inset=a * dm, points_per_axis=points_per_axis)
        phis.append(1.0 / (1.0 + e))
    if not phis:
        return float("nan")
    return 1.0 / float(np.mean(phis)) - 1.0


def wall_layer_fit(widths, void_ratios, *, width: float = 16.0e-3) -> dict:
    """Least-squares wall-layer fit φ = φ∞ − k/W of whole-box void ratios against box width W (m).

    φ = 1/(1 + e). Returns ``phi_inf``, ``k`` (m), and ``void_ratio`` extrapolated to
    ``width`` (default the paper's 16 mm), ``void_ratio_inf`` (W → ∞). Needs two or more
    widths.
    """
    W = np.asarray(widths, dtype=np.float64)
    phi = 1.0 / (1.0 + np.asarray(void_ratios, dtype=np.float64))
    if W.size < 2 or np.unique(W).size < 2:
        raise ValueError("wall_layer_fit needs void ratios at two or more box widths")
    A = np.stack([np.ones_like(W), -1.0 / W], axis=1)
    (phi_inf, k), *_ = np.linalg.lstsq(A, phi, rcond=None)
    at = phi_inf - k / float(width)
    return {
        "phi_inf": float(phi_inf),
        "k": float(k),
        "void_ratio": float(1.0 / at - 1.0),
        "void_ratio_inf": float(1.0 / phi_inf - 1.0),
        "width": float(width),
    }


#: NSCD hull budget of a grain from a mesh file (vertices)
MESH_GRAIN_MAX_VERTICES = 32


def unit_grain_shape(path: str) -> tuple[np.ndarray, np.ndarray]:
    """The convex hull of a mesh file, at most :data:`MESH_GRAIN_MAX_VERTICES` vertices
    (``geometry.fragments.simplify_convex``), centred at its centroid, turned to its principal
    axes and scaled to an equivalent diameter of 1: ``(vertices, faces)``."""
    import trimesh

    from geometry.fragments import simplify_convex
    from geometry.mesh import load_mesh
    from geometry.properties import mass_properties

    mesh = load_mesh(path, key="specimen.grain_meshes[]")
    v = simplify_convex(np.asarray(mesh.convex_hull.vertices, np.float64), MESH_GRAIN_MAX_VERTICES)
    hull = trimesh.convex.convex_hull(v)
    mp = mass_properties(hull)
    d_eq = (6.0 * mp.volume / math.pi) ** (1.0 / 3.0)
    verts = (np.asarray(hull.vertices, np.float64) - mp.centroid) @ mp.principal_axes / d_eq
    return verts, np.asarray(hull.faces, np.int64)


def grain_shapes(cfg, diameters) -> list | None:
    """Per grain ``(vertices, faces)`` from ``specimen.grain_meshes`` (grain i: file i mod N,
    scaled to diameter i, the equivalent-volume diameter), or None without meshes."""
    if not cfg.grain_meshes:
        return None
    units = [unit_grain_shape(m) for m in cfg.grain_meshes]
    return [(units[i % len(units)][0] * float(d), units[i % len(units)][1].copy()) for i, d in enumerate(diameters)]


def _random_quaternions(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random unit quaternions (x, y, z, w), (n, 4)."""
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1)[:, None]


def random_packing(
    diameters: np.ndarray, box: np.ndarray, rng: np.random.Generator, *, max_tries_per_grain: int = 20000
) -> np.ndarray:
    """Centres (n, 3) of non-overlapping spheres in the box [0, box] by random sequential addition.

    Largest grains first; candidate centres uniform in [r, L − r], drawn in batches of 32 and
    checked (vectorised) against the grains in the 27 neighbouring cells of a grid of cell
    size d_max; the first candidate without overlap is kept. Raises :class:`ConfigError`
    naming ``specimen.initial_packing_fraction`` when a grain cannot be placed (the box is too
    dense for RSA, which jams near a packing fraction of 0.38).
    """
    d = np.asarray(diameters, dtype=np.float64)
    r = 0.5 * d
    box = np.asarray(box, dtype=np.float64)
    n = d.size
    order = np.argsort(-d, kind="stable")
    cell = float(d.max())
    dims = np.maximum((box // cell).astype(np.int64), 1)
    size = box / dims
    # occupancy: up to K grains per cell (a cell of size >= d_max holds at most 8 spheres of d_min ... K grows)
    K = 4
    occ = np.full((*(dims + 2), K), -1, dtype=np.int64)  # padded by one cell each side
    fill = np.zeros(tuple(dims + 2), dtype=np.int64)
    pos = np.full((n + 1, 3), 1e30)  # row n: a far-away dummy for empty slots
    rad = np.zeros(n + 1)
    offs = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int64)
    batch = 32
    for count, i in enumerate(order):
        ri = r[i]
        lo = np.full(3, ri)
        hi = box - ri
        if np.any(hi <= lo):
            raise ConfigError(f"grain of diameter {d[i]:.3g} m does not fit in the box {box} m")
        placed = False
        for _ in range(0, max_tries_per_grain, batch):
            cand = rng.uniform(lo, hi, size=(batch, 3))
            ci = np.minimum((cand // size).astype(np.int64), dims - 1) + 1
            nb = ci[:, None, :] + offs[None]  # (batch, 27, 3)
            js = occ[nb[..., 0], nb[..., 1], nb[..., 2]]  # (batch, 27, K)
            js = np.where(js < 0, n, js)
            dd = pos[js] - cand[:, None, None, :]
            clash = (np.einsum("bckx,bckx->bck", dd, dd) < (rad[js] + ri) ** 2).any(axis=(1, 2))
            free = np.nonzero(~clash)[0]
            if free.size:
                c = cand[free[0]]
                cc = ci[free[0]]
                pos[i] = c
                rad[i] = ri
                slot = fill[tuple(cc)]
                if slot >= K:
                    occ = np.concatenate([occ, np.full((*occ.shape[:3], K), -1, dtype=np.int64)], axis=3)
                    K *= 2
                occ[cc[0], cc[1], cc[2], slot] = i
                fill[tuple(cc)] += 1
                placed = True
                break
        if not placed:
            raise ConfigError(
                f"random packing: could not place grain {count + 1} of {n} without overlap; lower "
                f"specimen.initial_packing_fraction (allowed (0.01, 0.40], random sequential addition jams near 0.38)"
            )
    return pos[:n].copy()


@dataclass(kw_only=True)
class Specimen:
    """A packing of spheres between six walls: centres (n,3) m, diameters (n,) m, walls.

    ``wall_position`` (6,) are the wall plane coordinates x−, x+, y−, y+, z−, z+ (m);
    ``void_ratio`` e = V/V_s − 1 of the box; ``stress`` (3,) wall-pair stresses (Pa) at the
    end of consolidation; ``unbalanced`` the system unbalanced force ratio;
    ``void_ratio_history`` (k, 2) the step and whole-box void ratio after every averaging
    window of the consolidation (empty for a loose or loaded specimen without one).
    """

    positions: np.ndarray
    diameters: np.ndarray
    wall_position: np.ndarray
    orientations: np.ndarray | None = None
    void_ratio: float = float("nan")
    stress: np.ndarray | None = None
    unbalanced: float = float("nan")
    steps: int = 0
    prep_friction: float = 0.0
    sigma3: float = 0.0
    seed: int = 0
    wall_time: float = 0.0
    void_ratio_history: np.ndarray | None = None
    converged: bool = True  #: False: a budgeted consolidation stopped at its deadline
    #: the force-carrying contacts at the end of consolidation (``body_a``, ``body_b`` body
    #: ids, walls −1..−6; ``point``, ``normal``, ``force``): the shear's first snapshot (t = 0)
    #: records them; None for a specimen loaded from a file
    contacts: dict | None = None
    #: per grain: None (a sphere of its diameter) or ``(vertices (k,3) m, faces (m,3))`` of a
    #: convex polyhedron in its principal body frame about the centroid, of equal volume
    #: (``specimen.grain_meshes``: :func:`grain_shapes`)
    shapes: list | None = None

    @property
    def count(self) -> int:
        return int(self.diameters.size)

    def box_gaps(self) -> np.ndarray:
        w = self.wall_position
        return np.array([w[1] - w[0], w[3] - w[2], w[5] - w[4]])

    def box_volume(self) -> float:
        return float(np.prod(self.box_gaps()))

    def solid_volume(self) -> float:
        return solid_volume(self.diameters)

    def core_void_ratio(self) -> float:
        """Void ratio of the core, inset d_max from every wall (coupling.triaxial.measure.core_void_ratio)."""
        from coupling.triaxial.measure import core_void_ratio

        w = self.wall_position
        return core_void_ratio(
            self.positions, 0.5 * self.diameters, w[0::2], w[1::2], inset=float(self.diameters.max())
        )

    def interior_void_ratio(self) -> float:
        """Void ratio of the interior, cores inset 1.5–2.5 d_max (:func:`interior_void_ratio`)."""
        return interior_void_ratio(self.positions, self.diameters, self.wall_position)

    def summary(self) -> dict:
        return {
            "grains": self.count,
            "void_ratio": float(self.void_ratio),
            "core_void_ratio": float(self.core_void_ratio()),
            "interior_void_ratio": float(self.interior_void_ratio()),
            "box_m": [float(x) for x in self.box_gaps()],
            "stress_Pa": None if self.stress is None else [float(s) for s in self.stress],
            "unbalanced_force_ratio": float(self.unbalanced),
            "consolidation_steps": int(self.steps),
            "prep_friction": float(self.prep_friction),
            "sigma3_Pa": float(self.sigma3),
            "wall_time_s": float(self.wall_time),
        }


def loose_specimen(scene) -> Specimen:
    """Random loose packing of the scene's grains (no consolidation)."""
    cfg = scene.specimen
    rng = np.random.default_rng(scene.seed)
    d = grain_diameters(cfg, rng)
    w, h = estimate_box(cfg, scene.material, d)
    scale = (_EXPECTED_PACKING_FRACTION / cfg.initial_packing_fraction) ** (1.0 / 3.0)
    # the centres live in [r, L - r]: add d_max so the RSA density is that of the centre region
    shapes = grain_shapes(cfg, d)
    # polyhedral grains are placed by their bounding spheres, then turned at random
    place = d if shapes is None else np.array([2.0 * np.linalg.norm(v, axis=1).max() for v, _f in shapes])
    scale *= (np.sum(place**3) / np.sum(d**3)) ** (1.0 / 3.0)
    box = np.array([w, w, h]) * scale + place.max()
    pos = random_packing(place, box, rng)
    quat = None if shapes is None else _random_quaternions(d.size, rng)
    walls = np.array([0.0, box[0], 0.0, box[1], 0.0, box[2]])
    vs = solid_volume(d)
    return Specimen(
        positions=pos,
        diameters=d,
        wall_position=walls,
        void_ratio=float(np.prod(box)) / vs - 1.0,
        seed=scene.seed,
        sigma3=scene.triaxial.sigma3,
        prep_friction=cfg.prep_friction,
        orientations=quat,
        shapes=shapes,
    )


def consolidate(
    scene,
    specimen: Specimen,
    *,
    device=None,
    progress=False,
    deadline: float | None = None,
    iterations: int | None = None,
    on_step=None,
    on_window=None,
) -> Specimen:
    """Isotropic consolidation of ``specimen`` to σ3 (module docstring, step 4).

    ``deadline`` (a ``time.perf_counter()`` value): stop there and return the partly
    consolidated state with ``converged = False`` (a budgeted run) instead of running to
    ``specimen.max_consolidation_steps`` and raising; the agitation cycles run only when they
    fit in the time left at the step rate so far (else the converged state before them). ``iterations``: PGS sweeps per
    consolidation step (default ``nscd.iterations``). ``on_step(sim)`` is called after every
    step, ``on_window(sim, measure)`` after every averaging window (progress displays)."""
    from coupling.triaxial.protocol import ConsolidationProtocol

    t0 = time.perf_counter()
    cfg = scene.specimen
    shear_iterations = scene.nscd.iterations
    if iterations is not None:  # the solver reads the sweep count when the simulation is built
        scene.nscd.iterations = int(iterations)
    try:
        if cfg.fixed_bottom:
            sim = Simulation.from_specimen(
                scene, specimen, device=device, grain_friction=cfg.prep_friction, platen_kinematic=False
            )
        else:
            # all six walls force-controlled: the three pairs close alike and the box keeps its aspect
            sim = Simulation.from_specimen(
                scene,
                specimen,
                device=device,
                grain_friction=cfg.prep_friction,
                wall_speed_limit=cfg.consolidation_wall_speed,
                force_controlled=np.ones(NWALLS, dtype=np.int32),
            )
    finally:
        scene.nscd.iterations = shear_iterations
    proto = ConsolidationProtocol(scene, sim)
    window = int(scene.output.interval_steps)
    history = []
    last = {"m": None, "print": 0.0}
    from coupling.io.progress import ProgressLine

    line = ProgressLine("consolidation", enabled=bool(progress), every=1.0)

    def ok(m, min_steps):
        return (
            sim.step_index >= min_steps
            and m["stress_error"] <= cfg.stress_tolerance
            and m["unbalanced"] < cfg.unbalanced_tolerance
        )

    def relax(max_steps: int, min_steps: int) -> bool:
        """Steps until the window measure meets the criteria (True), max_steps or the deadline."""
        while sim.step_index < max_steps:
            proto.before_step()
            sim.step()
            proto.after_step()
            if on_step is not None:
                on_step(sim)
            if sim.step_index % window == 0:
                m = last["m"] = proto.window_measure()
                history.append((sim.step_index, m["void_ratio"]))
                if on_window is not None:
                    on_window(sim, m)
                line.update(
                    f"step {sim.step_index}: stress error {m['stress_error']:.3%}, "
                    f"unbalanced {m['unbalanced']:.3f}, e = {m['void_ratio']:.3f}"
                )
                if ok(m, min_steps):
                    return True
            if deadline is not None and time.perf_counter() >= deadline:
                if sim.step_index % window:  # judge the steps since the last full window too
                    m = last["m"] = proto.window_measure()
                    return ok(m, min_steps)
                return False
        return False

    done = relax(cfg.max_consolidation_steps, cfg.min_consolidation_steps)
    if done and cfg.agitation_cycles > 0:
        # agitation (tapping): random grain velocities at a reduced wall load let the packing
        # rearrange into a denser one; then back to σ3 and the same convergence test. With a
        # deadline, agitate only when its steps fit in the time left at the rate so far (a
        # half-agitated packing is worse than the converged one before it): else the
        # converged, unagitated state is returned
        agitation_steps = cfg.agitation_cycles * cfg.agitation_steps
        rate = (time.perf_counter() - t0) / max(sim.step_index, 1)
        if deadline is None or time.perf_counter() + agitation_steps * rate < deadline:
            _agitate(sim, proto, cfg, scene, np.random.default_rng([int(scene.seed), 7]))
            done = relax(cfg.max_consolidation_steps + agitation_steps, 0)
        else:
            line.note(f"{agitation_steps} agitation steps would pass the deadline; left out")
    line.close()
    m = last["m"]
    if m is None:
        m = proto.window_measure()
    # else: m is the last window's measure (the one the convergence test judged); a second
    # window_measure() here would average no steps and return the last step's reactions
    timed_out = deadline is not None and time.perf_counter() >= deadline
    if not done and not timed_out:
        # a wall of areal mass m_w under sigma3 alone moves one diameter d in sqrt(2 d m_w / sigma3)
        t = scene.triaxial
        per_d = math.sqrt(2.0 * cfg.d_max_effective * t.wall_density * t.wall_thickness / t.sigma3) / scene.nscd.dt
        raise ConfigError(
            f"consolidation did not converge in specimen.max_consolidation_steps = {cfg.max_consolidation_steps} "
            f"steps: stress error {m['stress_error']:.3%} (tolerance {cfg.stress_tolerance:.1%}), unbalanced force "
            f"ratio {m['unbalanced']:.3f} (tolerance {cfg.unbalanced_tolerance}); at triaxial.sigma3 = {t.sigma3:g} Pa "
            f"a wall needs about {per_d:.0f} steps to move one grain diameter: raise "
            f"specimen.max_consolidation_steps or triaxial.sigma3"
        )
    pos, quat = sim.grain_poses()
    contacts = None
    if sim.step_index > 0:
        c = sim.contacts_numpy()
        keys = sim.model.body_key
        f = np.asarray(c["force"])
        live = np.linalg.norm(f.reshape(-1, 3), axis=1) > 0
        contacts = {
            "body_a": keys[c["body_a"]][live],
            "body_b": keys[c["body_b"]][live],
            "point": np.asarray(c["point"])[live],
            "normal": np.asarray(c["normal"])[live],
            "force": f[live],
        }
    return Specimen(
        positions=pos,
        orientations=quat,
        diameters=specimen.diameters.copy(),
        contacts=contacts,
        shapes=specimen.shapes,
        wall_position=sim.wall_positions(),
        void_ratio=m["void_ratio"],
        stress=np.asarray(m["stress"]),
        unbalanced=m["unbalanced"],
        steps=sim.step_index,
        prep_friction=cfg.prep_friction,
        sigma3=scene.triaxial.sigma3,
        seed=scene.seed,
        wall_time=time.perf_counter() - t0,
        void_ratio_history=np.asarray(history, dtype=np.float64).reshape(-1, 2),
        converged=bool(done),
    )


def _agitate(sim, proto, cfg, scene, rng: np.random.Generator) -> None:
    """``specimen.agitation_cycles`` cycles: every grain gets a random velocity (isotropic
    Gaussian, rms ``agitation_speed`` m/s), then ``agitation_steps`` steps with every
    force-controlled wall loaded at ``agitation_stress_fraction`` · σ3."""
    n = len(sim.bodies)
    sigma = float(cfg.agitation_speed) / math.sqrt(3.0)
    load = float(cfg.agitation_stress_fraction) * float(scene.triaxial.sigma3)
    for _ in range(int(cfg.agitation_cycles)):
        v = sim.state_in.body_v.numpy().copy()
        v[NWALLS : NWALLS + n] = rng.normal(0.0, sigma, size=(n, 3))
        sim.state_in.body_v.assign(v)
        for _ in range(int(cfg.agitation_steps)):
            sim.set_wall_loads(load * np.repeat(sim.wall_areas(), 2))
            sim.set_wall_velocities(np.zeros(NWALLS))
            sim.step()
            proto.after_step()
    proto.window_measure()  # drop the agitation steps from the next averaging window


def save_specimen(path: str | Path, specimen: Specimen, *, scene=None) -> Path:
    """Write the specimen to HDF5 (group ``/specimen``, docs/records.md)."""
    import h5py
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        g = f.create_group("specimen")
        g["positions"] = specimen.positions
        g["diameters"] = specimen.diameters
        g["wall_position"] = specimen.wall_position
        if specimen.orientations is not None:
            g["orientations"] = specimen.orientations
        if specimen.stress is not None:
            g["stress"] = specimen.stress
        if specimen.void_ratio_history is not None:
            g["void_ratio_history"] = specimen.void_ratio_history
        if specimen.shapes:  # polyhedral grains: flattened vertex and face tables (-1 counts: a sphere)
            vs = [np.zeros((0, 3)) if sh is None else np.asarray(sh[0]) for sh in specimen.shapes]
            fs = [np.zeros((0, 3), np.int64) if sh is None else np.asarray(sh[1]) for sh in specimen.shapes]
            g["shape_vertex_count"] = np.array([-1 if sh is None else len(v) for sh, v in zip(specimen.shapes, vs)])
            g["shape_face_count"] = np.array([len(f) for f in fs])
            g["shape_vertices"] = np.concatenate(vs)
            g["shape_faces"] = np.concatenate(fs).astype(np.int64)
        for k in ("void_ratio", "unbalanced", "steps", "prep_friction", "sigma3", "seed", "wall_time"):
            g.attrs[k] = getattr(specimen, k)
        if scene is not None:
            f.attrs["scene_json"] = json.dumps(scene_to_dict(scene))
    return path


def load_specimen(path: str | Path) -> Specimen:
    """Read a specimen written by :func:`save_specimen`; a missing file or group names the file."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"specimen.file = {str(path)!r} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"specimen.file = {str(path)!r} is not a readable HDF5 specimen file ({first})") from None
    with f:
        if "specimen" not in f:
            raise ConfigError(f"specimen.file = {str(path)!r} has no /specimen group (write it with pdnscd run)")
        g = f["specimen"]
        kw = {k: g.attrs[k].item() if hasattr(g.attrs[k], "item") else g.attrs[k] for k in g.attrs}
        if "shape_vertex_count" in g:
            vc, fc = g["shape_vertex_count"][()], g["shape_face_count"][()]
            V, F = g["shape_vertices"][()], g["shape_faces"][()]
            vo = np.concatenate([[0], np.cumsum(np.maximum(vc, 0))])
            fo = np.concatenate([[0], np.cumsum(fc)])
            kw["shapes"] = [None if vc[i] < 0 else (V[vo[i] : vo[i + 1]], F[fo[i] : fo[i + 1]]) for i in range(vc.size)]
        return Specimen(
            positions=g["positions"][()],
            diameters=g["diameters"][()],
            wall_position=g["wall_position"][()],
            orientations=g["orientations"][()] if "orientations" in g else None,
            stress=g["stress"][()] if "stress" in g else None,
            void_ratio_history=g["void_ratio_history"][()] if "void_ratio_history" in g else None,
            **kw,
        )


def prepare_specimen(scene, *, out_dir=None, device=None, progress=False) -> Specimen:
    """The scene's consolidated specimen: loaded from ``specimen.file`` when given, else
    placed at random and consolidated (and saved to ``out_dir/specimen.h5`` when given)."""
    if scene.specimen.file:
        sp = load_specimen(scene.specimen.file)
        if sp.count != scene.specimen.count:
            raise ConfigError(
                f"specimen.file {scene.specimen.file!r} holds {sp.count} grains but specimen.count = "
                f"{scene.specimen.count}"
            )
        return sp
    sp = consolidate(scene, loose_specimen(scene), device=device, progress=progress)
    if out_dir is not None:
        save_specimen(Path(out_dir) / "specimen.h5", sp, scene=scene)
    return sp
