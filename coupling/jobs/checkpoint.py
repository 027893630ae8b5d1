"""Atomic checkpoints of a run's full state, and restart.

A checkpoint is one HDF5 file holding a nested dict of the run's state (str keys, or all-int
keys such as ``{body_id: G_c}``): numpy arrays (exact dtype and shape; Warp arrays are
stored through ``.numpy()``), scalars, strings, lists, ``None`` and
:class:`numpy.random.Generator` objects (bit-generator state, restored
as a Generator that continues the same stream). It is written to a temporary file in the
same directory, fsync'ed and renamed over the previous one with :func:`os.replace`, so a
kill at any instant leaves the last good checkpoint.

:class:`Checkpointer` decides when one is due (every ``every_strain`` of axial strain and/or
``every_seconds`` of wall time) and keeps the *record position*: the lengths of the
growable datasets and the member lists of the groups of the run's records HDF5 at save
time (:func:`coupling.io.records.record_position`). On restore, :func:`rewind_records` cuts the records file back to that position, so an
event recorded after the checkpoint (and before the kill) is recorded exactly once, by the
resumed run. The run must flush its records file before saving a checkpoint.

Hook in a run loop (``state`` is whatever dict the loop can rebuild itself from)::

    ck = Checkpointer(out_dir / "checkpoint.h5", every_strain=cfg.every_strain,
                      every_seconds=cfg.every_seconds)
    state = ck.load(records=records_h5) if resume else None   # rewinds records_h5
    if state is None: ...fresh start...
    else: ...rebuild bodies/velocities/warm start/servo/rng/step from state...
    while not finished:
        ...one step...
        if ck.due(strain=eps1):
            records_h5.flush()
            ck.save(current_state(), strain=eps1, step=step, records=records_h5)
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from coupling.io.atomic import fsync_path
from coupling.io.records import record_position
from coupling.sim.scene import CheckpointConfig, comparable_scene  # CheckpointConfig: re-exported ([checkpoint])
from coupling.sim.simulation import Simulation
from coupling.triaxial.specimen import Specimen
from geometry.checks import check_range

__all__ = [
    "CheckpointConfig",
    "Checkpointer",
    "save_state",
    "load_state",
    "rewind_records",
    "CheckpointError",
    "RunCheckpoint",
    "restore_run",
    "snapshot_run_state",
    "fsync_h5",
]

FORMAT = "pdnscd-checkpoint-1"


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable or was written by another format/run."""


# --------------------------------------------------------------------------- (de)serialisation
def _is_rng(v: Any) -> bool:
    return isinstance(v, np.random.Generator)


def _write(group, key: str, value: Any) -> None:
    import h5py  # noqa: F401

    if isinstance(value, dict):
        sub = group.create_group(key)
        int_keys = bool(value) and all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in value)
        sub.attrs["__kind__"] = "intdict" if int_keys else "dict"
        for k, v in value.items():
            if int_keys:
                k = str(int(k))
            elif not isinstance(k, str) or "/" in k or k in ("", ".", ".."):
                raise TypeError(f"checkpoint key {k!r} under {group.name} must be a str without '/' (or all keys int)")
            _write(sub, k, v)
        return
    if _is_rng(value):
        st = value.bit_generator.state
        ds = group.create_dataset(key, data=np.bytes_(json.dumps(_json_rng(st))))
        ds.attrs["__kind__"] = "rng"
        return
    if hasattr(value, "numpy") and hasattr(value, "device") and not isinstance(value, np.ndarray):
        value = value.numpy()  # warp array
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise TypeError(f"checkpoint value {group.name}/{key} is an object array")
        chunked = value.ndim > 0 and value.size > 0
        ds = group.create_dataset(key, data=value, chunks=True if chunked else None, fletcher32=chunked)
        ds.attrs["__kind__"] = "array"
        return
    if isinstance(value, np.generic):
        ds = group.create_dataset(key, data=value)
        ds.attrs["__kind__"] = "npscalar"
        return
    try:
        text = json.dumps(_plain(value))
    except TypeError as exc:
        raise TypeError(f"checkpoint value {group.name}/{key} of type {type(value).__name__} is not storable") from exc
    ds = group.create_dataset(key, data=np.bytes_(text))
    ds.attrs["__kind__"] = "json"


