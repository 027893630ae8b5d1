"""Single-block contact-coloured solve (``single_block_max_colour``): the whole PGS solve of a
step in one launch of one thread block gives the same steps as one launch per colour and
sweep — bit for bit on the CPU, in one thread and in a block of 64 cooperative fibers that
switch at the block barriers (Warp's ``wp.config.enable_cpu_blocks``: a missing barrier or a
wrong colour order changes the result), to a stated tolerance on CUDA.
"""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from geometry.checks import ConfigError
from nscd.collision import CollisionPipeline
from nscd.solver import SolverOptions, SolverPGS
from scenes import fcc_packing

DT = 1.0e-5
STEPS = 3

# iterations_max: every step runs all sweeps; tolerance: every step stops early (residual
# 0.015 m/s reached after ~10–50 sweeps, measured); overflow: 2 parallel colours + the
# sequential overflow colour (thread 0); lid: a force-controlled top wall (atomic velocity
# updates, shared by the contacts of a colour)
CASES = {
    "iterations_max": ({"iterations_max": 30, "tolerance": 0.0}, {}),
    "tolerance": ({"iterations_max": 200, "tolerance": 0.015}, {}),
    "overflow": ({"iterations_max": 20, "tolerance": 0.0, "contact_colours_max": 3}, {}),
    "lid": ({"iterations_max": 200, "tolerance": 0.015}, {"force_controlled_lid": True}),
}


def _run(device, single: bool, options: dict, scene: dict, threads: int | None):
    """STEPS steps of the 256-sphere packing (frictional, warm-started) with contact_colored,
    single-block on or off; returns per step (iterations, residual history, colour stats) and
    the final state, impulses and contact keys (numpy)."""
    model = fcc_packing(device, np.random.default_rng(7), 4, **scene)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    extra = {} if threads is None else {"single_block_threads": threads}
    solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity, method="contact_colored",
                       record_residuals=True, single_block_max_colour=4096 if single else 0, **options, **extra)
    steps = []
    for _ in range(STEPS):
        pipeline.collide(state, contacts, dt=DT)
        solver.step(state, state, contacts, DT)
        steps.append((solver.iterations(), solver.residuals(), solver.residual_last(), solver.colour_stats()))
    n = contacts.contact_count()
    out = {"steps": steps, "key": solver.c_key.numpy()[:n].copy(), "impulse": contacts.impulse.numpy()[:n].copy()}
    for name in ("body_q", "body_v", "body_w"):
        out[name] = getattr(state, name).numpy().copy()
    return out


def _close(a, b, exact: bool, rtol: float, what: str):
    if exact:
        assert np.array_equal(a, b), what
    else:
        scale = max(float(np.abs(b).max()), 1e-30)
        assert float(np.abs(a - b).max()) <= rtol * scale, what


