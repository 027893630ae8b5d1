"""Sweeps of cases under MPI: expansion, dynamic scheduling, a crash-safe manifest.

A sweep TOML names a base scene file, fixed values for some scene keys (``[set]``, applied
to every case, not part of the names) and lists of values for others (``[parameters]``); every
combination (``mode = "product"``) or every position (``mode = "zip"``) becomes one *case*
with a stable name built from its values (``b0.25_s3-1.5MPa_NC_seed1``). Cases run one per
rank: rank 0 hands them out (a dispatcher thread beside its own worker), a rank that
finishes takes the next. Each case writes its own directory ``<out>/cases/<name>/``; the
sweep manifest ``<out>/manifest.json`` (written atomically by rank 0 after every change)
records each case's state: ``pending``, ``running`` (rank, start), ``done`` (summary) or
``failed`` (traceback). Re-running the same command (or ``--resume``) skips done cases and
continues the others from their last checkpoint. The same code runs with K = 1 and without
``mpirun`` (no threads, no messages).

A case with ``[sweep] ranks_per_case > 1`` runs on a rank group whose leader runs the case
and whose other ranks serve its PD work (:class:`coupling.parallel.WorkPool`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import hashlib
import importlib
import json
import os
import re
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from coupling.io.atomic import atomic_write_text
from coupling.io.jsonio import json_safe
from coupling.parallel import WorkPool, barrier_polling, mpi, recv_polling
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
    "run_sweep",
    "sweep_lock",
    "rank_device",
    "local_device",
    "mps_pipe_directory",
    "mps_running",
    "mps_warning",
    "start_mps",
    "stop_mps",
    "json_safe",
]

#: short parameter names of a sweep → dotted scene keys. Any dotted key of the scene may be
#: used directly as well. ``crushable`` (true/false) is special: it adds or removes the
#: ``"crushing"`` effect (false also drops ``concave_fragments`` and the [crushing]/[pd] tables).
ALIASES: dict[str, str] = {
    "b": "triaxial.b",
    "sigma3": "triaxial.sigma3",
    "seed": "seed",
}
CRUSH_EFFECTS = ("crushing", "concave_fragments")

#: parameter → short tag used in case names
_TAGS: dict[str, str] = {"b": "b", "seed": "seed"}

MANIFEST_NAME = "manifest.json"
STATES = ("pending", "running", "done", "failed", "stopped")

#: no case starts in the last share of a --wall-limit (specimen preparation is never cut)
WALL_LIMIT_START_SHARE = 0.9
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


def expand_cases(base: dict, parameters: dict[str, list], *, mode: str = "product", source: str = "sweep") -> list[Case]:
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
            f"unknown table(s) {', '.join(unknown)} in {path}; a sweep file has [sweep], [set] and [parameters]")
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


# --------------------------------------------------------------------------- runners
def run_scene_case(scene: dict, *, out_dir: Path, resume: bool, progress: bool, device: str, source: str,
                   wall_limit_s: float | None = None) -> dict:
    """Default runner: build :class:`coupling.sim.scene.Scene` and call :func:`coupling.jobs.run.run_scene`."""
    from coupling.io.config_io import from_dict
    from coupling.jobs.run import run_scene
    from coupling.sim.scene import Scene

    sc = from_dict(Scene, scene, source=source)
    # the manifest owns the case directories: a case that has not run yet replaces whatever is there
    return run_scene(sc, out_dir=out_dir, resume=resume, progress=progress, device=device, overwrite=not resume,
                     wall_limit_s=wall_limit_s)


def _resolve(spec: str) -> Callable:
    modname, _, attr = spec.partition(":")
    try:
        mod = importlib.import_module(modname)
        return getattr(mod, attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"sweep.runner = {spec!r} cannot be imported: {exc}") from None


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
                raise ConfigError(f"--out {Path(out_dir)} holds the manifest of another sweep ({data.get('sweep')!r}, "
                                  f"{data.get('sweep_file')}), not of {sweep.config.name!r}; choose another --out")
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
            data["order"] = [c.name for c in sweep.cases] + [n for n in data.get("order", []) if n not in {c.name for c in sweep.cases}]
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


# --------------------------------------------------------------------------- devices
_LOCAL_DEVICE = "cpu"


def rank_device(requested: str = "auto", *, local_rank: int = 0) -> str:
    """The Warp device of one rank: ``cpu``, ``cuda:<local_rank mod device count>``, or as given.

    ``requested`` is ``auto`` (CUDA if present, else CPU), ``cpu``, ``cuda`` or ``cuda:N``.
    """
    if requested == "cpu" or requested.startswith("cuda:"):
        from coupling.jobs.run import check_device

        return check_device("--device", requested)  # a one-line error listing the devices there are
    if requested not in ("auto", "cuda"):
        raise ConfigError(f"--device = {requested!r} must be one of auto, cpu, cuda, cuda:N")
    import warp as wp

    wp.config.quiet = True
    wp.init()
    n = wp.get_cuda_device_count()
    if n == 0:
        if requested == "cuda":
            raise ConfigError("--device cuda: no CUDA device on this host (use --device cpu or auto)")
        return "cpu"
    return f"cuda:{local_rank % n}"


def local_device() -> str:
    """The device :func:`run_sweep` chose for this rank (``cpu`` outside a sweep)."""
    return _LOCAL_DEVICE


# --------------------------------------------------------------------------- CUDA MPS
#: default pipe directory of the CUDA MPS control daemon (``nvidia-cuda-mps-control -d``)
MPS_DEFAULT_PIPE_DIRECTORY = "/tmp/nvidia-mps"
MPS_CONTROL = "nvidia-cuda-mps-control"


def mps_pipe_directory(env=None) -> Path:
    """The MPS pipe directory the CUDA processes of this job would connect through:
    ``CUDA_MPS_PIPE_DIRECTORY``, else /tmp/nvidia-mps."""
    env = os.environ if env is None else env
    return Path(env.get("CUDA_MPS_PIPE_DIRECTORY") or MPS_DEFAULT_PIPE_DIRECTORY)


def mps_running(env=None) -> bool:
    """Whether a CUDA MPS control daemon serves this job: its ``control`` pipe exists in
    :func:`mps_pipe_directory` (the daemon creates it on start and removes it on quit)."""
    return (mps_pipe_directory(env) / "control").exists()


def mps_warning(devices: Sequence[str], mine: str, *, running: bool) -> str | None:
    """A one-line warning when ``mine`` is a CUDA device that several ranks of this host share
    (``devices``: the device of every rank on the host) and MPS is not ``running``; else None.

    Without MPS the kernels of the processes on one GPU time-slice: at 1,000 grains (H100)
    two processes took 37.4 and 53.5 ms a step against 25.6 ms alone, three under MPS
    26.6–29.1 ms (docs/benchmarks.md)."""
    if not str(mine).startswith("cuda") or running:
        return None
    k = sum(1 for d in devices if d == mine)
    if k < 2:
        return None
    return (f"warning: {k} ranks share {mine} without CUDA MPS (no control pipe in {mps_pipe_directory()}): "
            f"their kernels time-slice; start it with 'nvidia-cuda-mps-control -d' or run pdnscd batch --mps")


def start_mps(env=None, *, wait_s: float = 10.0) -> bool:
    """Start the CUDA MPS control daemon (``nvidia-cuda-mps-control -d``) unless one runs;
    returns True when this call started it. Waits up to ``wait_s`` s for its control pipe.
    Raises ConfigError (one line) when the program is missing or the daemon does not come up."""
    import shutil
    import subprocess

    env = dict(os.environ if env is None else env)
    if mps_running(env):
        return False
    exe = shutil.which(MPS_CONTROL, path=env.get("PATH"))
    if exe is None:
        raise ConfigError(f"--mps: {MPS_CONTROL} is not on PATH (install the NVIDIA driver utilities or drop --mps)")
    mps_pipe_directory(env).mkdir(parents=True, exist_ok=True)
    res = subprocess.run([exe, "-d"], env=env, capture_output=True, text=True, timeout=60)
    if res.returncode != 0:
        msg = (res.stderr or res.stdout).strip().splitlines()
        raise ConfigError(f"--mps: '{MPS_CONTROL} -d' exited {res.returncode}" + (f": {msg[-1]}" if msg else ""))
    t0 = time.monotonic()
    while not mps_running(env):
        if time.monotonic() - t0 > wait_s:
            raise ConfigError(f"--mps: no MPS control pipe in {mps_pipe_directory(env)} {wait_s:g} s after "
                              f"'{MPS_CONTROL} -d'")
        time.sleep(0.05)
    return True


def stop_mps(env=None) -> None:
    """Quit the MPS control daemon (``echo quit | nvidia-cuda-mps-control``), if one runs."""
    import shutil
    import subprocess

    env = dict(os.environ if env is None else env)
    exe = shutil.which(MPS_CONTROL, path=env.get("PATH"))
    if exe is None or not mps_running(env):
        return
    subprocess.run([exe], input="quit\n", env=env, capture_output=True, text=True, timeout=60)


# --------------------------------------------------------------------------- running cases
_TAG_REQ = 11
_TAG_ASSIGN = 12


def _batch_logger():
    """The ``pdnscd.batch`` logger: to the process's original stderr (the job's log), never to a
    case's redirected stderr (its run.log), whichever thread logs."""
    import logging

    log = logging.getLogger("pdnscd.batch")
    if not log.handlers:
        h = logging.StreamHandler(sys.__stderr__)
        h.setFormatter(logging.Formatter("%(asctime)s pdnscd.batch: %(message)s", datefmt="%H:%M:%S"))
        log.addHandler(h)
        log.propagate = False
    if logging.getLogger("pdnscd").level == logging.NOTSET:  # no --log-level (library use): info
        log.setLevel(logging.INFO)
    else:
        log.setLevel(logging.NOTSET)  # the pdnscd logger's level (pdnscd --log-level)
    return log


