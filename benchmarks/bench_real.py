"""Real frames (../shared/real): startrack beside cedar-solve and tetra3rs on the same frames in the same run.

Per frame: our centroid and identify times, status and boresight error
against the reference (astrometry.net's ``.wcs`` at the image centre for the
openstartracker sets, cedar-solve's README solution for esa_tetra3) and the
horizontal FOV of our WCS (a TAN fitted to the identified stars); our
identifications checked against astrometry.net's ``.corr`` matches; then
cedar-solve (``tetra3.Tetra3().solve_from_image``, its default 10–30°
database) and tetra3rs (``extract_centroids`` + ``solve_from_centroids``
with a Gaia 4–40° database, cached on disk) on the same frames. Per set, the
lens model ``startrack calibrate --model auto`` chooses from our identified frames
(the comparison table, its parameters ± 1σ), and identify's pointing with that
camera against the references, beside the nominal camera's (Pyramid and the
default method, :func:`startrack.app.reidentify.compare_reidentification`).

Every tool gets the set's nominal camera only: the datasheet/plate-scale FOV
as ``fov_estimate`` (cedar-solve, tetra3rs) or the ``startrack camera`` model
(ours). Our databases are built before timing (setup column); per-frame times
are steady state. OpenCV and tetra3rs run on one thread.

Usage: .venv/bin/python benchmarks/run.py real
       .venv/bin/python benchmarks/bench_real.py [--data DIR] [--sets esa_tetra3 feb16] [--no-peers]
                                                 [--markdown docs/real-data.md]
The data folder defaults to $STARTRACK_REAL_DATA, then ../shared/real beside the repository.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import io
import os
import platform
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# cedar-solve's blob-area limit is raised for feb16 (trailed ~8x14 px stars), as the data README did
CEDAR_KWARGS = {"feb16": {"max_area": 400}}
TETRA3RS_FOV_DEG = (4.0, 40.0)
# granasat_dmk (not among tests/test_real_data.py's SETS): folder, `startrack camera` arguments, frames,
# frames that must identify (14/15 with the nominal camera when issue 15 was filed), tolerance (′) of the
# image-centre pointing against the references
GRANASAT = ("granasat_dmk", ["--fov-deg", "27.5", "--size", "1280x960"], 15, 14, 3.0)
# cedar-solve's solutions of granasat_dmk (the data README): RA, Dec, roll, FOV (deg); astrometry.net's
# NAME.wcs.fits is the reference where it exists (3 frames), cedar-solve's answer (a peer's) elsewhere
GRANASAT_CEDAR = {
    "polar_05sec": (11.410, 88.798, 132.17, 27.092),
    "polar_30sec": (11.413, 88.755, 132.34, 27.104),
    "vega_05sec": (276.201, 41.561, 279.63, 27.094),
    "andromeda_05sec": (15.508, 36.115, 73.77, 27.050),
    "pleiades_05sec": (52.301, 24.209, 56.08, 27.087),
    "pleiades_8sec": (52.441, 24.225, 56.10, 27.096),
    "cygnus_02sec": (295.766, 49.782, 235.32, 27.083),
    "cassiopeia_01sec_gainmax": (16.526, 58.663, 92.66, 27.079),
    "sagittarius_10sec_gainmax": (291.683, -6.010, 331.80, 27.096),
    "sagittarius_02sec_gainmax": (291.427, -6.007, 331.80, 27.085),
    "sagittarius2_10sec_gain700": (283.947, -0.896, 322.88, 27.088),
    "sagittarius2_10sec_gain870": (284.127, -0.889, 322.89, 27.093),
    "sagittarius2_10sec_gainmax": (283.770, -0.889, 322.83, 27.075),
    "test01": (24.734, 9.713, 53.59, 27.107),
    "IMG_007985": (81.526, -9.224, 20.02, 27.195),
}


def _refs():
    """The reference tables and set definitions of tests/test_real_data.py (one source of truth)."""
    spec = importlib.util.spec_from_file_location("_test_real_data", ROOT / "tests" / "test_real_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _data_dir(arg):
    for cand in (arg, os.environ.get("STARTRACK_REAL_DATA"), ROOT.parent / "shared" / "real"):
        if cand and Path(cand).is_dir():
            return Path(cand).resolve()
    return None


def _angle_arcmin(a, b) -> float:
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))) * 60.0)


def _vec(ra_deg, dec_deg):
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    return np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def _nominal_camera(cam_args, folder):
    from startrack.cli import main as cli

    path = Path(folder) / "nominal.cameramodel"
    with redirect_stdout(io.StringIO()):
        rc = cli(["camera", *cam_args, "-o", str(path)])
    if rc != 0:
        raise RuntimeError(f"startrack camera {' '.join(cam_args)} failed")
    return path


def _sets(refs) -> dict:
    """The sets of tests/test_real_data.py and granasat_dmk."""
    return {**refs.SETS, "granasat_dmk": GRANASAT}


def _set_images(refs, set_name, folder):
    if set_name == "granasat_dmk":
        return sorted(folder.glob("*.jpg"))
    return refs._images(folder)


def _granasat_wcs(image):
    return image.with_name(image.stem + ".wcs.fits")


def reference_source(set_name, image) -> str:
    """Whose solution the frame's reference is: ``astrometry.net`` or ``cedar-solve``."""
    if set_name == "esa_tetra3" or (set_name == "granasat_dmk" and not _granasat_wcs(image).is_file()):
        return "cedar-solve"
    return "astrometry.net"


