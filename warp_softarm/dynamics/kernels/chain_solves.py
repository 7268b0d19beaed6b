"""Tridiagonal solves over a chain: the RATTLE projections and their implicit adjoints.

The link-length constraints C_k = |d_k|^2 - l^2 (d_k = q_k - q_{k-1}, k = 1..N) couple only
neighbouring links, so every linear system of a projection or of its adjoint is tridiagonal in k
and is solved by the Thomas algorithm along the chain (forward sweep k = 1..N, back substitution
k = N..1). The row-level pieces below (one Thomas row, one back-substitution row, a row of
G(d) W G(r)^T, a row of W G^T x) are generic like the terms of :mod:`.physics` (one arm, or K arms
in vector lanes by components) and shared by the one-arm rollout (:mod:`.rollout`), the vector
lanes (:mod:`.rollout_groups`), the taped per-step kernels (:mod:`.taped_step`) and the
hand-written adjoint (:mod:`.fused_adjoint`); the whole-chain functions are the fixed-iteration
projections and their adjoints that the taped replay launches as kernels and the fused adjoint
calls inline (see :mod:`.taped_step` for the equations).

The whole-chain functions work on one arm (rows ``[arm, k]`` of per-arm arrays).
"""


import types as _pytypes
from typing import Any

import warp as wp

from warp_softarm.physics.terms import physics, precision_factory


