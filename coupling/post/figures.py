"""The paper's figures (Figs 3-18 of ``shared/reference/001_*.txt``) from run records.

:class:`RunData` holds what one run recorded (time series, body and contact snapshots,
breakage events) as numpy arrays; :meth:`RunData.from_path` reads a record written by
:mod:`coupling.io.records`. Each ``fig_NN_*`` function takes a list of runs (one run, or a
sweep over b and σ3 with non-crushable "NC" twins) and an output directory, writes
``figNN_<name>.png`` and ``.pdf`` in the paper's layout, and returns a :class:`FigureTable`
of every plotted number. A figure whose data is absent from the records raises
:class:`MissingData` (the command prints it and goes on). All measures come from
:mod:`coupling.post.analysis`; nothing here re-runs physics.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.colors  # noqa: E402,F401
import matplotlib.ticker  # noqa: E402,F401
from matplotlib import cm  # noqa: E402

from coupling.io.jsonio import dumps  # noqa: E402
from coupling.post import analysis as an  # noqa: E402

__all__ = [
    "MissingData", "Snapshot", "Events", "RunData", "FigureTable", "FIGURES",
    "snapshot_measures", "write_tables", "ULTIMATE_STRAIN", "read_run", "find_runs", "is_run_record",
]

#: strain from which the paper averages "ultimate state" values (Fig. 3, 17, 18b)
ULTIMATE_STRAIN = 0.40
#: size-group edges for Fig. 10 as fractions of the initial grain diameter (paper, 1 mm:
#: < 0.25 mm non-crushable, 0.25-0.5, 0.5-0.9 medium, >= 0.9 original-sized)
SIZE_GROUP_FRACTIONS = (0.0, 0.25, 0.5, 0.9, np.inf)
#: resolution of the PNG files (dots per inch)
DPI = 150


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
        pa, pb, n, f, _ = an.merge_contact_points(a[grain], b[grain], self.normal[grain],
                                                  self.force[grain])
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
    volume = np.asarray(bodies["volume"], float)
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
    extent = np.maximum.reduceat(proj, first, axis=0) - np.minimum.reduceat(proj, first, axis=0) \
        if vb.size else np.zeros((0, 3))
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
                    piece = verts[vstart[k]:vstart[k] + vcount[k]]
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
        snap = Snapshot(strain=strain, time=float(at.get("time", np.nan)), body_id=ids, parent_id=parent,
                        generation=gen, volume=np.asarray(bodies["volume"], float), principal_sizes=sizes,
                        sphericity=sph, position=np.asarray(bodies["position"], float).reshape(-1, 3),
                        box_volume=_box_volume(d.get("walls")),
                        fines_volume=float(at.get("fines_volume", 0.0)), step=int(step),
                        held=bool(0 <= row < eps.size and series["held"][row] > 0))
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
        for name, g in (f["events"].items() if "events" in f else []):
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
        events = Events(time=np.asarray(t_ev, float), strain=np.asarray(s_ev, float),
                        parent=parent, parent_volume=np.asarray(pvol, float),
                        n_children=np.asarray(ch, float),
                        fines_volume=np.zeros(len(t_ev)) if fines is None else np.asarray(fines, float))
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
    return RunData(name=str(scene.get("name", path.stem)), b=float(tri.get("b", np.nan)),
                   sigma3=float(tri.get("sigma3", np.nan)), crushable="crushing" in effects,
                   series={k: np.asarray(v, float) for k, v in series.items()}, snapshots=snaps,
                   events=events, friction=float(scene.get("material", {}).get("friction", 0.3)),
                   source=str(path), partial=partial)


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
    return an.mechanical_coordination(snap.body_id, np.concatenate([np.asarray(a, np.int64), wp[:, 0]]),
                                      np.concatenate([np.asarray(b, np.int64), wp[:, 1]]), count_walls=True)


def snapshot_measures(run: RunData, snap: Snapshot) -> dict:
    """Every per-snapshot measure of the paper for one snapshot (NaN where data lack)."""
    out = {"strain": snap.strain, "n_grains": int(snap.body_id.size)}
    d_sieve = an.sieve_size(snap.principal_sizes)
    s0 = run.snapshots[0]
    out["hardin"] = an.hardin_breakage(an.sieve_size(s0.principal_sizes), s0.volume, d_sieve,
                                       snap.volume, fines_volume=snap.fines_volume)
    if not snap.has_contacts:
        return out
    a, b, n, f, fn, branch = snap.grain_pairs()
    if fn.size == 0:
        return out
    out["Z_m"], out["N_c"], out["N_p"] = _zm_of_snapshot(snap, a, b)
    net = an.strong_weak_networks(fn, a, b, original_ids=snap.original_ids, child_ids=snap.child_ids)
    out.update(mean_force=net.mean_force, strong_share=net.strong_share, weak_share=net.weak_share,
               strong_mean_force=net.strong_mean_force, weak_mean_force=net.weak_mean_force)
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
        parts = an.stress_decomposition(np.concatenate([f, wf]), np.concatenate([branch, wd]), snap.box_volume,
                                        np.concatenate([labels, wall_labels.astype("<U2")]))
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
        snap.body_id, an.equivalent_diameter(snap.volume), a, b, size_edges=edges)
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


# ---------------------------------------------------------------------------
# Plot helpers: every plotted number is recorded
# ---------------------------------------------------------------------------

@dataclass
class FigureTable:
    """The numbers behind one figure: rows of (panel, series, x name, y name, x, y)."""

    figure: str
    files: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def add(self, panel, series, xname, yname, x, y):
        self.rows.append({"panel": panel, "series": series, "x_name": xname, "y_name": yname,
                          "x": [float(v) for v in np.ravel(x)], "y": [float(v) for v in np.ravel(y)]})

    def to_json(self) -> dict:
        return {"figure": self.figure, "files": self.files, "notes": self.notes, "series": self.rows}


def _plot(table, ax, panel, x, y, *, series, xname, yname, **kw):
    ax.plot(x, y, label=series, **kw)
    table.add(panel, series, xname, yname, x, y)


def _legend(ax, **kw):
    """A legend with each label once (several curves of one case share a label)."""
    handles, labels = ax.get_legend_handles_labels()
    seen = {}
    for h, lab in zip(handles, labels):
        if lab and not lab.startswith("_") and lab not in seen:
            seen[lab] = h
    if seen:
        ax.legend(list(seen.values()), list(seen), **kw)


def _panel_letters(fig) -> None:
    """(a), (b), (c) ... in the titles of a figure's panels (colour bars excluded), in order;
    a title's own leading letter is replaced so that the letters never repeat."""
    axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and ax.get_visible() and ax.axison]
    if len(axes) < 2:
        return
    for k, ax in enumerate(axes):
        title = re.sub(r"^\([a-z]\)\s*", "", ax.get_title())
        ax.set_title(f"({chr(ord('a') + k)}) {title}".rstrip(), fontsize=ax.title.get_fontsize())


