"""Non-smooth contact dynamics step: cone complementarity + projected Gauss–Seidel (SOR).

One step of size h (``../shared/docs/METHOD.md`` §3; eq. 5–6 of the paper; Anitescu & Tasora 2010):

1. free velocities v* = v + h M⁻¹(f + m g), ω* = ω + h I⁻¹(τ − ω × Iω) (dynamic bodies;
   force-controlled bodies: masked translation, no rotation; kinematic: prescribed);
2. per contact: frame (n, t1, t2), μ(a, b), averaged Delassus diagonal W̄ (frictionless:
   W_nn), bias b_n = (φ − ε)/h (φ > ε: speculative contact), max((φ + ε)/h, −v_rec)
   (φ < −ε: overlap), 0 in the dead band |φ| ≤ ε;
   warm start γ⁰ = γ of the previous step's contact with the same (shape pair, feature);
3. projected SOR sweeps γ ← Π_K(γ − (ω/W̄)(Dᵀu + b)), stopping when the residual
   r = max_c ‖Δγ_c‖ W̄_c/ω (m/s) falls below ``tolerance`` or after ``iterations``;
   ``cpu``: true sequential Gauss–Seidel in one thread (the reference); ``cuda``:
   contact-parallel Gauss–Seidel over a greedy edge colouring of the contact graph
   (``contact_colored``, docs/nscd.md); option: mass-splitting Jacobi;
4. semi-implicit Euler: poses from the new velocities, quaternions renormalised.
Restitution is 0 (no bounce term in b).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from geometry.checks import check_choice, check_range
from nscd import colour_kernels as CK
from nscd import solver_kernels as K
from nscd.constants import BODY_DYNAMIC, SHAPE_PLANE
from geometry.plans import PlanCache
from nscd.tuning import SolverTuning

__all__ = ["METHODS", "SolverOptions", "SolverPGS", "SolverTuning", "UnbalancedForce"]

#: PGS variants of :class:`SolverOptions` ``method``
METHODS = ("auto", "gauss_seidel", "contact_colored", "jacobi")

_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)


#: dead band ε of the gap stabilisation per unit of the smallest non-plane shape radius (about
#: 40× the float32 rounding of a position 30 radii from the origin; docs/nscd.md)
GAP_TOLERANCE_RATIO = 1.0e-5
#: extra factor on the warm start of a contact that ended the previous step loaded (γ_n > 0)
#: yet separating faster than 0.1 v_rec beyond its bias: a truncated solve's impulses wind up
#: on heavy-on-light stacks and make the heavy grain hop; resting contacts keep the full warm start
WARM_START_SEPARATING = 0.5
#: a body is "light" when it touches a finite-mass body more than this many times heavier
LIGHT_MASS_RATIO = 10.0
#: cap on the light-body sweeps per sweep (gauss_seidel) and factor of ``local_sweeps`` in the
#: parallel methods' light polish (at most local_sweeps · this sweeps)
LOCAL_SWEEPS_MAX = 100


@dataclass(kw_only=True)
class SolverOptions:
    """Physics and numerics of :class:`SolverPGS`: every field changes the results (how fast
    they come is :class:`nscd.tuning.SolverTuning`). SI units.

    ``method`` "auto": cpu → "gauss_seidel" (sequential, the reference), cuda →
    "contact_colored" (parallel Gauss–Seidel over a per-step greedy colouring of the contacts,
    no two contacts of a colour sharing a dynamic body; docs/nscd.md); "jacobi":
    mass-splitting Jacobi. The colour cap and colouring rounds of "contact_colored" change the
    colours, so the sweep order and the results. ``local_sweeps``: gauss_seidel sweeps the
    contacts of light bodies (a mass ratio above :data:`LIGHT_MASS_RATIO` to a partner, their
    PGS modes converge at ≈ 1 − m_light/m_heavy per sweep) this many extra times after each
    sweep, raised per step to (largest mass ratio)/iterations, capped at
    :data:`LOCAL_SWEEPS_MAX`; contact_colored and jacobi sweep them after their parallel
    sweeps until their residual is below ``tolerance``, at most min(mass ratio + 1,
    local_sweeps · LOCAL_SWEEPS_MAX) sweeps (contact_colored colour by colour, as its main
    sweeps; jacobi in one thread); 0 turns both off.
    """

    iterations: int = 200  #: PGS sweeps per step, at most (the scene's [nscd] iterations)
    tolerance: float = 1.0e-6  #: m/s, the sweeps stop once the residual max_c ‖Δγ_c‖ W̄_c/ω is below this
    omega: float = 1.0  #: over-relaxation factor ω of the sweeps (the scene's [nscd] sor)
    recovery_speed_max: float = 0.01  #: m/s, cap on the separation speed that corrects an overlap (v_rec)
    warm_start_factor: float = 1.0  #: share of the previous step's impulse taken as the first guess
    method: str = "auto"  #: PGS variant: auto, gauss_seidel, contact_colored or jacobi (METHODS)
    local_sweeps: int = 10  #: extra sweeps over the contacts of light bodies (0: off; see the class doc)
    contact_colours_max: int = 64  #: contact_colored: colour cap K; colour K − 1 takes the rest, swept by one thread
    #: contact_colored: colouring rounds per step, at most; the uncoloured rest joins colour K − 1
    contact_colour_rounds_max: int = 256

    def __post_init__(self):
        check_range("solver.iterations", self.iterations, low=1, high=100000, integer=True)
        check_range("solver.tolerance", self.tolerance, low=0.0)
        check_range("solver.omega", self.omega, low=0.0, high=2.0, low_inclusive=False, high_inclusive=False)
        check_range("solver.recovery_speed_max", self.recovery_speed_max, low=0.0, low_inclusive=False)
        check_range("solver.warm_start_factor", self.warm_start_factor, low=0.0, high=1.0)
        check_choice("solver.method", self.method, METHODS)
        check_range("solver.local_sweeps", self.local_sweeps, low=0, high=100000, integer=True)
        check_range("solver.contact_colours_max", self.contact_colours_max, low=2, high=64, integer=True)
        check_range(
            "solver.contact_colour_rounds_max", self.contact_colour_rounds_max, low=1, high=100000, integer=True
        )


@dataclass(kw_only=True)
class UnbalancedForce:
    """Unbalanced force ratio |Σ f| / mean|f_c| per body (``inf`` for a dynamic body without
    contacts, 0 for non-dynamic bodies) and for the system (mean over dynamic bodies with
    contacts; 0 when none)."""

    ratio: np.ndarray
    system: float
    has_contacts: np.ndarray


class SolverPGS:
    """Projected Gauss–Seidel solver of the cone complementarity problem (see module doc).

    ``options``: :class:`SolverOptions` (None: the defaults); ``tuning``:
    :class:`nscd.tuning.SolverTuning` (None: :meth:`SolverTuning.for_device` of the model's
    device); ``record_residuals``: keep the residual of every sweep (:meth:`residuals`)."""

    def __init__(
        self,
        model,
        *,
        contact_capacity: int,
        options: SolverOptions | None = None,
        tuning: SolverTuning | None = None,
        record_residuals: bool = False,
    ):
        check_range("solver.contact_capacity", contact_capacity, low=1, integer=True)
        self.model = model
        self.options = SolverOptions() if options is None else options
        self.tuning = SolverTuning.for_device(model.device) if tuning is None else tuning
        self.record_residuals = bool(record_residuals)
        options = self.options
        dev = model.device
        method = options.method
        if method == "auto":
            method = "contact_colored" if dev.is_cuda else "gauss_seidel"
        self.method = method
        C = int(contact_capacity)
        self.contact_capacity = C
        B = max(model.body_count, 1)
        self.table_size = 1 << int(np.ceil(np.log2(2 * C + 2)))
        self.table_mask = self.table_size - 1
        z = wp.zeros

        def alloc(spec):
            """Zeroed device arrays self.<name> from ((names...), size, dtype) rows."""
            for names, size, dtype in spec:
                for name in names:
                    setattr(self, name, z(size, dtype=dtype, device=dev))

        # work arrays: per contact (C), per body (B), scalars, the warm-start table
        alloc(
            (
                (("c_t1", "c_t2", "c_ra", "c_rb", "prev_impulse"), C, wp.vec3),
                (("c_step", "c_mu", "c_bias"), C, wp.float32),
                (("c_key",), C, wp.uint64),
                (("prev_separating", "stiff_list"), C, wp.int32),
                (("body_light", "body_contact_count"), B, wp.int32),
                (("body_inv_mass_vec", "body_dv", "body_dw"), B, wp.vec3),
                (("body_inv_inertia_world",), B, wp.mat33),
                (("stiff_count", "solve_done"), 1, wp.int32),
                (("mass_ratio_max", "residual"), 1, wp.float32),
                (("solve_stats",), 2, wp.float32),
                (("table_index",), self.table_size, wp.int32),
            )
        )
        self.table_key = wp.full(self.table_size, value=wp.uint64(_EMPTY), dtype=wp.uint64, device=dev)
        self.residual_history = z(options.iterations, dtype=wp.float32, device=dev)
        #: per-body inverse masses of the step as one kernel argument (solver_kernels.SolverBodies)
        self.bodies = K.SolverBodies()
        self.bodies.inv_mass_vec = self.body_inv_mass_vec
        self.bodies.inv_inertia_world = self.body_inv_inertia_world
        #: light bodies and their contacts (solver_kernels.LightContacts)
        self.light = K.LightContacts()
        for name in ("body_light", "stiff_list", "stiff_count", "mass_ratio_max"):
            setattr(self.light, name, getattr(self, name))
        if method == "contact_colored":
            ncap = int(options.contact_colours_max)
            alloc(
                (
                    (("c_colour",), C, wp.int32),
                    (("sort_keys", "sort_values"), 2 * C, wp.int32),
                    (("body_claim", "body_claim_next", "body_used"), B, wp.uint64),
                    (("colour_begin", "colour_end", "colour_size"), ncap, wp.int32),
                    (("colour_info",), 8, wp.int32),
                )
            )
            # colour-ordered contact records (colour_kernels.contact_records_gather_kernel)
            alloc(
                (
                    (("record_bodies",), C, wp.vec4i),
                    (("record_normal_step", "record_t1_mu", "record_t2_bias", "record_ra", "record_rb"), C, wp.vec4),
                    (("slot_impulse",), C, wp.vec3),
                    (("slot_light",), C, wp.int32),
                    (("light_done",), 1, wp.int32),
                    (("light_residual",), 1, wp.float32),
                )
            )
            self.records = CK.ContactRecords()
            for name in ("bodies", "normal_step", "t1_mu", "t2_bias", "ra", "rb"):
                a = getattr(self, "record_" + name)
                if a.ptr % 16 != 0:  # 128-bit loads (geometry.warp_funcs.load_vec4)
                    raise ValueError(f"contact records need 16-byte aligned arrays, record_{name} is at {a.ptr:#x}")
                setattr(self.records, name, a)
        self.colour_info_last = None
        self.last_dt = None
        self._graphs = {}
        # the graphs hold the plans' arrays: dropped with the plans, whose ids may then be reused
        self._plans = PlanCache(on_clear=self._graphs.clear)
        self._graph_variant = None  # contact_colored: (colours, overflow, launch dim) of this step's sweep
        #: contact_colored: the launches of one light polish sweep and the step's sweep count
        self._light_solve = []
        self._light_sweeps = 0
        #: m, dead band ε of the gap stabilisation (GAP_TOLERANCE_RATIO × the smallest non-plane radius)
        radii = model.shape_radius_np[model.shape_type_np != SHAPE_PLANE]
        self.gap_tolerance = GAP_TOLERANCE_RATIO * float(radii.min()) if radii.size else 0.0

    # ------------------------------------------------------------------ step
    def step(self, state_in, state_out, contacts, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` (s) into ``state_out`` with ``contacts`` found at
        ``state_in`` (may be the same State object). All work stays on the device."""
        check_range("solver.dt", dt, low=0.0, low_inclusive=False)
        if contacts.capacity != self.contact_capacity:
            raise ValueError(
                f"contacts.capacity = {contacts.capacity} differs from the solver's "
                f"contact_capacity = {self.contact_capacity}"
            )
        dt = float(dt)
        self.last_dt = dt
        if self.model.body_count == 0:
            return
        (pre, solve, post), key = self._plans.get(
            (state_in, state_out, contacts), (dt,), lambda: self._build_plan(state_in, state_out, contacts, dt)
        )
        for op in pre:
            op()
        if self.method == "gauss_seidel":
            solve[0]()
        else:  # contact_colored, jacobi: sweeps launched from the host, converged flag read every k sweeps
            self._run_sweeps(solve, int(self.options.iterations), self.solve_done, (key, self._graph_variant))
            if self._light_sweeps > 0:  # contact_colored: the colour-parallel light polish
                light_key = (key, self._graph_variant, "light")
                self._run_sweeps(self._light_solve, self._light_sweeps, self.light_done, light_key)
        for op in post:
            op()

    def _run_sweeps(self, solve, n: int, done, graph_key) -> None:
        """Up to ``n`` sweeps (``solve``: the launches of one) launched from the host; the
        device flag ``done`` (1: converged, later sweeps are no-ops) is read every
        ``residual_check_every`` sweeps; on cuda blocks of that many sweeps replay as one CUDA
        graph (``graph_key``: the plan and its launch variant)."""
        every = int(self.tuning.residual_check_every)
        it = 0
        graph = self._sweep_graph(graph_key, solve, every) if every and every <= n else None
        if graph is not None:
            # sweeps after convergence are no-ops on the device (done), as without the graph.
            # The flag is read one block behind: each block's flag goes to pinned host memory
            # (async copy + event), and the host waits for block b's flag only after block
            # b + 1 is queued, so the GPU never idles on the host's check; a converged solve
            # costs at most one block of no-op sweeps more.
            done_host, events = self._done_pinned()
            queued = []  # ring slots of the queued blocks whose flag is not read yet
            b = 0
            while it + every <= n:
                wp.capture_launch(graph)
                it += every
                slot = b % len(events)
                wp.copy(done_host, done, dest_offset=slot, count=1)
                wp.record_event(events[slot])
                queued.append(slot)
                b += 1
                if len(queued) > 1:
                    old = queued.pop(0)
                    wp.synchronize_event(events[old])
                    if int(done_host.numpy()[old]):
                        it = n + 1
                        break
        while it < n:
            for op in solve:
                op()
            it += 1
            if every and it % every == 0 and int(done.numpy()[0]):
                break

    def _done_pinned(self):
        """Pinned host ring (2 slots) for the convergence flag of the queued sweep blocks and one
        CUDA event per slot (created on first use)."""
        if getattr(self, "_done_ring", None) is None:
            dev = self.model.device
            self._done_ring = (
                wp.zeros(2, dtype=wp.int32, device="cpu", pinned=True),
                [wp.Event(dev) for _ in range(2)],
            )
        return self._done_ring

    def _sweep_graph(self, key, solve, every: int):
        """CUDA graph of ``every`` sweeps of the plan ``key`` (captured on first use), or None on
        the CPU / with ``SolverTuning.graph_sweeps`` off."""
        if not (self.tuning.graph_sweeps and self.model.device.is_cuda):
            return None
        graph = self._graphs.get(key)
        if graph is None:
            if len(self._graphs) > 32:  # contact_colored: one graph per (plan, colours, overflow, dim)
                self._graphs.clear()
            with wp.ScopedCapture(device=self.model.device, force_module_load=False) as capture:
                for _ in range(every):
                    for op in solve:
                        op()
            graph = self._graphs[key] = capture.graph
        return graph

    def _build_plan(self, state_in, state_out, contacts, dt):
        """Recorded launches (``wp.launch(record_cmd=True)``) of one step: replaying them costs
        a fraction of a fresh ``wp.launch`` (Python argument packing), which dominates small
        scenes on the CPU."""
        m = self.model
        o = self.options
        dev = m.device
        B = m.body_count
        C = self.contact_capacity

        def rec(kernel, dim, inputs, outputs):
            return wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, record_cmd=True).launch

        rows = self.contact_rows(contacts)
        bodies = self.bodies
        pre = [
            rec(
                K.integrate_velocity_kernel,
                B,
                [
                    m.body_flags,
                    m.body_inv_mass,
                    m.body_inv_inertia,
                    m.body_dof_mask,
                    m.gravity,
                    dt,
                    state_in.body_q,
                    state_in.body_v,
                    state_in.body_w,
                    state_in.body_f,
                    state_in.body_torque,
                ],
                [state_out.body_v, state_out.body_w, state_out.body_f, state_out.body_torque, bodies],
            )
        ]
        split = 1 if self.method == "jacobi" else 0
        if split:
            pre.append(self.body_contact_count.zero_)
            pre.append(rec(K.count_body_contacts_kernel, C, [rows], [self.body_contact_count]))
        pre.append(
            rec(
                K.prepare_contacts_kernel,
                C,
                [
                    m.shape_material,
                    m.material_friction,
                    m.material_count,
                    m.shape_count,
                    dt,
                    float(o.recovery_speed_max),
                    self.gap_tolerance,
                    float(o.omega),
                    split,
                    float(o.warm_start_factor),
                    float(WARM_START_SEPARATING),
                    self.table_mask,
                    contacts.data,
                    state_in.body_q,
                    bodies,
                    self.body_contact_count,
                    self.table_key,
                    self.table_index,
                    self.prev_impulse,
                    self.prev_separating,
                ],
                [rows, contacts.impulse],
            )
        )
        if o.warm_start_factor > 0.0:
            pre.append(
                rec(K.apply_impulse_kernel, C, [rows, bodies, contacts.impulse], [state_out.body_v, state_out.body_w])
            )
        record = 1 if self.record_residuals else 0
        finish = []  # launches before finish_contacts_kernel, which reads contacts.impulse
        sweep_out = [contacts.impulse, state_out.body_v, state_out.body_w]
        if self.method == "gauss_seidel":
            local = int(o.local_sweeps)
            if local > 0:
                pre += self._light_body_launches(rows, rec)
            solve = [
                rec(
                    K.gauss_seidel_kernel,
                    1,
                    [
                        int(o.iterations),
                        float(o.tolerance),
                        float(o.omega),
                        record,
                        local,
                        int(LOCAL_SWEEPS_MAX),
                        rows,
                        bodies,
                        self.light,
                    ],
                    sweep_out + [self.solve_stats, self.residual_history],
                )
            ]
        elif self.method == "contact_colored":
            pre, solve, finish = self._contact_colour_plan(pre, rows, state_out, contacts, rec)
            # the light polish: colour-parallel sweeps of the light contacts after the main
            # ones, before the scatter (SolverPGS.step, _contact_colour_plan)
        else:
            pre += [self.solve_done.zero_, self.residual.zero_, self.solve_stats.zero_]
            solve = [
                rec(
                    K.jacobi_contacts_kernel,
                    C,
                    [float(o.omega), rows, bodies, state_out.body_v, state_out.body_w, self.solve_done],
                    [contacts.impulse, self.body_dv, self.body_dw, self.residual],
                ),
                rec(
                    K.jacobi_bodies_kernel,
                    B,
                    [self.solve_done],
                    [self.body_dv, self.body_dw, state_out.body_v, state_out.body_w],
                ),
                self._check_launch(rec),
            ]
        if self.method == "jacobi" and int(o.local_sweeps) > 0:
            # light bodies (fragments, fines under heavy grains): sequential sweeps over their
            # contacts after the parallel ones, as gauss_seidel interleaves them (issue: a heavy
            # body on a light one hopped with the parallel variants at a mass ratio of 10^3).
            # Only free bodies count: with the heavy servo walls counted, every grain on a wall was
            # "light" and the one-thread polish ran up to 1,000 sweeps over all wall contacts a
            # step (the 5,000-grain paper case on an H100: 3.1 s a step against 0.12 s).
            # contact_colored sweeps them colour by colour instead (_contact_colour_plan)
            pre += self._light_body_launches(rows, rec, dynamic_only=True)
            finish = finish + [
                rec(
                    K.light_polish_kernel,
                    1,
                    [
                        1,
                        int(o.local_sweeps) * int(LOCAL_SWEEPS_MAX),
                        float(o.tolerance),
                        float(o.omega),
                        rows,
                        bodies,
                        self.light,
                    ],
                    sweep_out,
                )
            ]
        empty = wp.uint64(_EMPTY)
        post = finish + [
            lambda: self.table_key.fill_(empty),
            rec(
                K.finish_contacts_kernel,
                C,
                [
                    self.table_mask,
                    1.0 / dt,
                    0.1 * float(o.recovery_speed_max),
                    rows,
                    contacts.impulse,
                    state_out.body_v,
                    state_out.body_w,
                ],
                [contacts.force, self.table_key, self.table_index, self.prev_impulse, self.prev_separating],
            ),
            rec(
                K.integrate_pose_kernel,
                B,
                [dt, state_in.body_q, state_out.body_v, state_out.body_w],
                [state_out.body_q],
            ),
        ]
        return pre, solve, post

    def contact_rows(self, contacts):
        """The contact rows of ``contacts`` and this solver's per-contact arrays as one kernel
        argument (``solver_kernels.ContactRows``; one per step plan)."""
        rows = K.ContactRows()
        rows.capacity = self.contact_capacity
        rows.count, rows.body_a, rows.body_b, rows.normal = (
            contacts.count,
            contacts.body_a,
            contacts.body_b,
            contacts.normal,
        )
        for name in ("t1", "t2", "ra", "rb", "step", "mu", "bias", "key"):
            setattr(rows, name, getattr(self, "c_" + name))
        return rows

    def _check_launch(self, rec):
        """The convergence check after a parallel sweep (solver_kernels.jacobi_check_kernel)."""
        o = self.options
        return rec(
            K.jacobi_check_kernel,
            1,
            [float(o.tolerance), int(o.iterations), 1 if self.record_residuals else 0],
            [self.residual, self.solve_done, self.solve_stats, self.residual_history],
        )

    def _light_body_launches(self, rows, rec, *, dynamic_only: bool = False) -> list:
        """Launches that mark the light bodies (mass ratio to a contact partner above
        :data:`LIGHT_MASS_RATIO`; with ``dynamic_only`` only partners that are free bodies, not
        walls) and list their contacts, for the sequential light sweeps."""
        C = self.contact_capacity
        return [
            self.body_light.zero_,
            self.stiff_count.zero_,
            self.mass_ratio_max.zero_,
            rec(
                K.mark_light_bodies_kernel,
                C,
                [
                    float(LIGHT_MASS_RATIO),
                    self.model.body_inv_mass,
                    self.model.body_flags,
                    1 if dynamic_only else 0,
                    rows,
                ],
                [self.light],
            ),
            rec(K.stiff_list_kernel, C, [rows], [self.light]),
        ]

    def _contact_colour_plan(self, pre, rows, state_out, contacts, rec):
        """contact_colored: launches that colour the step's contacts (greedy edge colouring of
        the dynamic-body contact graph, rounds of claim/commit, nscd/colour_kernels.py), bucket
        them by colour (radix sort) and one sweep = one launch per colour (one thread per
        contact) + the convergence check. The colouring state is read on the host after each
        batch of rounds (the first batch = the previous step's round count + 2, at least 16:
        usually one small read per step); the solve list is filled per step with the colours
        in use. The bucketing ends with the gather of the colour-ordered records (warm-start
        impulses included, after apply_impulse) and the returned ``finish`` list (run before
        finish_contacts_kernel) scatters the solved slot impulses back to contacts.impulse;
        nothing else reads contacts.impulse between the two. With ``local_sweeps`` > 0 the
        light polish runs in between, after the main sweeps (:meth:`step`): the contacts of light
        bodies (a free partner > LIGHT_MASS_RATIO × heavier, slot_light of the gather) swept
        colour by colour over the same records (colour_kernels.contact_colour_sweep_kernel, masked:
        one launch per parallel colour, the sequential tail/overflow launch as in the main
        sweep, and light_check_kernel), up to max(1, min(int(min(mass ratio, S)) + 1, S))
        sweeps, S = local_sweeps · LOCAL_SWEEPS_MAX, computed on the device and read with the
        colouring state; they stop once the light residual is below ``tolerance``
        (light_done, read every residual_check_every sweeps). Returns (pre, solve, finish)."""
        m = self.model
        o = self.options
        dev = m.device
        C = self.contact_capacity
        ncap = int(o.contact_colours_max)
        pre = pre + [
            self.body_claim.zero_,
            self.body_claim_next.zero_,
            self.body_used.zero_,
            self.colour_size.zero_,
            rec(CK.colour_init_kernel, C, [rows], [self.c_colour, self.colour_info]),
        ]
        light_on = int(o.local_sweeps) > 0
        if light_on:
            sweeps_max = int(o.local_sweeps) * int(LOCAL_SWEEPS_MAX)
            pre += self._light_body_launches(rows, rec, dynamic_only=True)
            pre.append(rec(CK.light_sweep_count_kernel, 1, [sweeps_max, self.light], [self.colour_info]))
        rounds = []  # even round: claims in body_claim, odd round: in body_claim_next
        for cur, nxt in ((self.body_claim, self.body_claim_next), (self.body_claim_next, self.body_claim)):
            rounds.append(rec(CK.colour_claim_kernel, C, [m.body_flags, rows, self.c_colour], [cur, self.colour_info]))
            rounds.append(
                rec(
                    CK.colour_commit_kernel,
                    C,
                    [ncap, m.body_flags, rows, cur],
                    [self.c_colour, self.body_used, nxt, self.colour_size, self.colour_info],
                )
            )
        bucket = [
            rec(
                CK.colour_keys_kernel,
                C,
                [ncap, rows],
                [self.c_colour, self.sort_keys, self.sort_values, self.colour_info],
            ),
            lambda: wp.utils.radix_sort_pairs(self.sort_keys, self.sort_values, C),
            self.colour_begin.zero_,
            self.colour_end.zero_,
            rec(CK.colour_bounds_kernel, C, [rows, self.sort_keys], [self.colour_begin, self.colour_end]),
            self.solve_done.zero_,
            self.residual.zero_,
            self.solve_stats.zero_,
            self.light_done.zero_,
            self.light_residual.zero_,
            rec(
                CK.contact_records_gather_kernel,
                C,
                [m.body_flags, rows, self.sort_values, contacts.impulse, self.body_light],
                [self.records, self.slot_impulse, self.slot_light],
            ),
        ]
        finish = [
            rec(CK.contact_records_scatter_kernel, C, [rows, self.sort_values, self.slot_impulse], [contacts.impulse])
        ]

        def sweep(colour, sequential, dim, colour_last=None, light=False):
            last = colour if colour_last is None else colour_last
            done, residual = (self.light_done, self.light_residual) if light else (self.solve_done, self.residual)
            return wp.launch(
                CK.contact_colour_sweep_kernel,
                dim=dim,
                inputs=[
                    colour,
                    last,
                    sequential,
                    float(o.omega),
                    int(light),
                    self.colour_begin,
                    self.colour_end,
                    done,
                    self.slot_light,
                    self.records,
                    self.bodies,
                ],
                outputs=[self.slot_impulse, state_out.body_v, state_out.body_w, residual],
                device=dev,
                record_cmd=True,
            )

        sweeps = [sweep(k, 0, C) for k in range(ncap - 1)]
        light_sweeps = [sweep(k, 0, C, light=True) for k in range(ncap - 1)] if light_on else []
        sequential = {}  # (first colour, last colour, light) -> one thread sweeping them in order

        def sequential_sweep(first, last, light=False):
            if (first, last, light) not in sequential:
                sequential[first, last, light] = sweep(first, 1, 1, last, light).launch
            return sequential[first, last, light]

        check = self._check_launch(rec)
        light_check = (
            rec(CK.light_check_kernel, 1, [float(o.tolerance)], [self.light_residual, self.light_done])
            if light_on
            else None
        )
        solve = []  # filled in place each step by colour()

        def colour():
            limit = int(o.contact_colour_rounds_max)
            done = 0
            # first batch: the last step's round count (+2), so that usually one read suffices;
            # rounds after the colouring is complete are no-ops on the device
            batch = 16 if self.colour_info_last is None else max(16, self.colour_info_last["rounds"] + 2)
            while True:
                for r in range(done, min(done + batch, limit)):
                    rounds[2 * (r & 1)]()
                    rounds[2 * (r & 1) + 1]()
                done = min(done + batch, limit)
                batch = 16
                info = self.colour_info.numpy().copy()  # on the CPU numpy() is a view
                if info[CK.INFO_PENDING] == 0 or done >= limit:
                    break
            for op in bucket:
                op()
            ncol = int(info[CK.INFO_COLOURS])
            nover = int(info[CK.INFO_OVERFLOW] + info[CK.INFO_PENDING])
            size = int(info[CK.INFO_SIZE_MAX])
            # the tail: the last parallel colours with at most contact_colour_tail_max contacts
            # in all, swept by one thread with the overflow colour (contiguous in sort order)
            npar, tail = ncol, 0
            tail_max = int(self.tuning.contact_colour_tail_max)
            if tail_max > 0 and ncol:
                sizes = self.colour_size.numpy()[:ncol]
                while npar > 0 and tail + int(sizes[npar - 1]) <= tail_max:
                    npar -= 1
                    tail += int(sizes[npar])
            self.colour_info_last = {
                "colours": ncol + (1 if nover else 0),
                "parallel_colours": ncol,
                "overflow_contacts": nover,
                "largest_colour": size,
                "tail_colours": ncol - npar,
                "tail_contacts": tail,
                "rounds": int(info[CK.INFO_ROUNDS]),
                "rounds_capped": bool(info[CK.INFO_PENDING] > 0),
            }
            # threads per colour launch: the largest colour rounded up to a power of two (few
            # distinct launch shapes, so few CUDA graphs per plan)
            dim = min(1 << max(size - 1, 0).bit_length(), C) if size else 1
            for k in range(npar):
                sweeps[k].set_dim(dim)
            seq_range = None
            if npar < ncol or nover:
                seq_range = (npar if npar < ncol else ncap - 1, ncap - 1 if nover else ncol - 1)
            seq = [] if seq_range is None else [sequential_sweep(*seq_range)]
            solve[:] = [sweeps[k].launch for k in range(npar)] + seq + [check]
            self._graph_variant = (npar, ncol, bool(nover), dim)
            # the light polish: the same colours over the light slots only (none: no launches)
            nlight = int(info[CK.INFO_LIGHT_SWEEPS]) if light_on else 0
            self._light_sweeps = nlight
            self.colour_info_last["light_sweeps"] = nlight
            if nlight > 0:
                for k in range(npar):
                    light_sweeps[k].set_dim(dim)
                lseq = [] if seq_range is None else [sequential_sweep(*seq_range, True)]
                self._light_solve = [light_sweeps[k].launch for k in range(npar)] + lseq + [light_check]
            else:
                self._light_solve = []

        return pre + [colour], solve, finish

    # ------------------------------------------------------------------ outputs (host, on request)
    def colour_stats(self) -> dict | None:
        """contact_colored: the last step's colouring (no sync: read during the step): colours
        (incl. the overflow colour when used), parallel_colours, overflow_contacts (swept by
        one thread), largest_colour (contacts), rounds, rounds_capped, light_sweeps (light
        polish sweeps launched at most, 0: no light contacts or local_sweeps = 0); None for
        other methods or before the first step."""
        return None if self.colour_info_last is None else dict(self.colour_info_last)

    def iterations(self) -> int:
        """Sweeps used in the last step (host sync)."""
        return int(self.solve_stats.numpy()[0])

    def residual_last(self) -> float:
        """Residual (m/s) after the last step's final sweep (host sync)."""
        return float(self.solve_stats.numpy()[1])

    def residuals(self) -> np.ndarray:
        """Residual (m/s) after each sweep of the last step (needs ``record_residuals=True``)."""
        return self.residual_history.numpy()[: self.iterations()].copy()

    def _body_sums(self, contacts):
        m = self.model
        B = max(m.body_count, 1)
        dev = m.device
        fsum = wp.zeros(B, dtype=wp.vec3, device=dev)
        fabs = wp.zeros(B, dtype=wp.float32, device=dev)
        nact = wp.zeros(B, dtype=wp.int32, device=dev)
        wp.launch(
            K.body_contact_sums_kernel,
            dim=self.contact_capacity,
            inputs=[self.contact_rows(contacts), contacts.force],
            outputs=[fsum, fabs, nact],
            device=dev,
        )
        n = m.body_count
        return (fsum.numpy()[:n].astype(np.float64), fabs.numpy()[:n].astype(np.float64), nact.numpy()[:n])

    def body_contact_forces(self, contacts) -> np.ndarray:
        """Net contact force on every body (N, world), (B, 3), from the last step."""
        return self._body_sums(contacts)[0]

    def wall_reactions(self, contacts, bodies) -> np.ndarray:
        """Sum of contact forces (N, world) on each of ``bodies`` (e.g. the six walls), (k, 3)."""
        return self.body_contact_forces(contacts)[np.asarray(bodies, dtype=np.int64)]

    def unbalanced_force(self, state, contacts) -> UnbalancedForce:
        """Unbalanced force ratio per body |Σ f_c + m g + f_applied| / mean|f_c| and the
        system's (mean over dynamic bodies with contacts), from the last step."""
        m = self.model
        fsum, fabs, nact = self._body_sums(contacts)
        dyn = m.body_flags_np == BODY_DYNAMIC
        net = fsum + state.body_f.numpy().astype(np.float64)
        net[dyn] += m.body_mass[dyn, None] * m.gravity_np[None, :]
        has = nact > 0
        ratio = np.zeros(m.body_count)
        mean_f = np.where(has, fabs / np.maximum(nact, 1), 1.0)
        ratio[dyn] = np.where(has[dyn], np.linalg.norm(net[dyn], axis=1) / mean_f[dyn], np.inf)
        sel = dyn & has
        system = float(ratio[sel].mean()) if sel.any() else 0.0
        return UnbalancedForce(ratio=ratio, system=system, has_contacts=has)
