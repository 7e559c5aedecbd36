"""The builds' neighbour search (identify/chord_pairs.py) against scipy's k-d tree, the truth it replaces."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.identify import chord_pairs as cp


def _sky(n, seed, clump=False):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    if clump:  # a dense cluster and exact duplicates: many pairs in few z bands
        v[: n // 4] = v[0] + 0.01 * rng.normal(size=(n // 4, 3))
        v[n // 4 : n // 4 + 5] = v[1]
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _as_set(pairs):
    return set(map(tuple, np.asarray(pairs).tolist()))


@pytest.mark.parametrize(
    ("n", "chord", "clump"), [(2000, 0.25, False), (3000, 0.05, True), (500, 2.0, False), (2, 0.1, False)]
)
def test_sweep_gives_the_k_d_trees_pairs(n, chord, clump):
    v = _sky(n, n, clump)
    got = cp.chord_pairs(v, chord)
    assert got.dtype == np.int64 and got.shape[1] == 2 and np.all(got[:, 0] < got[:, 1])
    assert len(_as_set(got)) == got.shape[0]  # each pair once
    want = cKDTree(v).query_pairs(chord, output_type="ndarray")
    assert _as_set(got) == _as_set(want)


@pytest.mark.parametrize(("n", "chord", "clump"), [(5000, 0.2, False), (3000, 0.5, True), (2500, 0.75, False)])
def test_grid_and_sweep_give_the_same_pairs(n, chord, clump, monkeypatch):
    """The sky grid's cells (searches of more than GRID_MIN_CHECKS pairs) and the z-band sweep: the same pairs, each
    once as (low, high), the k-d tree's; with stars at the poles and on RA 0 (cells' edges)."""
    assert n * n * chord / 2 > cp.GRID_MIN_CHECKS and 2 * np.arcsin(chord / 2) < np.pi / 4  # the grid's searches
    v = _sky(n, n + 1, clump)
    v[-6:] = [[0, 0, 1], [0, 0, -1], [1, 0, 0], [1, -1e-12, 0], [1, 1e-12, 0], [0.999, -0.01, 0.01]]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    grid = cp.chord_pairs(v, chord)
    monkeypatch.setattr(cp, "GRID_MIN_CHECKS", 1e30)
    sweep = cp.chord_pairs(v, chord)
    assert np.all(grid[:, 0] < grid[:, 1]) and len(_as_set(grid)) == grid.shape[0]
    assert _as_set(grid) == _as_set(sweep) == _as_set(cKDTree(v).query_pairs(chord, output_type="ndarray"))


@pytest.mark.parametrize(("threads", "clump"), [("2", False), ("3", True), ("5", True)])
def test_grid_search_shared_by_threads_gives_the_same_pairs(threads, clump, monkeypatch):
    """The grid's stars cut in parts, one a thread, each writing to its own stretch of the buffer: the same
    pairs, each once; a clustered sky overflows a part's stretch (~15,000 rows here for a cluster's
    280,000 pairs), which is searched again into a buffer of its own."""
    monkeypatch.setenv("STARTRACK_BUILD_THREADS", threads)
    monkeypatch.setattr(cp, "PARALLEL_MIN_STARS", 1)
    v = _sky(3000, 11, clump)
    got = cp.chord_pairs(v, 0.5)
    assert np.all(got[:, 0] < got[:, 1]) and len(_as_set(got)) == got.shape[0]
    assert _as_set(got) == _as_set(cKDTree(v).query_pairs(0.5, output_type="ndarray"))


def test_large_searches_go_to_the_k_d_tree(monkeypatch):
    v = _sky(1500, 5)
    monkeypatch.setattr(cp, "SWEEP_MAX_CHECKS", 10.0)
    tree = cp.chord_pairs(v, 0.2)
    monkeypatch.setattr(cp, "SWEEP_MAX_CHECKS", 1e12)
    assert _as_set(tree) == _as_set(cp.chord_pairs(v, 0.2))


def test_no_pairs_and_bad_input():
    assert cp.chord_pairs(np.zeros((0, 3)), 0.1).shape == (0, 2)
    assert cp.chord_pairs(np.eye(3), 0.1).shape == (0, 2)  # 90° apart
    assert cp.chord_pairs(np.eye(3), 0.0).shape == (0, 2)
    with pytest.raises(ValueError, match="N, 3"):
        cp.chord_pairs(np.zeros((4, 2)), 0.1)
    with pytest.raises(ValueError, match="chord"):
        cp.chord_pairs(np.eye(3), -1.0)
    with pytest.raises(ValueError, match="chord"):
        cp.chord_pairs(np.eye(3), float("nan"))
