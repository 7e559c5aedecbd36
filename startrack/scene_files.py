"""The files a scene names: its ``[camera] cameramodel`` and ``[sensor] hot_pixel_map`` (the camera twin's
measured hot pixels), resolved against the scene file's folder, read once per file version and checked.

:mod:`startrack.scene` calls these while loading a scene and re-exports the public names
(:func:`read_camera_model`, :func:`read_hot_pixel_map`, :data:`HOT_PIXEL_MAP_HEADER`).
Pixel convention (docs/architecture.md): flat index ``y * W + x``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from startrack.camera import Camera

if TYPE_CHECKING:  # annotations only: startrack.scene imports this module
    from startrack.scene import Scene


@lru_cache(maxsize=32)
def _read_camera_model_cached(path: str, mtime_ns: int, size: int) -> Camera:
    return Camera.read(path)


def read_camera_model(path) -> Camera:
    """The camera of an mrcal ``.cameramodel`` file (read once per file version)."""
    p = Path(path)
    st = p.stat()
    return _read_camera_model_cached(str(p), st.st_mtime_ns, st.st_size)


HOT_PIXEL_MAP_HEADER = ("x_px", "y_px", "e_per_s")
"""The header of a ``[sensor] hot_pixel_map`` CSV file."""


@lru_cache(maxsize=32)
def _read_hot_pixel_map_cached(path: str, mtime_ns: int, size: int, width_px: int, height_px: int):
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    rows = [(n, ln) for n, ln in enumerate(lines, 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows or tuple(h.strip() for h in rows[0][1].split(",")) != HOT_PIXEL_MAP_HEADER:
        raise ValueError(f"{path}: expected the header line {','.join(HOT_PIXEL_MAP_HEADER)}")
    xs, ys, rates = [], [], []
    for n, ln in rows[1:]:
        parts = [t.strip() for t in ln.split(",")]
        try:
            x, y, r = (float(t) for t in parts) if len(parts) == 3 else (None, None, None)
        except ValueError:
            x = None
        ok = x is not None and x == round(x) and y == round(y) and 0 <= x < width_px and 0 <= y < height_px
        if not ok or not (math.isfinite(r) and r >= 0):
            raise ValueError(
                f"{path}, line {n}: {ln.strip()!r} is not allowed: expected integer x_px in [0, {width_px - 1}], "
                f"integer y_px in [0, {height_px - 1}] and e_per_s >= 0"
            )
        xs.append(int(x))
        ys.append(int(y))
        rates.append(r)
    flat = np.asarray(ys, np.int64) * int(width_px) + np.asarray(xs, np.int64)
    idx, inv = np.unique(flat, return_inverse=True)
    total = np.bincount(inv.ravel(), weights=np.asarray(rates, float), minlength=idx.size)
    idx.setflags(write=False)
    total.setflags(write=False)
    return idx, total


def read_hot_pixel_map(path, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Read a hot-pixel map CSV (``x_px,y_px,e_per_s``): sorted unique flat indices ``y * W + x`` and rates (e/s).

    Raises ``ValueError`` naming the file and line of a malformed row or a pixel off the imager.
    """
    p = Path(path)
    st = p.stat()
    return _read_hot_pixel_map_cached(str(p), st.st_mtime_ns, st.st_size, int(width_px), int(height_px))


def _check_camera_model(s: Scene, where: str) -> None:
    """``[camera] cameramodel``: a readable file, without focal-length or principal-point keys, of the imager size."""
    c = s.camera
    keys = ("focal_length_mm", "pixel_pitch_mm", "focal_length_px", "cx_px", "cy_px")
    given = [k for k in keys if getattr(c, k) is not None]
    if given:
        raise ValueError(
            f"{where}: [camera] give cameramodel or {', '.join(given)}, not both (the model file holds the "
            "focal length and principal point)"
        )
    try:
        cam = read_camera_model(c.cameramodel)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{where}: [camera] cameramodel = {c.cameramodel!r}: {exc}") from None
    if (c.width_px, c.height_px) != (cam.width_px, cam.height_px):
        raise ValueError(
            f"{where}: [camera] width_px x height_px = {c.width_px}x{c.height_px} does not match the "
            f"cameramodel's imager {cam.width_px}x{cam.height_px} (leave them out to take the model's)"
        )
    if s.perturbation.distortion and not cam.is_pinhole:
        raise ValueError(
            f"{where}: [perturbation] distortion is not allowed with a {cam.lensmodel} cameramodel (it has "
            "its own distortion): give the distorted model as the cameramodel instead"
        )


def _check_output(s: Scene, where: str) -> None:
    """``[output]`` against the sensor, and the hot-pixel map file."""
    o = s.output
    if o.file_format == "jpeg" and s.sensor.bit_depth != 8:
        raise ValueError(
            f'{where}: [output] file_format = "jpeg" stores 8-bit samples: set [sensor] bit_depth = 8 '
            f"(it is {s.sensor.bit_depth})"
        )
    if s.sensor.hot_pixel_map is not None:
        try:
            s.hot_pixel_map()
        except (OSError, ValueError) as exc:
            raise ValueError(f"{where}: [sensor] hot_pixel_map = {s.sensor.hot_pixel_map!r}: {exc}") from None


def _resolve_files(sections: dict, source) -> None:
    """Make the file keys (``[camera] cameramodel``, ``[sensor] hot_pixel_map``) absolute paths, relative to
    the scene file's folder (the working folder for a scene not read from a file); fill the imager size
    from a camera model. ``ValueError`` naming the key for a missing file."""
    src = Path(str(source))
    base = src.parent if src.is_file() else Path.cwd()
    for name, key in (("camera", "cameramodel"), ("sensor", "hot_pixel_map")):
        value = getattr(sections[name], key)
        if value is None:
            continue
        p = Path(value).expanduser()
        p = (p if p.is_absolute() else base / p).resolve()
        if not p.is_file():
            raise ValueError(f"{source}: [{name}] {key} = {value!r}: no such file ({p})")
        sections[name] = replace(sections[name], **{key: str(p)})
    c = sections["camera"]
    if c.cameramodel is not None and (c.width_px is None or c.height_px is None):
        try:
            cam = read_camera_model(c.cameramodel)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{source}: [camera] cameramodel = {c.cameramodel!r}: {exc}") from None
        w = cam.width_px if c.width_px is None else c.width_px
        h = cam.height_px if c.height_px is None else c.height_px
        sections["camera"] = replace(c, width_px=w, height_px=h)


__all__ = ["read_camera_model", "read_hot_pixel_map", "HOT_PIXEL_MAP_HEADER"]
