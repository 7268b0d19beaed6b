"""Issue 23's performance bar: the implicit integrator's cost against the explicit's at a tip
accuracy of 0.03 m on the smooth full-arm controls, N = 50 ... 400; prints two tables.

Cases (bench_implicit_adaptive.CASES, issue 23's smooth full-arm controls): paper profiles, no
deactivated region, u = 0.6 sin(2 pi t/1.5)(1 - s^2) and u = 0.9 sin(pi t), T = 2, dt = 1e-3, float64,
one arm (B = 1), frames every ``--record-every`` output intervals (10: 10 ms, so that the per-frame
copies do not count as integration). For each N and case: the explicit integrator at its
stability step (the reference: its own time error is ~1e-5, bench_implicit_adaptive.md) and the
implicit settings of ``SETTINGS`` (scheme, rtol; the adaptive steps with each scheme's default
estimate: step doubling for the midpoint rule, the one-solve local estimate for the
energy-consistent step), each with whether it runs to T, its largest tip deviation from the
reference over the frames and its CPU seconds (the process's, compile excluded; the median of
``--repeats`` runs). The summary
takes per N and case the cheapest implicit setting within TIP_ACCURACY and gives the explicit's
CPU time over its, and fits each one's cost ~ N^p over the N given.

``--batch B`` runs B copies of each arm in one batch (4 float64 arms per thread in vector lanes,
Warp's CPU backend running the threads in turn: B = 64 costs per arm what B = 1024 does,
bench_dynamics.md) and gives CPU seconds per arm; the copies take the same steps, so the lanes never
wait for one another (arms that differ would: each group runs its slowest lane's Newton iterations).

    .venv/bin/python benchmarks/bench_implicit_speed.py [--nodes 50 100 200 400] [--T 2] [--record-every 10] [--repeats 3] [--batch 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_implicit_adaptive import CASES, _run  # noqa: E402

#: the issue's accuracy: the tip within this of a converged run (m; the arm is 1 m long)
TIP_ACCURACY = 0.03
#: (label, simulate keywords) of the implicit settings tried
SETTINGS = (
    ("midpoint, fixed h = dt", dict(scheme="midpoint")),
    ("midpoint, rtol 1e-4", dict(scheme="midpoint", rtol=1e-4)),
    ("midpoint, rtol 1e-5", dict(scheme="midpoint", rtol=1e-5)),
    ("energy, fixed h = dt", dict(scheme="energy")),
    ("energy, rtol 1e-4", dict(scheme="energy", rtol=1e-4)),
    ("energy, rtol 5e-5", dict(scheme="energy", rtol=5e-5)),
    ("energy, rtol 3e-5", dict(scheme="energy", rtol=3e-5)),
    ("energy, rtol 1e-5", dict(scheme="energy", rtol=1e-5)),
)


def _median_run(setup, T, repeats, **kwargs):
    """_run ``repeats`` times: (the first run's trajectory, the median CPU seconds per arm, its error)."""
    traj, t, err = _run(setup, T, **kwargs)
    times = [t]
    for _ in range(repeats - 1):
        times.append(_run(setup, T, **kwargs)[1])
    return traj, float(np.median(times)) / setup.batch, err


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--record-every", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3, help="runs per setting (the median CPU time is quoted)")
    ap.add_argument("--batch", type=int, default=1, help="copies of each arm in the batch (CPU s per arm are quoted)")
    args = ap.parse_args(argv)

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.config import setup_from_config

    cases = [c for c in CASES if "Test 2" not in c[0]]
    per_arm = " per arm" if args.batch > 1 else ""
    print(f"T = {args.T}, dt = 1e-3, float64, B = {args.batch}, frames every {args.record_every} dt "
          f"(CPU s{per_arm}, compile excluded, median of {args.repeats})\n")
    print("| N | case | integrator | result | max tip dev vs explicit | steps (rejected) | CPU s | explicit / this |")
    print("|---|---|---|---|---|---|---|---|")
    best = {}
    for N in args.nodes:
        for name, cfg in cases:
            setup = setup_from_config({"nodes": N, "T": args.T, "dt": 1e-3, **cfg})
            if args.batch > 1:
                setup = dataclasses.replace(setup, params=list(setup.params) * args.batch, batch=args.batch)
            ex, t_ex, err = _median_run(setup, args.T, args.repeats, record_every=args.record_every)
            if err is not None:
                print(f"| {N} | {name} | explicit | stops | | | {t_ex:.2f} | |")
                continue
            print(f"| {N} | {name} | explicit | runs | (reference) | {args.T / ex.internal_dt:.0f} | {t_ex:.2f} | 1 |",
                  flush=True)
            best[N, name] = (t_ex, None, None)
            for label, kw in SETTINGS:
                traj, t_im, err = _median_run(setup, args.T, args.repeats, integrator="implicit",
                                              record_every=args.record_every, **kw)
                if err is not None:
                    print(f"| {N} | {name} | {label} | stops | | | {t_im:.2f} | |", flush=True)
                    continue
                dev = np.linalg.norm(traj.tip[:, 0] - ex.tip[:, 0], axis=1).max()
                s = traj.stable_step
                # stable_step sums the counts over the arms: per arm here (the copies take the same steps)
                steps = (f"{s['accepted_steps'] // args.batch} ({s['rejected_steps'] // args.batch})"
                         if "accepted_steps" in s else f"{args.T / traj.internal_dt:.0f}")
                print(f"| {N} | {name} | {label} | runs | {dev:.2e} | {steps} | {t_im:.2f} | {t_ex / t_im:.1f} |",
                      flush=True)
                if dev <= TIP_ACCURACY and (best[N, name][1] is None or t_im < best[N, name][1]):
                    best[N, name] = (t_ex, t_im, label)
    print(f"\nThe cheapest implicit setting within {TIP_ACCURACY} of the explicit:\n")
    print("| case | N | explicit CPU s | implicit setting | its CPU s | explicit / implicit |")
    print("|---|---|---|---|---|---|")
    for name, _ in cases:
        ns, te, ti = [], [], []
        for N in args.nodes:
            if (N, name) not in best:
                continue
            t_ex, t_im, label = best[N, name]
            if t_im is None:
                print(f"| {name} | {N} | {t_ex:.2f} | none within {TIP_ACCURACY} | | |")
                continue
            print(f"| {name} | {N} | {t_ex:.2f} | {label} | {t_im:.2f} | {t_ex / t_im:.1f} |")
            ns.append(N)
            te.append(t_ex)
            ti.append(t_im)
        if len(ns) >= 2:
            pe = np.polyfit(np.log(ns), np.log(te), 1)[0]
            pi = np.polyfit(np.log(ns), np.log(ti), 1)[0]
            print(f"| {name} | fit N = {ns[0]}-{ns[-1]} | ~N^{pe:.2f} | | ~N^{pi:.2f} | |")


if __name__ == "__main__":
    main()
