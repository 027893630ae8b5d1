"""PD model of many grains in one set of arrays (static data).

Ordinary state-based PD (Silling et al. 2007), linear elastic, influence
ω = 1 + a (n_x⁴ + n_y⁴ + n_z⁴ − 3/5) with a from :func:`lattice_isotropy_coefficient` (isotropic
discrete stiffness on the cubic lattice; a ≈ 0.5 at δ = 3.015 h). Every grain is
a set of lattice points (spacing h, volume h³ each) with bonds to all points of the *same
grain* within the horizon δ.

Bond layout ("slots", ELL): point i has ``bond_slot_count`` = S slots; bond
b = k · s_k + i · s_i is slot k of point i and ``bond_neighbor[b]`` its neighbour j (−1: empty
slot). On CUDA the layout is column-major (s_k = n, s_i = 1): consecutive points of a slot
sit next to each other in memory, so a GPU warp reads 32
consecutive neighbour indices and intact flags at once (coalesced), and on a lattice grain
slot k is the same lattice offset ``slot_offset[k]`` for every point — the neighbours of 32
consecutive points are consecutive too and ξ = h · offset needs no position gather. Per bond
only the neighbour index (int32) and, in :class:`pd.state.State`, the intact flag (uint8) are
stored; |ξ| and the influence weight are recomputed in the kernels (the GPU kernels are
bandwidth bound). On the CPU it is row-major (s_k = 1, s_i = S): a thread walks one point's
slots in consecutive memory. :meth:`Model.bond_list` gives the bonds as host (src, dst, slot) arrays.

All points of a grain have the volume h³ (the solver kernels use V_j = V_i and gather no volume).

Per grain: K = E/(3(1−2ν)), G = E/(2(1+ν)), density, critical stretch s_c (eq. 2 with that
grain's G_c and horizon), spacing, horizon, lattice flag. Per point: grain index, reference
position, volume, weighted volume m_i = Σ_j ω β_ij |ξ|² V_j (β: partial-volume factor, see
:func:`partial_volume_factor`), and the ADR stiffness bound S_i (see :func:`stiffness_bound`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy.spatial import cKDTree

from geometry.checks import ConfigError, check_positive, check_range
from pd.constants import HORIZON_RATIO
from pd.strength import bulk_modulus, critical_stretch, shear_modulus

__all__ = [
    "Material",
    "Discretisation",
    "HORIZON_RATIO",
    "ModelBuilder",
    "Model",
    "partial_volume_factor",
    "influence_function",
    "lattice_isotropy_coefficient",
]


@dataclass(kw_only=True)
class Material:
    """Linear elastic brittle grain material (SI). Defaults: the paper's quartz sand (Table 1, §base case)."""

    youngs_modulus: float = 100.0e9  # Pa
    poisson_ratio: float = 0.15
    density: float = 2650.0  # kg/m³
    critical_energy_release_rate: float = 30.0  # J/m², G_c

    def __post_init__(self):
        check_positive("youngs_modulus", self.youngs_modulus)
        check_range("poisson_ratio", self.poisson_ratio, low=-1.0, high=0.5, low_inclusive=False, high_inclusive=False)
        check_positive("density", self.density)
        check_positive("critical_energy_release_rate", self.critical_energy_release_rate)

    @property
    def bulk_modulus(self) -> float:
        return bulk_modulus(self.youngs_modulus, self.poisson_ratio)

    @property
    def shear_modulus(self) -> float:
        return shear_modulus(self.youngs_modulus, self.poisson_ratio)


#: allowed lattice spacing h / d (Discretisation.spacing_ratio)
SPACING_RATIO_RANGE = (0.005, 0.5)


@dataclass(kw_only=True)
class Discretisation:
    """Lattice spacing h = spacing_ratio · d and horizon δ = horizon_ratio · h (paper: 0.055, 3.015)."""

    spacing_ratio: float = 0.055  # h / d
    horizon_ratio: float = HORIZON_RATIO  # δ / h
    partial_volume: bool = True  # partial-volume correction of bonds near |ξ| = δ

    def __post_init__(self):
        check_range("spacing_ratio", self.spacing_ratio, low=SPACING_RATIO_RANGE[0], high=SPACING_RATIO_RANGE[1])
        check_range("horizon_ratio", self.horizon_ratio, low=1.0, high=8.0, low_inclusive=False)
        if not isinstance(self.partial_volume, bool):
            raise ConfigError(f"partial_volume must be true or false, got {self.partial_volume!r}")


