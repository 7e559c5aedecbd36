"""A frame's measurements moved from the file's units to the sensor's linear ADU, for a tone curve γ ≠ 1.

The renderer applies ``[output] gamma`` after the sensor (startrack.render.output): the scene's sensor,
sky and zero point terms are linear ADU and electrons. Where fit-scene writes a γ ≠ 1
(:mod:`startrack.app.twin.tone_curve`), the measurements those terms are fitted from
(:func:`startrack.app.twin.sensor_fit.fit_sensor`, :func:`~startrack.app.twin.sensor_fit.sky_and_gradient`,
:func:`startrack.app.twin.terms.photometry_terms`, ``magnitude_terms``, the hot pixels' rates) are
linearised first (:func:`linear_frame`): levels ``v`` by ``L(v) = M (v/M)**γ``, slopes, noises and
single-pixel excesses by the local derivative ``L'(v)`` at the frame's background level, and star fluxes
by the frame's own light-to-light relation of its catalogue stars' apertures, file against linearised
(:func:`flux_mapping`: a faint star on a bright background scales by ``L'`` there, a bright one by more).
What the centroider sees on real and twin frames alike (its σ, the detection noise, box and window
light, the background level) stays in file units: those terms are matched through the rendered tone curve
(:mod:`startrack.app.twin.matching`, :mod:`startrack.app.twin.halo_match`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from startrack.app.twin.tone_curve import aperture_light, linearise

#: stars per group of the light-to-light relation
GROUP = 8


def slope_at(level_adu: float, gamma: float, full_adu: float) -> float:
    """``L'(v) = γ (v/M)**(γ−1)``: linear ADU per file ADU at the level ``v`` (kept above 0.5 ADU)."""
    v = max(float(level_adu), 0.5)
    return float(gamma * (v / float(full_adu)) ** (gamma - 1.0))


def flux_mapping(sample, gamma: float, full_adu: float, level_adu: float):
    """A function of file-unit aperture light (ADU, array) to linear ADU: the ratio linearised/file light of the
    frame's catalogue stars (``sample``, :class:`~startrack.app.twin.tone_curve.FrameSample`; groups of
    :data:`GROUP` by file light, medians) interpolated in ln light, held at the ends; ``L'`` at the frame's
    level ``level_adu`` where fewer than two groups are measured."""
    const = slope_at(level_adu, gamma, full_adu)
    if sample is None:
        return lambda f: np.asarray(f, float) * const
    x, nx = aperture_light(sample, 1.0, full_adu)
    y, _ = aperture_light(sample, gamma, full_adu)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 3.0 * nx) & (y > 0)
    order = np.argsort(x[ok])
    lx, lr = np.log(x[ok][order]), np.log(y[ok][order] / x[ok][order])
    groups = [slice(i, i + GROUP) for i in range(0, lx.size - GROUP + 1, GROUP)]
    if len(groups) < 2:
        return lambda f: np.asarray(f, float) * const
    gx = np.array([np.median(lx[g]) for g in groups])
    gr = np.array([np.median(lr[g]) for g in groups])

    def mapped(f):
        f = np.asarray(f, float)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.interp(np.log(np.maximum(f, 1e-12)), gx, gr)
        return f * np.exp(r)

    return mapped


def linear_frame(fm, gamma: float, full_adu: float, sample=None):
    """A copy of the :class:`~startrack.app.twin.measure.FrameMeasurement` ``fm`` in linear ADU (module
    docstring); ``fm`` itself when ``gamma`` is 1."""
    if gamma == 1.0:
        return fm
    M = float(full_adu)
    level = fm.plane.level_adu if fm.plane is not None else fm.level_median_adu
    d = slope_at(level, gamma, M)
    change = {
        "level_median_adu": float(linearise(fm.level_median_adu, gamma, M)),
        "level_q84_adu": float(linearise(fm.level_q84_adu, gamma, M)),
        "noise_adu": float(fm.noise_adu) * d,
        "hot_candidates": (fm.hot_candidates[0], np.asarray(fm.hot_candidates[1], float) * d),
    }
    if fm.tiles is not None:
        m = np.asarray(fm.tiles.mean_adu, float)
        dm = gamma * (np.maximum(m, 0.5) / M) ** (gamma - 1.0)
        change["tiles"] = dataclasses.replace(
            fm.tiles, mean_adu=linearise(m, gamma, M), var_adu2=np.asarray(fm.tiles.var_adu2, float) * dm**2
        )
    if fm.plane is not None:
        p = fm.plane
        change["plane"] = dataclasses.replace(
            p,
            level_adu=float(linearise(p.level_adu, gamma, M)),
            slope_x_adu=p.slope_x_adu * d,
            slope_y_adu=p.slope_y_adu * d,
            sigma=tuple(float(s) * d for s in p.sigma),
            rms_adu=p.rms_adu * d,
        )
    light = flux_mapping(sample, gamma, M, level)
    for key in ("star_flux_adu", "detection_flux_adu", "false_flux_adu"):
        change[key] = light(getattr(fm, key))
    return dataclasses.replace(fm, **change)


__all__ = ["slope_at", "flux_mapping", "linear_frame"]
