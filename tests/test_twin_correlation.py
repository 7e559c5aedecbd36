"""The camera twin's noise correlation (issue 19; startrack.app.twin.correlation): on frames rendered with a
known ``[sensor] noise_correlation_px`` the fit recovers it within 3σ, white noise gives 0, and the twin
matched to a correlated frame measures that frame's R_3."""

import types

import numpy as np
import pytest

from startrack.app.twin.correlation import correlation_term, next_sigma, tile_model_ratio
from startrack.app.twin.measure import star_free_mask
from startrack.app.twin.noise import median_block_ratio
from startrack.centroid import extract_centroids
from startrack.render import Renderer
from startrack.scene import parse_scene

SCENE = """
[camera]
width_px = 480
height_px = 360
focal_length_px = 1200.0
[sensor]
exposure_s = 1.0
read_noise_e = 12.0
gain_e_per_adu = 2.0
bias_adu = 500.0
dark_current_e_per_s = 0.0
bit_depth = 16
full_well_e = 100000.0
noise_correlation_px = {sigma}
[background]
sky_e_per_s = 200.0
[catalog]
mag_limit = 7.0
[false_stars]
max_count = 2
[frames]
seed = 3
"""


def _measured_frames(sigma_px: float, n: int = 3):
    r = Renderer(parse_scene(SCENE.format(sigma=sigma_px), "truth.toml"))
    out = []
    for i in range(n):
        img = np.asarray(r.render_index(i).image, float)
        mask = star_free_mask(extract_centroids(img), img.shape)
        ratio, sd, _ = median_block_ratio(img, mask, 3, 30)
        out.append(types.SimpleNamespace(block_ratio3=ratio, block_ratio3_sigma=sd))
    return out


@pytest.mark.parametrize("sigma_px", [0.5, 0.8])
def test_fitted_correlation_recovers_the_rendered_one_within_3_sigma(sigma_px):
    est = correlation_term(_measured_frames(sigma_px))
    assert est.status == "measured" and est.sigma is not None and est.sigma > 0
    assert abs(est.value - sigma_px) < 3 * est.sigma, (est.value, est.sigma)
    assert est.sigma < 0.1 * sigma_px  # and it is a measurement, not a shrug


def test_white_noise_is_fitted_as_zero():
    est = correlation_term(_measured_frames(0.0))
    assert est.value == 0.0 and est.status == "measured" and "white" in est.note


def test_model_ratio_grows_with_sigma_and_next_sigma_inverts_it():
    r = [tile_model_ratio(s) for s in (0.0, 0.4, 0.6, 1.0)]
    assert all(b > a for a, b in zip(r, r[1:]))
    white = r[0]
    # a measurement that keeps all of the model's excess: the σ of the real ratio itself
    assert np.isclose(next_sigma(tile_model_ratio(0.7), white, white, 0.0), 0.7, atol=1e-3)
    # one that keeps half: a larger σ is asked for
    half = white + 0.5 * (tile_model_ratio(0.5) - white)
    assert next_sigma(tile_model_ratio(0.5), white, half, 0.5) > 0.5


def test_no_frames_is_assumed_white():
    est = correlation_term([types.SimpleNamespace(block_ratio3=float("nan"), block_ratio3_sigma=float("nan"))])
    assert est.value == 0.0 and est.status == "assumed"
