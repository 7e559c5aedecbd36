import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from startrack import geometry as g

mp = pytest.importorskip("mpmath")
mp.mp.dps = 50


def _mp_angle(a, b) -> float:
    """Angle between the float vectors a and b, exactly as stored, at 50 digits."""
    a = [mp.mpf(float(x)) for x in a]
    b = [mp.mpf(float(x)) for x in b]
    c = [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    return float(mp.atan2(mp.sqrt(sum(x * x for x in c)), sum(x * y for x, y in zip(a, b))))


def test_units_are_consistent():
    assert g.ARCSEC_PER_RAD * g.RAD_PER_ARCSEC == pytest.approx(1.0, abs=1e-15)
    assert g.ARCSEC_PER_RAD == pytest.approx(206264.80624709636, rel=1e-15)
    assert g.RAD_PER_MAS * 1000.0 == pytest.approx(g.RAD_PER_ARCSEC, rel=1e-15)
    assert np.radians(1.0) * g.ARCSEC_PER_RAD == pytest.approx(g.ARCSEC_PER_DEG, rel=1e-15)


@pytest.mark.parametrize("t", [1e-14, 1e-11, 1e-8, 1e-5, 1e-2])
def test_angle_is_accurate_near_zero_and_near_pi(t):
    a = np.array([1.0, 0.0, 0.0])
    for b in (np.array([np.cos(t), np.sin(t), 0.0]), np.array([np.cos(np.pi - t), np.sin(np.pi - t), 0.0])):
        want = _mp_angle(a, b)
        assert g.angle_between_rad(a, b) == pytest.approx(want, rel=4e-16, abs=0)
    # arccos of the dot product, the formula this replaces, cannot resolve these small angles
    if t <= 1e-8:
        b = np.array([np.cos(t), np.sin(t), 0.0])
        assert abs(np.arccos(np.clip(a @ b, -1, 1)) - t) > 0.1 * t


def test_angle_matches_high_precision_for_random_non_unit_vectors():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((50, 3)) * rng.uniform(0.1, 10, (50, 1))
    b = a + rng.standard_normal((50, 3)) * 10.0 ** rng.uniform(-9, 1, (50, 1))
    got = g.angle_between_rad(a, b)
    want = np.array([_mp_angle(x, y) for x, y in zip(a, b)])
    # the cross product of nearly parallel vectors rounds to ~1e-16 of |a||b|: a few 1e-16 rad absolute
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    assert np.all(np.abs(got - want) <= 1e-15 + 1e-14 * want)
    # lengths do not matter (beyond the rounding of the scaled vectors)
    np.testing.assert_allclose(g.angle_between_rad(3.0 * a, b / 7.0), got, rtol=1e-14, atol=1e-15)


def test_angles_broadcast_and_pairwise_matches_brute_force():
    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((4, 3)), rng.standard_normal((6, 3))
    brute = np.array([[_mp_angle(x, y) for y in b] for x in a])
    np.testing.assert_allclose(g.pairwise_angles_rad(a, b), brute, rtol=1e-14)
    np.testing.assert_allclose(g.angle_between_rad(a[:, None], b[None]), brute, rtol=1e-14)
    self_angles = g.pairwise_angles_rad(a)
    assert self_angles.shape == (4, 4)
    assert np.all(np.diag(self_angles) == 0.0)
    np.testing.assert_array_equal(self_angles, self_angles.T)


@pytest.mark.parametrize(
    "a, b", [(np.ones((3, 2)), np.ones((3, 2))), (np.ones(3), np.float64(1.0)), (np.ones((2, 3)), np.ones((4, 3)))]
)
def test_angle_rejects_bad_shapes(a, b):
    with pytest.raises(ValueError, match="shape|broadcast"):
        g.angle_between_rad(a, b)


def test_pairwise_rejects_stacks():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        g.pairwise_angles_rad(np.ones((2, 2, 3)))


def test_radec_round_trip_and_known_directions():
    rng = np.random.default_rng(3)
    ra = rng.uniform(0, 2 * np.pi, 1000)
    dec = np.arcsin(rng.uniform(-1, 1, 1000))
    v = g.radec_to_vectors(ra, dec)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
    ra2, dec2 = g.vectors_to_radec(v * rng.uniform(0.1, 10, (1000, 1)))  # length does not matter
    np.testing.assert_allclose(dec2, dec, atol=2e-15)
    np.testing.assert_allclose(np.angle(np.exp(1j * (ra2 - ra))), 0.0, atol=2e-15 / np.cos(dec).min())
    assert np.all((ra2 >= 0) & (ra2 < 2 * np.pi))
    ra3, dec3 = g.vectors_to_radec(
        np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 2.0], [-1.0, -1e-300, 0.0], [1.0, -1e-300, 0.0]])
    )
    np.testing.assert_allclose(ra3, [np.pi / 2, 0.0, np.pi, 0.0], atol=1e-15)
    np.testing.assert_allclose(dec3, [0.0, np.pi / 2, 0.0, 0.0], atol=1e-15)
    assert ra3[3] == 0.0  # a tiny negative angle must not round to 2π


