"""Issue 23's randomized robustness suite: adaptive implicit steps against the explicit integrator; prints a table.

Controls drawn with a seeded NumPy generator (:func:`draw_batch`) from four families, |u| <= 1:

- ``smooth``: a cos(k pi s + phi) sin(2 pi f t), a in [0.3, 1], k in [0, 2], f in [0.5, 3] Hz;
- ``abrupt``: g(s) times levels in [-1, 1] held 10-100 ms each (on the ms grid), the first one
  switched on at t = 0, each switch a ramp of ``JUMP`` = 1 us (below every step either integrator
  takes here except the explicit's at N = 400, 0.65 us); g = cos(k pi s + phi), k in [0, 2];
- ``bang-bang``: +-A in s with 1-4 switches at uniform points (a discontinuity in s), A in
  [0.5, 1], switched on at t = 0 and held, or times sin(2 pi f t);
- ``random-field``: sum over i < 4, j < 3 of c_ij cos(i pi s) sin(2 pi f_j t + phase_j), c_ij ~
  N(0, 1) / ((1 + i)(1 + j)), f_j in [0, 4] Hz, scaled to max |u| = A in [0.2, 1] on the grid
  (a random phase switches it on at t = 0 with a nonzero value).

The paper's profiles (``make_params``: PAPER_PROFILES, the "consistent" discretization), each arm
in turn without a deactivated region, with Test 2's I = [0.35, 0.65] and with Test 3's
[0.25, 0.4] u [0.6, 0.75]; families in turn too, so each (family, deactivation) pair appears.
One batch per N (the params a list of B, the control a (B, M, N+1) table): one batched run per
integrator, dt = 1e-3, float64, from rest.

For each N: the explicit integrator (the reference: :func:`explicit_reference`, at its default
step, an arm that diverges there at 2x its substeps), the adaptive implicit step at ``--rtol``
(default DEFAULT_RTOL) and the fixed implicit step (rtol = None, its default substeps: the state
before adaptive steps), all through the rollouts ``simulate`` builds (:func:`batch_run`), so that
an arm that stops is counted per arm instead of stopping the batch (``simulate`` raises on the
first). A run passes if the adaptive step runs to T and its largest tip deviation from the
reference is within :func:`allowed_deviation` (TIP_TOL, plus REF_FACTOR times the reference's
own error, measured by its run at half the step where the deviation exceeds TIP_TOL;
``--half``: on every run). Per (N, family): runs, adaptive failures, the largest and median tip
deviation, runs above TIP_TOL, the reference's largest own error where measured, runs beyond
their tolerance, arms whose explicit diverged at its default step, fixed-step failures (and the
earliest stop), the adaptive step's rejections and smallest step. Per N: CPU seconds of the
process (compile excluded) of each integrator. Every run beyond its tolerance or stopping is
printed with its seed, N, arm and family.

    .venv/bin/python benchmarks/bench_implicit_robustness.py [--nodes 50 100 200 400] [--runs 64 64 48 32] [--T 0.3] [--seed 23]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

FAMILIES = ("smooth", "abrupt", "bang-bang", "random-field")
#: (name, params.deactivate) in the order the arms cycle through them
DEACTIVATIONS = (("none", None), ("Test 2's I", [[0.35, 0.65]]), ("Test 3's I", [[0.25, 0.4], [0.6, 0.75]]))
#: the ramp of an abrupt control's switch (s): a jump at every step size used here
JUMP = 1e-6
#: The tip tolerance against the explicit integrator (m; the arm is 1 m long), from measurement:
#: at DEFAULT_RTOL the smooth family's runs are within 6.2e-4 (T = 0.3, N = 50, 100) and issue 23's
#: N = 200 / 400 cases within 1.1e-3 ... 4.0e-3 over T = 2 (bench_implicit_adaptive.md) ...
TIP_TOL = 5e-3
#: ... plus this many times the reference's own error where a run exceeds TIP_TOL: the abrupt and
#: bang-bang controls whip the arm (|v| up to ~75 m/s, tensions ~1.4e4), where every integrator's
#: local error is amplified and the explicit at its step is itself 1e-2 ... 1.6e-1 from its run at
#: half the step (N = 50). In the default sweep (208 runs, bench_implicit_robustness.md) 3 runs are
#: beyond this, all abrupt controls with Test 3's I (tests/test_implicit_robustness.py BEYOND).
REF_FACTOR = 3.0


def _draw_one(rng: np.random.Generator, family: str, s: np.ndarray, T: float):
    """(u(t) -> (N+1,) values, extra sample times): one control of ``family``."""
    if family == "smooth":
        a, k, phi, f = rng.uniform(0.3, 1.0), rng.uniform(0, 2), rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 3.0)
        shape = a * np.cos(k * np.pi * s + phi)
        return (lambda t: shape * np.sin(2 * np.pi * f * t)), ()
    if family == "abrupt":
        k, phi = rng.uniform(0, 2), rng.uniform(0, 2 * np.pi)
        shape = np.cos(k * np.pi * s + phi)
        switches, t = [0.0], 0.0
        while True:
            t += rng.integers(10, 101) * 1e-3        # each level held >= 10 ms, switches on the ms grid
            if t >= T - 1e-9:
                break
            switches.append(round(t, 3))
        levels = rng.uniform(-1.0, 1.0, len(switches))
        sw = np.array(switches)

        def u(t):
            i = int(np.searchsorted(sw, t, side="right")) - 1
            if i < 0:
                return 0.0 * shape
            frac = min(1.0, (t - sw[i]) / JUMP)       # ramp from the previous level over JUMP
            prev = 0.0 if i == 0 else levels[i - 1]
            return shape * (prev + frac * (levels[i] - prev))

        extra = tuple(sw) + tuple(sw + JUMP)
        return u, extra
    if family == "bang-bang":
        A = rng.uniform(0.5, 1.0)
        cuts = np.sort(rng.uniform(0, 1, rng.integers(1, 5)))
        sign = np.where(np.searchsorted(cuts, s) % 2 == 0, 1.0, -1.0) * rng.choice([-1.0, 1.0])
        if rng.uniform() < 0.5:
            return (lambda t: A * sign * (1.0 if t >= JUMP else t / JUMP)), (JUMP,)
        f = rng.uniform(0.5, 3.0)
        return (lambda t: A * sign * np.sin(2 * np.pi * f * t)), ()
    if family == "random-field":
        A = rng.uniform(0.2, 1.0)
        c = rng.normal(size=(4, 3)) / np.outer(1.0 + np.arange(4), 1.0 + np.arange(3))
        f, ph = rng.uniform(0, 4, 3), rng.uniform(0, 2 * np.pi, 3)
        modes = np.cos(np.pi * np.arange(4)[:, None] * s[None])            # (4, N+1)
        tg = np.linspace(0, T, 301)
        raw = np.einsum("ij,is,tj->ts", c, modes, np.sin(2 * np.pi * f * tg[:, None] + ph))
        scale = A / np.abs(raw).max()
        # switched on at t = 0 over JUMP from the rest state's u = 0
        return (lambda t: scale * np.einsum("ij,is,j->s", c, modes, np.sin(2 * np.pi * f * t + ph))
                * (1.0 if t >= JUMP else t / JUMP)), (JUMP,)
    raise ValueError(family)


def draw_batch(seed: int, nodes: int, runs: int, T: float, dt: float = 1e-3, families=FAMILIES):
    """(params list, TabulatedControl (B, M, N+1), labels [(family, deactivation)]): ``runs`` cases
    at N = ``nodes``, families and deactivations in turn, controls from ``default_rng(seed)``. The
    table's times are the dt grid and every abrupt switch (its start and end), where each control
    is evaluated exactly (it is linear in t between them)."""
    from warp_softarm.dynamics.state import TabulatedControl
    from warp_softarm.model.params import make_params

    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, nodes + 1)
    params = {name: make_params(nodes, deactivate=d) for name, d in DEACTIVATIONS}
    funcs, extra, plist, labels = [], set(), [], []
    for r in range(runs):
        fam = families[r % len(families)]
        dname = DEACTIVATIONS[(r // len(families)) % len(DEACTIVATIONS)][0]
        u, ex = _draw_one(rng, fam, s, T)
        funcs.append(u)
        extra.update(ex)
        plist.append(params[dname])
        labels.append((fam, dname))
    grid = np.round(np.arange(int(round(T / dt)) + 1) * dt, 12)
    times = np.unique(np.concatenate([grid, [t for t in extra if t < T]]))
    values = np.array([[u(t) for t in times] for u in funcs])
    assert np.abs(values).max() <= 1.0 + 1e-12
    return plist, TabulatedControl(times, values), labels


def batch_run(plist, control, *, T: float, dt: float = 1e-3, integrator: str = "implicit", rtol=None,
              substeps: int | None = None, scheme: str = "midpoint"):
    """Either integrator as ``simulate`` builds it, on the whole batch, without stopping at the
    first arm that fails (``simulate`` raises there; the rollouts' status rows name every arm
    that stopped, and an arm never affects another): (tips (F, B, 2), NaN from an arm's stop on;
    per-arm stop time or NaN; step_counts() or None; the internal step)."""
    from warp_softarm.dynamics.explicit import MAX_NEWTON as EXPLICIT_NEWTON, Rollout
    from warp_softarm.dynamics.implicit import MAX_NEWTON, ImplicitRollout
    from warp_softarm.dynamics.state import initial_positions
    from warp_softarm.model.presets import PAPER_TARGET
    from warp_softarm.physics.table import build_model, choose_substeps, estimate_accurate_step, estimate_stable_step

    B = control.values.shape[0]
    model = build_model(plist)
    q0, targets = initial_positions(plist[0], B), np.array([PAPER_TARGET])
    if integrator == "explicit":
        k = choose_substeps(dt, estimate_stable_step(plist)) if substeps is None else substeps
        ro = Rollout(model, control, q0, targets=targets, dt=dt, substeps=k, max_newton=EXPLICIT_NEWTON)
        status_row = ro.status
    else:
        k = choose_substeps(dt, estimate_accurate_step(plist)) if substeps is None else substeps
        ro = ImplicitRollout(model, control, q0, targets=targets, dt=dt, substeps=k, max_newton=MAX_NEWTON, rtol=rtol,
                             scheme=scheme)
        status_row = ro._base.status
    n = int(round(T / dt))
    tips = np.full((n + 1, B, 2), np.nan)
    tips[0] = ro.measure()["tip"]
    for f in range(1, n + 1):
        ro.advance(1)
        status = status_row.numpy() != 0
        tips[f] = np.where(status[:, None], np.nan, ro.measure()["tip"])
    t_stop = np.full(B, np.nan)
    for arm in np.flatnonzero(np.isnan(tips[-1, :, 0])):
        t_stop[arm] = np.flatnonzero(np.isnan(tips[:, arm, 0]))[0] * dt
    return tips, t_stop, (ro.step_counts() if integrator == "implicit" else None), dt / k


def explicit_reference(plist, control, *, T: float, dt: float = 1e-3):
    """The explicit integrator at its default step; arms that diverge there (its stability rule is
    linearized about the straight shape, and these whips reach |v| ~ 70 m/s) again at 2x, then 4x
    its substeps. (tips (F, B, 2), per-arm substep factor (0: not even at 4x))."""
    from warp_softarm.dynamics.state import TabulatedControl
    from warp_softarm.physics.table import choose_substeps, estimate_stable_step

    k0 = choose_substeps(dt, estimate_stable_step(plist))
    tips, stop, _, _ = batch_run(plist, control, T=T, dt=dt, integrator="explicit")
    factor = np.ones(len(plist), dtype=int)
    for mult in (2, 4):
        bad = np.flatnonzero(np.isfinite(stop))
        if not bad.size:
            break
        sub = TabulatedControl(control.times, control.values[bad])
        t2, s2, _, _ = batch_run([plist[i] for i in bad], sub, T=T, dt=dt, integrator="explicit", substeps=mult * k0)
        tips[:, bad], stop[bad], factor[bad] = t2, s2, mult
    factor[np.isfinite(stop)] = 0        # 0: not even at 4x
    return tips, factor


def reference_error(plist, control, ref_tips, factor, arms, *, T: float, dt: float = 1e-3):
    """Per arm of ``arms``: the explicit reference's own time error, estimated as the largest tip
    difference between its run (``factor`` times the default substeps) and one at half that step
    (NaN elsewhere)."""
    from warp_softarm.dynamics.state import TabulatedControl
    from warp_softarm.physics.table import choose_substeps, estimate_stable_step

    k0 = choose_substeps(dt, estimate_stable_step(plist))
    out = np.full(len(plist), np.nan)
    arms = np.asarray(arms, dtype=int)
    for mult in np.unique(factor[arms]) if arms.size else ():
        sel = arms[factor[arms] == mult]
        sub = TabulatedControl(control.times, control.values[sel])
        th, _, _, _ = batch_run([plist[i] for i in sel], sub, T=T, dt=dt, integrator="explicit",
                                substeps=2 * max(int(mult), 1) * k0)
        out[sel] = tip_deviation(th, ref_tips[:, sel])
    return out


def allowed_deviation(ref_error):
    """The stated tolerance of a run's tip against the explicit reference: TIP_TOL, plus
    REF_FACTOR times the reference's own time error where that was measured."""
    return TIP_TOL + REF_FACTOR * np.nan_to_num(ref_error, nan=0.0)


