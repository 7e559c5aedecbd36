"""Replay: render a scene at the attitudes of real frames, one simulated frame per identified real one.

``startrack simulate SCENE.toml --attitudes-from DIR -o OUT/`` (the CLI only parses and prints):

1. :func:`attitude_sources` gives one :class:`ReplaySource` per real frame: from a folder of images
   (the suffixes of :data:`startrack.app.calibrate_folder.IMAGE_SUFFIXES`), each identified with the
   scene's *nominal* camera by the :class:`~startrack.app.solver.Solver`; or from identify JSON
   (format ``startrack.identify/1``: a ``.jsonl`` file, a ``.json`` file holding one object or a
   list, or a folder of ``.json`` files), whose ``attitude.R_cam_icrs`` and ``image`` are used as
   they are (no re-identification). A frame's exposure time is read from its header (FITS
   ``EXPTIME``/``EXPOSURE``, EXIF ``ExposureTime``), its time from FITS ``DATE-OBS`` or EXIF
   (:func:`startrack.imageio.read_image_time`; an identify JSON's ``obstime_utc``).
2. :func:`replay` renders each identified frame at its attitude with the scene (frame ``i`` of the
   listing draws from ``startrack.render.frame_rng(seed, i)``), with the frame's exposure time in
   ``[sensor] exposure_s`` and its time as ``[observer] obstime_utc`` (stellar aberration, as the
   identification corrected it) and as the catalogue epoch. Each frame is written with the real
   frame's stem (``OUT/img7.png`` for ``DIR/img7.jpg``; the suffix of ``[output] file_format``) and
   its truth JSON (startrack.frames, plus ``source_image``, ``exposure_s``, ``attitude_source`` and
   ``source_identification``); ``replay.json`` lists the frames and the skipped ones.

Frames that are not identified (or not readable, or of another size than the camera) are skipped
and listed; none identified is a ``ValueError`` naming the folder. Conventions: docs/architecture.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from startrack.io_util import atomic_write_json

REPLAY_FORMAT = "startrack.replay/1"
"""The ``format`` of ``replay.json``."""
REPLAY_NAME = "replay.json"
"""The listing a replay writes into its output folder."""
IDENTIFY_FORMAT = "startrack.identify/1"

_EXIF_IFD = 0x8769
_EXIF_EXPOSURE_TIME = 0x829A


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
    attitude_source : str
        ``"identified"`` (by this replay) or ``"identify-json"``.
    reason : str
        Why the frame is skipped (empty when identified).
    identification : dict
        ``method``, ``n_identified``, ``residual_rms_arcsec``, ``sigma_boresight_arcsec``,
        ``sigma_roll_arcsec`` of the identification (None where not known).
    """

    image: str
    stem: str
    R_cam_icrs: np.ndarray | None
    exposure_s: float | None = None
    obstime_utc: str | None = None
    attitude_source: str = "identified"
    reason: str = ""
    identification: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.R_cam_icrs is not None


@dataclass
class ReplayFrame:
    """A rendered frame: its source, the files written and the rendered star count."""

    source: ReplaySource
    image_path: Path
    truth_path: Path
    n_stars: int
    truth: dict = field(repr=False, default_factory=dict)


@dataclass
class ReplayResult:
    """What :func:`replay` did: the frames written and the real frames skipped (with their reason)."""

    folder: Path
    frames: list[ReplayFrame]
    skipped: list[ReplaySource]
    attitudes_from: str
    mode: str


# ---- the real frames' headers ------------------------------------------------------------------
def image_exposure_s(path) -> float | None:
    """The exposure time a file's header records, s: FITS ``EXPTIME`` (or ``EXPOSURE``), EXIF ``ExposureTime``.

    None when the file records none (PNG, a FITS or JPEG without it) or cannot be read; a value
    that is not a positive number is ignored (None).
    """
    p = Path(path)
    if not p.is_file():
        return None
    if p.name.lower().endswith((".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")):
        value = _fits_exposure(p)
    else:
        value = _exif_exposure(p)
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) and value > 0 else None


def _fits_exposure(p: Path):
    try:
        from astropy.io import fits

        with fits.open(p, memmap=True, lazy_load_hdus=True) as hdul:
            for hdu in hdul:
                for key in ("EXPTIME", "EXPOSURE"):
                    if key in hdu.header:
                        return hdu.header[key]
    except Exception:
        return None
    return None


