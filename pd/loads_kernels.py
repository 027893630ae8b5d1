"""Warp kernels of pd.loads: force densities composed on the device."""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code
wp.set_module_options({"enable_backward": False})


@wp.struct
class PlatenData:
    """The platens of a :class:`pd.loads.PlatenLoad` as one kernel argument (built once with it):
    per grain active flag, top and bottom platen height at the start of the step (m), this
    step's travel (m) and stiffness k_p (N/m; 0 = rigid), per point the contact-patch gaps (m)."""

    active: wp.array(dtype=wp.int32)
    top0: wp.array(dtype=wp.float32)
    bottom0: wp.array(dtype=wp.float32)
    step: wp.array(dtype=wp.float32)
    stiffness: wp.array(dtype=wp.float32)
    gap_top: wp.array(dtype=wp.float32)
    gap_bottom: wp.array(dtype=wp.float32)


@wp.struct
class PointForceData:
    """The point forces of a :class:`pd.loads.PointForceLoad` as one kernel argument (built once
    with it): per point the force density b_i (N/m³), per grain the ramp b(ramp) = (s0_g +
    ramp · ds_g) b_i."""

    force: wp.array(dtype=wp.vec3)
    scale0: wp.array(dtype=wp.float32)
    dscale: wp.array(dtype=wp.float32)


@wp.func
def load_scale(forces: PointForceData, g: int, ramp: float):
    """s0_g + ramp · ds_g: the factor on grain g's point force densities at ``ramp``."""
    return forces.scale0[g] + ramp * forces.dscale[g]


@wp.kernel
def set_point_values_kernel(
    # Data in:
    rows: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.vec3d),
    # Data out:
    dst: wp.array(dtype=wp.vec3d),
):
    """dst[rows[k]] = values[k] (rows distinct)."""
    k = wp.tid()
    dst[rows[k]] = values[k]


@wp.kernel
def compose_density_kernel(
    # Model:
    point_grain: wp.array(dtype=wp.int32),
    point_x: wp.array(dtype=wp.vec3),
    # Data in:
    grain_selected: wp.array(dtype=wp.int32),
    grain_affine: wp.array(dtype=wp.float64, ndim=2),  # (G, 12): A_g (3, 4) row after row
    point_off: wp.array(dtype=wp.uint8),
    contact: wp.array(dtype=wp.vec3d),
    # Data out:
    force: wp.array(dtype=wp.vec3),
):
    """b_i = c_i + A_g (x_i, 1) (N/m³) on the points of the selected grains with point_off_i = 0,
    0 on those with point_off_i ≠ 0 (float64 sums, stored as float32)."""
    i = wp.tid()
    g = point_grain[i]
    if grain_selected[g] == 0:
        return
    if point_off[i] != wp.uint8(0):
        force[i] = wp.vec3(0.0, 0.0, 0.0)
        return
    x = point_x[i]
    x0 = wp.float64(x[0])
    x1 = wp.float64(x[1])
    x2 = wp.float64(x[2])
    c = contact[i]
    bx = grain_affine[g, 0] * x0 + grain_affine[g, 1] * x1 + grain_affine[g, 2] * x2 + grain_affine[g, 3] + c[0]
    by = grain_affine[g, 4] * x0 + grain_affine[g, 5] * x1 + grain_affine[g, 6] * x2 + grain_affine[g, 7] + c[1]
    bz = grain_affine[g, 8] * x0 + grain_affine[g, 9] * x1 + grain_affine[g, 10] * x2 + grain_affine[g, 11] + c[2]
    force[i] = wp.vec3(wp.float32(bx), wp.float32(by), wp.float32(bz))
