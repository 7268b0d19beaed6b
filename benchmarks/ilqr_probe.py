"""Probe: the Gauss-Newton model through a closed-loop rollout (iLQR / box-DDP) on paper Test 2.

The premise being tested. On the whole 2 s horizon, the multiple-shooting SQP (control/
gauss_newton.py) hardly lowers J, because its trust region stays small. A step that closes the
linearized gaps leaves nonlinear gaps, and those grow with the square of the state step
(benchmarks/multiple_shooting.md). A feasibility-driven solver keeps the same Gauss-Newton model
and the same interval tangents (ShootingProblem.linearize). Its forward pass, however, is the
nonlinear rollout with the Riccati feedback, u = u_old + alpha k + K (x - x_old). Every trial is
then a trajectory of the arm: there are no gaps, and so no Maratos effect. The feedback also keeps
the states near the model's linearization point. If the premise holds, J per iteration falls well
below L-BFGS's at the same iteration count. That would justify building the solver in control/
(Box-FDDP: Mastalli et al. 2020, 2022; box-QP per stage: Tassa et al. 2014).

How the probe works:
- The stage structure. Interval m's controls are its samples m r .. (m+1) r, and the first of them
  is shared with interval m-1. So the stage state is augmented to x_m = (s_m, u_{m r}), and stage
  m's control is the samples m r + 1 .. (m+1) r. A stage -1 before the first sets u_0.
- The costs. The tracking and the kinetic term are of the interval tangents (Gauss-Newton). The
  control energy is its exact quadratic, split over the stages by the later sample of each pair.
- The backward pass is a Riccati recursion with a projected-Newton box QP per stage (the free set
  gives the feedback). Levenberg-Marquardt damping mu M_u sits on Q_uu, where M_u is the controls'
  L2 metric.
- The forward pass runs 8 step lengths at once, as batch members: one batched rollout per interval,
  in sequence. It accepts the longest step whose actual decrease is at least 0.1 of the predicted
  decrease, and otherwise raises mu.

It reports J and the single-shooting stationarity (optimize_control's measure, relative to u^s)
against L-BFGS at matched iterations and at matched seconds.

    python benchmarks/ilqr_probe.py 20 2 60     # NODES T ITERATIONS (the coarse arm: ~2 min)
"""

from __future__ import annotations

import time

import numpy as np

from warp_softarm.runtime import quiet_warp

quiet_warp()

from warp_softarm.control.adjoint import DynamicObjective  # noqa: E402
from warp_softarm.control.optimize import optimize_control  # noqa: E402
from warp_softarm.control.reduced import reduced_state, state_difference, state_vector  # noqa: E402
from warp_softarm.control.shooting import ShootingProblem  # noqa: E402
from warp_softarm.model.presets import get_preset, params_from_preset  # noqa: E402

FEEDBACK = True
ALPHAS = np.array([1.0, 0.5, 0.25, 0.125, 0.0625, 0.025, 0.01, 0.003])


def box_qp(H, g, lo, hi, iterations=30):
    """argmin 1/2 k^T H k + g^T k on lo <= k <= hi (H SPD) by an active-set projected Newton;
    returns (k, free)."""
    n = g.size
    k = np.clip(np.zeros(n), lo, hi)
    free = np.ones(n, bool)
    for _ in range(iterations):
        grad = H @ k + g
        clamped = ((k <= lo) & (grad > 0)) | ((k >= hi) & (grad < 0))
        free = ~clamped
        kn = k.copy()
        if free.any():
            f = np.flatnonzero(free)
            kn[f] = k[f] - np.linalg.solve(H[np.ix_(f, f)], grad[f])
        kn = np.clip(kn, lo, hi)
        if np.max(np.abs(kn - k)) <= 1e-13 * (1.0 + np.max(np.abs(k))):
            k = kn
            break
        k = kn
    grad = H @ k + g
    free = ~(((k <= lo + 1e-15) & (grad > 0)) | ((k >= hi - 1e-15) & (grad < 0)))
    return k, free


