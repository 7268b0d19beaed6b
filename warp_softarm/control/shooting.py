"""Direct multiple shooting of the dynamic functional (Bock and Plitt, 1984): the transcription.

[0, T] is cut into M shooting intervals, each ``r`` intervals of the control grid (default r = 1:
the control grid's intervals). Interval m starts from its own state s_m = (phi, omega), the link
angles and rates of control/reduced.py (exactly inextensible for every value); s_0 is the given
initial state, s_1..s_{M-1} are decision variables beside the control samples u. The gaps

    d_m = R(x_m(t_{m+1}; s_m, u)) - s_{m+1},    m = 0..M-2     (R: reduced coordinates, angles wrapped)

are equality constraints. J is the single-shooting functional split over the intervals:

    J = sum_m L_m(s_m, u) + a_u J_u(u) + a_v J_v(x_{M-1}(T)),   L_m = a_q sum_f c_f |q(1, t_f) - q*|^2

over the interval's output frames (trapezoid; a boundary frame's weight is split between the
two intervals, so the sum is the single-shooting quadrature exactly). When the gaps are closed,
J equals DynamicObjective's J of the same u (tested).

Every interval of every instance is one member of one batched rollout: the vector-lane forward
(dynamics/explicit.Rollout) with the control rollouts' internal step and a fixed number of
Newton iterations (no early exit: the interval map is smooth in (s_m, u) at round-off). Members
are ordered with the instance fastest, so a per-instance parameter table (arm % B) serves them.

Derivatives (``linearize``): the interval maps' first derivatives, the end state's and the tip's
at every frame, with respect to s_m and the interval's control samples, as forward tangents
computed by one-sided differences of the same batched rollout (one extra member per column). They
build the Gauss-Newton model of control/gauss_newton.py; the gradient the solver's stationarity is
measured with at the end is the exact adjoint of the single-shooting objective (control/adjoint.py)
at the returned control.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from warp_softarm.errors import InputError, SimulationDiverged
from warp_softarm.control.adjoint import DynamicObjective
from warp_softarm.control.reduced import full_state, reduced_state, state_difference, state_vector
from warp_softarm.dynamics.explicit import Rollout
from warp_softarm.dynamics.state import TabulatedControl
from warp_softarm.physics.table import build_model, joint_table

#: One-sided difference step of the interval tangents, relative to max(1, |x|): the interval map
#: is smooth (fixed Newton iterations), so the tangents carry ~1e-7 relative truncation error and
#: ~1e-9 round-off in float64, far below what the Gauss-Newton model needs.
TANGENT_STEP = 1e-7


@dataclasses.dataclass
class IntervalValues:
    """One evaluation of every interval of every instance (``calc``).

    Attributes:
        tips: (B, M, K+1, 2) tip positions at the interval's frames.
        end: (B, M, 2N) reduced end states R(x_m(t_{m+1})).
        end_velocity: (B, N+1, 2) the last interval's end velocities (J_v).
        tracking: (B, M) L_m (a_q included).
        kinetic: (B,) J_v(x_{M-1}(T)).
        gaps: (B, M-1, 2N) d_m.
    """

    tips: np.ndarray
    end: np.ndarray
    end_velocity: np.ndarray
    tracking: np.ndarray
    kinetic: np.ndarray
    gaps: np.ndarray


class ShootingProblem:
    """The multiple-shooting transcription of a DynamicObjective's problem.

    Args:
        objective: the single-shooting problem (params, targets, horizon, control grid, weights,
            internal step, initial state, precision). Its explicit integrator is used; obstacles
            and the grasp term are not transcribed yet (InputError).
        intervals: M, the number of shooting intervals; must divide the control grid's interval
            count (default: one shooting interval per control interval).
    """

    def __init__(self, objective: DynamicObjective, intervals: int | None = None):
        obj = objective
        if obj.integrator != "explicit":
            raise InputError("integrator", obj.integrator, "multiple shooting runs the explicit integrator")
        if obj.obstacle.active != 0 or obj.grasp.active != 0:
            raise InputError("transcription", "multiple", "obstacles and the grasp term are single shooting only")
        n_control = obj.control_times.size - 1
        if intervals is None:
            intervals = n_control
        if isinstance(intervals, bool) or not isinstance(intervals, (int, np.integer)) or intervals < 1:
            raise InputError("intervals", intervals, "must be a positive integer")
        if n_control % int(intervals):
            raise InputError("intervals", intervals, f"must divide the control grid's {n_control} intervals")
        self.objective = obj
        self.M = int(intervals)
        self.r = n_control // self.M  # control intervals per shooting interval
        self.B, self.N = obj.batch, obj.nodes
        self.n = 2 * self.N  # state size
        self.K = obj.n_intervals // self.M  # output intervals (frames - 1) per shooting interval
        self.length = self.K * obj.dt
        self.link_length = 1.0 / self.N
        self.local_times = obj.control_times[:self.r + 1] - obj.control_times[0]
        #: joints that carry a control in some instance (the tangents' control columns)
        self.joints = np.flatnonzero(obj.control_mask.any(axis=0))
        self.columns = self.n + (self.r + 1) * self.joints.size
        self.frame_weights = np.full(self.K + 1, obj.dt)
        self.frame_weights[[0, -1]] = 0.5 * obj.dt
        q0, v0 = obj.q0, obj.v0
        self.s0 = state_vector(*reduced_state(q0, v0))  # (B, 2N)
        self.masses = np.stack([joint_table(obj.params[b % len(obj.params)])["mass"] for b in range(self.B)])
        self._models = {}
        self.stats = {"rollouts": 0, "members": 0}

    # ------------------------------------------------------------------ layout
    def sample_index(self, m: int) -> np.ndarray:
        """The control samples of interval m."""
        return np.arange(m * self.r, (m + 1) * self.r + 1)

    def _model(self, members: int):
        if members not in self._models:
            plist = self.objective.params
            self._models[members] = build_model(plist, precision=self.objective.precision,
                                                device=self.objective.device)
        return self._models[members]

    def interval_states(self, u, *, allow_divergence: bool = False) -> np.ndarray:
        """(B, M, 2N) the states at the interval starts along the single-shooting rollout of u
        (closed gaps: the solver's start)."""
        obj = self.objective
        u = obj.check_control(u)
        ro = Rollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt, substeps=obj.substeps,
                     max_newton=obj.newton_iterations)
        import warp as wp

        wp.copy(ro.state.qd, obj._wp(obj.v0, obj.types.vec2))
        S = np.zeros((self.B, self.M, self.n))
        for m in range(self.M):
            S[:, m] = state_vector(*reduced_state(ro.state.q.numpy(), ro.state.qd.numpy()))
            ro.advance(self.K, tol=0.0)
        if not allow_divergence:
            self._check(ro, "the start control's rollout")
        elif np.any(ro.status.numpy() != 0):
            S[ro.status.numpy() != 0] = np.nan
        return S

    def _check(self, ro, what):
        status = ro.status.numpy()
        if np.any(status != 0):
            b = int(np.flatnonzero(status != 0)[0])
            raise SimulationDiverged(f"{what}: member {b} diverged (link-length residual "
                                     f"{float(ro.constraint_error.numpy()[b]):.3g})")

    # ------------------------------------------------------------------ batched interval rollout
    def _run(self, s, u_local):
        """Members' rollouts: s (P, B, 2N) start states, u_local (P, B, r+1, N+1) their samples.
        Returns tips (P, B, K+1, 2), end (q, v) each (P, B, N+1, 2), status (P, B)."""
        import warp as wp

        obj = self.objective
        P = s.shape[0]
        members = P * self.B
        q, v = full_state(*np.split(s.reshape(members, self.n), 2, axis=-1), self.link_length)
        control = TabulatedControl(self.local_times, u_local.reshape(members, self.r + 1, self.N + 1))
        targets = np.broadcast_to(obj.targets[None], (P, self.B, 2)).reshape(members, 2)
        ro = Rollout(self._model(members), control, q, targets=targets, dt=obj.dt, substeps=obj.substeps,
                     max_newton=obj.newton_iterations)
        wp.copy(ro.state.qd, obj._wp(v, obj.types.vec2))
        tips = np.zeros((members, self.K + 1, 2))
        tips[:, 0] = q[:, -1]
        for f in range(1, self.K + 1):
            ro.advance(1, tol=0.0)
            tips[:, f] = ro.state.q.numpy()[:, -1]
        status = ro.status.numpy().reshape(P, self.B)
        self.stats["rollouts"] += 1
        self.stats["members"] += members
        shape = (P, self.B)
        return (tips.reshape(*shape, self.K + 1, 2), ro.state.q.numpy().reshape(*shape, self.N + 1, 2).astype(np.float64),
                ro.state.qd.numpy().reshape(*shape, self.N + 1, 2).astype(np.float64), status)

    def _local_controls(self, u) -> np.ndarray:
        """(M, B, r+1, N+1) every interval's control samples."""
        idx = np.stack([self.sample_index(m) for m in range(self.M)])  # (M, r+1)
        return np.moveaxis(u[:, idx], 1, 0)

    def _starts(self, S) -> np.ndarray:
        """(M, B, 2N) interval start states: s_0 given, s_1.. from S (B, M, 2N) (S[:, 0] ignored)."""
        starts = np.moveaxis(S, 1, 0).copy()
        starts[0] = self.s0
        return starts

    def _values(self, tips, end_q, end_v) -> IntervalValues:
        """IntervalValues of the base members' outputs, each (M, B, ...)."""
        obj = self.objective
        a = obj.weights
        err = tips - obj.targets[None, :, None, :]
        tracking = a.distance * np.einsum("f,mbf->bm", self.frame_weights, np.sum(err * err, axis=-1))
        end = np.moveaxis(state_vector(*reduced_state(end_q, end_v)), 0, 1)  # (B, M, 2N)
        vT = end_v[-1]
        kinetic = 0.5 * np.sum(self.masses[:, 1:] * np.sum(vT[:, 1:] ** 2, axis=-1), axis=-1)
        return IntervalValues(tips=np.moveaxis(tips, 0, 1), end=end, end_velocity=vT, tracking=tracking,
                              kinetic=kinetic, gaps=None)

    def calc(self, S, u, *, allow_divergence: bool = False) -> IntervalValues:
        """Every interval's values at interval states S (B, M, 2N) and controls u (B, Mc, N+1)."""
        u = self.objective.check_control(u)
        tips, end_q, end_v, status = self._run(self._starts(S), self._local_controls(u))
        if np.any(status != 0) and not allow_divergence:
            raise SimulationDiverged("a shooting interval diverged")
        vals = self._values(tips, end_q, end_v)
        vals.gaps = state_difference(vals.end[:, :-1], S[:, 1:])
        vals.diverged = np.any(status != 0, axis=0)
        return vals

    def total(self, vals: IntervalValues, u) -> np.ndarray:
        """(B,) J of the transcription: sum_m L_m + a_u J_u + a_v J_v."""
        a = self.objective.weights
        _, int_ju, _ = self.objective.control_energy(u)
        J = vals.tracking.sum(axis=1) + a.control * int_ju + a.kinetic * vals.kinetic
        return np.where(getattr(vals, "diverged", np.zeros(self.B, bool)), np.inf, J)

    # ------------------------------------------------------------------ first derivatives
    def linearize(self, S, u):
        """Values and forward tangents of every interval at (S, u).

        Returns (vals, tangents): tangents is a dict of
            "tips": (B, M, K+1, 2, C) d tip_f / d z_m,
            "end": (B, M, 2N, C) d R(x_m(t_{m+1})) / d z_m,
            "end_velocity": (B, N+1, 2, C) the last interval's d qdot(T) / d z_{M-1},
        with z_m = (s_m, u[samples of m, joints]) and C = 2N + (r+1) * len(joints) columns
        (s_0's columns are computed and unused)."""
        obj = self.objective
        u = obj.check_control(u)
        C, n = self.columns, self.n
        starts = self._starts(S)  # (M, B, 2N)
        ul = self._local_controls(u)  # (M, B, r+1, N+1)
        h = np.zeros((self.M, self.B, C))
        s_all = np.repeat(starts[:, None], C + 1, axis=1)  # (M, C+1, B, 2N)
        u_all = np.repeat(ul[:, None], C + 1, axis=1)  # (M, C+1, B, r+1, N+1)
        for j in range(n):
            hj = TANGENT_STEP * np.maximum(1.0, np.abs(starts[..., j]))
            s_all[:, j + 1, :, j] += hj
            h[:, :, j] = hj
        nj = self.joints.size
        for a in range(self.r + 1):
            for jj, k in enumerate(self.joints):
                col = n + a * nj + jj
                x = ul[:, :, a, k]
                # toward the inside of the box: the clip of |u| <= 1 stays inactive for the difference
                hj = np.where(x > 0, -TANGENT_STEP, TANGENT_STEP) * np.maximum(1.0, np.abs(x))
                u_all[:, col + 1, :, a, k] += hj
                h[:, :, col] = hj
        P = self.M * (C + 1)
        tips, end_q, end_v, status = self._run(s_all.reshape(P, self.B, n),
                                               u_all.reshape(P, self.B, self.r + 1, self.N + 1))
        if np.any(status != 0):
            raise SimulationDiverged("a shooting interval's tangent rollout diverged")
        shape = (self.M, C + 1, self.B)
        tips = tips.reshape(*shape, self.K + 1, 2)
        end_q = end_q.reshape(*shape, self.N + 1, 2)
        end_v = end_v.reshape(*shape, self.N + 1, 2)
        vals = self._values(tips[:, 0], end_q[:, 0], end_v[:, 0])
        vals.gaps = state_difference(vals.end[:, :-1], S[:, 1:])
        vals.diverged = np.zeros(self.B, dtype=bool)
        end_all = state_vector(*reduced_state(end_q, end_v))  # (M, C+1, B, 2N)
        hb = np.moveaxis(h, 2, 1)  # (M, C, B)
        d_end = state_difference(end_all[:, 1:], end_all[:, :1]) / hb[..., None]  # (M, C, B, 2N)
        d_tips = (tips[:, 1:] - tips[:, :1]) / hb[..., None, None]  # (M, C, B, K+1, 2)
        d_v = (end_v[-1, 1:] - end_v[-1, :1]) / hb[-1][..., None, None]  # (C, B, N+1, 2)
        tangents = {"tips": np.moveaxis(d_tips, (0, 1, 2), (1, 4, 0)),
                    "end": np.moveaxis(d_end, (0, 1, 2), (1, 3, 0)),
                    "end_velocity": np.moveaxis(d_v, (0, 1), (3, 0))}
        return vals, tangents
