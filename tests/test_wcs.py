"""startrack.wcs: FITS TAN(-SIP) WCS of identified frames, astrometry.net .wcs/.corr/.solved readers.

Truth is the camera model itself (mrcal projection with a known attitude): a
WCS written from it must map every sky direction to the pixel mrcal gives.
"""

import json

import numpy as np
import pytest

pytest.importorskip("astropy", reason="startrack.wcs needs astropy (pip install 'startrack[fits]')")
from astropy.io import fits  # noqa: E402

from startrack.attitude import R_from_radec_roll, attitude_error_deg, random_attitudes  # noqa: E402
from startrack.camera import Camera  # noqa: E402
from startrack.cli import main  # noqa: E402
from startrack.wcs import (  # noqa: E402
    compare_with_corr,
    frame_wcs,
    radec_deg_from_vectors,
    read_corr,
    read_solved,
    read_wcs,
    vectors_from_radec_deg,
    wcs_from_camera,
    wcs_from_matches,
    wcs_output_path,
    wcs_pixel_to_vectors,
    wcs_pointing,
    wcs_vectors_to_pixel,
    write_wcs,
)

RNG = np.random.default_rng(20261212)


def _sky_in_view(camera, R, n=200, rng=RNG):
    """n pixels spread over the imager, their exact ICRS directions through the camera and R."""
    q = rng.uniform([-0.5, -0.5], [camera.width_px - 0.5, camera.height_px - 0.5], size=(n, 2))
    return q, camera.unproject(q) @ np.asarray(R)


def _sep_arcsec(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))) * 3600


@pytest.mark.parametrize("seed", range(4))
def test_pinhole_wcs_is_the_camera(seed):
    rng = np.random.default_rng(seed)
    cam = Camera.pinhole(5072.46, 1024, 768, cx_px=530.2, cy_px=371.9, fy_px=5075.0)
    R = random_attitudes(rng, 1)[0]
    w = wcs_from_camera(cam, R)
    q, r = _sky_in_view(cam, R, rng=rng)
    assert np.abs(wcs_vectors_to_pixel(w, r) - q).max() < 1e-6
    assert _sep_arcsec(wcs_pixel_to_vectors(w, q), r).max() < 1e-6
    # FITS CRPIX is 1-based: the principal point (cx, cy) + 1
    assert tuple(w.wcs.crpix) == pytest.approx((cam.cx_px + 1, cam.cy_px + 1))


def test_pointing_recovers_attitude_and_fov():
    cam = Camera.pinhole(13129.5, 1392, 1040)
    for ra, dec, roll in [(152.5, 15.96, 330.6), (10.0, -80.0, 12.0), (359.9, 0.1, 180.0), (200.0, 89.0, 91.0)]:
        R = R_from_radec_roll(ra, dec, roll)
        p = wcs_pointing(wcs_from_camera(cam, R))
        assert attitude_error_deg(p["R_cam_icrs"], R) < 1e-8
        assert not p["mirrored"]
        assert p["fov_deg"] == pytest.approx(cam.fov_deg()["horizontal"], abs=1e-9)
        assert p["pixscale_arcsec"] == pytest.approx(cam.pixel_scale_arcsec(), rel=1e-6)


def test_distorted_camera_gets_a_sip_fit():
    cam = Camera.pinhole(2000.0, 1024, 768, distortion=[-0.08, 0.02, 1e-4, -2e-4])
    R = R_from_radec_roll(40.0, 20.0, 10.0)
    w = wcs_from_camera(cam, R, sip_degree=4)
    assert w.sip is not None and "SIP" in w.wcs.ctype[0]
    q, r = _sky_in_view(cam, R)
    assert np.abs(wcs_vectors_to_pixel(w, r) - q).max() < 0.05
    # the plain TAN of the same camera is off by pixels: the SIP terms do the work
    tan = wcs_from_camera(Camera.pinhole(2000.0, 1024, 768), R)
    assert np.abs(wcs_vectors_to_pixel(tan, r) - q).max() > 1.0


