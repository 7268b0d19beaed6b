"""Probe of the Newton line search's premise (issue 23 item 3): where the fixed implicit step's Newton
solve fails, a solution of the step exists and a globalized Newton (Armijo backtracking on |R|^2,
dynamics/kernels/implicit_step.py at babde84) finds it; prints a table. Measured false, and the
line search reverted: benchmarks/probe_line_search.md.

The robustness suite's 208 cases (bench_implicit_robustness.draw_batch: N = 50, 100, 200, 400 with
64, 64, 48, 32 runs, T = 0.3, dt = 1e-3, seed 23000 + N, float64) on the fixed step (rtol = None,
h = dt) of each scheme: arms that stop (a step that fails at h / 2^MAX_HALVINGS), steps redone as
halves, Newton iterations and factorizations in all. Run it at babde84 (with the line search) and at
its parent b49e8ad (without) for after / before: the counts are deterministic; CPU seconds are the
process's.

    .venv/bin/python benchmarks/probe_line_search.py
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--runs", type=int, nargs="+", default=[64, 64, 48, 32])
    ap.add_argument("--schemes", nargs="+", default=["midpoint", "energy"])
    ap.add_argument("--T", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=23)
    args = ap.parse_args(argv)

    from bench_implicit_robustness import draw_batch

    from warp_softarm.dynamics.implicit import MAX_NEWTON, ImplicitRollout
    from warp_softarm.dynamics.state import initial_positions
    from warp_softarm.model.presets import PAPER_TARGET
    from warp_softarm.physics.table import build_model, choose_substeps, estimate_accurate_step
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    dt = 1e-3
    print(f"fixed implicit step h = dt / substeps, T = {args.T}, dt = {dt}, float64, seed {args.seed}; "
          f"{sum(args.runs)} runs\n")
    print("| scheme | N | runs | arms stopped | steps halved | Newton iterations | factorizations | CPU s |")
    print("|---|---|---|---|---|---|---|---|")
    for scheme in args.schemes:
        for N, runs in zip(args.nodes, args.runs):
            plist, tab, _ = draw_batch(args.seed * 1000 + N, N, runs, args.T)
            model = build_model(plist)
            B = len(plist)
            k = choose_substeps(dt, estimate_accurate_step(plist))
            make = lambda m, c, b: ImplicitRollout(m, c, initial_positions(plist[0], b),  # noqa: E731
                                                   targets=np.array([PAPER_TARGET]), dt=dt, substeps=k,
                                                   max_newton=MAX_NEWTON, scheme=scheme)
            make(build_model(plist[:1]), tab.__class__(tab.times[:2], tab.values[:1, :2]), 1).advance(1)  # compile
            ro = make(model, tab, B)
            c0 = time.process_time()
            for _ in range(int(round(args.T / dt))):
                ro.advance(1)
                if np.all(ro._base.status.numpy() != 0):
                    break
            cpu = time.process_time() - c0
            stopped = int((ro._base.status.numpy() != 0).sum())
            print(f"| {scheme} | {N} | {B} | {stopped} | {int(ro.halved_steps.sum())} | "
                  f"{int(ro.newton_iterations.sum())} | {int(ro.factorizations.sum())} | {cpu:.1f} |", flush=True)


if __name__ == "__main__":
    main()