def reference_boresight(refs, set_name, image):
    """ICRS unit vector of the frame's reference at the image centre."""
    if set_name != "granasat_dmk":
        return refs.reference_boresight(set_name, image)
    if _granasat_wcs(image).is_file():
        from startrack.wcs import read_wcs, wcs_pointing

        return wcs_pointing(read_wcs(_granasat_wcs(image)))["R_cam_icrs"][2]
    ra, dec = GRANASAT_CEDAR[image.stem][:2]
    return _vec(ra, dec)


def _reference_fov(refs, set_name, image):
    from startrack.wcs import read_wcs, wcs_pointing

    if set_name == "esa_tetra3":
        key = next(k for k in refs.CEDAR if f"_{k}_" in image.name)
        return refs.CEDAR[key][3]
    if set_name == "granasat_dmk":
        wcs = _granasat_wcs(image)
        return wcs_pointing(read_wcs(wcs))["fov_deg"] if wcs.is_file() else GRANASAT_CEDAR[image.stem][3]
    return wcs_pointing(read_wcs(image.with_suffix(".wcs")))["fov_deg"]


# ---- startrack ----------------------------------------------------------------
def run_ours(refs, set_name, images, cam_path):
    from startrack.app.solver import Solver
    from startrack.calibrate import FrameMatches
    from startrack.camera import Camera
    from startrack.wcs import frame_wcs, image_center_vector, wcs_pointing

    cam = Camera.read(cam_path)
    t0 = time.perf_counter()
    solver = Solver(cam)
    _ = (solver.pyramid_db, solver.nd_db)  # build (or load) both databases before timing frames
    setup_s = time.perf_counter() - t0
    solver.identify_image(images[0])  # warm-up (numba JIT, caches): frame times are steady state
    rows, matches, results = [], [], []
    for img in images:
        t0 = time.perf_counter()
        res = solver.identify_image(img, name=img.name)
        wall = (time.perf_counter() - t0) * 1e3
        results.append(res)
        t = res.timings_ms
        row = {
            "frame": img.stem,
            "ok": res.ok,
            "centroid_ms": t.get("centroid", np.nan),
            "identify_ms": t.get("identify", np.nan),
            "wall_ms": wall,
            "n_centroids": int(res.x_px.size),
            "method": res.identification.method,
            "n_id": 0,
            "err_arcmin": np.nan,
            "fov_deg": np.nan,
            "ref_fov_deg": _reference_fov(refs, set_name, img),
            "corr": "",
            "reason": "" if res.ok else res.identification.reason,
        }
        if res.ok:
            ident = res.identification
            row["n_id"] = ident.n_identified
            # the pointing of the image centre (what the references give), not the fitted optical axis
            centre = image_center_vector(ident.R_cam_icrs, res.solved_camera)
            row["err_arcmin"] = _angle_arcmin(centre, reference_boresight(refs, set_name, img))
            row["axis_err_arcmin"] = _angle_arcmin(ident.R_cam_icrs[2], reference_boresight(refs, set_name, img))
            try:
                row["fov_deg"] = wcs_pointing(frame_wcs(res))["fov_deg"]
            except ValueError:
                pass
            if img.with_suffix(".corr").is_file():
                c = refs.corr_check(res.x_px, res.y_px, ident.hip, img)
                row["corr"] = (
                    f"{c['compared'] - len(c['wrong'])}/{c['compared']}"
                    + (f" ({len(c['proper_motion'])} pm)" if c["proper_motion"] else "")
                    + (f" ({len(c['excused'])} excused)" if c["excused"] else "")
                )
                row["corr_wrong"] = c["wrong"]
            if ident.n_identified >= 4:
                px, r, hip = res.matched()
                matches.append(FrameMatches(name=img.name, px=px, r_icrs=r, R_init=ident.R_cam_icrs, hip=hip))
        rows.append(row)
    return {
        "setup_s": setup_s,
        "rows": rows,
        "results": results,
        "images": images,
        "solver": solver,
        "matches": matches,
        "camera": cam,
        "mag_limit": solver.mag_limit,
        "sigma_arcsec": solver.sigma_arcsec,
    }


