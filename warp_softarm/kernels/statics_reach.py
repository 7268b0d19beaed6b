"""Static optimal reachability: one Warp thread solves one (instance, start) problem.

Problem (paper eq. js, CONVENTIONS sections 1 and 3), over the controls u_k of the controlled
joints (weight w_k > 0, k < N):

    J(u) = 1/2 sum_k w_k u_k^2 + 1/(2 tau) |q_N(u) - q*|^2,    lower <= u_k <= upper,

with the discrete equilibrium sin(theta_k) = g_k sin(alpha_k u_k) (g = mu/(mu+eps)) and
q_N = sum_j l e(phi_j), phi_j = -pi/2 + sum_{i<j} theta_i.

Derivatives in closed form, O(N):
    dq_N/dtheta_i = perp(q_N - q_i),   d2 q_N/dtheta_i dtheta_j = -(q_N - q_max(i,j)).
The Hessian restricted to the free variables F (sorted i_1 < ... < i_n), written in the angle
increments x_m = theta'(u_{i_m}) du_{i_m}, is

    H = D + M + A A^T,   D diagonal,  M_mp = c_{max(m,p)},  c_m = -(1/tau) r.(q_N - q_{i_m}),
    A rows (q_N - q_{i_m})/sqrt(tau),  r = q_N - q*.

With the cumulative variables y = U^T x (U the upper-triangular matrix of ones),
U^{-1} (D + M) U^{-T} is tridiagonal, so a Newton step costs one tridiagonal LDL^T factorization,
three forward solves, a 2x2 Woodbury correction and one back substitution. Positive
definiteness of H is read off exactly from the inertia (Haynsworth):
n_neg(H) = n_neg(T) + n_pos(I + A~^T T^{-1} A~) - 2. When the exact Hessian is not positive
definite the step takes a Levenberg-Marquardt shift, and falls back to Gauss-Newton (M and the
theta'' term dropped, always positive definite because w_k > 0 on free joints).

The outer method is Bertsekas' projected Newton (SIAM J. Control Optim. 20, 1982): an
epsilon-active set, Newton on the free variables, a scaled gradient step on the active ones,
Armijo backtracking along the projection arc. It stops when the scaled projected-gradient
(KKT) residual max_k |u_k - P(u_k - g_k / w_k)| is below tol (g / w is the L2 gradient, so
the residual does not scale with N).
"""

from __future__ import annotations

import warp as wp

from .statics_common import (ACTIVE_EPS, ACTIVE_ROUNDS, CS, DIR, GRAD, GT, SN, LAM_DECAY, LAM_GROW, LAM_MIN, LAM_TRIES,
                             MAX_BACKTRACKS, N_COMMON_FIELDS, QTX, QTY, QX, QY, STATUS_CONVERGED,
                             STATUS_MAX_ITERATIONS, STATUS_STALLED, TP, TPP, U, UT, PHASE_NEW, PHASE_RUNNING,
                             PHASE_DONE, PHASE_ABANDONED, SF_CONTROL, SF_RX, SF_RY, SF_LAM, SF_TAU, SF_COST, SF_KKT,
                             ST_IT, ST_STATUS, ST_PHASE, STATUS_ABANDONED, N_STATE_F, N_STATE_I, accept_trial, arm_shape,
                             armijo_accepts, at_bound, block_leaving, cap_step, gradient_step_on_free,
                             load_start, next_reach_stage, arc_shape, stage_tolerance, store_result)

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Fields of the per-thread scratch array work[thread, field, joint] after the common ones
# (statics_common: U, UT, DIR, GRAD, QX, QY, QTX, QTY, TP, TPP, GT, SN, CS, SNT, CST = 0..14).
PIV = wp.constant(15)  # inverse LDL^T pivots of the tridiagonal T
LL = wp.constant(16)  # LDL^T multipliers
Z0 = wp.constant(17)  # L^{-1} b~ (forward solve)
ZX = wp.constant(18)  # L^{-1} A~_x
ZY = wp.constant(19)  # L^{-1} A~_y
BLK = wp.constant(20)  # free variable held on its bound face this iteration
N_FIELDS = 21
assert N_COMMON_FIELDS == 15

