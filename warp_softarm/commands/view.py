"""``softarm view FILE.rrd``: open a Rerun recording in the viewer (or summarize it).

The viewer is the ``rerun`` executable of rerun-sdk (``python -m rerun FILE`` when it is not on
PATH); ``--summary`` prints the recording's entities and frame counts instead, which needs no
display.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from warp_softarm.errors import InputError, SoftArmError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE.rrd", help="the recording to open")
    parser.add_argument("--summary", action="store_true", help="print entities and frame counts, open no viewer")


def _check(path: Path) -> None:
    if not path.exists():
        raise InputError("FILE", str(path), "no such file")
    if not path.is_file():
        raise InputError("FILE", str(path), "not a file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic not in (b"RRF2", b"RRF0", b"RRIS"):  # Rerun's file magic (current and older encodings)
        raise InputError("FILE", str(path), "not a Rerun recording (.rrd)")


def run(args, timer):
    path = args.file
    _check(path)
    if args.summary:
        from warp_softarm.recording import read_recording

        for entity, info in sorted(read_recording(path).items()):
            kind = "static" if info["static"] else f"{info['frames']} frames"
            print(f"{entity:48s} {kind:>12s}  {', '.join(info['components'])}")
        return None
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    cmd = [exe, str(path)] if Path(exe).exists() else [sys.executable, "-m", "rerun", str(path)]
    try:
        code = subprocess.call(cmd)
    except OSError as exc:
        raise SoftArmError(f"cannot start the Rerun viewer ({exc})") from None
    if code != 0:
        raise SoftArmError(f"the Rerun viewer exited with status {code}")
    return None
