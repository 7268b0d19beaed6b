"""Per-step kernels of a taped RATTLE rollout (one state per step; used by warp_softarm.control.adjoint).

The fused plain rollout (:mod:`.rollout`) advances states in place, which a ``wp.Tape`` cannot
differentiate. Here one RATTLE step (see :mod:`warp_softarm.dynamics.integrator`) is five launches that
each read the arrays of the previous stage and write fresh ones, never overwriting an array the
tape has read:

    kick_drift             vh = v + h/2 M^-1 (F + F_fric(v)),  qp = q + h vh        (B, N+1)
    project_positions      q' = qp + W R^T lambda with |d_k(q')| = l; vp = vh + (q'-qp)/h   (B,)
    eval_conservative_forces F' = -dV/dq (q', u(t+h))                                  (B, N+1)
    kick                   vh2 = vp + h/2 M^-1 (F' + F_fric(vp))                        (B, N+1)
    project_velocities     v' = vh2 + W G(q')^T mu with G(q') v' = 0                    (B,)

The stencil kernels are built from the ``@wp.func``'s of :mod:`.physics` (the same functions
the fused rollout uses) and are differentiated by Warp's autodiff. The two projections are
chain recursions (Newton with Thomas solves); Warp cannot differentiate their loop-carried
recursions, so they (:mod:`.chain_solves`, shared with the fused adjoint) are launched outside the tape and their adjoints are recorded with
``Tape.record_func``: the implicit-function adjoints below (exact for the converged projection;
the forward runs a fixed number of Newton iterations so that the map is smooth at round-off).

Position projection adjoint (r_k = d_k(q), the links at the start of the step, d'_k = d_k(q'),
M = D W R^T with D = dC/dq(q') = 2 G(q'), tridiagonal, non-symmetric):

    solve M^T xi = R W qbar',  zbar = qbar' - D^T xi,  qpbar += zbar,
    rbar_k = lambda_k (w_k zbar_k - w_{k-1} zbar_{k-1})  ->  qbar_k += rbar_k - rbar_{k+1}.

Velocity projection adjoint (A = G W G^T, symmetric tridiagonal):

    solve A nu = G W vbar',  ybar = vbar' - G^T nu,
    dbar_k = mu_k (w_k ybar_k - w_{k-1} ybar_{k-1}) - nu_k (v'_k - v'_{k-1}).

Gradients are accumulated (+=) into the ``.grad`` arrays: every consumer's adjoint runs before
its producer's in the reversed tape.

An object in the dynamics (physics/contact.py) adds its force to F after eval_conservative_forces
(``add_obstacle_forces``, launched outside the tape: the polygon's nearest-feature search is a
loop-carried recursion too) with its adjoint qbar += (dF_obs/dq)^T Fbar recorded by
``Tape.record_func`` (``obstacle_force_adjoint``: the Hessian-vector product of the one
definition, which the fused adjoints apply as well). Contact damping (``obstacle_friction``) enters a
kick as force + F_cd(q, v) in a fresh array (contact.add_contact_damping_kernel, also outside the
tape, its adjoint contact.contact_damping_adjoint_kernel recorded).
"""


import types as _pytypes

import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.physics.contact import contact
from warp_softarm.physics.terms import physics, precision_factory


