"""Invariants and references of the batched RATTLE integrator (issue 2, "What it must show").

Tolerances are named at the top with their reason.
"""

import numpy as np
import pytest

from warp_softarm.model.equilibrium import equilibrium_shape
from warp_softarm.errors import SimulationDiverged
from warp_softarm.dynamics.integrator import TabulatedControl, simulate
from warp_softarm.model.params import make_params
from warp_softarm.dynamics.trajectory import Trajectory

LINK_TOL_F64 = 1e-12      # relative link-length error, float64 round-off over a whole run
LINK_TOL_F32 = 1e-5       # float32: positions of size 1 carry ~6e-8 absolute error on links of 0.02
ENERGY_ORDER = 2.0        # velocity Verlet / RATTLE
ORDER_TOL = 0.15          # on the fitted log-log slope
SETTLE_TOL = 1e-6         # distance to the discrete equilibrium (docs/conventions.md section 1)
EB_BETA1 = 1.8751040687   # first root of 1 + cos b cosh b = 0 (cantilever)


def test_link_lengths_stay_at_roundoff_float64(paper_params):
    tr = simulate(paper_params, 0.6 * np.cos(2 * paper_params.s), T=0.5, dt=1e-3)
    assert tr.link_error.max() < LINK_TOL_F64, tr.link_error.max()
    assert tr.max_constraint_error < 2 * LINK_TOL_F64


def test_link_lengths_stay_at_roundoff_float32(paper_params):
    tr = simulate(paper_params, 0.6 * np.cos(2 * paper_params.s), T=0.5, dt=1e-3, precision="float32")
    assert tr.link_error.max() < LINK_TOL_F32, tr.link_error.max()


def test_energy_conserved_to_second_order():
    """nu = beta = gamma = 0, fixed control: max_t |E(t) - E(0)| shrinks as h^2."""
    p = make_params(16, nu="0", beta="0", gamma="0")
    hs, errs = [], []
    for substeps in (8, 16, 32):
        tr = simulate(p, 0.3, T=0.5, dt=1e-2, substeps=substeps)
        e = tr.total_energy[:, 0]
        hs.append(tr.internal_dt)
        errs.append(np.max(np.abs(e - e[0])))
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - ENERGY_ORDER) < ORDER_TOL, f"observed energy-error order {slope:.3f}, errors {errs}"


def test_friction_never_increases_energy(paper_params):
    tr = simulate(paper_params, 0.3, T=0.3, dt=1e-3)
    e = tr.total_energy[:, 0]
    assert np.all(np.diff(e) <= 1e-9 * e[0]), np.max(np.diff(e))


def test_settles_on_discrete_equilibrium():
    """Constant control with friction -> sin(theta_k) = mu_k sin(alpha_k u_k)/(mu_k + eps_k)."""
    p = make_params(20, deactivate=[[0.35, 0.65]])
    u = 0.7 * np.cos(3 * p.s)
    tr = simulate(p, u, T=20.0, dt=1e-2, record_every=100)
    err = np.max(np.abs(tr.q[-1, 0] - equilibrium_shape(p, u)))
    assert err < SETTLE_TOL, err


def _cantilever_curvature(s):
    b = EB_BETA1
    sig = (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))
    return b**2 * (np.cosh(b * s) + np.cos(b * s) - sig * (np.sinh(b * s) + np.sin(b * s)))


def _first_frequency(nodes, eps=0.1, discretization="consistent"):
    p = make_params(nodes, eps=str(eps), mu="0", rho="1", nu="0", beta="0", gamma="0", discretization=discretization)
    kappa = 1e-3 * _cantilever_curvature(p.s)
    tr = simulate(p, 0.0, T=12.0, dt=1e-2, initial_kappa=kappa)
    x, t = tr.tip[:, 0, 0], tr.t
    i = np.flatnonzero((x[:-1] > 0) & (x[1:] <= 0))
    crossings = t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])
    return 2 * np.pi / np.mean(np.diff(crossings))


@pytest.mark.parametrize("discretization, order_range, bound50", [("paper", (0.8, 1.2), 0.025),
                                                                   ("consistent", (1.8, 2.3), 1e-3)])
