"""Dynamic optimal control (issue 4): the functional, the wp.Tape gradient, the optimizers.

Small sizes (N = 10, a few dozen steps) keep the default suite fast; the paper-size run is
marked slow.
"""

import numpy as np
import pytest

#: Central-difference step on the control (float64, J of order 1e2: truncation ~ e^2 J''' and
#: round-off ~ 1e-16 J / e are both far below the 1e-6 asked for).
FD_STEP = 1e-5
#: Relative agreement of the tape gradient with central differences (issue 4).
FD_RTOL = 1e-6
#: The fused adjoint kernel and the wp.Tape replay compute the same discrete adjoint; they differ
#: by round-off only (measured 3e-15 relative to the largest entry).
FUSED_VS_TAPE_RTOL = 1e-10
#: The plain forward, the taped replay and integrator.simulate compute the same J: they differ
#: only by round-off and the projection's Newton tolerance (1e-13 relative in simulate).
SAME_J_RTOL = 1e-9


def _stiff_params(nodes=10):
    """Test 2 parameters with a small omega (alpha_k = 0.3): |u| ~ 1 then drives the joints past
    alpha, so the curvature-constraint penalty G_k is active during the run."""
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    p = params_from_preset(pr)
    return p.with_profiles(omega=np.full(nodes + 1, 3.0))


def _turning_angles(q):
    """theta_k (F, N) of positions (F, N+1, 2) with the clamp ghost d_0 = (0, -l)."""
    n = q.shape[1] - 1
    d = q[:, 1:] - q[:, :-1]
    d = np.concatenate([np.broadcast_to([0.0, -1.0 / n], (q.shape[0], 1, 2)), d], axis=1)
    c = d[:, :-1, 0] * d[:, 1:, 1] - d[:, :-1, 1] * d[:, 1:, 0]
    p = np.sum(d[:, :-1] * d[:, 1:], axis=-1)
    return np.arctan2(c, p)


@pytest.fixture(scope="module")
def fd_problem():
    from warp_softarm.control.adjoint import DynamicObjective

    p = _stiff_params()
    targets = np.array([[0.3563, -0.4423], [0.2, -0.8]])
    # 2 substeps per output interval, control samples every 2 intervals, segments of 4 intervals
    # (the last one partial): every index mapping of the checkpointed replay is exercised.
    obj = DynamicObjective(p, targets, T=0.06, dt=2e-3, control_dt=4e-3, segment_intervals=4, substeps=2,
                           adjoint="tape")
    rng = np.random.default_rng(7)
    u = 0.95 * np.sign(rng.normal(size=obj.control_shape)) * obj.control_mask[:, None, :]
    u += 0.04 * rng.uniform(-1, 1, size=u.shape) * obj.control_mask[:, None, :]
    return obj, u, rng


def test_curvature_penalty_and_friction_active(fd_problem):
    from warp_softarm.dynamics.integrator import simulate

    obj, u, _ = fd_problem
    p = obj.params[0]
    assert np.all(p.beta > 0) and np.all(p.gamma > 0)
    for arm in range(obj.batch):
        tr = simulate(p, obj.tabulated(u[arm:arm + 1]), T=obj.T, dt=obj.dt, substeps=obj.substeps,
                      targets=obj.targets[arm])
        theta = _turning_angles(tr.q[:, 0])
        over = np.abs(theta) > p.alpha[None, :-1]
        assert over.sum() > 0, f"arm {arm}: max |theta|/alpha = {np.max(np.abs(theta) / p.alpha[:-1]):.3g}"


def test_tape_gradient_matches_central_differences(fd_problem):
    obj, u, rng = fd_problem
    parts, grad = obj.gradient(u)
    assert grad.shape == obj.control_shape
    assert np.all(grad[:, :, ~obj.control_mask[0]] == 0.0)
    for trial in range(3):
        d = rng.normal(size=u.shape) * obj.control_mask[:, None, :]
        jp = obj.forward(u + FD_STEP * d).total_J
        jm = obj.forward(u - FD_STEP * d).total_J
        fd = (jp - jm) / (2 * FD_STEP)
        an = np.sum(grad * d, axis=(1, 2))  # per arm: the (B,) loss gives every arm's gradient
        rel = np.abs(fd - an) / np.abs(an)
        assert np.all(rel < FD_RTOL), f"trial {trial}: tape {an}, central differences {fd}, rel {rel}"


