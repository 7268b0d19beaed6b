"""The implicit integrator (issue 14): order, agreement with RATTLE, equilibrium, cantilever,
energy without friction, exact inextensibility, divergence, selection.

Tolerances are named at the top with their reason.
"""

import numpy as np
import pytest

from warp_softarm.dynamics.integrator import TabulatedControl, simulate
from warp_softarm.errors import InputError, SimulationDiverged
from warp_softarm.model.equilibrium import equilibrium_shape
from warp_softarm.model.params import make_params

ORDER = 2.0               # midpoint-force RATTLE (symmetric, second order)
ORDER_TOL = 0.25          # on the observed order between successive halvings
LINK_TOL = 1e-12          # relative link-length error, float64 round-off (Newton to 1e-13 on |d|^2/l^2)
SETTLE_TOL = 1e-6         # distance to the discrete equilibrium (docs/model.md)
EB_BETA1 = 1.8751040687   # first root of 1 + cos b cosh b = 0 (cantilever)
EB_TOL = 1e-4             # the issue asks 1e-3; the consistent model is -2.1e-5 off at N = 200, the step ~1e-6
ENERGY_TOL = 1e-5         # relative energy error at h = 1e-3 without friction (measured 1.3e-6 at kappa0 = 1)
DRIFT_FRACTION = 0.2      # a drift over T = 20 must stay below this fraction of the oscillation
SWITCH_TIP_TOL = 2e-2     # implicit vs explicit tip after a control switched on at t = 0 (Test 2's I, h = 1e-3):
                          # the sum of both time errors on waves h does not resolve (measured 5.8e-3 at N = 50,
                          # u = 1, T = 0.03; 1.3e-2 over T = 0.05; 1.9e-3 at N = 100, u = 0.25)
RINGING_FRACTION = 1 / 3  # steps on which the base's velocities reverse (measured 0.42 and 0.58)


def _ramp_control(p, T=0.5, amplitude=0.6):
    """u = amplitude cos 3s sin^2(2 pi t / T): switched on smoothly, so the error is the scheme's."""
    ts = np.linspace(0.0, T, 101)
    return TabulatedControl(ts, amplitude * np.cos(3 * p.s)[None, :] * np.sin(2 * np.pi * ts / T)[:, None] ** 2)


def _tip(p, u, *, dt, substeps, integrator, T=0.5):
    return simulate(p, u, T=T, dt=dt, substeps=substeps, integrator=integrator).tip[:, 0]


def test_tip_converges_at_second_order_in_the_step():
    """Paper parameters (friction and the curvature penalty on), N = 20, h = 4e-3 ... 5e-4 against h = 6.25e-5.

    Measured: max_t |tip_h - tip_ref| = 1.1e-2, 2.9e-3, 6.8e-4, 1.6e-4, orders 2.00, 2.08, 2.04.
    """
    p = make_params(20)
    u = _ramp_control(p)
    ref = _tip(p, u, dt=4e-3, substeps=64, integrator="implicit")
    errs = [np.max(np.linalg.norm(_tip(p, u, dt=4e-3, substeps=s, integrator="implicit") - ref, axis=1))
            for s in (1, 2, 4, 8)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(np.abs(orders - ORDER) < ORDER_TOL), f"orders {orders}, errors {errs}"


def test_agrees_with_explicit_within_their_time_errors():
    """Same N, same model: the implicit step h = 1e-3 and RATTLE at its stable step differ by no more than
    the sum of their own time errors (each estimated from a run at half the step), and RATTLE's tip
    approaches the implicit reference as its step shrinks (it is first order with friction: the
    second friction kick uses v_n+1/2; measured 7.8e-4, 3.4e-4, 1.6e-4 against the reference).
    """
    p = make_params(20)
    u = _ramp_control(p)
    dt = 4e-3
    ref = _tip(p, u, dt=dt, substeps=64, integrator="implicit")
    imp, imp2 = (_tip(p, u, dt=dt, substeps=s, integrator="implicit") for s in (4, 8))
    auto = simulate(p, u, T=0.5, dt=dt).substeps
    exp, exp2 = (_tip(p, u, dt=dt, substeps=s, integrator="explicit") for s in (auto, 2 * auto))
    err_imp = np.max(np.linalg.norm(imp - imp2, axis=1)) * 4 / 3          # Richardson, order 2
    err_exp = np.max(np.linalg.norm(exp - exp2, axis=1)) * 2               # Richardson, order 1
    gap = np.max(np.linalg.norm(imp - exp, axis=1))
    assert gap < 1.2 * (err_imp + err_exp), (gap, err_imp, err_exp)
    to_ref = [np.max(np.linalg.norm(x - ref, axis=1)) for x in (exp, exp2)]
    assert to_ref[1] < 0.6 * to_ref[0], to_ref


def test_settles_on_discrete_equilibrium():
    """Constant control with the paper's friction -> sin(theta_k) = g_k sin(a_k u_k) (as test_integrator)."""
    p = make_params(20, deactivate=[[0.35, 0.65]])
    u = 0.7 * np.cos(3 * p.s)
    tr = simulate(p, u, T=20.0, dt=1e-2, record_every=100, integrator="implicit")
    err = np.max(np.abs(tr.q[-1, 0] - equilibrium_shape(p, u)))
    assert err < SETTLE_TOL, err


def _cantilever_curvature(s):
    b = EB_BETA1
    sig = (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))
    return b**2 * (np.cosh(b * s) + np.cos(b * s) - sig * (np.sinh(b * s) + np.sin(b * s)))


