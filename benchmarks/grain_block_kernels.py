"""Prototype for issue 9: the dilatation and force passes of one ADR iteration with one grain
per thread block and the grain's displacements, weighted volumes and dilatations in shared
memory (docs/pd.md "GPU"), timed against the production pair by ``bench_pd.py --grain-block``.

Lattice grains only (ξ = h · offset_k from the slot tables), no bond breaking, no strength
scatter (the bench_pd set-up); the arithmetic, its order and the outputs are those of
:func:`pd.solver_kernels.bond_kernels` with ``allow_breaking`` = 0 — θ, f (with the broken-bond
contact term and the external load) and the two ADR damping sums, here reduced per block and
added once per grain — so the CPU gives the production θ and f bit for bit (the sums to float
rounding: one add per block instead of one per point). Neighbour indices and intact
flags still stream from global memory (5 B per slot per pass); the neighbour's u, θ and 1/m come
from shared memory instead of L1/L2. A grain must have ≤ ``max_points`` points (a static tile
size: shared memory per block = 20 B · max_points).
"""
from __future__ import annotations

import functools

import warp as wp

from pd.solver_kernels import bond_extension

wp.set_module_options({"enable_backward": False})


@functools.lru_cache(maxsize=None)
def grain_block_kernel(max_points: int, fast_math: bool = False):
    """The kernel for grains of at most ``max_points`` points (a multiple of the block size on
    CUDA; the CPU runs one lane per block). Launch with ``wp.launch_tiled(dim=[grains],
    block_dim=256)``."""
    NMAX = int(max_points)
    opts = {"module": "unique", "enable_backward": False}
    if fast_math:
        opts["module_options"] = {"fast_math": True}

    @wp.kernel(**opts)
    def grain_block_bonds_kernel(
        # Model:
        slot_stride: int,
        point_stride: int,
        slot_count: int,
        grain_point_start: wp.array(dtype=wp.int32),
        point_volume: wp.array(dtype=wp.float32),
        point_inv_weighted_volume: wp.array(dtype=wp.float32),
        point_stiffness: wp.array(dtype=wp.float32),
        bond_neighbor: wp.array(dtype=wp.int32),
        slot_offset: wp.array(dtype=wp.vec3),
        slot_length: wp.array(dtype=wp.float32),
        grain_slot_weight: wp.array(dtype=wp.float32),
        grain_horizon: wp.array(dtype=wp.float32),
        grain_spacing: wp.array(dtype=wp.float32),
        grain_bulk_modulus: wp.array(dtype=wp.float32),
        grain_shear_modulus: wp.array(dtype=wp.float32),
        grain_active: wp.array(dtype=wp.int32),
        mass_scale: float,
        dt: float,
        broken_contact: float,
        # Loads:
        ext_force: wp.array(dtype=wp.vec3),
        ext_scale0: wp.array(dtype=wp.float32),
        ext_dscale: wp.array(dtype=wp.float32),
        ramp: float,
        # State in:
        u: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        force_old: wp.array(dtype=wp.vec3),
        bond_intact: wp.array(dtype=wp.uint8),
        # State out:
        dilatation: wp.array(dtype=wp.float32),
        force: wp.array(dtype=wp.vec3),
        grain_sums: wp.array2d(dtype=wp.float32),
        sum_row0: int,
    ):
        """θ_i = (3/m_i) Σ_j ω β |ξ| e V_j, then f_i = Σ_j (t_ij + t_ji) V_j + b_i and the ADR
        sums Σ u·K̃u, Σ u·u of grain g (pd.solver_kernels.bond_kernels)."""
        g, lane = wp.tid()
        s = grain_point_start[g]
        n = grain_point_start[g + 1] - s
        tu = wp.tile_load(u, shape=NMAX, offset=s, storage="shared")
        tm = wp.tile_load(point_inv_weighted_volume, shape=NMAX, offset=s, storage="shared")
        tth = wp.tile_zeros(shape=NMAX, dtype=wp.float32, storage="shared")
        active = grain_active[g] != 0
        h = grain_spacing[g]
        delta = grain_horizon[g]
        kk = grain_bulk_modulus[g]
        gg = grain_shear_modulus[g]
        ck = 3.0 * kk - 5.0 * gg
        cb = 15.0 * gg
        c_contact = broken_contact * 18.0 * kk / (3.14159265 * delta * delta * delta * delta)
        nb = wp.block_dim()
        rounds = (NMAX + nb - 1) // nb
        # pass 1: dilatation of every point of the grain into shared memory
        for r in range(rounds):
            p = r * nb + lane
            mine = active and p < n
            theta = float(0.0)
            if mine:
                i = s + p
                ui = wp.tile_extract(tu, p)
                acc = float(0.0)
                for k in range(slot_count):
                    b = k * slot_stride + i * point_stride
                    j = bond_neighbor[b]
                    if j >= 0 and bond_intact[b] != wp.uint8(0):
                        xi = slot_offset[k] * h
                        length = slot_length[k] * h
                        w = grain_slot_weight[g * slot_count + k]
                        e = bond_extension(xi, wp.tile_extract(tu, j - s) - ui, length)
                        acc += w * length * e
                theta = 3.0 * wp.tile_extract(tm, p) * acc
                dilatation[i] = theta
            wp.tile_scatter_masked(tth, p, theta, mine)
        # pass 2: force state, external load, ADR damping sums
        num = float(0.0)
        den = float(0.0)
        for r in range(rounds):
            p = r * nb + lane
            if active and p < n:
                i = s + p
                inv_mi = wp.tile_extract(tm, p)
                ai = ck * wp.tile_extract(tth, p) * inv_mi
                bi = cb * inv_mi
                ui = wp.tile_extract(tu, p)
                vj = point_volume[i]
                f = wp.vec3(0.0)
                for k in range(slot_count):
                    b = k * slot_stride + i * point_stride
                    j = bond_neighbor[b]
                    intact = bond_intact[b] != wp.uint8(0)
                    if j >= 0 and (intact or c_contact > 0.0):
                        jl = j - s
                        xi = slot_offset[k] * h
                        length = slot_length[k] * h
                        w = grain_slot_weight[g * slot_count + k]
                        eta = wp.tile_extract(tu, jl) - ui
                        y = xi + eta
                        ly = wp.length(y)
                        e = wp.dot(xi * 2.0 + eta, eta) / (ly + length)
                        if intact:
                            inv_mj = wp.tile_extract(tm, jl)
                            t = w * ((ai + ck * wp.tile_extract(tth, jl) * inv_mj) * length + (bi + cb * inv_mj) * e)
                            f += y * (t / wp.max(ly, 1.0e-30))
                        elif e < 0.0:
                            f += y * (c_contact * e / length * vj / wp.max(ly, 1.0e-30))
                f += ext_force[i] * (ext_scale0[g] + ramp * ext_dscale[g])
                force[i] = f
                lam = mass_scale * point_stiffness[i]
                vi = v[i]
                fo = force_old[i]
                num_i = float(0.0)  # per point first, as the production kernel adds it
                for c in range(3):
                    if vi[c] != 0.0:
                        num_i += ui[c] * ui[c] * (-(f[c] - fo[c]) / (lam * dt * vi[c]))
                num += num_i
                den += wp.dot(ui, ui)
        # one atomic per grain instead of one per point
        tnum = wp.tile_sum(wp.tile(num))
        tden = wp.tile_sum(wp.tile(den))
        if lane == 0 and active:
            wp.atomic_add(grain_sums, sum_row0 + g, 0, wp.tile_extract(tnum, 0))
            wp.atomic_add(grain_sums, sum_row0 + g, 1, wp.tile_extract(tden, 0))

    return grain_block_bonds_kernel
