"""NDSIA with honest tolerances and hypothesis verification (beyond the paper).

The paper's NDSIA demands that a star triangle match exactly one database
triangle within ε = 3σ. With honest tolerances (see
:mod:`startrack.identify.tolerance`: a vertex angle moves by about σ / side, so
hundreds of arcseconds for a few-degree side) a triangle usually matches a
handful of database triangles. Instead of discarding such triangles, this
variant treats every match as a hypothesis and verifies it on the whole frame:

1. All kernel triangles of the brightest stars, each with its sorted dihedral
   angles and its tolerance from the centroid noise and the stated
   focal-length and optical-axis uncertainty; tried most discriminating first
   (smallest n-dimensional k-vector window), by orthogonal range search.
2. Per candidate: the vertex correspondence from the sorted angles (both
   orders where two angles are within the tolerance), the handedness (triple
   product sign) check, the focal scale from the ratio of the sides (rejected
   outside the stated uncertainty), and the attitude from the three stars.
   All of it for a whole batch of kernel triangles at once (the range
   searches, a compiled pass over the candidates, one screening call), in the
   order of a per-triangle loop, so the first hypothesis that verifies is the
   same.
3. Verification: catalogue stars are predicted on the imager with that
   attitude and scale; observations within the tolerance of a prediction are
   matched (mutually nearest, unambiguous); the scale and attitude are refitted
   to the matches and the matching repeated with a tight tolerance.
4. The hypothesis is accepted when at least ``min_matches`` stars match and
   at least ``min_match_fraction`` of the predicted catalogue stars are seen.
   A wrong hypothesis puts its predictions at random places, where a chance
   match within tens of arcseconds has a probability of ~1e-4 per star, so a
   handful of extra matches is conclusive.

Returns an :class:`~startrack.identify.result.Identification` with
``method="ndsia-robust"`` and ``info["focal_scale"]`` (observed / catalogue
angular scale near the boresight: the true focal length divided by the nominal one).

This module holds the search (steps 1–2: kernel triangles, candidates, the batch loop);
the compiled pre-check of step 2 is in :mod:`startrack.identify.robust_kernels`, the
verification (steps 3–4) in :mod:`startrack.identify.robust_verify`. A batch's steps 2–4 run as one
compiled call (:mod:`startrack.identify.batch_kernels`); the numpy steps it replaces are its reference.
"""

from __future__ import annotations

import time

import numpy as np

from startrack.geometry import RAD_PER_ARCSEC
from startrack.identify.dihedral import dihedral_angles
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.result import IDENTIFIED, Identification
from startrack.identify.robust_kernels import _precheck
from startrack.identify.robust_verify import (  # noqa: F401 - re-exported (fit_scale_attitude; tests import helpers here)
    _from_tangent,
    _right_handed,
    _sides,
    _tangent,
    _Verifier,
    fit_scale_attitude,
)
from startrack.identify.tolerance import propagated_epsilon
from startrack.work_clock import WorkClock

# vertex orders tried for a kernel triangle (rows: identity, swap of the two smallest angles, of the two largest)
_PERMS = np.array([[0, 1, 2], [1, 0, 2], [0, 2, 1]])


class _Kernels:
    """Kernel triangles in the order they are tried (see :func:`_kernel_triangles`)."""

    def __init__(self, rank, triple_obs, a_sorted, eps, ranked=None):
        self.rank = rank  # (K,) rows of the arrays below, most discriminating first
        self.triple_obs = triple_obs  # (M, 3) observation indices, ordered by ascending dihedral angle
        self.a_sorted = a_sorted  # (M, 3) sorted dihedral angles, rad
        self.eps = eps  # (M,) tolerance, rad
        # (triple_obs[rank] int64, a_sorted[rank], eps[rank]), C-contiguous: what the compiled batches take
        if ranked is None:
            ranked = (
                np.ascontiguousarray(triple_obs[rank], dtype=np.int64),
                np.ascontiguousarray(a_sorted[rank], dtype=np.float64),
                np.ascontiguousarray(eps[rank], dtype=np.float64),
            )
        self.ranked = ranked


