"""Scoring identifications against a simulate truth record (``frame_NNNN.json``).

One rule everywhere (``startrack evaluate``, its tracking runs and recordings, ``identify --truth``):
a centroid is the true star nearest it within :data:`MATCH_RADIUS_PX`.
"""

from __future__ import annotations

import numpy as np

#: px: a centroid is the true star nearest it within this radius
MATCH_RADIUS_PX = 1.5


def truth_stars(truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(xy_px (N, 2), hip (N,))`` of a truth record's ``stars`` (pixels of the actual camera)."""
    stars = truth.get("stars", [])
    xy = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    return xy, np.array([s["hip"] for s in stars], np.int64)


def nearest_true_hip(q_px, star_px, star_hip, radius_px: float = MATCH_RADIUS_PX) -> np.ndarray:
    """The HIP number of the true star nearest each centroid ``q_px`` (N, 2) within ``radius_px``, else -1."""
    q = np.asarray(q_px, float).reshape(-1, 2)
    out = np.full(len(q), -1, np.int64)
    if len(star_px) == 0 or len(q) == 0:
        return out
    from scipy.spatial import cKDTree

    d, idx = cKDTree(np.asarray(star_px, float).reshape(-1, 2)).query(q, k=1)
    near = d <= radius_px
    out[near] = np.asarray(star_hip, np.int64)[idx[near]]
    return out


def score_against_truth(x_px, y_px, hip, truth: dict, match_radius_px: float = MATCH_RADIUS_PX) -> dict:
    """Compare identified HIP numbers with a simulate truth record (``frame_NNNN.json``).

    An identified centroid is *correct* when the nearest truth star within
    ``match_radius_px`` has that HIP number; otherwise (another star, a spike or
    nothing) it is *wrong*. ``recall`` is correct / truth stars that were detected
    (a centroid within the radius).
    """
    tx, th = truth_stars(truth)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    hip = np.asarray(hip, np.int64)
    out = {"identified": int(np.count_nonzero(hip >= 0)), "correct": 0, "wrong": 0, "detected_truth": 0}
    if tx.shape[0] == 0:
        out["wrong"] = out["identified"]
        return out
    true_hip = nearest_true_hip(q, tx, th, match_radius_px)
    ident = hip >= 0
    good = ident & (true_hip >= 0) & (true_hip == hip)
    out["correct"] = int(np.count_nonzero(good))
    out["wrong"] = int(np.count_nonzero(ident & ~good))
    # detected truth stars: those with a centroid within the radius (each once)
    detected = nearest_true_hip(q, tx, np.arange(tx.shape[0]), match_radius_px)
    out["detected_truth"] = int(np.unique(detected[detected >= 0]).size)
    return out


__all__ = ["MATCH_RADIUS_PX", "nearest_true_hip", "score_against_truth", "truth_stars"]
