"""The paper's vector-level observation model (Eq. 2 and Eq. 3), without pixels.

For fast Monte-Carlo runs: the true camera-frame directions of the catalogue
stars are perturbed by the centroid error of Eq. 2, imaged by the *actual*
camera (Eq. 3: focal length f + δf, optical axis moved by δx, δy) and read
back through the *nominal* camera, which is what the star tracker's software
believes. Carrying Eq. 3 into image space this way (project with the actual
camera, unproject with the nominal one) is exactly the paper's model for a
pinhole and extends it to distortion. With an observer velocity the true
directions are the apparent ones, displaced by stellar aberration
(startrack.aberration), as in the rendered frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.aberration import apparent_catalog
from startrack.camera import Camera, stars_in_view
from startrack.catalog import Catalog
from startrack.geometry import RAD_PER_ARCSEC


@dataclass
class VectorObservation:
    """Observed stars of one frame, brightest first.

    Attributes
    ----------
    vectors_cam : (N, 3)
        Observed unit vectors in the nominal camera frame.
    px : (N, 2)
        Where they fall on the imager (actual camera), px.
    hip : (N,) int64
        True HIP number, -1 for false stars (spikes).
    catalog_rows : (N,) int64
        Row in the catalogue, -1 for spikes.
    mag : (N,)
        Magnitude (spikes get a random magnitude within the catalogue's range).
    R_cam_icrs : (3, 3)
        True attitude.
    """

    vectors_cam: np.ndarray
    px: np.ndarray
    hip: np.ndarray
    catalog_rows: np.ndarray
    mag: np.ndarray
    R_cam_icrs: np.ndarray

    def __len__(self) -> int:
        return int(self.hip.size)


def perturb_directions(b_true, sigma_arcsec: float, rng: np.random.Generator) -> np.ndarray:
    """Eq. 2: rotate each unit vector by θ ~ N(0, σ²) about a random axis perpendicular to it."""
    b = np.asarray(b_true, float)
    if sigma_arcsec == 0 or b.shape[0] == 0:
        return b.copy()
    theta = rng.normal(0.0, sigma_arcsec * RAD_PER_ARCSEC, size=b.shape[0])
    v = rng.standard_normal(b.shape)
    e = np.cross(v, b)
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    # C_p(e, θ) b with e ⊥ b: b cos θ - (e × b) sin θ  (the paper's passive C_p)
    out = b * np.cos(theta)[:, None] - np.cross(e, b) * np.sin(theta)[:, None]
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def observe_vectors(
    catalog: Catalog,
    R_cam_icrs,
    nominal: Camera,
    actual: Camera,
    sigma_arcsec: float,
    rng: np.random.Generator,
    n_spikes: int = 0,
    velocity_kms=None,
    spike_mag_range=None,
) -> VectorObservation:
    """Simulate one frame at the vector level (Eq. 2 then Eq. 3).

    Parameters
    ----------
    catalog : Catalog
        Stars that the tracker can see (magnitude limit applied), brightest first.
    R_cam_icrs : (3, 3)
        True attitude.
    nominal, actual : Camera
        The camera the software believes, and the one that images the sky.
    sigma_arcsec : float
        1σ centroid error θ of Eq. 2.
    rng : numpy.random.Generator
        Source of every random draw.
    n_spikes : int
        False stars, uniformly placed on the imager and at random brightness ranks.
    velocity_kms : (3,) array_like, optional
        Observer velocity w.r.t. the barycentre, km/s, ICRS axes: the stars are seen at their
        aberrated directions (startrack.aberration.aberrate). None: no aberration.
    spike_mag_range : (float, float), optional
        The spikes' magnitudes are uniform in it; None (the paper's): from the catalogue's brightest
        star to its magnitude limit.
    """
    if sigma_arcsec < 0:
        raise ValueError(f"sigma_arcsec must be >= 0, got {sigma_arcsec}")
    if n_spikes < 0:
        raise ValueError(f"n_spikes must be >= 0, got {n_spikes}")
    R = np.asarray(R_cam_icrs, float)
    rows, v_true, _ = stars_in_view(apparent_catalog(catalog, velocity_kms), R, actual)
    v_obs = perturb_directions(v_true, sigma_arcsec, rng)
    px = actual.project(v_obs)
    keep = actual.in_image(px)
    rows, px = rows[keep], px[keep]
    mag = catalog.mag[rows]
    hip = catalog.hip[rows]
    if n_spikes:
        spx = np.column_stack(
            [rng.uniform(-0.5, actual.width_px - 0.5, n_spikes), rng.uniform(-0.5, actual.height_px - 0.5, n_spikes)]
        )
        if spike_mag_range is None:
            lo, hi = (float(catalog.mag.min()) if len(catalog) else 0.0), catalog.mag_limit
        else:
            lo, hi = (float(m) for m in spike_mag_range)
        smag = rng.uniform(lo, hi, n_spikes)
        px = np.vstack([px, spx])
        mag = np.concatenate([mag, smag])
        hip = np.concatenate([hip, np.full(n_spikes, -1, dtype=np.int64)])
        rows = np.concatenate([rows, np.full(n_spikes, -1, dtype=np.int64)])
    order = np.argsort(mag, kind="stable")
    px, mag, hip, rows = px[order], mag[order], hip[order], rows[order]
    return VectorObservation(
        vectors_cam=nominal.unproject(px),
        px=px,
        hip=hip.astype(np.int64),
        catalog_rows=rows.astype(np.int64),
        mag=mag,
        R_cam_icrs=R,
    )


def observe_scene_vectors(
    scene,
    R_cam_icrs,
    rng: np.random.Generator,
    catalog: Catalog | None = None,
    nominal: Camera | None = None,
    actual: Camera | None = None,
) -> VectorObservation:
    """One vector-level frame of a scene (startrack.scene.Scene): the paper's Monte-Carlo run.

    Draws the number of spikes from U[0, ``[false_stars] max_count``] first, then
    calls :func:`observe_vectors` with the scene's cameras and
    ``[centroid_noise] sigma_arcsec``, the spikes' magnitudes in ``[false_stars]`` ``mag_min``..``mag_max``
    when the scene gives ``mag_max`` (a fitted camera twin does; else the paper's catalogue range), and
    the ``[observer]`` velocity (aberration; Earth's
    velocity is computed once per observation time and cached). Pass ``catalog`` (default: the scene's
    tracker catalogue, ``[catalog] mag_limit``) and the cameras to avoid
    rebuilding them for every run.
    """
    cat = scene.load_catalog() if catalog is None else catalog
    nom = scene.nominal_camera() if nominal is None else nominal
    act = scene.actual_camera() if actual is None else actual
    n_spikes = int(rng.integers(0, scene.false_stars.max_count + 1))
    return observe_vectors(
        cat,
        R_cam_icrs,
        nom,
        act,
        scene.centroid_noise.sigma_arcsec,
        rng,
        n_spikes=n_spikes,
        velocity_kms=scene.observer_velocity_kms(),
        spike_mag_range=scene.spike_mag_range if scene.false_stars.mag_max is not None else None,
    )
