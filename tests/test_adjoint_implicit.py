"""The implicit integrator's adjoint in the dynamic functional (issue 14):
DynamicObjective(integrator="implicit") against central differences with friction, the curvature
penalty and the control bounds active, and its use by the optimizer.

Tolerances are named at the top with their reason.
"""

import numpy as np
import pytest

from warp_softarm.control.adjoint import DynamicObjective
from warp_softarm.control.optimize import optimize_control
from warp_softarm.dynamics.state import initial_positions
from warp_softarm.errors import InputError
from warp_softarm.model.params import make_params
from warp_softarm.physics.table import joint_table
from warp_softarm.statics.grasp import Circle

GRAD_RTOL = 1e-6   # the bar: gradient vs central differences (float64)
ROUNDOFF = 1e-12   # fused / lanes vs the tape (float64; measured 1.2e-14 / 1.5e-14)
FD_EPS = 1e-6      # central-difference step in u (the solve is exact to ~1e-13: error ~1e-13/eps + eps^2)

N = 10


def _problem(adjoint="tape", batch=2, rows=None, **kw):
    """Arms started curved (the curvature penalty active on the first half of arm 0), the paper's
    friction, u sampled every 10 ms on T = 20 ms with entries beyond the bound |u| <= 1. ``rows``:
    which of the batch's arms to take (batch independence)."""
    p = make_params(N)
    b = np.arange(batch)
    kappa = np.stack([np.where(p.s < 0.5, 14.0 - 3 * i, 2.0 - i) * (-1) ** i for i in b])
    rng = np.random.default_rng(0)
    u = rng.uniform(-0.8, 0.8, (batch, 3, N + 1))
    u[0, :, 2] = 1.3  # beyond the bound: clipped in the dynamics and in J_u, zero derivative
    u[1, 1, 4] = -1.2
    targets = np.stack([[0.3 - 0.05 * i, -0.4 - 0.02 * i] for i in b])
    rows = b if rows is None else np.asarray(rows)
    q0 = initial_positions(p, batch, kappa)[rows]
    obj = DynamicObjective(p, targets[rows], T=0.02, dt=1e-3, control_dt=0.01, batch=len(rows),
                           initial_state=(q0, np.zeros_like(q0)), integrator="implicit", adjoint=adjoint, **kw)
    return p, q0, obj, u[rows] * obj.control_mask[:, None, :]


def test_penalty_and_friction_are_active():
    p, q0, obj, u = _problem()
    d = np.diff(np.concatenate([np.tile([[[0.0, 1.0 / N]]], (2, 1, 1)), q0], axis=1), axis=1)
    cos_theta = np.sum(d[:, :-1] * d[:, 1:], axis=-1) * N**2
    assert np.any(cos_theta[0] < joint_table(p)["cos_alpha"][:N] - 1e-3), "the curvature penalty is not active"
    assert p.beta.min() > 0 and p.gamma.min() > 0
    assert p.curvature_bound and np.any(np.abs(u) > 1.0)


def test_implicit_tape_gradient_matches_central_differences():
    """dJ/du (target, control cost, final kinetic energy) of the implicit rollout, by the taped
    implicit-function adjoint, within GRAD_RTOL of central differences of J."""
    _, _, obj, u = _problem()
    assert obj.substeps == 1 and obj.integrator == "implicit"
    parts, grad = obj.gradient(u)
    assert np.allclose(obj.forward(u).total_J, parts.total_J, rtol=1e-14, atol=0)
    for idx in [(0, 0, 3), (0, 1, 5), (1, 2, 7), (1, 1, 1), (0, 2, 9), (1, 0, 2), (1, 1, 4), (0, 1, 2)]:
        plus, minus = u.copy(), u.copy()
        plus[idx] += FD_EPS
        minus[idx] -= FD_EPS
        fd = (obj.forward(plus).total_J.sum() - obj.forward(minus).total_J.sum()) / (2 * FD_EPS)
        assert abs(grad[idx] - fd) <= GRAD_RTOL * max(abs(fd), 1e-12), (idx, grad[idx], fd)
    assert np.all(grad[0, :, 2] == 0.0)  # clipped at every time: no effect on J (u[1, 1, 4] is clipped in part)


