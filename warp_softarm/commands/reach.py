"""``softarm reach``: static optimal reachability (paper Sec. 3.1, Tests 1-4).

One target (``--target X Y`` or the preset's q*) or a batch (``--targets FILE.csv`` with header
``x,y``) solved in one kernel launch. Writes result.json (docs/conventions.md section 4 fields; for a
batch, summary statistics), arrays.npz (one row per target: u, theta, q, kappa, tip, cost, ...)
and, unless --no-figures, shape.png and curvature.png (first target).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError

REACHED = 1e-3  # |tip - target| counted as reached in batch statistics (0.1% of the arm length)


def add_shared_static_arguments(parser: argparse.ArgumentParser, default_preset: str) -> None:
    parser.add_argument("--preset", default=default_preset, help="paper test preset")
    parser.add_argument("--nodes", type=int, default=None, help="number of links N (default: the preset's)")
    parser.add_argument("--deactivate", default=None, help='deactivation set I, e.g. "0.35:0.65,0.8"')
    parser.add_argument("--no-curvature-bound", action="store_true", help="drop |u| <= 1 (and nu = 0)")
    parser.add_argument("--tau", type=float, default=None, help="penalty tau (default: the preset's, 1e-4)")
    parser.add_argument("--starts", type=int, default=None, help="starts per instance")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    parser.add_argument("--tol", type=float, default=1e-6, help="KKT residual tolerance")
    parser.add_argument("--max-iterations", type=int, default=300, help="Newton iterations per start")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_shared_static_arguments(parser, "paper-test1")
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--target", type=float, nargs=2, metavar=("X", "Y"), default=None, help="target q*")
    g.add_argument("--targets", type=Path, default=None, help="CSV file with header x,y: one batch")


def read_targets_csv(path: Path) -> np.ndarray:
    """(B, 2) targets from a CSV with header x,y (InputError naming --targets otherwise)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError("--targets", str(path), f"cannot read: {exc.strerror}") from None
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows or [c.strip().lower() for c in rows[0]] != ["x", "y"]:
        raise InputError("--targets", str(path), "first line must be the header x,y")
    out = []
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != 2:
            raise InputError("--targets", f"{path}:{i}", f"expected two values, got {r!r}")
        try:
            x, y = float(r[0]), float(r[1])
        except ValueError:
            raise InputError("--targets", f"{path}:{i}", f"not numbers: {r!r}") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise InputError("--targets", f"{path}:{i}", "targets must be finite")
        out.append((x, y))
    if not out:
        raise InputError("--targets", str(path), "no targets after the header")
    return np.array(out)


def discretization_of(args, config_value=None) -> str:
    """--discretization, else the config's value, else the library default."""
    from warp_softarm.model.params import DEFAULT_DISCRETIZATION, check_discretization

    value = getattr(args, "discretization", None) or config_value or DEFAULT_DISCRETIZATION
    return check_discretization(value, "--discretization" if getattr(args, "discretization", None) else "discretization")


def save_static_figures(out, preset, sol, *, target=None, outline=None) -> list[str]:
    """shape.png and curvature.png of instance 0 of a static solution in ``out``."""
    from warp_softarm.figures import save_figure
    from warp_softarm.figures_static import plot_curvature, plot_shape

    shape = plot_shape(sol.q[0], sol.controlled[0], target=target, outline=outline,
                       title=f"{preset}: q(s), N = {sol.nodes}")
    curvature = plot_curvature(sol.s, sol.kappa[0], sol.omega_bar[0], sol.controlled[0], title=f"{preset}: kappa(s)")
    return [str(save_figure(shape, out / "shape.png")), str(save_figure(curvature, out / "curvature.png"))]


