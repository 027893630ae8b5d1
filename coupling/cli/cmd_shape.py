"""``pdnscd shape MESH_FILE [--json]``: shape measures of a closed mesh file.

Prints volume (m³), area (m²), sphericity Ψ = (36πV²)^(1/3)/A (eq. 13), convexity
V/V_hull, equivalent diameter (6V/π)^(1/3) (m) and the extents along the principal axes of
inertia (m, largest first; the intermediate one is the sieve size). Mesh units are taken as
metres. A missing, unreadable or open mesh is a ConfigError (exit status 2).
"""

from __future__ import annotations

from coupling.io.jsonio import dumps


def add_arguments(parser) -> None:
    """Register the ``shape`` arguments."""
    parser.add_argument("mesh_file", metavar="MESH_FILE", help="closed triangle mesh (STL, OBJ, PLY, OFF ...), metres")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def main(args) -> int:
    """Load the mesh, compute :func:`geometry.properties.shape_measures`, print them."""
    from geometry.mesh import load_mesh
    from geometry.properties import shape_measures

    mesh = load_mesh(args.mesh_file, key="MESH_FILE")
    measures = shape_measures(mesh)
    if args.json:
        print(dumps(measures))
        return 0
    sizes = measures["principal_sizes"]
    rows = [
        ("file", args.mesh_file, ""),
        ("volume", f"{measures['volume']:.6e}", "m^3"),
        ("area", f"{measures['area']:.6e}", "m^2"),
        ("sphericity", f"{measures['sphericity']:.4f}", "(36 pi V^2)^(1/3) / A"),
        ("convexity", f"{measures['convexity']:.4f}", "V / V_hull"),
        ("equivalent_diameter", f"{measures['equivalent_diameter']:.6e}", "m"),
        ("principal_sizes", " ".join(f"{x:.6e}" for x in sizes), "m, largest first"),
        ("sieve_size", f"{sizes[1]:.6e}", "m, intermediate extent"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value, unit in rows:
        print(f"{name:<{width}}  {value}  {unit}".rstrip())
    return 0
