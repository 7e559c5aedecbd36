"""Tracking mode of ``startrack identify`` (``--track``): its options, the frame times and the track loop.

The options are parsed here without heavy imports; the loop feeds every frame to one
:class:`startrack.app.tracker.Tracker` (docs/architecture.md) and reports each through the identify run
of :mod:`startrack.cli.identify`.
"""

from __future__ import annotations

import json
from pathlib import Path

from startrack.cli import CliError
from startrack.limits import MAX_CENTROID_FILE_BYTES

TRACK_ACCEPTANCE_MODES = ("prior", "fit")
"""``--track-acceptance`` choices: startrack.app.tracker.ACCEPTANCE_MODES (not imported: the parser stays light)."""


def add_track_options(p) -> None:
    """``--track`` and its options (tracking mode: startrack.app.tracker; imports nothing heavy)."""
    g = p.add_argument_group("tracking mode (--track)")
    g.add_argument(
        "--track",
        action="store_true",
        help="the inputs are one sequence, in name order: identify the first frame (and any frame "
        "after lock was lost) lost-in-space, then each frame from the previous attitude and "
        "the estimated body rate. Frame times: FITS DATE-OBS or EXIF, else the simulate truth "
        "JSON beside a frame (time_s), else --dt; without any, a constant unknown interval "
        "(the rate is per frame). Adds a 'tracking' block to the JSON",
    )
    g.add_argument("--dt", type=float, metavar="SECONDS", help="frame interval, s (overrides the frames' own times)")
    g.add_argument(
        "--window-floor-px",
        type=float,
        default=2.0,
        metavar="PX",
        help="added to every tracking window, px (default 2)",
    )
    g.add_argument(
        "--max-window-px", type=float, default=30.0, metavar="PX", help="largest tracking window, px (default 30)"
    )
    g.add_argument(
        "--track-acceptance",
        choices=TRACK_ACCEPTANCE_MODES,
        default="prior",
        help="false-match test of tracked frames: 'prior' (at the predicted attitude, no free "
        "match: identifies frames of 3 stars) or 'fit' (as lost-in-space); default prior",
    )


TRUTH_TIME_MAX_BYTES = MAX_CENTROID_FILE_BYTES
"""A truth JSON beside a frame larger than this is not read for its ``time_s``."""


def _track_jobs(args, jobs):
    """Check the tracking options; the jobs with the images in name order (centroid files after, as given)."""
    for key, v in (
        ("--dt", args.dt),
        ("--window-floor-px", args.window_floor_px),
        ("--max-window-px", args.max_window_px),
    ):
        if v is not None and not (v > 0 and v < float("inf")):
            raise CliError(f"{key} {v:g} is not allowed: expected a number > 0")
    if args.max_window_px < args.window_floor_px:
        raise CliError(
            f"--max-window-px {args.max_window_px:g} is smaller than --window-floor-px {args.window_floor_px:g}"
        )
    images = sorted((p for k, p in jobs if k == "image"), key=lambda p: (Path(p).name, str(p)))
    return [("image", p) for p in images] + [j for j in jobs if j[0] != "image"]


def truth_time_s(path) -> float | None:
    """``time_s`` of the simulate truth JSON beside an image (``frame_NNNN.json``), or None."""
    cand = Path(path).with_suffix(".json")
    try:
        if not cand.is_file() or cand.stat().st_size > TRUTH_TIME_MAX_BYTES:
            return None
        data = json.loads(cand.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    t = data.get("time_s") if isinstance(data, dict) else None
    return float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) and abs(t) < float("inf") else None


def file_time_s(path) -> float | None:
    """The image's own time (FITS DATE-OBS, EXIF) as POSIX seconds, or None (also for a bad or missing file)."""
    from startrack.aberration import parse_obstime
    from startrack.imageio import read_image_time

    try:
        text = read_image_time(path)
        return None if text is None else parse_obstime(text).timestamp()
    except (OSError, ValueError):
        return None


def frame_times_s(paths) -> tuple[list, str]:
    """Times (s) of the frames ``paths`` in order, and where they came from (or why none are used).

    The images' own times (seconds after the first), else the truth JSONs' ``time_s``; all None when
    neither source gives every frame a time, or when the times do not increase frame to frame.
    """
    none = [None] * len(paths)
    if not paths:
        return none, "no images"
    for source, get in (("image times (DATE-OBS/EXIF)", file_time_s), ("truth JSON time_s", truth_time_s)):
        times = [get(p) for p in paths]
        if any(t is None for t in times):
            continue
        if source.startswith("image"):
            times = [t - times[0] for t in times]
        bad = [i for i in range(1, len(times)) if not times[i] > times[i - 1]]
        if bad:
            i = bad[0]
            return none, (
                f"{source} do not increase in name order ({Path(paths[i - 1]).name} at {times[i - 1]:g} s, "
                f"{Path(paths[i]).name} at {times[i]:g} s): not used"
            )
        return times, source
    return none, "no frame times"


def _run_track(state, progress, jobs) -> None:
    """Feed every job to one :class:`~startrack.app.tracker.Tracker` and report each frame."""
    from startrack.app import viz
    from startrack.app.tracker import Tracker

    args = state.args
    tracker = Tracker(
        state.solver,
        dt_s=args.dt,
        window_floor_px=args.window_floor_px,
        max_window_px=args.max_window_px,
        acceptance=args.track_acceptance,
    )
    images = [p for k, p in jobs if k == "image"]
    times, source = ([None] * len(images), "--dt") if args.dt is not None else frame_times_s(images)
    if args.dt is None:
        progress.info(
            f"tracking: frame times from {source}"
            if times and times[0] is not None
            else f"tracking: {source}; the interval is taken as constant and the rate is per frame"
        )
    time_of = dict(zip(images, times))
    for kind, path in jobs:
        try:
            frames = _track_frames(state, tracker, kind, path, time_of.get(path))
        except (OSError, ValueError) as exc:
            state.error(progress, str(exc) if str(path) in str(exc) else f"{path}: {exc}")
            tracker.feed([], [])  # the stream goes on: the next frame is one later, lost-in-space
            progress.update()
            continue
        for res in frames:
            if isinstance(res, Exception):
                state.error(progress, f"{path}: {res}")
                continue
            state.report(progress, res, several=len(jobs) > 1 or len(frames) > 1)
            viz.log_tracking(state.rec, state.n_frames - 1, res)
        progress.update()


def _track_frames(state, tracker, kind: str, path: str, time_s):
    """The tracked results of one input (an image, or every frame of a centroid file; errors in place)."""
    from startrack.cli.identify import check_centroid_range, read_centroid_file  # not at the top: identify imports this

    if kind == "image":
        res = tracker.feed_image(path, time_s=time_s)
        if state.rec.enabled or state.args.plot:
            from startrack.imageio import read_image

            res.image = read_image(path)
        return [res]
    frames = []
    for name, x, y, f in read_centroid_file(Path(path)):
        try:
            check_centroid_range(name, x, y, state.solver.camera)
        except ValueError as exc:
            frames.append(exc)
            tracker.feed([], [])  # the frame counts in the stream: the next one is not predicted across it
            continue
        frames.append(tracker.feed(x, y, f, name=name))
    return frames
