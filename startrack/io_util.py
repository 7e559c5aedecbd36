"""Small file helpers: atomic writes, the cache folder, and notices on stderr.

Every file startrack writes goes to a temporary name in the same folder and
is renamed into place, so a crash never leaves a half-written file.

:func:`notice` prints what a user should know about a pause (a database built on
first use, seconds long) on stderr; the command line's ``--quiet`` turns notices
off (:func:`set_notices`), errors are printed regardless.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def cache_dir() -> Path:
    """The on-disk cache folder: ``$STARTRACK_CACHE_DIR`` or ``~/.cache/startrack`` (created).

    Raises ``NotADirectoryError`` naming the path (and the variable) when it, or a parent, is a file,
    and ``PermissionError`` likewise when it cannot be created.
    """
    env = os.environ.get("STARTRACK_CACHE_DIR")
    d = Path(env).expanduser() if env else Path.home() / ".cache" / "startrack"
    where = f"STARTRACK_CACHE_DIR={env}" if env else f"the cache folder {d}"
    if d.exists() and not d.is_dir():
        raise NotADirectoryError(f"{where} is a file, not a folder: point STARTRACK_CACHE_DIR at a folder")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        raise NotADirectoryError(
            f"{where} cannot be created: a part of the path is a file ({exc.strerror}); "
            "point STARTRACK_CACHE_DIR at a folder"
        ) from None
    except PermissionError as exc:
        raise PermissionError(
            f"{where} cannot be created ({exc.strerror}): point STARTRACK_CACHE_DIR at a writable folder"
        ) from None
    return d


_NOTICES_ENV = "STARTRACK_NOTICES"
_NOTICES = {"on": os.environ.get(_NOTICES_ENV, "1") != "0"}


@contextmanager
def updated_environ(env: dict):
    """``os.environ`` updated with ``env`` for the block (processes spawned meanwhile inherit it), then as it
    was (a variable that was unset is removed again)."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def set_notices(on: bool) -> bool:
    """Turn :func:`notice` on or off for this process and the processes it starts (``$STARTRACK_NOTICES``:
    a spawned evaluation worker builds its own databases); returns the previous setting."""
    was = _NOTICES["on"]
    _NOTICES["on"] = bool(on)
    os.environ[_NOTICES_ENV] = "1" if on else "0"
    return was


def notice(text: str) -> None:
    """``startrack: text`` on stderr (flushed), unless notices are off (:func:`set_notices`)."""
    if _NOTICES["on"]:
        print(f"startrack: {text}", file=sys.stderr, flush=True)


@contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix, dir=path.parent
    )
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, obj, indent: int = 1) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def atomic_write_npz(path, **arrays) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


def to_jsonable(obj):
    """Convert numpy scalars/arrays inside ``obj`` to plain Python for ``json``; NaN and ±inf become ``None``.

    JSON has no NaN (``json.dumps`` would write the non-standard ``NaN`` that strict readers refuse), so a
    value that is not a finite number is written ``null``: the result passes ``json.dumps(..., allow_nan=False)``.
    """
    return json.loads(json.dumps(obj, default=_json_default), parse_constant=lambda _name: None)
