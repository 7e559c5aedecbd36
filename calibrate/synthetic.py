"""Seeded synthetic matches for testing and benchmarking the calibration (no renderer).

Truth: catalogue stars in view of a random attitude are projected by the *actual*
camera (mrcal), Gaussian centroid noise of ``sigma_px`` per image axis is added, a few
matches are optionally replaced by wrong catalogue stars (mis-identifications), and the
initial attitude is what identification with the *nominal* camera would give: Wahba's
solution on the nominal camera's unprojected centroids (outliers included).

Noise convention: the paper's Eq. 2 rotates each direction by θ ~ N(0, σ²) about a random
perpendicular axis, i.e. σ/√2 per image axis. :func:`sigma_px_per_axis` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.attitude import random_attitudes, solve_wahba_svd
from startrack.calibrate.matches import FrameMatches
from startrack.camera import Camera
from startrack.catalog import Catalog

PAPER_F_MM, PAPER_PITCH_MM, PAPER_SIZE_PX = 50.47, 0.018, 1024


def paper_cameras(focal_error: float = 0.02, offset_px=(10.24, -10.24), distortion=None) -> tuple[Camera, Camera]:
    """The paper's nominal camera (Table 2) and an actual one (Test 7 by default).

    Parameters
    ----------
    focal_error : float
        Relative focal-length error δf/f of the actual camera.
    offset_px : (2,)
        Principal point of the actual camera minus the imager centre, px.
    distortion : sequence, optional
        OPENCV coefficients of the actual camera (k1, k2, p1, p2[, k3]).
    """
    nominal = Camera.from_mm(PAPER_F_MM, PAPER_PITCH_MM, PAPER_SIZE_PX, PAPER_SIZE_PX)
    cx0, cy0 = nominal.center_px
    actual = Camera.pinhole(
        nominal.focal_length_px * (1.0 + focal_error),
        PAPER_SIZE_PX,
        PAPER_SIZE_PX,
        cx0 + offset_px[0],
        cy0 + offset_px[1],
        distortion=distortion,
    )
    return nominal, actual


def sigma_px_per_axis(sigma_arcsec: float, camera: Camera, eq2: bool = True) -> float:
    """Per-axis centroid noise (px) of an angular noise ``sigma_arcsec``.

    With ``eq2`` (the paper's Eq. 2: a rotation by θ ~ N(0, σ²) about a random axis
    perpendicular to the star) each image axis gets σ/√2; without it σ per axis.
    """
    s = sigma_arcsec / camera.pixel_scale_arcsec()
    return float(s / np.sqrt(2.0) if eq2 else s)


@dataclass
class SyntheticMatches:
    """Simulated calibration input with its truth.

    Attributes
    ----------
    frames : list of FrameMatches
    R_true : (K, 3, 3)
        True attitudes.
    px_true : list of (N_k, 2)
        Noise-free pixels of the stars imaged (for a wrong match, of the star actually
        imaged, not of the catalogue star it was matched to).
    wrong : list of (N_k,) bool
        Which matches were replaced by a wrong catalogue star.
    nominal, actual : Camera
    sigma_px : float
    """

    frames: list
    R_true: np.ndarray
    px_true: list
    wrong: list
    nominal: Camera
    actual: Camera
    sigma_px: float


def simulate_matches(
    catalog: Catalog,
    nominal: Camera,
    actual: Camera,
    n_frames: int,
    sigma_px: float,
    rng: np.random.Generator,
    *,
    n_wrong: int = 0,
    min_stars: int = 10,
    max_stars: int | None = None,
    edge_margin_px: float = 0.0,
) -> SyntheticMatches:
    """Simulate ``n_frames`` frames of matched stars.

    Parameters
    ----------
    catalog : Catalog
        Stars that can be seen (brightest first).
    nominal, actual : Camera
        What identification believes, and what images the sky.
    n_frames : int
        Number of frames; attitudes with fewer than ``min_stars`` stars are redrawn.
    sigma_px : float
        Gaussian centroid noise per image axis, px.
    rng : numpy.random.Generator
        Source of every random draw.
    n_wrong : int
        Matches per frame whose catalogue vector is replaced by another star in view.
    max_stars : int, optional
        Keep only the brightest stars.
    """
    if n_frames < 0 or sigma_px < 0 or n_wrong < 0:
        raise ValueError(f"n_frames, sigma_px and n_wrong must be >= 0, got {n_frames}, {sigma_px}, {n_wrong}")
    frames, Rs, pxt, wrongs = [], [], [], []
    cos_lim = np.cos(np.radians(actual.fov_deg()["diagonal"] / 2 + 1.0))
    tries = 0
    while len(frames) < n_frames:
        tries += 1
        if tries > 100 * max(n_frames, 1):
            raise ValueError(f"could not find attitudes with >= {min_stars} stars in view")
        R = random_attitudes(rng, 1)[0]
        v = catalog.vectors_icrs @ R.T
        rows = np.flatnonzero(v[:, 2] > cos_lim)
        q = actual.project(v[rows])
        inside = actual.in_image(q, edge_margin_px)
        rows, q = rows[inside], q[inside]
        if max_stars is not None:
            rows, q = rows[:max_stars], q[:max_stars]
        if rows.size < max(min_stars, n_wrong + 3):
            continue
        px = q + rng.normal(0.0, sigma_px, q.shape)
        r = catalog.vectors_icrs[rows].copy()
        wrong = np.zeros(rows.size, bool)
        if n_wrong:
            # a wrong match: a different catalogue star near the field, not among this frame's stars
            others = np.setdiff1d(np.flatnonzero(v[:, 2] > cos_lim), rows)
            idx = rng.choice(rows.size, n_wrong, replace=False)
            r[idx] = catalog.vectors_icrs[rng.choice(others, n_wrong, replace=False)]
            wrong[idx] = True
        R_init = solve_wahba_svd(nominal.unproject(px), r)
        frames.append(
            FrameMatches(name=f"frame{len(frames):03d}", px=px, r_icrs=r, R_init=R_init, hip=catalog.hip[rows])
        )
        Rs.append(R)
        pxt.append(q)
        wrongs.append(wrong)
    return SyntheticMatches(frames, np.array(Rs).reshape(-1, 3, 3), pxt, wrongs, nominal, actual, float(sigma_px))
