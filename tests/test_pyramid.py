"""Database cache, Pyramid pair database and the Pyramid algorithm (vector level)."""

import numpy as np
import pytest

from startrack.attitude import R_from_radec_roll, attitude_error_deg, random_attitudes, solve_wahba_svd
from startrack.camera import Camera
from startrack.catalog import Catalog, load_catalog, radec_to_vectors
from startrack.identify.cache import cache_path, cached_arrays
from startrack.identify.pairs import (
    build_pyramid_database,
    interstellar_angles_rad,
    load_or_build_pyramid_database,
    max_pair_angle_deg,
)
from startrack.identify.pyramid import identify_pyramid
from startrack.identify.result import fit_attitude
from startrack.render.vectors import observe_vectors

PAPER_CAMERA = dict(focal_length_mm=50.47, pixel_pitch_mm=0.018, width_px=1024, height_px=1024)


@pytest.fixture(scope="module")
def camera():
    return Camera.from_mm(**PAPER_CAMERA)


@pytest.fixture(scope="module")
def cat51():
    return load_catalog(5.10, 2000.0)


@pytest.fixture(scope="module")
def db51(cat51, camera):
    return build_pyramid_database(cat51, max_pair_angle_deg(camera))


# ---- the generic cache ------------------------------------------------------
def test_cache_builds_once_and_rebuilds_stale_or_corrupt(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(5), "b": np.eye(3)}

    key = {"catalog": "abc", "angle": 29.0, "arr": np.arange(3)}
    first = cached_arrays("demo", key, build)
    again = cached_arrays("demo", key, build)
    assert len(calls) == 1 and np.array_equal(again["a"], first["a"]) and np.array_equal(again["b"], np.eye(3))
    path = cache_path("demo", key, 1)
    assert path.is_file() and path.parent == tmp_path
    # a different key value or format version is another file: built again
    cached_arrays("demo", dict(key, angle=29.000001), build)
    cached_arrays("demo", key, build, version=2)
    assert len(calls) == 3
    # a corrupt (truncated) file is rebuilt and rewritten
    path.write_bytes(path.read_bytes()[:50])
    out = cached_arrays("demo", key, build)
    assert len(calls) == 4 and np.array_equal(out["a"], np.arange(5))
    cached_arrays("demo", key, build)
    assert len(calls) == 4
    # a file refused by the validator is rebuilt
    cached_arrays("demo", key, build, validate=lambda d: d["a"].size == 6)
    assert len(calls) == 5
    # a file whose stored key differs (e.g. copied under another name) is not trusted
    other = cache_path("demo", {"catalog": "xyz"}, 1)
    other.write_bytes(path.read_bytes())
    cached_arrays("demo", {"catalog": "xyz"}, build)
    assert len(calls) == 6
    # use_cache=False neither reads nor writes
    cached_arrays("nocache", key, build, use_cache=False)
    assert len(calls) == 7 and not cache_path("nocache", key, 1).exists()


def test_cache_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    with pytest.raises(ValueError, match="file-name stem"):
        cached_arrays("../evil", {}, lambda: {})
    with pytest.raises(TypeError, match="cache key values"):
        cached_arrays("x", {"obj": object()}, lambda: {})
    with pytest.raises(ValueError, match="must not start"):
        cached_arrays("x", {}, lambda: {"__k": np.zeros(1)})


# ---- the pair database ----------------------------------------------------------
def test_pair_database_matches_brute_force():
    cat = load_catalog(3.5, 2000.0)
    db = build_pyramid_database(cat, 25.0)
    v = cat.vectors_icrs
    i, j = np.triu_indices(len(cat), 1)
    ang = interstellar_angles_rad(v[i], v[j])
    keep = ang <= np.radians(25.0)
    want = {(int(a), int(b)) for a, b in zip(i[keep], j[keep])}
    got = {(int(a), int(b)) for a, b in db.pair_rows}
    assert got == want and db.n_pairs == len(want)
    assert np.all(np.diff(db.pair_angle_rad) >= 0)
    assert np.all(db.pair_rows[:, 0] < db.pair_rows[:, 1])
    np.testing.assert_allclose(
        db.pair_angle_rad, interstellar_angles_rad(v[db.pair_rows[:, 0]], v[db.pair_rows[:, 1]]), atol=1e-15
    )
    lo, hi = np.radians(10.0), np.radians(10.5)
    sel = db.pairs_in_range(lo, hi)
    assert {tuple(p) for p in sel.tolist()} == {(int(a), int(b)) for a, b, x in zip(i, j, ang) if lo <= x <= hi}


