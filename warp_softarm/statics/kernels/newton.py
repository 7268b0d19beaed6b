"""The one projected-Newton skeleton of the static solvers (reach and grasp), as a kernel factory.

:func:`projected_newton` builds, for one problem, the three kernels that :func:`statics.run_projected_newton`
launches: one tau-continuation stage per launch (one thread per (instance, start)), the abandoning of
hopeless starts between stages (one thread per instance), and the cost and gradient at given
controls. Written once here: the continuation (stages tau_first, tau_first/10, ..., tau, the last
within round-off merged with tau; intermediate stages to KKT STAGE_TOL, the first to first_tol),
Bertsekas' projected Newton (SIAM J. Control Optim. 20, 1982: an epsilon-active set, Newton on the
free variables, a scaled step on the active ones, free variables on a face whose step leaves the box
frozen there (ACTIVE_ROUNDS), Armijo backtracking along the projection arc), the near-tip rule
(joints with theta' <= TP_REL max theta' take a diagonal step: their rows would swamp the
Newton system), the Levenberg-Marquardt ladder H + lam W (W = diag(w), the L2 metric; the first
positive definite shift of max(lam_prev / 4, LAM_MIN) x 4^k, remembered across iterations; a
start's first search enters the ladder at k = LAM_FRESH_K and walks down while PD, else up: the
same shift in fewer tries), the fall-backs (Gauss-Newton where the problem has one, then the
scaled gradient), the KKT stop, the per-thread state between launches, and the abandoning rule.
The scratch is per thread of a launch group, so the caller can run instances in chunks (bounded
memory at any batch size; the results do not depend on the grouping).

A problem supplies its data (a ``wp.struct``, rows indexed by instance modulo their count) and
five ``wp.func``:

- ``penalty(data, b, n, inv_tau, work, t, fqx, fqy) -> float64``: the penalty term at the joint
  positions work[t, fqx/fqy] (the cost is 1/2 sum w u^2 + penalty);
- ``gradient(gain, alpha, weight, p, n, data, b, inv_tau, lo, hi, work, t) -> vec2d``: at the
  current point (U, QX, QY, SN, CS), theta', theta'' and dJ/du into work[t, TP/TPP/GRAD] (0 on
  uncontrolled joints) and whatever the direction needs; returns (KKT residual, max |theta'|);
- ``diagonal(data, b, n, inv_tau, work, t, k) -> float64``: the curvature added to w_k in the
  diagonal step -g_k / (w_k + diagonal) of an active or near-tip joint;
- ``prepare(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, hess, chol) -> float64``:
  once per active set, before the shifts are tried (dense problems assemble their Hessian);
  the value is passed on to ``direction``;
- ``direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, exact, shift, prep,
  hess, chol) -> int``: the step on the free set into work[t, DIR] with (H + shift W) (exact = 1)
  or a Gauss-Newton model (exact = 0); 0 if that matrix is not positive definite (or there is
  no such model) or the step is not a descent direction.
"""

import types

import warp as wp

from warp_softarm.statics.kernels.common import (ACTIVE_EPS, ACTIVE_ROUNDS, BLK, DIR, GRAD, LAM_DECAY, LAM_FRESH_K, LAM_GROW, LAM_MIN,
                             LAM_TRIES, MAX_BACKTRACKS, PHASE_ABANDONED, PHASE_DONE, PHASE_NEW, PHASE_RUNNING, QTX,
                             QTY, QX, QY, SF_COST, SF_CONTROL, SF_LAM, SF_TAU, ST_IT, ST_PHASE, STATUS_ABANDONED,
                             STATUS_CONVERGED, STATUS_MAX_ITERATIONS, STATUS_STALLED, TP, TP_REL, U, ModelRows, SolverOutputs,
                             SolverScratch, accept_trial, arc_shape, arm_shape, armijo_accepts, at_bound,
                             block_leaving, cap_step, gradient_step_on_free, load_start, next_stage, save_state,
                             stage_tolerance, store_result)

