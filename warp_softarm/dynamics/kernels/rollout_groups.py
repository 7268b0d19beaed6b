"""Several arms per thread: the plain rollout of :mod:`.rollout` on groups of K arms in SIMD lanes.

Warp's CPU backend runs a launch on one thread with scalar code, and the single-arm kernel's
Thomas recursions are chains of dependent divisions (latency-bound). Here one thread advances a
*group* of K arms whose per-joint values are the K components of a ``wp.vec`` (float32: K = 8,
float64: K = 4, one AVX register): every recursion runs K independent chains at once and the
compiler emits packed instructions for all passes. Same scheme, same passes as :mod:`.rollout`
(see its docstring), built from the same generic physics terms (:mod:`.physics`) and row solves
(:mod:`.chain_solves`), called on lanes; what differs:

- layout: the state lives in per-group rows ``(G, N+1)`` of K-vectors, x and y separate (the
  kernel gathers the arms' rows at the start of a launch and scatters them back at its end); the
  joint table is the JointParams table in lanes (:func:`lane_joint_params`: the same fields, lane
  i holding arm g*K+i's row), so the coefficients come from model.joint only;
- the Newton loop of the position projection runs while *any* lane exceeds the tolerance; a lane
  that has converged is masked (its update is multiplied by 0), so every arm does exactly the
  iterations the single-arm kernel would do, and an arm's trajectory does not depend on which arms
  share its group (lanes never mix; the last group is padded with copies of the last arm that
  are never written back);
- a lane flagged as diverged is written back at that step and then masked out;
- the second kick evaluates the friction stencil on the fly (friction_pass), one pass fewer.

The vector-lane adjoint (:mod:`warp_softarm.control.kernels.fused_adjoint`, ``adjoint="lanes"``)
replays its steps with these lane passes (friction, forces, the second kick) and the whole-chain
projections of :mod:`.chain_solves` on ``LaneRows``.
"""


import types as _pytypes

import numpy as np
import warp as wp

from warp_softarm.model.precision import as_precision, types_of

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.physics.contact import contact
from warp_softarm.physics.terms import physics, precision_factory
from warp_softarm.dynamics.kernels.rollout import DIVERGENCE_CONSTRAINT

#: lanes per thread: one 256-bit register (8 float32 / 4 float64).
LANES = {"float32": 8, "float64": 4}


def default_lanes(precision, batch: int) -> int:
    """LANES[precision], or the smallest power of two >= batch when that is fewer (B = 1: one lane).

    The lanes never mix, so the lane count changes the speed only, not an arm's trajectory.
    """
    k = 1
    while k < min(batch, LANES[as_precision(precision).value]):
        k *= 2
    return k


@precision_factory
def lane_joint_params(precision, K: int):
    """The JointParams struct with every field a K-vector (lane i: arm g*K + i); cached per (precision, K).

    Built from JointParams' fields, so a field added to the table reaches the lanes unchanged.
    """
    P = physics(precision)
    RL = wp.types.vector(length=K, dtype=P.real)
    name = f"JointParamsLanes{K}_{as_precision(precision).value}"
    cls = type(name, (), {"__annotations__": {f: RL for f in P.JointParams.vars},
                          "__module__": __name__, "__qualname__": name,
                          "__doc__": "JointParams of the K arms of a group, one lane per arm."})
    return wp.struct(cls)


