"""One definition of the arm's physics (issue 11): the terms and every dynamics path built on them.

(a) The one-arm rollout, the vector-lane rollout at several lane counts and the taped per-step
    kernels advance the same random states (friction on, joints beyond alpha so the curvature
    penalty acts, a control tabulated in time, per-arm parameters) to the same trajectory, to
    round-off, in both discretizations.
(b) The fused adjoint's gradient equals the tape's and central differences (friction and penalty
    active, per-arm parameters).
(c) Each term of physics/terms.py: first derivatives against central differences of its value,
    second derivatives against central differences of its first derivative, the joint assembly's
    Hessian-vector product against differences of its gradients, and the lane version of every
    term equals the one-arm version lane by lane.
"""

import dataclasses

import numpy as np
import pytest
import warp as wp

from warp_softarm.model.equilibrium import positions_from_turning_angles
from warp_softarm.physics.terms import physics
from warp_softarm.dynamics.kernels.rollout_groups import lane_joint_params
from warp_softarm.control.kernels.taped_step import taped_step
from warp_softarm.physics.table import build_model, choose_substeps, estimate_stable_step, joint_table
from warp_softarm.model.params import make_params
from warp_softarm.dynamics.state import TabulatedControl

N = 10
ARMS = 5
STEPS = 48
NEWTON = 4            # fixed Newton iterations (tol = 0): the map every path shares
#: Positions of size 1 after STEPS steps in float64: the paths differ in the order of sums only.
SAME_Q_TOL = 1e-12
SAME_V_RTOL = 1e-10   # relative to max |v| (forces ~ eps/l^4 amplify round-off)
SAME_SIGMA_RTOL = 1e-9
#: Central differences in float64: step and agreement (truncation ~ h^2 f''', round-off ~ 1e-16 f / h).
FD_REL_STEP = 1e-6
FD_RTOL = 1e-6
FD_CONTROL_STEP = 1e-5
#: control_target_du_smooth against control_target_du where it applies (|alpha u| <= 1: the square
#: root of 1 - s^2 loses at most ~4 ulp there)
SMOOTH_DU_RTOL = 1e-14
FUSED_VS_TAPE_RTOL = 1e-10
LANES_RTOL = 1e-14    # a few ulps: x * (1/s) against x / s


def _arm_params(discretization):
    return [make_params(N, nu=f"{0.2 + 0.1 * i}", beta=f"{0.05 * (i + 1)}", gamma=f"1e-3*(1+{i}*s)",
                        discretization=discretization) for i in range(ARMS)]


def _random_state(plist, rng):
    """Turning angles up to 1.6 alpha (the penalty acts), off the manifold by 1e-4, random velocities."""
    q = np.zeros((ARMS, N + 1, 2))
    for i, p in enumerate(plist):
        theta = rng.uniform(-1.6, 1.6, N + 1) * joint_table(p)["alpha"]
        theta[-1] = 0.0
        q[i] = positions_from_turning_angles(theta, p.link_length)
    q[:, 1:] += 1e-4 * rng.standard_normal(q[:, 1:].shape)
    v = 0.3 * rng.standard_normal(q.shape)
    v[:, 0] = 0.0
    return q, v


def _penalty_active(plist, q):
    l = plist[0].link_length
    d = np.concatenate([np.broadcast_to([0.0, -l], (ARMS, 1, 2)), np.diff(q, axis=1)], axis=1)
    p = np.sum(d[:, :-1] * d[:, 1:], axis=-1)
    cos_alpha = np.stack([joint_table(pi)["cos_alpha"][:-1] for pi in plist])
    return np.any(cos_alpha - p / l**2 > 0)


def _plain(model, tab, q, v, substeps_h, lanes):
    from warp_softarm.dynamics.integrator import Rollout

    h = substeps_h
    ro = Rollout(model, tab, q, targets=np.zeros((1, 2)), dt=h, substeps=1, max_newton=NEWTON, lanes=lanes)
    ro.state.qd.assign(v)
    ro.types = dataclasses.replace(ro.types, constraint_tol=0.0)  # tol = 0: exactly NEWTON iterations
    ro.advance(STEPS)
    ro.check()
    q1, v1 = ro.state.numpy()
    return q1, v1, ro.sigma.numpy()


def _control_weights(times, t):
    """(lo, hi, w) of u(t) = (1-w) u[lo] + w u[hi] (physics/terms.py control_segment)."""
    if t >= times[-1]:
        return len(times) - 2, len(times) - 1, 1.0
    if t <= times[0]:
        return 0, 1, 0.0
    lo = int(np.searchsorted(times, t, side="right") - 1)
    return lo, lo + 1, (t - times[lo]) / (times[lo + 1] - times[lo])


