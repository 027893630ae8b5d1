"""Sweeps of cases: the sweep file, its cases and the crash-safe manifest.

A sweep TOML names a base scene file, fixed values for some scene keys (``[set]``, applied
to every case, not part of the names) and lists of values for others (``[parameters]``); every
combination (``mode = "product"``) or every position (``mode = "zip"``) becomes one *case*
with a stable name built from its values (``b0.25_s3-1.5MPa_NC_seed1``). The sweep manifest
``<out>/manifest.json`` (:class:`Manifest`, written atomically after every change) records
each case's state: ``pending``, ``running`` (rank, start), ``done`` (summary) or ``failed``
(traceback). :mod:`coupling.jobs.batch` runs the cases.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

from coupling.io.atomic import atomic_write_text
from coupling.io.jsonio import json_safe
from geometry.checks import ConfigError, check_choice, check_range

__all__ = [
    "ALIASES",
    "Case",
    "SweepConfig",
    "Sweep",
    "load_sweep",
    "expand_cases",
    "case_name",
    "set_dotted",
    "get_dotted",
    "Manifest",
]

#: short parameter names of a sweep → dotted scene keys. Any dotted key of the scene may be
#: used directly as well. ``crushable`` (true/false) is special: it adds or removes the
#: ``"crushing"`` effect (false also drops ``concave_fragments`` and the [crushing]/[pd] tables).
ALIASES: dict[str, str] = {"b": "triaxial.b", "sigma3": "triaxial.sigma3", "seed": "seed"}
CRUSH_EFFECTS = ("crushing", "concave_fragments")

#: parameter → short tag used in case names
_TAGS: dict[str, str] = {"b": "b", "seed": "seed"}

MANIFEST_NAME = "manifest.json"
STATES = ("pending", "running", "done", "failed", "stopped")

DEFAULT_RUNNER = "coupling.jobs.batch:run_scene_case"


# --------------------------------------------------------------------------- helpers
def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def get_dotted(data: dict, key: str, default: Any = KeyError) -> Any:
    """``data["a"]["b"]`` for ``key = "a.b"``."""
    cur: Any = data
    for part in key.split("."):
        if not isinstance(cur, dict) or part not in cur:
            if default is KeyError:
                raise KeyError(key)
            return default
        cur = cur[part]
    return cur


def set_dotted(data: dict, key: str, value: Any) -> None:
    """Set ``data["a"]["b"] = value`` for ``key = "a.b"``, creating sub-tables."""
    parts = key.split(".")
    cur = data
    for part in parts[:-1]:
        nxt = cur.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"sweep parameter {key}: {part} is a value in the base scene, not a table")
        cur = nxt
    cur[parts[-1]] = value


def _format_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        s = format(value, "g").replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")
        return s
    s = str(value)
    return re.sub(r"[^A-Za-z0-9.\-]+", "-", s).strip("-") or "x"


def case_name(params: Sequence[tuple[str, Any]]) -> str:
    """Stable, filesystem-safe case name from ``(parameter, value)`` pairs in sweep order.

    ``crushable`` gives ``CR``/``NC``; ``b`` and ``seed`` are followed by their value,
    ``sigma3`` gives ``s3-<MPa>MPa``; other keys their last dotted component, ``-`` and the value.
    """
    parts = []
    for key, value in params:
        if key == "crushable":
            parts.append("CR" if value else "NC")
        elif key == "sigma3" and isinstance(value, (int, float)) and not isinstance(value, bool):
            parts.append(f"s3-{_format_value(float(value) / 1.0e6)}MPa")
        elif key in _TAGS:
            parts.append(f"{_TAGS[key]}{_format_value(value)}")
        else:
            tag = re.sub(r"[^A-Za-z0-9]+", "", key.split(".")[-1]) or "p"
            parts.append(f"{tag}-{_format_value(value)}")
    return "_".join(parts) or "case"


def _hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(json_safe(obj), sort_keys=True).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------- sweep file
@dataclass(kw_only=True)
class SweepConfig:
    """The ``[sweep]`` table of a sweep file.

    ``base`` is the scene TOML (relative to the sweep file); ``mode`` ``product`` (every
    combination) or ``zip`` (lists of equal length, one case per position); ``runner``
    ``"module:function"`` called per case as ``runner(scene_dict, *, out_dir, resume,
    progress, device, source)``; ``viz`` writes the ParaView XDMF of each finished case.
    """

    base: str
    name: str = "sweep"
    mode: str = "product"
    runner: str = DEFAULT_RUNNER
    viz: bool = True
    ranks_per_case: int = 1

    def __post_init__(self):
        check_range("sweep.ranks_per_case", self.ranks_per_case, low=1, high=100_000, integer=True)
        if not isinstance(self.base, str) or not self.base:
            raise ConfigError("sweep.base must name the base scene TOML file")
        check_choice("sweep.mode", self.mode, ("product", "zip"))
        if not isinstance(self.runner, str) or ":" not in self.runner:
            raise ConfigError(f"sweep.runner = {self.runner!r} must be 'module:function'")
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9._\-]+", self.name):
            raise ConfigError(f"sweep.name = {self.name!r} must use only letters, digits, '.', '_', '-'")
        if not isinstance(self.viz, bool):
            raise ConfigError(f"sweep.viz = {self.viz!r} must be true or false")


@dataclass(kw_only=True)
class Case:
    """One case: its stable ``name``, the ``overrides`` (dotted key → value) and the full scene dict."""

    name: str
    index: int
    params: list[tuple[str, Any]]
    overrides: dict[str, Any]
    scene: dict = field(repr=False)

    @property
    def scene_hash(self) -> str:
        return _hash(self.scene)


@dataclass(kw_only=True)
class Sweep:
    """A loaded sweep: config, source file, base scene file and its expanded cases."""

    config: SweepConfig
    source: Path
    base_path: Path
    cases: list[Case]

    def case(self, name: str) -> Case:
        for c in self.cases:
            if c.name == name:
                return c
        raise KeyError(name)


def expand_cases(
    base: dict, parameters: dict[str, list], *, mode: str = "product", source: str = "sweep"
) -> list[Case]:
    """Expand ``parameters`` (name or dotted key → list of values) over the ``base`` scene dict."""
    import itertools

    if not isinstance(parameters, dict) or not parameters:
        raise ConfigError(f"[parameters] in {source} must list at least one parameter, e.g. b = [0.0, 0.5]")
    keys = list(parameters)
    lists = []
    for k in keys:
        vals = parameters[k]
        if not isinstance(vals, list) or not vals:
            raise ConfigError(f"parameters.{k} in {source} must be a non-empty list, got {vals!r}")
        lists.append(vals)
    if mode == "zip":
        n = len(lists[0])
        for k, v in zip(keys, lists):
            if len(v) != n:
                raise ConfigError(
                    f"parameters.{k} in {source} has {len(v)} values; mode = 'zip' needs all lists of length {n}"
                )
        combos = list(zip(*lists))
    else:
        combos = list(itertools.product(*lists))
    cases: list[Case] = []
    seen: dict[str, int] = {}
    for i, combo in enumerate(combos):
        params = list(zip(keys, combo))
        scene = json.loads(json.dumps(base))  # deep copy of plain TOML data
        overrides = {}
        for k, v in params:
            if k == "crushable":
                _set_crushable(scene, v, source)
                overrides["crushable"] = v
                continue
            dotted = ALIASES.get(k, k)
            set_dotted(scene, dotted, v)
            overrides[dotted] = v
        name = case_name(params)
        if name in seen:
            raise ConfigError(
                f"cases {seen[name]} and {i} of {source} get the same name {name!r}: repeated parameter values?"
            )
        seen[name] = i
        cases.append(Case(name=name, index=i, params=params, overrides=overrides, scene=scene))
    return cases


def _default_effects() -> list:
    try:
        from coupling.sim.scene import Scene
    except ImportError:  # pragma: no cover - scene module always present in a full install
        return ["friction", "servo_walls"]
    f = {f.name: f for f in dataclasses.fields(Scene)}["effects"]
    return list(f.default_factory()) if f.default_factory is not dataclasses.MISSING else list(f.default)


def _set_crushable(scene: dict, value: Any, source: str) -> None:
    """Switch the ``crushing`` effect of a scene dict on or off."""
    if not isinstance(value, bool):
        raise ConfigError(f"parameters.crushable in {source} must list true/false, got {value!r}")
    effects = list(scene.get("effects", _default_effects()))
    if value:
        if "crushing" not in effects:
            effects.append("crushing")
    else:
        effects = [e for e in effects if e not in CRUSH_EFFECTS]
        scene.pop("crushing", None)
        scene.pop("pd", None)
    scene["effects"] = effects


#: scene keys holding file names: relative ones are taken relative to the base scene file
PATH_KEYS = ("specimen.file",)


def _resolve_paths(scene: dict, root: Path) -> None:
    for key in PATH_KEYS:
        value = get_dotted(scene, key, None)
        if isinstance(value, str) and value and not Path(value).is_absolute():
            set_dotted(scene, key, str((root / value).resolve()))


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep TOML (``[sweep]`` + ``[parameters]``) and expand its cases."""
    from coupling.io.config_io import from_dict, load_toml

    path = Path(path)
    data = load_toml(path)
    unknown = sorted(set(data) - {"sweep", "parameters", "set"})
    if unknown:
        raise ConfigError(
            f"unknown table(s) {', '.join(unknown)} in {path}; a sweep file has [sweep], [set] and [parameters]"
        )
    if "sweep" not in data:
        raise ConfigError(f"{path} has no [sweep] table (needs at least sweep.base = 'scene.toml')")
    cfg = from_dict(SweepConfig, data["sweep"], source=str(path), prefix="sweep.")
    base_path = (path.parent / cfg.base).resolve()
    if not base_path.is_file():
        raise ConfigError(f"sweep.base in {path}: base scene file {base_path} does not exist")
    base = load_toml(base_path)
    fixed = data.get("set", {})
    if not isinstance(fixed, dict):
        raise ConfigError(f"[set] in {path} must be a table of dotted scene keys = values")
    for key, value in fixed.items():
        if key == "crushable":
            _set_crushable(base, value, str(path))
        else:
            set_dotted(base, ALIASES.get(key, key), value)
    _resolve_paths(base, base_path.parent)
    cases = expand_cases(base, data.get("parameters", {}), mode=cfg.mode, source=str(path))
    if "name" not in fixed and "name" not in data.get("parameters", {}):
        for case in cases:  # figures and logs tell the cases apart by scene name
            case.scene["name"] = f"{cfg.name}_{case.name}"
    return Sweep(config=cfg, source=path.resolve(), base_path=base_path, cases=cases)


