"""Extension by projection and the ambiguity audit, against simulated truth."""

import numpy as np
import pytest

from startrack.attitude import R_from_radec_roll, solve_wahba_svd
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog
from startrack.identify.audit import audit_identifications
from startrack.identify.extend import extend_by_projection
from startrack.identify.result import Identification

CAM = Camera.pinhole(2803.9, 1024, 1024)


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(6.0, 2025.0)


def _frame(catalog, seed, noise_px=0.1, n_spikes=8):
    rng = np.random.default_rng(seed)
    R = R_from_radec_roll(rng.uniform(0, 360), rng.uniform(-60, 60), rng.uniform(0, 360))
    rows, _, px = stars_in_view(catalog, R, CAM, margin_px=3.0)
    px = px + rng.normal(0, noise_px, px.shape)
    spikes = rng.uniform(0, 1023, (n_spikes, 2))
    xy = np.vstack([px, spikes])
    hip_true = np.concatenate([catalog.hip[rows], np.full(n_spikes, -1)])
    return R, xy, hip_true


def _seed_ident(xy, hip_true, catalog, k):
    """An identification of the first ``k`` true stars only, its attitude fitted to them."""
    hip = np.full(len(xy), -1, np.int64)
    hip[:k] = hip_true[:k]
    R = solve_wahba_svd(CAM.unproject(xy[:k]), catalog.vectors_of(hip[:k]))
    return Identification(status="identified", method="test", hip=hip, R_cam_icrs=R, residual_rms_arcsec=1.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_extend_identifies_every_real_star_and_no_spike(catalog, seed):
    R_true, xy, hip_true = _frame(catalog, seed)
    n_real = int(np.count_nonzero(hip_true >= 0))
    assert n_real >= 8
    ident = _seed_ident(xy, hip_true, catalog, 5)
    extend_by_projection(xy[:, 0], xy[:, 1], ident, CAM, catalog, sigma_arcsec=10.0)
    real = hip_true >= 0
    assert np.all(ident.hip[~real] == -1)  # no spike gets a HIP number
    assert np.all(ident.hip[real] == hip_true[real])  # every real star is found, correctly
    assert ident.info["extended"] == n_real - 5
    # the attitude was refitted to all stars: closer to the truth than the 5-star seed allows
    err = np.degrees(np.arccos(np.clip((np.trace(ident.R_cam_icrs @ R_true.T) - 1) / 2, -1, 1))) * 3600
    assert err < 5.0


def test_extend_leaves_ambiguous_pairs_alone(catalog):
    R_true, xy, hip_true = _frame(catalog, 4, n_spikes=0)
    ident = _seed_ident(xy, hip_true, catalog, 5)
    # a second centroid 1 px from a real one: neither is mutually nearest unambiguous within 2 tol
    target = 6
    xy2 = np.vstack([xy, xy[target] + [1.0, 0.0]])
    ident.hip = np.concatenate([ident.hip, [-1]])
    extend_by_projection(xy2[:, 0], xy2[:, 1], ident, CAM, catalog, sigma_arcsec=10.0)
    assert ident.hip[-1] == -1
    assert ident.hip[target] in (-1, hip_true[target])


def test_audit_withdraws_an_id_a_fainter_neighbour_explains_better(catalog):
    deep = load_catalog(8.5, 2025.0)
    R_true, xy, hip_true = _frame(catalog, 5, n_spikes=0)
    real = np.flatnonzero(hip_true >= 0)
    ident = Identification(
        status="identified", method="test", hip=hip_true.copy(), R_cam_icrs=R_true, residual_rms_arcsec=1.0
    )
    # move one centroid onto a fainter deep-catalogue star that is not in ``catalog``
    rows, _, px_deep = stars_in_view(deep, R_true, CAM, margin_px=3.0)
    faint = np.flatnonzero(deep.mag[rows] > 7.0)
    d = np.linalg.norm(px_deep[faint][:, None] - xy[real][None], axis=2)
    i_faint, j = np.unravel_index(np.argmin(d), d.shape)
    victim = real[j]
    xy_bad = xy.copy()
    xy_bad[victim] = px_deep[faint[i_faint]]
    n = audit_identifications(xy_bad[:, 0], xy_bad[:, 1], ident, CAM, deep, catalog)
    assert n >= 1 and ident.hip[victim] == -1
    others = np.setdiff1d(real, [victim])
    # without photometry the audit may also withdraw stars with a faint companion, but never relabels one
    assert np.all((ident.hip[others] == -1) | (ident.hip[others] == hip_true[others]))
    assert np.count_nonzero(ident.hip[others] == hip_true[others]) >= 0.8 * len(others)


def test_audit_keeps_clean_identifications(catalog):
    deep = load_catalog(8.5, 2025.0)
    R_true, xy, hip_true = _frame(catalog, 6, n_spikes=0, noise_px=0.05)
    ident = Identification(
        status="identified", method="test", hip=hip_true.copy(), R_cam_icrs=R_true, residual_rms_arcsec=1.0
    )
    mags = catalog.mag[catalog.rows_of(hip_true)]
    flux = 10 ** (-0.4 * mags)
    withdrawn = audit_identifications(xy[:, 0], xy[:, 1], ident, CAM, deep, catalog, flux=flux)
    # with photometry, a faint companion can take at most a star it outshines
    assert withdrawn <= 1
    assert np.all((ident.hip == -1) | (ident.hip == hip_true))
