"""Real star-tracker frames (../shared/real, issue 8): identify and calibrate against astrometry.net and peers.

Set STARTRACK_REAL_DATA to the folder (``.ci/run`` does); without it every test
here is skipped. The references are the folder README's: cedar-solve's
solutions of the ESA tetra3 frames, astrometry.net's ``.wcs``/``.corr`` for the
openstartracker frames. The tests run the command line as a user would:
``startrack camera`` from datasheet numbers, then ``startrack identify --json``
and ``startrack calibrate`` with that nominal camera and default options.

Targets (issue 8): esa_tetra3 8/8 within 1′ of cedar-solve and a calibrated
horizontal FOV within 0.03° of 11.42°; science_cam 9/9 within 0.5′ of the WCS;
feb16 at least 5/6 within 1.5′; no identified HIP star disagrees with an
astrometry.net match.
"""

from __future__ import annotations

import io
import json
import os
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("astropy", reason="reading the astrometry.net references needs astropy (startrack[fits])")

from startrack.attitude import R_from_radec_roll  # noqa: E402
from startrack.camera import Camera  # noqa: E402
from startrack.cli import main  # noqa: E402
from startrack.wcs import (  # noqa: E402
    compare_with_corr,
    image_center_vector,
    read_corr,
    read_wcs,
    wcs_pixel_to_vectors,
    wcs_pointing,
    wcs_vectors_to_pixel,
)

_ENV = os.environ.get("STARTRACK_REAL_DATA")
REAL = Path(_ENV) if _ENV else None
pytestmark = pytest.mark.skipif(
    REAL is None or not REAL.is_dir(),
    reason="real frames not available: set STARTRACK_REAL_DATA to ../shared/real (.ci/run does)",
)

# cedar-solve's solutions (README): RA, Dec, roll, FOV in degrees, keyed by the Alt/Az part of the name
CEDAR = {
    "Alt40_Azi-135": (230.668, 11.036, 332.28, 11.422),
    "Alt40_Azi-45": (172.369, 57.649, 303.42, 11.425),
    "Alt40_Azi135": (296.757, 11.314, 24.89, 11.424),
    "Alt40_Azi45": (355.206, 58.152, 53.30, 11.425),
    "Alt60_Azi-135": (240.464, 28.940, 329.05, 11.421),
    "Alt60_Azi-45": (212.210, 64.201, 268.33, 11.423),
    "Alt60_Azi135": (286.436, 28.944, 28.63, 11.421),
    "Alt60_Azi45": (314.694, 64.225, 89.38, 11.422),
}
# the README's WCS references at the image centre, to check that we read the .wcs files as it did
README_WCS = {
    "science_cam_0.1s_gain40": {
        "img0": (152.497, 15.956, 330.62, 6.073),
        "img1": (168.293, 12.095, 348.65, 6.076),
        "img2": (175.260, 12.904, 357.91, 6.063),
        "img3": (182.874, 8.694, 8.52, 6.071),
        "img4": (193.108, 14.131, 25.25, 6.085),
        "img5": (156.875, 15.604, 335.23, 6.072),
        "img7": (177.199, 3.212, 0.75, 6.071),
        "img8": (177.276, 16.729, 2.52, 6.078),
        "img9": (200.586, 4.425, 25.68, 6.072),
    },
    "feb16": {
        "2": (308.111, 39.771, 26.17, 13.219),
        "3": (321.290, 29.410, 20.09, 13.282),
        "5": (337.909, 9.945, 14.53, 13.243),
        "6": (350.181, -8.245, 12.35, 13.211),
        "8": (211.257, 14.172, 40.20, 13.246),
        "9": (223.456, 24.638, 20.77, 13.231),
    },
}

# set → (folder, `startrack camera` arguments, frames, frames that must identify, boresight tolerance arcmin)
SETS = {
    "esa_tetra3": ("esa_tetra3", ["--focal-mm", "35", "--pixel-um", "6.9", "--size", "1024x768"], 8, 8, 1.0),
    "science_cam": (
        "openstartracker/science_cam_0.1s_gain40",
        ["--pixscale-arcsec", "15.71", "--size", "1392x1040"],
        9,
        9,
        0.5,
    ),
    "feb16": ("openstartracker/feb16", ["--pixscale-arcsec", "34.3", "--size", "1392x1040"], 6, 5, 1.5),
}
CORR_SETS = ["science_cam", "feb16"]


def _images(folder: Path):
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".tif", ".tiff"))


