"""The ``startrack`` command line: one module per subcommand in this package.

Each subcommand module defines ``add_parser(subparsers)`` that registers its
options and sets ``func`` to a function ``run(args) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = ["simulate", "centroid", "identify", "calibrate", "evaluate", "camera", "demo", "cache", "fit-scene"]


class CliError(Exception):
    """A user error: printed as ``startrack: error: ...`` with exit code 2."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``startrack`` parser: every subcommand, or with ``only`` (one of :data:`SUBCOMMANDS`) that one alone.

    A command line that names its subcommand first is parsed by the parser of that subcommand alone:
    the other subcommands' modules are not imported (~20 ms of start-up); it parses as the full one does.
    """
    from startrack import __version__

    p = argparse.ArgumentParser(prog="startrack", description="Star tracker simulator and calibration tool.")
    p.add_argument("--version", action="version", version=f"startrack {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS if only is None else [only]:
        try:
            mod = importlib.import_module(f"startrack.cli.{name.replace('-', '_')}")
        except ModuleNotFoundError as exc:
            if exc.name == f"startrack.cli.{name.replace('-', '_')}":
                continue  # subcommand not built yet
            raise
        mod.add_parser(sub)
    return p


def add_viz_options(p: argparse.ArgumentParser) -> None:
    """The ``--rerun`` / ``--rrd FILE`` options every command shares."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun", action="store_true", help="stream to a live rerun viewer")
    g.add_argument("--rrd", metavar="FILE.rrd", help="save a rerun recording to FILE.rrd")


def viz_from_args(args, name: str):
    """The rerun recording that ``--rrd`` / ``--rerun`` ask for; a viewer that cannot start is a usage error."""
    from startrack.app import viz

    try:
        return viz.from_args(args, name)
    except RuntimeError as exc:
        raise CliError(str(exc)) from exc


GLOB_CHARS = "*?["


def expand_inputs(items, suffixes=None, what: str = "image") -> list[str]:
    """Files, folders and glob patterns as a list of paths, in order.

    A folder gives its files with one of ``suffixes`` (default: the image suffixes of
    :data:`startrack.app.calibrate_folder.IMAGE_SUFFIXES`), sorted by name; a pattern the shell did not
    expand (``'frames/*.png'``) gives its matches sorted by name; anything else is kept as given (a missing
    file is reported when it is read). ``CliError`` for a folder without such files or a pattern that
    matches nothing.
    """
    import glob
    from pathlib import Path

    out = []
    for item in items:
        item = str(item)
        path = Path(item)
        if path.is_dir():
            found = _folder_files(path, suffixes)
            if not found:
                raise CliError(f"{item}: no {what} files in this folder")
            out += found
        elif not path.exists() and any(c in item for c in GLOB_CHARS):
            found = sorted(glob.glob(item))
            if not found:
                raise CliError(f"{item}: no file matches this pattern")
            out += found
        else:
            out.append(item)
    return out


def _folder_files(folder, suffixes) -> list[str]:
    if suffixes is None:
        from startrack.app.calibrate_folder import list_images

        return [str(p) for p in list_images(folder)]
    return [
        str(p)
        for p in sorted(folder.iterdir())
        if p.suffix.lower() in suffixes and not p.name.startswith(".") and p.is_file()
    ]


