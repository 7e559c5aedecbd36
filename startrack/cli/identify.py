"""``startrack identify``: identify the stars of images (or centroid lists) and print the attitude.

Inputs are files, folders (their images, sorted by name) and glob patterns alike. Output: one text line a
frame, or with ``--json`` / ``--jsonl`` objects of format ``startrack.identify/1``
(docs/schema/identify-1.json).
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial
from pathlib import Path

from startrack.cli import (
    CliError,
    Progress,
    add_viz_options,
    expand_inputs,
    viz_from_args,
)
from startrack.cli.centroid_options import OptionError, add_centroid_tuning, centroid_tuning, check_centroid_tuning
from startrack.cli.identify_track import (  # noqa: F401 (re-exported: tracking mode lives there)
    TRACK_ACCEPTANCE_MODES,
    TRUTH_TIME_MAX_BYTES,
    _run_track,
    _track_jobs,
    add_track_options,
    file_time_s,
    frame_times_s,
    truth_time_s,
)
from startrack.cli.safety import check_output_folder, check_outputs, is_folder_output
from startrack.cli.solver_options import add_solver_options, solver_config
from startrack.cli.wcs_options import add_wcs_options, wcs_output_names, write_wcs_outputs
from startrack.limits import MAX_CENTROID_FILE_BYTES, MAX_CENTROIDS_PER_FRAME, format_bytes

EXIT_OK, EXIT_IO_ERROR, EXIT_USAGE, EXIT_NOT_IDENTIFIED = 0, 1, 2, 3
CENTROID_RANGE_FACTOR = 10.0
"""A centroid more than this many imager widths (heights) from the principal point is refused as not of
this camera."""

EPILOG = """\
exit status:
  0  every input was identified
  3  some inputs were not identified (each is still reported)
  1  an input could not be read or an output could not be written (reported; the other inputs are
     still processed)
  2  usage error (bad option, no camera model, an output that would overwrite an input)

