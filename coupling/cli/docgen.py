"""Generate ``docs/scene_reference.md`` from the config dataclasses, so that it cannot drift.

``python -m coupling.cli.docgen`` rewrites the file; ``python -m coupling.cli.docgen --check`` exits 1
when the committed file differs from what the dataclasses give (``tests/test_docgen.py`` runs
the check). Every table row is one key the loader accepts: its type, default, units, allowed
range (read from the range checks in the dataclass's ``__post_init__``) and the field's
comment.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import re
import sys
import textwrap
import tokenize
import typing
from pathlib import Path

__all__ = ["SECTIONS", "CRUSH_SECTIONS", "SWEEP_SECTIONS", "generate", "section_keys", "main"]

DOC_PATH = Path(__file__).resolve().parents[2] / "docs" / "scene_reference.md"

#: units of the scene keys (SI); keys not listed are dimensionless, counts, names or flags
UNITS = {
    "specimen.diameter": "m",
    "specimen.d_min": "m",
    "specimen.d_max": "m",
    "specimen.diameters": "m",
    "specimen.box_width": "m",
    "specimen.consolidation_wall_speed": "m/s",
    "specimen.agitation_speed": "m/s",
    "specimen.max_consolidation_steps": "steps",
    "specimen.min_consolidation_steps": "steps",
    "specimen.agitation_steps": "steps",
    "material.density": "kg/m³",
    "material.young_modulus": "Pa",
    "nscd.dt": "s",
    "nscd.tolerance": "m/s (velocity change)",
    "triaxial.sigma3": "Pa",
    "triaxial.platen_velocity": "m/s",
    "triaxial.wall_density": "kg/m³",
    "triaxial.wall_thickness": "m",
    "triaxial.wall_speed_limit": "m/s",
    "triaxial.stress_smoothing_steps": "steps",
    "triaxial.stress_sample_steps": "steps",
    "triaxial.relax_steps_before_shear": "steps",
    "output.interval_steps": "steps",
    "output.snapshot_steps": "steps",
    "output.progress_seconds": "s",
    "checkpoint.every_seconds": "s",
    "crushing.screening_interval_steps": "steps",
    "crushing.relax_steps": "steps",
    "crushing.min_diameter": "m",
    "crushing.gc0": "J/m²",
    "crushing.reference_diameter": "m",
    "crushing.convex_diameter": "m",
    "crushing.decomposition_time_limit": "s",
    "pd.loading_rate": "N/s",
    "pd.load_step_time": "s",
    "grain.diameter": "m",
    "material.youngs_modulus": "Pa",
    "material.critical_energy_release_rate": "J/m²",
    "weibull.reference_diameter": "m",
}


def _scene_sections():
    from coupling.breakage.hook import CrushingConfig, PdConfig
    from coupling.sim.scene import (
        CheckpointConfig,
        MaterialConfig,
        NscdConfig,
        OutputConfig,
        SpecimenConfig,
        TriaxialConfig,
    )

    return [
        ("specimen", SpecimenConfig),
        ("material", MaterialConfig),
        ("nscd", NscdConfig),
        ("triaxial", TriaxialConfig),
        ("output", OutputConfig),
        ("checkpoint", CheckpointConfig),
        ("crushing", CrushingConfig),
        ("pd", PdConfig),
    ]


def _crush_sections():
    from coupling.io.crush_records import CrushMaterialConfig, GrainConfig, WeibullConfig
    from pd.crushing import CrushOptions
    from pd.model import Discretisation
    from pd.solver import ADROptions

    return [
        ("grain", GrainConfig),
        ("material", CrushMaterialConfig),
        ("discretisation", Discretisation),
        ("solver", ADROptions),
        ("loading", CrushOptions),
        ("weibull", WeibullConfig),
    ]


def _sweep_sections():
    from coupling.jobs.sweep import SweepConfig

    return [("sweep", SweepConfig)]


SECTIONS = _scene_sections
CRUSH_SECTIONS = _crush_sections
SWEEP_SECTIONS = _sweep_sections


def section_keys(cls) -> list[str]:
    """The keys a table of ``cls`` accepts (its init fields), in declaration order."""
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _comments(cls) -> dict[str, str]:
    """Field name → its comment (``#:`` lines above it and the trailing ``#`` comment)."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    trailing, above = {}, {}
    try:
        tokens = list(tokenize.generate_tokens(io.StringIO(src).readline))
    except tokenize.TokenError:
        tokens = []
    for tok in tokens:
        if tok.type == tokenize.COMMENT:
            trailing.setdefault(tok.start[0], tok.string.lstrip("#:").strip())
    tree = ast.parse(src)
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    out = {}
    for node in body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            name, line = node.target.id, node.lineno
            parts = []
            k = line - 2
            block = []
            while k >= 0 and lines[k].strip().startswith("#:"):
                block.insert(0, lines[k].strip()[2:].strip())
                k -= 1
            if block:
                parts.append(" ".join(block))
            if line in trailing and not lines[line - 1].strip().startswith("#"):
                parts.append(trailing[line])
            above[name] = " ".join(p for p in parts if p)
            out[name] = above[name]
    return out


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if isinstance(v, int) and (abs(v) < 10**6 or str(abs(v)).rstrip("0") != "1"):
            return str(v)
        t = f"{v:g}"
        return t.replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")
    return repr(v)


def _num(node, env: dict | None = None) -> str:
    """A bound as a number: constants, constant arithmetic (10**7, 2**63 - 1) and module
    constants of the checking function (``MIN_GRAINS``, ``SPACING_RATIO_RANGE[0]``); another
    field's value (``self.d_min``) is shown by name."""
    names = {k: v for k, v in (env or {}).items() if isinstance(v, (int, float, tuple)) and not isinstance(v, bool)}
    try:
        v = eval(compile(ast.Expression(node), "<range>", "eval"), {"__builtins__": {}, **names})  # noqa: S307
    except Exception:  # noqa: BLE001 - another field's value: shown by name
        return ast.unparse(node).replace("self.", "")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return ast.unparse(node).replace("self.", "")
    return _fmt(v)


def _resolve(node, fn, tree):
    """The value of a choice list: a literal, a module global of ``fn`` or a name imported inside it."""
    if not isinstance(node, ast.Name):
        return ast.literal_eval(node)
    for imp in ast.walk(tree):
        if isinstance(imp, ast.ImportFrom) and any((a.asname or a.name) == node.id for a in imp.names):
            import importlib

            name = next(a.name for a in imp.names if (a.asname or a.name) == node.id)
            return getattr(importlib.import_module(imp.module), name)
    return fn.__globals__[node.id]


def _ranges(cls) -> dict[str, str]:
    """Field name → allowed range, read from the check calls in ``__post_init__``."""
    fn = getattr(cls, "__post_init__", None)
    if fn is None:
        return {}
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    except (OSError, TypeError, SyntaxError):
        return {}
    out: dict[str, str] = {}
    conditions: dict[int, str] = {}

    def mark(node, cond):  # the `if` test each call sits under (e.g. size_distribution == "uniform")
        for child in ast.iter_child_nodes(node):
            c = cond
            if isinstance(node, ast.If) and child in node.body:
                c = ast.unparse(node.test).replace("self.", "")
            conditions[id(child)] = c
            mark(child, c)

    mark(tree, "")
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and len(node.args) >= 2):
            continue
        arg = node.args[1]
        if not (isinstance(arg, ast.Attribute) and isinstance(arg.value, ast.Name) and arg.value.id == "self"):
            continue
        name, kw = arg.attr, {k.arg: k.value for k in node.keywords}
        if node.func.id == "check_positive":
            text = "> 0"
        elif node.func.id == "check_choice" and len(node.args) >= 3:
            try:
                choices = sorted(_resolve(node.args[2], fn, tree))
                text = "one of " + ", ".join(f"`{c}`" for c in choices)
            except (ValueError, KeyError, ImportError, AttributeError, TypeError):
                text = "one of `" + ast.unparse(node.args[2]) + "`"
        elif node.func.id == "check_range":
            lo, hi = kw.get("low"), kw.get("high")
            lo_in = not (isinstance(kw.get("low_inclusive"), ast.Constant) and kw["low_inclusive"].value is False)
            hi_in = not (isinstance(kw.get("high_inclusive"), ast.Constant) and kw["high_inclusive"].value is False)
            env = dict(fn.__globals__)
            for imp in ast.walk(tree):  # names imported inside the check (from pd.model import ...)
                if isinstance(imp, ast.ImportFrom) and imp.module:
                    import importlib

                    for a in imp.names:
                        try:
                            env[a.asname or a.name] = getattr(importlib.import_module(imp.module), a.name)
                        except (ImportError, AttributeError):
                            pass
            left = ("[" if lo_in else "(") + _num(lo, env) if lo is not None else "(−∞"
            right = _num(hi, env) + ("]" if hi_in else ")") if hi is not None else "∞)"
            text = f"{left}, {right}"
            if isinstance(kw.get("integer"), ast.Constant) and kw["integer"].value:
                text += ", integer"
        else:
            continue
        if conditions.get(id(node)):
            text += f" (when `{conditions[id(node)]}`)"
        out.setdefault(name, text)
    return out


