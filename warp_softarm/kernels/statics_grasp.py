"""Static optimal grasping: one Warp thread solves one (instance, start) problem.

Problem (paper eq. contactfunctional, CONVENTIONS section 3) over the controls of the
controlled joints:

    G(u) = 1/2 sum_k w_k u_k^2 + 1/(2 tau) sum_k phi(q_k)^2 (W_in_k [phi < 0] + W_out_k [phi >= 0])

phi the signed distance to the object (negative inside), W_in the trapezoid weights (the
obstacle term chi_inside), W_out the grasp weight mu0 (interval indicators times trapezoid
weights plus unit point masses). phi^2 is C^1 across the boundary (both one-sided derivatives
vanish there); only the second derivative jumps, so Newton's method sees a piecewise-C^2 cost
and the treatment is exact, without smoothing. The kinks of phi itself (medial axis) are
"min of smooth functions" kinks, which local minimizers generically avoid.

Derivatives, with f_k = dG/dq_k and per-node Hessian H_k (O(N) gradient, O(N^2) Hessian):
    dG/dtheta_i = sum_{k>i} (q_k - q_i) x f_k                               (suffix sums)
    d2G/dtheta_i dtheta_j = sum_{k>j} [perp(q_k-q_i)^T H_k perp(q_k-q_j) - f_k.(q_k-q_j)], i <= j.
The projected Newton iteration (:mod:`statics_common`) is the one of :mod:`statics_reach` with a dense Cholesky of the
free-set Hessian; where it is not positive definite, the Levenberg-Marquardt shift H + lam W
with memory of the reach kernel.
"""

from __future__ import annotations

import warp as wp

from .statics_common import (ACTIVE_EPS, ACTIVE_ROUNDS, CS, DIR, GRAD, GT, SN, LAM_DECAY, LAM_GROW, LAM_MIN, LAM_TRIES,
                             MAX_BACKTRACKS, N_COMMON_FIELDS, QTX, QTY,
                             QX, QY, STATUS_CONVERGED, STATUS_MAX_ITERATIONS, STATUS_STALLED, TP, TPP, U, UT,
                             accept_trial, arm_shape, armijo_accepts, at_bound, block_leaving, cap_step, first_stage,
                             gradient_step_on_free, kkt_residual, load_start, next_stage, arc_shape,
                             stage_tolerance, store_result, turning_derivatives)

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Per-thread fields after the common ones (statics_common: U ... TPP, GT = dG/dtheta, SN, CS, SNT, CST; 0..14).
FX = wp.constant(15)  # node force f_k = dG/dq_k
FY = wp.constant(16)
HA = wp.constant(17)  # per-node Hessian H_k = HA n n^T + HB (I - n n^T), normal n
HB = wp.constant(18)
NX = wp.constant(19)
NY = wp.constant(20)
S0 = wp.constant(21)  # suffix sums over k > j
S1X = wp.constant(22)
S1Y = wp.constant(23)
S2XX = wp.constant(24)
S2XY = wp.constant(25)
S2YY = wp.constant(26)
PS = wp.constant(27)
FSX = wp.constant(28)
FSY = wp.constant(29)
BLK = wp.constant(30)
SOL = wp.constant(31)
N_FIELDS = 32
assert N_COMMON_FIELDS == 15

OBJECT_CIRCLE = 0
OBJECT_POLYGON = 1


