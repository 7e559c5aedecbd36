"""Ambiguity audit: withdraw identifications that a fainter catalogue star explains better, or that the
answer's own residual scatter does not explain (a blend with an uncatalogued source)."""

from __future__ import annotations

import numpy as np

from startrack.attitude import angular_residuals_arcsec, solve_wahba_svd
from startrack.camera import Camera, pixel_columns
from startrack.catalog import Catalog
from startrack.geometry import ARCSEC_PER_RAD, root_mean_square
from startrack.identify.result import Identification


def nearest_stars(w, vectors_icrs, k: int = 3, margin_rad: float | None = None, grid=None):
    """``(chord distances (N, k), rows (N, k))`` of the ``k`` catalogue vectors nearest each of ``w`` (N, 3).

    ``grid``: a :class:`~startrack.identify.sky_grid.SkyGrid` of ``vectors_icrs`` (the same array): the
    directions whose ``k`` nearest lie within its band height are answered from the cells around them
    (:func:`~startrack.identify.sky_grid.nearest_in_grid`: the same rows and distances), the rest as below.

    What ``cKDTree(vectors_icrs).query(w, k)`` returns, without a tree (scipy.spatial costs ~0.25 s to
    import and the deep catalogue's tree more to build, in every process): the stars of a cone around
    ``w`` are scanned, the cone ``margin_rad`` wider than ``w`` spreads (default: three times the
    radius that holds ``k`` stars on average); a direction whose k-th neighbour lies beyond that
    margin is scanned against every star, so the answer is exact either way. The cone test and the
    scan are one compiled pass over the catalogue
    (:func:`startrack.identify.audit_kernels._nearest_in_cone`, no BLAS); equal dot products rank the
    lower row first, equal distances keep that order.
    """
    from startrack.identify.audit_kernels import _nearest_in_cone

    w = np.ascontiguousarray(np.asarray(w, float).reshape(-1, 3))
    v = np.ascontiguousarray(vectors_icrs, float)
    n, k = w.shape[0], min(k, v.shape[0])
    if n == 0 or k == 0:
        return np.zeros((n, k)), np.zeros((n, k), np.int64)
    if grid is not None:
        if grid.source is not vectors_icrs:
            raise ValueError("grid must be built from vectors_icrs (the same array)")
        from startrack.identify.sky_grid import nearest_in_grid

        d, j, found = nearest_in_grid(grid, w, k)
        if not found.all():  # a sparse patch of sky: those directions by the scan
            rest = np.flatnonzero(~found)
            d[rest], j[rest] = nearest_stars(w[rest], v, k, margin_rad)
        return d, j
    if margin_rad is None:
        margin_rad = min(3.0 * np.sqrt(4.0 * k / v.shape[0]), np.pi)  # k stars per π r² of 4π sr
    axis = w.sum(axis=0)
    norm = float(np.sqrt(axis @ axis))
    axis = axis / norm if norm > 0 else w[0].copy()
    spread = float(np.arccos(np.clip(np.min(w @ axis), -1.0, 1.0)))
    d, j = np.empty((n, k)), np.empty((n, k), np.int64)
    count = _nearest_in_cone(w, v, axis, float(np.cos(min(spread + margin_rad, np.pi))), d, j)
    far = d[:, -1] > 2 * np.sin(margin_rad / 2) if count >= k else np.ones(n, bool)
    if np.any(far):  # a star outside the cone could be nearer than the k-th found
        df, jf = np.empty((int(far.sum()), k)), np.empty((int(far.sum()), k), np.int64)
        _nearest_in_cone(np.ascontiguousarray(w[far]), v, axis, -np.inf, df, jf)
        d[far], j[far] = df, jf
    return d, j