def _type_name(tp) -> str:
    if tp is None:
        return ""
    if isinstance(tp, type):
        return {"str": "string", "bool": "bool", "int": "int", "float": "float", "list": "list", "dict": "table"}.get(
            tp.__name__, tp.__name__
        )
    return str(tp).replace("typing.", "")


def _default(f) -> str:
    if f.default is not dataclasses.MISSING:
        v = f.default
    elif f.default_factory is not dataclasses.MISSING:
        v = f.default_factory()
    else:
        return "(required)"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (int, float)):
        return _fmt(v)
    if v is None:
        return "(none)"
    return repr(v).replace("'", '"')


def _table(section: str, cls) -> list[str]:
    hints = typing.get_type_hints(cls)
    comments, ranges = _comments(cls), _ranges(cls)
    doc = inspect.getdoc(cls) or ""
    first = doc.split("\n\n")[0].replace("\n", " ")
    rows = [
        f"### `[{section}]`" if section else "### top level",
        "",
        first,
        "",
        "| key | type | default | units | allowed | description |",
        "|---|---|---|---|---|---|",
    ]
    for f in dataclasses.fields(cls):
        if not f.init or dataclasses.is_dataclass(hints.get(f.name)):
            continue
        dotted = f"{section}.{f.name}" if section else f.name
        # a trailing "(word N)" development note in a field comment is not reference text
        desc = re.sub(r"\s*\([a-z]+ \d+\)$", "", comments.get(f.name, "")).replace("|", "\\|")
        rows.append(
            f"| `{f.name}` | {_type_name(hints.get(f.name)).replace('|', 'or')} | `{_default(f)}` | {UNITS.get(dotted, '')} | "
            f"{ranges.get(f.name, '')} | {desc} |"
        )
    rows.append("")
    return rows