def _b_colour(b):
    return cm.viridis(0.9 * float(b))


def _style(run):
    return {"color": _b_colour(run.b), "ls": "-" if run.crushable else "--"}


def _save(fig, table, out_dir, stem):
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _panel_letters(fig)
    if not any(getattr(ax, "name", "") == "3d" for ax in fig.axes):
        fig.tight_layout()
    for ext in ("png", "pdf"):
        p = out / f"{stem}.{ext}"
        fig.savefig(p, dpi=DPI, bbox_inches="tight")
        table.files.append(str(p))
    plt.close(fig)
    return table


def _crushable(runs):
    return [r for r in runs if r.crushable]


def _highest_sigma3(runs):
    s = max(r.sigma3 for r in runs)
    return [r for r in runs if r.sigma3 == s]


def _reference_case(runs):
    """The paper's showcase case: crushable, smallest b, highest σ3 (b = 0, 12 MPa)."""
    cr = _crushable(runs)
    if not cr:
        raise MissingData("no crushable run")
    top = _highest_sigma3(cr)
    return min(top, key=lambda r: r.b)


def _sorted(runs):
    return sorted(runs, key=lambda r: (r.sigma3, not r.crushable, r.b))


def _pct(x):
    return 100.0 * np.asarray(x, float)


def _size_ticks(ax):
    """Plain-number ticks (0.1, 0.2, 0.5, 1 ...) on a logarithmic size axis."""
    lo, hi = ax.get_xlim()
    cand = np.array([m * 10.0 ** e for e in range(-4, 3) for m in (1, 2, 3, 5)])
    ticks = cand[(cand >= lo) & (cand <= hi)]
    if ticks.size >= 2:
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())


def _strain_labels(strains) -> list[str]:
    """``ε1=6%`` labels for several snapshots, with as many decimals as make them distinct."""
    pct = 100.0 * np.asarray(strains, float)
    for digits in range(0, 4):
        labels = [f"ε1={v:.{digits}f}%" for v in pct]
        if len(set(labels)) == len(labels):
            return labels
    return labels


def _snap_indices(run, n=4):
    """Up to ``n`` snapshots evenly spread in strain, always including first and last."""
    k = len(run.snapshots)
    return sorted(set(np.linspace(0, k - 1, min(n, k)).round().astype(int).tolist()))


# ---------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------

def fig03_friction_angle(runs, out_dir):
    """Fig. 3: φ_m against b, one line per σ3, NC dashed (peak or mean after 40 %)."""
    t = FigureTable("fig03_friction_angle")
    fig, ax = plt.subplots(figsize=(5, 4))
    keys = sorted({(r.sigma3, r.crushable) for r in runs})
    for s3, crush in keys:
        grp = sorted([r for r in runs if r.sigma3 == s3 and r.crushable == crush], key=lambda r: r.b)
        bs, phis = [], []
        for r in grp:
            phi, rule = an.friction_angle_of_run(r.series["axial_strain"], r.series["sigma1"],
                                                 r.series["sigma3"], after_strain=ULTIMATE_STRAIN,
                                                 held=r.series.get("held"))
            bs.append(r.b)
            phis.append(math.degrees(phi))
            t.notes.append(f"{r.name}: {rule}")
        _plot(t, ax, "a", bs, phis, series=f"σ3={s3 / 1e6:g} MPa{'' if crush else ' NC'}",
              xname="b", yname="phi_m_deg", marker="o", ls="-" if crush else "--")
    ax.set_xlabel("b")
    ax.set_ylabel("mobilised friction angle φm (°)")
    _legend(ax, fontsize=7)
    return _save(fig, t, out_dir, t.figure)


def _panel_by_sigma3(runs):
    s3s = sorted({r.sigma3 for r in runs})
    fig, axes = plt.subplots(1, len(s3s), figsize=(4.2 * len(s3s), 3.6), squeeze=False)
    return fig, dict(zip(s3s, axes[0]))