#: stars compared with each identified star's residual (its scatter's estimate), at least
MIN_SCATTER_STARS = 5
#: the chance, per frame, of withdrawing a correct star for its residual under Gaussian errors
#: (Bonferroni over the stars tested): a withdrawn star costs one star, a kept wrong one a wrong id
RESIDUAL_OUTLIER_PROBABILITY = 1e-2
#: a star's squared residual must also be at least this many times its group's mean square (4.5
#: times its RMS): real centroid errors have heavier tails than Gaussian ones (saturated cores, JPEG,
#: a PSF cut by the image edge; correct stars of granasat_dmk reach 17 among groups of 30-50 stars,
#: where the Gaussian test alone would withdraw them)
BLEND_MIN_F = 20.0
#: px: a centroid nearer its star's prediction than this is not withdrawn for its residual: sub-pixel
#: offsets are what a correct centroid suffers from a PSF cut by the image edge, its pixel phase or a
#: faint neighbour, many times the scatter of a frame of sharp stars (0.4-0.8 px on the paper's
#: scenes), while another source's light pulls it by a good part of the PSF (and
#: ``startrack.app.truth`` takes a centroid 1.5 px from a star for another source)
BLEND_MIN_OFFSET_PX = 1.0


def _groups(flux, n: int) -> np.ndarray:
    """``(n, n) bool``: row i the stars star i's residual is compared with: those fainter than it
    (``flux``), or the :data:`MIN_SCATTER_STARS` faintest others when fewer are; every other without ``flux``."""
    if flux is None:
        return ~np.eye(n, dtype=bool)
    rank = np.empty(n, np.int64)
    rank[np.argsort(np.asarray(flux, float), kind="stable")] = np.arange(n)
    fainter = rank[None, :] < rank[:, None]
    faintest = (rank[None, :] <= MIN_SCATTER_STARS) & ~np.eye(n, dtype=bool)
    return np.where((rank >= MIN_SCATTER_STARS)[:, None], fainter, faintest)