def test_pair_counts_of_the_paper_setup(camera):
    """Hipparcos-2 Hp <= 5.0 gives 75,980 pairs at 29.0 deg and 40,603 at 20.7 deg."""
    cat = load_catalog(5.0, 2000.0)
    assert len(cat) == 1471
    assert build_pyramid_database(cat, 29.0).n_pairs == 75980
    assert build_pyramid_database(cat, 20.7).n_pairs == 40603
    diag = max_pair_angle_deg(camera)
    assert round(diag, 1) == 29.0
    assert build_pyramid_database(cat, diag).n_pairs == 75800  # the exact diagonal, 28.959 deg


def test_database_cache_round_trip_and_corruption(cat51, tmp_path, monkeypatch):
    monkeypatch.setenv("STARTRACK_CACHE_DIR", str(tmp_path))
    cat = cat51.subset(np.arange(300))
    db1 = load_or_build_pyramid_database(cat, 20.0)
    files = list(tmp_path.glob("pyramid-pairs-*.npz"))
    assert len(files) == 1
    db2 = load_or_build_pyramid_database(cat, 20.0)
    assert np.array_equal(db1.pair_rows, db2.pair_rows) and np.array_equal(db1.kvector.K, db2.kvector.K)
    # overwritten in place here (the cache renames a new file over an old one), so its maps go first
    rows1 = np.array(db1.pair_rows)
    del db1, db2
    files[0].write_bytes(b"not a zip file")
    db3 = load_or_build_pyramid_database(cat, 20.0)
    assert np.array_equal(rows1, db3.pair_rows)
    assert files[0].stat().st_size > 100  # rewritten
    load_or_build_pyramid_database(cat, 21.0)
    load_or_build_pyramid_database(cat51.subset(np.arange(301)), 20.0)
    assert len(list(tmp_path.glob("pyramid-pairs-*.npz"))) == 3  # stale keys never reuse a file


def test_database_bad_input(cat51):
    for bad in (0.0, -3.0, 180.0, float("nan")):
        with pytest.raises(ValueError, match="max_angle_deg"):
            build_pyramid_database(cat51, bad)
    assert build_pyramid_database(cat51.subset(np.arange(1)), 20.0).n_pairs == 0


# ---- Pyramid on synthetic frames --------------------------------------------------
def _check_correct(res, obs):
    m = res.hip >= 0
    assert np.array_equal(res.hip[m], obs.hip[m]), "a wrong HIP was reported"
    return np.count_nonzero(m)


def test_noise_free_frames_identify_every_star(cat51, db51, camera):
    rng = np.random.default_rng(11)
    for R in random_attitudes(rng, 5):
        obs = observe_vectors(cat51, R, camera, camera, 0.0, rng)
        res = identify_pyramid(obs.vectors_cam, db51)
        assert res.ok and res.method == "pyramid" and res.reason == ""
        # every star is identified except members of close catalogue doubles (< 4ε apart: indistinguishable)
        amb = _close_double_rows(db51, 4 * 3 * 10.0)
        expect = ~np.isin(obs.catalog_rows, np.flatnonzero(amb))
        assert np.array_equal(res.hip[expect], obs.hip[expect])
        assert np.all(res.hip[~expect] == -1)
        assert attitude_error_deg(res.R_cam_icrs, R) < 1e-7
        assert res.residual_rms_arcsec < 1e-3
        assert set(res.timings_ms) >= {"search", "fit", "total"}
        # the compiled Wahba fit is the core SVD solution on the same matches
        R_ref, res_ref = fit_attitude(obs.vectors_cam, db51.catalog_vectors_icrs, res.info["catalog_rows"])
        np.testing.assert_allclose(res.R_cam_icrs, R_ref, atol=1e-12)
        np.testing.assert_allclose(res.info["residuals_arcsec"][res.hip >= 0], res_ref, atol=1e-6)


def _close_double_rows(db, sep_arcsec):
    a, b = db.kvector.bounds(-1.0, np.radians(sep_arcsec / 3600.0))
    mask = np.zeros(db.n_stars, bool)
    mask[db.pair_rows[a:b].ravel()] = True
    return mask