def test_radec_does_not_hang_on_where_numpy_puts_its_outputs(monkeypatch):
    """numpy's SIMD arctan2 (SVML, on AVX-512 CPUs) falls back to libm's, last-bit different, when an operand's
    span (start + stride × length) reaches the output's memory: a strided view's span ends past its last element,
    where a fresh output may be allocated. Here every output that can land right after an operand's span does, as
    the heap sometimes places it; the answer must keep its bits (the catalogue cache is compared to the bit). On a
    CPU without SVML both paths are libm's and the test holds either way."""
    rng = np.random.default_rng(8)
    n = 2617
    heap = np.zeros(8 * n)  # v, then room where the outputs land
    v = heap[: 3 * n].reshape(n, 3)
    v[:] = rng.normal(size=(n, 3))
    want_ra, want_dec = g.vectors_to_radec(v.copy())
    arctan2 = np.arctan2

    def adjacent_arctan2(a, b):
        end = max(x.ctypes.data + x.strides[0] * x.size for x in (a, b))
        at = (end - heap.ctypes.data) // heap.itemsize
        if 0 < at <= heap.size - a.size and np.shares_memory(heap, a):  # an operand is a view into v
            return arctan2(a, b, out=heap[at : at + a.size])
        return arctan2(a, b)

    monkeypatch.setattr(np, "arctan2", adjacent_arctan2)
    ra, dec = g.vectors_to_radec(v)
    assert ra.tobytes() == want_ra.tobytes() and dec.tobytes() == want_dec.tobytes()


def test_dec_near_the_pole_survives_the_round_trip():
    dec = np.pi / 2 - np.array([1e-12, 1e-10, 1e-7])
    _, dec2 = g.vectors_to_radec(g.radec_to_vectors(0.3, dec))
    # arcsin(z) would return π/2 for the first two (sin rounds to 1)
    np.testing.assert_allclose(np.pi / 2 - dec2, np.pi / 2 - dec, rtol=1e-9)


def test_radec_broadcasts():
    v = g.radec_to_vectors(np.zeros((2, 1)), np.linspace(-1, 1, 5))
    assert v.shape == (2, 5, 3)
    ra, dec = g.vectors_to_radec(v)
    assert ra.shape == dec.shape == (2, 5)
    ra, dec = g.vectors_to_radec(v[0, 0])  # one vector: 0-d angles
    assert ra.shape == dec.shape == ()
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        g.vectors_to_radec(np.ones((4, 2)))


def test_east_north_are_the_tangent_directions():
    rng = np.random.default_rng(4)
    ra, dec = rng.uniform(0, 2 * np.pi, 20), rng.uniform(-1.5, 1.5, 20)
    e, n = g.east_north(ra, dec)
    b = g.radec_to_vectors(ra, dec)
    h = 1e-6
    de = (g.radec_to_vectors(ra + h, dec) - g.radec_to_vectors(ra - h, dec)) / (2 * h) / np.cos(dec)[:, None]
    dn = (g.radec_to_vectors(ra, dec + h) - g.radec_to_vectors(ra, dec - h)) / (2 * h)
    np.testing.assert_allclose(e, de, atol=1e-8)
    np.testing.assert_allclose(n, dn, atol=1e-8)
    np.testing.assert_allclose(np.cross(b, e), n, atol=1e-15)


