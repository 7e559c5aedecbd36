"""The result of centroid extraction and its assembly: flags, rejections, centroid errors, sorting.

:class:`CentroidResult` (the stars of one image, brightest first, with their :class:`CentroidFlag`
bits and the rejected candidates with a :class:`RejectReason`), the centroid error model
(:func:`centroid_sigma_px`), and the helpers with which :func:`startrack.centroid.extract_centroids`
assembles it from the stage outputs (:mod:`startrack.centroid.detect`, :mod:`startrack.centroid.stars`,
:mod:`startrack.centroid.saturated`). Pixel convention (docs/architecture.md): ``image[y, x]``, x the
column, y the row, and (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from startrack.centroid.background import BackgroundMap
from startrack.centroid.detect import Components, Detections
from startrack.centroid.gain import estimate_gain_e_per_adu
from startrack.centroid.saturated import SaturatedStars
from startrack.centroid.stars import StarMeasurements


class CentroidFlag(enum.IntFlag):
    """Bit flags of a centroid (``CentroidResult.flags``)."""

    SATURATED = 1  #: a pixel reached the saturation level, or the star is flat-topped (clipped)
    MERGED = 2  #: its connected component holds more than one star (blend)
    ELONGATED = 4  #: major/minor width ratio above ``elongation_limit`` (blend, smear, trail)
    EDGE = 8  #: the measurement window crosses the image border
    FIT_FAILED = 16  #: ``refine="gaussian"`` failed; the windowed centroid is kept


class RejectReason(enum.IntEnum):
    """Why a detected candidate is not in the star list (``CentroidResult.rejected_reason``)."""

    SMALL = 1  #: component area < ``min_area_px``
    LARGE = 2  #: component area > ``max_area_px``
    HOT_PIXEL = 3  #: one pixel holds most of the light (hot pixel, cosmic-ray hit)
    SHARP = 4  #: narrower than the PSF along one axis (cosmic-ray track)
    FAINT = 5  #: SNR below ``min_snr``, non-positive flux or centroid diverged
    EXTENDED = 6  #: faint per pixel and broader than the PSF along both axes (background structure)


SIGMA_FLOOR_PX = 0.0015  #: systematic floor of ``CentroidResult.sigma_px`` (PSF-model residuals)
SATURATED_SIGMA_FLOOR_PX = 0.02  #: floor of ``sigma_px`` for saturated stars (centroid of the clipped core)
#: pixel-phase error (px RMS per axis) of the windowed centroid of an undersampled PSF of effective σ s:
#: ``PIXEL_PHASE_AMPLITUDE_PX · exp(−PIXEL_PHASE_RATE_PX2 · s²)`` (aliasing of the window-weighted PSF;
#: fitted to rendered frames: 0.070 px at s = 0.67, 0.021 at 0.76, 0.006 at 0.85, < 3e-4 from s = 1.04)
PIXEL_PHASE_AMPLITUDE_PX = 3.7
PIXEL_PHASE_RATE_PX2 = 8.9  #: 1/px²
#: error of a star whose window crosses the image border (EDGE), per axis, in units of the PSF σ s:
#: ``EDGE_ERROR_PSF · s · exp(−d / (EDGE_DECAY_PSF · s))`` at a distance d (px) of the centroid from the
#: border (the truncated window pulls it inwards; rendered frames: 0.5–0.65 s at the border, 0.2 s at 0.7 s)
EDGE_ERROR_PSF = 0.55
EDGE_DECAY_PSF = 0.7


def centroid_sigma_px(
    flux_adu,
    snr,
    psf_sigma_px: float,
    gain_e_per_adu: float | None = None,
    saturated=None,
    *,
    image=None,
    x_px=None,
    y_px=None,
    noise_adu=None,
    clean=None,
    edge=None,
) -> np.ndarray:
    """1σ error per image axis (px) of the Gaussian-windowed centroid, with the systematic terms in quadrature.

    For a Gaussian PSF of σ (the effective ``psf_sigma_px``) and a window of the same σ, the
    centroid's variance is ``σ²/F² · (2·B + (16/9)·S)`` with F the flux, B = 4πσ²·noise² the
    background term and S = F/gain the star's shot-noise term (ADU²), i.e. √2 (background-limited)
    to 4/3 (photon-limited) times the Cramér–Rao bound (σ/SNR)². B comes from ``flux_adu`` and
    ``snr`` (``F²/SNR² = B + S``, the SNR of :class:`CentroidResult`). The gain is
    ``gain_e_per_adu`` when given (then the SNR holds S); otherwise, with ``image``, ``x_px``,
    ``y_px``, ``noise_adu`` (per star) and ``clean`` (stars usable for it), it is measured from the
    stars' own pixels (:func:`estimate_gain_e_per_adu`; the SNR then holds no S), else S = 0
    (bright stars' errors underestimated). In quadrature: the pixel-phase error of an undersampled
    PSF (``PIXEL_PHASE_AMPLITUDE_PX``, ``PIXEL_PHASE_RATE_PX2``), the floor ``SIGMA_FLOOR_PX``, or
    ``SATURATED_SIGMA_FLOOR_PX`` where ``saturated``, and where ``edge`` (windows crossing the border
    of ``image``) the truncated window's pull (``EDGE_ERROR_PSF``, ``EDGE_DECAY_PSF``). Non-positive
    SNR or flux gives inf.
    """
    f = np.asarray(flux_adu, float)
    snr = np.asarray(snr, float)
    ok = (snr > 0) & (f > 0)
    in_snr = bool(gain_e_per_adu)
    if not in_snr and image is not None and f.size:
        use = np.asarray(clean, bool) & ok
        gain_e_per_adu = estimate_gain_e_per_adu(
            image, np.asarray(x_px, float), np.asarray(y_px, float), np.asarray(noise_adu, float), psf_sigma_px, use
        )
    with np.errstate(divide="ignore", invalid="ignore"):
        total = np.where(ok, (f / np.where(ok, snr, 1.0)) ** 2, np.inf)  # B (+ S when the SNR holds it), ADU²
        shot = np.maximum(f, 0.0) / gain_e_per_adu if gain_e_per_adu else np.zeros_like(total)
        back = np.clip(total - shot, 0.0, None) if in_snr else total
        var = np.where(
            ok, float(psf_sigma_px) ** 2 * (2.0 * back + 16.0 / 9.0 * shot) / np.where(ok, f * f, 1.0), np.inf
        )
    phase = PIXEL_PHASE_AMPLITUDE_PX * np.exp(-PIXEL_PHASE_RATE_PX2 * float(psf_sigma_px) ** 2)
    floor = np.full(f.shape, np.hypot(SIGMA_FLOOR_PX, phase))
    if saturated is not None:
        floor = np.where(saturated, np.hypot(SATURATED_SIGMA_FLOOR_PX, phase), floor)
    if edge is not None and image is not None and f.size:
        h, w = np.shape(image)[:2]
        x, y = np.asarray(x_px, float), np.asarray(y_px, float)
        d_px = np.clip(np.minimum.reduce([x, y, w - 1.0 - x, h - 1.0 - y]), 0.0, None)
        s = float(psf_sigma_px)
        floor = np.where(edge, np.hypot(floor, EDGE_ERROR_PSF * s * np.exp(-d_px / (EDGE_DECAY_PSF * s))), floor)
    return np.sqrt(var + floor * floor)


@dataclass
class CentroidResult:
    """Stars found in one image, brightest (largest ``flux``) first.

    Attributes
    ----------
    x, y : (N,) float64
        Centroid in px: x the column, y the row, (0, 0) the centre of the top-left pixel.
    flux : (N,) float64
        Background-subtracted sum of the (2r+1)² window in ADU (the whole component,
        grown by r, for saturated stars: a lower bound).
    snr : (N,) float64
        Signal-to-noise ratio of the star's optimal (PSF-weighted) measurement:
        ``flux / sqrt(4·π·σ_PSF²·noise² + flux/gain)``, where σ_PSF is the effective
        (pixel-sampled) PSF width ``psf_sigma_px``, ``4πσ²`` the noise-equivalent area of a
        Gaussian PSF, ``noise`` the local background noise per pixel in ADU, and the shot
        term is present only when ``gain_e_per_adu`` is given (else background-limited).
    sigma_px : (N,) float64
        Estimated 1σ error of the centroid along each image axis (x and y alike), in px
        (:func:`centroid_sigma_px`): the Cramér–Rao bound of a Gaussian PSF,
        σ_PSF²/N_e · (1 + 4π σ_PSF² b/N_e), times the windowed centroid's efficiency factor (√2
        background-limited, 4/3 photon-limited), from the flux, the local background noise,
        ``psf_sigma_px`` and the gain (``gain_e_per_adu``, else measured from the stars' own pixels,
        :func:`estimate_gain_e_per_adu`), with in quadrature the pixel-phase error of an undersampled
        PSF, a small floor (larger for saturated stars, ``SATURATED_SIGMA_FLOOR_PX``) and, for EDGE
        stars, the pull of the truncated window. Round PSF assumed (ELONGATED trails err more along
        the trail).
    flags : (N,) int32
        :class:`CentroidFlag` bits.
    peak_adu : (N,) float64
        Highest background-subtracted pixel near the centroid.
    area_px : (N,) int
        Area of the star's connected component in the detection mask.
    background_adu, noise_adu : float
        Median background level and per-pixel 1σ noise over the image (ADU).
    background : BackgroundMap or None
        The coarse background/noise map (``background.upsample()`` for a full image).
    psf_sigma_px : float
        Effective PSF σ used for the windows (estimated from the image unless given).
    saturation_adu : float or None
        Saturation level used for the SATURATED flag.
    rejected_x, rejected_y : (M,) float64; rejected_reason : (M,) int
        Candidates that were detected but rejected, with a :class:`RejectReason`.
    timings_ms : dict
        Wall time of the stages (``background``, ``detect``, ``measure``, ``refine``, ``total``).
    shape : (int, int)
        (H, W) of the image.
    """

    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    snr: np.ndarray
    sigma_px: np.ndarray
    flags: np.ndarray
    peak_adu: np.ndarray
    area_px: np.ndarray
    background_adu: float
    noise_adu: float
    background: BackgroundMap | None
    psf_sigma_px: float
    saturation_adu: float | None
    rejected_x: np.ndarray
    rejected_y: np.ndarray
    rejected_reason: np.ndarray
    timings_ms: dict = field(default_factory=dict)
    shape: tuple = (0, 0)

    def __len__(self) -> int:
        return int(self.x.size)

    @property
    def xy(self) -> np.ndarray:
        """(N, 2) centroids ``[x, y]`` in px."""
        return np.column_stack([self.x, self.y])

    def has_flag(self, flag) -> np.ndarray:
        """(N,) bool: stars with any of the bits of ``flag``."""
        return (self.flags & int(flag)) != 0

    def flag_names(self, i: int) -> list[str]:
        """Names of the flags of star ``i``."""
        return [f.name for f in CentroidFlag if self.flags[i] & f]

    def stars_as_dicts(self) -> list[dict]:
        """``[{x, y, flux, snr, sigma_px, flags}, ...]`` with plain Python numbers (for JSON)."""
        return [
            {
                "x": float(self.x[i]),
                "y": float(self.y[i]),
                "flux": float(self.flux[i]),
                "snr": float(self.snr[i]),
                "sigma_px": float(self.sigma_px[i]),
                "flags": int(self.flags[i]),
            }
            for i in range(len(self))
        ]

    def subset(self, index) -> CentroidResult:
        """A result with only the stars ``index`` (bool mask or integer indices), in that order."""
        kw = {k: getattr(self, k)[index] for k in ("x", "y", "flux", "snr", "sigma_px", "flags", "peak_adu", "area_px")}
        return CentroidResult(
            **kw,
            background_adu=self.background_adu,
            noise_adu=self.noise_adu,
            background=self.background,
            psf_sigma_px=self.psf_sigma_px,
            saturation_adu=self.saturation_adu,
            rejected_x=self.rejected_x,
            rejected_y=self.rejected_y,
            rejected_reason=self.rejected_reason,
            timings_ms=dict(self.timings_ms),
            shape=self.shape,
        )


def _empty_result(
    shape,
    bg=None,
    psf_sigma_px=float("nan"),
    saturation=None,
    rejected=None,
    timings=None,
    level=float("nan"),
    noise=float("nan"),
) -> CentroidResult:
    f = np.zeros(0)
    rx, ry, rr = rejected if rejected is not None else (f, f, np.zeros(0, int))
    return CentroidResult(
        x=f,
        y=f.copy(),
        flux=f.copy(),
        snr=f.copy(),
        sigma_px=f.copy(),
        flags=np.zeros(0, np.int32),
        peak_adu=f.copy(),
        area_px=np.zeros(0, int),
        background_adu=level,
        noise_adu=noise,
        background=bg,
        psf_sigma_px=psf_sigma_px,
        saturation_adu=saturation,
        rejected_x=rx,
        rejected_y=ry,
        rejected_reason=rr,
        timings_ms=timings or {},
        shape=tuple(shape),
    )


class _Rejections:
    """Rejected candidates in the order they are found: positions in px and :class:`RejectReason` codes."""

    def __init__(self):
        self._x, self._y, self._reason = [], [], []

    def add(self, x_px, y_px, reason) -> None:
        """Append candidates at ``x_px, y_px`` (float64 arrays) with one reason, or one per candidate."""
        if np.size(x_px):
            self._x.append(x_px)
            self._y.append(y_px)
            self._reason.append(np.asarray(reason, int) * np.ones(np.shape(x_px), int))

    def arrays(self):
        """(x_px, y_px, reason) arrays: (M,) float64, float64, int."""
        rx = np.concatenate(self._x) if self._x else np.zeros(0)
        ry = np.concatenate(self._y) if self._y else np.zeros(0)
        rr = np.concatenate(self._reason).astype(int) if self._reason else np.zeros(0, int)
        return rx, ry, rr


def _reject_by_area(rejected: _Rejections, comps: Components, min_area_px: int, max_area_px: int) -> None:
    """Record components outside the area limits (at their bounding-box centre)."""
    area, bx, by, bw, bh = comps.area_px, comps.left_px, comps.top_px, comps.width_px, comps.height_px
    for cond, reason in ((area < min_area_px, RejectReason.SMALL), (area > max_area_px, RejectReason.LARGE)):
        rejected.add(bx[cond] + 0.5 * (bw[cond] - 1), by[cond] + 0.5 * (bh[cond] - 1), reason)


def _reject_unsaturated(rejected: _Rejections, det: Detections, stars: StarMeasurements) -> None:
    """Record the unsaturated stars that fail a test (at their brightest pixel), one reason each."""
    hot, sharp, extended, faint = stars.hot, stars.sharp, stars.extended, stars.faint
    x_px, y_px = det.peak_x_px + stars.peak_dx_px, det.peak_y_px + stars.peak_dy_px
    for cond, reason in (
        (hot, RejectReason.HOT_PIXEL),
        (sharp & ~hot, RejectReason.SHARP),
        (extended, RejectReason.EXTENDED),
        (faint & ~hot & ~sharp & ~extended, RejectReason.FAINT),
    ):
        rejected.add(x_px[cond].astype(float), y_px[cond].astype(float), reason)


def _star_flags(det: Detections, stars: StarMeasurements) -> np.ndarray:
    """(N,) int32 :class:`CentroidFlag` bits of the unsaturated stars (without FIT_FAILED)."""
    flags = np.zeros(det.peak_x_px.size, np.int32)
    flags[det.merged] |= CentroidFlag.MERGED
    flags[stars.elongated] |= CentroidFlag.ELONGATED
    flags[stars.edge] |= CentroidFlag.EDGE
    return flags


def _unsaturated_columns(det: Detections, stars: StarMeasurements, dx_px, dy_px, flags, good) -> dict:
    """The :class:`CentroidResult` star columns of the ``good`` unsaturated stars (centroids ``peak + d``)."""
    gx = (det.peak_x_px + dx_px)[good]
    gy = (det.peak_y_px + dy_px)[good]
    return dict(
        x=gx.astype(float),
        y=gy.astype(float),
        flux=stars.flux_adu[good],
        snr=stars.snr[good],
        flags=flags[good],
        peak_adu=stars.peak_adu[good],
        area_px=det.components.area_px[det.peak_label[good] - 1].astype(int),
    )


def _append_saturated(out: dict, sat: SaturatedStars) -> dict:
    """``out`` (star columns) with the saturated stars appended, flagged SATURATED (and EDGE)."""
    if not sat.x_px.size:
        return out
    flags = np.where(sat.edge, int(CentroidFlag.SATURATED | CentroidFlag.EDGE), int(CentroidFlag.SATURATED))
    add = dict(
        x=sat.x_px,
        y=sat.y_px,
        flux=sat.flux_adu,
        snr=sat.snr,
        flags=flags.astype(np.int32),
        peak_adu=sat.peak_adu,
        area_px=sat.area_px,
    )
    return {k: np.concatenate([out[k], add[k]]) for k in out}


def _close_pairs(x, y, min_sep_px: float) -> np.ndarray:
    """(K, 2) index pairs (i < j) of the points closer than ``min_sep_px`` (px) to each other.

    A sweep over the points sorted by x: lag k compares each point with the k-th next one and
    stops at the first lag where no two points are within ``min_sep_px`` in x (O(N) per lag; a
    sparse star list needs one or two).
    """
    o = np.argsort(x, kind="stable")
    xs, ys = x[o], y[o]
    r2 = min_sep_px * min_sep_px
    found = []
    for k in range(1, o.size):
        dx = xs[k:] - xs[:-k]
        if not np.any(dx < min_sep_px):
            break
        dy = ys[k:] - ys[:-k]
        a = np.nonzero(dx * dx + dy * dy < r2)[0]
        if a.size:
            found.append(np.column_stack([o[a], o[a + k]]))
    if not found:
        return np.zeros((0, 2), int)
    pairs = np.concatenate(found)
    return np.sort(pairs, axis=1)


def _drop_duplicates(x, y, order, min_sep_px: float = 1.0):
    """``order`` (brightest first) without detections closer than ``min_sep_px`` to a brighter one."""
    if order.size < 2:
        return order
    pairs = _close_pairs(np.asarray(x, float), np.asarray(y, float), min_sep_px)
    if pairs.size == 0:
        return order
    rank = np.empty(order.size, int)
    rank[order] = np.arange(order.size)
    fainter = np.where(rank[pairs[:, 0]] > rank[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
    drop = np.zeros(np.size(x), bool)
    drop[fainter] = True
    return order[~drop[order]]  # np.isin(order, fainter) by a lookup table (order: a permutation)


def _brightest_first(out: dict, max_stars: int | None) -> dict:
    """Star columns sorted by decreasing flux, without duplicates, cut to ``max_stars``."""
    order = np.argsort(-out["flux"], kind="stable")
    order = _drop_duplicates(out["x"], out["y"], order)
    if max_stars is not None:
        order = order[:max_stars]
    return {k: v[order] for k, v in out.items()}
