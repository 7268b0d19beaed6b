"""Dynamic optimal reachability (paper Sec. 3.2): optimizers over u(s, t), batched over instances.

    minimize J(u) (warp_softarm.control.adjoint)  subject to |u| <= 1 (unless the curvature bound is
    dropped), u = 0 where mu = 0 (no effect, no cost) and at the tip joint.

Both methods work in the L2(s, t) metric of the control (``DynamicObjective.metric``: time
weight x ds weight of every control value), so that a unit step on J's control term is a Newton
step and the iteration counts do not depend on N or the control grid:

* ``"pg"``: the paper's projected gradient method u <- P(u - alpha M^-1 grad J), with an
  Armijo backtracking line search (alpha grows by 2 after an accepted first trial).
* ``"lbfgs"``: projected L-BFGS (two-loop recursion in the metric on the free variables, the
  ones not held at a bound by the gradient), projected Armijo backtracking from alpha = 1,
  falling back to the projected gradient step when the quasi-Newton direction is not descent.

Every instance of the batch has its own step sizes, history and stopping decision; the trial
controls of all instances are evaluated in one batched rollout. Accepted steps satisfy Armijo,
so J decreases monotonically.

Stopping is on stationarity: the projected gradient g_P (the metric gradient M^-1 g with the
components that push a control at a bound outward set to zero) measured in the metric,
``stationarity = ||g_P||_M / ||g_P(u0)||_M``. An instance has converged when its stationarity
is at most ``gtol`` (default ``GTOL``). It also stops, not converged, when the line search fails
or after ``max_iterations``; ``ftol`` (off by default) adds a stop on a relative decrease of J
below ftol in one iteration, which is reported as stalled, not converged. A log of J, its three
parts and the stationarity per iteration is returned.

Public API::

    optimize_control(objective, u0, *, method="lbfgs", max_iterations=MAX_ITERATIONS, gtol=GTOL,
                     ftol=0.0, memory=LBFGS_MEMORY, callback=None) -> ControlResult
"""

from __future__ import annotations

import dataclasses
import enum
import time

import numpy as np

from warp_softarm.control.adjoint import DynamicObjective, Parts, Weights  # noqa: F401  (re-exported)
from warp_softarm.errors import InputError
from warp_softarm.model.solution import Solution

ARMIJO_C1 = 1e-4
MAX_BACKTRACKS = 12
#: Stationarity tolerance: the projected gradient's metric norm relative to its start.
GTOL = 1e-3
MAX_ITERATIONS = 100
#: L-BFGS pairs kept. On the paper's dynamic Test 2, 30 pairs reach J = 151.0 in 50 iterations and
#: 146.9 in 120, where 8 pairs are at 163.1 after 140 (docs/control.md).
LBFGS_MEMORY = 30


class Method(str, enum.Enum):
    PG = "pg"
    LBFGS = "lbfgs"


@dataclasses.dataclass
class ControlResult(Solution):
    """Optimized controls of a batch (a :class:`~warp_softarm.model.solution.Solution`: ``len``,
    ``to_dict()`` / ``to_dataframe()`` of the per-instance scalars, ``row(i)``, ``take(rows)``).

    Attributes:
        u: (B, M, N+1) optimal controls on ``objective.control_times``.
        parts: Parts of the final control (per arm).
        initial: Parts of the initial control.
        iterations: (B,) accepted iterations per instance.
        converged: (B,) stationarity <= gtol at the returned control.
        reason: per instance, why it stopped: "stationary", "line search failed",
            "max_iterations" or "relative decrease" (only with ftol > 0).
        stationarity: (B,) final ||g_P||_M relative to its value at u0 (module docstring).
        projected_gradient: (B,) final ||g_P||_M (absolute).
        gtol: the stationarity tolerance used.
        log: one dict per iteration: J, int_Jq, int_Ju, Jv_final, stationarity, step (each (B,) lists).
        gradients: number of gradient evaluations; forwards: number of extra rollouts.
        wall_seconds: time of the optimization.
        method: "pg" or "lbfgs".
    """

    u: np.ndarray
    parts: Parts
    initial: Parts
    iterations: np.ndarray
    converged: np.ndarray
    reason: list
    stationarity: np.ndarray
    projected_gradient: np.ndarray
    gtol: float
    log: list
    gradients: int
    forwards: int
    wall_seconds: float
    method: str

    _shared = frozenset({"log", "gradients", "forwards", "wall_seconds", "method", "gtol"})
    _batch_field = "iterations"

    def _derived_scalars(self):
        p = self.parts
        return {"total_J": p.total_J, "int_Jq": p.int_Jq, "int_Ju": p.int_Ju, "Jv_final": p.Jv_final,
                "initial_total_J": self.initial.total_J}


