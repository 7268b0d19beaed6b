"""How far the dynamic-control optimizers get: iterations, gradients, J and stationarity per method.

    python benchmarks/control_convergence.py                 # the small a_v = 1 problem (seconds)
    python benchmarks/control_convergence.py --test2 30      # also the paper's dynamic Test 2, 30 iterations
    python benchmarks/control_convergence.py --smoothness 100  # how smooth Test 2's J is at its 100-iteration iterate
    python benchmarks/control_convergence.py --intervals 30    # per shooting interval: smooth and nonsmooth measures

The small problem is tests/test_control.py's (N = 6, T = 0.1, 5 control samples, the paper's
functional with tau = 1), from u = 0. Test 2 starts from the static optimum u^s, as
`softarm control` does. Prints a markdown table; timings are wall seconds on this machine.

``--smoothness K`` runs K L-BFGS iterations of Test 2 from u^s and, at that iterate, along the line
u + s d with d the projected metric gradient restricted to the t = 0 control sample (sup norm 1,
controls within 0.01 of the bound left out):
- the directional derivative <g(u +- e d), d> for e = 1e-9 ... 1e-5 (a C^1 J with a bounded Hessian
  changes it by O(e));
- how far J on 41 points s in [-2e-5, 2e-5] is from its least-squares parabola (rms, relative to
  the span of J there), at several internal steps and with the curvature penalty off (nu = 0,
  the bound kept): what a quadratic model of J sees at the scale of a line search's steps.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def small_problem():
    from warp_softarm.control.adjoint import DynamicObjective, Weights
    from warp_softarm.model.params import make_params

    p = make_params(6, deactivate=[[0.4, 0.6]])
    obj = DynamicObjective(p, [0.4, -0.6], T=0.1, dt=2e-3, control_dt=0.02, tau=1.0, weights=Weights(0.5, 0.5, 1.0))
    return obj, np.zeros((1, p.nodes + 1))


def test2_problem(curvature_bound: bool = True):
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    p = params_from_preset(pr, curvature_bound=curvature_bound)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"], abandon=False)
    obj = DynamicObjective(p, pr["target"], T=pr["T"], dt=pr["dt"], tau=pr["tau"])
    return obj, obj.constant_control(static.u)


def _line(obj, u, g):
    """The t = 0 sample's part of the projected metric gradient, sup-normed (see the docstring)."""
    interior = (np.abs(u) < 0.99) & obj.control_mask[:, None, :]
    d = -g / obj.metric() * interior
    d[:, 1:] = 0.0
    return d / np.max(np.abs(d))


def smoothness(iterations: int):
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.optimize import optimize_control
    from warp_softarm.model.presets import get_preset, params_from_preset

    obj, u0 = test2_problem()
    t = time.perf_counter()
    u = optimize_control(obj, u0, max_iterations=iterations).u
    print(f"Test 2, L-BFGS iterate {iterations} ({time.perf_counter() - t:.0f} s)\n")
    parts, g = obj.gradient(u)
    d = _line(obj, u, g)
    pr = get_preset("paper-dynamic-test2")
    kw = dict(T=pr["T"], dt=pr["dt"], tau=pr["tau"])
    pair = DynamicObjective(obj.params[0], np.repeat(obj.targets, 2, 0), substeps=obj.substeps, **kw)
    print(f"directional derivative <g(u), d> = {np.sum(g * d):.5g} at {obj.substeps} substeps\n")
    print("| e | <g(u + e d), d> | <g(u - e d), d> | difference |")
    print("|---|---|---|---|")
    for e in (1e-9, 1e-8, 1e-7, 1e-6, 1e-5):
        _, G = pair.gradient(np.concatenate([u + e * d, u - e * d]))
        a, b = np.sum(G[0] * d[0]), np.sum(G[1] * d[0])
        print(f"| {e:.0e} | {a:.5g} | {b:.5g} | {a - b:+.2e} |", flush=True)
    s = np.linspace(-2e-5, 2e-5, 41)
    print("\n| model | substeps | slope <g, d> | slope of the parabola | rms off the parabola / span of J |")
    print("|---|---|---|---|---|")
    no_penalty = dict(pr, params=dict(pr["params"], nu="0"))
    for name, params, substeps in [("paper", obj.params[0], n) for n in (12, 16, 24, 32, 48, 64)] + [
            ("nu = 0, bound kept", params_from_preset(no_penalty), obj.substeps)]:
        one = DynamicObjective(params, obj.targets, substeps=substeps, **kw)
        _, g1 = one.gradient(u)
        line = DynamicObjective(params, np.repeat(obj.targets, s.size, 0), substeps=substeps, **kw)
        J = line.forward(np.clip(u + s[:, None, None] * d, -1.0, 1.0 - 1e-12)).total_J
        c = np.polyfit(s, J, 2)
        off = np.std(J - np.polyval(c, s)) / (J.max() - J.min())
        print(f"| {name} | {substeps} | {np.sum(g1 * d):.4g} | {c[1]:.4g} | {off:.1e} |", flush=True)


