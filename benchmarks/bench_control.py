"""Cost of one gradient of the dynamic functional J relative to one forward simulation.

Setting: the paper's dynamic Test 2 (N = 50, T = 2, dt = 1e-3, internal step from the stability
estimate), controls on the 1e-3 grid, u = the constant 0.5 (any control costs the same).
"forward" is the forward simulation: the fused plain rollout of dynamics/kernels/rollout.py plus the
per-frame observables (DynamicObjective.forward of a tape objective); "line-search" is
DynamicObjective.forward of the adjoint being timed (for "fused": its own one-launch replay);
"gradient" is DynamicObjective.gradient (J's parts + dJ/du). Memory: the device bytes the taped backward
holds (segment pool with gradients + checkpoints) and the process peak RSS.
Optionally (--converge) the time of the whole `softarm control --preset paper-dynamic-test2`
pipeline (static solve, optimization, two simulations).

    .venv/bin/python benchmarks/bench_control.py [--T 2] [--batches 1 64] [--segment-intervals K]
                                                 [--adjoints fused tape] [--converge]

"gradient" is timed for each adjoint asked for (default: the fused one, DynamicObjective's
default; "tape" is the wp.Tape replay that the gradient tests check).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--nodes", type=int, default=50)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--segment-intervals", type=int, default=None)
    ap.add_argument("--adjoints", nargs="+", default=["fused"], choices=["fused", "tape"])
    ap.add_argument("--converge", action="store_true", help="also time the paper's dynamic Test 2 end to end")
    ap.add_argument("--max-iterations", type=int, default=20)
    ap.add_argument("--discretization", default=None, help="consistent or paper (default: the library's)")
    args = ap.parse_args(argv)

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset

    pre = get_preset("paper-dynamic-test2")
    pre["nodes"] = args.nodes
    p = params_from_preset(pre, discretization=args.discretization)
    print(f"dynamic Test 2, N = {args.nodes}, T = {args.T}, dt = 1e-3, discretization {args.discretization or 'default'}")
    print("forward = the rollout of dynamics/kernels/rollout.py with per-frame observables (the tape objective's forward);\n"
          "line-search = DynamicObjective.forward of that adjoint; ratio = gradient / forward")
    print(f"{'batch':>5} {'adjoint':>7} {'substeps':>8} {'forward s':>10} {'line-search s':>13} {'gradient s':>11} "
          f"{'ratio':>6} {'bwd MB':>8} {'peak RSS MB':>11}")
    for B in args.batches:
        for adjoint in args.adjoints:
            kw = dict(T=args.T, dt=1e-3, tau=pre["tau"], batch=B, segment_intervals=args.segment_intervals)
            obj = DynamicObjective([p] * B if B > 1 else p, pre["target"], adjoint=adjoint, **kw)
            ref = DynamicObjective([p] * B if B > 1 else p, pre["target"], adjoint="tape", **kw)
            u = 0.5 * obj.constant_control(np.ones((B, args.nodes + 1)))
            small = DynamicObjective(p, pre["target"], T=1e-3, dt=1e-3, substeps=1, adjoint=adjoint)
            us = small.constant_control(np.zeros(args.nodes + 1))
            small.gradient(us)  # compile outside the timings
            small.forward(us)
            t0 = time.perf_counter()
            ref.forward(u)
            t_fwd = time.perf_counter() - t0
            t0 = time.perf_counter()
            obj.forward(u)
            t_ls = time.perf_counter() - t0
            t0 = time.perf_counter()
            obj.gradient(u)
            t_grad = time.perf_counter() - t0
            mem = obj.memory_bytes()["total"] / 2**20
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(f"{B:>5} {adjoint:>7} {obj.substeps:>8} {t_fwd:>10.3f} {t_ls:>13.3f} {t_grad:>11.3f} "
                  f"{t_grad / t_fwd:>6.1f} {mem:>8.1f} {rss:>11.0f}", flush=True)
    if args.converge:
        from warp_softarm.control.optimize import compare_static_dynamic

        t0 = time.perf_counter()
        cmp = compare_static_dynamic(params_from_preset(get_preset("paper-dynamic-test2"),
                                                        discretization=args.discretization), pre["target"],
                                     T=2.0, dt=1e-3, tau=pre["tau"], max_iterations=args.max_iterations)
        r = cmp.result
        print(f"paper dynamic Test 2 (N = 50, T = 2): {time.perf_counter() - t0:.1f} s end to end, "
              f"{r.wall_seconds:.1f} s optimizing, {r.gradients} gradients, {r.forwards} line-search rollouts, "
              f"stop: {r.reason[0]}, J {r.initial.total_J[0]:.6g} -> {r.parts.total_J[0]:.6g}")


if __name__ == "__main__":
    main()
