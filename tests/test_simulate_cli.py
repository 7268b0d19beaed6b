"""`softarm simulate` end to end, in-process through warp_softarm.cli.main."""

import json

import numpy as np
import pytest

from warp_softarm.cli import main
from warp_softarm.results import read_results

SMALL = """
nodes = 10
T = 0.05
dt = 1e-3
[params]
beta = "2-s"
[control]
u = "0.3*s + 0.1*t"
[initial]
kappa = "0.5"
"""


def _write(tmp_path, text, name="cfg.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_simulate_writes_results(tmp_path, capsys):
    cfg = _write(tmp_path, SMALL)
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(cfg), "--out", str(out), "--json", "--no-progress"]) == 0
    result, arrays = read_results(out)
    for key in ("T", "dt", "substeps", "batch", "tip_final", "int_Jq", "int_Ju", "Jv_final", "total_J",
                "max_constraint_error", "wall_seconds", "compute_seconds"):
        assert key in result, key
    assert result["batch"] == 1 and len(result["tip_final"]) == 2
    assert result["max_link_error"] < 1e-12
    assert arrays["q"].shape == (51, 1, 11, 2) and arrays["sigma"].shape == (51, 1, 10)
    for name in ("t", "tip", "J_q", "J_u", "J_v", "total_energy"):
        assert name in arrays
    assert (out / "snapshots.png").exists() and (out / "energies.png").exists()
    assert json.loads(capsys.readouterr().out)["T"] == 0.05


def test_simulate_batch(tmp_path):
    cfg = _write(tmp_path, SMALL.replace('[control]\nu = "0.3*s + 0.1*t"\n', "")
                 + '[batch]\n"control.u" = ["0.1", "-0.2", "0.3*t"]\n')
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(cfg), "--out", str(out), "--no-figures", "--no-progress"]) == 0
    result, arrays = read_results(out)
    assert result["batch"] == 3 and len(result["int_Ju"]) == 3
    assert arrays["tip"].shape == (51, 3, 2)
    assert arrays["tip"][-1, 0, 0] > arrays["tip"][-1, 1, 0]


def test_shipped_example_runs(tmp_path):
    from importlib.resources import files

    example = files("warp_softarm") / "examples" / "paper_dynamic.toml"
    text = example.read_text().replace("T = 2.0", "T = 0.01")
    cfg = _write(tmp_path, text)
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "o"), "--no-figures",
                 "--no-progress"]) == 0


@pytest.mark.parametrize("text, field", [
    ("nodes = 10\nbogus = 1\n", "bogus"),
    ('nodes = 10\n[control]\nu = "0.2 *"\n', "control.u"),
    ("nodes = 10\nT = -1.0\n", "T"),
    ("nodes = 2\n", "nodes"),
    ('nodes = 10\n[control]\nu = "open(\'x\')"\n', "control.u"),
    ('nodes = 10\n[control]\nu = "().__class__"\n', "control.u"),
    ("nodes = 10\nT = [\n", "--config"),
])
def test_bad_configs_exit_2_naming_the_field(tmp_path, capsys, text, field):
    cfg = _write(tmp_path, text)
    code = main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2
    assert f"invalid {field} " in capsys.readouterr().err
    assert not (tmp_path / "out" / "result.json").exists()


def test_instability_exits_1(tmp_path, capsys):
    cfg = _write(tmp_path, "nodes = 50\nT = 0.05\n[control]\nu = \"1\"\n")
    code = main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "out"), "--substeps", "1", "--no-progress"])
    assert code == 1
    assert "diverged" in capsys.readouterr().err


def test_simulate_implicit_integrator(tmp_path, capsys):
    """--integrator implicit (and the config key) run the implicit step and say so in result.json."""
    cfg = _write(tmp_path, SMALL)
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(cfg), "--out", str(out), "--integrator", "implicit", "--no-figures",
                 "--no-progress"]) == 0
    result, arrays = read_results(out)
    assert result["integrator"] == "implicit" and result["stable_step"]["integrator"] == "implicit"
    assert result["substeps"] == 1 and result["max_link_error"] < 1e-12
    explicit_out = tmp_path / "explicit"
    assert main(["simulate", "--config", str(cfg), "--out", str(explicit_out), "--no-figures", "--no-progress"]) == 0
    explicit, explicit_arrays = read_results(explicit_out)
    assert explicit["integrator"] == "explicit"
    # same model, two second-order-in-space schemes: tips agree to the time error (1e-3 over 0.05 s)
    assert np.abs(arrays["tip"] - explicit_arrays["tip"]).max() < 1e-4
    keyed = _write(tmp_path, 'integrator = "implicit"\n' + SMALL, "keyed.toml")
    assert main(["simulate", "--config", str(keyed), "--out", str(tmp_path / "k"), "--no-figures",
                 "--no-progress"]) == 0
    assert read_results(tmp_path / "k")[0]["integrator"] == "implicit"
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "bad"), "--integrator", "rk4",
                 "--no-progress"]) == 2
    assert "invalid --integrator " in capsys.readouterr().err