per-frame outputs (--wcs, --plot): with one frame the path itself; with several OUT_<image stem>.wcs
(.png), or DIR/<image stem>.wcs (.png) when the path is a folder or ends in '/'. Two inputs with the same
stem (a/frame_0000.png, b/frame_0000.png) do not overwrite each other: the second gets its parent
folder's name (b_frame_0000.wcs), or else a counter (frame_0000_2.wcs).
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="identify stars in images and print the attitude",
        description="Centroid each image, identify its stars (Pyramid, then NDSIA when Pyramid "
        "fails: --method auto) and print the image centre's RA/Dec, the roll and the "
        "optical axis. Star ids are HIP numbers.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "images",
        nargs="*",
        metavar="IMAGE",
        help="PNG/TIFF (8/16-bit, mono or RGB) images, folders of images, or glob patterns",
    )
    p.add_argument(
        "--camera",
        metavar="CAM.cameramodel",
        help="nominal camera model (default: nominal.cameramodel beside the first input)",
    )
    p.add_argument(
        "--centroids",
        action="append",
        default=[],
        metavar="FILE.json",
        help="a centroid list instead of an image: JSON list of {x, y[, flux]} (or the output of "
        "`startrack centroid --json`); repeatable, glob patterns allowed",
    )
    add_solver_options(p, carry_camera=True)
    add_centroid_tuning(p, "centroiding (as in startrack centroid)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="print one JSON object per frame (a JSON list, at the end)")
    out.add_argument("--jsonl", action="store_true", help="print one JSON object per line, each as its frame finishes")
    add_wcs_options(p)
    p.add_argument(
        "--plot",
        metavar="FILE.png",
        help="draw each frame (image, detected centroids, identified stars with HIP labels, predicted "
        "catalogue stars) to a PNG (needs matplotlib); several frames: FILE_<stem>.png or a folder",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar and no per-frame messages on stderr")
    add_track_options(p)
    add_scheduler_options(p)
    add_viz_options(p)
    p.set_defaults(func=run)


def add_scheduler_options(p) -> None:
    """``--scheduler`` and ``--workers``: identify the images on a Dask cluster (docs/scale.md)."""
    g = p.add_argument_group("scale-out")
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="identify the images on a Dask cluster: tcp://HOST:PORT, or 'local' for a local cluster "
        "(needs the distributed extra; docs/scale.md); centroid files stay local",
    )
    g.add_argument(
        "--workers", type=int, default=2, metavar="N", help="worker processes of --scheduler local (default 2)"
    )


def read_centroid_file(path: Path):
    """(name, x, y, flux) lists from a centroid JSON file (a list of {x, y[, flux]} or centroid --json output).

    Raises ``ValueError`` for a file over ``startrack.limits.MAX_CENTROID_FILE_BYTES``, a frame of
    more than ``MAX_CENTROIDS_PER_FRAME`` centroids, invalid or too deeply nested JSON, and any
    other layout (nested or mixed lists, centroids that are not {x, y[, flux]} objects).
    """
    try:
        size = Path(path).stat().st_size
    except FileNotFoundError:
        raise FileNotFoundError(f"centroid file not found: {path}") from None
    if size > MAX_CENTROID_FILE_BYTES:
        raise ValueError(
            f"{path}: centroid file of {format_bytes(size)} is over the limit of "
            f"{format_bytes(MAX_CENTROID_FILE_BYTES)} (startrack.limits.MAX_CENTROID_FILE_BYTES)"
        )
    layout = "expected a JSON list of {x, y[, flux]} objects, or the output of `startrack centroid --json`"
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply: {layout}") from None
    if isinstance(data, dict) and "stars" in data:
        data = [data]
    if isinstance(data, list) and data and isinstance(data[0], dict) and "stars" in data[0]:
        if not all(isinstance(d, dict) and isinstance(d.get("stars"), list) for d in data):
            raise ValueError(f"{path}: every frame must be an object with a 'stars' list: {layout}")
        items = [(str(d.get("image", path)), d["stars"]) for d in data]
    elif isinstance(data, list):
        items = [(str(path), data)]
    else:
        raise ValueError(f"{path}: {layout}")
    return [_centroid_arrays(path, name, stars, layout) for name, stars in items]


def _centroid_arrays(path: Path, name: str, stars: list, layout: str):
    """(name, x, y, flux) of one frame's list of centroid objects (``ValueError`` naming ``path`` if bad)."""
    import numpy as np

    if len(stars) > MAX_CENTROIDS_PER_FRAME:
        raise ValueError(
            f"{path}: frame {name} lists {len(stars)} centroids, over the limit of "
            f"{MAX_CENTROIDS_PER_FRAME} a frame (startrack.limits.MAX_CENTROIDS_PER_FRAME)"
        )
    if not all(isinstance(s, dict) for s in stars):
        raise ValueError(
            f"{path}: every centroid must be an object {{x, y[, flux]}} (found a "
            f"{type(next(s for s in stars if not isinstance(s, dict))).__name__}): {layout}"
        )
    try:
        x = np.array([float(s["x"]) for s in stars])
        y = np.array([float(s["y"]) for s in stars])
        f = np.array([float(s.get("flux", 1.0)) for s in stars])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: every centroid needs numeric 'x' and 'y' (and optional 'flux'): {exc}") from None
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError(f"{path}: centroid coordinates must be finite")
    return name, x, y, f


def find_camera(args) -> Path:
    if args.camera:
        return Path(args.camera)
    first = (args.images or args.centroids or [None])[0]
    if first is not None:
        cand = Path(first).parent / "nominal.cameramodel"
        if cand.is_file():
            return cand
    raise CliError(
        "no camera model: give --camera CAM.cameramodel (or run on a simulate folder, which has nominal.cameramodel)"
    )


def check_centroid_range(name: str, x, y, camera, factor: float = CENTROID_RANGE_FACTOR) -> None:
    """``ValueError`` unless every centroid is finite and within ``factor`` imager sizes of the principal point.

    Parameters
    ----------
    name : str
        The frame, for the message.
    x, y : (N,) arrays
        Centroids (px).
    camera : Camera
        The camera the centroids are of (its imager size and principal point, px).
    """
    import numpy as np

    x, y = np.asarray(x, float), np.asarray(y, float)
    w, h = camera.size_px
    with np.errstate(invalid="ignore", over="ignore"):
        good = (
            np.isfinite(x)
            & np.isfinite(y)
            & (np.abs(x - camera.cx_px) <= factor * w)
            & (np.abs(y - camera.cy_px) <= factor * h)
        )
    if not good.all():
        i = int(np.argmin(good))
        raise ValueError(
            f"{name}: centroid {i} at ({x[i]:g}, {y[i]:g}) px is not finite or more than {factor:g}x "
            f"the imager size ({w}x{h} px) from the principal point: not a centroid of this camera"
        )


def summary_line(d: dict) -> str:
    """One text line of a frame: the image centre's RA/Dec and the roll, then the optical axis separately."""
    if d["status"] == "identified":
        a = d["attitude"]
        return (
            f"{d['image']}: identified {d['n_identified']}/{len(d['stars'])} stars by {d['method']}, "
            f"centre RA {a['center_ra_deg']:.4f} Dec {a['center_dec_deg']:+.4f} deg, roll {a['roll_deg']:.3f} "
            f"deg (optical axis RA {a['ra_deg']:.4f} Dec {a['dec_deg']:+.4f}), "
            f'residual {d["residual_rms_arcsec"]:.1f}", {d["timings_ms"]["total"]:.1f} ms'
        )
    return f"{d['image']}: failed ({d['reason']}), {len(d['stars'])} centroids"


class OutputNames:
    """Per-frame output paths (``--wcs``, ``--plot``) that never name an input or an earlier output of the run.

    ``OUT`` a folder (or ending in ``/``): ``OUT/<stem><suffix>``; else ``OUT`` for one frame and
    ``OUT_<stem><suffix>`` for several. A path already taken becomes ``<parent folder>_<stem>``, then
    ``<stem>_2``, ``<stem>_3``...
    """

    def __init__(self, out, suffix: str, taken: set):
        self.out, self.suffix, self.taken = str(out), suffix, taken

    def _candidate(self, stem: str, several: bool) -> Path:
        out = Path(self.out)
        if is_folder_output(self.out):
            return out / f"{stem}{self.suffix}"
        if not several:
            return out
        return out.with_name(f"{out.stem}_{stem}{out.suffix or self.suffix}")

    def path_for(self, image_name: str, several: bool) -> Path:
        """The output path of frame ``image_name`` (reserved: the next call gives another)."""
        src = Path(str(image_name))
        stem = src.stem or "frame"
        cands = [self._candidate(stem, several)]
        if src.parent.name:
            cands.append(self._candidate(f"{src.parent.name}_{stem}", True))
        cands += (self._candidate(f"{stem}_{k}", True) for k in range(2, 10_000))
        for c in cands:
            r = c.resolve()
            if r not in self.taken:
                self.taken.add(r)
                return c
        raise CliError(f"no free output name for {image_name} under {self.out}")


def _ascii_name(res):
    """``res`` with its name escaped to ASCII (FITS headers hold ASCII only)."""
    import dataclasses

    name = str(res.name)
    if name.isascii():
        return res
    return dataclasses.replace(res, name=name.encode("ascii", "backslashreplace").decode("ascii"))


class _Run:
    """One ``identify`` run: the solver, the outputs and the counts behind the exit status."""

    def __init__(self, args, solver, rec):
        import dataclasses

        self.args, self.solver, self.rec = args, solver, rec
        self.config = dataclasses.asdict(solver.config)
        self.results, self.n_frames, self.io_errors, self.unidentified = [], 0, 0, 0
        taken = {Path(p).resolve() for p in [*args.images, *args.centroids]}
        self.wcs_names = wcs_output_names(args, taken, len(args.images) + len(args.centroids) > 1)
        self.plot_names = OutputNames(args.plot, ".png", taken) if args.plot else None

    def error(self, progress: Progress, msg: str) -> None:
        self.io_errors += 1
        progress.print(f"startrack identify: error: {msg}", file=sys.stderr)

    def frames_of(self, kind: str, path, loaded=None):
        """The :class:`FrameResult` of one input (several for a centroid file of several frames; a frame whose
        centroids are out of range is its ``ValueError`` instead); ``loaded``: the image already read
        (:meth:`~startrack.app.solver.Solver.read_frame`)."""
        if kind == "image":
            keep = self.rec.enabled or bool(self.args.plot)
            frame = path if loaded is None else loaded
            return [self.solver.identify_image(frame, keep_image=keep, **centroid_tuning(self.args))]
        frames = []
        for name, x, y, f in read_centroid_file(Path(path)):
            try:
                check_centroid_range(name, x, y, self.solver.camera)
            except ValueError as exc:  # this frame only: the file's other frames are still identified
                frames.append(exc)
                continue
            frames.append(self.solver.identify_centroids(x, y, f, name=name))
        return frames

    def report(self, progress: Progress, res, several: bool) -> None:
        """Print, write and log one frame."""
        from startrack.app.output import frame_result_to_dict

        d = frame_result_to_dict(res, self.config)
        self.n_frames += 1
        self.unidentified += not res.ok
        if self.args.jsonl:
            progress.print(json.dumps(d, allow_nan=False))
        elif self.args.json:
            self.results.append(d)
        else:
            progress.print(summary_line(d))
        if self.rec.enabled:
            from startrack.app import viz

            viz.log_identification(self.rec, self.n_frames - 1, res)
        write_wcs_outputs(
            self.args, res, self.wcs_names, lambda *job: self._write(progress, *job, res), several, _write_wcs
        )
        if self.plot_names is not None:
            self._write(progress, "plot", self.plot_names.path_for(res.name, several), _write_plot, res)
        res.image = None

    def _write(self, progress: Progress, what: str, out: Path, writer, res) -> None:
        try:
            writer(out, res)
        except (OSError, ValueError) as exc:
            self.error(progress, f"{res.name}: could not write the {what} {out}: {exc}")
            return
        progress.info(f"wrote {out}")


def _write_wcs(out: Path, res) -> None:
    from startrack import wcs as wcsmod

    wcsmod.write_frame_wcs(out, _ascii_name(res))


def _write_plot(out: Path, res) -> None:
    from startrack.app.plot import plot_frame

    plot_frame(res, out)


def _prepare(args) -> list[tuple[str, str]]:
    """Expand the inputs, check the outputs and optional libraries before any frame is processed; the jobs."""
    try:
        check_centroid_tuning(args)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    args.images = expand_inputs(args.images)
    args.centroids = expand_inputs(args.centroids, suffixes=(".json",), what="centroid JSON")
    if not args.images and not args.centroids:
        raise CliError("give at least one IMAGE or --centroids FILE.json")
    inputs = [*args.images, *args.centroids, args.camera]
    several = len(args.images) + len(args.centroids) > 1
    singles = [o for o in (args.wcs, args.plot) if o and not is_folder_output(o) and not several]
    check_outputs(inputs, [args.rrd, *singles])
    if args.wcs:
        try:
            from startrack import wcs as wcsmod

            wcsmod.require_astropy()
        except ImportError as exc:
            raise CliError(str(exc)) from None
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CliError("--plot needs matplotlib (pip install matplotlib)") from None
    for out in (args.wcs, args.plot, args.rrd):
        if out:
            check_output_folder(out)
    return [("image", p) for p in args.images] + [("centroids", p) for p in args.centroids]


def run(args) -> int:
    """Identify every input; the exit status of the epilog (0, 3 or 1)."""
    from startrack.app.prefetch import Prefetcher
    from startrack.app.solver import Solver
    from startrack.camera import Camera

    jobs = _prepare(args)
    if args.track and args.scheduler:
        raise CliError("--track follows one sequence in order; it cannot be used with --scheduler")
    if args.track:
        jobs = _track_jobs(args, jobs)
    camera = Camera.read(find_camera(args))
    solver = Solver(camera, solver_config(args))
    rec = viz_from_args(args, "startrack identify") if args.rerun or args.rrd or args.track else NO_RECORDING
    state = _Run(args, solver, rec)
    with Progress(len(jobs), args.quiet, "identify") as progress:
        if args.track:
            _run_track(state, progress, jobs)
        elif args.scheduler:
            jobs = _run_distributed(state, progress, jobs, find_camera(args))
        ahead = 1 if len(jobs) > 1 else 0  # read the next image while this one is identified
        with Prefetcher([] if args.track else jobs, partial(_read_job, solver), ahead=ahead) as reads:
            for _ in [] if args.track else jobs:
                (kind, path), loaded = reads.next()
                try:
                    if isinstance(loaded, Exception):
                        raise loaded
                    frames = state.frames_of(kind, path, loaded)
                except (OSError, ValueError) as exc:
                    state.error(progress, str(exc) if str(path) in str(exc) else f"{path}: {exc}")
                    progress.update()
                    continue
                for res in frames:
                    if isinstance(res, Exception):
                        state.error(progress, f"{path}: {res}")
                    else:
                        state.report(progress, res, several=len(jobs) > 1 or len(frames) > 1)
                progress.update()
    if args.json:
        sys.stdout.write(json.dumps(state.results, indent=1, allow_nan=False) + "\n")
        sys.stdout.flush()
    rec.close()
    if state.io_errors:
        return EXIT_IO_ERROR
    return EXIT_NOT_IDENTIFIED if state.unidentified else EXIT_OK


def _read_job(solver, job):
    """The image of an image job read (:meth:`~startrack.app.solver.Solver.read_frame`), or the read's
    ``OSError``/``ValueError``; None for a centroid file (read when it is identified). Runs in the
    prefetch thread (:mod:`startrack.app.prefetch`)."""
    kind, path = job
    if kind != "image":
        return None
    try:
        return solver.read_frame(path)
    except (OSError, ValueError) as exc:
        return exc


class _NoRecording:
    """What ``--rerun``/``--rrd`` give when neither is given (a disabled recording), without importing the
    viewer's module (``startrack.app.viz``)."""

    enabled = False

    def close(self) -> None:
        pass


NO_RECORDING = _NoRecording()


def _run_distributed(state, progress, jobs, camera_path) -> list:
    """Identify the image jobs on the Dask cluster of ``--scheduler`` (in order); the jobs left to run here."""
    from startrack.app.distributed import (
        DaskUnavailable,
        SchedulerError,
        check_address,
        dask_client,
        identify_map_distributed,
    )

    if state.args.workers < 1:
        raise CliError(f"--workers must be >= 1, got {state.args.workers}")
    images = [p for k, p in jobs if k == "image"]
    try:
        with dask_client(check_address(state.args.scheduler), state.args.workers) as client:
            results = identify_map_distributed(client, camera_path, state.solver.config)(images)
            for path, res in zip(images, results):
                if isinstance(res, Exception):
                    state.error(progress, f"{path}: {res}")
                else:
                    state.report(progress, res, several=len(jobs) > 1)
                progress.update()
    except (SchedulerError, DaskUnavailable) as exc:
        raise CliError(str(exc)) from None
    return [j for j in jobs if j[0] != "image"]
