"""Iterate one item ahead: the next item of an iterator is made in a worker thread while the caller uses one.

A database build makes its arrays in pieces and writes each to the cache file as it comes
(:class:`startrack.identify.cache.Pieces`); making a piece (compiled kernels, numpy) and writing one
(the file's ``write``, zip's CRC) both run outside Python's global interpreter lock, so on two cores
the two overlap. :func:`ahead` is that overlap for any iterator whose items stay valid until the item
after the next is asked for (a producer that refills buffers alternates two of them). See
docs/architecture.md ("Database builds").
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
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


__all__ = ["ahead"]
