"""A generic on-disk cache for databases made of numpy arrays.

A database (Pyramid pairs, NDSIA triangles, ...) is a dict of arrays built by
a pure function of some inputs. :func:`cached_arrays` stores it as one ``.npz``
file in :func:`startrack.io_util.cache_dir`, named after a digest of those
inputs and a format version, so that

* a change of any input or of the format version selects a different file
  (stale caches are never read);
* the inputs are also written inside the file and compared on reading, so a
  digest collision or a renamed file cannot return the wrong database;
* a file that cannot be read (truncated, corrupt, missing arrays, or refused by
  the caller's ``validate`` function) is rebuilt and rewritten atomically.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping

import numpy as np

from startrack.io_util import atomic_write_npz, cache_dir

_KEY_FIELD = "__cache_key__"


def _canonical(obj):
    """JSON-able canonical form of a key value (numpy scalars/arrays allowed)."""
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {"__ndarray_sha1__": hashlib.sha1(np.ascontiguousarray(obj).tobytes()).hexdigest(),
                "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return repr(float(obj))
    if isinstance(obj, float):
        return repr(obj)  # exact: 29.0 and 29.000000001 are different keys
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    raise TypeError(f"cache key values must be str/int/float/bool/None/list/dict/ndarray, got {type(obj).__name__}")


def cache_key_text(key: Mapping, version: int) -> str:
    """The canonical text of a key (what is hashed and stored in the file)."""
    return json.dumps({"key": _canonical(dict(key)), "format_version": int(version)}, sort_keys=True)


def cache_path(name: str, key: Mapping, version: int):
    """Path of the cache file for ``name`` and ``key`` (it may not exist)."""
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ValueError(f"cache name must be a plain file-name stem, got {name!r}")
    digest = hashlib.sha1(cache_key_text(key, version).encode()).hexdigest()[:20]
    return cache_dir() / f"{name}-{digest}.npz"


def _read(path, key_text: str, validate) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if _KEY_FIELD not in z.files or str(z[_KEY_FIELD][()]) != key_text:
                return None
            arrays = {n: z[n] for n in z.files if n != _KEY_FIELD}
    except Exception:  # truncated / not a zip / bad array: rebuild
        return None
    if validate is not None:
        try:
            if not validate(arrays):
                return None
        except Exception:
            return None
    return arrays


def cached_arrays(name: str, key: Mapping, build: Callable[[], Mapping[str, np.ndarray]], *,
                  version: int = 1, validate: Callable[[dict], bool] | None = None,
                  use_cache: bool = True) -> dict[str, np.ndarray]:
    """Return the arrays built by ``build()``, from the on-disk cache when it is valid.

    Parameters
    ----------
    name : str
        File-name stem of the database (e.g. ``"pyramid"``).
    key : mapping
        Everything the database depends on (catalogue digest, angles, ...):
        str, int, float, bool, None, lists, dicts or numpy arrays. Floats are
        compared exactly.
    build : callable
        ``build() -> {array_name: ndarray}``; called on a cache miss. Array
        names must not start with ``"__"``; object arrays are not allowed.
    version : int
        Format version of the database; bump it whenever ``build`` changes.
    validate : callable, optional
        ``validate(arrays) -> bool`` run on a cached file's arrays; ``False`` (or
        an exception) means corrupt, and the database is rebuilt.
    use_cache : bool
        ``False`` always builds and neither reads nor writes the cache.

    Returns
    -------
    dict of str to ndarray
        The database arrays (same names as ``build`` returned).
    """
    if not use_cache:
        return {k: np.asarray(v) for k, v in build().items()}
    key_text = cache_key_text(key, version)
    path = cache_path(name, key, version)
    if path.is_file():
        arrays = _read(path, key_text, validate)
        if arrays is not None:
            return arrays
    built = {k: np.asarray(v) for k, v in build().items()}
    for k, v in built.items():
        if k.startswith("__"):
            raise ValueError(f"database array names must not start with '__', got {k!r}")
        if v.dtype == object:
            raise ValueError(f"database array {k!r} has dtype object; store numeric or string arrays")
    atomic_write_npz(path, **{_KEY_FIELD: np.array(key_text)}, **built)
    return built


__all__ = ["cached_arrays", "cache_path", "cache_key_text"]
