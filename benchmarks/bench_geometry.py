"""Geometry speed: lattice generation, fragment shapes and CoACD decomposition.

    python benchmarks/bench_geometry.py [--repeat 3] [--json]
    python benchmarks/bench_geometry.py --workers 0 [--grains 80] [--fragments FILE] [--profile] [--json]

Targets (2-core CPU): lattice_points of a sphere at 3 000 / 30 000 points < 0.1 s;
fragment_polyhedron of a 3 000-point fragment < 0.1 s; decomposition of a non-convex
~2 300-point fragment (sphere with a quarter removed) < 2 s. Prints the best of
``--repeat`` runs for each (wall and CPU time); the target is checked on CPU time, which a
shared, loaded machine inflates less than wall time.

``--workers N``: the geometry phase of one screening instead, the child shapes of
``--grains`` broken grains (coupling.breakage.replacement.children_from_fragments, the hook's
[crushing] defaults): the plain serial loop (BLAS threads as they are), the serial loop of
``geometry_workers = 1`` (BLAS on one thread) and a :class:`coupling.breakage.geometry_pool.GeometryPool`
of N workers (0: automatic, min(grains, usable CPUs, 8)), all checked identical; prints the
wall time of each (best of ``--repeat``, after one grain to warm up; the pool's first call
with its start-up, then the best of ``--repeat`` warm calls), ms per grain and the speed-ups. The grains: ``--fragments FILE`` (a pickle of :func:`save_grains`: PD fragments of
real breakages, e.g. from coupling.breakage.pd_exchange.analyse_grains), else synthetic ones: lattice
points (h = 0.055 d) of 1 mm spheres and, for ``--child-share`` of them, of convex children
of such spheres, broken as the PD breaks them under contact pairs (a rough split near the
middle and/or a pair of chips at the ends of a diameter: 2-4 fragments), pieces under 3 %
left as fines. ``--concave`` makes the parents 1.6 mm spheres with a slot cut in: a C-shaped (CoACD
compound) fragment and the slab. ``--profile``: where the serial time goes (fragment shape, CoACD, clipping, mass
properties, separation, vertex budget, rest), with BLAS on one thread and as it is.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/bench_geometry.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def best_of(fn, repeat):
    """Best wall time and best CPU (process) time over ``repeat`` calls, and the last result."""
    walls, cpus = [], []
    out = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return (min(walls), min(cpus)), out


def save_grains(path, grains) -> None:
    """Broken grains (dicts of children_from_fragments' keywords but ``options``) to a pickle."""
    import pickle

    with open(path, "wb") as f:
        pickle.dump([{k: v for k, v in g.items() if k != "options"} for g in grains], f)


def load_grains(path) -> list:
    import pickle

    with open(path, "rb") as f:  # a file of save_grains (trusted: your own)
        return pickle.load(f)


def _split(pts, h, rng, *, fines: float = 0.03):
    """FragmentPoints of ``pts`` broken like the PD breaks a grain under contact pairs: a
    rough split near the middle (60 % of the grains) and/or a pair of chips (4-9 % of the
    points each) at the two ends of a random diameter; pieces under 3 % are fines."""
    from coupling.breakage.pd_exchange import FragmentPoints

    x = pts - pts.mean(axis=0)
    size = float(np.ptp(pts, axis=0).max())

    def rough(scale):
        w = rng.normal(size=(3, 3)) * 6.0 / size
        return scale * size * (np.sin(x @ w[0]) * np.cos(x @ w[1]) + 0.5 * np.sin(x @ w[2]))

    label = np.zeros(len(pts), dtype=np.int64)
    split = rng.uniform() < 0.6
    if split:
        n = rng.normal(size=3)
        label[(x @ (n / np.linalg.norm(n)) + rough(0.03)) > rng.uniform(-0.15, 0.15) * size] = 1
    if not split or rng.uniform() < 0.5:
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        for sign, lab in ((1.0, 2), (-1.0, 3)):
            s = sign * (x @ u) + rough(0.01)
            label[s > np.quantile(s, 1.0 - rng.uniform(0.04, 0.09))] = lab
    frs = []
    for lab in np.unique(label):
        m = label == lab
        if np.count_nonzero(m) >= fines * len(pts):
            frs.append(FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3))
    frs.sort(key=lambda f: -len(f.points))
    return frs


