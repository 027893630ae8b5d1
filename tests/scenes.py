"""Small NSCD scenes shared by several test modules (plain functions, no fixtures)."""
from __future__ import annotations

import numpy as np

from nscd.model import BODY_FORCE_CONTROLLED, ModelBuilder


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


def fcc_packing(device, rng, n_side: int = 5, *, force_controlled_lid: bool = False):
    """Dense FCC block of 4 n_side³ spheres (1 mm, radii ±1 %, 12 neighbours inside, about
    half of them overlapping) in six kinematic walls, paper material (μ 0.3, walls 0);
    force_controlled_lid: the top wall (+z side) is force-controlled instead (1 g, moves along
    z only)."""
    R = 0.5e-3
    a = 2.0 * np.sqrt(2.0) * R
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    ijk = np.stack(np.meshgrid(*(np.arange(n_side),) * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = ((ijk[:, None, :] + base[None]) * a).reshape(-1, 3) + R
    pts += rng.uniform(-0.01 * R, 0.01 * R, size=pts.shape)
    b = ModelBuilder()
    b.add_spheres(positions=pts, radii=rng.uniform(0.99 * R, 1.01 * R, size=len(pts)), density=79500.0)
    lo, hi = pts.min(0) - 0.999 * R, pts.max(0) + 0.999 * R  # walls touch the outer layer
    for axis in range(3):
        for side, point in ((1.0, lo), (-1.0, hi)):
            nrm = np.zeros(3)
            nrm[axis] = side
            if force_controlled_lid and axis == 2 and side < 0:
                b.add_wall(point=point, normal=nrm, flags=BODY_FORCE_CONTROLLED, mass=1.0e-3, dof_mask=(0, 0, 1))
            else:
                b.add_wall(point=point, normal=nrm)
    return b.finalize(device)
