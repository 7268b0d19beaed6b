"""Issue 23's randomized robustness suite: the adaptive implicit step (DEFAULT_RTOL) never fails
where the explicit integrator runs, and its tip stays within the stated tolerance of it.

Controls from four families (smooth in s and t, abrupt in t with levels held >= 10 ms, bang-bang
in s, random smooth fields; |u| <= 1), the paper's profiles without a deactivated region, with
Test 2's and with Test 3's: benchmarks/bench_implicit_robustness.py (``draw_batch``; its
docstring). All runs of one N are one batch per integrator. The draws are sequential, so a test
with k runs at a seed is the first k runs of the benchmark's batch at that seed (seed = 23000 + N).

The tolerance (bench_implicit_robustness.TIP_TOL, REF_FACTOR, with their measurements): a run's
largest tip deviation from the explicit integrator is at most 5e-3 m, or where it is larger, 5e-3
plus 3 times the explicit's own error there (its tip against its run at half the step): the
abrupt and bang-bang controls whip the arm (|v| up to ~75 m/s), where either integrator at its
step is 1e-2 ... 1e-1 from a converged run, so the explicit is no sharper a reference than that.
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

T = 0.3                   # s: long enough for the whips (they start at t ~ 0.02-0.25), affordable at N = 400
LINK_TOL = 1e-12          # relative link-length error of the implicit step (Newton to round-off)


def _bench():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_implicit_robustness.py"
    spec = importlib.util.spec_from_file_location("bench_implicit_robustness", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()


def _check_suite(nodes, runs, arms=None):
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
    traj = simulate(plist, tab, T=T, dt=1e-3, integrator="implicit", rtol=DEFAULT_RTOL)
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


#: The slow suite: runs per N (the first runs of the benchmark's batches; sized to ~150 s on the
#: development machine's shared 2 cores, where the explicit reference costs ~0.03 / 0.15 / 0.4 / 3 CPU s
#: an arm at N = 50 / 100 / 200 / 400 over T = 0.3). The benchmark runs 208.
SLOW_RUNS = {50: 64, 100: 56, 200: 48, 400: 12}


@pytest.mark.slow
@pytest.mark.parametrize("nodes", sorted(SLOW_RUNS))
def test_suite_runs_and_follows_the_explicit(nodes):
    """The first SLOW_RUNS[N] runs of the benchmark's batch at N: no failure of the adaptive step,
    every tip within its tolerance (N = 100's arm 57, beyond it, is the xfail below)."""
    bad = _check_suite(nodes, SLOW_RUNS[nodes])
    assert not bad, f"N = {nodes}, seed {23000 + nodes}: (arm, family, deactivation, dev, allowed) {bad}"


@pytest.mark.xfail(raises=AssertionError, strict=True, reason=(
    "issue 23: on this whip (abrupt control, Test 3's I; |v| up to 74 m/s, tensions 1.4e4) the adaptive step at "
    "DEFAULT_RTOL runs but its tip is 4.0e-2 from the converged trajectory (the explicit at 16x its substeps and the "
    "implicit at rtol = 1e-8 agree to 1.6e-3; rtol = 1e-6: 8.1e-3, 1e-7: 3.3e-3), beyond 5e-3 + 3 x the explicit "
    "reference's own error (which diverges at its default step here and at 2x is itself 3.7e-2 off): the error per "
    "step is controlled, the global error on a sensitive whip is not"))
def test_sensitive_whip_within_tolerance_at_default_rtol():
    """N = 100, seed 23100, arm 57 of the benchmark's batch, alone (a batch gives every arm its solo run)."""
    bad = _check_suite(100, 58, arms=[57])
    assert not bad, bad