def _plain(value: Any) -> Any:
    """Numpy scalars inside lists/dicts → Python numbers, so JSON can hold them."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _json_rng(state: dict) -> dict:
    return {
        k: (_json_rng(v) if isinstance(v, dict) else (int(v) if isinstance(v, (np.integer,)) else v))
        for k, v in state.items()
    }


def _read(obj) -> Any:
    import h5py

    kind = obj.attrs.get("__kind__", "dict" if isinstance(obj, h5py.Group) else "array")
    if isinstance(kind, bytes):
        kind = kind.decode()
    if kind == "dict":
        return {k: _read(obj[k]) for k in obj.keys()}
    if kind == "intdict":
        return {int(k): _read(obj[k]) for k in sorted(obj.keys(), key=int)}
    if kind == "array":
        return obj[()]
    if kind == "npscalar":
        return obj[()]
    raw = obj[()]
    text = raw.decode() if isinstance(raw, bytes) else str(raw)
    if kind == "json":
        return json.loads(text)
    if kind == "rng":
        st = json.loads(text)
        bg_cls = getattr(np.random, st["bit_generator"])
        bg = bg_cls()
        bg.state = st
        return np.random.Generator(bg)
    raise CheckpointError(f"unknown checkpoint entry kind {kind!r} at {obj.name}")


def _content_digest(f) -> str:
    """SHA-256 of every dataset of an open checkpoint (path, dtype, shape, bytes; sorted by path):
    stored as the ``sha256`` attribute and checked on load, so a checkpoint edited or damaged
    after it was written (even with valid HDF5 checksums) is not resumed from."""
    import h5py

    names = []
    f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
    h = hashlib.sha256()
    for n in sorted(names):
        v = f[n][()]
        h.update(n.encode() + b"\0")
        if isinstance(v, bytes):
            h.update(v)
        else:
            a = np.ascontiguousarray(np.asarray(v))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def save_state(path: str | Path, state: dict, *, meta: dict | None = None) -> Path:
    """Write ``state`` (nested dict) to ``path`` atomically; ``meta`` (JSON-able) goes to attributes."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["written"] = time.time()
            # a dataset, not an attribute: the record position of a long run exceeds 64 KiB
            f.create_dataset("meta", data=np.bytes_(json.dumps(_plain(meta or {}))))
            if not isinstance(state, dict):
                raise TypeError(f"checkpoint state must be a dict, got {type(state).__name__}")
            _write(f, "state", state)
            f.flush()
            f.attrs["sha256"] = _content_digest(f)
            f.attrs["complete"] = 1
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(path.parent, directory=True)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_state(path: str | Path) -> tuple[dict, dict]:
    """``(state, meta)`` from a checkpoint written by :func:`save_state`."""
    import h5py

    path = Path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != FORMAT or int(f.attrs.get("complete", 0)) != 1:
                raise CheckpointError(f"checkpoint {path} is not a complete pdnscd checkpoint ({FORMAT})")
            digest = f.attrs.get("sha256")
            if digest is not None:
                digest = digest.decode() if isinstance(digest, bytes) else str(digest)
                if _content_digest(f) != digest:
                    raise CheckpointError(
                        f"checkpoint {path} does not match its SHA-256 checksum (changed or damaged "
                        "after it was written)"
                    )
            raw = f["meta"][()]
            meta = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
            state = _read(f["state"])
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, CheckpointError):
            raise
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"checkpoint {path} is unreadable ({first})") from None
    return state, meta


