"""``softarm control``: dynamic optimal reachability, static vs dynamic control (paper Sec. 3.2).

Computes the static optimal control u^s (static reach problem, warp_softarm.statics.reach), the
dynamic optimum u^d of J (warp_softarm.control.optimize, gradients from wp.Tape) started from u^s,
simulates both and writes result.json (for u^d at the top level, for u^s under "static": T,
dt, substeps, batch, tip_final, int_Jq, int_Ju, Jv_final, total_J, iterations, wall time,
max_constraint_error, plus the paper's three observations as measured, the optimizer log and
``integrator``: ``--integrator explicit|implicit`` picks the dynamics and their adjoint),
arrays.npz (s, t, control_times, u_static (B, N+1), u_dynamic (B, M, N+1), and for both
J_q, J_u, J_v (F, B), tip (F, B, 2), q (F, B, N+1, 2)) and the figure
energies_static_vs_dynamic.png (three panels J_q*, J_u, J_v; static row, dynamic row).

Dynamic grasping (a grasp preset such as ``--preset paper-test5``, or ``--object`` with the grasp
CLI's object and weight flags): u^s is the static grasp optimum (solve_grasp), the object is an
obstacle in the dynamics (its inside term, tau_c = tau, optional --obstacle-friction) and u^d
minimizes the grasp functional integrated in time + the control cost + the final kinetic energy
(DynamicObjective(grasp_object=...), by trust-region Newton-CG unless --method says otherwise, 30
iterations unless --max-iterations does); result.json reports both (int_Jg, int_Ju, Jv_final,
total_J, contact_error_final: max |phi| at T over the contact part, the static optimum's contact
set (:func:`contact_part`); contact_error_final_mu0: over every joint where mu0 > 0) and the
figure grasp_shapes.png and the recording draw the object.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.commands.grasp import add_object_arguments

#: Horizon and output interval of a dynamic grasp from a (static) grasp preset: the paper's dynamic T and dt.
GRASP_T = 2.0
GRASP_DT = 1e-3
#: Optimizer of a dynamic grasp: trust-region Newton-CG. From rest the arm hits the object at ~2 m/s
#: and bounces on it, so J is smooth but its linear model holds only for control changes ~1e-5 at
#: the iterates: L-BFGS's backtracking from the unit quasi-Newton step stalls there (Test 5: 3
#: iterations, then a failed line search), where the trust radius adapts (docs/control.md).
GRASP_METHOD = "newton"
#: Optimizer iterations of a dynamic grasp (Test 5, N = 50, T = 2, 50 ms control grid: the contact
#: part ends 6.1e-3 from the circle after 30, 74 s on 2 cores; docs/control.md "Dynamic grasping").
GRASP_MAX_ITERATIONS = 30


def contact_part(obj, q_static, mu0) -> np.ndarray:
    """The static grasp optimum's contact set, the "contact part" of a dynamic grasp: the joints
    with mu0 > 0 whose distance |phi| to the object in the static optimum q_static is at most d, the
    static optimum's penetration depth -min_k phi(q_static_k) (the accuracy of contact of the
    penalty solution), or where it does not penetrate, its closest approach min_{mu0} |phi| (so
    the set is never empty when mu0 is not). (N+1,) bool."""
    phi = obj.signed_distance(np.asarray(q_static))
    mu0 = np.asarray(mu0, dtype=bool)
    if not mu0.any():
        return mu0
    d = max(-float(phi.min()), float(np.abs(phi[mu0]).min()))
    return mu0 & (np.abs(phi) <= d)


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
                        help="spacing of the control time grid, a multiple of dt (default: 50 ms, or the "
                             "largest multiple of dt below it that divides T; see docs/control.md)")
    parser.add_argument("--tau", type=float, default=None, help="target penalty tau (default 1e-4)")
    parser.add_argument("--weights", type=float, nargs=3, metavar=("A_Q", "A_U", "A_V"), default=None,
                        help="weights of int J_q, int J_u, J_v(T) (default 1/(2 tau), 1/2, 1)")
    parser.add_argument("--method", choices=("pg", "lbfgs", "newton"), default=None,
                        help="optimizer: projected gradient, projected L-BFGS, or trust-region Newton-CG (default: "
                             "lbfgs; newton for dynamic grasping, docs/control.md)")
    parser.add_argument("--transcription", choices=("single", "multiple"), default="single",
                        help="single shooting (default: --method on J(u)) or multiple shooting (the Gauss-Newton "
                             "solver of control/gauss_newton.py; --method is then not used); docs/control.md")
    parser.add_argument("--intervals", type=int, default=None,
                        help="shooting intervals of --transcription multiple (must divide the control grid's "
                             "intervals; default: one per control interval)")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="optimizer iterations (default: the library's, control.optimize.MAX_ITERATIONS; "
                             "GRASP_MAX_ITERATIONS = 30 for dynamic grasping)")
    parser.add_argument("--gtol", type=float, default=None,
                        help="stationarity tolerance: the projected gradient's norm relative to its start "
                             "(default: the library's, control.optimize.GTOL)")
    parser.add_argument("--ftol", type=float, default=None,
                        help="also stop (as stalled, not converged) on a relative decrease of J below this")
    parser.add_argument("--segment-intervals", type=int, default=None,
                        help="output intervals per checkpoint segment of the taped backward")
    parser.add_argument("--substeps", type=int, default=None,
                        help="internal steps per output interval (default: the stability choice of simulate)")
    parser.add_argument("--integrator", choices=("explicit", "implicit"), default=None,
                        help="time integrator of the dynamics and their adjoint: explicit (RATTLE, the default) or "
                             "implicit (midpoint-force RATTLE, step set by accuracy; reaching only, docs/dynamics.md)")
    parser.add_argument("--rtol", nargs="?", const="default", default=None, metavar="RTOL",
                        help="adaptive implicit steps (--integrator implicit), as softarm simulate's: the rollouts take "
                             "error-controlled steps and the gradient differentiates each one's accepted step "
                             "sequence (fused, one arm per thread; docs/dynamics.md); --rtol alone: dynamics.implicit.DEFAULT_RTOL")
    parser.add_argument("--scheme", default=None,
                        help="the implicit step's scheme (--integrator implicit), as softarm simulate's: midpoint (the "
                             "default) or energy (the energy-consistent step, differentiated on the tape; "
                             "docs/dynamics.md); default: the config's scheme")
    grasp = parser.add_argument_group("dynamic grasping (a grasp preset, or --object)")
    add_object_arguments(grasp, "object to grasp (default: the grasp preset's; none for a control preset)")
    grasp.add_argument("--obstacle-friction", type=float, default=0.0,
                       help="contact damping of the object in the dynamics (default 0; docs/dynamics.md)")


def _config_scheme(args):
    """The config's ``scheme`` key (None without a config or the key)."""
    if args.config is None:
        return None
    from warp_softarm.config import load_config

    return load_config(args.config).get("scheme")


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
        if pre["kind"] not in ("control", "grasp"):
            raise InputError("--preset", args.preset, "not a control or grasp preset")
        if args.nodes is not None and args.nodes < 3:
            raise InputError("--nodes", args.nodes, "need N >= 3")
        overrides = {"nodes": args.nodes, "discretization": args.discretization}
        if args.deactivate is not None:
            overrides["deactivate"] = parse_deactivation(args.deactivate, "--deactivate")
        if args.no_curvature_bound:
            overrides["curvature_bound"] = False
        params = [params_from_preset(pre, **overrides)]
        targets = np.array([pre["target"]], dtype=float)
        T, dt, tau = pre.get("T", GRASP_T), pre.get("dt", GRASP_DT), pre["tau"]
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
    if args.intervals is not None and args.transcription != "multiple":
        raise InputError("--intervals", args.intervals, "is for --transcription multiple")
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

    from warp_softarm.commands._progress import batch_size, values

    print(f"softarm control: iteration {row['iteration']}{batch_size(row['J'], 'arm')}: {values('J', row['J'])}, "
          f"{values('int_Jq', row['int_Jq'])}, {values('int_Ju', row['int_Ju'])}, {values('Jv(T)', row['Jv_final'])}, "
          f"{values('stationarity', row['stationarity'])}", file=sys.stderr, flush=True)


