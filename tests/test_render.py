"""Renderer properties against independent truth: PSF flux, positions, noise model, saturation, seeds,
motion smear, and the paper's vector-level model (Eq. 2-3)."""

import numpy as np
import pytest

from startrack.attitude import R_from_radec_roll, random_attitudes
from startrack.camera import Camera
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.render import Renderer, frame_rng
from startrack.render.psf import accumulate, psf_stamps, render_psf
from startrack.render.sensor import ConstantLevelSampler, SensorModel, adu_distribution, sample_adu, uint16_draws
from startrack.render.vectors import observe_vectors
from startrack.scene import load_scene, parse_scene

SMALL = """
[camera]
width_px = 256
height_px = 256
focal_length_px = 700.0
[optics]
psf_sigma_px = 1.2
[catalog]
mag_limit = 6.0
[sensor]
read_noise_e = 8.0
dark_current_e_per_s = 10.0
full_well_e = 20000.0
[background]
sky_e_per_s = 20.0
[frames]
count = 3
seed = 11
"""


def small_scene(extra="", **sections):
    """The small test scene, with extra TOML (new sections) and overrides of existing ones."""
    s = parse_scene(SMALL + extra, "small")
    for name, values in sections.items():
        s = s.with_section(name, **values)
    return s


BLANK = {"catalog": {"mag_limit": -2.0}}  # no star is that bright: a blank sky


# ---- PSF ----------------------------------------------------------------------
@pytest.mark.parametrize("sigma", [0.4, 1.0, 2.5])
def test_psf_conserves_flux_and_matches_brute_force_integration(sigma):
    rng = np.random.default_rng(1)
    x, y = 30 + rng.random(5), 40 + rng.random(5)
    flux = rng.uniform(100, 1e4, 5)
    img = render_psf(x, y, flux, sigma, 80, 80)
    assert img.sum() == pytest.approx(flux.sum(), rel=1e-5)
    # brute force: integrate the Gaussian over each pixel on a 40x40 sub-grid
    one = render_psf(x[:1], y[:1], [1.0], sigma, 80, 80)
    n = 40
    sub = (np.arange(n) + 0.5) / n - 0.5
    cols, rows = np.arange(24, 38), np.arange(34, 48)
    gx = (cols[:, None] + sub[None, :]).ravel()
    gy = (rows[:, None] + sub[None, :]).ravel()
    g = np.exp(-((gy[:, None] - y[0]) ** 2 + (gx[None, :] - x[0]) ** 2) / (2 * sigma**2)) / (2 * np.pi * sigma**2)
    brute = g.reshape(len(rows), n, len(cols), n).sum(axis=(1, 3)) / n**2
    np.testing.assert_allclose(one[34:48, 24:38], brute, atol=2e-3 * brute.max())


def test_psf_drops_flux_off_the_edge():
    img = render_psf([-0.5], [10.0], [1000.0], 1.0, 20, 20)
    assert img.sum() == pytest.approx(500.0, rel=1e-4)  # a source on the outer edge keeps half its flux
    flat, val = psf_stamps([100.0], [100.0], [1.0], 1.0, 20, 20)
    assert flat.size == 0


# ---- sensor model ---------------------------------------------------------------
def test_adu_distribution_matches_independent_moments():
    s = SensorModel(read_noise_e=8.0, gain_e_per_adu=2.0, bias_adu=50.0, bit_depth=12, full_well_e=1e5)
    for lam in (0.0, 3.0, 40.0, 900.0):
        adu, pmf = adu_distribution(lam, s)
        mean, var = pmf @ adu, pmf @ (adu - pmf @ adu) ** 2
        # Poisson + Gaussian read noise, then rounding to the ADU grid (Sheppard: + 1/12)
        assert mean == pytest.approx(50.0 + lam / 2.0, abs=1e-3)
        assert var == pytest.approx((lam + 64.0) / 4.0 + 1 / 12, rel=2e-3)


def test_fast_sampler_draws_the_same_distribution_as_direct_draws():
    s = SensorModel(read_noise_e=3.0, gain_e_per_adu=1.5, bias_adu=20.0)
    lam = 7.5
    rng = np.random.default_rng(5)
    fast = ConstantLevelSampler(lam, s).sample(400_000, rng).astype(int)
    slow = sample_adu(np.full(400_000, lam), s, rng).astype(int)
    adu, pmf = adu_distribution(lam, s)
    for draws in (fast, slow):
        hist = np.bincount(draws - adu[0], minlength=adu.size)[: adu.size]
        expected = pmf * draws.size
        ok = expected > 20
        chi2 = np.sum((hist[ok] - expected[ok]) ** 2 / expected[ok])
        assert chi2 < ok.sum() + 6 * np.sqrt(2 * ok.sum())  # chi-square within ~6 sigma of its mean