def _dot(a, b, m):
    """Per-arm metric inner product sum m a b over (M, N+1)."""
    return np.sum(m * a * b, axis=(1, 2))


def optimize_control(objective: DynamicObjective, u0, *, method="lbfgs", max_iterations: int = MAX_ITERATIONS,
                     gtol: float = GTOL, ftol: float = 0.0, memory: int = LBFGS_MEMORY,
                     callback=None) -> ControlResult:
    """Minimize J from ``u0`` (B, M, N+1) or (B, N+1) (time-constant, e.g. the static optimum)."""
    try:
        method = Method(method.value if isinstance(method, Method) else str(method))
    except ValueError:
        raise InputError("method", method, "expected 'pg' or 'lbfgs'") from None
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
        raise InputError("max_iterations", max_iterations, "must be a non-negative integer")
    for name, v in (("gtol", gtol), ("ftol", ftol)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v < 0:
            raise InputError(name, v, "must be a non-negative number")
    obj = objective
    t_start = time.perf_counter()
    u0 = np.asarray(u0, dtype=np.float64)
    u = obj.constant_control(u0) if u0.ndim == 2 else obj.check_control(u0)
    mask = obj.control_mask[:, None, :]
    bound = obj.u_bound[:, None, None]
    u = np.clip(u, -bound, bound) * mask
    M = obj.metric()
    Minv = 1.0 / M
    B = obj.batch

    def project(x):
        return np.clip(x, -bound, bound) * mask

    def projected_gradient(x, g):
        # ||g_P||_M: the metric gradient without the components that push a bounded control outward
        free = ~(((x <= -bound) & (g > 0)) | ((x >= bound) & (g < 0))) & mask
        gp = Minv * g * free
        return np.sqrt(np.maximum(_dot(gp, gp, M), 0.0))

    parts, g = obj.gradient(u)
    n_grad, n_fwd = 1, 0
    initial = parts
    J = parts.total_J.copy()
    res0 = projected_gradient(u, g)
    res = res0.copy()
    active = np.ones(B, dtype=bool)
    reason = ["max_iterations"] * B
    iterations = np.zeros(B, dtype=int)
    # first step: change u by at most 0.1 (sup norm); later steps start from the last accepted one
    alpha_pg = np.minimum(1.0, 0.1 / np.maximum(np.max(np.abs(Minv * g), axis=(1, 2)), 1e-300))
    S, Y = [[] for _ in range(B)], [[] for _ in range(B)]
    log = [_log_row(0, parts, res / np.maximum(res0, 1e-300), np.zeros(B))]
    if callback:
        callback(log[-1])
    zero_res = res0 <= 0
    for b in np.flatnonzero(zero_res):
        active[b], reason[b] = False, "stationary"
    for it in range(1, max_iterations + 1):
        if not active.any():
            break
        # search directions (metric gradient d = -M^-1 g on the free set, or L-BFGS)
        free = ~(((u <= -bound) & (g > 0)) | ((u >= bound) & (g < 0))) & mask
        pgrad = Minv * g
        direction = -pgrad * free
        alpha0 = alpha_pg.copy()
        quasi_newton = np.zeros(B, dtype=bool)
        if method is Method.LBFGS:
            for b in np.flatnonzero(active):
                if S[b]:
                    d = -_two_loop(pgrad[b] * free[b], S[b], Y[b], M[b], free[b])
                    if np.sum(M[b] * d * pgrad[b]) < 0:
                        direction[b] = d
                        alpha0[b] = 1.0
                        quasi_newton[b] = True
        alpha = alpha0.copy()
        accepted = ~active
        u_new, parts_new = u.copy(), parts
        new_J = J.copy()
        for bt in range(MAX_BACKTRACKS + 1):
            trial = project(u + alpha[:, None, None] * direction)
            trial[accepted] = u_new[accepted]
            p = obj.forward(trial, allow_divergence=True)
            n_fwd += 1
            decrease = np.sum(g * (trial - u), axis=(1, 2))
            ok = (p.total_J <= J + ARMIJO_C1 * decrease) & (decrease < 0) & ~accepted & np.isfinite(p.total_J)
            for b in np.flatnonzero(ok):
                u_new[b] = trial[b]
                new_J[b] = p.total_J[b]
            accepted = accepted | ok
            if accepted.all():
                break
            alpha = np.where(accepted, alpha, 0.5 * alpha)
        failed = active & ~np.array([np.any(u_new[b] != u[b]) for b in range(B)])
        for b in np.flatnonzero(failed):
            if method is Method.LBFGS and S[b]:
                # restart from the projected gradient step next iteration, from the last gradient
                # step length (the failed quasi-Newton step length is on another scale)
                S[b], Y[b] = [], []
            else:
                active[b], reason[b] = False, "line search failed"
        restarted = failed & active
        if not np.any(active):
            break
        if not (active & ~restarted).any():
            continue  # every remaining instance restarts its L-BFGS memory: no new gradient needed
        # gradient at the accepted controls (one batched taped backward)
        parts_new, g_new = obj.gradient(u_new)
        n_grad += 1
        moved = active & ~restarted
        for b in np.flatnonzero(moved):
            s = (u_new[b] - u[b]).ravel()
            y = (g_new[b] - g[b]).ravel()
            # curvature pair in the metric coordinates: s (values), y (M^-1 gradients)
            y_m = (Minv[b].ravel() * y)
            sy = float(np.sum(M[b].ravel() * s * y_m))
            if sy > 1e-12 * np.sqrt(np.sum(M[b].ravel() * s * s) * np.sum(M[b].ravel() * y_m * y_m)):
                S[b].append(s.reshape(u[b].shape))
                Y[b].append(y_m.reshape(u[b].shape))
                if len(S[b]) > memory:
                    S[b].pop(0)
                    Y[b].pop(0)
            if not quasi_newton[b]:  # the gradient step length, kept on its own scale
                alpha_pg[b] = 2.0 * alpha[b] if alpha[b] >= alpha0[b] else alpha[b]
        step = np.where(moved, alpha, 0.0)
        keep = ~moved
        u_new[keep], g_new[keep] = u[keep], g[keep]
        rel = (J - parts_new.total_J) / np.maximum(np.abs(J), 1e-300)
        J_prev = J
        J = np.where(moved, parts_new.total_J, J)
        parts = _merge(parts, parts_new, moved)
        u, g = u_new, g_new
        res = np.where(moved, projected_gradient(u, g), res)
        iterations += moved
        log.append(_log_row(it, parts, res / np.maximum(res0, 1e-300), step))
        if callback:
            callback(log[-1])
        for b in np.flatnonzero(moved):
            if res[b] <= gtol * res0[b]:
                active[b], reason[b] = False, "stationary"
            elif ftol > 0 and rel[b] < ftol:
                active[b], reason[b] = False, "relative decrease"
        del J_prev
    stationarity = np.where(res0 > 0, res / np.maximum(res0, 1e-300), 0.0)
    converged = stationarity <= gtol
    return ControlResult(u=u, parts=parts, initial=initial, iterations=iterations, converged=converged,
                         reason=reason, stationarity=stationarity, projected_gradient=res, gtol=float(gtol),
                         log=log, gradients=n_grad, forwards=n_fwd,
                         wall_seconds=time.perf_counter() - t_start, method=method.value)


def _merge(old: Parts, new: Parts, take: np.ndarray) -> Parts:
    return Parts(*(np.where(take, getattr(new, f.name), getattr(old, f.name)) for f in dataclasses.fields(Parts)))


def _log_row(it, parts: Parts, res, step) -> dict:
    return {"iteration": it, "J": parts.total_J.tolist(), "int_Jq": parts.int_Jq.tolist(),
            "int_Ju": parts.int_Ju.tolist(), "Jv_final": parts.Jv_final.tolist(),
            "stationarity": np.asarray(res).tolist(), "step": np.asarray(step).tolist()}


def _two_loop(gm, S, Y, M, free):
    """L-BFGS two-loop recursion in the metric M (gm: metric gradient M^-1 g), restricted to the
    free variables; returns H gm."""
    q = gm.copy()
    alphas = []
    rhos = []
    for s, y in zip(reversed(S), reversed(Y)):
        sf, yf = s * free, y * free
        sy = np.sum(M * sf * yf)
        rho = 1.0 / sy if sy > 0 else 0.0  # a pair without curvature on the free set is skipped
        a = rho * np.sum(M * sf * q)
        q = q - a * yf
        alphas.append(a)
        rhos.append(rho)
    s, y = S[-1] * free, Y[-1] * free
    gamma = np.sum(M * s * y) / max(np.sum(M * y * y), 1e-300)
    r = gamma * q
    for (s, y), a, rho in zip(zip(S, Y), reversed(alphas), reversed(rhos)):
        sf, yf = s * free, y * free
        b = rho * np.sum(M * yf * r)
        r = r + (a - b) * sf
    return r * free


#: |q(1,t) - q*| below this (5% of the arm length) counts as "near the target" in the paper's
#: first observation (the tip is kept close to the target for most of [0, T]).
NEAR_TARGET = 0.05


def tip_near_fraction(t, tip, target, radius: float = NEAR_TARGET) -> np.ndarray:
    """Fraction of [0, T] (trapezoid in t) with |tip - target| <= radius, per arm; tip (F, B, 2)."""
    near = (np.linalg.norm(tip - np.asarray(target)[None], axis=-1) <= radius).astype(float)
    return np.trapezoid(near, t, axis=0) / (t[-1] - t[0])


@dataclasses.dataclass
class Comparison:
    """Static vs dynamic optimal control of a batch (paper Sec. 3.2).

    Attributes:
        objective: the DynamicObjective (grids, weights).
        static: the ReachSolution of the static problem (u^s = static.u, (B, N+1)).
        static_seconds: wall time of the static solve.
        result: the ControlResult of the dynamic optimization from u^s.
        u_static, u_dynamic: (B, M, N+1) on objective.control_times.
        traj_static, traj_dynamic: integrator.simulate trajectories of both controls.
    """

    objective: DynamicObjective
    static: object
    static_seconds: float
    result: ControlResult
    u_static: np.ndarray
    u_dynamic: np.ndarray
    traj_static: object
    traj_dynamic: object


def compare_static_dynamic(params, targets, *, T: float, dt: float, tau: float, control_dt: float | None = None,
                           weights: Weights | None = None, method="lbfgs", max_iterations: int = MAX_ITERATIONS,
                           gtol: float = GTOL, ftol: float = 0.0, segment_intervals: int | None = None,
                           substeps: int | None = None, device: str = "cpu", callback=None) -> Comparison:
    """u^s from the static Test (solve_reach), u^d by optimize_control from u^s, both simulated."""
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.statics.reach import solve_reach

    plist = [params] if not isinstance(params, (list, tuple)) else list(params)
    tgt = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    t0 = time.perf_counter()
    # every start runs to the end (abandon=False): u^s is then the same bits as before start
    # abandonment existed (among starts converging to one minimum the argmin is decided by an ulp of
    # the cost, and the default L-BFGS path pinned by tests/test_control.py is sensitive to it)
    static = solve_reach(plist if len(plist) > 1 else plist[0], tgt, tau=tau, abandon=False, device=device)
    static_seconds = time.perf_counter() - t0
    obj = DynamicObjective(plist, tgt, T=T, dt=dt, tau=tau, control_dt=control_dt, weights=weights,
                           segment_intervals=segment_intervals, substeps=substeps, device=device)
    u_s = obj.constant_control(static.u)
    res = optimize_control(obj, u_s, method=method, max_iterations=max_iterations, gtol=gtol, ftol=ftol,
                           callback=callback)
    trajs = []
    for u in (u_s, res.u):
        trajs.append(simulate(plist, obj.tabulated(u), T=T, dt=dt, targets=obj.targets, substeps=obj.substeps,
                              device=device))
    return Comparison(obj, static, static_seconds, res, u_s, res.u, trajs[0], trajs[1])
