"""Warp kernels of fragment labelling: connected components of the intact-bond graph."""

from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.kernel
def init_labels_kernel(
    # Data out:
    labels: wp.array(dtype=wp.int32),
):
    """label_i = i."""
    i = wp.tid()
    labels[i] = i


@wp.kernel
def propagate_labels_kernel(
    # Model:
    slot_stride: int,
    point_stride: int,
    slot_count: int,
    point_grain: wp.array(dtype=wp.int32),
    bond_neighbor: wp.array(dtype=wp.int32),
    grain_selected: wp.array(dtype=wp.int32),
    crushed_damage: float,
    # Data in:
    bond_intact: wp.array(dtype=wp.uint8),
    damage: wp.array(dtype=wp.float32),
    sweep: int,
    # Data out:
    labels: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """label_i ← min(label_i, label_j over intact bonds, label[label_i]) (min-label propagation
    plus one pointer jump), and the old label's point takes the new label too (hooking: the
    points that point at it follow at their next jump, so a label crosses a component in a few
    sweeps). Sweep ``sweep`` of a block sets ``changed[sweep]`` when a label fell; it does nothing
    when sweep ``sweep − 1`` changed nothing (``changed[0]`` = 1 starts a block): the last sweeps
    of a block that converged early cost one read a thread. Points with damage ≥ ``crushed_damage`` (comminuted material) take
    no part: they stay single-point components (fines); with ``crushed_damage`` ≥ 1 (off) only a
    point with every bond broken has damage 1, and it is cut off by its bonds anyway, so the
    neighbours' damage is not read. Labels only decrease and stay point indices of the same component,
    so in-place races are harmless; iterate until ``changed`` stays 0. Only the points of grains
    with ``grain_selected`` ≠ 0 take part (bonds never cross grains)."""
    i = wp.tid()
    if changed[sweep - 1] == 0:
        return
    if grain_selected[point_grain[i]] == 0:
        return
    cur = labels[i]
    m = labels[cur]
    read_damage = crushed_damage < 1.0
    if damage[i] < crushed_damage:
        for k in range(slot_count):
            b = k * slot_stride + i * point_stride
            j = bond_neighbor[b]
            if j >= 0:
                if bond_intact[b] != wp.uint8(0):
                    linked = True
                    if read_damage:
                        linked = damage[j] < crushed_damage
                    if linked:
                        m = wp.min(m, labels[j])
    if m < cur:
        wp.atomic_min(labels, i, m)
        wp.atomic_min(labels, cur, m)  # cur, m: points of i's component, so labels stay in it
        changed[sweep] = 1


@wp.kernel
def component_size_kernel(
    # Model:
    point_grain: wp.array(dtype=wp.int32),
    grain_selected: wp.array(dtype=wp.int32),
    # Data in:
    labels: wp.array(dtype=wp.int32),
    # Data out:
    component_size: wp.array(dtype=wp.int32),
):
    """component_size[c] = number of points labelled c (points of the selected grains)."""
    i = wp.tid()
    if grain_selected[point_grain[i]] != 0:
        wp.atomic_add(component_size, labels[i], 1)


@wp.kernel
def component_major_kernel(
    # Model:
    point_grain: wp.array(dtype=wp.int32),
    grain_selected: wp.array(dtype=wp.int32),
    grain_major_size: wp.array(dtype=wp.int32),
    # Data in:
    labels: wp.array(dtype=wp.int32),
    component_size: wp.array(dtype=wp.int32),
    # Data out:
    point_major: wp.array(dtype=wp.uint8),
    grain_major_count: wp.array(dtype=wp.int32),
    grain_minor_points: wp.array(dtype=wp.int32),
):
    """A component is major when it has ≥ ``grain_major_size[g]`` points (= fines_fraction of
    the grain's points: one volume h³ per point of a grain). Per point: in a major component
    or not; per grain: the number of major components (counted at their root, label_i = i)
    and of points outside them."""
    i = wp.tid()
    g = point_grain[i]
    if grain_selected[g] == 0:
        return
    lab = labels[i]
    major = component_size[lab] >= grain_major_size[g]
    if major:
        point_major[i] = wp.uint8(1)
        if lab == i:
            wp.atomic_add(grain_major_count, g, 1)
    else:
        point_major[i] = wp.uint8(0)
        wp.atomic_add(grain_minor_points, g, 1)
