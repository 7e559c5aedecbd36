"""Catalogue-row indices of the star databases: uint16 up to 65,536 stars, int32 beyond (issue 13, memory).

The narrow type loses nothing (the same rows, bit for bit, as an int32 build; the same answers), a
catalogue over the limit gets int32 and the kernels of either type are in the ahead-of-time build.
"""

import numpy as np
import pytest

from startrack import compiled
from startrack.app.kernels import int32_star_indices
from startrack.app.solver import Solver
from startrack.identify import pairs as pairs_mod
from startrack.identify import triangles as tri_mod
from startrack.identify.cache import materialize
from startrack.identify.kvector import build_kvector
from startrack.identify.star_index import MAX_UINT16_STARS, star_index_dtype
from startrack.render import Renderer


def _sphere(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_dtype_by_catalogue_size():
    assert MAX_UINT16_STARS == 65536
    for n in (0, 3, 65535, 65536):
        assert star_index_dtype(n) == np.uint16
    for n in (65537, 10**6):
        assert star_index_dtype(n) == np.int32
    with pytest.raises(ValueError, match="n_stars"):
        star_index_dtype(-1)
    with int32_star_indices():
        assert star_index_dtype(3) == np.int32
    assert star_index_dtype(3) == np.uint16


def test_narrow_rows_are_the_int32_rows():
    """65,536 stars, the last one beside the first so that row 65,535 is in a pair and a triangle: the uint16
    builds of both databases hold the int32 builds' values, and the int32 build's validation refuses them."""
    v = _sphere(MAX_UINT16_STARS, seed=5)
    v[-1] = v[0] + np.array([0.0, 1e-3, 0.0])
    v[-2] = v[0] + np.array([1e-3, 0.0, 0.0])
    v[-3:] /= np.linalg.norm(v[-3:], axis=1, keepdims=True)
    fov_deg = 0.6
    fov = float(np.radians(fov_deg))  # Python floats, as build_triangle_database passes them
    narrow_tri = materialize(tri_mod._build_arrays(v, fov, 0.0))
    narrow_pairs = pairs_mod._build_arrays(v, fov_deg)
    with int32_star_indices():
        wide_tri = materialize(tri_mod._build_arrays(v, fov, 0.0))
        wide_pairs = pairs_mod._build_arrays(v, fov_deg)
        assert not tri_mod._validate_arrays(narrow_tri, v.shape[0])
    assert narrow_tri["stars"].dtype == np.uint16 and wide_tri["stars"].dtype == np.int32
    assert narrow_pairs["pair_rows"].dtype == np.uint16 and wide_pairs["pair_rows"].dtype == np.int32
    assert int(narrow_tri["stars"].max()) == MAX_UINT16_STARS - 1
    assert int(narrow_pairs["pair_rows"].max()) == MAX_UINT16_STARS - 1
    np.testing.assert_array_equal(narrow_tri["stars"], wide_tri["stars"])
    np.testing.assert_array_equal(narrow_pairs["pair_rows"], wide_pairs["pair_rows"])
    for name in ("angles_rad", "ndkv_entries", "ndkv_kvs", "ndkv_fence"):
        assert narrow_tri[name].tobytes() == wide_tri[name].tobytes(), name
    assert tri_mod._validate_arrays(narrow_tri, v.shape[0])
    assert not tri_mod._validate_arrays(wide_tri, v.shape[0])


def test_over_the_limit_is_int32():
    """A catalogue of 65,537 stars: int32 rows, valid, every row below the catalogue's size."""
    v = _sphere(MAX_UINT16_STARS + 1, seed=6)
    arrays = materialize(tri_mod._build_arrays(v, float(np.radians(0.8)), 0.0))
    assert arrays["stars"].dtype == np.int32 and arrays["stars"].shape[0] > 100
    assert tri_mod._validate_arrays(arrays, v.shape[0])
    rows = pairs_mod._build_arrays(v, 0.8)["pair_rows"]
    assert rows.dtype == np.int32 and rows.shape[0] > 100 and int(rows.max()) < v.shape[0]


def test_kvector_counts_are_int32_and_bounded(monkeypatch):
    kv = build_kvector(np.random.default_rng(1).random(500))
    assert kv.K.dtype == np.int32
    monkeypatch.setattr("startrack.identify.kvector.MAX_VALUES", 10)
    with pytest.raises(ValueError, match="fewer than 2"):
        build_kvector(np.arange(10.0))


@pytest.mark.parametrize("test", [1, 7])
def test_int32_databases_identify_as_the_uint16_ones(paper_scene, tmp_path, monkeypatch, test):
    """A nominal (Pyramid) and a drifted (robust NDSIA) paper frame: databases of int32 rows, built in a
    cache folder of their own, give the same stars and attitude as the uint16 ones (and the process stays
    on the kernel build: the int32 kernels are in it)."""
    scene = paper_scene(test).with_section("catalog", render_mag_limit=6.0).with_frames(count=1, seed=4)
    renderer = Renderer(scene)
    image = renderer.render_index(0).image.astype(np.float32)
    narrow = Solver(renderer.nominal).identify_image(image).identification
    on_build = compiled.build_is_current() and not compiled._JIT_ON
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    with int32_star_indices():
        solver = Solver(renderer.nominal)
        wide = solver.identify_image(image).identification
        assert solver.pyramid_db.pair_rows.dtype == np.int32
        assert test == 1 or solver.nd_db.stars.dtype == np.int32
    assert narrow.status == wide.status == "identified"
    assert narrow.method == wide.method
    np.testing.assert_array_equal(narrow.hip, wide.hip)
    np.testing.assert_array_equal(narrow.R_cam_icrs, wide.R_cam_icrs)
    if on_build:  # the build holds the int32 kernels (startrack.app.kernels.workload): no compilation here
        assert not compiled._JIT_ON