def _run_cli(argv) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main([str(a) for a in argv])
    return rc, buf.getvalue()


def centre_pointing(d: dict, nominal: Camera) -> np.ndarray:
    """ICRS direction of the image centre of an `identify --json` object (peers and astrometry.net report
    this; the JSON's ra/dec is the optical axis, which an in-frame camera fit moves off the centre)."""
    fit = d.get("camera_fit")
    cam = nominal if fit is None else nominal.with_pinhole_terms(fit["focal_length_px"], fit["cx_px"], fit["cy_px"])
    return image_center_vector(np.array(d["attitude"]["R_cam_icrs"]), cam)


def _angle_arcmin(a, b) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))) * 60.0)


def reference_boresight(set_name: str, image: Path) -> np.ndarray:
    """ICRS unit vector of the reference solution at the image centre."""
    if set_name == "esa_tetra3":
        key = next(k for k in CEDAR if f"_{k}_" in image.name)
        return R_from_radec_roll(*CEDAR[key][:3])[2]
    return wcs_pointing(read_wcs(image.with_suffix(".wcs")))["R_cam_icrs"][2]


@pytest.fixture(scope="module")
def nominal_cameras(tmp_path_factory):
    out = {}
    d = tmp_path_factory.mktemp("cameras")
    for name, (_, cam_args, *_rest) in SETS.items():
        path = d / f"{name}.cameramodel"
        rc, _ = _run_cli(["camera", *cam_args, "-o", path])
        assert rc == 0
        out[name] = path
    return out


@pytest.fixture(scope="module")
def identified(nominal_cameras, tmp_path_factory):
    """set → list of `startrack identify --json` objects (science_cam also writes --wcs files)."""
    wcs_dir = tmp_path_factory.mktemp("wcs")
    out = {}
    for name, (folder, *_rest) in SETS.items():
        images = _images(REAL / folder)
        extra = ["--wcs", f"{wcs_dir}/"] if name == "science_cam" else []
        rc, text = _run_cli(["identify", *images, "--camera", nominal_cameras[name], "--json", *extra])
        assert rc == 0, f"startrack identify exited {rc} on {folder}"
        out[name] = json.loads(text)
    out["_wcs_dir"] = wcs_dir
    return out


def _frame_lines(set_name, results, nominal):
    lines = []
    for d in results:
        img = Path(d["image"])
        if d["status"] == "identified":
            err = _angle_arcmin(centre_pointing(d, nominal), reference_boresight(set_name, img))
            lines.append(f"{img.name}: {d['method']} {d['n_identified']} stars, boresight error {err:.2f}'")
        else:
            lines.append(f"{img.name}: failed ({d['reason']})")
    return lines


# ---- the references themselves ----------------------------------------------
@pytest.mark.parametrize("set_name", sorted(README_WCS))
def test_reference_wcs_read_as_the_readme(set_name):
    folder = REAL / "openstartracker" / set_name
    for stem, (ra, dec, roll, fov) in README_WCS[set_name].items():
        p = wcs_pointing(read_wcs(folder / f"{stem}.wcs"))
        assert (p["ra_deg"], p["dec_deg"], p["fov_deg"]) == pytest.approx((ra, dec, fov), abs=2e-3), stem
        # roll: the README's value comes from the linear part; ours from the local axes at the centre (SIP)
        assert abs((p["roll_deg"] - roll + 180) % 360 - 180) < 0.25, (stem, p["roll_deg"], roll)
        assert not p["mirrored"]


@pytest.mark.parametrize("set_name", CORR_SETS)
def test_corr_pixels_are_fits_one_based(set_name):
    """.corr index_x/y are the .wcs projection at origin 1 (to 0.5 px: astrometry.net inverts SIP with AP/BP,
    astropy iterates); field_x/y minus one sit on our (0-based) centroids."""
    from scipy.spatial import cKDTree

    from startrack.centroid import extract_centroids
    from startrack.imageio import read_image

    folder = REAL / SETS[set_name][0]
    d_ours = []
    for img in _images(folder):
        corr = read_corr(img.with_suffix(".corr"))
        w = read_wcs(img.with_suffix(".wcs"))
        proj = wcs_vectors_to_pixel(w, corr.index_vectors)
        assert np.abs(proj - np.column_stack([corr.index_x_px, corr.index_y_px])).max() < 0.5, img.name
        c = extract_centroids(read_image(img))
        d, _ = cKDTree(c.xy).query(corr.xy)
        d_ours.append(d)
        # not converted, the field stars would sit 1 px right and 1 px down of our centroids
        d1, _ = cKDTree(c.xy).query(corr.xy + 1.0)
        assert np.median(d) < np.median(d1), img.name
    if set_name == "science_cam":  # compact PSFs: our centroids agree to a fraction of a pixel
        assert np.median(np.concatenate(d_ours)) < 0.3


