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
* ``"newton"``: trust-region Newton-CG (Steihaug) in the metric: CG preconditioned by M^-1 on the
  free variables, Hessian-vector products from differences of adjoint gradients (one batched
  gradient per CG step for the whole batch, :func:`hessian_vector_product`), the CG path cut at
  the trust radius, at negative curvature and at the box |u| <= 1, steps accepted on the ratio of
  actual to predicted decrease (so J decreases monotonically too).

Measured (benchmarks/control_convergence.md, "What limits convergence"): on the small problem with the paper's
final kinetic energy (N = 6, T = 0.1, a_v = 1) Newton-CG reaches stationarity 3.8e-4 in 87
iterations and 869 gradients (0.8 s), where L-BFGS is at 0.33 after 300 iterations and needs 537
(538 gradients, 1.2 s) for 7.8e-4; batched over 4 targets, Newton-CG converges all in 215 iterations
and 2,643 batched gradients, L-BFGS in 721 and 722 (in lower minima for three of them). So Newton-CG
needs 3-6x fewer iterations and line searches but 1.6-3.7x the gradients. On the
paper's dynamic Test 2 neither converges (the curvature penalty switches on and off along the
trajectory: J's gradient changes by tens of percent over control changes of 1e-7-1e-5, and Newton-CG's
trust radius stays near 2e-5), and L-BFGS lowers J faster per second. L-BFGS stays the default.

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
    hessian_vector_product(objective, u, v, g=None, *, step=HVP_STEP, central=False) -> (B, M, N+1)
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
#: Newton-CG: at most this many conjugate-gradient steps (Hessian-vector products) per Newton step.
CG_MAX_ITERATIONS = 40
#: Newton-CG: the difference step of a Hessian-vector product, as the largest change of a control value.
#: One-sided at 1e-6 agrees with central differences to 1e-5 relative on the small a_v = 1 problem (and
#: central ones at 1e-4, 1e-6, 1e-8 with each other), at half the gradients of central ones.
HVP_STEP = 1e-6
HVP_CENTRAL = False
#: Relative margin below the upper bound that every method keeps (see optimize_control).
UPPER_MARGIN = 1e-12
#: Newton-CG trust region: first radius as an RMS change of the controls, and the least ratio of
#: actual to predicted decrease that accepts a step.
TR_INITIAL_RMS = 0.1
TR_ACCEPT = 1e-4
TR_GROW = 0.75
#: Newton-CG: CG stops at ||r|| <= eta ||g_P|| (metric norms), eta = min(CG_FORCING, sqrt(stationarity)).
#: On the small a_v = 1 problem (tests/test_control.py) 0.01 reaches stationarity 1e-3 in ~80
#: iterations and 860 gradients, 0.1 in ~125 and 830, 0.5 not in 100.
CG_FORCING = 0.01


class Method(str, enum.Enum):
    PG = "pg"
    LBFGS = "lbfgs"
    NEWTON = "newton"


