"""Obstacles in the implicit step (issue 23, item 6): the contact term's one definition
(physics/contact.py) in the midpoint force F(y) of the step's residual and its Hessian in the
Newton Jacobian (dynamics/kernels/implicit_step.py).

(a) the Jacobian with contact active equals central differences of the residual (circle and
rectangle, joint and Gauss quadratures, points on both nodes of a link); (b) an arm pressed
against a circle: the implicit trajectory converges at second order to the explicit integrator's
(a 32-substep reference), penetration and obstacle energy with it; (c) both layouts, float32,
adaptive steps, and batch independence with and without an object in the batch; (d) contact
damping is refused by name.
"""

import numpy as np
import pytest
import warp as wp

from warp_softarm.dynamics.integrator import simulate
from warp_softarm.errors import InputError
from warp_softarm.model.params import make_params
from warp_softarm.physics.contact import obstacle_struct
from warp_softarm.statics.grasp import Circle, Rectangle

JAC_TOL = 1e-7        # |J - J_fd| / max |obstacle part of J| (central differences at e = 1e-6: 0.7-2.1e-10 measured)
IMPLICIT_ORDER_RATIO = 3.0   # the difference to the reference falls >= 3x per halving of h (second order:
                             # 4; measured 3.38 and 3.84 from h = 1e-3 to 2.5e-4)
PRESSED = dict(obstacle=Circle((0.3, -0.6), 0.15), obstacle_tau=1e-3, T=0.4, dt=1e-3)
PRESSED_U = 0.8       # the arm curls onto the circle: 0.10 deep at its deepest, obstacle energy up to 0.485
LANES_Q_TOL = 1e-9    # vector lanes vs one arm per thread: the same map to Newton's tolerance (1e-10 l)


def _jacobian_kernels():
    """(residual, jacobian) kernels on the implicit step's own functions, one arm per thread, float64."""
    from warp_softarm.dynamics.kernels.implicit_step import implicit_kernels

    IK = implicit_kernels("float64", 0)
    P, L, CT = IK.physics, IK.layout, IK.contact
    R = P.real

    @wp.kernel(enable_backward=False, module="unique")
    def residual(ob: CT.Obstacle, joint: P.JointRows, link_length: R, n: int, step: R, q_old: P.Vec2Rows,
                 v_old: P.Vec2Rows, x: P.Vec2Rows, lam: P.RealRows, target: P.RealRows, y: P.Vec2Rows,
                 vh: P.Vec2Rows, force: P.Vec2Rows, fric: P.Vec2Rows, rhs: P.RealRows):
        i = wp.tid()
        IK.midpoint_state(i, n, step, q_old, x, y, vh)
        L.conservative_forces(joint, 0, i, y, target, n, link_length, force)
        if ob.active != 0:
            L.obstacle_forces(ob, i, 1, y, force)
        L.friction_forces(joint, 0, i, vh, n, link_length, fric)
        IK.step_residual(joint, 0, i, n, step, link_length, q_old, v_old, x, lam, force, fric, rhs)

    @wp.kernel(enable_backward=False, module="unique")
    def jacobian(ob: CT.Obstacle, joint: P.JointRows, link_length: R, n: int, step: R, q_old: P.Vec2Rows,
                 x: P.Vec2Rows, target: P.RealRows, y: P.Vec2Rows, vh: P.Vec2Rows, band: wp.array3d(dtype=R)):
        i = wp.tid()
        IK.midpoint_state(i, n, step, q_old, x, y, vh)
        IK.assemble_jacobian_contact(ob, 1, joint, 0, i, n, step, link_length, q_old, y, x, target, band)

    return residual, jacobian


def _residual_and_jacobian(p, ob, q_old, v_old, x, lam, target, step):
    """(-residual (3N,), J dense (3N, 3N)) of one arm at (x, Lambda)."""
    from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH
    from warp_softarm.physics.table import build_model

    residual, jacobian = _jacobian_kernels()
    m = build_model([p], precision="float64")
    n = p.nodes
    V = wp.vec2d

    def vec(a):
        return wp.array(np.ascontiguousarray(a[None]), dtype=V)

    def scratch():
        return wp.zeros((1, n + 1), dtype=V)

    tg = wp.array(target[None], dtype=wp.float64)

    def rhs_at(xx, ll):
        rhs = wp.zeros((1, 3 * n), dtype=wp.float64)
        wp.launch(residual, dim=1, inputs=[ob, m.joint, m.link_length, n, step, vec(q_old), vec(v_old), vec(xx),
                                           wp.array(ll[None], dtype=wp.float64), tg, scratch(), scratch(),
                                           scratch(), scratch(), rhs])
        return rhs.numpy()[0]

    band = wp.zeros((1, 3 * n, BAND_WIDTH), dtype=wp.float64)
    wp.launch(jacobian, dim=1, inputs=[ob, m.joint, m.link_length, n, step, vec(q_old), vec(x), tg, scratch(),
                                       scratch(), band])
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
            # rhs = -residual
            J_fd[:, 3 * (j - 1) + comp] = -(cols[0] - cols[1]) / (2 * e)
    return rhs_at(x, lam), J, J_fd


