"""The implicit (midpoint-force RATTLE) step: one thread per arm, Newton on a banded KKT system.

Scheme (see :mod:`warp_softarm.dynamics.implicit` for why): with y = (q_n + x)/2 the midpoint,
vh = (x - q_n)/h the mean velocity, F = -dV/dq (physics/terms.py), F_f(v) = -D v the friction
(linear in v), r = links of q_n, the new positions x = q_n+1 and the scaled multipliers
Lambda = h^2 lambda / 2 solve

    x_j - q_j - h v_j - h^2/(2 m_j) (F_j(y) + F_f,j(vh)) + w_j (Lambda_j r_j - Lambda_j+1 r_j+1) = 0
    (|x_k - x_k-1|^2 - l^2) / 2 = 0                                           (k = 1..N)

then v* = 2 vh - v_n + w G(q_n)^T Lambda / h and the velocity projection G(q_n+1) v_n+1 = 0 (the
explicit integrator's tridiagonal solve, chain_solves.project_velocities). Unknowns ordered
(x_j, y_j, Lambda_j), j = 1..N: the Jacobian is banded with half bandwidth 7 (the joint term V_k
couples nodes k-1..k+1, a link couples nodes k-1, k), factored by banded LU without pivoting
(its leading blocks are KKT matrices of the first joints with full-rank constraints, nonsingular
while the mass term keeps the node block positive definite). Every row of one arm stays in
per-arm rows [arm, ...] (B, 3N, 15) / (B, 3N), so one launch advances every arm.

Not in physics/terms.py and therefore here: the node Hessian of a joint term assembled from its
(c, p) derivatives (``joint_node_hessian``, mirrors ``joint_gradients_xy`` / ``joint_hessian_product``),
and the friction matrix D (mirrors ``internal_friction_rate`` / ``environmental_friction``, whose
coefficients it reads by evaluating them at a unit rate).
"""


import types as _pytypes

import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.dynamics.kernels.rollout import rollout
from warp_softarm.physics.terms import physics, precision_factory

#: Half bandwidth of the Jacobian in the ordering (x_j, y_j, Lambda_j): the joint term couples
#: x_j-1 .. x_j+1 (3 * 2 + 1 = 7 rows apart), a link couples Lambda_k with x_k-1 (5 apart).
BAND = wp.constant(7)
BAND_WIDTH = 15


