"""Data safety shared by the commands that write files: output checks, exit statuses, folder locks.

- :func:`check_outputs` refuses, before anything is read or written, an output path that is an
  input (resolved: symbolic links and ``..`` do not hide it) or another output.
- :class:`FolderLock` is ``FOLDER/.startrack.lock``, created exclusively (``O_EXCL``), so that two
  runs writing into one folder do not interleave.

:func:`epilog` is the exit-status paragraph of a command's ``--help``; ``startrack.cli.main`` gives
status 1 for an input/output error (``OSError``) and 2 for a usage error.
"""

from __future__ import annotations

import os
from pathlib import Path

LOCK_NAME = ".startrack.lock"
"""The lock file of a folder that a command is writing into."""

HELP_WIDTH = 100
"""Width of the descriptions and epilogs this module wraps (they are shown as wrapped here)."""


def wrap(text: str) -> str:
    """A ``--help`` description wrapped to :data:`HELP_WIDTH` (paragraphs kept), for
    ``formatter_class=argparse.RawDescriptionHelpFormatter``, which shows it as is."""
    import textwrap

    return "\n\n".join(textwrap.fill(" ".join(par.split()), HELP_WIDTH) for par in text.split("\n\n"))


def epilog(ok: str, fail: str = "") -> str:
    """The ``--help`` epilog stating a command's exit statuses (``ok``: when it exits 0; ``fail``: when it exits 1
    besides an input/output error); use with ``formatter_class=argparse.RawDescriptionHelpFormatter``."""
    import textwrap

    rows = [
        ("0", ok),
        ("1", f"{fail + ', or ' if fail else ''}an input could not be read or an output could not be written"),
        ("2", "usage error (bad option, missing input, an output that would overwrite an input)"),
    ]
    return "exit status:\n" + "\n".join(
        textwrap.fill(text, HELP_WIDTH, initial_indent=f"  {code}  ", subsequent_indent="     ") for code, text in rows
    )


def add_quiet_option(p, what: str = "no progress bars or summary") -> None:
    """The ``--quiet`` option every command takes (errors are still printed on stderr)."""
    p.add_argument("--quiet", "-q", action="store_true", help=f"{what} (errors are still printed)")


def _resolved(path) -> Path:
    return Path(path).expanduser().resolve()


def check_outputs(inputs: dict, outputs: dict, *, allow_overwrite: dict | None = None) -> None:
    """Refuse outputs that would overwrite an input or one another (``CliError``, before any work).

    Parameters
    ----------
    inputs : dict
        ``{description: path or list of paths}`` of everything the command reads.
    outputs : dict
        ``{option name: path or None}`` of everything the command writes (None: not written).
    allow_overwrite : dict, optional
        ``{option name: descriptions of the inputs that this output may replace}`` (the user gave
        ``--overwrite``).
    """
    from startrack.cli import CliError

    seen_in = {}
    for what, paths in inputs.items():
        for p in [paths] if isinstance(paths, (str, Path)) else paths or []:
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
        if r in seen_in and seen_in[r][0] not in (allow_overwrite or {}).get(opt, ()):
            what, src = seen_in[r]
            hint = " (give --overwrite to replace it)" if what == "nominal camera" and opt == "-o" else ""
            raise CliError(f"{opt} {p} would overwrite the {what} {src}: choose another output file{hint}")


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
            return (
                f"{self.path.parent} is being written by another startrack run (process {pid}; lock file "
                f"{self.path}): wait for it to finish, or write elsewhere"
            )
        return (
            f"stale lock file {self.path} (left by a run that ended without removing it"
            + (f", process {pid}" if pid is not None else "")
            + "): delete it if no other startrack run "
            "writes into this folder"
        )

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


__all__ = ["LOCK_NAME", "HELP_WIDTH", "FolderLock", "add_quiet_option", "check_outputs", "epilog", "wrap"]
