"""One run's records: a flat dict per (level, table, test, run, algorithm[, σ]) at the vector level, the image level
and for each peer.

A record holds the outcome, attitude and boresight errors (arcsec), star counts
(true, identified, correct, wrong), identification time (ms), and the boresight
error against the Cramér–Rao bound of the stars identified and against the
answer's own σ (:mod:`startrack.app.evaluate.bounds`). :func:`run_one` gives every
record of one run; :mod:`startrack.app.evaluate.runs` runs them in chunks over a
process pool or a Dask cluster.
"""

from __future__ import annotations

import math
import time
from functools import partial

import numpy as np

from startrack.app.evaluate import bounds, state
from startrack.app.evaluate.config import PYRAMIDS, EvalConfig, TestCase
from startrack.attitude import random_attitudes, rotation_angle_rad
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad


def run_rng(seed: int, test: int, run: int) -> np.random.Generator:
    """The generator of run ``run`` of test ``test``."""
    return np.random.default_rng([int(seed), int(test), int(run)])


def _jobs(case: TestCase, config: EvalConfig) -> list[tuple]:
    """(algorithm, assumed σ or None, table) of one run: Table 3's algorithms, then Table 4's sweep."""
    jobs = [(a, None, "3") for a in config.algorithms]
    if config.sweep_test == case.number and (case.is_paper or config.sweep_any_scene):
        jobs += [(p, s, "4") for p in PYRAMIDS if p in config.algorithms for s in config.sweep_sigmas_arcsec]
    return jobs


def _angle_arcsec(a, b) -> float:
    """Angle between two vectors (arcsec), exact near 0 (atan2, not arccos)."""
    return float(angle_between_rad(a, b) * ARCSEC_PER_RAD)


def _record(
    level,
    test,
    run,
    algorithm,
    ok,
    R_est,
    R_true,
    n_true,
    n_identified,
    n_correct,
    n_wrong,
    time_ms,
    method="",
    table="3",
    sigma=None,
    extra=None,
    residual_rms_arcsec=None,
) -> dict:
    err = None
    bore = None
    if ok and R_est is not None:
        err = rotation_angle_rad(np.asarray(R_est, float) @ np.asarray(R_true, float).T) * ARCSEC_PER_RAD
        bore = _angle_arcsec(np.asarray(R_est, float)[2], np.asarray(R_true, float)[2])
    rec = {
        "level": level,
        "table": table,
        "test": int(test),
        "run": int(run),
        "algorithm": algorithm,
        "sigma_arcsec": None if sigma is None else float(sigma),
        "ok": bool(ok),
        "method": method,
        "attitude_error_arcsec": err,
        "boresight_error_arcsec": bore,
        "n_true": int(n_true),
        "n_identified": int(n_identified),
        "n_correct": int(n_correct),
        "n_wrong": int(n_wrong),
        "time_ms": float(time_ms),
        "residual_rms_arcsec": (
            float(residual_rms_arcsec)
            if ok and residual_rms_arcsec is not None and math.isfinite(residual_rms_arcsec)
            else None
        ),
    }
    if extra:
        rec.update(extra)
    return rec


def _reason(ident) -> dict:
    """``{"reason": ...}`` of a failed identification (shortened), else ``{}``."""
    return {} if ident.ok or not ident.reason else {"reason": str(ident.reason)[:160]}


def _vector_records(case: TestCase, run: int, config: EvalConfig) -> list[dict]:
    from startrack.calibrate.synthetic import sigma_px_per_axis
    from startrack.render.vectors import observe_scene_vectors

    scene = case.scene
    parts = state.scene_parts(scene)
    rng = run_rng(config.seed, case.number, run)
    R_true = random_attitudes(rng, 1)[0]
    obs = observe_scene_vectors(
        scene, R_true, rng, catalog=parts["catalog"], nominal=parts["nominal"], actual=parts["actual"]
    )
    out = []
    cache: dict = {}
    for alg, sigma, table in _jobs(case, config):
        solver = state.solver_for(scene, alg, sigma)
        n = min(len(obs), solver.config.max_stars)
        v, truth = obs.vectors_cam[:n], obs.hip[:n]
        t0 = time.perf_counter()
        ident, error = state.guarded(partial(state.identify_with, alg, solver, v), alg, n)
        dt = (time.perf_counter() - t0) * 1e3
        hip = ident.hip if ident.ok else np.full(n, -1)
        idm = hip >= 0
        correct = int(np.count_nonzero(idm & (hip == truth)))
        rec = _record(
            "vectors",
            case.number,
            run,
            alg,
            ident.ok,
            ident.R_cam_icrs,
            R_true,
            np.count_nonzero(truth >= 0),
            np.count_nonzero(idm),
            correct,
            np.count_nonzero(idm) - correct,
            dt,
            method=ident.method if ident.ok else "",
            table=table,
            sigma=solver.sigma_arcsec,
            residual_rms_arcsec=ident.residual_rms_arcsec,
            extra={"n_obs": int(n), "n_spikes": int(np.count_nonzero(truth < 0)), **_reason(ident), **error},
        )
        # the bound: identified observations that are truly stars, at their true directions
        rows = obs.catalog_rows[:n][idm & (truth >= 0)]
        rec.update(
            bounds.bound_fields(
                rec,
                parts["actual"],
                R_true,
                parts["catalog"].vectors_icrs[rows],
                sigma_px_per_axis(float(scene.centroid_noise.sigma_arcsec), parts["actual"]),
                getattr(ident, "attitude_covariance_arcsec2", None),
                cache,
            )
        )
        out.append(rec)
    return out