@pytest.mark.parametrize("discretization", ["consistent", "paper"])
@pytest.mark.parametrize("shape", ["circle", "rectangle"])
def test_jacobian_with_obstacle_matches_finite_differences(shape, discretization):
    """J = d(residual)/d(x, Lambda) with the obstacle term active (several points inside, the
    circle's curvature term, a rectangle's edges and corners), against central differences of the
    step's residual: entry by entry to JAC_TOL of the obstacle's part, which is large at h = 1e-2
    (0.3-0.9 of the identity). Without its Hessian the Jacobian misses exactly that part."""
    n = 12
    p = make_params(n, discretization=discretization)
    obj = Circle((0.05, -0.55), 0.2) if shape == "circle" else Rectangle((0.05, -0.5), 0.2, 0.12)
    rng = np.random.default_rng(11)
    # a chain through the object, on its links (a state the step meets), then moved off them a little
    angles = 0.25 * np.sin(np.linspace(0.0, 5.0, n)) + 0.05 * rng.standard_normal(n)
    d = np.stack([np.sin(angles), -np.cos(angles)], -1) / n
    q_old = np.concatenate([np.zeros((1, 2)), np.cumsum(d, 0)])
    x = q_old + 0.01 * rng.standard_normal(q_old.shape) / n
    x[0] = 0.0
    v_old = 0.3 * rng.standard_normal(q_old.shape)
    v_old[0] = 0.0
    lam = 1e-3 * rng.standard_normal(n + 1)
    target = 0.2 * np.sin(np.arange(n + 1))
    y = 0.5 * (q_old + x)
    phi = obj.signed_distance(y)
    assert (phi[1:] < 0).sum() >= 3 and (phi[1:] > 0).sum() >= 3, phi
    step = 1e-2
    ob = obstacle_struct(obj, [p], 1, tau=1e-4)
    free = obstacle_struct(None, [p], 1, tau=1e-4)
    _, J, J_fd = _residual_and_jacobian(p, ob, q_old, v_old, x, lam, target, step)
    _, J0, J0_fd = _residual_and_jacobian(p, free, q_old, v_old, x, lam, target, step)
    part = np.abs(J - J0).max()
    assert part > 1e-2, part                                   # the contact is in the Jacobian
    assert np.abs(J - J_fd).max() <= JAC_TOL * part, (np.abs(J - J_fd).max(), part)
    assert np.abs(J0 - J0_fd).max() <= JAC_TOL * part
    if discretization == "consistent":
        # Gauss points couple a link's two nodes: off-diagonal node blocks (3 rows apart) carry contact
        off = np.abs(np.diagonal(J - J0, offset=3)).max()
        assert off > 1e-3 * part, off


def test_pressed_on_circle_converges_to_the_explicit():
    """The arm curled onto a circle (paper friction, N = 16, u = 0.8, tau_c = 1e-3, T = 0.4, 0.10 deep
    at the deepest): against the explicit integrator at 32 substeps (its own error ~2e-5), the
    implicit step's max |q - q_ref| over the frames falls at second order, 3.2e-3, 9.3e-4, 2.4e-4 at
    h = 1e-3, 5e-4, 2.5e-4 (the explicit's at the same substeps: 3.5e-3, 1.1e-3, 3.5e-4); the deepest
    penetration and the largest obstacle energy follow (2.4e-6 and 2.3e-5 off at h = 5e-4)."""
    p = make_params(16)
    circle = PRESSED["obstacle"]
    ref = simulate(p, PRESSED_U, substeps=32, **PRESSED)
    depth_ref = circle.signed_distance(ref.q[:, 0]).min()
    energy_ref = ref.obstacle_energy.max()
    assert depth_ref < -0.05 and energy_ref > 0.1   # pressed against it
    errors = []
    for substeps in (1, 2, 4):
        im = simulate(p, PRESSED_U, substeps=substeps, integrator="implicit", **PRESSED)
        assert im.obstacle_energy.max() > 0.1
        errors.append(np.abs(im.q - ref.q).max())
        if substeps >= 2:
            assert abs(circle.signed_distance(im.q[:, 0]).min() - depth_ref) < 1e-5
            assert abs(im.obstacle_energy.max() - energy_ref) < 1e-4 * energy_ref
        ex = simulate(p, PRESSED_U, substeps=substeps, **PRESSED)
        # within the explicit's own time error at the same step
        assert errors[-1] < 1.2 * np.abs(ex.q - ref.q).max(), (substeps, errors[-1])
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > IMPLICIT_ORDER_RATIO), (errors, ratios)


