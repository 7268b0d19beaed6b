"""The object as an obstacle in the dynamics (physics/contact.py, issue 13 part 2).

(a) the obstacle force is minus the gradient of its potential and the adjoint's Hessian-vector
product is the force's derivative (central differences; circle, rectangle, concave polygon, points
inside and outside); (b) without friction the total energy (kinetic + internal + obstacle) of an
arm swinging into a circle is conserved to second order; (c) the static grasp optimum of paper
Test 5, simulated with its object under its time-constant control, settles on the static shape
within the static solution's penetration depth (in distance to the object, docs/dynamics.md);
(d) the gradient of J with contact active and friction on (the arm's and the contact damping)
matches central differences, and the fused and lanes adjoints match the tape.
"""

import warnings

import numpy as np
import pytest
import warp as wp

from warp_softarm.control.adjoint import DynamicObjective
from warp_softarm.dynamics.integrator import simulate
from warp_softarm.errors import InputError
from warp_softarm.model.params import make_params
from warp_softarm.model.presets import get_preset, params_from_preset
from warp_softarm.physics.contact import contact, obstacle_struct
from warp_softarm.statics.grasp import Circle, Polygon, Rectangle, object_from_spec, solve_grasp

#: a concave polygon (a notch from the top) across the arm's straight shape (x = 0, y in [-1, 0])
NOTCHED = Polygon([(-0.1, -0.3), (0.4, -0.3), (0.4, -0.8), (0.15, -0.5), (-0.1, -0.8)])
OBJECTS = {"circle": Circle((0.05, -0.55), 0.2), "rectangle": Rectangle((0.05, -0.5), 0.2, 0.12), "concave": NOTCHED}


def _arrays(q):
    K = contact("float64")
    return K, wp.array(np.ascontiguousarray(q), dtype=K.types.vec2)


def _energy(K, ob, q):
    qa = _arrays(q)[1]
    out = wp.zeros(q.shape[0], dtype=wp.float64)
    wp.launch(K.obstacle_energy_kernel, dim=q.shape[0], inputs=[ob, qa], outputs=[out])
    return out.numpy()


def _force(K, ob, q):
    qa = _arrays(q)[1]
    f = wp.zeros(q.shape[:2], dtype=K.types.vec2)
    wp.launch(K.add_obstacle_forces_kernel, dim=q.shape[0], inputs=[ob, qa, f])
    return f.numpy()


def _force_adjoint(K, ob, q, fbar):
    qa = _arrays(q)[1]
    qbar = wp.zeros(q.shape[:2], dtype=K.types.vec2)
    wp.launch(K.obstacle_force_adjoint_kernel, dim=q.shape[0],
              inputs=[ob, qa, wp.array(np.ascontiguousarray(fbar), dtype=K.types.vec2), qbar])
    return qbar.numpy()


@pytest.mark.parametrize("discretization", ["consistent", "paper"])
def test_force_is_minus_gradient_of_potential(discretization):
    """F_obs = -dV_obs/dq and d(F_obs . fbar)/dq = the adjoint's qbar, by central differences, per arm
    with its own object (rows: circle, rectangle, concave polygon), joints inside and outside."""
    p = make_params(12, discretization=discretization)
    names = list(OBJECTS)
    rng = np.random.default_rng(3)
    # a wavy chain through the objects (not on the link constraint: the term is a function of q)
    s = np.linspace(0, 1, 13)
    base = np.stack([0.08 * np.sin(7 * s), -s], -1)
    q = np.stack([base + 0.02 * rng.standard_normal(base.shape) for _ in names])
    q[:, 0] = 0.0
    ob = obstacle_struct([OBJECTS[k] for k in names], [p], len(names), tau=1e-2)
    K = contact("float64")
    for i, name in enumerate(names):
        phi = OBJECTS[name].signed_distance(q[i])
        assert (phi < 0).sum() >= 3 and (phi > 0).sum() >= 3, name
    f = _force(K, ob, q)
    e = 1e-6
    grad = np.zeros_like(q)
    for k in range(1, 13):
        for c in range(2):
            dq = np.zeros_like(q)
            dq[:, k, c] = e
            grad[:, k, c] = (_energy(K, ob, q + dq) - _energy(K, ob, q - dq)) / (2 * e)
    for i, name in enumerate(names):
        scale = np.abs(f[i]).max()
        assert scale > 0.1, name  # the contact acts
        assert np.abs(f[i] + grad[i]).max() <= 1e-7 * scale, name
    assert np.all(f[:, 0] == 0.0)  # the clamped base joint takes no force
    fbar = rng.standard_normal(q.shape)
    qbar = _force_adjoint(K, ob, q, fbar)
    fd = np.zeros_like(q)
    for k in range(1, 13):
        for c in range(2):
            dq = np.zeros_like(q)
            dq[:, k, c] = e
            fd[:, k, c] = (np.einsum("bkc,bkc->b", _force(K, ob, q + dq) - _force(K, ob, q - dq), fbar)) / (2 * e)
    for i, name in enumerate(names):
        assert np.abs(qbar[i, 1:] - fd[i, 1:]).max() <= 1e-6 * np.abs(fd[i]).max(), name