def min_norm_in_hull(G, iterations: int = 4000) -> float:
    """sqrt(min_w w^T G w) over the simplex (G the Gram matrix of the sampled gradients in the
    metric): the length of the shortest convex combination, by accelerated projected gradient."""
    n = G.shape[0]
    L = max(np.linalg.eigvalsh(G)[-1], 1e-300)
    w = np.full(n, 1.0 / n)
    y, t = w.copy(), 1.0

    def simplex(v):  # Euclidean projection onto the simplex (sort-based)
        s = np.sort(v)[::-1]
        c = np.cumsum(s) - 1.0
        k = np.flatnonzero(s - c / np.arange(1, n + 1) > 0)[-1]
        return np.maximum(v - c[k] / (k + 1), 0.0)

    for _ in range(iterations):
        w_next = simplex(y - (G @ y) / L)
        t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        y = w_next + (t - 1.0) / t_next * (w_next - w)
        w, t = w_next, t_next
    return float(np.sqrt(max(w @ G @ w, 0.0)))


def interval_probe(iterations: int, samples: int, radii, seed: int = 0):
    """Per shooting interval m (the control grid's intervals; its controls: samples m and m+1; its
    directions and samples move the ones off the bound by 0.01 or more), at Test 2's L-BFGS iterate: the smooth measure
    ||g_P on the interval||_M / ||g_P(u^s)||_M, how rough the 2 s J is along the interval's own
    projected gradient direction (the issue 21 probe), and the gradient-sampling measure: the
    shortest convex combination of g_P at the iterate and at ``samples`` points drawn uniformly in
    the sup-norm ball of each radius (on the interval's coordinates), relative to the same start.
    Drawn samples only bound the ball's true min-norm element from above. Last, past the roughness:
    the lowest J along d_m at 12 steps from 1e-5 to 3e-2, its decrease and the linear model's."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.control.optimize import UPPER_MARGIN, optimize_control

    obj, u0 = test2_problem()
    M = obj.metric()
    Minv = 1.0 / M
    mask = obj.control_mask[:, None, :]
    upper = 1.0 - UPPER_MARGIN

    def projected(x, g, free=None):
        if free is None:
            free = ~(((x <= -1.0) & (g > 0)) | ((x >= upper) & (g < 0))) & mask
        return Minv * g * free, free

    _, g0 = obj.gradient(u0)
    gp0, _ = projected(u0, g0)
    res0 = float(np.sqrt(np.sum(gp0 * gp0 * M)))
    t = time.perf_counter()
    r = optimize_control(obj, u0, max_iterations=iterations)
    u = r.u
    print(f"Test 2, L-BFGS iterate {iterations} from u^s ({time.perf_counter() - t:.0f} s): J = {r.parts.total_J[0]:.5g}, "
          f"stationarity {r.stationarity[0]:.3g}\n")
    _, g = obj.gradient(u)
    gp, free = projected(u, g)
    n_int = obj.control_times.size - 1
    interior = (np.abs(u) < 0.99) & mask
    coords = np.zeros((n_int,) + u.shape[1:], dtype=bool)
    for m in range(n_int):
        coords[m, m:m + 2] = interior[0, m:m + 2]
    d = -gp[0][None] * coords
    scale = np.max(np.abs(d), axis=(1, 2))
    d = d / np.where(scale > 0, scale, 1.0)[:, None, None]
    span = np.zeros_like(coords)  # all of the interval's controls: where its measures are taken
    for m in range(n_int):
        span[m, m:m + 2] = mask[0]
    smooth = np.sqrt(np.sum((gp[0][None] * span) ** 2 * M[0][None], axis=(1, 2))) / res0
    kw = dict(T=obj.T, dt=obj.dt, tau=obj.tau, substeps=obj.substeps)

    def batch_of(members):
        return DynamicObjective(obj.params[0], np.repeat(obj.targets, members, 0), **kw)

    clip = lambda x: np.clip(x, -1.0, upper) * mask  # noqa: E731
    # the probe: J along d_m at 21 points of [-2e-5, 2e-5], and <g, d_m> at e = 1e-7, 1e-5
    s = np.linspace(-2e-5, 2e-5, 21)
    t = time.perf_counter()
    J = batch_of(n_int * s.size).forward(clip(u + (s[None, :, None, None] * d[:, None]).reshape(-1, *u.shape[1:])))
    J = J.total_J.reshape(n_int, s.size)
    off = np.array([np.std(Jm - np.polyval(np.polyfit(s, Jm, 2), s)) / max(Jm.max() - Jm.min(), 1e-300) for Jm in J])
    es = (1e-7, 1e-5)
    _, G = batch_of(n_int * len(es)).gradient(clip(u + (np.array(es)[None, :, None, None] * d[:, None]).reshape(
        -1, *u.shape[1:])))
    G = G.reshape(n_int, len(es), *u.shape[1:])
    slope = np.sum(g[0][None] * d, axis=(1, 2))
    change = np.sum(G * d[:, None], axis=(2, 3)) - slope[:, None]
    # past the roughness: the best J along d_m at steps 1e-5 ... 3e-2 (against J(u); the linear model e <g, d>)
    steps = np.logspace(-5, np.log10(3e-2), 12)
    Jt = batch_of(n_int * steps.size).forward(clip(u + (steps[None, :, None, None] * d[:, None]).reshape(
        -1, *u.shape[1:]))).total_J.reshape(n_int, steps.size)
    J_u = float(obj.forward(u).total_J[0])
    best = np.argmin(Jt, axis=1)
    print(f"lines and derivative changes: {time.perf_counter() - t:.0f} s")
    rng = np.random.default_rng(seed)
    gs = {}
    for rad in radii:
        t = time.perf_counter()
        xi = rng.uniform(-1.0, 1.0, (n_int, samples) + u.shape[1:]) * coords[:, None]
        _, Gs = batch_of(n_int * samples).gradient(clip(u + rad * xi.reshape(-1, *u.shape[1:])))
        Gs = Gs.reshape(n_int, samples, *u.shape[1:])
        gs[rad] = np.zeros(n_int)
        for m in range(n_int):
            pts = np.concatenate([g[0][None], Gs[m]])
            P = np.stack([projected(u[0], x, free[0])[0] * span[m] for x in pts]).reshape(samples + 1, -1)
            gram = (P * M[0].reshape(1, -1)) @ P.T
            gs[rad][m] = min_norm_in_hull(gram) / res0
        print(f"gradient sampling at radius {rad:g}: {samples} samples x {n_int} intervals, "
              f"{time.perf_counter() - t:.0f} s", flush=True)
    print()
    head = " | ".join(f"gradient sampling, radius {rad:g}" for rad in radii)
    print(f"| interval | t_m | smooth measure | J off its parabola / span | <g, d> | change at 1e-7 | change at 1e-5 "
          f"| {head} | best step along d | J decrease there | linear model there |")
    print("|---" * (10 + len(radii)) + "|")
    for m in range(n_int):
        cells = " | ".join(f"{gs[rad][m]:.2e}" for rad in radii)
        e = steps[best[m]]
        print(f"| {m} | {obj.control_times[m]:.3g} | {smooth[m]:.2e} | {off[m]:.1e} | {slope[m]:.4g} | "
              f"{change[m, 0]:+.2e} | {change[m, 1]:+.2e} | {cells} | {e:.1e} | {J_u - Jt[m, best[m]]:.3g} | "
              f"{-e * slope[m]:.3g} |")
    rough = off > 1e-5
    print(f"\nrough intervals (J off its parabola by more than 1e-5 of its span): {np.flatnonzero(rough).tolist()}")
    print(f"largest smooth measure on the smooth intervals: {np.max(smooth[~rough], initial=0.0):.3g}; on the rough: "
          f"{np.max(smooth[rough], initial=0.0):.3g}; largest gradient-sampling measure on the rough: "
          + ", ".join(f"{np.max(gs[rad][rough], initial=0.0):.3g} (radius {rad:g})" for rad in radii))


def run(name, obj, u0, runs):
    from warp_softarm.control.optimize import optimize_control

    obj.gradient(u0)  # compile / load the kernels outside the timings
    rows = []
    for method, iterations in runs:
        t = time.perf_counter()
        r = optimize_control(obj, u0, method=method, max_iterations=iterations, gtol=1e-3)
        wall = time.perf_counter() - t
        best = min(row["stationarity"][0] for row in r.log)
        rows.append(f"| {name} | {method} | {iterations} | {r.iterations[0]} | {r.gradients} | {r.forwards} | "
                    f"{r.initial.total_J[0]:.6g} | {r.parts.total_J[0]:.6g} | {r.stationarity[0]:.2e} | {best:.2e} | "
                    f"{r.reason[0]} | {wall:.1f} |")
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test2", type=int, default=0, metavar="ITERATIONS",
                    help="also run the paper's dynamic Test 2 with this many iterations per method")
    ap.add_argument("--no-curvature-bound", action="store_true", help="Test 2 without |u| <= 1 and nu (smooth J)")
    ap.add_argument("--smoothness", type=int, default=0, metavar="ITERATIONS",
                    help="only measure how smooth Test 2's J is at this L-BFGS iterate (see the docstring)")
    ap.add_argument("--intervals", type=int, default=0, metavar="ITERATIONS",
                    help="only run the per-interval probe at this L-BFGS iterate of Test 2 (see interval_probe)")
    ap.add_argument("--samples", type=int, default=16, help="gradient samples per interval and radius (--intervals)")
    ap.add_argument("--radii", type=float, nargs="+", default=[1e-5, 1e-4], help="gradient-sampling radii (--intervals)")
    args = ap.parse_args(argv)
    if args.intervals:
        interval_probe(args.intervals, args.samples, args.radii)
        return
    if args.smoothness:
        smoothness(args.smoothness)
        return
    print("| problem | method | budget | iterations | gradients | line-search rollouts | J(u0) | J | stationarity "
          "| least stationarity | stop | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    obj, u0 = small_problem()
    run("small, a_v = 1", obj, u0, [("newton", 150), ("lbfgs", 300), ("lbfgs", 1000), ("pg", 300)])
    if args.test2:
        obj, u0 = test2_problem(not args.no_curvature_bound)
        name = "Test 2" + (" (nu = 0)" if args.no_curvature_bound else "")
        run(name, obj, u0, [("lbfgs", args.test2), ("newton", args.test2)])


if __name__ == "__main__":
    main()
