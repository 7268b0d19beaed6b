"""Closed-loop model predictive control (receding horizon) against a disturbed plant.

Every ``replan_interval`` the controller measures the plant's state (q, v) at t_k, builds the
model's functional over [t_k, t_k + horizon] (a :class:`DynamicObjective` started from that state,
with the model's own, nominal parameters and the target where it is at t_k: the planner does not
know how the target will move), runs ``iterations`` L-BFGS iterations of :func:`optimize_control`
and applies the plan on [t_k, t_k+1]. Near T the horizon shrinks to [t_k, T], so the last plans
optimize the tail of the same functional J over [0, T]. Each plan is warm-started from the shifted
last plan: the samples of the previous plan from t_k on, extended by holding its last sample;
the first plan starts from the static optimal control of the initial target (as
``compare_static_dynamic``). Every plan's J keeps the weights of J, its kinetic term at the plan's
own end (a terminal cost: a plan that ends in motion is charged for it).

The plans may use a coarser arm than the plant (``plan_nodes`` links, default
min(PLAN_NODES, N)): the model's profiles on the coarse grid (``ArmParams.with_nodes``), the
measured state restricted to it (``dynamics.state.restrict_state``: link angles sampled at the
coarse midpoints, rates averaged over the coarse links, exact inextensibility) and every plan
prolonged to the plant's joints (``dynamics.state.control_transfer``); both second order in
plan_nodes. Each plan runs a small fixed number of iterations (real-time iterations,
:func:`plan_step`); ``real_time_factor`` = T / the wall seconds of the closed loop (plans + plant,
not the open-loop baseline).

The plant is the same simulator (:class:`~warp_softarm.dynamics.integrator.Rollout`, RATTLE at the
model's control step, the Newton projection of ``simulate``) with its own parameters and
disturbances, B scenarios in one batched rollout (one :class:`Scenario` per instance):

* a moving target q*(t), linear from q*_0 to q*_0 + ``by`` over [t0, t1] (:class:`TargetMotion`);
* an impulse (:class:`Impulse`): a velocity kick dv on the joints with s in [s_a, s_b] at time t;
* a sustained load (:class:`Load`): a force F on each joint with s in [s_a, s_b] during [t0, t1),
  applied by operator splitting as a velocity increment F dt / m_k at the start of every output
  interval in the window (first order in dt: the load's impulse over an interval is exact, its
  timing within the interval is not). The dynamics kernels are not touched;
* mismatched eps, mu, rho (scale factors, ``ArmParams.rescaled``).

A kick (impulse or load increment) is followed by the RATTLE velocity projection onto the link
constraints G(q) v = 0, the exact response of the inextensible chain to an impulse (a kick
already tangent to the constraints, e.g. transverse on the straight arm, is unchanged). When a
plan takes over at t_k the plant's forces are re-evaluated with the new control, so the plant
applies exactly the plan that the model optimized from its state.

The open-loop baseline is the optimal control of the initial target over [0, T] from rest, by the
same optimizer with the same budget (as many L-BFGS iterations as all re-plans together, unless
``open_loop_iterations`` is given), applied to the same disturbed plants.

Public API::

    MPCSettings(horizon=HORIZON, replan_interval=REPLAN_INTERVAL, iterations=ITERATIONS,
                control_dt=None, open_loop_iterations=None, method="lbfgs", plan_nodes=None)
    Scenario(target_motion=None, impulse=None, load=None, eps_scale=1, mu_scale=1, rho_scale=1)
    Plant(params, scenarios, targets=..., dt=..., substeps=...)       # the disturbed plant
    run_mpc(params, scenarios, targets=..., T=..., dt=..., tau=..., settings=...) -> MPCResult
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from typing import Sequence

import numpy as np
import warp as wp

from warp_softarm.control.adjoint import CONTROL_DT, DynamicObjective, Parts, Weights, control_substeps
from warp_softarm.control.optimize import ControlResult, optimize_control
from warp_softarm.dynamics.integrator import MAX_NEWTON, Rollout
from warp_softarm.dynamics.state import TabulatedControl, control_transfer, initial_positions, restrict_state
from warp_softarm.errors import InputError
from warp_softarm.model.params import ArmParams
from warp_softarm.physics.table import build_model, joint_table

#: Default planning horizon (s). Measured (N = 10, Test 2 parameters, the arm holding the target,
#: docs/control.md): with 0.2 s plans the closed loop lets the hold drift (J 2.7x the open loop's),
#: with 0.3 and 0.4 s it holds it to 0.1% in J and tracks a moving target 4-4.3x better.
HORIZON = 0.3
#: Default re-plan interval (s): one 50 ms control interval of each plan is applied.
REPLAN_INTERVAL = 0.05
#: Default L-BFGS iterations per plan (warm-started plans need few: 3, 5 and 8 iterations track
#: the moving target 3.2x, 4.3x and 5.2x better than the open loop, docs/control.md).
ITERATIONS = 10
#: Default links of the planning arm (the plan on min(PLAN_NODES, N) links): the coarsest tried
#: whose closed loop on the real-time example (examples/mpc_real_time.toml: N = 50 plant, 0.5 s
#: plans every 50 ms) stays within about 10% of planning on the plant's grid, measured
#: (benchmarks/bench_mpc.md, docs/control.md "A coarse planning arm"): int J_q / the fine plan's
#: at 1 and 3 iterations per plan 1.02 and 1.10 (16 links: 1.12, 1.11; 10 links: 0.96, 1.44, and
#: unstable under an impulse), the re-plan 14x cheaper (19 against 267 CPU ms at one iteration).
PLAN_NODES = 20
#: The coarsest planning arm: fewer links do not resolve the deactivation set and the tip.
MIN_PLAN_NODES = 4
#: Initial states of run_mpc: at rest straight, or at rest in the static optimal shape.
STARTS = ("rest", "hold")


def _positive(value, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not math.isfinite(value) \
            or value <= 0:
        raise InputError(field, value, "must be a finite number > 0")
    return float(value)


def _multiple(value: float, of: float, field: str, of_name: str) -> int:
    n = int(round(value / of))
    if n < 1 or abs(n * of - value) > 1e-9 * max(value, of):
        raise InputError(field, value, f"must be a multiple of {of_name} = {of:g}")
    return n


@dataclasses.dataclass(frozen=True)
class MPCSettings:
    """Receding-horizon settings.

    Attributes:
        horizon: length of every plan (s), at most T, a multiple of control_dt (default HORIZON).
        replan_interval: time between plans (s), a multiple of dt and of control_dt, at most the
            horizon (default REPLAN_INTERVAL).
        iterations: optimizer iterations per plan, >= 1 (default ITERATIONS): real-time
            iterations, each plan warm-started from the shifted last one.
        control_dt: spacing of the plans' control samples (default: the largest multiple of dt
            that is at most CONTROL_DT = 50 ms and divides the re-plan interval).
        open_loop_iterations: L-BFGS iterations of the open-loop baseline (default: iterations x
            the number of plans, the closed loop's total).
        method: the optimizer of the plans and of the open loop (``optimize_control``'s method;
            default "lbfgs").
        plan_nodes: links of the planning arm, MIN_PLAN_NODES <= plan_nodes <= N (default
            min(PLAN_NODES, N); N for an arm controlled on isolated points, which has no grid
            transfer): the model's profiles on a coarser grid (``ArmParams.with_nodes``), the
            plant's state restricted to it, its plan prolonged to the plant's joints.
    """

    horizon: float = HORIZON
    replan_interval: float = REPLAN_INTERVAL
    iterations: int = ITERATIONS
    control_dt: float | None = None
    open_loop_iterations: int | None = None
    method: str = "lbfgs"
    plan_nodes: int | None = None

    def resolved(self, T: float, dt: float, prefix: str = "", nodes: int | None = None) -> "MPCSettings":
        """Checked against T, dt and the plant's N (``nodes``), with the defaults filled in
        (InputError names ``prefix + field``)."""
        horizon = _positive(self.horizon, prefix + "horizon")
        replan = _positive(self.replan_interval, prefix + "replan_interval")
        if horizon > T * (1 + 1e-12):
            raise InputError(prefix + "horizon", self.horizon, f"longer than T = {T:g}")
        if replan > horizon * (1 + 1e-12):
            raise InputError(prefix + "replan_interval", self.replan_interval, f"longer than the horizon {horizon:g}")
        n_replan = _multiple(replan, dt, prefix + "replan_interval", "dt")
        if self.control_dt is None:
            ratio = max(1, min(n_replan, int(CONTROL_DT / dt + 1e-9)))
            while n_replan % ratio:
                ratio -= 1
            control_dt = ratio * dt
        else:
            control_dt = _positive(self.control_dt, prefix + "control_dt")
            _multiple(control_dt, dt, prefix + "control_dt", "dt")
            _multiple(replan, control_dt, prefix + "replan_interval", f"{prefix}control_dt")
        _multiple(horizon, control_dt, prefix + "horizon", f"{prefix}control_dt")
        _multiple(T, control_dt, "T", f"{prefix}control_dt")
        for name, least in (("iterations", 1), ("open_loop_iterations", 0)):
            v = getattr(self, name)
            if v is None and name == "open_loop_iterations":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
                raise InputError(prefix + name, v, f"must be an integer >= {least}")
        plan_nodes = self.plan_nodes
        if plan_nodes is None:
            plan_nodes = None if nodes is None else min(PLAN_NODES, int(nodes))
        elif isinstance(plan_nodes, bool) or not isinstance(plan_nodes, (int, np.integer)):
            raise InputError(prefix + "plan_nodes", plan_nodes, "expected an integer number of links")
        elif plan_nodes < MIN_PLAN_NODES or (nodes is not None and plan_nodes > nodes):
            raise InputError(prefix + "plan_nodes", plan_nodes,
                             f"need {MIN_PLAN_NODES} <= plan_nodes <= nodes" + (f" = {nodes}" if nodes else ""))
        from warp_softarm.control.optimize import Method

        if self.method not in [m.value for m in Method]:
            raise InputError(prefix + "method", self.method, f"expected one of {[m.value for m in Method]}")
        plans = len(self.plan_times(T, replan))
        ol = self.iterations * plans if self.open_loop_iterations is None else self.open_loop_iterations
        return MPCSettings(horizon, replan, int(self.iterations), control_dt, int(ol), self.method,
                           None if plan_nodes is None else int(plan_nodes))

    @staticmethod
    def plan_times(T: float, replan: float) -> np.ndarray:
        """Start times t_k of the plans: 0, R, 2R, ... below T."""
        return np.arange(int(math.ceil(T / replan - 1e-9))) * replan


@dataclasses.dataclass(frozen=True)
class TargetMotion:
    """q*(t) = q*_0 + by * clip((t - t0) / (t1 - t0), 0, 1) (t1 = t0: a jump at t0)."""

    by: tuple[float, float]
    t0: float
    t1: float

    def offset(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        if self.t1 > self.t0:
            w = np.clip((t - self.t0) / (self.t1 - self.t0), 0.0, 1.0)
        else:
            w = (t >= self.t0).astype(np.float64)
        return w[..., None] * np.asarray(self.by, dtype=np.float64)


@dataclasses.dataclass(frozen=True)
class Impulse:
    """A velocity kick dv (2,) on the joints with s in [s[0], s[1]] at time t (an output time)."""

    t: float
    s: tuple[float, float]
    dv: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Load:
    """A force (2,) on every joint with s in [s[0], s[1]] during [t[0], t[1]) (output times)."""

    t: tuple[float, float]
    s: tuple[float, float]
    force: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class Scenario:
    """The disturbances of one plant instance (all optional; the default is the nominal plant)."""

    target_motion: TargetMotion | None = None
    impulse: Impulse | None = None
    load: Load | None = None
    eps_scale: float = 1.0
    mu_scale: float = 1.0
    rho_scale: float = 1.0

    def label(self) -> str:
        """A short description, e.g. "target motion + impulse" or "nominal"."""
        parts = [name.replace("_", " ") for name in ("target_motion", "impulse", "load") if getattr(self, name)]
        parts += [f"{k} x{getattr(self, k + '_scale'):g}" for k in ("eps", "mu", "rho") if getattr(self, k + "_scale") != 1]
        return " + ".join(parts) or "nominal"

    def plant_params(self, p: ArmParams) -> ArmParams:
        scales = {k: getattr(self, f"{k}_scale") for k in ("eps", "mu", "rho")}
        scales = {k: float(v) for k, v in scales.items() if v != 1.0}
        return p.rescaled(**scales) if scales else p


@dataclasses.dataclass
class PlantRun:
    """What the plant did, frame by frame (Trajectory-like: the recording helpers read it).

    Attributes: t (F,); q (F, B, N+1, 2); tip, target (F, B, 2) (target: q*(t) of each scenario);
    J_q (F, B) = |tip - q*(t)|^2; J_u (F, B) = int u^2 ds of the applied control (the control
    effort); J_v (F, B) kinetic energy; max_constraint_error.
    """

    t: np.ndarray
    q: np.ndarray
    tip: np.ndarray
    target: np.ndarray
    J_q: np.ndarray
    J_u: np.ndarray
    J_v: np.ndarray
    max_constraint_error: float = 0.0

    @property
    def tracking_error(self) -> np.ndarray:
        """|tip - q*(t)| (F, B)."""
        return np.linalg.norm(self.tip - self.target, axis=-1)

    def parts(self, weights: Weights) -> Parts:
        """J's parts with the simulation's quadrature (trapezoid over the frames)."""
        int_jq = np.trapezoid(self.J_q, self.t, axis=0)
        int_ju = np.trapezoid(self.J_u, self.t, axis=0)
        jv = self.J_v[-1].copy()
        a = weights
        return Parts(int_jq, int_ju, jv, a.distance * int_jq + a.control * int_ju + a.kinetic * jv)

    def integrated_distance(self) -> np.ndarray:
        """int_0^T |tip - q*(t)| dt per scenario (B,)."""
        return np.trapezoid(self.tracking_error, self.t, axis=0)


class Plant:
    """B disturbed arms (one :class:`Scenario` each) in one Rollout, advanced one output interval at a time.

    Args:
        params: the nominal ArmParams (one, or a list of B); each scenario rescales its own.
        scenarios: B Scenarios.
        targets: (2,) or (B, 2) initial targets q*_0.
        dt: output interval; substeps: internal steps per interval (default: the control step
            rule of the plant's own parameters, ``control_substeps``).
        q0: (B, N+1, 2) initial positions, at rest (default: the straight shape).
    """

    def __init__(self, params: ArmParams | Sequence[ArmParams], scenarios: Sequence[Scenario], *, targets, dt: float,
                 substeps: int | None = None, q0=None, precision="float64", device: str = "cpu"):
        from warp_softarm.control.kernels.taped_step import taped_step

        plist = [params] if isinstance(params, ArmParams) else list(params)
        self.scenarios = list(scenarios)
        B = self.batch = len(self.scenarios)
        if B < 1:
            raise InputError("scenarios", scenarios, "need at least one scenario")
        if len(plist) not in (1, B):
            raise InputError("params", len(plist), f"expected 1 or B = {B} ArmParams")
        self.params = [sc.plant_params(plist[i % len(plist)]) for i, sc in enumerate(self.scenarios)]
        self.targets0 = np.broadcast_to(np.asarray(targets, dtype=np.float64).reshape(-1, 2), (B, 2)).copy()
        self.dt = float(dt)
        self.substeps = int(substeps or control_substeps(dt, self.params))
        self.model = build_model(self.params, precision=precision, device=device)
        n1 = self.params[0].nodes + 1
        self.s = self.params[0].s
        self.inv_mass = np.stack([joint_table(p)["inv_mass"] for p in self.params])  # (B, N+1), 0 at the clamp
        self._tabulate_disturbances()
        q0 = initial_positions(self.params[0], B, None) if q0 is None else np.broadcast_to(q0, (B, n1, 2)).copy()
        self.rollout = Rollout(self.model, TabulatedControl(np.zeros(1), np.zeros((1, 1, n1))), q0,
                               targets=self.targets0, dt=dt, substeps=self.substeps, max_newton=MAX_NEWTON)
        self._project = taped_step(self.model.precision).project_velocities
        T = self.rollout.types
        self._scratch = {k: wp.zeros((B, n1), dtype=T.real, device=device) for k in ("cp", "dp", "mu")}
        self._v_in = wp.zeros((B, n1), dtype=T.vec2, device=device)
        self._frames: list = []
        self.frame = 0
        self._record(self.rollout.measure())

    # ---------------------------------------------------------------- control and disturbances
    def _tabulate_disturbances(self) -> None:
        """The scenarios as per-instance arrays (the per-frame work is then vectorized over B)."""
        B, s, nan = self.batch, self.s, np.nan

        def joints(rng):  # joints with s in [a, b] (none for None), never the clamp
            if rng is None:
                return np.zeros(s.size, dtype=bool)
            return (s >= rng[0] - 1e-12) & (s <= rng[1] + 1e-12) & (np.arange(s.size) > 0)

        sc = self.scenarios
        tm = [x.target_motion for x in sc]
        self._motion = {"by": np.array([m.by if m else (0.0, 0.0) for m in tm], dtype=np.float64).reshape(B, 2),
                        "t0": np.array([m.t0 if m else 0.0 for m in tm]),  # none: by = 0
                        "t1": np.array([m.t1 if m else 0.0 for m in tm])}
        imp = [x.impulse for x in sc]
        self._impulse = {"t": np.array([i.t if i else nan for i in imp]),
                         "on": np.stack([joints(i.s if i else None) for i in imp]),
                         "dv": np.array([i.dv if i else (0.0, 0.0) for i in imp], dtype=np.float64).reshape(B, 2)}
        ld = [x.load for x in sc]
        self._load = {"t0": np.array([x.t[0] if x else np.inf for x in ld]),
                      "t1": np.array([x.t[1] if x else np.inf for x in ld]),
                      "on": np.stack([joints(x.s if x else None) for x in ld]),
                      "force": np.array([x.force if x else (0.0, 0.0) for x in ld], dtype=np.float64).reshape(B, 2)}

    def set_control(self, times, values) -> None:
        """Apply u (B or 1, M, N+1) sampled at absolute times (M,) from now on (linear in t, held
        outside); the forces of the current state are re-evaluated with it."""
        ro, T, m = self.rollout, self.rollout.types, self.model
        ro.u_values = wp.array(np.ascontiguousarray(values, dtype=T.np_dtype), dtype=T.real, device=m.device)
        ro.u_times = wp.array(np.ascontiguousarray(times, dtype=T.np_dtype), dtype=T.real, device=m.device)
        wp.launch(ro.kernels.initialize_forces, dim=ro.batch,
                  inputs=[m.joint, T.real(m.link_length), m.nodes, ro.u_values, ro.u_times, T.real(ro.time),
                          ro.state.q], outputs=[ro.target, ro.force], device=m.device)
        # the frame's observables (J_u) read the control now applied
        if self.frame == 0:
            self._frames[-1] = self._observe(ro.measure())

    def target_at(self, t) -> np.ndarray:
        """q*(t) of every scenario (B, 2)."""
        m = self._motion
        w = np.where(m["t1"] > m["t0"], np.clip((t - m["t0"]) / np.maximum(m["t1"] - m["t0"], 1e-300), 0.0, 1.0),
                     (t >= m["t0"]).astype(np.float64))
        return self.targets0 + w[:, None] * m["by"]

    def _kick(self, t: float) -> None:
        """The velocity increments of impulses at t and loads active on [t, t + dt), then the projection."""
        tol = 1e-9 * self.dt
        imp, load = self._impulse, self._load
        now = np.abs(imp["t"] - t) <= tol
        active = (load["t0"] - tol <= t) & (t < load["t1"] - tol)
        if not (now.any() or active.any()):
            return
        dv = (now[:, None, None] * imp["on"][..., None] * imp["dv"][:, None, :]
              + active[:, None, None] * load["on"][..., None] * load["force"][:, None, :]
              * (self.dt * self.inv_mass)[..., None])
        if not dv.any():
            return
        ro, T, m = self.rollout, self.rollout.types, self.model
        _, v = ro.state.numpy()
        wp.copy(self._v_in, wp.array(np.ascontiguousarray(v + dv, dtype=T.np_dtype), dtype=T.vec2, device=m.device))
        sc = self._scratch
        wp.launch(self._project, dim=ro.batch, inputs=[m.joint, T.real(m.link_length), m.nodes, ro.state.q, self._v_in,
                                                       sc["cp"], sc["dp"]], outputs=[ro.state.qd, sc["mu"]],
                  device=m.device)

    # ---------------------------------------------------------------- stepping
    @property
    def time(self) -> float:
        return self.frame * self.dt

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The measured state (q, v), (B, N+1, 2) each (copies)."""
        q, v = self.rollout.state.numpy()
        return np.array(q), np.array(v)

    def advance(self, intervals: int = 1) -> None:
        """Advance by ``intervals`` output intervals, the disturbances applied at every output time."""
        for _ in range(int(intervals)):
            self._kick(self.time)
            self.rollout.advance(1)
            self.rollout.check()
            self.frame += 1
            self._record(self.rollout.measure())

    def _observe(self, obs) -> dict:
        # copies: on the CPU device .numpy() is a view of the device rows, which the next step overwrites
        q = np.array(self.rollout.state.numpy()[0])
        tip = np.array(obs["tip"])
        tgt = self.target_at(self.time)
        return {"q": q, "tip": tip, "target": tgt, "J_q": np.sum((tip - tgt) ** 2, axis=-1),
                "J_u": np.array(obs["J_u"]), "J_v": np.array(obs["J_v"])}

    def _record(self, obs) -> None:
        self._frames.append(self._observe(obs))

    def run(self) -> PlantRun:
        """The frames so far."""
        fr = self._frames
        stack = {k: np.stack([f[k] for f in fr]) for k in ("q", "tip", "target", "J_q", "J_u", "J_v")}
        return PlantRun(t=np.arange(len(fr)) * self.dt, **stack,
                        max_constraint_error=float(np.max(self.rollout.constraint_error.numpy())))


@dataclasses.dataclass
class Plan:
    """One re-plan: start time, its control grid (absolute times), the control applied to the plant
    (u, on the plant's joints: the plan prolonged), its result; u_plan: the plan on the planning
    arm's joints; predicted: {"t", "q", "tip"} of the planning arm (record_plans)."""

    t: float
    times: np.ndarray
    u: np.ndarray
    predicted_J: np.ndarray
    iterations: np.ndarray
    seconds: float
    predicted: dict | None = None
    u_plan: np.ndarray | None = None


@dataclasses.dataclass
class MPCResult:
    """Closed loop and open-loop baseline on the same disturbed plants.

    Attributes:
        closed, open: PlantRun of the closed loop and of the open-loop optimum.
        closed_parts, open_parts: Parts (per scenario) on the plants.
        plans: the Plans of the closed loop.
        open_result: ControlResult of the open-loop optimization (one row per distinct initial
            target: scenarios that share it share the optimization).
        open_u: (B, M, N+1) the open-loop control of every scenario, on open_control_times (M,).
        replan_seconds: (K,) wall time of every plan (restriction of the measured state, objective,
            optimization, prolongation).
        closed_loop_seconds: wall time of the closed loop (plans + plant; not the open-loop
            baseline, nor the recording's predictions or the callback).
        real_time_factor: T / closed_loop_seconds, simulated seconds per wall second of the closed
            loop (all B scenarios at once).
        settings: the resolved MPCSettings; substeps: of the plans' model; plan_params: the
            planning arm's ArmParams (one per model instance); plan_integrator: the plans' integrator.
        replan_cpu_seconds, closed_loop_cpu_seconds: the same as CPU seconds of this process
            (time.process_time; a Warp CPU launch runs on one thread, so one core; steadier than
            wall time on a shared machine).
    """

    closed: PlantRun
    open: PlantRun
    closed_parts: Parts
    open_parts: Parts
    plans: list
    open_result: ControlResult
    open_u: np.ndarray
    open_control_times: np.ndarray
    replan_seconds: np.ndarray
    closed_loop_seconds: float
    real_time_factor: float
    settings: MPCSettings
    substeps: int
    plan_params: list = dataclasses.field(default_factory=list)
    plan_integrator: str = "explicit"
    #: the plans' adaptive implicit steps (None: the fixed step)
    plan_rtol: float | None = None
    replan_cpu_seconds: np.ndarray | None = None
    closed_loop_cpu_seconds: float | None = None

    @property
    def plan_nodes(self) -> int:
        return self.settings.plan_nodes

    @property
    def median_replan_seconds(self) -> float:
        return float(statistics.median(self.replan_seconds)) if len(self.replan_seconds) else 0.0

    def applied_control(self, times=None) -> np.ndarray:
        """The control the closed loop applied, (B, F, N+1) at ``times`` (default the frames): the
        plan of [t_k, t_k+1] on (t_k, t_k+1] (the frame at a re-plan time shows the plan that ends
        there, as the plant's J_u does; t = 0 the first plan)."""
        t = self.closed.t if times is None else np.asarray(times, dtype=np.float64)
        starts = np.array([p.t for p in self.plans])
        which = np.clip(np.searchsorted(starts, t - 1e-9 * self.closed.t[1], side="left") - 1, 0, len(starts) - 1)
        plan0 = self.plans[0]
        out = np.zeros((plan0.u.shape[0], t.size, plan0.u.shape[2]))
        for k, plan in enumerate(self.plans):
            sel = which == k
            if sel.any():
                lo = np.clip(np.searchsorted(plan.times, t[sel], side="right") - 1, 0, max(plan.times.size - 2, 0))
                hi = np.minimum(lo + 1, plan.times.size - 1)
                span = np.where(hi > lo, plan.times[hi] - plan.times[lo], 1.0)
                w = np.clip((t[sel] - plan.times[lo]) / span, 0.0, 1.0)[None, :, None]
                out[:, sel] = (1 - w) * plan.u[:, lo] + w * plan.u[:, hi]
        return out


def _shifted(u: np.ndarray, shift: int, samples: int) -> np.ndarray:
    """The previous plan from sample ``shift`` on, ``samples`` long, its last sample held."""
    rest = u[:, shift:]
    if rest.shape[1] >= samples:
        return rest[:, :samples].copy()
    hold = np.repeat(rest[:, -1:], samples - rest.shape[1], axis=1)
    return np.concatenate([rest, hold], axis=1)


def predict(obj: DynamicObjective, u: np.ndarray, stride: int = 1) -> dict:
    """The model's prediction of a plan u on ``obj``'s grid from ``obj``'s initial state (every
    ``stride``-th frame): t (F,) from 0, q (F, B, N+1, 2), tip (F, B, 2)."""
    if obj.integrator == "implicit":
        from warp_softarm.dynamics.implicit import ImplicitRollout

        ro = ImplicitRollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt, substeps=obj.substeps,
                             rtol=obj.rtol)
    else:
        ro = Rollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt, substeps=obj.substeps,
                     max_newton=obj.newton_iterations)
    wp.copy(ro.state.qd, obj._wp(obj.v0, ro.types.vec2))
    qs, ts = [np.array(ro.state.numpy()[0])], [0.0]
    done = 0
    while done < obj.n_intervals:
        k = min(stride, obj.n_intervals - done)
        ro.advance(k)
        done += k
        qs.append(np.array(ro.state.numpy()[0]))
        ts.append(done * obj.dt)
    q = np.stack(qs)
    return {"t": np.asarray(ts), "q": q, "tip": q[:, :, -1]}


