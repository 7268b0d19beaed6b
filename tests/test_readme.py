"""Every command of the README's command-line tour runs, on a small size (examples are tests)."""

import re
import shlex
from pathlib import Path

import pytest

from warp_softarm.cli import main

ROOT = Path(__file__).resolve().parents[1]

#: Substitutions that shrink a README command to test size (same flags, smaller numbers).
SHRINK = [
    (r"--grid \d+", "--grid 4"),
    (r"(softarm control [^#]*?)(--out)", r"\1--T 0.1 --max-iterations 1 \2"),
    (r"softarm paper ", "softarm paper --quick "),
]


def readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Command line", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    cmds = []
    for line in block.splitlines():
        line = line.split("  #", 1)[0].strip()
        if line.startswith("softarm ") and not line.startswith("softarm view"):
            cmds.append(line)
    return cmds


@pytest.mark.parametrize("command", readme_commands())
def test_readme_command_runs(command, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    for pattern, repl in SHRINK:
        command = re.sub(pattern, repl, command)
    command = re.sub(r"--out (\S+)", lambda m: f"--out {tmp_path / m.group(1)}", command)
    if "targets.csv" in command:
        csv = tmp_path / "targets.csv"
        csv.write_text("x,y\n0.3563,-0.4423\n0.2,-0.6\n-0.4,-0.5\n")
        command = command.replace("targets.csv", str(csv))
    argv = shlex.split(command)[1:]
    assert main(argv) == 0, command
    out = Path(argv[argv.index("--out") + 1])
    assert (out / "result.json").exists()


def test_readme_view_of_a_missing_file_is_bad_input(tmp_path):
    assert main(["view", str(tmp_path / "missing.rrd")]) == 2


def test_readme_python_api_snippet_runs(capsys):
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python API", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # our own README's example, not user input
    sol, traj = namespace["sol"], namespace["traj"]
    assert sol.converged.all() and traj.max_constraint_error < 1e-9
