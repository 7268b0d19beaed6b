"""Benchmark: paper Test 1 (static reachability, N = 50) for a grid of targets.

Prints targets solved per second on one core (one Warp CPU launch: Warp runs CPU kernels on one
thread) and on all cores (worker processes, one shard each), the median KKT residual and the
fractions converged and reached; then SciPy's L-BFGS-B on the same discrete problem, one target
at a time, on a sample of 100 targets (same starts, the same tolerance on the same scaled KKT
residual), with the cost agreement.

    .venv/bin/python benchmarks/bench_static.py [--targets 20000] [--workers K]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np


def grid_targets(count: int) -> np.ndarray:
    """About ``count`` targets on a square grid over the disc |q| <= 0.95 (the arm has length 1)."""
    side = int(np.ceil(np.sqrt(count * 4 / np.pi / 0.95**2)))
    x = np.linspace(-0.95, 0.95, side)
    X, Y = np.meshgrid(x, x)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    pts = pts[np.linalg.norm(pts, axis=1) <= 0.95]
    return pts[:count] if len(pts) >= count else pts


def _params(discretization=None):
    from warp_softarm.model.params import make_params

    return make_params(50) if discretization is None else make_params(50, discretization=discretization)


def _solve_shard(args):
    targets, n_starts, tol, discretization = args
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.statics.reach import solve_reach

    p = _params(discretization)
    solve_reach(p, targets[:1], max_iterations=0, n_starts=1)  # load the kernel
    t0 = time.perf_counter()
    sol = solve_reach(p, targets, n_starts=n_starts, tol=tol)
    return time.perf_counter() - t0, sol.kkt_residual, sol.converged, sol.reach_error, sol.cost


def numpy_cost_grad(p, w, target, u, tau):
    """Paper eq. js and its gradient in NumPy (same closed form as the kernel)."""
    g = p.control_gain
    a = p.alpha
    ctrl = w > 0
    s = np.where(ctrl, g * np.sin(a * u), 0.0)
    theta = np.arcsin(s)
    phi = -np.pi / 2 + np.cumsum(theta[:-1])
    q = np.zeros((len(u), 2))
    q[1:] = np.cumsum(p.link_length * np.column_stack([np.cos(phi), np.sin(phi)]), axis=0)
    r = q[-1] - target
    cost = 0.5 * np.sum(w * u**2) + 0.5 / tau * r @ r
    v = q[-1] - q
    gt = (v[:, 0] * r[1] - v[:, 1] * r[0]) / tau
    tp = np.where(ctrl, g * a * np.cos(a * u) / np.sqrt(1 - s**2), 0.0)
    return cost, np.where(ctrl, w * u + tp * gt, 0.0)


def scipy_baseline(targets, n_starts, tol, tau=1e-4, discretization=None):
    from scipy.optimize import minimize

    from warp_softarm.statics.reach import model_arrays, reach_starts

    p = _params(discretization)
    w = model_arrays([p])["weight"][0]
    ctrl = w > 0
    costs, kkts, iters = [], [], []
    t0 = time.perf_counter()
    for tg in targets:
        best = (np.inf, None)
        for st in reach_starts([p], tg[None, :], n_starts, 0, tau)[0]:  # the solver's starts for this target
            def f(x):
                u = np.zeros(51)
                u[ctrl] = x
                c, gr = numpy_cost_grad(p, w, tg, u, tau)
                return c, gr[ctrl]
            # pgtol on the unscaled projected gradient = tol * w (our residual is |g / w|)
            res = minimize(f, st[ctrl], jac=True, method="L-BFGS-B", bounds=[(-1, 1)] * int(ctrl.sum()),
                           options={"gtol": tol * w[ctrl].min(), "ftol": 1e-15, "maxiter": 15000, "maxfun": 30000})
            iters.append(res.nit)
            if res.fun < best[0]:
                best = (res.fun, res.x)
        x = best[1]
        _, gr = f(x)
        kkts.append(np.max(np.abs(x - np.clip(x - gr / w[ctrl], -1, 1))))
        costs.append(best[0])
    dt = time.perf_counter() - t0
    return dt, np.array(costs), np.array(kkts), np.array(iters)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=20000)
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--scipy-sample", type=int, default=100, help="targets for the SciPy comparison (0: skip it)")
    ap.add_argument("--discretization", default=None, help="consistent or paper (default: make_params' default)")
    args = ap.parse_args()
    if args.targets < 1 or args.starts < 1 or args.scipy_sample < 0:
        ap.error("need --targets >= 1, --starts >= 1 and --scipy-sample >= 0")
    targets = grid_targets(args.targets)
    print(f"discretization: {_params(args.discretization).discretization}")
    print(f"Test 1, N = 50, {len(targets)} grid targets in |q| <= 0.95, {args.starts} starts, tol {args.tol:g}")

    dt1, kkt, conv, err, cost = _solve_shard((targets, args.starts, args.tol, args.discretization))
    print(f"one core : {len(targets) / dt1:9.0f} targets/s  ({dt1:.2f} s; {1e3 * dt1 / len(targets):.3f} ms/target)")
    print(f"           median KKT {np.median(kkt):.2e}, max KKT {kkt.max():.2e}, converged {conv.mean():.4f}, "
          f"reached (|tip-q*| < 1e-3) {np.mean(err < 1e-3):.4f}")

    reach = targets[err < 1e-3]
    dtr, kkr, convr, _, _ = _solve_shard((reach, args.starts, args.tol, args.discretization))
    print(f"reachable subset only ({len(reach)} targets reached in the pass above): "
          f"{len(reach) / dtr:.0f} targets/s on one core, converged {convr.mean():.4f}")

    k = max(1, args.workers)
    shards = np.array_split(targets, k)
    ctx = mp.get_context("spawn")
    with ctx.Pool(k) as pool:
        pool.map(_solve_shard, [(s[:2], 1, args.tol, args.discretization) for s in shards])  # warm the workers
        t0 = time.perf_counter()
        outs = pool.map(_solve_shard, [(s, args.starts, args.tol, args.discretization) for s in shards])
        dtk = time.perf_counter() - t0
    print(f"{k} cores : {len(targets) / dtk:9.0f} targets/s  ({dtk:.2f} s wall, worker pool already started)")

    if args.scipy_sample == 0:
        return
    rng = np.random.default_rng(0)
    idx = rng.choice(len(targets), size=min(args.scipy_sample, len(targets)), replace=False)
    dts, scost, skkt, sit = scipy_baseline(targets[idx], args.starts, args.tol, discretization=args.discretization)
    ours = cost[idx]
    print(f"SciPy L-BFGS-B (NumPy closed-form gradient, one target at a time, same {args.starts} starts):")
    print(f"           {len(idx) / dts:9.1f} targets/s ({1e3 * dts / len(idx):.2f} ms/target), "
          f"KKT <= tol {np.mean(skkt <= args.tol):.2f}, median KKT {np.median(skkt):.2e}, "
          f"median iterations/start {np.median(sit):.0f}")
    rel = (scost - ours) / np.abs(ours)
    print(f"           cost vs ours: median rel. diff {np.median(rel):+.2e}, ours lower on {np.mean(rel > 1e-9):.2f}, "
          f"SciPy lower on {np.mean(rel < -1e-9):.2f} (max SciPy advantage {max(0, -rel.min()):.2e})")
    print(f"speed-up per target on one core vs SciPy: {(dts / len(idx)) / (dt1 / len(targets)):.0f}x; "
          f"vs the 11 ms single-start IPOPT figure: {11e-3 / (dt1 / len(targets)):.0f}x")


if __name__ == "__main__":
    main()
