"""HDF5 run records: scene config, time series, body snapshots, contacts, events.

Layout (docs/records.md):

- ``/`` attrs: ``format`` = "pdnscd-records-1", ``scene_json`` (the full scene), ``created``.
- ``/series/<name>``: one growable float64 dataset per measured quantity, one row per
  output interval (``step`` and ``time`` included).
- ``/snapshots/<step:010d>/``: everything needed to restart and to draw the bodies:
  ``bodies/{id, parent, generation, radius, position, orientation, velocity,
  angular_velocity, mass, volume, inertia}``, convex pieces ``shapes/{piece_body,
  vertex_start, vertex_count, vertices, face_start, face_count, faces}`` (body frame,
  face indices local to their piece), their cached NSCD hull data ``shapes/{hull_piece,
  hull_vertex_start, hull_vertex_count, hull_vertices, hull_face_start, hull_face_count,
  hull_face_planes, hull_face_vertex_start, hull_face_vertex_count, hull_loop_start,
  hull_loop_count, hull_face_vertices, hull_edge_start, hull_edge_count, hull_edges,
  hull_volume, hull_centroid, hull_bounding_radius, hull_source_hull_volume}`` (when cached;
  a restart reuses it instead of recomputing), ``walls/{position, velocity}``, ``contacts/{body_a,
  body_b, point, normal, force}`` (body ids, with "contact_output"), ``solver/*`` (warm
  start), attrs ``step``, ``time``, ``series_rows`` and the protocol state (``protocol_json``).
- ``/events/<table>/<column>``: growable tables filled by the coupling (breakage events).
- every dataset has a ``units`` attribute (:func:`coupling.io.units.units_of`: ``m``, ``Pa``,
  ``1`` for ratios, ``count``, ``id``, ``flag``, ``text`` ...).

The file is flushed after every write, so a crash loses at most the last output interval.
Every chunked dataset (series, event columns, snapshot arrays) carries the HDF5 fletcher32
checksum filter: a damaged chunk is reported (:class:`RecordsError`, naming the file) instead
of being read back silently. Files that are not HDF5, truncated or otherwise unreadable are
reported the same way (docs/run_directory.md).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from coupling.io.units import units_of
from geometry.checks import ConfigError

__all__ = [
    "RecordsWriter",
    "RecordsError",
    "open_h5",
    "read_series",
    "read_events",
    "list_snapshots",
    "read_snapshot",
    "read_scene_dict",
    "verify_records",
    "record_position",
    "FORMAT",
    "SNAPSHOT_POSITION",
]

FORMAT = "pdnscd-records-1"

#: dataset in each snapshot group: the records position (:func:`record_position`,
#: JSON) right after the snapshot was written; a resume from the snapshot rewinds to it
SNAPSHOT_POSITION = "record_position"


class RecordsError(ConfigError):
    """A records (or other run) HDF5 file is missing, unreadable, truncated or damaged.

    A ``ConfigError`` whose message is one line naming the file (the CLI prints it, exit 2)."""


def _reason(exc: BaseException) -> str:
    """The first line of an h5py/OS error, without its error-stack noise."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.replace("Unable to synchronously open file", "cannot open").replace(
        "Unable to open file", "cannot open"
    )


def open_h5(path: str | Path, mode: str = "r", *, what: str = "records file"):
    """``h5py.File(path, mode)``; an unreadable file raises :class:`RecordsError` naming it."""
    import h5py

    path = Path(path)
    if mode in ("r", "r+", "a") and not path.is_file() and mode != "a":
        raise RecordsError(f"{what} {path} does not exist")
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        size = path.stat().st_size if path.is_file() else 0
        hint = "empty (0 bytes)" if path.is_file() and size == 0 else f"not a readable HDF5 file ({_reason(exc)})"
        raise RecordsError(f"{what} {path} is {hint}") from None


def _create(group, name, **kw):
    """``group.create_dataset`` with the fletcher32 checksum on every dataset that can carry it
    (chunked, non-empty, not a string scalar)."""
    data = kw.get("data")
    arr = None if data is None else np.asarray(data)
    scalar = arr is not None and arr.ndim == 0
    empty = arr is not None and arr.size == 0
    dtype = np.dtype(kw["dtype"]) if kw.get("dtype") is not None else (arr.dtype if arr is not None else None)
    if not scalar and not empty and (dtype is None or dtype.kind not in "OSUV"):
        kw.setdefault("fletcher32", True)
        if kw.get("chunks") is None and kw.get("maxshape") is None:
            kw["chunks"] = True
    return group.create_dataset(name, **kw)


def _snap_name(step: int) -> str:
    return f"{int(step):010d}"


