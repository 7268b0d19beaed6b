"""The fused plain rollout: one thread per arm advances many RATTLE substeps per launch.

Warp's CPU backend runs a launch on one thread with scalar code, so the cost of a step is the
arithmetic plus ~10 us per launch. A plain (non-taped) rollout therefore advances a whole
output interval (all its substeps) in one launch, one thread per arm, looping over the joints
of its own chain: the per-arm working set (a few rows of N+1 values) stays in L1, and the
chain's recursions (streamed force stencils, Thomas solves) are plain loops. Each pass below is
an ``@wp.func`` over one arm named after the physics it evaluates; the step reads like the force
balance (see :mod:`warp_softarm.dynamics.integrator` for the scheme):

    v      += h/2 M^-1 (F(q) + F_fric(v))           kick
    q      += h v                                    drift (+ warm start from the last tension)
    q, v   <- project_link_lengths (Newton, tridiagonal Thomas per iteration, while residual > tol)
    F      <- eval_conservative_forces(q, u(t+h))
    v      += h/2 M^-1 (F + F_fric(v))               kick
    v, sigma <- project_link_velocities (one tridiagonal solve)

With an object (physics/contact.py) F gains the obstacle force and F_fric the optional contact
damping (the initial forces get theirs from contact.add_obstacle_forces_kernel).

The in-place updates make these kernels unsuitable for a tape; the taped path uses
:mod:`.taped_step`, built from the same physics functions (:mod:`.physics`) and row solves
(:mod:`.chain_solves`).
"""


import types as _pytypes

import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.physics.contact import contact
from warp_softarm.physics.terms import physics, precision_factory

#: status codes beyond the failing step index are not needed: status[arm] = global step + 1.
DIVERGENCE_CONSTRAINT = wp.constant(1.0e-4)  # relative |d|^2/l^2 - 1 after projection that counts as blow-up