def sphere_children(fragments, diameter: float, *, gc: float = 15.0, options=None) -> list:
    """``children_from_fragments`` of a sphere of ``diameter`` (volume πd³/6) at the origin,
    unrotated, of G_c ``gc``; ``options`` None: convex children (``concave_fragments=False``)."""
    from coupling.breakage.replacement import ReplacementOptions, children_from_fragments

    return children_from_fragments(
        fragments,
        parent_position=np.zeros(3),
        parent_orientation=np.array([0, 0, 0, 1.0]),
        parent_volume=np.pi / 6 * diameter**3,
        parent_gc=gc,
        parent_radius=0.5 * diameter,
        options=ReplacementOptions(concave_fragments=False) if options is None else options,
    )


def synthetic_grains(
    n: int, *, seed: int = 0, spacing_ratio: float = 0.055, child_share: float = 0.4, concave: bool = False
) -> list:
    """``n`` broken grains (children_from_fragments keywords but options): module doc."""
    from coupling.breakage.pd_exchange import grain_lattice

    rng = np.random.default_rng(seed)
    out = []
    d = 1.6e-3 if concave else 1.0e-3
    V = np.pi / 6 * d**3
    while len(out) < n:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        base = dict(
            parent_position=rng.uniform(-5e-3, 5e-3, 3), parent_orientation=q, parent_gc=15.0 * rng.uniform(0.5, 2)
        )
        pts, h = grain_lattice(volume=V, spacing_ratio=spacing_ratio, radius=0.5 * d)
        if concave:  # a slot cut into the sphere (a C, convexity 0.74) and the slab it leaves
            from scipy.spatial.transform import Rotation

            from coupling.breakage.pd_exchange import FragmentPoints

            x = (pts - pts.mean(axis=0)) @ Rotation.random(random_state=rng).as_matrix()
            slab = (np.abs(x[:, 1]) < rng.uniform(0.1, 0.14) * d) & (x[:, 0] > -rng.uniform(0.1, 0.2) * d)
            frs = [FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3) for m in (~slab, slab)]
            out.append(dict(fragments=frs, parent_volume=V, parent_radius=0.5 * d, parent_pieces=None, **base))
            continue
        frs = _split(pts, h, rng)
        if len(frs) < 2:
            continue
        if rng.uniform() >= child_share:
            out.append(dict(fragments=frs, parent_volume=V, parent_radius=0.5 * d, parent_pieces=None, **base))
            continue
        # a child of that sphere breaks: its convex pieces are the parent, lattice at h = 0.055 d_eq
        kids = sphere_children(frs, d)
        k = kids[0]
        pts2, h2 = grain_lattice(volume=k.material_volume, spacing_ratio=spacing_ratio, pieces=k.pieces)
        frs2 = _split(pts2, h2, rng)
        if len(frs2) < 2:
            continue
        out.append(
            dict(fragments=frs2, parent_volume=k.material_volume, parent_radius=0.0, parent_pieces=k.pieces, **base)
        )
    return out


_PROFILE_PARTS = (
    ("geometry.fragments", "fragment_polyhedron", "fragment shape (cell hull, convexity, vertex budget)"),
    ("geometry.fragments.FragmentShape", "decompose", "CoACD decomposition (voxel surface, smoothing, CoACD)"),
    ("coupling.breakage.replacement", "_simplify_piece", "CoACD piece vertex budget"),
    ("coupling.breakage.replacement", "_fit_inside_parent", "clip to the parent"),
    ("coupling.breakage.replacement", "compound_mass_properties", "mass properties"),
    ("coupling.breakage.replacement", "_separate_children", "separation of the children (SAT, cuts)"),
    ("coupling.breakage.replacement", "_vertex_budget", "final vertex budget"),
)