def fig04_stress_ratio(runs, out_dir):
    """Fig. 4: η = q/p' (eq. 9-10) against ε1, one panel per σ3, NC dashed; rows recorded
    while the platen was held as open markers off the line."""
    t = FigureTable("fig04_stress_ratio")
    fig, axes = _panel_by_sigma3(runs)
    for r in _sorted(runs):
        s = r.series
        eta = an.stress_ratio(s["sigma1"], s["sigma2"], s["sigma3"])
        ax = axes[r.sigma3]
        moved = an.sheared_rows(s.get("held"), eta.size)
        _plot(t, ax, f"σ3={r.sigma3 / 1e6:g} MPa", _pct(s["axial_strain"][moved]), eta[moved], series=r.label,
              xname="axial_strain_pct", yname="eta", **_style(r))
        if not moved.all():  # rows with the platen held: apart, as open markers, no line, no legend
            x, y = _pct(s["axial_strain"][~moved]), eta[~moved]
            ax.plot(x, y, ls="none", marker="o", ms=2.5, mfc="none", color=_style(r)["color"], label="_nolegend_")
            t.add(f"σ3={r.sigma3 / 1e6:g} MPa", r.label + " (platen held)", "axial_strain_pct", "eta", x, y)
    for s3, ax in axes.items():
        ax.set_title(f"σ3 = {s3 / 1e6:g} MPa")
        ax.set_xlabel("axial strain ε1 (%)")
        ax.set_ylabel("stress ratio η = q/p'")
        _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig05_volumetric(runs, out_dir):
    """Fig. 5: (a) εv against ε1 for each b and σ3, (b) εv at the smallest b for each σ3,
    (c) dεv/dε1 at the highest σ3 (contraction positive)."""
    t = FigureTable("fig05_volumetric")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(runs):
        s = r.series
        _plot(t, a, "a", _pct(s["axial_strain"]), _pct(s["volumetric_strain"]), series=r.label,
              xname="axial_strain_pct", yname="volumetric_strain_pct", **_style(r))
    bmin = min(r.b for r in runs)
    for r in _sorted([r for r in runs if r.b == bmin]):
        s = r.series
        _plot(t, bax, "b", _pct(s["axial_strain"]), _pct(s["volumetric_strain"]), series=r.label,
              xname="axial_strain_pct", yname="volumetric_strain_pct",
              color=cm.plasma(0.8 * r.sigma3 / max(x.sigma3 for x in runs)),
              ls="-" if r.crushable else "--")
    for r in _sorted(_highest_sigma3(runs)):
        s = r.series
        rate = an.dilatancy_rate(s["axial_strain"], s["volumetric_strain"], window=0.01)
        _plot(t, c, "c", _pct(s["axial_strain"]), rate, series=r.label,
              xname="axial_strain_pct", yname="dev_de1", **_style(r))
    for ax, yl in ((a, "εv (%)"), (bax, "εv (%)"), (c, "dεv/dε1")):
        ax.set_xlabel("axial strain ε1 (%)")
        ax.set_ylabel(yl + "  (contraction +)")
        _legend(ax, fontsize=6)
    a.set_title("(a) all cases")
    bax.set_title(f"(b) b = {bmin:g}")
    c.set_title("(c) dilatancy rate, highest σ3")
    return _save(fig, t, out_dir, t.figure)


