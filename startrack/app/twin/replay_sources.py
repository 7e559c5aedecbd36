"""The real frames a replay renders at: their attitudes, exposure times and times (startrack.app.twin.replay).

A :class:`ReplaySource` per real frame, from a folder of images identified with the scene's *nominal*
camera by the :class:`~startrack.app.solver.Solver` (:func:`sources_from_images`), or from identify JSON
(format ``startrack.identify/1``, :func:`sources_from_identify_json`), or from a ``startrack fit-scene``
report (``SCENE.fit.json``, :func:`sources_from_fit_report`: each frame's attitude, exposure and sky
level as the fit measured them); :func:`attitude_sources` chooses.
The identification's attitude refers to the camera it solved (an in-frame fit may move the principal
point and the focal length), so the attitude replayed is refitted (Wahba, :func:`attitude_for_camera`)
to the identified stars' pixels unprojected through the scene's *actual* camera: the rendered stars
then fall where the real ones are. Exposure time: FITS ``EXPTIME``/``EXPOSURE``, EXIF ``ExposureTime``
(:func:`image_exposure_s`); time: FITS ``DATE-OBS`` or EXIF (:func:`startrack.imageio.read_image_time`),
an identify JSON's ``obstime_utc``. A source's own sky level (``sky_e_per_s``, e⁻/s) replaces the
scene's for its frame: from the fit report, or an identify object's optional ``sky_e_per_s`` (and
``exposure_s``) keys. Conventions: docs/architecture.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

IDENTIFY_FORMAT = "startrack.identify/1"
FIT_FORMAT = "startrack.fit-scene/1"


@dataclass(frozen=True)
class ReplaySource:
    """One real frame: where it is, its stem, and (when identified) its attitude.

    Attributes
    ----------
    image : str
        The real frame's path (as listed, or as the identify JSON names it).
    stem : str
        Its file stem: the simulated frame's name.
    R_cam_icrs : (3, 3) ndarray or None
        ICRS → camera rotation; None when the frame was not identified.
    exposure_s : float or None
        Exposure time from the file's header, s (None: not recorded; the scene's is used).
    obstime_utc : str or None
        Observation time, ISO 8601 UTC (None: not recorded).
    sky_e_per_s : float or None
        The frame's own sky background, e⁻/s per pixel (the fit's ``frames[].sky_e_per_s``; None:
        the scene's ``[background] sky_e_per_s``).
    angular_rate_deg_per_s : tuple or None
        The frame's own body rate, deg/s in camera axes (the fit's ``frames[].angular_rate_deg_per_s``:
        its stars' own trail; None: the scene's ``[motion]`` rate).
    zero_point_scale : float or None
        The frame's stars' light against the scene's zero point (the fit's ``frames[].zero_point_scale``: a
        folder mixing gains, startrack.app.twin.frame_gain; None: 1).
    false_stars : int or None
        How many false stars the twin frame draws: the real frame's false detections less those the twin
        gives on its own (the fit's ``frames[].false_stars_drawn``, else ``frames[].false_detections`` of
        an older fit; None: U[0, ``[false_stars] max_count``]).
    attitude_source : str
        ``"identified"`` (by this replay), ``"identify-json"`` or ``"fit-json"``.
    reason : str
        Why the frame is skipped (empty when identified).
    identification : dict
        ``method``, ``n_identified``, ``residual_rms_arcsec``, ``sigma_boresight_arcsec``,
        ``sigma_roll_arcsec`` of the identification (None where not known); ``identified_R_cam_icrs``
        (its attitude, for the camera it solved), ``refitted_to_scene_camera`` and, when refitted,
        ``scene_camera_rms_px`` (how closely the scene's actual camera puts the identified stars on
        their measured pixels at ``R_cam_icrs``).
    """

    image: str
    stem: str
    R_cam_icrs: np.ndarray | None
    exposure_s: float | None = None
    obstime_utc: str | None = None
    sky_e_per_s: float | None = None
    angular_rate_deg_per_s: tuple | None = None
    zero_point_scale: float | None = None
    false_stars: int | None = None
    attitude_source: str = "identified"
    reason: str = ""
    identification: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.R_cam_icrs is not None


# ---- the real frames' headers ------------------------------------------------------------------
def image_exposure_s(path) -> float | None:
    """The exposure time a file's header records, s (:func:`startrack.imageio.read_image_exposure_s`)."""
    from startrack.imageio import read_image_exposure_s

    return read_image_exposure_s(path)


