"""The tracking test of ``startrack evaluate`` (issue 16): packaged sequence scenes, tracking against lost-in-space.

For each scene (default :data:`SEQUENCE_SCENES`: ``sequence/slow``, ``sequence/fast``,
``sequence/drifted``) and each run ``r``, one sequence is rendered
(:meth:`startrack.render.Renderer.render_index` of the scene with its ``[frames] seed``
replaced by :func:`sequence_seed` ``(seed, scene index, r)``, seeded like the Monte-Carlo
runs), centroided once per frame and fed to a :class:`startrack.app.tracker.Tracker` with
the frames' true times. Every frame the tracker tracked is identified again lost-in-space
(:meth:`Solver.identify_centroids`) from the same centroids, so the two times compare on the
same frames (``timings_ms["identify"]``, centroiding excluded).

Scored against the rendered truth: an identified centroid is correct when its true star
(:func:`startrack.app.truth.true_hip_of_centroids`: of the truth stars within :data:`MATCH_RADIUS_PX`,
a blend's brightest) has its HIP, wrong otherwise (another star, a false star or a hot pixel).
The rate estimated on a frame (from it and the identified frame before it) is compared with the
truth rate of that interval (``body_rate_deg_s`` of the frame): its error (deg/s, norm) and the
error per axis over its σ (an honest σ gives an RMS near 1).

Usage::

    from startrack.app.evaluate.tracking import run_tracking_evaluation, tracking_markdown
    summary = run_tracking_evaluation(runs=5, seed=0)
    print(tracking_markdown(summary))
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from startrack.app.solver import Solver, SolverConfig
from startrack.app.tracker import LOST_IN_SPACE, NONE, TRACK, Tracker
from startrack.app.truth import MATCH_RADIUS_PX, score_against_truth

SEQUENCE_SCENES = ("sequence/slow", "sequence/fast", "sequence/drifted")
"""The packaged sequence scenes the tracking test runs."""


def sequence_seed(seed: int, scene_index: int, run: int) -> int:
    """The ``[frames] seed`` of run ``run`` of scene ``scene_index`` (a 63-bit integer from all three)."""
    return int(
        np.random.SeedSequence([int(seed), int(scene_index), int(run)]).generate_state(2, np.uint64)[0] >> np.uint64(1)
    )


def score_frame(x_px, y_px, hip, truth: dict, radius_px: float = MATCH_RADIUS_PX) -> tuple[int, int]:
    """(correct, wrong) identified centroids of one frame against its truth (``stars``: hip, x, y px)."""
    sc = score_against_truth(x_px, y_px, hip, truth, radius_px)
    return sc["correct"], sc["wrong"]


def _frame_record(res, truth: dict, lis) -> dict:
    """One frame's record: mode, outcome, ids, times (ms) and the rate against the truth."""
    ok, bad = score_frame(res.x_px, res.y_px, res.identification.hip, truth) if res.ok else (0, 0)
    rec = {
        "mode": res.mode,
        "ok": bool(res.ok),
        "n_centroids": int(res.x_px.size),
        "n_correct": ok,
        "n_wrong": bad,
        "time_ms": float(res.timings_ms.get("identify", 0.0)),
        "lis_ok": None,
        "lis_time_ms": None,
        "lis_wrong": None,
        "rate_err_deg_s": None,
        "rate_z": None,
    }
    if lis is not None:
        lis_ok, lis_bad = score_frame(lis.x_px, lis.y_px, lis.identification.hip, truth) if lis.ok else (0, 0)
        rec.update(lis_ok=bool(lis.ok), lis_time_ms=float(lis.timings_ms.get("identify", 0.0)), lis_wrong=lis_bad)
    if res.rate_deg_s is not None and truth.get("body_rate_deg_s") is not None:
        err = np.asarray(res.rate_deg_s, float) - np.asarray(truth["body_rate_deg_s"], float)
        rec["rate_err_deg_s"] = float(np.linalg.norm(err))
        rec["rate_z"] = (err / np.maximum(np.asarray(res.rate_sigma_deg_s, float), 1e-12)).tolist()
    return rec


def run_sequence(scene, solver: Solver, catalog=None, acceptance: str = "prior") -> list[dict]:
    """Render ``scene``'s sequence (its ``[frames]`` count and seed), track it; one record per frame."""
    from startrack.centroid import extract_centroids
    from startrack.render import Renderer

    renderer = Renderer(scene, catalog)
    tracker = Tracker(solver, acceptance=acceptance)
    records = []
    for k in range(scene.frames.count):
        fr = renderer.render_index(k)
        cents = extract_centroids(fr.image)
        res = tracker.feed(
            cents.x, cents.y, cents.flux, time_s=fr.truth.get("time_s"), name=f"frame {k}", centroids=cents
        )
        lis = solver.identify_centroids(res.x_px, res.y_px, res.flux) if res.mode == TRACK else None
        records.append(_frame_record(res, fr.truth, lis))
    return records


