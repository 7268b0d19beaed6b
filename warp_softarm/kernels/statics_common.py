"""Pieces shared by the static solvers (:mod:`statics_reach`, :mod:`statics_grasp`).

Both kernels run, one Warp thread per (instance, start), the same projected Newton method
(Bertsekas, SIAM J. Control Optim. 20, 1982) with tau continuation on the same discrete
equilibrium (CONVENTIONS section 1); they differ only in the penalty term and in how the Newton
direction on the free set is computed. This module holds what they share: the per-thread field
layout of the common fields, the solver constants, the forward shape from the controls, the
joint derivatives theta'(u), theta''(u), the start clamp, the scaled KKT residual, the
continuation schedule, the epsilon-active test, the face-blocking of free variables, the
fallback gradient step, the step cap, the projection arc of the Armijo search (fused with the
trial shape, whose sin/cos the next gradient reuses) and the outputs.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Fields 0..14 of the per-thread scratch array work[thread, field, joint], common to both kernels.
U = wp.constant(0)  # current controls
UT = wp.constant(1)  # trial controls
DIR = wp.constant(2)  # search direction
GRAD = wp.constant(3)  # gradient dJ/du
QX = wp.constant(4)  # current joint positions, x
QY = wp.constant(5)
QTX = wp.constant(6)  # trial joint positions
QTY = wp.constant(7)
TP = wp.constant(8)  # dtheta/du
TPP = wp.constant(9)  # d2theta/du2
GT = wp.constant(10)  # dJ_penalty/dtheta
SN = wp.constant(11)  # sin(alpha u) at the current controls (kept from the shape pass)
CS = wp.constant(12)  # cos(theta) = sqrt(1 - (g sin(alpha u))^2) at the current controls
SNT = wp.constant(13)  # the same at the trial controls
CST = wp.constant(14)
N_COMMON_FIELDS = 15

ARMIJO = wp.constant(wp.float64(1.0e-4))
MAX_BACKTRACKS = wp.constant(50)
ACTIVE_ROUNDS = wp.constant(6)  # face refinements of the active set per iteration
ACTIVE_EPS = wp.constant(wp.float64(0.05))
TAU_START = wp.constant(wp.float64(1.0e-1))  # first continuation stage
TAU_FACTOR = wp.constant(wp.float64(0.1))  # tau reduction per stage
STAGE_TOL = wp.constant(wp.float64(1.0e-3))  # KKT tolerance of the intermediate stages
ROUNDOFF = wp.constant(wp.float64(1.0e-13))  # relative cost slack of a full step
STEP_CAP = wp.constant(wp.float64(1.0))  # largest |du| of a full step
LAM_MIN = wp.constant(wp.float64(1.0e-3))  # smallest Levenberg-Marquardt shift (units of W)
LAM_GROW = wp.constant(wp.float64(4.0))
LAM_DECAY = wp.constant(wp.float64(0.25))
LAM_TRIES = wp.constant(30)

# Status codes written to status_out.
STATUS_MAX_ITERATIONS = 0
STATUS_CONVERGED = 1
STATUS_STALLED = 2
STATUS_ABANDONED = wp.constant(3)  # stopped after a stage far above the instance's best start

# Per-thread state carried between the stage launches: state_f[thread, SF_*], state_i[thread, ST_*].
SF_CONTROL = wp.constant(0)  # 1/2 sum w u^2 at the current controls
SF_RX = wp.constant(1)  # q_N - q*, x
SF_RY = wp.constant(2)
SF_LAM = wp.constant(3)  # remembered Levenberg-Marquardt shift
SF_TAU = wp.constant(4)  # tau of the next stage
SF_COST = wp.constant(5)  # cost at the end of the last stage (at that stage's tau)
SF_KKT = wp.constant(6)  # KKT residual at the end of the last stage
N_STATE_F = 7
ST_IT = wp.constant(0)  # iterations so far (all stages)
ST_STATUS = wp.constant(1)
ST_PHASE = wp.constant(2)
N_STATE_I = 3
PHASE_NEW = wp.constant(0)
PHASE_RUNNING = wp.constant(1)
PHASE_DONE = wp.constant(2)
PHASE_ABANDONED = wp.constant(3)


@wp.func
def arm_shape(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
              weight: wp.array2d(dtype=wp.float64), p: int, n: int, link_length: wp.float64,
              work: wp.array3d(dtype=wp.float64), t: int, fu: int, fqx: int, fqy: int) -> wp.float64:
    """Equilibrium positions from u (CONVENTIONS section 1) into work[t, fqx/fqy], sin(alpha u) and
    cos(theta) of the controlled joints into work[t, SN/CS]; returns 1/2 sum w u^2."""
    ex = F64(0.0)
    ey = F64(-1.0)
    qx = F64(0.0)
    qy = F64(0.0)
    work[t, fqx, 0] = qx
    work[t, fqy, 0] = qy
    control = F64(0.0)
    for k in range(n):
        sk = F64(0.0)
        ck = F64(1.0)
        w = weight[p, k]
        if w > F64(0.0):
            uk = work[t, fu, k]
            sa = wp.sin(alpha[p, k] * uk)
            sk = gain[p, k] * sa
            ck = wp.sqrt(F64(1.0) - sk * sk)
            work[t, SN, k] = sa
            work[t, CS, k] = ck
            control = control + F64(0.5) * w * uk * uk
        nx = ck * ex - sk * ey
        ny = sk * ex + ck * ey
        ex = nx
        ey = ny
        qx = qx + link_length * ex
        qy = qy + link_length * ey
        work[t, fqx, k + 1] = qx
        work[t, fqy, k + 1] = qy
    return control


@wp.func
def turning_derivatives(g: wp.float64, a: wp.float64, uk: wp.float64, sa: wp.float64, c: wp.float64) -> wp.vec2d:
    """(theta', theta'') of theta = asin(g sin(a u)) at u, given sa = sin(a u) and c = cos(theta)
    from the shape pass (only cos(a u) is evaluated here)."""
    ca = wp.cos(a * uk)
    s = g * sa
    sp = g * a * ca
    spp = -g * a * a * sa
    tp = sp / c
    tpp = spp / c + s * sp * sp / (c * c * c)
    return wp.vec2d(tp, tpp)


@wp.func
def load_start(u_io: wp.array2d(dtype=wp.float64), weight: wp.array2d(dtype=wp.float64), p: int, n: int,
               lo: wp.float64, hi: wp.float64, work: wp.array3d(dtype=wp.float64), t: int):
    """The start u_io[t], clamped to the box (0 on uncontrolled joints), into work[t, U]; DIR = 0."""
    for k in range(n + 1):
        uk = F64(0.0)
        if k < n and weight[p, k] > F64(0.0):
            uk = wp.min(wp.max(u_io[t, k], lo), hi)
        work[t, U, k] = uk
        work[t, DIR, k] = F64(0.0)


@wp.func
def kkt_residual(weight: wp.array2d(dtype=wp.float64), p: int, n: int, lower: wp.float64, upper: wp.float64,
                 work: wp.array3d(dtype=wp.float64), t: int) -> wp.float64:
    """Scaled projected-gradient residual max_k |u_k - P(u_k - g_k/w_k)| over controlled joints."""
    res = F64(0.0)
    for k in range(n):
        w = weight[p, k]
        if w > F64(0.0):
            uk = work[t, U, k]
            step = wp.min(wp.max(uk - work[t, GRAD, k] / w, lower), upper)
            res = wp.max(res, wp.abs(uk - step))
    return res


@wp.func
def first_stage(tau_final: wp.float64) -> wp.float64:
    """Continuation in tau: TAU_START, TAU_START/10, ..., tau; each stage warm-starts the next."""
    return wp.max(tau_final, TAU_START)


@wp.func
def next_stage(tau_stage: wp.float64, tau_final: wp.float64) -> wp.float64:
    return wp.max(tau_stage * TAU_FACTOR, tau_final)


STAGE_MERGE = wp.constant(wp.float64(1.0 + 1.0e-9))  # relative round-off of the stage products


@wp.func
def next_reach_stage(tau_stage: wp.float64, tau_final: wp.float64) -> wp.float64:
    """next_stage, but a stage within round-off of tau is tau itself: 1 * 0.1^4 is
    1.0000000000000003e-4, which next_stage runs as an extra stage before tau = 1e-4."""
    nxt = tau_stage * TAU_FACTOR
    if nxt <= tau_final * STAGE_MERGE:
        return tau_final
    return nxt


@wp.func
def stage_tolerance(final: bool, tol: wp.float64) -> wp.float64:
    """KKT tolerance of a stage: tol on the final one, max(tol, STAGE_TOL) before."""
    if final:
        return tol
    return wp.max(tol, STAGE_TOL)


@wp.func
def at_bound(uk: wp.float64, gk: wp.float64, lo: wp.float64, hi: wp.float64, eps_active: wp.float64) -> bool:
    """Epsilon-active (Bertsekas 1982): within eps of a bound and the gradient points out of the box."""
    return (uk <= lo + eps_active and gk > F64(0.0)) or (uk >= hi - eps_active and gk < F64(0.0))


@wp.func
def gradient_step_on_free(weight: wp.array2d(dtype=wp.float64), p: int, work: wp.array3d(dtype=wp.float64),
                          free_index: wp.array2d(dtype=wp.int32), t: int, n_free: int):
    """Last-resort direction -g/w (the L2 gradient) on the free set."""
    for m in range(n_free):
        i = free_index[t, m]
        work[t, DIR, i] = -work[t, GRAD, i] / weight[p, i]


@wp.func
def block_leaving(work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32), t: int,
                  n_free: int, lo: wp.float64, hi: wp.float64, fblk: int) -> int:
    """Free variables exactly on a bound whose step leaves the box are fixed on that face
    (work[t, fblk] = 1) so the projection does not spoil the recomputed step; returns how many."""
    added = int(0)
    for m in range(n_free):
        i = free_index[t, m]
        ui = work[t, U, i]
        di = work[t, DIR, i]
        if (ui <= lo and di < F64(0.0)) or (ui >= hi and di > F64(0.0)):
            work[t, fblk, i] = F64(1.0)
            added = added + 1
    return added


@wp.func
def cap_step(work: wp.array3d(dtype=wp.float64), t: int, n: int):
    """Scale the direction so that max |du| <= STEP_CAP."""
    dmax = F64(0.0)
    for k in range(n):
        dmax = wp.max(dmax, wp.abs(work[t, DIR, k]))
    if dmax > STEP_CAP:
        for k in range(n):
            work[t, DIR, k] = work[t, DIR, k] * (STEP_CAP / dmax)


@wp.func
def arc_shape(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
              weight: wp.array2d(dtype=wp.float64), p: int, n: int, link_length: wp.float64,
              lo: wp.float64, hi: wp.float64, step: wp.float64, work: wp.array3d(dtype=wp.float64),
              t: int) -> wp.vec2d:
    """Trial point on the projection arc, UT = P(U + step DIR), and its shape (arm_shape into
    QTX, QTY, SNT, CST) in one pass; returns (decrease, 1/2 sum w ut^2). Joints whose trial
    control equals the current one reuse SN, CS (which must hold the current point's values)."""
    ex = F64(0.0)
    ey = F64(-1.0)
    qx = F64(0.0)
    qy = F64(0.0)
    work[t, QTX, 0] = qx
    work[t, QTY, 0] = qy
    control = F64(0.0)
    decrease = F64(0.0)
    for k in range(n):
        sk = F64(0.0)
        ck = F64(1.0)
        w = weight[p, k]
        uk = work[t, U, k]
        ut = uk
        if w > F64(0.0):
            ut = wp.min(wp.max(uk + step * work[t, DIR, k], lo), hi)
            decrease = decrease + work[t, GRAD, k] * (ut - uk)
            sa = F64(0.0)
            if ut == uk:  # held on a bound (or a zero step): the current point's values, same bits
                sa = work[t, SN, k]
                sk = gain[p, k] * sa
                ck = work[t, CS, k]
            else:
                sa = wp.sin(alpha[p, k] * ut)
                sk = gain[p, k] * sa
                ck = wp.sqrt(F64(1.0) - sk * sk)
            work[t, SNT, k] = sa
            work[t, CST, k] = ck
            control = control + F64(0.5) * w * ut * ut
        work[t, UT, k] = ut
        nx = ck * ex - sk * ey
        ny = sk * ex + ck * ey
        ex = nx
        ey = ny
        qx = qx + link_length * ex
        qy = qy + link_length * ey
        work[t, QTX, k + 1] = qx
        work[t, QTY, k + 1] = qy
    work[t, UT, n] = work[t, U, n]
    return wp.vec2d(decrease, control)


@wp.func
def armijo_accepts(trial_cost: wp.float64, cost: wp.float64, decrease: wp.float64, ls: int) -> bool:
    """Armijo test on the arc. Near convergence the cost change drops to round-off (|r| / tau times
    the rounding of q_N): there the full step (ls = 0) is accepted within that slack."""
    slack = F64(0.0)
    if ls == 0:
        slack = ROUNDOFF * (wp.abs(cost) + F64(1.0))
    return trial_cost <= cost + ARMIJO * decrease + slack and decrease < F64(0.0)


@wp.func
def accept_trial(work: wp.array3d(dtype=wp.float64), t: int, n: int):
    """The trial point becomes the current one (controls, positions, SN, CS)."""
    for k in range(n + 1):
        work[t, U, k] = work[t, UT, k]
        work[t, QX, k] = work[t, QTX, k]
        work[t, QY, k] = work[t, QTY, k]
        work[t, SN, k] = work[t, SNT, k]
        work[t, CS, k] = work[t, CST, k]


@wp.func
def store_result(work: wp.array3d(dtype=wp.float64), t: int, n: int, cost: wp.float64, control: wp.float64,
                 kkt: wp.float64, it: int, status: int, u_io: wp.array2d(dtype=wp.float64),
                 q_out: wp.array3d(dtype=wp.float64), cost_out: wp.array(dtype=wp.float64),
                 control_cost_out: wp.array(dtype=wp.float64), kkt_out: wp.array(dtype=wp.float64),
                 iterations_out: wp.array(dtype=wp.int32), status_out: wp.array(dtype=wp.int32)):
    for k in range(n + 1):
        u_io[t, k] = work[t, U, k]
        q_out[t, k, 0] = work[t, QX, k]
        q_out[t, k, 1] = work[t, QY, k]
    cost_out[t] = cost
    control_cost_out[t] = control
    kkt_out[t] = kkt
    iterations_out[t] = it
    status_out[t] = status
