"""Calibrate a folder: identify every frame with the nominal camera, fit the camera, re-identify."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from startrack.app.solver import Solver, SolverConfig
from startrack.camera import Camera


IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".fits", ".fit", ".fts", ".jpg", ".jpeg")


def list_images(folder) -> list[Path]:
    """Image files of a folder (sorted by name; hidden files skipped)."""
    folder = Path(folder)
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def _camera_line(label: str, cam: Camera, sig: dict | None = None) -> str:
    s = sig or {}
    pm = lambda k: f" ± {s[k]:.3g}" if s.get(k) else ""
    return (f"{label:<11} f = {cam.focal_length_px:10.3f}{pm('f')} px   cx = {cam.cx_px:8.3f}{pm('cx')}   "
            f"cy = {cam.cy_px:8.3f}{pm('cy')}" + (f"   dist = {np.round(cam.distortion, 6).tolist()}"
                                                  if cam.distortion.size else ""))


def calibrate_folder(folder, camera_path, output, *, model: str = "pinhole", fit_fxfy_separately: bool = False,
                     sigma_arcsec: float | None = None, mag_limit: float | None = None, max_stars: int = 30,
                     report_path=None, viz=None, progress: bool = True) -> dict:
    """Centroid and identify every image of ``folder``, calibrate, write ``output``, re-identify.

    Returns the report (also written as JSON to ``report_path`` when given). The
    camera file is written only when the estimate is determined; ``report["written"]``
    says whether it was. Unreadable images and frames where nothing is identified
    are reported and skipped.
    """
    from tqdm import tqdm

    from startrack.app import viz as vizmod
    from startrack.calibrate import CalibrationError, FrameMatches, calibrate_camera
    from startrack.io_util import atomic_write_json, to_jsonable
    folder = Path(folder)
    v = viz or vizmod.disabled()
    images = list_images(folder)
    if not images:
        raise ValueError(f"{folder}: no images (looked for {', '.join(IMAGE_SUFFIXES)})")
    nominal = Camera.read(camera_path)
    solver = Solver(nominal, SolverConfig(sigma_arcsec=sigma_arcsec, mag_limit=mag_limit, max_stars=max_stars))
    results, errors, matches = [], [], []
    for i, path in enumerate(tqdm(images, desc="identify", unit="frame", disable=not progress, leave=False)):
        try:
            res = solver.identify_image(path, name=path.name, keep_image=v.enabled)
        except (OSError, ValueError) as exc:
            errors.append({"image": path.name, "error": str(exc)})
            print(f"startrack calibrate: skipping {path.name}: {exc}", file=sys.stderr)
            continue
        results.append(res)
        vizmod.log_identification(v, i, res)
        res.image = None
        if res.ok and res.identification.n_identified >= 4:
            px, r, hip = res.matched()
            matches.append(FrameMatches(name=path.name, px=px, r_icrs=r, R_init=res.identification.R_cam_icrs,
                                        hip=hip))
    report = {"folder": str(folder), "nominal_camera": nominal.to_dict(), "images": len(images),
              "unreadable": errors, "identified_before": {}, "written": False, "output": str(output)}
    n_pyr_before = sum(1 for r in results if r.ok and r.identification.method == "pyramid")
    report["identified_before"] = {"frames": len(results), "any_method": sum(r.ok for r in results),
                                   "pyramid": n_pyr_before,
                                   "methods": {m: sum(1 for r in results if r.ok and r.identification.method == m)
                                               for m in sorted({r.identification.method for r in results if r.ok})}}
    lines = [f"{folder}: {len(images)} images, {len(results)} read, {sum(r.ok for r in results)} identified "
             f"({n_pyr_before} by Pyramid with the nominal camera)"]
    if not matches:
        report["error"] = "no frame was identified: nothing to calibrate"
        report["calibration"] = {"reasons": [report["error"]]}
        report["summary_text"] = "\n".join(lines + [report["error"]])
        if report_path:
            atomic_write_json(report_path, to_jsonable(report))
        return report
    try:
        cal = calibrate_camera(matches, nominal, model=model, fit_fxfy_separately=fit_fxfy_separately)
    except CalibrationError as exc:
        report["error"] = str(exc)
        report["calibration"] = {"reasons": [str(exc)]}
        report["summary_text"] = "\n".join(lines + [f"calibration failed: {exc}"])
        if report_path:
            atomic_write_json(report_path, to_jsonable(report))
        return report
    report["calibration"] = cal.to_dict()
    vizmod.log_calibration(v, cal, matches)
    cam = cal.camera
    lines.append(_camera_line("nominal", nominal))
    lines.append(_camera_line("calibrated", cam, cal.sigma if "f" in cal.sigma else
                              {**cal.sigma, "f": cal.sigma_of("f")}))
    actual_path = folder / "actual.cameramodel"
    if actual_path.is_file():
        actual = Camera.read(actual_path)
        lines.append(_camera_line("actual", actual))
        err = {"f_px": cam.focal_length_px - actual.focal_length_px, "cx_px": cam.cx_px - actual.cx_px,
               "cy_px": cam.cy_px - actual.cy_px}
        sig = {"f_px": cal.sigma_of("f"), "cx_px": cal.sigma_of("cx"), "cy_px": cal.sigma_of("cy")}
        report["truth"] = {"actual_camera": actual.to_dict(), "error": err,
                           "error_in_sigma": {k: (err[k] / sig[k] if sig[k] else None) for k in err},
                           "f_relative_error": err["f_px"] / actual.focal_length_px}
        lines.append("error vs actual: " + ", ".join(
            f"{k} {err[k]:+.3f} px ({err[k] / sig[k]:+.1f}σ)" if sig[k] else f"{k} {err[k]:+.3f} px" for k in err)
            + f", |Δf|/f = {abs(err['f_px']) / actual.focal_length_px:.2e}")
    lines.append(f"RMS reprojection error: {cal.rms_before_px:.3f} px before, {cal.rms_after_px:.3f} px after; "
                 f"{cal.n_frames_used}/{len(matches)} frames and {cal.n_stars_used} stars used, "
                 f"{cal.n_stars_rejected} stars rejected")
    if cal.determined:
        note = (f"startrack calibrate from {len(matches)} frames of {folder}: "
                + ", ".join(f"{k} sigma {cal.sigma_of(k):.3g}" for k in ("f", "cx", "cy")))
        cal.write_camera(output, note=note)
        report["written"] = True
        lines.append(f"wrote {output}")
    else:
        lines.append(f"not determined: {'; '.join(cal.reasons)}")
    # re-identify with the calibrated camera: does Pyramid work again?
    after = Solver(cam, SolverConfig(method="pyramid", sigma_arcsec=solver.sigma_arcsec, mag_limit=solver.mag_limit,
                                     max_stars=max_stars))
    n_after = 0
    for res in tqdm(results, desc="re-identify", unit="frame", disable=not progress, leave=False):
        r2 = after.identify_centroids(res.x_px, res.y_px, res.flux, name=res.name)
        n_after += int(r2.ok)
    report["identified_after"] = {"frames": len(results), "pyramid": n_after}
    lines.append(f"Pyramid identifies {n_pyr_before}/{len(results)} frames with the nominal camera, "
                 f"{n_after}/{len(results)} with the calibrated one")
    report["summary_text"] = "\n".join(lines)
    if report_path:
        atomic_write_json(report_path, to_jsonable(report))
    return report


__all__ = ["calibrate_folder", "list_images", "IMAGE_SUFFIXES"]
