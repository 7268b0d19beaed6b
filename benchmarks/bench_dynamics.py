"""Throughput of the batched dynamics (issue 2, "Performance"); prints a table.

For N = 50 (paper parameters, u = 0.25, automatic substeps) and B in {1, 64, 1024}, float32 and
float64: median arm-steps per second and simulated arm-seconds per wall second, compile
excluded, on one core (one process) and with the batch sharded over all cores (one worker
process per core; Warp's CPU backend runs a launch on one thread). Then the wall time of the
paper's dynamic Test 2 setting (T = 2, I = [0.35, 0.65]) for 1024 arms through
``simulate`` (frames every 0.1 s), wall and CPU time of this process (on a shared machine the
wall time includes waiting for a core).

    .venv/bin/python benchmarks/bench_dynamics.py [--repeats 3] [--seconds 1.0] [--quick]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time

import numpy as np


def _setup(batch, precision, nodes=50, discretization=None):
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.dynamics.integrator import Rollout
    from warp_softarm.physics.table import build_model, choose_substeps, estimate_stable_step
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.dynamics.state import as_tabulated, initial_positions

    p = params_from_preset(get_preset("paper-dynamic"), nodes=nodes, discretization=discretization)
    dt = 1e-3
    substeps = choose_substeps(dt, estimate_stable_step(p))
    model = build_model(p, precision=precision)
    ro = Rollout(model, as_tabulated(np.full((batch, nodes + 1), 0.25), nodes),
                 initial_positions(p, batch), targets=np.zeros((1, 2)), dt=dt, substeps=substeps)
    ro.advance(1)  # compile / load and warm up
    return ro


def _time_rollout(ro, seconds, repeats):
    """Median seconds per output interval over ``repeats`` runs of about ``seconds`` each."""
    t0 = time.perf_counter()
    ro.advance(1)
    per = max(time.perf_counter() - t0, 1e-6)
    intervals = max(1, int(seconds / per))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ro.advance(intervals)
        samples.append((time.perf_counter() - t0) / intervals)
    ro.check()
    return statistics.median(samples)


def _worker(args):
    batch, precision, seconds, repeats, barrier, discretization = args
    ro = _setup(batch, precision, discretization=discretization)
    barrier.wait()
    sec = _time_rollout(ro, seconds, repeats)
    return sec, ro.substeps, ro.step


def measure(batch, precision, *, workers=1, seconds=1.0, repeats=3, discretization=None):
    """(arm-steps/s, arm-seconds/s, substeps, h) for ``batch`` arms split over ``workers``."""
    if workers == 1:
        ro = _setup(batch, precision, discretization=discretization)
        sec = _time_rollout(ro, seconds, repeats)
        substeps, h = ro.substeps, ro.step
    else:
        shard = -(-batch // workers)
        ctx = mp.get_context("spawn")
        with ctx.Manager() as mgr:
            barrier = mgr.Barrier(workers)
            with ctx.Pool(workers) as pool:
                out = pool.map(_worker, [(shard, precision, seconds, repeats, barrier, discretization)] * workers)
        sec = max(o[0] for o in out)  # the slowest shard sets the pace
        substeps, h = out[0][1], out[0][2]
        batch = shard * workers
    steps_per_s = batch * substeps / sec
    return steps_per_s, steps_per_s * h, substeps, h


def paper_test2_wall(precision, batch=1024, discretization=None):
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.model.presets import get_preset, params_from_preset

    p = params_from_preset(get_preset("paper-dynamic-test2"), discretization=discretization)
    simulate(p, 0.25, T=1e-3, dt=1e-3, precision=precision)  # compile
    t0, c0 = time.perf_counter(), time.process_time()
    tr = simulate(p, np.full((batch, p.nodes + 1), 0.25), T=2.0, dt=1e-3, precision=precision, record_every=100)
    return time.perf_counter() - t0, time.process_time() - c0, tr


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=1.0, help="target length of one timed run")
    ap.add_argument("--quick", action="store_true", help="one core only, no Test 2 run")
    ap.add_argument("--discretization", default=None, help="consistent or paper (default: the library's)")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    print(f"N = 50, paper parameters, dt = 1e-3 output interval; {cores} cores; medians of {args.repeats}; "
          f"discretization {args.discretization or 'default'}")
    print(f"{'precision':>9} {'B':>5} {'workers':>7} {'substeps':>8} {'h':>9} {'arm-steps/s':>12} {'arm-s/s':>9}")
    worker_counts = [1] if args.quick else sorted({1, cores})
    for precision in ("float32", "float64"):
        for batch in (1, 64, 1024):
            for workers in worker_counts:
                if workers > batch:
                    continue
                sps, ass, sub, h = measure(batch, precision, workers=workers, seconds=args.seconds,
                                           repeats=args.repeats, discretization=args.discretization)
                print(f"{precision:>9} {batch:>5} {workers:>7} {sub:>8} {h:9.3g} {sps:12.4g} {ass:9.3g}", flush=True)
    if not args.quick:
        for precision in ("float32", "float64"):
            wall, cpu, tr = paper_test2_wall(precision, discretization=args.discretization)
            print(f"paper dynamic Test 2, T = 2, 1024 arms, {precision}, one process: {wall:.2f} s wall, "
                  f"{cpu:.2f} s CPU ({tr.substeps} substeps of {tr.internal_dt:.3g}; wall >> CPU means "
                  f"other processes share the cores)")


if __name__ == "__main__":
    main()
