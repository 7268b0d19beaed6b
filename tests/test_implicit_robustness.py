"""Issue 23's randomized robustness suite: the adaptive implicit step (DEFAULT_RTOL) never fails
where the explicit integrator runs, and its tip stays within the stated tolerance of it.

Controls from four families (smooth in s and t, abrupt in t with levels held >= 10 ms, bang-bang
in s, random smooth fields; |u| <= 1), the paper's profiles without a deactivated region, with
Test 2's and with Test 3's: benchmarks/bench_implicit_robustness.py (``draw_batch``; its
docstring). All runs of one N are one batch per integrator. The draws are sequential, so a test
with k runs at a seed has the controls of the benchmark's first k runs at that seed (seed = 23000 +
N); its control table's sample times (the dt grid and the batch's switches) are fewer, which moves
a sensitive whip's tip by ~1e-4 (N = 400 arm 21: 8.58e-3 alone against 8.52e-3 in the batch).

The tolerance (bench_implicit_robustness.TIP_TOL, REF_FACTOR, with their measurements): a run's
largest tip deviation from the explicit integrator is at most 5e-3 m, or where it is larger, 5e-3
plus 3 times the explicit's own error there (its tip against its run at half the step): the
abrupt and bang-bang controls whip the arm (|v| 44-74 m/s where examined), where the explicit at
its step is up to 0.16 from its own run at half the step (N = 50), no sharper a reference than that.
The explicit reference is the rollout at its default step, where an arm diverges there at 2x its
substeps (the benchmark's ``explicit_reference``; its stability rule is linearized about the
straight shape: one of the benchmark's 64 runs at N = 100 needs 2x).
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from warp_softarm.dynamics.implicit import DEFAULT_RTOL
from warp_softarm.dynamics.integrator import TabulatedControl, simulate

T = 0.3                   # s: long enough for the whips (those examined peak at t ~ 0.2-0.3), affordable at N = 400
LINK_TOL = 1e-12          # relative link-length error of the implicit step (Newton to round-off)


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_implicit_robustness.py"
    spec = importlib.util.spec_from_file_location("bench_implicit_robustness", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()


def _check_suite(nodes, runs, arms=None, scheme="midpoint"):
    """Draw the batch (seed 23000 + N, the benchmark's), run the explicit reference and the adaptive
    implicit step (``simulate``, one batched call: a failed arm raises SimulationDiverged naming it),
    and return the runs beyond their tolerance as (arm, family, deactivation, deviation, allowed)."""
    seed = 23000 + nodes
    plist, tab, labels = BENCH.draw_batch(seed, nodes, runs, T)
    if arms is not None:
        plist, labels = [plist[i] for i in arms], [labels[i] for i in arms]
        tab = TabulatedControl(tab.times, tab.values[list(arms)])
    assert {lab[0] for lab in labels} == set(BENCH.FAMILIES) or arms is not None
    ref, factor = BENCH.explicit_reference(plist, tab, T=T)
    assert np.all(factor > 0), "the explicit reference diverged even at 4x its substeps"
    traj = simulate(plist, tab, T=T, dt=1e-3, integrator="implicit", rtol=DEFAULT_RTOL, scheme=scheme)
    assert traj.t[-1] == pytest.approx(T)
    assert np.all(np.isfinite(traj.tip)) and np.max(traj.link_error) < LINK_TOL
    dev = BENCH.tip_deviation(traj.tip, ref)
    over = np.flatnonzero(dev > BENCH.TIP_TOL)
    allowed = BENCH.allowed_deviation(BENCH.reference_error(plist, tab, ref, factor, over, T=T))
    ids = range(len(labels)) if arms is None else arms
    return [(i, *labels[k], float(dev[k]), float(allowed[k])) for k, i in enumerate(ids) if dev[k] > allowed[k]]


def test_quick_sample_runs_and_follows_the_explicit():
    """12 runs at N = 50 (each family without a deactivated region, with Test 2's and with Test 3's)
    and 4 at N = 200 (each family once, no deactivated region): no failure, tips within tolerance."""
    for nodes, runs in ((50, 12), (200, 4)):
        bad = _check_suite(nodes, runs)
        assert not bad, f"N = {nodes}, seed {23000 + nodes}: (arm, family, deactivation, dev, allowed) {bad}"


def test_quick_sample_with_the_energy_consistent_step():
    """The same sample with the energy-consistent step (scheme = "energy", its one-solve adaptive
    estimate): no failure, tips within tolerance; and at the fixed step h = dt it runs every one of
    N = 50's 12 runs, where the midpoint rule's fixed step stops on 5 (measured)."""
    for nodes, runs in ((50, 12), (200, 4)):
        bad = _check_suite(nodes, runs, scheme="energy")
        assert not bad, f"N = {nodes}, seed {23000 + nodes}: (arm, family, deactivation, dev, allowed) {bad}"
    plist, tab, _ = BENCH.draw_batch(23050, 50, 12, T)
    _, stop_energy, _, _ = BENCH.batch_run(plist, tab, T=T, scheme="energy")
    _, stop_midpoint, _, _ = BENCH.batch_run(plist, tab, T=T)
    assert not np.isfinite(stop_energy).any(), stop_energy
    assert np.isfinite(stop_midpoint).any(), stop_midpoint


#: The slow suite: runs per N (the first runs of the benchmark's batches), sized to ~150 s on the
#: development machine's shared 2 cores: per arm (batched, T = 0.3) the explicit reference and the
#: adaptive step cost ~0.1 / 0.3 / 1.3 / 9.6 CPU s at N = 50 / 100 / 200 / 400
#: (bench_implicit_robustness.md). The benchmark runs 208.
SLOW_RUNS = {50: 64, 100: 56, 200: 24, 400: 4}
#: The benchmark's runs beyond their tolerance (all abrupt controls with Test 3's I): N -> (batch
#: size, arm, measured). Each at N = 100 and 200 is a strict xfail below, alone; N = 400's alone costs
#: ~70 s (a single arm has no lanes to share: explicit 12.5 s, adaptive 28 s, the reference's half step
#: 25 s), so it stays in the benchmark. The slow suite checks the others.
BEYOND = {
    100: (64, 57, "tip 5.0e-2 from the explicit, allowed 4.6e-2 (5e-3 + 3 x its own error 1.4e-2): a whip (|v| up to "
                  "74 m/s, tensions 1.4e4) where the explicit diverges at its default step and at 2x is itself 3.7e-2 "
                  "from the converged trajectory (the explicit at 16x and the implicit at rtol = 1e-8 agree to 1.6e-3); "
                  "the adaptive step is 4.0e-2 from it at DEFAULT_RTOL, 8.1e-3 at 1e-6, 3.3e-3 at 1e-7"),
    200: (48, 9, "tip 6.0e-3 from the explicit (its own error 9.5e-5), allowed 5.3e-3; 1.7e-3 at rtol = 1e-6, "
                 "4.2e-4 at 1e-7 (~rtol^0.6: the global error of the per-step control, not a failure to converge)"),
    400: (32, 21, "tip 8.5e-3 from the explicit (its own error 1.7e-5), allowed 5.05e-3; 3.9e-3 at rtol = 1e-6 "
                  "(the steps stay <= 1.25e-4 from the whip on, min 7.8e-6)"),
}


@pytest.mark.slow
@pytest.mark.parametrize("nodes", sorted(SLOW_RUNS))
def test_suite_runs_and_follows_the_explicit(nodes):
    """The first SLOW_RUNS[N] runs of the benchmark's batch at N: no failure of the adaptive step,
    every tip within its tolerance except the BEYOND run (the xfail below) where it is among them."""
    bad = [b for b in _check_suite(nodes, SLOW_RUNS[nodes]) if nodes not in BEYOND or b[0] != BEYOND[nodes][1]]
    assert not bad, f"N = {nodes}, seed {23000 + nodes}: (arm, family, deactivation, dev, allowed) {bad}"


@pytest.mark.slow
@pytest.mark.parametrize("nodes", [pytest.param(n, marks=pytest.mark.xfail(
    raises=AssertionError, strict=True,
    reason=f"issue 23, N = {n}, seed {23000 + n}, arm {BEYOND[n][1]} (abrupt, Test 3's I): {BEYOND[n][2]}"))
    for n in (100, 200)])
def test_beyond_tolerance_at_default_rtol(nodes):
    """The benchmark's runs beyond their tolerance at DEFAULT_RTOL, each alone (the batch's control
    table, so the same run bit for bit; a batch gives every arm its solo trajectory). The adaptive
    step runs them all; its tip error there is the per-step control's global error on a whip."""
    runs, arm, _ = BEYOND[nodes]
    bad = _check_suite(nodes, runs, arms=[arm])
    assert not bad, bad
