"""The run loop of a scene: the shear loop and :func:`run_scene` (the simulation itself:
:mod:`coupling.sim.simulation`).

:func:`run_scene` runs the triaxial protocol (coupling/triaxial/protocol.py) with hooks: objects with
``every_steps`` (int) and ``__call__(run)`` called after every ``every_steps`` steps of shear
with the :class:`TriaxialRun` (optional ``state() -> dict`` of arrays/scalars, saved with each
snapshot, and ``load_state(dict)``, called on resume); a hook reads ``run.sim`` (bodies, contacts), may call
``run.sim.replace_body(...)``, ``run.pause_platen(K)`` (K relaxation steps without platen
motion) and ``run.records.append_event(...)``. A hook that may run long and cannot be
interrupted declares ``may_run_long = True`` (and ``call_name``, e.g. ``"screening"``): a
run with a wall-clock deadline does not start it when it would not fit (:class:`ShearLoop`).

The shear loop itself is :class:`ShearLoop` (step, hooks, series rows, snapshots,
checkpoints, optional deadline, :class:`ShearObserver` callbacks): ``run_scene`` and
benchmarks/paper_case.py both shear with it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from coupling.io.jsonio import dumps
from coupling.jobs.checkpoint import (
    CheckpointError,
    RunCheckpoint,
    _solver_extra,
    restore_run,
    scene_hash,
    snapshot_run_state,
)
from coupling.sim.scene import changed_scene_keys, scene_to_dict
from coupling.sim.simulation import NWALLS, Simulation, quiet_warp
from coupling.triaxial.specimen import prepare_specimen
from geometry.checks import ConfigError

__all__ = ["TriaxialRun", "ShearLoop", "ShearObserver", "hooks_due", "hooks_due_next", "run_scene"]


def _due_at(hooks, shear_steps: int) -> list:
    return [h for h in hooks if shear_steps % int(h.every_steps) == 0]


def hooks_due(hooks, protocol, shear_steps_before: int) -> list:
    """The hooks to call after this step. Hooks count steps of shear
    (``protocol.shear_steps``): relaxation steps with the platen held (``run.pause_platen``)
    do not advance them, so screening every 600 steps with 600 relaxation steps after each
    breakage analysis (paper) still shears 600 steps between two screenings. (Counting every
    step held the platen for good once each screening broke a grain.)"""
    if protocol.shear_steps == shear_steps_before:
        return []
    return _due_at(hooks, protocol.shear_steps)


def hooks_due_next(hooks, protocol) -> list:
    """The hooks :func:`hooks_due` will give after the next step (asked before it: the
    :class:`ShearLoop` deadline guard)."""
    if not protocol.shears_next_step():
        return []
    return _due_at(hooks, protocol.shear_steps + 1)


class TriaxialRun:
    """What a hook sees: ``sim`` (:class:`Simulation`), ``protocol``
    (coupling.triaxial.protocol.ShearProtocol), ``records`` (:class:`coupling.io.records.RecordsWriter`),
    ``scene``, ``hooks`` (their states go with each snapshot), ``strain`` (ε1), ``step``,
    ``deadline`` (the running :class:`ShearLoop`'s wall-clock deadline, a
    ``time.perf_counter()`` value, or None) and :meth:`pause_platen`."""

    def __init__(self, *, scene, sim, protocol, records, hooks=()):
        self.scene = scene
        self.sim = sim
        self.protocol = protocol
        self.records = records
        self.hooks = list(hooks)
        self.deadline = None

    @property
    def strain(self) -> float:
        return self.protocol.axial_strain()

    @property
    def step(self) -> int:
        return self.sim.step_index

    def pause_platen(self, steps: int) -> None:
        """Hold the platen still for ``steps`` relaxation steps (lateral servo stays on)."""
        self.protocol.pause(int(steps))


class ShearObserver:
    """Callbacks of a :class:`ShearLoop` (timing, progress displays); every method is a no-op
    here: subclass and override what you need. They run in the loop's thread, every step."""

    def stepped(self, loop: "ShearLoop", step_s: float) -> None:
        """After the NSCD step of each loop step, before its hooks; ``step_s``: wall time of
        ``protocol.before_step(); sim.step(); protocol.after_step()``."""

    def hook_started(self, loop: "ShearLoop", hook) -> None:
        """Right before ``hook(run)``."""

    def hook_done(self, loop: "ShearLoop", hook, info, wall_s: float) -> None:
        """After ``hook(run)`` returned ``info`` (whatever the hook returns) in ``wall_s`` s."""

    def step_done(self, loop: "ShearLoop") -> None:
        """At the end of each loop step: after its hooks, series row, snapshot and checkpoint."""


