"""A Gauss-Newton SQP for the multiple-shooting transcription (control/shooting.py).

J is a sum of squares: the tip's distance from the target at every output frame, the control
energy and the final kinetic energy. Its Gauss-Newton Hessian needs only the first derivatives
of the interval maps (continuous where the curvature penalty switches: its jumps live in the
second derivatives, which Gauss-Newton drops). Each iteration, per instance:

1. linearize every interval (one batched rollout: the base members and one tangent member per
   column, ShootingProblem.linearize);
2. the model: H = sum_m P_m^T (2 a_q sum_f c_f T_f^T T_f) P_m + H_u + H_v (T_f = d tip_f / d z_m,
   H_u the control energy's exact quadratic, H_v = a_v V^T diag(m) V of the final velocities), g its
   gradient, and the linearized gaps A dz = -d;
3. the step: the equality-constrained QP  min 1/2 dz^T (H + mu I) dz + g^T dz,  A dz = -d, solved as one
   sparse (block-banded) KKT system, with the controls on their bound whose gradient points
   outward held fixed (a projected Newton step, Bertsekas 1982) and mu a Levenberg-Marquardt
   damping adapted by the line search's outcome;
4. a backtracking line search on the l1 merit phi = J + nu ||d||_1 (nu >= 2 ||lambda||_inf), the
   controls projected on the box.

It stops when the largest gap is at most ``gap_tol`` and the QP's Lagrangian stationarity
||g + A^T lambda|| (free variables) is at most ``gtol`` relative to the first iteration's.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from warp_softarm.control.shooting import ShootingProblem

GAP_TOL = 1e-8
GTOL = 1e-3
MAX_ITERATIONS = 50
#: Armijo constant and backtracking factor of the merit line search
ARMIJO = 1e-4
BACKTRACK = 0.5
MAX_BACKTRACKS = 30


@dataclasses.dataclass
class ShootingResult:
    """What the solver returns (per instance where shaped (B,))."""

    u: np.ndarray
    S: np.ndarray
    J: np.ndarray
    max_gap: np.ndarray
    stationarity: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    reason: list
    log: list
    seconds: float


def _control_hessian_time(obj) -> np.ndarray:
    """W_t = A^T diag(c) A (Mc, Mc): the control energy int u^2 dt of linear-in-t samples, per unit
    joint weight (A: the frames' interpolation of the samples, c: the trapezoid weights)."""
    Mc = obj.control_times.size
    F = obj.frame_times.size
    A = np.zeros((F, Mc))
    A[np.arange(F), obj._frame_lo] += 1.0 - obj._frame_w
    A[np.arange(F), obj._frame_hi] += obj._frame_w
    return A.T @ (obj.frame_weights[:, None] * A)


def _lagrangian_curvature_secant(prob, b, lay, old, new, lam, tan_old, tan_new, vals_new):
    """Per interval m: (s_m, y_m) of the Hessian part Gauss-Newton drops (the residuals' and the gaps'
    second derivatives), y_m = (T_m(z+) - T_m(z))^T r(z+) + (G_m(z+) - G_m(z))^T lambda_m (Dennis and
    Martinez's structured secant), s_m = z_m+ - z_m, over the interval's columns."""
    obj = prob.objective
    a = obj.weights
    c = prob.frame_weights
    out = []
    for m in range(prob.M):
        idx = lay.cols[m]
        ok = idx >= 0
        step = np.zeros(idx.size)
        step[ok] = new[idx[ok]] - old[idx[ok]]
        err = vals_new.tips[b, m] - obj.targets[b]
        dT = tan_new["tips"][b, m] - tan_old["tips"][b, m]
        y = 2.0 * a.distance * np.einsum("f,fic,fi->c", c, dT, err)
        if m == prob.M - 1 and a.kinetic:
            dV = tan_new["end_velocity"][b] - tan_old["end_velocity"][b]
            y += a.kinetic * np.einsum("k,kic,ki->c", prob.masses[b][1:], dV[1:], vals_new.end_velocity[b, 1:])
        if m < prob.M - 1 and lam is not None:
            dG = tan_new["end"][b, m] - tan_old["end"][b, m]
            y += dG.T @ lam[m * prob.n:(m + 1) * prob.n]
        out.append((step[ok], y[ok], idx[ok]))
    return out


def _sr1_update(Bm, s, y):
    """Symmetric rank-one update of one interval's block (skipped where its denominator is tiny)."""
    r = y - Bm @ s
    den = float(r @ s)
    if abs(den) > 1e-8 * np.linalg.norm(r) * np.linalg.norm(s) and np.linalg.norm(s) > 0:
        Bm += np.outer(r, r) / den
    return Bm


class _Layout:
    """Global variable indices of one instance: states s_1..s_{M-1}, then the active controls."""

    def __init__(self, prob: ShootingProblem, b: int):
        obj = prob.objective
        self.n, self.M = prob.n, prob.M
        self.active = np.flatnonzero(obj.control_mask[b])
        self.n_states = (self.M - 1) * self.n
        Mc = obj.control_times.size
        self.size = self.n_states + Mc * self.active.size
        pos = -np.ones(prob.N + 1, dtype=np.int64)
        pos[self.active] = np.arange(self.active.size)
        self.cols = []
        for m in range(self.M):
            cs = (m - 1) * self.n + np.arange(self.n) if m > 0 else -np.ones(self.n, dtype=np.int64)
            cu = []
            for a, k in enumerate(prob.sample_index(m)):
                p = pos[prob.joints]
                cu.append(np.where(p >= 0, self.n_states + k * self.active.size + p, -1))
            self.cols.append(np.concatenate([cs, *cu]))

    def control_index(self, k, j):
        return self.n_states + k * self.active.size + j

    def pack(self, S, u):
        return np.concatenate([S[1:].ravel(), u[:, self.active].ravel()])

    def unpack(self, w, S, u):
        S = S.copy()
        u = u.copy()
        S[1:] = w[:self.n_states].reshape(self.M - 1, self.n)
        u[:, self.active] = w[self.n_states:].reshape(u.shape[0], self.active.size)
        return S, u


def _model(prob: ShootingProblem, b: int, lay: _Layout, vals, tan, gu, Wt):
    """(H dense-in-blocks as COO triplets, g, A triplets, d) of instance b's Gauss-Newton QP."""
    obj = prob.objective
    a = obj.weights
    rows_h, cols_h, data_h = [], [], []
    g = np.zeros(lay.size)
    c = prob.frame_weights
    for m in range(prob.M):
        T = tan["tips"][b, m]  # (K+1, 2, C)
        err = vals.tips[b, m] - obj.targets[b]  # (K+1, 2)
        Hm = 2.0 * a.distance * np.einsum("f,fic,fid->cd", c, T, T)
        gm = 2.0 * a.distance * np.einsum("f,fic,fi->c", c, T, err)
        if m == prob.M - 1 and a.kinetic:
            V = tan["end_velocity"][b]  # (N+1, 2, C)
            mass = prob.masses[b]
            Hm += a.kinetic * np.einsum("k,kic,kid->cd", mass[1:], V[1:], V[1:])
            gm += a.kinetic * np.einsum("k,kic,ki->c", mass[1:], V[1:], vals.end_velocity[b, 1:])
        idx = lay.cols[m]
        ok = idx >= 0
        ii = idx[ok]
        Hs = Hm[np.ix_(ok, ok)]
        rows_h.append(np.repeat(ii, ii.size))
        cols_h.append(np.tile(ii, ii.size))
        data_h.append(Hs.ravel())
        np.add.at(g, ii, gm[ok])
    # control energy: exact quadratic (inside the box); gu its gradient (Mc, N+1) at the iterate
    gu = gu[:, lay.active]
    g[lay.n_states:] += a.control * gu.ravel()
    Mc = Wt.shape[0]
    na = lay.active.size
    w_joint = obj.u_weight[b, lay.active]
    for k in range(Mc):
        for k2 in range(max(0, k - 1), min(Mc, k + 2)):
            if Wt[k, k2] == 0.0:
                continue
            rows_h.append(lay.control_index(k, np.arange(na)))
            cols_h.append(lay.control_index(k2, np.arange(na)))
            data_h.append(2.0 * a.control * Wt[k, k2] * w_joint)
    # linearized gaps: G_m dz_m - ds_{m+1} = -d_m
    rows_a, cols_a, data_a = [], [], []
    n = prob.n
    for m in range(prob.M - 1):
        G = tan["end"][b, m]  # (2N, C)
        idx = lay.cols[m]
        ok = idx >= 0
        r0 = m * n
        rows_a.append(np.repeat(r0 + np.arange(n), ok.sum()))
        cols_a.append(np.tile(idx[ok], n))
        data_a.append(G[:, ok].ravel())
        rows_a.append(r0 + np.arange(n))
        cols_a.append(m * n + np.arange(n))  # s_{m+1}'s columns
        data_a.append(-np.ones(n))
    d = vals.gaps[b].ravel()
    H = (np.concatenate(rows_h), np.concatenate(cols_h), np.concatenate(data_h))
    A = (np.concatenate(rows_a), np.concatenate(cols_a), np.concatenate(data_a)) if prob.M > 1 else None
    return H, g, A, d


def _matrices(H, A, size, n_c):
    import scipy.sparse as sp

    Hm = sp.coo_matrix((H[2], (H[0], H[1])), shape=(size, size)).tocsc()
    Am = sp.coo_matrix((A[2], (A[0], A[1])), shape=(n_c, size)).tocsc() if A is not None else None
    return Hm, Am


def _kkt_step(Hm, Am, g, d, free, damping):
    """(dz, lambda) of  min 1/2 dz^T (H + diag(damping)) dz + g^T dz  s.t.  A dz = -d,  dz = 0 off ``free``:
    one sparse (block-banded) KKT solve."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    f = np.flatnonzero(free)
    Hf = Hm[f][:, f] + sp.diags(damping[f], format="csc")
    dz = np.zeros(g.size)
    if Am is None:
        dz[f] = spla.spsolve(Hf, -g[f])
        return dz, np.zeros(0)
    Af = Am[:, f]
    K = sp.bmat([[Hf, Af.T], [Af, None]], format="csc")
    sol = spla.splu(K).solve(np.concatenate([-g[f], -d]))
    dz[f] = sol[:f.size]
    return dz, sol[f.size:]


def _stationarity(Am, g, free, scale):
    """||(g + A^T lambda)_free||_scale with the least-squares multipliers (the KKT residual of the
    transcribed problem; ``scale``: the inverse control metric on controls, 1 on states)."""
    import scipy.sparse.linalg as spla

    f = np.flatnonzero(free)
    if Am is None:
        r = g[f]
    else:
        Af = Am[:, f]
        lam = spla.splu((Af @ Af.T).tocsc()).solve(-(Af @ g[f]))
        r = g[f] + Af.T @ lam
    return float(np.sqrt(np.sum(scale[f] * r * r)))


#: Levenberg-Marquardt damping: initial mu (relative to the model's diagonal), its floor, the
#: factors on a good / poor / rejected step and the rejections per iteration before giving up.
MU_START = 1e-6
MU_MIN = 1e-10
MU_MAX = 1e10
MAX_REJECTIONS = 12


def solve_multiple_shooting(prob: ShootingProblem, u0, *, max_iterations: int = MAX_ITERATIONS, gtol: float = GTOL,
                            gap_tol: float = GAP_TOL, callback=None, S0=None, secant: bool = True) -> ShootingResult:
    """Minimize J over (S, u) subject to closed gaps, from the control u0 (B, Mc, N+1) (interval
    states from its single-shooting rollout unless ``S0`` is given).

    The globalization is a Levenberg-Marquardt trust region on the l1 merit
    phi = J + nu ||d||_1: the step solves the damped QP (H + mu D) with D = diag(H) + 1e-8 max diag(H)
    (Marquardt's scaling: the states' and controls' units differ), is accepted when the merit's
    actual decrease is a fair fraction of the model's predicted one (rho > 1e-4), and mu
    shrinks after good steps (rho > 0.75) and grows after poor or rejected ones; a rejected step is
    re-solved with a larger mu without a new linearization (one batched rollout per trial)."""
    t_start = time.perf_counter()
    obj = prob.objective
    u = obj.check_control(u0).copy()
    B = prob.B
    upper = np.where(np.isfinite(obj.u_bound), obj.u_bound * (1.0 - 1e-12), np.inf)
    lower = -obj.u_bound
    u = np.clip(u, lower[:, None, None], upper[:, None, None]) * obj.control_mask[:, None, :]
    S = prob.interval_states(u) if S0 is None else np.array(S0, dtype=np.float64)
    Wt = _control_hessian_time(obj)
    metric = obj.metric()
    layouts = [_Layout(prob, b) for b in range(B)]
    mu = np.full(B, MU_START)
    nu = np.zeros(B)
    res0 = np.full(B, np.nan)
    res = np.full(B, np.inf)
    active = np.ones(B, dtype=bool)
    reason = ["max_iterations"] * B
    iterations = np.zeros(B, dtype=int)
    log = []
    vals = None
    blocks = [[None] * prob.M for _ in range(B)]  # the secant blocks, per instance and interval
    last = [None] * B  # (packed variables, lambda, tangents) of the last accepted step
    for it in range(max_iterations + 1):
        vals, tan = prob.linearize(S, u)
        J = prob.total(vals, u)
        _, _, gu_all = obj.control_energy(u)
        gaps = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
        l1 = np.sum(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
        models = [None] * B
        for b in np.flatnonzero(active):
            lay = layouts[b]
            H, g, A, d = _model(prob, b, lay, vals, tan, gu_all[b], Wt)
            w = lay.pack(S[b], u[b])
            if secant and last[b] is not None:
                w_old, lam_old, tan_old = last[b]
                pieces = _lagrangian_curvature_secant(prob, b, lay, w_old, w, lam_old, tan_old, tan, vals)
                for m, (sm, ym, ii) in enumerate(pieces):
                    if blocks[b][m] is None:
                        blocks[b][m] = np.zeros((ii.size, ii.size))
                    blocks[b][m] = _sr1_update(blocks[b][m], sm, ym)
            if secant:
                for m in range(prob.M):
                    if blocks[b][m] is not None:
                        ii = lay.cols[m][lay.cols[m] >= 0]
                        H = (np.concatenate([H[0], np.repeat(ii, ii.size)]), np.concatenate([H[1], np.tile(ii, ii.size)]),
                             np.concatenate([H[2], blocks[b][m].ravel()]))
            Hm, Am = _matrices(H, A, lay.size, d.size)
            w = lay.pack(S[b], u[b])
            at_lo = np.zeros(lay.size, bool)
            at_hi = np.zeros(lay.size, bool)
            at_lo[lay.n_states:] = w[lay.n_states:] <= lower[b]
            at_hi[lay.n_states:] = w[lay.n_states:] >= upper[b]
            free = ~((at_lo & (g > 0)) | (at_hi & (g < 0)))
            scale = np.ones(lay.size)
            scale[lay.n_states:] = 1.0 / metric[b][:, lay.active].ravel()
            stat = _stationarity(Am, g, free, scale)
            if it == 0:
                res0[b] = max(stat, 1e-300)
            res[b] = stat / res0[b]
            if res[b] <= gtol and gaps[b] <= gap_tol:
                active[b], reason[b] = False, "converged"
                continue
            diag = np.abs(Hm.diagonal())
            D = diag + 1e-8 * max(float(diag.max()), 1e-300)
            models[b] = (lay, Hm, Am, g, d, w, free, D)
        a = obj.weights
        _, int_ju, _ = obj.control_energy(u)
        log.append({"iteration": it, "J": J.tolist(),
                    "int_Jq": (vals.tracking.sum(axis=1) / a.distance if a.distance else 0.0 * J).tolist(),
                    "int_Ju": int_ju.tolist(), "Jv_final": vals.kinetic.tolist(), "max_gap": gaps.tolist(),
                    "stationarity": res.tolist(), "mu": mu.tolist()})
        if callback:
            callback(log[-1])
        if not active.any() or it == max_iterations:
            break
        pending = np.array([m is not None for m in models])
        merit0 = J + nu * l1
        S_new, u_new = S.copy(), u.copy()
        for _ in range(MAX_REJECTIONS):
            trials = {}
            lams = {}
            S_try, u_try = S.copy(), u.copy()
            for b in np.flatnonzero(pending):
                lay, Hm, Am, g, d, w, free, D = models[b]
                dz, lam = _kkt_step(Hm, Am, g, d, free, mu[b] * D)
                nu[b] = max(nu[b], 2.0 * float(np.max(np.abs(lam), initial=0.0)))
                Sb, ub = lay.unpack(w + dz, S[b], u[b])
                ub = np.clip(ub, lower[b], upper[b]) * obj.control_mask[b]
                step = lay.pack(Sb, ub) - w  # the step after the box's projection
                lin_gap = np.sum(np.abs(d + Am @ step)) if Am is not None else 0.0
                pred = -(g @ step + 0.5 * step @ (Hm @ step)) + nu[b] * (np.sum(np.abs(d)) - lin_gap)
                trials[b] = pred
                lams[b] = lam
                S_try[b], u_try[b] = Sb, ub
            merit0 = J + nu * l1
            tv = prob.calc(S_try, u_try, allow_divergence=True)
            Jt = prob.total(tv, u_try)
            merit = Jt + nu * (np.sum(np.abs(tv.gaps), axis=(1, 2)) if prob.M > 1 else 0.0)
            if prob.M > 1:
                # second-order correction (Maratos): the trial's gaps closed along the linearized state recursion
                S_soc = S_try.copy()
                for b in trials:
                    ds = np.zeros(prob.n)
                    for m in range(prob.M - 1):
                        ds = tv.gaps[b, m] + tan["end"][b, m][:, :prob.n] @ ds
                        S_soc[b, m + 1] += ds
                tc = prob.calc(S_soc, u_try, allow_divergence=True)
                Jc = prob.total(tc, u_try)
                merit_c = Jc + nu * np.sum(np.abs(tc.gaps), axis=(1, 2))
                better = np.isfinite(merit_c) & ~(merit_c >= merit)
                S_try = np.where(better[:, None, None], S_soc, S_try)
                merit = np.where(better, merit_c, merit)
                Jt = np.where(better, Jc, Jt)
                tv_gaps = np.where(better[:, None, None], tc.gaps, tv.gaps)
            else:
                tv_gaps = tv.gaps
            for b, pred in trials.items():
                actual = merit0[b] - merit[b]
                rho = actual / pred if pred > 0 else -np.inf
                if np.isfinite(merit[b]) and rho > 1e-4:
                    pending[b] = False
                    S_new[b], u_new[b] = S_try[b], u_try[b]
                    last[b] = (models[b][5], lams[b], tan)
                    mu[b] = max(mu[b] * max(0.1, 1.0 - (2.0 * rho - 1.0) ** 3), MU_MIN)  # Nielsen (1999)
                else:
                    mu[b] = mu[b] * 2.0
                    if mu[b] > MU_MAX:
                        pending[b], active[b], reason[b] = False, False, "no_decrease"
            if not pending.any():
                break
        for b in range(B):
            if models[b] is not None:
                iterations[b] += 1
        S, u = S_new, u_new
    max_gap = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
    return ShootingResult(u=u, S=S, J=prob.total(vals, u), max_gap=max_gap, stationarity=res, iterations=iterations,
                          converged=np.array([r == "converged" for r in reason]), reason=reason, log=log,
                          seconds=time.perf_counter() - t_start)
