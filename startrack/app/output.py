"""The identify JSON object of one frame, format ``startrack.identify/1`` (schema: docs/schema/identify-1.json).

Format 1 keeps the keys scripts read (``image``, ``status``, ``stars[].x/y/flux/hip``, ``attitude.*``,
``timings_ms.*``); every object also names its ``format``, the ``startrack_version`` and the ``config``
that produced it, and the ``camera`` with its lens model and distortion. Values that are not known are
``null`` rather than missing, and no value is NaN (:func:`startrack.io_util.to_jsonable`).
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from startrack.app.solver import FrameResult
from startrack.attitude import quaternion_from_matrix, radec_roll_from_R
from startrack.catalog import vectors_to_radec
from startrack.io_util import to_jsonable

IDENTIFY_FORMAT = "startrack.identify/1"
"""The ``format`` of every identify per-frame object."""


def camera_to_dict(cam) -> dict:
    """The ``camera`` block: pinhole terms (px), field of view (deg), mrcal lens model and its distortion terms."""
    return {
        "focal_length_px": cam.focal_length_px,
        "cx_px": cam.cx_px,
        "cy_px": cam.cy_px,
        "fov_deg": dict(fov_deg_of(cam)),
        "lensmodel": cam.lensmodel,
        "fx_px": cam.fx_px,
        "fy_px": cam.fy_px,
        "distortion": [float(v) for v in cam.distortion],
        "width_px": cam.width_px,
        "height_px": cam.height_px,
    }


_FOV_DEG: dict = {}
"""Fields of view already computed: (lens model, intrinsics, imager size) → ``Camera.fov_deg()``."""


def fov_deg_of(cam) -> dict[str, float]:
    """``cam.fov_deg()`` (deg), computed once per camera (lens model, intrinsics and imager size): every
    frame of a run writes its camera's (~0.3 ms of unprojections a call)."""
    key = (cam.lensmodel, tuple(np.asarray(cam.intrinsics, float).ravel().tolist()), cam.width_px, cam.height_px)
    fov = _FOV_DEG.get(key)
    if fov is None:
        if len(_FOV_DEG) >= 256:
            _FOV_DEG.clear()
        fov = _FOV_DEG[key] = cam.fov_deg()
    return fov


def config_to_dict(config) -> dict | None:
    """A :class:`~startrack.app.solver.SolverConfig` (or any dataclass) as a plain dict; ``None`` stays ``None``."""
    if config is None:
        return None
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    return to_jsonable(dict(config))


def _config_dict(config) -> dict | None:
    """:func:`config_to_dict` without its conversion to plain values (the caller converts)."""
    if config is None:
        return None
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)


def frame_result_to_dict(res: FrameResult, config=None) -> dict:
    """The JSON object of one identified (or failed) frame, format :data:`IDENTIFY_FORMAT`.

    Parameters
    ----------
    res : FrameResult
    config : SolverConfig or dict, optional
        The configuration that produced ``res`` (written as ``config``; ``null`` when not given).
        A :class:`~startrack.app.tracker.TrackResult` adds a ``tracking`` block (:func:`_tracking`).

    Returns
    -------
    dict
        Plain JSON values (no numpy, no NaN).
    """
    from startrack import __version__

    ident = res.identification
    ok = ident is not None and ident.ok
    hips = ident.hip if ident is not None else np.full(res.x_px.size, -1)
    d = {
        "format": IDENTIFY_FORMAT,
        "startrack_version": __version__,
        "config": _config_dict(config),  # made plain with the rest of the object below
        "image": res.name,
        "status": ident.status if ident is not None else "failed",
        "reason": (ident.reason if ident is not None else res.error),
        "method": ident.method if ident else None,
        "n_identified": int(np.count_nonzero(hips >= 0)) if ok else 0,
        "stars": _stars(res, hips, ok),
        "attitude": None,
        "residual_rms_arcsec": None,
        "camera": camera_to_dict(res.camera),
        "camera_fit": None,
    }
    d["obstime_utc"] = res.obstime_utc
    d["observer_velocity_kms"] = None if res.velocity_kms is None else [float(v) for v in res.velocity_kms]
    acc = getattr(ident, "acceptance", None) if ident is not None else None
    d["false_match_probability"] = None if acc is None else float(acc.false_match_probability)
    d["acceptance"] = None if acc is None else acc.to_dict()
    if ok:
        d["attitude"] = _attitude(res)
        d["residual_rms_arcsec"] = float(ident.residual_rms_arcsec)
        if ident.camera_fit is not None:
            d["camera_fit"] = ident.camera_fit.to_dict()
    t = dict(res.timings_ms)
    t["total"] = float(sum(v for k, v in t.items() if "." not in k))
    d["timings_ms"] = {k: round(float(v), 3) for k, v in t.items()}
    tracking = _tracking(res)
    if tracking is not None:
        d["tracking"] = tracking
    return to_jsonable(d)


