"""The non-dimensional database of NDSIA (paper Section 2.1, Table 1).

Every triangle of catalogue stars whose three sides are at most ``fov_rad``
(use the camera's *diagonal* field of view, see docs/architecture.md), with its three
dihedral angles sorted ascending and its stars in the matching order:

=========  ==========================================================
``angles_rad`` (M, 3)   smallest, middle, largest dihedral angle (rad)
``stars`` (M, 3)        catalogue rows of the stars at those vertices
=========  ==========================================================

plus an :class:`~startrack.identify.ndkv.NDKVector` over ``angles_rad`` for
the orthogonal range searches.

Build: :func:`~startrack.identify.chord_pairs.chord_pairs` gives every pair closer than the
FOV; triangles ``i < j < k`` are the pairs ``(i, j)`` extended by each upper
neighbour ``k`` of ``j`` for which ``(i, k)`` is also a pair (a sorted merge of
the two upper adjacencies, compiled: :mod:`startrack.identify.triangle_kernels`, which
also writes the dihedral angles' arguments and sorts each row). The result is cached
on disk (:mod:`startrack.identify.cache`), keyed by the catalogue's content, the FOV and
:data:`FORMAT_VERSION`. The cache holds the k-vector's derived arrays too (its entries and
fence, about 98 bytes a triangle on disk), so that a cached database is memory-mapped as it
is: a process reads only the pages its range searches touch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from startrack.ahead import build_threads, in_parallel
from startrack.catalog import Catalog, catalog_key
from startrack.geometry import RAD_PER_ARCSEC
from startrack.identify.cache import Pieces, cached_arrays, cached_keys
from startrack.identify.chord_pairs import chord_pairs
from startrack.identify.ndkv import FENCE, NDKVector
from startrack.identify.ndkv_build import default_bins, dimension_pieces
from startrack.identify.stable_sort import sorted_rows, sorted_with_order
from startrack.identify.star_index import star_index_dtype
from startrack.identify.triangle_kernels import (
    apply_codes3,
    count_triangles,
    fill_triangles,
    fill_triangles_range,
    sort_rows3,
    sort_rows3_coded,
    subset_rows,
    triangles_per_vertex,
    triangles_within,
    vertices_range,
)

FORMAT_VERSION = 6  # 2: close doubles left out, coarser k-vector grid; 3: int64 orders and sorted copies stored;
# 4: the k-vector's entries (blocked, values beside packed positions and rows) and fence in place of the
# orders and sorted copies; 5: the entries' values float32 and their row and position int32 (20 bytes, not 32);
# 6: the stars uint16 for catalogues of up to 65,536 stars (startrack.identify.star_index)


@dataclass(frozen=True)
class TriangleDatabase:
    """The non-dimensional (dihedral-angle) star-triangle database.

    Attributes
    ----------
    catalog : Catalog
        The stars the rows of ``stars`` refer to.
    fov_rad : float
        Largest side (interstellar angle) of the triangles kept, radians.
    min_separation_rad : float
        Stars closer than this to another star are not in any triangle.
    excluded : (E,) int64
        Catalogue rows of those stars.
    angles_rad : (M, 3) float64
        Dihedral angles sorted ascending per triangle (Table 1 rows 1-3).
    stars : (M, 3) uint16 or int32
        Catalogue rows of the vertices in the order of ``angles_rad`` (rows 4-6); the dtype is
        :func:`~startrack.identify.star_index.star_index_dtype` of the catalogue's size.
    ndkv : NDKVector
        Range-search structure over ``angles_rad``.
    build_seconds : float
        Time to build (0 when loaded from the cache).
    """

    catalog: Catalog
    fov_rad: float
    min_separation_rad: float
    excluded: np.ndarray
    angles_rad: np.ndarray
    stars: np.ndarray
    ndkv: NDKVector = field(repr=False)
    build_seconds: float = 0.0
    from_cache: bool = False

    def __len__(self) -> int:
        return int(self.stars.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes of the table itself (angles + stars), as the paper's 99.46 MB counts it."""
        return int(self.angles_rad.nbytes + self.stars.nbytes)

    @property
    def nbytes_total(self) -> int:
        """Bytes including the n-dimensional k-vector."""
        k = self.ndkv
        return self.nbytes + int(k.entries.nbytes + k.fence.nbytes + k.kvs.nbytes + k.z0.nbytes + k.inv_h.nbytes)

    def hip(self, rows) -> np.ndarray:
        """HIP numbers of database triangle rows (..., 3)."""
        return self.catalog.hip[self.stars[np.asarray(rows)]]


