"""Pieces shared by the static solvers (:mod:`statics_reach`, :mod:`statics_grasp`).

Both run, one Warp thread per (instance, start), the one projected Newton method of
:mod:`statics_newton` (Bertsekas, SIAM J. Control Optim. 20, 1982) with tau continuation on the
same discrete equilibrium (docs/conventions.md section 1); they differ only in the penalty term and in how
the Newton direction on the free set is computed. This module holds the building blocks of that
skeleton: the per-thread field layout of the common fields, the solver constants, the forward
shape from the controls, the joint derivatives theta'(u), theta''(u), the start clamp, a joint's
gradient and KKT term, the continuation schedule, the epsilon-active test, the face-blocking of
free variables, the fallback gradient step, the step cap, the projection arc of the Armijo
search (fused with the trial shape, whose sin/cos the next gradient reuses) and the outputs.
"""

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
BLK = wp.constant(15)  # free variable held on its bound face this iteration
N_COMMON_FIELDS = 16

ARMIJO = wp.constant(wp.float64(1.0e-4))
MAX_BACKTRACKS = wp.constant(50)
ACTIVE_ROUNDS = wp.constant(6)  # face refinements of the active set per iteration
ACTIVE_EPS = wp.constant(wp.float64(0.05))
TAU_START = wp.constant(wp.float64(1.0e-1))  # first continuation stage of grasp (reach: statics.REACH_TAU_START)
TAU_FACTOR = wp.constant(wp.float64(0.1))  # tau reduction per stage
STAGE_TOL = wp.constant(wp.float64(1.0e-3))  # KKT tolerance of the intermediate stages
ROUNDOFF = wp.constant(wp.float64(1.0e-13))  # relative cost slack of a full step
STEP_CAP = wp.constant(wp.float64(1.0))  # largest |du| of a full step
LAM_MIN = wp.constant(wp.float64(1.0e-3))  # smallest Levenberg-Marquardt shift (units of W)
LAM_GROW = wp.constant(wp.float64(4.0))
LAM_DECAY = wp.constant(wp.float64(0.25))
LAM_TRIES = wp.constant(30)
LAM_FRESH_K = wp.constant(6)  # a start's first LM search enters the x4 ladder at LAM_MIN x 4^6
TP_REL = wp.constant(wp.float64(1.0e-3))  # free joints need theta' > TP_REL max theta' (else a diagonal step)

# Status codes written to status_out.
STATUS_MAX_ITERATIONS = 0
STATUS_CONVERGED = 1
STATUS_STALLED = 2
STATUS_ABANDONED = wp.constant(3)  # stopped after a stage far above the instance's best start

# Per-thread state carried between the stage launches: state_f[thread, SF_*], state_i[thread, ST_*].
SF_CONTROL = wp.constant(0)  # 1/2 sum w u^2 at the current controls
SF_LAM = wp.constant(1)  # remembered Levenberg-Marquardt shift
SF_TAU = wp.constant(2)  # tau of the next stage
SF_COST = wp.constant(3)  # cost at the end of the last stage (at that stage's tau)
SF_KKT = wp.constant(4)  # KKT residual at the end of the last stage
N_STATE_F = 5
ST_IT = wp.constant(0)  # iterations so far (all stages)
ST_STATUS = wp.constant(1)
ST_PHASE = wp.constant(2)
N_STATE_I = 3
PHASE_NEW = wp.constant(0)
PHASE_RUNNING = wp.constant(1)
PHASE_DONE = wp.constant(2)
PHASE_ABANDONED = wp.constant(3)


@wp.func
def joint_sin_cos(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64), p: int, k: int,
                  uk: wp.float64) -> wp.vec3d:
    """(sin(alpha u), sin(theta) = g sin(alpha u), cos(theta)) of a controlled joint."""
    sa = wp.sin(alpha[p, k] * uk)
    sk = gain[p, k] * sa
    return wp.vec3d(sa, sk, wp.sqrt(F64(1.0) - sk * sk))


