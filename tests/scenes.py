"""Small NSCD scenes shared by several test modules (plain functions, no fixtures)."""

from __future__ import annotations

import numpy as np

from nscd.model import ModelBuilder


def sphere_stack(device, rng, r: float = 0.001):
    """(model, centres): a 4×4×4 stack of spheres of radius r (m), 2650 kg/m³, layers 1.99 r
    apart with ±0.1 r random lateral offsets, on a floor wall at z = 0, friction 0.3 between
    spheres and none on the wall."""
    b = ModelBuilder(friction=[[0.3, 0.0], [0.0, 0.0]])
    grid = (np.arange(4) - 1.5) * 2.0 * r
    pts = np.array([[x, y, r + 1.99 * r * k] for k in range(4) for x in grid for y in grid])
    pts[:, :2] += rng.uniform(-0.1 * r, 0.1 * r, size=(len(pts), 2))
    b.add_spheres(positions=pts, radii=r, density=2650.0)
    b.add_wall(point=(0, 0, 0), normal=(0, 0, 1))
    return b.finalize(device), pts
