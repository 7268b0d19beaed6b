"""`softarm paper` end to end: exits 0 and its report holds the measured numbers (issue 5)."""

import json
import re

import pytest

from warp_softarm.cli import main


def _table_rows(report: str) -> dict[str, str]:
    rows = {}
    for line in report.splitlines():
        m = re.match(r"\| (\d|dyn\. 2) \| ([^|]+) \| ([^|]+) \|", line)
        if m:
            rows.setdefault(m.group(1), m.group(3))
    return rows


def _check(out, *, with_control: bool):
    result = json.loads((out / "result.json").read_text())
    assert result["failed_parts"] == []
    report = (out / "report.md").read_text()
    rows = _table_rows(report)
    for k in "12345678":
        assert k in rows, f"test {k} missing from the report table"
    claims = result["claims"]
    # the table shows the numbers that the parts measured, not placeholders
    for k in (1, 2, 3, 4):
        part = json.loads((out / f"test{k}" / "result.json").read_text())
        assert claims[f"test{k}"]["reach_error"] == part["reach_error"]
        assert f"{part['reach_error']:.4g}" in report
    t6 = json.loads((out / "test6" / "result.json").read_text())
    assert f"{claims['test6']['max_kappa']:.4g}" in report
    assert claims["test6"]["max_kappa"] == pytest.approx(t6["max_abs_kappa"], rel=1e-12)
    if with_control:
        dyn = json.loads((out / "dynamic-test2" / "result.json").read_text())
        assert f"{dyn['int_Ju']:.6g}" in report and f"{dyn['static']['int_Ju']:.6g}" in report
    for fig in ("test1/shape.png", "test1/curvature.png", "test7/curvature.png"):
        assert (out / fig).exists() and f"({fig})" in report
    from warp_softarm.recording import read_recording

    entities = read_recording(out / "paper.rrd")
    for k in range(1, 9):
        assert f"world/test{k}/arm/controlled" in entities and f"curvature/test{k}" in entities
    assert "world/test2/arm/uncontrolled" in entities and "world/test5/object" in entities
    if with_control:
        for label in ("static", "dynamic"):
            assert entities[f"energy/dynamic-test2/{label}/J_v"]["frames"] > 1
            assert entities[f"world/dynamic-test2/{label}/arm/controlled"]["frames"] > 1


def test_paper_quick_run_and_resume(tmp_path, capsys):
    out = tmp_path / "paper"
    assert main(["paper", "--quick", "--out", str(out)]) == 0
    _check(out, with_control=True)
    first = (out / "test1" / "result.json").read_text()
    # rerun: every part is reused, nothing recomputed
    assert main(["paper", "--quick", "--out", str(out)]) == 0
    assert (out / "test1" / "result.json").read_text() == first
    assert "reused" in capsys.readouterr().err


@pytest.mark.slow
def test_paper_full_run(tmp_path):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out)]) == 0
    _check(out, with_control=True)


def test_paper_bad_grid(tmp_path):
    assert main(["paper", "--grid", "1", "--out", str(tmp_path / "p")]) == 2
