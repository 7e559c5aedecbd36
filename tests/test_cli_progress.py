"""startrack.cli.Progress: the progress bar on stderr (tqdm's layout), erased at the end, lines printed beside it."""

import io

from startrack.cli import Progress, ProgressBar


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_bar_text_follows_the_count_and_the_clock():
    out = io.StringIO()
    bar = ProgressBar(30, desc="identify", unit="frame", file=out)
    clock = bar._clock = _Clock()
    bar.t0 = clock.t
    assert bar.line() == "identify:   0%|          | 0/30 [00:00<?, ?frame/s]"
    clock.t += 1.1
    bar.n = 11  # 10 frames a second: 19 left, 1.9 s
    assert bar.line() == "identify:  37%|███▋      | 11/30 [00:01<00:01, 10.00frame/s]"
    clock.t += 120.0
    bar.n = 30
    assert bar.line() == "identify: 100%|██████████| 30/30 [02:01<00:00,  4.04s/frame]"  # under 1 a second


def test_progress_draws_the_last_count_prints_beside_and_erases(capsys):
    with Progress(3, desc="identify") as p:
        for i in range(3):
            p.print(f"line {i}")
            p.update()
    cap = capsys.readouterr()
    assert cap.out == "line 0\nline 1\nline 2\n"
    assert "3/3 [" in cap.err and cap.err.endswith("\r")  # the final count drawn, then the line erased
    last = cap.err.rstrip("\r").rsplit("\r", 1)[-1]
    assert last.strip() == ""


def test_one_item_or_quiet_draws_nothing(capsys):
    for total, quiet in ((1, False), (5, True)):
        with Progress(total, quiet=quiet, desc="x") as p:
            p.print("a")
            p.info("b")
            p.update()
    cap = capsys.readouterr()
    assert cap.out == "a\na\n" and cap.err == "b\n"
