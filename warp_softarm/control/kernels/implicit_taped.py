"""Gradient of a rollout of the implicit integrator on a ``wp.Tape`` (issue 14, its adjoint).

A standalone reference: the loss a_q sum_f c_f J_q(t_f) + a_v J_v(T) (c_f the trapezoid weights of
the output frames, J_q = |tip - q*|^2, J_v the kinetic energy) of one rollout of
:mod:`warp_softarm.dynamics.implicit`, differentiated with respect to the tabulated control values.
``DynamicObjective(integrator="implicit", adjoint="tape")`` runs it (with the control cost added
on the host), and it is the reference the fused implicit adjoint is checked against.

One step (state q, v -> x, v') on the tape:

    solve      x, Lambda with Res(x, Lambda; q, v, u) = 0  (Newton, outside the tape; the residual of
               dynamics/kernels/implicit_step.py)                        custom adjoint, below
    velocity   v* = 2 (x - q)/h - v + w G(q)^T Lambda / h                 per-node kernel, autodiff
    project    v' = v* + W G(x)^T mu, G(x) v' = 0                          taped_step's adjoint
    tip        J_q(t) at output frames, the loss last                      taped_step kernels

Adjoint of the solve (implicit function theorem): with J = dRes/d(x, Lambda) (the banded Jacobian
the forward Newton factors, at the converged point) and zbar = (xbar, Lambdabar), solve
J^T xi = zbar (the transposed banded LU), then (qbar, vbar, ubar) += -(dRes/d(q, v, u))^T xi: the
residual is written as per-node kernels (midpoint and mean velocity, the conservative forces of
taped_step, the friction, the residual rows) that Warp's autodiff differentiates on a second
tape seeded with -xi. Exact for the converged solve; the forward solves to a tight tolerance so
that the map is smooth at round-off.

Adaptive steps (issue 23, item 5; ``loss_and_gradient(schedules=...)``): each arm replays the
accepted step sequence an adaptive run recorded (dynamics.implicit.ImplicitRollout.schedules(): a
level per accepted step H = h / 2^level, taken as its two halves as advance_adaptive keeps them),
the step sizes held constant: the map differentiated is the fixed-schedule map of that sequence
(a rejection moving with u would change it by a jump; central differences hold the sequence). One
tape per arm (B = 1), so an arm's loss and gradient are those of the arm alone, bit for bit; an
all-h sequence is the fixed step at 2 substeps, bit for bit (tests/test_adjoint_implicit.py).
"""


import types as _pytypes

import numpy as np
import warp as wp

from warp_softarm.errors import SimulationDiverged
from warp_softarm.control.kernels.taped_step import taped_step
from warp_softarm.dynamics.implicit import constraint_tolerance
from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH, implicit_kernels
from warp_softarm.dynamics.kernels.rollout import rollout
from warp_softarm.physics.contact import obstacle_struct
from warp_softarm.physics.terms import physics, precision_factory

#: Forward Newton tolerances of the taped rollout (tighter than a plain rollout's: central
#: differences of the loss at 1e-6 relative need the solve exact to ~1e-13; the constraint's
#: is raised to the round-off floor of dynamics.implicit.constraint_tolerance at large N).
TAPED_NEWTON_TOL = 1e-13
TAPED_CONSTRAINT_TOL = 1e-14
TAPED_MAX_NEWTON = 40


def taped_tolerances(types, nodes: int) -> tuple[float, float]:
    """(constraint, Newton update) tolerances of the differentiated rollout: the TAPED_* values in
    float64; in float32, where those are below round-off, the plain rollout's (dynamics.implicit)."""
    from warp_softarm.dynamics.implicit import NEWTON_TOL

    if types.name == "float64":
        return constraint_tolerance(types, nodes, TAPED_CONSTRAINT_TOL), TAPED_NEWTON_TOL
    return constraint_tolerance(types, nodes), NEWTON_TOL[types.name]