def test_spikes_are_left_unidentified(cat51, db51, camera):
    rng = np.random.default_rng(12)
    n_ok = 0
    for R in random_attitudes(rng, 8):
        obs = observe_vectors(cat51, R, camera, camera, 10.0, rng, n_spikes=5)
        res = identify_pyramid(obs.vectors_cam, db51)
        if not res.ok:
            continue
        n_ok += 1
        _check_correct(res, obs)
        assert np.all(res.hip[obs.hip < 0] == -1)
        assert np.count_nonzero(res.hip >= 0) >= 0.9 * np.count_nonzero(obs.hip >= 0) - 1
        assert attitude_error_deg(res.R_cam_icrs, R) < 0.01
    assert n_ok >= 7


def test_brightest_spikes_first(cat51, db51, camera):
    """Five spikes ranked brightest: the pattern-shifting order gets past them."""
    rng = np.random.default_rng(13)
    R = R_from_radec_roll(83.8, -5.4, 30.0)  # Orion
    obs = observe_vectors(cat51, R, camera, camera, 10.0, rng)
    spikes = camera.unproject(rng.uniform(0, 1023, (5, 2)))
    v = np.vstack([spikes, obs.vectors_cam])
    res = identify_pyramid(v, db51)
    assert res.ok
    assert np.all(res.hip[:5] == -1)
    assert np.array_equal(res.hip[5:][res.hip[5:] >= 0], obs.hip[res.hip[5:] >= 0])
    assert attitude_error_deg(res.R_cam_icrs, R) < 0.01


def test_spikes_only_and_too_few_stars_fail(cat51, db51, camera):
    rng = np.random.default_rng(14)
    for n in (0, 1, 3, 4, 8, 25):
        v = camera.unproject(rng.uniform(-0.5, 1023.5, (n, 2)))
        res = identify_pyramid(v, db51)
        assert res.status == "failed" and res.R_cam_icrs is None and np.all(res.hip == -1)
        assert res.hip.shape == (n,) and res.reason
    # three real stars are not enough
    obs = observe_vectors(cat51, R_from_radec_roll(83.8, -5.4, 0.0), camera, camera, 10.0, rng)
    res = identify_pyramid(obs.vectors_cam[:3], db51)
    assert not res.ok and "at least" in res.reason


def test_mirrored_sky_is_never_identified(cat51, db51, camera):
    """A reflected frame keeps every interstellar angle: only the orientation checks can reject it."""
    rng = np.random.default_rng(15)
    for R in random_attitudes(rng, 6):
        obs = observe_vectors(cat51, R, camera, camera, 10.0, rng)
        v = obs.vectors_cam * np.array([-1.0, 1.0, 1.0])
        res = identify_pyramid(v, db51)
        assert not res.ok, f"a mirrored sky was identified: {res.hip}"
        # the orientation (triple-product) checks alone reject it, without the post-fit checks
        res = identify_pyramid(
            v, db51, max_residual_sigma=1e9, max_rms_sigma=1e9, max_scale_sigma=None, min_present_fraction=0.0
        )
        assert not res.ok, f"a mirrored sky passed the orientation checks: {res.hip}"


def test_time_budget_and_bad_input(cat51, db51, camera):
    rng = np.random.default_rng(16)
    obs = observe_vectors(cat51, random_attitudes(rng, 1)[0], camera, camera, 10.0, rng)
    res = identify_pyramid(obs.vectors_cam, db51, time_budget_ms=0.0)
    assert not res.ok and "time budget" in res.reason
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        identify_pyramid(np.zeros((5, 2)), db51)
    with pytest.raises(ValueError, match="NaN"):
        identify_pyramid(np.full((5, 3), np.nan), db51)
    with pytest.raises(ValueError, match="zero vector"):
        identify_pyramid(np.zeros((5, 3)), db51)
    with pytest.raises(ValueError, match="sigma_arcsec"):
        identify_pyramid(obs.vectors_cam, db51, sigma_arcsec=0.0)
    with pytest.raises(ValueError, match="max_stars"):
        identify_pyramid(obs.vectors_cam, db51, max_stars=3)


