"""Self-convergence of the static optimal cost in N (issue 3), paper Tests 1-3 and 5-8.

Slow (`pytest -m slow`). The discrete equilibrium is first order in l = 1/N (the clamp ghost
joint, docs/model.md), so successive differences of the optimal cost should halve when N doubles.
The observed order p = log2(|J_N - J_2N| / |J_2N - J_4N|) is fitted on the three finest levels and
printed with every other rate; the measured table is in docs/statics.md.

Reach: N = 50 ... 800. Grasp: N = 40, 80, 160, 320, where s0 = 0.55 and (s0+1)/2 are joints (at
N = 50, 100 they snap to a neighbour, a jump that masks the rate), and N = 640 for Tests 6 and 8,
the two that are in their first-order regime (the dense O(N^3) Cholesky makes a 640 level 25-100 s;
Tests 5 and 7 up to N = 1280: docs/statics.md, `benchmarks/grasp_convergence.py`).
Test 8 does NOT self-converge with the default 8 starts: the best start lands in different basins
at different N (0.0755, 0.0706, 0.0915, 0.0914 at N = 40 ... 320; docs/statics.md). It is run with
mesh-continued starts instead: 64 starts of the default family at N = 40, then at each finer N the
8 default starts plus the previous level's optimum interpolated in s (one basin followed in N).
"""

import warnings

import numpy as np
import pytest

import warp_softarm.grasping as grasping
from warp_softarm.grasping import solve_grasp
from warp_softarm.presets import get_preset, params_from_preset
from warp_softarm.statics import solve_reach

REACH_LEVELS = (50, 100, 200, 400, 800)
GRASP_LEVELS = (40, 80, 160, 320)
FINE_LEVELS = {"paper-test6": (640,), "paper-test8": (640,)}  # levels beyond GRASP_LEVELS
# Finest observed order asserted where the rates are monotone (Tests 5, 6); Test 7's finest
# differences change sign (|d| ~ 2e-5), so only their size is asserted.
GRASP_MIN_ORDER = {"paper-test5": 0.6, "paper-test6": 0.6, "paper-test8": 0.6}
GRASP_FIRST_ORDER = ("paper-test6", "paper-test8")  # with the 640 level: 0.8 < order < 1.3
MESH_CONTINUED = {"paper-test8": 64}  # starts at the coarsest level; finer: 8 + the interpolated optimum


def observed_orders(costs):
    d = np.diff(np.asarray(costs))
    return d, np.log2(np.abs(d[:-1]) / np.abs(d[1:]))


def _report(preset, levels, costs):
    d, p = observed_orders(costs)
    print(f"\n{preset}: N = {list(levels)}")
    print("  costs  " + ", ".join(f"{c:.8f}" for c in costs))
    print("  diffs  " + ", ".join(f"{x:+.3e}" for x in d))
    print("  orders " + ", ".join(f"{x:.2f}" for x in p))
    return d, p


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper-test1", "paper-test2", "paper-test3"])
def test_reach_cost_self_convergence(preset):
    pre = get_preset(preset)
    costs = []
    for n in REACH_LEVELS:
        sol = solve_reach(params_from_preset(pre, nodes=n), pre["target"], tau=pre["tau"], n_starts=8)
        assert sol.converged[0], f"{preset} N = {n}: KKT {sol.kkt_residual[0]:.2e}"
        costs.append(sol.cost[0])
    d, p = _report(preset, REACH_LEVELS, costs)
    # first order on the finest levels, monotone there (same sign of the differences)
    assert np.sign(d[-1]) == np.sign(d[-2])
    assert 0.8 < p[-1] < 1.3, f"{preset}: observed order {p[-1]:.2f}"
    assert abs(d[-1]) < 1e-2 * abs(costs[-1])


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper-test5", "paper-test6", "paper-test7", "paper-test8"])
def test_grasp_cost_self_convergence(preset, monkeypatch):
    pre = get_preset(preset)
    costs = []
    previous = None
    levels = GRASP_LEVELS + FINE_LEVELS.get(preset, ())
    for n in levels:
        n_starts = 8
        if preset in MESH_CONTINUED or n > GRASP_LEVELS[-1]:  # finer levels follow the coarser optimum too
            default = grasping.start_controls
            if previous is None:
                n_starts = MESH_CONTINUED.get(preset, 8)
            else:
                extra = np.interp(np.linspace(0, 1, n + 1), np.linspace(0, 1, previous.size), previous)[None]
                n_starts = 9
                monkeypatch.setattr(grasping, "start_controls",
                                    lambda nodes, count, seed, extra=extra: np.vstack([extra, default(nodes, 8, seed)]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # s0 = 0.55 snaps to a joint at some N
            sol = solve_grasp(params_from_preset(pre, nodes=n), pre["object"], pre["grasp_weight"], tau=pre["tau"],
                              n_starts=n_starts)
        monkeypatch.undo()
        assert sol.converged[0], f"{preset} N = {n}: KKT {sol.kkt_residual[0]:.2e}"
        costs.append(sol.cost[0])
        previous = sol.u[0]
    d, p = _report(preset, levels, costs)
    # converging: the finest difference is small and at least first order (the contact set and the
    # s0 snapping make the coarse rates erratic; see docs/statics.md for the measured table)
    assert abs(d[-1]) < 0.5 * abs(d[0])
    assert abs(d[-1]) < 1e-2 * abs(costs[-1])
    if preset in GRASP_MIN_ORDER:
        assert np.sign(d[-1]) == np.sign(d[-2])
        assert p[-1] > GRASP_MIN_ORDER[preset], f"{preset}: observed order {p[-1]:.2f}"
    if preset in GRASP_FIRST_ORDER:
        assert 0.8 < p[-1] < 1.3, f"{preset}: observed order {p[-1]:.2f}"
