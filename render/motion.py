"""Motion smear: star directions along the path the body rate sweeps during an exposure.

A camera turning at body rate ω (rad/s, camera-frame axes) sees a fixed
inertial direction move as ``b(τ) = exp(-[ω×] τ) b(0)``: a rotation about ω by
``-|ω| τ``. The frame's attitude is the one at mid-exposure (τ = 0); the
exposure covers τ ∈ [-t/2, t/2]. The smeared image is the PSF integrated along
the path, approximated by the midpoint rule with steps no longer than
``max_step_sigma`` PSF sigmas (0.25 σ: well below what a centroider or the eye
can tell from the continuous integral).
"""

from __future__ import annotations

import math

import numpy as np

from startrack.geometry import rotation_from_axis_angle


def path_rotations(rate_rad_per_s, exposure_s: float, n_steps: int) -> np.ndarray:
    """Rotations (n_steps, 3, 3) taking mid-exposure camera-frame vectors to sub-step times.

    Sub-step k is at ``τ_k = ((k + ½) / n_steps - ½) exposure_s`` (midpoint rule).
    """
    w = np.asarray(rate_rad_per_s, float)
    speed = float(np.linalg.norm(w))
    taus = ((np.arange(int(n_steps)) + 0.5) / int(n_steps) - 0.5) * float(exposure_s)
    if speed == 0.0:
        return np.repeat(np.eye(3)[None], len(taus), axis=0)
    return rotation_from_axis_angle(w, -speed * taus)


def smear_steps(
    camera,
    v_cam,
    rate_rad_per_s,
    exposure_s: float,
    sigma_px: float,
    max_step_sigma: float = 0.25,
    max_steps: int = 512,
) -> int:
    """Number of sub-steps so that no star moves more than ``max_step_sigma * sigma_px`` per step."""
    v = np.asarray(v_cam, float)
    if v.shape[0] == 0 or not np.any(rate_rad_per_s):
        return 1
    Rs = path_rotations(rate_rad_per_s, exposure_s, 2)  # ±t/4: half the path
    a = camera.project(v @ Rs[0].T)
    b = camera.project(v @ Rs[1].T)
    d = np.nanmax(np.linalg.norm(a - b, axis=1)) * 2.0
    if not np.isfinite(d):
        return 1
    return int(min(max_steps, max(1, math.ceil(d / (max_step_sigma * sigma_px)))))


def smeared_positions(camera, v_cam, rate_rad_per_s, exposure_s: float, n_steps: int) -> np.ndarray:
    """Pixel positions (n_steps, N, 2) of directions ``v_cam`` (N, 3) along the exposure."""
    v = np.asarray(v_cam, float)
    Rs = path_rotations(rate_rad_per_s, exposure_s, n_steps)
    vv = np.einsum("kij,nj->kni", Rs, v)
    return camera.project(vv)


def trail_ends(camera, v_cam, rate_rad_per_s, exposure_s: float) -> np.ndarray:
    """Pixel positions (2, N, 2) of directions ``v_cam`` (N, 3) at the exposure's start and end (τ = ∓t/2).

    The trail a star's light lies along: its smeared image is the PSF spread uniformly over the
    path between them (a constant rate sweeps it at constant speed, so the light centre is the
    mid-exposure position). The path is an arc about ω; the segment between its ends differs from
    it by the sagitta ``r (|ω| t)² / 8`` (px, r the distance from the rate axis's image in px):
    0.002 px for a 0.25 °/s roll 700 px off axis in 1 s.
    """
    v = np.asarray(v_cam, float)
    w = np.asarray(rate_rad_per_s, float)
    speed = float(np.linalg.norm(w))
    taus = np.array([-0.5, 0.5]) * float(exposure_s)
    Rs = np.repeat(np.eye(3)[None], 2, axis=0) if speed == 0.0 else rotation_from_axis_angle(w, -speed * taus)
    return camera.project(np.einsum("kij,nj->kni", Rs, v))


__all__ = ["path_rotations", "smear_steps", "smeared_positions", "trail_ends"]