# ---- identification -----------------------------------------------------------
@pytest.mark.parametrize("set_name", list(SETS))
def test_identified_frames_and_boresight(set_name, identified, nominal_cameras):
    folder, _, n_frames, n_required, tol_arcmin = SETS[set_name]
    results = identified[set_name]
    nominal = Camera.read(nominal_cameras[set_name])
    assert len(results) == n_frames
    lines = _frame_lines(set_name, results, nominal)
    ok = [d for d in results if d["status"] == "identified"]
    assert len(ok) >= n_required, f"{set_name}: {len(ok)}/{n_frames} identified, need {n_required}:\n  " + "\n  ".join(
        lines
    )
    # the target counts frames within the tolerance (feb16: 5 of 6 within 1.5'; its trailed stars move
    # an answer by ~0.4' with the path that found it, Pyramid at the widened sigma or NDSIA + refit)
    errs = [_angle_arcmin(centre_pointing(d, nominal), reference_boresight(set_name, Path(d["image"]))) for d in ok]
    within = sum(e < tol_arcmin for e in errs)
    assert within >= n_required, f"{set_name}: {within} frames within {tol_arcmin}', need {n_required}:\n  " + (
        "\n  ".join(lines)
    )
    assert max(errs) < 2 * tol_arcmin, "\n  ".join(lines)  # and none far off


_J2000 = {}


def corr_check(x, y, hip, image: Path) -> dict:
    """Our identified stars against astrometry.net's matches of ``image`` (its ``.corr`` and ``.wcs``).

    Same star: within 10" of the index star at J2000, or (proper motion: the index
    epoch is not exactly J2000, Arcturus moves 2.3"/yr) the Hipparcos star nearest
    to the index star, within 60".

    One kind of disagreement is astrometry.net's, not ours, and is excused when all
    of it holds: its index star is at least 2 mag fainter than our star, and its own
    WCS puts our (bright) star within 10 px of this centroid with no other centroid
    nearer: the blob is the only candidate for the bright star, which the index lacks,
    so it matched the faint neighbour (seen on feb16/3: mu Cyg, Hp 4.6, the frame's
    second-brightest blob, matched by astrometry.net to HIP 107326, Hp 7.0, 198" away).

    Returns ``compared`` (our ids paired with a .corr star within 3 px), ``same``,
    ``proper_motion``, ``excused`` and ``wrong`` (lists of (x, y, our hip,
    separation ", hip nearest to the index star)), ``n_corr``.
    """
    from startrack.catalog import load_catalog

    if not _J2000:
        _J2000["cat"] = load_catalog(10.0, 2000.0)  # the astrometry.net index positions are (about) J2000
    cat = _J2000["cat"]
    tree, rows_of = cat.tree, cat.rows_of

    x, y, hip = np.asarray(x, float), np.asarray(y, float), np.asarray(hip, np.int64)
    corr = read_corr(image.with_suffix(".corr"))
    ref = read_wcs(image.with_suffix(".wcs"))
    cmp = compare_with_corr(x, y, hip, corr, lambda h: cat.vectors_icrs[rows_of(h)], radius_px=3.0)
    out = {
        "compared": cmp["compared"],
        "n_corr": len(corr),
        "same": [],
        "proper_motion": [],
        "excused": [],
        "wrong": [],
    }
    for px, py, h, sep in cmp["pairs"]:
        k = int(np.argmin(np.hypot(corr.x_px - px, corr.y_px - py)))
        dist, nearest = tree.query(corr.index_vectors[k])
        entry = (round(px, 1), round(py, 1), h, round(sep, 1), int(cat.hip[nearest]))
        if sep <= 10.0:
            out["same"].append(entry)
            continue
        if cat.hip[nearest] == h and sep < 60.0:
            out["proper_motion"].append(entry)
            continue
        pred = wcs_vectors_to_pixel(ref, cat.vectors_icrs[rows_of(np.array([h]))])[0]
        only_candidate = (
            int(np.argmin(np.hypot(x - pred[0], y - pred[1]))) == int(np.argmin(np.hypot(x - px, y - py)))
            and np.hypot(*(pred - [px, py])) < 10.0
        )
        idx_mag = cat.mag[nearest] if np.degrees(dist) * 3600 < 10.0 else np.inf
        if only_candidate and idx_mag - cat.mag[rows_of(np.array([h]))[0]] >= 2.0:
            out["excused"].append(entry)
        else:
            out["wrong"].append(entry)
    return out


