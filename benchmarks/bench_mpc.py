"""Cost of one MPC re-plan (control/mpc.py) and of the closed loop per scenario.

Setting: the paper's dynamic Test 2 parameters (N = 50 unless --nodes), dt = 1e-3, plans over a
0.5 s horizon (--horizon) on the library's control grid (CONTROL_DT, 50 ms; --control-dt), the arm
at rest in the static optimal shape
of q* (start "hold") after a 0.1 velocity kick on its outer half, so the plan has work to do.
One re-plan = building the DynamicObjective from the measured state + ``iterations`` L-BFGS
iterations of optimize_control (what run_mpc times as replan_seconds). B scenarios are planned in
one batch; "scenario-plans per second" = B / (time of one re-plan).

Times are CPU seconds of this process (time.process_time; Warp's CPU backend runs a launch on one
thread, so this is one core; on a shared machine CPU time is steadier than wall time). All cores
(--processes P): P independent processes plan their own B scenarios at the same time (one per
scenario group, as a study would run them); "all cores" = P * B / the wall time of the slowest
process's re-plan, measured after every process has compiled.

    .venv/bin/python benchmarks/bench_mpc.py [--nodes 50] [--horizon 0.5] [--iterations 10]
                                             [--batches 1 8] [--processes 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def replan(p, static, tgt, B, args, sub):
    """One timed re-plan of B kicked scenarios (after a compile pass): (CPU s, wall s, iterations)."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.mpc import Impulse, Plant, Scenario
    from warp_softarm.control.optimize import optimize_control

    kick = Scenario(impulse=Impulse(0.0, (0.5, 1.0), (0.1, 0.0)))
    plant = Plant(p, [kick] * B, targets=tgt, dt=1e-3, q0=static.q, device=args.device)
    plant.set_control(np.zeros(1), np.broadcast_to(static.u[:, None], (B, 1, p.nodes + 1)))
    plant.advance(2)
    q, v = plant.state()
    for _ in range(2):  # the first pass compiles (or loads) the kernels
        t0, w0 = time.process_time(), time.perf_counter()
        obj = DynamicObjective(p, np.broadcast_to(tgt, (B, 2)), T=args.horizon, dt=1e-3, tau=1e-4,
                               control_dt=args.control_dt, batch=B, substeps=sub, initial_state=(q, v),
                               device=args.device)
        u0 = obj.constant_control(np.broadcast_to(static.u, (B, p.nodes + 1)))
        res = optimize_control(obj, u0, max_iterations=args.iterations)
        seconds, wall = time.process_time() - t0, time.perf_counter() - w0
    return seconds, wall, max(1, int(np.max(res.iterations)))


def _setup(args):
    from warp_softarm.control.adjoint import control_substeps
    from warp_softarm.model.presets import PAPER_TARGET, get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = args.nodes
    p = params_from_preset(pr)
    tgt = np.asarray(PAPER_TARGET)
    static = solve_reach(p, tgt[None], tau=1e-4, abandon=False, device=args.device)
    return p, static, tgt, control_substeps(1e-3, p)


def _worker(args, B, barrier):
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    p, static, tgt, sub = _setup(args)
    replan(p, static, tgt, B, args, sub)  # compile, and let every process get here
    barrier.wait()
    return replan(p, static, tgt, B, args, sub)


def all_cores(args, B):
    """P processes re-planning B scenarios each at once: scenario-plans per wall second."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        barrier = manager.Barrier(args.processes)
        with ProcessPoolExecutor(args.processes, mp_context=ctx) as pool:
            runs = list(pool.map(_worker, [args] * args.processes, [B] * args.processes, [barrier] * args.processes))
    return args.processes * B / max(wall for _, wall, _ in runs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=50)
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--control-dt", type=float, default=None, help="control grid (default: CONTROL_DT)")
    ap.add_argument("--processes", type=int, default=os.cpu_count() or 1,
                    help="independent processes for the all-cores column (default: the CPU count; 1 skips it)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    from warp_softarm.control.adjoint import CONTROL_DT
    from warp_softarm.runtime import quiet_warp

    if args.control_dt is None:
        args.control_dt = CONTROL_DT
    quiet_warp()
    p, static, tgt, sub = _setup(args)
    print(f"N = {args.nodes}, horizon {args.horizon} s, control grid {args.control_dt * 1e3:g} ms, "
          f"{args.iterations} L-BFGS iterations, {sub} substeps per ms, {args.processes} processes for all cores")
    print("| B | re-plan CPU s | per iteration s | scenario-plans / s, one core | scenario-plans / s, all cores |")
    print("|---|---|---|---|---|")
    for B in args.batches:
        seconds, _, it = replan(p, static, tgt, B, args, sub)
        every = f"{all_cores(args, B):.3g}" if args.processes > 1 else ""
        print(f"| {B} | {seconds:.3g} | {seconds / it:.3g} | {B / seconds:.3g} | {every} |", flush=True)


if __name__ == "__main__":
    main()
