"""Warp functions shared by the pd and nscd kernels: pure functions of their arguments, no
state, no kernels (imported by :mod:`pd.slot_kernels` and :mod:`nscd.colour_kernels`).

128-bit loads of a contiguous, 16-byte aligned vec4 / vec4i array (16 B an element): one
LDG.128 through the read-only cache on CUDA, where Warp's ``a[i]`` of a vec4 is four 32-bit
loads (and a vec3 three). Only for arrays not written during the launch (``__ldg``), with
0 ≤ i < len(a); the callers' launchers check the alignment (:class:`pd.solver.SolverADR`,
:class:`nscd.solver.SolverPGS`). On the CPU both are ``a.data[i]``.
"""

from __future__ import annotations

import warp as wp

# forward-only: no adjoint code
wp.set_module_options({"enable_backward": False})

__all__ = ["load_vec4", "load_vec4i"]


def _load_128_snippet(cuda_type: str, warp_type: str) -> str:
    """Native body of a 128-bit load of element ``i`` of ``a`` (CUDA: ``__ldg`` of one
    ``cuda_type``, the four lanes into a ``wp::warp_type``; CPU: ``a.data[i]``)."""
    return f"""
#if defined(__CUDA_ARCH__)
    const {cuda_type} t = __ldg(reinterpret_cast<const {cuda_type}*>(a.data) + i);
    return wp::{warp_type}(t.x, t.y, t.z, t.w);
#else
    return a.data[i];
#endif
"""


@wp.func_native(_load_128_snippet("float4", "vec4"))
def load_vec4(a: wp.array(dtype=wp.vec4), i: int) -> wp.vec4:
    """a[i] of a contiguous, 16-byte aligned, read-only vec4 array, no index wrap (CUDA: one
    128-bit read-only load)."""
    ...


@wp.func_native(_load_128_snippet("int4", "vec4i"))
def load_vec4i(a: wp.array(dtype=wp.vec4i), i: int) -> wp.vec4i:
    """a[i] of a contiguous, 16-byte aligned, read-only vec4i array, no index wrap (CUDA: one
    128-bit read-only load)."""
    ...
