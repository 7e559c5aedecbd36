"""Reading star-tracker frames as grey float images.

Reads 8- and 16-bit PNG and TIFF (mono, grey+alpha, RGB or RGBA; colour is
converted to grey as the mean of the colour channels, so a grey image stored
as RGB keeps its values), float TIFF, ``.npy`` arrays, and FITS when
``astropy`` is installed (optional). Pixel values stay in the file's ADU: no
rescaling. Pixel convention (docs/architecture.md): ``image[y, x]``, x the column, y the
row, (0, 0) the centre of the top-left pixel.

Before anything is decoded, the file's header (PNG IHDR, TIFF tags, FITS
header, ``.npy`` header, JPEG and other formats through Pillow's lazy
``Image.open``) gives its size, channels and sample size, and an image that
would need more memory than the budget of :mod:`startrack.limits` is refused
with a ``ValueError`` (:func:`read_image_header`, :func:`check_image_file`).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from startrack.limits import check_image_size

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
    if _sums_exactly(a):
        return _integer_channel_mean(a)
    return a[:, :, :3].astype(np.float32).mean(axis=2, dtype=np.float32)


def _integer_channel_mean(a: np.ndarray) -> np.ndarray:
    """The float32 mean of the first three channels of an 8- or 16-bit (H, W, C) array, one channel at a time.

    Bit for bit ``a[:, :, :3].astype(np.float32).mean(axis=2, dtype=np.float32)``: the sum of three such
    samples is an integer below 2²⁴, exact in float32 in any order, and both divide that sum by 3 in
    float32. It needs one float32 plane where the channels' float32 copy takes three (17 MB of fresh
    memory a 1392 × 1040 colour frame, which the next frame's read would hold while the last one is
    identified).
    """
    out = a[:, :, 0].astype(np.float32)
    out += a[:, :, 1]
    out += a[:, :, 2]
    out /= np.float32(3.0)
    return out


def load_image(path) -> LoadedImage:
    """Read an image file into a :class:`LoadedImage` (grey float32 pixels plus range info).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file cannot be decoded as an image, or its header declares an image over the
        memory budget of :mod:`startrack.limits` (the message names the file).
    """
    p = Path(path)
    raw, bgr = _decoded_samples(p)
    if bgr and not _sums_exactly(raw):  # the colour mean sums channels in R, G, B order (see to_grey)
        raw = _bgr_to_rgb(raw)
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


def read_samples(path) -> np.ndarray:
    """The file's samples as stored, before any conversion to grey: (H, W) or (H, W, C) (colour in R, G, B order).

    Raises FileNotFoundError or ValueError as :func:`load_image` does.
    """
    raw, bgr = _decoded_samples(Path(path))
    return _bgr_to_rgb(raw) if bgr else raw


def _decoded_samples(p: Path) -> tuple[np.ndarray, bool]:
    """``(samples, bgr)``: :func:`read_samples`'s array before its colour is put in R, G, B order (``bgr``:
    OpenCV's B, G, R(, A) order, left for the caller; a grey image's channels are never reordered)."""
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such image file")
    check_image_file(p)
    name = p.name.lower()
    if name.endswith(FITS_SUFFIXES):
        return _read_fits(p), False
    if name.endswith(".npy"):
        try:
            return np.load(p, allow_pickle=False), False
        except Exception as exc:
            raise ValueError(f"{p}: not a readable .npy array ({exc})") from None
    return _read_with_opencv(p)


def _sums_exactly(a: np.ndarray) -> bool:
    """Whether :func:`to_grey` sums ``a``'s colour channels exactly (8- and 16-bit integers), so their order
    does not matter."""
    return a.dtype.kind in "ui" and a.dtype.itemsize <= 2


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    """OpenCV's B, G, R(, A) channels in R, G, B(, A) order (a copy); other arrays as they are."""
    if img.ndim == 3 and img.shape[2] >= 3:
        return img[:, :, [2, 1, 0] + list(range(3, img.shape[2]))]
    return img


def read_image(path) -> np.ndarray:
    """Read an image file as an (H, W) float32 grey array in the file's ADU (see :func:`load_image`)."""
    return load_image(path).pixels


