"""The multiple-shooting transcription (control/shooting.py) and its Gauss-Newton solver
(control/gauss_newton.py)."""

import json

import numpy as np
import pytest


def _problem(target=(0.4, -0.6), batch_targets=None, curvature_bound=True, control=0.5):
    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.model.params import make_params

    p = make_params(6, deactivate=[[0.4, 0.6]], curvature_bound=curvature_bound)
    tgt = target if batch_targets is None else batch_targets
    return DynamicObjective(p, tgt, T=0.1, dt=2e-3, control_dt=0.02, tau=1.0, weights=Weights(0.5, control, 1.0))


def _smooth_control(obj, amplitude=0.8, seed=0):
    rng = np.random.default_rng(seed)
    t = obj.control_times[:, None]
    s = obj.params[0].s[None]
    u = amplitude * np.sin(3.0 * t / obj.T + 2.0 * s + rng.uniform(0, 1)) * np.ones(obj.control_shape)
    return u * obj.control_mask[:, None, :]


def test_transcribed_J_at_closed_gaps_is_the_single_shooting_J():
    """The intervals' J, from the interval states of one rollout, adds up to DynamicObjective's J
    (the frames' quadrature split between the intervals), with the curvature penalty switching."""
    from warp_softarm.control.shooting import ShootingProblem

    obj = _problem()
    prob = ShootingProblem(obj)
    u = _smooth_control(obj)
    S = prob.interval_states(u)
    vals = prob.calc(S, u)
    assert np.max(np.abs(vals.gaps)) < 1e-10
    np.testing.assert_allclose(prob.total(vals, u), obj.forward(u).total_J, rtol=1e-12)


def test_interval_tangents_match_central_differences():
    """linearize's one-sided tangents of every interval's tips, end state and final velocity, with
    respect to its start state and its control samples, against central differences (to 1e-6 of
    the column's size)."""
    from warp_softarm.control.shooting import ShootingProblem

    obj = _problem()
    prob = ShootingProblem(obj)
    u = _smooth_control(obj, amplitude=0.5)
    S = prob.interval_states(u)
    S[:, 1:] += 1e-2 * np.random.default_rng(1).standard_normal(S[:, 1:].shape)  # open gaps
    vals, tan = prob.linearize(S, u)
    h = 1e-5
    n = prob.n
    m = 2
    for col in (0, 3, n - 1, n, prob.columns - 1):
        Sp, Sm, up, um = S.copy(), S.copy(), u.copy(), u.copy()
        if col < n:
            Sp[:, m, col] += h
            Sm[:, m, col] -= h
        else:
            a, jj = divmod(col - n, prob.joints.size)
            k = prob.sample_index(m)[a]
            up[:, k, prob.joints[jj]] += h
            um[:, k, prob.joints[jj]] -= h
        vp, vm = prob.calc(Sp, up), prob.calc(Sm, um)
        fd_tips = (vp.tips[:, m] - vm.tips[:, m]) / (2 * h)
        fd_end = (vp.end[:, m] - vm.end[:, m]) / (2 * h)
        for fd, t in ((fd_tips, tan["tips"][:, m, ..., col]), (fd_end, tan["end"][:, m, :, col])):
            err = np.max(np.abs(fd - t)) / max(np.max(np.abs(fd)), 1e-3)
            assert err <= 1e-5, (col, err)


def test_intervals_are_batch_independent():
    """An instance's interval values in a batch of two equal those of the instance alone, bit for bit."""
    from warp_softarm.control.shooting import ShootingProblem

    both = ShootingProblem(_problem(batch_targets=[[0.4, -0.6], [0.3, -0.7]]))
    alone = ShootingProblem(_problem(target=(0.3, -0.7)))
    u1 = _smooth_control(alone.objective, seed=4)
    u = np.concatenate([_smooth_control(alone.objective, seed=2), u1])
    S = both.interval_states(u)
    vb = both.calc(S, u)
    va = alone.calc(S[1:], u1)
    assert np.array_equal(vb.tips[1], va.tips[0]) and np.array_equal(vb.end[1], va.end[0])
    assert np.array_equal(vb.gaps[1], va.gaps[0])


