"""PD benchmark: bond evaluations per second (dilatation + force per bond per ADR iteration)
for one grain and a batch of grains in one launch, grain analyses per second, and the
accuracy–cost table of the crushing check for h = 0.11 d, 0.075 d, 0.055 d, 0.04 d.

    python benchmarks/bench_pd.py --device cpu --batch 1 16 --table 0.11 0.075
    python benchmarks/bench_pd.py --device cuda:0 --batch 1 64 512 --table 0.11 0.075 0.055 0.04
"""

from __future__ import annotations

import argparse
import datetime
import json
import time

import numpy as np
import warp as wp
import sys
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/bench_pd.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.switches import SWITCH, add_switch  # noqa: E402


def build(n_grains, spacing_ratio, device, diameter=1.7e-3):
    from geometry.lattice import lattice_points
    from geometry.mesh import sphere_mesh
    from pd.model import HORIZON_RATIO, Material, ModelBuilder

    h = spacing_ratio * diameter
    pts = lattice_points(sphere_mesh(diameter), h)
    b = ModelBuilder()
    for _ in range(n_grains):
        b.add_grain(pts, spacing=h, horizon=HORIZON_RATIO * h, material=Material())
    return b.finalize(device)


def bond_rate(
    n_grains,
    spacing_ratio,
    device,
    iterations,
    max_registers=(None,),
    fast_math=(False,),
    packed=(True,),
    slot_loads=(("auto", "auto"),),
    active_fractions=(),
):
    """Bond evaluations per second of one ADR iteration for each register cap, fast math,
    packed-loads and slot-loads choice (one model; ``slot_loads``: :func:`parse_slot_loads`
    items), with the split between the launches (each replayed ``iterations`` times alone).
    ``active_fractions``: also time the iteration with only that share of the grains active
    (spread evenly over the batch, the others skipped by ``SolverADR.grain_active``, as grains
    that converged or split are in a screening's batch): what a finished grain still costs."""
    from pd.loads import PlatenLoad
    from pd.solver import ADROptions, SolverADR
    from pd.state import State
    from pd.tuning import ADRTuning

    t0 = time.perf_counter()
    model = build(n_grains, spacing_ratio, device)
    t_build = time.perf_counter() - t0
    rows = []
    for cap, fast, pk, (dl, fl) in [
        (c, f, q, m) for c in max_registers for f in fast_math for q in packed for m in slot_loads
    ]:
        kw = {}
        if cap is not None:  # None: the solver's default cap
            kw["max_registers"] = cap
        opts = ADROptions(fast_math=fast)
        tuning = ADRTuning(packed_loads=pk, dilatation_slot_loads=dl, force_slot_loads=fl, **kw)
        state = State(model)
        solver = SolverADR(model, opts, tuning=tuning)
        nbytes = streamed_bytes(model, solver.slot_loads)
        platen = PlatenLoad(model)
        platen.begin_step(1e-7)
        for _ in range(5):
            solver.step(state, state, platen, ramp=0.5)
        dt = float("inf")
        for _ in range(2):  # the faster of two timed runs (the first variant also warms caches and clocks)
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            for _ in range(iterations):
                solver.step(state, state, platen, ramp=1.0)
            wp.synchronize_device(device)
            dt = min(dt, time.perf_counter() - t0)
        split = {}
        # the solver's recorded launches of one iteration (dilatation, force, ADR update, which
        # also packs u4 for the next dilatation with packed loads), each alone
        for name, launch in zip(("dilatation", "force", "update"), solver._plan(state, state, platen, None, 1.0)):
            wp.synchronize_device(device)
            t1 = time.perf_counter()
            for _ in range(iterations):
                launch.launch()
            wp.synchronize_device(device)
            split[name + "_s"] = (time.perf_counter() - t1) / iterations
        partial = []
        G = model.grain_count
        for frac in active_fractions:
            on = np.floor((np.arange(G) + 1) * frac) > np.floor(np.arange(G) * frac)  # evenly spread
            solver.grain_active.assign(on.astype(np.int32))
            wp.synchronize_device(device)
            t1 = time.perf_counter()
            for _ in range(iterations):
                solver.step(state, state, platen, ramp=1.0)
            wp.synchronize_device(device)
            ta = (time.perf_counter() - t1) / iterations
            solver.grain_active.assign(np.ones(G, dtype=np.int32))
            nb = int(model.bond_count * np.count_nonzero(on) / G)  # grains alike: bonds of the active ones
            partial.append(
                {
                    "active_fraction": float(np.count_nonzero(on) / G),
                    "iteration_s": ta,
                    "active_bond_evals_per_s": nb / ta,
                    "time_vs_full": ta * iterations / dt,
                }
            )
        rows.append(
            {
                "grains": n_grains,
                "points": model.point_count,
                "bonds": model.bond_count,
                "slots": model.bond_slot_count,
                "max_registers": solver.max_registers,
                "fast_math": opts.fast_math,
                "packed_loads": tuning.packed_loads,
                "slot_loads": list(solver.slot_loads),
                "iteration_s": dt / iterations,
                "bond_evals_per_s": model.bond_count * iterations / dt,
                "launch_split_s": split,
                "build_s": t_build,
                "dram_bytes_per_iteration": nbytes,
                "dram_bytes_per_bond": nbytes / model.bond_count,
                "partly_active": partial,
            }
        )
    return rows