def _tables(sections) -> list[str]:
    """The table of each (section, dataclass) of ``sections``."""
    return [line for section, cls in sections for line in _table(section, cls)]


def _part(title: str, intro: str, sections) -> list[str]:
    """A part of the reference: its ``## title``, the ``intro`` paragraph (a line of the file per
    ``\\n``-separated line) and the tables of ``sections``."""
    return [f"## {title}", "", *intro.split("\n"), "", *_tables(sections)]


def generate() -> str:
    """The text of docs/scene_reference.md."""
    from coupling.io.crush_records import DEPRECATED_KEYS
    from coupling.sim.scene import KNOWN_EFFECTS, Scene

    out = [
        "# Scene, crush and sweep file reference",
        "",
        "<!-- generated by `python -m coupling.cli.docgen` from the config dataclasses; do not edit by hand -->",
        "",
        "Every key the loaders accept, with its type, default, SI units and allowed range. A key not listed",
        "here is rejected with a one-line error naming the key, the file and the known keys (exit status 2).",
        "Ranges are those checked when the file is loaded: `[a, b]` inclusive, `(a, b)` exclusive.",
        "",
        "## Scene files (`pdnscd run SCENE.toml`, the base scene of a sweep)",
        "",
    ]
    top = [
        f
        for f in dataclasses.fields(Scene)
        if f.init
        and not dataclasses.is_dataclass(typing.get_type_hints(Scene).get(f.name))
        and f.name not in ("crushing", "pd")
    ]
    out += ["### top level", "", "| key | type | default | allowed |", "|---|---|---|---|"]
    allowed = {"seed": "[0, 2⁶³ − 1], integer", "effects": "list of effect names (below)", "name": "any string"}
    hints = typing.get_type_hints(Scene)
    for f in top:
        out.append(f"| `{f.name}` | {_type_name(hints.get(f.name))} | `{_default(f)}` | {allowed.get(f.name, '')} |")
    out += ["", "Effects (`effects = [...]`):", "", "| effect | what it switches on |", "|---|---|"]
    out += [f"| `{k}` | {v} |" for k, v in KNOWN_EFFECTS.items()]
    out += [
        "",
        "`[crushing]` and `[pd]` are accepted only with the `crushing` effect; E, ν and ρ of the PD",
        "analyses are the scene's `[material]` values.",
        "",
    ]
    out += _tables(SECTIONS())
    out += _part(
        "Crush files (`pdnscd crush [CONFIG]`; default `coupling/data/crush_default.toml`)",
        'Top level: `seed` (int, default `0`), `device` (string, default `"cpu"`), `output_dir` '
        '(string, default `"crush_out"`).',
        CRUSH_SECTIONS(),
    )
    if DEPRECATED_KEYS:
        out += ["Deprecated names, still read with a warning:", ""]
        out += [f"- `[{s}] {old}` → `{new}`" for (s, old), new in sorted(DEPRECATED_KEYS.items())]
        out.append("")
    out += _part(
        "Sweep files (`pdnscd batch SWEEP.toml`)",
        "`[sweep]` below; `[parameters]` maps dotted scene keys (or `crushable`) to lists of values; `[set]`\n"
        "sets scene keys for every case (docs/batch.md).",
        SWEEP_SECTIONS(),
    )
    return "\n".join(out).rstrip() + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m coupling.cli.docgen", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if the committed file is out of date")
    p.add_argument("--out", type=Path, default=DOC_PATH)
    args = p.parse_args(argv)
    text = generate()
    if args.check:
        current = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
        if current != text:
            print(f"{args.out} is out of date: run python -m coupling.cli.docgen", file=sys.stderr)
            return 1
        return 0
    args.out.write_text(text, encoding="utf-8")
    print(args.out)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
