"""The energy-consistent implicit step (issue 23, item 2: ``scheme="energy"``,
dynamics/kernels/implicit_step.py and physics/terms.joint_discrete_gradient).

(a) its force does exactly the work V(q_n) - V(x) over a step, also where the curvature penalty
switches on or off within it (the midpoint force does not); (b) its Newton Jacobian equals central
differences of its residual; (c) second order in the step; (d) without friction its energy never
rises and loses only the velocity projection's O(h^3) share; (e) it runs issue 23's N = 200 case at
h = dt where the midpoint rule stops, close to the explicit integrator; (f) vector lanes, one arm
per thread and a batch give every arm the same trajectory; (g) bad names are refused; (h) with an
object it converges at second order to the explicit integrator.
"""

import numpy as np
import pytest
import warp as wp

from warp_softarm.dynamics.integrator import TabulatedControl, simulate
from warp_softarm.errors import InputError, SimulationDiverged
from warp_softarm.model.params import make_params

WORK_TOL = 1e-12       # |F . dx - (V(q_n) - V(x))| / max |V|: round-off (measured ~1e-15)
JAC_TOL = 1e-7         # |J - J_fd| / max |J - I|: central differences at e = 1e-6
ORDER_TOL = 0.3        # on the observed order between successive halvings (second order: 2)
ENERGY_RISE_TOL = 1e-10   # the largest rise of E between frames, relative: Newton's tolerance, not the scheme
ENERGY_LOSS_TOL = 1e-5    # the total loss over T = 5 without friction from kappa0 = 1, relative (measured 4.4e-7)
LOCAL_RATIO = 2.5      # error reduction per 10x rtol with the local estimate (rtol^(2/3): 4.6; measured 3.7, 4.3)
LANES_Q_TOL = 1e-12    # vector lanes against one arm per thread (float64 round-off over 200 steps)
TIP_200_TOL = 2e-2     # tip against the explicit integrator, N = 200 at h = dt (both schemes' time errors on waves
                       # h does not resolve; measured 1.03e-2, the midpoint rule 6.6e-3 until it stops)


def _chain(n, angles):
    d = np.stack([np.sin(angles), -np.cos(angles)], -1) / n
    return np.concatenate([np.zeros((1, 2)), np.cumsum(d, 0)])


def _kernels(scheme):
    from warp_softarm.dynamics.kernels.implicit_step import implicit_kernels

    IK = implicit_kernels("float64", 0, scheme)
    P, CT = IK.physics, IK.contact
    R = P.real

    @wp.kernel(enable_backward=False, module="unique")
    def residual(joint: P.JointRows, link_length: R, n: int, step: R, q_old: P.Vec2Rows, v_old: P.Vec2Rows,
                 x: P.Vec2Rows, lam: P.RealRows, target: P.RealRows, y: P.Vec2Rows, vh: P.Vec2Rows,
                 force: P.Vec2Rows, fric: P.Vec2Rows, rhs: P.RealRows):
        i = wp.tid()
        IK.step_residual_at(CT.Obstacle(), joint, 0, i, 1, n, step, link_length, q_old, v_old, x, lam, target, y,
                            vh, force, fric, rhs)

    @wp.kernel(enable_backward=False, module="unique")
    def jacobian(joint: P.JointRows, link_length: R, n: int, step: R, q_old: P.Vec2Rows, x: P.Vec2Rows,
                 lam: P.RealRows, target: P.RealRows, y: P.Vec2Rows, vh: P.Vec2Rows, band: wp.array3d(dtype=R)):
        i = wp.tid()
        IK.midpoint_state(i, n, step, q_old, x, y, vh)
        IK.assemble_step_jacobian(CT.Obstacle(), 1, joint, 0, i, n, step, link_length, q_old, y, x, lam, target,
                                  band)

    @wp.kernel(enable_backward=False, module="unique")
    def work(joint: P.JointRows, link_length: R, n: int, step: R, q_old: P.Vec2Rows, x: P.Vec2Rows,
             target: P.RealRows, y: P.Vec2Rows, vh: P.Vec2Rows, force: P.Vec2Rows, out: wp.array(dtype=R)):
        """out = (F . (x - q_n), V(q_n), V(x)) with the scheme's conservative force."""
        i = wp.tid()
        IK.midpoint_state(i, n, step, q_old, x, y, vh)
        if wp.static(scheme == "energy"):
            IK.discrete_gradient_forces(joint, 0, i, n, q_old, x, y, target, link_length, force)
        else:
            IK.layout.conservative_forces(joint, 0, i, y, target, n, link_length, force)
        w = R(0.0)
        v0 = R(0.0)
        v1 = R(0.0)
        a0 = P.clamp_ghost_link(link_length)
        a1 = a0
        for k in range(n):
            b0 = q_old[i, k + 1] - q_old[i, k]
            b1 = x[i, k + 1] - x[i, k]
            v0 += P.joint_potential(a0, b0, joint[0, k], target[i, k], link_length)
            v1 += P.joint_potential(a1, b1, joint[0, k], target[i, k], link_length)
            w += wp.dot(force[i, k + 1], x[i, k + 1] - q_old[i, k + 1])
            a0 = b0
            a1 = b1
        out[0] = w
        out[1] = v0
        out[2] = v1

    return residual, jacobian, work


