"""The camera-twin terms of the renderer (issue 19): old scenes unchanged, PSF shape and variation, vignetting,
colour term, hot-pixel map, output formats, the camera model file, B−V in the catalogue, bad input."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from _helpers import first_difference

from startrack.camera import Camera
from startrack.catalog import Catalog, load_catalog, vectors_to_radec
from startrack.frames import write_frame
from startrack.imageio import load_image
from startrack.render import Renderer, frame_attitude, frame_rng
from startrack.render.optics import normalised_field_radius
from startrack.render.output import stored_levels
from startrack.render.psf import render_psf
from startrack.scene import parse_scene

# A scene of the schema before issue 19 (distortion, smear, hot pixels, spikes). The digests were taken with
# the renderer at commit bd970c6, before the twin terms existed: the same scene must give the same bytes.
OLD_SCENE = """
[camera]
width_px = 160
height_px = 120
focal_length_px = 400.0
[perturbation]
delta_f_fraction = 0.01
delta_x_px = 2.0
distortion = [0.01, 0.0, 0.0, 0.0]
[sensor]
hot_pixel_count = 5
[catalog]
mag_limit = 6.5
[false_stars]
max_count = 3
[motion]
angular_rate_deg_per_s = [0.0, 0.0, 0.5]
[frames]
seed = 7
"""
OLD_DIGESTS = {
    ("flat", 0): "8040b618ca83185434169d25f6af92576a0b09ca2843df98ddc65f0238435cbb",
    ("flat", 1): "6e13781d07ea454525705e2361729f6bacee879f55650f2d70bef089b0aa543a",
    ("gradient", 0): "58d2de2521d394d3ca8452f10781bd66d0000d4998cd1c69e4ac1e982c38f8ed",
    ("gradient", 1): "274f9c9a840ad901fa45814f7563ae61c648409d0472e2b32a08e8a2f93b8152",
}
OLD_PNG = "ef4e7c8d9f98aa26160dd3e8c0c86bd285970b3fb8e3e0aeb964fa70c88718fd"
OLD_JSON = "4816ae4eeb227bc287a559658db3e622602107f5ed41b3273b901edcfb2364e1"
GRADIENT = "[background]\ngradient_fraction = [0.3, -0.2]\n"
DEFAULTS = """
[optics]
psf_sigma_radial_fraction = 0.0
psf_ellipticity = 0.0
psf_angle_deg = 0.0
[vignetting]
radial_coeffs = [0.0, 0.0]
applies_to_background = true
[photometry]
colour_term = 0.0
[output]
file_format = "png"
jpeg_quality = 90
gamma = 1.0
rgb = false
dark_subtract_adu = 0.0
"""


def _digest(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.5, 2025.0)


def test_an_old_scene_renders_the_same_bytes(tmp_path, catalog):
    for name, extra in (("flat", ""), ("gradient", GRADIENT)):
        for text in (OLD_SCENE + extra, OLD_SCENE + extra + DEFAULTS):  # the new keys at their defaults change nothing
            r = Renderer(parse_scene(text, name), catalog)
            for i in range(2):
                assert _digest(r.render_index(i).image) == OLD_DIGESTS[(name, i)]
    sc = parse_scene(OLD_SCENE, "flat")
    fr = Renderer(sc, catalog).render_index(0)
    png, js = write_frame(tmp_path, 0, fr.image, fr.truth, output=sc.output)
    assert hashlib.sha256(png.read_bytes()).hexdigest() == OLD_PNG
    # the truth as the old code wrote it (the file whose sha256 is OLD_JSON); its floats within 1e-12
    # relative, not bit for bit: numpy's SIMD products differ in the last bit with memory alignment
    old_truth = Path(__file__).parent / "data" / "old_scene_flat_truth.json"
    assert hashlib.sha256(old_truth.read_bytes()).hexdigest() == OLD_JSON
    assert first_difference(json.loads(js.read_text()), json.loads(old_truth.read_text()), rel=1e-12) is None
    # an old scene writes the same scene copy: no new section or key appears
    assert parse_scene(OLD_SCENE + DEFAULTS, "x").to_toml() == sc.to_toml().replace("flat", "x")
    assert "[output]" not in sc.to_toml() and "cameramodel" not in sc.to_toml()


def _moments(img):
    """Centroid and covariance of an image, minus the 1/12 px² a pixel's box adds on each axis."""
    y, x = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    t = img.sum()
    mx, my = (img * x).sum() / t, (img * y).sum() / t
    cxx = (img * (x - mx) ** 2).sum() / t - 1 / 12
    cyy = (img * (y - my) ** 2).sum() / t - 1 / 12
    cxy = (img * (x - mx) * (y - my)).sum() / t
    return t, mx, my, np.array([[cxx, cxy], [cxy, cyy]])


