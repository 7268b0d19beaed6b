"""Several arms per thread: the plain rollout of :mod:`.rollout` on groups of K arms in SIMD lanes.

Warp's CPU backend runs a launch on one thread with scalar code, and the single-arm kernel's
Thomas recursions are chains of dependent divisions (latency-bound). Here one thread advances a
*group* of K arms whose per-joint values are the K components of a ``wp.vec`` (float32: K = 8,
float64: K = 4, one AVX register): every recursion runs K independent chains at once and the
compiler emits packed instructions for all passes. Same scheme, same passes as :mod:`.rollout`
(see its docstring); what differs:

- layout: the state lives in per-group rows ``(G, N+1)`` of K-vectors, x and y separate (the
  kernel gathers the arms' rows at the start of a launch and scatters them back at its end);
- per-joint constants folded on the host (:func:`group_joint_table`): (eps + mu)/l^5, mu/l^3,
  -2 nu/l^7, l^2 cos(alpha), gamma/l^3 (round-off level differences to the single-arm kernel);
- one reciprocal per row in both Thomas sweeps instead of two divisions;
- the Newton loop of the position projection runs while *any* lane exceeds the tolerance; a lane
  that has converged is masked (its update is multiplied by 0), so every arm does exactly the
  iterations the single-arm kernel would do, and an arm's trajectory does not depend on which arms
  share its group (lanes never mix; the last group is padded with copies of the last arm that
  are never written back);
- a lane flagged as diverged is written back at that step and then masked out.

The adjoint keeps the single-arm kernel (:mod:`.rollout`), whose tol = 0 map it differentiates.
"""


import types as _pytypes

import numpy as np
import warp as wp

from ..precision import as_precision, types_of

from .factory import kernel_factory
from .physics import physics
from .rollout import DIVERGENCE_CONSTRAINT, rollout

#: lanes per thread: one 256-bit register (8 float32 / 4 float64).
LANES = {"float32": 8, "float64": 4}
FUSED_KICK = True


def default_lanes(precision, batch: int) -> int:
    """LANES[precision], or the smallest power of two >= batch when that is fewer (B = 1: one lane).

    The lanes never mix, so the lane count changes the speed only, not an arm's trajectory.
    """
    k = 1
    while k < min(batch, LANES[as_precision(precision).value]):
        k *= 2
    return k


def rollout_groups(precision, lanes):
    """Cached per (Precision, lanes)."""
    return _rollout_groups(as_precision(precision), int(lanes))