#: The transcriptions of the dynamic problem (optimize_control).
TRANSCRIPTIONS = ("single", "multiple")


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
        log: one dict per iteration: J, int_Jq, int_Ju, Jv_final, stationarity, step (each (B,) lists;
            Newton-CG adds cg_steps, cg_end (why CG stopped), radius and ratio).
        gradients: number of gradient evaluations; forwards: number of extra rollouts.
        wall_seconds: time of the optimization.
        method: "pg", "lbfgs" or "newton" (single shooting), "gauss-newton" (multiple shooting).
        transcription: "single" or "multiple" (control/shooting.py, control/gauss_newton.py).
        intervals: the number of shooting intervals (1 for single shooting).
        max_gap: (B,) the largest continuity gap of the multiple-shooting iterate (0 for single
            shooting); the returned control is always re-simulated in one rollout, and ``parts``,
            ``stationarity`` and ``converged`` are of that rollout.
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
    transcription: str = "single"
    intervals: int = 1
    max_gap: np.ndarray | None = None

    _shared = frozenset({"log", "gradients", "forwards", "wall_seconds", "method", "gtol", "transcription",
                         "intervals"})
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
                     callback=None, transcription: str = "single", intervals: int | None = None) -> ControlResult:
    """Minimize J from ``u0`` (B, M, N+1) or (B, N+1) (time-constant, e.g. the static optimum).

    ``transcription="single"`` (default) runs ``method`` on J(u) (one rollout per evaluation);
    ``"multiple"`` runs the Gauss-Newton multiple-shooting solver (control/gauss_newton.py, its
    ``intervals`` shooting intervals, default one per control interval; ``method`` is ignored).
    Either way the returned control's J and stationarity are of one single-shooting rollout and
    adjoint gradient, relative to the start's."""
    if transcription not in TRANSCRIPTIONS:
        raise InputError("transcription", transcription, f"expected one of {TRANSCRIPTIONS}")
    if transcription == "multiple":
        from warp_softarm.control.shooting import ShootingProblem

        shooting = ShootingProblem(objective, intervals)  # checks the transcription's inputs first
    try:
        method = Method(method.value if isinstance(method, Method) else str(method))
    except ValueError:
        raise InputError("method", method, f"expected one of {[m.value for m in Method]}") from None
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
    # Every method keeps u a hair below +1: the dynamics' clamp passes its derivative for -1 <= u < 1
    # (Warp's subgradient), so at exactly u = +1 the adjoint returns the derivative from outside the
    # box (no dynamics part, only the control cost's, which points inward). A control on its upper
    # bound then looked free to the active set, with the wrong gradient, and the next step pulled it
    # back in: on paper Test 2, L-BFGS from u^s reached J = 59.04 in 100 iterations with u = +1 and
    # 56.49 with the margin (a change of J ~ 1e-12 relative).
    upper = bound * (1.0 - UPPER_MARGIN)
    u = np.clip(u, -bound, upper) * mask
    M = obj.metric()
    Minv = 1.0 / M
    B = obj.batch

    def project(x):
        return np.clip(x, -bound, upper) * mask

    def projected_gradient(x, g):
        # ||g_P||_M: the metric gradient without the components that push a bounded control outward
        free = ~(((x <= -bound) & (g > 0)) | ((x >= upper) & (g < 0))) & mask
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
    if transcription == "multiple":
        return _multiple_shooting(shooting, u, initial, res0, projected_gradient, max_iterations=max_iterations,
                                  gtol=gtol, callback=callback, t_start=t_start)
    log = [_log_row(0, parts, res / np.maximum(res0, 1e-300), np.zeros(B))]
    if callback:
        callback(log[-1])
    zero_res = res0 <= 0
    for b in np.flatnonzero(zero_res):
        active[b], reason[b] = False, "stationary"
    if method is Method.NEWTON:
        state = _NewtonState(u=u, g=g, parts=parts, J=J, res=res, active=active, reason=reason, iterations=iterations)
        _newton_cg(obj, state, project=project, projected_gradient=projected_gradient, M=M, lower=-bound,
                   upper=upper, mask=mask, res0=res0, max_iterations=max_iterations, gtol=gtol, ftol=ftol,
                   log=log, callback=callback)
        u, g, parts, res, iterations = state.u, state.g, state.parts, state.res, state.iterations
        n_fwd += state.forwards
        n_grad += state.gradients
    else:
        for it in range(1, max_iterations + 1):
            if not active.any():
                break
            # search directions (metric gradient d = -M^-1 g on the free set, or L-BFGS)
            free = ~(((u <= -bound) & (g > 0)) | ((u >= upper) & (g < 0))) & mask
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


def _multiple_shooting(prob, u, initial, res0, projected_gradient, *, max_iterations, gtol, callback,
                       t_start) -> ControlResult:
    """optimize_control(transcription="multiple"): the Gauss-Newton solve, then the returned control
    re-simulated and its single-shooting stationarity measured (the same measure as the methods')."""
    from warp_softarm.control.gauss_newton import GAP_TOL, solve_multiple_shooting

    obj = prob.objective
    sol = solve_multiple_shooting(prob, u, max_iterations=max_iterations, gtol=gtol, callback=callback)
    parts, g = obj.gradient(sol.u)
    res = projected_gradient(sol.u, g)
    stationarity = np.where(res0 > 0, res / np.maximum(res0, 1e-300), 0.0)
    converged = (stationarity <= gtol) & (sol.max_gap <= GAP_TOL)
    reason = ["stationary" if c else r for c, r in zip(converged, sol.reason)]
    return ControlResult(u=sol.u, parts=parts, initial=initial, iterations=sol.iterations, converged=converged,
                         reason=reason, stationarity=stationarity, projected_gradient=res, gtol=float(gtol),
                         log=sol.log, gradients=1, forwards=int(prob.stats["rollouts"]),
                         wall_seconds=time.perf_counter() - t_start, method="gauss-newton",
                         transcription="multiple", intervals=prob.M, max_gap=sol.max_gap)


