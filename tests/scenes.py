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


def recorded_triaxial_scene(name, seed, specimen, *, iterations, target_strain, **triaxial):
    """A triaxial scene (coupling.sim.scene) with friction, servo walls and contact output, at
    σ3 = 1.5 MPa and b = 0.5 (``triaxial``: more or other [triaxial] keys), ``iterations`` sweeps,
    a series row every 20 steps and a snapshot every 40; ``specimen``: its [specimen] table."""
    from coupling.sim.scene import scene_from_dict

    return scene_from_dict(
        {
            "name": name,
            "seed": seed,
            "effects": ["friction", "servo_walls", "contact_output"],
            "specimen": specimen,
            "nscd": {"iterations": iterations},
            "triaxial": {"sigma3": 1.5e6, "b": 0.5, "target_strain": target_strain, **triaxial},
            "output": {"interval_steps": 20, "snapshot_steps": 40},
        }
    )
