"""Probe: continuation in the horizon for paper dynamic Test 2.

ilqr_probe.md measured that the 2 s map from u^s is too sensitive for any local second-order
model. This probe tests the premise of the first design proposed there. Shorter horizons are less
sensitive, so solving [0, T1] first and extending the solved control, with its last sample held
over the new time, as the warm start T1 -> T2 -> ... -> T should reach a lower J at T than
L-BFGS from u^s does for the same number of iterations and seconds. It also checks whether the
continuation's end point is stationary where the direct run is not.

Each stage is optimize_control (L-BFGS, single shooting) on its own horizon. The reported J and
stationarity are of the final horizon's single-shooting rollout and adjoint. The stationarity is
relative to u^s, the same measure as the direct run's.

    python benchmarks/horizon_continuation.py 20 0.5,1,1.5,2 50     # NODES HORIZONS ITERATIONS-PER-STAGE
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from warp_softarm.runtime import quiet_warp

quiet_warp()

from warp_softarm.control.adjoint import DynamicObjective  # noqa: E402
from warp_softarm.control.optimize import optimize_control  # noqa: E402
from warp_softarm.model.presets import get_preset, params_from_preset  # noqa: E402


def extend(u, size):
    """u (B, M, N+1) on a shorter control grid, its last sample held to ``size`` samples."""
    out = np.repeat(u[:, -1:], size, axis=1)
    out[:, :u.shape[1]] = u
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("nodes", type=int)
    ap.add_argument("horizons", type=lambda s: [float(x) for x in s.split(",")])
    ap.add_argument("iterations", type=int, help="L-BFGS iterations per stage")
    ap.add_argument("--direct", type=int, nargs="*", default=None,
                    help="L-BFGS iteration budgets of the direct run from u^s (default: the stages' total)")
    args = ap.parse_args()
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = args.nodes
    p = params_from_preset(pr)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"], abandon=False)

    def objective(T):
        return DynamicObjective(p, pr["target"], T=T, dt=1e-3, tau=pr["tau"])

    T_end = args.horizons[-1]
    final = objective(T_end)
    u_s = final.constant_control(static.u)
    start = optimize_control(final, u_s, max_iterations=0)
    final.gradient(u_s)  # compile before timing
    print(f"N = {args.nodes}, T = {T_end}: J(u^s) = {start.parts.total_J[0]:.6g}\n")
    print("| run | stage T | iterations | J on the stage | J at T (single shooting) | stationarity at T | cumulative s |")
    print("|---|---|---|---|---|---|---|")
    u = None
    t0 = time.perf_counter()
    total_its = 0
    for T in args.horizons:
        obj = objective(T)
        u0 = obj.constant_control(static.u) if u is None else extend(u, obj.control_times.size)
        r = optimize_control(obj, u0, method="lbfgs", max_iterations=args.iterations)
        u = r.u
        total_its += int(r.iterations[0])
        sec = time.perf_counter() - t0
        at_T = optimize_control(final, extend(u, final.control_times.size), max_iterations=0)
        stat = float(at_T.projected_gradient[0] / start.projected_gradient[0])
        print(f"| continuation | {T:g} | {int(r.iterations[0])} ({r.reason[0]}) | {r.parts.total_J[0]:.6g} "
              f"| {at_T.parts.total_J[0]:.6g} | {stat:.3g} | {sec:.1f} |", flush=True)
    for its in (args.direct if args.direct is not None else [total_its]):
        t = time.perf_counter()
        r = optimize_control(final, u_s, method="lbfgs", max_iterations=its)
        print(f"| direct from u^s | {T_end:g} | {int(r.iterations[0])} ({r.reason[0]}) | {r.parts.total_J[0]:.6g} "
              f"| {r.parts.total_J[0]:.6g} | {r.stationarity[0]:.3g} | {time.perf_counter() - t:.1f} |", flush=True)


if __name__ == "__main__":
    main()
