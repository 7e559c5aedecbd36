"""Trailed real frames in the camera twin (issue 19): each frame's own trail, the detection's signal, false stars.

- ``frame_trail_rates``: frames rendered with different body rates give each its own rate back (from the
  stars' mean trail; sign-free), and the replay renders a frame with the rate its source carries;
- ``box_and_aperture`` / ``star_concentration`` / ``box_magnitude``: on an analytic pixel-integrated
  Gaussian they are its 3×3 and aperture sums (brute force with erf); ``truth_matched`` takes
  catalogue stars, not false ones;
- ``match_box_magnitude``: a scene started at the wrong PSF σ and zero point is moved back to the σ and
  zero point that rendered the "real" frames, by the box and window magnitudes alone (a round trip);
- ``false_magnitude_range``: the uniform range has the detections' median and interquartile range.
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from _helpers import trailed_scene_text
from scipy.special import erf

from startrack.app.twin.concentration import box_and_aperture, box_magnitude, star_concentration, truth_matched
from startrack.app.twin.estimate import Estimate
from startrack.app.twin.motion_fit import frame_trail_rates
from startrack.app.twin.terms import false_magnitude_range
from startrack.app.twin.trail import fit_trailed, rate_matrix
from startrack.attitude import R_from_radec_roll
from startrack.centroid import extract_centroids
from startrack.render import Renderer
from startrack.scene import parse_scene

SCENE = trailed_scene_text("trailed-twin", 2)
ATTITUDES = [(83.8, -5.4, 30.0), (200.0, 40.0, 100.0)]
RATES_DEG_S = [np.array([0.5, 0.0, 0.0]), np.array([0.3, -0.4, 0.0])]  # 7.9 px along y; 7.9 px at -53°


class _Frame:
    """What motion_fit reads of a FrameMeasurement."""

    def __init__(self, trail, m):
        self.trail, self.trail_rate_matrix = trail, m


def _trailed_frame(rate_deg_s, attitude, seed):
    sc = parse_scene(SCENE, "t").with_section("motion", angular_rate_deg_per_s=[float(v) for v in rate_deg_s])
    r = Renderer(sc)
    img = np.asarray(r.render(R_from_radec_roll(*attitude), np.random.default_rng(seed), n_spikes=0).image, float)
    c = extract_centroids(img)
    top = np.argsort(-c.snr)[:15]
    top = top[c.snr[top] > 30]
    tf = fit_trailed(img, c.x[top], c.y[top], float(c.psf_sigma_px), 10)
    return _Frame(tf, rate_matrix(r.actual, tf.x_px, tf.y_px))


def test_each_frame_gets_its_own_trail_back():
    frames = [_trailed_frame(w, a, k) for k, (w, a) in enumerate(zip(RATES_DEG_S, ATTITUDES))]
    got = frame_trail_rates(frames, [1.0, 1.0], "per-frame median")
    for w, g in zip(RATES_DEG_S, got):
        g = np.degrees(g)
        assert g[2] == 0.0  # no roll: a constant elongation does not determine it
        sign = 1.0 if g @ w >= 0 else -1.0  # sign-free
        assert np.linalg.norm(sign * g - w) <= 0.1 * np.linalg.norm(w), (g, w)
    assert frame_trail_rates(frames, [1.0, 1.0], "global") == [None, None]  # one rate for all: the scene's


def test_replay_renders_a_frame_with_its_own_rate(tmp_path):
    from startrack.app.twin.replay import ReplaySource, replay

    sc = parse_scene(SCENE, "t")  # [motion] zero: only the source's own rate trails the stars
    R = R_from_radec_roll(*ATTITUDES[0])
    src = [
        ReplaySource(image=str(tmp_path / "f0.png"), stem="f0", R_cam_icrs=R),
        ReplaySource(image=str(tmp_path / "f1.png"), stem="f1", R_cam_icrs=R, angular_rate_deg_per_s=(0.0, 0.6, 0.0)),
    ]
    res = replay(sc, src, tmp_path / "out")
    t0, t1 = (f.truth for f in res.frames)
    assert t0["angular_rate_deg_per_s"] == [0.0, 0.0, 0.0] and "trail_px" not in t0["stars"][0]
    assert t1["angular_rate_deg_per_s"] == [0.0, 0.6, 0.0]
    (x0, y0), (x1, y1) = t1["stars"][0]["trail_px"]
    assert np.hypot(x1 - x0, y1 - y0) == pytest.approx(np.radians(0.6) * 900.0, rel=0.05)
    assert abs(y1 - y0) < 0.1 * abs(x1 - x0)  # a rate about y trails along x


def _gaussian_image(x0, y0, sigma, flux, shape=(80, 80), level=10.0):
    """A pixel-integrated round Gaussian (exact, erf) on a flat level."""
    h, w = shape

    def f1(c, n):
        e = np.arange(n + 1) - 0.5 - c
        return np.diff(0.5 * (1 + erf(e / (np.sqrt(2) * sigma))))

    return level + flux * np.outer(f1(y0, h), f1(x0, w)), f1


def test_box_and_aperture_of_a_pixel_integrated_gaussian():
    sigma, flux = 1.3, 5000.0
    img, f1 = _gaussian_image(40.0, 41.0, sigma, flux)  # centred on a pixel
    box, ap = box_and_aperture(img, [40.0], [41.0], 8)
    fx = f1(40.0, 80)
    assert box[0] == pytest.approx(flux * fx[39:42].sum() ** 2, rel=1e-6)  # the annulus mean is the level
    assert ap[0] == pytest.approx(flux, rel=2e-3)  # r ≤ 8 px holds all but ~e^-19 of it
    c = star_concentration(img, [40.0], [41.0], 8)
    assert c[0] == pytest.approx(fx[39:42].sum() ** 2, rel=3e-3)
    assert box_magnitude(img, [40.0], [41.0], 8, [6.0])[0] == pytest.approx(-2.5 * np.log10(box[0]) - 6.0)
    assert np.isnan(box_and_aperture(img, [3.0], [3.0], 8)[0][0])  # the annulus leaves the image


def test_truth_matched_takes_catalogue_stars_not_false_ones():
    sc = parse_scene(SCENE, "t").with_section("false_stars", max_count=20, mag_min=4.0, mag_max=5.0)
    fr = Renderer(sc).render(R_from_radec_roll(*ATTITUDES[0]), np.random.default_rng(3), n_spikes=20)
    c = extract_centroids(np.asarray(fr.image, float))
    ok, mag = truth_matched(c, fr.truth)
    sx = np.array([s["x"] for s in fr.truth["spikes"]])
    sy = np.array([s["y"] for s in fr.truth["spikes"]])
    on_spike = np.hypot(c.x[:, None] - sx, c.y[:, None] - sy).min(axis=1) < 1.0
    assert on_spike.sum() >= 10
    stars = fr.truth["stars"]
    far_from_stars = np.hypot(
        c.x[:, None] - np.array([s["x"] for s in stars]), c.y[:, None] - np.array([s["y"] for s in stars])
    ).min(axis=1)
    assert not np.any(ok & (far_from_stars > 2.0)) and np.all(ok[on_spike & (far_from_stars > 3.0)] == 0)
    assert ok.sum() >= 10 and np.all(np.isfinite(mag[ok])) and np.all(np.isnan(mag[~ok]))


class _Measured:
    """What match_box_magnitude reads of a FrameMeasurement (no solver result: no zero point in the note)."""

    def __init__(self, stars: dict, radius):
        hips = sorted(k for k in stars if not isinstance(k, str))  # HIP keys; "zero_point_mag", "psf_sigma_px"
        self.box_hip = np.array(hips, np.int64)
        self.box_mag, self.window_mag, self.concentration = (np.array([stars[h][k] for h in hips]) for k in range(3))
        self.concentration_radius_px, self.identified_hp, self.result = radius, np.zeros(0), None


def test_match_box_magnitude_recovers_the_rendering_sigma_and_zero_point(tmp_path):
    """ "Real" frames rendered at σ 2.0 px with a trail: the twin started at σ 1.2 px and 0.5 mag too faint is
    moved back to them by the same stars' box and window magnitudes."""
    from startrack.app.twin.matching import match_box_magnitude, twin_box_stars
    from startrack.app.twin.scene_writer import write_scene
    from startrack.attitude import radec_roll_from_R

    text = SCENE.replace("psf_sigma_px = 1.0", "psf_sigma_px = 2.0").replace("mag_limit = 7.0", "mag_limit = 7.5")
    sections = tomllib.loads(text.replace("render_mag_limit = 7.5", "render_mag_limit = 8.0"))
    att = [radec_roll_from_R(R_from_radec_roll(*a)) for a in ATTITUDES]
    sections["attitude"] = {
        "mode": "fixed",
        **{k: [a[i] for a in att] for i, k in enumerate(("ra_deg", "dec_deg", "roll_deg"))},
    }
    sections["motion"] = {"angular_rate_deg_per_s": [0.3, 0.0, 0.0]}
    true_path = tmp_path / "true.toml"
    write_scene(true_path, sections)
    radius = 8
    (stars,) = twin_box_stars(true_path, [0], [radius], [1.0])
    real = [_Measured(stars, radius)]  # frame 0, measured as the fit measures a real frame: the same stars
    assert real[0].box_hip.size >= 10
    zp_true = float(sections["sensor"]["zero_point_photons_per_s"])
    sections["optics"]["psf_sigma_px"] = Estimate(1.2, 0.1, "measured", "start")
    sections["sensor"]["zero_point_photons_per_s"] = Estimate(zp_true * 10**-0.2, None, "measured", "start")
    path = tmp_path / "twin.toml"
    write_scene(path, sections)
    match_box_magnitude(path, sections, "", real, [1.0], n_frames=1)
    got_sigma = float(sections["optics"]["psf_sigma_px"].value)
    got_zp = float(sections["sensor"]["zero_point_photons_per_s"].value)
    assert got_sigma == pytest.approx(2.0, rel=0.1)
    assert abs(2.5 * np.log10(got_zp / zp_true)) < 0.1
    assert "moved from 1.2" in sections["optics"]["psf_sigma_px"].note