@dataclass(frozen=True)
class ImageHeader:
    """What a file's header says about its image, read without decoding the pixels.

    Attributes
    ----------
    width_px, height_px : int
        Image size, pixels.
    channels : int
        Samples per pixel as decoded (a palette PNG decodes to 3).
    bytes_per_sample : int
        1 (8-bit), 2 (16-bit), 4 (32-bit or float32), 8 (float64).
    """

    width_px: int
    height_px: int
    channels: int
    bytes_per_sample: int


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # colour type -> channels as decoded (palette -> RGB)
_PIL_MODES = {
    "1": (1, 1),
    "L": (1, 1),
    "P": (3, 1),
    "LA": (2, 1),
    "La": (2, 1),
    "PA": (4, 1),
    "RGB": (3, 1),
    "RGBA": (4, 1),
    "RGBa": (4, 1),
    "RGBX": (4, 1),
    "CMYK": (4, 1),
    "YCbCr": (3, 1),
    "LAB": (3, 1),
    "HSV": (3, 1),
    "I": (1, 4),
    "F": (1, 4),
}


def read_image_header(path) -> ImageHeader | None:
    """The image size and sample layout declared by the file's header, without decoding it.

    PNG (IHDR chunk), TIFF (tifffile's page tags), FITS (astropy header), ``.npy``
    (array header); other formats (JPEG...) through Pillow's lazy ``Image.open``.
    None when the format is not recognised (decoding then reports the error).
    """
    p = Path(path)
    name = p.name.lower()
    if name.endswith(FITS_SUFFIXES):
        return _fits_header(p)
    if name.endswith(".npy"):
        return _npy_header(p)
    with open(p, "rb") as fh:
        head = fh.read(33)
    if head.startswith(_PNG_SIGNATURE):
        return _png_header(head, p)
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return _tiff_header(p)
    return _pil_header(p)


def check_image_file(path) -> ImageHeader | None:
    """Read the header of ``path`` and refuse (``ValueError``) an image over the memory budget.

    Returns the header (None for an unrecognised format, which is left to the decoder).
    """
    p = Path(path)
    h = read_image_header(p)
    if h is not None:
        check_image_size(h.width_px, h.height_px, h.channels, h.bytes_per_sample, name=str(p))
    return h


def _png_header(head: bytes, p: Path) -> ImageHeader:
    import struct

    if len(head) < 29 or head[12:16] != b"IHDR":
        raise ValueError(f"{p}: not a valid PNG file (no IHDR chunk)")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if colour not in _PNG_CHANNELS or width == 0 or height == 0:
        raise ValueError(f"{p}: not a valid PNG file (size {width}x{height}, colour type {colour})")
    return ImageHeader(width, height, _PNG_CHANNELS[colour], 2 if depth == 16 else 1)


def _tiff_header(p: Path) -> ImageHeader | None:
    import tifffile

    try:
        with tifffile.TiffFile(p) as tif:
            page = tif.pages[0]
            shape, dtype = tuple(page.shape), np.dtype(page.dtype)
    except Exception:
        return None  # the decoders say what is wrong
    return _header_from_shape(shape, dtype.itemsize)


def _header_from_shape(shape: tuple, itemsize: int) -> ImageHeader | None:
    if len(shape) < 2:
        return None
    if len(shape) == 2:
        return ImageHeader(int(shape[1]), int(shape[0]), 1, int(itemsize))
    if len(shape) == 3 and shape[0] in (3, 4) and shape[2] not in (3, 4):  # planar (C, H, W)
        return ImageHeader(int(shape[2]), int(shape[1]), int(shape[0]), int(itemsize))
    return ImageHeader(int(shape[1]), int(shape[0]), int(np.prod(shape[2:])), int(itemsize))


def _npy_header(p: Path) -> ImageHeader | None:
    try:
        arr = np.load(p, mmap_mode="r", allow_pickle=False)  # maps the file: reads the header only
        shape, itemsize = tuple(arr.shape), arr.dtype.itemsize
        del arr
    except Exception:
        return None
    return _header_from_shape(shape, itemsize)


def _fits_header(p: Path) -> ImageHeader | None:
    try:
        from astropy.io import fits

        with fits.open(p, memmap=True, lazy_load_hdus=True) as hdul:
            for hdu in hdul:
                hdr = hdu.header
                naxis = int(hdr.get("NAXIS", 0))
                dims = [int(hdr.get(f"NAXIS{i}", 0)) for i in range(1, naxis + 1)]
                if naxis >= 2 and all(d > 0 for d in dims):
                    shape = tuple(reversed(dims))  # numpy order (..., H, W)
                    itemsize = abs(int(hdr.get("BITPIX", 16))) // 8
                    if naxis == 2:
                        return ImageHeader(dims[0], dims[1], 1, itemsize)
                    return ImageHeader(dims[0], dims[1], int(np.prod(shape[:-2])), itemsize)
    except Exception:
        return None  # astropy missing or not FITS: the reader says so
    return None


