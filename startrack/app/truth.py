"""Scoring identifications against a simulate truth record (``frame_NNNN.json``).

One rule everywhere (``startrack evaluate``, its tracking runs and recordings, ``identify --truth``):
a centroid is the light of the true stars within :data:`MATCH_RADIUS_PX` of it. Its true star
(:func:`true_hip_of_centroids`) is the brightest of those whose nearest centroid it is (a blend of
stars closer than the radius is one detection, named by the star that dominates its light), else
the nearest of them; an identification naming another star, or a centroid with no true star within
the radius (a false star, a hot pixel), is wrong.
"""

from __future__ import annotations

import numpy as np

#: px: a centroid is the light of the true stars within this radius
MATCH_RADIUS_PX = 1.5


def truth_stars(truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(xy_px (N, 2), hip (N,))`` of a truth record's ``stars`` (pixels of the actual camera)."""
    stars = truth.get("stars", [])
    xy = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    return xy, np.array([s["hip"] for s in stars], np.int64)


def truth_star_flux(truth: dict) -> np.ndarray:
    """``(N,)`` each truth star's rendered flux (``flux_e``, e), from its magnitude (``10^(-0.4 mag)``) when absent."""
    stars = truth.get("stars", [])
    return np.array(
        [s["flux_e"] if s.get("flux_e") is not None else 10.0 ** (-0.4 * s.get("mag", 0.0)) for s in stars], float
    )


def nearest_true_hip(q_px, star_px, star_hip, radius_px: float = MATCH_RADIUS_PX) -> np.ndarray:
    """The HIP number of the true star nearest each centroid ``q_px`` (N, 2) within ``radius_px``, else -1."""
    q = np.asarray(q_px, float).reshape(-1, 2)
    out = np.full(len(q), -1, np.int64)
    if len(star_px) == 0 or len(q) == 0:
        return out
    from scipy.spatial import cKDTree

    live = np.flatnonzero(np.all(np.isfinite(q), axis=1))  # a centroid behind the camera is no star's
    d, idx = cKDTree(np.asarray(star_px, float).reshape(-1, 2)).query(q[live], k=1)
    near = d <= radius_px
    out[live[near]] = np.asarray(star_hip, np.int64)[idx[near]]
    return out


def true_hip_of_centroids(q_px, star_px, star_hip, star_flux, radius_px: float = MATCH_RADIUS_PX) -> np.ndarray:
    """The true star of each centroid ``q_px`` (N, 2): its HIP number, -1 when no true star is within ``radius_px``.

    Of the true stars within ``radius_px`` of a centroid, the brightest (``star_flux``) of those whose
    nearest centroid it is: two stars closer than the radius (a close double, a bright star with a
    faint neighbour the renderer draws) make one centroid, whose position the brighter one dominates,
    and noise may put it nearer the fainter one. A star nearer another centroid is that centroid's; a
    centroid that is no star's nearest gets the true star nearest it (:func:`nearest_true_hip`).
    """
    q = np.asarray(q_px, float).reshape(-1, 2)
    s = np.asarray(star_px, float).reshape(-1, 2)
    out = nearest_true_hip(q, s, star_hip, radius_px)
    if s.shape[0] == 0 or q.shape[0] == 0:
        return out
    from scipy.spatial import cKDTree

    live = np.flatnonzero(np.all(np.isfinite(q), axis=1))
    if live.size == 0:
        return out
    tree = cKDTree(q[live])
    own = live[tree.query(s, k=1)[1]]  # each star's nearest centroid
    pairs = tree.query_ball_point(s, r=radius_px)  # each star: the centroids within the radius
    cen = live[np.fromiter((c for p in pairs for c in p), np.int64)]
    star = np.repeat(np.arange(s.shape[0]), [len(p) for p in pairs])
    mine = own[star] == cen
    cen, star = cen[mine], star[mine]
    if cen.size == 0:
        return out
    flux = np.asarray(star_flux, float).reshape(-1)[star]
    order = np.lexsort((-flux, cen))  # by centroid, brightest first
    first = np.r_[True, cen[order][1:] != cen[order][:-1]]
    pick = order[first]
    out[cen[pick]] = np.asarray(star_hip, np.int64)[star[pick]]
    return out


def score_against_truth(x_px, y_px, hip, truth: dict, match_radius_px: float = MATCH_RADIUS_PX) -> dict:
    """Compare identified HIP numbers with a simulate truth record (``frame_NNNN.json``).

    An identified centroid is *correct* when its true star (:func:`true_hip_of_centroids`, within
    ``match_radius_px``) has that HIP number; otherwise (another star, a false star, a hot pixel
    or nothing) it is *wrong*. ``recall`` is correct / truth stars that were detected
    (a centroid within the radius).
    """
    tx, th = truth_stars(truth)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    hip = np.asarray(hip, np.int64)
    out = {"identified": int(np.count_nonzero(hip >= 0)), "correct": 0, "wrong": 0, "detected_truth": 0}
    if tx.shape[0] == 0:
        out["wrong"] = out["identified"]
        return out
    true_hip = true_hip_of_centroids(q, tx, th, truth_star_flux(truth), match_radius_px)
    ident = hip >= 0
    good = ident & (true_hip >= 0) & (true_hip == hip)
    out["correct"] = int(np.count_nonzero(good))
    out["wrong"] = int(np.count_nonzero(ident & ~good))
    # detected truth stars: those with a centroid within the radius (each once)
    detected = nearest_true_hip(q, tx, np.arange(tx.shape[0]), match_radius_px)
    out["detected_truth"] = int(np.unique(detected[detected >= 0]).size)
    return out


__all__ = [
    "MATCH_RADIUS_PX",
    "nearest_true_hip",
    "score_against_truth",
    "true_hip_of_centroids",
    "truth_star_flux",
    "truth_stars",
]