def fig06_psd(runs, out_dir):
    """Fig. 6: (a) PSD evolution (by principal-axis size, % finer by mass) of the reference
    case; (b) final PSD of each b at the highest σ3, linear and log axes; (c) log N(d > d0)
    against log d with the fitted fractal dimension D."""
    t = FigureTable("fig06_psd")
    ref = _reference_case(runs)
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    picked = _snap_indices(ref, 5)
    labels = _strain_labels([ref.snapshots[i].strain for i in picked])
    for i, label in zip(picked, labels):
        s = ref.snapshots[i]
        d, frac = an.grading_curve(an.sieve_size(s.principal_sizes), s.volume, fines_volume=s.fines_volume)
        _plot(t, axes[0], "a", d * 1e3, 100 * frac, series=label,
              xname="size_mm", yname="percent_finer", drawstyle="steps-post")
    s = ref.snapshots[-1]
    d, frac = an.grading_curve(an.equivalent_diameter(s.volume), s.volume, fines_volume=s.fines_volume)
    _plot(t, axes[0], "a", d * 1e3, 100 * frac, series=f"{labels[-1]}, equivalent diameter",
          xname="size_mm", yname="percent_finer", drawstyle="steps-post", color="k", ls="--")
    axes[0].set_title(f"(a) {ref.label}")
    for r in sorted(_crushable(_highest_sigma3(runs)), key=lambda r: r.b):
        s = r.snapshots[-1]
        d_s = an.sieve_size(s.principal_sizes)
        d, frac = an.grading_curve(d_s, s.volume, fines_volume=s.fines_volume)
        for ax, panel in ((axes[1], "b_linear"), (axes[2], "b_log")):
            _plot(t, ax, panel, d * 1e3, 100 * frac, series=f"b={r.b:g}", xname="size_mm",
                  yname="percent_finer", color=_b_colour(r.b), drawstyle="steps-post")
        fit = fractal_fit(r, s)
        if fit is not None:
            dim, k, d0, n, d_top = fit
            axes[3].loglog(d0 * 1e3, n, "o", ms=3, color=_b_colour(r.b))
            t.add("c", f"b={r.b:g} data", "d0_mm", "N(d>d0)", d0 * 1e3, n)
            fit = k * d0 ** (-dim)
            _plot(t, axes[3], "c", d0 * 1e3, fit, series=f"b={r.b:g}: D={dim:.2f}", xname="d0_mm",
                  yname="N_fit", color=_b_colour(r.b))
            d_mass, _, _ = an.fractal_dimension_mass(d_s[d_s < d_top], s.volume[d_s < d_top])
            t.notes.append(f"{r.name}: fractal dimension D = {dim:.3f} (number based, N(d > d0)); "
                           f"mass based (M(R<r)/M_T, sizes below {d_top * 1e3:.2g} mm) {d_mass:.3f}")
        else:
            t.notes.append(f"{r.name}: fewer than {MIN_FRACTAL_GRAINS} broken-size grains: no fractal fit")
    for ax in axes[:3]:
        ax.set_xscale("log")
        ax.set_xlabel("particle size, intermediate principal axis (mm)")
        ax.set_ylabel("percent finer by mass (%)")
        _legend(ax, fontsize=6)
    axes[2].set_yscale("log")
    for ax in axes:
        _size_ticks(ax)
    axes[1].set_title("(b) final, linear")
    axes[2].set_title("(b) final, log")
    axes[3].set_title("(c) N(d > d0), fractal D")
    axes[3].set_xlabel("d0 (mm)")
    axes[3].set_ylabel("N(d > d0)")
    if axes[3].lines:
        _legend(axes[3], fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig07_hardin(runs, out_dir):
    """Fig. 7: Hardin's relative breakage B_r (cut-off 0.074 mm, fines count as passing)
    against ε1 for every crushable run."""
    t = FigureTable("fig07_hardin")
    cr = _crushable(runs)
    if not cr:
        raise MissingData("no crushable run: Hardin's index needs breakage")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(cr):
        x, y = _measure_series(r, "hardin")
        _plot(t, ax, "a", _pct(x), y, series=r.label, xname="axial_strain_pct", yname="B_r",
              color=_b_colour(r.b), marker="o", ms=3,
              ls=["-", "--", ":", "-."][sorted({q.sigma3 for q in cr}).index(r.sigma3) % 4])
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("Hardin's relative breakage Br")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig08_sphericity(runs, out_dir):
    """Fig. 8: cumulative sphericity distribution of child grains (originals excluded):
    (a) evolution in the reference case, (b) final for each b at the highest σ3."""
    t = FigureTable("fig08_sphericity")
    ref = _reference_case(runs)
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    picked = _snap_indices(ref, 5)
    for i, label in zip(picked, _strain_labels([ref.snapshots[i].strain for i in picked])):
        s = ref.snapshots[i]
        psi = s.sphericity[s.generation > 0]
        if psi.size:
            x, f = an.cumulative_distribution(psi)
            _plot(t, a, "a", x, f, series=label, xname="sphericity",
                  yname="cumulative_fraction", drawstyle="steps-post")
    for r in sorted(_crushable(_highest_sigma3(runs)), key=lambda r: r.b):
        s = r.snapshots[-1]
        psi = s.sphericity[s.generation > 0]
        if psi.size:
            x, f = an.cumulative_distribution(psi)
            _plot(t, bax, "b", x, f, series=f"b={r.b:g}", xname="sphericity",
                  yname="cumulative_fraction", color=_b_colour(r.b), drawstyle="steps-post")
    if not a.lines and not bax.lines:
        plt.close(fig)
        raise MissingData("no child grains recorded: no sphericity distribution")
    for ax in (a, bax):
        ax.set_xlabel("sphericity Ψ (eq. 13)")
        ax.set_ylabel("cumulative fraction")
        if ax.lines:
            _legend(ax, fontsize=6)
    a.set_title(f"(a) {ref.label}")
    bax.set_title("(b) final state")
    return _save(fig, t, out_dir, t.figure)


def _events_or_missing(run):
    if run.events is None or len(run.events) == 0:
        raise MissingData(f"{run.name}: no breakage events")
    return run.events


def _event_runs(runs):
    out = [r for r in _crushable(runs) if r.events is not None and len(r.events) > 0]
    if not out:
        raise MissingData("no run with breakage events")
    return out


def fig09_crushing_rate(runs, out_dir):
    """Fig. 9: crushing events per 2 % axial strain against ε1 (runs with events)."""
    t = FigureTable("fig09_crushing_rate")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(_event_runs(runs)):
        end = float(np.max(r.series["axial_strain"]))
        c, counts, _ = an.events_per_strain_increment(r.events.strain, increment=0.02, end=end)
        _plot(t, ax, "a", _pct(c), counts, series=r.label, xname="axial_strain_pct",
              yname="events_per_2pct", color=_b_colour(r.b), marker="o", ms=3)
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("crushing events per 2 % strain")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def _group_names(run):
    e = np.asarray(SIZE_GROUP_FRACTIONS) * run.initial_diameter * 1e3
    return [f"{lo:.2g}-{hi:.2g} mm" if np.isfinite(hi) else f"≥{lo:.2g} mm" for lo, hi in zip(e[:-1], e[1:])]


def fig10_size_groups(runs, out_dir):
    """Fig. 10: (a) crushing probability (broken / existing grains of the group per 2 %
    strain; shaded) and its cumulative sum (lines), (b) mean contact number per group."""
    t = FigureTable("fig10_size_groups")
    ref = _reference_case(runs)
    ev = _events_or_missing(ref)
    edges = np.asarray(SIZE_GROUP_FRACTIONS) * ref.initial_diameter
    names = _group_names(ref)
    end = float(np.max(ref.series["axial_strain"]))
    c, prob, _ = an.crushing_probability(
        ev.strain, an.equivalent_diameter(ev.parent_volume), [s.strain for s in ref.snapshots],
        [an.equivalent_diameter(s.volume) for s in ref.snapshots], size_edges=edges,
        increment=0.02, end=end)
    fig, (a, bax) = plt.subplots(1, 2, figsize=(10, 3.8))
    for g, name in enumerate(names):
        p = np.nan_to_num(prob[:, g])
        col = cm.cividis(g / max(len(names) - 1, 1))
        a.bar(_pct(c), p, width=2.0, color=col, alpha=0.3)  # one bar per 2 % increment
        t.add("a", f"{name} probability", "axial_strain_pct", "crushing_probability", _pct(c), p)
        _plot(t, a, "a", _pct(c), np.cumsum(p), series=f"{name} cumulative",
              xname="axial_strain_pct", yname="cumulative_probability", color=col)
    a.set_xlabel("axial strain ε1 (%)")
    a.set_ylabel("crushing probability")
    _legend(a, fontsize=6)
    a.set_title(f"(a) {ref.label}")
    ms = _measures(ref)
    if any("coordination_by_group" in m for m in ms):
        xs = np.array([m["strain"] for m in ms if "coordination_by_group" in m])
        cg = np.array([m["coordination_by_group"] for m in ms if "coordination_by_group" in m])
        for g, name in enumerate(names):
            _plot(t, bax, "b", _pct(xs), cg[:, g], series=name, xname="axial_strain_pct",
                  yname="mean_contacts", color=cm.cividis(g / max(len(names) - 1, 1)), marker="o", ms=3)
        _legend(bax, fontsize=6)
    else:
        t.notes.append("no contact snapshots: panel (b) empty")
    bax.set_xlabel("axial strain ε1 (%)")
    bax.set_ylabel("average contact number")
    bax.set_title("(b) coordination per size group")
    return _save(fig, t, out_dir, t.figure)


#: the large grains whose cushioning Fig. 11 measures: equivalent diameter ≥ this fraction of
#: the initial diameter (the original-sized group of Fig. 10)
CUSHION_SIZE_FRACTION = 0.9


def cushioning(run: RunData, snap: Snapshot):
    """Per large grain of one snapshot (Fig. 11): ``(child_fraction, force_ratio, contacts)``.

    Large grains: equivalent diameter ≥ ``CUSHION_SIZE_FRACTION`` × the initial diameter.
    ``child_fraction`` is the share of a large grain's force-carrying grain contacts made with
    child grains (generation ≥ 1); ``force_ratio`` is its largest normal contact force (the
    screening measure of breakage) over the mean normal force f_n of all grain contacts;
    ``contacts`` its number of such contacts. Large grains without contacts are left out.
    """
    a, b, _n, _f, fn, _ = snap.grain_pairs()
    if fn.size == 0:
        raise MissingData("no force-carrying contacts")
    d = an.equivalent_diameter(snap.volume)
    large = snap.body_id[d >= CUSHION_SIZE_FRACTION * run.initial_diameter]
    child = set(snap.child_ids.tolist())
    mean = fn.mean()
    ids = np.concatenate([a, b])
    other = np.concatenate([b, a])
    force = np.concatenate([fn, fn])
    keep = np.isin(ids, large)
    ids, other, force = ids[keep], other[keep], force[keep]
    if ids.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, int)
    grains, inv = np.unique(ids, return_inverse=True)
    count = np.bincount(inv)
    with_child = np.bincount(inv, weights=np.array([o in child for o in other.tolist()], float))
    fmax = np.zeros(grains.size)
    np.maximum.at(fmax, inv, force)
    return with_child / count, fmax / mean, count