wp.set_module_options({"enable_backward": False})

F64 = wp.float64


def projected_newton(data_type, penalty, gradient, diagonal, prepare, direction) -> types.SimpleNamespace:
    """The stage, abandon and cost-gradient kernels of one problem (see the module docstring)."""

    @wp.func
    def lm_direction(weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: data_type, b: int,
                     inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32),
                     t: int, n_free: int, prep: wp.float64, hess: wp.array3d(dtype=wp.float64),
                     chol: wp.array3d(dtype=wp.float64), lam_mem: wp.float64) -> wp.vec2d:
        """The Newton step on the free set with the Levenberg-Marquardt ladder; returns (ok, lam to remember)."""
        ok = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 1, F64(0.0), prep, hess, chol)
        lam = lam_mem
        if ok == 0:
            # Not positive definite: H + lam W, the first PD shift of the ladder base x 4^k, k = 0 ..
            # LAM_TRIES - 1 (PD is monotone in lam). A start's first search (no memory) enters the
            # ladder at k = LAM_FRESH_K and walks down while PD, else up: the same shift as walking
            # up from k = 0 (x4 steps are exact), ~2-3 tries instead of ~8.
            shift = wp.max(lam_mem * LAM_DECAY, LAM_MIN)
            k = int(0)
            if lam_mem == F64(0.0):
                for kk in range(LAM_FRESH_K):
                    shift = shift * LAM_GROW
                k = LAM_FRESH_K
            ok = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 1, shift, prep, hess, chol)
            if ok == 1:
                down = int(1)
                while k > 0 and down == 1:
                    down = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 1,
                                     shift * LAM_DECAY, prep, hess, chol)
                    if down == 1:
                        shift = shift * LAM_DECAY
                        k = k - 1
                if down == 0:  # the last try overwrote the scratch: recompute the step at the PD shift
                    ok = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 1, shift, prep,
                                   hess, chol)
            else:
                while ok == 0 and k < LAM_TRIES - 1:
                    shift = shift * LAM_GROW
                    k = k + 1
                    ok = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 1, shift, prep,
                                   hess, chol)
                if ok == 0:
                    shift = shift * LAM_GROW
            lam = shift
        if ok == 0:
            ok = direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, 0, F64(0.0), prep, hess,
                           chol)
        return wp.vec2d(F64(ok), lam)

    @wp.kernel(module="unique")
    def stage_kernel(
        model: ModelRows,
        link_length: wp.float64,
        # problem
        data: data_type,
        tau: wp.array(dtype=wp.float64),
        # solver settings
        n_starts: int,
        tol: wp.float64,
        max_iterations: int,
        tau_first: wp.float64,  # first continuation stage
        first_tol: wp.float64,  # KKT tolerance of the first stage when it is not the final one
        scratch: SolverScratch,  # including the state carried from one stage launch to the next
        out: SolverOutputs,  # in: starts; out: local minimizers (one row per instance x start)
    ):
        """One tau-continuation stage of projected Newton per (instance, start) thread; the first
        launch loads the start, the final stage writes the outputs. Abandoned and finished threads
        return."""
        t = wp.tid()
        gain = model.gain
        alpha = model.alpha
        weight = model.weight
        work = scratch.work
        free_index = scratch.free_index
        hess = scratch.hess
        chol = scratch.chol
        state_f = scratch.state_f
        state_i = scratch.state_i
        phase = state_i[t, ST_PHASE]
        if phase >= PHASE_DONE:
            return
        b = t / n_starts
        p = b % gain.shape[0]
        n = gain.shape[1] - 1
        lo = model.lower[b % model.lower.shape[0]]
        hi = model.upper[b % model.upper.shape[0]]
        tau_final = tau[b]
        control = F64(0.0)
        it = int(0)
        lam_mem = F64(0.0)
        tau_stage = wp.max(tau_final, tau_first)
        if phase == PHASE_NEW:
            load_start(out.u, weight, p, n, lo, hi, work, t)
            control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
        else:
            control = state_f[t, SF_CONTROL]
            lam_mem = state_f[t, SF_LAM]
            tau_stage = state_f[t, SF_TAU]
            it = state_i[t, ST_IT]
        # Continuation in tau keeps Newton inside its basin on the narrow valleys of small tau.
        final = tau_stage <= tau_final
        stage_tol = stage_tolerance(final, tol)
        if phase == PHASE_NEW and not final:
            stage_tol = wp.max(tol, first_tol)
        inv_tau = F64(1.0) / tau_stage
        cost = control + penalty(data, b, n, inv_tau, work, t, QX, QY)
        status = int(STATUS_MAX_ITERATIONS)
        kkt = F64(0.0)
        while it <= max_iterations:
            kt = gradient(gain, alpha, weight, p, n, data, b, inv_tau, lo, hi, work, t)
            kkt = kt[0]
            if kkt <= stage_tol:
                status = int(STATUS_CONVERGED)
                break
            if it == max_iterations:
                break
            eps_active = wp.min(ACTIVE_EPS, kkt)
            # Joints with theta' below TP_REL of the largest (the near-tip joints, mu -> 0) take a
            # diagonal step: in the Newton system their huge w/theta'^2 rows would cancel
            # ~log10(ratio^2) digits of their neighbours' pivots (reach N = 800: 1e12, Newton stalls).
            tp_max = kt[1]
            for k in range(n + 1):
                work[t, BLK, k] = F64(0.0)
            n_free = int(0)
            for rounds in range(ACTIVE_ROUNDS):
                n_free = int(0)
                for k in range(n):
                    work[t, DIR, k] = F64(0.0)
                    w = weight[p, k]
                    if w > F64(0.0):
                        uk = work[t, U, k]
                        gk = work[t, GRAD, k]
                        tp = work[t, TP, k]
                        if at_bound(uk, gk, lo, hi, eps_active) or wp.abs(tp) <= TP_REL * tp_max:
                            work[t, DIR, k] = -gk / (w + diagonal(data, b, n, inv_tau, work, t, k))
                        elif work[t, BLK, k] == F64(0.0):
                            free_index[t, n_free] = k
                            n_free = n_free + 1
                prep = prepare(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, hess, chol)
                res = lm_direction(weight, p, n, data, b, inv_tau, work, free_index, t, n_free, prep, hess, chol,
                                   lam_mem)
                lam_mem = res[1]
                if res[0] == F64(0.0):
                    gradient_step_on_free(weight, p, work, free_index, t, n_free)
                if block_leaving(work, free_index, t, n_free, lo, hi, BLK) == 0:
                    break
            cap_step(work, t, n)
            # Armijo backtracking along the projection arc u(a) = P(u + a d).
            step = F64(1.0)
            accepted = int(0)
            trial_cost = F64(0.0)
            trial_control = F64(0.0)
            for ls in range(MAX_BACKTRACKS):
                arc = arc_shape(gain, alpha, weight, p, n, link_length, lo, hi, step, work, t)
                decrease = arc[0]
                trial_control = arc[1]
                trial_cost = trial_control + penalty(data, b, n, inv_tau, work, t, QTX, QTY)
                if armijo_accepts(trial_cost, cost, decrease, ls):
                    accepted = 1
                    break
                step = step * F64(0.5)
            if accepted == 0:
                status = int(STATUS_STALLED)
                break
            accept_trial(work, t, n)
            cost = trial_cost
            control = trial_control
            it = it + 1
        save_state(scratch, t, control, lam_mem, cost, kkt, it, status)
        if final:
            state_i[t, ST_PHASE] = PHASE_DONE
            store_result(work, t, n, cost, control, kkt, it, status, out)
        else:
            state_f[t, SF_TAU] = next_stage(tau_stage, tau_final)
            state_i[t, ST_PHASE] = PHASE_RUNNING

    @wp.kernel(module="unique")
    def abandon_kernel(
        model: ModelRows,
        data: data_type,
        tau: wp.array(dtype=wp.float64),
        n_starts: int,
        ratio: wp.float64,
        margin: wp.float64,
        same_point: wp.float64,
        scratch: SolverScratch,
        out: SolverOutputs,
    ):
        """After an intermediate stage, per instance, abandon a running start (in start order) whose
        stage cost exceeds ratio x the best stage cost of the instance's running starts + margin
        (equal tau: comparable costs), or whose controls are within same_point (max norm) of an
        earlier running start's (it has reached that start's stage point and would follow it). An
        abandoned start's outputs are its point at abandonment with the cost and KKT residual of
        the FINAL problem (tau), status STATUS_ABANDONED; the instance's best start is never
        abandoned, so at least one start per instance always runs to the end."""
        b = wp.tid()
        work = scratch.work
        state_f = scratch.state_f
        state_i = scratch.state_i
        t0 = b * n_starts
        best = F64(1.0e300)
        for s in range(n_starts):
            t = t0 + s
            if state_i[t, ST_PHASE] == PHASE_RUNNING:
                best = wp.min(best, state_f[t, SF_COST])
        limit = ratio * best + margin
        p = b % model.gain.shape[0]
        n = model.gain.shape[1] - 1
        lo = model.lower[b % model.lower.shape[0]]
        hi = model.upper[b % model.upper.shape[0]]
        inv_tau = F64(1.0) / tau[b]
        for s in range(n_starts):
            t = t0 + s
            if state_i[t, ST_PHASE] != PHASE_RUNNING:
                continue
            drop = state_f[t, SF_COST] > limit
            for r in range(s):
                if drop:
                    break
                tr = t0 + r
                if state_i[tr, ST_PHASE] == PHASE_RUNNING:
                    dist = F64(0.0)
                    for k in range(n):
                        dist = wp.max(dist, wp.abs(work[t, U, k] - work[tr, U, k]))
                    drop = dist < same_point
            if drop:
                state_i[t, ST_PHASE] = PHASE_ABANDONED
                control = state_f[t, SF_CONTROL]
                cost = control + penalty(data, b, n, inv_tau, work, t, QX, QY)
                kt = gradient(model.gain, model.alpha, model.weight, p, n, data, b, inv_tau, lo, hi, work, t)
                store_result(work, t, n, cost, control, kt[0], state_i[t, ST_IT], STATUS_ABANDONED, out)

    @wp.kernel(module="unique")
    def cost_gradient_kernel(
        data: data_type,
        tau: wp.array(dtype=wp.float64),
        model: ModelRows,
        link_length: wp.float64,
        work: wp.array3d(dtype=wp.float64),  # work[:, U] holds the controls on input
        cost_out: wp.array(dtype=wp.float64),
        grad_out: wp.array2d(dtype=wp.float64),
        q_out: wp.array3d(dtype=wp.float64),
    ):
        """J(u), dJ/du and the joint positions per instance (unbounded: no KKT projection)."""
        t = wp.tid()
        gain = model.gain
        alpha = model.alpha
        weight = model.weight
        p = t % gain.shape[0]
        n = gain.shape[1] - 1
        inv_tau = F64(1.0) / tau[t]
        control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
        cost_out[t] = control + penalty(data, t, n, inv_tau, work, t, QX, QY)
        gradient(gain, alpha, weight, p, n, data, t, inv_tau, F64(-1.0e300), F64(1.0e300), work, t)
        for k in range(n + 1):
            grad_out[t, k] = work[t, GRAD, k]
            q_out[t, k, 0] = work[t, QX, k]
            q_out[t, k, 1] = work[t, QY, k]

    return types.SimpleNamespace(stage=stage_kernel, abandon=abandon_kernel, cost_gradient=cost_gradient_kernel)
