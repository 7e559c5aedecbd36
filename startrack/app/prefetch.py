"""Read the next input in a background thread while the current one is processed.

Decoding an image file (PNG's inflate, TIFF, JPEG) and converting it to float takes about as long as
centroiding and identifying it (15 ms against 14 ms for a 1024² PNG of the paper's camera), and both
run mostly outside Python's global interpreter lock (the decoders, numpy's casts, the compiled
kernels). A folder is therefore identified one read ahead: frame ``i + 1`` is read while frame ``i``
is identified, in order, with at most ``ahead`` frames in memory beyond the current one. See
docs/architecture.md ("Application layer").
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")


class Prefetcher(Generic[T, R]):
    """``load(item)`` of each of ``items``, in order, computed ``ahead`` items in advance in one thread.

    Parameters
    ----------
    items : iterable
        The inputs, in the order :meth:`next` returns them.
    load : callable
        ``load(item) -> result``; must be safe to run in another thread (it should only read).
    ahead : int
        Items loaded in advance (>= 1; 0 loads each item when it is asked for, in this thread).

    Examples
    --------
    >>> with Prefetcher([1, 2, 3], lambda x: x * x) as pre:
    ...     [pre.next() for _ in range(3)]
    [(1, 1), (2, 4), (3, 9)]
    """

    def __init__(self, items: Iterable[T], load: Callable[[T], R], ahead: int = 1):
        if ahead < 0:
            raise ValueError(f"ahead must be >= 0, got {ahead}")
        self._items = deque(items)
        self._load = load
        self._ahead = ahead
        self._pending: deque = deque()  # (item, concurrent.futures.Future)
        self._pool = None
        if ahead:  # concurrent.futures (and logging) imported only when reading ahead: ~8 ms
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="startrack-read")

    def _fill(self, n: int) -> None:
        """Submit reads until ``n`` are pending (or no item is left)."""
        while self._items and len(self._pending) < n:
            item = self._items.popleft()
            self._pending.append((item, self._pool.submit(self._load, item)))

    def next(self) -> tuple[T, R]:
        """``(item, load(item))`` of the next item; re-raises what ``load`` raised for it.

        Raises ``StopIteration`` when every item was returned.
        """
        if self._pool is None:
            if not self._items:
                raise StopIteration
            item = self._items.popleft()
            return item, self._load(item)
        self._fill(1)
        if not self._pending:
            raise StopIteration
        item, future = self._pending.popleft()
        self._fill(self._ahead)  # the next reads start before this item is processed
        return item, future.result()

    def close(self) -> None:
        """Cancel the reads not started; wait for the one running (a file read: milliseconds)."""
        self._items.clear()
        if self._pool is not None:
            for _, future in self._pending:
                future.cancel()
            self._pending.clear()
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Prefetcher[T, R]:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["Prefetcher"]
