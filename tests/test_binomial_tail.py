"""The scipy-free binomial tail and F(2, d) survival function against scipy and brute force."""

from fractions import Fraction
from math import comb
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.special import betainc
from scipy.stats import f as f_dist

from startrack.calibrate.frame_fit import _f_test_p_value
from startrack.identify.binomial import LOG10_FLOOR, log10_binomial_sf


def _exact_log10_sf(k, n, p):
    """log10 P(X >= k) in exact rational arithmetic (p as the nearest binary fraction)."""
    q = Fraction(p)
    s = sum(comb(n, j) * q**j * (1 - q) ** (n - j) for j in range(k, n + 1))
    return float(np.log10(float(s))) if s > Fraction(10) ** -300 else None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_exact_sums_and_scipy(seed):
    rng = np.random.default_rng(seed)
    n = rng.integers(1, 300, 25)
    k = np.array([rng.integers(1, m + 1) for m in n])
    p = 10.0 ** rng.uniform(-6, -0.01, 25)
    got = log10_binomial_sf(k, n, p)
    with np.errstate(divide="ignore"):
        ref = np.log10(betainc(k.astype(float), (n - k + 1).astype(float), p))
    for g, r, kk, nn, pp in zip(got, ref, k, n, p, strict=True):
        exact = _exact_log10_sf(int(kk), int(nn), float(pp))
        if exact is None:
            assert g == LOG10_FLOOR or g < -290
            continue
        assert g == pytest.approx(exact, rel=1e-11, abs=1e-12)
        if np.isfinite(r) and r > -290:
            assert g == pytest.approx(r, rel=1e-9, abs=1e-12)


def test_edges():
    out = log10_binomial_sf([0, 3, 5, 2, 1], [4, 2, 5, 4, 4], [0.3, 0.5, 1.0, 0.0, 1.0])
    assert out[0] == 0.0  # k <= 0: certain
    assert out[1] == LOG10_FLOOR  # k > n: impossible
    assert out[2] == 0.0  # p = 1
    assert out[3] == LOG10_FLOOR  # p = 0
    assert out[4] == 0.0
    # far tail below the floor is floored, never -inf
    assert log10_binomial_sf(200, 200, 1e-5)[()] == LOG10_FLOOR
    with pytest.raises(ValueError):
        log10_binomial_sf(1.5, 4, 0.1)
    for k, n in [(2, -1), (2, np.inf), (np.nan, 4)]:
        with pytest.raises(ValueError):
            log10_binomial_sf(k, n, 0.1)
    assert log10_binomial_sf(2, 4, np.nan)[()] == LOG10_FLOOR  # no probability: nothing certain
    assert log10_binomial_sf(2, 4, [-0.5, 1.5]).tolist() == [LOG10_FLOOR, 0.0]  # p clipped to [0, 1]


def test_broadcasting_and_read_only_inputs():
    """k, n, p broadcast together; the elementwise answers are those of the scalar calls."""
    k = np.arange(1, 7).reshape(2, 3)
    p = np.array([1e-3, 1e-2, 0.2])
    p.setflags(write=False)
    out = log10_binomial_sf(k, 40, p)
    assert out.shape == (2, 3)
    for (i, j), v in np.ndenumerate(out):
        assert v == log10_binomial_sf(int(k[i, j]), 40, float(p[j]))[()]
        assert v == pytest.approx(_exact_log10_sf(int(k[i, j]), 40, float(p[j])), rel=1e-11)


@pytest.mark.parametrize("dof", [1, 3, 10, 36, 400])
def test_f_test_p_value_is_the_f_survival_function(dof):
    free = SimpleNamespace(chi2=2.5 * dof, dof=dof)
    for gain in [0.0, 0.3, 4.0, 40.0]:
        base = SimpleNamespace(chi2=free.chi2 + gain, dof=dof + 2)
        x = 0.5 * gain / (free.chi2 / free.dof)
        assert _f_test_p_value(base, free) == pytest.approx(f_dist.sf(x, 2, dof), rel=1e-12, abs=1e-300)
