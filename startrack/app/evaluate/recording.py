"""An evaluation in rerun (``startrack evaluate --rerun`` / ``--rrd FILE.rrd``), with :mod:`startrack.app.viz`.

On the ``test`` sequence timeline (the test number), per level and algorithm:

* ``evaluate/<level>/<algorithm>/<metric>``: scalars of the summary rows of Table 3 (and the peers):
  the identification rate ``n_id_pct``, ``n_lt3_pct``, ``precision_pct``, ``recall_pct``, the attitude
  error median and 99th percentile (arcsec), ``t_avg_ms`` and ``wrong_ids``; Table 4's sweep on the
  ``assumed_sigma_arcsec`` timeline (``evaluate/<level>/table4/<algorithm>/...``);
* ``evaluate/<level>/test<N>/bars/<metric>``: a bar chart over the algorithms (two or more; in the order of
  ``evaluate/<level>/test<N>/summary``, a markdown table) and
  ``evaluate/<level>/test<N>/<algorithm>/attitude_error_histogram``: completed runs per bin of
  log10(attitude error / arcsec) (:data:`HISTOGRAM_EDGES_LOG10_ARCSEC`);
* ``evaluate/<level>/test<N>/run0/<algorithm>/{catalogue,observed,identified}``: the first run of the
  test identified again in this process (the same seeded frame as the records' run 0): the catalogue
  stars in view at the true attitude, the observations, and the identified ones (green: right HIP,
  red: wrong), with the rendered image at the image level (:func:`startrack.app.viz.log_sample_identification`).

rerun is imported only when a recording is on (:class:`startrack.app.viz.Viz`).
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from startrack.app import viz
from startrack.app.evaluate import state
from startrack.app.evaluate.records import run_rng
from startrack.app.evaluate.stats import algorithm_label
from startrack.app.truth import nearest_true_hip

TEST_TIMELINE = "test"
SIGMA_TIMELINE = "assumed_sigma_arcsec"

SCALAR_METRICS = (
    "n_id_pct",
    "n_lt3_pct",
    "precision_pct",
    "recall_pct",
    "attitude_error_median_arcsec",
    "attitude_error_p99_arcsec",
    "t_avg_ms",
    "wrong_ids",
)
"""Summary-row fields logged as scalars."""

BAR_METRICS = ("n_id_pct", "precision_pct", "attitude_error_median_arcsec", "attitude_error_p99_arcsec", "t_avg_ms")
"""Summary-row fields drawn as a bar chart over the algorithms of a test."""

HISTOGRAM_EDGES_LOG10_ARCSEC = np.linspace(-1.0, 6.0, 29)
"""Bin edges of the attitude-error histograms, log10(arcsec): 0.1″ to 10⁶″ (≈ 278°) in 0.25 steps; errors
outside go to the first or last bin."""


def _path(level: str, *parts) -> str:
    return "/".join(["evaluate", level, *[str(p).replace(":", "_") for p in parts]])


def _finite(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and math.isfinite(x)


def log_summary(v: viz.Viz, result) -> None:
    """Scalars, bar charts and histograms of an :class:`~startrack.app.evaluate.runs.EvalResult`."""
    if not v.enabled:
        return
    for row in result.summary:
        if row["table"] == "4":
            viz.set_sequence(v, SIGMA_TIMELINE, round(row["sigma_arcsec"]))
            base = _path(row["level"], "table4", row["algorithm"])
        else:
            viz.set_sequence(v, TEST_TIMELINE, row["test"])
            base = _path(row["level"], row["algorithm"])
        for key in SCALAR_METRICS:
            if _finite(row.get(key)):
                v.log_scalar(f"{base}/{key}", float(row[key]))
    by_test: dict = {}
    for row in result.summary:
        if row["table"] != "4":
            by_test.setdefault((row["level"], row["test"]), []).append(row)
    for (level, test), rows in sorted(by_test.items()):
        viz.set_sequence(v, TEST_TIMELINE, test)
        for key in BAR_METRICS if len(rows) > 1 else ():  # one bar is no chart (rerun warns of its shape)
            viz.log_bar_chart(v, _path(level, f"test{test}", "bars", key), [r[key] for r in rows])
        v.log_text(_path(level, f"test{test}", "summary"), summary_markdown(rows), markdown=True)
        for alg in [r["algorithm"] for r in rows]:
            counts = error_histogram(
                r["attitude_error_arcsec"]
                for r in result.records
                if r["level"] == level and r["test"] == test and r["algorithm"] == alg and r["table"] != "4"
            )
            viz.log_bar_chart(v, _path(level, f"test{test}", alg, "attitude_error_histogram"), counts)


def summary_markdown(rows) -> str:
    """The rows of one test as a markdown table, in the bar charts' order."""
    lines = [
        "| bar | algorithm | n_id % | n<3° % | precision % | error median ″ | error p99 ″ | t_avg ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        cells = [r[k] for k in BAR_METRICS[:1] + ("n_lt3_pct",) + BAR_METRICS[1:]]
        lines.append(f"| {i} | {algorithm_label(r['algorithm'])} | " + " | ".join(_cell(c) for c in cells) + " |")
    edges = HISTOGRAM_EDGES_LOG10_ARCSEC
    lines.append(
        f"\nAttitude-error histograms: bins of log10(error/arcsec) from {edges[0]:g} to {edges[-1]:g} "
        f"in steps of {edges[1] - edges[0]:g}."
    )
    return "\n".join(lines)


def _cell(x) -> str:
    return f"{x:.4g}" if _finite(x) else "–"


def error_histogram(errors_arcsec) -> np.ndarray:
    """Counts of the attitude errors (arcsec; None skipped) per bin of :data:`HISTOGRAM_EDGES_LOG10_ARCSEC`."""
    e = np.array([x for x in errors_arcsec if x is not None], float)
    e = e[np.isfinite(e)]
    edges = HISTOGRAM_EDGES_LOG10_ARCSEC
    lg = np.clip(np.log10(np.maximum(e, 1e-300)), edges[0], edges[-1])
    return np.histogram(lg, bins=edges)[0]


def log_samples(v: viz.Viz, cases, config) -> None:
    """The first run of every test, identified again here by every algorithm of Table 3 (see the module)."""
    if not v.enabled:
        return
    for case in cases:
        viz.set_sequence(v, TEST_TIMELINE, case.number)
        if "vectors" in config.levels:
            _vector_sample(v, case, config)
        if "images" in config.levels:
            _image_sample(v, case, config)


def _vector_sample(v: viz.Viz, case, config, run: int = 0) -> None:
    from startrack.attitude import random_attitudes
    from startrack.camera import stars_in_view
    from startrack.render.vectors import observe_scene_vectors

    parts = state.scene_parts(case.scene)
    rng = run_rng(config.seed, case.number, run)  # the draws of the records' run (records._vector_records)
    R_true = random_attitudes(rng, 1)[0]
    obs = observe_scene_vectors(
        case.scene, R_true, rng, catalog=parts["catalog"], nominal=parts["nominal"], actual=parts["actual"]
    )
    rows, _, cat_px = stars_in_view(parts["catalog"], R_true, parts["actual"])
    cat_hip = parts["catalog"].hip[rows]
    for alg in config.algorithms:
        solver = state.solver_for(case.scene, alg)
        n = min(len(obs), solver.config.max_stars)
        ident, _ = state.guarded(partial(state.identify_with, alg, solver, obs.vectors_cam[:n]), alg, n)
        hip = ident.hip if ident.ok else np.full(n, -1)
        prefix = _path("vectors", f"test{case.number}", f"run{run}", alg)
        viz.log_sample_identification(v, prefix, cat_px, cat_hip, obs.px[:n], hip, obs.hip[:n])
        v.log_text(f"{prefix}/status", _status(alg, ident))


def _image_sample(v: viz.Viz, case, config, run: int = 0) -> None:
    from startrack.attitude import random_attitudes
    from startrack.centroid import extract_centroids

    rng = run_rng(config.seed, case.number, run)  # the draws of the records' run (records._image_records)
    R_true = random_attitudes(rng, 1)[0]
    frame = state.renderer(case.scene).render(R_true, rng, frame_index=run)
    cents = extract_centroids(frame.image)
    order = np.argsort(-np.asarray(cents.flux, float), kind="stable")
    x, y, flux, sig = (np.asarray(a, float)[order] for a in (cents.x, cents.y, cents.flux, cents.sigma_px))
    stars = frame.truth["stars"]
    cat_px = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    cat_hip = np.array([s["hip"] for s in stars], np.int64)
    base = _path("images", f"test{case.number}", f"run{run}")
    v.log_image(f"{base}/image", frame.image)
    for alg in config.algorithms:
        solver = state.solver_for(case.scene, alg, extend=config.extend)
        res, error = state.guarded(partial(state.identify_pixels, alg, solver, x, y, flux, sig), alg, x.size)
        rx, ry, ident = (x, y, res) if error else res
        hip = ident.hip if ident.ok else np.full(rx.size, -1)
        q = np.column_stack([rx, ry])
        prefix = f"{base}/image/{alg.replace(':', '_')}"
        viz.log_sample_identification(v, prefix, cat_px, cat_hip, q, hip, nearest_true_hip(q, cat_px, cat_hip))
        v.log_text(f"{base}/{alg.replace(':', '_')}/status", _status(alg, ident))


def _status(alg: str, ident) -> str:
    label = algorithm_label(alg)
    if not ident.ok:
        return f"{label}: failed ({ident.reason or 'no answer'})"
    n = int(np.count_nonzero(np.asarray(ident.hip) >= 0))
    rms = ident.residual_rms_arcsec
    return f"{label}: identified {n} stars by {ident.method}, residual RMS {_cell(rms)} arcsec"


def log_evaluation(v: viz.Viz, result, cases, config) -> None:
    """Everything above: the summary of ``result`` and the sample frames of ``cases``."""
    log_summary(v, result)
    log_samples(v, cases, config)


__all__ = ["log_evaluation", "log_summary", "log_samples", "error_histogram", "summary_markdown"]