def _grasp_problem(args):
    """(object spec, GraspWeight) of a dynamic grasp, or None (reaching): a grasp preset or --object."""
    from warp_softarm.commands.grasp import object_spec, weight_spec
    from warp_softarm.model.presets import get_preset
    from warp_softarm.statics.grasp import GraspWeight

    pre = {} if args.config is not None else get_preset(args.preset, "--preset")
    if args.object is None and pre.get("kind") != "grasp":
        for flag in ("center", "radius", "half_side", "half_width", "half_height", "vertices", "weight_intervals",
                     "weight_points"):
            if getattr(args, flag) is not None:
                raise InputError(f"--{flag.replace('_', '-')}", getattr(args, flag), "needs --object or a grasp preset")
        return None
    if pre.get("kind") != "grasp":
        if args.center is None and args.object != "polygon":
            raise InputError("--center", None, f"a {args.object} needs --center (no grasp preset to take it from)")
        pre = {"object": {"center": list(args.center or (0.0, 0.0))}, "grasp_weight": {"intervals": [[0.55, 1.0]]}}
    if not (math.isfinite(args.obstacle_friction) and args.obstacle_friction >= 0):
        raise InputError("--obstacle-friction", args.obstacle_friction, "must be a finite number >= 0")
    return object_spec(args, pre), GraspWeight.from_spec(weight_spec(args, pre))


