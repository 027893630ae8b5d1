"""SI units of the datasets in a run's records file (the ``units`` attribute, docs/records.md).

:func:`units_of` maps a dataset path (``series/sigma1``, ``snapshots/<step>/bodies/position``,
``events/breakage/parent_volume`` ...) to its unit string: ``m``, ``m/s``, ``Pa``, ``N``,
``kg``, ``s``, ``J/m^2`` ...; ``1`` for a dimensionless ratio, ``count`` for a number of
things, ``id`` for body ids and indices, ``flag`` for 0/1 values, ``text`` for JSON or
string data. A name not in the tables gets ``unspecified`` (tests/coupling/test_run_outputs.py checks
that a run's file has none).
"""

from __future__ import annotations

__all__ = ["units_of", "UNSPECIFIED"]

UNSPECIFIED = "unspecified"

_SERIES = {
    "step": "count",
    "time": "s",
    "eps1": "1",
    "eps_v": "1",
    "eta": "1",
    "b": "1",
    "p": "Pa",
    "q": "Pa",
    "phi_m": "rad",
    "Lx": "m",
    "Ly": "m",
    "Lz": "m",
    "Z": "1",
    "Zm": "1",
    "contacts": "count",
    "particles": "count",
    "paused": "flag",
    "inertia_number": "1",
    "kinetic_energy": "J",
    "unbalanced": "1",
    "void_ratio": "1",
    "steps_averaged": "count",
    "eps_v_corrected": "1",
    "fines_volume": "m^3",
    "held": "flag",
    "held_steps": "count",
}

_SNAPSHOT = {
    "bodies": {
        "id": "id",
        "parent": "id",
        "next_id": "id",
        "generation": "count",
        "breakages": "count",
        "radius": "m",
        "position": "m",
        "orientation": "1 (quaternion x, y, z, w)",
        "velocity": "m/s",
        "angular_velocity": "rad/s",
        "mass": "kg",
        "volume": "m^3",
        "inertia": "kg m^2",
    },
    "contacts": {"body_a": "id", "body_b": "id", "point": "m", "normal": "1", "force": "N"},
    "walls": {
        "axes": "1",
        "position": "m",
        "velocity": "m/s",
        "speed": "m/s",
        "mass": "kg",
        "load": "N",
        "force_controlled": "flag",
        "body_q": "m, 1 (position, quaternion x, y, z, w)",
        "body_v": "m/s",
    },
    "clock": {"step": "count", "time": "s"},
    "solver": {"prev_impulse": "N s", "prev_separating": "flag", "table_index": "id", "table_key": "id"},
    # the solver's small arrays a checkpoint holds besides the snapshot (coupling.jobs.checkpoint)
    "solver_extra": {
        "prev_impulse": "N s",
        "prev_separating": "flag",
        "body_contact_count": "count",
        "body_dv": "m/s",
        "body_dw": "rad/s",
        "body_inv_inertia_world": "1/(kg m^2)",
        "body_inv_mass_vec": "1/kg",
        "body_light": "flag",
        "mass_ratio_max": "1",
        "residual": "m/s",
        "residual_history": "m/s",
        "solve_done": "flag",
        "solve_stats": "count, m/s (sweeps, residual)",
        "stiff_count": "count",
    },
}

#: datasets directly in a snapshot group (``snapshots/<step>/<name>``)
_SNAPSHOT_TOP = {"record_position": "text"}

_SHAPES_M = {"vertices", "hull_vertices", "hull_centroid", "hull_bounding_radius"}
_SHAPES_M3 = {"hull_volume", "hull_source_hull_volume"}

_EVENTS = {
    "step": "count",
    "time": "s",
    "strain": "1",
    "grains": "count",
    "candidates": "count",
    "broken": "count",
    "children": "id",
    "system_unbalanced": "1",
    "pd_points": "count",
    "pd_iterations": "count",
    "pd_time": "s",
    "pd_activity": "1",
    "max_load_ratio": "1",
    "parent": "id",
    "parent_volume": "m^3",
    "parent_diameter": "m",
    "parent_gc": "J/m^2",
    "max_contact_force": "N",
    "crushing_force": "N",
    "load_factor": "1",
    "n_children": "count",
    "child_volumes": "m^3",
    "child_geometric_volumes": "m^3",
    "child_gc": "J/m^2",
    "child_compound": "flag",
    "child_pieces": "count",
    "child_convexity": "1",
    "child_shrink": "1",
    "volume_gap": "m^3",
    "fines_volume": "m^3",
    "fines_count": "count",
    "fines_mass": "kg",
    "pd_spacing": "m",
    "pd_load_steps": "count",
    "pd_broken_bonds": "count",
    "pd_batch_grains": "count",
    "pd_batch_time": "s",
}

_HOOKS = {
    "gc_ids": "id",
    "gc_values": "J/m^2",
    "timings": "s",
    "fines_volume": "m^3",
    "fines_mass": "kg",
    "volume_gap": "m^3",
}


def _series_unit(name: str) -> str:
    if name in _SERIES:
        return _SERIES[name]
    if name.startswith("sigma"):
        return "Pa"
    return UNSPECIFIED


def units_of(path: str) -> str:
    """The unit of the records dataset at ``path`` (relative to the file root, no leading ``/``)."""
    parts = [p for p in str(path).strip("/").split("/") if p]
    if not parts:
        return UNSPECIFIED
    name = parts[-1]
    if parts[0] == "series" and len(parts) == 2:
        return _series_unit(name)
    if parts[0] == "events" and len(parts) == 3:
        if name.startswith(("pd_time_", "time_")):
            return "s"
        return _EVENTS.get(name, UNSPECIFIED)
    if parts[0] == "snapshots" and len(parts) == 3:
        return _SNAPSHOT_TOP.get(name, UNSPECIFIED)
    if parts[0] == "snapshots" and len(parts) >= 4:
        group = parts[2]
        if group == "shapes":
            if name in _SHAPES_M:
                return "m"
            if name in _SHAPES_M3:
                return "m^3"
            if name == "hull_face_planes":
                return "1, m (unit normal, offset)"
            return "id"  # starts, counts and vertex/face indices into the tables
        if group == "hooks":
            if name.endswith("_json") or name.endswith("_names"):
                return "text"
            return _HOOKS.get(name, UNSPECIFIED)
        return _SNAPSHOT.get(group, {}).get(name, UNSPECIFIED)
    return UNSPECIFIED
