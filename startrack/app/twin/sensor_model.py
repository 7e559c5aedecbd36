"""The sensor model of a camera twin: the tone curve, the frames in the sensor's linear ADU, and the sensor
fitted there (put under a power-law response where the frames' light shows one).

Steps of :func:`startrack.app.twin.fit.fit_scene`: :func:`tone_curve_fit` (the binned tone curve's γ and the
linearised frames), then :func:`sensor_model` (:mod:`startrack.app.twin.sensor_fit` on those frames, and
:mod:`startrack.app.twin.power_response` for dark-subtracted frames).
"""

from __future__ import annotations

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.power_response import power_response
from startrack.app.twin.sensor_fit import fit_sensor
from startrack.app.twin.terms import bit_depth_term
from startrack.app.twin.tone_curve import response_power_term


def tone_curve_fit(frames, ident, headers, solver, camera, low_bit: bool):
    """``(fit, frames, samples, M, γ)``: the tone curve's fit (:mod:`startrack.app.twin.tone_curve`; None: too few
    stars), the frames in the sensor's linear ADU for the γ the scene gets (:mod:`startrack.app.twin.linear_domain`;
    the frames themselves where it is 1), the identified frames' forced-photometry samples and the file's full
    scale M (ADU), and the γ the scene gets."""
    from startrack.app.twin.tone_curve import gamma_estimate, measure_tone_curve

    full = float(2 ** int(bit_depth_term(frames, headers).value) - 1)
    tone, samples = measure_tone_curve(ident, solver.deep_catalog, camera, full)
    g = float(gamma_estimate(tone, low_bit).value)
    if g == 1.0:
        return tone, frames, samples, full, g
    return tone, linearised(frames, ident, samples, g, full), samples, full, g


def sensor_model(frames, ident, lin_frames, samples, full: float, gamma: float, low_bit: bool, bias_adu):
    """``(frames in linear ADU, sensor estimates, γ, response power warning, power response)``: the sensor fitted
    to the linearised frames. Dark-subtracted frames (no bias given) have it put under their curve
    (:mod:`startrack.app.twin.power_response`): the binned tone curve's γ where that was fitted, else the power of
    the stars' light where it is clearly beyond linear (feb16), which the scene then gets as its γ."""
    sensor = fit_sensor(lin_frames, low_bit, bias_adu)
    power = response_power_term(samples, full, gamma)  # light steeper than the linear twin's (gamma 1 only)
    if bias_adu is not None:
        return lin_frames, sensor, gamma, power, None
    if gamma != 1.0:  # the binned tone curve's: its sensor goes under the curve too
        curve = power_response(ident, Estimate(1.0 / gamma, None, "measured", "the tone curve's"), sensor, full)
        return lin_frames, (sensor if curve is None else curve.sensor), gamma, power, None
    curve = power_response(ident, power, sensor, full)
    if curve is None:
        return lin_frames, sensor, gamma, power, None
    g = float(curve.gamma.value)
    return linearised(frames, ident, samples, g, full), curve.sensor, g, None, curve


def linearised(frames, ident, samples, gamma: float, full: float) -> list:
    """The frames in the sensor's linear ADU for ``gamma`` (each identified one by its own forced-photometry sample)."""
    from startrack.app.twin.linear_domain import linear_frame

    own = {id(f): s for f, s in zip(ident, samples)}
    return [linear_frame(f, gamma, full, own.get(id(f))) for f in frames]


__all__ = ["linearised", "sensor_model", "tone_curve_fit"]
