"""Contact loads of a PD batch's grains (coupling.breakage.pd_exchange, module doc 2): each
contact force spread over the lattice points near its contact point, made self-equilibrated
by a d'Alembert body force, and kept on the loaded piece of each grain as chips break off."""

from __future__ import annotations

import numpy as np

__all__ = [
    "contact_distances2",
    "ContactSpread",
    "contact_force_density",
    "self_equilibrate",
    "equilibrated_densities",
    "PieceLoads",
]


def contact_distances2(points, contact_points) -> np.ndarray:
    """|x_i − p_c|² (k, n) m² of every point to every contact point."""
    x = np.asarray(points, dtype=np.float64)
    return np.array(
        [np.einsum("ij,ij->i", x - p, x - p) for p in np.asarray(contact_points, dtype=np.float64).reshape(-1, 3)]
    ).reshape(-1, len(x))


class ContactSpread:
    """One grain's contact forces spread over its lattice (module doc, 2), for the whole grain or
    for the piece left after chips broke off (``mask``).

    Each F_c (N) at p_c (m) goes evenly to the points within ``radius`` (m) of p_c, at least the
    ``min_points`` nearest: b_i += F_c / (n_c V) (N/m³, V = ``point_volume`` m³), contact after
    contact. The points within ``radius`` of each contact and the ``nearest`` closest ones (by
    |x_i − p_c|², ascending) are found once; a piece keeps those of them it still holds. A
    contact left with fewer than ``min_points`` near points takes the ``min_points`` closest
    points of the piece: the first of its kept closest ones — the set np.argpartition picks on
    the piece's |x_i − p_c|² — unless too few are kept or the next one is as close (a tie), when
    the piece's distances are measured again and np.argpartition picks as before."""

    def __init__(
        self,
        points,
        point_volume: float,
        contact_points,
        contact_forces,
        *,
        radius: float,
        min_points: int = 4,
        distances2=None,
        nearest: int = 64,
    ):
        self.points = np.asarray(points, dtype=np.float64)
        self.point_volume = float(point_volume)
        self.contact_points = np.asarray(contact_points, dtype=np.float64).reshape(-1, 3)
        self.contact_forces = np.asarray(contact_forces, dtype=np.float64).reshape(-1, 3)
        self.min_points = int(max(min_points, 1))
        if distances2 is None:
            distances2 = contact_distances2(self.points, self.contact_points)
        near = [np.flatnonzero(d2 <= radius * radius) for d2 in distances2]
        #: the (contact, point) pairs within radius, contact after contact: their point and contact
        self.near = np.concatenate(near) if near else np.zeros(0, dtype=np.int64)
        self.near_contact = np.repeat(np.arange(len(near)), [len(n) for n in near])
        m = min(int(nearest), len(self.points))
        self.closest, self.closest_d2 = [], []  #: per contact: the m closest points, ascending |x − p_c|²
        for d2 in distances2:
            c = np.argpartition(d2, m - 1)[:m] if m < len(d2) else np.arange(len(d2))
            c = c[np.argsort(d2[c], kind="stable")]
            self.closest.append(c)
            self.closest_d2.append(d2[c])
        self._xh = None

    @property
    def homogeneous_points(self) -> np.ndarray:
        """The lattice as homogeneous columns (x, y, z, 1) (4, N) (pd.loads.homogeneous; made on first use)."""
        if self._xh is None:
            from pd.loads import homogeneous

            self._xh = homogeneous(self.points)
        return self._xh

    def _closest(self, c: int, mask, k: int) -> np.ndarray:
        """The ``k`` points of the piece ``mask`` closest to contact ``c`` (the class doc's rule)."""
        closest, d2 = self.closest[c], self.closest_d2[c]
        if mask is not None:
            kept = mask[closest]
            closest, d2 = closest[kept], d2[kept]
        if len(closest) > k and d2[k - 1] < d2[k]:  # the k smallest are these, whatever lies beyond
            return closest[:k]
        on = np.arange(len(self.points)) if mask is None else np.flatnonzero(mask)
        return on[np.argpartition(contact_distances2(self.points[on], self.contact_points[c])[0], k - 1)[:k]]

    def loaded_rows(self, mask=None) -> tuple[np.ndarray, np.ndarray]:
        """(rows, b): the points of the piece ``mask`` (bool (N,), default all) that carry contact
        force, ascending, and their force density (len(rows), 3) N/m³."""
        n_on = len(self.points) if mask is None else int(np.count_nonzero(mask))
        k_min = min(self.min_points, n_on)
        kept = slice(None) if mask is None else mask[self.near]
        sel, cid = self.near[kept], self.near_contact[kept]
        count = np.bincount(cid, minlength=len(self.contact_forces))
        few = np.flatnonzero(count < k_min)
        if few.size:  # contacts whose near points the chips took: the k_min closest of the rest
            extra = [self._closest(int(c), mask, k_min) for c in few]
            keep = count[cid] >= k_min
            sel = np.concatenate([sel[keep], *extra])
            cid = np.concatenate([cid[keep], np.repeat(few, k_min)])
            order = np.argsort(cid, kind="stable")  # contact after contact, as the sums run
            sel, cid = sel[order], cid[order]
            count[few] = k_min
        rows, at = np.unique(sel, return_inverse=True)
        b = np.zeros((len(rows), 3))
        if sel.size:
            np.add.at(b, at, self.contact_forces[cid] / (count[cid] * self.point_volume)[:, None])
        return rows, b

    def density(self, mask=None) -> np.ndarray:
        """Force density (N, 3) N/m³ on the points ``mask`` (default all; 0 elsewhere)."""
        rows, b = self.loaded_rows(mask)
        dens = np.zeros_like(self.points)
        dens[rows] = b
        return dens


