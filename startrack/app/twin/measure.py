"""Per-frame measurements of a real frame for the camera twin (identification, background, PSF, stars).

:func:`measure_frame` identifies one image with a :class:`~startrack.app.solver.Solver` and
measures, in the reader's units (:func:`startrack.imageio.read_image`): the star-free tiles and the
background plane (:mod:`startrack.app.twin.noise`), the elliptical PSF of the identified stars
(:mod:`startrack.app.twin.psf_fit`), the identified stars' catalogue magnitudes and colours, and the
detections that are neither identified nor near a catalogue star (false-star candidates). The
attitude kept is refitted to the solver's camera (the scene's) from the identified stars
(:func:`startrack.app.twin.replay_sources.refit_result_attitude`): the solver's own refers to its
in-frame camera fit, and rendering it with the scene's camera would shift every star.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from startrack.app.twin.hotpixels import K_SIGMA, candidates
from startrack.app.twin.noise import (
    Plane,
    TileStats,
    detection_noise,
    fit_plane,
    median_block_ratio,
    noise_correlation,
    star_mask,
    tile_statistics,
)
from startrack.app.twin.psf_fit import PsfFits, fit_elliptical
from startrack.app.twin.replay_sources import refit_result_attitude
from startrack.app.twin.trail import TrailFits, fit_trailed, rate_matrix

#: centroid flags that keep a star out of the PSF and flux fits: SATURATED | MERGED | EDGE
EXCLUDED_FLAGS = 1 | 2 | 8
MIN_PSF_SNR = 15.0
MAX_PSF_STARS = 200
MAX_TRAIL_STARS = 60  # the highest-SNR PSF stars get a trailed-PSF fit (startrack.app.twin.trail)

_EXPOSURE_RE = re.compile(r"(?<![0-9.])(\d+(?:\.\d+)?)\s*s(?:ec|ecs|econds?)?(?![a-z])", re.IGNORECASE)


def exposure_from_name(name: str) -> float | None:
    """An exposure time (s) a file or folder name states (``polar_05sec``, ``0.1s_gain40``), or None."""
    m = _EXPOSURE_RE.search(name)
    if not m:
        return None
    t = float(m.group(1))
    return t if 0 < t <= 3600 else None


@dataclass
class FrameMeasurement:
    """What one frame gives the fit (arrays of the identified, fitted stars are aligned)."""

    name: str
    path: str
    shape: tuple
    identified: bool
    reason: str = ""
    n_detections: int = 0
    n_identified: int = 0
    tiles: TileStats | None = None
    plane: Plane | None = None
    noise_adu: float = float("nan")
    level_median_adu: float = float("nan")
    level_q84_adu: float = float("nan")
    zero_fraction: float = 0.0
    noise_correlation: float = float("nan")
    block_ratio3: float = float("nan")  # R_3 of the star-free tiles (startrack.app.twin.noise.median_block_ratio)
    block_ratio3_sigma: float = float("nan")
    detection_noise_adu: float = float("nan")  # the 3×3 box-filtered noise (startrack.app.twin.noise.detection_noise)
    max_adu: float = 0.0
    psf: PsfFits | None = None
    trail: TrailFits | None = None  # trailed-PSF fits of the brightest PSF stars
    trail_rate_matrix: np.ndarray | None = None  # (N, 2, 3) px per rad of their trails (trail.rate_matrix)
    star_hp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    star_flux_adu: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the centroider's window flux
    star_snr: np.ndarray = field(default_factory=lambda: np.zeros(0))  # and its SNR
    star_b_v: np.ndarray = field(default_factory=lambda: np.zeros(0))
    identified_hp: np.ndarray = field(default_factory=lambda: np.zeros(0))
    detection_flux_adu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    false_flux_adu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    false_sigma_px: np.ndarray = field(default_factory=lambda: np.zeros(0))  # Gaussian fits to those detections
    attitude_radec_roll_deg: tuple | None = None
    R_cam_icrs: np.ndarray | None = None  # refitted to the solver's camera (the scene's), not its in-frame fit
    identified_R_cam_icrs: np.ndarray | None = None  # the solver's, for the camera it solved
    camera_rms_px: float = float("nan")  # identified stars against their pixels through the scene's camera
    psf_sigma_centroider_px: float = float("nan")
    # c and box magnitudes of the isolated PSF stars (startrack.app.twin.concentration), apertures of this radius
    concentration: np.ndarray = field(default_factory=lambda: np.zeros(0))
    box_mag: np.ndarray = field(default_factory=lambda: np.zeros(0))
    window_mag: np.ndarray = field(default_factory=lambda: np.zeros(0))  # -2.5 log10 window flux - Hp, same stars
    box_hip: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # their HIP numbers
    concentration_radius_px: int = 0
    profile: np.ndarray | None = None  # (N, R) encircled-energy profiles of those stars (startrack.app.twin.halo_fit)
    hot_candidates: tuple = (np.zeros(0, np.int64), np.zeros(0))
    result: object = None
    # the false detections the twin gives this frame with no false star drawn (its noise, its hot pixels):
    # startrack.app.twin.false_rate
    twin_false_detections: int = 0

    @property
    def false_stars_drawn(self) -> int:
        """The false stars the twin draws for this frame: its false detections less the twin's own."""
        return max(int(np.asarray(self.false_flux_adu).size) - int(self.twin_false_detections), 0)