def _log(msg: str) -> None:
    _batch_logger().info(msg)


def _execute(runner: Callable, sweep: Sweep, name: str, out_dir: Path, resume: bool, device: str, progress: bool,
             log_to_file: bool, deadline: float | None = None):
    """Run one case; returns ``("done", summary, elapsed)``, ``("stopped", summary, elapsed)`` (its
    wall limit, ``deadline`` on :func:`time.monotonic`, stopped it) or ``("failed", traceback, elapsed)``."""
    case = sweep.case(name)
    case_dir = out_dir / "cases" / name
    case_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(case_dir / "scene.json", json.dumps(case.scene, indent=1))
    t0 = time.monotonic()
    source = f"{sweep.base_path} (case {name} of {sweep.source})"
    with contextlib.ExitStack() as stack:
        if log_to_file:
            fh = stack.enter_context(open(case_dir / "run.log", "a", encoding="utf-8"))
            stack.enter_context(contextlib.redirect_stdout(fh))
            stack.enter_context(contextlib.redirect_stderr(fh))
        try:
            kw = {} if deadline is None else {"wall_limit_s": max(deadline - time.monotonic(), 0.0)}
            summary = runner(case.scene, out_dir=case_dir, resume=resume, progress=progress, device=device, source=source,
                             **kw)
        except Exception:  # a failing case must not stop the sweep
            tb = traceback.format_exc()
            if log_to_file:
                print(tb, file=sys.stderr)
            return "failed", tb, time.monotonic() - t0
        summary = json_safe(summary if summary is not None else {})
        if not isinstance(summary, dict):
            summary = {"result": summary}
        if sweep.config.viz:
            try:
                summary["viz"] = [str(p.relative_to(case_dir)) for p in _write_viz(case_dir)]
            except Exception:  # the run itself is done: a viz problem is reported, not fatal
                summary["viz_error"] = traceback.format_exc()
                _log(f"case {name}: ParaView export failed (see the manifest's viz_error)")
        if deadline is not None and summary.get("finished") is False:
            return "stopped", summary, time.monotonic() - t0
        return "done", summary, time.monotonic() - t0