def test_implicit_curves_agree_with_the_value():
    _, _, obj, u = _problem()
    parts, curves = obj.forward(u, curves=True)
    c = obj.frame_weights
    assert np.allclose(curves["J_q"] @ c, parts.int_Jq, rtol=1e-13)
    assert np.allclose(curves["J_v"][:, -1], parts.Jv_final, rtol=1e-13)


def test_obstacle_with_implicit_is_an_input_error():
    p = make_params(N)
    with pytest.raises(InputError, match="integrator"):
        DynamicObjective(p, T=0.01, dt=1e-3, integrator="implicit", obstacle=Circle(center=(0.5, -0.5), radius=0.1))
    with pytest.raises(InputError, match="integrator"):
        DynamicObjective(p, T=0.01, dt=1e-3, integrator="rk4")


def test_optimize_control_runs_the_implicit_objective():
    """A few L-BFGS iterations on the implicit objective lower J (the optimizer sees the same J as
    the gradient)."""
    p = make_params(N)
    obj = DynamicObjective(p, T=0.05, dt=1e-3, integrator="implicit")
    u0 = obj.constant_control(np.full(N + 1, 0.3))
    res = optimize_control(obj, u0, max_iterations=5)
    assert res.parts.total_J[0] < obj.forward(u0).total_J[0]