def star_free_mask(cents, shape) -> np.ndarray:
    """Star-free pixels: away from every detection and rejected candidate, farther from bright ones."""
    sig = max(float(cents.psf_sigma_px), 0.5)
    xs = np.concatenate([cents.x, cents.rejected_x])
    ys = np.concatenate([cents.y, cents.rejected_y])
    mask = star_mask(shape, xs, ys, 4.0 * sig + 2.0)
    noise = max(float(cents.noise_adu), 1e-6)
    bright = cents.peak_adu > 50 * noise
    if np.any(bright):
        mask |= star_mask(shape, cents.x[bright], cents.y[bright], 10.0 * sig + 6.0)
    very = cents.peak_adu > 1000 * noise
    if np.any(very):
        mask |= star_mask(shape, cents.x[very], cents.y[very], 25.0 * sig + 10.0)
    return mask


def star_free_samples(fm: FrameMeasurement):
    """``(samples, free)``: a measured frame's file samples as read (:func:`startrack.imageio.read_samples`: (H, W) or
    (H, W, channels)) and its star-free pixels (not :func:`star_free_mask`); None without its centroids."""
    from startrack.imageio import read_samples

    res = getattr(fm, "result", None)
    if res is None or getattr(res, "centroids", None) is None:
        return None
    samples = read_samples(fm.path)
    return samples, ~star_free_mask(res.centroids, samples.shape[:2])


def _background(fm: FrameMeasurement, image, mask, tile_px: int) -> None:
    h, w = image.shape
    fm.tiles = tile_statistics(image, mask, tile_px=tile_px)
    free = image[~mask]
    fm.level_median_adu = float(np.median(free))
    fm.level_q84_adu = float(np.percentile(free, 84.134))
    fm.zero_fraction = float(np.mean(free <= 0))
    fm.noise_correlation = noise_correlation(image, mask, tile_px=tile_px)
    fm.block_ratio3, fm.block_ratio3_sigma, _ = median_block_ratio(image, mask, 3, 30)
    fm.detection_noise_adu = detection_noise(image, mask)
    if fm.tiles.mean_adu.size >= 4:
        fm.plane = fit_plane(fm.tiles, w, h)
        fm.noise_adu = float(np.sqrt(np.median(fm.tiles.var_adu2)))