def _image_time(path) -> str | None:
    from startrack.imageio import read_image_time

    try:
        return read_image_time(path)
    except (OSError, ValueError):
        return None


# ---- attitudes: identified here, or read from identify JSON -------------------------------------
def attitude_for_camera(px, r_icrs, camera) -> tuple[np.ndarray, float]:
    """``(R_cam_icrs, rms_px)``: the attitude with which ``camera`` images directions ``r_icrs`` (M, 3) closest
    to pixels ``px`` (M, 2) (Wahba on the unprojected pixels), and the RMS pixel residual of that fit."""
    from startrack.attitude import solve_wahba_svd

    px = np.asarray(px, float).reshape(-1, 2)
    R = solve_wahba_svd(camera.unproject(px), np.asarray(r_icrs, float))
    pred = camera.project(np.asarray(r_icrs, float) @ R.T)
    rms = float(np.sqrt(np.mean(np.sum((pred - px) ** 2, axis=1))))
    return R, rms


def _refit_info(R_identified, px, r_icrs, camera) -> tuple[np.ndarray, dict]:
    """The attitude for ``camera`` (refitted when at least 3 stars are matched) and what the truth records of it."""
    R_identified = np.asarray(R_identified, float)
    if len(px) < 3:
        return R_identified, {"refitted_to_scene_camera": False, "identified_R_cam_icrs": R_identified.tolist()}
    R, rms = attitude_for_camera(px, r_icrs, camera)
    info = {
        "refitted_to_scene_camera": True,
        "scene_camera_rms_px": rms,
        "identified_R_cam_icrs": R_identified.tolist(),
    }
    return R, info


def refit_result_attitude(res, camera) -> tuple[np.ndarray, dict]:
    """``(R_cam_icrs, info)`` of an identified :class:`~startrack.app.solver.FrameResult` for ``camera``.

    The solver's attitude refers to the camera it solved (``res.solved_camera``: an in-frame fit may
    move the principal point); the attitude returned is refitted (:func:`attitude_for_camera`) to the
    identified stars' pixels through ``camera`` (kept as it is with fewer than 3 stars). ``info``:
    ``refitted_to_scene_camera``, ``identified_R_cam_icrs`` and, when refitted, ``scene_camera_rms_px``.
    """
    px, r_icrs, _ = res.matched()
    return _refit_info(res.identification.R_cam_icrs, px, r_icrs, camera)


def _identification_info(res) -> dict:
    ident = res.identification
    cov = getattr(ident, "attitude_covariance_arcsec2", None)
    c = None if cov is None else np.asarray(cov, float)
    return {
        "method": ident.method,
        "n_identified": int(np.count_nonzero(np.asarray(ident.hip) >= 0)),
        "residual_rms_arcsec": float(ident.residual_rms_arcsec),
        "sigma_boresight_arcsec": None if c is None else float(np.sqrt(max(c[0, 0] + c[1, 1], 0.0))),
        "sigma_roll_arcsec": None if c is None else float(np.sqrt(max(c[2, 2], 0.0))),
    }