def _write_viz(case_dir: Path) -> list[Path]:
    """ParaView XDMF for every records file of a finished case; returns the XDMF paths."""
    from coupling.io import paraview

    out = []
    for h5 in sorted(case_dir.glob("*.h5")):
        if h5.name.endswith(".viz.h5") or h5.name.startswith("checkpoint"):
            continue
        if paraview.has_snapshots(h5):
            out.append(paraview.export_run(h5))
    return out


def _report(manifest: Manifest, name: str, status: str, payload, elapsed: float, rank: int) -> None:
    if status == "done":
        manifest.mark_done(name, payload, elapsed)
    elif status == "stopped":
        manifest.mark_stopped(name, payload, elapsed)
    else:
        manifest.mark_failed(name, payload, elapsed)
    c = manifest.counts()
    _log(f"case {name} {status} on rank {rank} in {elapsed:.1f} s "
         f"[{c['done']} done, {c['failed']} failed, {c['stopped']} stopped, {c['running']} running, "
         f"{c['pending']} pending]")


def run_sweep(
    sweep: Sweep | str | Path,
    *,
    out_dir: str | Path,
    resume: bool = False,
    device: str = "auto",
    progress: bool = True,
    comm=None,
    mps: bool = False,
    wall_limit_s: float | None = None,
) -> dict:
    """Run every case of ``sweep`` not yet done; returns the manifest dict (on every rank).

    Under ``mpirun -n K`` rank 0 runs a dispatcher thread that hands out cases one at a
    time while its main thread works on cases like every other rank. With one rank no
    thread or message is used. ``resume=True`` requires an existing manifest in ``out_dir``;
    either way done cases are skipped and interrupted or failed ones continue from their
    checkpoint. ``progress`` passes the runner's progress display through: to the terminal
    with one rank, to ``cases/<name>/run.log`` (with the rest of the case's output) with several.
    Ranks of one host that share a CUDA device want CUDA MPS (:func:`mps_warning` warns
    when it is missing); ``mps=True`` starts its control daemon for the job (:func:`start_mps`).
    ``wall_limit_s`` (a job's time limit less a margin): each case runs with the time left
    (the runner gets ``wall_limit_s=``; :func:`coupling.jobs.run.run_scene` stops with a checkpoint),
    a case so stopped is ``stopped`` in the manifest, and no case starts after
    :data:`WALL_LIMIT_START_SHARE` of the limit; re-run with ``resume=True`` to go on.
    """
    if wall_limit_s is not None and not float(wall_limit_s) > 0:
        raise ConfigError(f"--wall-limit = {wall_limit_s!r} must be > 0 s")
    with contextlib.ExitStack() as stack:
        return _run_sweep(sweep, out_dir=out_dir, resume=resume, device=device, progress=progress, comm=comm,
                          stack=stack, mps=mps, wall_limit_s=wall_limit_s)