def test_no_object_is_bit_identical_and_object_pushes_out():
    """An arm without an object in a batch with one runs exactly the object-free arithmetic; the
    one with an object ends outside it further than the free arm."""
    p = make_params(16)
    circle = Circle((0.3, -0.6), 0.15)
    free = simulate(p, 0.8, T=0.2, dt=1e-3)
    both = simulate([p, p], 0.8, T=0.2, dt=1e-3, obstacle=[circle, Circle((5.0, 5.0), 0.1)])
    assert np.array_equal(both.q[:, 1], free.q[:, 0])
    assert both.obstacle_energy.max() > 0 and np.all(both.obstacle_energy[:, 1] == 0)
    assert circle.signed_distance(both.q[:, 0]).min() > circle.signed_distance(free.q[:, 0]).min()
    one_arm = simulate(p, 0.8, T=0.2, dt=1e-3, obstacle=circle, obstacle_friction=0.0)
    assert np.array_equal(one_arm.q[:, 0], both.q[:, 0])  # lanes (B = 2) and B = 1 agree bit for bit


def test_energy_with_obstacle_conserved_to_second_order():
    """No friction, an arm swinging into a circle and off it again: max |E(t) - E(0)| with
    E = kinetic + internal + obstacle falls 4x when the step is halved."""
    p = make_params(16, nu="0", beta="0", gamma="0")
    circle = Circle((0.35, -0.55), 0.12)
    errors = []
    for substeps in (1, 2, 4):
        tr = simulate(p, 0.6, T=0.6, dt=1e-3, obstacle=circle, obstacle_tau=1e-3, substeps=substeps)
        assert tr.obstacle_energy.max() > 0.05  # the contact is active
        E = tr.total_energy[:, 0] + tr.obstacle_energy[:, 0]
        errors.append(np.abs(E - E[0]).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.5) & (ratios < 4.6)), ratios


def test_energy_with_concave_obstacle_converges():
    """The same through a concave polygon (its medial-axis kinks are crossed: the force jumps there):
    the error still falls ~h^2 overall, over 16x in the step at least 16^1.7 (measured 205x; the
    ratio per halving is irregular, 2.1-7.4)."""
    p = make_params(16, nu="0", beta="0", gamma="0")
    notch = Polygon([(0.2, -0.35), (0.55, -0.35), (0.55, -0.8), (0.38, -0.5), (0.2, -0.8)])
    errors = []
    for substeps in (1, 16):
        tr = simulate(p, 0.6, T=0.6, dt=1e-3, obstacle=notch, obstacle_tau=1e-3, substeps=substeps)
        assert tr.obstacle_energy.max() > 0.1
        E = tr.total_energy[:, 0] + tr.obstacle_energy[:, 0]
        errors.append(np.abs(E - E[0]).max())
    assert errors[0] / errors[1] > 16 ** 1.7, errors


def test_contact_damping_dissipates():
    """obstacle_friction > 0 never adds energy; the undamped contact run conserves it better."""
    p = make_params(16, nu="0", beta="0", gamma="0")
    circle = Circle((0.35, -0.55), 0.12)
    tr = simulate(p, 0.6, T=0.6, dt=1e-3, obstacle=circle, obstacle_tau=1e-3, obstacle_friction=50.0, substeps=4)
    E = tr.total_energy[:, 0] + tr.obstacle_energy[:, 0]
    assert E[-1] < E[0] - 1e-2
    assert np.all(np.diff(E) < 1e-3)


