"""Colour channels with their own noise (``[output] channel_noise_correlation``, startrack.render.channels;
issue 19): each channel keeps the mono model's mean and σ, channels correlate by ρ, the file holds them
and startrack's reader gives their mean back; old scenes unchanged; the fit recovers ρ from frames."""

import hashlib

import numpy as np
import pytest

from startrack.app.twin.channel_fit import (
    channel_term,
    patch_correlation,
    real_channel_correlation,
    rho_for_correlation,
)
from startrack.frames import write_frame
from startrack.imageio import load_image, read_samples
from startrack.render import Renderer
from startrack.render.channels import channel_adu, channel_correlation
from startrack.render.sensor import SensorModel
from startrack.scene import parse_scene

SCENE = """
camera = {{ width_px = 160, height_px = 120, focal_length_px = 400.0 }}
[sensor]
hot_pixel_count = 3
bit_depth = 8
bias_adu = 10.0
read_noise_e = 2.0
zero_point_photons_per_s = 3e5
[catalog]
mag_limit = 6.5
[false_stars]
max_count = 3
[frames]
seed = 5
{output}
"""


def _scene(output: str):
    return parse_scene(SCENE.format(output=output), "channels.toml")


@pytest.mark.parametrize("rho", [0.0, 0.4, 0.9])
def test_each_channel_keeps_the_mono_sigma_and_pairs_correlate_by_rho(rho):
    sensor = SensorModel(read_noise_e=20.0, gain_e_per_adu=1.0, bias_adu=500.0, bit_depth=16, full_well_e=1e6)
    lam = np.full((300, 300), 225.0)  # shot 15 e, read 20 e: σ = 25 e per channel (quantisation adds 1/12)
    a = channel_adu(lam, sensor, rho, np.random.default_rng(1)).astype(float)
    assert a.shape == (300, 300, 3)
    n = lam.size
    sigma = np.sqrt(225.0 + 400.0 + 1 / 12)
    for c in range(3):
        assert abs(a[..., c].std() / sigma - 1) < 3 / np.sqrt(2 * n) + 1e-3
        assert abs(a[..., c].mean() - 725.0) < 3 * sigma / np.sqrt(n) + 0.01
    # the sample correlation of n independent pairs scatters by (1 - ρ²)/√n
    assert abs(channel_correlation(a) - rho) < 3 * (1 - rho**2) / np.sqrt(n) + 1e-3


def test_channel_noise_is_correlated_between_pixels_as_the_mono_model():
    from startrack.render.correlated import block_ratio

    sensor = SensorModel(read_noise_e=20.0, gain_e_per_adu=1.0, bias_adu=500.0, bit_depth=16, full_well_e=1e6)
    a = channel_adu(np.full((300, 300), 100.0), sensor, 0.5, np.random.default_rng(2), sigma_px=0.8).astype(float)
    g = a[..., 0] - a[..., 0].mean()
    b = g[:300, :300].reshape(100, 3, 100, 3).mean(axis=(1, 3))
    got = 9 * float(b.var()) / float(g.var())
    want = float(block_ratio(0.8, 3))
    assert abs(got / want - 1) < 0.08


def test_bad_channel_arguments_are_refused():
    sensor = SensorModel(read_noise_e=1.0, gain_e_per_adu=1.0, bias_adu=0.0, bit_depth=8, full_well_e=300.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="must be in \\[0, 1\\]"):
        channel_adu(np.zeros((4, 4)), sensor, 1.5, rng)
    with pytest.raises(ValueError, match="an \\(H, W\\) array"):
        channel_adu(np.zeros(4), sensor, 0.5, rng)
    with pytest.raises(ValueError, match="finite and >= 0"):
        channel_adu(-np.ones((4, 4)), sensor, 0.5, rng)


def test_a_colour_scene_writes_channels_whose_mean_the_reader_gives_back(tmp_path):
    sc = _scene("[output]\nrgb = true\nchannel_noise_correlation = 0.3\ndark_subtract_adu = 10.0")
    fr = Renderer(sc).render_index(0)
    assert fr.channels is not None and fr.channels.shape == (120, 160, 3) and fr.channels.dtype == np.uint8
    assert fr.image.dtype == np.float32 and fr.image.shape == (120, 160)
    np.testing.assert_array_equal(fr.image, fr.channels.astype(np.float32).mean(axis=2, dtype=np.float32))
    # the channels differ, so the grey levels have steps of 1/3 ADU
    assert np.any(fr.channels[..., 0] != fr.channels[..., 1])
    thirds = np.round(fr.image * 3) % 3
    assert np.any(thirds == 1) and np.any(thirds == 2)
    img_path, _ = write_frame(tmp_path, 0, fr.stored, fr.truth, output=sc.output)
    back = load_image(img_path)
    assert back.channels == 3
    np.testing.assert_array_equal(back.pixels, fr.image)
    np.testing.assert_array_equal(read_samples(img_path), fr.channels)  # R, G, B order kept