def test_constant_level_draws_are_the_table_look_up_of_the_same_random_stream():
    """The compiled table look-up (render.sensor_kernels) draws what np.take of the table did, bit for bit."""
    s = SensorModel(read_noise_e=3.0, gain_e_per_adu=1.5, bias_adu=20.0)
    sampler = ConstantLevelSampler(7.5, s)
    draws = sampler.sample((300, 400), np.random.default_rng(9))
    rng = np.random.default_rng(9)
    hi16 = rng.integers(0, 1 << 16, size=(300, 400), dtype=np.uint16).reshape(-1)
    ref = np.take(sampler._table, hi16)
    amb = np.flatnonzero(ref == sampler._sentinel)
    assert amb.size > 0  # some draws are settled on the low 16 bits
    u = (hi16[amb].astype(np.uint64) << np.uint64(16)) | rng.integers(0, 1 << 16, size=amb.size, dtype=np.uint64)
    ref[amb] = sampler.adu[np.searchsorted(sampler._thresholds, u, side="right")]
    assert draws.dtype == np.uint16 and draws.shape == (300, 400)
    assert np.array_equal(draws, ref.reshape(300, 400))


@pytest.mark.parametrize("before", ["none", "int", "int+float", "uint32"])
@pytest.mark.parametrize("n", [3, 8, 9, 10, 11, 1001, 4096])
def test_uint16_draws_are_the_integers_draws_and_leave_the_same_state(before, n):
    """uint16_draws reads PCG64's outputs directly: the draws of rng.integers(uint16), and the same state after
    (both halves of the generator's held 32-bit word, then the next draws of every kind)."""
    gens = [np.random.default_rng([4, n]) for _ in range(2)]
    for g in gens:  # leave a 32-bit half held (or not) as the renderer's earlier draws do
        if "int" in before:
            g.integers(0, 6)
        if "float" in before:
            g.uniform(size=3)
        if before == "uint32":
            g.integers(0, 1 << 32, size=3, dtype=np.uint32)
    head, body = uint16_draws(gens[0], n)
    ref = gens[1].integers(0, 1 << 16, size=n, dtype=np.uint16)
    assert np.array_equal(np.concatenate([head, body])[:n], ref)
    assert gens[0].bit_generator.state == gens[1].bit_generator.state
    a, b = gens
    assert np.array_equal(
        a.integers(0, 1 << 16, size=5, dtype=np.uint64), b.integers(0, 1 << 16, size=5, dtype=np.uint64)
    )
    assert np.array_equal(a.poisson(3.0, 5), b.poisson(3.0, 5)) and np.array_equal(a.random(3), b.random(3))


def test_uint16_draws_of_another_bit_generator_are_its_integers_draws():
    a, b = np.random.Generator(np.random.MT19937(3)), np.random.Generator(np.random.MT19937(3))
    head, body = uint16_draws(a, 777)
    assert head.size == 0 and np.array_equal(body, b.integers(0, 1 << 16, size=777, dtype=np.uint16))


@pytest.mark.parametrize("read_noise", [0.0, 4.0, 40.0])
def test_sample_adu_is_the_numpy_model_bit_for_bit(read_noise):
    """The compiled ADC of sample_adu (render.sensor_kernels._digitise) gives what the numpy formula of the model
    gives on the same draws: full well, read noise, gain, bias and both ADC clips reached."""
    s = SensorModel(read_noise_e=read_noise, gain_e_per_adu=2.5, bias_adu=2.0, bit_depth=10, full_well_e=2500.0)
    lam = np.random.default_rng(1).uniform(0, 4000, (60, 70))
    lam[0, :5] = 0.0
    got = sample_adu(lam, s, np.random.default_rng(2))
    rng = np.random.default_rng(2)
    charge = np.minimum(rng.poisson(lam), s.full_well_e).astype(float)
    if read_noise > 0:
        charge += read_noise * rng.standard_normal(lam.shape)
    ref = np.clip(np.floor(charge / s.gain_e_per_adu + s.bias_adu + 0.5), 0, s.max_adu).astype(np.uint16)
    assert got.dtype == np.uint16 and got.shape == lam.shape and np.array_equal(got, ref)
    if read_noise == 0:
        assert (ref == 1002).any()  # the full well's level
    if read_noise == 40:
        assert (ref == s.max_adu).any() and (ref == 0).any()  # both ADC clips
    with pytest.raises(ValueError):
        sample_adu(np.array([1.0, np.nan]), s, rng)
    with pytest.raises(ValueError):
        sample_adu(np.array([1.0, -1e-9]), s, rng)