def fig11_cushioning(runs, out_dir):
    """Fig. 11, the cushioning effect, as a measure: for the large (original-sized) grains,
    (a) the share of their contacts made with child grains against ε1, (b) their largest normal
    contact force over the mean f_n against ε1 (crushable runs at the highest σ3, NC dashed),
    (c) in the last snapshot of the showcase case, that force ratio per large grain, binned by
    the child share of its contacts (mean and grain count per bin): cushioning shows as a force
    ratio that falls as child grains surround a large grain."""
    t = FigureTable("fig11_cushioning")
    ref = _reference_case(runs)
    cand = [r for r in _highest_sigma3(_contact_runs(runs))]
    if not any(r.crushable for r in cand):
        raise MissingData("no crushable run with contacts at the highest σ3")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(cand):
        xs, chi, ratio = [], [], []
        for s in r.snapshots:
            if not s.has_contacts or s.held:
                continue
            ch, fr, _ = cushioning(r, s)
            if ch.size:
                xs.append(s.strain)
                chi.append(float(ch.mean()))
                ratio.append(float(fr.mean()))
        if xs:
            _plot(t, a, "a", _pct(xs), chi, series=r.label, xname="axial_strain_pct",
                  yname="child_share_of_large_grain_contacts", marker="o", ms=3, **_style(r))
            _plot(t, bax, "b", _pct(xs), ratio, series=r.label, xname="axial_strain_pct",
                  yname="large_grain_max_force_over_mean", marker="o", ms=3, **_style(r))
    s = next((s for s in reversed(ref.snapshots) if s.has_contacts), None)
    if s is None:
        plt.close(fig)
        raise MissingData(f"{ref.name}: no contact snapshot")
    ch, fr, _ = cushioning(ref, s)
    edges = np.linspace(0.0, 1.0, 6)
    k = np.clip(np.digitize(ch, edges) - 1, 0, edges.size - 2)
    centres = 0.5 * (edges[1:] + edges[:-1])
    n_bin = np.bincount(k, minlength=centres.size)
    mean_bin = np.bincount(k, weights=fr, minlength=centres.size) / np.maximum(n_bin, 1)
    x_bin = np.bincount(k, weights=ch, minlength=centres.size) / np.maximum(n_bin, 1)  # mean share in the bin
    ok = n_bin > 0
    c.scatter(ch, fr, s=6, color="0.6", label="_nolegend_")
    t.add("c", f"{ref.label} grains", "child_share", "max_force_over_mean", ch, fr)
    _plot(t, c, "c", x_bin[ok], mean_bin[ok], series=f"{ref.label}, ε1={100 * s.strain:.0f}%, bin mean",
          xname="child_share", yname="max_force_over_mean", color="k", marker="s")
    t.add("c", "grains per bin (bin centres)", "child_share", "count", centres, n_bin)
    if ch.size >= 3 and np.ptp(ch) > 0:
        slope = float(np.polyfit(ch, fr, 1)[0])
        t.notes.append(f"{ref.name}: slope of max force / f_n on the child share of contacts {slope:.3f} "
                       f"over {ch.size} large grains at ε1 = {100 * s.strain:.1f} % (negative: cushioning)")
    a.set_ylabel("child share of large-grain contacts")
    bax.set_ylabel("large grains: max fn / mean fn")
    c.set_xlabel("child share of the grain's contacts")
    c.set_ylabel("max fn / mean fn")
    c.set_title(f"(c) {ref.label}, per large grain")
    for ax in (a, bax):
        ax.set_xlabel("axial strain ε1 (%)")
    for ax in (a, bax, c):
        _legend(ax, fontsize=6)
    t.notes.append(f"large grains: equivalent diameter ≥ {CUSHION_SIZE_FRACTION:g} × the initial diameter")
    return _save(fig, t, out_dir, t.figure)


def fig12_breakage_ratio(runs, out_dir):
    """Fig. 12: breakage ratio = child grains / broken grains per 2 % strain."""
    t = FigureTable("fig12_breakage_ratio")
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in _sorted(_event_runs(runs)):
        end = float(np.max(r.series["axial_strain"]))
        c, ratio, _ = an.breakage_ratio(r.events.strain, r.events.n_children, increment=0.02, end=end)
        ok = np.isfinite(ratio)
        _plot(t, ax, "a", _pct(c[ok]), ratio[ok], series=r.label, xname="axial_strain_pct",
              yname="breakage_ratio", color=_b_colour(r.b), marker="o", ms=3)
        allr = float(np.sum(r.events.n_children) / len(r.events))
        t.notes.append(f"{r.name}: overall breakage ratio {allr:.2f}")
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("breakage ratio (children / broken)")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def _contact_runs(runs):
    out = [r for r in runs if any(s.has_contacts for s in r.snapshots)]
    if not out:
        raise MissingData("no run recorded contacts")
    return out