def test_old_scenes_and_equal_channels_render_the_same_bytes():
    plain = Renderer(_scene("[output]\nrgb = true")).render_index(0)
    one = Renderer(_scene("[output]\nrgb = true\nchannel_noise_correlation = 1.0")).render_index(0)
    assert plain.channels is None and one.channels is None
    digest = hashlib.sha256(np.ascontiguousarray(plain.image).tobytes()).hexdigest()
    assert digest == hashlib.sha256(np.ascontiguousarray(one.image).tobytes()).hexdigest()
    assert plain.stored is plain.image


def test_channel_correlation_needs_rgb():
    with pytest.raises(ValueError, match="channel_noise_correlation = 0.5 needs rgb = true"):
        _scene("[output]\nchannel_noise_correlation = 0.5")
    with pytest.raises(ValueError, match="channel_noise_correlation"):
        _scene("[output]\nrgb = true\nchannel_noise_correlation = 1.5")


def test_rho_is_recovered_from_digitised_channels_at_sub_adu_noise():
    # an 8-bit, dark-subtracted sensor at ~0.5 ADU of noise: digitising lowers the channels' correlation
    sensor = SensorModel(read_noise_e=0.5, gain_e_per_adu=1.0, bias_adu=5.0, bit_depth=8, full_well_e=306.0)
    output = _scene("[output]\nrgb = true\ndark_subtract_adu = 5.0").output
    for rho in (0.3, 0.7):
        measured = patch_correlation(rho, sensor, output, 0.0)
        assert measured < rho  # the digitised correlation is lower
        assert abs(rho_for_correlation(measured, sensor, output, 0.0) - rho) < 0.01
    assert rho_for_correlation(0.999, sensor, output, 0.0) > 0.99
    assert rho_for_correlation(1.0, sensor, output, 0.0) == 1.0  # equal channels


def test_frames_real_channel_correlation_is_measured_on_star_free_pixels(tmp_path):
    from types import SimpleNamespace

    from startrack.centroid import extract_centroids

    sc = _scene("[output]\nrgb = true\nchannel_noise_correlation = 0.5\n[background]\nsky_e_per_s = 400.0")
    frames = []
    for i in range(2):
        fr = Renderer(sc).render_index(i)
        p, _ = write_frame(tmp_path, i, fr.stored, fr.truth, output=sc.output)
        frames.append(SimpleNamespace(path=str(p), result=SimpleNamespace(centroids=extract_centroids(fr.image))))
    r, _, n = real_channel_correlation(frames)
    assert n == 2
    # ~20 e of noise per channel: digitising at 1 ADU barely lowers ρ
    assert abs(r - 0.5) < 0.05
    grey = SimpleNamespace(path=str(tmp_path / "grey.png"), result=frames[0].result)
    fr = Renderer(_scene("")).render_index(0)
    write_frame(tmp_path, 9, fr.image, fr.truth, stem="grey")
    assert real_channel_correlation([grey])[2] == 0


def test_the_fit_writes_rho_only_for_colour_frames_at_sub_adu_noise(tmp_path):
    from types import SimpleNamespace

    from startrack.centroid import extract_centroids

    # an 8-bit dark-subtracted colour camera at ~0.5 ADU of noise, as openstartracker's feb16 frames
    text = "[output]\nrgb = true\nchannel_noise_correlation = 0.6\ndark_subtract_adu = 5.0"
    sc = parse_scene(
        SCENE.format(output=text)
        .replace("bias_adu = 10.0", "bias_adu = 5.0")
        .replace("read_noise_e = 2.0", "read_noise_e = 0.5"),
        "c.toml",
    )
    fr = Renderer(sc).render_index(0)
    p, _ = write_frame(tmp_path, 0, fr.stored, fr.truth, output=sc.output)
    cents = extract_centroids(fr.image)
    frame = SimpleNamespace(path=str(p), result=SimpleNamespace(centroids=cents))
    assert cents.noise_adu < 1.0
    term = channel_term([frame], sc)
    assert term is not None and term.status == "measured"
    assert abs(float(term.value) - 0.6) < 0.1  # the scene's ρ, back through the digitised channels
    noisy = SimpleNamespace(path=frame.path, result=SimpleNamespace(centroids=SimpleNamespace(noise_adu=2.7)))
    assert channel_term([noisy], sc) is None
