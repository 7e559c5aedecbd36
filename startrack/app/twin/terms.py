"""From per-frame measurements to the scene's optics, photometry, hot-pixel, magnitude, false-star and output terms.

Each function takes :class:`~startrack.app.twin.measure.FrameMeasurement` s (and the sensor terms
where the unit needs them) and returns :class:`~startrack.app.twin.estimate.Estimate` s; the
orchestration is :mod:`startrack.app.twin.fit`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.photometry import fit_photometry
from startrack.app.twin.psf_fit import PsfFits, field_radius, summarise_psf

#: render stars this much fainter than the faintest detection (sub-threshold stars raise the background)
RENDER_MARGIN_MAG = 0.5


def pooled_psf(frames) -> PsfFits | None:
    """The PSF fits of every frame, concatenated (None when no frame has any)."""
    fits = [f.psf for f in frames if f.psf is not None]
    if not fits:
        return None
    cat = {k: np.concatenate([getattr(p, k) for p in fits]) for k in PsfFits.__dataclass_fields__}
    return PsfFits(**cat)


def optics_terms(frames, width_px: int, height_px: int) -> dict:
    """``psf_sigma_px``, ``psf_sigma_radial_fraction``, ``psf_ellipticity``, ``psf_angle_deg``."""
    fits = pooled_psf(frames)
    if fits is None or fits.ok.sum() < 3:
        sig = float(np.nanmedian([f.psf_sigma_centroider_px for f in frames]))
        sig = float(np.sqrt(max(sig * sig - 1.0 / 12.0, 0.05**2))) if np.isfinite(sig) else 1.0
        note = "too few isolated identified stars to fit: the centroider's σ less the pixel's 1/12 px²"
        return {
            "psf_sigma_px": assumed(sig, note),
            "psf_sigma_radial_fraction": assumed(0.0, note),
            "psf_ellipticity": assumed(0.0, note),
            "psf_angle_deg": assumed(0.0, note),
        }
    s = summarise_psf(fits, width_px, height_px)
    n = f"elliptical pixel-integrated Gaussian fits to {s.n_stars} identified stars"
    radial = (
        Estimate(s.radial_fraction, s.sigma_radial_fraction, "measured", f"{n}: σ against ρ²")
        if np.isfinite(s.sigma_radial_fraction)
        else assumed(0.0, "the stars do not span the field")
    )
    return {
        "psf_sigma_px": Estimate(s.sigma_px, s.sigma_sigma_px, "measured", f"{n}: geometric-mean σ at the centre"),
        "psf_sigma_radial_fraction": radial,
        "psf_ellipticity": Estimate(s.ellipticity, s.sigma_ellipticity, "measured", f"{n}: from the mean shape"),
        "psf_angle_deg": Estimate(s.angle_deg, s.sigma_angle_deg, "measured", f"{n}: major axis from +x towards +y"),
    }


#: a star-to-star flux scatter below this (mag) is left out of the twin
MIN_FLUX_SCATTER_MAG = 0.2


def flux_scatter_term(frames, fit) -> Estimate | None:
    """``[photometry] flux_scatter_mag``: the star-to-star scatter within frames of the photometric fit's
    residuals (``fit.residual_mag``, in the order :func:`photometry_terms` stacks the frames' stars, each frame's
    median taken out: offsets between frames, a folder mixing gains, are not the stars'; robust σ) less, in
    quadrature, the stars' median measurement error ``1.0857 / SNR``; None below :data:`MIN_FLUX_SCATTER_MAG`
    (the twin's stars keep their catalogue fluxes)."""
    from startrack.app.twin.frame_gain import frame_residuals

    within, snr = [], []
    for f, r in zip(frames, frame_residuals(frames, fit)):
        if r is None:
            continue
        r = r[np.isfinite(r)]
        if r.size >= 3:
            within.append(r - np.median(r))
        snr.append(np.asarray(f.star_snr, float)[f.psf.ok])
    d = np.concatenate(within + [np.zeros(0)])
    q = np.concatenate(snr + [np.zeros(0)])
    q = q[np.isfinite(q) & (q > 0)]
    if d.size < 5 or q.size < 5:
        return None
    rms = float(1.4826 * np.median(np.abs(d)))
    meas = float(np.median(1.0857 / q))
    scatter = float(np.sqrt(max(rms**2 - meas**2, 0.0)))
    if scatter < MIN_FLUX_SCATTER_MAG:
        return None
    note = (
        f"robust scatter {rms:.3f} mag of {d.size} stars' photometric residuals about their frame's median (the fit's "
        f"over all frames: {fit.rms_mag:.3f}) less their median measurement error {meas:.3f} mag (1.0857/SNR), in "
        f"quadrature: drawn star by star, frame by frame"
    )
    return Estimate(scatter, None, "measured", note)


#: false detections narrower than this share of the identified stars' σ are rendered with their own σ
COMPACT_FALSE_RATIO = 0.75


def false_star_sigma_term(frames) -> Estimate | None:
    """A ``[false_stars] sigma_px`` candidate: the median σ of Gaussian fits to the false detections
    (``false_sigma_px``) where it is below :data:`COMPACT_FALSE_RATIO` of the identified stars' (``psf``, fitted
    alike); None otherwise. feb16's false detections are noise blobs of σ ~0.9 px beside ~1.6 px stars: rendered
    with the stars' PSF they widen the centroider's σ, which reads them among its brightest unsaturated
    detections. fit-scene reports it as a diagnostic only: written into feb16's scene it brought the PSF σ row
    to 0.93 but left the trailed frames' box match without a σ that gives box and window alike (detections
    1.41×), docs/camera-twin.md."""
    fs = np.concatenate([np.asarray(f.false_sigma_px, float) for f in frames] + [np.zeros(0)])
    st = np.concatenate([f.psf.sigma_px[f.psf.ok] for f in frames if f.psf is not None] + [np.zeros(0)])
    fs, st = fs[np.isfinite(fs)], st[np.isfinite(st)]
    if fs.size < 10 or st.size < 5:
        return None
    s_false, s_star = float(np.median(fs)), float(np.median(st))
    if s_false >= COMPACT_FALSE_RATIO * s_star:
        return None
    sig = float(1.2533 * np.std(fs) / np.sqrt(fs.size))
    note = (
        f"median σ of Gaussian fits to {fs.size} false detections (unidentified, no catalogue star near), "
        f"against the identified stars' {s_star:.3g} px: rendered with their own σ, not the PSF's"
    )
    return Estimate(max(s_false, 0.3), sig, "measured", note)


def halo_terms(frames) -> dict:
    """``psf_halo_fraction`` and ``psf_halo_sigma_px`` of the stars' stacked profiles
    (:func:`startrack.app.twin.halo_fit.stacked_halo`); empty when the stack shows no halo (one Gaussian).
    Also ``psf_halo_core_sigma_px``, the fit's core σ (not a scene key: the caller takes it where the
    elliptical fits' σ is wider than the halo)."""
    from startrack.app.twin.halo_fit import MIN_GAIN, stacked_halo

    fit = stacked_halo(frames)
    if fit is None or not fit.kept:
        return {}
    n = (
        f"core + halo Gaussians fitted to the stacked encircled-energy profile of {fit.n_stars} isolated "
        f"identified stars (squared residual {fit.rss_two:.2g} against one Gaussian's {fit.rss_one:.2g}; kept "
        f"above a gain of {MIN_GAIN:g}; core σ {fit.sigma_core_px:.3g} px)"
    )
    return {
        "psf_halo_fraction": Estimate(fit.fraction, None, "measured", n + ": the halo's share of the light"),
        "psf_halo_sigma_px": Estimate(fit.sigma_halo_px, None, "measured", n + ": the halo's σ"),
        "psf_halo_core_sigma_px": Estimate(fit.sigma_core_px, None, "measured", n + ": the core's σ"),
    }


def photometry_terms(frames, gain: float, exposure_s, width_px: int, height_px: int):
    """The fit of :mod:`startrack.app.twin.photometry` on every frame's fitted stars, and its Estimates.

    Returns ``(fit, {"zero_point_e_per_s", "colour_term", "radial_coeffs"})``.
    """
    rate, hp, bv, rho = [], [], [], []
    for f, t in zip(frames, exposure_s):
        if f.psf is None:
            continue
        ok = f.psf.ok
        # the centroider's window flux: what a comparison of real and twin frames measures on both
        rate.append(f.star_flux_adu[ok] * gain / t)
        hp.append(f.star_hp[ok])
        bv.append(f.star_b_v[ok])
        rho.append(field_radius(f.psf.x_px[ok], f.psf.y_px[ok], width_px, height_px))
    if not rate:
        raise ValueError("photometry: no identified star with a PSF fit in any frame")
    fit = fit_photometry(*(np.concatenate(a) for a in (rate, hp, bv, rho)))
    linearity = flux_slope(fit, np.concatenate(hp))
    n = f"robust fit of {fit.n_stars} identified stars' fluxes against Hp (rms {fit.rms_mag:.3f} mag)"
    zp = Estimate(fit.zero_point_e_per_s, fit.sigma_zero_point_e_per_s, "measured", n + "; electrons/s of Hp = 0")
    col = (
        Estimate(fit.colour_term, fit.sigma["c"], "measured", n + " and B-V")
        if "c" in fit.names
        else assumed(0.0, "too few identified stars with a catalogue B-V colour, or too narrow a colour range")
    )
    if "v2" in fit.names:
        vig = Estimate(
            (fit.v2, fit.v4),
            (fit.sigma["v2"], fit.sigma.get("v4", 0.0)),
            "measured",
            n + ": flux residual against ρ" + ("" if "v4" in fit.names else "; v4 not fitted (few stars beyond ρ 0.7)"),
        )
    else:
        vig = assumed((0.0, 0.0), "too few identified stars off-centre to fit the vignetting")
    return fit, {"zero_point_e_per_s": zp, "colour_term": col, "radial_coeffs": vig, "linearity": linearity}


def flux_slope(fit, hp_mag) -> tuple[float, float]:
    """``(s, σ)``: the slope of instrumental magnitude against Hp left after the photometric fit (1 + the
    slope of its residuals): 1 for a linear response, ``1/γ`` roughly for a tone curve of exponent ``1/γ``."""
    r = fit.residual_mag
    ok = np.isfinite(r) & (np.abs(r) <= 3 * max(fit.rms_mag, 0.02))
    if ok.sum() < 5 or np.ptp(hp_mag[ok]) < 1.0:
        return 1.0, float("nan")
    a = np.column_stack([np.ones(ok.sum()), hp_mag[ok]])
    coef, *_ = np.linalg.lstsq(a, r[ok], rcond=None)
    res = r[ok] - a @ coef
    cov = np.linalg.inv(a.T @ a) * float(res @ res) / max(ok.sum() - 2, 1)
    return float(1.0 + coef[1]), float(np.sqrt(cov[1, 1]))


def gamma_term(linearity, tone=None, low_bit: bool = True) -> Estimate:
    """``[output] gamma``: from the forced aperture photometry of the tone curve's fit ``tone``
    (:func:`startrack.app.twin.tone_curve.gamma_estimate`), the flux–magnitude slope ``linearity`` quoted as a
    check; 1, assumed, without a fit.

    The slope is not turned into a gamma: faint detections are biased bright (only the stars that
    fluctuate up pass the threshold), which lowers it on linear frames too (ESA's 16-bit frames: 0.95),
    and one zero point over frames of several gains mixes them (granasat_dmk: 0.81).
    """
    from startrack.app.twin.tone_curve import gamma_estimate

    return gamma_estimate(tone, low_bit, linearity)


def magnitude_terms(frames, fit, gain: float, exposure_s, offsets_mag=None) -> dict:
    """``mag_limit`` (90 % of the identified stars are brighter), ``render_mag_limit`` (the faintest
    detection's Hp-equivalent + margin) and the false stars' count and magnitude range. ``offsets_mag``: each
    frame's zero point against the scene's (mag, > 0: fainter; a folder mixing gains,
    :mod:`startrack.app.twin.frame_gain`), by which its detections' Hp-equivalents are taken."""
    ident = np.concatenate([f.identified_hp for f in frames if f.identified])
    mag_limit = float(np.round(np.percentile(ident, 90) / 0.05) * 0.05)
    off = np.zeros(len(frames)) if offsets_mag is None else np.asarray(offsets_mag, float)

    def hp_equivalent(flux_adu, t, dm):
        fl = np.asarray(flux_adu, float)
        fl = fl[fl > 0]
        return -2.5 * np.log10(fl * gain / t) - fit.z_mag - dm

    rows = [(f, t, dm) for f, t, dm in zip(frames, exposure_s, off) if f.identified]
    det = np.concatenate([hp_equivalent(f.detection_flux_adu, t, dm) for f, t, dm in rows])
    faint = float(np.percentile(det, 98)) if det.size else float(ident.max())
    render = float(np.clip(np.round((max(faint, ident.max()) + RENDER_MARGIN_MAG) / 0.05) * 0.05, mag_limit, 12.0))
    false_n = np.array([f.false_stars_drawn for f in frames if f.identified], float)
    false_m = np.concatenate([hp_equivalent(f.false_flux_adu, t, dm) for f, t, dm in rows] + [np.zeros(0)])
    mean_false = float(np.median(false_n))  # the median: robust to a few frames of another kind
    out = {
        "mag_limit": Estimate(mag_limit, None, "derived", f"90 % of {ident.size} identified stars are brighter"),
        "render_mag_limit": Estimate(
            render,
            None,
            "derived",
            f"faintest detections (98th percentile) reach Hp {faint:.2f} by the zero point; + {RENDER_MARGIN_MAG} mag",
        ),
        "max_count": Estimate(
            int(round(2 * mean_false)),
            float(2 * false_n.std() / np.sqrt(false_n.size)) if false_n.size > 1 else None,
            "derived",
            f"median {mean_false:.1f} {_false_what(frames)} per frame (mean {false_n.mean():.1f}); U[0, max_count] "
            "has the median as its mean",
        ),
    }
    if false_m.size >= 2:
        lo, hi, note = false_magnitude_range(false_m)
        out["false_mag_min"] = Estimate(lo, None, "derived", note)
        out["false_mag_max"] = Estimate(hi, None, "derived", note)
    return out


def _false_what(frames) -> str:
    """What the false-star count counts: the unidentified detections away from catalogue stars, less the twin's
    own (:mod:`startrack.app.twin.false_rate`) once they are known."""
    own = [int(f.twin_false_detections) for f in frames if f.identified]
    what = "unidentified detections away from catalogue stars"
    if not any(own):
        return what
    real = [int(f.false_flux_adu.size) for f in frames if f.identified]
    return (
        f"false stars to draw: the {what} (median {float(np.median(real)):.1f}) less those the twin's own noise and "
        f"hot pixels give with no false star drawn (median {float(np.median(own)):.1f}, "
        "startrack.app.twin.false_rate)"
    )


def false_magnitude_range(mag) -> tuple[float, float, str]:
    """``(mag_min, mag_max, note)``: the uniform range the renderer draws false stars from, with the real false
    detections' median and interquartile range (their Hp-equivalent magnitudes ``mag``, (N,)).

    A uniform over [a, b] has quartiles a + (b − a)/4 and a + 3(b − a)/4: b − a = 2 IQR, centred on the
    median. The 5th–95th percentile range it replaces puts a uniform's median ~0.8 mag brighter than the
    real one where the detections crowd at the faint end (noise peaks near the threshold: feb16's median
    Hp 8.0 in [5.7, 8.7]), so the twin's false stars were brighter, and all detected.
    """
    m = np.asarray(mag, float)
    m = m[np.isfinite(m)]
    q25, q50, q75 = (float(v) for v in np.percentile(m, [25, 50, 75]))
    half = max(q75 - q25, 0.05)  # half the uniform's width is one IQR
    lo, hi = (float(np.clip(np.round(v, 2), -2, 20)) for v in (q50 - half, q50 + half))
    note = (
        f"uniform with the median {q50:.2f} and interquartile range {q75 - q25:.2f} mag of the {m.size} "
        "unidentified detections' Hp-equivalent magnitudes"
    )
    return lo, max(hi, lo), note


def centroid_noise_term(frames) -> Estimate:
    """``[centroid_noise] sigma_arcsec``: the vector level's Eq. 2 σ for this camera.

    The median over identified frames of the solver's RMS angular residual of the identified stars
    after its attitude (and in-frame camera) fit, arcsec: the centroid error plus what the camera
    model leaves, as ``startrack evaluate --level vectors`` draws it (the fit's few free parameters
    make it a slight underestimate).
    """
    r = np.array([getattr(f.result.identification, "residual_rms_arcsec", np.nan) for f in frames if f.identified])
    r = r[np.isfinite(r) & (r > 0)]
    if not r.size:
        return assumed(10.0, "no identified frame's residual: the paper's 10 arcsec")
    sig = float(np.std(r) / np.sqrt(r.size)) if r.size > 1 else None
    note = (
        f"median over {r.size} frame(s) of the identified stars' RMS residual after the attitude fit "
        f"(frames {r.min():.3g}–{r.max():.3g} arcsec): the vector level's centroid error"
    )
    return Estimate(float(np.median(r)), sig, "measured", note)


def identify_sigma_term(frames) -> Estimate:
    """``[identify] assumed_sigma_arcsec``: the σ the identification of the real frames assumed.

    The median over identified frames of the solver's range-search σ (its default from the plate
    scale, times the step of its σ ladder that identified the frame), so that ``startrack evaluate``
    identifies the twin's frames as the real ones were, whatever the centroid error it draws.
    """
    s = np.array(
        [
            (getattr(f.result.identification, "info", None) or {}).get("sigma_arcsec", np.nan)
            for f in frames
            if f.identified
        ],
        float,
    )
    s = s[np.isfinite(s) & (s > 0)]
    if not s.size:
        return assumed(10.0, "no identified frame's σ: the paper's 10 arcsec")
    note = f"median over {s.size} frame(s) of the σ the solver's range searches assumed when it identified them"
    return Estimate(float(np.median(s)), None, "derived", note)


def hot_pixel_terms(hot, n_frames: int) -> tuple[dict, np.ndarray]:
    """The hot-pixel map's note and per-pixel rates (e/s); ``{"hot_pixel_map": Estimate(count)}``."""
    rates = hot.excess  # e/s: each frame's excess ADU × gain / its exposure
    if n_frames == 1:
        note = "one frame: only extreme single-pixel outliers (≥ 50σ above their neighbours) claimed"
    else:
        note = f"single-pixel outliers (≥ 8σ) at the same place in ≥ 80 % of {n_frames} frames"
    return {"hot_pixel_map": Estimate(int(hot.x_px.size), None, "measured", note)}, rates


def jpeg_quality(path) -> int | None:
    """The quality (1-100) of a JPEG's luminance quantisation table against the IJG standard one, or None."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            tables = getattr(im, "quantization", None)
        if not tables:
            return None
        q = np.asarray(tables[min(tables)], float)[:64]
    except Exception:
        return None
    std = np.array(_IJG_LUMA, float)
    scale = float(q.sum() / std.sum() * 100.0)  # sums: independent of the table's order
    quality = (200.0 - scale) / 2.0 if scale <= 100 else 5000.0 / scale
    return int(np.clip(round(quality), 1, 100))


_IJG_LUMA = [
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99,
]  # fmt: skip


FORMATS = {".png": "png", ".tif": "tiff", ".tiff": "tiff", ".fits": "fits", ".fit": "fits", ".fts": "fits"}
FORMATS.update({".jpg": "jpeg", ".jpeg": "jpeg"})


def output_terms(paths, headers, frames, dark_subtract, gamma: Estimate | None = None) -> dict:
    """``[output]``: format, JPEG quality, gamma, rgb, dark subtraction, and the ADC bit depth."""
    suffixes = [Path(p).suffix.lower() for p in paths]
    fmt = max(set(suffixes), key=suffixes.count)
    out = {"file_format": Estimate(FORMATS.get(fmt, "png"), None, "measured", f"the frames are {fmt} files")}
    if FORMATS.get(fmt) == "jpeg":
        qs = [q for q in (jpeg_quality(p) for p, s in zip(paths, suffixes) if s == fmt) if q is not None]
        out["jpeg_quality"] = (
            Estimate(int(np.median(qs)), None, "measured", "from the luminance quantisation table")
            if qs
            else assumed(90, "no quantisation table read")
        )
    out["gamma"] = gamma or assumed(1.0, "tone curve not estimated (a linear response taken)")
    channels = [h.channels for h in headers if h is not None]
    rgb = bool(channels) and int(np.median(channels)) >= 3
    out["rgb"] = Estimate(
        rgb, None, "measured", f"{int(np.median(channels)) if channels else 1} channel(s) in the files"
    )
    out["dark_subtract_adu"] = dark_subtract
    out["bit_depth"] = bit_depth_term(frames, headers)
    return out


def bit_depth_term(frames, headers) -> Estimate:
    """``[sensor] bit_depth``: the fewest of 8, 10, 12, 14, 16 bits that hold the frames' largest value (8 where
    every file stores one byte a sample)."""
    top = max(f.max_adu for f in frames)
    bits = next((b for b in (8, 10, 12, 14, 16) if top <= 2**b - 1), 16)
    bps = [h.bytes_per_sample for h in headers if h is not None]
    if bps and max(bps) == 1:
        bits = 8
    return Estimate(bits, None, "measured", f"largest value in the frames {top:g} ADU")


__all__ = [
    "pooled_psf",
    "centroid_noise_term",
    "identify_sigma_term",
    "optics_terms",
    "photometry_terms",
    "magnitude_terms",
    "hot_pixel_terms",
    "output_terms",
    "flux_slope",
    "false_magnitude_range",
    "gamma_term",
    "bit_depth_term",
    "jpeg_quality",
]
