"""Hand-written fused adjoint of a checkpoint segment: one thread per arm, one launch per segment.

The taped replay (:mod:`.taped_step`, ``DynamicObjective(adjoint="tape")``) costs ~10 kernel
launches per internal step; on Warp's CPU backend launch overhead dominates. This kernel does
the same discrete adjoint in one launch per checkpoint segment:

1. Recompute the segment forward from its checkpoint (q, v) with exactly the step of the taped
   replay (kick + drift, fixed-iteration Newton position projection from the drift, forces at
   the new positions, kick, velocity projection), storing q_i, v_i, the accumulated position
   multipliers lambda_i and the velocity multipliers mu_i per step in per-arm scratch; on the
   way the segment's sum_f c_f |q_N(t_f) - q*|^2 (``jq_out``) and the kinetic energy of its last
   state (``kinetic_out``), so a gradient needs no separate observable pass.
2. The reverse sweep, step by step (adjoints are per-arm rows):

       velocity projection   implicit adjoint (as taped_step.project_velocities_adjoint)
       second half kick      vpbar = vh2bar + L (h/2 W vh2bar),  Fbar' += h/2 W vh2bar
       forces at q'          qbar' += Delta^T H_d (-Delta Fbar'),  ubar += (dg/dtarget)^T (...)
       position projection   implicit adjoint (as taped_step.project_positions_adjoint)
       drift                 qbar += qpbar, vhbar += h qpbar
       first half kick       vbar = vhbar + L (h/2 W vhbar),  Fbar = h/2 W vhbar

   L is the (symmetric, linear) friction operator F_fric(v) = L v, so its adjoint is the same
   friction stencil applied to the adjoint row. H_d is the Hessian of V in the links d_k, applied
   per joint by physics.joint_hessian_product from the terms' own first and second derivatives in
   c = d_k x d_{k+1} and p = d_k . d_{k+1} (physics/terms.py: a new term brings its second
   derivatives there, nothing here changes). Subgradients at the kinks follow Warp's autodiff
   (physics.is_positive: the penalty's second derivative is taken where cos(alpha) - p/l^2 > 0;
   physics.control_target_du: the control passes for -bound <= u < bound), so the result equals
   the tape's to round-off (tests/test_control.py, tests/test_model_terms.py check it).

Why hand-written (the tape stays the reference): the taped replay's ~10 launches per internal
step cost ~30-80 us each on Warp's CPU backend; measured at N = 50, T = 2, B = 1 (26,000 steps,
docs/control.md): gradient 0.275 s fused against 9.62 s taped (32x its forward), at B = 64,
T = 0.2: 3.28 s against 7.82 s. Warp's autodiff cannot run inside this kernel either: the
step is a loop-carried recursion (Thomas sweeps, Newton), which Warp's reverse mode does not
replay.

The result is accumulated into ``u_grad`` (B, M, N+1); ``adj_q``/``adj_v`` carry the adjoint of
the segment's last state in and of its first state out.
"""


import types as _pytypes

import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.physics.terms import physics, precision_factory
from warp_softarm.dynamics.kernels.rollout import rollout