@wp.func
def signed_distance(kind: int, cx: wp.float64, cy: wp.float64, radius: wp.float64,
                    verts: wp.array3d(dtype=wp.float64), o: int, nv: int,
                    x: wp.float64, y: wp.float64) -> wp.vec4d:
    """(phi, n_x, n_y, h): signed distance (< 0 inside), its gradient n, and h with
    phi * Hess(phi) = h (I - n n^T) (circle: h = phi/|q-c|; polygon edge: 0; vertex: 1)."""
    if kind == OBJECT_CIRCLE:
        dx = x - cx
        dy = y - cy
        d = wp.sqrt(dx * dx + dy * dy)
        if d < F64(1.0e-300):
            return wp.vec4d(-radius, F64(1.0), F64(0.0), F64(0.0))
        phi = d - radius
        return wp.vec4d(phi, dx / d, dy / d, phi / d)
    # polygon (counter-clockwise vertices): nearest feature + even-odd inside test
    best = F64(1.0e300)
    px = F64(0.0)
    py = F64(0.0)
    vertex = int(0)
    enx = F64(0.0)
    eny = F64(0.0)
    inside = int(0)
    for e in range(nv):
        ax = verts[o, e, 0]
        ay = verts[o, e, 1]
        e2 = (e + 1) % nv
        bx = verts[o, e2, 0]
        by = verts[o, e2, 1]
        ex = bx - ax
        ey = by - ay
        len2 = ex * ex + ey * ey
        s = ((x - ax) * ex + (y - ay) * ey) / len2
        is_vertex = int(0)
        if s <= F64(0.0):
            s = F64(0.0)
            is_vertex = 1
        if s >= F64(1.0):
            s = F64(1.0)
            is_vertex = 1
        cxp = ax + s * ex
        cyp = ay + s * ey
        d2 = (x - cxp) * (x - cxp) + (y - cyp) * (y - cyp)
        if d2 < best:
            best = d2
            px = cxp
            py = cyp
            vertex = is_vertex
            ln = wp.sqrt(len2)
            enx = ey / ln
            eny = -ex / ln
        if (ay > y) != (by > y):
            xc = ax + (y - ay) * ex / ey
            if x < xc:
                inside = 1 - inside
    d = wp.sqrt(best)
    sign = F64(1.0)
    if inside == 1:
        sign = F64(-1.0)
    if d < F64(1.0e-300):
        return wp.vec4d(F64(0.0), enx, eny, F64(0.0))
    h = F64(0.0)
    if vertex == 1:
        h = F64(1.0)
    return wp.vec4d(sign * d, sign * (x - px) / d, sign * (y - py) / d, h)


@wp.func
def grasp_penalty(kind: int, cx: wp.float64, cy: wp.float64, radius: wp.float64,
                  verts: wp.array3d(dtype=wp.float64), o: int, nv: int,
                  w_in: wp.array2d(dtype=wp.float64), w_out: wp.array2d(dtype=wp.float64), pw: int, n: int,
                  inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), t: int, fqx: int, fqy: int,
                  derivatives: int) -> wp.float64:
    """1/(2 tau) sum_k W_k phi_k^2 (paper eq. contactfunctional); with derivatives=1 also f_k, H_k."""
    total = F64(0.0)
    for k in range(n + 1):
        x = work[t, fqx, k]
        y = work[t, fqy, k]
        sd = signed_distance(kind, cx, cy, radius, verts, o, nv, x, y)
        phi = sd[0]
        wk = w_out[pw, k]
        if phi < F64(0.0):
            wk = w_in[pw, k]
        total = total + F64(0.5) * inv_tau * wk * phi * phi
        if derivatives == 1:
            a = inv_tau * wk
            work[t, FX, k] = a * phi * sd[1]
            work[t, FY, k] = a * phi * sd[2]
            work[t, HA, k] = a
            work[t, HB, k] = a * sd[3]
            work[t, NX, k] = sd[1]
            work[t, NY, k] = sd[2]
    return total


@wp.func
def grasp_gradient(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
                   weight: wp.array2d(dtype=wp.float64), p: int, n: int,
                   work: wp.array3d(dtype=wp.float64), t: int):
    """Suffix sums, dG/dtheta_i = Q_i - q_i x F_i and dG/du = w u + theta' dG/dtheta (f_k, H_k set)."""
    s0 = F64(0.0)
    s1x = F64(0.0)
    s1y = F64(0.0)
    s2xx = F64(0.0)
    s2xy = F64(0.0)
    s2yy = F64(0.0)
    ps = F64(0.0)
    fsx = F64(0.0)
    fsy = F64(0.0)
    qs = F64(0.0)
    for jj in range(n + 1):
        j = n - jj
        qx = work[t, QX, j]
        qy = work[t, QY, j]
        work[t, S0, j] = s0
        work[t, S1X, j] = s1x
        work[t, S1Y, j] = s1y
        work[t, S2XX, j] = s2xx
        work[t, S2XY, j] = s2xy
        work[t, S2YY, j] = s2yy
        work[t, PS, j] = ps
        work[t, FSX, j] = fsx
        work[t, FSY, j] = fsy
        work[t, GT, j] = qs - (qx * fsy - qy * fsx)
        # node j joins the suffix: Ht = P^T H P = HB n n^T + HA (I - n n^T)
        fx = work[t, FX, j]
        fy = work[t, FY, j]
        nx = work[t, NX, j]
        ny = work[t, NY, j]
        ha = work[t, HA, j]
        hb = work[t, HB, j]
        hxx = hb * nx * nx + ha * (F64(1.0) - nx * nx)
        hxy = (hb - ha) * nx * ny
        hyy = hb * ny * ny + ha * (F64(1.0) - ny * ny)
        hqx = hxx * qx + hxy * qy
        hqy = hxy * qx + hyy * qy
        s0 = s0 + qx * hqx + qy * hqy
        s1x = s1x + hqx
        s1y = s1y + hqy
        s2xx = s2xx + hxx
        s2xy = s2xy + hxy
        s2yy = s2yy + hyy
        ps = ps + fx * qx + fy * qy
        fsx = fsx + fx
        fsy = fsy + fy
        qs = qs + (qx * fy - qy * fx)
    for k in range(n + 1):
        work[t, GRAD, k] = F64(0.0)
        work[t, TP, k] = F64(0.0)
        work[t, TPP, k] = F64(0.0)
        if k < n:
            w = weight[p, k]
            if w > F64(0.0):
                uk = work[t, U, k]
                td = turning_derivatives(gain[p, k], alpha[p, k], uk, work[t, SN, k], work[t, CS, k])
                tp = td[0]
                work[t, TP, k] = tp
                work[t, TPP, k] = td[1]
                work[t, GRAD, k] = w * uk + tp * work[t, GT, k]


