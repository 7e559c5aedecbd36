"""The ahead-of-time build of the compiled kernels: ``python -m startrack.app.kernels`` (issue 13).

See :mod:`startrack.compiled`. The build runs :func:`workload` to learn the argument types the
kernels meet, compiles them into one extension module under ``<cache folder>/kernels`` and from
then on no process imports numba unless it meets a type the build lacks (it is then recorded, and
the next build holds it). Takes about a minute; run it again after changing a kernel (a stale
build is ignored, never used); ``--if-stale`` builds only when no current build exists (set-up runs that).
"""

from __future__ import annotations

import sys
from contextlib import contextmanager


def workload() -> None:
    """Two frames each of the paper's camera nominal (Test 1) and drifted (Test 7), identified as the
    CLI reads them (float32), also by the paper's NDSIA (``startrack evaluate``'s ``ndsia``), and
    centroided as 8- and 16-bit arrays given to the API (and a 200² corner of each, float32 too, without
    the box filter and with a 5-px one: those kernels' types and a small frame's; float64 too, and tiny
    frames, and the background map alone), and as the 12-bit frame
    ``evaluate`` renders with its brightest stars saturated (the saturated stars' kernels); the same frames
    identified from the files a user has (:func:`_file_frames`); what the sky grid leaves to the scans
    (:func:`_grid_fallbacks`); a small triangle database built; and frames on databases of int32 catalogue
    rows (:func:`_wide_star_indices`)."""
    import numpy as np

    from startrack.centroid import estimate_background, extract_centroids

    for name in ("paper/test1", "paper/test7"):
        renderer, solver, paper = _paper_solvers(name, 2)
        for i in range(2):
            image = renderer.render_index(i).image
            result = solver.identify_image(image.astype("float32"))  # what read_image gives
            paper.identify_image(image.astype("float32"))
            for top, dtype in ((255, "uint8"), (65535, "uint16")):
                extract_centroids(image.clip(0, top).astype(dtype))
            corners = (
                image.astype("float32"),
                image.clip(0, 65535).astype("uint16"),
                image.clip(0, 255).astype("uint8"),
            )
            for frame in corners:
                for filter_px in (1, 5):  # no box filter, a wider one; a small frame's background cells
                    extract_centroids(frame[:200, :200], filter_px=filter_px)
            extract_centroids(image.astype(np.float64))  # a float64 array given to the API
            estimate_background(image.astype(np.float64), cell_px=50)  # the background map on its own
            for shape in ((1, 1), (3, 3), (7, 400), (400, 7)):  # frames too small for background cells
                extract_centroids(np.ascontiguousarray(image[: shape[0], : shape[1]], dtype=np.float64))
            bright = np.minimum(image.astype(np.float64) * 16, 4095)  # the brightest stars saturate
            extract_centroids(bright.astype(np.uint16))
            _file_frames(solver, bright)
        _grid_fallbacks(solver)
        _one_by_one_calls(solver, result)
    _database_build()
    _wide_star_indices()


@contextmanager
def int32_star_indices():
    """Within it, databases hold their catalogue rows as int32, as those of a catalogue of more than
    65,536 stars do (:mod:`startrack.identify.star_index`): their kernels' types on the paper camera's."""
    from startrack.identify import star_index

    old = star_index.MAX_UINT16_STARS
    star_index.MAX_UINT16_STARS = -1
    try:
        yield
    finally:
        star_index.MAX_UINT16_STARS = old


def _paper_solvers(name: str, frames: int):
    """``(renderer, solver, paper)`` of the paper scene ``name`` (stars to Hp 6, ``frames`` frames, seed 1):
    the default solver and the paper's NDSIA (``startrack evaluate``'s ``ndsia``) sharing its databases."""
    from startrack.app.solver import Solver, SolverConfig
    from startrack.render import Renderer
    from startrack.scene import load_scene

    scene = load_scene(name).with_section("catalog", render_mag_limit=6.0).with_frames(count=frames, seed=1)
    renderer = Renderer(scene)
    solver = Solver(renderer.nominal)
    paper = Solver(renderer.nominal, SolverConfig(method="ndsia", improved=False), databases=solver.databases)
    return renderer, solver, paper


