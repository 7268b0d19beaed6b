"""``softarm view --web``: Rerun's web viewer served for a headless machine, and its bad input."""

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from warp_softarm.cli import main
from warp_softarm.commands.view import web_url


@pytest.fixture
def recording(tmp_path):
    from warp_softarm.recording import RerunRecorder

    path = tmp_path / "m.rrd"
    with RerunRecorder(path) as rec:
        rec.log_map("test1", targets=np.array([[0.1, -0.2], [0.3, -0.4]]), values=np.array([1e-3, 2e-2]),
                    reached=np.array([True, False]))
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT of closed connections is no listener
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            return True
    return False


def test_web_viewer_is_served_and_stops(recording, tmp_path):
    port, grpc_port = _free_port(), _free_port()
    while grpc_port == port:
        grpc_port = _free_port()
    log = open(tmp_path / "rerun.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "warp_softarm.cli", "view", str(recording), "--web",
                             "--port", str(port), "--grpc-port", str(grpc_port)],
                            stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True)
    try:
        first = proc.stdout.readline()
        assert web_url(port, grpc_port) in first, first
        deadline, page = time.monotonic() + 30, None
        while time.monotonic() < deadline and page is None:
            assert proc.poll() is None, (tmp_path / "rerun.log").read_text()
            with contextlib.suppress(OSError):
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as response:
                    page = (response.status, response.read(4096).decode("utf-8", "replace"))
            time.sleep(0.2)
        assert page is not None, "no HTTP answer from the web viewer within 30 s"
        assert page[0] == 200 and "<html" in page[1].lower()
        assert _listening(grpc_port)  # the recording's server
        proc.terminate()  # SIGTERM to softarm: it stops the viewer too
        assert proc.wait(timeout=20) == 0
        deadline = time.monotonic() + 10
        while (_listening(port) or _listening(grpc_port)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _listening(port) and not _listening(grpc_port), "the Rerun server outlived softarm view"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        log.close()


def test_web_url_names_both_ports():
    assert web_url(9090, 9876) == "http://localhost:9090/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A9876%2Fproxy"


def test_missing_file_is_bad_input(tmp_path, capsys):
    assert main(["view", str(tmp_path / "missing.rrd"), "--web"]) == 2
    err = capsys.readouterr().err
    assert "FILE" in err and "missing.rrd" in err


@pytest.mark.parametrize("extra, field", [
    (["--web", "--summary"], "--web"),
    (["--web", "--port", "0"], "--port"),
    (["--web", "--port", "70000"], "--port"),
    (["--web", "--grpc-port", "-1"], "--grpc-port"),
    (["--port", "9123"], "--port"),
    (["--grpc-port", "9123"], "--grpc-port"),
])
def test_bad_web_flags_are_bad_input(recording, capsys, extra, field):
    assert main(["view", str(recording), *extra]) == 2
    assert f"invalid {field} = " in capsys.readouterr().err


def test_ports_in_use_or_equal_are_bad_input(recording, capsys):
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        assert main(["view", str(recording), "--web", "--port", str(taken)]) == 2
        assert f"invalid --port = {taken}" in capsys.readouterr().err
    free = _free_port()
    assert main(["view", str(recording), "--web", "--port", str(free), "--grpc-port", str(free)]) == 2
    assert "invalid --grpc-port" in capsys.readouterr().err