def _fused_twin(obj, **kw):
    """The fused-adjoint DynamicObjective of the same problem as ``obj`` (a tape objective)."""
    from warp_softarm.control.adjoint import DynamicObjective

    args = dict(T=obj.T, dt=obj.dt, control_dt=obj.control_dt, segment_intervals=obj.segment_intervals,
                substeps=obj.substeps, tau=obj.tau)
    args.update(kw)
    return DynamicObjective(obj.params, obj.targets, adjoint="fused", **args)


def test_fused_adjoint_matches_tape(fd_problem):
    """The default (fused) gradient equals the wp.Tape gradient to round-off, with friction and
    the curvature penalty active, partial last segment, substeps and a coarse control grid."""
    obj, u, _ = fd_problem
    fused = _fused_twin(obj)
    assert fused.adjoint == "fused"
    _, g_tape = obj.gradient(u)
    _, g_fused = fused.gradient(u)
    scale = np.max(np.abs(g_tape))
    assert np.max(np.abs(g_fused - g_tape)) <= FUSED_VS_TAPE_RTOL * scale
    np.testing.assert_allclose(fused.taped_state_part, obj.taped_state_part, rtol=1e-12)
    # the fused default: one segment (the storage fits the budget), no checkpoint forward
    whole = _fused_twin(obj, segment_intervals=None)
    assert whole.segment_intervals == whole.n_intervals
    parts, g_whole = whole.gradient(u)
    assert np.max(np.abs(g_whole - g_tape)) <= FUSED_VS_TAPE_RTOL * scale
    np.testing.assert_allclose(parts.total_J, obj.forward(u).total_J, rtol=SAME_J_RTOL)
    # its line-search value is the replay it differentiates, bit for bit
    assert np.array_equal(whole.forward(u).total_J, parts.total_J)


