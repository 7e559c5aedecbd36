"""Output folders that several runs may write: the folder lock and the frame-folder check.

Shared by ``startrack simulate`` and :func:`startrack.simulate` (docs/architecture.md, core):

- :class:`FolderLock` is ``FOLDER/.startrack.lock``, created exclusively (``O_EXCL``), so that two
  runs writing into one folder cannot interleave: the second gets ``FileExistsError`` naming the
  process that holds the folder.
- :func:`check_frame_folder` refuses (:class:`FolderRefused`, a ``ValueError``) a non-empty folder
  that is not this scene's earlier output unless the caller overwrites, and a folder another run
  is writing (``FileExistsError``).
"""

from __future__ import annotations

import os
from pathlib import Path

LOCK_NAME = ".startrack.lock"
"""The lock file of a folder that a run is writing into."""


class FolderRefused(ValueError):
    """An output folder that holds something else than what this run would write there."""


class FolderLock:
    """``FOLDER/.startrack.lock``, held while a run writes into ``FOLDER`` (a context manager).

    The file is created with ``O_CREAT | O_EXCL`` (atomic on local file systems) and holds the
    process id and ``command``; it is removed on exit, also after an error. A lock that exists is
    refused with ``FileExistsError`` naming the file (and whether its process still runs, for a
    stale lock).
    """

    def __init__(self, folder, command: str = "startrack"):
        self.path = Path(folder) / LOCK_NAME
        self.command = command
        self._held = False

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            raise FileExistsError(busy_message(self.path)) from None
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()} {self.command}\n")
        self._held = True
        return self

    def __exit__(self, *exc):
        if self._held:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
            self._held = False


def busy_message(lock_path) -> str:
    """Why the folder of lock file ``lock_path`` cannot be written: another run holds it, or a stale lock."""
    lock_path = Path(lock_path)
    try:
        pid = int(lock_path.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        pid = None
    if pid is not None and process_exists(pid):
        return (
            f"{lock_path.parent} is being written by another startrack run (process {pid}; lock file "
            f"{lock_path}): wait for it to finish, or write elsewhere"
        )
    return (
        f"stale lock file {lock_path} (left by a run that ended without removing it"
        + (f", process {pid}" if pid is not None else "")
        + "): delete it if no other startrack run writes into this folder"
    )


def process_exists(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def check_frame_folder(out, scene_toml: str, overwrite: bool, overwrite_hint: str = "overwrite=True") -> str | None:
    """Check that a scene's frames may be written into folder ``out`` before any is rendered.

    Parameters
    ----------
    out : path
        The output folder.
    scene_toml : str
        The scene this run writes (``Scene.to_toml()``); the folder's ``scene.toml`` is compared with it,
        comments aside.
    overwrite : bool
        Whether the caller replaces another scene's frames.
    overwrite_hint : str
        How the caller asks for it, for the message (``--overwrite`` on the command line).

    Returns
    -------
    str or None
        None when ``out`` is new, empty or holds the very same scene (same frames and seed); else a
        description of what ``overwrite`` replaces.

    Raises
    ------
    FolderRefused
        ``out`` is a file, or a non-empty folder of something else and ``overwrite`` is False.
    FileExistsError
        Another run holds ``out``'s lock file (:class:`FolderLock`), or a stale lock is left there.
    """
    from startrack.frames import SCENE_COPY

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FolderRefused(f"output {out} exists and is not a folder")
    if not out.is_dir():
        return None
    if (out / LOCK_NAME).exists():
        raise FileExistsError(busy_message(out / LOCK_NAME))
    entries = [p for p in out.iterdir() if p.name != LOCK_NAME]
    if not entries:
        return None
    copy = out / SCENE_COPY
    old = copy.read_text(encoding="utf-8", errors="replace") if copy.is_file() else None
    if old is not None and _settings(old) == _settings(scene_toml):
        return None
    what = (
        "another scene, or other frames or seed, than this run (its scene.toml differs)"
        if old is not None
        else f"{len(entries)} files that are not a startrack frame folder"
    )
    if not overwrite:
        raise FolderRefused(
            f"output folder {out} holds {what}: give {overwrite_hint} to replace its frames, or write elsewhere"
        )
    return what


def _settings(toml_text: str) -> list[str]:
    """The lines of a scene copy without its comments (which name the file it came from)."""
    return [ln.strip() for ln in toml_text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


__all__ = ["LOCK_NAME", "FolderLock", "FolderRefused", "busy_message", "check_frame_folder", "process_exists"]