def calibrate_set(ours, refs, set_name):
    """``calibrate --model auto`` on our identified frames (its default options), then identify again.

    The lens-model comparison, the chosen camera's parameters ± 1σ (priors, warnings, the residual
    map's verdict), and per frame the image-centre pointing of identify with the nominal and with the
    calibrated camera against the reference.
    """
    from startrack.app.reidentify import compare_reidentification
    from startrack.calibrate import CalibrationError
    from startrack.calibrate.selection import residual_map, select_model
    from startrack.wcs import image_center_vector

    if len(ours["matches"]) < 2:
        return {"error": f"{len(ours['matches'])} identified frame(s): not enough to calibrate"}
    t0 = time.perf_counter()
    try:
        sel = select_model(ours["matches"], ours["camera"], priors_when_weak=True)
    except CalibrationError as exc:
        return {"error": str(exc)}
    fit_ms = (time.perf_counter() - t0) * 1e3
    cal = sel.result
    rmap = residual_map(ours["matches"], cal)
    check = compare_reidentification(ours["solver"], cal.camera, ours["results"])
    frames = []
    for img, before, after in zip(ours["images"], ours["results"], check.results[("calibrated", check.default_method)]):
        ref = reference_boresight(refs, set_name, img)
        row = {"frame": img.stem, "source": reference_source(set_name, img)}
        for key, res in (("nominal", before), ("calibrated", after)):
            ok = res.ok
            ident = res.identification
            row[key] = {
                "ok": ok,
                "method": ident.method if ok else "",
                "stars": ident.n_identified if ok else 0,
                "err_arcmin": _angle_arcmin(image_center_vector(ident.R_cam_icrs, res.solved_camera), ref)
                if ok
                else np.nan,
                "residual_arcsec": float(ident.residual_rms_arcsec) if ok else np.nan,
            }
        frames.append(row)
    return {
        "selection": sel,
        "cal": cal,
        "residual_map": rmap,
        "check": check,
        "frames": frames,
        "time_ms": fit_ms,
        "nominal": ours["camera"],
    }


def _parameter_lines(cal) -> list[str]:
    """The chosen camera's fitted terms ± 1σ (px for f, cx, cy), priors marked."""
    cells = []
    for name in cal.param_names:
        v, sig = cal.estimate[name], cal.sigma[name]
        prior = " (prior)" if name in cal.priors else ""
        fmt = ".2f" if name in ("f", "fx", "fy", "cx", "cy") else ".3g"
        unit = " px" if name in ("f", "fx", "fy", "cx", "cy") else ""
        cells.append(f"{name} = {format(v, fmt)} ± {format(sig, '.2g')}{unit}{prior}")
    return ["- " + ", ".join(cells)]