def _run_grasp(args, timer, problem, params, targets, T, dt, tau, weights):
    """Dynamic grasping: u^s the static grasp optimum, u^d the optimum of the dynamic grasp functional."""
    import warnings

    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.control.optimize import GTOL, optimize_control
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.statics.grasp import object_from_spec, solve_grasp

    if len(params) > 1:
        raise InputError("--config", str(args.config), "dynamic grasping runs one arm")
    p0 = params[0]
    spec, weight = problem
    obj = object_from_spec(spec, "--object")
    a = weights or Weights(distance=0.0)
    weights = Weights(distance=a.distance, control=a.control, kinetic=a.kinetic, grasp=1.0)
    kw = dict(T=T, dt=dt, tau=tau, control_dt=args.control_dt, weights=weights, substeps=args.substeps,
              segment_intervals=args.segment_intervals, device=args.device, obstacle=obj, obstacle_tau=tau,
              obstacle_friction=args.obstacle_friction, grasp_object=obj, grasp_weight=weight)
    max_iterations = GRASP_MAX_ITERATIONS if args.max_iterations is None else args.max_iterations
    gtol = GTOL if args.gtol is None else args.gtol
    method = args.method or GRASP_METHOD
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an off-grid point mass snaps to a joint (the grasp CLI notes it)
        mu0 = weight.node_weights(p0) > 0
        warm = DynamicObjective(p0, targets[:1], **{**kw, "T": dt, "control_dt": None, "substeps": 1})
        warm.gradient(warm.constant_control(np.zeros(p0.nodes + 1)))
        solve_grasp(p0, obj, weight, tau=tau, max_iterations=0, n_starts=1, device=args.device)
        with timer:
            t0 = time.perf_counter()
            static = solve_grasp(p0, obj, weight, tau=tau, device=args.device)
            static_seconds = time.perf_counter() - t0
            objective = DynamicObjective(p0, targets[:1], **kw)
            res = optimize_control(objective, static.u, method=method, max_iterations=max_iterations, gtol=gtol,
                                   ftol=args.ftol or 0.0, callback=_progress)
    part = contact_part(obj, static.q[0], mu0)
    runs = {}
    for tag, u, iterations, seconds in (("static", objective.constant_control(static.u), static.iterations,
                                         static_seconds), ("dynamic", res.u, res.iterations, res.wall_seconds)):
        parts = objective.forward(u)
        tr = simulate(p0, objective.tabulated(u), T=T, dt=dt, targets=targets[:1], substeps=objective.substeps,
                      device=args.device, obstacle=obj, obstacle_tau=tau, obstacle_friction=args.obstacle_friction)
        phi = obj.signed_distance(tr.q[-1, 0])
        runs[tag] = (tr, {"T": T, "dt": dt, "substeps": tr.substeps, "tip_final": tr.tip[-1, 0].tolist(),
                          "int_Jg": float(parts.int_Jg[0]), "int_Ju": float(parts.int_Ju[0]),
                          "Jv_final": float(parts.Jv_final[0]), "total_J": float(parts.total_J[0]),
                          "contact_error_final": float(np.abs(phi[part]).max()) if part.any() else None,
                          "contact_error_final_mu0": float(np.abs(phi[mu0]).max()) if mu0.any() else None,
                          "min_signed_distance_final": float(phi.min()),
                          "iterations": int(np.atleast_1d(iterations)[0]), "wall_seconds": float(seconds),
                          "max_constraint_error": tr.max_constraint_error})
    dyn, sta = runs["dynamic"][1], runs["static"][1]
    sta["static_cost"] = float(static.cost[0])
    sta["static_penetration_depth"] = float(max(0.0, -static.min_signed_distance[0]))
    result = {
        **dyn, "mode": "grasp", "static": sta, "object": spec,
        "grasp_weight": {"intervals": [list(x) for x in weight.intervals], "points": list(weight.points)},
        "contact_part": {"nodes": int(part.sum()),
                         "s": [float(p0.s[part].min()), float(p0.s[part].max())] if part.any() else None},
        "observations": {"total_J_dynamic_at_most_static_hold": dyn["total_J"] <= sta["total_J"],
                         "contact_part_on_object_within_1e-2": (dyn["contact_error_final"] or 0.0) <= 1e-2},
        "nodes": objective.nodes, "discretization": p0.discretization, "tau": tau, "obstacle_tau": tau,
        "obstacle_friction": args.obstacle_friction, "control_dt": objective.control_dt,
        "control_samples": int(objective.control_times.size), "internal_dt": objective.step,
        "weights": {"distance": weights.distance, "control": weights.control, "kinetic": weights.kinetic,
                    "grasp": weights.grasp},
        "method": res.method, "converged": _per_arm(res.converged), "stationarity": _per_arm(res.stationarity),
        "gtol": res.gtol, "stop_reason": res.reason, "gradient_evaluations": res.gradients,
        "line_search_rollouts": res.forwards, "segment_intervals": objective.segment_intervals,
        "optimizer_log": res.log,
        "inputs": {"preset": None if args.config else args.preset, "config": str(args.config) if args.config else None,
                   "T": T, "dt": dt, "tau": tau, "max_iterations": max_iterations, "gtol": gtol, "ftol": args.ftol,
                   "method": method},
    }
    ts, td = runs["static"][0], runs["dynamic"][0]
    arrays = {"s": p0.s, "t": td.t, "control_times": objective.control_times, "u_static": static.u,
              "u_dynamic": res.u, "object_outline": obj.outline()}
    for tag, tr in (("static", ts), ("dynamic", td)):
        for key in ("J_u", "J_v", "tip", "q", "obstacle_energy"):
            arrays[f"{key}_{tag}"] = getattr(tr, key)
    if not args.no_figures:
        from warp_softarm.figures import save_figure
        from warp_softarm.figures_control import plot_grasp_shapes

        fig = plot_grasp_shapes(obj.outline(), {"static hold $u^s$": ts.q[-1, 0], "dynamic $u^d$": td.q[-1, 0]},
                                static.q[0])
        result["figures"] = [str(save_figure(fig, args.out / "grasp_shapes.png"))]
    if not args.no_recording:
        from warp_softarm.commands._recording import record_trajectories

        result["recording"] = str(record_trajectories(args.out, {"static": ts, "dynamic": td}, params=p0,
                                                      outline=obj.outline()))
    return result, arrays