# --------------------------------------------------------------------------- records position
def rewind_records(h5, position: dict) -> dict:
    """Cut an open (writable) records file back to ``position``; returns what was removed.

    Objects created after the position are deleted, growable datasets resized to their
    saved length, and numeric group attributes (row counters such as ``events/<t>.rows``)
    set back to their saved values.
    """
    removed: dict[str, Any] = {"objects": [], "rows": {}}
    groups = position.get("groups", {})
    # check first, change nothing unless the whole rewind can be done: records older than the
    # position (a records file copied back, or not written before the checkpoint) stay as they are
    for dpath, n in position.get("lengths", {}).items():
        if dpath in h5 and h5[dpath].shape[0] < n:
            raise CheckpointError(
                f"records dataset {dpath} of {h5.filename} has {h5[dpath].shape[0]} rows, fewer than the {n} of the "
                "checkpoint: the records file is older than the checkpoint"
            )
    # delete members created after the checkpoint, shallowest first
    for gpath in sorted(groups, key=lambda p: p.count("/")):
        if gpath not in h5 and gpath != "/":
            continue
        g = h5[gpath]
        keep = set(groups[gpath])
        for name in list(g.keys()):
            if name not in keep:
                full = gpath.rstrip("/") + "/" + name
                del g[name]
                removed["objects"].append(full)
    for dpath, n in position.get("lengths", {}).items():
        if dpath in h5:
            ds = h5[dpath]
            if ds.shape[0] > n:
                removed["rows"][dpath] = int(ds.shape[0] - n)
                ds.resize(n, axis=0)
            elif ds.shape[0] < n:
                raise CheckpointError(
                    f"records dataset {dpath} has {ds.shape[0]} rows, fewer than the {n} of the checkpoint: "
                    "the records file was not flushed before the checkpoint was saved"
                )
    for gpath, attrs in position.get("group_attrs", {}).items():
        if gpath in h5:
            for k, v in attrs.items():
                h5[gpath].attrs[k] = v
    h5.flush()
    return removed