@wp.func
def grasp_theta_hessian(work: wp.array3d(dtype=wp.float64), t: int, i: int, j: int) -> wp.float64:
    """d2G/dtheta_i dtheta_j for i <= j from the suffix sums at j."""
    qix = work[t, QX, i]
    qiy = work[t, QY, i]
    qjx = work[t, QX, j]
    qjy = work[t, QY, j]
    val = work[t, S0, j] - ((qix + qjx) * work[t, S1X, j] + (qiy + qjy) * work[t, S1Y, j])
    val = val + qix * (work[t, S2XX, j] * qjx + work[t, S2XY, j] * qjy)
    val = val + qiy * (work[t, S2XY, j] * qjx + work[t, S2YY, j] * qjy)
    val = val - work[t, PS, j] + work[t, FSX, j] * qjx + work[t, FSY, j] * qjy
    return val


@wp.func
def grasp_cholesky_solve(hess: wp.array3d(dtype=wp.float64), chol: wp.array3d(dtype=wp.float64),
                         weight: wp.array2d(dtype=wp.float64), p: int, work: wp.array3d(dtype=wp.float64),
                         free_index: wp.array2d(dtype=wp.int32), t: int, n_free: int, shift: wp.float64,
                         scale: wp.float64) -> int:
    """Cholesky of H + shift W on the free set (W = diag(w)) and the step -(H + shift W)^{-1} g into
    work[t, DIR]; returns 0 (nothing written) if a pivot is not > 1e-14 scale."""
    for j in range(n_free):
        acc = hess[t, j, j] + shift * weight[p, free_index[t, j]]
        for k in range(j):
            acc = acc - chol[t, j, k] * chol[t, j, k]
        if not (acc > F64(1.0e-14) * scale):
            return 0
        ljj = wp.sqrt(acc)
        chol[t, j, j] = ljj
        for i in range(j + 1, n_free):
            acc2 = hess[t, i, j]
            for k in range(j):
                acc2 = acc2 - chol[t, i, k] * chol[t, j, k]
            chol[t, i, j] = acc2 / ljj
    # forward / back substitution of L L^T d = -g
    for m in range(n_free):
        acc = -work[t, GRAD, free_index[t, m]]
        for k in range(m):
            acc = acc - chol[t, m, k] * work[t, SOL, k]
        work[t, SOL, m] = acc / chol[t, m, m]
    for mm in range(n_free):
        m = n_free - 1 - mm
        acc = work[t, SOL, m]
        for k in range(m + 1, n_free):
            acc = acc - chol[t, k, m] * work[t, SOL, k]
        work[t, SOL, m] = acc / chol[t, m, m]
    for m in range(n_free):
        work[t, DIR, free_index[t, m]] = work[t, SOL, m]
    return 1