def contact_force_density(
    points, point_volume: float, contact_points, contact_forces, *, radius: float, min_points: int = 4, distances2=None
) -> np.ndarray:
    """Force density (N, 3) N/m³: each F_c spread evenly over the points within ``radius`` of
    its contact point (at least the ``min_points`` nearest): b_i += F_c / (n_c V)
    (:class:`ContactSpread`). ``distances2``: :func:`contact_distances2` of ``points`` if already known."""
    return ContactSpread(
        points,
        point_volume,
        contact_points,
        contact_forces,
        radius=radius,
        min_points=min_points,
        distances2=distances2,
    ).density()


def self_equilibrate(points, point_volume, density) -> np.ndarray:
    """``density`` plus a + α × (x − x̄) so that Σ b V = 0 and Σ (x − x̄) × b V = 0 (module doc, 2;
    pd.loads.balancing_density)."""
    from pd.loads import balancing_density

    b = np.asarray(density, dtype=np.float64)
    return b + balancing_density(points, point_volume, b)


def equilibrated_densities(spreads, masks) -> list:
    """Self-equilibrated contact force densities (N_g, 3) N/m³ of several grains at once: grain k's
    :class:`ContactSpread` ``spreads[k]`` on its points ``masks[k]`` (bool, non-empty), plus the
    body force a + α × (x − x̄) of :func:`self_equilibrate` over those points (0 elsewhere).

    With w the piece's 0/1 point weights and x̃ = (x, 1) the lattice's homogeneous columns, the
    volume moments are H = V Σ w x̃ x̃ᵀ (one (4, N) × (N, 4) product), the 3 × 3 solves of all
    grains are one batched pd.loads.balancing_matrix, and the balancing density is A (w x̃)
    (one (3, 4) × (4, N) product). Moments about the body-frame origin, the lattice's centre of
    mass (module doc, 1), so C = M2 − M0 x̄ x̄ᵀ keeps full precision for any piece of the grain."""
    from pd.loads import balancing_matrix, load_resultants

    if not spreads:
        return []
    weighted, H, loaded = [], [], []
    for sp, m in zip(spreads, masks):
        xh = sp.homogeneous_points
        p = xh * np.asarray(m, dtype=np.float64)  # the piece's columns, 0 elsewhere
        weighted.append(p)
        H.append(sp.point_volume * (p @ xh.T))
        loaded.append(sp.loaded_rows(m))
    rows = [r for r, _b in loaded]
    F, T = load_resultants(
        np.concatenate([sp.points[r] for sp, r in zip(spreads, rows)]),
        np.repeat([sp.point_volume for sp in spreads], [len(r) for r in rows]),
        np.concatenate([b for _r, b in loaded]),
        starts=np.cumsum([0] + [len(r) for r in rows[:-1]]),
    )
    out = []
    for A, p, (r, b) in zip(balancing_matrix(np.array(H), F, T), weighted, loaded):
        dens = (A @ p).T  # a + α × (x − x̄) on the piece (N, 3), a transposed view
        dens[r] += b
        out.append(dens)
    return out