def test_compiled_normalisation_is_numpys_and_the_doubles_mask_is_made_once(db51):
    """``_check_vectors`` (compiled) gives ``b / numpy.linalg.norm(b, axis=1)`` to the bit for C and Fortran
    arrays of any scale, and the close-doubles mask is the brute-force one, made once per separation."""
    from startrack.identify.pyramid import _check_vectors, _close_doubles

    rng = np.random.default_rng(18)
    for n in (1, 4, 30, 5000):
        b = rng.normal(size=(n, 3)) * rng.uniform(1e-3, 1e3, (n, 1))
        want = b / np.linalg.norm(b, axis=1)[:, None]
        for arr in (b, np.asfortranarray(b), b.tolist()):
            got = _check_vectors(arr)
            assert got.flags.c_contiguous and np.array_equal(got, want)
    assert _check_vectors(np.zeros((0, 3))).shape == (0, 3)
    sep = np.radians(60 / 3600)
    mask = _close_doubles(db51, sep)
    near = np.zeros(db51.n_stars, bool)
    near[db51.pair_rows[db51.pair_angle_rad <= sep].ravel()] = True
    assert np.array_equal(mask, near) and near.any()
    assert _close_doubles(db51, sep) is mask and _close_doubles(db51, 2 * sep) is not mask


def test_close_double_is_not_reported():
    """Two catalogue stars 5" apart cannot be told apart at σ = 10": neither is ever reported."""
    rng = np.random.default_rng(17)
    ra = np.radians(rng.uniform(-8, 8, 40))
    dec = np.radians(rng.uniform(-8, 8, 40))
    ra[1], dec[1] = ra[0] + np.radians(5 / 3600), dec[0]
    v = radec_to_vectors(ra, dec)
    cat = Catalog(
        hip=np.arange(1, 41),
        ra_rad=ra,
        dec_rad=dec,
        mag=np.linspace(1, 5, 40),
        vectors_icrs=v,
        epoch_jyear=2000.0,
        mag_limit=5.0,
    )
    cam = Camera.from_mm(**PAPER_CAMERA)
    db = build_pyramid_database(cat, max_pair_angle_deg(cam))
    R = R_from_radec_roll(0.0, 0.0, 10.0)
    obs = observe_vectors(cat, R, cam, cam, 2.0, rng)
    res = identify_pyramid(obs.vectors_cam, db)
    assert res.ok
    _check_correct(res, obs)
    assert not np.isin(res.hip, [1, 2]).any()
    assert np.count_nonzero(res.hip >= 0) >= np.count_nonzero(obs.hip > 2) - 1


# ---- vector-level Monte-Carlo: the paper's Test 1 and Test 2 ------------------------
def _monte_carlo(cat, db, nominal, actual, runs, seed):
    rng = np.random.default_rng(seed)
    n_id = n_wrong = 0
    for R in random_attitudes(rng, runs):
        obs = observe_vectors(cat, R, nominal, actual, 10.0, rng, n_spikes=int(rng.integers(0, 6)))
        res = identify_pyramid(obs.vectors_cam, db, sigma_arcsec=10.0)
        if res.ok:
            n_id += 1
            m = res.hip >= 0
            n_wrong += int(np.any(res.hip[m] != obs.hip[m]))
            assert attitude_error_deg(res.R_cam_icrs, R) < 0.05
    return n_id, n_wrong


def test_monte_carlo_test1_and_test2(cat51, db51, camera):
    runs = 40
    n1, w1 = _monte_carlo(cat51, db51, camera, camera, runs, seed=2024)
    assert n1 >= 0.95 * runs and w1 == 0
    # Test 2: the actual focal length is 0.5 % longer than the nominal one
    actual = Camera.pinhole(camera.focal_length_px * 1.005, 1024, 1024)
    n2, w2 = _monte_carlo(cat51, db51, camera, actual, runs, seed=2025)
    assert w2 == 0
    assert n2 <= 0.5 * n1, f"Pyramid should collapse with a 0.5 % focal error: {n2} vs {n1} of {runs}"


def test_wahba_agrees_with_core_solver_under_noise(cat51, db51, camera):
    rng = np.random.default_rng(18)
    obs = observe_vectors(cat51, random_attitudes(rng, 1)[0], camera, camera, 10.0, rng, n_spikes=3)
    res = identify_pyramid(obs.vectors_cam, db51)
    assert res.ok
    m = res.hip >= 0
    R_ref = solve_wahba_svd(obs.vectors_cam[m], db51.catalog_vectors_icrs[res.info["catalog_rows"][m]])
    np.testing.assert_allclose(res.R_cam_icrs, R_ref, atol=1e-12)
    assert res.residual_rms_arcsec < 20.0
