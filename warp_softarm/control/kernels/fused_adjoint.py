"""Hand-written fused adjoint of a checkpoint segment: one launch per segment, one arm per thread
(``adjoint="fused"``) or K arms per thread in vector lanes (``adjoint="lanes"``, the default).

The taped replay (:mod:`.taped_step`, ``DynamicObjective(adjoint="tape")``) costs ~10 kernel
launches per internal step; on Warp's CPU backend launch overhead dominates. These kernels do
the same discrete adjoint in one launch per checkpoint segment:

1. Recompute the segment forward from its checkpoint (q, v) with exactly the step of the taped
   replay (kick + drift, Newton position projection from the drift to the forward's tolerance,
   forces at the new positions, kick, velocity projection), keeping q_i, v_i, the control targets
   sin(alpha u) of the forces at q_i, the accumulated position multipliers lambda_i and the
   velocity multipliers mu_i of every step: the step works in place on step i's rows of
   step-major per-step arrays (``layout.step_rows``, views), which the reverse sweep reads there
   (no row copies: after a line search 1.81 -> 1.62 s at B = 64, N = 50, T = 0.2, float64, with
   flush_control_grad); on the way the segment's
   sum_f c_f |q_N(t_f) - q*|^2 (``jq_out``) and the kinetic energy of its last state
   (``kinetic_out``), so a one-segment gradient needs no separate forward.
2. The reverse sweep, step by step:

       velocity projection   implicit adjoint (chain_solves.project_velocities_adjoint)
       second half kick      vpbar = vh2bar + L (h/2 W vh2bar),  Fbar' += h/2 W vh2bar
       forces at q'          qbar' += Delta^T H_d (-Delta Fbar'),  ubar += (dg/dtarget)^T (...)
       position projection   implicit adjoint (chain_solves.project_positions_adjoint)
       drift                 qbar += qpbar, vhbar += h qpbar
       first half kick       vbar = vhbar + L (h/2 W vhbar),  Fbar = h/2 W vhbar

   L is the (symmetric, linear) friction operator F_fric(v) = L v, so its adjoint is the same
   friction stencil applied to the adjoint row. H_d is the Hessian of V in the links d_k, applied
   per joint by physics.joint_hessian_product_xy from the terms' own first and second derivatives
   in c = d_k x d_{k+1} and p = d_k . d_{k+1} (physics/terms.py: a new term brings its second
   derivatives there, nothing here changes). Subgradients at the kinks follow Warp's autodiff
   (physics.is_positive: the penalty's second derivative is taken where cos(alpha) - p/l^2 > 0;
   physics.control_target_du: the control passes for -bound <= u < bound; inside the clip it is
   taken from the stored target, physics.control_target_du_smooth), so the result equals
   the tape's to round-off (tests/test_control.py, tests/test_model_terms.py,
   tests/test_adjoint_lanes.py check it).

One definition, two layouts. The step, its adjoint and the kernels below are written once
(:func:`adjoint_kernels`) against a *layout* (:func:`one_arm_layout`, :func:`lane_layout`): how a row
of the chain is stored and which forward passes evaluate friction and forces on it. One arm per
thread uses the per-arm rows and the passes of dynamics/kernels/rollout.py; K arms per thread
(8 float32 / 4 float64) use the group rows and the passes of dynamics/kernels/rollout_groups.py
(the fastest forward). The projections and their adjoints are chain_solves' whole-chain
functions in both. Lanes never mix: an arm's gradient does not depend on which arms share its
group (the last group is padded with copies of the last arm, which are never written back).

The forward replay (``replay_forward``: the line searches' J, and the checkpoints of a gradient
with several segments) runs the same ``replay_step`` as the segment kernel, so the checkpoints
are states of the replay and J from the replay is the value differentiated, bit for bit.

Why hand-written (the tape stays the reference): the taped replay's ~10 launches per internal
step cost ~30-80 us each on Warp's CPU backend; measured at N = 50, T = 2, B = 1 (26,000 steps,
docs/control.md): gradient 0.275 s fused against 9.62 s taped (32x its forward), at B = 64,
T = 0.2: 3.28 s against 7.82 s. Warp's autodiff cannot run inside this kernel either: the
step is a loop-carried recursion (Thomas sweeps, Newton), which Warp's reverse mode does not
replay. Why lanes: at B = 64, N = 50, T = 2 (float64, one core, 24 substeps; CPU seconds,
benchmarks/bench_control.md) the one-arm-per-thread adjoint takes 47.8 s, 7.4x the vector-lane
forward of the same batch (6.0-6.4 s); in lanes 22.2 s (3.7x; 15.2 s = 2.5x after a line search,
whose checkpoints it reuses).

The result is accumulated into ``u_grad`` (B, M, N+1); ``adj_q``/``adj_v`` carry the adjoint of
the segment's last state in and of its first state out (in the layout's rows).
"""


import types as _pytypes
from typing import Any

import numpy as np
import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.dynamics.kernels.rollout import rollout
from warp_softarm.dynamics.kernels.rollout_groups import group_joint_array, rollout_groups
from warp_softarm.physics.contact import contact
from warp_softarm.physics.terms import physics, precision_factory


