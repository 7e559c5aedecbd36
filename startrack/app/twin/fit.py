"""Fit a scene to a folder of real frames: the camera twin (``startrack fit-scene``).

Steps (docs/architecture.md, app/twin): the camera (given, or calibrated from a nominal one with
:func:`startrack.app.calibrate_folder.calibrate_folder`); every frame identified and measured
(:mod:`startrack.app.twin.measure`); the sensor terms from the star-free tiles
(:mod:`startrack.app.twin.sensor_fit`) and the noise's correlation between pixels
(:mod:`startrack.app.twin.correlation`); the star trails' body rate
(:mod:`startrack.app.twin.motion_fit`); PSF, photometry, magnitudes, false stars, hot pixels and
output terms (:mod:`startrack.app.twin.terms`), matched on twin frames; the stars' scatter about the camera
(:mod:`startrack.app.twin.position_scatter`). Writes the scene (values with ``± σ, measured|assumed``
comments), the camera and the hot-pixel map beside it, and a JSON report; returns the report.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from startrack.app.twin.correlation import correlation_term, match_correlation
from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.faint_end import match_faint_end
from startrack.app.twin.false_rate import twin_false_detections
from startrack.app.twin.frame_gain import frame_scales, photometric_offsets_mag
from startrack.app.twin.halo_match import match_halo
from startrack.app.twin.hotpixels import K_SIGMA, SINGLE_FRAME_K_SIGMA, hot_pixel_map, write_hot_pixel_csv
from startrack.app.twin.matching import match_background, match_box_magnitude, match_noise, match_psf
from startrack.app.twin.measure import exposure_from_name, measure_frame
from startrack.app.twin.motion_fit import motion_terms, untrailed_optics
from startrack.app.twin.position_scatter import match_position_scatter
from startrack.app.twin.scene_writer import write_scene, write_text_atomic
from startrack.app.twin.sensor_fit import sky_and_gradient
from startrack.app.twin.sensor_model import sensor_model, tone_curve_fit
from startrack.app.twin.terms import (
    centroid_noise_term,
    false_star_sigma_term,
    flux_scatter_term,
    gamma_term,
    halo_terms,
    hot_pixel_terms,
    identify_sigma_term,
    magnitude_terms,
    optics_terms,
    output_terms,
    photometry_terms,
)

#: a noise correlation (4 var(2×2 bins) / var(pixels)) above this is reported as a warning in the scene
CORRELATED_NOISE = 1.15


class NothingIdentified(ValueError):
    """No frame of the folder was identified: the fit has no stars to measure."""


def default_report_path(scene_path) -> Path:
    """``SCENE.fit.json`` beside the scene."""
    p = Path(scene_path)
    return p.with_name(p.stem + ".fit.json")


def side_files(scene_path) -> dict:
    """The files written beside the scene: ``camera`` (.cameramodel), ``hot_pixels`` (.csv), ``calibration``."""
    p = Path(scene_path)
    return {
        "camera": p.with_name(p.stem + ".cameramodel"),
        "hot_pixels": p.with_name(p.stem + ".hotpixels.csv"),
        "calibration": p.with_name(p.stem + ".calibration.json"),
        "twin": p.with_name(p.stem + ".twin"),
        "nominal": p.with_name(p.stem + ".nominal.cameramodel"),
    }


def _imager_size(paths) -> tuple[int, int]:
    from startrack.imageio import read_image_header

    for p in paths:
        h = read_image_header(p)
        if h is not None:
            return h.width_px, h.height_px
    raise ValueError(f"{Path(paths[0]).parent}: no readable image header to take the imager size from")


def _guess_nominal(folder, paths, files, fov_deg, config, log):
    """A nominal camera when none is given: from ``fov_deg``, else a field-of-view search; written beside the scene."""
    from startrack.app.twin.blind import focal_from_fov, search_camera
    from startrack.camera import Camera

    w, h = _imager_size(paths)
    if fov_deg is not None:
        cam = Camera.pinhole(focal_from_fov(float(fov_deg), w), w, h)
        note = f"a pinhole of horizontal FOV {float(fov_deg):g}° (--fov-deg)"
    else:
        cam, note = search_camera(paths, w, h, config, log=log)
    cam.write(files["nominal"], note=f"startrack fit-scene: {note}")
    return files["nominal"], note


def resolve_camera(folder, scene_path, camera_path=None, nominal_path=None, config=None, progress=False, fov_deg=None):
    """The camera the twin uses, written beside the scene: ``(Camera, note)``.

    ``camera_path``: used as given. Otherwise a nominal camera (``nominal_path``, else
    ``DIR/nominal.cameramodel``, else a pinhole of ``fov_deg``, else the field-of-view search of
    :mod:`startrack.app.twin.blind`) is calibrated on the folder's frames; a calibration that writes
    no camera leaves the nominal one (said in the note).
    """
    from startrack.app.calibrate_folder import calibrate_folder, list_images
    from startrack.camera import Camera

    files = side_files(scene_path)
    if camera_path is not None:
        cam = Camera.read(camera_path)
        cam.write(files["camera"], note=f"startrack fit-scene: the given camera {camera_path}")
        return cam, f"given ({camera_path})"
    nominal = Path(nominal_path) if nominal_path else Path(folder) / "nominal.cameramodel"
    origin = str(nominal)
    if nominal_path is None and not nominal.is_file():
        from startrack.cli import Progress

        with Progress(1, quiet=not progress) as bar:
            nominal, origin = _guess_nominal(folder, list_images(folder), files, fov_deg, config, bar.info)
    rep = calibrate_folder(
        folder,
        nominal,
        files["camera"],
        config=config,
        report_path=files["calibration"],
        progress=progress,
        residual_png=False,
    )
    if rep.get("written"):
        return Camera.read(files["camera"]), f"calibrated on the frames from {origin} (report {files['calibration']})"
    cam = Camera.read(nominal)
    cam.write(files["camera"], note=f"startrack fit-scene: nominal {origin} (calibration not written)")
    return cam, f"nominal {origin}: calibration wrote no camera ({'; '.join(rep.get('not_written', []))})"


def _exposures(paths, exposure_s):
    """Per-frame exposure times (s) and the scene's: given, else each file's header (as the replay reads
    it, :func:`startrack.app.twin.replay.image_exposure_s`), else its name (``polar_05sec``), else 1 s."""
    from startrack.app.twin.replay import image_exposure_s

    if exposure_s is not None:
        return [float(exposure_s)] * len(paths), Estimate(float(exposure_s), None, "assumed", "given (--exposure-s)")
    known = [
        image_exposure_s(p) or exposure_from_name(Path(p).stem) or exposure_from_name(Path(p).parent.name)
        for p in paths
    ]
    got = [float(t) for t in known if t is not None]
    if not got:
        return [1.0] * len(paths), assumed(1.0, "exposure unknown: 1 s taken (rates are per second of this exposure)")
    med = float(np.median(got))
    t = [float(v) if v is not None else med for v in known]
    note = "from the file headers or names, median over frames"
    if len(got) < len(paths):
        note += f" ({len(paths) - len(got)} of {len(paths)} frames without one took the median)"
    if np.ptp(got) > 0:
        note += f"; frames range {min(got):g}–{max(got):g} s (rates are per second, each frame by its own)"
    return t, Estimate(med, None, "measured", note)


def _measure_all(solver, paths, progress: bool):
    from startrack.cli import Progress

    k = K_SIGMA if len(paths) > 1 else SINGLE_FRAME_K_SIGMA
    frames = []
    with Progress(len(paths), quiet=not progress, desc="fit-scene") as bar:
        for p in paths:
            try:
                frames.append(measure_frame(solver, p, deep_catalog=solver.deep_catalog, hot_k_sigma=k))
            except (ValueError, OSError) as exc:
                bar.info(f"{p}: skipped ({exc})")
            bar.update()
    return frames


def _require_identified(folder, frames, n_paths: int):
    ok = [f for f in frames if f.identified]
    if ok:
        return ok
    reasons = "; ".join(f"{f.name}: {f.reason}" for f in frames[:5]) or "no frame could be read"
    raise NothingIdentified(
        f"{folder}: no frame identified ({len(frames)} of {n_paths} read) — a scene needs identified stars "
        f"for the PSF, the zero point and the magnitude limit. Missing: a camera model close to the real "
        f"one (--camera, or --nominal to calibrate) and frames with enough stars ({reasons})"
    )


def _noise_correlation(frames) -> Estimate:
    """The frames' median noise correlation (:func:`startrack.app.twin.noise.noise_correlation`), a diagnostic."""
    c = np.array([f.noise_correlation for f in frames], float)
    c = c[np.isfinite(c)]
    if not c.size:
        return assumed(1.0, "no star-free tiles to measure the noise correlation on")
    med = float(np.median(c))
    note = f"4·var(2×2 bins)/var(pixels) over star-free tiles, median of {c.size} frame(s) (white noise: 1)"
    if med > CORRELATED_NOISE:
        note += (
            f"; the frames' noise is correlated between pixels ({med:.2f}: demosaicing, resampling or "
            "compression): the twin renders it with [sensor] noise_correlation_px"
        )
    return Estimate(med, float(np.std(c) / np.sqrt(c.size)) if c.size > 1 else None, "measured", note)


