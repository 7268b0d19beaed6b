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


def _model(prob: ShootingProblem, b: int, lay: _Layout, vals, tan, u, Wt):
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
    # control energy: exact quadratic (inside the box)
    _, _, gu = obj.control_energy(u[None].repeat(obj.batch, 0) if u.ndim == 2 else u)
    gu = gu[b][:, lay.active]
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


def _kkt_step(H, g, A, d, size, free, mu):
    """(dz, lambda, the Lagrangian's gradient g + A^T lambda on ``free``) of min 1/2 dz^T (H + mu I) dz + g^T dz s.t. A dz = -d, dz = 0 off ``free``."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    Hm = sp.coo_matrix((H[2], (H[0], H[1])), shape=(size, size)).tocsc()
    f = np.flatnonzero(free)
    Hf = Hm[f][:, f] + mu * sp.identity(f.size, format="csc")
    if A is None:
        dz = np.zeros(size)
        dz[f] = spla.spsolve(Hf, -g[f])
        return dz, np.zeros(0), g * free
    n_c = d.size
    Am = sp.coo_matrix((A[2], (A[0], A[1])), shape=(n_c, size)).tocsc()
    Af = Am[:, f]
    K = sp.bmat([[Hf, Af.T], [Af, None]], format="csc")
    rhs = np.concatenate([-g[f], -d])
    sol = spla.splu(K).solve(rhs)
    dz = np.zeros(size)
    dz[f] = sol[:f.size]
    lam = sol[f.size:]
    return dz, lam, (g + Am.T @ lam) * free


def solve_multiple_shooting(prob: ShootingProblem, u0, *, max_iterations: int = MAX_ITERATIONS, gtol: float = GTOL,
                            gap_tol: float = GAP_TOL, callback=None, S0=None) -> ShootingResult:
    """Minimize J over (S, u) subject to closed gaps, from the control u0 (B, Mc, N+1) (interval
    states from its single-shooting rollout unless ``S0`` is given)."""
    t_start = time.perf_counter()
    obj = prob.objective
    u = obj.check_control(u0).copy()
    B = prob.B
    upper = np.where(np.isfinite(obj.u_bound), obj.u_bound - 1e-12, np.inf)
    lower = -obj.u_bound
    u = np.clip(u, lower[:, None, None], upper[:, None, None]) * obj.control_mask[:, None, :]
    S = prob.interval_states(u) if S0 is None else np.array(S0, dtype=np.float64)
    Wt = _control_hessian_time(obj)
    layouts = [_Layout(prob, b) for b in range(B)]
    mu = np.full(B, 1e-8)
    nu = np.zeros(B)
    res0 = np.full(B, np.nan)
    res = np.full(B, np.inf)
    active = np.ones(B, dtype=bool)
    reason = ["max_iterations"] * B
    iterations = np.zeros(B, dtype=int)
    log = []
    vals = None
    for it in range(max_iterations + 1):
        vals, tan = prob.linearize(S, u)
        J = prob.total(vals, u)
        gaps = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
        steps = []
        for b in range(B):
            lay = layouts[b]
            if not active[b]:
                steps.append(None)
                continue
            H, g, A, d = _model(prob, b, lay, vals, tan, u, Wt)
            w = lay.pack(S[b], u[b])
            x_u = w[lay.n_states:]
            lo = lower[b]
            hi = upper[b]
            at_lo = np.zeros(lay.size, bool)
            at_hi = np.zeros(lay.size, bool)
            at_lo[lay.n_states:] = x_u <= lo
            at_hi[lay.n_states:] = x_u >= hi
            free = ~((at_lo & (g > 0)) | (at_hi & (g < 0)))
            dz, lam, r_l = _kkt_step(H, g, A, d, lay.size, free, mu[b])
            stat = float(np.linalg.norm(r_l))
            if it == 0:
                res0[b] = max(stat, 1e-300)
            res[b] = stat / res0[b]
            nu[b] = max(nu[b], 2.0 * float(np.max(np.abs(lam), initial=0.0)))
            if res[b] <= gtol and gaps[b] <= gap_tol:
                active[b], reason[b] = False, "converged"
                steps.append(None)
                continue
            if it == max_iterations:
                steps.append(None)
                continue
            slope = float(g @ dz) - nu[b] * float(np.sum(np.abs(d)))
            steps.append((lay, w, dz, slope))
        log.append({"iteration": it, "J": J.tolist(), "max_gap": gaps.tolist(), "stationarity": res.tolist(),
                    "mu": mu.tolist()})
        if callback:
            callback(log[-1])
        if not active.any() or it == max_iterations:
            break
        # line search on the merit, all instances' trials in one batched rollout per backtrack
        merit0 = J + nu * (np.sum(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else 0.0)
        alpha = np.where([s is not None for s in steps], 1.0, 0.0)
        accepted = np.zeros(B, dtype=bool)
        S_new, u_new = S.copy(), u.copy()
        for bt in range(MAX_BACKTRACKS):
            S_try, u_try = S.copy(), u.copy()
            for b, st in enumerate(steps):
                if st is None or accepted[b]:
                    continue
                lay, w, dz, _ = st
                Sb, ub = lay.unpack(w + alpha[b] * dz, S[b], u[b])
                S_try[b], u_try[b] = Sb, np.clip(ub, lower[b], upper[b]) * obj.control_mask[b]
            tv = prob.calc(S_try, u_try, allow_divergence=True)
            Jt = prob.total(tv, u_try)
            merit = Jt + nu * (np.sum(np.abs(tv.gaps), axis=(1, 2)) if prob.M > 1 else 0.0)
            for b, st in enumerate(steps):
                if st is None or accepted[b]:
                    continue
                if np.isfinite(merit[b]) and merit[b] <= merit0[b] + ARMIJO * alpha[b] * min(st[3], 0.0):
                    accepted[b] = True
                    S_new[b], u_new[b] = S_try[b], u_try[b]
                else:
                    alpha[b] *= BACKTRACK
            if all(accepted[b] or steps[b] is None for b in range(B)):
                break
        for b, st in enumerate(steps):
            if st is None:
                continue
            iterations[b] += 1
            if not accepted[b]:
                mu[b] = max(mu[b] * 100.0, 1e-6)  # no decrease: damp harder next time
                if mu[b] > 1e12:
                    active[b], reason[b] = False, "line_search_failed"
            elif alpha[b] == 1.0:
                mu[b] = max(mu[b] / 10.0, 1e-12)
            else:
                mu[b] = mu[b] * 4.0
        S, u = S_new, u_new
    max_gap = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
    return ShootingResult(u=u, S=S, J=prob.total(vals, u), max_gap=max_gap, stationarity=res, iterations=iterations,
                          converged=np.array([r == "converged" for r in reason]), reason=reason, log=log,
                          seconds=time.perf_counter() - t_start)
