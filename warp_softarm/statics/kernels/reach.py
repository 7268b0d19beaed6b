"""Static optimal reachability: one Warp thread solves one (instance, start) problem.

Problem (paper eq. js, docs/conventions.md sections 1 and 3), over the controls u_k of the controlled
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

The outer method (Bertsekas' projected Newton with tau continuation, the LM ladder, the near-tip
rule, abandoning, the KKT stop) is the skeleton of :mod:`statics_newton`; this module supplies the
problem: its data (:data:`ReachData`), the penalty, the gradient pass, the diagonal step's
curvature and the structured Newton direction (:data:`KERNELS`).
"""

import warp as wp

from warp_softarm.statics.kernels.common import (CS, DIR, GRAD, GT, N_COMMON_FIELDS, QX, QY, SN, TP, TPP, U, chain_rule, no_control,
                             wp_struct)
from warp_softarm.statics.kernels.newton import projected_newton

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Fields of the per-thread scratch array work[thread, field, joint] after the common ones
# (statics_common: U, UT, DIR, GRAD, QX, QY, QTX, QTY, TP, TPP, GT, SN, CS, SNT, CST, BLK = 0..15).
PIV = wp.constant(16)  # inverse LDL^T pivots of the tridiagonal T
LL = wp.constant(17)  # LDL^T multipliers
Z0 = wp.constant(18)  # L^{-1} b~ (forward solve)
ZX = wp.constant(19)  # L^{-1} A~_x
ZY = wp.constant(20)  # L^{-1} A~_y
N_FIELDS = 21
assert N_COMMON_FIELDS == 16

COS_BY_SQRT = wp.constant(wp.float64(1.0))  # |alpha u| below this: cos(alpha u) = sqrt(1 - sin^2)


ReachData = wp_struct("ReachData", "The reach problem's rows: the target q* of every instance, (B, 2).", __name__,
                      target=wp.array2d(dtype=wp.float64))


@wp.func
def reach_residual(data: ReachData, b: int, n: int, work: wp.array3d(dtype=wp.float64), t: int, fqx: int,
                   fqy: int) -> wp.vec2d:
    """r = q_N - q* at the positions work[t, fqx/fqy]."""
    return wp.vec2d(work[t, fqx, n] - data.target[b, 0], work[t, fqy, n] - data.target[b, 1])


@wp.func
def reach_penalty(data: ReachData, b: int, n: int, inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), t: int,
                  fqx: int, fqy: int) -> wp.float64:
    """|q_N - q*|^2 / (2 tau) (paper eq. js)."""
    r = reach_residual(data, b, n, work, t, fqx, fqy)
    return F64(0.5) * inv_tau * (r[0] * r[0] + r[1] * r[1])


@wp.func
def reach_diagonal(data: ReachData, b: int, n: int, inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), t: int,
                   k: int) -> wp.float64:
    """Gauss-Newton curvature of the penalty in u_k alone: theta'^2 |q_N - q_k|^2 / tau."""
    tp = work[t, TP, k]
    vx = work[t, QX, n] - work[t, QX, k]
    vy = work[t, QY, n] - work[t, QY, k]
    return tp * tp * inv_tau * (vx * vx + vy * vy)


@wp.func
def reach_prepare(weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: ReachData, b: int,
                  inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32),
                  t: int, n_free: int, hess: wp.array3d(dtype=wp.float64),
                  chol: wp.array3d(dtype=wp.float64)) -> wp.float64:
    """Nothing to assemble: the structured direction works from the gradient pass's fields."""
    return F64(0.0)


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
                   weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: ReachData, b: int,
                   inv_tau: wp.float64, lo: wp.float64, hi: wp.float64,
                   work: wp.array3d(dtype=wp.float64), t: int) -> wp.vec2d:
    """theta', theta'' and dJ/du = w u + theta' (1/tau) (q_N - q_k) x r into work[t, TP/TPP/GT/GRAD];
    returns (KKT residual, max |theta'|), one pass."""
    r = reach_residual(data, b, n, work, t, QX, QY)
    rx = r[0]
    ry = r[1]
    qnx = work[t, QX, n]
    qny = work[t, QY, n]
    acc = wp.vec2d(F64(0.0), F64(0.0))
    for k in range(n + 1):
        w = weight[p, k]
        if k < n and w > F64(0.0):
            uk = work[t, U, k]
            td = reach_turning_derivatives(gain[p, k], alpha[p, k], uk, work[t, SN, k], work[t, CS, k])
            vx = qnx - work[t, QX, k]
            vy = qny - work[t, QY, k]
            acc = chain_rule(work, t, k, w, uk, td, inv_tau * (vx * ry - vy * rx), lo, hi, acc)
        else:
            no_control(work, t, k)
    return acc


@wp.func
def cumulative_row(weight: wp.array2d(dtype=wp.float64), p: int, work: wp.array3d(dtype=wp.float64), t: int, i: int,
                   exact: int, shift: wp.float64) -> wp.vec2d:
    """Joint i's diagonal (D_i + shift w_i) / theta'^2 and right-hand side -g_i / theta' in the
    cumulative variables (D_i = w_i + theta'' dJ/dtheta for the exact Hessian, w_i for Gauss-Newton)."""
    tp = work[t, TP, i]
    d = weight[p, i]
    if exact == 1:
        d = d + work[t, TPP, i] * work[t, GT, i]
    return wp.vec2d((d + shift * weight[p, i]) / (tp * tp), -work[t, GRAD, i] / tp)


@wp.func
def reach_newton_direction(weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: ReachData, b: int,
                           inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64),
                           free_index: wp.array2d(dtype=wp.int32), t: int, n_free: int, exact: int,
                           shift: wp.float64, prep: wp.float64, hess: wp.array3d(dtype=wp.float64),
                           chol: wp.array3d(dtype=wp.float64)) -> int:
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
    r = reach_residual(data, b, n, work, t, QX, QY)
    rx = r[0]
    ry = r[1]
    sqrt_inv_tau = wp.sqrt(inv_tau)
    qnx = work[t, QX, n]
    qny = work[t, QY, n]
    # pass 1: row m needs D_m, D_{m+1}, b_m, b_{m+1}: carry the next ones
    i = free_index[t, 0]
    row0 = cumulative_row(weight, p, work, t, i, exact, shift)
    d_cur = row0[0]
    rb_cur = row0[1]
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
            row_j = cumulative_row(weight, p, work, t, j, exact, shift)
            d_cur = row_j[0]
            rb_cur = row_j[1]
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


KERNELS = projected_newton(ReachData, reach_penalty, reach_gradient, reach_diagonal, reach_prepare,
                           reach_newton_direction)
