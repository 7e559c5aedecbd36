"""Stellar aberration (startrack.aberration) against astropy/ERFA, round trips and first-order theory;
observation times read from image files (startrack.imageio.read_image_time)."""

from datetime import UTC, datetime

import numpy as np
import pytest

from startrack.aberration import (
    SPEED_OF_LIGHT_KMS,
    aberrate,
    format_obstime,
    observer_velocity_kms,
    parse_obstime,
    unaberrate,
)
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad, radec_to_vectors
from startrack.imageio import read_image_time

OBSTIME = "2025-03-20T12:00:00"


def random_directions(n, seed=1):
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


# ---- time -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, expected",
    [
        ("2025-03-20T12:00:00", datetime(2025, 3, 20, 12, tzinfo=UTC)),
        ("2025-03-20 12:00:00.25", datetime(2025, 3, 20, 12, 0, 0, 250000, tzinfo=UTC)),
        ("2025-03-20T12:00:00Z", datetime(2025, 3, 20, 12, tzinfo=UTC)),
        ("2025-03-20T14:30:00+02:30", datetime(2025, 3, 20, 12, tzinfo=UTC)),
    ],
)
def test_parse_obstime_gives_utc(text, expected):
    assert parse_obstime(text) == expected
    assert parse_obstime(text).tzinfo is UTC


@pytest.mark.parametrize("bad", ["yesterday", "2025-13-01T00:00:00", "2025-03-20T25:00:00", "", 2025.2, None])
def test_parse_obstime_refuses_non_iso_text(bad):
    with pytest.raises(ValueError, match="observation time"):
        parse_obstime(bad)


def test_format_obstime_is_utc_iso_without_suffix():
    assert format_obstime("2025-03-20T13:00:00+01:00") == OBSTIME
    assert format_obstime("2025-03-20T12:00:00.5Z") == "2025-03-20T12:00:00.500000"


# ---- velocity -----------------------------------------------------------------------
def test_earth_velocity_is_astropys_and_the_extra_velocity_adds():
    pytest.importorskip("astropy")
    from astropy import units as u
    from astropy.coordinates import get_body_barycentric_posvel
    from astropy.time import Time

    v = observer_velocity_kms(OBSTIME)
    _, ref = get_body_barycentric_posvel("earth", Time(OBSTIME, scale="utc"))
    np.testing.assert_allclose(v, ref.xyz.to_value(u.km / u.s), rtol=0, atol=1e-9)
    assert 29.2 < np.linalg.norm(v) < 30.4  # Earth's orbital speed range (perihelion 30.3, aphelion 29.3)
    # six months later Earth moves (nearly) the other way
    v2 = observer_velocity_kms("2025-09-20T12:00:00")
    assert np.dot(v, v2) / np.linalg.norm(v) / np.linalg.norm(v2) < -0.99
    leo = [7.5, -0.3, 1.0]
    np.testing.assert_allclose(observer_velocity_kms(OBSTIME, leo), v + leo, atol=1e-12)


@pytest.mark.parametrize("bad", [[1.0, 2.0], [0.0, 0.0, np.nan], [SPEED_OF_LIGHT_KMS, 0.0, 0.0]])
def test_bad_velocities_are_refused(bad):
    with pytest.raises(ValueError, match="velocity_kms"):
        aberrate([0.0, 0.0, 1.0], bad)


def test_bad_directions_are_refused():
    with pytest.raises(ValueError, match="vectors_icrs"):
        aberrate(np.zeros((2, 2)), [0.0, 0.0, 30.0])
    with pytest.raises(ValueError, match="zero vector"):
        aberrate([[0.0, 0.0, 0.0]], [0.0, 0.0, 30.0])


# ---- aberration -----------------------------------------------------------------------
def test_aberration_matches_astropy_gcrs_up_to_solar_light_deflection():
    pytest.importorskip("astropy")
    import erfa
    from astropy import units as u
    from astropy.coordinates import GCRS, SkyCoord, get_body_barycentric
    from astropy.time import Time

    t = Time(OBSTIME, scale="utc")
    rng = np.random.default_rng(3)
    ra, dec = rng.uniform(0, 2 * np.pi, 30), np.arcsin(rng.uniform(-1, 1, 30))
    u0 = radec_to_vectors(ra, dec)
    g = SkyCoord(ra * u.rad, dec * u.rad, frame="icrs").transform_to(GCRS(obstime=t))
    gcrs = radec_to_vectors(g.ra.rad, g.dec.rad)
    v = observer_velocity_kms(OBSTIME)
    ours = aberrate(u0, v)
    shift = angle_between_rad(u0, gcrs) * ARCSEC_PER_RAD
    assert shift.max() > 15  # the effect is real: up to ~20.5"
    # GCRS also bends light round the Sun: 4 mas * cot(E/2) at elongation E, i.e. ~4 mas at 90 deg from the
    # Sun, 46 mas at 10 deg, 0.2" at 2.4 deg (one star here): < 0.1" for every star more than 10 deg from it
    e = (get_body_barycentric("earth", t) - get_body_barycentric("sun", t)).xyz.to_value(u.au)
    elongation_deg = np.degrees(np.arccos(u0 @ (-e / np.linalg.norm(e))))
    far = elongation_deg > 10
    assert far.sum() >= 25
    assert (angle_between_rad(ours[far], gcrs[far]) * ARCSEC_PER_RAD).max() < 0.1
    # with ERFA's solar deflection applied first, what is left is the aberration alone: agreement to 0.01 mas
    deflected = erfa.ldsun(u0, e / np.linalg.norm(e), np.linalg.norm(e))
    assert (angle_between_rad(aberrate(deflected, v), gcrs) * ARCSEC_PER_RAD).max() < 1e-5


