"""The Pyramid database: catalogue star pairs sorted by interstellar angle, with a k-vector.

Every pair of catalogue stars whose angular separation is at most the camera's
largest possible interstellar angle (its *diagonal* field of view, docs/architecture.md)
is stored once, ``(row_a, row_b)`` with ``row_a < row_b``, sorted by the angle
in radians, together with the 1-D k-vector of those angles. Pairs are found
by their chord on the unit vectors (a separation θ is a chord 2 sin(θ/2):
:func:`~startrack.identify.chord_pairs.chord_pairs`),
and angles are computed as ``atan2(|a × b|, a · b)`` (accurate at small angles).

With Hipparcos-2 at epoch J2000, Hp <= 5.0 (1,471 stars) gives 75,980 pairs at
29.0° and 40,603 at 20.7°; the paper's camera (50.47 mm, 18 µm, 1024²) has a
diagonal of 28.96°, which gives 75,800.

The database is cached on disk by :func:`startrack.identify.cache.cached_arrays`
under a key of the catalogue's content and the angle.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np

from startrack.ahead import even_cuts, in_parallel
from startrack.camera import Camera
from startrack.catalog import Catalog, catalog_key
from startrack.geometry import angle_between_rad
from startrack.identify.cache import cached_arrays
from startrack.identify.chord_pairs import chord_pairs, pair_angle_terms
from startrack.identify.kvector import KVector, kvector_of_sorted
from startrack.identify.stable_sort import sorted_rows
from startrack.identify.star_index import star_index_dtype

FORMAT_VERSION = 4  # 3: the k-vector's sorted values (the pair angles) and order (the identity) not stored twice;
# 4: the rows uint16 for catalogues of up to 65,536 stars (startrack.identify.star_index), the k-vector's K int32


@dataclass(frozen=True)
class PyramidDatabase:
    """Catalogue star pairs for Pyramid.

    Attributes
    ----------
    max_angle_deg : float
        Largest interstellar angle stored (inclusive), degrees.
    catalog_hip : (N,) int64
        HIP numbers of the catalogue rows.
    catalog_vectors_icrs : (N, 3) float64
        ICRS unit vectors of the catalogue rows.
    catalog_mag : (N,) float64
        Magnitudes of the catalogue rows.
    pair_rows : (P, 2) uint16 or int32
        Catalogue rows of each pair (first < second), in ascending angle order; the dtype is
        :func:`~startrack.identify.star_index.star_index_dtype` of the catalogue's size.
    pair_angle_rad : (P,) float64
        Interstellar angle of each pair, ascending.
    kvector : KVector
        k-vector over ``pair_angle_rad`` (its ``sorted_values`` are that array; its ``order`` is the
        identity, ``None``).
    catalog_digest : str
        :func:`startrack.catalog.catalog_key` of the catalogue it was built from.
    """

    max_angle_deg: float
    catalog_hip: np.ndarray
    catalog_vectors_icrs: np.ndarray
    catalog_mag: np.ndarray
    pair_rows: np.ndarray
    pair_angle_rad: np.ndarray
    kvector: KVector
    catalog_digest: str

    @property
    def n_pairs(self) -> int:
        return int(self.pair_angle_rad.size)

    @property
    def n_stars(self) -> int:
        return int(self.catalog_hip.size)

    def pairs_in_range(self, lo_rad: float, hi_rad: float) -> np.ndarray:
        """Catalogue-row pairs (M, 2) whose angle lies in ``[lo_rad, hi_rad]``."""
        a, b = self.kvector.bounds(lo_rad, hi_rad)
        return self.pair_rows[a:b]


def max_pair_angle_deg(camera: Camera) -> float:
    """The largest interstellar angle a camera can see: its diagonal field of view, degrees."""
    return float(camera.fov_deg()["diagonal"])


# the angle between catalogue directions (a, b) (..., 3) in rad: startrack.geometry's, under its Pyramid name
interstellar_angles_rad = angle_between_rad


def _check_angle(max_angle_deg) -> float:
    ang = float(max_angle_deg)
    if not (0.0 < ang < 180.0):
        raise ValueError(f"max_angle_deg must be in (0, 180) degrees, got {max_angle_deg!r}")
    return ang


def _angles_blocked(v, rows) -> np.ndarray:
    """:func:`interstellar_angles_rad` of the pairs ``rows`` (P, 2): its arguments compiled
    (:func:`~startrack.identify.chord_pairs.pair_angle_terms`), numpy's ``arctan2`` on them in place (the
    same values, bit for bit, element by element), in parts shared by the threads of a build
    (:func:`startrack.ahead.even_cuts`); fresh memory, not arithmetic, is what millions cost."""
    n = rows.shape[0]
    num, den = np.empty(n), np.empty(n)
    v, rows = np.ascontiguousarray(v, np.float64), np.ascontiguousarray(rows, np.int32)

    def part(a: int, b: int) -> None:  # the kernel and numpy's arctan2 release the GIL: parts in threads
        pair_angle_terms(v, rows[a:b], num[a:b], den[a:b])
        np.arctan2(num[a:b], den[a:b], out=num[a:b])

    cuts = even_cuts(n, 1 << 17)  # parts of at least 131,072 pairs (~3 ms)
    in_parallel([partial(part, a, b) for a, b in zip(cuts[:-1], cuts[1:])])
    return num


def _sorted_by_angle(rows, ang, n_stars: int) -> tuple[np.ndarray, np.ndarray]:
    """``(rows[o], ang[o])`` for ``o = np.lexsort((rows[:, 1], rows[:, 0], ang))``: by angle, equal angles by
    rows (``rows`` (P, 2) of stars below ``n_stars``). One stable sort of the angles that carries the rows
    along (:func:`~startrack.identify.stable_sort.sorted_rows`: the pairs come out in sequence, where a
    gather of millions of them in a random order costs 0.3-0.5 s on this project's machine), the two rows
    as one float64 key ``a·n + b`` (exact below 2⁵³: two columns to move, not three), then the runs
    of equal angles, rare, put in order of their rows."""
    n = float(max(int(n_stars), 1))
    table = np.empty((ang.size, 2))
    table[:, 0] = ang
    np.multiply(rows[:, 0], n, out=table[:, 1])  # int32 · float: float64 products, exact
    table[:, 1] += rows[:, 1]
    order, table = sorted_rows(table, 0)
    sa = np.ascontiguousarray(table[:, 0])
    key = table[:, 1].astype(np.int64)
    del table
    sr = np.empty(rows.shape, rows.dtype)
    np.floor_divide(key, np.int64(n), out=sr[:, 0], casting="unsafe")
    sr[:, 1] = key - sr[:, 0].astype(np.int64) * np.int64(n)
    del key
    tie = np.flatnonzero(sa[1:] == sa[:-1])
    if tie.size:
        in_run = np.zeros(ang.size, bool)
        in_run[tie] = in_run[tie + 1] = True
        idx = np.flatnonzero(in_run)
        group = np.cumsum(np.concatenate([[True], sa[idx[1:]] != sa[idx[:-1]]]))
        sub = sr[idx]
        sr[idx] = sub[np.lexsort((order[idx], sub[:, 1], sub[:, 0], group))]  # last: lexsort is stable
    return sr, sa


def _build_arrays(vectors_icrs: np.ndarray, max_angle_deg: float) -> dict[str, np.ndarray]:
    v = np.ascontiguousarray(vectors_icrs, dtype=np.float64)
    max_rad = np.radians(max_angle_deg)
    if v.shape[0] < 2:
        rows = np.zeros((0, 2), np.int32)
    else:
        chord = 2.0 * np.sin(max_rad / 2.0) * (1.0 + 1e-9)  # a hair wide; trimmed exactly by angle below
        rows = chord_pairs(v, chord).astype(np.int32)
    ang = _angles_blocked(v, rows)
    keep = ang <= max_rad
    if not keep.all():  # (the chord is a hair wide: most often every pair is kept, and two copies spared)
        rows, ang = rows[keep], ang[keep]
    if not bool(np.all(rows[:, 0] <= rows[:, 1])):  # chord_pairs gives (i, j), i < j: no sort of 3 million rows
        rows = np.sort(rows, axis=1)
    rows, ang = _sorted_by_angle(rows, ang, v.shape[0])  # by angle, ties by rows: deterministic
    kv = kvector_of_sorted(ang)  # its values are the angles, its order the identity: neither stored again
    rows = rows.astype(star_index_dtype(v.shape[0]), copy=False)
    return {"pair_rows": rows, "pair_angle_rad": ang, **kv.to_arrays(with_values=False)}


def build_pyramid_database(catalog: Catalog, max_angle_deg: float, use_cache: bool = False) -> PyramidDatabase:
    """Build the Pyramid pair database of ``catalog`` up to ``max_angle_deg`` (see the module docstring).

    Parameters
    ----------
    catalog : Catalog
        The stars the tracker can see (magnitude limit applied).
    max_angle_deg : float
        Largest pair separation kept, degrees; use :func:`max_pair_angle_deg` of the nominal camera.
    use_cache : bool
        Read/write the on-disk cache (:func:`load_or_build_pyramid_database` sets it).
    """
    ang = _check_angle(max_angle_deg)
    n = len(catalog)
    key = {
        "catalog": catalog_key(catalog),
        "n_stars": n,
        "mag_limit": float(catalog.mag_limit),
        "epoch_jyear": float(catalog.epoch_jyear),
        "max_angle_deg": ang,
    }

    def validate(arr):
        # shapes and ends only: a scan of the mapped arrays would read (and hold) every page of them
        rows, a = arr["pair_rows"], arr["pair_angle_rad"]
        KVector.from_arrays(arr, scan=False, sorted_values=a)  # raises if inconsistent
        ends = rows[[0, -1]] if rows.size else np.zeros((0, 2), np.int64)
        return (
            rows.ndim == 2
            and rows.shape == (a.size, 2)
            and rows.dtype == star_index_dtype(n)
            and arr["kv_K"].dtype == np.int32
            and "kv_order" not in arr
            and (rows.size == 0 or (int(ends.min()) >= 0 and int(ends.max()) < n))
        )

    arrays = cached_arrays(
        "pyramid-pairs",
        key,
        lambda: _build_arrays(catalog.vectors_icrs, ang),
        version=FORMAT_VERSION,
        validate=validate,
        use_cache=use_cache,
        what=f"the Pyramid pair database of {len(catalog):,} stars, pairs up to {ang:.3g}°",
    )
    kv = KVector.from_arrays(arrays, scan=False, sorted_values=arrays["pair_angle_rad"])  # built or validated
    return PyramidDatabase(
        max_angle_deg=ang,
        catalog_hip=np.asarray(catalog.hip, np.int64),
        catalog_vectors_icrs=np.ascontiguousarray(catalog.vectors_icrs, np.float64),
        catalog_mag=np.asarray(catalog.mag, np.float64),
        pair_rows=np.ascontiguousarray(arrays["pair_rows"], star_index_dtype(n)),
        pair_angle_rad=np.ascontiguousarray(arrays["pair_angle_rad"], np.float64),
        kvector=kv,
        catalog_digest=key["catalog"],
    )


def load_or_build_pyramid_database(catalog: Catalog, max_angle_deg: float) -> PyramidDatabase:
    """The Pyramid database of ``catalog`` up to ``max_angle_deg``, from the on-disk cache when valid.

    A missing, stale (different catalogue, angle or format version) or corrupt
    cache file is rebuilt and rewritten atomically.
    """
    return build_pyramid_database(catalog, max_angle_deg, use_cache=True)


__all__ = [
    "PyramidDatabase",
    "build_pyramid_database",
    "load_or_build_pyramid_database",
    "max_pair_angle_deg",
    "interstellar_angles_rad",
    "FORMAT_VERSION",
]
