"""The centroider's stated σ (``CentroidResult.sigma_px``) against the rendered truth (issue 14).

Seeded frames of the paper's camera with faint stars rendered (many per frame), centroided without
the gain (as ``startrack identify`` does: the gain is measured from the stars): the errors over
``sigma_px`` have unit robust RMS (1.4826·MAD) within ±20 % in every SNR bin, for a well sampled
and an undersampled PSF, for a read-noise-limited and a photon-limited sensor.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from startrack.attitude import random_attitudes
from startrack.centroid import extract_centroids
from startrack.render import Renderer
from startrack.scene import load_scene

BRIGHT = {"full_well_e": 2e6, "bit_depth": 16, "gain_e_per_adu": 20.0, "zero_point_photons_per_s": 6e7}


def _normalised_errors(psf_sigma_px: float, sensor: dict, n_frames: int = 2, seed: int = 5):
    sc = load_scene("paper/test1").with_section("optics", psf_sigma_px=psf_sigma_px)
    sc = sc.with_section("catalog", render_mag_limit=7.5).with_section("false_stars", max_count=0)
    if sensor:
        sc = sc.with_section("sensor", **sensor)
    renderer, rng = Renderer(sc), np.random.default_rng(seed)
    z, snr = [], []
    for _ in range(n_frames):
        frame = renderer.render(random_attitudes(rng, 1)[0], rng)
        c = extract_centroids(frame.image)
        truth = np.array([[s["x"], s["y"]] for s in frame.truth["stars"]])
        tree = cKDTree(truth)
        d, j = tree.query(c.xy, k=1)
        isolated = tree.query(truth, k=2)[0][:, 1] > 6 * psf_sigma_px + 3
        ok = (d < 1.0) & (c.flags == 0) & isolated[j]
        err = c.xy[ok] - truth[j[ok]]
        z.append(err / c.sigma_px[ok, None])
        snr.append(np.repeat(c.snr[ok], 2).reshape(-1, 2))
    return np.concatenate(z).ravel(), np.concatenate(snr).ravel()


def _robust_rms(z):
    return 1.4826 * float(np.median(np.abs(z - np.median(z))))


@pytest.mark.parametrize("psf_sigma_px", [0.7, 1.0, 1.8])
@pytest.mark.parametrize("sensor", [{}, BRIGHT], ids=["paper", "photon-limited"])
def test_sigma_px_has_unit_normalised_scatter_in_every_snr_bin(psf_sigma_px, sensor):
    z, snr = _normalised_errors(psf_sigma_px, sensor)
    checked = 0
    for lo, hi in [(10, 20), (20, 50), (50, 150), (150, 500), (500, 1e9)]:
        inbin = (snr >= lo) & (snr < hi)
        if np.count_nonzero(inbin) < 60:  # 30 stars (x and y)
            continue
        checked += 1
        rr = _robust_rms(z[inbin])
        assert 0.8 <= rr <= 1.2, f"robust RMS of error/σ {rr:.2f} at SNR {lo}-{hi}, PSF σ {psf_sigma_px} px"
    assert checked >= 2