def group_joint_table(joint_np: np.ndarray, link_length: float, batch: int, lanes: int, np_dtype) -> dict:
    """Per-group folded joint constants as arrays of shape (G, N+1, K) (host, float64 -> np_dtype).

    ``joint_np``: the (P, N+1) structured JointParams rows; arm a uses row a % P; lanes past the
    batch copy the last arm.
    """
    P, n1 = joint_np.shape
    G = -(-batch // lanes)
    arms = np.minimum(np.arange(G * lanes), batch - 1) % P
    l = float(link_length)
    f = {name: np.asarray(joint_np[name], dtype=np.float64)[arms] for name in joint_np.dtype.names}
    cols = {
        "w": f["inv_mass"],
        "kc": (f["eps"] + f["mu"]) / l**5,
        "mu3": f["mu"] / l**3,
        "kn": -2.0 * f["nu"] / l**7,
        "ca": f["cos_alpha"] * l**2,
        "bw": f["beta_w"],
        "gl": f["gamma"] / l**3,
        "alpha": f["alpha"],
        "ub": f["u_bound"],
    }
    return {k: np.ascontiguousarray(v.reshape(G, lanes, n1).transpose(0, 2, 1), dtype=np_dtype)
            for k, v in cols.items()}


@kernel_factory
def _rollout_groups(precision, K: int) -> _pytypes.SimpleNamespace:
    P = physics(precision)
    T = types_of(precision)
    R, V = P.real, P.vec2
    RL = wp.types.vector(length=K, dtype=R)
    Rows = wp.array2d(dtype=RL)
    control_target = P.control_target

    @wp.struct
    class GroupJoint:
        """Folded constants of joint k for the K lanes of a group (see group_joint_table)."""

        w: RL
        kc: RL
        mu3: RL
        kn: RL
        ca: RL
        bw: RL
        gl: RL
        alpha: RL
        ub: RL

    GJRows = wp.array2d(dtype=GroupJoint)

    @wp.func
    def lane_arm(g: int, lane: int, batch: int) -> int:
        return wp.min(g * K + lane, batch - 1)

    control_segment = rollout(precision).control_segment  # (lo, w) of u(t), as the single-arm kernel

    @wp.func
    def eval_control_targets(gj: GJRows, g: int, batch: int, u: wp.array3d(dtype=R), u_times: wp.array(dtype=R),
                             t: R, n: int, tgt: Rows):
        """target_k = sin(alpha_k clip(u(s_k, t))) lane by lane (u tabulated in time)."""
        lo, w = control_segment(u_times, t)
        for k in range(n):
            jp = gj[g, k]
            row = RL()
            for lane in range(wp.static(K)):
                ua = lane_arm(g, lane, batch) % u.shape[0]
                uk = (R(1.0) - w) * u[ua, lo, k] + w * u[ua, lo + 1, k]
                row[lane] = control_target(uk, jp.alpha[lane], jp.ub[lane])
            tgt[g, k] = row

    @wp.func
    def eval_conservative_forces(gj: GJRows, g: int, qx: Rows, qy: Rows, tgt: Rows, n: int, link_length: R,
                                 fx: Rows, fy: Rows):
        """F_j = g_{j+1} - g_j (streamed as in rollout.eval_conservative_forces), folded constants."""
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
            jp = gj[g, k]
            q1x = qx[g, k + 1]
            q1y = qy[g, k + 1]
            bx = q1x - qkx
            by = q1y - qky
            c = wp.cw_mul(ax, by) - wp.cw_mul(ay, bx)
            p = wp.cw_mul(ax, bx) + wp.cw_mul(ay, by)
            dc = wp.cw_mul(jp.kc, c) - wp.cw_mul(jp.mu3, tgt[g, k])
            dp = wp.cw_mul(jp.kn, wp.max(jp.ca - p, zero))
            gax = wp.cw_mul(dc, by) + wp.cw_mul(dp, bx)
            gay = wp.cw_mul(dp, by) - wp.cw_mul(dc, bx)
            gbx = wp.cw_mul(dp, ax) - wp.cw_mul(dc, ay)
            gby = wp.cw_mul(dc, ax) + wp.cw_mul(dp, ay)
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
    def friction_pass(gj: GJRows, g: int, vx: Rows, vy: Rows, n: int, apply_kick: int, half_step: R,
                      fx: Rows, fy: Rows, frx: Rows, fry: Rows):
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
            vnx = zero
            vny = zero
            if k < n:
                vnx = vx[g, k + 1]
                vny = vy[g, k + 1]
                dvx = vnx - vkx
                dvy = vny - vky
                if k == 0:
                    dvx = vnx
                    dvy = vny
                gl = gj[g, k].gl
                rkx = wp.cw_mul(dvx - dpx, gl)
                rky = wp.cw_mul(dvy - dpy, gl)
                dpx = dvx
                dpy = dvy
            if k >= 2:
                j = k - 1
                jp = gj[g, j]
                bw = jp.bw
                ffx = (-wp.cw_mul(bw, vmx) - r2x) + two * r1x - rkx
                ffy = (-wp.cw_mul(bw, vmy) - r2y) + two * r1y - rky
                if apply_kick != 0:
                    hw = half_step * jp.w
                    vx[g, j] = vmx + wp.cw_mul(hw, fx[g, j] + ffx)
                    vy[g, j] = vmy + wp.cw_mul(hw, fy[g, j] + ffy)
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
    def eval_friction_forces(gj: GJRows, g: int, vx: Rows, vy: Rows, n: int, frx: Rows, fry: Rows):
        """F_fric(v) into (frx, fry) (friction_pass; as rollout.eval_friction_forces)."""
        friction_pass(gj, g, vx, vy, n, 0, R(0.0), frx, fry, frx, fry)

    @wp.func
    def kick_with_friction(gj: GJRows, g: int, fx: Rows, fy: Rows, n: int, half_step: R, vx: Rows, vy: Rows):
        """eval_friction_forces and kick in one pass: v_j += h/2 w_j (F_j + F_fric_j(v)) (friction_pass)."""
        friction_pass(gj, g, vx, vy, n, 1, half_step, fx, fy, fx, fy)

    @wp.func
    def kick(gj: GJRows, g: int, fx: Rows, fy: Rows, frx: Rows, fry: Rows, n: int, half_step: R,
             vx: Rows, vy: Rows):
        for j in range(1, n + 1):
            hw = half_step * gj[g, j].w
            vx[g, j] = vx[g, j] + wp.cw_mul(hw, fx[g, j] + frx[g, j])
            vy[g, j] = vy[g, j] + wp.cw_mul(hw, fy[g, j] + fry[g, j])

    @wp.func
    def kick_and_drift(gj: GJRows, g: int, fx: Rows, fy: Rows, frx: Rows, fry: Rows, n: int, step: R,
                       link_length: R, lam_scale: R, sig: Rows, qx: Rows, qy: Rows, vx: Rows, vy: Rows,
                       lx: Rows, ly: Rows):
        """rollout.kick_and_drift on K lanes; returns the per-lane relative residual."""
        half = R(0.5) * step
        inv_step = R(1.0) / step
        l2 = link_length * link_length
        l2v = RL(l2)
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
            w = gj[g, k].w
            dqx = wp.cw_mul(w, wp.cw_mul(lam_k, rkx) - wp.cw_mul(lam_n, rnx))
            dqy = wp.cw_mul(w, wp.cw_mul(lam_k, rky) - wp.cw_mul(lam_n, rny))
            hw = half * w
            nvx = vx[g, k] + wp.cw_mul(hw, fx[g, k] + frx[g, k]) + inv_step * dqx
            nvy = vy[g, k] + wp.cw_mul(hw, fy[g, k] + fry[g, k]) + inv_step * dqy
            vx[g, k] = nvx
            vy[g, k] = nvy
            lx[g, k] = rkx
            ly[g, k] = rky
            nqx = qkx + step * nvx
            nqy = qky + step * nvy
            qx[g, k] = nqx
            qy[g, k] = nqy
            dx = nqx - pnx
            dy = nqy - pny
            worst = wp.max(worst, wp.abs(wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) - l2v))
            pox = qkx
            poy = qky
            pnx = nqx
            pny = nqy
            qkx = qnx
            qky = qny
            lam_k = lam_n
        lx[g, 0] = RL()
        ly[g, 0] = RL(-link_length)
        return worst / l2

    @wp.func
    def project_link_lengths(gj: GJRows, g: int, lx: Rows, ly: Rows, n: int, step: R, link_length: R, tol: R,
                             max_newton: int, residual: RL, alive: RL, qx: Rows, qy: Rows, vx: Rows, vy: Rows,
                             cp: Rows, dp: Rows):
        """rollout.project_link_lengths on K lanes; converged (and dead) lanes are masked."""
        l2 = link_length * link_length
        l2v = RL(l2)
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
            cprev = RL()
            dprev = RL()
            w_prev = RL()
            qpx = qx[g, 0]
            qpy = qy[g, 0]
            lpx = lx[g, 0]
            lpy = ly[g, 0]
            lkx = lx[g, 1]
            lky = ly[g, 1]
            for k in range(1, n + 1):
                w_k = gj[g, k].w
                qkx = qx[g, k]
                qky = qy[g, k]
                dx = qkx - qpx
                dy = qky - qpy
                res = wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) - l2v
                lower = RL()
                if k >= 2:
                    lower = -two * wp.cw_mul(w_prev, wp.cw_mul(dx, lpx) + wp.cw_mul(dy, lpy))
                upper = RL()
                lnx = RL()
                lny = RL()
                if k < n:
                    lnx = lx[g, k + 1]
                    lny = ly[g, k + 1]
                    upper = -two * wp.cw_mul(w_k, wp.cw_mul(dx, lnx) + wp.cw_mul(dy, lny))
                diag = two * wp.cw_mul(w_k + w_prev, wp.cw_mul(dx, lkx) + wp.cw_mul(dy, lky))
                inv = wp.cw_div(one, diag - wp.cw_mul(lower, cprev))
                cprev = wp.cw_mul(upper, inv)
                dprev = wp.cw_mul(-res - wp.cw_mul(lower, dprev), inv)
                cp[g, k] = cprev
                dp[g, k] = dprev
                w_prev = w_k
                qpx = qkx
                qpy = qky
                lpx = lkx
                lpy = lky
                lkx = lnx
                lky = lny
            wnew = RL()
            lam_n = RL()
            rnx = RL()
            rny = RL()
            nxx = qx[g, n]
            nxy = qy[g, n]
            for kk in range(n):
                kb = n - kk
                lam = dp[g, kb] - wp.cw_mul(cp[g, kb], lam_n)
                rkx = lx[g, kb]
                rky = ly[g, kb]
                w = wp.cw_mul(gj[g, kb].w, act)
                dqx = wp.cw_mul(w, wp.cw_mul(lam, rkx) - wp.cw_mul(lam_n, rnx))
                dqy = wp.cw_mul(w, wp.cw_mul(lam, rky) - wp.cw_mul(lam_n, rny))
                qkx = qx[g, kb] + dqx
                qky = qy[g, kb] + dqy
                qx[g, kb] = qkx
                qy[g, kb] = qky
                vx[g, kb] = vx[g, kb] + inv_step * dqx
                vy[g, kb] = vy[g, kb] + inv_step * dqy
                if kb < n:
                    dx = nxx - qkx
                    dy = nxy - qky
                    wnew = wp.max(wnew, wp.abs(wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) - l2v))
                nxx = qkx
                nxy = qky
                lam_n = lam
                rnx = rkx
                rny = rky
            dx = nxx - qx[g, 0]
            dy = nxy - qy[g, 0]
            wnew = wp.max(wnew, wp.abs(wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy) - l2v)) / l2
            worst = wp.cw_mul(act, wnew) + wp.cw_mul(one - act, worst)
        return worst

    @wp.func
    def project_link_velocities(gj: GJRows, g: int, qx: Rows, qy: Rows, n: int, step: R, link_length: R,
                                vx: Rows, vy: Rows, cp: Rows, dp: Rows, sig: Rows):
        """rollout.project_link_velocities on K lanes (one reciprocal per row)."""
        one = RL(R(1.0))
        cprev = RL()
        dprev = RL()
        w_prev = RL()
        dpx = RL()
        dpy = RL()
        q0x = qx[g, 0]
        q0y = qy[g, 0]
        q1x = qx[g, 1]
        q1y = qy[g, 1]
        dx = q1x - q0x
        dy = q1y - q0y
        v0x = vx[g, 0]
        v0y = vy[g, 0]
        for k in range(1, n + 1):
            w_k = gj[g, k].w
            dnx = RL()
            dny = RL()
            if k < n:
                q2x = qx[g, k + 1]
                q2y = qy[g, k + 1]
                dnx = q2x - q1x
                dny = q2y - q1y
                q1x = q2x
                q1y = q2y
            lower = -wp.cw_mul(w_prev, wp.cw_mul(dx, dpx) + wp.cw_mul(dy, dpy))
            upper = -wp.cw_mul(w_k, wp.cw_mul(dx, dnx) + wp.cw_mul(dy, dny))
            diag = wp.cw_mul(w_k + w_prev, wp.cw_mul(dx, dx) + wp.cw_mul(dy, dy))
            v1x = vx[g, k]
            v1y = vy[g, k]
            rhs = -(wp.cw_mul(dx, v1x - v0x) + wp.cw_mul(dy, v1y - v0y))
            inv = wp.cw_div(one, diag - wp.cw_mul(lower, cprev))
            cprev = wp.cw_mul(upper, inv)
            dprev = wp.cw_mul(rhs - wp.cw_mul(lower, dprev), inv)
            cp[g, k] = cprev
            dp[g, k] = dprev
            w_prev = w_k
            dpx = dx
            dpy = dy
            dx = dnx
            dy = dny
            v0x = v1x
            v0y = v1y
        mu_n = RL()
        dnx = RL()
        dny = RL()
        scale = R(-2.0) * link_length / step
        qnx = qx[g, n]
        qny = qy[g, n]
        for kk in range(n):
            kb = n - kk
            mu_k = dp[g, kb] - wp.cw_mul(cp[g, kb], mu_n)
            qmx = qx[g, kb - 1]
            qmy = qy[g, kb - 1]
            dkx = qnx - qmx
            dky = qny - qmy
            w = gj[g, kb].w
            vx[g, kb] = vx[g, kb] + wp.cw_mul(w, wp.cw_mul(mu_k, dkx) - wp.cw_mul(mu_n, dnx))
            vy[g, kb] = vy[g, kb] + wp.cw_mul(w, wp.cw_mul(mu_k, dky) - wp.cw_mul(mu_n, dny))
            sig[g, kb] = scale * mu_k
            mu_n = mu_k
            dnx = dkx
            dny = dky
            qnx = qmx
            qny = qmy
        sig[g, 0] = RL()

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
        # model (folded per group)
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
            ax = RL()
            ay = RL()
            bx = RL()
            by = RL()
            cx = RL()
            cy = RL()
            tt = RL()
            ss = RL()
            for lane in range(wp.static(K)):
                a = lane_arm(g, lane, batch)
                qa = q[a, k]
                va = qd[a, k]
                fa = force[a, k]
                ax[lane] = qa[0]
                ay[lane] = qa[1]
                bx[lane] = va[0]
                by[lane] = va[1]
                cx[lane] = fa[0]
                cy[lane] = fa[1]
                tt[lane] = target[a, k]
                ss[lane] = sigma[a, k]
            qx[g, k] = ax
            qy[g, k] = ay
            vx[g, k] = bx
            vy[g, k] = by
            fx[g, k] = cx
            fy[g, k] = cy
            tgt[g, k] = tt
            sig[g, k] = ss
        half = R(0.5) * step
        lam_scale = R(0.0)
        if tol > R(0.0):
            lam_scale = -step * step / (R(2.0) * link_length)
        for i in range(substeps):
            eval_friction_forces(gj, g, vx, vy, n, frx, fry)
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
            if wp.static(FUSED_KICK):
                kick_with_friction(gj, g, fx, fy, n, half, vx, vy)
            else:
                eval_friction_forces(gj, g, vx, vy, n, frx, fry)
                kick(gj, g, fx, fy, frx, fry, n, half, vx, vy)
            project_link_velocities(gj, g, qx, qy, n, step, link_length, vx, vy, cp, dp, sig)
        for lane in range(wp.static(K)):
            if alive[lane] > R(0.0):
                arm = g * K + lane
                constraint_error_out[arm] = worst[lane]
                store_lane(g, lane, arm, n, qx, qy, vx, vy, fx, fy, tgt, sig, q, qd, force, target, sigma)

    return _pytypes.SimpleNamespace(lanes=K, real_lanes=RL, GroupJoint=GroupJoint, advance_groups=advance_groups,
                                    types=T)


