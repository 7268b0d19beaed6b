"""Closed-loop model predictive control (issue 13 part 3): the planner's initial state, the plant,
its disturbances, MPC against the open-loop optimum, ``softarm mpc``.

Small sizes (N = 10, T <= 0.6) keep these fast; nothing here is timed.
"""

import numpy as np
import pytest

#: as tests/test_control.py: tape vs central differences, fused/lanes vs tape
FD_STEP = 1e-5
FD_RTOL = 1e-6
ADJOINT_RTOL = 1e-10


def _params(nodes=10):
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    return params_from_preset(pr)


@pytest.fixture(scope="module")
def moving_state():
    """A state in motion (q, v on the constraint manifold) after 40 ms under a bending control."""
    from warp_softarm.dynamics.integrator import simulate

    p = _params()
    u = np.where(p.controlled, 0.8, 0.0)
    tr = simulate(p, u, T=0.04, dt=2e-3)
    q, v = tr.q[-1], tr.qdot[-1]
    assert np.max(np.abs(v)) > 0.1  # really moving
    return p, q, v


def test_initial_state_gradient_matches_tape_and_central_differences(moving_state):
    """DynamicObjective(initial_state=(q, v)) with v != 0: every path starts there; the lanes and
    fused gradients equal the tape's to 1e-10, the tape's equals central differences to 1e-6."""
    from warp_softarm.control.adjoint import DynamicObjective

    p, q, v = moving_state
    kw = dict(T=0.03, dt=2e-3, control_dt=6e-3, substeps=2, initial_state=(q, v))
    targets = np.array([[0.3563, -0.4423], [0.2, -0.8]])
    tape = DynamicObjective(p, targets, segment_intervals=4, adjoint="tape", **kw)
    rng = np.random.default_rng(3)
    u = 0.6 * rng.uniform(-1, 1, size=tape.control_shape) * tape.control_mask[:, None, :]
    parts, g_tape = tape.gradient(u)
    scale = np.max(np.abs(g_tape))
    for adjoint, seg in (("fused", 4), ("lanes", None)):
        other = DynamicObjective(p, targets, segment_intervals=seg, adjoint=adjoint, **kw)
        p_o, g_o = other.gradient(u)
        assert np.max(np.abs(g_o - g_tape)) <= ADJOINT_RTOL * scale, adjoint
        np.testing.assert_allclose(p_o.total_J, parts.total_J, rtol=1e-9)
        np.testing.assert_allclose(other.forward(u).total_J, parts.total_J, rtol=1e-9)
    for trial in range(2):
        d = rng.normal(size=u.shape) * tape.control_mask[:, None, :]
        fd = (tape.forward(u + FD_STEP * d).total_J - tape.forward(u - FD_STEP * d).total_J) / (2 * FD_STEP)
        an = np.sum(g_tape * d, axis=(1, 2))
        rel = np.abs(fd - an) / np.abs(an)
        assert np.all(rel < FD_RTOL), f"trial {trial}: tape {an}, central differences {fd}, rel {rel}"
    # the velocity matters: from rest at the same q the functional is another one
    rest = DynamicObjective(p, targets, adjoint="tape", **{**kw, "initial_state": (q, np.zeros_like(v))})
    assert np.all(np.abs(rest.forward(u).total_J - parts.total_J) > 1e-3 * np.abs(parts.total_J))