def _small_triangle_databases():
    """A small triangle database built uncached and one cut out of it (the build and cut kernels' types; a
    cached database skips them); returns the wider one."""
    import numpy as np

    from startrack.catalog import load_catalog
    from startrack.identify.triangles import build_triangle_database

    catalog = load_catalog(3.5, 2000.0)
    wide = build_triangle_database(catalog, np.radians(20.0), use_cache=False)
    build_triangle_database(catalog, np.radians(19.8), use_cache=False, superset=wide)
    return wide


def _wide_star_indices() -> None:
    """A nominal and a drifted frame identified (also by the paper's NDSIA) on databases of int32 catalogue
    rows (:func:`int32_star_indices`: a narrow field's deep catalogue), and a triangle database cut out
    of a wider one, built in a cache folder of their own (its files would hold int32 rows under the keys
    of uint16 ones: a later process would rebuild them)."""
    import tempfile

    from startrack.io_util import updated_environ

    with tempfile.TemporaryDirectory(prefix="startrack_workload_") as tmp, int32_star_indices():
        with updated_environ({"STARTRACK_CACHE_DIR": tmp}):
            for name in ("paper/test1", "paper/test7"):
                renderer, solver, paper = _paper_solvers(name, 1)
                image = renderer.render_index(0).image.astype("float32")
                solver.identify_image(image)
                paper.identify_image(image)
            _small_triangle_databases()


def _grid_fallbacks(solver) -> None:
    """What the frames' sky-grid look-ups leave to others: the audit's cone scan of the deep catalogue (a
    direction the grid's cells do not answer) and the pair search of a catalogue big enough for the grid's
    (the real sets' cameras; the paper camera's pairs are few enough for the sweep)."""
    from startrack.catalog import load_catalog
    from startrack.identify.audit import nearest_stars
    from startrack.identify.chord_pairs import chord_pairs

    deep = solver.deep_catalog.vectors_icrs
    nearest_stars(deep[:40] * 1.0, deep, k=3)
    chord_pairs(load_catalog(6.0).vectors_icrs, 0.2)


def _one_by_one_calls(solver, result) -> None:
    """The kernels the compiled passes of a pinhole camera's frame call inside them, called as the other
    paths do: the audit's one by one (a camera of another lens model: the grid's nearest stars, the
    competitors, the blend test's leave-one-out residual, here of centroids spread off their predictions),
    the false-match test on its own (vector-level solves, the tracker) and the field's stars in view."""
    import copy

    import numpy as np

    from startrack.camera import Camera
    from startrack.identify.acceptance import false_match_test
    from startrack.identify.audit import audit_identifications, blend_outliers
    from startrack.identify.field import field_catalog, stars_in_view_field

    ident = copy.deepcopy(result.identification)
    cam = solver.camera
    if ident.R_cam_icrs is not None:
        other = Camera("LENSMODEL_OPENCV4", np.r_[cam.intrinsics[:4], np.zeros(4)], cam.width_px, cam.height_px)
        args = (result.x_px, result.y_px, ident, other, solver.deep_catalog, solver.match_catalog)
        audit_identifications(*args, flux=result.flux, deep_grid=solver.deep_grid)
        field = field_catalog(solver.match_catalog, ident.R_cam_icrs, cam)
        stars_in_view_field(field, ident.R_cam_icrs, cam)
    q = np.column_stack([np.arange(10.0) * 50, np.arange(10.0) * 30])
    blend_outliers(q, q + np.arange(20.0).reshape(10, 2) % 3)
    counts = dict(n_observed=40, n_catalog_in_field=30, field_area_px2=1e6, n_free=3, n_trials=9)
    false_match_test(np.arange(10.0) * 0.1, **counts)


