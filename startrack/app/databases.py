"""Identification databases built once and shared by every :class:`~startrack.app.solver.Solver` given one store.

A :class:`DatabaseStore` keys each database by what it is built from (the
catalogue's contents and the angular range), so solvers of the same catalogue
and field of view, e.g. one per algorithm in ``startrack evaluate``, share one
copy in memory. Databases are built on first use: a Pyramid-only run never
pays for the triangle database.

Every database is sized before it is built (:mod:`startrack.identify.sizing`)
and planned against the memory budget of :mod:`startrack.limits` (default
2 GB, ``STARTRACK_MEMORY_BUDGET_MB``): :data:`RESERVE_BYTES` are kept for the
interpreter, libraries, catalogues and one frame; of the rest, the Pyramid
database may take :data:`PYRAMID_SHARE` while it is built (it then holds ~1/5 of
that) and the triangle database :data:`TRIANGLE_SHARE` while it is built, so
that both fit, built in either order. A database over its share is built from a
brighter catalogue: the magnitude limit is lowered in 0.25 mag steps, with a
message on stderr.

A triangle database for a field of view this store already holds one slightly wider
for (up to :data:`startrack.identify.triangles.SUPERSET_RATIO`, the same stars), e.g. a calibrated camera whose focal
length came out a little longer than the nominal one's, is cut out of the wider one
(:func:`startrack.identify.triangles.build_triangle_database`'s ``superset``): the same
arrays as a build, in linear passes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from startrack.catalog import Catalog, catalog_key, load_catalog
from startrack.io_util import atomic_write_text, cache_dir
from startrack.limits import budget_bytes, budget_text, format_bytes

RESERVE_BYTES = 256 * 2**20
"""Bytes of the budget kept for the interpreter, libraries, catalogues and one frame."""
PYRAMID_SHARE = 0.5
"""Fraction of the budget (after :data:`RESERVE_BYTES`) the Pyramid database may use while it is built."""
TRIANGLE_SHARE = 0.9
"""Fraction of the budget (after :data:`RESERVE_BYTES`) the triangle database may use while it is built."""
LIMIT_STEP_MAG = 0.25
"""Magnitude step by which a limit is lowered."""
LOWEST_MAG_LIMIT = 3.0
"""The magnitude limit is never lowered below this."""


def database_bytes(share: float, budget_mb: float | None = None) -> int:
    """Bytes a database may use while it is built: ``share`` of the budget after :data:`RESERVE_BYTES`."""
    total = budget_bytes(budget_mb)
    return int(share * max(total - RESERVE_BYTES, total / 4))


def plan_mag_limit(
    catalog: Catalog, mag_limit: float, estimate: Callable[[Catalog], float], max_count: float, power: float
) -> tuple[float, float, float]:
    """(limit, estimate at limit, estimate at ``mag_limit``): the faintest limit on the 0.25 mag grid
    below ``mag_limit`` (down to :data:`LOWEST_MAG_LIMIT`) whose estimated count is <= ``max_count``.

    ``estimate(catalog)`` counts the items of the database of a catalogue; counts grow
    about as (stars)^``power``, which lets the search skip limits far over ``max_count``.
    """
    mags = np.sort(np.asarray(catalog.mag, float))
    limit = float(mag_limit)
    first = None
    while True:
        est = float(estimate(catalog.subset(catalog.mag <= limit)))
        first = est if first is None else first
        if est <= max_count or limit <= LOWEST_MAG_LIMIT:
            return limit, est, first
        n_now = np.searchsorted(mags, limit, side="right")
        n_fit = 1.1 * n_now * (max_count / est) ** (1.0 / power)  # a 10 % margin: never skip a limit that fits
        nxt = round(limit - LIMIT_STEP_MAG, 2)
        while nxt - LIMIT_STEP_MAG >= LOWEST_MAG_LIMIT and np.searchsorted(mags, nxt, side="right") > n_fit:
            nxt = round(nxt - LIMIT_STEP_MAG, 2)
        limit = max(nxt, LOWEST_MAG_LIMIT)


ESTIMATES_FILE = "size-estimates.json"
"""The cache folder's file of size estimates already made (see :func:`remembered_estimate`)."""
MAX_REMEMBERED = 2000
"""Estimates the file keeps (the most recent ones)."""
_ESTIMATES: dict[str, dict] = {}
"""The estimates file's contents, per cache folder, read once a process."""


