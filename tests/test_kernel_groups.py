"""Kernel parameter groups (docs/design.md): every ``@wp.kernel`` of a ``*_kernels.py`` module
lists its parameters under the comments ``# Model:``, ``# Data in:``, ``# Data out:`` (and
``# Scratch:`` for solver scratch arrays), and an array it writes — ``a[i] = ...``,
``a[i] += ...`` or the first argument of a ``wp.atomic_*`` call, in the kernel or in a
``@wp.func`` of these modules it passes the array to, also through a struct parameter's field
(``rows.t1[c] = ...``: a struct counts by its own group) — is not under ``# Model:`` or
``# Data in:``. The check reads the source (``ast`` and the comment lines)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GROUPS = ("Model", "Data in", "Data out", "Scratch")
READ_ONLY = ("Model", "Data in")
ATOMICS = {"atomic_add", "atomic_sub", "atomic_min", "atomic_max", "atomic_cas", "atomic_exch"}
#: a whole-line comment that names a group: capitalised label of one or two words, maybe a
#: parenthesis, then a colon ("# Data out:", "# Data out: (updated in place)", "# Out (...):")
GROUP_COMMENT = re.compile(r"^\s*#\s*([A-Z][a-z]*(?: [a-z]+)?)\s*(?:\([^)]*\))?\s*:")


def _decorated(node, attr: str) -> bool:
    """``@wp.<attr>`` or ``@wp.<attr>(...)`` on a function definition."""
    for d in node.decorator_list:
        target = d.func if isinstance(d, ast.Call) else d
        if isinstance(target, ast.Attribute) and target.attr == attr:
            return True
    return False


def _base_name(node):
    """The parameter a write goes to: the name under subscripts and attributes (``a[i]``,
    ``s.f[i, j]`` → ``a``, ``s``), None for anything else."""
    while isinstance(node, (ast.Subscript, ast.Attribute)):
        node = node.value
    return node.id if isinstance(node, ast.Name) else None


def _params(node) -> list:
    return [p.arg for p in node.args.posonlyargs + node.args.args + node.args.kwonlyargs]


def _called(node):
    f = node.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None


def _written(fn, funcs: dict) -> set:
    """Names the body of ``fn`` writes: stores through a subscript (also augmented), the first
    argument of a ``wp.atomic_*`` call, and the arguments a ``@wp.func`` of ``funcs`` (name →
    indices of the parameters it writes) writes."""
    out = set()

    def store(target):
        if isinstance(target, (ast.Tuple, ast.List)):
            for t in target.elts:
                store(t)
        elif isinstance(target, ast.Subscript):
            out.add(_base_name(target))

    for node in ast.walk(fn):
        if isinstance(node, ast.Assign):
            for t in node.targets:
                store(t)
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)):
            store(node.target)
        elif isinstance(node, ast.Call):
            name = _called(node)
            if name in ATOMICS and node.args:
                out.add(_base_name(node.args[0]))
            elif name in funcs:
                idx, names = funcs[name]
                out.update(_base_name(a) for k, a in enumerate(node.args) if k in idx)
                out.update(_base_name(kw.value) for kw in node.keywords if kw.arg in names)
    out.discard(None)
    return out


def func_writes(trees) -> dict:
    """name → (indices, names) of the parameters each ``@wp.func`` of the parsed sources writes,
    through its own stores and the funcs it calls (to a fixed point; natives count as none)."""
    defs = [n for t in trees for n in ast.walk(t) if isinstance(n, ast.FunctionDef) and _decorated(n, "func")]
    funcs = {}
    changed = True
    while changed:
        changed = False
        for fn in defs:
            params = _params(fn)
            written = _written(fn, funcs)
            idx = {k for k, p in enumerate(params) if p in written}
            old = funcs.get(fn.name, (set(), set()))
            new = (old[0] | idx, old[1] | {params[k] for k in idx})
            if new != old:
                funcs[fn.name] = new
                changed = True
    return funcs


def check_source(source: str, name: str = "<source>", funcs: dict | None = None) -> tuple[list, int]:
    """(violations, number of kernels) of the kernels in ``source``; ``funcs``: the writes of
    the ``@wp.func`` they may call (default: those of ``source``)."""
    lines = source.splitlines()
    tree = ast.parse(source)
    if funcs is None:
        funcs = func_writes([tree])
    problems = []
    count = 0
    for node in ast.walk(tree):
        if not isinstance(node, ast.FunctionDef) or not _decorated(node, "kernel"):
            continue
        count += 1
        params = node.args.posonlyargs + node.args.args + node.args.kwonlyargs
        if not params:
            continue
        # group comments between the def line and the last parameter
        groups = []
        for ln in range(node.lineno, params[-1].lineno):
            m = GROUP_COMMENT.match(lines[ln - 1])
            if m:
                if m.group(1) not in GROUPS:
                    problems.append(
                        f"{name}:{ln}: {node.name}: unknown group comment '# {m.group(1)}:' "
                        f"(allowed: {', '.join(GROUPS)})"
                    )
                groups.append((ln, m.group(1)))
        written = _written(node, funcs)
        for p in params:
            group = None
            for ln, g in groups:
                if ln < p.lineno:
                    group = g
            if group is None:
                problems.append(f"{name}:{p.lineno}: {node.name}: parameter {p.arg} is under no group comment")
            elif group in READ_ONLY and p.arg in written:
                problems.append(f"{name}:{p.lineno}: {node.name}: parameter {p.arg} is written but under '# {group}:'")
    return problems, count


def kernel_files() -> list:
    skip = {".git", ".venv", "build", "node_modules"}
    return sorted(p for p in ROOT.rglob("*_kernels.py") if not skip & set(p.relative_to(ROOT).parts))


def test_every_kernel_groups_its_parameters():
    files = kernel_files()
    names = {p.relative_to(ROOT).as_posix() for p in files}
    assert {"nscd/solver_kernels.py", "nscd/colour_kernels.py", "pd/solver_kernels.py"} <= names
    assert any(p.name == "triaxial_kernels.py" for p in files)  # coupling's, wherever its package puts it
    sources = {p: p.read_text(encoding="utf-8") for p in files}
    funcs = func_writes([ast.parse(src) for src in sources.values()])  # funcs shared across the modules
    assert {"append_contact", "break_slot", "_gs_contact"} <= set(funcs)  # funcs that write, found
    problems = []
    kernels = 0
    for path, src in sources.items():
        found, n = check_source(src, path.relative_to(ROOT).as_posix(), funcs)
        problems += found
        kernels += n
    assert kernels >= 40  # the check saw the kernels (also the ones a factory function defines)
    assert not problems, "\n".join(problems)


BAD = """
import warp as wp