def _exif_exposure(p: Path):
    try:
        from PIL import Image
    except ImportError:
        return None
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # only the header is read
    try:
        with Image.open(p) as im:
            return im.getexif().get_ifd(_EXIF_IFD).get(_EXIF_EXPOSURE_TIME)
    except Exception:
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = old


def _image_time(path) -> str | None:
    from startrack.imageio import read_image_time

    try:
        return read_image_time(path)
    except (OSError, ValueError):
        return None


# ---- attitudes: identified here, or read from identify JSON -------------------------------------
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
    out = []
    for path in tqdm(list(images), desc="identify", unit="frame", disable=not progress, leave=False):
        p = Path(path)
        common = {"image": str(p), "stem": p.stem, "exposure_s": image_exposure_s(p), "obstime_utc": _image_time(p)}
        try:
            res = solver.identify_image(p, **centroid_options)
        except (OSError, ValueError) as exc:
            out.append(ReplaySource(R_cam_icrs=None, reason=str(exc), **common))
            continue
        if not res.ok:
            why = (res.identification.reason if res.identification is not None else res.error) or "not identified"
            out.append(ReplaySource(R_cam_icrs=None, reason=f"not identified: {why}", **common))
            continue
        common["obstime_utc"] = res.obstime_utc or common["obstime_utc"]
        R = np.asarray(res.identification.R_cam_icrs, float)
        out.append(ReplaySource(R_cam_icrs=R, identification=_identification_info(res), **common))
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