#: :attr:`ShearLoop.stopped` when the loop ended at its deadline (benchmarks/paper_case.py: wall-time budget)
STOP_DEADLINE = "budget"


class ShearLoop:
    """The shear run loop: :func:`run_scene` and benchmarks/paper_case.py run their shear with it.

    Each step: ``protocol.before_step(); sim.step(); protocol.after_step()``, then the hooks
    due (:func:`hooks_due`), a series row every ``output.interval_steps`` steps (a snapshot
    every ``output.snapshot_steps``), ``checkpoint.maybe_save`` and ``progress.show``.

    Options (keyword-only):

    - ``hooks``: the hooks to call (default ``run.hooks``);
    - ``checkpoint``: a :class:`coupling.jobs.checkpoint.RunCheckpoint` (or None);
    - ``progress``: an object with ``show(strain=, row=)``, called with each series row;
    - ``max_steps``: stop after this many loop steps (``stopped`` = ``"max_steps"``);
    - ``deadline``: a ``time.perf_counter()`` value; no step starts after it (``stopped`` =
      :data:`STOP_DEADLINE`). Before a step after which a hook that declares
      ``may_run_long = True`` (the breakage hook: a PD batch cannot be interrupted) is due,
      the loop stops when the time left is below ``pd_guard`` × the wall time of that hook's
      last call that did PD work (its return value has ``candidates`` > 0), or below
      ``first_pd_estimate`` s before such a call: ``stopped`` = ``"before the <call_name> at
      step N (...)"`` (``call_name``: the hook's, default its class name). Every stop comes
      between two steps, after all hooks of the last one: the state is one a resumed run can
      go on from;
    - ``observer``: a :class:`ShearObserver`.

    Counters: ``steps`` (loop steps), ``held_steps`` (of them with the platen held),
    ``step_s`` (wall time of the steps proper), ``records_s`` (series rows: measure and
    append), ``wall_s`` (the whole :meth:`shear`), ``stopped``. They stay valid when a step or
    a hook raises (the exception goes on to the caller).
    """

    def __init__(
        self,
        run: TriaxialRun,
        *,
        hooks=None,
        checkpoint=None,
        progress=None,
        max_steps: int | None = None,
        deadline: float | None = None,
        pd_guard: float = 1.5,
        first_pd_estimate: float = 0.0,
        observer: ShearObserver | None = None,
    ):
        self.run = run
        self.hooks = list(run.hooks if hooks is None else hooks)
        self.checkpoint = checkpoint
        self.progress = progress
        self.max_steps = max_steps
        self.deadline = deadline
        self.pd_guard = float(pd_guard)
        self.first_pd_estimate = float(first_pd_estimate)
        self.observer = observer or ShearObserver()
        self.steps = 0
        self.step_s = 0.0
        self.records_s = 0.0
        self.wall_s = 0.0
        self.stopped: str | None = None
        self.long_call_s: dict[int, float] = {}  # id(hook) -> wall time of its last call with PD work
        self._shear0 = run.protocol.shear_steps

    @property
    def held_steps(self) -> int:
        """Loop steps with the platen held (relaxation after a breakage, ``run.pause_platen``)."""
        return self.steps - (self.run.protocol.shear_steps - self._shear0)

    @property
    def stopped_early(self) -> bool:
        """Stopped by the deadline or its guard (not at the target strain nor by ``max_steps``)."""
        return self.stopped is not None and self.stopped not in ("target_strain", "max_steps")

    def _stop_before_step(self) -> str | None:
        """The deadline's reason to stop before the next step, or None."""
        if self.deadline is None:
            return None
        left = self.deadline - time.perf_counter()
        if left <= 0:
            return STOP_DEADLINE
        for h in hooks_due_next(self.hooks, self.run.protocol):
            if not getattr(h, "may_run_long", False):
                continue
            last = self.long_call_s.get(id(h))
            need = self.pd_guard * last if last is not None else self.first_pd_estimate
            if left < need:
                name = getattr(h, "call_name", type(h).__name__)
                basis = (
                    f"last PD {name} took {last:.1f} s"
                    if last is not None
                    else f"first PD batch estimated at {self.first_pd_estimate:.0f} s"
                )
                return f"before the {name} at step {self.run.sim.step_index + 1} ({basis}, {left:.1f} s left)"
        return None

    def _call(self, hook) -> None:
        self.observer.hook_started(self, hook)
        t0 = time.perf_counter()
        info = hook(self.run)
        wall = time.perf_counter() - t0
        if getattr(hook, "may_run_long", False) and isinstance(info, dict) and info.get("candidates", 0):
            self.long_call_s[id(hook)] = wall
        self.observer.hook_done(self, hook, info, wall)

    def shear(self) -> str:
        """Shear until the target strain, ``max_steps`` or the deadline; returns :attr:`stopped`
        (``"target_strain"``, ``"max_steps"``, :data:`STOP_DEADLINE` or ``"before the ..."``)."""
        run = self.run
        sim, protocol, records = run.sim, run.protocol, run.records
        out = run.scene.output
        obs = self.observer
        run.deadline = self.deadline
        t_start = time.perf_counter()
        self.stopped = None
        try:
            while not protocol.finished():
                reason = self._stop_before_step()
                if reason is not None:
                    self.stopped = reason
                    return reason
                sheared = protocol.shear_steps
                t0 = time.perf_counter()
                protocol.before_step()
                sim.step()
                protocol.after_step()
                dt = time.perf_counter() - t0
                self.step_s += dt
                self.steps += 1
                obs.stepped(self, dt)
                for h in hooks_due(self.hooks, protocol, sheared):
                    self._call(h)
                if sim.step_index % out.interval_steps == 0:
                    t0 = time.perf_counter()
                    row = protocol.measure()
                    records.append_series(row)
                    self.records_s += time.perf_counter() - t0
                    if self.progress is not None:
                        self.progress.show(strain=row["eps1"], row=row)
                    if sim.step_index % out.snapshot_steps == 0:
                        _write_snapshot(run)
                if self.checkpoint is not None:
                    self.checkpoint.maybe_save(run, self.hooks)  # when due, at an output-interval boundary
                obs.step_done(self)
                if self.max_steps is not None and self.steps >= self.max_steps:
                    self.stopped = "max_steps"
                    return self.stopped
            self.stopped = "target_strain"
            return self.stopped
        finally:
            self.wall_s += time.perf_counter() - t_start

    def finish(self) -> None:
        """The end of the records after :meth:`shear`. After a stop before the target strain
        (deadline or ``max_steps``) with a checkpoint: only the checkpoint (it holds the running sums of the unfinished output
        interval, ShearProtocol.state), so the records end at the last full interval and a
        resumed run writes exactly the uninterrupted run's rows and snapshots. Otherwise a
        last series row unless the run ended on an output-interval boundary (or has no row
        yet) and a snapshot unless one was written at this step."""
        run = self.run
        sim, out = run.sim, run.scene.output
        if self.stopped != "target_strain" and self.checkpoint is not None and self.checkpoint.enabled:
            self.checkpoint.save(run, self.hooks)
            return
        if sim.step_index % out.interval_steps != 0 or run.records.series_rows() == 0:
            run.records.append_series(run.protocol.measure())
        if sim.step_index % out.snapshot_steps != 0:
            _write_snapshot(run)


