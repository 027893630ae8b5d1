"""Loads on PD grains: rigid platens (displacement control) and given point forces.

Both are per grain and are applied by the ADR kernels (:mod:`pd.solver_kernels`) with a
linear ramp over the first ``ramp_iterations`` iterations of each load step.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from geometry.checks import ConfigError, check_positive

__all__ = ["PlatenLoad", "PointForceLoad"]


class PlatenLoad:
    """Two rigid frictionless platens, normals ±z, one pair per grain.

    The top platen starts at the highest point of the grain (z_top = max z_i), the bottom one
    at the lowest, so contact starts at once. Rigid contact (default) or compliant (``stiffness``). Each load step every platen travels ``step`` (m)
    towards the grain centre (closure 2·step per step). Points that would cross a platen are
    held on it (one-sided constraint); the reaction is Σ f_z V over held points that push on
    the platen. ``closure`` (m, per grain, host) is the platen-to-platen approach so far.
    """

    def __init__(self, model, grains=None, *, stiffness=0.0):
        """``stiffness`` k_p (N/m per point, scalar or per grain): 0 = rigid constraint contact,
        > 0 = compliant platen (force k_p · penetration on each penetrating point)."""
        self.model = model
        G = model.grain_count
        d = model.device
        grains = np.arange(G) if grains is None else np.asarray(grains, dtype=np.int64)
        active = np.zeros(G, dtype=np.int32)
        active[grains] = 1
        top = np.zeros(G)
        bot = np.zeros(G)
        x = model.host_point_x
        for g in range(G):
            sl = model.grain_slice(g)
            top[g] = x[sl, 2].max()
            bot[g] = x[sl, 2].min()
        self.host_active = active
        self.host_top = top  # float64 platen positions at the start of the current step (m)
        self.host_bottom = bot
        self.host_step = np.zeros(G)
        self.closure = np.zeros(G)
        self.initial_height = top - bot
        self.active = wp.array(active, dtype=wp.int32, device=d)
        self.top0 = wp.array(top.astype(np.float32), dtype=wp.float32, device=d)
        self.bottom0 = wp.array(bot.astype(np.float32), dtype=wp.float32, device=d)
        self.step = wp.zeros(G, dtype=wp.float32, device=d)
        k = np.broadcast_to(np.asarray(stiffness, dtype=np.float64), (G,))
        if np.any(~(k >= 0)):
            raise ConfigError(f"platen stiffness must be >= 0 N/m, got {stiffness!r}")
        self.host_stiffness = k.copy()
        self.stiffness = wp.array(k.astype(np.float32), dtype=wp.float32, device=d)

    def begin_step(self, step):
        """Start a load step: each platen moves ``step`` (m, scalar or per grain) during it."""
        step = np.broadcast_to(np.asarray(step, dtype=np.float64), self.host_step.shape).copy()
        if np.any(step < 0):
            raise ConfigError("platen step must be >= 0 (m)")
        self.host_step = step * (self.host_active > 0)
        self.step.assign(self.host_step.astype(np.float32))
        self.top0.assign(self.host_top.astype(np.float32))
        self.bottom0.assign(self.host_bottom.astype(np.float32))

    def end_step(self):
        """Commit the platen travel of the finished step."""
        self.host_top = self.host_top - self.host_step
        self.host_bottom = self.host_bottom + self.host_step
        self.closure = self.closure + 2.0 * self.host_step
        self.host_step = np.zeros_like(self.host_step)
        self.step.zero_()
        self.top0.assign(self.host_top.astype(np.float32))
        self.bottom0.assign(self.host_bottom.astype(np.float32))


class PointForceLoad:
    """Given external forces (N) on grains, spread as force density over the points nearest
    each contact point, ramped: b_i(ramp) = (s0_g + ramp · ds_g) b_i.

    :meth:`set_contact_forces` replaces grain g's load by a set of contact forces. A force F_c
    at contact point p_c is spread evenly over the ``points_per_contact`` points of the grain
    nearest p_c (in the reference configuration): b_i += F_c / (n V_i). When ``balance`` is
    on, the residual net force and torque of the set (the assembly is never exactly in
    equilibrium) are removed by a uniform body force and a rigid-rotation body force
    b_i = a + α × (x_i − x̄) (the d'Alembert inertia of the unbalanced part), so ADR converges.
    """

    def __init__(self, model):
        self.model = model
        G = model.grain_count
        d = model.device
        self.host_density = np.zeros((model.point_count, 3))
        self.host_scale0 = np.zeros(G)
        self.host_dscale = np.zeros(G)
        self.force = wp.zeros(model.point_count, dtype=wp.vec3, device=d)
        self.scale0 = wp.zeros(G, dtype=wp.float32, device=d)
        self.dscale = wp.zeros(G, dtype=wp.float32, device=d)

    def set_contact_forces(self, grain: int, points, forces, *, points_per_contact: int = 7, balance: bool = True):
        """Load grain ``grain`` by forces (k, 3) N at contact ``points`` (k, 3) m (reference frame)."""
        m = self.model
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        frc = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
        if len(pts) != len(frc):
            raise ConfigError(f"contact points ({len(pts)}) and forces ({len(frc)}) differ in number")
        check_positive("points_per_contact", points_per_contact)
        sl = m.grain_slice(grain)
        x = m.host_point_x[sl]
        vol = m.host_point_volume[sl]
        dens = np.zeros((len(x), 3))
        k = int(min(points_per_contact, len(x)))
        for p, f in zip(pts, frc):
            d2 = np.einsum("ij,ij->i", x - p, x - p)
            near = np.argpartition(d2, k - 1)[:k]
            dens[near] += f / (k * vol[near, None])
        if balance:
            dens += balancing_density(x, vol, dens)
        self.host_density[sl] = dens
        self.force.assign(self.host_density.astype(np.float32))

    def set_density(self, density):
        """Set the per-point external force density (n, 3) N/m³ directly."""
        self.host_density = np.asarray(density, dtype=np.float64).reshape(self.model.point_count, 3).copy()
        self.force.assign(self.host_density.astype(np.float32))

    def set_grain_density(self, grain: int, density):
        """Set grain ``grain``'s force density (n_g, 3) N/m³; only that grain's slice travels."""
        sl = self.model.grain_slice(grain)
        dens = np.asarray(density, dtype=np.float64).reshape(sl.stop - sl.start, 3)
        self.host_density[sl] = dens
        self.force[sl.start:sl.stop].assign(dens.astype(np.float32))

    def begin_step(self, scale_from, scale_to):
        """Ramp the load factor of each grain from ``scale_from`` to ``scale_to`` during the step."""
        G = self.model.grain_count
        s0 = np.broadcast_to(np.asarray(scale_from, dtype=np.float64), (G,))
        s1 = np.broadcast_to(np.asarray(scale_to, dtype=np.float64), (G,))
        self.host_scale0 = s0.copy()
        self.host_dscale = s1 - s0
        self.scale0.assign(self.host_scale0.astype(np.float32))
        self.dscale.assign(self.host_dscale.astype(np.float32))

    def end_step(self):
        self.host_scale0 = self.host_scale0 + self.host_dscale
        self.host_dscale = np.zeros_like(self.host_dscale)
        self.scale0.assign(self.host_scale0.astype(np.float32))
        self.dscale.zero_()


def balancing_density(x, vol, dens) -> np.ndarray:
    """Body force density a + α × (x − x̄) cancelling the net force and torque of ``dens``
    (N/m³ at points ``x`` (n, 3) m of volumes ``vol`` (n,) or one volume m³): a = −Σ b V / Σ V,
    J α = −Σ V r × b with J = Σ V (|r|² I − r rᵀ), r = x − x̄ (3 × 3 matrix products, no per-point
    cross products: this runs for every chip a PD grain sheds)."""
    x = np.asarray(x, dtype=np.float64)
    vol = np.broadcast_to(np.asarray(vol, dtype=np.float64), (len(x),))
    b = np.asarray(dens, dtype=np.float64)
    mass = vol.sum()
    r = x - (vol @ x) / mass
    bv = b * vol[:, None]
    fnet = bv.sum(axis=0)
    m = r.T @ bv  # Σ V r_i b_j; the net torque is its antisymmetric part
    tnet = np.array([m[1, 2] - m[2, 1], m[2, 0] - m[0, 2], m[0, 1] - m[1, 0]])
    rr = (r * vol[:, None]).T @ r
    J = np.eye(3) * np.trace(rr) - rr
    # pseudo-inverse: a collinear point set has no inertia about its line (that torque is zero anyway)
    a1, a2, a3 = np.linalg.lstsq(J, -tnet, rcond=1e-10)[0]
    skew_t = np.array([[0.0, a3, -a2], [-a3, 0.0, a1], [a2, -a1, 0.0]])  # (α × r_i) = r_i · skewᵀ
    return (-fnet / mass)[None, :] + r @ skew_t