def _single_frame_notes(sections: dict, n_frames: int) -> None:
    """With one frame, terms that need several (σ from scatter, hot-pixel confirmation) say so."""
    if n_frames > 1:
        return
    for key in ("sky_e_per_s", "gradient_fraction"):
        e = sections["background"][key]
        if isinstance(e, Estimate) and e.status == "measured":
            sections["background"][key] = Estimate(e.value, e.sigma, "measured", e.note + "; one frame only")


def fit_scene(
    folder,
    output,
    *,
    camera_path=None,
    nominal_path=None,
    fov_deg: float | None = None,
    bias_adu: float | None = None,
    exposure_s: float | None = None,
    config=None,
    report_path=None,
    markdown_path=None,
    progress: bool = False,
) -> dict:
    """Fit a scene to the frames of ``folder`` and write it to ``output`` (see the module docstring).

    Returns the report (also written as JSON to ``report_path``, default :func:`default_report_path`).
    ``NothingIdentified`` (a ``ValueError``) when no frame is identified; ``ValueError`` for a
    folder without images, or when no camera is given and the field-of-view search finds none.
    """
    from startrack.app.calibrate_folder import list_images
    from startrack.app.solver import Solver, SolverConfig
    from startrack.imageio import read_image_header

    folder, output = Path(folder), Path(output)
    paths = list_images(folder) if folder.is_dir() else []
    if not paths:
        raise ValueError(f"{folder}: no images to fit (a folder of PNG, TIFF, FITS or JPEG frames)")
    output.parent.mkdir(parents=True, exist_ok=True)
    config = config or SolverConfig()
    camera, camera_note = resolve_camera(folder, output, camera_path, nominal_path, config, progress, fov_deg)
    solver = Solver(camera, config)
    frames = _measure_all(solver, paths, progress)
    ident = _require_identified(folder, frames, len(paths))
    read_paths = [f.path for f in frames]
    headers = [read_image_header(p) for p in read_paths]
    t_frames, exposure = _exposures(read_paths, exposure_s)
    t_ident = [t for f, t in zip(frames, t_frames) if f.identified]
    low_bit = any(Path(p).suffix.lower() in (".jpg", ".jpeg") for p in read_paths) or all(
        h is not None and h.bytes_per_sample == 1 for h in headers
    )
    tone, lin_frames, samples, full, gamma_value = tone_curve_fit(frames, ident, headers, solver, camera, low_bit)
    lin_frames, sensor, gamma_value, power, curve = sensor_model(frames, ident, lin_frames, samples, full, gamma_value,
                                                          low_bit, bias_adu)  # fmt: skip
    lin_ident = [f for f in lin_frames if f.identified]
    sky, gradient, sky_frames = sky_and_gradient(lin_frames, sensor, t_frames)
    g = float(sensor.gain.value)
    W, H = camera.width_px, camera.height_px
    optics = optics_terms(ident, W, H)
    motion, rate, motion_report = motion_terms(ident, t_ident, exposure)
    if rate.significant:
        optics = untrailed_optics(optics, ident)
    trailed = rate.significant and not rate.reason
    # a halo where the stars are round: on trailed frames (feb16) the stacked profile's core went to 0 px and the
    # twin missed the centroider's σ and the zero point by more than one Gaussian does (docs/camera-twin.md)
    halo = {} if trailed else halo_terms(ident)
    if halo and float(halo["psf_halo_sigma_px"].value) < float(optics["psf_sigma_px"].value):
        optics["psf_sigma_px"] = halo.pop("psf_halo_core_sigma_px")  # the scene needs the halo wider than the core
    halo.pop("psf_halo_core_sigma_px", None)
    optics.update(halo)
    phot, phot_terms = photometry_terms(lin_ident, g, t_ident, W, H)
    # a folder mixing gains: each frame's zero point (startrack.app.twin.frame_gain), its false stars at its own
    scales, offsets, gains = frame_scales(samples, t_ident, full, gamma_value, photometric_offsets_mag(lin_ident, phot))
    mags = magnitude_terms(lin_ident, phot, g, t_ident, offsets)
    hot = hot_pixel_map([(f.hot_candidates[0], f.hot_candidates[1] * g / t) for f, t in zip(lin_frames, t_frames)], W)
    hot_terms, hot_rates = hot_pixel_terms(hot, len(frames))
    gamma = curve.gamma if curve is not None else gamma_term(phot_terms["linearity"], tone, low_bit)
    out_terms = output_terms(read_paths, headers, frames, sensor.dark_subtract, gamma)
    files = side_files(output)
    write_hot_pixel_csv(files["hot_pixels"], hot, hot_rates)
    sections = _sections(
        files, camera, sensor, exposure, sky, gradient, optics, phot_terms, mags, hot_terms, out_terms, ident
    )
    sections["sensor"]["noise_correlation_px"] = correlation_term(frames)
    sections["motion"] = motion
    _single_frame_notes(sections, len(frames))
    corr = _noise_correlation(frames)
    header = (
        f"Camera twin fitted by `startrack fit-scene {folder}` to {len(frames)} frame(s), "
        f"{len(ident)} identified.\nCamera: {camera_note}.\n"
        f"Sensor model: {sensor.mode}. Each value: ± 1σ, measured (from the frames), derived or assumed."
    )
    if corr.value > CORRELATED_NOISE:
        header += "\nWarning: " + corr.note
    if power is not None:  # a response the twin does not reproduce
        header += "\nWarning: " + power.note
    write_scene(output, sections, header)
    sky_ident = [s for f, s in zip(frames, sky_frames) if f.identified]
    rates = _own_rates(motion_report, len(ident))
    cond = {"skies_e_per_s": sky_ident, "rates_deg_per_s": rates, "scales": scales}
    match_correlation(output, sections, header, ident, t_ident, **cond)
    _channels(output, sections, header, ident)
    if sensor.mode == "effective":  # the noise the detection sees (correlation, clipping, quantisation)
        for _ in range(2):  # on clipped frames the level moves with the noise and the noise with the level
            match_noise(output, sections, header, ident, t_ident, detection=True, **cond)
            match_background(output, sections, header, ident, t_ident, **cond)
        if _channels(output, sections, header, ident):  # ρ moved with the read noise: the noise once more
            match_noise(output, sections, header, ident, t_ident, detection=True, **cond)
            match_background(output, sections, header, ident, t_ident, **cond)
    _match_psf_terms(output, sections, header, ident, t_ident, halo, rate, cond)
    faint = match_faint_end(output, sections, header, ident, t_ident, **cond)
    if faint is not None and faint.kept:  # the stars the PSF and zero point are matched on changed: match again
        _match_psf_terms(output, sections, header, ident, t_ident, halo, rate, cond)
    scatter_row = match_position_scatter(output, sections, header, ident, t_ident, solver, **cond)
    _false_stars_less_own(output, sections, header, ident, lin_ident, t_ident, cond, (phot, g, offsets))
    report = _report(folder, output, camera_note, sections, frames, sky_frames, t_frames, sensor, phot, hot)
    rp = Path(report_path) if report_path else default_report_path(output)
    report["report_path"] = str(rp)
    report["estimates"]["diagnostics.noise_correlation"] = corr.to_dict()
    if power is not None:
        report["estimates"]["diagnostics.response_power"] = power.to_dict()
    # not written into the scene (docs/camera-twin.md): on feb16, the one set above 0.2 mag, the star-by-star box
    # match did not settle with it (detections 0.59, identified 0.66, zero point +0.54 mag; 0.88, 1.03, +0.03 without)
    scatter = flux_scatter_term(ident, phot)
    if scatter is not None:
        report["estimates"]["diagnostics.flux_scatter_mag"] = scatter.to_dict()
    compact = false_star_sigma_term(ident)  # not written: on feb16 it met the PSF σ row but lost detections
    if compact is not None:
        report["estimates"]["diagnostics.false_star_sigma_px"] = compact.to_dict()
    report["motion"] = motion_report
    report["position_scatter"] = scatter_row
    report["faint_end"] = None if faint is None else _faint_end_row(faint)
    report["tone_curve"] = _tone_curve_row(tone, gamma)
    report["frame_zero_points"] = gains
    own, own_scale = iter(rates), iter(scales or [None] * len(ident))
    for row in report["frames"]:
        row["angular_rate_deg_per_s"] = next(own) if row["identified"] else None
        row["zero_point_scale"] = next(own_scale) if row["identified"] else None
    if markdown_path is not None:
        _comparison(report, output, markdown_path, ident, t_ident, sky_ident, solver, progress, rates, scales)
    write_text_atomic(rp, json.dumps(_clean(report), indent=1, allow_nan=False) + "\n")
    return report