def test_static_grasp_settles_on_static_shape():
    """Paper Test 5's static optimum, held from the straight shape at rest with its circle in the
    dynamics (tau_c = the grasp's tau, the paper's friction), has settled by T = 10 (kinetic energy
    < 1e-9, no node moving more than 1e-5 in the last second) where every joint's distance to the
    object is within the static solution's penetration depth of the static one's."""
    pre = get_preset("paper-test5")
    p = params_from_preset(pre)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # s0 = 0.55 snaps to a joint
        sol = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"])
    depth = -float(sol.min_signed_distance[0])
    assert depth > 0  # the static optimum penetrates
    circle = object_from_spec(pre["object"])
    tr = simulate(p, sol.u[0], T=10.0, dt=1e-3, record_every=1000, obstacle=circle, obstacle_tau=pre["tau"])
    q_end, q_static = tr.q[-1, 0], sol.q[0]
    assert tr.J_v[-1, 0] < 1e-9
    assert np.linalg.norm(tr.q[-1, 0] - tr.q[-2, 0], axis=-1).max() < 1e-5
    gap = np.abs(circle.signed_distance(q_end) - circle.signed_distance(q_static))
    assert gap.max() <= depth, f"{gap.max():.3e} > depth {depth:.3e}"
    # the object pushes out: the settled arm penetrates less than the static optimum
    assert circle.signed_distance(q_end).min() > -depth


@pytest.mark.parametrize("obstacle", ["circle", "concave"])
def test_gradient_with_contact(obstacle):
    """dJ/du with the contact active and friction on (the arm's beta, gamma and the contact damping):
    the tape within 1e-6 of central differences, the fused and lanes adjoints within 1e-10 of the tape."""
    p = make_params(10)
    ob = OBJECTS[obstacle]
    grads = {}
    for adjoint in ("tape", "fused", "lanes"):
        objective = DynamicObjective([p, p], T=0.02, dt=1e-3, adjoint=adjoint, obstacle=ob, obstacle_tau=1e-3,
                                     obstacle_friction=20.0)
        u = 0.3 * np.random.default_rng(1).standard_normal(objective.control_shape) * objective.control_mask[:, None]
        parts, grads[adjoint] = objective.gradient(u)
        if adjoint == "tape":
            free = DynamicObjective([p, p], T=0.02, dt=1e-3, adjoint="tape").gradient(u)[1]
            assert np.abs(free - grads["tape"]).max() > 1e-2 * np.abs(free).max()  # the contact matters
            undamped = DynamicObjective([p, p], T=0.02, dt=1e-3, adjoint="tape", obstacle=ob, obstacle_tau=1e-3)
            assert np.all(np.abs(undamped.forward(u).total_J - parts.total_J) > 1e-3)  # so does the damping
            d = np.random.default_rng(2).standard_normal(u.shape) * objective.control_mask[:, None]
            e = 1e-5
            fd = (objective.forward(u + e * d).total_J - objective.forward(u - e * d).total_J) / (2 * e)
            an = np.einsum("bmk,bmk->b", grads["tape"], d)
            assert np.all(np.abs(fd - an) <= 1e-6 * np.abs(an)), (fd, an)
    scale = np.abs(grads["tape"]).max()
    for adjoint in ("fused", "lanes"):
        assert np.abs(grads[adjoint] - grads["tape"]).max() <= 1e-10 * scale, adjoint


def test_bad_obstacle_input():
    p = make_params(8)
    with pytest.raises(InputError, match="obstacle_tau"):
        simulate(p, 0.1, T=0.01, dt=1e-3, obstacle=Circle((0, -0.5), 0.1), obstacle_tau=-1.0)
    with pytest.raises(InputError, match="obstacle_friction"):
        simulate(p, 0.1, T=0.01, dt=1e-3, obstacle=Circle((0, -0.5), 0.1), obstacle_friction=-1.0)
    with pytest.raises(InputError, match="obstacle_friction"):  # the implicit step takes no contact damping
        simulate(p, 0.1, T=0.01, dt=1e-3, obstacle=Circle((0, -0.5), 0.1), integrator="implicit",
                 obstacle_friction=1.0)
    with pytest.raises(InputError, match="obstacle"):
        simulate([p, p, p], 0.1, T=0.01, dt=1e-3, obstacle=[Circle((0, -0.5), 0.1)] * 2)
    with pytest.raises(InputError, match="obstacle"):
        simulate(p, 0.1, T=0.01, dt=1e-3, obstacle={"type": "circle", "center": [0, 0], "radius": 0.1})
    with pytest.raises(InputError, match="obstacle.type"):
        DynamicObjective(p, T=0.01, dt=1e-3, obstacle={"type": "blob"})


