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


def test_simulate_adaptive_steps_report_their_counts(tmp_path):
    """--rtol / the config's rtol run the adaptive implicit steps; result.json reports rtol, the accepted
    and rejected steps and the smallest and largest step (h_max = dt = 4e-3, a control switched on at
    t = 0.01: the step shrinks there); --rtol alone is dynamics.implicit.DEFAULT_RTOL; without rtol none of these keys."""
    from warp_softarm.dynamics.implicit import DEFAULT_RTOL

    text = 'integrator = "implicit"\nnodes = 20\nT = 0.04\ndt = 4e-3\nsubsteps = 1\n[control]\nu = "0.8*(t > 0.01)"\n'
    cfg = _write(tmp_path, "rtol = 1e-5\n" + text)
    out = tmp_path / "out"
    assert main(["simulate", "--config", str(cfg), "--out", str(out), "--no-figures", "--no-recording",
                 "--no-progress"]) == 0
    result, _ = read_results(out)
    assert result["rtol"] == 1e-5
    assert result["accepted_steps"] > 10 and result["rejected_steps"] > 0, result    # measured 34 and 1
    assert result["min_step"] < result["max_step"] == 4e-3
    plain = _write(tmp_path, text, "plain.toml")
    assert main(["simulate", "--config", str(plain), "--out", str(tmp_path / "d"), "--rtol", "--no-figures",
                 "--no-recording", "--no-progress"]) == 0
    assert read_results(tmp_path / "d")[0]["rtol"] == DEFAULT_RTOL
    assert main(["simulate", "--config", str(plain), "--out", str(tmp_path / "f"), "--no-figures",
                 "--no-recording", "--no-progress"]) == 0
    fixed = read_results(tmp_path / "f")[0]
    assert not {"rtol", "accepted_steps", "rejected_steps", "min_step", "max_step"} & set(fixed)


@pytest.mark.parametrize("text, args, field", [
    ('integrator = "implicit"\nrtol = 0.0\n', [], "rtol"),
    ('integrator = "implicit"\nrtol = -1e-4\n', [], "rtol"),
    ('integrator = "implicit"\nrtol = "1e-4"\n', [], "rtol"),
    ('rtol = 1e-4\n', [], "rtol"),                                   # the explicit integrator has no rtol
    ('integrator = "implicit"\n', ["--rtol", "0"], "--rtol"),
    ('integrator = "implicit"\n', ["--rtol", "abc"], "--rtol"),
    ('integrator = "implicit"\n', ["--rtol", "nan"], "--rtol"),
    ('', ["--rtol", "1e-4"], "--rtol"),
])
def test_bad_rtol_exits_2_naming_the_field(tmp_path, capsys, text, args, field):
    cfg = _write(tmp_path, text + "nodes = 10\nT = 0.01\n")
    code = main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "out"), "--no-progress", *args])
    assert code == 2
    assert f"invalid {field} " in capsys.readouterr().err
    assert not (tmp_path / "out" / "result.json").exists()


def test_simulate_energy_scheme_is_recorded(tmp_path):
    """--scheme energy / the config's scheme run the energy-consistent implicit step; result.json and
    stable_step record it; the default implicit scheme is the midpoint rule; the explicit integrator
    reports none."""
    text = 'integrator = "implicit"\nnodes = 10\nT = 0.02\ndt = 1e-3\n[control]\nu = "0.4*s"\n'
    cfg = _write(tmp_path, 'scheme = "energy"\n' + text)
    assert main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "a"), "--no-figures", "--no-recording",
                 "--no-progress"]) == 0
    result = read_results(tmp_path / "a")[0]
    assert result["scheme"] == result["stable_step"]["scheme"] == "energy"
    plain = _write(tmp_path, text, "plain.toml")
    assert main(["simulate", "--config", str(plain), "--out", str(tmp_path / "b"), "--no-figures", "--no-recording",
                 "--no-progress"]) == 0
    assert read_results(tmp_path / "b")[0]["scheme"] == "midpoint"
    assert main(["simulate", "--config", str(plain), "--out", str(tmp_path / "c"), "--scheme", "energy",
                 "--no-figures", "--no-recording", "--no-progress"]) == 0
    tip_flag = read_results(tmp_path / "c")[0]["tip_final"]
    assert tip_flag == result["tip_final"]
    explicit = _write(tmp_path, "nodes = 10\nT = 0.01\n", "explicit.toml")
    assert main(["simulate", "--config", str(explicit), "--out", str(tmp_path / "d"), "--no-figures",
                 "--no-recording", "--no-progress"]) == 0
    assert "scheme" not in read_results(tmp_path / "d")[0]


@pytest.mark.parametrize("text, args, field", [
    ('integrator = "implicit"\nscheme = "rk4"\n', [], "scheme"),
    ('scheme = "energy"\n', [], "scheme"),                           # the explicit integrator has no scheme
    ('integrator = "implicit"\n', ["--scheme", "trapezoid"], "--scheme"),
    ('', ["--scheme", "energy"], "--scheme"),
])
def test_bad_scheme_exits_2_naming_the_field(tmp_path, capsys, text, args, field):
    cfg = _write(tmp_path, text + "nodes = 10\nT = 0.01\n")
    code = main(["simulate", "--config", str(cfg), "--out", str(tmp_path / "out"), "--no-progress", *args])
    assert code == 2
    assert f"invalid {field} " in capsys.readouterr().err
    assert not (tmp_path / "out" / "result.json").exists()