def _false_stars_less_own(output, sections, header, ident, lin_ident, t_ident, cond, photometry) -> None:
    """``[false_stars] max_count`` and each frame's false stars less the twin's own false detections
    (:mod:`startrack.app.twin.false_rate`), at the scene as matched; ``photometry``: ``(fit, gain, offsets)``
    of :func:`~startrack.app.twin.terms.magnitude_terms`."""
    own = twin_false_detections(output, ident, t_ident, **cond)
    if own is None:
        return
    for f, lf, n in zip(ident, lin_ident, own):
        f.twin_false_detections = lf.twin_false_detections = int(n)
    phot, g, offsets = photometry
    sections["false_stars"]["max_count"] = magnitude_terms(lin_ident, phot, g, t_ident, offsets)["max_count"]
    write_scene(output, sections, header)


def _channels(output, sections, header, ident, min_move: float = 0.02) -> bool:
    """Write ``[output] channel_noise_correlation`` for colour frames (:mod:`startrack.app.twin.channel_fit`) at
    the scene's current sensor; whether it moved by more than ``min_move`` (False where the term is absent)."""
    from startrack.app.twin.channel_fit import channel_term
    from startrack.scene import load_scene

    term = channel_term(ident, load_scene(output))
    if term is None:
        return False
    before = sections["output"].get("channel_noise_correlation")
    sections["output"]["channel_noise_correlation"] = term
    write_scene(output, sections, header)
    return before is None or abs(float(before.value) - float(term.value)) > min_move


