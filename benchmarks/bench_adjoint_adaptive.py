"""The implicit adjoint through adaptive steps (issue 23, item 5): cost and a gradient check; prints a table.

DynamicObjective(integrator="implicit", rtol=RTOL) (control/adjoint_implicit.py: u's adaptive rollout
records each arm's accepted steps, the fused one-arm adjoint (the default) or the tape differentiates
that fixed-schedule map) against the adaptive forward alone (``schedules(u)``: one ImplicitRollout
run) and the fixed-step objective's lanes gradient, float64, B = 1, paper parameters (make_params), from rest, dt =
control_dt = 1e-3, u = 0.8 (off the deactivated set) switched on at T/2 within 1 ms (the step
shrinks there: rejected steps). Per N: accepted and rejected steps and the levels taken, CPU wall
seconds (median of --repeats, compile excluded), the gradient against the adaptive forward, and the
largest gradient entry against central differences of J with the step sequence held (eps 1e-4).

    .venv/bin/python benchmarks/bench_adjoint_adaptive.py [--nodes 50 200] [--T 0.1] [--rtol 1e-5] [--repeats 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _median(f, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def measure(n: int, T: float, rtol: float, repeats: int) -> dict:
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.dynamics.implicit import ImplicitRollout
    from warp_softarm.model.params import make_params

    p = make_params(n)
    kw = dict(T=T, dt=1e-3, control_dt=1e-3, integrator="implicit")
    obj = DynamicObjective(p, **kw, rtol=rtol)
    tape = DynamicObjective(p, **kw, rtol=rtol, adjoint="tape")
    on = (obj.control_times >= T / 2)[None, :, None]
    u = obj.constant_control(np.where(p.controlled, 0.8, 0.0)) * on * obj.control_mask[:, None, :]
    obj.gradient(u)  # compile
    tape.gradient(u)
    t_adaptive, levels = _median(lambda: obj.schedules(u), repeats)
    t_value, _ = _median(lambda: obj.forward(u), repeats)
    t_grad, (_, g) = _median(lambda: obj.gradient(u), repeats)
    t_tape, (_, gt) = _median(lambda: tape.gradient(u), repeats)
    ro = ImplicitRollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt, substeps=obj.substeps,
                         lanes=0, rtol=rtol)
    ro.advance(obj.n_intervals)
    counts = ro.step_counts()
    f = DynamicObjective(p, **kw)
    f.gradient(u)
    t_lanes = _median(lambda: f.gradient(u), repeats)[0]
    obj.hold_schedules(u)
    idx = np.unravel_index(np.argmax(np.abs(g)), g.shape)
    eps = 1e-4
    plus, minus = u.copy(), u.copy()
    plus[idx] += eps
    minus[idx] -= eps
    fd = (obj.forward(plus).total_J[0] - obj.forward(minus).total_J[0]) / (2 * eps)
    return {"N": n, "accepted": int(counts["accepted_steps"][0]), "rejected": int(counts["rejected_steps"][0]),
            "levels": sorted(set(levels[0].tolist())), "adaptive": t_adaptive, "value": t_value, "gradient": t_grad,
            "tape": t_tape, "lanes_fixed": t_lanes, "fd": abs(g[idx] - fd) / abs(fd),
            "vs_tape": float(np.max(np.abs(g - gt)) / np.max(np.abs(gt)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 200])
    ap.add_argument("--T", type=float, default=0.1)
    ap.add_argument("--rtol", type=float, default=1e-5)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    print(f"T = {args.T}, rtol = {args.rtol}, B = 1, float64, CPU s (median of {args.repeats})\n")
    print("| N | accepted / rejected | levels | adaptive forward | value (fused) | gradient (fused) "
          "| / adaptive forward | tape gradient | fixed-step lanes gradient | fused vs tape | vs central differences |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.nodes:
        r = measure(n, args.T, args.rtol, args.repeats)
        print(f"| {r['N']} | {r['accepted']} / {r['rejected']} | {r['levels']} | {r['adaptive']:.3g} | {r['value']:.3g} "
              f"| {r['gradient']:.3g} | {r['gradient'] / r['adaptive']:.1f} | {r['tape']:.3g} "
              f"| {r['lanes_fixed']:.3g} | {r['vs_tape']:.1e} | {r['fd']:.1e} |", flush=True)


if __name__ == "__main__":
    main()