def _kernel_triangles(v, db, eps_fn, max_stars: int, max_window: int, max_triangles: int | None) -> _Kernels:
    """Every kernel triangle of the brightest ``max_stars`` observations ``v`` (N, 3), ranked.

    Each triangle's sorted dihedral angles and tolerance at once; then the most
    discriminating first: the smallest per-dimension window of the n-dimensional
    k-vector (an O(1) upper bound of the candidates), so wide, well-measured
    triangles lead and tiny ones, which match thousands of database triangles,
    come last or not at all (windows above ``max_window`` rows are dropped).
    """
    triples = pattern_shifting_array(min(v.shape[0], max_stars))
    terms = getattr(eps_fn, "terms", None)  # a propagated_epsilon's: the compiled pass
    if terms is not None and db.ndkv.ndim == 3:  # the terms, the rank and the ranked rows in one compiled call
        from startrack.identify.batch_kernels import _ranked_triangles

        kv = db.ndkv
        cut = -1 if max_triangles is None else int(max_triangles)
        rank, tri, a_all, eps_all, *ranked = _ranked_triangles(
            np.ascontiguousarray(v, dtype=float), triples, *terms, kv.kvs, kv.z0, kv.inv_h, kv.n_bins, max_window, cut
        )
        return _Kernels(rank, tri, a_all, eps_all, tuple(ranked))
    b_all = v[triples]
    ang_all = dihedral_angles(b_all[:, 0], b_all[:, 1], b_all[:, 2])
    order_all = np.argsort(ang_all, axis=1)
    a_all = np.take_along_axis(ang_all, order_all, axis=1)
    eps_all = eps_fn(b_all, ang_all)
    window = db.ndkv.window_sizes(a_all - eps_all[:, None], a_all + eps_all[:, None]).min(axis=1)
    tri = np.take_along_axis(triples, order_all, axis=1)
    rank = np.argsort(window, kind="stable")
    rank = rank[window[rank] <= max_window]
    if max_triangles is not None:
        rank = rank[:max_triangles]
    return _Kernels(rank, tri, a_all, eps_all)


