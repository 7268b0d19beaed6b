"""Static optimal reachability (warp_softarm.statics.reach): gradients, optimality, paper Tests 1-4."""

import numpy as np
import pytest

from warp_softarm.model.equilibrium import equilibrium_shape
from warp_softarm.errors import InputError
from warp_softarm.model.params import make_params
from warp_softarm.model.presets import PAPER_TARGET, get_preset, params_from_preset
from warp_softarm.statics.reach import reach_cost_and_gradient, solve_reach

FD_STEP = 1e-6  # central-difference step on u (float64; truncation ~1e-12, round-off ~1e-10 of |g|)
FD_RTOL = 1e-6  # relative to max |g|
KKT_TOL = 1e-6  # solve_reach default tol (scaled projected gradient)
REACHED = 1e-3  # |tip - q*| below 0.1% of the arm length counts as reached (the penalty leaves O(tau))


def numpy_reach_cost(params, target, u, tau):
    """Independent reference of paper eq. js on the discrete equilibrium (model/equilibrium.py)."""
    q = equilibrium_shape(params, u)
    w = params.control_weights.copy()
    w[-1] = 0.0
    return 0.5 * np.sum(w * u**2) + 0.5 / tau * np.sum((q[-1] - target) ** 2)


@pytest.mark.parametrize("preset", ["paper-test1", "paper-test2", "paper-test4"])
def test_gradient_matches_central_differences(preset, rng):
    params = params_from_preset(get_preset(preset), nodes=24 if preset != "paper-test4" else None)
    n = params.nodes
    u = rng.uniform(-0.9, 0.9, (3, n + 1))
    targets = np.array([PAPER_TARGET, [0.1, -0.5], [-0.3, -0.2]])
    tau = 1e-2
    cost, grad = reach_cost_and_gradient(params, targets, u, tau)
    for b in range(3):
        assert cost[b] == pytest.approx(numpy_reach_cost(params, targets[b], u[b], tau), rel=1e-12)
        fd = np.zeros(n + 1)
        for k in range(n + 1):
            e = np.zeros(n + 1)
            e[k] = FD_STEP
            fd[k] = (numpy_reach_cost(params, targets[b], u[b] + e, tau)
                     - numpy_reach_cost(params, targets[b], u[b] - e, tau)) / (2 * FD_STEP)
        err = np.max(np.abs(fd - grad[b])) / np.max(np.abs(grad[b]))
        assert err < FD_RTOL, f"{preset} instance {b}: relative FD error {err:.2e}"
        assert np.all(grad[b][~params.controlled] == 0)


@pytest.fixture(scope="module")
def batch_solution():
    params = make_params(50)
    rng = np.random.default_rng(7)
    # a ring of reachable targets plus a few out of reach (|q*| > 1)
    r = rng.uniform(0.2, 0.9, 60)
    a = rng.uniform(-np.pi, 0.3, 60)
    targets = np.column_stack([r * np.cos(a), r * np.sin(a)])
    targets = np.vstack([targets, [[1.2, -0.3], [0.0, -1.3], [-0.9, 0.6]]])
    return params, targets, solve_reach(params, targets, n_starts=6, seed=3)


def test_kkt_and_best_start(batch_solution):
    params, targets, sol = batch_solution
    assert sol.converged.all(), f"not converged: {np.flatnonzero(~sol.converged)}, kkt {sol.kkt_residual.max():.2e}"
    assert np.all(sol.kkt_residual <= KKT_TOL)
    # the returned cost is <= the local minimum of every start that ran to convergence; abandoned
    # starts (stopped after a continuation stage) are reported with the cost J of their point at
    # abandonment, never returned, never marked converged, and every instance keeps >= 1 start
    completed = ~sol.start_abandoned
    assert np.all(completed.any(axis=1)) and not np.any(sol.start_abandoned[np.arange(len(sol)), sol.best_start])
    assert not np.any(sol.start_converged & sol.start_abandoned)
    ran = completed & sol.start_converged
    assert np.all(sol.cost <= np.where(ran, sol.start_costs, np.inf).min(axis=1) + 1e-15)
    assert np.all(sol.cost <= np.where(completed, sol.start_costs, np.inf).min(axis=1) + 1e-15)
    np.testing.assert_array_equal(sol.starts_abandoned, sol.start_abandoned.sum(axis=1))
    assert sol.starts_abandoned.sum() > 0  # the rule is exercised on this batch
    # and it is the cost of the returned shape
    for i in range(0, len(sol), 7):
        assert sol.cost[i] == pytest.approx(numpy_reach_cost(params, targets[i], sol.u[i], 1e-4), rel=1e-10)
    np.testing.assert_allclose(sol.q, equilibrium_shape(params, sol.u), atol=1e-12)
    assert np.all(np.abs(sol.u) <= 1.0)