@precision_factory
def one_arm_layout(precision) -> _pytypes.SimpleNamespace:
    """One arm per thread: rows (B, N+1) of vec2, the passes of dynamics/kernels/rollout.py."""
    P = physics(precision)
    R, V = P.real, P.vec2
    RO = rollout(precision)
    CT = contact(precision)

    @wp.func
    def joint_row(joint: P.JointRows, i: int) -> int:
        return i % joint.shape[0]

    @wp.func
    def obstacle_forces(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows, out: P.Vec2Rows):
        """out += F_obs(q) (physics/contact.py)."""
        CT.add_obstacle_forces(ob, i, q, out)

    @wp.func
    def obstacle_adjoint(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows, fbar: P.Vec2Rows, qbar: P.Vec2Rows):
        """qbar += (dF_obs/dq)^T fbar (physics/contact.py's Hessian-vector product)."""
        CT.obstacle_force_adjoint(ob, i, q, fbar, qbar)

    @wp.func
    def grasp_penalty(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows) -> R:
        """The grasp functional's state term of the arm (physics/contact.py)."""
        return CT.grasp_penalty(ob, i, q)

    @wp.func
    def grasp_gradient(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows, scale: R, qbar: P.Vec2Rows):
        """qbar += scale d(grasp_penalty)/dq."""
        CT.add_grasp_penalty_gradient(ob, i, q, scale, qbar)

    @wp.func
    def write_real(i: int, batch: int, value: R, out: wp.array(dtype=R)):
        out[i] = value

    @wp.func
    def contact_damping(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows, v: P.Vec2Rows, out: P.Vec2Rows):
        """out += F_cd(q, v), the contact damping (physics/contact.py)."""
        CT.add_contact_damping(ob, i, q, v, out)

    @wp.func
    def contact_damping_adjoint(ob: CT.Obstacle, i: int, batch: int, q: P.Vec2Rows, v: P.Vec2Rows,
                                bar: P.Vec2Rows, qbar: P.Vec2Rows):
        """qbar += d(bar . F_cd(q, v))/dq."""
        CT.contact_damping_adjoint(ob, i, q, v, bar, qbar)

    @wp.func
    def friction(joint: P.JointRows, pa: int, v: P.Vec2Rows, i: int, n: int, link_length: R, out: P.Vec2Rows):
        """out = L v, the friction force of velocities v."""
        RO.eval_friction_forces(joint, pa, v, i, n, link_length, out)

    @wp.func
    def forces(joint: P.JointRows, pa: int, i: int, batch: int, q: P.Vec2Rows, n: int, link_length: R,
               u: P.Controls, lo: int, hi: int, w: R, target_scratch: P.RealRows, out: P.Vec2Rows):
        """F = -dV/dq at (q, u(t)) (target_scratch: a row free at this point)."""
        ua = i % u.shape[0]
        RO.eval_control_targets_at(joint, pa, u, ua, lo, hi, w, i, n, target_scratch)
        RO.eval_conservative_forces(joint, pa, q, target_scratch, i, n, link_length, out)

    @wp.func
    def kick_with_friction(joint: P.JointRows, pa: int, i: int, force: P.Vec2Rows, fric: P.Vec2Rows, n: int,
                           link_length: R, half: R, v: P.Vec2Rows):
        """v_j += h/2 w_j (F_j + F_fric_j(v))."""
        RO.eval_friction_forces(joint, pa, v, i, n, link_length, fric)
        RO.kick(joint, pa, force, fric, i, n, half, v)

    @wp.func
    def target_xy(targets: wp.array(dtype=V), i: int, batch: int):
        t = targets[i % targets.shape[0]]
        return t[0], t[1]

    @wp.func
    def load_controls(joint: P.JointRows, pa: int, u: P.Controls, i: int, batch: int, lo: int, hi: int, n: int,
                      ulo: P.RealRows, uhi: P.RealRows) -> int:
        """ulo[i, k] = u[lo, k], uhi[i, k] = u[hi, k] (a single sample: u[0, k] in both); 1 when every
        joint's samples are physics.control_target_du_is_smooth."""
        ua = i % u.shape[0]
        a = lo
        b = hi
        if u.shape[1] == 1:
            a = 0
            b = 0
        smooth = int(1)
        for k in range(n):
            ulo[i, k] = u[ua, a, k]
            uhi[i, k] = u[ua, b, k]
            jp = joint[pa, k]
            smooth = smooth * P.control_target_du_is_smooth(u[ua, a, k], jp.alpha, jp.u_bound)
            smooth = smooth * P.control_target_du_is_smooth(u[ua, b, k], jp.alpha, jp.u_bound)
        return smooth

    @wp.func
    def control_du(jp: P.JointParams, uk: R):
        """d sin(alpha_k clip(u_k)) / du_k."""
        return P.control_target_du(uk, jp.alpha, jp.u_bound)

    @wp.func
    def add_control_grad(u_grad: P.Controls, i: int, batch: int, lo: int, hi: int, k: int, glo: R, ghi: R):
        """u_grad[lo, k] += glo, u_grad[hi, k] += ghi (the shares of two control samples)."""
        ua = i % u_grad.shape[0]
        u_grad[ua, lo, k] = u_grad[ua, lo, k] + glo
        u_grad[ua, hi, k] = u_grad[ua, hi, k] + ghi

    @wp.func
    def start(i: int, batch: int, status: wp.array(dtype=int)):
        status[i] = 0

    @wp.func
    def record_divergence(err: R, divergence: R, i: int, batch: int, s: int, status: wp.array(dtype=int),
                          error_out: wp.array(dtype=R)) -> int:
        """Flag a projection residual above the divergence bound; 1 when no arm of the thread is left."""
        if not (err <= divergence):
            status[i] = s
            error_out[i] = err
            return 1
        return 0

    @wp.func
    def write_outputs(i: int, batch: int, total: R, kinetic: R, worst: R, status: wp.array(dtype=int),
                      jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R), error_out: wp.array(dtype=R)):
        if status[i] == 0:
            jq_out[i] = total
            kinetic_out[i] = kinetic
            error_out[i] = worst
        else:
            jq_out[i] = R(0.0)
            kinetic_out[i] = R(0.0)

    @wp.func
    def write_segment(i: int, batch: int, total: R, kinetic: R, jq_out: wp.array(dtype=R),
                      kinetic_out: wp.array(dtype=R)):
        jq_out[i] = total
        kinetic_out[i] = kinetic

    @wp.func
    def load_row(src: wp.array3d(dtype=V), s: int, i: int, n: int, dst: P.Vec2Rows):
        for k in range(n + 1):
            dst[i, k] = src[i, s, k]

    @wp.func
    def store_row(dst: wp.array3d(dtype=V), s: int, i: int, n: int, src: P.Vec2Rows):
        for k in range(n + 1):
            dst[i, s, k] = src[i, k]

    @wp.func
    def step_rows(src: wp.array3d(dtype=V), s: int):
        """Step s of step-major rows (steps, B, N+1) as rows (B, N+1) (a view)."""
        return src[s]

    def vec_rows(count, n1, device):
        return wp.zeros((count, n1), dtype=V, device=device)

    def vec_steps(count, steps, n1, device, first=None, step_major=False):
        """(B, steps, N+1) vec2, or (steps, B, N+1) (step_major: step_rows views); ``first`` (B, N+1, 2) into step 0."""
        a = np.zeros((steps, count, n1, 2) if step_major else (count, steps, n1, 2), dtype=P.types.np_dtype)
        if first is not None:
            a[(0,) if step_major else (slice(None), 0)] = first
        return wp.array(a, dtype=V, device=device)

    return _pytypes.SimpleNamespace(
        lanes=0, Joint=P.JointRows, Rows=P.Vec2Rows, Reals=P.RealRows, Steps=wp.array3d(dtype=V),
        RealSteps=wp.array3d(dtype=R), joint_row=joint_row, friction=friction, forces=forces,
        obstacle_forces=obstacle_forces, obstacle_adjoint=obstacle_adjoint, contact_damping=contact_damping,
        contact_damping_adjoint=contact_damping_adjoint, grasp_penalty=grasp_penalty, grasp_gradient=grasp_gradient,
        write_real=write_real,
        kick_with_friction=kick_with_friction, target_xy=target_xy, load_controls=load_controls, control_du=control_du,
        add_control_grad=add_control_grad, start=start, record_divergence=record_divergence,
        write_outputs=write_outputs, write_segment=write_segment, load_row=load_row, store_row=store_row,
        step_rows=step_rows,
        threads=lambda batch: batch, joint=lambda model, batch: model.joint, vec_rows=vec_rows, vec_steps=vec_steps,
        real_rows=lambda count, n1, device: wp.zeros((count, n1), dtype=R, device=device),
        real_steps=lambda count, steps, n1, device, step_major=False: wp.zeros(
            (steps, count, n1) if step_major else (count, steps, n1), dtype=R, device=device),
        rows_numpy=lambda rows: rows.numpy(),
    )