@pytest.mark.parametrize("count", [50, 40_000])
def test_accumulate_sums_each_pixel_in_input_order(count):
    """accumulate's totals, sorted or dense, are the input-order sums of each pixel's contributions, bit for bit
    (values of very different sizes, so another order would change the last bits)."""
    rng = np.random.default_rng(5)
    flat = rng.integers(0, 5000, count)
    value = rng.random(count) * 10.0 ** rng.integers(-12, 6, count)
    idx, tot = accumulate(flat, value)
    ref_idx = np.unique(flat)
    ref = np.zeros(ref_idx.size)
    for f, v in zip(np.searchsorted(ref_idx, flat), value):
        ref[f] += v
    assert np.array_equal(idx, ref_idx) and np.array_equal(tot, ref)
    zero = accumulate(np.array([7, 7, 3]), np.zeros(3))  # pixels whose contributions sum to 0 are kept
    assert np.array_equal(zero[0], [3, 7]) and np.array_equal(zero[1], [0.0, 0.0])


def test_blank_frame_noise_mean_and_variance_match_the_model():
    sc = small_scene(**BLANK)
    r = Renderer(sc)
    assert len(r.catalog) == 0
    img = r.render(np.eye(3), np.random.default_rng(3), n_spikes=0).image.astype(float)
    s = sc.sensor
    lam = (sc.background.sky_e_per_s + s.dark_current_e_per_s) * s.exposure_s
    mean = s.bias_adu + lam / s.gain_e_per_adu
    var = (lam + s.read_noise_e**2) / s.gain_e_per_adu**2 + 1 / 12
    n = img.size
    assert img.mean() == pytest.approx(mean, abs=5 * np.sqrt(var / n))
    assert img.var() == pytest.approx(var, rel=5 * np.sqrt(2 / n) + 0.01)
    # the exact per-pixel path (a background gradient): mean level and slope as modelled
    g = sc.with_section("background", sky_e_per_s=200.0, gradient_fraction=[1.0, 0.0])
    img2 = Renderer(g).render(np.eye(3), np.random.default_rng(3), n_spikes=0).image.astype(float)
    lam2 = (200.0 + s.dark_current_e_per_s) * s.exposure_s
    var2 = (lam2 + s.read_noise_e**2) / s.gain_e_per_adu**2 + 1 / 12
    assert img2.mean() == pytest.approx(s.bias_adu + lam2 / s.gain_e_per_adu, abs=5 * np.sqrt(var2 / n))
    left, right = img2[:, :40].mean(), img2[:, -40:].mean()
    slope_adu = 200.0 * s.exposure_s * 1.0 / s.gain_e_per_adu  # across the full width
    assert right - left == pytest.approx(slope_adu * (255 - 39 - 0) / 255, rel=0.05)


def test_saturation_clips_at_full_well_and_at_the_adc():
    s = SensorModel(read_noise_e=0.0, gain_e_per_adu=4.0, bias_adu=100.0, bit_depth=12, full_well_e=10000.0)
    adu = sample_adu(np.array([1e6, 5e4, 100.0]), s, np.random.default_rng(0))
    assert adu[0] == adu[1] == 10000 / 4 + 100  # full well: 2600 ADU, below the 12-bit ADC limit
    s2 = SensorModel(read_noise_e=5.0, gain_e_per_adu=1.0, bias_adu=100.0, bit_depth=12, full_well_e=1e5)
    adu2 = sample_adu(np.full(1000, 9e4), s2, np.random.default_rng(0))
    assert np.all(adu2 == 4095)  # ADC clip
    # in a rendered frame, a very bright star's core sits at the full-well level
    sc = small_scene().with_section(
        "sensor", read_noise_e=0.0, full_well_e=5000.0, gain_e_per_adu=5.0, zero_point_photons_per_s=1e9
    )
    fr = Renderer(sc).render_index(0)
    assert fr.image.max() == 5000 / 5 + 100
    assert np.sum(fr.image == fr.image.max()) > 4


