"""The false-match test: could the matches of an answer have arisen by chance from a random field?

Every answer (Pyramid, NDSIA, the robust NDSIA, the in-frame refit, the widened-σ
retry) is accepted only when this test says that a random field would produce
matches as good as the observed ones with a probability below a threshold.

The null hypothesis is a field of ``N`` centroids scattered uniformly over the
imager (area ``A`` px²), with no relation to the sky. An attitude hypothesis
puts ``K`` catalogue stars on the imager; each lands within ``r`` pixels of some
centroid with probability ``p(r) = min(1, N π r² / A)``, independently. The
number of such chance matches is then binomial, ``X ~ B(K', p(r))``, where
``K' = K - n_free`` leaves out the stars that built the hypothesis (a triangle
or pyramid, plus one star per two fitted camera terms): those match by
construction. With the matched stars' residuals sorted, ``r_1 <= ... <= r_m``,
the answer has ``i - n_free`` matches beyond the free ones within ``r_i``, and

    P_single = min_i  P(X >= i - n_free | p(r_i))

is the probability of doing at least as well at the best radius. Scanning the
radii and the ``n_trials`` hypotheses an algorithm examined (the look-elsewhere
effect) multiplies the chance (Bonferroni, an upper bound):

    P_false = min(1, P_single · m · n_trials).

An answer is accepted when ``P_false <= threshold`` (default 1e-8: a stricter bound than a
single-hypothesis p-value, since it counts every hypothesis tried; astrometry.net accepts at
log-odds 20.7 ≈ 1e-9 of its own Bayesian odds; tetra3 and tetra3rs use the same kind of
binomial mismatch probability). ``P_false`` bounds the expected number of
chance answers at least this good among everything that was tried.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the binomial tail, summed without scipy.special (whose import costs ~0.1-0.2 s a process);
# LOG10_FLOOR: log10 floor of a probability (below double precision's smallest normal number)
from startrack.identify.binomial import LOG10_FLOOR, log10_binomial_sf

DEFAULT_THRESHOLD = 1e-8


@dataclass
class Acceptance:
    """The false-match test of one answer.

    Attributes
    ----------
    false_match_probability : float
        ``P_false`` (see the module docstring): the probability that a random field
        gives matches this good among the hypotheses tried; 0 when below 1e-300.
    log10_false_match_probability : float
        Its base-10 logarithm (>= -300).
    threshold : float
        The acceptance threshold on ``false_match_probability``.
    accepted : bool
        ``false_match_probability <= threshold``.
    n_matched : int
        Identified centroids.
    n_free : int
        Matches that built the hypothesis (not counted as evidence).
    n_observed : int
        Centroids in the field (the random field's N).
    n_catalog_in_field : int
        Catalogue stars the attitude puts on the imager (K).
    match_radius_px : float
        The radius at which the evidence is strongest.
    n_trials : int
        Attitude hypotheses examined (the look-elsewhere factor).
    """

    false_match_probability: float
    log10_false_match_probability: float
    threshold: float
    accepted: bool
    n_matched: int
    n_free: int
    n_observed: int
    n_catalog_in_field: int
    match_radius_px: float
    n_trials: int

    def to_dict(self) -> dict:
        return {
            "false_match_probability": float(self.false_match_probability),
            "log10_false_match_probability": float(self.log10_false_match_probability),
            "threshold": float(self.threshold),
            "accepted": bool(self.accepted),
            "n_matched": int(self.n_matched),
            "n_free": int(self.n_free),
            "n_observed": int(self.n_observed),
            "n_catalog_in_field": int(self.n_catalog_in_field),
            "match_radius_px": float(self.match_radius_px),
            "n_trials": int(self.n_trials),
        }


#: px: the residuals' floor (sub-pixel precision beyond the centroid noise is not evidence)
MIN_RADIUS_PX = 0.05


def false_match_test(
    residuals_px,
    *,
    n_observed: int,
    n_catalog_in_field: int,
    field_area_px2: float,
    n_free: int,
    n_trials: int,
    threshold: float = DEFAULT_THRESHOLD,
    min_radius_px: float = MIN_RADIUS_PX,
) -> Acceptance:
    """Test the matches of an answer against a random field (see the module docstring).

    Parameters
    ----------
    residuals_px : (m,) array_like
        Distance (px) between each identified centroid and its catalogue star
        projected with the answer's attitude and camera.
    n_observed : int
        Centroids in the field (every centroid the matching could use).
    n_catalog_in_field : int
        Catalogue stars (of the catalogue matches are drawn from) that the
        attitude puts on the imager.
    field_area_px2 : float
        Imager area, px².
    n_free : int
        Matches that built the hypothesis (>= 3).
    n_trials : int
        Attitude hypotheses examined to reach this answer (>= 1).
    threshold : float
        Accept when the false-match probability is at most this.
    min_radius_px : float
        Residuals are floored at this radius (sub-pixel precision beyond the
        centroid noise is not evidence).

    Returns
    -------
    Acceptance
    """
    r = np.sort(np.asarray(residuals_px, float).ravel())
    if not np.isfinite(r).all():
        raise ValueError("residuals_px must be finite")
    check_test_inputs(field_area_px2, n_observed, n_catalog_in_field, threshold)
    n_free = max(int(n_free), 0)
    n_trials = max(int(n_trials), 1)
    m = r.size
    k_cat = max(int(n_catalog_in_field), m) - n_free
    beyond = np.arange(1, m + 1) - n_free
    radius = np.maximum(r, min_radius_px)
    p = np.minimum(1.0, n_observed * np.pi * radius**2 / float(field_area_px2))
    if m == 0 or k_cat <= 0 or m <= n_free:  # (m <= n_free: no match beyond the free ones)
        log_single, best = 0.0, (m - 1 if m else -1)
    else:
        logs = log10_binomial_sf(beyond, np.full(m, float(k_cat)), p)
        best = int(np.argmin(logs))
        log_single = float(logs[best])
    radius_best = float(radius[best]) if best >= 0 else float("nan")
    return acceptance_of_tail(m, log_single, radius_best, n_free, n_observed, n_catalog_in_field, n_trials, threshold)


def check_test_inputs(field_area_px2: float, n_observed: int, n_catalog_in_field: int, threshold: float) -> None:
    """:func:`false_match_test`'s checks of its field and threshold (ValueError)."""
    if field_area_px2 <= 0 or n_observed < 0 or n_catalog_in_field < 0:
        raise ValueError(
            f"need field_area_px2 > 0 and counts >= 0, got {field_area_px2}, {n_observed}, {n_catalog_in_field}"
        )
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")


def acceptance_of_tail(
    m: int,
    log_single: float,
    match_radius_px: float,
    n_free: int,
    n_observed: int,
    n_catalog_in_field: int,
    n_trials: int,
    threshold: float,
) -> Acceptance:
    """The :class:`Acceptance` of ``m`` matches whose smallest binomial tail is ``log_single`` (log10) at
    ``match_radius_px``: the look-elsewhere factors (the ``m`` radii tried, ``n_trials`` hypotheses), the
    floor, and the verdict (:func:`false_match_test`'s last steps; ``n_free`` and ``n_trials`` as it clips them)."""
    log_p = min(0.0, log_single + np.log10(max(m, 1)) + np.log10(n_trials))
    log_p = max(log_p, LOG10_FLOOR)
    prob = float(10.0**log_p) if log_p > LOG10_FLOOR else 0.0
    return Acceptance(
        false_match_probability=prob,
        log10_false_match_probability=float(log_p),
        threshold=float(threshold),
        accepted=bool(prob <= threshold),
        n_matched=int(m),
        n_free=n_free,
        n_observed=int(n_observed),
        n_catalog_in_field=int(n_catalog_in_field),
        match_radius_px=float(match_radius_px),
        n_trials=n_trials,
    )


def free_matches(method: str, camera_terms_fitted: int = 0) -> int:
    """Matches that built a hypothesis of ``method`` and are not evidence for it.

    Three stars fix an attitude (and, for the robust NDSIA, the focal scale: a
    triangle's three sides give the rotation's freedom and the scale). Every
    further match is a prediction that could have failed: Pyramid's reference
    star and the NDSIA's reference stars are searched among all observations,
    which is exactly what the random-field model counts (any of the ``N``
    centroids may match). Each two camera terms fitted to the matches (the
    in-frame fit's f, cx, cy) absorb one more star (two coordinates).
    """
    del method  # every algorithm starts from a three-star pattern
    return 3 + int(camera_terms_fitted) // 2


__all__ = ["Acceptance", "false_match_test", "free_matches", "log10_binomial_sf", "DEFAULT_THRESHOLD"]
