"""Pyramid star identification (Mortari, Bruccoleri & Junkins 2004; Section 1 of the paper).

Input: observed unit vectors in the nominal camera frame (brightest first) and
a :class:`~startrack.identify.pairs.PyramidDatabase`. Steps:

1. **Unique triangle.** Star triples ``(i, j, k)`` of the brightest
   ``max_stars`` observations are taken in pattern-shifting order
   (:func:`~startrack.identify.kernels.pattern_shifting_array`). For each, the
   three interstellar angles are searched in the pair database with the
   k-vector over ``θ ± ε`` (``ε = n_sigma · sigma_arcsec``). Catalogue
   triangles ``(I, J, K)`` are built by joining the ``ij`` and ``ik``
   candidate pairs on their shared star ``I`` (the ``ij`` candidates grouped by
   star once a search, :mod:`startrack.identify.star_lists`, and the ``ik`` ones
   scanned against them) and checking the third side ``JK`` against
   ``θ_jk ± ε``. The mirror image is rejected by the sign of the triple
   product ``b_i · (b_j × b_k)`` versus ``r_I · (r_J × r_K)`` whenever the
   observed sign is clear of the noise. Exactly one catalogue
   triangle must remain, and none of its stars may be one of a close
   catalogue double (closer than ``double_sigma · ε``: indistinguishable).
2. **Reference star.** Another observation ``r`` confirms the triangle when
   exactly one catalogue star ``R`` has all three angles to ``I, J, K``
   within ``ε`` of ``θ_ir, θ_jr, θ_kr`` (the triangles ``{i,j,r}``,
   ``{i,k,r}``, ``{j,k,r}`` then have a unique consistent completion) and the
   same orientation. If no observation confirms it, the next triple is tried.
3. **Remaining stars.** Every other observation ``s`` is identified by the
   same technique with all four pyramid stars (angles to ``I, J, K, R`` within
   ``ε``, orientation, exactly one catalogue star, not a close double) or
   discarded. Two observations claiming one catalogue star are both discarded.
4. **Attitude and post-fit checks.** Wahba's problem (SVD, compiled; the same
   solution as :func:`startrack.attitude.solve_wahba_svd`) is solved on the
   identified stars; stars whose residual exceeds ``max_residual_sigma · σ``
   are discarded and the fit repeated. The solution is rejected, and the
   search resumes with the next triple, if a pyramid star is such an outlier,
   fewer than ``min_identified`` stars remain, the RMS residual exceeds
   ``max_rms_sigma · σ``, the residuals show a radial scale (focal-length
   error) worth more than ``max_scale_sigma · σ``, or fewer than
   ``min_present_fraction`` of the catalogue stars that the attitude puts in
   the observed field (no fainter than the faintest identified star) have an
   observation there. After ``max_rejected`` rejected pyramids it gives up.

These checks go beyond the paper's Pyramid, on purpose: with a drifted camera
(the paper's Tests 2, 3, 6-8) the paper's Pyramid still reports an attitude in
40-75 % of the runs, some with wrong stars; this one reports ``failed``
(the cue for NDSIA and calibration) and never a wrong HIP in the benchmark's
runs. Steps 1-4 run in numba-compiled loops (:mod:`startrack.identify.pyramid_kernels`);
precision is favoured over recall everywhere: any ambiguity skips the triple or
discards the star. This module checks the input and parameters, drives the
compiled search chunk by chunk and applies the post-fit thresholds.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from startrack.geometry import ARCSEC_PER_RAD, root_mean_square
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.pairs import PyramidDatabase
from startrack.identify.pyramid_kernels import (
    _FIT_FEW,
    _FIT_PYRAMID_OUTLIER,
    _FIT_UNSETTLED,
    _S_AMBIGUOUS,
    _S_NO_REF,
    _S_TRIPLES,
    _S_UNIQUE,
    _focal_scale,
    _pair_bounds,
    _post_fit_core,
    _predicted_presence,
    _pyramid_core,
    _unit_rows,
)
from startrack.identify.result import IDENTIFIED, Identification
from startrack.identify.star_lists import lists_for, new_owner
from startrack.work_clock import compile_seconds

METHOD = "pyramid"
_NO_LIMIT = 1 << 62  #: the unconfirmed-triangle cap of a search without one


def unconfirmed_note(n_unconfirmed: int, max_unconfirmed: int | None) -> str:
    """``", N unique triangles unconfirmed"`` for the reason of a search stopped at its cap ``max_unconfirmed``
    of them (:meth:`PyramidSearch.run`), else ``""``."""
    if max_unconfirmed is None or n_unconfirmed < max_unconfirmed:
        return ""
    return f", {n_unconfirmed} unique triangles unconfirmed"


def _check_vectors(vectors_cam) -> np.ndarray:
    """``vectors_cam`` (N, 3) as unit vectors (a new C-contiguous array); ValueError for another shape, a
    value that is not finite or a zero vector (compiled: :func:`startrack.identify.pyramid_kernels._unit_rows`)."""
    b = np.ascontiguousarray(vectors_cam, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] != 3:
        raise ValueError(f"vectors_cam must be an (N, 3) array of unit vectors, got shape {b.shape}")
    if b.shape[0] == 0:
        return b.reshape(0, 3)
    out = np.empty_like(b)
    code = _unit_rows(b, out)
    if code == 1:
        raise ValueError("vectors_cam contains NaN or inf")
    if code == 2:
        raise ValueError("vectors_cam contains a zero vector")
    return out


def _close_doubles(db: PyramidDatabase, max_sep_rad: float) -> np.ndarray:
    """Mask of catalogue rows with another catalogue star within ``max_sep_rad``: not distinguishable.

    Made once per database and separation (a search asks it for each frame and σ) and shared: read-only use."""
    memo = db.__dict__.setdefault("_close_doubles", {})
    mask = memo.get(max_sep_rad)
    if mask is None:
        a, b = db.kvector.bounds(-1.0, max_sep_rad)
        mask = np.zeros(db.n_stars, bool)
        mask[db.pair_rows[a:b].ravel()] = True
        if len(memo) >= 64:  # σ values met in a process are few; a sweep over many starts afresh
            memo.clear()
        memo[float(max_sep_rad)] = mask
    return mask


def _check_parameters(sigma_arcsec, n_sigma, max_stars, min_identified, max_residual_sigma, max_rms_sigma) -> None:
    """Raise ValueError for a parameter of :func:`identify_pyramid` out of its range."""
    if not (sigma_arcsec > 0 and np.isfinite(sigma_arcsec)):
        raise ValueError(f"sigma_arcsec must be a positive number of arcsec, got {sigma_arcsec!r}")
    if not (n_sigma > 0 and np.isfinite(n_sigma)):
        raise ValueError(f"n_sigma must be > 0, got {n_sigma!r}")
    if max_stars is not None and int(max_stars) < 4:
        raise ValueError(f"max_stars must be >= 4 or None, got {max_stars!r}")
    if int(min_identified) < 4:
        raise ValueError(f"min_identified must be >= 4 (the pyramid), got {min_identified!r}")
    if not (max_residual_sigma > 0 and max_rms_sigma > 0):
        raise ValueError("max_residual_sigma and max_rms_sigma must be > 0")


class _PostFitChecks(NamedTuple):
    """Bounds of the post-fit checks (see :func:`identify_pyramid`); ``tol_rad`` and ``sigma_rad`` in radians."""

    tol_rad: float
    sigma_rad: float
    min_identified: int
    max_residual_sigma: float
    max_rms_sigma: float
    max_scale_sigma: float | None
    min_present_fraction: float


def _post_fit_check(b, db: PyramidDatabase, rows, pyr, R, res, checks: _PostFitChecks) -> tuple[str, float | None]:
    """Fit the attitude of a confirmed pyramid (``rows``, ``R`` and ``res`` are filled in place) and check it.

    Returns ``(why, scale)``: why the solution is rejected ("" when it is accepted), and the
    observed/predicted radial scale of the fit (None when the fit did not settle).
    """
    code = _post_fit_core(b, db.catalog_vectors_icrs, rows, pyr[:4], checks.tol_rad, checks.min_identified, 3, R, res)
    if code == _FIT_FEW:
        return f"fewer than {checks.min_identified} stars identified", None
    if code == _FIT_PYRAMID_OUTLIER:
        return f"a pyramid star has a post-fit residual > {checks.max_residual_sigma:g} sigma", None
    if code == _FIT_UNSETTLED:
        return "post-fit outliers did not settle", None
    scale, r_rms = _focal_scale(b, db.catalog_vectors_icrs, rows, R)
    return _fit_quality_reason(b, db, rows, R, res, scale, r_rms, checks), scale


def _fit_quality_reason(b, db: PyramidDatabase, rows, R, res, scale, r_rms, checks: _PostFitChecks) -> str:
    """Why a settled fit is rejected: RMS residual, focal-length scale, stars missing from the field; "" if none."""
    sel = rows >= 0
    rms = root_mean_square(res[sel])
    rms_scale = abs(scale - 1.0) * r_rms
    if rms > checks.max_rms_sigma * checks.sigma_rad:
        return f"post-fit RMS residual {rms * ARCSEC_PER_RAD:.1f} arcsec > {checks.max_rms_sigma:g} sigma"
    if checks.max_scale_sigma is not None and rms_scale > checks.max_scale_sigma * checks.sigma_rad:
        return (
            f"residuals show a focal-length scale error of {100 * (scale - 1):+.3f} % "
            f"(RMS {rms_scale * ARCSEC_PER_RAD:.1f} arcsec > {checks.max_scale_sigma:g} sigma): camera drifted?"
        )
    if checks.min_present_fraction:
        n_pred, n_present = _predicted_presence(
            b, db.catalog_vectors_icrs, db.catalog_mag, rows, R, np.cos(checks.tol_rad)
        )
        if n_present < checks.min_present_fraction * n_pred:
            return (
                f"only {n_present} of the {n_pred} catalogue stars predicted inside the observed "
                f"field have an observation within {checks.max_residual_sigma:g} sigma"
            )
    return ""


def _failure_reason(rejected: list[str], budget_hit: bool, stats, time_budget_ms) -> str:
    """Why no pyramid was accepted: rejected by the post-fit checks, out of time, or none confirmed."""
    if rejected:
        return f"{len(rejected)} pyramid(s) found but rejected by the post-fit check (last: {rejected[-1]})"
    if budget_hit:
        return f"time budget of {time_budget_ms} ms exhausted after {stats[_S_TRIPLES]} triples"
    if stats[_S_UNIQUE]:
        return f"no reference star confirmed any of {stats[_S_UNIQUE]} unique triangles"
    return f"no unique star triangle among {stats[_S_TRIPLES]} triples"


def _identified(db: PyramidDatabase, rows, pyr, R, res, timings: dict, info: dict) -> Identification:
    """The successful result: HIP per observation, attitude, residuals (arcsec) and the pyramid in ``info``."""
    sel = rows >= 0
    hip = np.full(rows.shape[0], -1, np.int64)
    hip[sel] = db.catalog_hip[rows[sel]]
    res_arcsec = res * ARCSEC_PER_RAD
    info.update(pyramid=[int(x) for x in pyr[:4]], residuals_arcsec=res_arcsec, catalog_rows=rows.copy())
    return Identification(
        status=IDENTIFIED,
        method=METHOD,
        hip=hip,
        R_cam_icrs=R.copy(),
        residual_rms_arcsec=root_mean_square(res_arcsec[sel]),
        reason="",
        timings_ms=timings,
        info=info,
    )


def identify_pyramid(
    vectors_cam,
    db: PyramidDatabase,
    *,
    sigma_arcsec: float = 10.0,
    n_sigma: float = 3.0,
    max_stars: int | None = 30,
    time_budget_ms: float | None = None,
    max_residual_sigma: float = 3.0,
    max_rms_sigma: float = 2.0,
    max_scale_sigma: float | None = 1.5,
    min_present_fraction: float = 0.5,
    min_identified: int = 5,
    double_sigma: float = 4.0,
    max_rejected: int = 3,
    chunk: int = 512,
) -> Identification:
    """Identify observed stars with Pyramid (see the module docstring).

    Parameters
    ----------
    vectors_cam : (N, 3) array_like
        Observed unit vectors in the nominal camera frame, brightest first
        (normalised here). May include false stars.
    db : PyramidDatabase
        Pair database of the catalogue (:func:`~startrack.identify.pairs.load_or_build_pyramid_database`).
    sigma_arcsec : float
        1σ error of an observed direction (the paper's θ of Eq. 2), arcsec; an
        interstellar angle then has about the same 1σ error.
    n_sigma : float
        Range-search half-width ε in units of ``sigma_arcsec`` (the paper: 3).
    max_stars : int or None
        Triples are formed from the brightest ``max_stars`` observations only
        (reference and remaining stars come from all of them); None = all.
    time_budget_ms : float or None
        Stop trying triples after this much wall time (checked every ``chunk``
        triples), numba's first-use compilation left out
        (:mod:`startrack.work_clock`); None = try them all.
    max_residual_sigma : float
        A star whose post-fit residual exceeds this many σ is discarded.
    max_rms_sigma : float
        The solution is rejected if the RMS residual exceeds this many σ.
    max_scale_sigma : float or None
        The solution is rejected if the residuals show a radial scale (a
        focal-length error) whose RMS displacement exceeds this many σ: with a
        drifted focal length, neighbouring catalogue stars can be swapped while
        the attitude fit still looks good. None disables the check.
    min_present_fraction : float
        The solution is rejected unless at least this fraction of the
        catalogue stars that the attitude places inside the observations'
        bounding box, and that are no fainter than the faintest identified
        star, have an observation within ``max_residual_sigma · σ`` (0
        disables). Catches chance pyramids and neighbour swaps with a
        drifted camera.
    min_identified : int
        Fewest identified stars accepted (the four pyramid vertices plus at
        least one more by default: a bare pyramid is too easily a chance match
        when the camera has drifted or ``n_sigma · sigma`` is wide).
    double_sigma : float
        Catalogue stars with a neighbour closer than ``double_sigma · ε`` cannot
        be told apart: they are never reported and never used as vertices.
    max_rejected : int
        Give up after this many pyramids failed the post-fit checks.
    chunk : int
        Triples tried per call of the compiled core.

    Returns
    -------
    Identification
        ``method="pyramid"``; ``hip`` per input (-1 unidentified); on success
        ``R_cam_icrs`` and ``residual_rms_arcsec``; ``timings_ms`` with
        ``search``, ``fit`` and ``total``; ``info`` with ``pyramid`` (the four
        observation indices), ``triples_tried``, ``unique_triangles``,
        ``ambiguous_triangles``, ``unconfirmed_triangles``,
        ``rejected_pyramids``, ``focal_scale`` (observed/predicted radial
        scale) and ``residuals_arcsec`` per input (NaN where unidentified).
    """
    return PyramidSearch(
        vectors_cam,
        db,
        sigma_arcsec=sigma_arcsec,
        n_sigma=n_sigma,
        max_stars=max_stars,
        time_budget_ms=time_budget_ms,
        max_residual_sigma=max_residual_sigma,
        max_rms_sigma=max_rms_sigma,
        max_scale_sigma=max_scale_sigma,
        min_present_fraction=min_present_fraction,
        min_identified=min_identified,
        double_sigma=double_sigma,
        max_rejected=max_rejected,
        chunk=chunk,
    ).run()


class PyramidSearch:
    """A Pyramid search that can stop after some triples and resume where it stopped.

    Takes the arguments of :func:`identify_pyramid`; :meth:`run` tries triples up to a
    given count (all by default) and returns the result so far. Runs that stop and
    resume examine the same triples, in the same order, with the same counts and the
    same answer as one run over them all (the solve chain tries NDSIA between them:
    :func:`startrack.identify.chain.identify_chain`).
    """

    def __init__(
        self,
        vectors_cam,
        db: PyramidDatabase,
        *,
        sigma_arcsec: float = 10.0,
        n_sigma: float = 3.0,
        max_stars: int | None = 30,
        time_budget_ms: float | None = None,
        max_residual_sigma: float = 3.0,
        max_rms_sigma: float = 2.0,
        max_scale_sigma: float | None = 1.5,
        min_present_fraction: float = 0.5,
        min_identified: int = 5,
        double_sigma: float = 4.0,
        max_rejected: int = 3,
        chunk: int = 512,
    ):
        self.t_total = 0.0
        t0 = time.perf_counter()
        self.compile_s0 = compile_seconds()  # the budget leaves out numba's first-use compilation
        b = _check_vectors(vectors_cam)
        n = b.shape[0]
        _check_parameters(sigma_arcsec, n_sigma, max_stars, min_identified, max_residual_sigma, max_rms_sigma)
        self.db, self.b, self.n = db, b, n
        self.time_budget_ms, self.max_rejected, self.chunk = time_budget_ms, max_rejected, chunk
        self.info = {"sigma_arcsec": float(sigma_arcsec), "n_sigma": float(n_sigma), "n_observed": n}
        self.result = None  # the final result (answer, or failure with every triple tried)
        if n < max(4, int(min_identified)):
            self.result = Identification.failed(
                METHOD,
                n,
                f"Pyramid needs at least {max(4, int(min_identified))} observed stars, got {n}",
                timings_ms={"total": (time.perf_counter() - t0) * 1e3},
                info=self.info,
            )
            return
        n_use = n if max_stars is None else min(n, int(max_stars))
        self.n_use = n_use
        self.triples = pattern_shifting_array(n_use)
        self.eps = n_sigma * sigma_arcsec / ARCSEC_PER_RAD
        sigma_rad = sigma_arcsec / ARCSEC_PER_RAD
        self.checks = _PostFitChecks(
            tol_rad=max_residual_sigma * sigma_rad,
            sigma_rad=sigma_rad,
            min_identified=int(min_identified),
            max_residual_sigma=max_residual_sigma,
            max_rms_sigma=max_rms_sigma,
            max_scale_sigma=max_scale_sigma,
            min_present_fraction=min_present_fraction,
        )
        kv = db.kvector
        self.ambiguous = _close_doubles(db, double_sigma * self.eps)
        self.rows = np.full(n, -1, np.int64)
        self.stats = np.zeros(4, np.int64)
        self.pyr = np.full(8, -1, np.int64)
        self.R = np.empty((3, 3))
        self.res = np.empty(n)
        self.pair_bounds = _pair_bounds(b, n_use, kv.sorted_values, kv.K, kv.m, kv.q, self.eps)
        self.owner = new_owner()  # of this thread's star lists while it runs (star_lists.lists_for)
        self.t_next = 0
        self.rejected = []
        self.t_fit = 0.0
        self.t_search = 0.0
        self.budget_hit = False
        self.scale = float("nan")
        self.t_total = time.perf_counter() - t0

    @property
    def finished(self) -> bool:
        """True when the search has its final result (an answer, or every triple tried)."""
        return self.result is not None

    def run(self, max_triples: int | None = None, max_unconfirmed: int | None = None) -> Identification:
        """Try triples until an answer, the end, ``max_triples`` tried in all, or ``max_unconfirmed`` unique
        triangles found in all that no reference star confirmed (None: no limit).

        Returns the final result once :attr:`finished`; otherwise a failed result whose
        reason says where the search stopped (its ``info`` counts the triples so far).
        """
        no_ref_cap = _NO_LIMIT if max_unconfirmed is None else int(max_unconfirmed)
        if no_ref_cap < 1:
            raise ValueError(f"max_unconfirmed must be >= 1 or None, got {max_unconfirmed!r}")
        if self.result is not None:
            return self.result
        t0 = time.perf_counter()
        n_trip = self.triples.shape[0]
        stop_at = n_trip if max_triples is None else min(n_trip, int(max_triples))
        accepted = self._search(stop_at, t0, no_ref_cap)
        t_end = time.perf_counter()
        self.t_total += t_end - t0
        exhausted = accepted or self.t_next >= n_trip or len(self.rejected) >= self.max_rejected or self.budget_hit
        self.info.update(
            triples_tried=int(self.stats[_S_TRIPLES]),
            unique_triangles=int(self.stats[_S_UNIQUE]),
            ambiguous_triangles=int(self.stats[_S_AMBIGUOUS]),
            unconfirmed_triangles=int(self.stats[_S_NO_REF]),
            rejected_pyramids=len(self.rejected),
            n_triples_available=int(n_trip),
            rejections=self.rejected[-5:],
            focal_scale=float(self.scale),
        )
        timings = {"search": self.t_search * 1e3, "fit": self.t_fit * 1e3, "total": self.t_total * 1e3}
        if accepted:
            self.result = _identified(self.db, self.rows, self.pyr, self.R, self.res, timings, dict(self.info))
            return self.result
        if exhausted:
            reason = _failure_reason(self.rejected, self.budget_hit, self.stats, self.time_budget_ms)
            self.result = Identification.failed(METHOD, self.n, reason, timings_ms=timings, info=dict(self.info))
            return self.result
        why = unconfirmed_note(int(self.stats[_S_NO_REF]), max_unconfirmed)
        reason = f"stopped after {self.t_next} of {n_trip} triples{why} (resumable)"
        return Identification.failed(METHOD, self.n, reason, timings_ms=timings, info=dict(self.info))

    def _search(self, stop_at: int, t0: float, no_ref_cap: int = _NO_LIMIT) -> bool:
        """The chunked search up to triple ``stop_at``, or until ``no_ref_cap`` unique triangles in all went
        unconfirmed; True when a pyramid passed the post-fit checks."""
        db, kv = self.db, self.db.kvector
        while self.t_next < stop_at and len(self.rejected) < self.max_rejected and self.stats[_S_NO_REF] < no_ref_cap:
            elapsed_ms = (self.t_total + time.perf_counter() - t0 - (compile_seconds() - self.compile_s0)) * 1e3
            if self.time_budget_ms is not None and elapsed_ms > self.time_budget_ms:
                self.budget_hit = True
                return False
            ts = time.perf_counter()
            t_stop = min(stop_at, self.t_next + self.chunk)
            self.t_next = _pyramid_core(
                self.b,
                self.n_use,
                db.catalog_vectors_icrs,
                db.pair_rows,
                kv.sorted_values,
                kv.K,
                kv.m,
                kv.q,
                self.triples,
                self.t_next,
                t_stop,
                self.eps,
                self.ambiguous,
                self.rows,
                self.stats,
                self.pyr,
                *self.pair_bounds,
                *lists_for(self.owner, self.pair_bounds[1], self.pair_bounds[2], db.n_stars),
                no_ref_cap,
            )
            tf = time.perf_counter()
            self.t_search += tf - ts
            if self.pyr[0] < 0:
                continue
            why, fit_scale = _post_fit_check(self.b, db, self.rows, self.pyr, self.R, self.res, self.checks)
            if fit_scale is not None:
                self.scale = fit_scale
            self.t_fit += time.perf_counter() - tf
            if why:
                self.rejected.append(why)
                self.pyr[:] = -1
                continue
            return True
        return False


__all__ = ["identify_pyramid", "PyramidSearch", "METHOD", "unconfirmed_note"]
