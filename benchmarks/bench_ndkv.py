"""n-dimensional k-vector vs scipy cKDTree vs a sorted array, on the same box queries.

Data: the non-dimensional database of the paper's setup (Hp <= 5.10, diagonal
FOV 28.96°). Queries: NDSIA-like cubes of half-width ε around database points
moved by noise, for ε = 30" (the paper's 3σ) and 120". Every method must return
the same rows; the table gives microseconds per query, one query per call (as
NDSIA calls it) and, where the method has one, for a batch of queries.

* ndkv: :class:`startrack.identify.ndkv.NDKVector` (one k-vector per dimension,
  the dimension with the fewest candidates scanned).
* cKDTree: ``query_ball_point(centre, r=ε, p=inf)`` (a Chebyshev ball is the cube).
* sorted: ``np.searchsorted`` on the first dimension, then a numpy filter on the others.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np
from scipy.spatial import cKDTree

from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify.triangles import build_triangle_database

ARCSEC = np.pi / 180 / 3600


REPEATS = 3  # best of: the machine may be shared


def _per_call(fn, centres, eps):
    best = np.inf
    for _ in range(REPEATS):
        out = []
        t0 = time.perf_counter()
        for c in centres:
            out.append(fn(c, eps))
        best = min(best, time.perf_counter() - t0)
    return best / len(centres) * 1e6, out


def _batch(fn, n):
    best = np.inf
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    cat = load_catalog(5.10)
    fov = np.radians(Camera.from_mm(50.47, 0.018, 1024, 1024).fov_deg()["diagonal"])
    db = build_triangle_database(cat, fov)
    data = db.angles_rad
    t0 = time.perf_counter()
    tree = cKDTree(data)
    t_tree = time.perf_counter() - t0
    order0 = np.argsort(data[:, 0], kind="stable")
    sorted0 = data[order0, 0]
    print(f"database: {len(db):,} triangles; cKDTree build {t_tree:.2f} s")

    kv = db.ndkv

    def ndkv_one(c, eps):
        return kv.query(c - eps, c + eps)

    def tree_one(c, eps):
        return np.asarray(tree.query_ball_point(c, r=eps, p=np.inf), dtype=np.int64)

    def sorted_one(c, eps):
        a = np.searchsorted(sorted0, c[0] - eps, side="left")
        b = np.searchsorted(sorted0, c[0] + eps, side="right")
        rows = order0[a:b]
        sub = data[rows]
        keep = np.all((sub >= c - eps) & (sub <= c + eps), axis=1)
        return rows[keep]

    rng = np.random.default_rng(args.seed)
    print(f"{'eps':>6} {'method':>8} {'us/query':>10} {'batch us/q':>11} {'mean hits':>10}")
    print("(us/query: one Python call per query; batch: all queries in one call)")
    for eps_arcsec in (30.0, 120.0):
        eps = eps_arcsec * ARCSEC
        centres = data[rng.integers(0, len(db), args.queries)] + rng.normal(0, eps / 2, (args.queries, 3))
        ndkv_one(centres[0], eps), tree_one(centres[0], eps)  # warm-up (numba compile / caches)
        results = {}
        for name, fn in (("ndkv", ndkv_one), ("cKDTree", tree_one), ("sorted", sorted_one)):
            us, out = _per_call(fn, centres, eps)
            results[name] = (us, out)
        nq = len(centres)
        lo, hi = centres - eps, centres + eps
        b_ndkv, (off, rows) = _batch(partial(kv.query_many, lo, hi), nq)
        b_count, (counts, _) = _batch(partial(kv.count_many, lo, hi), nq)
        b_tree, _ = _batch(partial(tree.query_ball_point, centres, r=eps, p=np.inf), nq)
        ref = [np.sort(r) for r in results["sorted"][1]]
        for name in ("ndkv", "cKDTree"):
            for q, r in enumerate(results[name][1]):
                if not np.array_equal(np.sort(r), ref[q]):
                    raise AssertionError(f"{name} disagrees with the sorted-array baseline on query {q}")
        for q in range(len(centres)):
            if not np.array_equal(np.sort(rows[off[q] : off[q + 1]]), ref[q]):
                raise AssertionError(f"ndkv batch disagrees on query {q}")
        hits = np.mean([r.size for r in ref])
        if not np.array_equal(counts, [r.size for r in ref]):
            raise AssertionError("ndkv count_many disagrees with the baseline")
        batch = {"ndkv": b_ndkv, "cKDTree": b_tree, "sorted": float("nan")}
        for name in ("ndkv", "cKDTree", "sorted"):
            print(f'{eps_arcsec:>5.0f}" {name:>8} {results[name][0]:>10.2f} {batch[name]:>11.2f} {hits:>10.2f}')
        print(
            f'{eps_arcsec:>5.0f}" {"ndkv cnt":>8} {"":>10} {b_count:>11.2f} {hits:>10.2f}'
            "   (count + first row: NDSIA's uniqueness test)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