def _score(x_px, y_px, hip, truth, radius_px: float) -> dict:
    from startrack.app.truth import score_against_truth

    return score_against_truth(x_px, y_px, hip, truth, radius_px)


def _match_radius(scene) -> float:
    """px: the truth match radius of ``scene``'s frames (:func:`startrack.app.truth.match_radius_px`)."""
    from startrack.app.truth import match_radius_px

    o = scene.optics
    return match_radius_px(o.psf_sigma_px, o.psf_sigma_radial_fraction)


def _image_records(case: TestCase, run: int, config: EvalConfig) -> list[dict]:
    from startrack.app.peers import available_peers
    from startrack.centroid import extract_centroids

    scene = case.scene
    rng = run_rng(config.seed, case.number, run)
    R_true = random_attitudes(rng, 1)[0]
    frame = state.renderer(scene).render(R_true, rng, frame_index=run)
    t0 = time.perf_counter()
    cents = extract_centroids(frame.image)
    centroid_ms = (time.perf_counter() - t0) * 1e3
    order = np.argsort(-np.asarray(cents.flux, float), kind="stable")
    x, y, flux = (np.asarray(a, float)[order] for a in (cents.x, cents.y, cents.flux))
    # true stars the tracker's catalogue holds (the renderer may draw fainter ones)
    n_true = sum(1 for s in frame.truth["stars"] if s["mag"] <= scene.catalog.mag_limit)
    common = {"n_centroids": int(x.size), "centroid_ms": centroid_ms}
    sig = getattr(cents, "sigma_px", None)  # the centroider's per-star σ, when it gives one
    sig = None if sig is None else np.asarray(sig, float)[order]
    # the solver weights and states its σ with the centroider's σ, and the bound uses the same σ
    actual = state.scene_parts(scene)["actual"]
    truth_bound = _TruthBound(
        frame.truth, actual, R_true, (x, y, sig), _match_radius(scene), float(scene.optics.position_scatter_px)
    )
    out = []
    for alg, sigma, table in _jobs(case, config):
        solver = state.solver_for(scene, alg, sigma, extend=config.extend)
        t1 = time.perf_counter()
        res, error = state.guarded(partial(state.identify_pixels, alg, solver, x, y, flux, sig), alg, x.size)
        dt = (time.perf_counter() - t1) * 1e3
        rx, ry, ident = (x, y, res) if error else res
        hip = ident.hip if ident.ok else np.full(rx.size, -1)
        sc = truth_bound.score(rx, ry, hip)
        rec = _record(
            "images",
            case.number,
            run,
            alg,
            ident.ok,
            ident.R_cam_icrs,
            R_true,
            n_true,
            sc["identified"],
            sc["correct"],
            sc["wrong"],
            dt,
            method=ident.method if ident.ok else "",
            table=table,
            sigma=solver.sigma_arcsec,
            residual_rms_arcsec=ident.residual_rms_arcsec,
            extra=dict(common, n_detected_truth=sc["detected_truth"], **_reason(ident), **error),
        )
        rec.update(truth_bound.fields(rec, rx, ry, hip, getattr(ident, "attitude_covariance_arcsec2", None)))
        out.append(rec)
    if config.peers:
        for peer in available_peers():
            out.append(_peer_record(peer, case, run, x, y, frame.truth, R_true, n_true, config, common, truth_bound))
    return out


