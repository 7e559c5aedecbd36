"""The identification service: image → centroids → unit vectors → identification → extend/audit → attitude.

A :class:`Solver` holds the catalogue and the identification databases for one
nominal camera, so that many frames are identified without rebuilding them;
solvers given one :class:`~startrack.app.databases.DatabaseStore` share their
databases. See docs/architecture.md for the data flow.
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import numpy as np

from startrack.app.answer_test import acceptance_at
from startrack.app.databases import DatabaseStore
from startrack.app.frame_result import FrameResult, LoadedFrame
from startrack.app.solver_config import METHODS, SolverConfig, default_mag_limit, default_sigma_arcsec, sigma_source
from startrack.camera import Camera, pixel_columns
from startrack.camera_uncertainty import (
    DEFAULT_FOCAL_UNCERTAINTY,
    default_focal_uncertainty,
    default_oa_uncertainty_px,
    rule_oa_uncertainty_px,
)
from startrack.catalog import Catalog

#: 1σ per axis (px) added in quadrature to the centroider's per-star σ in the final fit: the
#: systematic part of centroid errors (PSF model, trails) that its noise model leaves out. With that σ
#: honest on rendered frames (error/σ of unit robust RMS), the attitude's own σ is honest with 0.02 px
#: (Test 7, 40 frames: err/σ median 0.84, the χ²₂ value 0.83); larger residuals add their excess (below)
CENTROID_SYSTEMATIC_PX = 0.02
#: χ²/dof of the final fit above which the residuals' excess over the centroider's σ is added to every
#: star in quadrature and the fit redone (model errors the centroider cannot know)
EXCESS_CHI2_PER_DOF = 4.0


class Solver:
    """Identification for one nominal camera: catalogue and databases built once, reused per frame.

    Parameters
    ----------
    camera : Camera
        The nominal camera the observations are read with.
    config : SolverConfig, optional
        Options (default ``SolverConfig()``).
    databases : DatabaseStore, optional
        Where catalogues and databases come from; solvers given the same store share
        them (default: a store of this solver's own).
    """

    def __init__(self, camera: Camera, config: SolverConfig | None = None, databases: DatabaseStore | None = None):
        self.camera = camera
        self.config = config or SolverConfig()
        self.databases = databases if databases is not None else DatabaseStore()
        cfg = self.config
        self.mag_limit = cfg.mag_limit if cfg.mag_limit is not None else default_mag_limit(camera)
        if cfg.nd_mag_limit is not None:
            self.nd_mag_limit = min(cfg.nd_mag_limit, self.mag_limit)
        elif cfg.mag_limit is not None:
            self.nd_mag_limit = self.mag_limit
        else:  # triangles grow as (stars per FOV)²: keep the non-dimensional database smaller
            self.nd_mag_limit = min(default_mag_limit(camera, stars_per_fov=12.0), self.mag_limit)
        self.sigma_arcsec = cfg.sigma_arcsec if cfg.sigma_arcsec is not None else default_sigma_arcsec(camera)
        self.catalog = self.databases.catalog(self.mag_limit, cfg.epoch_jyear)
        self.match_catalog = self.databases.catalog(self.mag_limit + cfg.extend_mag, cfg.epoch_jyear)
        self.fov_deg = camera.fov_deg()
        self._pyramid_db = self._nd_db = None  # looked up on first use (the properties below)
        self._deep = [None, None, None]  # (limit, epoch), the deep catalogue, its sky grid
        #: the camera of the last accepted answer that fitted one (``config.carry_camera``: the next frame's
        #: first Pyramid attempt reads its stars through it); None before
        self.carried_fit = None
        # 1σ of the camera terms: the searches and the model choice take the stated or the 3 % rules
        # (a camera that drifted after its calibration stays identifiable and its drift detectable);
        # the attitude σ of a held answer takes the camera model's own σ (docs/architecture.md)
        self.search_focal_uncertainty = (
            DEFAULT_FOCAL_UNCERTAINTY if cfg.focal_uncertainty is None else cfg.focal_uncertainty
        )
        self.search_oa_uncertainty_px = (
            rule_oa_uncertainty_px(camera) if cfg.oa_uncertainty_px is None else cfg.oa_uncertainty_px
        )
        self.focal_uncertainty = (
            default_focal_uncertainty(camera) if cfg.focal_uncertainty is None else cfg.focal_uncertainty
        )
        self.oa_uncertainty_px = (
            default_oa_uncertainty_px(camera) if cfg.oa_uncertainty_px is None else cfg.oa_uncertainty_px
        )
        st = camera.stated_sigma
        f_stated = st is not None and st.focal_fraction_of(camera.fx_px, camera.fy_px) is not None
        #: what every answer's attitude σ is marginal over (the identify JSON's ``attitude.marginal_over``)
        self.marginal_over = {
            "focal_uncertainty": float(self.focal_uncertainty),
            "oa_uncertainty_px": float(self.oa_uncertainty_px),
            "focal_source": sigma_source(cfg.focal_uncertainty, f_stated),
            "oa_source": sigma_source(cfg.oa_uncertainty_px, st is not None and st.axis_px is not None),
        }

    # databases are built on first use: Pyramid-only runs never pay for the triangle database; the
    # store is asked once per solver (its key digests the whole catalogue: ~0.1 ms a look-up)
    @property
    def pyramid_db(self):
        """The Pyramid pair database (catalogue to ``mag_limit``, pairs up to the diagonal FOV)."""
        if self._pyramid_db is None:
            self._pyramid_db = self.databases.pyramid(self.catalog, self.fov_deg["diagonal"])
        return self._pyramid_db

    @property
    def nd_db(self):
        """The triangle database (``nd_mag_limit``, lowered when it would exceed ``max_triangles``)."""
        if self._nd_db is None:
            db, used = self.databases.triangles(
                self.catalog, np.radians(self.fov_deg["diagonal"]), self.nd_mag_limit, self.config.max_triangles
            )
            self.nd_mag_limit = used
            self._nd_db = db
        return self._nd_db

    @property
    def deep_catalog(self) -> Catalog:
        """Stars 2.5 mag fainter than the databases', for the audit (kept with its sky grid per limit and epoch)."""
        key = (self.mag_limit + 2.5, self.config.epoch_jyear)
        if self._deep[0] != key:
            self._deep = [key, self.databases.catalog(*key), None]
        return self._deep[1]

    @property
    def deep_grid(self):
        """The sky grid of :attr:`deep_catalog` (:mod:`startrack.identify.sky_grid`: the audit's look-ups)."""
        _ = self.deep_catalog  # the memo of the current limit and epoch
        if self._deep[2] is None:
            self._deep[2] = self.databases.sky_grid(*self._deep[0])
        return self._deep[2]

    def catalog_vectors_of(self, hip) -> np.ndarray:
        """ICRS unit vectors (M, 3) of HIP numbers (all must be in the catalogue)."""
        return self.catalog.vectors_of(hip)

    def identify_vectors(self, vectors_cam, method: str | None = None):
        """Identify unit vectors (N, 3) in the nominal camera frame, brightest first.

        The vector-level path (no extension, no audit): the chain of ``method``,
        the σ ladder, the final fit and the false-match test (:meth:`identify_centroids`).
        Returns an :class:`~startrack.identify.result.Identification`.
        """
        v = np.asarray(vectors_cam, float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vectors_cam must be (N, 3), got {v.shape}")
        ok = v[:, 2] > 0
        px = np.full((v.shape[0], 2), np.nan)
        if np.any(ok):
            px[ok] = self.camera.project(v[ok])
        ident, _ = self._solve(px[:, 0], px[:, 1], None, v, method=method, pixel_level=False)
        return ident

    def identify_centroids(
        self, x_px, y_px, flux=None, name: str = "", centroids=None, sigma_px=None, obstime_utc: str | None = None
    ) -> FrameResult:
        """Identify centroids (pixel coordinates, brightest first or sorted here by ``flux``).

        The brightest ``max_stars`` go to the solve chain (Pyramid, then NDSIA);
        an answer is extended to every centroid by projection, audited against
        fainter neighbours, and accepted only when it passes the false-match
        test (:mod:`startrack.identify.acceptance`). When σ was not given
        (``SolverConfig.sigma_arcsec is None``), a frame that fails is tried again
        with σ widened by the factors of ``SolverConfig.sigma_ladder`` (trailed or
        defocused stars need more than the default σ); every try counts in the
        test's look-elsewhere factor, so a widened σ never accepts more easily.
        ``sigma_px``: each centroid's 1σ per axis (px) when measured (weights of the
        final fit); ``obstime_utc``: the frame's time for aberration (default the config's).
        """
        from startrack.identify.result import centroid_arrays

        x, y, f = centroid_arrays(x_px, y_px, flux)
        f = np.ones_like(x) if f is None else f
        s = None if sigma_px is None else np.asarray(sigma_px, float).ravel()
        if s is not None and s.shape != x.shape:
            raise ValueError(f"sigma_px must have one value per centroid, got {s.size} for {x.size}")
        if flux is not None:
            order = np.argsort(-f, kind="stable")
            x, y, f = x[order], y[order], f[order]
            s = None if s is None else s[order]
        obstime = obstime_utc or self.config.obstime_utc
        vel = self.observer_velocity_kms(obstime)
        t0 = time.perf_counter()
        n = min(x.size, self.config.max_stars)
        v = self.camera.unproject(pixel_columns(x[:n], y[:n]))
        t1 = time.perf_counter()
        ladder = None
        if centroids is not None and self.config.sigma_arcsec is None:
            from startrack.centroid.result import CentroidFlag
            from startrack.identify.sigma_start import ladder_for_blobs

            ladder = ladder_for_blobs(
                self.config.sigma_ladder,
                self.sigma_arcsec,
                self.camera.pixel_scale_arcsec(),
                centroids.flux,
                centroids.peak_adu,
                centroids.psf_sigma_px,
                centroids.sigma_px,
                usable=(centroids.flags & CentroidFlag.SATURATED) == 0,
                max_stars=self.config.max_stars,
            )
        ident, t_post = self._solve(
            x,
            y,
            f if flux is not None else None,
            v,
            pixel_level=True,
            star_sigma_px=s,
            velocity_kms=vel,
            ladder=ladder,
        )
        t2 = time.perf_counter()
        # "identify": everything after centroiding up to the final answer; sub-steps beside it
        timings = {"identify": (t2 - t0) * 1e3, "identify.unproject": (t1 - t0) * 1e3, "identify.extend": t_post}
        timings.update({f"identify.{k}": val for k, val in ident.timings_ms.items()})
        return FrameResult(
            name=name,
            x_px=x,
            y_px=y,
            flux=f,
            identification=ident,
            catalog=self.match_catalog,
            camera=self.camera,
            centroids=centroids,
            timings_ms=timings,
            obstime_utc=obstime,
            velocity_kms=vel,
            marginal_over=dict(self.marginal_over),
        )

    def observer_velocity_kms(self, obstime_utc: str | None = None):
        """The observer's velocity (ICRS axes, km/s) aberration is corrected for, or None."""
        cfg = self.config
        if obstime_utc is None and cfg.velocity_kms is None:
            return None
        if obstime_utc is None:
            return np.asarray(cfg.velocity_kms, float)
        from startrack.aberration import observer_velocity_kms

        return observer_velocity_kms(obstime_utc, cfg.velocity_kms)

    def _solve(
        self,
        x,
        y,
        flux,
        v,
        *,
        method: str | None = None,
        pixel_level: bool,
        star_sigma_px=None,
        velocity_kms=None,
        ladder=None,
    ):
        """The σ ladder around chain → (extend → audit → final fit, iterated) → false-match test.

        ``x``, ``y``: every centroid (NaN where a vector is behind the camera);
        ``v``: unit vectors of the first ones (the chain's input); ``star_sigma_px``:
        each centroid's 1σ per axis when the centroider measured it; ``ladder``: the σ factors to try,
        in order (default the config's; :func:`startrack.identify.sigma_start.ladder_for_blobs`). Returns the
        Identification (hip aligned with ``x``) and the milliseconds spent after
        the chain (extension, audit, fit, test).
        """
        from startrack.calibrate.frame_refit import fit_frame
        from startrack.identify.chain import identify_chain
        from startrack.identify.result import FAILED

        m = method or self.config.method
        if self.config.sigma_arcsec is not None:
            ladder = (1.0,)
        elif ladder is None:
            ladder = tuple(self.config.sigma_ladder)
        t0 = time.perf_counter()
        n_trials = 0
        t_post = 0.0
        for factor in ladder:
            sigma = self.sigma_arcsec * factor
            res = identify_chain(
                v,
                method=m,
                camera=self.camera,
                catalog_vectors_of=self.catalog_vectors_of,
                pyramid_db=(lambda: self.pyramid_db),
                nd_db=(lambda: self.nd_db),
                sigma_arcsec=sigma,
                improved=self.config.improved,
                focal_uncertainty=self.search_focal_uncertainty,
                oa_uncertainty_px=self.search_oa_uncertainty_px,
                verify_catalog=self.catalog,
                n_sigma=self.config.n_sigma,
                camera_fitter=fit_frame,
                ndsia_kwargs=({"time_budget_ms": self.config.time_budget_ms} if self.config.improved else None),
                carried_fit=self.carried_fit if self.config.carry_camera else None,
                # the extension below identifies what a second Pyramid pass would (the same stars)
                refit_pyramid=not (pixel_level and self.config.extend),
            )
            res.info["sigma_arcsec"] = sigma
            n_trials += int(res.info.get("hypotheses_total", 0))
            if x.size > res.hip.size:  # centroids beyond max_stars start unidentified
                res.hip = np.concatenate([res.hip, np.full(x.size - res.hip.size, -1, dtype=np.int64)])
            if not res.ok:
                continue
            tp = time.perf_counter()
            catalog, field = self._refine(x, y, flux, star_sigma_px, res, sigma, pixel_level, velocity_kms)
            res.acceptance = self.acceptance_of(x, y, res, n_trials, catalog, velocity_kms, field=field)
            t_post += (time.perf_counter() - tp) * 1e3
            if res.acceptance.accepted or not self.config.acceptance:
                break
            acc = res.acceptance
            res.status = FAILED
            res.reason = (
                f"{res.method} answer rejected by the false-match test: probability "
                f"{acc.false_match_probability:.2g} > {acc.threshold:.2g} ({acc.n_matched} stars matched "
                f"within {acc.match_radius_px:.2f} px of {acc.n_catalog_in_field} predicted, "
                f"{acc.n_observed} centroids, {acc.n_trials} hypotheses)"
            )
            res.hip = np.full(x.size, -1, dtype=np.int64)
            res.R_cam_icrs = None  # a rejected answer has no attitude (its test stays in res.acceptance)
        res.info["hypotheses_total"] = n_trials
        if self.config.carry_camera and res.ok and res.camera_fit is not None:
            self.carried_fit = res.camera_fit  # (an answer that held f keeps the last camera carried)
        res.timings_ms["ladder_total"] = (time.perf_counter() - t0) * 1e3
        return res, t_post

    def _refine(self, x, y, flux, star_sigma_px, ident, sigma_arcsec: float, pixel_level: bool, velocity_kms=None):
        """Extension, audit and the final fit, repeated until the identified set is stable (in place).

        Returns the catalogue the matches come from and, when that is the extension's, the same cut
        to the frame's cone (:func:`startrack.identify.field.field_catalog`, once per frame; else None).
        The final fit of a set already fitted is not made again: the same stars and weights from
        another starting attitude converge to the same solution (within the fit's stopping step).
        """
        catalog = self.catalog
        field = None
        fitted = None  # (hip, the final fit's attributes) of the last set fitted
        # what _final_fit sets on the Identification (restored when a set is not fitted again)
        fit_attributes = (
            "R_cam_icrs",
            "held_pp_answer",
            "camera_fit",
            "residual_rms_arcsec",
            "attitude_covariance_arcsec2",
            "relative_attitude_covariance_arcsec2",
        )
        for _ in range(3):
            before = ident.hip.copy()
            if pixel_level:
                if field is None and self.config.extend:
                    from startrack.identify.field import field_catalog

                    field = field_catalog(self.match_catalog, ident.R_cam_icrs, ident.camera_for(self.camera))
                catalog = self._extend_and_audit(x, y, flux, ident, sigma_arcsec, field)
            if fitted is not None and fitted[0].tobytes() == ident.hip.tobytes():  # np.array_equal's answer
                for name, value in fitted[1].items():
                    setattr(ident, name, value)
            else:
                self._final_fit(x, y, ident, sigma_arcsec, catalog, star_sigma_px, velocity_kms)
                fitted = (ident.hip.copy(), {name: getattr(ident, name, None) for name in fit_attributes})
            if not pixel_level or before.tobytes() == ident.hip.tobytes():
                break
        return catalog, field

    def _final_fit(
        self, x, y, ident, sigma_arcsec: float, catalog: Catalog, star_sigma_px=None, velocity_kms=None
    ) -> None:
        """The attitude and the camera terms the identified stars support, with covariance (in place).

        :func:`startrack.calibrate.select_frame_model` on every identified star, from the
        nominal camera: f when at least five stars are identified, the principal point
        only when it lowers χ² significantly (prior: the stated optical-axis uncertainty);
        each star weighted by its centroid σ (the centroider's, else σ of the range
        searches per axis), robustly (Huber), against the stars' apparent directions when
        ``velocity_kms`` is given (stellar aberration; the attitude stays ICRS → camera).
        Sets ``R_cam_icrs``, ``camera_fit``, ``residual_rms_arcsec``, ``attitude_covariance_arcsec2``
        (marginal over f and the principal point as uncertain as the config states,
        the camera's stated σ or the config's, :attr:`focal_uncertainty` and :attr:`oa_uncertainty_px`
        taken as 1σ, also when they were held: :func:`startrack.app.stated_camera.marginal_over_stated`)
        and ``relative_attitude_covariance_arcsec2`` (conditional on the camera of the answer).
        """
        from startrack.app.stated_camera import marginal_over_stated
        from startrack.attitude import angular_residuals_arcsec
        from startrack.calibrate.frame_fit import select_frame_model
        from startrack.geometry import ARCSEC_PER_RAD, root_mean_square
        from startrack.identify.result import CameraFit

        sel = np.flatnonzero(ident.hip >= 0)
        if sel.size < 3:
            return
        q = pixel_columns(x, y)[sel]
        r = catalog.vectors_of(ident.hip[sel])
        if velocity_kms is not None:
            from startrack.aberration import aberrate

            r = aberrate(r, velocity_kms)
        if star_sigma_px is not None:
            # the centroider's σ is the noise; pixel-phase and PSF-model errors add a floor that
            # the noise of bright stars falls below (a principal point freed to fit it costs arcminutes)
            sig = np.hypot(np.asarray(star_sigma_px, float)[sel], CENTROID_SYSTEMATIC_PX)
            # the covariance follows the residuals, pulled towards the floor when they are few
            rescale = "shrink"
        else:  # σ of Eq. 2 is a direction error: σ/√2 per image axis
            sig = np.full(sel.size, sigma_arcsec / self.camera.pixel_scale_arcsec() / np.sqrt(2.0))
            # a σ the user stated is a floor; the default one is only a guess, so follow the residuals
            rescale = "up" if self.config.sigma_arcsec is not None or sel.size < 8 else "both"
        cam0 = self.camera
        fit_with = partial(
            select_frame_model,
            q,
            r,
            ident.R_cam_icrs,
            cam0,
            prior_pp_px=max(self.search_oa_uncertainty_px, 1e-3),
            prior_f_px=max(self.search_focal_uncertainty, 1e-6) * cam0.focal_length_px,
            rescale=rescale,
        )
        fit = fit_with(sigma_px=sig)
        if star_sigma_px is not None and fit.chi2 > EXCESS_CHI2_PER_DOF * fit.dof:
            # residuals well above the centroider's σ (lens or trail errors it cannot know, as on
            # trailed real frames): their excess is every star's alike, so the stars are weighted equally
            extra_px = np.sqrt(max(0.5 * fit.rms_px**2 - float(np.median(sig**2)), 0.0))
            sig = np.hypot(sig, extra_px)
            fit = fit_with(sigma_px=sig)
        if (self.focal_uncertainty, self.oa_uncertainty_px) != (
            self.search_focal_uncertainty,
            self.search_oa_uncertainty_px,
        ):  # a held answer on a camera that states its σ: marginal over that σ, not the 3 % rules
            fit = marginal_over_stated(
                fit,
                q,
                r,
                cam0,
                sigma_px=sig,
                focal_uncertainty=self.focal_uncertainty,
                oa_uncertainty_px=self.oa_uncertainty_px,
                rescale=rescale,
            )
        old = ident.camera_fit
        cam = fit.camera
        ident.R_cam_icrs = fit.R_cam_icrs
        held = fit.held_fit
        ident.held_pp_answer = None if held is None else (held.camera, held.R_cam_icrs, int("f" in held.names))
        if "f" in fit.names:
            ident.camera_fit = CameraFit(
                focal_length_px=cam.focal_length_px,
                cx_px=cam.cx_px,
                cy_px=cam.cy_px,
                principal_point_fitted="cx" in fit.names,
                rms_px=fit.rms_px,
                n_stars=int(sel.size),
                second_pass=old.second_pass if old is not None else "",
                sigma_focal_length_px=fit.sigma_of("f"),
                sigma_cx_px=fit.sigma_of("cx"),
                sigma_cy_px=fit.sigma_of("cy"),
            )
        else:
            ident.camera_fit = None
        res = angular_residuals_arcsec(fit.R_cam_icrs, cam.unproject(q), r)
        ident.residual_rms_arcsec = root_mean_square(res)
        # marginal over the camera terms' stated uncertainty, held ones included (FrameFit)
        ident.attitude_covariance_arcsec2 = fit.attitude_covariance_rad2 * ARCSEC_PER_RAD**2
        ident.relative_attitude_covariance_arcsec2 = fit.rotation_covariance_rad2 * ARCSEC_PER_RAD**2

    def _extend_and_audit(self, x, y, flux, ident, sigma_arcsec: float, field=None) -> Catalog:
        """Extension by projection and the ambiguity audit (in place); the catalogue matches come from.

        ``field``: the match catalogue cut to the frame's cone (the same answer, faster)."""
        from startrack.identify.audit import audit_identifications
        from startrack.identify.extend import extend_by_projection

        cam = ident.camera_for(self.camera)  # the extension moves the attitude, not the camera
        if self.config.extend:
            extend_by_projection(
                x,
                y,
                ident,
                cam,
                self.match_catalog,
                sigma_arcsec,
                n_sigma=self.config.n_sigma,
                field=field,
            )
        deep, grid = self.deep_catalog, self.deep_grid
        audit_identifications(x, y, ident, cam, deep, self.match_catalog, flux=flux, deep_grid=grid)
        return self.match_catalog if self.config.extend else self.catalog

    def acceptance_of(self, x_px, y_px, ident, n_trials: int, catalog: Catalog, velocity_kms=None, field=None):
        """The false-match test of an answer (:func:`startrack.identify.acceptance.false_match_test`).

        ``x_px``, ``y_px``: every centroid of the frame (``ident.hip`` aligned with
        them); ``catalog``: the stars matches were drawn from; ``n_trials``: the
        attitude hypotheses examined to reach this answer; ``velocity_kms``: the observer
        velocity the attitude was corrected for (the matched stars' residuals are taken at
        their apparent directions); ``field``: ``catalog`` cut to the frame's cone
        (:func:`startrack.identify.field.field_catalog`; the same test, faster), or None.
        """
        if field is not None and field.catalog is not catalog:
            field = None
        fit = ident.camera_fit
        terms = 0 if fit is None else (3 if fit.principal_point_fitted else 1)
        models = [(ident.camera_for(self.camera), np.asarray(ident.R_cam_icrs, float), terms)]
        if ident.held_pp_answer is not None and terms == 3:
            # a freed principal point makes 2 more matches free: a correct 5-star answer would fail
            # where the f-only model the F-test rejected passes; try both, Bonferroni over the two
            models.append(ident.held_pp_answer)
        tests = [
            acceptance_at(
                x_px,
                y_px,
                ident,
                cam,
                R,
                t,
                len(models) * n_trials,
                catalog,
                velocity_kms,
                self.config.max_false_match_probability,
                field=field,
            )
            for cam, R, t in models
        ]
        return min(tests, key=lambda a: a.log10_false_match_probability)

    def load_image(self, image_or_path, name: str | None = None):
        """``(image, name)``: a file read (:func:`startrack.imageio.read_image`) or an array taken as is,
        checked against the camera's size (``ValueError`` naming the image otherwise)."""
        from startrack.imageio import read_image

        if isinstance(image_or_path, (str, Path)):
            name = name or str(image_or_path)
            image = read_image(image_or_path)
        else:
            image = np.asarray(image_or_path)
        if image.shape[:2] != (self.camera.height_px, self.camera.width_px):
            raise ValueError(
                f"{name or 'image'}: size {image.shape[1]}x{image.shape[0]} does not match the camera "
                f"model's {self.camera.width_px}x{self.camera.height_px}"
            )
        return image, name

    def read_frame(self, path, name: str | None = None) -> LoadedFrame:
        """Read an image file for :meth:`identify_image` (the file's time too when the config reads it).

        Thread-safe: it only reads the file. Raises what :meth:`load_image` raises."""
        t0 = time.perf_counter()
        image, name = self.load_image(path, name)
        read_ms = (time.perf_counter() - t0) * 1e3
        obstime = None
        if self.config.obstime_utc is None and self.config.image_time:
            from startrack.imageio import read_image_time

            obstime = read_image_time(path)
        return LoadedFrame(image, name, read_ms, obstime)

    def identify_image(
        self, image_or_path, name: str | None = None, keep_image: bool = False, **centroid_options
    ) -> FrameResult:
        """Centroid and identify one image (array, file path or :class:`LoadedFrame`); ``keep_image`` keeps
        the pixels in the result."""
        from startrack.centroid import extract_centroids

        if not isinstance(image_or_path, LoadedFrame):
            image_or_path = (
                self.read_frame(image_or_path, name)
                if isinstance(image_or_path, (str, Path))
                else LoadedFrame(*self.load_image(image_or_path, name), read_ms=0.0)
            )
        frame = image_or_path
        image, name = frame.pixels, frame.name
        t1 = time.perf_counter()
        cents = extract_centroids(image, **centroid_options)
        t2 = time.perf_counter()
        obstime = self.config.obstime_utc if frame.obstime_utc is None else frame.obstime_utc
        res = self.identify_centroids(
            cents.x,
            cents.y,
            cents.flux,
            name=name or "",
            centroids=cents,
            sigma_px=getattr(cents, "sigma_px", None),
            obstime_utc=obstime,
        )
        res.timings_ms = {"read": frame.read_ms, "centroid": (t2 - t1) * 1e3, **res.timings_ms}
        if keep_image:
            res.image = image
        return res


__all__ = [
    "Solver",
    "SolverConfig",
    "FrameResult",
    "LoadedFrame",
    "default_mag_limit",
    "default_sigma_arcsec",
    "METHODS",
]
