"""Collision pipeline: broad phase → per-type narrow phase → :class:`nscd.contacts.Contacts`.

Sphere–sphere and sphere–plane contacts come from :mod:`nscd.collision_kernels`; pairs with a
CONVEX shape go to ``nscd.convex.launch_convex_narrow_phase`` (imported only when the model
has convex shapes, so sphere-only scenes never build hull kernels). All launches stay on the
device; ``collide(..., check=True)`` does one host read of the overflow flags.
"""

from __future__ import annotations

import warp as wp

from geometry.checks import check_range
from nscd import collision_kernels as K
from nscd.broadphase import BroadPhaseGrid
from nscd.constants import SHAPE_PLANE
from nscd.contacts import Contacts
from geometry.plans import PlanCache

__all__ = ["CollisionPipeline"]


class CollisionPipeline:
    """Finds the contacts of a model's shapes each step.

    ``margin`` (m): contacts are reported for gap < margin (speculative; the solver keeps
    them inactive unless the gap would close within a step); default 5 % of the smallest
    non-plane shape radius. ``pair_capacity`` / ``contact_capacity``: buffer sizes (default
    16 per shape, ×4 contacts per pair when convex shapes are present).
    """

    def __init__(
        self,
        model,
        *,
        margin: float | None = None,
        pair_capacity: int | None = None,
        contact_capacity: int | None = None,
        grid_dim: int | None = None,
    ):
        self.model = model
        import numpy as np

        radii = model.shape_radius_np[model.shape_type_np != SHAPE_PLANE]
        if margin is None:
            margin = 0.05 * float(radii.min()) if radii.size else 0.0
        check_range("collision.margin", margin, low=0.0)
        S = max(model.shape_count, 1)
        if pair_capacity is None:
            pair_capacity = 16 * S + 64
        if contact_capacity is None:
            contact_capacity = (4 if model.has_convex else 1) * pair_capacity
        check_range("collision.contact_capacity", contact_capacity, low=1, integer=True)
        self.margin = float(margin)
        self.contact_capacity = int(contact_capacity)
        self.broadphase = BroadPhaseGrid(model, pair_capacity=pair_capacity, margin=self.margin, grid_dim=grid_dim)
        self._plans = PlanCache()
        _ = np

    def contacts(self) -> Contacts:
        """A new contact buffer of this pipeline's capacity on the model's device."""
        return Contacts(capacity=self.contact_capacity, device=self.model.device)

    def collide(self, state, contacts: Contacts, *, dt: float | None = None, check: bool = True) -> Contacts:
        """Refill ``contacts`` for ``state.body_q``. ``dt`` (s, the coming step) widens the
        speculative margin of each shape by its sweep h(|v| + |ω| r), so fast bodies cannot
        tunnel through each other or a wall (None: margin only). With ``check`` the overflow
        flags are read (one host sync) and :class:`nscd.contacts.ContactOverflowError` is
        raised on overflow."""
        dt = 0.0 if dt is None else float(dt)
        check_range("collision.dt", dt, low=0.0)
        plan, _ = self._plans.get((state, contacts), (dt,), lambda: self._build_plan(state, contacts, dt))
        for op in plan:
            op()
        if check:
            self.check_overflow(contacts)
        return contacts

    def _build_plan(self, state, contacts, dt):
        """Recorded launches of one collide call (replayed each step, no argument packing)."""
        m = self.model
        bp = self.broadphase
        dev = m.device

        def rec(kernel, dim, inputs, outputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, record_cmd=True).launch

        plan = [contacts.count.zero_] + bp.launches(state, dt, rec)
        if m.shape_count == 0:
            return plan
        plan.append(rec(K.sphere_narrow_kernel, bp.pair_capacity, [bp.shapes, self.margin, bp.data], [contacts.data]))
        if m.has_convex:
            from nscd import convex

            plan.append(convex.convex_narrow_launch(m, bp.data, contacts, self.margin, record=True, shapes=bp.shapes))
        return plan

    def check_overflow(self, contacts: Contacts) -> None:
        """Raise if the pair or contact buffer overflowed since they were created (sticky flags)."""
        self.broadphase.check_overflow()
        contacts.check_overflow()
