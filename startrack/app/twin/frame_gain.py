"""Frames of one folder at different gains: each frame's zero point against the scene's, for the twin's replay.

A folder can mix camera settings (granasat_dmk: 1–30 s at several gains; the same field at gain 700, 870
and max differs by 1.5 mag): one scene holds one zero point, so a twin frame of a higher-gain real frame
renders its stars too faint, and detects fewer of them (granasat_dmk's twin: 0.31× the real detections on
cygnus_02sec, 0.28× on sagittarius_02sec_gainmax, whose stars are 0.8 and 2.0 mag brighter than the median
frame's). Each frame's offset is measured by the tone curve's forced aperture photometry of its isolated
catalogue stars (:func:`startrack.app.twin.tone_curve.frame_offsets_mag`: light per catalogue flux and per
second against the median frame's; without a detection selection, and on the bright-background frames too,
whose PSF stars are all saturated; a frame with too few usable bins takes its photometric residual), and the
twin renders frame ``i`` with the zero point times
``10**(−0.4 Δm_i)`` (:func:`startrack.app.twin.matching.frame_key`, the replay's ``frames[].zero_point_scale``).
Only where the frames differ: the offsets' robust spread above :data:`MIN_SPREAD_MAG` (a folder of one
setting keeps one zero point: its offsets are photometric noise and sky transparency); a frame whose
offset is not measured keeps the scene's (scale 1).
"""

from __future__ import annotations

import numpy as np

#: the frames' offsets must spread by more than this (mag, 1.4826 × MAD) for per-frame zero points
MIN_SPREAD_MAG = 0.25


def frame_residuals(frames, fit) -> list:
    """Per frame, its PSF stars' residuals of the photometric fit ``fit`` (mag, (n_i,) with NaN where a star was
    not fitted; None for a frame without PSF fits): :func:`startrack.app.twin.terms.photometry_terms` stacks the
    frames' PSF stars in order."""
    res = np.asarray(getattr(fit, "residual_mag", np.zeros(0)), float)
    out, k = [], 0
    for f in frames:
        if f.psf is None:
            out.append(None)
            continue
        n = int(np.count_nonzero(f.psf.ok))
        out.append(res[k : k + n])
        k += n
    return out


def photometric_offsets_mag(frames, fit) -> np.ndarray:
    """(n,) each frame's median residual of the photometric fit ``fit`` (mag, > 0: fainter than the scene's zero
    point, :func:`frame_residuals`); NaN with fewer than 3 stars."""
    out = np.full(len(frames), np.nan)
    for i, r in enumerate(frame_residuals(frames, fit)):
        r = np.zeros(0) if r is None else r[np.isfinite(r)]
        if r.size >= 3:
            out[i] = float(np.median(r))
    return out


def frame_scales(
    samples, exposures_s, full_adu: float, gamma: float = 1.0, reference_mag=None
) -> tuple[list | None, np.ndarray | None, dict]:
    """``(scales, offsets, report)``: per frame of ``samples`` (:class:`~startrack.app.twin.tone_curve.FrameSample`
    or None, aligned with ``exposures_s``, s) its zero-point scale (1 where unmeasured) and offset (mag, 0 where
    unmeasured), or None, None where the frames do not differ (module docstring). The offsets are taken
    against the median frame's, then shifted onto the scene's zero point by ``reference_mag`` (the frames'
    photometric residuals, :func:`photometric_offsets_mag`: the median difference over the frames that have
    both), which also gives the offset of a frame without one of its own. The report: the offsets (mag, None
    where unmeasured), their σ and spread, whether used."""
    from startrack.app.twin.tone_curve import frame_offsets_mag

    dm, sig = frame_offsets_mag(samples, exposures_s, full_adu, gamma)
    ok = np.isfinite(dm)
    spread = float(1.4826 * np.median(np.abs(dm[ok] - np.median(dm[ok])))) if ok.sum() >= 3 else float("nan")
    used = bool(np.isfinite(spread) and spread > MIN_SPREAD_MAG)
    if reference_mag is not None:
        ref = np.asarray(reference_mag, float)
        both = ok & np.isfinite(ref)
        if both.any():
            dm = dm - float(np.median(dm[both] - ref[both]))
            fill = ~ok & np.isfinite(ref)  # no forced offset (too few usable bins): the photometric residual's
            dm[fill], ok = ref[fill], ok | fill
    report = {
        "offsets_mag": [float(v) if np.isfinite(v) else None for v in dm],
        "sigma_mag": [float(v) if np.isfinite(v) else None for v in sig],
        "spread_mag": spread if np.isfinite(spread) else None,
        "min_spread_mag": MIN_SPREAD_MAG,
        "used": used,
    }
    if not used:
        return None, None, report
    off = np.where(ok, dm, 0.0)
    return [float(10.0 ** (-0.4 * v)) for v in off], off, report


__all__ = ["frame_scales", "frame_residuals", "photometric_offsets_mag", "MIN_SPREAD_MAG"]
