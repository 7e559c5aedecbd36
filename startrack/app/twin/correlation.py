"""The noise's correlation between neighbouring pixels: measured on the real frames, matched on the twin.

Demosaiced, resampled, compressed or smoothed frames carry noise that neighbouring pixels share. The
centroider detects on a 3×3 box-filtered image against the filtered image's own noise, so at one
per-pixel σ correlated noise raises the detection threshold and a white-noise twin detects fainter
stars than the real frames. The measure is ``R_3`` (:func:`startrack.app.twin.noise.block_ratios`:
9 × the variance of 3×3 block means over the per-pixel variance, 1 for white noise) on each frame's
star-free tiles; the twin's term is ``[sensor] noise_correlation_px``, the σ of the Gaussian that
correlates the renderer's noise (:mod:`startrack.render.correlated`, whose ``block_ratio`` is the
model's ``R_3``).

:func:`correlation_term` inverts the frames' median ``R_3`` through the model (the first estimate);
:func:`match_correlation` then renders twin frames at the real attitudes, exposures and skies and
moves the σ until the twin's measured ``R_3`` is the real frames' (quantisation to few ADU, clipping
at 0 and faint stars below the detection limit change the measured ratio on both alike).
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.scene_writer import write_scene

#: an R_3 excess over 1 below this (or below 3σ) is taken as white noise: the term stays 0
MIN_EXCESS = 0.03
#: the box of the centroider's detection filter (``extract_centroids(filter_px=3)``)
BOX_PX = 3


#: the side of the star-free tiles R_3 is measured on (:func:`startrack.app.twin.noise.block_variances`)
TILE_PX = 30
#: the largest correlation σ the inversion looks for, px (the scene key's bound is 4)
MAX_SIGMA_PX = 3.0


def tile_model_ratio(sigma_px: float, m: int = BOX_PX, tile_px: int = TILE_PX) -> float:
    """The ``R_m`` that :func:`startrack.app.twin.noise.median_block_ratio` measures on the renderer's noise
    correlated by ``sigma_px`` (:mod:`startrack.render.correlated`), row and column means of each tile removed.

    The kernel's covariance is separable, ``A ⊗ A`` (``A`` the Toeplitz matrix of ``a(d)``), and so is the
    detrending, ``Q ⊗ Q`` with ``Q = I - 11ᵀ/t``; with ``M`` the (t/m × t) block-averaging matrix the
    expected pixel variance is ``(tr(QAQ)/t)²`` and the block means' ``(tr(MQAQMᵀ)/(t/m))²``.
    """
    from scipy.linalg import toeplitz

    from startrack.render.correlated import autocorrelation_1d

    t = int(tile_px) // m * m
    nb = t // m
    a = toeplitz(autocorrelation_1d(sigma_px, t - 1))
    q = np.eye(t) - 1.0 / t
    qaq = q @ a @ q
    mm = np.kron(np.eye(nb), np.full((1, m), 1.0 / m))
    return float(m * m * (np.trace(mm @ qaq @ mm.T) / nb) ** 2 / (np.trace(qaq) / t) ** 2)


def _model_ratio(sigma_px: float) -> float:
    return tile_model_ratio(sigma_px)


def _sigma_for(ratio: float) -> float:
    """The σ (px) whose :func:`tile_model_ratio` is ``ratio`` (bisection; 0 at or below white's)."""
    r = float(ratio)
    if not np.isfinite(r) or r <= _model_ratio(0.0):
        return 0.0
    if r >= _model_ratio(MAX_SIGMA_PX):
        return MAX_SIGMA_PX
    lo, hi = 0.0, MAX_SIGMA_PX
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _model_ratio(mid) < r else (lo, mid)
    return 0.5 * (lo + hi)


def real_block_ratio(frames) -> tuple[float, float, int]:
    """``(median R_3 over frames, its 1σ, frames)``: σ from the frames' scatter (``1.2533 · sd / √n``),
    never below the median of the frames' own tile σ over √n; NaN without measured frames."""
    r = np.array([f.block_ratio3 for f in frames], float)
    s = np.array([f.block_ratio3_sigma for f in frames], float)
    ok = np.isfinite(r)
    if not ok.any():
        return float("nan"), float("nan"), 0
    r, s = r[ok], s[ok]
    n = r.size
    own = float(np.median(s[np.isfinite(s)])) / np.sqrt(n) if np.isfinite(s).any() else 0.0
    scatter = 1.2533 * float(np.std(r, ddof=1)) / np.sqrt(n) if n > 1 else 0.0
    return float(np.median(r)), max(scatter, own), n


def correlation_term(frames) -> Estimate:
    """``[sensor] noise_correlation_px`` from the frames' ``R_3`` through the renderer's model (± 1σ)."""
    from startrack.app.twin.estimate import assumed

    r, sr, n = real_block_ratio(frames)
    if n == 0:
        return assumed(0.0, "no star-free tiles to measure the noise correlation on: white noise")
    base = (
        f"R_3 = 9 var(3×3 block means)/var(pixels) = {r:.3f} ± {sr:.2g} on star-free {TILE_PX}-px tiles "
        f"(row and column means removed; white noise {_model_ratio(0.0):.3f}), median of {n} frame(s)"
    )
    if r - _model_ratio(0.0) < max(MIN_EXCESS, 3.0 * sr):
        return Estimate(0.0, None, "measured", base + ": white within the measurement")
    s = _sigma_for(r)
    lo, hi = _sigma_for(r - sr), _sigma_for(r + sr)
    note = base + "; the Gaussian σ whose model R_3, measured alike, is that"
    return Estimate(s, 0.5 * (hi - lo), "measured", note)


def twin_block_ratios(
    scene_path,
    indices,
    exposures_s,
    skies_e_per_s=None,
    sigma_px: float | None = None,
    rates_deg_per_s=None,
    scales=None,
):
    """``R_3`` of the scene's frames ``indices``, each rendered at its real frame's exposure and sky (as
    :func:`startrack.app.twin.matching.twin_centroids`), ``sigma_px`` replacing the scene's
    ``noise_correlation_px`` when given; (k,) float, or None when the scene cannot be rendered."""
    from startrack.app.twin.matching import _frame_scene, frame_key
    from startrack.app.twin.measure import star_free_mask
    from startrack.app.twin.noise import median_block_ratio
    from startrack.centroid import extract_centroids
    from startrack.render import Renderer
    from startrack.scene import load_scene

    try:
        scene = load_scene(scene_path)
        if sigma_px is not None:
            scene = scene.with_section("sensor", noise_correlation_px=float(sigma_px))
        renderers, out = {}, []
        for i in indices:
            key = frame_key(exposures_s, skies_e_per_s, rates_deg_per_s, i, scales)
            if key not in renderers:
                renderers[key] = Renderer(_frame_scene(scene, *key))
            img = np.asarray(renderers[key].render_index(i).image, float)
            mask = star_free_mask(extract_centroids(img), img.shape)
            out.append(median_block_ratio(img, mask, BOX_PX, TILE_PX)[0])
        return np.asarray(out, float)
    except (ValueError, KeyError, OSError):
        return None


def next_sigma(real: float, white_twin: float, twin: float, sigma_px: float) -> float:
    """The σ predicted to bring the twin's ``R_3`` to ``real``.

    The twin's measured ratio is taken as ``white_twin + d · (R_model(σ) - R_model(0))``:
    ``white_twin`` what a white-noise twin measures (faint stars, quantisation), ``d`` how much of the
    model's excess the measurement keeps (from ``twin`` measured at ``sigma_px``; 1 at σ = 0).
    """
    white_model = _model_ratio(0.0)
    excess = _model_ratio(sigma_px) - white_model
    d = (twin - white_twin) / excess if sigma_px > 0 and excess > 1e-6 else 1.0
    d = float(np.clip(d, 0.2, 2.0))
    return _sigma_for(white_model + (real - white_twin) / d)


def match_correlation(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 4,
    n_iter: int = 3,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
):
    """Move ``[sensor] noise_correlation_px`` until the twin's median ``R_3`` is the real frames' (module docstring).

    Renders ``n_frames`` twin frames white once, then at up to ``n_iter`` values of σ (:func:`next_sigma`),
    keeps the σ whose twin ratio came closest and rewrites the scene with it. Nothing changes when the
    real frames' noise is white within the measurement or the scene cannot be rendered.
    """
    from startrack.app.twin.matching import spread

    est = sections["sensor"].get("noise_correlation_px")
    real, sr, n = real_block_ratio(ident)
    if est is None or n == 0 or float(est.value) <= 0:
        return
    idx = spread(len(ident), n_frames)
    white = twin_block_ratios(scene_path, idx, exposures_s, skies_e_per_s, 0.0, rates_deg_per_s, scales=scales)
    if white is None or not np.isfinite(white).any():
        return
    w = float(np.nanmedian(white))
    tried = [(abs(w - real), 0.0, w)]
    sigma = next_sigma(real, w, w, 0.0)
    for _ in range(n_iter):
        got = twin_block_ratios(scene_path, idx, exposures_s, skies_e_per_s, sigma, rates_deg_per_s, scales=scales)
        if got is None or not np.isfinite(got).any():
            break
        t = float(np.nanmedian(got))
        tried.append((abs(t - real), sigma, t))
        if abs(t - real) <= max(0.01, sr):
            break
        new = next_sigma(real, w, t, sigma)
        if abs(new - sigma) < 0.005:
            break
        sigma = new
    _, best, twin = min(tried)
    note = (
        f"{est.note}; moved from {float(est.value):.3g} to {best:.3g} px so that {len(idx)} twin frame(s), "
        f"each at its real frame's exposure and sky, measure R_3 = {twin:.3f} (real {real:.3f}, white twin {w:.3f})"
    )
    sections["sensor"]["noise_correlation_px"] = Estimate(best, est.sigma, est.status, note)
    write_scene(scene_path, sections, header)


__all__ = [
    "MIN_EXCESS",
    "tile_model_ratio",
    "real_block_ratio",
    "correlation_term",
    "twin_block_ratios",
    "next_sigma",
    "match_correlation",
]
