"""Tridiagonal solves over a chain: the RATTLE projections and their implicit adjoints.

The link-length constraints C_k = |d_k|^2 - l^2 (d_k = q_k - q_{k-1}, k = 1..N) couple only
neighbouring links, so every linear system of a projection or of its adjoint is tridiagonal in k
and is solved by the Thomas algorithm along the chain (forward sweep k = 1..N, back substitution
k = N..1). The row-level pieces below (one Thomas row, one back-substitution row, a row of
A = G W G^T, a row of W G^T x) are shared by the fused rollout (:mod:`.rollout`), the taped
per-step kernels (:mod:`.taped_step`) and the hand-written adjoint (:mod:`.fused_adjoint`); the
whole-chain functions are the fixed-iteration projections and their adjoints that the taped replay
launches as kernels and the fused adjoint calls inline (see :mod:`.taped_step` for the equations).

All functions work on one arm (rows ``[arm, k]`` of per-arm arrays).
"""


import types as _pytypes

import warp as wp

from .factory import kernel_factory
from .physics import physics


@kernel_factory
def chain_solves(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the chain solve functions."""
    P = physics(precision)
    R, V, JointParams = P.real, P.vec2, P.JointParams
    Vec2Rows = wp.array2d(dtype=V)
    RealRows = wp.array2d(dtype=R)
    JointRows = wp.array2d(dtype=JointParams)

    @wp.func
    def thomas_row(lower: R, diag: R, upper: R, rhs: R, c_prev: R, d_prev: R):
        """c_k = u_k / (b_k - l_k c_{k-1}), d_k = (r_k - l_k d_{k-1}) / (b_k - l_k c_{k-1}) (forward sweep)."""
        denom = diag - lower * c_prev
        return upper / denom, (rhs - lower * d_prev) / denom

    @wp.func
    def back_substitute(c_k: R, d_k: R, x_next: R) -> R:
        """x_k = d_k - c_k x_{k+1} (Thomas back substitution)."""
        return d_k - c_k * x_next

    @wp.func
    def velocity_jacobian_row(w_prev: R, w_k: R, d_prev: V, d: V, d_next: V):
        """Row k of A = G W G^T: (-w_{k-1} d_k.d_{k-1}, (w_{k-1} + w_k) |d_k|^2, -w_k d_k.d_{k+1})."""
        return -w_prev * wp.dot(d, d_prev), (w_k + w_prev) * wp.dot(d, d), -w_k * wp.dot(d, d_next)

    @wp.func
    def constraint_impulse(w_k: R, x_k: R, d_k: V, x_next: R, d_next: V) -> V:
        """Row k of W G^T x: w_k (x_k d_k - x_{k+1} d_{k+1})."""
        return w_k * (x_k * d_k - x_next * d_next)

    @wp.func
    def project_positions(joint: JointRows, pa: int, arm: int, n: int, link_length: R, step: R, iterations: int,
                          q: Vec2Rows, qp: Vec2Rows, vh: Vec2Rows, cp: RealRows, dp: RealRows,
                          q_out: Vec2Rows, vp_out: Vec2Rows, lam_out: RealRows):
        """q' = qp + W R^T lambda, |d_k(q')| = l (fixed Newton iterations from the drift); vp = vh + (q' - qp)/h."""
        l2 = link_length * link_length
        for k in range(n + 1):
            q_out[arm, k] = qp[arm, k]
            lam_out[arm, k] = R(0.0)
        for it in range(iterations):
            cprev = R(0.0)
            dprev = R(0.0)
            w_prev = R(0.0)
            for k in range(1, n + 1):
                w_k = joint[pa, k].inv_mass
                d = q_out[arm, k] - q_out[arm, k - 1]
                res = wp.dot(d, d) - l2
                lower = R(0.0)
                if k >= 2:
                    lower = R(-2.0) * w_prev * wp.dot(d, q[arm, k - 1] - q[arm, k - 2])
                upper = R(0.0)
                if k < n:
                    upper = R(-2.0) * w_k * wp.dot(d, q[arm, k + 1] - q[arm, k])
                diag = R(2.0) * (w_k + w_prev) * wp.dot(d, q[arm, k] - q[arm, k - 1])
                cprev, dprev = thomas_row(lower, diag, upper, -res, cprev, dprev)
                cp[arm, k] = cprev
                dp[arm, k] = dprev
                w_prev = w_k
            lam_next = R(0.0)
            r_next = V(R(0.0), R(0.0))
            for kk in range(n):
                kb = n - kk
                lam = back_substitute(cp[arm, kb], dp[arm, kb], lam_next)
                r_k = q[arm, kb] - q[arm, kb - 1]
                q_out[arm, kb] = q_out[arm, kb] + constraint_impulse(joint[pa, kb].inv_mass, lam, r_k, lam_next, r_next)
                lam_out[arm, kb] = lam_out[arm, kb] + lam
                lam_next = lam
                r_next = r_k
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
        # forward sweep of M^T xi = R W qbar'_total (Thomas), qbar'_total = qbar' + vpbar/h
        cprev = R(0.0)
        dprev = R(0.0)
        w_prev = R(0.0)
        gq_prev = V(R(0.0), R(0.0))  # w_{k-1} qbar'_{k-1}
        for k in range(1, n + 1):
            w_k = joint[pa, k].inv_mass
            r_k = q[arm, k] - q[arm, k - 1]
            d_k = q_new[arm, k] - q_new[arm, k - 1]
            gq = w_k * (adj_q_new[arm, k] + inv_step * adj_vp[arm, k])
            rhs = wp.dot(r_k, gq - gq_prev)
            lower = R(0.0)
            if k >= 2:
                lower = R(-2.0) * w_prev * wp.dot(q_new[arm, k - 1] - q_new[arm, k - 2], r_k)
            upper = R(0.0)
            if k < n:
                upper = R(-2.0) * w_k * wp.dot(q_new[arm, k + 1] - q_new[arm, k], r_k)
            diag = R(2.0) * (w_k + w_prev) * wp.dot(d_k, r_k)
            cprev, dprev = thomas_row(lower, diag, upper, rhs, cprev, dprev)
            cp[arm, k] = cprev
            dp[arm, k] = dprev
            w_prev = w_k
            gq_prev = gq
        # back substitution fused with zbar_j = qbar'_j - 2 (xi_j d'_j - xi_{j+1} d'_{j+1})
        xi_next = R(0.0)
        d_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            xi = back_substitute(cp[arm, kb], dp[arm, kb], xi_next)
            d_k = q_new[arm, kb] - q_new[arm, kb - 1]
            z = adj_q_new[arm, kb] + inv_step * adj_vp[arm, kb] - constraint_impulse(R(2.0), xi, d_k, xi_next, d_next)
            zbar[arm, kb] = z
            adj_qp[arm, kb] = adj_qp[arm, kb] + z - inv_step * adj_vp[arm, kb]
            xi_next = xi
            d_next = d_k
        # rbar_k = lambda_k (w_k zbar_k - w_{k-1} zbar_{k-1}); qbar_k += rbar_k - rbar_{k+1}
        rbar_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            wz_prev = V(R(0.0), R(0.0))
            if kb >= 2:
                wz_prev = joint[pa, kb - 1].inv_mass * zbar[arm, kb - 1]
            rbar = lam[arm, kb] * (joint[pa, kb].inv_mass * zbar[arm, kb] - wz_prev)
            adj_q[arm, kb] = adj_q[arm, kb] + rbar - rbar_next
            rbar_next = rbar

    @wp.func
    def project_velocities(joint: JointRows, pa: int, arm: int, n: int, q: Vec2Rows, vh: Vec2Rows,
                           cp: RealRows, dp: RealRows, mu_scale: R, v_out: Vec2Rows, mu_out: RealRows):
        """v' = vh + W G^T mu with A mu = -G vh, so d_k . (v'_k - v'_{k-1}) = 0; mu_out = mu_scale mu (v_out may alias vh)."""
        cprev = R(0.0)
        dprev = R(0.0)
        w_prev = R(0.0)
        d_prev = V(R(0.0), R(0.0))
        d = q[arm, 1] - q[arm, 0]
        for k in range(1, n + 1):
            w_k = joint[pa, k].inv_mass
            d_next = V(R(0.0), R(0.0))
            if k < n:
                d_next = q[arm, k + 1] - q[arm, k]
            lower, diag, upper = velocity_jacobian_row(w_prev, w_k, d_prev, d, d_next)
            rhs = -wp.dot(d, vh[arm, k] - vh[arm, k - 1])
            cprev, dprev = thomas_row(lower, diag, upper, rhs, cprev, dprev)
            cp[arm, k] = cprev
            dp[arm, k] = dprev
            w_prev = w_k
            d_prev = d
            d = d_next
        mu_next = R(0.0)
        d_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            mu_k = back_substitute(cp[arm, kb], dp[arm, kb], mu_next)
            d_k = q[arm, kb] - q[arm, kb - 1]
            v_out[arm, kb] = vh[arm, kb] + constraint_impulse(joint[pa, kb].inv_mass, mu_k, d_k, mu_next, d_next)
            mu_out[arm, kb] = mu_scale * mu_k
            mu_next = mu_k
            d_next = d_k
        v_out[arm, 0] = V(R(0.0), R(0.0))
        mu_out[arm, 0] = R(0.0)

    @wp.func
    def project_velocities_adjoint(joint: JointRows, pa: int, arm: int, n: int, q: Vec2Rows, v_new: Vec2Rows,
                                   mu: RealRows, adj_v_new: Vec2Rows, cp: RealRows, dp: RealRows,
                                   ybar: Vec2Rows, adj_q: Vec2Rows, adj_vh: Vec2Rows):
        """A nu = G W vbar', ybar = vbar' - G^T nu, dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k d'_k (accumulated)."""
        cprev = R(0.0)
        dprev = R(0.0)
        w_prev = R(0.0)
        d_prev = V(R(0.0), R(0.0))
        ga_prev = V(R(0.0), R(0.0))
        for k in range(1, n + 1):
            w_k = joint[pa, k].inv_mass
            d = q[arm, k] - q[arm, k - 1]
            d_next = V(R(0.0), R(0.0))
            if k < n:
                d_next = q[arm, k + 1] - q[arm, k]
            ga = w_k * adj_v_new[arm, k]
            lower, diag, upper = velocity_jacobian_row(w_prev, w_k, d_prev, d, d_next)
            rhs = wp.dot(d, ga - ga_prev)
            cprev, dprev = thomas_row(lower, diag, upper, rhs, cprev, dprev)
            cp[arm, k] = cprev
            dp[arm, k] = dprev
            w_prev = w_k
            d_prev = d
            ga_prev = ga
        # back substitution; nu kept in dp, ybar_j = vbar'_j - (nu_j d_j - nu_{j+1} d_{j+1})
        nu_next = R(0.0)
        d_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            nu = back_substitute(cp[arm, kb], dp[arm, kb], nu_next)
            d_k = q[arm, kb] - q[arm, kb - 1]
            y = adj_v_new[arm, kb] - (nu * d_k - nu_next * d_next)
            ybar[arm, kb] = y
            adj_vh[arm, kb] = adj_vh[arm, kb] + y
            dp[arm, kb] = nu
            nu_next = nu
            d_next = d_k
        # dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k (v'_k - v'_{k-1}); q_k += dbar_k - dbar_{k+1}
        dbar_next = V(R(0.0), R(0.0))
        for kk in range(n):
            kb = n - kk
            wy_prev = V(R(0.0), R(0.0))
            if kb >= 2:
                wy_prev = joint[pa, kb - 1].inv_mass * ybar[arm, kb - 1]
            dbar = (mu[arm, kb] * (joint[pa, kb].inv_mass * ybar[arm, kb] - wy_prev)
                    - dp[arm, kb] * (v_new[arm, kb] - v_new[arm, kb - 1]))
            adj_q[arm, kb] = adj_q[arm, kb] + dbar - dbar_next
            dbar_next = dbar

    return _pytypes.SimpleNamespace(
        thomas_row=thomas_row, back_substitute=back_substitute, velocity_jacobian_row=velocity_jacobian_row,
        constraint_impulse=constraint_impulse, project_positions=project_positions,
        project_positions_adjoint=project_positions_adjoint, project_velocities=project_velocities,
        project_velocities_adjoint=project_velocities_adjoint,
    )
