"""Scoring identifications against a simulate truth record (``frame_NNNN.json``).

One rule everywhere (``startrack evaluate``, its tracking runs and recordings, ``identify --truth``):
a centroid is the light of the true stars within :data:`MATCH_RADIUS_PX` of it: of the star's
position, or of its trail when the frame is smeared by a body rate (``trail_px``: the light of a
trailed star lies along the segment it swept during the exposure, and a faint trail's centroid
falls anywhere along it). Its true star (:func:`true_hip_of_centroids`) is the brightest of those
whose nearest centroid it is (a blend of stars closer than the radius is one detection, named by
the star that dominates its light), else the nearest of them; an identification naming another
star, or a centroid with no true star within the radius (a false star, a hot pixel), is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: px: a centroid is the light of the true stars within this radius (of a trailed star: of its trail), or
#: within the scene's PSF σ where that is wider (:func:`match_radius_px`)
MATCH_RADIUS_PX = 1.5


def match_radius_px(psf_sigma_px: float | None = None, radial_fraction: float = 0.0) -> float:
    """px: the truth match radius of a scene whose PSF σ is ``psf_sigma_px`` at the field centre, varying as
    ``1 + radial_fraction ρ²`` (its ``[optics]``): :data:`MATCH_RADIUS_PX`, or the widest σ over the
    field when that is wider.

    A faint star of a broad PSF has its centroid as far from the star as its light spreads (a camera
    twin's trailed, defocused faint stars: σ 2.25 px, centroids 1.5–2.2 px off their own trails, no
    other source within 19 px); the paper's scenes (σ ≤ 1.2 px) keep 1.5 px.
    """
    if psf_sigma_px is None or not np.isfinite(psf_sigma_px):
        return MATCH_RADIUS_PX
    widest = float(psf_sigma_px) * max(1.0, 1.0 + float(radial_fraction))
    return max(MATCH_RADIUS_PX, widest)


def truth_stars(truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(xy_px (N, 2), hip (N,))`` of a truth record's ``stars`` (pixels of the actual camera)."""
    stars = truth.get("stars", [])
    xy = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    return xy, np.array([s["hip"] for s in stars], np.int64)


def truth_star_trails(truth: dict) -> np.ndarray | None:
    """``(N, 2, 2)`` each truth star's trail ends (``trail_px``, px: exposure start, end), or None when none is trailed.

    A star without ``trail_px`` (a frame rendered without motion) is the segment from its
    position to itself.
    """
    stars = truth.get("stars", [])
    if not any("trail_px" in s for s in stars):
        return None
    return np.array([s.get("trail_px") or [[s["x"], s["y"]]] * 2 for s in stars], float).reshape(-1, 2, 2)


def _pairs_within(q, star_px, trail_px, radius_px: float):
    """``(centroid, star, distance px)`` of every centroid within ``radius_px`` of a star (or its trail).

    ``q`` (N, 2) centroids, ``star_px`` (M, 2), ``trail_px`` (M, 2, 2) or None (points). Non-finite
    centroids pair with nothing. The distance to a trail is the distance to the segment between its ends.
    """
    s = np.asarray(star_px, float).reshape(-1, 2)
    a = s if trail_px is None else np.asarray(trail_px, float).reshape(-1, 2, 2)[:, 0]
    b = s if trail_px is None else np.asarray(trail_px, float).reshape(-1, 2, 2)[:, 1]
    empty = np.zeros(0, np.int64)
    live = np.flatnonzero(np.all(np.isfinite(q), axis=1))  # a centroid behind the camera is no star's
    if live.size == 0 or s.shape[0] == 0:
        return empty, empty, np.zeros(0)
    from scipy.spatial import cKDTree

    half = 0.5 * np.linalg.norm(b - a, axis=1)
    fin = np.all(np.isfinite(a) & np.isfinite(b), axis=1)
    mid = np.where(fin[:, None], 0.5 * (a + b), s)
    reach = np.where(fin, half, 0.0) + radius_px
    pairs = cKDTree(q[live]).query_ball_point(mid, r=reach)
    cen = live[np.fromiter((c for p in pairs for c in p), np.int64)]
    star = np.repeat(np.arange(s.shape[0]), [len(p) for p in pairs])
    ab = np.where(fin[:, None], b - a, 0.0)[star]
    a0 = np.where(fin[:, None], a, s)[star]
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", q[cen] - a0, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    d = np.linalg.norm(q[cen] - (a0 + t[:, None] * ab), axis=1)
    keep = d <= radius_px
    return cen[keep], star[keep], d[keep]


def _first_by(key, dist, other):
    """Indices of the first row of each ``key`` ordered by ``dist`` then ``other`` (ties: lowest ``other``)."""
    order = np.lexsort((other, dist, key))
    first = np.r_[True, key[order][1:] != key[order][:-1]] if order.size else np.zeros(0, bool)
    return order[first]


def truth_star_flux(truth: dict) -> np.ndarray:
    """``(N,)`` each truth star's rendered flux (``flux_e``, e), from its magnitude (``10^(-0.4 mag)``) when absent."""
    stars = truth.get("stars", [])
    return np.array(
        [s["flux_e"] if s.get("flux_e") is not None else 10.0 ** (-0.4 * s.get("mag", 0.0)) for s in stars], float
    )


