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
3. the step: the equality-constrained QP  min 1/2 dz^T (H + mu D) dz + g^T dz,  A dz = -d, solved as
   one sparse (block-banded) KKT system, with the controls on their bound whose gradient points
   outward held fixed (a projected Newton step, Bertsekas 1982). D is the controls' L2(s, t)
   metric (the one optimize_control measures stationarity in), scaled to the model's control
   diagonal, and ~0 on the states (the gap constraints fix them);
4. the trial, the controls projected on the box, and up to ``SOC_STEPS`` second-order corrections
   (Maratos): the trial's gaps closed along the linearized state recursion
   ds_{m+1} = c_m + G_m ds_m, a chord iteration in the states with the controls fixed (its k-th
   pass closes the first k gaps exactly);
5. Levenberg-Marquardt on the l1 merit phi = J + nu ||d||_1 (nu >= 2 ||lambda||_inf): accepted when
   the merit's actual decrease is more than 1e-4 of the model's prediction, mu adapted by the ratio
   (Nielsen 1999), doubled on a rejection and the QP re-solved without a new linearization.

It stops when the largest gap is at most ``gap_tol`` and the QP's Lagrangian stationarity
||g + A^T lambda|| (free variables, least-squares multipliers, in the controls' metric) is at most
``gtol`` relative to the first iteration's.

Measured (benchmarks/multiple_shooting.md, its design table): on the small a_v = 1 problem
(N = 6, T = 0.1, from u = 0) this converges in 60 iterations; with Marquardt's damping
D = diag(H) in place of the metric it does not in 300; with one correction per trial in place of
SOC_STEPS it needs 199 (with a structured SR1 secant for the dropped second derivatives, 114). On
Test 2 at N = 10, T = 0.2, nu = 0 (J after 60 iterations: 92.7 here, L-BFGS 91.5): 291 with
Marquardt's damping, 115 with the secant, 164-216 with a filter or an open-loop rollout of each
trial in place of the corrections. Exact interval Hessians (second differences) lower J faster per
iteration but not per second.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from warp_softarm.control.shooting import ShootingProblem

GAP_TOL = 1e-8
GTOL = 1e-3
MAX_ITERATIONS = 50
#: Second-order corrections per trial (each one batched rollout of the intervals, no tangents).
SOC_STEPS = 4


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


#: Levenberg-Marquardt damping: initial mu (relative to the model's control diagonal), its floor
#: and ceiling, and the rejected trials per iteration before an instance stops.
MU_START = 1e-6
MU_MIN = 1e-10
MU_MAX = 1e10
MAX_REJECTIONS = 40


def solve_multiple_shooting(prob: ShootingProblem, u0, *, max_iterations: int = MAX_ITERATIONS, gtol: float = GTOL,
                            gap_tol: float = GAP_TOL, callback=None, S0=None) -> ShootingResult:
    """Minimize J over (S, u) subject to closed gaps, from the control u0 (B, Mc, N+1) (interval
    states from its single-shooting rollout unless ``S0`` is given); the module docstring has the
    method. Instances are independent: each has its own damping, merit and stop, and every
    rollout (linearizations, trials, corrections) runs all of them in one batch."""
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
    a = obj.weights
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
    for it in range(max_iterations + 1):
        vals, tan = prob.linearize(S, u)
        J = prob.total(vals, u)
        _, int_ju, gu_all = obj.control_energy(u)
        gaps = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
        models = [None] * B
        for b in np.flatnonzero(active):
            lay = layouts[b]
            H, g, A, d = _model(prob, b, lay, vals, tan, gu_all[b], Wt)
            Hm, Am = _matrices(H, A, lay.size, d.size)
            w = lay.pack(S[b], u[b])
            at_lo = np.zeros(lay.size, bool)
            at_hi = np.zeros(lay.size, bool)
            at_lo[lay.n_states:] = w[lay.n_states:] <= lower[b]
            at_hi[lay.n_states:] = w[lay.n_states:] >= upper[b]
            free = ~((at_lo & (g > 0)) | (at_hi & (g < 0)))
            metric_u = metric[b][:, lay.active].ravel()
            scale = np.ones(lay.size)
            scale[lay.n_states:] = 1.0 / metric_u
            stat = _stationarity(Am, g, free, scale)
            if it == 0:
                res0[b] = max(stat, 1e-300)
            res[b] = stat / res0[b]
            if res[b] <= gtol and gaps[b] <= gap_tol:
                active[b], reason[b] = False, "converged"
                continue
            diag = np.abs(Hm.diagonal())[lay.n_states:]
            D = np.full(lay.size, 1e-12)
            D[lay.n_states:] = metric_u * max(float(np.median(diag / metric_u)), 1e-300)
            models[b] = (lay, Hm, Am, g, d, w, free, D)
        log.append({"iteration": it, "J": J.tolist(),
                    "int_Jq": (vals.tracking.sum(axis=1) / a.distance if a.distance else 0.0 * J).tolist(),
                    "int_Ju": int_ju.tolist(), "Jv_final": vals.kinetic.tolist(), "max_gap": gaps.tolist(),
                    "stationarity": res.tolist(), "mu": mu.tolist()})
        if callback:
            callback(log[-1])
        if not active.any() or it == max_iterations:
            break
        S, u = _levenberg_marquardt_step(prob, models, S, u, J, vals, tan, mu, nu, lower, upper, active, reason)
        iterations += np.array([m is not None for m in models])
    max_gap = np.max(np.abs(vals.gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(B)
    return ShootingResult(u=u, S=S, J=prob.total(vals, u), max_gap=max_gap, stationarity=res, iterations=iterations,
                          converged=np.array([r == "converged" for r in reason]), reason=reason, log=log,
                          seconds=time.perf_counter() - t_start)


def _gap_l1(prob, gaps) -> np.ndarray:
    return np.sum(np.abs(gaps), axis=(1, 2)) if prob.M > 1 else np.zeros(gaps.shape[0])


def _levenberg_marquardt_step(prob, models, S, u, J, vals, tan, mu, nu, lower, upper, active, reason):
    """One accepted step per instance with a model: up to MAX_REJECTIONS trials, mu doubled after each
    rejection (past MU_MAX the instance stops, "no_decrease"). Updates mu, nu, active and reason in place."""
    obj = prob.objective
    pending = np.array([m is not None for m in models])
    S_new, u_new = S.copy(), u.copy()
    merit0 = None
    for _ in range(MAX_REJECTIONS):
        pred = {}
        S_try, u_try = S.copy(), u.copy()
        for b in np.flatnonzero(pending):
            lay, Hm, Am, g, d, w, free, D = models[b]
            dz, lam = _kkt_step(Hm, Am, g, d, free, mu[b] * D)
            nu[b] = max(nu[b], 2.0 * float(np.max(np.abs(lam), initial=0.0)))
            Sb, ub = lay.unpack(w + dz, S[b], u[b])
            ub = np.clip(ub, lower[b], upper[b]) * obj.control_mask[b]
            step = lay.pack(Sb, ub) - w  # the step after the box's projection
            lin_gap = np.sum(np.abs(d + Am @ step)) if Am is not None else 0.0
            pred[b] = -(g @ step + 0.5 * step @ (Hm @ step)) + nu[b] * (np.sum(np.abs(d)) - lin_gap)
            S_try[b], u_try[b] = Sb, ub
        merit0 = J + nu * _gap_l1(prob, vals.gaps)
        tv = prob.calc(S_try, u_try, allow_divergence=True)
        J_try = prob.total(tv, u_try)
        merit = J_try + nu * _gap_l1(prob, tv.gaps)
        gaps_try = tv.gaps
        for _soc in range(SOC_STEPS if prob.M > 1 else 0):
            S_soc = S_try.copy()
            for b in pred:
                ds = np.zeros(prob.n)
                for m in range(prob.M - 1):
                    ds = gaps_try[b, m] + tan["end"][b, m][:, :prob.n] @ ds
                    S_soc[b, m + 1] += ds
            tc = prob.calc(S_soc, u_try, allow_divergence=True)
            J_soc = prob.total(tc, u_try)
            merit_soc = J_soc + nu * _gap_l1(prob, tc.gaps)
            better = np.isfinite(merit_soc) & (merit_soc < merit) & pending
            if not better.any():
                break
            S_try[better], merit[better], gaps_try[better] = S_soc[better], merit_soc[better], tc.gaps[better]
        for b, p in pred.items():
            rho = (merit0[b] - merit[b]) / p if p > 0 else -np.inf
            if np.isfinite(merit[b]) and rho > 1e-4:
                pending[b] = False
                S_new[b], u_new[b] = S_try[b], u_try[b]
                mu[b] = max(mu[b] * max(0.1, 1.0 - (2.0 * rho - 1.0) ** 3), MU_MIN)  # Nielsen (1999)
            else:
                mu[b] *= 2.0
                if mu[b] > MU_MAX:
                    pending[b], active[b], reason[b] = False, False, "no_decrease"
        if not pending.any():
            break
    return S_new, u_new  # still pending: the next iteration re-linearizes there with the larger mu