@contextlib.contextmanager
def sweep_lock(out_dir: Path):
    """Exclusive lock on a sweep directory (``.lock``, fcntl): two jobs never run one sweep at once.

    Held by an open file: a killed job releases it with its process."""
    import fcntl
    import socket

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / ".lock"
    fh = open(path, "a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            raise ConfigError(f"another pdnscd batch is running on {out_dir} ({holder}); wait for it to end "
                              f"or use another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()} since {_now()}\n")
        fh.flush()
        yield path
    finally:
        fh.close()


def _run_sweep(sweep, *, out_dir, resume, device, progress, comm, stack, mps=False, wall_limit_s=None) -> dict:
    global _LOCAL_DEVICE
    t_start = time.monotonic()
    deadline = None if wall_limit_s is None else t_start + float(wall_limit_s)
    start_by = None if wall_limit_s is None else t_start + WALL_LIMIT_START_SHARE * float(wall_limit_s)
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    out_dir = Path(out_dir).resolve()
    MPI = mpi()
    if comm is None and MPI is not None:
        comm = MPI.COMM_WORLD
    size = comm.Get_size() if comm is not None else 1
    rank = comm.Get_rank() if comm is not None else 0

    # rank 0 validates and opens the manifest; errors reach every rank
    err = None
    if rank == 0:
        try:
            if out_dir.exists() and not out_dir.is_dir():
                raise ConfigError(f"--out {out_dir} is an existing file, not a directory")
            if resume and not (out_dir / MANIFEST_NAME).is_file():
                raise ConfigError(f"--resume: no sweep manifest {out_dir / MANIFEST_NAME} to resume")
            validate_cases(sweep)
            rank_device(device, local_rank=0)  # a bad --device is refused before anything is written
            runner = _resolve(sweep.config.runner)
            stack.enter_context(sweep_lock(out_dir))
            manifest = Manifest.open(out_dir, sweep)
        except Exception as exc:  # noqa: BLE001 - re-raised on all ranks
            err = exc
    if size > 1:
        err = comm.bcast(err, root=0)
    if err is not None:
        raise err
    runner = _resolve(sweep.config.runner)

    local_rank, node_size, node = 0, 1, None
    if size > 1 and MPI is not None:
        node = comm.Split_type(MPI.COMM_TYPE_SHARED, key=rank)
        local_rank, node_size = node.Get_rank(), node.Get_size()
    _LOCAL_DEVICE = dev = rank_device(device, local_rank=local_rank)
    devices = node.allgather(dev) if node is not None else [dev]
    _setup_mps(devices, dev, local_rank, node, stack, start=mps)
    if node is not None:
        node.Free()
    # the automatic geometry worker count divides the node's CPUs among its ranks
    # (coupling/breakage/geometry_pool.py: known here, where every rank takes part in the split)
    from coupling.breakage.geometry_pool import set_node_ranks

    stack.callback(set_node_ranks, set_node_ranks(node_size))

    if size == 1:
        todo = manifest.todo([c.name for c in sweep.cases])
        _log(f"sweep {sweep.config.name}: {len(sweep.cases)} cases, {len(todo)} to run, 1 rank")
        for k, name in enumerate(todo):
            if start_by is not None and time.monotonic() >= start_by:
                _log(f"wall limit: {len(todo) - k} case(s) not started; re-run with --resume")
                break
            resumed = manifest.mark_running(name, 0)
            _log(f"case {name} {'resumes' if resumed else 'starts'} on rank 0 ({dev})")
            status, payload, elapsed = _execute(runner, sweep, name, out_dir, resumed, dev, progress, False,
                                                deadline=deadline)
            _report(manifest, name, status, payload, elapsed, 0)
        return manifest.data

    bcomm = comm.Dup()
    G = int(sweep.config.ranks_per_case)
    group = bcomm.Split(color=rank // G, key=rank)
    leader = group.Get_rank() == 0
    n_groups = (size + G - 1) // G
    thread = None
    if rank == 0:
        todo = manifest.todo([c.name for c in sweep.cases])
        _log(f"sweep {sweep.config.name}: {len(sweep.cases)} cases, {len(todo)} to run, {size} ranks"
             + (f" in {n_groups} groups of up to {G}" if G > 1 else ""))
        thread = threading.Thread(target=_dispatch, args=(bcomm, manifest, todo, n_groups, start_by),
                                  name="pdnscd-dispatch",
                                  daemon=True)
        thread.start()
    if not leader:
        WorkPool(group).serve()  # PD work of the cases this group's leader runs
    else:
        with contextlib.ExitStack() as stack:
            if group.Get_size() > 1:
                stack.enter_context(WorkPool(group))
            result = None
            while True:
                bcomm.send(("ready", rank, result), dest=0, tag=_TAG_REQ)
                msg = recv_polling(bcomm, source=0, tag=_TAG_ASSIGN)
                if msg[0] == "stop":
                    break
                _, name, resumed = msg
                status, payload, elapsed = _execute(runner, sweep, name, out_dir, resumed, dev, progress, True,
                                                    deadline=deadline)
                result = (name, status, payload, elapsed)
    if thread is not None:
        thread.join()
    barrier_polling(bcomm)  # ranks done early wait here without spinning
    data = bcomm.bcast(manifest.data if rank == 0 else None, root=0)
    group.Free()
    bcomm.Free()
    return data


def _setup_mps(devices: list, dev: str, local_rank: int, node, stack, *, start: bool) -> None:
    """CUDA MPS for the ranks of one host (``devices``: each local rank's device). ``start``
    (``--mps``): the host's first rank on a CUDA device starts the control daemon unless one
    runs (and quits it when the job ends, :func:`stop_mps`); the others wait for it. Then the
    first rank of each CUDA device shared by several ranks warns when no daemon serves it."""
    first_cuda = next((i for i, d in enumerate(devices) if str(d).startswith("cuda")), None)
    if start and first_cuda is None:
        if local_rank == 0:
            _log("--mps: no rank of this host uses a CUDA device, MPS not started")
    elif start:
        err = None
        if local_rank == first_cuda:
            try:
                if start_mps():
                    _log(f"CUDA MPS control daemon started (pipe directory {mps_pipe_directory()})")
                    stack.callback(stop_mps)
            except Exception as exc:  # noqa: BLE001 - re-raised on all ranks of the host
                err = exc
        if node is not None:
            err = node.bcast(err, root=first_cuda)
        if err is not None:
            raise err
    if devices.index(dev) == local_rank:
        msg = mps_warning(devices, dev, running=mps_running())
        if msg is not None:
            _log(msg)


def _dispatch(bcomm, manifest: Manifest, todo: list[str], size: int, start_by: float | None = None) -> None:
    """Rank 0's dispatcher: answer each ``ready`` with the next case, record results, stop all
    ``size`` workers (the group leaders). If it fails (manifest not writable ...), the job is
    aborted: the manifest keeps its last good state for a later re-run, no rank waits forever."""
    try:
        _dispatch_loop(bcomm, manifest, todo, size, start_by)
    except BaseException:  # noqa: BLE001 - nothing may leave the ranks waiting
        _log("dispatcher failed, aborting the job:\n" + traceback.format_exc())
        bcomm.Abort(3)


def _dispatch_loop(bcomm, manifest: Manifest, todo: list[str], size: int, start_by: float | None = None) -> None:
    any_source = mpi().ANY_SOURCE
    queue = list(todo)
    said = False
    active = size
    while active:
        _, src, result = recv_polling(bcomm, source=any_source, tag=_TAG_REQ)
        if result is not None:
            name, status, payload, elapsed = result
            _report(manifest, name, status, payload, elapsed, src)
        if queue and start_by is not None and time.monotonic() >= start_by:
            if not said:
                _log(f"wall limit: {len(queue)} case(s) not started; re-run with --resume")
                said = True
            queue = []
        if queue:
            name = queue.pop(0)
            resumed = manifest.mark_running(name, src)
            _log(f"case {name} {'resumes' if resumed else 'starts'} on rank {src}")
            bcomm.send(("run", name, resumed), dest=src, tag=_TAG_ASSIGN)
        else:
            bcomm.send(("stop",), dest=src, tag=_TAG_ASSIGN)
            active -= 1