def _penalty_state(n=12, seed=3):
    """A chain bent past the curvature bound at some joints, and an x that switches the penalty on at
    some joints and off at others (and keeps it on and off elsewhere), on the constraint to 1e-3 l."""
    p = make_params(n)
    rng = np.random.default_rng(seed)
    alpha = np.asarray(p.alpha, dtype=float)[:n]
    # joint angles theta_k around the bound: some inside, some beyond, then moved across it
    rel0 = alpha * (1.0 + 0.35 * rng.choice([-1.0, 1.0], n) + 0.05 * rng.standard_normal(n))
    rel1 = rel0 + alpha * 0.5 * rng.choice([-1.0, 0.0, 1.0], n)
    signs = rng.choice([-1.0, 1.0], n)
    q_old = _chain(n, np.cumsum(signs * rel0))
    x = _chain(n, np.cumsum(signs * rel1)) + 1e-3 * rng.standard_normal((n + 1, 2)) / n
    x[0] = 0.0
    return p, q_old, x, rel0, rel1, alpha


def _launch_work(scheme, p, q_old, x, target):
    from warp_softarm.physics.table import build_model

    _, _, work = _kernels(scheme)
    m = build_model([p], precision="float64")
    n = p.nodes
    V = wp.vec2d

    def vec(a):
        return wp.array(np.ascontiguousarray(a[None]), dtype=V)

    out = wp.zeros(3, dtype=wp.float64)
    wp.launch(work, dim=1, inputs=[m.joint, m.link_length, n, 1e-3, vec(q_old), vec(x),
                                   wp.array(target[None], dtype=wp.float64), vec(q_old), vec(q_old), vec(q_old), out])
    return out.numpy()


def test_discrete_gradient_does_the_exact_work():
    """sum_j F_j . (x_j - q_j) = V(q_n) - V(x) for the energy-consistent force, where the penalty is on
    in both states, off in both, and switched on and off within the step (its secant); the midpoint
    force F(y) misses by far more (the test can fail)."""
    p, q_old, x, rel0, rel1, alpha = _penalty_state()
    n = p.nodes
    on0, on1 = rel0 > alpha, rel1 > alpha
    assert (on0 & ~on1).sum() >= 1 and (~on0 & on1).sum() >= 1 and (on0 & on1).sum() >= 1, (on0, on1)
    target = 0.3 * np.sin(np.arange(n + 1))
    w, v0, v1 = _launch_work("energy", p, q_old, x, target)
    scale = max(abs(v0), abs(v1))
    assert abs(v0 - v1) > 1e-3 * scale            # the step does work
    assert abs(w - (v0 - v1)) <= WORK_TOL * scale, (w, v0 - v1)
    wm, _, _ = _launch_work("midpoint", p, q_old, x, target)
    assert abs(wm - (v0 - v1)) > 1e3 * WORK_TOL * scale, (wm, v0 - v1)


