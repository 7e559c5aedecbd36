"""Identification databases built once and shared by every :class:`~startrack.app.solver.Solver` given one store.

A :class:`DatabaseStore` keys each database by what it is built from (the
catalogue's contents and the angular range), so solvers of the same catalogue
and field of view, e.g. one per algorithm in ``startrack evaluate``, share one
copy in memory. Databases are built on first use: a Pyramid-only run never
pays for the triangle database.
"""
from __future__ import annotations

import sys
from typing import Callable

from startrack.catalog import Catalog, catalog_key, load_catalog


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

    def pyramid(self, catalog: Catalog, max_angle_deg: float):
        """The Pyramid pair database of ``catalog`` up to ``max_angle_deg`` (disk-cached)."""
        from startrack.identify.pairs import load_or_build_pyramid_database
        key = ("pyramid", catalog_key(catalog), round(float(max_angle_deg), 9))
        return self.get(key, lambda: load_or_build_pyramid_database(catalog, max_angle_deg))

    def triangles(self, catalog: Catalog, fov_rad: float, mag_limit: float, max_triangles: float):
        """(database, magnitude limit used): the triangle database of the stars of ``catalog`` with
        Hp <= ``mag_limit``, the limit lowered in 0.25 mag steps (with a message) until the estimated
        number of triangles is at most ``max_triangles``."""
        key = ("triangles", catalog_key(catalog), round(float(fov_rad), 12), round(float(mag_limit), 6),
               float(max_triangles))
        return self.get(key, lambda: _build_triangles(catalog, fov_rad, mag_limit, max_triangles))


def _build_triangles(catalog: Catalog, fov_rad: float, mag_limit: float, max_triangles: float):
    from startrack.identify.triangles import build_triangle_database, estimate_triangles
    limit = mag_limit
    while True:
        cat = catalog.subset(catalog.mag <= limit)
        est = estimate_triangles(cat, fov_rad)
        if est <= max_triangles or limit <= 3.0:
            break
        limit = round(limit - 0.25, 2)
    if limit != mag_limit:
        first = estimate_triangles(catalog.subset(catalog.mag <= mag_limit), fov_rad)
        print(f"startrack: the triangle database at Hp <= {mag_limit:g} would hold ~{first:.3g} triangles "
              f"(limit {max_triangles:.3g}); using Hp <= {limit:g}", file=sys.stderr)
    return build_triangle_database(cat, fov_rad), float(limit)


__all__ = ["DatabaseStore"]
