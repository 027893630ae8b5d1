"""Warp kernel of one ADR iteration with one grain per thread block and the grain in shared
memory (``ADROptions.grain_block``; docs/pd.md "GPU"): dilatation, force state, the ADR
damping sums (reduced per block: one atomic per grain, not one per point) and the ADR update
in one launch, instead of the three launches of :mod:`pd.solver_kernels`.

The grain's u, 1/m and θ live in shared memory (20 B a point, ``max_points`` a static tile
size), so a neighbour's values are read from there instead of L1/L2; neighbour indices and
intact flags still stream from global memory, each loaded one slot ahead of its use. For what the coupling's PD batch runs: lattice
grains, no bond breaking inside the iteration (``SolverADR.allow_breaking`` = False: bonds
break at the checks, :meth:`pd.solver.SolverADR.break_bonds`), point loads, no platens. The
arithmetic and its order are those of the three kernels, so on the CPU (one lane per block)
θ and f are the same bit for bit; the per-grain sums differ by float rounding (one add per
block), and through the damping so do the iterates.
"""
from __future__ import annotations

import functools

import warp as wp

from pd.solver_kernels import adr_damping, adr_stiffness_term, adr_velocity, bond_extension, bond_force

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
    def grain_block_iteration_kernel(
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
        damping_max: float,
        broken_contact: float,
        # Loads:
        ext_force: wp.array(dtype=wp.vec3),
        ext_scale0: wp.array(dtype=wp.float32),
        ext_dscale: wp.array(dtype=wp.float32),
        ramp: float,
        # State in:
        u_in: wp.array(dtype=wp.vec3),
        v_in: wp.array(dtype=wp.vec3),
        force_old_in: wp.array(dtype=wp.vec3),
        bond_intact: wp.array(dtype=wp.uint8),
        sum_row0: int,
        sum_row_next: int,
        # State out:
        dilatation: wp.array(dtype=wp.float32),
        force: wp.array(dtype=wp.vec3),
        u_out: wp.array(dtype=wp.vec3),
        v_out: wp.array(dtype=wp.vec3),
        force_old: wp.array(dtype=wp.vec3),
        grain_sums: wp.array2d(dtype=wp.float32),
    ):
        """One ADR iteration of grain g (block g): θ_i = (3/m_i) Σ_j ω β |ξ| e V_j; f_i = Σ_j
        (t_ij + t_ji) V_j + b_i (eq. 1, with the broken-bond contact term); the damping sums
        Σ u·K̃u, Σ u·u; c = 2 sqrt(uᵀK̃u/uᵀu) ∈ [0, c_max]; v⁺ = ((2 − cΔt) v + 2Δt f/λ)/(2 + cΔt),
        u⁺ = u + Δt v⁺; residual and external-load sums (pd.solver_kernels: dilatation, force and
        ADR update kernels). In place (out = in) is allowed: neighbours are read from the shared
        copy of u_in, and each point's own values are read before they are written."""
        g, lane = wp.tid()
        s = grain_point_start[g]
        n = grain_point_start[g + 1] - s
        tu = wp.tile_load(u_in, shape=NMAX, offset=s, storage="shared")
        tm = wp.tile_load(point_inv_weighted_volume, shape=NMAX, offset=s, storage="shared")
        tth = wp.tile_zeros(shape=NMAX, dtype=wp.float32, storage="shared")
        active = grain_active[g] != 0
        if lane == 0:  # the next iteration's sums start from zero (the ADR update kernel's job)
            for k in range(8):
                grain_sums[sum_row_next + g, k] = 0.0
        h = grain_spacing[g]
        delta = grain_horizon[g]
        kk = grain_bulk_modulus[g]
        gg = grain_shear_modulus[g]
        ck = 3.0 * kk - 5.0 * gg
        cb = 15.0 * gg
        c_contact = broken_contact * 18.0 * kk / (3.14159265 * delta * delta * delta * delta)
        load = ext_scale0[g] + ramp * ext_dscale[g]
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
                # the next slot's neighbour index and flag are loaded one slot ahead, so the
                # global-memory latency is not on the chain of the shared-memory gathers
                jn = bond_neighbor[i * point_stride]
                fn = bond_intact[i * point_stride]
                for k in range(slot_count):
                    j = jn
                    fl = fn
                    if k + 1 < slot_count:
                        bn = (k + 1) * slot_stride + i * point_stride
                        jn = bond_neighbor[bn]
                        fn = bond_intact[bn]
                    if j >= 0 and fl != wp.uint8(0):
                        xi = slot_offset[k] * h
                        length = slot_length[k] * h
                        w = grain_slot_weight[g * slot_count + k]
                        e = bond_extension(xi, wp.tile_extract(tu, j - s) - ui, length)
                        acc += w * length * e
                theta = 3.0 * wp.tile_extract(tm, p) * acc
                dilatation[i] = theta
            wp.tile_scatter_masked(tth, p, theta, mine)
        # pass 2: force state and the damping sums of this iteration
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
                jn = bond_neighbor[i * point_stride]
                fn = bond_intact[i * point_stride]
                for k in range(slot_count):
                    j = jn
                    intact = fn != wp.uint8(0)
                    if k + 1 < slot_count:
                        bn = (k + 1) * slot_stride + i * point_stride
                        jn = bond_neighbor[bn]
                        fn = bond_intact[bn]
                    if j >= 0 and (intact or c_contact > 0.0):
                        jl = j - s
                        inv_mj = wp.tile_extract(tm, jl)
                        f += bond_force(slot_offset[k] * h, slot_length[k] * h, grain_slot_weight[g * slot_count + k],
                                        wp.tile_extract(tu, jl) - ui, intact,
                                        ai + ck * wp.tile_extract(tth, jl) * inv_mj, bi + cb * inv_mj, c_contact, vj)
                f += ext_force[i] * load
                force[i] = f
                num += adr_stiffness_term(ui, v_in[i], f, force_old_in[i], mass_scale * point_stiffness[i], dt)
                den += wp.dot(ui, ui)
        # the grain's sums are complete within the block: no other launch needed for the damping
        num_g = wp.tile_extract(wp.tile_sum(wp.tile(num)), 0)
        den_g = wp.tile_extract(wp.tile_sum(wp.tile(den)), 0)
        c_g = adr_damping(num_g, den_g, damping_max)
        # pass 3: ADR update (no platens), residual and external-load sums
        res = float(0.0)
        ext = float(0.0)
        for r in range(rounds):
            p = r * nb + lane
            if active and p < n:
                i = s + p
                vol = point_volume[i]
                lam = mass_scale * point_stiffness[i]
                f = force[i]
                vn = adr_velocity(v_in[i], f, c_g, dt, lam)
                u_out[i] = wp.tile_extract(tu, p) + vn * dt
                v_out[i] = vn
                force_old[i] = f
                bext = ext_force[i] * (load * vol)
                ext += wp.dot(bext, bext)
                res += wp.dot(f, f) * vol * vol
        res_g = wp.tile_extract(wp.tile_sum(wp.tile(res)), 0)
        ext_g = wp.tile_extract(wp.tile_sum(wp.tile(ext)), 0)
        if lane == 0 and active:
            # rows of pd.solver_kernels.SUM_*: stiffness num / den, residual, external load
            wp.atomic_add(grain_sums, sum_row0 + g, 0, num_g)
            wp.atomic_add(grain_sums, sum_row0 + g, 1, den_g)
            wp.atomic_add(grain_sums, sum_row0 + g, 2, res_g)
            wp.atomic_add(grain_sums, sum_row0 + g, 3, ext_g)

    return grain_block_iteration_kernel