def _match_psf_terms(output, sections, header, ident, t_ident, halo, rate, cond) -> None:
    """The PSF (and, with a halo or trails, the zero point) moved until the centroider sees on the twin what it
    sees on the real frames (:mod:`startrack.app.twin.halo_match`, :mod:`startrack.app.twin.matching`)."""
    if halo:  # core, halo share and zero point together
        match_halo(output, sections, header, ident, t_ident, **cond)
    elif rate.significant and not rate.reason:  # trailed: the centroider's σ does not describe the faint stars
        match_box_magnitude(output, sections, header, ident, t_ident, **cond)
    else:
        match_psf(output, sections, header, ident, t_ident, **cond)


def _tone_curve_row(fit, gamma: Estimate) -> dict | None:
    """The tone curve's fit for the report (None: not fitted) and the γ written."""
    if fit is None:
        return None
    return {
        "gamma_fitted": fit.gamma,
        "sigma": fit.sigma,
        "gamma_written": float(gamma.value),
        "slope_at_gamma_1": fit.slope_linear,
        "frames": fit.n_frames,
        "bins": fit.n_bins,
        "stars": fit.n_stars,
        "jackknife": [float(v) for v in fit.jackknife],
    }


def _faint_end_row(fit) -> dict:
    """The faint-end fit (:mod:`startrack.app.twin.faint_end`) for the report, kept or not."""
    return {
        "kept": bool(fit.kept),
        "knee_e": fit.knee_e,
        "slope": fit.slope,
        "scale": fit.scale,
        "rms_ln": fit.rms_ln,
        "loss_at_faintest": fit.loss_at_faintest,
        "bins": [
            {"flux_e": float(f), "real_over_twin": float(r), "stars": int(n)}
            for f, r, n in zip(fit.bin_flux_e, fit.bin_ratio, fit.bin_count)
        ],
    }