@precision_factory
def implicit_step(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the implicit step kernels."""
    P = physics(precision)
    R, V = P.real, P.vec2
    C = chain_solves(precision)
    K = rollout(precision)
    Band = wp.array3d(dtype=R)
    Vec4 = wp.types.vector(length=4, dtype=R)
    Mat44 = wp.types.matrix(shape=(4, 4), dtype=R)
    Mat22 = wp.types.matrix(shape=(2, 2), dtype=R)

    @wp.func
    def band_add(band: Band, arm: int, row: int, col: int, value: R):
        """J[row, col] += value in band storage (column offset col - row + BAND)."""
        band[arm, row, col - row + BAND] = band[arm, row, col - row + BAND] + value

    @wp.func
    def joint_node_hessian(a: V, b: V, jp: P.JointParams, target: R, link_length: R) -> Mat44:
        """d2 V_k / d(d_k, d_k+1)^2 = V_cc gc gc^T + V_cp (gc gp^T + gp gc^T) + V_pp gp gp^T + V_c c'' + V_p p''
        (gc = grad c, gp = grad p; mirrors physics.joint_hessian_product, as a matrix)."""
        c = P.cross2(a, b)
        p = wp.dot(a, b)
        v_c, v_p = P.joint_dc_dp(c, p, jp, target, link_length)
        v_cc, v_cp, v_pp = P.joint_second_derivatives(c, p, jp, target, link_length)
        gc = Vec4(b[1], -b[0], -a[1], a[0])
        gp = Vec4(b[0], b[1], a[0], a[1])
        h = v_cc * wp.outer(gc, gc) + v_cp * (wp.outer(gc, gp) + wp.outer(gp, gc)) + v_pp * wp.outer(gp, gp)
        # c = a_x b_y - a_y b_x and p = a . b are bilinear: constant second derivatives
        h[0, 3] = h[0, 3] + v_c
        h[3, 0] = h[3, 0] + v_c
        h[1, 2] = h[1, 2] - v_c
        h[2, 1] = h[2, 1] - v_c
        h[0, 2] = h[0, 2] + v_p
        h[2, 0] = h[2, 0] + v_p
        h[1, 3] = h[1, 3] + v_p
        h[3, 1] = h[3, 1] + v_p
        return h

    @wp.func
    def block(h: Mat44, r0: int, c0: int) -> Mat22:
        """The 2x2 block of h at rows r0, r0+1 and columns c0, c0+1."""
        return Mat22(h[r0, c0], h[r0, c0 + 1], h[r0 + 1, c0], h[r0 + 1, c0 + 1])

    @wp.func
    def link_incidence(i: int):
        """How node k-1+i enters (d_k, d_k+1): (-1, 0), (1, -1) or (0, 1)."""
        if i == 0:
            return R(-1.0), R(0.0)
        if i == 1:
            return R(1.0), R(-1.0)
        return R(0.0), R(1.0)

    @wp.func
    def node_block(h: Mat44, i: int, j: int) -> Mat22:
        """Node block (k-1+i, k-1+j) of E H E^T: d_k = q_k - q_k-1, d_k+1 = q_k+1 - q_k, so node k-1 enters
        as (-1, 0), node k as (1, -1), node k+1 as (0, 1) on (d_k, d_k+1)."""
        haa, hab, hba, hbb = block(h, 0, 0), block(h, 0, 2), block(h, 2, 0), block(h, 2, 2)
        ea_i, eb_i = link_incidence(i)
        ea_j, eb_j = link_incidence(j)
        return (ea_i * ea_j) * haa + (ea_i * eb_j) * hab + (eb_i * ea_j) * hba + (eb_i * eb_j) * hbb

    @wp.func
    def assemble_jacobian(joint: P.JointRows, pa: int, arm: int, n: int, step: R, link_length: R,
                          q_old: P.Vec2Rows, y: P.Vec2Rows, x: P.Vec2Rows, target: P.RealRows, band: Band):
        """J = d(residual)/d(x, Lambda): I + h^2/(4 m) H(y) + h/(2 m) D on the node rows, the link columns
        w_j r_j, -w_j r_j+1 (r: links of q_n) and the constraint rows d_k(x) . (dx_k - dx_k-1)."""
        rows = 3 * n
        for i in range(rows):
            for c in range(BAND_WIDTH):
                band[arm, i, c] = R(0.0)
        a = P.clamp_ghost_link(link_length)
        for k in range(n):
            b = y[arm, k + 1] - y[arm, k]
            jp = joint[pa, k]
            hk = joint_node_hessian(a, b, jp, target[arm, k], link_length)
            # Rayleigh R_k = g_k |e_k|^2 / 2, e_k = v_k+1 - 2 v_k + v_k-1 (v_0 = v_-1 = 0): D += g_k s s^T
            g_k = P.internal_friction_rate(R(1.0), jp, link_length)
            for i in range(3):
                ni = k - 1 + i
                if ni >= 1:
                    w_i = joint[pa, ni].inv_mass
                    s_h = R(0.25) * step * step * w_i
                    s_d = R(0.5) * step * w_i
                    si = R(1.0)
                    if i == 1:
                        si = R(-2.0)
                    for j in range(3):
                        nj = k - 1 + j
                        if nj >= 1:
                            sj = R(1.0)
                            if j == 1:
                                sj = R(-2.0)
                            blk = node_block(hk, i, j)
                            fr = s_d * g_k * si * sj
                            for r in range(2):
                                for c in range(2):
                                    v = s_h * blk[r, c]
                                    if r == c:
                                        v = v + fr
                                    band_add(band, arm, 3 * (ni - 1) + r, 3 * (nj - 1) + c, v)
            a = b
        for j in range(1, n + 1):
            jp = joint[pa, j]
            w_j = jp.inv_mass
            # mass and environmental friction -F_f = beta_w v (diagonal)
            diag = R(1.0) - R(0.5) * step * w_j * P.environmental_friction(R(1.0), jp)
            r_j = q_old[arm, j] - q_old[arm, j - 1]
            d_j = x[arm, j] - x[arm, j - 1]
            for r in range(2):
                band_add(band, arm, 3 * (j - 1) + r, 3 * (j - 1) + r, diag)
                band_add(band, arm, 3 * (j - 1) + r, 3 * (j - 1) + 2, w_j * r_j[r])
                band_add(band, arm, 3 * (j - 1) + 2, 3 * (j - 1) + r, d_j[r])
                if j < n:
                    r_next = q_old[arm, j + 1] - q_old[arm, j]
                    band_add(band, arm, 3 * (j - 1) + r, 3 * j + 2, -w_j * r_next[r])
                if j >= 2:
                    band_add(band, arm, 3 * (j - 1) + 2, 3 * (j - 2) + r, -d_j[r])

    @wp.func
    def band_factor(band: Band, arm: int, rows: int) -> R:
        """In-place LU without pivoting of the banded J (L below the diagonal, unit diagonal implied).
        Returns the smallest |pivot| relative to the first (a breakdown shows as 0 or NaN)."""
        smallest = R(1.0e300)
        for i in range(rows):
            piv = band[arm, i, BAND]
            smallest = wp.min(smallest, wp.abs(piv))
            inv = R(1.0) / piv
            last = wp.min(i + BAND, rows - 1)
            for r in range(i + 1, last + 1):
                f = band[arm, r, i - r + BAND] * inv
                band[arm, r, i - r + BAND] = f
                if f != R(0.0):
                    for c in range(i + 1, last + 1):
                        band[arm, r, c - r + BAND] = band[arm, r, c - r + BAND] - f * band[arm, i, c - i + BAND]
        return smallest

    @wp.func
    def band_solve(band: Band, arm: int, rows: int, rhs: P.RealRows):
        """rhs <- J^-1 rhs with the factors of band_factor (forward then back substitution)."""
        for i in range(rows):
            s = rhs[arm, i]
            for c in range(wp.max(0, i - BAND), i):
                s = s - band[arm, i, c - i + BAND] * rhs[arm, c]
            rhs[arm, i] = s
        for ii in range(rows):
            i = rows - 1 - ii
            s = rhs[arm, i]
            for c in range(i + 1, wp.min(i + BAND, rows - 1) + 1):
                s = s - band[arm, i, c - i + BAND] * rhs[arm, c]
            rhs[arm, i] = s / band[arm, i, BAND]

    @wp.func
    def midpoint_state(arm: int, n: int, step: R, q_old: P.Vec2Rows, x: P.Vec2Rows, y_out: P.Vec2Rows,
                       vh_out: P.Vec2Rows):
        """y = (q_n + x)/2 and vh = (x - q_n)/h."""
        inv_step = R(1.0) / step
        for k in range(n + 1):
            y_out[arm, k] = R(0.5) * (q_old[arm, k] + x[arm, k])
            vh_out[arm, k] = inv_step * (x[arm, k] - q_old[arm, k])

    @wp.func
    def step_residual(joint: P.JointRows, pa: int, arm: int, n: int, step: R, link_length: R,
                      q_old: P.Vec2Rows, v_old: P.Vec2Rows, x: P.Vec2Rows, lam: P.RealRows,
                      force: P.Vec2Rows, fric: P.Vec2Rows, rhs_out: P.RealRows) -> R:
        """rhs = -(residual) of the step equations (module docstring); returns max_k |C_k| / l^2 at x."""
        l2 = link_length * link_length
        half_h2 = R(0.5) * step * step
        worst = R(0.0)
        for j in range(1, n + 1):
            w_j = joint[pa, j].inv_mass
            r_j = q_old[arm, j] - q_old[arm, j - 1]
            r_next = V(R(0.0), R(0.0))
            lam_next = R(0.0)
            if j < n:
                r_next = q_old[arm, j + 1] - q_old[arm, j]
                lam_next = lam[arm, j + 1]
            res = (x[arm, j] - q_old[arm, j] - step * v_old[arm, j]
                   - (half_h2 * w_j) * (force[arm, j] + fric[arm, j])
                   + C.constraint_impulse(w_j, lam[arm, j], r_j, lam_next, r_next))
            d = x[arm, j] - x[arm, j - 1]
            cj = wp.dot(d, d) - l2
            worst = wp.max(worst, wp.abs(cj))
            rhs_out[arm, 3 * (j - 1)] = -res[0]
            rhs_out[arm, 3 * (j - 1) + 1] = -res[1]
            rhs_out[arm, 3 * (j - 1) + 2] = R(-0.5) * cj
        return worst / l2

    @wp.func
    def newton_update(arm: int, n: int, link_length: R, delta: P.RealRows, x: P.Vec2Rows, lam: P.RealRows) -> R:
        """x_j += dx_j, Lambda_j += dLambda_j; returns max_j |dx_j| / l."""
        worst = R(0.0)
        for j in range(1, n + 1):
            dx = V(delta[arm, 3 * (j - 1)], delta[arm, 3 * (j - 1) + 1])
            x[arm, j] = x[arm, j] + dx
            lam[arm, j] = lam[arm, j] + delta[arm, 3 * (j - 1) + 2]
            worst = wp.max(worst, wp.max(wp.abs(dx[0]), wp.abs(dx[1])))
        return worst / link_length

    @wp.func
    def implicit_substep(joint: P.JointRows, pa: int, ua: int, arm: int, n: int, u: P.Controls,
                         u_times: wp.array(dtype=R), t_mid: R, step: R, link_length: R, constraint_tol: R,
                         newton_tol: R, max_newton: int, chord_rate: R,
                         q: P.Vec2Rows, qd: P.Vec2Rows, lam: P.RealRows, target: P.RealRows,
                         q_old: P.Vec2Rows, v_old: P.Vec2Rows, y: P.Vec2Rows, vh: P.Vec2Rows, force: P.Vec2Rows,
                         fric: P.Vec2Rows, band: Band, rhs: P.RealRows, cp: P.RealRows, dp: P.RealRows,
                         sigma_out: P.RealRows, factor_out: wp.array(dtype=int)):
        """One step of size h from (q, qd) in place; returns (converged, max |C|/l^2, last update / l,
        Newton iterations). On failure q_old, v_old hold the start of the step (q_n, v_n)."""
        rows = 3 * n
        inv_step = R(1.0) / step
        if u.shape[1] > 1:
            K.eval_control_targets(joint, pa, u, u_times, ua, t_mid, arm, n, target)
        for k in range(n + 1):
            # predictor: second-order extrapolation q + h v_n + h/2 (v_n - v_n-1) (v_old holds v_n-1),
            # with the last step's multipliers as the start
            v_k = qd[arm, k]
            q_old[arm, k] = q[arm, k]
            q[arm, k] = q[arm, k] + step * (R(1.5) * v_k - R(0.5) * v_old[arm, k])
            v_old[arm, k] = v_k
        it = int(0)
        dx = R(1.0e30)
        cres = R(0.0)
        ok = int(0)
        refresh = int(1)
        while it <= max_newton:
            midpoint_state(arm, n, step, q_old, q, y, vh)
            K.eval_conservative_forces(joint, pa, y, target, arm, n, link_length, force)
            K.eval_friction_forces(joint, pa, vh, arm, n, link_length, fric)
            cres = step_residual(joint, pa, arm, n, step, link_length, q_old, v_old, q, lam, force, fric, rhs)
            if dx <= newton_tol and cres <= constraint_tol:
                ok = 1
                break
            if it == max_newton or not (cres < R(1.0e3)):
                break
            if refresh != 0:
                assemble_jacobian(joint, pa, arm, n, step, link_length, q_old, y, q, target, band)
                piv = band_factor(band, arm, rows)
                factor_out[arm] = factor_out[arm] + 1
                refresh = 0
                if not (piv > R(0.0)):
                    break
            band_solve(band, arm, rows, rhs)
            dx_new = newton_update(arm, n, link_length, rhs, q, lam)
            if not (dx_new < R(1.0e3)):
                dx = dx_new
                break
            # chord iteration while it contracts fast; a fresh Jacobian when it slows down
            if dx_new > chord_rate * dx:
                refresh = 1
            dx = dx_new
            it += 1
        if ok != 0:
            # v* = 2 vh - v_n + w G(q_n)^T Lambda / h, then G(q_n+1) v_n+1 = 0
            for j in range(1, n + 1):
                r_j = q_old[arm, j] - q_old[arm, j - 1]
                r_next = V(R(0.0), R(0.0))
                lam_next = R(0.0)
                if j < n:
                    r_next = q_old[arm, j + 1] - q_old[arm, j]
                    lam_next = lam[arm, j + 1]
                qd[arm, j] = (R(2.0) * vh[arm, j] - v_old[arm, j]
                              + inv_step * C.constraint_impulse(joint[pa, j].inv_mass, lam[arm, j], r_j, lam_next, r_next))
            C.project_velocities(joint, pa, arm, n, q, qd, cp, dp, R(-2.0) * link_length * inv_step, qd, sigma_out)
        return ok, cres, dx, it

    @wp.kernel(module="unique")
    def advance_arms_implicit(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R),
        # integration
        t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R, max_newton: int,
        chord_rate: R, max_halvings: int,
        # state, advanced in place
        q: P.Vec2Rows, qd: P.Vec2Rows, lam: P.RealRows, target: P.RealRows,
        # scratch rows
        q_old: P.Vec2Rows, v_old: P.Vec2Rows, y: P.Vec2Rows, vh: P.Vec2Rows, force: P.Vec2Rows,
        fric: P.Vec2Rows, band: Band, rhs: P.RealRows, cp: P.RealRows, dp: P.RealRows,
        # out
        sigma_out: P.RealRows, status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
        newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int), halvings_out: wp.array(dtype=int),
    ):
        """Advance every arm by ``steps`` implicit steps of size h (one thread per arm).

        Newton: the Jacobian is assembled and factored at the first iteration of a step and reused
        (a chord iteration) while each update is below ``chord_rate`` times the previous one, refreshed
        at the iterate where the contraction was slower; converged when the last update is below
        newton_tol l and max |C_k|/l^2 <= constraint_tol. A step whose Newton solve fails (max_newton
        iterations, a zero/NaN pivot) is redone from its start as two of half the size, down to
        h / 2^max_halvings (halvings_out counts the redone steps), coarsening again where aligned;
        below that the arm stops: status = its global step + 1. The halving is the arm's own, so a
        batch integrates every arm as it would alone.
        """
        arm = wp.tid()
        if status_out[arm] != 0:
            return
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        n = nodes
        worst_all = constraint_error_out[arm]
        if u.shape[1] == 1:
            K.eval_control_targets(joint, pa, u, u_times, ua, t_start, arm, n, target)
        ticks_per_step = int(1) << max_halvings
        for i in range(steps):
            t_i = t_start + R(i) * step
            ticks = int(0)
            level = int(0)
            while ticks < ticks_per_step:
                span = ticks_per_step >> level
                h = step / R(int(1) << level)
                t_mid = t_i + step * (R(ticks) + R(0.5) * R(span)) / R(ticks_per_step)
                ok, cres, dx, it = implicit_substep(joint, pa, ua, arm, n, u, u_times, t_mid, h, link_length,
                                                    constraint_tol, newton_tol, max_newton, chord_rate, q, qd, lam,
                                                    target, q_old, v_old, y, vh, force, fric, band, rhs, cp, dp,
                                                    sigma_out, factor_out)
                newton_out[arm] = newton_out[arm] + it
                if ok != 0:
                    worst_all = wp.max(worst_all, cres)
                    ticks += span
                    if level > 0 and ticks % (2 * span) == 0:
                        level -= 1
                else:
                    # back to the start of the failed step (q_n, v_n), half the step
                    for k in range(n + 1):
                        q[arm, k] = q_old[arm, k]
                        qd[arm, k] = v_old[arm, k]
                    halvings_out[arm] = halvings_out[arm] + 1
                    level += 1
                    if level > max_halvings:
                        status_out[arm] = step_offset + i + 1
                        constraint_error_out[arm] = wp.max(cres, dx)
                        return
        constraint_error_out[arm] = worst_all

    return _pytypes.SimpleNamespace(
        physics=P, Band=Band, joint_node_hessian=joint_node_hessian, assemble_jacobian=assemble_jacobian,
        band_factor=band_factor, band_solve=band_solve, midpoint_state=midpoint_state, step_residual=step_residual,
        advance_arms_implicit=advance_arms_implicit,
    )
