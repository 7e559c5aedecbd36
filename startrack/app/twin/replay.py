"""Replay: render a scene at the attitudes of real frames, one simulated frame per identified real one.

``startrack simulate SCENE.toml --attitudes-from DIR -o OUT/`` (the CLI only parses and prints):

1. :func:`~startrack.app.twin.replay_sources.attitude_sources` gives one ``ReplaySource`` per real
   frame: from a folder of images (the suffixes of :data:`startrack.app.calibrate_folder.IMAGE_SUFFIXES`),
   each identified with the scene's *nominal* camera by the :class:`~startrack.app.solver.Solver`; or
   from identify JSON (format ``startrack.identify/1``: a ``.jsonl`` file, a ``.json`` file holding one
   object or a list, or a folder of ``.json`` files: no re-identification). The attitude is refitted to
   the scene's *actual* camera from the identified stars, so that the rendered stars fall where the
   real ones are; exposure time and time come from the frame's header (startrack.app.twin.replay_sources).
2. :func:`replay` renders each identified frame at its attitude with the scene (frame ``i`` of the
   listing draws from ``startrack.render.frame_rng(seed, i)``), with the frame's exposure time in
   ``[sensor] exposure_s`` and its time as ``[observer] obstime_utc`` (stellar aberration, as the
   identification corrected it) and as the catalogue epoch; the scene's ``[motion]`` rate (fit-scene's
   trail fit, startrack.app.twin.motion_fit), or the frame's own where the fit gave one, trails the stars
   over that exposure. Each frame is written with the real
   frame's stem (``OUT/img7.png`` for ``DIR/img7.jpg``; the suffix of ``[output] file_format``) and
   its truth JSON (startrack.frames, plus ``source_image``, ``exposure_s``, ``attitude_source`` and
   ``source_identification``); ``replay.json`` lists the frames and the skipped ones.

Frames that are not identified (or not readable, or of another size than the camera) are skipped
and listed; none identified is a ``ValueError`` naming the folder. Conventions: docs/architecture.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from startrack.app.twin.replay_sources import (
    ReplaySource,
    attitude_for_camera,
    attitude_sources,
    image_exposure_s,
    julian_year,
    sources_from_identify_json,
    sources_from_images,
)
from startrack.io_util import atomic_write_json

REPLAY_FORMAT = "startrack.replay/1"
"""The ``format`` of ``replay.json``."""
REPLAY_NAME = "replay.json"
"""The listing a replay writes into its output folder."""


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


# ---- rendering -----------------------------------------------------------------------------------
def frame_scene(scene, source: ReplaySource):
    """The scene of one replayed frame: its exposure time, its sky, body rate and zero-point scale (when the
    source has its own), and its time as observer time and catalogue epoch."""
    s = scene
    if source.exposure_s is not None and source.exposure_s != scene.sensor.exposure_s:
        s = s.with_section("sensor", exposure_s=float(source.exposure_s))
    if source.sky_e_per_s is not None and source.sky_e_per_s != scene.background.sky_e_per_s:
        s = s.with_section("background", sky_e_per_s=max(float(source.sky_e_per_s), 0.0))
    if source.angular_rate_deg_per_s is not None:
        s = s.with_section("motion", angular_rate_deg_per_s=[float(v) for v in source.angular_rate_deg_per_s])
    if source.zero_point_scale is not None and source.zero_point_scale != 1.0:
        zp = float(scene.sensor.zero_point_photons_per_s) * float(source.zero_point_scale)
        s = s.with_section("sensor", zero_point_photons_per_s=zp)
    if source.obstime_utc is not None:
        s = s.with_section("observer", obstime_utc=source.obstime_utc)
        s = s.with_section("catalog", epoch_jyear=round(julian_year(source.obstime_utc), 6))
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
        ``on_frame(index, image, truth)`` after each frame is written (e.g. rerun logging; ``truth["image"]``
        is the written file's name).

    Returns
    -------
    ReplayResult

    Raises
    ------
    ValueError
        When no source is identified (naming the sources' folder and the first reasons).
    """
    from tqdm import tqdm

    from startrack.frames import scene_fits_cards, write_folder_header, write_frame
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

    def key_of(s):
        return (
            s.sensor.exposure_s,
            s.sensor.zero_point_photons_per_s,
            s.background.sky_e_per_s,
            s.observer.obstime_utc,
            tuple(s.motion.angular_rate_deg_per_s),
        )

    renderers = {key_of(scene): base}
    frames = []
    for i in tqdm(ok, desc=f"replay {scene.name}", unit="frame", disable=not progress or len(ok) < 2, leave=False):
        src = sources[i]
        fs = frame_scene(scene, src)
        key = key_of(fs)
        if key not in renderers:
            renderers[key] = Renderer(fs)
        fr = renderers[key].render(src.R_cam_icrs, frame_rng(seed, i), n_spikes=src.false_stars, frame_index=i)
        truth = dict(fr.truth)
        truth.update(
            source_image=src.image,
            exposure_s=float(fs.sensor.exposure_s),
            sky_e_per_s=float(fs.background.sky_e_per_s),
            zero_point_scale=1.0 if src.zero_point_scale is None else float(src.zero_point_scale),
            attitude_source=src.attitude_source,
            source_identification=src.identification,
            angular_rate_deg_per_s=[float(v) for v in fs.motion.angular_rate_deg_per_s],
        )
        cards = scene_fits_cards(fs)
        img_path, js = write_frame(out, i, fr.stored, truth, stem=src.stem, output=scene.output, fits_cards=cards)
        truth.setdefault("image", Path(img_path).name)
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
                "sky_e_per_s": f.truth.get("sky_e_per_s"),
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
    "attitude_for_camera",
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
