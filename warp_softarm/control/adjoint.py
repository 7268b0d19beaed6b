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

import dataclasses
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
from warp_softarm.physics.table import build_model, choose_substeps, estimate_stable_step
from warp_softarm.model.params import ArmParams
from warp_softarm.model.precision import as_precision, types_of
from warp_softarm.model.presets import PAPER_TARGET
from warp_softarm.dynamics.state import TabulatedControl, initial_positions

#: Newton iterations of the position projection in the control rollouts: from the drift's O(h^2)
#: residual three reach round-off at the paper's step; two more keep the violent trial controls of
#: a line search on the manifold. The plain forward (checkpoints, curves) runs them all; the
#: adjoints' replays (lanes, fused, the tape's segments) stop per arm once the residual is at the
#: forward's tolerance (Types.constraint_tol, round-off: J moves by round-off where the count
#: changes), which took the lanes replay from 1.26x to 1.07x the vector-lane forward (B = 64,
#: N = 50, float64; 2-3 iterations instead of 5).
NEWTON_ITERATIONS = 5

#: Default spacing of the control time grid (s): u(s, t) is linear in t between samples this far
#: apart. On the output grid (1 ms) the optimizer of the paper's dynamic Test 2 whips the arm into
#: motions the stability-limited step does not resolve (kinetic energy up to 29 against 2.8; J =
#: 190 at 13 internal steps per ms but 558 at 26) and its gradient is rough (|dJ/du| ~ 1e39).
#: With 10 ms samples J changes by 0.06% when the step is halved, but L-BFGS crawls: 50 ms samples
#: (a 10 Hz control bandwidth, above the arm's slow physics of a few Hz) reach far lower J in the
#: same iterations on Test 2 (J = 72.1 after 30, 55.8 after 100, against 160.1 and 116.6 with 10 ms;
#: 25 ms: 106.4 and 65.5; 100 ms: 79.6 and 70.6) and on a second target (0.5, -0.5: 103.8 against
#: 220.6 after 60); halving the step then moves J by 0.025% (docs/control.md).
CONTROL_DT = 0.05


#: Internal step of the control rollouts as a fraction of the explicit stability limit. The optimizer
#: drives the arm where the limit itself (simulate's choice) makes J depend on the step: on the
#: paper's dynamic Test 2 a u^d optimized at the limit (12 substeps) has J = 160.78 there and 161.81
#: at 24 after 30 iterations (0.6%), 137.46 against 141.44 after 100 (2.9%); optimized at half the
#: limit (24), J = 160.06 there and 160.18 at 48 (0.07%). docs/control.md.
CONTROL_STEP_SAFETY = 0.5


def control_substeps(dt: float, params) -> int:
    """Internal steps per output interval of a control rollout: h <= CONTROL_STEP_SAFETY x the limit."""
    limit = estimate_stable_step(params).stable_step
    return max(1, int(math.ceil(dt / (CONTROL_STEP_SAFETY * limit) - 1e-9)))


def default_control_dt(T: float, dt: float) -> float:
    """The largest multiple of dt that is at most CONTROL_DT and divides T (at least dt)."""
    n = int(round(T / dt))
    ratio = max(1, min(n, int(CONTROL_DT / dt + 1e-9)))
    while n % ratio:
        ratio -= 1
    return ratio * dt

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


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the terms: a_q (tip-target distance), a_u (control), a_v (final kinetic) and a_g
    (the grasp functional's state term integrated in time, dynamic grasping; 0 otherwise)."""

    distance: float
    control: float = 0.5
    kinetic: float = 1.0
    grasp: float = 0.0

    @classmethod
    def paper(cls, tau: float) -> "Weights":
        return cls(distance=1.0 / (2.0 * tau))


@dataclasses.dataclass
class Parts:
    """Per-arm values (B,): int_Jq = int |q(1,t)-q*|^2 dt, int_Ju = int int u^2 ds dt,
    Jv_final = J_v(T), int_Jg = int G(q(t)) dt (G = 1/(2 tau) int dist^2 (chi_in + mu0 chi_out) ds,
    dynamic grasping; zeros otherwise); total_J = a_q int_Jq + a_u int_Ju + a_v Jv_final + a_g int_Jg."""

    int_Jq: np.ndarray
    int_Ju: np.ndarray
    Jv_final: np.ndarray
    total_J: np.ndarray
    int_Jg: np.ndarray = None

    def __post_init__(self):
        if self.int_Jg is None:
            self.int_Jg = np.zeros_like(np.asarray(self.total_J, dtype=np.float64))

    def row(self, i: int) -> dict:
        return {k: float(getattr(self, k)[i]) for k in ("int_Jq", "int_Ju", "Jv_final", "total_J")}

    def take(self, rows) -> "Parts":
        return Parts(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))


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