def run(args, timer):
    from warp_softarm.runtime import quiet_warp

    wp = quiet_warp()
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.optimize import GTOL, MAX_ITERATIONS, NEAR_TARGET, compare_static_dynamic
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.statics.reach import solve_reach

    params, targets, T, dt, tau, weights = _setup(args)
    problem = _grasp_problem(args)
    integrator = args.integrator or "explicit"
    if problem is not None and integrator != "explicit":
        raise InputError("--integrator", integrator, "dynamic grasping (an obstacle) is in the explicit integrator only")
    from warp_softarm.commands.simulate import rtol_flag

    rtol = None if args.rtol is None else rtol_flag(args.rtol, integrator)
    from warp_softarm.dynamics.integrator import check_scheme

    scheme = check_scheme(args.scheme if args.scheme is not None else _config_scheme(args), integrator,
                          "--scheme" if args.scheme is not None else "scheme")
    if problem is not None:
        return _run_grasp(args, timer, problem, params, targets, T, dt, tau, weights)
    # compile (or load from the kernel cache) outside the timed region
    p0 = params[0]
    warm = DynamicObjective(p0, targets[:1], T=dt, dt=dt, tau=tau, substeps=1, integrator=integrator, rtol=rtol,
                            scheme=scheme)
    warm.gradient(warm.constant_control(np.zeros(p0.nodes + 1)))
    simulate(p0, np.zeros(p0.nodes + 1), T=dt, dt=dt, substeps=1, device=args.device, integrator=integrator,
             rtol=rtol, scheme=scheme, estimator=None if rtol is None else "doubling")
    solve_reach(p0, targets[:1], tau=tau, max_iterations=0, n_starts=1, device=args.device)
    substeps = args.substeps
    max_iterations = MAX_ITERATIONS if args.max_iterations is None else args.max_iterations
    gtol = GTOL if args.gtol is None else args.gtol
    with timer:
        cmp = compare_static_dynamic(params if len(params) > 1 else params[0], targets, T=T, dt=dt, tau=tau,
                                     control_dt=args.control_dt, weights=weights, method=args.method or "lbfgs",
                                     max_iterations=max_iterations, gtol=gtol, ftol=args.ftol or 0.0,
                                     segment_intervals=args.segment_intervals, substeps=substeps,
                                     device=args.device, callback=_progress, integrator=integrator,
                                     transcription=args.transcription, intervals=args.intervals, rtol=rtol,
                                     scheme=scheme)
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
        **dyn, "static": sta, "observations": obs, "integrator": obj.integrator,
        **({} if obj.scheme is None else {"scheme": obj.scheme, "adjoint": obj.adjoint}),
        "nodes": obj.nodes, "discretization": p0.discretization, "tau": tau, "target": _per_arm(tgt), "control_dt": obj.control_dt,
        "control_samples": int(obj.control_times.size), "internal_dt": obj.step,
        "weights": {"distance": obj.weights.distance, "control": obj.weights.control, "kinetic": obj.weights.kinetic},
        "method": res.method, "converged": _per_arm(res.converged), "stationarity": _per_arm(res.stationarity),
        "transcription": res.transcription, "intervals": res.intervals,
        "max_gap": _per_arm(res.max_gap if res.max_gap is not None else np.zeros(len(res))),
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
    if rtol is not None:
        # the adaptive steps of u^d's simulation (summed over the arms), as softarm simulate reports them
        result.update({"rtol": rtol, "adjoint": obj.adjoint,
                       **{k: td.stable_step[k] for k in ("accepted_steps", "rejected_steps", "min_step", "max_step")}})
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
