"""True triaxial constant-b protocol: consolidation and shear servo laws, measurements.

Walls are rigid in NSCD, so the servo acts through wall dynamics rather than a contact
stiffness. Each lateral wall w is a rigid plate of mass m_w = ρ_w t_w A_w (``triaxial.
wall_density``, ``wall_thickness``; A_w its current area) free to translate along its
normal only, loaded inward by the target force, its normal speed clamped to v_max:

    m_w dv_w/dt = σ_w* A_w − R_w,     |v_w| ≤ v_max                           (servo law)

R_w is the wall's contact reaction, solved implicitly with the grains by PGS (the wall is a
body of the NSCD model), so the law has no explicit gain that could go unstable: the
"gain" is 1/m_w (response time of the plate) and the rate limit v_max
(``triaxial.wall_speed_limit``). In a quasi-static state the time-averaged reaction equals
σ_w* A_w exactly. Targets:

- x walls: σ_x* = σ3 (constant confinement);
- y walls: σ_y* = σ3 + b (σ̄1 − σ3) (constant b, eq. 8), σ̄1 the platen stress of the last step
  (an exponential moving average over ``stress_smoothing_steps`` steps, default 1),
  σ̄1 ← σ̄1 + (σ1 − σ̄1)/n_s, updated every step; σ1 here (and in the integral term) is
  the platen stress capped at 1.5 × its 50-step average (:func:`servo_sigma1`: a jam spike
  of the rigid skeleton is not fed back into the y walls);
- integral action (``stress_integral_gain`` g, per step): the load per area applied to a wall
  is its target plus g Σ_k e_k, e_k = (exact target of step k) − (wall reaction stress of step
  k), with the σ2 target of step k formed from step k's own σ1. It removes the bias of the
  one-step lag and of the plate dynamics, so the interval-mean b and σ3 settle on target;
- z walls: bottom fixed, top platen kinematic, moving down at ``platen_velocity``
  (strain-controlled), unless paused (:meth:`ShearProtocol.pause`).

Consolidation uses the same law on all walls but the bottom one, with σ* = σ3 ramped
linearly from 0 over ``specimen.min_consolidation_steps`` and v_max =
``specimen.consolidation_wall_speed``.

Measured stresses σ1, σ2, σ3 are wall reactions averaged over each output interval divided by
the current wall areas; the contact stress tensor (eq. 15) is taken at the interval's last step
every ``triaxial.stress_sample_steps`` steps, averaged over the interval, and compared with the
wall stresses sampled at the same steps (``sigma_ii_wall_sampled``).
"""

from __future__ import annotations

import math

import numpy as np

from coupling.triaxial import measure as M

__all__ = [
    "ConsolidationProtocol",
    "ShearProtocol",
    "contact_stress_of",
    "contact_stress_device",
    "servo_sigma1",
    "NWALLS",
]

NWALLS = 6
SPIKE_CAP = 0.5  # the y servo follows σ1 up to 1.5 × its slow average (servo_sigma1)
SLOW_STEPS = 50  # steps of the slow σ1 average (0.5 ms at dt = 1e-5 s)


def servo_sigma1(
    sigma1: float, sigma1_slow: float, sigma3: float, *, cap: float = SPIKE_CAP, slow_steps: int = SLOW_STEPS
) -> tuple[float, float]:
    """Platen stress (Pa) the y servo follows and the updated slow average: σ1 capped at
    (1 + cap) · max(σ̂1, σ3), σ̂1 ← σ̂1 + (σ1,capped − σ̂1)/slow_steps.

    A jam of the rigid skeleton under the kinematic platen can raise σ1 tenfold within ~10
    steps; followed at once, the y walls (σ2* = σ1 at b = 1) push into the jam and feed it
    (a positive loop of gain b: docs/triaxial.md, "NC b-sweep re-run"). The quasi-static rise
    (σ1 doubling over hundreds of steps) and the step-to-step scatter (±10–20 %) stay below
    the cap and pass unchanged."""
    c = (1.0 + cap) * max(float(sigma1_slow), float(sigma3))
    s1 = min(float(sigma1), c)
    return s1, float(sigma1_slow) + (s1 - float(sigma1_slow)) / slow_steps


