"""One paper-scale crushable true triaxial case under a wall-clock budget (issue 9).

The paper's crushable case b = 0.5, sigma3 = 12 MPa (``configs/triaxial_crush_b0p5_s12.toml``:
5000 spheres of 1 mm, Table 1 crushing values, PD h = 0.055 d, kappa = 2.4, screening every
600 steps, 600 relaxation steps), run in three budgeted phases:

1. set-up: RSA packing, NSCD model build, Warp kernel compile / load (``wp.force_load``,
   timed separately: a fresh GPU machine compiles every kernel once);
2. consolidation to sigma3 for at most ``--prep-budget`` s; when it has not converged by
   then the run goes on from the partly consolidated state and says so
   (``"consolidated": false`` in the JSON, a ``PARTLY CONSOLIDATED`` line);
3. shear with the breakage hook (coupling/breakage/hook.py) for ``--budget`` s of wall time.

Everything is clipped to ``--wall-limit`` s counted from the start of the process (default
450 s: the lead's hard limit is ~8 min for the whole command), with a reserve for the
summary. Progress lines (every ``--progress-every`` s, flush=True, from a heartbeat thread so
they also come during a long PD batch) give strain, steps, bodies, crushing events and s per
1 % strain; ``--out/partial.json`` is rewritten with each line, so a killed run still leaves
its numbers. The last stdout line is one JSON object (keys in :data:`RESULT_KEYS`).

The rate ``wall_s_per_1pct_strain`` (and ``projected_hours_to_60pct`` = 60 × it): with three
or more screenings, whole screening cycles (screening, PD batch, the held steps, the shear to
the next screening) from the second screening's start to the last one's
(``screening_cycles``; the first screening is the largest, and a run ends anywhere in a
cycle); with fewer, from the end of the first ``--warmup-steps`` shear steps (the first
launches of every kernel) to the end (``rate_after_warmup_s_per_1pct``, always given: it
counts the first 600 steps without PD, and the shear after the last screening, as cheap
strain). ``warmup`` gives the first steps' time against the steady per-step time. Screening, PD, geometry and rebuild come from the hook's cumulative timers.

    python benchmarks/paper_case.py --device cuda:0 --prep-budget 170 --budget 200 --wall-limit 450 --out $OUT/paper_case
    python benchmarks/paper_case.py --device cpu --grains 150 --prep-budget 60 --budget 90 --out /tmp/pc

``--pd-resolution ci`` (h = 0.1 d, kappa = 1.7, 10 N load steps, as configs/triaxial_crush_small.toml)
and ``--max-candidates`` make CPU runs affordable; the defaults are the paper's.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if not __package__:  # run as a script (python benchmarks/paper_case.py): this checkout's packages first
    sys.path.insert(0, str(ROOT))

from benchmarks.paper_case_support import T_PROCESS, Heartbeat, _elapsed, device_name, warp_compile  # noqa: E402, F401
from coupling.jobs.run import ShearObserver  # noqa: E402 - after the path (numpy only; Warp comes later)

PAPER_CONFIG = ROOT / "configs" / "triaxial_crush_b0p5_s12.toml"
NWALLS = 6

#: keys of the final JSON line (tests/test_paper_case.py checks them)
RESULT_KEYS = (
    "device",
    "device_name",
    "grains",
    "steps",
    "held_steps",
    "strain_reached",
    "strain_percent",
    "wall_s_per_1pct_strain",
    "projected_hours_to_60pct",
    "time_split_s",
    "pd_grains_analysed",
    "pd_grains_per_s",
    "bodies_start",
    "bodies_end",
    "crushing_events",
    "screenings",
    "warp_compile_s",
    "warmup",
    "setup_s",
    "consolidation",
    "shear_wall_s",
    "stopped",
    "total_wall_s",
    "settings",
)


class _Stop(Exception):
    """SIGTERM / SIGINT: finish and print what there is."""


def _override_pd_kernels(slot_loads: str | None, max_registers: int | None) -> dict:
    """Set this process's automatic CUDA bond-kernel choice (``--pd-slot-loads D/F``,
    ``--pd-max-registers``) and return the choice in force: (dilatation, force) slot loads and
    the register cap with non-plain loads."""
    import pd.tuning as ps
    from pd.solver_kernels import SLOT_LOADS

    if slot_loads is not None:
        parts = slot_loads.split("/")
        if len(parts) == 1:
            parts = parts * 2
        if len(parts) != 2 or any(p not in SLOT_LOADS for p in parts):
            raise SystemExit(f"--pd-slot-loads {slot_loads!r}: D/F with D, F in {SLOT_LOADS}")
        ps.AUTO_SLOT_LOADS["cuda"] = tuple(parts)
    if max_registers is not None:
        if not 0 <= max_registers <= 255:
            raise SystemExit(f"--pd-max-registers {max_registers}: allowed 0..255 (0 = no cap)")
        ps.AUTO_REGISTERS_NON_PLAIN = int(max_registers)
    return {"slot_loads": list(ps.AUTO_SLOT_LOADS["cuda"]), "max_registers_non_plain": ps.AUTO_REGISTERS_NON_PLAIN}


def build_scene(
    *,
    grains: int,
    device: str,
    pd_resolution: str = "paper",
    max_candidates: int | None = None,
    screening_interval: int | None = None,
    relax_steps: int | None = None,
    iterations: int | None = None,
    interval_steps: int = 100,
    config: Path = PAPER_CONFIG,
    seed: int | None = None,
    unbalanced_limit: float | None = None,
    nscd_method: str | None = None,
    pd_fast_math: bool | None = None,
    geometry_workers: int | None = None,
):
    """The paper's crushable scene (``config``) with ``grains`` spheres on ``device`` (NSCD and PD).

    The box follows the grain count (coupling.sim.scene.estimate_box: 16 mm at 5000). Snapshots
    are switched off (interval 10^9 steps); the series is written every ``interval_steps``.
    """
    from coupling.sim.scene import scene_from_dict

    with open(config, "rb") as f:
        d = tomllib.load(f)
    d["specimen"]["count"] = int(grains)
    d.setdefault("nscd", {})["device"] = str(device)
    d.setdefault("pd", {})["device"] = str(device)
    if seed is not None:
        d["seed"] = int(seed)
    if iterations is not None:
        d["nscd"]["iterations"] = int(iterations)
    if pd_resolution == "ci":  # configs/triaxial_crush_small.toml's CI departures
        d["pd"].update(spacing_ratio=0.1, load_step_time=6.25e-6)
        d["crushing"]["crushing_coefficient"] = 1.7
    elif pd_resolution != "paper":
        raise ValueError(f"--pd-resolution must be paper or ci, got {pd_resolution!r}")
    if max_candidates is not None:
        d["crushing"]["max_candidates"] = int(max_candidates)
    if screening_interval is not None:
        d["crushing"]["screening_interval_steps"] = int(screening_interval)
    if relax_steps is not None:
        d["crushing"]["relax_steps"] = int(relax_steps)
    if unbalanced_limit is not None:
        d["crushing"]["unbalanced_limit"] = float(unbalanced_limit)
    if nscd_method is not None:
        d["nscd"]["method"] = str(nscd_method)
    if pd_fast_math is not None:  # None: the config's (default true)
        d["pd"]["fast_math"] = bool(pd_fast_math)
    if geometry_workers is not None:  # None: the config's (default 0, automatic)
        d["crushing"]["geometry_workers"] = int(geometry_workers)
    iv = int(interval_steps)
    d["output"] = {
        "interval_steps": iv,
        "snapshot_steps": iv * (10**9 // iv),
        "file": "run.h5",
        "progress_seconds": 1e9,
    }
    return scene_from_dict(d, source=str(config))


# ---------------------------------------------------------------------------- warp
def consolidate_budgeted(
    scene, loose, *, device: str, budget_s: float, status: dict, end_at: float, iterations: int | None = None
):
    """coupling.triaxial.specimen.consolidate with a wall-time budget (its ``deadline``): (Specimen, info).

    Same protocol, agitation and convergence test as every other specimen; when ``budget_s``
    runs out first the partly consolidated state comes back with ``consolidated`` False.
    """
    from coupling.triaxial.specimen import consolidate

    cfg = scene.specimen
    t0 = time.perf_counter()
    deadline = min(t0 + budget_s, end_at)
    status.update(phase="consolidation", prep_steps=0)
    stamps = []  # perf_counter after each of the first steps

    def on_step(sim):
        if len(stamps) < 4:
            stamps.append(time.perf_counter())
        status["prep_steps"] = sim.step_index
        status["left_s"] = deadline - time.perf_counter()

    def on_window(sim, m):
        status.update(stress_error=m["stress_error"], unbalanced=m["unbalanced"], void_ratio=m["void_ratio"])

    sp = consolidate(
        scene, loose, device=device, deadline=deadline, iterations=iterations, on_step=on_step, on_window=on_window
    )
    wall = time.perf_counter() - t0
    steps = np.diff(stamps) if len(stamps) > 1 else np.zeros(0)
    first_step = float(np.median(steps)) if steps.size else 0.0
    t_build = (stamps[0] - t0 - first_step) if stamps else wall
    nsteps = int(sp.steps)
    info = {
        "consolidated": bool(sp.converged),
        "steps": nsteps,
        "wall_s": round(wall, 2),
        "model_build_s": round(max(t_build, 0.0), 3),
        "first_steps_s": [round(float(x), 4) for x in steps],
        "s_per_step": round((wall - max(t_build, 0.0)) / max(nsteps, 1), 5),
        "stress_error": None,
        "unbalanced": float(sp.unbalanced),
        "void_ratio": float(sp.void_ratio),
        "stress_MPa": [round(float(x) / 1e6, 4) for x in sp.stress],
        "budget_s": round(budget_s, 1),
        "max_steps": int(cfg.max_consolidation_steps),
        "min_steps": int(cfg.min_consolidation_steps),
        "pgs_iterations": int(iterations if iterations is not None else scene.nscd.iterations),
    }
    sig3 = float(scene.triaxial.sigma3)
    info["stress_error"] = float(np.max(np.abs(np.asarray(sp.stress) - sig3)) / sig3)
    if not sp.converged:
        info["stopped_by"] = "budget"
    return sp, info


class ShearWatch(ShearObserver):
    """The budgeted shear's observer (coupling.jobs.run.ShearLoop): the warm-up steps' times, the
    end of the warm-up (wall, strain, steps) and the heartbeat's ``status``."""

    def __init__(self, status: dict, warmup_steps: int):
        self.status = status
        self.warmup_steps = int(warmup_steps)
        self.first = []  # wall time of each warm-up step
        self.warm = None  # (wall, strain, steps) at the end of the warm-up
        self.screening_starts = []  # (wall, strain, steps) right before each screening hook

    def rate(self, strain: float) -> float | None:
        """Wall s per 1 % strain since the end of the warm-up."""
        if self.warm is None:
            return None
        ds = strain - self.warm[1]
        return (time.perf_counter() - self.warm[0]) / (100.0 * ds) if ds > 0 else None

    def stepped(self, loop, step_s):
        if len(self.first) < self.warmup_steps:
            self.first.append(step_s)
            if len(self.first) == self.warmup_steps:
                self.warm = (time.perf_counter(), loop.run.protocol.axial_strain(), loop.steps)

    def hook_started(self, loop, hook):
        self.screening_starts.append((time.perf_counter(), loop.run.protocol.axial_strain(), loop.steps))
        self.status.update(**{"in": "screening/PD batch", "in_since": _elapsed()})

    def hook_done(self, loop, hook, info, wall_s):
        self.status["in"] = None
        c = getattr(hook, "counts", None)
        if c is not None:
            self.status.update(events=c["broken"], screenings=c["screenings"], pd_grains=c["analysed"])
        self.status["bodies"] = len(loop.run.sim.bodies)

    def step_done(self, loop):
        strain = loop.run.protocol.axial_strain()
        self.status.update(
            steps=loop.steps, strain=strain, s_per_1pct=self.rate(strain), left_s=loop.deadline - time.perf_counter()
        )


