"""The two discretizations (docs/model.md): the consistent one is second order, the paper's is unchanged.

"consistent": joint k owns its dual cell D_k = [s_k - l/2, s_k + l/2] ∩ [0, 1]; the coefficients
are exact cell integrals cut by I. Its orders are measured here by self-convergence in N (static
optimal costs, a driven tip trajectory) and against the Euler-Bernoulli cantilever; "paper" is
checked against the literal formulas of the paper's model.
"""

import numpy as np
import pytest

from warp_softarm.errors import InputError
from warp_softarm.dynamics.integrator import simulate
from warp_softarm.physics.table import choose_substeps, estimate_stable_step, joint_table
from warp_softarm.model.params import make_params
from warp_softarm.model.presets import PAPER_TARGET, get_preset, params_from_preset
from warp_softarm.dynamics.state import TabulatedControl
from warp_softarm.statics.reach import solve_reach

#: first root of cos x cosh x = -1: the clamped-free beam's omega_1 = ROOT^2 sqrt(EI / rho)
CANTILEVER_ROOT = 1.8751040687119611


def _orders(values):
    """Observed orders log2(|d_k| / |d_{k+1}|) of successive differences (N doubling)."""
    d = np.abs(np.diff(np.asarray(values, dtype=np.float64), axis=0))
    if d.ndim > 1:
        d = d.reshape(d.shape[0], -1).max(axis=1)
    return np.log2(d[:-1] / d[1:])


# ------------------------------------------------------------------ coefficients


