"""The body that replaces a broken grain, as the breakage exchange hands it to the simulation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geometry.checks import ConfigError

__all__ = ["NewBody"]


@dataclass(kw_only=True)
class NewBody:
    """A body that replaces a broken grain (coupling breakage exchange).

    ``position`` (3,) world centre of mass (m); ``orientation`` (4,) quaternion x, y, z, w
    (body → world); either ``radius`` (sphere, m) or ``pieces`` (list of ``(vertices (n,3) m in
    the body frame about the centre of mass, faces (m,3) int)``); ``volume`` (m³);
    ``inertia_per_density`` (3×3 body frame, m⁵) — mass and inertia are ρ times these.
    ``hulls``: optional NSCD hull data of the pieces (one ``nscd.convex.ConvexHullData`` per
    piece, built from exactly these vertices with ``convex_hull_data``); None: computed at the
    next model build and cached in the body table.
    """

    position: np.ndarray
    volume: float
    inertia_per_density: np.ndarray
    orientation: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    radius: float = 0.0
    pieces: list | None = None
    hulls: list | None = None

    def __post_init__(self):
        self.position = np.asarray(self.position, dtype=np.float64).reshape(3)
        self.orientation = np.asarray(self.orientation, dtype=np.float64).reshape(4)
        self.inertia_per_density = np.asarray(self.inertia_per_density, dtype=np.float64).reshape(3, 3)
        if (self.radius > 0) == (self.pieces is not None and len(self.pieces) > 0):
            raise ConfigError("NewBody needs exactly one of radius > 0 (sphere) or pieces (convex pieces)")
        if not self.volume > 0:
            raise ConfigError(f"NewBody.volume = {self.volume!r} must be > 0 m^3")
        if self.hulls is not None and (self.pieces is None or len(self.hulls) != len(self.pieces)):
            raise ConfigError("NewBody.hulls must have one hull per piece")