@dataclasses.dataclass
class _NewtonState:
    """The per-instance state of the Newton-CG loop, updated in place."""

    u: np.ndarray
    g: np.ndarray
    parts: Parts
    J: np.ndarray
    res: np.ndarray
    active: np.ndarray
    reason: list
    iterations: np.ndarray
    gradients: int = 0
    forwards: int = 0


def hessian_vector_product(objective: DynamicObjective, u, v, g=None, *, step: float = HVP_STEP,
                           central: bool = False) -> np.ndarray:
    """H v (B, M, N+1) per instance from a difference of adjoint gradients, all instances in one
    batched gradient: (g(u + e v) - g(u)) / e, or with ``central`` (g(u + e v) - g(u - e v)) / (2 e)
    (two gradients), e per instance such that max |e v| = ``step``. ``g``: the gradient at u (saves one
    gradient of the one-sided form). Rows with v = 0 give 0."""
    u = objective.check_control(u)
    v = np.asarray(v, dtype=np.float64)
    vmax = np.max(np.abs(v), axis=(1, 2))
    e = np.where(vmax > 0, step / np.maximum(vmax, 1e-300), 0.0)[:, None, None]
    if central:
        gm = objective.gradient(u - e * v)[1]
    else:
        gm = objective.gradient(u)[1] if g is None else g
    gp = objective.gradient(u + e * v)[1]
    scale = (2.0 if central else 1.0) * e
    return np.where(e > 0, (gp - gm) / np.where(e > 0, scale, 1.0), 0.0)


def _to_radius(d, p, M, radius):
    """tau >= 0 with ||d + tau p||_M = radius (per instance; d inside the ball)."""
    pp = np.sum(M * p * p, axis=(1, 2))
    dp = np.sum(M * d * p, axis=(1, 2))
    dd = np.sum(M * d * d, axis=(1, 2))
    disc = np.maximum(dp * dp + pp * (radius * radius - dd), 0.0)
    return np.where(pp > 0, (-dp + np.sqrt(disc)) / np.where(pp > 0, pp, 1.0), 0.0)


