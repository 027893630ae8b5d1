"""``pdnscd thornton --packing fcc|rhombic --friction MU [--json]``: regular-packing benchmark.

Prints ``peak_ratio`` (peak σ1/σ3 of the NSCD run), ``theory`` (2 tanθ tan(θ + atan μ),
Thornton 1979) and ``relative_error``; see coupling/triaxial/thornton.py.
"""

from __future__ import annotations

from coupling.io.jsonio import dumps


def add_arguments(parser) -> None:
    parser.add_argument("--packing", choices=("fcc", "rhombic"), default="fcc")
    parser.add_argument("--friction", type=float, default=0.3, help="grain-grain friction mu in [0, 0.7)")
    parser.add_argument("--sigma3", type=float, default=1.5e6, help="confining stress (Pa)")
    parser.add_argument("--size", type=int, default=6, help="lattice size (cells or spheres per side)")
    parser.add_argument("--ramp-steps", type=int, default=200, help="NSCD steps (1e-5 s) of the platen load ramp")
    parser.add_argument("--iterations", type=int, default=1000, help="PGS sweeps per step")
    parser.add_argument(
        "--stacking",
        choices=("abc", "ab"),
        default="abc",
        help="rhombic only: ABC (FCC along [111]) or AB (HCP) stacking of the close-packed layers",
    )
    parser.add_argument(
        "--rotation",
        choices=("auto", "locked", "free"),
        default="auto",
        help="sphere rotation: locked (Thornton's sliding limit; default for rhombic) or free",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", action="store_true", help="print JSON (with the time series)")


def main(args) -> int:
    from coupling.sim.simulation import quiet_warp

    quiet_warp()  # keep stdout clean for --json
    from coupling.triaxial.thornton import run_thornton

    out = run_thornton(
        packing=args.packing,
        friction=args.friction,
        sigma3=args.sigma3,
        size=args.size,
        ramp_steps=args.ramp_steps,
        iterations=args.iterations,
        device=args.device,
        stacking=args.stacking,
        lock_rotation={"auto": None, "locked": True, "free": False}[args.rotation],
    )
    if args.json:
        print(dumps(out, indent=2))
    else:
        for k in (
            "packing",
            "friction",
            "theory",
            "peak_ratio",
            "relative_error",
            "onset_platen_ratio",
            "spheres",
            "wall_time_s",
        ):
            print(f"{k:18s} {out[k]}")
    return 0
