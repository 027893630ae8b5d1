"""Geometry of grains and fragments: pure functions on meshes and point sets.

Modules (import them directly; this package imports nothing heavy):

- :mod:`geometry.checks` — ConfigError and range checks for user input
- :mod:`geometry.mesh` — ``load_mesh``, ``sphere_mesh``, ``box_mesh``
- :mod:`geometry.lattice` — ``lattice_points`` (cubic PD lattice inside a closed mesh)
- :mod:`geometry.properties` — mass properties, sphericity, convexity, principal sizes
- :mod:`geometry.fragments` — ``fragment_polyhedron`` (PD fragment → rigid-body shape)
- :mod:`geometry.decompose` — ``convex_decomposition`` (CoACD, imported lazily)
- :mod:`geometry.rotation` — ``quat_to_matrix``, ``quat_from_matrix`` (x, y, z, w quaternions)
- :mod:`geometry.warp_funcs` — Warp functions shared by the pd and nscd kernels (128-bit loads)
"""

from geometry.checks import ConfigError

__all__ = ["ConfigError"]
