"""Frame folders: what ``startrack simulate`` writes and what the other commands read.

A frame folder holds::

    frame_NNNN.png         16-bit grayscale image, pixel values in ADU
    frame_NNNN.json        truth of that frame (below)
    nominal.cameramodel    the camera the tracker's software believes (mrcal)
    actual.cameramodel     the camera that rendered the images (mrcal)
    scene.toml             the scene, with every key written out (re-renders the same frames)

frame_NNNN.json, format version 1 (keys are stable; new keys may be added):

    format               "startrack-frame-truth", version  1
    frame, scene, image, image_shape [H, W]
    R_cam_icrs           3×3 list: ICRS → camera rotation at mid-exposure
    quaternion_wxyz      the same rotation, scalar first
    ra_deg, dec_deg, roll_deg   boresight and roll (tetra3's roll convention)
    stars                every rendered catalogue star, brightest first:
                         {hip, x, y, mag, flux_e}; x, y in px on the actual camera
                         ((0, 0) the centre of the top-left pixel), flux_e expected electrons
    spikes               false stars: {x, y, mag, flux_e}
    hot_pixels           {x, y}
    obstime_utc          ISO 8601 UTC observation time of the scene's [observer], or null
    observer_velocity_kms  [vx, vy, vz] km/s, ICRS axes: the observer velocity w.r.t. the
                         barycentre that aberrated the stars (x, y are at the apparent
                         directions), or null (no aberration)

Every file is written to a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from startrack.camera import Camera
from startrack.io_util import atomic_write_bytes, atomic_write_json, atomic_write_text

TRUTH_FORMAT = "startrack-frame-truth"
TRUTH_VERSION = 1
NOMINAL_CAMERA = "nominal.cameramodel"
ACTUAL_CAMERA = "actual.cameramodel"
SCENE_COPY = "scene.toml"
_FRAME_RE = re.compile(r"^frame_(\d{4,})\.(png|json)$")


def frame_stem(index: int) -> str:
    """``frame_0007`` for frame 7 (at least four digits)."""
    if index < 0:
        raise ValueError(f"frame index must be >= 0, got {index}")
    return f"frame_{int(index):04d}"


# ---- writing ------------------------------------------------------------------
def write_image(path, image) -> None:
    """Write a (H, W) uint16 (or uint8) image as PNG, atomically."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype not in (np.uint16, np.uint8):
        raise ValueError(f"expected a 2-D uint16 or uint8 image, got {img.dtype} {img.shape}")
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - OpenCV failure
        raise OSError(f"OpenCV could not encode {path} as PNG")
    atomic_write_bytes(path, buf.tobytes())


def write_frame(folder, index: int, image, truth: dict) -> tuple[Path, Path]:
    """Write ``frame_NNNN.png`` and ``frame_NNNN.json`` (image first, truth last); returns both paths."""
    folder = Path(folder)
    stem = frame_stem(index)
    png, js = folder / f"{stem}.png", folder / f"{stem}.json"
    write_image(png, image)
    doc = {"format": TRUTH_FORMAT, "version": TRUTH_VERSION, "image": png.name}
    doc.update({k: v for k, v in truth.items() if k not in doc})
    doc["frame"] = int(index)
    atomic_write_json(js, doc)
    return png, js