@precision_factory
def rollout(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the per-arm passes and the fused kernels."""
    P = physics(precision)
    R, V = P.real, P.vec2
    C = chain_solves(precision)
    CT = contact(precision)

    @wp.func
    def eval_control_targets_at(joint: P.JointRows, pa: int, u: P.Controls, ua: int, lo: int, hi: int, w: R,
                                arm: int, n: int, target_out: P.RealRows):
        """target_k = sin(alpha_k clip(u(s_k, t))) for k = 0..N-1, u(t) = (1-w) u[lo] + w u[hi] (docs/conventions.md 1, 4)."""
        for k in range(n):
            target_out[arm, k] = P.control_target_at(joint[pa, k], u, ua, lo, hi, w, k)

    @wp.func
    def eval_control_targets(joint: P.JointRows, pa: int, u: P.Controls, u_times: wp.array(dtype=R),
                             ua: int, t: R, arm: int, n: int, target_out: P.RealRows):
        """The control targets at time t (u tabulated at u_times)."""
        lo, w = P.control_segment(u_times, t)
        eval_control_targets_at(joint, pa, u, ua, lo, lo + 1, w, arm, n, target_out)

    @wp.func
    def eval_conservative_forces(joint: P.JointRows, pa: int, q: P.Vec2Rows, target: P.RealRows, arm: int, n: int,
                                 link_length: R, force_out: P.Vec2Rows):
        """F_j = -dV/dq_j = g_{j+1} - g_j, g_i = dV/dd_i = dV_{i-1}/dd_i + dV_i/dd_i (streamed)."""
        a = P.clamp_ghost_link(link_length)  # d_0
        carry = V(R(0.0), R(0.0))  # dV_{k-1}/dd_k
        pending = V(R(0.0), R(0.0))  # -g_{k-1}, waiting for +g_k
        for k in range(n):
            b = q[arm, k + 1] - q[arm, k]
            ga, gb = P.joint_gradients(a, b, joint[pa, k], target[arm, k], link_length)
            if k >= 1:
                g = carry + ga
                if k >= 2:
                    force_out[arm, k - 1] = pending + g
                pending = -g
            carry = gb
            a = b
        if n >= 2:
            force_out[arm, n - 1] = pending + carry
        force_out[arm, n] = -carry
        force_out[arm, 0] = V(R(0.0), R(0.0))

    @wp.func
    def eval_friction_forces(joint: P.JointRows, pa: int, qd: P.Vec2Rows, arm: int, n: int, link_length: R,
                             fric_out: P.Vec2Rows):
        """F_j = -beta_j w_j v_j - r_{j-1} + 2 r_j - r_{j+1}, r_k = dR/de_k (r_N = r_{N+1} = 0)."""
        dv_prev = V(R(0.0), R(0.0))  # d'_0 = 0: the base tangent is clamped
        r_km2 = V(R(0.0), R(0.0))
        r_km1 = V(R(0.0), R(0.0))
        for k in range(n + 2):
            # r_k for k = 0..N-1 (e_k = d'_{k+1} - d'_k), zero beyond
            r_k = V(R(0.0), R(0.0))
            if k < n:
                dv = qd[arm, k + 1] - qd[arm, k]
                if k == 0:
                    dv = qd[arm, 1]
                r_k = P.internal_friction_rate(dv - dv_prev, joint[pa, k], link_length)
                dv_prev = dv
            if k >= 2:
                j = k - 1
                fric_out[arm, j] = (P.environmental_friction(qd[arm, j], joint[pa, j])
                                    - r_km2 + R(2.0) * r_km1 - r_k)
            r_km2 = r_km1
            r_km1 = r_k
        # j = N: -r_{N-1} + 2 r_N - r_{N+1} with r_N = r_{N+1} = 0, handled at k = N+1 above.
        fric_out[arm, 0] = V(R(0.0), R(0.0))

    @wp.func
    def kick(joint: P.JointRows, pa: int, force: P.Vec2Rows, fric: P.Vec2Rows, arm: int, n: int, half_step: R,
             qd: P.Vec2Rows):
        """v_j += h/2 (F_j + F_fric_j) / m_j (velocity Verlet half kick)."""
        for j in range(1, n + 1):
            qd[arm, j] = qd[arm, j] + (half_step * joint[pa, j].inv_mass) * (force[arm, j] + fric[arm, j])

    @wp.func
    def kick_and_drift(joint: P.JointRows, pa: int, force: P.Vec2Rows, fric: P.Vec2Rows, arm: int, n: int, step: R,
                       link_length: R, lam_scale: R, sigma: P.RealRows, q: P.Vec2Rows, qd: P.Vec2Rows,
                       q_start_out: P.Vec2Rows) -> R:
        """v_j += h/2 (F_j + F_fric_j)/m_j, then q_j += h v_j, in one pass; keeps the old positions.

        Warm start of the position projection in the same pass: the multipliers
        lambda_k = lam_scale sigma_k (lam_scale = -h^2/(2 l): the tension of the previous velocity
        projection, i.e. the constraint impulse of the first half kick evaluated at t_n) are applied
        as q_j += w_j (lambda_j r_j - lambda_{j+1} r_{j+1}), v_j += (same)/h (r_k = d_k(q_n));
        lam_scale = 0 is the cold start. Returns max_k | |d_k|^2 - l^2 | / l^2 of the new positions
        (computed on the fly).
        """
        half = R(0.5) * step
        inv_step = R(1.0) / step
        l2 = link_length * link_length
        q_prev_old = q[arm, 0]
        q_prev_new = q_prev_old
        qk = q[arm, 1]
        lam_k = lam_scale * sigma[arm, 1]
        worst = R(0.0)
        q_start_out[arm, 0] = q_prev_old
        for k in range(1, n + 1):
            r_k = qk - q_prev_old
            r_next = V(R(0.0), R(0.0))
            lam_next = R(0.0)
            q_next = qk
            if k < n:
                q_next = q[arm, k + 1]
                r_next = q_next - qk
                lam_next = lam_scale * sigma[arm, k + 1]
            w_k = joint[pa, k].inv_mass
            dq = C.constraint_impulse(w_k, lam_k, r_k, lam_next, r_next)
            v = qd[arm, k] + (half * w_k) * (force[arm, k] + fric[arm, k]) + inv_step * dq
            qd[arm, k] = v
            q_start_out[arm, k] = qk
            qn = qk + step * v
            q[arm, k] = qn
            d = qn - q_prev_new
            worst = wp.max(worst, wp.abs(wp.dot(d, d) - l2))
            q_prev_old = qk
            q_prev_new = qn
            qk = q_next
            lam_k = lam_next
        return worst / l2

    @wp.func
    def project_link_lengths(joint: P.JointRows, pa: int, q_start: P.Vec2Rows, arm: int, n: int, step: R,
                             link_length: R, tol: R, max_newton: int, residual: R, q: P.Vec2Rows, qd: P.Vec2Rows,
                             cp: P.RealRows, dp: P.RealRows) -> R:
        """RATTLE position projection: |d_k| = l via Newton in the multipliers lambda_k.

        q_j <- q_j + w_j (lambda_j r_j - lambda_{j+1} r_{j+1}) (r: links of q_start, the start of
        the step), v_j <- v_j + (same)/h; each Newton step solves the tridiagonal Jacobian of
        C_k = |d_k|^2 - l^2 by the Thomas algorithm (chain_solves.position_newton_sweep).
        ``residual`` is max_k |C_k| / l^2 of the incoming positions (kick_and_drift measures it);
        the backward sweep measures it again on the updated positions (d_{k+1} is final once q_k
        is), so the convergence test costs no extra pass. Iterates while the residual exceeds
        ``tol``, at most ``max_newton`` times (tol = 0: exactly max_newton iterations). Returns
        max_k |C_k| / l^2 after the last iteration.
        """
        l2 = link_length * link_length
        inv_step = R(1.0) / step
        worst = residual
        it = int(0)
        while worst > tol and it < max_newton:
            it += 1
            C.position_newton_sweep(joint, pa, arm, n, link_length, q, q_start, cp, dp)
            worst = R(0.0)
            lam_next = R(0.0)
            r_next = V(R(0.0), R(0.0))
            q_next = q[arm, n]  # updated q_{k+1} (unused at k = N)
            for kk in range(n):
                kb = n - kk
                lam = C.back_substitute(cp[arm, kb], dp[arm, kb], lam_next)
                r_k = q_start[arm, kb] - q_start[arm, kb - 1]
                dq = C.constraint_impulse(joint[pa, kb].inv_mass, lam, r_k, lam_next, r_next)
                qk = q[arm, kb] + dq
                q[arm, kb] = qk
                qd[arm, kb] = qd[arm, kb] + inv_step * dq
                if kb < n:
                    d = q_next - qk
                    worst = wp.max(worst, wp.abs(wp.dot(d, d) - l2))
                q_next = qk
                lam_next = lam
                r_next = r_k
            d = q_next - q[arm, 0]
            worst = wp.max(worst, wp.abs(wp.dot(d, d) - l2)) / l2
        return worst

    @wp.func
    def project_link_velocities(joint: P.JointRows, pa: int, q: P.Vec2Rows, arm: int, n: int, step: R,
                                link_length: R, qd: P.Vec2Rows, cp: P.RealRows, dp: P.RealRows, sigma_out: P.RealRows):
        """RATTLE velocity projection d_k . (v_k - v_{k-1}) = 0 (one tridiagonal solve).

        v_j <- v_j + w_j (mu_j d_j - mu_{j+1} d_{j+1}); the tension is sigma_k = -2 l mu_k / h, the
        multiplier of the second half kick (force -sigma_k d_k/l on q_k, paper's sigma).
        """
        C.project_velocities(joint, pa, arm, n, q, qd, cp, dp, R(-2.0) * link_length / step, qd, sigma_out)

    @wp.kernel(module="unique")
    def initialize_forces(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R), t_start: R,
        # state in
        q: P.Vec2Rows,
        # out
        target_out: P.RealRows, force_out: P.Vec2Rows,
    ):
        """Conservative forces F(q, u(t_start)) that the first half kick needs."""
        arm = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        eval_control_targets(joint, pa, u, u_times, ua, t_start, arm, nodes, target_out)
        eval_conservative_forces(joint, pa, q, target_out, arm, nodes, link_length, force_out)

    @wp.kernel(module="unique")
    def advance_arms(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R),
        # integration
        t_start: R, step: R, substeps: int, step_offset: int, tol: R, max_newton: int,
        # state, advanced in place (plain rollouts only)
        q: P.Vec2Rows, qd: P.Vec2Rows, force: P.Vec2Rows, target: P.RealRows,
        # scratch rows
        fric: P.Vec2Rows, q_start: P.Vec2Rows, cp: P.RealRows, dp: P.RealRows,
        # out
        sigma_out: P.RealRows, status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
        # the object as an obstacle (physics/contact.py; active = 0: none, no extra arithmetic)
        obstacle: CT.Obstacle,
    ):
        """Advance every arm by ``substeps`` RATTLE steps of size h (one thread per arm)."""
        arm = wp.tid()
        if status_out[arm] != 0:
            return
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        n = nodes
        half = R(0.5) * step
        # warm start of the position projection from the last tension (plain rollouts); tol = 0
        # asks for a fixed number of Newton iterations from the drift (the adjoint's smooth map)
        lam_scale = R(0.0)
        if tol > R(0.0):
            lam_scale = -step * step / (R(2.0) * link_length)
        worst = constraint_error_out[arm]
        damped = obstacle.active != 0 and obstacle.damping > R(0.0)
        for i in range(substeps):
            eval_friction_forces(joint, pa, qd, arm, n, link_length, fric)
            if damped:
                CT.add_contact_damping(obstacle, arm, q, qd, fric)
            res = kick_and_drift(joint, pa, force, fric, arm, n, step, link_length, lam_scale, sigma_out, q, qd,
                                 q_start)
            err = project_link_lengths(joint, pa, q_start, arm, n, step, link_length, tol, max_newton, res, q, qd,
                                       cp, dp)
            if not (err <= R(DIVERGENCE_CONSTRAINT)):
                status_out[arm] = step_offset + i + 1
                constraint_error_out[arm] = err
                return
            worst = wp.max(worst, err)
            if u.shape[1] > 1:
                eval_control_targets(joint, pa, u, u_times, ua, t_start + R(i + 1) * step, arm, n, target)
            eval_conservative_forces(joint, pa, q, target, arm, n, link_length, force)
            if obstacle.active != 0:
                CT.add_obstacle_forces(obstacle, arm, q, force)
            eval_friction_forces(joint, pa, qd, arm, n, link_length, fric)
            if damped:
                CT.add_contact_damping(obstacle, arm, q, qd, fric)
            kick(joint, pa, force, fric, arm, n, half, qd)
            project_link_velocities(joint, pa, q, arm, n, step, link_length, qd, cp, dp, sigma_out)
        constraint_error_out[arm] = worst

    return _pytypes.SimpleNamespace(
        physics=P, control_segment=P.control_segment, control_at=P.control_at,
        eval_control_targets_at=eval_control_targets_at, eval_control_targets=eval_control_targets,
        eval_conservative_forces=eval_conservative_forces, eval_friction_forces=eval_friction_forces, kick=kick,
        kick_and_drift=kick_and_drift, project_link_lengths=project_link_lengths,
        project_link_velocities=project_link_velocities, initialize_forces=initialize_forces,
        advance_arms=advance_arms,
    )
