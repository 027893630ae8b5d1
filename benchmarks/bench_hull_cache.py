"""NSCD model rebuild after a breakage exchange with and without the body table's hull cache
(coupling/sim/simulation.py BodyTable.piece_hulls; docs/benchmarks.md "## Coupling").

An assembly of ``--spheres`` spheres (1 mm, cubic lattice) of which ``--convex`` are first
replaced by convex polyhedra (24-vertex random hulls inside the sphere, one rebuild); then one
more grain is replaced by two convex children (``Simulation.replace_bodies``, one rebuild),
timed (a) with the cache cleared before the exchange (every hull recomputed: the behaviour
before the cache) and (b) with the cache (hull data for the two children only). Both builds
give the same model arrays (checked).

    python benchmarks/bench_hull_cache.py --spheres 1000 --convex 200 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

if not __package__:  # run as a script (python benchmarks/bench_hull_cache.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

D = 1.0e-3


def _scene():
    from coupling.sim.scene import load_scene

    scene = load_scene(Path(__file__).resolve().parents[1] / "configs" / "triaxial_nc_small.toml")
    scene.nscd.iterations = 10
    return scene


def _convex_body(rng, radius):
    from coupling.breakage.replacement import compound_mass_properties
    from coupling.io.paraview import hull_triangles
    from coupling.sim.new_body import NewBody
    from scipy.spatial import ConvexHull

    u = rng.normal(size=(24, 3))
    v = 0.9 * radius * u / np.linalg.norm(u, axis=1)[:, None]
    hull = ConvexHull(v)
    v = v[hull.vertices]
    f = hull_triangles(v)  # outward faces
    vol, cen, inertia = compound_mass_properties([(v, f)])
    return NewBody(position=np.zeros(3), volume=vol, inertia_per_density=inertia, pieces=[(v - cen, f)])


def build_assembly(n_spheres: int, n_convex: int, seed: int = 0, run_module=None):
    import coupling.sim.simulation as R
    from coupling.triaxial.specimen import Specimen

    R = run_module or R
    rng = np.random.default_rng(seed)
    n1 = int(np.ceil(n_spheres ** (1 / 3)))
    g = np.stack(np.meshgrid(*[np.arange(n1)] * 3, indexing="ij"), -1).reshape(-1, 3)[:n_spheres]
    pos = (g + 0.5) * 1.05 * D
    L = n1 * 1.05 * D
    sp = Specimen(positions=pos, diameters=np.full(n_spheres, D), wall_position=np.array([0, L, 0, L, 0, L]))
    sim = R.Simulation.from_specimen(_scene(), sp)
    rows = rng.choice(n_spheres, n_convex, replace=False)
    reps = {}
    for r in rows:
        nb = _convex_body(rng, 0.5 * D)
        nb.position = pos[r]
        reps[int(sim.bodies.ids[r])] = [nb]
    sim.replace_bodies(reps)
    return sim, rng


def _children(sim, rng, run_module):
    """Two convex children (in the two halves of a sphere grain's place) for the timed exchange."""
    bt = sim.bodies
    row = int(np.flatnonzero(bt.radius > 0)[0])
    pos, _q = sim.grain_poses()
    kids = []
    for s in (-1, 1):
        nb = _convex_body(rng, 0.25 * D)
        nb.position = pos[row] + np.array([0.25 * D * s, 0, 0])
        kids.append(nb)
    return int(bt.ids[row]), kids


def model_arrays(model) -> dict:
    from nscd.convex import HULL_MODEL_ARRAYS

    shapes = ("shape_body", "shape_type", "shape_radius", "shape_transform")
    names = shapes + HULL_MODEL_ARRAYS + ("body_q", "body_inv_mass", "body_inv_inertia")
    return {k: getattr(model, k).numpy().copy() for k in names}


def bench(n_spheres: int, n_convex: int, repeat: int) -> dict:
    import coupling.sim.simulation as R

    out = {
        "spheres": n_spheres,
        "convex": n_convex,
        "no_cache_s": [],
        "cache_s": [],
        "hulls_computed_no_cache": 0,
        "hulls_computed_cache": 0,
    }
    for rep in range(repeat):
        for mode in ("no_cache", "cache"):
            sim, rng = build_assembly(n_spheres, n_convex, seed=rep)
            bid, kids = _children(sim, rng, R)
            if mode == "no_cache":
                sim.bodies.clear_hull_cache()
            c0 = R.HULL_STATS["computed"]
            t0 = time.perf_counter()
            sim.replace_bodies({bid: kids})
            dt = time.perf_counter() - t0
            out[f"{mode}_s"].append(dt)
            out[f"hulls_computed_{mode}"] = R.HULL_STATS["computed"] - c0
            arrays = model_arrays(sim.model)
            if mode == "no_cache":
                ref = arrays
            else:
                for k in ref:
                    if not np.array_equal(ref[k], arrays[k]):
                        raise AssertionError(f"cached rebuild differs from a fresh one in {k}")
    out["no_cache_median_s"] = float(np.median(out["no_cache_s"]))
    out["cache_median_s"] = float(np.median(out["cache_s"]))
    out["ratio"] = out["no_cache_median_s"] / out["cache_median_s"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spheres", type=int, default=1000)
    ap.add_argument("--convex", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    from coupling.sim.simulation import quiet_warp

    quiet_warp()
    res = bench(a.spheres, a.convex, a.repeat)
    print(
        f"rebuild after one exchange, {a.spheres - a.convex} spheres + {a.convex} convex bodies (+1 replaced by 2): "
        f"no cache {res['no_cache_median_s']:.3f} s ({res['hulls_computed_no_cache']} hulls computed), "
        f"cache {res['cache_median_s']:.3f} s ({res['hulls_computed_cache']} hulls computed), "
        f"ratio {res['ratio']:.1f}x"
    )
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
