"""Per-step state of the rigid bodies (device arrays).

``body_q`` pose (wp.transform: position m, quaternion x, y, z, w), ``body_v`` linear velocity
of the centre of mass (m/s, world), ``body_w`` angular velocity (rad/s, world), ``body_f``
applied force (N, world) and ``body_torque`` applied torque (N·m, world). Kinematic bodies move
with the ``body_v``/``body_w`` set here (prescribed); force-controlled bodies feel ``body_f``.
"""

from __future__ import annotations

import warp as wp

__all__ = ["State"]


class State:
    """Body poses, velocities and applied loads on the model's device."""

    def __init__(self, *, body_count: int, device):
        self.body_count = body_count
        self.device = wp.get_device(device)
        self.body_q = wp.zeros(body_count, dtype=wp.transform, device=device)
        self.body_v = wp.zeros(body_count, dtype=wp.vec3, device=device)
        self.body_w = wp.zeros(body_count, dtype=wp.vec3, device=device)
        self.body_f = wp.zeros(body_count, dtype=wp.vec3, device=device)
        self.body_torque = wp.zeros(body_count, dtype=wp.vec3, device=device)

    @classmethod
    def from_model(cls, model) -> "State":
        s = cls(body_count=model.body_count, device=model.device)
        wp.copy(s.body_q, model.body_q)
        wp.copy(s.body_v, model.body_v)
        wp.copy(s.body_w, model.body_w)
        return s

    def copy_from(self, other: "State") -> None:
        """Copy all arrays of ``other`` (same body count) into this state, on device."""
        for name in ("body_q", "body_v", "body_w", "body_f", "body_torque"):
            wp.copy(getattr(self, name), getattr(other, name))