def _pil_header(p: Path) -> ImageHeader | None:
    try:
        from PIL import Image
    except ImportError:
        return None
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # the budget decides, not Pillow's decompression-bomb guard
    try:
        with Image.open(p) as im:  # lazy: reads the header only
            width, height, mode = im.size[0], im.size[1], im.mode
    except Exception:
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = old
    channels, nbytes = _PIL_MODES.get(mode, (1, 2) if mode.startswith("I;16") else (4, 1))
    return ImageHeader(int(width), int(height), channels, nbytes)


def _read_with_opencv(p: Path) -> tuple[np.ndarray, bool]:
    """``(samples, bgr)`` of a file OpenCV decodes (colour in its B, G, R order: ``bgr`` True), else tifffile."""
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
            raise ValueError(
                f"{p}: cannot read as an image (expected PNG or TIFF, 8/16-bit, mono or RGB; FITS needs astropy)"
            )
        return img, False
    return img, img.ndim == 3 and img.shape[2] >= 3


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


# ---- observation time ---------------------------------------------------------------
_EXIF_DATETIME_ORIGINAL = 0x9003  # in the Exif sub-IFD
_EXIF_SUBSEC_ORIGINAL = 0x9291
_EXIF_IFD = 0x8769
_EXIF_DATETIME = 0x0132  # IFD0 DateTime (last change), used when DateTimeOriginal is absent