def influence_function(xi, length, horizon, spacing, partial_volume, aniso):
    """ω β for bond vectors ``xi`` (nb, 3): ω = 1 + a (Σ_k n_k⁴ − 3/5), β partial volume (host, float64)."""
    n = xi / length[:, None]
    w = 1.0 + aniso * ((n**4).sum(axis=1) - 0.6)
    return np.where(partial_volume, w * partial_volume_factor(length, horizon, spacing), w)


def lattice_isotropy_coefficient(horizon_ratio: float, partial_volume: bool) -> float:
    """a such that ω = 1 + a (Σ n_k⁴ − 3/5) makes the bond family's 4th moment Σ ω β |ξ|² n⊗n⊗n⊗n
    isotropic on the cubic lattice (M_zzzz = 3 M_xxzz). Without it the discrete deviatoric
    stiffness is cubic-anisotropic by ±10 % at δ = 3.015 h (E along a lattice axis 10 % low)."""
    r = float(horizon_ratio)
    k = np.arange(-int(np.ceil(r)), int(np.ceil(r)) + 1)
    x = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float64)
    length = np.linalg.norm(x, axis=1)
    sel = (length > 0) & (length <= r * (1 + 1e-9))
    x, length = x[sel], length[sel]
    n = x / length[:, None]
    beta = partial_volume_factor(length, r, 1.0) if partial_volume else np.ones_like(length)
    q = (n**4).sum(axis=1) - 0.6
    t = length**2 * (n[:, 2] ** 4 - 3.0 * n[:, 0] ** 2 * n[:, 2] ** 2)
    d0 = np.sum(beta * t)
    d1 = np.sum(beta * q * t)
    return float(-d0 / d1) if d1 != 0 else 0.0


def partial_volume_factor(length, horizon, spacing):
    """β(|ξ|) = 1 for |ξ| ≤ δ − h/2, (δ + h/2 − |ξ|)/h for δ − h/2 < |ξ| ≤ δ (bonds listed only to δ)."""
    length = np.asarray(length, dtype=np.float64)
    return np.where(length > horizon - 0.5 * spacing, (horizon + 0.5 * spacing - length) / spacing, 1.0)


def _lattice_slot_weights(offsets, slot_len, lattice, spacing, horizon, partial_volume, aniso) -> np.ndarray:
    """(G, S) table of ω β V_j for the slots of lattice grains (ξ = h · offset_k, V_j = h³;
    0 for slots beyond the grain's horizon and for every slot of a non-lattice grain): the
    solver kernels read it instead of evaluating the influence function per bond."""
    G, S = len(lattice), len(slot_len)
    table = np.zeros((G, S), dtype=np.float64)
    ok = slot_len > 0
    for g in np.flatnonzero(lattice):
        h = float(spacing[g])
        length = slot_len * h
        sel = ok & (length <= horizon[g] * (1.0 + 1e-6))
        xi = offsets[sel].astype(np.float64) * h
        w = influence_function(xi, length[sel], float(horizon[g]), h, bool(partial_volume[g]), float(aniso[g]))
        table[g, sel] = w * h**3
    return table


@dataclass
class _Grain:
    points: np.ndarray
    spacing: float
    horizon: float
    material: Material
    partial_volume: bool


