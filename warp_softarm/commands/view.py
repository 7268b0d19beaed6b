"""``softarm view FILE.rrd``: open a Rerun recording in the viewer (or summarize it, or serve it).

The viewer is the ``rerun`` executable of rerun-sdk (``python -m rerun FILE`` when it is not on
PATH); ``--summary`` prints the recording's entities and frame counts instead, which needs no
display. ``--web`` is for headless and remote machines: Rerun serves its web viewer over HTTP on
``--port`` and the recording over gRPC on ``--grpc-port`` (``rerun FILE --serve-web``); the
command prints the URL to open and serves until Ctrl-C. From another machine, forward both
ports (``ssh -L PORT:localhost:PORT -L GRPC_PORT:localhost:GRPC_PORT HOST``) and open the URL.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

from warp_softarm.errors import InputError, SoftArmError

#: Rerun's own defaults for the web viewer's HTTP port and the gRPC server's port.
WEB_PORT = 9090
GRPC_PORT = 9876


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE.rrd", help="the recording to open")
    parser.add_argument("--summary", action="store_true", help="print entities and frame counts, open no viewer")
    parser.add_argument("--web", action="store_true",
                        help="serve Rerun's web viewer (for headless or remote machines) and print its URL")
    parser.add_argument("--port", type=int, default=None, help=f"with --web: the web viewer's HTTP port (default {WEB_PORT})")
    parser.add_argument("--grpc-port", type=int, default=None,
                        help=f"with --web: the port the recording is served on, gRPC (default {GRPC_PORT})")


def _check(path: Path) -> None:
    if not path.exists():
        raise InputError("FILE", str(path), "no such file")
    if not path.is_file():
        raise InputError("FILE", str(path), "not a file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic not in (b"RRF2", b"RRF0", b"RRIS"):  # Rerun's file magic (current and older encodings)
        raise InputError("FILE", str(path), "not a Rerun recording (.rrd)")


def _check_port(port, field: str) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise InputError(field, port, "expected a TCP port 1..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("0.0.0.0", port))  # where Rerun binds (its --bind default)
        except OSError as exc:
            raise InputError(field, port, f"cannot listen on it ({exc.strerror or exc}); pick another port") from None
    return port


def web_url(port: int, grpc_port: int, host: str = "localhost") -> str:
    """The address of the web viewer showing the recording served on ``grpc_port``."""
    return f"http://{host}:{port}/?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


def _rerun_command(*args: str) -> list[str]:
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    return [exe, *args] if Path(exe).exists() else [sys.executable, "-m", "rerun", *args]


def _stop(signum, frame):
    raise KeyboardInterrupt


def _serve(cmd: list[str]) -> None:
    """Run the web viewer until it exits, Ctrl-C or SIGTERM. The ``rerun`` on PATH is a Python
    wrapper that starts the real binary as its child, so the viewer runs in its own process group
    and stopping it signals the whole group (stopping the wrapper alone would leave the server up)."""
    group = os.name == "posix"
    try:
        proc = subprocess.Popen(cmd, start_new_session=group)
    except OSError as exc:
        raise SoftArmError(f"cannot start the Rerun web viewer ({exc})") from None
    try:
        previous = signal.signal(signal.SIGTERM, _stop)
    except ValueError:  # not the main thread: SIGTERM keeps its handler
        previous = None
    try:
        code = proc.wait()
    except KeyboardInterrupt:
        _terminate(proc, group)
        return
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if code != 0:
        raise SoftArmError(f"the Rerun web viewer exited with status {code}")


def _terminate(proc: subprocess.Popen, group: bool) -> None:
    """SIGTERM to the viewer (its whole process group on POSIX), SIGKILL if it is still up 10 s later."""
    if not group:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        proc.poll()  # reaps the wrapper once it exits
        try:
            os.killpg(proc.pid, 0)  # anyone left in the group?
        except ProcessLookupError:
            return
        time.sleep(0.1)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def run(args, timer):
    path = args.file
    _check(path)
    if args.summary and args.web:
        raise InputError("--web", True, "cannot be combined with --summary")
    if not args.web:
        for flag, value in (("--port", args.port), ("--grpc-port", args.grpc_port)):
            if value is not None:
                raise InputError(flag, value, "only used with --web")
    if args.summary:
        from warp_softarm.recording import read_recording

        for entity, info in sorted(read_recording(path).items()):
            kind = "static" if info["static"] else f"{info['frames']} frames"
            print(f"{entity:48s} {kind:>12s}  {', '.join(info['components'])}")
        return None
    if args.web:
        port = _check_port(WEB_PORT if args.port is None else args.port, "--port")
        grpc_port = _check_port(GRPC_PORT if args.grpc_port is None else args.grpc_port, "--grpc-port")
        if port == grpc_port:
            raise InputError("--grpc-port", grpc_port, "must differ from --port")
        print(f"softarm view: serving {path} in Rerun's web viewer; open {web_url(port, grpc_port)}\n"
              f"  (from another machine: ssh -L {port}:localhost:{port} -L {grpc_port}:localhost:{grpc_port} HOST, "
              f"then open that address; Ctrl-C stops)", flush=True)
        _serve(_rerun_command(str(path), "--serve-web", "--web-viewer-port", str(port), "--port", str(grpc_port)))
        return None
    try:
        code = subprocess.call(_rerun_command(str(path)))
    except OSError as exc:
        raise SoftArmError(f"cannot start the Rerun viewer ({exc})") from None
    if code != 0:
        raise SoftArmError(f"the Rerun viewer exited with status {code}")
    return None
