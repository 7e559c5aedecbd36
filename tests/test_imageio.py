"""startrack.imageio: grey float images from PNG/TIFF/FITS/.npy files, clear errors for bad files."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from startrack.imageio import load_image, read_image, to_grey


def _pattern(dtype, shape=(37, 53)):
    rng = np.random.default_rng(0)
    hi = np.iinfo(dtype).max if np.dtype(dtype).kind in "ui" else 1.0
    a = rng.uniform(0, hi, shape)
    return a.astype(dtype)


@pytest.mark.parametrize("suffix", [".png", ".tiff", ".tif"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_mono_round_trip(tmp_path, suffix, dtype):
    a = _pattern(dtype)
    a[3, 7] = np.iinfo(dtype).max
    p = tmp_path / f"img{suffix}"
    assert cv2.imwrite(str(p), a)
    im = load_image(p)
    assert im.pixels.dtype == np.float32 and im.pixels.shape == a.shape
    np.testing.assert_array_equal(im.pixels, a.astype(np.float32))
    assert im.full_scale_adu == float(np.iinfo(dtype).max)
    assert im.dtype == np.dtype(dtype).name and im.channels == 1
    np.testing.assert_array_equal(read_image(str(p)), im.pixels)


@pytest.mark.parametrize("suffix", [".png", ".tiff"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_rgb_is_channel_mean(tmp_path, suffix, dtype):
    rgb = np.stack([_pattern(dtype), _pattern(dtype)[::-1], _pattern(dtype)[:, ::-1]], axis=2)
    p = tmp_path / f"rgb{suffix}"
    assert cv2.imwrite(str(p), rgb[:, :, ::-1])  # OpenCV writes BGR
    im = load_image(p)
    assert im.channels == 3
    np.testing.assert_allclose(im.pixels, rgb.astype(np.float64).mean(axis=2), rtol=1e-6)


def _float_channel_mean(a):
    """The colour mean as a float32 copy of the three channels gives it (the reference of to_grey)."""
    return a[:, :, :3].astype(np.float32).mean(axis=2, dtype=np.float32)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int8, np.int16])
@pytest.mark.parametrize("channels", [3, 4])
def test_integer_colour_mean_is_the_float_mean_bit_for_bit(dtype, channels):
    """8- and 16-bit colour is summed a channel at a time: the same float32 values as the mean of a float32
    copy of the channels, on random samples, the extremes, strided views and Fortran order."""
    info = np.iinfo(dtype)
    a = np.random.default_rng(3).integers(info.min, info.max, (41, 67, channels), endpoint=True).astype(dtype)
    a[0, :, :] = info.max
    a[1, :, :] = info.min
    for view in (a, a[::2, 1::3], np.asfortranarray(a)):
        g = to_grey(view)
        assert g.dtype == np.float32 and g.shape == view.shape[:2]
        np.testing.assert_array_equal(g, _float_channel_mean(view))


def test_colour_file_grey_is_the_mean_of_its_rgb_samples(tmp_path):
    """load_image leaves OpenCV's B, G, R order as it is for 8- and 16-bit files (their sum is exact);
    read_samples still gives R, G, B; the grey is the float32 mean of those, bit for bit."""
    from startrack.imageio import read_samples

    for dtype in (np.uint8, np.uint16):
        rgb = np.stack([_pattern(dtype), _pattern(dtype)[::-1], np.zeros_like(_pattern(dtype))], axis=2)
        p = tmp_path / f"rgb_{np.dtype(dtype).name}.png"
        assert cv2.imwrite(str(p), rgb[:, :, ::-1])  # OpenCV writes BGR
        samples = read_samples(p)
        np.testing.assert_array_equal(samples, rgb)
        np.testing.assert_array_equal(read_image(p), _float_channel_mean(rgb))


def test_grey_stored_as_rgb_keeps_values(tmp_path):
    g = _pattern(np.uint8)
    p = tmp_path / "grey_rgb.png"
    assert cv2.imwrite(str(p), np.repeat(g[:, :, None], 3, axis=2))
    np.testing.assert_array_equal(read_image(p), g.astype(np.float32))


def test_rgba_drops_alpha(tmp_path):
    g = _pattern(np.uint8)
    rgba = np.dstack([g, g, g, np.full_like(g, 7)])
    p = tmp_path / "rgba.png"
    assert cv2.imwrite(str(p), rgba)
    np.testing.assert_array_equal(read_image(p), g.astype(np.float32))


def test_float_tiff_and_npy(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    a = _pattern(np.float32) * 1234.5
    p = tmp_path / "f.tiff"
    tifffile.imwrite(p, a)
    im = load_image(p)
    np.testing.assert_allclose(im.pixels, a)
    assert im.full_scale_adu is None
    q = tmp_path / "a.npy"
    np.save(q, a.astype(np.float64))
    np.testing.assert_allclose(read_image(q), a, rtol=1e-6)


def test_to_grey_shapes():
    g = np.arange(12, dtype=np.uint16).reshape(3, 4)
    np.testing.assert_array_equal(to_grey(g), g)
    np.testing.assert_array_equal(to_grey(g[:, :, None]), g)
    np.testing.assert_array_equal(to_grey(np.dstack([g, g * 0])), g)  # grey + alpha
    with pytest.raises(ValueError):
        to_grey(np.zeros((3, 4, 5)))
    with pytest.raises(ValueError):
        to_grey(np.zeros(5))


def test_missing_file_names_it(tmp_path):
    p = tmp_path / "nope.png"
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_image(p)


@pytest.mark.parametrize(
    "name, data",
    [("junk.png", b"\x89PNG but not really"), ("empty.tiff", b""), ("text.jpg", b"hello"), ("bad.npy", b"not numpy")],
)
def test_unreadable_file_names_it(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(ValueError, match=name):
        read_image(p)


def test_npy_of_wrong_shape_or_type(tmp_path):
    p = tmp_path / "v.npy"
    np.save(p, np.zeros(10))
    with pytest.raises(ValueError, match="v.npy"):
        read_image(p)
    q = tmp_path / "s.npy"
    np.save(q, np.array([["a", "b"]]))
    with pytest.raises(ValueError, match="s.npy"):
        read_image(q)


def test_fits(tmp_path):
    p = tmp_path / "frame.fits"
    try:
        from astropy.io import fits
    except ImportError:
        p.write_bytes(b"SIMPLE  =                    T" + b" " * 2850)
        with pytest.raises(ValueError, match="astropy"):
            read_image(p)
        return
    a = _pattern(np.uint16)
    fits.PrimaryHDU(a).writeto(p)
    np.testing.assert_array_equal(read_image(p), a.astype(np.float32))


def test_real_frames_read():
    d = os.environ.get("STARTRACK_REAL_DATA")
    if not d or not Path(d).is_dir():
        pytest.skip("STARTRACK_REAL_DATA is not set (path of ../shared/real)")
    tiffs = sorted(Path(d).glob("esa_tetra3/*.tiff"))
    pngs = sorted(Path(d).glob("openstartracker/*/*.png"))
    if not tiffs or not pngs:
        pytest.skip("real frames missing")
    t = load_image(tiffs[0])
    assert t.pixels.shape == (768, 1024) and t.dtype == "uint16" and t.channels == 1
    p = load_image(pngs[0])
    assert p.pixels.shape == (1040, 1392) and p.dtype == "uint8" and p.channels == 3
    assert 0 <= p.pixels.min() and p.pixels.max() <= 255


# ---- headers, read before decoding (the memory budget of startrack.limits) ----------------
@pytest.mark.parametrize("suffix", [".png", ".tiff", ".npy", ".fits", ".jpg"])
@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_header_matches_decoded_image(tmp_path, suffix, channels, dtype):
    from startrack.imageio import read_image_header

    if suffix == ".jpg" and (dtype != np.uint8 or channels == 4):
        pytest.skip("JPEG is 8-bit grey or RGB")
    if suffix == ".fits" and channels != 1:
        pytest.skip("FITS frames here are grey")
    shape = (37, 53) if channels == 1 else (37, 53, channels)
    a = _pattern(dtype, shape)
    p = tmp_path / f"img{suffix}"
    if suffix == ".npy":
        np.save(p, a)
    elif suffix == ".fits":
        fits = pytest.importorskip("astropy.io.fits")
        a = a.astype(np.int16) if dtype == np.uint8 else a.astype(np.float32)  # BITPIX 16 and -32
        fits.PrimaryHDU(a).writeto(p)
    else:
        assert cv2.imwrite(str(p), a)
    h = read_image_header(p)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if suffix in (".png", ".tiff", ".jpg") else None
    if raw is None:
        raw = np.load(p) if suffix == ".npy" else a
    assert (h.width_px, h.height_px) == (raw.shape[1], raw.shape[0])
    assert h.channels == (1 if raw.ndim == 2 else raw.shape[2])
    assert h.bytes_per_sample == raw.dtype.itemsize
    assert load_image(p).channels == h.channels


def test_unrecognised_file_has_no_header_and_still_fails_clearly(tmp_path):
    from startrack.imageio import read_image_header

    p = tmp_path / "junk.png.txt"
    p.write_bytes(b"not an image at all")
    assert read_image_header(p) is None
    with pytest.raises(ValueError, match="cannot read as an image"):
        load_image(p)


def test_truncated_png_header_is_a_clear_error(tmp_path):
    p = tmp_path / "cut.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(ValueError, match="not a valid PNG"):
        load_image(p)


def test_png_exif_chunk_scan(tmp_path):
    """A PNG's chunk headers say whether it can hold EXIF: none, a text chunk, a truncated file; the mapped
    scan and the chunk-by-chunk reader agree."""
    import struct
    import zlib

    import cv2

    from startrack import imageio as io_mod

    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), np.arange(64 * 64, dtype=np.uint16).reshape(64, 64))
    data = plain.read_bytes()
    body = b"Comment\x00hello"
    chunk = struct.pack(">I4s", len(body), b"tEXt") + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    text = tmp_path / "text.png"
    text.write_bytes(data[:-12] + chunk + data[-12:])  # before IEND
    cut = tmp_path / "cut.png"
    cut.write_bytes(data[: len(data) // 2])
    not_png = tmp_path / "x.png"
    not_png.write_bytes(b"GIF89a" + bytes(20))
    expect = {plain: True, text: False, cut: False, not_png: False}
    for path, want in expect.items():
        assert io_mod._png_without_exif(path) is want, path.name
        with open(path, "rb") as f:
            if f.read(8) == io_mod._PNG_SIGNATURE:
                assert io_mod._png_chunks_without_exif(f) is want, path.name
    assert cv2.imread(str(text), cv2.IMREAD_UNCHANGED).shape == (64, 64)  # a valid PNG
