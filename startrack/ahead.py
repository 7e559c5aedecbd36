"""Iterate one item ahead: the next item of an iterator is made in a worker thread while the caller uses one.

A database build makes its arrays in pieces and writes each to the cache file as it comes
(:class:`startrack.identify.cache.Pieces`); making a piece (compiled kernels, numpy) and writing one
(the file's ``write``, zip's CRC) both run outside Python's global interpreter lock, so on two cores
the two overlap. :func:`ahead` is that overlap for any iterator whose items stay valid until the item
after the next is asked for (a producer that refills buffers alternates two of them). See
docs/architecture.md ("Database builds").

:func:`in_parallel` runs a few calls at once (the parts of one step of a build: the halves of a sort,
of a piece's triangles), one in each thread, :func:`build_threads` of them.
"""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TypeVar

T = TypeVar("T")

_END = object()


def ahead(items: Iterable[T]) -> Iterator[T]:
    """The items of ``items`` in order, each made in a worker thread while the caller holds the one before.

    Item ``k + 1`` is made once the caller has received item ``k``, and item ``k + 2`` only once the
    caller has asked for item ``k + 1``: at most two items exist beyond those the caller let go, so a
    producer that alternates two buffers is never overwritten in use. An exception raised making an
    item is raised here, where that item would have been returned. Closing the iterator early (a
    ``break``, an exception in the caller's loop) stops the worker after the item it is making and
    closes ``items`` when it is a generator.

    Examples
    --------
    >>> list(ahead(x * x for x in range(4)))
    [0, 1, 4, 9]
    """
    it = iter(items)
    made: queue.SimpleQueue = queue.SimpleQueue()  # (item, exception) in order, then (_END, None)
    go = threading.Semaphore(0)  # one release per item the caller received: the worker may make the next
    stop = threading.Event()

    def work() -> None:
        try:
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    made.put((_END, None))
                    return
                made.put((item, None))
                del item
                go.acquire()
                if stop.is_set():
                    return
        except BaseException as exc:  # noqa: BLE001 - the caller re-raises it
            made.put((_END, exc))

    worker = threading.Thread(target=work, name="startrack-ahead", daemon=True)
    started = False
    try:
        worker.start()
        started = True
        while True:
            item, exc = made.get()
            if exc is not None:
                raise exc
            if item is _END:
                return
            go.release()
            yield item
            del item
    finally:
        stop.set()
        go.release()
        if started:
            worker.join()
        close = getattr(it, "close", None)
        if close is not None:
            close()


MAX_BUILD_THREADS = 4
"""At most this many threads share one step of a database build by default (:func:`build_threads`)."""

THREADS_ENV = "STARTRACK_BUILD_THREADS"
"""Environment variable that sets the threads of a database build (a positive integer; 1: one thread)."""


def build_threads() -> int:
    """Threads a database build splits one step over: ``$STARTRACK_BUILD_THREADS`` when set, else the CPUs
    this process may run on (``os.sched_getaffinity``; ``os.cpu_count`` where that is missing), at most
    :data:`MAX_BUILD_THREADS`. The database is the same whatever the number.

    Raises
    ------
    ValueError
        If the environment variable is set to anything but a positive integer.
    """
    text = os.environ.get(THREADS_ENV, "").strip()
    if text:
        if not (text.isdigit() and int(text) > 0):
            raise ValueError(f"{THREADS_ENV} = {text!r} is not allowed: expected a positive integer (threads, e.g. 2)")
        return int(text)
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        usable = os.cpu_count() or 1
    return max(1, min(MAX_BUILD_THREADS, usable))


def even_cuts(n: int, min_per_part: int, threads: int | None = None) -> list[int]:
    """Bounds ``[0, ..., n]`` of consecutive parts of ``n`` items about equal in size, one a thread (``threads``,
    default :func:`build_threads`), each at least ``min_per_part`` items (so one part below ``2 min_per_part``):
    a thread's start (~0.1 ms) is not spent on a few items.

    Examples
    --------
    >>> even_cuts(10, 3, threads=2)
    [0, 5, 10]
    >>> even_cuts(10, 6, threads=4)
    [0, 10]
    """
    parts = max(1, min(build_threads() if threads is None else int(threads), int(n) // max(int(min_per_part), 1)))
    return [int(n) * k // parts for k in range(parts + 1)]


def in_parallel(calls: Sequence[Callable[[], T]]) -> list[T]:
    """Each call's result, in order, the calls run at once: the first in this thread, each other one in a
    thread of its own (the work of compiled kernels that release the global interpreter lock, e.g. parts
    of a sort). All are waited for; then the first exception raised, in the order of ``calls``, is raised.

    Examples
    --------
    >>> in_parallel([lambda: 1, lambda: 2])
    [1, 2]
    """
    calls = list(calls)
    results: list = [None] * len(calls)
    errors: list = [None] * len(calls)

    def run(i: int) -> None:
        try:
            results[i] = calls[i]()
        except BaseException as exc:  # noqa: BLE001 - re-raised below, in the caller's thread
            errors[i] = exc

    threads = [
        threading.Thread(target=run, args=(i,), name="startrack-part", daemon=True) for i in range(1, len(calls))
    ]
    for t in threads:
        t.start()
    try:
        if calls:
            run(0)
    finally:
        for t in threads:
            t.join()
    for exc in errors:
        if exc is not None:
            raise exc
    return results


__all__ = ["ahead", "build_threads", "even_cuts", "in_parallel", "MAX_BUILD_THREADS", "THREADS_ENV"]