def test_euler_bernoulli_first_frequency(discretization, order_range, bound50):
    """Small free oscillations of a uniform cantilever (mu = 0): omega_1 = 1.8751^2 sqrt(EI/(rho L^4)).

    The paper's model converges to it at first order in l (the clamp ghost makes theta_0 count a
    full cell): measured relative errors -3.9% (N = 25), -2.0% (N = 50); the consistent one at
    second order: -0.13%, -0.033% (the release shape's higher modes included).
    """
    exact = EB_BETA1**2 * np.sqrt(0.1)
    e25 = _first_frequency(25, discretization=discretization) / exact - 1
    e50 = _first_frequency(50, discretization=discretization) / exact - 1
    assert abs(e50) < bound50, e50
    order = np.log2(abs(e25) / abs(e50))
    assert order_range[0] < order < order_range[1], f"observed order {order:.2f} ({e25:.4f}, {e50:.4f})"


def test_batch_independence():
    """An arm's trajectory does not depend on which other arms share its launch."""
    ps = [make_params(12), make_params(12, deactivate=[[0.3, 0.6]]), make_params(12, beta="0.5")]
    s = ps[0].s
    u = np.stack([0.3 * np.ones_like(s), -0.5 * s, np.sin(4 * s)])
    both = simulate(ps, u, T=0.2, dt=1e-3, substeps=4)
    for i in range(3):
        alone = simulate(ps[i], u[i], T=0.2, dt=1e-3, substeps=4)
        np.testing.assert_array_equal(both.q[:, i], alone.q[:, 0])
        np.testing.assert_array_equal(both.sigma[:, i], alone.sigma[:, 0])
    # shared params (P = 1) with per-arm controls: same path
    shared = simulate(ps[0], u, T=0.2, dt=1e-3, substeps=4)
    np.testing.assert_array_equal(shared.q[:, 0], both.q[:, 0])


def test_tabulated_control_and_clipping():
    p = make_params(12)
    const = simulate(p, 0.4, T=0.1, dt=1e-3)
    tab = simulate(p, TabulatedControl([0.0, 0.05, 0.1], np.full((3, 13), 0.4)), T=0.1, dt=1e-3)
    np.testing.assert_allclose(tab.q, const.q, rtol=0, atol=1e-14)
    over = simulate(p, 3.0, T=0.1, dt=1e-3)
    one = simulate(p, 1.0, T=0.1, dt=1e-3)
    np.testing.assert_array_equal(over.q, one.q)  # clipped to [-1, 1]
    # a ramp differs from its end value
    ramp = simulate(p, TabulatedControl([0.0, 0.1], [np.zeros(13), np.full(13, 0.4)]), T=0.1, dt=1e-3)
    assert np.abs(ramp.tip[-1] - const.tip[-1]).max() > 1e-4


def test_control_has_no_effect_where_mu_is_zero():
    p = make_params(20, deactivate=[[0.35, 0.65]])
    u = np.full(21, 0.4)
    u2 = u.copy()
    u2[~p.controlled] = -0.9
    a = simulate(p, u, T=0.1, dt=1e-3)
    b = simulate(p, u2, T=0.1, dt=1e-3)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_allclose(a.J_u, b.J_u, rtol=1e-14)


def test_divergence_is_detected(paper_params):
    with pytest.raises(SimulationDiverged, match=r"arm 1 diverged at t ="):
        simulate(paper_params, np.stack([np.zeros(51), np.ones(51)]), T=0.1, dt=1e-3, substeps=1)


def test_stable_step_is_reported(paper_params):
    tr = simulate(paper_params, 0.2, T=2e-3, dt=1e-3)
    assert tr.internal_dt <= tr.stable_step["step"]
    assert tr.substeps == int(np.ceil(1e-3 / tr.stable_step["step"]))
    assert "omega_max" in tr.stable_step["reason"]


def test_trajectory_save_load(tmp_path):
    p = make_params(8)
    tr = simulate(p, 0.2, T=0.01, dt=1e-3)
    path = tr.save(tmp_path / "traj.npz")
    back = Trajectory.load(path)
    np.testing.assert_array_equal(back.q, tr.q)
    assert back.substeps == tr.substeps and back.stable_step == tr.stable_step
    ints = back.integrals(tau=1e-4)
    assert set(ints) == {"int_Jq", "int_Ju", "Jv_final", "total_J"}