class _Progress:
    """The shear's progress line (:class:`coupling.io.progress.ProgressLine`: in place on a
    terminal, a log line every 30 s in a log file)."""

    def __init__(self, *, enabled: bool, target: float, every: float):
        from coupling.io.progress import ProgressLine

        self.enabled = enabled
        self.target = target
        self.line = ProgressLine("shear", enabled=enabled, every=every)
        self.t0 = time.perf_counter()
        self.strain0 = None

    def show(self, *, strain, row, force=False):
        if not self.enabled:
            return
        from coupling.io.progress import format_eta

        now = time.perf_counter()
        if self.strain0 is None:
            self.strain0 = strain
        done = max(strain - self.strain0, 0.0)
        frac = min(max(strain / self.target, 0.0), 1.0)
        el = now - self.t0
        eta = el * (self.target - strain) / done if done > 0 else None
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        self.line.update(
            f"[{bar}] e1 {strain:6.2%}  s1 {row['sigma1'] / 1e6:7.3f}  s2 {row['sigma2'] / 1e6:7.3f}  "
            f"s3 {row['sigma3'] / 1e6:7.3f} MPa  b {row['b']:+.3f}  ev {row['eps_v']:+.3%}  "
            f"elapsed {el:6.0f} s  {format_eta(eta)}",
            force=force,
        )

    def note(self, text: str) -> None:
        self.line.note(text)

    def close(self) -> None:
        self.line.close()