class RecordsWriter:
    """Writes one run's records file; ``mode="w"`` new, ``"a"`` append (resume)."""

    def __init__(self, path: str | Path, *, mode: str = "w", scene_dict: dict | None = None):

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.h5 = open_h5(self.path, mode)
        if mode == "w":
            self.h5.attrs["format"] = FORMAT
            self.h5.attrs["created"] = time.time()
            if scene_dict is not None:
                self.h5.attrs["scene_json"] = json.dumps(scene_dict)
            for g in ("series", "snapshots", "events"):
                self.h5.require_group(g)
            self.h5.flush()
        elif self.h5.attrs.get("format") != FORMAT or not all(g in self.h5 for g in ("series", "snapshots", "events")):
            self.h5.close()
            raise RecordsError(f"records file {self.path} is not a complete pdnscd records file ({FORMAT})")

    # -- time series
    def series_rows(self) -> int:
        """Rows written so far (length of ``/series/step``)."""
        g = self.h5["series"]
        return int(g["step"].shape[0]) if "step" in g else 0

    def append_series(self, row: dict) -> None:
        """Append one row (dict name → float) to ``/series``; new names are back-filled with NaN."""
        g = self.h5["series"]
        n = self.series_rows()
        for name, value in row.items():
            if name not in g:
                ds = _create(g, name, shape=(n,), maxshape=(None,), dtype="f8", chunks=(256,), fillvalue=np.nan)
                ds.attrs["units"] = units_of(f"series/{name}")
            ds = g[name]
            ds.resize(n + 1, axis=0)
            ds[n] = float(value)
        for name in g:
            if name not in row and g[name].shape[0] == n:
                g[name].resize(n + 1, axis=0)
                g[name][n] = np.nan
        self.h5.flush()

    def truncate_series(self, rows: int) -> None:
        """Cut every series back to ``rows`` rows (resume from a snapshot)."""
        g = self.h5["series"]
        for name in g:
            if g[name].shape[0] > rows:
                g[name].resize(rows, axis=0)
        self.h5.flush()

    # -- snapshots
    def write_snapshot(self, step: int, data: dict, *, attrs: dict | None = None) -> str:
        """Write ``data`` (nested dict of arrays) as ``/snapshots/<step>``; returns the group path."""
        g = self.h5["snapshots"]
        name = _snap_name(step)
        if name in g:
            del g[name]
        sg = g.create_group(name)

        def put(group, d):
            for k, v in d.items():
                if isinstance(v, dict):
                    put(group.create_group(k), v)
                else:
                    arr = np.asarray(v)
                    ds = _create(group, k, data=arr, compression="gzip" if arr.size > 4096 else None)
                    ds.attrs["units"] = units_of(ds.name)

        put(sg, data)
        sg.attrs["step"] = int(step)
        sg.attrs["series_rows"] = self.series_rows()
        for k, v in (attrs or {}).items():
            sg.attrs[k] = v
        # the records position with this snapshot in place (resume from the snapshot rewinds to it;
        # the position dataset itself is listed so that a rewind keeps it)
        pos = record_position(self.h5)
        pos["groups"][sg.name] = sorted([*pos["groups"].get(sg.name, []), SNAPSHOT_POSITION])
        ds = sg.create_dataset(SNAPSHOT_POSITION, data=np.bytes_(json.dumps(pos)))
        ds.attrs["units"] = units_of(ds.name)
        self.h5.flush()
        return sg.name

    def delete_snapshots_after(self, step: int) -> None:
        """Remove snapshots later than ``step`` (resume)."""
        g = self.h5["snapshots"]
        for name in list(g):
            if int(name) > step:
                del g[name]
        self.h5.flush()

    # -- events (filled by the coupling)
    def append_event(self, table: str, row: dict) -> None:
        """Append one row to ``/events/<table>``: scalars as float64/int64 columns, arrays and
        lists as JSON text (``str`` columns)."""
        import h5py

        g = self.h5["events"].require_group(table)
        n = int(g.attrs.get("rows", 0))
        for col, value in row.items():
            if isinstance(value, (bool, int, np.integer)):
                dtype, v = "i8", int(value)
            elif isinstance(value, (float, np.floating)):
                dtype, v = "f8", float(value)
            else:
                dtype, v = (
                    h5py.string_dtype(),
                    json.dumps(np.asarray(value).tolist() if hasattr(value, "shape") else value),
                )
            if col not in g:
                ds = _create(g, col, shape=(n,), maxshape=(None,), dtype=dtype, chunks=(64,))
                ds.attrs["units"] = units_of(f"events/{table}/{col}")
            ds = g[col]
            ds.resize(n + 1, axis=0)
            ds[n] = v
        g.attrs["rows"] = n + 1
        self.h5.flush()

    def flush(self) -> None:
        self.h5.flush()

    def close(self) -> None:
        if self.h5.id.valid:
            self.h5.flush()
            self.h5.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def verify_records(h5, path) -> None:
    """Read every ``/series`` and ``/events`` dataset of an open records file (their fletcher32
    checksums are checked on read); a damaged one raises :class:`RecordsError` naming it."""
    import h5py

    for top in ("series", "events"):
        if top not in h5:
            continue
        names = []
        h5[top].visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        for n in names:
            try:
                h5[top][n][()]
            except (OSError, RuntimeError) as exc:
                raise RecordsError(f"records file {path}: /{top}/{n} is damaged ({_reason(exc)})") from None


