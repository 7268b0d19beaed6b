"""The dynamic functional of paper eq. (dynamicfunc) and its gradient from ``wp.Tape``.

    J(u) = a_q int_0^T |q(1,t) - q*|^2 dt + a_u int_0^T int_{[0,1]\\I} u^2 ds dt + a_v J_v(T),
    J_v(T) = 1/2 int rho |q_t(s,T)|^2 ds,    defaults a_q = 1/(2 tau), a_u = 1/2, a_v = 1.

Quadrature: the simulation's own (Trajectory.integrals): trapezoid in t over the output frames
t_f = f dt, trapezoid in s with ``ArmParams.control_weights`` (zero on I, so u is not charged
where mu = 0), kinetic energy 1/2 sum m_k |v_k|^2 (m_k = rho_k w_k, physics/table.py).

Controls: u(s_k, t) on a control time grid t_m = m * control_dt (m = 0..M-1, M = T/control_dt + 1,
control_dt a multiple of dt, default dt), linear in t between samples (TabulatedControl). Shape
(B, M, N+1). Entries on I (mu = 0) and at the tip joint have no effect; they are held at 0
(``control_mask``).

Gradient: the discrete adjoint of the RATTLE rollout. The forward pass is the fused plain
rollout (dynamics/kernels/rollout.py, run with a fixed number of Newton iterations so that J is a smooth
function of u at round-off) that stores checkpoints (q, v) every ``segment_intervals`` output
intervals. The backward pass replays segments in reverse order under a ``wp.Tape`` with one
state per internal step (control/kernels/taped_step.py; the same physics ``@wp.func``'s), seeds the
segment's final-state adjoint with the one from the later segment, runs ``tape.backward`` and
hands the adjoint of the segment's first state on. The control part of J is a closed-form
quadratic of u, differentiated on the host. Memory: one segment's states plus the checkpoints
(``memory_bytes``).

The code: the problem's definitions in control/functional.py (Weights, Parts, the control grid and
step), the tape path in control/adjoint_tape.py, the fused paths in control/adjoint_fused.py, the
implicit integrator's in control/adjoint_implicit.py; this module sets the problem up (targets,
control grid, masks, memory budgets) and runs the plain forward.

That is ``adjoint="tape"``, the reference the gradient tests check against central differences.
The default ``adjoint="lanes"`` and ``adjoint="fused"`` compute the same discrete adjoint of the
same replay in one kernel launch per checkpoint segment (control/kernels/fused_adjoint.py:
recompute + hand-written reverse sweep; "lanes": K arms per thread in vector lanes, the group
sizes of the vector-lane forward, 8 float32 / 4 float64; "fused": one arm per thread; both equal
to the tape's to round-off, tested), with segments sized by FUSED_SEGMENT_BUDGET_BYTES. Their
checkpoints come from a one-launch forward replay of the same step (``replay_forward``), and
their line-search value ``forward(u)`` is that replay's J, so the value differentiated and the
value the line searches see are the same arithmetic. docs/control.md has the costs.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import warp as wp

from warp_softarm.errors import InputError
from warp_softarm.dynamics.integrator import MAX_NEWTON, Rollout  # noqa: F401  (MAX_NEWTON documents the plain default)
from warp_softarm.control.kernels.fused_adjoint import adjoint_kernels
from warp_softarm.dynamics.kernels.rollout_groups import default_lanes
from warp_softarm.dynamics.kernels.rollout import DIVERGENCE_CONSTRAINT
from warp_softarm.dynamics.kernels.rollout import rollout as rollout_kernels
from warp_softarm.control.kernels.taped_step import taped_step
from warp_softarm.physics.contact import obstacle_struct
from warp_softarm.physics.table import build_model, choose_substeps
from warp_softarm.model.params import ArmParams
from warp_softarm.model.precision import as_precision, types_of
from warp_softarm.model.presets import PAPER_TARGET
from warp_softarm.dynamics.state import TabulatedControl, initial_positions
from warp_softarm.control.adjoint_fused import FusedAdjoint, _device_bytes
from warp_softarm.control.adjoint_implicit import ImplicitPaths
from warp_softarm.control.adjoint_tape import TapedAdjoint
from warp_softarm.control.functional import (CONTROL_DT, CONTROL_STEP_SAFETY, Parts, Weights,  # noqa: F401
                                             _segment_weights, control_substeps, default_control_dt)

#: Newton iterations of the position projection in the control rollouts: from the drift's O(h^2)
#: residual three reach round-off at the paper's step; two more keep the violent trial controls of
#: a line search on the manifold. The plain forward (checkpoints, curves) runs them all; the
#: adjoints' replays (lanes, fused, the tape's segments) stop per arm once the residual is at the
#: forward's tolerance (Types.constraint_tol, round-off: J moves by round-off where the count
#: changes), which took the lanes replay from 1.26x to 1.07x the vector-lane forward (B = 64,
#: N = 50, float64; 2-3 iterations instead of 5).
NEWTON_ITERATIONS = 5

#: The implementations of the same discrete adjoint: "lanes" (the default: control/kernels/fused_adjoint.py
#: with K arms per thread in vector lanes, one launch per checkpoint segment), "fused" (the same
#: kernels, one arm per thread) and "tape" (the wp.Tape replay of control/kernels/taped_step.py,
#: ~10 launches per internal step). tests/test_control.py and tests/test_adjoint_lanes.py check
#: that they agree to round-off and that the tape matches central differences.
ADJOINTS = ("lanes", "fused", "tape")

#: Default memory budget of the fused adjoints' per-step storage (q, v, targets, lambda, mu of every step
#: of a segment): segments are as long as this allows, so a problem that fits is one segment and
#: its gradient needs no separate checkpoint forward (B = 1, N = 50, T = 2: 26,000 steps, 64 MB).
FUSED_SEGMENT_BUDGET_BYTES = 256 * 2**20


def _objects(spec, field: str):
    """None, or one or a list of statics objects (Circle, Rectangle, Polygon or their spec dicts)."""
    from warp_softarm.statics.grasp import object_from_spec

    if spec is None:
        return None
    if isinstance(spec, (list, tuple)):
        return [object_from_spec(o, field) for o in spec]
    return object_from_spec(spec, field)


def _grasp_quadratures(plist, grasp_weight, batch: int) -> list:
    """The grasp functional's points per row (statics/grasp.contact_quadrature: W_in and W_out = mu0)."""
    from warp_softarm.statics.grasp import GraspWeight, contact_quadrature

    weights = grasp_weight if isinstance(grasp_weight, (list, tuple)) else [grasp_weight]
    weights = [GraspWeight.from_spec(w) for w in weights]
    if len(weights) not in (1, batch):
        raise InputError("grasp_weight", len(weights), f"expected one grasp weight or B = {batch}")
    return [contact_quadrature(plist[i % len(plist)], weights[i % len(weights)])
            for i in range(max(len(plist), len(weights)))]