@pytest.mark.slow
def test_convergence_in_nodes_of_the_paper_setting():
    """Tip trajectory of the paper's dynamic setting (u = 0.25) as N grows, vs N = 200.

    Observed (docs/dynamics.md): first order in l, the order of the clamp ghost (theta_0 counts a
    full cell) that already makes the static equilibrium first order.
    """
    from warp_softarm.model.presets import get_preset, params_from_preset

    T, dt = 0.5, 1e-3
    tips = {}
    for n in (25, 50, 100, 200):
        p = params_from_preset(get_preset("paper-dynamic"), nodes=n)
        tips[n] = simulate(p, 0.25, T=T, dt=dt).tip[:, 0]
    errs = [np.max(np.linalg.norm(tips[n] - tips[200], axis=1)) for n in (25, 50, 100)]
    # against a finite reference the last error is biased low; fit the first two
    order = np.log2(errs[0] / errs[1])
    print(f"tip errors vs N=200: {errs}, observed order {order:.2f}")
    assert order > 0.8, f"observed order {order:.2f}, errors {errs}"


def _rollout_state(params, u, *, lanes, precision="float64", intervals=40, substeps=4):
    """q, qdot, sigma after ``intervals`` output intervals of a plain Rollout (lanes = 0: one arm per thread)."""
    from warp_softarm.dynamics.integrator import Rollout
    from warp_softarm.physics.table import build_model
    from warp_softarm.dynamics.state import as_tabulated, initial_positions

    plist = params if isinstance(params, list) else [params]
    n = plist[0].nodes
    tab = u if isinstance(u, TabulatedControl) else as_tabulated(u, n)
    B = max(len(plist), tab.values.shape[0])
    ro = Rollout(build_model(plist, precision=precision), tab, initial_positions(plist[0], B),
                 targets=np.zeros((1, 2)), dt=1e-3, substeps=substeps, lanes=lanes)
    ro.advance(intervals)
    ro.check()
    q, qd = ro.state.numpy()
    return q, qd, ro.sigma.numpy(), ro.constraint_error.numpy()


def test_grouped_kernel_matches_single_arm_kernel():
    """Several arms per thread (SIMD lanes) integrate the same map as one arm per thread, to round-off.

    7 arms (per-arm parameters, a control tabulated in time) in groups of 4: the last group is
    padded. Folded constants and one reciprocal per Thomas row change round-off only (a few
    1e-12 in q after the 40 steps; the consistent discretization's stiffer base cell).
    """
    rng = np.random.default_rng(3)
    ps = [make_params(16, nu="0.3", beta=str(0.1 * i), gamma="1e-3") for i in range(7)]
    vals = rng.uniform(-0.8, 0.8, (7, 3, 17))
    tab = TabulatedControl([0.0, 0.02, 0.04], vals)
    q1, v1, s1, e1 = _rollout_state(ps, tab, lanes=0)
    q4, v4, s4, e4 = _rollout_state(ps, tab, lanes=4)
    assert np.abs(q4 - q1).max() < 1e-11
    assert np.abs(v4 - v1).max() < 1e-9 * np.abs(v1).max()
    assert np.abs(s4 - s1).max() < 1e-8 * np.abs(s1).max()
    assert np.all(e4 < 2 * LINK_TOL_F64)


def test_grouped_kernel_batch_independence():
    """An arm's trajectory in the grouped kernel does not depend on its lane or its group's other arms."""
    rng = np.random.default_rng(4)
    p = make_params(12, nu="0.3", gamma="1e-3")
    u = rng.uniform(-0.8, 0.8, (11, 13))
    perm = rng.permutation(11)
    for precision in ("float64", "float32"):
        q, v, s, _ = _rollout_state(p, u, lanes=None, precision=precision, intervals=20)
        qp, vp, sp, _ = _rollout_state(p, u[perm], lanes=None, precision=precision, intervals=20)
        np.testing.assert_array_equal(qp, q[perm])
        np.testing.assert_array_equal(vp, v[perm])
        np.testing.assert_array_equal(sp, s[perm])
        qa, va, _, _ = _rollout_state(p, u[5:6], lanes=None, precision=precision, intervals=20)
        np.testing.assert_array_equal(qa[0], q[5])
        np.testing.assert_array_equal(va[0], v[5])
