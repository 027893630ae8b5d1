"""Accuracy against cost (issue 8): parameter ladders of error against wall time.

For each knob that trades accuracy for time, run a ladder of values and report the error
against the finest setting (or an analytic answer where there is one) and the wall time:

- ``pd_spacing``    PD lattice spacing h/d: peak crushing force (platen crush of a 1.7 mm
                    sphere, coupling/data/crush_default.toml physics), fragment count, largest
                    fragment share; error vs the finest h/d of the ladder;
- ``adr_tolerance`` ADR relative residual tolerance: peak force error vs the tightest;
- ``adr_iterations`` ADR iteration cap per load step: same;
- ``horizon``       horizon ratio δ/h: peak force and fragments vs the finest horizon
                    ladder value (no analytic answer: δ is a model parameter, s_c(δ) by eq. 2);
- ``pgs_iterations``, ``pgs_tolerance``, ``omega``, ``dt``: Thornton FCC benchmark
                    (coupling/triaxial/thornton.py): peak σ1/σ3 error vs the analytic 2(1+μ)/(1−μ);
- ``coacd_threshold`` CoACD concavity threshold and ``convexity_threshold`` the convex/
                    decompose switch: shape error |A xor B| / |A| between a fragment's cells A
                    and its rigid body B (convex pieces), sampled on a grid 3× finer than the
                    lattice, against the number of pieces (contact cost) and wall time.

- ``screening_interval`` NSCD steps between screenings: Hardin breakage index B_r of a
                    small crushable run (40 grains quick / 120 full, σ3 = 12 MPa, b = 0.5) vs the
                    most frequent screening; not in the default quick set (run it with
                    ``--only screening_interval``).

    python benchmarks/study.py --quick            # ~5 min on 2 CPU cores
    python benchmarks/study.py --only pd_spacing horizon --out study_out
    python benchmarks/study.py --device cuda:0    # full ladders on a GPU

Writes ``<out>/study.json``, ``<out>/study.md`` (markdown table) and ``<out>/study.png``.
Timings on a shared CPU are noisy (±20 %); compare within one run only.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if not __package__ and str(ROOT) not in sys.path:  # run as a script (python benchmarks/study.py)
    sys.path.insert(0, str(ROOT))

from pd.model import HORIZON_RATIO  # noqa: E402 - after the path setup

D_GRAIN = 1.7e-3  # paper base-case grain (m)


# ----------------------------------------------------------------------------- ladders (values)

QUICK = {
    "pd_spacing": [0.2, 0.15, 0.11],
    "adr_tolerance": [1e-2, 1e-3, 1e-4],
    "adr_iterations": [100, 250, 500, 2000],
    "horizon": [2.015, 3.015, 4.015],
    "pgs_iterations": [30, 100, 300, 1000],
    "pgs_tolerance": [1e-5, 1e-7],
    "omega": [0.7, 1.0, 1.3],
    "dt": [4e-5, 2e-5, 1e-5],
    "coacd_threshold": [0.3, 0.1, 0.05],
    "decompose_smoothing": [10, 40],
    "convexity_threshold": [0.7, 0.85, 0.95],
    "screening_interval": [150, 600, 1200],
}
FULL = {
    "pd_spacing": [0.2, 0.15, 0.11, 0.075, 0.055],
    "adr_tolerance": [3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4],
    "adr_iterations": [50, 100, 250, 500, 1000, 4000],
    "horizon": [2.015, 2.515, 3.015, 3.515, 4.015],
    "pgs_iterations": [10, 30, 100, 300, 1000, 3000],
    "pgs_tolerance": [1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9],
    "omega": [0.5, 0.7, 1.0, 1.2, 1.4, 1.6],
    "dt": [8e-5, 4e-5, 2e-5, 1e-5, 5e-6, 2.5e-6],
    "coacd_threshold": [0.5, 0.3, 0.1, 0.05, 0.03, 0.02],
    "decompose_smoothing": [5, 10, 20, 40, 80],  # 0: CoACD ran > 5 min on the peanut (staircase)
    "convexity_threshold": [0.6, 0.7, 0.8, 0.85, 0.9, 0.95],
    "screening_interval": [150, 300, 600, 1200],
}
#: the code's current default of each knob (marked in the table)
DEFAULTS = {
    "pd_spacing": 0.055,
    "adr_tolerance": 1e-3,
    "adr_iterations": 500,
    "horizon": HORIZON_RATIO,
    "pgs_iterations": 100,
    "pgs_tolerance": 1e-6,
    "omega": 1.0,
    "dt": 1e-5,
    "coacd_threshold": 0.05,
    "decompose_smoothing": 40,
    "convexity_threshold": 0.85,
    "screening_interval": 600,
}
UNITS = {
    "pd_spacing": "h/d",
    "adr_tolerance": "‖r‖/‖f‖",
    "adr_iterations": "its/step",
    "horizon": "δ/h",
    "pgs_iterations": "sweeps",
    "pgs_tolerance": "m/s",
    "omega": "ω",
    "dt": "s",
    "coacd_threshold": "concavity",
    "decompose_smoothing": "Taubin its",
    "convexity_threshold": "V/V_hull",
    "screening_interval": "NSCD steps",
}


# ----------------------------------------------------------------------------- PD crush


def _crush(spacing_ratio, *, horizon_ratio=HORIZON_RATIO, device="cpu", platen_step_ratio=None, solver=None):
    """Platen crush of a 1.7 mm sphere with coupling/data/crush_default.toml physics; returns a row."""
    import warp as wp

    from coupling.cli.cmd_crush import load_config
    from geometry.lattice import lattice_points
    from geometry.mesh import sphere_mesh
    from pd.crushing import crush_grains
    from pd.model import Material, ModelBuilder

    wp.config.quiet = True
    wp.init()
    cfg, _ = load_config(None)
    h = spacing_ratio * D_GRAIN
    pts = lattice_points(sphere_mesh(D_GRAIN, 3), h)
    m = cfg.material
    b = ModelBuilder()
    b.add_grain(
        pts,
        spacing=h,
        horizon=horizon_ratio * h,
        material=Material(
            youngs_modulus=m.youngs_modulus,
            poisson_ratio=m.poisson_ratio,
            density=m.density,
            critical_energy_release_rate=m.critical_energy_release_rate,
        ),
    )
    model = b.finalize(device)
    adr = cfg.solver if solver is None else solver(cfg.solver)
    loading = (
        cfg.loading
        if platen_step_ratio is None
        else dataclasses.replace(cfg.loading, platen_step_ratio=platen_step_ratio)
    )
    t0 = time.perf_counter()
    res, _, info = crush_grains(model, adr=adr, options=loading)
    wall = time.perf_counter() - t0
    r = res[0]
    fr = r.fragments
    vols = np.asarray(getattr(fr, "fragment_volumes", []), dtype=np.float64)
    largest = float(vols.max() / model.grain_volume(0)) if vols.size else 1.0
    return {
        "points": int(len(pts)),
        "peak_force_N": float(r.peak_force),
        "strength_MPa": float(r.peak_force / D_GRAIN**2 / 1e6),
        "fragments": int(fr.n_fragments),
        "largest_fragment": largest,
        "failed": bool(r.failed),
        "load_steps": int(info["load_steps"]),
        "adr_iterations": int(info["adr_iterations"]),
        "wall_s": wall,
    }


def _pd_ladder(name, values, *, device, make):
    rows = []
    for v in values:
        row = make(v)
        row.update({"ladder": name, "value": v})
        rows.append(row)
        print(
            f"  {name} = {v:g}: peak {row['peak_force_N']:.1f} N ({row['strength_MPa']:.1f} MPa), "
            f"fragments {row['fragments']}, {row['wall_s']:.1f} s",
            flush=True,
        )
    return rows


def _relative_to(rows, ref_row, key="peak_force_N"):
    ref = ref_row[key]
    for r in rows:
        r["error"] = abs(r[key] - ref) / abs(ref) if ref else float("nan")
        r["reference"] = f"{ref_row['ladder']} = {ref_row['value']:g}"
        r["fragment_error"] = abs(r["fragments"] - ref_row["fragments"])
    return rows


def ladder_pd_spacing(values, *, device, quick):
    rows = _pd_ladder(
        "pd_spacing", sorted(values, reverse=True), device=device, make=lambda v: _crush(v, device=device)
    )
    return _relative_to(rows, rows[-1])  # finest = smallest h/d


def ladder_horizon(values, *, device, quick):
    sr = 0.15 if quick else 0.11
    rows = _pd_ladder(
        "horizon", sorted(values), device=device, make=lambda v: _crush(sr, horizon_ratio=v, device=device)
    )
    for r in rows:
        r["spacing_ratio"] = sr
    return _relative_to(rows, rows[-1])  # largest horizon = most neighbours (finest nonlocal sum)


def ladder_adr_tolerance(values, *, device, quick):
    sr = 0.15 if quick else 0.11
    rows = _pd_ladder(
        "adr_tolerance",
        sorted(values, reverse=True),
        device=device,
        make=lambda v: _crush(sr, device=device, solver=lambda s: dataclasses.replace(s, tolerance=v)),
    )
    return _relative_to(rows, rows[-1])


def ladder_adr_iterations(values, *, device, quick):
    sr = 0.15 if quick else 0.11
    rows = _pd_ladder(
        "adr_iterations",
        sorted(values),
        device=device,
        make=lambda v: _crush(sr, device=device, solver=lambda s: dataclasses.replace(s, max_iterations=int(v))),
    )
    return _relative_to(rows, rows[-1])


# ----------------------------------------------------------------------------- Thornton


@contextlib.contextmanager
def _nscd_overrides(**nscd):
    """Inject [nscd] keys (sor, dt) into the scene that coupling.triaxial.thornton.run_thornton builds.

    run_thornton takes ``iterations`` and ``tolerance`` but not ω or dt; it builds its scene
    with ``coupling.sim.scene.scene_from_dict`` (imported at call time), which is wrapped here.
    """
    import coupling.sim.scene as S

    original = S.scene_from_dict

    def patched(data, **kw):
        data = json.loads(json.dumps(data))
        data.setdefault("nscd", {}).update(nscd)
        return original(data, **kw)

    S.scene_from_dict = patched
    try:
        yield
    finally:
        S.scene_from_dict = original


def _thornton(*, device, iterations=1000, tolerance=1e-9, omega=1.0, dt=1e-5, size=6):
    from coupling.triaxial.thornton import run_thornton

    ramp = max(10, int(round(200 * 1.0e-5 / dt)))  # same physical loading rate for every dt
    interval = max(1, int(round(10 * 1.0e-5 / dt)))
    t0 = time.perf_counter()
    with _nscd_overrides(sor=float(omega), dt=float(dt)):
        out = run_thornton(
            packing="fcc",
            friction=0.3,
            size=size,
            iterations=int(iterations),
            tolerance=float(tolerance),
            ramp_steps=ramp,
            interval=interval,
            device=device,
        )
    wall = time.perf_counter() - t0
    peak = out["peak_ratio"]
    return {
        "theory": out["theory"],
        "peak_ratio": peak,
        "error": abs(peak - out["theory"]) / out["theory"],
        "onset_platen_ratio": out["onset_platen_ratio"],
        "onset_error": out["onset_error"],
        "spheres": out["spheres"],
        "steps": out["steps"],
        "wall_s": wall,
        "reference": "Thornton 2(1+μ)/(1−μ) = 3.714",
    }


_WARM = set()


def _warm_up(device):
    """One tiny Thornton run so kernel compilation is not timed in the first ladder value."""
    if device in _WARM:
        return
    from coupling.triaxial.thornton import run_thornton

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_thornton(packing="fcc", size=3, ramp_steps=10, interval=5, iterations=10, device=device)
    _WARM.add(device)


def _thornton_ladder(name, values, *, device, kw, **fixed):
    _warm_up(device)
    rows = []
    for v in values:
        row = _thornton(device=device, **{**fixed, kw: v})
        row.update({"ladder": name, "value": v, "sweeps": fixed.get("iterations", v if kw == "iterations" else 1000)})
        rows.append(row)
        print(
            f"  {name} = {v:g}: σ1/σ3 {row['peak_ratio']:.4f} (error {100 * row['error']:.2f} %), "
            f"{row['wall_s']:.1f} s",
            flush=True,
        )
    return rows


def ladder_pgs_iterations(values, *, device, quick):
    return _thornton_ladder("pgs_iterations", values, device=device, kw="iterations")


def ladder_pgs_tolerance(values, *, device, quick):
    return _thornton_ladder("pgs_tolerance", values, device=device, kw="tolerance", iterations=300)


def ladder_omega(values, *, device, quick):
    # at the scene default of 100 sweeps, where over-relaxation can matter
    return _thornton_ladder("omega", values, device=device, kw="omega", iterations=100)


def ladder_dt(values, *, device, quick):
    return _thornton_ladder("dt", values, device=device, kw="dt", iterations=300)


# ----------------------------------------------------------------------------- decomposition


def _test_fragments(h):
    """Non-convex fragments as lattice cells (ijk): lattice-aligned L, U and T bars (flat
    faces), and staircase-surfaced ones like PD fragments: a peanut (two overlapping balls),
    a bent rod (quarter torus) and a seeded random-walk blob."""
    shapes = {}
    n = 10
    shapes["L"] = np.array([[i, j, k] for i in range(n) for j in range(n) for k in range(4) if i < 4 or j < 4])
    shapes["U"] = np.array(
        [[i, j, k] for i in range(n) for j in range(n) for k in range(4) if j < 3 or i < 3 or i >= n - 3]
    )
    shapes["T"] = np.array(
        [[i, j, k] for i in range(n) for j in range(n) for k in range(3) if j >= n - 3 or abs(i - n // 2) < 2]
    )
    g = np.stack(np.meshgrid(*[np.arange(-12, 13)] * 3, indexing="ij"), -1).reshape(-1, 3)
    x = g.astype(np.float64)
    peanut = (np.linalg.norm(x - [-3.5, 0, 0], axis=1) < 5.0) | (np.linalg.norm(x - [3.5, 0, 0], axis=1) < 5.0)
    shapes["peanut"] = g[peanut]
    rho = np.hypot(x[:, 0], x[:, 1])
    arc = (np.hypot(rho - 8.0, x[:, 2]) < 2.6) & (x[:, 0] >= 0) & (x[:, 1] >= 0)
    shapes["arc"] = g[arc]
    rng = np.random.default_rng(7)
    cells = {(0, 0, 0)}
    cur = np.zeros(3, dtype=int)
    while len(cells) < 260:  # random walk of 3-cell-thick strokes
        cur = cur + rng.integers(-1, 2, 3)
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                cells.add((cur[0] + dx, cur[1] + dy, cur[2]))
    shapes["blob"] = np.array(sorted(cells))
    return {k: v.astype(np.int64) for k, v in shapes.items()}


def _shape_error(ijk, h, pieces, fine=3):
    """|cells xor pieces| / |cells| sampled at fine³ points per cell over the bounding box."""
    lo = ijk.min(axis=0) - 1
    hi = ijk.max(axis=0) + 1
    g = [np.arange(lo[a] * fine, (hi[a] + 1) * fine) for a in range(3)]
    X = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    pts = ((X + 0.5) / fine - 0.5) * h  # sample points, cell i spans [(i − ½) h, (i + ½) h]
    cell = np.floor(pts / h + 0.5).astype(np.int64)
    key = lambda a: (a[:, 0] * 1_000_003 + a[:, 1]) * 1_000_003 + a[:, 2]  # noqa: E731
    in_a = np.isin(key(cell), key(ijk))
    in_b = np.zeros(len(pts), dtype=bool)
    for p in pieces:
        normals = np.asarray(p.face_normals)
        offsets = np.einsum("ij,ij->i", normals, np.asarray(p.triangles)[:, 0])
        in_b |= np.all(pts @ normals.T <= offsets[None, :] + 1e-12, axis=1)
    return float(np.sum(in_a ^ in_b) / np.sum(in_a))


def _body_of(ijk, h, *, threshold, decompose_threshold, smoothing=40):
    """Rigid body of a fragment by the code's rule: convex hull if convexity > threshold,
    else CoACD pieces of the (Taubin-smoothed) voxel surface. Returns (pieces, convexity, fallback)."""
    from geometry.fragments import fragment_polyhedron

    shape = fragment_polyhedron(ijk.astype(np.float64) * h, h)
    if shape.is_convex(convexity_threshold=threshold, small_diameter=1e-9):
        return [shape.hull], shape.convexity, False
    res = shape.decompose(threshold=decompose_threshold, smoothing_iterations=int(smoothing))
    return res.pieces, shape.convexity, res.fallback


def _bodies_of(frags, h, **rule):
    """Every fragment of ``frags`` (name → voxels) made a body by :func:`_body_of` (keywords
    ``rule``): the shape errors (name → error), the piece counts, the CoACD fallbacks and the
    wall time (s)."""
    t0 = time.perf_counter()
    errs, npieces, fb = {}, [], 0
    for name, ijk in frags.items():
        pieces, _conv, fallback = _body_of(ijk, h, **rule)
        errs[name] = _shape_error(ijk, h, pieces)
        npieces.append(len(pieces))
        fb += int(fallback)
    return errs, npieces, fb, time.perf_counter() - t0


def _shape_row(ladder, value, errs, npieces, wall, reference, **extra) -> dict:
    """One rung of a fragment-shape ladder: mean and largest shape error, mean piece count, the
    ``extra`` items, wall time (s) and the reference fragments."""
    return {
        "ladder": ladder,
        "value": value,
        "error": float(np.mean(errs)),
        "max_error": float(np.max(errs)),
        "pieces": float(np.mean(npieces)),
        **extra,
        "wall_s": wall,
        "reference": reference,
    }


def ladder_coacd_threshold(values, *, device, quick):
    h = 1.0e-4
    frags = _test_fragments(h)
    rows = []
    for v in sorted(values, reverse=True):
        errs, npieces, fb, wall = _bodies_of(frags, h, threshold=1.0, decompose_threshold=v)
        errs = list(errs.values())
        ref = "cells of 6 fragments (L, U, T, peanut, arc, blob)"
        rows.append(_shape_row("coacd_threshold", v, errs, npieces, wall, ref, fallbacks=fb))
        print(
            f"  coacd_threshold = {v:g}: shape error {100 * np.mean(errs):.1f} %, "
            f"{np.mean(npieces):.1f} pieces, {wall:.1f} s",
            flush=True,
        )
    return rows


def ladder_decompose_smoothing(values, *, device, quick):
    """Taubin smoothing iterations of the voxel surface before CoACD (FragmentShape.decompose)."""
    h = 1.0e-4
    frags = _test_fragments(h)
    rows = []
    for v in sorted(values):
        errs, npieces, _fb, wall = _bodies_of(frags, h, threshold=1.0, decompose_threshold=0.05, smoothing=v)
        flat = float(np.mean([errs[k] for k in ("L", "U", "T")]))
        stair = float(np.mean([errs[k] for k in ("peanut", "arc", "blob")]))
        rows.append(
            {
                "ladder": "decompose_smoothing",
                "value": v,
                "error": float(np.mean(list(errs.values()))),
                "flat_faced_error": flat,
                "staircase_error": stair,
                "pieces": float(np.mean(npieces)),
                "wall_s": wall,
                "reference": "cells of 6 fragments (L, U, T flat-faced; peanut, arc, blob staircase)",
            }
        )
        print(
            f"  decompose_smoothing = {v:g}: shape error {100 * np.mean(list(errs.values())):.1f} % "
            f"(flat-faced {100 * flat:.1f} %, staircase {100 * stair:.1f} %), {np.mean(npieces):.1f} pieces, "
            f"{wall:.1f} s",
            flush=True,
        )
    return rows


def ladder_convexity_threshold(values, *, device, quick):
    """Fragments of a range of convexities (L-shapes of growing arm width) treated by the rule."""
    h = 1.0e-4
    frags = {}
    n = 10
    for arm in range(2, 10, 1):
        frags[f"L{arm}"] = np.array(
            [[i, j, k] for i in range(n) for j in range(n) for k in range(3) if i < arm or j < arm], dtype=np.int64
        )
    rows = []
    for v in sorted(values):
        errs, npieces, _fb, wall = _bodies_of(frags, h, threshold=v, decompose_threshold=0.05)
        errs = list(errs.values())
        ref = "cells of 8 L-shaped fragments (convexity 0.36-0.99)"
        rows.append(_shape_row("convexity_threshold", v, errs, npieces, wall, ref))
        print(
            f"  convexity_threshold = {v:g}: shape error {100 * np.mean(errs):.1f} % "
            f"(max {100 * np.max(errs):.1f} %), {np.mean(npieces):.2f} pieces, {wall:.1f} s",
            flush=True,
        )
    return rows


# ----------------------------------------------------------------------------- crushable run


def _crushable_run(interval, *, device, quick, out_dir):
    """A small crushable true triaxial run (run_scene with the "crushing" effect): final
    Hardin breakage B_r (equivalent diameters, fines counted below the cut-off), broken
    grains, d50 and wall time."""
    from coupling.io.records import read_snapshot
    from coupling.jobs.run import run_scene
    from coupling.post.analysis import equivalent_diameter, hardin_breakage
    from coupling.sim.scene import scene_from_dict

    n = 40 if quick else 120
    scene = scene_from_dict(
        {
            "name": f"study_screen{interval}",
            "seed": 3,
            "effects": ["friction", "servo_walls", "crushing"],
            "specimen": {
                "count": n,
                "diameter": 1.0e-3,
                "min_consolidation_steps": 200,
                "max_consolidation_steps": 20000,
            },
            "nscd": {"iterations": 200, "device": device},
            "triaxial": {"sigma3": 12.0e6, "b": 0.5, "platen_velocity": 0.05, "target_strain": 0.25 if quick else 0.4},
            "crushing": {"screening_interval_steps": int(interval), "relax_steps": 300},
            "pd": {"spacing_ratio": 0.15 if quick else 0.11, "device": device},
            "output": {"interval_steps": 50, "snapshot_steps": 50 * 1000},
        }
    )
    t0 = time.perf_counter()
    summary = run_scene(scene, out_dir=out_dir / f"screen{interval}", progress=False)
    wall = time.perf_counter() - t0
    snap = read_snapshot(out_dir / f"screen{interval}" / scene.output.file)
    vol = np.asarray(snap["bodies"]["volume"], dtype=np.float64)
    d = equivalent_diameter(vol)
    fines = float(summary.get("fines_volume_m3", 0.0) or 0.0)
    d0 = np.full(n, 1.0e-3)
    v0 = np.pi / 6 * d0**3
    br = hardin_breakage(d0, v0, d, vol, fines_volume=fines)
    order = np.argsort(d)
    cum = np.cumsum(vol[order]) / (vol.sum() + fines)
    d50 = float(d[order][np.searchsorted(cum, 0.5 - fines / (vol.sum() + fines))]) if cum[-1] > 0.5 else float("nan")
    return {
        "breakage_index": float(br),
        "broken_grains": int(summary.get("broken_grains", 0) or 0),
        "bodies_end": int(len(vol)),
        "d50_mm": d50 * 1e3,
        "screenings": int(summary.get("screenings", 0) or 0),
        "wall_s": wall,
        "steps": int(summary["steps"]),
    }


def ladder_screening_interval(values, *, device, quick, out_dir=None):
    import tempfile

    out_dir = Path(out_dir or tempfile.mkdtemp(prefix="pdnscd_study_"))
    rows = []
    for v in sorted(values):
        row = _crushable_run(v, device=device, quick=quick, out_dir=out_dir)
        row.update({"ladder": "screening_interval", "value": v})
        rows.append(row)
        print(
            f"  screening_interval = {v:g}: B_r {row['breakage_index']:.4f}, broken {row['broken_grains']}, "
            f"bodies {row['bodies_end']}, {row['wall_s']:.1f} s",
            flush=True,
        )
    ref = rows[0]  # the most frequent screening is the finest
    for r in rows:
        r["error"] = abs(r["breakage_index"] - ref["breakage_index"]) / max(abs(ref["breakage_index"]), 1e-12)
        r["reference"] = f"screening_interval = {ref['value']:g} (B_r of a small crushable run)"
    return rows


LADDERS = {
    "pd_spacing": ladder_pd_spacing,
    "adr_tolerance": ladder_adr_tolerance,
    "adr_iterations": ladder_adr_iterations,
    "horizon": ladder_horizon,
    "pgs_iterations": ladder_pgs_iterations,
    "pgs_tolerance": ladder_pgs_tolerance,
    "omega": ladder_omega,
    "dt": ladder_dt,
    "coacd_threshold": ladder_coacd_threshold,
    "decompose_smoothing": ladder_decompose_smoothing,
    "convexity_threshold": ladder_convexity_threshold,
    "screening_interval": ladder_screening_interval,
}


# ----------------------------------------------------------------------------- output


def _fmt(x):
    if isinstance(x, float):
        if x != x:
            return "nan"
        return f"{x:.3g}"
    return str(x)


def write_table(rows, path: Path, meta: dict) -> None:
    lines = [
        f"# Accuracy against cost ({meta['date']}, {meta['device']}, {meta['mode']})",
        "",
        f"Machine: {meta['machine']}; code: {meta.get('git', 'unknown')}. Wall times in seconds, one run "
        "each (shared CPU: ±20 %).",
        "",
    ]
    for name in LADDERS:
        sel = [r for r in rows if r["ladder"] == name]
        if not sel:
            continue
        lines += [f"## {name} ({UNITS[name]})", "", f"reference: {sel[0].get('reference', '')}", ""]
        extra = [
            k
            for k in (
                "peak_force_N",
                "strength_MPa",
                "fragments",
                "largest_fragment",
                "points",
                "peak_ratio",
                "onset_platen_ratio",
                "sweeps",
                "pieces",
                "max_error",
                "flat_faced_error",
                "staircase_error",
                "fallbacks",
                "breakage_index",
                "broken_grains",
                "bodies_end",
                "d50_mm",
                "screenings",
                "steps",
            )
            if k in sel[0]
        ]
        lines.append("| value | error | " + " | ".join(extra) + " | wall s |")
        lines.append("|---" * (len(extra) + 3) + "|")
        for r in sel:
            mark = " (default)" if math.isclose(float(r["value"]), DEFAULTS[name], rel_tol=1e-9) else ""
            lines.append(
                f"| {_fmt(r['value'])}{mark} | {_fmt(r['error'])} | "
                + " | ".join(_fmt(r[k]) for k in extra)
                + f" | {r['wall_s']:.1f} |"
            )
        lines.append("")
    path.write_text("\n".join(lines))


def write_plot(rows, path: Path, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in LADDERS if any(r["ladder"] == n for r in rows)]
    if not names:
        return
    cols = min(4, len(names))
    nrows = int(math.ceil(len(names) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(4.0 * cols, 3.3 * nrows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        sel = [r for r in rows if r["ladder"] == name]
        t = np.array([r["wall_s"] for r in sel])
        e = np.array([r["error"] for r in sel], dtype=np.float64)
        # errors as measured: a zero error (the reference row itself) cannot be drawn on a log
        # axis and is marked on the bottom edge instead of being lifted to an invented floor
        pos = e > 0
        ax.loglog(t[pos], e[pos], "o-")
        for r, ti, ei in zip(sel, t, e):
            if ei > 0:
                ax.annotate(_fmt(r["value"]), (ti, ei), textcoords="offset points", xytext=(3, 3), fontsize=7)
            elif ei == 0:
                ax.annotate(
                    f"{_fmt(r['value'])} (reference, error 0)",
                    (ti, 0.0),
                    xycoords=("data", "axes fraction"),
                    textcoords="offset points",
                    xytext=(3, 3),
                    fontsize=7,
                )
        ax.set_title(f"{name} ({UNITS[name]})", fontsize=9)
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel("relative error")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle(f"pdnscd accuracy vs cost — {meta['device']}, {meta['date']}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="short ladders (~5 min on 2 CPU cores)")
    g.add_argument("--full", action="store_true", help="full ladders (hours on a CPU; use a GPU)")
    p.add_argument("--only", nargs="*", choices=sorted(LADDERS), help="run only these ladders")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "study_out"))
    a = p.parse_args(argv)
    mode = "full" if a.full else "quick"
    values = FULL if a.full else QUICK
    names = a.only or [n for n in LADDERS if n != "screening_interval" or a.full]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "device": a.device,
        "mode": mode,
        "machine": f"{platform.machine()} {platform.processor() or ''} ({platform.node()})".strip(),
    }
    try:
        import subprocess

        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "pd", "nscd", "geometry", "coupling"],
            cwd=ROOT,
            capture_output=True,
            text=True,
        ).stdout.strip()
        meta["git"] = head + (" + uncommitted changes in pd/nscd/geometry/coupling" if dirty else "")
    except OSError:
        meta["git"] = "unknown"
    rows = []
    t0 = time.perf_counter()
    for name in names:
        print(f"[{name}]", flush=True)
        rows += LADDERS[name](values[name], device=a.device, quick=not a.full)
        (out / "study.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    meta["total_wall_s"] = time.perf_counter() - t0
    (out / "study.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    write_table(rows, out / "study.md", meta)
    write_plot(rows, out / "study.png", meta)
    print(f"wrote {out / 'study.md'}, {out / 'study.png'} ({meta['total_wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
