"""Wall time per 1 % axial strain of the NC triaxial test against the grain count N (CPU or GPU).

Usage: python benchmarks/triaxial_cost.py [--counts 100 300 1000] [--device cpu] [--strain 0.02]

For each N: random packing + consolidation to 1.5 MPa (time reported), then shear at b = 0.5
with the paper's settings (μ = 0.3, dt = 1e-5 s, 0.05 m/s platen, 300 PGS sweeps) to
``--strain``; prints one JSON line per N with seconds per 1 % strain, steps per 1 % strain,
seconds per step and the mean contact count. The box scales with N (16 mm at 5000), so the
steps per 1 % strain grow like N^(1/3).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import sys
from pathlib import Path

if not __package__:  # run as a script (python benchmarks/triaxial_cost.py): this checkout's packages first
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--strain", type=float, default=0.02)
    ap.add_argument(
        "--max-consolidation-steps",
        type=int,
        default=40000,
        help="cap on consolidation steps (shear starts from the state reached)",
    )
    args = ap.parse_args()
    from coupling.io.records import read_series
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import scene_from_dict

    for n in args.counts:
        scene = scene_from_dict(
            {
                "name": f"cost_{n}",
                "seed": 1,
                "specimen": {
                    "count": n,
                    "initial_packing_fraction": 0.33,
                    "min_consolidation_steps": 300,
                    "max_consolidation_steps": args.max_consolidation_steps,
                },
                "nscd": {"iterations": 300, "device": args.device},
                "triaxial": {"sigma3": 1.5e6, "b": 0.5, "target_strain": args.strain},
                "output": {"interval_steps": 50, "snapshot_steps": 100000},
            }
        )
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            from coupling.triaxial.specimen import prepare_specimen, save_specimen

            sp = prepare_specimen(scene, device=args.device)
            t_cons = time.perf_counter() - t0
            save_specimen(f"{d}/sp.h5", sp)
            scene.specimen.file = f"{d}/sp.h5"
            t1 = time.perf_counter()
            out = run_scene(scene, out_dir=d, progress=False, device=args.device)
            t_shear = time.perf_counter() - t1
            s = read_series(f"{d}/{scene.output.file}")
        strain = out["final_axial_strain"]
        print(
            json.dumps(
                {
                    "N": n,
                    "device": args.device,
                    "consolidation_s": round(t_cons, 1),
                    "consolidation_steps": sp.steps,
                    "consolidated": bool(getattr(sp, "converged", True)),
                    "void_ratio": round(sp.void_ratio, 4),
                    "shear_s": round(t_shear, 1),
                    "steps": out["steps"],
                    "s_per_1pct_strain": round(t_shear / (100 * strain), 2),
                    "steps_per_1pct_strain": round(out["steps"] / (100 * strain), 1),
                    "ms_per_step": round(1e3 * t_shear / out["steps"], 2),
                    "mean_contacts": round(float(s["contacts"].mean()), 1),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
