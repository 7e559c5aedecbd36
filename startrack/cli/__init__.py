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
    """A tqdm progress bar on stderr for several items (none with ``quiet`` or one item); tqdm loads lazily.

    ``print`` writes a line to stdout (or ``file``) without breaking the bar; ``info`` writes to stderr
    unless ``quiet``.
    """

    def __init__(self, total: int, quiet: bool = False, desc: str = ""):
        self.quiet = quiet
        self.bar = None
        if not quiet and total > 1:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, leave=False, dynamic_ncols=True)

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


def main(argv=None) -> int:
    """Run one subcommand; the exit status: its own, 2 for a usage error, 1 for an input/output error
    (a one-line message, never a traceback), 141 for a closed pipe, 130 for Ctrl-C."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    _lenient_streams()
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


def _os_error_text(exc: OSError) -> str:
    """``[Errno 13] Permission denied: 'x'`` as ``x: permission denied``."""
    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror[0].lower()}{exc.strerror[1:]}"
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
