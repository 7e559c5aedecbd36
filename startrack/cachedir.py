"""The on-disk cache folder's contents: list, size cap with least-recently-used eviction, clear.

Databases and the parsed catalogue are cached in :func:`startrack.io_util.cache_dir`
(``$STARTRACK_CACHE_DIR``, default ``~/.cache/startrack``), one file per set of inputs. A
file's modification time is its last use (readers touch it), so pruning removes the files
used longest ago until the folder is under the cap: ``$STARTRACK_CACHE_MAX_MB`` (MiB,
default 4096). ``startrack cache list|prune|clear`` exposes this.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

from startrack.io_util import cache_dir

ENV_MAX_MB = "STARTRACK_CACHE_MAX_MB"
DEFAULT_MAX_MB = 4096.0
#: cache files startrack writes (anything else in the folder is left alone): by suffix, and by name
SUFFIXES = (".npz",)
NAMES = ("size-estimates.json",)  # startrack.app.databases.ESTIMATES_FILE


@dataclass(frozen=True)
class CacheEntry:
    """One cache file: ``path``, ``size_bytes`` and ``last_used`` (POSIX seconds)."""

    path: Path
    size_bytes: int
    last_used: float

    @property
    def kind(self) -> str:
        """What it caches: the file name up to its key (``pyramid``, ``ndsia-triangles``, ``hip2``)."""
        return self.path.stem if self.path.name in NAMES else self.path.stem.rsplit("-", 1)[0]


def max_cache_bytes(max_mb: float | None = None) -> int:
    """The size cap in bytes: ``max_mb``, else ``$STARTRACK_CACHE_MAX_MB``, else 4096 MiB."""
    if max_mb is None:
        text = os.environ.get(ENV_MAX_MB)
        if text is None:
            max_mb = DEFAULT_MAX_MB
        else:
            try:
                max_mb = float(text)
            except ValueError:
                raise ValueError(f"{ENV_MAX_MB}={text!r}: expected a number of MiB") from None
    if not max_mb >= 0:
        raise ValueError(f"the cache size cap must be >= 0 MiB, got {max_mb}")
    return int(max_mb * 2**20)


def entries(folder: Path | None = None) -> list[CacheEntry]:
    """Cache files, most recently used first."""
    d = Path(folder) if folder is not None else cache_dir()
    out = []
    for p in d.iterdir():
        if p.is_file() and (p.suffix in SUFFIXES or p.name in NAMES) and not p.name.startswith("."):
            st = p.stat()
            out.append(CacheEntry(p, int(st.st_size), float(st.st_mtime)))
    return sorted(out, key=lambda e: -e.last_used)


def touch(path) -> None:
    """Mark a cache file as used now (its modification time); silently skipped when read-only."""
    try:
        os.utime(path, None)
    except OSError:
        pass


def prune(max_bytes: int | None = None, keep=(), folder: Path | None = None) -> list[CacheEntry]:
    """Remove the least recently used cache files until the folder holds at most ``max_bytes``.

    ``keep``: paths never removed (e.g. the file just written). Returns the removed entries.
    """
    cap = max_cache_bytes() if max_bytes is None else int(max_bytes)
    keep = {Path(k).resolve() for k in keep}
    items = entries(folder)
    total = sum(e.size_bytes for e in items)
    removed = []
    for e in reversed(items):  # oldest first
        if total <= cap:
            break
        if e.path.resolve() in keep:
            continue
        try:
            e.path.unlink()
        except FileNotFoundError:
            pass
        except OSError:
            continue
        total -= e.size_bytes
        removed.append(e)
    return removed


def clear(folder: Path | None = None) -> list[CacheEntry]:
    """Remove every cache file; returns what was removed."""
    return prune(0, folder=folder)


def describe(e: CacheEntry, now: float | None = None) -> str:
    """One line: size, last use, kind, file name."""
    age_h = ((now or time.time()) - e.last_used) / 3600
    return f"{e.size_bytes / 2**20:10.1f} MiB  {age_h:8.1f} h ago  {e.kind:<18} {e.path.name}"


__all__ = [
    "CacheEntry",
    "entries",
    "prune",
    "clear",
    "touch",
    "max_cache_bytes",
    "describe",
    "ENV_MAX_MB",
    "DEFAULT_MAX_MB",
]
