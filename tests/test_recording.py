"""Rerun recordings: every written .rrd is loaded back and its entities and frame counts checked."""

import numpy as np
import pytest

from warp_softarm.cli import main
from warp_softarm.recording import (Recorder, RerunRecorder, controlled_runs, read_recording, record_solution,
                                    record_trajectory)

#: A short simulation: N = 10, T = 0.2 at dt = 0.01 gives 21 frames.
NODES, T, DT = 10, 0.2, 0.01
FRAMES = 21


def _entities(path):
    return read_recording(path)


def test_controlled_runs_split_links():
    mask = np.array([1, 1, 0, 0, 0, 1, 1], dtype=bool)  # joints 2..4 uncontrolled
    on, off = controlled_runs(mask)
    assert on == [(0, 2), (4, 6)] and off == [(2, 4)]
    on, off = controlled_runs(np.array([1, 0, 0, 0, 1], dtype=bool))  # a lone controlled joint colours its links
    assert on == [(0, 1), (3, 4)] and off == [(1, 3)]


def test_null_recorder_does_nothing(tmp_path):
    rec = Recorder()
    assert not rec.enabled
    rec.log_trajectory("x", t=np.zeros(2), q=np.zeros((2, 3, 2)))
    rec.log_static("x", q=np.zeros((3, 2)))
    rec.log_map("x", targets=np.zeros((1, 2)), values=np.ones(1))
    rec.close()
    assert not list(tmp_path.iterdir())


def test_simulated_trajectory_loads_back(tmp_path):
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.model.params import make_params

    params = make_params(NODES, deactivate="0.35:0.65")
    targets = np.array([[0.3, -0.4], [0.2, -0.5]])
    traj = simulate(params, np.array([[0.5] * (NODES + 1), [0.2] * (NODES + 1)]), T=T, dt=DT, targets=targets)
    outline = 0.3 + 0.1 * np.stack([np.cos(np.linspace(0, 6, 20)), np.sin(np.linspace(0, 6, 20))], -1)
    path = tmp_path / "sim.rrd"
    with RerunRecorder(path) as rec:
        record_trajectory(rec, "sim", traj, params=params, target=targets, outline=outline)
    ents = _entities(path)
    for b in range(2):
        base = f"sim/arm_{b}"
        for entity in (f"world/{base}/arm/controlled", f"world/{base}/arm/uncontrolled", f"world/{base}/tip",
                       f"curvature/{base}", f"energy/{base}/J_q", f"energy/{base}/J_u", f"energy/{base}/J_v"):
            assert ents[entity]["frames"] == FRAMES, entity
            assert ents[entity]["timelines"] == ["sim_time"]
        assert ents[f"world/{base}/target"]["static"] and ents[f"world/{base}/tip_trace"]["static"]
        np.testing.assert_allclose(ents[f"energy/{base}/J_q"]["times"], traj.t, atol=1e-9)
    assert ents["world/sim/object"]["static"]
    assert "LineStrips2D:strips" in ents["world/sim/arm_0/arm/uncontrolled"]["components"]
    assert "Scalars:scalars" in ents["energy/sim/arm_0/J_v"]["components"]


def test_stride_and_fully_controlled_arm(tmp_path):
    f = 11
    q = np.zeros((f, 6, 2))
    q[:, :, 1] = -np.linspace(0, 1, 6)
    path = tmp_path / "t.rrd"
    with RerunRecorder(path) as rec:
        rec.log_trajectory("a", t=np.linspace(0, 1, f), q=q, energies={"J_v": np.zeros(f)}, stride=4)
    ents = _entities(path)
    assert ents["world/a/arm/controlled"]["frames"] == 4  # frames 0, 4, 8 and the last one
    assert ents["energy/a/J_v"]["frames"] == f  # energies keep every frame
    assert "world/a/arm/uncontrolled" not in ents


def test_static_solution_loads_back(tmp_path):
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    params = params_from_preset(get_preset("paper-test2"), nodes=12)
    sol = solve_reach(params, np.array([[0.3563, -0.4423]]), n_starts=2)
    path = tmp_path / "static.rrd"
    with RerunRecorder(path) as rec:
        record_solution(rec, "test2", sol, params=params)
    ents = _entities(path)
    for entity in ("world/test2/arm/controlled", "world/test2/arm/uncontrolled", "world/test2/tip",
                   "world/test2/target", "curvature/test2", "control/test2"):
        assert ents[entity]["static"], entity
    assert "BarChart:values" in ents["curvature/test2"]["components"]


def test_view_rejects_missing_and_foreign_files(tmp_path, capsys):
    assert main(["view", str(tmp_path / "nope.rrd")]) == 2
    assert "FILE" in capsys.readouterr().err
    bogus = tmp_path / "bogus.rrd"
    bogus.write_text("not a recording")
    assert main(["view", str(bogus)]) == 2
    assert "not a Rerun recording" in capsys.readouterr().err


def test_view_summary_lists_entities(tmp_path, capsys):
    path = tmp_path / "m.rrd"
    with RerunRecorder(path) as rec:
        rec.log_map("test1", targets=np.array([[0.1, -0.2], [0.3, -0.4]]), values=np.array([1e-3, 2e-2]),
                    reached=np.array([True, False]))
    assert main(["view", str(path), "--summary"]) == 0
    out = capsys.readouterr().out
    assert "maps/test1/targets" in out and "maps/test1/reached" in out


@pytest.mark.parametrize("bad", [np.zeros((3, 4)), np.zeros((2, 3, 4, 3))])
def test_trajectory_shape_is_checked(tmp_path, bad):
    with RerunRecorder(tmp_path / "x.rrd") as rec:
        with pytest.raises(ValueError):
            rec.log_trajectory("x", t=np.zeros(len(bad)), q=bad)