@pytest.mark.parametrize("adjoint, segment_intervals", [("fused", None), ("lanes", None), ("lanes", 7)])
def test_fused_implicit_adjoint_matches_the_tape(adjoint, segment_intervals):
    """control/kernels/implicit_adjoint.py (one arm per thread, vector lanes, three checkpoint segments)
    against the taped implicit-function adjoint: the same discrete adjoint to round-off."""
    _, _, tape, u = _problem("tape", batch=3)
    pt, gt = tape.gradient(u)
    _, _, obj, _ = _problem(adjoint, batch=3, segment_intervals=segment_intervals)
    assert obj._ikf is not None and (obj._ikf.lanes == 0) == (adjoint == "fused")
    assert -(-obj.n_intervals // obj.segment_intervals) == (3 if segment_intervals else 1)
    pf, gf = obj.gradient(u)
    assert np.allclose(pf.total_J, pt.total_J, rtol=ROUNDOFF, atol=0)
    assert np.max(np.abs(gf - gt)) <= ROUNDOFF * np.max(np.abs(gt))
    assert np.array_equal(obj.forward(u).total_J, pf.total_J)  # the line searches' value is the one differentiated


def test_lanes_gradient_matches_central_differences():
    _, _, obj, u = _problem("lanes")
    assert obj._ikf.lanes >= 2
    _, grad = obj.gradient(u)
    for idx in [(0, 0, 3), (1, 2, 7), (1, 1, 4), (0, 1, 2), (1, 0, 5)]:
        plus, minus = u.copy(), u.copy()
        plus[idx] += FD_EPS
        minus[idx] -= FD_EPS
        fd = (obj.forward(plus).total_J.sum() - obj.forward(minus).total_J.sum()) / (2 * FD_EPS)
        assert abs(grad[idx] - fd) <= GRAD_RTOL * max(abs(fd), 1e-12), (idx, grad[idx], fd)


def test_implicit_adjoint_batch_independence():
    """An arm's J and gradient do not depend on its lane or its group's other arms: five arms
    (groups of 4, the last padded) and the same arms permuted agree bit for bit; an arm alone (the
    one-arm kernel) agrees to round-off."""
    _, _, obj, u = _problem("lanes", batch=5)
    parts, grad = obj.gradient(u)
    perm = np.array([3, 0, 4, 2, 1])
    _, _, objp, up = _problem("lanes", batch=5, rows=perm)
    partsp, gradp = objp.gradient(up)
    assert np.array_equal(partsp.total_J, parts.total_J[perm]) and np.array_equal(gradp, grad[perm])
    for arm in (2, 4):
        _, _, alone, ua = _problem("lanes", batch=5, rows=[arm])
        pa, ga = alone.gradient(ua)
        assert np.allclose(pa.total_J, parts.total_J[arm], rtol=ROUNDOFF, atol=0)
        assert np.max(np.abs(ga[0] - grad[arm])) <= ROUNDOFF * np.max(np.abs(grad[arm]))


def test_softarm_control_integrator_flag(tmp_path):
    """softarm control --integrator implicit optimizes with the implicit dynamics and adjoint and records
    it in result.json; dynamic grasping (an obstacle) with it is an input error naming the flag."""
    import json

    from warp_softarm.cli import main

    out = tmp_path / "imp"
    assert main(["control", "--nodes", "10", "--T", "0.02", "--max-iterations", "2", "--integrator", "implicit",
                 "--no-figures", "--no-recording", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["integrator"] == "implicit" and result["substeps"] == 1
    assert result["total_J"] <= result["static"]["total_J"]
    code = main(["control", "--preset", "paper-test5", "--T", "0.02", "--integrator", "implicit", "--no-figures",
                 "--no-recording", "--out", str(tmp_path / "g")])
    assert code != 0


def test_softarm_control_scheme_flag(tmp_path, capsys):
    """softarm control --integrator implicit --scheme energy optimizes the energy-consistent map on the
    tape and records scheme and adjoint; --scheme with the explicit integrator exits 2 naming it."""
    import json

    from warp_softarm.cli import main

    out = tmp_path / "energy"
    assert main(["control", "--nodes", "10", "--T", "0.02", "--max-iterations", "2", "--integrator", "implicit",
                 "--scheme", "energy", "--no-figures", "--no-recording", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["scheme"] == "energy" and result["adjoint"] == "tape"
    assert result["total_J"] <= result["static"]["total_J"]
    assert main(["control", "--nodes", "10", "--T", "0.02", "--scheme", "energy", "--no-figures", "--no-recording",
                 "--out", str(tmp_path / "x")]) == 2
    assert "invalid --scheme " in capsys.readouterr().err


def test_softarm_mpc_plans_with_the_implicit_model(tmp_path):
    """softarm mpc --integrator implicit: the plans' model (DynamicObjective and its predictions) is the
    implicit integrator with its adjoint; the plants stay explicit; result.json says which."""
    import json
    from pathlib import Path

    import warp_softarm
    from warp_softarm.cli import main

    cfg = Path(warp_softarm.__file__).parent / "examples" / "mpc_moving_target.toml"
    out = tmp_path / "mpc"
    assert main(["mpc", "--config", str(cfg), "--nodes", "10", "--T", "0.1", "--horizon", "0.05",
                 "--replan-interval", "0.05", "--iterations", "2", "--integrator", "implicit", "--no-figures",
                 "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["integrator"] == "implicit" and result["substeps"] == 1 and result["plans"] == 2
    assert all(np.isfinite(result["total_J"])) and all(np.isfinite(result["open_loop"]["total_J"]))


def test_float32_implicit_gradient_follows_float64():
    """float32 (the plain rollout's Newton tolerances: the float64 ones are below its round-off) gives
    the float64 gradient to its precision (measured 4e-6 relative)."""
    _, _, o64, u = _problem("lanes")
    _, _, o32, _ = _problem("lanes", precision="float32")
    p64, g64 = o64.gradient(u)
    p32, g32 = o32.gradient(u)
    assert np.allclose(p32.total_J, p64.total_J, rtol=1e-5)
    assert np.max(np.abs(g32 - g64)) <= 1e-4 * np.max(np.abs(g64))


def test_implicit_gradient_from_a_moving_state():
    """From a state in motion (a receding-horizon plan's start, control/mpc.py): lanes against the tape
    to round-off and against central differences."""
    from warp_softarm.dynamics.integrator import simulate

    p = make_params(N)
    tr = simulate(p, np.where(p.controlled, 0.8, 0.0), T=0.04, dt=2e-3)
    q, v = tr.q[-1], tr.qdot[-1]
    assert np.max(np.abs(v)) > 0.1
    kw = dict(T=0.02, dt=1e-3, control_dt=0.01, initial_state=(q, v), integrator="implicit")
    tape, lanes = DynamicObjective(p, **kw, adjoint="tape"), DynamicObjective(p, **kw)
    u = np.random.default_rng(1).uniform(-0.5, 0.5, lanes.control_shape) * lanes.control_mask[:, None, :]
    pt, gt = tape.gradient(u)
    pl, gl = lanes.gradient(u)
    assert np.allclose(pl.total_J, pt.total_J, rtol=ROUNDOFF, atol=0)
    assert np.max(np.abs(gl - gt)) <= ROUNDOFF * np.max(np.abs(gt))
    for idx in [(0, 0, 3), (0, 1, 6), (0, 2, 8)]:
        plus, minus = u.copy(), u.copy()
        plus[idx] += FD_EPS
        minus[idx] -= FD_EPS
        fd = (lanes.forward(plus).total_J[0] - lanes.forward(minus).total_J[0]) / (2 * FD_EPS)
        assert abs(gl[idx] - fd) <= GRAD_RTOL * abs(fd), (idx, gl[idx], fd)


@pytest.mark.parametrize("segment_intervals", [None, 7])
def test_gradient_after_the_line_search_forward_reuses_its_steps(segment_intervals):
    """After forward(u) (a line search's accepted trial) the gradient at u reuses the replay's
    checkpoints and its last segment's steps (no recompute there): the same bits as a cold gradient."""
    _, _, cold, u = _problem("lanes", batch=3, segment_intervals=segment_intervals)
    pc, gc = cold.gradient(u)
    _, _, warm, _ = _problem("lanes", batch=3, segment_intervals=segment_intervals)
    warm.forward(u + 0.01 * warm.control_mask[:, None, :])  # another u first: nothing stale is reused
    warm.forward(u)
    pw, gw = warm.gradient(u)
    assert np.array_equal(pw.total_J, pc.total_J) and np.array_equal(gw, gc)
    pw2, gw2 = warm.gradient(u)  # again (one segment: the storage still holds u's steps)
    assert np.array_equal(pw2.total_J, pc.total_J) and np.array_equal(gw2, gc)
    other = u.copy()
    other[0, 1, 3] += 0.05
    _, g_other = warm.gradient(other)
    _, _, fresh, _ = _problem("lanes", batch=3, segment_intervals=segment_intervals)
    assert np.array_equal(g_other, fresh.gradient(other)[1])


def test_with_converging_step_refines_where_the_newton_solve_fails():
    """u = 1 switched on at t = 0 from the straight arm (N = 50, Test 2's I) is too violent for the
    implicit step at h = 1e-3: the fixed-step rollout diverges (J = inf for the line searches, an
    error for the gradient); with_converging_step takes the whole horizon at h / 2, where it converges;
    an explicit objective is returned as it is."""
    from warp_softarm.errors import SimulationDiverged
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = 50
    p = params_from_preset(pr)
    obj = DynamicObjective(p, T=0.03, dt=1e-3, integrator="implicit")
    u = obj.constant_control(np.full(51, 1.0))
    assert obj.substeps == 1 and np.isinf(obj.forward(u, allow_divergence=True).total_J[0])
    with pytest.raises(SimulationDiverged, match="implicit step h = 0.001"):
        obj.gradient(u)
    fine = obj.with_converging_step(u)
    assert fine.substeps == 2 and np.isfinite(fine.gradient(u)[1]).all()
    explicit = DynamicObjective(p, T=0.03, dt=1e-3)
    assert explicit.with_converging_step(u) is explicit


def test_per_arm_parameters():
    """B different arms (friction, density, a deactivation set) in one implicit objective: lanes and
    fused against the tape to round-off (measured 2.5e-14, 3.1e-14)."""
    ps = [make_params(N), make_params(N, beta=0.5, gamma=0.02, rho=1.5), make_params(N, deactivate=[(0.3, 0.6)])]
    kw = dict(T=0.02, dt=1e-3, control_dt=0.01, integrator="implicit")
    tape = DynamicObjective(ps, **kw, adjoint="tape")
    u = np.random.default_rng(3).uniform(-0.9, 0.9, tape.control_shape) * tape.control_mask[:, None, :]
    pt, gt = tape.gradient(u)
    for adjoint in ("lanes", "fused"):
        pl, gl = DynamicObjective(ps, **kw, adjoint=adjoint).gradient(u)
        assert np.allclose(pl.total_J, pt.total_J, rtol=ROUNDOFF, atol=0)
        assert np.max(np.abs(gl - gt)) <= ROUNDOFF * np.max(np.abs(gt))


# --- adaptive steps (issue 23, item 5): the differentiated map replays the accepted step sequence
ADAPTIVE_RTOL = 1e-6     # _problem's arms at this rtol: each arm has rejections, arm 1 shrinks and regrows
ADAPTIVE_FD_EPS = 1e-4   # 4x more and smaller solves than the fixed step: their round-off in J (~1e-13 of J)
                         # gives 1e-6 relative noise at eps = 1e-6 (measured 1.1e-6), 5e-9 at 1e-4 (eps^2 ~1e-8)
REPLAY_TIP = 1e-9        # the replay's final tip against the adaptive rollout's (each step solved to <= 1e-10 l: measured 1.1e-10 over the steps)


def test_adaptive_schedule_has_rejections_and_is_replayed():
    """With rtol the objective records each arm's accepted steps (levels, H = h / 2^level, each taken as
    two halves): here rejections in both arms, arm 1's steps shrink and grow back; the taped replay
    of that sequence ends where the adaptive rollout ends; a held all-h sequence is the fixed step's
    map at 2 substeps (its halves), bit for bit."""
    from warp_softarm.dynamics.implicit import ImplicitRollout

    _, _, obj, u = _problem("tape", rtol=ADAPTIVE_RTOL)
    assert obj.rtol == ADAPTIVE_RTOL
    ro = ImplicitRollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt, substeps=obj.substeps,
                         lanes=0, rtol=ADAPTIVE_RTOL, schedule_capacity=1000)
    ro.advance(obj.n_intervals)
    ro.check()
    counts, levels = ro.step_counts(), obj.schedules(u)
    assert np.all(counts["rejected_steps"] > 0), counts
    assert [len(s) for s in levels] == counts["accepted_steps"].tolist()
    assert np.any(np.diff(levels[1]) > 0) and np.any(np.diff(levels[1]) < 0), levels[1]   # shrinks, grows back
    assert [obj.step / 2.0 ** s.max() for s in levels] == counts["min_step"].tolist()
    parts, curves = obj.forward(u, curves=True)
    tip = ro.state.q.numpy()[:, -1]
    assert np.max(np.abs(curves["tip"][:, -1] - tip)) < REPLAY_TIP
    obj.hold_schedules(schedules=[np.zeros(obj.n_intervals, dtype=int)] * 2)
    ph, gh = obj.gradient(u)
    _, _, fixed, _ = _problem(substeps=2)
    pf, gf = fixed.gradient(u)
    assert np.array_equal(ph.total_J, pf.total_J) and np.array_equal(gh, gf)


@pytest.mark.parametrize("adjoint", ["tape", "fused"])
def test_adaptive_gradient_matches_central_differences(adjoint):
    """dJ/du through the adaptive step sequence (rejections in both arms), taped and fused, within
    GRAD_RTOL of central differences of J with that sequence held (a rejection moving with u would
    make J jump)."""
    _, _, obj, u = _problem(adjoint, rtol=ADAPTIVE_RTOL)
    parts, grad = obj.gradient(u)
    held = obj.hold_schedules(u)
    assert all(np.array_equal(a, b) for a, b in zip(held, obj.schedules(u)))
    assert np.array_equal(obj.forward(u).total_J, parts.total_J)   # the value differentiated
    for idx in [(0, 0, 3), (0, 1, 5), (1, 2, 7), (1, 1, 1), (0, 2, 9), (1, 0, 2), (1, 1, 4), (0, 1, 2)]:
        plus, minus = u.copy(), u.copy()
        plus[idx] += ADAPTIVE_FD_EPS
        minus[idx] -= ADAPTIVE_FD_EPS
        fd = (obj.forward(plus).total_J.sum() - obj.forward(minus).total_J.sum()) / (2 * ADAPTIVE_FD_EPS)
        assert abs(grad[idx] - fd) <= GRAD_RTOL * max(abs(fd), 1e-12), (idx, grad[idx], fd)
    assert np.all(grad[0, :, 2] == 0.0)


@pytest.mark.parametrize("run_steps", [None, 7])
def test_adaptive_fused_adjoint_matches_the_tape(run_steps, monkeypatch):
    """adjoint="fused" with rtol (per arm, each run of one step size a segment_adjoint launch: forward for
    the runs' checkpoints, backward in reverse) against the tape through the same step sequences:
    J and the gradient to ROUNDOFF (measured 1.1e-13 and 3.2e-13), also with the runs cut every 7
    steps (implicit_taped.RUN_STEPS); the line searches' value is the one differentiated."""
    if run_steps is not None:
        from warp_softarm.control.kernels import implicit_taped

        monkeypatch.setattr(implicit_taped, "RUN_STEPS", run_steps)
    _, _, tape, u = _problem("tape", rtol=ADAPTIVE_RTOL, batch=3)
    _, _, fused, _ = _problem("fused", rtol=ADAPTIVE_RTOL, batch=3)
    pt, gt = tape.gradient(u)
    pf, gf = fused.gradient(u)
    assert np.allclose(pf.total_J, pt.total_J, rtol=ROUNDOFF, atol=0)
    assert np.max(np.abs(gf - gt)) <= ROUNDOFF * np.max(np.abs(gt))
    assert np.array_equal(fused.forward(u).total_J, pf.total_J)


@pytest.mark.parametrize("adjoint", ["tape", "fused"])
def test_adaptive_gradient_batch_independence(adjoint):
    """An arm's adaptive step sequence, J and gradient do not depend on the other arms, bit for bit:
    three arms, the same permuted, and each alone."""
    _, _, obj, u = _problem(adjoint, rtol=ADAPTIVE_RTOL, batch=3)
    parts, grad = obj.gradient(u)
    levels = obj.schedules(u)
    perm = np.array([2, 0, 1])
    _, _, objp, up = _problem(adjoint, rtol=ADAPTIVE_RTOL, batch=3, rows=perm)
    pp, gp = objp.gradient(up)
    assert np.array_equal(pp.total_J, parts.total_J[perm]) and np.array_equal(gp, grad[perm])
    for arm in range(3):
        _, _, alone, ua = _problem(adjoint, rtol=ADAPTIVE_RTOL, batch=3, rows=[arm])
        pa, ga = alone.gradient(ua)
        assert np.array_equal(alone.schedules(ua)[0], levels[arm])
        assert np.array_equal(pa.total_J, parts.total_J[arm:arm + 1]) and np.array_equal(ga[0], grad[arm])


def test_adaptive_objective_input_errors():
    p = make_params(N)
    assert DynamicObjective(p, T=0.01, dt=1e-3, integrator="implicit", rtol=1e-5).adjoint == "fused"   # the default
    with pytest.raises(InputError, match="adjoint"):
        DynamicObjective(p, T=0.01, dt=1e-3, integrator="implicit", rtol=1e-5, adjoint="lanes")
    with pytest.raises(InputError, match="rtol"):
        DynamicObjective(p, T=0.01, dt=1e-3, rtol=1e-5)
    with pytest.raises(InputError, match="rtol"):
        DynamicObjective(p, T=0.01, dt=1e-3, integrator="implicit", rtol=-1.0)


def test_softarm_control_rtol_flag(tmp_path):
    """softarm control --integrator implicit --rtol: the objective's rollouts take adaptive steps and its
    gradient the tape through them; result.json reports rtol and u^d's steps; a bad rtol, or rtol
    with the explicit integrator, exits 2."""
    import json

    from warp_softarm.cli import main

    out = tmp_path / "adaptive"
    args = ["control", "--nodes", "10", "--T", "0.02", "--max-iterations", "2", "--no-figures", "--no-recording"]
    assert main(args + ["--integrator", "implicit", "--rtol", "1e-6", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["integrator"] == "implicit" and result["rtol"] == 1e-6 and result["adjoint"] == "fused"
    assert result["accepted_steps"] > 20 and result["min_step"] < 1e-3   # 20 output intervals: steps below dt
    assert result["total_J"] <= result["static"]["total_J"]
    assert main(args + ["--integrator", "implicit", "--rtol", "-1", "--out", str(tmp_path / "b")]) == 2
    assert main(args + ["--rtol", "1e-5", "--out", str(tmp_path / "c")]) == 2


def test_softarm_mpc_plans_with_adaptive_implicit_steps(tmp_path):
    """softarm mpc --integrator implicit --rtol: the plans' objective takes the adaptive steps (its
    gradient the tape through them), result.json says so; --rtol with explicit plans exits 2."""
    import json
    from pathlib import Path

    import warp_softarm
    from warp_softarm.cli import main

    cfg = Path(warp_softarm.__file__).parent / "examples" / "mpc_moving_target.toml"
    args = ["mpc", "--config", str(cfg), "--nodes", "10", "--T", "0.1", "--horizon", "0.05", "--replan-interval",
            "0.05", "--iterations", "2", "--no-figures"]
    out = tmp_path / "mpc"
    assert main(args + ["--integrator", "implicit", "--rtol", "1e-6", "--out", str(out)]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["plan_integrator"] == "implicit" and result["plan_rtol"] == 1e-6 and result["plans"] == 2
    assert all(np.isfinite(result["total_J"])) and all(np.isfinite(result["open_loop"]["total_J"]))
    assert main(args + ["--rtol", "1e-6", "--out", str(tmp_path / "e")]) == 2


def test_adaptive_gradient_where_the_fixed_step_stops_at_200_nodes():
    """Issue 23's N = 200 case (paper profiles, u = 0.9 sin(pi t), T = 0.45): the fixed-step objective
    diverges (J = inf); with rtol = DEFAULT_RTOL its value and gradient exist (measured 1131 accepted
    steps, levels 0-4) and the largest gradient entry is within GRAD_RTOL of central differences
    with the sequence held (measured 9.0e-9)."""
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL

    p = make_params(200)
    kw = dict(T=0.45, dt=1e-3, control_dt=0.01, integrator="implicit")
    obj = DynamicObjective(p, **kw, rtol=DEFAULT_RTOL)
    u = 0.9 * np.sin(np.pi * obj.control_times)[None, :, None] * obj.control_mask[:, None, :]
    assert np.isinf(DynamicObjective(p, **kw).forward(u, allow_divergence=True).total_J[0])
    levels = obj.hold_schedules(u)[0]
    assert levels.max() >= 3 and levels.min() == 0
    _, grad = obj.gradient(u)
    assert np.all(np.isfinite(grad))
    idx = np.unravel_index(np.argmax(np.abs(grad)), grad.shape)
    plus, minus = u.copy(), u.copy()
    plus[idx] += ADAPTIVE_FD_EPS
    minus[idx] -= ADAPTIVE_FD_EPS
    fd = (obj.forward(plus).total_J[0] - obj.forward(minus).total_J[0]) / (2 * ADAPTIVE_FD_EPS)
    assert abs(grad[idx] - fd) <= GRAD_RTOL * abs(fd), (idx, grad[idx], fd)


@pytest.mark.parametrize("rtol", [None, ADAPTIVE_RTOL])
def test_energy_scheme_gradient_matches_central_differences(rtol):
    """scheme = "energy" (the energy-consistent step; its default adjoint is the tape): dJ/du within
    GRAD_RTOL of central differences of J, at the fixed step and through an adaptive sequence (held);
    its value is the energy-consistent rollout's (the tip where ImplicitRollout(scheme="energy")
    ends), not the midpoint rule's; the fused and lanes adjoints refuse it by name."""
    from warp_softarm.dynamics.implicit import ImplicitRollout

    _, _, obj, u = _problem(None, scheme="energy", rtol=rtol)
    assert obj.adjoint == "tape" and obj.scheme == "energy"
    parts, grad = obj.gradient(u)
    eps = FD_EPS if rtol is None else ADAPTIVE_FD_EPS
    if rtol is not None:
        obj.hold_schedules(u)
    for idx in [(0, 0, 3), (0, 1, 5), (1, 2, 7), (1, 1, 1), (0, 2, 9), (1, 0, 2), (1, 1, 4), (0, 1, 2)]:
        plus, minus = u.copy(), u.copy()
        plus[idx] += eps
        minus[idx] -= eps
        fd = (obj.forward(plus).total_J.sum() - obj.forward(minus).total_J.sum()) / (2 * eps)
        assert abs(grad[idx] - fd) <= GRAD_RTOL * max(abs(fd), 1e-12), (idx, grad[idx], fd)
    if rtol is None:
        ro = ImplicitRollout(obj.model, obj.tabulated(u), obj.q0, targets=obj.targets, dt=obj.dt,
                             substeps=obj.substeps, lanes=0, scheme="energy")
        ro.advance(obj.n_intervals)
        _, curves = obj.forward(u, curves=True)
        assert np.max(np.abs(curves["tip"][:, -1] - ro.state.q.numpy()[:, -1])) < REPLAY_TIP
        _, _, mid, _ = _problem()
        assert np.max(np.abs(mid.forward(u).total_J - parts.total_J)) > 1e-9 * np.max(parts.total_J)
    for adjoint in ("fused", "lanes"):
        with pytest.raises(InputError, match="adjoint"):
            _problem(adjoint, scheme="energy")