TP_REL = wp.constant(wp.float64(1.0e-3))  # free joints need theta' >= TP_REL max theta'
LAM_FRESH_K = wp.constant(6)  # a start's first LM search enters the x4 ladder at LAM_MIN x 4^6
COS_BY_SQRT = wp.constant(wp.float64(1.0))  # |alpha u| below this: cos(alpha u) = sqrt(1 - sin^2)


@wp.func
def reach_turning_derivatives(g: wp.float64, a: wp.float64, uk: wp.float64, sa: wp.float64,
                              c: wp.float64) -> wp.vec2d:
    """(theta', theta'') of theta = asin(g sin(a u)) as statics_common.turning_derivatives, with
    cos(a u) = sqrt(1 - sa^2) where |a u| < COS_BY_SQRT (the box |u| <= 1 keeps |a u| <= ~0.52;
    cos otherwise) and one division: theta'' = (s'' + s theta'^2) / cos(theta)."""
    au = a * uk
    ca = F64(0.0)
    if wp.abs(au) < COS_BY_SQRT:
        ca = wp.sqrt(F64(1.0) - sa * sa)
    else:
        ca = wp.cos(au)
    ic = F64(1.0) / c
    tp = g * a * ca * ic
    tpp = (g * sa * tp * tp - g * a * a * sa) * ic
    return wp.vec2d(tp, tpp)


@wp.func
def reach_gradient(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
                   weight: wp.array2d(dtype=wp.float64), p: int, n: int,
                   rx: wp.float64, ry: wp.float64, inv_tau: wp.float64, lo: wp.float64, hi: wp.float64,
                   work: wp.array3d(dtype=wp.float64), t: int) -> wp.vec2d:
    """theta', theta'' and dJ/du = w u + theta' (1/tau) (q_N - q_k) x r into work[t, TP/TPP/GT/GRAD],
    work[t, BLK] = 0; returns (KKT residual (statics_common.kkt_residual), max |theta'|), one pass."""
    qnx = work[t, QX, n]
    qny = work[t, QY, n]
    res = F64(0.0)
    tp_max = F64(0.0)
    for k in range(n + 1):
        work[t, BLK, k] = F64(0.0)
        gk = F64(0.0)
        tp = F64(0.0)
        tpp = F64(0.0)
        gt = F64(0.0)
        if k < n:
            w = weight[p, k]
            if w > F64(0.0):
                uk = work[t, U, k]
                td = reach_turning_derivatives(gain[p, k], alpha[p, k], uk, work[t, SN, k], work[t, CS, k])
                tp = td[0]
                tpp = td[1]
                vx = qnx - work[t, QX, k]
                vy = qny - work[t, QY, k]
                gt = inv_tau * (vx * ry - vy * rx)
                gk = w * uk + tp * gt
                step = wp.min(wp.max(uk - gk / w, lo), hi)
                res = wp.max(res, wp.abs(uk - step))
                tp_max = wp.max(tp_max, wp.abs(tp))
        work[t, TP, k] = tp
        work[t, TPP, k] = tpp
        work[t, GT, k] = gt
        work[t, GRAD, k] = gk
    return wp.vec2d(res, tp_max)