@precision_factory
def chain_solves(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the chain solve functions."""
    P = physics(precision)
    R, V = P.real, P.vec2
    Vec2Rows, RealRows, JointRows = P.Vec2Rows, P.RealRows, P.JointRows
    times, reciprocal, dot_xy = P.times, P.reciprocal, P.dot_xy

    @wp.func
    def thomas_row(lower: Any, diag: Any, upper: Any, rhs: Any, c_prev: Any, d_prev: Any):
        """c_k = u_k / (b_k - l_k c_{k-1}), d_k = (r_k - l_k d_{k-1}) / (b_k - l_k c_{k-1}) (forward sweep).

        One reciprocal per row: the sweep is a chain of dependent divisions (latency-bound).
        """
        inv = reciprocal(diag - times(lower, c_prev))
        return times(upper, inv), times(rhs - times(lower, d_prev), inv)

    @wp.func
    def back_substitute(c_k: Any, d_k: Any, x_next: Any):
        """x_k = d_k - c_k x_{k+1} (Thomas back substitution)."""
        return d_k - times(c_k, x_next)

    @wp.func
    def jacobian_row_xy(w_prev: Any, w_k: Any, dx: Any, dy: Any, rpx: Any, rpy: Any, rx: Any, ry: Any,
                        rnx: Any, rny: Any):
        """Row k of G(d) W G(r)^T: (-w_{k-1} d_k.r_{k-1}, (w_{k-1} + w_k) d_k.r_k, -w_k d_k.r_{k+1})."""
        return (-times(w_prev, dot_xy(dx, dy, rpx, rpy)), times(w_k + w_prev, dot_xy(dx, dy, rx, ry)),
                -times(w_k, dot_xy(dx, dy, rnx, rny)))

    @wp.func
    def jacobian_row(w_prev: R, w_k: R, d: V, r_prev: V, r: V, r_next: V):
        """Row k of G(d) W G(r)^T of one arm (d = r: A = G W G^T of the velocity projection)."""
        return jacobian_row_xy(w_prev, w_k, d[0], d[1], r_prev[0], r_prev[1], r[0], r[1], r_next[0], r_next[1])

    @wp.func
    def sweep_row_xy(w_prev: Any, w_k: Any, dx: Any, dy: Any, rpx: Any, rpy: Any, rx: Any, ry: Any, rnx: Any,
                     rny: Any, row_scale: R, rhs: Any, c_prev: Any, d_prev: Any, cp: Any, dp: Any, i: int, k: int):
        """Row k of the forward sweep of (row_scale G(d) W G(r)^T) y = rhs, kept in row (i, k) of (cp, dp)
        for the back substitution (by components: one arm or lanes)."""
        lower, diag, upper = jacobian_row_xy(w_prev, w_k, dx, dy, rpx, rpy, rx, ry, rnx, rny)
        c_k, d_k = thomas_row(row_scale * lower, row_scale * diag, row_scale * upper, rhs, c_prev, d_prev)
        cp[i, k] = c_k
        dp[i, k] = d_k
        return c_k, d_k

    @wp.func
    def sweep_row(w_prev: R, w_k: R, d: V, r_prev: V, r: V, r_next: V, row_scale: R, rhs: R, c_prev: R, d_prev: R,
                  cp: RealRows, dp: RealRows, arm: int, k: int):
        """sweep_row_xy of one arm."""
        return sweep_row_xy(w_prev, w_k, d[0], d[1], r_prev[0], r_prev[1], r[0], r[1], r_next[0], r_next[1],
                            row_scale, rhs, c_prev, d_prev, cp, dp, arm, k)

    @wp.func
    def constraint_impulse(w_k: Any, x_k: Any, d_k: Any, x_next: Any, d_next: Any):
        """Row k of W G^T x: w_k (x_k d_k - x_{k+1} d_{k+1}) (d a vec2, or one component in lanes)."""
        return times(w_k, times(x_k, d_k) - times(x_next, d_next))

    @wp.func
    def link_or_zero(q: Vec2Rows, arm: int, k: int, n: int) -> V:
        """d_k for k <= N, 0 beyond the tip (no constraint N+1)."""
        if k > n:
            return V(R(0.0), R(0.0))
        return q[arm, k] - q[arm, k - 1]

    @wp.func
    def weighted_difference(joint: JointRows, pa: int, x: Vec2Rows, arm: int, k: int) -> V:
        """w_k x_k - w_{k-1} x_{k-1} (G^T of a weighted row; w_0 = 0 at the clamp)."""
        wx_prev = V(R(0.0), R(0.0))
        if k >= 2:
            wx_prev = joint[pa, k - 1].inv_mass * x[arm, k - 1]
        return joint[pa, k].inv_mass * x[arm, k] - wx_prev

    @wp.func
    def constraint_sweep(joint: JointRows, pa: int, arm: int, n: int, d_pos: Vec2Rows, r_pos: Vec2Rows,
                         row_scale: R, residual: int, link_length: R, x: Vec2Rows, rhs_scale: R, weighted: int,
                         cp: RealRows, dp: RealRows):
        """Forward sweep of (row_scale G(d) W G(r)^T) y = rhs, d_k and r_k the links of d_pos and r_pos.

        rhs_k = l^2 - |d_k|^2 (residual != 0: a Newton step of the position projection), else
        rhs_scale d_k . (x_k - x_{k-1}) with x (weighted = 0) or W x (weighted = 1; w_0 x_0 = 0).
        """
        l2 = link_length * link_length
        cprev = R(0.0)
        dprev = R(0.0)
        w_prev = R(0.0)  # inverse mass of the clamp: row 1 has no lower entry
        r_prev = V(R(0.0), R(0.0))
        r = r_pos[arm, 1] - r_pos[arm, 0]
        x_prev = V(R(0.0), R(0.0))
        if weighted == 0:
            x_prev = x[arm, 0]
        for k in range(1, n + 1):
            w_k = joint[pa, k].inv_mass
            d = d_pos[arm, k] - d_pos[arm, k - 1]
            r_next = link_or_zero(r_pos, arm, k + 1, n)
            rhs = l2 - wp.dot(d, d)
            if residual == 0:
                xk = x[arm, k]
                if weighted != 0:
                    xk = w_k * xk
                rhs = rhs_scale * wp.dot(d, xk - x_prev)
                x_prev = xk
            cprev, dprev = sweep_row(w_prev, w_k, d, r_prev, r, r_next, row_scale, rhs, cprev, dprev, cp, dp, arm, k)
            w_prev = w_k
            r_prev = r
            r = r_next

    @wp.func
    def position_newton_sweep(joint: JointRows, pa: int, arm: int, n: int, link_length: R, q_new: Vec2Rows,
                              q: Vec2Rows, cp: RealRows, dp: RealRows):
        """Forward sweep of one Newton step of the position projection: M dlambda = -C(q'), M = 2 G(q') W G(q)^T."""
        constraint_sweep(joint, pa, arm, n, q_new, q, R(2.0), 1, link_length, q, R(0.0), 0, cp, dp)

    @wp.func
    def velocity_sweep(joint: JointRows, pa: int, arm: int, n: int, q: Vec2Rows, x: Vec2Rows, weighted: int,
                       rhs_sign: R, cp: RealRows, dp: RealRows):
        """Forward sweep of A y = rhs_sign G x (weighted = 0) or rhs_sign G W x (weighted = 1), A = G W G^T."""
        constraint_sweep(joint, pa, arm, n, q, q, R(1.0), 0, R(0.0), x, rhs_sign, weighted, cp, dp)

    @wp.func
    def apply_impulses(joint: JointRows, pa: int, arm: int, n: int, links: Vec2Rows, cp: RealRows, dp: RealRows,
                       weight: R, mass_weighted: int, x_in: Vec2Rows, x_out: Vec2Rows, scale: R, mult_mode: int,
                       mult_out: RealRows):
        """Back substitution fused with x_out = x_in + weight W G^T y (G: the links of ``links``; W = 1
        unless mass_weighted); mult_out = scale y (mult_mode 0), += scale y (1: the Newton iterations'
        sum) or nothing (2). x_out may alias x_in, mult_out may alias dp (row k is read first)."""
        y_next = R(0.0)
        r_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            y = back_substitute(cp[arm, kb], dp[arm, kb], y_next)
            r_k = links[arm, kb] - links[arm, kb - 1]
            w = weight
            if mass_weighted != 0:
                w = weight * joint[pa, kb].inv_mass
            x_out[arm, kb] = x_in[arm, kb] + constraint_impulse(w, y, r_k, y_next, r_next)
            if mult_mode == 0:
                mult_out[arm, kb] = scale * y
            elif mult_mode == 1:
                mult_out[arm, kb] = scale * y + mult_out[arm, kb]
            y_next = y
            r_next = r_k

    @wp.func
    def project_positions(joint: JointRows, pa: int, arm: int, n: int, link_length: R, step: R, iterations: int,
                          q: Vec2Rows, qp: Vec2Rows, vh: Vec2Rows, cp: RealRows, dp: RealRows,
                          q_out: Vec2Rows, vp_out: Vec2Rows, lam_out: RealRows):
        """q' = qp + W R^T lambda, |d_k(q')| = l (fixed Newton iterations from the drift); vp = vh + (q' - qp)/h."""
        for k in range(n + 1):
            q_out[arm, k] = qp[arm, k]
            lam_out[arm, k] = R(0.0)
        for it in range(iterations):
            position_newton_sweep(joint, pa, arm, n, link_length, q_out, q, cp, dp)
            apply_impulses(joint, pa, arm, n, q, cp, dp, R(1.0), 1, q_out, q_out, R(1.0), 1, lam_out)
        inv_step = R(1.0) / step
        for k in range(n + 1):
            vp_out[arm, k] = vh[arm, k] + inv_step * (q_out[arm, k] - qp[arm, k])

    @wp.func
    def project_positions_adjoint(joint: JointRows, pa: int, arm: int, n: int, step: R,
                                  q: Vec2Rows, q_new: Vec2Rows, lam: RealRows, adj_q_new: Vec2Rows,
                                  adj_vp: Vec2Rows, cp: RealRows, dp: RealRows, zbar: Vec2Rows,
                                  adj_q: Vec2Rows, adj_qp: Vec2Rows, adj_vh: Vec2Rows):
        """M^T xi = R W qbar', zbar = qbar' - D^T xi, qpbar += zbar, qbar_k += rbar_k - rbar_{k+1} (accumulated)."""
        inv_step = R(1.0) / step
        # vp = vh + (q' - qp)/h
        for k in range(1, n + 1):
            adj_vh[arm, k] = adj_vh[arm, k] + adj_vp[arm, k]
        # forward sweep of M^T xi = R W qbar'_total (Thomas), qbar'_total = qbar' + vpbar/h (in zbar for now);
        # M^T = 2 G(q) W G(q')^T (M = D W R^T transposed)
        for k in range(n + 1):
            zbar[arm, k] = adj_q_new[arm, k] + inv_step * adj_vp[arm, k]
        constraint_sweep(joint, pa, arm, n, q, q_new, R(2.0), 0, R(0.0), zbar, R(1.0), 1, cp, dp)
        # back substitution fused with zbar_j = qbar'_j - 2 (xi_j d'_j - xi_{j+1} d'_{j+1}) (D^T = 2 G(q')^T)
        apply_impulses(joint, pa, arm, n, q_new, cp, dp, R(-2.0), 0, zbar, zbar, R(1.0), 2, cp)
        for k in range(1, n + 1):
            adj_qp[arm, k] = adj_qp[arm, k] + zbar[arm, k] - inv_step * adj_vp[arm, k]
        # rbar_k = lambda_k (w_k zbar_k - w_{k-1} zbar_{k-1}); qbar_k += rbar_k - rbar_{k+1}
        rbar_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            rbar = lam[arm, kb] * weighted_difference(joint, pa, zbar, arm, kb)
            adj_q[arm, kb] = adj_q[arm, kb] + rbar - rbar_next
            rbar_next = rbar

    @wp.func
    def project_velocities(joint: JointRows, pa: int, arm: int, n: int, q: Vec2Rows, vh: Vec2Rows,
                           cp: RealRows, dp: RealRows, mu_scale: R, v_out: Vec2Rows, mu_out: RealRows):
        """v' = vh + W G^T mu with A mu = -G vh, so d_k . (v'_k - v'_{k-1}) = 0; mu_out = mu_scale mu (v_out may alias vh)."""
        velocity_sweep(joint, pa, arm, n, q, vh, 0, R(-1.0), cp, dp)
        apply_impulses(joint, pa, arm, n, q, cp, dp, R(1.0), 1, vh, v_out, mu_scale, 0, mu_out)
        v_out[arm, 0] = V(R(0.0), R(0.0))
        mu_out[arm, 0] = R(0.0)

    @wp.func
    def project_velocities_adjoint(joint: JointRows, pa: int, arm: int, n: int, q: Vec2Rows, v_new: Vec2Rows,
                                   mu: RealRows, adj_v_new: Vec2Rows, cp: RealRows, dp: RealRows,
                                   ybar: Vec2Rows, adj_q: Vec2Rows, adj_vh: Vec2Rows):
        """A nu = G W vbar', ybar = vbar' - G^T nu, dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k d'_k (accumulated)."""
        velocity_sweep(joint, pa, arm, n, q, adj_v_new, 1, R(1.0), cp, dp)
        # back substitution; nu kept in dp, ybar_j = vbar'_j - (nu_j d_j - nu_{j+1} d_{j+1})
        apply_impulses(joint, pa, arm, n, q, cp, dp, R(-1.0), 0, adj_v_new, ybar, R(1.0), 0, dp)
        for k in range(1, n + 1):
            adj_vh[arm, k] = adj_vh[arm, k] + ybar[arm, k]
        # dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k (v'_k - v'_{k-1}); q_k += dbar_k - dbar_{k+1}
        dbar_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            dbar = (mu[arm, kb] * weighted_difference(joint, pa, ybar, arm, kb)
                    - dp[arm, kb] * (v_new[arm, kb] - v_new[arm, kb - 1]))
            adj_q[arm, kb] = adj_q[arm, kb] + dbar - dbar_next
            dbar_next = dbar

    return _pytypes.SimpleNamespace(
        thomas_row=thomas_row, back_substitute=back_substitute, jacobian_row_xy=jacobian_row_xy,
        jacobian_row=jacobian_row, sweep_row_xy=sweep_row_xy, constraint_impulse=constraint_impulse, link_or_zero=link_or_zero,
        position_newton_sweep=position_newton_sweep, project_positions=project_positions,
        project_positions_adjoint=project_positions_adjoint, project_velocities=project_velocities,
        project_velocities_adjoint=project_velocities_adjoint,
    )