def test_cantilever_first_mode_at_200_nodes():
    """Uniform cantilever (EI = 1, rho = 1, mu = nu = beta = gamma = 0), consistent model, N = 200, h = dt = 1e-3,
    started in the continuous first mode: omega_1 = 1.8751^2 sqrt(EI/rho). Measured -2.19e-5 (the
    model's spatial error at N = 200 is -2.1e-5: the step adds ~(omega h)^2/12 = 1e-6)."""
    p = make_params(200, eps="1", mu="0", rho="1", nu="0", beta="0", gamma="0", discretization="consistent")
    tr = simulate(p, 0.0, T=4.0, dt=1e-3, initial_kappa=1e-3 * _cantilever_curvature(p.s), integrator="implicit")
    assert tr.substeps == 1
    x, t = tr.tip[:, 0, 0], tr.t
    i = np.flatnonzero((x[:-1] > 0) & (x[1:] <= 0))
    crossings = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    assert crossings.size >= 2
    rel = 2 * np.pi / np.mean(np.diff(crossings)) / (EB_BETA1**2) - 1
    assert abs(rel) < EB_TOL, rel


def test_energy_without_friction_neither_drifts_nor_decays():
    """nu = beta = gamma = 0, released from kappa = 1, T = 20 (20 000 steps of h = 1e-3): the energy error
    oscillates with no trend, and is the scheme's O(h^2) error (h/2 divides it by ~4).

    Measured over T = 40: max |E - E0| / E0 = 1.35e-6, 3.5e-7, 8.6e-8 (h = 1e-3, 5e-4, 2.5e-4), means
    over 2 s windows 4.4e-7 ... 5.9e-7 at h = 1e-3 with no trend. (From kappa = 2 the motion is
    irregular and the window means wander within the same O(h^2) band, 0.7e-6 ... 4.2e-6.)
    """
    p = make_params(20, nu="0", beta="0", gamma="0")
    maxima = []
    for substeps in (10, 20):
        tr = simulate(p, 0.0, T=20.0, dt=1e-2, substeps=substeps, initial_kappa=np.full(21, 1.0), integrator="implicit")
        e = tr.total_energy[:, 0]
        de = (e - e[0]) / e[0]
        big = np.max(np.abs(de))
        trend = abs(np.polyfit(tr.t, de, 1)[0]) * 20.0
        quarter = de.size // 4
        shift = abs(np.mean(de[-quarter:]) - np.mean(de[:quarter]))
        assert big < ENERGY_TOL, big
        assert trend < DRIFT_FRACTION * big and shift < DRIFT_FRACTION * big, (trend, shift, big)
        maxima.append(big)
    assert abs(np.log2(maxima[0] / maxima[1]) - ORDER) < 2 * ORDER_TOL, maxima


def test_link_lengths_exact(paper_params):
    tr = simulate(paper_params, 0.6 * np.cos(2 * paper_params.s), T=0.3, dt=1e-3, integrator="implicit")
    assert tr.substeps == 1
    assert tr.link_error.max() < LINK_TOL, tr.link_error.max()
    assert tr.max_constraint_error < 1e-13


def test_float32_runs_at_its_tolerance(paper_params):
    """float32: links to ~4e-6 (positions of size 1 on links of 0.02), the tip within ~2e-5 of float64."""
    u = 0.6 * np.cos(2 * paper_params.s)
    single = simulate(paper_params, u, T=0.2, dt=1e-3, integrator="implicit", precision="float32")
    double = simulate(paper_params, u, T=0.2, dt=1e-3, integrator="implicit")
    assert single.link_error.max() < 1e-5, single.link_error.max()
    assert np.abs(single.tip - double.tip).max() < 1e-4


def test_divergence_names_the_step(paper_params):
    """A step too large for the Newton solve (h = 0.02, a full-strength control step; halved 4 times it
    still fails at t = 0.1) is an error naming the step, never garbage."""
    with pytest.raises(SimulationDiverged, match=r"arm 1: the implicit step h = 0.02 from t = [0-9.]+ did not converge "
                                                 r"in \d+ Newton iterations even halved 4 times"):
        simulate(paper_params, np.stack([np.zeros(51), np.ones(51)]), T=0.2, dt=0.02, substeps=1,
                 integrator="implicit")