class _ProgressObserver(ShearObserver):
    """Shows the long hook calls (the breakage screening's PD batch) on the progress line."""

    def __init__(self, bar: _Progress):
        self.bar = bar
        self._activity = None

    def hook_started(self, loop, hook) -> None:
        if getattr(hook, "may_run_long", False):
            from coupling.io.progress import activity

            name = getattr(hook, "call_name", type(hook).__name__)
            self.bar.line.update(
                f"{name} at step {loop.run.sim.step_index} (PD batch of the loaded grains) ...",
                force=self.bar.line.terminal,
            )
            # the PD batch's load steps report here (coupling.breakage.pd_exchange: report_activity)
            if self._activity is not None:  # a previous call that raised
                self._activity.__exit__(None, None, None)
            self._activity = activity(self.bar.line, f"{name} at step {loop.run.sim.step_index}").__enter__()

    def hook_done(self, loop, hook, info, wall_s: float) -> None:
        if self._activity is not None:
            self._activity.__exit__(None, None, None)
            self._activity = None
        if getattr(hook, "may_run_long", False) and isinstance(info, dict) and info.get("candidates", 0):
            name = getattr(hook, "call_name", type(hook).__name__)
            self.bar.note(
                f"{name} at step {loop.run.sim.step_index}: {info['candidates']} grain(s) analysed by PD, "
                f"{info.get('broken', 0)} broken into {info.get('children', 0)} piece(s), {wall_s:.1f} s"
            )


def _scene_dict(scene) -> dict:
    return scene_to_dict(scene)


#: device bytes per grain of the NSCD arrays (model, states, collision pipeline, contacts,
#: solver) at 16 contact slots per body, measured on the CPU for 64-4096 spheres (3.7-4.0 kB);
#: convex bodies (fragments) get 4x the contact slots
DEVICE_BYTES_PER_GRAIN = 3800
#: host bytes per grain besides the device arrays: body table, poses, snapshot copies, the
#: specimen (a lower bound)
HOST_BYTES_PER_GRAIN = 1000


def estimate_memory(scene) -> dict:
    """Lower bounds (bytes) of the memory a run of ``scene`` needs: ``device`` (the NSCD
    arrays on ``nscd.device``) and ``host`` (host-side copies; on the CPU device the device
    arrays too), for ``specimen.count`` grains with ``nscd.contact_capacity_per_body`` slots
    (x4 with crushing: fragments are convex)."""
    n = int(scene.specimen.count) + NWALLS
    slots = scene.nscd.contact_capacity_per_body / 16.0 * (4.0 if scene.has("crushing") else 1.0)
    device = int(n * DEVICE_BYTES_PER_GRAIN * max(slots, 0.25))
    host = int(n * HOST_BYTES_PER_GRAIN)
    if not str(scene.nscd.device).startswith("cuda"):
        host += device
    return {"device": device, "host": host}


def _available_memory(device: str) -> dict:
    """Bytes free now: ``host`` (MemAvailable of /proc/meminfo; None where unknown) and
    ``device`` (free memory of a CUDA device; None on the CPU)."""
    host = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                host = int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    dev = None
    if str(device).startswith("cuda"):
        import warp as wp

        dev = int(wp.get_device(device).free_memory)
    return {"host": host, "device": dev}


def check_memory(scene) -> None:
    """ConfigError, before anything is built, when :func:`estimate_memory` exceeds the memory
    free on the host or the device, with the estimate and what is free."""
    need = estimate_memory(scene)
    free = _available_memory(scene.nscd.device)
    for where in ("host", "device"):
        if free[where] is not None and need[where] > free[where]:
            raise ConfigError(
                f"specimen.count = {scene.specimen.count} needs at least {need[where] / 2**30:.1f} GiB of {where} "
                f"memory ({'nscd.device = ' + repr(scene.nscd.device) if where == 'device' else 'RAM'}), "
                f"{free[where] / 2**30:.1f} GiB are free: use fewer grains or a larger machine"
            )


def available_devices() -> list[str]:
    """Warp device names of this machine (``cpu``, ``cuda:0`` ...)."""
    import warp as wp

    quiet_warp()
    wp.init()
    return [str(d.alias) for d in wp.get_devices()]


def check_device(key: str, value) -> str:
    """``value`` when it names a Warp device of this machine (``cpu``, ``cuda``, ``cuda:N``), else
    a one-line ConfigError naming ``key`` (``--device``, ``nscd.device``) and the devices there are."""
    names = available_devices()
    v = str(value)
    ok = v in names or (v == "cuda" and any(n.startswith("cuda:") for n in names))
    if not ok:
        raise ConfigError(f"{key} = {v!r} is not a device of this machine (available: {', '.join(names)})")
    return v


def _note(msg: str) -> None:
    """A one-line message to the user on stderr (resume decisions, fall-backs), through the
    ``pdnscd.run`` logger (shown at the default level and at ``--log-level warning``)."""
    from coupling.io.progress import get_logger

    get_logger("run").warning(msg)


