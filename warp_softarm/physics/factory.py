"""Memoized kernel factories that are safe to call from several threads at once.

A factory builds Warp kernels, functions and structs specialized on its arguments (precision,
group size). ``functools.cache`` alone lets two threads miss the cache together and build two
versions: a thread then launches one version's kernel on arrays of the other's struct type
(Warp refuses the launch). One process-wide re-entrant lock (factories call each other) makes
each specialization be built exactly once; a built one costs an uncontended lock per call.
"""

from __future__ import annotations

import functools
import threading

_LOCK = threading.RLock()


def kernel_factory(fn):
    """``functools.cache`` with the build serialized (see the module docstring)."""
    cached = functools.cache(fn)

    @functools.wraps(fn)
    def factory(*args, **kwargs):
        with _LOCK:
            return cached(*args, **kwargs)

    factory.cache_clear = cached.cache_clear
    factory.cache_info = cached.cache_info
    return factory