def _taped(model, tab, q, v, h):
    """The taped replay's five launches per step, forward only."""
    K = taped_step("float64")
    T = wp.float64
    n, l = model.nodes, T(model.link_length)
    u = wp.array(tab.values, dtype=T)

    def rows(x=None, dtype=wp.vec2d):
        return wp.array(x, dtype=dtype) if x is not None else wp.zeros((ARMS, n + 1), dtype=dtype)

    qa, va = rows(q), rows(v)
    lo, hi, w = _control_weights(tab.times, 0.0)
    force = rows()
    wp.launch(K.eval_conservative_forces, dim=(ARMS, n + 1), inputs=[model.joint, l, n, u, lo, hi, T(w), qa],
              outputs=[force])
    cp, dp = rows(dtype=T), rows(dtype=T)
    mu = rows(dtype=T)
    for i in range(STEPS):
        vh, qp, qb, vp, lam, f1, vh2, vb = rows(), rows(), rows(), rows(), rows(dtype=T), rows(), rows(), rows()
        wp.launch(K.kick_drift, dim=(ARMS, n + 1), inputs=[model.joint, l, n, T(h), qa, va, force], outputs=[vh, qp])
        wp.launch(K.project_positions, dim=ARMS, inputs=[model.joint, l, n, T(h), NEWTON, T(0.0), qa, qp, vh, cp, dp],
                  outputs=[qb, vp, lam])
        lo, hi, w = _control_weights(tab.times, (i + 1) * h)
        wp.launch(K.eval_conservative_forces, dim=(ARMS, n + 1), inputs=[model.joint, l, n, u, lo, hi, T(w), qb],
                  outputs=[f1])
        wp.launch(K.kick, dim=(ARMS, n + 1), inputs=[model.joint, l, n, T(h), vp, f1], outputs=[vh2])
        wp.launch(K.project_velocities, dim=ARMS, inputs=[model.joint, l, n, qb, vh2, cp, dp], outputs=[vb, mu])
        qa, va, force = qb, vb, f1
    sigma = -2.0 * model.link_length / h * mu.numpy()
    return qa.numpy(), va.numpy(), sigma


@pytest.mark.parametrize("discretization", ["paper", "consistent"])
def test_every_dynamics_path_gives_the_same_trajectory(discretization):
    rng = np.random.default_rng(11)
    plist = _arm_params(discretization)
    q0, v0 = _random_state(plist, rng)
    assert _penalty_active(plist, q0)
    h = min(estimate_stable_step(p).step for p in plist) / 2
    tab = TabulatedControl([0.0, 0.3 * STEPS * h, STEPS * h], rng.uniform(-1.2, 1.2, (ARMS, 3, N + 1)))
    model = build_model(plist, precision="float64")
    ref_q, ref_v, ref_s = _plain(model, tab, q0, v0, h, lanes=0)
    assert np.abs(ref_q - q0).max() > 1e-3  # it moved
    paths = {f"lanes={k}": _plain(model, tab, q0, v0, h, lanes=k) for k in (1, 2, 4, 8)}
    paths["taped"] = _taped(model, tab, q0, v0, h)
    for name, (q, v, s) in paths.items():
        assert np.abs(q - ref_q).max() < SAME_Q_TOL, (name, np.abs(q - ref_q).max())
        assert np.abs(v - ref_v).max() < SAME_V_RTOL * np.abs(ref_v).max(), (name, np.abs(v - ref_v).max())
        assert np.abs(s - ref_s).max() < SAME_SIGMA_RTOL * np.abs(ref_s).max(), (name, np.abs(s - ref_s).max())


# ------------------------------------------------------------------ (b) gradients


