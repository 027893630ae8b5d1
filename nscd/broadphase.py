"""Broad phase: candidate shape pairs from bounding spheres on a uniform hash grid.

Non-plane shapes go into a ``wp.HashGrid`` (cell = 2 r_max + margin); each shape queries
its neighbourhood (linear in the number of shapes for bounded size ratios) and keeps pairs
with |c_a − c_b| < r_a + r_b + margin + s_a + s_b, a < b, where s = h(|v| + |ω| r) is how
far a shape can move in the coming step (speculative margin against tunnelling; h = 0 when
the caller gives no dt). Planes (walls, a handful) are tested against every shape
separately: (c − p0)·n < r + margin + s + s_plane. Shapes of one body and pairs of two
non-dynamic bodies are skipped. Pairs go to a fixed-capacity buffer ``pair_shape`` (vec2i)
with ``pair_count`` and a sticky ``pair_overflow`` flag.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from geometry.checks import check_range
from nscd import broadphase_kernels as K
from nscd.contacts import ContactOverflowError

__all__ = ["BroadPhaseGrid", "PairOverflowError"]


def shape_data(model):
    """The model's shape arrays as one kernel argument (``broadphase_kernels.ShapeData``)."""
    shapes = K.ShapeData()
    for name in ("shape_body", "shape_type", "shape_transform", "shape_radius", "body_flags"):
        setattr(shapes, name, getattr(model, name))
    return shapes


class PairOverflowError(ContactOverflowError):
    """More candidate pairs than ``pair_capacity``."""


class BroadPhaseGrid:
    """Hash-grid broad phase for one model (buffers allocated once)."""

    def __init__(self, model, *, pair_capacity: int, margin: float, grid_dim: int | None = None):
        check_range("broadphase.pair_capacity", pair_capacity, low=1, integer=True)
        check_range("broadphase.margin", margin, low=0.0)
        if grid_dim is None:  # hash table of about 2 cells per shape (a cleared table costs dim³)
            grid_dim = int(np.clip(np.ceil((2.0 * max(model.shape_count, 1)) ** (1.0 / 3.0)), 4, 128))
        check_range("broadphase.grid_dim", grid_dim, low=1, high=1024, integer=True)
        self.model = model
        self.margin = float(margin)
        self.pair_capacity = int(pair_capacity)
        d = model.device
        S = max(model.shape_count, 1)
        self.shape_world_q = wp.zeros(S, dtype=wp.transform, device=d)
        self.shape_center = wp.zeros(S, dtype=wp.vec3, device=d)
        self.shape_sweep = wp.zeros(S, dtype=wp.float32, device=d)
        self.sweep_max = wp.zeros(1, dtype=wp.float32, device=d)
        self.pair_shape = wp.zeros(self.pair_capacity, dtype=wp.vec2i, device=d)
        self.pair_count = wp.zeros(1, dtype=wp.int32, device=d)
        self.pair_overflow = wp.zeros(1, dtype=wp.int32, device=d)
        self.grid = wp.HashGrid(grid_dim, grid_dim, grid_dim, device=d)
        self.cell_size = max(2.0 * model.max_shape_radius + self.margin, 1e-12)
        #: the model's shapes and the arrays above as kernel arguments (broadphase_kernels.ShapeData,
        #: BroadPhaseData)
        self.shapes = shape_data(model)
        self.data = K.BroadPhaseData()
        self.data.pair_capacity = self.pair_capacity
        for name in (
            "shape_world_q",
            "shape_center",
            "shape_sweep",
            "sweep_max",
            "pair_shape",
            "pair_count",
            "pair_overflow",
        ):
            setattr(self.data, name, getattr(self, name))

    def launches(self, state, dt: float, launch) -> list:
        """The broad phase of ``state`` as a list of calls (``launch(kernel, dim, inputs,
        outputs)`` makes each kernel's; the pair count and largest sweep are cleared first):
        shape poses and sweeps, the grid build, grid pairs, plane pairs."""
        m = self.model
        ops = [self.pair_count.zero_, self.sweep_max.zero_]
        if m.shape_count == 0:
            return ops
        ops.append(
            launch(
                K.shape_world_kernel,
                m.shape_count,
                [self.shapes, float(dt), state.body_q, state.body_v, state.body_w],
                [self.data],
            )
        )
        n_planes = len(m.plane_shapes_np)
        if m.shape_count > n_planes:
            ops.append(lambda: self.grid.build(self.shape_center, self.cell_size))
            ops.append(
                launch(
                    K.grid_pairs_kernel,
                    m.shape_count,
                    [self.grid.id, self.shapes, float(m.max_shape_radius), self.margin],
                    [self.data],
                )
            )
        if n_planes:
            ops.append(
                launch(
                    K.plane_pairs_kernel,
                    (m.shape_count, n_planes),
                    [m.plane_shapes, self.shapes, self.margin],
                    [self.data],
                )
            )
        return ops

    def find_pairs(self, state, dt: float = 0.0) -> None:
        """Fill ``pair_shape``/``pair_count`` for ``state`` (device only, no host sync);
        ``dt`` (s) widens each shape by its sweep h(|v| + |ω| r) (0: margin only)."""
        d = self.model.device

        def launch(kernel, dim, inputs, outputs):
            return lambda: wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=d)

        for op in self.launches(state, dt, launch):
            op()

    def check_overflow(self) -> None:
        """Raise :class:`PairOverflowError` when the pair buffer overflowed (host sync)."""
        if int(self.pair_overflow.numpy()[0]):
            raise PairOverflowError(
                f"broad-phase pair buffer overflow: {int(self.pair_count.numpy()[0])} pairs found, "
                f"capacity is {self.pair_capacity}; raise pair_capacity (CollisionPipeline(pair_capacity=...))"
            )

    def pairs(self) -> np.ndarray:
        """Host copy of the valid pairs, (n, 2) int32."""
        n = min(int(self.pair_count.numpy()[0]), self.pair_capacity)
        return self.pair_shape.numpy()[:n].copy()
