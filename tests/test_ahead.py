"""One item ahead in a worker thread (startrack.ahead): order, overlap, the two-buffer bound, errors, early close;
and calls run at once (in_parallel, build_threads)."""

import threading

import pytest

from startrack.ahead import MAX_BUILD_THREADS, THREADS_ENV, ahead, build_threads, even_cuts, in_parallel


def test_items_come_in_order_and_all():
    assert list(ahead(range(50))) == list(range(50))
    assert list(ahead([])) == []
    assert list(ahead(iter([None, 0, "x"]))) == [None, 0, "x"]


def test_the_next_item_is_made_while_the_caller_holds_one():
    made_second = threading.Event()

    def producer():
        yield 0
        made_second.set()
        yield 1

    it = ahead(producer())
    assert next(it) == 0
    # the caller has not asked for item 1: a worker that made it anyway sets the event
    assert made_second.wait(timeout=30.0)
    assert next(it) == 1


def test_an_item_is_never_made_two_ahead_of_the_callers():
    log = []
    lock = threading.Lock()

    def producer():
        for k in range(6):
            with lock:
                log.append(("make", k))
            yield k

    for k in ahead(producer()):
        with lock:
            log.append(("got", k))
            made = [j for e, j in log if e == "make"]
        assert max(made) <= k + 1  # when the caller has item k, at most item k + 1 has been started
    for k in range(2, 6):  # item k started only after the caller received item k - 1
        assert log.index(("make", k)) > log.index(("got", k - 1))


def test_an_error_is_raised_where_its_item_would_come():
    def producer():
        yield 1
        yield 2
        raise KeyError("the third")

    got = []
    with pytest.raises(KeyError, match="the third"):
        for x in ahead(producer()):
            got.append(x)
    assert got == [1, 2]


def test_closing_early_stops_the_worker_and_closes_the_generator():
    closed, started = threading.Event(), []

    def producer():
        try:
            for k in range(1000):
                started.append(k)
                yield k
        finally:
            closed.set()

    before = threading.active_count()
    for x in ahead(producer()):
        if x == 3:
            break
    assert closed.is_set() and max(started) <= 5  # stopped after the item it was making
    assert threading.active_count() == before

    def failing_caller():
        for x in ahead(producer()):
            if x == 1:
                raise ValueError("caller")

    closed.clear()
    with pytest.raises(ValueError, match="caller"):
        failing_caller()
    assert closed.is_set()


def test_in_parallel_runs_the_calls_at_once_and_gives_their_results_in_order():
    assert in_parallel([]) == []
    assert in_parallel([lambda: "only"]) == ["only"]
    barrier = threading.Barrier(3, timeout=30.0)  # passed only when all three run at the same time

    def call(k):
        barrier.wait()
        return k * k, threading.get_ident()

    got = in_parallel([lambda k=k: call(k) for k in range(3)])
    assert [r for r, _ in got] == [0, 1, 4]
    assert got[0][1] == threading.get_ident()  # the first in the caller's thread
    assert len({t for _, t in got}) == 3


def test_in_parallel_waits_for_every_call_then_raises_the_first_error_in_order():
    done = []
    slow_started = threading.Event()

    def slow():
        slow_started.set()
        threading.Event().wait(0.2)
        done.append("slow")

    def late_error():
        slow_started.wait(30.0)
        raise KeyError("second")

    def first_error():
        slow_started.wait(30.0)
        raise ValueError("first")

    before = threading.active_count()
    with pytest.raises(ValueError, match="first"):
        in_parallel([slow, first_error, late_error])
    assert done == ["slow"]  # not left running
    assert threading.active_count() == before
    with pytest.raises(KeyError, match="second"):
        in_parallel([lambda: None, late_error])


def test_build_threads_from_the_cpus_or_the_environment(monkeypatch):
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert 1 <= build_threads() <= MAX_BUILD_THREADS
    monkeypatch.setenv(THREADS_ENV, " 7 ")
    assert build_threads() == 7  # the user's number, above the default cap too
    for bad in ("0", "-2", "1.5", "two"):
        monkeypatch.setenv(THREADS_ENV, bad)
        with pytest.raises(ValueError, match=THREADS_ENV):
            build_threads()


def test_even_cuts_are_consecutive_parts_of_at_least_the_minimum():
    for n, least, threads in ((0, 5, 2), (9, 5, 2), (10, 5, 2), (1001, 100, 3), (7, 1, 4), (100, 0, 3)):
        cuts = even_cuts(n, least, threads)
        sizes = [b - a for a, b in zip(cuts[:-1], cuts[1:])]
        assert cuts[0] == 0 and cuts[-1] == n and len(sizes) <= threads
        assert len(sizes) == max(1, min(threads, n // max(least, 1)))
        assert max(sizes) - min(sizes) <= 1  # about equal
        assert len(sizes) == 1 or min(sizes) >= least
