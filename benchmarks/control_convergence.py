"""How far the dynamic-control optimizers get: iterations, gradients, J and stationarity per method.

    python benchmarks/control_convergence.py                 # the small a_v = 1 problem (seconds)
    python benchmarks/control_convergence.py --test2 30      # also the paper's dynamic Test 2, 30 iterations
    python benchmarks/control_convergence.py --smoothness 100  # how smooth Test 2's J is at its 100-iteration iterate

The small problem is tests/test_control.py's (N = 6, T = 0.1, 5 control samples, the paper's
functional with tau = 1), from u = 0. Test 2 starts from the static optimum u^s, as
`softarm control` does. Prints a markdown table; timings are wall seconds on this machine.

``--smoothness K`` runs K L-BFGS iterations of Test 2 from u^s and, at that iterate, along the line
u + s d with d the projected metric gradient restricted to the t = 0 control sample (sup norm 1,
controls within 0.01 of the bound left out):
- the directional derivative <g(u +- e d), d> for e = 1e-9 ... 1e-5 (a C^1 J with a bounded Hessian
  changes it by O(e));
- how far J on 41 points s in [-2e-5, 2e-5] is from its least-squares parabola (rms, relative to
  the span of J there), at several internal steps and with the curvature penalty off (nu = 0,
  the bound kept): what a quadratic model of J sees at the scale of a line search's steps.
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


def _line(obj, u, g):
    """The t = 0 sample's part of the projected metric gradient, sup-normed (see the docstring)."""
    interior = (np.abs(u) < 0.99) & obj.control_mask[:, None, :]
    d = -g / obj.metric() * interior
    d[:, 1:] = 0.0
    return d / np.max(np.abs(d))


def smoothness(iterations: int):
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.optimize import optimize_control
    from warp_softarm.model.presets import get_preset, params_from_preset

    obj, u0 = test2_problem()
    t = time.perf_counter()
    u = optimize_control(obj, u0, max_iterations=iterations).u
    print(f"Test 2, L-BFGS iterate {iterations} ({time.perf_counter() - t:.0f} s)\n")
    parts, g = obj.gradient(u)
    d = _line(obj, u, g)
    pr = get_preset("paper-dynamic-test2")
    kw = dict(T=pr["T"], dt=pr["dt"], tau=pr["tau"])
    pair = DynamicObjective(obj.params[0], np.repeat(obj.targets, 2, 0), substeps=obj.substeps, **kw)
    print(f"directional derivative <g(u), d> = {np.sum(g * d):.5g} at {obj.substeps} substeps\n")
    print("| e | <g(u + e d), d> | <g(u - e d), d> | difference |")
    print("|---|---|---|---|")
    for e in (1e-9, 1e-8, 1e-7, 1e-6, 1e-5):
        _, G = pair.gradient(np.concatenate([u + e * d, u - e * d]))
        a, b = np.sum(G[0] * d[0]), np.sum(G[1] * d[0])
        print(f"| {e:.0e} | {a:.5g} | {b:.5g} | {a - b:+.2e} |", flush=True)
    s = np.linspace(-2e-5, 2e-5, 41)
    print("\n| model | substeps | slope <g, d> | slope of the parabola | rms off the parabola / span of J |")
    print("|---|---|---|---|---|")
    no_penalty = dict(pr, params=dict(pr["params"], nu="0"))
    for name, params, substeps in [("paper", obj.params[0], n) for n in (12, 16, 24, 32, 48, 64)] + [
            ("nu = 0, bound kept", params_from_preset(no_penalty), obj.substeps)]:
        one = DynamicObjective(params, obj.targets, substeps=substeps, **kw)
        _, g1 = one.gradient(u)
        line = DynamicObjective(params, np.repeat(obj.targets, s.size, 0), substeps=substeps, **kw)
        J = line.forward(np.clip(u + s[:, None, None] * d, -1.0, 1.0 - 1e-12)).total_J
        c = np.polyfit(s, J, 2)
        off = np.std(J - np.polyval(c, s)) / (J.max() - J.min())
        print(f"| {name} | {substeps} | {np.sum(g1 * d):.4g} | {c[1]:.4g} | {off:.1e} |", flush=True)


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
    ap.add_argument("--smoothness", type=int, default=0, metavar="ITERATIONS",
                    help="only measure how smooth Test 2's J is at this L-BFGS iterate (see the docstring)")
    args = ap.parse_args(argv)
    if args.smoothness:
        smoothness(args.smoothness)
        return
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
