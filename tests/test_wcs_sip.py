"""TAN-SIP WCS of distorted cameras, the FITS copy of an image and the matched-star tables.

Truth: the distorted camera itself (mrcal unprojection with the true attitude) and the simulated
frame's identified stars; a plain TAN of the same frame is the control that shows the SIP terms matter.
"""

import csv
import json

import numpy as np
import pytest

pytest.importorskip("astropy", reason="startrack.wcs needs astropy (pip install 'startrack[fits]')")
from astropy.io import fits  # noqa: E402
from astropy.wcs import WCS  # noqa: E402

from startrack.app.solver import Solver, SolverConfig  # noqa: E402
from startrack.attitude import R_from_radec_roll  # noqa: E402
from startrack.camera import Camera  # noqa: E402
from startrack.cli import main  # noqa: E402
from startrack.render.vectors import observe_vectors  # noqa: E402
from startrack.wcs import (  # noqa: E402
    MATCH_COLUMNS,
    camera_sip,
    default_sip_degree,
    frame_wcs,
    match_table,
    read_matches,
    read_wcs,
    wcs_from_camera,
    wcs_pixel_to_vectors,
    wcs_residuals_arcsec,
    wcs_vectors_to_pixel,
    write_frame_wcs,
    write_image_fits,
    write_matches,
)

W_PX, H_PX = 1392, 1040
F_PX = (W_PX / 2) / np.tan(np.radians(13.5))  # 27° horizontal FOV, ~71″/px
WIDE = Camera.pinhole(F_PX, W_PX, H_PX, cx_px=701.0, cy_px=516.0, distortion=[-0.12, 0.0, 0.0, 0.0])
R_TRUE = R_from_radec_roll(83.8, -5.4, 30.0)
SIGMA_ARCSEC = 1.0


def _sep_arcsec(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))) * 3600


@pytest.fixture(scope="module")
def solved():
    """A distorted frame identified with its (distorted) camera: the FrameResult and the observation."""
    solver = Solver(WIDE, SolverConfig(sigma_arcsec=SIGMA_ARCSEC * 5, mag_limit=6.0))
    obs = observe_vectors(solver.match_catalog, R_TRUE, WIDE, WIDE, SIGMA_ARCSEC, np.random.default_rng(7))
    res = solver.identify_centroids(obs.px[:, 0], obs.px[:, 1], 1000.0 - np.arange(len(obs.px)), name="wide_é.png")
    assert res.ok and res.identification.n_identified >= 50
    return res, obs


def _grid(camera, n=400, seed=1):
    q = np.random.default_rng(seed).uniform([-0.5, -0.5], [camera.width_px - 0.5, camera.height_px - 0.5], (n, 2))
    return q, camera.unproject(q) @ R_TRUE


def test_sip_follows_the_camera_and_tan_does_not(solved):
    res, _ = solved
    w = frame_wcs(res)  # auto: the camera has distortion, so its TAN-SIP
    assert w.sip is not None and w.wcs.ctype[0] == "RA---TAN-SIP"
    tan = frame_wcs(res, fit="matches")  # what identify --wcs wrote before: a TAN fitted to the stars
    assert tan.sip is None
    px, r, _ = res.matched()
    sip_at_stars, tan_at_stars = wcs_residuals_arcsec(w, px, r), wcs_residuals_arcsec(tan, px, r)
    assert np.median(sip_at_stars) < 5.0 and np.median(tan_at_stars) > 20.0, (
        np.median(sip_at_stars),
        np.median(tan_at_stars),
    )
    assert tan_at_stars.max() > 5 * sip_at_stars.max()
    # against the camera itself over the whole imager (the attitude as solved: ~0.3″ from the truth)
    q, r_grid = _grid(WIDE)
    assert np.median(_sep_arcsec(wcs_pixel_to_vectors(w, q), r_grid)) < 2.0
    assert np.median(_sep_arcsec(wcs_pixel_to_vectors(tan, q), r_grid)) > 20.0


def test_round_trip_and_the_inverse_polynomials():
    w = wcs_from_camera(WIDE, R_TRUE)
    q, r = _grid(WIDE)
    assert np.abs(wcs_vectors_to_pixel(w, wcs_pixel_to_vectors(w, q)) - q).max() < 1e-3
    assert _sep_arcsec(wcs_pixel_to_vectors(w, q), r).max() < 1.0  # the auto degree follows mrcal to 0.02 px
    # AP/BP (what tools without an iterative inverse use) undo A/B: focal plane back to the pixel
    foc = w.sip_pix2foc(q, 0)
    assert np.abs(w.sip_foc2pix(foc, 0) - q).max() < 0.05
    # the TAN plane of the SIP is the camera's own pinhole (offsets from the principal point, which SIP keeps)
    c = np.array([[WIDE.cx_px, WIDE.cy_px]])
    pin = Camera.pinhole(F_PX, W_PX, H_PX, cx_px=701.0, cy_px=516.0)
    assert np.abs((foc - w.sip_pix2foc(c, 0)) - (pin.project(WIDE.unproject(q)) - c)).max() < 0.02


