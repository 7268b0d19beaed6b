"""Static optimal grasping (warp_softarm.statics.grasp): SDFs, gradients, optimality, paper Tests 5-8."""

import warnings

import numpy as np
import pytest

from warp_softarm.model.equilibrium import equilibrium_shape
from warp_softarm.errors import InputError
from warp_softarm.statics.grasp import (Circle, GraspWeight, Polygon, Rectangle, contact_points, contact_quadrature,
                                   grasp_cost_and_gradient, object_from_spec, solve_grasp)
from warp_softarm.model.params import make_params
from warp_softarm.model.presets import GRASP_R0, get_preset, params_from_preset

FD_STEP = 1e-6
FD_RTOL = 1e-6  # relative to max |g|; the cost is C^1, FD across a kink of phi'' is still O(h)
KKT_TOL = 1e-6
# Penetration allowed by the penalty (measured at N = 50, tau = 1e-4; see docs/statics.md):
# interval weights push nodes in by ~1e-3, unit point masses (weight 1 vs the obstacle's l) ~1e-2.
PENETRATION = {"paper-test5": 3e-3, "paper-test6": 3e-3, "paper-test7": 1.5e-2, "paper-test8": 1.5e-2}


def grasp_cost_numpy(params, obj, weight, u, tau):
    """NumPy reference of G(u): the shape from model/equilibrium.py, the contact points of
    grasping.contact_quadrature (joints for "paper", points along the links for "consistent")."""
    q = equilibrium_shape(params, u)
    w = params.control_weights.copy()
    w[-1] = 0
    quad = contact_quadrature(params, weight)
    phi = obj.signed_distance(contact_points(q, quad))
    wn = np.where(phi < 0, quad["w_in"], quad["w_out"])
    return 0.5 * np.sum(w * u**2) + 0.5 / tau * np.sum(wn * phi**2)


def test_signed_distances():
    c = Circle((0.0, 0.0), 1.0)
    np.testing.assert_allclose(c.signed_distance([[2.0, 0.0], [0.0, 0.5]]), [1.0, -0.5])
    sq = Rectangle((0.0, 0.0), 1.0)
    np.testing.assert_allclose(sq.signed_distance([[2.0, 0.0], [0.0, 0.5], [2.0, 2.0]]), [1.0, -0.5, np.sqrt(2)])
    # a concave L: the reflex corner at (1, 1)
    ell = Polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)])
    np.testing.assert_allclose(ell.signed_distance([[1.5, 1.5], [0.5, 0.5], [1.2, 1.1]]),
                               [0.5, -0.5, 0.1])
    cw = Polygon([(0, 0), (0, 2), (2, 2), (2, 0)])  # clockwise input is reoriented
    assert cw.signed_distance([1.0, 1.0]) == pytest.approx(-1.0)
    with pytest.raises(InputError, match="object.vertices"):
        Polygon([(0, 0), (1, 1), (1, 0), (0, 1)])  # bow tie
    with pytest.raises(InputError, match="object.type"):
        object_from_spec({"type": "hexagon"})


def test_kernel_sdf_matches_numpy(rng):
    """min_k phi(q_k) of the kernel equals the NumPy SDF (circle, square, concave polygon)."""
    p = make_params(30)
    objs = [Circle((0.3, -0.4), 0.1), Rectangle((0.3, -0.4), 0.1),
            Polygon([(0.1, -0.6), (0.5, -0.6), (0.5, -0.2), (0.3, -0.4), (0.1, -0.2)])]
    u = rng.uniform(-1, 1, (3, 31))
    _, _, dmin = grasp_cost_and_gradient(p, objs, GraspWeight(((0.5, 1.0),)), u, 1e-3)
    for i, o in enumerate(objs):
        assert dmin[i] == pytest.approx(o.signed_distance(equilibrium_shape(p, u[i])).min(), abs=1e-13)


