"""Adaptive implicit steps (issue 23, item 4) on issue 23's failing N = 200 cases; prints a table.

Paper profiles, N = 200, T = 2, dt = 1e-3, float64, one arm (one arm per thread: what ``simulate``
runs at B = 1), controls as a config gives them (``softarm simulate``: expressions tabulated on the
output grid, linear in t between):

- ``0.6*sin(2*pi*t/1.5)*(1-s**2)``, no deactivated region;
- ``0.9*sin(pi*t)``, no deactivated region;
- paper Test 2: u = 0.25 switched on at t = 0, I = [0.35, 0.65] deactivated.

For each: the explicit integrator (RATTLE at its stability step; the reference; and at half that
step, whose deviation estimates the reference's own time error: it is first order with friction), the implicit
integrator at the fixed step h = dt (where it stops), and the adaptive implicit step at each
``--rtol``: whether it runs to T (or where it stops, and why), the tip's largest deviation from
the explicit run over the frames both reached, accepted and rejected steps, the smallest and
largest accepted step, CPU seconds of the process (compile excluded: each configuration runs
once on a short horizon first) and the CPU time against the explicit run's. Also the implicit
integrator at fixed steps dt/k (``--fixed-substeps``, docs/dynamics.md: where it passes these
cases), the alternative to adaptive steps.

    .venv/bin/python benchmarks/bench_implicit_adaptive.py [--rtol 1e-3 1e-4 1e-5 1e-6] [--T 2] [--nodes 200] [--no-half]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

CASES = (
    ("0.6 sin(2 pi t/1.5)(1 - s^2)", {"control": {"u": "0.6*sin(2*pi*t/1.5)*(1-s**2)"}}),
    ("0.9 sin(pi t)", {"control": {"u": "0.9*sin(pi*t)"}}),
    ("Test 2 (0.25, I = [0.35, 0.65])", {"params": {"deactivate": [[0.35, 0.65]]}, "control": {"u": "0.25"}}),
)


def _run(setup, T, **kwargs):
    """(trajectory or None, CPU seconds of this process, error message or None): simulate up to T,
    compile excluded (Warp's CPU backend runs a launch on the calling thread, so the process's CPU
    time is the integration's, unlike the wall time on a shared machine)."""
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.errors import SimulationDiverged

    simulate(setup.params, 0.0, T=setup.dt, dt=setup.dt, **kwargs)    # compile / load the kernels
    t0 = time.process_time()
    try:
        traj = simulate(setup.params, setup.control, T=T, dt=setup.dt, **kwargs)
        return traj, time.process_time() - t0, None
    except SimulationDiverged as exc:
        return None, time.process_time() - t0, str(exc)


def _stop_time(message: str) -> str:
    import re

    m = re.search(r"t = ([0-9.e+-]+)", message)
    return f"stops at t = {float(m.group(1)):.3f}" if m else "stops"


def _partial(setup, T, stop_message, **kwargs):
    """The frames up to the last whole 0.01 s before a stop (to compare the part that ran)."""
    import re

    m = re.search(r"t = ([0-9.e+-]+)", stop_message)
    t_stop = float(m.group(1)) if m else 0.0
    T_part = np.floor(t_stop / 0.01) * 0.01
    if T_part < setup.dt:
        return None
    traj, _, err = _run(setup, T_part, **kwargs)
    return traj if err is None else None


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtol", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5, 1e-6])
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--nodes", type=int, default=200)
    ap.add_argument("--no-half", action="store_true", help="skip the explicit run at half its step")
    ap.add_argument("--fixed-substeps", type=int, nargs="*", default=[8, 16, 32],
                    help="implicit runs at fixed h = dt/k")
    ap.add_argument("--schemes", nargs="+", default=["midpoint", "energy"],
                    help="the implicit step's schemes (dynamics/implicit.py)")
    ap.add_argument("--estimators", nargs="+", default=["doubling", "local"],
                    help="the adaptive steps' error estimates (implicit_step.ESTIMATORS)")
    args = ap.parse_args(argv)

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.config import setup_from_config

    print(f"N = {args.nodes}, T = {args.T}, dt = 1e-3, float64, B = 1 (CPU s, compile excluded)\n")
    print("| case | integrator | rtol | result | max tip dev vs explicit | accepted | rejected | min step | "
          "max step | CPU s | vs explicit |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, cfg in CASES:
        setup = setup_from_config({"nodes": args.nodes, "T": args.T, "dt": 1e-3, **cfg})
        ex, t_ex, err = _run(setup, args.T)
        if err is not None:
            print(f"| {name} | explicit | - | {_stop_time(err)} | | | | | | {t_ex:.1f} | |")
            continue
        print(f"| {name} | explicit | - | runs | (reference) | {args.T / ex.internal_dt:.0f} | 0 | "
              f"{ex.internal_dt:.3g} | {ex.internal_dt:.3g} | {t_ex:.1f} | 1 |", flush=True)
        if not args.no_half:
            # the reference's own time error: the explicit integrator at half its step
            half, t_half, err = _run(setup, args.T, substeps=2 * ex.substeps)
            if err is None:
                d = np.linalg.norm(half.tip[:, 0] - ex.tip[:, 0], axis=1)
                print(f"| {name} | explicit, h/2 | - | runs | {d.max():.2e} (t = {half.t[d.argmax()]:.3f}) | "
                      f"{args.T / half.internal_dt:.0f} | 0 | {half.internal_dt:.3g} | {half.internal_dt:.3g} | "
                      f"{t_half:.1f} | {t_half / t_ex:.2f} |", flush=True)
        runs = [(sc, None, 1, None) for sc in args.schemes] + [(sc, None, k, None) for sc in args.schemes
                                                                for k in args.fixed_substeps]
        runs += [(sc, r, 1, es) for sc in args.schemes for es in args.estimators for r in args.rtol]
        for scheme, rtol, k, estimator in runs:
            traj, wall, err = _run(setup, args.T, integrator="implicit", rtol=rtol, substeps=k, scheme=scheme,
                                   estimator=estimator)
            label = (f"fixed h = dt/{k}" if k > 1 else "fixed h = dt") if rtol is None else f"{rtol:.0e} {estimator}"
            part = traj
            if err is not None:
                part = _partial(setup, args.T, err, integrator="implicit", rtol=rtol, substeps=k, scheme=scheme,
                                estimator=estimator)
            dev = ""
            if part is not None:
                F = part.t.size
                d = np.linalg.norm(part.tip[:, 0] - ex.tip[:F, 0], axis=1)
                dev = f"{d.max():.2e} (t = {part.t[d.argmax()]:.3f})"
                if err is not None:
                    dev += f" to t = {part.t[-1]:.2f}"
            result = "runs" if err is None else _stop_time(err)
            if err is not None and "error estimate" in err:
                result += " (error above rtol at the floor)"
            elif err is not None and rtol is not None:
                result += " (Newton at the floor)"
            src = traj if traj is not None else part
            if rtol is None or src is None:
                acc = rej = hmin = hmax = ""
                if rtol is None and src is not None:
                    acc, rej, hmin, hmax = f"{src.t[-1] / src.internal_dt:.0f}", "", f"{src.internal_dt:.3g}", \
                        f"{src.internal_dt:.3g}"
            else:
                s = src.stable_step
                acc, rej = s["accepted_steps"], s["rejected_steps"]
                hmin, hmax = f"{s['min_step']:.3g}", f"{s['max_step']:.3g}"
            print(f"| {name} | implicit, {scheme} | {label} | {result} | {dev} | {acc} | {rej} | {hmin} | {hmax} | "
                  f"{wall:.1f} | {wall / t_ex:.2f} |", flush=True)


if __name__ == "__main__":
    main()