def test_fused_adjoint_equals_tape_and_central_differences_per_arm_params():
    """Two arms with their own parameters (P = B rows), friction and the curvature penalty active,
    controls near and at the bounds; both adjoints, then central differences of J."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = 8
    base = params_from_preset(pr)
    plist = [base.with_profiles(omega=np.full(9, 3.0)), base.with_profiles(omega=np.full(9, 2.5), nu=np.full(9, 0.6))]
    assert all(np.all(p.beta > 0) and np.all(p.gamma > 0) for p in plist)
    kw = dict(T=0.032, dt=2e-3, control_dt=4e-3, segment_intervals=5, substeps=2)
    tape = DynamicObjective(plist, [[0.3, -0.5], [0.1, -0.7]], adjoint="tape", **kw)
    fused = DynamicObjective(plist, [[0.3, -0.5], [0.1, -0.7]], adjoint="fused", **kw)
    rng = np.random.default_rng(5)
    u = 0.9 * np.sign(rng.normal(size=tape.control_shape)) + 0.05 * rng.normal(size=tape.control_shape)
    u[:, ::3, ::4] = np.sign(u[:, ::3, ::4])  # some exactly at the clip (Warp's subgradient, both adjoints)
    u *= tape.control_mask[:, None, :]
    _, g_tape = tape.gradient(u)
    _, g_fused = fused.gradient(u)
    scale = np.max(np.abs(g_tape))
    assert np.max(np.abs(g_fused - g_tape)) <= FUSED_VS_TAPE_RTOL * scale
    for trial in range(2):
        d = rng.normal(size=u.shape) * tape.control_mask[:, None, :]
        d[np.abs(u) == 1.0] = 0.0  # central differences need the smooth side of the clip
        jp = fused.forward(u + FD_CONTROL_STEP * d).total_J
        jm = fused.forward(u - FD_CONTROL_STEP * d).total_J
        fd = (jp - jm) / (2 * FD_CONTROL_STEP)
        an = np.sum(g_fused * d, axis=(1, 2))
        assert np.all(np.abs(fd - an) <= FD_RTOL * np.abs(an)), (trial, an, fd)


# ------------------------------------------------------------------ (c) the terms

P = physics("float64")
R = wp.float64
RL = wp.types.vector(length=4, dtype=R)
LaneJoint = lane_joint_params("float64", 4)
#: outputs of term_values, in order (value, first, second derivatives of each term)
TERMS = ["B", "B_c", "B_cc", "H", "H_c", "H_cc", "H_ct", "G", "G_p", "G_pp",
         "V", "V_c", "V_p", "V_cc", "V_cp", "V_pp", "V_ct", "target", "target_u", "Rint", "Renv", "Ekin"]


@wp.func
def term_values(c: R, p: R, t: R, u: R, e: wp.vec2d, jp: P.JointParams, l: R, out: wp.array2d(dtype=R), i: int,
                xy: wp.array2d(dtype=R)):
    out[i, 0] = P.bending_potential(c, jp, l)
    out[i, 1] = P.bending_dc(c, jp, l)
    out[i, 2] = P.bending_dc2(c, jp, l)
    out[i, 3] = P.control_potential(c, t, jp, l)
    out[i, 4] = P.control_dc(c, t, jp, l)
    out[i, 5] = P.control_dc2(c, t, jp, l)
    out[i, 6] = P.control_dc_dtarget(c, t, jp, l)
    out[i, 7] = P.curvature_constraint_potential(p, jp, l)
    out[i, 8] = P.curvature_constraint_dp(p, jp, l)
    out[i, 9] = P.curvature_constraint_dp2(p, jp, l)
    out[i, 10] = P.joint_potential_cp(c, p, jp, t, l)
    v_c, v_p = P.joint_dc_dp(c, p, jp, t, l)
    out[i, 11] = v_c
    out[i, 12] = v_p
    v_cc, v_cp, v_pp = P.joint_second_derivatives(c, p, jp, t, l)
    out[i, 13] = v_cc
    out[i, 14] = v_cp
    out[i, 15] = v_pp
    out[i, 16] = P.joint_dc_dtarget(c, p, jp, t, l)
    out[i, 17] = P.control_target(u, jp.alpha, jp.u_bound)
    out[i, 18] = P.control_target_du(u, jp.alpha, jp.u_bound)
    out[i, 19] = P.internal_friction_dissipation(e, jp, l)
    out[i, 20] = P.environmental_dissipation(e, jp)
    out[i, 21] = P.kinetic_energy(e, jp)
    gax, gay, gbx, gby = P.joint_gradients_xy(c, p, t, e[0], jp, t, l)  # any (a, b): compared with the lanes
    xy[i, 0] = gax
    xy[i, 1] = gay
    xy[i, 2] = gbx
    xy[i, 3] = gby


@wp.kernel
def eval_terms(x: wp.array2d(dtype=R), joint: wp.array(dtype=P.JointParams), l: R, out: wp.array2d(dtype=R),
               rates: wp.array2d(dtype=wp.vec2d), xy: wp.array2d(dtype=R)):
    i = wp.tid()
    jp = joint[i]
    e = wp.vec2d(x[i, 4], x[i, 5])
    term_values(x[i, 0], x[i, 1], x[i, 2], x[i, 3], e, jp, l, out, i, xy)
    rates[i, 0] = P.internal_friction_rate(e, jp, l)
    rates[i, 1] = P.environmental_friction(e, jp)
    rates[i, 2] = P.kinetic_energy_dv(e, jp, R(1.0))


@wp.kernel
def eval_joint(ab: wp.array2d(dtype=wp.vec2d), joint: wp.array(dtype=P.JointParams), t: wp.array(dtype=R), l: R,
               value: wp.array(dtype=R), grads: wp.array2d(dtype=wp.vec2d), hess: wp.array2d(dtype=wp.vec2d),
               hess_t: wp.array(dtype=R)):
    i = wp.tid()
    a, b, abar, bbar = ab[i, 0], ab[i, 1], ab[i, 2], ab[i, 3]
    value[i] = P.joint_potential(a, b, joint[i], t[i], l)
    ga, gb = P.joint_gradients(a, b, joint[i], t[i], l)
    grads[i, 0] = ga
    grads[i, 1] = gb
    da, db, dt = P.joint_hessian_product(a, b, abar, bbar, joint[i], t[i], l)
    hess[i, 0] = da
    hess[i, 1] = db
    hess_t[i] = dt


@wp.kernel
def eval_lanes(x: wp.array2d(dtype=RL), joint: wp.array(dtype=LaneJoint), l: R, out: wp.array2d(dtype=RL)):
    """The generic terms on K = 4 lanes (the vector-lane rollout's calls)."""
    i = wp.tid()
    jp = joint[i]
    c, p, t, ex = x[i, 0], x[i, 1], x[i, 2], x[i, 4]
    out[i, 0] = P.bending_dc(c, jp, l)
    out[i, 1] = P.control_dc(c, t, jp, l)
    out[i, 2] = P.curvature_constraint_dp(p, jp, l)
    out[i, 3] = P.curvature_constraint_dp2(p, jp, l)
    out[i, 4] = P.internal_friction_rate(ex, jp, l)
    out[i, 5] = P.environmental_friction(ex, jp)
    v_c, v_p = P.joint_dc_dp(c, p, jp, t, l)
    out[i, 6] = v_c
    out[i, 7] = v_p
    gax, gay, gbx, gby = P.joint_gradients_xy(c, p, t, ex, jp, t, l)
    out[i, 8] = gax
    out[i, 9] = gay
    out[i, 10] = gbx
    out[i, 11] = gby


def _joint_rows(rng, m, discretization="consistent"):
    """m JointParams rows drawn from the tables of arms with random profiles (nonzero everywhere)."""
    p = make_params(N, eps=f"{rng.uniform(0.05, 0.2)}", mu=f"{rng.uniform(0.5, 2)}", nu=f"{rng.uniform(0.2, 1)}",
                    gamma="1e-3", discretization=discretization)
    table = joint_table(p)
    rows = np.zeros(m, dtype=P.JointParams.numpy_dtype())
    k = rng.integers(1, N - 1, m)
    for name in rows.dtype.names:
        rows[name] = np.asarray(table[name])[k]
    return rows, p.link_length


def _points(rng, rows, l):
    """(c, p, target, u, e_x, e_y) with the penalty active at half the points, away from its kink."""
    m = len(rows)
    ratio = np.where(rng.random(m) < 0.5, rng.uniform(0.2, 0.9, m), rng.uniform(1.1, 1.8, m))
    theta = ratio * np.arccos(rows["cos_alpha"]) * rng.choice([-1, 1], m)
    c, p = l**2 * np.sin(theta), l**2 * np.cos(theta)
    u = rng.uniform(-0.95, 0.95, m)
    return np.stack([c, p, rng.uniform(-1, 1, m), u, rng.normal(size=m), rng.normal(size=m)], axis=1)


def _eval(x, rows, l):
    m = len(rows)
    out = wp.zeros((m, len(TERMS)), dtype=R)
    rates = wp.zeros((m, 3), dtype=wp.vec2d)
    xy = wp.zeros((m, 4), dtype=R)
    wp.launch(eval_terms, dim=m, inputs=[wp.array(x, dtype=R), wp.array(rows, dtype=P.JointParams), R(l)],
              outputs=[out, rates, xy])
    return dict(zip(TERMS, out.numpy().T)), rates.numpy(), xy.numpy()


def _central(x, rows, l, col, name, rel=FD_REL_STEP):
    h = rel * np.maximum(np.abs(x[:, col]), 1e-3 * np.abs(x[:, col]).max() + 1e-300)
    xp, xm = x.copy(), x.copy()
    xp[:, col] += h
    xm[:, col] -= h
    return (_eval(xp, rows, l)[0][name] - _eval(xm, rows, l)[0][name]) / (2 * h)


def _close(a, b, what):
    scale = max(np.abs(b).max(), 1e-300)
    assert np.abs(a - b).max() <= FD_RTOL * scale, (what, np.abs(a - b).max() / scale)


@pytest.mark.parametrize("discretization", ["paper", "consistent"])
def test_terms_derivatives_against_central_differences(discretization):
    rng = np.random.default_rng(3)
    rows, l = _joint_rows(rng, 64, discretization)
    x = _points(rng, rows, l)
    t, rates, _ = _eval(x, rows, l)
    gap = rows["cos_alpha"] - x[:, 1] / l**2
    assert np.sum(gap > 0) > 10 and np.sum(gap < 0) > 10  # the penalty acts at some points, not at others
    assert np.all(t["G_pp"][gap < 0] == 0) and np.all(t["G_pp"][gap > 0] > 0)
    C, PP, TGT, U = 0, 1, 2, 3
    # first derivatives = differences of the values; second = differences of the first
    for value, first, second, col in [("B", "B_c", "B_cc", C), ("H", "H_c", "H_cc", C), ("G", "G_p", "G_pp", PP),
                                      ("V", "V_c", "V_cc", C), ("V", "V_p", "V_pp", PP)]:
        _close(t[first], _central(x, rows, l, col, value), f"{first} vs d{value}")
        _close(t[second], _central(x, rows, l, col, first), f"{second} vs d{first}")
    _close(t["H_ct"], _central(x, rows, l, TGT, "H_c"), "H_ct vs dH_c/dtarget")
    _close(t["V_ct"], _central(x, rows, l, TGT, "V_c"), "V_ct vs dV_c/dtarget")
    _close(t["V_cp"], _central(x, rows, l, PP, "V_c"), "V_cp vs dV_c/dp")
    _close(t["target_u"], _central(x, rows, l, U, "target"), "d sin(alpha u)/du")
    # the joint assembly is the sum of the terms
    _close(t["V"], t["B"] + t["H"] + t["G"], "V = B + H + G")
    # friction rates are the gradients of their (quadratic) dissipation functions, kinetic likewise
    for k, name, sign in [(0, "Rint", 1.0), (1, "Renv", -1.0), (2, "Ekin", 1.0)]:
        for comp, col in ((0, 4), (1, 5)):
            _close(sign * rates[:, k, comp], _central(x, rows, l, col, name), f"rate {name}[{comp}]")


def test_joint_hessian_product_against_differences_of_the_gradients():
    rng = np.random.default_rng(8)
    rows, l = _joint_rows(rng, 48)
    x = _points(rng, rows, l)
    theta0 = rng.uniform(-0.3, 0.3, len(rows))  # direction of d_k
    a = l * np.stack([np.sin(theta0), -np.cos(theta0)], axis=1)
    phi = np.arctan2(x[:, 0], x[:, 1])  # turning angle of the point
    rot = theta0 + phi
    b = l * np.stack([np.sin(rot), -np.cos(rot)], axis=1) * rng.uniform(0.999, 1.001, (len(rows), 1))
    dirs = rng.normal(size=(len(rows), 2, 2)) * l
    target = x[:, 2]

    def run(a, b):
        m = len(rows)
        ab = np.stack([a, b, dirs[:, 0], dirs[:, 1]], axis=1)
        val, grads, hess = wp.zeros(m, dtype=R), wp.zeros((m, 2), dtype=wp.vec2d), wp.zeros((m, 2), dtype=wp.vec2d)
        hess_t = wp.zeros(m, dtype=R)
        wp.launch(eval_joint, dim=m, inputs=[wp.array(ab, dtype=wp.vec2d), wp.array(rows, dtype=P.JointParams),
                                             wp.array(target, dtype=R), R(l)], outputs=[val, grads, hess, hess_t])
        return val.numpy(), grads.numpy(), hess.numpy(), hess_t.numpy()

    val, grads, hess, _ = run(a, b)
    eps = FD_REL_STEP
    vp, gp, _, _ = run(a + eps * dirs[:, 0], b + eps * dirs[:, 1])
    vm, gm, _, _ = run(a - eps * dirs[:, 0], b - eps * dirs[:, 1])
    dval = np.sum(grads[:, 0] * dirs[:, 0] + grads[:, 1] * dirs[:, 1], axis=1)
    _close(dval, (vp - vm) / (2 * eps), "joint gradients vs differences of V_k")
    _close(hess, (gp - gm) / (2 * eps), "joint Hessian-vector product vs differences of the gradients")


def test_terms_on_lanes_equal_the_one_arm_terms():
    """The vector-lane rollout calls the same generic terms on wp.vec lanes: lane i equals the
    one-arm evaluation of arm i (to round-off: lanes divide by a shared scalar as a product with its
    reciprocal, physics.divide_by)."""
    rng = np.random.default_rng(4)
    m = 8
    rows, l = _joint_rows(rng, 4 * m)
    x = _points(rng, rows, l)
    lanes = np.zeros(m, dtype=LaneJoint.numpy_dtype())
    for name in P.JointParams.vars:
        lanes[name] = np.asarray(rows[name]).reshape(m, 4)
    xl = x.reshape(m, 4, 6).transpose(0, 2, 1)
    out = wp.zeros((m, 12), dtype=RL)
    wp.launch(eval_lanes, dim=m, inputs=[wp.array(xl, dtype=RL), wp.array(lanes, dtype=LaneJoint), R(l)],
              outputs=[out])
    lane = out.numpy().transpose(0, 2, 1).reshape(4 * m, 12)
    t, rates, xy = _eval(x, rows, l)
    one_arm = np.stack([t["B_c"], t["H_c"], t["G_p"], t["G_pp"], rates[:, 0, 0], rates[:, 1, 0], t["V_c"], t["V_p"]],
                       axis=1)
    one_arm = np.concatenate([one_arm, xy], axis=1)
    scale = np.maximum(np.abs(one_arm).max(axis=0), 1e-300)
    assert np.all(np.abs(lane - one_arm).max(axis=0) <= LANES_RTOL * scale), np.abs(lane - one_arm).max(axis=0) / scale


@wp.kernel
def eval_control_du(u: wp.array(dtype=R), alpha: wp.array(dtype=R), bound: R, out: wp.array2d(dtype=R),
                    lanes_out: wp.array(dtype=RL)):
    i = wp.tid()
    s = P.control_target(u[i], alpha[i], bound)
    out[i, 0] = P.control_target_du(u[i], alpha[i], bound)
    out[i, 1] = P.control_target_du_smooth(s, alpha[i])
    out[i, 2] = R(P.control_target_du_is_smooth(u[i], alpha[i], bound))
    if i % 4 == 0 and i + 3 < u.shape[0]:
        sl = RL()
        al = RL()
        for lane in range(4):
            sl[lane] = P.control_target(u[i + lane], alpha[i + lane], bound)
            al[lane] = alpha[i + lane]
        lanes_out[i // 4] = P.control_target_du_smooth(sl, al)


def test_control_target_du_from_the_target():
    """The fused adjoints' dtarget/du from the stored target sin(alpha u) equals control_target_du
    wherever control_target_du_is_smooth allows it (inside the clip, |alpha u| <= 1), one arm and on
    lanes; the clip's kinks and |alpha u| > 1 are left to control_target_du."""
    rng = np.random.default_rng(9)
    m = 400
    u = np.concatenate([rng.uniform(-1.5, 1.5, m - 8), [1.0, -1.0, 1.0 - 1e-12, -1.0 + 1e-12, 0.0, 0.999, -0.999, 1.2]])
    alpha = np.concatenate([rng.uniform(0.01, 2.0, m - 8), np.full(8, 0.5)])
    out = wp.zeros((m, 3), dtype=R)
    lanes = wp.zeros(m // 4, dtype=RL)
    wp.launch(eval_control_du, dim=m, inputs=[wp.array(u, dtype=R), wp.array(alpha, dtype=R), R(1.0)],
              outputs=[out, lanes])
    exact, smooth, flag = out.numpy().T
    on = flag == 1.0
    assert np.array_equal(on, (np.abs(u) <= 1.0 - 1e-6) & (np.abs(alpha * u) <= 1.0))
    assert on.sum() > m // 4 and (~on).sum() > m // 4
    assert np.all(np.abs(smooth - exact)[on] <= SMOOTH_DU_RTOL * np.abs(exact[on]))
    assert np.array_equal(lanes.numpy().reshape(-1), smooth)