def remembered_estimate(
    kind: str, angle_rad: float, estimate: Callable[[Catalog], float]
) -> Callable[[Catalog], float]:
    """``estimate`` (a database's size estimate of a catalogue, up to ``angle_rad``), remembered in the cache folder.

    An estimate is a fixed function of the catalogue's stars, the angle and the sizing code
    (:mod:`startrack.identify.sizing`, seeded), 20-40 ms each; a process whose databases are cached
    reads the numbers it planned with before (the same plan) instead of counting again. Keyed by
    ``kind``, :func:`startrack.catalog.catalog_key`, the angle and a digest of the sizing module's source.
    """

    def remembered(catalog: Catalog) -> float:
        key = f"{kind} {catalog_key(catalog)} {float(angle_rad)!r} {_sizing_digest()}"
        try:
            path = cache_dir() / ESTIMATES_FILE
        except OSError:
            return float(estimate(catalog))
        memo = _estimates_of(path)
        if key not in memo:
            memo[key] = float(estimate(catalog))
            _save_estimates(path, memo)
        return memo[key]

    return remembered


def _sizing_digest() -> str:
    from startrack.identify import sizing

    return hashlib.sha1(Path(sizing.__file__).read_bytes()).hexdigest()[:12]


def _estimates_of(path: Path) -> dict:
    memo = _ESTIMATES.get(str(path))
    if memo is None:
        try:
            memo = {str(k): float(v) for k, v in json.loads(path.read_text()).items()}
        except (OSError, ValueError, AttributeError, TypeError):
            memo = {}  # absent or unreadable: estimated again, and rewritten
        _ESTIMATES[str(path)] = memo
    return memo


def _save_estimates(path: Path, memo: dict) -> None:
    while len(memo) > MAX_REMEMBERED:
        memo.pop(next(iter(memo)))
    try:
        atomic_write_text(path, json.dumps(memo, indent=0) + "\n")
    except OSError:
        pass  # a read-only cache folder: the next process estimates again


def _brighter(catalog: Catalog, limit: float) -> Catalog:
    return dataclasses.replace(catalog.subset(catalog.mag <= limit), mag_limit=float(limit))


class DatabaseStore:
    """A per-process store of catalogues and identification databases.

    Examples
    --------
    >>> store = DatabaseStore()            # doctest: +SKIP
    >>> a = Solver(camera, cfg_pyramid, databases=store)   # doctest: +SKIP
    >>> b = Solver(camera, cfg_auto, databases=store)      # the same databases  # doctest: +SKIP
    """

    def __init__(self):
        self._items: dict = {}

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: tuple, build: Callable[[], object]):
        """The item stored under ``key``, built by ``build()`` the first time."""
        if key not in self._items:
            self._items[key] = build()
        return self._items[key]

    def catalog(self, mag_limit: float, epoch_jyear: float) -> Catalog:
        """Hipparcos-2 stars with Hp <= ``mag_limit`` at ``epoch_jyear``."""
        key = ("catalog", round(float(mag_limit), 6), float(epoch_jyear))
        return self.get(key, lambda: load_catalog(mag_limit, epoch_jyear))

    def sky_grid(self, mag_limit: float, epoch_jyear: float):
        """The :class:`~startrack.identify.sky_grid.SkyGrid` of :meth:`catalog`'s stars (built once: ~5 ms for
        the audit's 31,000 stars)."""
        from startrack.identify.sky_grid import build_sky_grid

        key = ("sky_grid", round(float(mag_limit), 6), float(epoch_jyear))
        return self.get(key, lambda: build_sky_grid(self.catalog(mag_limit, epoch_jyear).vectors_icrs))

    def pyramid(self, catalog: Catalog, max_angle_deg: float):
        """The Pyramid pair database of ``catalog`` up to ``max_angle_deg`` (disk-cached).

        When the pairs of ``catalog`` would need more than the Pyramid share of the memory
        budget to build, the database holds the brighter stars of ``catalog`` only (a
        message on stderr says which limit): Pyramid identifies against the stars its
        database holds (``db.catalog_hip``), a subset of ``catalog``.
        """
        key = ("pyramid", catalog_key(catalog), round(float(max_angle_deg), 9), budget_bytes())
        return self.get(key, lambda: _build_pyramid(catalog, max_angle_deg))

    def triangles(self, catalog: Catalog, fov_rad: float, mag_limit: float, max_triangles: float):
        """(database, magnitude limit used): the triangle database of the stars of ``catalog`` with
        Hp <= ``mag_limit``, the limit lowered in 0.25 mag steps (with a message) until the estimated
        number of triangles is at most ``max_triangles`` and the build fits the triangle share of
        the memory budget."""
        key = (
            "triangles",
            catalog_key(catalog),
            round(float(fov_rad), 12),
            round(float(mag_limit), 6),
            float(max_triangles),
            budget_bytes(),
        )
        from startrack.identify.triangles import SUPERSET_RATIO

        # a database this store holds for a field up to SUPERSET_RATIO wider qualifies as the
        # superset of this one (a calibrated camera beside its nominal one): taken out of it, not built
        supersets = [
            item[0]
            for k, item in self._items.items()
            if k[0] == "triangles" and k[1] == key[1] and k[3:] == key[3:] and key[2] <= k[2] <= SUPERSET_RATIO * key[2]
        ]
        return self.get(key, lambda: _build_triangles(catalog, fov_rad, mag_limit, max_triangles, supersets))


