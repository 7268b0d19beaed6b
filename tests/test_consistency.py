"""The dynamics' equilibrium equals the static solver's shape (issue 3, 'dynamics consistency').

A static optimal control, held constant in time, drives the damped dynamics (paper friction
beta, gamma) to the static optimal shape at the same N: the two share the discrete equilibrium
of docs/conventions.md section 1.
"""

import numpy as np
import pytest

from warp_softarm.dynamics.integrator import simulate
from warp_softarm.model.presets import PAPER_TARGET, get_preset, params_from_preset
from warp_softarm.statics.reach import solve_reach

#: The issue's bar for the settled tip against the static tip (arm length 1).
TIP_TOLERANCE = 1e-5
#: Settling time: the slowest damped mode decays like exp(-t) at the paper's beta/rho ~ 2.
SETTLE_T = 15.0


def test_test2_static_optimum_is_the_dynamics_equilibrium():
    params = params_from_preset(get_preset("paper-test2"))
    sol = solve_reach(params, np.array([PAPER_TARGET]), tau=1e-4)
    assert sol.converged[0]
    traj = simulate(params, sol.u, T=SETTLE_T, dt=0.05, record_every=50)
    tip_gap = np.linalg.norm(traj.tip[-1, 0] - sol.tip[0])
    shape_gap = np.abs(traj.q[-1, 0] - sol.q[0]).max()
    assert tip_gap < TIP_TOLERANCE, f"tip {traj.tip[-1, 0]} vs static {sol.tip[0]}: gap {tip_gap:.3e}"
    assert shape_gap < 10 * TIP_TOLERANCE, shape_gap
    # and the arm did move: it started hanging straight, far from the static shape
    assert np.linalg.norm(traj.tip[0, 0] - sol.tip[0]) > 0.3


@pytest.mark.parametrize("preset", ["paper-test1", "paper-test3"])
def test_batch_of_static_optima_settles_on_their_shapes(preset):
    params = params_from_preset(get_preset(preset))
    targets = np.array([[0.3563, -0.4423], [-0.25, -0.6], [0.5, -0.3]])
    sol = solve_reach(params, targets, tau=1e-4)
    traj = simulate(params, sol.u, T=SETTLE_T, dt=0.05, record_every=50, targets=targets)
    gaps = np.linalg.norm(traj.tip[-1] - sol.tip, axis=-1)
    assert np.all(gaps < TIP_TOLERANCE), gaps
