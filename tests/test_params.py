import numpy as np
import pytest

from warp_softarm.model.equilibrium import (
    equilibrium_turning_angles,
    positions_from_turning_angles,
    turning_angles_from_positions,
)
from warp_softarm.errors import InputError
from warp_softarm.model.params import make_params, morphology_profiles, parse_deactivation
from warp_softarm.model.presets import PRESETS, get_preset, params_from_preset


def test_deactivation_zeroes_mu_on_closed_set():
    p = make_params(100, deactivate="0.35:0.65,0.8", discretization="paper")
    inside = (p.s >= 0.35 - 1e-12) & (p.s <= 0.65 + 1e-12)
    assert np.all(p.mu[inside] == 0)
    assert p.mu[80] == 0 and p.mu[79] > 0 and p.mu[81] > 0
    assert np.all(p.mu[~inside & (np.arange(101) != 80) & (np.arange(101) != 100)] > 0)
    assert p.control_weights[inside].sum() == 0


def test_deactivation_cuts_the_dual_cells():
    """"consistent": the ends of I halve the cells of joints 35 and 65; the point 0.8 is a null set."""
    p = make_params(100, deactivate="0.35:0.65,0.8")
    w = p.control_weights
    np.testing.assert_allclose(w[[35, 65]], 0.005, rtol=1e-12)
    assert np.all(w[36:65] == 0) and w[80] == pytest.approx(0.01, rel=1e-12)
    assert w[0] == pytest.approx(0.005, rel=1e-12) and w[100] == 0
    assert np.array_equal(p.controlled, w > 0)


def test_test4_controls_only_at_points():
    p = params_from_preset(get_preset("paper-test4"))
    assert list(np.flatnonzero(p.mu)) == [0, 12, 24, 36]
    assert not p.curvature_bound and np.all(p.nu == 0)


@pytest.mark.parametrize("bad", ["0.7:0.2", "a:b", [[0.2, 1.5]], [["x"]]])
def test_bad_deactivation(bad):
    with pytest.raises(InputError, match="deactivate"):
        parse_deactivation(bad)


def test_bad_nodes_and_profiles():
    with pytest.raises(InputError, match="nodes"):
        make_params(2)
    with pytest.raises(InputError, match="params.eps"):
        make_params(10, eps="-1")
    with pytest.raises(InputError, match="params.rho"):
        make_params(10, rho="1/(s-0.5)")


def test_morphology():
    prof = morphology_profiles("0.1*(1-0.5*s)", density=2.0, max_force=3.0, elastic_constant=4.0, nodes=10)
    s = np.linspace(0, 1, 11)
    d = 0.1 * (1 - 0.5 * s)
    np.testing.assert_allclose(prof["rho"], np.pi * 2.0 * d**2)
    np.testing.assert_allclose(prof["omega"], 3.0 / (4.0 * d))


def _continuous_tip(u_fn):
    """Tip of phi' = omega_bar u, phi(0) = -pi/2 (docs/conventions.md 1), by a fine trapezoid rule."""
    pf = make_params(40000)
    kap = pf.omega_bar * u_fn(pf.s)
    phi = -np.pi / 2 + np.concatenate([[0], np.cumsum(0.5 * (kap[1:] + kap[:-1]) * np.diff(pf.s))])
    e = np.stack([np.cos(phi), np.sin(phi)], -1)
    return np.sum(0.5 * (e[1:] + e[:-1]) * np.diff(pf.s)[:, None], axis=0)


@pytest.mark.parametrize("discretization, orders", [("paper", (0.9, 1.2)), ("consistent", (1.9, 2.2))])
def test_equilibrium_tends_to_continuous_ode(discretization, orders):
    """The discrete equilibrium converges to kappa = omega_bar u, at order 1 ("paper") or 2 in l.

    The paper's order is set by the clamp: the ghost joint q_{-1} = q_0 + l(0,1) makes theta_0
    turn the first link by a full cell's worth of curvature where the continuum turns half a
    cell, a uniform angle offset kappa(0) l / 2; the dual cells fix it (docs/model.md).
    """
    u_fn = lambda s: 0.5 * np.cos(3 * s)  # noqa: E731
    tip = _continuous_tip(u_fn)
    ns = np.array([20, 40, 80, 160, 320])
    errs = []
    for n in ns:
        p = make_params(int(n), discretization=discretization)
        theta = equilibrium_turning_angles(p, u_fn(p.s))
        q = positions_from_turning_angles(theta, p.link_length)
        np.testing.assert_allclose(turning_angles_from_positions(q, p.link_length), theta, atol=1e-12)
        errs.append(np.linalg.norm(q[-1] - tip))
    order = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert orders[0] < order < orders[1], f"observed order {order:.3f}, errors {errs}"


def test_presets_complete():
    for k in range(1, 9):
        assert f"paper-test{k}" in PRESETS
    with pytest.raises(InputError, match="preset"):
        get_preset("paper-test9")
