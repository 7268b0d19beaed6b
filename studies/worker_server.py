"""The fork server that a study's worker processes come from (Linux, CPU workers).

multiprocessing's fork server is a fresh interpreter that forks every worker of a
``ProcessPoolExecutor``. :func:`start_worker_server` starts it as early as the driver can (the
CLI calls it before it builds a study) and has it import this module first: there (and only
there: it is keyed on ``SOFTARM_WORKER_WARM`` in the server's environment) this module
imports Warp and warms up for the study's solver, while the driver goes on with its own
start-up. Each worker forked afterwards starts with the kernels loaded (~10 ms) instead of
importing Warp (~0.25 s) and loading them itself.

This module imports nothing heavy, so the driver can start the server before NumPy is loaded.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

#: Set in the server's environment only: "solver:device" to warm up for.
WORKER_WARM_ENV = "SOFTARM_WORKER_WARM"
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_server_usable(device: str) -> bool:
    """Whether CPU study workers come from the fork server here (Linux, a CPU device)."""
    import multiprocessing

    return (device == "cpu" and sys.platform.startswith("linux")
            and "forkserver" in multiprocessing.get_all_start_methods())


def start_worker_server(solver: str, device: str = "cpu") -> bool:
    """Start the fork server, warming up for ``solver`` (no-op when it runs already).

    The server lives as long as this process and keeps its first warm-up: a worker for another
    solver warms itself up. It runs with one BLAS/OpenMP thread, so that it holds no thread of
    its own when it forks, and without CUDA devices: its workers run on the CPU, and a CUDA
    driver does not survive a fork. Returns False, starting nothing, where the server is not
    used (:func:`worker_server_usable`); the workers are then spawned.
    """
    if not worker_server_usable(device):
        return False
    import multiprocessing
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload([__name__])
    with environment({WORKER_WARM_ENV: f"{solver}:{device}", "CUDA_VISIBLE_DEVICES": "", **single_thread_env()}):
        forkserver.ensure_running()
    return True


def single_thread_env() -> dict[str, str]:
    """One BLAS/OpenMP thread for a child process, unless this environment already says."""
    return {k: os.environ.get(k, "1") for k in _THREAD_ENV}


@contextlib.contextmanager
def environment(values: dict[str, str]):
    """Set ``values`` in os.environ (so in the processes started meanwhile), restored after."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _warm_server() -> None:
    """In the server: leave Ctrl-C to the driver, import Warp and warm up, freeze the collector."""
    spec = os.environ.pop(WORKER_WARM_ENV, "")
    if not spec:
        return
    # The driver stops the study on Ctrl-C; the server would die of it mid-import, with a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    solver, _, device = spec.partition(":")
    try:
        from studies.execution import _warm_here

        _warm_here(solver, device or "cpu")
    except Exception:  # pragma: no cover - a failing warm-up shows again in the workers' first shard
        return
    import gc

    gc.freeze()  # the workers inherit the server's objects: kept out of their collections


_warm_server()
