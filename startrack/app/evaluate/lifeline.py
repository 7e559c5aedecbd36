"""Worker processes that end with the evaluation that started them, and ignore Ctrl-C.

- :func:`die_with_parent` (called in a pool worker's initializer): the worker exits as soon as
  its parent process is gone, also when the parent was killed (``SIGKILL``) and could not stop its
  pool. On Linux the kernel kills it (``prctl(PR_SET_PDEATHSIG, SIGKILL)``); everywhere a daemon
  thread waits on multiprocessing's parent sentinel (a pipe whose other end only the parent holds:
  it reads end-of-file when the parent ends) and exits the process.
- :func:`children_without_sigint`: processes started inside the block are born with ``SIGINT``
  blocked, so that a Ctrl-C in the terminal (sent to the whole process group) reaches only the
  parent, which ends its workers; a worker interrupted while it is still importing would print a
  traceback. The parent receives a Ctrl-C of that moment when the block ends.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from contextlib import contextmanager

PR_SET_PDEATHSIG = 1
"""``prctl`` option: the signal a process gets when the thread that created it ends (Linux)."""

ORPHAN_EXIT_STATUS = 70
"""Exit status of a worker that ended because its parent had gone."""


def _set_parent_death_signal(sig: int) -> bool:
    """``prctl(PR_SET_PDEATHSIG, sig)`` on Linux; False where it is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent() -> None:
    """Make this process (a multiprocessing child) exit when its parent process ends.

    Does nothing in a process that multiprocessing did not start (no parent sentinel). The parent
    ending normally is not a concern: it stops its pool first.
    """
    import multiprocessing as mp

    parent = mp.parent_process()
    if parent is None:
        return
    _set_parent_death_signal(signal.SIGKILL)

    def watch() -> None:
        parent.join()  # returns when the sentinel pipe reads end-of-file: the parent has ended
        os._exit(ORPHAN_EXIT_STATUS)

    threading.Thread(target=watch, name="startrack-parent-watch", daemon=True).start()
    if not parent.is_alive():  # it ended before the death signal was armed
        os._exit(ORPHAN_EXIT_STATUS)


@contextmanager
def children_without_sigint():
    """Within the block, processes this thread starts inherit ``SIGINT`` blocked (POSIX) or ignored.

    POSIX: the signal is blocked in this thread, and a Ctrl-C of that moment is delivered when the
    block ends. Elsewhere (Windows), ``SIGINT`` is ignored during the block (main thread only).
    """
    if hasattr(signal, "pthread_sigmask"):
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        return
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old_handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old_handler)


__all__ = ["die_with_parent", "children_without_sigint", "ORPHAN_EXIT_STATUS"]