def test_write_read_round_trip(tmp_path):
    cam = Camera.pinhole(5072.46, 1024, 768)
    R = R_from_radec_roll(230.668, 11.036, 332.28)
    out = write_wcs(tmp_path / "f.wcs", wcs_from_camera(cam, R), comments=["hello"])
    hdr = fits.getheader(out)
    assert hdr["NAXIS"] == 0 and hdr["CTYPE1"] == "RA---TAN" and hdr["CTYPE2"] == "DEC--TAN"
    assert (hdr["IMAGEW"], hdr["IMAGEH"]) == (1024, 768)
    assert "hello" in str(hdr["COMMENT"])
    w = read_wcs(out)
    assert w.pixel_shape == (1024, 768)
    q, r = _sky_in_view(cam, R)
    assert np.abs(wcs_vectors_to_pixel(w, r) - q).max() < 1e-6
    assert not list(tmp_path.glob("*.tmp*")), "atomic write left a temporary file"


def test_fit_from_matches_absorbs_focal_error():
    actual = Camera.pinhole(5116.0, 1024, 768, cx_px=520.0, cy_px=380.0)
    R = R_from_radec_roll(296.757, 11.314, 24.89)
    q, r = _sky_in_view(actual, R, n=25)
    grid, r_grid = _sky_in_view(actual, R, n=300)
    exact = wcs_from_matches(q, r, 1024, 768, principal_point_px=(520.0, 380.0))
    assert _sep_arcsec(wcs_pixel_to_vectors(exact, grid), r_grid).max() < 0.01
    # principal point assumed at the centre (8.5 px off): a plane tilted by 1.7e-3 rad, ~tilt·θ² ≈ 4" at the edges
    centre = wcs_from_matches(q, r, 1024, 768)
    assert _sep_arcsec(wcs_pixel_to_vectors(centre, grid), r_grid).max() < 6.0
    noisy = wcs_from_matches(q + RNG.normal(0, 0.1, q.shape), r, 1024, 768)
    assert _sep_arcsec(wcs_pixel_to_vectors(noisy, grid), r_grid).max() < 10.0  # 0.1 px noise at 40"/px
    # the nominal (datasheet) camera with the true attitude is off by arcminutes at the edges
    nominal = wcs_from_camera(Camera.pinhole(5072.46, 1024, 768), R)
    assert _sep_arcsec(wcs_pixel_to_vectors(nominal, grid), r_grid).max() > 60.0
    with pytest.raises(ValueError, match="at least 4"):
        wcs_from_matches(q[:3], r[:3], 1024, 768)
    with pytest.raises(ValueError, match="same length"):
        wcs_from_matches(q[:5], r[:4], 1024, 768)


def test_image_centre_pointing_and_camera_fit():
    from startrack.identify.result import CameraFit, Identification
    from startrack.wcs import image_center_vector

    R = R_from_radec_roll(10.0, 20.0, 30.0)
    centred = Camera.pinhole(5000.0, 1024, 768)
    assert np.allclose(image_center_vector(R, centred), R[2], atol=1e-15)
    ident = Identification(
        status="identified",
        method="test",
        hip=np.zeros(0, np.int64),
        R_cam_icrs=R,
        camera_fit=CameraFit(5100.0, 536.5, 383.5, True, 0.1, 10),
    )
    fitted = ident.camera_for(centred)
    assert (fitted.focal_length_px, fitted.cx_px, fitted.cy_px) == (5100.0, 536.5, 383.5)
    ident.camera_fit = None
    assert ident.camera_for(centred) is centred
    # principal point 25 px right of the centre: the centre is seen 25 px (1.0e3 arcsec) left of the axis
    v = image_center_vector(R, fitted)
    assert _sep_arcsec(v, R[2]) == pytest.approx(np.degrees(np.arctan(25 / 5100.0)) * 3600, rel=1e-9)
    assert np.abs(fitted.project(R @ v) - np.array(fitted.center_px)).max() < 1e-9