def sources_from_images(scene, images, config=None, progress: bool = False, **centroid_options) -> list[ReplaySource]:
    """Identify each image with the scene's nominal camera; one :class:`ReplaySource` per image, in order.

    ``config`` is a :class:`~startrack.app.solver.SolverConfig` (default: its defaults at the scene's
    catalogue epoch). A frame that cannot be read or identified gets ``R_cam_icrs = None`` and a reason.
    """
    from tqdm import tqdm

    from startrack.app.solver import Solver, SolverConfig

    solver = Solver(scene.nominal_camera(), config or SolverConfig(epoch_jyear=scene.catalog.epoch_jyear))
    actual = scene.actual_camera()
    out = []
    for path in tqdm(list(images), desc="identify", unit="frame", disable=not progress, leave=False):
        p = Path(path)
        common = {"image": str(p), "stem": p.stem, "exposure_s": image_exposure_s(p), "obstime_utc": _image_time(p)}
        try:
            res = solver.identify_image(p, **centroid_options)
        except (OSError, ValueError) as exc:
            reason = str(exc).removeprefix(f"{p}: ")  # the listing names the frame already
            out.append(ReplaySource(R_cam_icrs=None, reason=reason, **common))
            continue
        if not res.ok:
            why = (res.identification.reason if res.identification is not None else res.error) or "not identified"
            out.append(ReplaySource(R_cam_icrs=None, reason=f"not identified: {why}", **common))
            continue
        common["obstime_utc"] = res.obstime_utc or common["obstime_utc"]
        R, refit = refit_result_attitude(res, actual)
        out.append(ReplaySource(R_cam_icrs=R, identification={**_identification_info(res), **refit}, **common))
    return out


def _identify_objects(path: Path) -> list[tuple[dict, Path]]:
    """The identify objects of a ``.jsonl``/``.json`` file or a folder of ``.json`` files, with the file of each."""
    files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".json") if path.is_dir() else [path]
    objs = []
    for f in files:
        text = f.read_text(encoding="utf-8")
        try:
            if f.suffix.lower() == ".jsonl":
                docs = [json.loads(line) for line in text.splitlines() if line.strip()]
            else:
                doc = json.loads(text)
                docs = doc if isinstance(doc, list) else [doc]
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from None
        objs += [(d, f) for d in docs]
    return objs


def _is_identify_object(d) -> bool:
    return isinstance(d, dict) and d.get("format") == IDENTIFY_FORMAT


def _resolve_image(name: str, json_file: Path) -> Path | None:
    """The real frame an identify object names: as written, else beside its JSON file."""
    p = Path(name)
    for cand in (p, json_file.parent / p, json_file.parent / p.name):
        if cand.is_file():
            return cand
    return None