@pytest.mark.parametrize("sigma,e,theta", [(0.8, 0.3, 30.0), (1.5, 0.6, -50.0), (1.0, 0.0, 0.0), (1.2, 0.5, 120.0)])
def test_elliptical_psf_second_moments_give_its_ellipticity_angle_and_sigma(sigma, e, theta):
    img = render_psf([30.37], [25.81], [1.0], sigma, 61, 51, ellipticity=e, angle_deg=theta)
    total, mx, my, cov = _moments(img)
    assert total == pytest.approx(1.0, abs=1e-6)
    assert (mx, my) == pytest.approx((30.37, 25.81), abs=2e-3)
    w, v = np.linalg.eigh(cov)
    s_minor, s_major = np.sqrt(w)
    assert np.sqrt(s_major * s_minor) == pytest.approx(sigma, rel=0.02)  # the fitted σ round-trips within 2 %
    assert 1 - s_minor / s_major == pytest.approx(e, abs=0.01)
    if e > 0:
        angle = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
        assert (angle - theta + 90) % 180 - 90 == pytest.approx(0.0, abs=0.5)


def _two_star_scene(extra: str):
    """A noise-free-ish scene and a catalogue of two stars: one at the imager centre, one near a corner."""
    text = f"""
[camera]
width_px = 201
height_px = 151
focal_length_px = 500.0
[sensor]
read_noise_e = 0.0
dark_current_e_per_s = 0.0
[background]
sky_e_per_s = 0.0
[optics]
psf_sigma_px = 1.2
{extra}
"""
    sc = parse_scene(text, "two")
    cam = sc.actual_camera()
    px = np.array([[100.0, 75.0], [185.0, 140.0]])
    ra, dec = vectors_to_radec(cam.unproject(px))  # R = identity: camera axes are ICRS axes
    v = np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    cat = Catalog(np.array([1, 2]), ra, dec, np.array([3.0, 3.0]), v, 2025.0, 6.0, b_v=np.array([0.0, 1.5]))
    return sc, cat, px


def _star_images(sc, cat):
    """(truth stars, dense noise-free signal) of the two-star scene at R = identity."""
    r = Renderer(sc, cat)
    idx, val, stars, _ = r.signal_e(np.eye(3), np.random.default_rng(0), n_spikes=0)
    H, W = r.shape
    img = np.zeros(H * W)
    np.add.at(img, idx, val)
    return stars, img.reshape(H, W)


def _cut(img, x, y, half=12):
    x, y = int(round(x)), int(round(y))
    return img[max(0, y - half) : y + half + 1, max(0, x - half) : x + half + 1]


def test_psf_sigma_grows_across_the_field_as_one_plus_a_rho_squared():
    a = 0.5
    sc, cat, px = _two_star_scene(f"psf_sigma_radial_fraction = {a}")
    stars, img = _star_images(sc, cat)
    rho = normalised_field_radius(px[:, 0], px[:, 1], 201, 151)
    sig = []
    for p in px:
        _, _, _, cov = _moments(_cut(img, *p, half=10))
        sig.append(np.sqrt(np.sqrt(np.linalg.det(cov))))
    assert sig[0] == pytest.approx(1.2 * (1 + a * rho[0] ** 2), rel=0.02)
    assert sig[1] == pytest.approx(1.2 * (1 + a * rho[1] ** 2), rel=0.02)
    assert rho[1] > 0.85


