"""Progress lines on stderr: one instance prints plain numbers (no lists, 4-6 significant digits), a
batch names its instance count and prints the worst and the best; result.json keeps full precision."""

import json
import re

import numpy as np

from warp_softarm.cli import main
from warp_softarm.commands import _progress

def _lines(text: str, command: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"softarm {command}: ")]


def _significant(text: str) -> int:
    mantissa = text.lstrip("-").split("e")[0].replace(".", "").lstrip("0")
    return len(mantissa)


def test_values_of_one_instance_and_of_a_batch():
    assert _progress.values("J", [74.35226170209731]) == "J = 74.3523"
    assert _progress.values("J", np.array([0.014848556933487701])) == "J = 0.0148486"
    assert _progress.values("J", [3.0, 1.0, 2.0]) == "J worst 3 best 1"
    assert _progress.values("J", [3.0, np.nan, 2.0]) == "J worst nan best 2"  # a diverged arm is the worst
    assert _progress.values("reached", [0.2, 0.9], worst="min") == "reached worst 0.2 best 0.9"
    assert _progress.counts("iterations", [4]) == "iterations = 4"
    assert _progress.counts("iterations", [2, 5, 3]) == "iterations 2-5"
    assert _progress.batch_size([1.0], "arm") == "" and _progress.batch_size([1.0, 2.0], "arm") == " (2 arms)"


def test_one_instance_control_prints_plain_numbers_and_result_json_full_precision(tmp_path, capsys):
    out = tmp_path / "one"
    assert main(["control", "--nodes", "6", "--T", "0.02", "--max-iterations", "1", "--no-figures",
                 "--no-recording", "--out", str(out)]) == 0
    lines = _lines(capsys.readouterr().err, "control")
    assert len(lines) == 2, lines  # iteration 0 (the start) and 1
    for line in lines:
        assert "[" not in line and "]" not in line, line
        assert "arms" not in line
        fields = dict(re.findall(r"(\w+(?:\(T\))?) = (\S+?)(?:,|$)", line.split(": ", 2)[2]))
        assert set(fields) == {"J", "int_Jq", "int_Ju", "Jv(T)", "stationarity"}, line
        for value in fields.values():
            float(value)
            assert _significant(value) <= 6, line
    result = json.loads((out / "result.json").read_text())
    last = result["optimizer_log"][-1]
    assert lines[-1].startswith(f"softarm control: iteration {last['iteration']}: J = {last['J'][0]:.6g},")
    assert _significant(repr(last["J"][0])) > 6  # result.json: J as computed, not as printed


def test_batch_control_names_its_instance_count_and_prints_worst_and_best(tmp_path, capsys):
    config = tmp_path / "batch.toml"
    config.write_text('nodes = 6\nT = 0.02\ndt = 1e-3\ntarget = [0.3, -0.5]\n\n'
                      '[batch]\ntarget = [[0.3, -0.5], [0.2, -0.7], [-0.3, -0.6]]\n')
    out = tmp_path / "batch"
    assert main(["control", "--config", str(config), "--max-iterations", "1", "--no-figures", "--no-recording",
                 "--out", str(out)]) == 0
    lines = _lines(capsys.readouterr().err, "control")
    assert len(lines) == 2, lines
    result = json.loads((out / "result.json").read_text())
    for line, row in zip(lines, result["optimizer_log"]):
        assert line.startswith(f"softarm control: iteration {row['iteration']} (3 arms): "), line
        assert "[" not in line
        J = np.asarray(row["J"])
        assert len(J) == 3 and J.max() > J.min()
        assert f"J worst {J.max():.6g} best {J.min():.6g}," in line
        s = np.asarray(row["stationarity"])
        assert f"stationarity worst {s.max():.6g} best {s.min():.6g}" in line
