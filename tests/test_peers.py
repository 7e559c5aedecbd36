"""startrack.app.peers: the one definition of a peer's success, pixel conventions, HIP mapping (no peer needed)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from startrack.app import peers
from startrack.catalog import load_catalog


class _Result:
    """A stand-in for a tetra3rs answer: truthiness and attributes as given."""

    def __init__(self, truthy, **attrs):
        self._truthy = truthy
        self.__dict__.update(attrs)

    def __bool__(self):
        return self._truthy


ATTITUDE = dict(ra_deg=10.0, dec_deg=20.0, rotation_matrix_icrs_to_camera=np.eye(3))


def test_solved_is_the_stricter_definition():
    assert not peers.solved(None)
    assert not peers.solved({"RA": None, "Dec": None})  # cedar-solve: no solution
    assert peers.solved({"RA": 1.0, "Dec": 2.0, "Roll": 3.0})
    assert not peers.solved(_Result(False, status="no_match", solve_time_ms=5.0))  # tetra3rs SolveFailure
    assert not peers.solved(_Result(False, status="match_found", **ATTITUDE))  # falsy, though it has an attitude
    assert not peers.solved(_Result(True, status="match_found"))  # truthy, but no attitude
    assert not peers.solved(_Result(True, status="timeout", **ATTITUDE))
    assert peers.solved(_Result(True, status="match_found", **ATTITUDE))
    assert peers.solved(_Result(True, **ATTITUDE))  # no status at all: the attitude decides


def test_cedar_pixel_convention_round_trip():
    x = np.array([10.0, 500.25, 1000.0])
    y = np.array([3.5, 200.0, 700.75])
    seen = {}

    def solve_from_centroids(cen, size, return_matches, **kw):
        seen.update(cen=cen, size=size, kw=kw)
        return {
            "RA": 30.0,
            "Dec": -10.0,
            "Roll": 45.0,
            "FOV": 20.0,
            "Matches": 2,
            "matched_centroids": cen[[2, 0]].tolist(),
            "matched_catID": [11, 22],
        }

    sol = peers.cedar_solve_centroids(
        SimpleNamespace(solve_from_centroids=solve_from_centroids),
        x,
        y,
        1024,
        768,
        fov_estimate_deg=20.0,
        fov_max_error_deg=1.0,
        timeout_ms=100.0,
    )
    # cedar-solve: (y, x) from the top-left corner of the top-left pixel
    assert np.array_equal(seen["cen"], np.column_stack([y + 0.5, x + 0.5])) and seen["size"] == (768, 1024)
    assert seen["kw"] == {"fov_estimate": 20.0, "fov_max_error": 1.0, "solve_timeout": 100.0}
    assert sol.ok and sol.n_matches == 2 and sol.fov_deg == 20.0
    assert np.allclose(sol.matched_xy_px, [[x[2], y[2]], [x[0], y[0]]])
    assert sol.matched_ids.tolist() == [11, 22]
    assert np.allclose(sol.R_cam_icrs @ sol.R_cam_icrs.T, np.eye(3))

    def boom(*a, **k):
        raise RuntimeError("peer broke")

    bad = peers.cedar_solve_centroids(SimpleNamespace(solve_from_centroids=boom), x, y, 1024, 768)
    assert not bad.ok and bad.error == "RuntimeError: peer broke" and bad.R_cam_icrs is None


def test_hip_of_tetra3rs_stars_by_position():
    cat = load_catalog(4.0, 2016.0)
    i, j = 5, 17
    v = cat.vectors_icrs
    ra = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
    dec = np.degrees(np.arcsin(v[:, 2]))
    stars = {
        1: SimpleNamespace(ra_deg=ra[i], dec_deg=dec[i]),  # on a Hipparcos star
        2: SimpleNamespace(ra_deg=ra[j], dec_deg=dec[j] + 20.0 / 3600),  # 20" off: still it
        3: SimpleNamespace(ra_deg=ra[j], dec_deg=dec[j] + 90.0 / 3600),
    }  # 90" off: none
    db = SimpleNamespace(get_star_by_id=stars.get)
    hip = peers.hip_of_tetra3rs_stars(db, [1, 2, 3, 4], cat)  # 4: unknown to the database
    assert hip.tolist() == [cat.hip[i], cat.hip[j], peers.NOT_HIPPARCOS, peers.NOT_HIPPARCOS]