class ILQR:
    """iLQR / box-DDP over the shooting intervals of one instance (B = 1)."""

    def __init__(self, obj: DynamicObjective):
        self.obj = obj
        self.prob = ShootingProblem(obj)
        p = self.prob
        assert obj.batch == 1
        self.active = np.flatnonzero(obj.control_mask[0])
        pos = {int(k): i for i, k in enumerate(p.joints)}
        self.jcol = np.array([pos[int(k)] for k in self.active])
        self.na = self.active.size
        self.n = p.n
        # the control energy's exact Hessian in time, per unit joint weight
        from warp_softarm.control.gauss_newton import _control_hessian_time

        self.Wt = _control_hessian_time(obj)
        self.w_joint = obj.u_weight[0, self.active]
        self.hi = obj.u_bound[0] * (1.0 - 1e-12)
        self.lo = -obj.u_bound[0]

    def stage_of(self, k):
        return -1 if k == 0 else (k - 1) // self.prob.r

    # -------------------------------------------------------------- backward pass
    def backward(self, vals, tan, u, mu):
        """Gains (k_m, K_m) per stage and the predicted decrease terms (d1, d2), or None when a
        Q_uu is not positive definite."""
        p, obj = self.prob, self.obj
        a = obj.weights
        n, na, r = self.n, self.na, p.r
        c = p.frame_weights
        metric = obj.metric()[0][:, self.active]  # (Mc, na)
        ua = u[0][:, self.active]  # (Mc, na)
        # the control energy's gradient and Hessian per stage, over the stage's samples mr..(m+1)r
        au = a.control
        gains = [None] * (p.M + 1)
        Vx = np.zeros(n + na)
        Vxx = np.zeros((n + na, n + na))
        d1 = d2 = 0.0
        for m in range(p.M - 1, -1, -1):
            samples = p.sample_index(m)  # r + 1 samples
            ny = n + (r + 1) * na
            cols = np.concatenate([np.arange(n)] + [n + s * p.joints.size + self.jcol for s in range(r + 1)])
            T = tan["tips"][0, m][..., cols]  # (K+1, 2, ny)
            err = vals.tips[0, m] - obj.targets[0]
            H = 2.0 * a.distance * np.einsum("f,fic,fid->cd", c, T, T)
            g = 2.0 * a.distance * np.einsum("f,fic,fi->c", c, T, err)
            if m == p.M - 1 and a.kinetic:
                V = tan["end_velocity"][0][..., cols]
                mass = p.masses[0]
                H += a.kinetic * np.einsum("k,kic,kid->cd", mass[1:], V[1:], V[1:])
                g += a.kinetic * np.einsum("k,kic,ki->c", mass[1:], V[1:], vals.end_velocity[0, 1:])
            # control energy pairs (k, k2) whose later sample is one of stage m's own
            for i, k in enumerate(samples):
                for i2, k2 in enumerate(samples):
                    if self.Wt[k, k2] == 0.0 or self.stage_of(max(k, k2)) != m:
                        continue
                    sl, sl2 = slice(n + i * na, n + (i + 1) * na), slice(n + i2 * na, n + (i2 + 1) * na)
                    H[sl, sl2] += np.diag(2.0 * au * self.Wt[k, k2] * self.w_joint)
                    g[sl] += 2.0 * au * self.Wt[k, k2] * self.w_joint * ua[k2]
            # dynamics of the augmented state: (ds_{m+1}, du_{(m+1) r}) = F y
            F = np.zeros((n + na, ny))
            F[:n] = tan["end"][0, m][:, cols]
            F[n:, n + r * na:] = np.eye(na)
            Qyy = H + F.T @ Vxx @ F
            Qy = g + F.T @ Vx
            nx = n + na
            Qxx, Qux, Quu = Qyy[:nx, :nx], Qyy[nx:, :nx], Qyy[nx:, nx:]
            Qx, Qu = Qy[:nx], Qy[nx:]
            Mu = metric[samples[1:]].ravel()
            Quu_r = Quu + mu * np.diag(Mu)
            try:
                np.linalg.cholesky(Quu_r)
            except np.linalg.LinAlgError:
                return None
            u_st = ua[samples[1:]].ravel()
            kk, free = box_qp(Quu_r, Qu, self.lo - u_st, self.hi - u_st)
            KK = np.zeros((Quu.shape[0], nx))
            f = np.flatnonzero(free)
            if f.size:
                KK[f] = -np.linalg.solve(Quu_r[np.ix_(f, f)], Qux[f])
            gains[m + 1] = (kk, KK)
            d1 += kk @ Qu
            d2 += 0.5 * kk @ Quu @ kk
            Vx = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
            Vxx = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
            Vxx = 0.5 * (Vxx + Vxx.T)
        # stage -1: u_0 alone; next state (0, du_0), own cost the (0, 0) energy entry
        H0 = np.diag(2.0 * au * self.Wt[0, 0] * self.w_joint) + Vxx[n:, n:] + mu * np.diag(metric[0])
        g0 = 2.0 * au * self.Wt[0, 0] * self.w_joint * ua[0] + Vx[n:]
        k0, _ = box_qp(H0, g0, self.lo - ua[0], self.hi - ua[0])
        gains[0] = (k0, None)
        d1 += k0 @ g0
        d2 += 0.5 * k0 @ (H0 - mu * np.diag(metric[0])) @ k0
        return gains, d1, d2

    # -------------------------------------------------------------- forward pass
    def forward(self, S, u, gains):
        """The closed-loop rollouts of every step length at once: (J (P,), S (P, M, 2N), u (P, Mc, N+1))."""
        p, obj = self.prob, self.obj
        a = obj.weights
        n, na, r = self.n, self.na, p.r
        P = ALPHAS.size
        ua = u[0][:, self.active]
        new_u = np.repeat(u, P, axis=0)  # (P, Mc, N+1)
        k0 = gains[0][0]
        new_u[:, 0, self.active] = np.clip(ua[0] + ALPHAS[:, None] * k0, self.lo, self.hi)
        s = np.repeat(p.s0, P, axis=0)  # (P, 2N)
        S_new = np.zeros((P, p.M, n))
        tracking = np.zeros(P)
        end_v = None
        for m in range(p.M):
            S_new[:, m] = s
            kk, KK = gains[m + 1]
            samples = p.sample_index(m)
            dx = np.concatenate([state_difference(s, S[0, m][None]), new_u[:, samples[0], self.active] - ua[samples[0]]],
                                axis=1)
            w = ua[samples[1:]].ravel()[None] + ALPHAS[:, None] * kk[None] + (dx @ KK.T if FEEDBACK else 0.0)
            w = np.clip(w, self.lo, self.hi)
            new_u[:, samples[1]:samples[-1] + 1][:, :, self.active] = w.reshape(P, r, na)
            ul = new_u[:, samples][:, None]  # (P, 1, r+1, N+1)
            tips, eq, ev, status = p._run(s[:, None], ul)
            err = tips[:, 0] - obj.targets[0]
            tracking += a.distance * np.einsum("f,pf->p", p.frame_weights, np.sum(err * err, axis=-1))
            tracking = np.where(status[:, 0] != 0, np.inf, tracking)
            s = state_vector(*reduced_state(eq[:, 0], ev[:, 0]))
            end_v = ev[:, 0]
        kinetic = 0.5 * np.sum(p.masses[0, 1:] * np.sum(end_v[:, 1:] ** 2, axis=-1), axis=-1)
        int_ju = np.array([obj.control_energy(new_u[i:i + 1])[1][0] for i in range(P)])
        J = tracking + a.control * int_ju + a.kinetic * kinetic
        return np.where(np.isfinite(J), J, np.inf), S_new, new_u

    def directional(self, vals, tan, u, d):
        """(g . d, d^T H_GN d) of J along a control direction d (Mc, N+1), chained through the
        interval tangents (the gaps closed): the Gauss-Newton curvature of single shooting."""
        p, obj = self.prob, self.obj
        a = obj.weights
        n, r = self.n, p.r
        c = p.frame_weights
        da = d[:, self.active]
        ds = np.zeros(n)
        slope = curv = 0.0
        for m in range(p.M):
            cols = np.concatenate([np.arange(n)] + [n + s * p.joints.size + self.jcol for s in range(r + 1)])
            dz = np.concatenate([ds, da[p.sample_index(m)].ravel()])
            dtip = tan["tips"][0, m][..., cols] @ dz  # (K+1, 2)
            err = vals.tips[0, m] - obj.targets[0]
            slope += 2.0 * a.distance * np.sum(c[:, None] * err * dtip)
            curv += 2.0 * a.distance * np.sum(c[:, None] * dtip * dtip)
            if m == p.M - 1 and a.kinetic:
                dv = tan["end_velocity"][0][..., cols] @ dz
                mass = p.masses[0]
                slope += a.kinetic * np.sum(mass[1:, None] * vals.end_velocity[0, 1:] * dv[1:])
                curv += a.kinetic * np.sum(mass[1:, None] * dv[1:] * dv[1:])
            ds = tan["end"][0, m][:, cols] @ dz
        du = d[:, self.active]
        curv += 2.0 * a.control * np.einsum("kl,kj,lj,j->", self.Wt, du, du, self.w_joint)
        _, _, gu = obj.control_energy(u)
        slope += a.control * np.sum(gu[0] * d)
        return slope, curv

    def solve(self, u0, iterations, log):
        obj, p = self.obj, self.prob
        u = obj.check_control(u0).copy()
        u = np.clip(u, self.lo, self.hi) * obj.control_mask[:, None, :]
        S = p.interval_states(u)
        mu = 1e-6
        t0 = time.perf_counter()
        vals, tan = p.linearize(S, u)
        J = float(p.total(vals, u)[0])
        log.append((0, J, 0.0, mu))
        it = 0
        while it < iterations:
            out = self.backward(vals, tan, u, mu)
            if out is None:
                mu = max(mu * 10.0, 1e-8)
                continue
            gains, d1, d2 = out
            Jt, St, ut = self.forward(S, u, gains)
            pred = -(ALPHAS * d1 + ALPHAS ** 2 * d2)
            ok = (J - Jt) > 0.1 * np.maximum(pred, 0.0)
            ok &= Jt < J
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                S, u, J = St[i][None], ut[i][None], float(Jt[i])
                mu = max(mu / 3.0, 1e-10) if i == 0 else mu
                it += 1
                vals, tan = p.linearize(S, u)
                log.append((it, J, time.perf_counter() - t0, mu))
                print(f"  iLQR it {it}: J {J:.6g} alpha {ALPHAS[i]:.3g} mu {mu:.1e} ({time.perf_counter() - t0:.1f} s)",
                      flush=True)
            else:
                mu *= 10.0
                if mu > 1e8:
                    print("  iLQR: no decrease at mu 1e8; stop")
                    break
        return u, J, time.perf_counter() - t0


