"""softarm reach / grasp in-process (warp_softarm.cli.main): files, batches, exit codes."""

import json

import numpy as np
import pytest

from warp_softarm.cli import main


def _result(out):
    return json.loads((out / "result.json").read_text())


def test_reach_preset_writes_results(tmp_path):
    out = tmp_path / "t2"
    assert main(["reach", "--preset", "paper-test2", "--nodes", "30", "--out", str(out)]) == 0
    res = _result(out)
    for key in ("cost", "control_cost", "distance_cost", "tip", "reach_error", "max_abs_kappa", "converged",
                "kkt_residual", "iterations", "n_starts", "nodes", "wall_seconds", "compute_seconds"):
        assert key in res, key
    assert res["nodes"] == 30 and res["converged"] and res["compute_seconds"] <= res["wall_seconds"]
    assert (out / "shape.png").exists() and (out / "curvature.png").exists()
    with np.load(out / "arrays.npz") as z:
        assert z["u"].shape == (1, 31) and z["q"].shape == (1, 31, 2)


def test_reach_targets_csv_batch(tmp_path):
    csv = tmp_path / "targets.csv"
    csv.write_text("x,y\n0.3563,-0.4423\n0.1,-0.6\n-0.3,-0.5\n")
    out = tmp_path / "batch"
    rc = main(["reach", "--targets", str(csv), "--nodes", "20", "--deactivate", "0.35:0.65,0.8",
               "--starts", "3", "--no-figures", "--out", str(out)])
    assert rc == 0
    res = _result(out)
    assert res["batch"] == 3 and res["converged_fraction"] == 1.0 and res["deactivate"][0] == [0.35, 0.65]
    with np.load(out / "arrays.npz") as z:
        assert z["u"].shape == (3, 21) and z["cost"].shape == (3,)
        np.testing.assert_allclose(z["target"], [[0.3563, -0.4423], [0.1, -0.6], [-0.3, -0.5]])


def test_grasp_polygon(tmp_path):
    out = tmp_path / "poly"
    rc = main(["grasp", "--nodes", "30", "--object", "polygon", "--vertices",
               "0.25,-0.55;0.45,-0.55;0.45,-0.35;0.35,-0.45;0.25,-0.35", "--weight-intervals", "0.6:1",
               "--starts", "4", "--out", str(out)])
    assert rc == 0
    res = _result(out)
    assert "min_signed_distance" in res and res["converged"]


@pytest.mark.parametrize("argv, field", [
    (["reach", "--preset", "paper-test9"], "--preset"),
    (["reach", "--preset", "paper-test5"], "--preset"),
    (["reach", "--tau", "-1"], "--tau"),
    (["reach", "--nodes", "2"], "--nodes"),
    (["reach", "--deactivate", "0.7:0.2"], "--deactivate"),
    (["grasp", "--object", "polygon", "--vertices", "0,0;1,1;1,0;0,1"], "object.vertices"),
    (["grasp", "--object", "circle", "--radius", "-0.1"], "object.radius"),
    (["grasp", "--weight-points", "0.5,x"], "--weight-points"),
])
def test_bad_input_exit_2(tmp_path, capsys, argv, field):
    assert main(argv + ["--out", str(tmp_path / "x")]) == 2
    assert field in capsys.readouterr().err


@pytest.mark.parametrize("content", ["a,b\n1,2\n", "x,y\n1,zz\n", "x,y\n", "x,y\n1,2,3\n"])
def test_bad_csv_exit_2(tmp_path, capsys, content):
    csv = tmp_path / "t.csv"
    csv.write_text(content)
    assert main(["reach", "--targets", str(csv), "--out", str(tmp_path / "x")]) == 2
    assert "--targets" in capsys.readouterr().err