def write_folder_header(folder, scene, nominal: Camera, actual: Camera) -> None:
    """Write the cameras and the scene copy of a frame folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nominal.write(folder / NOMINAL_CAMERA, note=f"startrack nominal camera of scene {scene.name}")
    actual.write(folder / ACTUAL_CAMERA, note=f"startrack actual camera of scene {scene.name}")
    atomic_write_text(folder / SCENE_COPY, scene.to_toml())


def remove_stale_frames(folder, keep: int) -> int:
    """Delete ``frame_NNNN.png/json`` with N >= ``keep`` (left by an earlier, longer run); returns how many."""
    n = 0
    for p in Path(folder).glob("frame_*"):
        m = _FRAME_RE.match(p.name)
        if m and int(m.group(1)) >= keep:
            p.unlink()
            n += 1
    return n


# ---- reading ------------------------------------------------------------------
def list_frames(folder) -> list[Path]:
    """The ``frame_NNNN.png`` images of a folder, in frame order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"frame folder not found: {folder}")
    found = []
    for p in folder.iterdir():
        m = _FRAME_RE.match(p.name)
        if m and m.group(2) == "png":
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def truth_path(image_path) -> Path:
    """The truth JSON beside an image (``frame_0003.png`` → ``frame_0003.json``)."""
    return Path(image_path).with_suffix(".json")


def read_image(path) -> np.ndarray:
    """Read a frame image unchanged (uint16 for startrack's PNGs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    if img.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel image, got shape {img.shape}")
    return img


def read_truth(json_path) -> dict:
    """Read ``frame_NNNN.json``; ``R_cam_icrs`` comes back as a (3, 3) array, the rest as in the file.

    Raises ``ValueError`` naming the file for a file that is not frame truth.
    """
    path = Path(json_path)
    if not path.is_file():
        raise FileNotFoundError(f"truth file not found: {path}")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != TRUTH_FORMAT:
        raise ValueError(f'{path}: not a startrack frame truth file (expected "format": "{TRUTH_FORMAT}")')
    if int(doc.get("version", 0)) > TRUTH_VERSION:
        raise ValueError(
            f"{path}: truth format version {doc['version']} is newer than this startrack reads ({TRUTH_VERSION})"
        )
    missing = [k for k in ("R_cam_icrs", "stars", "spikes") if k not in doc]
    if missing:
        raise ValueError(f"{path}: truth file lacks {', '.join(missing)}")
    R = np.asarray(doc["R_cam_icrs"], float)
    if R.shape != (3, 3):
        raise ValueError(f"{path}: R_cam_icrs must be 3x3, got shape {R.shape}")
    doc["R_cam_icrs"] = R
    return doc


def read_frame(image_path) -> tuple[np.ndarray, dict]:
    """An image and its truth (the JSON beside it)."""
    return read_image(image_path), read_truth(truth_path(image_path))


def truth_star_arrays(truth: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(hip (N,), xy_px (N, 2), mag (N,))`` of a truth dict's stars, brightest first."""
    stars = truth["stars"]
    hip = np.array([s["hip"] for s in stars], np.int64)
    xy = np.array([[s["x"], s["y"]] for s in stars], float).reshape(-1, 2)
    mag = np.array([s["mag"] for s in stars], float)
    return hip, xy, mag


def camera_paths(folder) -> tuple[Path | None, Path | None]:
    """Paths of ``nominal.cameramodel`` and ``actual.cameramodel`` in a folder (None where absent)."""
    folder = Path(folder)
    nom, act = folder / NOMINAL_CAMERA, folder / ACTUAL_CAMERA
    return (nom if nom.is_file() else None), (act if act.is_file() else None)


def read_cameras(folder) -> tuple[Camera, Camera | None]:
    """The folder's nominal camera and, where present, the actual one.

    Raises ``FileNotFoundError`` when the folder has no ``nominal.cameramodel``.
    """
    nom, act = camera_paths(folder)
    if nom is None:
        raise FileNotFoundError(f"{Path(folder)}: no {NOMINAL_CAMERA} (pass the camera model explicitly)")
    return Camera.read(nom), (Camera.read(act) if act is not None else None)


__all__ = [
    "frame_stem",
    "write_image",
    "write_frame",
    "write_folder_header",
    "remove_stale_frames",
    "list_frames",
    "truth_path",
    "read_image",
    "read_truth",
    "read_frame",
    "truth_star_arrays",
    "camera_paths",
    "read_cameras",
    "NOMINAL_CAMERA",
    "ACTUAL_CAMERA",
    "SCENE_COPY",
]
