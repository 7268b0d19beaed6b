"""``softarm mpc --config FILE.toml --out DIR``: closed-loop model predictive control (receding
horizon) against a disturbed plant, beside the open-loop optimum under the same disturbances.

The config has the model keys of ``softarm control``'s config (preset, nodes, T, dt, tau, target,
[params]; its [control] u is not used: the plans start from the static optimal control) plus

    [mpc]            horizon, replan_interval, iterations (per plan, >= 1), control_dt,
                     open_loop_iterations, method ("lbfgs" | "newton" | "pg"), start ("rest" | "hold"),
                     plan_nodes (links of the planning arm, 4..nodes; default min(20, nodes))
    [disturbance]    target_motion = {by = [dx, dy], t = [t0, t1]}
                     impulse = {t = t_i, s = [s_a, s_b], dv = [vx, vy]}
                     load = {t = [t0, t1], s = [s_a, s_b], force = [fx, fy]}
                     eps_scale, mu_scale, rho_scale (numbers)

Every [disturbance] key takes one value (all scenarios) or a list, one item per scenario (lists
of equal length B; ``{}`` is "none" in a list of tables); the B scenarios run as one batch. The
library is warp_softarm.control.mpc (the model, plant and disturbances are documented there).

Writes result.json (for the closed loop int_Jq, int_Ju, Jv_final, total_J, the integrated and
final tip-target distance; the same under "open_loop"; replan_seconds (median) and
replan_seconds_max, real_time_factor (T / wall seconds of the closed loop: plans + plants, not the
open-loop baseline), plan_nodes, plan_integrator ("explicit" unless --integrator), plan_iterations
(per plan, the setting), plan_iterations_done (per plan and scenario); per-scenario lists when
B > 1), arrays.npz (batch-first: tracking_error_closed/_open (B, F), effort_closed/_open (B, F) = int u^2 ds of the applied control, tip_*, target,
u_closed (B, F, N+1) at the frames, u_open (B, M, N+1), plan_times, replan_seconds), the figure
mpc_tracking.png and recording.rrd (the plans, the closed- and open-loop arms, the moving target).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.config import vec2_field

MPC_KEYS = ("horizon", "replan_interval", "iterations", "control_dt", "open_loop_iterations", "method", "start",
            "plan_nodes")
DISTURBANCE_KEYS = ("target_motion", "impulse", "load", "eps_scale", "mu_scale", "rho_scale")
_SPEC_KEYS = {"target_motion": ("by", "t"), "impulse": ("t", "s", "dv"), "load": ("t", "s", "force")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True,
                        help="TOML config: the model keys of softarm control plus [mpc] and [disturbance] "
                             "(docs/control.md, 'Model predictive control')")
    parser.add_argument("--T", type=float, default=None, help="override the config's T")
    parser.add_argument("--nodes", type=int, default=None, help="override the config's nodes")
    parser.add_argument("--horizon", type=float, default=None, help="override mpc.horizon")
    parser.add_argument("--replan-interval", type=float, default=None, help="override mpc.replan_interval")
    parser.add_argument("--iterations", type=int, default=None, help="override mpc.iterations (L-BFGS per plan, >= 1)")
    parser.add_argument("--plan-nodes", type=int, default=None,
                        help="override mpc.plan_nodes: links of the planning arm (4 <= plan_nodes <= nodes; "
                             "default min(PLAN_NODES = 20, nodes))")
    parser.add_argument("--integrator", choices=("explicit", "implicit"), default=None,
                        help="the plans' model: explicit (RATTLE, default) or implicit (midpoint-force RATTLE, its "
                             "adjoint control/kernels/implicit_adjoint.py); overrides the config key; the plants "
                             "stay explicit")
    parser.add_argument("--rtol", nargs="?", const="default", default=None, metavar="RTOL",
                        help="the implicit plans' adaptive steps (--integrator implicit; their gradient: the fused adjoint through "
                             "each rollout's accepted steps, docs/dynamics.md); --rtol alone: "
                             "dynamics.implicit.DEFAULT_RTOL; default: the config's rtol, else the fixed step")
    parser.add_argument("--open-loop-iterations", type=int, default=None,
                        help="override mpc.open_loop_iterations (default: iterations x plans)")


# ------------------------------------------------------------------------------------ config
def _num(value, field):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(field, value, "expected a finite number")
    return float(value)


def _range(value, field, lo=None, hi=None):
    a, b = vec2_field(value, field)
    if b < a or (lo is not None and a < lo) or (hi is not None and b > hi):
        raise InputError(field, value, f"expected [a, b] with {lo if lo is not None else '-inf'} <= a <= b"
                                       f" <= {hi if hi is not None else 'inf'}")
    return (a, b)


def _on_grid(t, dt, field):
    n = round(t / dt)
    if abs(n * dt - t) > 1e-9 * max(dt, abs(t)):
        raise InputError(field, t, f"must be an output time (a multiple of dt = {dt:g})")
    return n * dt


def _spec(kind, value, field, T, dt):
    """One disturbance table -> its dataclass (None for {})."""
    from warp_softarm.control.mpc import Impulse, Load, TargetMotion

    if not isinstance(value, dict):
        raise InputError(field, value, "expected a table, e.g. " + {
            "target_motion": "{by = [0.1, 0.0], t = [0.1, 0.4]}",
            "impulse": "{t = 0.2, s = [0.5, 1.0], dv = [0.5, 0.0]}",
            "load": "{t = [0.2, 0.4], s = [0.8, 1.0], force = [0.0, -0.05]}"}[kind] + " ({} for none)")
    if not value:
        return None
    for key in value:
        if key not in _SPEC_KEYS[kind]:
            raise InputError(f"{field}.{key}", value[key], f"unknown key (allowed: {', '.join(_SPEC_KEYS[kind])})")
    for key in _SPEC_KEYS[kind]:
        if key not in value:
            raise InputError(f"{field}.{key}", None, "missing")
    if kind == "target_motion":
        t0, t1 = _range(value["t"], f"{field}.t", 0.0, None)
        return TargetMotion(vec2_field(value["by"], f"{field}.by"), t0, t1)
    s = _range(value["s"], f"{field}.s", 0.0, 1.0)
    if kind == "impulse":
        t = _num(value["t"], f"{field}.t")
        if t < 0:  # at or after T it does not happen (a run shortened with --T keeps its config)
            raise InputError(f"{field}.t", t, "must be >= 0")
        return Impulse(_on_grid(t, dt, f"{field}.t"), s, vec2_field(value["dv"], f"{field}.dv"))
    t0, t1 = _range(value["t"], f"{field}.t", 0.0, None)
    return Load((_on_grid(t0, dt, f"{field}.t[0]"), _on_grid(t1, dt, f"{field}.t[1]")), s,
                vec2_field(value["force"], f"{field}.force"))


def scenarios_from_table(table, *, T: float, dt: float, batch: int = 1) -> list:
    """The [disturbance] table -> B Scenarios (B: the common length of its lists, or ``batch``)."""
    from warp_softarm.control.mpc import Scenario

    if not isinstance(table, dict):
        raise InputError("disturbance", table, "expected a table")
    for key in table:
        if key not in DISTURBANCE_KEYS:
            raise InputError(f"disturbance.{key}", table[key],
                             f"unknown disturbance kind (allowed: {', '.join(DISTURBANCE_KEYS)})")
    lengths = {k: len(v) for k, v in table.items() if isinstance(v, list)}
    sizes = set(lengths.values()) | ({batch} if batch > 1 else set())
    if len(sizes) > 1:
        raise InputError("disturbance", lengths, f"per-scenario lists must have one length (config batch {batch})")
    if 0 in sizes:
        raise InputError("disturbance", lengths, "empty list")
    B = sizes.pop() if sizes else 1
    rows = []
    for b in range(B):
        kw = {}
        for key, value in table.items():
            item = value[b] if isinstance(value, list) else value
            field = f"disturbance.{key}" + (f"[{b}]" if isinstance(value, list) else "")
            if key.endswith("_scale"):
                v = _num(item, field)
                if v <= 0:
                    raise InputError(field, item, "must be > 0")
                kw[key] = v
            else:
                kw[key] = _spec(key, item, field, T, dt)
        rows.append(Scenario(**kw))
    return rows


def _describe(sc) -> dict:
    import dataclasses

    out = {}
    for f in dataclasses.fields(sc):
        v = getattr(sc, f.name)
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


def _setup(args):
    from warp_softarm.config import load_config, setup_from_config
    from warp_softarm.control.mpc import MPCSettings

    cfg = dict(load_config(args.config))
    mpc_tab = cfg.pop("mpc", {})
    dist_tab = cfg.pop("disturbance", {})
    if not isinstance(mpc_tab, dict):
        raise InputError("mpc", mpc_tab, "expected a table")
    for key in mpc_tab:
        if key not in MPC_KEYS:
            raise InputError(f"mpc.{key}", mpc_tab[key], f"unknown key (allowed: {', '.join(MPC_KEYS)})")
    for flag, value in (("--T", args.T), ("--horizon", args.horizon), ("--replan-interval", args.replan_interval)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(flag, value, "must be a finite number > 0")
    for flag, value, least in (("--nodes", args.nodes, 3), ("--iterations", args.iterations, 1),
                               ("--open-loop-iterations", args.open_loop_iterations, 0), ("--plan-nodes", args.plan_nodes, 4)):
        if value is not None and value < least:
            raise InputError(flag, value, f"must be >= {least}")
    if args.T is not None:
        cfg["T"] = args.T
    if args.nodes is not None:
        cfg["nodes"] = args.nodes
    setup = setup_from_config(cfg, discretization=args.discretization, integrator=args.integrator)
    if setup.initial_kappa is not None:
        raise InputError("initial.kappa", "...", "softarm mpc starts from rest (mpc.start = 'rest' or 'hold')")
    if setup.scheme not in (None, "midpoint"):
        raise InputError("scheme", setup.scheme, "softarm mpc plans with the midpoint rule's adjoints; the "
                         "energy-consistent scheme is softarm simulate's")
    overrides = {"horizon": args.horizon, "replan_interval": args.replan_interval, "iterations": args.iterations,
                 "open_loop_iterations": args.open_loop_iterations, "plan_nodes": args.plan_nodes}
    values = {k: mpc_tab[k] for k in MPC_KEYS if k in mpc_tab and k != "start"}
    values.update({k: v for k, v in overrides.items() if v is not None})
    from warp_softarm.control.mpc import STARTS

    start = mpc_tab.get("start", "rest")
    if start not in STARTS:
        raise InputError("mpc.start", start, f"expected one of {', '.join(map(repr, STARTS))}")
    settings = MPCSettings(**values)
    if args.plan_nodes is not None and args.plan_nodes > setup.params[0].nodes:
        raise InputError("--plan-nodes", args.plan_nodes, f"must be <= nodes = {setup.params[0].nodes}")
    st = settings.resolved(setup.T, setup.dt, "mpc.", nodes=setup.params[0].nodes)
    scenarios = scenarios_from_table(dist_tab, T=setup.T, dt=setup.dt, batch=setup.batch)
    return setup, settings, st, start, scenarios


def _per(x):
    x = np.asarray(x)
    return x[0].tolist() if x.shape[0] == 1 else x.tolist()


def _summary(run, parts) -> dict:
    err = run.tracking_error
    return {"int_Jq": _per(parts.int_Jq), "int_Ju": _per(parts.int_Ju), "Jv_final": _per(parts.Jv_final),
            "total_J": _per(parts.total_J), "int_tracking_error": _per(run.integrated_distance()),
            "tracking_error_final": _per(err[-1]), "max_tracking_error": _per(err.max(axis=0)),
            "tip_final": _per(run.tip[-1]), "max_constraint_error": run.max_constraint_error}


def _progress(row):
    from warp_softarm.commands._progress import batch_size, counts, values

    J = row["predicted_J"]
    print(f"softarm mpc: plan {row['k'] + 1}/{row['plans']} at t = {row['t']:.4g}{batch_size(J, 'scenario')}: "
          f"{row['seconds']:.3g} s, {values('predicted J', J)}, {counts('iterations', row['iterations'])}",
          file=sys.stderr, flush=True)


def _record(out: Path, res, params, targets0) -> Path:
    from warp_softarm.commands._recording import MAX_ARMS, _stride
    from warp_softarm.recording import open_recorder

    path = Path(out) / "recording.rrd"
    arms = min(res.closed.q.shape[1], MAX_ARMS)
    with open_recorder(path, application_id="warp_softarm") as rec:
        for name, run in (("closed_loop", res.closed), ("open_loop", res.open)):
            rec.log_trajectory(name, t=run.t, q=run.q[:, :arms], tip=run.tip[:, :arms], controlled=params.controlled,
                               s=params.s, energies={k: getattr(run, k)[:, :arms] for k in ("J_q", "J_u", "J_v")},
                               target=targets0[:arms], stride=_stride(run.t.size))
        # the target q*(t) as a moving point (a one-point "arm" whose tip trace is its path)
        tgt = res.closed.target[:, :arms]
        rec.log_trajectory("target", t=res.closed.t, q=np.stack([tgt, tgt], axis=2), tip=tgt,
                           stride=_stride(res.closed.t.size))
        # every plan: the model's prediction over its horizon, from the state measured at t_k
        pp = res.plan_params[0] if res.plan_params else params  # the planning arm
        for k, plan in enumerate(res.plans):
            if plan.predicted is None:
                continue
            pred = plan.predicted
            rec.log_trajectory(f"plans/plan_{k:03d}", t=pred["t"], q=pred["q"][:, :arms], tip=pred["tip"][:, :arms],
                               controlled=pp.controlled, s=pp.s)
    return path


def run(args, timer):
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.control.adjoint import Weights
    from warp_softarm.control.mpc import Impulse, MPCSettings, Scenario, run_mpc

    setup, settings, st, start, scenarios = _setup(args)
    params = setup.params
    B = max(len(scenarios), setup.batch)
    if len(scenarios) == 1 and B > 1:
        scenarios = scenarios * B
    targets0 = np.broadcast_to(setup.targets, (B, 2)).copy()
    from warp_softarm.commands.simulate import rtol_flag

    rtol = setup.rtol if args.rtol is None else rtol_flag(args.rtol, setup.integrator)
    p0 = params[0]
    model = params if len(params) > 1 else p0
    # compile (or load from the kernel cache) outside the timed region: the same batch, two output
    # intervals, one plan per interval, a kick that exercises the velocity projection
    dt = setup.dt
    warm = [Scenario(impulse=Impulse(0.0, (1.0, 1.0), (1e-9, 0.0)))] * B
    run_mpc(model, warm, targets=targets0, T=2 * dt, dt=dt, tau=setup.tau,
            settings=MPCSettings(horizon=dt, replan_interval=dt, iterations=1, control_dt=dt, open_loop_iterations=1),
            substeps=setup.substeps, device=args.device, start="rest", integrator=setup.integrator, rtol=rtol)
    with timer:
        res = run_mpc(model, scenarios, targets=targets0, T=setup.T, dt=dt, tau=setup.tau, settings=settings,
                      substeps=setup.substeps, start=start, device=args.device, callback=_progress,
                      record_plans=not args.no_recording, settings_prefix="mpc.", integrator=setup.integrator,
                      rtol=rtol)
    st = res.settings
    weights = Weights.paper(setup.tau)
    ol = res.open_result
    closed, opened = res.closed, res.open
    result = {
        **_summary(closed, res.closed_parts),
        # the optimizer's report has one row per distinct initial target (scenarios share it)
        "open_loop": {**_summary(opened, res.open_parts), "iterations": ol.iterations.tolist(),
                      "stop_reason": ol.reason, "converged": ol.converged.tolist(),
                      "stationarity": ol.stationarity.tolist(), "model_total_J": ol.parts.total_J.tolist()},
        "tracking_ratio_open_over_closed": _per(opened.integrated_distance() / np.maximum(closed.integrated_distance(),
                                                                                           1e-300)),
        "replan_seconds": res.median_replan_seconds, "replan_seconds_max": float(np.max(res.replan_seconds)),
        "real_time_factor": res.real_time_factor, "closed_loop_seconds": res.closed_loop_seconds,
        "closed_loop_cpu_seconds": res.closed_loop_cpu_seconds,
        "replan_cpu_seconds": float(np.median(res.replan_cpu_seconds)),
        "plans": len(res.plans), "plan_nodes": res.plan_nodes, "plan_integrator": res.plan_integrator,
        "plan_rtol": res.plan_rtol,
        "plan_iterations": st.iterations, "plan_substeps": res.substeps,
        "plan_iterations_done": [p.iterations.tolist() for p in res.plans],
        "mpc": {"horizon": st.horizon, "replan_interval": st.replan_interval, "iterations": st.iterations,
                "control_dt": st.control_dt, "open_loop_iterations": st.open_loop_iterations, "method": st.method,
                "start": start, "plan_nodes": st.plan_nodes},
        "scenarios": [_describe(sc) for sc in scenarios],
        "T": setup.T, "dt": dt, "substeps": res.substeps, "batch": B, "nodes": p0.nodes, "integrator": setup.integrator,
        "discretization": p0.discretization, "tau": setup.tau, "target": _per(targets0),
        "weights": {"distance": weights.distance, "control": weights.control, "kinetic": weights.kinetic},
        "inputs": {"config": str(args.config), "T": args.T, "nodes": args.nodes, "horizon": args.horizon,
                   "replan_interval": args.replan_interval, "iterations": args.iterations,
                   "open_loop_iterations": args.open_loop_iterations, "plan_nodes": args.plan_nodes},
    }

    def bf(x):  # frames-first (F, B, ...) -> batch-first (B, F, ...)
        return np.moveaxis(np.asarray(x), 0, 1)

    arrays = {"s": p0.s, "t": closed.t, "target": bf(closed.target),
              "tracking_error_closed": bf(closed.tracking_error), "tracking_error_open": bf(opened.tracking_error),
              "effort_closed": bf(closed.J_u), "effort_open": bf(opened.J_u),
              "J_v_closed": bf(closed.J_v), "J_v_open": bf(opened.J_v),
              "tip_closed": bf(closed.tip), "tip_open": bf(opened.tip),
              "u_closed": res.applied_control(), "u_open": res.open_u, "control_times_open": res.open_control_times,
              "plan_times": np.array([p.t for p in res.plans]), "replan_seconds": res.replan_seconds}
    if not args.no_figures:
        from warp_softarm.figures import save_figure
        from warp_softarm.figures_mpc import plot_mpc

        fig = plot_mpc(closed.t, arrays["tracking_error_closed"], arrays["tracking_error_open"],
                       arrays["effort_closed"], arrays["effort_open"],
                       labels=[f"{b}: {sc.label()}" for b, sc in enumerate(scenarios)])
        result["figures"] = [str(save_figure(fig, args.out / "mpc_tracking.png"))]
    if not args.no_recording:
        result["recording"] = str(_record(args.out, res, p0, targets0))
    return result, arrays
