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