def test_plant_without_disturbance_is_simulate_bit_for_bit():
    """The undisturbed plant is integrator.simulate of the applied control, bit for bit; across a
    re-plan (set_control re-evaluates the forces) that hands over the same control, to round-off.
    A scale factor rescales the plant's own parameters only."""
    from warp_softarm.control.mpc import Plant, Scenario
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.dynamics.state import TabulatedControl

    p = _params()
    rng = np.random.default_rng(5)
    times = np.linspace(0.0, 0.04, 5)
    values = 0.8 * rng.uniform(-1, 1, size=(2, 5, p.nodes + 1)) * p.controlled[None, None]
    tgt = np.array([[0.3563, -0.4423], [0.2, -0.8]])
    tr = simulate(p, TabulatedControl(times, values), T=0.04, dt=2e-3, targets=tgt)
    for handover in (False, True):
        plant = Plant(p, [Scenario(), Scenario()], targets=tgt, dt=2e-3, substeps=tr.substeps)
        plant.set_control(times, values)
        plant.advance(8)
        if handover:
            plant.set_control(times, values)  # a re-plan that keeps the control
        plant.advance(12)
        run = plant.run()
        for key in ("q", "tip", "J_u", "J_v"):
            if handover:
                np.testing.assert_allclose(getattr(run, key), getattr(tr, key), rtol=0, atol=1e-13, err_msg=key)
            else:
                assert np.array_equal(getattr(run, key), getattr(tr, key)), key
        np.testing.assert_allclose(run.J_q, tr.J_q, rtol=1e-12, atol=1e-15)
    scaled = Plant(p, [Scenario(), Scenario(eps_scale=1.5, rho_scale=0.5)], targets=tgt, dt=2e-3)
    np.testing.assert_allclose(scaled.params[1].eps, 1.5 * p.eps, rtol=1e-14)
    np.testing.assert_allclose(scaled.params[1].rho, 0.5 * p.rho, rtol=1e-14)
    assert np.array_equal(scaled.params[0].eps, p.eps)


def _kick_plant(dt, scenarios, until):
    from warp_softarm.control.mpc import Plant

    p = _params()
    plant = Plant(p, scenarios, targets=[0.3563, -0.4423], dt=dt)
    plant.set_control(np.zeros(1), np.zeros((1, 1, p.nodes + 1)))  # a free arm: u = 0
    plant.advance(round(until / dt))
    return p, plant.run()


def test_impulse_and_load_move_the_kinetic_energy_by_the_first_order_amount():
    """A transverse kick dv on the joints with s >= 0.5 of the straight arm at rest gives kinetic
    energy 1/2 sum m_k dv^2 one interval later, up to an O(dt) friction loss (halving dt halves
    the error); a load F for a window w gives 1/2 sum (F w)^2 / m_k at its end (first order in w);
    the undisturbed arm stays at rest."""
    from warp_softarm.control.mpc import Impulse, Load, Scenario
    from warp_softarm.physics.table import joint_table

    dv, force, t_kick, window = 0.3, 0.05, 0.01, 0.004
    scenarios = [Scenario(), Scenario(impulse=Impulse(t_kick, (0.5, 1.0), (dv, 0.0))),
                 Scenario(load=Load((t_kick, t_kick + window), (0.5, 1.0), (force, 0.0)))]
    errors = []
    for dt in (1e-3, 5e-4):
        p, run = _kick_plant(dt, scenarios, t_kick + window)
        mass = joint_table(p)["mass"]
        on = p.s >= 0.5
        f_kick = round(t_kick / dt)
        assert np.all(run.J_v[:, 0] < 1e-25) and np.all(run.J_v[: f_kick + 1] < 1e-25)  # at rest (round-off)
        expected = 0.5 * np.sum(mass[on]) * dv**2
        errors.append(run.J_v[f_kick + 1, 1] / expected - 1.0)
        load_expected = 0.5 * np.sum((force * window) ** 2 / mass[on])
        assert abs(run.J_v[-1, 2] / load_expected - 1.0) < 0.05
    assert -0.01 < errors[0] < 0 and -0.01 < errors[1] < 0, errors  # a friction loss, small
    assert 1.7 < errors[0] / errors[1] < 2.3, errors  # first order in dt


#: The closed-loop runs of tests 1 and 2: N = 10, T = 1, plans of 0.3 s every 50 ms, 5 L-BFGS
#: iterations each; the target of the moving scenario goes 0.1 in x during [0.1, 0.4].
MPC_RUN = dict(T=1.0, dt=1e-3, tau=1e-4)


@pytest.fixture(scope="module")
def hold_run():
    from warp_softarm.control.mpc import MPCSettings, Scenario, TargetMotion, run_mpc

    scenarios = [Scenario(), Scenario(target_motion=TargetMotion((0.1, 0.0), 0.1, 0.4))]
    return run_mpc(_params(), scenarios, targets=[0.3563, -0.4423], start="hold",
                   settings=MPCSettings(horizon=0.3, replan_interval=0.05, iterations=5), **MPC_RUN)


