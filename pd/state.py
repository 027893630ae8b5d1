"""PD state: what changes during an ADR solve (device arrays, float32)."""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["State"]


class State:
    """Per point: displacement u (m), velocity v (m per fictitious time), force density f and
    the previous iteration's f_old (N/m³), dilatation θ, damage φ = 1 − Σμw/Σw; per bond slot
    (pd.model layout, b = k · n + i): the intact flag μ (uint8, irreversible 1 → 0; 0 on empty
    slots), and the same flags as a bit mask ``bond_intact_bits`` (uint32, bit k % 32 of word
    k // 32 of point i, words laid out by :meth:`pd.model.Model.slot_word_layout`; read by the
    solver's bond kernels with "compact_prefetch" slot loads, ``ADRTuning.force_slot_loads``, the
    CUDA default, and ``dilatation_slot_loads``).

    The mask is never stale: the state's own writers (init, :meth:`reset`, :meth:`copy_from`,
    :meth:`set_bond_intact_list`) and the solver (its bond breaking, out-of-place steps) keep
    both in step. Code that writes ``bond_intact`` directly must call :meth:`sync_intact_bits`
    afterwards."""

    def __init__(self, model):
        d = model.device
        n = model.point_count
        self.device = d
        self.model = model
        self.u = wp.zeros(n, dtype=wp.vec3, device=d)
        self.v = wp.zeros(n, dtype=wp.vec3, device=d)
        self.force = wp.zeros(n, dtype=wp.vec3, device=d)
        self.force_old = wp.zeros(n, dtype=wp.vec3, device=d)
        self.dilatation = wp.zeros(n, dtype=wp.float32, device=d)
        self.damage = wp.zeros(n, dtype=wp.float32, device=d)
        self.bond_intact = wp.empty(model.bond_slot_count * n, dtype=wp.uint8, device=d)
        words, _, self.bits_point_stride = model.slot_word_layout(32)
        self.bond_intact_bits = wp.empty(words * n, dtype=wp.uint32, device=d)
        #: count of writes to ``u`` other than the solver's ADR update (the state's own methods
        #: bump it; code that writes ``u`` directly between solver steps calls :meth:`note_u_written`):
        #: the solver's packed loads repack u only when it changed (pd.solver.SolverADR)
        self.u_version = 0
        self._init_intact()

    def note_u_written(self) -> None:
        """Say that ``u`` was written directly (e.g. ``u.assign``) after a solver step, so the
        next step repacks it for the packed bond kernels."""
        self.u_version += 1

    def _init_intact(self):
        from pd import model_kernels as MK

        wp.launch(
            MK.init_intact_kernel,
            dim=len(self.bond_intact),
            inputs=[self.model.bond_neighbor],
            outputs=[self.bond_intact],
            device=self.device,
        )
        self.sync_intact_bits()

    def sync_intact_bits(self) -> None:
        """``bond_intact_bits`` from ``bond_intact`` (one launch on the state's device): after
        any write to ``bond_intact`` that bypasses the state's and the solver's methods."""
        from pd import model_kernels as MK

        m = self.model
        words = m.slot_word_layout(32)[0]
        wp.launch(
            MK.intact_bits_kernel,
            dim=(words, m.point_count),
            inputs=[
                m.bond_slot_stride,
                m.bond_point_stride,
                m.bond_slot_count,
                self.bits_point_stride,
                self.bond_intact,
            ],
            outputs=[self.bond_intact_bits],
            device=self.device,
        )

    def reset(self):
        """Undeformed, all bonds intact."""
        for a in (self.u, self.v, self.force, self.force_old, self.dilatation, self.damage):
            a.zero_()
        self.note_u_written()
        self._init_intact()

    def zero_motion(self, points) -> None:
        """u = v = 0 at the points ``points`` (host indices) in one launch on the state's device:
        only the indices travel, not the state."""
        from pd import model_kernels as MK

        idx = np.asarray(points, dtype=np.int32).reshape(-1)
        if idx.size:
            wp.launch(
                MK.zero_motion_kernel,
                dim=idx.size,
                inputs=[wp.array(idx, dtype=wp.int32, device=self.device)],
                outputs=[self.u, self.v],
                device=self.device,
            )
            self.note_u_written()

    def zero_motion_where(self, point_mask) -> None:
        """u = v = 0 at the points where ``point_mask`` (device uint8 array, one per point) ≠ 0:
        one launch, nothing travels."""
        from pd import model_kernels as MK

        wp.launch(
            MK.zero_motion_masked_kernel,
            dim=len(self.u),
            inputs=[point_mask],
            outputs=[self.u, self.v],
            device=self.device,
        )
        self.note_u_written()

    def copy_from(self, other: "State"):
        for name in ("u", "v", "force", "force_old", "dilatation", "damage", "bond_intact", "bond_intact_bits"):
            wp.copy(getattr(self, name), getattr(other, name))
        self.note_u_written()

    def bond_intact_list(self) -> np.ndarray:
        """Intact flags (uint8) of the bonds in :meth:`pd.model.Model.bond_list` order (host)."""
        return self.bond_intact.numpy()[self.model.bond_list()[2]]

    def set_bond_intact_list(self, intact) -> None:
        """Set the intact flags from an array in :meth:`pd.model.Model.bond_list` order."""
        flat = np.zeros(len(self.bond_intact), dtype=np.uint8)
        flat[self.model.bond_list()[2]] = np.asarray(intact, dtype=np.uint8)
        self.bond_intact.assign(flat)
        self.sync_intact_bits()