def _calibration_summary_row(name, c) -> str:
    if "error" in c:
        return f"| {name} | not calibrated: {c['error']} | | | | | | | | |"
    sel, cal, check, nominal = c["selection"], c["cal"], c["check"], c["nominal"]
    est, sig = cal.estimate, cal.sigma
    focal = (
        f"{est['f']:.2f} ± {sig['f']:.2g}"
        if "f" in est
        else f"{est['fx']:.2f} ± {sig['fx']:.2g}, {est['fy']:.2f} ± {sig['fy']:.2g}"
    )
    cam = cal.camera
    pp = (
        f"{cam.cx_px - nominal.cx_px:+.1f} ± {sig.get('cx', 0):.2g}, "
        f"{cam.cy_px - nominal.cy_px:+.1f} ± {sig.get('cy', 0):.2g}"
    )
    if any(n in cal.priors for n in ("cx", "cy")):
        pp += " (prior)"
    n = check.n_frames

    def errs(key):
        e = [r[key]["err_arcmin"] for r in c["frames"] if r[key]["ok"]]
        return (np.median(e), np.max(e)) if e else (np.nan, np.nan)

    (m0, w0), (m1, w1) = errs("nominal"), errs("calibrated")
    d = check.default_method
    return (
        f"| {name} | {sel.chosen}{' fx,fy' if sel.chosen_fxfy else ''} | {focal} | {pp} | {cal.rms_after_px:.3f} | "
        f"{check.identified('nominal', 'pyramid')}/{n} → {check.identified('calibrated', 'pyramid')}/{n} | "
        f"{check.identified('nominal', d)}/{n} → {check.identified('calibrated', d)}/{n} | "
        f"{_f(m0, '.2f')} → {_f(m1, '.2f')} | {_f(w0, '.2f')} → {_f(w1, '.2f')} | "
        f"{'yes: ' + '; '.join(check.reasons) if check.worse else 'no'} |"
    )


