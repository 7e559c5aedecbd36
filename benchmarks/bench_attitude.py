"""Attitude accuracy and honesty of the stated σ on rendered frames (issue 14).

Frames of the paper's scenes (``paper/test1`` nominal, ``paper/test3`` +2 % f, ``paper/test7``
+2 % f and the optical axis moved (10.24, −10.24) px) are rendered at seeded random attitudes,
centroided (:func:`startrack.centroid.extract_centroids`) and identified with the nominal camera
and the default options, as ``startrack identify`` does (:meth:`Solver.identify_centroids` with the
centroider's per-star σ). Per frame, against the truth:

- the boresight error of the answer;
- the Cramér–Rao bound of the identified true stars with f, cx, cy free (the issue's bound),
  once with the centroider's σ (``bound``, what ``startrack evaluate`` uses) and once with the
  centroid scatter measured against the truth in that frame (``bound_meas``: the same stars'
  RMS error per axis), and with the camera known;
- the boresight error over the answer's own 1σ (``err/σ``, from ``attitude.covariance_arcsec2``);
- the centroid errors against the truth over the centroider's σ (``z``: RMS of
  ``(x - x_true) / σ`` per axis should be 1 when that σ is right);
- whether the principal point was freed.

Printed: one table per scene with the median and 99th percentile of each ratio; for an honest σ
the median of err/σ is about 0.83 (the boresight error is 2-D: err² / σ² ~ χ²₂ / 2) and the 99th
percentile about 2.15. Error / bound may fall below 1 when the principal point is held at its
true value (Tests 1, 3).

``--level vectors``: the paper's vector-level frames (Eq. 2–3, the scene's σ, as ``startrack
evaluate``) instead; there the centroid σ is known, so ``bound_meas`` is ``bound``.

Usage: .venv/bin/python benchmarks/run.py attitude
       .venv/bin/python benchmarks/bench_attitude.py [--frames N] [--seed S] [--tests 1,3,7] [--level vectors]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.calibrate.covariance import attitude_bound, boresight_bound_arcsec
from startrack.centroid import extract_centroids
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.render import Renderer
from startrack.scene import load_scene

MATCH_PX = 1.5


def _truth_match(x, y, hip, truth):
    """Indices of identified centroids that are true stars, and the truth pixel of each (each star once)."""
    from scipy.spatial import cKDTree

    stars = truth["stars"]
    tx = np.array([[s["x"], s["y"]] for s in stars], float)
    ids = np.flatnonzero(hip >= 0)
    d, j = cKDTree(tx).query(np.column_stack([x[ids], y[ids]]), k=1)
    near = d <= MATCH_PX
    ids, j = ids[near], j[near]
    _, first = np.unique(j, return_index=True)
    return ids[first], tx[j[first]]


def _bound(actual, R_true, r_true, sig, **kw) -> float:
    return boresight_bound_arcsec(attitude_bound(actual, R_true, r_true, sig, **kw))


def run_frame(scene, renderer, solver, rng) -> dict | None:
    """One frame's record (None when it was not identified)."""
    R_true = random_attitudes(rng, 1)[0]
    frame = renderer.render(R_true, rng)
    cents = extract_centroids(frame.image)
    res = solver.identify_centroids(cents.x, cents.y, cents.flux, sigma_px=cents.sigma_px)
    sig_all = np.asarray(cents.sigma_px, float)[np.argsort(-np.asarray(cents.flux, float), kind="stable")]
    ident = res.identification
    if not res.ok:
        return None
    ids, tq = _truth_match(res.x_px, res.y_px, ident.hip, frame.truth)
    if ids.size < 3:
        return None
    actual = scene.actual_camera()
    r_true = actual.unproject(tq) @ R_true  # camera → ICRS
    d = np.column_stack([res.x_px[ids], res.y_px[ids]]) - tq
    sig = sig_all[ids]
    meas = float(np.sqrt(np.mean(d**2)))
    err = float(angle_between_rad(ident.R_cam_icrs[2], R_true[2]) * ARCSEC_PER_RAD)
    C = np.asarray(ident.attitude_covariance_arcsec2, float)
    sigma = float(np.sqrt(C[0, 0] + C[1, 1]))
    b = _bound(actual, R_true, r_true, sig)
    bm = _bound(actual, R_true, r_true, meas)
    bk = _bound(actual, R_true, r_true, meas, fit_focal=False, fit_principal_point=False)
    fit = ident.camera_fit
    return {
        "err": err,
        "sigma": sigma,
        "bound": b,
        "bound_meas": bm,
        "bound_known": bk,
        "n": int(ids.size),
        "n_id": int(np.count_nonzero(ident.hip >= 0)),
        "pp": bool(fit is not None and fit.principal_point_fitted),
        "z": float(np.sqrt(np.mean((d / sig[:, None]) ** 2))),
        "meas_px": meas,
        "sig_px": float(np.median(sig)),
        "wrong": int(np.count_nonzero(ident.hip >= 0) - ids.size),
    }