def test_sip_degree_from_the_camera():
    assert default_sip_degree(Camera.pinhole(F_PX, W_PX, H_PX)) is None
    d = default_sip_degree(WIDE)
    assert 3 <= d <= 9
    assert camera_sip(WIDE, d)[4] <= 0.02 < camera_sip(WIDE, 3)[4]  # degree 3 leaves ~0.1 px at the corners
    opencv8 = Camera.pinhole(F_PX, W_PX, H_PX, distortion=[-0.12, 0.05, 1e-4, -2e-4, 0.01, 0.01, 0.0, 0.0])
    assert default_sip_degree(opencv8) >= 4
    w3 = wcs_from_camera(WIDE, R_TRUE, sip_degree=3)
    assert np.asarray(w3.sip.a).shape == (4, 4) and np.asarray(w3.sip.ap).shape == (4, 4)
    for bad in (1, 10, 2.5):
        with pytest.raises(ValueError, match="SIP degree"):
            wcs_from_camera(WIDE, R_TRUE, sip_degree=bad)


def test_written_header_is_the_wcs_and_ascii(solved, tmp_path):
    res, _ = solved
    out = write_frame_wcs(tmp_path / "f.wcs", res)
    hdr = fits.getheader(out)
    text = str(hdr["COMMENT"])
    assert "wide_\\xe9.png" in text and "TAN-SIP degree" in text and "identified stars: median" in text
    w = read_wcs(out)
    q, _ = _grid(WIDE, n=50)
    assert np.abs(wcs_pixel_to_vectors(w, q) - wcs_pixel_to_vectors(frame_wcs(res), q)).max() < 1e-12


def test_fits_copy_keeps_the_pixels_and_the_wcs(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 65536, size=(H_PX, W_PX)).astype(np.float32)  # what read_image gives of a 16-bit PNG
    img[0, 0], img[-1, -1] = 0, 65535
    w = wcs_from_camera(WIDE, R_TRUE)
    out = write_image_fits(tmp_path / "copy.fits", img, w, comments=["é"], dtype="uint16")
    with fits.open(out) as hdul:
        data, hdr = hdul[0].data, hdul[0].header
        assert data.dtype == np.uint16 and hdr["BITPIX"] == 16
        np.testing.assert_array_equal(data, img.astype(np.uint16))
        assert "\\xe9" in str(hdr["COMMENT"])
        w2 = WCS(hdr)
    q, _ = _grid(WIDE, n=50)
    assert np.abs(wcs_pixel_to_vectors(w2, q) - wcs_pixel_to_vectors(w, q)).max() < 1e-12
    # non-integral pixels stay float; a size that is not the WCS's is refused
    frac = write_image_fits(tmp_path / "f.fits", img + 0.5, w, dtype="uint16")
    assert fits.getdata(frac).dtype.kind == "f"
    with pytest.raises(ValueError, match="1392x1040 image"):
        write_image_fits(tmp_path / "bad.fits", img[:10], w)


def test_match_tables_csv_and_fits(solved, tmp_path):
    res, obs = solved
    t = match_table(res)
    assert list(t) == list(MATCH_COLUMNS)
    n = res.identification.n_identified
    assert all(len(v) == n for v in t.values())
    truth = dict(zip(obs.hip.tolist(), obs.px.tolist()))
    assert np.all([np.allclose(truth[h], (x, y)) for h, x, y in zip(t["hip"], t["x_px"], t["y_px"])])
    assert np.median(t["residual_arcsec"]) < 3 * SIGMA_ARCSEC
    cat = res.catalog
    rows = cat.rows_of(t["hip"])
    np.testing.assert_allclose(t["mag"], cat.mag[rows])
    np.testing.assert_allclose(t["ra_deg"], np.degrees(cat.ra_rad[rows]))
    for name in ("m.csv", "m.fits"):
        back = read_matches(write_matches(tmp_path / name, t, comments=["startrack test"]))
        assert list(back) == list(MATCH_COLUMNS)
        np.testing.assert_array_equal(back["hip"], t["hip"])
        for c in ("x_px", "y_px", "ra_deg", "dec_deg", "mag", "residual_arcsec"):
            np.testing.assert_allclose(back[c], t[c], atol=1e-3 if c in ("mag", "residual_arcsec") else 1e-4)
    with fits.open(tmp_path / "m.fits") as hdul:
        units = {c.name: c.unit for c in hdul[1].columns}
    assert units["ra_deg"] == "deg" and units["x_px"] == "pix" and units["residual_arcsec"] == "arcsec"
    with open(tmp_path / "m.csv", newline="") as fh:
        assert next(csv.reader(fh)) == list(MATCH_COLUMNS)
    with pytest.raises(ValueError, match=".csv or .fits"):
        write_matches(tmp_path / "m.txt", t)


