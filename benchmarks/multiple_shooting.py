"""Multiple shooting + Gauss-Newton (control/gauss_newton.py) against single shooting's methods.

Prints one table: per problem and method, the final J (of one single-shooting rollout of the
returned control), its single-shooting stationarity (projected gradient relative to the start's,
the measure of optimize_control), the largest gap, iterations and wall seconds; then the cost of one
Gauss-Newton linearization against one adjoint gradient at N = 50.

    python benchmarks/multiple_shooting.py            # ~5 min on 2 cores
    python benchmarks/multiple_shooting.py --coarse-test2 20 2 100   # Test 2 on a 20-link arm (~2 min)
    python benchmarks/multiple_shooting.py --cost 20 0.5             # one iteration's cost, B = 1 and 64
"""

from __future__ import annotations

import time

import numpy as np

from warp_softarm.runtime import quiet_warp

quiet_warp()

from warp_softarm.control.adjoint import DynamicObjective, Weights  # noqa: E402
from warp_softarm.control.optimize import optimize_control  # noqa: E402
from warp_softarm.control.shooting import ShootingProblem  # noqa: E402
from warp_softarm.model.params import make_params  # noqa: E402
from warp_softarm.model.presets import get_preset, params_from_preset  # noqa: E402


def median_seconds(fn, repeats: int = 3) -> float:
    """Median wall seconds of ``repeats`` calls of fn (compiled before)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def small(target, curvature_bound=True, control=0.5):
    p = make_params(6, deactivate=[[0.4, 0.6]], curvature_bound=curvature_bound)
    return DynamicObjective(p, target, T=0.1, dt=2e-3, control_dt=0.02, tau=1.0, weights=Weights(0.5, control, 1.0))


def test2(nodes, T, curvature_bound):
    pr = get_preset("paper-dynamic-test2")
    pr["nodes"], pr["curvature_bound"] = nodes, curvature_bound
    return DynamicObjective(params_from_preset(pr), pr["target"], T=T, dt=1e-3, tau=pr["tau"])


PROBLEMS = [
    ("near-LQ (N=6, T=0.1, nu=0, target 2 mm off)", lambda: small((0.002, -0.9995), False, 0.05), 1e-6,
     [("multiple", None, 20), ("single", "newton", 100), ("single", "lbfgs", 300)]),
    ("small a_v=1 (N=6, T=0.1; tests' _kinetic_problem)", lambda: small((0.4, -0.6)), 1e-3,
     [("multiple", None, 300), ("single", "newton", 150), ("single", "lbfgs", 700)]),
    ("Test 2 smooth (N=10, T=0.2, nu=0)", lambda: test2(10, 0.2, False), 1e-3,
     [("multiple", None, 60), ("single", "lbfgs", 60), ("multiple", None, 300), ("single", "lbfgs", 300),
      ("single", "newton", 300), ("multiple", None, 1500)]),
    ("Test 2 (N=10, T=0.2, penalty on)", lambda: test2(10, 0.2, True), 1e-3,
     [("multiple", None, 300), ("single", "lbfgs", 300)]),
]


def coarse_test2(nodes: int, T: float, iterations: int):
    """Paper Test 2 from u^s on a coarse arm (the MPC plans' 20 links) over the whole horizon:
    Gauss-Newton multiple shooting against L-BFGS at the same iteration budget, and the
    linearization's cost in gradients (medians of 3)."""
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    p = params_from_preset(pr)
    static = solve_reach(p, np.array([pr["target"]]), tau=pr["tau"], abandon=False)
    obj = DynamicObjective(p, pr["target"], T=T, dt=1e-3, tau=pr["tau"])
    u0 = obj.constant_control(static.u)
    prob = ShootingProblem(obj)
    S = prob.interval_states(u0)
    obj.gradient(u0)
    prob.linearize(S, u0)  # compile
    tl, tg = median_seconds(lambda: prob.linearize(S, u0)), median_seconds(lambda: obj.gradient(u0))
    print(f"Test 2 from u^s, N = {nodes}, T = {T}: {prob.M} intervals, {prob.columns} columns, {obj.substeps} substeps; "
          f"linearize {tl:.3f} s = {tl / tg:.0f} gradients ({tg:.3f} s)\n")
    print("| transcription/method | iterations | J | stationarity | max gap | s |")
    print("|---|---|---|---|---|---|")
    for transcription, method in (("single", "lbfgs"), ("multiple", "lbfgs")):
        t = time.perf_counter()
        r = optimize_control(obj, u0, method=method, transcription=transcription, max_iterations=iterations)
        gap = r.max_gap[0] if r.max_gap is not None else 0.0
        print(f"| {transcription}/{r.method} | {int(r.iterations[0])} | {r.parts.total_J[0]:.5g} | {r.stationarity[0]:.3g} "
              f"| {gap:.1e} | {time.perf_counter() - t:.1f} |", flush=True)


def cost_per_iteration(nodes: int, T: float, batches, precisions):
    """Seconds of one iteration's parts, medians of 3, on Test 2 from u^s with B copies of the
    target spread over a 5 cm disc. Single shooting (L-BFGS): one adjoint gradient plus one
    forward (the line search's usual trial). Gauss-Newton multiple shooting: one linearization,
    one trial (``calc``), and the B per-instance sparse KKT models and solves (a Python loop over
    instances)."""
    from warp_softarm.control.gauss_newton import _Layout, _control_hessian_time, _kkt_step, _matrices, _model
    from warp_softarm.statics.reach import solve_reach

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    p = params_from_preset(pr)
    print("| B | precision | gradient s | forward s | L-BFGS iteration s | linearize s | trial s | KKT s (all B) "
          "| Gauss-Newton iteration s | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for B in batches:
        rng = np.random.default_rng(0)
        ang = rng.uniform(0, 2 * np.pi, B)
        rad = 0.05 * np.sqrt(rng.uniform(0, 1, B))
        targets = np.asarray(pr["target"])[None] + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        static = solve_reach(p, targets, tau=pr["tau"], abandon=False)
        for precision in precisions:
            obj = DynamicObjective(p, targets, T=T, dt=1e-3, tau=pr["tau"], precision=precision)
            u = obj.constant_control(static.u)
            u = np.clip(u, -1.0, 1.0 - 1e-12) * obj.control_mask[:, None, :]
            prob = ShootingProblem(obj)
            S = prob.interval_states(u)
            Wt = _control_hessian_time(obj)
            lays = [_Layout(prob, b) for b in range(B)]

            def kkt(vals, tan):
                _, _, gu = obj.control_energy(u)
                for b in range(B):
                    H, g, A, d = _model(prob, b, lays[b], vals, tan, gu[b], Wt)
                    Hm, Am = _matrices(H, A, lays[b].size, d.size)
                    _kkt_step(Hm, Am, g, d, np.ones(lays[b].size, bool), np.full(lays[b].size, 1e-6))

            obj.gradient(u)
            obj.value(u)
            vals, tan = prob.linearize(S, u)
            prob.calc(S, u)
            m = {name: median_seconds(fn) for name, fn in (
                ("gradient", lambda: obj.gradient(u)), ("forward", lambda: obj.value(u)),
                ("linearize", lambda: prob.linearize(S, u)), ("trial", lambda: prob.calc(S, u)),
                ("kkt", lambda: kkt(vals, tan)))}
            single = m["gradient"] + m["forward"]
            gn = m["linearize"] + m["trial"] + m["kkt"]
            print(f"| {B} | {precision} | {m['gradient']:.3f} | {m['forward']:.3f} | {single:.3f} | {m['linearize']:.3f} "
                  f"| {m['trial']:.3f} | {m['kkt']:.3f} | {gn:.3f} | {gn / single:.0f}x |", flush=True)


def main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--coarse-test2", type=float, nargs=3, metavar=("NODES", "T", "ITERATIONS"), default=None,
                    help="only Test 2 from u^s on a coarse arm over T (see coarse_test2)")
    ap.add_argument("--cost", type=float, nargs=2, metavar=("NODES", "T"), default=None,
                    help="only the cost of one iteration, B = 1 and 64, float64 and float32 (see cost_per_iteration)")
    args = ap.parse_args()
    if args.cost:
        cost_per_iteration(int(args.cost[0]), args.cost[1], (1, 64), ("float64", "float32"))
        return
    if args.coarse_test2:
        nodes, T, its = args.coarse_test2
        coarse_test2(int(nodes), T, int(its))
        return
    rows = []
    for name, make, gtol, runs in PROBLEMS:
        obj = make()
        u0 = np.zeros((1, obj.nodes + 1))
        for transcription, method, its in runs:
            t = time.perf_counter()
            r = optimize_control(obj, u0, method=method or "lbfgs", transcription=transcription, max_iterations=its,
                                 gtol=gtol)
            sec = time.perf_counter() - t
            gap = r.max_gap[0] if r.max_gap is not None else 0.0
            rows.append((name, f"{transcription}/{r.method}", its, f"{r.parts.total_J[0]:.8g}",
                         f"{r.stationarity[0]:.2e}", f"{gap:.1e}", int(r.iterations[0]), bool(r.converged[0]),
                         f"{sec:.1f}"))
            print(" | ".join(map(str, rows[-1])), flush=True)
    print()
    print("| problem | transcription/method | budget | J | stationarity | max gap | iterations | converged | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(map(str, r)) + " |")
    # cost of one Gauss-Newton linearization against one adjoint gradient (B = 1, float64)
    print()
    print("| N | T | intervals | columns | members | linearize s | gradient s | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for nodes, T in ((50, 0.5),):
        obj = test2(nodes, T, True)
        u = obj.constant_control(np.zeros((1, nodes + 1)))
        obj.gradient(u)
        prob = ShootingProblem(obj)
        S = prob.interval_states(u)
        prob.linearize(S, u)  # compile
        tl, tg = median_seconds(lambda: prob.linearize(S, u)), median_seconds(lambda: obj.gradient(u))
        members = prob.M * (prob.columns + 1)
        print(f"| {nodes} | {T} | {prob.M} | {prob.columns} | {members} | {tl:.2f} | {tg:.3f} | {tl / tg:.0f}x |")


if __name__ == "__main__":
    main()