# ---- stars in the image -----------------------------------------------------------
def test_brightest_pixel_of_isolated_stars_is_within_one_pixel_of_truth():
    sc = small_scene("[false_stars]\nmax_count = 0\n")
    r = Renderer(sc)
    checked = 0
    for i in range(6):
        fr = r.render(random_attitudes(frame_rng(4, i), 1)[0], frame_rng(5, i))
        stars = fr.truth["stars"]
        xy = np.array([[s["x"], s["y"]] for s in stars]).reshape(-1, 2)
        for k, st in enumerate(stars):
            d = np.hypot(*(xy - xy[k]).T)
            isolated = np.all((d > 12) | (np.arange(len(stars)) == k))
            inside = 6 <= st["x"] <= 249 and 6 <= st["y"] <= 249
            if not (isolated and inside and st["flux_e"] > 3000):
                continue
            cx, cy = int(round(st["x"])), int(round(st["y"]))
            win = fr.image[cy - 5 : cy + 6, cx - 5 : cx + 6]
            jy, jx = np.unravel_index(np.argmax(win), win.shape)
            assert np.hypot(cx - 5 + jx - st["x"], cy - 5 + jy - st["y"]) <= 1.0
            checked += 1
    assert checked >= 5


def test_truth_lists_match_the_catalogue_and_the_actual_camera():
    sc = small_scene("[perturbation]\ndelta_f_fraction = -0.02\ndelta_x_px = 3.0\ndelta_y_px = -4.0\n")
    r = Renderer(sc)
    R = R_from_radec_roll(83.8, -5.4, 30.0)  # Orion's belt
    fr = r.render(R, np.random.default_rng(0), n_spikes=2)
    act = sc.actual_camera()
    for st in fr.truth["stars"]:
        row = r.catalog.index_of(st["hip"])
        px = act.project(R @ r.catalog.vectors_icrs[row])
        assert np.allclose(px, [st["x"], st["y"]], atol=1e-9)
        assert st["mag"] == r.catalog.mag[row]
    assert len(fr.truth["spikes"]) == 2
    assert {"R_cam_icrs", "quaternion_wxyz", "ra_deg", "dec_deg", "roll_deg"} <= fr.truth.keys()
    assert fr.truth["ra_deg"] == pytest.approx(83.8) and fr.truth["dec_deg"] == pytest.approx(-5.4)


def test_spike_counts_are_uniform_zero_to_max():
    sc = small_scene("[false_stars]\nmax_count = 3\n", **BLANK)
    r = Renderer(sc)
    counts = [len(r.render(np.eye(3), np.random.default_rng(i)).truth["spikes"]) for i in range(40)]
    assert set(counts) == {0, 1, 2, 3}


def test_hot_pixels_are_fixed_and_bright():
    sc = small_scene(sensor={"hot_pixel_count": 7, "hot_pixel_e_per_s": 50000.0}, **BLANK)
    a = Renderer(sc).render(np.eye(3), np.random.default_rng(1), n_spikes=0)
    b = Renderer(sc.with_frames(seed=99)).render(np.eye(3), np.random.default_rng(2), n_spikes=0)
    assert a.truth["hot_pixels"] == b.truth["hot_pixels"] and len(a.truth["hot_pixels"]) == 7
    for h in a.truth["hot_pixels"]:
        assert a.image[h["y"], h["x"]] > 1000  # 5000 e / 5 e/ADU over a bias of 100


def test_same_seed_gives_identical_bytes_and_another_seed_differs():
    sc = small_scene("[false_stars]\nmax_count = 2\n[motion]\nangular_rate_deg_per_s = [0.0, 0.5, 1.0]\n")
    a = Renderer(sc).render_index(1)
    b = Renderer(sc).render_index(1)
    c = Renderer(sc.with_frames(seed=12)).render_index(1)
    assert a.image.tobytes() == b.image.tobytes() and a.truth == b.truth
    assert a.image.tobytes() != c.image.tobytes()


