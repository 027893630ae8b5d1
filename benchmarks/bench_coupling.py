"""Coupling benchmarks (docs/benchmarks.md, "## Coupling").

1. PD grains per second in one batch: N spheres (1 mm, G_c = 15 J/m^2) under diametral
   contact-force pairs of 0.6-1.4 x their splitting force, all in one PD model
   (coupling.breakage.pd_exchange.analyse_grains), at a given lattice spacing; timed after a 2-grain
   warm-up (kernel compilation and loading, reported as ``warmup_s``).
2. Time split per 1 % axial strain of a crushable triaxial run (NSCD / screening / PD /
   geometry / model rebuild), read from a run's ``/events/screening`` (the hook's cumulative
   timers) and ``/series``.
3. ``replace``: one breakage exchange, ``Simulation.replace_bodies`` (the hook's ``rebuild``
   timer), for N bodies and R replacements on a device. The assembly: the committed paper
   specimen (benchmarks/specimens/paper_5000_s12_agitated.h5 with
   configs/triaxial_crush_b0p5_s12.toml, 5000 spheres) or, with ``--grains N`` other than 5000,
   a cubic lattice of N spheres of 1 mm. R sphere grains (seeded choice) are each replaced by
   two convex children made the way the hook makes them (the grain's PD lattice split by a
   random plane, a 2 % chip of fines; ``children_from_fragments`` and ``ChildShape.new_body()``,
   so the rebuild computes their hull data as in a run). ``--rounds K`` repeats the exchange K
   times (round 2 onwards: an assembly holding convex bodies whose hull data is cached);
   ``--repeat M`` times each round's exchange M times from a snapshot of the state before it
   (fresh child objects each time: no hull reused) and reports the fastest and the median;
   ``hull_s`` is the part spent computing hull data (coupling.sim.simulation ``pieces_hull_data``, or
   ``piece_hull_data`` per piece in code before the batch); ``--profile``: cProfile of each
   round's first exchange (stderr).

    python benchmarks/bench_coupling.py pd --grains 8 --spacing 0.1 [--device cuda:0]
    python benchmarks/bench_coupling.py split runs/crush_small/run.h5
    python benchmarks/bench_coupling.py run configs/triaxial_crush_small.toml --out runs/bench_crush
    python benchmarks/bench_coupling.py replace --replace 500 [--grains 5000] [--rounds 2] [--repeat 3] [--device cuda:0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if not __package__:  # run as a script (python benchmarks/bench_coupling.py): this checkout's packages first
    sys.path.insert(0, str(ROOT))

PAPER_SPECIMEN = ROOT / "benchmarks" / "specimens" / "paper_5000_s12_agitated.h5"
PAPER_CONFIG = ROOT / "configs" / "triaxial_crush_b0p5_s12.toml"


def bench_pd(grains: int, spacing: float, device: str, kappa: float = 1.7, fast_math: bool = True) -> dict:
    from coupling.breakage.pd_exchange import analyse_grains, diametral_cases
    from pd.crushing import GrainAnalysisOptions
    from pd.model import Discretisation
    from pd.solver import ADROptions

    d, gc, E = 1.0e-3, 15.0, 100.0e9
    cases = diametral_cases(np.linspace(0.6, 1.4, grains) * kappa, diameter=d, gc=gc, youngs_modulus=E)
    t0 = time.perf_counter()
    options = GrainAnalysisOptions(
        discretisation=Discretisation(spacing_ratio=spacing),
        load_step_time=6.25e-6,
        adr=ADROptions(break_localisation=0.0, fast_math=fast_math),
    )
    res = analyse_grains(cases, options=options, device=device)
    wall = time.perf_counter() - t0
    return {
        "grains": grains,
        "spacing_ratio": spacing,
        "device": device,
        "fast_math": fast_math,
        "points": res.points,
        "bonds": res.bonds,
        "iterations": res.iterations,
        "load_steps": res.load_steps,
        "wall_time_s": wall,
        "build_s": res.build_time,
        "solve_s": res.solve_time,
        "solve_ms_per_iteration": 1e3 * res.solve_time / max(res.iterations, 1),
        "grains_per_second": grains / wall,
        "broken": int(sum(g.broken for g in res.grains)),
        "ns_per_bond_iteration": 1e9 * res.solve_time / max(res.bonds * res.iterations, 1),
    }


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
    return {
        "strain_percent": strain_pct,
        "total_s": split,
        "per_1pct_strain_s": per,
        "pd_grains": cand,
        "broken": brk,
        "pd_grains_per_second": cand / pd_time if pd_time > 0 else None,
    }


def replace_simulation(grains: int, device: str):
    """The committed paper specimen (5000 grains) or a cubic lattice of ``grains`` 1 mm spheres."""
    from coupling.sim.simulation import Simulation
    from coupling.sim.scene import load_scene
    from coupling.triaxial.specimen import Specimen, load_specimen

    scene = load_scene(PAPER_CONFIG)
    scene.nscd.device = device
    if grains == 5000 and PAPER_SPECIMEN.exists():
        sp = load_specimen(PAPER_SPECIMEN)
    else:
        d = 1.0e-3
        n1 = int(np.ceil(grains ** (1 / 3)))
        g = np.stack(np.meshgrid(*[np.arange(n1)] * 3, indexing="ij"), -1).reshape(-1, 3)[:grains]
        L = n1 * 1.02 * d
        sp = Specimen(
            positions=(g + 0.5) * 1.02 * d, diameters=np.full(grains, d), wall_position=np.array([0, L, 0, L, 0, L])
        )
    return Simulation.from_specimen(scene, sp, device=device)


def split_children(sim, rows, rng, *, spacing_ratio: float = 0.12):
    """``{body_id: [ChildShape, ...]}``: each grain of ``rows`` split in two by a random plane
    through its centre (2 % of its lattice points lost as fines), children as the hook makes them."""
    from coupling.breakage.pd_exchange import FragmentPoints, grain_lattice
    from coupling.breakage.replacement import ReplacementOptions, children_from_fragments

    bt = sim.bodies
    pos, quat = sim.grain_poses(rows)
    opts = ReplacementOptions(concave_fragments=False)
    out = {}
    for k, row in enumerate(rows):
        pts, h = grain_lattice(
            volume=bt.volume[row], spacing_ratio=spacing_ratio, radius=bt.radius[row], pieces=bt.pieces[row]
        )
        n = rng.normal(size=3)
        s = pts @ (n / np.linalg.norm(n))
        keep = np.ones(len(pts), dtype=bool)
        keep[np.argsort(s)[-max(1, int(0.02 * len(pts))) :]] = False
        frs = [
            FragmentPoints(points=pts[m], spacing=h, volume=np.count_nonzero(m) * h**3)
            for m in (keep & (s <= 0), keep & (s > 0))
            if np.count_nonzero(m) >= 8
        ]
        out[int(bt.ids[row])] = children_from_fragments(
            frs,
            parent_position=pos[k],
            parent_orientation=quat[k],
            parent_volume=bt.volume[row],
            parent_gc=15.0,
            parent_radius=bt.radius[row],
            parent_pieces=bt.pieces[row],
            options=opts,
        )
    return out


def bench_replace(
    grains: int, replace: int, rounds: int, device: str, seed: int = 0, profile: bool = False, repeat: int = 1
) -> dict:
    """``replace_bodies`` timed for ``replace`` sphere grains each split in two (see mode 3 of
    the module docstring)."""
    import coupling.sim.simulation as R

    hull_time = [0.0]

    def timed(fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                hull_time[0] += time.perf_counter() - t0

        return wrapper

    for name in ("piece_hull_data", "pieces_hull_data"):  # the latter: code with the batched hull build
        if hasattr(R, name):
            setattr(R, name, timed(getattr(R, name)))
    rng = np.random.default_rng(seed)
    sim = replace_simulation(grains, device)
    sim.step()  # kernels loaded/compiled, contacts exist
    out = {"grains": grains, "replace": replace, "device": str(sim.device), "rounds": []}
    for _r in range(rounds):
        bt = sim.bodies
        spheres = np.flatnonzero(bt.radius > 0)
        rows = np.sort(rng.choice(spheres, min(replace, spheres.size), replace=False))
        t0 = time.perf_counter()
        kids = split_children(sim, rows, rng)
        t_geom = time.perf_counter() - t0
        snap = sim.snapshot() if repeat > 1 else None
        times, hulls = [], []
        for k in range(repeat):
            if k:
                sim.restore(snap)
            reps = {bid: [c.new_body() for c in ks] for bid, ks in kids.items()}
            c0 = R.HULL_STATS["computed"]
            bodies_before = len(sim.bodies)
            if profile and k == 0:
                import cProfile
                import pstats

                pr = cProfile.Profile()
                pr.enable()
            hull_time[0] = 0.0
            t0 = time.perf_counter()
            sim.replace_bodies(reps)
            times.append(time.perf_counter() - t0)
            hulls.append(hull_time[0])
            if profile and k == 0:
                pr.disable()
                pstats.Stats(pr, stream=sys.stderr).sort_stats("cumulative").print_stats(30)
                pstats.Stats(pr, stream=sys.stderr).sort_stats("tottime").print_stats(20)
            computed = R.HULL_STATS["computed"] - c0
        t1 = time.perf_counter()
        sim.step()  # the first step after the exchange (contact buffers, kernels)
        t_step = time.perf_counter() - t1
        best = int(np.argmin(times))
        out["rounds"].append(
            {
                "bodies_before": bodies_before,
                "bodies_after": len(sim.bodies),
                "replaced": len(reps),
                "children": sum(len(v) for v in reps.values()),
                "pieces": sum(len(c.pieces or []) for v in reps.values() for c in v),
                "hulls_computed": computed,
                "replace_s": times[best],
                "hull_s": hulls[best],
                "replace_median_s": float(np.median(times)),
                "replace_all_s": times,
                "first_step_s": t_step,
                "children_geometry_s": t_geom,
            }
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pd")
    p.add_argument("--grains", type=int, default=8)
    p.add_argument("--spacing", type=float, default=0.1)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--fast-math",
        choices=("on", "off"),
        default="on",
        help="CUDA bond kernels with fast math (pd fast_math; the CPU ignores it)",
    )
    s = sub.add_parser("split")
    s.add_argument("records")
    r = sub.add_parser("run")
    r.add_argument("scene")
    r.add_argument("--out", required=True)
    x = sub.add_parser("replace", help="time Simulation.replace_bodies (one breakage exchange)")
    x.add_argument("--grains", type=int, default=5000)
    x.add_argument("--replace", type=int, default=500)
    x.add_argument("--rounds", type=int, default=2)
    x.add_argument("--repeat", type=int, default=1, help="time each round's exchange this many times (from a snapshot)")
    x.add_argument("--device", default="cpu")
    x.add_argument("--seed", type=int, default=0)
    x.add_argument("--profile", action="store_true", help="cProfile each round's first exchange (stderr)")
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
    elif a.cmd == "replace":
        from coupling.sim.simulation import quiet_warp

        quiet_warp()
        out = bench_replace(a.grains, a.replace, a.rounds, a.device, a.seed, a.profile, a.repeat)
        for k, r in enumerate(out["rounds"]):
            print(
                f"round {k + 1}: replace_bodies {r['replace_s']:.3f} s (median {r['replace_median_s']:.3f} s of "
                f"{len(r['replace_all_s'])}; hull data {r['hull_s']:.3f} s) on {out['device']}: {r['bodies_before']} "
                f"bodies, {r['replaced']} replaced by {r['children']} children ({r['pieces']} pieces, "
                f"{r['hulls_computed']} hulls computed); first step after {r['first_step_s']:.3f} s",
                flush=True,
            )
    else:
        from coupling.jobs.run import run_scene
        from coupling.sim.scene import load_scene

        summary = run_scene(load_scene(a.scene), out_dir=a.out, progress=False)
        out = {"summary": summary, "split": time_split(Path(a.out) / "run.h5")}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