#: bytes of per-point data one ADR iteration moves (three launches, reads + writes, the
#: neighbour gathers assumed served from cache): dilatation 12 x + 12 u + 12 per-point
#: scalars + 8 θ, φ written; force 12 x + 36 u, v, f_old + 20 scalars + 12 ext + 12 f written;
#: ADR update 12 x + 24 u, v + 12 f + 16 scalars + 12 ext + 36 u, v, f_old written (+ 16 u4
#: written with packed loads, counted always)
POINT_BYTES_PER_ITERATION = 44 + 92 + 128


def streamed_bytes(model, slot_loads=("plain", "plain")) -> int:
    """DRAM traffic of one ADR iteration with every neighbour gather hitting cache (the
    roofline's lower bound): per bond slot the neighbour index (4 B) and intact flag (1 B) in
    each of the dilatation and the force kernel — in a kernel with "compact_prefetch" slot loads
    (``slot_loads`` = (dilatation, force), ADRTuning) the 16-bit delta (2 B, in 64-bit words of
    4 slots) and the intact bit (1/8 B, in 32-bit words), slots padded to whole words — plus
    :data:`POINT_BYTES_PER_ITERATION` per point."""
    n = model.point_count
    compact = 8 * model.slot_word_layout(4)[0] + 4 * model.slot_word_layout(32)[0]
    from pd.slot_kernels import COMPACT_SLOT_LOADS

    per_point = sum(compact if mode in COMPACT_SLOT_LOADS else 5 * model.bond_slot_count for mode in slot_loads)
    return per_point * n + POINT_BYTES_PER_ITERATION * n


def parse_slot_loads(items) -> list:
    """``--slot-loads`` items → (dilatation, force) pairs: "auto", "plain", "prefetch" or
    "compact_prefetch" for both kernels, or "D/F" for each (e.g. "prefetch/compact_prefetch")."""
    from pd.slot_kernels import SLOT_LOADS

    out = []
    for item in items:
        pair = tuple(item.split("/")) if "/" in item else (item, item)
        if len(pair) != 2 or any(m not in ("auto",) + SLOT_LOADS for m in pair):
            raise SystemExit(f"--slot-loads {item!r}: use auto, {', '.join(SLOT_LOADS)} or D/F of those")
        out.append(pair)
    return out