def tip_deviation(tips, ref):
    """Per arm, max over the frames of |tip - tip_ref| (frames both have)."""
    d = np.linalg.norm(tips - ref, axis=-1)
    return np.nanmax(np.where(np.isnan(d), -np.inf, d), axis=0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--runs", type=int, nargs="+", default=[64, 64, 48, 32], help="runs per N (one batch)")
    ap.add_argument("--T", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=23)
    ap.add_argument("--rtol", type=float, default=None, help="default: DEFAULT_RTOL")
    ap.add_argument("--no-fixed", action="store_true", help="skip the fixed implicit step")
    ap.add_argument("--half", action="store_true", help="also the explicit at half its step (its own error)")
    ap.add_argument("--scheme", default="midpoint", help="the implicit step's scheme (dynamics/implicit.py SCHEMES)")
    args = ap.parse_args(argv)
    if len(args.runs) != len(args.nodes):
        ap.error("--runs needs one count per --nodes")

    from warp_softarm.runtime import quiet_warp

    quiet_warp()
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL

    rtol = DEFAULT_RTOL if args.rtol is None else args.rtol
    print(f"T = {args.T}, dt = 1e-3, float64, seed {args.seed}, rtol = {rtol:g}, scheme {args.scheme}; paper profiles; "
          f"{sum(args.runs)} runs (CPU s, compile excluded)\n")
    rows, cost = [], []
    for N, runs in zip(args.nodes, args.runs):
        seed = args.seed * 1000 + N
        plist, tab, labels = draw_batch(seed, N, runs, args.T)
        one = tab.__class__(tab.times[:2], tab.values[:1, :2])
        for kw in ({"integrator": "explicit"}, {"rtol": rtol, "scheme": args.scheme},
                   {"scheme": args.scheme}):   # compile / load the kernels first
            batch_run(plist[:1], one, T=1e-3, **kw)
        c0 = time.process_time()
        ex, factor = explicit_reference(plist, tab, T=args.T)
        c1 = time.process_time()
        tips, stop, counts, _ = batch_run(plist, tab, T=args.T, rtol=rtol, scheme=args.scheme)
        c2 = time.process_time()
        dev = tip_deviation(tips, ex)
        over = np.flatnonzero(dev > TIP_TOL)
        self_dev = reference_error(plist, tab, ex, factor, np.arange(runs) if args.half else over, T=args.T)
        c3 = time.process_time()
        fails_tol = dev > allowed_deviation(self_dev)
        fstop = np.full(runs, np.nan)
        c4 = c3
        if not args.no_fixed:
            _, fstop, _, _ = batch_run(plist, tab, T=args.T, scheme=args.scheme)
            c4 = time.process_time()
        cost.append((N, runs, c1 - c0, c3 - c2, c2 - c1, c4 - c3, counts, factor))
        for fam in FAMILIES:
            sel = np.array([lab[0] == fam for lab in labels])
            if not sel.any():
                continue
            d = dev[sel]
            worst = int(np.flatnonzero(sel)[np.argmax(d)])
            ffail = np.isfinite(fstop[sel])
            rows.append((N, fam, int(sel.sum()), int(np.isfinite(stop[sel]).sum()), d.max(),
                         f"{worst} ({labels[worst][1]})", np.median(d), int((d > TIP_TOL).sum()),
                         "-" if np.all(np.isnan(self_dev[sel])) else f"{np.nanmax(self_dev[sel]):.2e}",
                         int(fails_tol[sel].sum()),
                         int((factor[sel] != 1).sum()),
                         "-" if args.no_fixed else str(int(ffail.sum())),
                         f"{np.nanmin(fstop[sel]):.3f}" if ffail.any() else "-",
                         int(counts["rejected_steps"][sel].sum()), counts["min_step"][sel].min()))
        print(f"N = {N}: {runs} runs; adaptive failures {int(np.isfinite(stop).sum())}, fixed-step failures "
              f"{int(np.isfinite(fstop).sum())}, explicit needing 2x / 4x / more substeps "
              f"{int((factor == 2).sum())} / {int((factor == 4).sum())} / {int((factor == 0).sum())}; CPU s explicit "
              f"{c1 - c0:.1f} (its h/2 runs {c3 - c2:.1f}), adaptive {c2 - c1:.1f}, fixed {c4 - c3:.1f}", flush=True)
        for arm in np.flatnonzero(fails_tol):
            print(f"  beyond the tolerance: seed {seed}, N = {N}, arm {arm} {labels[arm]}: tip dev {dev[arm]:.3g}, "
                  f"allowed {allowed_deviation(self_dev)[arm]:.3g} (reference's own error {self_dev[arm]:.3g})")
        for arm in np.flatnonzero(np.isfinite(stop)):
            print(f"  adaptive stops: seed {seed}, N = {N}, arm {arm} {labels[arm]}, t = {stop[arm]:.3f}")
        for arm in np.flatnonzero(factor != 1):
            print(f"  explicit diverges at its default step: seed {seed}, N = {N}, arm {arm} {labels[arm]}; "
                  f"{'runs at %dx substeps' % factor[arm] if factor[arm] else 'not even at 4x'}")

    print(f"\ntolerance per run: {TIP_TOL:g} + {REF_FACTOR:g} x (the explicit's own error: its tip against its run at half "
          f"the step, measured where a run's deviation exceeds {TIP_TOL:g}{'' if not args.half else ', here on every run'})\n")
    print("| N | family | runs | adaptive fails | max tip dev vs explicit | (arm, deactivation) | median tip dev | "
          f"dev > {TIP_TOL:g} | explicit h/2 vs h (max, where measured) | beyond tolerance | explicit diverged at its step | "
          "fixed step fails | earliest fixed stop t | adaptive rejected | adaptive min step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        N, fam, n, nf, dmax, worst, dmed, nover, sd, nbeyond, nexp, ff, fst, rej, hmin = r
        print(f"| {N} | {fam} | {n} | {nf} | {dmax:.2e} | {worst} | {dmed:.2e} | {nover} | {sd} | {nbeyond} | {nexp} | "
              f"{ff} | {fst} | {rej} | {hmin:.3g} |")
    print("\n| N | runs | explicit CPU s | its h/2 runs CPU s | adaptive CPU s | accepted / rejected | fixed CPU s |")
    print("|---|---|---|---|---|---|---|")
    for N, runs, ce, ch, ca, cf, counts, factor in cost:
        print(f"| {N} | {runs} | {ce:.1f} | {ch:.1f} | {ca:.1f} | {int(counts['accepted_steps'].sum())} / "
              f"{int(counts['rejected_steps'].sum())} | {cf:.1f} |")


if __name__ == "__main__":
    main()