class GroupRollout:
    """Device rows of a batch in group layout and the launch of :func:`advance_groups` (see Rollout)."""

    def __init__(self, model, batch: int, lanes=None):
        self.kernels = K = rollout_groups(model.precision, lanes or default_lanes(model.precision, batch))
        T = K.types
        self.lanes = L = K.lanes
        self.batch = batch
        self.groups = G = -(-batch // L)
        n1 = model.nodes + 1
        table = group_joint_table(model.joint.numpy(), model.link_length, batch, L, T.np_dtype)
        rec = np.zeros((G, n1), dtype=K.GroupJoint.numpy_dtype())
        for name, vals in table.items():
            rec[name] = vals
        self.joint = wp.array(rec, dtype=K.GroupJoint, device=model.device)
        self.rows = [wp.zeros((G, n1), dtype=K.real_lanes, device=model.device) for _ in range(14)]

    def launch(self, model, u_values, u_times, t_start, step, substeps, step_offset, tol, max_newton,
               q, qd, force, target, sigma, status, constraint_error):
        T = self.kernels.types
        wp.launch(self.kernels.advance_groups, dim=self.groups,
                  inputs=[self.joint, T.real(model.link_length), model.nodes, self.batch, u_values, u_times,
                          T.real(t_start), T.real(step), int(substeps), int(step_offset), T.real(tol),
                          int(max_newton), q, qd, force, target, sigma, status, constraint_error, *self.rows],
                  device=model.device)