def _stored_run(path: Path) -> tuple[dict | None, dict | None, int]:
    """``(scene dict, summary dict, snapshot count)`` stored in a records file (None where
    absent); an unreadable or foreign file raises coupling.io.records.RecordsError naming it."""
    from coupling.io.records import FORMAT, RecordsError, open_h5

    with open_h5(path) as f:
        if f.attrs.get("format") != FORMAT:
            raise RecordsError(f"records file {path} is not a pdnscd records file ({FORMAT})")
        scene = json.loads(f.attrs["scene_json"]) if "scene_json" in f.attrs else None
        summary = json.loads(f.attrs["summary_json"]) if "summary_json" in f.attrs else None
        snapshots = len(f["snapshots"]) if "snapshots" in f else 0
    return scene, summary, snapshots


def _restore_from_snapshot(scene, records, hooks, device):
    """``(sim, protocol)`` from the newest intact snapshot of ``records`` (records rewound to
    it); damaged snapshots are skipped with a note. ConfigError when none is intact."""
    from coupling.io.records import RecordsError, read_snapshot

    steps = sorted((int(k) for k in records.h5["snapshots"]), reverse=True)
    for step in steps:
        try:
            snap = read_snapshot(records.path, step, h5=records.h5)
        except RecordsError as exc:
            _note(f"--resume: {exc}; trying an earlier snapshot")
            continue
        state, position = snapshot_run_state(snap)
        if position is None:  # a snapshot written before snapshots carried the records position
            records.truncate_series(int(snap["attrs"]["series_rows"]))
            records.delete_snapshots_after(step)
        return restore_run(scene, state, records, hooks, device=device, position=position)
    raise ConfigError(
        f"--resume: {records.path} holds no intact snapshot to resume from; --overwrite starts the run again"
    )