@pytest.mark.parametrize("set_name", CORR_SETS)
def test_no_wrong_identification(set_name, identified):
    """Every identified star that astrometry.net also matched is the same star (see :func:`corr_check`)."""
    checked, excused = 0, []
    for d in identified[set_name]:
        if d["status"] != "identified":
            continue
        x = np.array([s["x"] for s in d["stars"]])
        y = np.array([s["y"] for s in d["stars"]])
        hip = np.array([s["hip"] if s["hip"] is not None else -1 for s in d["stars"]], np.int64)
        name = Path(d["image"]).name
        c = corr_check(x, y, hip, Path(d["image"]))
        assert not c["wrong"], (
            f"{name}: HIP ids that disagree with astrometry.net "
            f'(x, y, our hip, separation ", hip nearest to its index star): {c["wrong"]}'
        )
        # an identification in the wrong place would share few stars with astrometry.net's matches
        assert c["compared"] >= min(3, c["n_corr"]), (
            f"{name}: only {c['compared']} of our {int(np.sum(hip >= 0))} ids are among its {c['n_corr']} matches"
        )
        excused += [(name, *e) for e in c["excused"]]
        checked += 1
    if not checked:
        pytest.skip(f"{set_name}: no frame identified, nothing to compare (test_identified_frames_and_boresight fails)")
    print(f"{set_name}: {checked} frames checked; excused (frame, x, y, our hip, \", astrometry.net's): {excused}")


def test_wcs_output_agrees_with_astrometry_net(identified):
    """`identify --wcs DIR/` writes one TAN WCS per identified science_cam frame that maps astrometry.net's
    matched field stars onto their index stars (median within 10") and the centre within 0.5' of its solution.

    Not compared everywhere: astrometry.net's SIP polynomials (fitted to 6-15 stars) wander by up to
    2' in star-less corners, where neither solution is constrained.
    """
    folder = REAL / SETS["science_cam"][0]
    ok = [d for d in identified["science_cam"] if d["status"] == "identified"]
    if not ok:
        pytest.skip("no science_cam frame identified")
    for d in ok:
        stem = Path(d["image"]).stem
        ours = read_wcs(identified["_wcs_dir"] / f"{stem}.wcs")
        ref = read_wcs(folder / f"{stem}.wcs")
        corr = read_corr(folder / f"{stem}.corr")
        a, b = wcs_pixel_to_vectors(ours, corr.xy), corr.index_vectors
        sep = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))) * 3600
        assert np.median(sep) < 10.0, (
            f"{stem}: our WCS puts astrometry.net's stars {np.median(sep):.1f}\" (median) from their index stars"
        )
        centre = _angle_arcmin(wcs_pointing(ours)["R_cam_icrs"][2], wcs_pointing(ref)["R_cam_icrs"][2])
        assert centre < 0.5, f"{stem}: WCS centre {centre:.2f}' from astrometry.net's"


# ---- calibration ----------------------------------------------------------------
def test_esa_calibrate_fov(nominal_cameras, tmp_path):
    out = tmp_path / "esa_calibrated.cameramodel"
    report_path = tmp_path / "report.json"
    rc, text = _run_cli(
        [
            "calibrate",
            REAL / "esa_tetra3",
            "--camera",
            nominal_cameras["esa_tetra3"],
            "-o",
            out,
            "--report",
            report_path,
        ]
    )
    report = json.loads(report_path.read_text())
    assert out.is_file(), f"no calibrated camera written (exit {rc}):\n{text}\n{report.get('error')}"
    cam = Camera.read(out)
    fov = cam.fov_deg()["horizontal"]
    assert abs(fov - 11.42) < 0.03, f"calibrated horizontal FOV {fov:.4f} deg, expected 11.42 ± 0.03\n{text}"
    params = report["calibration"]["parameters"]
    for k in ("cx_px", "cy_px"):
        sig = params[k]["sigma"]
        assert sig is not None and 0 < sig < 20, f"{k} sigma {sig}"
    assert f"cx = {cam.cx_px:8.3f} ±" in text and "cy =" in text  # the summary reports the principal point ± 1σ
