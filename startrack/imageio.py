"""Reading star-tracker frames as grey float images.

Reads 8- and 16-bit PNG and TIFF (mono, grey+alpha, RGB or RGBA; colour is
converted to grey as the mean of the colour channels, so a grey image stored
as RGB keeps its values), float TIFF, ``.npy`` arrays, and FITS when
``astropy`` is installed (optional). Pixel values stay in the file's ADU: no
rescaling. Pixel convention (DESIGN.md): ``image[y, x]``, x the column, y the
row, (0, 0) the centre of the top-left pixel.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")


@dataclass(frozen=True)
class LoadedImage:
    """A grey image and what the file said about its range.

    Attributes
    ----------
    pixels : (H, W) float32
        Grey values in the file's ADU.
    full_scale_adu : float or None
        The largest value the file's integer type can hold (255, 65535...), i.e.
        the level at which pixels clip; None for float data.
    path : str
        The file read.
    dtype : str
        The file's sample type (``"uint8"``, ``"uint16"``, ``"float32"``...).
    channels : int
        Channels in the file (1 grey, 3 RGB, ...) before conversion to grey.
    """

    pixels: np.ndarray
    full_scale_adu: float | None
    path: str
    dtype: str
    channels: int


def to_grey(array) -> np.ndarray:
    """Convert an (H, W), (H, W, 1), (H, W, 2) grey+alpha, (H, W, 3) or (H, W, 4) array to (H, W) float32.

    Colour is averaged over the colour channels (alpha is dropped).
    """
    a = np.asarray(array)
    if a.ndim == 2:
        return a.astype(np.float32, copy=False)
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"expected an (H, W) grey or (H, W, 1..4) colour image, got shape {a.shape}")
    if a.shape[2] <= 2:  # grey or grey + alpha
        return a[:, :, 0].astype(np.float32)
    return a[:, :, :3].astype(np.float32).mean(axis=2, dtype=np.float32)


def load_image(path) -> LoadedImage:
    """Read an image file into a :class:`LoadedImage` (grey float32 pixels plus range info).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file cannot be decoded as an image (the message names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such image file")
    name = p.name.lower()
    if name.endswith(FITS_SUFFIXES):
        raw = _read_fits(p)
    elif name.endswith(".npy"):
        try:
            raw = np.load(p, allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"{p}: not a readable .npy array ({exc})") from None
    else:
        raw = _read_with_opencv(p)
    if raw.size == 0 or raw.ndim not in (2, 3):
        raise ValueError(f"{p}: expected a 2-D image, got an array of shape {raw.shape}")
    if raw.dtype.kind not in "uif":
        raise ValueError(f"{p}: unsupported pixel type {raw.dtype}")
    channels = 1 if raw.ndim == 2 else raw.shape[2]
    full = float(np.iinfo(raw.dtype).max) if raw.dtype.kind in "ui" else None
    try:
        grey = to_grey(raw)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    return LoadedImage(pixels=grey, full_scale_adu=full, path=str(p), dtype=str(raw.dtype), channels=channels)


def read_image(path) -> np.ndarray:
    """Read an image file as an (H, W) float32 grey array in the file's ADU (see :func:`load_image`)."""
    return load_image(path).pixels


def _read_with_opencv(p: Path) -> np.ndarray:
    import cv2

    data = np.fromfile(p, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        # OpenCV cannot decode some TIFF flavours (e.g. float64, odd compressions): try tifffile.
        if p.suffix.lower() in (".tif", ".tiff"):
            try:
                import tifffile

                img = np.asarray(tifffile.imread(p))
            except Exception:
                img = None
        if img is None:
            raise ValueError(f"{p}: cannot read as an image (expected PNG or TIFF, 8/16-bit, "
                             f"mono or RGB; FITS needs astropy)")
        return img
    if img.ndim == 3 and img.shape[2] >= 3:  # OpenCV gives BGR(A); grey conversion is symmetric but keep RGB order
        img = img[:, :, [2, 1, 0] + list(range(3, img.shape[2]))]
    return img


def _read_fits(p: Path) -> np.ndarray:
    try:
        from astropy.io import fits
    except ImportError:
        raise ValueError(f"{p}: reading FITS needs astropy (pip install astropy)") from None
    try:
        with fits.open(p, memmap=False) as hdul:
            for hdu in hdul:
                if hdu.data is not None and getattr(hdu.data, "ndim", 0) >= 2:
                    data = np.asarray(hdu.data)
                    break
            else:
                raise ValueError(f"{p}: no image data in any HDU")
    except ValueError:
        raise
    except Exception as exc:
        raise ValueError(f"{p}: cannot read as FITS ({exc})") from None
    if data.ndim == 3 and data.shape[0] in (3, 4) and data.shape[2] not in (3, 4):
        data = np.moveaxis(data, 0, -1)  # FITS colour cubes are (C, H, W)
    if data.dtype.byteorder not in ("=", "|"):
        data = data.astype(data.dtype.newbyteorder("="))
    return data


__all__ = ["LoadedImage", "load_image", "read_image", "to_grey", "FITS_SUFFIXES"]