def profile_split(grains, opts, *, one_blas_thread: bool = True) -> dict:
    """Seconds per part of children_from_fragments over ``grains`` (serial; wrappers on the
    module functions, exclusive: none of the parts calls another); BLAS on one thread
    (coupling.breakage.geometry_pool.single_blas_thread, as geometry_workers does) or as it is."""
    import contextlib
    import importlib

    from coupling.breakage.geometry_pool import single_blas_thread
    from coupling.breakage.replacement import children_from_fragments

    spent = {label: 0.0 for *_x, label in _PROFILE_PARTS}
    saved = []
    for mod, name, label in _PROFILE_PARTS:
        if mod.endswith("FragmentShape"):
            owner = importlib.import_module(mod.rsplit(".", 1)[0]).FragmentShape
        else:
            owner = importlib.import_module(mod)
        fn = getattr(owner, name)

        def timed(*a, _fn=fn, _label=label, **k):
            t = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                spent[_label] += time.perf_counter() - t

        saved.append((owner, name, fn))
        setattr(owner, name, timed)
    try:
        with single_blas_thread() if one_blas_thread else contextlib.nullcontext():
            t0 = time.perf_counter()
            for g in grains:
                children_from_fragments(**g, options=opts)
            total = time.perf_counter() - t0
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    spent["rest (parent planes, poses, eq. 4)"] = total - sum(spent.values())
    return {
        "total_s": total,
        "per_grain_ms": 1e3 * total / max(len(grains), 1),
        "parts_s": spent,
        "parts_share": {k: v / total for k, v in spent.items()},
    }


