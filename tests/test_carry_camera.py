"""``carry_camera``: frames of one drifted camera, the camera the last answer fitted tried first.

Seeded vector-level frames of the paper's Test 7 camera (+2 % focal length, the axis moved
(10.24, -10.24) px) at random attitudes, the nominal camera given. The first frame needs NDSIA and
the refit; with the camera carried, the next ones are answered by Pyramid through the fitted camera,
with every star right (truth), the stars of the frame identified independently, and the hypotheses of
a carried attempt that fails counted in the false-match test.
"""

import numpy as np
import pytest

from startrack.app.solver import Solver, SolverConfig
from startrack.attitude import random_attitudes
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog

F_PX, SIZE = 2803.9, 1024
ACTUAL = Camera.pinhole(F_PX * 1.02, SIZE, SIZE, cx_px=(SIZE - 1) / 2 + 10.24, cy_px=(SIZE - 1) / 2 - 10.24)
NOMINAL = Camera.pinhole(F_PX, SIZE, SIZE)


@pytest.fixture(scope="module")
def frames():
    """(x, y, flux, true HIP) of five frames of the drifted camera."""
    catalog = load_catalog(6.0, 2025.0)
    rng = np.random.default_rng(5)
    out = []
    for R in random_attitudes(rng, 5):
        rows, _, px = stars_in_view(catalog, R, ACTUAL)
        order = np.argsort(catalog.mag[rows], kind="stable")  # brightest first, as a centroider lists them
        rows, px = rows[order], px[order]
        q = px + rng.normal(0, 0.1, px.shape)
        out.append((q[:, 0], q[:, 1], 10 ** (-0.4 * catalog.mag[rows]), catalog.hip[rows]))
    return out


def _solve(solver, frame):
    x, y, f, _ = frame
    return solver.identify_centroids(x, y, f).identification


def test_a_carried_camera_answers_the_next_frames_of_a_drifted_camera(frames):
    carried = Solver(NOMINAL, SolverConfig(carry_camera=True))
    default = Solver(NOMINAL, SolverConfig(), databases=carried.databases)
    assert carried.carried_fit is None
    methods = []
    for k, frame in enumerate(frames):
        a, b = _solve(carried, frame), _solve(default, frame)
        assert a.ok and b.ok
        methods.append(a.method)
        truth = frame[3]
        for ident in (a, b):
            got = ident.hip >= 0
            assert np.array_equal(ident.hip[got], truth[got])  # every star right
        assert abs(int(np.count_nonzero(a.hip >= 0)) - int(np.count_nonzero(b.hip >= 0))) <= 1
        assert b.method == "ndsia-robust+refit"  # each frame alone pays NDSIA and the refit
        # the carried camera is the one the answer fitted: the drifted camera, not the nominal one
        assert carried.carried_fit is a.camera_fit
        assert abs(carried.carried_fit.focal_length_px / ACTUAL.focal_length_px - 1) < 2e-3
        if k:
            chain = a.info["chain"]
            assert chain[0][0] == "pyramid+carried"
            # the answer's attitude refers to the carried camera it was found through
            assert a.camera_fit.second_pass == "carried"
    assert methods[0] == "ndsia-robust+refit"
    assert all(m == "pyramid+carried" for m in methods[1:])


@pytest.mark.parametrize("max_unconfirmed", ["default", 1])
def test_a_carried_camera_that_fails_is_counted_and_the_chain_goes_on(frames, monkeypatch, max_unconfirmed):
    """A camera carried from other frames that does not fit this one (here: the nominal camera's frame after
    drifted ones): Pyramid through it fails, the chain answers as without it, and the failed attempt's
    hypotheses are added to the ones the false-match test counts; the attempt stops as the first one does,
    also once its unique triangles go unconfirmed (forced here after one)."""
    import startrack.identify.chain as chain

    if max_unconfirmed != "default":
        monkeypatch.setattr(chain, "PYRAMID_PROBE_UNCONFIRMED", max_unconfirmed)
    catalog = load_catalog(6.0, 2025.0)
    rng = np.random.default_rng(9)
    (R,) = random_attitudes(rng, 1)
    rows, _, px = stars_in_view(catalog, R, NOMINAL)
    order = np.argsort(catalog.mag[rows], kind="stable")
    rows, px = rows[order], px[order]
    q = px + rng.normal(0, 0.1, px.shape)
    nominal_frame = (q[:, 0], q[:, 1], 10 ** (-0.4 * catalog.mag[rows]), catalog.hip[rows])

    carried = Solver(NOMINAL, SolverConfig(carry_camera=True))
    default = Solver(NOMINAL, SolverConfig(), databases=carried.databases)
    _solve(carried, frames[0])  # the drifted camera is carried from here
    assert carried.carried_fit is not None
    a, b = _solve(carried, nominal_frame), _solve(default, nominal_frame)
    assert a.ok and b.ok and a.method == b.method == "pyramid"
    assert np.array_equal(a.hip, b.hip)
    first, status, reason = a.info["chain"][0]
    assert first == "pyramid+carried" and status != "identified" and reason
    assert ("1 unique triangles unconfirmed" in reason) == (max_unconfirmed == 1)
    assert a.info["hypotheses_total"] > b.info["hypotheses_total"]  # (its unique triangles: 4 here)
    h = a.info["hypotheses_total"]  # (twice that when two camera models are tested: Bonferroni)
    assert a.acceptance.n_trials in (h, 2 * h) and a.acceptance.accepted
    # the answer fitted the nominal camera's focal length: that camera is carried on
    assert abs(carried.carried_fit.focal_length_px / F_PX - 1) < 2e-3


def test_without_carry_camera_nothing_is_carried(frames):
    solver = Solver(NOMINAL)
    for frame in frames[:2]:
        ident = _solve(solver, frame)
        assert ident.ok and "carried" not in ident.method
        assert all(step[0] != "pyramid+carried" for step in ident.info["chain"])
    assert solver.carried_fit is None


def test_carry_camera_option():
    from startrack.cli import build_parser
    from startrack.cli.solver_options import solver_config

    assert solver_config(build_parser().parse_args(["identify", "x.png", "--carry-camera"])).carry_camera
    assert not solver_config(build_parser().parse_args(["identify", "x.png"])).carry_camera
    # calibrate compares the nominal camera's identifications with the calibrated one's: not offered there
    with pytest.raises(SystemExit):
        build_parser().parse_args(["calibrate", "DIR", "--carry-camera"])
    assert not solver_config(build_parser().parse_args(["calibrate", "DIR"])).carry_camera


def test_random_point_lists_are_not_identified_through_a_carried_camera(frames):
    """The false-match rule holds on the carried path: once a camera is carried, random point lists (a
    frame of false stars) still come back unidentified, the carried attempt tried first on each."""
    solver = Solver(NOMINAL, SolverConfig(carry_camera=True))
    assert _solve(solver, frames[0]).ok and solver.carried_fit is not None
    rng = np.random.default_rng(17)
    for _ in range(12):
        n = int(rng.integers(15, 40))
        x, y = rng.uniform(0, SIZE - 1, n), rng.uniform(0, SIZE - 1, n)
        ident = solver.identify_centroids(x, y, np.sort(rng.lognormal(0, 1, n))[::-1]).identification
        assert not ident.ok and np.all(ident.hip < 0)
        assert ident.info["chain"][0][0] == "pyramid+carried"