def test_skew_is_the_cross_product():
    rng = np.random.default_rng(5)
    v, u = rng.standard_normal((2, 7, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", g.skew(v), u), np.cross(v, u), atol=1e-15)
    assert g.skew(v[0]).shape == (3, 3)
    with pytest.raises(ValueError, match="shape"):
        g.skew([1.0, 2.0])


def test_rotation_exp_matches_scipy_at_all_angles():
    rng = np.random.default_rng(6)
    axes = rng.standard_normal((40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-15, 1e-10, 1e-6, np.pi - 1e-9, np.pi], rng.uniform(0, np.pi, 34)])
    w = axes * angles[:, None]
    R = g.rotation_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=2e-15)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=2e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)
    # one vector at a time takes the scalar path: the same matrices
    np.testing.assert_allclose(np.array([g.rotation_exp(x) for x in w]), R, atol=1e-16)
    assert np.array_equal(g.rotation_exp(np.zeros(3)), np.eye(3))
    assert g.rotation_exp(w.reshape(4, 10, 3)).shape == (4, 10, 3, 3)


def test_small_rotation_has_no_cancellation():
    w = np.array([3e-9, -4e-9, 0.0])  # |w| = 5e-9: 1 - cos would be 0 in double precision
    R = g.rotation_exp(w)
    np.testing.assert_allclose(R - np.eye(3), Rotation.from_rotvec(w).as_matrix() - np.eye(3), rtol=1e-7, atol=1e-30)
    assert R[0, 1] == pytest.approx(0.5 * w[0] * w[1], rel=1e-6)  # the second-order term survives


def test_rotation_from_axis_angle_stacks_and_rejects_zero_axis():
    axis = np.array([1.0, 2.0, -2.0])
    t = np.linspace(-3, 3, 7)
    Rs = g.rotation_from_axis_angle(axis, t)
    assert Rs.shape == (7, 3, 3)
    np.testing.assert_allclose(Rs, Rotation.from_rotvec(axis / 3.0 * t[:, None]).as_matrix(), atol=2e-15)
    np.testing.assert_allclose(g.rotation_from_axis_angle(axis, 0.7), g.rotation_exp(axis / 3.0 * 0.7), atol=1e-15)
    np.testing.assert_allclose(g.rotation_from_axis_angle([0, 0, 1], np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    for bad in ([0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]):
        with pytest.raises(ValueError, match="non-zero finite"):
            g.rotation_from_axis_angle(bad, 1.0)
    with pytest.raises(ValueError, match="shape"):
        g.rotation_from_axis_angle([1.0, 0.0], 1.0)


def test_root_mean_square_is_numpys_to_the_bit():
    """``root_mean_square`` gives ``float(np.sqrt(np.mean(a**2)))`` exactly (numpy's pairwise sums: sizes
    around its blocks of 8 and 128), over values spanning many magnitudes; NaN for an empty array."""
    from startrack.geometry import root_mean_square

    rng = np.random.default_rng(3)
    for n in [*range(1, 40), 127, 128, 129, 255, 256, 1000, 4097]:
        a = rng.standard_normal(n) * 10.0 ** rng.integers(-6, 6, n)
        assert root_mean_square(a) == float(np.sqrt(np.mean(a**2)))
        assert root_mean_square(a[::2]) == float(np.sqrt(np.mean(a[::2] ** 2)))  # a strided view
    assert root_mean_square([3.0, 4.0]) == pytest.approx(np.sqrt(12.5))
    with np.errstate(invalid="ignore", divide="ignore"):
        assert np.isnan(root_mean_square(np.zeros(0)))