def test_round_trip_is_exact():
    u0 = random_directions(2000)
    for v in ([-0.6, -27.4, -11.9], [7.5, 29.0, 3.0], [0.0, 0.0, 3e4]):
        back = unaberrate(aberrate(u0, v), v)
        assert angle_between_rad(back, u0).max() < 1e-12
        fwd = aberrate(unaberrate(u0, v), v)
        assert angle_between_rad(fwd, u0).max() < 1e-12


def test_displacement_is_towards_the_apex_by_beta_sin_theta():
    v = np.array([0.0, 0.0, 30.0])  # apex = +z
    beta = 30.0 / SPEED_OF_LIGHT_KMS
    theta = np.radians(np.linspace(1, 179, 50))
    u0 = np.column_stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)])
    ap = aberrate(u0, v)
    theta_ap = np.arccos(ap[:, 2])
    # exact: cos θ' = (cos θ + β) / (1 + β cos θ); first order: θ - θ' = β sin θ
    np.testing.assert_allclose(np.cos(theta_ap), (np.cos(theta) + beta) / (1 + beta * np.cos(theta)), atol=1e-15)
    np.testing.assert_allclose(theta - theta_ap, beta * np.sin(theta), atol=beta**2)
    assert np.max((theta - theta_ap) * ARCSEC_PER_RAD) == pytest.approx(20.64, abs=0.01)  # 30 km/s at 90 deg
    np.testing.assert_allclose(ap[:, 1], 0.0, atol=1e-16)  # in the plane of u and v
    np.testing.assert_allclose(aberrate(u0, [0.0, 0.0, 0.0]), u0, atol=1e-16)


def test_single_vector_keeps_its_shape():
    out = aberrate([1.0, 0.0, 0.0], [0.0, 30.0, 0.0])
    assert out.shape == (3,) and out[1] > 0


# ---- image time --------------------------------------------------------------------------
def test_fits_date_obs(tmp_path):
    fits = pytest.importorskip("astropy.io.fits")
    data = np.zeros((8, 10), np.uint16)
    p = tmp_path / "frame.fits"
    hdu = fits.PrimaryHDU(data)
    hdu.header["DATE-OBS"] = "2025-03-20T12:00:00.250"
    hdu.writeto(p)
    assert read_image_time(p) == "2025-03-20T12:00:00.250000"
    q = tmp_path / "split.fits"  # old style: the date in DATE-OBS, the time of day in TIME-OBS
    hdu = fits.PrimaryHDU(data)
    hdu.header["DATE-OBS"] = "2025-03-20"
    hdu.header["TIME-OBS"] = "12:00:00"
    hdu.writeto(q)
    assert read_image_time(q) == OBSTIME
    r = tmp_path / "tt.fits"  # TT is UTC + 69.184 s in 2025
    hdu = fits.PrimaryHDU(data)
    hdu.header["DATE-OBS"] = "2025-03-20T12:01:09.184"
    hdu.header["TIMESYS"] = "TT"
    hdu.writeto(r)
    assert abs((parse_obstime(read_image_time(r)) - parse_obstime(OBSTIME)).total_seconds()) < 1e-3
    none = tmp_path / "none.fits"
    fits.PrimaryHDU(data).writeto(none)
    assert read_image_time(none) is None
    bad = tmp_path / "bad.fits"
    hdu = fits.PrimaryHDU(data)
    hdu.header["DATE-OBS"] = "not a date"
    hdu.writeto(bad)
    with pytest.raises(ValueError, match="bad.fits.*DATE-OBS"):
        read_image_time(bad)


def test_exif_date_time_original(tmp_path):
    from PIL import Image

    img = Image.fromarray(np.zeros((8, 10), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0x9003] = "2025:03:20 12:00:00"  # DateTimeOriginal
    exif.get_ifd(0x8769)[0x9291] = "5"  # SubSecTimeOriginal
    exif[0x0132] = "2030:01:01 00:00:00"  # DateTime (a later edit): not the observation time
    p = tmp_path / "frame.jpg"
    img.save(p, exif=exif)
    assert read_image_time(p) == "2025-03-20T12:00:00.500000"
    plain = tmp_path / "plain.jpg"
    img.save(plain)
    assert read_image_time(plain) is None
    png = tmp_path / "frame.png"
    img.save(png)
    assert read_image_time(png) is None
    with pytest.raises(FileNotFoundError):
        read_image_time(tmp_path / "missing.jpg")