def group_joint_table(joint_np: np.ndarray, batch: int, lanes: int, np_dtype) -> dict:
    """The JointParams rows of each group's arms in lanes: field -> array (G, N+1, K) (host).

    ``joint_np``: the (P, N+1) structured JointParams rows; arm a uses row a % P; lanes past the
    batch copy the last arm.
    """
    P, n1 = joint_np.shape
    G = -(-batch // lanes)
    arms = np.minimum(np.arange(G * lanes), batch - 1) % P
    return {name: np.ascontiguousarray(np.asarray(joint_np[name])[arms].reshape(G, lanes, n1).transpose(0, 2, 1),
                                       dtype=np_dtype)
            for name in joint_np.dtype.names}


@precision_factory
def rollout_groups(precision, K: int) -> _pytypes.SimpleNamespace:
    """The kernels of groups of K arms (cached per (precision, K))."""
    P = physics(precision)
    C = chain_solves(precision)
    CT = contact(precision)
    T = types_of(precision)
    R, V = P.real, P.vec2
    RL = wp.types.vector(length=K, dtype=R)
    Rows = wp.array2d(dtype=RL)
    JointLanes = lane_joint_params(precision, K)
    GJRows = wp.array2d(dtype=JointLanes)
    times, dot_xy = P.times, P.dot_xy
    joint_gradients_xy, control_target, control_segment, control_at = (P.joint_gradients_xy, P.control_target,
                                                                        P.control_segment, P.control_at)
    internal_friction_rate, environmental_friction = P.internal_friction_rate, P.environmental_friction
    back_substitute, constraint_impulse = C.back_substitute, C.constraint_impulse

    @wp.func
    def lane_arm(g: int, lane: int, batch: int) -> int:
        return wp.min(g * K + lane, batch - 1)

    @wp.func
    def lane_residual(dx: RL, dy: RL, l2: R) -> RL:
        """| |d_k|^2 - l^2 | per lane."""
        return wp.abs(dot_xy(dx, dy, dx, dy) - RL(l2))

    @wp.func
    def eval_control_targets_at(gj: GJRows, g: int, batch: int, u: wp.array3d(dtype=R), lo: int, hi: int, w: R,
                                n: int, tgt: Rows):
        """target_k = sin(alpha_k clip(u(s_k, t))) lane by lane, u(t) = (1-w) u[lo] + w u[hi]."""
        for k in range(n):
            jp = gj[g, k]
            row = RL()
            for lane in range(wp.static(K)):
                ua = lane_arm(g, lane, batch) % u.shape[0]
                row[lane] = control_target(control_at(u, ua, lo, hi, w, k), jp.alpha[lane], jp.u_bound[lane])
            tgt[g, k] = row

    @wp.func
    def eval_control_targets(gj: GJRows, g: int, batch: int, u: wp.array3d(dtype=R), u_times: wp.array(dtype=R),
                             t: R, n: int, tgt: Rows):
        """eval_control_targets_at of u tabulated in time at t."""
        lo, w = control_segment(u_times, t)
        eval_control_targets_at(gj, g, batch, u, lo, lo + 1, w, n, tgt)

    @wp.func
    def eval_conservative_forces(gj: GJRows, g: int, qx: Rows, qy: Rows, tgt: Rows, n: int, link_length: R,
                                 fx: Rows, fy: Rows):
        """F_j = g_{j+1} - g_j (streamed as in rollout.eval_conservative_forces), by components."""
        zero = RL()
        ax = RL()
        ay = RL(-link_length)
        cx = RL()
        cy = RL()
        px = RL()
        py = RL()
        qkx = qx[g, 0]
        qky = qy[g, 0]
        for k in range(n):
            q1x = qx[g, k + 1]
            q1y = qy[g, k + 1]
            bx = q1x - qkx
            by = q1y - qky
            gax, gay, gbx, gby = joint_gradients_xy(ax, ay, bx, by, gj[g, k], tgt[g, k], link_length)
            if k >= 1:
                sx = cx + gax
                sy = cy + gay
                if k >= 2:
                    fx[g, k - 1] = px + sx
                    fy[g, k - 1] = py + sy
                px = -sx
                py = -sy
            cx = gbx
            cy = gby
            ax = bx
            ay = by
            qkx = q1x
            qky = q1y
        if n >= 2:
            fx[g, n - 1] = px + cx
            fy[g, n - 1] = py + cy
        fx[g, n] = -cx
        fy[g, n] = -cy
        fx[g, 0] = zero
        fy[g, 0] = zero

    @wp.func
    def add_obstacle_forces(ob: CT.Obstacle, g: int, batch: int, qx: Rows, qy: Rows, fx: Rows, fy: Rows):
        """F_j += F_obs,j (physics/contact.py) lane by lane: the points of an arm's object are its own."""
        for lane in range(wp.static(K)):
            CT.add_obstacle_forces_lane(ob, lane_arm(g, lane, batch), g, lane, qx, qy, fx, fy)

    @wp.func
    def lane_row(x: Rows, y: Rows, g: int, k: int, n: int, difference: int):
        """Row k of (x, y), or its difference with row k-1 (difference != 0: a link of positions); 0 beyond N."""
        if k > n:
            return RL(), RL()
        if difference != 0:
            return x[g, k] - x[g, k - 1], y[g, k] - y[g, k - 1]
        return x[g, k], y[g, k]

    @wp.func
    def friction_pass(gj: GJRows, g: int, vx: Rows, vy: Rows, n: int, link_length: R, apply_kick: int,
                      half_step: R, fx: Rows, fy: Rows, frx: Rows, fry: Rows):
        """F_fric_j = -beta_j w_j v_j - r_{j-1} + 2 r_j - r_{j+1}, r_k = gamma_k/l^3 e_k, streamed over j;
        into (frx, fry), or (apply_kick != 0) applied as v_j += h/2 w_j (F_j + F_fric_j) (v_j old in the stencil)."""
        zero = RL()
        two = R(2.0)
        dpx = RL()
        dpy = RL()
        r2x = RL()
        r2y = RL()
        r1x = RL()
        r1y = RL()
        vmx = RL()  # v_{k-1}
        vmy = RL()
        vkx = vx[g, 0]  # v_k
        vky = vy[g, 0]
        for k in range(n + 2):
            rkx = RL()
            rky = RL()
            vnx, vny = lane_row(vx, vy, g, k + 1, n, 0)
            if k < n:
                dvx = vnx - vkx
                dvy = vny - vky
                if k == 0:
                    dvx = vnx
                    dvy = vny
                jk = gj[g, k]
                rkx = internal_friction_rate(dvx - dpx, jk, link_length)
                rky = internal_friction_rate(dvy - dpy, jk, link_length)
                dpx = dvx
                dpy = dvy
            if k >= 2:
                j = k - 1
                jp = gj[g, j]
                ffx = (environmental_friction(vmx, jp) - r2x) + two * r1x - rkx
                ffy = (environmental_friction(vmy, jp) - r2y) + two * r1y - rky
                if apply_kick != 0:
                    hw = half_step * jp.inv_mass
                    vx[g, j] = vmx + times(hw, fx[g, j] + ffx)
                    vy[g, j] = vmy + times(hw, fy[g, j] + ffy)
                else:
                    frx[g, j] = ffx
                    fry[g, j] = ffy
            vmx = vkx
            vmy = vky
            vkx = vnx
            vky = vny
            r2x = r1x
            r2y = r1y
            r1x = rkx
            r1y = rky
        if apply_kick == 0:
            frx[g, 0] = zero
            fry[g, 0] = zero

    @wp.func
    def eval_friction_forces(gj: GJRows, g: int, vx: Rows, vy: Rows, n: int, link_length: R, frx: Rows, fry: Rows):
        """F_fric(v) into (frx, fry) (friction_pass; as rollout.eval_friction_forces)."""
        friction_pass(gj, g, vx, vy, n, link_length, 0, R(0.0), frx, fry, frx, fry)

    @wp.func
    def kick_with_friction(gj: GJRows, g: int, fx: Rows, fy: Rows, n: int, link_length: R, half_step: R,
                           vx: Rows, vy: Rows):
        """v_j += h/2 w_j (F_j + F_fric_j(v)) with the friction stencil evaluated on the fly (friction_pass)."""
        friction_pass(gj, g, vx, vy, n, link_length, 1, half_step, fx, fy, fx, fy)

    @wp.func
    def kick_and_drift(gj: GJRows, g: int, fx: Rows, fy: Rows, frx: Rows, fry: Rows, n: int, step: R,
                       link_length: R, lam_scale: R, sig: Rows, qx: Rows, qy: Rows, vx: Rows, vy: Rows,
                       lx: Rows, ly: Rows):
        """rollout.kick_and_drift on K lanes (keeps the links r_k); returns the per-lane relative residual."""
        half = R(0.5) * step
        inv_step = R(1.0) / step
        l2 = link_length * link_length
        pox = qx[g, 0]
        poy = qy[g, 0]
        pnx = pox
        pny = poy
        qkx = qx[g, 1]
        qky = qy[g, 1]
        lam_k = lam_scale * sig[g, 1]
        worst = RL()
        for k in range(1, n + 1):
            rkx = qkx - pox
            rky = qky - poy
            rnx = RL()
            rny = RL()
            lam_n = RL()
            qnx = qkx
            qny = qky
            if k < n:
                qnx = qx[g, k + 1]
                qny = qy[g, k + 1]
                rnx = qnx - qkx
                rny = qny - qky
                lam_n = lam_scale * sig[g, k + 1]
            w = gj[g, k].inv_mass
            dqx = constraint_impulse(w, lam_k, rkx, lam_n, rnx)
            dqy = constraint_impulse(w, lam_k, rky, lam_n, rny)
            hw = half * w
            nvx = vx[g, k] + times(hw, fx[g, k] + frx[g, k]) + inv_step * dqx
            nvy = vy[g, k] + times(hw, fy[g, k] + fry[g, k]) + inv_step * dqy
            vx[g, k] = nvx
            vy[g, k] = nvy
            lx[g, k] = rkx
            ly[g, k] = rky
            nqx = qkx + step * nvx
            nqy = qky + step * nvy
            qx[g, k] = nqx
            qy[g, k] = nqy
            pox = qkx
            poy = qky
            worst = wp.max(worst, lane_residual(nqx - pnx, nqy - pny, l2))  # |d_k|^2 - l^2 of the new q_k
            pnx = nqx
            pny = nqy
            qkx = qnx
            qky = qny
            lam_k = lam_n
        lx[g, 0] = RL()
        ly[g, 0] = RL()  # row 1 has no lower entry (clamp: w_0 = 0)
        return worst / l2

    @wp.func
    def lane_constraint_sweep(gj: GJRows, g: int, n: int, qx: Rows, qy: Rows, rx: Rows, ry: Rows, newton: int,
                              l2: R, vx: Rows, vy: Rows, cp: Rows, dp: Rows):
        """chain_solves.constraint_sweep on K lanes: rows of (s G(d) W G(r)^T) y = rhs, d the links of q.

        newton != 0: s = 2, r the stored links (rx, ry), rhs = l^2 - |d_k|^2 (position projection);
        else s = 1, r = d (rx, ry the positions q), rhs = -d_k . (v_k - v_{k-1}) (velocity projection).
        """
        cprev = RL()
        dprev = RL()
        w_prev = RL()
        rpx = RL()
        rpy = RL()
        rkx, rky = lane_row(rx, ry, g, 1, n, 1 - newton)
        qpx = qx[g, 0]
        qpy = qy[g, 0]
        v0x = vx[g, 0]
        v0y = vy[g, 0]
        scale = R(1.0)
        if newton != 0:
            scale = R(2.0)
        for k in range(1, n + 1):
            w_k = gj[g, k].inv_mass
            qkx = qx[g, k]
            qky = qy[g, k]
            dx = qkx - qpx
            dy = qky - qpy
            rnx, rny = lane_row(rx, ry, g, k + 1, n, 1 - newton)
            v1x = vx[g, k]
            v1y = vy[g, k]
            rhs = RL(l2) - dot_xy(dx, dy, dx, dy)
            if newton == 0:
                rhs = -dot_xy(dx, dy, v1x - v0x, v1y - v0y)
            cprev, dprev = C.sweep_row_xy(w_prev, w_k, dx, dy, rpx, rpy, rkx, rky, rnx, rny, scale, rhs, cprev, dprev,
                                          cp, dp, g, k)
            w_prev = w_k
            qpx = qkx
            qpy = qky
            rpx = rkx
            rpy = rky
            rkx = rnx
            rky = rny
            v0x = v1x
            v0y = v1y

    @wp.func
    def project_link_lengths(gj: GJRows, g: int, lx: Rows, ly: Rows, n: int, step: R, link_length: R, tol: R,
                             max_newton: int, residual: RL, alive: RL, qx: Rows, qy: Rows, vx: Rows, vy: Rows,
                             cp: Rows, dp: Rows):
        """rollout.project_link_lengths on K lanes; converged (and dead) lanes are masked."""
        l2 = link_length * link_length
        inv_step = R(1.0) / step
        one = RL(R(1.0))
        two = R(2.0)
        worst = residual
        it = int(0)
        while it < max_newton:
            act = RL()
            any_active = int(0)
            for lane in range(wp.static(K)):
                if alive[lane] > R(0.0) and worst[lane] > tol:
                    act[lane] = R(1.0)
                    any_active = 1
            if any_active == 0:
                break
            it += 1
            lane_constraint_sweep(gj, g, n, qx, qy, lx, ly, 1, l2, vx, vy, cp, dp)
            wnew = RL()
            lam_n = RL()
            rnx = RL()
            rny = RL()
            nxx = qx[g, n]
            nxy = qy[g, n]
            for kk in range(n):
                kb = n - kk
                lam = back_substitute(cp[g, kb], dp[g, kb], lam_n)
                rkx = lx[g, kb]
                rky = ly[g, kb]
                w = times(gj[g, kb].inv_mass, act)
                dqx = constraint_impulse(w, lam, rkx, lam_n, rnx)
                dqy = constraint_impulse(w, lam, rky, lam_n, rny)
                qkx = qx[g, kb] + dqx
                qky = qy[g, kb] + dqy
                qx[g, kb] = qkx
                qy[g, kb] = qky
                vx[g, kb] = vx[g, kb] + inv_step * dqx
                vy[g, kb] = vy[g, kb] + inv_step * dqy
                if kb < n:
                    wnew = wp.max(wnew, lane_residual(nxx - qkx, nxy - qky, l2))
                nxx = qkx
                nxy = qky
                lam_n = lam
                rnx = rkx
                rny = rky
            wnew = wp.max(wnew, lane_residual(nxx - qx[g, 0], nxy - qy[g, 0], l2)) / l2
            worst = times(act, wnew) + times(one - act, worst)
        return worst

    @wp.func
    def project_link_velocities(gj: GJRows, g: int, qx: Rows, qy: Rows, n: int, step: R, link_length: R,
                                vx: Rows, vy: Rows, cp: Rows, dp: Rows, sig: Rows):
        """rollout.project_link_velocities on K lanes: A mu = -G v, v += W G^T mu, sigma = -2 l mu / h."""
        lane_constraint_sweep(gj, g, n, qx, qy, qx, qy, 0, R(0.0), vx, vy, cp, dp)
        mu_n = RL()
        dnx = RL()
        dny = RL()
        scale = R(-2.0) * link_length / step
        qnx = qx[g, n]
        qny = qy[g, n]
        for kk in range(n):
            kb = n - kk
            mu_k = back_substitute(cp[g, kb], dp[g, kb], mu_n)
            qmx = qx[g, kb - 1]
            qmy = qy[g, kb - 1]
            dkx = qnx - qmx  # d_k, q_k carried from the previous row (one load per row)
            dky = qny - qmy
            qnx = qmx
            qny = qmy
            w = gj[g, kb].inv_mass
            vx[g, kb] = vx[g, kb] + constraint_impulse(w, mu_k, dkx, mu_n, dnx)
            vy[g, kb] = vy[g, kb] + constraint_impulse(w, mu_k, dky, mu_n, dny)
            sig[g, kb] = scale * mu_k
            mu_n = mu_k
            dnx = dkx
            dny = dky
        sig[g, 0] = RL()

    @wp.func
    def gather_vec2(src: wp.array2d(dtype=V), g: int, k: int, batch: int):
        """Row k of the group's arms as (x lanes, y lanes)."""
        x = RL()
        y = RL()
        for lane in range(wp.static(K)):
            v = src[lane_arm(g, lane, batch), k]
            x[lane] = v[0]
            y[lane] = v[1]
        return x, y

    @wp.func
    def gather_real(src: wp.array2d(dtype=R), g: int, k: int, batch: int) -> RL:
        x = RL()
        for lane in range(wp.static(K)):
            x[lane] = src[lane_arm(g, lane, batch), k]
        return x

    @wp.func
    def store_lane(g: int, lane: int, arm: int, n: int, qx: Rows, qy: Rows, vx: Rows, vy: Rows, fx: Rows,
                   fy: Rows, tgt: Rows, sig: Rows, q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V),
                   force: wp.array2d(dtype=V), target: wp.array2d(dtype=R), sigma: wp.array2d(dtype=R)):
        for k in range(n + 1):
            q[arm, k] = V(qx[g, k][lane], qy[g, k][lane])
            qd[arm, k] = V(vx[g, k][lane], vy[g, k][lane])
            force[arm, k] = V(fx[g, k][lane], fy[g, k][lane])
            target[arm, k] = tgt[g, k][lane]
            sigma[arm, k] = sig[g, k][lane]

    @wp.kernel(module="unique")
    def advance_groups(
        # model (the joint table in lanes)
        gj: GJRows, link_length: R, nodes: int, batch: int,
        # control
        u: wp.array3d(dtype=R), u_times: wp.array(dtype=R),
        # integration
        t_start: R, step: R, substeps: int, step_offset: int, tol: R, max_newton: int,
        # state of the arms (read at the start, written at the end)
        q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V), force: wp.array2d(dtype=V),
        target: wp.array2d(dtype=R), sigma: wp.array2d(dtype=R),
        status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
        # group rows (scratch)
        qx: Rows, qy: Rows, vx: Rows, vy: Rows, fx: Rows, fy: Rows, tgt: Rows, sig: Rows,
        frx: Rows, fry: Rows, lx: Rows, ly: Rows, cp: Rows, dp: Rows,
        # the object as an obstacle (no contact damping here: Rollout runs the one-arm kernel then)
        obstacle: CT.Obstacle,
    ):
        """advance_arms for the K arms g*K .. g*K+K-1 (one thread per group)."""
        g = wp.tid()
        n = nodes
        alive = RL()
        worst = RL()
        n_alive = int(0)
        for lane in range(wp.static(K)):
            arm = g * K + lane
            if arm < batch:
                if status_out[arm] == 0:
                    alive[lane] = R(1.0)
                    worst[lane] = constraint_error_out[arm]
                    n_alive += 1
        if n_alive == 0:
            return
        for k in range(n + 1):
            x, y = gather_vec2(q, g, k, batch)
            qx[g, k] = x
            qy[g, k] = y
            x, y = gather_vec2(qd, g, k, batch)
            vx[g, k] = x
            vy[g, k] = y
            x, y = gather_vec2(force, g, k, batch)
            fx[g, k] = x
            fy[g, k] = y
            tgt[g, k] = gather_real(target, g, k, batch)
            sig[g, k] = gather_real(sigma, g, k, batch)
        half = R(0.5) * step
        lam_scale = R(0.0)
        if tol > R(0.0):
            lam_scale = -step * step / (R(2.0) * link_length)
        for i in range(substeps):
            eval_friction_forces(gj, g, vx, vy, n, link_length, frx, fry)
            res = kick_and_drift(gj, g, fx, fy, frx, fry, n, step, link_length, lam_scale, sig, qx, qy, vx, vy,
                                 lx, ly)
            err = project_link_lengths(gj, g, lx, ly, n, step, link_length, tol, max_newton, res, alive,
                                       qx, qy, vx, vy, cp, dp)
            for lane in range(wp.static(K)):
                if alive[lane] > R(0.0):
                    e = err[lane]
                    if not (e <= R(DIVERGENCE_CONSTRAINT)):
                        arm = g * K + lane
                        status_out[arm] = step_offset + i + 1
                        constraint_error_out[arm] = e
                        store_lane(g, lane, arm, n, qx, qy, vx, vy, fx, fy, tgt, sig, q, qd, force, target, sigma)
                        alive[lane] = R(0.0)
                        n_alive -= 1
                    else:
                        worst[lane] = wp.max(worst[lane], e)
            if n_alive == 0:
                return
            if u.shape[1] > 1:
                eval_control_targets(gj, g, batch, u, u_times, t_start + R(i + 1) * step, n, tgt)
            eval_conservative_forces(gj, g, qx, qy, tgt, n, link_length, fx, fy)
            if obstacle.active != 0:
                add_obstacle_forces(obstacle, g, batch, qx, qy, fx, fy)
            kick_with_friction(gj, g, fx, fy, n, link_length, half, vx, vy)
            project_link_velocities(gj, g, qx, qy, n, step, link_length, vx, vy, cp, dp, sig)
        for lane in range(wp.static(K)):
            if alive[lane] > R(0.0):
                arm = g * K + lane
                constraint_error_out[arm] = worst[lane]
                store_lane(g, lane, arm, n, qx, qy, vx, vy, fx, fy, tgt, sig, q, qd, force, target, sigma)

    @wp.struct
    class LaneRows:
        """Rows of vec2's of a group's K arms: x and y (G, N+1) of K-vectors (chain_solves.get_xy reads them)."""

        x: Rows
        y: Rows

    @wp.struct
    class LaneSteps:
        """Per-step rows of a group's arms: x and y (G, steps, N+1) of K-vectors."""

        x: wp.array3d(dtype=RL)
        y: wp.array3d(dtype=RL)

    return _pytypes.SimpleNamespace(lanes=K, real_lanes=RL, JointLanes=JointLanes, advance_groups=advance_groups,
                                    types=T, Rows=Rows, GJRows=GJRows, LaneRows=LaneRows, LaneSteps=LaneSteps,
                                    lane_arm=lane_arm, eval_control_targets_at=eval_control_targets_at,
                                    eval_conservative_forces=eval_conservative_forces,
                                    add_obstacle_forces=add_obstacle_forces,
                                    eval_friction_forces=eval_friction_forces, kick_with_friction=kick_with_friction)