def test_motion_smear_spreads_light_along_the_path_and_keeps_the_centroid():
    rate = 4.0  # deg/s about camera +y: stars move along image x
    base = small_scene(
        sensor={"exposure_s": 0.05, "read_noise_e": 0.0, "dark_current_e_per_s": 0.0}, background={"sky_e_per_s": 0.0}
    )
    moving = base.with_section("motion", angular_rate_deg_per_s=[0.0, rate, 0.0])
    R = R_from_radec_roll(83.8, -5.4, 30.0)
    full = Renderer(base)
    v = full.catalog.vectors_icrs @ R.T
    one = full.catalog.subset([int(np.argmax(v[:, 2]))])  # a single star, the one nearest the boresight
    r0, r1 = Renderer(base, one), Renderer(moving, one)
    idx0, val0, stars, _ = r0.signal_e(R, np.random.default_rng(0), n_spikes=0)
    idx1, val1, _, _ = r1.signal_e(R, np.random.default_rng(0), n_spikes=0)
    st = stars[0]
    W = 256
    length_px = np.radians(rate) * 0.05 * 700.0  # path length near the boresight, px

    def moments(idx, val):
        x, y = idx % W, idx // W
        near = (np.abs(x - st["x"]) < 15) & (np.abs(y - st["y"]) < 15)
        w = val[near]
        mx, my = (w @ x[near]) / w.sum(), (w @ y[near]) / w.sum()
        return mx, my, (w @ (x[near] - mx) ** 2) / w.sum(), (w @ (y[near] - my) ** 2) / w.sum()

    mx0, my0, vx0, vy0 = moments(idx0, val0)
    mx1, my1, vx1, vy1 = moments(idx1, val1)
    assert np.hypot(mx1 - mx0, my1 - my0) < 0.05  # mid-exposure attitude: centroid unchanged
    assert vx1 - vx0 == pytest.approx(length_px**2 / 12, rel=0.1)  # uniform motion adds L^2/12
    assert vy1 == pytest.approx(vy0, abs=0.02)
    assert val1.sum() == pytest.approx(val0.sum(), rel=1e-3)


# ---- the paper's vector-level model (Eq. 2-3) ----------------------------------------
def _scene_cams(df=0.0, dx=0.0, dy=0.0):
    nominal = Camera.pinhole(2803.9, 1024, 1024)
    actual = Camera.pinhole(2803.9 + df, 1024, 1024, nominal.cx_px + dx, nominal.cy_px + dy)
    return nominal, actual


def test_vector_model_without_perturbation_or_noise_returns_true_vectors():
    cat = load_scene("paper/test1").load_catalog()
    nominal, actual = _scene_cams()
    for R in random_attitudes(np.random.default_rng(2), 5):
        obs = observe_vectors(cat, R, nominal, actual, 0.0, np.random.default_rng(0))
        true = cat.vectors_icrs[obs.catalog_rows] @ R.T
        np.testing.assert_allclose(obs.vectors_cam, true, atol=1e-12)


@pytest.mark.parametrize("frac", [0.02, -0.02, 0.005])
def test_vector_model_focal_error_scales_off_axis_angles(frac):
    cat = load_scene("paper/test1").load_catalog()
    f = 2803.9
    nominal, actual = _scene_cams(df=frac * f)
    R = R_from_radec_roll(100.0, -30.0, 10.0)
    obs = observe_vectors(cat, R, nominal, actual, 0.0, np.random.default_rng(0))
    true = cat.vectors_icrs[obs.catalog_rows] @ R.T
    theta_true = np.arctan2(np.hypot(true[:, 0], true[:, 1]), true[:, 2])
    theta_obs = np.arctan2(np.hypot(obs.vectors_cam[:, 0], obs.vectors_cam[:, 1]), obs.vectors_cam[:, 2])
    assert len(obs) > 5
    np.testing.assert_allclose(np.tan(theta_obs), (1 + frac) * np.tan(theta_true), rtol=1e-9)
    # azimuths about the boresight do not change
    np.testing.assert_allclose(
        np.arctan2(obs.vectors_cam[:, 1], obs.vectors_cam[:, 0]), np.arctan2(true[:, 1], true[:, 0]), atol=1e-9
    )


