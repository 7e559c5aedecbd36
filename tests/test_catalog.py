"""Hipparcos-2 catalogue: counts, known stars, proper motion, cache."""

import numpy as np
import pytest

from startrack import catalog as cat
from startrack.catalog import load_catalog, propagate_proper_motion, radec_to_vectors, vectors_to_radec
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad


def test_counts_at_magnitude_limits():
    # Hipparcos-2 Hp magnitudes: 1,471 stars at Hp <= 5.0
    assert len(load_catalog(5.0)) == 1471
    assert len(load_catalog(6.0)) == 4559
    assert len(load_catalog(-10.0)) == 0


def test_brightest_first_and_unit_vectors():
    c = load_catalog(5.0)
    assert np.all(np.diff(c.mag) >= 0)
    assert np.allclose(np.linalg.norm(c.vectors_icrs, axis=1), 1.0)
    assert c.hip[0] == 32349  # Sirius is the brightest star in Hp


@pytest.mark.parametrize(
    "hip, ra_deg, dec_deg, tol_arcsec",
    [
        # SIMBAD ICRS J2000 positions (epoch 2000)
        (32349, 101.287155, -16.716116, 2.0),  # Sirius: large proper motion (-546, -1223 mas/yr)
        (11767, 37.954561, 89.264109, 2.0),  # Polaris
        (91262, 279.234735, 38.783689, 2.0),  # Vega
    ],
)
def test_known_star_positions_at_j2000(hip, ra_deg, dec_deg, tol_arcsec):
    c = load_catalog(3.0, epoch_jyear=2000.0)
    i = c.index_of(hip)
    ref = radec_to_vectors(np.radians(ra_deg), np.radians(dec_deg))
    sep = angle_between_rad(ref, c.vectors_icrs[i]) * ARCSEC_PER_RAD
    assert sep < tol_arcsec


def test_proper_motion_is_applied():
    # Sirius moves ~1.34 arcsec/yr: between J1991.25 and J2025 about 45 arcsec
    a = load_catalog(0.0, epoch_jyear=1991.25)
    b = load_catalog(0.0, epoch_jyear=2025.0)
    i = a.index_of(32349)
    sep = angle_between_rad(a.vectors_icrs[i], b.vectors_icrs[i]) * ARCSEC_PER_RAD
    assert 44.0 < sep < 46.0


def test_propagate_zero_motion_and_roundtrip():
    ra = np.array([0.1, 3.0, 6.0])
    dec = np.array([-1.2, 0.0, 1.3])
    r2, d2 = propagate_proper_motion(ra, dec, np.zeros(3), np.zeros(3), 50.0)
    assert np.allclose(r2, ra) and np.allclose(d2, dec)
    r3, d3 = vectors_to_radec(radec_to_vectors(ra, dec))
    assert np.allclose(r3, ra) and np.allclose(d3, dec)


def test_corrupt_cache_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    first = cat.load_raw_catalog()
    files = list(tmp_path.glob("hip2-*.npz"))
    assert len(files) == 1
    files[0].write_bytes(b"not a zip file")
    again = cat.load_raw_catalog()
    assert np.array_equal(first["hip"], again["hip"])
    with np.load(files[0]) as z:  # rewritten, valid
        assert z["hip"].shape == first["hip"].shape


def test_bad_arguments():
    with pytest.raises(ValueError, match="mag_limit"):
        load_catalog(float("nan"))
    with pytest.raises(ValueError, match="epoch"):
        load_catalog(5.0, epoch_jyear=20.0)
    with pytest.raises(KeyError, match="HIP 1 "):
        load_catalog(2.0).index_of(1)


def test_rows_of_matches_a_scan_and_rejects_unknown_hip():
    c = load_catalog(4.0)
    rng = np.random.default_rng(0)
    hips = rng.choice(c.hip, 50)
    assert np.array_equal(c.rows_of(hips), [int(np.flatnonzero(c.hip == h)[0]) for h in hips])
    assert c.index_of(int(hips[0])) == c.rows_of(hips[:1])[0]
    with pytest.raises(KeyError, match="HIP \\[1\\]"):
        c.rows_of([int(hips[0]), 1])
    d, i = c.tree.query(c.vectors_icrs[:5])
    assert np.array_equal(i, np.arange(5)) and c.tree is c.tree