@pytest.mark.parametrize("scheme", ["midpoint", "energy"])
def test_step_jacobian_matches_finite_differences(scheme):
    """J = d(residual)/d(x, Lambda) of the scheme's residual at a state where the penalty switches within
    the step and the multipliers are large (the energy-consistent impulse's geometric term), h = 1e-2,
    against central differences; the two schemes' Jacobians differ by far more than the tolerance."""
    from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH
    from warp_softarm.physics.table import build_model

    p, q_old, x, _, _, _ = _penalty_state()
    n = p.nodes
    rng = np.random.default_rng(5)
    v_old = 0.3 * rng.standard_normal(q_old.shape)
    v_old[0] = 0.0
    lam = 2e-2 * rng.standard_normal(n + 1)
    target = 0.2 * np.sin(np.arange(n + 1))
    step = 1e-2
    m = build_model([p], precision="float64")
    V = wp.vec2d

    def vec(a):
        return wp.array(np.ascontiguousarray(a[None]), dtype=V)

    def scratch():
        return wp.zeros((1, n + 1), dtype=V)

    tg = wp.array(target[None], dtype=wp.float64)

    def dense(kernels):
        residual, jacobian, _ = kernels

        def rhs_at(xx, ll):
            rhs = wp.zeros((1, 3 * n), dtype=wp.float64)
            wp.launch(residual, dim=1, inputs=[m.joint, m.link_length, n, step, vec(q_old), vec(v_old), vec(xx),
                                               wp.array(ll[None], dtype=wp.float64), tg, scratch(), scratch(),
                                               scratch(), scratch(), rhs])
            return rhs.numpy()[0]

        band = wp.zeros((1, 3 * n, BAND_WIDTH), dtype=wp.float64)
        wp.launch(jacobian, dim=1, inputs=[m.joint, m.link_length, n, step, vec(q_old), vec(x),
                                           wp.array(lam[None], dtype=wp.float64), tg, scratch(), scratch(), band])
        b = band.numpy()[0]
        half = (BAND_WIDTH - 1) // 2
        J = np.zeros((3 * n, 3 * n))
        for r in range(3 * n):
            for c in range(max(0, r - half), min(3 * n, r + half + 1)):
                J[r, c] = b[r, c - r + half]
        e = 1e-6
        J_fd = np.zeros_like(J)
        for j in range(1, n + 1):
            for comp in range(3):
                cols = []
                for sign in (1.0, -1.0):
                    xx, ll = x.copy(), lam.copy()
                    if comp < 2:
                        xx[j, comp] += sign * e
                    else:
                        ll[j] += sign * e
                    cols.append(rhs_at(xx, ll))
                J_fd[:, 3 * (j - 1) + comp] = -(cols[0] - cols[1]) / (2 * e)
        return J, J_fd

    J, J_fd = dense(_kernels(scheme))
    scale = np.abs(J - np.eye(3 * n) * (np.arange(3 * n) % 3 != 2)).max()
    assert np.abs(J - J_fd).max() <= JAC_TOL * scale, (np.abs(J - J_fd).max(), scale)
    other, _ = dense(_kernels("energy" if scheme == "midpoint" else "midpoint"))
    assert np.abs(J - other).max() > 1e3 * JAC_TOL * scale


def _ramp_control(p, T=0.5, amplitude=0.6):
    ts = np.linspace(0.0, T, 101)
    return TabulatedControl(ts, amplitude * np.cos(3 * p.s)[None, :] * np.sin(2 * np.pi * ts / T)[:, None] ** 2)


def test_tip_converges_at_second_order_in_the_step():
    """Paper parameters, N = 20, h = 4e-3 ... 5e-4 against h = 6.25e-5 (as the midpoint rule's test)."""
    p = make_params(20)
    u = _ramp_control(p)

    def tip(substeps):
        return simulate(p, u, T=0.5, dt=4e-3, substeps=substeps, integrator="implicit", scheme="energy").tip[:, 0]

    ref = tip(64)
    errs = [np.max(np.linalg.norm(tip(s) - ref, axis=1)) for s in (1, 2, 4, 8)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - 2.0) < ORDER_TOL), f"orders {orders}, errors {errs}"


def _energy(p, kappa0, substeps, scheme):
    tr = simulate(p, 0.0, T=5.0, dt=1e-2, substeps=substeps, initial_kappa=np.full(p.nodes + 1, kappa0),
                  integrator="implicit", scheme=scheme)
    e = tr.total_energy[:, 0]
    return e, tr