def test_vignetting_scales_star_flux_and_sky_at_the_corner():
    v2, v4 = -0.3, -0.1
    sc, cat, px = _two_star_scene(f"[vignetting]\nradial_coeffs = [{v2}, {v4}]")
    stars, img = _star_images(sc, cat)
    rho2 = normalised_field_radius(px[:, 0], px[:, 1], 201, 151) ** 2
    expect = (1 + v2 * rho2[1] + v4 * rho2[1] ** 2) / (1 + v2 * rho2[0] + v4 * rho2[0] ** 2)
    by_hip = {s["hip"]: s["flux_e"] for s in stars}
    assert by_hip[2] / by_hip[1] == pytest.approx(expect, rel=1e-9)
    assert _cut(img, *px[1]).sum() / _cut(img, *px[0]).sum() == pytest.approx(expect, rel=1e-3)
    # the sky: the outer corner (ρ = 1) against the centre, and not when applies_to_background is false
    from startrack.render.renderer import background_rate_e_per_s

    sky = sc.with_section("background", sky_e_per_s=10.0)
    rate = background_rate_e_per_s(sky)
    corner = 1 + v2 * normalised_field_radius(0, 0, 201, 151) ** 2 + v4 * normalised_field_radius(0, 0, 201, 151) ** 4
    assert rate[0, 0] / rate[75, 100] == pytest.approx(corner, rel=1e-9)
    flat = sky.with_section("vignetting", applies_to_background=False)
    assert background_rate_e_per_s(flat) == pytest.approx(10.0)
    # clipped at zero: a throughput that would go negative
    neg = sc.with_section("vignetting", radial_coeffs=[-3.0, 0.0])
    stars, _ = _star_images(neg, cat)
    assert {s["hip"]: s["flux_e"] for s in stars}[2] == 0.0


def test_colour_term_changes_flux_by_ten_to_the_minus_0p4_c_bv():
    c = 0.3
    base, cat, _ = _two_star_scene("")
    coloured = base.with_section("photometry", colour_term=c)
    f0 = {s["hip"]: s["flux_e"] for s in _star_images(base, cat)[0]}
    f1 = {s["hip"]: s["flux_e"] for s in _star_images(coloured, cat)[0]}
    assert f1[1] == pytest.approx(f0[1], rel=1e-12)  # B−V = 0
    assert f1[2] / f0[2] == pytest.approx(10 ** (-0.4 * c * 1.5), rel=1e-12)
    nan_cat = Catalog(cat.hip, cat.ra_rad, cat.dec_rad, cat.mag, cat.vectors_icrs, 2025.0, 6.0)  # no B−V: 0.6
    f2 = {s["hip"]: s["flux_e"] for s in _star_images(coloured, nan_cat)[0]}
    assert f2[1] / f0[1] == pytest.approx(10 ** (-0.4 * c * 0.6), rel=1e-12)


def test_hot_pixel_map_pixels_are_present_with_their_rates(tmp_path):
    csv = tmp_path / "hot.csv"
    csv.write_text("x_px,y_px,e_per_s\n5,7,4000\n150,100,2000.5\n5,7,1000\n")
    (tmp_path / "s.toml").write_text(
        "[camera]\nwidth_px = 160\nheight_px = 120\nfocal_length_px = 400.0\n"
        "[sensor]\nhot_pixel_count = 2\nhot_pixel_e_per_s = 3000.0\nhot_pixel_map = 'hot.csv'\nexposure_s = 1.0\n"
        "read_noise_e = 0.0\ndark_current_e_per_s = 0.0\ngain_e_per_adu = 1.0\nbias_adu = 0.0\nfull_well_e = 1e6\n"
        "bit_depth = 16\n[background]\nsky_e_per_s = 0.0\n[catalog]\nmag_limit = 1.0\n"
    )
    from startrack.scene import load_scene

    sc = load_scene(tmp_path / "s.toml")
    assert sc.sensor.hot_pixel_map == str(csv.resolve())  # relative to the scene file
    fr = Renderer(sc).render(np.eye(3), np.random.default_rng(1), n_spikes=0)
    hot = {(h["x"], h["y"]): h["e_per_s"] for h in fr.truth["hot_pixels"]}
    assert hot[(5, 7)] == 5000.0 and hot[(150, 100)] == 2000.5
    assert sum(1 for r in hot.values() if r == 3000.0) == 2 and len(hot) == 4
    for (x, y), rate in hot.items():
        assert abs(float(fr.image[y, x]) - rate) < 6 * np.sqrt(rate)  # Poisson around rate × 1 s, gain 1