@precision_factory
def implicit_taped(precision, scheme: str = "midpoint") -> _pytypes.SimpleNamespace:
    """Build (once per precision and scheme) the per-node residual kernels and the solve's adjoint
    kernels. ``scheme`` (dynamics/kernels/implicit_step.SCHEMES): "energy" differentiates the
    energy-consistent step: its forces (``discrete_gradient_rows``: physics/terms.joint_discrete_gradient
    between the links of q and x, the gradients at their mean), its impulse on the mean links, and
    v* = 2 (x - q)/h - v."""
    P = physics(precision)
    R, V = P.real, P.vec2
    I = implicit_kernels(precision, 0, scheme)
    CT = I.contact
    K = rollout(precision)
    ENERGY = scheme == "energy"

    @wp.func
    def friction_rate_at(joint: P.JointRows, pa: int, vh: P.Vec2Rows, arm: int, k: int, n: int,
                         link_length: R) -> V:
        """r_k = gamma_k e_k / l^3, e_k = v_k+1 - 2 v_k + v_k-1 (v_-1 = v_0 = 0), k = 0..N-1, else 0
        (mirrors taped_step.friction_rate and rollout.eval_friction_forces)."""
        if k < 0 or k >= n:
            return V(R(0.0), R(0.0))
        e = vh[arm, k + 1] - R(2.0) * vh[arm, k]
        if k >= 1:
            e = e + vh[arm, k - 1]
        return P.internal_friction_rate(e, joint[pa, k], link_length)

    @wp.kernel(module="unique")
    def midpoint_rows(q: P.Vec2Rows, x: P.Vec2Rows, step: R, y_out: P.Vec2Rows, vh_out: P.Vec2Rows):
        """y = (q + x)/2, vh = (x - q)/h."""
        arm, j = wp.tid()
        y_out[arm, j] = R(0.5) * (q[arm, j] + x[arm, j])
        vh_out[arm, j] = (x[arm, j] - q[arm, j]) / step

    @wp.kernel(module="unique")
    def friction_rows(joint: P.JointRows, link_length: R, nodes: int, vh: P.Vec2Rows, fric_out: P.Vec2Rows):
        """F_f,j = -beta_j w_j v_j - r_j-1 + 2 r_j - r_j+1 (j >= 1; F_f,0 = 0)."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        f = V(R(0.0), R(0.0))
        if j >= 1:
            f = (P.environmental_friction(vh[arm, j], joint[pa, j]) - friction_rate_at(joint, pa, vh, arm, j - 1, nodes, link_length)
                 + R(2.0) * friction_rate_at(joint, pa, vh, arm, j, nodes, link_length)
                 - friction_rate_at(joint, pa, vh, arm, j + 1, nodes, link_length))
        fric_out[arm, j] = f

    @wp.func
    def impulse_link(q: P.Vec2Rows, x: P.Vec2Rows, arm: int, k: int) -> V:
        """The impulse's link k: d_k(q) (midpoint), (d_k(q) + d_k(x))/2 (energy; implicit_step.impulse_link)."""
        r = q[arm, k] - q[arm, k - 1]
        if wp.static(ENERGY):
            r = R(0.5) * (r + (x[arm, k] - x[arm, k - 1]))
        return r

    @wp.func
    def impulse_at(joint: P.JointRows, pa: int, q: P.Vec2Rows, x: P.Vec2Rows, lam: P.RealRows, arm: int, j: int,
                   n: int) -> V:
        """w_j (Lambda_j r_j - Lambda_j+1 r_j+1), r = impulse_link (row j of W G^T Lambda)."""
        out = lam[arm, j] * impulse_link(q, x, arm, j)
        if j < n:
            out = out - lam[arm, j + 1] * impulse_link(q, x, arm, j + 1)
        return joint[pa, j].inv_mass * out

    @wp.func
    def joint_discrete_gradients(joint: P.JointRows, pa: int, q: P.Vec2Rows, x: P.Vec2Rows, arm: int, k: int,
                                 link_length: R, u: P.Controls, ua: int, lo: int, hi: int, w: R):
        """Joint k's (D_c grad c + D_p grad p) in (d_k, d_k+1) at the mean links, D from the links of q to x
        (terms.joint_discrete_gradient; implicit_step.discrete_gradient_forces)."""
        a0 = P.link_vector(q, arm, k, link_length)
        b0 = P.link_vector(q, arm, k + 1, link_length)
        a1 = P.link_vector(x, arm, k, link_length)
        b1 = P.link_vector(x, arm, k + 1, link_length)
        jp = joint[pa, k]
        d_c, d_p, d_cc, d_pp = P.joint_discrete_gradient(P.cross2(a0, b0), P.cross2(a1, b1), wp.dot(a0, b0),
                                                         wp.dot(a1, b1), jp,
                                                         P.control_target_at(jp, u, ua, lo, hi, w, k), link_length)
        am = R(0.5) * (a0 + a1)
        bm = R(0.5) * (b0 + b1)
        gax, gay, gbx, gby = P.joint_gradients_from(d_c, d_p, am[0], am[1], bm[0], bm[1])
        return V(gax, gay), V(gbx, gby)

    @wp.func
    def link_discrete_gradient(joint: P.JointRows, pa: int, q: P.Vec2Rows, x: P.Vec2Rows, arm: int, i: int, n: int,
                               link_length: R, u: P.Controls, ua: int, lo: int, hi: int, w: R) -> V:
        """g_i = D_{i-1}/dd_i + D_i/dd_i (i = 1..N), taped_step.link_potential_gradient's discrete form."""
        ga, gb = joint_discrete_gradients(joint, pa, q, x, arm, i - 1, link_length, u, ua, lo, hi, w)
        g = gb
        if i < n:
            ga2, gb2 = joint_discrete_gradients(joint, pa, q, x, arm, i, link_length, u, ua, lo, hi, w)
            g = gb + ga2
        return g

    @wp.kernel(module="unique")
    def discrete_gradient_rows(joint: P.JointRows, link_length: R, nodes: int, u: P.Controls, lo: int, hi: int, w: R,
                               q: P.Vec2Rows, x: P.Vec2Rows, force_out: P.Vec2Rows):
        """F_j = g_j+1 - g_j with the discrete g (link_discrete_gradient; F_0 = 0): the energy-consistent force."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        f = V(R(0.0), R(0.0))
        if j >= 1:
            f = -link_discrete_gradient(joint, pa, q, x, arm, j, nodes, link_length, u, ua, lo, hi, w)
            if j < nodes:
                f = f + link_discrete_gradient(joint, pa, q, x, arm, j + 1, nodes, link_length, u, ua, lo, hi, w)
        force_out[arm, j] = f

    @wp.kernel(module="unique")
    def residual_rows(joint: P.JointRows, link_length: R, nodes: int, step: R, q: P.Vec2Rows, v: P.Vec2Rows,
                      x: P.Vec2Rows, lam: P.RealRows, force: P.Vec2Rows, fric: P.Vec2Rows,
                      res_out: P.Vec2Rows, cres_out: P.RealRows):
        """Res of the step (implicit_step.py): node rows x - q - h v - h^2/2 w (F + F_f) + w G(q)^T Lambda,
        constraint rows (|x_j - x_j-1|^2 - l^2)/2."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        r = V(R(0.0), R(0.0))
        c = R(0.0)
        if j >= 1:
            w_j = joint[pa, j].inv_mass
            r = (x[arm, j] - q[arm, j] - step * v[arm, j] - (R(0.5) * step * step * w_j) * (force[arm, j] + fric[arm, j])
                 + impulse_at(joint, pa, q, x, lam, arm, j, nodes))
            d = x[arm, j] - x[arm, j - 1]
            c = R(0.5) * (wp.dot(d, d) - link_length * link_length)
        res_out[arm, j] = r
        cres_out[arm, j] = c

    @wp.kernel(module="unique")
    def velocity_rows(joint: P.JointRows, nodes: int, step: R, q: P.Vec2Rows, v: P.Vec2Rows, x: P.Vec2Rows,
                      lam: P.RealRows, vs_out: P.Vec2Rows):
        """v* = 2 (x - q)/h - v + w G(q)^T Lambda / h (before the velocity projection; energy: v* = 2 (x - q)/h - v)."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        out = V(R(0.0), R(0.0))
        if j >= 1:
            out = R(2.0) * (x[arm, j] - q[arm, j]) / step - v[arm, j]
            if wp.static(not ENERGY):
                out = out + impulse_at(joint, pa, q, x, lam, arm, j, nodes) / step
        vs_out[arm, j] = out

    @wp.kernel(enable_backward=False, module="unique")
    def copy_state(q: P.Vec2Rows, v: P.Vec2Rows, lam: P.RealRows, q_out: P.Vec2Rows, v_out: P.Vec2Rows,
                   lam_out: P.RealRows):
        """Start of a step's solve: x = q, v, Lambda (off the tape: the solve overwrites them)."""
        arm, j = wp.tid()
        q_out[arm, j] = q[arm, j]
        v_out[arm, j] = v[arm, j]
        lam_out[arm, j] = lam[arm, j]

    @wp.kernel(enable_backward=False, module="unique")
    def factor_step(joint: P.JointRows, link_length: R, nodes: int, u: P.Controls, u_times: wp.array(dtype=R),
                    t_mid: R, step: R, q: P.Vec2Rows, x: P.Vec2Rows, lam: P.RealRows, y: P.Vec2Rows, vh: P.Vec2Rows,
                    target: P.RealRows, band: I.Band):
        """J = dRes/d(x, Lambda) at the converged step, factored (implicit_step.assemble_step_jacobian)."""
        arm = wp.tid()
        pa = arm % joint.shape[0]
        I.midpoint_state(arm, nodes, step, q, x, y, vh)
        K.eval_control_targets(joint, pa, u, u_times, arm % u.shape[0], t_mid, arm, nodes, target)
        I.assemble_step_jacobian(CT.Obstacle(), 1, joint, pa, arm, nodes, step, link_length, q, y, x, lam, target, band)
        I.band_factor(band, arm, 3 * nodes)

    @wp.kernel(enable_backward=False, module="unique")
    def solve_transposed(band: I.Band, nodes: int, adj_x: P.Vec2Rows, adj_lam: P.RealRows, work: P.RealRows,
                         xi_x_out: P.Vec2Rows, xi_c_out: P.RealRows):
        """xi = J^-T (xbar, Lambdabar): U^T y = b (forward), L^T xi = y (backward), J = L U banded."""
        arm = wp.tid()
        rows = 3 * nodes
        for j in range(1, nodes + 1):
            work[arm, 3 * (j - 1)] = adj_x[arm, j][0]
            work[arm, 3 * (j - 1) + 1] = adj_x[arm, j][1]
            work[arm, 3 * (j - 1) + 2] = adj_lam[arm, j]
        I.band_solve_transposed(band, arm, rows, work)
        xi_x_out[arm, 0] = V(R(0.0), R(0.0))
        xi_c_out[arm, 0] = R(0.0)
        for j in range(1, nodes + 1):
            xi_x_out[arm, j] = -V(work[arm, 3 * (j - 1)], work[arm, 3 * (j - 1) + 1])
            xi_c_out[arm, j] = -work[arm, 3 * (j - 1) + 2]

    return _pytypes.SimpleNamespace(
        midpoint_rows=midpoint_rows, friction_rows=friction_rows, residual_rows=residual_rows,
        discrete_gradient_rows=discrete_gradient_rows, step_kernel=I.advance_arms_implicit, scheme=scheme,
        velocity_rows=velocity_rows, copy_state=copy_state, factor_step=factor_step,
        solve_transposed=solve_transposed,
    )


