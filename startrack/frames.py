"""Frame folders: what ``startrack simulate`` writes and what the other commands read.

A frame folder holds::

    frame_NNNN.png         16-bit grayscale image, pixel values in ADU (8-bit when [sensor]
                           bit_depth = 8; .tiff, .fits or .jpg with [output] file_format)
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

A folder rendered at the attitudes of real frames (``startrack simulate SCENE --attitudes-from
DIR``, startrack.app.twin.replay) names each frame after its real frame (``img7.png`` for
``DIR/img7.jpg``) and adds to the truth ``source_image`` (the real frame), ``exposure_s`` and
``attitude_source``; its ``replay.json`` lists the frames.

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
IMAGE_SUFFIX = {"png": ".png", "tiff": ".tiff", "fits": ".fits", "jpeg": ".jpg"}
"""The file suffix of each ``[output] file_format``."""
_FRAME_RE = re.compile(r"^frame_(\d{4,})\.(png|tiff|fits|jpg|json)$")


def frame_stem(index: int) -> str:
    """``frame_0007`` for frame 7 (at least four digits)."""
    if index < 0:
        raise ValueError(f"frame index must be >= 0, got {index}")
    return f"frame_{int(index):04d}"


# ---- writing ------------------------------------------------------------------
def write_image(path, image, rgb: bool = False, jpeg_quality: int = 90, fits_cards: dict | None = None) -> None:
    """Write a (H, W) uint16 (or uint8) image atomically, in the format its suffix names.

    ``.png`` and ``.tiff``/``.tif`` keep the sample type; ``.jpg``/``.jpeg`` needs uint8 (quality
    ``jpeg_quality``); ``.fits``/``.fit`` (astropy) stores the values with ``fits_cards`` in the
    header. ``rgb`` writes three equal colour channels ((3, H, W) in FITS); an (H, W, 3) image is
    written as its three (R, G, B) channels.
    """
    img = np.asarray(image)
    colour = img.ndim == 3 and img.shape[2] == 3
    if not (img.ndim == 2 or colour) or img.dtype not in (np.uint16, np.uint8):
        raise ValueError(f"expected a 2-D (or (H, W, 3) colour) uint16 or uint8 image, got {img.dtype} {img.shape}")
    if colour:
        rgb = False
    suffix = Path(path).suffix.lower()
    if suffix in (".fits", ".fit"):
        atomic_write_bytes(path, _fits_bytes(img, rgb, fits_cards or {}))
        return
    params = []
    if suffix in (".jpg", ".jpeg"):
        if img.dtype != np.uint8:
            raise ValueError(f"{path}: JPEG stores 8-bit samples, got a {img.dtype} image")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    elif suffix not in (".png", ".tif", ".tiff"):
        raise ValueError(f"{path}: cannot write images of type {suffix!r} (.png, .tiff, .fits, .jpg)")
    data = np.dstack([img, img, img]) if rgb else (img[..., ::-1] if colour else img)  # OpenCV writes BGR
    ok, buf = cv2.imencode(suffix, data, params)
    if not ok:  # pragma: no cover - OpenCV failure
        raise OSError(f"OpenCV could not encode {path} as {suffix}")
    atomic_write_bytes(path, buf.tobytes())


def _fits_bytes(img: np.ndarray, rgb: bool, cards: dict) -> bytes:
    import io

    try:
        from astropy.io import fits
    except ImportError:
        raise ValueError("writing FITS needs astropy (pip install 'startrack[fits]')") from None
    data = np.stack([img, img, img]) if rgb else (np.moveaxis(img, -1, 0) if img.ndim == 3 else img)
    hdu = fits.PrimaryHDU(data)
    for key, value in cards.items():
        if value is not None:
            hdu.header[key] = value
    buf = io.BytesIO()
    hdu.writeto(buf)
    return buf.getvalue()


def scene_fits_cards(scene) -> dict:
    """The FITS header cards a frame of ``scene`` carries (exposure time and observation time)."""
    return {"EXPTIME": float(scene.sensor.exposure_s), "DATE-OBS": scene.obstime_utc}


def write_frame(
    folder, index: int, image, truth: dict, stem: str | None = None, output=None, fits_cards: dict | None = None
) -> tuple[Path, Path]:
    """Write the image and ``STEM.json`` (image first, truth last); returns both paths.

    ``stem`` defaults to ``frame_NNNN`` (:func:`frame_stem`). ``output`` (a scene's ``[output]``:
    ``file_format``, ``rgb``, ``jpeg_quality``) chooses the file; default a PNG. ``fits_cards`` go
    into a FITS header.
    """
    folder = Path(folder)
    stem = frame_stem(index) if stem is None else str(stem)
    fmt = "png" if output is None else output.file_format
    img_path, js = folder / f"{stem}{IMAGE_SUFFIX[fmt]}", folder / f"{stem}.json"
    if output is None:
        write_image(img_path, image)
    else:
        write_image(img_path, image, rgb=output.rgb, jpeg_quality=output.jpeg_quality, fits_cards=fits_cards)
    doc = {"format": TRUTH_FORMAT, "version": TRUTH_VERSION, "image": img_path.name}
    doc.update({k: v for k, v in truth.items() if k not in doc})
    doc["frame"] = int(index)
    atomic_write_json(js, doc)
    return img_path, js


def write_folder_header(folder, scene, nominal: Camera, actual: Camera) -> None:
    """Write the cameras and the scene copy of a frame folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nominal.write(folder / NOMINAL_CAMERA, note=f"startrack nominal camera of scene {scene.name}")
    actual.write(folder / ACTUAL_CAMERA, note=f"startrack actual camera of scene {scene.name}")
    atomic_write_text(folder / SCENE_COPY, scene.to_toml())


def remove_stale_frames(folder, keep: int) -> int:
    """Delete ``frame_NNNN`` images and truth with N >= ``keep`` (left by an earlier, longer run); returns how many."""
    n = 0
    for p in Path(folder).glob("frame_*"):
        m = _FRAME_RE.match(p.name)
        if m and int(m.group(1)) >= keep:
            p.unlink()
            n += 1
    return n


# ---- reading ------------------------------------------------------------------
def list_frames(folder) -> list[Path]:
    """The ``frame_NNNN`` images of a folder (``.png``, ``.tiff``, ``.fits``, ``.jpg``), in frame order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"frame folder not found: {folder}")
    found = []
    for p in folder.iterdir():
        m = _FRAME_RE.match(p.name)
        if m and m.group(2) != "json":
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def truth_path(image_path) -> Path:
    """The truth JSON beside an image (``frame_0003.png`` → ``frame_0003.json``)."""
    return Path(image_path).with_suffix(".json")


def read_image(path) -> np.ndarray:
    """Read a frame image unchanged (uint16 for startrack's 16-bit frames; a FITS file's values; the mean of
    an RGB file's equal channels)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    if path.suffix.lower() in (".fits", ".fit"):
        from startrack.imageio import load_image

        li = load_image(path)
        return li.pixels.astype(np.dtype(li.dtype)) if li.dtype in ("uint8", "uint16") else li.pixels
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = np.floor(img[:, :, :3].astype(float).mean(axis=2) + 0.5).astype(img.dtype)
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
    "scene_fits_cards",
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
    "IMAGE_SUFFIX",
]