@pytest.mark.parametrize(
    "text, message",
    [
        ("x,y,e\n1,2,3\n", "expected the header line x_px,y_px,e_per_s"),
        ("x_px,y_px,e_per_s\n1,200,3\n", "line 2"),
        ("x_px,y_px,e_per_s\n1.5,2,3\n", "integer x_px"),
        ("x_px,y_px,e_per_s\n1,2,-3\n", "e_per_s >= 0"),
    ],
)
def test_bad_hot_pixel_maps_are_refused_naming_the_line(tmp_path, text, message):
    (tmp_path / "hot.csv").write_text(text)
    scene = "[camera]\nwidth_px = 160\nheight_px = 120\nfocal_length_px = 400.0\n[sensor]\nhot_pixel_map = 'hot.csv'\n"
    (tmp_path / "s.toml").write_text(scene)
    from startrack.scene import load_scene

    with pytest.raises(ValueError, match="hot_pixel_map") as exc:
        load_scene(tmp_path / "s.toml")
    assert message in str(exc.value)


OUTPUT_CASES = [
    ("png", 12, ""),
    ("tiff", 16, "gamma = 2.2"),
    ("fits", 12, "rgb = true\ndark_subtract_adu = 90.0"),
    ("png", 8, "rgb = true\ngamma = 1.8\ndark_subtract_adu = 5.0"),
    ("jpeg", 8, "jpeg_quality = 95\nrgb = true\ndark_subtract_adu = 3.0"),
    ("jpeg", 8, "jpeg_quality = 100"),
]


@pytest.mark.parametrize("fmt, bits, keys", OUTPUT_CASES)
def test_each_output_format_round_trips_through_the_reader(tmp_path, catalog, fmt, bits, keys):
    text = OLD_SCENE + f"[output]\nfile_format = '{fmt}'\n{keys}\n"
    text = text.replace(
        "hot_pixel_count = 5", f"hot_pixel_count = 5\nbit_depth = {bits}\nzero_point_photons_per_s = 3e6"
    )
    sc = parse_scene(text, "out")
    r = Renderer(sc, catalog)
    rng = frame_rng(sc.frames.seed, 0)  # frame 0's draws, as render_index makes them, before the output stage
    idx, val, _, _ = r.signal_e(frame_attitude(sc, 0, rng), rng)
    raw = r.expose(idx, val, rng)
    fr = r.render_index(0)
    assert fr.image.dtype == (np.uint8 if bits == 8 else np.uint16)
    # the tone curve and dark subtraction, computed independently
    full = 2**bits - 1
    expect = np.clip(
        np.floor(full * (raw / full) ** (1 / sc.output.gamma) - sc.output.dark_subtract_adu + 0.5), 0, full
    )
    np.testing.assert_array_equal(stored_levels(raw, sc.output, bits), expect)
    np.testing.assert_array_equal(fr.image, expect)
    img_path, _ = write_frame(tmp_path, 0, fr.image, fr.truth, output=sc.output, fits_cards={"EXPTIME": 0.1})
    assert img_path.suffix == {"png": ".png", "tiff": ".tiff", "fits": ".fits", "jpeg": ".jpg"}[fmt]
    back = load_image(img_path)
    assert back.channels == (3 if sc.output.rgb else 1)
    assert back.full_scale_adu == (255.0 if bits == 8 else 65535.0)
    if fmt == "jpeg":
        d = back.pixels - fr.image.astype(np.float32)  # lossy: unbiased, and small against the noise
        assert abs(d.mean()) < 0.2 and np.sqrt((d**2).mean()) < (0.8 if sc.output.jpeg_quality == 100 else 2.0)
    else:
        np.testing.assert_array_equal(back.pixels, fr.image.astype(np.float32))


def test_camera_model_file_is_the_nominal_camera_and_perturbations_apply_on_top(tmp_path):
    cam = Camera.pinhole(700.0, 240, 180, 118.0, 91.5, distortion=[-0.05, 0.01, 0.0, 0.0])
    cam.write(tmp_path / "cam.cameramodel")
    (tmp_path / "s.toml").write_text(
        '[camera]\ncameramodel = "cam.cameramodel"\n[perturbation]\ndelta_f_px = 7.0\ndelta_x_px = 1.5\n'
    )
    from startrack.scene import load_scene

    sc = load_scene(tmp_path / "s.toml")
    assert (sc.camera.width_px, sc.camera.height_px) == (240, 180)
    nom, act = sc.nominal_camera(), sc.actual_camera()
    assert nom.lensmodel == "LENSMODEL_OPENCV4" and act.lensmodel == "LENSMODEL_OPENCV4"
    np.testing.assert_allclose(nom.intrinsics, cam.intrinsics)
    np.testing.assert_allclose(act.intrinsics[:4], [707.0, 707.0, 119.5, 91.5])
    np.testing.assert_allclose(act.distortion, cam.distortion)
    again = parse_scene(sc.to_toml(), "copy")  # the copy names the file by its absolute path
    np.testing.assert_allclose(again.actual_camera().intrinsics, act.intrinsics)