def _median(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def summarize_scene(name: str, records: list[dict], n_runs: int) -> dict:
    """The summary row of one scene over its runs' frame records."""
    tracked = [r for r in records if r["mode"] == TRACK]
    lis = [r for r in records if r["mode"] == LOST_IN_SPACE]
    t_track, t_lis_same = _median(r["time_ms"] for r in tracked), _median(r["lis_time_ms"] for r in tracked)
    z = np.array([r["rate_z"] for r in records if r["rate_z"] is not None], float).reshape(-1, 3)
    return {
        "scene": name,
        "runs": int(n_runs),
        "frames": len(records),
        "identified": sum(r["ok"] for r in records),
        "tracked": sum(r["ok"] for r in tracked),
        "lost_in_space": sum(r["ok"] for r in lis),
        "no_stars": sum(r["mode"] == NONE for r in records),
        "failed": sum(not r["ok"] for r in records),
        "wrong_ids": sum(r["n_wrong"] for r in records),
        "correct_ids": sum(r["n_correct"] for r in records),
        "frames_with_wrong_ids": sum(r["n_wrong"] > 0 for r in records),
        "lis_on_tracked_identified": sum(bool(r["lis_ok"]) for r in tracked),
        "lis_on_tracked_wrong_ids": sum(r["lis_wrong"] or 0 for r in tracked),
        "track_time_ms_median": t_track,
        "lis_time_ms_median_on_tracked": t_lis_same,
        "lis_time_ms_median": _median(r["time_ms"] for r in lis),
        "track_over_lis": None if not t_track or not t_lis_same else t_track / t_lis_same,
        "rate_error_deg_s_median": _median(r["rate_err_deg_s"] for r in records),
        "rate_z_rms": float(np.sqrt(np.mean(z**2))) if z.size else None,
        "rate_estimates": int(z.shape[0]),
    }


def run_tracking_evaluation(
    scenes=SEQUENCE_SCENES,
    runs: int = 5,
    seed: int = 0,
    frames: int | None = None,
    solver_config: SolverConfig | None = None,
    acceptance: str = "prior",
    progress=None,
) -> dict:
    """Run the tracking test: ``runs`` sequences of each scene; the summary dict.

    Parameters
    ----------
    scenes : sequence of str or Scene
        Packaged sequence scene names (or paths, or loaded scenes) with a ``[sequence]`` section.
    runs : int
        Sequences per scene (>= 1).
    seed : int
        Run ``r`` of scene ``i`` renders with ``[frames] seed = sequence_seed(seed, i, r)``.
    frames : int or None
        Frames per sequence (default each scene's ``[frames] count``).
    solver_config : SolverConfig or None
        The identification settings (default ``SolverConfig()``, as ``startrack identify``).
    acceptance : str
        The tracker's false-match test of tracked frames (``prior`` or ``fit``).
    progress : callable or None
        Called with ``(scene name, run)`` after each sequence.

    Returns
    -------
    dict
        ``{"runs", "seed", "frames", "acceptance", "config", "seconds", "scenes": [row per scene]}``;
        each row as :func:`summarize_scene` (times in ms, rates in deg/s).
    """
    from startrack.scene import load_scene

    if int(runs) < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    config = solver_config or SolverConfig()
    t0 = time.perf_counter()
    rows = []
    for i, sc in enumerate(scenes):
        base = load_scene(sc) if isinstance(sc, str) else sc
        if not base.is_sequence:
            raise ValueError(f"{base.source}: the tracking test needs a scene with a [sequence] section")
        name = sc if isinstance(sc, str) else base.name
        solver = Solver(base.nominal_camera(), config)
        catalog = base.load_catalog(render=True)
        records = []
        for r in range(int(runs)):
            scene = base.with_frames(count=frames, seed=sequence_seed(seed, i, r))
            records += run_sequence(scene, solver, catalog, acceptance)
            if progress is not None:
                progress(name, r)
        rows.append(summarize_scene(name, records, int(runs)))
    return {
        "runs": int(runs),
        "seed": int(seed),
        "frames": frames,
        "acceptance": acceptance,
        "config": asdict(config),
        "seconds": time.perf_counter() - t0,
        "scenes": rows,
    }


def _cell(x, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def tracking_markdown(summary: dict) -> str:
    """The Markdown section of a :func:`run_tracking_evaluation` summary (a heading, prose and a table)."""
    out = [
        "## Tracking mode (sequences)",
        "",
        f"{summary['runs']} sequences per scene (seed {summary['seed']}), tracked with the previous attitude "
        f"and the estimated body rate (false-match test `{summary['acceptance']}`); every tracked frame is "
        'also identified lost-in-space from the same centroids. Times are `timings_ms["identify"]` medians '
        "(centroiding excluded); wrong ids are identified centroids whose true star (within "
        f"{MATCH_RADIUS_PX:g} px; of a blend, the brightest) has another HIP, or that are no star. The rate "
        "error is against the simulated rate of each interval; z RMS is the RMS of the per-axis error over its σ.",
        "",
        "| scene | frames | identified | tracked | lost-in-space | wrong ids | track ms | lost-in-space ms "
        "(same frames) | ratio | lost-in-space ms (acquisition) | rate error deg/s | rate z RMS |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["scenes"]:
        out.append(
            f"| {r['scene']} | {r['frames']} | {r['identified']} | {r['tracked']} | {r['lost_in_space']} | "
            f"{r['wrong_ids']} | {_cell(r['track_time_ms_median'], '{:.2f}')} | "
            f"{_cell(r['lis_time_ms_median_on_tracked'], '{:.2f}')} | {_cell(r['track_over_lis'], '{:.3f}')} | "
            f"{_cell(r['lis_time_ms_median'], '{:.1f}')} | {_cell(r['rate_error_deg_s_median'], '{:.4f}')} | "
            f"{_cell(r['rate_z_rms'], '{:.2f}')} |"
        )
    beat = [
        f"{r['scene']}: {r['tracked'] - r['lis_on_tracked_identified']}"
        for r in summary["scenes"]
        if r["tracked"] > r["lis_on_tracked_identified"]
    ]
    out += [
        "",
        "Frames tracked that lost-in-space did not identify: " + (", ".join(beat) if beat else "none") + ".",
        "",
    ]
    return "\n".join(out)


__all__ = [
    "SEQUENCE_SCENES",
    "run_tracking_evaluation",
    "tracking_markdown",
    "run_sequence",
    "score_frame",
    "sequence_seed",
    "summarize_scene",
]