def studentized_f(q_px, pred_px, flux=None):
    """``(F (N,), m (N,), e_px (N,))``: each centroid's residual against the scatter of the fainter ones,
    their count, and the residual (px).

    ``q_px`` (N, 2) the centroids, ``pred_px`` (N, 2) their stars projected with the answer's
    attitude and camera. For each star i, a 2-D similarity ``q ≈ a p + b`` (complex ``a``: scale and
    roll, ``b``: shift; what an attitude or focal length a little off leaves, to first order over a
    narrow field) is fitted by least squares to the other stars, so that a displaced centroid does not
    pull its own prediction. ``F_i`` is star i's residual from that fit over the mean of the residuals
    of the m stars it is compared with (:func:`_groups`; a centroid's error grows as its star gets
    fainter), each squared residual divided by its variance factor (``1 + h`` for the predicted
    star, ``1 - h`` for the fitted ones, ``h`` the leverage). Under isotropic Gaussian errors no
    smaller for the fainter stars, ``F_i`` follows F(2, 2m) (approximately: the group's residuals
    share the fit's four parameters with the rest). ``e_px``: the distance of each centroid from its
    star predicted by the fit to the others.
    """
    q = np.asarray(q_px, float) @ np.array([1.0, 1j])
    p = np.asarray(pred_px, float) @ np.array([1.0, 1j])
    n = q.size
    q, p = q - q.mean(), p - p.mean()  # centred: the sums below lose no digits
    out = ~np.eye(n, dtype=bool)  # row i: the fit without star i
    k = n - 1.0
    qm, pm = (q.sum() - q) / k, (p.sum() - p) / k
    var = np.maximum(np.sum(np.abs(p) ** 2) - np.abs(p) ** 2 - k * np.abs(pm) ** 2, 1e-300)
    a = (np.sum(q * np.conj(p)) - q * np.conj(p) - k * qm * np.conj(pm)) / var
    dp = p[None, :] - pm[:, None]
    e2 = np.abs(q[None, :] - (a[:, None] * dp + qm[:, None])) ** 2
    h = 1.0 / k + np.abs(dp) ** 2 / var[:, None]
    g = _groups(flux, n) & out
    m = g.sum(axis=1)
    scaled = np.where(g, e2 / np.maximum(1.0 - h, 1e-12), 0.0)
    s2 = scaled.sum(axis=1) / np.maximum(m, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(s2 > 0, (np.diagonal(e2) / (1.0 + np.diagonal(h))) / s2, 0.0)
    return f, m, np.sqrt(np.diagonal(e2))


def loo_residuals_px(q_px, pred_px) -> np.ndarray:
    """``(N,)`` px: the residuals of :func:`studentized_f` (each star predicted by the similarity
    fitted to the others) in O(N): the full fit's residual over ``1 - h``, ``h`` the star's leverage."""
    q = np.asarray(q_px, float) @ np.array([1.0, 1j])
    p = np.asarray(pred_px, float) @ np.array([1.0, 1j])
    qm, dp = q.mean(), p - p.mean()
    var = max(float(np.sum(np.abs(dp) ** 2)), 1e-300)
    a = np.sum((q - qm) * np.conj(dp)) / var
    h = 1.0 / q.size + np.abs(dp) ** 2 / var
    return np.abs(q - qm - a * dp) / np.maximum(1.0 - h, 1e-12)


def blend_outliers(q_px, pred_px, flux=None, probability: float = RESIDUAL_OUTLIER_PROBABILITY, passes: int = 3):
    """``(N,) bool``: identified centroids too far from their stars for the answer's own scatter.

    :func:`studentized_f` of each star: its chance under F(2, 2m), ``(1 + F/m)^-m``, times the
    stars tested, below ``probability`` makes it an outlier when ``F`` is at least
    :data:`BLEND_MIN_F` and it lies at least :data:`BLEND_MIN_OFFSET_PX` from its predicted star.
    The test is repeated without the outliers found (at most ``passes`` times). Fewer than
    ``MIN_SCATTER_STARS + 2`` stars: none (their scatter is not known). An outlier in a group
    inflates its scale: it hides other outliers rather than expose a correct star.
    """
    f_all = None if flux is None else np.asarray(flux, float)
    q, pred = np.asarray(q_px, float).reshape(-1, 2), np.asarray(pred_px, float).reshape(-1, 2)
    out = np.zeros(q.shape[0], bool)
    from startrack.identify.audit_kernels import _loo_max_px

    for _ in range(passes):
        keep = np.flatnonzero(~out)
        # a star nearer its prediction than the offset is never an outlier: then the O(N²) test is skipped
        # (the largest leave-one-out residual compiled; loo_residuals_px is its numpy reference)
        if keep.size < MIN_SCATTER_STARS + 2 or not _loo_max_px(q[keep], pred[keep]) >= BLEND_MIN_OFFSET_PX:
            break
        f, m, e_px = studentized_f(q[keep], pred[keep], None if f_all is None else f_all[keep])
        log_sf = -m * np.log1p(f / np.maximum(m, 1))
        new = (m >= MIN_SCATTER_STARS) & (e_px >= BLEND_MIN_OFFSET_PX) & (f >= BLEND_MIN_F)
        new &= log_sf + np.log(keep.size) < np.log(probability)
        if not np.any(new):
            break
        out[keep[new]] = True
    return out


def competitors_numpy(w, assigned, hip, deep: Catalog, m_assigned, flux, sigma_rad: float, margin_mag: float, d, j):
    """:func:`startrack.identify.audit_kernels._competitors` in numpy (its reference): (M,) bool, another star
    of ``deep`` (``d``, ``j``: each direction's nearest, :func:`nearest_stars`) closer to the observed
    direction ``w`` than its assigned star ``assigned`` plus the margin, the photometry not keeping it."""
    d_assigned = np.linalg.norm(w - assigned, axis=1)
    margin = 2.0 * max(float(np.sqrt(np.mean(d_assigned**2))), sigma_rad)
    closer = (deep.hip[j] != hip[:, None]) & (d < (d_assigned + margin)[:, None])
    if flux is not None:
        f = np.asarray(flux, float)
        good = f > 0
        fg = f[good]
        if fg.size >= 3 and fg.max() > fg.min():
            m_inst = np.where(good, -2.5 * np.log10(np.where(good, f, 1.0)), np.nan)
            m_obs = m_inst + _nanmedian(m_assigned[good] - m_inst[good])
            photometry_keeps = np.isfinite(m_obs)[:, None] & (
                (np.abs(m_obs - m_assigned) + margin_mag)[:, None] < np.abs(m_obs[:, None] - deep.mag[j])
            )
            closer &= ~photometry_keeps
    return np.any(closer, axis=1)


def _nanmedian(a) -> float:
    """``np.nanmedian`` of a 1-D array, by ``np.median`` when it holds no NaN (the same value, without
    the NaN handling's copies)."""
    return np.nanmedian(a) if np.isnan(a).any() else np.median(a)


def audit_identifications(
    x_px,
    y_px,
    ident: Identification,
    camera: Camera,
    deep: Catalog,
    catalog: Catalog,
    flux=None,
    photometric_margin_mag: float = 1.0,
    deep_grid=None,
) -> int:
    """Withdraw identifications that a fainter catalogue star explains better (in place).

    ``camera`` is the camera the attitude refers to (``ident.camera_for(nominal)``);
    ``catalog`` holds the assigned stars, ``deep`` the fainter competitors.

    With the final attitude (and fitted camera), a centroid keeps its HIP number
    only if no other star of the deeper catalogue ``deep`` is predicted closer to
    it than the assigned star plus twice the residual scatter (or σ): a neighbour
    that close (a faint companion a few pixels from a bright star, or a close
    double such as ν Dra at 62″) may be what was detected, and an identification
    must never be wrong. When
    ``flux`` is given, the photometry can save the assignment: the centroid's
    magnitude (its flux on the zero point of the identified stars) must then be
    closer to the neighbour's than to the assigned star's plus
    ``photometric_margin_mag`` for the identification to be withdrawn. A centroid
    whose residual the scatter of the fainter identified stars does not explain
    (:func:`blend_outliers`) is withdrawn too: a false star or hot pixel a few
    pixels from a catalogue star, inside the matching tolerance of a σ stated for
    worse stars than the frame's, is not that star. The attitude is refitted to
    the stars that remain. Returns how many were withdrawn (``ident.info``:
    ``audit_withdrawn``, and ``audit_residual_outliers`` of them for the residual).
    ``deep_grid``: a :class:`~startrack.identify.sky_grid.SkyGrid` of ``deep.vectors_icrs`` (the
    neighbours looked up around each star instead of in the frame's cone; the same answer).
    """
    sel = np.flatnonzero(ident.hip >= 0)
    if sel.size == 0:
        return 0
    cam = camera
    q = pixel_columns(np.asarray(x_px, float)[sel], np.asarray(y_px, float)[sel])
    R = np.asarray(ident.R_cam_icrs)
    hip = ident.hip[sel]
    rows = catalog.rows_of(hip)  # one look-up for the vectors and the magnitudes
    assigned = np.ascontiguousarray(catalog.vectors_icrs[rows], dtype=np.float64)
    m_assigned = np.ascontiguousarray(catalog.mag[rows], dtype=np.float64)
    f_sel = None if flux is None else np.ascontiguousarray(np.asarray(flux, float)[sel])
    sigma_rad = float(ident.info.get("sigma_arcsec", 0.0)) / ARCSEC_PER_RAD
    fast = _audit_pass(q, cam, R, assigned, hip, m_assigned, f_sel, sigma_rad, photometric_margin_mag, deep, deep_grid)
    if fast is not None:
        v_obs, pred, other_closer, loo_max_px = fast
        # blend_outliers's first test, on the largest leave-one-out residual the pass computed
        clean = sel.size < MIN_SCATTER_STARS + 2 or not loo_max_px >= BLEND_MIN_OFFSET_PX
        outlier = (np.zeros(sel.size, bool) if clean else blend_outliers(q, pred, f_sel)) & ~other_closer
    else:
        from startrack.identify.audit_kernels import _competitors

        v_obs = cam.unproject(q)
        w = v_obs @ R  # observed directions in ICRS
        # the residual of each assigned star (rad, chord), and a neighbour within the measurement scatter competes
        d, j = nearest_stars(w, deep.vectors_icrs, k=3, grid=deep_grid)
        args = _competitor_args(hip, deep, m_assigned, f_sel, sigma_rad, photometric_margin_mag)
        other_closer = _competitors(np.ascontiguousarray(w), assigned, *args, d, j)
        # a centroid displaced far beyond the scatter of the answer's other stars is not (only) its
        # star's light: a blend with a false star or hot pixel within the matching tolerance
        pred = cam.project(assigned @ R.T)
        outlier = blend_outliers(q, pred, f_sel) & ~other_closer
    withdrawn = other_closer | outlier
    if not withdrawn.any():
        return 0
    ident.hip[sel[withdrawn]] = -1
    kept = ~withdrawn
    ident.info["audit_withdrawn"] = int(withdrawn.sum())
    if np.any(outlier):
        ident.info["audit_residual_outliers"] = int(outlier.sum())
    if np.count_nonzero(kept) >= 3:
        r = catalog.vectors_icrs[rows[kept]]
        vk = v_obs[kept]  # the same pixels unprojected with the same camera
        ident.R_cam_icrs = solve_wahba_svd(vk, r)
        res = angular_residuals_arcsec(ident.R_cam_icrs, vk, r)
        ident.residual_rms_arcsec = root_mean_square(res)
    return int(withdrawn.sum())


def _competitor_args(hip, deep: Catalog, m_assigned, flux, sigma_rad: float, margin_mag: float) -> tuple:
    """The arguments of :func:`startrack.identify.audit_kernels._competitors` after the directions and the
    assigned stars' vectors (the compiled pass takes them in the same order)."""
    return (
        np.ascontiguousarray(hip, dtype=np.int64),
        np.ascontiguousarray(deep.hip, dtype=np.int64),
        np.ascontiguousarray(deep.mag, dtype=np.float64),
        m_assigned,
        np.zeros(0) if flux is None else flux,
        float(sigma_rad),
        float(margin_mag),
    )


def _audit_pass(q, cam: Camera, R, assigned, hip, m_assigned, flux, sigma_rad, margin_mag, deep: Catalog, grid):
    """:func:`audit_identifications`'s measurements in one compiled pass
    (:func:`startrack.identify.audit_pass_kernels._audit_pass_pinhole`) for a pinhole camera and a sky grid
    of ``deep``: ``(v_obs, pred, other_closer, loo_max_px)``, or None (another lens model, no grid, a
    direction the grid does not answer: the calls one by one)."""
    if not cam.is_pinhole or grid is None or grid.source is not deep.vectors_icrs:
        return None
    k = 3
    if grid.vectors.shape[0] < k:
        return None
    from startrack.identify.audit_pass_kernels import AUDIT_DONE, _audit_pass_pinhole
    from startrack.identify.sky_grid import grid_kernel_args

    m = q.shape[0]
    v_obs, pred, other_closer = np.empty((m, 3)), np.empty((m, 2)), np.empty(m, np.bool_)
    status, loo_max_px = _audit_pass_pinhole(
        np.ascontiguousarray(q),
        np.array(cam.intrinsics[:4], float),
        np.ascontiguousarray(R, dtype=np.float64),
        assigned,
        *_competitor_args(hip, deep, m_assigned, flux, sigma_rad, margin_mag),
        *grid_kernel_args(grid),
        k,
        v_obs,
        pred,
        other_closer,
    )
    if status != AUDIT_DONE:
        return None
    return v_obs, pred, other_closer, float(loo_max_px)


__all__ = ["audit_identifications", "nearest_stars"]
