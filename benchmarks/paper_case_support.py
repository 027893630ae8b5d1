"""Support of benchmarks/paper_case.py: the process clock, the Warp compile step, the device
name and the heartbeat thread that prints progress lines."""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path


T_PROCESS = time.perf_counter()
ROOT = Path(__file__).resolve().parents[1]


def _elapsed() -> float:
    return time.perf_counter() - T_PROCESS


# ---------------------------------------------------------------------------- scene


def warp_compile(device: str, crushing: bool = True) -> dict:
    """Load (compile on a fresh machine) every Warp module the run launches; seconds."""
    import warp as wp

    from coupling.sim.simulation import quiet_warp

    quiet_warp()
    t0 = time.perf_counter()
    wp.init()
    t_init = time.perf_counter() - t0
    import importlib

    # every kernel module of the project (nscd/, coupling/, and pd/ when crushing) and the
    # launchers, which may define kernels of their own
    pkgs = ["nscd", "coupling"] + (["pd"] if crushing else [])
    names = [
        ".".join(f.relative_to(ROOT).with_suffix("").parts)
        for p in pkgs
        for f in sorted((ROOT / p).rglob("*_kernels.py"))
    ]
    names += [
        n
        for n in (
            "nscd.solver",
            "nscd.collision",
            "nscd.convex",
            "nscd.broadphase",
            "pd.solver",
            "pd.loads",
            "pd.fragments",
            "pd.model",
        )
        if n.split(".")[0] in pkgs
    ]
    for n in names:
        try:
            importlib.import_module(n)
        except ImportError:
            pass
    try:
        from warp._src.context import user_modules
    except ImportError:  # older Warp
        from warp.context import user_modules
    mods = [m for k, m in list(user_modules.items()) if k.split(".")[0] in pkgs]
    t1 = time.perf_counter()
    ok = True
    import os

    workers = max(1, min(os.cpu_count() or 1, len(mods), 16))  # parallel NVRTC / LLVM builds
    try:
        wp.force_load(device=device, modules=mods, max_workers=workers)
    except Exception as e:  # noqa: BLE001 - report, the run compiles lazily instead
        ok = False
        print(f"warp force_load failed ({type(e).__name__}: {e}); kernels compile on first launch", flush=True)
    t_load = time.perf_counter() - t1
    return {
        "init_s": round(t_init, 3),
        "force_load_s": round(t_load, 3),
        "modules": [m.name for m in mods],
        "workers": workers,
        "ok": ok,
    }


def device_name(device: str) -> str:
    import warp as wp

    try:
        d = wp.get_device(device)
        return str(getattr(d, "name", device))
    except Exception:  # noqa: BLE001
        return str(device)


# ---------------------------------------------------------------------------- heartbeat
class Heartbeat:
    """Prints ``status`` every ``every`` s (flush=True) from a daemon thread and rewrites
    ``partial.json``; the main loop only updates the dict."""

    def __init__(self, status: dict, every: float, partial_path: Path | None):
        self.status = status
        self.every = float(every)
        self.partial = partial_path
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self.lock = threading.Lock()

    def start(self):
        self._thread.start()
        return self

    def line(self) -> str:
        s = dict(self.status)
        ph = s.get("phase", "?")
        t = _elapsed()
        if ph == "consolidation":
            return (
                f"[{t:7.1f} s] consolidation: step {s.get('prep_steps', 0)}, stress error "
                f"{s.get('stress_error', float('nan')):.2%}, unbalanced {s.get('unbalanced', float('nan')):.3f}, "
                f"e = {s.get('void_ratio', float('nan')):.3f}, budget left {s.get('left_s', float('nan')):.0f} s"
            )
        if ph == "shear":
            spp = s.get("s_per_1pct")
            spp_txt = f"{spp:.1f}" if spp is not None and math.isfinite(spp) else "n/a"
            extra = f" [{s['in']} {t - s['in_since']:.0f} s]" if s.get("in") else ""
            return (
                f"[{t:7.1f} s] shear: strain {100 * s.get('strain', 0.0):.3f} %, steps {s.get('steps', 0)}, "
                f"bodies {s.get('bodies', 0)}, crushing events {s.get('events', 0)}, screenings "
                f"{s.get('screenings', 0)}, PD grains {s.get('pd_grains', 0)}, s per 1 % strain {spp_txt}, "
                f"budget left {s.get('left_s', float('nan')):.0f} s{extra}"
            )
        return f"[{t:7.1f} s] {ph}"

    def _loop(self):
        while not self._stop.wait(self.every):
            self.emit()

    def emit(self):
        with self.lock:
            for _ in range(3):  # the main thread may be updating the dicts: retry, never die
                try:
                    text = self.line()
                    break
                except Exception:  # noqa: BLE001
                    time.sleep(0.01)
            else:
                text = f"[{_elapsed():7.1f} s] {self.status.get('phase', '?')}"
            print(text, flush=True)
            if self.partial is not None and self.status.get("partial") is not None:
                try:
                    self.partial.write_text(json.dumps(self.status["partial"](), default=str))
                except Exception:  # noqa: BLE001 - a progress file must never stop the run
                    pass

    def stop(self):
        self._stop.set()


# ---------------------------------------------------------------------------- phases
