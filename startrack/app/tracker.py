"""Tracking mode: a stream of frames identified from the previous attitude and the body rate.

A :class:`Tracker` wraps a :class:`~startrack.app.solver.Solver`. The first
frame, and every frame after lock was lost, is identified lost-in-space
(:meth:`Solver.identify_centroids`). Once two frames are identified, the body
rate is estimated from their attitudes and each new frame is predicted: the
last attitude propagated with that rate, through the camera of the last
lost-in-space answer (its in-frame fit carried forward), and identified by
:func:`startrack.identify.track.match_predicted` within a window sized from the
propagated uncertainty. Every answer, tracked or not, passes a false-match test
before it is reported (:mod:`startrack.identify.acceptance`); a frame without
usable stars or with a rejected answer is reported failed and the next frame is
identified lost-in-space. Conventions (pixels, ``R_cam_icrs``): docs/architecture.md.

Body rate
---------
``ω`` (rad/s, camera axes) is the camera's angular velocity with respect to
ICRS, so that a fixed star's camera-frame direction moves as ``db/dt = -ω × b``
and, for a rate constant in camera axes, ``R(t + Δt) = exp(-[ω Δt ×]) R(t)``.
It is estimated from the two last identified frames as
``ω = -log(R₂ R₁ᵀ) / Δt`` with covariance ``(C₁ + C₂) / Δt²`` (their attitude
covariances given the camera, ``relative_attitude_covariance_arcsec2``: the camera's own error
is common to the frames and cancels). A tracked answer's ``attitude_covariance_arcsec2`` is its
fit's plus the camera's part of the lost-in-space answer's (its covariance less Wahba's for its
stars with the camera known), which the carried camera passes on to every frame unchanged. ``Δt`` comes
from the frames' ``time_s`` when both have one, else from ``Tracker(dt_s=...)`` times the frame
count between them; without either the interval is one frame, assumed constant, and the rate is
per frame.

The false-match test of a tracked answer
----------------------------------------
Lost-in-space builds its hypothesis from three of the frame's stars, so three
matches are free (:func:`startrack.identify.acceptance.free_matches`) and every
hypothesis tried counts. A tracked frame's hypothesis is the predicted attitude:
it was fixed before the frame was seen (one hypothesis), and under the null
hypothesis (centroids scattered at random) each predicted star falls within
``r`` of a centroid with probability ``p(r)``, independently of how the
prediction was made. With ``acceptance="prior"`` (the default) the test is
:func:`~startrack.identify.acceptance.false_match_test` with the same ``N``
(centroids on the imager), ``K`` (match-catalogue stars the attitude puts on the
imager), area and threshold as :meth:`Solver.acceptance_of`, on the residuals
of the matched stars at the *predicted* attitude, with ``n_trials = 1`` and no
free match (nothing of the frame was fitted to make the prediction). This is
what lets a tracker identify a frame of three stars. With ``acceptance="fit"``
the answer is tested exactly as lost-in-space answers are,
``solver.acceptance_of(x, y, ident, n_trials=1, catalog=solver.match_catalog)``:
residuals at the refitted attitude, three free matches (plus one per two camera
terms of the carried fit) — stricter, and it needs about as many stars as
lost-in-space does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from startrack.app.solver import FrameResult, Solver
from startrack.attitude import quaternion_from_matrix
from startrack.camera import Camera, stars_in_view
from startrack.geometry import ARCSEC_PER_RAD, rotation_exp

MODES = ("lost_in_space", "track", "none")
ACCEPTANCE_MODES = ("prior", "fit")
LOST_IN_SPACE, TRACK, NONE = MODES


@dataclass
class TrackResult(FrameResult):
    """One frame of a stream (a :class:`FrameResult`, so the identify JSON writer takes it) and its tracking state.

    Attributes
    ----------
    index : int
        Frame number in the stream (0 for the first frame fed).
    time_s : float or None
        The frame's time as fed.
    mode : str
        ``"lost_in_space"``, ``"track"`` or ``"none"`` (no usable stars: nothing was tried).
    predicted_from : int or None
        Index of the frame the prediction started from (tracked frames).
    R_predicted : (3, 3) or None
        The predicted attitude (tracked frames).
    window_px : float or None
        The first matching window (tracked frames), px.
    rate_deg_s, rate_sigma_deg_s : (3,) or None
        Body rate (camera axes, deg/s) and its 1σ per axis, estimated from this frame and the
        identified frame before it; None when no time interval is known or fewer than two frames are identified.
    rate_deg_per_frame, rate_sigma_deg_per_frame : (3,) or None
        The same per frame interval, when no time is known (``time_s`` and ``dt_s`` absent).
    """

    index: int = 0
    time_s: float | None = None
    mode: str = NONE
    predicted_from: int | None = None
    R_predicted: np.ndarray | None = None
    window_px: float | None = None
    rate_deg_s: np.ndarray | None = None
    rate_sigma_deg_s: np.ndarray | None = None
    rate_deg_per_frame: np.ndarray | None = None
    rate_sigma_deg_per_frame: np.ndarray | None = None


@dataclass
class _Anchor:
    """An identified frame: where the next prediction starts."""

    index: int
    time_s: float | None
    R_cam_icrs: np.ndarray
    cov_arcsec2: np.ndarray  # given the camera (what the frames predicted from it differ by)
    camera: Camera
    camera_fit: object | None  # startrack.identify.result.CameraFit
    camera_cov_arcsec2: np.ndarray | None = None  # the camera's own part of the attitude covariance


@dataclass
class _Rate:
    omega_rad: np.ndarray  # per unit of time (s or frame)
    sigma_rad: np.ndarray
    unit: str  # "s" or "frame"


def rotation_log(R) -> np.ndarray:
    """Rotation vector (3,), rad, of a rotation matrix: ``rotation_exp(rotation_log(R)) == R`` (angle ≤ π)."""
    q = quaternion_from_matrix(R)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    return 2.0 * np.arctan2(s, q[0]) * q[1:] / s


def _psd_part(C) -> np.ndarray:
    """The positive semi-definite part of a symmetric matrix (negative eigenvalues set to 0)."""
    C = 0.5 * (C + C.T)
    w, V = np.linalg.eigh(C)
    return (V * np.clip(w, 0.0, None)) @ V.T


def _check_centroids(x_px, y_px, flux):
    from startrack.identify.result import centroid_arrays

    x, y, f = centroid_arrays(x_px, y_px, flux)
    if f is None:
        return x, y, np.ones_like(x)
    order = np.argsort(-f, kind="stable")  # brightest first, as the solver orders them
    return x[order], y[order], f[order]


class Tracker:
    """Identify a stream of frames, one at a time: lost-in-space to acquire, then tracking.

    Parameters
    ----------
    solver : Solver
        The identification service (nominal camera, catalogues, databases, σ, threshold).
    dt_s : float or None
        Frame interval, s, used when frames come without ``time_s``; None: unknown
        (rates are then per frame interval).
    window_floor_px : float
        Added to every tracking window, px: what the propagation does not model
        (angular acceleration, the rate's own error beyond its σ).
    max_window_px : float
        Cap on the tracking window, px.
    n_sigma : float or None
        Window half width in σ of the predicted star position (default the solver's ``n_sigma``).
    max_gap_frames : int
        A prediction needs its two anchor frames, and the frame it predicts, at most this
        many frames apart.
    acceptance : str
        ``"prior"`` (default) or ``"fit"``: the false-match test of tracked answers (module docstring).
    """

    def __init__(
        self,
        solver: Solver,
        dt_s: float | None = None,
        *,
        window_floor_px: float = 2.0,
        max_window_px: float = 30.0,
        n_sigma: float | None = None,
        max_gap_frames: int = 3,
        acceptance: str = "prior",
    ):
        if dt_s is not None and not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be a finite number of seconds > 0 (or None), got {dt_s}")
        if not (np.isfinite(window_floor_px) and window_floor_px > 0):
            raise ValueError(f"window_floor_px must be > 0, got {window_floor_px}")
        if not (np.isfinite(max_window_px) and max_window_px >= window_floor_px):
            raise ValueError(f"max_window_px must be >= window_floor_px ({window_floor_px}), got {max_window_px}")
        if n_sigma is not None and not (np.isfinite(n_sigma) and n_sigma > 0):
            raise ValueError(f"n_sigma must be > 0, got {n_sigma}")
        if int(max_gap_frames) < 1:
            raise ValueError(f"max_gap_frames must be >= 1, got {max_gap_frames}")
        if acceptance not in ACCEPTANCE_MODES:
            raise ValueError(f"acceptance must be one of {', '.join(ACCEPTANCE_MODES)}, got {acceptance!r}")
        self.solver = solver
        self.dt_s = None if dt_s is None else float(dt_s)
        self.window_floor_px = float(window_floor_px)
        self.max_window_px = float(max_window_px)
        self.n_sigma = float(n_sigma if n_sigma is not None else solver.config.n_sigma)
        self.max_gap_frames = int(max_gap_frames)
        self.acceptance = acceptance
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame is frame 0, identified lost-in-space."""
        self._index = 0
        self._anchors: list[_Anchor] = []
        self._locked = False

    @property
    def locked(self) -> bool:
        """True when the last frame fed was identified (the next one may be tracked)."""
        return self._locked

    # ---- time and rate ---------------------------------------------------------------------------
    def _interval(self, a: _Anchor, index: int, time_s: float | None):
        """(Δt, unit) from anchor ``a`` to frame ``index``: seconds when known, else frames."""
        if a.time_s is not None and time_s is not None:
            dt = float(time_s) - a.time_s
            if not dt > 0:
                raise ValueError(f"frame {index}: time_s {time_s} is not after frame {a.index}'s {a.time_s}")
            return dt, "s"
        if self.dt_s is not None:
            return (index - a.index) * self.dt_s, "s"
        return float(index - a.index), "frame"

    def _rate(self) -> _Rate | None:
        """Body rate from the two last anchors (None with fewer, or when they are too far apart)."""
        if len(self._anchors) < 2:
            return None
        a1, a2 = self._anchors[-2], self._anchors[-1]
        if a2.index - a1.index > self.max_gap_frames:
            return None
        dt, unit = self._interval(a1, a2.index, a2.time_s)
        omega = -rotation_log(a2.R_cam_icrs @ a1.R_cam_icrs.T) / dt
        var = np.clip(np.diag(a1.cov_arcsec2) + np.diag(a2.cov_arcsec2), 0.0, None)
        return _Rate(omega, np.sqrt(var) / ARCSEC_PER_RAD / dt, unit)

    def _prediction(self, index: int, time_s: float | None):
        """(anchor, R_pred, window_px) for frame ``index``, or None when it cannot be tracked."""
        rate = self._rate() if self._locked else None
        if rate is None:
            return None
        a = self._anchors[-1]
        if index - a.index > self.max_gap_frames:
            return None
        dt, unit = self._interval(a, index, time_s)
        if unit != rate.unit:
            return None  # times appeared or vanished mid-stream: no common unit
        R_pred = rotation_exp(-rate.omega_rad * dt) @ a.R_cam_icrs
        sig_rad = np.sqrt(np.clip(np.diag(a.cov_arcsec2), 0.0, None)) / ARCSEC_PER_RAD + rate.sigma_rad * dt
        cam = a.camera
        rho_px = np.hypot(cam.width_px, cam.height_px) / 2
        sig_px = cam.focal_length_px * np.hypot(sig_rad[0], sig_rad[1]) + rho_px * sig_rad[2]
        sig_centroid_px = self.solver.sigma_arcsec / cam.pixel_scale_arcsec()
        window = min(self.max_window_px, self.window_floor_px + self.n_sigma * (sig_px + sig_centroid_px))
        return a, R_pred, float(window)

    def _rate_fields(self, index: int) -> dict:
        """The rate fields of a result: the rate through the two last anchors when the newest is ``index``."""
        if not self._anchors or self._anchors[-1].index != index:
            return {}
        rate = self._rate()
        if rate is None:
            return {}
        w, s = np.degrees(rate.omega_rad), np.degrees(rate.sigma_rad)
        return (
            {"rate_deg_s": w, "rate_sigma_deg_s": s}
            if rate.unit == "s"
            else {"rate_deg_per_frame": w, "rate_sigma_deg_per_frame": s}
        )

    def _anchor_of(self, index: int, time_s, ident, x, y) -> _Anchor:
        from startrack.identify.track import wahba_covariance_arcsec2

        cam = ident.camera_for(self.solver.camera)
        # frames predicted from this one share its camera: its error cancels in their relative rotation
        rel = ident.relative_attitude_covariance_arcsec2
        cov = rel if rel is not None else ident.attitude_covariance_arcsec2
        if cov is None:
            sel = ident.hip >= 0
            b = cam.unproject(np.column_stack([x[sel], y[sel]]))
            cov = wahba_covariance_arcsec2(b, self.solver.sigma_arcsec / np.sqrt(2.0))
        camera_cov = None
        if ident.method == "track":  # the carried camera's part, passed on unchanged
            camera_cov = self._anchors[-1].camera_cov_arcsec2 if self._anchors else None
        elif ident.attitude_covariance_arcsec2 is not None and np.count_nonzero(ident.hip >= 0) >= 3:
            # the attitude's covariance beyond what its stars give with the camera known (Wahba's, at
            # the fit's residual σ per axis): the camera's error, common to the frames tracked from it
            sel = ident.hip >= 0
            b = cam.unproject(np.column_stack([x[sel], y[sel]]))
            s = max(float(ident.residual_rms_arcsec) / np.sqrt(2.0), 1e-6)
            full = np.asarray(ident.attitude_covariance_arcsec2, float)
            camera_cov = _psd_part(full - wahba_covariance_arcsec2(b, s))
        return _Anchor(
            index,
            None if time_s is None else float(time_s),
            np.asarray(ident.R_cam_icrs, float),
            np.asarray(cov, float),
            cam,
            ident.camera_fit,
            camera_cov,
        )

    # ---- one frame -------------------------------------------------------------------------------
    def feed(
        self,
        x_px,
        y_px,
        flux=None,
        time_s: float | None = None,
        name: str = "",
        centroids=None,
        obstime_utc: str | None = None,
    ) -> TrackResult:
        """Identify the next frame of the stream from its centroids (px; sorted brightest first by ``flux``).

        ``obstime_utc``: this frame's observation time (ISO 8601, UTC) for stellar aberration,
        lost-in-space and tracked alike (default the solver's ``obstime_utc``; the observer
        velocity is :meth:`Solver.observer_velocity_kms` of it). Returns a :class:`TrackResult`
        whose ``x_px``, ``y_px``, ``flux`` are the centroids in that order, ``identification.hip``
        aligned with them, and ``obstime_utc``, ``velocity_kms`` the aberration corrected for.
        """
        if time_s is not None and not np.isfinite(time_s):
            raise ValueError(f"time_s must be finite seconds (or None), got {time_s}")
        x, y, f = _check_centroids(x_px, y_px, flux)
        obstime = self._obstime(obstime_utc)
        vel = self.solver.observer_velocity_kms(obstime)
        index = self._index
        t0 = time.perf_counter()
        pred = self._prediction(index, time_s)
        t_predict_ms = (time.perf_counter() - t0) * 1e3
        if x.size < 3:
            res = self._no_stars(x, y, f, name, centroids)
        elif pred is None:
            res = self.solver.identify_centroids(
                x, y, f if flux is not None else None, name=name, centroids=centroids, obstime_utc=obstime
            )
            res = TrackResult(**{fl.name: getattr(res, fl.name) for fl in fields(FrameResult)}, mode=LOST_IN_SPACE)
        else:  # "identify" covers the prediction too, as the solver's covers everything after centroiding
            res = self._track(x, y, f, name, centroids, *pred, velocity_kms=vel)
            res.timings_ms["identify"] += t_predict_ms
            res.timings_ms["identify.predict"] = t_predict_ms
        res.obstime_utc, res.velocity_kms = obstime, vel
        res.index, res.time_s = index, (None if time_s is None else float(time_s))
        self._index += 1
        self._locked = res.ok
        if res.ok:
            self._anchors = [*self._anchors[-1:], self._anchor_of(index, time_s, res.identification, x, y)]
            for k, v in self._rate_fields(index).items():
                setattr(res, k, v)
        return res

    def feed_image(
        self,
        image_or_path,
        time_s: float | None = None,
        name: str | None = None,
        obstime_utc: str | None = None,
        **centroid_options,
    ) -> TrackResult:
        """Centroid (:func:`startrack.centroid.extract_centroids`) and :meth:`feed` one image (array or path).

        The observation time for aberration is ``obstime_utc``, else the solver's, else (with
        ``SolverConfig.image_time``) the file's own (FITS ``DATE-OBS``, EXIF), as
        :meth:`Solver.identify_image` reads it.
        """
        from startrack.centroid import extract_centroids

        t0 = time.perf_counter()
        image, name = self.solver.load_image(image_or_path, name)
        t1 = time.perf_counter()
        cents = extract_centroids(image, **centroid_options)
        t2 = time.perf_counter()
        cfg = self.solver.config
        from_file = cfg.image_time and isinstance(image_or_path, (str, Path))
        if obstime_utc is None and cfg.obstime_utc is None and from_file:
            from startrack.imageio import read_image_time

            obstime_utc = read_image_time(image_or_path)
        res = self.feed(
            cents.x, cents.y, cents.flux, time_s=time_s, name=name or "", centroids=cents, obstime_utc=obstime_utc
        )
        res.timings_ms = {"read": (t1 - t0) * 1e3, "centroid": (t2 - t1) * 1e3, **res.timings_ms}
        return res

    def _obstime(self, obstime_utc) -> str | None:
        """A frame's observation time (ISO 8601 UTC, validated), the solver's when not given."""
        if obstime_utc is None:
            return self.solver.config.obstime_utc
        from startrack.aberration import format_obstime, parse_obstime

        return format_obstime(parse_obstime(obstime_utc))

    def _no_stars(self, x, y, f, name, centroids) -> TrackResult:
        from startrack.identify.result import Identification

        ident = Identification.failed(NONE, x.size, f"no usable stars: {x.size} centroids (need 3)")
        return TrackResult(
            name=name,
            x_px=x,
            y_px=y,
            flux=f,
            identification=ident,
            catalog=self.solver.match_catalog,
            camera=self.solver.camera,
            centroids=centroids,
            timings_ms={"identify": 0.0},
            mode=NONE,
        )

    def _track(
        self, x, y, f, name, centroids, anchor: _Anchor, R_pred, window_px: float, velocity_kms=None
    ) -> TrackResult:
        from startrack.identify.result import FAILED
        from startrack.identify.track import match_predicted

        solver = self.solver
        t0 = time.perf_counter()
        ident = match_predicted(
            x,
            y,
            solver.match_catalog,
            R_pred,
            anchor.camera,
            window_px,
            sigma_arcsec=solver.sigma_arcsec,
            velocity_kms=velocity_kms,
        )
        ident.camera_fit = anchor.camera_fit  # the attitude refers to the carried camera
        ident.info.update(predicted_from=anchor.index, acceptance_mode=self.acceptance)
        if ident.ok and ident.attitude_covariance_arcsec2 is not None:
            # the carried camera's error moves every tracked attitude alike (camera axes): the
            # absolute covariance carries it, the relative one (the rate's) does not
            ident.relative_attitude_covariance_arcsec2 = ident.attitude_covariance_arcsec2
            if anchor.camera_cov_arcsec2 is not None:
                ident.attitude_covariance_arcsec2 = ident.attitude_covariance_arcsec2 + anchor.camera_cov_arcsec2
        t1 = time.perf_counter()
        if ident.ok:
            ident.acceptance = self._test(x, y, ident, R_pred, anchor.camera, velocity_kms)
            acc = ident.acceptance
            if not acc.accepted and solver.config.acceptance:
                ident.status = FAILED
                ident.reason = (
                    f"track answer rejected by the false-match test: probability "
                    f"{acc.false_match_probability:.2g} > {acc.threshold:.2g} ({acc.n_matched} stars "
                    f"matched within {acc.match_radius_px:.2f} px of {acc.n_catalog_in_field} predicted, "
                    f"{acc.n_observed} centroids)"
                )
                ident.hip = np.full(x.size, -1, dtype=np.int64)
                ident.R_cam_icrs = None
        t2 = time.perf_counter()
        timings = {"identify": (t2 - t0) * 1e3, "identify.match": (t1 - t0) * 1e3, "identify.test": (t2 - t1) * 1e3}
        ident.timings_ms = {"match": timings["identify.match"], "test": timings["identify.test"]}
        return TrackResult(
            name=name,
            x_px=x,
            y_px=y,
            flux=f,
            identification=ident,
            catalog=solver.match_catalog,
            camera=solver.camera,
            centroids=centroids,
            timings_ms=timings,
            mode=TRACK,
            predicted_from=anchor.index,
            R_predicted=R_pred,
            window_px=window_px,
        )

    def _test(self, x, y, ident, R_pred, camera: Camera, velocity_kms=None):
        """The false-match test of a tracked answer (``self.acceptance``; module docstring)."""
        solver = self.solver
        if self.acceptance == "fit":
            return solver.acceptance_of(
                x, y, ident, n_trials=1, catalog=solver.match_catalog, velocity_kms=velocity_kms
            )
        from startrack.identify.acceptance import false_match_test
        from startrack.identify.track import apparent_catalog

        cat = solver.match_catalog
        sel = np.flatnonzero(ident.hip >= 0)
        q = np.column_stack([x, y])
        r = apparent_catalog(cat.subset(cat.rows_of(ident.hip[sel])), velocity_kms).vectors_icrs
        pred = camera.project(r @ np.asarray(R_pred, float).T)
        resid = np.linalg.norm(pred - q[sel], axis=1)
        rows, _, _ = stars_in_view(cat, R_pred, camera)
        n_obs = int(np.count_nonzero(camera.in_image(q)))
        return false_match_test(
            resid,
            n_observed=max(n_obs, sel.size),
            n_catalog_in_field=rows.size,
            field_area_px2=float(camera.width_px * camera.height_px),
            n_free=0,
            n_trials=1,
            threshold=solver.config.max_false_match_probability,
        )


__all__ = ["Tracker", "TrackResult", "rotation_log", "MODES", "ACCEPTANCE_MODES"]
