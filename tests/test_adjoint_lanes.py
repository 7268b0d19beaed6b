"""The adjoint in vector lanes (issue 15): DynamicObjective(adjoint="lanes"), K arms per thread.

Checked against the wp.Tape replay (the reference) on random states: arms bent beyond alpha (the
curvature-constraint penalty acts from the first step), friction on, per-arm parameters and
targets, controls near and exactly at the bounds +-1, a coarse control grid, substeps and a
partial last segment; then central differences of J; then batch independence bit for bit (an
arm's gradient does not depend on which arms share its lanes); then the memory at B = 1024.
"""

import numpy as np
import pytest

from test_control import _stiff_params, _turning_angles

#: The lane adjoint and the tape differentiate the same replay; measured 7.0e-13 relative to the
#: largest entry with segments of 4, 3.5e-13 in one segment (float64; the friction and force passes
#: of the lanes sum in another order, which can move a projection's Newton count by one where the
#: residual is at the tolerance; 1.2e-13 with a fixed count).
LANES_VS_TAPE_RTOL = 1e-12
#: Central differences (float64, step 1e-5 on J ~ 1e2: truncation and round-off far below).
FD_STEP = 1e-5
FD_RTOL = 1e-6
ARMS = 5  # one full group of 4 float64 lanes and one padded group


def _arms(nodes=10):
    """ARMS Test 2 arms with their own omega and nu (alpha_k = l omega_k small: |u| ~ 1 bends past it)."""
    base = _stiff_params(nodes)
    return [base.with_profiles(omega=np.full(nodes + 1, 3.0 - 0.2 * i), nu=np.full(nodes + 1, 0.3 + 0.1 * i))
            for i in range(ARMS)]


def _random_start(plist, rng):
    """Rest states bent to turning angles up to 1.6 alpha_k (on the manifold: the penalty is active at t = 0)."""
    from warp_softarm.model.equilibrium import positions_from_turning_angles
    from warp_softarm.physics.table import joint_table

    q = []
    for p in plist:
        theta = rng.uniform(-1.6, 1.6, p.nodes + 1) * joint_table(p)["alpha"]
        theta[-1] = 0.0
        q.append(positions_from_turning_angles(theta, p.link_length))
    return np.stack(q)


def _objective(adjoint, plist, targets, q0, **kw):
    from warp_softarm.control.adjoint import DynamicObjective

    # 10 output intervals of 2 internal steps, control samples every 2 intervals: short enough that
    # the round-off of the two replays' sums (the lanes' friction and force passes against the
    # taped kernels) stays below 1e-12 of the gradient after the penalty's stiff transients
    args = dict(T=0.02, dt=2e-3, control_dt=4e-3, substeps=2)
    args.update(kw)
    obj = DynamicObjective(plist, targets, adjoint=adjoint, **args)
    obj.q0 = np.ascontiguousarray(q0)  # the start of every rollout (read when the pools are built)
    return obj


def _controls(obj, rng):
    """+-0.95 with noise, a share exactly at +-1 (the clamp's subgradient), zero off the mask."""
    u = 0.95 * np.sign(rng.normal(size=obj.control_shape)) + 0.04 * rng.uniform(-1, 1, size=obj.control_shape)
    u[:, ::3, ::4] = np.sign(u[:, ::3, ::4])
    return u * obj.control_mask[:, None, :]


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(15)
    plist = _arms()
    targets = rng.uniform([0.1, -0.8], [0.4, -0.4], size=(ARMS, 2))
    q0 = _random_start(plist, rng)
    tape = _objective("tape", plist, targets, q0, segment_intervals=4)
    u = _controls(tape, rng)
    return plist, targets, q0, u, rng


def test_states_have_friction_penalty_and_bounds_active(problem):
    from warp_softarm.physics.table import joint_table

    plist, targets, q0, u, _ = problem
    assert all(np.all(p.beta > 0) and np.all(p.gamma > 0) for p in plist)
    assert np.any(np.abs(u) == 1.0)
    for i, p in enumerate(plist):
        theta = _turning_angles(q0[i:i + 1])[0]  # theta_0 .. theta_{N-1}
        assert np.any(np.abs(theta) > joint_table(p)["alpha"][:-1])


@pytest.mark.parametrize("segments", [4, None])
def test_lane_gradient_equals_tape(problem, segments):
    """Segments of 4 intervals (the last one partial: 10 = 2 x 4 + 2) and the default split (one segment)."""
    plist, targets, q0, u, _ = problem
    lanes = _objective("lanes", plist, targets, q0, segment_intervals=segments)
    tape = _objective("tape", plist, targets, q0, segment_intervals=lanes.segment_intervals)
    assert lanes.lanes == 4 and tape.adjoint == "tape"
    parts_t, g_tape = tape.gradient(u)
    parts_l, g_lanes = lanes.gradient(u)
    scale = np.max(np.abs(g_tape))
    assert np.max(np.abs(g_lanes - g_tape)) <= LANES_VS_TAPE_RTOL * scale, np.max(np.abs(g_lanes - g_tape)) / scale
    np.testing.assert_allclose(lanes.taped_state_part, tape.taped_state_part, rtol=1e-12)
    np.testing.assert_allclose(parts_l.total_J, parts_t.total_J, rtol=1e-12)
    assert np.all(g_lanes[:, :, ~lanes.control_mask[0]] == 0.0)


