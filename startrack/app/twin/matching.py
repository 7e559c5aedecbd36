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


def twin_centroids(scene_path, indices, exposures_s, skies_e_per_s=None):
    """Centroid results of the scene's frames ``indices`` (attitude ``i`` of its ``[attitude]`` list),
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
            out.append(extract_centroids(renderers[(t, sky)].render_index(i).image))
        return out
    except (ValueError, KeyError, OSError):
        return None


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


def match_noise(
    scene_path, sections: dict, header: str, ident, exposures_s, n_frames: int = 4, n_iter: int = 3, skies_e_per_s=None
):
    """Move ``[sensor] read_noise_e`` until the centroider's background noise (ADU) matches the real frames'.

    The read noise takes the difference of the variances (in ADU² times gain²); it cannot go below 0,
    so a twin noisier than the real frames with no read noise left stays as it is.
    """
    est = sections["sensor"]["read_noise_e"]
    g = float(sections["sensor"]["gain_e_per_adu"].value)
    idx = spread(len(ident), n_frames)
    k = len(idx)
    real = float(np.median([ident[i].result.centroids.noise_adu for i in idx]))
    start = r = float(est.value)
    sim = float("nan")
    for _ in range(n_iter):
        cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s)
        if cents is None:
            return
        sim = float(np.median([c.noise_adu for c in cents]))
        if sim <= 0 or abs(sim - real) < 0.02 * real:
            break
        # the centroider's noise is not linear in σ on clipped frames: scale the read noise's share
        var_r = (r / g) ** 2
        var_new = var_r + sim**2 * ((real / sim) ** 2 - 1)
        if var_new < 0 and var_r == 0:
            break
        r = float(g * np.sqrt(max(var_new, 0.0)) if var_new > 0 else r * real / sim)
        note = (
            f"{est.note}; moved from {start:.4g} to {r:.4g} e so that the centroider measures the real "
            f"frames' noise {real:.3g} ADU on {k} twin frame(s)"
        )
        sections["sensor"]["read_noise_e"] = Estimate(r, None, est.status, note)
        write_scene(scene_path, sections, header)


__all__ = ["spread", "twin_centroids", "match_psf", "match_noise"]