@pytest.mark.parametrize("discretization", ["paper", "consistent"])
@pytest.mark.parametrize("preset", ["paper-test5", "paper-test6", "paper-test7", "paper-test8"])
def test_gradient_matches_central_differences(preset, discretization, rng):
    pre = get_preset(preset)
    p = params_from_preset(pre, nodes=20, discretization=discretization)
    obj = object_from_spec(pre["object"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gw = GraspWeight.from_spec(pre["grasp_weight"])
        for trial in range(2):
            u = 0.5 + 0.4 * rng.uniform(-1, 1, 21)
            tau = 1e-2
            c, g, _ = grasp_cost_and_gradient(p, obj, gw, u, tau)
            assert c[0] == pytest.approx(grasp_cost_numpy(p, obj, gw, u, tau), rel=1e-12)
            fd = np.array([(grasp_cost_numpy(p, obj, gw, u + e, tau) - grasp_cost_numpy(p, obj, gw, u - e, tau))
                           / (2 * FD_STEP) for e in np.eye(21) * FD_STEP])
            err = np.max(np.abs(fd - g[0])) / np.max(np.abs(g[0]))
            assert err < FD_RTOL, f"{preset}: relative FD error {err:.2e}"


def _solve_preset(preset, **kw):
    pre = get_preset(preset)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # s0 = 0.55 snaps to 0.56 at N = 50 (docs/conventions.md 3)
        return solve_grasp(params_from_preset(pre), pre["object"], pre["grasp_weight"], tau=pre["tau"], **kw)


@pytest.fixture(scope="module")
def paper_grasps():
    return {t: _solve_preset(t) for t in ("paper-test5", "paper-test6", "paper-test7", "paper-test8")}


@pytest.mark.parametrize("preset", ["paper-test5", "paper-test6", "paper-test7", "paper-test8"])
def test_kkt_best_start_and_penetration(paper_grasps, preset):
    sol = paper_grasps[preset]
    assert sol.converged[0] and sol.kkt_residual[0] <= KKT_TOL
    assert sol.cost[0] <= sol.start_costs[0].min() + 1e-15
    assert sol.min_signed_distance[0] > -PENETRATION[preset], f"penetration {sol.min_signed_distance[0]:.2e}"


def test_test5_curvature_plateau_near_inverse_radius(paper_grasps):
    """Paper: 'a plateau in the graph of kappa right around the value 10' on the contact part."""
    sol = paper_grasps["paper-test5"]
    contact = (np.abs(sol.signed_distance[0]) < 5e-3) & (sol.s >= 0.55)
    k = sol.kappa[0][contact & (sol.kappa[0] > 0)]
    assert contact.sum() >= 5
    plateau = k[np.abs(k - 1 / GRASP_R0) < 0.15 / GRASP_R0]
    assert plateau.size >= 4, f"kappa on contact: {np.round(sol.kappa[0][contact], 2)}"


def test_test6_max_curvature_above_ten(paper_grasps):
    """Paper: 'the maximum of kappa is now slightly larger than 10' (measured: 12.6 at N = 50)."""
    sol = paper_grasps["paper-test6"]
    assert 10.0 < np.max(sol.kappa[0]) < 15.0
    assert sol.control_cost[0] < paper_grasps["paper-test5"].control_cost[0]  # 'better optimized'


def count_spikes(kappa, height):
    """Local maxima of |kappa| above ``height`` separated by a drop below height/2."""
    a = np.abs(kappa)
    spikes, armed = 0, True
    for v in a:
        if armed and v > height:
            spikes, armed = spikes + 1, False
        elif not armed and v < 0.5 * height:
            armed = True
    return spikes


def test_test7_curvature_spikes_measured(paper_grasps):
    """Paper: 'three spikes in the graph of kappa, corresponding to the contact points at three corners'.

    DISAGREES: our best optimum (the same from 8, 32 and 64 starts) wraps two corners, so kappa
    has TWO spikes (16.0 at s = 0.62 and 23.4 at s = 0.80, N = 50); the tip part is nearly
    uncontrollable (omega_bar -> 0 as mu(1) = 0) and stays straight past the third corner. This
    test records the measurement (docs/statics.md), it does not assert the paper's claim."""
    sol = paper_grasps["paper-test7"]
    n_spikes = count_spikes(sol.kappa[0][sol.s >= 0.5], 12.0)
    assert n_spikes == SPIKES_MEASURED, f"{n_spikes} spikes: {np.round(sol.kappa[0], 1)}"


SPIKES_MEASURED = 2  # the paper claims 3; see the docstring above


def test_bad_grasp_inputs():
    with pytest.raises(InputError, match="grasp_weight"):
        GraspWeight(((0.7, 0.2),))
    with pytest.raises(InputError, match="object.radius"):
        Circle((0, 0), -1)
    p = make_params(10)
    obj, gw = Circle((0.3, -0.4), 0.1), GraspWeight(((0.5, 1.0),))
    with pytest.raises(InputError, match="extra_starts"):
        solve_grasp(p, obj, gw, extra_starts=np.zeros((2, 7)))
    with pytest.raises(InputError, match="mesh_continuation"):
        solve_grasp(p, obj, gw, mesh_continuation="yes")
    with pytest.raises(InputError, match="n_starts"):
        solve_grasp(p, obj, gw, n_starts=0)
    alone = solve_grasp(p, obj, gw, n_starts=0, extra_starts=np.zeros(11), max_iterations=3)
    assert alone.n_starts == 1 and alone.start_costs.shape == (1, 1)


# ----------------------------------------------------------------------------------------------
# mesh continuation (issue 11): large N from the defaults lands in the coarse-to-fine basin

MESH_RTOL = 1e-6  # same basin: both runs converge (KKT <= 1e-6) to the same local minimum (a KKT
# residual r moves the cost by O(r^2)); the Test 8 basins at N = 400 differ by >= 1% (0.0708 /
# 0.0918 / 0.0935 "paper", 0.0708 / 0.0930 / 0.0943 "consistent", docs/statics.md)


def test_mesh_levels_and_params_at():
    from warp_softarm.statics.grasp import MESH_COARSEST, mesh_levels, params_at

    assert mesh_levels(400) == (50, 100, 200, 400)
    assert mesh_levels(99) == (99,) and mesh_levels(100) == (50, 100) and mesh_levels(301) == (75, 150, 301)
    assert mesh_levels(2 * MESH_COARSEST - 1) == (2 * MESH_COARSEST - 1,)
    pre = get_preset("paper-test3")  # a deactivation set: mu = 0 on I at the coarse joints too
    for disc in ("paper", "consistent"):
        fine = params_from_preset(pre, nodes=200, discretization=disc)
        coarse, direct = params_at(fine, 50), params_from_preset(pre, nodes=50, discretization=disc)
        assert coarse.discretization == disc and coarse.deactivation == direct.deactivation
        for name in ("mu", "eps", "omega", "alpha", "control_weights", "control_gain"):
            np.testing.assert_allclose(getattr(coarse, name), getattr(direct, name), rtol=1e-13, atol=1e-15,
                                       err_msg=f"{disc} {name}")


def test_mesh_continuation_adds_the_coarse_optimum_as_a_start():
    """N = 100 (levels 50, 100): the default solve runs the 8 default starts plus the interpolated
    optimum of N = 50 (from 64 starts, MESH_COARSE_STARTS); those 8 are the mesh_continuation=False
    run, thread for thread."""
    pre = get_preset("paper-test8")
    p = params_from_preset(pre, nodes=100, discretization="paper")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        on = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"])
        off = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"], mesh_continuation=False)
        coarse = solve_grasp(params_from_preset(pre, nodes=50, discretization="paper"), pre["object"],
                             pre["grasp_weight"], tau=pre["tau"], n_starts=64)
        extra = solve_grasp(p, pre["object"], pre["grasp_weight"], tau=pre["tau"], mesh_continuation=False,
                            extra_starts=np.interp(p.s, coarse.s, coarse.u[0]))
    assert on.mesh_levels == (50, 100) and off.mesh_levels == (100,) and coarse.mesh_levels == (50,)
    assert on.n_starts == 9 and off.n_starts == 8 and on.summary()["mesh_levels"] == [50, 100]
    np.testing.assert_array_equal(on.start_costs[:, :8], off.start_costs)
    np.testing.assert_array_equal(on.start_costs, extra.start_costs)
    assert on.cost[0] <= off.cost[0] and on.converged[0]


@pytest.mark.slow
@pytest.mark.parametrize("discretization", ["paper", "consistent"])
def test_test8_large_n_defaults_reach_the_continuation_basin(discretization):
    """Paper Test 8 at N = 400 from the library defaults (what `softarm grasp --preset paper-test8
    --nodes 400` runs) reaches the cost of an explicit 50 -> 100 -> 200 -> 400 continuation (N = 50
    from 64 starts, each finer level from the 8 default starts plus the coarser optimum
    interpolated in s), not the cold basin (the 8 default starts at N = 400: >= 25% higher)."""
    pre = get_preset("paper-test8")
    args = (pre["object"], pre["grasp_weight"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        default = solve_grasp(params_from_preset(pre, nodes=400, discretization=discretization), *args,
                              tau=pre["tau"])
        previous = None
        for n in (50, 100, 200, 400):
            p = params_from_preset(pre, nodes=n, discretization=discretization)
            extra = None if previous is None else np.interp(p.s, np.linspace(0, 1, previous.size), previous)
            explicit = solve_grasp(p, *args, tau=pre["tau"], mesh_continuation=False, extra_starts=extra,
                                   n_starts=64 if previous is None else 8)
            previous = explicit.u[0]
    cold = explicit.start_costs[0, :8].min()  # the 8 default starts at N = 400: the cold solve
    assert default.mesh_levels == (50, 100, 200, 400) and default.converged[0] and explicit.converged[0]
    assert default.cost[0] == pytest.approx(explicit.cost[0], rel=MESH_RTOL)
    assert default.cost[0] < 0.8 * cold
    print(f"\nTest 8 N = 400 {discretization}: default {default.cost[0]:.8f}, explicit continuation "
          f"{explicit.cost[0]:.8f}, cold {cold:.8f}")


def test_grasp_chunks_and_abandoning(monkeypatch):
    """The grasp runs the reach solver's skeleton (statics/kernels/newton): instances in launch groups
    bounded by STATIC_SCRATCH_BYTES (here one instance a group: the same bits as one group), and
    hopeless starts abandoned between continuation stages (abandon=False runs them all: the same
    minima)."""
    import warp_softarm.statics.grasp as grasping
    import warp_softarm.statics.reach as S

    p = make_params(30)
    objs = [Circle((0.3, -0.4), 0.12), Rectangle((0.25, -0.45), 0.1),
            Polygon([(0.1, -0.6), (0.5, -0.6), (0.5, -0.2), (0.3, -0.4), (0.1, -0.2)])]
    gw = GraspWeight(((0.5, 1.0),), (1.0,))
    sol = solve_grasp(p, objs, gw, tau=1e-3)
    monkeypatch.setattr(S, "STATIC_SCRATCH_BYTES", 1)
    small = solve_grasp(p, objs, gw, tau=1e-3)
    for name, value in sol.as_arrays().items():
        np.testing.assert_array_equal(getattr(small, name), value, err_msg=name)
    monkeypatch.undo()
    full = solve_grasp(p, objs, gw, tau=1e-3, abandon=False)
    assert not full.start_abandoned.any()
    assert not np.any(sol.start_abandoned[np.arange(3), sol.best_start])
    assert sol.converged.all() and full.converged.all()
    np.testing.assert_allclose(sol.cost, full.cost, rtol=1e-9)
    assert grasping.GRASP_ABANDON_SAME_POINT == 0.0  # no same-point rule for grasp (docs/statics.md)


def test_contact_quadrature_converges_for_a_smooth_shape():
    """The "consistent" contact integral int phi^2 (chi_inside + mu0 chi_outside) ds (points along
    the links, interval ends and point masses at their exact arclength) on a fixed smooth shape
    (curvature 2 + 6 s) against a fine reference (2e5 cells, trapezoid on the C^1 pieces): at the
    rule's own arclengths on the exact curve it is exact to the reference's accuracy at every N
    (the joint rule is off by 1e-2 while point masses snap), and on the N-link arm that follows
    the curve (links along its midpoint tangents) it converges with N."""
    angle = lambda s: -0.5 * np.pi + 2.0 * s + 3.0 * s**2  # noqa: E731
    obj, gw = Circle((0.25, -0.55), 0.15), GraspWeight(((0.3, 0.7),), (0.55, 0.775, 1.0))
    m = 200_000
    sf = np.linspace(0.0, 1.0, m + 1)
    e = np.column_stack([np.cos(angle(sf)), np.sin(angle(sf))])
    qf = np.vstack([[0.0, 0.0], np.cumsum(0.5 * (e[1:] + e[:-1]) / m, axis=0)])
    pf = obj.signed_distance(qf)
    trap = lambda g, i0, i1: np.sum(0.5 * (g[i0 + 1:i1 + 1] + g[i0:i1])) / m  # noqa: E731
    ref = trap(np.where(pf < 0, pf**2, 0.0), 0, m) + trap(np.where(pf >= 0, pf**2, 0.0), int(0.3 * m), int(0.7 * m))
    ref += sum(max(pf[int(round(sp * m))], 0.0) ** 2 for sp in gw.points)

    def integral(quad, pts):
        ph = obj.signed_distance(pts)
        return np.sum(np.where(ph < 0, quad["w_in"], quad["w_out"]) * ph**2)

    errors = {"consistent": [], "paper": [], "arm": []}
    levels = (25, 50, 100, 200, 400)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the joint rule snaps the point masses
        for n in levels:
            for disc in ("consistent", "paper"):
                quad = contact_quadrature(make_params(n, discretization=disc), gw)
                s = np.where(quad["link"] == 0, 0.0, (quad["link"] - 1 + quad["frac"]) / n)
                pts = np.column_stack([np.interp(s, sf, qf[:, 0]), np.interp(s, sf, qf[:, 1])])
                errors[disc].append(abs(integral(quad, pts) - ref) / ref)
            mid = angle((np.arange(n) + 0.5) / n)
            q = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([np.cos(mid), np.sin(mid)]) / n, axis=0)])
            quad = contact_quadrature(make_params(n, discretization="consistent"), gw)
            errors["arm"].append(abs(integral(quad, contact_points(q, quad)) - ref) / ref)
    assert max(errors["consistent"]) < 1e-9, errors["consistent"]
    assert min(errors["paper"][:3]) > 1e-3  # N = 25, 50, 100: a point mass between joints snaps
    arm = np.array(errors["arm"])
    assert arm[-1] < 2e-5 and arm[-1] < arm[0] / 50 and np.all(arm[2:] < arm[0] / 10), arm


def test_grasp_warm_start_is_one_more_start():
    pre = get_preset("paper-test6")
    p = params_from_preset(pre, nodes=40)
    cold = solve_grasp(p, pre["object"], pre["grasp_weight"], mesh_continuation=False)
    warm = solve_grasp(p, pre["object"], pre["grasp_weight"], mesh_continuation=False, u0=cold.u[0])
    assert warm.n_starts == cold.n_starts + 1
    assert warm.cost[0] <= cold.cost[0] * (1 + 1e-12)
    with pytest.raises(InputError, match="u0"):
        solve_grasp(p, pre["object"], pre["grasp_weight"], u0=np.zeros(7))
