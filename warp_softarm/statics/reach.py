"""Static optimal reachability (paper Sec. 3.1, eq. js), batched in Warp kernels.

    minimize  J(u) = 1/2 int_{[0,1]\\I} u^2 ds + 1/(2 tau) |q(1) - q*|^2   subject to |u| <= 1

on the discrete equilibrium of docs/conventions.md section 1 (the same relation the dynamics settles
on at the same N). The integral is the trapezoid rule on the joints (``ArmParams.control_weights``).
B instances (targets, deactivation sets, parameters) times ``n_starts`` starts are solved by
one thread per (instance, start), each running a projected Newton method with an O(N)
structured exact Hessian (see :mod:`warp_softarm.statics.kernels.reach`), one launch per
tau-continuation stage; between stages hopeless starts are abandoned per instance (ABANDON_*).
The best local minimum of the starts that ran to the end is returned; its KKT residual and
convergence flag are reported per instance, never hidden.

Shapes: B instances, N links; joints k = 0..N. Every array is NumPy float64 unless noted.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence, Union

import numpy as np

from warp_softarm.model.equilibrium import equilibrium_turning_angles, positions_from_turning_angles, signed_curvature
from warp_softarm.errors import InputError
from warp_softarm.model.params import ArmParams
from warp_softarm.model.solution import Solution

#: status of an abandoned start (statics/kernels/common.STATUS_ABANDONED)
STATUS_ABANDONED = 3
#: Bound used for "no bound" (curvature bound dropped); u never gets near it.
UNBOUNDED = 1.0e30
#: Deterministic start family: u = 0, u = +START_LEVEL, u = -START_LEVEL, then seeded random
#: affine profiles a + b (s - 1/2), a, b ~ U(-1, 1) (shared by every instance of a batch, so an
#: instance's result does not depend on the batch it is solved in).
#: (start_controls; grasp uses it as is, reach replaces slots 1-3 per instance: reach_starts.)
START_LEVEL = 0.5
#: Reach starts 1, 2, 3 are target-aware (closed form, no solve): the affine profiles
#: a + b (s - 1/2) on the WARM_GRID x WARM_GRID grid of (a, b) in [-1, 1]^2 with the least cost of
#: the first continuation stage (tau = REACH_TAU_START) for the instance's target, over a >=
#: WARM_CURL (curling one way; replaces u = +START_LEVEL), a <= -WARM_CURL (the other way;
#: replaces -START_LEVEL) and the whole grid (replaces the first random profile). They reach the
#: same basins as the constant starts in about half the first-stage iterations
#: (docs/statics.md). Slots 4... keep the seeded random profiles of start_controls.
WARM_GRID = 9
WARM_CURL = 0.25
#: Hopeless starts: after each intermediate continuation stage, a start whose stage cost exceeds
#: ABANDON_RATIO x the best stage cost of its instance's starts + ABANDON_MARGIN is abandoned.
ABANDON_RATIO = 2.0
ABANDON_MARGIN = 1.0e-2
#: ... and a start whose controls are within ABANDON_SAME_POINT (max norm) of an earlier running
#: start's at the end of a stage is abandoned too (it has joined that start's path).
ABANDON_SAME_POINT = 1.0e-2
#: First tau-continuation stage of the reach solver (then /10 per stage down to tau). At tau = 1
#: the problem is nearly quadratic (the distance term is as weak as the control cost) and Newton
#: converges in a few iterations; starting at 0.1 spent ~half the iterations in a slow global
#: phase (docs/statics.md, "First continuation stage").
REACH_TAU_START = 1.0
#: KKT tolerance of that first stage only (later intermediate stages: STAGE_TOL = 1e-3 of
#: statics/kernels/common; the final stage: tol). Its point only warm-starts the next stage.
REACH_FIRST_STAGE_TOL = 1.0e-2
#: Instances solved per launch group (one shared scratch of REACH_CHUNK x n_starts threads).
REACH_CHUNK = 1024
#: Largest scratch of one launch group of the static solvers (bytes; a group is at least one
#: instance): bounds the memory at any batch size (the grasp's dense Hessians are 16 N^2 bytes a thread).
STATIC_SCRATCH_BYTES = 256 * 2**20
#: State carried per thread between stage launches (statics/kernels/common SF_*, ST_*).
N_STATE_F = 5
N_STATE_I = 3

ParamsLike = Union[ArmParams, Sequence[ArmParams]]


@dataclasses.dataclass(kw_only=True)
class StaticSolution(Solution):
    """The fields every static solution has (ReachSolution documents them; GraspSolution adds its own).

    A :class:`warp_softarm.model.solution.Solution`: ``len``, ``converged`` (the KKT residual <= tol
    at the returned start), ``to_dict()`` / ``to_dataframe()`` (cost, control_cost, distance_cost,
    reach_error, kkt_residual, converged, iterations, best_start, starts_abandoned, the tip,
    max_abs_kappa, ...), ``row(i)``, ``take(rows)``; every array is batch-first.
    """

    _shared = frozenset({"s", "n_starts", "nodes", "mesh_levels"})
    _batch_field = "cost"

    u: np.ndarray
    theta: np.ndarray
    q: np.ndarray
    kappa: np.ndarray
    tip: np.ndarray
    cost: np.ndarray
    control_cost: np.ndarray
    distance_cost: np.ndarray
    reach_error: np.ndarray
    kkt_residual: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    best_start: np.ndarray
    n_starts: int
    nodes: int
    start_costs: np.ndarray
    start_converged: np.ndarray
    s: np.ndarray
    omega_bar: np.ndarray
    controlled: np.ndarray
    start_abandoned: np.ndarray = None
    starts_abandoned: np.ndarray = None
    start_iterations: np.ndarray = None

    def _derived_scalars(self) -> dict:
        out = {"tip_x": self.tip[:, 0], "tip_y": self.tip[:, 1],
               "max_abs_kappa": np.max(np.abs(self.kappa), axis=1)}
        target = getattr(self, "target", None)
        if target is not None:
            out.update(target_x=target[:, 0], target_y=target[:, 1])
        return out

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Every array attribute (for arrays.npz; one row per instance)."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    def summary(self, i: int = 0) -> dict:
        """The docs/conventions.md section 4 result.json scalars of instance i."""
        return solution_summary(self, i)


@dataclasses.dataclass(kw_only=True)
class ReachSolution(StaticSolution):
    """Best local minimizer per instance.

    Attributes:
        u: optimal controls, (B, N+1); 0 where mu = 0 and at the tip joint.
        theta: equilibrium turning angles, (B, N+1).
        q: joint positions, (B, N+1, 2), arm length 1.
        kappa: discrete signed curvature theta/l, (B, N+1).
        tip: q_N, (B, 2).
        cost, control_cost, distance_cost: J, 1/2 int u^2, |q_N - q*|^2/(2 tau); (B,).
        reach_error: |q_N - q*|, (B,).
        kkt_residual: max_k |u_k - P(u_k - g_k/w_k)| (scaled projected gradient), (B,).
        converged: kkt_residual <= tol at the returned start, (B,) bool.
        iterations: Newton iterations of the returned start, (B,) int.
        best_start: index of the returned start, (B,) int.
        n_starts: starts per instance.
        nodes: N.
        start_costs: the local minimum reached from every start that ran to the end; for an
            abandoned start, the cost J (final tau) of its point at abandonment, (B, n_starts).
        start_converged: convergence of every start, (B, n_starts) bool (False if abandoned).
        s: joint arclengths, (N+1,).
        omega_bar: curvature gain, (B, N+1) (rows repeat when params are shared).
        controlled: mu > 0 mask, (B, N+1) bool.
        target: (B, 2).
        start_abandoned: starts stopped after a continuation stage (see ABANDON_RATIO,
            ABANDON_SAME_POINT), (B, n_starts) bool; never the returned one.
        starts_abandoned: how many per instance, (B,) int.
        start_iterations: Newton iterations of every start (to abandonment), (B, n_starts) int.
    """

    target: np.ndarray


def solution_summary(sol, i: int = 0, **extra) -> dict:
    """result.json scalars of instance i of a Reach/GraspSolution; ``extra`` keys follow max_abs_kappa."""
    out = {
        "cost": float(sol.cost[i]),
        "control_cost": float(sol.control_cost[i]),
        "distance_cost": float(sol.distance_cost[i]),
        "tip": [float(x) for x in sol.tip[i]],
        "reach_error": float(sol.reach_error[i]),
        "max_abs_kappa": float(np.max(np.abs(sol.kappa[i]))),
    }
    out.update(extra)
    out.update({
        "converged": bool(sol.converged[i]),
        "kkt_residual": float(sol.kkt_residual[i]),
        "iterations": int(sol.iterations[i]),
        "n_starts": int(sol.n_starts),
        "nodes": int(sol.nodes),
    })
    return out


# ----------------------------------------------------------------------------------------------
# inputs


def as_params_list(params: ParamsLike, batch: int, field: str = "params") -> list[ArmParams]:
    """One ArmParams per instance (a shared one is repeated); all need the same N."""
    if isinstance(params, ArmParams):
        return [params]
    plist = list(params)
    if not plist or not all(isinstance(p, ArmParams) for p in plist):
        raise InputError(field, type(params).__name__, "expected an ArmParams or a list of ArmParams")
    if len(plist) not in (1, batch):
        raise InputError(field, len(plist), f"expected 1 or B = {batch} parameter sets")
    if len({p.nodes for p in plist}) != 1:
        raise InputError(field + ".nodes", sorted({p.nodes for p in plist}), "all instances need the same N")
    return plist


def as_targets(targets, field: str = "targets") -> np.ndarray:
    """Targets as a (B, 2) float64 array (a single (2,) target gives B = 1)."""
    try:
        arr = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, targets, "expected numbers") from None
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise InputError(field, arr.shape, "expected shape (2,) or (B, 2)")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, targets, "targets must be finite")
    return arr


def check_positive(value, field: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(field, value, "expected a number") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(field, value, "must be a finite number > 0")
    return v


def model_arrays(plist: list[ArmParams]) -> dict[str, np.ndarray]:
    """Per-instance model rows (leading dim 1 or B): gain, alpha, weight, lower, upper."""
    weight = np.stack([p.control_weights for p in plist])
    weight[:, -1] = 0.0  # theta_N = 0: the tip joint's control has no effect (docs/conventions.md 1)
    gain = np.stack([p.control_gain for p in plist])
    gain = np.where(weight > 0, gain, 0.0)
    alpha = np.stack([p.alpha for p in plist])
    lower = np.array([-1.0 if p.curvature_bound else -UNBOUNDED for p in plist])
    upper = -lower
    return {"gain": gain, "alpha": alpha, "weight": weight, "lower": lower, "upper": upper}


def start_controls(nodes: int, n_starts: int, seed: int) -> np.ndarray:
    """The (n_starts, N+1) start family (see START_LEVEL); deterministic for a seed."""
    if isinstance(n_starts, bool) or not isinstance(n_starts, (int, np.integer)) or n_starts < 1:
        raise InputError("n_starts", n_starts, "expected an integer >= 1")
    s = np.linspace(0.0, 1.0, nodes + 1)
    fixed = [np.zeros_like(s), np.full_like(s, START_LEVEL), np.full_like(s, -START_LEVEL)]
    starts = fixed[:n_starts]
    rng = np.random.default_rng(int(seed))
    for _ in range(n_starts - len(starts)):
        a, b = rng.uniform(-1.0, 1.0, size=2)
        starts.append(np.clip(a + b * (s - 0.5), -1.0, 1.0))
    return np.stack(starts)


def warm_profiles(grid: int = None) -> tuple[np.ndarray, np.ndarray]:
    """The (a, b) grid of the target-aware starts: a, b each (grid^2,), a-major."""
    g = np.linspace(-1.0, 1.0, WARM_GRID if grid is None else grid)
    a, b = np.meshgrid(g, g, indexing="ij")
    return a.ravel(), b.ravel()


def reach_starts(plist: list[ArmParams], tgt: np.ndarray, n_starts: int, seed: int, tau: float) -> np.ndarray:
    """Per instance the reach start family, (B, n_starts, N+1): start_controls with slots 1, 2, 3
    replaced by the target-aware affine profiles (WARM_GRID; an instance's starts depend on its own
    target and parameters only). Profiles are scored on the discrete equilibrium like the kernel:
    1/2 sum w u^2 + |q_N - q*|^2 / (2 max(tau, REACH_TAU_START))."""
    base = start_controls(plist[0].nodes, n_starts, seed)
    b = tgt.shape[0]
    out = np.repeat(base[None], b, axis=0)
    if n_starts < 2:
        return out
    n = plist[0].nodes
    m = model_arrays([plist[0]] if all(p is plist[0] for p in plist) else plist)
    s = np.linspace(0.0, 1.0, n + 1)
    a, bb = warm_profiles()
    prof = np.clip(a[:, None] + bb[:, None] * (s[None, :] - 0.5), -1.0, 1.0)  # (K, N+1)
    # a-major grid: each slot's profiles are one contiguous range of columns
    curl_pos, curl_neg = np.flatnonzero(a >= WARM_CURL), np.flatnonzero(a <= -WARM_CURL)
    slots = [(1, (curl_pos[0], curl_pos[-1] + 1)), (2, (curl_neg[0], curl_neg[-1] + 1)), (3, (0, len(a)))]
    assert len(curl_pos) == curl_pos[-1] + 1 - curl_pos[0] and len(curl_neg) == curl_neg[-1] + 1 - curl_neg[0]
    slots = slots[:n_starts - 1]
    inv_tau = 1.0 / max(tau, REACH_TAU_START)
    rows = np.hstack([m["gain"], m["alpha"], m["weight"]])
    if rows.shape[0] == 1:
        keys, inverse = rows, np.zeros(b, dtype=int)
    else:
        keys, inverse = np.unique(rows, axis=0, return_inverse=True)
        inverse = inverse.ravel()
    for gi in range(keys.shape[0]):
        g, al, w = keys[gi, :n + 1], keys[gi, n + 1:2 * n + 2], keys[gi, 2 * n + 2:]
        u = np.where(w > 0, prof, 0.0)
        theta = np.where(w > 0, np.arcsin(g * np.sin(al * u)), 0.0)
        phi = -0.5 * np.pi + np.cumsum(theta[:, :-1], axis=1)
        tip = (1.0 / n) * np.stack([np.cos(phi).sum(axis=1), np.sin(phi).sum(axis=1)], axis=1)  # (K, 2)
        control = 0.5 * (w * u * u).sum(axis=1)
        # cost - |q*|^2 / (2 tau) = control + (|tip|^2 / 2 - q* . tip) / tau, (instances, K)
        const = control + 0.5 * inv_tau * (tip * tip).sum(axis=1)
        members = np.flatnonzero(inverse == gi) if keys.shape[0] > 1 else np.arange(b)
        for c0 in range(0, len(members), 1024):
            idx = members[c0:c0 + 1024]
            t = tgt[idx]
            cost = const[None, :] - inv_tau * (t[:, 0:1] * tip[None, :, 0] + t[:, 1:2] * tip[None, :, 1])
            for slot, (k0, k1) in slots:
                out[idx, slot] = u[k0 + np.argmin(cost[:, k0:k1], axis=1)]
    return out


# ----------------------------------------------------------------------------------------------
# Warp plumbing


def _warp(device: str):
    from warp_softarm.runtime import init_warp

    wp = init_warp(device)
    try:
        wp.get_device(device)
    except Exception:
        raise InputError("device", device, "not an available Warp device") from None
    return wp


def _to_wp(wp, arr, device, dtype=None):
    import warp as wpm

    dtype = dtype or wpm.float64
    return wp.array(np.ascontiguousarray(arr), dtype=dtype, device=device)


def reach_cost_and_gradient(params: ParamsLike, targets, u, tau: float = 1e-4, *, device: str = "cpu"):
    """J(u) and dJ/du for a batch (paper eq. js on the discrete equilibrium).

    Args:
        params: one ArmParams or B of them (same N).
        targets: (B, 2) or (2,).
        u: controls (B, N+1) (not clipped: pass feasible u).
        tau: target penalty.

    Returns:
        (cost (B,), gradient (B, N+1)); the gradient is 0 on uncontrolled joints.
    """
    tgt = as_targets(targets)
    u = np.atleast_2d(np.asarray(u, dtype=np.float64))
    b = max(tgt.shape[0], u.shape[0])
    tgt = np.broadcast_to(tgt, (b, 2))
    plist = as_params_list(params, b)
    n = plist[0].nodes
    if u.shape[1] != n + 1:
        raise InputError("u", u.shape, f"expected (B, {n + 1})")
    u = np.broadcast_to(u, (b, n + 1))
    tau = check_positive(tau, "tau")
    if len(plist) == 1:
        plist = plist * b  # kernel reads model rows by instance index
    wp = _warp(device)
    from warp_softarm.statics.kernels import reach as K

    m = model_arrays(plist)
    d = K.ReachData()
    d.target = _to_wp(wp, tgt, device)
    cost, grad, _ = cost_gradient(wp, K, m, d, tau, u, device)
    return cost, grad


def cost_gradient(wp, K, model: dict, data, tau: float, u: np.ndarray, device: str):
    """The problem module K's cost, gradient and joint positions at the controls u (B, N+1)."""
    b, n1 = u.shape
    work = np.zeros((b, K.N_FIELDS, n1))
    work[:, int(K.U), :] = u
    cost = wp.zeros(b, dtype=wp.float64, device=device)
    grad = wp.zeros((b, n1), dtype=wp.float64, device=device)
    q = wp.zeros((b, n1, 2), dtype=wp.float64, device=device)
    rows = {k: _to_wp(wp, model[k], device) for k in ("gain", "alpha", "weight", "lower", "upper")}
    wp.launch(K.KERNELS.cost_gradient, dim=b, device=device,
              inputs=[data, _to_wp(wp, np.full(b, tau), device), model_rows(rows, 0, b), wp.float64(1.0 / (n1 - 1)),
                      _to_wp(wp, work, device)],
              outputs=[cost, grad, q])
    return cost.numpy(), grad.numpy(), q.numpy()