def curvature_probe(obj, u0, solver):
    """Along the steepest-descent (metric) direction, the first iLQR step and two random smooth
    directions at u0: the slope (adjoint and tangents), the Gauss-Newton curvature, the exact
    curvature (central differences of adjoint gradients), and J along the line against both
    quadratic models."""
    p = solver.prob
    u = np.clip(obj.check_control(u0), solver.lo, solver.hi) * obj.control_mask[:, None, :]
    S = p.interval_states(u)
    vals, tan = p.linearize(S, u)
    parts, g = obj.gradient(u)
    J0 = float(parts.total_J[0])
    M = obj.metric()
    rng = np.random.default_rng(0)
    dirs = [("steepest descent", -(g / M)[0])]
    out = solver.backward(vals, tan, u, 1e-6)
    if out is not None:
        _, _, U = solver.forward(S, u, out[0])
        dirs.append(("iLQR step (alpha 1)", U[0] - u[0]))
    tt = np.linspace(0.0, 1.0, u.shape[1])[:, None]
    for i in range(2):
        c = rng.standard_normal((3, obj.nodes + 1))
        dirs.append((f"random smooth {i}", (c[0] + c[1] * tt + c[2] * tt ** 2) * obj.control_mask[0]))
    print("| direction | slope adjoint | slope tangents | curvature GN | curvature exact | eps | J(eps) - J0 | GN model | exact model |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, d in dirs:
        d = d * obj.control_mask[0] / max(np.max(np.abs(d)), 1e-300)  # sup norm 1
        slope_a = float(np.sum(g[0] * d))
        slope_t, curv_gn = solver.directional(vals, tan, u, d)
        h = 1e-5
        gp = obj.gradient(u + h * d[None])[1]
        gm = obj.gradient(u - h * d[None])[1]
        curv = float(np.sum((gp - gm)[0] * d) / (2 * h))
        for eps in (1e-4, 1e-3, 1e-2, 3e-2):
            if slope_a > 0:
                eps = -eps
            Je = float(obj.value(u + eps * d[None]).total_J[0])
            gn = slope_a * eps + 0.5 * curv_gn * eps ** 2
            ex = slope_a * eps + 0.5 * curv * eps ** 2
            print(f"| {name} | {slope_a:.4g} | {slope_t:.4g} | {curv_gn:.4g} | {curv:.4g} | {eps:.0e} | {Je - J0:.4g} "
                  f"| {gn:.4g} | {ex:.4g} |", flush=True)


def main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("nodes", type=int)
    ap.add_argument("T", type=float)
    ap.add_argument("iterations", type=int)
    ap.add_argument("--no-curvature-bound", action="store_true", help="nu = 0, no control bound (the smooth problem)")
    ap.add_argument("--open-loop", action="store_true", help="forward pass without the feedback K (u_old + alpha k)")
    ap.add_argument("--lbfgs", type=int, nargs="*", default=None, help="L-BFGS iteration budgets to compare")
    ap.add_argument("--control-dt", type=float, default=None,
                    help="control grid spacing (default the preset's 0.05 s); the shooting intervals follow it")
    ap.add_argument("--ms", type=int, nargs="*", default=(),
                    help="Gauss-Newton multiple-shooting iteration budgets to compare")
    ap.add_argument("--curvature", action="store_true", help="only the curvature probe at u^s")
    ap.add_argument("--at-lbfgs", type=int, default=0, metavar="K",
                    help="probe the curvature at L-BFGS's K-th iterate from u^s instead")
    args = ap.parse_args()
    nodes, T, iterations = args.nodes, args.T, args.iterations
    global FEEDBACK
    FEEDBACK = not args.open_loop
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    if args.no_curvature_bound:
        pr["curvature_bound"] = False
    p = params_from_preset(pr)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"], abandon=False)
    kw = {} if args.control_dt is None else {"control_dt": args.control_dt}
    obj = DynamicObjective(p, pr["target"], T=T, dt=1e-3, tau=pr["tau"], **kw)
    print(f"N = {nodes}, T = {T}: {obj.control_times.size - 1} control intervals", flush=True)
    u0 = obj.constant_control(static.u)
    solver = ILQR(obj)
    if args.curvature:
        if args.at_lbfgs:
            r = optimize_control(obj, u0, method="lbfgs", max_iterations=args.at_lbfgs)
            print(f"at L-BFGS iterate {args.at_lbfgs}: J {r.parts.total_J[0]:.6g}")
            u0 = r.u
        curvature_probe(obj, u0, solver)
        return
    u_start = u0
    if args.at_lbfgs:
        t = time.perf_counter()
        r = optimize_control(obj, u0, method="lbfgs", max_iterations=args.at_lbfgs)
        print(f"start: L-BFGS iterate {args.at_lbfgs}: J {r.parts.total_J[0]:.6g} stationarity {r.stationarity[0]:.3g} "
              f"({time.perf_counter() - t:.1f} s)")
        u0 = r.u
    log = []
    u, J, sec = solver.solve(u0, iterations, log)
    start = optimize_control(obj, u_start, max_iterations=0)
    end = optimize_control(obj, u, max_iterations=0)
    stat = float(end.projected_gradient[0] / start.projected_gradient[0])
    print(f"\niLQR: {len(log) - 1} iterations, J {end.parts.total_J[0]:.6g} (single-shooting rollout; probe's own {J:.6g}), "
          f"stationarity {stat:.3g} (relative to u^s), {sec:.1f} s")
    for its in (args.lbfgs if args.lbfgs is not None else (len(log) - 1, 1000)):
        t = time.perf_counter()
        r = optimize_control(obj, u_start, method="lbfgs", max_iterations=its)
        print(f"L-BFGS {its} its (ran {int(r.iterations[0])}, {r.reason[0]}): J {r.parts.total_J[0]:.6g} stationarity {r.stationarity[0]:.3g} "
              f"({time.perf_counter() - t:.1f} s)", flush=True)
    for its in args.ms:
        t = time.perf_counter()
        r = optimize_control(obj, u_start, transcription="multiple", max_iterations=its)
        print(f"Gauss-Newton multiple shooting {its} its (ran {int(r.iterations[0])}): J {r.parts.total_J[0]:.6g} "
              f"stationarity {r.stationarity[0]:.3g} max gap {r.max_gap[0]:.1e} ({time.perf_counter() - t:.1f} s)", flush=True)
    print("\n| iteration | J (iLQR) | s |")
    print("|---|---|---|")
    for it, Jv, s, _ in log:
        if it in (0, 1, 2, 5, 10, 20, 30, 40, 60, 80, 100, 150, 200) or it == log[-1][0]:
            print(f"| {it} | {Jv:.6g} | {s:.1f} |")


if __name__ == "__main__":
    main()