@precision_factory
def taped_step(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the per-step kernels and the projection adjoints."""
    P, C = physics(precision), chain_solves(precision)  # the terms, the projections' row solves
    CT = contact(precision)  # the object as an obstacle
    R, V = P.real, P.vec2

    @wp.func
    def link_potential_gradient(joint: P.JointRows, pa: int, q: P.Vec2Rows, arm: int, i: int, n: int,
                                link_length: R, u: P.Controls, ua: int, lo: int, hi: int, w: R) -> V:
        """g_i = dV_{i-1}/dd_i + dV_i/dd_i for i = 1..N (V_N exerts no force, physics.py)."""
        a = P.link_vector(q, arm, i - 1, link_length)
        b = P.link_vector(q, arm, i, link_length)
        jp = joint[pa, i - 1]
        ga, gb = P.joint_gradients(a, b, jp, P.control_target_at(jp, u, ua, lo, hi, w, i - 1), link_length)
        g = gb
        if i < n:
            c = P.link_vector(q, arm, i + 1, link_length)
            jn = joint[pa, i]
            ga2, gb2 = P.joint_gradients(b, c, jn, P.control_target_at(jn, u, ua, lo, hi, w, i), link_length)
            g = gb + ga2
        return g

    @wp.func
    def link_rate(qd: P.Vec2Rows, arm: int, k: int) -> V:
        """d'_k = v_k - v_{k-1} (k >= 1), d'_0 = 0 (clamped base tangent)."""
        if k == 0:
            return V(R(0.0), R(0.0))
        return qd[arm, k] - qd[arm, k - 1]

    @wp.func
    def friction_rate(joint: P.JointRows, pa: int, qd: P.Vec2Rows, arm: int, k: int, n: int, link_length: R) -> V:
        """r_k = gamma_k (d'_{k+1} - d'_k) / l^3 for k = 0..N-1, zero beyond (physics.py)."""
        if k >= n:
            return V(R(0.0), R(0.0))
        return P.internal_friction_rate(link_rate(qd, arm, k + 1) - link_rate(qd, arm, k), joint[pa, k], link_length)

    @wp.func
    def friction_force(joint: P.JointRows, pa: int, qd: P.Vec2Rows, arm: int, j: int, n: int, link_length: R) -> V:
        """F_fric_j = -beta_j w_j v_j - r_{j-1} + 2 r_j - r_{j+1} (j >= 1), as in the fused rollout."""
        return (P.environmental_friction(qd[arm, j], joint[pa, j])
                - friction_rate(joint, pa, qd, arm, j - 1, n, link_length)
                + R(2.0) * friction_rate(joint, pa, qd, arm, j, n, link_length)
                - friction_rate(joint, pa, qd, arm, j + 1, n, link_length))

    @wp.func
    def half_kick(joint: P.JointRows, pa: int, qd: P.Vec2Rows, force: P.Vec2Rows, arm: int, j: int, n: int,
                  link_length: R, step: R) -> V:
        """vh_j = v_j + h/2 w_j (F_j + F_fric_j(v)) for j >= 1, vh_0 = 0 (velocity Verlet half kick)."""
        vh = V(R(0.0), R(0.0))
        if j >= 1:
            fr = friction_force(joint, pa, qd, arm, j, n, link_length)
            vh = qd[arm, j] + (R(0.5) * step * joint[pa, j].inv_mass) * (force[arm, j] + fr)
        return vh

    @wp.kernel(module="unique")
    def eval_conservative_forces(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control: samples lo, hi and weight w of u(t)
        u: P.Controls, lo: int, hi: int, w: R,
        # state in
        q: P.Vec2Rows,
        # out
        force_out: P.Vec2Rows,
    ):
        """F_j = -dV/dq_j = g_{j+1} - g_j (g_{N+1} = 0, F_0 = 0) at (q, u(t)) (paper Sec. 2.1)."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        f = V(R(0.0), R(0.0))
        if j >= 1:
            f = -link_potential_gradient(joint, pa, q, arm, j, nodes, link_length, u, ua, lo, hi, w)
            if j < nodes:
                f = f + link_potential_gradient(joint, pa, q, arm, j + 1, nodes, link_length, u, ua, lo, hi, w)
        force_out[arm, j] = f

    @wp.kernel(module="unique")
    def kick_drift(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # integration
        step: R,
        # state in
        q: P.Vec2Rows, qd: P.Vec2Rows, force: P.Vec2Rows,
        # out
        vh_out: P.Vec2Rows, qp_out: P.Vec2Rows,
    ):
        """vh = v + h/2 M^-1 (F + F_fric(v)) (half kick), qp = q + h vh (drift)."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        vh = half_kick(joint, pa, qd, force, arm, j, nodes, link_length, step)
        vh_out[arm, j] = vh
        qp_out[arm, j] = q[arm, j] + step * vh

    @wp.kernel(module="unique")
    def kick(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # integration
        step: R,
        # state in
        qd: P.Vec2Rows, force: P.Vec2Rows,
        # out
        vh_out: P.Vec2Rows,
    ):
        """vh = v + h/2 M^-1 (F + F_fric(v)) (the second half kick)."""
        arm, j = wp.tid()
        pa = arm % joint.shape[0]
        vh = half_kick(joint, pa, qd, force, arm, j, nodes, link_length, step)
        vh_out[arm, j] = vh

    @wp.kernel(module="unique")
    def tip_target_distance(
        # state in
        q: P.Vec2Rows, targets: wp.array(dtype=V), nodes: int, frame: int,
        # out
        jq_out: P.RealRows,
    ):
        """J_q*(t) = |q(1,t) - q*|^2 of every arm, written to row ``frame`` (paper Sec. 3.2)."""
        arm = wp.tid()
        d = q[arm, nodes] - targets[arm % targets.shape[0]]
        jq_out[frame, arm] = wp.dot(d, d)

    @wp.kernel(module="unique")
    def segment_loss(
        # model
        joint: P.JointRows, nodes: int,
        # weights
        frame_weights: wp.array(dtype=R), distance_weight: R, kinetic_weight: R,
        # state in
        jq: P.RealRows, qd_final: P.Vec2Rows,
        # out
        loss_out: wp.array(dtype=R),
    ):
        """Per-arm loss of a segment: a_q sum_f c_f J_q(t_f) + a_v J_v(t_end) (last launch)."""
        arm = wp.tid()
        pa = arm % joint.shape[0]
        total = R(0.0)
        for f in range(frame_weights.shape[0]):
            total += frame_weights[f] * jq[f, arm]
        kinetic = R(0.0)
        for k in range(1, nodes + 1):
            kinetic += P.kinetic_energy(qd_final[arm, k], joint[pa, k])
        loss_out[arm] = distance_weight * total + kinetic_weight * kinetic

    # ------------------------------------------------------------------ projections (custom adjoints)

    @wp.kernel(enable_backward=False, module="unique")
    def project_positions(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # integration
        step: R, iterations: int, tol: R,
        # state in: q at the start of the step (links r), predicted positions, half-kick velocities
        q: P.Vec2Rows, qp: P.Vec2Rows, vh: P.Vec2Rows,
        # scratch
        cp: P.RealRows, dp: P.RealRows,
        # out
        q_out: P.Vec2Rows, vp_out: P.Vec2Rows, lam_out: P.RealRows,
    ):
        """RATTLE position projection: Newton to tol, at most ``iterations`` (chain_solves.project_positions)."""
        arm = wp.tid()
        C.project_positions(joint, arm % joint.shape[0], arm, nodes, link_length, step, iterations, tol, q, qp, vh,
                            cp, dp, q_out, vp_out, lam_out)

    @wp.kernel(enable_backward=False, module="unique")
    def project_positions_adjoint(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # integration
        step: R,
        # forward values
        q: P.Vec2Rows, q_new: P.Vec2Rows, lam: P.RealRows,
        # incoming adjoints
        adj_q_new: P.Vec2Rows, adj_vp: P.Vec2Rows,
        # scratch
        cp: P.RealRows, dp: P.RealRows, zbar: P.Vec2Rows,
        # adjoints, accumulated
        adj_q: P.Vec2Rows, adj_qp: P.Vec2Rows, adj_vh: P.Vec2Rows,
    ):
        """Implicit-function adjoint of project_positions (module docstring)."""
        arm = wp.tid()
        C.project_positions_adjoint(joint, arm % joint.shape[0], arm, nodes, step, q, q_new, lam, adj_q_new, adj_vp,
                                    cp, dp, zbar, adj_q, adj_qp, adj_vh)

    @wp.kernel(enable_backward=False, module="unique")
    def project_velocities(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # state in
        q: P.Vec2Rows, vh: P.Vec2Rows,
        # scratch
        cp: P.RealRows, dp: P.RealRows,
        # out
        v_out: P.Vec2Rows, mu_out: P.RealRows,
    ):
        """RATTLE velocity projection d_k . (v_k - v_{k-1}) = 0 (one tridiagonal solve)."""
        arm = wp.tid()
        C.project_velocities(joint, arm % joint.shape[0], arm, nodes, q, vh, cp, dp, R(1.0), v_out, mu_out)

    @wp.kernel(enable_backward=False, module="unique")
    def project_velocities_adjoint(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # forward values
        q: P.Vec2Rows, v_new: P.Vec2Rows, mu: P.RealRows,
        # incoming adjoint
        adj_v_new: P.Vec2Rows,
        # scratch
        cp: P.RealRows, dp: P.RealRows, ybar: P.Vec2Rows,
        # adjoints, accumulated
        adj_q: P.Vec2Rows, adj_vh: P.Vec2Rows,
    ):
        """Implicit adjoint of project_velocities (module docstring)."""
        arm = wp.tid()
        C.project_velocities_adjoint(joint, arm % joint.shape[0], arm, nodes, q, v_new, mu, adj_v_new, cp, dp, ybar,
                                     adj_q, adj_vh)

    return _pytypes.SimpleNamespace(
        physics=P, eval_conservative_forces=eval_conservative_forces, kick_drift=kick_drift, kick=kick,
        tip_target_distance=tip_target_distance, segment_loss=segment_loss,
        project_positions=project_positions, project_positions_adjoint=project_positions_adjoint,
        project_velocities=project_velocities, project_velocities_adjoint=project_velocities_adjoint,
        add_obstacle_forces=CT.add_obstacle_forces_kernel, obstacle_force_adjoint=CT.obstacle_force_adjoint_kernel,
        contact=CT,
    )
