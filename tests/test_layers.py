"""The wings of coupling/ keep their layered order (docs/design.md, "The wings of `coupling/`"):
no file imports a wing above its own, and no files import each other in a circle. Every
import statement counts, the ones inside functions too."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COUPLING = ROOT / "coupling"
#: lowest first; coupling/parallel.py lies under every wing
ORDER = ("io", "sim", "triaxial", "breakage", "post", "jobs", "cli")


def _module(path: Path) -> str:
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    return name.removesuffix(".__init__")


def _imports(path: Path) -> list[tuple[str, int]]:
    """(coupling module, line) of every import of ``path``, ``from coupling.W import m`` as ``coupling.W.m``."""
    modules = {_module(p) for p in COUPLING.rglob("*.py")}
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "coupling"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "coupling":
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                out.append((sub if sub in modules else node.module, node.lineno))
    return out


def _wing(module: str) -> int:
    parts = module.split(".")
    return ORDER.index(parts[1]) if len(parts) > 1 and parts[1] in ORDER else -1


def _graph() -> dict[str, set[str]]:
    return {_module(p): {m for m, _ in _imports(p)} for p in sorted(COUPLING.rglob("*.py"))}


def test_every_coupling_file_is_in_a_wing():
    loose = sorted(p.name for p in COUPLING.glob("*.py") if p.name not in ("__init__.py", "parallel.py"))
    assert loose == []
    assert sorted(p.name for p in COUPLING.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(
        ORDER + ("data",)
    )


def test_no_file_imports_a_wing_above_its_own():
    upward = [
        f"{_module(p)}:{line} imports {m}"
        for p in sorted(COUPLING.rglob("*.py"))
        for m, line in _imports(p)
        if _wing(m) > _wing(_module(p))
    ]
    assert upward == []


def test_no_import_circle():
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(n) :] + [n]))
            if n in graph and n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
