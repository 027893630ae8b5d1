"""Resolution ladder of the single-grain crushing check (docs/pd.md, "Resolution ladder").

For every rung h/d it crushes ``--grains`` spheres with eq. 3 toughness draws in one batch and
prints one row: points per grain, horizon ratio m = δ/h, characteristic strength and modulus of
the mean-rank Weibull fit (split grains only), split fraction, mean and histogram of major
fragments (≥ 3 % of the grain) per split grain, fines (% of the grain volume, mean over grains),
ADR iterations and wall time. ``--horizon fixed`` keeps δ = 0.166 d (m-convergence); ``scaled``
keeps δ = 3.015 h (δ-convergence).

    python benchmarks/pd_ladder.py --device cuda:0 --horizon fixed --json ladder_fixed.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

if not __package__:  # run as a script (python benchmarks/pd_ladder.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.overrides import parse_overrides  # noqa: E402
from pd.model import HORIZON_RATIO as PAPER_HORIZON_RATIO  # noqa: E402 - δ/h of the paper at h = 0.055 d

PAPER_SPACING_RATIO = 0.055


def rung(
    h_ratio: float,
    *,
    horizon: str,
    grains: int,
    device: str,
    seed: int,
    gc: float | None,
    config: str | None = None,
    overrides: dict | None = None,
) -> dict:
    from coupling.cli.cmd_crush import load_config, run_crush
    from pd.strength import weibull_fit_mean_rank

    m = PAPER_HORIZON_RATIO * PAPER_SPACING_RATIO / h_ratio if horizon == "fixed" else PAPER_HORIZON_RATIO
    ov = {
        "discretisation.spacing_ratio": h_ratio,
        "discretisation.horizon_ratio": m,
        "device": device,
        "seed": seed,
        "material.critical_energy_release_rate": gc,
    }
    ov.update(overrides or {})
    cfg, _ = load_config(config, ov)
    t0 = time.perf_counter()
    s, model, state, results, gcs = run_crush(cfg, n_grains=grains, progress=False)
    wall = time.perf_counter() - t0
    d = s["diameter"]
    split = np.array([r.broken for r in results])
    strength = np.array([r.peak_force for r in results]) / d**2
    nfrag = np.array([r.fragments.n_fragments for r in results])
    fines = np.array([r.fragments.fines_fraction for r in results])
    # what the fines are made of: crack-band points (damage >= the crack-band threshold) and
    # points that lost every bond (damage 1), as shares of the grain's volume
    damage = state.damage.numpy()
    vol = model.host_point_volume
    band = float(cfg.loading.crushed_damage)
    cut = np.array(
        [
            vol[model.grain_slice(g)][damage[model.grain_slice(g)] >= band].sum() / vol[model.grain_slice(g)].sum()
            for g in range(model.grain_count)
        ]
    )
    lost = np.array(
        [
            vol[model.grain_slice(g)][damage[model.grain_slice(g)] >= 1.0 - 1e-6].sum()
            / vol[model.grain_slice(g)].sum()
            for g in range(model.grain_count)
        ]
    )
    row = {
        "spacing_ratio": h_ratio,
        "horizon_ratio": m,
        "horizon_over_d": m * h_ratio,
        "points": s["n_points"],
        "grains": grains,
        "split_fraction": float(split.mean()),
        "device": s["device"],
        "mean_fragments_split": float(nfrag[split].mean()) if split.any() else None,
        "fragment_histogram": {int(k): int(v) for k, v in zip(*np.unique(nfrag[split], return_counts=True))},
        "fines_percent_mean": float(100 * fines.mean()),
        "fines_percent_max": float(100 * fines.max()),
        "crack_band_percent_mean": float(100 * cut.mean()),
        "bondless_percent_mean": float(100 * lost.mean()),
        "adr_iterations_per_load_step": float(np.mean([np.mean(r.iterations) for r in results])),
        "adr_capped_fraction": float(
            np.mean([np.mean(r.iterations >= int(cfg.solver.max_iterations)) for r in results])
        ),
        "adr_iterations": s["adr_iterations"],
        "load_steps": s["load_steps"],
        "wall_time_s": wall,
        "strengths_MPa": [float(x) / 1e6 for x in strength],
        "split": [bool(x) for x in split],
    }
    if split.sum() >= 2:
        mod, s0 = weibull_fit_mean_rank(strength[split])
        row.update(weibull_modulus_fit=mod, characteristic_strength_MPa=s0 / 1e6)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--horizon", choices=("fixed", "scaled"), default="fixed")
    p.add_argument("--rungs", type=float, nargs="+", default=[0.075, 0.055, 0.04, 0.03, 0.025])
    p.add_argument("--grains", type=int, default=32)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--gc", type=float, default=None, help="G_c0 (J/m²; default: the crush config's)")
    p.add_argument("--config", default=None, help="crush TOML (default: the package's)")
    p.add_argument("--json", default=None, help="write the rows to this file")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="crush-config overrides, e.g. solver.max_iterations=1500 (numbers parsed as float/int)",
    )
    a = p.parse_args(argv)
    import contextlib

    rows = []
    for h in a.rungs:
        with contextlib.redirect_stdout(sys.stderr):
            row = rung(
                h,
                horizon=a.horizon,
                grains=a.grains,
                device=a.device,
                seed=a.seed,
                gc=a.gc,
                config=a.config,
                overrides=parse_overrides(a.set, tool="pd_ladder"),
            )
        row["overrides"] = a.set
        rows.append(row)
        cs = row.get("characteristic_strength_MPa")
        print(
            f"h/d {h:.3f} m {row['horizon_ratio']:.2f} pts {row['points']:6d} | sigma0 "
            f"{'-' if cs is None else f'{cs:6.1f}'} MPa m_fit {row.get('weibull_modulus_fit', float('nan')):.2f} | "
            f"split {100 * row['split_fraction']:.0f}% frags/split {row['mean_fragments_split']} "
            f"{row['fragment_histogram']} | fines mean {row['fines_percent_mean']:.2f}% max {row['fines_percent_max']:.1f}% "
            f"(crack band {row['crack_band_percent_mean']:.1f}%, bondless {row['bondless_percent_mean']:.1f}%) | "
            f"ADR {row['adr_iterations_per_load_step']:.0f}/step, capped {100 * row['adr_capped_fraction']:.0f}% | "
            f"it {row['adr_iterations']} {row['wall_time_s']:.1f} s ({row['device']})",
            flush=True,
        )
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