def fig13_coordination(runs, out_dir):
    """Fig. 13: mechanical coordination number Z_m (eq. 14, rattlers removed) against ε1."""
    t = FigureTable("fig13_coordination")
    fig, ax = plt.subplots(figsize=(5, 4))
    with_series = [r for r in runs if np.isfinite(r.series.get("Zm", np.full(1, np.nan))).any()]
    for r in _sorted(with_series or _contact_runs(runs)):
        if r in with_series:  # every output interval, as recorded during the run
            zm = r.series["Zm"]
            ok = np.isfinite(zm)
            x, y = r.series["axial_strain"][ok], zm[ok]
            kw = {}
        else:  # older records without the series: from the snapshots' contacts
            x, y = _measure_series(r, "Z_m")
            kw = {"marker": "o", "ms": 3}
        _plot(t, ax, "a", _pct(x), y, series=r.label, xname="axial_strain_pct", yname="Z_m", **kw, **_style(r))
    if with_series:
        t.notes.append("Z_m from the records' Zm series (one row per output interval)")
    ax.set_xlabel("axial strain ε1 (%)")
    ax.set_ylabel("mechanical coordination number Zm")
    _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


def fig14_networks(runs, out_dir):
    """Fig. 14: mean contact force, mean force in strong and weak networks, weak share."""
    t = FigureTable("fig14_networks")
    fig, (a, bax, c) = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in _sorted(_contact_runs(runs)):
        st = _style(r)
        x, y = _measure_series(r, "mean_force")
        _plot(t, a, "a", _pct(x), y, series=r.label, xname="axial_strain_pct", yname="mean_force_N", **st)
        x, y = _measure_series(r, "strong_mean_force")
        _plot(t, bax, "b", _pct(x), y, series=r.label + " strong", xname="axial_strain_pct",
              yname="strong_mean_force_N", marker="^", ms=3, **st)
        x, y = _measure_series(r, "weak_mean_force")
        _plot(t, bax, "b", _pct(x), y, series=r.label + " weak", xname="axial_strain_pct",
              yname="weak_mean_force_N", marker="v", ms=3, **st)
        x, y = _measure_series(r, "weak_share")
        _plot(t, c, "c", _pct(x), 100 * y, series=r.label, xname="axial_strain_pct",
              yname="weak_share_pct", **st)
    a.set_ylabel("mean normal contact force fn (N)")
    bax.set_ylabel("mean force in network (N)")
    bax.set_yscale("log")
    c.set_ylabel("weak contacts / all contacts (%)")
    for ax in (a, bax, c):
        ax.set_xlabel("axial strain ε1 (%)")
        _legend(ax, fontsize=5)
    return _save(fig, t, out_dir, t.figure)


def fig15_network_grains(runs, out_dir):
    """Fig. 15: (a) N_OS, N_OW, N_CS, N_CW / N_T against ε1; (b) size, sphericity and
    contact-number distributions of grains in the strong and weak networks (final state)."""
    t = FigureTable("fig15_network_grains")
    cand = _contact_runs(runs)
    cruns = _sorted(_highest_sigma3(_crushable(cand) or cand))  # the paper: σ3 = 12 MPa
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    marks = {"os": "-", "ow": ":", "cs": "--", "cw": "-."}
    for r in cruns:
        for g in an.GROUPS:
            x, y = _measure_series(r, f"N_{g}/N_T")
            _plot(t, axes[0], "a", _pct(x), y, series=f"{r.label} N_{g.upper()}/N_T",
                  xname="axial_strain_pct", yname=f"N_{g}/N_T", color=_b_colour(r.b), ls=marks[g])
    axes[0].set_xlabel("axial strain ε1 (%)")
    axes[0].set_ylabel("N / N_T")
    # compact legend: colour = case, line style = group
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=_b_colour(r.b), label=r.label) for r in cruns]
    handles += [Line2D([], [], color="k", ls=ls, label=f"N_{g.upper()}/N_T") for g, ls in marks.items()]
    axes[0].legend(handles=handles, fontsize=5)
    for r in cruns:
        s = next((s for s in reversed(r.snapshots) if s.has_contacts), None)
        if s is None:
            continue
        a, b, n, f, fn, _ = s.grain_pairs()
        in_c, in_s = an.network_membership(s.body_id, a, b, fn)
        counts = an.contact_counts(s.body_id, a, b)
        d = an.equivalent_diameter(s.volume) * 1e3
        for ax, vals, name in ((axes[1], d, "size_mm"), (axes[2], s.sphericity, "sphericity"),
                               (axes[3], counts, "contact_number")):
            for mask, tag, ls in ((in_c & in_s, "strong", "-"), (in_c & ~in_s, "weak", "--")):
                if mask.any():
                    x, F = an.cumulative_distribution(vals[mask])
                    _plot(t, ax, "b_" + name, x, F, series=f"{r.label} {tag}", xname=name,
                          yname="cumulative_fraction", color=_b_colour(r.b), ls=ls, drawstyle="steps-post")
    for ax, xl in zip(axes[1:], ("equivalent diameter (mm)", "sphericity Ψ", "contact number")):
        ax.set_xlabel(xl)
        ax.set_ylabel("cumulative fraction")
        _legend(ax, fontsize=4)
    return _save(fig, t, out_dir, t.figure)


