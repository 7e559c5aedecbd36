"""A generic on-disk cache for databases made of numpy arrays, memory-mapped when read.

A database (Pyramid pairs, NDSIA triangles, ...) is a dict of arrays built by
a pure function of some inputs. :func:`cached_arrays` stores it as one
uncompressed ``.npz`` file in :func:`startrack.io_util.cache_dir`, named after a
digest of those inputs, the database's format version and :data:`CONTAINER_VERSION`, so that

* a change of any input or of a format version selects a different file
  (stale caches are never read);
* the inputs are also written inside the file and compared on reading, so a
  digest collision or a renamed file cannot return the wrong database;
* a file that cannot be read (truncated, not a zip, a compressed or missing member,
  an array that runs past its member, or one refused by the caller's ``validate``
  function) is rebuilt and rewritten atomically;
* a cache folder that cannot be written (read-only) still works: the database is
  built and returned, and the write is skipped.

Reading maps the arrays of the file into memory (``numpy.memmap``, copy-on-write)
instead of loading them: a process reads from disk, and holds in memory, only the
pages it touches (a few k-vector windows of a 100 MB triangle table), and processes
share those pages through the page cache. Each member's data starts on a 64-byte
boundary (the local header is padded with an extra field), so the arrays are aligned.
The file stays an ordinary ``.npz`` that ``numpy.load`` reads. The members' CRCs
are not checked on reading (that would read every page): the file is trusted once
its structure, stored key and ``validate`` pass; it is only ever written whole by
an atomic rename.
"""

from __future__ import annotations

import hashlib
import io
import json
import struct
import sys
import time
import zipfile
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from startrack.ahead import ahead
from startrack.cachedir import ENV_MAX_MB, prune, touch
from startrack.io_util import atomic_path, cache_dir, notice

_KEY_FIELD = "__cache_key__"
CONTAINER_VERSION = 2
"""Version of the file layout (1: compressed-or-not ``numpy.savez``, loaded whole; 2: aligned, memory-mapped)."""
_ALIGN = 64  # bytes; numpy's own .npy header alignment
_LOCAL_HEADER = struct.Struct("<4s5H3L2H")  # zip local file header (30 bytes)
_ZIP64_EXTRA_BYTES = 20  # the zip64 extra field zipfile appends to a local header written with force_zip64
_PAD_EXTRA_ID = 0xD935  # extra-field id of zip alignment padding (as Android's zipalign writes)


def _canonical(obj):
    """JSON-able canonical form of a key value (numpy scalars/arrays allowed)."""
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return {
            "__ndarray_sha1__": hashlib.sha1(np.ascontiguousarray(obj).tobytes()).hexdigest(),
            "dtype": str(obj.dtype),
            "shape": list(obj.shape),
        }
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
    """The canonical text of a key (what is hashed and stored in the file), with both format versions."""
    return json.dumps(
        {"key": _canonical(dict(key)), "format_version": int(version), "container_version": CONTAINER_VERSION},
        sort_keys=True,
    )


def cache_path(name: str, key: Mapping, version: int):
    """Path of the cache file for ``name`` and ``key`` (it may not exist)."""
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ValueError(f"cache name must be a plain file-name stem, got {name!r}")
    digest = hashlib.sha1(cache_key_text(key, version).encode()).hexdigest()[:20]
    return cache_dir() / f"{name}-{digest}.npz"


# ---- writing ------------------------------------------------------------------
@dataclass(frozen=True)
class Pieces:
    """An array made on demand in C-order pieces, written without being held whole.

    ``pieces(*needed)`` yields arrays of ``dtype`` whose elements, in order, fill ``shape``; it must give
    the same arrays each call (a failed write is followed by :func:`materialize`). A piece must stay as
    it is until the piece after the next is asked for (a producer that refills a buffer alternates two):
    :func:`write_arrays` makes the next piece in a worker thread while it writes one
    (:func:`startrack.ahead.ahead`). ``needs`` names members before it that it reads, given to it in
    that order: when written, as maps of what the file holds (the build's own copies can go once
    written); in memory, as the arrays.
    """

    shape: tuple
    dtype: object
    pieces: Callable[..., Iterable[np.ndarray]]
    needs: tuple = ()


def _value(v):
    """An array value: itself, a zero-argument callable's result, or :class:`Pieces` (unchanged)."""
    if isinstance(v, Pieces):
        return v
    return np.asanyarray(v() if callable(v) else v)


def _materialized(v, done: Mapping) -> np.ndarray:
    v = _value(v)
    if not isinstance(v, Pieces):
        return np.asarray(v)
    out = np.empty(v.shape, v.dtype)
    flat = out.reshape(-1)
    w = 0
    for piece in v.pieces(*(done[n] for n in v.needs)):
        piece = np.asarray(piece, v.dtype).reshape(-1)
        flat[w : w + piece.size] = piece
        w += piece.size
        del piece
    if w != flat.size:
        raise ValueError(f"pieces of {w} elements for an array of shape {v.shape}")
    return out


