"""Scene files: schema validation with clear errors, packaged scenes, nominal/actual cameras."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from startrack.scene import load_scene, packaged_scenes, parse_scene, schema_markdown

REPO = Path(__file__).resolve().parents[1]

MINIMAL = """
[camera]
width_px = 640
height_px = 480
focal_length_px = 1000.0
"""


def write(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_minimal_scene_defaults_and_cameras():
    s = parse_scene(MINIMAL)
    nom, act = s.nominal_camera(), s.actual_camera()
    assert nom.size_px == (640, 480) and nom.cx_px == 319.5 and nom.cy_px == 239.5
    np.testing.assert_allclose(act.intrinsics, nom.intrinsics)  # no perturbation: same camera
    assert s.frames.count == 10 and s.frames.seed == 0 and s.attitude.mode == "random"


@pytest.mark.parametrize("frac", [0.02, -0.02, 0.005, -0.005])
def test_focal_error_both_signs_and_offset_fractions(frac):
    s = parse_scene(
        MINIMAL
        + f"""
[perturbation]
delta_f_fraction = {frac}
delta_x_fraction = {frac}
delta_y_fraction = {-frac}
distortion = [0.01, -0.002, 0.0, 0.0]
"""
    )
    act = s.actual_camera()
    assert act.focal_length_px == pytest.approx(1000.0 * (1 + frac))
    # fractions of half the width (320 px) and half the height (240 px)
    assert act.cx_px == pytest.approx(319.5 + frac * 320) and act.cy_px == pytest.approx(239.5 - frac * 240)
    assert act.lensmodel == "LENSMODEL_OPENCV4"
    assert s.nominal_camera().is_pinhole


def test_mm_and_pitch_give_focal_px():
    s = load_scene("paper/test1")
    assert s.focal_length_px == pytest.approx(50.47 / 0.018)
    assert s.nominal_camera().fov_deg()["horizontal"] == pytest.approx(20.7, abs=0.01)


def test_paper_scenes_follow_table2_and_section3():
    expected = {
        1: (0, 0, 10),
        2: (0.005, 0, 10),
        3: (0.02, 0, 10),
        4: (0, 0.005, 10),
        5: (0, 0.02, 10),
        6: (0.005, 0.005, 10),
        7: (0.02, 0.02, 10),
        8: (0.005, 0.005, 15),
    }
    for n, (df, doa, sigma) in expected.items():
        s = load_scene(REPO / "scenes" / "paper" / f"test{n}.toml")
        nom, act = s.nominal_camera(), s.actual_camera()
        assert nom.size_px == (1024, 1024)
        assert s.delta_f_px == pytest.approx(df * nom.focal_length_px)
        d = doa * 512  # fraction of half the imager width, along +x and -y
        assert s.delta_xy_px == pytest.approx((d, -d))
        assert act.cx_px - nom.cx_px == pytest.approx(d) and act.cy_px - nom.cy_px == pytest.approx(-d)
        assert s.centroid_noise.sigma_arcsec == sigma
        assert s.epsilon_arcsec == pytest.approx(3 * sigma)
        assert s.false_stars.max_count == 5 and s.catalog.mag_limit == pytest.approx(5.10)
    assert load_scene("paper/test7").delta_xy_px == pytest.approx((10.24, -10.24))
    assert load_scene("paper/test4").delta_xy_px == pytest.approx((2.56, -2.56))


def test_paper_magnitude_limit_reproduces_the_papers_star_count():
    cat = load_scene("paper/test1").load_catalog()
    assert len(cat) == 1668  # the paper's database holds 1,673 stars (V <= 5.0 in its catalogue)


def test_packaged_scenes_load_and_round_trip_through_toml():
    names = packaged_scenes()
    assert "demo" in names and all(f"paper/test{i}" in names for i in range(1, 9))
    for name in names:
        s = load_scene(name)
        back = parse_scene(s.to_toml(), "copy")
        assert replace(back, source=s.source) == s


def test_scene_path_forms(tmp_path):
    assert load_scene("scenes/paper/test3.toml").delta_f_px > 0
    assert load_scene("demo.toml").name == "demo"
    p = write(tmp_path, MINIMAL, "mine.toml")
    assert load_scene(p).source == str(p)
    with pytest.raises(FileNotFoundError, match="nope.toml"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(FileNotFoundError, match="packaged scenes: demo"):
        load_scene("no_such_scene")


def test_with_frames_overrides_and_validates():
    s = load_scene("demo").with_frames(count=3, seed=7)
    assert (s.frames.count, s.frames.seed) == (3, 7)
    with pytest.raises(ValueError, match=r"\[frames\] count = 0"):
        s.with_frames(count=0)


@pytest.mark.parametrize(
    "extra, pieces",
    [
        ("[sensor]\nread_noise_e = -1.0\n", ["bad.toml", "[sensor] read_noise_e = -1.0", "in [0, 10000]"]),
        ("[sensor]\nread_nosie_e = 3.0\n", ["bad.toml", "unknown key 'read_nosie_e' in [sensor]", "read_noise_e"]),
        ("[sensr]\nx = 1\n", ["unknown section [sensr]", "sensor"]),
        ("[sensor]\nbit_depth = 12.5\n", ["[sensor] bit_depth = 12.5", "an integer in [8, 16]"]),
        ("[sensor]\nexposure_s = 0\n", ["[sensor] exposure_s = 0", "in (0, 3600]"]),
        ('[sensor]\nexposure_s = "fast"\n', ["exposure_s = 'fast'", "a number"]),
        ("[sensor]\nbit_depth = true\n", ["bit_depth = True", "an integer"]),
        ('[attitude]\nmode = "spin"\n', ["[attitude] mode = 'spin'", "one of 'random', 'fixed'"]),
        (
            '[attitude]\nmode = "fixed"\nra_deg = [1.0]\ndec_deg = [2.0, 3.0]\nroll_deg = [0.0]\n',
            ["[attitude]", "equal, non-zero length"],
        ),
        ("[attitude]\ndec_deg = [95.0]\n", ["[attitude] dec_deg = [95.0]", "each in [-90, 90]"]),
        ("[perturbation]\ndelta_f_px = 1.0\ndelta_f_fraction = 0.01\n", ["delta_f_px or delta_f_fraction, not both"]),
        (
            "[perturbation]\ndistortion = [0.1, 0.2, 0.3]\n",
            ["distortion = [0.1, 0.2, 0.3]", "of length 0 or 4 or 5 or 8"],
        ),
        ("[motion]\nangular_rate_deg_per_s = [0.0, 1.0]\n", ["angular_rate_deg_per_s", "of length 3"]),
        ("[background]\ngradient_fraction = [1.5, 1.5]\n", ["gradient_fraction", "|gx| + |gy| <= 2"]),
        ("[false_stars]\nmag_min = 7.0\nmag_max = 6.0\n", ["mag_min = 7.0", "fainter than mag_max = 6.0"]),
        ("[camera.extra]\n", ["unknown key 'extra' in [camera]"]),
        ("oops = 1\n", ["unknown section [oops]"]),
    ],
)
def test_bad_scene_files_fail_with_clear_messages(tmp_path, extra, pieces):
    p = write(tmp_path, MINIMAL + extra) if not extra.startswith("oops") else write(tmp_path, extra + MINIMAL)
    with pytest.raises(ValueError) as ei:
        load_scene(p)
    msg = str(ei.value)
    assert str(p) in msg
    for piece in pieces:
        assert piece in msg, (piece, msg)


def test_camera_section_errors(tmp_path):
    cases = [
        ("[camera]\nwidth_px = 640\nheight_px = 480\n", "needs focal_length_mm and pixel_pitch_mm"),
        (
            "[camera]\nwidth_px = 640\nheight_px = 480\nfocal_length_mm = 50.0\n",
            "needs focal_length_mm and pixel_pitch_mm",
        ),
        (
            "[camera]\nwidth_px = 640\nheight_px = 480\nfocal_length_px = 900.0\nfocal_length_mm = 5.0\n"
            "pixel_pitch_mm = 0.005\n",
            "not both",
        ),
        ("[camera]\nheight_px = 480\nfocal_length_px = 900.0\n", "[camera] width_px is required"),
        ("[camera]\nwidth_px = 640\nheight_px = 480\nfocal_length_px = 900.0\ncx_px = 700.0\n", "cx_px = 700.0"),
        ("[sensor]\nexposure_s = 1.0\n", "the [camera] section is required"),
        ("[camera\nwidth_px = 3\n", "not valid TOML"),
        (MINIMAL + "[perturbation]\ndelta_f_px = -1000.0\n", "actual focal length <= 0"),
    ]
    for text, piece in cases:
        p = write(tmp_path, text)
        with pytest.raises(ValueError) as ei:
            load_scene(p)
        assert piece in str(ei.value) and str(p) in str(ei.value), str(ei.value)


def test_fixed_attitudes_parse():
    s = parse_scene(
        MINIMAL + '[attitude]\nmode = "fixed"\nra_deg = [10.0, 20.0]\ndec_deg = [-5.0, 80.0]\nroll_deg = [0.0, 90.0]\n'
    )
    assert s.attitude.ra_deg == (10.0, 20.0)


def test_docs_scene_format_is_generated_from_the_schema():
    doc = (REPO / "docs" / "scene-format.md").read_text()
    assert doc.strip() == schema_markdown().strip(), "regenerate docs/scene-format.md from schema_markdown()"
    assert "`delta_f_fraction`" in doc and "`psf_sigma_px`" in doc


# ---- [observer]: stellar aberration ---------------------------------------------------------
def test_observer_section_is_optional_and_parses():
    s = parse_scene(MINIMAL)
    assert not s.has_aberration and s.observer_velocity_kms() is None and s.obstime_utc is None
    v = parse_scene(MINIMAL + "[observer]\nvelocity_kms = [7.5, 0.0, -1.0]\n")
    assert v.has_aberration and v.obstime_utc is None
    np.testing.assert_array_equal(v.observer_velocity_kms(), [7.5, 0.0, -1.0])  # alone: the whole velocity
    t = parse_scene(MINIMAL + '[observer]\nobstime_utc = "2025-03-20T13:00:00+01:00"\nvelocity_kms = [7.5, 0, 0]\n')
    assert t.obstime_utc == "2025-03-20T12:00:00"
    assert parse_scene(t.to_toml()) == t  # round trip through TOML
    pytest.importorskip("astropy")
    from startrack.aberration import observer_velocity_kms

    np.testing.assert_allclose(t.observer_velocity_kms(), observer_velocity_kms("2025-03-20T12:00:00") + [7.5, 0, 0])
    assert 25 < np.linalg.norm(t.observer_velocity_kms()) < 40


@pytest.mark.parametrize(
    "extra, pieces",
    [
        (
            '[observer]\nobstime_utc = "20 March 2025"\n',
            ["bad.toml", "[observer] obstime_utc", "20 March 2025", "ISO 8601"],
        ),
        ("[observer]\nobstime_utc = 2025\n", ["bad.toml", "[observer] obstime_utc = 2025", "a string"]),
        ("[observer]\nvelocity_kms = [1.0, 2.0]\n", ["bad.toml", "[observer] velocity_kms", "length 3"]),
        ("[observer]\nvelocity_kms = [1.0, 2.0, 3e5]\n", ["bad.toml", "velocity_kms", "[-10000, 10000]"]),
        ("[observer]\nspeed = 3.0\n", ["bad.toml", "unknown key 'speed' in [observer]", "velocity_kms"]),
    ],
)
def test_bad_observer_sections_fail_with_clear_messages(tmp_path, extra, pieces):
    with pytest.raises(ValueError) as ei:
        load_scene(write(tmp_path, MINIMAL + extra))
    for piece in pieces:
        assert piece in str(ei.value)