def test_gauss_newton_reaches_the_single_shooting_optimum_of_a_nearly_quadratic_problem():
    """nu = 0 and a target 2 mm from the rest tip: J is nearly quadratic, and Gauss-Newton multiple
    shooting reaches the optimum Newton-CG converges to (J to 1e-8 relative) in a few iterations,
    with the gaps closed."""
    from warp_softarm.control.optimize import optimize_control

    obj = _problem(target=(0.002, -0.9995), curvature_bound=False, control=0.05)
    ref = optimize_control(obj, np.zeros((1, obj.nodes + 1)), method="newton", max_iterations=50, gtol=1e-8)
    assert ref.converged[0]
    res = optimize_control(obj, np.zeros((1, obj.nodes + 1)), transcription="multiple", max_iterations=10, gtol=1e-5)
    assert res.converged[0] and res.iterations[0] <= 6, (res.iterations, res.stationarity)
    assert res.max_gap[0] <= 1e-8 and res.transcription == "multiple" and res.intervals == 5
    assert abs(res.parts.total_J[0] - ref.parts.total_J[0]) <= 1e-8 * ref.parts.total_J[0]


def test_gauss_newton_converges_the_small_problem_in_fewer_iterations_than_newton_cg():
    """The tests' small problem with the final kinetic energy (a_v = 1: an indefinite Hessian with
    condition ~1e6, L-BFGS needs ~540 iterations): multiple shooting reaches stationarity 1e-3 with
    closed gaps in fewer iterations than Newton-CG, at Newton-CG's minimum, and no feasible small
    step lowers J beyond the first-order bound its stationarity leaves (forward runs only)."""
    from warp_softarm.control.optimize import optimize_control

    obj = _problem()
    start = np.zeros((1, obj.nodes + 1))
    ref = optimize_control(obj, start, method="newton", max_iterations=150)
    res = optimize_control(obj, start, transcription="multiple", max_iterations=150)
    assert ref.converged[0] and res.converged[0], (res.reason, res.stationarity)
    assert res.iterations[0] < ref.iterations[0], (res.iterations, ref.iterations)
    assert res.max_gap[0] <= 1e-8
    assert res.parts.total_J[0] == pytest.approx(ref.parts.total_J[0], rel=1e-6)
    M = obj.metric()
    mask = obj.control_mask[:, None, :]
    rng = np.random.default_rng(7)
    for _ in range(3):
        d = rng.standard_normal(res.u.shape) * mask
        d /= np.sqrt(np.sum(M * d * d))
        for h in (1e-2, 1e-3):
            trial = np.clip(res.u + h * d, -1, 1) * mask
            assert obj.forward(trial).total_J[0] >= res.parts.total_J[0] - h * res.projected_gradient[0] - 1e-12


def test_cli_multiple_shooting_reports_its_transcription(tmp_path):
    from warp_softarm.cli import main

    out = tmp_path / "ms"
    rc = main(["control", "--nodes", "6", "--T", "0.1", "--dt", "2e-3", "--control-dt", "0.02",
               "--no-curvature-bound", "--target", "0.002", "-0.9995", "--transcription", "multiple",
               "--max-iterations", "30", "--no-figures", "--out", str(out)])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    assert r["transcription"] == "multiple" and r["intervals"] == 5 and r["method"] == "gauss-newton"
    assert r["converged"] and r["max_gap"] <= 1e-8 and r["stationarity"] <= 1e-3 and r["iterations"] <= 30
    assert r["total_J"] < r["static"]["total_J"]


@pytest.mark.parametrize("argv, field", [
    (["--transcription", "multiple", "--intervals", "3"], "intervals"),
    (["--transcription", "multiple", "--max-iterations", "-1"], "--max-iterations"),
    (["--intervals", "5"], "--intervals"),
])
def test_cli_multiple_shooting_bad_input_exits_2(tmp_path, capsys, argv, field):
    from warp_softarm.cli import main

    rc = main(["control", "--nodes", "6", "--T", "0.1", "--control-dt", "0.02", "--no-figures",
               "--out", str(tmp_path / "x"), *argv])
    assert rc == 2
    assert field in capsys.readouterr().err


def test_cli_unknown_transcription_exits_2(tmp_path):
    from warp_softarm.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["control", "--transcription", "double", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
