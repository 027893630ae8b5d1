"""Coupling benchmarks (docs/benchmarks.md, "## Coupling").

1. PD grains per second in one batch: N spheres (1 mm, G_c = 15 J/m^2) under diametral
   contact-force pairs of 0.6-1.4 x their splitting force, all in one PD model
   (coupling.pd_exchange.analyse_grains), at a given lattice spacing; timed after a 2-grain
   warm-up (kernel compilation and loading, reported as ``warmup_s``).
2. Time split per 1 % axial strain of a crushable triaxial run (NSCD / screening / PD /
   geometry / model rebuild), read from a run's ``/events/screening`` (the hook's cumulative
   timers) and ``/series``.

    python benchmarks/bench_coupling.py pd --grains 8 --spacing 0.1 [--device cuda:0]
    python benchmarks/bench_coupling.py split runs/crush_small/run.h5
    python benchmarks/bench_coupling.py run configs/triaxial_crush_small.toml --out runs/bench_crush
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def bench_pd(grains: int, spacing: float, device: str, kappa: float = 1.7, fast_math: bool = True) -> dict:
    from coupling.pd_exchange import GrainLoadCase, analyse_grains

    d, gc, E = 1.0e-3, 15.0, 100.0e9
    r = 0.5 * d
    unit = d**1.5 * math.sqrt(E * gc)
    ks = np.linspace(0.6, 1.4, grains) * kappa
    cases = [GrainLoadCase(body_id=i, volume=math.pi / 6 * d**3, gc=gc, position=np.zeros(3),
                           orientation=np.array([0, 0, 0, 1.0]), points=[[0, 0, r], [0, 0, -r]],
                           forces=[[0, 0, -k * unit], [0, 0, k * unit]], radius=r) for i, k in enumerate(ks)]
    t0 = time.perf_counter()
    res = analyse_grains(cases, youngs_modulus=E, poisson_ratio=0.15, density=2650.0, spacing_ratio=spacing,
                         horizon_ratio=3.015, loading_rate=1.6e6, load_step_time=6.25e-6,
                         iterations_per_load_step=500, device=device, fast_math=fast_math)
    wall = time.perf_counter() - t0
    return {"grains": grains, "spacing_ratio": spacing, "device": device, "fast_math": fast_math,
            "points": res.points, "bonds": res.bonds,
            "iterations": res.iterations, "load_steps": res.load_steps, "wall_time_s": wall,
            "build_s": res.build_time, "solve_s": res.solve_time, "solve_ms_per_iteration": 1e3 * res.solve_time / max(res.iterations, 1),
            "grains_per_second": grains / wall, "broken": int(sum(g.broken for g in res.grains)),
            "ns_per_bond_iteration": 1e9 * res.solve_time / max(res.bonds * res.iterations, 1)}


def time_split(path) -> dict:
    import h5py

    with h5py.File(path, "r") as f:
        eps1 = f["series"]["eps1"][()]
        g = f["events"]["screening"]
        n = int(g.attrs["rows"])
        split = {k[5:]: float(g[k][n - 1]) for k in g if k.startswith("time_")}
        strain = float(g["strain"][n - 1])
        cand = int(g["candidates"][:n].sum())
        brk = int(g["broken"][:n].sum())
        pd_time = float(g["pd_time"][:n].sum())
    strain_pct = 100.0 * max(strain, float(np.nanmax(eps1)) if eps1.size else 0.0)
    per = {k: v / strain_pct for k, v in split.items()} if strain_pct > 0 else {}
    return {"strain_percent": strain_pct, "total_s": split, "per_1pct_strain_s": per, "pd_grains": cand,
            "broken": brk, "pd_grains_per_second": cand / pd_time if pd_time > 0 else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pd")
    p.add_argument("--grains", type=int, default=8)
    p.add_argument("--spacing", type=float, default=0.1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--fast-math", choices=("on", "off"), default="on",
                   help="CUDA bond kernels with fast math (pd fast_math; the CPU ignores it)")
    s = sub.add_parser("split")
    s.add_argument("records")
    r = sub.add_parser("run")
    r.add_argument("scene")
    r.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.cmd == "pd":
        # warm-up: the first analysis compiles (CUDA) or loads the kernels; time the second
        t0 = time.perf_counter()
        fast = a.fast_math == "on"
        bench_pd(2, a.spacing, a.device, fast_math=fast)
        warmup = time.perf_counter() - t0
        out = bench_pd(a.grains, a.spacing, a.device, fast_math=fast)
        out["warmup_s"] = warmup
    elif a.cmd == "split":
        out = time_split(a.records)
    else:
        from coupling.run import run_scene
        from coupling.scene import load_scene

        summary = run_scene(load_scene(a.scene), out_dir=a.out, progress=False)
        out = {"summary": summary, "split": time_split(Path(a.out) / "run.h5")}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