@wp.func
def reach_newton_direction(weight: wp.array2d(dtype=wp.float64), p: int, n: int,
                           rx: wp.float64, ry: wp.float64, inv_tau: wp.float64,
                           work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32),
                           t: int, n_free: int, exact: int, shift: wp.float64) -> int:
    """Newton (exact=1, shift lam W) or Gauss-Newton (exact=0) step into work[t, DIR]; returns 0 if
    that Hessian is not positive definite on the free set.

    Two passes over the free set: (1) assemble the tridiagonal T = L P L^T, A~ and b~ and
    eliminate (LDL^T, forward solves z = L^{-1} [b~, A~]) in the same sweep, accumulating the
    2x2 Woodbury products from the forward solves (A~^T T^{-1} A~ = sum_m zA_m zA_m^T / P_m, and
    A~^T T^{-1} b~ likewise), so the exact inertia (Haynsworth) is known after this pass and a
    Hessian that is not positive definite costs one pass; (2) one back substitution of
    T y = b~ - A~ c (Woodbury: c = S^{-1} A~^T T^{-1} b~, S = I + A~^T T^{-1} A~) fused with the
    step du = (y_m - y_{m-1}) / theta'."""
    if n_free == 0:
        return 1
    sqrt_inv_tau = wp.sqrt(inv_tau)
    qnx = work[t, QX, n]
    qny = work[t, QY, n]
    # pass 1: row m needs D_m, D_{m+1}, b_m, b_{m+1}: carry the next ones
    i = free_index[t, 0]
    tp = work[t, TP, i]
    d = weight[p, i]
    if exact == 1:
        d = d + work[t, TPP, i] * work[t, GT, i]
    d_cur = (d + shift * weight[p, i]) / (tp * tp)
    rb_cur = -work[t, GRAD, i] / tp
    off_prev = F64(0.0)
    ipiv_prev = F64(1.0)
    z0_prev = F64(0.0)
    zx_prev = F64(0.0)
    zy_prev = F64(0.0)
    s11 = F64(1.0)
    s12 = F64(0.0)
    s22 = F64(1.0)
    v1 = F64(0.0)
    v2 = F64(0.0)
    n_neg = int(0)
    for m in range(n_free):
        qix = work[t, QX, i]
        qiy = work[t, QY, i]
        jx = qnx
        jy = qny
        diag = d_cur
        off = F64(0.0)
        rhs = rb_cur
        j = i
        if m < n_free - 1:
            j = free_index[t, m + 1]
            jx = work[t, QX, j]
            jy = work[t, QY, j]
            tpj = work[t, TP, j]
            dj = weight[p, j]
            if exact == 1:
                dj = dj + work[t, TPP, j] * work[t, GT, j]
            d_cur = (dj + shift * weight[p, j]) / (tpj * tpj)
            rb_cur = -work[t, GRAD, j] / tpj
            diag = diag + d_cur
            off = -d_cur
            rhs = rhs - rb_cur
        if exact == 1:
            diag = diag - inv_tau * (rx * (jx - qix) + ry * (jy - qiy))
        piv = diag
        z0 = rhs
        zx = (jx - qix) * sqrt_inv_tau
        zy = (jy - qiy) * sqrt_inv_tau
        row = wp.abs(diag) + wp.abs(off)
        if m > 0:
            lm = off_prev * ipiv_prev
            piv = piv - lm * off_prev
            work[t, LL, m] = lm
            z0 = z0 - lm * z0_prev
            zx = zx - lm * zx_prev
            zy = zy - lm * zy_prev
            row = row + wp.abs(off_prev)
        # singular pivot relative to its own row (the near-tip rows, theta' -> 0 as mu -> 0,
        # are ~1e12 times larger than the others at N = 800: a global scale would reject all)
        if not (wp.abs(piv) > F64(1.0e-13) * row):
            return 0
        if piv < F64(0.0):
            n_neg = n_neg + 1
            if n_neg > 2:
                return 0
        ipiv = F64(1.0) / piv
        s11 = s11 + zx * zx * ipiv
        s12 = s12 + zx * zy * ipiv
        s22 = s22 + zy * zy * ipiv
        v1 = v1 + zx * z0 * ipiv
        v2 = v2 + zy * z0 * ipiv
        work[t, PIV, m] = ipiv
        work[t, Z0, m] = z0
        work[t, ZX, m] = zx
        work[t, ZY, m] = zy
        off_prev = off
        ipiv_prev = ipiv
        z0_prev = z0
        zx_prev = zx
        zy_prev = zy
        i = j
    det = s11 * s22 - s12 * s12
    if not (wp.abs(det) > F64(1.0e-14) * (s11 * s11 + s22 * s22 + F64(1.0e-300))):
        return 0
    n_pos = int(1)
    if det > F64(0.0):
        n_pos = 0
        if s11 + s22 > F64(0.0):
            n_pos = 2
    if n_neg + n_pos != 2:
        return 0  # the exact Hessian is not positive definite on the free set
    c1 = (s22 * v1 - s12 * v2) / det
    c2 = (s11 * v2 - s12 * v1) / det
    # pass 2: back substitution of L^T y = P^{-1} (z0 - zx c1 - zy c2), from the cumulative
    # variables y to du on the way (du_m = (y_m - y_{m-1}) / theta'_m, written once y_{m-1} is known)
    y_next = F64(0.0)
    i_next = int(0)
    slope = F64(0.0)
    for mm in range(n_free):
        m = n_free - 1 - mm
        y = (work[t, Z0, m] - work[t, ZX, m] * c1 - work[t, ZY, m] * c2) * work[t, PIV, m]
        if mm > 0:
            y = y - work[t, LL, m + 1] * y_next
            dn = (y_next - y) / work[t, TP, i_next]
            work[t, DIR, i_next] = dn
            slope = slope + dn * work[t, GRAD, i_next]
        y_next = y
        i_next = free_index[t, m]
    d0 = y_next / work[t, TP, i_next]
    work[t, DIR, i_next] = d0
    slope = slope + d0 * work[t, GRAD, i_next]
    if not (slope < F64(0.0)):
        return 0
    return 1