class Model:
    """Static arrays of all grains (device arrays float32/int32; float64 host copies where noted)."""

    def __init__(self):
        self.device = None
        self.point_count = 0
        self.grain_count = 0
        self.bond_count = 0
        # per point (device)
        self.point_grain = None  # int32
        self.point_x = None  # vec3 reference position (m)
        self.point_volume = None  # float32 (m³)
        self.point_inv_weighted_volume = None  # float32, 1/m_i (m⁻⁵)
        self.point_stiffness = None  # float32 S_i (N/m⁴ per m displacement: force density per displacement)
        # bonds in slots (device): bond b = k * bond_slot_stride + i * bond_point_stride,
        # neighbour −1 = empty slot; column-major (strides n, 1) on CUDA, row-major (1, S) on CPU
        self.bond_slot_count = 0
        self.bond_slot_stride = 0
        self.bond_point_stride = 0
        self.bond_neighbor = None  # int32 (S * n)
        self.slot_offset = None  # vec3 (S): lattice offset of slot k in units of h (lattice grains)
        self.slot_length = None  # float32 (S): |slot_offset[k]| (units of h)
        self.grain_slot_weight = None  # float32 (G·S): ω β V_j of slot k on lattice grain g (m³; 0 elsewhere)
        # per grain (device)
        self.grain_point_start = None  # int32 (G+1)
        self.grain_lattice = None  # int32 1 = points on the cubic lattice (slot k = slot_offset[k])
        self.grain_bulk_modulus = None  # float32 K (Pa)
        self.grain_shear_modulus = None  # float32 G (Pa)
        self.grain_critical_stretch = None  # float32 s_c
        self.grain_horizon = None  # float32 δ (m)
        self.grain_spacing = None  # float32 h (m)
        self.grain_partial_volume = None  # int32 0/1
        self.grain_influence_aniso = None  # float32 a of ω = 1 + a (Σ n⁴ − 3/5)
        # host copies (float64 numpy)
        self.host_point_x = None
        self.host_point_volume = None
        self.host_point_grain = None
        self.host_grain_point_start = None
        self._host_slots = None  # int32 (S, n), made on first use (host_bond_neighbor_slots)
        self._topologies = []  # the distinct grain topologies (pd.model._Topology)
        self._grain_topology = None  # (G,) index into _topologies
        self._bond_list = None
        self._grain_bond_lists = None
        self.host_weighted_volume = None
        self.grain_materials: list[Material] = []
        self.host_grain_spacing = None
        self.host_grain_horizon = None
        self.host_grain_critical_stretch = None

    @property
    def host_bond_neighbor_slots(self) -> np.ndarray:
        """Neighbour of slot k of point i, (S, n) int32 (−1 = empty), the host copy of
        ``bond_neighbor`` (made from the grains' topologies on first use: 2 GB at 4 M points)."""
        if self._host_slots is None:
            self._host_slots = _slot_table(
                [self._topologies[t] for t in self._grain_topology], self.host_grain_point_start, self.bond_slot_count
            )
        return self._host_slots

    def grain_slice(self, g: int) -> slice:
        """Point index range of grain g."""
        return slice(int(self.host_grain_point_start[g]), int(self.host_grain_point_start[g + 1]))

    def bond_list(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All bonds as host arrays (src, dst, slot) int64, slot = flat index into the slot
        arrays (``bond_neighbor``, ``State.bond_intact``); ordered by slot index."""
        if self._bond_list is None:
            ell = self.host_bond_neighbor_slots
            k, src = np.nonzero(ell >= 0)
            dst = ell[k, src].astype(np.int64)
            self._bond_list = (src.astype(np.int64), dst, self.slot_index(k, src))
        return self._bond_list

    def grain_bond_list(self, g: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bonds of grain g: (src, dst) local point indices (0 … n_g − 1) and flat slot index (cached)."""
        if self._grain_bond_lists is None:
            self._grain_bond_lists = {}
        hit = self._grain_bond_lists.get(g)
        if hit is not None:
            return hit
        sl = self.grain_slice(g)
        blk = self._topologies[self._grain_topology[g]].slots  # local neighbours (−1 = empty)
        k, i = np.nonzero(blk >= 0)
        out = (i.astype(np.int64), blk[k, i].astype(np.int64), self.slot_index(k, sl.start + i))
        self._grain_bond_lists[g] = out
        return out

    def slot_index(self, k, i) -> np.ndarray:
        """Flat index of slot ``k`` of point ``i`` in the device slot arrays (int64)."""
        return (
            np.asarray(k, dtype=np.int64) * self.bond_slot_stride
            + np.asarray(i, dtype=np.int64) * self.bond_point_stride
        )

    def slot_word_layout(self, slots_per_word: int) -> tuple[int, int, int]:
        """(words per point, word slot stride, word point stride) of a per-slot field packed
        ``slots_per_word`` slots to a word (``SolverADR``'s 16-bit neighbour deltas, 4 per 64-bit
        word; ``State.bond_intact_bits``, 32 per 32-bit word): slots w·spw … w·spw + spw − 1 of
        point i sit in word w · s_w + i · p_w, laid out like the slots themselves: slot-major
        (s_w, p_w) = (n, 1) on CUDA, row-major (1, words per point) on the CPU."""
        words = -(-self.bond_slot_count // int(slots_per_word))
        point_stride = 1 if self.bond_point_stride == 1 else words
        return words, self.bond_slot_stride, point_stride

    def grain_volume(self, g: int) -> float:
        """PD volume Σ V_i of grain g (m³, float64)."""
        return float(self.host_point_volume[self.grain_slice(g)].sum())


class ModelBuilder:
    """Collects grains, then :meth:`finalize` builds one :class:`Model` (slot bond layout)."""

    def __init__(self):
        self._grains: list[_Grain] = []

    @property
    def grain_count(self) -> int:
        return len(self._grains)

    def add_grain(
        self,
        points=None,
        *,
        mesh=None,
        spacing: float,
        horizon: float,
        material: Material,
        partial_volume: bool = True,
        origin=None,
    ) -> int:
        """Add one grain: lattice ``points`` (n, 3) m, or a watertight ``mesh`` discretised at ``spacing``.

        ``horizon`` δ must exceed ``spacing`` h. Returns the grain index.
        """
        check_positive("spacing", spacing)
        check_positive("horizon", horizon)
        if not horizon > spacing:
            raise ConfigError(
                f"horizon = {horizon!r} m must be larger than spacing = {spacing!r} m "
                f"(allowed range: horizon in ({spacing!r}, inf), i.e. horizon_ratio > 1)"
            )
        if not isinstance(material, Material):
            raise ConfigError("material must be a pd.model.Material")
        if points is None:
            if mesh is None:
                raise ConfigError("add_grain needs points or a mesh")
            if not getattr(mesh, "is_watertight", False):
                raise ConfigError("mesh: grain mesh is not watertight (closed surface required)")
            from geometry.lattice import lattice_points

            points = lattice_points(mesh, spacing, origin=origin)
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) < 2:
            raise ConfigError(
                f"grain has {len(pts)} material points; spacing = {spacing!r} m is too coarse for this grain "
                "(need at least 2 points)"
            )
        self._grains.append(_Grain(pts, float(spacing), float(horizon), material, bool(partial_volume)))
        return len(self._grains) - 1

    def finalize(self, device=None, *, slot_major: bool | None = None) -> Model:
        """Build the slot bond layout (module doc), weighted volumes and stiffness bounds; copy to ``device``.

        Lattice grains (points on the cubic lattice of their spacing, to 10⁻⁶ h) find their
        neighbours through a dense index grid and the stencil of lattice offsets within the
        horizon (no tree search); other point sets use a cKDTree. The family sums run as
        Warp kernels (float64) on ``device``. ``slot_major``: column-major slot layout (default:
        on CUDA devices only)."""
        if not self._grains:
            raise ConfigError("ModelBuilder.finalize: no grains added")
        # one stencil for the whole model: slot k of every lattice grain is offset stencil[k]
        # (a grain with a smaller δ/h leaves the slots beyond its horizon empty)
        stencil = _stencil(max(gr.horizon / gr.spacing for gr in self._grains))
        topo_cache = {}  # grains with the same relative point positions share one neighbour search
        topos = []
        topo_index = np.zeros(len(self._grains), dtype=np.int32)
        for g, gr in enumerate(self._grains):
            key = _topology_key(gr)
            if key not in topo_cache:
                topo_cache[key] = (len(topo_cache), _grain_topology(g, gr, stencil))
            topo_index[g], t = topo_cache[key]
            topos.append(t)
        unique = [t for _k, t in sorted(topo_cache.values(), key=lambda kt: kt[0])]
        slot_count = max(len(stencil), max(t.slots.shape[0] for t in topos))
        G = len(self._grains)
        counts = np.array([len(gr.points) for gr in self._grains], dtype=np.int64)
        starts = np.zeros(G + 1, dtype=np.int64)
        np.cumsum(counts, out=starts[1:])
        n = int(starts[-1])
        if slot_count * n >= 2**31 - 1:
            raise ConfigError(
                f"too many bond slots ({slot_count} × {n} points) for int32 indices; use fewer grains per model"
            )
        nb_total = int(sum(t.bond_count for t in topos))
        x = np.concatenate([gr.points for gr in self._grains])
        vol = np.concatenate([np.full(len(gr.points), gr.spacing**3) for gr in self._grains])
        pgrain = np.repeat(np.arange(G, dtype=np.int32), counts)
        lattice = np.array([1 if t.lattice else 0 for t in topos], dtype=np.int32)

        # per-grain material and discretisation
        h = np.array([gr.spacing for gr in self._grains])
        dlt = np.array([gr.horizon for gr in self._grains])
        kmod = np.array([gr.material.bulk_modulus for gr in self._grains])
        gmod = np.array([gr.material.shear_modulus for gr in self._grains])
        sc = np.array(
            [
                critical_stretch(
                    gr.material.critical_energy_release_rate,
                    gr.material.youngs_modulus,
                    gr.material.poisson_ratio,
                    gr.horizon,
                )
                for gr in self._grains
            ]
        )
        pv = np.array([1 if gr.partial_volume else 0 for gr in self._grains], dtype=np.int32)
        aniso = np.array(
            [lattice_isotropy_coefficient(gr.horizon / gr.spacing, gr.partial_volume) for gr in self._grains]
        )

        m = Model()
        m.device = wp.get_device(device)
        m.point_count = n
        m.grain_count = G
        m.bond_count = nb_total
        m.bond_slot_count = slot_count
        d = m.device
        f32 = lambda a: wp.array(np.asarray(a, dtype=np.float32), dtype=wp.float32, device=d)  # noqa: E731
        f64 = lambda a: wp.array(np.asarray(a, dtype=np.float64), dtype=wp.float64, device=d)  # noqa: E731
        m.point_grain = wp.array(pgrain, dtype=wp.int32, device=d)
        m.point_x = wp.array(x.astype(np.float32), dtype=wp.vec3, device=d)
        m.point_volume = f32(vol)
        if slot_major is None:
            slot_major = d.is_cuda
        if slot_major:  # column-major: a warp's threads read consecutive slots of one k (coalesced)
            m.bond_slot_stride, m.bond_point_stride = n, 1
        else:  # row-major: one CPU thread walks a point's slots in consecutive memory
            m.bond_slot_stride, m.bond_point_stride = 1, slot_count
        # the slot table is written on the device from the distinct topologies (no host table)
        from pd import model_kernels as MK

        sizes = np.array([t.slots.size for t in unique], dtype=np.int64)
        m.bond_neighbor = wp.empty(slot_count * n, dtype=wp.int32, device=d)
        wp.launch(
            MK.fill_slots_kernel,
            dim=(slot_count, n),
            inputs=[
                m.bond_slot_stride,
                m.bond_point_stride,
                m.point_grain,
                wp.array(starts.astype(np.int32), dtype=wp.int32, device=d),
                wp.array(topo_index, dtype=wp.int32, device=d),
                wp.array(np.cumsum(sizes) - sizes, dtype=wp.int64, device=d),
                wp.array(np.array([t.slots.shape[0] for t in unique], dtype=np.int32), dtype=wp.int32, device=d),
                wp.array(np.array([t.slots.shape[1] for t in unique], dtype=np.int32), dtype=wp.int32, device=d),
                wp.array(np.concatenate([t.slots32.reshape(-1) for t in unique]), dtype=wp.int32, device=d),
            ],
            outputs=[m.bond_neighbor],
            device=d,
        )
        m._topologies = unique
        m._grain_topology = topo_index
        offsets = np.zeros((slot_count, 3), dtype=np.float32)
        offsets[: len(stencil)] = stencil
        m.slot_offset = wp.array(offsets, dtype=wp.vec3, device=d)
        slot_len = np.linalg.norm(offsets.astype(np.float64), axis=1)
        m.slot_length = f32(slot_len)
        m.grain_slot_weight = f32(_lattice_slot_weights(offsets, slot_len, lattice, h, dlt, pv, aniso).reshape(-1))
        m.grain_lattice = wp.array(lattice, dtype=wp.int32, device=d)
        m.grain_point_start = wp.array(starts.astype(np.int32), dtype=wp.int32, device=d)
        m.grain_bulk_modulus = f32(kmod)
        m.grain_shear_modulus = f32(gmod)
        m.grain_critical_stretch = f32(sc)
        m.grain_horizon = f32(dlt)
        m.grain_spacing = f32(h)
        m.grain_partial_volume = wp.array(pv, dtype=wp.int32, device=d)
        m.grain_influence_aniso = f32(aniso)

        # weighted volume m_i, family area A_i and the ADR stiffness bound S_i (float64 kernels)
        x64 = wp.array(x, dtype=wp.vec3d, device=d)
        fam = MK.Family64()
        fam.slot_stride, fam.point_stride, fam.slot_count = m.bond_slot_stride, m.bond_point_stride, slot_count
        fam.point_grain, fam.point_x, fam.point_volume = m.point_grain, x64, f64(vol)
        fam.bond_neighbor, fam.slot_offset, fam.grain_lattice = m.bond_neighbor, m.slot_offset, m.grain_lattice
        fam.grain_horizon, fam.grain_spacing = f64(dlt), f64(h)
        fam.grain_partial_volume, fam.grain_influence_aniso = m.grain_partial_volume, f64(aniso)
        mvol = wp.empty(n, dtype=wp.float64, device=d)
        area = wp.empty(n, dtype=wp.float64, device=d)
        wp.launch(MK.family_sums_kernel, dim=n, inputs=[fam], outputs=[mvol, area], device=d)
        stiff = wp.empty(n, dtype=wp.float64, device=d)
        wp.launch(
            MK.stiffness_bound_kernel, dim=n, inputs=[fam, f64(kmod), f64(gmod), mvol, area], outputs=[stiff], device=d
        )
        mvol_h = mvol.numpy()
        m.point_inv_weighted_volume = f32(1.0 / mvol_h)
        m.point_stiffness = f32(stiff.numpy())

        m.host_grain_partial_volume = pv
        m.host_grain_influence_aniso = aniso
        m.host_grain_lattice = lattice
        m.host_slot_offset = offsets
        m.host_point_x = x
        m.host_point_volume = vol
        m.host_point_grain = pgrain
        m.host_grain_point_start = starts
        m.host_weighted_volume = mvol_h
        m.grain_materials = [gr.material for gr in self._grains]
        m.host_grain_spacing = h
        m.host_grain_horizon = dlt
        m.host_grain_critical_stretch = sc
        return m


@dataclass
class _Topology:
    lattice: bool
    slots: np.ndarray  # (slot count, n) int64 local neighbour index, −1 = empty

    def __post_init__(self):
        self.slots32 = self.slots.astype(np.int32)
        self.empty = self.slots < 0
        self.bond_count = int(self.slots.size - np.count_nonzero(self.empty))


def _topology_key(gr) -> tuple:
    """Grains with equal keys have the same neighbour slots: a lattice grain (points on the cubic
    lattice of its spacing to 10⁻⁶ h, the test of :func:`_grain_topology`) by its integer lattice
    sites and δ/h, whatever its size (spheres of one spacing ratio share one); any other by its
    exact relative positions, horizon and spacing."""
    rel = np.ascontiguousarray(gr.points - gr.points.min(axis=0))
    q = rel / gr.spacing
    iq = np.rint(q)
    if np.max(np.abs(q - iq), initial=0.0) < 1e-6:
        sites = np.ascontiguousarray(iq.astype(np.int64))
        return (
            "lattice",
            len(rel),
            round(gr.horizon / gr.spacing, 9),
            hashlib.blake2b(sites.tobytes(), digest_size=16).digest(),
        )
    return ("points", len(rel), gr.horizon, gr.spacing, hashlib.blake2b(rel.tobytes(), digest_size=16).digest())


def _slot_table(topos, starts, slot_count: int, chunk_points: int = 1 << 18) -> np.ndarray:
    """The model's (slot count, n) int32 neighbour table: grain g's block is its topology's slots
    + starts[g] (−1 = empty, also in the slots beyond its topology's). Consecutive grains of one
    topology are filled together, ``chunk_points`` points at a time (int32 throughout)."""
    n = int(starts[-1])
    ell = np.empty((slot_count, n), dtype=np.int32)
    G = len(topos)
    g = 0
    while g < G:
        t = topos[g]
        k, nt = t.slots.shape
        e = g + 1
        while e < G and topos[e] is t and e - g < max(1, chunk_points // max(nt, 1)):
            e += 1
        a, b = int(starts[g]), int(starts[e])
        vals = t.slots32[:, None, :] + starts[g:e].astype(np.int32)[None, :, None]
        np.copyto(vals, np.int32(-1), where=t.empty[:, None, :])
        ell[:k, a:b] = vals.reshape(k, b - a)
        ell[k:, a:b] = -1
        g = e
    return ell


def _stencil(horizon_ratio: float) -> np.ndarray:
    """Integer lattice offsets o ≠ 0 with |o| ≤ δ/h (lexicographic order): the slots of a lattice grain."""
    r = float(horizon_ratio) * (1.0 + 1e-9)
    k = np.arange(-int(np.floor(r)), int(np.floor(r)) + 1)
    o = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    r2 = (o**2).sum(axis=1)
    return o[(r2 > 0) & (r2 <= r * r)].astype(np.float64)


def _grain_topology(g: int, gr: _Grain, stencil: np.ndarray) -> _Topology:
    """Neighbour slots of one grain (bonds to all points within the horizon). On a lattice grain
    slot k is the model's ``stencil[k]`` (offsets in units of h; those beyond this grain's δ/h
    stay empty)."""
    pts = gr.points
    n = len(pts)
    q = (pts - pts.min(axis=0)) / gr.spacing
    iq = np.rint(q)
    dims = iq.max(axis=0) + 1
    if np.max(np.abs(q - iq)) < 1e-6 and np.prod(dims) <= 64 * n + 4096:
        iq = iq.astype(np.int64)
        dims = dims.astype(np.int64)
        st = stencil.astype(np.int64)
        pad = int(np.abs(st).max(initial=0))
        pdims = dims + 2 * pad
        grid = np.full(int(np.prod(pdims)), -1, dtype=np.int64)  # padded: no bounds checks
        stride = np.array([pdims[1] * pdims[2], pdims[2], 1], dtype=np.int64)
        lin = (iq + pad) @ stride
        if len(np.unique(lin)) != n:
            raise ConfigError(f"grain {g}: coincident material points (two points on one lattice site)")
        grid[lin] = np.arange(n)
        slots = grid[lin[None, :] + (st @ stride)[:, None]]  # (S, n) gather, −1 off the grain
        r = gr.horizon / gr.spacing * (1.0 + 1e-9)
        slots[(st**2).sum(axis=1) > r * r] = -1  # beyond this grain's horizon
        topo = _Topology(True, slots)
    else:
        tree = cKDTree(pts)
        pairs = tree.query_pairs(r=gr.horizon * (1.0 + 1e-9), output_type="ndarray")
        i = np.concatenate([pairs[:, 0], pairs[:, 1]]) if len(pairs) else np.zeros(0, dtype=np.int64)
        j = np.concatenate([pairs[:, 1], pairs[:, 0]]) if len(pairs) else np.zeros(0, dtype=np.int64)
        order = np.lexsort((j, i))
        i, j = i[order], j[order]
        cnt = np.bincount(i, minlength=n)
        off = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(cnt, out=off[1:])
        rank = np.arange(len(i)) - off[i]
        slots = np.full((max(int(cnt.max(initial=0)), 1), n), -1, dtype=np.int64)
        slots[rank, i] = j
        topo = _Topology(False, slots)
    counts = np.count_nonzero(topo.slots >= 0, axis=0)
    if counts.sum() == 0:
        raise ConfigError(f"grain {g}: no bonds within horizon = {gr.horizon!r} m (spacing {gr.spacing!r} m)")
    if np.any(counts == 0):
        raise ConfigError(
            f"grain {g}: {int(np.sum(counts == 0))} of {n} points have no bonds within horizon = "
            f"{gr.horizon!r} m (isolated points; give each point a neighbour closer than the horizon)"
        )
    return topo


def stiffness_bound(src, nbr, w, length, mvol, area, kmod, gmod):
    """Gershgorin bound S_i ≥ Σ_j ‖∂f_i/∂u_j‖ of the linearised state-based operator (N/m⁴ per m).

    With t_ij + t_ji = ω[(c_i θ_i + c_j θ_j)|ξ| + (b_i + b_j) e], c = (3K − 5G)/m, b = 15G/m,
    θ_i = (3/m_i) Σ ω β |ξ| e V:  S_i = 2 Σ_j w_ij (b_i + b_j) + 6 |c_i| A_i²/m_i
    + 6 Σ_j w_ij |ξ| |c_j| A_j/m_j, with w_ij = ω β V_j and A_i = Σ_j w_ij |ξ|.
    ADR uses λ_ii = ¼ Δt² S_i (Kilic & Madenci 2010).
    """
    n = len(mvol)
    b = 15.0 * gmod / mvol
    c = np.abs(3.0 * kmod - 5.0 * gmod) / mvol
    s = 2.0 * np.bincount(src, weights=w * (b[src] + b[nbr]), minlength=n)
    s += 6.0 * c * area**2 / mvol
    s += 6.0 * np.bincount(src, weights=w * length * c[nbr] * area[nbr] / mvol[nbr], minlength=n)
    return s
