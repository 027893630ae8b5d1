"""Variants of the single-grain crushing protocol, one grain each (docs/pd.md, "Fracture model:
what was tried"). Each variant starts from the earlier protocol (flat platens meeting the lattice
points, no no-fail zone, no flaws, post-failure steps × 25 until ≥ 2 major fragments, every
point in the fragment graph) and changes what its name says; the last family is today's default.
One line a variant: strength F/d² at the first load drop, whether it split (≥ 2 fragments of ≥ 10 %),
fragments (≥ 3 %), fines, broken bonds, why it stopped, ADR iterations, wall time.

    python benchmarks/pd_fracture_variants.py --device cuda:0 --hd 0.055 --only S
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

if not __package__:  # run as a script (python benchmarks/pd_fracture_variants.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: the protocol before the fracture work (what the variants change)
EARLIER = {
    "loading.stop_on": "fragments",
    "loading.post_failure_step_factor": 25.0,
    "loading.failure_drop": 0.5,
    "loading.max_strain": 0.15,
    "loading.no_fail_depth": 0.0,
    "loading.contact_patch_ratio": 0.0,
    "loading.flaw_amplitude": 0.0,
    "loading.crushed_damage": 1.0,
    "flat": True,
}
FLAW = {"loading.flaw_amplitude": 0.15, "loading.flaw_length": 0.1 * 1.7e-3}
LATER = {
    "loading.stop_on": "collapse",
    "loading.post_failure_step_factor": 1.0,
    "loading.failure_drop": 0.9,
    "loading.max_strain": 0.05,
    "loading.crushed_damage": 0.9,
}
VARIANTS = {
    "A earlier protocol": {},
    "B load kept rising after the drop (x1), until collapse": LATER,
    "C B + no-fail 0.25 delta": {**LATER, "loading.no_fail_depth": 0.25},
    "D B + flaw field": {**LATER, **FLAW},
    "E B + broken-bond contact x0.3": {**LATER, "solver.broken_contact": 0.3},
    "F B + equilibrium breaking (alpha 0.95)": {**LATER, "solver.breaking": "equilibrium"},
    "Q B + flaws + conforming patch 0.10 d, flat beyond": {**LATER, **FLAW, "loading.contact_patch_ratio": 0.10},
    "S1 B + sphere-surface platen, patch 0.06 d": {**LATER, "loading.contact_patch_ratio": 0.06, "flat": False},
    "S2 B + sphere-surface platen, patch 0.10 d": {**LATER, "loading.contact_patch_ratio": 0.10, "flat": False},
    "S3 S2 + flaws": {**LATER, **FLAW, "loading.contact_patch_ratio": 0.10, "flat": False},
    "S4 S3 + no-fail 0.25 delta (the default)": {},
}


def main(argv=None) -> int:
    from coupling.cli.cmd_crush import load_config, run_crush

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--hd", type=float, default=0.055, help="h/d")
    p.add_argument("--delta", type=float, default=0.166, help="horizon δ/d (fixed)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--only", nargs="*", default=None, help="variant name prefixes")
    a = p.parse_args(argv)
    for name, var in VARIANTS.items():
        if a.only and not any(name.startswith(o) for o in a.only):
            continue
        ov = {} if name.startswith("S4") else {**EARLIER, **var}
        flat = ov.pop("flat", False)
        ov.update(
            {
                "discretisation.spacing_ratio": a.hd,
                "discretisation.horizon_ratio": a.delta / a.hd,
                "seed": a.seed,
                "device": a.device,
                "loading.flaw_seed": a.seed,
            }
        )
        cfg, _ = load_config(None, ov)
        t = time.perf_counter()
        with contextlib.redirect_stdout(sys.stderr):
            s, model, state, results, _ = run_crush(cfg, progress=False, flat_platens=flat)
        r = results[0]
        fr = r.fragments
        v = fr.fragment_volumes / fr.grain_volume
        nbr = model.bond_neighbor.numpy()
        intact = state.bond_intact.numpy()[nbr >= 0]
        print(
            f"{name:52s} h/d {a.hd} | {s['strength'] / 1e6:6.1f} MPa | split {r.split!s:5} | fragments "
            f"{fr.n_fragments} {np.round(v, 2).tolist()} | fines {100 * fr.fines_fraction:4.1f} % | broken "
            f"{100 * (1 - intact.mean()):3.0f} % | {r.stop_reason} | {s['adr_iterations']} it {time.perf_counter() - t:.1f} s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
