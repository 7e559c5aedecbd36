"""Calibrate a folder: identify every frame with the nominal camera, fit the camera, re-identify.

The lens model is chosen by cross-validation unless one is named (``model="auto"``,
:mod:`startrack.calibrate.selection`); terms the stars determine weakly are fitted with priors, with
a warning. The camera (with its σ table and mrcal's valid-intrinsics region) is written only when
the joint estimate is determined *and* the frames are consistent with one camera
(:mod:`startrack.calibrate.consistency`: per-frame fits that agree within their σ, joint residuals
near the frames' own). The report, with the residual map (and its PNG), is always written.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from startrack.app.solver import Solver, SolverConfig
from startrack.camera import Camera

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".fits", ".fit", ".fts", ".jpg", ".jpeg")
REPORT_NAME = "report.json"


def list_images(folder) -> list[Path]:
    """Image files of a folder (sorted by name; hidden files and a calibration's residual maps skipped).

    A residual map is ``STEM_residuals.png`` beside its report ``STEM.json`` (a previous calibrate run of
    this folder wrote them there): it is no frame.
    """
    folder = Path(folder)
    return sorted(
        p
        for p in folder.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and not _is_residual_map(p)
    )


def _is_residual_map(path: Path) -> bool:
    name = path.name
    return name.endswith("_residuals.png") and path.with_name(name[: -len("_residuals.png")] + ".json").is_file()


def default_report_path(output) -> Path:
    """Where the report goes when no path is given: ``report.json`` beside the output camera."""
    return Path(output).with_name(REPORT_NAME)


def _camera_line(label: str, cam: Camera, sig: dict | None = None) -> str:
    s = sig or {}

    def pm(k):
        return f" ± {s[k]:.3g}" if s.get(k) else ""

    fx, fy = cam.intrinsics[:2]
    focal = (
        f"f = {cam.focal_length_px:10.3f}{pm('f')} px"
        if fx == fy
        else f"fx = {fx:10.3f}{pm('fx')}, fy = {fy:10.3f}{pm('fy')} px"
    )
    return f"{label:<11} {focal}   cx = {cam.cx_px:8.3f}{pm('cx')}   cy = {cam.cy_px:8.3f}{pm('cy')}" + (
        f"   dist = {np.round(cam.distortion, 6).tolist()}" if cam.distortion.size else ""
    )


def calibrate_folder(
    folder,
    camera_path,
    output,
    *,
    model: str = "auto",
    fit_fxfy_separately: bool = False,
    config: SolverConfig | None = None,
    report_path=None,
    viz=None,
    progress: bool = True,
    centroid_frames=None,
    consistency_alpha: float = 1e-3,
    max_birge_ratio: float = 4.0,
    max_residual_ratio: float = 3.0,
    fit: str = "all",
    fix_principal_point: bool = False,
    oa_uncertainty_px: float | None = None,
    priors: bool = True,
    residual_png: bool = True,
    identify_map=None,
    centroid_options: dict | None = None,
    force: bool = False,
    rms_tolerance: float = 0.05,
) -> dict:
    """Centroid and identify every image of ``folder``, calibrate, check, write ``output``, re-identify.

    Parameters
    ----------
    folder, camera_path, output : path
        Frames, nominal camera, calibrated camera to write.
    model, fit_fxfy_separately : str, bool
        Lens model (``"auto"``: chosen by :func:`startrack.calibrate.selection.select_model` among pinhole,
        opencv4, opencv5 and opencv8, the comparison table in ``report["model_selection"]``) and
        focal-length parameterisation of the joint fit.
    fit : {"all", "f"}
        ``"f"``: fit the focal length only (principal point and distortion kept at the nominal camera's;
        ``model="auto"`` then means the nominal camera's lens model): for narrow fields.
    fix_principal_point : bool
        Keep the principal point at the nominal one.
    oa_uncertainty_px : float, optional
        1σ (px) of the prior on the principal point used when the stars determine it weakly (default
        3 % of half the imager width); distortion terms get :data:`startrack.calibrate.solver.DISTORTION_PRIOR_SIGMA`.
    priors : bool
        Fit weakly determined terms with those priors (and warn) instead of refusing to write the camera.
    residual_png : bool
        Draw the residual map (``report["residual_map"]``) as ``STEM_residuals.png`` beside the report.
    centroid_options : dict, optional
        Keywords of :func:`startrack.centroid.extract_centroids` for every image (frames identified
        through ``identify_map`` use the defaults).
    identify_map : callable, optional
        ``identify_map(image_paths)`` yields, in order, each image's FrameResult or the exception
        that stopped it (e.g. :func:`startrack.app.distributed.identify_map_distributed`: the
        identification on a Dask cluster, the fit here); centroid frames stay local.
    config : SolverConfig, optional
        Identification settings (default ``SolverConfig()``); the re-identification with the
        calibrated camera uses Pyramid with the same σ and catalogue.
    report_path : path, optional
        JSON report (default ``report.json`` beside ``output``); always written.
    centroid_frames : list of (name, x_px, y_px, flux), optional
        Centroids of each frame (e.g. read by ``startrack.cli.identify.read_centroid_file``), used
        instead of the images of ``folder`` (which then only gives the truth camera, if any).
    consistency_alpha, max_birge_ratio, max_residual_ratio : float
        Thresholds of the one-camera test (:func:`startrack.calibrate.consistency.check_consistency`).
    force, rms_tolerance : bool, float
        The calibrated camera re-identifies the frames (Pyramid and the configured method,
        :func:`startrack.app.reidentify.compare_reidentification`); when it identifies fewer frames than
        the nominal camera, or its reprojection RMS on the stars both identified exceeds the nominal's by
        more than ``rms_tolerance`` (a fraction), it is not written unless ``force`` (then written with a
        warning in the report and the model's note).

    Returns
    -------
    dict
        The report. ``report["written"]`` says whether the camera file was written and
        ``report["not_written"]`` why not; ``report["reidentification"]`` the comparison of the nominal
        and the calibrated camera on the frames; ``report["consistency"]`` holds the one-camera test
        (per-frame f ± σ, χ², p-value, the frames that disagree, verdict); ``report["report_path"]``
        where the report went. Unreadable images and frames where nothing is identified are
        reported and skipped.
    """
    from startrack.app import viz as vizmod

    folder = Path(folder)
    v = viz or vizmod.disabled()
    jobs = list(centroid_frames) if centroid_frames is not None else list_images(folder)
    if not jobs:
        raise ValueError(
            "no centroid frames given"
            if centroid_frames is not None
            else f"{folder}: no images (looked for {', '.join(IMAGE_SUFFIXES)})"
        )
    nominal = Camera.read(camera_path)
    report_path = Path(report_path) if report_path else default_report_path(output)
    solver = Solver(nominal, config or SolverConfig())
    results, errors, matches = _identify_all(solver, jobs, v, progress, identify_map, centroid_options)
    report = {
        "format": "startrack.calibrate/1",
        "folder": str(folder),
        "nominal_camera": nominal.to_dict(),
        "images": len(jobs),
        "input": "centroids" if centroid_frames is not None else "images",
        "unreadable": errors,
        "identified_before": _method_counts(results),
        "written": False,
        "not_written": [],
        "output": str(output),
        "report_path": str(report_path),
    }
    kind = "centroid frames" if centroid_frames is not None else "images"
    by_method = ", ".join(f"{m} {n}" for m, n in report["identified_before"]["methods"].items())
    lines = [
        f"{folder}: {len(jobs)} {kind}, {len(results)} read, {sum(r.ok for r in results)} identified with the "
        f"nominal camera" + (f" ({by_method})" if by_method else "")
    ]
    options = {
        "fit_fxfy_separately": fit_fxfy_separately,
        "priors_when_weak": priors,
        "prior_pp_px": oa_uncertainty_px,
        "fit_principal_point": not (fix_principal_point or fit == "f"),
        "fit_distortion": fit != "f",
    }
    if fit not in ("all", "f"):
        raise ValueError(f"fit must be 'all' or 'f', got {fit!r}")
    cal = _calibrate(matches, nominal, model if not (model == "auto" and fit == "f") else None, options, report, lines)
    if cal is not None:
        _residual_map(matches, cal, report, report_path if residual_png else None, lines)
        vizmod.log_calibration(v, cal, matches)
        lines += _camera_lines(nominal, cal, folder, report)
        cons = _consistency(matches, cal, (consistency_alpha, max_birge_ratio, max_residual_ratio), report, lines)
        check = _reidentify(cal.camera, solver, results, progress, rms_tolerance, report, lines)
        _write_if_sound(cal, cons, check, force, output, folder, len(matches), report, lines)
    report["summary_text"] = "\n".join(lines)
    _write_report(report, report_path)
    return report


# ---- steps ----------------------------------------------------------------------
def _identify_one(solver: Solver, job, keep_image: bool, centroid_options: dict | None = None):
    """Identify one image path, or one ``(name, x, y, flux)`` centroid frame."""
    if isinstance(job, tuple):
        name, x, y, flux = job
        return solver.identify_centroids(x, y, flux, name=str(name))
    return solver.identify_image(job, name=job.name, keep_image=keep_image, **(centroid_options or {}))


def _identify_stream(solver: Solver, jobs, keep_image: bool, identify_map, centroid_options=None):
    """(job, FrameResult or the exception that stopped it) per job, in order."""
    if identify_map is not None:
        images = [j for j in jobs if not isinstance(j, tuple)]
        remote = iter(identify_map(images)) if images else iter(())
        for job in jobs:
            if isinstance(job, tuple):
                yield job, _identify_guarded(solver, job, keep_image, centroid_options)
            else:
                yield job, next(remote)
        return
    for job in jobs:
        yield job, _identify_guarded(solver, job, keep_image, centroid_options)


def _identify_guarded(solver: Solver, job, keep_image: bool, centroid_options=None):
    try:
        return _identify_one(solver, job, keep_image, centroid_options)
    except (OSError, ValueError, MemoryError) as exc:
        return exc


def _identify_all(solver: Solver, jobs, v, progress: bool, identify_map=None, centroid_options=None):
    """Identify every frame: the results, the unreadable frames and the matches of the identified frames.

    ``jobs`` are image paths or ``(name, x, y, flux)`` centroid frames. A frame that cannot be read
    (an I/O error, a file that is not an image, an image over the memory budget of
    :mod:`startrack.limits`, which ``read_image`` refuses with ``ValueError`` before decoding) is
    reported and skipped: it never stops the calibration.
    """
    from tqdm import tqdm

    from startrack.app import viz as vizmod
    from startrack.calibrate import FrameMatches

    results, errors, matches = [], [], []
    stream = _identify_stream(solver, jobs, v.enabled, identify_map, centroid_options)
    for i, (job, res) in enumerate(
        tqdm(stream, total=len(jobs), desc="identify", unit="frame", disable=not progress, leave=False)
    ):
        name = str(job[0]) if isinstance(job, tuple) else Path(job).name
        if isinstance(res, BaseException):
            msg = str(res) or type(res).__name__
            errors.append({"image": name, "error": msg})
            print(f"startrack calibrate: skipping {name}: {msg}", file=sys.stderr)
            continue
        results.append(res)
        vizmod.log_identification(v, i, res)
        res.image = None
        if res.ok and res.identification.n_identified >= 4:
            px, r, hip = res.matched()
            matches.append(FrameMatches(name=name, px=px, r_icrs=r, R_init=res.identification.R_cam_icrs, hip=hip))
    return results, errors, matches


def _method_counts(results) -> dict:
    ok = [r for r in results if r.ok]
    methods = sorted({r.identification.method for r in ok})
    return {
        "frames": len(results),
        "any_method": len(ok),
        "pyramid": sum(1 for r in ok if r.identification.method == "pyramid"),
        "methods": {m: sum(1 for r in ok if r.identification.method == m) for m in methods},
    }


def _calibrate(matches, nominal: Camera, model, options: dict, report: dict, lines: list):
    """The joint fit (or the model selection), or None (with the reason in the report) when it fails."""
    from startrack.calibrate import CalibrationError, calibrate_camera
    from startrack.calibrate.selection import select_model

    if not matches:
        report["error"] = "no frame was identified: nothing to calibrate"
        report["calibration"] = {"reasons": [report["error"]]}
        report["not_written"].append(report["error"])
        lines.append(report["error"])
        return None
    try:
        if model == "auto":
            sel = select_model(matches, nominal, **options)
            report["model_selection"] = sel.to_dict()
            lines.append(
                f"lens models compared (held-out RMS: k-fold by {sel.cv}, {sel.folds} folds; "
                f"chosen by {sel.criterion}):"
            )
            lines += ["  " + t for t in sel.table_lines()] + ["  " + n for n in sel.notes]
            cal = sel.result
        else:
            cal = calibrate_camera(matches, nominal, model=model, **options)
    except CalibrationError as exc:
        report["error"] = str(exc)
        report["calibration"] = {"reasons": [str(exc)]}
        report["not_written"].append(f"calibration failed: {exc}")
        lines.append(f"calibration failed: {exc}")
        return None
    report["calibration"] = cal.to_dict()
    report.setdefault("warnings", []).extend(cal.warnings)
    lines += [f"warning: {w}" for w in cal.warnings]
    return cal


def _residual_map(matches, cal, report: dict, report_path, lines: list) -> None:
    """The residual map of the chosen fit into the report (a warning when structured) and, optionally, a PNG."""
    from startrack.calibrate.selection import residual_map

    rmap = residual_map(matches, cal)
    report["residual_map"] = rmap.to_dict()
    if rmap.structured:
        report.setdefault("warnings", []).append(rmap.message())
        lines.append(f"warning: {rmap.message()}")
    if report_path is None:
        return
    from startrack.app.residual_plot import plot_residual_map, residual_png_path

    png = residual_png_path(report_path)
    try:
        plot_residual_map(rmap, png, title=f"{cal.camera.lensmodel}: {rmap.message()}")
    except (OSError, ImportError) as exc:
        lines.append(f"residual map not drawn: {exc}")
        return
    report["residual_map"]["png"] = str(png)
    lines.append(f"residual map: {png}")


def _camera_lines(nominal: Camera, cal, folder: Path, report: dict) -> list[str]:
    """Nominal, calibrated (and, for a simulated folder, actual) camera lines; the error vs truth into the report."""
    cam = cal.camera
    lines = [
        _camera_line("nominal", nominal),
        _camera_line("calibrated", cam, cal.sigma if "f" in cal.sigma else {**cal.sigma, "f": cal.sigma_of("f")}),
    ]
    actual_path = folder / "actual.cameramodel"
    if actual_path.is_file():
        actual = Camera.read(actual_path)
        lines.append(_camera_line("actual", actual))
        err = {
            "f_px": cam.focal_length_px - actual.focal_length_px,
            "cx_px": cam.cx_px - actual.cx_px,
            "cy_px": cam.cy_px - actual.cy_px,
        }
        sig = {"f_px": cal.sigma_of("f"), "cx_px": cal.sigma_of("cx"), "cy_px": cal.sigma_of("cy")}
        report["truth"] = {
            "actual_camera": actual.to_dict(),
            "error": err,
            "error_in_sigma": {k: (err[k] / sig[k] if sig[k] else None) for k in err},
            "f_relative_error": err["f_px"] / actual.focal_length_px,
        }
        lines.append(
            "error vs actual: "
            + ", ".join(
                f"{k} {err[k]:+.3f} px ({err[k] / sig[k]:+.1f}σ)" if sig[k] else f"{k} {err[k]:+.3f} px" for k in err
            )
            + f", |Δf|/f = {abs(err['f_px']) / actual.focal_length_px:.2e}"
        )
    lines.append(
        f"RMS reprojection error: {cal.rms_before_px:.3f} px before, {cal.rms_after_px:.3f} px after; "
        f"{cal.n_frames_used}/{len(cal.frames)} frames and {cal.n_stars_used} stars used, "
        f"{cal.n_stars_rejected} stars rejected"
    )
    return lines


def _consistency(matches, cal, thresholds, report: dict, lines: list):
    """The one-camera test on every identified frame, into the report and the summary."""
    from startrack.calibrate.consistency import frames_consistency

    alpha, max_birge, max_ratio = thresholds
    cons = frames_consistency(
        matches, cal.camera, cal.sigma_residual, alpha=alpha, max_birge_ratio=max_birge, max_residual_ratio=max_ratio
    )
    report["consistency"] = cons.to_dict()
    n_tested = sum(e.tested for e in cons.frames)
    if cons.verdict == "consistent":
        p = f"p = {cons.p_value:.2g}, " if np.isfinite(cons.p_value) else ""
        lines.append(
            f"one camera: the {n_tested} frames fitted alone agree ({p}residuals "
            f"{cons.residual_ratio:.2f}× the in-frame ones)"
        )
    elif cons.verdict == "excess scatter":
        lines.append(f"one camera: yes, but {'; '.join(cons.notes)}")
    elif cons.verdict == "not tested":
        lines.append(f"one camera: not tested ({'; '.join(cons.reasons)})")
    else:
        lines.append("the frames are not consistent with one camera: " + "; ".join(cons.reasons))
        if cons.disagreeing:
            by_name = {e.name: e for e in cons.frames}
            n_group = n_tested - len(cons.disagreeing)
            lines.append(
                f"frames that disagree with the largest consistent group ({n_group} frames, f = "
                f"{cons.group_mean[0]:.2f} px): "
                + ", ".join(
                    f"{n} (f = {by_name[n].value[0]:.2f} ± {by_name[n].sigma[0]:.2g} px)" for n in cons.disagreeing
                )
            )
    return cons


def _write_if_sound(cal, cons, check, force: bool, output, folder: Path, n_frames: int, report: dict, lines: list):
    """Write the camera when it is determined, the frames are consistent and it identifies them no worse than
    the nominal camera (or ``force``); else say why not."""
    note = f"startrack calibrate from {n_frames} frames of {folder}"
    if check.worse:
        msg = "the calibrated camera identifies the calibration frames worse than the nominal one: " + "; ".join(
            check.reasons
        )
        if force:
            report.setdefault("warnings", []).append(f"{msg} (written because of --force)")
            lines.append(f"warning: {msg}; written because of --force")
            note += f"\nWARNING: {msg} (written with --force)"
        else:
            report["not_written"].append(f"{msg} (--force writes it anyway)")
    if not cal.determined:
        report["not_written"].append(f"not determined: {'; '.join(cal.reasons)}")
    if not cons.consistent:
        msg = "the frames are not consistent with one camera"
        if cons.disagreeing:
            msg += f" (frames that disagree: {', '.join(cons.disagreeing)})"
        report["not_written"].append(msg)
    if report["not_written"]:
        lines.append(f"not written: {'; '.join(report['not_written'])}")
        return
    from startrack.calibrate.validity import valid_intrinsics_region

    region = valid_intrinsics_region(cal)
    report["valid_intrinsics_region_px"] = region.tolist()
    cal.write_camera(output, note=note, valid_region_px=region)
    report["written"] = True
    lines.append(f"wrote {output}")


def _reidentify(camera: Camera, solver: Solver, results, progress: bool, rms_tolerance: float, report, lines):
    """Identify the frames again with the calibrated camera and compare with the nominal one (into the report)."""
    from startrack.app.reidentify import compare_reidentification

    check = compare_reidentification(solver, camera, results, rms_tolerance=rms_tolerance, progress=progress)
    report["reidentification"] = check.to_dict()
    report["identified_after"] = {
        "frames": len(results),
        "pyramid": check.identified("calibrated", "pyramid"),
        check.default_method: check.identified("calibrated", check.default_method),
    }
    report["identified_before"]["pyramid_alone"] = check.identified("nominal", "pyramid")
    lines += check.summary_lines()
    return check


def _write_report(report: dict, path: Path) -> None:
    from startrack.io_util import atomic_write_json, to_jsonable

    report["summary_text"] += f"\nreport: {path}"
    atomic_write_json(path, to_jsonable(report))


__all__ = ["calibrate_folder", "list_images", "default_report_path", "IMAGE_SUFFIXES", "REPORT_NAME"]