def solve_reach(params: ParamsLike, targets, *, tau: float = 1e-4, n_starts: int = 4, seed: int = 0,
                tol: float = 1e-6, max_iterations: int = 200, abandon: bool = True, u0=None,
                device: str = "cpu") -> ReachSolution:
    """Static optimal reachability for B instances, n_starts starts each, one kernel launch per
    continuation stage (one thread per instance x start), hopeless starts abandoned between stages.

    Args:
        params: one ArmParams shared by all instances, or a list of B (same N; e.g. different
            deactivation sets). ``curvature_bound`` False drops |u| <= 1.
        targets: (B, 2) targets (or one (2,) target; a single target with B params is broadcast).
        tau: target penalty (> 0), shared.
        n_starts: starts per instance (u = 0, the target-aware affine profiles curling one way, the
            other way and the best one (WARM_GRID), then seeded random affine profiles).
        seed: seed of the random starts (results are deterministic for a seed).
        tol: stopping tolerance on the scaled KKT residual.
        max_iterations: Newton iterations per start.
        abandon: stop hopeless starts after each intermediate continuation stage (stage cost above
            ABANDON_RATIO x the instance's best + ABANDON_MARGIN, or the stage point of an earlier
            start within ABANDON_SAME_POINT); decided per instance from its own starts only.
            False runs every start to the end.
        u0: a warm start, (N+1,) shared or (B, N+1) per instance (e.g. an earlier optimum, or a
            coarser N's interpolated in s): solved as one more start after the n_starts default
            ones, so the result is never worse than the default starts alone.
        device: Warp device.

    Returns:
        ReachSolution with the best start per instance.
    """
    tgt = as_targets(targets)
    if not isinstance(params, ArmParams) and tgt.shape[0] == 1:
        plist0 = list(params)
        tgt = np.repeat(tgt, max(len(plist0), 1), axis=0)
    b = tgt.shape[0]
    plist = as_params_list(params, b)
    tau = check_positive(tau, "tau")
    tol = check_positive(tol, "tol")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
        raise InputError("max_iterations", max_iterations, "expected an integer >= 0")
    n = plist[0].nodes
    starts = reach_starts(plist, tgt, n_starts, seed, tau)
    if u0 is not None:
        starts = np.concatenate([starts, warm_start(u0, b, n)[:, None]], axis=1)
    wp = _warp(device)
    from warp_softarm.statics.kernels import reach as K

    m = model_arrays(plist)
    tgt_wp = _to_wp(wp, tgt, device)

    def data(b0, b1):
        d = K.ReachData()
        d.target = tgt_wp[b0:b1]
        return d

    out = run_projected_newton(wp, K.KERNELS, m, data, np.full(b, tau), starts, tol=tol,
                               max_iterations=max_iterations, tau_first=REACH_TAU_START,
                               first_tol=REACH_FIRST_STAGE_TOL, abandon=abandon, n_fields=K.N_FIELDS,
                               chunk=REACH_CHUNK, device=device)
    return _assemble(plist, tgt, tau, tol, starts.shape[1], *out)


