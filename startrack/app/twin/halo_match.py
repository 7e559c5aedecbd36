"""Closing the loop on a PSF with wings: core σ, halo share and zero point moved together.

Where the real stars' stacked profiles show a halo (:mod:`startrack.app.twin.halo_fit`), three numbers
set what the centroider sees of a twin star: the core σ (its windowed σ on the bright stars), the halo
share h (how much of a faint star's light the detection's 3×3 box holds) and the zero point (the
centroider's window flux). :func:`match_halo` renders up to ``n_frames`` twin frames at the real frames'
attitudes, exposures, skies and trails and moves, each step, the core σ by the difference of the
centroider's σ² (real minus twin, pair by pair, as :func:`startrack.app.twin.matching.match_psf`), h by a
secant of the box's miss less the window's (star by star, the same catalogue stars,
:func:`startrack.app.twin.matching.paired_misses`) against logit h, and the zero point by the window's
miss; the step whose misses, each over what the comparison allows it (:func:`miss_score`), came closest
is kept. The halo's σ stays the stacked profile's.
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.compare import TARGETS
from startrack.app.twin.estimate import Estimate
from startrack.app.twin.matching import paired_misses, spread, twin_box_stars
from startrack.app.twin.scene_writer import write_scene

H_MIN, H_MAX = 0.01, 0.95


def _logit(h: float) -> float:
    return float(np.log(h / (1.0 - h)))


def _step_fraction(h: float, miss_d: float, slope: float) -> float:
    """The halo share after a step of ``-miss_d / slope`` (at most ±1) in logit h, within [H_MIN, H_MAX]."""
    z = _logit(float(np.clip(h, H_MIN, H_MAX))) - float(np.clip(miss_d / slope, -1.0, 1.0))
    return float(np.clip(1.0 / (1.0 + np.exp(-z)), H_MIN, H_MAX))


#: the box's miss (mag) taken as much as the detections' 25 % target: a detection limit 0.25 mag off moves a
#: count of stars by about a quarter
BOX_MISS_MAG = 0.25


def miss_score(sigma_ratio: float, box_miss_mag: float, window_miss_mag: float) -> float:
    """The largest of a try's misses, each over what the comparison allows it (:data:`TARGETS`): the centroider's
    σ ratio against ``psf_sigma_px``'s, the window's miss (the zero point) against ``zero_point_mag``'s and
    the box's (what detection sees) against :data:`BOX_MISS_MAG`. Tries are ranked by it: misses in different
    units do not rank alike (feb16: the box's 0.17–0.33 mag, out of reach with h at its bound, had ranked
    above a centroider's σ 1.17× the real one)."""
    return max(
        abs(sigma_ratio - 1.0) / TARGETS["psf_sigma_px"],
        abs(window_miss_mag) / TARGETS["zero_point_mag"],
        abs(box_miss_mag) / BOX_MISS_MAG,
    )


def match_halo(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 6,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
) -> None:
    """Move ``[optics] psf_sigma_px``, ``psf_halo_fraction`` and ``[sensor] zero_point_photons_per_s`` (module
    docstring). Nothing changes with fewer than 5 stars in common or when the scene cannot be rendered."""
    opt, sen = sections["optics"], sections["sensor"]
    est_s, est_h, zp_est = opt["psf_sigma_px"], opt["psf_halo_fraction"], sen["zero_point_photons_per_s"]
    halo_sigma = float(opt["psf_halo_sigma_px"].value)
    idx = spread(len(ident), n_frames)
    radii = [int(f.concentration_radius_px) for f in ident]
    limits = [float(np.max(f.identified_hp)) if np.size(f.identified_hp) else np.inf for f in ident]
    real_i = np.array([ident[i].psf_sigma_centroider_px for i in idx], float)
    real = float(np.median(real_i))
    sigma, h, zp = min(float(est_s.value), halo_sigma), float(est_h.value), float(zp_est.value)
    tried, prev = [], None  # (miss_score, σ, h, zp, σ ratio, box miss, window miss, n); (logit h, box − window)
    for _ in range(n_iter):
        over = {"optics": {"psf_sigma_px": sigma, "psf_halo_fraction": h}, "sensor": {"zero_point_photons_per_s": zp}}
        twin = twin_box_stars(
            scene_path, idx, radii, exposures_s, skies_e_per_s, rates_deg_per_s, limits, scales=scales, **over
        )
        if twin is None:
            break
        miss_b, miss_w, n, _ = paired_misses(ident, idx, twin)
        if n < 5:
            break
        q = float(np.median(np.array([t["psf_sigma_px"] for t in twin], float) / real_i))
        miss_d = miss_b - miss_w
        tried.append((miss_score(q, miss_b, miss_w), sigma, h, zp, q, miss_b, miss_w, n))
        if tried[-1][0] < 0.2:  # every miss within a fifth of what it is allowed
            break
        slope = 1.0
        if prev is not None and abs(_logit(h) - prev[0]) > 1e-3:
            slope = float(np.clip((miss_d - prev[1]) / (_logit(h) - prev[0]), 0.1, 5.0))
        prev = (_logit(h), miss_d)
        sigma = float(np.clip(np.sqrt(max(sigma**2 + real**2 - (q * real) ** 2, 0.01)), 0.1, halo_sigma))
        h = _step_fraction(h, miss_d, slope)
        zp = zp * 10.0 ** (0.4 * miss_w)
    if not tried:
        return
    _, s_best, h_best, zp_best, q, mb, mw, n = min(tried)
    what = (
        f"with the halo (σ {halo_sigma:.3g} px) so that {len(idx)} twin frame(s), pair by pair, give the "
        f"centroider's σ (twin/real median {q:.3f}) and, star by star ({n} stars in both), the detection's 3×3 "
        f"box (twin − real median {mb:+.3f} mag) and the centroider's window ({mw:+.3f} mag) what the real "
        f"frames give them"
    )
    opt["psf_sigma_px"] = Estimate(
        s_best,
        est_s.sigma,
        est_s.status,
        f"{est_s.note}; core moved from {float(est_s.value):.4g} to {s_best:.4g} px {what}",
    )
    opt["psf_halo_fraction"] = Estimate(
        h_best, est_h.sigma, est_h.status, f"{est_h.note}; moved from {float(est_h.value):.3g} to {h_best:.3g} {what}"
    )
    sen["zero_point_photons_per_s"] = Estimate(
        zp_best,
        zp_est.sigma,
        zp_est.status,
        f"{zp_est.note}; moved from {float(zp_est.value):.4g} to {zp_best:.4g} e/s {what}",
    )
    # the false stars keep their magnitudes: they take the PSF's shape (halo included), so the zero point that gives
    # the catalogue stars' window flux gives theirs too (their magnitudes are the detections' window fluxes)
    write_scene(scene_path, sections, header)


__all__ = ["match_halo"]