def static_setup(args, kind: str):
    """Preset + overrides -> (preset dict, ArmParams, tau, n_starts); validates the numbers."""
    from warp_softarm.model.params import parse_deactivation
    from warp_softarm.model.presets import get_preset, params_from_preset

    pre = get_preset(args.preset, "--preset")
    if pre["kind"] != kind:
        raise InputError("--preset", args.preset, f"not a {kind} preset")
    if args.nodes is not None and args.nodes < 3:
        raise InputError("--nodes", args.nodes, "need N >= 3")
    overrides = {"nodes": args.nodes, "discretization": discretization_of(args)}
    if args.deactivate is not None:
        overrides["deactivate"] = parse_deactivation(args.deactivate, "--deactivate")
    if args.no_curvature_bound:
        overrides["curvature_bound"] = False
    params = params_from_preset(pre, **overrides)
    tau = pre["tau"] if args.tau is None else args.tau
    if not (np.isfinite(tau) and tau > 0):
        raise InputError("--tau", args.tau, "must be a finite number > 0")
    if args.starts is not None and args.starts < 1:
        raise InputError("--starts", args.starts, "must be >= 1")
    if not (np.isfinite(args.tol) and args.tol > 0):
        raise InputError("--tol", args.tol, "must be > 0")
    if args.max_iterations < 0:
        raise InputError("--max-iterations", args.max_iterations, "must be >= 0")
    return pre, params, float(tau)


def _quiet_warp():
    from warp_softarm.runtime import quiet_warp

    quiet_warp()


def run(args, timer):
    from warp_softarm.statics.reach import solve_reach

    _quiet_warp()
    pre, params, tau = static_setup(args, "reach")
    if args.targets is not None:
        targets = read_targets_csv(args.targets)
    elif args.target is not None:
        if not all(np.isfinite(args.target)):
            raise InputError("--target", args.target, "must be finite")
        targets = np.array([args.target])
    else:
        targets = np.array([pre["target"]])
    n_starts = args.starts or 4
    kw = dict(tau=tau, n_starts=n_starts, seed=args.seed, tol=args.tol, max_iterations=args.max_iterations,
              device=args.device)
    solve_reach(params, targets[:1], **{**kw, "max_iterations": 0, "n_starts": 1})  # compile outside the timer
    with timer:
        sol = solve_reach(params, targets, **kw)
    echo = {"preset": args.preset, "tau": tau, "seed": args.seed, "tol": args.tol,
            "deactivate": [list(x) for x in params.deactivation], "controlled_points": list(params.controlled_points),
            "curvature_bound": params.curvature_bound, "discretization": params.discretization}
    if args.targets is None:
        result = {**sol.summary(0), "target": targets[0].tolist(), **echo}
        if not sol.converged[0]:
            result["failure"] = f"not converged: KKT residual {sol.kkt_residual[0]:.3e} > tol {args.tol:g}"
    else:
        result = {**batch_statistics(sol, args.tol), "targets_file": str(args.targets), **echo}
        if not sol.converged.all():
            result["failure"] = f"{int((~sol.converged).sum())} of {len(sol)} targets not converged"
    if not args.no_figures:
        result["figures"] = save_static_figures(args.out, args.preset, sol, target=sol.target[0])
    if not args.no_recording:
        from warp_softarm.commands._recording import record_static

        result["recording"] = str(record_static(args.out, args.preset or "reach", sol))
    return result, sol.as_arrays()


def batch_statistics(sol, tol) -> dict:
    """Summary statistics of a batch for result.json."""
    return {
        "batch": len(sol), "nodes": sol.nodes, "n_starts": sol.n_starts,
        "converged": bool(sol.converged.all()), "converged_fraction": float(sol.converged.mean()),
        "reached_fraction": float(np.mean(sol.reach_error < REACHED)), "reached_threshold": REACHED,
        "kkt_residual": float(sol.kkt_residual.max()), "kkt_residual_median": float(np.median(sol.kkt_residual)),
        "cost": float(np.median(sol.cost)), "cost_min": float(sol.cost.min()), "cost_max": float(sol.cost.max()),
        "reach_error": float(np.median(sol.reach_error)), "reach_error_max": float(sol.reach_error.max()),
        "max_abs_kappa": float(np.max(np.abs(sol.kappa))),
        "iterations": int(np.median(sol.iterations)), "iterations_max": int(sol.iterations.max()),
        "statistics": "cost, reach_error, iterations are medians over the batch; kkt_residual is the max",
    }
