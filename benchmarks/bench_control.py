"""Cost of one gradient of the dynamic functional J relative to the fastest forward of the same batch.

Setting: the paper's dynamic Test 2 (N = 50, dt = 1e-3, internal step from the stability estimate,
T = 2 unless --T shortens it), controls on the library's grid (CONTROL_DT), u = the constant 0.5
(any control costs the same), one CPU core (Warp's CPU backend runs a launch on one thread).
--grasp times the dynamic grasp functional instead (issue 13): paper Test 5's circle in the
dynamics (its inside term, tau_c = tau) and the grasp term integrated in time in place of the tip
term, the forward being ``simulate`` with the same obstacle.

- "forward" is what users run: ``integrator.simulate`` (the ``softarm simulate`` path: the
  vector-lane rollout of dynamics/kernels/rollout_groups.py, 8 float32 / 4 float64 arms per
  thread, with the per-frame observables), at the objective's internal step. Every ratio is
  against it.
- "line-search" is DynamicObjective.forward of the adjoint being timed (lanes/fused: its own
  one-launch replay of the step it differentiates).
- "gradient" is DynamicObjective.gradient (J's parts + dJ/du) at a control no forward has seen
  (cold: checkpoint replay + segments); "after line search" is the gradient at the control the
  line-search forward just evaluated (what the optimizers pay after an accepted trial: the
  lanes/fused objectives reuse that replay's checkpoints).
- memory: DynamicObjective.memory_bytes()["total"] (segment pool + checkpoints) and the process peak RSS.

Times are the process's CPU seconds (time.process_time): Warp's CPU backend runs a launch on one
thread, and on a machine shared with other jobs CPU time is steadier than wall time.

Optionally (--converge) the paper's dynamic Test 2 optimization end to end.

    .venv/bin/python benchmarks/bench_control.py [--T 2] [--batches 64 1024] [--precisions float64 float32]
                                                 [--adjoints lanes fused tape] [--grasp] [--converge]

Notes for the table: the hand-written JAX model's checkpointed reverse-mode gradient took 30.8 s
at B = 64, N = 50, T = 2, float64 on this machine (issue 15).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=2.0, help="horizon (shorten for a quick run; the table says which)")
    ap.add_argument("--nodes", type=int, default=50)
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 1024])
    ap.add_argument("--precisions", nargs="+", default=["float64", "float32"], choices=["float64", "float32"])
    ap.add_argument("--segment-intervals", type=int, default=None)
    ap.add_argument("--adjoints", nargs="+", default=["lanes"], choices=["lanes", "fused", "tape"])
    ap.add_argument("--grasp", action="store_true", help="the dynamic grasp functional of paper Test 5")
    ap.add_argument("--converge", action="store_true", help="also time the paper's dynamic Test 2 end to end")
    ap.add_argument("--max-iterations", type=int, default=20)
    ap.add_argument("--discretization", default=None, help="consistent or paper (default: the library's)")
    args = ap.parse_args(argv)

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.model.presets import get_preset, params_from_preset

    pre = get_preset("paper-dynamic-test2")
    pre["nodes"] = args.nodes
    p = params_from_preset(pre, discretization=args.discretization)
    grasp, obstacle = {}, {}
    if args.grasp:
        from warp_softarm.statics.grasp import GraspWeight, object_from_spec

        gpre = get_preset("paper-test5")
        circle = object_from_spec(gpre["object"])
        obstacle = dict(obstacle=circle, obstacle_tau=gpre["tau"])
        grasp = dict(obstacle, grasp_object=circle, grasp_weight=GraspWeight.from_spec(gpre["grasp_weight"]))
    problem = "dynamic grasp of Test 5's circle" if args.grasp else "dynamic Test 2"
    print(f"{problem}, N = {args.nodes}, T = {args.T}, dt = 1e-3, discretization {args.discretization or 'default'}")
    print("forward = integrator.simulate (vector-lane rollout + per-frame observables); line-search = "
          "DynamicObjective.forward; ratio = gradient / forward")
    print(f"{'batch':>5} {'precision':>9} {'adjoint':>7} {'lanes':>5} {'substeps':>8} {'segments':>8} "
          f"{'forward s':>10} {'line-search s':>13} {'gradient s':>11} {'ratio':>6} {'after LS s':>10} "
          f"{'ratio':>6} {'bwd MB':>8} {'peak RSS MB':>11}")
    for precision in args.precisions:
        for B in args.batches:
            plist = [p] * B
            for adjoint in args.adjoints:
                kw = dict(T=args.T, dt=1e-3, tau=pre["tau"], batch=B, segment_intervals=args.segment_intervals,
                          precision=precision, **grasp)
                obj = DynamicObjective(plist, pre["target"], adjoint=adjoint, **kw)
                u = 0.5 * obj.constant_control(np.ones((B, args.nodes + 1)))
                # compile outside the timings (the same kernels: precision and lanes)
                small = DynamicObjective(plist, pre["target"], T=1e-3, dt=1e-3, substeps=1, adjoint=adjoint,
                                         batch=B, precision=precision, **grasp)
                us = small.constant_control(np.zeros(args.nodes + 1))
                small.gradient(us)
                small.forward(us)
                simulate(plist, small.tabulated(us), T=1e-3, dt=1e-3, targets=pre["target"], precision=precision,
                         substeps=1, **obstacle)
                obj.memory_bytes()  # allocates the pools outside the timings
                t0 = time.process_time()
                simulate(plist, obj.tabulated(u), T=args.T, dt=1e-3, targets=pre["target"], precision=precision,
                         substeps=obj.substeps, **obstacle)
                t_fwd = time.process_time() - t0
                t0 = time.process_time()
                obj.gradient(u)
                t_grad = time.process_time() - t0
                u = 0.5001 * obj.constant_control(np.ones((B, args.nodes + 1)))  # a control not seen yet
                t0 = time.process_time()
                obj.forward(u)
                t_ls = time.process_time() - t0
                t0 = time.process_time()
                obj.gradient(u)
                t_warm = time.process_time() - t0
                mem = obj.memory_bytes()["total"] / 2**20
                rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
                n_seg = -(-obj.n_intervals // obj.segment_intervals)
                lanes = "-" if obj.lanes is None else str(obj.lanes or 1)
                print(f"{B:>5} {precision:>9} {adjoint:>7} {lanes:>5} {obj.substeps:>8} {n_seg:>8} {t_fwd:>10.3f} "
                      f"{t_ls:>13.3f} {t_grad:>11.3f} {t_grad / t_fwd:>6.2f} {t_warm:>10.3f} {t_warm / t_fwd:>6.2f} "
                      f"{mem:>8.1f} {rss:>11.0f}", flush=True)
    if args.converge:
        from warp_softarm.control.optimize import compare_static_dynamic

        t0 = time.process_time()
        cmp = compare_static_dynamic(params_from_preset(get_preset("paper-dynamic-test2"),
                                                        discretization=args.discretization), pre["target"],
                                     T=2.0, dt=1e-3, tau=pre["tau"], max_iterations=args.max_iterations)
        r = cmp.result
        print(f"paper dynamic Test 2 (N = 50, T = 2): {time.process_time() - t0:.1f} s end to end, "
              f"{r.wall_seconds:.1f} s optimizing, {r.gradients} gradients, {r.forwards} line-search rollouts, "
              f"stop: {r.reason[0]}, J {r.initial.total_J[0]:.6g} -> {r.parts.total_J[0]:.6g}")


if __name__ == "__main__":
    main()