def _json_matches(d: dict, scene, catalogs: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(px (M, 2), r_icrs (M, 3))`` of an identify object's identified stars: catalogue directions at the
    frame's epoch, aberrated with the velocity the identification corrected for (``observer_velocity_kms``)."""
    from startrack.aberration import aberrate
    from startrack.catalog import load_catalog

    stars = [s for s in d.get("stars") or [] if isinstance(s, dict) and isinstance(s.get("hip"), int)]
    if len(stars) < 3:
        return np.zeros((0, 2)), np.zeros((0, 3))
    epoch = round(julian_year(d["obstime_utc"]), 6) if d.get("obstime_utc") else scene.catalog.epoch_jyear
    if epoch not in catalogs:
        catalogs[epoch] = load_catalog(mag_limit=20.0, epoch_jyear=epoch)
    try:
        r = catalogs[epoch].vectors_of([s["hip"] for s in stars])
    except KeyError:
        return np.zeros((0, 2)), np.zeros((0, 3))
    if d.get("observer_velocity_kms") is not None:
        r = aberrate(r, np.asarray(d["observer_velocity_kms"], float))
    return np.array([[float(s["x"]), float(s["y"])] for s in stars]), r


def sources_from_identify_json(path, scene=None) -> list[ReplaySource]:
    """One :class:`ReplaySource` per identify object (format ``startrack.identify/1``) of ``path``.

    ``path``: a ``.jsonl`` file, a ``.json`` file (one object or a list) or a folder of ``.json`` files.
    Objects of another format are refused (``ValueError`` naming the file); failed frames are kept,
    unidentified. The exposure time is the object's ``exposure_s`` when it has one, else read from the
    named image when it is found; an optional ``sky_e_per_s`` gives the frame's sky. With ``scene``, the
    attitude is refitted to its actual camera from the object's identified ``stars`` (``x``, ``y``,
    ``hip``; at least 3), else ``attitude.R_cam_icrs`` is used as it is.
    """
    path = Path(path)
    camera = None if scene is None else scene.actual_camera()
    catalogs: dict = {}
    out = []
    for d, f in _identify_objects(path):
        if not _is_identify_object(d) or not isinstance(d.get("image"), str):
            raise ValueError(
                f'{f}: not a startrack identify object (expected "format": "{IDENTIFY_FORMAT}" and "image")'
            )
        img = _resolve_image(d["image"], f)
        common = {
            "image": d["image"],
            "stem": Path(d["image"]).stem,
            "exposure_s": _positive(d.get("exposure_s")) or (image_exposure_s(img) if img is not None else None),
            "obstime_utc": d.get("obstime_utc"),
            "sky_e_per_s": _non_negative(d.get("sky_e_per_s")),
            "attitude_source": "identify-json",
        }
        att = d.get("attitude") or {}
        R = np.asarray(att.get("R_cam_icrs", np.nan), float) if d.get("status") == "identified" else None
        if R is None or R.shape != (3, 3) or not np.all(np.isfinite(R)):
            reason = d.get("reason") or "no attitude.R_cam_icrs"
            out.append(ReplaySource(R_cam_icrs=None, reason=f"not identified: {reason}", **common))
            continue
        info = {
            "method": d.get("method"),
            "n_identified": d.get("n_identified"),
            "residual_rms_arcsec": d.get("residual_rms_arcsec"),
            "sigma_boresight_arcsec": att.get("sigma_boresight_arcsec"),
            "sigma_roll_arcsec": att.get("sigma_roll_arcsec"),
        }
        if camera is not None:
            px, r_icrs = _json_matches(d, scene, catalogs)
            R, refit = _refit_info(R, px, r_icrs, camera)
            info.update(refit)
        out.append(ReplaySource(R_cam_icrs=R, identification=info, **common))
    return out


def _positive(v) -> float | None:
    """A finite positive number, else None (an optional JSON key)."""
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _non_negative(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v >= 0 else None


def _count(v) -> int | None:
    """A non-negative whole number, else None."""
    try:
        n = int(v)
    except (TypeError, ValueError):
        return None
    return n if n >= 0 else None


def is_fit_report(path) -> bool:
    """Whether ``path`` is a ``startrack fit-scene`` JSON report (``SCENE.fit.json``, ``startrack.fit-scene/1``)."""
    p = Path(path)
    if not p.is_file() or p.suffix.lower() != ".json":
        return False
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == FIT_FORMAT


def _rate(v) -> tuple | None:
    """A body rate (3 finite numbers, deg/s) as a tuple, else None."""
    try:
        r = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        return None
    return r if len(r) == 3 and all(np.isfinite(r)) else None


def sources_from_fit_report(path, scene, config=None, progress: bool = False) -> list[ReplaySource]:
    """One :class:`ReplaySource` per frame of a ``startrack fit-scene`` report (``SCENE.fit.json``).

    Each identified frame's row gives its attitude (``R_cam_icrs``, refitted by the fit to the
    fitted scene's camera), exposure time, sky level (``sky_e_per_s``: the twin then renders each
    frame at the real frame's own sky), its own trail's rate where the fit gave one
    (``angular_rate_deg_per_s``), its zero-point scale where the folder mixes gains (``zero_point_scale``)
    and time; the images themselves are not read, except for
    rows without ``R_cam_icrs`` (reports of older versions), which are identified with the scene's
    nominal camera (:func:`sources_from_images`). The frames are ``folder/name`` of the report.
    """
    path = Path(path)
    doc = json.loads(path.read_text(encoding="utf-8"))
    folder = Path(doc.get("folder") or path.parent)
    rows = [r for r in doc.get("frames") or [] if isinstance(r, dict) and isinstance(r.get("name"), str)]
    if not rows:
        raise ValueError(f"{path}: a fit-scene report without frames")
    out, missing = [], []
    for row in rows:
        image = folder / row["name"]
        R = np.asarray(row.get("R_cam_icrs") if row.get("R_cam_icrs") is not None else np.nan, float)
        common = {
            "image": str(image),
            "stem": image.stem,
            "exposure_s": _positive(row.get("exposure_s")),
            "obstime_utc": row.get("obstime_utc"),
            "sky_e_per_s": _non_negative(row.get("sky_e_per_s")),
            "angular_rate_deg_per_s": _rate(row.get("angular_rate_deg_per_s")),
            "zero_point_scale": _positive(row.get("zero_point_scale")),
            "false_stars": _count(row.get("false_stars_drawn", row.get("false_detections"))),
            "attitude_source": "fit-json",
        }
        if not row.get("identified"):
            out.append(ReplaySource(R_cam_icrs=None, reason=f"not identified: {row.get('reason') or '?'}", **common))
        elif R.shape == (3, 3) and np.all(np.isfinite(R)):
            info = {
                "n_identified": row.get("identified_stars"),
                "refitted_to_scene_camera": True,
                "scene_camera_rms_px": row.get("camera_rms_px"),
            }
            out.append(ReplaySource(R_cam_icrs=R, identification=info, **common))
        else:
            missing.append(len(out))
            out.append(ReplaySource(R_cam_icrs=None, reason="no attitude in the report", **common))
    if missing:
        found = sources_from_images(scene, [out[i].image for i in missing], config, progress)
        for i, src in zip(missing, found):
            keep = {
                k: getattr(out[i], k)
                for k in ("exposure_s", "sky_e_per_s", "angular_rate_deg_per_s", "zero_point_scale", "false_stars")
            }
            out[i] = replace(src, **{k: v for k, v in keep.items() if v is not None})
    return out


def _holds_identify_json(path: Path) -> bool:
    for p in sorted(path.iterdir()):
        if p.suffix.lower() == ".json":
            try:
                docs = _identify_objects(p)
            except (OSError, ValueError):
                continue
            if docs and _is_identify_object(docs[0][0]):
                return True
    return False


def attitude_sources(scene, path, config=None, progress: bool = False, **centroid_options):
    """``(sources, mode)``: the real frames of ``path`` with their attitudes (module docstring).

    ``mode`` is ``"fit-json"`` for a ``startrack fit-scene`` report (:func:`sources_from_fit_report`),
    ``"identify-json"`` for a ``.json``/``.jsonl`` file or a folder holding identify JSON files, else
    ``"images"`` (the folder's images are identified). Raises ``FileNotFoundError`` for a missing path
    and ``ValueError`` for a folder with neither images nor identify JSON.
    """
    from startrack.app.calibrate_folder import IMAGE_SUFFIXES, list_images

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--attitudes-from {path}: no such file or folder")
    if is_fit_report(path):
        return sources_from_fit_report(path, scene, config, progress), "fit-json"
    if path.is_file():
        if path.suffix.lower() not in (".json", ".jsonl"):
            raise ValueError(f"--attitudes-from {path}: expected a folder of frames, or identify .json/.jsonl")
        return sources_from_identify_json(path, scene), "identify-json"
    if _holds_identify_json(path):
        return sources_from_identify_json(path, scene), "identify-json"
    images = list_images(path)
    if not images:
        raise ValueError(
            f"--attitudes-from {path}: no images (looked for {', '.join(IMAGE_SUFFIXES)}) and no identify JSON files"
        )
    return sources_from_images(scene, images, config, progress, **centroid_options), "images"


def julian_year(obstime_utc: str) -> float:
    """The Julian epoch (J2000.0 + days/365.25) of an ISO 8601 UTC time (UTC taken for TT: < 70 s)."""
    from startrack.aberration import parse_obstime

    t = parse_obstime(obstime_utc)
    j2000 = parse_obstime("2000-01-01T12:00:00")
    return 2000.0 + (t - j2000).total_seconds() / 86400.0 / 365.25


__all__ = [
    "ReplaySource",
    "IDENTIFY_FORMAT",
    "image_exposure_s",
    "attitude_for_camera",
    "refit_result_attitude",
    "sources_from_images",
    "sources_from_identify_json",
    "sources_from_fit_report",
    "is_fit_report",
    "attitude_sources",
    "julian_year",
]
