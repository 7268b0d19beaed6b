"""MPC in real time (issue 22): re-plan cost and real-time factor of the closed loop against the
planning arm (plan_nodes), the plans' integrator and iterations per plan, at B = 1 and B = 8.

Setting: warp_softarm/examples/mpc_real_time.toml: the paper's dynamic Test 2 parameters, an
N = 50 plant (float64), T = 1, dt = 1e-3, 0.5 s plans every 50 ms on the 50 ms control grid, the
arm at rest in the static optimal shape of q* (start "hold"), the target moving 0.1 in x over
[0.1, 0.4] (B = 8: 0.1 in eight directions, 45 degrees apart, one scenario each, planned in one
batch). Every row is one whole closed loop (``run_mpc``), the rows in one process one after the
other ("before": plan_nodes = N, the plant's own grid; "after": the default PLAN_NODES).

Columns: re-plan = restriction + objective + the plan's L-BFGS iterations + prolongation (median
and max over the 20 plans, wall ms, and the median in CPU ms: time.process_time, one core, since
a Warp CPU launch runs on one thread); real-time factor = T / the closed loop's seconds (plans +
plant, not the open-loop baseline), wall and CPU; int J_q of the closed loop (B = 8: the mean
over the scenarios) and its ratio to the plan on the plant's grid at the same B, integrator and
iterations; the open loop's int J_q (the static hold control of q*_0: open_loop_iterations = 0,
as the open-loop L-BFGS does not leave the hold, docs/control.md).

``--plants``: the largest plant N that runs in real time, the default planning arm
(min(PLAN_NODES, N) links) and ``--plant-iterations`` iterations per plan, B = 1.

    .venv/bin/python benchmarks/bench_mpc.py [--table grid plants] [--plant-iterations 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

TARGET = (0.3563, -0.4423)
MOTION = dict(t0=0.1, t1=0.4, distance=0.1)


def _params(nodes):
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    return params_from_preset(pr)


def _scenarios(B):
    from warp_softarm.control.mpc import Scenario, TargetMotion

    angles = [0.0] if B == 1 else np.arange(B) * 2 * np.pi / B
    d = MOTION["distance"]
    return [Scenario(target_motion=TargetMotion((d * np.cos(a), d * np.sin(a)), MOTION["t0"], MOTION["t1"]))
            for a in angles]


def closed_loop(nodes, B, plan_nodes, integrator, iterations):
    """One closed loop of the example: a dict of the row's numbers."""
    from warp_softarm.control.mpc import MPCSettings, run_mpc

    t0 = time.perf_counter()
    r = run_mpc(_params(nodes), _scenarios(B), targets=TARGET, start="hold", T=1.0, dt=1e-3, tau=1e-4,
                integrator=integrator,
                settings=MPCSettings(horizon=0.5, replan_interval=0.05, iterations=iterations, plan_nodes=plan_nodes,
                                     open_loop_iterations=0))
    return {"B": B, "nodes": nodes, "plan_nodes": r.plan_nodes, "integrator": integrator, "iterations": iterations,
            "substeps": r.substeps, "median_ms": 1e3 * r.median_replan_seconds,
            "max_ms": 1e3 * float(np.max(r.replan_seconds)),
            "cpu_ms": 1e3 * float(statistics.median(r.replan_cpu_seconds)),
            "rtf": r.real_time_factor, "rtf_cpu": 1.0 / r.closed_loop_cpu_seconds,
            "jq": float(np.mean(r.closed_parts.int_Jq)), "open_jq": float(np.mean(r.open_parts.int_Jq)),
            "wall_s": time.perf_counter() - t0}


def grid(args):
    from warp_softarm.control.mpc import PLAN_NODES

    rows = [(1, pn, "explicit", it) for it in args.iterations for pn in args.plan_nodes]
    rows += [(1, pn, "implicit", it) for it in args.implicit_iterations for pn in args.implicit_plan_nodes]
    rows += [(8, pn, "explicit", it) for it in args.batch8_iterations for pn in args.batch8_plan_nodes]
    print(f"N = 50 plant, float64, T = 1, 0.5 s plans every 50 ms, default plan_nodes = {PLAN_NODES}")
    print("| B | plan_nodes | integrator | iterations | substeps | re-plan median / max wall ms | re-plan median CPU ms "
          "| real-time factor wall / CPU | int J_q | / plan_nodes = 50 | open loop int J_q |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    done = {}
    for B, pn, integ, it in rows:
        row = closed_loop(50, B, pn, integ, it)
        done[(B, pn, integ, it)] = row
        ref = done.get((B, 50, "explicit", it))
        ratio = f"{row['jq'] / ref['jq']:.3f}" if ref else ""
        print(f"| {B} | {pn} | {integ} | {it} | {row['substeps']} | {row['median_ms']:.0f} / {row['max_ms']:.0f} | "
              f"{row['cpu_ms']:.0f} | {row['rtf']:.2f} / {row['rtf_cpu']:.2f} | {row['jq']:.3e} | {ratio} | "
              f"{row['open_jq']:.3e} |", flush=True)


def plants(args):
    print(f"default planning arm, {args.plant_iterations} iterations per plan, B = 1")
    print("| plant N | plan_nodes | substeps (plan) | re-plan median CPU ms | real-time factor wall / CPU | int J_q |")
    print("|---|---|---|---|---|---|")
    for n in args.plant_nodes:
        row = closed_loop(n, 1, None, "explicit", args.plant_iterations)
        print(f"| {n} | {row['plan_nodes']} | {row['substeps']} | {row['cpu_ms']:.0f} | {row['rtf']:.2f} / "
              f"{row['rtf_cpu']:.2f} | {row['jq']:.3e} |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", nargs="+", choices=("grid", "plants"), default=["grid", "plants"])
    # plan_nodes = 50 first in each block: the reference of the ratio column
    ap.add_argument("--plan-nodes", type=int, nargs="+", default=[50, 25, 20, 16, 10])
    ap.add_argument("--iterations", type=int, nargs="*", default=[1, 3])
    ap.add_argument("--implicit-plan-nodes", type=int, nargs="*", default=[25, 20, 16])
    ap.add_argument("--implicit-iterations", type=int, nargs="+", default=[1, 3])
    ap.add_argument("--batch8-iterations", type=int, nargs="*", default=[1, 3])
    ap.add_argument("--batch8-plan-nodes", type=int, nargs="+", default=[50, 25, 20, 16, 10])
    ap.add_argument("--plant-nodes", type=int, nargs="+", default=[20, 50, 80, 90, 100, 120])
    ap.add_argument("--plant-iterations", type=int, default=1)
    args = ap.parse_args(argv)
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    closed_loop(20, 1, None, "explicit", 1)  # compile (or load) the kernels outside the table
    if "grid" in args.table:
        grid(args)
    if "plants" in args.table:
        plants(args)


if __name__ == "__main__":
    main()