@pytest.mark.parametrize("discretization", ["consistent", "paper"])
def test_inside_quadrature_is_the_static_grasps(discretization):
    """The dynamics' obstacle points are the static grasp's W_in points (bit for bit), base joint dropped."""
    from warp_softarm.physics.contact import inside_quadrature
    from warp_softarm.statics.grasp import GraspWeight, contact_quadrature

    p = make_params(9, discretization=discretization)
    mine, ref = inside_quadrature(p), contact_quadrature(p, GraspWeight())
    keep = (ref["w_in"] > 0) & (ref["link"] >= 1)
    for key in ("link", "frac", "w_in"):
        assert np.array_equal(mine[key], ref[key][keep]), key


def test_dynamic_grasp_functional():
    """J = a_g int G(q(t)) dt + a_u int int u^2 + a_v J_v(T): held at paper Test 5's static optimum
    (its shape at rest, its control; no obstacle, so the shape stays), int_Jg = T x the static
    grasp's distance cost; with contact and damping on, the gradient (three segments) matches
    central differences (tape) and the fused and lanes adjoints match the tape."""
    pre = get_preset("paper-test5")
    p = params_from_preset(pre)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"])
    held = DynamicObjective(p, T=0.02, dt=1e-3, tau=pre["tau"], grasp_object=pre["object"],
                            grasp_weight=pre["grasp_weight"], initial_state=(sol.q[0], np.zeros_like(sol.q[0])))
    assert held.weights.distance == 0.0 and held.weights.grasp == 1.0
    parts = held.forward(held.constant_control(sol.u[0]))
    assert parts.int_Jg[0] == pytest.approx(0.02 * sol.distance_cost[0], rel=1e-9)
    assert parts.total_J[0] == pytest.approx(parts.int_Jg[0] + 0.5 * parts.int_Ju[0] + parts.Jv_final[0], rel=1e-12)

    q = make_params(10)
    circle = OBJECTS["circle"]
    grads = {}
    for adjoint in ("tape", "fused", "lanes"):
        objective = DynamicObjective([q, q], T=0.03, dt=1e-3, tau=1e-2, adjoint=adjoint, obstacle=circle,
                                     obstacle_tau=1e-3, obstacle_friction=5.0, grasp_object=circle,
                                     grasp_weight={"intervals": [[0.5, 1.0]], "points": [1.0]},
                                     segment_intervals=10)
        u = 0.3 * np.random.default_rng(1).standard_normal(objective.control_shape) * objective.control_mask[:, None]
        parts, grads[adjoint] = objective.gradient(u)
        assert np.all(parts.int_Jg > 0)
        if adjoint == "tape":
            d = np.random.default_rng(2).standard_normal(u.shape) * objective.control_mask[:, None]
            e = 1e-5
            fd = (objective.forward(u + e * d).total_J - objective.forward(u - e * d).total_J) / (2 * e)
            an = np.einsum("bmk,bmk->b", grads["tape"], d)
            assert np.all(np.abs(fd - an) <= 1e-6 * np.abs(an)), (fd, an)
    scale = np.abs(grads["tape"]).max()
    for adjoint in ("fused", "lanes"):
        assert np.abs(grads[adjoint] - grads["tape"]).max() <= 1e-10 * scale, adjoint