def _to_box(x, p, lower, upper):
    """The largest tau >= 0 with lower <= x + tau p <= upper (per instance; x inside the box)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(p > 0, (upper - x) / p, np.where(p < 0, (lower - x) / p, np.inf))
    return np.min(np.maximum(t, 0.0), axis=(1, 2))


def _newton_cg(obj, st: _NewtonState, *, project, projected_gradient, M, lower, upper, mask, res0, max_iterations,
               gtol, ftol, log, callback):
    """Projected trust-region Newton-CG (Steihaug) in the metric M, batched, updating ``st``.

    Per step and instance: CG preconditioned by M^-1 (iteration counts independent of the grids) on
    H d = -g over the variables the gradient does not hold at a bound, from d = 0, stopped at
    ||r||_M^-1 <= eta ||g_P||_M^-1 with eta = min(CG_FORCING, sqrt(stationarity)), where the path
    leaves the trust region (at nonpositive curvature: to its boundary along that direction) or
    the box, or after CG_MAX_ITERATIONS. A step is accepted when actual / predicted decrease >
    TR_ACCEPT; a rejected one shrinks the radius to a quarter of its norm and is cut back along the
    same CG path (no new products). The radius doubles after a step on its boundary with ratio
    > 0.75 and shrinks to a quarter after one with ratio < 0.25."""
    B = obj.batch
    Minv = 1.0 / M
    # first radius: an RMS change of the controls of TR_INITIAL_RMS
    radius = TR_INITIAL_RMS * np.sqrt(np.sum(M * mask, axis=(1, 2)))
    for it in range(1, max_iterations + 1):
        if not st.active.any():
            break
        u, g = st.u, st.g
        act = st.active[:, None, None]
        # the variables CG moves: not held at a bound by the gradient (as in the projected gradient)
        free = ~(((u <= lower) & (g > 0)) | ((u >= upper) & (g < 0))) & mask & act
        eta = np.minimum(CG_FORCING, np.sqrt(st.res / np.maximum(res0, 1e-300)))
        d = np.zeros_like(u)
        r = -g * free
        z = Minv * r
        p = z.copy()
        rz = np.sum(r * z, axis=(1, 2))
        tol = (eta ** 2) * rz
        model = np.zeros(B)  # m(d) = g.d + d.H d / 2 of the CG iterate
        running = st.active & (rz > 0)
        path = [[] for _ in range(B)]  # per instance: (d_start, p, tau_end, r.p, pHp, m_start)
        cg_steps = np.zeros(B, dtype=int)
        end = ["" for _ in range(B)]
        for k in range(CG_MAX_ITERATIONS):
            if not running.any():
                break
            Hp = hessian_vector_product(obj, u, p * running[:, None, None], g, step=HVP_STEP,
                                        central=HVP_CENTRAL) * free
            st.gradients += 2 if HVP_CENTRAL else 1
            cg_steps += running
            pHp = np.sum(p * Hp, axis=(1, 2))
            rp = np.sum(r * p, axis=(1, 2))
            a = np.where(pHp > 0, rz / np.where(pHp > 0, pHp, 1.0), np.inf)
            tau_r = _to_radius(d, p, M, radius)
            tau_b = _to_box(u + d, p, lower, upper)
            for b in np.flatnonzero(running):
                tau, why = a[b], ""
                if tau_r[b] < tau:
                    tau, why = tau_r[b], "radius" if pHp[b] > 0 else "negative curvature"
                if tau_b[b] < tau:
                    tau, why = tau_b[b], "box"
                path[b].append((d[b].copy(), p[b].copy(), tau, rp[b], pHp[b], model[b]))
                d[b] = d[b] + tau * p[b]
                model[b] = model[b] - tau * rp[b] + 0.5 * tau * tau * pHp[b]
                if why:
                    running[b], end[b] = False, why
                    continue
                r[b] = r[b] - tau * Hp[b]
                z[b] = Minv[b] * r[b]
                rz_new = np.sum(r[b] * z[b])
                if rz_new <= tol[b]:
                    running[b], end[b] = False, "converged"
                    continue
                p[b] = z[b] + (rz_new / rz[b]) * p[b]
                rz[b] = rz_new
        for b in np.flatnonzero(running):
            end[b] = "cg_max"
        # trust-region acceptance; a rejected step shrinks the radius along the same CG path
        step = d.copy()
        pred = -model
        accepted = ~st.active
        u_new = u.copy()
        ratio = np.zeros(B)
        for bt in range(MAX_BACKTRACKS + 1):
            trial = project(u + step)
            trial[accepted] = u_new[accepted]
            parts_trial = obj.forward(trial, allow_divergence=True)
            st.forwards += 1
            actual = st.J - parts_trial.total_J
            ratio = np.where(pred > 0, actual / np.where(pred > 0, pred, 1.0), -np.inf)
            ok = ~accepted & np.isfinite(parts_trial.total_J) & (pred > 0) & (ratio > TR_ACCEPT)
            u_new[ok] = trial[ok]
            norm = np.sqrt(np.sum(M * step * step, axis=(1, 2)))
            for b in np.flatnonzero(st.active & ~accepted):
                if ok[b]:
                    if ratio[b] > TR_GROW and norm[b] >= 0.99 * radius[b]:
                        radius[b] = 2.0 * radius[b]
                    elif ratio[b] < 0.25:
                        radius[b] = 0.25 * norm[b]
                else:
                    radius[b] = 0.25 * norm[b]
                    step[b], pred[b] = _truncate(path[b], M[b], radius[b])
            accepted = accepted | ok
            if accepted.all():
                break
        moved = st.active & accepted
        for b in np.flatnonzero(st.active & ~accepted):
            st.active[b], st.reason[b] = False, "line search failed"
        if not moved.any():
            break
        parts_new, g_new = obj.gradient(u_new)
        st.gradients += 1
        keep = ~moved
        u_new[keep], g_new[keep] = u[keep], g[keep]
        rel = (st.J - parts_new.total_J) / np.maximum(np.abs(st.J), 1e-300)
        st.J = np.where(moved, parts_new.total_J, st.J)
        st.parts = _merge(st.parts, parts_new, moved)
        st.u, st.g = u_new, g_new
        st.res = np.where(moved, projected_gradient(u_new, g_new), st.res)
        st.iterations += moved
        row = _log_row(it, st.parts, st.res / np.maximum(res0, 1e-300), np.where(moved, 1.0, 0.0))
        row.update(cg_steps=cg_steps.tolist(), cg_end=end, radius=radius.tolist(),
                   ratio=[float(x) if np.isfinite(x) else None for x in ratio])  # JSON-safe
        log.append(row)
        if callback:
            callback(row)
        for b in np.flatnonzero(moved):
            if st.res[b] <= gtol * res0[b]:
                st.active[b], st.reason[b] = False, "stationary"
            elif ftol > 0 and rel[b] < ftol:
                st.active[b], st.reason[b] = False, "relative decrease"


def _truncate(path, M, radius):
    """The point of a CG path (list of segments d_start + tau p, tau <= tau_end) at metric norm
    ``radius`` (or its end), and the model decrease there: a smaller trust region after a rejected
    step needs no new Hessian-vector products (the Steihaug path does not depend on the radius
    before it reaches it)."""
    for d0, p, tau_end, rp, pHp, m0 in path:
        tau = min(tau_end, float(_to_radius(d0[None], p[None], M[None], np.array([radius]))[0]))
        if tau < tau_end:
            return d0 + tau * p, -(m0 - tau * rp + 0.5 * tau * tau * pHp)
    d0, p, tau_end, rp, pHp, m0 = path[-1]
    return d0 + tau_end * p, -(m0 - tau_end * rp + 0.5 * tau_end * tau_end * pHp)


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
class Comparison(Solution):
    """Static vs dynamic optimal control of a batch (paper Sec. 3.2); a
    :class:`~warp_softarm.model.solution.Solution` (``converged``: the static solve and the
    dynamic optimization both converged; columns J of u^s and of u^d in the dynamic functional).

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

    _shared = frozenset({"objective", "static_seconds"})
    _batch_field = "u_static"

    @property
    def converged(self) -> np.ndarray:
        return np.asarray(self.static.converged, dtype=bool) & np.asarray(self.result.converged, dtype=bool)

    def _derived_scalars(self):
        return {"static_total_J": self.result.initial.total_J, "dynamic_total_J": self.result.parts.total_J,
                "stationarity": self.result.stationarity}


