"""Convex decomposition of non-convex fragments with CoACD (Wei et al. 2022).

A non-convex fragment (convexity ≤ 0.85 and d_eq ≥ 1 mm in the paper) becomes a compound
rigid body of convex pieces. The pieces are rescaled so their total volume equals the
fragment's material volume n·h³ (each piece about its own centroid, by one common factor
s = (V_target / Σ V_k)^(1/3)). ``coacd`` is imported only when this module is used.

CoACD can run for minutes on a staircase voxel surface (docs/study.md): with ``time_limit``
(s) it runs in a forked child process that is killed when the limit is exceeded, and the
result is the convex hull (``fallback=True``), as when CoACD fails. The child also keeps
CoACD's OpenMP thread pool out of the calling process: once CoACD has run in a process
(``time_limit=None``), a forked child that starts OpenMP threads hangs (measured: every
later child ran into its limit), so children of such a process run CoACD on one thread.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import time
from dataclasses import dataclass, field

import numpy as np
import trimesh

from geometry.checks import ConfigError, check_positive, check_range
from geometry.mesh import as_mesh

__all__ = ["DecompositionResult", "convex_decomposition", "DecompositionTimeout", "DEFAULT_TIME_LIMIT"]

#: seconds CoACD may take per mesh by default (then: hull fallback)
DEFAULT_TIME_LIMIT = 60.0


#: True once CoACD ran in this process (its OpenMP pool exists here: forked children then use one thread)
_COACD_RAN_HERE = False


def _single_openmp_thread() -> None:
    """Limit CoACD's bundled OpenMP to one thread (best effort; in a forked child)."""
    import ctypes
    import glob

    import coacd

    for lib in glob.glob(os.path.join(os.path.dirname(coacd.__file__), os.pardir, "coacd.libs", "libgomp*")):
        try:
            ctypes.CDLL(lib).omp_set_num_threads(1)
        except (OSError, AttributeError):
            pass


class DecompositionTimeout(RuntimeError):
    """CoACD exceeded its time limit (the child process was killed)."""


def _run_limited(func, time_limit: float):
    """``func()`` in a forked child, its (picklable) result back through a pipe; the child is
    killed (SIGKILL) after ``time_limit`` s → :class:`DecompositionTimeout`. An exception in the
    child is raised here as RuntimeError with its type and message."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: compute, write, leave without running the parent's exit handlers
        try:
            os.close(r)
            try:
                payload = ("ok", func())
            except BaseException as exc:  # noqa: BLE001 - reported to the parent
                payload = ("error", f"{type(exc).__name__}: {exc}")
            data = memoryview(pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))
            while data:
                data = data[os.write(w, data) :]
        finally:
            os._exit(0)
    os.close(w)
    chunks = []
    killed = False
    deadline = time.monotonic() + float(time_limit)
    try:
        while True:
            left = deadline - time.monotonic()
            ready = select.select([r], [], [], max(left, 0.0))[0] if left > 0 else []
            if not ready:
                killed = True
                os.kill(pid, signal.SIGKILL)
                break
            chunk = os.read(r, 1 << 20)
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        os.close(r)
        if not killed:
            # the child closed the pipe: it is exiting; a child that closed it and hangs is killed
            for _ in range(200):
                done, _status = os.waitpid(pid, os.WNOHANG)
                if done:
                    break
                time.sleep(0.005)
            else:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
        else:
            os.waitpid(pid, 0)
    if killed:
        raise DecompositionTimeout(f"CoACD exceeded the time limit of {time_limit:g} s")
    try:
        kind, value = pickle.loads(b"".join(chunks))
    except Exception as exc:  # the child died before writing its result (e.g. a crash in CoACD)
        raise RuntimeError(f"CoACD child process returned no result ({exc})") from None
    if kind == "error":
        raise RuntimeError(value)
    return value


@dataclass(kw_only=True)
class DecompositionResult:
    """Convex pieces (outward-oriented convex trimeshes, world coordinates) of one body."""

    pieces: list = field(default_factory=list)  #: list[trimesh.Trimesh]
    fallback: bool = False  #: True when CoACD failed and ``pieces`` is the convex hull alone
    message: str = ""  #: why the fallback was taken ("" otherwise)

    @property
    def total_volume(self) -> float:
        """Σ volume of the pieces, m³."""
        return float(sum(p.volume for p in self.pieces))


def _convex_piece(vertices: np.ndarray) -> trimesh.Trimesh | None:
    """Convex hull trimesh of piece vertices, or None if it has no volume."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) < 4 or not np.all(np.isfinite(v)):
        return None
    try:
        hull = trimesh.Trimesh(vertices=v, process=False).convex_hull
    except Exception:  # qhull failure on a flat piece
        return None
    if not (hull.volume > 0 and hull.is_watertight):
        return None
    return hull