def test_control_cli_grasps(tmp_path, capsys):
    """`softarm control --preset paper-test5` runs a dynamic grasp (short horizon here) and reports
    both controls; bad grasp flags exit 2 naming the flag."""
    import json

    from warp_softarm.cli import main

    out = tmp_path / "grasp"
    assert main(["control", "--preset", "paper-test5", "--nodes", "12", "--T", "0.05", "--max-iterations", "2",
                 "--obstacle-friction", "1", "--no-recording", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["mode"] == "grasp" and result["weights"]["grasp"] == 1.0 and result["weights"]["distance"] == 0.0
    assert result["method"] == "newton" and result["contact_part"]["nodes"] >= 1
    for run in (result, result["static"]):
        assert run["total_J"] == pytest.approx(run["int_Jg"] + 0.5 * run["int_Ju"] + run["Jv_final"], rel=1e-9)
        assert 0 < run["contact_error_final"] <= run["contact_error_final_mu0"]  # the part is within mu0 > 0
    assert result["total_J"] <= result["static"]["total_J"]  # the optimizer starts at the static hold
    assert (out / "grasp_shapes.png").exists()
    for argv, flag in ((["--preset", "paper-dynamic-test2", "--radius", "0.1"], "--radius"),
                       (["--preset", "paper-dynamic-test2", "--object", "circle"], "--center"),
                       (["--preset", "paper-test5", "--obstacle-friction", "-1"], "--obstacle-friction")):
        assert main(["control", "--nodes", "8", "--T", "0.01", *argv, "--out", str(tmp_path / "bad")]) == 2
        assert flag in capsys.readouterr().err


@pytest.mark.slow
def test_dynamic_grasp_of_test5_from_rest():
    """Issue 13's dynamic grasp of paper Test 5's circle from rest, as `softarm control --preset
    paper-test5` runs it: N = 50, T = 2 (the paper's dynamic horizon), the paper's tau = tau_c = 1e-4
    and friction, frictionless contact, default weights (a_g = 1, a_u = 1/2, a_v = 1), Newton-CG
    (GRASP_METHOD) for GRASP_MAX_ITERATIONS = 30 iterations from the static optimum u^s held.

    The *contact part* is the static optimum's contact set (commands/control.contact_part): the joints
    with mu0 > 0 whose distance to the circle in the static optimum q^s is at most the static
    penetration depth d^s = -min_k phi(q^s_k) (here s = 0.58..0.98; the tip and s = 0.56 sit 7.5e-3
    and 3.9e-3 off the circle in the static optimum itself). (a) At T the contact part of u^d,
    simulated by `simulate` with the circle in the dynamics, lies on the circle within 1e-2 (max
    |phi|), where holding u^s does not (it is still bouncing at T); (b) J(u^d) <= J(u^s held), both
    in the same functional."""
    from warp_softarm.commands.control import GRASP_MAX_ITERATIONS, GRASP_METHOD, GRASP_T, contact_part
    from warp_softarm.control.optimize import optimize_control
    from warp_softarm.statics.grasp import GraspWeight

    pre = get_preset("paper-test5")
    p = params_from_preset(pre)
    circle, weight = object_from_spec(pre["object"]), GraspWeight.from_spec(pre["grasp_weight"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # s0 = 0.55 snaps to a joint
        sol = solve_grasp(p, circle, weight, tau=pre["tau"])
        mu0 = weight.node_weights(p) > 0
    part = contact_part(circle, sol.q[0], mu0)
    assert 0 < part.sum() < mu0.sum()
    objective = DynamicObjective(p, T=GRASP_T, dt=1e-3, tau=pre["tau"], obstacle=circle, obstacle_tau=pre["tau"],
                                 grasp_object=circle, grasp_weight=weight)
    hold = objective.constant_control(sol.u)
    res = optimize_control(objective, hold, method=GRASP_METHOD, max_iterations=GRASP_MAX_ITERATIONS)
    errors = {}
    for tag, u in (("hold", hold), ("dynamic", res.u)):
        tr = simulate(p, objective.tabulated(u), T=GRASP_T, dt=1e-3, substeps=objective.substeps, obstacle=circle,
                      obstacle_tau=pre["tau"])
        errors[tag] = float(np.abs(circle.signed_distance(tr.q[-1, 0])[part]).max())
    J_hold, J_dyn = objective.forward(hold).total_J[0], objective.forward(res.u).total_J[0]
    assert errors["hold"] > 1e-2, errors  # the bar is not met by the start
    assert errors["dynamic"] <= 1e-2, errors
    assert J_dyn <= J_hold, (J_dyn, J_hold)