def sources_from_identify_json(path) -> list[ReplaySource]:
    """One :class:`ReplaySource` per identify object (format ``startrack.identify/1``) of ``path``.

    ``path``: a ``.jsonl`` file, a ``.json`` file (one object or a list) or a folder of ``.json`` files.
    Objects of another format are refused (``ValueError`` naming the file); failed frames are kept,
    unidentified. The exposure time is read from the named image when it is found.
    """
    path = Path(path)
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
            "exposure_s": image_exposure_s(img) if img is not None else None,
            "obstime_utc": d.get("obstime_utc"),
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
        out.append(ReplaySource(R_cam_icrs=R, identification=info, **common))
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

    ``mode`` is ``"identify-json"`` for a ``.json``/``.jsonl`` file or a folder holding identify JSON
    files, else ``"images"`` (the folder's images are identified). Raises ``FileNotFoundError`` for a
    missing path and ``ValueError`` for a folder with neither images nor identify JSON.
    """
    from startrack.app.calibrate_folder import IMAGE_SUFFIXES, list_images

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--attitudes-from {path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() not in (".json", ".jsonl"):
            raise ValueError(f"--attitudes-from {path}: expected a folder of frames, or identify .json/.jsonl")
        return sources_from_identify_json(path), "identify-json"
    if _holds_identify_json(path):
        return sources_from_identify_json(path), "identify-json"
    images = list_images(path)
    if not images:
        raise ValueError(
            f"--attitudes-from {path}: no images (looked for {', '.join(IMAGE_SUFFIXES)}) and no identify JSON files"
        )
    return sources_from_images(scene, images, config, progress, **centroid_options), "images"


# ---- rendering -----------------------------------------------------------------------------------
def _julian_year(obstime_utc: str) -> float:
    """The Julian epoch (J2000.0 + days/365.25) of an ISO 8601 UTC time (UTC taken for TT: < 70 s)."""
    from startrack.aberration import parse_obstime

    t = parse_obstime(obstime_utc)
    j2000 = parse_obstime("2000-01-01T12:00:00")
    return 2000.0 + (t - j2000).total_seconds() / 86400.0 / 365.25


def frame_scene(scene, source: ReplaySource):
    """The scene of one replayed frame: its exposure time, and its time as observer time and catalogue epoch."""
    s = scene
    if source.exposure_s is not None and source.exposure_s != scene.sensor.exposure_s:
        s = s.with_section("sensor", exposure_s=float(source.exposure_s))
    if source.obstime_utc is not None:
        s = s.with_section("observer", obstime_utc=source.obstime_utc)
        s = s.with_section("catalog", epoch_jyear=round(_julian_year(source.obstime_utc), 6))
    return s


def _unique_stems(sources: list[ReplaySource]) -> list[ReplaySource]:
    """Sources with a stem already taken are marked skipped (two real frames cannot share one output name)."""
    from dataclasses import replace

    seen, out = {}, []
    for s in sources:
        if s.ok and s.stem in seen:
            s = replace(s, R_cam_icrs=None, reason=f"its stem {s.stem!r} is taken by {seen[s.stem]}")
        elif s.ok:
            seen[s.stem] = s.image
        out.append(s)
    return out


def replay(scene, sources, out, seed: int | None = None, progress: bool = False, on_frame=None) -> ReplayResult:
    """Render ``scene`` at each identified source's attitude into ``out`` (module docstring).

    Parameters
    ----------
    scene : startrack.scene.Scene
    sources : list of ReplaySource
        In listing order; source ``i`` draws from ``frame_rng(seed, i)``.
    out : path
        Output folder (created; the caller holds its lock and has checked it).
    seed : int, optional
        Default the scene's ``[frames] seed``.
    progress : bool
        A progress bar on stderr.
    on_frame : callable, optional
        ``on_frame(index, image, truth)`` after each frame is written (e.g. rerun logging).

    Returns
    -------
    ReplayResult

    Raises
    ------
    ValueError
        When no source is identified (naming the sources' folder and the first reasons).
    """
    from tqdm import tqdm

    from startrack.frames import write_folder_header, write_frame
    from startrack.render import Renderer, frame_rng

    sources = _unique_stems(list(sources))
    ok = [i for i, s in enumerate(sources) if s.ok]
    where = str(Path(sources[0].image).parent) if sources else "the input"
    if not ok:
        reasons = "; ".join(f"{Path(s.image).name}: {s.reason}" for s in sources[:5])
        raise ValueError(f"{where}: no frame was identified, nothing to replay ({reasons or 'no frames'})")
    out = Path(out)
    seed = scene.frames.seed if seed is None else int(seed)
    base = Renderer(scene)
    write_folder_header(out, scene, base.nominal, base.actual)
    renderers = {(scene.sensor.exposure_s, scene.observer.obstime_utc): base}
    frames = []
    for i in tqdm(ok, desc=f"replay {scene.name}", unit="frame", disable=not progress or len(ok) < 2, leave=False):
        src = sources[i]
        fs = frame_scene(scene, src)
        key = (fs.sensor.exposure_s, fs.observer.obstime_utc)
        if key not in renderers:
            renderers[key] = Renderer(fs)
        fr = renderers[key].render(src.R_cam_icrs, frame_rng(seed, i), frame_index=i)
        truth = dict(fr.truth)
        truth.update(
            source_image=src.image,
            exposure_s=float(fs.sensor.exposure_s),
            attitude_source=src.attitude_source,
            source_identification=src.identification,
        )
        cards = {"EXPTIME": float(fs.sensor.exposure_s), "DATE-OBS": fs.obstime_utc}
        img_path, js = write_frame(out, i, fr.image, truth, stem=src.stem, output=scene.output, fits_cards=cards)
        frames.append(ReplayFrame(src, img_path, js, len(fr.truth["stars"]), truth))
        if on_frame is not None:
            on_frame(i, fr.image, truth)
    skipped = [s for s in sources if not s.ok]
    return ReplayResult(out, frames, skipped, attitudes_from="", mode="")


def write_listing(result: ReplayResult, scene) -> Path:
    """Write ``replay.json`` into the result's folder: the source, the frames and the skipped real frames."""
    doc = {
        "format": REPLAY_FORMAT,
        "scene": scene.name,
        "attitudes_from": result.attitudes_from,
        "mode": result.mode,
        "frames": [
            {
                "source_image": f.source.image,
                "image": f.image_path.name,
                "truth": f.truth_path.name,
                "attitude_source": f.source.attitude_source,
                "exposure_s": f.truth.get("exposure_s"),
                "obstime_utc": f.truth.get("obstime_utc"),
            }
            for f in result.frames
        ],
        "skipped": [{"source_image": s.image, "reason": s.reason} for s in result.skipped],
    }
    path = Path(result.folder) / REPLAY_NAME
    atomic_write_json(path, doc)
    return path


def require_identified(sources, attitudes_from) -> None:
    """``ValueError`` naming ``attitudes_from`` (and the first frames' reasons) when no source is identified."""
    if not any(s.ok for s in sources):
        reasons = "; ".join(f"{Path(s.image).name}: {s.reason}" for s in sources[:5])
        raise ValueError(f"{attitudes_from}: no frame was identified with the scene's nominal camera ({reasons})")


def write_replay(
    scene, sources, mode: str, attitudes_from, out, seed=None, progress=False, on_frame=None
) -> ReplayResult:
    """:func:`replay` then :func:`write_listing` (the caller holds the folder's lock)."""
    result = replay(scene, sources, out, seed, progress, on_frame)
    result.attitudes_from, result.mode = str(Path(attitudes_from).resolve()), mode
    write_listing(result, scene)
    return result


def replay_folder(
    scene, attitudes_from, out, seed=None, config=None, progress=False, on_frame=None, **centroid_options
):
    """:func:`attitude_sources`, then (under the folder's lock) :func:`write_replay`; returns the :class:`ReplayResult`.

    Nothing is written when no frame is identified. The caller checks the folder first
    (:func:`startrack.folders.check_frame_folder`, :func:`check_replay_folder`).
    """
    from startrack.folders import FolderLock

    sources, mode = attitude_sources(scene, attitudes_from, config, progress, **centroid_options)
    require_identified(sources, attitudes_from)
    with FolderLock(out, "startrack simulate --attitudes-from"):
        return write_replay(scene, sources, mode, attitudes_from, out, seed, progress, on_frame)


def listed_files(folder) -> list[Path]:
    """The frame files an earlier replay listed in ``folder/replay.json`` (for ``--overwrite``)."""
    p = Path(folder) / REPLAY_NAME
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    names = [f.get(k) for f in doc.get("frames", []) if isinstance(f, dict) for k in ("image", "truth")]
    return [Path(folder) / n for n in names if isinstance(n, str) and n and "/" not in n and "\\" not in n]


def remove_replayed(folder) -> int:
    """Delete the frame files an earlier replay listed in ``folder`` and its ``replay.json``; returns how many files."""
    files = [p for p in listed_files(folder) if p.is_file()]
    listing = Path(folder) / REPLAY_NAME
    for p in files + ([listing] if listing.is_file() else []):
        p.unlink()
    return len(files)


def check_replay_folder(out, source: str | None, overwrite: bool) -> str | None:
    """After :func:`startrack.folders.check_frame_folder` accepted ``out`` (same scene): refuse it when it
    holds the frames of another ``--attitudes-from`` (``source``, resolved), or of a replay when this run is a
    plain simulate (``source`` None), unless ``overwrite``. Returns what ``overwrite`` replaces, or None.

    Raises :class:`startrack.folders.FolderRefused` (a ``ValueError``).
    """
    from startrack.folders import FolderRefused

    if not Path(out).is_dir() or listed_source(out) == source:
        return None
    if not (Path(out) / REPLAY_NAME).is_file() and source is not None and not any(Path(out).iterdir()):
        return None
    old = listed_source(out)
    what = f"the frames replayed from {old}" if old is not None else "frames of a plain simulate run"
    if not overwrite:
        raise FolderRefused(
            f"output folder {out} holds {what}: give --overwrite to replace its frames, or write elsewhere"
        )
    return what


def listed_source(folder) -> str | None:
    """The ``attitudes_from`` of an earlier replay into ``folder`` (None: no replay there)."""
    p = Path(folder) / REPLAY_NAME
    try:
        return json.loads(p.read_text(encoding="utf-8")).get("attitudes_from")
    except (OSError, ValueError, AttributeError):
        return None


__all__ = [
    "ReplaySource",
    "ReplayFrame",
    "ReplayResult",
    "image_exposure_s",
    "sources_from_images",
    "sources_from_identify_json",
    "attitude_sources",
    "frame_scene",
    "replay",
    "replay_folder",
    "write_replay",
    "require_identified",
    "write_listing",
    "listed_files",
    "listed_source",
    "check_replay_folder",
    "remove_replayed",
    "REPLAY_FORMAT",
    "REPLAY_NAME",
]
