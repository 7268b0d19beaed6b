"""docs/tutorial.py runs top to bottom (it asserts as it goes: reach, settling on the static
shape, the adjoint against central differences, J decreasing, the study equal to the direct
solve) and writes its outputs."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_tutorial_runs_and_writes_its_outputs(tmp_path):
    out = tmp_path / "tutorial"
    proc = subprocess.run([sys.executable, str(ROOT / "docs" / "tutorial.py"), str(out)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert (out / "study" / "study.zarr").is_dir()
    table = (out / "study_table.csv").read_text().splitlines()
    assert table[0].startswith("instance,") and len(table) == 1 + 9  # header + one row per target
    assert (out / "tutorial.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "figure:" in proc.stdout