def screening_cycle_rates(starts) -> dict:
    """Wall s per 1 % strain over whole screening cycles from ``starts`` ((wall s, strain, steps)
    at each screening's start): "from_second_screening" (the steady rate; needs three starts)
    and "from_first_screening" (two), each with its cycle count, wall time and strain (%)."""
    out = {}
    for name, k0 in (("from_second_screening", 1), ("from_first_screening", 0)):
        if len(starts) >= k0 + 2 and starts[-1][1] > starts[k0][1]:
            dt, de = starts[-1][0] - starts[k0][0], 100.0 * (starts[-1][1] - starts[k0][1])
            out[name] = {
                "cycles": len(starts) - 1 - k0,
                "wall_s": round(dt, 3),
                "strain_percent": round(de, 4),
                "s_per_1pct_strain": dt / de,
            }
    return out


def shear_budgeted(
    scene,
    specimen,
    *,
    device: str,
    out_dir: Path,
    budget_s: float,
    end_at: float,
    status: dict,
    warmup_steps: int = 20,
    pd_guard: float = 1.5,
    first_pd_estimate: float = 0.0,
) -> dict:
    """The shear of coupling.jobs.run.run_scene (its loop, coupling.jobs.run.ShearLoop) with a
    wall-time budget; returns timings and counters.

    A screening is not started when the time left is below ``pd_guard`` × the wall time of the
    last screening that ran PD analyses (or below ``first_pd_estimate`` s before the first one):
    a PD batch cannot be interrupted, and the run must end inside the wall limit."""
    from coupling.breakage.hook import BreakageHook, crushing_summary
    from coupling.io.records import RecordsWriter
    from coupling.jobs.run import ShearLoop, TriaxialRun
    from coupling.sim.simulation import Simulation
    from coupling.sim.scene import scene_to_dict
    from coupling.triaxial.protocol import ShearProtocol

    t0 = time.perf_counter()
    records = RecordsWriter(out_dir / scene.output.file, mode="w", scene_dict=scene_to_dict(scene))
    g = records.h5.require_group("specimen")
    for k, v in specimen.summary().items():
        g.attrs[k] = json.dumps(v)
    sim = Simulation.from_specimen(scene, specimen, device=device)
    t_build = time.perf_counter() - t0
    protocol = ShearProtocol(scene, sim)
    t1 = time.perf_counter()
    hooks = []
    hook = None
    if scene.has("crushing"):
        hook = BreakageHook.from_scene(scene)
        hook.gc_of(sim.bodies)  # eq. 3 draws once, outside the timed loop
        hooks.append(hook)
    t_hook = time.perf_counter() - t1
    run = TriaxialRun(scene=scene, sim=sim, protocol=protocol, records=records, hooks=hooks)
    res = {
        "model_build_s": round(t_build, 3),
        "hook_build_s": round(t_hook, 3),
        "bodies_start": len(sim.bodies),
        "stopped": "budget",
    }
    watch = ShearWatch(status, warmup_steps)
    loop = ShearLoop(
        run,
        deadline=min(time.perf_counter() + budget_s, end_at),
        pd_guard=pd_guard,
        first_pd_estimate=first_pd_estimate,
        observer=watch,
    )
    status.update(
        phase="shear", steps=0, strain=0.0, bodies=len(sim.bodies), events=0, screenings=0, pd_grains=0, s_per_1pct=None
    )
    if hook is not None:
        hook._last_end = time.perf_counter()  # the hook's NSCD timer starts with the loop
    try:
        res["stopped"] = loop.shear()
    except _Stop:
        res["stopped"] = "signal"
    except Exception as e:  # noqa: BLE001 - one GPU call: report what was measured up to the error
        import traceback

        traceback.print_exc()
        sys.stderr.flush()
        res["stopped"] = f"error at step {sim.step_index}: {type(e).__name__}: {e}"
    t_end = time.perf_counter()
    loop_wall = loop.wall_s
    strain = float(protocol.axial_strain())
    try:
        loop.finish()  # the last series row and the one snapshot: the final state
    except _Stop:
        pass
    except Exception as e:  # noqa: BLE001 - the numbers matter more than the last snapshot
        res["final_snapshot_error"] = f"{type(e).__name__}: {e}"
    cs = {}
    try:
        cs = crushing_summary(records.h5, bodies_end=len(sim.bodies), hooks=[h for h in hooks])
    except Exception as e:  # noqa: BLE001
        res["crushing_summary_error"] = f"{type(e).__name__}: {e}"
    scr_log = []
    try:
        ev = records.h5["events"]
        if "screening" in ev and int(ev["screening"].attrs.get("rows", 0)):
            g = ev["screening"]
            n = int(g.attrs["rows"])
            cols = [
                c
                for c in (
                    "step",
                    "strain",
                    "grains",
                    "candidates",
                    "broken",
                    "children",
                    "system_unbalanced",
                    "max_load_ratio",
                    "pd_time",
                    "pd_activity",
                )
                if c in g
            ]
            vals = {c: g[c][:n] for c in cols}
            for i in range(max(0, n - 40), n):  # the last 40 screenings
                scr_log.append(
                    {c: (round(float(vals[c][i]), 5) if vals[c].dtype.kind == "f" else int(vals[c][i])) for c in cols}
                )
    except Exception as e:  # noqa: BLE001
        res["screening_log_error"] = f"{type(e).__name__}: {e}"
    records.close()
    if hook is not None:
        res["geometry_pool"] = {"workers": hook.geometry_pool.size, "start_s": round(hook.geometry_pool.start_time, 3)}
        hook.close()  # its geometry worker processes
    # rate: from the end of the warm-up to the end (the warm-up holds the first launches)
    first, warm = watch.first, watch.warm
    if warm is not None and strain > warm[1]:
        rate = (t_end - warm[0]) / (100.0 * (strain - warm[1]))
        rate_basis = "after_warmup"
    elif strain > 0:
        rate = loop_wall / (100.0 * strain)
        rate_basis = "whole_loop (fewer steps than --warmup-steps)"
    else:
        rate = None
        rate_basis = "no strain"
    # whole screening cycles (screening, PD, 600 held steps, shear to the next screening): the
    # steady rate, from the second screening's start to the last one's (the first screening is
    # larger, and a run ends anywhere in a cycle); also from the first screening's start
    st = watch.screening_starts
    cycles = screening_cycle_rates(st)
    tim = dict(hook.timings) if hook is not None else {}
    other = sum(tim.get(k, 0.0) for k in ("screening", "pd", "geometry", "rebuild"))
    t_step, t_meas = loop.step_s, loop.records_s
    split = {
        "nscd_steps": round(t_step, 3),
        "measure_records": round(t_meas, 3),
        "screening": round(tim.get("screening", 0.0), 3),
        "pd": round(tim.get("pd", 0.0), 3),
        "geometry": round(tim.get("geometry", 0.0), 3),
        "rebuild": round(tim.get("rebuild", 0.0), 3),
        "other": round(loop_wall - t_step - t_meas - other, 3),
    }
    counts = dict(hook.counts) if hook is not None else {}
    pd_time = tim.get("pd", 0.0)
    steady = first[warmup_steps // 2 :] if len(first) >= 4 else first
    res.update(
        steps=loop.steps,
        held_steps=loop.held_steps,
        strain=strain,
        loop_wall_s=round(loop_wall, 3),
        rate=rate,
        rate_basis=rate_basis,
        screening_cycles=cycles,
        screening_starts=[{"wall_s": round(w - t0, 3), "strain": round(e, 6), "steps": int(n)} for w, e, n in st],
        time_split_s=split,
        hook_timings_s={k: round(v, 3) for k, v in tim.items()},
        counts=counts,
        pd_time_split_s=({k: round(v, 3) for k, v in hook.pd_time_split.items()} if hook is not None else {}),
        pd_grains=int(counts.get("analysed", 0)),
        pd_time_s=round(pd_time, 3),
        pd_grains_per_s=(counts.get("analysed", 0) / pd_time) if pd_time > 0 else None,
        bodies_end=len(sim.bodies),
        events=int(counts.get("broken", 0)),
        screenings=int(counts.get("screenings", 0)),
        warmup={
            "steps": len(first),
            "first_step_s": round(first[0], 4) if first else None,
            "warmup_steps_s": round(sum(first), 4),
            "steady_step_s_in_warmup": round(float(np.median(steady)), 5) if steady else None,
            "warmup_excess_s": round(sum(first) - len(first) * float(np.median(steady)), 4) if steady else None,
            "strain_at_end": warm[1] if warm else None,
        },
        crushing_summary={k: v for k, v in cs.items() if not isinstance(v, dict)},
        screening_log=scr_log,
    )
    return res


def prepare_budgeted(scene, a, *, status: dict, end_at: float, setup: dict, result: dict):
    """RSA packing and budgeted consolidation of the scene's specimen: (Specimen, info)."""
    from coupling.triaxial.specimen import loose_specimen

    status["phase"] = "RSA packing"
    t0 = time.perf_counter()
    loose = loose_specimen(scene)
    setup["rsa_packing_s"] = round(time.perf_counter() - t0, 3)
    result["setup_s"] = setup
    print(
        f"RSA packing of {loose.count} grains: {setup['rsa_packing_s']} s (box "
        f"{' x '.join(f'{1e3 * x:.2f}' for x in loose.box_gaps())} mm, e = {loose.void_ratio:.3f})",
        flush=True,
    )
    # consolidation: its budget, clipped so the shear keeps at least min(budget, 30 s)
    left = end_at - time.perf_counter()
    prep_budget = max(0.0, min(a.prep_budget, left - min(a.budget, 30.0)))
    sp, cons = consolidate_budgeted(
        scene, loose, device=a.device, budget_s=prep_budget, status=status, end_at=end_at, iterations=a.prep_iterations
    )
    if cons["consolidated"]:
        print(
            f"consolidated in {cons['steps']} steps, {cons['wall_s']} s: stress error "
            f"{cons['stress_error']:.2%}, unbalanced {cons['unbalanced']:.3f}, e = {cons['void_ratio']:.3f}",
            flush=True,
        )
    else:
        print(
            f"PARTLY CONSOLIDATED: stopped by {cons['stopped_by']} after {cons['steps']} steps, "
            f"{cons['wall_s']} s (stress error {cons['stress_error']:.2%} against "
            f"{scene.specimen.stress_tolerance:.0%}, unbalanced {cons['unbalanced']:.3f} against "
            f"{scene.specimen.unbalanced_tolerance}); shearing from this state",
            flush=True,
        )
    return sp, cons


# ---------------------------------------------------------------------------- main
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="Warp device of NSCD and PD (cpu or cuda:0)")
    ap.add_argument("--grains", type=int, default=5000, help="sphere count (paper: 5000; the box scales with it)")
    ap.add_argument("--prep-budget", type=float, default=170.0, help="consolidation wall-time budget (s)")
    ap.add_argument("--budget", type=float, default=200.0, help="shear wall-time budget (s)")
    ap.add_argument(
        "--wall-limit",
        type=float,
        default=450.0,
        help="hard cap on the whole process (s, from its start); phases are clipped to it",
    )
    ap.add_argument("--reserve", type=float, default=15.0, help="seconds kept for the summary within --wall-limit")
    ap.add_argument("--out", required=True, help="output directory (run.h5, specimen.h5, result.json)")
    ap.add_argument(
        "--specimen",
        default=None,
        help="consolidated specimen.h5 of an earlier run: skip packing and consolidation and shear "
        "from it (a second device call goes on where the first one stopped)",
    )
    ap.add_argument("--config", default=str(PAPER_CONFIG), help="crushable scene TOML (default: the paper case)")
    ap.add_argument(
        "--pd-resolution",
        choices=("paper", "ci"),
        default="paper",
        help="paper: h = 0.055 d, kappa = 2.4; ci: h = 0.1 d, kappa = 1.7, 10 N load steps",
    )
    ap.add_argument("--max-candidates", type=int, default=None, help="cap on PD analyses per screening (paper: none)")
    ap.add_argument("--screening-interval", type=int, default=None, help="NSCD steps between screenings (paper: 600)")
    ap.add_argument("--relax-steps", type=int, default=None, help="platen hold after a breakage (paper: 600)")
    ap.add_argument(
        "--unbalanced-limit",
        type=float,
        default=None,
        help="grain and system unbalanced ratio limit of the screening (paper: 0.02; small and short "
        "runs often stay above it, so no grain is analysed)",
    )
    ap.add_argument("--iterations", type=int, default=None, help="PGS sweeps per step (paper config: 300)")
    ap.add_argument(
        "--prep-iterations", type=int, default=None, help="PGS sweeps per consolidation step (default: as --iterations)"
    )
    ap.add_argument("--warmup-steps", type=int, default=20, help="first shear steps left out of the rate")
    ap.add_argument(
        "--first-pd-estimate",
        type=float,
        default=None,
        help="s a first PD batch may take: no screening starts with less time left (default: 40 s on "
        "cuda, 0 on cpu); later screenings need 1.5 x the last PD screening's time",
    )
    ap.add_argument("--progress-every", type=float, default=20.0, help="seconds between progress lines")
    ap.add_argument("--no-compile", action="store_true", help="skip wp.force_load (kernels compile on first launch)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument(
        "--geometry-workers",
        type=int,
        default=None,
        help="[crushing] geometry_workers: processes for the child shapes (0 automatic, 1 serial)",
    )
    ap.add_argument(
        "--nscd-method",
        default=None,
        help="[nscd] method: auto, gauss_seidel, contact_colored or jacobi (config: auto)",
    )
    ap.add_argument(
        "--pd-fast-math",
        dest="pd_fast_math",
        action="store_const",
        const=True,
        default=None,
        help="[pd] fast_math = true (CUDA bond kernels; the default)",
    )
    ap.add_argument(
        "--pd-slot-loads",
        default=None,
        metavar="D/F",
        help="CUDA bond kernels' slot loads for ADRTuning 'auto' (dilatation/force, pd.solver_kernels."
        "SLOT_LOADS; sets pd.tuning.AUTO_SLOT_LOADS['cuda'] in this process; default: the code's)",
    )
    ap.add_argument(
        "--pd-max-registers",
        type=int,
        default=None,
        help="register cap of the automatic choice with non-plain slot loads "
        "(pd.tuning.AUTO_REGISTERS_NON_PLAIN in this process; default: the code's)",
    )
    ap.add_argument(
        "--pd-exact-math",
        dest="pd_fast_math",
        action="store_const",
        const=False,
        help="[pd] fast_math = false (exact CUDA bond kernels)",
    )
    return ap.parse_args(argv)