def test_batch_independence_and_tabulated_control():
    """An arm's trajectory does not depend on the other arms of its launch; a ramp is not its end value."""
    ps = [make_params(12), make_params(12, deactivate=[[0.3, 0.6]]), make_params(12, beta="0.5")]
    u = np.stack([0.3 * np.ones(13), -0.5 * ps[0].s, np.sin(4 * ps[0].s)])
    both = simulate(ps, u, T=0.05, dt=1e-3, integrator="implicit")
    for i in range(3):
        alone = simulate(ps[i], u[i], T=0.05, dt=1e-3, integrator="implicit")
        np.testing.assert_array_equal(both.q[:, i], alone.q[:, 0])
        np.testing.assert_array_equal(both.sigma[:, i], alone.sigma[:, 0])
    ramp = simulate(ps[0], TabulatedControl([0.0, 0.05], [np.zeros(13), np.full(13, 0.3)]), T=0.05, dt=1e-3,
                    integrator="implicit")
    assert np.abs(ramp.tip[-1] - both.tip[-1, 0]).max() > 1e-4


def test_step_rule_is_recorded_and_independent_of_nodes():
    a = simulate(make_params(50), 0.2, T=2e-3, dt=1e-3, integrator="implicit")
    b = simulate(make_params(100), 0.2, T=2e-3, dt=1e-3, integrator="implicit")
    assert a.stable_step["integrator"] == "implicit" and "accuracy" in a.stable_step["reason"]
    assert a.substeps == b.substeps == 1
    assert abs(a.stable_step["step"] - b.stable_step["step"]) < 0.05 * a.stable_step["step"]


def test_unknown_integrator_is_an_input_error():
    with pytest.raises(InputError, match="integrator"):
        simulate(make_params(8), 0.2, T=1e-3, dt=1e-3, integrator="rk4")


GRAD_RTOL = 1e-6          # tape gradient vs central differences (float64; measured 2e-9 ... 9e-8)


def test_taped_gradient_matches_central_differences():
    """d loss / d u of 20 implicit steps (2 arms, u tabulated at 3 times) with the paper's friction and the
    curvature penalty active (the initial turning angles exceed the bound on the first half of the arm)."""
    from warp_softarm.control.kernels.implicit_taped import ImplicitTapedRollout
    from warp_softarm.dynamics.state import initial_positions
    from warp_softarm.physics.table import build_model, joint_table

    n = 10
    p = make_params(n)
    kappa = np.stack([np.where(p.s < 0.5, 14.0, 2.0), np.where(p.s < 0.5, 7.0, -3.0)])
    q0 = initial_positions(p, 2, kappa)
    d = np.diff(np.concatenate([np.tile([[[0.0, 1.0 / n]]], (2, 1, 1)), q0], axis=1), axis=1)  # ghost d_0, d_1..d_N
    cos_theta = np.sum(d[:, :-1] * d[:, 1:], axis=-1) * n**2
    assert np.any(cos_theta[0] < joint_table(p)["cos_alpha"][:n] - 1e-3), "the curvature penalty is not active"
    assert p.beta.min() > 0 and p.gamma.min() > 0
    rng = np.random.default_rng(0)
    times = np.array([0.0, 0.01, 0.02])
    values = rng.uniform(-0.8, 0.8, (2, 3, n + 1))
    ro = ImplicitTapedRollout(build_model(p), TabulatedControl(times, values), q0, targets=np.array([[0.3, -0.4]]),
                              dt=1e-3, substeps=1, intervals=20)
    _, grad = ro.loss_and_gradient(values)
    eps = 1e-6
    for idx in [(0, 0, 3), (0, 1, 5), (1, 2, 7), (1, 1, 0), (0, 2, 9), (1, 0, 2)]:
        plus, minus = values.copy(), values.copy()
        plus[idx] += eps
        minus[idx] -= eps
        fd = (ro.loss_and_gradient(plus, gradient=False)[0].sum()
              - ro.loss_and_gradient(minus, gradient=False)[0].sum()) / (2 * eps)
        assert abs(grad[idx] - fd) <= GRAD_RTOL * abs(fd), (idx, grad[idx], fd)