@wp.func
def next_joint(work: wp.array3d(dtype=wp.float64), t: int, fqx: int, fqy: int, k: int, ck: wp.float64,
               sk: wp.float64, link_length: wp.float64, chain: wp.vec4d) -> wp.vec4d:
    """Turn the link direction chain = (e_x, e_y, q_x, q_y) by theta_k (cos ck, sin sk), advance one
    link to q_{k+1} and store it in work[t, fqx/fqy, k + 1]."""
    ex = ck * chain[0] - sk * chain[1]
    ey = sk * chain[0] + ck * chain[1]
    qx = chain[2] + link_length * ex
    qy = chain[3] + link_length * ey
    work[t, fqx, k + 1] = qx
    work[t, fqy, k + 1] = qy
    return wp.vec4d(ex, ey, qx, qy)


@wp.func
def arm_shape(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
              weight: wp.array2d(dtype=wp.float64), p: int, n: int, link_length: wp.float64,
              work: wp.array3d(dtype=wp.float64), t: int, fu: int, fqx: int, fqy: int) -> wp.float64:
    """Equilibrium positions from u (docs/conventions.md section 1) into work[t, fqx/fqy], sin(alpha u) and
    cos(theta) of the controlled joints into work[t, SN/CS]; returns 1/2 sum w u^2."""
    chain = wp.vec4d(F64(0.0), F64(-1.0), F64(0.0), F64(0.0))
    work[t, fqx, 0] = F64(0.0)
    work[t, fqy, 0] = F64(0.0)
    control = F64(0.0)
    for k in range(n):
        sk = F64(0.0)
        ck = F64(1.0)
        w = weight[p, k]
        if w > F64(0.0):
            uk = work[t, fu, k]
            sc = joint_sin_cos(gain, alpha, p, k, uk)
            sk = sc[1]
            ck = sc[2]
            work[t, SN, k] = sc[0]
            work[t, CS, k] = ck
            control = control + F64(0.5) * w * uk * uk
        chain = next_joint(work, t, fqx, fqy, k, ck, sk, link_length, chain)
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
def kkt_term(uk: wp.float64, gk: wp.float64, w: wp.float64, lo: wp.float64, hi: wp.float64) -> wp.float64:
    """A controlled joint's term of the scaled projected-gradient (KKT) residual
    max_k |u_k - P(u_k - g_k/w_k)| (g / w is the L2 gradient: the residual does not scale with N)."""
    step = wp.min(wp.max(uk - gk / w, lo), hi)
    return wp.abs(uk - step)


@wp.func
def chain_rule(work: wp.array3d(dtype=wp.float64), t: int, k: int, w: wp.float64, uk: wp.float64, td: wp.vec2d,
               gt: wp.float64, lo: wp.float64, hi: wp.float64, acc: wp.vec2d) -> wp.vec2d:
    """A controlled joint's dJ/du = w u + theta' dJ/dtheta, with td = (theta', theta'') and gt =
    dJ_penalty/dtheta, into work[t, TP/TPP/GT/GRAD, k]; returns acc = (KKT residual, max |theta'|)
    updated with the joint."""
    gk = w * uk + td[0] * gt
    work[t, TP, k] = td[0]
    work[t, TPP, k] = td[1]
    work[t, GT, k] = gt
    work[t, GRAD, k] = gk
    return wp.vec2d(wp.max(acc[0], kkt_term(uk, gk, w, lo, hi)), wp.max(acc[1], wp.abs(td[0])))


@wp.func
def no_control(work: wp.array3d(dtype=wp.float64), t: int, k: int):
    """An uncontrolled joint (or the tip): theta' = theta'' = dJ/du = 0."""
    work[t, TP, k] = F64(0.0)
    work[t, TPP, k] = F64(0.0)
    work[t, GRAD, k] = F64(0.0)


STAGE_MERGE = wp.constant(wp.float64(1.0 + 1.0e-9))  # relative round-off of the stage products