def _hand_catalog(hip):
    hip = np.asarray(hip, np.int64)
    n = hip.size
    v = np.tile([0.0, 0.0, 1.0], (n, 1))
    return cat.Catalog(hip, np.zeros(n), np.zeros(n), np.arange(n, dtype=float), v, 2000.0, 9.0)


@pytest.mark.parametrize(
    "hip",
    [
        [5, 3, 9, 3, 0, 120404],  # a HIP number twice (its first row), 0, the last Hipparcos number
        [7, -4, 2],  # a negative number: no table, the sorted search
        [11, cat.HIP_TABLE_MAX, 3],  # beyond the table's range: the sorted search
    ],
)
def test_rows_of_table_and_search_agree_with_a_scan(hip):
    """The table look-up (HIP numbers in [0, HIP_TABLE_MAX)) and the sorted search give a scan's first row of
    each number; absent numbers (negative, beyond the largest, between) are named in the KeyError."""
    c = _hand_catalog(hip)
    assert (c._hip_table is not None) == (min(hip) >= 0 and max(hip) < cat.HIP_TABLE_MAX)
    ask = np.array(hip[::-1] + hip[:2])
    assert np.array_equal(c.rows_of(ask), [hip.index(h) for h in ask])
    assert c.rows_of(ask).dtype == np.int64 and c.rows_of([]).shape == (0,)
    for absent in (-1, 1, max(hip) + 1, 10**12):
        with pytest.raises(KeyError, match=rf"HIP \[{absent}\]"):
            c.rows_of([hip[0], absent])


def test_vectors_of_matches_rows_and_names_missing_hip():
    c = load_catalog(4.0)
    hips = np.random.default_rng(1).choice(c.hip, 20)
    v = c.vectors_of(hips)
    assert v.shape == (20, 3)
    for h, row in zip(hips, v):
        assert np.array_equal(row, c.vectors_icrs[int(np.flatnonzero(c.hip == h)[0])])
    assert c.vectors_of(np.zeros(0, np.int64)).shape == (0, 3)
    assert c.vectors_of([]).shape == (0, 3)
    assert np.array_equal(c.vectors_of(int(hips[0])), v[:1])  # a scalar gives one row
    assert np.array_equal(c.vectors_of(hips.astype(float)), v)  # integral floats are HIP numbers too
    with pytest.raises(KeyError, match=r"HIP \[1, 2\] not in this catalogue"):
        c.vectors_of([int(hips[0]), 1, 2])
    with pytest.raises(KeyError, match="and 2 more"):
        c.vectors_of([1, 2, 3, 4, 5, 6, 7])
    with pytest.raises(ValueError, match=r"integers, got \[12.5\]"):
        c.vectors_of([int(hips[0]), 12.5])
    with pytest.raises(ValueError, match="integers"):
        c.vectors_of(["HIP 1"])