def _trails(fm: FrameMeasurement, image, cents, idx, camera) -> None:
    """Trailed-PSF fits (stamps wide enough for a trail of a few σ) of the highest-SNR PSF stars."""
    top = idx[np.argsort(-np.asarray(cents.snr, float)[idx], kind="stable")[:MAX_TRAIL_STARS]]
    sig = float(cents.psf_sigma_px)
    hw = int(np.clip(np.ceil(4.0 * sig) + 6, 6, 12))
    fm.trail = fit_trailed(image, cents.x[top], cents.y[top], sig, hw)
    fm.trail_rate_matrix = rate_matrix(camera, fm.trail.x_px, fm.trail.y_px)


def _concentration(fm: FrameMeasurement, image, cents, idx, hp, hip) -> None:
    """Concentration and box magnitude of the isolated PSF stars ``idx`` (catalogue magnitudes ``hp``), in
    apertures sized by their trailed fits."""
    from startrack.app.twin.concentration import aperture_radius_px, box_and_aperture, isolated

    tf = fm.trail
    if tf is not None and tf.ok.any():
        fm.concentration_radius_px = aperture_radius_px(tf.sigma_px[tf.ok], tf.length_px[tf.ok])
    else:
        fm.concentration_radius_px = aperture_radius_px([float(cents.psf_sigma_px)])
    R = fm.concentration_radius_px
    keep = isolated(cents.x[idx], cents.y[idx], cents.x, cents.y, R)
    from startrack.app.twin.halo_fit import encircled_profiles

    box, flux = box_and_aperture(image, cents.x[idx[keep]], cents.y[idx[keep]], R)
    ok = (box > 0) & (flux > 0)
    fm.profile = encircled_profiles(image, cents.x[idx[keep]][ok], cents.y[idx[keep]][ok], R)
    fm.concentration = box[ok] / flux[ok]
    fm.box_mag = -2.5 * np.log10(box[ok]) - np.asarray(hp, float)[keep][ok]
    fm.box_hip = np.asarray(hip, np.int64)[keep][ok]
    win = np.asarray(cents.flux, float)[idx[keep]][ok]
    fm.window_mag = (
        np.where(win > 0, -2.5 * np.log10(np.clip(win, 1e-300, None)), np.nan) - np.asarray(hp, float)[keep][ok]
    )


def _stars(fm: FrameMeasurement, res, image, camera) -> None:
    """PSF fits of the identified, unsaturated, isolated stars; their Hp and B-V."""
    cents = res.centroids
    hip = res.identification.hip
    good = (hip >= 0) & ((cents.flags & EXCLUDED_FLAGS) == 0) & (cents.snr >= MIN_PSF_SNR)
    idx = np.flatnonzero(good)[:MAX_PSF_STARS]
    fm.identified_hp = res.catalog.mag[res.catalog.rows_of(hip[hip >= 0])]
    if idx.size == 0:
        return
    fm.psf = fit_elliptical(image, cents.x[idx], cents.y[idx], float(cents.psf_sigma_px))
    _trails(fm, image, cents, idx, camera)
    fm.star_flux_adu = np.asarray(cents.flux, float)[idx]
    fm.star_snr = np.asarray(cents.snr, float)[idx]
    rows = res.catalog.rows_of(hip[idx])
    fm.star_hp = res.catalog.mag[rows]
    _concentration(fm, image, cents, idx, fm.star_hp, hip[idx])
    bv = getattr(res.catalog, "b_v", None)
    fm.star_b_v = np.full(idx.size, np.nan) if bv is None else np.asarray(bv, float)[rows]


#: px: a detection farther than this from every catalogue star (or twice the frame's RMS residual) is false
FALSE_RADIUS_PX = 2.0


def false_radius_px(camera_rms_px: float) -> float:
    """px: :data:`FALSE_RADIUS_PX`, or twice the identified stars' RMS residual where that is larger, so that
    real stars displaced as the identified ones are (98 % of a 2-D Gaussian scatter) are not counted as
    false stars (feb16: 3–4.6 px residuals put half of its unidentified detections within 6 px of a
    catalogue star)."""
    rms = float(camera_rms_px)
    return max(FALSE_RADIUS_PX, 2.0 * rms) if np.isfinite(rms) else FALSE_RADIUS_PX


