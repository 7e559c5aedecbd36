"""The extension's compiled pinhole pass against its numpy reference: the same matches, the same attitude."""

import numpy as np
import pytest

from startrack.attitude import R_from_radec_roll, rotation_from_axis_angle, solve_wahba_svd
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog
from startrack.identify import extend
from startrack.identify.field import field_catalog
from startrack.identify.result import Identification

NOM = Camera.pinhole(2803.9, 1024, 1024)


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.3, 2025.0)


def _case(catalog, seed):
    """A frame of a drifted camera (f and the axis moved), spikes and a close pair, seeded by 5 true stars."""
    rng = np.random.default_rng(seed)
    R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-80, 80), rng.uniform(0, 360))
    true_cam = Camera.pinhole(2803.9 * 1.004, 1024, 1024, cx_px=514.0, cy_px=509.0)
    rows, _, px = stars_in_view(catalog, R, true_cam, margin_px=-2.0)
    px = px + rng.normal(0, 0.3, px.shape)
    xy = np.vstack([px, rng.uniform(0, 1023, (10, 2)), px[3] + [1.5, 0.0], [[np.nan, np.nan]]])
    hip = np.full(len(xy), -1, np.int64)
    hip[:5] = catalog.hip[rows[:5]]
    R0 = solve_wahba_svd(NOM.unproject(xy[:5]), catalog.vectors_of(hip[:5]))
    return xy, Identification(status="identified", method="test", hip=hip, R_cam_icrs=R0, residual_rms_arcsec=1.0)


def _both(catalog, xy, ident, field, sigma_arcsec, monkeypatch, iterations=2):
    a, b = _clone(ident), _clone(ident)
    compiled, ran = extend._extend_compiled, []
    with monkeypatch.context() as m:
        m.setattr(extend, "_extend_compiled", lambda *args: ran.append(compiled(*args)) or ran[-1])
        extend.extend_by_projection(
            xy[:, 0], xy[:, 1], a, NOM, catalog, sigma_arcsec, field=field, iterations=iterations
        )
    a.info["compiled"] = ran == [True]
    with monkeypatch.context() as m:
        m.setattr(extend, "_extend_compiled", lambda *args: None)  # the numpy reference
        extend.extend_by_projection(
            xy[:, 0], xy[:, 1], b, NOM, catalog, sigma_arcsec, field=field, iterations=iterations
        )
    return a, b


def _clone(ident):
    return Identification(
        status=ident.status,
        method=ident.method,
        hip=ident.hip.copy(),
        R_cam_icrs=np.array(ident.R_cam_icrs),
        residual_rms_arcsec=ident.residual_rms_arcsec,
    )


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("sigma_arcsec", [3.0, 20.0])
def test_compiled_extension_is_the_numpy_one(catalog, seed, sigma_arcsec, monkeypatch):
    xy, ident = _case(catalog, seed)
    field = field_catalog(catalog, ident.R_cam_icrs, NOM)
    a, b = _both(catalog, xy, _clone(ident), field, sigma_arcsec, monkeypatch)
    np.testing.assert_array_equal(a.hip, b.hip)
    assert a.info["compiled"]  # the kernel made it (not the fallback)
    assert a.info["extended"] == b.info["extended"] > 0
    np.testing.assert_allclose(a.R_cam_icrs, b.R_cam_icrs, rtol=0, atol=1e-14)
    assert abs(a.residual_rms_arcsec - b.residual_rms_arcsec) < 1e-9
    np.testing.assert_array_equal(a.hip[:5], ident.hip[:5])  # the seed's stars are kept
    assert a.hip[-1] == -1  # the non-finite centroid matches nothing


def test_a_cone_that_stops_covering_falls_back_to_the_whole_catalogue(catalog, monkeypatch):
    xy, ident = _case(catalog, 11)
    off = rotation_from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(30.0)) @ ident.R_cam_icrs
    field = field_catalog(catalog, off, NOM)  # a cone elsewhere on the sky: it covers nothing of this view
    a, b = _both(catalog, xy, _clone(ident), field, 10.0, monkeypatch)
    c = _clone(ident)
    extend.extend_by_projection(xy[:, 0], xy[:, 1], c, NOM, catalog, 10.0)  # no field at all
    for x in (a, b):
        np.testing.assert_array_equal(x.hip, c.hip)
        np.testing.assert_array_equal(x.R_cam_icrs, c.R_cam_icrs)
    assert c.info["extended"] > 0 and not a.info["compiled"]


@pytest.mark.parametrize("seed", range(3))
def test_field_cut_is_the_numpy_cone_test(catalog, seed):
    rng = np.random.default_rng(seed)
    R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-89, 89), rng.uniform(0, 360))
    field = field_catalog(catalog, R, NOM, margin_deg=float(rng.uniform(0.5, 10.0)))
    V, a = catalog.vectors_icrs, field.axis_icrs
    want = np.flatnonzero(V[:, 0] * a[0] + V[:, 1] * a[1] + V[:, 2] * a[2] >= np.cos(field.radius_rad))
    np.testing.assert_array_equal(field.rows, want)
    np.testing.assert_array_equal(field.vectors_icrs, V[want])


@pytest.mark.parametrize("iterations", [0, 1, 3])
def test_compiled_extension_at_other_iteration_counts(catalog, iterations, monkeypatch):
    xy, ident = _case(catalog, 5)
    field = field_catalog(catalog, ident.R_cam_icrs, NOM)
    a, b = _both(catalog, xy, _clone(ident), field, 10.0, monkeypatch, iterations=iterations)
    assert a.info["compiled"]
    np.testing.assert_array_equal(a.hip, b.hip)
    assert a.info["extended"] == b.info["extended"]
    assert (a.info["extended"] == 0) == (iterations == 0)
    np.testing.assert_allclose(a.R_cam_icrs, b.R_cam_icrs, rtol=0, atol=1e-14)
    assert abs(a.residual_rms_arcsec - b.residual_rms_arcsec) < 1e-9