def test_vector_model_noise_has_the_requested_sigma():
    cat = load_scene("paper/test1").load_catalog()
    nominal, actual = _scene_cams()
    errs = []
    for i, R in enumerate(random_attitudes(np.random.default_rng(3), 20)):
        obs = observe_vectors(cat, R, nominal, actual, 10.0, np.random.default_rng(i))
        true = cat.vectors_icrs[obs.catalog_rows] @ R.T
        errs.append(angle_between_rad(obs.vectors_cam, true) * ARCSEC_PER_RAD)
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(e**2)) == pytest.approx(10.0, rel=0.1)  # |θ| with θ ~ N(0, σ²)


def test_scene_vector_runs_follow_the_scene():
    from startrack.render.vectors import observe_scene_vectors

    sc = load_scene("paper/test7")
    cat = sc.load_catalog()
    counts = []
    for i, R in enumerate(random_attitudes(np.random.default_rng(8), 30)):
        obs = observe_scene_vectors(sc, R, np.random.default_rng(i), catalog=cat)
        counts.append(int(np.sum(obs.hip < 0)))
        real = obs.hip >= 0
        # the observed pixels are those of the actual camera; the vectors are read through the nominal one
        np.testing.assert_allclose(obs.vectors_cam[real], sc.nominal_camera().unproject(obs.px[real]), atol=1e-12)
    assert set(counts) <= set(range(6)) and len(set(counts)) >= 4


def test_sixteen_bit_sensor_near_the_adc_limit_samples_exactly():
    s = SensorModel(read_noise_e=2.0, gain_e_per_adu=1.0, bias_adu=65530.0, bit_depth=16, full_well_e=1e6)
    fast = ConstantLevelSampler(3.0, s).sample(200_000, np.random.default_rng(0)).astype(int)
    adu, pmf = adu_distribution(3.0, s)
    assert adu[-1] == 65535 and fast.max() == 65535
    hist = np.array([(fast == a).mean() for a in adu])
    np.testing.assert_allclose(hist, pmf, atol=5 * np.sqrt(pmf.max() / fast.size))


def test_distorted_actual_camera_renders_stars_where_mrcal_projects_them():
    sc = small_scene(perturbation={"distortion": [-0.2, 0.05, 0.001, -0.001]})
    r = Renderer(sc)
    assert r.actual.lensmodel == "LENSMODEL_OPENCV4"
    R = R_from_radec_roll(83.8, -5.4, 30.0)
    fr = r.render(R, np.random.default_rng(0), n_spikes=0)
    for st in fr.truth["stars"]:
        v = R @ r.catalog.vectors_icrs[r.catalog.index_of(st["hip"])]
        assert np.allclose(r.actual.project(v), [st["x"], st["y"]], atol=1e-9)
    pinhole = Renderer(small_scene()).render(R, np.random.default_rng(0), n_spikes=0)
    assert {s["hip"] for s in fr.truth["stars"]} != set() and fr.truth["stars"] != pinhole.truth["stars"]


def test_psf_centroid_is_the_source_position_in_the_pixel_centre_convention():
    rng = np.random.default_rng(9)
    x, y = 20 + rng.random(20) * 3, 22 + rng.random(20) * 3
    for xi, yi in zip(x, y):
        img = render_psf([xi], [yi], [1.0], 1.0, 48, 48)
        rows, cols = np.mgrid[0:48, 0:48]
        assert (img * cols).sum() == pytest.approx(xi, abs=1e-4)  # pixel (0, 0) is centred at (0, 0)
        assert (img * rows).sum() == pytest.approx(yi, abs=1e-4)


def test_rendered_bright_stars_centroid_on_their_truth_positions():
    sc = small_scene("[false_stars]\nmax_count = 0\n")
    r = Renderer(sc)
    bias = (
        sc.sensor.bias_adu
        + (sc.background.sky_e_per_s + sc.sensor.dark_current_e_per_s) * sc.sensor.exposure_s / sc.sensor.gain_e_per_adu
    )
    errs = []
    for i in range(8):
        fr = r.render(random_attitudes(frame_rng(21, i), 1)[0], frame_rng(22, i))
        xy = np.array([[s["x"], s["y"]] for s in fr.truth["stars"]]).reshape(-1, 2)
        for st in fr.truth["stars"]:
            if st["flux_e"] < 2e4 or not (8 <= st["x"] <= 247 and 8 <= st["y"] <= 247):
                continue
            if np.sum(np.hypot(*(xy - [st["x"], st["y"]]).T) < 12) > 1:  # a neighbour in the window
                continue
            cx, cy = int(round(st["x"])), int(round(st["y"]))
            win = fr.image[cy - 6 : cy + 7, cx - 6 : cx + 7].astype(float) - bias
            if win.max() >= sc.sensor.full_well_e / sc.sensor.gain_e_per_adu:
                continue
            rows, cols = np.mgrid[-6:7, -6:7]
            errs.append([(win * cols).sum() / win.sum() + cx - st["x"], (win * rows).sum() / win.sum() + cy - st["y"]])
    errs = np.array(errs)
    assert len(errs) >= 5
    assert np.all(np.abs(errs) < 0.1) and np.all(np.abs(errs.mean(axis=0)) < 0.03)