@wp.func
def bump(a: wp.array(dtype=float), i: int):
    a[i] = a[i] + 1.0

@wp.func
def bump_twice(i: int, b: wp.array(dtype=float)):
    bump(b, i)

@wp.kernel
def k(
    n: int,
    # Model:
    table: wp.array(dtype=float),
    rows: Rows,
    # Data in:
    x: wp.array(dtype=float),
    w: wp.array(dtype=float),
    # State out:
    y: wp.array(dtype=float),
    # Data out:
    z: wp.array(dtype=float),
):
    i = wp.tid()
    table[i] = 1.0
    rows.t1[i] = 2.0
    wp.atomic_add(x, 0, 1.0)
    bump_twice(i, b=w)
    y[i] += 1.0
    z[i] = x[i]
"""

GOOD = """
import warp as wp

@wp.kernel(enable_backward=False)
def k(
    # Model:
    n: int,
    table: wp.array(dtype=float),
    # Data in:
    x: wp.array(dtype=float),
    # Data out: (written in place)
    rows: Rows,
    y: wp.array(dtype=float),
    # Scratch:
    z: wp.array(dtype=float),
):
    i = wp.tid()
    rows.t1[i], y[i] = table[i], x[i]
    wp.atomic_max(z, 0, x[i])
"""


def test_the_check_finds_misplaced_parameters():
    problems, n = check_source(BAD)
    assert n == 1
    assert func_writes([ast.parse(BAD)]) == {"bump": ({0}, {"a"}), "bump_twice": ({1}, {"b"})}
    text = "\n".join(problems)
    assert "parameter n is under no group comment" in text
    assert "parameter table is written but under '# Model:'" in text
    assert "parameter rows is written but under '# Model:'" in text  # a struct field write counts for the struct
    assert "parameter x is written but under '# Data in:'" in text  # an atomic's target
    assert "parameter w is written but under '# Data in:'" in text  # through two wp.func calls
    assert "unknown group comment '# State out:'" in text
    assert len(problems) == 6  # y (under '# State out:') and z are fine
    assert check_source(GOOD) == ([], 1)


FLAGS = {"BODY_DYNAMIC", "BODY_KINEMATIC", "BODY_FORCE_CONTROLLED", "SHAPE_SPHERE", "SHAPE_CONVEX", "SHAPE_PLANE"}


def _package_sources(*packages):
    for pkg in packages:
        for path in sorted((ROOT / pkg).glob("*.py")):
            yield path.relative_to(ROOT).as_posix(), path.read_text(encoding="utf-8")


def test_shape_and_body_flags_are_defined_once():
    """The shape types and body kinds are assigned in nscd/constants.py only; nscd and pd
    import them (a literal 0, 1, 2 compared with a shape type would not follow a change)."""
    places = []
    for name, src in _package_sources("nscd", "pd"):
        for node in ast.walk(ast.parse(src)):
            targets = (
                node.targets
                if isinstance(node, ast.Assign)
                else [node.target]
                if isinstance(node, (ast.AnnAssign, ast.AugAssign))
                else []
            )
            for t in targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name) and n.id in FLAGS:
                        places.append(f"{name}:{node.lineno}: {n.id}")
    assert places and all(p.startswith("nscd/constants.py:") for p in places), places


def test_launch_plans_are_cached_in_one_place():
    """nscd and pd key their recorded launch plans through geometry.plans.PlanCache, not an
    id()-keyed dict of their own."""
    own = []
    for name, src in _package_sources("nscd", "pd"):
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "id":
                own.append(f"{name}:{node.lineno}")
    assert not own, own
    assert "PlanCache" in (ROOT / "geometry" / "plans.py").read_text(encoding="utf-8")