def _rollout_state(params, u, obstacle, *, lanes, precision="float64", rtol=None, intervals=60):
    """(q, qd) of an ImplicitRollout with the obstacle struct of ``obstacle`` (one or B objects or None)."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    plist = params if isinstance(params, list) else [params]
    tab = as_tabulated(u, plist[0].nodes)
    B = max(len(plist), tab.values.shape[0])
    ob = None if obstacle is None else obstacle_struct(obstacle, plist, B, tau=1e-3, precision=precision)
    ro = ImplicitRollout(build_model(plist, precision=precision), tab, initial_positions(plist[0], B),
                         targets=np.zeros((1, 2)), dt=2e-3, substeps=1, lanes=lanes, rtol=rtol, obstacle=ob)
    ro.advance(intervals)
    ro.check()
    q, qd = ro.state.numpy()
    return q, qd, ro.measure()["obstacle"] if ob is not None else None, ro.newton_iterations, ro.factorizations


def test_layouts_precisions_adaptive_and_batch_independence():
    """Five arms, three against objects (a circle, a rectangle, the circle at another control) and two
    whose object is far away: the vector lanes integrate the one-arm kernel's map (q to Newton's
    tolerance, the same Newton iterations and factorizations), float32 follows float64, adaptive
    steps run the contact, and an arm out of contact in a batch with contact is bit for bit the
    arm in a batch without any object."""
    p = make_params(16)
    far = Circle((5.0, 5.0), 0.1)
    objs = [PRESSED["obstacle"], Rectangle((0.3, -0.5), 0.2, 0.12), far, PRESSED["obstacle"], far]
    u = np.stack([np.full(17, a) for a in (0.8, 0.8, 0.8, 0.5, -0.6)])
    one = _rollout_state(p, u, objs, lanes=0)
    # at t = 0.12 arms 1 and 3 press on their objects (energy 0.22, 0.45); arm 0 has hit its circle and
    # bounced off (0 now, 0.08 from the free arm)
    assert np.all(one[2][[1, 3]] > 0.1) and np.all(one[2][[2, 4]] == 0), one[2]
    lanes = _rollout_state(p, u, objs, lanes=None)
    assert np.abs(lanes[0] - one[0]).max() < LANES_Q_TOL
    # the same Newton solves: iterations and refactorizations (a Jacobian off in one layout would differ)
    np.testing.assert_array_equal(lanes[3], one[3])
    np.testing.assert_array_equal(lanes[4], one[4])
    # the explicit integrator at h = 3.1e-5 (64 substeps of dt = 2e-3) as the reference at t = 0.12
    ref = simulate([p] * 5, u, T=0.12, dt=2e-3, substeps=64, obstacle=objs, obstacle_tau=1e-3).q[-1]
    # the fixed step h = 2e-3: measured 0.4-2.2e-3 from it (the rectangle's arm the most)
    assert np.abs(one[0] - ref).max() < 3e-3
    for layout in (0, None):
        free = _rollout_state(p, u, None, lanes=layout)
        # contact changed the arms that touch, not the others
        assert np.abs(free[0][[0, 1, 3]] - one[0][[0, 1, 3]]).max() > 1e-2
        with_objects = one if layout == 0 else lanes
        np.testing.assert_array_equal(with_objects[0][[2, 4]], free[0][[2, 4]])
        np.testing.assert_array_equal(with_objects[1][[2, 4]], free[1][[2, 4]])
        f32 = _rollout_state(p, u, objs, lanes=layout, precision="float32")
        assert np.abs(f32[0] - one[0]).max() < 5e-5    # measured 5.5e-6
        adaptive = _rollout_state(p, u, objs, lanes=layout, rtol=1e-6)
        # steps set by accuracy through the contact: measured 0.4-4.9e-4 from the reference (not monotone in
        # rtol on the rectangle's arm, whose corners' medial axis the arm crosses: physics/contact.py)
        assert np.abs(adaptive[0] - ref).max() < 1e-3


def test_contact_damping_is_refused_and_the_adjoint_still_refuses():
    p = make_params(8)
    circle = Circle((0.0, -0.5), 0.1)
    with pytest.raises(InputError, match="obstacle_friction"):
        simulate(p, 0.1, T=0.01, dt=1e-3, obstacle=circle, obstacle_friction=1.0, integrator="implicit")
    from warp_softarm.control.adjoint import DynamicObjective

    with pytest.raises(InputError, match="integrator"):
        DynamicObjective(p, T=0.01, dt=1e-3, obstacle=circle, integrator="implicit")