def _pair_mean(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.array([0.5 * (v[0] + v[1]), 0.5 * (v[2] + v[3]), 0.5 * (v[4] + v[5])])


def contact_stress_device(sim) -> np.ndarray:
    """Christoffersen stress σ_ij = (1/V) Σ f_i d_j (eq. 15, Pa, 3×3) of the last step, summed in
    a kernel on the simulation's device (``coupling.sim.triaxial_kernels.contact_stress_kernel``):
    9 numbers come back instead of the positions and four contact fields of
    :func:`contact_stress_of` — the sampled stress of every few steps stays on the GPU."""
    import warp as wp

    from coupling.sim import triaxial_kernels as TK

    sim.check_overflow()
    c = sim.contacts
    acc = getattr(sim, "_stress_scratch", None)
    if acc is None or acc.device != c.force.device:
        acc = sim._stress_scratch = wp.zeros((3, 3), dtype=wp.float64, device=c.force.device)
    else:
        acc.zero_()
    wp.launch(
        TK.contact_stress_kernel,
        dim=c.capacity,
        inputs=[c.count, c.body_a, c.body_b, c.point, c.force, sim.state_in.body_q, NWALLS],
        outputs=[acc],
        device=c.force.device,
    )
    return acc.numpy() / sim.box_volume()


def contact_stress_of(sim, *, stress_only: bool = False) -> dict:
    """Christoffersen stress (eq. 15), coordination numbers and unbalanced force ratio at the last step."""
    if stress_only:
        return {"sigma": contact_stress_device(sim)}
    c = sim.contacts_numpy()
    pos, _ = sim.grain_poses()
    nb = sim.model.body_count
    X = np.zeros((nb, 3))
    X[NWALLS:] = pos
    a = c["body_a"].astype(np.int64)
    b = c["body_b"].astype(np.int64)
    f = c["force"].astype(np.float64)
    p = c["point"].astype(np.float64)
    ga = a >= NWALLS
    gb = b >= NWALLS
    # per-particle form: Σ_p Σ_c f_on_p ⊗ (x_p − x_c); equals Σ f ⊗ (x_b − x_a) for grain pairs
    fs = np.concatenate([f[gb], -f[ga]])
    ds = np.concatenate([X[b[gb]] - p[gb], X[a[ga]] - p[ga]])
    V = sim.box_volume()
    sigma = M.contact_stress(V, fs, ds)
    is_grain = np.zeros(nb, dtype=bool)
    is_grain[NWALLS:] = True
    fn = np.linalg.norm(f, axis=1)
    floor = 1e-9 * (fn.max() if fn.size else 0.0)
    z = M.coordination_number(nb - NWALLS, a, b, is_grain, fn, force_floor=floor)
    zm = M.mechanical_coordination_number(nb, a, b, is_grain, fn, force_floor=floor)
    ext = np.zeros((nb, 3))
    if np.any(sim.gravity):
        ext[NWALLS:] = sim.bodies.mass[:, None] * sim.gravity[None]
    _, unb = M.unbalanced_force_ratio(nb, a, b, f, is_grain, external=ext)
    return {"sigma": sigma, "Z": z, "Zm": zm, "unbalanced": unb, "contacts": int(c["count"])}


class _WallAverager:
    """Sums of wall reactions over an interval → mean wall stresses (Pa)."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.sum = np.zeros(NWALLS)
        self.n = 0

    def add(self, reaction):
        self.sum += reaction
        self.n += 1

    def stresses(self, sim) -> np.ndarray:
        if self.n == 0:
            return _pair_mean(sim.reaction) / sim.wall_areas()
        return _pair_mean(self.sum / self.n) / sim.wall_areas()


class ConsolidationProtocol:
    """Isotropic consolidation to σ3 by five force-controlled walls (bottom fixed)."""

    def __init__(self, scene, sim):
        self.scene = scene
        self.sim = sim
        self.sigma3 = float(scene.triaxial.sigma3)
        self.ramp = max(int(scene.specimen.min_consolidation_steps), 1)
        sim.wall_speed_limit = float(scene.specimen.consolidation_wall_speed)
        self.avg = _WallAverager()

    def target(self) -> float:
        return self.sigma3 * min(1.0, (self.sim.step_index + 1) / self.ramp)

    def before_step(self):
        A = np.repeat(self.sim.wall_areas(), 2)
        self.sim.set_wall_loads(self.target() * A)
        self.sim.set_wall_velocities(np.zeros(NWALLS))

    def after_step(self):
        self.avg.add(self.sim.reaction)

    def window_measure(self) -> dict:
        s = self.avg.stresses(self.sim)
        self.avg.reset()
        cs = contact_stress_of(self.sim)
        return {
            "stress": s,
            "stress_error": float(np.max(np.abs(s / self.sigma3 - 1.0))),
            "unbalanced": cs["unbalanced"],
            "void_ratio": M.void_ratio(self.sim.box_volume(), self.sim.solid_volume()),
            "Z": cs["Z"],
        }


class ShearProtocol:
    """Strain-controlled platen, σ3 on x walls, constant-b servo on y walls (module docstring).

    ``state``: a dict from :meth:`state` to continue a run (restart).
    """

    def __init__(self, scene, sim, *, state: dict | None = None):
        self.scene = scene
        self.sim = sim
        t = scene.triaxial
        self.sigma3 = float(t.sigma3)
        self.b = float(t.b)
        self.v = float(t.platen_velocity)
        self.alpha = 1.0 / float(t.stress_smoothing_steps)
        self.gain = float(t.stress_integral_gain)
        self.servo = scene.has("servo_walls")
        sim.wall_speed_limit = float(t.wall_speed_limit)
        self.avg = _WallAverager()
        self.sample_every = int(t.stress_sample_steps)
        self._reset_samples()
        if state is None:
            L = sim.gaps()
            self.H0 = float(L[2])
            self.V0 = float(np.prod(L))
            self.Vs0 = float(sim.solid_volume())
            self.sigma1_ema = float(self.sigma3)
            self.sigma1_slow = float(self.sigma3)
            self.pause_left = int(t.relax_steps_before_shear)
            self.shear_steps = 0
            self.integral = [0.0, 0.0]
        else:
            self.H0 = float(state["H0"])
            self.V0 = float(state["V0"])
            # solid volume at the start of shear (older states: unknown, fines counted from here)
            self.Vs0 = float(state.get("Vs0", sim.solid_volume()))
            self.sigma1_ema = float(state["sigma1_ema"])
            self.sigma1_slow = float(state.get("sigma1_slow", state["sigma1_ema"]))
            self.pause_left = int(state["pause_left"])
            self.shear_steps = int(state["shear_steps"])
            self.integral = [float(v) for v in state["integral"]]
            acc = state.get("acc")
            if acc is not None:  # a state taken inside an output interval (a stop at a wall-time limit)
                self.avg.sum = np.asarray(acc["avg_sum"], dtype=np.float64).reshape(NWALLS)
                self.avg.n = int(acc["avg_n"])
                self._target_sum = float(acc["target_sum"])
                self._target_n = int(acc["target_n"])
                self._n_samples = int(acc["n_samples"])
                self._contact_sum = np.asarray(acc["contact_sum"], dtype=np.float64).reshape(3, 3)
                self._wall_sum = np.asarray(acc["wall_sum"], dtype=np.float64).reshape(3)
        d = np.where(sim.bodies.radius > 0, 2.0 * sim.bodies.radius, np.cbrt(6.0 * sim.bodies.volume / math.pi))
        self.d_max = float(d.max())

    def state(self) -> dict:
        """JSON-able protocol state for snapshots and checkpoints. Inside an output interval
        (a checkpoint at a wall-time stop) it holds the interval's running sums too (``acc``),
        so the resumed run's next series row is the uninterrupted run's, bit for bit."""
        st = {
            "H0": self.H0,
            "V0": self.V0,
            "Vs0": self.Vs0,
            "sigma1_ema": self.sigma1_ema,
            "sigma1_slow": self.sigma1_slow,
            "pause_left": self.pause_left,
            "shear_steps": self.shear_steps,
            "integral": list(self.integral),
        }
        if self.avg.n or self._target_n or self._n_samples:
            st["acc"] = {
                "avg_sum": [float(v) for v in self.avg.sum],
                "avg_n": int(self.avg.n),
                "target_sum": float(self._target_sum),
                "target_n": int(self._target_n),
                "n_samples": int(self._n_samples),
                "contact_sum": [[float(v) for v in r] for r in self._contact_sum],
                "wall_sum": [float(v) for v in self._wall_sum],
            }
        return st

    def pause(self, steps: int) -> None:
        """Hold the platen for ``steps`` more steps (relaxation after a breakage exchange)."""
        self.pause_left = max(self.pause_left, int(steps))

    def shears_next_step(self) -> bool:
        """Whether the next step moves the platen (a step of shear, counted in ``shear_steps``)
        rather than holding it (:meth:`pause`)."""
        return self.pause_left <= 0

    def axial_strain(self) -> float:
        return M.axial_strain(self.H0, float(self.sim.gaps()[2]))

    def finished(self) -> bool:
        return self.axial_strain() >= self.scene.triaxial.target_strain

    def sigma1_for_servo(self, sigma1: float) -> float:
        """The platen stress the y servo follows this step (:func:`servo_sigma1`; updates the
        slow average)."""
        s1, self.sigma1_slow = servo_sigma1(sigma1, self.sigma1_slow, self.sigma3)
        return s1

    def sigma2_target(self) -> float:
        """σ2* = σ3 + b (σ̄1 − σ3) (eq. 8 solved for σ2)."""
        return self.sigma3 + self.b * (self.sigma1_ema - self.sigma3)

    def wall_targets(self) -> tuple[float, float]:
        """Loads per area (Pa) of the x and y walls for the next step: the targets plus the
        integral correction g Σ_k (target_k − reaction stress_k) (see module docstring)."""
        return (self.sigma3 + self.gain * self.integral[0], self.sigma2_target() + self.gain * self.integral[1])

    def before_step(self):
        sim = self.sim
        A = sim.wall_areas()
        sx, sy = self.wall_targets()
        loads = np.array([sx * A[0], sx * A[0], sy * A[1], sy * A[1], 0.0, 0.0])
        sim.set_wall_loads(loads)
        self._target_sum += self.sigma2_target()
        self._target_n += 1
        speeds = np.zeros(NWALLS)
        if self.shears_next_step():
            speeds[5] = self.v
            self.shear_steps += 1
        else:
            self.pause_left -= 1
            self._held_n += 1
        sim.set_wall_velocities(speeds)

    def _reset_samples(self):
        self._target_sum = 0.0
        self._target_n = 0
        self._held_n = 0  # steps of this interval with the platen held (measure(): "held_steps")
        self._n_samples = 0
        self._contact_sum = np.zeros((3, 3))
        self._wall_sum = np.zeros(3)

    def after_step(self):
        sim = self.sim
        self.avg.add(sim.reaction)
        now = _pair_mean(sim.reaction) / sim.wall_areas()
        # integral action: the step's exact targets (σ3, and σ2 from this step's σ1) minus reactions
        self.integral[0] += self.sigma3 - now[0]
        s1 = self.sigma1_for_servo(now[2])
        self.integral[1] += self.sigma3 + self.b * (s1 - self.sigma3) - now[1]
        self.sigma1_ema += self.alpha * (s1 - self.sigma1_ema)
        if sim.step_index % self.sample_every == 0:
            self._contact_sum += contact_stress_of(sim, stress_only=True)["sigma"]
            self._wall_sum += _pair_mean(sim.reaction) / sim.wall_areas()
            self._n_samples += 1

    def measure(self) -> dict:
        """One row of the time series (docs/records.md lists the names)."""
        sim = self.sim
        s = self.avg.stresses(sim)
        averaged = self.avg.n
        self.avg.reset()
        cs = contact_stress_of(sim)
        target_mean = self._target_sum / self._target_n if self._target_n else self.sigma2_target()
        if self._n_samples:
            now = self._wall_sum / self._n_samples
            sig_c = self._contact_sum / self._n_samples
        else:
            now = _pair_mean(sim.reaction) / sim.wall_areas()
            sig_c = cs["sigma"]
        held = self._held_n
        self._reset_samples()
        s3, s2, s1 = s[0], s[1], s[2]
        inv = M.stress_invariants(s1, s2, s3)
        L = sim.gaps()
        vel, avel = sim.grain_velocities()
        ke = 0.5 * float(np.sum(sim.bodies.mass * np.einsum("ij,ij->i", vel, vel)))
        rate = self.v / float(L[2])
        V = float(np.prod(L))
        fines = max(
            self.Vs0 - sim.solid_volume(), 0.0
        )  # removed fines: children keep their parent's solid less its fines
        row = {
            "step": sim.step_index,
            "time": sim.time,
            "eps1": M.axial_strain(self.H0, float(L[2])),
            "eps_v": M.volumetric_strain(self.V0, V),
            "eps_v_corrected": M.volumetric_strain_fines_corrected(self.V0, V, fines),
            "fines_volume": fines,
            "sigma1": s1,
            "sigma2": s2,
            "sigma3": s3,
            "p": inv["p"],
            "q": inv["q"],
            "eta": inv["eta"],
            "phi_m": inv["phi_m"],
            "b": inv["b"],
            "sigma2_target": self.sigma2_target(),
            "sigma2_target_mean": target_mean,
            "sigma1_ema": self.sigma1_ema,
            "sigma_xx_wall_sampled": now[0],
            "sigma_yy_wall_sampled": now[1],
            "sigma_zz_wall_sampled": now[2],
            "sigma_xx_contact": sig_c[0, 0],
            "sigma_yy_contact": sig_c[1, 1],
            "sigma_zz_contact": sig_c[2, 2],
            "sigma_xy_contact": sig_c[0, 1],
            "sigma_xz_contact": sig_c[0, 2],
            "sigma_yz_contact": sig_c[1, 2],
            "void_ratio": M.void_ratio(float(np.prod(L)), sim.solid_volume()),
            "Z": cs["Z"],
            "Zm": cs["Zm"],
            "contacts": cs["contacts"],
            "unbalanced": cs["unbalanced"],
            "inertia_number": M.inertia_number(rate, self.d_max, self.sigma3, self.scene.material.scaled_density),
            "kinetic_energy": ke,
            "Lx": L[0],
            "Ly": L[1],
            "Lz": L[2],
            "particles": len(sim.bodies),
            "paused": float(self.pause_left > 0),
            "steps_averaged": averaged,
            "held_steps": held,
            "held": float(held > 0),
        }
        return row