@precision_factory
def fused_adjoint(precision) -> _pytypes.SimpleNamespace:
    P = physics(precision)
    R, V = P.real, P.vec2
    Vec2Steps = wp.array3d(dtype=V)
    RealSteps = wp.array3d(dtype=R)
    C = chain_solves(precision)
    RO = rollout(precision)
    friction = RO.eval_friction_forces  # out = L x, the friction force of velocities x

    @wp.func
    def forces(joint: P.JointRows, pa: int, q: P.Vec2Rows, arm: int, n: int, link_length: R,
               u: P.Controls, ua: int, lo: int, hi: int, w: R, target_scratch: P.RealRows, out: P.Vec2Rows):
        """F = -dV/dq at (q, u(t)): the rollout's passes (target_scratch: a row free at this point)."""
        RO.eval_control_targets_at(joint, pa, u, ua, lo, hi, w, arm, n, target_scratch)
        RO.eval_conservative_forces(joint, pa, q, target_scratch, arm, n, link_length, out)

    @wp.func
    def force_adjoint(joint: P.JointRows, pa: int, q: P.Vec2Rows, arm: int, n: int, link_length: R,
                      u: P.Controls, ua: int, lo: int, hi: int, w: R, fbar: P.Vec2Rows, dbar: P.Vec2Rows,
                      qbar: P.Vec2Rows, u_grad: P.Controls):
        """qbar += (dF/dq)^T fbar, u_grad += (dF/du)^T fbar (fbar_0 ignored: F_0 = 0).

        F = -Delta^T g (g_k = dV/dd_k), so with gbar = -Delta fbar per joint (abar, bbar):
        dbar = H_d gbar (physics.joint_hessian_product), qbar += Delta^T dbar, and the target's
        share d(grad V_k . gbar)/dtarget_k times dtarget_k/du_k.
        """
        for k in range(n + 1):
            dbar[arm, k] = V(R(0.0), R(0.0))
        a = P.clamp_ghost_link(link_length)
        abar = V(R(0.0), R(0.0))
        for k in range(n):
            b = q[arm, k + 1] - q[arm, k]
            # gbar_{k+1} = Fbar_k - Fbar_{k+1}, gbar = -Delta Fbar (F = -Delta^T g)
            bbar = -fbar[arm, k + 1]
            if k >= 1:
                bbar = fbar[arm, k] - fbar[arm, k + 1]
            jp = joint[pa, k]
            uk = P.control_at(u, ua, lo, hi, w, k)
            da, db, dtarget = P.joint_hessian_product(a, b, abar, bbar, jp, P.control_target(uk, jp.alpha, jp.u_bound),
                                                    link_length)
            if k >= 1:
                dbar[arm, k] = dbar[arm, k] + da
            dbar[arm, k + 1] = dbar[arm, k + 1] + db
            ub = dtarget * P.control_target_du(uk, jp.alpha, jp.u_bound)
            if ub != R(0.0):
                u_grad[ua, lo, k] = u_grad[ua, lo, k] + (R(1.0) - w) * ub
                u_grad[ua, hi, k] = u_grad[ua, hi, k] + w * ub
            a = b
            abar = bbar
        for j in range(1, n + 1):
            nxt = V(R(0.0), R(0.0))
            if j < n:
                nxt = dbar[arm, j + 1]
            qbar[arm, j] = qbar[arm, j] + dbar[arm, j] - nxt

    @wp.func
    def kick_adjoint(joint: P.JointRows, pa: int, xbar: P.Vec2Rows, arm: int, n: int, link_length: R, step: R,
                     tmp: P.Vec2Rows, fric: P.Vec2Rows, vbar_out: P.Vec2Rows, fbar: P.Vec2Rows):
        """x = v + h/2 W (F + L v): vbar_out = xbar + L (h/2 W xbar) (set), fbar += h/2 W xbar."""
        half = R(0.5) * step
        tmp[arm, 0] = V(R(0.0), R(0.0))
        for j in range(1, n + 1):
            tmp[arm, j] = (half * joint[pa, j].inv_mass) * xbar[arm, j]
        friction(joint, pa, tmp, arm, n, link_length, fric)
        for j in range(1, n + 1):
            vbar_out[arm, j] = xbar[arm, j] + fric[arm, j]
            fbar[arm, j] = fbar[arm, j] + tmp[arm, j]
        vbar_out[arm, 0] = V(R(0.0), R(0.0))

    @wp.func
    def load(src: Vec2Steps, i: int, arm: int, n: int, dst: P.Vec2Rows):
        for k in range(n + 1):
            dst[arm, k] = src[arm, i, k]

    @wp.func
    def load_real(src: RealSteps, i: int, arm: int, n: int, dst: P.RealRows):
        for k in range(n + 1):
            dst[arm, k] = src[arm, i, k]

    @wp.func
    def zero_row(x: P.Vec2Rows, arm: int, n: int):
        for k in range(n + 1):
            x[arm, k] = V(R(0.0), R(0.0))

    @wp.func
    def replay_step(joint: P.JointRows, pa: int, arm: int, n: int, link_length: R, u: P.Controls, ua: int,
                    lo: int, hi: int, w: R, step: R, iterations: int, qa: P.Vec2Rows, qb: P.Vec2Rows, v: P.Vec2Rows,
                    vh: P.Vec2Rows, qp: P.Vec2Rows, force: P.Vec2Rows, fric: P.Vec2Rows, lam: P.RealRows,
                    mu: P.RealRows,
                    cp: P.RealRows, dp: P.RealRows):
        """One step of the taped replay: (qa, v, force = F(qa)) -> (qb, v, force = F(qb, u(lo, hi, w))),
        with the step's multipliers in lam, mu."""
        half = R(0.5) * step
        friction(joint, pa, v, arm, n, link_length, fric)
        vh[arm, 0] = V(R(0.0), R(0.0))
        qp[arm, 0] = qa[arm, 0]
        for j in range(1, n + 1):
            x = v[arm, j] + (half * joint[pa, j].inv_mass) * (force[arm, j] + fric[arm, j])
            vh[arm, j] = x
            qp[arm, j] = qa[arm, j] + step * x
        C.project_positions(joint, pa, arm, n, link_length, step, iterations, qa, qp, vh, cp, dp, qb, v, lam)
        forces(joint, pa, qb, arm, n, link_length, u, ua, lo, hi, w, dp, force)  # dp: free between the projections
        friction(joint, pa, v, arm, n, link_length, fric)
        for j in range(1, n + 1):
            v[arm, j] = v[arm, j] + (half * joint[pa, j].inv_mass) * (force[arm, j] + fric[arm, j])
        C.project_velocities(joint, pa, arm, n, qb, v, cp, dp, R(1.0), v, mu)

    @wp.kernel(enable_backward=False, module="unique")
    def replay_forward(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control and its interpolation weights per global internal step
        u: P.Controls, step_lo: wp.array(dtype=int), step_hi: wp.array(dtype=int), step_w: wp.array(dtype=R),
        # steps (the whole horizon from rest at q0), substeps per frame, step size, Newton iterations
        steps: int, substeps: int, step: R, iterations: int, divergence: R,
        # trapezoid weights of the frames, targets, initial positions
        frame_weights: wp.array(dtype=R), targets: wp.array(dtype=V), q0: P.Vec2Rows,
        # per-arm scratch rows (B, N+1)
        qa: P.Vec2Rows, qb: P.Vec2Rows, v: P.Vec2Rows, vh: P.Vec2Rows, qp: P.Vec2Rows, force: P.Vec2Rows,
        fric: P.Vec2Rows,
        lam: P.RealRows, mu: P.RealRows, cp: P.RealRows, dp: P.RealRows,
        # out: sum_f c_f |q_N(t_f) - q*|^2, J_v(T), status (failing step + 1, 0 = fine), worst
        # relative link-length residual after a projection
        jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R), status_out: wp.array(dtype=int),
        error_out: wp.array(dtype=R),
    ):
        """J's state parts of the taped replay's rollout (what the fused adjoint differentiates),
        with no storage: the line searches' objective."""
        arm = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        n = nodes
        l2 = link_length * link_length
        tgt = targets[arm % targets.shape[0]]
        for k in range(n + 1):
            qa[arm, k] = q0[arm, k]
            v[arm, k] = V(R(0.0), R(0.0))
        status_out[arm] = 0
        d0 = qa[arm, n] - tgt
        total = frame_weights[0] * wp.dot(d0, d0)
        worst = R(0.0)
        forces(joint, pa, qa, arm, n, link_length, u, ua, step_lo[0], step_hi[0], step_w[0], dp, force)
        for i in range(steps):
            s = i + 1
            replay_step(joint, pa, arm, n, link_length, u, ua, step_lo[s], step_hi[s], step_w[s], step, iterations,
                        qa, qb, v, vh, qp, force, fric, lam, mu, cp, dp)
            err = R(0.0)
            for k in range(1, n + 1):
                d = qb[arm, k] - qb[arm, k - 1]
                err = wp.max(err, wp.abs(wp.dot(d, d) - l2))
                qa[arm, k] = qb[arm, k]
            err = err / l2
            if not (err <= divergence):
                status_out[arm] = i + 1
                error_out[arm] = err
                jq_out[arm] = R(0.0)
                kinetic_out[arm] = R(0.0)
                return
            worst = wp.max(worst, err)
            if s % substeps == 0:
                d = qb[arm, n] - tgt
                total += frame_weights[s // substeps] * wp.dot(d, d)
        kinetic = R(0.0)
        for k in range(1, n + 1):
            kinetic += P.kinetic_energy(v[arm, k], joint[pa, k])
        jq_out[arm] = total
        kinetic_out[arm] = kinetic
        error_out[arm] = worst

    @wp.kernel(enable_backward=False, module="unique")
    def segment_adjoint(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control and its interpolation weights per global internal step
        u: P.Controls, step_lo: wp.array(dtype=int), step_hi: wp.array(dtype=int), step_w: wp.array(dtype=R),
        # segment: first global step, steps, substeps per frame, step size, Newton iterations
        n0: int, steps: int, substeps: int, step: R, iterations: int,
        # loss: frame weights of the segment (row 0 = its first frame), a_q, a_v (0 unless last)
        frame_weights: wp.array(dtype=R), distance_weight: R, kinetic_weight: R, targets: wp.array(dtype=V),
        # checkpoint
        q_cp: P.Vec2Rows, v_cp: P.Vec2Rows,
        # per-step storage (B, steps + 1, N+1), arm-major
        Qs: Vec2Steps, Vs: Vec2Steps, LAMs: RealSteps, MUs: RealSteps,
        # per-arm scratch rows (B, N+1)
        qa: P.Vec2Rows, qb: P.Vec2Rows, v: P.Vec2Rows, vh: P.Vec2Rows, qp: P.Vec2Rows, force: P.Vec2Rows,
        fric: P.Vec2Rows,
        tmp: P.Vec2Rows, zbar: P.Vec2Rows, qbar: P.Vec2Rows, qabar: P.Vec2Rows, fbar: P.Vec2Rows, xbar: P.Vec2Rows,
        ybar: P.Vec2Rows, lam: P.RealRows, mu: P.RealRows, cp: P.RealRows, dp: P.RealRows,
        # adjoint of the last state in, of the first state out
        adj_q: P.Vec2Rows, adj_v: P.Vec2Rows,
        # out
        u_grad: P.Controls, jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R),
    ):
        arm = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        n = nodes
        half = R(0.5) * step
        tgt = targets[arm % targets.shape[0]]
        # ---------------- forward recompute
        for k in range(n + 1):
            qa[arm, k] = q_cp[arm, k]
            v[arm, k] = v_cp[arm, k]
            Qs[arm, 0, k] = q_cp[arm, k]
            Vs[arm, 0, k] = v_cp[arm, k]
        loss = R(0.0)
        d0 = qa[arm, n] - tgt
        loss += frame_weights[0] * wp.dot(d0, d0)
        forces(joint, pa, qa, arm, n, link_length, u, ua, step_lo[n0], step_hi[n0], step_w[n0], dp, force)
        for i in range(steps):
            s = n0 + i + 1
            replay_step(joint, pa, arm, n, link_length, u, ua, step_lo[s], step_hi[s], step_w[s], step, iterations,
                        qa, qb, v, vh, qp, force, fric, lam, mu, cp, dp)
            for k in range(n + 1):
                qa[arm, k] = qb[arm, k]
                Qs[arm, i + 1, k] = qb[arm, k]
                Vs[arm, i + 1, k] = v[arm, k]
                LAMs[arm, i, k] = lam[arm, k]
                MUs[arm, i, k] = mu[arm, k]
            if (i + 1) % substeps == 0:
                d = qb[arm, n] - tgt
                loss += frame_weights[(i + 1) // substeps] * wp.dot(d, d)
        kinetic = R(0.0)
        for k in range(1, n + 1):
            kinetic += P.kinetic_energy(v[arm, k], joint[pa, k])
        jq_out[arm] = loss
        kinetic_out[arm] = kinetic
        # ---------------- reverse sweep
        for k in range(n + 1):
            qbar[arm, k] = adj_q[arm, k]
            # vbar of state S
            xbar[arm, k] = adj_v[arm, k] + P.kinetic_energy_dv(v[arm, k], joint[pa, k], kinetic_weight)
        zero_row(fbar, arm, n)
        for ii in range(steps):
            i = steps - 1 - ii
            load(Qs, i, arm, n, qa)
            load(Qs, i + 1, arm, n, qb)
            load(Vs, i + 1, arm, n, v)
            load_real(LAMs, i, arm, n, lam)
            load_real(MUs, i, arm, n, mu)
            if (i + 1) % substeps == 0:
                d = qb[arm, n] - tgt
                qbar[arm, n] = qbar[arm, n] + (R(2.0) * distance_weight * frame_weights[(i + 1) // substeps]) * d
            # velocity projection: xbar = vbar' -> ybar (vh2bar), qbar += ...
            zero_row(ybar, arm, n)
            C.project_velocities_adjoint(joint, pa, arm, n, qb, v, mu, xbar, cp, dp, zbar, qbar, ybar)
            # second half kick: xbar = vpbar, fbar += h/2 W vh2bar
            kick_adjoint(joint, pa, ybar, arm, n, link_length, step, tmp, fric, xbar, fbar)
            # forces at q_{i+1}
            s = n0 + i + 1
            force_adjoint(joint, pa, qb, arm, n, link_length, u, ua, step_lo[s], step_hi[s], step_w[s], fbar, zbar,
                          qbar, u_grad)
            # position projection: adj of q_i (qabar), qp (tmp), vh (ybar)
            zero_row(qabar, arm, n)
            zero_row(tmp, arm, n)
            zero_row(ybar, arm, n)
            C.project_positions_adjoint(joint, pa, arm, n, step, qa, qb, lam, qbar, xbar, cp, dp, zbar, qabar, tmp,
                                      ybar)
            # drift qp = q + h vh
            for j in range(1, n + 1):
                qabar[arm, j] = qabar[arm, j] + tmp[arm, j]
                ybar[arm, j] = ybar[arm, j] + step * tmp[arm, j]
            # first half kick: xbar = vbar_i, fbar = h/2 W vhbar (F_i)
            zero_row(fbar, arm, n)
            kick_adjoint(joint, pa, ybar, arm, n, link_length, step, tmp, fric, xbar, fbar)
            for k in range(n + 1):
                qbar[arm, k] = qabar[arm, k]
        # forces at the segment's first state
        force_adjoint(joint, pa, qa, arm, n, link_length, u, ua, step_lo[n0], step_hi[n0], step_w[n0], fbar, zbar,
                      qbar, u_grad)
        for k in range(n + 1):
            adj_q[arm, k] = qbar[arm, k]
            adj_v[arm, k] = xbar[arm, k]

    return _pytypes.SimpleNamespace(physics=P, segment_adjoint=segment_adjoint, replay_forward=replay_forward)