def test_halves_a_step_where_newton_fails():
    """Paper Test 2's I = [0.35, 0.65] at N = 50 with u = 1 switched on at t = 0 (too violent for h = 1e-3)
    beside a calm arm: the Newton solve fails on a step, which is redone as halves (the arm's own: a
    batch with a calm arm gives each arm its solo trajectory), and the result follows the explicit
    integrator's to its time error."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    p = make_params(50, deactivate=[[0.35, 0.65]])
    u = np.stack([np.full(51, 1.0), np.zeros(51)])
    ro = ImplicitRollout(build_model(p), as_tabulated(u, 50), initial_positions(p, 2), targets=np.zeros((1, 2)),
                         dt=1e-3, substeps=1)
    ro.advance(30)
    ro.check()
    halved = ro.halved_steps
    assert halved[0] > 0 and halved[1] == 0, halved
    assert ro.lanes == 2  # both arms in one group: the calm arm's lane-mate halves its steps
    alone = simulate(p, u[0], T=0.03, dt=1e-3, integrator="implicit")
    np.testing.assert_array_equal(ro.state.numpy()[0][0], alone.q[-1, 0])
    calm = simulate(p, u[1], T=0.03, dt=1e-3, integrator="implicit")
    np.testing.assert_array_equal(ro.state.numpy()[0][1], calm.q[-1, 0])
    explicit = simulate(p, u[0], T=0.03, dt=1e-3)
    assert np.abs(alone.tip - explicit.tip).max() < SWITCH_TIP_TOL, np.abs(alone.tip - explicit.tip).max()


def test_newton_starts_where_the_stiff_modes_ring():
    """Issue 23's root cause, small: the midpoint rule leaves the stiff modes near the clamp that h does
    not resolve oscillating near the step's Nyquist frequency (the base's velocities reverse from step to
    step, the mean velocity ~ 0). The Newton start q_n + h vh_n-1/2 (the last step's mean velocity)
    follows them; the extrapolation q_n + h (3 v_n - v_n-1)/2 it replaced doubled them (~ q_n + 2 h v_n),
    started Newton 0.2-0.5 l off in those modes, where the step's Jacobian is indefinite, and failed:
    Test 2 from rest at N = 50 with u = 1 halved 159 of 30 steps (94 Newton iterations a step) and
    diverged alone at t = 0.036; at N = 100 with the paper's u = 0.25 it halved steps too."""
    from warp_softarm.dynamics.implicit import MAX_NEWTON

    for n, level, T in ((50, 1.0, 0.05), (100, 0.25, 0.05)):
        p = make_params(n, deactivate=[[0.35, 0.65]])
        tr = simulate(p, level, T=T, dt=1e-3, integrator="implicit")   # raised SimulationDiverged before (N = 50)
        v = tr.qdot[1:, 0, 1:6]
        reversed_base = np.sum(v[1:] * v[:-1], axis=(1, 2)) < 0.0
        assert reversed_base.mean() > RINGING_FRACTION, reversed_base.mean()   # the stiff modes do ring
        explicit = simulate(p, level, T=T, dt=1e-3)
        assert np.abs(tr.tip - explicit.tip).max() < SWITCH_TIP_TOL, (n, np.abs(tr.tip - explicit.tip).max())
    # the paper's Test 2 level at N = 100: no Newton failure at all, about 5 iterations a step
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    p = make_params(100, deactivate=[[0.35, 0.65]])
    ro = ImplicitRollout(build_model(p), as_tabulated(np.full(101, 0.25), 100), initial_positions(p, 1),
                         targets=np.zeros((1, 2)), dt=1e-3, substeps=1)
    ro.advance(50)
    ro.check()
    assert ro.halved_steps[0] == 0 and ro.newton_iterations[0] < 50 * MAX_NEWTON / 2, (
        ro.halved_steps, ro.newton_iterations)


@pytest.mark.xfail(raises=SimulationDiverged, strict=True,
                   reason="issue 23, open: the midpoint step's growing Nyquist mode where the penalty is active")
def test_smooth_control_runs_at_200_nodes():
    """Issue 23's remaining failure, reproduced: the paper's profiles, no deactivated region,
    u = 0.9 sin(pi t), N = 200, h = dt = 1e-3, which the explicit integrator runs. The Newton solves
    converge, but where the curvature penalty is active near the clamp the midpoint step maps the
    model's fast local growth there to eigenvalues below -1 (docs/dynamics.md): the base's velocity
    grows ~1.5x a step until no step can be solved (t = 0.363). Passes once the scheme damps it."""
    p = make_params(200)
    ts = np.linspace(0.0, 0.4, 41)
    u = TabulatedControl(ts, 0.9 * np.sin(np.pi * ts)[:, None] * np.ones(201)[None, :])
    tr = simulate(p, u, T=0.4, dt=1e-3, integrator="implicit")
    assert np.all(np.isfinite(tr.tip))


def test_adaptive_steps_run_the_200_node_case():
    """The case above with rtol = DEFAULT_RTOL: the adaptive step shrinks where the fixed one stops
    (measured: 1131 steps to t = 0.45, 48 rejected, the smallest 6.25e-5) and the tip follows the
    explicit integrator's (measured 1.0e-4; the fixed step's own gap before it stops is 3.6e-4)."""
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL

    p = make_params(200)
    ts = np.linspace(0.0, 0.45, 46)
    u = TabulatedControl(ts, 0.9 * np.sin(np.pi * ts)[:, None] * np.ones(201)[None, :])
    tr = simulate(p, u, T=0.45, dt=1e-3, integrator="implicit", rtol=DEFAULT_RTOL)
    assert tr.stable_step["rejected_steps"] > 0 and tr.stable_step["min_step"] < 1e-3 / 4, tr.stable_step
    assert tr.link_error.max() < LINK_TOL
    explicit = simulate(p, u, T=0.45, dt=1e-3)
    assert np.abs(tr.tip - explicit.tip).max() < 1e-3, np.abs(tr.tip - explicit.tip).max()


def test_paper_test2_runs_implicit_at_200_nodes():
    """Issue 23's bar: paper Test 2 (u = 0.25 switched on at t = 0, I = [0.35, 0.65]) at N = 200. The
    fixed step stops (measured t = 0.111); the adaptive step at DEFAULT_RTOL runs (827 steps, 14
    rejected, the smallest 3.1e-5), and its tip stays within the robustness suite's 5e-3 of the
    explicit integrator's (measured 1.15e-3 over T = 0.5; 1.2e-3 over T = 2, bench_implicit_adaptive.md)."""
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL

    p = make_params(200, deactivate=[[0.35, 0.65]])
    with pytest.raises(SimulationDiverged):
        simulate(p, 0.25, T=0.5, dt=1e-3, integrator="implicit")
    tr = simulate(p, 0.25, T=0.5, dt=1e-3, integrator="implicit", rtol=DEFAULT_RTOL)
    explicit = simulate(p, 0.25, T=0.5, dt=1e-3)
    assert tr.link_error.max() < LINK_TOL
    assert np.abs(tr.tip - explicit.tip).max() < 5e-3, np.abs(tr.tip - explicit.tip).max()


def test_converges_at_large_n():
    """N = 800: the constraint residual's round-off floor (1.8e-13 in float64) is above the 1e-13 of
    small N; the tolerance follows it (dynamics.implicit.constraint_tolerance), so no false divergence."""
    tr = simulate(make_params(800), 0.25, T=5e-3, dt=1e-3, integrator="implicit")
    assert tr.link_error.max() < 1e-12, tr.link_error.max()


# ---------------------------------------------------------------- vector lanes (K arms per thread)

LANES_Q_TOL = 1e-12       # lanes vs one arm per thread, float64: the lanes' force/friction passes and
                          # divide_by (a product with 1/s) change round-off only (measured <= 1.2e-15)



def _implicit_state(params, u, *, lanes, dt, intervals, precision="float64"):
    """(q, qdot, sigma, status, halved, factorizations) of an ImplicitRollout after ``intervals`` steps."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    plist = params if isinstance(params, list) else [params]
    n = plist[0].nodes
    tab = u if isinstance(u, TabulatedControl) else as_tabulated(u, n)
    B = max(len(plist), tab.values.shape[0])
    ro = ImplicitRollout(build_model(plist, precision=precision), tab, initial_positions(plist[0], B),
                         targets=np.zeros((1, 2)), dt=dt, substeps=1, lanes=lanes)
    ro.advance(intervals)
    q, qd = ro.state.numpy()
    return (q, qd, ro.sigma.numpy(), ro._base.status.numpy(), ro.halved_steps, ro.factorizations,
            ro.newton_iterations, ro.lanes)


# five arms at N = 20, h = 8e-3, constant controls 0 ... 1: arm 3 fails Newton on some steps and
# halves them (9 redone steps, 224 factorizations against 20 for the calm arm; before issue 23's
# Newton start arms 3 and 4 redid 26 and 1, with 465 and 55), so the lanes of one group disagree on
# refactoring and on the step size; groups of 4 (one padded)
HALVING_U = (0.0, 0.3, 0.6, 1.0, -0.8)


def test_lanes_match_one_arm_kernel_with_halving():
    """The vector-lane kernel (4 float64 arms per thread) integrates the map of the one-arm kernel, to
    round-off, with per-arm parameters, a control tabulated in time and per-arm step halving. Also
    for the arms that redo steps: a failed solve restarts from the step's first multipliers (before
    issue 23 a retry started from the failed solve's last ones, which left those arms 9.3e-11 apart,
    at the Newton tolerance, and could converge to a spurious root: at N = 200 a step from
    t = 0.853 ended with Lambda_1 400 times the step before's and |v| = 221 at node 3)."""
    p = make_params(20)
    u = np.stack([np.full(21, a) for a in HALVING_U])
    one = _implicit_state(p, u, lanes=0, dt=8e-3, intervals=20)
    four = _implicit_state(p, u, lanes=4, dt=8e-3, intervals=20)
    assert four[-1] == 4 and one[-1] == 0
    assert one[4][3] > 0 and one[4][0] == 0, one[4]               # the schedule this test is about
    np.testing.assert_array_equal(four[4], one[4])                # same halvings,
    np.testing.assert_array_equal(four[5], one[5])                # same factorizations,
    np.testing.assert_array_equal(four[6], one[6])                # same Newton iterations
    calm = one[4] < 2
    dq = np.abs(four[0] - one[0]).max(axis=(1, 2))
    assert dq.max() < LANES_Q_TOL, dq  # also the arms that redo steps (each retry from the step's start)
    dv = np.abs(four[1] - one[1]).max(axis=(1, 2))
    assert dv[calm].max() < 1e-12 * np.abs(one[1]).max(), dv
    rng = np.random.default_rng(3)
    ps = [make_params(16, nu="0.3", beta=str(0.1 * i), gamma="1e-3") for i in range(7)]
    tab = TabulatedControl([0.0, 0.02, 0.04], rng.uniform(-0.8, 0.8, (7, 3, 17)))
    one = _implicit_state(ps, tab, lanes=0, dt=1e-3, intervals=40)
    four = _implicit_state(ps, tab, lanes=4, dt=1e-3, intervals=40)
    assert np.abs(four[0] - one[0]).max() < LANES_Q_TOL
    assert np.abs(four[2] - one[2]).max() < 1e-8 * np.abs(one[2]).max()


def test_lanes_batch_independence_with_halving_and_stops():
    """An arm's trajectory does not depend on its lane or on its group's other arms, bit for bit: the
    batch permuted (other lanes and groups, the padding moved), each arm alone (one lane), in
    float64 and float32, with arms that halve steps beside calm ones, and (h = 1e-2 at N = 30) arms
    that fail for good beside arms that go on."""
    rng = np.random.default_rng(5)
    perm = rng.permutation(len(HALVING_U))
    for n, dt in ((20, 8e-3), (30, 1e-2)):
        p = make_params(n)
        u = np.stack([np.full(n + 1, a) for a in HALVING_U])
        for precision in ("float64", "float32"):
            base = _implicit_state(p, u, lanes=None, dt=dt, intervals=20, precision=precision)
            assert base[-1] == (4 if precision == "float64" else 8)
            shuffled = _implicit_state(p, u[perm], lanes=None, dt=dt, intervals=20, precision=precision)
            for a, b in zip(base[:7], shuffled[:7]):
                np.testing.assert_array_equal(b, a[perm])
            if precision == "float64":
                if n == 30:
                    assert np.any(base[3] != 0) and np.any(base[3] == 0), base[3]   # some stop, some go on
                for arm in range(len(HALVING_U)):
                    alone = _implicit_state(p, u[arm:arm + 1], lanes=None, dt=dt, intervals=20)
                    assert alone[-1] == 1
                    for a, b in zip(base[:7], alone[:7]):
                        np.testing.assert_array_equal(b[0], a[arm])


# ---------------------------------------------------------------- adaptive steps (issue 23, item 4)

ADAPTIVE_ORDER = 2.0 / 3.0  # error-per-step control of a second-order step: local error ~ H^3 <= rtol, so
                            # H ~ rtol^(1/3) and the global error ~ H^2 ~ rtol^(2/3) (measured: 8.9e-3,
                            # 1.9e-3, 4.5e-4, 1.0e-4, 2.0e-5 at rtol = 1e-3 ... 1e-7, N = 20, h_max = 1e-2)
ADAPTIVE_ERR_FACTOR = 3.0   # max tip error <= this * rtol^(2/3) on an arm of length 1 (measured 0.9-1.0)


def _adaptive_state(params, u, *, lanes, dt, intervals, rtol, max_level=None, precision="float64"):
    """(q, qdot, sigma, status, accepted, rejected, min_step, max_step, newton, lanes) of an adaptive
    ImplicitRollout after ``intervals`` output intervals of dt (h_max = dt)."""
    from warp_softarm.dynamics.implicit import MAX_LEVEL, ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    plist = params if isinstance(params, list) else [params]
    n = plist[0].nodes
    tab = u if isinstance(u, TabulatedControl) else as_tabulated(u, n)
    B = max(len(plist), tab.values.shape[0])
    ro = ImplicitRollout(build_model(plist, precision=precision), tab, initial_positions(plist[0], B),
                         targets=np.zeros((1, 2)), dt=dt, substeps=1, lanes=lanes, rtol=rtol,
                         max_level=MAX_LEVEL if max_level is None else max_level)
    ro.advance(intervals)
    q, qd = ro.state.numpy()
    c = ro.step_counts()
    return (q, qd, ro.sigma.numpy(), ro._base.status.numpy(), c["accepted_steps"], c["rejected_steps"],
            c["min_step"], c["max_step"], ro.newton_iterations, ro.lanes)


def _control_step(n, t_on=0.05, amplitude=0.8):
    """u = 0 until t_on, then amplitude on the whole arm (switched on within 1 ms)."""
    return TabulatedControl([0.0, t_on, t_on + 1e-3, 1.0],
                            np.array([0.0, 0.0, amplitude, amplitude])[:, None] * np.ones(n + 1)[None, :])


def test_adaptive_error_follows_rtol():
    """Paper parameters, N = 20, the smooth ramp of the order test with h_max = 1e-2 (10x the accuracy
    step): against the fixed step h = 1e-2/128, the tip error falls with rtol as rtol^(2/3) (100x
    smaller rtol: 21x smaller error; measured 18.9x) and stays within a small multiple of it; a loose
    rtol takes steps of h_max (error 2.0e-2: the fixed step h_max/2's, its halves), a tight one
    shrinks them."""
    p = make_params(20)
    u = _ramp_control(p)
    ref = simulate(p, u, T=0.5, dt=1e-2, substeps=128, integrator="implicit").tip[:, 0]
    errs = {}
    for rtol in (1e-4, 1e-6):
        tr = simulate(p, u, T=0.5, dt=1e-2, substeps=1, integrator="implicit", rtol=rtol)
        errs[rtol] = np.linalg.norm(tr.tip[:, 0] - ref, axis=1).max()
        assert errs[rtol] < ADAPTIVE_ERR_FACTOR * rtol ** ADAPTIVE_ORDER, (rtol, errs[rtol])
        assert tr.stable_step["min_step"] < 1e-2 and tr.stable_step["max_step"] <= 1e-2, tr.stable_step
        assert tr.link_error.max() < LINK_TOL
    ratio = errs[1e-4] / errs[1e-6]
    assert ratio > 0.5 * 100 ** ADAPTIVE_ORDER, (ratio, errs)
    loose = simulate(p, u, T=0.5, dt=1e-2, substeps=1, integrator="implicit", rtol=1.0)
    assert loose.stable_step["min_step"] == 1e-2 and loose.stable_step["rejected_steps"] == 0
    assert np.linalg.norm(loose.tip[:, 0] - ref, axis=1).max() > 10 * errs[1e-6]


def test_adaptive_step_shrinks_at_an_abrupt_control_and_grows_back():
    """N = 50, u = 0.8 switched on at t = 0.05 within 1 ms, rtol = 1e-5, h_max = dt = 1e-3: steps of h
    before, a rejected step and halved ones at the switch (measured: 13 steps in its 10 ms, 1 rejected,
    smallest 5e-4), steps of h again from 10 ms after it; the tip follows the explicit integrator."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import initial_positions
    from warp_softarm.physics.table import build_model

    p = make_params(50)
    u = _control_step(50)
    ro = ImplicitRollout(build_model(p), u, initial_positions(p, 1), targets=np.zeros((1, 2)), dt=1e-3, substeps=1,
                         rtol=1e-5)
    per_chunk, rejected = [], []
    for _ in range(10):
        ro.advance(10)
        ro.check()
        c = ro.step_counts()
        per_chunk.append(int(c["accepted_steps"][0]))
        rejected.append(int(c["rejected_steps"][0]))
    per_chunk = np.diff([0] + per_chunk)
    assert np.all(per_chunk[:5] == 10) and rejected[4] == 0, (per_chunk, rejected)     # smooth: steps of h
    assert per_chunk[5] > 10 and rejected[5] > 0, (per_chunk, rejected)               # the switch: shrinks
    assert ro.step_counts()["min_step"][0] < 1e-3 and ro.step_counts()["max_step"][0] == 1e-3
    assert np.all(per_chunk[7:] == 10) and rejected[-1] == rejected[6], (per_chunk, rejected)   # grows back
    adaptive = simulate(p, u, T=0.1, dt=1e-3, integrator="implicit", rtol=1e-5, record_every=10)   # same launches
    np.testing.assert_array_equal(adaptive.q[-1, 0], ro.state.numpy()[0][0])
    explicit = simulate(p, u, T=0.1, dt=1e-3, record_every=10)
    assert np.abs(adaptive.tip - explicit.tip).max() < SWITCH_TIP_TOL, np.abs(adaptive.tip - explicit.tip).max()


def test_adaptive_batch_independence_in_both_layouts():
    """With rtol, an arm's trajectory, step counts and stop do not depend on the other arms of its
    launch, bit for bit, one arm per thread and in vector lanes (lanes of one group on different
    levels, rejecting at different times): five constant controls at N = 20, h_max = 8e-3, rtol =
    1e-5 (steps of 8e-3 for the calm arm, down to 1e-3 for the others), and with the floor at 2e-3
    (max_level = 3), where two arms stop (at step 1 and 16) beside three that go on. The batch
    permuted, and each arm alone."""
    rng = np.random.default_rng(7)
    perm = rng.permutation(len(HALVING_U))
    p = make_params(20)
    u = np.stack([np.full(21, a) for a in HALVING_U])
    for lanes in (0, None):
        for max_level in (None, 3):
            kw = dict(lanes=lanes, dt=8e-3, intervals=20, rtol=1e-5, max_level=max_level)
            base = _adaptive_state(p, u, **kw)
            assert base[-1] == (0 if lanes == 0 else 4)
            if max_level is None:
                assert np.all(base[3] == 0) and len(set(base[6].tolist())) > 1, (base[3], base[6])
            else:
                assert np.any(base[3] != 0) and np.any(base[3] == 0), base[3]       # some stop, some go on
            shuffled = _adaptive_state(p, u[perm], **kw)
            for a, b in zip(base[:9], shuffled[:9]):
                np.testing.assert_array_equal(b, a[perm])
            for arm in range(len(HALVING_U)):
                alone = _adaptive_state(p, u[arm:arm + 1], **kw)
                for a, b in zip(base[:9], alone[:9]):
                    np.testing.assert_array_equal(b[0], a[arm])


def test_adaptive_float32_and_layouts_agree():
    """float32 runs the adaptive step at its precision (tip within 1e-4 of float64), and the vector
    lanes integrate the one-arm kernel's map (same step sequence, q to round-off)."""
    ps = [make_params(16), make_params(16, deactivate=[[0.3, 0.6]])]
    u = _control_step(16, t_on=0.01)
    one = _adaptive_state(ps, u, lanes=0, dt=2e-3, intervals=25, rtol=1e-5)
    lanes = _adaptive_state(ps, u, lanes=None, dt=2e-3, intervals=25, rtol=1e-5)
    for k in (3, 4, 5):
        np.testing.assert_array_equal(lanes[k], one[k])
    assert one[5].max() > 0 and np.all(one[3] == 0), one[3:6]
    assert np.abs(lanes[0] - one[0]).max() < LANES_Q_TOL
    for layout in (0, None):
        f32 = _adaptive_state(ps, u, lanes=layout, dt=2e-3, intervals=25, rtol=1e-4, precision="float32")
        f64 = _adaptive_state(ps, u, lanes=layout, dt=2e-3, intervals=25, rtol=1e-4)
        assert np.all(f32[3] == 0)
        assert np.abs(f32[0][:, -1] - f64[0][:, -1]).max() < 1e-4


def test_fixed_step_unchanged_and_loose_rtol_is_two_halves():
    """rtol = None is the fixed step (no adaptive counts recorded); with a tolerance no step fails,
    each accepted step H = h is its two halves: the fixed step at substeps = 2, bit for bit (a
    time-constant control; both layouts)."""
    p = make_params(20)
    fixed = simulate(p, 0.3, T=0.03, dt=1e-3, integrator="implicit")
    assert "accepted_steps" not in fixed.stable_step and "rtol" not in fixed.stable_step
    again = simulate(p, 0.3, T=0.03, dt=1e-3, integrator="implicit", rtol=None)
    np.testing.assert_array_equal(again.q, fixed.q)
    halves = simulate(p, 0.3, T=0.03, dt=1e-3, substeps=2, integrator="implicit")
    loose = simulate(p, 0.3, T=0.03, dt=1e-3, integrator="implicit", rtol=1e30)
    assert loose.stable_step["accepted_steps"] == 30 and loose.stable_step["rejected_steps"] == 0
    np.testing.assert_array_equal(loose.q, halves.q)
    np.testing.assert_array_equal(loose.sigma, halves.sigma)
    u = np.stack([np.full(21, a) for a in (0.3, -0.5, 0.1)])
    for lanes in (0, None):
        a = _adaptive_state(p, u, lanes=lanes, dt=1e-3, intervals=30, rtol=1e30)
        b = _implicit_state(p, u, lanes=lanes, dt=5e-4, intervals=60)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def test_adaptive_floor_names_the_arm_the_time_and_the_reason():
    """A step rejected at the floor (here max_level = 3: H >= h/4) stops the arm with SimulationDiverged
    naming the arm, the time, the floor and the reason; rtol <= 0, a non-number, or rtol with the
    explicit integrator are input errors naming rtol."""
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.physics.table import build_model

    p = make_params(20)
    u = np.stack([np.full(21, a) for a in HALVING_U])
    ro = ImplicitRollout(build_model(p), as_tabulated(u, 20), initial_positions(p, 5), targets=np.zeros((1, 2)),
                         dt=8e-3, substeps=1, rtol=1e-5, max_level=3)
    ro.advance(20)
    with pytest.raises(SimulationDiverged, match=r"arm 3: the adaptive implicit step from t = 0 would fall below the "
                                                 r"floor h = 0\.002 \(dt/substeps / 2\^2\): its (error estimate is "
                                                 r"[0-9.e+]+ times the tolerance|Newton solve did not converge)"):
        ro.check()
    for bad in (0.0, -1e-3, "1e-4", float("nan"), True):
        with pytest.raises(InputError, match="rtol"):
            simulate(p, 0.2, T=1e-3, dt=1e-3, integrator="implicit", rtol=bad)
    with pytest.raises(InputError, match="rtol.*implicit"):
        simulate(p, 0.2, T=1e-3, dt=1e-3, rtol=1e-4)
