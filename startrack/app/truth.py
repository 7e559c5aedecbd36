"""Scoring identifications against a simulate truth record (``frame_NNNN.json``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def score_against_truth(x_px, y_px, hip, truth: dict, match_radius_px: float = 1.5) -> dict:
    """Compare identified HIP numbers with a simulate truth record (``frame_NNNN.json``).

    An identified centroid is *correct* when the nearest truth star within
    ``match_radius_px`` has that HIP number; otherwise (another star, a spike or
    nothing) it is *wrong*. ``recall`` is correct / truth stars that were detected
    (a centroid within the radius).
    """
    stars = truth.get("stars", [])
    tx = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    th = np.array([s["hip"] for s in stars], np.int64)
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    hip = np.asarray(hip, np.int64)
    out = {"identified": int(np.count_nonzero(hip >= 0)), "correct": 0, "wrong": 0, "detected_truth": 0}
    if tx.shape[0] == 0:
        out["wrong"] = out["identified"]
        return out
    tree = cKDTree(tx)
    d, idx = tree.query(q, k=1) if q.shape[0] else (np.zeros(0), np.zeros(0, int))
    near = d <= match_radius_px
    ident = hip >= 0
    good = ident & near & (th[np.minimum(idx, th.size - 1)] == hip)
    out["correct"] = int(np.count_nonzero(good))
    out["wrong"] = int(np.count_nonzero(ident & ~good))
    out["detected_truth"] = int(np.unique(idx[near]).size)
    return out


__all__ = ["score_against_truth"]
