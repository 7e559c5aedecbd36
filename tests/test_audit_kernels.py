"""identify.audit.nearest_stars (the compiled cone scan of identify.audit_kernels) against the numpy
implementation it replaced and a brute-force scan over every star."""

import numpy as np
import pytest

from startrack.identify.audit import nearest_stars


def _sphere(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _scan_numpy(w, v, rows, k):
    """The numpy scan nearest_stars used before its kernel (BLAS products, k argmax passes, a stable sort)."""
    if rows.size < k:
        return np.full((w.shape[0], k), np.inf), np.zeros((w.shape[0], k), np.int64)
    dots = w @ v[rows].T
    part = np.empty((w.shape[0], k), np.int64)
    at = np.arange(w.shape[0])
    for t in range(k):
        part[:, t] = np.argmax(dots, axis=1)
        dots[at, part[:, t]] = -np.inf
    cand = rows[part]
    d = np.linalg.norm(w[:, None, :] - v[cand], axis=2)
    order = np.argsort(d, axis=1, kind="stable")
    return np.take_along_axis(d, order, axis=1), np.take_along_axis(cand, order, axis=1)


def _nearest_numpy(w, v, k=3, margin_rad=None):
    """The numpy nearest_stars (the reference): a cone by ``v @ axis``, the fallback to every star."""
    w = np.asarray(w, float).reshape(-1, 3)
    n, k = w.shape[0], min(k, v.shape[0])
    if margin_rad is None:
        margin_rad = min(3.0 * np.sqrt(4.0 * k / v.shape[0]), np.pi)
    axis = w.sum(axis=0)
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 0 else w[0]
    spread = float(np.arccos(np.clip((w @ axis).min(), -1.0, 1.0)))
    rows = np.flatnonzero(v @ axis >= np.cos(min(spread + margin_rad, np.pi)))
    d, j = _scan_numpy(w, v, rows, k)
    far = d[:, -1] > 2 * np.sin(margin_rad / 2) if rows.size >= k else np.ones(n, bool)
    if np.any(far):
        d[far], j[far] = _scan_numpy(w[far], v, np.arange(v.shape[0]), k)
    return d, j


def _brute(w, v, k):
    """Every star's chord distance, sorted (stable: equal distances by row)."""
    d = np.linalg.norm(w[:, None, :] - v[None, :, :], axis=2)
    j = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, j, axis=1), j


def _case(seed, n_cat, spread_deg, n_dir=40):
    rng = np.random.default_rng(seed)
    cat = _sphere(rng, n_cat)
    axis = _sphere(rng, 1)[0]
    w = axis + np.radians(spread_deg) * rng.normal(size=(n_dir, 3)) / 2
    m = min(5, n_cat)
    w[:m] = cat[:m] + 1e-7 * rng.normal(size=(m, 3))  # directions on top of catalogue stars
    return cat, w / np.linalg.norm(w, axis=1, keepdims=True)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize(("n_cat", "spread_deg", "k"), [(31000, 10.0, 3), (300, 10.0, 3), (5000, 60.0, 5), (4, 1.0, 3)])
def test_nearest_stars_equal_numpy_and_brute_force(seed, n_cat, spread_deg, k):
    cat, w = _case(seed, n_cat, spread_deg)
    d, j = nearest_stars(w, cat, k=k)
    d_np, j_np = _nearest_numpy(w, cat, k=k)
    d_bf, j_bf = _brute(w, cat, min(k, n_cat))
    assert np.array_equal(j, j_np) and np.array_equal(j, j_bf)
    assert np.allclose(d, d_np, rtol=1e-13, atol=1e-16) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_directions_beyond_the_cone_fall_back_to_every_star(seed):
    """A narrow margin and a few directions far from the rest (their nearest stars outside the cone,
    or the cone holding fewer stars than k): still the brute-force answer."""
    rng = np.random.default_rng(seed)
    cat, w = _case(seed, 2000, 5.0)
    w[-3:] = _sphere(rng, 3)  # anywhere on the sky: the cone around the mean widens or misses their neighbours
    for margin in (1e-4, 1e-2, 0.2):
        d, j = nearest_stars(w, cat, k=3, margin_rad=margin)
        d_np, j_np = _nearest_numpy(w, cat, k=3, margin_rad=margin)
        d_bf, j_bf = _brute(w, cat, 3)
        assert np.array_equal(j, j_bf) and np.array_equal(j_np, j_bf)
        assert np.allclose(d, d_bf, rtol=1e-13, atol=1e-16) and np.allclose(d, d_np, rtol=1e-13, atol=1e-16)
    tight = _sphere(rng, 1)[0] + 1e-5 * rng.normal(size=(4, 3))  # a cone of (almost) no stars, k = 6 > its count
    tight /= np.linalg.norm(tight, axis=1, keepdims=True)
    d, j = nearest_stars(tight, cat, k=6, margin_rad=1e-6)
    d_bf, j_bf = _brute(tight, cat, 6)
    assert np.array_equal(j, j_bf) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)


def test_k_beyond_the_catalogue_and_equal_distances():
    """k beyond the catalogue gives every star; a direction equidistant from two stars ranks the lower row first."""
    cat = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    w = np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2.0)
    d, j = nearest_stars(w, cat, k=5)
    assert j.tolist() == [[0, 1, 2]] and d.shape == (1, 3)
    assert d[0, 0] == d[0, 1] and np.isclose(d[0, 2], np.sqrt(2.0))
    d_np, j_np = _nearest_numpy(w, cat, k=5)
    assert np.array_equal(j, j_np) and np.array_equal(d, d_np)


