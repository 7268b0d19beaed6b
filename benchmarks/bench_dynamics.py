"""Throughput of the batched dynamics (issue 2, "Performance"); prints a table.

For N = 50 (paper parameters, u = 0.25, automatic substeps) and B in {1, 64, 1024}, float32 and
float64: median arm-steps per second and simulated arm-seconds per wall second, compile
excluded, on one core (one process) and with the batch sharded over all cores (one worker
process per core; Warp's CPU backend runs a launch on one thread). Then the wall time of the
paper's dynamic Test 2 setting (T = 2, I = [0.35, 0.65]) for 1024 arms through
``simulate`` (frames every 0.1 s), wall and CPU time of this process (on a shared machine the
wall time includes waiting for a core).

    .venv/bin/python benchmarks/bench_dynamics.py [--repeats 3] [--seconds 1.0] [--quick]

``--integrators`` instead compares the explicit (RATTLE, stability step) and the implicit
(midpoint-force RATTLE, accuracy step) integrators, float64, paper parameters, u = 0.25 from rest,
dt = 1e-3: simulated arm-seconds per wall second (and per CPU second) at N = 50, 100, 200, 400 and
B = 1, 1024 (``--quick``: B = 1024 only up to N = 100; both integrators run 4 float64 arms per
thread in vector lanes at B = 1024, one at B = 1), the cost growth exponent in N, and at
N = 200 the accuracy (max tip error over T = 0.5 against the implicit integrator at h = dt/64) of
each at its step rule and the implicit at dt/2 ... dt/16, with the cost at equal accuracy.

    .venv/bin/python benchmarks/bench_dynamics.py --integrators [--quick] [--seconds 1.0]

``--implicit-adjoint`` times the implicit integrator's gradient (DynamicObjective(integrator=
"implicit"): the fused adjoint of control/kernels/implicit_adjoint.py, vector lanes, one arm per
thread at B = 1) against one forward run of the same batch (ImplicitRollout, what ``simulate``
runs: vector lanes), float64, paper parameters, from rest, u ramped from 0 to 0.25 over the
horizon (100 steps of h = dt = 1e-3), N = 50, 200 and B = 1, 64; CPU seconds, best of
``--repeats``, compile excluded. Also the objective's own forward (the replay the line searches
call), the gradient right after that forward at the same u (with several checkpoint segments it
reuses the replay's checkpoints, as after a line search) and, with ``--tape``, the taped
reference gradient.

    .venv/bin/python benchmarks/bench_dynamics.py --implicit-adjoint [--repeats 2] [--steps 100] [--tape]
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


def _integrator_rollout(integrator, nodes, batch, window_steps):
    """A rollout of ``integrator`` advancing ``window_steps`` internal steps (of its rule's step) per interval."""
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.integrator import Rollout
    from warp_softarm.dynamics.state import as_tabulated, initial_positions
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.physics.table import build_model, choose_substeps, estimate_accurate_step, estimate_stable_step

    p = params_from_preset(get_preset("paper-dynamic"), nodes=nodes)
    dt = 1e-3
    h = dt / choose_substeps(dt, estimate_stable_step(p) if integrator == "explicit" else estimate_accurate_step(p))
    args = (build_model(p), as_tabulated(np.full((batch, nodes + 1), 0.25), nodes), initial_positions(p, batch))
    kw = dict(targets=np.zeros((1, 2)), dt=h * window_steps, substeps=window_steps)
    if integrator == "explicit":
        ro = Rollout(*args, **kw)
    else:
        # "implicit": the midpoint rule; "implicit-energy": the energy-consistent step (dynamics/implicit.py)
        ro = ImplicitRollout(*args, scheme="energy" if integrator == "implicit-energy" else "midpoint", **kw)
    return ro, h


def measure_integrator(integrator, nodes, batch, seconds):
    """(simulated arm-s per wall-s, per CPU-s, h) of ``integrator`` over about ``seconds`` after a warm-up."""
    ro, h = _integrator_rollout(integrator, nodes, batch, 1)
    ro.advance(2)  # compile / load and leave rest
    t0, c0 = time.perf_counter(), time.process_time()
    ro.advance(1)
    per = max(time.perf_counter() - t0, 1e-6)
    steps = max(1, int(seconds / per))
    t0, c0 = time.perf_counter(), time.process_time()
    ro.advance(steps)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ro.check()
    sim = batch * steps * h
    return sim / wall, sim / cpu, h


def accuracy_at_equal_cost(nodes=200, T=0.5):
    """Max tip error over T against the implicit integrator at dt/64 and the CPU seconds of each run."""
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.model.presets import get_preset, params_from_preset

    p = params_from_preset(get_preset("paper-dynamic"), nodes=nodes)

    def run(integrator, substeps=None):
        simulate(p, 0.25, T=1e-3, dt=1e-3, integrator=integrator, substeps=1)  # compile
        c0 = time.process_time()
        tr = simulate(p, 0.25, T=T, dt=1e-3, integrator=integrator, substeps=substeps, record_every=10)
        return tr.tip[:, 0], time.process_time() - c0, tr.internal_dt

    ref = run("implicit", 64)[0]
    rows = [("explicit",) + run("explicit")] + [("implicit",) + run("implicit", s) for s in (1, 2, 4, 8, 16)]
    return [(name, float(np.max(np.linalg.norm(tip - ref, axis=1))), cpu, h) for name, tip, cpu, h in rows]


def integrators_main(args):
    nodes_list = (50, 100, 200, 400)
    print(f"explicit vs implicit, float64, paper parameters, u = 0.25 from rest, dt = 1e-3, one process, "
          f"{os.cpu_count()} cores (shared: wall >= CPU when other jobs run)")
    print(f"{'integrator':>15} {'N':>4} {'B':>5} {'h':>9} {'arm-s/wall-s':>13} {'arm-s/CPU-s':>12}")
    cost = {}
    integrators = ("explicit", "implicit", "implicit-energy")
    for batch in (1, 1024):
        for nodes in nodes_list:
            if args.quick and batch > 1 and nodes > 100:
                continue
            for integrator in integrators:
                wall_rate, cpu_rate, h = measure_integrator(integrator, nodes, batch, args.seconds)
                cost[integrator, nodes, batch] = 1.0 / cpu_rate
                print(f"{integrator:>15} {nodes:>4} {batch:>5} {h:9.3g} {wall_rate:13.4g} {cpu_rate:12.4g}", flush=True)
    for batch in (1, 1024):
        for integrator in integrators:
            ns = [n for n in nodes_list if (integrator, n, batch) in cost]
            if len(ns) >= 2:
                slope = np.polyfit(np.log(ns), np.log([cost[integrator, n, batch] for n in ns]), 1)[0]
                print(f"cost per simulated arm-second ~ N^{slope:.2f} ({integrator}, B = {batch}, N = {ns[0]}..{ns[-1]})")
        for integrator in integrators[1:]:
            if (integrator, 200, batch) in cost:
                print(f"N = 200, B = {batch}: {integrator} / explicit arm-s per CPU-s = "
                      f"{cost['explicit', 200, batch] / cost[integrator, 200, batch]:.3g}")
    if args.quick:
        return
    rows = accuracy_at_equal_cost()
    print("N = 200, B = 1, T = 0.5: max tip error against the implicit integrator at h = dt/64, CPU s of the run")
    print(f"{'integrator':>10} {'h':>9} {'tip error':>10} {'CPU s':>7}")
    for name, err, cpu, h in rows:
        print(f"{name:>10} {h:9.3g} {err:10.3g} {cpu:7.3g}")
    exp_err, exp_cpu = rows[0][1], rows[0][2]
    imp = rows[1:]
    match = next((r for r in imp if r[1] <= exp_err), None)
    at_dt = imp[0]
    print(f"at the implicit's dt = 1e-3 accuracy ({at_dt[1]:.2g}): implicit {exp_cpu / at_dt[2]:.3g}x faster "
          f"(the explicit, at its stability step, is at {exp_err:.2g})")
    if match is not None:
        print(f"at the explicit's accuracy ({exp_err:.2g}): implicit h = {match[3]:.3g} ({match[1]:.2g}) "
              f"{exp_cpu / match[2]:.3g}x faster")


def _best_cpu(fn, repeats):
    best = float("inf")
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        best = min(best, time.process_time() - c0)
    return best


def implicit_adjoint_main(args):
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.dynamics.state import initial_positions
    from warp_softarm.model.presets import get_preset, params_from_preset

    dt = 1e-3
    T = args.steps * dt
    print(f"implicit integrator: gradient vs one forward run, float64, paper parameters, from rest, u ramped "
          f"0 -> 0.25 over T = {T:g} ({args.steps} steps of h = dt = 1e-3); CPU s, best of {args.repeats}")
    print(f"{'N':>4} {'B':>4} {'lanes':>5} {'segs':>4} {'forward':>8} {'replay':>8} {'gradient':>9} {'grad/fwd':>9}"
          f" {'reused':>8} {'reu/fwd':>8}" + (f" {'tape':>8} {'tape/fwd':>9}" if args.tape else ""))
    for nodes in (50, 200):
        p = params_from_preset(get_preset("paper-dynamic"), nodes=nodes)
        for batch in (1, 64):
            obj = DynamicObjective(p, T=T, dt=dt, batch=batch, integrator="implicit")
            u = 0.25 * (obj.control_times / T)[None, :, None] * obj.control_mask[:, None, :]
            u = np.broadcast_to(u, obj.control_shape).copy()
            assert obj.substeps == 1

            def forward():
                ro = ImplicitRollout(obj.model, obj.tabulated(u), initial_positions(p, batch), targets=obj.targets,
                                     dt=dt, substeps=1)
                ro.advance(args.steps)
                ro.check()
                return ro

            lanes = forward().lanes  # compile / load
            obj.gradient(u)
            fwd = _best_cpu(forward, args.repeats)
            rep_ = _best_cpu(lambda: obj.forward(u), args.repeats)
            n_seg = -(-obj.n_intervals // obj.segment_intervals)

            def cold():
                # nothing from a line search or an earlier gradient: the checkpoints and the steps recomputed
                obj._replay_u = obj._stored_u = None
                obj.gradient(u)

            grad = _best_cpu(cold, args.repeats)
            obj.forward(u)  # a line search's accepted trial: its checkpoints serve the gradient
            reused = _best_cpu(lambda: obj.gradient(u), args.repeats)
            line = (f"{nodes:>4} {batch:>4} {obj._ikf.lanes:>5} {n_seg:>4} {fwd:8.3g} {rep_:8.3g} {grad:9.3g} "
                    f"{grad / fwd:9.2f} {reused:8.3g} {reused / fwd:8.2f}")
            assert lanes == (obj._ikf.lanes or 1) or batch == 1
            if args.tape:
                tape = DynamicObjective(p, T=T, dt=dt, batch=batch, integrator="implicit", adjoint="tape")
                tape.gradient(u)
                tg = _best_cpu(lambda: tape.gradient(u), 1)
                line += f" {tg:8.3g} {tg / fwd:9.2f}"
            print(line, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=1.0, help="target length of one timed run")
    ap.add_argument("--quick", action="store_true", help="one core only, no Test 2 run")
    ap.add_argument("--discretization", default=None, help="consistent or paper (default: the library's)")
    ap.add_argument("--integrators", action="store_true",
                    help="compare the explicit and implicit integrators over N instead (see the docstring)")
    ap.add_argument("--implicit-adjoint", action="store_true",
                    help="time the implicit integrator's gradient against its forward run (see the docstring)")
    ap.add_argument("--steps", type=int, default=100, help="--implicit-adjoint: steps of the horizon")
    ap.add_argument("--tape", action="store_true", help="--implicit-adjoint: also the taped reference gradient")
    args = ap.parse_args()
    if args.implicit_adjoint:
        implicit_adjoint_main(args)
        return
    if args.integrators:
        integrators_main(args)
        return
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