@wp.kernel
def reach_stage_kernel(
    # model (leading dim 1 = shared, or B)
    gain: wp.array2d(dtype=wp.float64),
    alpha: wp.array2d(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float64),
    lower: wp.array(dtype=wp.float64),
    upper: wp.array(dtype=wp.float64),
    link_length: wp.float64,
    # problem, one row per instance
    target: wp.array2d(dtype=wp.float64),
    tau: wp.array(dtype=wp.float64),
    # solver settings
    n_starts: int,
    tol: wp.float64,
    max_iterations: int,
    tau_first: wp.float64,  # first continuation stage (statics.REACH_TAU_START)
    first_tol: wp.float64,  # KKT tolerance of the first stage when it is not the final one
    # scratch and the state carried from one stage launch to the next
    work: wp.array3d(dtype=wp.float64),
    free_index: wp.array2d(dtype=wp.int32),
    state_f: wp.array2d(dtype=wp.float64),
    state_i: wp.array2d(dtype=wp.int32),
    # in: starts; out: local minimizers (one row per instance x start)
    u_io: wp.array2d(dtype=wp.float64),
    q_out: wp.array3d(dtype=wp.float64),
    cost_out: wp.array(dtype=wp.float64),
    control_cost_out: wp.array(dtype=wp.float64),
    kkt_out: wp.array(dtype=wp.float64),
    iterations_out: wp.array(dtype=wp.int32),
    status_out: wp.array(dtype=wp.int32),
):
    """One tau-continuation stage of projected Newton for min 1/2 sum w u^2 + |q_N - q*|^2/(2 tau)
    (paper eq. js) per (instance, start) thread; the first launch loads the start, the final
    stage writes the outputs. Abandoned (reach_abandon_kernel) and finished threads return."""
    t = wp.tid()
    phase = state_i[t, ST_PHASE]
    if phase >= PHASE_DONE:
        return
    b = t / n_starts
    p = b % gain.shape[0]
    n = gain.shape[1] - 1
    lo = lower[b % lower.shape[0]]
    hi = upper[b % upper.shape[0]]
    tx = target[b, 0]
    ty = target[b, 1]
    tau_final = tau[b]
    control = F64(0.0)
    rx = F64(0.0)
    ry = F64(0.0)
    it = int(0)
    lam_mem = F64(0.0)
    tau_stage = wp.max(tau_final, tau_first)
    if phase == PHASE_NEW:
        load_start(u_io, weight, p, n, lo, hi, work, t)
        control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
        rx = work[t, QX, n] - tx
        ry = work[t, QY, n] - ty
    else:
        control = state_f[t, SF_CONTROL]
        rx = state_f[t, SF_RX]
        ry = state_f[t, SF_RY]
        lam_mem = state_f[t, SF_LAM]
        tau_stage = state_f[t, SF_TAU]
        it = state_i[t, ST_IT]
    # Continuation in tau keeps Newton inside its basin on the narrow valley |q_N - q*| ~ tau.
    final = tau_stage <= tau_final
    stage_tol = stage_tolerance(final, tol)
    if phase == PHASE_NEW and not final:
        stage_tol = wp.max(tol, first_tol)
    inv_tau = F64(1.0) / tau_stage
    cost = control + F64(0.5) * inv_tau * (rx * rx + ry * ry)
    status = int(STATUS_MAX_ITERATIONS)
    kkt = F64(0.0)
    while it <= max_iterations:
        kt = reach_gradient(gain, alpha, weight, p, n, rx, ry, inv_tau, lo, hi, work, t)
        kkt = kt[0]
        if kkt <= stage_tol:
            status = int(STATUS_CONVERGED)
            break
        if it == max_iterations:
            break
        eps_active = wp.min(ACTIVE_EPS, kkt)
        qnx = work[t, QX, n]
        qny = work[t, QY, n]
        # Joints with theta' below TP_REL of the largest (the near-tip joints, mu -> 0) take a
        # diagonal step: in the cumulative variables their huge w/theta'^2 rows would cancel
        # ~log10(ratio^2) digits of their neighbours' pivots (N = 800: 1e12, Newton stalls).
        tp_max = kt[1]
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
                        vx = qnx - work[t, QX, k]
                        vy = qny - work[t, QY, k]
                        work[t, DIR, k] = -gk / (w + tp * tp * inv_tau * (vx * vx + vy * vy))
                    elif work[t, BLK, k] == F64(0.0):
                        free_index[t, n_free] = k
                        n_free = n_free + 1
            ok = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free, 1, F64(0.0))
            if ok == 0:
                # Not positive definite: Levenberg-Marquardt shift H + lam W (W = diag(w), the L2
                # metric, i.e. relative to each joint's control curvature), grown x4 until the
                # exact inertia says PD; lam is remembered across iterations (start at lam/4).
                # The shift taken is the first PD one of the ladder base x 4^k, k = 0 ..
                # LAM_TRIES - 1 (PD is monotone in lam). A start's first search (no memory)
                # enters the ladder at k = LAM_FRESH_K and walks down while PD, else up: the
                # same shift as walking up from k = 0 (x4 steps are exact), ~2-3 tries
                # instead of ~8 (at tau = 1 the fresh shifts are k = 6..8).
                shift = wp.max(lam_mem * LAM_DECAY, LAM_MIN)
                k = int(0)
                if lam_mem == F64(0.0):
                    for kk in range(LAM_FRESH_K):
                        shift = shift * LAM_GROW
                    k = LAM_FRESH_K
                ok = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free, 1, shift)
                if ok == 1:
                    down = int(1)
                    while k > 0 and down == 1:
                        down = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free,
                                                      1, shift * LAM_DECAY)
                        if down == 1:
                            shift = shift * LAM_DECAY
                            k = k - 1
                    if down == 0:  # the last try overwrote the step: recompute it at the PD shift
                        ok = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free,
                                                    1, shift)
                else:
                    while ok == 0 and k < LAM_TRIES - 1:
                        shift = shift * LAM_GROW
                        k = k + 1
                        ok = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free,
                                                    1, shift)
                    if ok == 0:
                        shift = shift * LAM_GROW
                lam_mem = shift
            if ok == 0:
                ok = reach_newton_direction(weight, p, n, rx, ry, inv_tau, work, free_index, t, n_free, 0, F64(0.0))
            if ok == 0:
                gradient_step_on_free(weight, p, work, free_index, t, n_free)
            if block_leaving(work, free_index, t, n_free, lo, hi, BLK) == 0:
                break
        cap_step(work, t, n)
        # Armijo backtracking along the projection arc u(a) = P(u + a d).
        step = F64(1.0)
        accepted = int(0)
        trial_cost = F64(0.0)
        trx = F64(0.0)
        try_ = F64(0.0)
        for ls in range(MAX_BACKTRACKS):
            arc = arc_shape(gain, alpha, weight, p, n, link_length, lo, hi, step, work, t)
            decrease = arc[0]
            trial_control = arc[1]
            trx = work[t, QTX, n] - tx
            try_ = work[t, QTY, n] - ty
            trial_cost = trial_control + F64(0.5) * inv_tau * (trx * trx + try_ * try_)
            if armijo_accepts(trial_cost, cost, decrease, ls):
                accepted = 1
                control = trial_control
                break
            step = step * F64(0.5)
        if accepted == 0:
            status = int(STATUS_STALLED)
            break
        accept_trial(work, t, n)
        cost = trial_cost
        rx = trx
        ry = try_
        it = it + 1
    state_f[t, SF_CONTROL] = control
    state_f[t, SF_RX] = rx
    state_f[t, SF_RY] = ry
    state_f[t, SF_LAM] = lam_mem
    state_f[t, SF_COST] = cost
    state_f[t, SF_KKT] = kkt
    state_i[t, ST_IT] = it
    state_i[t, ST_STATUS] = status
    if final:
        state_i[t, ST_PHASE] = PHASE_DONE
        store_result(work, t, n, cost, control, kkt, it, status, u_io, q_out, cost_out, control_cost_out, kkt_out,
                     iterations_out, status_out)
    else:
        state_f[t, SF_TAU] = next_reach_stage(tau_stage, tau_final)
        state_i[t, ST_PHASE] = PHASE_RUNNING


