"""Loads on PD grains: rigid platens (displacement control) and given point forces.

Both are per grain and are applied by the ADR kernels (:mod:`pd.solver_kernels`) with a
linear ramp over the first ``ramp_iterations`` iterations of each load step.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from geometry.checks import ConfigError, check_positive

__all__ = [
    "PlatenLoad",
    "PointForceLoad",
    "assign_ranges",
    "balancing_density",
    "balancing_matrix",
    "homogeneous",
    "load_resultants",
    "volume_moments",
]


def platen_data(active, top0, bottom0, step, stiffness, gap_top, gap_bottom):
    """The platen arrays as one kernel argument (``pd.loads_kernels.PlatenData``)."""
    from pd import loads_kernels as LK

    data = LK.PlatenData()
    data.active, data.top0, data.bottom0, data.step = active, top0, bottom0, step
    data.stiffness, data.gap_top, data.gap_bottom = stiffness, gap_top, gap_bottom
    return data


def point_force_data(force, scale0, dscale):
    """The point-force arrays as one kernel argument (``pd.loads_kernels.PointForceData``)."""
    from pd import loads_kernels as LK

    data = LK.PointForceData()
    data.force, data.scale0, data.dscale = force, scale0, dscale
    return data


def platen_patch_gaps(model, radius, top, bottom, surface_radius=None):
    """Per point gaps (m) of the shaped platens (:class:`PlatenLoad`), for the outermost point of
    each lattice column (points of one (x, y); top-most for the top platen, lowest for the
    bottom one); 0 elsewhere. Returns (gap_top, gap_bottom), float64 (n,).

    Within ``radius[g]`` of grain g's axis the gap is the point's depth below the platen's start
    z_top − z_i (height above it z_i − z_bottom): the platen touches every such column at once.
    With ``surface_radius[g]`` = R > 0 (a sphere of radius R about the grain's centroid) a column at
    distance r > a from the axis is touched once the platen has travelled
    s(r) = sqrt(R² − a²) − sqrt(R² − r²), where the sphere's surface (not the lattice point
    under it) meets it: gap = z_top − z_i − s(r). The contact then grows as on the true sphere with
    a flat of radius a at its pole, whatever the lattice spacing and offset; without R the flat
    platen meets the lattice points themselves outside the patch (the lattice facet)."""
    x = model.host_point_x
    gt = np.zeros(len(x))
    gb = np.zeros(len(x))
    G = model.grain_count
    surf = (
        np.zeros(G) if surface_radius is None else np.broadcast_to(np.asarray(surface_radius, dtype=np.float64), (G,))
    )
    for g in range(G):
        if not (radius[g] > 0 or surf[g] > 0):
            continue
        sl = model.grain_slice(g)
        p = x[sl]
        c = p.mean(axis=0)
        h = float(model.host_grain_spacing[g])
        key = np.round((p[:, :2] - c[:2]) / (1e-3 * h)).astype(np.int64)  # columns: equal (x, y)
        _, col = np.unique(key, axis=0, return_inverse=True)
        col = col.ravel()
        r = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
        zmax = np.full(col.max() + 1, -np.inf)
        zmin = np.full(col.max() + 1, np.inf)
        np.maximum.at(zmax, col, p[:, 2])
        np.minimum.at(zmin, col, p[:, 2])
        travel = np.zeros(len(p))  # platen travel before it meets the column (0: on the patch)
        if surf[g] > 0:
            R = float(surf[g])
            a = min(float(radius[g]), R)
            travel = np.maximum(np.sqrt(R * R - a * a) - np.sqrt(np.maximum(R * R - r * r, 0.0)), 0.0)
            take = np.ones(len(p), dtype=bool)
        else:
            take = r <= radius[g]
        up = take & (p[:, 2] == zmax[col])
        dn = take & (p[:, 2] == zmin[col])
        gt[sl.start + np.flatnonzero(up)] = top[g] - p[up, 2] - travel[up]
        gb[sl.start + np.flatnonzero(dn)] = p[dn, 2] - bottom[g] - travel[dn]
    return gt, gb


class PlatenLoad:
    """Two rigid frictionless platens, normals ±z, one pair per grain.

    The top platen starts at the highest point of the grain (z_top = max z_i), the bottom one
    at the lowest, so contact starts at once. Rigid contact (default) or compliant (``stiffness``). Each load step every platen travels ``step`` (m)
    towards the grain centre (closure 2·step per step). Points that would cross a platen are
    held on it (one-sided constraint); the reaction is Σ f_z V over held points that push on
    the platen. ``closure`` (m, per grain, host) is the platen-to-platen approach so far.
    """

    def __init__(self, model, grains=None, *, stiffness=0.0, patch_radius=0.0, surface_radius=None):
        """``stiffness`` k_p (N/m per point, scalar or per grain): 0 = rigid constraint contact,
        > 0 = compliant platen (force k_p · penetration on each penetrating point).
        ``patch_radius`` a (m, scalar or per grain; 0 = flat platens): each platen is shaped to
        the grain's surface within radius a of the loading axis (through the grain's centroid),
        so it touches the outermost point of every lattice column inside that disc from the
        start — a contact patch of one physical size whatever the lattice spacing, instead of
        the lattice facet the flat platen first meets (a few points, changing with h).
        ``surface_radius`` R (m, scalar or per grain; None or 0 = the lattice points): outside the
        patch the platens meet the sphere of radius R about the grain's centroid, not the lattice
        points under its surface (:func:`platen_patch_gaps`)."""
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
        a = np.broadcast_to(np.asarray(patch_radius, dtype=np.float64), (G,))
        if np.any(~(a >= 0)):
            raise ConfigError(f"platen patch_radius must be >= 0 m, got {patch_radius!r}")
        self.host_gap_top, self.host_gap_bottom = platen_patch_gaps(model, a, top, bot, surface_radius)
        self.gap_top = wp.array(self.host_gap_top.astype(np.float32), dtype=wp.float32, device=d)
        self.gap_bottom = wp.array(self.host_gap_bottom.astype(np.float32), dtype=wp.float32, device=d)
        self.data = platen_data(
            self.active, self.top0, self.bottom0, self.step, self.stiffness, self.gap_top, self.gap_bottom
        )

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
        self.data = point_force_data(self.force, self.scale0, self.dscale)
        self._contact = None  # device float64 contact part of :meth:`compose_grain_densities` (made on first use)
        self._host_stale = False  # host_density behind self.force (densities composed on the device)

    def _host_current(self):
        """Bring host_density up to date after :meth:`compose_grain_densities` (one device read)."""
        if self._host_stale:
            self.host_density = self.force.numpy().astype(np.float64)
            self._host_stale = False

    def set_contact_forces(self, grain: int, points, forces, *, points_per_contact: int = 7, balance: bool = True):
        """Load grain ``grain`` by forces (k, 3) N at contact ``points`` (k, 3) m (reference frame)."""
        m = self.model
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        frc = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
        if len(pts) != len(frc):
            raise ConfigError(f"contact points ({len(pts)}) and forces ({len(frc)}) differ in number")
        for name, arr in (("contact forces", frc), ("contact points", pts)):
            bad = np.nonzero(~np.all(np.isfinite(arr), axis=1))[0]
            if bad.size:
                raise ConfigError(
                    f"{name} of grain {grain} must be finite: row {int(bad[0])} is {arr[bad[0]].tolist()}"
                )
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
        self._host_current()
        self.host_density[sl] = dens
        self.force.assign(self.host_density.astype(np.float32))

    def set_density(self, density):
        """Set the per-point external force density (n, 3) N/m³ directly."""
        self.host_density = np.asarray(density, dtype=np.float64).reshape(self.model.point_count, 3).copy()
        self._host_stale = False
        self.force.assign(self.host_density.astype(np.float32))

    def set_grain_density(self, grain: int, density):
        """Set grain ``grain``'s force density (n_g, 3) N/m³; only that grain's slice travels."""
        self.set_grain_densities([grain], [density])

    def set_grain_densities(self, grains, densities) -> int:
        """Set the force densities (n_g, 3) N/m³ of ``grains``; only their slices travel, those
        close together in one copy (:func:`assign_ranges`). Returns the number of copies."""
        self._host_current()  # the copies below carry the gaps between grains too
        sls = [self.model.grain_slice(int(g)) for g in grains]
        for sl, dens in zip(sls, densities):
            self.host_density[sl] = np.asarray(dens, dtype=np.float64).reshape(sl.stop - sl.start, 3)
        return assign_ranges(
            self.force, self.host_density, [sl.start for sl in sls], [sl.stop for sl in sls], dtype=np.float32
        )

    def compose_grain_densities(self, grains, affine, point_off, *, cleared=None, rows=None, values=None):
        """Set the force density of ``grains`` on the device, with no pass of the host over their
        points: b_i = c_i + A_g (x_i, 1) (N/m³) on the points with point_off_i = 0
        (device uint8 per point), 0 on the others. A_g = ``affine`` (len(grains), 3, 4) is an affine
        body force (a + α × (x − x̄), :func:`balancing_matrix`); c is a contact part kept on the
        device (float64, 0 at first): its points ``cleared`` (global indices) are set to 0 first,
        then its ``rows`` (global indices, distinct) to ``values`` (n, 3). Other grains keep theirs."""
        from pd import loads_kernels as LK

        m = self.model
        d = m.device
        G = m.grain_count
        if self._contact is None:
            self._contact = wp.zeros(m.point_count, dtype=wp.vec3d, device=d)
        for idx, val in ((cleared, None), (rows, values)):
            if idx is None or len(idx) == 0:
                continue
            idx = np.asarray(idx, dtype=np.int32)
            v = np.zeros((len(idx), 3)) if val is None else np.asarray(val, dtype=np.float64).reshape(len(idx), 3)
            wp.launch(
                LK.set_point_values_kernel,
                dim=len(idx),
                inputs=[wp.array(idx, dtype=wp.int32, device=d), wp.array(v, dtype=wp.vec3d, device=d)],
                outputs=[self._contact],
                device=d,
            )
        grains = np.asarray(list(grains), dtype=np.int64)
        sel = np.zeros(G, dtype=np.int32)
        sel[grains] = 1
        A = np.zeros((G, 12))
        A[grains] = np.asarray(affine, dtype=np.float64).reshape(len(grains), 12)
        wp.launch(
            LK.compose_density_kernel,
            dim=m.point_count,
            inputs=[
                m.point_grain,
                m.point_x,
                wp.array(sel, dtype=wp.int32, device=d),
                wp.array(A, dtype=wp.float64, device=d),
                point_off,
                self._contact,
            ],
            outputs=[self.force],
            device=d,
        )
        self._host_stale = True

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


def assign_ranges(dst, src: np.ndarray, starts, stops, *, dtype=None, max_gap: int = 4096) -> int:
    """Copy host ``src[s:e]`` (converted to ``dtype`` if given) into the warp array ``dst[s:e]``
    for the ranges [``starts``, ``stops``) in as few copies as is worth it: ranges at most
    ``max_gap`` elements apart share one copy (the gap travels too, so ``src`` must be current
    there; 4096 points ≈ one grain at the paper's resolution, whose conversion and transfer cost
    about what a copy's fixed overhead does). Returns the number of copies made."""
    starts = np.asarray(starts, dtype=np.int64)
    stops = np.asarray(stops, dtype=np.int64)
    if starts.size == 0:
        return 0
    order = np.argsort(starts, kind="stable")
    starts, stops = starts[order], np.maximum.accumulate(stops[order])
    # a new copy begins where a range starts more than max_gap after everything before it ends
    head = np.flatnonzero(np.r_[True, starts[1:] - stops[:-1] > max_gap])
    tail = np.r_[head[1:] - 1, starts.size - 1]
    for lo, hi in zip(starts[head], stops[tail]):
        chunk = wp.array(np.ascontiguousarray(src[lo:hi], dtype=dtype), dtype=dst.dtype, device="cpu", copy=False)
        wp.copy(dst, chunk, dest_offset=int(lo), count=int(hi - lo))  # no slice of dst to build
    return int(head.size)


def homogeneous(x) -> np.ndarray:
    """Points ``x`` (n, 3) m as homogeneous columns x̃ = (x, y, z, 1) (4, n)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    xh = np.ones((4, len(x)))
    xh[:3] = x.T
    return xh


def _cross(u, v):
    """u × v over the last axis (np.cross without its set-up cost on a few vectors)."""
    return u[..., [1, 2, 0]] * v[..., [2, 0, 1]] - u[..., [2, 0, 1]] * v[..., [1, 2, 0]]


def volume_moments(xh, vol) -> np.ndarray:
    """Volume moments H = Σ V_i x̃_i x̃_iᵀ (4, 4) of the homogeneous points ``xh`` (4, n)
    (:func:`homogeneous`) of volumes ``vol`` (n,) or one volume m³: H[:3, :3] = M2 = Σ V x xᵀ (m⁵),
    H[:3, 3] = M1 = Σ V x (m⁴), H[3, 3] = M0 = Σ V (m³); a point of volume 0 is left out."""
    xh = np.asarray(xh, dtype=np.float64)
    v = np.broadcast_to(np.asarray(vol, dtype=np.float64), xh.shape[1:])
    return (xh * v) @ xh.T


def load_resultants(x, vol, dens, *, origin=None, starts=None) -> tuple[np.ndarray, np.ndarray]:
    """Net force F = Σ V b (N) and moment T = Σ V (x − origin) × b (N·m; origin default 0) of
    the force density ``dens`` (n, 3) N/m³ at points ``x`` (n, 3) m of volumes ``vol`` (n,) or one
    volume m³. ``starts``: the rows are consecutive groups beginning at these (ascending)
    indices, one (F, T) each ((g, 3) arrays; a group must not be empty)."""
    b = np.asarray(dens, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    if origin is not None:
        r = r - np.asarray(origin, dtype=np.float64)
    bv = b * np.asarray(vol, dtype=np.float64).reshape(-1, 1)
    t = _cross(r, bv)
    if starts is None:
        return bv.sum(axis=0), t.sum(axis=0)
    return np.add.reduceat(bv, starts, axis=0), np.add.reduceat(t, starts, axis=0)


def balancing_matrix(H, F, T, *, rcond: float = 1e-10) -> np.ndarray:
    """The body force density b(x) = a + α × (x − x̄) = A x̃ (A (3, 4), x̃ = (x, 1)) cancelling the
    net force ``F`` (N) and moment ``T`` (N·m, about the origin) of a load on a point set of
    volume moments ``H`` (:func:`volume_moments`); one set, or a stack of them (leading axes):

        M0 = H₃₃, x̄ = M1 / M0, C = M2 − M0 x̄ x̄ᵀ = Σ V (x − x̄)(x − x̄)ᵀ, J = tr(C) I − C,
        a = −F / M0,   J α = −(T − x̄ × F)   (the moment about x̄),

    so Σ V (b_load + b) = 0 and Σ V (x − x̄) × (b_load + b) = 0. J (the inertia tensor, m⁵) is
    symmetric positive semi-definite; α is the minimum-norm least-squares solution
    (np.linalg.lstsq at this ``rcond``: eigen-directions of J with eigenvalue ≤ ``rcond`` · the
    largest are dropped, so a collinear point set gets no rotation about its line), for the
    whole stack from one batched eigh. A = [[α]ₓ | a − α × x̄] with [α]ₓ r = α × r."""
    H = np.asarray(H, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64)
    M0 = H[..., 3, 3]
    xbar = H[..., :3, 3] / M0[..., None]
    C = H[..., :3, :3] - M0[..., None, None] * xbar[..., :, None] * xbar[..., None, :]
    J = np.trace(C, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) - C
    w, U = np.linalg.eigh(0.5 * (J + np.swapaxes(J, -1, -2)))
    w = np.abs(w)
    inv = np.divide(1.0, w, out=np.zeros_like(w), where=w > rcond * w.max(axis=-1, keepdims=True))
    t = np.asarray(T, dtype=np.float64) - _cross(xbar, F)
    alpha = -np.einsum("...ij,...j->...i", U, inv * np.einsum("...kj,...k->...j", U, t))
    A = np.zeros(H.shape[:-2] + (3, 4))
    a1, a2, a3 = alpha[..., 0], alpha[..., 1], alpha[..., 2]
    A[..., 0, 1], A[..., 0, 2] = -a3, a2
    A[..., 1, 0], A[..., 1, 2] = a3, -a1
    A[..., 2, 0], A[..., 2, 1] = -a2, a1
    A[..., :, 3] = -F / M0[..., None] - _cross(alpha, xbar)
    return A


def balancing_density(x, vol, dens) -> np.ndarray:
    """Body force density a + α × (x − x̄) (n, 3) N/m³ cancelling the net force and torque of
    ``dens`` (N/m³ at points ``x`` (n, 3) m of volumes ``vol`` (n,) or one volume m³):
    a = −Σ b V / Σ V, J α = −Σ V r × b with J = Σ V (|r|² I − r rᵀ), r = x − x̄
    (:func:`balancing_matrix`; moments about the points' mean, which keeps C = M2 − M0 x̄ x̄ᵀ
    free of cancellation wherever the points are)."""
    xh = homogeneous(x)
    o = xh[:3].mean(axis=1)
    xh[:3] -= o[:, None]
    b = np.asarray(dens, dtype=np.float64).reshape(-1, 3)
    on = np.unique(np.flatnonzero(b) // 3)  # contact loads touch few points
    v = np.broadcast_to(np.asarray(vol, dtype=np.float64), (len(b),))
    A = balancing_matrix(volume_moments(xh, v), *load_resultants(xh[:3, on].T, v[on], b[on]))
    return (A @ xh).T