def read_scene_dict(path: str | Path) -> dict:
    """The scene dict stored in a records file."""
    with open_h5(path) as f:
        if "scene_json" not in f.attrs:
            raise RecordsError(f"records file {path} holds no scene (attribute scene_json)")
        return json.loads(f.attrs["scene_json"])


def read_series(path: str | Path) -> dict:
    """All ``/series`` datasets of a records file as numpy arrays."""
    with open_h5(path) as f:
        try:
            return {k: f["series"][k][()] for k in f["series"]}
        except (OSError, KeyError) as exc:
            raise RecordsError(f"records file {path}: /series is damaged ({_reason(exc)})") from None


def read_events(path: str | Path, table: str) -> dict:
    """One ``/events/<table>`` of a records file as ``{column: array}`` (its first ``rows``
    rows; JSON text columns decoded to lists). An absent table gives ``{}``."""
    with open_h5(path) as f:
        if "events" not in f or table not in f["events"]:
            return {}
        g = f["events"][table]
        n = int(g.attrs.get("rows", 0))
        out = {}
        for col in g:
            v = g[col][:n]
            if v.dtype.kind in "OS":
                v = [json.loads(x.decode() if isinstance(x, bytes) else x) for x in v]
            out[col] = v
        return out


def list_snapshots(path: str | Path) -> list[int]:
    """Steps of the snapshots in a records file, ascending."""
    with open_h5(path) as f:
        return sorted(int(k) for k in f["snapshots"])


def read_snapshot(path: str | Path, step: int | None = None, *, h5=None) -> dict:
    """A snapshot as a nested dict (arrays) plus ``"attrs"``; ``step=None``: the latest.
    ``h5``: an open file to read from instead of opening ``path``. A damaged snapshot (a
    checksum or read failure) raises :class:`RecordsError` naming the file and the step."""
    import h5py

    f = open_h5(path) if h5 is None else h5
    try:
        g = f["snapshots"]
        names = sorted(g, key=int)
        if not names:
            raise ValueError(f"{path} has no snapshots")
        name = names[-1] if step is None else _snap_name(step)
        if name not in g:
            raise ValueError(f"{path} has no snapshot at step {step}; steps: {[int(n) for n in names]}")

        def get(group):
            out = {}
            for k, v in group.items():
                out[k] = get(v) if isinstance(v, h5py.Group) else v[()]
            return out

        try:
            d = get(g[name])
        except (OSError, KeyError, RuntimeError) as exc:
            raise RecordsError(
                f"records file {path}: snapshot at step {int(name)} is damaged ({_reason(exc)})"
            ) from None
        d["attrs"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in g[name].attrs.items()}
        return d
    finally:
        if h5 is None:
            f.close()


def record_position(h5, *, depth: int = 2) -> dict:
    """Lengths of growable datasets, member names and numeric attributes of groups, down to
    group depth ``depth`` (root 0, ``/events`` 1, ``/events/breakage`` 2) of an open HDF5 file.

    Deeper objects are taken as written once (a snapshot's arrays): a snapshot created after
    the position goes as a whole. Growable datasets are looked for one level below the
    deepest listed groups (``/events/breakage/step``).
    """
    import h5py

    lengths: dict[str, int] = {}
    groups: dict[str, list[str]] = {}
    counters: dict[str, dict[str, float | int]] = {}

    def numeric_attrs(obj):
        out = {}
        for k, v in obj.attrs.items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                out[k] = v.item() if hasattr(v, "item") else v
        return out

    def visit(g, path: str, level: int):
        names = sorted(g.keys())
        groups[path or "/"] = names
        a = numeric_attrs(g) if path else {}
        if a:
            counters[path] = a
        for name in names:
            link = g.get(name, getclass=True)
            full = f"{path}/{name}"
            if link is h5py.Dataset:
                ds = g[name]
                if ds.maxshape and ds.maxshape[0] is None:
                    lengths[full] = int(ds.shape[0])
            elif link is h5py.Group and level < depth:
                visit(g[name], full, level + 1)

    visit(h5, "", 0)
    return {"lengths": lengths, "groups": groups, "group_attrs": counters, "depth": depth}
