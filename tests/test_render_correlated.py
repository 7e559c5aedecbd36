"""Correlated pixel noise (``[sensor] noise_correlation_px``, startrack.render.correlated; issue 19): the
per-pixel σ of the white model kept, block-mean variances as the kernel's autocorrelation predicts, old
scenes unchanged, bad values refused."""

import hashlib

import numpy as np
import pytest
from _helpers import first_difference

from startrack.render import Renderer
from startrack.render.correlated import (
    autocorrelation_1d,
    block_ratio,
    correlated_adu,
    correlation_kernel,
    sigma_for_block_ratio,
)
from startrack.render.sensor import SensorModel
from startrack.scene import parse_scene

SCENE = """
[camera]
width_px = 160
height_px = 120
focal_length_px = 400.0
[sensor]
hot_pixel_count = 5{extra}
[catalog]
mag_limit = 6.5
[false_stars]
max_count = 3
[frames]
seed = 7
"""


def _digest(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _block_ratio_measured(img: np.ndarray, m: int) -> float:
    a = img - img.mean()
    h, w = (s // m * m for s in a.shape)
    b = a[:h, :w].reshape(h // m, m, w // m, m).mean(axis=(1, 3))
    return m * m * float(b.var()) / float(a.var())


def test_kernel_keeps_unit_power_and_white_is_the_limit():
    for s in (0.3, 0.7, 1.5):
        k = correlation_kernel(s)
        assert np.isclose(np.sum(k * k), 1.0) and k.size % 2 == 1
    assert np.allclose(block_ratio(0.0, 3), 1.0)
    assert np.allclose(autocorrelation_1d(0.0, 2), [1, 0, 0])
    # brute force: R_m as the sum of the 2-D autocorrelation over pairs of a block's pixels
    s, m = 0.8, 3
    a = autocorrelation_1d(s, m)
    pts = [(i, j) for i in range(m) for j in range(m)]
    brute = sum(a[abs(p[0] - q[0])] * a[abs(p[1] - q[1])] for p in pts for q in pts) / (m * m)
    assert np.isclose(block_ratio(s, m), brute)
    assert np.isclose(sigma_for_block_ratio(float(block_ratio(0.6, 2)), 2), 0.6, atol=1e-6)
    assert sigma_for_block_ratio(0.97, 3) == 0.0


@pytest.mark.parametrize("sigma_px", [0.4, 0.9])
def test_rendered_noise_has_the_white_sigma_and_the_predicted_block_ratios(sigma_px):
    sensor = SensorModel(read_noise_e=30.0, gain_e_per_adu=1.0, bias_adu=1000.0, bit_depth=16, full_well_e=1e6)
    lam = np.full((400, 400), 400.0)  # shot noise 20 e, read noise 30 e: σ = 36.06 e per pixel
    img = correlated_adu(lam, sensor, sigma_px, np.random.default_rng(3)).astype(float)
    white = np.sqrt(400.0 + 30.0**2 + 1 / 12)  # quantisation adds 1/12 ADU² (white)
    n = img.size
    assert abs(img.std() / white - 1) < 3 * np.sqrt(block_ratio(sigma_px, 8)[()] / (2 * n)) + 2e-3
    for m in (2, 3):
        want = float(block_ratio(sigma_px, m))
        got = _block_ratio_measured(img, m)
        sd = want * np.sqrt(2.0 * m * m * float(block_ratio(sigma_px, 6)) / n)  # blocks of nearly independent cells
        assert abs(got - want) < 3 * sd + 0.01, (m, got, want)
    assert abs(img.mean() - 1400.0) < 3 * white * np.sqrt(float(block_ratio(sigma_px, 20)) / n) + 0.5


def test_old_scene_unchanged_by_the_key_at_zero_and_changed_by_it_above():
    base = Renderer(parse_scene(SCENE.format(extra=""), "a.toml"))
    zero = Renderer(parse_scene(SCENE.format(extra="\nnoise_correlation_px = 0.0"), "b.toml"))
    for i in range(2):
        assert _digest(base.render_index(i).image) == _digest(zero.render_index(i).image)
    sc = parse_scene(SCENE.format(extra="\nnoise_correlation_px = 0.7"), "c.toml")
    corr = Renderer(sc).render_index(0)
    assert _digest(corr.image) != _digest(base.render_index(0).image)
    assert "noise_correlation_px = 0.7" in sc.to_toml()
    assert "noise_correlation_px" not in parse_scene(SCENE.format(extra=""), "a").to_toml()
    # same stars and spikes (the draws before the noise are the white path's)
    # (within 1e-12 relative: numpy's SIMD products differ in the last bit with memory alignment)
    again = base.render_index(0).truth
    assert first_difference(corr.truth["stars"], again["stars"], rel=1e-12) is None
    assert first_difference(corr.truth["spikes"], again["spikes"], rel=1e-12) is None


@pytest.mark.parametrize(
    "value, message",
    [
        ("-0.5", "[sensor] noise_correlation_px = -0.5 is not allowed: expected a number in [0, 4]"),
        ("5.0", "noise_correlation_px = 5.0 is not allowed"),
        ("'wide'", "noise_correlation_px = 'wide' is not allowed: expected a number"),
    ],
)
def test_bad_noise_correlation_is_refused_naming_the_key(value, message):
    with pytest.raises(ValueError) as exc:
        parse_scene(SCENE.format(extra=f"\nnoise_correlation_px = {value}"), "bad.toml")
    assert message in str(exc.value) and "bad.toml" in str(exc.value)
