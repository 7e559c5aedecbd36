"""The clock of time budgets leaves out numba's compilation (startrack.work_clock).

A process without the ahead-of-time kernel build compiles its kernels on first use, inside the
searches' time budgets: on a cold numba cache that took the first frames of a real set past the 3 s
budget of the robust NDSIA, and they came back unidentified.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from startrack.work_clock import WorkClock, compile_seconds, count_compilation


def _fresh_function():
    """A numba function never compiled before (its own closure constant), so its first call compiles."""
    import numba

    salt = float(np.random.default_rng().random())

    def f(x):
        s = 0.0
        for i in range(x.shape[0]):
            s += np.sin(x[i]) * salt + np.sqrt(abs(x[i]))
        return s

    return numba.njit(cache=False)(f)


def test_compilation_is_left_out_of_the_budget_clock():
    count_compilation()
    f = _fresh_function()
    x = np.arange(10.0)
    clock, t0, c0 = WorkClock(), time.perf_counter(), compile_seconds()
    f(x)  # compiles
    wall_ms = (time.perf_counter() - t0) * 1e3
    compiled_ms = (compile_seconds() - c0) * 1e3
    assert compiled_ms > 0.5 * wall_ms  # the call was mostly compilation
    assert clock.elapsed_ms() == pytest.approx(wall_ms - compiled_ms, abs=5.0)
    c1 = compile_seconds()
    f(x)  # compiled: nothing more is counted
    assert compile_seconds() == c1


def test_another_threads_compilation_is_not_left_out():
    count_compilation()
    f = _fresh_function()
    clock = WorkClock()
    worker = threading.Thread(target=f, args=(np.arange(5.0),))
    worker.start()
    worker.join()
    assert compile_seconds() == clock._c0  # this thread compiled nothing
    time.sleep(0.02)
    assert clock.elapsed_ms() >= 20.0


def test_without_compilation_the_clock_is_the_wall_clock():
    clock, t0 = WorkClock(), time.perf_counter()
    time.sleep(0.05)
    wall_ms = (time.perf_counter() - t0) * 1e3
    assert clock.elapsed_ms() == pytest.approx(wall_ms, abs=5.0)
    assert clock.elapsed_ms() >= 50.0
