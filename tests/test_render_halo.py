"""The renderer's PSF wings and photometric terms (issue 19): ``[optics] psf_halo_fraction`` / ``psf_halo_sigma_px``,
``[photometry] faint_knee_e`` / ``faint_slope`` / ``flux_scatter_mag``: validated, bit-identical when unused, flux
kept, the second moment of the mixture, the faint-end formula, the scatter's draws."""

import numpy as np
import pytest

from startrack.render import Renderer, frame_attitude, frame_rng
from startrack.scene import parse_scene

SCENE = """
[camera]
width_px = 200
height_px = 160
focal_length_px = 500.0
[sensor]
hot_pixel_count = 3
[catalog]
mag_limit = 6.0
[false_stars]
max_count = 3
[frames]
seed = 3
"""


def _render(text, index=0):
    sc = parse_scene(text)
    r = Renderer(sc)
    rng = frame_rng(sc.frames.seed, index)
    return r.render(frame_attitude(sc, index, rng), rng).image


def test_unused_halo_keys_render_the_same_bytes():
    for extra in ("", "[motion]\nangular_rate_deg_per_s = [0.0, 0.2, 0.4]\n"):
        base = _render(SCENE + extra)
        same = _render(SCENE + extra + "[optics]\npsf_halo_sigma_px = 6.0\npsf_halo_fraction = 0.0\n")
        assert base.tobytes() == same.tobytes()


def test_halo_changes_the_frame_and_keeps_the_star_flux():
    text = SCENE + "[optics]\npsf_sigma_px = 1.0\npsf_halo_fraction = 0.4\npsf_halo_sigma_px = 3.0\n"
    assert _render(SCENE).tobytes() != _render(text).tobytes()
    r = Renderer(parse_scene(text))
    R = frame_attitude(r.scene, 0, frame_rng(3, 0))
    idx, val, stars, spikes = r.signal_e(R, frame_rng(3, 0), n_spikes=0)
    xy = np.array([[s["x"], s["y"]] for s in stars])
    inner = (xy[:, 0] > 20) & (xy[:, 0] < 180) & (xy[:, 1] > 20) & (xy[:, 1] < 140)
    # stars far from the edges lose nothing: the signal's total is the stars' (edge ones lose their outer light)
    total = float(np.sum(val))
    assert total <= sum(s["flux_e"] for s in stars) * (1 + 1e-9)
    assert total >= sum(s["flux_e"] for s, k in zip(stars, inner) if k) * (1 - 1e-6)


def test_halo_mixture_second_moment():
    h, sc, sh = 0.3, 1.2, 3.5
    text = SCENE + f"[optics]\npsf_sigma_px = {sc}\npsf_halo_fraction = {h}\npsf_halo_sigma_px = {sh}\n"
    r = Renderer(parse_scene(text))
    # one star, rendered alone through the renderer's stamps
    n, fs, vs = r._smeared_stamps(
        np.array([[100.3, 80.6]]), np.array([[0.0, 0.0, 1.0]]), np.array([1000.0 * (1 - h)]), np.zeros(3), sc, {}
    )
    _, fh, vh = r._smeared_stamps(
        np.array([[100.3, 80.6]]), np.array([[0.0, 0.0, 1.0]]), np.array([1000.0 * h]), np.zeros(3), sh, {}
    )
    img = np.zeros(200 * 160)
    np.add.at(img, np.concatenate([fs, fh]), np.concatenate([vs, vh]))
    img = img.reshape(160, 200)
    yy, xx = np.mgrid[0:160, 0:200]
    var_x = float((img * (xx - 100.3) ** 2).sum() / img.sum())
    assert var_x == pytest.approx((1 - h) * sc**2 + h * sh**2 + 1 / 12, rel=2e-3)
    assert img.sum() == pytest.approx(1000.0, rel=1e-5)


@pytest.mark.parametrize(
    "optics, message",
    [
        ("psf_halo_fraction = 1.2", "psf_halo_fraction = 1.2 is not allowed"),
        ("psf_halo_fraction = -0.1", "psf_halo_fraction = -0.1 is not allowed"),
        ("psf_halo_sigma_px = 0.0", "psf_halo_sigma_px = 0.0 is not allowed"),
        ("psf_halo_fraction = 0.3\npsf_halo_sigma_px = 0.5", "narrower than the core"),
        ('psf_halo_fraction = "lots"', "psf_halo_fraction"),
        ("psf_halo = 0.3", "unknown key 'psf_halo'"),
    ],
)
def test_bad_halo_keys(optics, message):
    with pytest.raises(ValueError, match=message):
        parse_scene(SCENE + "[optics]\n" + optics + "\n")


def test_faint_end_term_in_the_renderer():
    from startrack.render.renderer import faint_end_flux_e

    F = np.array([10.0, 100.0, 1e3, 1e6])
    out = faint_end_flux_e(F, 100.0, 0.5)
    assert np.allclose(out, F * (1 + 100.0 / F) ** -0.5)
    assert out[-1] == pytest.approx(F[-1], rel=1e-4)  # far above the knee: linear
    assert np.array_equal(faint_end_flux_e(F, 0.0, 0.5), F)
    base = SCENE
    text = SCENE + "[photometry]\nfaint_knee_e = 5000.0\nfaint_slope = 0.4\n"
    r0, r1 = Renderer(parse_scene(base)), Renderer(parse_scene(text))
    R = frame_attitude(r0.scene, 0, frame_rng(3, 0))
    _, _, s0, _ = r0.signal_e(R, frame_rng(3, 0), n_spikes=0)
    _, _, s1, _ = r1.signal_e(R, frame_rng(3, 0), n_spikes=0)
    f0 = np.array([s["flux_e"] for s in s0])
    f1 = np.array([s["flux_e"] for s in s1])
    assert np.allclose(f1, f0 * (1 + 5000.0 / f0) ** -0.4)
    assert _render(base + "[photometry]\nfaint_knee_e = 5000.0\n").tobytes() == _render(base).tobytes()
    with pytest.raises(ValueError, match="faint_slope = 0.4 needs faint_knee_e > 0"):
        parse_scene(SCENE + "[photometry]\nfaint_slope = 0.4\n")
    with pytest.raises(ValueError, match="faint_slope = 4.0 is not allowed"):
        parse_scene(SCENE + "[photometry]\nfaint_knee_e = 10.0\nfaint_slope = 4.0\n")


def test_flux_scatter_draws_after_the_false_stars():
    text = SCENE + "[photometry]\nflux_scatter_mag = 0.3\n"
    r0, r1 = Renderer(parse_scene(SCENE)), Renderer(parse_scene(text))
    R = frame_attitude(r0.scene, 0, frame_rng(3, 0))
    _, _, s0, k0 = r0.signal_e(R, frame_rng(3, 0))
    _, _, s1, k1 = r1.signal_e(R, frame_rng(3, 0))
    assert k0 == k1  # the same false stars
    d = -2.5 * np.log10(np.array([b["flux_e"] for b in s1]) / np.array([a["flux_e"] for a in s0]))
    assert d.size >= 10
    assert abs(np.mean(d)) < 3 * 0.3 / np.sqrt(d.size)
    assert np.std(d) == pytest.approx(0.3, rel=3 / np.sqrt(2 * d.size) + 0.05)
    with pytest.raises(ValueError, match="flux_scatter_mag = -0.1 is not allowed"):
        parse_scene(SCENE + "[photometry]\nflux_scatter_mag = -0.1\n")