def _to_lanes(a: np.ndarray, lanes: int) -> np.ndarray:
    """(B, ...) per arm -> (G, ..., K) per group, the last group padded with the last arm."""
    B = a.shape[0]
    G = -(-B // lanes)
    arms = np.minimum(np.arange(G * lanes), B - 1)
    return np.moveaxis(a[arms].reshape(G, lanes, *a.shape[1:]), 1, -1)


@precision_factory
def lane_layout(precision, K: int) -> _pytypes.SimpleNamespace:
    """K arms per thread: group rows of K-vectors, the passes of dynamics/kernels/rollout_groups.py."""
    P = physics(precision)
    R, V = P.real, P.vec2
    RG = rollout_groups(precision, K)
    RL, Rows, LaneRows, LaneSteps, GJRows = RG.real_lanes, RG.Rows, RG.LaneRows, RG.LaneSteps, RG.GJRows
    CT = contact(precision)

    @wp.func
    def joint_row(joint: GJRows, g: int) -> int:
        return g

    @wp.func
    def obstacle_forces(ob: CT.Obstacle, g: int, batch: int, q: LaneRows, out: LaneRows):
        RG.add_obstacle_forces(ob, g, batch, q.x, q.y, out.x, out.y)

    @wp.func
    def obstacle_adjoint(ob: CT.Obstacle, g: int, batch: int, q: LaneRows, fbar: LaneRows, qbar: LaneRows):
        """qbar += (dF_obs/dq)^T fbar lane by lane (physics/contact.py)."""
        for lane in range(wp.static(K)):
            CT.obstacle_force_adjoint_lane(ob, RG.lane_arm(g, lane, batch), g, lane, q.x, q.y, fbar.x, fbar.y,
                                           qbar.x, qbar.y)

    @wp.func
    def grasp_penalty(ob: CT.Obstacle, g: int, batch: int, q: LaneRows) -> RL:
        out = RL()
        for lane in range(wp.static(K)):
            out[lane] = CT.grasp_penalty_lane(ob, RG.lane_arm(g, lane, batch), g, lane, q.x, q.y)
        return out

    @wp.func
    def grasp_gradient(ob: CT.Obstacle, g: int, batch: int, q: LaneRows, scale: R, qbar: LaneRows):
        for lane in range(wp.static(K)):
            CT.add_grasp_penalty_gradient_lane(ob, RG.lane_arm(g, lane, batch), g, lane, q.x, q.y, scale, qbar.x,
                                               qbar.y)

    @wp.func
    def write_real(g: int, batch: int, value: RL, out: wp.array(dtype=R)):
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                out[arm] = value[lane]

    @wp.func
    def contact_damping(ob: CT.Obstacle, g: int, batch: int, q: LaneRows, v: LaneRows, out: LaneRows):
        for lane in range(wp.static(K)):
            CT.add_contact_damping_lane(ob, RG.lane_arm(g, lane, batch), g, lane, q.x, q.y, v.x, v.y, out.x, out.y)

    @wp.func
    def contact_damping_adjoint(ob: CT.Obstacle, g: int, batch: int, q: LaneRows, v: LaneRows, bar: LaneRows,
                                qbar: LaneRows):
        for lane in range(wp.static(K)):
            CT.contact_damping_adjoint_lane(ob, RG.lane_arm(g, lane, batch), g, lane, q.x, q.y, v.x, v.y, bar.x,
                                            bar.y, qbar.x, qbar.y)

    @wp.func
    def friction(joint: GJRows, g: int, v: LaneRows, i: int, n: int, link_length: R, out: LaneRows):
        RG.eval_friction_forces(joint, g, v.x, v.y, n, link_length, out.x, out.y)

    @wp.func
    def forces(joint: GJRows, g: int, i: int, batch: int, q: LaneRows, n: int, link_length: R,
               u: P.Controls, lo: int, hi: int, w: R, target_scratch: Rows, out: LaneRows):
        RG.eval_control_targets_at(joint, g, batch, u, lo, hi, w, n, target_scratch)
        RG.eval_conservative_forces(joint, g, q.x, q.y, target_scratch, n, link_length, out.x, out.y)

    @wp.func
    def kick_with_friction(joint: GJRows, g: int, i: int, force: LaneRows, fric: LaneRows, n: int,
                           link_length: R, half: R, v: LaneRows):
        """v_j += h/2 w_j (F_j + F_fric_j(v)), the stencil on the fly (rollout_groups.kick_with_friction)."""
        RG.kick_with_friction(joint, g, force.x, force.y, n, link_length, half, v.x, v.y)

    @wp.func
    def target_xy(targets: wp.array(dtype=V), g: int, batch: int):
        tx = RL()
        ty = RL()
        for lane in range(wp.static(K)):
            t = targets[RG.lane_arm(g, lane, batch) % targets.shape[0]]
            tx[lane] = t[0]
            ty[lane] = t[1]
        return tx, ty

    @wp.func
    def load_controls(joint: GJRows, pa: int, u: P.Controls, g: int, batch: int, lo: int, hi: int, n: int,
                      ulo: Rows, uhi: Rows) -> int:
        """The group's u[lo, k] and u[hi, k], lane by lane (a single sample: u[0, k] in both); 1 when
        every lane's are physics.control_target_du_is_smooth."""
        a = lo
        b = hi
        if u.shape[1] == 1:
            a = 0
            b = 0
        smooth = int(1)
        for k in range(n):
            rlo = RL()
            rhi = RL()
            jp = joint[pa, k]
            for lane in range(wp.static(K)):
                ua = RG.lane_arm(g, lane, batch) % u.shape[0]
                rlo[lane] = u[ua, a, k]
                rhi[lane] = u[ua, b, k]
                smooth = smooth * P.control_target_du_is_smooth(rlo[lane], jp.alpha[lane], jp.u_bound[lane])
                smooth = smooth * P.control_target_du_is_smooth(rhi[lane], jp.alpha[lane], jp.u_bound[lane])
            ulo[g, k] = rlo
            uhi[g, k] = rhi
        return smooth

    @wp.func
    def control_du(jp: RG.JointLanes, uk: RL):
        du = RL()
        for lane in range(wp.static(K)):
            du[lane] = P.control_target_du(uk[lane], jp.alpha[lane], jp.u_bound[lane])
        return du

    @wp.func
    def add_control_grad(u_grad: P.Controls, g: int, batch: int, lo: int, hi: int, k: int, glo: RL, ghi: RL):
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                ua = arm % u_grad.shape[0]
                u_grad[ua, lo, k] = u_grad[ua, lo, k] + glo[lane]
                u_grad[ua, hi, k] = u_grad[ua, hi, k] + ghi[lane]

    @wp.func
    def start(g: int, batch: int, status: wp.array(dtype=int)):
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                status[arm] = 0

    @wp.func
    def record_divergence(err: RL, divergence: R, g: int, batch: int, s: int, status: wp.array(dtype=int),
                          error_out: wp.array(dtype=R)) -> int:
        """Flag the lanes whose residual first exceeds the bound (they run on, unread); 1 when none is left."""
        alive = int(0)
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                if status[arm] == 0:
                    if not (err[lane] <= divergence):
                        status[arm] = s
                        error_out[arm] = err[lane]
                    else:
                        alive += 1
        if alive == 0:
            return 1
        return 0

    @wp.func
    def write_outputs(g: int, batch: int, total: RL, kinetic: RL, worst: RL, status: wp.array(dtype=int),
                      jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R), error_out: wp.array(dtype=R)):
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                if status[arm] == 0:
                    jq_out[arm] = total[lane]
                    kinetic_out[arm] = kinetic[lane]
                    error_out[arm] = worst[lane]
                else:
                    jq_out[arm] = R(0.0)
                    kinetic_out[arm] = R(0.0)

    @wp.func
    def write_segment(g: int, batch: int, total: RL, kinetic: RL, jq_out: wp.array(dtype=R),
                      kinetic_out: wp.array(dtype=R)):
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                jq_out[arm] = total[lane]
                kinetic_out[arm] = kinetic[lane]

    @wp.func
    def load_row(src: LaneSteps, s: int, g: int, n: int, dst: LaneRows):
        for k in range(n + 1):
            dst.x[g, k] = src.x[g, s, k]
            dst.y[g, k] = src.y[g, s, k]

    @wp.func
    def store_row(dst: LaneSteps, s: int, g: int, n: int, src: LaneRows):
        for k in range(n + 1):
            dst.x[g, s, k] = src.x[g, k]
            dst.y[g, s, k] = src.y[g, k]

    @wp.func
    def step_rows(src: LaneSteps, s: int):
        """Step s of step-major rows (steps, G, N+1) as a group's rows (G, N+1) (views)."""
        r = LaneRows()
        r.x = src.x[s]
        r.y = src.y[s]
        return r

    def vec_rows(count, n1, device):
        r = LaneRows()
        r.x = wp.zeros((count, n1), dtype=RL, device=device)
        r.y = wp.zeros((count, n1), dtype=RL, device=device)
        return r

    def vec_steps(count, steps, n1, device, first=None, step_major=False):
        """(G, steps, N+1) x and y, or (steps, G, N+1) (step_major: step_rows views); ``first`` (B, N+1, 2)
        per arm into step 0."""
        r = LaneSteps()
        for c in range(2):
            a = np.zeros((steps, count, n1, K) if step_major else (count, steps, n1, K), dtype=P.types.np_dtype)
            if first is not None:
                a[(0,) if step_major else (slice(None), 0)] = _to_lanes(np.asarray(first)[..., c], K)
            setattr(r, "xy"[c], wp.array(a, dtype=RL, device=device))
        return r

    def rows_numpy(rows):
        """(G, N+1) lane rows -> (G*K, N+1, 2) per arm (padding included)."""
        x, y = rows.x.numpy(), rows.y.numpy()
        G, n1 = x.shape[:2]
        return np.stack([np.moveaxis(x, -1, 1).reshape(G * K, n1), np.moveaxis(y, -1, 1).reshape(G * K, n1)], -1)

    return _pytypes.SimpleNamespace(
        lanes=K, Joint=GJRows, Rows=LaneRows, Reals=Rows, Steps=LaneSteps, RealSteps=wp.array3d(dtype=RL),
        joint_row=joint_row, friction=friction, forces=forces, kick_with_friction=kick_with_friction,
        obstacle_forces=obstacle_forces, obstacle_adjoint=obstacle_adjoint, contact_damping=contact_damping,
        contact_damping_adjoint=contact_damping_adjoint, grasp_penalty=grasp_penalty, grasp_gradient=grasp_gradient,
        write_real=write_real, target_xy=target_xy, load_controls=load_controls, control_du=control_du,
        add_control_grad=add_control_grad,
        start=start, record_divergence=record_divergence, write_outputs=write_outputs, write_segment=write_segment,
        load_row=load_row, store_row=store_row, step_rows=step_rows,
        threads=lambda batch: -(-batch // K), joint=lambda model, batch: group_joint_array(model, batch, K),
        vec_rows=vec_rows, vec_steps=vec_steps,
        real_rows=lambda count, n1, device: wp.zeros((count, n1), dtype=RL, device=device),
        real_steps=lambda count, steps, n1, device, step_major=False: wp.zeros(
            (steps, count, n1) if step_major else (count, steps, n1), dtype=RL, device=device),
        rows_numpy=rows_numpy,
    )


@precision_factory
def adjoint_kernels(precision, lanes: int) -> _pytypes.SimpleNamespace:
    """The replay and the segment adjoint, one arm per thread (lanes = 0) or K = lanes arms per thread."""
    P = physics(precision)
    R = P.real
    C = chain_solves(precision)
    L = one_arm_layout(precision) if lanes == 0 else lane_layout(precision, lanes)
    CT = contact(precision)
    get_xy, set_xy, link_xy, times, dot_xy, zero_like = C.get_xy, C.set_xy, C.link_xy, P.times, P.dot_xy, P.zero_like

    @wp.func
    def damped(ob: CT.Obstacle) -> bool:
        """Contact damping on (an object with obstacle_friction > 0)."""
        return ob.active != 0 and ob.damping > R(0.0)

    @wp.func
    def zero_row(x: Any, i: int, n: int, zero: Any):
        for k in range(n + 1):
            set_xy(x, i, k, zero, zero)

    @wp.func
    def copy_row(src: Any, i: int, n: int, dst: Any):
        for k in range(n + 1):
            x, y = get_xy(src, i, k)
            set_xy(dst, i, k, x, y)

    @wp.func
    def tip_distance2(q: Any, i: int, n: int, tx: Any, ty: Any):
        """|q_N - q*|^2."""
        x, y = get_xy(q, i, n)
        return dot_xy(x - tx, y - ty, x - tx, y - ty)

    @wp.func
    def conservative_force_adjoint(joint: Any, pa: int, i: int, batch: int, q: Any, target: Any, n: int,
                                   link_length: R, ulo: Any, uhi: Any, w: R, smooth: int, fbar: Any, dbar: Any,
                                   qbar: Any, glo: Any, ghi: Any):
        """qbar += (dF/dq)^T fbar, (glo, ghi) += the shares of u[lo], u[hi] in (dF/du)^T fbar for the
        terms' forces F = -dV/dq (fbar_0 ignored: F_0 = 0; flush_control_grad adds the shares to
        u_grad); ``target``: the control targets the forces used (stored: no second sine); ulo, uhi: the
        interval's samples u[lo], u[hi] and ``smooth`` their flag (next_control_interval). Also the
        implicit adjoint's (control/kernels/implicit_adjoint.py: q the midpoint y, no object).

        F = -Delta^T g (g_k = dV/dd_k), so with gbar = -Delta fbar per joint (abar, bbar):
        dbar = H_d gbar (physics.joint_hessian_product_xy), qbar += Delta^T dbar, and the target's
        share d(grad V_k . gbar)/dtarget_k times dtarget_k/du_k.
        """
        zero = zero_like(joint[pa, 0].inv_mass)
        zero_row(dbar, i, n, zero)
        ax = zero  # d_0 = (0, -l), the clamp ghost
        ay = P.splat(zero, -link_length)
        abx = zero
        aby = zero
        for k in range(n):
            bx, by = link_xy(q, i, k + 1)
            # gbar_{k+1} = Fbar_k - Fbar_{k+1}, gbar = -Delta Fbar (F = -Delta^T g)
            f1x, f1y = get_xy(fbar, i, k + 1)
            bbx = -f1x
            bby = -f1y
            if k >= 1:
                f0x, f0y = get_xy(fbar, i, k)
                bbx = f0x - f1x
                bby = f0y - f1y
            jp = joint[pa, k]
            dax, day, dbx, dby, dtarget = P.joint_hessian_product_xy(ax, ay, bx, by, abx, aby, bbx, bby, jp,
                                                                     target[i, k], link_length)
            if k >= 1:
                x, y = get_xy(dbar, i, k)
                set_xy(dbar, i, k, x + dax, y + day)
            x, y = get_xy(dbar, i, k + 1)
            set_xy(dbar, i, k + 1, x + dbx, y + dby)
            # dtarget_k/du_k from the stored target where the interval's samples allow it (smooth), else at
            # u_k(t) = (1-w) u[lo] + w u[hi] (physics.control_at) from the interval's rows
            if smooth != 0:
                ub = times(dtarget, P.control_target_du_smooth(target[i, k], jp.alpha))
            else:
                ub = times(dtarget, L.control_du(jp, (R(1.0) - w) * ulo[i, k] + w * uhi[i, k]))
            glo[i, k] = glo[i, k] + (R(1.0) - w) * ub
            ghi[i, k] = ghi[i, k] + w * ub
            ax = bx
            ay = by
            abx = bbx
            aby = bby
        for j in range(1, n + 1):
            nx = zero
            ny = zero
            if j < n:
                nx, ny = get_xy(dbar, i, j + 1)
            x, y = get_xy(qbar, i, j)
            dx, dy = get_xy(dbar, i, j)
            set_xy(qbar, i, j, x + dx - nx, y + dy - ny)

    @wp.func
    def force_adjoint(joint: Any, pa: int, i: int, batch: int, q: Any, target: Any, n: int, link_length: R,
                      ulo: Any, uhi: Any, w: R, smooth: int, fbar: Any, dbar: Any, qbar: Any, glo: Any, ghi: Any,
                      ob: CT.Obstacle):
        """conservative_force_adjoint, and an object's Hessian-vector product (physics/contact.py:
        F_obs = -grad V_obs, qbar -= H_obs fbar)."""
        conservative_force_adjoint(joint, pa, i, batch, q, target, n, link_length, ulo, uhi, w, smooth, fbar, dbar,
                                   qbar, glo, ghi)
        if ob.active != 0:
            L.obstacle_adjoint(ob, i, batch, q, fbar, qbar)

    @wp.func
    def flush_control_grad(u_grad: P.Controls, i: int, batch: int, lo: int, hi: int, n: int, glo: Any, ghi: Any,
                           zero: Any):
        """u_grad[lo] += glo, u_grad[hi] += ghi, then glo = ghi = 0 (nothing while lo < 0).

        A reverse sweep sums the steps between the same two control samples (hundreds of internal
        steps) in these per-thread rows and adds them to u_grad once, instead of a scattered
        read-modify-write of u_grad per step, joint and lane (the lanes adjoint: within the noise
        of the shared machine, 1.81-1.88 s against 1.85-1.86 s after a line search at B = 64,
        N = 50, T = 0.2, float64; control/kernels/implicit_adjoint.py calls this one)."""
        if lo >= 0:
            for k in range(n):
                L.add_control_grad(u_grad, i, batch, lo, hi, k, glo[i, k], ghi[i, k])
                glo[i, k] = zero
                ghi[i, k] = zero

    @wp.func
    def next_control_interval(joint: Any, pa: int, u_grad: P.Controls, u: P.Controls, i: int, batch: int, lo: int,
                              hi: int, new_lo: int, new_hi: int, n: int, glo: Any, ghi: Any, ulo: Any, uhi: Any,
                              zero: Any) -> int:
        """flush_control_grad of the interval (lo, hi), then u[new_lo], u[new_hi] into the rows (ulo, uhi)
        that the force adjoints interpolate u(t) from; returns the force adjoints' ``smooth`` (1: every
        joint's dtarget/du from its stored target, physics.control_target_du_smooth).

        Once per control interval instead of a gather (an arm's sample, a modulo) and a libm cos per
        step, joint and lane: with the smooth path, the lanes gradient after a line search 1.59 ->
        1.38 s at B = 64, N = 50, T = 0.2, float64 (CPU s, min of 8)."""
        flush_control_grad(u_grad, i, batch, lo, hi, n, glo, ghi, zero)
        return L.load_controls(joint, pa, u, i, batch, new_lo, new_hi, n, ulo, uhi)

    @wp.func
    def kick_adjoint(joint: Any, pa: int, i: int, xbar: Any, n: int, link_length: R, step: R,
                     tmp: Any, fric: Any, vbar_out: Any, fbar: Any, ob: CT.Obstacle, batch: int, q: Any, v: Any,
                     qbar: Any):
        """x = v + h/2 W (F + L v + F_cd(q, v)): vbar_out = xbar + (L + D) (h/2 W xbar) (set),
        fbar += h/2 W xbar, and with contact damping (D = dF_cd/dv, symmetric) qbar += d(tmp . F_cd)/dq
        at the kick's (q, v)."""
        half = R(0.5) * step
        zero = zero_like(joint[pa, 0].inv_mass)
        set_xy(tmp, i, 0, zero, zero)
        for j in range(1, n + 1):
            hw = half * joint[pa, j].inv_mass
            x, y = get_xy(xbar, i, j)
            set_xy(tmp, i, j, times(hw, x), times(hw, y))
        L.friction(joint, pa, tmp, i, n, link_length, fric)
        if damped(ob):
            L.contact_damping(ob, i, batch, q, tmp, fric)
            L.contact_damping_adjoint(ob, i, batch, q, v, tmp, qbar)
        for j in range(1, n + 1):
            x, y = get_xy(xbar, i, j)
            fx, fy = get_xy(fric, i, j)
            set_xy(vbar_out, i, j, x + fx, y + fy)
            bx, by = get_xy(fbar, i, j)
            tx, ty = get_xy(tmp, i, j)
            set_xy(fbar, i, j, bx + tx, by + ty)
        set_xy(vbar_out, i, 0, zero, zero)

    @wp.func
    def replay_step(joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                    lo: int, hi: int, w: R, step: R, iterations: int, tol: R, qa: Any, qb: Any, va: Any,
                    v: Any, vh: Any, qp: Any, force: Any, fric: Any, tgt: Any, lam: Any, mu: Any, cp: Any, dp: Any,
                    ob: CT.Obstacle):
        """One step of the taped replay: (qa, va, force = F(qa)) -> (qb, v, force = F(qb, u(lo, hi, w))),
        with the control targets of the new forces in tgt and the step's multipliers in lam, mu (v may
        alias va: va is read before v is written)."""
        half = R(0.5) * step
        zero = zero_like(joint[pa, 0].inv_mass)
        L.friction(joint, pa, va, i, n, link_length, fric)
        if damped(ob):
            L.contact_damping(ob, i, batch, qa, va, fric)
        set_xy(vh, i, 0, zero, zero)
        x0, y0 = get_xy(qa, i, 0)
        set_xy(qp, i, 0, x0, y0)
        for j in range(1, n + 1):
            hw = half * joint[pa, j].inv_mass
            vx, vy = get_xy(va, i, j)
            fx, fy = get_xy(force, i, j)
            rx, ry = get_xy(fric, i, j)
            hx = vx + times(hw, fx + rx)
            hy = vy + times(hw, fy + ry)
            set_xy(vh, i, j, hx, hy)
            px, py = get_xy(qa, i, j)
            set_xy(qp, i, j, px + step * hx, py + step * hy)
        C.project_positions(joint, pa, i, n, link_length, step, iterations, tol, qa, qp, vh, cp, dp, qb, v, lam)
        L.forces(joint, pa, i, batch, qb, n, link_length, u, lo, hi, w, tgt, force)
        if ob.active != 0:
            L.obstacle_forces(ob, i, batch, qb, force)
        if damped(ob):
            # v_j += h/2 w_j (F_j + F_fric_j(v) + F_cd_j(q, v)), as rollout.advance_arms' second kick
            L.friction(joint, pa, v, i, n, link_length, fric)
            L.contact_damping(ob, i, batch, qb, v, fric)
            for j in range(1, n + 1):
                hw = half * joint[pa, j].inv_mass
                vx, vy = get_xy(v, i, j)
                fx, fy = get_xy(force, i, j)
                rx, ry = get_xy(fric, i, j)
                set_xy(v, i, j, vx + times(hw, fx + rx), vy + times(hw, fy + ry))
        else:
            L.kick_with_friction(joint, pa, i, force, fric, n, link_length, half, v)
        C.project_velocities(joint, pa, i, n, qb, v, cp, dp, R(1.0), v, mu)

    @wp.kernel(enable_backward=False, module="unique")
    def replay_forward(
        # model (layout's joint table), batch
        joint: L.Joint, link_length: R, nodes: int, batch: int,
        # control and its interpolation weights per global internal step
        u: P.Controls, step_lo: wp.array(dtype=int), step_hi: wp.array(dtype=int), step_w: wp.array(dtype=R),
        # steps (the whole horizon), substeps per frame, step size, Newton iterations (at most) and tolerance,
        # divergence bound
        steps: int, substeps: int, step: R, iterations: int, tol: R, divergence: R,
        # trapezoid weights of the frames, targets
        frame_weights: wp.array(dtype=R), targets: wp.array(dtype=P.vec2),
        # checkpoints: slot 0 holds the initial state; every checkpoint_steps steps (0: none) the
        # state goes into the next of the n_checkpoints slots
        checkpoint_steps: int, n_checkpoints: int, CPq: L.Steps, CPv: L.Steps,
        # scratch rows
        qa: L.Rows, qb: L.Rows, v: L.Rows, vh: L.Rows, qp: L.Rows, force: L.Rows, fric: L.Rows,
        tgt: L.Reals, lam: L.Reals, mu: L.Reals, cp: L.Reals, dp: L.Reals,
        # out: sum_f c_f |q_N(t_f) - q*|^2, J_v(T), status (failing step + 1, 0 = fine), worst
        # relative link-length residual after a projection
        jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R), status_out: wp.array(dtype=int),
        error_out: wp.array(dtype=R),
        # the object as an obstacle (active = 0: none)
        obstacle: CT.Obstacle,
        # the grasp functional's state term (active = 0: none) and its sum_f c_f G(q(t_f)) out
        grasp: CT.Obstacle, jg_out: wp.array(dtype=R),
    ):
        """J's state parts of the replay the segment adjoint differentiates (the line searches'
        objective), and the checkpoints of a gradient."""
        i = wp.tid()
        pa = L.joint_row(joint, i)
        n = nodes
        L.start(i, batch, status_out)
        zero = zero_like(joint[pa, 0].inv_mass)
        l2 = link_length * link_length
        tx, ty = L.target_xy(targets, i, batch)
        copy_row(L.step_rows(CPq, 0), i, n, qa)
        copy_row(L.step_rows(CPv, 0), i, n, v)
        total = frame_weights[0] * tip_distance2(qa, i, n, tx, ty)
        gtotal = zero
        if grasp.active != 0:
            gtotal = frame_weights[0] * L.grasp_penalty(grasp, i, batch, qa)
        worst = zero
        L.forces(joint, pa, i, batch, qa, n, link_length, u, step_lo[0], step_hi[0], step_w[0], tgt, force)
        if obstacle.active != 0:
            L.obstacle_forces(obstacle, i, batch, qa, force)
        for it in range(steps):
            s = it + 1
            replay_step(joint, pa, i, batch, n, link_length, u, step_lo[s], step_hi[s], step_w[s], step, iterations,
                        tol, qa, qb, v, v, vh, qp, force, fric, tgt, lam, mu, cp, dp, obstacle)
            err = zero
            for k in range(1, n + 1):
                dx, dy = link_xy(qb, i, k)
                err = wp.max(err, wp.abs(dot_xy(dx, dy, dx, dy) - P.splat(zero, l2)))
                x, y = get_xy(qb, i, k)
                set_xy(qa, i, k, x, y)
            err = P.divide_by(err, l2)
            if L.record_divergence(err, divergence, i, batch, s, status_out, error_out) != 0:
                L.write_outputs(i, batch, total, zero, worst, status_out, jq_out, kinetic_out, error_out)
                L.write_real(i, batch, gtotal, jg_out)
                return
            worst = wp.max(worst, err)
            if checkpoint_steps > 0:
                if s % checkpoint_steps == 0 and s // checkpoint_steps < n_checkpoints:
                    copy_row(qb, i, n, L.step_rows(CPq, s // checkpoint_steps))
                    copy_row(v, i, n, L.step_rows(CPv, s // checkpoint_steps))
            if s % substeps == 0:
                total += frame_weights[s // substeps] * tip_distance2(qb, i, n, tx, ty)
                if grasp.active != 0:
                    gtotal += frame_weights[s // substeps] * L.grasp_penalty(grasp, i, batch, qb)
        kinetic = zero
        for k in range(1, n + 1):
            vx, vy = get_xy(v, i, k)
            kinetic += P.kinetic_energy_xy(vx, vy, joint[pa, k])
        L.write_outputs(i, batch, total, kinetic, worst, status_out, jq_out, kinetic_out, error_out)
        L.write_real(i, batch, gtotal, jg_out)

    @wp.kernel(enable_backward=False, module="unique")
    def segment_adjoint(
        # model (layout's joint table), batch
        joint: L.Joint, link_length: R, nodes: int, batch: int,
        # control and its interpolation weights per global internal step
        u: P.Controls, step_lo: wp.array(dtype=int), step_hi: wp.array(dtype=int), step_w: wp.array(dtype=R),
        # segment: its checkpoint slot, first global step, steps, substeps per frame, step size, Newton
        # iterations (at most) and tolerance
        seg: int, n0: int, steps: int, substeps: int, step: R, iterations: int, tol: R,
        # loss: frame weights of the segment (row 0 = its first frame), a_q, a_v (0 unless last)
        frame_weights: wp.array(dtype=R), distance_weight: R, kinetic_weight: R, targets: wp.array(dtype=P.vec2),
        # checkpoints
        CPq: L.Steps, CPv: L.Steps,
        # per-step storage (threads, steps + 1, N+1): states, control targets of their forces, multipliers
        Qs: L.Steps, Vs: L.Steps, TGs: L.RealSteps, LAMs: L.RealSteps, MUs: L.RealSteps,
        # scratch rows
        qa: L.Rows, qb: L.Rows, v: L.Rows, vh: L.Rows, qp: L.Rows, force: L.Rows, fric: L.Rows,
        tmp: L.Rows, zbar: L.Rows, qbar: L.Rows, qabar: L.Rows, fbar: L.Rows, xbar: L.Rows, ybar: L.Rows,
        tgt: L.Reals, lam: L.Reals, mu: L.Reals, cp: L.Reals, dp: L.Reals,
        # the current control interval's shares of u_grad (zero between launches: flush_control_grad) and
        # its two control samples (next_control_interval)
        glo: L.Reals, ghi: L.Reals, ulo: L.Reals, uhi: L.Reals,
        # adjoint of the last state in, of the first state out
        adj_q: L.Rows, adj_v: L.Rows,
        # out
        u_grad: P.Controls, jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R),
        # the object as an obstacle (active = 0: none)
        obstacle: CT.Obstacle,
        # the grasp functional's state term (active = 0: none), its weight a_g and the segment's sum_f c_f G out
        grasp: CT.Obstacle, grasp_weight: R, jg_out: wp.array(dtype=R),
    ):
        i = wp.tid()
        pa = L.joint_row(joint, i)
        n = nodes
        zero = zero_like(joint[pa, 0].inv_mass)
        tx, ty = L.target_xy(targets, i, batch)
        # ---------------- forward recompute, every step's states, targets and multipliers written in
        # place into the per-step rows (views: no copies)
        q_first = L.step_rows(Qs, 0)
        copy_row(L.step_rows(CPq, seg), i, n, q_first)
        copy_row(L.step_rows(CPv, seg), i, n, L.step_rows(Vs, 0))
        loss = frame_weights[0] * tip_distance2(q_first, i, n, tx, ty)
        gloss = zero
        if grasp.active != 0:
            gloss = frame_weights[0] * L.grasp_penalty(grasp, i, batch, q_first)
        L.forces(joint, pa, i, batch, q_first, n, link_length, u, step_lo[n0], step_hi[n0], step_w[n0], TGs[0],
                 force)
        if obstacle.active != 0:
            L.obstacle_forces(obstacle, i, batch, q_first, force)
        for it in range(steps):
            s = n0 + it + 1
            q1 = L.step_rows(Qs, it + 1)
            replay_step(joint, pa, i, batch, n, link_length, u, step_lo[s], step_hi[s], step_w[s], step, iterations,
                        tol, L.step_rows(Qs, it), q1, L.step_rows(Vs, it), L.step_rows(Vs, it + 1), vh, qp, force,
                        fric, TGs[it + 1], LAMs[it], MUs[it], cp, dp, obstacle)
            if (it + 1) % substeps == 0:
                loss += frame_weights[(it + 1) // substeps] * tip_distance2(q1, i, n, tx, ty)
                if grasp.active != 0:
                    gloss += frame_weights[(it + 1) // substeps] * L.grasp_penalty(grasp, i, batch, q1)
        v_last = L.step_rows(Vs, steps)
        kinetic = zero
        for k in range(1, n + 1):
            vx, vy = get_xy(v_last, i, k)
            kinetic += P.kinetic_energy_xy(vx, vy, joint[pa, k])
        L.write_segment(i, batch, loss, kinetic, jq_out, kinetic_out)
        L.write_real(i, batch, gloss, jg_out)
        # ---------------- reverse sweep
        for k in range(n + 1):
            x, y = get_xy(adj_q, i, k)
            set_xy(qbar, i, k, x, y)
            # vbar of state S
            ax, ay = get_xy(adj_v, i, k)
            vx, vy = get_xy(v_last, i, k)
            kx, ky = P.kinetic_energy_dv_xy(vx, vy, joint[pa, k], kinetic_weight)
            set_xy(xbar, i, k, ax + kx, ay + ky)
        zero_row(fbar, i, n, zero)
        cur_lo = int(-1)  # the control samples whose shares glo, ghi hold
        cur_hi = int(-1)
        smooth = int(0)
        for ii in range(steps):
            it = steps - 1 - ii
            # the step's stored rows (views)
            q0 = L.step_rows(Qs, it)
            q1 = L.step_rows(Qs, it + 1)
            v1 = L.step_rows(Vs, it + 1)
            if (it + 1) % substeps == 0:
                c = R(2.0) * distance_weight * frame_weights[(it + 1) // substeps]
                x, y = get_xy(q1, i, n)
                bx, by = get_xy(qbar, i, n)
                set_xy(qbar, i, n, bx + c * (x - tx), by + c * (y - ty))
                if grasp.active != 0:
                    L.grasp_gradient(grasp, i, batch, q1, grasp_weight * frame_weights[(it + 1) // substeps], qbar)
            # velocity projection: xbar = vbar' -> ybar (vh2bar), qbar += ...
            zero_row(ybar, i, n, zero)
            C.project_velocities_adjoint(joint, pa, i, n, q1, v1, MUs[it], xbar, cp, dp, zbar, qbar, ybar)
            # second half kick: xbar = vpbar, fbar += h/2 W vh2bar; its velocities vp = (q_{i+1} - q_i)/h
            # (the position projection moves q and v together) for the contact damping's q-derivative
            if damped(obstacle):
                inv_h = R(1.0) / step
                for j in range(n + 1):
                    x1, y1 = get_xy(q1, i, j)
                    x0, y0 = get_xy(q0, i, j)
                    set_xy(vh, i, j, inv_h * (x1 - x0), inv_h * (y1 - y0))
            kick_adjoint(joint, pa, i, ybar, n, link_length, step, tmp, fric, xbar, fbar, obstacle, batch, q1, vh,
                         qbar)
            # forces at q_{i+1}
            s = n0 + it + 1
            if step_lo[s] != cur_lo or step_hi[s] != cur_hi:
                smooth = next_control_interval(joint, pa, u_grad, u, i, batch, cur_lo, cur_hi, step_lo[s], step_hi[s],
                                               n, glo, ghi, ulo, uhi, zero)
                cur_lo = step_lo[s]
                cur_hi = step_hi[s]
            force_adjoint(joint, pa, i, batch, q1, TGs[it + 1], n, link_length, ulo, uhi, step_w[s], smooth, fbar, zbar,
                          qbar, glo, ghi, obstacle)
            # position projection: adj of q_i (qabar), qp (tmp), vh (ybar)
            zero_row(qabar, i, n, zero)
            zero_row(tmp, i, n, zero)
            zero_row(ybar, i, n, zero)
            C.project_positions_adjoint(joint, pa, i, n, step, q0, q1, LAMs[it], qbar, xbar, cp, dp, zbar, qabar, tmp,
                                        ybar)
            # drift qp = q + h vh
            for j in range(1, n + 1):
                ax, ay = get_xy(qabar, i, j)
                px, py = get_xy(tmp, i, j)
                set_xy(qabar, i, j, ax + px, ay + py)
                hx, hy = get_xy(ybar, i, j)
                set_xy(ybar, i, j, hx + step * px, hy + step * py)
            # first half kick: xbar = vbar_i, fbar = h/2 W vhbar (F_i); at (q_i, v_i)
            zero_row(fbar, i, n, zero)
            kick_adjoint(joint, pa, i, ybar, n, link_length, step, tmp, fric, xbar, fbar, obstacle, batch, q0,
                         L.step_rows(Vs, it), qabar)
            copy_row(qabar, i, n, qbar)
        # forces at the segment's first state
        if step_lo[n0] != cur_lo or step_hi[n0] != cur_hi:
            smooth = next_control_interval(joint, pa, u_grad, u, i, batch, cur_lo, cur_hi, step_lo[n0], step_hi[n0], n,
                                           glo, ghi, ulo, uhi, zero)
            cur_lo = step_lo[n0]
            cur_hi = step_hi[n0]
        force_adjoint(joint, pa, i, batch, q_first, TGs[0], n, link_length, ulo, uhi, step_w[n0], smooth, fbar, zbar,
                      qbar, glo, ghi, obstacle)
        flush_control_grad(u_grad, i, batch, cur_lo, cur_hi, n, glo, ghi, zero)
        copy_row(qbar, i, n, adj_q)
        copy_row(xbar, i, n, adj_v)

    return _pytypes.SimpleNamespace(physics=P, layout=L, lanes=lanes, segment_adjoint=segment_adjoint,
                                    replay_forward=replay_forward,
                                    conservative_force_adjoint=conservative_force_adjoint,
                                    flush_control_grad=flush_control_grad, next_control_interval=next_control_interval,
                                    zero_row=zero_row, tip_distance2=tip_distance2)


def fused_adjoint(precision) -> _pytypes.SimpleNamespace:
    """One arm per thread (``adjoint="fused"``)."""
    return adjoint_kernels(precision, 0)


def lane_adjoint(precision, lanes: int) -> _pytypes.SimpleNamespace:
    """K = lanes arms per thread in vector lanes (``adjoint="lanes"``)."""
    return adjoint_kernels(precision, int(lanes))