def _file_frames(solver, image) -> None:
    """``image`` (12-bit ADU, saturated stars) identified from a 16-bit PNG, an 8-bit PNG, a colour PNG whose
    channels differ (its grey is not integer-valued) and a colour JPEG: the reader's float32 frames with
    the saturation level the file's type gives (their own kernel types)."""
    import tempfile
    from pathlib import Path

    import cv2
    import numpy as np

    eight = np.minimum(image / 16, 255).astype(np.uint8)
    with tempfile.TemporaryDirectory(prefix="startrack_workload_") as tmp:
        files = {
            "f16.png": image.astype(np.uint16),
            "f8.png": eight,
            "rgb.png": np.dstack([eight, eight // 2, eight]),
            "rgb.jpg": np.dstack([eight] * 3),
        }
        for name, pixels in files.items():
            path = Path(tmp) / name
            if not cv2.imwrite(str(path), pixels):
                raise OSError(f"could not write the workload frame {path}")
            solver.identify_image(path)


def _database_build() -> None:
    """A small triangle database built uncached, and one cut out of it, and a small Pyramid database built
    uncached: the build kernels' types (a cached database skips them); its triangles looked up alone (the
    memoised unique-triangle test outside a frame's search, and the public searches); the triangles sorted
    whole; the 1-D k-vector's; the builds' stable sort on a contiguous array (a build gives it columns); the
    catalogue file parsed."""
    import numpy as np

    from startrack.identify.kvector import build_kvector
    from startrack.identify.ndsia import _FrameTriangles, match_triangle, match_triangles, unique_triangle_stars
    from startrack.identify.pairs import build_pyramid_database
    from startrack.identify.stable_sort import sorted_with_order
    from startrack.identify.triangles import neighbour_pairs, sorted_triangles, triangles_from_pairs

    wide = _small_triangle_databases()
    catalog = wide.catalog
    build_pyramid_database(catalog, 20.0)
    pairs = neighbour_pairs(catalog.vectors_icrs, np.radians(20.0))
    triangles_from_pairs(pairs, len(catalog))
    sorted_triangles(pairs, catalog.vectors_icrs)  # the whole arrays at once (a build makes them in pieces)
    vectors, eps = catalog.vectors_icrs[wide.stars[0]], np.radians(0.01)  # its searches, on their own
    _FrameTriangles(wide, vectors, eps, 1e-6).lookup(np.array([[0, 1, 2]]))
    match_triangle(wide, wide.angles_rad[0], eps)
    match_triangles(wide, wide.angles_rad[:2], eps, max_keep=2)
    unique_triangle_stars(wide, vectors[None], eps)
    wide.ndkv.query_many_values(wide.angles_rad[:2] - eps, wide.angles_rad[:2] + eps)
    wide.ndkv.window_sizes(wide.angles_rad[:2] - eps, wide.angles_rad[:2] + eps)
    kv = build_kvector(np.linspace(0.0, 1.0, 50))  # the 1-D k-vector's public API, on its own
    kv.query(0.2, 0.4)
    kv.bounds_many(np.array([0.1, 0.5]), np.array([0.2, 0.7]))
    sorted_with_order(np.array([0.3, 0.1, 0.2, 0.1]))
    _catalog_parse()


def _catalog_parse() -> None:
    """The catalogue file parsed (a cold set-up's first step; the build's own cache holds it parsed)."""
    from startrack.catalog import HIP2_COLUMNS, catalog_source_path
    from startrack.catalog_parse import read_columns

    read_columns(catalog_source_path(), HIP2_COLUMNS)


def main(argv=None) -> int:
    """Build the kernels; ``--if-stale``: only when no current build exists (what set-up runs)."""
    from startrack.compiled import build_is_current
    from startrack.compiled_build import build

    argv = list(sys.argv[1:] if argv is None else argv)
    unknown = [a for a in argv if a != "--if-stale"]
    if unknown:
        print(f"usage: python -m startrack.app.kernels [--if-stale] (unknown: {' '.join(unknown)})", file=sys.stderr)
        return 2
    if "--if-stale" in argv and build_is_current():
        print("startrack: the ahead-of-time kernel build is current")
        return 0
    try:
        build(workload=workload)
    except Exception as exc:  # noqa: BLE001 - no compiler, no numba...: the kernels stay compiled on first use
        print(f"startrack: ahead-of-time kernel build failed ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