def run_scene(
    scene,
    *,
    out_dir,
    resume: bool = False,
    progress: bool = True,
    device=None,
    hooks=(),
    max_steps: int | None = None,
    wall_limit_s: float | None = None,
    overwrite: bool = False,
) -> dict:
    """Run one scene: specimen (prepared or loaded) → shear to ``triaxial.target_strain``.

    Output ``out_dir/<output.file>`` (records, docs/records.md) and ``out_dir/specimen.h5``;
    docs/run_directory.md says what a run directory holds. A directory that already holds a
    run (its records file, ``checkpoint.h5`` or a prepared ``specimen.h5``) is refused
    (ConfigError) unless ``resume`` or ``overwrite`` (the old run's files are removed first).
    ``resume``: continue from the last checkpoint, else the last intact snapshot (a damaged
    checkpoint or snapshot is reported on stderr and skipped), the records rewound to it; a
    scene that differs from the stored one in anything but :data:`coupling.sim.scene.RESUME_FREE_KEYS` is refused,
    naming the keys; a finished run is left as it is (its stored summary is returned); an
    empty directory starts fresh (said on stderr). ``hooks``: objects with ``every_steps`` and
    ``__call__(run)``; a hook's ``close()``, if it has one, is called when the run ends (the
    breakage hook's geometry worker processes). ``max_steps`` stops early (restart tests). ``wall_limit_s``: wall
    seconds from this call (specimen preparation included, though never cut) after which no
    shear step starts, and no screening whose PD batch would not fit (:class:`ShearLoop`); the
    run then ends with a checkpoint (the records end at the last full output interval), and
    ``resume=True`` goes on from there to exactly the uninterrupted run's state, records and
    summary (CPU). Leave a margin below a job's hard limit for that last write. Returns the
    summary dict (docs/triaxial.md); ``stopped`` says why the shear ended (:attr:`ShearLoop.stopped`).
    """
    from coupling.io.records import RecordsWriter, verify_records
    from coupling.triaxial.protocol import ShearProtocol

    t_start = time.perf_counter()
    if wall_limit_s is not None and not float(wall_limit_s) >= 0:
        raise ConfigError(f"run_scene: wall_limit_s = {wall_limit_s!r} must be >= 0 s")
    deadline = None if wall_limit_s is None else t_start + float(wall_limit_s)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} is an existing file, not a directory")
    if device is not None:
        scene.nscd.device = check_device("--device", device)
    else:
        check_device("nscd.device", scene.nscd.device)
    check_memory(scene)  # refuse early a scene that cannot fit
    path = out_dir / scene.output.file
    ckpt = RunCheckpoint(out_dir, scene)  # out_dir/checkpoint.h5: every 1 % strain or 600 s
    own_specimen = out_dir / "specimen.h5"
    specimen_source = Path(scene.specimen.file).resolve() if scene.specimen.file else None
    held = [p for p in (path, ckpt.path) if p.exists()]
    if own_specimen.exists() and own_specimen.resolve() != specimen_source and not scene.specimen.file:
        held.append(own_specimen)
    if resume and not path.exists():
        if ckpt.exists:
            raise ConfigError(
                f"--resume: {out_dir} holds {ckpt.path.name} but not its records file "
                f"{scene.output.file}; --overwrite starts the run again"
            )
        _note(f"--resume: {out_dir} holds no run ({scene.output.file}); starting fresh")
        resume = False
    elif not resume and held:
        if not overwrite:
            raise ConfigError(
                f"--out {out_dir} already holds a run ({', '.join(p.name for p in held)}): --resume "
                "continues it, --overwrite replaces it, or choose another --out"
            )
        for p in (path, ckpt.path, path.with_suffix(".xdmf"), path.with_name(path.stem + ".viz.h5"), own_specimen):
            if p.exists() and p.resolve() != specimen_source:
                p.unlink()
    if resume:
        stored_scene, stored_summary, snapshots = _stored_run(path)
        if stored_scene is not None:
            changed = changed_scene_keys(stored_scene, scene)
            if changed:
                keys = ", ".join(changed[:10]) + (f" and {len(changed) - 10} more" if len(changed) > 10 else "")
                raise ConfigError(
                    f"--resume: the scene differs from the one {path} was run with in "
                    f"{keys} (a resume may change only [output] and the device); "
                    "--overwrite starts the run again, or choose another --out"
                )
        if stored_summary is not None and stored_summary.get("finished"):
            _note(
                f"--resume: the run in {out_dir} is already finished (step {stored_summary.get('steps')}); "
                "nothing to do"
            )
            return stored_summary
        if snapshots == 0 and not ckpt.exists:  # stopped before its first snapshot: nothing to go on from
            _note(f"--resume: {path} holds no snapshot yet (the run stopped before its first); starting fresh")
            path.unlink()
            resume = False
    hooks = list(hooks)
    # --- crushing coupling (coupling/breakage/hook.py, coupling engineer): imported only when
    # "crushing" is in effects, so a non-crushable run never imports pd or coacd
    if scene.has("crushing") and not any(getattr(h, "is_breakage_hook", False) for h in hooks):
        from coupling.breakage.hook import BreakageHook  # here only: keeps pd out of a non-crushable run

        hooks.append(BreakageHook.from_scene(scene))
    # --- end crushing coupling
    out_dir.mkdir(parents=True, exist_ok=True)
    restored = False
    if resume:
        # the last atomic checkpoint, else the last intact snapshot: exact state, records
        # (series, snapshots, events) rewound to it
        specimen = None
        records = RecordsWriter(path, mode="a")
        try:
            verify_records(records.h5, path)
            out = None
            resumed_from = f"checkpoint {ckpt.path}"
            if ckpt.exists:
                try:
                    out = ckpt.restore(scene, records, hooks, device=device)
                except CheckpointError as exc:
                    _note(f"--resume: {exc}; resuming from the last intact snapshot instead")
            if out is None:
                resumed_from = f"snapshot of {path}"
                out = _restore_from_snapshot(scene, records, hooks, device)
        except BaseException:
            records.close()
            for h in hooks:  # the breakage hook's geometry workers
                if callable(getattr(h, "close", None)):
                    h.close()
            raise
        sim, protocol = out
        restored = True
    else:
        ckpt.clear()  # a fresh start never resumes from an older run's checkpoint
        specimen = prepare_specimen(scene, out_dir=out_dir, device=device, progress=progress)
        records = RecordsWriter(path, mode="w", scene_dict=_scene_dict(scene))
        records.h5.attrs["scene_sha256"] = scene_hash(scene)
        g = records.h5.require_group("specimen")
        for k, v in specimen.summary().items():
            g.attrs[k] = json.dumps(v)
        sim = Simulation.from_specimen(scene, specimen, device=device)
        protocol = ShearProtocol(scene, sim)
    run = TriaxialRun(scene=scene, sim=sim, protocol=protocol, records=records, hooks=hooks)
    if restored:
        _log_resume(records, sim, source=resumed_from)
    bar = _Progress(enabled=progress, target=scene.triaxial.target_strain, every=scene.output.progress_seconds)
    loop = ShearLoop(
        run,
        checkpoint=ckpt,
        progress=bar,
        max_steps=max_steps,
        deadline=deadline,
        observer=_ProgressObserver(bar) if progress else None,
    )
    try:
        if not restored:
            # the consolidated specimen (series row 0 is written after one interval), with the
            # contact network consolidation ended with (no shear step has solved one yet)
            _write_snapshot(run, contacts=getattr(specimen, "contacts", None))
        loop.shear()
        loop.finish()
        summary = summarize(
            records,
            scene=scene,
            wall_time=time.perf_counter() - t_start,
            grains=len(sim.bodies),
            specimen=specimen,
            steps=sim.step_index,
        )
        summary["output"] = str(path)
        summary["finished"] = bool(protocol.finished())
        summary["stopped"] = loop.stopped
        # the device of this (last) segment of the run: a resume may move a run to another device
        summary["device"] = str(scene.nscd.device)
        summary["device_name"] = _device_name(scene.nscd.device)
        if scene.has("crushing"):  # --- crushing coupling: events, bodies, breakage ratio, fines, volume gap
            from coupling.breakage.hook import crushing_summary  # here only: keeps pd out of a non-crushable run

            summary.update(
                crushing_summary(
                    records.h5,
                    bodies_end=len(sim.bodies),
                    hooks=[h for h in hooks if getattr(h, "is_breakage_hook", False)],
                )
            )
        records.h5.attrs["summary_json"] = dumps(summary)
        if summary["finished"]:
            ckpt.clear()  # the records end with the final snapshot: nothing left to resume
    finally:
        records.close()
        for h in hooks:  # worker processes of a hook (the breakage hook's geometry pool)
            close = getattr(h, "close", None)
            if callable(close):
                close()
        bar.close()
    return summary


