"""Star trails → body rate (startrack.app.twin.trail, startrack.app.twin.motion_fit).

Frames rendered with a known ``[motion]`` rate (startrack.render smears the stars along the path the
rate sweeps) must give that rate back within 3σ of the fit's own uncertainty (sign-free: ω and −ω
trail alike), significant; round stars must give no significant trail; too few stars, a rate marked
zero with the reason; an unknown exposure, a rate marked assumed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _helpers import trailed_scene_text

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.motion_fit import (
    _bright_stars_trailed,
    motion_terms,
    trailed_sigma_floor_px,
)
from startrack.app.twin.trail import fit_body_rate, fit_trailed, predicted_q, rate_matrix
from startrack.attitude import R_from_radec_roll
from startrack.centroid import extract_centroids
from startrack.centroid.stars import DEFAULT_PSF_SIGMA_PX
from startrack.render import Renderer
from startrack.scene import parse_scene

SCENE = trailed_scene_text("trail-truth", 3)
ATTITUDES = [(83.8, -5.4, 30.0), (200.0, 40.0, 100.0), (300.0, -30.0, 200.0)]
RATE_DEG_S = np.array([0.12, -0.08, 0.6])  # trails of ~3.4 px from x/y plus up to ~3 px of roll at the corners


class _Frame:
    """What motion_fit reads of a FrameMeasurement."""

    def __init__(self, name, trail, m, psf_sigma_centroider_px=float("nan")):
        self.name, self.trail, self.trail_rate_matrix = name, trail, m
        self.psf_sigma_centroider_px = psf_sigma_centroider_px


def _frames(rate_deg_s, seed=0, n_frames=3, ellipticity=0.0):
    sc = parse_scene(SCENE, "trail").with_section("optics", psf_ellipticity=ellipticity, psf_angle_deg=30.0)
    sc = sc.with_section("motion", angular_rate_deg_per_s=[float(v) for v in rate_deg_s])
    r = Renderer(sc)
    out = []
    for i, (ra, dec, roll) in enumerate(ATTITUDES[:n_frames]):
        img = r.render(R_from_radec_roll(ra, dec, roll), np.random.default_rng([seed, i]), n_spikes=0).image
        img = np.asarray(img, float)
        c = extract_centroids(img)
        top = np.argsort(-c.snr)[:40]
        top = top[c.snr[top] > 30]
        tf = fit_trailed(img, c.x[top], c.y[top], float(c.psf_sigma_px), 9)
        out.append(_Frame(f"f{i}", tf, rate_matrix(r.actual, tf.x_px, tf.y_px), float(c.psf_sigma_px)))
    return out


@pytest.fixture(scope="module")
def trailed():
    return _frames(RATE_DEG_S)


def test_known_rate_is_recovered_within_3_sigma(trailed):
    est, rate, rep = motion_terms(trailed, [1.0] * 3, Estimate(1.0, None, "measured", "given"))
    assert rate.significant and rep["significant"] and rate.n_stars >= 60
    got = np.degrees(rate.omega_rad_per_s)
    sd = np.degrees(rate.sigma_rad_per_s)
    sign = 1.0 if got @ RATE_DEG_S >= 0 else -1.0  # sign-free
    assert np.all(np.abs(sign * got - RATE_DEG_S) <= 3 * sd + 1e-6), (got, sd)
    assert np.all(sd < 0.2 * np.abs(RATE_DEG_S))  # and the fit is informative
    assert est["angular_rate_deg_per_s"].status == "measured"
    # the un-trailed PSF σ of the trailed fits is the rendered one
    s = np.concatenate([f.trail.sigma_px[f.trail.ok] for f in trailed])
    assert np.median(s) == pytest.approx(1.0, abs=0.1)


def test_bright_stars_narrower_than_the_trail_refuse_it(trailed):
    """Rendered trails keep their bright stars above the floor a trail of their length sets (the rate above
    was taken); the same trail fits with bright stars narrower than that floor are the stars' shape."""
    _, rate, _ = motion_terms(trailed, [1.0] * 3, Estimate(1.0, None, "measured", "given"))
    floor = trailed_sigma_floor_px(rate.median_length_px)
    assert rate.significant and all(f.psf_sigma_centroider_px >= floor for f in trailed)
    narrow = [_Frame(f.name, f.trail, f.trail_rate_matrix, 0.8 * floor) for f in trailed]
    est, rate2, rep = motion_terms(narrow, [1.0] * 3, Estimate(1.0, None, "measured", "given"))
    e = est["angular_rate_deg_per_s"]
    assert not rate2.significant and e.value == [0.0, 0.0, 0.0] and e.status == "assumed"
    assert "brightest stars" in rep["reason"] and "not motion" in e.note
    # a frame whose centroider measured no star (its default σ) says nothing, even against a long trail's floor
    long = replace(rate, median_length_px=8.0)
    assert trailed_sigma_floor_px(8.0) > DEFAULT_PSF_SIGMA_PX
    unknown = [_Frame(f.name, f.trail, f.trail_rate_matrix, DEFAULT_PSF_SIGMA_PX) for f in trailed]
    assert _bright_stars_trailed(long, unknown) is long
    assert _bright_stars_trailed(long, narrow).reason


