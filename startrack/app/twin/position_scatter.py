"""The twin's ``[optics] position_scatter_px``: how far real stars lie off the fitted camera beyond the twin's own.

A real frame's identified stars lie ``camera_rms_px`` (2-D RMS, px) from where the fitted camera puts them
at the frame's refitted attitude (:mod:`startrack.app.twin.measure`); a twin's stars lie only about as far
as its centroider's error puts them. Where the real stars lie farther (feb16: 3.0–4.6 px, its twin's
0.9–1.5 px, residuals uncorrelated between neighbouring stars: not a distortion the camera model could
take), the twin moves each star's image by an offset drawn from N(0, s²) in x and y
(:class:`startrack.scene_optics.OpticsSpec`), so that its identified stars, and the attitudes a Monte-Carlo
run of the scene gives, scatter as the real frames' do.

:func:`match_position_scatter` renders the twin's frames (spread over the identified ones) with s = 0 and
identifies them with the fit's solver: ``r0_i`` per frame, against the real ``r_i``. With
``s1 = √(median(r_i² − r0_i²) / 2)`` it renders and identifies them again (``r1_i``): the RMS grows as
``r0² + 2 k s²`` with ``k = median(r1_i² − r0_i²) / (2 s1²)`` (below 1: the attitude fit takes some of
the scatter, the match radius cuts its tail), so ``s = √(median(r_i² − r0_i²) / (2 k))``, its 1σ from the
per-frame values' scatter. s stays 0 (assumed) where the real stars lie no farther than the twin's.
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.estimate import Estimate, assumed
from startrack.app.twin.matching import spread, twin_renders
from startrack.app.twin.scene_writer import write_scene

#: the real RMS must exceed the twin's own by this factor for a scatter to be written
MIN_EXCESS = 1.1


def twin_rms_px(scene_path, solver, indices, exposures_s, scatter_px: float, **cond) -> np.ndarray | None:
    """Per frame of ``indices``: the 2-D RMS (px) of the twin's identified stars about the solver's camera at
    their refitted attitude (NaN where the twin frame is not identified); None when the scene cannot be
    rendered. ``cond``: :func:`startrack.app.twin.matching.twin_renders`' skies, rates and scales."""
    from startrack.app.twin.replay_sources import refit_result_attitude

    frames = twin_renders(scene_path, indices, exposures_s, optics={"position_scatter_px": float(scatter_px)}, **cond)
    if frames is None:
        return None
    out = np.full(len(frames), np.nan)
    for k, fr in enumerate(frames):
        res = solver.identify_image(np.asarray(fr.image, np.float32))
        if res.ok:
            out[k] = float(refit_result_attitude(res, solver.camera)[1].get("scene_camera_rms_px", np.nan))
    return out


def position_scatter(real_px, own_px, scattered_px, scatter_px: float) -> tuple[float, float, float]:
    """``(s, σ_s, k)`` from the real, unscattered-twin and scattered-twin RMS per frame (module docstring);
    frames with any of the three non-finite are left out. ``s`` is 0 where the real RMS is not above the
    twin's own; ``k`` is clipped to [0.05, 1]."""
    r, r0, r1 = (np.asarray(a, float) for a in (real_px, own_px, scattered_px))
    ok = np.isfinite(r) & np.isfinite(r0) & np.isfinite(r1)
    if not np.any(ok) or scatter_px <= 0:
        return 0.0, float("nan"), float("nan")
    excess = r[ok] ** 2 - r0[ok] ** 2
    k = float(np.clip(np.median(r1[ok] ** 2 - r0[ok] ** 2) / (2.0 * scatter_px**2), 0.05, 1.0))
    per = np.sqrt(np.maximum(excess, 0.0) / (2.0 * k))
    s = float(np.sqrt(max(float(np.median(excess)), 0.0) / (2.0 * k)))
    sd = float(1.2533 * np.std(per) / np.sqrt(per.size)) if per.size > 1 else float("nan")
    return s, sd, k


def match_position_scatter(
    scene_path, sections: dict, header: str, ident, exposures_s, solver, n_frames: int = 6, **cond
) -> dict | None:
    """Write ``[optics] position_scatter_px`` (module docstring) and return what was measured (the report's
    ``position_scatter``); None, with the scatter written as assumed 0, when fewer than 2 frames are
    identified on both sides or the scene cannot be rendered."""
    idx = spread(len(ident), n_frames)
    real = np.array([float(getattr(ident[i], "camera_rms_px", np.nan)) for i in idx])
    cond = {k: v for k, v in cond.items() if k in ("skies_e_per_s", "rates_deg_per_s", "scales")}
    own = twin_rms_px(scene_path, solver, idx, exposures_s, 0.0, **cond) if len(idx) >= 2 else None
    opt = sections["optics"]
    if own is None or np.count_nonzero(np.isfinite(real) & np.isfinite(own)) < 2:
        opt["position_scatter_px"] = assumed(
            0.0, "not measured: it needs 2 frames identified, real and twin (one frame's residual is its own)"
        )
        write_scene(scene_path, sections, header)
        return None
    ok = np.isfinite(real) & np.isfinite(own)
    r_med, r0_med = float(np.median(real[ok])), float(np.median(own[ok]))
    row = {"frames": int(ok.sum()), "real_rms_px": r_med, "twin_rms_px": r0_med}
    if r_med <= MIN_EXCESS * r0_med:
        opt["position_scatter_px"] = assumed(
            0.0,
            f"the real identified stars lie {r_med:.2f} px (RMS) off the fitted camera, the twin's {r0_med:.2f} px:"
            " no scatter beyond the centroider's",
        )
        write_scene(scene_path, sections, header)
        return {**row, "scatter_px": 0.0}
    s1 = float(np.sqrt(np.median(real[ok] ** 2 - own[ok] ** 2) / 2.0))
    scattered = twin_rms_px(scene_path, solver, idx, exposures_s, s1, **cond)
    if scattered is None:
        return None
    s, sd, k = position_scatter(real, own, scattered, s1)
    note = (
        f"real identified stars lie {r_med:.2f} px (RMS, median of {int(ok.sum())} frames) off the fitted camera, "
        f"the twin's {r0_med:.2f} px without scatter and {float(np.nanmedian(scattered)):.2f} px with {s1:.2f} px "
        f"(k = {k:.2f} of the scatter seen): each star's image moved by N(0, s²) per axis"
    )
    opt["position_scatter_px"] = Estimate(round(s, 4), sd if np.isfinite(sd) else None, "measured", note)
    write_scene(scene_path, sections, header)
    return {**row, "scatter_px": s, "sigma_px": sd, "k": k, "twin_scattered_rms_px": float(np.nanmedian(scattered))}


__all__ = ["match_position_scatter", "position_scatter", "twin_rms_px"]