def _device_name(device) -> str:
    """The Warp device's name (the GPU model for ``cuda:N``), else ``device`` as given."""
    try:
        import warp as wp

        return str(wp.get_device(str(device)).name)
    except Exception:  # noqa: BLE001 - a name for the record only
        return str(device)


def _log_resume(records, sim, *, source: str) -> None:
    """Say where a resumed run goes on from (step, time, axial strain of the last series row)."""
    from coupling.io.progress import get_logger

    g = records.h5["series"]
    rows = records.series_rows()
    eps1 = float(g["eps1"][rows - 1]) if rows and "eps1" in g else float("nan")
    get_logger("run").info(
        "resumed from the %s at step %d (t = %.6g s, e1 = %.4f %%, %d series rows)",
        source,
        int(sim.step_index),
        float(sim.time),
        100.0 * eps1,
        rows,
    )


def _write_snapshot(run: TriaxialRun, *, contacts: dict | None = None) -> None:
    snap = run.sim.snapshot()
    # what a checkpoint holds besides the snapshot: a resume from this snapshot alone is exact too
    snap["solver_extra"] = _solver_extra(run.sim.solver, snap["solver"])
    states = {str(i): h.state() for i, h in enumerate(getattr(run, "hooks", ())) if callable(getattr(h, "state", None))}
    if states:
        snap["hooks"] = states  # hook state (dicts of arrays/scalars), given back by load_state on resume
    if run.scene.has("contact_output") and contacts is not None:
        snap["contacts"] = {k: np.asarray(contacts[k]) for k in ("body_a", "body_b", "point", "normal", "force")}
    elif run.scene.has("contact_output"):
        c = run.sim.contacts_numpy()
        keys = run.sim.model.body_key
        snap["contacts"] = {
            "body_a": keys[c["body_a"]],
            "body_b": keys[c["body_b"]],
            "point": c["point"],
            "normal": c["normal"],
            "force": c["force"],
        }
    run.records.write_snapshot(
        run.sim.step_index, snap, attrs={"time": run.sim.time, "protocol_json": json.dumps(run.protocol.state())}
    )