def _vector(v) -> list[float] | None:
    return None if v is None else [float(x) for x in np.asarray(v, float).ravel()]


def _tracking(res: FrameResult) -> dict | None:
    """The ``tracking`` block of a frame of a stream (:class:`~startrack.app.tracker.TrackResult`), else None.

    ``mode`` (``lost_in_space``, ``track`` or ``none``: no usable stars), ``index`` (frame number in the
    stream), ``time_s`` (s, as fed), ``predicted_from`` (the frame a tracked prediction started from),
    ``window_px`` (px), the body rate (camera axes) ``rate_deg_s`` and its 1σ ``rate_sigma_deg_s`` (deg/s),
    or ``rate_deg_per_frame`` / ``rate_sigma_deg_per_frame`` when the frames' interval is unknown; null
    when not estimated (fewer than two frames identified in a row).
    """
    tracker = sys.modules.get("startrack.app.tracker")  # a TrackResult exists only once it is imported
    if tracker is None or not isinstance(res, tracker.TrackResult):
        return None
    return {
        "mode": res.mode,
        "index": int(res.index),
        "time_s": None if res.time_s is None else float(res.time_s),
        "predicted_from": None if res.predicted_from is None else int(res.predicted_from),
        "window_px": None if res.window_px is None else float(res.window_px),
        "rate_deg_s": _vector(res.rate_deg_s),
        "rate_sigma_deg_s": _vector(res.rate_sigma_deg_s),
        "rate_deg_per_frame": _vector(res.rate_deg_per_frame),
        "rate_sigma_deg_per_frame": _vector(res.rate_sigma_deg_per_frame),
    }


def _stars(res: FrameResult, hips: np.ndarray, ok: bool) -> list[dict]:
    """Per-centroid objects: x, y (px), flux (ADU), hip (or null), mag (Hp of the identified star, or null)."""
    mags = {}
    if ok:
        ids = hips[hips >= 0]
        mags = dict(zip(ids.tolist(), res.catalog.mag[res.catalog.rows_of(ids)].tolist()))
    return [
        {
            "x": float(x),
            "y": float(y),
            "flux": float(f),
            "hip": (int(h) if h >= 0 else None),
            "mag": mags.get(int(h)) if h >= 0 else None,
        }
        for x, y, f, h in zip(res.x_px, res.y_px, res.flux, hips)
    ]


def _attitude(res: FrameResult) -> dict:
    """The ``attitude`` block of an identified frame: optical axis RA/Dec/roll, image centre RA/Dec, covariance."""
    ident = res.identification
    R = np.asarray(ident.R_cam_icrs)
    ra, dec, roll = radec_roll_from_R(R)
    cam = res.solved_camera
    centre = R.T @ cam.unproject(np.array(cam.center_px))
    cra, cdec = vectors_to_radec(centre)
    a = {
        "R_cam_icrs": R.tolist(),
        "quaternion_wxyz": quaternion_from_matrix(R).tolist(),
        "ra_deg": ra,
        "dec_deg": dec,
        "roll_deg": roll,
        "center_ra_deg": float(np.degrees(cra)),
        "center_dec_deg": float(np.degrees(cdec)),
        "fov_deg": fov_deg_of(cam)["horizontal"],
    }
    cov = ident.attitude_covariance_arcsec2
    if cov is not None:
        c = np.asarray(cov, float)
        a["covariance_arcsec2"] = c.tolist()
        a["sigma_boresight_arcsec"] = float(np.sqrt(max(c[0, 0] + c[1, 1], 0.0)))
        a["sigma_roll_arcsec"] = float(np.sqrt(max(c[2, 2], 0.0)))
        a["marginal_over"] = res.marginal_over
    else:
        a.update(covariance_arcsec2=None, sigma_boresight_arcsec=None, sigma_roll_arcsec=None)
    return a


__all__ = ["frame_result_to_dict", "camera_to_dict", "config_to_dict", "IDENTIFY_FORMAT"]
