"""Shape types and body kinds, one definition for the host code and the Warp kernels.

``wp.constant`` returns the plain integer, so the names serve numpy comparisons on the host
as well as kernel code, where Warp inlines them.
"""

from __future__ import annotations

import warp as wp

__all__ = ["BODY_DYNAMIC", "BODY_KINEMATIC", "BODY_FORCE_CONTROLLED", "SHAPE_SPHERE", "SHAPE_CONVEX", "SHAPE_PLANE"]

#: body kinds (``Model.body_flags``): integrated from forces; prescribed motion (walls);
#: moved by an applied force along the free axes of its DOF mask (servo walls), no rotation
BODY_DYNAMIC = wp.constant(0)
BODY_KINEMATIC = wp.constant(1)
BODY_FORCE_CONTROLLED = wp.constant(2)

#: shape types (``Model.shape_type``)
SHAPE_SPHERE = wp.constant(0)
SHAPE_CONVEX = wp.constant(1)
SHAPE_PLANE = wp.constant(2)
