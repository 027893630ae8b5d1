"""PD batch of one screening at the paper's loads, without the shear before it.

``dump`` shears the committed 12 MPa paper specimen (benchmarks/specimens/README.md) with the
crushable paper scene (``benchmarks/paper_case.py``) until its first screening, ``--steps``
NSCD steps in (default 5), and saves that screening's PD candidates — poses, contact points
and forces, volumes, G_c — to an ``.npz`` instead of analysing them. ``run`` analyses saved
candidates with the paper's [pd] settings (``coupling.breakage.hook.BreakageHook.analyse``, the
call a screening makes) on a device and prints one JSON line: grains, points, ADR
iterations, activity (the share of the batch's grain points × iterations that were active),
load steps, wall / build / solve time and where it went (``BatchResult.time_split``), grain
analyses per second, broken grains,
and with ``--profile`` the host functions that took the most time (cProfile).

    python benchmarks/bench_pd_batch.py dump --out /tmp/screening.npz
    python benchmarks/bench_pd_batch.py run --cases /tmp/screening.npz --device cuda:0
    python benchmarks/bench_pd_batch.py run --cases /tmp/screening.npz --device cpu --max-grains 4 --profile

Only sphere candidates are saved (the specimen's grains are spheres before any breakage).
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if not __package__:  # run as a script (python benchmarks/bench_pd_batch.py): this checkout's packages first
    sys.path.insert(0, str(ROOT))

SPECIMEN = ROOT / "benchmarks" / "specimens" / "paper_5000_s12_agitated.h5"
FIELDS = ("body_id", "volume", "gc", "radius", "position", "orientation", "contact_count", "points", "forces")


class _Dumped(Exception):
    pass


def save_cases(path, cases, **meta) -> None:
    """Candidates (coupling.breakage.pd_exchange.GrainLoadCase, spheres) to an .npz."""
    if any(c.pieces for c in cases):
        raise ValueError("only sphere candidates can be saved")
    np.savez_compressed(
        path,
        body_id=np.array([c.body_id for c in cases], dtype=np.int64),
        volume=np.array([c.volume for c in cases]),
        gc=np.array([c.gc for c in cases]),
        radius=np.array([c.radius for c in cases]),
        position=np.array([c.position for c in cases]).reshape(-1, 3),
        orientation=np.array([c.orientation for c in cases]).reshape(-1, 4),
        contact_count=np.array([len(c.points) for c in cases], dtype=np.int64),
        points=np.concatenate([c.points for c in cases]).reshape(-1, 3),
        forces=np.concatenate([c.forces for c in cases]).reshape(-1, 3),
        meta=json.dumps(meta),
    )


def load_cases(path, max_grains: int | None = None) -> tuple[list, dict]:
    """(list of GrainLoadCase, meta) from :func:`save_cases`' file."""
    from coupling.breakage.pd_exchange import GrainLoadCase

    z = np.load(path)
    ends = np.cumsum(z["contact_count"])
    starts = ends - z["contact_count"]
    n = len(z["body_id"]) if max_grains is None else min(int(max_grains), len(z["body_id"]))
    cases = [
        GrainLoadCase(
            body_id=int(z["body_id"][k]),
            volume=float(z["volume"][k]),
            gc=float(z["gc"][k]),
            position=z["position"][k],
            orientation=z["orientation"][k],
            points=z["points"][starts[k] : ends[k]],
            forces=z["forces"][starts[k] : ends[k]],
            radius=float(z["radius"][k]),
        )
        for k in range(n)
    ]
    return cases, json.loads(str(z["meta"]))


def dump(a) -> dict:
    from benchmarks import paper_case as pc
    from coupling.breakage.hook import BreakageHook

    saved = {}

    def analyse(self, cases):
        save_cases(a.out, cases, specimen=str(a.specimen), steps=int(a.steps), config=str(pc.PAPER_CONFIG))
        saved["candidates"] = len(cases)
        raise _Dumped

    original, BreakageHook.analyse = BreakageHook.analyse, analyse
    log = io.StringIO()  # the paper case's own lines and its report of the stop are not this tool's
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            pc.main(
                [
                    "--device",
                    a.device,
                    "--grains",
                    "5000",
                    "--specimen",
                    str(a.specimen),
                    "--budget",
                    "600",
                    "--wall-limit",
                    "900",
                    "--screening-interval",
                    str(a.steps),
                    "--unbalanced-limit",
                    "1.0",
                    "--progress-every",
                    "1e9",
                    "--out",
                    tmp,
                ]
            )
        except _Dumped:
            pass
        finally:
            BreakageHook.analyse = original
    if "candidates" not in saved:
        raise SystemExit("no screening reached: nothing saved\n" + log.getvalue()[-2000:])
    return {"saved": str(a.out), **saved}