def test_mpc_tracks_a_moving_target_at_least_2x_better_than_open_loop(hold_run):
    """Under a target moving by 0.1, the closed loop's integrated tip-target distance
    int |q(1,t) - q*(t)| dt is at least 2x lower than the open-loop optimum's (computed for the
    initial target, same optimizer, same number of L-BFGS iterations in all); it ends on the
    moved target, the open loop 0.1 away."""
    r = hold_run
    assert len(r.plans) == 20 and r.settings.open_loop_iterations == 100
    closed, opened = r.closed.integrated_distance()[1], r.open.integrated_distance()[1]
    assert opened >= 2.0 * closed, (closed, opened)
    assert r.closed.tracking_error[-1, 1] < 0.03
    assert abs(r.open.tracking_error[-1, 1] - 0.1) < 0.02
    np.testing.assert_allclose(r.closed.target[-1, 1], [0.4563, -0.4423], atol=1e-12)
    assert np.all(r.closed_parts.int_Jq[1] < r.open_parts.int_Jq[1])
    assert np.all(np.isfinite(r.replan_seconds)) and r.real_time_factor > 0


def test_mpc_without_disturbance_matches_open_loop_optimum(hold_run):
    """No disturbance, the arm holding the target at t = 0: MPC's J is the open-loop optimum's to
    within 5% (measured 0.1%). (From the straight rest shape the open-loop L-BFGS does not
    converge in the same budget and single runs are not repeatable, docs/control.md; not asserted.)
    The plant's J of the open-loop control is the optimizer's model value of it."""
    r = hold_run
    ratio = r.closed_parts.total_J[0] / r.open_parts.total_J[0]
    assert abs(ratio - 1.0) <= 0.05, (r.closed_parts.total_J[0], r.open_parts.total_J[0])
    np.testing.assert_allclose(r.open_parts.total_J[0], r.open_result.parts.total_J[0], rtol=1e-6)
    assert np.array_equal(r.open_u[0], r.open_u[1])  # one shared open-loop optimization


def _example_config():
    from pathlib import Path

    import warp_softarm

    return Path(warp_softarm.__file__).parent / "examples" / "mpc_moving_target.toml"