def run_vector_frame(scene, solver, rng) -> dict | None:
    """One vector-level frame (the paper's Eq. 2–3, as ``startrack evaluate``): its record, or None."""
    from startrack.calibrate.synthetic import sigma_px_per_axis
    from startrack.render.vectors import observe_scene_vectors

    R_true = random_attitudes(rng, 1)[0]
    actual = scene.actual_camera()
    obs = observe_scene_vectors(scene, R_true, rng, catalog=solver.catalog, nominal=solver.camera, actual=actual)
    n = min(len(obs), solver.config.max_stars)
    ident = solver.identify_vectors(obs.vectors_cam[:n])
    if not ident.ok:
        return None
    true = (ident.hip >= 0) & (ident.hip == obs.hip[:n])
    if np.count_nonzero(true) < 3:
        return None
    r_true = solver.catalog.vectors_icrs[obs.catalog_rows[:n][true]]
    sig = sigma_px_per_axis(float(scene.centroid_noise.sigma_arcsec), actual)
    err = float(angle_between_rad(ident.R_cam_icrs[2], R_true[2]) * ARCSEC_PER_RAD)
    C = np.asarray(ident.attitude_covariance_arcsec2, float)
    b = _bound(actual, R_true, r_true, sig)
    fit = ident.camera_fit
    return {
        "err": err,
        "sigma": float(np.sqrt(C[0, 0] + C[1, 1])),
        "bound": b,
        "bound_meas": b,
        "bound_known": _bound(actual, R_true, r_true, sig, fit_focal=False, fit_principal_point=False),
        "n": int(np.count_nonzero(true)),
        "n_id": int(np.count_nonzero(ident.hip >= 0)),
        "pp": bool(fit is not None and fit.principal_point_fitted),
        "z": 1.0,
        "meas_px": sig,
        "sig_px": sig,
        "wrong": int(np.count_nonzero(ident.hip >= 0) - np.count_nonzero(true)),
    }


def _q(a, p):
    a = np.asarray(a, float)
    return float(np.percentile(a, p)) if a.size else float("nan")


def summarise(name: str, recs: list[dict], n_frames: int) -> list[str]:
    """Table rows of one scene."""
    if not recs:
        return [f"| {name} | 0/{n_frames} | " + " | ".join(["—"] * 11) + " |"]
    col = {k: np.array([r[k] for r in recs], float) for k in recs[0]}
    eb, ebm, ebk, es = (col["err"] / col[k] for k in ("bound", "bound_meas", "bound_known", "sigma"))
    return [
        f"| {name} | {len(recs)}/{n_frames} | {np.median(col['err']):.2f} | {_q(col['err'], 99):.1f} "
        f"| {np.median(eb):.2f} | {_q(eb, 99):.2f} | {np.median(ebm):.2f} | {_q(ebm, 99):.2f} "
        f"| {np.median(ebk):.2f} | {np.median(es):.2f} | {_q(es, 99):.2f} "
        f"| {np.mean(col['pp']) * 100:.0f} | {np.median(col['z']):.2f} ({np.median(col['sig_px']):.4f} / "
        f"{np.median(col['meas_px']):.4f}) |"
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tests", default="1,3,7")
    ap.add_argument("--level", choices=("images", "vectors"), default="images")
    ap.add_argument("--verbose", action="store_true", help="print every frame's record")
    args = ap.parse_args(argv)
    head = (
        "| scene | identified | err ″ median | err ″ p99 | err/bound median | err/bound p99 "
        "| err/bound_meas median | err/bound_meas p99 | err/known-camera bound_meas median "
        "| err/σ median | err/σ p99 | pp freed % | centroid z (σ px / measured px) |"
    )
    lines = [head, "|" + "---|" * 13]
    t0 = time.perf_counter()
    for t in args.tests.split(","):
        scene = load_scene(f"paper/test{t}")
        epoch = float(scene.catalog.epoch_jyear)
        if args.level == "images":  # as `startrack identify` with the defaults
            solver = Solver(scene.nominal_camera(), SolverConfig(epoch_jyear=epoch))
            renderer = Renderer(scene)
        else:  # as `startrack evaluate`: the scene's σ and catalogue
            cfg = SolverConfig(
                sigma_arcsec=float(scene.assumed_sigma_arcsec),
                mag_limit=float(scene.catalog.mag_limit),
                epoch_jyear=epoch,
                time_budget_ms=None,
            )
            solver = Solver(scene.nominal_camera(), cfg)
        rng = np.random.default_rng([args.seed, int(t)])
        recs = []
        for k in range(args.frames):
            if args.level == "images":
                rec = run_frame(scene, renderer, solver, rng)
            else:
                rec = run_vector_frame(scene, solver, rng)
            if rec is not None:
                recs.append(rec)
                if args.verbose:
                    print(t, k, {a: (round(b, 4) if isinstance(b, float) else b) for a, b in rec.items()}, flush=True)
        lines += summarise(f"test{t}", recs, args.frames)
    print("\n".join(lines))
    print(f"\n{time.perf_counter() - t0:.0f} s; err/σ of an honest σ: median ≈ 0.83, p99 ≈ 2.15")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