def test_paper_coefficients_are_the_literal_model():
    p = make_params(40, deactivate="0.35:0.65,0.8", discretization="paper")
    l = 1.0 / 40
    c = p.coefficients
    s = p.s
    eps = 0.1 * (1 - 0.9 * s)
    mu = np.where(np.isclose(s, 0.8) | ((s >= 0.35 - 1e-12) & (s <= 0.65 + 1e-12)), 0.0,
                  (1 - s) * np.exp(-0.1 * s**2 / np.maximum(1 - s**2, 1e-300)))
    mu[-1] = 0.0
    np.testing.assert_allclose(c.bending, eps, rtol=1e-15)
    np.testing.assert_allclose(c.control_stiffness, mu, rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(c.control_angle, l * 4 * np.pi * (1 + s**2), rtol=1e-15)
    np.testing.assert_allclose(c.control_gain, mu / (mu + eps), rtol=1e-13)
    w = np.full(41, l)
    w[[0, -1]] = l / 2
    np.testing.assert_array_equal(c.control_weight, np.where(mu > 0, w, 0.0))
    np.testing.assert_array_equal(c.curvature_length, np.full(41, l))


@pytest.mark.parametrize("nodes", [7, 40, 333])
def test_consistent_cells_are_exact_integrals(nodes):
    """Polynomial profiles: every cell integral has a closed form; I cuts cells anywhere."""
    a, b = 0.3137, 0.6021
    p = make_params(nodes, eps="0.2 + s", mu="1 + s**2", omega="3 - s", nu="0.5*s", gamma="2*s**3",
                    deactivate=[[a, b], 0.9])
    cells = p.cells
    l = 1.0 / nodes
    lo = np.maximum(np.arange(nodes) * l - l / 2, 0.0)
    hi = np.arange(nodes) * l + l / 2
    np.testing.assert_allclose(cells.length[:nodes], hi - lo, rtol=1e-14)
    free = (hi - lo) - np.clip(np.minimum(hi, b) - np.maximum(lo, a), 0.0, None)
    np.testing.assert_allclose(cells.free_length[:nodes], free, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(cells.omega[:nodes], 3 * (hi - lo) - (hi**2 - lo**2) / 2, rtol=1e-13)
    np.testing.assert_allclose(cells.gamma[:nodes], (hi**4 - lo**4) / 2, rtol=1e-12, atol=1e-16)
    # the free lengths cover [0, 1 - l/2] minus I; the tip half cell has no joint
    assert cells.free_length.sum() == pytest.approx(1 - l / 2 - (b - a), rel=1e-12)
    assert cells.length[nodes] == 0 and p.coefficients.control_weight[nodes] == 0


def test_consistent_cut_cell_stiffness_is_harmonic():
    """The cell's stiffness is 1 / int ds/(eps + mu 1_free): a cell half inside I, constant profiles."""
    n = 10
    p = make_params(n, eps="0.1", mu="0.3", deactivate=[[0.3, 0.7]])  # s_3 = 0.3: D_3 half free
    l = 1.0 / n
    compliance = (l / 2) / 0.4 + (l / 2) / 0.1
    assert p.coefficients.control_stiffness[3] == pytest.approx(l / compliance, rel=1e-13)
    assert p.coefficients.control_weight[3] == pytest.approx(l / 2, rel=1e-13)
    # W_3 = int over the free half of omega_bar = mu omega / (mu + eps), omega = 4 pi (1 + s^2)
    s = np.linspace(0.25, 0.3, 20001)
    w3 = np.trapezoid(0.3 * 4 * np.pi * (1 + s**2) / 0.4, s)
    assert p.alpha[3] == pytest.approx(w3, rel=1e-8)


def test_bad_discretization_names_the_field():
    with pytest.raises(InputError, match="discretization"):
        make_params(10, discretization="midpoint")


def test_rescaled_profiles_are_exact():
    p = make_params(30)
    q = p.rescaled(eps=2.0, mu=0.5)
    r = make_params(30, eps="0.2*(1-0.9*s)", mu="0.5*(1-s)*exp(-0.1*s**2/(1-s**2))")
    for name in ("control_stiffness", "control_angle", "control_weight", "constraint", "max_angle"):
        np.testing.assert_allclose(getattr(q.coefficients, name), getattr(r.coefficients, name), rtol=1e-13)


# ------------------------------------------------------------------ second order


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper-test1", "paper-test2", "paper-test3"])
def test_static_costs_converge_at_second_order(preset):
    """Observed order >= 1.9 on the finest pairs, N = 100 ... 800 (the ends of I cut cells)."""
    costs = []
    for n in (100, 200, 400, 800):
        sol = solve_reach(params_from_preset(get_preset(preset), nodes=n), np.array([PAPER_TARGET]), n_starts=4)
        assert sol.converged[0]
        costs.append(sol.cost[0])
    orders = _orders(costs)
    assert np.all(orders >= 1.9), (costs, orders)


def test_static_costs_paper_is_first_order():
    """The paper's model converges to the same optimum at first order (its ghost joint)."""
    costs = {}
    for d in ("paper", "consistent"):
        costs[d] = [solve_reach(params_from_preset(get_preset("paper-test1"), nodes=n, discretization=d),
                                np.array([PAPER_TARGET]), n_starts=4).cost[0] for n in (50, 100, 200)]
    orders = _orders(costs["paper"])
    assert np.all((orders > 0.8) & (orders < 1.3)), orders
    # the consistent costs at N = 200 are closer to the paper's extrapolated limit than the paper's
    limit = 2 * costs["paper"][2] - costs["paper"][1]
    assert abs(costs["consistent"][2] - limit) < 0.1 * abs(costs["paper"][2] - limit)


def test_grasp_cost_converges_at_second_order():
    """Test 6 (circle, point weights at s0 and 1), contact integrated along the links, N = 40 ... 320
    (each level adds the coarser optimum to its starts: one basin followed in N)."""
    from warp_softarm.statics.grasp import solve_grasp

    pre = get_preset("paper-test6")
    costs, previous = [], None
    for n in (40, 80, 160, 320):
        p = params_from_preset(pre, nodes=n)
        extra = None if previous is None else np.interp(p.s, np.linspace(0, 1, previous.size), previous)
        sol = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"], mesh_continuation=False,
                          extra_starts=extra)
        assert sol.converged[0]
        costs.append(sol.cost[0])
        previous = sol.u[0]
    orders = _orders(costs)
    assert np.all(orders >= 1.8), (costs, orders)


def _driven_tips(discretization, nodes, *, deactivate=None, amplitude=0.6, T=0.5, dt=2e-3):
    """Tip trajectories of a smooth control u = A cos 3s sin^2(2 pi t / T), one internal step for all N."""
    finest = make_params(nodes[-1], discretization=discretization, deactivate=deactivate)
    substeps = choose_substeps(dt, estimate_stable_step(finest))
    times = np.arange(int(round(T / dt)) + 1) * dt
    tips = []
    for n in nodes:
        p = make_params(n, discretization=discretization, deactivate=deactivate)
        u = amplitude * np.cos(3 * p.s)[None, :] * np.sin(2 * np.pi * times / T)[:, None] ** 2
        traj = simulate(p, TabulatedControl(times, u[None]), T=T, dt=dt, substeps=substeps)
        tips.append(traj.tip[:, 0])
    return np.array(tips)


def test_dynamics_tip_trajectory_converges_at_second_order():
    """Smooth control on the whole arm: max_t |tip_N - tip_2N| drops >= 2^1.8 per doubling."""
    tips = _driven_tips("consistent", [25, 50, 100, 200])
    orders = _orders(tips)
    assert np.all(orders >= 1.8), orders


@pytest.mark.slow
def test_dynamics_with_deactivated_region_converges_at_second_order():
    """Test 2's I = [0.35, 0.65] cuts the cells at its ends (N = 40 ... 320); a gentle control keeps
    the curvature penalty inactive (where it is active its (.)_+^2 switching limits the order)."""
    tips = _driven_tips("consistent", [40, 80, 160, 320], deactivate=[[0.35, 0.65]], amplitude=0.3)
    orders = _orders(tips)
    assert np.all(orders >= 1.8), orders


def _cantilever_params(n, discretization):
    return make_params(n, eps="0.1", mu="0", rho="1", nu="0", beta="0", gamma="0", discretization=discretization)


def _linear_modes(params):
    """omega^2 and link-angle shapes of the discrete arm linearized about the straight rest shape.

    Link angles psi_1..psi_N (psi_0 = 0, the clamp): transverse joint displacements
    w_k = l sum_{j<=k} psi_j, kinetic 1/2 sum m_k wdot_k^2, potential sum_k (eps_k + mu_k)/(2 l) theta_k^2
    with theta_k = psi_{k+1} - psi_k (the joint table's coefficients, physics/terms.py).
    """
    n = params.nodes
    l = params.link_length
    t = joint_table(params)
    lower = np.tril(np.ones((n, n))) * l  # w_1..w_N from psi_1..psi_N
    mass = lower.T @ np.diag(t["mass"][1:]) @ lower
    diff = np.zeros((n, n))  # theta_0..theta_{N-1} from psi
    diff[0, 0] = 1.0
    for k in range(1, n):
        diff[k, k], diff[k, k - 1] = 1.0, -1.0
    stiff = diff.T @ np.diag((t["eps"][:n] + t["mu"][:n]) / l) @ diff
    evals, evecs = np.linalg.eig(np.linalg.solve(mass, stiff))
    order = np.argsort(evals.real)
    return evals.real[order], evecs.real[:, order]


def test_cantilever_first_mode_converges_at_second_order():
    """Uniform beam, EI = 0.1, rho = 1: omega_1 against Euler-Bernoulli, N = 50 ... 400."""
    exact = CANTILEVER_ROOT**2 * np.sqrt(0.1)
    errors = {}
    for d in ("consistent", "paper"):
        errors[d] = np.array([abs(np.sqrt(_linear_modes(_cantilever_params(n, d))[0][0]) - exact) / exact
                              for n in (50, 100, 200, 400)])
    orders = np.log2(errors["consistent"][:-1] / errors["consistent"][1:])
    assert np.all(orders >= 1.8), (errors, orders)
    assert errors["consistent"][2] < 1e-4  # N = 200
    paper_orders = np.log2(errors["paper"][:-1] / errors["paper"][1:])
    assert np.all(np.abs(paper_orders - 1) < 0.2), paper_orders


def test_simulated_cantilever_swings_at_the_linearized_frequency():
    """The rollout kernels integrate the model the mode analysis linearizes: a small first-mode
    swing (N = 20) crosses zero after a half period of the discrete omega_1 (time error h^2)."""
    p = _cantilever_params(20, "consistent")
    evals, evecs = _linear_modes(p)
    omega = np.sqrt(evals[0])
    psi = evecs[:, 0] / np.abs(evecs[:, 0]).max() * 1e-3
    theta = np.zeros(21)
    theta[:20] = np.diff(np.concatenate([[0.0], psi]))
    half_period = np.pi / omega
    dt = 1e-3
    traj = simulate(p, np.zeros(21), T=round(1.2 * half_period / dt) * dt, dt=dt, initial_kappa=theta / p.curvature_lengths)
    x = traj.tip[:, 0, 0]
    crossing = np.flatnonzero(np.sign(x[1:]) != np.sign(x[:-1]))
    crossing = crossing[traj.t[crossing] > 0.3 * half_period][0]
    t_zero = traj.t[crossing] - x[crossing] * dt / (x[crossing + 1] - x[crossing])
    # the release from rest at the amplitude: the first zero is at a quarter period
    assert t_zero == pytest.approx(0.5 * half_period, rel=2e-4), (t_zero, 0.5 * half_period)


@pytest.mark.parametrize("discretization", ["consistent", "paper"])
def test_static_optimum_is_the_dynamics_equilibrium(discretization):
    """Both discretizations: the static relation is the dynamics' equilibrium at the same N."""
    params = params_from_preset(get_preset("paper-test2"), discretization=discretization)
    sol = solve_reach(params, np.array([PAPER_TARGET]), tau=1e-4)
    assert sol.converged[0]
    traj = simulate(params, sol.u, T=15.0, dt=0.05, record_every=50)
    gap = np.linalg.norm(traj.tip[-1, 0] - sol.tip[0])
    assert gap < 1e-5, gap
    assert np.linalg.norm(traj.tip[0, 0] - sol.tip[0]) > 0.3


# ------------------------------------------------------------------ interface


def test_cli_discretization_flag_reaches_result_json(tmp_path):
    """--discretization picks the model and is echoed; the paper's cost is the literal model's."""
    import json

    from warp_softarm.cli import main

    costs = {}
    for d in ("paper", "consistent"):
        out = tmp_path / d
        assert main(["reach", "--preset", "paper-test1", "--nodes", "20", "--no-figures", "--no-recording",
                     "--discretization", d, "--out", str(out)]) == 0
        res = json.loads((out / "result.json").read_text())
        assert res["discretization"] == d
        costs[d] = res["cost"]
        expected = solve_reach(params_from_preset(get_preset("paper-test1"), nodes=20, discretization=d),
                               np.array([PAPER_TARGET]), n_starts=res["n_starts"]).cost[0]
        assert res["cost"] == pytest.approx(expected, rel=1e-12)
    assert costs["paper"] != costs["consistent"]
    with pytest.raises(SystemExit) as exc:  # argparse names the flag and its choices, exit code 2
        main(["reach", "--preset", "paper-test1", "--discretization", "midpoint", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2


def test_config_discretization_key_and_override():
    from warp_softarm.config import setup_from_config

    base = setup_from_config({"nodes": 10})
    assert base.params[0].discretization == "consistent" and base.echo["discretization"] == "consistent"
    paper = setup_from_config({"nodes": 10, "discretization": "paper"})
    assert paper.params[0].discretization == "paper"
    assert setup_from_config({"nodes": 10, "discretization": "paper"},
                             discretization="consistent").params[0].discretization == "consistent"
    with pytest.raises(InputError, match="discretization"):
        setup_from_config({"nodes": 10, "discretization": "exact"})