@wp.func
def grasp_newton_direction(weight: wp.array2d(dtype=wp.float64), p: int, work: wp.array3d(dtype=wp.float64),
                           free_index: wp.array2d(dtype=wp.int32), hess: wp.array3d(dtype=wp.float64),
                           chol: wp.array3d(dtype=wp.float64), t: int, n_free: int,
                           lam_mem: wp.float64) -> wp.vec2d:
    """Dense Newton step on the free set into work[t, DIR]: the exact Hessian if it is positive
    definite, else Levenberg-Marquardt H + lam W (W = diag(w), the L2 metric, as in statics_reach),
    lam = max(lam_mem / 4, LAM_MIN) grown x4 until Cholesky succeeds. Returns (ok, lam to remember)."""
    if n_free == 0:
        return wp.vec2d(F64(1.0), lam_mem)
    scale = F64(0.0)
    for m in range(n_free):
        i = free_index[t, m]
        tpi = work[t, TP, i]
        for mm in range(m, n_free):
            j = free_index[t, mm]
            h = tpi * work[t, TP, j] * grasp_theta_hessian(work, t, i, j)
            if mm == m:
                h = h + weight[p, i] + work[t, TPP, i] * work[t, GT, i]
                scale = scale + wp.abs(h)
            hess[t, m, mm] = h
            hess[t, mm, m] = h
    scale = scale / F64(n_free)
    if grasp_cholesky_solve(hess, chol, weight, p, work, free_index, t, n_free, F64(0.0), scale) == 1:
        return wp.vec2d(F64(1.0), lam_mem)
    shift = wp.max(lam_mem * LAM_DECAY, LAM_MIN)
    for tries in range(LAM_TRIES):
        if grasp_cholesky_solve(hess, chol, weight, p, work, free_index, t, n_free, shift, scale) == 1:
            return wp.vec2d(F64(1.0), shift)
        shift = shift * LAM_GROW
    return wp.vec2d(F64(0.0), shift)


@wp.kernel
def solve_grasp_kernel(
    # model (leading dim 1 = shared, or B)
    gain: wp.array2d(dtype=wp.float64),
    alpha: wp.array2d(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float64),
    lower: wp.array(dtype=wp.float64),
    upper: wp.array(dtype=wp.float64),
    link_length: wp.float64,
    # object and grasp weights (leading dim 1 or B)
    obj_kind: wp.array(dtype=wp.int32),
    obj_circle: wp.array2d(dtype=wp.float64),
    obj_verts: wp.array3d(dtype=wp.float64),
    obj_nverts: wp.array(dtype=wp.int32),
    w_in: wp.array2d(dtype=wp.float64),
    w_out: wp.array2d(dtype=wp.float64),
    tau: wp.array(dtype=wp.float64),
    # solver settings
    n_starts: int,
    tol: wp.float64,
    max_iterations: int,
    # scratch
    work: wp.array3d(dtype=wp.float64),
    free_index: wp.array2d(dtype=wp.int32),
    hess: wp.array3d(dtype=wp.float64),
    chol: wp.array3d(dtype=wp.float64),
    # in: starts; out: local minimizers
    u_io: wp.array2d(dtype=wp.float64),
    q_out: wp.array3d(dtype=wp.float64),
    cost_out: wp.array(dtype=wp.float64),
    control_cost_out: wp.array(dtype=wp.float64),
    kkt_out: wp.array(dtype=wp.float64),
    iterations_out: wp.array(dtype=wp.int32),
    status_out: wp.array(dtype=wp.int32),
):
    """Projected Newton for the grasp cost G (paper eq. contactfunctional) per (instance, start)."""
    t = wp.tid()
    b = t / n_starts
    p = b % gain.shape[0]
    n = gain.shape[1] - 1
    lo = lower[b % lower.shape[0]]
    hi = upper[b % upper.shape[0]]
    o = b % obj_kind.shape[0]
    kind = obj_kind[o]
    cx = obj_circle[o, 0]
    cy = obj_circle[o, 1]
    radius = obj_circle[o, 2]
    nv = obj_nverts[o]
    pw = b % w_in.shape[0]
    load_start(u_io, weight, p, n, lo, hi, work, t)
    control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
    cost = F64(0.0)
    status = int(STATUS_MAX_ITERATIONS)
    kkt = F64(0.0)
    it = int(0)
    tau_final = tau[b]
    tau_stage = first_stage(tau_final)
    done = int(0)
    lam_mem = F64(0.0)
    while done == 0:
        final = tau_stage <= tau_final
        stage_tol = stage_tolerance(final, tol)
        inv_tau = F64(1.0) / tau_stage
        cost = control + grasp_penalty(kind, cx, cy, radius, obj_verts, o, nv, w_in, w_out, pw, n, inv_tau,
                                       work, t, QX, QY, 1)
        status = int(STATUS_MAX_ITERATIONS)
        while it <= max_iterations:
            grasp_penalty(kind, cx, cy, radius, obj_verts, o, nv, w_in, w_out, pw, n, inv_tau, work, t, QX, QY, 1)
            grasp_gradient(gain, alpha, weight, p, n, work, t)
            kkt = kkt_residual(weight, p, n, lo, hi, work, t)
            if kkt <= stage_tol:
                status = int(STATUS_CONVERGED)
                break
            if it == max_iterations:
                break
            eps_active = wp.min(ACTIVE_EPS, kkt)
            for k in range(n):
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
                        if at_bound(uk, gk, lo, hi, eps_active) or wp.abs(work[t, TP, k]) < F64(1.0e-10):
                            work[t, DIR, k] = -gk / w
                        elif work[t, BLK, k] == F64(0.0):
                            free_index[t, n_free] = k
                            n_free = n_free + 1
                res = grasp_newton_direction(weight, p, work, free_index, hess, chol, t, n_free, lam_mem)
                lam_mem = res[1]
                if res[0] == F64(0.0):
                    gradient_step_on_free(weight, p, work, free_index, t, n_free)
                if block_leaving(work, free_index, t, n_free, lo, hi, BLK) == 0:
                    break
            cap_step(work, t, n)
            step = F64(1.0)
            accepted = int(0)
            trial_cost = F64(0.0)
            trial_control = F64(0.0)
            for ls in range(MAX_BACKTRACKS):
                arc = arc_shape(gain, alpha, weight, p, n, link_length, lo, hi, step, work, t)
                decrease = arc[0]
                trial_control = arc[1]
                trial_cost = trial_control + grasp_penalty(kind, cx, cy, radius, obj_verts, o, nv, w_in, w_out, pw,
                                                           n, inv_tau, work, t, QTX, QTY, 0)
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
        if final:
            done = 1
        else:
            tau_stage = next_stage(tau_stage, tau_final)
    store_result(work, t, n, cost, control, kkt, it, status, u_io, q_out, cost_out, control_cost_out, kkt_out,
                 iterations_out, status_out)


