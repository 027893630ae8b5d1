"""``pdnscd export RUN_DIR_OR_H5 [--every K] [--glyphs]``: ParaView files of a run.

Writes ``run.xdmf`` and ``run.viz.h5`` beside each run record (``run.h5``) found in the
directory (or for the one file given): bodies as their real shapes, centres, the contact
network and the walls, one block each at every snapshot (docs/paraview.md). For a
``pdnscd crush`` output directory (``crush.h5``) it writes ``crush.xdmf``: the PD points of
each grain at their deformed positions with damage, fragment index and displacement.
"""

from __future__ import annotations

from pathlib import Path

from geometry.checks import ConfigError


def add_arguments(parser) -> None:
    parser.add_argument("path", help="a run directory (run.h5), a crush output directory (crush.h5) or one .h5 file")
    parser.add_argument("--every", type=int, default=1, metavar="K", help="every K-th snapshot (the last always)")
    parser.add_argument(
        "--glyphs",
        action="store_true",
        help="spheres as centre points with a radius (Glyph filter) instead of surfaces: large runs",
    )


def export_path(path, *, every: int = 1, glyphs: bool = False) -> list[Path]:
    """XDMF files for the run records / crush results at ``path``; returns their paths."""
    from coupling.io import paraview
    from coupling.io.crush_records import export_crush_xdmf, is_crush_file

    path = Path(path)
    if not path.exists():
        raise ConfigError(f"export: {path} does not exist")
    files = [path] if path.is_file() else sorted(path.glob("*.h5"))
    out = []
    for h5 in files:
        if h5.name.endswith(".viz.h5") or h5.name.startswith(("checkpoint", "specimen")):
            continue
        if is_crush_file(h5):
            out.append(export_crush_xdmf(h5))
        elif paraview.has_snapshots(h5):
            out.append(paraview.export_run(h5, every=every, spheres="glyph" if glyphs else "surface"))
    if not out:
        raise ConfigError(f"export: no run records with snapshots nor crush results (*.h5) in {path}")
    return out


def main(args) -> int:
    from coupling.io.progress import get_logger

    for p in export_path(args.path, every=args.every, glyphs=args.glyphs):
        get_logger("export").info("wrote %s", p)
        print(p)
    return 0