class Progress:
    """A progress bar on stderr for several items (none with ``quiet`` or one item).

    ``print`` writes a line to stdout (or ``file``) without breaking the bar; ``info`` writes to stderr
    unless ``quiet``.
    """

    def __init__(self, total: int, quiet: bool = False, desc: str = ""):
        self.quiet = quiet
        self.bar = None
        if not quiet and total > 1:
            self.bar = ProgressBar(total=total, desc=desc, unit="frame", file=sys.stderr)

    def print(self, text: str, file=None) -> None:
        file = sys.stdout if file is None else file
        if self.bar is not None:
            self.bar.write(text, file=file)
        else:
            print(text, file=file, flush=True)

    def info(self, text: str) -> None:
        if not self.quiet:
            self.print(text, file=sys.stderr)

    def update(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.bar is not None:
            self.bar.close()
        return False


class ProgressBar:
    """One line redrawn in place (tqdm's layout, ``identify:  37%|███▋      | 11/30 [00:01<00:01,  9.52frame/s]``),
    erased when closed.

    Drawn when made, then at most every :attr:`MIN_INTERVAL_S` and at the last item. Written here rather
    than taken from tqdm, whose import (its version lookup, logging, a monitor thread) costs ~15 ms and
    5 MB in every process of several frames.
    """

    MIN_INTERVAL_S = 0.1
    WIDTH = 10
    _EIGHTHS = " ▏▎▍▌▋▊▉"

    def __init__(self, total: int, desc: str = "", unit: str = "it", file=None):
        import time

        self._clock = time.monotonic
        self.total, self.desc, self.unit = int(total), desc, unit
        self.file = sys.stderr if file is None else file
        self.n, self.shown, self.t0 = 0, 0, self._clock()
        self._draw()

    def line(self) -> str:
        """The bar's text now."""
        elapsed = self._clock() - self.t0
        frac = min(self.n / self.total, 1.0) if self.total > 0 else 1.0
        eighths = int(frac * self.WIDTH * 8)
        full, part = divmod(eighths, 8)
        bar = ("█" * full + (self._EIGHTHS[part] if full < self.WIDTH else "")).ljust(self.WIDTH)
        rate = self.n / elapsed if self.n and elapsed > 0 else None
        if rate is None:
            rate_text, left = f"?{self.unit}/s", "?"
        else:
            rate_text = f"{rate:5.2f}{self.unit}/s" if rate >= 1 else f"{1 / rate:5.2f}s/{self.unit}"
            left = _clock_text(max(self.total - self.n, 0) / rate)
        head = f"{self.desc}: " if self.desc else ""
        return f"{head}{frac * 100:3.0f}%|{bar}| {self.n}/{self.total} [{_clock_text(elapsed)}<{left}, {rate_text}]"

    def _draw(self) -> None:
        text = self.line()
        self.file.write("\r" + text + " " * max(self.shown - len(text), 0))
        self.file.flush()
        self.shown, self.drawn = len(text), self._clock()

    def _erase(self) -> None:
        if self.shown:
            self.file.write("\r" + " " * self.shown + "\r")
            self.file.flush()
            self.shown = 0

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n >= self.total or self._clock() - self.drawn >= self.MIN_INTERVAL_S:
            self._draw()

    def write(self, text: str, file=None) -> None:
        """Print ``text`` (a line, to ``file``, default stdout) with the bar erased, then draw the bar again."""
        self._erase()
        print(text, file=sys.stdout if file is None else file, flush=True)
        self._draw()

    def close(self) -> None:
        self._erase()


def _clock_text(seconds: float) -> str:
    """``MM:SS`` or ``H:MM:SS``."""
    m, s = divmod(int(seconds), 60)
    h, m = divmod(m, 60)
    return f"{h:d}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _lenient_streams() -> None:
    """Text that the terminal cannot encode (a non-ASCII file name) is escaped rather than an error."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):
            pass


def _quiet_broken_pipe() -> int:
    """``startrack ... | head``: the reader left; stop without a message (exit 141, as for SIGPIPE)."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass  # stdout is not a real file (tests): nothing left to flush
    return 141


#: the BLAS thread count of a command whose environment sets none (before numpy is imported: :func:`main`)
BLAS_THREADS_DEFAULT = {"OPENBLAS_NUM_THREADS": "1"}


def _one_blas_thread() -> None:
    """BLAS on one thread unless the environment says otherwise (and when numpy is not imported yet).

    Every matrix here is tiny (3×3 rotations, (N, 3) star vectors, normal equations of a few terms):
    OpenBLAS's worker threads only spin beside the work, and beside the thread that reads the next
    image (:mod:`startrack.app.prefetch`) they cost a folder of 30 drifted frames ~20 % of its wall time
    and ~30 % of its CPU (1.12 -> 0.88 s, 1.77 -> 1.27 s CPU). Evaluation workers inherit it.
    """
    if "numpy" in sys.modules:
        return
    import os

    for name, value in BLAS_THREADS_DEFAULT.items():
        os.environ.setdefault(name, value)


def main(argv=None) -> int:
    """Run one subcommand; the exit status: its own, 2 for a usage error, 1 for an input/output error
    (a one-line message, never a traceback), 141 for a closed pipe, 130 for Ctrl-C."""
    _one_blas_thread()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    _lenient_streams()
    from startrack.io_util import set_notices

    # a database built on first use says so on stderr, unless --quiet (restored: main may be called in-process)
    notices_were = set_notices(not getattr(args, "quiet", False))
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"startrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:
        print(f"startrack {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except OSError as exc:
        print(f"startrack {args.command}: error: {_os_error_text(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        set_notices(notices_were)


def _os_error_text(exc: OSError) -> str:
    """``[Errno 13] Permission denied: 'x'`` as ``x: permission denied``."""
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror[0].lower()}{exc.strerror[1:]}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
