"""Monte-Carlo evaluation: the paper's Tables 3 and 4 and Figures 1–16, our metrics, peers side by side.

One *run* of a test is one random attitude and one simulated frame, seeded by
``numpy.random.default_rng([seed, test, run])``: the attitude is the first draw
(:func:`startrack.attitude.random_attitudes`), so the vector level and the image
level see the same sky in run ``(test, run)``. Then

* vector level (the paper's own method, Eq. 2–3): the scene's catalogue stars
  in view, perturbed by the centroid error, imaged by the actual camera and read
  back through the nominal one, plus U[0, max_count] false stars
  (:func:`startrack.render.vectors.observe_scene_vectors`);
* image level: the frame is rendered (:class:`startrack.render.Renderer`),
  centroided once (:func:`startrack.centroid.extract_centroids`) and every
  algorithm, and every installed peer (:mod:`startrack.app.peers`), gets the
  same centroids.

Algorithms (:data:`ALGORITHMS`): ``pyramid`` (strict Pyramid, this project's
post-fit checks), ``pyramid-paper`` (Pyramid with the paper's checks only: no
post-fit residual, focal-scale or presence checks, four stars suffice),
``ndsia`` (NDSIA with the paper's rule, no in-frame camera fit) and ``auto``
(Pyramid, then NDSIA, then the in-frame camera fit and Pyramid again: the
improved chain). Each uses the scene's assumed σ (``[identify]``) for its range
searches (ε = 3σ).

Metrics per (level, test, algorithm), see :func:`summarize`:

* the paper's: ``n_id_pct`` (runs where the star-ID completed), ``n_lt3_pct``
  (completed runs whose attitude error is below 3°), ``t_avg_ms`` (mean
  identification time over all runs; centroiding excluded);
* ours: per-star ``precision`` (correct HIP / identified) and ``recall``
  (correct / true stars offered), wrong identifications (stars and runs), the
  attitude error of completed runs in arcsec (median, 99th percentile), and the
  boresight error over the Cramér–Rao bound of the identified true stars (camera
  free and known) and over the answer's own stated σ
  (:mod:`~startrack.app.evaluate.bounds`; the peers too, against the bound).

Table 4 re-runs Pyramid on the sweep test's frames (Test 6) with its assumed σ
set to 10–40″ while the true centroid noise stays the scene's. With
``EvalConfig.false_fields`` > 0, random fields test how often each algorithm
answers where no answer exists (:mod:`startrack.app.evaluate.falsematch`).

Results depend only on the seed (not on the number of worker processes);
timings of course vary. Databases are built once per process and shared
between the solvers of scenes with the same catalogue and nominal camera.

Modules: :mod:`~startrack.app.evaluate.config` (what to run),
:mod:`~startrack.app.evaluate.state` (per-process solvers),
:mod:`~startrack.app.evaluate.records` (one run's records),
:mod:`~startrack.app.evaluate.runs` (chunks, the process pool, Dask),
:mod:`~startrack.app.evaluate.chunks` (resumable chunk files),
:mod:`~startrack.app.evaluate.tracking` (the tracking sequences),
:mod:`~startrack.app.evaluate.falsematch` (random fields),
:mod:`~startrack.app.evaluate.bounds` (error against the Cramér–Rao bound),
:mod:`~startrack.app.evaluate.stats` (summaries),
:mod:`~startrack.app.evaluate.report` (Markdown and JSON; sections in ``report_sections``, formats in
``report_format``),
:mod:`~startrack.app.evaluate.figures` (histograms, matplotlib).
"""

from __future__ import annotations

from startrack.app.evaluate.config import (
    ALGORITHMS,
    DEFAULT_ALGORITHMS,
    LEVELS,
    PAPER_PYRAMID_CHECKS,
    PAPER_TABLE3,
    PAPER_TABLE4,
    PYRAMIDS,
    SWEEP_SIGMAS_ARCSEC,
    EvalConfig,
    TestCase,
    discover_tests,
    parse_tests,
)
from startrack.app.evaluate.falsematch import field_rng, random_field, summarize_false
from startrack.app.evaluate.figures import figure_name, plot_histogram, write_figures
from startrack.app.evaluate.report import code_version, machine_description, results_markdown, write_report
from startrack.app.evaluate.runs import EvalResult, evaluate, run_one, run_rng
from startrack.app.evaluate.state import identify_with, solver_for
from startrack.app.evaluate.stats import summarize
from startrack.app.peers import PEER_LABELS, PEERS, available_peers

__all__ = [
    "EvalConfig",
    "EvalResult",
    "TestCase",
    "ALGORITHMS",
    "DEFAULT_ALGORITHMS",
    "PAPER_PYRAMID_CHECKS",
    "LEVELS",
    "PEERS",
    "PEER_LABELS",
    "PAPER_TABLE3",
    "PAPER_TABLE4",
    "PYRAMIDS",
    "SWEEP_SIGMAS_ARCSEC",
    "identify_with",
    "code_version",
    "discover_tests",
    "parse_tests",
    "evaluate",
    "run_one",
    "run_rng",
    "summarize",
    "summarize_false",
    "field_rng",
    "random_field",
    "available_peers",
    "machine_description",
    "results_markdown",
    "write_report",
    "write_figures",
    "plot_histogram",
    "figure_name",
    "solver_for",
]