def plan_step(obj: DynamicObjective, warm: np.ndarray, settings: MPCSettings) -> ControlResult:
    """One re-plan's optimization: ``settings.iterations`` iterations of ``settings.method`` from the
    warm start (the one place the plans call an optimizer: swap it here)."""
    return optimize_control(obj, warm, method=settings.method, max_iterations=settings.iterations)


def _transfers(source: Sequence[ArmParams], target: Sequence[ArmParams]) -> np.ndarray:
    """(P, N_t+1, N_s+1) control_transfer of each model instance (P = len(source))."""
    return np.stack([control_transfer(a, b) for a, b in zip(source, target)])


def _apply(M: np.ndarray, u: np.ndarray) -> np.ndarray:
    """u (B, M, N_s+1) through the transfer of instance b % P."""
    P = M.shape[0]
    return np.einsum("bij,bmj->bmi", M[np.arange(u.shape[0]) % P], u)


def run_mpc(params: ArmParams | Sequence[ArmParams], scenarios: Sequence[Scenario], *, targets, T: float, dt: float,
            tau: float = 1e-4, weights: Weights | None = None, settings: MPCSettings = MPCSettings(),
            substeps: int | None = None, u0=None, start: str = "rest", device: str = "cpu", callback=None,
            record_plans: bool = False, plan_stride: int = 10, settings_prefix: str = "",
            integrator: str = "explicit", rtol: float | None = None) -> MPCResult:
    """The closed loop and the open-loop baseline on B = len(scenarios) disturbed plants (module docstring).

    Args:
        params: the model's (nominal) ArmParams, one or B.
        targets: (2,) or (B, 2) initial targets q*_0.
        substeps: internal steps per output interval of the plants and of the open-loop model
            (default: their step rules); of the plans too when they plan on the plant's grid
            (plan_nodes = N), else the planning arm's own rule.
        u0: start of the first plan and of the open loop, (B, N+1) time-constant (default: the
            static optimal control of q*_0, ``solve_reach``).
        start: the state at t = 0 of the plants and of the open-loop problem: "rest" (at rest,
            straight, as the paper's dynamic Test 2) or "hold" (at rest in the static optimal
            shape of q*_0, which u0 holds: the arm already at the target when it starts to move).
        callback: called after every plan with a dict (k, t, seconds, predicted_J, iterations).
        record_plans: keep the planning arm's predicted trajectory of every plan (Plan.predicted).
        integrator: the plans' (their DynamicObjective(integrator=...) and predictions) and the open
            loop's: "explicit" (at the planning arm's stability step) or "implicit" (at its accuracy
            step); the plants stay the explicit RATTLE simulation.
        rtol: the implicit plans' adaptive steps (DynamicObjective(rtol=...): the fused adjoint through each
            rollout's accepted step sequence; their predictions and the open loop's too); None: the
            fixed step.
    """
    for name, v in (("T", T), ("dt", dt), ("tau", tau)):
        _positive(v, name)
    if start not in STARTS:
        raise InputError(settings_prefix + "start", start, f"expected one of {', '.join(map(repr, STARTS))}")
    plist = [params] if isinstance(params, ArmParams) else list(params)
    if settings.plan_nodes is None and any(p.controlled_points for p in plist):
        # a control on isolated points has no grid transfer: the default plans on the plant's grid
        settings = dataclasses.replace(settings, plan_nodes=plist[0].nodes)
    st = settings.resolved(T, dt, settings_prefix, nodes=plist[0].nodes)
    B = len(scenarios)
    tgt0 = np.broadcast_to(np.asarray(targets, dtype=np.float64).reshape(-1, 2), (B, 2)).copy()
    weights = weights or Weights.paper(tau)
    common = dict(dt=dt, tau=tau, weights=weights, control_dt=st.control_dt, device=device, integrator=integrator,
                  rtol=rtol)
    coarse = st.plan_nodes != plist[0].nodes
    if coarse:
        try:
            pplist = [p.with_nodes(st.plan_nodes) for p in plist]
            to_plant, to_plan = _transfers(pplist, plist), _transfers(plist, pplist)
        except InputError as err:
            raise InputError(settings_prefix + "plan_nodes", st.plan_nodes, err.reason) from None
    else:
        pplist = plist

    def step_rule(models, given):
        if integrator == "implicit":
            from warp_softarm.physics.table import choose_substeps, estimate_accurate_step

            return int(given or choose_substeps(dt, estimate_accurate_step(models)))
        return int(given or control_substeps(dt, models))

    sub_full = step_rule(plist, substeps)
    sub = step_rule(pplist, None if coarse else substeps)
    # the open-loop optimum of the initial target over [0, T] from rest: it does not depend on the
    # disturbances, so scenarios that share the model and q*_0 share one optimization
    if len(plist) == 1:
        uniq, inverse = np.unique(tgt0, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
    else:
        uniq, inverse = tgt0, np.arange(B)
    q_start = None
    if u0 is None or start == "hold":
        from warp_softarm.statics.reach import solve_reach

        static = solve_reach(plist if len(plist) > 1 else plist[0], uniq, tau=tau, abandon=False, device=device)
        u0 = static.u if u0 is None else u0
        q_start = static.q if start == "hold" else None
    u0 = np.asarray(u0, dtype=np.float64)
    if u0.ndim == 1 or u0.shape[0] != len(uniq):  # per scenario (or shared) -> per distinct open-loop problem
        u0 = np.broadcast_to(u0, (B, plist[0].nodes + 1))[np.unique(inverse, return_index=True)[1]]
    rest = None if q_start is None else (q_start, np.zeros_like(q_start))
    full = DynamicObjective(plist, uniq, T=T, substeps=sub_full, batch=len(uniq), initial_state=rest, **common)
    u_start = full.constant_control(u0)
    if substeps is None:  # the implicit model's fixed step: finer where its Newton solve fails (with_converging_step)
        full = full.with_converging_step(u_start)
        if not coarse:
            sub = full.substeps
    open_res = optimize_control(full, u_start, method=st.method, max_iterations=st.open_loop_iterations)
    q_plant = None if q_start is None else q_start[inverse]
    plant_open = Plant(plist, scenarios, targets=tgt0, dt=dt, substeps=substeps, q0=q_plant, device=device)
    plant_open.set_control(full.control_times, open_res.u[inverse])
    plant_open.advance(full.n_intervals)

    # the closed loop
    plant = Plant(plist, scenarios, targets=tgt0, dt=dt, substeps=substeps, q0=q_plant, device=device)
    n_total = full.n_intervals
    replan_intervals = int(round(st.replan_interval / dt))
    shift = int(round(st.replan_interval / st.control_dt))
    plans, seconds, cpu = [], [], []
    u_prev = u_start[inverse]
    if coarse:
        u_prev = _apply(to_plan, u_prev)
    n_plans = len(st.plan_times(T, st.replan_interval))
    outside, outside_cpu = 0.0, 0.0  # time inside the loop that is not the loop's: recording predictions, callback
    t_loop, c_loop = time.perf_counter(), time.process_time()
    for k, t_k in enumerate(st.plan_times(T, st.replan_interval)):
        t0, c0 = time.perf_counter(), time.process_time()
        horizon = min(st.horizon, T - t_k)
        q, v = plant.state()
        target = plant.target_at(t_k)
        if coarse:
            q, v = restrict_state(q, v, st.plan_nodes)
        obj = DynamicObjective(pplist, target, T=horizon, substeps=sub, batch=B, initial_state=(q, v),
                               **common)
        warm = u_prev[:, :obj.control_times.size] if k == 0 else _shifted(u_prev, shift, obj.control_times.size)
        if substeps is None or coarse:
            obj = obj.with_converging_step(warm)
        res = plan_step(obj, warm, st)
        times = t_k + obj.control_times
        u_applied = _apply(to_plant, res.u) if coarse else res.u
        plant.set_control(times, u_applied)
        seconds.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        plan = Plan(float(t_k), times, u_applied, res.parts.total_J, res.iterations, seconds[-1],
                    u_plan=res.u if coarse else None)
        t_out, c_out = time.perf_counter(), time.process_time()
        if record_plans:
            pred = predict(obj, res.u, plan_stride)
            pred["t"] = pred["t"] + t_k
            plan.predicted = pred
        plans.append(plan)
        if callback:
            callback({"k": k, "t": float(t_k), "seconds": seconds[-1], "predicted_J": res.parts.total_J.tolist(),
                      "iterations": res.iterations.tolist(), "plans": n_plans})
        outside += time.perf_counter() - t_out
        outside_cpu += time.process_time() - c_out
        plant.advance(min(replan_intervals, n_total - plant.frame))
        u_prev = res.u
    loop_seconds = time.perf_counter() - t_loop - outside
    loop_cpu = time.process_time() - c_loop - outside_cpu
    closed, opened = plant.run(), plant_open.run()
    return MPCResult(closed=closed, open=opened, closed_parts=closed.parts(weights), open_parts=opened.parts(weights),
                     plans=plans, open_result=open_res, open_u=open_res.u[inverse], open_control_times=full.control_times,
                     replan_seconds=np.asarray(seconds), closed_loop_seconds=loop_seconds,
                     replan_cpu_seconds=np.asarray(cpu), closed_loop_cpu_seconds=loop_cpu,
                     real_time_factor=T / loop_seconds if loop_seconds > 0 else math.inf, settings=st, substeps=sub,
                     plan_params=pplist, plan_integrator=integrator, plan_rtol=rtol)