@wp.func
def next_stage(tau_stage: wp.float64, tau_final: wp.float64) -> wp.float64:
    """Continuation in tau: tau_first, tau_first/10, ..., tau (statics.continuation_stages); a stage
    within round-off of tau is tau itself (1 * 0.1^4 is 1.0000000000000003e-4, not an extra stage
    before tau = 1e-4)."""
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
    chain = wp.vec4d(F64(0.0), F64(-1.0), F64(0.0), F64(0.0))
    work[t, QTX, 0] = F64(0.0)
    work[t, QTY, 0] = F64(0.0)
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
                sc = joint_sin_cos(gain, alpha, p, k, ut)
                sa = sc[0]
                sk = sc[1]
                ck = sc[2]
            work[t, SNT, k] = sa
            work[t, CST, k] = ck
            control = control + F64(0.5) * w * ut * ut
        work[t, UT, k] = ut
        chain = next_joint(work, t, QTX, QTY, k, ck, sk, link_length, chain)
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


def wp_struct(name: str, doc: str, module: str, **fields):
    """A ``wp.struct`` named ``name`` with the given fields (name -> Warp type), in ``module``."""
    return wp.struct(type(name, (), {"__annotations__": fields, "__module__": module, "__qualname__": name,
                                     "__doc__": doc}))


F64_1D, F64_2D, F64_3D = wp.array(dtype=wp.float64), wp.array2d(dtype=wp.float64), wp.array3d(dtype=wp.float64)
I32_1D, I32_2D = wp.array(dtype=wp.int32), wp.array2d(dtype=wp.int32)

ModelRows = wp_struct(
    "ModelRows", """The arm model rows (leading dim 1 = shared, or B): the joint relation
    sin(theta_k) = gain_k sin(alpha_k u_k), the control weights w (0: uncontrolled) and the box
    lower <= u <= upper per instance.""", __name__,
    gain=F64_2D, alpha=F64_2D, weight=F64_2D, lower=F64_1D, upper=F64_1D)
SolverOutputs = wp_struct(
    "SolverOutputs", """One row per (instance, start) thread: u holds the start on input; every row is
    written once, by the final stage or at abandonment: u, q (N+1, 2), cost, control_cost, kkt,
    iterations, status.""", __name__,
    u=F64_2D, q=F64_3D, cost=F64_1D, control_cost=F64_1D, kkt=F64_1D, iterations=I32_1D, status=I32_1D)
SolverScratch = wp_struct(
    "SolverScratch", """Per thread of a launch group: the fields work[t, field, joint], the free set,
    the dense matrices hess, chol of a dense problem ((1, 1, 1) otherwise) and the state carried
    between stage launches (state_f[t, SF_*], state_i[t, ST_*]).""", __name__,
    work=F64_3D, free_index=I32_2D, hess=F64_3D, chol=F64_3D, state_f=F64_2D, state_i=I32_2D)


@wp.func
def save_state(scratch: SolverScratch, t: int, control: wp.float64, lam: wp.float64, cost: wp.float64,
               kkt: wp.float64, it: int, status: int):
    """A thread's state at the end of a stage launch (SF_*, ST_*; the phase and next tau apart)."""
    scratch.state_f[t, SF_CONTROL] = control
    scratch.state_f[t, SF_LAM] = lam
    scratch.state_f[t, SF_COST] = cost
    scratch.state_f[t, SF_KKT] = kkt
    scratch.state_i[t, ST_IT] = it
    scratch.state_i[t, ST_STATUS] = status


@wp.func
def store_result(work: wp.array3d(dtype=wp.float64), t: int, n: int, cost: wp.float64, control: wp.float64,
                 kkt: wp.float64, it: int, status: int, out: SolverOutputs):
    for k in range(n + 1):
        out.u[t, k] = work[t, U, k]
        out.q[t, k, 0] = work[t, QX, k]
        out.q[t, k, 1] = work[t, QY, k]
    out.cost[t] = cost
    out.control_cost[t] = control
    out.kkt[t] = kkt
    out.iterations[t] = it
    out.status[t] = status