def fig16_rose(runs, out_dir, *, n_polar=12, n_azimuth=24):
    """Fig. 16: 3D rose diagrams of the mean normal force / f_n per direction, strong and
    weak networks, for the reference case at up to three strains."""
    t = FigureTable("fig16_rose")
    cands = _contact_runs(runs)
    cr = _crushable(cands)
    ref = min(_highest_sigma3(cr or cands), key=lambda r: r.b)
    snaps = [s for s in ref.snapshots if s.has_contacts]
    pick = [snaps[i] for i in sorted(set(np.linspace(0, len(snaps) - 1, min(3, len(snaps))).round().astype(int)))]
    cells = []  # (row, column, tag, strain, cos θ centres, azimuth centres, f_i/f_n grid)
    for j, s in enumerate(pick):
        a, b, n, f, fn, _ = s.grain_pairs()
        mean = fn.mean()
        for i, (mask, tag) in enumerate(((fn > mean, "strong"), (fn <= mean, "weak"))):
            if mask.sum() == 0:
                continue
            # coarser cells for small samples: at least about 20 contact directions per cell
            # (2 N directions over n_polar x 2 n_polar cells)
            npol = int(np.clip(np.sqrt(mask.sum() / 20.0), 3, n_polar))
            rose = an.rose_diagram(n[mask], fn[mask], n_polar=npol, n_azimuth=min(2 * npol, n_azimuth))
            # bar length: mean normal force in the direction over the mean of all contacts, f_i/f_n
            rad = np.nan_to_num(rose["mean_force"] * fn[mask].mean() / mean)
            ct = 0.5 * (rose["cos_theta_edges"][1:] + rose["cos_theta_edges"][:-1])
            az = 0.5 * (rose["azimuth_edges"][1:] + rose["azimuth_edges"][:-1])
            cells.append((i, j, tag, s.strain, ct, az, rad))
            t.rows.append({"panel": f"{tag}_eps{100 * s.strain:.0f}_normals", "series": ref.label,
                           "x_name": "cos_theta_centre,azimuth_centre",
                           "y_name": "contact normal density / isotropic (not drawn)",
                           "x": [float(v) for v in ct] + [float(v) for v in az],
                           "y": [float(v) for v in rose["density"].ravel()]})
    if not cells:
        raise MissingData("no force-carrying contacts")
    fig = plt.figure(figsize=(4 * len(pick), 7))
    vmax = {tag: max(c[6].max() for c in cells if c[2] == tag) for tag in ("strong", "weak") if any(c[2] == tag for c in cells)}
    axes_of = {tag: [] for tag in vmax}
    for i, j, tag, strain, ct, az, rad in cells:
        ax = fig.add_subplot(2, len(pick), i * len(pick) + j + 1, projection="3d")
        axes_of[tag].append(ax)
        # close the surface: azimuth wraps, poles take the mean of the nearest ring
        R = np.concatenate([rad, rad[:, :1]], axis=1)
        R = np.vstack([np.full(R.shape[1], rad[0].mean()), R, np.full(R.shape[1], rad[-1].mean())])
        CT = np.concatenate([[-1.0], ct, [1.0]])
        AZ = np.concatenate([az, az[:1] + 2 * np.pi])
        ST = np.sqrt(np.clip(1 - CT ** 2, 0.0, 1.0))
        X = R * ST[:, None] * np.cos(AZ)[None, :]
        Y = R * ST[:, None] * np.sin(AZ)[None, :]
        Z = R * CT[:, None]
        lim = max(vmax[tag], 1e-12)
        ax.plot_surface(X, Y, Z, facecolors=cm.jet(R / lim), rstride=1, cstride=1, linewidth=0.2,
                        edgecolor="k", shade=False)
        ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x (σ3)", fontsize=6)
        ax.set_ylabel("y (σ2)", fontsize=6)
        ax.set_zlabel("z (σ1)", fontsize=6)
        ax.tick_params(labelsize=5)
        ax.set_title(f"{tag}, ε1={100 * strain:.0f}%  (fi/fn, max {rad.max():.2f})", fontsize=8)
        t.rows.append({"panel": f"{tag}_eps{100 * strain:.0f}", "series": ref.label,
                       "x_name": "cos_theta_centre,azimuth_centre", "y_name": "f_i/f_n",
                       "x": [float(v) for v in ct] + [float(v) for v in az],
                       "y": [float(v) for v in rad.ravel()]})
    for tag, axs in axes_of.items():
        sm = cm.ScalarMappable(cmap="jet", norm=matplotlib.colors.Normalize(0, vmax[tag]))
        fig.colorbar(sm, ax=axs, shrink=0.6, label=f"fi / fn ({tag})")
    t.notes.append(f"{ref.label}: bar length and colour = mean normal force per direction / mean of all contacts")
    return _save(fig, t, out_dir, t.figure)


def _ultimate_by_b(runs, keys):
    top = sorted(_crushable(_highest_sigma3(_contact_runs(runs))), key=lambda r: r.b)
    if not top:
        raise MissingData("no crushable run with contacts at the highest σ3")
    bs = np.array([r.b for r in top])
    vals = {k: np.array([_ultimate(r, k) for r in top]) for k in keys}
    return top, bs, vals


def fig17_stress_decomposition(runs, out_dir):
    """Fig. 17: stress decomposition (eq. 19) at the ultimate state against b at the highest
    σ3: (a) q_g/p' stacked (additive projection onto the total deviator), (b) σ1 parts."""
    t = FigureTable("fig17_stress_decomposition")
    keys = [f"q_{g}/p" for g in an.GROUPS] + [f"sigma1_{g}" for g in an.GROUPS]
    top, bs, vals = _ultimate_by_b(runs, keys)
    if not np.isfinite(vals["q_os/p"]).any():
        raise MissingData("contacts lack branch vectors / positions: no contact stress")
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    colours = dict(zip(an.GROUPS, ("#08306b", "#6baed6", "#a50f15", "#fc9272")))
    for ax, prefix, scale, panel in ((a, "q_{}/p", 1.0, "a"), (bax, "sigma1_{}", 1e-6, "b")):
        base = np.zeros(bs.size)
        width = 0.6 * (np.min(np.diff(bs)) if bs.size > 1 else 0.25)
        for g in an.GROUPS:
            y = np.nan_to_num(vals[prefix.format(g)]) * scale
            if bs.size > 2:  # the paper's stacked areas
                ax.fill_between(bs, base, base + y, color=colours[g], alpha=0.8, label=g.upper())
            else:  # one or two b values: stacked bars, clipped to the b range [0, 1]
                left = np.clip(bs - width / 2, 0.0, 1.0)
                right = np.clip(bs + width / 2, 0.0, 1.0)
                ax.bar(left, y, bottom=base, width=right - left, align="edge", color=colours[g], alpha=0.8,
                       label=g.upper())
            t.add(panel, g.upper(), "b", prefix.format(g), bs, y)
            base = base + y
        ax.plot(bs, base, "k-o", ms=3)
        ax.set_xlim(0.0, 1.0)
        ax.set_xlabel("b")
        _legend(ax, fontsize=6)
    a.set_ylabel("q_g / p'")
    bax.set_ylabel("σ1 contribution (MPa)")
    t.notes.append(f"ultimate state: mean over ε1 ≥ {ULTIMATE_STRAIN:.0%} where reached, else last snapshot")
    return _save(fig, t, out_dir, t.figure)