def test_false_magnitude_range_has_the_median_and_iqr():
    rng = np.random.default_rng(0)
    u = rng.uniform(6.0, 9.0, 4000)
    lo, hi, note = false_magnitude_range(u)
    assert lo == pytest.approx(6.0, abs=0.1) and hi == pytest.approx(9.0, abs=0.1)  # a uniform is kept
    skew = 9.0 - rng.exponential(0.6, 4000)  # crowded at the faint end, as noise peaks are
    lo, hi, note = false_magnitude_range(skew)
    q25, q50, q75 = np.percentile(skew, [25, 50, 75])
    assert 0.5 * (lo + hi) == pytest.approx(q50, abs=0.01)
    assert 0.5 * (hi - lo) == pytest.approx(q75 - q25, abs=0.01)
    assert "median" in note


def test_plane_solution_finds_where_both_misses_vanish():
    """Misses linear in ln σ and ln zp (with noise): the planes' common zero, against the truth (σ 2.3, zp 2e5),
    closer than the least-missing render; too few renders or renders along one line give None."""
    from startrack.app.twin.matching import _plane_solution

    rng = np.random.default_rng(4)
    s0, z0 = 2.3, 2.0e5
    tried = []
    for s, z in [(1.9, 3.5e5), (2.2, 2.5e5), (2.25, 2.1e5), (2.2, 1.9e5), (2.3, 2.6e5), (2.5, 1.7e5)]:
        box = 1.5 * np.log(s / s0) - 1.086 * np.log(z / z0) + rng.normal(0, 0.05)
        win = 0.3 * np.log(s / s0) - 1.086 * np.log(z / z0) + rng.normal(0, 0.05)
        tried.append((max(abs(box), abs(win)), s, z, box, win, 30, 0.2, 0.0))
    s, z = _plane_solution(tried, (1.0, 4.0), (1e5, 4e5))
    assert s == pytest.approx(s0, rel=0.08) and z == pytest.approx(z0, rel=0.08)
    assert _plane_solution(tried[:3], (1.0, 4.0), (1e5, 4e5)) is None
    line = [(0.1, 2.0 + 0.1 * k, 2e5 * (1.0 + 0.05 * k), 0.1, 0.1, 30, 0.2, 0.0) for k in range(5)]
    assert _plane_solution(line, (1.0, 4.0), (1e5, 4e5)) is None  # σ and zp moved together: no point fixed
    s, z = _plane_solution(tried, (1.0, 2.1), (1e5, 1.5e5))
    assert s == 2.1 and z == 1.5e5  # held within the bounds
