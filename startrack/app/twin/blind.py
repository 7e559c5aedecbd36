"""A nominal camera for frames that come without one: a search over the field of view.

The non-dimensional identification (NDSIA and the in-frame camera fit of the improved chain,
docs/architecture.md) tolerates a focal length some tens of per cent off: a pinhole camera centred
on the imager is tried at fields of view around a starting guess, outwards in steps of
:data:`FOV_STEP`, on the frame with the most detections, until a frame is identified and passes the
false-match test; its fitted focal length gives the nominal camera, which the folder calibration
then refines. Each guess builds its databases once (they are cached), so the search costs seconds
to minutes; ``--camera``, ``--nominal`` or ``--fov-deg`` avoid it.
"""

from __future__ import annotations

import math

import numpy as np

FOV_STEP = 1.25  #: ratio between successive field-of-view guesses
FOCAL_UNCERTAINTY = 0.3  #: the improved chain's focal-length tolerance during the search
FOV_RANGE_DEG = (2.0, 70.0)  #: horizontal fields of view searched
MIN_DETECTIONS = 8  #: a frame with fewer detections is not searched


def focal_from_fov(fov_deg: float, width_px: int) -> float:
    """Pinhole focal length (px) giving a horizontal field of view ``fov_deg`` across ``width_px`` pixels."""
    return 0.5 * width_px / math.tan(math.radians(fov_deg) / 2)


def fov_ladder(start_deg: float = 15.0, step: float = FOV_STEP, fov_range=FOV_RANGE_DEG) -> list[float]:
    """Guesses from ``start_deg`` outwards, alternately narrower and wider, inside ``fov_range``."""
    lo, hi = fov_range
    out = [start_deg]
    k = 1
    while True:
        narrow, wide = start_deg / step**k, start_deg * step**k
        if narrow < lo and wide > hi:
            return out
        out += [f for f in (narrow, wide) if lo <= f <= hi]
        k += 1


def search_camera(paths, width_px: int, height_px: int, config=None, start_deg: float = 15.0, log=None):
    """``(Camera, note)``: a nominal pinhole camera whose fitted focal length identified a frame.

    ``paths``: the frames (the one with the most detections is tried); ``ValueError`` when no
    guess identifies it.
    """
    from dataclasses import replace

    from startrack.app.solver import Solver, SolverConfig
    from startrack.camera import Camera
    from startrack.centroid import extract_centroids
    from startrack.imageio import read_image

    counts = []
    for p in paths[:8]:
        try:
            counts.append((len(extract_centroids(read_image(p))), p))
        except (ValueError, OSError):
            continue
    if not counts:
        raise ValueError("no frame could be read to search for the camera's field of view")
    n_best, best = max(counts, key=lambda c: c[0])
    if n_best < MIN_DETECTIONS:
        raise ValueError(
            f"no camera given, and no frame has the {MIN_DETECTIONS} detections a field-of-view search needs "
            f"(at most {n_best}): give --camera, --nominal or --fov-deg"
        )
    cfg = replace(config or SolverConfig(), focal_uncertainty=FOCAL_UNCERTAINTY)
    tried = []
    for fov in fov_ladder(start_deg):
        cam = Camera.pinhole(focal_from_fov(fov, width_px), width_px, height_px)
        res = Solver(cam, cfg).identify_image(best)
        tried.append(f"{fov:.3g}°")
        if log is not None:
            log(f"field-of-view search: {fov:.3g}° {'identified' if res.ok else 'not identified'} on {best}")
        fit = res.identification.camera_fit if res.ok else None
        if fit is not None and np.isfinite(fit.focal_length_px):
            f = float(fit.focal_length_px)
            found = Camera.pinhole(f, width_px, height_px)
            fov_found = found.fov_deg()["horizontal"]
            note = (
                f"no camera given: field-of-view search ({', '.join(tried)}) identified {best} at a guess of "
                f"{fov:.3g}°, fitted f = {f:.1f} px (horizontal FOV {fov_found:.3f}°)"
            )
            return found, note
    raise ValueError(
        f"no camera given and the field-of-view search ({', '.join(tried)}) identified no frame of "
        f"{best}: give --camera, --nominal or --fov-deg"
    )


__all__ = ["focal_from_fov", "fov_ladder", "search_camera", "FOV_STEP"]