def _same(a, b) -> bool:
    """Child lists of one grain bit for bit the same (pieces, pose, masses, inertia, G_c ...)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if len(x.pieces) != len(y.pieces):
            return False
        for (v1, f1), (v2, f2) in zip(x.pieces, y.pieces):
            if not (np.array_equal(v1, v2) and np.array_equal(f1, f2)):
                return False
        for k in ("position", "orientation", "centroid_parent_frame", "inertia_per_density"):
            if not np.array_equal(getattr(x, k), getattr(y, k)):
                return False
        for k in (
            "material_volume",
            "geometric_volume",
            "gc",
            "convexity",
            "shrink",
            "compound",
            "decomposition_fallback",
            "points",
        ):
            if getattr(x, k) != getattr(y, k):
                return False
    return True


def bench_workers(args) -> dict:
    """Serial vs pool geometry of one screening's broken grains (module doc)."""
    from coupling.breakage.geometry_pool import GeometryPool, automatic_workers, children_of_grains, usable_cpus
    from coupling.breakage.hook import CrushingConfig
    from coupling.breakage.replacement import ReplacementOptions

    t0 = time.perf_counter()
    if args.fragments:
        grains = load_grains(args.fragments)[: args.grains]
        source = str(args.fragments)
    else:
        grains = synthetic_grains(args.grains, seed=args.seed, child_share=args.child_share, concave=args.concave)
        source = "synthetic" + (" concave" if args.concave else f" child_share={args.child_share}")
    t_make = time.perf_counter() - t0
    c = CrushingConfig()
    opts = ReplacementOptions(
        convexity_threshold=c.convexity_threshold,
        convex_diameter=c.convex_diameter,
        concave_fragments=True,
        decomposition_threshold=c.decomposition_threshold,
        decomposition_smoothing=c.decomposition_smoothing,
        decomposition_time_limit=c.decomposition_time_limit,
        max_pieces=c.max_pieces,
        max_hull_vertices=c.max_hull_vertices,
        weibull_modulus=c.weibull_modulus,
        seed=1,
    )
    jobs = [dict(g, options=opts) for g in grains]
    row = {
        "case": "geometry of one screening",
        "source": source,
        "grains": len(jobs),
        "fragments": int(sum(len(g["fragments"]) for g in grains)),
        "points": int(sum(len(f.points) for g in grains for f in g["fragments"])),
        "polyhedral_parents": int(sum(g["parent_radius"] <= 0 for g in grains)),
        "make_s": t_make,
        "nproc": os.cpu_count(),
        "usable_cpus": usable_cpus(),
        "workers_setting": args.workers,
    }
    children_of_grains(jobs[:1])  # first-call imports and caches out of the timings
    serial = GeometryPool(1)  # geometry_workers = 1: the same loop, BLAS on one thread
    row["serial_plain_s"] = row["serial_s"] = math.inf
    for _ in range(max(1, args.repeat)):  # best of --repeat, the two loops alternating
        t = time.perf_counter()
        plain = children_of_grains(jobs)  # the loop as before this pool: BLAS threads as they are
        row["serial_plain_s"] = min(row["serial_plain_s"], time.perf_counter() - t)
        t = time.perf_counter()
        ref = serial.map(jobs)
        row["serial_s"] = min(row["serial_s"], time.perf_counter() - t)
    row["compound_children"] = int(sum(k.compound for kids in ref for k in kids))
    pool = GeometryPool(args.workers, min_jobs=1, min_start_jobs=1)
    try:
        t = time.perf_counter()
        cold = pool.map(jobs)
        row["pool_cold_s"] = time.perf_counter() - t  # start-up included
        row["pool_start_s"] = pool.start_time
        row["pool_workers"] = pool.size
        row["pool_workers_used"] = pool.last_workers
        warm = []
        for _ in range(max(1, args.repeat)):
            t = time.perf_counter()
            out = pool.map(jobs)
            warm.append(time.perf_counter() - t)
        row["pool_warm_s"] = min(warm)
    finally:
        pool.close()
    row["identical"] = bool(
        all(_same(a, b) for a, b in zip(ref, cold))
        and all(_same(a, b) for a, b in zip(ref, out))
        and all(_same(a, b) for a, b in zip(ref, plain))
    )
    row["serial_plain_ms_per_grain"] = 1e3 * row["serial_plain_s"] / len(jobs)
    row["serial_ms_per_grain"] = 1e3 * row["serial_s"] / len(jobs)
    row["pool_warm_ms_per_grain"] = 1e3 * row["pool_warm_s"] / len(jobs)
    row["speedup_warm"] = row["serial_s"] / row["pool_warm_s"]
    row["speedup_cold"] = row["serial_s"] / row["pool_cold_s"]
    row["automatic_workers"] = automatic_workers()
    if args.profile:
        row["profile"] = profile_split(grains, opts)
        row["profile_blas_as_is"] = profile_split(grains, opts, one_blas_thread=False)
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="geometry phase of one screening: serial vs a pool of this many workers (0 automatic)",
    )
    parser.add_argument("--grains", type=int, default=80, help="broken grains of the --workers case")
    parser.add_argument("--fragments", default=None, help="pickle of save_grains (PD fragments) for --workers")
    parser.add_argument("--child-share", type=float, default=0.4, help="synthetic grains that are children (polyhedra)")
    parser.add_argument(
        "--concave", action="store_true", help="synthetic 1.6 mm parents with a C-shaped (CoACD) fragment"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="with --workers: where the serial time goes")
    args = parser.parse_args(argv)
    if args.workers is not None:
        row = bench_workers(args)
        if args.json:
            print(json.dumps(row, indent=1))
        else:
            print(
                f"{row['case']}: {row['grains']} grains ({row['source']}), {row['fragments']} fragments, "
                f"{row['points']} points, {row['polyhedral_parents']} polyhedral parents, "
                f"{row['compound_children']} compound children; nproc {row['nproc']}, usable CPUs {row['usable_cpus']}"
            )
            print(
                f"  serial, BLAS threads as they are {row['serial_plain_s']:8.3f} s  "
                f"{row['serial_plain_ms_per_grain']:7.1f} ms/grain  (the loop before geometry_pool)"
            )
            print(
                f"  serial, one BLAS thread          {row['serial_s']:8.3f} s  {row['serial_ms_per_grain']:7.1f} ms/grain"
                f"  (geometry_workers = 1)"
            )
            print(
                f"  pool x{max(row['pool_workers'], 1)}, first call            {row['pool_cold_s']:8.3f} s  "
                f"(start-up {row['pool_start_s']:.3f} s)  {row['speedup_cold']:.2f}x the one-thread serial"
            )
            print(
                f"  pool x{max(row['pool_workers'], 1)}, warm                  {row['pool_warm_s']:8.3f} s  "
                f"{row['pool_warm_ms_per_grain']:7.1f} ms/grain  {row['speedup_warm']:.2f}x the one-thread serial, "
                f"{row['serial_plain_s'] / row['pool_warm_s']:.2f}x the plain loop"
            )
            print(f"  identical to serial: {row['identical']}")
            for key, what in (("profile", "one BLAS thread"), ("profile_blas_as_is", "BLAS threads as they are")):
                if key in row:
                    p = row[key]
                    print(f"  serial profile, {what}: {p['per_grain_ms']:.1f} ms/grain")
                    for k, v in sorted(p["parts_s"].items(), key=lambda kv: -kv[1]):
                        print(f"    {k:<56} {v:7.3f} s {100 * p['parts_share'][k]:5.1f} %")
        return 0 if row["identical"] else 1

    from geometry.fragments import fragment_polyhedron
    from geometry.lattice import lattice_points
    from geometry.mesh import sphere_mesh

    d = 1.7e-3
    mesh = sphere_mesh(d, subdivisions=3)
    rows = []
    for ratio, target in ((0.055, 0.1), (0.0255, 0.1)):
        h = ratio * d
        t, pts = best_of(lambda: lattice_points(mesh, h), args.repeat)
        rows.append(
            {
                "case": f"lattice_points sphere h={ratio}d",
                "points": len(pts),
                "seconds": t[0],
                "cpu_seconds": t[1],
                "target_s": target,
            }
        )
    h = 0.055 * d
    pts = lattice_points(mesh, h)
    t, frag = best_of(lambda: fragment_polyhedron(pts, h), args.repeat)
    rows.append(
        {
            "case": "fragment_polyhedron sphere",
            "points": len(pts),
            "seconds": t[0],
            "cpu_seconds": t[1],
            "target_s": 0.1,
        }
    )
    bitten = pts[~((pts[:, 0] > 0) & (pts[:, 1] > 0))]
    fb = fragment_polyhedron(bitten, h)
    t, res = best_of(lambda: fb.decompose(), args.repeat)
    rows.append(
        {
            "case": "decompose 3/4 sphere",
            "points": len(bitten),
            "pieces": len(res.pieces),
            "fallback": res.fallback,
            "convexity": fb.convexity,
            "seconds": t[0],
            "cpu_seconds": t[1],
            "target_s": 2.0,
        }
    )
    for r in rows:
        r["met"] = bool(r["cpu_seconds"] < r["target_s"])
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        for r in rows:
            extra = f" pieces={r['pieces']}" if "pieces" in r else ""
            print(
                f"{r['case']:<36} n={r['points']:>6}{extra}  {r['seconds'] * 1e3:8.1f} ms wall {r['cpu_seconds'] * 1e3:8.1f} ms cpu  target {r['target_s']} s  {'ok' if r['met'] else 'MISSED'}"
            )
    return 0 if all(r["met"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