def _segment(times: np.ndarray, t: float) -> tuple[int, int, float]:
    """(lo, hi, w) of physics.control_segment at t, on the host (same float64 operations)."""
    m = times.size
    if m == 1:
        return 0, 1, 0.0
    if t >= times[-1]:
        return m - 2, m - 1, 1.0
    if t <= times[0]:
        return 0, 1, 0.0
    lo = int(np.searchsorted(times, t, side="right") - 1)
    return lo, lo + 1, float((t - times[lo]) / (times[lo + 1] - times[lo]))


#: A run of one step size in a replayed step sequence is cut after this many steps (the fused
#: adjoint's per-run storage: at N = 400, 2048 steps hold ~46 MB per arm).
RUN_STEPS = 2048


def schedule_steps(levels, h: float, substeps: int, intervals: int):
    """(plan, frame_steps) of :func:`schedule_runs`."""
    plan, frame_steps, _ = schedule_runs(levels, h, substeps, intervals)
    return plan, frame_steps


def schedule_runs(levels, h: float, substeps: int, intervals: int):
    """(plan, frame_steps, runs) of an adaptive step sequence: ``levels`` the accepted steps' levels
    in order (H = h / 2^level, each integrated as two halves, dynamics/kernels/implicit_step.advance_adaptive),
    plan the (start time, size) of every half step, frame_steps[f] the number of steps to output
    frame f (t = f dt, dt = substeps h), runs the (first step, steps) of the runs of one size H' (at
    most RUN_STEPS long), in which the steps start at n0 H' + i H' (n0 = the run's start / H'; the
    fused adjoint launches one run at a time with that arithmetic). Raises ValueError where the
    levels do not tile the horizon in aligned dyadic steps."""
    levels = [int(x) for x in levels]
    top = max(levels, default=0) + 1
    whole = 1 << top  # ticks of h / 2^top per step h
    plan, frame_steps, j, tick = [], [0], 0, 0
    ticks = []  # each half step's start in ticks from t = 0, and its level
    for lv in levels:
        span = whole >> lv
        if lv < 0 or tick % span:
            raise ValueError(f"level {lv} at tick {tick}/{whole} of step {j}: not an aligned dyadic step")
        ticks += [(j * whole + tick, lv), (j * whole + tick + span // 2, lv)]
        plan += [h / (1 << (lv + 1))] * 2
        tick += span
        if tick == whole:
            j, tick = j + 1, 0
            if j % substeps == 0:
                frame_steps.append(len(plan))
    if j != intervals * substeps or tick:
        raise ValueError(f"the levels cover {j + tick / whole} steps h, not {intervals * substeps}")
    # start times: n0 H' + i H' in each run of one step size H' (n0 = the run's start / H', an
    # integer: the steps are aligned), the arithmetic of the fused adjoint's segment launches
    times, runs, s0 = [], [], 0
    for s, (start, lv) in enumerate(ticks):
        if lv != ticks[s0][1] or s - s0 == RUN_STEPS:
            runs.append((s0, s - s0))
            s0 = s
        n0 = ticks[s0][0] // ((whole >> lv) // 2)
        times.append(n0 * plan[s] + (s - s0) * plan[s])
    if ticks:
        runs.append((s0, len(ticks) - s0))
    return list(zip(times, plan)), frame_steps, runs


class ImplicitTapedRollout:
    """Loss and gradient (w.r.t. the control samples) of an implicit rollout from rest.

    Args:
        model: physics.table.Model (float64 for gradient checks).
        control: TabulatedControl (its times; ``loss``/``loss_and_gradient`` take the values).
        q0: (B, N+1, 2) initial positions; v0: initial velocities (default zero).
        targets: (B or 1, 2). dt, substeps, intervals: output interval, steps per interval, intervals.
        distance_weight, kinetic_weight: a_q, a_v of the loss.
    """

    def __init__(self, model, control, q0, *, targets, dt, substeps, intervals, distance_weight=1.0,
                 kinetic_weight=1.0, v0=None, scheme: str = "midpoint"):
        from warp_softarm.model.precision import types_of

        self.model, self.T = model, types_of(model.precision)
        self.scheme = scheme
        self.k = implicit_taped(model.precision, scheme)
        self.ts = taped_step(model.precision)
        self.step_kernel = self.k.step_kernel
        self.no_object = obstacle_struct(None, model.params, 1, tau=1.0, precision=model.precision,
                                         device=model.device)
        self.times = np.asarray(control.times, dtype=np.float64)
        self.u_shape = control.values.shape
        self.q0 = np.ascontiguousarray(q0, dtype=self.T.np_dtype)
        self.batch = self.q0.shape[0]
        self.v0 = np.zeros_like(self.q0) if v0 is None else np.ascontiguousarray(v0, dtype=self.T.np_dtype)
        self.targets = wp.array(np.ascontiguousarray(targets, dtype=self.T.np_dtype), dtype=self.T.vec2,
                                device=model.device)
        self.dt, self.substeps, self.intervals = float(dt), int(substeps), int(intervals)
        self.h = self.dt / self.substeps
        self.a_q, self.a_v = float(distance_weight), float(kinetic_weight)
        fw = np.full(self.intervals + 1, self.dt)
        fw[0] = fw[-1] = 0.5 * self.dt
        self.frame_weights = wp.array(fw.astype(self.T.np_dtype), dtype=self.T.real, device=model.device)

    def _rows(self, dtype, width=None, grad=False):
        n1 = self.model.nodes + 1 if width is None else width
        return wp.zeros((self.batch, n1), dtype=dtype, device=self.model.device, requires_grad=grad)

    def loss_and_gradient(self, values: np.ndarray, *, gradient: bool = True, allow_divergence: bool = False,
                          frames: bool = False, schedules=None):
        """(loss (B,), d sum(loss) / d values, shaped like values) for control samples ``values``.

        After a call ``self.last`` holds per-arm ``int_jq`` (sum_f c_f J_q(t_f)), ``jv_final``,
        ``diverged`` (bool; with ``allow_divergence`` such an arm's loss is inf instead of an error)
        and, with ``frames``, ``tip`` (B, F, 2) and ``jv`` (B, F) at the output frames.

        ``schedules`` (None: every arm the uniform steps h = dt / substeps): per arm the levels of an
        adaptive run's accepted steps (dynamics.implicit.ImplicitRollout.schedules()); arm b then
        takes that sequence, each accepted H = h / 2^level as its two halves (:func:`schedule_steps`),
        the step sizes constants of the map. Each arm runs on its own tape (its steps are its own),
        so its loss and gradient are those of the arm alone, bit for bit."""
        if schedules is not None:
            return self._scheduled(values, schedules, gradient=gradient, allow_divergence=allow_divergence,
                                   frames=frames)
        steps = self.intervals * self.substeps
        plan = [(i * self.h, self.h) for i in range(steps)]
        return self._run(values, plan, [f * self.substeps for f in range(self.intervals + 1)], gradient=gradient,
                         allow_divergence=allow_divergence, frames=frames)

    def _scheduled(self, values, schedules, *, gradient, allow_divergence, frames):
        """loss_and_gradient of per-arm step sequences: one B = 1 tape per arm."""
        if len(schedules) != self.batch:
            raise ValueError(f"expected {self.batch} schedules, got {len(schedules)}")
        vals = np.broadcast_to(values, self.u_shape)
        outs, grads, lasts = [], [], []
        for b, levels in enumerate(schedules):
            sub = self._arm(b)
            plan, frame_steps = schedule_steps(levels, self.h, self.substeps, self.intervals)
            out, grad = sub._run(vals[b:b + 1], plan, frame_steps, gradient=gradient,
                                 allow_divergence=allow_divergence, frames=frames, arm=b)
            outs.append(out)
            grads.append(grad)
            lasts.append(sub.last)
        self.last = {key: np.concatenate([x[key] for x in lasts]) for key in lasts[0]}
        return np.concatenate(outs), (np.concatenate(grads) if gradient else None)

    def _arm(self, b: int) -> "ImplicitTapedRollout":
        """Arm b's rollout alone (its joint row, start, target and control samples), kept."""
        import dataclasses

        self._arms = getattr(self, "_arms", {})
        if b not in self._arms:
            m = self.model
            pb = b % m.joint.shape[0]
            model = dataclasses.replace(m, params=[m.params[pb % len(m.params)]], joint=m.joint[pb:pb + 1])
            control = _pytypes.SimpleNamespace(times=self.times, values=np.zeros((1,) + tuple(self.u_shape[1:])))
            tg = self.targets.numpy()
            self._arms[b] = ImplicitTapedRollout(model, control, self.q0[b:b + 1], v0=self.v0[b:b + 1],
                                                 targets=tg[b % tg.shape[0]:b % tg.shape[0] + 1], dt=self.dt,
                                                 substeps=self.substeps, intervals=self.intervals,
                                                 distance_weight=self.a_q, kinetic_weight=self.a_v,
                                                 scheme=self.scheme)
        return self._arms[b]

    def _run(self, values, plan, frame_steps, *, gradient, allow_divergence, frames, arm=0):
        """The taped rollout of the steps ``plan`` ((start time, size) each, every arm the same) with
        the output frames after steps ``frame_steps`` (frame f: the state after frame_steps[f] steps).
        ``arm``: the batch row of this rollout's first arm (error messages)."""
        T, m, k, ts = self.T, self.model, self.k, self.ts
        dev, B, n = m.device, self.batch, m.nodes
        n1 = n + 1
        l_real = T.real(m.link_length)
        u = wp.array(np.ascontiguousarray(np.broadcast_to(values, self.u_shape), dtype=T.np_dtype), dtype=T.real,
                     device=dev, requires_grad=True)
        u_times = wp.array(self.times.astype(T.np_dtype), dtype=T.real, device=dev)
        frame_of = {s: f for f, s in enumerate(frame_steps) if f > 0}
        q = [wp.array(self.q0, dtype=T.vec2, device=dev, requires_grad=True)]
        v = [wp.array(self.v0, dtype=T.vec2, device=dev, requires_grad=True)]
        lam_prev = self._rows(T.real)
        jq = wp.zeros((self.intervals + 1, B), dtype=T.real, device=dev, requires_grad=True)
        loss = wp.zeros(B, dtype=T.real, device=dev, requires_grad=True)
        scratch = {name: self._rows(T.vec2) for name in ("q_old", "v_old", "y", "vh", "force", "fric", "v_tmp")}
        scratch.update({name: self._rows(T.real) for name in ("target", "cp", "dp", "sigma")})
        band = wp.zeros((B, 3 * n, BAND_WIDTH), dtype=T.real, device=dev)
        rhs = self._rows(T.real, 3 * n)
        status = wp.zeros(B, dtype=int, device=dev)
        cerr = wp.zeros(B, dtype=T.real, device=dev)
        counts = [wp.zeros(B, dtype=int, device=dev) for _ in range(3)]  # no halving: a fixed-step map
        tape = wp.Tape()
        with tape:
            wp.launch(ts.tip_target_distance, dim=B, inputs=[q[0], self.targets, n, 0], outputs=[jq], device=dev)
            for i, (t0, h) in enumerate(plan):
                h_real = T.real(h)
                x, lam = self._rows(T.vec2, grad=True), self._rows(T.real, grad=True)
                wp.launch(k.copy_state, dim=(B, n1), inputs=[q[i], v[i], lam_prev],
                          outputs=[x, scratch["v_tmp"], lam], device=dev, record_tape=False)
                wp.launch(self.step_kernel, dim=B,
                          inputs=[m.joint, l_real, n, u, u_times, T.real(t0), h_real, 1, i,
                                  *[T.real(x) for x in taped_tolerances(T, n)],
                                  TAPED_MAX_NEWTON,
                                  T.real(0.05), 0, x, scratch["v_tmp"], lam, scratch["target"],
                                  scratch["q_old"], scratch["v_old"], scratch["y"], scratch["vh"], scratch["force"],
                                  scratch["fric"], band, rhs, scratch["cp"], scratch["dp"], self.no_object],
                          outputs=[scratch["sigma"], status, cerr, counts[0], counts[1], counts[2]], device=dev,
                          record_tape=False)
                if gradient:
                    tape.record_func(self._solve_adjoint(u, u_times, t0, h, q[i], v[i], x, lam),
                                     [q[i], v[i], x, lam])
                vs = self._rows(T.vec2, grad=True)
                wp.launch(k.velocity_rows, dim=(B, n1), inputs=[m.joint, n, h_real, q[i], v[i], x, lam],
                          outputs=[vs], device=dev)
                v_next, mu = self._rows(T.vec2, grad=True), self._rows(T.real)
                wp.launch(ts.project_velocities, dim=B,
                          inputs=[m.joint, l_real, n, x, vs, scratch["cp"], scratch["dp"]], outputs=[v_next, mu],
                          device=dev, record_tape=False)
                if gradient:
                    tape.record_func(self._velocity_adjoint(x, vs, v_next, mu, scratch), [x, vs, v_next])
                q.append(x)
                v.append(v_next)
                lam_prev = lam
                if i + 1 in frame_of:
                    wp.launch(ts.tip_target_distance, dim=B, inputs=[x, self.targets, n, frame_of[i + 1]],
                              outputs=[jq], device=dev)
            wp.launch(ts.segment_loss, dim=B,
                      inputs=[m.joint, n, self.frame_weights, T.real(self.a_q), T.real(self.a_v), jq, v[-1]],
                      outputs=[loss], device=dev)
        status_np = status.numpy()
        bad = np.flatnonzero(status_np)
        jq_np = jq.numpy().astype(np.float64)
        fw = self.frame_weights.numpy().astype(np.float64)
        out = loss.numpy().astype(np.float64)
        self.last = {"int_jq": fw @ jq_np, "jv_final": self._kinetic(v[-1]), "diverged": status_np != 0}
        if frames:
            fr = [q[s].numpy() for s in frame_steps]
            self.last["tip"] = np.stack([x[:, -1] for x in fr], axis=1).astype(np.float64)
            self.last["jv"] = np.stack([self._kinetic(v[s]) for s in frame_steps], axis=1)
        if bad.size and not allow_divergence:
            t_fail, h_fail = plan[status_np[bad[0]] - 1]
            raise SimulationDiverged(f"arm {arm + int(bad[0])}: the taped implicit step h = {h_fail:.3g} from t = {t_fail:.6g} did not converge (last residual/update {cerr.numpy()[bad[0]]:.3g})")
        if bad.size:
            out = np.where(status_np != 0, np.inf, out)
            if gradient:
                raise SimulationDiverged(f"arm {arm + int(bad[0])}: the taped implicit step did not converge")
        if not gradient:
            tape.reset()
            return out, None
        tape.backward(grads={loss: wp.array(np.ones(B, dtype=T.np_dtype), dtype=T.real, device=dev)})
        grad = u.grad.numpy().astype(np.float64)
        tape.reset()
        return out, grad

    def _kinetic(self, v_wp) -> np.ndarray:
        """J_v = 1/2 sum_k m_k |v_k|^2 per arm, on the host (physics.kinetic_energy's masses)."""
        mass = self.model.joint.numpy()["mass"].astype(np.float64)
        vv = v_wp.numpy().astype(np.float64)
        m = mass[np.arange(self.batch) % mass.shape[0]]
        return 0.5 * np.einsum("bk,bk->b", m[:, 1:], np.sum(vv[:, 1:] ** 2, axis=-1))

    def _solve_adjoint(self, u, u_times, t0, h, q_i, v_i, x, lam):
        """The implicit-function adjoint of the solve of the step of size h from t0 (module docstring)."""
        T, m, k, ts = self.T, self.model, self.k, self.ts
        dev, B, n = m.device, self.batch, m.nodes
        n1 = n + 1
        t_mid = t0 + 0.5 * h
        lo, hi, w = _segment(self.times, t_mid)

        def backward():
            y, vh = self._rows(T.vec2), self._rows(T.vec2)
            target = self._rows(T.real)
            band = wp.zeros((B, 3 * n, BAND_WIDTH), dtype=T.real, device=dev)
            wp.launch(k.factor_step, dim=B,
                      inputs=[m.joint, T.real(m.link_length), n, u, u_times, T.real(t_mid), T.real(h), q_i, x, lam,
                              y, vh, target, band], device=dev)
            xi_x, xi_c = self._rows(T.vec2), self._rows(T.real)
            wp.launch(k.solve_transposed, dim=B, inputs=[band, n, x.grad, lam.grad, self._rows(T.real, 3 * n)],
                      outputs=[xi_x, xi_c], device=dev)
            # (qbar, vbar, ubar) += (dRes/d(q, v, u))^T (-xi): a second tape over the residual's kernels
            x_c, lam_c = wp.clone(x, requires_grad=False), wp.clone(lam, requires_grad=False)
            y2, vh2, f2, ff2 = (self._rows(T.vec2, grad=True) for _ in range(4))
            res, cres = self._rows(T.vec2, grad=True), self._rows(T.real, grad=True)
            inner = wp.Tape()
            with inner:
                wp.launch(k.midpoint_rows, dim=(B, n1), inputs=[q_i, x_c, T.real(h)], outputs=[y2, vh2], device=dev)
                if self.scheme == "energy":
                    wp.launch(k.discrete_gradient_rows, dim=(B, n1),
                              inputs=[m.joint, T.real(m.link_length), n, u, lo, hi, T.real(w), q_i, x_c], outputs=[f2],
                              device=dev)
                else:
                    wp.launch(ts.eval_conservative_forces, dim=(B, n1),
                              inputs=[m.joint, T.real(m.link_length), n, u, lo, hi, T.real(w), y2], outputs=[f2],
                              device=dev)
                wp.launch(k.friction_rows, dim=(B, n1), inputs=[m.joint, T.real(m.link_length), n, vh2],
                          outputs=[ff2], device=dev)
                wp.launch(k.residual_rows, dim=(B, n1),
                          inputs=[m.joint, T.real(m.link_length), n, T.real(h), q_i, v_i, x_c, lam_c, f2, ff2],
                          outputs=[res, cres], device=dev)
            inner.backward(grads={res: xi_x, cres: xi_c})
            inner.launches = []  # not reset(): that would zero the outer arrays' gradients too

        return backward

    def _velocity_adjoint(self, x, vs, v_next, mu, scratch):
        m, ts, dev, B = self.model, self.ts, self.model.device, self.batch

        def backward():
            bar = self._rows(self.T.vec2)
            wp.launch(ts.project_velocities_adjoint, dim=B,
                      inputs=[m.joint, self.T.real(m.link_length), m.nodes, x, v_next, mu, v_next.grad, scratch["cp"],
                              scratch["dp"], bar, x.grad, vs.grad], device=dev)

        return backward
