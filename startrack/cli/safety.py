"""Data safety shared by the commands that write files: output checks and exit statuses.

- :func:`check_outputs` (the one owner of this check) refuses, before anything is read or written,
  an output path that is an input (resolved: symbolic links and ``..`` do not hide it) or another
  output.
- The folder lock and the frame-folder check live in the core, :mod:`startrack.folders`, shared
  with the Python API.

:func:`epilog` is the exit-status paragraph of a command's ``--help``; ``startrack.cli.main`` gives
status 1 for an input/output error (``OSError``) and 2 for a usage error.
"""

from __future__ import annotations

import os
from pathlib import Path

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


def _named(items, what: str) -> list[tuple[str, object]]:
    """``[(description, path), ...]`` of a ``{description: path or paths}`` dict or of a sequence of paths."""
    if isinstance(items, dict):
        pairs = items.items()
    else:
        pairs = [(what, p) for p in items or []]
    out = []
    for name, paths in pairs:
        for p in [paths] if isinstance(paths, (str, os.PathLike)) else paths or []:
            if p is not None:
                out.append((name, p))
    return out


def check_outputs(inputs, outputs, *, allow_overwrite: dict | None = None) -> None:
    """Refuse outputs that would overwrite an input or one another (``CliError``, before any work).

    Paths are compared resolved (``~``, ``..`` and symbolic links do not hide a file).

    Parameters
    ----------
    inputs : dict or sequence
        ``{description: path or list of paths}`` of everything the command reads, or a sequence of
        paths (each described as "input"); None entries are skipped.
    outputs : dict or sequence
        ``{option name: path or None}`` of everything the command writes (None: not written), or a
        sequence of paths (each named "output").
    allow_overwrite : dict, optional
        ``{option name: descriptions of the inputs that this output may replace}`` (the user gave
        ``--overwrite``).
    """
    from startrack.cli import CliError

    seen_in = {}
    for what, p in _named(inputs, "input"):
        seen_in.setdefault(_resolved(p), (what, p))
    seen_out = {}
    for opt, p in _named(outputs, "output"):
        r = _resolved(p)
        if r.is_dir():
            raise CliError(f"{opt} {p} is a folder, expected a file name")
        if r in seen_out:
            other, q = seen_out[r]
            label = "another output" if other == "output" else f"the {other} output"
            raise CliError(f"{opt} {p} is also {label} ({q}): give them different files")
        seen_out[r] = (opt, p)
        if r in seen_in and seen_in[r][0] not in (allow_overwrite or {}).get(opt, ()):
            what, src = seen_in[r]
            hint = " (give --overwrite to replace it)" if what == "nominal camera" and opt == "-o" else ""
            raise CliError(
                f"{opt} {p} would overwrite the {what} {src} (refusing to overwrite an input): "
                f"choose another output file{hint}"
            )


def is_folder_output(out) -> bool:
    """Whether output path ``out`` names a folder: an existing one, or a path ending in ``/``."""
    return Path(out).is_dir() or str(out).endswith(("/", "\\"))


def check_output_folder(out) -> None:
    """``PermissionError`` (exit 1) unless the folder of output ``out`` can be written (or created), checked
    before any frame is processed; ``NotADirectoryError`` when a path component is a file."""
    p = Path(out)
    folder = p if is_folder_output(out) else p.parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise NotADirectoryError(20, "not a folder (checked before starting)", str(existing))
    if not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(13, "folder is not writable (checked before starting)", str(existing))


__all__ = [
    "HELP_WIDTH",
    "add_quiet_option",
    "check_output_folder",
    "check_outputs",
    "epilog",
    "is_folder_output",
    "wrap",
]