def main(argv=None) -> dict:
    """Run the case; prints progress and the JSON line, returns the result dict."""
    a = parse_args(argv)
    out_dir = Path(a.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t_main = time.perf_counter()
    # the limit counts from the process start when run as a script, from main() when called
    t_ref = T_PROCESS if __name__ == "__main__" else t_main
    end_at = t_ref + a.wall_limit - a.reserve
    status: dict = {"phase": "set-up"}
    result: dict = {"device": a.device, "grains": int(a.grains), "stopped": "not started"}
    hb = Heartbeat(status, a.progress_every, out_dir / "partial.json")
    old = {}

    def _sig(signum, frame):
        raise _Stop(signal.Signals(signum).name)

    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGTERM, signal.SIGINT):
            old[s] = signal.signal(s, _sig)
    status["partial"] = lambda: dict(result, partial=True, status={k: v for k, v in status.items() if k != "partial"})
    hb.start()
    setup = {}
    pd_kernels = _override_pd_kernels(a.pd_slot_loads, a.pd_max_registers)
    try:
        print(
            f"paper_case: {a.grains} grains, device {a.device}, prep budget {a.prep_budget:.0f} s, shear budget "
            f"{a.budget:.0f} s, wall limit {a.wall_limit:.0f} s, out {out_dir}",
            flush=True,
        )
        t0 = time.perf_counter()
        scene = build_scene(
            grains=a.grains,
            device=a.device,
            pd_resolution=a.pd_resolution,
            max_candidates=a.max_candidates,
            screening_interval=a.screening_interval,
            relax_steps=a.relax_steps,
            iterations=a.iterations,
            config=Path(a.config),
            seed=a.seed,
            unbalanced_limit=a.unbalanced_limit,
            nscd_method=a.nscd_method,
            pd_fast_math=a.pd_fast_math,
            geometry_workers=a.geometry_workers,
        )
        setup["scene_s"] = round(time.perf_counter() - t0, 3)
        result["settings"] = {
            "config": str(a.config),
            "pd_resolution": a.pd_resolution,
            "sigma3_Pa": scene.triaxial.sigma3,
            "b": scene.triaxial.b,
            "diameter_m": scene.specimen.diameter,
            "pd": dict(scene.pd),
            "crushing": dict(scene.crushing),
            "nscd_iterations": scene.nscd.iterations,
            "nscd_method": scene.nscd.method,
            "dt_s": scene.nscd.dt,
            "platen_velocity_m_s": scene.triaxial.platen_velocity,
            "prep_budget_s": a.prep_budget,
            "budget_s": a.budget,
            "wall_limit_s": a.wall_limit,
            "pd_cuda_kernels": pd_kernels,
        }
        t0 = time.perf_counter()
        comp = {"skipped": True} if a.no_compile else warp_compile(a.device, crushing=scene.has("crushing"))
        result["warp_compile_s"] = comp.get("force_load_s")
        result["warp_compile"] = comp
        result["device_name"] = device_name(a.device)
        setup["warp_s"] = round(time.perf_counter() - t0, 3)
        print(
            f"warp: device {result['device_name']}, init {comp.get('init_s')} s, kernel load/compile "
            f"{comp.get('force_load_s')} s",
            flush=True,
        )
        from coupling.triaxial.specimen import load_specimen, save_specimen

        if a.specimen:
            sp = load_specimen(a.specimen)
            if sp.count != a.grains:
                raise ValueError(f"--specimen {a.specimen} holds {sp.count} grains, --grains is {a.grains}")
            cons = {
                "consolidated": None,
                "loaded_from": str(a.specimen),
                "void_ratio": sp.void_ratio,
                "model_build_s": 0.0,
            }
            result["setup_s"] = setup
            print(f"specimen {a.specimen}: {sp.count} grains, e = {sp.void_ratio:.3f} (no consolidation)", flush=True)
        else:
            sp, cons = prepare_budgeted(scene, a, status=status, end_at=end_at, setup=setup, result=result)
        setup["consolidation_model_build_s"] = cons["model_build_s"]
        result["consolidation"] = cons
        status["phase"] = "shear set-up (records, NSCD model, breakage hook)"
        save_specimen(out_dir / "specimen.h5", sp, scene=scene)
        left = end_at - time.perf_counter()
        budget = max(0.0, min(a.budget, left))
        sh = shear_budgeted(
            scene,
            sp,
            device=a.device,
            out_dir=out_dir,
            budget_s=budget,
            end_at=end_at,
            status=status,
            warmup_steps=a.warmup_steps,
            first_pd_estimate=(
                a.first_pd_estimate
                if a.first_pd_estimate is not None
                else (40.0 if a.device.startswith("cuda") else 0.0)
            ),
        )
        setup["shear_model_build_s"] = sh["model_build_s"]
        setup["hook_build_s"] = sh["hook_build_s"]
        rate, basis = sh["rate"], sh["rate_basis"]
        steady = sh["screening_cycles"].get("from_second_screening")
        if steady is not None:  # whole cycles: the steady rate (a run ends anywhere in a cycle)
            rate, basis = steady["s_per_1pct_strain"], "screening_cycles_from_second"
        strain = sh["strain"]
        result.update(
            steps=sh["steps"],
            held_steps=sh["held_steps"],
            strain_reached=strain,
            strain_percent=100.0 * strain,
            wall_s_per_1pct_strain=rate,
            rate_basis=basis,
            rate_after_warmup_s_per_1pct=sh["rate"],
            screening_cycles=sh["screening_cycles"],
            screening_starts=sh["screening_starts"],
            steps_per_1pct_strain=(sh["steps"] / strain / 100.0) if strain > 0 else None,
            s_per_step=(sh["loop_wall_s"] / sh["steps"]) if sh["steps"] else None,
            projected_hours_to_60pct=(60.0 * rate / 3600.0) if rate else None,
            time_split_s=sh["time_split_s"],
            hook_timings_s=sh["hook_timings_s"],
            pd_time_split_s=sh["pd_time_split_s"],
            pd_grains_analysed=sh["pd_grains"],
            pd_time_s=sh["pd_time_s"],
            pd_grains_per_s=sh["pd_grains_per_s"],
            pd_activity=(
                sh["counts"]["pd_active_point_iterations"] / sh["counts"]["pd_point_iterations"]
                if sh["counts"].get("pd_point_iterations")
                else None
            ),
            bodies_start=sh["bodies_start"],
            bodies_end=sh["bodies_end"],
            crushing_events=sh["events"],
            screenings=sh["screenings"],
            crushing_counts=sh["counts"],
            crushing_summary=sh["crushing_summary"],
            screening_log=sh["screening_log"],
            warmup=sh["warmup"],
            shear_wall_s=sh["loop_wall_s"],
            stopped=sh["stopped"],
            consolidated=cons["consolidated"],
            note=(
                "projection = wall_s_per_1pct_strain x 60 %, shear only (no consolidation): with at least "
                "three screenings the rate of the whole screening cycles from the second screening's start to "
                "the last one's (screening, PD, held steps, shear), else from the end of the warm-up to the end "
                "(which counts the first 600 steps without PD, and a run that ends before a screening, as "
                "cheap strain); crushing and bodies grow with strain, so later cycles may cost more"
            ),
        )
    except _Stop as e:
        result["stopped"] = f"signal {e}"
        result["status_at_stop"] = {k: v for k, v in status.items() if k != "partial"}
    except Exception as e:  # noqa: BLE001 - the JSON line comes in any case
        import traceback

        traceback.print_exc()
        sys.stderr.flush()
        result["stopped"] = f"error in {status.get('phase')}: {type(e).__name__}: {e}"
        result["status_at_stop"] = {k: v for k, v in status.items() if k != "partial"}
    finally:
        hb.stop()
        for s, h in old.items():
            signal.signal(s, h)
    result["total_wall_s"] = round(time.perf_counter() - t_ref, 2)
    for k in RESULT_KEYS:
        result.setdefault(k, None)
    (out_dir / "result.json").write_text(json.dumps(result, indent=1, default=str))
    try:
        (out_dir / "partial.json").unlink()
    except FileNotFoundError:
        pass
    print(json.dumps(result, default=str), flush=True)
    return result


if __name__ == "__main__":
    main()
    sys.exit(0)