@pytest.mark.parametrize("threads", [None, 64], ids=["default_threads", "threads_64"])
@pytest.mark.parametrize("case", list(CASES))
def test_single_block_matches_per_colour_launches(device, case, threads, monkeypatch):
    """Same scene, same options, single-block vs per-colour launches: iterations, residual
    history, impulses (matched by contact key), body poses and velocities after 3 steps are
    identical on the CPU (one thread, or 64 fibers with barriers, but for the lid with 64
    fibers); on CUDA (1024 or 64 threads, one block) they agree to 1e-5 of the largest
    value, except where the result depends on the order of a colour's contacts, 5e-3 (the
    lid: its velocity takes its contacts' updates in thread order, float atomics on CUDA;
    overflow on CUDA: the overflow colour's order follows the narrow phase's), sweeps to
    ±1 where not exact. Residual histories: 1e-3 (1e-5 where the rest agrees to 1e-5). The single-block path must have run (colour
    stats), the reference not; the case's own condition holds (all sweeps, early stop,
    overflow contacts)."""
    options, scene = CASES[case]
    if threads is not None and wp.get_device(device).is_cpu:
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    ref = _run(device, False, options, scene, threads)
    got = _run(device, True, options, scene, threads)
    # a force-controlled wall's velocity takes the updates of a colour's contacts in thread
    # order (chaotic relaxation on that body, docs/nscd.md), and on CUDA the overflow colour
    # is swept in the narrow phase's contact order (atomic appends): the solve, stopped after
    # a few dozen sweeps, then depends on that order at about the truncation error (measured
    # 1e-3 of the largest impulse / velocity with 64 CPU fibers); no other order dependence
    is_cpu = wp.get_device(device).is_cpu
    lid = bool(scene.get("force_controlled_lid"))
    exact = is_cpu and not (threads is not None and lid)
    rtol = 5e-3 if lid or (case == "overflow" and not is_cpu) else 1e-5
    n_max = options["iterations_max"]
    for step, ((it_r, res_r, last_r, st_r), (it_g, res_g, last_g, st_g)) in enumerate(zip(ref["steps"], got["steps"])):
        assert st_g["single_block"] and not st_r["single_block"], step
        assert st_g["largest_colour"] <= 4096
        if case in ("tolerance", "lid"):
            assert 1 < it_r < n_max and last_r < options["tolerance"], step
        else:
            assert it_r == n_max, step
        if case == "overflow":
            assert st_r["overflow_contacts"] > 0 and st_r["parallel_colours"] == 2
        if exact:
            assert it_g == it_r and last_g == last_r and np.array_equal(res_g, res_r), step
        else:
            assert abs(it_g - it_r) <= 1 and res_g.size == it_g, step
            k = min(it_g, it_r)
            _close(res_g[:k], res_r[:k], False, min(rtol, 1e-3), f"residuals, step {step}")
    assert ref["key"].size == got["key"].size > 1000
    o_r, o_g = np.argsort(ref["key"], kind="stable"), np.argsort(got["key"], kind="stable")
    assert np.array_equal(ref["key"][o_r], got["key"][o_g])
    _close(got["impulse"][o_g], ref["impulse"][o_r], exact, rtol, "impulses")
    assert np.abs(ref["impulse"][:, 1:]).max() > 0.0  # friction is on
    for name in ("body_v", "body_w"):
        _close(got[name], ref[name], exact, rtol, name)
    if exact:
        assert np.array_equal(got["body_q"], ref["body_q"])
    else:
        assert np.abs(got["body_q"][:, :3] - ref["body_q"][:, :3]).max() < 1e-9  # m: 3 steps of 1e-5 s


def test_single_block_threshold_selects_the_path(device):
    """The step's largest colour (147 contacts here) against single_block_max_colour: at or
    below it the single-block path, above it the per-colour launches."""
    model = fcc_packing(device, np.random.default_rng(7), 4)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    state = model.state()
    pipeline.collide(state, contacts, dt=DT)
    largest = None
    for limit, single in ((0, False), (1, False), (None, True), (4096, True)):
        solver = SolverPGS(model, contact_capacity=pipeline.contact_capacity, method="contact_colored",
                           iterations_max=3, single_block_max_colour=largest if limit is None else limit)
        solver.step(state, model.state(), contacts, DT)
        stats = solver.colour_stats()
        largest = stats["largest_colour"]
        assert stats["single_block"] == single, limit
        assert solver.iterations() == 3


def test_single_block_options_are_validated():
    with pytest.raises(ConfigError, match="solver.single_block_max_colour"):
        SolverOptions(single_block_max_colour=-1)
    with pytest.raises(ConfigError, match="solver.single_block_max_colour"):
        SolverOptions(single_block_max_colour=1.5)
    with pytest.raises(ConfigError, match="solver.single_block_threads"):
        SolverOptions(single_block_threads=2048)
    with pytest.raises(ConfigError, match="solver.single_block_threads"):
        SolverOptions(single_block_threads=16)
    with pytest.raises(ConfigError, match="solver.single_block_threads.*multiple of 32"):
        SolverOptions(single_block_threads=100)
    assert SolverOptions().single_block_max_colour == 4096 and SolverOptions().single_block_threads == 1024