def test_energy_without_friction_never_rises():
    """beta = gamma = 0, T = 5 at h = 1e-3 and 5e-4. Released from kappa0 = 1 (the penalty off): the
    energy never rises between frames beyond Newton's tolerance, and its only change, the velocity
    projection's loss, is below ENERGY_LOSS_TOL and third order (measured 4.4e-7, 5.5e-8). From
    kappa0 = 5 the penalty switches on near the base (its bound is kappa 5.7 at joint 0): the energy
    still never rises and loses 5.9e-2, 9.3e-3 (the projection damps the collisions h does not
    resolve; 6.4x per halving), where the midpoint rule gains up to 1.5e-2 (measured; asserted > 0)."""
    p = make_params(20, beta="0", gamma="0")
    smooth, stiff = [], []
    for substeps in (10, 20):
        e, _ = _energy(p, 1.0, substeps, "energy")
        assert np.max(np.diff(e)) / e[0] < ENERGY_RISE_TOL
        smooth.append((e[0] - e[-1]) / e[0])
        e, tr = _energy(p, 5.0, substeps, "energy")
        assert np.max(np.diff(e)) / e[0] < ENERGY_RISE_TOL
        stiff.append((e[0] - e[-1]) / e[0])
    assert 0.0 < smooth[0] < ENERGY_LOSS_TOL and smooth[1] < smooth[0] / 6, smooth
    assert stiff[1] < stiff[0] / 4, stiff
    # the penalty was on: some joint beyond its bound on some frame
    d = np.diff(tr.q[:, 0], axis=1)
    ghost = np.broadcast_to(np.array([0.0, -1.0 / 20]), (d.shape[0], 1, 2))
    d = np.concatenate([ghost, d], axis=1)
    cos_theta = np.sum(d[:, :-1] * d[:, 1:], -1) * 400.0
    assert np.any(cos_theta < np.cos(np.asarray(p.alpha)[:20])[None, :]), "the penalty never switched on"
    e, _ = _energy(p, 5.0, 10, "midpoint")
    assert np.max(np.diff(e)) / e[0] > 1e-4     # the midpoint rule does gain energy here


def test_runs_at_200_nodes_where_the_midpoint_rule_stops():
    """Issue 23's u = 0.6 sin(2 pi t/1.5)(1 - s^2), paper profiles, N = 200, h = dt = 1e-3: the midpoint
    rule stops at t = 1.125 (its growing Nyquist mode, docs/dynamics.md); the energy-consistent step
    runs past it, its tip within TIP_200_TOL of the explicit integrator over T = 1.3 (measured 1.03e-2)."""
    from warp_softarm.config import setup_from_config

    T = 1.3
    setup = setup_from_config({"nodes": 200, "T": T, "dt": 1e-3, "control": {"u": "0.6*sin(2*pi*t/1.5)*(1-s**2)"}})
    with pytest.raises(SimulationDiverged, match="t = 1.1"):
        simulate(setup.params, setup.control, T=T, dt=1e-3, record_every=10, integrator="implicit")
    im = simulate(setup.params, setup.control, T=T, dt=1e-3, record_every=10, integrator="implicit", scheme="energy")
    assert im.substeps == 1 and im.stable_step["scheme"] == "energy"
    ex = simulate(setup.params, setup.control, T=T, dt=1e-3, record_every=10)
    dev = np.linalg.norm(im.tip[:, 0] - ex.tip[:, 0], axis=1).max()
    assert dev < TIP_200_TOL, dev
    assert im.link_error.max() < 1e-11