def _build_pyramid(catalog: Catalog, max_angle_deg: float):
    from startrack.identify.pairs import load_or_build_pyramid_database
    from startrack.identify.sizing import PAIR_BUILD_BYTES, estimate_pairs

    share = database_bytes(PYRAMID_SHARE)
    max_pairs = share / PAIR_BUILD_BYTES
    angle_rad = np.radians(float(max_angle_deg))
    top = float(catalog.mag_limit)
    estimate = remembered_estimate("pairs", angle_rad, lambda c: estimate_pairs(c, angle_rad))
    limit, _, first = plan_mag_limit(catalog, top, estimate, max_pairs, power=2)
    if limit == top:
        return load_or_build_pyramid_database(catalog, max_angle_deg)
    print(
        f"startrack: the Pyramid database at Hp <= {catalog.mag_limit:g} would hold ~{first:.3g} pairs "
        f"(~{format_bytes(first * PAIR_BUILD_BYTES)} to build), over its share ({format_bytes(share)}) of "
        f"{budget_text()}; using Hp <= {limit:g}",
        file=sys.stderr,
    )
    return load_or_build_pyramid_database(_brighter(catalog, limit), max_angle_deg)


def _build_triangles(catalog: Catalog, fov_rad: float, mag_limit: float, max_triangles: float, supersets=()):
    from startrack.identify.sizing import TRIANGLE_BUILD_BYTES, estimate_triangles
    from startrack.identify.triangles import build_triangle_database

    share = database_bytes(TRIANGLE_SHARE)
    cap = min(float(max_triangles), share / TRIANGLE_BUILD_BYTES)
    estimate = remembered_estimate("triangles", fov_rad, lambda c: estimate_triangles(c, fov_rad))
    limit, _, first = plan_mag_limit(catalog, mag_limit, estimate, cap, power=3)
    if limit != mag_limit:
        why = (
            f"limit {max_triangles:.3g}"
            if cap == max_triangles
            else f"~{format_bytes(first * TRIANGLE_BUILD_BYTES)} to build, over its share ({format_bytes(share)}) "
            f"of {budget_text()}"
        )
        print(
            f"startrack: the triangle database at Hp <= {mag_limit:g} would hold ~{first:.3g} triangles "
            f"({why}); using Hp <= {limit:g}",
            file=sys.stderr,
        )
    stars = catalog.subset(catalog.mag <= limit)
    digest = catalog_key(stars)
    # the smallest qualifying superset of the same stars (the magnitude plan may differ with the FOV)
    fits = sorted((db for db in supersets if catalog_key(db.catalog) == digest), key=lambda db: db.fov_rad)
    return build_triangle_database(stars, fov_rad, superset=fits[0] if fits else None), float(limit)


__all__ = ["DatabaseStore", "database_bytes", "plan_mag_limit", "RESERVE_BYTES", "PYRAMID_SHARE", "TRIANGLE_SHARE"]
