"""Fused adjoint of the implicit (midpoint-force RATTLE) rollout: one launch per checkpoint segment,
one arm per thread or K arms per thread in vector lanes (issue 14, its adjoint).

``DynamicObjective(integrator="implicit")`` with ``adjoint="lanes"`` (default) or ``"fused"``; the
tape (control/kernels/implicit_taped.py, ``adjoint="tape"``) is the reference it is checked
against (tests/test_adjoint_implicit.py: round-off in float64, central differences 1e-6).

Forward (``replay_forward``, and the recompute of a segment): the fixed-step map of the taped
rollout, step by step ``implicit_step.implicit_substep`` (Newton on the banded KKT system to the
taped tolerances, no step halving), from a checkpoint of (q, v, vh_n-1/2, Lambda) (the predictor's
velocity, the last step's mean, and the multipliers' warm start, so that a segment replays the horizon's
iterates bit for bit). The segment stores q_i, v_i, the converged Lambda_i, the velocity
multipliers mu_i and the control targets of the midpoint forces; the replay stores the same for
the last segment, so a gradient right after it (a line search's accepted trial) sweeps that
segment back without a recompute (``recompute = 0``).

Reverse sweep, per step (state q, v -> x, v'; y = (q + x)/2, vh = (x - q)/h):

    velocity projection  v' = P(x) v*           chain_solves.project_velocities_adjoint: xbar, v*bar
    velocity             v* = 2 vh - v + W G(q)^T Lambda / h
                         xbar += 2/h v*bar, qbar = -2/h v*bar + (impulse in q), vbar = -v*bar,
                         Lambdabar = (impulse in Lambda)
    solve                Res(x, Lambda; q, v, u) = 0: implicit function theorem. J = dRes/d(x, Lambda)
                         at the converged step (implicit_step.assemble_jacobian, band_factor), solve
                         J^T xi = (xbar, Lambdabar) (the transposed banded LU), eta = -xi, then
                         (qbar, vbar, ubar) += (dRes/d(q, v, u))^T eta:
                           qbar += -eta + (impulse in q) + 1/2 (dF/dy)^T g - 1/h F_f(g),
                           vbar += -h eta,  ubar += (dF/du)^T g,   g = -h^2/2 W eta

where (dF/dy)^T g and its control share are fused_adjoint's conservative_force_adjoint (the
explicit step's force adjoint, from physics.joint_hessian_product_xy and physics.control_target_du:
the terms' own second derivatives, physics/terms.py), the shares summed per control interval by its
flush_control_grad, and F_f is linear and symmetric (the friction pass applied to g). Nothing of the
physics is written here.

Why hand-written (the tape stays the reference): the taped gradient costs 7-25x one vector-lane
forward (N = 50, 200; B = 1, 64; 100 steps; benchmarks/bench_dynamics.md): it replays the one-arm
kernel with ~10 launches and fresh arrays per step; Warp's reverse mode cannot run the Newton
solve or the banded sweeps (loop-carried recursions) inside one kernel. This one: 1.4-2.1x cold,
0.6-1.1x right after the line search's forward (same sizes; docs/dynamics.md has T = 2 too).
"""


import types as _pytypes
from typing import Any

import warp as wp

from warp_softarm.control.kernels.fused_adjoint import adjoint_kernels, lane_layout, one_arm_layout
from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.dynamics.kernels.implicit_step import implicit_kernels, lane_masks
from warp_softarm.dynamics.kernels.rollout_groups import rollout_groups
from warp_softarm.physics.terms import physics, precision_factory


@precision_factory
def implicit_storage(precision, lanes: int) -> _pytypes.SimpleNamespace:
    """Rows and per-step storage of the implicit adjoint: fused_adjoint's one_arm_layout (lanes = 0) or
    lane_layout (K = lanes arms per thread), whose load_row/store_row, vec_steps and real_steps keep
    their default (B or G, steps, N+1) order (not step_major); plus ``real``, the element type of the
    banded KKT rows (real, or K-lane real)."""
    L = one_arm_layout(precision) if lanes == 0 else lane_layout(precision, lanes)
    real = physics(precision).real if lanes == 0 else rollout_groups(precision, lanes).real_lanes
    return _pytypes.SimpleNamespace(**vars(L), real=real)