@wp.kernel
def reach_abandon_kernel(
    gain: wp.array2d(dtype=wp.float64),
    alpha: wp.array2d(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float64),
    lower: wp.array(dtype=wp.float64),
    upper: wp.array(dtype=wp.float64),
    tau: wp.array(dtype=wp.float64),
    n_starts: int,
    ratio: wp.float64,
    margin: wp.float64,
    same_point: wp.float64,
    work: wp.array3d(dtype=wp.float64),
    state_f: wp.array2d(dtype=wp.float64),
    state_i: wp.array2d(dtype=wp.int32),
    u_io: wp.array2d(dtype=wp.float64),
    q_out: wp.array3d(dtype=wp.float64),
    cost_out: wp.array(dtype=wp.float64),
    control_cost_out: wp.array(dtype=wp.float64),
    kkt_out: wp.array(dtype=wp.float64),
    iterations_out: wp.array(dtype=wp.int32),
    status_out: wp.array(dtype=wp.int32),
):
    """After an intermediate stage, per instance, abandon a running start (in start order) whose
    stage cost exceeds ratio x the best stage cost of the instance's running starts + margin
    (equal tau: comparable costs), or whose controls are within same_point (max norm) of an
    earlier running start's (it has reached that start's stage point and would follow it). An
    abandoned start's outputs are its point at abandonment with the cost and KKT residual of
    the FINAL problem (tau), status STATUS_ABANDONED; the instance's best start is never
    abandoned, so at least one start per instance always runs to the end."""
    b = wp.tid()
    t0 = b * n_starts
    best = F64(1.0e300)
    for s in range(n_starts):
        t = t0 + s
        if state_i[t, ST_PHASE] == PHASE_RUNNING:
            best = wp.min(best, state_f[t, SF_COST])
    limit = ratio * best + margin
    p = b % gain.shape[0]
    n = gain.shape[1] - 1
    lo = lower[b % lower.shape[0]]
    hi = upper[b % upper.shape[0]]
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
            rx = state_f[t, SF_RX]
            ry = state_f[t, SF_RY]
            control = state_f[t, SF_CONTROL]
            kt = reach_gradient(gain, alpha, weight, p, n, rx, ry, inv_tau, lo, hi, work, t)
            store_result(work, t, n, control + F64(0.5) * inv_tau * (rx * rx + ry * ry), control, kt[0],
                         state_i[t, ST_IT], STATUS_ABANDONED, u_io, q_out, cost_out, control_cost_out, kkt_out,
                         iterations_out, status_out)


@wp.kernel
def reach_cost_gradient_kernel(
    # model
    gain: wp.array2d(dtype=wp.float64),
    alpha: wp.array2d(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float64),
    link_length: wp.float64,
    # problem
    target: wp.array2d(dtype=wp.float64),
    tau: wp.array(dtype=wp.float64),
    # scratch (work[:, U] holds the controls on input)
    work: wp.array3d(dtype=wp.float64),
    # out
    cost_out: wp.array(dtype=wp.float64),
    grad_out: wp.array2d(dtype=wp.float64),
):
    """J(u) and dJ/du of paper eq. js per instance (closed-form adjoint, CONVENTIONS section 1)."""
    t = wp.tid()
    p = t % gain.shape[0]
    n = gain.shape[1] - 1
    inv_tau = F64(1.0) / tau[t]
    control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
    rx = work[t, QX, n] - target[t, 0]
    ry = work[t, QY, n] - target[t, 1]
    cost_out[t] = control + F64(0.5) * inv_tau * (rx * rx + ry * ry)
    reach_gradient(gain, alpha, weight, p, n, rx, ry, inv_tau, F64(-1.0e300), F64(1.0e300), work, t)
    for k in range(n + 1):
        grad_out[t, k] = work[t, GRAD, k]
