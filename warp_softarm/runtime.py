"""Warp's initialization, in one place: quiet, so that stdout holds only what a command prints.

Warp >= 1.19 replaced ``warp.config.quiet`` with ``warp.config.log_level`` (its start-up banner
and module-load lines are LOG_INFO messages on stdout, which would precede ``--json`` output);
setting only ``quiet`` there silences nothing. Both are set, so older Warp versions are quiet too.
"""

from __future__ import annotations


def quiet_warp():
    """Import Warp with its info messages off (warnings and errors still shown); returns ``warp``."""
    import warp as wp

    wp.config.quiet = True  # Warp < 1.19
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    return wp


def init_warp():
    """:func:`quiet_warp`, then ``warp.init()``; returns ``warp``."""
    wp = quiet_warp()
    wp.init()
    return wp