def test_equal_dot_products_rank_the_lower_row_first():
    """A tie of dot products (and distances) gives the lower row first, as the numpy version's argmax."""
    cat = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    w = np.array([[1.0, 0.0, 1.0]]) / np.sqrt(2.0)
    d, j = nearest_stars(w, cat, k=2)
    d_np, j_np = _nearest_numpy(w, cat, k=2)
    assert j.tolist() == [[0, 1]] and np.array_equal(j, j_np) and np.array_equal(d, d_np)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("pole", [1.0, -1.0])
def test_fields_at_the_poles(seed, pole):
    """A cone holding a pole (the band of z is a cap) or just off it."""
    rng = np.random.default_rng(seed)
    cat = _sphere(rng, 20000)
    for off_deg in (0.0, 8.0, 14.0):
        axis = np.array([np.sin(np.radians(off_deg)), 0.0, pole * np.cos(np.radians(off_deg))])
        w = axis + np.radians(10.0) * rng.normal(size=(30, 3)) / 2
        w /= np.linalg.norm(w, axis=1, keepdims=True)
        d, j = nearest_stars(w, cat, k=3)
        d_bf, j_bf = _brute(w, cat, 3)
        assert np.array_equal(j, j_bf) and np.allclose(d, d_bf, rtol=1e-13, atol=1e-16)


def test_nearest_stars_of_nothing():
    d, j = nearest_stars(np.zeros((0, 3)), _sphere(np.random.default_rng(0), 10))
    assert d.shape == (0, 3) and j.shape == (0, 3)


@pytest.mark.parametrize("seed", range(6))
def test_competitors_equal_numpy(seed):
    """The audit's competitor test compiled gives the numpy reference's verdicts, with and without fluxes,
    with non-positive and NaN fluxes, NaN magnitudes, and competitors near the margin and the
    photometric margin (so that both outcomes occur)."""
    from types import SimpleNamespace

    from startrack.identify.audit import competitors_numpy
    from startrack.identify.audit_kernels import _competitors

    rng = np.random.default_rng(seed)
    m, n_deep = int(rng.integers(3, 60)), 400
    deep_v = rng.normal(size=(n_deep, 3))
    deep_v /= np.linalg.norm(deep_v, axis=1, keepdims=True)
    deep = SimpleNamespace(hip=np.arange(n_deep, dtype=np.int64) * 7 + 1, mag=rng.uniform(2, 9, n_deep))
    rows = rng.choice(n_deep // 2, m, replace=False)
    deep_v[n_deep // 2 : n_deep // 2 + m] = deep_v[rows] + rng.normal(scale=4e-4, size=(m, 3))  # companions
    deep_v /= np.linalg.norm(deep_v, axis=1, keepdims=True)
    w = deep_v[rows] + rng.normal(scale=2e-4, size=(m, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    d, j = nearest_stars(w, deep_v, k=3)
    d = d * rng.uniform(0.5, 1.5, d.shape)  # competitors on both sides of the margin
    m_assigned = deep.mag[rows] + rng.normal(scale=0.5, size=m)
    m_assigned[rng.random(m) < 0.1] = np.nan
    flux = 10 ** (-0.4 * (m_assigned - 12)) * rng.uniform(0.5, 2, m)
    flux[rng.random(m) < 0.1] = 0.0
    flux[rng.random(m) < 0.05] = np.nan
    args = (w, deep_v[rows], deep.hip[rows], deep, m_assigned)
    outcomes = set()
    for f, sigma, margin_mag in ((flux, 1e-4, 1.0), (None, 0.0, 1.0), (flux, 0.0, 0.2), (np.full(m, 5.0), 1e-5, 1.0)):
        want = competitors_numpy(*args, f, sigma, margin_mag, d, j)
        got = _competitors(
            w, deep_v[rows], deep.hip[rows], deep.hip, deep.mag, m_assigned, np.zeros(0) if f is None else f,
            sigma, margin_mag, d, j,
        )  # fmt: skip
        np.testing.assert_array_equal(got, want)
        outcomes |= set(want.tolist())
    assert outcomes == {True, False}


def test_largest_leave_one_out_residual_equals_numpy():
    """The blend test's gate compiled: the largest leave-one-out residual of the numpy reference, to
    ~1e-12 px (the similarity's terms are ~1000 px, its residuals ~0.01-1 px)."""
    from startrack.identify.audit import loo_residuals_px
    from startrack.identify.audit_kernels import _loo_max_px

    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(7, 120))
        q = rng.uniform(0, 2048, (n, 2))
        th, s = rng.normal() * 0.01, 1 + rng.normal() * 0.01
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]) * s
        p = (q - 1024) @ rot.T + 1024 + rng.normal(size=2) * 5
        q = q + rng.normal(size=(n, 2)) * rng.uniform(0.01, 1.0)
        q[rng.integers(n)] += rng.normal(size=2) * rng.uniform(0, 5)  # a displaced centroid, sometimes
        assert abs(_loo_max_px(q, p) - loo_residuals_px(q, p).max()) < 1e-10