def neighbour_pairs(vectors, max_angle_rad: float) -> np.ndarray:
    """All pairs ``(i, j)``, ``i < j``, of unit vectors at most ``max_angle_rad`` apart, sorted (P, 2) int64."""
    v = np.asarray(vectors, float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors must be (N, 3), got {v.shape}")
    if not (0.0 < max_angle_rad < np.pi):
        raise ValueError(f"max_angle_rad must be in (0, π), got {max_angle_rad}")
    chord = 2.0 * np.sin(max_angle_rad / 2.0)
    pairs = chord_pairs(v, chord)
    if pairs.size == 0:
        return np.zeros((0, 2), np.int64)
    pairs.sort(axis=1)
    # the chord test is exact up to rounding: re-check with the angle itself
    cosang = np.einsum("ij,ij->i", v[pairs[:, 0]], v[pairs[:, 1]])
    pairs = pairs[cosang >= np.cos(max_angle_rad)]
    return _lexicographic(pairs, v.shape[0])


def _lexicographic(pairs, n_vertices: int) -> np.ndarray:
    """``pairs`` (P, 2) of rows below ``n_vertices``, in ascending ``(first, second)`` order: what
    ``pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]`` gives, by one sort of the key ``first·n + second``
    (equal keys are equal rows; a quarter of lexsort's time), none when they are in order already."""
    a, b = pairs[:, 0], pairs[:, 1]
    if pairs.shape[0] < 2 or bool(np.all((a[1:] > a[:-1]) | ((a[1:] == a[:-1]) & (b[1:] >= b[:-1])))):
        return pairs
    n = np.int64(max(int(n_vertices), int(b.max()) + 1))
    key = np.sort(a.astype(np.int64) * n + b)
    out = np.empty(pairs.shape, pairs.dtype)
    np.floor_divide(key, n, out=out[:, 0], casting="unsafe")
    out[:, 1] = key - out[:, 0].astype(np.int64) * n
    return out


def _upper_adjacency(pairs, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR ``(start (n + 1,), nbr (P,))`` of pairs ``(low, high)``: the sorted upper neighbours of each vertex."""
    pairs = _lexicographic(pairs, n_vertices)
    start = np.searchsorted(pairs[:, 0], np.arange(int(n_vertices) + 1)).astype(np.int64)
    return start, np.ascontiguousarray(pairs[:, 1])


def triangles_from_pairs(pairs, n_vertices: int) -> np.ndarray:
    """Every triangle ``(i, j, k)``, ``i < j < k``, all of whose sides are in ``pairs`` (T, 3) int64,
    in lexicographic order.

    ``pairs`` must hold each pair once as ``(low, high)``.
    """
    pairs = np.asarray(pairs, np.int64)
    if pairs.size == 0:
        return np.zeros((0, 3), np.int64)
    start, nbr = _upper_adjacency(pairs, n_vertices)
    tri = np.empty((count_triangles(start, nbr), 3), np.int64)
    fill_triangles(start, nbr, np.zeros((0, 3)), tri, np.zeros(0), np.zeros((3, 0)), False)
    return tri


def sorted_triangles(pairs, vectors) -> tuple[np.ndarray, np.ndarray]:
    """The triangles of ``pairs`` (as :func:`triangles_from_pairs`) with their dihedral angles sorted.

    Returns ``angles_rad`` (T, 3) float64, ascending per row (the angles of
    :func:`~startrack.identify.dihedral.dihedral_angles`, bit for bit), and ``stars`` (T, 3) int32,
    the vertices in that order (ties in vertex order ``i, j, k``).
    """
    v = np.ascontiguousarray(vectors, dtype=np.float64)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    start, nbr = _upper_adjacency(pairs, v.shape[0])
    m = count_triangles(start, nbr) if pairs.size else 0
    tri = np.empty((m, 3), np.int32)
    sin_num = np.empty(m)
    cos_den = np.empty((3, m))
    if m:
        fill_triangles(start, nbr, v, tri, sin_num, cos_den, True)
    # numpy's arctan2 on contiguous columns, as dihedral_angles computes it (see triangle_kernels);
    # in place, and the vertices sorted in place: fresh memory is what a big build pays for
    for d in range(3):
        np.arctan2(sin_num, cos_den[d], out=cos_den[d])
    del sin_num
    ang = np.empty((m, 3))
    if m:
        sort_rows3(cos_den, tri, ang, tri)
    return ang, tri


#: triangles per piece of :func:`sorted_triangle_pieces` (whole first vertices: a piece may hold more)
PIECE_TRIANGLES = 1 << 20


def sorted_triangle_pieces(pairs, vectors, piece_triangles: int = PIECE_TRIANGLES):
    """:func:`sorted_triangles` in pieces: ``(m, angle_pieces, star_pieces)``, ``m`` the triangles.

    ``angle_pieces()`` and ``star_pieces()`` yield the rows of ``angles_rad`` (float64) and ``stars``
    (int32) in order, in pieces of the triangles of whole first vertices (about ``piece_triangles``
    rows), each made anew by the same steps as the whole arrays (the angles' arguments compiled, numpy's
    ``arctan2``, the rows sorted), into two buffers refilled in turn: each piece stays as it is until the
    piece after the next is asked for (:class:`~startrack.identify.cache.Pieces`). A full pass of
    ``angle_pieces`` keeps each row's vertex order as a one-byte code, so that ``star_pieces`` after it
    only enumerates the vertices again and reorders them (no angles; before it, it makes the angles too).
    A cold build writes them to the cache as they come instead of holding the arrays and their
    arguments whole: fresh memory costs 0.2-8 ms per MB at first touch on the machines this project ran
    on (docs/architecture.md), and a 4-million-triangle build touched ~260 MB of it before the file's
    own pages.
    """
    v = np.ascontiguousarray(vectors, dtype=np.float64)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    start, nbr = _upper_adjacency(pairs, v.shape[0])
    threads = build_threads()
    per_vertex = np.zeros(v.shape[0], np.int64)
    if pairs.size:  # in parts of the vertices, one a thread, of about the same work: d² for d upper neighbours
        work = np.cumsum(np.diff(start).astype(np.float64) ** 2)
        cuts = [0, *np.searchsorted(work, work[-1] * np.arange(1, threads) / threads).tolist(), v.shape[0]]
        in_parallel(
            [partial(triangles_per_vertex, start, nbr, a, max(a, b), per_vertex) for a, b in zip(cuts[:-1], cuts[1:])]
        )
    ends = np.concatenate([[0], np.cumsum(per_vertex)])
    m = int(ends[-1])
    spans, i0 = [], 0  # (first vertex, vertex after the last) of each piece
    while i0 < per_vertex.size and ends[i0] < m:
        i1 = max(int(np.searchsorted(ends, ends[i0] + piece_triangles, side="right")) - 1, i0 + 1)
        spans.append((i0, i1))
        i0 = i1
    rows = max((int(ends[b] - ends[a]) for a, b in spans), default=0)
    codes = np.empty(m, np.uint8)  # each row's vertex order (sort_rows3_coded), once a full angle pass made it
    coded = [False]

    def parts(a: int, b: int) -> list[tuple[int, int, int, int]]:
        """``(first vertex, vertex after the last, first row, rows)`` of the parts of span ``[a, b)``: whole
        first vertices, about as many triangles each, one for each thread; rows counted from the span's."""
        n = min(threads, b - a)
        targets = ends[a] + (ends[b] - ends[a]) * np.arange(1, n) // n
        cuts = [a, *np.clip(np.searchsorted(ends, targets, side="left"), a, b).tolist(), b]
        return [(x, y, int(ends[x] - ends[a]), int(ends[y] - ends[x])) for x, y in zip(cuts[:-1], cuts[1:])]

    def pieces(angles: bool):
        turns = 2 if len(spans) > 1 else 1  # what is yielded alternates two buffers (see Pieces)
        tris = [np.empty((rows, 3), np.int32) for _ in range(turns)]
        if not angles and coded[0]:
            for i, (a, b) in enumerate(spans):
                tri, e0 = tris[i % turns], int(ends[a])

                def vertices(x, y, r, k, tri=tri, e0=e0):
                    vertices_range(start, nbr, x, y, tri[r : r + k])
                    apply_codes3(tri[r : r + k], codes[e0 + r : e0 + r + k], tri[r : r + k])

                in_parallel([partial(vertices, *part) for part in parts(a, b)])
                yield tri[: int(ends[b]) - e0]
            return
        sin_num, cos_buf = np.empty(rows), np.empty(3 * rows)
        angs = [np.empty((rows, 3)) for _ in range(turns if angles else 1)]
        for i, (a, b) in enumerate(spans):
            tri, ang, e0 = tris[i % turns], angs[i % len(angs)], int(ends[a])

            def triangles(x, y, r, k, tri=tri, ang=ang, e0=e0):
                cos_den = cos_buf[3 * r : 3 * (r + k)].reshape(3, k)  # the part's three columns, each contiguous
                fill_triangles_range(start, nbr, v, x, y, tri[r : r + k], sin_num[r : r + k], cos_den)
                for d in range(3):  # numpy's arctan2 on contiguous columns, as sorted_triangles
                    np.arctan2(sin_num[r : r + k], cos_den[d], out=cos_den[d])
                if angles:
                    sort_rows3_coded(cos_den, tri[r : r + k], ang[r : r + k], codes[e0 + r : e0 + r + k])
                else:
                    sort_rows3(cos_den, tri[r : r + k], ang[r : r + k], tri[r : r + k])

            in_parallel([partial(triangles, *part) for part in parts(a, b)])
            k = int(ends[b]) - e0
            yield ang[:k] if angles else tri[:k]
        coded[0] = coded[0] or angles

    return m, (lambda: pieces(True)), (lambda: pieces(False))


def close_pair_stars(vectors, min_separation_rad: float) -> np.ndarray:
    """Rows of stars that have another star closer than ``min_separation_rad`` (sorted, unique)."""
    if min_separation_rad <= 0:
        return np.zeros(0, np.int64)
    return np.unique(neighbour_pairs(vectors, min_separation_rad))


def _build_arrays(vectors, fov_rad: float, min_separation_rad: float) -> dict:
    excluded = close_pair_stars(vectors, min_separation_rad)
    keep = np.setdiff1d(np.arange(vectors.shape[0]), excluded)
    pairs = keep[neighbour_pairs(vectors[keep], fov_rad)]
    m, angle_pieces, star_pieces = sorted_triangle_pieces(pairs, vectors)
    ang = Pieces((m, 3), np.float64, angle_pieces)
    return _arrays_of(ang, Pieces((m, 3), star_index_dtype(vectors.shape[0]), star_pieces), pairs, excluded)


def _arrays_of(ang, stars, pairs, excluded, orders=None) -> dict:
    """The cached arrays (the k-vector's entries and fence included, so that a cached database is
    memory-mapped as it is used, with no conversion or derivation on loading).

    The entries (:meth:`NDKVector.build`'s, with ``orders`` its sorting permutations when given) are
    made in pieces of :data:`~startrack.identify.ndkv_build.CHUNK` sorted positions as they are written
    (:class:`~startrack.identify.cache.Pieces`), one dimension's order at a time, and the k-vector's
    counts and fence with them, from the angles as the file holds them: a build holds two pieces of
    the entries, not a dimension's or all, the sorted points of one dimension (each sort, and each
    piece, shared by the CPUs' threads: :func:`startrack.ahead.in_parallel`; the sorts into the same
    buffers, fresh memory touched once), and neither its angles nor its stars once they are written
    (:func:`~startrack.identify.cache.materialize` makes them in memory).
    """
    m, nd = ang.shape
    nb = default_bins(m)
    kvs, z0, inv_h = np.empty((nd, nb + 2), np.int64), np.zeros(nd), np.ones(nd)
    fence = np.empty((nd, -(-m // FENCE)))

    def entries(angles):  # the angles as written (mapped from the file), not the build's copy: that one goes
        sort = None  # each dimension's sort (threads: sorted_rows) into the buffers of the one before
        for d in range(nd):
            if orders is None:
                od, rows = sort = sorted_rows(angles, d, out=sort)
            else:
                od, rows = orders[d], None
            kvs[d], (z0[d], inv_h[d]), fence_d, pieces = dimension_pieces(angles, d, nb, od, rows)
            del od, rows
            yield from pieces()
            fence[d] = fence_d
            del fence_d, pieces

    return {
        "angles_rad": ang,
        "stars": stars,
        "n_pairs": np.int64(pairs.shape[0]),
        "excluded": excluded,
        "ndkv_entries": Pieces((nd, m, nd + 2), np.int32, entries, needs=("angles_rad",)),
        "ndkv_kvs": lambda: kvs,
        "ndkv_z0": lambda: z0,
        "ndkv_inv_h": lambda: inv_h,
        "ndkv_fence": lambda: fence,
    }


SUPERSET_RATIO = 1.05
"""A database for a FOV up to this factor wider serves as the superset of a smaller FOV's."""


class _NotCached(Exception):
    pass


def _cached_superset(catalog: Catalog, digest: str, fov_rad: float, min_separation_rad: float):
    """The cached database of ``catalog`` with the smallest FOV in ``[fov_rad, SUPERSET_RATIO fov_rad]``
    (memory-mapped, nothing built), or None."""
    fovs = []
    for _, key in cached_keys("ndsia-triangles", FORMAT_VERSION):
        try:
            same = key["catalog"] == digest and key["n_stars"] == len(catalog)
            fov = float(key["fov_rad"])
            same = same and float(key["min_separation_rad"]) == min_separation_rad
        except (KeyError, TypeError, ValueError):
            continue
        if same and fov_rad < fov <= SUPERSET_RATIO * fov_rad:
            fovs.append(fov)
    for fov in sorted(fovs):
        try:
            return build_triangle_database(catalog, fov, min_separation_rad=min_separation_rad, _cached_only=True)
        except _NotCached:
            continue
    return None


def _superset_usable(superset, catalog_digest: str, fov_rad: float, min_separation_rad: float) -> bool:
    return (
        superset is not None
        and superset.fov_rad >= fov_rad
        and superset.min_separation_rad == min_separation_rad
        and catalog_key(superset.catalog) == catalog_digest
    )


def _derive_arrays(superset: TriangleDatabase, vectors, fov_rad: float, min_separation_rad: float) -> dict:
    """The arrays :func:`_build_arrays` gives for ``fov_rad``, from the database of a larger FOV.

    Its triangles whose three sides are pairs at ``fov_rad`` are those of the smaller FOV, in the
    same (lexicographic) order; each dimension's order is the superset's with the other rows
    left out, which is the order a sort gives unless the column holds equal values (then it is
    sorted again, as a build sorts it). Linear passes and the entries' sorts within
    blocks, no enumeration and no global sort.
    """
    excluded = close_pair_stars(vectors, min_separation_rad)
    if not np.array_equal(excluded, superset.excluded):
        return _build_arrays(vectors, fov_rad, min_separation_rad)
    keep = np.setdiff1d(np.arange(vectors.shape[0]), excluded)
    pairs = keep[neighbour_pairs(vectors[keep], fov_rad)]
    start, nbr = _upper_adjacency(pairs, vectors.shape[0])
    sup_stars = np.ascontiguousarray(superset.stars)
    mask = np.empty(sup_stars.shape[0], np.bool_)
    m = triangles_within(start, nbr.astype(np.int64), sup_stars, mask)
    nd = 3
    ang, stars = np.empty((m, nd)), np.empty((m, nd), star_index_dtype(vectors.shape[0]))
    orders = np.empty((nd, m), np.int64)
    subset_rows(mask, superset.angles_rad, sup_stars, superset.ndkv.orders, ang, stars, orders)
    for d in range(nd):
        col = ang[orders[d], d]
        if np.any(col[1:] == col[:-1]):  # ties: their order is the sort's, not the superset's
            orders[d] = sorted_with_order(ang[:, d])[0]
    return _arrays_of(ang, stars, pairs, excluded, orders)


def _validate_arrays(a: dict, n_stars: int) -> bool:
    """Shapes and dtypes of cached triangle arrays (no scan of the tables: they are memory-mapped)."""
    m = a["angles_rad"].shape[0]
    nd = 3
    shapes_ok = (
        a["angles_rad"].shape == (m, nd)
        and a["stars"].shape == (m, nd)
        and a["ndkv_entries"].shape == (nd, m, nd + 2)
        and a["ndkv_fence"].shape == (nd, -(-m // FENCE))
        and a["ndkv_kvs"].ndim == 2
        and a["ndkv_kvs"].shape[0] == nd
        and a["ndkv_kvs"].shape[1] >= 3
        and a["ndkv_z0"].shape == (nd,)
        and a["ndkv_inv_h"].shape == (nd,)
    )
    dtypes_ok = (
        a["angles_rad"].dtype == np.float64
        and a["stars"].dtype == star_index_dtype(n_stars)
        and a["ndkv_entries"].dtype == np.int32
        and a["ndkv_fence"].dtype == np.float64
        and a["ndkv_kvs"].dtype == np.int64
    )
    if not (shapes_ok and dtypes_ok):
        return False
    kvs = a["ndkv_kvs"]
    return bool(
        np.all(kvs[:, -1] == m)
        and np.all(kvs[:, 0] >= 0)
        and int(a["excluded"].max(initial=-1)) < n_stars
        and (m == 0 or (0 <= int(a["stars"][0].min()) and int(a["stars"][-1].max()) < n_stars))
    )


def _ndkv_of(arrays: dict) -> NDKVector:
    """The :class:`NDKVector` of (validated) cached or built arrays, without copies."""
    return NDKVector(
        np.ascontiguousarray(arrays["angles_rad"], dtype=np.float64),
        np.ascontiguousarray(arrays["ndkv_kvs"], dtype=np.int64),
        np.asarray(arrays["ndkv_z0"], float),
        np.asarray(arrays["ndkv_inv_h"], float),
        np.ascontiguousarray(arrays["ndkv_entries"], dtype=np.int32),
        np.ascontiguousarray(arrays["ndkv_fence"], dtype=np.float64),
    )


DEFAULT_MIN_SEPARATION_RAD = 300.0 * RAD_PER_ARCSEC


def build_triangle_database(
    catalog: Catalog,
    fov_rad: float,
    *,
    min_separation_rad: float = DEFAULT_MIN_SEPARATION_RAD,
    use_cache: bool = True,
    superset: TriangleDatabase | None = None,
    _cached_only: bool = False,
) -> TriangleDatabase:
    """Build (or load from the on-disk cache) the non-dimensional database of ``catalog``.

    Parameters
    ----------
    catalog : Catalog
        Stars to use (magnitude limit already applied).
    fov_rad : float
        Largest triangle side in radians: the camera's diagonal FOV,
        e.g. ``np.radians(camera.fov_deg()["diagonal"])``.
    min_separation_rad : float
        Stars with another catalogue star closer than this (close doubles, e.g.
        Albireo at 35", ε Lyrae) are left out: an observation of one of them
        matches its companion's triangles as well as its own, so it cannot be
        identified safely. Default 300" (about 4 px of the paper's camera);
        0 keeps every star.
    use_cache : bool
        Read and write the cache (``$STARTRACK_CACHE_DIR``).
    superset : TriangleDatabase, optional
        A database of the same catalogue and ``min_separation_rad`` for a FOV at least
        ``fov_rad`` (e.g. a nominal camera's, for a calibrated camera of a slightly longer focal
        length): on a cache miss the database is taken out of it (linear passes) instead of being
        built. The arrays are the same either way; a database that does not qualify is ignored.
        Without one, a cached database up to :data:`SUPERSET_RATIO` wider is looked for.
    """
    fov_rad = float(fov_rad)
    if not (0.0 < fov_rad < np.pi / 2):
        raise ValueError(f"fov_rad must be in (0, π/2) radians, got {fov_rad!r}")
    if len(catalog) < 3:
        raise ValueError(f"the catalogue has {len(catalog)} stars; a triangle database needs at least 3")
    vectors = np.asarray(catalog.vectors_icrs, float)
    min_separation_rad = float(min_separation_rad)
    if not (0.0 <= min_separation_rad < fov_rad):
        raise ValueError(f"min_separation_rad must be in [0, fov_rad), got {min_separation_rad!r}")
    key = {
        "catalog": catalog_key(catalog),
        "n_stars": len(catalog),
        "fov_rad": fov_rad,
        "min_separation_rad": min_separation_rad,
    }
    built = {}
    t0 = time.perf_counter()

    def build():
        if _cached_only:
            raise _NotCached
        sup = superset if _superset_usable(superset, key["catalog"], fov_rad, min_separation_rad) else None
        if sup is None and use_cache:
            sup = _cached_superset(catalog, key["catalog"], fov_rad, min_separation_rad)
        if sup is not None:
            arrays = _derive_arrays(sup, vectors, fov_rad, min_separation_rad)
        else:
            arrays = _build_arrays(vectors, fov_rad, min_separation_rad)
        built["seconds"] = 0.0  # built (the entries are made as they are written: timed below)
        return arrays

    arrays = cached_arrays(
        "ndsia-triangles",
        key,
        build,
        version=FORMAT_VERSION,
        validate=lambda a: _validate_arrays(a, len(catalog)),
        use_cache=use_cache,
        what=f"the NDSIA triangle database of {len(catalog):,} stars, field {np.degrees(fov_rad):.3g}°",
    )
    if "seconds" in built:
        built["seconds"] = time.perf_counter() - t0
    ndkv = _ndkv_of(arrays)
    return TriangleDatabase(
        catalog=catalog,
        fov_rad=fov_rad,
        min_separation_rad=min_separation_rad,
        excluded=np.asarray(arrays["excluded"], np.int64),
        angles_rad=ndkv.data,
        stars=np.ascontiguousarray(arrays["stars"], dtype=star_index_dtype(len(catalog))),
        ndkv=ndkv,
        build_seconds=built.get("seconds", 0.0),
        from_cache="seconds" not in built,
    )


def estimate_triangles(catalog, fov_rad: float) -> float:
    """Approximate number of star triangles with all sides <= ``fov_rad`` (for memory planning).

    Each star with ``d`` neighbours closer than the FOV starts ``d(d-1)/2`` pairs of sides,
    of which about 59 % close into a triangle within the FOV (two random points of a disk
    are within its radius of each other with that probability); each triangle is counted
    at its three vertices.
    """
    if len(catalog) < 3:
        return 0.0
    chord = 2 * np.sin(fov_rad / 2)
    deg = catalog.tree.query_ball_point(catalog.vectors_icrs, chord, return_length=True) - 1
    return float(0.59 * np.sum(deg * (deg - 1) / 2.0) / 3.0)


__all__ = [
    "estimate_triangles",
    "TriangleDatabase",
    "build_triangle_database",
    "neighbour_pairs",
    "triangles_from_pairs",
    "close_pair_stars",
    "DEFAULT_MIN_SEPARATION_RAD",
    "FORMAT_VERSION",
    "SUPERSET_RATIO",
]
