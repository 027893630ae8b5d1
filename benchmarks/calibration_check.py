"""Calibration recovers its inputs (docs/pd.md, "Strength calibration"): ``pdnscd crush
--calibrate-strength`` on one population, then ``--weibull N`` with the calibrated G_c0 on a
second population (another seed); prints both fits against the target.

    python benchmarks/calibration_check.py --device cuda:0 --target 30e6 --modulus 3.0 --grains 64
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def crush(*args) -> dict:
    out = subprocess.run(
        [sys.executable, "-m", "coupling.cli.main", "crush", *args, "--json", "--quiet"],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parent.parent,
    )
    return json.loads(out.stdout)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--target", type=float, default=30e6, help="characteristic strength (Pa)")
    p.add_argument("--modulus", type=float, default=3.0, help="Weibull modulus ψ")
    p.add_argument("--diameter", type=float, default=1.7e-3)
    p.add_argument("--grains", type=int, default=64)
    p.add_argument("--spacing-ratio", type=float, default=None)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    extra = ["--spacing-ratio", str(a.spacing_ratio)] if a.spacing_ratio else []
    cal = crush(
        "--calibrate-strength",
        str(a.target),
        "--diameter",
        str(a.diameter),
        "--weibull-modulus",
        str(a.modulus),
        "--grains",
        str(a.grains),
        "--device",
        a.device,
        "--seed",
        "1",
        *extra,
    )
    with tempfile.TemporaryDirectory() as tmp:
        chk = crush(
            "--weibull",
            str(a.grains),
            "--gc",
            str(cal["gc0"]),
            "--diameter",
            str(a.diameter),
            "--weibull-modulus",
            str(a.modulus),
            "--device",
            a.device,
            "--seed",
            "2",
            "--out",
            tmp,
            *extra,
        )
    s0, m = chk["characteristic_strength_fit"], chk["weibull_modulus_fit"]
    row = {
        "gc0": cal["gc0"],
        "rounds": len(cal["rounds"]),
        "calibration_fit_strength": cal["characteristic_strength"],
        "calibration_fit_modulus": cal["weibull_modulus_fit"],
        "crushing_coefficient": cal["crushing_coefficient"],
        "screening_force_1mm": cal["screening_force_1mm"],
        "check_strength": s0,
        "check_modulus": m,
        "strength_error": s0 / a.target - 1.0,
        "modulus_error": m / a.modulus - 1.0,
        "device": cal["device"],
        "spacing_ratio": cal["spacing_ratio"],
        "horizon_ratio": cal["horizon_ratio"],
        "grains": a.grains,
    }
    print(
        f"calibrated G_c0 = {cal['gc0']:.4g} J/m^2 in {len(cal['rounds'])} rounds (fit {cal['characteristic_strength'] / 1e6:.4g} MPa, "
        f"m {cal['weibull_modulus_fit']:.3g}); kappa = {cal['crushing_coefficient']:.4g}, 0.8 F_c(1 mm) = {cal['screening_force_1mm']:.3g} N"
    )
    print(
        f"second population (seed 2): sigma0 = {s0 / 1e6:.4g} MPa ({100 * row['strength_error']:+.1f} %), "
        f"m = {m:.3g} ({100 * row['modulus_error']:+.1f} %) [{cal['device']}]"
    )
    if a.json:
        Path(a.json).write_text(json.dumps({"calibration": cal, "check": row}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
