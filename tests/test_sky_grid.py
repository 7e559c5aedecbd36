"""identify.sky_grid: the cell look-up of nearest_stars against the cone scan and a brute-force scan of every
star (the same rows, the same distances), at the poles, across RA 0, with ties and in sparse catalogues."""

import numpy as np
import pytest

from startrack.identify.audit import nearest_stars
from startrack.identify.sky_grid import build_sky_grid, default_band_height_rad, nearest_in_grid


def _sphere(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _brute(w, v, k):
    """The k largest dot products (equal ones: the lower row first), then sorted by chord distance (stable)."""
    dots = w @ v.T
    j = np.argsort(-dots, axis=1, kind="stable")[:, :k]
    d = np.linalg.norm(w[:, None, :] - v[j], axis=2)
    order = np.argsort(d, axis=1, kind="stable")
    return np.take_along_axis(d, order, axis=1), np.take_along_axis(j, order, axis=1)


def _directions(rng, cat, n):
    """Random directions, some on top of catalogue stars, the poles, RA 0 from both sides and RA π."""
    w = _sphere(rng, n)
    w[:5] = cat[:5] + 1e-7 * rng.normal(size=(5, 3))
    special = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [1, -1e-12, 0], [1, 1e-12, 0], [-1, 0, 0], [0.05, -1e-12, 0.998]]
    w[5 : 5 + len(special)] = special
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def test_the_grid_holds_every_star_once_in_cell_order():
    rng = np.random.default_rng(0)
    cat = _sphere(rng, 5000)
    g = build_sky_grid(cat)
    assert np.array_equal(np.sort(g.rows), np.arange(5000)) and np.array_equal(g.vectors, cat[g.rows])
    assert g.cell_start[0] == 0 and g.cell_start[-1] == 5000 and np.all(np.diff(g.cell_start) >= 0)
    assert g.band_cells.size * g.band_height_rad == pytest.approx(np.pi)
    assert g.band_cells.sum() + 1 == g.cell_start.size and g.source is cat
    for c in range(g.cell_start.size - 1):  # a cell's stars in ascending row order, inside the cell's box
        rows = g.rows[g.cell_start[c] : g.cell_start[c + 1]]
        assert np.all(np.diff(rows) > 0)
    b = int(np.searchsorted(np.cumsum(g.band_cells), 0, side="right"))  # the band of global cell 0
    dec = np.arcsin(cat[g.rows[: g.cell_start[1]], 2])
    assert np.all(dec <= -np.pi / 2 + (b + 1) * g.band_height_rad + 1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(("n_cat", "k"), [(31000, 3), (5000, 5), (300, 3)])
def test_grid_look_up_equals_the_scan_and_brute_force(seed, n_cat, k):
    rng = np.random.default_rng(seed)
    cat = _sphere(rng, n_cat)
    w = _directions(rng, cat, 400)
    g = build_sky_grid(cat)
    d, j = nearest_stars(w, cat, k=k, grid=g)
    d_scan, j_scan = nearest_stars(w, cat, k=k)
    d_bf, j_bf = _brute(w, cat, k)
    assert np.array_equal(j, j_scan) and np.array_equal(j, j_bf)
    assert np.array_equal(d, d_scan) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)
    _, _, found = nearest_in_grid(g, w, k)
    assert found.mean() > 0.95  # the cells answer almost every direction of an even sky (the rest: the scan)


def test_directions_the_cells_do_not_answer_go_to_the_scan():
    """A sparse catalogue (few stars within a band height) and a tiny radius: found only where the k nearest
    lie inside it; nearest_stars gives the brute-force answer for all."""
    rng = np.random.default_rng(3)
    cat = _sphere(rng, 40)
    w = _directions(rng, cat, 60)
    g = build_sky_grid(cat, band_height_rad=np.radians(2.0))
    d_g, j_g, found = nearest_in_grid(g, w, 1)
    d_bf, j_bf = _brute(w, cat, 1)
    assert 0 < found.sum() < found.size  # some directions only (those on top of a star)
    assert np.array_equal(j_g[found], j_bf[found]) and np.allclose(d_g[found], d_bf[found], rtol=1e-13)
    chord = 2 * np.sin(g.band_height_rad / 2)  # found exactly where the k-th nearest lies within the radius
    assert np.all(d_bf[found, -1] <= chord + 1e-9) and np.all(d_bf[~found, -1] >= chord - 1e-9)
    for k in (1, 3):
        d, j = nearest_stars(w, cat, k=k, grid=g)
        d_bf, j_bf = _brute(w, cat, k)
        assert np.array_equal(j, j_bf) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)


def test_equal_dot_products_rank_the_lower_row_first_in_any_cell():
    """Two stars at the same distance from a direction, in different cells and given in either row order."""
    for cat in (
        np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
        np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    ):
        w = np.array([[1.0, 0.0, 1.0]]) / np.sqrt(2.0)
        g = build_sky_grid(cat, band_height_rad=np.pi)  # one band: every star read
        d, j = nearest_stars(w, cat, k=2, grid=g)
        d_scan, j_scan = nearest_stars(w, cat, k=2)
        assert j.tolist() == [[0, 1]] and np.array_equal(j, j_scan) and np.array_equal(d, d_scan)


def test_duplicate_vectors_keep_the_lower_rows():
    rng = np.random.default_rng(4)
    cat = np.repeat(_sphere(rng, 3000), 2, axis=0)  # every star twice
    w = _directions(rng, cat, 100)
    d, j = nearest_stars(w, cat, k=3, grid=build_sky_grid(cat))
    d_bf, j_bf = _brute(w, cat, 3)
    assert np.array_equal(j, j_bf) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)


def test_bad_input():
    cat = _sphere(np.random.default_rng(5), 100)
    with pytest.raises(ValueError, match="N, 3"):
        build_sky_grid(cat[:, :2])
    with pytest.raises(ValueError, match="band_height_rad"):
        build_sky_grid(cat, band_height_rad=0.0)
    with pytest.raises(ValueError, match="same array"):
        nearest_stars(cat[:3], cat.copy(), k=3, grid=build_sky_grid(cat))
    d, j, found = nearest_in_grid(build_sky_grid(cat[:2]), cat[:4], 3)  # fewer stars than k: none found
    assert not found.any()
    assert default_band_height_rad(31170) == pytest.approx(2 * np.sqrt(12 / 31170))
