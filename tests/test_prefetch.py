"""startrack.app.prefetch: the next input is read in another thread while this one is processed, in order,
at most ``ahead`` in advance; a load's exception reaches the caller at its item."""

import threading

import pytest

from startrack.app.prefetch import Prefetcher

WAIT_S = 10.0  # generous: these tests wait for events, they do not time anything


def test_results_in_order_and_stop_iteration():
    with Prefetcher(range(7), lambda x: x * x) as pre:
        got = [pre.next() for _ in range(7)]
        with pytest.raises(StopIteration):
            pre.next()
    assert got == [(i, i * i) for i in range(7)]


def test_the_next_item_is_read_while_this_one_is_processed_and_no_further():
    started = {i: threading.Event() for i in range(4)}
    release = {i: threading.Event() for i in range(4)}
    threads = {}

    def load(i):
        threads[i] = threading.current_thread().name
        started[i].set()
        assert release[i].wait(WAIT_S)
        return i

    release[0].set()
    with Prefetcher(range(4), load, ahead=1) as pre:
        assert pre.next() == (0, 0)
        # item 1 starts without being asked for; item 2 waits for item 1's turn to come
        assert started[1].wait(WAIT_S)
        assert not started[2].is_set()
        release[1].set()
        assert pre.next() == (1, 1)
        assert started[2].wait(WAIT_S)
        release[2].set(), release[3].set()
        assert [pre.next() for _ in range(2)] == [(2, 2), (3, 3)]
    assert threads[1] != threading.current_thread().name


def test_a_failed_load_raises_at_its_item_and_the_others_go_on():
    def load(i):
        if i == 1:
            raise OSError("cannot read 1")
        return i

    with Prefetcher(range(3), load) as pre:
        assert pre.next() == (0, 0)
        with pytest.raises(OSError, match="cannot read 1"):
            pre.next()
        assert pre.next() == (2, 2)


def test_ahead_zero_loads_in_this_thread_and_close_cancels_the_rest():
    names = []
    with Prefetcher(range(2), lambda i: names.append(threading.current_thread().name), ahead=0) as pre:
        pre.next(), pre.next()
    assert names == [threading.current_thread().name] * 2
    loaded = []
    pre = Prefetcher(range(100), loaded.append, ahead=1)
    pre.next()
    pre.close()
    assert len(loaded) <= 3  # the one asked for, the one read ahead, at most one running at close
    with pytest.raises(StopIteration):
        pre.next()
    with pytest.raises(ValueError, match="ahead"):
        Prefetcher([], print, ahead=-1)