def away_from_stars(x_px, y_px, star_xy_px, radius_px: float) -> np.ndarray:
    """(N,) bool: the detections at (x, y) (px) farther than ``radius_px`` from every star of ``star_xy_px``
    (S, 2); all of them without stars."""
    q = np.column_stack([np.asarray(x_px, float), np.asarray(y_px, float)])
    s = np.asarray(star_xy_px, float).reshape(-1, 2)
    if q.shape[0] == 0 or s.shape[0] == 0:
        return np.ones(q.shape[0], bool)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(s).query(q, k=1)
    return d > radius_px


def _false_detections(fm: FrameMeasurement, res, deep_catalog, image=None) -> None:
    """Detections neither identified nor within :func:`false_radius_px` of a catalogue star to the render limit:
    their window fluxes and (with ``image``) the σ of Gaussian fits to them (``psf_fit.fit_elliptical``)."""
    from startrack.camera import stars_in_view

    cents = res.centroids
    false = np.flatnonzero(res.identification.hip < 0)
    if false.size and deep_catalog is not None:
        _, _, px = stars_in_view(deep_catalog, np.asarray(res.identification.R_cam_icrs, float), res.solved_camera)
        false = false[away_from_stars(cents.x[false], cents.y[false], px, false_radius_px(fm.camera_rms_px))]
    fm.false_flux_adu = cents.flux[false]
    usable = false[(cents.flags[false] & EXCLUDED_FLAGS) == 0]
    if image is not None and usable.size:
        fits = fit_elliptical(image, cents.x[usable], cents.y[usable], float(cents.psf_sigma_px))
        fm.false_sigma_px = fits.sigma_px[fits.ok]


def measure_frame(solver, path, tile_px: int = 32, deep_catalog=None, hot_k_sigma: float = K_SIGMA) -> FrameMeasurement:
    """Identify and measure one image file (see the module docstring); hot-pixel candidates above
    ``hot_k_sigma`` noise σ (:func:`startrack.app.twin.hotpixels.candidates`)."""
    from startrack.attitude import radec_roll_from_R

    p = Path(path)
    res = solver.identify_image(p, name=p.name, keep_image=True)
    image = np.asarray(res.image, float)
    cents = res.centroids
    fm = FrameMeasurement(name=p.name, path=str(p), shape=image.shape, identified=res.ok, result=res)
    fm.n_detections = len(cents)
    fm.max_adu = float(image.max())
    fm.psf_sigma_centroider_px = float(cents.psf_sigma_px)
    fm.detection_flux_adu = np.asarray(cents.flux, float)
    _background(fm, image, star_free_mask(cents, image.shape), tile_px)
    if res.ok:
        ident = res.identification
        fm.n_identified = int(np.count_nonzero(ident.hip >= 0))
        fm.identified_R_cam_icrs = np.asarray(ident.R_cam_icrs, float)
        R, info = refit_result_attitude(res, solver.camera)
        fm.R_cam_icrs = np.asarray(R, float)
        fm.camera_rms_px = float(info.get("scene_camera_rms_px", float("nan")))
        fm.attitude_radec_roll_deg = tuple(float(v) for v in radec_roll_from_R(fm.R_cam_icrs))
        _stars(fm, res, image, solver.camera)
        _false_detections(fm, res, deep_catalog, image)
    else:
        fm.reason = str(getattr(res.identification, "reason", "") or res.error or "not identified")
    if np.isfinite(fm.noise_adu):
        fm.hot_candidates = candidates(image, fm.noise_adu, k_sigma=hot_k_sigma)
    res.image = None
    return fm


__all__ = [
    "star_free_samples",
    "FrameMeasurement",
    "measure_frame",
    "exposure_from_name",
    "star_free_mask",
    "EXCLUDED_FLAGS",
]
