"""The implicit integrator: a step set by accuracy, not by the stiffest mode (issue 14).

Scheme: RATTLE with the forces at the midpoint (the variational integrator of the midpoint
discrete Lagrangian L_d = h [1/2 |x - q|_M^2 / h^2 - V((q + x)/2)] with the link constraints on
the nodes), friction at the mean velocity vh = (q_n+1 - q_n)/h:

    M (q_n+1 - q_n)/h = M v_n + h/2 (F(y) + F_f(vh)) - h/2 G(q_n)^T lambda,   |d_k(q_n+1)| = l
    M v_n+1 = M (q_n+1 - q_n)/h + h/2 (F(y) + F_f(vh)) - h/2 G(q_n+1)^T mu,  G(q_n+1) v_n+1 = 0

y = (q_n + q_n+1)/2. Second order, symmetric and symplectic without friction (energy error
bounded, no drift); on the linearized arm it is the trapezoidal (Newmark beta = 1/4) rule:
unconditionally stable, no numerical damping, frequencies lowered by (omega h)^2/12. Friction is
implicit (dissipative for any h). Inextensibility is exact: Newton solves the constraint to
round-off each step. The position step is Newton on (q_n+1, lambda): a banded system in the
joints (:mod:`warp_softarm.dynamics.kernels.implicit_step`), O(N) per arm, K arms per thread in
vector lanes as the explicit rollout; the velocity step is the explicit integrator's tridiagonal
projection.

Step rule (:func:`warp_softarm.physics.table.estimate_accurate_step`): h resolves the
cantilever's first three modes to a relative frequency error of 1e-3, independent of N; the
output interval dt is split into ceil(dt / h) substeps (1 at the paper's dt = 1e-3 and
parameters). A step that Newton cannot solve (too large for the nonlinearity) raises
:class:`SimulationDiverged` naming the step size, the arm and the time.

Adaptive steps (``rtol``, issue 23): each arm's step H = h / 2^level (h = dt / substeps the
largest) is set by a step-doubling error estimate (one step H against two of H/2 from the same
start, the halves kept; :func:`~warp_softarm.dynamics.kernels.implicit_step.implicit_kernels`'
``advance_adaptive``): local error per step <= rtol times the arm's length N l, in positions and
H times velocities. Rejected steps shrink, smooth ones grow back (to h at most: outputs stay on
the dt grid). A step rejected at the floor H = h / 2^(MAX_LEVEL - 1) raises SimulationDiverged
naming the arm, the time and the reason. rtol = None: the fixed step above, unchanged. Global tip
error ~ rtol^(2/3) (error per step ~ H^3; tests/test_implicit_integrator.py); issue 23's N = 200
cases run at every rtol in 1e-3 ... 1e-6 (DEFAULT_RTOL below). The adjoint through adaptive
steps (``DynamicObjective(integrator="implicit", rtol=...)``, fused one arm per thread or on the
tape) differentiates the fixed-schedule map of each arm's recorded accepted step sequence
(``schedule_capacity``, ``schedules()``; the step sizes constants); the vector-lane adjoint takes
the fixed step only.

Schemes (``scheme``, :data:`SCHEMES`): "midpoint" (above; the default, and the scheme the
adjoints differentiate) or "energy", the energy-consistent step: the joint terms' discrete
gradient (physics/terms.joint_discrete_gradient) instead of their gradient at y, the constraint
impulse on the midpoint links, v* = 2 vh - v_n. Its force does exactly the work V(q_n) - V(q_n+1)
and its impulse none, so without friction its energy never rises (the velocity projection only
lowers it): the midpoint rule's growing Nyquist mode where the curvature penalty is active
(docs/dynamics.md, issue 23) cannot appear. Second order; differentiated on the tape only
(control/kernels/implicit_taped.py).

Obstacles (issue 23, item 6): F_obs(y) (physics/contact.py) is part of F(y), its Hessian part of
the Newton Jacobian (implicit_step.assemble_jacobian_contact); second order against the explicit
integrator on an arm pressed onto a circle (docs/dynamics.md, tests/test_implicit_contact.py).
Contact damping is the explicit integrator's only.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_softarm.errors import InputError, SimulationDiverged
from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH, ESTIMATORS, SCHEMES, implicit_kernels
from warp_softarm.dynamics.kernels.rollout_groups import default_lanes, group_joint_array
from warp_softarm.dynamics.explicit import Rollout
from warp_softarm.physics.table import Model

#: Newton iterations per step before the step counts as failed.
MAX_NEWTON = 20
#: The Newton iteration reuses the step's factored Jacobian (a chord iteration) while each update
#: is below this fraction of the previous one, and refactors where it is not.
CHORD_RATE = 0.05
#: A step whose Newton solve fails is redone as two halves, down to h / 2^MAX_HALVINGS.
MAX_HALVINGS = 4
#: Convergence: the iterate's estimated error rho/(1 - rho) |dx| (rho the last contraction) below
#: this times l (float64 / float32) ...
NEWTON_TOL = {"float64": 1e-10, "float32": 1e-4}
#: ... then the position projection (implicit_step.project_step_positions) puts max |d_k|^2/l^2 - 1
#: below the precision's constraint_tol, or the round-off floor of positions of size 1 on links of
#: l = 1/N, ROUNDOFF eps N, where that is larger (measured floor 1.8e-13 at N = 800, 3.4e-13 at
#: N = 1600 in float64).
ROUNDOFF = 4.0
#: Adaptive steps: the recommended rtol (``softarm simulate --rtol`` alone), measured on issue 23's
#: N = 200 cases (benchmarks/bench_implicit_adaptive.md; paper profiles, T = 2, dt = 1e-3, where the
#: fixed step stops at t = 1.125, 0.363, 0.111): 0.6 sin(2 pi t/1.5)(1 - s^2), 0.9 sin(pi t) and
#: Test 2 run over T = 2 with the tip within 4.0e-3, 3.5e-3, 1.2e-3 of the explicit integrator
#: (whose own time error is ~1e-5), 2920 / 7227 / 2327 steps (50 / 293 / 14 rejected, the smallest
#: 1.25e-4 / 3.1e-5 / 3.1e-5, the explicit's 4.2e-6) at 0.22 / 0.97 / 0.46 of the explicit's CPU
#: time (as first measured; with the later band kernels and Newton stopping rule 0.12 / 0.35 on the
#: first two, bench_implicit_speed.md). 1e-4 costs about the same for up to 6.7e-3; 1e-6 gives 1.2e-3 /
#: 8.2e-4 / 4.1e-4 for 1.0-1.5x the CPU time (every rtol from 1e-3 to 1e-6 ran all three). At N = 400
#: 1e-5 runs them too: within 3.2e-3 / 2.7e-3 / 1.1e-3 at 0.05 / 0.19 of the explicit's CPU time on the
#: first two. The randomized suite (benchmarks/bench_implicit_robustness.md, 208 runs, N = 50-400, four
#: control families, T = 0.3): no failure where the fixed step stops on 112; 205 within 5e-3 of the
#: explicit, 3 abrupt whips at 6.0e-3-4.0e-2 that shrink with rtol.
DEFAULT_RTOL = 1e-5
#: ... and the floor: the controlled step H >= h / 2^(MAX_LEVEL - 1) (h = dt / substeps), its halves
#: h / 2^MAX_LEVEL (9.8e-7 and 4.9e-7 at h = 1e-3).
MAX_LEVEL = 11


def default_estimator(scheme: str) -> str:
    """The adaptive steps' error estimate of a scheme (implicit_step.ESTIMATORS): "doubling" for the
    midpoint rule (its adaptive adjoints replay the halves step doubling keeps), "local" (one solve
    per step) for the energy-consistent step, which has no adjoint."""
    return "local" if scheme == "energy" else "doubling"


def constraint_tolerance(types, nodes: int, floor: float | None = None) -> float:
    """Tolerance of the implicit step's constraint residual: max(floor, ROUNDOFF eps N)."""
    base = types.constraint_tol if floor is None else floor
    return max(base, ROUNDOFF * float(np.finfo(types.np_dtype).eps) * nodes)