# ---- real sky: the renderer's geometry against real frames ---------------------------------------
# cedar-solve's solutions of three ESA tetra3 test frames (../shared/real/README.md): RA, Dec, roll, FOV
_TETRA3_REFS = {
    "Alt40_Azi-135": (230.668, 11.036, 332.28, 11.422),
    "Alt40_Azi45": (355.206, 58.152, 53.30, 11.425),
    "Alt60_Azi135": (286.436, 28.944, 28.63, 11.421),
}


@pytest.mark.parametrize("key", sorted(_TETRA3_REFS))
def test_rendered_stars_fall_on_real_stars_of_a_solved_real_frame(key):
    import os
    from pathlib import Path

    import cv2
    from scipy import ndimage

    root = os.environ.get("STARTRACK_REAL_DATA")
    if not root:
        pytest.skip("STARTRACK_REAL_DATA is not set (the folder of real frames, e.g. ../shared/real)")
    folder = Path(root) / "esa_tetra3"
    files = sorted(folder.glob(f"*_{key}_*.tiff"))
    if not files:
        pytest.skip(f"no {key} frame in {folder}")
    img = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED).astype(float)
    dog = ndimage.gaussian_filter(img, 1.5) - ndimage.gaussian_filter(img, 10.0)
    noise = 1.4826 * np.median(np.abs(dog - np.median(dog)))
    peaks = (dog == ndimage.maximum_filter(dog, 9)) & (dog > 15 * noise)
    py, px = np.nonzero(peaks)
    ra, dec, roll, fov = _TETRA3_REFS[key]
    h, w = img.shape
    f_px = (w / 2) / np.tan(np.radians(fov / 2))
    sc = parse_scene(
        f"[camera]\nwidth_px = {w}\nheight_px = {h}\nfocal_length_px = {f_px}\n[catalog]\nmag_limit = 6.5\n",
        "tetra3 camera",
    )
    fr = Renderer(sc).render(R_from_radec_roll(ra, dec, roll), np.random.default_rng(0), n_spikes=0)
    brightest = fr.truth["stars"][:8]
    assert len(brightest) >= 5
    d = np.array([np.min(np.hypot(px - s["x"], py - s["y"])) for s in brightest])
    # a wrong roll sign, a mirrored axis or a half-pixel shift would put these tens of px (or 0.5 px) off
    assert np.mean(d < 1.5) >= 0.8 and np.median(d) < 1.0, d


# ---- stellar aberration ([observer]) --------------------------------------------------------
OBSERVER = '[observer]\nobstime_utc = "2025-03-20T12:00:00"\nvelocity_kms = [3.0, -6.0, 2.5]\n'


def _truth_directions_icrs(truth, camera):
    """Apparent ICRS directions of a truth frame's stars: unproject their pixels, rotate camera -> ICRS."""
    xy = np.array([[s["x"], s["y"]] for s in truth["stars"]])
    return camera.unproject(xy) @ np.asarray(truth["R_cam_icrs"])


def test_aberrated_frame_round_trips_to_the_catalogue():
    pytest.importorskip("astropy")
    from startrack.aberration import unaberrate

    sc = small_scene(OBSERVER + "[perturbation]\ndelta_f_fraction = 0.01\ndistortion = [0.01, 0.0, 0.0, 0.0]\n")
    r = Renderer(sc)
    fr = r.render(R_from_radec_roll(83.8, -5.4, 30.0), np.random.default_rng(0), n_spikes=0)
    t = fr.truth
    assert t["obstime_utc"] == "2025-03-20T12:00:00"
    v = np.array(t["observer_velocity_kms"])
    assert 25 < np.linalg.norm(v) < 40  # Earth's ~30 km/s plus the spacecraft's
    cat = r.catalog.vectors_icrs[r.catalog.rows_of([s["hip"] for s in t["stars"]])]
    apparent = _truth_directions_icrs(t, sc.actual_camera())
    assert len(cat) >= 10
    shift = angle_between_rad(apparent, cat) * ARCSEC_PER_RAD
    assert shift.min() > 3 and np.median(shift) > 8  # the frame shows aberration (Orion is ~30 deg from the antapex)
    back = unaberrate(apparent, v)
    assert (angle_between_rad(back, cat) * ARCSEC_PER_RAD).max() < 0.05