def summarize(records, *, scene, wall_time: float, grains: int, specimen=None, steps: int | None = None) -> dict:
    """Summary of a run from its series: peak (after 1 % strain) and final φ_m (deg) and η (rows
    recorded while the platen was held left out), εv (fines put back; raw as ``final_eps_v_raw``),
    largest |b − b_target| over the rows of shear and |σ3/σ3,target − 1| over all rows after 2 %
    axial strain, for the held rows the largest |b − b_target| and |σ2 − σ3 − b(σ1 − σ3)|/σ3,target,
    inertia number, grains, wall time; ``steps`` (default: the last row's) the steps run. The
    initial void ratio is the specimen's (given, or stored with the records). A run without a
    series row yet (stopped in its first output interval) has None for every series value."""
    g = records.h5["series"]
    s = {k: g[k][()] for k in g}
    if "eps1" not in s or s["eps1"].size == 0:
        keys = (
            "final_axial_strain",
            "peak_phi_m_deg",
            "final_phi_m_deg",
            "peak_eta",
            "final_eta",
            "peak_eps_v",
            "min_eps_v",
            "final_eps_v",
            "max_b_deviation_after_2pct",
            "max_sigma3_deviation_after_2pct",
            "inertia_number",
            "max_unbalanced_force_ratio_after_2pct",
        )
        t = scene.triaxial
        out = {
            "scene": scene.name,
            "b_target": t.b,
            "sigma3_target_Pa": t.sigma3,
            **{k: None for k in keys},
            "particles": int(grains),
            "wall_time_s": float(wall_time),
            "steps": int(steps or 0),
        }
        e0 = _stored_void_ratio(records, specimen)
        if e0 is not None:
            out["initial_void_ratio"] = e0
        return out
    eps1 = s["eps1"]
    # b and sigma3 deviations over full output intervals only (a short last interval is noisy)
    full = (
        s["steps_averaged"] >= 0.99 * scene.output.interval_steps if "steps_averaged" in s else np.ones(eps1.size, bool)
    )
    after = (eps1 >= 0.02) & full
    phi = np.degrees(s["phi_m"])
    t = scene.triaxial
    # peaks after 1 % strain: the platen's start-up transient (first intervals) is not strength;
    # rows recorded while the platen was held (relaxation after a breakage) are no strength either
    from coupling.post.analysis import sheared_rows

    moved = sheared_rows(s.get("held"), eps1.size)
    b_rows, held_rows = after & moved, after & ~moved
    if not moved.any():
        moved[:] = True
    sheared = (eps1 >= 0.01) & moved if np.any((eps1 >= 0.01) & moved) else moved
    last = int(np.flatnonzero(moved)[-1])
    # εv with the removed fines' solid volume put back (docs/coupling.md); raw ln(V0/V) as final_eps_v_raw
    ev = s["eps_v_corrected"] if "eps_v_corrected" in s else s["eps_v"]
    out = {
        "scene": scene.name,
        "b_target": t.b,
        "sigma3_target_Pa": t.sigma3,
        "final_axial_strain": float(eps1[-1]),
        "peak_phi_m_deg": float(np.nanmax(phi[sheared])),
        "final_phi_m_deg": float(phi[last]),
        "peak_eta": float(np.nanmax(s["eta"][sheared])),
        "final_eta": float(s["eta"][last]),
        "peak_eps_v": float(np.nanmax(ev)),
        "min_eps_v": float(np.nanmin(ev)),
        "final_eps_v": float(ev[-1]),
        "final_eps_v_raw": float(s["eps_v"][-1]),
        # b over the rows of shear: with the platen held the deviator relaxes, in a small box to
        # |σ1 − σ3| < 1 % of σ3, and b = (σ2 − σ3)/(σ1 − σ3) is 0/0 there (docs/triaxial.md,
        # "b in crushable runs"); the held rows' σ2 error is reported on its own, below
        "max_b_deviation_after_2pct": float(np.nanmax(np.abs(s["b"][b_rows] - t.b))) if b_rows.any() else None,
        "max_b_deviation_held_after_2pct": float(np.nanmax(np.abs(s["b"][held_rows] - t.b)))
        if held_rows.any()
        else None,
        "max_sigma2_error_held_after_2pct": float(
            np.nanmax(
                np.abs(
                    s["sigma2"][held_rows]
                    - s["sigma3"][held_rows]
                    - t.b * (s["sigma1"][held_rows] - s["sigma3"][held_rows])
                )
            )
            / t.sigma3
        )
        if held_rows.any()
        else None,
        "max_sigma3_deviation_after_2pct": float(np.nanmax(np.abs(s["sigma3"][after] / t.sigma3 - 1.0)))
        if after.any()
        else None,
        "inertia_number": float(np.nanmax(s["inertia_number"])),
        "max_unbalanced_force_ratio_after_2pct": float(np.nanmax(s["unbalanced"][after])) if after.any() else None,
        "particles": int(grains),
        "wall_time_s": float(wall_time),
        "steps": int(s["step"][-1]) if steps is None else int(steps),
    }
    e0 = _stored_void_ratio(records, specimen)
    if e0 is not None:
        out["initial_void_ratio"] = e0
    elif "void_ratio" in s:
        out["initial_void_ratio"] = float(s["void_ratio"][0])
    return out


def _stored_void_ratio(records, specimen) -> float | None:
    """The specimen's void ratio: of ``specimen``, else as stored with the records (``/specimen``
    attributes, written by a fresh run), else None."""
    if specimen is not None:
        return float(specimen.void_ratio)
    g = records.h5.get("specimen")
    if g is not None and "void_ratio" in g.attrs:
        return float(json.loads(g.attrs["void_ratio"]))
    return None
