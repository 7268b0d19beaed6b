"""``softarm control``: dynamic optimal reachability, static vs dynamic control (paper Sec. 3.2).

Computes the static optimal control u^s (static reach problem, warp_softarm.statics.reach), the
dynamic optimum u^d of J (warp_softarm.control.optimize, gradients from wp.Tape) started from u^s,
simulates both and writes result.json (for u^d at the top level, for u^s under "static": T,
dt, substeps, batch, tip_final, int_Jq, int_Ju, Jv_final, total_J, iterations, wall time,
max_constraint_error, plus the paper's three observations as measured and the optimizer log),
arrays.npz (s, t, control_times, u_static (B, N+1), u_dynamic (B, M, N+1), and for both
J_q, J_u, J_v (F, B), tip (F, B, 2), q (F, B, N+1, 2)) and the figure
energies_static_vs_dynamic.png (three panels J_q*, J_u, J_v; static row, dynamic row).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="paper-dynamic-test2", help="control preset")
    parser.add_argument("--config", type=Path, default=None,
                        help="TOML config (docs/conventions.md section 4; its [control] u is ignored: u^s is the start)")
    parser.add_argument("--nodes", type=int, default=None, help="number of links N (default: the preset's)")
    parser.add_argument("--target", type=float, nargs=2, metavar=("X", "Y"), default=None, help="target q*")
    parser.add_argument("--deactivate", default=None, help='deactivation set I, e.g. "0.35:0.65,0.8"')
    parser.add_argument("--no-curvature-bound", action="store_true", help="drop |u| <= 1 (and nu = 0)")
    parser.add_argument("--T", type=float, default=None, help="horizon T (default: the preset's, 2)")
    parser.add_argument("--dt", type=float, default=None, help="output interval (default: the preset's, 1e-3)")
    parser.add_argument("--control-dt", type=float, default=None,
                        help="spacing of the control time grid, a multiple of dt (default: 10 ms, or the "
                             "largest multiple of dt below it that divides T; see docs/control.md)")
    parser.add_argument("--tau", type=float, default=None, help="target penalty tau (default 1e-4)")
    parser.add_argument("--weights", type=float, nargs=3, metavar=("A_Q", "A_U", "A_V"), default=None,
                        help="weights of int J_q, int J_u, J_v(T) (default 1/(2 tau), 1/2, 1)")
    parser.add_argument("--method", choices=("pg", "lbfgs", "newton"), default="lbfgs",
                        help="optimizer: projected gradient, projected L-BFGS, or trust-region Newton-CG (docs/control.md)")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="optimizer iterations (default: the library's, control.optimize.MAX_ITERATIONS)")
    parser.add_argument("--gtol", type=float, default=None,
                        help="stationarity tolerance: the projected gradient's norm relative to its start "
                             "(default: the library's, control.optimize.GTOL)")
    parser.add_argument("--ftol", type=float, default=None,
                        help="also stop (as stalled, not converged) on a relative decrease of J below this")
    parser.add_argument("--segment-intervals", type=int, default=None,
                        help="output intervals per checkpoint segment of the taped backward")
    parser.add_argument("--substeps", type=int, default=None,
                        help="internal steps per output interval (default: the stability choice of simulate)")


def _setup(args):
    from warp_softarm.model.params import parse_deactivation
    from warp_softarm.model.presets import get_preset, params_from_preset

    if args.config is not None:
        from warp_softarm.config import load_config, setup_from_config

        setup = setup_from_config(load_config(args.config), discretization=args.discretization)
        if setup.initial_kappa is not None:
            raise InputError("initial.kappa", "...", "softarm control starts from the straight rest shape")
        params, targets, T, dt, tau = setup.params, setup.targets, setup.T, setup.dt, setup.tau
        if args.nodes or args.deactivate or args.no_curvature_bound:
            raise InputError("--config", str(args.config), "give --nodes/--deactivate/--no-curvature-bound in the config")
    else:
        pre = get_preset(args.preset, "--preset")
        if pre["kind"] != "control":
            raise InputError("--preset", args.preset, "not a control preset")
        if args.nodes is not None and args.nodes < 3:
            raise InputError("--nodes", args.nodes, "need N >= 3")
        overrides = {"nodes": args.nodes, "discretization": args.discretization}
        if args.deactivate is not None:
            overrides["deactivate"] = parse_deactivation(args.deactivate, "--deactivate")
        if args.no_curvature_bound:
            overrides["curvature_bound"] = False
        params = [params_from_preset(pre, **overrides)]
        targets = np.array([pre["target"]], dtype=float)
        T, dt, tau = pre["T"], pre["dt"], pre["tau"]
    if args.target is not None:
        if not all(math.isfinite(v) for v in args.target):
            raise InputError("--target", args.target, "must be finite")
        targets = np.array([args.target], dtype=float)
    for flag, value in (("--T", args.T), ("--dt", args.dt), ("--tau", args.tau), ("--control-dt", args.control_dt),
                        ("--gtol", args.gtol), ("--ftol", args.ftol)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(flag, value, "must be a finite number > 0")
    T = args.T if args.T is not None else T
    dt = args.dt if args.dt is not None else dt
    tau = args.tau if args.tau is not None else tau
    n = round(T / dt)
    if n < 1 or abs(n * dt - T) > 1e-9 * T:
        raise InputError("--dt", dt, f"T = {T} must be a whole number of output intervals")
    if args.control_dt is not None:
        r = round(args.control_dt / dt)
        if r < 1 or abs(r * dt - args.control_dt) > 1e-9 * args.control_dt or n % r:
            raise InputError("--control-dt", args.control_dt, f"must be a multiple of dt = {dt} dividing T = {T}")
    if args.max_iterations is not None and args.max_iterations < 0:
        raise InputError("--max-iterations", args.max_iterations, "must be >= 0")
    for flag, value in (("--segment-intervals", args.segment_intervals), ("--substeps", args.substeps)):
        if value is not None and value < 1:
            raise InputError(flag, value, "must be >= 1")
    weights = None
    if args.weights is not None:
        if not all(math.isfinite(w) and w >= 0 for w in args.weights):
            raise InputError("--weights", args.weights, "must be finite and >= 0")
        from warp_softarm.control.adjoint import Weights

        weights = Weights(*args.weights)
    return params, targets, float(T), float(dt), float(tau), weights


def _per_arm(x):
    x = np.asarray(x)
    return x[0].tolist() if x.shape[0] == 1 else x.tolist()


def _summary(traj, tau, weights, iterations, seconds, target):
    from warp_softarm.control.optimize import tip_near_fraction

    integ = traj.integrals(tau)
    a = weights
    total = a.distance * integ["int_Jq"] + a.control * integ["int_Ju"] + a.kinetic * integ["Jv_final"]
    return {
        "T": float(traj.t[-1]), "dt": traj.dt, "substeps": traj.substeps, "batch": traj.batch,
        "tip_final": _per_arm(traj.tip[-1]), "int_Jq": _per_arm(integ["int_Jq"]), "int_Ju": _per_arm(integ["int_Ju"]),
        "Jv_final": _per_arm(integ["Jv_final"]), "total_J": _per_arm(total),
        "iterations": _per_arm(np.atleast_1d(iterations)), "wall_seconds": seconds,
        "max_constraint_error": traj.max_constraint_error,
        "reach_error_final": _per_arm(np.linalg.norm(traj.tip[-1] - target, axis=-1)),
        "tip_near_target_fraction": _per_arm(tip_near_fraction(traj.t, traj.tip, target)),
    }


def _progress(row):
    import sys

    print(f"softarm control: iteration {row['iteration']}: J = {row['J']}, int_Jq = {row['int_Jq']}, "
          f"int_Ju = {row['int_Ju']}, Jv(T) = {row['Jv_final']}, stationarity = {row['stationarity']}",
          file=sys.stderr, flush=True)


def run(args, timer):
    from warp_softarm.runtime import quiet_warp

    wp = quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.optimize import GTOL, MAX_ITERATIONS, NEAR_TARGET, compare_static_dynamic
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.statics.reach import solve_reach

    params, targets, T, dt, tau, weights = _setup(args)
    # compile (or load from the kernel cache) outside the timed region
    p0 = params[0]
    warm = DynamicObjective(p0, targets[:1], T=dt, dt=dt, tau=tau, substeps=1)
    warm.gradient(warm.constant_control(np.zeros(p0.nodes + 1)))
    simulate(p0, np.zeros(p0.nodes + 1), T=dt, dt=dt, substeps=1, device=args.device)
    solve_reach(p0, targets[:1], tau=tau, max_iterations=0, n_starts=1, device=args.device)
    substeps = args.substeps
    max_iterations = MAX_ITERATIONS if args.max_iterations is None else args.max_iterations
    gtol = GTOL if args.gtol is None else args.gtol
    with timer:
        cmp = compare_static_dynamic(params if len(params) > 1 else params[0], targets, T=T, dt=dt, tau=tau,
                                     control_dt=args.control_dt, weights=weights, method=args.method,
                                     max_iterations=max_iterations, gtol=gtol, ftol=args.ftol or 0.0,
                                     segment_intervals=args.segment_intervals, substeps=substeps,
                                     device=args.device, callback=_progress)
    obj, res = cmp.objective, cmp.result
    tgt = obj.targets
    dyn = _summary(cmp.traj_dynamic, tau, obj.weights, res.iterations, res.wall_seconds, tgt)
    sta = _summary(cmp.traj_static, tau, obj.weights, cmp.static.iterations, cmp.static_seconds, tgt)
    sta["static_cost"] = _per_arm(cmp.static.cost)
    sta["static_reach_error"] = _per_arm(cmp.static.reach_error)
    obs = {
        "near_target_radius": NEAR_TARGET,
        "tip_near_target_most_of_time": _per_arm(np.asarray(dyn["tip_near_target_fraction"]).reshape(-1) > 0.5),
        "int_Ju_dynamic_below_static": _per_arm(np.atleast_1d(np.asarray(dyn["int_Ju"]) < np.asarray(sta["int_Ju"]))),
        "Jv_final_dynamic_at_most_static": _per_arm(
            np.atleast_1d(np.asarray(dyn["Jv_final"]) <= np.asarray(sta["Jv_final"]))),
        "total_J_dynamic_below_static": _per_arm(
            np.atleast_1d(np.asarray(dyn["total_J"]) < np.asarray(sta["total_J"]))),
    }
    mem = obj.memory_bytes()
    result = {
        **dyn, "static": sta, "observations": obs,
        "nodes": obj.nodes, "discretization": p0.discretization, "tau": tau, "target": _per_arm(tgt), "control_dt": obj.control_dt,
        "control_samples": int(obj.control_times.size), "internal_dt": obj.step,
        "weights": {"distance": obj.weights.distance, "control": obj.weights.control, "kinetic": obj.weights.kinetic},
        "method": res.method, "converged": _per_arm(res.converged), "stationarity": _per_arm(res.stationarity),
        "gtol": res.gtol, "stop_reason": res.reason,
        "gradient_evaluations": res.gradients, "line_search_rollouts": res.forwards,
        "projected_gradient_norm": _per_arm(res.projected_gradient),
        "segment_intervals": obj.segment_intervals, "tape_memory_bytes": mem,
        "optimizer_log": res.log,
        "inputs": {"preset": None if args.config else args.preset, "config": str(args.config) if args.config else None,
                   "T": T, "dt": dt, "tau": tau, "deactivate": args.deactivate, "max_iterations": max_iterations,
                   "gtol": gtol, "ftol": args.ftol},
    }
    ts, td = cmp.traj_static, cmp.traj_dynamic
    arrays = {"s": p0.s, "t": td.t, "control_times": obj.control_times, "u_static": cmp.static.u,
              "u_dynamic": cmp.u_dynamic}
    for tag, tr in (("static", ts), ("dynamic", td)):
        for key in ("J_q", "J_u", "J_v", "tip", "q"):
            arrays[f"{key}_{tag}"] = getattr(tr, key)
    if not args.no_figures:
        from warp_softarm.figures import save_figure
        from warp_softarm.figures_control import plot_control_comparison

        fig = plot_control_comparison(td.t, {"J_q": ts.J_q, "J_u": ts.J_u, "J_v": ts.J_v},
                                      {"J_q": td.J_q, "J_u": td.J_u, "J_v": td.J_v})
        result["figures"] = [str(save_figure(fig, args.out / "energies_static_vs_dynamic.png"))]
    if not args.no_recording:
        from warp_softarm.commands._recording import record_trajectories

        result["recording"] = str(record_trajectories(args.out, {"static": ts, "dynamic": td}, params=p0,
                                                      target=tgt))
    return result, arrays
