"""Closed surface meshes: loading (with validation) and simple generators.

All lengths in metres. Meshes are :class:`trimesh.Trimesh` objects.
"""

from __future__ import annotations

import os

import numpy as np
import trimesh

from geometry.checks import ConfigError, check_positive, check_range

__all__ = ["load_mesh", "sphere_mesh", "box_mesh", "as_mesh"]


def load_mesh(path, *, key: str = "mesh") -> trimesh.Trimesh:
    """Load a closed surface mesh (STL, OBJ, PLY, OFF ...) from ``path``.

    Raises :class:`ConfigError` naming the file when it is missing, is a truncated binary
    STL, is not a triangle mesh, holds more than one closed surface (several bodies), is not
    watertight (every edge shared by exactly two faces), or encloses no volume. Faces are
    re-oriented outward (positive volume). A single surface that crosses itself is not
    detected.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConfigError(f"{key}: mesh file {path!r} does not exist")
    _check_binary_stl(path, key)
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many different types on bad input
        raise ConfigError(f"{key}: {path!r} could not be read as a mesh ({exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ConfigError(f"{key}: {path!r} is not a triangle mesh (no faces found)")
    mesh = loaded
    bodies = int(mesh.body_count)
    if bodies > 1:  # e.g. two overlapping cubes: their volumes add up and the convexity exceeds 1
        raise ConfigError(
            f"{key}: mesh {path!r} holds {bodies} separate surfaces (one closed surface per grain "
            "required; split it into one file per body)"
        )
    if not mesh.is_watertight:
        raise ConfigError(
            f"{key}: mesh {path!r} is not watertight (closed surface required; "
            f"{len(mesh.faces)} faces, some edges not shared by exactly two faces)"
        )
    if not mesh.is_winding_consistent:
        raise ConfigError(f"{key}: mesh {path!r} has inconsistent face winding")
    if mesh.volume < 0:
        mesh.invert()
    if not mesh.volume > 0:
        raise ConfigError(f"{key}: mesh {path!r} encloses no volume (volume = {mesh.volume!r} m^3)")
    from geometry.intersect import crossing_face_pairs

    crossing = crossing_face_pairs(mesh)
    if len(crossing):
        i, j = (int(x) for x in crossing[0])
        raise ConfigError(
            f"{key}: mesh {path!r} intersects itself ({len(crossing)} pairs of faces cross, e.g. faces "
            f"{i} and {j}); a grain needs one closed surface that does not pass through itself"
        )
    return mesh


def _check_binary_stl(path: str, key: str) -> None:
    """A binary STL (80-byte header, uint32 triangle count n, 50 bytes per triangle) must be
    84 + 50 n bytes long; a shorter one (a truncated copy) is refused naming both sizes, before
    trimesh would fall back to reading it as ASCII. ASCII STL files (starting with ``solid``
    and holding ``facet``) are left to trimesh."""
    if not path.lower().endswith(".stl"):
        return
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(84)
        if head[:5].lower() == b"solid" and b"facet" in fh.read(4096):
            return  # ASCII STL
    if size < 84:
        raise ConfigError(f"{key}: STL file {path!r} is truncated ({size} bytes, a binary STL needs at least 84)")
    n = int.from_bytes(head[80:84], "little")
    need = 84 + 50 * n
    if size < need:
        raise ConfigError(
            f"{key}: binary STL file {path!r} is truncated: its header gives {n} triangles "
            f"({need} bytes), the file has {size} bytes"
        )


def sphere_mesh(diameter: float, subdivisions: int = 3) -> trimesh.Trimesh:
    """Icosphere of the given ``diameter`` (m), centred at the origin.

    ``subdivisions`` = 3 gives 1280 faces (volume 0.4 % below the exact sphere).
    """
    check_positive("diameter", diameter)
    check_range("subdivisions", subdivisions, low=0, high=7, integer=True)
    return trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=0.5 * float(diameter))


def box_mesh(extents, *, center=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Axis-aligned box with the given ``extents`` (3,) m, centred at ``center``."""
    extents = np.asarray(extents, dtype=np.float64).reshape(3)
    for k, e in zip("xyz", extents):
        check_positive(f"extents.{k}", float(e))
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(np.asarray(center, dtype=np.float64).reshape(3))
    return mesh


def as_mesh(mesh_or_vertices_faces) -> trimesh.Trimesh:
    """Accept a Trimesh or a ``(vertices, faces)`` pair and return a Trimesh (no processing)."""
    if isinstance(mesh_or_vertices_faces, trimesh.Trimesh):
        return mesh_or_vertices_faces
    try:
        vertices, faces = mesh_or_vertices_faces
    except (TypeError, ValueError) as exc:
        raise ConfigError("mesh must be a trimesh.Trimesh or a (vertices, faces) pair") from exc
    return trimesh.Trimesh(
        vertices=np.asarray(vertices, dtype=np.float64), faces=np.asarray(faces, dtype=np.int64), process=False
    )