class PieceLoads:
    """The self-equilibrated contact loads of a PD batch's grains on their loaded pieces
    (:func:`equilibrated_densities`' result), set on the device by
    ``pd.loads.PointForceLoad.compose_grain_densities``: the host keeps per grain the contact
    rows and their density b (:meth:`ContactSpread.loaded_rows`, found again only when a chip
    took near points of a contact, or a contact already lives on its fallback points), the
    volume moments H of the piece (less the detached points' V x̃ x̃ᵀ when the piece shrinks, all
    grains of a call in one scatter) and the net contact force and moment; the balancing body
    force A x̃ (:func:`pd.loads.balancing_matrix`, all grains of a call in one stack) is evaluated
    on the device. So a re-spread after chips costs the host O(points of the batch) array work
    once a call and per-grain Python only where a chip reached a contact's points, not a pass
    over each grain's lattice and an upload of it.

    ``spreads``: a :class:`ContactSpread` per grain of ``model`` (None: no contact forces)."""

    def __init__(self, load, model, spreads):
        self.load = load
        self.model = model
        self.spreads = list(spreads)
        G = model.grain_count
        P = model.point_count
        self.start = np.asarray(model.host_grain_point_start, dtype=np.int64)
        self.point_grain = np.repeat(np.arange(G), np.diff(self.start))
        self.volume = np.array([0.0 if sp is None else sp.point_volume for sp in self.spreads])
        self.H = np.zeros((G, 4, 4))
        self.F = np.zeros((G, 3))
        self.T = np.zeros((G, 3))
        self.rows = [np.zeros(0, dtype=np.int64) for _ in range(G)]  # local contact rows on the device
        self.b = [np.zeros((0, 3)) for _ in range(G)]
        self.fallback = np.zeros(G, dtype=bool)  # a contact holds fewer than min_points near points
        self.on = np.zeros(P, dtype=bool)  # the pieces of the last call (the moments' points)
        self.made = np.zeros(G, dtype=bool)  # the grain's H and rows are made
        self.near = np.zeros(P, dtype=bool)  # points within a contact's radius (ContactSpread.near)
        for g, sp in enumerate(self.spreads):
            if sp is not None:
                self.near[self.start[g] + sp.near] = True

    def set(self, grains, masks, point_off) -> None:
        """Load ``grains`` on their pieces ``masks`` (bool per point of the grain); ``point_off``:
        the device uint8 per point of the model, ≠ 0 off the piece (``~mask`` on these grains)."""
        from pd.loads import balancing_matrix, load_resultants

        grains = np.asarray(list(grains), dtype=np.int64)
        # the call's points only: idx = the grains' global point indices, new = their masks
        sizes = self.start[grains + 1] - self.start[grains]
        first = np.cumsum(sizes) - sizes  # each grain's first entry in idx
        idx = np.arange(int(sizes.sum())) + np.repeat(self.start[grains] - first, sizes)
        new = (
            np.concatenate([np.asarray(m, dtype=bool).reshape(-1) for m in masks])
            if len(grains)
            else np.zeros(0, dtype=bool)
        )
        old = self.on[idx]
        gone = idx[old & ~new]
        grown = np.zeros(len(self.made), dtype=bool)
        grown[self.point_grain[idx[new & ~old]]] = True
        fresh = grains[~self.made[grains] | grown[grains]]  # first call, or a piece that grew: made anew
        # the piece shrank: its detached points' moments come off (one scatter for the call)
        if gone.size:
            gg = self.point_grain[gone]
            keep = self.made[gg] & ~grown[gg]
            gone, gg = gone[keep], gg[keep]
            xh = np.ones((len(gone), 4))
            xh[:, :3] = self.model.host_point_x[gone]
            np.add.at(self.H, gg, -self.volume[gg, None, None] * (xh[:, :, None] * xh[:, None, :]))
        redo = np.zeros(len(self.made), dtype=bool)
        redo[fresh] = True
        if gone.size:
            redo[self.point_grain[gone[self.near[gone]]]] = True  # a chip took a contact's near points
            shrunk = np.unique(gg)
            redo[shrunk[self.fallback[shrunk]]] = True  # rows on the piece's nearest points: found again
        make = np.zeros(len(self.made), dtype=bool)
        make[fresh] = True
        cleared, rows, values, moved = [], [], [], []
        for k in np.flatnonzero(redo[grains]):
            g = int(grains[k])
            sp = self.spreads[g]
            m = new[first[k] : first[k] + sizes[k]]
            if make[g]:
                if sp is not None:
                    p = sp.homogeneous_points * m
                    self.H[g] = sp.point_volume * (p @ sp.homogeneous_points.T)
                self.made[g] = True
            if sp is None or not m.any():
                new_rows, b = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
                self.fallback[g] = False
            else:
                new_rows, b = sp.loaded_rows(m)
                count = np.bincount(sp.near_contact[m[sp.near]], minlength=len(sp.contact_forces))
                self.fallback[g] = bool(np.any(count < min(sp.min_points, len(sp.points))))
            cleared.append(self.start[g] + self.rows[g])
            rows.append(self.start[g] + new_rows)
            values.append(b)
            self.rows[g], self.b[g] = new_rows, b
            moved.append(g)
        self.on[idx] = new
        loaded = [g for g in moved if len(self.rows[g])]
        self.F[moved] = 0.0
        self.T[moved] = 0.0
        if loaded:
            sps = [self.spreads[g] for g in loaded]
            F, T = load_resultants(
                np.concatenate([sp.points[self.rows[g]] for sp, g in zip(sps, loaded)]),
                np.repeat([sp.point_volume for sp in sps], [len(self.rows[g]) for g in loaded]),
                np.concatenate([self.b[g] for g in loaded]),
                starts=np.cumsum([0] + [len(self.rows[g]) for g in loaded[:-1]]),
            )
            self.F[loaded] = F
            self.T[loaded] = T
        A = np.zeros((len(grains), 3, 4))
        ok = (self.volume[grains] > 0) & (self.H[grains, 3, 3] > 0.5 * self.volume[grains])  # ≥ 1 point on
        if ok.any():
            A[ok] = balancing_matrix(self.H[grains[ok]], self.F[grains[ok]], self.T[grains[ok]])

        def cat(xs, w):
            return np.concatenate(xs) if xs else np.zeros((0,) + w)

        self.load.compose_grain_densities(
            grains, A, point_off, cleared=cat(cleared, ()), rows=cat(rows, ()), values=cat(values, (3,))
        )
