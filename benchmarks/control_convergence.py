"""How far the dynamic-control optimizers get: iterations, gradients, J and stationarity per method.

    python benchmarks/control_convergence.py                 # the small a_v = 1 problem (seconds)
    python benchmarks/control_convergence.py --test2 30      # also the paper's dynamic Test 2, 30 iterations

The small problem is tests/test_control.py's (N = 6, T = 0.1, 5 control samples, the paper's
functional with tau = 1), from u = 0. Test 2 starts from the static optimum u^s, as
`softarm control` does. Prints a markdown table; timings are wall seconds on this machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def small_problem():
    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.model.params import make_params

    p = make_params(6, deactivate=[[0.4, 0.6]])
    obj = DynamicObjective(p, [0.4, -0.6], T=0.1, dt=2e-3, control_dt=0.02, tau=1.0, weights=Weights(0.5, 0.5, 1.0))
    return obj, np.zeros((1, p.nodes + 1))


def test2_problem(curvature_bound: bool = True):
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    p = params_from_preset(pr, curvature_bound=curvature_bound)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"], abandon=False)
    obj = DynamicObjective(p, pr["target"], T=pr["T"], dt=pr["dt"], tau=pr["tau"])
    return obj, obj.constant_control(static.u)


def run(name, obj, u0, runs):
    from warp_softarm.control.optimize import optimize_control

    obj.gradient(u0)  # compile / load the kernels outside the timings
    rows = []
    for method, iterations in runs:
        t = time.perf_counter()
        r = optimize_control(obj, u0, method=method, max_iterations=iterations, gtol=1e-3)
        wall = time.perf_counter() - t
        best = min(row["stationarity"][0] for row in r.log)
        rows.append(f"| {name} | {method} | {iterations} | {r.iterations[0]} | {r.gradients} | {r.forwards} | "
                    f"{r.initial.total_J[0]:.6g} | {r.parts.total_J[0]:.6g} | {r.stationarity[0]:.2e} | {best:.2e} | "
                    f"{r.reason[0]} | {wall:.1f} |")
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test2", type=int, default=0, metavar="ITERATIONS",
                    help="also run the paper's dynamic Test 2 with this many iterations per method")
    ap.add_argument("--no-curvature-bound", action="store_true", help="Test 2 without |u| <= 1 and nu (smooth J)")
    args = ap.parse_args(argv)
    print("| problem | method | budget | iterations | gradients | line-search rollouts | J(u0) | J | stationarity "
          "| least stationarity | stop | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    obj, u0 = small_problem()
    run("small, a_v = 1", obj, u0, [("newton", 150), ("lbfgs", 300), ("lbfgs", 1000), ("pg", 300)])
    if args.test2:
        obj, u0 = test2_problem(not args.no_curvature_bound)
        name = "Test 2" + (" (nu = 0)" if args.no_curvature_bound else "")
        run(name, obj, u0, [("lbfgs", args.test2), ("newton", args.test2)])


if __name__ == "__main__":
    main()