def fig18_fabric(runs, out_dir):
    """Fig. 18: (a) A_c (eq. 18) against ε1 for each σ3 at the smallest b, NC dashed;
    (b) A_c^OS, A_c^OW, A_c^CS, A_c^CW at the ultimate state against b (highest σ3)."""
    t = FigureTable("fig18_fabric")
    cruns = _contact_runs(runs)
    try:  # panel (b) needs crushable runs (original/child groups): skipped, not left empty, without them
        ult = _ultimate_by_b(runs, [f"A_c_{g}" for g in an.GROUPS] + ["A_c"])
    except MissingData as exc:
        ult = None
        t.notes.append(f"panel (b) skipped: {exc}")
    if ult is None:
        fig, a = plt.subplots(figsize=(5, 3.8))
        bax = None
    else:
        fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    bmin = min(r.b for r in cruns)
    for r in _sorted([r for r in cruns if r.b == bmin]):
        x, y = _measure_series(r, "A_c")
        _plot(t, a, "a", _pct(x), y, series=r.label, xname="axial_strain_pct", yname="A_c",
              color=cm.plasma(0.8 * r.sigma3 / max(q.sigma3 for q in cruns)),
              ls="-" if r.crushable else "--", marker="o", ms=3)
    a.set_xlabel("axial strain ε1 (%)")
    a.set_ylabel("contact normal anisotropy Ac")
    _legend(a, fontsize=6)
    if ult is not None:
        top, bs, vals = ult
        for g in an.GROUPS:
            _plot(t, bax, "b", bs, vals[f"A_c_{g}"], series=f"Ac^{g.upper()}", xname="b",
                  yname=f"A_c_{g}", marker="o", ms=3)
        _plot(t, bax, "b", bs, vals["A_c"], series="Ac total", xname="b", yname="A_c", color="k", marker="s")
        _legend(bax, fontsize=6)
        bax.set_xlabel("b")
        bax.set_ylabel("Ac contribution")
    return _save(fig, t, out_dir, t.figure)


def figS1_friction_utilisation(runs, out_dir):
    """Supporting paper 004: friction utilisation ratio F_t/(μ F_n) of grain contacts,
    (a) its distribution in the last snapshot, (b) its mean against ε1."""
    t = FigureTable("figS1_friction_utilisation")
    cruns = [r for r in _sorted(_contact_runs(runs)) if r.friction > 0]
    if not cruns:
        raise MissingData("no frictional run with contacts")
    fig, (a, bax) = plt.subplots(1, 2, figsize=(9, 3.8))
    bins = np.linspace(0.0, 1.0, 21)
    for r in cruns:
        s = next(s for s in reversed(r.snapshots) if s.has_contacts)
        _, _, n, f, fn, _ = s.grain_pairs()
        u = an.friction_utilisation(f, n, r.friction)
        u = u[np.isfinite(u)]
        if u.size:
            dens, _ = np.histogram(np.clip(u, 0.0, 1.0), bins=bins, density=True)
            _plot(t, a, "a", 0.5 * (bins[1:] + bins[:-1]), dens, series=f"{r.label}, ε1={100 * s.strain:.0f}%",
                  xname="friction_utilisation", yname="probability_density", drawstyle="steps-mid", **_style(r))
        x, y = _measure_series(r, "friction_utilisation_mean")
        _plot(t, bax, "b", _pct(x), y, series=r.label, xname="axial_strain_pct",
              yname="mean_friction_utilisation", marker="o", ms=3, **_style(r))
    a.set_xlabel("friction utilisation Ft / (μ Fn)")
    a.set_ylabel("probability density")
    bax.set_xlabel("axial strain ε1 (%)")
    bax.set_ylabel("mean friction utilisation")
    for ax in (a, bax):
        _legend(ax, fontsize=6)
    return _save(fig, t, out_dir, t.figure)


#: figure name → function, in the paper's order
FIGURES = {
    "fig03": fig03_friction_angle,
    "fig04": fig04_stress_ratio,
    "fig05": fig05_volumetric,
    "fig06": fig06_psd,
    "fig07": fig07_hardin,
    "fig08": fig08_sphericity,
    "fig09": fig09_crushing_rate,
    "fig10": fig10_size_groups,
    "fig11": fig11_cushioning,
    "fig12": fig12_breakage_ratio,
    "fig13": fig13_coordination,
    "fig14": fig14_networks,
    "fig15": fig15_network_grains,
    "fig16": fig16_rose,
    "fig17": fig17_stress_decomposition,
    "fig18": fig18_fabric,
    "figS1": figS1_friction_utilisation,
}


def write_tables(tables, out_dir):
    """Write ``figures.json`` (every plotted series) and ``figures.csv`` (long format:
    figure, panel, series, x_name, y_name, x, y)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "figures.json").write_text(dumps([t.to_json() for t in tables], indent=1, ensure_ascii=False))
    lines = ["figure,panel,series,x_name,y_name,x,y"]
    for t in tables:
        for row in t.rows:
            x, y = row["x"], row["y"]
            if len(x) != len(y):  # rose data: x holds the two axes, y the grid
                x = [float("nan")] * len(y)
            for xi, yi in zip(x, y):
                cells = [t.figure, row["panel"], row["series"], row["x_name"], row["y_name"]]
                cells = ['"' + str(c).replace('"', "'") + '"' for c in cells]
                lines.append(",".join(cells + [repr(xi), repr(yi)]))
    (out / "figures.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out / "figures.json", out / "figures.csv"
