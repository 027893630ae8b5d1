"""benchmarks/bench_pd_batch.py: the paper specimen's first screening saved and analysed again
(a smoke test of the benchmark that times the PD batch at the paper's loads)."""

from __future__ import annotations

import numpy as np

from benchmarks import bench_pd_batch as bpb


def test_dump_and_run_the_first_screening(tmp_path):
    path = tmp_path / "screening.npz"
    out = bpb.main(["dump", "--out", str(path), "--steps", "3"])
    assert out["candidates"] > 50  # a 12 MPa specimen holds many grains above 80 % of F_c
    cases, meta = bpb.load_cases(path)
    assert len(cases) == out["candidates"] and meta["steps"] == 3
    again = tmp_path / "again.npz"
    bpb.save_cases(again, cases, **meta)
    for a, b in zip(cases, bpb.load_cases(again)[0]):
        assert a.body_id == b.body_id and np.array_equal(a.points, b.points) and np.array_equal(a.forces, b.forces)
    for c in cases:  # contact forces of a grain in equilibrium nearly cancel
        assert len(c.points) >= 2 and c.radius > 0
        assert np.linalg.norm(c.forces.sum(axis=0)) < 0.2 * np.linalg.norm(c.forces, axis=1).sum()
    res = bpb.main(["run", "--cases", str(path), "--max-grains", "2", "--pd-resolution", "ci"])
    assert res["grains"] == 2 and res["iterations"] > 0 and res["points"] > 0 and 0 <= res["broken"] <= 2
    from coupling.breakage.pd_exchange import BATCH_TIME_PARTS

    assert tuple(res["time_split_s"]) == BATCH_TIME_PARTS and res["time_split_s"]["iterations"] > 0
    assert res["check_counts"]["checks"] >= res["iterations"] / 25 and res["check_counts"]["split"] == res["broken"]


def test_bench_pd_times_partly_active_batches():
    """bench_pd --active-fraction: the iteration with only a share of the grains active (the rest
    skipped, as finished grains of a screening's batch are), evenly spread over the batch."""
    from benchmarks import bench_pd

    rows = bench_pd.bond_rate(4, 0.3, "cpu", 2, active_fractions=(0.5, 1.0))
    assert len(rows) == 1
    part = rows[0]["partly_active"]
    assert [q["active_fraction"] for q in part] == [0.5, 1.0]
    for q in part:
        assert q["iteration_s"] > 0 and q["active_bond_evals_per_s"] > 0 and q["time_vs_full"] > 0
