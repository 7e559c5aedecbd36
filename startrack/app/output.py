"""The identify JSON object of one frame (see the README, "Output formats")."""
from __future__ import annotations

import numpy as np

from startrack.app.solver import FrameResult
from startrack.attitude import quaternion_from_matrix, radec_roll_from_R
from startrack.catalog import vectors_to_radec


def frame_result_to_dict(res: FrameResult) -> dict:
    """The JSON object of one identified frame (see README, "Output formats")."""
    ident = res.identification
    hips = ident.hip if ident is not None else np.full(res.x_px.size, -1)
    mags = {}
    if ident is not None and ident.ok:
        ids = hips[hips >= 0]
        mags = dict(zip(ids.tolist(), res.catalog.mag[res.catalog.rows_of(ids)].tolist()))
    stars = [{"x": float(x), "y": float(y), "flux": float(f), "hip": (int(h) if h >= 0 else None),
              **({"mag": mags[int(h)]} if h >= 0 and int(h) in mags else {})}
             for x, y, f, h in zip(res.x_px, res.y_px, res.flux, hips)]
    d = {"image": res.name, "status": ident.status if ident is not None else "failed",
         "reason": (ident.reason if ident is not None else res.error), "method": ident.method if ident else None,
         "n_identified": int(np.count_nonzero(hips >= 0)) if ident is not None and ident.ok else 0,
         "stars": stars, "attitude": None, "residual_rms_arcsec": None,
         "camera": {"focal_length_px": res.camera.focal_length_px, "cx_px": res.camera.cx_px,
                    "cy_px": res.camera.cy_px, "fov_deg": res.camera.fov_deg()}}
    d["obstime_utc"] = res.obstime_utc
    d["observer_velocity_kms"] = None if res.velocity_kms is None else [float(v) for v in res.velocity_kms]
    acc = getattr(ident, "acceptance", None) if ident is not None else None
    d["false_match_probability"] = None if acc is None else float(acc.false_match_probability)
    d["acceptance"] = None if acc is None else acc.to_dict()
    if ident is not None and ident.ok:
        R = ident.R_cam_icrs
        ra, dec, roll = radec_roll_from_R(R)
        cam = res.solved_camera
        centre = np.asarray(R).T @ cam.unproject(np.array(cam.center_px))
        cra, cdec = vectors_to_radec(centre)
        d["attitude"] = {"R_cam_icrs": np.asarray(R).tolist(), "quaternion_wxyz": quaternion_from_matrix(R).tolist(),
                         "ra_deg": ra, "dec_deg": dec, "roll_deg": roll,
                         "center_ra_deg": float(np.degrees(cra)), "center_dec_deg": float(np.degrees(cdec)),
                         "fov_deg": cam.fov_deg()["horizontal"]}
        cov = ident.attitude_covariance_arcsec2
        if cov is not None:
            c = np.asarray(cov, float)
            d["attitude"]["covariance_arcsec2"] = c.tolist()
            d["attitude"]["sigma_boresight_arcsec"] = float(np.sqrt(max(c[0, 0] + c[1, 1], 0.0)))
            d["attitude"]["sigma_roll_arcsec"] = float(np.sqrt(max(c[2, 2], 0.0)))
        else:
            d["attitude"].update(covariance_arcsec2=None, sigma_boresight_arcsec=None, sigma_roll_arcsec=None)
        d["residual_rms_arcsec"] = float(ident.residual_rms_arcsec)
        if ident.camera_fit is not None:
            d["camera_fit"] = ident.camera_fit.to_dict()
    t = dict(res.timings_ms)
    t["total"] = float(sum(v for k, v in t.items() if "." not in k))
    d["timings_ms"] = {k: round(float(v), 3) for k, v in t.items()}
    return d


__all__ = ["frame_result_to_dict"]