class DynamicObjective(TapedAdjoint, FusedAdjoint, ImplicitPaths):
    """J(u) and dJ/du for a batch of B instances (see the module docstring).

    Args:
        params: ArmParams or a list of 1 or B (same N).
        targets: (2,) or (B, 2) (default the paper's q*).
        T, dt: horizon and output interval (T a multiple of dt).
        tau: target penalty; sets a_q = 1/(2 tau) unless ``weights`` is given.
        control_dt: spacing of the control time grid (a multiple of dt; default
            :func:`default_control_dt`, 50 ms where dt divides it).
        batch: B (default: the largest leading dimension of params and targets).
        substeps: internal steps per output interval (default :func:`control_substeps`: half the
            explicit stability limit).
        segment_intervals: output intervals per checkpoint segment (default: tape ~sqrt of the
            count; fused as long as FUSED_SEGMENT_BUDGET_BYTES allows, in balanced segments).
        newton_iterations: fixed Newton iterations of the position projection.
        adjoint: "lanes" (hand-written adjoint kernel on vector lanes, default), "fused" (the same,
            one arm per thread; the default with ``rtol``) or "tape" (wp.Tape replay, the reference);
            "lanes" with ``rtol`` is an InputError.
        rtol: the implicit integrator's adaptive steps (dynamics/implicit.py; None: the fixed step
            dt / substeps). Each value and gradient runs the adaptive rollout of its u, records each
            arm's accepted step sequence and differentiates the fixed-schedule map of that sequence
            (the step sizes constants; control/adjoint_implicit.py); ``hold_schedules`` keeps one
            sequence for later calls (central differences, a line search on one map).
        scheme: the implicit step's scheme (dynamics/implicit.py SCHEMES; None: "midpoint"); "energy"
            is differentiated on the tape only (the default adjoint then; "fused" and "lanes" are an
            InputError).
        initial_state: (q, v), each (B, N+1, 2) or (N+1, 2), the state at t = 0 (default: rest at
            the straight shape). Every path (forward, lanes, fused, tape) starts from it; a
            receding-horizon plan starts from the plant's measured state (control/mpc.py).
        obstacle: one or B statics objects (Circle, Rectangle, Polygon) as obstacles in the
            dynamics (physics/contact.py: the inside term dist^2 chi / (2 obstacle_tau), default
            tau the paper's 1e-4) on every path, the adjoints included, with the optional contact
            damping ``obstacle_friction`` (as simulate's).
        grasp_object, grasp_weight: dynamic grasping: J gains a_g int_0^T G(q(t)) dt, G the static
            grasp functional's state term 1/(2 tau) int dist^2 (chi_in + mu0 chi_out) ds (statics
            objects and GraspWeight, one or B each; physics/contact.grasp_penalty on the static
            grasp's contact quadrature). Without ``weights`` the default is then a_q = 0, a_g = 1
            (the grasp functional in time + control cost + final kinetic energy). The object is
            an obstacle in the dynamics only when also given as ``obstacle``.
    """

    def __init__(self, params: ArmParams | Sequence[ArmParams], targets=None, *, T: float, dt: float,
                 tau: float = 1e-4, control_dt: float | None = None, weights: Weights | None = None,
                 batch: int | None = None, substeps: int | None = None, segment_intervals: int | None = None,
                 newton_iterations: int = NEWTON_ITERATIONS, precision="float64", device: str = "cpu",
                 adjoint: str | None = None, initial_state=None, obstacle=None, obstacle_tau: float | None = None,
                 obstacle_friction: float = 0.0, grasp_object=None, grasp_weight=None, integrator: str = "explicit",
                 rtol: float | None = None, scheme: str | None = None):
        self._arguments = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        from warp_softarm.dynamics.integrator import INTEGRATORS, check_rtol, check_scheme

        if integrator not in INTEGRATORS:
            raise InputError("integrator", integrator, f"expected one of {INTEGRATORS}")
        #: adaptive implicit steps (None: the fixed step): the differentiated map replays each arm's
        #: accepted step sequence (control/adjoint_implicit.py), on the tape
        self.rtol = check_rtol(rtol, integrator)
        #: the implicit step's scheme (None with the explicit integrator); the energy-consistent step is
        #: differentiated on the tape only (control/kernels/implicit_taped.py)
        self.scheme = check_scheme(scheme, integrator)
        if adjoint is None:
            adjoint = "tape" if self.scheme == "energy" else "lanes" if self.rtol is None else "fused"
        if adjoint not in ADJOINTS:
            raise InputError("adjoint", adjoint, f"expected one of {ADJOINTS}")
        if self.scheme == "energy" and adjoint != "tape":
            raise InputError("adjoint", adjoint, "the energy-consistent scheme is differentiated on the tape only "
                                                 "(adjoint = \"tape\", its default)")
        if self.rtol is not None and adjoint == "lanes":
            raise InputError("adjoint", adjoint, "adaptive implicit steps (rtol) are differentiated one arm per "
                                                 "thread (adjoint = \"fused\", the default with rtol) or on the tape "
                                                 "(\"tape\"); the vector lanes take the fixed step")
        if integrator == "implicit" and (obstacle is not None or grasp_object is not None):
            raise InputError("integrator", integrator, "an obstacle or a grasp object is in the explicit integrator only")
        self.integrator = integrator
        self.adjoint = adjoint
        plist = [params] if isinstance(params, ArmParams) else list(params)
        for name, v in (("T", T), ("dt", dt), ("tau", tau)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or v <= 0:
                raise InputError(name, v, "must be a positive number")
        self.n_intervals = int(round(T / dt))
        if self.n_intervals < 1 or abs(self.n_intervals * dt - T) > 1e-9 * T:
            raise InputError("dt", dt, f"T = {T} must be a whole number of output intervals dt")
        control_dt = default_control_dt(T, dt) if control_dt is None else control_dt
        ratio = int(round(control_dt / dt)) if control_dt > 0 else 0
        if ratio < 1 or abs(ratio * dt - control_dt) > 1e-9 * control_dt or self.n_intervals % ratio:
            raise InputError("control_dt", control_dt, f"must be a multiple of dt = {dt} dividing T = {T}")
        tgt = np.asarray(PAPER_TARGET if targets is None else targets, dtype=np.float64)
        tgt = tgt[None] if tgt.ndim == 1 else tgt
        if tgt.ndim != 2 or tgt.shape[1] != 2 or not np.all(np.isfinite(tgt)):
            raise InputError("target", np.asarray(targets).tolist(), "expected [x, y] or a list of [x, y]")
        B = batch or max(len(plist), tgt.shape[0])
        for field, d in (("params", len(plist)), ("target", tgt.shape[0])):
            if d not in (1, B):
                raise InputError(field, d, f"leading (batch) dimension must be 1 or B = {B}")
        self.params, self.batch, self.targets = plist, B, np.broadcast_to(tgt, (B, 2)).copy()
        self.T, self.dt, self.tau = float(T), float(dt), float(tau)
        if weights is None and grasp_object is not None:
            weights = Weights(distance=0.0, grasp=1.0)
        self.weights = weights or Weights.paper(tau)
        self.precision = as_precision(precision)
        self.types = types_of(self.precision)
        self.device = device
        self.nodes = plist[0].nodes
        if integrator == "implicit":
            from warp_softarm.physics.table import estimate_accurate_step

            self.substeps = int(substeps or choose_substeps(dt, estimate_accurate_step(plist)))
        else:
            self.substeps = int(substeps or control_substeps(dt, plist))
        self.step = self.dt / self.substeps
        self.newton_iterations = int(newton_iterations)
        #: the replays' Newton (lanes, fused and the tape's segments) stops per arm at the forward's tolerance
        self.newton_tol = self.types.constraint_tol
        self.control_dt = ratio * self.dt
        self.control_times = np.arange(self.n_intervals // ratio + 1) * self.control_dt
        self.frame_times = np.arange(self.n_intervals + 1) * self.dt
        if integrator == "implicit" and (adjoint == "tape" or not segment_intervals):
            # the tape holds the whole horizon; the fused implicit adjoints as much as the budget allows:
            # q, v, targets, Lambda, mu (7 reals per joint and step, as the explicit's)
            lanes = 1 if adjoint in ("fused", "tape") else default_lanes(self.precision, B)
            real = (self.nodes + 1) * self.types.np_dtype().itemsize * -(-B // lanes) * lanes
            longest = max(1, FUSED_SEGMENT_BUDGET_BYTES // (self.substeps * 7 * real))
            n_seg = 1 if adjoint == "tape" else -(-self.n_intervals // longest)
            self.segment_intervals = -(-self.n_intervals // n_seg)
        elif segment_intervals:
            self.segment_intervals = int(segment_intervals)
        elif adjoint == "tape":
            self.segment_intervals = max(1, round(math.sqrt(self.n_intervals)))
        else:
            # per-step storage of every thread's arms (the last group's padding lanes included):
            # q, v, targets (5 reals per joint and state), lambda, mu (2 per step); a checkpoint
            # is q, v (4 per joint)
            lanes = 1 if adjoint == "fused" else default_lanes(self.precision, B)
            real = (self.nodes + 1) * self.types.np_dtype().itemsize * -(-B // lanes) * lanes
            per_interval = self.substeps * 7 * real
            longest = max(1, FUSED_SEGMENT_BUDGET_BYTES // per_interval)
            if longest < self.n_intervals:
                # several segments cost the same two replays whatever their length: take the length
                # that holds the least (segment storage + checkpoints), within the budget
                longest = min(longest, max(1, round(math.sqrt(self.n_intervals * 4 * real / per_interval))))
            n_seg = -(-self.n_intervals // longest)
            self.segment_intervals = -(-self.n_intervals // n_seg)
        n1 = self.nodes + 1
        # per-instance joint data (B, N+1)
        rows = [plist[i % len(plist)] for i in range(B)]
        self.u_weight = np.stack([p.control_weights for p in rows])
        self.u_bound = np.array([1.0 if p.curvature_bound else np.inf for p in rows])
        mask = np.stack([p.controlled for p in rows])
        mask[:, -1] = False  # u_N has no effect (V_N exerts no force, physics/terms.py)
        self.control_mask = mask
        # quadrature of the frames (trapezoid) and interpolation of u at frames / internal steps
        c = np.full(self.n_intervals + 1, self.dt)
        c[0] = c[-1] = 0.5 * self.dt
        self.frame_weights = c
        self._frame_lo, self._frame_hi, self._frame_w = _segment_weights(self.control_times, self.frame_times)
        n_steps = self.n_intervals * self.substeps
        step_t = self.step * np.arange(n_steps + 1)
        self._step_lo, self._step_hi, self._step_w = _segment_weights(self.control_times, step_t)
        # lumped time weight of every control sample (A^T c): the metric of the optimizers
        cu = np.zeros(self.control_times.size)
        np.add.at(cu, self._frame_lo, (1.0 - self._frame_w) * c)
        np.add.at(cu, self._frame_hi, self._frame_w * c)
        self.control_time_weights = cu
        self.model = build_model(plist, precision=self.precision, device=device)
        self.q0 = initial_positions(plist[0], B, None)
        self.v0 = np.zeros_like(self.q0)
        if initial_state is not None:
            for name, x in zip(("q", "v"), initial_state):
                x = np.asarray(x, dtype=np.float64)
                if x.shape not in ((n1, 2), (1, n1, 2), (B, n1, 2)) or not np.all(np.isfinite(x)):
                    raise InputError(f"initial_state.{name}", x.shape, f"expected finite (B, N+1, 2) = ({B}, {n1}, 2) or (N+1, 2)")
                setattr(self, f"{name}0", np.broadcast_to(x, (B, n1, 2)).copy())
        from warp_softarm.model.presets import PAPER_TAU

        self.obstacle = obstacle_struct(_objects(obstacle, "obstacle"), plist, B,
                                        tau=PAPER_TAU if obstacle_tau is None else obstacle_tau,
                                        damping=obstacle_friction, precision=self.precision, device=device)
        self._damped = self.obstacle.active != 0 and float(self.obstacle.damping) > 0.0
        if grasp_object is None and grasp_weight is not None:
            raise InputError("grasp_weight", grasp_weight, "needs a grasp_object")
        self.grasp = obstacle_struct(_objects(grasp_object, "grasp_object"), plist, B, tau=self.tau,
                                     precision=self.precision, device=device, field="grasp_object",
                                     quadratures=_grasp_quadratures(plist, grasp_weight, B)
                                     if grasp_object is not None else None)
        self._k_plain = rollout_kernels(self.precision)
        self._k = taped_step(self.precision)
        #: arms per thread of the fused adjoint kernels (0: one arm per thread; None: the tape).
        #: A batch of one runs the one-arm kernel: one lane measured 25% slower than it (B = 1,
        #: N = 50: the lane passes' per-lane loops cost more than they save with one lane).
        self.lanes = {"lanes": default_lanes(self.precision, B), "fused": 0}.get(adjoint)
        if self.lanes == 1:
            self.lanes = 0
        self._implicit = None
        self._ikf = None  # the fused implicit adjoint's kernels (lanes or one arm per thread)
        if integrator == "implicit":
            self._implicit = self._implicit_adjoint()
            if self.lanes is not None:
                from warp_softarm.control.kernels.implicit_adjoint import implicit_adjoint_kernels

                self._ikf = implicit_adjoint_kernels(self.precision, self.lanes)
            self._ipool = None
            self._stored_u = None  # the control whose last segment's steps the storage holds
            self.lanes = None
        self._kf = adjoint_kernels(self.precision, self.lanes) if self.lanes is not None else None
        self._pool = None
        self._fpool = None
        self._replay_u = None  # the control whose states the fused checkpoints hold (None: none)
        self.stats = {"forward_runs": 0, "gradient_runs": 0}

    # ------------------------------------------------------------------ helpers
    @property
    def control_shape(self) -> tuple[int, int, int]:
        return (self.batch, self.control_times.size, self.nodes + 1)

    def metric(self) -> np.ndarray:
        """Diagonal L2(s, t) mass of the control values (B, M, N+1): time weight x ds weight
        (trapezoid l, l/2; active joints only, 1 elsewhere so it can be inverted)."""
        ds = np.where(self.control_mask, self.params[0].quadrature_weights[None], 1.0)
        return self.control_time_weights[None, :, None] * ds[:, None, :]

    def check_control(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.ndim == 2:
            u = np.broadcast_to(u[None], self.control_shape)
        if u.shape != self.control_shape:
            raise InputError("control", u.shape, f"expected {self.control_shape} (B, M, N+1)")
        return np.ascontiguousarray(u)

    def constant_control(self, u_static) -> np.ndarray:
        """A time-constant control (B, N+1) or (N+1,) on the control grid, (B, M, N+1)."""
        us = np.broadcast_to(np.asarray(u_static, dtype=np.float64), (self.batch, self.nodes + 1))
        return np.repeat(us[:, None, :], self.control_times.size, axis=1) * self.control_mask[:, None, :]

    def tabulated(self, u) -> TabulatedControl:
        """u (Bu, M, N+1) or (M, N+1) on the control grid as a TabulatedControl (for simulate)."""
        return TabulatedControl(self.control_times, np.asarray(u, dtype=np.float64))

    def control_energy(self, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(J_u(t_f) (B, F), int_Ju (B,), d int_Ju / du (B, M, N+1)) with the dynamics' clipping."""
        u = self.check_control(u)
        lo, hi, w = self._frame_lo, self._frame_hi, self._frame_w
        uf = (1.0 - w)[None, :, None] * u[:, lo] + w[None, :, None] * u[:, hi]
        bound = self.u_bound[:, None, None]
        uc = np.clip(uf, -bound, bound)
        ju = np.einsum("bfk,bk->bf", uc * uc, self.u_weight)
        g_f = 2.0 * self.frame_weights[None, :, None] * self.u_weight[:, None, :] * uc * (np.abs(uf) <= bound)
        grad = np.zeros_like(u)
        np.add.at(grad, (slice(None), lo), (1.0 - w)[None, :, None] * g_f)
        np.add.at(grad, (slice(None), hi), w[None, :, None] * g_f)
        return ju, ju @ self.frame_weights, grad

    def _segment_frame_weights(self, f0: int, K: int, size: int | None = None) -> np.ndarray:
        """Quadrature weights of the output frames f0..f0+K of the segment starting at interval f0
        (padded to size + 1): frame 0 counts in the first segment only, every other frame in the
        segment that ends there."""
        fw = np.zeros((K if size is None else size) + 1)
        fw[1:K + 1] = self.frame_weights[f0 + 1:f0 + K + 1]
        if f0 == 0:
            fw[0] = self.frame_weights[0]
        return fw

    def _wp(self, x, dtype, requires_grad=False):
        return wp.array(np.ascontiguousarray(x, dtype=self.types.np_dtype), dtype=dtype, device=self.device,
                        requires_grad=requires_grad)

    # ------------------------------------------------------------------ plain forward
    def forward(self, u, *, checkpoints: bool = False, curves: bool = False, allow_divergence: bool = False):
        """Plain rollout: Parts (and the checkpoint list, and per-frame curves if asked).

        A lanes or fused objective's plain value (no checkpoints, no curves: the line searches)
        comes from the adjoint's own one-launch replay (``_forward_replay``), the same arithmetic
        its gradient differentiates; everything else runs the fused rollout of dynamics/kernels/rollout.py.

        Curves: dict of J_q, J_u, J_v (B, F), tip (B, F, 2), t (F,). A diverged arm raises
        SimulationDiverged, or with ``allow_divergence`` gets total_J = inf (line searches)."""
        T = self.types
        u = self.check_control(u)
        if self._ikf is not None and not curves:
            return self._implicit_replay(u, allow_divergence)
        if self._implicit is not None:
            return self._implicit_forward(u, curves=curves, allow_divergence=allow_divergence)
        if self._kf is not None and not checkpoints and not curves:
            return self._forward_replay(u, allow_divergence)
        m = self.model
        ro = Rollout(m, self.tabulated(u), self.q0, targets=self.targets, dt=self.dt, substeps=self.substeps,
                     max_newton=self.newton_iterations, obstacle=self.obstacle)
        wp.copy(ro.state.qd, self._wp(self.v0, T.vec2))
        F = self.n_intervals + 1
        jq = np.zeros((self.batch, F))
        jg = wp.zeros((F, self.batch), dtype=T.real, device=self.device)
        jv = np.zeros((self.batch, F)) if curves else None
        tips = np.zeros((self.batch, F, 2)) if curves else None
        cps = []

        def record(f):
            obs = ro.measure()
            jq[:, f] = obs["J_q"]
            if self.grasp.active != 0:
                wp.launch(self._k.contact.grasp_penalty_kernel, dim=self.batch, inputs=[self.grasp, ro.state.q, f, jg],
                          device=self.device)
            if curves:
                jv[:, f] = obs["J_v"]
                tips[:, f] = obs["tip"]
            return obs

        obs = record(0)
        for f in range(1, F):
            if checkpoints and (f - 1) % self.segment_intervals == 0:
                cps.append((f - 1, wp.clone(ro.state.q), wp.clone(ro.state.qd)))
            # one output interval, fixed Newton iterations (tol = 0): a smooth map of u
            wp.launch(ro.kernels.advance_arms, dim=ro.batch,
                      inputs=[m.joint, T.real(m.link_length), m.nodes, ro.u_values, ro.u_times,
                              T.real(ro.time), T.real(ro.step), ro.substeps, ro.steps_done,
                              T.real(0.0), self.newton_iterations,
                              ro.state.q, ro.state.qd, ro.force, ro.target, ro.fric, ro.link, ro.cp, ro.dp],
                      outputs=[ro.sigma, ro.status, ro.constraint_error, ro.obstacle], device=m.device)
            ro.steps_done += ro.substeps
            ro.time = ro.steps_done * ro.step
            obs = record(f)
        diverged = ro.status.numpy() != 0
        if not allow_divergence:
            ro.check()
        self.max_constraint_error = float(np.max(ro.constraint_error.numpy()))
        ju_f, int_ju, _ = self.control_energy(u)
        int_jq = jq @ self.frame_weights
        int_jg = self.frame_weights @ jg.numpy().astype(np.float64)
        jv_final = obs["J_v"]
        a = self.weights
        total = a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final + a.grasp * int_jg
        parts = Parts(int_jq, int_ju, jv_final, np.where(diverged, np.inf, total), int_jg)
        self.stats["forward_runs"] += 1
        out = [parts]
        if checkpoints:
            out.append(cps)
        if curves:
            out.append({"t": self.frame_times.copy(), "J_q": jq, "J_u": ju_f, "J_v": jv, "tip": tips})
        return out[0] if len(out) == 1 else tuple(out)

    def _forward_replay(self, u, allow_divergence: bool) -> Parts:
        """J of the fused adjoint's own rollout (the taped replay's step, one launch, no per-frame
        observable launches): the value the fused gradient differentiates, bit for bit. On the way
        it stores the gradient's checkpoints (the state every segment_intervals intervals), so a
        gradient at the same u right after (a line search's accepted trial) needs no replay of
        its own."""
        from warp_softarm.errors import SimulationDiverged

        pool = self._fpool or self._allocate_fused()
        self._replay_u = None
        checkpoint_steps = self.segment_intervals * self.substeps if pool["n_segments"] > 1 else 0
        T, m, kf = self.types, self.model, self._kf
        rows = [pool[k] for k in ("qa", "qb", "v", "vh", "qp", "force", "fric", "tgt", "lam", "mu", "cp", "dp")]
        wp.launch(kf.replay_forward, dim=pool["threads"],
                  inputs=[pool["joint"], T.real(m.link_length), m.nodes, self.batch, self._wp(u, T.real),
                          pool["step_lo"], pool["step_hi"], pool["step_w"], self.n_intervals * self.substeps,
                          self.substeps, T.real(self.step), self.newton_iterations, T.real(self.newton_tol),
                          T.real(DIVERGENCE_CONSTRAINT),
                          pool["frame_weights"], pool["targets"], int(checkpoint_steps), pool["n_segments"],
                          pool["CPq"], pool["CPv"], *rows, pool["jq"], pool["kinetic"], pool["status"],
                          pool["error"], self.obstacle, self.grasp, pool["jg"]], device=self.device)
        status = pool["status"].numpy()
        int_jq = pool["jq"].numpy().astype(np.float64)
        jv_final = pool["kinetic"].numpy().astype(np.float64)
        int_jg = pool["jg"].numpy().astype(np.float64)
        diverged = (status != 0) | ~np.isfinite(int_jq) | ~np.isfinite(jv_final) | ~np.isfinite(int_jg)
        if diverged.any() and not allow_divergence:
            b = int(np.flatnonzero(diverged)[0])
            raise SimulationDiverged(f"arm {b} diverged at internal step {int(status[b])} "
                                     f"(t = {status[b] * self.step:.6g}): link-length residual "
                                     f"{float(pool['error'].numpy()[b]):.3g} after projection")
        self.max_constraint_error = float(np.max(pool["error"].numpy()))
        _, int_ju, _ = self.control_energy(u)
        a = self.weights
        total = a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final + a.grasp * int_jg
        self.stats["forward_runs"] += 1
        parts = Parts(int_jq, int_ju, jv_final, np.where(diverged, np.inf, total), int_jg)
        if not diverged.any():
            self._replay_u, self._replay_parts = u.copy(), parts  # the checkpoints now hold u's states
        return parts

    def value(self, u) -> Parts:
        return self.forward(u)

    def memory_bytes(self) -> dict:
        """Device bytes held by the backward: the segment pool (tape: 9 step arrays with
        gradients; fused and lanes: q, v, the control targets, lambda, mu per step and ~20
        per-thread rows) and the
        checkpoints (two state rows per segment)."""
        n_seg = -(-self.n_intervals // self.segment_intervals)
        if self._ikf is not None:  # the fused implicit adjoint: per-step rows, bands and checkpoints
            pool = (getattr(self, "_spool", None) or self._scheduled_pool(1)) if self.rtol is not None else \
                (self._ipool or self._allocate_implicit())  # with rtol: one arm's pool, its longest run so far
            sizes = {k: _device_bytes(a) for k, a in pool.items() if k != "S"}
            cps = sum(sizes[k] for k in ("CPq", "CPv", "CPo", "CPl"))
            seg = sum(sizes.values()) - cps
            return {"segment_pool": int(seg), "checkpoints": int(cps), "total": int(seg + cps)}
        if self._implicit is not None:  # the tape holds every step (not pooled)
            return {"segment_pool": 0, "checkpoints": 0, "total": 0}
        if self.adjoint == "tape":
            pool = self._pool or self._allocate()
            seg = 0
            for k in ("Q", "V", "F", "VH", "QP", "VP", "VH2", "LAM", "MU", "JQ"):
                a = pool[k]
                seg += a.capacity * (2 if a.requires_grad else 1)
            row = self.batch * (self.nodes + 1) * 2 * self.types.np_dtype().itemsize
            cps = 2 * n_seg * row
        else:
            pool = self._fpool or self._allocate_fused()
            sizes = {k: _device_bytes(a) for k, a in pool.items()}
            cps = sizes["CPq"] + sizes["CPv"]
            seg = sum(sizes.values()) - cps
        return {"segment_pool": int(seg), "checkpoints": int(cps), "total": int(seg + cps)}

    def gradient(self, u) -> tuple[Parts, np.ndarray]:
        """(Parts, dJ/du (B, M, N+1)); entries off ``control_mask`` are zeroed."""
        u = self.check_control(u)
        if self._ikf is not None:
            return self._implicit_gradient_fused(u)
        if self._implicit is not None:
            return self._implicit_forward(u, gradient=True)
        if self._kf is not None:
            return self._gradient_fused(u)
        return self._gradient_taped(u)

    # ------------------------------------------------------------------ implicit integrator
    def with_converging_step(self, u, max_doublings: int = 4) -> "DynamicObjective":
        """This objective, or for the implicit integrator the same one at 2, 4, ... 2^max_doublings
        times its substeps, the first whose rollout of u converges.

        The implicit objective differentiates a fixed-step map (no step halving: J stays a smooth
        function of u), so where a step is too large for the Newton solve (paper Test 2: u switched
        on at t = 0 launches bending waves; N = 50 fails at t = 0.013 with h = 1e-3) the whole
        horizon takes the smaller step, chosen once at the start (the optimizer's trial controls
        that still fail count as J = inf in its line searches). Raises SimulationDiverged when
        even the finest step fails."""
        from warp_softarm.errors import SimulationDiverged

        obj = self
        for k in range(max_doublings + 1):
            if obj.integrator != "implicit" or np.all(np.isfinite(obj.forward(u, allow_divergence=True).total_J)):
                return obj
            if k == max_doublings:
                break
            obj = DynamicObjective(**{**self._arguments, "substeps": 2 * obj.substeps})
        raise SimulationDiverged(f"the implicit rollout of the start control did not converge even at "
                                 f"{obj.substeps} substeps (h = {obj.step:.3g})")