def test_layouts_and_batch_give_every_arm_its_trajectory():
    """Three arms with different controls: vector lanes (one group) against one arm per thread agree to
    round-off, and in lanes an arm alone is bit for bit the same arm in the batch; adaptive steps (the
    one-solve estimate) too."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    p = make_params(16)
    ts = np.linspace(0.0, 0.4, 41)
    amps = np.array([0.5, 0.9, -0.7])
    values = amps[:, None, None] * np.sin(2 * np.pi * ts / 0.4)[None, :, None] * np.cos(2 * p.s)[None, None, :]

    def run(vals, lanes, rtol=None, estimator=None):
        tab = TabulatedControl(ts, vals) if vals.ndim == 3 else TabulatedControl(ts, vals[None])
        B = tab.values.shape[0]
        ro = ImplicitRollout(build_model([p]), as_tabulated(tab, p.nodes), initial_positions(p, B),
                             targets=np.zeros((1, 2)), dt=2e-3, substeps=1, lanes=lanes, rtol=rtol, scheme="energy",
                             estimator=estimator)
        ro.advance(200)
        ro.check()
        return ro.state.numpy()[0]

    # the fixed step and the one-solve estimate (step doubling's layouts: the midpoint rule's tests,
    # the same kernel code)
    for rtol, estimator in ((None, None), (1e-5, "local")):
        batch_lanes = run(values, 4, rtol, estimator)
        batch_one = run(values, 0, rtol, estimator)
        assert np.abs(batch_lanes - batch_one).max() < LANES_Q_TOL
        for b in range(3):
            alone = run(values[b], 4, rtol, estimator)
            assert np.array_equal(alone[0], batch_lanes[b])


def test_bad_scheme_is_refused_by_name():
    p = make_params(8)
    with pytest.raises(InputError, match="scheme"):
        simulate(p, 0.1, T=0.01, dt=1e-3, integrator="implicit", scheme="rk4")
    with pytest.raises(InputError, match="scheme"):
        simulate(p, 0.1, T=0.01, dt=1e-3, scheme="energy")


def test_pressed_on_circle_converges_to_the_explicit():
    """With an object (F_obs(y) and its Hessian, as the midpoint rule): the arm curled onto a circle
    (N = 16, u = 0.8, tau_c = 1e-3, T = 0.4) converges at second order to the explicit integrator at
    32 substeps: max |q - q_ref| 3.3e-3, 1.0e-3, 2.4e-4 at h = 1e-3, 5e-4, 2.5e-4 (measured; the
    midpoint rule's 3.2e-3, 9.3e-4, 2.4e-4)."""
    from warp_softarm.statics.grasp import Circle

    p = make_params(16)
    pressed = dict(obstacle=Circle((0.3, -0.6), 0.15), obstacle_tau=1e-3, T=0.4, dt=1e-3)
    ref = simulate(p, 0.8, substeps=32, **pressed)
    errors = []
    for substeps in (1, 2, 4):
        im = simulate(p, 0.8, substeps=substeps, integrator="implicit", scheme="energy", **pressed)
        assert im.obstacle_energy.max() > 0.1          # pressed against it
        errors.append(np.abs(im.q - ref.q).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 3.0), (errors, ratios)


def test_local_error_estimate_controls_the_error():
    """The energy-consistent step's default adaptive estimate ("local", one solve per step;
    implicit_step.ESTIMATORS): on the order test's control (N = 20, h_max = 1e-3), every 10x smaller
    rtol divides the tip's error against a converged run by >= LOCAL_RATIO (error ~ rtol^(2/3): 4.6;
    measured 6.8e-4, 1.8e-4, 4.2e-5 at rtol 1e-5, 1e-6, 1e-7) with more, smaller steps; the
    estimate is recorded, and it refuses without rtol."""
    p = make_params(20)
    u = _ramp_control(p)
    ref = simulate(p, u, T=0.5, dt=4e-3, substeps=64, integrator="implicit", scheme="energy").tip[:, 0]
    errors, steps = [], []
    for rtol in (1e-5, 1e-6, 1e-7):
        tr = simulate(p, u, T=0.5, dt=4e-3, integrator="implicit", scheme="energy", rtol=rtol)
        assert tr.stable_step["estimator"] == "local"
        errors.append(np.abs(tr.tip[:, 0] - ref).max())
        steps.append(tr.stable_step["accepted_steps"])
        assert tr.stable_step["min_step"] < tr.stable_step["max_step"] == 1e-3
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > LOCAL_RATIO), (errors, ratios)
    assert steps[0] < steps[1] < steps[2], steps
    with pytest.raises(InputError, match="estimator"):
        simulate(p, u, T=0.01, dt=1e-3, integrator="implicit", scheme="energy", estimator="local")
