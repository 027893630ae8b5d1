"""NSCD solver speed: contact-iterations per second on dense random packings.

    python benchmarks/bench_nscd.py --device cpu --bodies 5000 50000 [--convex 5000]
    python benchmarks/bench_nscd.py --device cpu --bodies 2000 --sweeps 200 --method gauss_seidel contact_colored
    python benchmarks/bench_nscd.py --device cuda:0 --bodies 5000 --sweeps 300 --method contact_colored --colour-tail 0 4

Packing: an FCC lattice (nearest-neighbour distance 2 r, r = 0.5 mm) of spheres with radii
drawn uniformly in [0.97 r, r] and centres jittered by 0.01 r, inside six kinematic walls,
paper settings (ρ = 79,500 kg/m³, μ = 0.3 grain–grain, 0 with walls, dt = 1e-5 s, gravity).
Reports: model build time, collision time per step, solver time per sweep, contact-iterations
per second (contacts × sweeps / solve time), and the residual (m/s) against sweeps and time
for a cold start (no warm start) with tolerance 0, the sweeps each method needs to bring
the residual below 1/2, 1/10 and 1/100 of its first sweep's (null: not within --sweeps), the
non-penetration violation max(0, −(u_n + b_n)) after the step (m/s; comparable between
methods) and, for contact_colored, the colouring (colours, overflow contacts, rounds).
``--colour-tail`` runs contact_colored once per given SolverTuning.contact_colour_tail_max,
the others once.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import warp as wp
import sys
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/bench_nscd.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def fcc_packing(n_target: int, r: float, rng):
    a = 2.0 * np.sqrt(2.0) * r  # FCC cube edge for nearest-neighbour distance 2r
    m = int(np.ceil((n_target / 4.0) ** (1.0 / 3.0)))
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    ijk = np.stack(np.meshgrid(np.arange(m), np.arange(m), np.arange(m), indexing="ij"), -1).reshape(-1, 3)
    pts = ((ijk[:, None, :] + base[None]) * a).reshape(-1, 3)[:n_target]
    pts = pts + r + rng.uniform(-0.01 * r, 0.01 * r, size=pts.shape)
    radii = rng.uniform(0.99 * r, 1.01 * r, size=len(pts))  # about half the neighbours overlap
    return pts, radii


def build(n, device, rng, convex=False):
    from nscd.model import ModelBuilder, convex_hull_data, hull_mass_properties

    r = 0.5e-3
    pts, radii = fcc_packing(n, r, rng)
    b = ModelBuilder()
    t0 = time.perf_counter()
    if convex:
        # random 12-vertex polyhedra (8 distinct hulls)
        hulls = []
        for k in range(8):
            d = rng.normal(size=(12, 3))
            d /= np.linalg.norm(d, axis=1)[:, None]
            hulls.append(convex_hull_data(d * 1.25 * r))  # circumradius 1.25 r: neighbours touch or overlap a little
        props = [hull_mass_properties(h) for h in hulls]
        pick = rng.integers(0, len(hulls), size=len(pts))
        rho = 79500.0
        masses = np.array([props[k][0] * rho for k in pick])
        inertias = np.array([props[k][2] * rho for k in pick])
        ids = b.add_bodies(positions=pts, masses=masses, inertias=inertias)
        b.add_shapes_convex(bodies=ids, hulls=[hulls[k] for k in pick])
    else:
        b.add_spheres(positions=pts, radii=radii, density=79500.0)
    lo = pts.min(0) - 2.0 * r  # room to expand: the overlaps can be resolved
    hi = pts.max(0) + 2.0 * r
    for axis in range(3):
        for side, point in ((1.0, lo), (-1.0, hi)):
            nrm = np.zeros(3)
            nrm[axis] = side
            b.add_wall(point=point, normal=nrm)
    model = b.finalize(device)
    return model, time.perf_counter() - t0


def violation(state, contacts, solver):
    """Non-penetration violation after a step (m/s): max and mean of max(0, −(u_n + b_n))
    over contacts, u_n from the new velocities; solver-independent accuracy measure."""
    c = contacts.numpy()
    n = c["count"]
    q = state.body_q.numpy().astype(np.float64)
    v = state.body_v.numpy().astype(np.float64)
    w = state.body_w.numpy().astype(np.float64)
    a, b, p = c["body_a"], c["body_b"], c["point"].astype(np.float64)
    ra = p - q[a, :3]
    rb = p - q[b, :3]
    u = (v[b] + np.cross(w[b], rb)) - (v[a] + np.cross(w[a], ra))
    un = (u * c["normal"]).sum(1)
    viol = np.maximum(0.0, -(un + solver.c_bias.numpy()[:n]))
    return float(viol.max()) if n else 0.0, float(viol.mean()) if n else 0.0


def run(n, device, *, convex=False, sweeps=50, steps=5, seed=1, method="auto", graph=True, colour_tail=None):
    from nscd.collision import CollisionPipeline
    from nscd.solver import SolverOptions, SolverPGS
    from nscd.tuning import SolverTuning

    rng = np.random.default_rng(seed)
    model, t_build = build(n, device, rng, convex=convex)
    pipeline = CollisionPipeline(model)
    contacts = pipeline.contacts()
    tail = {} if colour_tail is None else {"contact_colour_tail_max": int(colour_tail)}
    tuning = dataclasses.replace(SolverTuning.for_device(device), graph_sweeps=bool(graph), **tail)
    solver = SolverPGS(
        model,
        contact_capacity=pipeline.contact_capacity,
        options=SolverOptions(iterations=sweeps, tolerance=0.0, warm_start_factor=0.0, method=method),
        tuning=tuning,
        record_residuals=True,
    )
    state = model.state()
    dt = 1.0e-5
    pipeline.collide(state, contacts)
    solver.step(state, state, contacts, dt)  # compile
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        pipeline.collide(state, contacts, dt=dt, check=False)
    wp.synchronize_device(device)
    t_collide = (time.perf_counter() - t0) / steps
    pipeline.check_overflow(contacts)
    nc = contacts.contact_count()
    t0 = time.perf_counter()
    for _ in range(steps):
        solver.step(state, state, contacts, dt)
    wp.synchronize_device(device)
    t_step = (time.perf_counter() - t0) / steps
    res = solver.residuals()
    viol_max, viol_mean = violation(state, contacts, solver)

    def sweeps_to(fraction):
        below = np.flatnonzero(res < fraction * res[0]) if res.size else []
        return int(below[0]) + 1 if len(below) else None

    active = int((np.linalg.norm(contacts.numpy()["force"], axis=1) > 0).sum())
    out = {
        "device": str(device),
        "method": solver.method,
        "graph_sweeps": bool(graph and wp.get_device(device).is_cuda),
        "bodies": n,
        "shape": "convex" if convex else "sphere",
        "contacts": nc,
        "active_contacts": active,
        "build_s": t_build,
        "collide_s_per_step": t_collide,
        "solve_s_per_step": t_step,
        "sweeps": int(solver.iterations()),
        "contact_iterations_per_s": nc * solver.iterations() / t_step,
        "residual_m_per_s": {
            str(k): float(res[k - 1]) for k in (1, 5, 10, 20, 50, 100, 200, 500, 1000) if k <= res.size
        },
        "residual_final_m_per_s": float(res[-1]) if res.size else None,
        "s_per_sweep": t_step / max(solver.iterations(), 1),
        "violation_max_m_per_s": viol_max,
        "violation_mean_m_per_s": viol_mean,
        "sweeps_to_residual_fraction": {str(f): sweeps_to(f) for f in (0.5, 0.1, 0.01)},
        "colouring": solver.colour_stats(),
    }
    return out


def main(argv=None):
    from nscd.solver import METHODS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--bodies", type=int, nargs="*", default=[5000, 50000])
    p.add_argument("--convex", type=int, nargs="*", default=[])
    p.add_argument("--sweeps", type=int, default=100)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument(
        "--method",
        nargs="+",
        default=["auto"],
        choices=list(METHODS),
        help="one or more methods, each run on the same packing",
    )
    p.add_argument(
        "--graph",
        default="on",
        choices=["on", "off", "both"],
        help="CUDA graphs of the sweeps between convergence checks (SolverTuning.graph_sweeps); "
        "both: every case twice, off then on, in this run",
    )
    p.add_argument(
        "--colour-tail",
        type=int,
        nargs="+",
        default=None,
        help="contact_colored: one or more SolverTuning.contact_colour_tail_max (0: one launch per "
        "colour), each run on the same packing; default: the solver's default",
    )
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    graphs = {"on": [True], "off": [False], "both": [False, True]}[args.graph]
    cases = [(n, False) for n in args.bodies] + [(n, True) for n in args.convex]
    colour_method = "contact_colored" if wp.get_device(args.device).is_cuda else "gauss_seidel"  # what "auto" takes
    for n, convex in cases:
        for method in args.method:
            coloured = (colour_method if method == "auto" else method) == "contact_colored"
            for tail in (args.colour_tail or [None]) if coloured else [None]:
                for graph in graphs:
                    _report(
                        n,
                        run(
                            n,
                            args.device,
                            convex=convex,
                            sweeps=args.sweeps,
                            steps=args.steps,
                            method=method,
                            graph=graph,
                            colour_tail=tail,
                        ),
                    )


def _report(n, r):
    """Print one run: its JSON line, then a readable summary."""
    print(json.dumps(r), flush=True)
    last = max(r["residual_m_per_s"], key=int)
    col = r["colouring"]
    colours = (
        f", {col['colours']} colours ({col['overflow_contacts']} overflow contacts, "
        f"{col.get('tail_colours', 0)} tail colours of {col.get('tail_contacts', 0)} contacts, "
        f"{col['rounds']} rounds)"
        if col
        else ""
    )
    print(
        f"bodies={n} {r['shape']} contacts={r['contacts']} method={r['method']} "
        f"graph={r['graph_sweeps']}"
        f"{colours}: collide {1e3 * r['collide_s_per_step']:.2f} ms, solve "
        f"{1e3 * r['solve_s_per_step']:.2f} ms per step of {r['sweeps']} sweeps "
        f"({1e3 * r['s_per_sweep']:.3f} ms per sweep), residual after {last} sweeps "
        f"{r['residual_m_per_s'][last]:.3g} m/s, after the last ({r['sweeps']}) "
        f"{r['residual_final_m_per_s'] if r['residual_final_m_per_s'] is not None else float('nan'):.3g} m/s, sweeps to 1/2, 1/10, 1/100 of the first: "
        f"{list(r['sweeps_to_residual_fraction'].values())}, violation mean "
        f"{r['violation_mean_m_per_s']:.3g} m/s",
        flush=True,
    )


if __name__ == "__main__":
    main()