def test_deterministic_and_batch_independent(batch_solution):
    params, targets, sol = batch_solution
    again = solve_reach(params, targets[5:9], n_starts=6, seed=3)
    np.testing.assert_array_equal(again.u, sol.u[5:9])
    np.testing.assert_array_equal(again.cost, sol.cost[5:9])
    # abandonment is decided per instance from its own starts: the same starts are abandoned
    np.testing.assert_array_equal(again.start_abandoned, sol.start_abandoned[5:9])
    np.testing.assert_array_equal(again.start_costs, sol.start_costs[5:9])


def test_chunked_launches_give_the_same_bits(batch_solution, monkeypatch):
    """Instances are solved in groups of REACH_CHUNK sharing one scratch: any grouping (here 5
    instances, the last group partial) returns exactly the one-group result."""
    import warp_softarm.statics.reach as S

    params, targets, sol = batch_solution
    monkeypatch.setattr(S, "REACH_CHUNK", 5)
    small = solve_reach(params, targets, n_starts=6, seed=3)
    for name, value in sol.as_arrays().items():
        np.testing.assert_array_equal(getattr(small, name), value, err_msg=name)


def test_target_aware_starts_per_instance():
    """Starts 1-3 are the best affine profiles for the instance's own target and parameters
    (curling one way, the other way, any): the same whether computed alone or in a mixed batch,
    slots 0 and 4+ are the fixed family, and each is the grid profile of least first-stage cost."""
    import warp_softarm.statics.reach as S

    p1, p2 = make_params(30), make_params(30, deactivate="0.35:0.65")
    targets = np.array([PAPER_TARGET, [0.1, -0.5], [-0.4, -0.3], [0.6, 0.2]])
    plist = [p1, p2, p1, p2]
    both = S.reach_starts(plist, targets, 6, 3, 1e-4)
    fixed = S.start_controls(30, 6, 3)
    for i in range(4):
        alone = S.reach_starts([plist[i]], targets[i:i + 1], 6, 3, 1e-4)[0]
        np.testing.assert_array_equal(both[i], alone)
        np.testing.assert_array_equal(both[i][[0, 4, 5]], fixed[[0, 4, 5]])
        w = S.model_arrays([plist[i]])["weight"][0]
        assert np.all(both[i][1:4][:, w == 0] == 0)
        # brute force over the same grid with the NumPy reference cost at tau = REACH_TAU_START
        a, b = S.warm_profiles()
        prof = np.where(w > 0, np.clip(a[:, None] + b[:, None] * (plist[i].s - 0.5), -1, 1), 0.0)
        cost = np.array([numpy_reach_cost(plist[i], targets[i], u, S.REACH_TAU_START) for u in prof])
        for slot, allowed in [(1, a >= S.WARM_CURL), (2, a <= -S.WARM_CURL), (3, a == a)]:
            k = np.flatnonzero(allowed)[np.argmin(cost[allowed])]
            np.testing.assert_allclose(both[i][slot], prof[k], atol=0)


def test_continuation_stages_end_exactly_at_tau():
    """1 * 0.1^4 is 1.0000000000000003e-4 in floating point: no extra stage before tau = 1e-4."""
    from warp_softarm.statics.reach import continuation_stages

    assert continuation_stages(1e-4) == [1.0, 0.1, 0.1 * 0.1, 0.1 * 0.1 * 0.1, 1e-4]
    assert continuation_stages(2e-4)[-2:] == [0.1 * 0.1 * 0.1, 2e-4]
    assert continuation_stages(3.0) == [3.0]


