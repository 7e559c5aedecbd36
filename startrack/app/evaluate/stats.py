"""Statistics of an evaluation's records: one summary row per (level, table, test, algorithm, σ)."""

from __future__ import annotations

import numpy as np

from startrack.app.evaluate.config import (
    ALGORITHM_LABELS,
    ALGORITHMS,
    LIMIT_DEG,
    PAPER_SWEEP_TEST,
    PAPER_TABLE3,
    PAPER_TABLE4,
    PYRAMIDS,
)
from startrack.app.peers import PEER_LABELS, PEERS
from startrack.geometry import ARCSEC_PER_RAD

#: the paper's 3° limit in arcsec (records give attitude errors in arcsec)
LIMIT_ARCSEC = float(np.radians(LIMIT_DEG) * ARCSEC_PER_RAD)


def median_of(values) -> float:
    """Median of the values that are not None (NaN when there are none)."""
    v = np.array([x for x in values if x is not None], float)
    return float(np.median(v)) if v.size else float("nan")


def percentile_of(values, q: float) -> float:
    """``q``-th percentile of the values that are not None (NaN when there are none)."""
    v = np.array([x for x in values if x is not None], float)
    return float(np.percentile(v, q)) if v.size else float("nan")


def _bound_stats(ok: list) -> dict:
    """Medians and 99th percentiles over completed runs of the boresight error against the bound and the σ.

    See :mod:`startrack.app.evaluate.bounds` for the record fields (None where not available).
    """

    def col(k):
        return [r.get(k) for r in ok]

    return {
        "error_over_bound_median": median_of(col("boresight_error_over_bound")),
        "error_over_bound_p99": percentile_of(col("boresight_error_over_bound"), 99),
        "error_over_known_camera_bound_median": median_of(col("boresight_error_over_known_camera_bound")),
        "error_over_sigma_median": median_of(col("boresight_error_over_sigma")),
        "error_over_sigma_p99": percentile_of(col("boresight_error_over_sigma"), 99),
        "boresight_bound_median_arcsec": median_of(col("boresight_bound_arcsec")),
        "boresight_bound_known_camera_median_arcsec": median_of(col("boresight_bound_known_camera_arcsec")),
        "bound_sigma_median_px": median_of(col("bound_sigma_px")),
    }


def pct(a, b) -> float:
    """``100 a / b`` (NaN when b is 0)."""
    return 100.0 * a / b if b else float("nan")


def algorithm_rank(name: str) -> tuple:
    """Sort key of algorithm names: ours in :data:`ALGORITHMS` order, then the peers, then others by name."""
    order = list(ALGORITHMS) + ["peer:" + p for p in PEERS]
    return (order.index(name), "") if name in order else (len(order), name)


def algorithm_label(algorithm: str) -> str:
    """The report's name of an algorithm or of a peer (``"peer:<name>"``)."""
    return ALGORITHM_LABELS.get(algorithm) or PEER_LABELS.get(algorithm.removeprefix("peer:"), algorithm)


def timed_out(record) -> bool:
    """Whether a failed run ran out of a time budget (its outcome then depends on the machine's speed)."""
    return not record["ok"] and "budget" in record.get("reason", "")


def _paper_values(table: str, test: int, alg: str, sigma) -> dict | None:
    """The paper's (n_id %, n_<3° %, t_avg ms) for a summary row, or None where the paper has none."""
    paper = None
    key = "pyramid" if alg in PYRAMIDS else alg
    if table == "3" and test in PAPER_TABLE3 and key in PAPER_TABLE3[test]:
        paper = PAPER_TABLE3[test][key]
    elif table == "4" and sigma in PAPER_TABLE4 and test == PAPER_SWEEP_TEST and alg in PYRAMIDS:
        paper = PAPER_TABLE4[sigma]
    return None if paper is None else {"n_id_pct": paper[0], "n_lt3_pct": paper[1], "t_avg_ms": paper[2]}


