"""``pdnscd figures RUN_OR_SWEEP_DIR [--out DIR]``: the paper's figures and their numbers.

Reads one run record (``.h5``), a run directory, or a sweep directory of case
subdirectories; writes ``figNN_*.png`` / ``.pdf`` (Figs 3-18 of the paper), ``figures.json``
and ``figures.csv`` (every plotted number) and ``runs.csv`` / ``runs.json`` (one row of
summary measures per run). ``--validate`` also writes a markdown report checking the runs claim
by claim against the paper (``coupling/post/validation.py``; ``--validation-out PATH``). A figure
whose data the records lack is skipped with a note.
"""

from __future__ import annotations

import csv
from pathlib import Path

from coupling.io.jsonio import dumps
from geometry.checks import ConfigError


def add_arguments(parser) -> None:
    parser.add_argument("path", help="a run record (.h5), a run directory or a sweep directory")
    parser.add_argument("--out", default=None, help="output directory (default: PATH/figures)")
    parser.add_argument(
        "--only", nargs="*", default=None, metavar="FIG", help="figures to draw, e.g. fig04 fig13 (default: all)"
    )
    parser.add_argument(
        "--validate",
        action="store_true",
        help="also check the runs claim by claim against the paper and write a markdown "
        "report (coupling/post/validation.py)",
    )
    parser.add_argument(
        "--validation-out",
        nargs="?",
        const="docs/validation.md",
        default=None,
        metavar="PATH",
        help="where --validate writes its report (default: OUT/validation.md; the option "
        "without a path: docs/validation.md)",
    )


def main(args) -> int:
    from coupling.io.progress import get_logger
    from coupling.post import figures as fg
    from coupling.post.rundata import run_summary

    log = get_logger("figures")
    path = Path(args.path)
    if not path.exists():
        raise ConfigError(f"figures: {path} does not exist")
    out = Path(args.out) if args.out else (path.parent if path.is_file() else path) / "figures"
    files = fg.find_runs(path)
    if not files:
        raise ConfigError(f"figures: no run records (*.h5) under {path}")
    runs = []
    other = 0
    for f in files:
        if not fg.is_run_record(f):
            other += 1  # specimen.h5, checkpoints ...
            continue
        try:
            runs.append(fg.read_run(f))
        except (fg.MissingData, KeyError, OSError, ValueError) as exc:
            log.warning("%s skipped: %s", f, exc)
    if other:
        log.info("%d other .h5 file(s) (specimens, checkpoints) are not run records", other)
    if not runs:
        raise ConfigError(f"figures: none of the {len(files)} record files under {path} could be read")
    print(f"{len(runs)} run(s): " + "; ".join(r.label for r in runs))
    for r in runs:
        if r.partial:
            print(f"note: {r.source} is a partial run ({r.partial}): its figures end there, labelled (partial)")
    names = args.only or list(fg.FIGURES)
    unknown = [n for n in names if n not in fg.FIGURES]
    if unknown:
        raise ConfigError(f"figures: --only {unknown} not among {list(fg.FIGURES)}")
    tables = []
    for name in names:
        try:
            t = fg.FIGURES[name](runs, out)
        except fg.MissingData as exc:
            log.info("%s skipped: %s", name, exc)
            continue
        tables.append(t)
        print(f"{name}: {', '.join(Path(p).name for p in t.files)}")
        for note in t.notes:
            log.info("%s: %s", name, note)
    jpath, cpath = fg.write_tables(tables, out)
    rows = [run_summary(r) for r in runs]
    (out / "runs.json").write_text(dumps(rows, indent=1))
    keys = sorted({k for r in rows for k in r}, key=lambda k: list(rows[0]).index(k) if k in rows[0] else 99)
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    print(f"tables: {jpath}, {cpath}, {out / 'runs.csv'}")
    if args.validate or args.validation_out:
        from coupling.post import validation as va

        vpath = Path(args.validation_out) if args.validation_out else out / "validation.md"
        vpath, results = va.write_report(runs, vpath, source=str(args.path))
        n_agree = sum(v.verdict == va.AGREE for _, v in results)
        for k, (claim, v) in enumerate(results, 1):
            print(f"claim {k:2d} [{v.verdict}] {claim.statement}: {v.reason}")
        print(f"validation: {n_agree} of {len(results)} claims agree; report {vpath}")
    return 0