def validate_cases(sweep: Sweep) -> None:
    """Build every case's scene dataclass (if the scene module exists) so bad values fail up front."""
    if sweep.config.runner != DEFAULT_RUNNER:
        return
    from coupling.io.config_io import from_dict
    from coupling.sim.scene import Scene

    for case in sweep.cases:
        try:
            from_dict(Scene, case.scene, source=f"{sweep.base_path} (case {case.name} of {sweep.source})")
        except ConfigError as exc:
            raise ConfigError(f"case {case.name}: {exc}") from None


# --------------------------------------------------------------------------- manifest
class Manifest:
    """The sweep manifest (JSON, atomic writes): per-case state, rank, times, summary, traceback."""

    def __init__(self, path: Path, data: dict):
        self.path = Path(path)
        self.data = data
        self._lock = threading.Lock()

    @classmethod
    def open(cls, out_dir: Path, sweep: Sweep) -> "Manifest":
        """Load ``out_dir/manifest.json`` (checking it matches ``sweep``) or start a new one."""
        path = Path(out_dir) / MANIFEST_NAME
        if path.is_file():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise ConfigError(f"sweep manifest {path} is not valid JSON ({exc}); remove it to start over") from None
            if data.get("sweep") != sweep.config.name:
                raise ConfigError(
                    f"--out {Path(out_dir)} holds the manifest of another sweep ({data.get('sweep')!r}, "
                    f"{data.get('sweep_file')}), not of {sweep.config.name!r}; choose another --out"
                )
            cases = data.setdefault("cases", {})
            for case in sweep.cases:
                entry = cases.get(case.name)
                if entry is None:
                    cases[case.name] = cls._new_entry(case)
                elif entry.get("scene_hash") != case.scene_hash:
                    raise ConfigError(
                        f"case {case.name} in {path} was run with a different scene (changed base scene or "
                        f"sweep file {sweep.source}); use a new --out directory or remove {path}"
                    )
            data["order"] = [c.name for c in sweep.cases] + [
                n for n in data.get("order", []) if n not in {c.name for c in sweep.cases}
            ]
        else:
            data = {
                "sweep": sweep.config.name,
                "sweep_file": str(sweep.source),
                "base_scene": str(sweep.base_path),
                "created": _now(),
                "order": [c.name for c in sweep.cases],
                "cases": {c.name: cls._new_entry(c) for c in sweep.cases},
            }
        m = cls(path, data)
        m.write()
        return m

    @staticmethod
    def _new_entry(case: Case) -> dict:
        return {
            "state": "pending",
            "index": case.index,
            "overrides": json_safe(case.overrides),
            "scene_hash": case.scene_hash,
            "dir": f"cases/{case.name}",
            "rank": None,
            "start": None,
            "end": None,
            "elapsed_s": None,
            "attempts": 0,
            "summary": None,
            "traceback": None,
        }

    @staticmethod
    def read(path: str | Path) -> dict:
        """The manifest of a sweep directory (or file) as a dict."""
        path = Path(path)
        if path.is_dir():
            path = path / MANIFEST_NAME
        return json.loads(path.read_text(encoding="utf-8"))

    def write(self) -> None:
        with self._lock:
            self.data["updated"] = _now()
            atomic_write_text(self.path, json.dumps(self.data, indent=1, sort_keys=False))

    def entry(self, name: str) -> dict:
        return self.data["cases"][name]

    def todo(self, names: Iterable[str]) -> list[str]:
        """Cases to run, in sweep order: everything not ``done``."""
        return [n for n in names if self.entry(n)["state"] != "done"]

    def mark_running(self, name: str, rank: int) -> bool:
        """Mark running; returns whether a previous attempt exists (so the case resumes)."""
        e = self.entry(name)
        resumed = e["attempts"] > 0
        e.update(state="running", rank=rank, start=_now(), end=None, elapsed_s=None, traceback=None)
        e["attempts"] += 1
        self.write()
        return resumed

    def mark_done(self, name: str, summary: dict, elapsed: float) -> None:
        e = self.entry(name)
        e.update(state="done", end=_now(), elapsed_s=round(elapsed, 3), summary=json_safe(summary), traceback=None)
        self.write()

    def mark_stopped(self, name: str, summary: dict, elapsed: float) -> None:
        """A case its wall limit stopped (checkpoint written): run again with ``--resume``."""
        e = self.entry(name)
        e.update(state="stopped", end=_now(), elapsed_s=round(elapsed, 3), summary=json_safe(summary), traceback=None)
        self.write()

    def mark_failed(self, name: str, tb: str, elapsed: float) -> None:
        e = self.entry(name)
        e.update(state="failed", end=_now(), elapsed_s=round(elapsed, 3), traceback=tb)
        self.write()

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in STATES}
        for e in self.data["cases"].values():
            out[e["state"]] += 1
        return out