def test_lane_gradient_matches_central_differences(problem):
    plist, targets, q0, u, rng = problem
    obj = _objective("lanes", plist, targets, q0, segment_intervals=4)
    _, grad = obj.gradient(u)
    for trial in range(2):
        d = rng.normal(size=u.shape) * obj.control_mask[:, None, :]
        d[np.abs(u) == 1.0] = 0.0  # central differences need the smooth side of the clip
        jp = obj.forward(u + FD_STEP * d).total_J
        jm = obj.forward(u - FD_STEP * d).total_J
        fd = (jp - jm) / (2 * FD_STEP)
        an = np.sum(grad * d, axis=(1, 2))
        assert np.all(np.abs(fd - an) <= FD_RTOL * np.abs(an)), (trial, an, fd)


def test_value_differentiated_is_the_line_search_value(problem):
    """With several segments the checkpoints come from the line search's own replay: its J equals
    the gradient's bit for bit, and a gradient right after a forward at the same u (the
    optimizers' accepted trial, checkpoints reused) equals a cold one bit for bit."""
    plist, targets, q0, u, _ = problem
    cold = _objective("lanes", plist, targets, q0, segment_intervals=4)
    parts_cold, g_cold = cold.gradient(u)
    warm = _objective("lanes", plist, targets, q0, segment_intervals=4)
    parts_fwd = warm.forward(u)
    runs = warm.stats["forward_runs"]
    parts_warm, g_warm = warm.gradient(u)
    assert warm.stats["forward_runs"] == runs
    assert np.array_equal(parts_fwd.total_J, parts_cold.total_J)
    assert np.array_equal(parts_warm.total_J, parts_cold.total_J)
    assert np.array_equal(g_warm, g_cold)
    # a different u is not served from the stored checkpoints
    _, g_other = warm.gradient(0.5 * u)
    assert not np.array_equal(g_other, g_cold)


def test_batch_independence_bit_for_bit(problem):
    """An arm's gradient is the same whichever arms share its lanes: the batch permuted (other
    groups and lanes, the padded group moved), and each arm in a batch of two (two lanes, the
    other arm's lane its only neighbour). A batch of one runs the one-arm kernel (equal to
    round-off: the tape tests)."""
    plist, targets, q0, u, _ = problem
    base = _objective("lanes", plist, targets, q0, segment_intervals=4)
    _, g = base.gradient(u)
    perm = np.array([4, 2, 0, 3, 1])
    shuffled = _objective("lanes", [plist[i] for i in perm], targets[perm], q0[perm], segment_intervals=4)
    _, g_perm = shuffled.gradient(u[perm])
    assert np.array_equal(g_perm, g[perm])
    for arm, other in ((0, 3), (4, 1)):
        rows = [arm, other]
        pair = _objective("lanes", [plist[i] for i in rows], targets[rows], q0[rows], segment_intervals=4)
        assert pair.lanes == 2
        _, g_pair = pair.gradient(u[rows])
        assert np.array_equal(g_pair[0], g[arm]), arm
    alone = _objective("lanes", plist[0], targets[0], q0[:1], segment_intervals=4)
    assert alone.lanes == 0
    _, g_alone = alone.gradient(u[:1])
    assert np.max(np.abs(g_alone[0] - g[0])) <= LANES_VS_TAPE_RTOL * np.max(np.abs(g[0]))


def test_memory_within_budget_at_batch_1024():
    """Paper size (N = 50, T = 2) at B = 1024: the per-step storage of a segment stays within
    FUSED_SEGMENT_BUDGET_BYTES, the checkpoints are two state rows per segment, and the whole
    backward holds < 2 GiB (docs/control.md)."""
    from warp_softarm.control.adjoint import FUSED_SEGMENT_BUDGET_BYTES, DynamicObjective
    from warp_softarm.model.presets import get_preset, params_from_preset

    pre = get_preset("paper-dynamic-test2")
    p = params_from_preset(pre)
    B = 1024
    obj = DynamicObjective([p] * B, pre["target"], T=2.0, dt=1e-3, tau=pre["tau"], batch=B)
    assert obj.adjoint == "lanes" and obj.lanes == 4
    mem = obj.memory_bytes()
    n1, item = p.nodes + 1, 8
    S = obj.segment_intervals * obj.substeps
    n_seg = -(-obj.n_intervals // obj.segment_intervals)
    assert n_seg > 1
    storage = B * ((S + 1) * n1 * 5 + S * n1 * 2) * item  # q, v, targets per state; lambda, mu per step
    assert storage <= FUSED_SEGMENT_BUDGET_BYTES
    assert mem["checkpoints"] == n_seg * B * n1 * 4 * item
    assert storage <= mem["segment_pool"] <= storage + 64 * B * n1 * item  # + the per-thread rows
    assert mem["total"] < 2 * 2**30


def test_diverged_lanes_are_inf_and_leave_their_neighbours_alone():
    """A step beyond the stability limit (h = 5e-3 > 4.5e-3 estimated, as in test_control): arms
    driven at +-1 diverge and get J = inf in the line-search forward (the plain one raises); arms at
    rest (u = 0) in the same groups keep the J they have without diverging neighbours."""
    from warp_softarm.control.adjoint import DynamicObjective
    from warp_softarm.errors import SimulationDiverged

    kw = dict(T=0.1, dt=5e-3, control_dt=0.01, substeps=1, adjoint="lanes")
    obj = DynamicObjective(_stiff_params(), [0.3, -0.5], batch=ARMS, **kw)
    u = np.sign(np.random.default_rng(1).normal(size=obj.control_shape)) * obj.control_mask[:, None, :]
    calm = np.array([1, 4])
    u[calm] = 0.0
    J = obj.forward(u, allow_divergence=True).total_J
    assert np.all(np.isinf(np.delete(J, calm))) and np.all(np.isfinite(J[calm]))
    with pytest.raises(SimulationDiverged):
        obj.forward(u)
    quiet = DynamicObjective(_stiff_params(), [0.3, -0.5], batch=2, **kw)
    assert np.array_equal(quiet.forward(u[calm]).total_J, J[calm])
