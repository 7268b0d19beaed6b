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

The whole-chain functions work on one arm (rows ``[arm, k]`` of per-arm arrays of vec2) or on K
arms in lanes (rows ``[g, k]`` of a group's x and y rows of K-vectors), through ``get_xy`` and
``set_xy``: the per-arm fused adjoint, the taped step, the one-arm rollout and the vector-lane
adjoint (:mod:`warp_softarm.control.kernels.fused_adjoint`, ``adjoint="lanes"``) share them.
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
    Vec2Rows = P.Vec2Rows
    times, reciprocal, dot_xy, zero_like, splat = P.times, P.reciprocal, P.dot_xy, P.zero_like, P.splat
    divide_by, is_positive = P.divide_by, P.is_positive
    Lanes = wp.types.vector(length=Any, dtype=R)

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
    def constraint_impulse(w_k: Any, x_k: Any, d_k: Any, x_next: Any, d_next: Any):
        """Row k of W G^T x: w_k (x_k d_k - x_{k+1} d_{k+1}) (d a vec2, or one component in lanes)."""
        return times(w_k, times(x_k, d_k) - times(x_next, d_next))

    # ------------------------------------------------------------ rows of a chain: one arm or K lanes
    # A row of vec2's is one arm's (B, N+1) array of vec2, or K arms' rows in lanes: a struct with
    # fields x, y of (G, N+1) K-vectors (rollout_groups.lane_rows). The whole-chain functions below
    # read and write rows through get_xy / set_xy only, so one definition serves both.

    @wp.func
    def get_xy(q: Vec2Rows, i: int, k: int):
        """(x, y) of row k of one arm."""
        v = q[i, k]
        return v[0], v[1]

    @wp.func
    def get_xy(q: Any, i: int, k: int):
        """(x lanes, y lanes) of row k of a group (a struct with fields x, y)."""
        return q.x[i, k], q.y[i, k]

    @wp.func
    def set_xy(q: Vec2Rows, i: int, k: int, x: R, y: R):
        q[i, k] = V(x, y)

    @wp.func
    def set_xy(q: Any, i: int, k: int, x: Any, y: Any):
        q.x[i, k] = x
        q.y[i, k] = y

    @wp.func
    def link_xy(q: Any, i: int, k: int):
        """d_k = q_k - q_{k-1} by components (k >= 1)."""
        x1, y1 = get_xy(q, i, k)
        x0, y0 = get_xy(q, i, k - 1)
        return x1 - x0, y1 - y0

    @wp.func
    def weighted_difference(joint: Any, pa: int, x: Any, i: int, k: int, zero: Any):
        """w_k x_k - w_{k-1} x_{k-1} (G^T of a weighted row; w_0 = 0 at the clamp)."""
        wpx = zero
        wpy = zero
        if k >= 2:
            w_prev = joint[pa, k - 1].inv_mass
            xpx, xpy = get_xy(x, i, k - 1)
            wpx = times(w_prev, xpx)
            wpy = times(w_prev, xpy)
        w_k = joint[pa, k].inv_mass
        xkx, xky = get_xy(x, i, k)
        return times(w_k, xkx) - wpx, times(w_k, xky) - wpy

    @wp.func
    def constraint_sweep(joint: Any, pa: int, arm: int, n: int, d_pos: Any, r_pos: Any,
                         row_scale: R, residual: int, link_length: R, x: Any, rhs_scale: R, weighted: int,
                         mask: Any, cp: Any, dp: Any):
        """Forward sweep of (row_scale G(d) W G(r)^T) y = rhs, d_k and r_k the links of d_pos and r_pos.

        rhs_k = mask (l^2 - |d_k|^2) (residual != 0: a Newton step of the position projection; mask
        1 or 0 per arm/lane: a masked lane's rhs is 0, so its y, impulses and multiplier update are
        exactly 0), else rhs_scale d_k . (x_k - x_{k-1}) with x (weighted = 0) or W x (weighted = 1;
        w_0 x_0 = 0); mask is read in the residual mode only.
        """
        zero = zero_like(cp[arm, 0])
        l2 = splat(zero, link_length * link_length)
        cprev = zero
        dprev = zero
        w_prev = zero  # inverse mass of the clamp: row 1 has no lower entry
        rpx = zero
        rpy = zero
        # rows are carried along the chain (one load of each row of d_pos, r_pos and x)
        dqx, dqy = get_xy(d_pos, arm, 0)
        r0x, r0y = get_xy(r_pos, arm, 0)
        rqx, rqy = get_xy(r_pos, arm, 1)
        rx = rqx - r0x
        ry = rqy - r0y
        xpx = zero
        xpy = zero
        if weighted == 0:
            xpx, xpy = get_xy(x, arm, 0)
        for k in range(1, n + 1):
            w_k = joint[pa, k].inv_mass
            qx, qy = get_xy(d_pos, arm, k)
            dx = qx - dqx
            dy = qy - dqy
            dqx = qx
            dqy = qy
            rnx = zero  # r_{k+1}: 0 beyond the tip (no constraint N+1)
            rny = zero
            if k < n:
                r2x, r2y = get_xy(r_pos, arm, k + 1)
                rnx = r2x - rqx
                rny = r2y - rqy
                rqx = r2x
                rqy = r2y
            rhs = times(mask, l2 - dot_xy(dx, dy, dx, dy))
            if residual == 0:
                xkx, xky = get_xy(x, arm, k)
                if weighted != 0:
                    xkx = times(w_k, xkx)
                    xky = times(w_k, xky)
                rhs = rhs_scale * dot_xy(dx, dy, xkx - xpx, xky - xpy)
                xpx = xkx
                xpy = xky
            cprev, dprev = sweep_row_xy(w_prev, w_k, dx, dy, rpx, rpy, rx, ry, rnx, rny, row_scale, rhs, cprev,
                                        dprev, cp, dp, arm, k)
            w_prev = w_k
            rpx = rx
            rpy = ry
            rx = rnx
            ry = rny

    @wp.func
    def position_newton_sweep(joint: Any, pa: int, arm: int, n: int, link_length: R, q_new: Any,
                              q: Any, cp: Any, dp: Any):
        """Forward sweep of one Newton step of the position projection: M dlambda = -C(q'), M = 2 G(q') W G(q)^T."""
        one = splat(zero_like(cp[arm, 0]), R(1.0))
        constraint_sweep(joint, pa, arm, n, q_new, q, R(2.0), 1, link_length, q, R(0.0), 0, one, cp, dp)

    @wp.func
    def velocity_sweep(joint: Any, pa: int, arm: int, n: int, q: Any, x: Any, weighted: int,
                       rhs_sign: R, cp: Any, dp: Any):
        """Forward sweep of A y = rhs_sign G x (weighted = 0) or rhs_sign G W x (weighted = 1), A = G W G^T."""
        zero = zero_like(cp[arm, 0])
        constraint_sweep(joint, pa, arm, n, q, q, R(1.0), 0, R(0.0), x, rhs_sign, weighted, zero, cp, dp)

    @wp.func
    def any_positive(x: R) -> int:
        """1 if the arm's x > 0."""
        if x > R(0.0):
            return 1
        return 0

    @wp.func
    def any_positive(x: Lanes) -> int:
        """1 if some lane's x > 0."""
        for i in range(len(x)):
            if x[i] > R(0.0):
                return 1
        return 0

    @wp.func
    def link_residual(q: Any, arm: int, n: int, link_length: R, zero: Any):
        """max_k | |d_k|^2 - l^2 | / l^2 of the links of q (per arm or lane)."""
        l2 = link_length * link_length
        worst = zero
        for k in range(1, n + 1):
            dx, dy = link_xy(q, arm, k)
            worst = wp.max(worst, wp.abs(dot_xy(dx, dy, dx, dy) - splat(zero, l2)))
        return divide_by(worst, l2)

    @wp.func
    def apply_impulses(joint: Any, pa: int, arm: int, n: int, links: Any, cp: Any, dp: Any,
                       weight: R, mass_weighted: int, x_in: Any, x_out: Any, scale: R, mult_mode: int,
                       mult_out: Any):
        """Back substitution fused with x_out = x_in + weight W G^T y (G: the links of ``links``; W = 1
        unless mass_weighted); mult_out = scale y (mult_mode 0), += scale y (1: the Newton iterations'
        sum) or nothing (2). x_out may alias x_in, mult_out may alias dp (row k is read first); links
        must not alias x_out."""
        zero = zero_like(cp[arm, 0])
        y_next = zero
        rnx = zero
        rny = zero
        lkx, lky = get_xy(links, arm, n)  # row kb of links, carried down the chain
        for kk in range(n):
            kb = n - kk
            y = back_substitute(cp[arm, kb], dp[arm, kb], y_next)
            lmx, lmy = get_xy(links, arm, kb - 1)
            rkx = lkx - lmx
            rky = lky - lmy
            lkx = lmx
            lky = lmy
            w = splat(zero, weight)
            if mass_weighted != 0:
                w = weight * joint[pa, kb].inv_mass
            xx, xy = get_xy(x_in, arm, kb)
            set_xy(x_out, arm, kb, xx + constraint_impulse(w, y, rkx, y_next, rnx),
                   xy + constraint_impulse(w, y, rky, y_next, rny))
            if mult_mode == 0:
                mult_out[arm, kb] = scale * y
            elif mult_mode == 1:
                mult_out[arm, kb] = scale * y + mult_out[arm, kb]
            y_next = y
            rnx = rkx
            rny = rky

    @wp.func
    def project_positions(joint: Any, pa: int, arm: int, n: int, link_length: R, step: R, iterations: int,
                          tol: R, q: Any, qp: Any, vh: Any, cp: Any, dp: Any, q_out: Any, vp_out: Any, lam_out: Any):
        """q' = qp + W R^T lambda, |d_k(q')| = l (Newton from the drift); vp = vh + (q' - qp)/h.

        Each arm (lane) iterates while its max_k | |d_k|^2 - l^2 | / l^2 exceeds tol, at most
        ``iterations`` times (tol = 0: that many, the same result); a lane that has converged is
        masked (its update is exactly 0), so an arm's iterations do not depend on its neighbours.
        """
        zero = zero_like(cp[arm, 0])
        for k in range(n + 1):
            x, y = get_xy(qp, arm, k)
            set_xy(q_out, arm, k, x, y)
            lam_out[arm, k] = zero
        worst = link_residual(q_out, arm, n, link_length, zero)
        for it in range(iterations):
            act = is_positive(worst - splat(zero, tol))
            if any_positive(act) == 0:
                break
            # the Newton step's sweep with the converged lanes masked (dlambda = 0 there)
            constraint_sweep(joint, pa, arm, n, q_out, q, R(2.0), 1, link_length, q, R(0.0), 0, act, cp, dp)
            apply_impulses(joint, pa, arm, n, q, cp, dp, R(1.0), 1, q_out, q_out, R(1.0), 1, lam_out)
            if it + 1 < iterations:
                worst = link_residual(q_out, arm, n, link_length, zero)
        inv_step = R(1.0) / step
        for k in range(n + 1):
            hx, hy = get_xy(vh, arm, k)
            x, y = get_xy(q_out, arm, k)
            px, py = get_xy(qp, arm, k)
            set_xy(vp_out, arm, k, hx + inv_step * (x - px), hy + inv_step * (y - py))

    @wp.func
    def project_positions_adjoint(joint: Any, pa: int, arm: int, n: int, step: R,
                                  q: Any, q_new: Any, lam: Any, adj_q_new: Any,
                                  adj_vp: Any, cp: Any, dp: Any, zbar: Any,
                                  adj_q: Any, adj_qp: Any, adj_vh: Any):
        """M^T xi = R W qbar', zbar = qbar' - D^T xi, qpbar += zbar, qbar_k += rbar_k - rbar_{k+1} (accumulated)."""
        zero = zero_like(cp[arm, 0])
        inv_step = R(1.0) / step
        # vp = vh + (q' - qp)/h
        for k in range(1, n + 1):
            hx, hy = get_xy(adj_vh, arm, k)
            px, py = get_xy(adj_vp, arm, k)
            set_xy(adj_vh, arm, k, hx + px, hy + py)
        # forward sweep of M^T xi = R W qbar'_total (Thomas), qbar'_total = qbar' + vpbar/h (in zbar for now);
        # M^T = 2 G(q) W G(q')^T (M = D W R^T transposed)
        for k in range(n + 1):
            ax, ay = get_xy(adj_q_new, arm, k)
            px, py = get_xy(adj_vp, arm, k)
            set_xy(zbar, arm, k, ax + inv_step * px, ay + inv_step * py)
        constraint_sweep(joint, pa, arm, n, q, q_new, R(2.0), 0, R(0.0), zbar, R(1.0), 1, zero, cp, dp)
        # back substitution fused with zbar_j = qbar'_j - 2 (xi_j d'_j - xi_{j+1} d'_{j+1}) (D^T = 2 G(q')^T)
        apply_impulses(joint, pa, arm, n, q_new, cp, dp, R(-2.0), 0, zbar, zbar, R(1.0), 2, cp)
        for k in range(1, n + 1):
            ax, ay = get_xy(adj_qp, arm, k)
            zx, zy = get_xy(zbar, arm, k)
            px, py = get_xy(adj_vp, arm, k)
            set_xy(adj_qp, arm, k, ax + zx - inv_step * px, ay + zy - inv_step * py)
        # rbar_k = lambda_k (w_k zbar_k - w_{k-1} zbar_{k-1}); qbar_k += rbar_k - rbar_{k+1}
        rnx = zero
        rny = zero
        for kk in range(n):
            kb = n - kk
            wx, wy = weighted_difference(joint, pa, zbar, arm, kb, zero)
            lam_k = lam[arm, kb]
            rx = times(lam_k, wx)
            ry = times(lam_k, wy)
            ax, ay = get_xy(adj_q, arm, kb)
            set_xy(adj_q, arm, kb, ax + rx - rnx, ay + ry - rny)
            rnx = rx
            rny = ry

    @wp.func
    def project_velocities(joint: Any, pa: int, arm: int, n: int, q: Any, vh: Any,
                           cp: Any, dp: Any, mu_scale: R, v_out: Any, mu_out: Any):
        """v' = vh + W G^T mu with A mu = -G vh, so d_k . (v'_k - v'_{k-1}) = 0; mu_out = mu_scale mu (v_out may alias vh)."""
        zero = zero_like(cp[arm, 0])
        velocity_sweep(joint, pa, arm, n, q, vh, 0, R(-1.0), cp, dp)
        apply_impulses(joint, pa, arm, n, q, cp, dp, R(1.0), 1, vh, v_out, mu_scale, 0, mu_out)
        set_xy(v_out, arm, 0, zero, zero)
        mu_out[arm, 0] = zero

    @wp.func
    def project_velocities_adjoint(joint: Any, pa: int, arm: int, n: int, q: Any, v_new: Any,
                                   mu: Any, adj_v_new: Any, cp: Any, dp: Any,
                                   ybar: Any, adj_q: Any, adj_vh: Any):
        """A nu = G W vbar', ybar = vbar' - G^T nu, dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k d'_k (accumulated)."""
        zero = zero_like(cp[arm, 0])
        velocity_sweep(joint, pa, arm, n, q, adj_v_new, 1, R(1.0), cp, dp)
        # back substitution; nu kept in dp, ybar_j = vbar'_j - (nu_j d_j - nu_{j+1} d_{j+1})
        apply_impulses(joint, pa, arm, n, q, cp, dp, R(-1.0), 0, adj_v_new, ybar, R(1.0), 0, dp)
        for k in range(1, n + 1):
            hx, hy = get_xy(adj_vh, arm, k)
            yx, yy = get_xy(ybar, arm, k)
            set_xy(adj_vh, arm, k, hx + yx, hy + yy)
        # dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k (v'_k - v'_{k-1}); q_k += dbar_k - dbar_{k+1}
        dnx = zero
        dny = zero
        for kk in range(n):
            kb = n - kk
            wx, wy = weighted_difference(joint, pa, ybar, arm, kb, zero)
            ex, ey = link_xy(v_new, arm, kb)
            mu_k = mu[arm, kb]
            nu_k = dp[arm, kb]
            dx = times(mu_k, wx) - times(nu_k, ex)
            dy = times(mu_k, wy) - times(nu_k, ey)
            ax, ay = get_xy(adj_q, arm, kb)
            set_xy(adj_q, arm, kb, ax + dx - dnx, ay + dy - dny)
            dnx = dx
            dny = dy

    return _pytypes.SimpleNamespace(
        thomas_row=thomas_row, back_substitute=back_substitute, jacobian_row_xy=jacobian_row_xy,
        sweep_row_xy=sweep_row_xy, constraint_impulse=constraint_impulse, get_xy=get_xy, set_xy=set_xy,
        link_xy=link_xy, weighted_difference=weighted_difference, link_residual=link_residual,
        constraint_sweep=constraint_sweep, apply_impulses=apply_impulses, position_newton_sweep=position_newton_sweep, project_positions=project_positions,
        project_positions_adjoint=project_positions_adjoint, project_velocities=project_velocities,
        project_velocities_adjoint=project_velocities_adjoint,
    )