def test_frames_without_an_observer_record_no_aberration():
    t = Renderer(small_scene()).render(R_from_radec_roll(83.8, -5.4, 30.0), np.random.default_rng(0)).truth
    assert t["obstime_utc"] is None and t["observer_velocity_kms"] is None


@pytest.mark.parametrize("towards, sign", [("apex", -1.0), ("antapex", 1.0)])
def test_aberration_changes_the_apparent_scale_by_beta_cos_theta(towards, sign):
    """Pairwise angles across a 20 deg field shrink by ~|β| = 1e-4 looking at the apex, grow at the antapex."""
    pytest.importorskip("astropy")
    from startrack.aberration import SPEED_OF_LIGHT_KMS
    from startrack.geometry import vectors_to_radec

    sc = small_scene('[observer]\nobstime_utc = "2025-03-20T12:00:00"\n', catalog={"mag_limit": 7.5})
    r = Renderer(sc)
    v = r.velocity_kms
    ra, dec = vectors_to_radec(sign * -v)  # apex: along v
    t = r.render(R_from_radec_roll(np.degrees(ra), np.degrees(dec), 0.0), np.random.default_rng(0), n_spikes=0).truth
    apparent = _truth_directions_icrs(t, sc.actual_camera())
    cat = r.catalog.vectors_icrs[r.catalog.rows_of([s["hip"] for s in t["stars"]])]
    i, j = np.triu_indices(len(cat), 1)
    far = angle_between_rad(cat[i], cat[j]) > np.radians(5)  # long baselines: the scale, not rounding
    assert far.sum() > 100
    ratio = angle_between_rad(apparent[i], apparent[j])[far] / angle_between_rad(cat[i], cat[j])[far] - 1
    beta = np.linalg.norm(v) / SPEED_OF_LIGHT_KMS
    assert beta == pytest.approx(1e-4, rel=0.02)
    # first order: a pair's scale changes by -β·(mean direction of the pair), cos θ within ~[0.97, 1] here
    expect = -(((cat[i] + cat[j]) / 2) @ (v / SPEED_OF_LIGHT_KMS))[far]
    np.testing.assert_allclose(ratio, expect, atol=2e-6)
    assert np.median(ratio) == pytest.approx(sign * beta, rel=0.04)


def test_vector_model_places_stars_at_their_aberrated_directions():
    from startrack.aberration import aberrate
    from startrack.render.vectors import observe_scene_vectors

    cat = load_scene("paper/test1").load_catalog()
    nominal, actual = _scene_cams()
    v = np.array([-0.6, -27.4, -11.9])
    R = R_from_radec_roll(100.0, -30.0, 10.0)
    obs = observe_vectors(cat, R, nominal, actual, 0.0, np.random.default_rng(0), velocity_kms=v)
    assert len(obs) > 5
    np.testing.assert_allclose(obs.vectors_cam, aberrate(cat.vectors_icrs[obs.catalog_rows], v) @ R.T, atol=1e-12)
    plain = observe_vectors(cat, R, nominal, actual, 0.0, np.random.default_rng(0))
    same = np.intersect1d(obs.hip, plain.hip)
    assert (
        angle_between_rad(obs.vectors_cam[np.isin(obs.hip, same)], plain.vectors_cam[np.isin(plain.hip, same)]).min()
        * ARCSEC_PER_RAD
        > 5
    )
    # the scene's [observer] reaches the Monte-Carlo runs
    sc = load_scene("paper/test1").with_section("observer", velocity_kms=list(v))
    run = observe_scene_vectors(sc, R, np.random.default_rng(0), catalog=cat)
    real = run.hip >= 0
    np.testing.assert_allclose(
        run.vectors_cam[real] @ R, aberrate(cat.vectors_icrs[run.catalog_rows[real]], v), atol=2e-4
    )  # centroid noise of the scene: 10"