def test_cached_catalogue_is_read_once_and_shared_read_only(tmp_path, monkeypatch):
    """Later reads of an unchanged cache file share the first read's arrays (read-only); a rewritten file
    is read again."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    first = cat.load_raw_catalog()  # parses hip2.dat and writes the cache
    a, b = cat.load_raw_catalog(), cat.load_raw_catalog()
    assert a is not b and all(a[k] is b[k] for k in a)
    assert not any(v.flags.writeable for v in a.values())
    assert all(np.array_equal(first[k], a[k]) for k in a)
    with pytest.raises(ValueError):
        a["mag"][0] = 0.0
    a["mag"] = None  # the dict is the caller's own
    assert cat.load_raw_catalog()["mag"] is b["mag"]
    (f,) = tmp_path.glob("hip2-*.npz")
    cat.atomic_write_npz(f, version=np.int64(cat.CACHE_VERSION), **{k: v[:10] for k, v in first.items()})
    assert cat.load_raw_catalog()["hip"].size == 10  # a changed file is read again


def _catalogue_arrays(c):
    return {n: getattr(c, n) for n in ("hip", "ra_rad", "dec_rad", "mag", "vectors_icrs", "b_v")}


def test_cut_catalogue_from_its_cache_equals_the_cut(tmp_path, monkeypatch):
    """A catalogue read back from its cache file holds the bytes of the one cut from the raw catalogue; each limit
    and epoch has its own file; a corrupt or truncated file is cut again and rewritten."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    built = load_catalog(5.5, 2025.0)  # cut, then written
    (f,) = tmp_path.glob("catalog-*.npz")
    fresh = load_catalog(5.5, 2025.0, use_cache=False)
    read = load_catalog(5.5, 2025.0)
    for c in (built, read):
        assert c.mag_limit == 5.5 and c.epoch_jyear == 2025.0
        for name, a in _catalogue_arrays(c).items():
            b = getattr(fresh, name)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    other = load_catalog(5.5, 2000.0)  # another epoch: another file, other positions
    assert len(list(tmp_path.glob("catalog-*.npz"))) == 2
    assert np.array_equal(other.hip, read.hip) and not np.array_equal(other.vectors_icrs, read.vectors_icrs)
    assert len(load_catalog(4.0)) == len(load_catalog(4.0, use_cache=False)) < len(read)
    assert len(list(tmp_path.glob("catalog-*.npz"))) == 3
    for bad in (b"not a zip file", None):
        if bad is None:  # a valid archive whose arrays disagree in length
            arrays = {**_catalogue_arrays(fresh), "hip": fresh.hip[:3]}
            cat.atomic_write_npz(f, version=np.int64(cat.CUT_CACHE_VERSION), **arrays)
        else:
            f.write_bytes(bad)
        again = load_catalog(5.5, 2025.0)
        assert again.vectors_icrs.tobytes() == fresh.vectors_icrs.tobytes()
        assert load_catalog(5.5, 2025.0).hip.size == fresh.hip.size  # rewritten valid


def test_cut_catalogue_in_a_read_only_cache_folder(tmp_path, monkeypatch, capsys):
    """A cache folder that refuses writes: the catalogue is still cut (a notice says the file was not written)."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat.load_raw_catalog()  # the raw cache, written while the folder was writable

    def refuse(*a, **k):
        raise PermissionError(13, "Read-only file system")

    monkeypatch.setattr("startrack.io_util.tempfile.mkstemp", refuse)
    c = load_catalog(4.5)
    assert c.hip.size == len(load_catalog(4.5, use_cache=False))
    assert "could not write the cache file" in capsys.readouterr().err
    assert not list(tmp_path.glob("catalog-*.npz"))


def test_raw_magnitudes_are_the_raw_catalogues(tmp_path, monkeypatch):
    """Read alone from the cache, from the memo, or parsed when the cache is absent: ``load_raw_catalog()["mag"]``."""
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    mags = cat.raw_magnitudes()  # no cache yet: parsed (and cached)
    ref = cat.load_raw_catalog(use_cache=False)["mag"]
    assert mags.tobytes() == ref.tobytes() and mags.size == 117955
    cat._RAW_MEMO.clear()
    alone = cat.raw_magnitudes()  # read alone from the file
    assert alone.tobytes() == ref.tobytes() and not alone.flags.writeable
    assert cat.raw_magnitudes() is alone
    (f,) = tmp_path.glob("hip2-*.npz")
    f.write_bytes(b"corrupt")
    assert cat.raw_magnitudes().tobytes() == ref.tobytes()  # parsed again


def test_default_mag_limit_is_the_sorted_magnitudes_element():
    """The limit at which the field holds the stated stars on average: element n_sky of the sorted magnitudes
    (a brute-force sort beside the partition), rounded to 0.05 mag and clipped."""
    from startrack.app.solver_config import default_mag_limit
    from startrack.camera import Camera

    mags = np.sort(cat.load_raw_catalog()["mag"])
    for f_px, stars in ((1500.0, 22.0), (3000.0, 12.0), (800.0, 22.0)):
        cam = Camera.pinhole(f_px, 1024, 1024)
        fov = cam.fov_deg()
        n_sky = stars * 4 * np.pi / (np.radians(fov["horizontal"]) * np.radians(fov["vertical"]))
        want = round(float(np.clip(np.round(mags[int(min(n_sky, mags.size - 1))] / 0.05) * 0.05, 4.0, 8.0)), 2)
        assert default_mag_limit(cam, stars_per_fov=stars) == want