def _own_rates(motion_report: dict, n: int) -> list:
    """Per identified frame, its own trail's body rate (deg/s, :func:`startrack.app.twin.motion_fit.frame_trail_rates`)
    or None (the scene's ``[motion]``)."""
    per = motion_report.get("per_frame") or [None] * n
    return [None if p is None else p.get("own_rate_deg_per_s") for p in per]


def _comparison(
    report: dict, output, markdown_path, ident, exposures, skies, solver, progress: bool, rates=None, scales=None
) -> None:
    """Replay the twin at the real frames' attitudes, exposures, skies and trails, compare pair by pair, write
    the Markdown (and PNG)."""
    from startrack.app.twin.compare import compare_twin, comparison_markdown, plot_flux_magnitude
    from startrack.app.twin.report_md import report_markdown

    md = Path(markdown_path)
    twin = side_files(output)["twin"]
    comp = compare_twin(
        output, ident, exposures, solver, twin, progress=progress, skies=skies, rates=rates, scales=scales
    )
    png = md.with_name(md.stem + "_flux.png")
    plot_flux_magnitude(comp, png)
    for p in comp["pairs"]:
        for side in ("real", "twin"):
            p[side].pop("hp"), p[side].pop("inst_mag")
    report["comparison"] = comp
    write_text_atomic(md, report_markdown(report) + "\n" + comparison_markdown(comp, png.name))