def test_identify_cli_writes_sip_wcs_and_tables(tmp_path, capsys):
    cam_path = tmp_path / "wide.cameramodel"
    WIDE.write(cam_path)
    obs = observe_vectors(
        Solver(WIDE, SolverConfig(mag_limit=6.0)).match_catalog,
        R_TRUE,
        WIDE,
        WIDE,
        SIGMA_ARCSEC,
        np.random.default_rng(7),
    )
    stars = [{"x": float(x), "y": float(y), "flux": float(1000.0 - i)} for i, (x, y) in enumerate(obs.px)]
    (tmp_path / "frame.json").write_text(json.dumps(stars))
    argv = [
        "identify",
        "--centroids",
        str(tmp_path / "frame.json"),
        "--camera",
        str(cam_path),
        "--mag-limit",
        "6",
        "--sigma-arcsec",
        "5",
        "--json",
        "--quiet",
    ]
    assert main([*argv, "--wcs", str(tmp_path / "f.wcs"), "--matches", str(tmp_path / "m.fits")]) == 0
    w = read_wcs(tmp_path / "f.wcs")
    assert w.sip is not None
    t = read_matches(tmp_path / "m.fits")
    star = np.column_stack([t["x_px"], t["y_px"]])
    from startrack.wcs import vectors_from_radec_deg

    assert (
        np.median(_sep_arcsec(wcs_pixel_to_vectors(w, star), vectors_from_radec_deg(t["ra_deg"], t["dec_deg"]))) < 5.0
    )
    assert main([*argv, "--wcs", str(tmp_path / "g.wcs"), "--wcs-sip", "3"]) == 0
    assert np.asarray(read_wcs(tmp_path / "g.wcs").sip.a).shape == (4, 4)
    capsys.readouterr()
    assert main([*argv, "--matches", str(tmp_path / "m.txt")]) == 2
    assert ".csv or .fits" in capsys.readouterr().err
    assert main([*argv, "--wcs-sip", "3"]) == 2  # shapes nothing without --wcs or --wcs-fits
    # a centroid list has no image to copy: reported, exit 1, the other outputs still written
    assert main([*argv, "--wcs-fits", str(tmp_path / "c.fits"), "--matches", str(tmp_path / "m2.csv")]) == 1
    assert "no FITS copy" in capsys.readouterr().err and (tmp_path / "m2.csv").is_file()


def test_identify_cli_fits_copy_of_a_16_bit_png(tmp_path, capsys):
    from startrack.imageio import load_image

    sim = tmp_path / "sim"
    assert main(["simulate", "paper/test1", "-o", str(sim), "--frames", "1", "--seed", "5", "--quiet"]) == 0
    frame = sorted(sim.glob("frame_*.png"))[0]
    out = str(tmp_path / "out") + "/"
    assert (
        main(
            [
                "identify",
                str(frame),
                "--mag-limit",
                "5.1",
                "--sigma-arcsec",
                "10",
                "--quiet",
                "--json",
                "--wcs",
                out,
                "--wcs-fits",
                out,
                "--matches",
                out,
            ]
        )
        == 0
    )
    d = json.loads(capsys.readouterr().out)[0]
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == [f"{frame.stem}.csv", f"{frame.stem}.fits", f"{frame.stem}.wcs"]
    img = load_image(frame)
    assert img.dtype == "uint16"
    with fits.open(tmp_path / "out" / f"{frame.stem}.fits") as hdul:
        data, hdr = hdul[0].data, hdul[0].header
        assert data.dtype == np.uint16
        np.testing.assert_array_equal(data, img.pixels)
        w = WCS(hdr)
    t = read_matches(tmp_path / "out" / f"{frame.stem}.csv")
    assert len(t["hip"]) == d["n_identified"]
    assert set(t["hip"].tolist()) == {s["hip"] for s in d["stars"] if s["hip"] is not None}
    from startrack.wcs import vectors_from_radec_deg

    star = np.column_stack([t["x_px"], t["y_px"]])
    assert (
        np.median(_sep_arcsec(wcs_pixel_to_vectors(w, star), vectors_from_radec_deg(t["ra_deg"], t["dec_deg"]))) < 5.0
    )