def test_abandoning_keeps_the_best_of_the_completed_starts(batch_solution):
    """abandon=False runs every start to the end: the abandoned run returns the same minimum
    wherever the full run's best start converged (to round-off of the KKT tolerance)."""
    params, targets, sol = batch_solution
    full = solve_reach(params, targets, n_starts=6, seed=3, abandon=False)
    assert not full.start_abandoned.any()
    np.testing.assert_array_equal(full.converged, sol.converged)
    np.testing.assert_allclose(sol.cost, full.cost, rtol=1e-9)


def test_per_instance_params_and_uncontrolled_straight():
    p1 = make_params(40)
    p2 = make_params(40, deactivate="0.35:0.65")
    sol = solve_reach([p1, p2], [PAPER_TARGET, PAPER_TARGET])
    assert sol.converged.all()
    off = ~p2.controlled[:-1]
    assert np.all(sol.u[1][:-1][off] == 0) and np.all(sol.theta[1][:-1][off] == 0)
    assert sol.cost[1] > sol.cost[0]  # fewer controls: costlier


@pytest.mark.parametrize("preset", ["paper-test1", "paper-test2", "paper-test3", "paper-test4"])
def test_paper_reach_targets_reached(preset):
    """Paper Sec. 3.1: 'the particular choice of q* guarantees reachability in all these four cases'."""
    pre = get_preset(preset)
    sol = solve_reach(params_from_preset(pre), pre["target"], tau=pre["tau"], n_starts=8)
    assert sol.converged[0] and sol.kkt_residual[0] <= KKT_TOL
    assert sol.reach_error[0] < REACHED, f"{preset}: |tip - q*| = {sol.reach_error[0]:.3e}"
    # genuinely reachable, not a closest approach: the miss vanishes with tau (~ tau * multiplier)
    tight = solve_reach(params_from_preset(pre), pre["target"], tau=1e-6, n_starts=8)
    assert tight.converged[0] and tight.reach_error[0] < sol.reach_error[0] / 30


def test_bad_inputs():
    p = make_params(20)
    with pytest.raises(InputError, match="targets"):
        solve_reach(p, [[0.1, 0.2, 0.3]])
    with pytest.raises(InputError, match="tau"):
        solve_reach(p, PAPER_TARGET, tau=-1)
    with pytest.raises(InputError, match="n_starts"):
        solve_reach(p, PAPER_TARGET, n_starts=0)
    with pytest.raises(InputError, match="params.nodes"):
        solve_reach([make_params(20), make_params(30)], [PAPER_TARGET, PAPER_TARGET])


def test_warm_start_from_a_coarser_optimum():
    """u0 = the N = 50 optimum interpolated onto N = 100 converges to the cold solve's optimum,
    from that start, in fewer iterations than the cold starts need."""
    pre = get_preset("paper-test2")
    coarse = solve_reach(params_from_preset(pre, nodes=50), np.array([PAPER_TARGET]))
    fine = params_from_preset(pre, nodes=100)
    u0 = np.interp(fine.s, coarse.s, coarse.u[0])
    cold = solve_reach(fine, np.array([PAPER_TARGET]), n_starts=4)
    warm = solve_reach(fine, np.array([PAPER_TARGET]), n_starts=4, u0=u0)
    assert warm.n_starts == 5 and warm.converged[0]
    assert warm.cost[0] == pytest.approx(cold.cost[0], rel=1e-9)
    assert warm.start_iterations[0, -1] < cold.iterations[0]
    alone = solve_reach(fine, np.array([PAPER_TARGET]), n_starts=1, u0=np.zeros(101))
    assert alone.n_starts == 2
    with pytest.raises(InputError, match="u0"):
        solve_reach(fine, np.array([PAPER_TARGET]), u0=np.zeros(51))