def compare_static_dynamic(params, targets, *, T: float, dt: float, tau: float, control_dt: float | None = None,
                           weights: Weights | None = None, method="lbfgs", max_iterations: int = MAX_ITERATIONS,
                           gtol: float = GTOL, ftol: float = 0.0, segment_intervals: int | None = None,
                           substeps: int | None = None, device: str = "cpu", callback=None,
                           integrator: str = "explicit", transcription: str = "single",
                           intervals: int | None = None, rtol: float | None = None,
                           scheme: str | None = None) -> Comparison:
    """u^s from the static Test (solve_reach), u^d by optimize_control from u^s, both simulated
    (with ``integrator``'s dynamics and adjoint, DynamicObjective(integrator=...); ``rtol``: the
    implicit integrator's adaptive steps, in the objective and the simulations, both with step
    doubling, the map the objective differentiates; ``scheme``: the implicit step's)."""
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
                           segment_intervals=segment_intervals, substeps=substeps, device=device,
                           integrator=integrator, rtol=rtol, scheme=scheme)
    u_s = obj.constant_control(static.u)
    if substeps is None:
        obj = obj.with_converging_step(u_s)  # the implicit fixed-step map: smaller steps where Newton fails
    res = optimize_control(obj, u_s, method=method, max_iterations=max_iterations, gtol=gtol, ftol=ftol,
                           callback=callback, transcription=transcription, intervals=intervals)
    trajs = []
    for u in (u_s, res.u):
        trajs.append(simulate(plist, obj.tabulated(u), T=T, dt=dt, targets=obj.targets, substeps=obj.substeps,
                              device=device, integrator=integrator, rtol=rtol, scheme=scheme,
                              estimator=None if rtol is None else "doubling"))
    return Comparison(obj, static, static_seconds, res, u_s, res.u, trajs[0], trajs[1])
