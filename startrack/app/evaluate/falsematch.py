"""False-match Monte-Carlo: random fields that no star pattern explains, so any answer is a false identification.

Random field ``r`` of test ``t`` draws from
``numpy.random.default_rng([seed, t, FALSE_FIELD_OFFSET + r])`` (the runs use
``[seed, t, run]``, so fields and runs never share a stream): first whether the
field is dense (probability ``EvalConfig.false_dense_share``), then its star
count n (U[lo, hi] of ``EvalConfig.false_field_stars``, or U[hi + 1,
``false_dense_max_stars``] for a dense field), then n pixel positions uniform
over the nominal camera's imager ((x, y) in [-0.5, W - 0.5) x [-0.5, H - 0.5),
the pixels' full area), unprojected with the nominal camera to unit vectors.

All n vectors go, in the drawn order (as if brightest first), to the same
identification as the runs' vector level: ``Solver.identify_vectors`` of the
scene's solver for each algorithm (``identify_pyramid`` with the paper's checks
for ``pyramid-paper``). The ``auto`` chain is always included, since it is what
``startrack identify`` runs. A field counts as identified when the result is
``ok``; the largest false-match probability the identification reports
(``Identification.acceptance.false_match_probability``, when present) over the
identified fields tells how sure the solver was of its wrong answers.
"""

from __future__ import annotations

import math
import time
from functools import partial

import numpy as np

from startrack.app.evaluate import state
from startrack.app.evaluate.config import FALSE_FIELD_OFFSET, EvalConfig, TestCase
from startrack.app.evaluate.stats import pct


def field_rng(seed: int, test: int, field_index: int) -> np.random.Generator:
    """The generator of random field ``field_index`` of test ``test``."""
    return np.random.default_rng([int(seed), int(test), FALSE_FIELD_OFFSET + int(field_index)])


def random_field(
    camera, rng: np.random.Generator, stars: tuple = (10, 60), dense_share: float = 0.1, dense_max_stars: int = 500
) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(xy_px (n, 2), vectors_cam (n, 3), dense)``: n points uniform over ``camera``'s imager.

    n is U[stars[0], stars[1]], or with probability ``dense_share`` U[stars[1] + 1,
    ``dense_max_stars``] (integers, both ends included).
    """
    lo, hi = int(stars[0]), int(stars[1])
    dense = bool(rng.random() < dense_share)
    n = int(rng.integers(hi + 1, dense_max_stars + 1) if dense else rng.integers(lo, hi + 1))
    xy = rng.uniform((-0.5, -0.5), (camera.width_px - 0.5, camera.height_px - 0.5), size=(n, 2))
    return xy, camera.unproject(xy), dense


def field_algorithms(config: EvalConfig) -> tuple:
    """The algorithms run on random fields: the selected ones, and ``auto`` always."""
    return tuple(config.algorithms) + (() if "auto" in config.algorithms else ("auto",))


def _false_match_probability(ident) -> float | None:
    """The identification's reported false-match probability, or None when it reports none."""
    p = getattr(getattr(ident, "acceptance", None), "false_match_probability", None)
    try:
        p = float(p)
    except (TypeError, ValueError):
        return None
    return p if math.isfinite(p) else None


def field_records(case: TestCase, field_index: int, config: EvalConfig) -> list[dict]:
    """One record per algorithm of random field ``field_index`` of ``case``."""
    scene = case.scene
    nominal = state.scene_parts(scene)["nominal"]
    rng = field_rng(config.seed, case.number, field_index)
    _, v, dense = random_field(
        nominal, rng, config.false_field_stars, config.false_dense_share, config.false_dense_max_stars
    )
    out = []
    for alg in field_algorithms(config):
        solver = state.solver_for(scene, alg)
        t0 = time.perf_counter()
        ident, error = state.guarded(partial(state.identify_with, alg, solver, v), alg, len(v))
        dt = (time.perf_counter() - t0) * 1e3
        rec = {
            "test": case.number,
            "field": int(field_index),
            "algorithm": alg,
            "n_stars": int(len(v)),
            "dense": dense,
            "identified": bool(ident.ok),
            "method": ident.method if ident.ok else "",
            "n_identified": int(np.count_nonzero(ident.hip >= 0)) if ident.ok else 0,
            "false_match_probability": _false_match_probability(ident),
            "time_ms": float(dt),
        }
        rec.update(error)
        out.append(rec)
    return out


def sort_records(records) -> list[dict]:
    """Records in (test, field, algorithm) order, independent of the workers that made them."""
    return sorted(records, key=lambda r: (r["test"], r["field"], r["algorithm"]))


def _upper95_pct(k: int, n: int) -> float:
    """One-sided 95 % Clopper-Pearson upper bound (%) of a rate with k of n (3/n-like when k = 0)."""
    if n == 0:
        return float("nan")
    if k >= n:
        return 100.0
    from scipy.stats import beta

    return float(100.0 * beta.ppf(0.95, k + 1, n - k))


def _summary_row(test, alg: str, rs: list) -> dict:
    hit = [r for r in rs if r["identified"]]
    probs = [r["false_match_probability"] for r in hit if r["false_match_probability"] is not None]
    t = np.array([r["time_ms"] for r in rs], float)
    return {
        "test": test,
        "algorithm": alg,
        "fields": len(rs),
        "dense_fields": sum(1 for r in rs if r["dense"]),
        "identified": len(hit),
        "identified_pct": pct(len(hit), len(rs)),
        "identified_upper95_pct": _upper95_pct(len(hit), len(rs)),
        "identified_dense": sum(1 for r in hit if r["dense"]),
        "identified_stars": sum(r["n_identified"] for r in hit),
        "max_false_match_probability": max(probs) if probs else None,
        "n_stars_min": min(r["n_stars"] for r in rs),
        "n_stars_max": max(r["n_stars"] for r in rs),
        "errors": sum(1 for r in rs if r.get("error")),
        "t_median_ms": float(np.median(t)) if t.size else float("nan"),
    }


def summarize_false(records) -> list[dict]:
    """One row per (test, algorithm) and one per algorithm over all tests (``test`` None).

    ``fields``: random fields tried; ``identified``: fields some answer came
    back for (each a false identification), with ``identified_pct`` and its
    one-sided 95 % upper bound ``identified_upper95_pct``; ``identified_dense``:
    those among the dense fields; ``max_false_match_probability``: the largest
    reported false-match probability over the identified fields (None when no
    identified field reports one).
    """
    from startrack.app.evaluate.stats import algorithm_rank

    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault((r["test"], r["algorithm"]), []).append(r)
        groups.setdefault((None, r["algorithm"]), []).append(r)
    order = sorted(groups, key=lambda k: (k[0] is None, k[0] or 0, algorithm_rank(k[1])))
    return [_summary_row(t, a, groups[(t, a)]) for t, a in order]
