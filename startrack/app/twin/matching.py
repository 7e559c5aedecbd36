"""Closing the loop: scene terms moved until the centroider measures on the twin what it measures on real frames.

Some terms are defined by what the centroider sees rather than by a model the frames determine: the
PSF σ (real PSFs have wings and trails a Gaussian fit to the core leaves out) and, on 8-bit, JPEG
or dark-subtracted frames, the noise (clipping at 0 and compression make the per-pixel noise no
Gaussian σ). Up to ``n_frames`` twin frames are rendered at the real attitudes (the scene's
``[attitude]``), exposures and sky levels, centroided, and the term moved, up to ``n_iter`` times,
the scene rewritten each time (:func:`match_psf`, :func:`match_noise`).
Nothing changes when the scene cannot be rendered.
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.scene_writer import write_scene


def spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``n <= k``)."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})


def _frame_scene(scene, t: float, sky):
    s = scene if t == scene.sensor.exposure_s else scene.with_section("sensor", exposure_s=t)
    if sky is not None and np.isfinite(sky) and sky != scene.background.sky_e_per_s:
        s = s.with_section("background", sky_e_per_s=max(float(sky), 0.0))
    return s


def twin_frames(scene_path, indices, exposures_s, skies_e_per_s=None):
    """``(image, centroids)`` of the scene's frames ``indices`` (attitude ``i`` of its ``[attitude]`` list),
    each rendered at its real frame's exposure (s) and sky (e⁻/s; None: the scene's); None when the
    scene cannot be rendered."""
    from startrack.centroid import extract_centroids
    from startrack.render import Renderer
    from startrack.scene import load_scene

    try:
        scene = load_scene(scene_path)
        renderers, out = {}, []
        for i in indices:
            t = float(exposures_s[i])
            sky = None if skies_e_per_s is None else skies_e_per_s[i]
            if (t, sky) not in renderers:
                renderers[(t, sky)] = Renderer(_frame_scene(scene, t, sky))
            img = renderers[(t, sky)].render_index(i).image
            out.append((img, extract_centroids(img)))
        return out
    except (ValueError, KeyError, OSError):
        return None


def twin_centroids(scene_path, indices, exposures_s, skies_e_per_s=None):
    """The centroid results of :func:`twin_frames` (None when the scene cannot be rendered)."""
    frames = twin_frames(scene_path, indices, exposures_s, skies_e_per_s)
    return None if frames is None else [c for _, c in frames]


def twin_detection_noise(scene_path, indices, exposures_s, skies_e_per_s=None):
    """(k,) :func:`startrack.app.twin.noise.detection_noise` of :func:`twin_frames` (None: not rendered)."""
    from startrack.app.twin.measure import star_free_mask
    from startrack.app.twin.noise import detection_noise

    frames = twin_frames(scene_path, indices, exposures_s, skies_e_per_s)
    if frames is None:
        return None
    return np.array([detection_noise(img, star_free_mask(c, img.shape)) for img, c in frames], float)


def match_psf(
    scene_path, sections: dict, header: str, ident, exposures_s, n_frames: int = 4, n_iter: int = 3, skies_e_per_s=None
):
    """Move ``[optics] psf_sigma_px`` by the difference of the centroider's σ² (real minus twin).

    The real σ is the median over every identified frame (the twin's varies little between frames).
    """
    est = sections["optics"]["psf_sigma_px"]
    idx = spread(len(ident), n_frames)
    k = len(idx)
    real = float(np.median([f.psf_sigma_centroider_px for f in ident]))
    fitted = sigma = float(est.value)
    for _ in range(n_iter):
        cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s)
        if cents is None:
            return
        sim = float(np.median([c.psf_sigma_px for c in cents]))
        new = float(np.sqrt(max(sigma**2 + real**2 - sim**2, 0.05**2)))
        if abs(new - sigma) < 0.005 * sigma:
            break
        sigma = new
        note = (
            f"{est.note}; fitted core σ {fitted:.4g} px moved to {sigma:.4g} px so that the centroider "
            f"measures the real frames' median σ {real:.3g} px on {k} twin frame(s)"
        )
        sections["optics"]["psf_sigma_px"] = Estimate(sigma, est.sigma, est.status, note)
        write_scene(scene_path, sections, header)


def read_noise_for_ratio(sim_adu, real_adu, read_noise_e: float, gain_e_per_adu: float) -> float:
    """The read noise (e) that brings the median over frames of twin/real noise to 1, predicted from one render.

    Each frame's twin variance is split into the read noise's share ``(r/g)²`` and the rest ``q``
    (sky and dark shot noise, quantisation), which is kept: the twin's noise at read noise ``r'`` is
    predicted as ``sim · sqrt((q + r'²/g²) / (q + r²/g²))`` (proportional to ``r'`` where clipping at 0
    makes the measured noise smaller than the read noise itself, ``q = 0``). The median ratio grows
    with the read noise, so the root is found by bisection; 0 when even no read noise leaves the twin
    noisier than the real frames.
    """
    sim, real = np.asarray(sim_adu, float), np.asarray(real_adu, float)
    g = float(gain_e_per_adu)
    v_read = (float(read_noise_e) / g) ** 2
    rest = np.maximum(sim**2 - v_read, 0.0)
    base = np.maximum(rest + v_read, 1e-300)

    def ratio(r):
        return float(np.median(sim * np.sqrt((rest + (r / g) ** 2) / base) / real))

    if ratio(0.0) >= 1.0:
        return 0.0
    lo, hi = 0.0, g * 4.0 * float(real.max()) * max(1.0, float(np.max(np.sqrt(base) / sim)))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ratio(mid) < 1.0 else (lo, mid)
    return 0.5 * (lo + hi)


def match_noise(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 3,
    skies_e_per_s=None,
    detection: bool = False,
):
    """Move ``[sensor] read_noise_e`` until the median over frames of the twin/real background noise is 1.

    Each twin frame is rendered at its real frame's exposure and sky (``skies_e_per_s``), so the
    ratio is taken pair by pair, as the comparison does (:func:`read_noise_for_ratio`); the read noise
    cannot go below 0, so a twin noisier than the real frames with no read noise left stays as it is.
    The noise is the centroider's per-pixel one, or with ``detection`` the noise its detection sees
    (:func:`startrack.app.twin.noise.detection_noise`: the 3×3 box-filtered image's, where correlated,
    clipped or quantised noise is not in the white ratio to the per-pixel noise).
    """
    est = sections["sensor"]["read_noise_e"]
    g = float(sections["sensor"]["gain_e_per_adu"].value)
    idx = spread(len(ident), n_frames)
    k = len(idx)
    if detection:
        real = np.array([ident[i].detection_noise_adu for i in idx], float)
    else:
        real = np.array([ident[i].result.centroids.noise_adu for i in idx], float)
    start = r = float(est.value)
    tried = []  # (|median ratio - 1|, read noise) of every rendered read noise
    for it in range(n_iter + 1):
        if detection:
            sim = twin_detection_noise(scene_path, idx, exposures_s, skies_e_per_s)
        else:
            cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s)
            sim = None if cents is None else np.array([c.noise_adu for c in cents], float)
        if sim is None:
            break
        ok = (sim > 0) & (real > 0)
        if not ok.any():
            break
        miss = abs(float(np.median(sim[ok] / real[ok])) - 1)
        tried.append((miss, r))
        new = read_noise_for_ratio(sim[ok], real[ok], r, g)
        if it == n_iter or miss < 0.02 or abs(new - r) < 1e-3 * max(r, 1e-3):
            break
        r = new
        _write_read_noise(scene_path, sections, header, est, start, r, k, detection)
    if tried:  # the centroider's noise is quantised on 8-bit frames: keep the best read noise rendered
        best = min(tried)[1]
        if best != r:
            _write_read_noise(scene_path, sections, header, est, start, best, k, detection)


def _write_read_noise(scene_path, sections, header, est, start: float, r: float, k: int, detection=False) -> None:
    what = "detection (3×3 box-filtered) noise" if detection else "background noise"
    note = (
        f"{est.note}; moved from {start:.4g} to {r:.4g} e so that the centroider's {what} on "
        f"{k} twin frame(s), each at its real frame's exposure and sky, is the real frames' (median ratio)"
    )
    sections["sensor"]["read_noise_e"] = Estimate(r, None, est.status, note) if r != start else est
    write_scene(scene_path, sections, header)


def match_background(
    scene_path, sections: dict, header: str, ident, exposures_s, n_frames: int = 8, n_iter: int = 3, skies_e_per_s=None
):
    """Move ``[sensor] bias_adu`` until the median over frames of the twin−real centroider background is 0.

    Only for dark-subtracted frames (``[output] dark_subtract_adu`` > 0): there the background is a
    noise distribution clipped at 0, whose level grows with the noise the other matches set; the bias
    moves the distribution under the clip (a secant on the measured level, slope 1 to start).
    """
    out = sections.get("output", {})
    dark = out.get("dark_subtract_adu")
    if dark is None or float(getattr(dark, "value", dark)) <= 0:
        return
    est = sections["sensor"]["bias_adu"]
    idx = spread(len(ident), n_frames)
    real = np.array([ident[i].result.centroids.background_adu for i in idx], float)
    start = b = float(est.value)
    tried, prev = [], None  # (|median difference|, bias); (bias, difference) of the previous render
    for _ in range(n_iter + 1):
        cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s)
        if cents is None:
            break
        diff = float(np.median(np.array([c.background_adu for c in cents], float) - real))
        tried.append((abs(diff), b))
        if abs(diff) < 0.01 * max(float(np.median(real)), 1.0):
            break
        slope = 1.0
        if prev is not None and abs(b - prev[0]) > 1e-6:
            slope = float(np.clip((diff - prev[1]) / (b - prev[0]), 0.1, 2.0))
        prev = (b, diff)
        b = max(b - diff / slope, 0.0)
        _write_bias(scene_path, sections, header, est, start, b, len(idx))
    if tried and min(tried)[1] != b:
        _write_bias(scene_path, sections, header, est, start, min(tried)[1], len(idx))


def _write_bias(scene_path, sections, header, est, start: float, b: float, k: int) -> None:
    note = (
        f"{est.note}; moved from {start:.4g} to {b:.4g} ADU so that the centroider's background on {k} twin "
        "frame(s), each at its real frame's exposure and sky, is the real frames' (median difference)"
    )
    sections["sensor"]["bias_adu"] = Estimate(b, None, est.status, note) if b != start else est
    write_scene(scene_path, sections, header)


__all__ = [
    "spread",
    "twin_frames",
    "twin_centroids",
    "twin_detection_noise",
    "match_psf",
    "read_noise_for_ratio",
    "match_noise",
]
