"""Warp's initialization, in one place: quiet, so that stdout holds only what a command prints.

Warp >= 1.19 replaced ``warp.config.quiet`` with ``warp.config.log_level`` (its start-up banner
and module-load lines are LOG_INFO messages on stdout, which would precede ``--json`` output);
setting only ``quiet`` there silences nothing. Both are set, so older Warp versions are quiet too.

On a machine without an NVIDIA driver, ``warp.init()`` prints "Warp CUDA warning: Could not find
or load the NVIDIA CUDA driver. ..." from native code straight to file descriptor 2, whatever
``warp.config`` says (Warp 1.20 has no option for it). For a CPU run that line is noise on every
command, so :func:`init_warp` holds exactly that line back (every other line of stderr written
during the initialization is passed on) and shows it when a CUDA device is asked for.
"""

from __future__ import annotations

import os
import sys
import tempfile

#: The start of the one line of ``warp.init()`` that a CPU run hides.
CUDA_DRIVER_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"

_held_back: list[str] = []  # the hidden line(s), shown by init_warp("cuda...")


def _quiet():
    """Import Warp with its info messages off (warnings and errors still shown); returns ``warp``."""
    import warp as wp

    wp.config.quiet = True  # Warp < 1.19
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    return wp


def _started() -> bool:
    for name in ("warp._src.context", "warp.context"):  # Warp >= 1.10, older
        module = sys.modules.get(name)
        if module is not None and getattr(module, "runtime", None) is not None:
            return True
    return False


def _wants_cuda(device) -> bool:
    return device is not None and str(device).startswith("cuda")


def _init_without_driver_warning(wp) -> None:
    """``wp.init()`` with fd 2 sent to a temporary file; its lines are then written back to
    stderr, except CUDA_DRIVER_WARNING, which is kept in _held_back."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no usable fd 2 (an embedded interpreter): no filter
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as capture:
        try:
            os.dup2(capture.fileno(), 2)
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            lines = capture.read().decode("utf-8", errors="replace").splitlines(keepends=True)
            shown = []
            for line in lines:
                (_held_back if line.startswith(CUDA_DRIVER_WARNING) else shown).append(line)
            if shown:
                sys.stderr.write("".join(shown))
                sys.stderr.flush()


def init_warp(device=None):
    """Import Warp quietly (info messages off), then ``warp.init()``; returns ``warp``.

    ``device``: the device the caller will use. The "no NVIDIA CUDA driver" line of the first
    initialization is hidden unless ``device`` is a CUDA device ("cuda", "cuda:0", ...); a later
    call naming one shows it then.
    """
    wp = _quiet()
    if not _started():
        if _wants_cuda(device):
            wp.init()
        else:
            _init_without_driver_warning(wp)
    if _wants_cuda(device) and _held_back:
        sys.stderr.write("".join(_held_back))
        sys.stderr.flush()
        _held_back.clear()
    return wp


def quiet_warp(device=None):
    """Import Warp quietly and initialize it (:func:`init_warp`): Warp would initialize itself at
    its first use anyway, and then print the driver line; returns ``warp``."""
    return init_warp(device)