@wp.kernel
def grasp_cost_gradient_kernel(
    # model
    gain: wp.array2d(dtype=wp.float64),
    alpha: wp.array2d(dtype=wp.float64),
    weight: wp.array2d(dtype=wp.float64),
    link_length: wp.float64,
    # object and weights
    obj_kind: wp.array(dtype=wp.int32),
    obj_circle: wp.array2d(dtype=wp.float64),
    obj_verts: wp.array3d(dtype=wp.float64),
    obj_nverts: wp.array(dtype=wp.int32),
    w_in: wp.array2d(dtype=wp.float64),
    w_out: wp.array2d(dtype=wp.float64),
    tau: wp.array(dtype=wp.float64),
    # scratch (work[:, U] holds the controls)
    work: wp.array3d(dtype=wp.float64),
    # out
    cost_out: wp.array(dtype=wp.float64),
    grad_out: wp.array2d(dtype=wp.float64),
    min_distance_out: wp.array(dtype=wp.float64),
):
    """G(u), dG/du (paper eq. contactfunctional) and min_k phi(q_k) per instance."""
    t = wp.tid()
    p = t % gain.shape[0]
    n = gain.shape[1] - 1
    o = t % obj_kind.shape[0]
    pw = t % w_in.shape[0]
    inv_tau = F64(1.0) / tau[t]
    control = arm_shape(gain, alpha, weight, p, n, link_length, work, t, U, QX, QY)
    pen = grasp_penalty(obj_kind[o], obj_circle[o, 0], obj_circle[o, 1], obj_circle[o, 2], obj_verts, o,
                        obj_nverts[o], w_in, w_out, pw, n, inv_tau, work, t, QX, QY, 1)
    cost_out[t] = control + pen
    grasp_gradient(gain, alpha, weight, p, n, work, t)
    dmin = F64(1.0e300)
    for k in range(n + 1):
        grad_out[t, k] = work[t, GRAD, k]
        sd = signed_distance(obj_kind[o], obj_circle[o, 0], obj_circle[o, 1], obj_circle[o, 2], obj_verts, o,
                             obj_nverts[o], work[t, QX, k], work[t, QY, k])
        dmin = wp.min(dmin, sd[0])
    min_distance_out[t] = dmin
