"""The solve chain: Pyramid first; when it fails, NDSIA; then (optionally) refit the camera.

``method="auto"`` is the paper's recommended combination: the nominal
algorithm (Pyramid) answers while the camera is as believed; when Pyramid
fails or its post-fit checks fail, NDSIA, which tolerates focal-length and
optical-axis errors, takes over.

Beyond the paper (``improved=True``): once NDSIA has identified at least five
stars, a quick in-frame fit of the focal length and optical axis (pinhole,
with the attitude) corrects the camera, the observations are re-read through
the corrected camera, and Pyramid runs again to identify every remaining star.
Its answer is taken only when it agrees with every NDSIA identification. A caller
that extends the answer by projection itself (the application at pixel level:
:meth:`startrack.app.solver.Solver.identify_centroids`) leaves the second Pyramid pass out
(``refit_pyramid=False``): the extension through the fitted camera identifies the same stars.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from startrack.camera import Camera
from startrack.camera_uncertainty import rule_oa_uncertainty_px
from startrack.geometry import RAD_PER_ARCSEC as ARCSEC
from startrack.geometry import root_mean_square
from startrack.identify.result import FAILED, CameraFit, Identification

#: Triples the first Pyramid attempt of ``auto`` (with the robust NDSIA) tries before NDSIA: Pyramid
#: answers within a few triples when the camera is as believed (in ``startrack evaluate``'s 2,325
#: Pyramid answers of 100 runs per test, 99.9 % within 116 triples, none beyond 144); a drifted camera
#: fails only after all of them (4,060 of 30 stars). The rest are tried when NDSIA fails.
PYRAMID_PROBE_TRIPLES = 160

#: Unique triangles that no reference star confirms after which that first attempt also stops. A camera
#: whose scale is off matches observed triangles to catalogue ones that the fourth star then refutes:
#: the failing first attempts on esa_tetra3 (a real camera whose focal length differs from its model's)
#: count 17-34 of them in 160 triples, spending 2-3 ms of a frame's 6 ms. A camera as believed confirms
#: the first or second: of ``startrack evaluate``'s 898 first-attempt answers (300 runs per test, vector
#: level) 886 came with none unconfirmed before them and 12 with one, and none of its 1,506 failing first
#: attempts counted more than 5 (its results do not change); on the real sets an answer came after at most
#: 4 (science_cam, 28 triples). Stopping loses no answer: NDSIA comes next, and when it fails Pyramid
#: resumes where it stopped.
PYRAMID_PROBE_UNCONFIRMED = 8

#: Triples the refit's second Pyramid pass tries (with the corrected camera) before it gives up and the
#: NDSIA answer stands. Simulated it ends within 53 triples (``startrack evaluate scenes/paper/``, 300
#: vector-level runs a test: 1,498 of 1,501 passes answered within 11, the 3 others failed; 30 image-level
#: runs a test: 240 answers within 12) and on the real sets within 5, but on feb16 at the σ ladder's widest
#: step (43″: on a wide field most triangles are ambiguous) it answered after 1,039 and 2,187 triples and
#: failed after 4,026 (15-47 ms), answers of 7 and 9 stars where NDSIA's held 8 and 7. The extension finds
#: nearly all of them: feb16 frames 3 and 5 end with 33 and 19 stars where the unbounded pass gave 34 and
#: 21 (stars Pyramid told apart that the extension's ambiguity rule leaves out). Centroids no longer
#: take this pass (the application's extension identifies the rest: on the 68 frames of the simulated
#: and real sets the same stars and attitudes as with it); unit vectors do.
REFIT_PYRAMID_TRIPLES = 160


def hypotheses_of(ident: Identification) -> int:
    """Attitude hypotheses an algorithm examined (for the false-match test's look-elsewhere factor):
    Pyramid's unique triangles, the paper NDSIA's unique triangles, the robust NDSIA's hypotheses."""
    info = ident.info or {}
    for key in ("hypotheses", "unique_triangles", "n_unique_triangles"):
        if key in info:
            return int(info[key])
    return 0


def _get(db_or_factory):
    return db_or_factory() if callable(db_or_factory) else db_or_factory


def _once(db_or_factory):
    """A zero-argument callable that builds (or looks up) the database on its first call only."""
    got = []

    def get():
        if not got:
            got.append(_get(db_or_factory))
        return got[0]

    return get


def refine_with_camera_fit(
    vectors_cam,
    ident: Identification,
    *,
    camera: Camera,
    catalog_vectors_of,
    pyramid_db,
    sigma_arcsec: float,
    fit_camera: Callable,
    pyramid_kwargs: dict | None = None,
    second_pyramid: bool = True,
) -> Identification:
    """The "beyond the paper" step: in-frame camera fit, then Pyramid with the corrected camera.

    ``catalog_vectors_of(hip_array) -> (M, 3)`` maps HIP numbers to ICRS vectors;
    ``fit_camera(px, r_icrs, R_init, camera, *, fit_principal_point, sigma_px) ->
    (camera, R, rms_px)`` is the camera fitter (the application layer passes
    :func:`startrack.calibrate.fit_frame`: one fitter for in-frame and multi-frame
    fits, docs/architecture.md). The second pass tries at most :data:`REFIT_PYRAMID_TRIPLES` triples;
    ``second_pyramid=False`` leaves it out (NDSIA's stars, their attitude refitted through the corrected
    camera, ``camera_fit.second_pass == "extension"``: for a caller that extends the answer by projection).
    Returns a new Identification (``method`` gets a ``+refit`` suffix) or ``ident`` unchanged when the
    fit does not hold.
    """

    t0 = time.perf_counter()
    v = np.asarray(vectors_cam, float)
    sel = np.flatnonzero(ident.hip >= 0)
    if sel.size < 5:
        return ident
    q = camera.project(v)
    r = catalog_vectors_of(ident.hip[sel])
    fit_pp = sel.size >= 8
    sigma_px = sigma_arcsec * ARCSEC * camera.focal_length_px
    cam2, _, rms_px = fit_camera(
        q[sel], r, ident.R_cam_icrs, camera, fit_principal_point=fit_pp, sigma_px=max(sigma_px, 1e-3)
    )
    if not np.isfinite(rms_px) or rms_px > 4 * max(sigma_px, 1e-3):
        ident.info["camera_fit_rejected"] = f"in-frame fit RMS {rms_px:.3f} px > 4σ"
        return ident
    v2 = cam2.unproject(q)
    out_hip, sel2, r2 = ident.hip.copy(), sel, r  # NDSIA's stars, unless Pyramid's answer adds to them
    second = None
    if not second_pyramid:
        second_pass = "extension"
    else:
        second = _bounded_pyramid(v2, _get(pyramid_db), sigma_arcsec, pyramid_kwargs or {}, REFIT_PYRAMID_TRIPLES)
        second_pass = "pyramid" if second.ok else f"pyramid failed: {second.reason}"
        if second.ok:
            both = second.hip[sel] >= 0
            # Pyramid's ids must not contradict NDSIA's; keep NDSIA's where Pyramid left a star out
            if np.all(second.hip[sel][both] == ident.hip[sel][both]):
                merged = np.where(second.hip >= 0, second.hip, ident.hip)
                # a star that NDSIA and Pyramid gave to different observations would be a contradiction
                _, counts = np.unique(merged[merged >= 0], return_counts=True)
                if not np.any(counts > 1):
                    out_hip = merged
                    sel2 = np.flatnonzero(out_hip >= 0)
                    r2 = catalog_vectors_of(out_hip[sel2])
    fit = CameraFit(
        focal_length_px=cam2.focal_length_px,
        cx_px=cam2.cx_px,
        cy_px=cam2.cy_px,
        principal_point_fitted=bool(fit_pp),
        rms_px=rms_px,
        n_stars=int(sel.size),
        second_pass=second_pass,
    )
    R, rms_arcsec = _wahba_rms(v2[sel2], r2)
    dt = (time.perf_counter() - t0) * 1e3
    info = dict(ident.info)
    info["second_pass_hypotheses"] = 0 if second is None else int(second.info.get("unique_triangles", 0))
    timings = dict(ident.timings_ms)
    timings["refit"] = dt
    timings["total"] = timings.get("total", 0.0) + dt
    return Identification(
        status=ident.status,
        method=ident.method + "+refit",
        hip=out_hip,
        R_cam_icrs=R,
        residual_rms_arcsec=rms_arcsec,
        reason="",
        timings_ms=timings,
        info=info,
        camera_fit=fit,
    )


def _wahba_rms(b_cam, r_icrs) -> tuple[np.ndarray, float]:
    """``(R_cam_icrs, RMS residual in arcsec)`` of the observed ``b_cam`` (M, 3) against ``r_icrs`` (M, 3):
    Wahba's problem by SVD (:func:`startrack.attitude.solve_wahba_svd`, unit weights; equal to round-off)
    and the residual angles, in one compiled call
    (:func:`startrack.identify.extend_kernels._wahba_residuals`): numpy's SVD, its two determinants and the
    residuals took ~0.1 ms a frame here, most of it in their Python wrappers."""
    from startrack.identify.extend_kernels import _wahba_residuals

    m = b_cam.shape[0]
    R, res = np.empty((3, 3)), np.empty(m)
    _wahba_residuals(
        np.ascontiguousarray(b_cam, dtype=np.float64),
        np.ascontiguousarray(r_icrs, dtype=np.float64),
        np.arange(m, dtype=np.int64),
        R,
        res,
    )
    return R, root_mean_square(res)


def _bounded_pyramid(
    v, db, sigma_arcsec: float, pyramid_kwargs: dict, max_triples: int, max_unconfirmed: int | None = None
) -> Identification:
    """Pyramid on unit vectors ``v`` re-read through a corrected camera, at most ``max_triples`` triples and
    ``max_unconfirmed`` unique triangles no reference star confirmed (the reason of a search stopped there
    says so)."""
    from startrack.identify.pyramid import PyramidSearch, unconfirmed_note

    search = PyramidSearch(v, db, sigma_arcsec=sigma_arcsec, **pyramid_kwargs)
    res = search.run(max_triples, max_unconfirmed)
    if not search.finished:
        why = unconfirmed_note(res.info["unconfirmed_triangles"], max_unconfirmed)
        res.reason = f"no answer within {search.t_next} of {res.info['n_triples_available']} triples{why}"
    return res


def _carried_pyramid(v, camera: Camera, carried_fit: CameraFit, db, sigma_arcsec: float, pyramid_kwargs):
    """Pyramid on the unit vectors ``v`` (of ``camera``) re-read through the camera ``carried_fit`` describes,
    bounded as the first attempt (:data:`PYRAMID_PROBE_TRIPLES`, :data:`PYRAMID_PROBE_UNCONFIRMED`); an answer
    is ``"pyramid+carried"`` with that camera fit."""
    from dataclasses import replace

    v2 = carried_fit.apply_to(camera).unproject(camera.project(v))
    res = _bounded_pyramid(v2, db, sigma_arcsec, pyramid_kwargs, PYRAMID_PROBE_TRIPLES, PYRAMID_PROBE_UNCONFIRMED)
    res.method = "pyramid+carried"
    if res.ok:
        res.camera_fit = replace(carried_fit, second_pass="carried")  # the attitude refers to this camera
    return res


def identify_chain(
    vectors_cam,
    *,
    method: str = "auto",
    camera: Camera,
    catalog_vectors_of: Callable,
    pyramid_db,
    nd_db,
    sigma_arcsec: float,
    improved: bool = True,
    focal_uncertainty: float = 0.03,
    oa_uncertainty_px: float | None = None,
    verify_catalog=None,
    pyramid_kwargs: dict | None = None,
    ndsia_kwargs: dict | None = None,
    camera_fitter: Callable | None = None,
    n_sigma: float = 3.0,
    carried_fit: CameraFit | None = None,
    refit_pyramid: bool = True,
) -> Identification:
    """Identify unit vectors with ``method`` in ``{"auto", "pyramid", "ndsia"}``.

    ``pyramid_db`` and ``nd_db`` may be databases or zero-argument callables that
    build them on first use (so that a Pyramid success never builds the triangle
    database). With ``improved=False`` NDSIA is the paper's (one ε = 3σ, unique
    triangles); with ``improved=True`` it is :func:`~startrack.identify.robust.identify_ndsia_robust`
    (per-triangle tolerances from σ, ``focal_uncertainty`` (fraction) and
    ``oa_uncertainty_px``, hypotheses verified on the frame against
    ``verify_catalog``, default the triangle database's stars), followed, when a
    ``camera_fitter`` is given (see :func:`refine_with_camera_fit`), by the
    in-frame camera fit and a second Pyramid pass (left out with ``refit_pyramid=False``, for a caller
    that extends the answer by projection). The result's ``method`` names
    what answered (``"pyramid"``, ``"ndsia"``, ``"ndsia-robust+refit"``, ...);
    ``info["chain"]`` lists what was tried, with reasons. ``n_sigma`` sets every
    range search's half width, ε = ``n_sigma`` · ``sigma_arcsec`` (the paper: 3).

    ``carried_fit`` (``method="auto"`` with ``improved``): the camera an earlier frame of the same camera
    fitted. Pyramid tries it first (the observations re-read through it, at most
    :data:`PYRAMID_PROBE_TRIPLES` triples) and answers as ``"pyramid+carried"``, its attitude referring to
    that camera (``camera_fit``); when it fails the chain goes on as without it, and its hypotheses count
    in ``info["hypotheses_total"]`` (the false-match test's look-elsewhere factor) either way.
    """
    from startrack.identify.ndsia import identify_ndsia
    from startrack.identify.pyramid import PyramidSearch
    from startrack.identify.robust import identify_ndsia_robust

    v = np.asarray(vectors_cam, float)
    if method not in ("auto", "pyramid", "ndsia"):
        raise ValueError(f"method must be auto, pyramid or ndsia, got {method!r}")
    tried = []
    t0 = time.perf_counter()
    n_hyp = 0
    pyramid_kwargs = {"n_sigma": n_sigma, **(pyramid_kwargs or {})}
    pyramid_db = _once(pyramid_db)  # the probe, its resumption and the refit's second pass share one look-up
    search = None
    if carried_fit is not None and method == "auto" and improved:
        res = _carried_pyramid(v, camera, carried_fit, _get(pyramid_db), sigma_arcsec, pyramid_kwargs)
        tried.append((res.method, res.status, res.reason))
        n_hyp += hypotheses_of(res)
        if res.ok:
            res.info["chain"] = tried
            res.info["hypotheses_total"] = n_hyp
            res.timings_ms["chain_total"] = (time.perf_counter() - t0) * 1e3
            return res
    if method in ("auto", "pyramid"):
        search = PyramidSearch(v, _get(pyramid_db), sigma_arcsec=sigma_arcsec, **pyramid_kwargs)
        # auto with the robust NDSIA: a bounded first attempt (a drifted camera fails Pyramid only after
        # every triple); the rest of the triples are tried after NDSIA, when NDSIA fails
        bounded = method == "auto" and improved
        probe = PYRAMID_PROBE_TRIPLES if bounded else None
        res = search.run(probe, PYRAMID_PROBE_UNCONFIRMED if bounded else None)
        if res.ok or method == "pyramid":
            tried.append(("pyramid", res.status, res.reason))
            res.info["chain"] = tried
            res.info["hypotheses_total"] = n_hyp + hypotheses_of(res)
            return res
        if search.finished:
            tried.append(("pyramid", res.status, res.reason))
            n_hyp += hypotheses_of(res)
            search = None
        else:
            probe_res = res
    if improved:
        oa_px = rule_oa_uncertainty_px(camera) if oa_uncertainty_px is None else oa_uncertainty_px
        res = identify_ndsia_robust(
            v,
            _get(nd_db),
            sigma_arcsec=sigma_arcsec,
            focal_fraction=focal_uncertainty,
            oa_offset_rad=oa_px / camera.focal_length_px,
            verify_catalog=verify_catalog,
            n_sigma=n_sigma,
            **(ndsia_kwargs or {}),
        )
    else:
        kw = {"epsilon_rad": n_sigma * sigma_arcsec * ARCSEC, **(ndsia_kwargs or {})}
        res = identify_ndsia(v, _get(nd_db), sigma_arcsec=sigma_arcsec, **kw)
    if search is not None:  # Pyramid stopped after its probe
        if not res.ok:  # NDSIA failed: Pyramid resumes where it stopped (every baseline answer kept)
            tried.append((res.method, res.status, res.reason))
            n_hyp += hypotheses_of(res)
            res = search.run()
            tried.append(("pyramid", res.status, res.reason))
            n_hyp += hypotheses_of(res)
            res.info["chain"] = tried
            res.info["hypotheses_total"] = n_hyp
            if not res.ok:
                res.reason = "; ".join(f"{m}: {r}" for m, s, r in tried if s == FAILED)
            res.timings_ms["chain_total"] = (time.perf_counter() - t0) * 1e3
            return res
        tried.append(("pyramid", probe_res.status, probe_res.reason))
        n_hyp += hypotheses_of(probe_res)
    tried.append((res.method, res.status, res.reason))
    n_hyp += hypotheses_of(res)
    if res.ok and improved and camera_fitter is not None:
        res = refine_with_camera_fit(
            v,
            res,
            camera=camera,
            catalog_vectors_of=catalog_vectors_of,
            pyramid_db=pyramid_db,
            sigma_arcsec=sigma_arcsec,
            fit_camera=camera_fitter,
            pyramid_kwargs=pyramid_kwargs,
            second_pyramid=refit_pyramid,
        )
        n_hyp += int(res.info.get("second_pass_hypotheses", 0))
    res.info["chain"] = tried
    res.info["hypotheses_total"] = n_hyp
    if not res.ok and method == "auto":
        res.reason = "; ".join(f"{m}: {r}" for m, s, r in tried if s == FAILED)
    res.timings_ms["chain_total"] = (time.perf_counter() - t0) * 1e3
    return res