class ImplicitRollout:
    """A batched implicit rollout on the device (the engine behind ``simulate(integrator="implicit")``).

    Same interface as :class:`warp_softarm.dynamics.explicit.Rollout` (``advance``, ``check``,
    ``measure``, ``state``, ``sigma``, ``constraint_error``, ``step``, ``substeps``) plus
    ``newton_iterations`` (per arm, since the start) and ``factorizations``. ``lanes``: arms per
    thread (None: rollout_groups.default_lanes, 4 float64 / 8 float32 arms in vector lanes, fewer
    for a smaller batch; 0: one arm per thread); the lanes never mix, so it changes the speed only.
    ``rtol``: adaptive steps (module docstring; None: the fixed step), down to the floor
    h / 2^(max_level - 1); ``step_counts()`` then gives each arm's accepted and rejected steps and
    its smallest and largest step, and with ``schedule_capacity`` > 0 ``schedules()`` each arm's
    accepted step sequence (the differentiated map's, control/adjoint_implicit.py). ``obstacle``: the Obstacle struct (physics/contact.obstacle_struct;
    None: none): its force F_obs(y) is in the step's midpoint force and its Hessian in the Newton
    Jacobian; contact damping (damping > 0) is the explicit integrator's only (an InputError).
    """

    def __init__(self, model: Model, control, q0: np.ndarray, *, targets: np.ndarray, dt: float, substeps: int,
                 max_newton: int = MAX_NEWTON, chord_rate: float = CHORD_RATE,
                 max_halvings: int = MAX_HALVINGS, lanes: int | None = None, rtol: float | None = None,
                 max_level: int = MAX_LEVEL, obstacle=None, schedule_capacity: int = 0, scheme: str = "midpoint",
                 estimator: str | None = None):
        if obstacle is not None and float(obstacle.damping) > 0.0:
            # F_cd(q, v) would need its velocity and position derivatives in the Jacobian
            raise InputError("obstacle_friction", float(obstacle.damping),
                             "contact damping is in the explicit integrator only (the implicit step takes an "
                             "obstacle without it: obstacle_friction = 0)")
        # the explicit rollout owns the state, the control, the observables (the obstacle energy) and their rows
        self._base = Rollout(model, control, q0, targets=targets, dt=dt, substeps=substeps, lanes=0,
                             obstacle=obstacle)
        self.obstacle = self._base.obstacle
        self.model, self.types = model, self._base.types
        self.batch, self.dt, self.substeps, self.step = self._base.batch, self._base.dt, self._base.substeps, self._base.step
        self.max_newton, self.chord_rate, self.max_halvings = int(max_newton), float(chord_rate), int(max_halvings)
        self.lanes = default_lanes(model.precision, self.batch) if lanes is None else int(lanes)
        if scheme not in SCHEMES:
            raise InputError("scheme", scheme, f"one of {', '.join(SCHEMES)}")
        self.scheme = scheme
        self.estimator = default_estimator(scheme) if estimator is None else estimator
        if self.estimator not in ESTIMATORS:
            raise InputError("estimator", estimator, f"one of {', '.join(ESTIMATORS)}")
        if self.estimator != "doubling" and schedule_capacity:
            # the adaptive adjoints replay each accepted step as the two halves step doubling keeps
            raise InputError("estimator", self.estimator, "recorded step sequences (the adaptive adjoints) need "
                             "estimator = 'doubling'")
        self.kernels = implicit_kernels(model.precision, self.lanes, scheme, self.estimator)
        T, dev, B, n = self.types, model.device, self.batch, model.nodes
        # one row per thread: an arm's (vec2 / real) or a group's (x and y lanes / real lanes)
        self.threads = threads = B if self.lanes == 0 else -(-B // self.lanes)
        real = T.real if self.lanes == 0 else self.kernels.real_lanes

        def rows(dtype, width=n + 1):
            return wp.zeros((threads, width), dtype=dtype, device=dev)

        def vec_rows():
            if self.lanes == 0:
                return rows(T.vec2)
            r = self.kernels.LaneRows()
            r.x, r.y = rows(real), rows(real)
            return r

        self.lam = rows(real)
        self.q_old, self.v_old, self.y, self.vh = vec_rows(), vec_rows(), vec_rows(), vec_rows()
        self.band = wp.zeros((threads, 3 * n, BAND_WIDTH), dtype=real, device=dev)
        self.rhs = rows(real, 3 * n)
        if self.lanes != 0:
            # the group's state, sigma and targets; a second band for arms that keep their factors
            self.q, self.qd, self.force, self.fric = vec_rows(), vec_rows(), vec_rows(), vec_rows()
            self.target, self.sigma_lanes, self.cp, self.dp = rows(real), rows(real), rows(real), rows(real)
            self.work = wp.zeros((threads, 3 * n, BAND_WIDTH), dtype=real, device=dev)
            self.joint = group_joint_array(model, B, self.lanes)
        self.newton = wp.zeros(B, dtype=int, device=dev)
        self.factors = wp.zeros(B, dtype=int, device=dev)
        self.halved = wp.zeros(B, dtype=int, device=dev)
        #: adaptive steps (rtol not None): the start and whole-step rows of step doubling, per arm the level,
        #: accepted and rejected steps, the smallest and largest accepted step, where and why it stopped
        self.rtol, self.max_level = (None if rtol is None else float(rtol)), int(max_level)
        if self.rtol is not None:
            self.s_q, self.s_v, self.s_vh, self.b_q, self.b_v = (vec_rows() for _ in range(5))
            self.s_lam = rows(real)
            self.level = wp.zeros(B, dtype=int, device=dev)
            self.accepted = wp.zeros(B, dtype=int, device=dev)
            self.rejected = wp.zeros(B, dtype=int, device=dev)
            self.hmin = wp.zeros(B, dtype=T.real, device=dev)
            self.hmax = wp.zeros(B, dtype=T.real, device=dev)
            self.fail_time = wp.zeros(B, dtype=T.real, device=dev)
            self.reason = wp.zeros(B, dtype=int, device=dev)
            #: the levels of each arm's first schedule_capacity accepted steps, in order (``schedules()``)
            self.schedule = wp.zeros((B, max(0, int(schedule_capacity))), dtype=int, device=dev)
        self.steps_done = 0
        self.time = 0.0

    @property
    def state(self):
        return self._base.state

    @property
    def sigma(self):
        return self._base.sigma

    @property
    def constraint_error(self):
        return self._base.constraint_error

    def advance(self, intervals: int = 1) -> None:
        """Advance every arm by ``intervals`` output intervals (one launch)."""
        T, m, b = self.types, self.model, self._base
        steps = int(intervals) * self.substeps
        common = [T.real(self.time), T.real(self.step), steps, self.steps_done,
                  T.real(constraint_tolerance(T, m.nodes)), T.real(NEWTON_TOL[T.name]), self.max_newton,
                  T.real(self.chord_rate), self.max_halvings]
        counts = [b.status, b.constraint_error, self.newton, self.factors, self.halved]
        if self.rtol is not None:
            # both estimators' floor is the controlled step H = h / 2^(max_level - 1) (step doubling's halves
            # go one level deeper)
            common[-1] = self.max_level if self.estimator == "doubling" else self.max_level - 1
            common.append(T.real(self.rtol))
            saved = [self.s_q, self.s_v, self.s_vh, self.s_lam, self.b_q, self.b_v, self.level]
            counts = [b.status, b.constraint_error, self.newton, self.factors, self.accepted, self.rejected,
                      self.hmin, self.hmax, self.fail_time, self.reason, self.schedule]
            if self.lanes == 0:
                wp.launch(self.kernels.advance_arms_adaptive, dim=self.batch,
                          inputs=[m.joint, T.real(m.link_length), m.nodes, b.u_values, b.u_times, *common,
                                  b.state.q, b.state.qd, self.lam, b.target,
                                  self.q_old, self.v_old, self.y, self.vh, b.force, b.fric, self.band, self.rhs,
                                  b.cp, b.dp, *saved, self.obstacle],
                          outputs=[b.sigma, *counts], device=m.device)
            else:
                wp.launch(self.kernels.advance_groups_adaptive, dim=self.threads,
                          inputs=[self.joint, T.real(m.link_length), m.nodes, self.batch, b.u_values, b.u_times,
                                  *common, b.state.q, b.state.qd, b.target, b.sigma,
                                  self.q, self.qd, self.lam, self.target, self.q_old, self.v_old, self.y, self.vh,
                                  self.force, self.fric, self.band, self.work, self.rhs, self.cp, self.dp,
                                  self.sigma_lanes, *saved, self.obstacle],
                          outputs=counts, device=m.device)
        elif self.lanes == 0:
            wp.launch(self.kernels.advance_arms_implicit, dim=self.batch,
                      inputs=[m.joint, T.real(m.link_length), m.nodes, b.u_values, b.u_times, *common,
                              b.state.q, b.state.qd, self.lam, b.target,
                              self.q_old, self.v_old, self.y, self.vh, b.force, b.fric, self.band, self.rhs, b.cp, b.dp,
                              self.obstacle],
                      outputs=[b.sigma, *counts], device=m.device)
        else:
            wp.launch(self.kernels.advance_groups_implicit, dim=self.threads,
                      inputs=[self.joint, T.real(m.link_length), m.nodes, self.batch, b.u_values, b.u_times, *common,
                              b.state.q, b.state.qd, b.target, b.sigma,
                              self.q, self.qd, self.lam, self.target, self.q_old, self.v_old, self.y, self.vh,
                              self.force, self.fric, self.band, self.work, self.rhs, self.cp, self.dp,
                              self.sigma_lanes, self.obstacle],
                      outputs=counts, device=m.device)
        self.steps_done += steps
        self.time = self.steps_done * self.step
        b.time = self.time

    def check(self) -> None:
        """Raise SimulationDiverged if the Newton solve of a step failed for any arm."""
        status = self._base.status.numpy()
        bad = np.flatnonzero(status)
        if bad.size and self.rtol is not None:
            arm = int(bad[0])
            t_fail = float(self.fail_time.numpy()[arm])
            err = float(self._base.constraint_error.numpy()[arm])
            floor = self.step / 2 ** (self.max_level - 1)
            why = (f"its Newton solve did not converge in {self.max_newton} iterations (last residual/update {err:.3g})"
                   if int(self.reason.numpy()[arm]) == 1 else
                   f"its error estimate is {err:.3g} times the tolerance rtol = {self.rtol:.3g}")
            raise SimulationDiverged(
                f"arm {arm}: the adaptive implicit step from t = {t_fail:.6g} would fall below the floor "
                f"h = {floor:.3g} (dt/substeps / 2^{self.max_level - 1}): {why}; a larger rtol or the explicit "
                f"integrator may run it")
        if bad.size:
            arm = int(bad[0])
            t_fail = (float(status[arm]) - 1.0) * self.step
            err = float(self._base.constraint_error.numpy()[arm])
            raise SimulationDiverged(
                f"arm {arm}: the implicit step h = {self.step:.3g} from t = {t_fail:.6g} did not converge in "
                f"{self.max_newton} Newton iterations even halved {self.max_halvings} times (to h = "
                f"{self.step / 2**self.max_halvings:.3g}; last residual/update {err:.3g}): the step is too large "
                f"for the Newton solve; use adaptive steps (simulate(rtol=...), --rtol: they ran every case of the "
                f"robustness suite where this fixed step stops), a smaller dt or more substeps (--substeps)")

    def measure(self) -> dict[str, np.ndarray]:
        """Observables of the current state (see Rollout.measure)."""
        return self._base.measure()

    @property
    def newton_iterations(self) -> np.ndarray:
        return self.newton.numpy().astype(np.int64)

    @property
    def factorizations(self) -> np.ndarray:
        return self.factors.numpy().astype(np.int64)

    @property
    def halved_steps(self) -> np.ndarray:
        """Per arm, the steps redone as two halves since the start (Newton failed at their size)."""
        return self.halved.numpy().astype(np.int64)

    def schedules(self) -> list[np.ndarray] | None:
        """Adaptive steps recorded (``schedule_capacity`` > 0): per arm the levels of its accepted steps
        since the start, in order (step H = step / 2^level, integrated as two halves of H/2); None where
        an arm took more steps than the capacity (or at a fixed step)."""
        if self.rtol is None:
            return None
        counts, levels = self.accepted.numpy(), self.schedule.numpy()
        if counts.max(initial=0) > levels.shape[1]:
            return None
        return [levels[b, :counts[b]].astype(np.int64) for b in range(self.batch)]

    def step_counts(self) -> dict[str, np.ndarray] | None:
        """Adaptive steps (rtol set): per arm the accepted and rejected steps and the smallest and
        largest accepted step H since the start (each H integrated as two halves); None at a fixed step."""
        if self.rtol is None:
            return None
        return {"accepted_steps": self.accepted.numpy().astype(np.int64),
                "rejected_steps": self.rejected.numpy().astype(np.int64),
                "min_step": np.asarray(self.hmin.numpy(), dtype=np.float64),
                "max_step": np.asarray(self.hmax.numpy(), dtype=np.float64)}