def calibration_markdown(c) -> list[str]:
    """The per-set section on the lens model auto chose and identify with it."""
    out = ["", "`startrack calibrate --model auto` on our identified frames (default options):", ""]
    if "error" in c:
        return out + [f"- not calibrated: {c['error']}"]
    sel, cal, check, nominal = c["selection"], c["cal"], c["check"], c["nominal"]
    out += ["    " + line for line in sel.table_lines()]
    out += [
        "",
        f"Chosen: **{sel.chosen}{' with fx, fy' if sel.chosen_fxfy else ''}** ({sel.criterion}, "
        f"k-fold by {sel.cv}, {sel.folds} folds; {c['time_ms'] / 1e3:.1f} s):",
        "",
    ]
    out += _parameter_lines(cal)
    cam = cal.camera
    out.append(
        f"- horizontal FOV {cam.fov_deg()['horizontal']:.4f}° (nominal {nominal.fov_deg()['horizontal']:.4f}°); "
        f"principal point {cam.cx_px - nominal.cx_px:+.1f}, {cam.cy_px - nominal.cy_px:+.1f} px from the "
        f"image centre; RMS {cal.rms_after_px:.3f} px ({cal.rms_after_px * cam.pixel_scale_arcsec():.2f}″), "
        f"{cal.n_frames_used} frames, {cal.n_stars_used} stars, {cal.n_stars_rejected} rejected; "
        f"determined: {cal.determined}"
    )
    out += [f"- note: {n}" for n in sel.notes]
    out += [f"- warning: {w}" for w in cal.warnings]
    out.append(f"- {c['residual_map'].message()}")
    out += [f"- {line}" for line in check.summary_lines()]
    out.append(f"- {'worse than the nominal camera: ' + '; '.join(check.reasons) if check.worse else 'not worse'}")
    out += [
        "",
        "| frame | reference | nominal: method | stars | err ′ | residual ″ | calibrated: method | stars | err ′ "
        "| residual ″ |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    names = _short_names([r["frame"] for r in c["frames"]]) if len(c["frames"]) > 1 else [c["frames"][0]["frame"]]
    for name, r in zip(names, c["frames"]):
        cells = []
        for key in ("nominal", "calibrated"):
            e = r[key]
            cells += (
                [e["method"], str(e["stars"]), _f(e["err_arcmin"], ".2f"), _f(e["residual_arcsec"], ".1f")]
                if e["ok"]
                else ["no", "–", "–", "–"]
            )
        out.append(f"| {name} | {r['source']} | " + " | ".join(cells) + " |")
    return out


# ---- peers (startrack.app.peers: the adapters and the one definition of a peer's success) ----------
def cedar_solver():
    """(cedar-solve's solver or None, why not)."""
    from startrack.app.peers import cedar_solver as load

    try:
        return load(), ""
    except ImportError:
        return None, "cedar-solve (tetra3) not installed"
    except Exception as exc:  # noqa: BLE001 - a peer's problem must not stop our benchmark
        return None, f"cedar-solve failed to load its database: {type(exc).__name__}: {exc}"


def run_cedar(t3, refs, set_name, images, fov_deg):
    from startrack.app.peers import cedar_solve_image
    from startrack.imageio import read_image

    rows = []
    for i, img in enumerate([images[0], *images]):  # the first pass is a warm-up, not reported
        sol = cedar_solve_image(t3, read_image(img), fov_estimate_deg=fov_deg, **CEDAR_KWARGS.get(set_name, {}))
        if i == 0:
            continue
        rows.append(
            {
                "ok": sol.ok,
                "wall_ms": sol.wall_ms,
                "extract_ms": sol.extract_ms,
                "solve_ms": sol.solve_ms,
                "err_arcmin": _angle_arcmin(_vec(sol.ra_deg, sol.dec_deg), reference_boresight(refs, set_name, img))
                if sol.ok
                else np.nan,
                "fov_deg": sol.fov_deg if sol.ok else np.nan,
                "matches": sol.n_matches,
                "status": sol.error or sol.status,
            }
        )
    return rows


def tetra3rs_database():
    """(tetra3rs's database for TETRA3RS_FOV_DEG or None, why not, seconds to load or build it)."""
    from startrack.app.peers import tetra3rs_database as load

    t0 = time.perf_counter()
    try:
        db = load(*TETRA3RS_FOV_DEG)
    except ImportError:
        return None, "tetra3rs not installed", 0.0
    except Exception as exc:  # noqa: BLE001
        return None, f"tetra3rs database failed: {type(exc).__name__}: {exc}", 0.0
    return db, "", time.perf_counter() - t0


def _tetra3rs_row(sol, refs, set_name, img, extract_ms=None):
    ok = sol.ok
    return {
        "ok": ok,
        "wall_ms": sol.wall_ms + (extract_ms or 0.0),
        "extract_ms": sol.extract_ms if extract_ms is None else extract_ms,
        "solve_ms": sol.solve_ms,
        "err_arcmin": _angle_arcmin(_vec(sol.ra_deg, sol.dec_deg), reference_boresight(refs, set_name, img))
        if ok
        else np.nan,
        "fov_deg": sol.fov_deg if ok else np.nan,
        "matches": sol.n_matches,
        "status": sol.error or sol.status,
    }


def run_tetra3rs(db, refs, set_name, images, fov_deg):
    """tetra3rs per frame: its own centroids (``own``) and, to separate extraction from identification,
    startrack's centroids (``ours``, with their flux as brightness)."""
    from startrack.app.peers import tetra3rs_solve_centroids, tetra3rs_solve_image
    from startrack.centroid import extract_centroids
    from startrack.imageio import read_image

    rows = []
    for i, img in enumerate([images[0], *images]):  # the first pass is a warm-up, not reported
        im = np.ascontiguousarray(read_image(img), dtype=np.float32)
        h, w = im.shape
        own = tetra3rs_solve_image(db, im, fov_deg, 0.1 * fov_deg, threads=1)
        t0 = time.perf_counter()
        c = extract_centroids(im)
        extract_ms = (time.perf_counter() - t0) * 1e3
        ours = tetra3rs_solve_centroids(db, c.x, c.y, w, h, fov_deg, 0.1 * fov_deg, flux=c.flux)
        row = _tetra3rs_row(own, refs, set_name, img)
        row.update({f"ours_{k}": v for k, v in _tetra3rs_row(ours, refs, set_name, img, extract_ms).items()})
        if i > 0:
            rows.append(row)
    return rows


# ---- report -----------------------------------------------------------------------
def _f(x, fmt):
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


def _peer_cells(r):
    if r is None:
        return "n/a", "–", "–"
    return ("yes" if r["ok"] else "no"), _f(r["err_arcmin"], ".2f"), _f(r["wall_ms"], ".0f")


def _short_names(stems):
    """Frame names without the set's common ``prefix_`` and ``_suffix`` (the ESA date and ``_Try1``)."""
    import os.path

    pre = os.path.commonprefix(stems)
    pre = pre[: pre.rfind("_") + 1] if "_" in pre else ""
    suf = os.path.commonprefix([t[::-1] for t in stems])[::-1]
    suf = suf[suf.find("_") :] if "_" in suf else ""
    return [t[len(pre) : len(t) - len(suf)] or t for t in stems]


def set_markdown(set_name, folder, cam_args, ours, cal, cedar, t3rs, tol, need):
    rows = ours["rows"]
    names = _short_names([r["frame"] for r in rows]) if len(rows) > 1 else [r["frame"] for r in rows]
    n_ok = sum(r["ok"] for r in rows)
    out = [
        f"### {set_name} (`{folder}`)",
        "",
        f"Nominal camera: `startrack camera {' '.join(cam_args)}` → f = {ours['camera'].focal_length_px:.1f} px, "
        f"horizontal FOV {ours['camera'].fov_deg()['horizontal']:.3f}°. Defaults: magnitude limit "
        f"{ours['mag_limit']:.2f}, σ = {ours['sigma_arcsec']:.1f}″. Database setup {ours['setup_s']:.1f} s.",
        "",
        f"startrack identifies **{n_ok}/{len(rows)}** (target ≥ {need}, boresight within {tol}′); "
        f"cedar-solve {'–' if cedar is None else sum(r['ok'] for r in cedar)}/{len(rows)}, "
        f"tetra3rs {'–' if t3rs is None else sum(r['ok'] for r in t3rs)}/{len(rows)} "
        f"({'–' if t3rs is None else sum(r['ours_ok'] for r in t3rs)}/{len(rows)} on our centroids).",
        "",
        "| frame | centroids | ours | method | stars | err ′ | axis ′ | FOV ° (ref) | .corr agree | centroid ms | "
        "identify ms | cedar | err ′ | ms | tetra3rs | err ′ | ms | tetra3rs on our centroids | err ′ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(rows):
        c = _peer_cells(cedar[i] if cedar else None)
        t = _peer_cells(t3rs[i] if t3rs else None)
        to = _peer_cells(
            {"ok": t3rs[i]["ours_ok"], "err_arcmin": t3rs[i]["ours_err_arcmin"], "wall_ms": t3rs[i]["ours_wall_ms"]}
            if t3rs
            else None
        )
        out.append(
            f"| {names[i]} | {r['n_centroids']} | {'yes' if r['ok'] else 'no'} | "
            f"{r['method'] if r['ok'] else '–'} | {r['n_id'] or '–'} | {_f(r['err_arcmin'], '.2f')} | "
            f"{_f(r.get('axis_err_arcmin', np.nan), '.2f')} | "
            f"{_f(r['fov_deg'], '.3f')} ({r['ref_fov_deg']:.3f}) | {r['corr'] or '–'} | "
            f"{r['centroid_ms']:.0f} | {r['identify_ms']:.0f} | {c[0]} | {c[1]} | {c[2]} | "
            f"{t[0]} | {t[1]} | {t[2]} | {to[0]} | {to[1]} |"
        )
    fails = [r for r in rows if not r["ok"]]
    if fails:
        out += ["", "Failures (startrack's reason):", ""]
        out += [f"- {r['frame']}: {r['reason']}" for r in fails]
    out += calibration_markdown(cal)
    return out


def _git_rev():
    try:
        rev = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return rev + (" (with uncommitted changes)" if dirty else "")
    except Exception:  # noqa: BLE001
        return "unknown"


def _versions():
    import importlib.metadata as md

    out = []
    for pkg in ("cedar-solve", "tetra3rs", "astropy"):
        try:
            out.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            out.append(f"{pkg} not installed")
    return ", ".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="the real-data folder (default $STARTRACK_REAL_DATA or ../shared/real)")
    ap.add_argument("--sets", nargs="*", help="sets to run (default all)")
    ap.add_argument("--no-peers", action="store_true", help="skip cedar-solve and tetra3rs")
    ap.add_argument("--markdown", metavar="FILE.md", help="also write the report (docs/real-data.md)")
    args = ap.parse_args([] if argv is None else argv)
    data = _data_dir(args.data)
    if data is None:
        print("real frames not found: set STARTRACK_REAL_DATA or --data (../shared/real); skipped")
        return 0
    try:
        refs = _refs()
    except Exception as exc:  # noqa: BLE001 - e.g. astropy missing (pytest.importorskip)
        print(f"cannot load the references (tests/test_real_data.py): {type(exc).__name__}: {exc}; skipped")
        return 0
    import cv2

    cv2.setNumThreads(1)
    sets = _sets(refs)
    names = args.sets or list(sets)
    unknown = [n for n in names if n not in sets]
    if unknown:
        raise SystemExit(f"unknown set(s) {unknown}; have {list(sets)}")
    t3, t3_note = (None, "skipped (--no-peers)") if args.no_peers else cedar_solver()
    db, db_note, db_s = (None, "skipped (--no-peers)", 0.0) if args.no_peers else tetra3rs_database()
    md = [
        "# startrack on real star-tracker frames",
        "",
        "<!-- generated by `.venv/bin/python benchmarks/bench_real.py --markdown docs/real-data.md`; "
        "do not edit by hand -->",
        "",
        f"Generated {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC from startrack "
        f"{_git_rev()} on {platform.machine()} ({os.cpu_count()} CPUs, shared), Python "
        f"{platform.python_version()}; {_versions()}.",
        "",
        "Data: `../shared/real` (see its README for sources and licences). References: astrometry.net's `.wcs` "
        "at the image centre (openstartracker sets; granasat_dmk's three `NAME.wcs.fits`), cedar-solve's "
        "published solutions (esa_tetra3, and the other granasat_dmk frames; a peer's answer, no ground "
        "truth). Every tool gets only the set's nominal camera (datasheet or plate scale). `err ′`: error of "
        "the pointing at the image centre in arcminutes (what the references and peers report); `axis ′`: the "
        "same for our optical axis R_cam_icrs[2] (the JSON's ra/dec), which an in-frame camera fit moves off "
        "the centre; `FOV °`: horizontal FOV of our WCS (a TAN fitted to the identified stars) with the "
        "reference's in brackets; `.corr agree`: our identified stars that astrometry.net also matched and that "
        "are the same star / all such stars (same star: within 10″ at J2000, or nearest to the index star "
        "within 60″ when proper motion separates them (`pm`); `excused`: astrometry.net matched the faint "
        "neighbour of a bright star its index lacks; see `corr_check` in tests/test_real_data.py). "
        "Times are per frame on one core, steady state (our "
        "databases are built or loaded before timing; `setup` says how long that took; one warm-up frame per "
        "tool). cedar-solve: "
        "`solve_from_image` with its default database and `fov_estimate` = the nominal FOV"
        + (", `max_area=400` on feb16 (trailed stars)" if CEDAR_KWARGS else "")
        + f"; tetra3rs: `extract_centroids` + `solve_from_centroids` with a Gaia {TETRA3RS_FOV_DEG[0]:g}–"
        f"{TETRA3RS_FOV_DEG[1]:g}° database, `fov_max_error_deg` 10 % of the FOV, on its own centroids and on "
        "ours.",
        "",
    ]
    if t3_note:
        md.append(f"cedar-solve: {t3_note}.")
    if db_note:
        md.append(f"tetra3rs: {db_note}.")
    elif db is not None:
        md.append(f"tetra3rs database loaded/built in {db_s:.1f} s.")
    md.append("")
    summary, cal_summary = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            folder, cam_args, n_frames, need, tol = sets[name]
            images = _set_images(refs, name, data / folder)
            (Path(tmp) / name).mkdir()
            cam_path = _nominal_camera(cam_args, Path(tmp) / name)
            print(f"\n{name}: {len(images)} frames, nominal `startrack camera {' '.join(cam_args)}`", flush=True)
            ours = run_ours(refs, name, images, cam_path)
            cal = calibrate_set(ours, refs, name)
            fov = ours["camera"].fov_deg()["horizontal"]
            cedar = run_cedar(t3, refs, name, images, fov) if t3 is not None else None
            t3rs = run_tetra3rs(db, refs, name, images, fov) if db is not None else None
            lines = set_markdown(name, folder, cam_args, ours, cal, cedar, t3rs, tol, need)
            print("\n".join(lines[2:]), flush=True)
            md += lines + [""]
            rows = ours["rows"]
            worst = np.nanmax([r["err_arcmin"] for r in rows]) if any(r["ok"] for r in rows) else np.nan
            cal_summary.append(_calibration_summary_row(name, cal))
            summary.append(
                f"| {name} | {sum(r['ok'] for r in rows)}/{len(rows)} (≥ {need}) | "
                f"{_f(worst, '.2f')}"
                f" (< {tol}) | {'–' if cedar is None else sum(r['ok'] for r in cedar)}/{len(rows)} | "
                f"{'–' if t3rs is None else sum(r['ok'] for r in t3rs)}/{len(rows)} "
                f"({'–' if t3rs is None else sum(r['ours_ok'] for r in t3rs)}) | "
                f"{np.median([r['centroid_ms'] + r['identify_ms'] for r in rows]):.0f} | "
                f"{'–' if cedar is None else format(np.median([r['wall_ms'] for r in cedar]), '.0f')} | "
                f"{'–' if t3rs is None else format(np.median([r['wall_ms'] for r in t3rs]), '.0f')} |"
            )
    head = [
        "## Summary",
        "",
        "| set | startrack identified | worst err ′ | cedar-solve | tetra3rs (on our centroids) | "
        "ours ms/frame (median) | "
        "cedar ms | tetra3rs ms |",
        "|---|---|---|---|---|---|---|---|",
        *summary,
        "",
        "Lens model chosen by `startrack calibrate --model auto` from our identified frames, and identify "
        "with it (the image-centre pointing error against the references, median and worst over the frames "
        "identified, nominal → calibrated camera; Pyramid alone and the default method, frames identified):",
        "",
        "| set | auto chose | f or fx, fy (px) | principal point − centre (px) | RMS px | Pyramid | default "
        "| median err ′ | worst err ′ | calibrated worse? |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *cal_summary,
        "",
        "## Per frame",
        "",
    ]
    tail = [
        "## Reproduce, and the files",
        "",
        "    startrack camera --focal-mm 35 --pixel-um 6.9 --size 1024x768 -o nominal.cameramodel",
        "    startrack identify ../shared/real/esa_tetra3/*.tiff --camera nominal.cameramodel --json --wcs out/",
        "    startrack calibrate ../shared/real/esa_tetra3 --camera nominal.cameramodel -o calibrated.cameramodel",
        "    startrack camera --fov-deg 27.5 --size 1280x960 -o granasat.cameramodel",
        "    startrack calibrate ../shared/real/granasat_dmk --camera granasat.cameramodel -o granasat_cal.cameramodel",
        "    STARTRACK_REAL_DATA=../shared/real .venv/bin/python -m pytest -q tests/test_real_data.py",
        "    .venv/bin/python benchmarks/bench_real.py --markdown docs/real-data.md   # this page",
        "",
        "`--wcs OUT.wcs` (needs astropy: `pip install 'startrack[fits]'`) writes a FITS TAN header per identified "
        "frame (data-less primary HDU with IMAGEW/IMAGEH, astrometry.net's `.wcs` layout): `OUT.wcs` for one "
        "image, `OUT_<image stem>.wcs` for several, `DIR/<image stem>.wcs` when OUT is a directory. With at "
        "least 8 identified stars the TAN is fitted to them (which absorbs a wrong nominal focal length), "
        "otherwise it is the camera model with the solved attitude (exact for a pinhole camera; TAN-SIP for "
        "a distorted one).",
        "",
        "Pixel conventions: startrack's pixels are 0-based ((0, 0) the centre of the top-left pixel), FITS's "
        "are 1-based. `CRPIX` = principal point + 1. In astrometry.net's `.corr` tables `field_x`, `field_y`, "
        "`index_x`, `index_y` are 1-based: `index_x/y` equal the `.wcs` projection of `index_ra/dec` at origin "
        "1 (to 0.5 px: astrometry.net inverts SIP with its AP/BP polynomials), and `field_x/y − 1` sit on "
        "startrack's centroids (tests/test_real_data.py checks both); `startrack.wcs.read_corr` returns them "
        "0-based. The `.solved` files here are `wcsinfo` text (`KEY=value`), read by "
        "`startrack.wcs.read_solved`. Roll from a `.wcs` (`startrack.wcs.wcs_pointing`) uses the local image "
        "axes at the centre (SIP terms included), so it differs slightly from the README's values (the test "
        "allows 0.25°).",
        "",
    ]
    k = _intro_end(md)
    text = "\n".join(md[:k] + head + md[k:] + tail) + "\n"
    print("\n" + "\n".join(head[:-3]))
    if args.markdown:
        from startrack.io_util import atomic_write_text

        atomic_write_text(args.markdown, text)
        print(f"\nwrote {args.markdown}")
    return 0


def _intro_end(md):
    """Index of the first per-set section (the summary goes before it)."""
    for i, line in enumerate(md):
        if line.startswith("### "):
            return i
    return len(md)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
