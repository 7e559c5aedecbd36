"""``startrack evaluate --workers 2``: its workers end with it, when it is killed (SIGKILL) and on Ctrl-C (SIGINT to
the process group, as a terminal sends it), and a Ctrl-C prints no traceback (startrack.app.evaluate.lifeline)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux)")

WAIT_S = 60.0  # generous deadlines for a loaded machine; nothing here asserts a duration


def _workers_of(pid: int) -> list[int]:
    """Process ids of the multiprocessing workers whose parent is ``pid`` (forked on Linux, spawned elsewhere:
    every child but multiprocessing's resource tracker)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"resource_tracker" not in cmd:
            out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _wait_until(predicate, timeout_s: float = WAIT_S, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


def _start(tmp_path):
    exe = Path(sys.executable).parent / "startrack"
    cmd = (
        [str(exe)]
        if exe.exists()
        else [sys.executable, "-c", "import sys; from startrack.cli import main; sys.exit(main())"]
    )
    err = open(tmp_path / "stderr.txt", "w")
    # runs enough to be still running when the tests act (forked workers make ~200 runs a second here)
    proc = subprocess.Popen(
        [*cmd, "evaluate", "paper/test1", "--runs", "5000", "--workers", "2", "-o", str(tmp_path / "out")],
        stdout=subprocess.DEVNULL,
        stderr=err,
        start_new_session=True,  # its own process group: SIGINT to the group is a terminal's Ctrl-C
        # a shell's background job (make test &) inherits SIGINT ignored; a terminal's command does not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    err.close()
    assert _wait_until(lambda: len(_workers_of(proc.pid)) >= 2 or proc.poll() is not None), "no workers started"
    workers = _workers_of(proc.pid)
    assert len(workers) == 2, (proc.poll(), (tmp_path / "stderr.txt").read_text()[-2000:])
    return proc, workers


def _cleanup(proc, workers) -> None:
    for pid in [proc.pid, *workers]:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)
    proc.wait(WAIT_S)


def test_workers_end_when_the_evaluation_is_killed(tmp_path):
    proc, workers = _start(tmp_path)
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(WAIT_S)
        assert _wait_until(lambda: not any(_alive(w) for w in workers)), [w for w in workers if _alive(w)]
    finally:
        _cleanup(proc, workers)


@pytest.mark.parametrize("after_s", [0.0, 1.0])  # while the workers import, and while they build/run
def test_ctrl_c_ends_the_workers_without_tracebacks(tmp_path, after_s):
    proc, workers = _start(tmp_path)
    try:
        time.sleep(after_s)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(WAIT_S) == 130
        assert _wait_until(lambda: not any(_alive(w) for w in workers))
        err = (tmp_path / "stderr.txt").read_text()
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
        assert "interrupted (Ctrl-C)" in err and (tmp_path / "out" / "results.partial.json").is_file()
    finally:
        _cleanup(proc, workers)
