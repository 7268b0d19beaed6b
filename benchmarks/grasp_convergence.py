"""Self-convergence of the grasp optimal cost in N (paper Tests 5-8), beyond the slow test's levels.

N = 40, 80, ..., 1280 (s0 = 0.55 and (s0 + 1)/2 are joints at every level). The coarsest level
uses the default starts (64 for Test 8, whose default-start optimum changes basin with N, 8 for
the others); every finer level adds the coarser level's optimum, interpolated in s, to the 8
default starts (one basin followed in N; ``solve_grasp(extra_starts=..., mesh_continuation=False)``);
the finest level (1280, dense O(N^3) Cholesky per iteration) starts from that interpolated
optimum alone. Prints costs, successive differences and
observed orders p = log2(|d_k| / |d_k+1|) (first order is the discrete model's, docs/model.md).

    .venv/bin/python benchmarks/grasp_convergence.py [--presets paper-test6,paper-test8] [--finest 1280]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="paper-test5,paper-test6,paper-test7,paper-test8")
    ap.add_argument("--finest", type=int, default=1280, help="finest N (40 x a power of two)")
    args = ap.parse_args()

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.statics.grasp import solve_grasp
    from warp_softarm.model.presets import get_preset, params_from_preset

    levels = [40]
    while levels[-1] * 2 <= args.finest:
        levels.append(levels[-1] * 2)
    rows = []
    for preset in args.presets.split(","):
        pre = get_preset(preset)
        previous, costs = None, []
        for n in levels:
            p = params_from_preset(pre, nodes=n)
            kw = dict(tau=pre["tau"], mesh_continuation=False)  # the levels here are the continuation
            if previous is None:
                kw["n_starts"] = 64 if preset == "paper-test8" else 8
            else:
                kw["extra_starts"] = np.interp(p.s, np.linspace(0, 1, previous.size), previous)
                if n == levels[-1]:
                    kw["n_starts"] = 0  # the interpolated optimum alone
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sol = solve_grasp(p, pre["object"], pre["grasp_weight"], **kw)
            costs.append(float(sol.cost[0]))
            previous = sol.u[0]
            print(f"{preset} N = {n:5d}: starts {sol.n_starts}, cost {sol.cost[0]:.8f}, KKT {sol.kkt_residual[0]:.1e}, "
                  f"converged {bool(sol.converged[0])}, {time.perf_counter() - t0:.1f} s", flush=True)
        d = np.diff(costs)
        orders = np.log2(np.abs(d[:-1]) / np.abs(d[1:]))
        rows.append((preset, costs, d, orders))
    print(f"\n| test | N = {', '.join(map(str, levels))} | differences | observed orders |")
    print("|---|---|---|---|")
    for preset, costs, d, orders in rows:
        print(f"| {preset} | {', '.join(f'{c:.8f}' for c in costs)} | {', '.join(f'{x:+.2e}' for x in d)} | "
              f"{', '.join(f'{x:.2f}' for x in orders)} |")


if __name__ == "__main__":
    main()
