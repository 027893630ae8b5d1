"""What one run recorded, as the figures and the validation read it, and its measures.

:class:`RunData` holds what one run recorded (time series, body and contact snapshots,
breakage events) as numpy arrays; :func:`read_run` (also :meth:`RunData.from_path`) reads a
record written by :mod:`coupling.io.records`. :func:`snapshot_measures` gives every
per-snapshot measure of the paper and :func:`run_summary` the summary numbers of one run
(``runs.csv`` of ``pdnscd figures``). All measures come from :mod:`coupling.post.analysis`;
nothing here re-runs physics or draws.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coupling.post import analysis as an

__all__ = [
    "MissingData",
    "Snapshot",
    "Events",
    "RunData",
    "read_run",
    "find_runs",
    "is_run_record",
    "snapshot_measures",
    "fractal_fit",
    "final_fractal_dimension",
    "run_summary",
    "ULTIMATE_STRAIN",
]

#: strain from which the paper averages "ultimate state" values (Fig. 3, 17, 18b)
ULTIMATE_STRAIN = 0.40
#: size-group edges for Fig. 10 as fractions of the initial grain diameter (paper, 1 mm:
#: < 0.25 mm non-crushable, 0.25-0.5, 0.5-0.9 medium, >= 0.9 original-sized)
SIZE_GROUP_FRACTIONS = (0.0, 0.25, 0.5, 0.9, np.inf)


class MissingData(Exception):
    """The records hold no data for a figure (e.g. an NC run has no breakage events)."""


# ---------------------------------------------------------------------------
# Run data
# ---------------------------------------------------------------------------


@dataclass
class Snapshot:
    """Grains and (optionally) contacts at one instant.

    Per grain: ``body_id``, ``parent_id`` (−1 for grains of the initial packing),
    ``generation`` (0 original), ``volume`` (m³), ``principal_sizes`` (n, 3, m),
    ``sphericity`` (eq. 13), ``position`` (n, 3, m, centroid); ``step`` the NSCD step. Per contact point (world
    frame): ``contact_a``, ``contact_b`` (body ids; ids not among the grains are walls),
    ``normal`` (unit, a → b), ``force`` (N, on b from a), ``point`` (m). ``box_volume``
    is the specimen volume V of eq. 15 (m³).
    """

    strain: float
    time: float
    body_id: np.ndarray
    parent_id: np.ndarray
    generation: np.ndarray
    volume: np.ndarray
    principal_sizes: np.ndarray
    sphericity: np.ndarray
    position: np.ndarray | None = None
    contact_a: np.ndarray | None = None
    contact_b: np.ndarray | None = None
    normal: np.ndarray | None = None
    force: np.ndarray | None = None
    point: np.ndarray | None = None
    box_volume: float = float("nan")
    fines_volume: float = 0.0
    step: int = -1
    held: bool = False  #: taken while the platen was held (its series row's ``held`` flag)
    _pairs: tuple | None = field(default=None, repr=False)

    @property
    def has_contacts(self) -> bool:
        return self.contact_a is not None and self.force is not None and len(self.contact_a) > 0

    @property
    def original_ids(self) -> np.ndarray:
        return self.body_id[self.generation == 0]

    @property
    def child_ids(self) -> np.ndarray:
        return self.body_id[self.generation > 0]

    def grain_pairs(self):
        """Force-carrying grain-grain contacts, one per body pair (manifold points merged).

        Returns ``(a, b, normal, force, normal_force, branch)``; the branch vector joins
        the centroids when positions were recorded, else it is NaN.
        """
        if self._pairs is not None:
            return self._pairs
        if not self.has_contacts:
            raise MissingData("snapshot has no contacts (scene effect 'contact_output' off)")
        a, b = np.asarray(self.contact_a), np.asarray(self.contact_b)
        grain = np.isin(a, self.body_id) & np.isin(b, self.body_id)
        pa, pb, n, f, _ = an.merge_contact_points(a[grain], b[grain], self.normal[grain], self.force[grain])
        fn = np.einsum("ij,ij->i", f, n)
        keep = fn > 0.0
        pa, pb, n, f, fn = pa[keep], pb[keep], n[keep], f[keep], fn[keep]
        if self.position is not None:
            order = np.argsort(self.body_id)
            ia = order[np.searchsorted(self.body_id[order], pa)]
            ib = order[np.searchsorted(self.body_id[order], pb)]
            branch = self.position[ib] - self.position[ia]
        else:
            branch = np.full_like(f, np.nan)
        self._pairs = (pa, pb, n, f, fn, branch)
        return self._pairs

    def wall_terms(self):
        """Grain-wall contact points as boundary terms of eq. 15.

        Returns ``(grain_id, force_on_grain, branch, normal_force)`` with the branch from
        the contact point to the grain's centroid (so Σ f ⊗ d over these plus the grain
        pairs is the Christoffersen stress of the whole specimen, walls included).
        """
        if not self.has_contacts or self.position is None:
            raise MissingData("snapshot has no contacts or positions")
        a, b = np.asarray(self.contact_a), np.asarray(self.contact_b)
        ga, gb = np.isin(a, self.body_id), np.isin(b, self.body_id)
        on_b, on_a = gb & ~ga, ga & ~gb
        grain = np.concatenate([b[on_b], a[on_a]])
        force = np.concatenate([self.force[on_b], -self.force[on_a]])
        normal = np.concatenate([self.normal[on_b], -self.normal[on_a]])
        point = np.concatenate([self.point[on_b], self.point[on_a]])
        order = np.argsort(self.body_id)
        rows = order[np.searchsorted(self.body_id[order], grain)]
        branch = self.position[rows] - point
        return grain, force, branch, np.einsum("ij,ij->i", force, normal)


@dataclass
class Events:
    """Breakage events: ``time`` (s), ``strain`` (ε1), ``parent`` id, ``parent_volume`` (m³),
    ``n_children`` (child bodies, fines excluded), ``fines_volume`` (m³)."""

    time: np.ndarray
    strain: np.ndarray
    parent: np.ndarray
    parent_volume: np.ndarray
    n_children: np.ndarray
    fines_volume: np.ndarray

    def __len__(self):
        return int(np.size(self.strain))


@dataclass
class RunData:
    """One run's records: scene parameters, time series, snapshots, events.

    ``series`` keys: ``time`` (s), ``axial_strain`` ε1, ``volumetric_strain`` εv
    (eq. 11-12, contraction positive), ``sigma1``, ``sigma2``, ``sigma3`` (Pa, from the
    walls, compression positive), ``b``; optional ``held`` (nonzero: a row recorded while the
    platen was held, left out of φ_m, η and their peaks and means).
    """

    name: str
    b: float
    sigma3: float
    crushable: bool
    series: dict
    snapshots: list
    events: Events | None = None
    friction: float = 0.3
    source: str = ""
    #: why the run is incomplete ("" for a finished run): killed, or stopped before its target strain
    partial: str = ""

    @property
    def label(self) -> str:
        tag = "" if self.crushable else " NC"
        return f"b={self.b:g}, σ3={self.sigma3 / 1e6:g} MPa{tag}" + (" (partial)" if self.partial else "")

    @property
    def initial_diameter(self) -> float:
        s0 = self.snapshots[0]
        return float(np.mean(an.equivalent_diameter(s0.volume)))

    @classmethod
    def from_path(cls, path) -> "RunData":
        """Read one run record (HDF5 written by :mod:`coupling.io.records`, docs/records.md)."""
        return read_run(path)


#: accepted names of each time series in ``/series`` (first present wins)
SERIES_ALIASES = {
    "time": ("time",),
    "axial_strain": ("eps1", "axial_strain", "epsilon1", "strain_axial"),
    # εv with the removed fines put back first (docs/coupling.md), raw ln(V0/V) in older records
    "volumetric_strain": ("eps_v_corrected", "eps_v", "volumetric_strain", "epsv", "strain_volumetric"),
    "sigma1": ("sigma1", "s1", "stress_z", "sigma_z"),
    "sigma2": ("sigma2", "s2", "stress_y", "sigma_y"),
    "sigma3": ("sigma3", "s3", "stress_x", "sigma_x"),
    "b": ("b", "b_value"),
    "Zm": ("Zm",),
}
#: accepted names of the breakage-event columns in ``/events/<table>``
EVENT_ALIASES = {
    "time": ("time",),
    "strain": ("eps1", "axial_strain", "strain"),
    "parent": ("parent", "parent_id"),
    "parent_volume": ("parent_volume",),
    "n_children": ("n_children", "children"),
    "fines_volume": ("fines_volume", "fines"),
}


def _pick(table: dict, aliases, what: str, source, *, required=True):
    for name in aliases:
        if name in table:
            return np.asarray(table[name])
    if required:
        raise MissingData(f"{source}: no {what} (looked for {list(aliases)}; have {sorted(table)})")
    return None


def _box_volume(walls) -> float:
    if walls is None or "position" not in walls:
        return float("nan")
    w = np.asarray(walls["position"], float)
    if w.shape == (6,):
        gaps = w[1::2] - w[0::2]
    elif w.shape == (6, 3):
        gaps = np.array([w[1, 0] - w[0, 0], w[3, 1] - w[2, 1], w[5, 2] - w[4, 2]])
    else:
        return float("nan")
    return float(np.prod(np.abs(gaps)))


def _shape_measures_of_bodies(bodies: dict, shapes: dict | None):
    """Principal-axis sizes (n, 3) and sphericity (eq. 13) of every recorded body.

    Taken from ``bodies/principal_sizes`` and ``bodies/sphericity`` when recorded; otherwise
    spheres (no convex piece) get 2r and Ψ = 1, and a polyhedral body gets the extents of
    its vertices along the principal axes of its inertia tensor (of the vertex covariance
    when no inertia is recorded) and Ψ = (36π V²)^(1/3)/A with V the volume of its pieces and
    A the area of its faces for
    a single convex piece (exact), or of the convex hull of all its piece vertices for a
    compound (an upper bound on Ψ: inner faces cannot be told apart here). Vectorised
    over bodies: 80 000 fragments take well under a second.
    """
    ids = np.asarray(bodies["id"])
    n = ids.size
    if "principal_sizes" in bodies and "sphericity" in bodies:
        return np.asarray(bodies["principal_sizes"], float).reshape(n, 3), np.asarray(bodies["sphericity"], float)
    radius = np.asarray(bodies.get("radius", np.zeros(n)), float)
    sizes = np.repeat(2.0 * radius[:, None], 3, axis=1)
    sph = np.ones(n)
    if not (shapes and "piece_body" in shapes and len(shapes["piece_body"])):
        return sizes, sph
    piece_body = np.asarray(shapes["piece_body"], np.int64)  # row in the body table (BodyTable.to_dict)
    vstart = np.asarray(shapes["vertex_start"], np.int64)
    vcount = np.asarray(shapes["vertex_count"], np.int64)
    verts = np.asarray(shapes["vertices"], float).reshape(-1, 3)
    ok = (piece_body >= 0) & (piece_body < n)
    rows = np.unique(piece_body[ok])
    # principal axes: of the inertia tensor (vectorised over bodies), else of the vertex covariance
    v_piece = np.repeat(np.arange(piece_body.size), vcount)
    v_idx = np.arange(vcount.sum()) - np.repeat(np.cumsum(vcount) - vcount, vcount) + np.repeat(vstart, vcount)
    keep_v = ok[v_piece]
    v_body, vv = piece_body[v_piece][keep_v], verts[v_idx[keep_v]]
    if "inertia" in bodies:
        axes = np.linalg.eigh(np.asarray(bodies["inertia"], float).reshape(n, 3, 3))[1]
    else:
        cnt = np.bincount(v_body, minlength=n).astype(float)
        mean = np.stack([np.bincount(v_body, weights=vv[:, k], minlength=n) for k in range(3)], axis=1)
        mean /= np.maximum(cnt, 1.0)[:, None]
        dv = vv - mean[v_body]
        cov = np.zeros((n, 3, 3))
        np.add.at(cov, v_body, dv[:, :, None] * dv[:, None, :])
        axes = np.linalg.eigh(cov + 1e-30 * np.eye(3))[1]
    proj = np.einsum("vi,vij->vj", vv, axes[v_body])
    order = np.argsort(v_body, kind="stable")
    vb, proj = v_body[order], proj[order]
    first = np.flatnonzero(np.r_[True, vb[1:] != vb[:-1]]) if vb.size else np.zeros(0, np.int64)
    extent = (
        np.maximum.reduceat(proj, first, axis=0) - np.minimum.reduceat(proj, first, axis=0)
        if vb.size
        else np.zeros((0, 3))
    )
    sizes[vb[first]] = np.sort(extent, axis=1)
    # surface area A: the triangle areas of a single convex piece; the convex hull of all piece
    # vertices for a compound (its inner faces cannot be told apart here). Volume V: that of the
    # polyhedral pieces themselves (the body's recorded volume is the PD material volume, which
    # the hull geometry need not match), so Ψ describes the shape that is simulated.
    pieces_per_body = np.bincount(piece_body[ok], minlength=n)
    area = np.full(n, np.nan)
    geo_volume = np.full(n, np.nan)
    if "faces" in shapes and "face_start" in shapes:
        fcount = np.asarray(shapes["face_count"], np.int64)
        faces = np.asarray(shapes["faces"], np.int64).reshape(-1, 3)
        f_piece = np.repeat(np.arange(piece_body.size), fcount)
        tri = verts[faces + vstart[f_piece][:, None]]
        a_tri = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        v_tri = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
        v_piece = np.abs(np.bincount(f_piece, weights=v_tri, minlength=piece_body.size))
        geo_volume = np.bincount(piece_body[ok], weights=v_piece[ok], minlength=n)
        single = ok[f_piece] & (pieces_per_body[np.clip(piece_body[f_piece], 0, n - 1)] == 1)
        area_s = np.bincount(piece_body[f_piece][single], weights=a_tri[single], minlength=n)
        one = pieces_per_body == 1
        area[one] = area_s[one]
    need_hull = [i for i in rows if not np.isfinite(area[i]) or area[i] <= 0]
    if need_hull:
        from scipy.spatial import ConvexHull

        for i in need_hull:
            pts = vv[v_body == i]
            if pts.shape[0] >= 4:
                area[i] = ConvexHull(pts).area
            if not (np.isfinite(geo_volume[i]) and geo_volume[i] > 0):
                vol = 0.0
                for k in np.flatnonzero(piece_body == i):
                    piece = verts[vstart[k] : vstart[k] + vcount[k]]
                    vol += ConvexHull(piece).volume if piece.shape[0] >= 4 else 0.0
                geo_volume[i] = vol
    good = np.isfinite(area) & (area > 0) & np.isfinite(geo_volume) & (geo_volume > 0)
    sph[good] = np.minimum((36.0 * np.pi * geo_volume[good] ** 2) ** (1.0 / 3.0) / area[good], 1.0)
    return sizes, sph


def read_run(path) -> RunData:
    """A :class:`RunData` from one records file (``coupling.io.records`` layout)."""
    import h5py

    from coupling.io import records

    path = Path(path)
    with h5py.File(path, "r") as f:
        fmt = f.attrs.get("format")
        summary = json.loads(f.attrs["summary_json"]) if "summary_json" in f.attrs else None
    if fmt != records.FORMAT:
        raise MissingData(f"{path}: not a run record (format {fmt!r}, expected {records.FORMAT!r})")
    scene = records.read_scene_dict(path)
    tri = scene.get("triaxial", {})
    effects = scene.get("effects", [])
    raw = records.read_series(path)
    series = {k: _pick(raw, al, k, path, required=(k not in ("b", "Zm"))) for k, al in SERIES_ALIASES.items()}
    if series["Zm"] is None:
        del series["Zm"]  # older records: Fig. 13 from the snapshots
    if series["b"] is None:
        s = series
        with np.errstate(invalid="ignore", divide="ignore"):
            series["b"] = (s["sigma2"] - s["sigma3"]) / (s["sigma1"] - s["sigma3"])
    eps = np.asarray(series["axial_strain"], float)
    # rows recorded while the platen was held (docs/records.md): kept, drawn apart, out of φ_m/η
    series["held"] = np.asarray(raw["held"], float) if "held" in raw else np.zeros(eps.size)
    snaps = []
    for step in records.list_snapshots(path):
        d = records.read_snapshot(path, step)
        at = d.get("attrs", {})
        bodies = d["bodies"]
        row = int(at.get("series_rows", 0)) - 1
        # a snapshot written before the first series row is the start of shear: ε1 = 0
        strain = float(eps[row]) if 0 <= row < eps.size else (0.0 if row < 0 else float("nan"))
        sizes, sph = _shape_measures_of_bodies(bodies, d.get("shapes") or bodies.get("shapes"))
        ids = np.asarray(bodies["id"], np.int64)
        gen = np.asarray(bodies.get("generation", np.zeros(ids.size)), np.int64)
        parent = np.asarray(bodies.get("parent", np.full(ids.size, -1)), np.int64)
        c = d.get("contacts") or {}
        snap = Snapshot(
            strain=strain,
            time=float(at.get("time", np.nan)),
            body_id=ids,
            parent_id=parent,
            generation=gen,
            volume=np.asarray(bodies["volume"], float),
            principal_sizes=sizes,
            sphericity=sph,
            position=np.asarray(bodies["position"], float).reshape(-1, 3),
            box_volume=_box_volume(d.get("walls")),
            fines_volume=float(at.get("fines_volume", 0.0)),
            step=int(step),
            held=bool(0 <= row < eps.size and series["held"][row] > 0),
        )
        if "body_a" in c and "force" in c:
            snap.contact_a = np.asarray(c["body_a"], np.int64)
            snap.contact_b = np.asarray(c["body_b"], np.int64)
            snap.normal = np.asarray(c["normal"], float).reshape(-1, 3)
            snap.force = np.asarray(c["force"], float).reshape(-1, 3)
            snap.point = np.asarray(c.get("point", np.zeros_like(snap.force)), float).reshape(-1, 3)
        snaps.append(snap)
    if not snaps:
        raise MissingData(f"{path}: no snapshots")
    events = None
    with h5py.File(path, "r") as f:
        tables = {}
        for name, g in f["events"].items() if "events" in f else []:
            rows = int(g.attrs.get("rows", min((g[k].shape[0] for k in g), default=0)))
            tables[name] = {k: g[k][:rows] for k in g}  # rows: valid length after a resume rewind
    for name, tab in sorted(tables.items(), key=lambda kv: kv[0] != "breakage"):
        if "parent" not in tab and "parent_id" not in tab:
            continue
        ch = _pick(tab, EVENT_ALIASES["n_children"], "children", path)
        if ch.dtype.kind in "OSU":  # JSON lists of child ids
            ch = np.array([len(json.loads(v.decode() if isinstance(v, bytes) else v)) for v in ch])
        t_ev = _pick(tab, EVENT_ALIASES["time"], "event time", path)
        s_ev = _pick(tab, EVENT_ALIASES["strain"], "event strain", path, required=False)
        if s_ev is None:
            s_ev = np.interp(t_ev, series["time"], eps)
        fines = _pick(tab, EVENT_ALIASES["fines_volume"], "fines", path, required=False)
        parent = _pick(tab, EVENT_ALIASES["parent"], "parent", path).astype(np.int64)
        pvol = _pick(tab, EVENT_ALIASES["parent_volume"], "parent volume", path, required=False)
        if pvol is None:  # body ids are never reused: a parent's volume is that of its last snapshot
            vol_of = {}
            for sn in snaps:
                vol_of.update(zip(sn.body_id.tolist(), sn.volume.tolist()))
            pvol = np.array([vol_of.get(int(i), np.nan) for i in parent])
        events = Events(
            time=np.asarray(t_ev, float),
            strain=np.asarray(s_ev, float),
            parent=parent,
            parent_volume=np.asarray(pvol, float),
            n_children=np.asarray(ch, float),
            fines_volume=np.zeros(len(t_ev)) if fines is None else np.asarray(fines, float),
        )
        break
    if events is not None:
        # fines removed up to each snapshot (for mass-conserving gradings)
        for s in snaps:
            if not s.fines_volume:
                s.fines_volume = float(events.fines_volume[events.time <= s.time + 1e-12].sum())
    target = float(tri.get("target_strain", np.nan))
    reached = float(np.nanmax(eps)) if eps.size else 0.0
    if summary is None:
        partial = f"no final summary (killed or still running) at ε1 = {reached:.2%} of {target:.2%}"
    elif not summary.get("finished", False):
        partial = f"stopped ({summary.get('stopped')}) at ε1 = {reached:.2%} of {target:.2%}"
    else:
        partial = ""
    return RunData(
        name=str(scene.get("name", path.stem)),
        b=float(tri.get("b", np.nan)),
        sigma3=float(tri.get("sigma3", np.nan)),
        crushable="crushing" in effects,
        series={k: np.asarray(v, float) for k, v in series.items()},
        snapshots=snaps,
        events=events,
        friction=float(scene.get("material", {}).get("friction", 0.3)),
        source=str(path),
        partial=partial,
    )


def is_run_record(path) -> bool:
    """Whether ``path`` is an HDF5 run record of :mod:`coupling.io.records` (its format attribute)."""
    import h5py

    from coupling.io import records

    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == records.FORMAT
    except OSError:
        return False


def find_runs(path) -> list:
    """Record files of one run (a ``.h5`` file or a directory holding one) or of a sweep
    (a directory of case subdirectories, found by globbing ``*/**/*.h5``)."""
    path = Path(path)
    if path.is_file():
        return [path]
    direct = sorted(path.glob("*.h5"))
    nested = sorted(p for p in path.glob("*/**/*.h5"))
    return direct + [p for p in nested if p not in direct]


# ---------------------------------------------------------------------------
# Per-snapshot measures
# ---------------------------------------------------------------------------


def _zm_of_snapshot(snap: Snapshot, a, b):
    """Z_m (eq. 14) as the run records it (coupling.triaxial.measure.mechanical_coordination_number):
    force-carrying grain pairs ``a, b`` plus one contact per grain-wall pair, walls holding grains."""
    ca, cb = np.asarray(snap.contact_a), np.asarray(snap.contact_b)
    fn = np.linalg.norm(np.asarray(snap.force, float).reshape(-1, 3), axis=1)
    ga, gb = np.isin(ca, snap.body_id), np.isin(cb, snap.body_id)
    wall = (ga ^ gb) & (fn > 1e-9 * (fn.max() if fn.size else 0.0))
    g = np.where(ga, ca, cb)[wall]
    w = np.where(ga, cb, ca)[wall]
    wp = np.unique(np.stack([g, w], axis=1), axis=0) if g.size else np.zeros((0, 2), np.int64)
    return an.mechanical_coordination(
        snap.body_id,
        np.concatenate([np.asarray(a, np.int64), wp[:, 0]]),
        np.concatenate([np.asarray(b, np.int64), wp[:, 1]]),
        count_walls=True,
    )


def snapshot_measures(run: RunData, snap: Snapshot) -> dict:
    """Every per-snapshot measure of the paper for one snapshot (NaN where data lack)."""
    out = {"strain": snap.strain, "n_grains": int(snap.body_id.size)}
    d_sieve = an.sieve_size(snap.principal_sizes)
    s0 = run.snapshots[0]
    out["hardin"] = an.hardin_breakage(
        an.sieve_size(s0.principal_sizes), s0.volume, d_sieve, snap.volume, fines_volume=snap.fines_volume
    )
    if not snap.has_contacts:
        return out
    a, b, n, f, fn, branch = snap.grain_pairs()
    if fn.size == 0:
        return out
    out["Z_m"], out["N_c"], out["N_p"] = _zm_of_snapshot(snap, a, b)
    net = an.strong_weak_networks(fn, a, b, original_ids=snap.original_ids, child_ids=snap.child_ids)
    out.update(
        mean_force=net.mean_force,
        strong_share=net.strong_share,
        weak_share=net.weak_share,
        strong_mean_force=net.strong_mean_force,
        weak_mean_force=net.weak_mean_force,
    )
    for g in an.GROUPS:
        out[f"N_{g}/N_T"] = net.particles[g] / net.particles_total if net.particles_total else np.nan
    u = an.friction_utilisation(f, n, run.friction) if run.friction > 0 else np.full(fn.size, np.nan)
    out["friction_utilisation_mean"] = float(np.nanmean(u)) if np.isfinite(u).any() else float("nan")
    out["A_c"] = an.fabric_anisotropy(n)
    strong = fn > fn.mean()
    # the strong network's contact normal anisotropy (eq. 18 over contacts above the mean force; Fig. 16)
    out["A_c_strong"] = an.fabric_anisotropy(n[strong]) if strong.sum() >= 2 else float("nan")
    out["A_f"] = an.force_fabric_anisotropy(n, fn)
    labels = an.contact_groups(a, b, fn, snap.original_ids)
    fab = an.fabric_decomposition(n, labels)
    a_tot = an.deviatoric_anisotropy(an.fabric_tensor(n))
    for g in an.GROUPS:
        out[f"A_c_{g}"] = an.projected_deviator(fab[g][1], a_tot)
    if np.isfinite(branch).all() and np.isfinite(snap.box_volume) and snap.point is not None:
        # eq. 19 over grain pairs plus the grain-wall boundary terms (grouped by the grain:
        # original or child; strong when above the mean grain-grain normal force)
        wg, wf, wd, wfn = snap.wall_terms()
        wall_orig = np.isin(wg, snap.original_ids)
        wall_labels = np.where(wall_orig, "o", "c").astype(object) + np.where(wfn > fn.mean(), "s", "w").astype(object)
        parts = an.stress_decomposition(
            np.concatenate([f, wf]),
            np.concatenate([branch, wd]),
            snap.box_volume,
            np.concatenate([labels, wall_labels.astype("<U2")]),
        )
        out["sigma_contact"] = parts["total"]
        total = 0.5 * (parts["total"] + parts["total"].T)
        p, q = an.tensor_invariants(total)
        w, v = np.linalg.eigh(total)
        e1 = v[:, -1]
        out.update(p_contact=p, q_contact=q, sigma1_contact=float(w[-1]))
        for g in an.GROUPS:
            out[f"q_{g}/p"] = an.projected_deviator(parts[g], total) / p
            sg = 0.5 * (parts[g] + parts[g].T)
            out[f"sigma1_{g}"] = float(e1 @ sg @ e1)
    edges = np.asarray(SIZE_GROUP_FRACTIONS) * run.initial_diameter
    out["coordination_by_group"] = an.mean_coordination_by_group(
        snap.body_id, an.equivalent_diameter(snap.volume), a, b, size_edges=edges
    )
    return out


#: fewest grains below 0.9 d_initial (the broken part of the grading) for a fractal fit
MIN_FRACTAL_GRAINS = 30


def fractal_fit(run: RunData, snap: Snapshot):
    """Number-based fractal fit of one snapshot's grading (Fig. 6 rule), or None.

    Sizes by intermediate principal axis; d0 from the smallest size to 0.9 d_initial (above
    it only the surviving originals: the paper's kink at 1 mm) and no further than the size
    with 50 grains above it. None when fewer than ``MIN_FRACTAL_GRAINS`` grains lie below
    0.9 d_initial. Returns ``(D, k, d0, N, d_top)``.
    """
    d_s = an.sieve_size(snap.principal_sizes)
    d_top = 0.9 * run.initial_diameter
    below = d_s < d_top
    if below.sum() < MIN_FRACTAL_GRAINS or np.unique(d_s[below]).size <= 2:
        return None
    hi = min(d_top, np.sort(d_s)[max(d_s.size - 51, 0)])
    dim, k, d0, n = an.fractal_dimension_number(d_s, d_max=hi)
    return dim, k, d0, n, d_top


def final_fractal_dimension(run: RunData) -> float:
    """Number-based fractal dimension D of the last snapshot (:func:`fractal_fit`), NaN if none."""
    fit = fractal_fit(run, run.snapshots[-1])
    return float("nan") if fit is None else float(fit[0])


def _measures(run: RunData) -> list:
    cache = getattr(run, "_measure_cache", None)
    if cache is None:
        cache = [snapshot_measures(run, s) for s in run.snapshots]
        run._measure_cache = cache
    return cache


def _measure_series(run: RunData, key: str, *, sheared_only: bool = False):
    ms = _measures(run)
    x = np.array([m["strain"] for m in ms], float)
    y = np.array([m.get(key, np.nan) for m in ms], float)
    ok = np.isfinite(y)
    if sheared_only:
        ok &= ~np.array([s.held for s in run.snapshots], bool)
    return x[ok], y[ok]


def _ultimate(run: RunData, key: str) -> float:
    """Mean of a snapshot measure over ε1 ≥ 40 % (the paper's ultimate state), else the last;
    snapshots taken while the platen was held are left out (all of them held: kept)."""
    x, y = _measure_series(run, key, sheared_only=True)
    if y.size == 0:
        x, y = _measure_series(run, key)
    if y.size == 0:
        return float("nan")
    late = x >= ULTIMATE_STRAIN
    return float(y[late].mean()) if late.any() else float(y[-1])


def run_summary(run) -> dict:
    """Summary measures of one run (the numbers a reader of the paper compares first)."""
    s = run.series
    phi, rule = an.friction_angle_of_run(
        s["axial_strain"], s["sigma1"], s["sigma3"], after_strain=ULTIMATE_STRAIN, held=s.get("held")
    )
    eta = an.stress_ratio(s["sigma1"], s["sigma2"], s["sigma3"])
    eta = np.where(an.sheared_rows(s.get("held"), eta.size), eta, np.nan)  # held-platen rows: no η
    ms = _measures(run)
    last = ms[-1]
    out = {
        "name": run.name,
        "b": run.b,
        "sigma3_Pa": run.sigma3,
        "crushable": run.crushable,
        "final_axial_strain": float(np.nanmax(s["axial_strain"])),
        "phi_m_deg": math.degrees(phi),
        "phi_m_rule": rule,
        "eta_peak": float(np.nanmax(eta)),
        "eta_final": float(eta[np.isfinite(eta)][-1]),
        "volumetric_strain_final": float(s["volumetric_strain"][-1]),
        "n_grains_initial": ms[0]["n_grains"],
        "n_grains_final": last["n_grains"],
        "hardin_final": last.get("hardin", float("nan")),
        "Z_m_final": last.get("Z_m", float("nan")),
        "weak_share_final": last.get("weak_share", float("nan")),
        "A_c_final": last.get("A_c", float("nan")),
        "A_f_final": last.get("A_f", float("nan")),
        "friction_utilisation_final": last.get("friction_utilisation_mean", float("nan")),
        "events": len(run.events) if run.events is not None else 0,
        "partial": run.partial,
    }
    out["fractal_D_final"] = final_fractal_dimension(run)
    if run.events is not None and len(run.events):
        out["breakage_ratio"] = float(np.sum(run.events.n_children) / len(run.events))
    return out
