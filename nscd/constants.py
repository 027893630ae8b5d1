"""Shape types, body kinds and the names of the packed hull arrays, one definition for the host code and the Warp kernels.

``wp.constant`` returns the plain integer, so the names serve numpy comparisons on the host
as well as kernel code, where Warp inlines them.
"""

from __future__ import annotations

import warp as wp


#: body kinds (``Model.body_flags``): integrated from forces; prescribed motion (walls);
#: moved by an applied force along the free axes of its DOF mask (servo walls), no rotation
BODY_DYNAMIC = wp.constant(0)
BODY_KINEMATIC = wp.constant(1)
BODY_FORCE_CONTROLLED = wp.constant(2)

#: shape types (``Model.shape_type``)
SHAPE_SPHERE = wp.constant(0)
SHAPE_CONVEX = wp.constant(1)
SHAPE_PLANE = wp.constant(2)

#: The per-shape ranges of :func:`nscd.convex.pack_convex_hulls` (int32, one entry per shape; 0, 0 for a
#: non-convex shape), keyed by their ``nscd.model.Model`` attribute names.
SHAPE_HULL_RANGES = (
    "shape_vertex_start",
    "shape_vertex_count",
    "shape_face_start",
    "shape_face_count",
    "shape_edge_start",
    "shape_edge_count",
)
#: The global hull arrays of :func:`nscd.convex.pack_convex_hulls`, which :data:`SHAPE_HULL_RANGES` index.
CONVEX_ARRAYS = (
    "convex_vertices",
    "convex_face_planes",
    "convex_face_vertex_start",
    "convex_face_vertex_count",
    "convex_face_vertices",
    "convex_edges",
)
#: Every array :func:`nscd.convex.pack_convex_hulls` returns (the model's convex hull arrays).
HULL_MODEL_ARRAYS = SHAPE_HULL_RANGES + CONVEX_ARRAYS

__all__ = [name for name in list(globals()) if name.isupper()]  # every constant above
