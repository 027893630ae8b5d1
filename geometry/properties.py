"""Mass properties and shape measures of closed meshes and point sets.

Paper quantities: sphericity Ψ = (36πV²)^(1/3)/A (eq. 13), equivalent diameter
d_eq = (6V/π)^(1/3), convexity V/V_hull, and the size by principal axis used for the PSD.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from geometry.checks import ConfigError
from geometry.mesh import as_mesh

__all__ = [
    "MassProperties",
    "mass_properties",
    "sphericity",
    "equivalent_diameter",
    "principal_sizes",
    "sieve_size",
    "convexity",
    "shape_measures",
]


@dataclass(kw_only=True, frozen=True)
class MassProperties:
    """Mass properties of a closed body at unit density.

    ``inertia`` is the inertia tensor about the centroid per unit density (m⁵):
    I = ∫ (|r|² 1 − r rᵀ) dV with r = x − centroid. Multiply by ρ for kg·m².
    ``principal_moments`` (ascending) and ``principal_axes`` (columns, right-handed) satisfy
    ``inertia = axes @ diag(moments) @ axes.T``.
    """

    volume: float  #: m³
    area: float  #: m²
    centroid: np.ndarray  #: (3,) m
    inertia: np.ndarray  #: (3, 3) m⁵, about the centroid, per unit density
    principal_moments: np.ndarray  #: (3,) m⁵, ascending
    principal_axes: np.ndarray  #: (3, 3), column k is the axis of principal_moments[k]


def _principal(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of a symmetric 3×3 tensor; ascending values, right-handed axes."""
    sym = 0.5 * (inertia + inertia.T)
    moments, axes = np.linalg.eigh(sym)
    if np.linalg.det(axes) < 0:
        axes[:, 2] = -axes[:, 2]
    return moments, axes


def mass_properties(mesh_or_vertices_faces) -> MassProperties:
    """Volume, area, centroid and inertia (per unit density) of a closed triangle mesh.

    Exact for the polyhedron (divergence theorem over signed tetrahedra). Accepts a
    :class:`trimesh.Trimesh` or a ``(vertices, faces)`` pair; outward-facing faces expected
    (an inside-out mesh is handled by flipping the sign).
    """
    mesh = as_mesh(mesh_or_vertices_faces)
    tris = np.asarray(mesh.triangles, dtype=np.float64)
    if len(tris) == 0:
        raise ConfigError("mass_properties: mesh has no faces")
    props = trimesh.triangles.mass_properties(tris, density=1.0, skip_inertia=False)
    volume = float(props["volume"])
    if volume < 0:  # inside-out
        props = trimesh.triangles.mass_properties(tris[:, ::-1], density=1.0, skip_inertia=False)
        volume = float(props["volume"])
    if not volume > 0:
        raise ConfigError(f"mass_properties: mesh encloses no volume (volume = {volume!r} m^3)")
    inertia = np.asarray(props["inertia"], dtype=np.float64)
    moments, axes = _principal(inertia)
    area = float(trimesh.triangles.area(tris).sum())
    return MassProperties(
        volume=volume,
        area=area,
        centroid=np.asarray(props["center_mass"], dtype=np.float64),
        inertia=inertia,
        principal_moments=moments,
        principal_axes=axes,
    )


def sphericity(volume: float, area: float) -> float:
    """Sphericity Ψ = (36π V²)^(1/3) / A (eq. 13); 1 for a sphere, 0.806 for a cube."""
    if not (volume > 0 and area > 0):
        raise ConfigError(f"sphericity: volume and area must be > 0, got V={volume!r}, A={area!r}")
    return float((36.0 * np.pi * volume * volume) ** (1.0 / 3.0) / area)


def equivalent_diameter(volume: float) -> float:
    """Diameter of the sphere of the same volume, d_eq = (6V/π)^(1/3) (m)."""
    if not volume > 0:
        raise ConfigError(f"equivalent_diameter: volume must be > 0, got {volume!r}")
    return float((6.0 * volume / np.pi) ** (1.0 / 3.0))


def _points_and_axes(points_or_mesh):
    if isinstance(points_or_mesh, trimesh.Trimesh):
        mp = mass_properties(points_or_mesh)
        return np.asarray(points_or_mesh.vertices, dtype=np.float64), mp.principal_axes
    pts = np.asarray(points_or_mesh, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ConfigError("principal_sizes: empty point set")
    r = pts - pts.mean(axis=0)
    # inertia of equal point masses: Σ (|r|² 1 − r rᵀ)
    inertia = np.eye(3) * np.einsum("ij,ij->", r, r) - r.T @ r
    _, axes = _principal(inertia)
    return pts, axes


def principal_sizes(points_or_mesh, *, cell_size: float = 0.0) -> np.ndarray:
    """Extents (3,) m of a body along its principal axes of inertia, largest first.

    For a mesh the axes come from :func:`mass_properties` and the extents from its vertices;
    for a point set (n, 3) from the inertia of equal point masses. ``cell_size`` (e.g. the PD
    lattice spacing h) is added to each extent so that a point set counts the cells around
    its points (n points in a row of spacing h span n·h).

    The paper's PSD uses the size by principal axis; "the" size of a grain is the
    *intermediate* extent ``principal_sizes(...)[1]`` (what a square-mesh sieve measures),
    see :func:`sieve_size`.
    """
    pts, axes = _points_and_axes(points_or_mesh)
    proj = pts @ axes
    ext = proj.max(axis=0) - proj.min(axis=0) + float(cell_size)
    return np.sort(ext)[::-1].copy()


def sieve_size(points_or_mesh, *, cell_size: float = 0.0) -> float:
    """The grain size for the PSD: intermediate principal extent (m), like a sieve."""
    return float(principal_sizes(points_or_mesh, cell_size=cell_size)[1])


def convexity(mesh) -> float:
    """Convexity V / V_hull of a closed mesh (1 for a convex body)."""
    mesh = as_mesh(mesh)
    v = mass_properties(mesh).volume
    hull = mesh.convex_hull
    return float(v / abs(hull.volume))


def shape_measures(mesh) -> dict:
    """Shape measures of a closed mesh, the ``pdnscd shape --json`` keys.

    Returns ``volume`` (m³), ``area`` (m²), ``sphericity`` (eq. 13), ``convexity`` (V/V_hull),
    ``equivalent_diameter`` (m) and ``principal_sizes`` (list of 3 extents, m, largest first).
    """
    mesh = as_mesh(mesh)
    mp = mass_properties(mesh)
    return {
        "volume": mp.volume,
        "area": mp.area,
        "sphericity": sphericity(mp.volume, mp.area),
        "convexity": float(mp.volume / abs(mesh.convex_hull.volume)),
        "equivalent_diameter": equivalent_diameter(mp.volume),
        "principal_sizes": [float(x) for x in principal_sizes(mesh)],
    }
