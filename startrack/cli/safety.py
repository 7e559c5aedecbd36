"""Data safety shared by the commands that write files: output checks, exit statuses, folder locks.

- :func:`check_outputs` refuses, before anything is read or written, an output path that is an
  input (resolved: symbolic links and ``..`` do not hide it) or another output.
- :func:`exit_status` turns an input/output error (``OSError``) into exit status 1 with a message
  (a missing input file stays a usage error, exit status 2, as everywhere in the CLI).
- :class:`FolderLock` is ``FOLDER/.startrack.lock``, created exclusively (``O_EXCL``), so that two
  runs writing into one folder do not interleave.

:data:`EXIT_EPILOG` is the exit-status paragraph of a command's ``--help`` (see docs/architecture.md).
"""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

LOCK_NAME = ".startrack.lock"
"""The lock file of a folder that a command is writing into."""

EXIT_EPILOG = ("exit status: 0 {ok}; 1 {fail}an input/output error (the output cannot be written, the folder is "
               "busy); 2 a usage error (bad option, missing input file, an output that would overwrite an input)")


def epilog(ok: str, fail: str = "") -> str:
    """The ``--help`` epilog stating a command's exit statuses (``ok``: when it exits 0)."""
    return EXIT_EPILOG.format(ok=ok, fail=f"{fail}, or " if fail else "")


def add_quiet_option(p, what: str = "no progress bars or summary") -> None:
    """The ``--quiet`` option every command takes (errors are still printed on stderr)."""
    p.add_argument("--quiet", "-q", action="store_true", help=f"{what} (errors are still printed)")


def _resolved(path) -> Path:
    return Path(path).expanduser().resolve()


def check_outputs(inputs: dict, outputs: dict, *, allow_overwrite: tuple = ()) -> None:
    """Refuse outputs that would overwrite an input or one another (``CliError``, before any work).

    Parameters
    ----------
    inputs : dict
        ``{description: path or list of paths}`` of everything the command reads.
    outputs : dict
        ``{option name: path or None}`` of everything the command writes (None: not written).
    allow_overwrite : tuple of str
        Descriptions of inputs that an output may replace (the user gave ``--overwrite``).
    """
    from startrack.cli import CliError
    seen_in = {}
    for what, paths in inputs.items():
        for p in ([paths] if isinstance(paths, (str, Path)) else paths or []):
            seen_in.setdefault(_resolved(p), (what, p))
    seen_out = {}
    for opt, p in outputs.items():
        if p is None:
            continue
        r = _resolved(p)
        if r.is_dir():
            raise CliError(f"{opt} {p} is a folder, expected a file name")
        if r in seen_out:
            raise CliError(f"{opt} {p} is also the {seen_out[r]} output: give them different files")
        seen_out[r] = opt
        if r in seen_in and seen_in[r][0] not in allow_overwrite:
            what, src = seen_in[r]
            hint = " (give --overwrite to replace it)" if what in ("nominal camera",) else ""
            raise CliError(f"{opt} {p} would overwrite the {what} {src}: choose another output file{hint}")


def exit_status(command: str):
    """Decorate a subcommand's ``run``: an ``OSError`` (other than a missing input file) gives exit status 1."""
    def wrap(run):
        @functools.wraps(run)
        def wrapped(args) -> int:
            try:
                return run(args)
            except FileNotFoundError:
                raise
            except OSError as exc:
                print(f"startrack {command}: error: {exc}", file=sys.stderr)
                return 1
        return wrapped
    return wrap


class FolderLock:
    """``FOLDER/.startrack.lock``, held while a command writes into ``FOLDER`` (a context manager).

    The file is created with ``O_CREAT | O_EXCL`` (atomic on local file systems) and holds the
    process id; it is removed on exit, also after an error. A lock that exists is refused with
    ``FileExistsError`` naming the file (and whether its process still runs, for a stale lock).
    """

    def __init__(self, folder, command: str):
        self.path = Path(folder) / LOCK_NAME
        self.command = command
        self._held = False

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            raise FileExistsError(self._busy_message()) from None
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()} {self.command}\n")
        self._held = True
        return self

    def _busy_message(self) -> str:
        try:
            pid = int(self.path.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            pid = None
        if pid is not None and _process_exists(pid):
            return (f"{self.path.parent} is being written by another startrack run (process {pid}; lock file "
                    f"{self.path}): wait for it to finish, or write elsewhere")
        return (f"stale lock file {self.path} (left by a run that ended without removing it"
                + (f", process {pid}" if pid is not None else "") + "): delete it if no other startrack run "
                "writes into this folder")

    def __exit__(self, *exc):
        if self._held:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self._held = False


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


__all__ = ["LOCK_NAME", "FolderLock", "add_quiet_option", "check_outputs", "epilog", "exit_status"]
