"""Warp kernels of fragment labelling: connected components of the intact-bond graph."""
from __future__ import annotations

import warp as wp

# forward-only kernels: no adjoint code (about half the compile time)
wp.set_module_options({"enable_backward": False})


@wp.kernel
def init_labels_kernel(
    # State out:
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
    bond_neighbor: wp.array(dtype=wp.int32),
    crushed_damage: float,
    # State in:
    bond_intact: wp.array(dtype=wp.uint8),
    damage: wp.array(dtype=wp.float32),
    # State out:
    labels: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """label_i ← min(label_i, label_j over intact bonds, label[label_i]) (min-label propagation
    plus one pointer jump). Points with damage ≥ ``crushed_damage`` (comminuted material) take
    no part: they stay single-point components (fines). Labels only decrease and stay point indices of the same component,
    so in-place races are harmless; iterate until ``changed`` stays 0."""
    i = wp.tid()
    cur = labels[i]
    m = labels[cur]
    if damage[i] < crushed_damage:
        for k in range(slot_count):
            b = k * slot_stride + i * point_stride
            j = bond_neighbor[b]
            if j >= 0 and bond_intact[b] != wp.uint8(0) and damage[j] < crushed_damage:
                m = wp.min(m, labels[j])
    if m < cur:
        wp.atomic_min(labels, i, m)
        changed[0] = 1
