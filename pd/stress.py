"""Host-side (numpy, float64) PD post-processing: pairwise bond forces and the force-flux stress.

Pairwise force density of bond ij (N/m⁶): f_ij = μ (t_ij + t_ji) M_ij, t_ij = ω β [(3K − 5G) θ_i/m_i |ξ|
+ 15G/m_i e] (eq. 1). The force that the material on one side of a plane exerts on the other
through a patch of area A is Σ f_ij V_i V_j over bonds crossing the patch, and σ·n = that / A
(Silling's force-flux definition of the PD stress) — measured away from free surfaces it
reproduces the classical stress of the same K and G.
"""

from __future__ import annotations

import numpy as np

from pd.model import influence_function

__all__ = ["pairwise_bond_forces", "force_flux_traction", "point_virial_stress"]


def pairwise_bond_forces(model, state):
    """(src, nbr, f) with f (nb, 3) the pairwise force density on src from nbr (N/m⁶)."""
    x = model.host_point_x
    u = state.u.numpy().astype(np.float64)
    theta = state.dilatation.numpy().astype(np.float64)
    src, nbr, slot = model.bond_list()
    intact = state.bond_intact.numpy()[slot].astype(bool)
    g = model.host_point_grain[src]
    kmod = np.array([mt.bulk_modulus for mt in model.grain_materials])[g]
    gmod = np.array([mt.shear_modulus for mt in model.grain_materials])[g]
    xi = x[nbr] - x[src]
    y = xi + u[nbr] - u[src]
    length = np.linalg.norm(xi, axis=1)
    ly = np.linalg.norm(y, axis=1)
    e = ly - length
    h = model.host_grain_spacing[g]
    dl = model.host_grain_horizon[g]
    beta = influence_function(
        xi, length, dl, h, model.host_grain_partial_volume[g] == 1, model.host_grain_influence_aniso[g]
    )
    mv = model.host_weighted_volume
    t = beta * (
        (3 * kmod - 5 * gmod) * (theta[src] / mv[src] + theta[nbr] / mv[nbr]) * length
        + 15 * gmod * (1 / mv[src] + 1 / mv[nbr]) * e
    )
    f = (intact * t / ly)[:, None] * y
    return src, nbr, f


def force_flux_traction(model, state, *, axis: int, position: float, patch_center, patch_half_width: float):
    """Traction (N/m², 3 components) on the plane x_axis = position, from the + side on the − side,
    through the square patch of half width ``patch_half_width`` centred at ``patch_center``
    (the two other coordinates)."""
    src, nbr, f = pairwise_bond_forces(model, state)
    x = model.host_point_x
    vol = model.host_point_volume
    a, b = [k for k in range(3) if k != axis]
    zi = x[src, axis] - position
    zj = x[nbr, axis] - position
    cross = (zi < 0) & (zj > 0)
    s = -zi[cross] / (zj[cross] - zi[cross])
    pa = x[src[cross], a] + s * (x[nbr[cross], a] - x[src[cross], a])
    pb = x[src[cross], b] + s * (x[nbr[cross], b] - x[src[cross], b])
    c = np.asarray(patch_center, dtype=np.float64)
    tol = 1e-9 * patch_half_width

    def weight(p):  # 1 inside, ½ on the patch edge (lattice bonds often cross exactly there)
        r = np.abs(p) - patch_half_width
        return np.where(r < -tol, 1.0, np.where(r <= tol, 0.5, 0.0))

    wgt = weight(pa - c[0]) * weight(pb - c[1])
    idx = np.flatnonzero(cross)
    force = (f[idx] * (wgt * vol[src[idx]] * vol[nbr[idx]])[:, None]).sum(axis=0)
    return force / (2 * patch_half_width) ** 2


def point_virial_stress(model, state) -> np.ndarray:
    """PD stress at each point (n, 3, 3) Pa: σ_i = ½ Σ_j f_ij ⊗ ξ_ij V_j (Lehoucq & Silling 2008;
    equals the classical stress for points farther than 2δ from a surface under affine strain)."""
    src, nbr, f = pairwise_bond_forces(model, state)
    x = model.host_point_x
    xi = x[nbr] - x[src]
    vol = model.host_point_volume
    contrib = 0.5 * f[:, :, None] * xi[:, None, :] * vol[nbr][:, None, None]
    out = np.zeros((model.point_count, 3, 3))
    np.add.at(out, src, contrib)
    return out