def fragment_statistics(res) -> dict:
    """Broken share, major fragments per broken grain (mean and histogram) and fines (share of
    the broken grains' volume, and of every candidate's) of a BatchResult."""
    broken = [g for g in res.grains if g.broken]
    nfrag = np.array([len(g.fragments) for g in broken], dtype=np.int64)
    vol_b = sum(g.grain_volume for g in broken)
    vol = sum(g.grain_volume for g in res.grains)
    return {
        "broken_fraction": round(len(broken) / max(len(res.grains), 1), 4),
        "fragments_per_broken_mean": round(float(nfrag.mean()), 3) if len(nfrag) else None,
        "fragments_per_broken_histogram": {int(k): int(v) for k, v in zip(*np.unique(nfrag, return_counts=True))},
        "fines_percent_of_broken": round(100 * sum(g.fines_volume for g in broken) / vol_b, 3) if vol_b else None,
        "fines_percent_of_all": round(100 * sum(g.fines_volume for g in res.grains) / vol, 3) if vol else None,
    }


def run(a) -> dict:
    from benchmarks.overrides import parse_overrides
    from benchmarks import paper_case as pc
    from coupling.breakage.hook import BreakageHook

    cases, meta = load_cases(a.cases, a.max_grains)
    scene = pc.build_scene(grains=5000, device=a.device, pd_resolution=a.pd_resolution)
    if a.fast_math != "default":
        scene.pd["fast_math"] = a.fast_math == "on"
    scene.pd.update(parse_overrides(a.set, tool="bench_pd_batch"))  # [pd] overrides: KEY=VALUE
    if a.gc_scale != 1.0:  # grains of another G_c0 (e.g. calibrated): every case's G_c scaled
        for c in cases:
            c.gc *= a.gc_scale
    hook = BreakageHook.from_scene(scene)
    hook.analyse(cases[: min(2, len(cases))])  # warm-up: kernels compiled / loaded
    prof = cProfile.Profile() if a.profile else None
    t0 = time.perf_counter()
    if prof:
        prof.enable()
    res = hook.analyse(cases)
    if prof:
        prof.disable()
    wall = time.perf_counter() - t0
    out = {
        "device": a.device,
        "grains": len(cases),
        "points": res.points,
        "iterations": res.iterations,
        "activity": (
            round(res.active_point_iterations / (res.points * res.iterations), 4)
            if res.points and res.iterations
            else None
        ),
        "launched": (
            round(res.launched_point_iterations / (res.points * res.iterations), 4)
            if res.points and res.iterations
            else None
        ),
        "load_steps": res.load_steps,
        "wall_s": round(wall, 3),
        "build_s": round(res.build_time, 3),
        "solve_s": round(res.solve_time, 3),
        "grain_analyses_per_s": round(len(cases) / wall, 3),
        "broken": int(sum(g.broken for g in res.grains)),
        "fast_math": bool(hook.pd.fast_math),
        "pd_resolution": a.pd_resolution,
        "cases": str(a.cases),
        "dumped_after_steps": meta.get("steps"),
        "time_split_s": {k: round(v, 3) for k, v in res.time_split.items()},
        "check_counts": res.check_counts,
        **fragment_statistics(res),
        "pd_overrides": list(a.set or []),
        "gc_scale": a.gc_scale,
    }
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(15)
        out["profile_top"] = [ln.strip() for ln in s.getvalue().splitlines() if ln.strip()[:1].isdigit()][:15]
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump", help="save the first screening's candidates of the paper specimen")
    d.add_argument("--specimen", type=Path, default=SPECIMEN)
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--steps", type=int, default=5, help="NSCD steps before the screening")
    d.add_argument("--device", default="cpu")
    r = sub.add_parser("run", help="analyse saved candidates in one PD batch")
    r.add_argument("--cases", type=Path, required=True)
    r.add_argument("--device", default="cpu")
    r.add_argument("--max-grains", type=int, default=None, help="the first N candidates only")
    r.add_argument("--fast-math", choices=("default", "on", "off"), default="default")
    r.add_argument("--profile", action="store_true", help="cProfile of the timed batch (host functions)")
    r.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="[pd] scene overrides, e.g. spacing_ratio=0.04 after_split=largest_piece crushed_damage=0.9",
    )
    r.add_argument(
        "--gc-scale",
        type=float,
        default=1.0,
        help="multiply every candidate's G_c (J/m²) by this (e.g. calibrated against Table 1 grains)",
    )
    r.add_argument(
        "--pd-resolution",
        choices=("paper", "ci"),
        default="paper",
        help="paper: h = 0.055 d, 4 N load steps; ci: h = 0.1 d, 10 N steps (paper_case.py)",
    )
    a = ap.parse_args(argv)
    out = dump(a) if a.cmd == "dump" else run(a)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
