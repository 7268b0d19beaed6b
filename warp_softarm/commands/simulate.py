"""``softarm simulate --config FILE.toml --out DIR``: simulate the dynamics of a batch.

Writes result.json (integrator, T, dt, substeps, internal_dt, stable_step, batch, tip_final, int_Jq, int_Ju,
Jv_final, total_J, max_constraint_error, max_link_error; per-arm lists when B > 1; with ``--rtol`` / the
config's ``rtol`` also rtol, accepted_steps, rejected_steps, min_step, max_step: the adaptive implicit
steps, summed over the arms, the smallest and largest accepted), arrays.npz
(s, t, q, qdot, tip, sigma, J_q, J_u, J_v, total_energy) and the figures snapshots.png and
energies.png (first arm). Ctrl-C keeps the frames finished so far (result.json says
``interrupted``) and exits 130.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, required=True, help="simulation config (TOML, docs/conventions.md section 4)")
    parser.add_argument("--precision", choices=("float32", "float64"), default=None,
                        help="override the config's precision (default float64)")
    parser.add_argument("--integrator", default=None,
                        help="time integrator (checked against dynamics.integrator.INTEGRATORS): explicit (RATTLE, step set by stability; the default) or implicit "
                             "(midpoint-force RATTLE, step set by accuracy; docs/dynamics.md)")
    parser.add_argument("--substeps", type=int, default=None,
                        help="internal steps per output interval (default: from the integrator's step rule)")
    parser.add_argument("--rtol", nargs="?", const="default", default=None, metavar="RTOL",
                        help="adaptive implicit steps (--integrator implicit): each step's local error estimate at most "
                             "RTOL times the arm's length, steps halved down to dt/substeps/2^10 where needed "
                             "(docs/dynamics.md); --rtol alone: the measured default "
                             "(dynamics.implicit.DEFAULT_RTOL); default: the config's rtol, else the fixed step")
    parser.add_argument("--scheme", default=None,
                        help="the implicit step's scheme (--integrator implicit; checked against "
                             "dynamics.implicit.SCHEMES): midpoint (the default) or energy (energy-consistent: its "
                             "energy never rises without friction; runs issue 23's N >= 200 cases at h = dt where the "
                             "midpoint rule stops; docs/dynamics.md); default: the config's scheme")
    parser.add_argument("--record-every", type=int, default=None, help="store every k-th output frame")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def rtol_flag(value: str, integrator: str) -> float:
    """``--rtol [RTOL]``'s value ("default": dynamics.implicit.DEFAULT_RTOL); an InputError naming
    --rtol where it is not a positive number or the integrator is not the implicit one."""
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL
    from warp_softarm.dynamics.integrator import check_rtol
    from warp_softarm.errors import InputError

    if value == "default":
        rtol = DEFAULT_RTOL
    else:
        try:
            rtol = float(value)
        except ValueError:
            raise InputError("--rtol", value, "expected a positive number") from None
    return check_rtol(rtol, integrator, "--rtol")


def _per_arm(x):
    x = np.asarray(x)
    return x[0].tolist() if x.shape[0] == 1 else x.tolist()


def run(args, timer):
    from warp_softarm.runtime import quiet_warp

    wp = quiet_warp()
    from warp_softarm.config import load_config, setup_from_config
    from warp_softarm.errors import InputError
    from warp_softarm.dynamics.integrator import check_scheme, simulate

    setup = setup_from_config(load_config(args.config), discretization=args.discretization, integrator=args.integrator)
    precision = args.precision or setup.precision
    substeps = args.substeps if args.substeps is not None else setup.substeps
    record_every = args.record_every if args.record_every is not None else setup.record_every
    for name, v in (("--substeps", substeps), ("--record-every", record_every)):
        if v is not None and v < 1:
            raise InputError(name, v, "must be >= 1")
    rtol = setup.rtol if args.rtol is None else rtol_flag(args.rtol, setup.integrator)
    scheme = setup.scheme if args.scheme is None else check_scheme(args.scheme, setup.integrator, "--scheme")
    kwargs = dict(T=setup.T, dt=setup.dt, targets=setup.targets, initial_kappa=setup.initial_kappa,
                  precision=precision, device=args.device, substeps=substeps, record_every=record_every,
                  integrator=setup.integrator, rtol=rtol, scheme=scheme)
    # compile (or load from the kernel cache) outside the timed region
    simulate(setup.params[0], np.zeros(setup.params[0].nodes + 1), T=setup.dt, dt=setup.dt, substeps=1,
             precision=precision, device=args.device, integrator=setup.integrator, rtol=rtol, scheme=scheme)
    with timer:
        traj = simulate(setup.params, setup.control, progress=not args.no_progress, **kwargs)
    integ = traj.integrals(setup.tau)
    result = {
        "discretization": setup.params[0].discretization, "integrator": setup.integrator, "T": setup.T, "dt": setup.dt, "substeps": traj.substeps, "internal_dt": traj.internal_dt,
        "stable_step": traj.stable_step, "batch": traj.batch, "nodes": traj.nodes, "precision": traj.precision,
        "record_every": traj.record_every, "tau": setup.tau,
        "tip_final": _per_arm(traj.tip[-1]),
        "int_Jq": _per_arm(integ["int_Jq"]), "int_Ju": _per_arm(integ["int_Ju"]),
        "Jv_final": _per_arm(integ["Jv_final"]), "total_J": _per_arm(integ["total_J"]),
        "max_constraint_error": traj.max_constraint_error,
        "max_link_error": float(np.max(traj.link_error)),
        "interrupted": traj.interrupted, "t_final": float(traj.t[-1]),
        "config": str(args.config), "inputs": setup.echo,
    }
    if scheme is not None:
        result["scheme"] = scheme
    if rtol is not None:
        result.update({key: traj.stable_step[key] for key in ("rtol", "estimator", "accepted_steps", "rejected_steps", "min_step",
                                                                "max_step")})
    arrays = {"s": setup.params[0].s, **traj.arrays()}
    if not args.no_figures and traj.t.size > 1:
        from warp_softarm.figures import save_figure, trajectory_figures

        figures = trajectory_figures(traj, target=setup.targets[0])
        result["figures"] = [str(save_figure(fig, args.out / f"{name}.png")) for name, fig in figures.items()]
    if not args.no_recording and traj.t.size > 1:
        from warp_softarm.commands._recording import record_trajectories

        result["recording"] = str(record_trajectories(args.out, {"simulate": traj}, params=setup.params[0],
                                                      target=setup.targets))
    if traj.interrupted:
        from warp_softarm.results import write_results

        write_results(args.out, {**result, "compute_seconds": timer.compute_seconds}, arrays)
        raise KeyboardInterrupt
    return result, arrays
