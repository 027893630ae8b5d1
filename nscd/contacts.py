"""Fixed-capacity contact buffer shared by all narrow phases and the solver.

Per contact ``i < count[0]`` (device arrays, docs/design.md):

- ``shape_a``, ``shape_b``, ``body_a``, ``body_b`` (int32);
- ``point`` (vec3, world, m): the contact point, midway between the two surfaces;
- ``normal`` (vec3, unit, world) pointing from a to b;
- ``gap`` (float32, m): signed distance between the surfaces, negative = overlap; narrow
  phases report pairs with gap < ``margin`` (speculative contacts, eq. 5 with φ ≥ 0);
- ``feature`` (int32 in [0, 65535]): id of the contact feature within its shape pair, so that
  (shape_a, shape_b, feature) identifies a contact across steps for warm starting;
- ``impulse`` (vec3, N·s): normal, tangent1, tangent2 components (solver output, warm start);
- ``force`` (vec3, N, world): total contact force on body b (−force on a), set by the solver
  as (γ_n n + γ_u t1 + γ_w t2)/dt after each step.

Narrow-phase kernels take the arrays they fill as one :class:`ContactData` (``Contacts.data``,
built once with the buffer) and append with ``slot = wp.atomic_add(count, 0, 1)``
(:func:`nscd.collision_kernels.append_contact`); when ``slot >= capacity`` they set
``overflow[0] = 1`` and write nothing. The host checks with :meth:`Contacts.check_overflow`,
which raises :class:`ContactOverflowError`.
"""

from __future__ import annotations

import warp as wp

__all__ = ["ContactData", "Contacts", "ContactOverflowError"]


@wp.struct
class ContactData:
    """The narrow-phase output of a :class:`Contacts` buffer as one kernel argument: the
    arrays a narrow phase appends to and the solver's contact preparation reads (capacity,
    count, overflow flag and the per-contact shape_a, shape_b, body_a, body_b, point, normal,
    gap, feature of the module doc)."""

    capacity: int
    count: wp.array(dtype=wp.int32)
    overflow: wp.array(dtype=wp.int32)
    shape_a: wp.array(dtype=wp.int32)
    shape_b: wp.array(dtype=wp.int32)
    body_a: wp.array(dtype=wp.int32)
    body_b: wp.array(dtype=wp.int32)
    point: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    gap: wp.array(dtype=wp.float32)
    feature: wp.array(dtype=wp.int32)


class ContactOverflowError(RuntimeError):
    """More contacts were found than the buffer's capacity holds."""


class Contacts:
    """Contact arrays of fixed ``capacity`` on ``device`` (see module docstring)."""

    def __init__(self, *, capacity: int, device=None):
        from geometry.checks import check_range

        check_range("contacts.capacity", capacity, low=1, integer=True)
        self.capacity = int(capacity)
        self.device = wp.get_device(device)
        d = self.device
        c = self.capacity
        for names, size, dtype in (
            (("shape_a", "shape_b", "body_a", "body_b", "feature"), c, wp.int32),
            (("point", "normal", "impulse", "force"), c, wp.vec3),
            (("gap",), c, wp.float32),
            (("count", "overflow"), 1, wp.int32),
        ):
            for name in names:
                setattr(self, name, wp.zeros(size, dtype=dtype, device=d))
        #: the narrow-phase arrays as one kernel argument (:class:`ContactData`)
        self.data = ContactData()
        self.data.capacity = c
        for name in (
            "count",
            "overflow",
            "shape_a",
            "shape_b",
            "body_a",
            "body_b",
            "point",
            "normal",
            "gap",
            "feature",
        ):
            setattr(self.data, name, getattr(self, name))

    def clear(self) -> None:
        """Reset ``count`` and ``overflow`` (device only, no host sync)."""
        self.count.zero_()
        self.overflow.zero_()

    def contact_count(self) -> int:
        """Number of valid contacts (host sync), capped at capacity."""
        return min(int(self.count.numpy()[0]), self.capacity)

    def check_overflow(self) -> None:
        """Raise :class:`ContactOverflowError` if a narrow phase ran out of room (host sync)."""
        if int(self.overflow.numpy()[0]):
            found = int(self.count.numpy()[0])
            raise ContactOverflowError(
                f"contact buffer overflow: {found} contacts found, capacity is {self.capacity}; "
                f"raise contact_capacity (CollisionPipeline(contact_capacity=...))"
            )

    def numpy(self) -> dict:
        """Host copies of the valid contacts (dict of numpy arrays; impulses N·s, forces N)."""
        n = self.contact_count()
        out = {}
        for name in ("shape_a", "shape_b", "body_a", "body_b", "point", "normal", "gap", "feature", "impulse", "force"):
            out[name] = getattr(self, name).numpy()[:n].copy()
        out["count"] = n
        return out