def _sections(files, camera, sensor, exposure, sky, gradient, optics, phot, mags, hot, out, ident) -> dict:
    """The scene's tables, in the order of docs/scene-format.md."""
    from startrack.attitude import radec_roll_from_R

    att = [radec_roll_from_R(f.R_cam_icrs) for f in ident]
    g = float(sensor.gain.value)
    top = 2 ** int(out["bit_depth"].value) - 1
    full_well = max(1.2 * (top - float(sensor.bias.value) + float(sensor.dark_subtract.value)) * g, 1.0)
    spikes = {"max_count": mags["max_count"]}
    if "false_mag_min" in mags:
        spikes.update(mag_min=mags["false_mag_min"], mag_max=mags["false_mag_max"])

    return {
        "scene": {"name": "twin", "description": f"camera twin of {len(ident)} identified real frame(s)"},
        "camera": {
            "cameramodel": files["camera"].name,
            "width_px": int(camera.width_px),
            "height_px": int(camera.height_px),
        },
        "sensor": {
            "exposure_s": exposure,
            "zero_point_photons_per_s": phot["zero_point_e_per_s"],
            "quantum_efficiency": assumed(1.0, "folded into the zero point"),
            "read_noise_e": sensor.read_noise,
            "dark_current_e_per_s": assumed(0.0, "not separable from the sky without dark frames: in the sky"),
            "gain_e_per_adu": sensor.gain,
            "bias_adu": sensor.bias,
            "bit_depth": out["bit_depth"],
            "full_well_e": assumed(float(full_well), "the ADC clips first (1.2 × its range)"),
            "hot_pixel_count": 0,
            "hot_pixel_map": Estimate(
                files["hot_pixels"].name,
                None,
                "measured",
                f"{hot['hot_pixel_map'].value} pixels: {hot['hot_pixel_map'].note}",
            ),
        },
        "optics": optics,
        "background": {"sky_e_per_s": sky, "gradient_fraction": gradient},
        "vignetting": {
            "radial_coeffs": phot["radial_coeffs"],
            "applies_to_background": assumed(False, "the measured background plane already holds any sky vignetting"),
        },
        "photometry": {k: v for k, v in phot.items() if k in ("colour_term", "flux_scatter_mag")},
        "output": {k: v for k, v in out.items() if k != "bit_depth"},
        "catalog": {"mag_limit": mags["mag_limit"], "render_mag_limit": mags["render_mag_limit"]},
        "centroid_noise": {"sigma_arcsec": centroid_noise_term(ident)},
        "identify": {"assumed_sigma_arcsec": identify_sigma_term(ident)},
        "attitude": {
            "mode": "fixed",
            "ra_deg": [round(a[0], 6) for a in att],
            "dec_deg": [round(a[1], 6) for a in att],
            "roll_deg": [round(a[2], 6) for a in att],
        },
        "false_stars": spikes,
        "frames": {"count": len(ident), "seed": 0},
    }