def test_cli_mpc_example_writes_results(tmp_path):
    """`softarm mpc` on the shipped example (shortened by flags): result.json holds the closed
    loop's and the open loop's J parts, the median re-plan time and the real-time factor;
    arrays.npz the per-scenario curves; the figure and the recording are written."""
    import json

    from warp_softarm.cli import main

    out = tmp_path / "mpc"
    rc = main(["mpc", "--config", str(_example_config()), "--nodes", "10", "--T", "0.2", "--horizon", "0.1",
               "--replan-interval", "0.05", "--iterations", "2", "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "result.json").read_text())
    for key in ("int_Jq", "int_Ju", "Jv_final", "total_J"):
        assert len(result[key]) == 5 and len(result["open_loop"][key]) == 5
        assert all(np.isfinite(result[key])) and all(np.isfinite(result["open_loop"][key]))
    assert result["replan_seconds"] > 0 and result["real_time_factor"] > 0
    assert result["plans"] == 4 and result["mpc"]["open_loop_iterations"] == 8 and result["mpc"]["start"] == "hold"
    assert result["scenarios"][1]["impulse"]["dv"] == [0.0, 0.3]
    # N = 10 <= PLAN_NODES: the plan is on the plant's grid
    assert result["plan_nodes"] == 10 and result["plan_integrator"] == "explicit" and result["plan_iterations"] == 2
    assert result["replan_seconds_max"] >= result["replan_seconds"]
    with np.load(out / "arrays.npz") as z:
        assert z["tracking_error_closed"].shape == z["tracking_error_open"].shape == (5, 201)
        assert z["effort_closed"].shape == (5, 201) and z["u_closed"].shape == (5, 201, 11)
        # the target moves in x from t = 0.1 on (the example's motion), 0.1 over [0.1, 0.4]
        np.testing.assert_allclose(z["target"][0, -1] - z["target"][0, 0], [0.1 / 3, 0.0], atol=1e-12)
    assert (out / "mpc_tracking.png").stat().st_size > 0 and (out / "recording.rrd").stat().st_size > 0


@pytest.mark.parametrize("text, field", [
    ("[mpc]\nhorizon = 2.0\n", "mpc.horizon"),                      # longer than T
    ("[mpc]\nreplan_interval = 0.0505\n", "mpc.replan_interval"),   # not a multiple of dt
    ("[mpc]\nsteps = 3\n", "mpc.steps"),
    ("[mpc]\nstart = 'moving'\n", "mpc.start"),
    ("[mpc]\nmethod = 'adam'\n", "mpc.method"),
    ("[mpc]\nplan_nodes = 3\n", "mpc.plan_nodes"),                  # below MIN_PLAN_NODES = 4
    ("[mpc]\nplan_nodes = 11\n", "mpc.plan_nodes"),                 # more links than the plant's 10
    ("[mpc]\nplan_nodes = 7.5\n", "mpc.plan_nodes"),                # not an integer
    ("[mpc]\nplan_nodes = '8'\n", "mpc.plan_nodes"),
    ("[mpc]\niterations = 0\n", "mpc.iterations"),                  # a plan needs >= 1 iteration
    ('integrator = "implicit"\nscheme = "energy"\n', "scheme"),     # plans differentiate the midpoint rule
    ("[disturbance]\nwind = 1.0\n", "disturbance.wind"),            # unknown disturbance kind
    ("[disturbance]\neps_scale = -1.0\n", "disturbance.eps_scale"),
    ("[disturbance]\nimpulse = { t = 0.1, dv = [0.1, 0.0] }\n", "disturbance.impulse.s"),
    ("[disturbance]\nload = { t = [0.1, 0.1005], s = [0.5, 1.0], force = [0.0, 1.0] }\n", "disturbance.load.t[1]"),
    ("[disturbance]\ntarget_motion = [{}, { by = [0.1], t = [0.0, 0.1] }]\n", "disturbance.target_motion[1].by"),
])
def test_cli_mpc_bad_config_exits_2_naming_the_field(tmp_path, capsys, text, field):
    from warp_softarm.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text('preset = "paper-dynamic-test2"\nnodes = 10\nT = 1.0\ndt = 1e-3\n' + text)
    assert main(["mpc", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-figures", "--no-recording"]) == 2
    assert f"invalid {field} = " in capsys.readouterr().err


# ------------------------------------------------------------------ the coarse planning arm (issue 22)
def _slope(sizes, errors):
    """The fitted order p of errors ~ C sizes^-p (log-log least squares)."""
    return -np.polyfit(np.log(sizes), np.log(errors), 1)[0]


def _smooth_control(params, amplitude=0.8):
    """A control smooth in s on the joints where it acts (u at the points where it acts)."""
    return np.where(params.controlled, amplitude * np.cos(2.5 * params.control_centroids), 0.0)


def test_restriction_of_a_fine_equilibrium_converges_at_second_order():
    """A coarse control u_c (plan_nodes = 20, 40, 80) prolonged to a fine arm (N = 320): the fine
    static equilibrium restricted to the coarse grid approaches the coarse equilibrium of u_c at
    second order in plan_nodes (fitted order >= 1.8; measured 1.9). The restriction keeps the
    links at length 1/plan_nodes and the velocities tangent to the constraints exactly, and is
    the identity at plan_nodes = N; the prolongation is a convex combination (rows sum to 1
    where the control acts, no negative weights)."""
    from warp_softarm.dynamics.state import control_transfer, restrict_state
    from warp_softarm.model.equilibrium import equilibrium_shape

    fine = _params(320)
    sizes, errors = [20, 40, 80], []
    for n in sizes:
        coarse = fine.with_nodes(n)
        u_c = _smooth_control(coarse)
        M = control_transfer(coarse, fine)
        assert np.all(M >= 0) and np.allclose(M.sum(axis=1), fine.controlled.astype(float), atol=1e-12)
        q_fine = equilibrium_shape(fine, M @ u_c)
        Q, _ = restrict_state(q_fine, np.zeros_like(q_fine), n)
        errors.append(np.max(np.linalg.norm(Q - equilibrium_shape(coarse, u_c), axis=-1)))
    order = _slope(sizes, errors)
    assert order >= 1.8, (errors, order)
    # exact constraints of a moving state, and the identity
    rng = np.random.default_rng(7)
    p = _params(12)
    q = equilibrium_shape(p, _smooth_control(p))
    d = np.diff(q, axis=0)
    v = np.concatenate([np.zeros((1, 2)), np.cumsum(rng.normal(size=12)[:, None] * d[:, ::-1] * [-1, 1], axis=0)])
    Q, V = restrict_state(q, v, 5)
    D, DV = np.diff(Q, axis=0), np.diff(V, axis=0)
    np.testing.assert_allclose(np.linalg.norm(D, axis=1), 1 / 5, rtol=1e-14)
    np.testing.assert_allclose(np.sum(D * DV, axis=1), 0.0, atol=1e-14)
    Q, V = restrict_state(q, v, 12)
    np.testing.assert_allclose(Q, q, atol=1e-14)
    np.testing.assert_allclose(V, v, atol=1e-12)


def test_prolonged_plan_on_the_fine_plant_converges_at_second_order():
    """A coarse plan (plan_nodes = 10, 20, 40: a control smooth in s, switched on smoothly over
    one 50 ms re-plan interval from straight rest) prolonged to the fine plant (N = 160) and
    simulated there: over the interval the restricted plant follows the coarse prediction, the
    largest position error converging at second order in plan_nodes (fitted order >= 1.7;
    measured 1.9), the tip too (>= 1.6; measured 1.8)."""
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.dynamics.state import TabulatedControl, control_transfer, restrict_state

    fine, T = _params(160), 0.05
    times = np.linspace(0.0, T, 51)
    ramp = np.sin(0.5 * np.pi * times / T) ** 2
    sizes, errors, tips = [10, 20, 40], [], []
    for n in sizes:
        coarse = fine.with_nodes(n)
        u_c = _smooth_control(coarse)
        u_f = control_transfer(coarse, fine) @ u_c
        plant = simulate(fine, TabulatedControl(times, ramp[:, None] * u_f), T=T, dt=1e-3)
        plan = simulate(coarse, TabulatedControl(times, ramp[:, None] * u_c), T=T, dt=1e-3)
        Q, _ = restrict_state(plant.q, plant.qdot, n)
        errors.append(np.max(np.linalg.norm(Q - plan.q, axis=-1)))
        tips.append(np.max(np.linalg.norm(plant.tip - plan.tip, axis=-1)))
    assert _slope(sizes, errors) >= 1.7, errors
    assert _slope(sizes, tips) >= 1.6, tips


def test_control_transfer_skips_sliver_cells():
    """At N = 10 the cell of s = 0.6 is [0.55, 0.65], inside I = [0.35, 0.65] up to a round-off
    sliver: its control moves nothing, so the prolonged control on the fine joints just past
    0.65 is its neighbour's (held), whatever value the sliver joint carries."""
    from warp_softarm.dynamics.state import control_transfer

    coarse, fine = _params(10), _params(50)
    k = 6
    assert coarse.controlled[k] and coarse.control_weights[k] < 1e-12
    M = control_transfer(coarse, fine)
    assert np.all(M[:, k] == 0.0)
    past = (fine.s > 0.65) & (fine.s < 0.70)
    np.testing.assert_allclose(M[past, k + 1], 1.0)


@pytest.fixture(scope="module")
def coarse_runs():
    """N = 40 plant, T = 0.5, 0.25 s plans every 50 ms of one L-BFGS iteration each (the real-time
    example's), the target moving 0.1 in x over [0.05, 0.3]: the default planning arm (20 links)
    and the plant's own grid."""
    from warp_softarm.control.mpc import MPCSettings, Scenario, TargetMotion, run_mpc

    scenarios = [Scenario(target_motion=TargetMotion((0.1, 0.0), 0.05, 0.3))]
    return {pn: run_mpc(_params(40), scenarios, targets=[0.3563, -0.4423], start="hold", T=0.5, dt=1e-3, tau=1e-4,
                        settings=MPCSettings(horizon=0.25, replan_interval=0.05, iterations=1, plan_nodes=pn))
            for pn in (None, 40)}


def test_planning_coarse_is_nearly_as_good_as_planning_fine(coarse_runs):
    """The closed loop's int J_q with the default plan_nodes (min(PLAN_NODES, N) = 20 links for
    the N = 40 plant) is within 10% of planning on the plant's grid (measured 1.8% lower) and at
    least 2x better than the open loop (measured 4.0x). A smaller configuration than the shipped
    N = 50 example (too slow for the suite: the fine plans take 0.3-1 s each), whose own numbers
    benchmarks/bench_mpc.py measures (there: 2% above, 6.6x better than the open loop)."""
    from warp_softarm.control.mpc import PLAN_NODES

    coarse, fine = coarse_runs[None], coarse_runs[40]
    assert coarse.plan_nodes == PLAN_NODES == 20 and fine.plan_nodes == 40
    assert coarse.plan_params[0].nodes == 20 and coarse.plans[0].u.shape[-1] == 41
    assert coarse.plans[0].u_plan.shape[-1] == 21
    jq_coarse, jq_fine = coarse.closed_parts.int_Jq[0], fine.closed_parts.int_Jq[0]
    assert abs(jq_coarse / jq_fine - 1.0) <= 0.10, (jq_coarse, jq_fine)
    assert coarse.open_parts.int_Jq[0] >= 2.0 * jq_coarse, (coarse.open_parts.int_Jq[0], jq_coarse)
    assert all(np.all(plan.iterations <= 1) for plan in coarse.plans)


@pytest.mark.parametrize("flags, field", [
    (["--plan-nodes", "3"], "--plan-nodes"),
    (["--plan-nodes", "11"], "--plan-nodes"),
    (["--iterations", "0"], "--iterations"),
    (["--nodes", "8"], "mpc.plan_nodes"),  # the config's plan_nodes = 9 > the overridden nodes
])
def test_cli_mpc_bad_plan_flags_exit_2_naming_the_field(tmp_path, capsys, flags, field):
    from warp_softarm.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('preset = "paper-dynamic-test2"\nnodes = 10\nT = 1.0\ndt = 1e-3\n[mpc]\nplan_nodes = 9\n')
    assert main(["mpc", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-figures", "--no-recording",
                 *flags]) == 2
    assert f"invalid {field} = " in capsys.readouterr().err


def test_cli_mpc_non_integer_plan_nodes_exits_2(tmp_path, capsys):
    from warp_softarm.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["mpc", "--config", str(_example_config()), "--out", str(tmp_path / "o"), "--plan-nodes", "7.5"])
    assert exc.value.code == 2 and "--plan-nodes" in capsys.readouterr().err


def test_cli_real_time_example_plans_on_the_coarse_arm(tmp_path):
    """The shipped real-time example (shortened: a 24-link plant, 0.1 s) plans on the default
    20-link arm and records the plan settings; the applied control lives on the plant's joints."""
    import json

    from warp_softarm.cli import main

    config = _example_config().parent / "mpc_real_time.toml"
    out = tmp_path / "rt"
    assert main(["mpc", "--config", str(config), "--nodes", "24", "--T", "0.1", "--horizon", "0.1", "--iterations",
                 "1", "--out", str(out), "--no-figures", "--no-recording"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["plan_nodes"] == 20 and result["nodes"] == 24 and result["plan_iterations"] == 1
    assert result["plan_integrator"] == "explicit" and result["mpc"]["replan_interval"] == 0.05
    assert result["real_time_factor"] > 0 and result["closed_loop_seconds"] > 0
    with np.load(out / "arrays.npz") as z:
        assert z["u_closed"].shape == (1, 101, 25)


def test_point_controls_plan_on_the_plant_grid_by_default():
    """An arm controlled on isolated points (paper Test 4's kind) has no grid transfer: the default
    plan_nodes falls back to the plant's N (N = 24 > PLAN_NODES), an explicit coarser one exits 2
    naming mpc.plan_nodes."""
    from warp_softarm.control.mpc import MPCSettings, Scenario, run_mpc
    from warp_softarm.errors import InputError
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr.update(nodes=24, controlled_points=[0.0, 0.25, 0.5, 0.75], deactivate=[[0.0, 1.0]])
    p = params_from_preset(pr)
    kw = dict(targets=[0.3563, -0.4423], T=0.05, dt=1e-3, settings_prefix="mpc.")
    r = run_mpc(p, [Scenario()], settings=MPCSettings(horizon=0.05, iterations=1, open_loop_iterations=0), **kw)
    assert r.plan_nodes == 24 and r.plan_params[0] is p
    with pytest.raises(InputError, match="mpc.plan_nodes"):
        run_mpc(p, [Scenario()], settings=MPCSettings(horizon=0.05, iterations=1, plan_nodes=12), **kw)