def read_image_time(path) -> str | None:
    """The observation time an image file records, as ISO 8601 UTC text (``"2025-03-20T12:00:00"``).

    - FITS: the ``DATE-OBS`` card (astropy header), with ``TIME-OBS`` when ``DATE-OBS`` holds the
      date only; a ``TIMESYS`` other than UTC (e.g. ``TT``) is converted to UTC with astropy.
    - JPEG, TIFF and other Pillow formats: EXIF ``DateTimeOriginal`` (with ``SubSecTimeOriginal``),
      else the IFD0 ``DateTime``. EXIF stores no time zone: the time is taken as UTC, so a camera
      clock set to local time gives a time off by the zone offset.

    FITS ``DATE-OBS`` is usually the start of the exposure; for aberration the difference from
    mid-exposure is immaterial (Earth's velocity turns by ~1° a day).

    Parameters
    ----------
    path : str or Path
        An image file.

    Returns
    -------
    str or None
        The time (see :func:`startrack.aberration.format_obstime`), or None when the file records
        none (PNG, ``.npy``, a FITS without ``DATE-OBS``, a JPEG without EXIF).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ValueError
        If the file records a time that is not a valid date and time (the message names the file and
        the value).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such image file")
    name = p.name.lower()
    if name.endswith(FITS_SUFFIXES):
        return _fits_time(p)
    if name.endswith(".npy"):
        return None
    return _exif_time(p)


def _fits_time(p: Path) -> str | None:
    try:
        from astropy.io import fits
    except ImportError:
        raise ValueError(f"{p}: reading FITS needs astropy (pip install 'startrack[fits]')") from None
    try:
        with fits.open(p, memmap=True, lazy_load_hdus=True) as hdul:
            hdr = next((h.header for h in hdul if "DATE-OBS" in h.header), None)
            if hdr is None:
                return None
            date, tod, timesys = hdr["DATE-OBS"], hdr.get("TIME-OBS"), str(hdr.get("TIMESYS", "UTC")).strip()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read as FITS ({exc})") from None
    text = str(date).strip()
    if "T" not in text and tod is not None:
        text = f"{text}T{str(tod).strip()}"
    return _to_utc_text(text, timesys, f"{p}: DATE-OBS")


def _to_utc_text(text: str, timesys: str, what: str) -> str:
    from startrack.aberration import format_obstime

    if timesys.upper() in ("UTC", ""):
        try:
            return format_obstime(text)
        except ValueError:
            raise ValueError(f"{what} = {text!r} is not an ISO 8601 date and time") from None
    from astropy.time import Time

    try:
        t = Time(text, format="isot", scale=timesys.lower()).utc
    except ValueError as exc:
        raise ValueError(f"{what} = {text!r} (TIMESYS {timesys!r}) is not a time astropy reads ({exc})") from None
    return format_obstime(t.to_datetime())


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG chunks from which Pillow reads EXIF (eXIf, or a "Raw profile type exif" / XMP text chunk)
_PNG_EXIF_CHUNKS = (b"eXIf", b"tEXt", b"zTXt", b"iTXt")


def _png_without_exif(p: Path) -> bool:
    """Whether ``p`` is a PNG with none of the chunks EXIF can come from (chunk headers only are read).

    Pillow's ``getexif`` decodes the whole image to look for EXIF after the pixels (13-16 ms a frame);
    a PNG that has no such chunk records no time, and needs neither that nor Pillow. The headers are
    read from the file mapped into memory (a frame holds ~100 chunks: a seek and a read each otherwise).
    """
    import mmap

    with open(p, "rb") as f:
        if f.read(8) != _PNG_SIGNATURE:
            return False
        try:
            data = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # not mappable (a pipe, a special file): read the headers one by one
            return _png_chunks_without_exif(f)
    with data:
        pos, end = 8, len(data)
        while pos + 8 <= end:
            length, kind = struct.unpack_from(">I4s", data, pos)
            if kind == b"IEND":
                return True
            if kind in _PNG_EXIF_CHUNKS:
                return False
            pos += 12 + length  # header, data and CRC
    return False  # truncated: let Pillow decide


def _png_chunks_without_exif(f) -> bool:
    """:func:`_png_without_exif` on an open file positioned after the signature."""
    while len(head := f.read(8)) == 8:
        length, kind = struct.unpack(">I4s", head)
        if kind == b"IEND":
            return True
        if kind in _PNG_EXIF_CHUNKS:
            return False
        f.seek(length + 4, 1)  # data and CRC
    return False


def _read_exif(p: Path):
    """The file's EXIF (Pillow's ``Image.Exif``), or None when it has none or Pillow cannot read it."""
    if _png_without_exif(p):
        return None
    try:
        from PIL import Image
    except ImportError:
        return None
    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # only the header is read
    try:
        with Image.open(p) as im:
            return im.getexif()
    except Exception:
        return None  # not an image Pillow knows: it records nothing we can read
    finally:
        Image.MAX_IMAGE_PIXELS = old


def _exif_time(p: Path) -> str | None:
    exif = _read_exif(p)
    if exif is None:
        return None
    sub = exif.get_ifd(_EXIF_IFD)
    raw, subsec = sub.get(_EXIF_DATETIME_ORIGINAL), sub.get(_EXIF_SUBSEC_ORIGINAL)
    if raw is None:
        raw, subsec = exif.get(_EXIF_DATETIME), None
    if raw is None:
        return None
    text = str(raw).strip().rstrip("\x00")
    if len(text) >= 19 and text[4] == ":" and text[7] == ":":  # EXIF "YYYY:MM:DD HH:MM:SS"
        text = f"{text[:4]}-{text[5:7]}-{text[8:10]}T{text[11:]}"
    if subsec is not None and str(subsec).strip().rstrip("\x00").isdigit():
        text += "." + str(subsec).strip().rstrip("\x00")
    return _to_utc_text(text, "UTC", f"{p}: EXIF DateTimeOriginal")


_EXIF_EXPOSURE_TIME = 0x829A  # in the Exif sub-IFD


def read_image_exposure_s(path) -> float | None:
    """The exposure time a file's header records, s: FITS ``EXPTIME`` (or ``EXPOSURE``), EXIF ``ExposureTime``.

    None when the file records none (PNG, a FITS or JPEG without it) or cannot be read; a value
    that is not a positive number is ignored (None).
    """
    p = Path(path)
    if not p.is_file():
        return None
    if p.name.lower().endswith(FITS_SUFFIXES):
        value = _fits_exposure(p)
    else:
        exif = _read_exif(p)
        value = None if exif is None else exif.get_ifd(_EXIF_IFD).get(_EXIF_EXPOSURE_TIME)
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


__all__ = [
    "LoadedImage",
    "ImageHeader",
    "load_image",
    "read_samples",
    "read_image",
    "read_image_header",
    "check_image_file",
    "to_grey",
    "read_image_time",
    "read_image_exposure_s",
    "FITS_SUFFIXES",
]