def materialize(arrays: Mapping) -> dict[str, np.ndarray]:
    """The arrays of a mapping whose values may be arrays, zero-argument callables or :class:`Pieces`,
    made in the mapping's order (a later callable may use what an earlier piece computed)."""
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        out[k] = _materialized(v, out)
    return out


def _write_pieces(out, v: Pieces, needed=(), f=None) -> int | None:
    """Write ``v``'s pieces as one member's array; returns where its data start in ``f`` (the file under
    ``out``; None without it), so that a later member may need it."""
    dtype = np.dtype(v.dtype)
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(v.shape)}
    np.lib.format.write_array_header_1_0(out, header)
    start = None if f is None else f.tell()
    want = int(np.prod(v.shape, dtype=np.int64))
    step = max(1, WRITE_BYTES // max(dtype.itemsize, 1))
    w = 0
    for piece in ahead(v.pieces(*needed)):  # the next piece is made while this one is written
        flat = np.ascontiguousarray(piece, dtype).reshape(-1)
        for a in range(0, flat.size, step):
            out.write(_bytes_view(flat[a : a + step]))
        w += flat.size
        del piece, flat  # before the next piece is made
    if w != want:
        raise ValueError(f"pieces of {w} elements for an array of shape {v.shape}")
    return start


WRITE_BYTES = 64 << 10
"""Bytes per write of a member's data. The page cache keeps a written file in pieces (folios) as large as
the writes that made them (up to 2 MiB on Linux with large folios), and a fault of a process that maps
the file maps the whole piece, or the 64 kB around it for small pieces: a range search reading a few
entries of a database written in 16 MiB writes held ~1 MiB of the file in its memory for each (the
esa_tetra3 folder process 190 MB of its triangle database), written in 64 kB writes 64 kB."""


def _bytes_view(flat: np.ndarray) -> memoryview:
    """The bytes of a contiguous 1-D array, without a copy (``tobytes`` would make fresh memory for each write)."""
    return memoryview(flat.view(np.uint8)) if flat.dtype.itemsize else memoryview(b"")


def _write_array(out, arr, f=None) -> int | None:
    """``numpy.lib.format.write_array`` (its bytes for a C- or Fortran-contiguous array; any other is
    written in C order), the data written from the array itself: numpy writes a zip member through
    16 MiB copies (``tobytes``), fresh memory each. Returns where the data start in ``f`` (the file
    under ``out``; None without it)."""
    arr = np.asanyarray(arr)
    if arr.dtype.hasobject:  # refused, as write_array refuses it
        raise ValueError("object arrays cannot be written to a cache file")
    if not (arr.flags.c_contiguous or arr.flags.f_contiguous):
        arr = np.ascontiguousarray(arr)  # (not a 0-d array: ascontiguousarray would make it 1-d)
    header = np.lib.format.header_data_from_array_1_0(arr)
    np.lib.format.write_array_header_1_0(out, header)
    start = None if f is None else f.tell()
    if arr.dtype.itemsize:
        flat = (arr.T if header["fortran_order"] else arr).reshape(-1)  # the data in the header's order
        step = max(1, WRITE_BYTES // arr.dtype.itemsize)
        for a in range(0, flat.size, step):
            out.write(_bytes_view(flat[a : a + step]))
    return start


def _padding_extra(header_offset: int, member_name: bytes) -> bytes:
    """Extra-field bytes that put a member's data, after its local header, on an :data:`_ALIGN` boundary."""
    start = header_offset + _LOCAL_HEADER.size + len(member_name) + _ZIP64_EXTRA_BYTES
    pad = -start % _ALIGN
    if 0 < pad < 4:  # an extra field is at least its 4-byte (id, size) head
        pad += _ALIGN
    return struct.pack("<HH", _PAD_EXTRA_ID, pad - 4) + bytes(pad - 4) if pad else b""


def write_arrays(path, arrays: Mapping[str, np.ndarray], consume: bool = False) -> None:
    """Write ``arrays`` as an uncompressed ``.npz`` whose array data are 64-byte aligned, atomically.

    Readable by ``numpy.load`` and by :func:`map_arrays`. Object arrays are refused (``ValueError``).
    A value may also be a zero-argument callable (called when its member is written, after the
    members before it) or :class:`Pieces` (written piece by piece, reading the members it
    ``needs`` from the file as written): a build then holds one of its big arrays at a time.
    With ``consume`` (a dict) each value is taken out of ``arrays`` as it is written, so that
    nothing holds it after.
    """
    names = list(arrays)
    with (
        atomic_path(path, suffix=".npz") as tmp,
        open(tmp, "wb") as f,
        zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf,
    ):
        written: dict[str, tuple] = {}  # name -> (data offset, shape, dtype) in the file being written
        for name in names:
            value = arrays.pop(name) if consume else arrays[name]
            arr = _value(value)
            del value
            if np.dtype(arr.dtype).hasobject:
                raise ValueError(f"array {name!r} has dtype object; store numeric or string arrays")
            member = f"{name}.npy"
            info = zipfile.ZipInfo(member, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            info.extra = _padding_extra(f.tell(), member.encode())
            with zf.open(info, "w", force_zip64=True) as out:
                if isinstance(arr, Pieces):
                    f.flush()
                    needed = [_written_map(tmp, *written[n]) for n in arr.needs]
                    written[name] = (_write_pieces(out, arr, needed, f), tuple(arr.shape), np.dtype(arr.dtype))
                    del needed
                else:
                    written[name] = (_write_array(out, arr, f), arr.shape, arr.dtype)
            del arr  # a big member is let go once written


def _written_map(path, offset, shape, dtype) -> np.ndarray:
    """A member already written to ``path`` (flushed), mapped copy-on-write (writable, as :func:`map_arrays`'
    maps: the compiled kernels take both alike)."""
    if int(np.prod(shape, dtype=np.int64)) == 0:
        return np.zeros(shape, dtype)
    if offset is None:
        raise ValueError("a member a later one needs was not written from a C-contiguous array")
    return np.memmap(path, dtype=dtype, mode="c", offset=offset, shape=shape).view(np.ndarray)


# ---- reading ------------------------------------------------------------------
def _member_data_start(f, info: zipfile.ZipInfo) -> int:
    """File offset of a stored member's bytes (after its local header)."""
    f.seek(info.header_offset)
    head = f.read(_LOCAL_HEADER.size)
    if len(head) != _LOCAL_HEADER.size:
        raise ValueError("truncated local header")
    fields = _LOCAL_HEADER.unpack(head)
    if fields[0] != b"PK\x03\x04":
        raise ValueError("bad local header signature")
    return info.header_offset + _LOCAL_HEADER.size + fields[9] + fields[10]


def _map_member(path, f, info: zipfile.ZipInfo, file_size: int) -> np.ndarray:
    """One stored ``.npy`` member as a copy-on-write memory map (plain ndarray view)."""
    if info.compress_type != zipfile.ZIP_STORED:
        raise ValueError(f"member {info.filename} is compressed")
    start = _member_data_start(f, info)
    f.seek(start)
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    if dtype.hasobject:
        raise ValueError(f"member {info.filename} holds objects")
    offset = f.tell()
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if offset + nbytes > min(start + info.file_size, file_size):
        raise ValueError(f"member {info.filename} runs past its end")
    if nbytes == 0:
        return np.zeros(shape, dtype, order="F" if fortran else "C")
    order = "F" if fortran else "C"
    try:
        return np.memmap(path, dtype=dtype, mode="c", offset=offset, shape=shape, order=order).view(np.ndarray)
    except OSError:  # a file system that cannot map files: read the array instead
        f.seek(offset)
        return np.fromfile(f, dtype=dtype, count=nbytes // dtype.itemsize).reshape(shape, order=order)


def map_arrays(path) -> dict[str, np.ndarray]:
    """The arrays of an uncompressed ``.npz`` (e.g. one :func:`write_arrays` wrote), memory-mapped copy-on-write.

    Raises
    ------
    OSError, ValueError, zipfile.BadZipFile
        When the file is missing, not a zip, or has a compressed, duplicated or truncated member.
    """
    out = {}
    with open(path, "rb") as f, zipfile.ZipFile(f) as zf:
        file_size = f.seek(0, io.SEEK_END)
        for info in zf.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if name in out:
                raise ValueError(f"member {info.filename} appears twice")
            out[name] = _map_member(path, f, info, file_size)
    return out


def _read(path, key_text: str, validate) -> dict[str, np.ndarray] | None:
    try:
        arrays = map_arrays(path)
        stored = arrays.pop(_KEY_FIELD, None)
        if stored is None or stored.shape != () or str(stored[()]) != key_text:
            return None
    except Exception:  # truncated / not a zip / bad member: rebuild
        return None
    if validate is not None:
        try:
            if not validate(arrays):
                return None
        except Exception:
            return None
    touch(path)  # its last use, for the cache's least-recently-used pruning
    return arrays


def _write_or_skip(path, arrays: dict) -> bool:
    """Write the cache file (True), or say why not (False); prunes the cache folder after a write.
    ``arrays`` is emptied as it is written (see :func:`write_arrays`' ``consume``)."""
    try:
        write_arrays(path, arrays, consume=True)
    except OSError as exc:  # read-only or full cache folder: the database is still returned
        print(
            f"startrack: could not write the cache file {path} ({exc}); it will be rebuilt next time", file=sys.stderr
        )
        return False
    try:
        removed = prune(keep=[path], folder=Path(path).parent)
    except (OSError, ValueError) as exc:
        print(f"startrack: cache not pruned ({exc})", file=sys.stderr)
        return True
    if removed:  # information, not a fault: a notice, which --quiet silences
        from startrack.io_util import notice

        mib = sum(e.size_bytes for e in removed) / 2**20
        notice(f"cache over its cap (${ENV_MAX_MB}): removed {len(removed)} least recently used file(s), {mib:.0f} MiB")
    return True


def cached_arrays(
    name: str,
    key: Mapping,
    build: Callable[[], Mapping[str, np.ndarray]],
    *,
    version: int = 1,
    validate: Callable[[dict], bool] | None = None,
    use_cache: bool = True,
    what: str | None = None,
) -> dict[str, np.ndarray]:
    """Return the arrays built by ``build()``, memory-mapped from the on-disk cache when it is valid.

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
        an exception) means corrupt, and the database is rebuilt. It sees memory
        maps: checks of shapes and of a few elements cost nothing, a scan of a
        whole array reads it from disk.
    use_cache : bool
        ``False`` always builds and neither reads nor writes the cache.
    what : str, optional
        What the database is, for the notices of a build for the cache (a build takes seconds:
        :func:`startrack.io_util.notice` says it started and how long it took); default
        ``"the <name> database"``.

    Returns
    -------
    dict of str to ndarray
        The database arrays (same names as ``build`` returned). From the cache, and once
        written to it, they are copy-on-write memory maps: writing to one changes this
        process's copy only. ``build``'s values may be zero-argument callables or
        :class:`Pieces` (see :func:`write_arrays`): made when written, or in memory
        (:func:`materialize`) when the cache cannot be written.
    """
    if not use_cache:
        return materialize(build())
    key_text = cache_key_text(key, version)
    try:
        path = cache_path(name, key, version)
    except OSError as exc:  # no cache folder can be made: build every time
        print(f"startrack: no cache folder ({exc}); building {name} without a cache", file=sys.stderr)
        path = None
    if path is not None and path.is_file():
        arrays = _read(path, key_text, validate)
        if arrays is not None:
            return arrays
    what = what or f"the {name} database"
    if path is not None:
        notice(f"building {what} (once: it is cached for later runs in {path.parent}) ...")
    t0 = time.perf_counter()
    built = {_KEY_FIELD: np.array(key_text), **build()}
    names = list(built)
    for k in names[1:]:
        if k.startswith("__"):
            raise ValueError(f"database array names must not start with '__', got {k!r}")
    if path is not None:
        # written member by member, each let go once written (a Pieces member reads earlier ones from the file)
        if _write_or_skip(path, built):
            try:  # what was written, mapped: the build's memory goes back
                arrays = map_arrays(path)
            except (OSError, ValueError, zipfile.BadZipFile):
                arrays = None
            if arrays is not None:
                arrays.pop(_KEY_FIELD, None)
                notice(f"built {what} in {time.perf_counter() - t0:.1f} s ({path.stat().st_size / 1e6:.0f} MB)")
                return arrays
        if len(built) != len(names):  # the write failed part way, its members gone: built again, in memory
            built = {_KEY_FIELD: None, **build()}
    built.pop(_KEY_FIELD, None)
    out = materialize(built)
    for k, v in out.items():
        if v.dtype == object:
            raise ValueError(f"database array {k!r} has dtype object; store numeric or string arrays")
    return out


def cached_keys(name: str, version: int) -> list[tuple[Path, dict]]:
    """``(path, key)`` of the readable cache files of ``name`` at format ``version`` in the cache folder.

    ``key`` is the stored canonical form (floats as their ``repr`` text): for finding a
    database built for other inputs that serves these (e.g. a wider field of view). Only the
    small key member of each file is read; files that cannot be read are left out.
    """
    try:
        folder = cache_dir()
    except OSError:
        return []
    out = []
    for path in sorted(folder.glob(f"{name}-*.npz")):
        try:
            with zipfile.ZipFile(path) as zf, zf.open(f"{_KEY_FIELD}.npy") as f:
                stored = json.loads(str(np.lib.format.read_array(f)[()]))
        except Exception:  # noqa: BLE001 - unreadable or foreign file: not a candidate
            continue
        if stored.get("format_version") == version and stored.get("container_version") == CONTAINER_VERSION:
            out.append((path, stored.get("key", {})))
    return out


__all__ = [
    "Pieces",
    "materialize",
    "cached_keys",
    "cached_arrays",
    "cache_path",
    "cache_key_text",
    "write_arrays",
    "map_arrays",
    "CONTAINER_VERSION",
]