def _segment_weights(times: np.ndarray, t: np.ndarray):
    """lo, hi, w of linear interpolation u(t) = (1-w) u[lo] + w u[hi] (held outside the grid),
    the rule of dynamics/kernels/rollout.py control_segment."""
    m = times.size
    if m == 1:
        z = np.zeros(t.shape, dtype=np.int64)
        return z, z, np.zeros(t.shape)
    lo = np.clip(np.searchsorted(times, t, side="right") - 1, 0, m - 2)
    w = np.clip((t - times[lo]) / (times[lo + 1] - times[lo]), 0.0, 1.0)
    return lo, lo + 1, w


def _device_bytes(x) -> int:
    """Bytes of a device array, or of the arrays in a layout's row struct (x, y); 0 for the rest."""
    if isinstance(x, wp.array):
        return x.capacity
    return sum(getattr(x, f).capacity for f in ("x", "y") if isinstance(getattr(x, f, None), wp.array))


def _zero(rows):
    """Zero a device array or a layout's row struct (x, y)."""
    for a in ((rows,) if isinstance(rows, wp.array) else (rows.x, rows.y)):
        a.zero_()


class DynamicObjective:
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
            one arm per thread) or "tape" (wp.Tape replay, the reference).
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
                 adjoint: str = "lanes", initial_state=None, obstacle=None, obstacle_tau: float | None = None,
                 obstacle_friction: float = 0.0, grasp_object=None, grasp_weight=None, integrator: str = "explicit"):
        self._arguments = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        if adjoint not in ADJOINTS:
            raise InputError("adjoint", adjoint, f"expected one of {ADJOINTS}")
        from warp_softarm.dynamics.integrator import INTEGRATORS

        if integrator not in INTEGRATORS:
            raise InputError("integrator", integrator, f"expected one of {INTEGRATORS}")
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

    # ------------------------------------------------------------------ taped backward
    def _allocate(self):
        S = self.segment_intervals * self.substeps
        B, n1 = self.batch, self.nodes + 1
        T, dev = self.types, self.device

        def big(count, dtype=None, grad=True):
            return wp.zeros((count, B, n1), dtype=dtype or T.vec2, device=dev, requires_grad=grad)

        pool = {
            "Q": big(S + 1), "V": big(S + 1), "F": big(S + 1), "VH": big(S), "QP": big(S), "VP": big(S),
            "VH2": big(S), "LAM": big(S, T.real, False), "MU": big(S, T.real, False),
        }
        if self._damped:  # the kicks' forces with the contact damping (first, second kick)
            pool["FE1"], pool["FE2"] = big(S), big(S)
        pool["views"] = {k: [pool[k][i] for i in range(pool[k].shape[0])] for k in ("Q", "V", "F", "VH", "QP", "VP",
                                                                                   "VH2", "LAM", "MU")}
        pool["views"].update({k: [pool[k][i] for i in range(S)] for k in ("FE1", "FE2") if k in pool})
        pool["JQ"] = wp.zeros((self.segment_intervals + 1, B), dtype=T.real, device=dev, requires_grad=True)
        pool["JG"] = wp.zeros((self.segment_intervals + 1, B), dtype=T.real, device=dev, requires_grad=True)
        pool["loss"] = wp.zeros(B, dtype=T.real, device=dev, requires_grad=True)
        pool["ones"] = wp.array(np.ones(B, dtype=T.np_dtype), dtype=T.real, device=dev)
        pool["cp"] = wp.zeros((B, n1), dtype=T.real, device=dev)
        pool["dp"] = wp.zeros((B, n1), dtype=T.real, device=dev)
        pool["bar"] = wp.zeros((B, n1), dtype=T.vec2, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        self._pool = pool
        return pool

    def memory_bytes(self) -> dict:
        """Device bytes held by the backward: the segment pool (tape: 9 step arrays with
        gradients; fused and lanes: q, v, the control targets, lambda, mu per step and ~20
        per-thread rows) and the
        checkpoints (two state rows per segment)."""
        n_seg = -(-self.n_intervals // self.segment_intervals)
        if self._ikf is not None:  # the fused implicit adjoint: per-step rows, bands and checkpoints
            sizes = {k: _device_bytes(a) for k, a in (self._ipool or self._allocate_implicit()).items()}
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

    def _allocate_fused(self):
        S = self.segment_intervals * self.substeps
        n_seg = -(-self.n_intervals // self.segment_intervals)
        B, n1 = self.batch, self.nodes + 1
        T, dev, L = self.types, self.device, self._kf.layout
        G = L.threads(B)
        # step-major (steps, threads, N+1): the kernels work on each step's rows in place (views)
        major = dict(step_major=True)
        pool = {"Qs": L.vec_steps(G, S + 1, n1, dev, **major), "Vs": L.vec_steps(G, S + 1, n1, dev, **major),
                "TGs": L.real_steps(G, S + 1, n1, dev, **major), "LAMs": L.real_steps(G, S, n1, dev, **major),
                "MUs": L.real_steps(G, S, n1, dev, **major),
                # checkpoint slot 0: the initial state (q0, v0)
                "CPq": L.vec_steps(G, n_seg, n1, dev, first=self.q0, **major),
                "CPv": L.vec_steps(G, n_seg, n1, dev, first=self.v0, **major)}
        for name in self._FUSED_VEC_ROWS + ("adj_q", "adj_v"):
            pool[name] = L.vec_rows(G, n1, dev)
        for name in self._FUSED_REAL_ROWS:
            pool[name] = L.real_rows(G, n1, dev)
        pool["joint"] = L.joint(self.model, B)
        for name, dtype in (("jq", T.real), ("kinetic", T.real), ("jg", T.real), ("status", int), ("error", T.real)):
            pool[name] = wp.zeros(B, dtype=dtype, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        pool["frame_weights"] = self._wp(self.frame_weights, T.real)
        pool["step_lo"] = wp.array(self._step_lo.astype(np.int32), dtype=int, device=dev)
        pool["step_hi"] = wp.array(self._step_hi.astype(np.int32), dtype=int, device=dev)
        pool["step_w"] = self._wp(self._step_w, T.real)
        pool["threads"], pool["n_segments"] = G, n_seg
        self._fpool = pool
        return pool

    _FUSED_VEC_ROWS = ("qa", "qb", "v", "vh", "qp", "force", "fric", "tmp", "zbar", "qbar", "qabar", "fbar", "xbar",
                       "ybar")
    _FUSED_REAL_ROWS = ("tgt", "lam", "mu", "cp", "dp", "glo", "ghi", "ulo", "uhi")

    def gradient(self, u) -> tuple[Parts, np.ndarray]:
        """(Parts, dJ/du (B, M, N+1)); entries off ``control_mask`` are zeroed."""
        u = self.check_control(u)
        if self._ikf is not None:
            return self._implicit_gradient_fused(u)
        if self._implicit is not None:
            return self._implicit_forward(u, gradient=True)
        if self._kf is not None:
            return self._gradient_fused(u)
        parts, cps = self.forward(u, checkpoints=True)
        pool = self._pool or self._allocate()
        T, m, k = self.types, self.model, self._k
        dev, B = self.device, self.batch
        u_wp = self._wp(u, T.real, requires_grad=True)
        a = self.weights
        adj_q = adj_v = None
        taped_total = np.zeros(B)
        for f0, q_cp, v_cp in reversed(cps):
            K = min(self.segment_intervals, self.n_intervals - f0)
            S = K * self.substeps
            last = f0 + K == self.n_intervals
            views = pool["views"]
            for name in ("Q", "V", "F", "VH", "QP", "VP", "VH2", "FE1", "FE2"):
                if name in pool:
                    pool[name].grad.zero_()
            pool["JQ"].zero_()
            pool["JQ"].grad.zero_()
            pool["JG"].zero_()
            pool["loss"].grad.zero_()
            Q, Vv, Fo = views["Q"], views["V"], views["F"]
            wp.copy(Q[0], q_cp)
            wp.copy(Vv[0], v_cp)
            fw = self._segment_frame_weights(f0, K, self.segment_intervals)
            fw_wp = self._wp(fw, T.real)
            n0 = f0 * self.substeps
            l_real, h = T.real(m.link_length), T.real(self.step)
            tape = wp.Tape()
            with tape:
                wp.launch(k.eval_conservative_forces, dim=(B, m.nodes + 1),
                          inputs=[m.joint, l_real, m.nodes, u_wp, int(self._step_lo[n0]), int(self._step_hi[n0]),
                                  T.real(self._step_w[n0]), Q[0]], outputs=[Fo[0]], device=dev)
                self._taped_obstacle(tape, Q[0], Fo[0])
                if f0 == 0:
                    wp.launch(k.tip_target_distance, dim=B, inputs=[Q[0], pool["targets"], m.nodes, 0],
                              outputs=[pool["JQ"]], device=dev)
                    self._taped_grasp(tape, pool, Q[0], 0)
                for i in range(S):
                    self._taped_step(tape, pool, i, n0 + i + 1, u_wp, l_real, h)
                    if (i + 1) % self.substeps == 0:
                        wp.launch(k.tip_target_distance, dim=B,
                                  inputs=[Q[i + 1], pool["targets"], m.nodes, (i + 1) // self.substeps],
                                  outputs=[pool["JQ"]], device=dev)
                        self._taped_grasp(tape, pool, Q[i + 1], (i + 1) // self.substeps)
                wp.launch(k.segment_loss, dim=B,
                          inputs=[m.joint, m.nodes, fw_wp, T.real(a.distance), T.real(a.kinetic if last else 0.0),
                                  pool["JQ"], Vv[S]], outputs=[pool["loss"]], device=dev)
            taped_total += pool["loss"].numpy()
            seeds = {pool["loss"]: pool["ones"]}
            if self.grasp.active != 0:
                # a_g sum_f c_f G(q(t_f)): its adjoint seeds the frames' penalties (recorded in _taped_grasp)
                taped_total += a.grasp * (fw @ pool["JG"].numpy().astype(np.float64))
                seeds[pool["JG"]] = self._wp(np.repeat(a.grasp * fw[:, None], B, axis=1), T.real)
            if adj_q is not None:
                seeds[Q[S]] = adj_q
                seeds[Vv[S]] = adj_v
            tape.backward(grads=seeds)
            adj_q, adj_v = wp.clone(Q[0].grad), wp.clone(Vv[0].grad)
            tape.launches = []  # drop the closures; the pool is reused by the next segment
        grad = u_wp.grad.numpy().astype(np.float64)
        _, _, grad_u = self.control_energy(u)
        grad = (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.taped_state_part = taped_total  # a_q int_Jq + a_v J_v(T) as the taped replay computed it
        self.stats["gradient_runs"] += 1
        return parts, grad

    def _gradient_fused(self, u) -> tuple[Parts, np.ndarray]:
        """The same discrete adjoint as the tape, one kernel launch per checkpoint segment (lanes
        or one arm per thread). With several segments the checkpoints and J's parts come from one
        replay_forward launch of the same step; with one, from the segment kernel's recompute."""
        from warp_softarm.errors import SimulationDiverged

        pool = self._fpool or self._allocate_fused()
        T, m, kf = self.types, self.model, self._kf
        dev, B = self.device, self.batch
        n_seg = pool["n_segments"]
        a = self.weights
        parts = None
        if n_seg > 1:
            if self._replay_u is not None and np.array_equal(self._replay_u, u):
                parts = self._replay_parts  # checkpoints of this u from the line search's replay
            else:
                parts = self._forward_replay(u, False)
                self.stats["forward_runs"] -= 1
        u_wp = self._wp(u, T.real)
        u_grad = wp.zeros(u.shape, dtype=T.real, device=dev)
        for name in ("adj_q", "adj_v"):
            _zero(pool[name])
        rows = [pool[k] for k in self._FUSED_VEC_ROWS + self._FUSED_REAL_ROWS]
        for seg in reversed(range(n_seg)):
            f0 = seg * self.segment_intervals
            K = min(self.segment_intervals, self.n_intervals - f0)
            last = f0 + K == self.n_intervals
            fw = self._segment_frame_weights(f0, K)
            wp.launch(kf.segment_adjoint, dim=pool["threads"],
                      inputs=[pool["joint"], T.real(m.link_length), m.nodes, B, u_wp, pool["step_lo"],
                              pool["step_hi"], pool["step_w"], seg, f0 * self.substeps, K * self.substeps,
                              self.substeps, T.real(self.step), self.newton_iterations, T.real(self.newton_tol),
                              self._wp(fw, T.real),
                              T.real(a.distance), T.real(a.kinetic if last else 0.0), pool["targets"],
                              pool["CPq"], pool["CPv"], pool["Qs"], pool["Vs"], pool["TGs"], pool["LAMs"], pool["MUs"],
                              *rows,
                              pool["adj_q"], pool["adj_v"], u_grad, pool["jq"], pool["kinetic"], self.obstacle,
                              self.grasp, T.real(a.grasp), pool["jg"]], device=dev)
        grad = u_grad.numpy().astype(np.float64)
        _, int_ju, grad_u = self.control_energy(u)
        if parts is None:
            int_jq = pool["jq"].numpy().astype(np.float64)
            jv_final = pool["kinetic"].numpy().astype(np.float64)
            int_jg = pool["jg"].numpy().astype(np.float64)
            parts = Parts(int_jq, int_ju, jv_final,
                          a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final + a.grasp * int_jg, int_jg)
        if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(parts.total_J))):
            raise SimulationDiverged("the adjoint's recompute of the rollout is not finite")
        grad = (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.taped_state_part = a.distance * parts.int_Jq + a.kinetic * parts.Jv_final + a.grasp * parts.int_Jg
        self.stats["gradient_runs"] += 1
        return parts, grad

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

    def _implicit_adjoint(self):
        """The implicit integrator's rollout and adjoint (integrator="implicit"): the wp.Tape
        replay of control/kernels/implicit_taped.py, whose solves' adjoint is the implicit
        function theorem (the transposed banded solve with the converged Newton Jacobian)."""
        from warp_softarm.control.kernels.implicit_taped import ImplicitTapedRollout

        zeros = np.zeros(self.control_shape)
        return ImplicitTapedRollout(self.model, self.tabulated(zeros), self.q0, v0=self.v0, targets=self.targets,
                                    dt=self.dt, substeps=self.substeps, intervals=self.n_intervals,
                                    distance_weight=self.weights.distance, kinetic_weight=self.weights.kinetic)

    def _implicit_forward(self, u, *, gradient: bool = False, curves: bool = False, allow_divergence: bool = False):
        """Parts (and dJ/du, or the curves) of the implicit rollout: the same arithmetic for the
        value, the gradient and the curves."""
        ro, a = self._implicit, self.weights
        state, grad = ro.loss_and_gradient(u, gradient=gradient, allow_divergence=allow_divergence and not gradient,
                                           frames=curves)
        last = ro.last
        ju_f, int_ju, grad_u = self.control_energy(u)
        int_jq, jv_final = last["int_jq"], last["jv_final"]
        total = np.where(last["diverged"], np.inf, state + a.control * int_ju)
        parts = Parts(int_jq, int_ju, jv_final, total, np.zeros(self.batch))
        self.max_constraint_error = 0.0  # the solve holds the links to constraint_tolerance
        if gradient:
            self.taped_state_part = state
            self.stats["gradient_runs"] += 1
            return parts, (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.stats["forward_runs"] += 1
        if curves:
            tip = last["tip"]
            jq = np.sum((tip - self.targets[:, None, :]) ** 2, axis=-1)
            return parts, {"t": self.frame_times.copy(), "J_q": jq, "J_u": ju_f, "J_v": last["jv"], "tip": tip}
        return parts

    _IMPLICIT_VEC_ROWS = ("q", "qd", "q_old", "v_old", "y", "vh", "force", "fric")
    _IMPLICIT_REAL_ROWS = ("lam", "target")
    _IMPLICIT_SCRATCH = ("rhs", "cp", "dp", "sigma")
    _IMPLICIT_ADJ_ROWS = ("qbar", "vbar", "vsbar", "gbar", "ybar", "dbar")

    def _allocate_implicit(self):
        """Device rows of the fused implicit adjoint (control/kernels/implicit_adjoint.py)."""
        from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH

        S = self.segment_intervals * self.substeps
        n_seg = -(-self.n_intervals // self.segment_intervals)
        B, n1, n = self.batch, self.nodes + 1, self.nodes
        T, dev, L, k = self.types, self.device, self._ikf.layout, self._ikf
        G = L.threads(B)
        pool = {"Qs": L.vec_steps(G, S + 1, n1, dev), "Vs": L.vec_steps(G, S + 1, n1, dev),
                "LAMs": L.real_steps(G, S, n1, dev), "MUs": L.real_steps(G, S, n1, dev),
                "TGs": L.real_steps(G, S, n1, dev),
                # checkpoints: q, v, the predictor's previous velocity and the multipliers (slot 0: the start)
                "CPq": L.vec_steps(G, n_seg, n1, dev, first=self.q0), "CPv": L.vec_steps(G, n_seg, n1, dev, first=self.v0),
                "CPo": L.vec_steps(G, n_seg, n1, dev), "CPl": L.real_steps(G, n_seg, n1, dev)}
        for name in self._IMPLICIT_VEC_ROWS + self._IMPLICIT_ADJ_ROWS + ("adj_q", "adj_v"):
            pool[name] = L.vec_rows(G, n1, dev)
        for name in self._IMPLICIT_REAL_ROWS + ("cp", "dp", "sigma", "lambar", "glo", "ghi", "ulo", "uhi"):
            pool[name] = L.real_rows(G, n1, dev)
        pool["rhs"] = L.real_rows(G, 3 * n, dev)
        real = L.real
        pool["band"] = wp.zeros((G, 3 * n, BAND_WIDTH), dtype=real, device=dev)
        pool["work"] = pool["band"] if k.lanes == 0 else wp.zeros((G, 3 * n, BAND_WIDTH), dtype=real, device=dev)
        pool["joint"] = L.joint(self.model, B)
        for name, dtype in (("jq", T.real), ("kinetic", T.real), ("status", int)):
            pool[name] = wp.zeros(B, dtype=dtype, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        pool["frame_weights"] = self._wp(self.frame_weights, T.real)
        pool["u_times"] = self._wp(self.control_times, T.real)
        pool["threads"], pool["n_segments"] = G, n_seg
        self._ipool = pool
        return pool

    def _implicit_settings(self):
        from warp_softarm.control.kernels.implicit_taped import TAPED_MAX_NEWTON, taped_tolerances
        from warp_softarm.dynamics.implicit import CHORD_RATE

        T = self.types
        return [*[T.real(x) for x in taped_tolerances(T, self.nodes)],
                TAPED_MAX_NEWTON, T.real(CHORD_RATE)]

    def _implicit_step_rows(self, pool):
        return ([pool[k] for k in ("q", "qd", "lam", "target", "q_old", "v_old", "y", "vh", "force", "fric",
                                   "band", "work", "rhs", "cp", "dp", "sigma")])

    def _implicit_diverged(self, status, what):
        from warp_softarm.errors import SimulationDiverged

        b = int(np.flatnonzero(status)[0])
        return SimulationDiverged(f"arm {b}: the implicit step h = {self.step:.3g} from t = {(status[b] - 1) * self.step:.6g}"
                                  f" did not converge ({what}); use a smaller dt or more substeps")

    def _implicit_replay(self, u, allow_divergence: bool) -> Parts:
        """J of the fused implicit adjoint's own rollout (one launch) and the gradient's checkpoints."""
        pool = self._ipool or self._allocate_implicit()
        self._replay_u = self._stored_u = None
        T, m = self.types, self.model
        n_seg = pool["n_segments"]
        store_from = (n_seg - 1) * self.segment_intervals * self.substeps
        wp.launch(self._ikf.replay_forward, dim=pool["threads"],
                  inputs=[pool["joint"], T.real(m.link_length), m.nodes, self.batch, self._wp(u, T.real), pool["u_times"],
                          self.n_intervals * self.substeps, self.substeps, T.real(self.step), *self._implicit_settings(),
                          pool["frame_weights"], pool["targets"],
                          int(self.segment_intervals * self.substeps if n_seg > 1 else 0), n_seg,
                          pool["CPq"], pool["CPv"], pool["CPo"], pool["CPl"], store_from, *self._implicit_storage(pool),
                          *self._implicit_step_rows(pool), pool["jq"], pool["kinetic"], pool["status"]],
                  device=self.device)
        status = pool["status"].numpy()
        int_jq = pool["jq"].numpy().astype(np.float64)
        jv_final = pool["kinetic"].numpy().astype(np.float64)
        diverged = (status != 0) | ~np.isfinite(int_jq) | ~np.isfinite(jv_final)
        if diverged.any() and not allow_divergence:
            raise self._implicit_diverged(np.where(diverged, np.maximum(status, 1), 0), "Newton solve of the replay")
        self.max_constraint_error = 0.0
        _, int_ju, _ = self.control_energy(u)
        a = self.weights
        total = a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final
        self.stats["forward_runs"] += 1
        parts = Parts(int_jq, int_ju, jv_final, np.where(diverged, np.inf, total), np.zeros(self.batch))
        if not diverged.any():
            # the checkpoints and the last segment's per-step storage now hold u's rollout
            self._replay_u, self._replay_parts = u.copy(), parts
            self._stored_u, self._stored_parts = u.copy(), parts
        return parts

    def _implicit_storage(self, pool):
        return [pool[k] for k in ("Qs", "Vs", "LAMs", "MUs", "TGs")]

    def _implicit_gradient_fused(self, u) -> tuple[Parts, np.ndarray]:
        """dJ/du of the implicit rollout by control/kernels/implicit_adjoint.py, one launch per segment."""
        pool = self._ipool or self._allocate_implicit()
        T, m, dev, B, a = self.types, self.model, self.device, self.batch, self.weights
        n_seg = pool["n_segments"]
        parts = None
        replayed = self._replay_u is not None and np.array_equal(self._replay_u, u)
        if replayed:
            parts = self._replay_parts  # a line search's accepted trial: its checkpoints and J
        elif n_seg > 1:
            parts = self._implicit_replay(u, False)
            self.stats["forward_runs"] -= 1
        # the last segment's steps are in the storage when a replay of u (or a one-segment gradient of
        # u) left them there: its reverse sweep then needs no recompute
        stored = self._stored_u is not None and np.array_equal(self._stored_u, u)
        if stored and parts is None:
            parts = self._stored_parts
        u_wp = self._wp(u, T.real)
        u_grad = wp.zeros(u.shape, dtype=T.real, device=dev)
        for name in ("adj_q", "adj_v"):
            _zero(pool[name])
        pool["status"].zero_()
        adj = [pool[k] for k in self._IMPLICIT_ADJ_ROWS + ("lambar", "glo", "ghi", "ulo", "uhi")]
        for seg in reversed(range(n_seg)):
            f0 = seg * self.segment_intervals
            K = min(self.segment_intervals, self.n_intervals - f0)
            last = f0 + K == self.n_intervals
            fw = self._segment_frame_weights(f0, K)
            wp.launch(self._ikf.segment_adjoint, dim=pool["threads"],
                      inputs=[pool["joint"], T.real(m.link_length), m.nodes, B, u_wp, pool["u_times"], seg,
                              0 if (last and stored) else 1, f0 * self.substeps, K * self.substeps, self.substeps,
                              T.real(self.step),
                              *self._implicit_settings(), self._wp(fw, T.real), T.real(a.distance),
                              T.real(a.kinetic if last else 0.0), pool["targets"],
                              pool["CPq"], pool["CPv"], pool["CPo"], pool["CPl"],
                              *self._implicit_storage(pool), *self._implicit_step_rows(pool), *adj, pool["adj_q"],
                              pool["adj_v"], u_grad,
                              pool["jq"], pool["kinetic"], pool["status"]], device=dev)
        # earlier segments' recomputes overwrote the storage; one segment leaves u's own steps there
        self._stored_u = None
        status = pool["status"].numpy()
        if status.any():
            raise self._implicit_diverged(status, "Newton solve of the adjoint's recompute")
        grad = u_grad.numpy().astype(np.float64)
        _, int_ju, grad_u = self.control_energy(u)
        if parts is None:
            int_jq = pool["jq"].numpy().astype(np.float64)
            jv_final = pool["kinetic"].numpy().astype(np.float64)
            parts = Parts(int_jq, int_ju, jv_final, a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final,
                          np.zeros(B))
        if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(parts.total_J))):
            from warp_softarm.errors import SimulationDiverged

            raise SimulationDiverged("the implicit adjoint's recompute of the rollout is not finite")
        if n_seg == 1:
            self._stored_u, self._stored_parts = u.copy(), parts
        self.taped_state_part = a.distance * parts.int_Jq + a.kinetic * parts.Jv_final
        self.stats["gradient_runs"] += 1
        return parts, (grad + a.control * grad_u) * self.control_mask[:, None, :]

    def _taped_step(self, tape, pool, i, n_next, u_wp, l_real, h):
        """One RATTLE step under the tape: state i -> state i+1 (internal step index n_next)."""
        T, m, k, dev, B = self.types, self.model, self._k, self.device, self.batch
        v = pool["views"]
        Q, Vv, Fo, VH, QP, VP, VH2, LAM, MU = (v[n] for n in ("Q", "V", "F", "VH", "QP", "VP", "VH2", "LAM", "MU"))
        n1 = m.nodes + 1
        f_first = self._taped_damping(tape, v["FE1"][i], Q[i], Vv[i], Fo[i]) if self._damped else Fo[i]
        wp.launch(k.kick_drift, dim=(B, n1), inputs=[m.joint, l_real, m.nodes, h, Q[i], Vv[i], f_first],
                  outputs=[VH[i], QP[i]], device=dev)
        wp.launch(k.project_positions, dim=B,
                  inputs=[m.joint, l_real, m.nodes, h, self.newton_iterations, T.real(self.newton_tol), Q[i], QP[i], VH[i],
                          pool["cp"], pool["dp"]],
                  outputs=[Q[i + 1], VP[i], LAM[i]], device=dev, record_tape=False)
        q_i, qp_i, vh_i, q1, vp_i, lam_i = Q[i], QP[i], VH[i], Q[i + 1], VP[i], LAM[i]

        def back_positions():
            wp.launch(k.project_positions_adjoint, dim=B,
                      inputs=[m.joint, l_real, m.nodes, h, q_i, q1, lam_i, q1.grad, vp_i.grad,
                              pool["cp"], pool["dp"], pool["bar"], q_i.grad, qp_i.grad, vh_i.grad], device=dev)

        tape.record_func(back_positions, [q_i, qp_i, vh_i, q1, vp_i])
        wp.launch(k.eval_conservative_forces, dim=(B, n1),
                  inputs=[m.joint, l_real, m.nodes, u_wp, int(self._step_lo[n_next]), int(self._step_hi[n_next]),
                          T.real(self._step_w[n_next]), Q[i + 1]], outputs=[Fo[i + 1]], device=dev)
        self._taped_obstacle(tape, Q[i + 1], Fo[i + 1])
        f_second = self._taped_damping(tape, v["FE2"][i], Q[i + 1], VP[i], Fo[i + 1]) if self._damped else Fo[i + 1]
        wp.launch(k.kick, dim=(B, n1), inputs=[m.joint, l_real, m.nodes, h, VP[i], f_second], outputs=[VH2[i]],
                  device=dev)
        wp.launch(k.project_velocities, dim=B,
                  inputs=[m.joint, l_real, m.nodes, Q[i + 1], VH2[i], pool["cp"], pool["dp"]],
                  outputs=[Vv[i + 1], MU[i]], device=dev, record_tape=False)
        vh2_i, v1, mu_i = VH2[i], Vv[i + 1], MU[i]

        def back_velocities():
            wp.launch(k.project_velocities_adjoint, dim=B,
                      inputs=[m.joint, l_real, m.nodes, q1, v1, mu_i, v1.grad, pool["cp"], pool["dp"], pool["bar"],
                              q1.grad, vh2_i.grad], device=dev)

        tape.record_func(back_velocities, [q1, vh2_i, v1])

    def _taped_obstacle(self, tape, q, force):
        """force += F_obs(q) outside the tape (the polygon's nearest-feature search is a loop Warp's
        reverse mode does not replay), with its adjoint qbar += (dF_obs/dq)^T Fbar recorded
        (physics/contact.py's Hessian-vector product, the one the fused adjoints apply)."""
        if self.obstacle.active == 0:
            return
        k, ob, dev, B = self._k, self.obstacle, self.device, self.batch
        wp.launch(k.add_obstacle_forces, dim=B, inputs=[ob, q, force], device=dev, record_tape=False)

        def back_obstacle():
            wp.launch(k.obstacle_force_adjoint, dim=B, inputs=[ob, q, force.grad, q.grad], device=dev)

        tape.record_func(back_obstacle, [q, force])

    def _taped_damping(self, tape, out, q, v, force):
        """out = force + F_cd(q, v) (the contact damping a kick adds to its force) outside the tape,
        with its adjoint (Fbar += outbar, vbar += F_cd(q, outbar), qbar += d(outbar . F_cd)/dq)
        recorded; returns out, the force the kick kernel reads."""
        ct, ob, dev, B = self._k.contact, self.obstacle, self.device, self.batch
        wp.launch(ct.add_contact_damping_kernel, dim=B, inputs=[ob, q, v, force, out], device=dev, record_tape=False)

        def back_damping():
            wp.launch(ct.contact_damping_adjoint_kernel, dim=B, inputs=[ob, q, v, out.grad, force.grad, v.grad, q.grad],
                      device=dev)

        tape.record_func(back_damping, [q, v, force, out])
        return out

    def _taped_grasp(self, tape, pool, q, frame):
        """JG[frame] = G(q) (the grasp functional's state term) outside the tape, its adjoint
        qbar += JG.grad[frame] dG/dq recorded (physics/contact.py)."""
        if self.grasp.active == 0:
            return
        ct, dev, B, jg = self._k.contact, self.device, self.batch, pool["JG"]
        wp.launch(ct.grasp_penalty_kernel, dim=B, inputs=[self.grasp, q, frame, jg], device=dev, record_tape=False)

        def back_grasp():
            wp.launch(ct.grasp_penalty_adjoint_kernel, dim=B, inputs=[self.grasp, q, frame, jg.grad, q.grad],
                      device=dev)

        tape.record_func(back_grasp, [q, jg])