# --------------------------------------------------------------------------- policy
class Checkpointer:
    """When to checkpoint, and save/load with the records position.

    ``every_strain``: axial strain between checkpoints; ``every_seconds``: wall seconds
    between checkpoints; either 0 turns that trigger off (both 0: only explicit saves).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        every_strain: float = 0.01,
        every_seconds: float = 600.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        check_range("checkpoint.every_strain", every_strain, low=0.0, high=1.0)
        check_range("checkpoint.every_seconds", every_seconds, low=0.0)
        self.path = Path(path)
        self.every_strain = float(every_strain)
        self.every_seconds = float(every_seconds)
        self._clock = clock
        self._last_time = clock()
        self._last_strain: float | None = None
        self.saves = 0

    @classmethod
    def from_config(cls, path: str | Path, cfg: CheckpointConfig | None) -> "Checkpointer":
        cfg = cfg or CheckpointConfig()
        if not cfg.enabled:
            return cls(path, every_strain=0.0, every_seconds=0.0)
        return cls(path, every_strain=cfg.every_strain, every_seconds=cfg.every_seconds)

    @property
    def exists(self) -> bool:
        return self.path.is_file()

    def clear(self) -> None:
        """Remove the checkpoint (a fresh start in a directory that holds an old one)."""
        self.path.unlink(missing_ok=True)

    def due(self, *, strain: float) -> bool:
        """Whether a checkpoint is due at axial strain ``strain`` (first call arms the strain trigger)."""
        if self._last_strain is None:
            self._last_strain = float(strain)
        if self.every_strain > 0 and abs(strain - self._last_strain) >= self.every_strain - 1e-12:
            return True
        if self.every_seconds > 0 and self._clock() - self._last_time >= self.every_seconds:
            return True
        return False

    def save(self, state: dict, *, strain: float, step: int, records=None, meta: dict | None = None) -> Path:
        """Atomically write ``state``; ``records`` (open h5py File, flushed by the caller) sets the record position."""
        m = dict(meta or {})
        m.update(strain=float(strain), step=int(step))
        if records is not None:
            records.flush()
            m["records"] = record_position(records)
        save_state(self.path, {k: v for k, v in state.items() if k != "_meta"}, meta=m)
        self._last_strain = float(strain)
        self._last_time = self._clock()
        self.saves += 1
        return self.path

    def load(self, *, records=None) -> dict | None:
        """The saved state (None when there is no checkpoint); rewinds ``records`` to the saved position.

        The returned dict has the saved state plus ``"_meta"`` (strain, step, records position),
        which :meth:`save` ignores, so the same dict can be saved again.
        """
        if not self.exists:
            return None
        state, meta = load_state(self.path)
        if records is not None and "records" in meta:
            rewind_records(records, meta["records"])
        self._last_strain = float(meta.get("strain", 0.0))
        self._last_time = self._clock()
        state["_meta"] = meta
        return state


# --------------------------------------------------------------------------- the triaxial run
#: solver arrays up to this many elements (statistics, flags of the last solve) are saved
#: besides the snapshot's warm start, and every ``prev_*`` array (last step's per-contact
#: state) the snapshot lacks: whatever of them the next step reads comes back too
SMALL_ARRAY = 64


def _solver_extra(solver, in_snapshot: dict) -> dict:
    import warp as wp

    return {
        k: v.numpy().copy()
        for k, v in vars(solver).items()
        if isinstance(v, wp.array) and k not in in_snapshot and (v.size <= SMALL_ARRAY or k.startswith("prev_"))
    }


def _load_solver_extra(solver, saved: dict) -> None:
    import warp as wp

    for k, v in saved.items():
        arr = getattr(solver, k, None)
        if isinstance(arr, wp.array) and tuple(arr.shape) == tuple(np.shape(v)[: arr.ndim]):
            arr.assign(wp.array(np.asarray(v), dtype=arr.dtype, device=arr.device))


class RunCheckpoint:
    """Checkpoints of a :class:`coupling.jobs.run.TriaxialRun`: the simulation's exact state
    (``Simulation.snapshot()``: bodies, poses, velocities, walls and their masses, PGS warm
    start, clock), the solver's small arrays (statistics of the last solve that the next warm
    start reads) and any ``prev_*`` array the snapshot lacks, the shear protocol's servo
    state, the state of every hook that has ``state()`` / ``load_state(d)`` (run.py's hook
    convention; breakage coupling: RNG, counters) and the records position.

    Saved only at output-interval boundaries (right after the series row of that step), where
    the protocol's wall-stress averager is empty, so a resumed run repeats the uninterrupted
    one step for step; ``ShearLoop.finish`` also saves one right after the last row of a run
    stopped by its deadline. Hook in ``run_scene`` (the loop: ``coupling.jobs.run.ShearLoop``)::

        ckpt = RunCheckpoint(out_dir, scene)
        hooks = [...]                       # built before the restore (their states come back)
        if resume and ckpt.exists:
            records = RecordsWriter(path, mode="a")
            sim, protocol = ckpt.restore(scene, records, hooks, device=device)   # records rewound
        else:
            ckpt.clear()                    # a fresh start never resumes from an old checkpoint
            ...
        ...
        while not protocol.finished():
            ...step, hooks, series row, snapshot...
            ckpt.maybe_save(run, hooks)
    """

    FILE = "checkpoint.h5"

    def __init__(
        self,
        out_dir: str | Path,
        scene,
        *,
        every_strain: float | None = None,
        every_seconds: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        cfg = getattr(scene, "checkpoint", None)
        if isinstance(cfg, dict):
            cfg = CheckpointConfig(**cfg)
        cfg = cfg or CheckpointConfig()
        es = cfg.every_strain if every_strain is None else every_strain
        ew = cfg.every_seconds if every_seconds is None else every_seconds
        if not cfg.enabled:
            es, ew = 0.0, 0.0
        self.enabled = bool(es > 0 or ew > 0)
        self.interval = int(scene.output.interval_steps)
        self.ck = Checkpointer(Path(out_dir) / self.FILE, every_strain=es, every_seconds=ew, clock=clock)

    @property
    def path(self) -> Path:
        return self.ck.path

    @property
    def exists(self) -> bool:
        return self.ck.exists

    def clear(self) -> None:
        """Remove an old checkpoint (call on a fresh, non-resumed start)."""
        self.ck.clear()

    @staticmethod
    def _hook_states(hooks) -> dict:
        """``{index: hook.state()}`` for the hooks that have state (run.py's convention)."""
        return {str(i): h.state() for i, h in enumerate(hooks) if callable(getattr(h, "state", None))}

    def save(self, run, hooks=()) -> Path:
        """Checkpoint ``run`` now (call at an output-interval boundary)."""
        snap = run.sim.snapshot()
        state = {
            "sim": snap,
            "protocol": run.protocol.state(),
            "hooks": self._hook_states(hooks),
            "solver_extra": _solver_extra(run.sim.solver, snap.get("solver", {})),
        }
        fsync_h5(run.records.h5)  # the records first (durable), then the checkpoint (atomic rename)
        return self.ck.save(
            state,
            strain=run.strain,
            step=run.step,
            records=run.records.h5,
            meta={"scene_sha256": scene_hash(run.scene)},
        )

    def maybe_save(self, run, hooks=()) -> bool:
        """Save when due (strain or wall time) and ``run.step`` is an output-interval boundary."""
        if not self.enabled or run.step % self.interval != 0:
            return False
        if not self.ck.due(strain=run.strain):
            return False
        self.save(run, hooks)
        return True

    def restore(self, scene, records, hooks=(), *, device=None):
        """``(sim, protocol)`` rebuilt from the checkpoint, records rewound to it; None without one.
        A damaged checkpoint raises :class:`CheckpointError` before the records are touched."""
        if not self.exists:
            return None
        state = self.ck.load()
        meta = state.pop("_meta")
        stored = meta.get("scene_sha256")
        if stored is not None and stored != scene_hash(scene):
            raise CheckpointError(f"checkpoint {self.path} was written by a run of another scene")
        sim, protocol = restore_run(scene, state, records, hooks, device=device, position=meta.get("records"))
        self.meta = meta
        return sim, protocol


def fsync_h5(h5) -> None:
    """Flush an open h5py File and fsync it to disk (so that the records are durable before a
    checkpoint that refers to them is written)."""
    h5.flush()
    try:
        fd = h5.id.get_vfd_handle()
    except Exception:  # pragma: no cover - a driver without a file descriptor
        return
    if isinstance(fd, int) and fd >= 0:
        os.fsync(fd)


def scene_hash(scene) -> str:
    """SHA-256 of the scene's settings that a resume must not change (coupling.sim.scene.RESUME_FREE_KEYS
    left out), as hex."""
    return hashlib.sha256(json.dumps(comparable_scene(scene), sort_keys=True).encode()).hexdigest()


def snapshot_run_state(snap: dict) -> tuple[dict, dict | None]:
    """``(state, records position)`` of a snapshot read by ``coupling.io.records.read_snapshot``,
    in the layout of a checkpoint's state (``sim``, ``protocol``, ``hooks``, ``solver_extra``),
    so that :func:`restore_run` restores both the same way. The position is None for snapshots
    written before snapshots carried one."""
    from coupling.io.records import SNAPSHOT_POSITION

    sim = {k: snap[k] for k in ("bodies", "shapes", "walls", "solver", "clock") if k in snap}
    state = {
        "sim": sim,
        "protocol": json.loads(snap["attrs"]["protocol_json"]),
        "hooks": snap.get("hooks", {}),
        "solver_extra": snap.get("solver_extra", {}),
    }
    raw = snap.get(SNAPSHOT_POSITION)
    position = None
    if raw is not None:
        raw = np.asarray(raw).item() if hasattr(raw, "shape") else raw
        position = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    return state, position


def restore_run(scene, state: dict, records, hooks=(), *, device=None, position: dict | None = None):
    """The one restore path of a run (checkpoint or snapshot): ``(sim, protocol)`` from ``state``
    (``sim`` = ``Simulation.snapshot()``, ``protocol``, ``hooks``, ``solver_extra``), the hooks'
    states loaded, and ``records`` (a RecordsWriter) rewound to ``position`` (a
    :func:`record_position`), checked before anything changes.

    The model is first built from a placeholder specimen of spheres of the bodies' equivalent
    diameters (polyhedral bodies have radius 0), then ``Simulation.restore`` rebuilds the real
    bodies (spheres, convex fragments, compounds) with their masses and inertias from the
    stored body table."""
    from coupling.triaxial.protocol import ShearProtocol

    if position is not None:
        rewind_records(records.h5, position)
    snap = state["sim"]
    bd = snap["bodies"]
    radius = np.asarray(bd["radius"], np.float64)
    d = np.where(radius > 0, 2.0 * radius, np.cbrt(6.0 * np.asarray(bd["volume"], np.float64) / np.pi))
    sp = Specimen(
        positions=np.asarray(bd["position"], np.float64),
        diameters=d,
        wall_position=np.asarray(snap["walls"]["position"], np.float64),
    )
    sim = Simulation.from_specimen(scene, sp, device=device)
    sim.restore(snap)  # exact: bodies, poses, velocities, walls (with their masses), warm start
    _load_solver_extra(sim.solver, state.get("solver_extra", {}))
    protocol = ShearProtocol(scene, sim, state=state["protocol"])
    hs = state.get("hooks", {})
    for i, h in enumerate(hooks):
        if str(i) in hs:
            if not callable(getattr(h, "load_state", None)):
                raise CheckpointError(f"hook {i} ({type(h).__name__}) has saved state but no load_state")
            h.load_state(hs[str(i)])
    return sim, protocol
