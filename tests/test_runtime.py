"""Warp's start-up on a machine without an NVIDIA driver: the driver warning only when CUDA is asked for."""

import subprocess
import sys

import pytest

from warp_softarm.runtime import CUDA_DRIVER_WARNING


def _has_cuda() -> bool:
    from warp_softarm.runtime import init_warp

    return init_warp().is_cuda_available()


pytestmark = pytest.mark.skipif(_has_cuda(), reason="a CUDA driver is present: Warp prints no driver warning")


def _stderr(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stderr


def test_reach_command_prints_no_driver_warning(tmp_path):
    out = subprocess.run([sys.executable, "-m", "warp_softarm.cli", "reach", "--preset", "paper-test1", "--nodes", "20",
                          "--no-figures", "--no-recording", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert CUDA_DRIVER_WARNING not in out.stderr
    assert (tmp_path / "result.json").is_file()


def test_warning_shown_when_cuda_is_asked_for():
    assert CUDA_DRIVER_WARNING not in _stderr("from warp_softarm.runtime import init_warp; init_warp(); init_warp('cpu')")
    # quiet_warp initializes too, so that Warp's own lazy start at its first use prints nothing either
    assert CUDA_DRIVER_WARNING not in _stderr("from warp_softarm.runtime import quiet_warp; wp = quiet_warp(); wp.zeros(3)")
    # asked for first, or after a CPU start: shown once
    assert _stderr("from warp_softarm.runtime import init_warp; init_warp('cuda')").count(CUDA_DRIVER_WARNING) == 1
    later = _stderr("from warp_softarm.runtime import init_warp; init_warp(); init_warp('cuda:0'); init_warp('cuda')")
    assert later.count(CUDA_DRIVER_WARNING) == 1


def test_other_start_up_output_on_stderr_is_kept():
    # a line written to fd 2 by native code during the initialization passes through
    code = ("import os, warp as wp\n"
            "real = wp.init\n"
            "wp.init = lambda: (os.write(2, b'native line\\n'), real())\n"
            "from warp_softarm.runtime import init_warp\n"
            "init_warp()\n")
    err = _stderr(code)
    assert "native line" in err and CUDA_DRIVER_WARNING not in err
