"""The clock of time budgets: wall time less the first-use compilation of kernels.

A time budget (``time_budget_ms`` of the Pyramid and robust NDSIA searches) guards a frame against a
search that runs away; it should not fail a frame because the process compiled its kernels meanwhile.
Without an ahead-of-time build (or for an argument type the build lacks) :mod:`startrack.compiled`
hands the kernels to numba, which compiles each on its first call: seconds, inside the search, on a
cold numba cache. :class:`WorkClock` subtracts the time the calling thread spent in numba's compiler
(the compiler lock held or waited for, cache loads included), which :func:`count_compilation`
starts recording.
"""

from __future__ import annotations

import threading
import time

_LOCAL = threading.local()
_REGISTERED = False


def compile_seconds() -> float:
    """Seconds the calling thread has spent in numba's compiler so far (0.0 when nothing was compiled)."""
    return getattr(_LOCAL, "seconds", 0.0)


def count_compilation() -> None:
    """Record numba's compilations in :func:`compile_seconds` from now on (idempotent; imports numba)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import numba.core.event as ev

    class _CompilerTime(ev.Listener):
        """Per-thread time between the outermost compiler-lock request and its release (the lock is
        re-entrant: a kernel compiling the kernels it calls nests the events)."""

        def on_start(self, event):
            depth = getattr(_LOCAL, "depth", 0)
            if depth == 0:
                _LOCAL.t0 = time.perf_counter()
            _LOCAL.depth = depth + 1

        def on_end(self, event):
            _LOCAL.depth = getattr(_LOCAL, "depth", 1) - 1
            if _LOCAL.depth == 0:
                _LOCAL.seconds = compile_seconds() + time.perf_counter() - _LOCAL.t0

    ev.register("numba:compiler_lock", _CompilerTime())
    _REGISTERED = True


class WorkClock:
    """Milliseconds since creation, less the calling thread's compilation since then.

    Examples
    --------
    >>> clock = WorkClock()
    >>> clock.elapsed_ms() >= 0.0
    True
    """

    def __init__(self):
        self._t0 = time.perf_counter()
        self._c0 = compile_seconds()

    def elapsed_ms(self) -> float:
        """Wall milliseconds since creation without the compilation met meanwhile."""
        return (time.perf_counter() - self._t0 - (compile_seconds() - self._c0)) * 1e3


__all__ = ["WorkClock", "compile_seconds", "count_compilation"]
