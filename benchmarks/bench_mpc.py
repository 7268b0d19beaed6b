"""Cost of one MPC re-plan (control/mpc.py) and of the closed loop per scenario.

Setting: the paper's dynamic Test 2 parameters (N = 50 unless --nodes), dt = 1e-3, plans over a
0.5 s horizon (--horizon) on the 10 ms control grid, the arm at rest in the static optimal shape
of q* (start "hold") after a 0.1 velocity kick on its outer half, so the plan has work to do.
One re-plan = building the DynamicObjective from the measured state + ``iterations`` L-BFGS
iterations of optimize_control (what run_mpc times as replan_seconds). B scenarios are planned in
one batch; "scenario-plans per second" = B / (time of one re-plan).

Times are CPU seconds of this process (time.process_time; Warp's CPU backend runs a launch on one
thread, so this is one core; on a shared machine CPU time is steadier than wall time). All cores:
run independent processes (e.g. one per scenario group); not measured here.

    .venv/bin/python benchmarks/bench_mpc.py [--nodes 50] [--horizon 0.5] [--iterations 10]
                                             [--batches 1 8] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, default=50)
    ap.add_argument("--horizon", type=float, default=0.5)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective, control_substeps
    from warp_softarm.control.mpc import Impulse, Plant, Scenario
    from warp_softarm.control.optimize import optimize_control
    from warp_softarm.model.presets import PAPER_TARGET, get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = args.nodes
    p = params_from_preset(pr)
    tgt = np.asarray(PAPER_TARGET)
    static = solve_reach(p, tgt[None], tau=1e-4, abandon=False, device=args.device)
    sub = control_substeps(1e-3, p)
    print(f"N = {args.nodes}, horizon {args.horizon} s, {args.iterations} L-BFGS iterations, {sub} substeps per ms")
    print("| B | re-plan CPU s | per iteration s | scenario-plans / s |")
    print("|---|---|---|---|")
    for B in args.batches:
        kick = Scenario(impulse=Impulse(0.0, (0.5, 1.0), (0.1, 0.0)))
        plant = Plant(p, [kick] * B, targets=tgt, dt=1e-3, q0=static.q, device=args.device)
        plant.set_control(np.zeros(1), np.broadcast_to(static.u[:, None], (B, 1, p.nodes + 1)))
        plant.advance(2)
        q, v = plant.state()
        u0 = None
        for rep in range(2):  # the first pass compiles (or loads) the kernels
            t0 = time.process_time()
            obj = DynamicObjective(p, np.broadcast_to(tgt, (B, 2)), T=args.horizon, dt=1e-3, tau=1e-4,
                                   control_dt=0.01, batch=B, substeps=sub, initial_state=(q, v), device=args.device)
            u0 = obj.constant_control(np.broadcast_to(static.u, (B, p.nodes + 1)))
            res = optimize_control(obj, u0, max_iterations=args.iterations)
            seconds = time.process_time() - t0
        it = max(1, int(np.max(res.iterations)))
        print(f"| {B} | {seconds:.3g} | {seconds / it:.3g} | {B / seconds:.3g} |", flush=True)


if __name__ == "__main__":
    main()