def as_start_array(value, b: int, n: int, field: str) -> np.ndarray:
    """Starts as (B, K, N+1): (N+1,) one start, (K, N+1) K starts shared by every instance, or
    (B, K, N+1) per instance (InputError naming ``field``)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, type(value).__name__, "expected an array of controls") from None
    arr = arr.reshape((1,) * max(0, 3 - arr.ndim) + arr.shape)
    if arr.ndim != 3 or arr.shape[0] not in (1, b) or arr.shape[2] != n + 1 or not np.all(np.isfinite(arr)):
        raise InputError(field, np.shape(value), f"expected finite ({n + 1},), (K, {n + 1}) or (B, K, {n + 1}) "
                                                 f"controls with B = {b}")
    return np.broadcast_to(arr, (b,) + arr.shape[1:])


def warm_start(u0, b: int, n: int) -> np.ndarray:
    """A warm start ``u0``, (N+1,) shared or (B, N+1) per instance, as (B, N+1) controls."""
    arr = np.asarray(u0)
    return as_start_array(arr[:, None] if arr.ndim == 2 else u0, b, n, "u0")[:, 0].copy()


def model_rows(rows: dict, b0: int, b1: int):
    """The ModelRows struct of instances b0..b1-1 (rows of leading dim 1 are shared, kept whole)."""
    from warp_softarm.statics.kernels.common import ModelRows

    mdl = ModelRows()
    for name, arr in rows.items():
        setattr(mdl, name, arr if arr.shape[0] == 1 else arr[b0:b1])
    return mdl


def launch_chunk(b: int, n_starts: int, bytes_per_thread: int, cap: int) -> int:
    """Instances per launch group: at most ``cap`` and at most STATIC_SCRATCH_BYTES of scratch."""
    fit = STATIC_SCRATCH_BYTES // max(1, n_starts * bytes_per_thread)
    return int(max(1, min(b, cap, fit)))


def run_projected_newton(wp, kernels, model: dict, data, tau: np.ndarray, starts: np.ndarray, *, tol: float,
                         max_iterations: int, tau_first: float, first_tol: float, abandon: bool, n_fields: int,
                         chunk: int, dense: bool = False, same_point: float = ABANDON_SAME_POINT,
                         device: str = "cpu") -> tuple:
    """Run the projected-Newton skeleton (statics/kernels/newton) of one problem on B instances x S starts.

    ``model``: model_arrays rows (leading dim 1 or B); ``data(b0, b1)``: the problem's struct for
    instances b0..b1-1 (rows of leading dim 1 kept whole); ``tau``: (B,); ``starts``: (B, S, N+1).
    One launch per continuation stage (continuation_stages(tau, tau_first)), hopeless starts
    abandoned between stages when ``abandon`` (ABANDON_RATIO, ABANDON_MARGIN and the same-point
    distance ``same_point``, 0: no same-point rule). Instances run in groups of
    launch_chunk(...) sharing one uninitialised scratch (the kernels write before they read; the
    results are those of one launch over the whole batch); ``dense``: two (N, N) matrices per
    thread (a dense Hessian and its factor). Returns the per-thread arrays u, q, cost, control
    cost, KKT residual, iterations, status ((B S, ...) NumPy).
    """
    b, n_starts, n1 = starts.shape
    n = n1 - 1
    threads = b * n_starts
    rows = {k: _to_wp(wp, model[k], device) for k in ("gain", "alpha", "weight", "lower", "upper")}
    tau_wp = _to_wp(wp, tau, device)
    u_io = _to_wp(wp, starts.reshape(threads, n1), device)
    # Outputs: written for every thread (by the final stage or at abandonment), so not zeroed.
    outputs = [wp.empty((threads, n1, 2), dtype=wp.float64, device=device),
               *(wp.empty(threads, dtype=wp.float64, device=device) for _ in range(3)),
               wp.empty(threads, dtype=wp.int32, device=device), wp.empty(threads, dtype=wp.int32, device=device)]
    nd = n if dense else 1
    chunk = launch_chunk(b, n_starts, 8 * (n_fields * n1 + 2 * nd * nd) + 4 * n1, chunk)
    from warp_softarm.statics.kernels.common import SolverOutputs, SolverScratch

    scratch = SolverScratch()
    scratch.work = wp.empty((chunk * n_starts, n_fields, n1), dtype=wp.float64, device=device)
    scratch.free_index = wp.empty((chunk * n_starts, n1), dtype=wp.int32, device=device)
    scratch.hess = wp.empty((chunk * n_starts if dense else 1, nd, nd), dtype=wp.float64, device=device)
    scratch.chol = wp.empty((chunk * n_starts if dense else 1, nd, nd), dtype=wp.float64, device=device)
    scratch.state_f = wp.empty((chunk * n_starts, N_STATE_F), dtype=wp.float64, device=device)
    scratch.state_i = wp.empty((chunk * n_starts, N_STATE_I), dtype=wp.int32, device=device)
    stages = continuation_stages(float(np.min(tau)), tau_first)  # enough stages for every instance
    for b0 in range(0, b, chunk):
        b1 = min(b, b0 + chunk)
        t0, t1 = b0 * n_starts, b1 * n_starts
        scratch.state_i.zero_()  # PHASE_NEW: the first stage loads the start; nothing else is read before written
        mdl = model_rows(rows, b0, b1)
        dt, ta = data(b0, b1), tau_wp[b0:b1]
        out = SolverOutputs()
        out.u, out.q, out.cost, out.control_cost, out.kkt, out.iterations, out.status = (
            a[t0:t1] for a in (u_io, *outputs))
        for stage in range(len(stages)):
            wp.launch(kernels.stage, dim=t1 - t0, device=device,
                      inputs=[mdl, wp.float64(1.0 / n), dt, ta, int(n_starts), wp.float64(tol), int(max_iterations),
                              wp.float64(tau_first), wp.float64(first_tol), scratch, out])
            if stage < len(stages) - 1 and n_starts > 1 and abandon:
                wp.launch(kernels.abandon, dim=b1 - b0, device=device,
                          inputs=[mdl, dt, ta, int(n_starts), wp.float64(ABANDON_RATIO), wp.float64(ABANDON_MARGIN),
                                  wp.float64(same_point), scratch, out])
    wp.synchronize_device(device)
    return (u_io.numpy(), *(a.numpy() for a in outputs))


def continuation_stages(tau: float, first: float = None) -> list[float]:
    """The reach tau-continuation stages: first (REACH_TAU_START), first/10, ..., tau; a stage
    within round-off (1e-9 relative) of tau is tau (statics/kernels/common.next_reach_stage)."""
    first = REACH_TAU_START if first is None else first
    stage = max(tau, first)
    out = [stage]
    while stage > tau:
        stage = stage * 0.1
        if stage <= tau * (1.0 + 1.0e-9):
            stage = tau
        out.append(stage)
    return out


def solver_outputs(wp, threads: int, n: int, device: str) -> list:
    """Kernel outputs after u_io: q (threads, N+1, 2), cost, control cost, KKT, iterations, status."""
    return [wp.zeros((threads, n + 1, 2), dtype=wp.float64, device=device),
            wp.zeros(threads, dtype=wp.float64, device=device), wp.zeros(threads, dtype=wp.float64, device=device),
            wp.zeros(threads, dtype=wp.float64, device=device), wp.zeros(threads, dtype=wp.int32, device=device),
            wp.zeros(threads, dtype=wp.int32, device=device)]


def best_starts(cost_all, kkt_all, b: int, n_starts: int, tol: float, abandoned=None):
    """Per instance the start of least (finite) cost among those not abandoned: (start costs (B, S),
    converged (B, S), best (B,), row of the best start in the (B * S) thread arrays (B,))."""
    shape = (b, n_starts)
    cost_bs = cost_all.reshape(shape)
    ok = np.isfinite(cost_bs)
    if abandoned is not None:
        ok &= ~abandoned
    conv_bs = (kkt_all.reshape(shape) <= tol) & ok
    best = np.argmin(np.where(ok, cost_bs, np.inf), axis=1)
    return cost_bs, conv_bs, best, np.arange(b) * n_starts + best


def curvature_lengths(plist) -> np.ndarray:
    """Per instance the lengths of kappa = theta / length (``ArmParams.curvature_lengths``: l for
    "paper", the dual cell |D_k| for "consistent"), (len(plist), N+1); broadcasts over a batch."""
    return np.stack([np.asarray(getattr(p, "curvature_lengths", np.full(p.nodes + 1, p.link_length)))
                     for p in plist])


def shape_fields(plist, u):
    """theta, omega_bar and the controlled mask per instance for the controls u (B, N+1)."""
    if len(plist) == 1 or all(p is plist[0] for p in plist):
        p = plist[0]  # one parameter set: one vectorized call (elementwise, the same values)
        return (equilibrium_turning_angles(p, u), np.broadcast_to(p.omega_bar, u.shape).copy(),
                np.broadcast_to(p.controlled, u.shape).copy())
    theta = np.empty_like(u)
    omega_bar = np.empty_like(u)
    controlled = np.empty(u.shape, dtype=bool)
    for i in range(u.shape[0]):
        p = plist[i % len(plist)]
        theta[i] = equilibrium_turning_angles(p, u[i])
        omega_bar[i] = p.omega_bar
        controlled[i] = p.controlled
    return theta, omega_bar, controlled


def _assemble(plist, tgt, tau, tol, n_starts, u_all, q_all, cost_all, control_all, kkt_all, it_all,
              status_all) -> ReachSolution:
    b = tgt.shape[0]
    n = plist[0].nodes
    abandoned = status_all.reshape(b, n_starts) == STATUS_ABANDONED
    cost_bs, conv_bs, best, rows = best_starts(cost_all, kkt_all, b, n_starts, tol, abandoned)
    u = u_all[rows]
    q = q_all[rows]
    theta, omega_bar, controlled = shape_fields(plist, u)
    tip = q[:, -1, :]
    err = np.linalg.norm(tip - tgt, axis=1)
    return ReachSolution(
        u=u, theta=theta, q=q, kappa=signed_curvature(theta, curvature_lengths(plist)), tip=tip,
        cost=cost_all[rows], control_cost=control_all[rows], distance_cost=0.5 * err**2 / tau,
        reach_error=err, kkt_residual=kkt_all[rows], converged=conv_bs[np.arange(b), best],
        iterations=it_all[rows].astype(int), best_start=best.astype(int), n_starts=int(n_starts), nodes=n,
        start_costs=cost_bs, start_converged=conv_bs, s=plist[0].s.copy(), omega_bar=omega_bar,
        controlled=controlled, target=tgt.copy(), start_abandoned=abandoned,
        starts_abandoned=abandoned.sum(axis=1).astype(int), start_iterations=it_all.reshape(b, n_starts).astype(int),
    )