def test_radec_vectors_round_trip():
    v = RNG.normal(size=(50, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ra, dec = radec_deg_from_vectors(v)
    assert np.all((ra >= 0) & (ra < 360))
    assert np.abs(vectors_from_radec_deg(ra, dec) - v).max() < 1e-12


def _write_corr(path, cols):
    table = fits.BinTableHDU.from_columns(
        [fits.Column(name=k, format="D", array=np.asarray(v, float)) for k, v in cols.items()]
    )
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(path)


def _corr_cols(x1, y1, ra, dec):
    n = len(x1)
    return {
        "field_x": x1,
        "field_y": y1,
        "field_ra": ra,
        "field_dec": dec,
        "index_x": x1,
        "index_y": y1,
        "index_ra": ra,
        "index_dec": dec,
        "index_id": np.arange(n),
        "field_id": np.arange(n),
        "match_weight": np.ones(n),
    }


def test_read_corr_is_zero_based_and_compare(tmp_path):
    cam = Camera.pinhole(5072.46, 1024, 768)
    R = R_from_radec_roll(100.0, 30.0, 45.0)
    q, r = _sky_in_view(cam, R, n=12)
    ra, dec = radec_deg_from_vectors(r)
    _write_corr(tmp_path / "a.corr", _corr_cols(q[:, 0] + 1, q[:, 1] + 1, ra, dec))
    c = read_corr(tmp_path / "a.corr")
    assert len(c) == 12 and np.abs(c.xy - q).max() < 1e-9
    assert _sep_arcsec(c.index_vectors, r).max() < 1e-6
    # identified stars: 8 right, one wrong (another star's direction), 3 unidentified
    hip = np.array([1000 + i for i in range(9)] + [-1, -1, -1])
    truth = {1000 + i: r[i] for i in range(12)}
    truth[1008] = r[11]
    cmp = compare_with_corr(q[:, 0], q[:, 1], hip, c, lambda h: np.array([truth[int(k)] for k in h]))
    assert cmp["compared"] == 9
    sep = cmp["separation_arcsec"]
    assert np.all(sep[:8] < 1e-6) and sep[8] > 60.0
    assert [p[2] for p in cmp["pairs"]][8] == 1008


def test_readers_reject_bad_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.wcs"):
        read_wcs(tmp_path / "nope.wcs")
    with pytest.raises(FileNotFoundError, match="nope.corr"):
        read_corr(tmp_path / "nope.corr")
    with pytest.raises(FileNotFoundError, match="nope.solved"):
        read_solved(tmp_path / "nope.solved")
    junk = tmp_path / "junk.wcs"
    junk.write_text("not fits at all")
    with pytest.raises(ValueError, match="junk.wcs"):
        read_wcs(junk)
    with pytest.raises(ValueError, match="junk.wcs"):
        read_corr(junk)
    nowcs = tmp_path / "plain.fits"
    fits.PrimaryHDU().writeto(nowcs)
    with pytest.raises(ValueError, match="RA---TAN"):
        read_wcs(nowcs)
    short = tmp_path / "short.corr"
    _write_corr(short, {"field_x": [1.0], "field_y": [2.0]})
    with pytest.raises(ValueError, match="missing columns"):
        read_corr(short)
    bad = tmp_path / "bad.solved"
    bad.write_text("RA_CENTER=152.5\nthis line has no equals sign\n")
    with pytest.raises(ValueError, match="bad.solved:2"):
        read_solved(bad)


def test_read_solved(tmp_path):
    p = tmp_path / "x.solved"
    p.write_text("RA_CENTER=152.497042805\nDEC_CENTER=15.9557702675\nNAME=abc\n\n")
    d = read_solved(p)
    assert d == {"RA_CENTER": 152.497042805, "DEC_CENTER": 15.9557702675, "NAME": "abc"}


def test_wcs_output_path(tmp_path):
    assert wcs_output_path(tmp_path / "sol.wcs", "a/img0.png", several=False) == tmp_path / "sol.wcs"
    assert wcs_output_path(tmp_path / "sol.wcs", "a/img0.png", several=True) == tmp_path / "sol_img0.wcs"
    assert wcs_output_path(tmp_path, "a/img3.tiff", several=True) == tmp_path / "img3.wcs"
    assert wcs_output_path(str(tmp_path / "new") + "/", "img3.png", several=False) == tmp_path / "new" / "img3.wcs"


# ---- end to end: simulated frame → identify → WCS -------------------------
def _simulated_centroids(tmp_path, actual, nominal, R, seed=3):
    from startrack.catalog import load_catalog
    from startrack.render.vectors import observe_vectors

    obs = observe_vectors(load_catalog(6.0, 2025.0), R, nominal, actual, 3.0, np.random.default_rng(seed))
    stars = [{"x": float(x), "y": float(y), "flux": float(1000.0 - i)} for i, (x, y) in enumerate(obs.px)]
    path = tmp_path / "frame.json"
    path.write_text(json.dumps(stars))
    return path, obs


def test_identify_wcs_option_end_to_end(tmp_path, capsys):
    cam = Camera.pinhole(2803.9, 1024, 1024)  # the paper's camera (Table 2)
    cam_path = tmp_path / "nominal.cameramodel"
    cam.write(cam_path)
    R = R_from_radec_roll(83.8, -5.4, 30.0)
    path, obs = _simulated_centroids(tmp_path, cam, cam, R)
    out = tmp_path / "frame.wcs"
    assert main(["identify", "--centroids", str(path), "--camera", str(cam_path), "--wcs", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)[0]
    assert d["status"] == "identified"
    w = read_wcs(out)
    assert w.pixel_shape == (1024, 1024)
    p = wcs_pointing(w)
    assert attitude_error_deg(p["R_cam_icrs"], R) * 3600 < 5.0
    # the WCS puts every catalogue star of the frame where it was observed (3" noise, 7.4"/px)
    from startrack.catalog import load_catalog

    r = load_catalog(6.0, 2025.0).vectors_icrs[obs.catalog_rows[obs.hip >= 0]]
    assert np.median(np.linalg.norm(wcs_vectors_to_pixel(w, r) - obs.px[obs.hip >= 0], axis=1)) < 1.0


def test_frame_wcs_from_camera_and_from_matches(tmp_path):
    """A frame identified with a 0.4 % wrong nominal focal length: the camera WCS inherits the error,
    the fit does not."""
    from startrack.app.solver import FrameResult
    from startrack.attitude import solve_wahba_svd
    from startrack.catalog import load_catalog
    from startrack.identify.result import Identification

    actual = Camera.pinhole(2803.9 * 1.004, 1024, 1024, cx_px=515.0, cy_px=508.0)
    nominal = Camera.pinhole(2803.9, 1024, 1024)
    R = R_from_radec_roll(250.0, 36.0, 100.0)
    _, obs = _simulated_centroids(tmp_path, actual, nominal, R, seed=5)
    cat = load_catalog(6.0, 2025.0)
    star = obs.hip >= 0
    R_nominal = solve_wahba_svd(nominal.unproject(obs.px[star]), cat.vectors_icrs[obs.catalog_rows[star]])
    ident = Identification(
        status="identified",
        method="truth",
        hip=np.where(star, obs.hip, -1).astype(np.int64),
        R_cam_icrs=R_nominal,
        residual_rms_arcsec=0.0,
    )
    res = FrameResult(
        name="sim",
        x_px=obs.px[:, 0],
        y_px=obs.px[:, 1],
        flux=np.ones(len(obs.px)),
        identification=ident,
        catalog=cat,
        camera=nominal,
    )
    grid, r_grid = _sky_in_view(actual, R, n=300)
    err = {
        fit: _sep_arcsec(wcs_pixel_to_vectors(frame_wcs(res, fit=fit), grid), r_grid).max()
        for fit in ("camera", "matches", "auto")
    }
    # fitted scale; what is left is 3" noise and the plane tilt of the unknown 5 px principal-point offset
    # (tilt 1.8e-3 rad · θ² at the 14.5° corners ≈ 23")
    assert err["matches"] < 30.0, err
    assert err["camera"] > 150.0, err  # 0.4 % of 14.5° is 209"
    assert err["auto"] == err["matches"]  # many stars: auto fits
    with pytest.raises(ValueError, match="fit must be"):
        frame_wcs(res, fit="bogus")
    failed = FrameResult(
        name="nothing",
        x_px=obs.px[:, 0],
        y_px=obs.px[:, 1],
        flux=np.ones(len(obs.px)),
        identification=Identification.failed("truth", len(obs.px), "test"),
        catalog=cat,
        camera=nominal,
    )
    with pytest.raises(ValueError, match="nothing: not identified"):
        frame_wcs(failed)