def _batch_bounds(n: int, batch: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of the kernel-triangle batches: 4, 4, 8, 8, 16, 16, ... up to ``batch`` per step.

    The first few kernel triangles usually succeed, so they are searched alone first, each size
    twice: a batch is searched and pre-checked whole, so a success midway through one wastes the
    rest of it, and two more batches cost far less than half a batch of 16 or 32 wide triangles
    (feb16 frames 3 and 9 verify their 16th triangle). The bounds change only the work done,
    never the answer: the batches are tried in the order of a per-triangle loop.
    """
    starts = [0]
    step = 0
    while starts[-1] < n:
        starts.append(min(starts[-1] + min(4 << (step // 2), batch), n))
        step += 1
    return list(zip(starts[:-1], starts[1:]))


class _PreCheck:
    """Database candidates of a batch of kernel triangles and their vectorised pre-checks.

    Parameters
    ----------
    db : TriangleDatabase
    v : (N, 3)
        Observed unit vectors (nominal camera frame).
    side_sigma_rad : float
        Tolerance of an interstellar angle (``n_sigma · σ · √2``, rad).
    focal_fraction : float
        Stated focal-length uncertainty (fraction).
    max_candidates : int
        Kernel triangles with more database matches than this are skipped.
    """

    def __init__(self, db, v, side_sigma_rad: float, focal_fraction: float, max_candidates: int):
        self.db = db
        self.v = v
        self.side_tol = side_sigma_rad
        self.ff = focal_fraction
        self.max_candidates = max_candidates

    def hypotheses(self, triple_obs, a_sorted, eps):
        """Hypotheses ``(q (H,), obs3 (H, 3), rows (H,))`` of a batch of kernel triangles.

        Per kernel triangle ``q``: its database triangles within the box of its sorted angles ± ε
        (the n-dimensional k-vector) and the L2 ball of Eq. 1 (``|Δangles| < ε √3``; a triangle with
        more than ``max_candidates`` of them is skipped), the vertex orders (both where two sorted angles
        are within 2 ε), then per order its candidates that pass the handedness check and
        one common focal scale of the three sides (each side's ratio within the focal
        uncertainty plus its noise, tested side by side on the survivors, then their
        spread). Ordered by kernel triangle, then vertex order, then candidate, as the
        per-triangle loop they replace.
        """
        # a box over max_candidates is skipped by the pre-check: its query stops there and returns it empty
        offsets, rows, ang = self.db.ndkv.query_many_values(
            a_sorted - eps[:, None], a_sorted + eps[:, None], max_rows=self.max_candidates
        )
        gaps = np.diff(a_sorted, axis=1)
        use = np.column_stack([np.ones(len(eps), bool), gaps[:, 0] < 2 * eps, gaps[:, 1] < 2 * eps])  # (B, 3)
        obs_p = triple_obs[:, _PERMS]  # (B, 3 orders, 3)
        b_obs = self.v[obs_p.reshape(-1, 3)]
        hand_obs = _right_handed(b_obs).reshape(-1, 3)
        sides_obs = _sides(b_obs).reshape(-1, 3, 3)
        # the L2 ball and the size cap are tested in the kernel's loop, on the query's arrays as they come
        h_q, h_k, h_c = _precheck(
            offsets,
            rows,
            self.db.stars,
            self.db.catalog.vectors_icrs,
            use,
            hand_obs,
            sides_obs,
            self.side_tol,
            self.ff,
            box=(ang, a_sorted, eps, self.max_candidates),
        )
        return h_q, obs_p[h_q, h_k], rows[h_c]


def _verify_batch(ver, h_q, h_obs, h_stars, counts, min_matches: int):
    """First hypothesis that verifies: kernel triangles in order, each one's by descending screen count.

    Returns ``(h, verify output)`` (``h`` the hypothesis) or None.
    """
    if h_q.size == 0:
        return None
    bounds = np.flatnonzero(np.diff(h_q)) + 1
    starts = np.concatenate([[0], bounds])
    stops = np.concatenate([bounds, [h_q.size]])
    best = np.maximum.reduceat(counts, starts)
    for s, e in zip(starts[best >= min_matches], stops[best >= min_matches]):
        for h in s + np.argsort(-counts[s:e], kind="stable"):
            if counts[h] < min_matches:
                break
            out = ver.verify(h_obs[h], h_stars[h])
            if out is not None:
                return int(h), out
    return None


#: kernel triangles one compiled call searches at most (more batches than one when they are small) before the
#: time budget is looked at again: a frame usually verifies within the first 16, so one call answers it
CALL_TRIANGLES = 64


class _CompiledBatches:
    """The batches' hypotheses, screen and verification compiled (:func:`_compiled_batch`), several in one call
    (:meth:`batches`), each by :func:`startrack.identify.batch_kernels._batch_pass`."""

    def __init__(self, fixed: tuple):
        self.fixed = fixed

    def batches(self, triple_obs, a_sorted, eps, starts, stops, first: int):
        """Batches ``first``, ... (rows ``starts[b]:stops[b]`` of the ranked triangles) up to the first that
        verifies or :data:`CALL_TRIANGLES` triangles (:func:`startrack.identify.batch_kernels._batch_passes`):
        ``(b, n_hyp_before, n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale)``."""
        from startrack.identify.batch_kernels import _batch_passes

        return _batch_passes(triple_obs, a_sorted, eps, starts, stops, int(first), CALL_TRIANGLES, *self.fixed)


def _compiled_batch(checks: _PreCheck, ver: _Verifier) -> _CompiledBatches:
    """A batch's hypotheses, screen and verification in one compiled call
    (:func:`startrack.identify.batch_kernels._batch_pass`, the same hypotheses and answer as
    :meth:`_PreCheck.hypotheses`, :meth:`_Verifier.screen` and :func:`_verify_batch`), and several batches in
    one (:meth:`_CompiledBatches.batches`)."""
    from startrack.identify.robust_verify import _z_index

    db, k = checks.db, checks.db.ndkv
    z_order, z_sorted = _z_index(ver.r)
    return _CompiledBatches(
        (
            np.ascontiguousarray(checks.v, dtype=np.float64),
            *(k.data, k.entries, k.values, k.fence, k.kvs, k.z0, k.inv_h, k.n_bins),
            int(checks.max_candidates),
            db.stars,
            db.catalog.vectors_icrs,
            float(checks.side_tol),
            ver.t_obs,
            np.ascontiguousarray(ver.lo, dtype=np.float64),
            np.ascontiguousarray(ver.hi, dtype=np.float64),
            float(ver.chord),
            ver.r,
            z_order,
            z_sorted,
            float(ver.focal_fraction),
            float(ver.sigma),
            float(ver.n_sigma),
            float(ver.oa),
            int(ver.min_matches),
            float(ver.min_fraction),
        )
    )


def _identified(out, kernel, n: int, t_obs, vcat, tried: int, hyps: int, t_start: float):
    """The :class:`Identification` of a verified hypothesis ``out = (obs, rows, R, scale)`` of ``kernel`` (3,)."""
    from startrack.identify.verify_kernels import _answer_rms_arcsec

    obs, crow, R, scale = out
    hip = np.full(n, -1, dtype=np.int64)
    hip[obs] = vcat.hip[crow]
    # the residuals of _from_tangent(t_obs[obs] / scale) at R, in one compiled pass (numpy's took ~0.1 ms)
    rms_arcsec = _answer_rms_arcsec(t_obs, obs, float(scale), vcat.vectors_icrs, crow, R)
    dt = (time.perf_counter() - t_start) * 1e3
    return Identification(
        status=IDENTIFIED,
        method="ndsia-robust",
        hip=hip,
        R_cam_icrs=R,
        residual_rms_arcsec=float(rms_arcsec),
        timings_ms={"total": dt},
        info={"focal_scale": scale, "kernel": kernel.tolist(), "triangles_tried": tried, "hypotheses": hyps},
    )


def identify_ndsia_robust(
    vectors_cam,
    db,
    *,
    sigma_arcsec: float = 10.0,
    focal_fraction: float = 0.03,
    oa_offset_rad: float = 0.0,
    n_sigma: float = 3.0,
    max_stars: int = 16,
    min_matches: int = 5,
    min_match_fraction: float = 0.35,
    max_candidates: int = 20000,
    max_triangles: int | None = 400,
    batch: int = 48,
    max_window: int = 300_000,
    verify_catalog=None,
    time_budget_ms: float | None = 3000.0,
) -> Identification:
    """Identify observed stars by NDSIA hypotheses verified on the whole frame.

    Parameters
    ----------
    vectors_cam : (N, 3)
        Observed unit vectors in the nominal camera frame, brightest first.
    db : TriangleDatabase
        The non-dimensional database (:mod:`startrack.identify.triangles`).
    sigma_arcsec : float
        1σ direction error of an observed star.
    focal_fraction : float
        Stated uncertainty of the focal length (fraction): widens the triangle
        tolerance and bounds the accepted focal scale.
    oa_offset_rad : float
        Stated optical-axis uncertainty as an angle (offset_px / f_px).
    n_sigma : float
        Tolerance multiple of the propagated noise.
    max_stars : int
        Kernel triangles are formed from the brightest ``max_stars`` observations.
    min_matches : int
        Fewest matched stars (kernel included) to accept a hypothesis.
    min_match_fraction : float
        Fewest matched stars as a fraction of the catalogue stars predicted in the
        observed field.
    max_candidates : int
        Database matches per kernel triangle beyond which the triangle is skipped.
    max_triangles : int or None
        Kernel triangles tried at most (the most discriminating ones: see the code).
    batch : int
        Kernel triangles searched per vectorised step.
    max_window : int
        Kernel triangles whose smallest k-vector window (rows scanned) exceeds this
        are not searched: too slow and too ambiguous.
    time_budget_ms : float or None
        Give up after this much wall time (checked between compiled calls of at most
        :data:`CALL_TRIANGLES` kernel triangles, between batches on the numpy path), numba's
        first-use compilation left out (:class:`startrack.work_clock.WorkClock`).
    verify_catalog : Catalog, optional
        Stars predicted and matched in the verification (default the database's own).
        A deeper catalogue than the triangle database's helps sparse fields: the
        triangles need only three database stars, the verification counts them all.
    """
    t_start = time.perf_counter()
    clock = WorkClock()
    v = np.asarray(vectors_cam, float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vectors_cam must be (N, 3), got {v.shape}")
    n = v.shape[0]
    if n < 3:
        return Identification.failed("ndsia-robust", n, f"{n} stars: at least 3 are needed")
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    if np.any(v[:, 2] <= 0):
        return Identification.failed("ndsia-robust", n, "observations behind the camera")
    t_obs = _tangent(v)
    sig = sigma_arcsec * RAD_PER_ARCSEC
    vcat = db.catalog if verify_catalog is None else verify_catalog
    ver = _Verifier(
        db, vcat, t_obs, db.fov_rad, sig, min_matches, min_match_fraction, focal_fraction, oa_offset_rad, n_sigma
    )
    kern = _kernel_triangles(
        v,
        db,
        propagated_epsilon(sigma_arcsec, focal_fraction, oa_offset_rad, n_sigma),
        max_stars,
        max_window,
        max_triangles,
    )
    checks = _PreCheck(db, v, n_sigma * sig * np.sqrt(2), focal_fraction, max_candidates)
    batch_pass = _compiled_batch(checks, ver) if db.ndkv.ndim == 3 else None
    bounds = _batch_bounds(len(kern.rank), batch)
    tried = hyps = 0
    if batch_pass is None:  # a database of another dimension: the numpy steps
        for s, e in bounds:
            if time_budget_ms is not None and clock.elapsed_ms() > time_budget_ms:
                break
            sel = kern.rank[s:e]
            h_q, h_obs, h_rows = checks.hypotheses(kern.triple_obs[sel], kern.a_sorted[sel], kern.eps[sel])
            counts = ver.screen(h_obs, db.stars[h_rows])
            found = _verify_batch(ver, h_q, h_obs, db.stars[h_rows], counts, min_matches)
            if found is not None:
                h, out = found
                q = h_q[h]
                hyps_q = hyps + int(np.count_nonzero(h_q <= q))
                return _identified(out, h_obs[h], n, t_obs, vcat, tried + int(q) + 1, hyps_q, t_start)
            tried += len(sel)
            hyps += int(h_q.size)
    elif bounds:  # the compiled batches, as many a call as CALL_TRIANGLES allows
        t_r, a_r, e_r = kern.ranked
        starts = np.array([b[0] for b in bounds], np.int64)
        stops = np.array([b[1] for b in bounds], np.int64)
        b = 0
        while b < len(bounds):
            if time_budget_ms is not None and clock.elapsed_ms() > time_budget_ms:
                break
            last, n_before, n_hyp, h, q, n_upto_q, obs3, obs, rows, R, scale = batch_pass.batches(
                t_r, a_r, e_r, starts, stops, b
            )
            hyps += int(n_before)
            if h >= 0:
                out = (obs, rows, R, float(scale))
                return _identified(out, obs3, n, t_obs, vcat, int(starts[last] + q) + 1, hyps + int(n_upto_q), t_start)
            hyps += int(n_hyp)
            tried = int(stops[last])
            b = int(last) + 1
    dt = (time.perf_counter() - t_start) * 1e3
    return Identification.failed(
        "ndsia-robust",
        n,
        f"no verified hypothesis in {tried} kernel triangles ({hyps} hypotheses)",
        timings_ms={"total": dt},
        info={"triangles_tried": tried, "hypotheses": hyps},
    )