@pytest.mark.parametrize("adjoint", ["fused", "tape"])
def test_diverged_trial_is_inf_for_line_searches(adjoint):
    """A step beyond the stability limit (h = 5e-3 > 4.5e-3 estimated): the line-search forward
    gives J = inf (also with a single arm), the plain forward raises."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.errors import SimulationDiverged

    obj = DynamicObjective(_stiff_params(), [0.3, -0.5], T=0.1, dt=5e-3, control_dt=0.01, substeps=1,
                          adjoint=adjoint)
    u = np.sign(np.random.default_rng(1).normal(size=obj.control_shape)) * obj.control_mask[:, None, :]
    assert np.isinf(obj.forward(u, allow_divergence=True).total_J[0])
    with pytest.raises(SimulationDiverged):
        obj.forward(u)


def test_fused_adjoint_matches_tape_at_bounds_and_fine_grid():
    """Controls exactly at +-1 (the clamp's subgradient), the dt control grid, 3 substeps,
    segments of one interval, one arm."""
    from warp_softarm.control.adjoint import DynamicObjective

    p = _stiff_params(nodes=8)
    tape = DynamicObjective(p, [0.3, -0.6], T=0.02, dt=2e-3, segment_intervals=1, substeps=3, adjoint="tape")
    fused = _fused_twin(tape)
    rng = np.random.default_rng(3)
    u = np.clip(1.3 * rng.normal(size=tape.control_shape), -1, 1) * tape.control_mask[:, None, :]
    assert np.any(np.abs(u) == 1.0)
    _, g_tape = tape.gradient(u)
    _, g_fused = fused.gradient(u)
    assert np.max(np.abs(g_fused - g_tape)) <= FUSED_VS_TAPE_RTOL * np.max(np.abs(g_tape))


def test_same_functional_everywhere(fd_problem):
    from warp_softarm.dynamics.integrator import simulate

    obj, u, _ = fd_problem
    parts, _ = obj.gradient(u)
    a = obj.weights
    state_part = a.distance * parts.int_Jq + a.kinetic * parts.Jv_final
    np.testing.assert_allclose(obj.taped_state_part, state_part, rtol=SAME_J_RTOL)
    for arm in range(obj.batch):
        tr = simulate(obj.params[0], obj.tabulated(u[arm:arm + 1]), T=obj.T, dt=obj.dt, substeps=obj.substeps,
                      targets=obj.targets[arm])
        ref = tr.integrals(obj.tau)
        np.testing.assert_allclose(parts.total_J[arm], ref["total_J"][0], rtol=SAME_J_RTOL)
        np.testing.assert_allclose(parts.int_Ju[arm], ref["int_Ju"][0], rtol=SAME_J_RTOL)


@pytest.fixture(scope="module")
def small_test2():
    """Dynamic Test 2 at N = 10, T = 0.2, control samples every 0.02, from the static optimum."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = 10
    p = params_from_preset(pr)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"])
    obj = DynamicObjective(p, pr["target"], T=0.2, dt=1e-3, control_dt=0.02, tau=pr["tau"])
    return obj, static


@pytest.mark.parametrize("method", ["pg", "lbfgs", "newton"])
def test_optimizer_decreases_J_monotonically_from_static(small_test2, method):
    from warp_softarm.control.optimize import optimize_control

    obj, static = small_test2
    res = optimize_control(obj, static.u, method=method, max_iterations=4)
    J = np.array([row["J"][0] for row in res.log])
    assert np.all(np.diff(J) <= 0), J
    assert res.parts.total_J[0] < res.initial.total_J[0]
    assert np.all(np.abs(res.u) <= 1.0)
    assert np.all(res.u[:, :, ~obj.control_mask[0]] == 0.0)
    # the log reports the three parts per iteration and they add up to J
    a = obj.weights
    for row in res.log:
        total = a.distance * row["int_Jq"][0] + a.control * row["int_Ju"][0] + a.kinetic * row["Jv_final"][0]
        assert total == pytest.approx(row["J"][0], rel=1e-12)


@pytest.mark.parametrize("method", ["pg", "lbfgs", "newton"])
def test_stationarity_on_the_upper_bound_uses_the_derivative_from_inside(small_test2, method):
    """Controls on |u| <= 1's upper face: the optimizers measure (and step with) dJ/du from inside
    the box. At exactly u = +1 the adjoint's clamp passes no dynamics derivative (the subgradient
    of wp.clamp), which would leave only the control cost's gradient there."""
    from warp_softarm.control.optimize import optimize_control

    obj, _ = small_test2
    mask = obj.control_mask[:, None, :]
    u = np.ones(obj.control_shape) * mask
    res = optimize_control(obj, u, method=method, max_iterations=0)
    _, g_in = obj.gradient(u * (1.0 - 1e-9))
    _, g_at = obj.gradient(u)
    M = obj.metric()
    held = g_in < 0  # pushed outward from inside: held at the bound
    assert held.any() and (~held & mask).any()
    expected = np.sqrt(np.sum((g_in * (~held & mask)) ** 2 / M))
    assert res.projected_gradient[0] == pytest.approx(expected, rel=1e-6)
    # the derivative at exactly +1 lacks the dynamics: measured there, the stationarity is another number
    at_bound = np.sqrt(np.sum((g_at * (~(g_at < 0) & mask)) ** 2 / M))
    assert abs(at_bound - expected) > 1e-3 * expected


def test_optimizer_stops_on_stationarity_at_a_local_minimum():
    """The stationarity stop: on a small problem L-BFGS reaches ||g_P||_M <= gtol * start, reports it,
    and the returned control is a local minimum: no feasible perturbation of it lowers J by more
    than the first-order bound that stationarity leaves (random directions). Without the final
    kinetic energy (a_v = 0), which makes the problem badly conditioned (docs/control.md), L-BFGS
    converges in ~40 iterations here."""
    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.control.optimize import UPPER_MARGIN, optimize_control
    from warp_softarm.model.params import make_params

    p = make_params(6, deactivate=[[0.4, 0.6]])
    obj = DynamicObjective(p, [0.4, -0.6], T=0.1, dt=2e-3, control_dt=0.02, tau=1.0, weights=Weights(0.5, 0.5, 0.0))
    gtol = 1e-6
    res = optimize_control(obj, np.zeros((1, p.nodes + 1)), method="lbfgs", max_iterations=300, gtol=gtol)
    assert res.converged[0] and res.reason[0] == "stationary", (res.reason, res.stationarity)
    table = res.to_dataframe()  # a Solution: one row per instance
    assert len(res) == 1 and table["stationarity"][0] == res.stationarity[0] and bool(table["converged"][0])
    assert res.stationarity[0] <= gtol and res.log[-1]["stationarity"][0] == pytest.approx(res.stationarity[0])
    # the reported stationarity is the projected gradient at the returned control
    parts, g = obj.gradient(res.u)
    M = obj.metric()
    free = ~(((res.u <= -1) & (g > 0)) | ((res.u >= 1 - UPPER_MARGIN) & (g < 0))) & obj.control_mask[:, None, :]
    assert np.sqrt(np.sum((g * free) ** 2 / M)) == pytest.approx(res.projected_gradient[0], rel=1e-9)
    rng = np.random.default_rng(3)
    for _ in range(3):
        d = rng.standard_normal(res.u.shape) * obj.control_mask[:, None, :]
        d /= np.sqrt(np.sum(M * d * d))
        for h in (1e-2, 1e-3):
            trial = np.clip(res.u + h * d, -1, 1) * obj.control_mask[:, None, :]
            bound = h * res.projected_gradient[0]  # |<g_P, d>_M| <= ||g_P||_M for a unit d
            assert obj.forward(trial).total_J[0] >= parts.total_J[0] - bound - 1e-12


def _kinetic_problem():
    """The small problem with the paper's functional (final kinetic energy, a_v = 1): smooth (the
    curvature penalty never switches: |theta_k| stays far below alpha_k) but badly conditioned
    (Hessian eigenvalues -3.5 ... 1.4e5 in the metric at L-BFGS's iterate 300): L-BFGS needs 537
    iterations for stationarity 1e-3 (docs/control.md)."""
    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.model.params import make_params

    p = make_params(6, deactivate=[[0.4, 0.6]])
    return DynamicObjective(p, [0.4, -0.6], T=0.1, dt=2e-3, control_dt=0.02, tau=1.0,
                            weights=Weights(0.5, 0.5, 1.0))


#: Iteration budget of the Newton-CG test (measured: stationarity 1e-3 at iteration ~80).
NEWTON_TEST_ITERATIONS = 150


def test_newton_cg_converges_with_the_final_kinetic_energy():
    """method="newton" (trust-region Newton-CG) takes the a_v = 1 problem to stationarity 1e-3
    within NEWTON_TEST_ITERATIONS, with J monotone, and the result is a local minimum: no
    feasible random perturbation lowers J beyond the first-order bound its stationarity leaves."""
    from warp_softarm.control.optimize import UPPER_MARGIN, optimize_control

    obj = _kinetic_problem()
    gtol = 1e-3
    res = optimize_control(obj, np.zeros((1, obj.nodes + 1)), method="newton",
                           max_iterations=NEWTON_TEST_ITERATIONS, gtol=gtol)
    assert res.converged[0] and res.reason[0] == "stationary", (res.reason, res.stationarity, res.iterations)
    J = np.array([row["J"][0] for row in res.log])
    assert np.all(np.diff(J) <= 0), J
    parts, g = obj.gradient(res.u)
    M = obj.metric()
    free = ~(((res.u <= -1) & (g > 0)) | ((res.u >= 1 - UPPER_MARGIN) & (g < 0))) & obj.control_mask[:, None, :]
    assert np.sqrt(np.sum((g * free) ** 2 / M)) == pytest.approx(res.projected_gradient[0], rel=1e-9)
    rng = np.random.default_rng(5)
    for _ in range(4):
        d = rng.standard_normal(res.u.shape) * obj.control_mask[:, None, :]
        d /= np.sqrt(np.sum(M * d * d))
        for h in (1e-2, 1e-3, 1e-4):
            trial = np.clip(res.u + h * d, -1, 1) * obj.control_mask[:, None, :]
            bound = h * res.projected_gradient[0]  # |<g_P, d>_M| <= ||g_P||_M for a unit d
            assert obj.forward(trial).total_J[0] >= parts.total_J[0] - bound - 1e-12


def test_hessian_vector_products_are_symmetric():
    """H v from differences of adjoint gradients: <w, H v> = <v, H w> (central differences, to
    1e-6 relative; measured ~1e-8), and the optimizer's one-sided product agrees with the central
    one to 1e-4 (its truncation error is HVP_STEP x the third derivative)."""
    from warp_softarm.control.optimize import HVP_STEP, hessian_vector_product

    obj = _kinetic_problem()
    rng = np.random.default_rng(11)
    mask = obj.control_mask[:, None, :]
    u = 0.3 * rng.uniform(-1, 1, size=obj.control_shape) * mask
    v, w = (rng.standard_normal(obj.control_shape) * mask for _ in range(2))
    _, g = obj.gradient(u)
    Hv = hessian_vector_product(obj, u, v, g, central=True)
    Hw = hessian_vector_product(obj, u, w, g, central=True)
    a, b = np.sum(w * Hv), np.sum(v * Hw)
    scale = np.sqrt(np.sum(Hv * Hv) * np.sum(w * w))  # |<w, H v>| can be small by cancellation
    assert abs(a - b) <= 1e-6 * scale, (a, b, scale)
    one_sided = hessian_vector_product(obj, u, v, g, step=HVP_STEP)
    assert np.max(np.abs(one_sided - Hv)) <= 1e-4 * np.max(np.abs(Hv))
    assert np.all(hessian_vector_product(obj, u, np.zeros_like(v), g) == 0.0)


def test_default_control_grid_is_50_ms_and_divides_T():
    from warp_softarm.control.adjoint import CONTROL_DT, DynamicObjective, default_control_dt

    assert CONTROL_DT == pytest.approx(0.05)
    assert default_control_dt(2.0, 1e-3) == pytest.approx(0.05)
    assert default_control_dt(0.03, 1e-3) == pytest.approx(0.03)  # T itself when T < 50 ms
    assert default_control_dt(0.07, 1e-3) == pytest.approx(0.035)  # 70 intervals: 35 divides, 50 does not
    assert default_control_dt(0.16, 0.08) == pytest.approx(0.08)  # never below dt
    obj = DynamicObjective(make_small_params(), None, T=0.2, dt=1e-3)
    assert obj.control_dt == pytest.approx(0.05) and obj.control_times.size == 5


def make_small_params():
    from warp_softarm.model.params import make_params

    return make_params(6)


def test_comparison_is_a_solution_and_take_matches_the_instance():
    """compare_static_dynamic's result is a Solution: its table has one row per instance, and take
    keeps an instance's static and dynamic results (they are computed per instance)."""
    from warp_softarm.control.optimize import compare_static_dynamic
    from warp_softarm.model.params import make_params

    p = make_params(8, deactivate=[[0.4, 0.6]])
    cmp = compare_static_dynamic(p, [[0.4, -0.6], [0.3, -0.7]], T=0.04, dt=2e-3, tau=1e-2, max_iterations=2)
    table = cmp.to_dataframe()
    assert len(cmp) == 2 and list(table.index) == [0, 1]
    assert np.all(table["dynamic_total_J"] <= table["static_total_J"])
    one = cmp.take(1)
    assert len(one) == 1 and one.result.parts.total_J[0] == cmp.result.parts.total_J[1]
    assert np.array_equal(one.u_dynamic[0], cmp.u_dynamic[1]) and np.array_equal(one.static.u[0], cmp.static.u[1])


def test_cli_control_small(tmp_path):
    import json

    from warp_softarm.cli import main

    out = tmp_path / "c"
    rc = main(["control", "--nodes", "10", "--T", "0.1", "--control-dt", "0.01", "--max-iterations", "2",
               "--method", "pg", "--out", str(out)])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    for key in ("T", "dt", "substeps", "batch", "tip_final", "int_Jq", "int_Ju", "Jv_final", "total_J",
                "iterations", "wall_seconds", "max_constraint_error"):
        assert key in r and key in r["static"], key
    assert r["total_J"] < r["static"]["total_J"]
    assert r["T"] == pytest.approx(0.1) and r["batch"] == 1
    z = np.load(out / "arrays.npz")
    assert z["u_dynamic"].shape == (1, 11, 11) and z["J_q_static"].shape == (101, 1)
    assert (out / "energies_static_vs_dynamic.png").exists()


@pytest.mark.parametrize("argv, field", [
    (["--T", "-1"], "--T"),
    (["--control-dt", "0.0015"], "--control-dt"),
    (["--preset", "paper-test1"], "--preset"),
    (["--deactivate", "0.7:0.2"], "deactivate"),
])
def test_cli_control_bad_input_exits_2(tmp_path, capsys, argv, field):
    from warp_softarm.cli import main

    rc = main(["control", "--nodes", "10", "--T", "0.01", *argv, "--out", str(tmp_path / "x")])
    assert rc == 2
    assert field in capsys.readouterr().err


@pytest.mark.slow
def test_paper_dynamic_test2_observations():
    """Paper Sec. 3.2 at full size (N = 50, T = 2, dt = 1e-3, 10 iterations; ~10 s). Asserts what
    holds in our measurements (docs/control.md): J(u^d) < J(u^s) with monotone decrease, and the
    tip-target term improves; the other observations are printed as measured."""
    from warp_softarm.control.optimize import compare_static_dynamic, tip_near_fraction
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    cmp = compare_static_dynamic(params_from_preset(pr), pr["target"], T=pr["T"], dt=pr["dt"], tau=pr["tau"],
                                 max_iterations=10)
    J = np.array([row["J"][0] for row in cmp.result.log])
    assert np.all(np.diff(J) <= 0)
    s, d = cmp.traj_static.integrals(pr["tau"]), cmp.traj_dynamic.integrals(pr["tau"])
    assert d["total_J"][0] < s["total_J"][0]
    assert d["int_Jq"][0] < s["int_Jq"][0]
    print("near-target fraction static/dynamic:",
          tip_near_fraction(cmp.traj_static.t, cmp.traj_static.tip, pr["target"]),
          tip_near_fraction(cmp.traj_dynamic.t, cmp.traj_dynamic.tip, pr["target"]))
    print("int Ju static/dynamic:", s["int_Ju"], d["int_Ju"], " Jv(T) static/dynamic:", s["Jv_final"], d["Jv_final"])


@pytest.mark.slow
def test_paper_dynamic_test2_cli_robust_observations_and_step_converged_J(tmp_path):
    """`softarm control --preset paper-dynamic-test2` as `softarm paper` runs it (30 L-BFGS
    iterations, the 50 ms control grid, half the stability limit: 24 substeps; ~60 s). Asserted: the
    observations that held in every run we measured (docs/control.md): J(u^d) < J(u^s) and the tip
    within 0.05 of q* for most of [0, T]; result.json reports the stationarity; and J(u^d) is
    converged in the internal step: halving it moves J by less than 0.5% (measured 0.07%; at the
    stability limit 0.6%, and with controls on the 1 ms output grid 190 against 558)."""
    import json

    from warp_softarm.cli import main
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset

    assert main(["control", "--preset", "paper-dynamic-test2", "--max-iterations", "30", "--no-figures",
                 "--no-recording", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "result.json").read_text())
    obs = res["observations"]

    def holds(value):
        return value is True or value == [True]

    assert holds(obs["total_J_dynamic_below_static"]), (res["total_J"], res["static"]["total_J"])
    assert holds(obs["tip_near_target_most_of_time"]), res["tip_near_target_fraction"]
    stat = np.atleast_1d(res["stationarity"])[0]
    assert stat > 0 and res["converged"] in (stat <= res["gtol"], [stat <= res["gtol"]])
    pr = get_preset("paper-dynamic-test2")
    u = np.load(tmp_path / "arrays.npz")["u_dynamic"]
    J = {}
    for sub in (res["substeps"], 2 * res["substeps"]):
        obj = DynamicObjective(params_from_preset(pr), pr["target"], T=pr["T"], dt=pr["dt"], tau=pr["tau"],
                               substeps=sub)
        J[sub] = obj.forward(u).total_J[0]
    assert J[res["substeps"]] == pytest.approx(np.atleast_1d(res["total_J"])[0], rel=1e-6)
    assert abs(J[2 * res["substeps"]] / J[res["substeps"]] - 1) < 5e-3, J
    print("int J_u dynamic/static:", res["int_Ju"], res["static"]["int_Ju"],
          "J_v(T) dynamic/static:", res["Jv_final"], res["static"]["Jv_final"], "stationarity", stat)


def test_the_worked_example_of_docs_control_runs_and_lowers_J(capsys):
    """docs/control.md opens with a worked example: it runs as printed, and its optimizer lowers J
    from the static start."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "control.md").read_text()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    exec(compile(code, "docs/control.md", "exec"), namespace)
    result = namespace["result"]
    assert result.parts.total_J[0] < result.initial.total_J[0]
    assert len(namespace["table"]) == 1
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 5 and printed[0].startswith("[") and "->" in printed[0]