def nearest_true_hip(q_px, star_px, star_hip, radius_px: float = MATCH_RADIUS_PX, trail_px=None) -> np.ndarray:
    """The HIP number of the true star nearest each centroid ``q_px`` (N, 2) within ``radius_px``, else -1.

    ``trail_px`` (M, 2, 2), trail ends (:func:`truth_star_trails`): distances are to the trails;
    None: to the positions ``star_px``. Ties go to the first star.
    """
    q = np.asarray(q_px, float).reshape(-1, 2)
    out = np.full(len(q), -1, np.int64)
    cen, star, d = _pairs_within(q, star_px, trail_px, radius_px)
    pick = _first_by(cen, d, star)
    out[cen[pick]] = np.asarray(star_hip, np.int64)[star[pick]]
    return out


def true_hip_of_centroids(
    q_px, star_px, star_hip, star_flux, radius_px: float = MATCH_RADIUS_PX, trail_px=None
) -> np.ndarray:
    """The true star of each centroid ``q_px`` (N, 2): its HIP number, -1 when no true star is within ``radius_px``.

    Of the true stars within ``radius_px`` of a centroid (of their trails ``trail_px`` (M, 2, 2),
    when given), the brightest (``star_flux``) of those whose nearest centroid it is: two stars
    closer than the radius (a close double, a bright star with a faint neighbour the renderer
    draws) make one centroid, whose position the brighter one dominates, and noise may put it
    nearer the fainter one. A star nearer another centroid is that centroid's; a centroid that is
    no star's nearest gets the true star nearest it (:func:`nearest_true_hip`).
    """
    q = np.asarray(q_px, float).reshape(-1, 2)
    hip = np.asarray(star_hip, np.int64)
    out = np.full(len(q), -1, np.int64)
    cen, star, d = _pairs_within(q, star_px, trail_px, radius_px)
    if cen.size == 0:
        return out
    near = _first_by(cen, d, star)  # each centroid's nearest star
    out[cen[near]] = hip[star[near]]
    own = _first_by(star, d, cen)  # each star's nearest centroid
    cen, star = cen[own], star[own]
    flux = np.asarray(star_flux, float).reshape(-1)[star]
    pick = _first_by(cen, -flux, star)  # by centroid, brightest first
    out[cen[pick]] = hip[star[pick]]
    return out


@dataclass(frozen=True)
class TruthMatch:
    """Each centroid of a frame matched with the truth once, for the scores of every answer on those centroids.

    Attributes
    ----------
    true_hip : (N,) int64
        Each centroid's true star (:func:`true_hip_of_centroids`), -1 for none.
    nearest_star : (N,) int64
        The row of the truth record's ``stars`` nearest each centroid within the radius
        (:func:`nearest_true_hip`), -1 for none.
    """

    true_hip: np.ndarray
    nearest_star: np.ndarray

    def score(self, hip) -> dict:
        """:func:`score_against_truth` of the HIP numbers ``hip`` (N,) identified for these centroids."""
        hip = np.asarray(hip, np.int64)
        ident = hip >= 0
        good = ident & (self.true_hip >= 0) & (self.true_hip == hip)
        detected = self.nearest_star[self.nearest_star >= 0]
        return {
            "identified": int(np.count_nonzero(ident)),
            "correct": int(np.count_nonzero(good)),
            "wrong": int(np.count_nonzero(ident & ~good)),
            # detected truth stars: those with a centroid within the radius (each once)
            "detected_truth": int(np.unique(detected).size),
        }


def match_truth(x_px, y_px, truth: dict, match_radius_px: float = MATCH_RADIUS_PX) -> TruthMatch:
    """The true star of each centroid ``(x_px, y_px)`` (N,) of a frame with truth record ``truth`` (see
    :func:`score_against_truth`)."""
    tx, th = truth_stars(truth)
    trails = truth_star_trails(truth)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    if tx.shape[0] == 0:
        none = np.full(q.shape[0], -1, np.int64)
        return TruthMatch(none, none.copy())
    true_hip = true_hip_of_centroids(q, tx, th, truth_star_flux(truth), match_radius_px, trails)
    nearest = nearest_true_hip(q, tx, np.arange(tx.shape[0]), match_radius_px, trails)
    return TruthMatch(true_hip, nearest)


def score_against_truth(x_px, y_px, hip, truth: dict, match_radius_px: float = MATCH_RADIUS_PX) -> dict:
    """Compare identified HIP numbers with a simulate truth record (``frame_NNNN.json``).

    An identified centroid is *correct* when its true star (:func:`true_hip_of_centroids`, within
    ``match_radius_px`` of its position or, on a trailed frame, of its trail) has that HIP number;
    otherwise (another star, a false star, a hot pixel or nothing) it is *wrong*. ``recall`` is
    correct / truth stars that were detected (a centroid within the radius). Scoring several answers on
    the same centroids: :func:`match_truth` once, then :meth:`TruthMatch.score` each.
    """
    return match_truth(x_px, y_px, truth, match_radius_px).score(hip)


__all__ = [
    "MATCH_RADIUS_PX",
    "TruthMatch",
    "match_radius_px",
    "match_truth",
    "nearest_true_hip",
    "score_against_truth",
    "true_hip_of_centroids",
    "truth_star_flux",
    "truth_star_trails",
    "truth_stars",
]