@pytest.mark.parametrize("length_px, sigma0_px", [(2.0, 0.3), (4.0, 0.3), (4.0, 0.8), (6.4, 0.3), (6.4, 0.8)])
def test_the_centroider_measures_a_trailed_star_at_least_the_floor(length_px, sigma0_px):
    """Known geometry: stars drawn as a Gaussian swept uniformly along a segment of length L; the centroider's
    σ of the brightest is no less than √(L²/24 + 1/12) (within 3 %), and within the trailed Gaussian's
    √(σ0² + L²/24 + 1/12) by 25 %."""
    rng = np.random.default_rng(int(length_px * 10 + sigma0_px * 100))
    n = 200
    img = 100 + rng.normal(0, 2, (n, n))
    yy, xx = np.mgrid[:n, :n]
    for x0, y0 in rng.uniform(30, 170, (8, 2)):
        th = rng.uniform(0, np.pi)
        for t in np.linspace(-0.5, 0.5, 60):
            x, y = x0 + t * length_px * np.cos(th), y0 + t * length_px * np.sin(th)
            img += (
                20000 / 60 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma0_px**2)) / (2 * np.pi * sigma0_px**2)
            )
    got = float(extract_centroids(img.astype(np.float32)).psf_sigma_px)
    assert got >= 0.97 * trailed_sigma_floor_px(length_px)
    assert got == pytest.approx(np.sqrt(sigma0_px**2 + length_px**2 / 24 + 1 / 12), rel=0.25)


def test_predicted_trails_match_the_rendered_tensor(trailed):
    """Per star: the fitted q scatters about the q the true rate predicts (no bias beyond 3σ of the mean)."""
    f = trailed[0]
    ok = f.trail.ok
    pred = predicted_q(f.trail_rate_matrix[ok], np.radians(RATE_DEG_S))
    d = f.trail.q_px2[ok] - pred
    assert np.all(np.abs(d.mean(axis=0)) <= 3 * d.std(axis=0) / np.sqrt(ok.sum()) + 0.05)


def test_round_stars_give_no_significant_trail():
    frames = _frames([0.0, 0.0, 0.0], seed=1, n_frames=2)
    est, rate, rep = motion_terms(frames, [1.0] * 2, Estimate(1.0, None, "measured", "given"))
    assert not rate.significant and not rep["significant"]
    e = est["angular_rate_deg_per_s"]
    assert e.value == [0.0, 0.0, 0.0] and e.status == "assumed" and "not significant" in e.note


def test_an_elliptical_psf_is_not_taken_for_a_trail():
    """A constant elongation (the optics', the same over the field and the frames) stays the PSF's."""
    frames = _frames([0.0, 0.0, 0.0], seed=2, n_frames=2, ellipticity=0.25)
    est, rate, rep = motion_terms(frames, [1.0] * 2, Estimate(1.0, None, "measured", "given"))
    assert not rate.significant and est["angular_rate_deg_per_s"].value == [0.0, 0.0, 0.0]
    assert rep["tests"]["field_pattern_chi2"] <= 9.0


def test_unknown_exposure_marks_the_rate_assumed(trailed):
    est, rate, rep = motion_terms(trailed, [1.0] * 3, assumed(1.0, "exposure unknown"))
    e = est["angular_rate_deg_per_s"]
    assert rate.significant and e.status == "assumed" and "assumed 1 s exposure" in e.note
    assert rep["exposure_assumed"] and e.sigma is not None


def test_too_few_stars_give_zero_with_the_reason(trailed):
    f = trailed[0]
    ok = np.flatnonzero(f.trail.ok)[:3]
    r = fit_body_rate(f.trail_rate_matrix[ok], f.trail.q_px2[ok])
    assert r.reason and "need at least" in r.reason and not r.significant and not np.any(r.omega_rad_per_s)
    est, rate, _ = motion_terms([_Frame("none", None, None)], [1.0], Estimate(1.0, None, "measured", ""))
    e = est["angular_rate_deg_per_s"]
    assert e.value == [0.0, 0.0, 0.0] and e.status == "assumed" and "no trail fitted" in e.note


def test_replay_trails_the_stars_with_the_scene_rate(tmp_path):
    """``startrack simulate SCENE --attitudes-from DIR`` renders with ``[motion]``: trailed along x for a
    rate about y, round without one; the truth records the rate."""
    from startrack.app.twin.replay import ReplaySource, replay
    from startrack.imageio import read_image

    R = R_from_radec_roll(*ATTITUDES[0])
    src = [ReplaySource(image=str(tmp_path / "real" / "f0.png"), stem="f0", R_cam_icrs=R, exposure_s=0.5)]
    lengths = {}
    for name, rate in (("round", [0.0, 0.0, 0.0]), ("trailed", [0.0, 0.6, 0.0])):
        sc = parse_scene(SCENE, "trail").with_section("motion", angular_rate_deg_per_s=rate)
        res = replay(sc, src, tmp_path / name)
        assert res.frames[0].truth["angular_rate_deg_per_s"] == rate
        img = np.asarray(read_image(res.frames[0].image_path), float)
        c = extract_centroids(img)
        top = np.argsort(-c.snr)[:15]
        tf = fit_trailed(img, c.x[top], c.y[top], float(c.psf_sigma_px), 8)
        lengths[name] = (np.median(tf.length_px[tf.ok]), np.median(np.degrees(tf.angle_rad[tf.ok])))
    expected = np.radians(0.6) * 0.5 * 900.0  # px: rate × exposure × focal length, along x
    assert lengths["trailed"][0] == pytest.approx(expected, rel=0.15)
    assert min(lengths["trailed"][1], 180 - lengths["trailed"][1]) < 10  # along x
    assert lengths["round"][0] < 0.5 * expected