@pytest.mark.parametrize(
    "extra, message",
    [
        ('cameramodel = "cam.cameramodel"\nfocal_length_px = 500.0', "give cameramodel or focal_length_px, not both"),
        ('cameramodel = "missing.cameramodel"', "no such file"),
        ('cameramodel = "cam.cameramodel"\nwidth_px = 300', "does not match the cameramodel's imager 240x180"),
    ],
)
def test_bad_camera_model_keys_are_refused(tmp_path, extra, message):
    Camera.pinhole(700.0, 240, 180, distortion=[-0.05, 0.01, 0.0, 0.0]).write(tmp_path / "cam.cameramodel")
    (tmp_path / "s.toml").write_text(f"[camera]\n{extra}\n")
    from startrack.scene import load_scene

    with pytest.raises(ValueError, match="cameramodel") as exc:
        load_scene(tmp_path / "s.toml")
    assert message in str(exc.value)
    (tmp_path / "d.toml").write_text(
        '[camera]\ncameramodel = "cam.cameramodel"\n[perturbation]\ndistortion = [0.1, 0, 0, 0]\n'
    )
    with pytest.raises(ValueError, match="distortion is not allowed with a LENSMODEL_OPENCV4"):
        load_scene(tmp_path / "d.toml")


CAMERA = "[camera]\nwidth_px = 64\nheight_px = 48\nfocal_length_px = 200.0\n"


@pytest.mark.parametrize(
    "extra, message",
    [
        (
            "[optics]\npsf_ellipticity = 0.95",
            "[optics] psf_ellipticity = 0.95 is not allowed: expected a number in [0, 0.9]",
        ),
        ("[optics]\npsf_sigma_radial_fraction = -1.0", "psf_sigma_radial_fraction = -1.0"),
        ("[vignetting]\nradial_coeffs = [0.1]", "a list of numbers of length 2"),
        ("[vignetting]\napplies_to_background = 1", "expected true or false"),
        ("[photometry]\ncolour = 0.1", "unknown key 'colour' in [photometry]"),
        ("[output]\nfile_format = 'bmp'", "one of 'png', 'tiff', 'fits', 'jpeg'"),
        ("[output]\nfile_format = 'jpeg'", 'file_format = "jpeg" stores 8-bit samples: set [sensor] bit_depth = 8'),
        ("[output]\njpeg_quality = 0", "jpeg_quality = 0"),
        ("[output]\ngamma = 0.0", "gamma = 0.0"),
        ("[output]\nrgb = 'yes'", "rgb = 'yes'"),
        ("[output]\ndark_subtract_adu = -1", "dark_subtract_adu = -1"),
    ],
)
def test_bad_twin_keys_are_refused_with_clear_errors(extra, message):
    with pytest.raises(ValueError) as exc:
        parse_scene(CAMERA + extra + "\n", "bad.toml")
    assert message in str(exc.value) and "bad.toml" in str(exc.value)


def test_catalog_carries_the_hipparcos_b_v_colour(catalog):
    rows = catalog.rows_of([32349, 27989, 91262])  # Sirius, Betelgeuse, Vega
    np.testing.assert_allclose(catalog.b_v[rows], [0.009, 1.500, -0.001])
    sub = catalog.subset(rows[::-1])
    np.testing.assert_allclose(sub.b_v, [-0.001, 1.500, 0.009])
    assert catalog.b_v.shape == catalog.hip.shape and np.all(np.isfinite(catalog.b_v))
    assert np.all(
        np.isnan(Catalog(np.array([1]), np.zeros(1), np.zeros(1), np.ones(1), np.eye(3)[:1], 2000.0, 6.0).b_v)
    )
    with pytest.raises(ValueError, match="b_v must have the shape"):
        Catalog(np.array([1]), np.zeros(1), np.zeros(1), np.ones(1), np.eye(3)[:1], 2000.0, 6.0, b_v=np.zeros(2))


def test_truth_of_a_scene_without_twin_terms_has_no_new_keys(catalog):
    fr = Renderer(parse_scene(OLD_SCENE, "flat"), catalog).render_index(0)
    assert all(set(h) == {"x", "y"} for h in fr.truth["hot_pixels"])
    json.dumps(fr.truth)