class _TruthBound:
    """The scores and bound fields of one frame's records (:mod:`startrack.app.truth`,
    :mod:`startrack.app.evaluate.bounds`): the frame's centroids matched with the truth once
    (:func:`startrack.app.truth.match_truth`), star sets cached. ``scatter_px``: the scene's
    ``[optics] position_scatter_px``, added in quadrature to the centroid σ the bound uses (the stars' images
    lie that far off the camera model besides the centroider's error: the bound the data allow)."""

    def __init__(self, truth: dict, actual, R_true, centroids, radius_px: float, scatter_px: float = 0.0):
        self.truth, self.actual, self.R_true, self.centroids = truth, actual, R_true, centroids
        self.radius_px, self.scatter_px = radius_px, float(scatter_px)
        self.cache: dict = {}
        self._match = None

    def _match_of(self, qx, qy):
        """The truth match of ``qx, qy`` when they are the frame's centroids (the same values), else None."""
        x, y = self.centroids[0], self.centroids[1]
        if not (np.array_equal(qx, x, equal_nan=True) and np.array_equal(qy, y, equal_nan=True)):
            return None
        if self._match is None:
            from startrack.app.truth import match_truth

            self._match = match_truth(qx, qy, self.truth, self.radius_px)
        return self._match

    def score(self, qx, qy, hip) -> dict:
        """:func:`startrack.app.truth.score_against_truth` of centroids ``qx``, ``qy`` identified as ``hip``."""
        match = self._match_of(qx, qy)
        return _score(qx, qy, hip, self.truth, self.radius_px) if match is None else match.score(hip)

    def fields(self, rec: dict, qx, qy, hip, cov_arcsec2=None) -> dict:
        """Bound fields of ``rec`` whose answer identified centroids ``qx``, ``qy`` as ``hip`` (-1: none)."""
        if not rec["ok"] or qx is None:
            return bounds.empty_fields()
        match = self._match_of(qx, qy)
        r, sig = bounds.true_stars_of_image(
            qx,
            qy,
            hip,
            self.truth,
            self.actual,
            self.R_true,
            self.centroids,
            nearest_star=None if match is None else match.nearest_star,
            radius_px=self.radius_px,
        )
        if sig is not None and self.scatter_px > 0:
            sig = np.hypot(sig, self.scatter_px)
        return bounds.bound_fields(rec, self.actual, self.R_true, r, sig, cov_arcsec2, self.cache)


def _peer_solve(peer: str, scene, x, y, config: EvalConfig):
    """``(PeerSolution, info)`` of one peer on the centroids (brightest first); matched ids become HIP numbers."""
    from startrack.app import peers as pe

    nom = state.scene_parts(scene)["nominal"]
    W, H = nom.width_px, nom.height_px
    fov = float(nom.fov_deg()["horizontal"])
    if peer.startswith("cedar"):
        est = dict(fov_estimate_deg=fov, fov_max_error_deg=0.05 * fov) if peer == "cedar-fov" else {}
        sol = pe.cedar_solve_centroids(pe.cedar_solver(), x, y, W, H, timeout_ms=config.peer_timeout_ms, **est)
        return sol, ({"fov_deg": sol.fov_deg} if sol.ok else {})
    db = pe.tetra3rs_database()
    sol = pe.tetra3rs_solve_centroids(db, x, y, W, H, fov, 0.05 * fov, timeout_ms=config.peer_timeout_ms)
    if sol.ok:  # tetra3rs reports Gaia DR3 ids: give them the HIP of the Hipparcos-2 star there
        cat = state.databases().catalog(float(scene.render_mag_limit) + 2.0, float(scene.catalog.epoch_jyear))
        sol.matched_ids = pe.hip_of_tetra3rs_stars(db, sol.matched_ids, cat)
    return sol, ({"fov_deg": sol.fov_deg, "n_matches": sol.n_matches} if sol.ok else {})


def _peer_record(peer, case, run, x, y, truth, R_true, n_true, config, common, truth_bound=None) -> dict:
    """One peer on the frame's centroids (brightest first). A peer's exception counts as a failed frame.

    With ``truth_bound`` (a :class:`_TruthBound`) the record gets the bound fields of its matched
    stars (a peer gives no σ of its own)."""
    ok, R, ident_xy, ident_hip, dt = False, None, None, None, float("nan")
    try:
        sol, info = _peer_solve(peer, case.scene, x, y, config)
        if sol.error:
            info = {"error": sol.error}
        else:
            ok, R, ident_xy, ident_hip, dt = sol.ok, sol.R_cam_icrs, sol.matched_xy_px, sol.matched_ids, sol.wall_ms
    except Exception as exc:  # noqa: BLE001 - a peer's failure must not stop the evaluation
        info = {"error": f"{type(exc).__name__}: {exc}"[:200]}
        ok = False
    n_id = n_correct = n_wrong = 0
    if ok and ident_xy is not None and len(ident_xy):
        sc = _score(ident_xy[:, 0], ident_xy[:, 1], ident_hip, truth, _match_radius(case.scene))
        n_id, n_correct, n_wrong = sc["identified"], sc["correct"], sc["wrong"]
    rec = _record(
        "images",
        case.number,
        run,
        "peer:" + peer,
        ok,
        R,
        R_true,
        n_true,
        n_id,
        n_correct,
        n_wrong,
        dt,
        method=peer if ok else "",
        table="peers",
        extra=dict(common, **info),
    )
    if truth_bound is not None:
        has = ok and ident_xy is not None and len(ident_xy)
        rec.update(
            truth_bound.fields(
                rec,
                ident_xy[:, 0] if has else None,
                ident_xy[:, 1] if has else None,
                np.zeros(len(ident_xy), np.int64) if has else None,
            )
        )  # all matched
    return rec


def run_one(case: TestCase, run: int, config: EvalConfig) -> list[dict]:
    """Every record of run ``run`` of ``case``: one per (level, algorithm[, sweep σ][, peer])."""
    out = []
    if "vectors" in config.levels:
        out += _vector_records(case, run, config)
    if "images" in config.levels:
        out += _image_records(case, run, config)
    return out