def group_joint_array(model, batch: int, lanes: int):
    """model.joint as the JointParams table in lanes of the groups of ``batch`` arms, (G, N+1) on model's device."""
    K = rollout_groups(model.precision, lanes)
    table = group_joint_table(model.joint.numpy(), batch, lanes, K.types.np_dtype)
    G = -(-batch // lanes)
    rec = np.zeros((G, model.nodes + 1), dtype=K.JointLanes.numpy_dtype())
    for name, vals in table.items():
        rec[name] = vals
    return wp.array(rec, dtype=K.JointLanes, device=model.device)


class GroupRollout:
    """Device rows of a batch in group layout and the launch of :func:`advance_groups` (see Rollout)."""

    def __init__(self, model, batch: int, lanes=None):
        self.kernels = K = rollout_groups(model.precision, int(lanes or default_lanes(model.precision, batch)))
        self.lanes = L = K.lanes
        self.batch = batch
        self.groups = G = -(-batch // L)
        n1 = model.nodes + 1
        self.joint = group_joint_array(model, batch, L)
        self.rows = [wp.zeros((G, n1), dtype=K.real_lanes, device=model.device) for _ in range(14)]

    def launch(self, model, u_values, u_times, t_start, step, substeps, step_offset, tol, max_newton,
               q, qd, force, target, sigma, status, constraint_error, obstacle):
        T = self.kernels.types
        wp.launch(self.kernels.advance_groups, dim=self.groups,
                  inputs=[self.joint, T.real(model.link_length), model.nodes, self.batch, u_values, u_times,
                          T.real(t_start), T.real(step), int(substeps), int(step_offset), T.real(tol),
                          int(max_newton), q, qd, force, target, sigma, status, constraint_error, *self.rows,
                          obstacle],
                  device=model.device)