def _frame_row(f, sky, t) -> dict:
    psf = f.psf
    return {
        "name": f.name,
        "identified": bool(f.identified),
        "reason": f.reason,
        "exposure_s": t,
        "detections": f.n_detections,
        "identified_stars": f.n_identified,
        "false_detections": int(f.false_flux_adu.size),
        "false_stars_drawn": f.false_stars_drawn,
        "background_adu": f.plane.level_adu if f.plane else f.level_median_adu,
        "noise_adu": f.noise_adu,
        "psf_sigma_px": float(np.median(psf.sigma_px[psf.ok])) if psf is not None and psf.ok.any() else None,
        "psf_sigma_centroider_px": f.psf_sigma_centroider_px,
        "sky_e_per_s": sky,
        "ra_dec_roll_deg": list(f.attitude_radec_roll_deg) if f.attitude_radec_roll_deg else None,
        "R_cam_icrs": None if f.R_cam_icrs is None else np.asarray(f.R_cam_icrs, float).tolist(),
        "camera_rms_px": f.camera_rms_px,
        "obstime_utc": getattr(f.result, "obstime_utc", None),
        "hot_pixel_candidates": int(np.asarray(f.hot_candidates[0]).size),
        "noise_correlation": f.noise_correlation,
        "noise_block_ratio3": f.block_ratio3,
    }


def _report(folder, output, camera_note, sections, frames, sky_frames, t_frames, sensor, phot, hot) -> dict:
    est = {
        f"{sec}.{k}": v.to_dict() for sec, keys in sections.items() for k, v in keys.items() if isinstance(v, Estimate)
    }
    pt = sensor.transfer
    return {
        "format": "startrack.fit-scene/1",
        "folder": str(folder),
        "scene": str(output),
        "camera": camera_note,
        "sensor_mode": sensor.mode,
        "photon_transfer": None
        if pt is None
        else {
            "intercept_adu2": pt.intercept_adu2,
            "slope_adu": pt.slope_adu,
            "sigma_intercept_adu2": pt.sigma_intercept,
            "sigma_slope_adu": pt.sigma_slope,
            "mean_span_adu": pt.mean_span_adu,
            "tiles": pt.n_tiles,
        },
        "photometry": {"names": list(phot.names), "rms_mag": phot.rms_mag, "stars": phot.n_stars},
        "hot_pixels": int(hot.x_px.size),
        "estimates": est,
        "frames": [_frame_row(f, s, t) for f, s, t in zip(frames, sky_frames, t_frames)],
    }


def _clean(o):
    """JSON-ready: numpy scalars and arrays as Python values, non-finite numbers as None."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, np.ndarray)):
        return [_clean(v) for v in (o.tolist() if isinstance(o, np.ndarray) else o)]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


__all__ = ["fit_scene", "resolve_camera", "NothingIdentified", "default_report_path", "side_files"]