def _row(key: tuple, rs: list, paper_tests=None) -> dict:
    level, table, test, alg, sigma = key
    n = len(rs)
    ok = [r for r in rs if r["ok"]]
    err = np.array([r["attitude_error_arcsec"] for r in ok if r["attitude_error_arcsec"] is not None], float)
    n_lt3 = int(np.count_nonzero(err < LIMIT_ARCSEC))
    ident = sum(r["n_identified"] for r in rs)
    corr = sum(r["n_correct"] for r in rs)
    true = sum(r["n_true"] for r in rs)
    t = np.array([r["time_ms"] for r in rs], float)
    t = t[np.isfinite(t)]
    return {
        "level": level,
        "table": table,
        "test": test,
        "algorithm": alg,
        "sigma_arcsec": sigma,
        "runs": n,
        "completed": len(ok),
        "n_id_pct": pct(len(ok), n),
        "n_lt3_pct": pct(n_lt3, len(ok)),
        "correct_pct": pct(n_lt3, n),
        "t_avg_ms": float(t.mean()) if t.size else float("nan"),
        "t_median_ms": float(np.median(t)) if t.size else float("nan"),
        "identified_stars": ident,
        "correct_stars": corr,
        "true_stars": true,
        "precision_pct": pct(corr, ident),
        "recall_pct": pct(corr, true),
        "wrong_ids": sum(r["n_wrong"] for r in rs),
        "runs_with_wrong": sum(1 for r in ok if r["n_wrong"] > 0),
        "errors": sum(1 for r in rs if r.get("error")),
        "time_budget_failures": sum(1 for r in rs if timed_out(r)),
        "answered_by": {m: sum(1 for r in ok if r["method"] == m) for m in sorted({r["method"] for r in ok})},
        "attitude_error_median_arcsec": float(np.median(err)) if err.size else float("nan"),
        "attitude_error_p99_arcsec": float(np.percentile(err, 99)) if err.size else float("nan"),
        "residual_rms_median_arcsec": median_of([r.get("residual_rms_arcsec") for r in ok]),
        **_bound_stats(ok),
        "paper": _paper_values(table, test, alg, sigma) if paper_tests is None or test in paper_tests else None,
    }


def summarize(records, paper_tests=None) -> list[dict]:
    """One row per (level, table, test, algorithm, σ) with the paper's metrics and ours.

    ``n_id_pct``: % of runs where the star-ID completed. ``n_lt3_pct``: % of
    completed runs with attitude error < 3°. ``t_avg_ms``: mean identification
    time over all runs (``t_median_ms`` too). ``precision_pct``: correct HIP /
    identified stars over all runs; ``recall_pct``: correct / true stars offered.
    ``wrong_ids``: stars given a wrong HIP (or a false star given one);
    ``runs_with_wrong``: completed runs with at least one. Attitude errors
    (arcsec) are over completed runs. For peers ``correct_pct`` is % of all runs
    solved with attitude error < 3°. ``error_over_bound_*``: the boresight error over the
    Cramér–Rao bound of the identified true stars (f, cx, cy and the rotation free; median and
    99th percentile over completed runs; ``error_over_known_camera_bound_median`` over the bound
    with the camera known), ``error_over_sigma_*``: over the answer's own 1σ (NaN for
    algorithms that give none), ``boresight_bound_median_arcsec`` (and ``..._known_camera_...``):
    the median bound (:mod:`startrack.app.evaluate.bounds`). ``paper``: the paper's values of
    the row, or None (also for a test not in ``paper_tests``, when given: a user's scene numbered 1
    is not the paper's Test 1).
    """
    groups: dict[tuple, list] = {}
    for r in records:
        groups.setdefault((r["level"], r["table"], r["test"], r["algorithm"], r["sigma_arcsec"]), []).append(r)
    order = sorted(groups, key=lambda k: (k[0], k[1], k[2], algorithm_rank(k[3]), -1.0 if k[4] is None else k[4]))
    return [_row(k, groups[k], paper_tests) for k in order]
