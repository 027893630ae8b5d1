"""Benchmark: convex narrow phase of a dense packing of convex polyhedra (fragments).

The packing is a Voronoi tessellation of a jittered cubic lattice (spacing 1 mm): every cell
is a convex polyhedron (~20–35 vertices) touching its neighbours face to face, like the
fragments of crushed grains under pressure. Each cell is scaled about its centroid by a
random factor so contact gaps range over about ±0.3 % of the size (within the contact margin),
or all positive / all negative to time the GJK path (separated within the margin) and the
SAT path (penetrating) on their own.

    python benchmarks/bench_nscd_convex.py [--cells 17] [--budget 32] [--repeat 5] [--device cpu]

Prints JSON: pairs, contacts, ms per narrow-phase call, µs per pair, for each gap mix.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import sys
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/bench_nscd_convex.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def voronoi_cells(n: int, spacing: float, rng, jitter: float = 0.3):
    """Bounded Voronoi cells of the n³ interior points of a jittered (n+2)³ lattice."""
    from scipy.spatial import Voronoi

    g = np.arange(-1, n + 1, dtype=np.float64)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = (pts + rng.uniform(-jitter, jitter, pts.shape)) * spacing
    interior = np.all((pts / spacing > -0.5) & (pts / spacing < n - 0.5), axis=1)
    ijk = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    interior = np.all((ijk >= 0) & (ijk < n), axis=1)
    vor = Voronoi(pts)
    cells = []
    for i in np.nonzero(interior)[0]:
        region = vor.regions[vor.point_region[i]]
        assert -1 not in region
        cells.append(vor.vertices[region])
    return cells


def build_scene(n: int, budget: int, scale_range, rng, device):
    from nscd.convex import build_convex_hull
    from nscd.model import ModelBuilder

    cells = voronoi_cells(n, 1.0e-3, rng)
    b = ModelBuilder(gravity=(0.0, 0.0, 0.0))
    hulls, centres = [], []
    lo, hi = scale_range
    for k, v in enumerate(cells):
        c = v.mean(axis=0)
        s = rng.uniform(lo, hi)
        h = build_convex_hull((v - c) * s, max_vertices=budget, name=f"cell {k}")
        hulls.append(h)
        centres.append(c)
    centres = np.asarray(centres)
    m = len(hulls)
    ids = b.add_bodies(positions=centres, masses=np.ones(m), inertias=np.ones((m, 3)) * 1e-9)
    b.add_shapes_convex(bodies=ids, hulls=hulls)
    model = b.finalize(device)
    nverts = np.array([h.vertex_count for h in hulls])
    return model, nverts


def bench(n: int, budget: int, scale_range, repeat: int, device: str, seed: int = 7) -> dict:
    import warp as wp

    from nscd.collision import CollisionPipeline
    from nscd.convex import launch_convex_narrow_phase

    rng = np.random.default_rng(seed)
    model, nverts = build_scene(n, budget, scale_range, rng, device)
    pipe = CollisionPipeline(model, margin=0.03e-3)
    contacts = pipe.contacts()
    state = model.state()
    pipe.collide(state, contacts)  # compile + warm up
    bp = pipe.broadphase
    pairs = int(bp.pair_count.numpy()[0])
    t_bp = []
    t_np = []
    for _ in range(repeat):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        bp.find_pairs(state)
        wp.synchronize_device(device)
        t1 = time.perf_counter()
        contacts.count.zero_()
        launch_convex_narrow_phase(
            model=model,
            shape_world_q=bp.shape_world_q,
            pair_shape=bp.pair_shape,
            pair_count=bp.pair_count,
            pair_capacity=bp.pair_capacity,
            contacts=contacts,
            margin=pipe.margin,
        )
        wp.synchronize_device(device)
        t2 = time.perf_counter()
        t_bp.append(t1 - t0)
        t_np.append(t2 - t1)
    contacts.check_overflow()
    r = contacts.numpy()
    pair_ids = r["shape_a"].astype(np.int64) * model.shape_count + r["shape_b"]
    per_pair = np.bincount(np.unique(pair_ids, return_counts=True)[1])
    ms = 1e3 * float(np.median(t_np))
    return {
        "polyhedra": int(model.shape_count),
        "vertices_mean": float(nverts.mean()),
        "vertices_max": int(nverts.max()),
        "scale_range": list(scale_range),
        "pairs": pairs,
        "contacts": int(r["count"]),
        "touching_pairs": int(len(np.unique(pair_ids))),
        "points_per_pair_histogram": per_pair.tolist(),
        "gap_min_m": float(r["gap"].min()) if r["count"] else None,
        "gap_max_m": float(r["gap"].max()) if r["count"] else None,
        "narrow_phase_ms": ms,
        "narrow_phase_us_per_pair": 1e3 * ms / max(pairs, 1),
        "broad_phase_ms": 1e3 * float(np.median(t_bp)),
        "device": device,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=17, help="cells per side (17³ = 4913 polyhedra)")
    ap.add_argument("--budget", type=int, default=32, help="hull vertex budget")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    import warp as wp

    wp.config.quiet = True
    wp.init()
    out = []
    for label, rng_scale in (
        ("mixed", (0.997, 1.002)),
        ("separated", (0.994, 0.999)),
        ("penetrating", (1.0005, 1.002)),
    ):
        res = bench(args.cells, args.budget, rng_scale, args.repeat, args.device)
        res["case"] = label
        out.append(res)
        print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