@precision_factory
def implicit_adjoint_kernels(precision, lanes: int) -> _pytypes.SimpleNamespace:
    """The implicit replay and its segment adjoint, one arm per thread (lanes = 0) or K = lanes per thread."""
    P = physics(precision)
    R = P.real
    C = chain_solves(precision)
    IK = implicit_kernels(precision, lanes)
    IL = IK.layout
    FL = implicit_storage(precision, lanes)
    FA = adjoint_kernels(precision, lanes)  # the explicit adjoint's: the force adjoint, the control sums
    M = lane_masks(precision)
    KL = IL.lanes
    get_xy, set_xy, link_xy, times, dot_xy, zero_like, splat = (C.get_xy, C.set_xy, C.link_xy, P.times, P.dot_xy,
                                                                  P.zero_like, P.splat)
    zero_row, tip_distance2 = FA.zero_row, FA.tip_distance2

    @wp.func
    def load_reals(src: Any, s: int, i: int, n: int, dst: Any):
        for k in range(n + 1):
            dst[i, k] = src[i, s, k]

    @wp.func
    def store_reals(dst: Any, s: int, i: int, n: int, src: Any):
        for k in range(n + 1):
            dst[i, s, k] = src[i, k]

    @wp.func
    def kinetic(joint: Any, pa: int, i: int, n: int, v: Any, zero: Any):
        out = zero
        for k in range(1, n + 1):
            vx, vy = get_xy(v, i, k)
            out += P.kinetic_energy_xy(vx, vy, joint[pa, k])
        return out

    @wp.func
    def target_xy(targets: wp.array(dtype=P.vec2), i: int, batch: int, zero: Any):
        """q* of the thread's arms (per lane)."""
        tx = zero
        ty = zero
        for lane in range(wp.static(KL)):
            t = targets[IL.arm_of(i, lane, batch) % targets.shape[0]]
            tx = M.with_lane(tx, lane, t[0])
            ty = M.with_lane(ty, lane, t[1])
        return tx, ty

    @wp.func
    def write_real(i: int, batch: int, value: Any, out: wp.array(dtype=R)):
        for lane in range(wp.static(KL)):
            if IL.owns(i, lane, batch) != 0:
                out[IL.arm_of(i, lane, batch)] = M.lane_value(value, lane)

    @wp.func
    def record_failures(ok: Any, alive: Any, i: int, batch: int, s: int, status: wp.array(dtype=int)):
        """status = s for the lanes that were alive and whose step failed."""
        for lane in range(wp.static(KL)):
            if M.lane_value(alive, lane) != R(0.0) and M.lane_value(ok, lane) == R(0.0):
                if IL.owns(i, lane, batch) != 0:
                    status[IL.arm_of(i, lane, batch)] = s

    @wp.func
    def start(i: int, batch: int, status: wp.array(dtype=int)):
        for lane in range(wp.static(KL)):
            if IL.owns(i, lane, batch) != 0:
                status[IL.arm_of(i, lane, batch)] = 0

    @wp.func
    def step_forward(joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                     u_times: wp.array(dtype=R), t_mid: R, step: R, alive: Any, constraint_tol: R, newton_tol: R,
                     max_newton: int, chord_rate: R, q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any,
                     y: Any, vh: Any, force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any,
                     sigma: Any):
        """One implicit step of size h (the taped rollout's: no halving); mu is left in rhs[0..N]."""
        zero = zero_like(alive)
        ok, cres, dx, it, nf = IK.implicit_substep(
            joint, pa, i, batch, n, u, u_times, splat(zero, t_mid), splat(zero, step), alive, link_length,
            constraint_tol, newton_tol, max_newton, chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric,
            band, work, rhs, cp, dp, sigma)
        return ok

    @wp.func
    def store_step(j: int, i: int, n: int, q: Any, qd: Any, lam: Any, mu: Any, target: Any, Qs: Any, Vs: Any,
                   LAMs: Any, MUs: Any, TGs: Any):
        """What the reverse sweep reads of step j of a segment: the state after it, its Lambda, mu
        (rhs[0..N] after the velocity projection) and midpoint control targets."""
        FL.store_row(Qs, j + 1, i, n, q)
        FL.store_row(Vs, j + 1, i, n, qd)
        store_reals(LAMs, j, i, n, lam)
        store_reals(MUs, j, i, n, mu)
        store_reals(TGs, j, i, n, target)

    @wp.func
    def impulse_adjoint(joint: Any, pa: int, i: int, n: int, q_old: Any, lam: Any, b: Any, scale: R,
                        with_lam: int, lambar: Any, qbar: Any, zero: Any):
        """Adjoint of scale W G(q)^T Lambda (row j: w_j (Lambda_j r_j - Lambda_j+1 r_j+1), r the links of
        q) against the row b: b . (...) = scale sum_k Lambda_k r_k . c_k, c_k = w_k b_k - w_k-1 b_k-1, so
        Lambdabar_k += scale r_k . c_k (with_lam) and rbar_k = scale Lambda_k c_k into qbar."""
        for k in range(1, n + 1):
            cx, cy = C.weighted_difference(joint, pa, b, i, k, zero)
            rx, ry = link_xy(q_old, i, k)
            lk = lam[i, k]
            if with_lam != 0:
                lambar[i, k] = lambar[i, k] + scale * dot_xy(rx, ry, cx, cy)
            bx = scale * times(lk, cx)
            by = scale * times(lk, cy)
            x, y = get_xy(qbar, i, k)
            set_xy(qbar, i, k, x + bx, y + by)
            if k >= 2:
                x, y = get_xy(qbar, i, k - 1)
                set_xy(qbar, i, k - 1, x - bx, y - by)

    @wp.func
    def control_interval(u_times: wp.array(dtype=R), t: R):
        """(lo, hi, w) of u(t) = (1-w) u[lo] + w u[hi] (physics.control_segment; one sample: 0, 0, 0)."""
        lo, w = P.control_segment(u_times, t)
        hi = lo + 1
        if u_times.shape[0] == 1:
            hi = lo
            w = R(0.0)
        return lo, hi, w

    @wp.kernel(enable_backward=False, module="unique")
    def replay_forward(
        # model (layout's joint table), batch
        joint: IL.Joint, link_length: R, nodes: int, batch: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R),
        # steps (the horizon), substeps per frame, step size, Newton tolerances and limits
        steps: int, substeps: int, step: R, constraint_tol: R, newton_tol: R, max_newton: int, chord_rate: R,
        # trapezoid weights of the frames, targets
        frame_weights: wp.array(dtype=R), targets: wp.array(dtype=P.vec2),
        # checkpoints (slot 0 the initial state): q, v, vh_n-1/2 (v_old), Lambda every checkpoint_steps (0: none)
        checkpoint_steps: int, n_checkpoints: int, CPq: FL.Steps, CPv: FL.Steps, CPo: FL.Steps, CPl: FL.RealSteps,
        # the last segment's per-step storage from global step store_from on (-1: none), as segment_adjoint's
        store_from: int, Qs: FL.Steps, Vs: FL.Steps, LAMs: FL.RealSteps, MUs: FL.RealSteps, TGs: FL.RealSteps,
        # rows of the step
        q: IL.Rows, qd: IL.Rows, lam: IL.Reals, target: IL.Reals, q_old: IL.Rows, v_old: IL.Rows, y: IL.Rows,
        vh: IL.Rows, force: IL.Rows, fric: IL.Rows, band: IL.Band, work: IL.Band, rhs: IL.Reals, cp: IL.Reals,
        dp: IL.Reals, sigma: IL.Reals,
        # out: sum_f c_f |q_N(t_f) - q*|^2, J_v(T), status (failing step + 1, 0 = fine)
        jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R), status_out: wp.array(dtype=int),
    ):
        """J's state parts of the rollout the segment adjoint differentiates, and its checkpoints."""
        i = wp.tid()
        pa = i % joint.shape[0]
        n = nodes
        start(i, batch, status_out)
        zero = zero_like(joint[pa, 0].inv_mass)
        one = splat(zero, R(1.0))
        tx, ty = target_xy(targets, i, batch, zero)
        FL.load_row(CPq, 0, i, n, q)
        FL.load_row(CPv, 0, i, n, qd)
        FL.load_row(CPo, 0, i, n, v_old)
        load_reals(CPl, 0, i, n, lam)
        total = frame_weights[0] * tip_distance2(q, i, n, tx, ty)
        if u.shape[1] == 1:
            IL.control_targets(joint, pa, i, batch, u, u_times, zero, one, n, target)
        alive = one
        if store_from == 0:
            FL.store_row(Qs, 0, i, n, q)
            FL.store_row(Vs, 0, i, n, qd)
        for it in range(steps):
            ok = step_forward(joint, pa, i, batch, n, link_length, u, u_times,
                              R(it) * step + step * R(0.5), step, alive, constraint_tol, newton_tol, max_newton,
                              chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band, work, rhs, cp,
                              dp, sigma)
            record_failures(ok, alive, i, batch, it + 1, status_out)
            alive = times(alive, ok)
            s = it + 1
            if store_from >= 0:
                if s == store_from:
                    FL.store_row(Qs, 0, i, n, q)
                    FL.store_row(Vs, 0, i, n, qd)
                if it >= store_from:
                    store_step(it - store_from, i, n, q, qd, lam, rhs, target, Qs, Vs, LAMs, MUs, TGs)
            if checkpoint_steps > 0:
                if s % checkpoint_steps == 0 and s // checkpoint_steps < n_checkpoints:
                    FL.store_row(CPq, s // checkpoint_steps, i, n, q)
                    FL.store_row(CPv, s // checkpoint_steps, i, n, qd)
                    FL.store_row(CPo, s // checkpoint_steps, i, n, v_old)
                    store_reals(CPl, s // checkpoint_steps, i, n, lam)
            if s % substeps == 0:
                total += frame_weights[s // substeps] * tip_distance2(q, i, n, tx, ty)
        write_real(i, batch, total, jq_out)
        write_real(i, batch, kinetic(joint, pa, i, n, qd, zero), kinetic_out)

    @wp.kernel(enable_backward=False, module="unique")
    def segment_adjoint(
        # model (layout's joint table), batch
        joint: IL.Joint, link_length: R, nodes: int, batch: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R),
        # segment: checkpoint slot, recompute (0: the storage already holds it, from replay_forward), first
        # global step, steps, substeps per frame, step size, Newton settings
        seg: int, recompute: int, n0: int, steps: int, substeps: int, step: R, constraint_tol: R, newton_tol: R, max_newton: int,
        chord_rate: R,
        # loss: frame weights of the segment (row 0 = its first frame), a_q, a_v (0 unless last), targets
        frame_weights: wp.array(dtype=R), distance_weight: R, kinetic_weight: R, targets: wp.array(dtype=P.vec2),
        # checkpoints
        CPq: FL.Steps, CPv: FL.Steps, CPo: FL.Steps, CPl: FL.RealSteps,
        # per-step storage: states (steps + 1), Lambda, mu, control targets (steps)
        Qs: FL.Steps, Vs: FL.Steps, LAMs: FL.RealSteps, MUs: FL.RealSteps, TGs: FL.RealSteps,
        # rows of the step
        q: IL.Rows, qd: IL.Rows, lam: IL.Reals, target: IL.Reals, q_old: IL.Rows, v_old: IL.Rows, y: IL.Rows,
        vh: IL.Rows, force: IL.Rows, fric: IL.Rows, band: IL.Band, work: IL.Band, rhs: IL.Reals, cp: IL.Reals,
        dp: IL.Reals, sigma: IL.Reals,
        # adjoint rows
        qbar: IL.Rows, vbar: IL.Rows, vsbar: IL.Rows, gbar: IL.Rows, ybar: IL.Rows, dbar: IL.Rows,
        lambar: IL.Reals, glo: IL.Reals, ghi: IL.Reals, ulo: IL.Reals, uhi: IL.Reals,
        # adjoint of the last state in, of the first state out
        adj_q: IL.Rows, adj_v: IL.Rows,
        # out
        u_grad: P.Controls, jq_out: wp.array(dtype=R), kinetic_out: wp.array(dtype=R),
        status_out: wp.array(dtype=int),
    ):
        i = wp.tid()
        pa = i % joint.shape[0]
        n = nodes
        rows = 3 * n
        zero = zero_like(joint[pa, 0].inv_mass)
        one = splat(zero, R(1.0))
        tx, ty = target_xy(targets, i, batch, zero)
        t0 = R(n0) * step
        # ---------------- forward recompute
        if recompute != 0:
            FL.load_row(CPq, seg, i, n, q)
            FL.load_row(CPv, seg, i, n, qd)
            FL.load_row(CPo, seg, i, n, v_old)
            load_reals(CPl, seg, i, n, lam)
            FL.store_row(Qs, 0, i, n, q)
            FL.store_row(Vs, 0, i, n, qd)
            loss = frame_weights[0] * tip_distance2(q, i, n, tx, ty)
            if u.shape[1] == 1:
                IL.control_targets(joint, pa, i, batch, u, u_times, zero, one, n, target)
            alive = one
            for it in range(steps):
                ok = step_forward(joint, pa, i, batch, n, link_length, u, u_times,
                                  t0 + R(it) * step + step * R(0.5), step, alive, constraint_tol, newton_tol,
                                  max_newton, chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band,
                                  work, rhs, cp, dp, sigma)
                record_failures(ok, alive, i, batch, n0 + it + 1, status_out)
                alive = times(alive, ok)
                store_step(it, i, n, q, qd, lam, rhs, target, Qs, Vs, LAMs, MUs, TGs)
                if (it + 1) % substeps == 0:
                    loss += frame_weights[(it + 1) // substeps] * tip_distance2(q, i, n, tx, ty)
            write_real(i, batch, loss, jq_out)
            write_real(i, batch, kinetic(joint, pa, i, n, qd, zero), kinetic_out)
        else:
            FL.load_row(Vs, steps, i, n, qd)
        # ---------------- reverse sweep
        for k in range(n + 1):
            x, yy = get_xy(adj_q, i, k)
            set_xy(qbar, i, k, x, yy)
            ax, ay = get_xy(adj_v, i, k)
            vx, vy = get_xy(qd, i, k)
            kx, ky = P.kinetic_energy_dv_xy(vx, vy, joint[pa, k], kinetic_weight)
            set_xy(vbar, i, k, ax + kx, ay + ky)
        inv_h = R(1.0) / step
        half_h2 = R(0.5) * step * step
        cur_lo = int(-1)  # the control samples whose shares glo, ghi hold
        cur_hi = int(-1)
        smooth = int(0)
        for ii in range(steps):
            it = steps - 1 - ii
            FL.load_row(Qs, it, i, n, q_old)
            FL.load_row(Qs, it + 1, i, n, q)
            FL.load_row(Vs, it + 1, i, n, qd)
            load_reals(LAMs, it, i, n, lam)
            load_reals(MUs, it, i, n, sigma)
            load_reals(TGs, it, i, n, target)
            if (it + 1) % substeps == 0:
                c = R(2.0) * distance_weight * frame_weights[(it + 1) // substeps]
                x, yy = get_xy(q, i, n)
                bx, by = get_xy(qbar, i, n)
                set_xy(qbar, i, n, bx + c * (x - tx), by + c * (yy - ty))
            # velocity projection v' = P(x) v*: xbar (qbar) and v*bar
            zero_row(vsbar, i, n, zero)
            C.project_velocities_adjoint(joint, pa, i, n, q, qd, sigma, vbar, cp, dp, dbar, qbar, vsbar)
            # v* = 2 (x - q)/h - v + W G(q)^T Lambda / h
            for j in range(n + 1):
                sx, sy = get_xy(vsbar, i, j)
                bx, by = get_xy(qbar, i, j)
                set_xy(qbar, i, j, bx + (R(2.0) * inv_h) * sx, by + (R(2.0) * inv_h) * sy)
                set_xy(ybar, i, j, -(R(2.0) * inv_h) * sx, -(R(2.0) * inv_h) * sy)
                set_xy(vbar, i, j, -sx, -sy)
                lambar[i, j] = zero
            impulse_adjoint(joint, pa, i, n, q_old, lam, vsbar, inv_h, 1, lambar, ybar, zero)
            # the solve: J^T xi = (xbar, Lambdabar), J at the converged step
            IK.midpoint_state(i, n, splat(zero, step), q_old, q, y, vh)
            IK.assemble_jacobian(joint, pa, i, n, splat(zero, step), link_length, q_old, y, q, target, band)
            IK.band_factor(band, i, rows)
            for j in range(1, n + 1):
                bx, by = get_xy(qbar, i, j)
                rhs[i, 3 * (j - 1)] = bx
                rhs[i, 3 * (j - 1) + 1] = by
                rhs[i, 3 * (j - 1) + 2] = lambar[i, j]
            IK.band_solve_transposed(band, i, rows, rhs)
            # eta = -xi: qbar_n += -eta + ..., vbar_n += -h eta, g = -h^2/2 W eta (in gbar)
            set_xy(gbar, i, 0, zero, zero)
            set_xy(vsbar, i, 0, zero, zero)
            for j in range(1, n + 1):
                ex = -rhs[i, 3 * (j - 1)]
                ey = -rhs[i, 3 * (j - 1) + 1]
                set_xy(vsbar, i, j, ex, ey)  # eta
                bx, by = get_xy(ybar, i, j)
                set_xy(ybar, i, j, bx - ex, by - ey)
                vx, vy = get_xy(vbar, i, j)
                set_xy(vbar, i, j, vx - step * ex, vy - step * ey)
                hw = half_h2 * joint[pa, j].inv_mass
                set_xy(gbar, i, j, -times(hw, ex), -times(hw, ey))
            impulse_adjoint(joint, pa, i, n, q_old, lam, vsbar, R(1.0), 0, lambar, ybar, zero)
            # forces F(y) at t_mid: (dF/dy)^T g into force (free), 1/2 of it to q; the control's share
            lo, hi, w = control_interval(u_times, t0 + R(it) * step + step * R(0.5))
            if lo != cur_lo or hi != cur_hi:
                smooth = FA.next_control_interval(joint, pa, u_grad, u, i, batch, cur_lo, cur_hi, lo, hi, n, glo, ghi,
                                                  ulo, uhi, zero)
                cur_lo = lo
                cur_hi = hi
            zero_row(force, i, n, zero)
            FA.conservative_force_adjoint(joint, pa, i, batch, y, target, n, link_length, ulo, uhi, w, smooth, gbar,
                                          dbar, force, glo, ghi)
            # friction F_f(vh), vh = (x - q)/h: linear and symmetric, its adjoint the same pass on g
            IL.friction_forces(joint, pa, i, gbar, n, link_length, fric)
            for j in range(1, n + 1):
                bx, by = get_xy(ybar, i, j)
                fx, fy = get_xy(force, i, j)
                rx, ry = get_xy(fric, i, j)
                set_xy(qbar, i, j, bx + R(0.5) * fx - inv_h * rx, by + R(0.5) * fy - inv_h * ry)
            set_xy(qbar, i, 0, zero, zero)
            set_xy(vbar, i, 0, zero, zero)
        FA.flush_control_grad(u_grad, i, batch, cur_lo, cur_hi, n, glo, ghi, zero)
        for k in range(n + 1):
            x, yy = get_xy(qbar, i, k)
            set_xy(adj_q, i, k, x, yy)
            x, yy = get_xy(vbar, i, k)
            set_xy(adj_v, i, k, x, yy)

    return _pytypes.SimpleNamespace(physics=P, layout=FL, step_layout=IL, lanes=lanes, replay_forward=replay_forward,
                                    segment_adjoint=segment_adjoint)
