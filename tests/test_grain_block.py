"""benchmarks/grain_block_kernels.py (the issue-9 prototype: one grain per block, the grain in
shared memory) computes the production dilatation + force pass: θ, f and the ADR damping sums
of pd.solver_kernels.bond_kernels: θ and f bit for bit on the CPU (one lane per block, same
order of operations), to float rounding on CUDA; the per-grain sums (added per block, not per
point; the compiler contracts the two orders into FMAs differently) to float rounding."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_pd  # noqa: E402


def test_grain_block_prototype_matches_the_production_pair(device):
    r = bench_pd.grain_block_rate(3, 0.12, device, 1)
    assert r["max_points"] >= r["points"] / 3 and np.abs(r["force_ref"]).max() > 0 and np.abs(r["theta_ref"]).max() > 0
    tol = 0.0 if device == "cpu" else 1e-5
    for k in ("theta", "force"):
        assert r[f"max_rel_diff_{k}"] <= tol, (k, r[f"max_rel_diff_{k}"])
    assert r["max_rel_diff_damping_sums"] <= (1e-5 if device == "cpu" else 1e-4)
