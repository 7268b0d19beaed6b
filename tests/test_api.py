"""The notebook API: every result is a Solution (len, converged, to_dict, row, take), batch-first
except the trajectory's time series, and a taken sub-batch is what solving those instances alone gives."""

import dataclasses

import numpy as np
import pytest

import warp_softarm as ws
from warp_softarm.model.solution import Solution

TARGETS = np.array([[0.3563, -0.4423], [0.5, -0.3], [-0.2, -0.7]])


@pytest.fixture(scope="module")
def reach():
    params = [ws.make_params(20), ws.make_params(20, deactivate="0.35:0.65"), ws.make_params(20)]
    return params, ws.solve_reach(params, TARGETS, n_starts=3)


def test_results_share_the_base():
    for cls in (ws.ReachSolution, ws.GraspSolution, ws.Trajectory):
        assert issubclass(cls, Solution) and issubclass(cls, ws.Solution)


def test_reach_columns_rows_and_frame(reach):
    _, sol = reach
    assert len(sol) == sol.batch == 3
    cols = sol.to_dict()
    for name in ("cost", "control_cost", "distance_cost", "reach_error", "kkt_residual", "converged", "iterations",
                 "best_start", "starts_abandoned", "tip_x", "tip_y", "target_x", "target_y", "max_abs_kappa"):
        assert cols[name].shape == (3,), name
    np.testing.assert_array_equal(cols["cost"], sol.cost)
    np.testing.assert_array_equal(cols["tip_y"], sol.tip[:, 1])
    np.testing.assert_array_equal(cols["target_x"], TARGETS[:, 0])
    np.testing.assert_array_equal(cols["max_abs_kappa"], np.abs(sol.kappa).max(axis=1))
    row = sol.row(1)
    assert row["cost"] == float(sol.cost[1]) and isinstance(row["converged"], bool)
    assert isinstance(row["iterations"], int)
    assert sol.row(-1) == sol.row(2)
    frame = sol.to_dataframe()
    assert frame.shape[0] == 3 and frame.index.name == "instance"
    np.testing.assert_array_equal(frame["reach_error"].to_numpy(), sol.reach_error)
    # summary (result.json) and to_dict agree on the shared keys
    summary, row2 = sol.summary(2), sol.row(2)
    for key in ("cost", "reach_error", "kkt_residual", "iterations", "max_abs_kappa", "converged"):
        assert summary[key] == row2[key], key
    with pytest.raises(IndexError):
        sol.row(3)
    with pytest.raises(TypeError):
        sol.row(0.5)


def test_take_is_solving_those_instances_alone(reach):
    params, sol = reach
    sub = sol.take([2, 1])
    alone = ws.solve_reach([params[2], params[1]], TARGETS[[2, 1]], n_starts=3)
    assert type(sub) is ws.ReachSolution and len(sub) == 2
    for f in dataclasses.fields(sol):
        a, b = getattr(sub, f.name), getattr(alone, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=f.name)
        else:
            assert a == b, f.name
    np.testing.assert_array_equal(sub.s, sol.s)  # shared: kept whole
    one = sol.take(1)
    assert len(one) == 1 and one.u.shape == (1, 21) and one.row(0) == sol.row(1)
    np.testing.assert_array_equal(sol.take(slice(None, None, -1)).cost, sol.cost[::-1])
    mask = np.array([True, False, True])
    np.testing.assert_array_equal(sol.take(mask).target, TARGETS[mask])
    with pytest.raises(IndexError):
        sol.take(np.array([True, False]))


def test_grasp_solution_columns_and_take():
    params = ws.make_params(20)
    objects = [ws.Circle((0.3, -0.5), 0.1), ws.Rectangle((0.25, -0.55), 0.08)]
    weight = ws.GraspWeight(intervals=((0.5, 1.0),))
    sol = ws.solve_grasp(params, objects, weight, n_starts=2, mesh_continuation=False)
    cols = sol.to_dict()
    assert len(sol) == 2 and "min_signed_distance" in cols and "target_x" not in cols
    np.testing.assert_array_equal(cols["min_signed_distance"], sol.min_signed_distance)
    second = sol.take([1])
    alone = ws.solve_grasp(params, objects[1], weight, n_starts=2, mesh_continuation=False)
    np.testing.assert_allclose(second.u, alone.u, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(second.signed_distance, alone.signed_distance, rtol=1e-12, atol=1e-14)
    assert second.mesh_levels == sol.mesh_levels == (20,)


@pytest.fixture(scope="module")
def trajectory():
    params = ws.make_params(12)
    controls = np.stack([np.full(13, 0.2), np.full(13, -0.4)])
    return params, controls, ws.simulate(params, controls, T=0.1, dt=1e-2, targets=TARGETS[:2])


def test_trajectory_is_the_one_time_major_exception(trajectory):
    _, _, tr = trajectory
    frames = tr.t.size
    assert len(tr) == 2 and tr.tip.shape == (frames, 2, 2) and tr.J_q.shape == (frames, 2)
    np.testing.assert_array_equal(tr.batch_first("tip"), np.moveaxis(tr.tip, 1, 0))
    assert tr.batch_first("q").shape == (2, frames, 13, 2)
    with pytest.raises(KeyError):
        tr.batch_first("t")
    cols = tr.to_dict()
    parts = tr.integrals()
    np.testing.assert_array_equal(cols["int_Jq"], parts["int_Jq"])
    np.testing.assert_array_equal(cols["tip_x"], tr.tip[-1, :, 0])
    np.testing.assert_array_equal(cols["max_link_error"], tr.link_error.max(axis=0))
    assert cols["converged"].tolist() == [True, True]
    assert tr.to_dataframe().shape[0] == 2


def test_trajectory_take_is_simulating_that_arm_alone(trajectory):
    params, controls, tr = trajectory
    second = tr.take([1])
    alone = ws.simulate(params, controls[1], T=0.1, dt=1e-2, targets=TARGETS[1])
    assert len(second) == 1
    np.testing.assert_array_equal(second.t, tr.t)
    for name in ("q", "qdot", "tip", "sigma", "J_q", "J_u", "J_v", "total_energy"):
        np.testing.assert_allclose(getattr(second, name), getattr(alone, name), rtol=1e-12, atol=1e-14, err_msg=name)
    assert second.substeps == tr.substeps and second.dt == tr.dt


def test_trajectory_converged_flags_a_diverged_arm_and_an_interruption(trajectory):
    _, _, tr = trajectory
    q = tr.q.copy()
    q[-1, 0, 3, 0] = np.nan
    assert dataclasses.replace(tr, q=q).converged.tolist() == [False, True]
    assert dataclasses.replace(tr, interrupted=True).converged.tolist() == [False, False]