def crush_row(spacing_ratio, device, n_grains=1):
    from coupling.cli.cmd_crush import load_config
    from pd.crushing import crush_grains

    cfg, _ = load_config(None)
    model = build(n_grains, spacing_ratio, device)
    t0 = time.perf_counter()
    res, _, info = crush_grains(model, adr=cfg.solver, options=cfg.loading)
    dt = time.perf_counter() - t0
    r = res[0]
    d = 1.7e-3
    return {
        "h/d": spacing_ratio,
        "points": model.point_count // n_grains,
        "peak_force_N": r.peak_force,
        "strength_MPa": r.peak_force / d**2 / 1e6,
        "n_fragments": r.fragments.n_fragments,
        "fines_fraction": r.fragments.fines_fraction,
        "adr_iterations": info["adr_iterations"],
        "time_s": dt,
        "grain_analyses_per_s": n_grains / dt,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--spacing-ratio", type=float, default=0.055)
    p.add_argument("--batch", type=int, nargs="*", default=[1, 16])
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument(
        "--max-registers",
        type=int,
        nargs="*",
        default=None,
        help="register caps per CUDA thread of the bond kernels to compare (default: the solver's; 0 = none; "
        "benchmarks/kernel_resources.py prints registers, spills and occupancy)",
    )
    add_switch(
        p, "--fast-math", help="bond kernels built with CUDA fast math (ADROptions.fast_math; ignored on the CPU)"
    )
    add_switch(
        p,
        "--packed",
        default="both",
        help="bond kernels with 128-bit packed loads (ADRTuning.packed_loads); both: side by side",
    )
    p.add_argument(
        "--slot-loads",
        nargs="*",
        default=["auto"],
        help="how the bond kernels read slot indices and flags (ADRTuning.dilatation_slot_loads, "
        "force_slot_loads), each run side by side: auto, plain, prefetch (next slot's index during "
        "this slot's gather), compact_prefetch (16-bit deltas and intact bits, read like prefetch), "
        "or D/F for the dilatation and force kernels apart, e.g. prefetch/compact_prefetch",
    )
    p.add_argument("--table", type=float, nargs="*", default=[0.11, 0.075])
    p.add_argument(
        "--bandwidth",
        type=float,
        default=0.0,
        help="card memory bandwidth in GB/s for the roofline line (H100 SXM: 3350, H200: 4800)",
    )
    p.add_argument(
        "--active-fraction",
        type=float,
        nargs="*",
        default=[],
        help="also time iterations with only this share of the grains active (0 < f <= 1; the cost of "
        "grains that finished while the batch runs on)",
    )
    p.add_argument("--weibull-batch", type=int, default=0, help="also crush this many grains at once (analyses/s)")
    p.add_argument("--weibull-ratio", type=float, default=0.11, help="h/d of the batched crush")
    a = p.parse_args()
    for f in a.active_fraction:
        if not 0.0 < f <= 1.0:
            p.error(f"--active-fraction {f}: must be in (0, 1]")
    wp.config.quiet = True
    wp.init()
    print(f"# bench_pd {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC device={a.device}")
    for n in a.batch:
        for r in bond_rate(
            n,
            a.spacing_ratio,
            a.device,
            a.iterations,
            a.max_registers or (None,),
            SWITCH[a.fast_math],
            SWITCH[a.packed],
            parse_slot_loads(a.slot_loads),
            a.active_fraction,
        ):
            print(json.dumps(r))
            sp = r["launch_split_s"]
            print(
                f"grains={n:4d} points={r['points']:8d} bonds={r['bonds']:10d} "
                f"max_registers={r['max_registers'] or '-'} fast_math={'on' if r['fast_math'] else 'off'} "
                f"packed={'on ' if r['packed_loads'] else 'off'} loads={'/'.join(r['slot_loads']):17s} "
                f"{r['bond_evals_per_s'] / 1e9:8.3f} G bond evals/s  {r['iteration_s'] * 1e3:8.2f} ms/iteration "
                f"(dilatation {sp['dilatation_s'] * 1e3:.2f}, force {sp['force_s'] * 1e3:.2f}, update "
                f"{sp['update_s'] * 1e3:.2f} ms alone)  build {r['build_s']:.1f} s"
            )
            for q in r["partly_active"]:
                print(
                    f"    {100 * q['active_fraction']:5.1f} % of the grains active: {q['iteration_s'] * 1e3:.3f} ms/iteration "
                    f"({q['time_vs_full']:.3f} of the full batch's), {q['active_bond_evals_per_s'] / 1e9:.3f} G active bond "
                    f"evals/s"
                )
            if a.bandwidth > 0:
                roof = a.bandwidth * 1e9 / r["dram_bytes_per_bond"]
                print(
                    f"    roofline: {r['dram_bytes_per_bond']:.1f} B/bond at {a.bandwidth:.0f} GB/s -> "
                    f"{roof / 1e9:.0f} G bond evals/s; measured {100 * r['bond_evals_per_s'] / roof:.0f} % of it"
                )
    for sr in a.table:
        r = crush_row(sr, a.device)
        print(json.dumps(r))
        print(
            f"h={sr:.3f}d points={r['points']:6d} peak={r['peak_force_N']:8.2f} N ({r['strength_MPa']:.1f} MPa) "
            f"fragments={r['n_fragments']} fines={100 * r['fines_fraction']:.1f}% time={r['time_s']:.1f} s"
        )
    if a.weibull_batch:
        one = crush_row(a.weibull_ratio, a.device, n_grains=1)
        print(f"single grain at h={a.weibull_ratio}d: {one['grain_analyses_per_s']:.3f} grain analyses/s")
        r = crush_row(a.weibull_ratio, a.device, n_grains=a.weibull_batch)
        print(json.dumps(r))
        print(f"batch of {a.weibull_batch}: {r['grain_analyses_per_s']:.3f} grain analyses/s")


if __name__ == "__main__":
    main()