def _rescale_pieces(pieces: list, target: float) -> list:
    s = (target / sum(p.volume for p in pieces)) ** (1.0 / 3.0)
    out = []
    for p in pieces:
        c = p.center_mass
        out.append(
            trimesh.Trimesh(vertices=c + s * (np.asarray(p.vertices) - c), faces=np.asarray(p.faces), process=False)
        )
    return out


def convex_decomposition(
    mesh,
    *,
    threshold: float = 0.1,
    max_pieces: int = 8,
    max_piece_vertices: int = 48,
    resolution: int = 300,
    mcts_iterations: int = 20,
    mcts_nodes: int = 10,
    mcts_max_depth: int = 2,
    seed: int = 0,
    target_volume: float | None = None,
    time_limit: float | None = DEFAULT_TIME_LIMIT,
) -> DecompositionResult:
    """Split a closed mesh into ≤ ``max_pieces`` convex pieces with CoACD.

    ``threshold``: CoACD concavity threshold (0.01–1, smaller = more pieces; 0.1 as
    docs/study.md recommends: the shape error of 0.05 with fewer pieces in half the time);
    ``max_piece_vertices``: CoACD vertex limit per piece (contact cost grows with it);
    ``resolution``, ``mcts_*``: CoACD search effort (defaults tuned for < 1 s per fragment);
    ``target_volume`` (m³): total volume of the pieces after rescaling (default: the mesh
    volume). If CoACD raises or returns no usable piece, the result is the convex hull of
    the mesh (rescaled too) with ``fallback=True``; a valid mesh never raises.
    The mesh is normalised to unit size before CoACD (it works in absolute tolerances).
    ``time_limit`` (s, default :data:`DEFAULT_TIME_LIMIT`): CoACD runs in a forked child that
    is killed after that long (the hull fallback, message "...time limit..."); None or 0: in
    this process, unbounded (also where ``os.fork`` is missing).
    """
    check_range("threshold", threshold, low=0.01, high=1.0)
    check_range("max_pieces", max_pieces, low=1, integer=True)
    check_range("max_piece_vertices", max_piece_vertices, low=8, integer=True)
    check_range("resolution", resolution, low=50, integer=True)
    check_range("mcts_iterations", mcts_iterations, low=1, integer=True)
    check_range("mcts_nodes", mcts_nodes, low=1, integer=True)
    check_range("mcts_max_depth", mcts_max_depth, low=1, integer=True)
    check_range("seed", seed, low=0, integer=True)
    if time_limit is not None:
        check_range("time_limit", time_limit, low=0.0, high=86400.0)
    mesh = as_mesh(mesh)
    if len(mesh.faces) == 0:
        raise ConfigError("convex_decomposition: mesh has no faces")
    if target_volume is None:
        target_volume = abs(float(mesh.volume))
    check_positive("target_volume", target_volume)

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    scale = float(np.ptp(vertices, axis=0).max())
    if not scale > 0:
        raise ConfigError("convex_decomposition: mesh has zero extent")

    pieces: list = []
    message = ""
    try:
        import coacd

        parent = os.getpid()
        cverts = (vertices - centre) / scale
        cfaces = np.asarray(mesh.faces, dtype=np.int64)
        settings = dict(
            threshold=float(threshold),
            max_convex_hull=int(max_pieces),
            preprocess_mode="off" if mesh.is_watertight else "on",
            resolution=int(resolution),
            mcts_nodes=int(mcts_nodes),
            mcts_iterations=int(mcts_iterations),
            mcts_max_depth=int(mcts_max_depth),
            decimate=True,
            max_ch_vertex=int(max_piece_vertices),
            seed=int(seed),
        )

        def run():
            global _COACD_RAN_HERE
            if os.getpid() != parent and _COACD_RAN_HERE:
                _single_openmp_thread()
            if os.getpid() == parent:
                _COACD_RAN_HERE = True
            coacd.set_log_level("error")
            parts = coacd.run_coacd(coacd.Mesh(cverts, cfaces), **settings)
            return [(np.asarray(v, dtype=np.float64), np.asarray(f)) for v, f in parts]

        if time_limit and hasattr(os, "fork"):
            parts = _run_limited(run, float(time_limit))
        else:
            parts = run()
        for verts, _faces in parts:
            piece = _convex_piece(np.asarray(verts) * scale + centre)
            if piece is not None:
                pieces.append(piece)
        if not pieces:
            message = f"CoACD returned no usable piece ({len(parts)} parts)"
    except DecompositionTimeout as exc:
        pieces = []
        message = str(exc)
    except Exception as exc:  # CoACD raises assorted C++/ctypes errors on odd input
        pieces = []
        message = f"CoACD failed: {exc}"
    fallback = not pieces
    if fallback:
        hull = _convex_piece(vertices)
        if hull is None:
            raise ConfigError("convex_decomposition: mesh has no convex hull with volume")
        pieces = [hull]
    return DecompositionResult(pieces=_rescale_pieces(pieces, float(target_volume)), fallback=fallback, message=message)
