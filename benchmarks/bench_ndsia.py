"""NDSIA on the paper's eight tests at the vector level (Eq. 2-3), beside the paper's Table 3.

For each test the same frames (random attitudes, U[0, 5] spikes, Hp <= 5.10)
are identified with every tolerance rule asked for: ``3σ`` is the paper's rule
(ε = 3σ for the range searches and Eq. 1); wider multiples show how the
identification rate depends on ε. Columns: n_id (% of frames identified),
n<3° (% of identified frames with attitude error below 3°), wrong (stars given
a wrong HIP, over all frames), stars (% of the true stars in identified frames
that got their HIP), t_avg (ms per identification, mean wall time), t_cpu
(mean process CPU time: on a shared machine wall time includes waiting for a
core), t_p99 (ms, wall).

Also the non-dimensional database: triangles, MB, build time (no cache).

With ``--robust`` also the robust NDSIA (``identify_ndsia_robust``, the
default fallback after Pyramid: honest tolerances, verified hypotheses) on the
same frames and on ``--noise-fields`` fields of random unit vectors (10-60 per
field over the imager), which must all fail: its failing path is what an
evaluation of 10^4 random fields pays for. Stated uncertainties: 3 % focal
length, 3 % of the half width (15.4 px) optical axis; no time budget.

Usage: .venv/bin/python benchmarks/run.py ndsia
       .venv/bin/python benchmarks/bench_ndsia.py --runs 1000 --eps-sigma 3 9 12
       .venv/bin/python benchmarks/bench_ndsia.py --runs 100 --eps-sigma 3 --robust --noise-fields 200
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify.kernels import pattern_shifting_array
from startrack.identify.ndsia import identify_ndsia
from startrack.identify.robust import identify_ndsia_robust
from startrack.identify.triangles import build_triangle_database
from startrack.render.vectors import observe_vectors

ARCSEC = np.pi / 180 / 3600
NOMINAL = Camera.from_mm(50.47, 0.018, 1024, 1024)
# (δf fraction, δx px, δy px, σ arcsec), as in scenes/paper/test*.toml: OA offsets are a fraction
# of half the imager width (512 px), moving the principal point right and up
TESTS = {
    1: (0.0, 0.0, 0.0, 10.0),
    2: (0.005, 0.0, 0.0, 10.0),
    3: (0.02, 0.0, 0.0, 10.0),
    4: (0.0, 2.56, -2.56, 10.0),
    5: (0.0, 10.24, -10.24, 10.0),
    6: (0.005, 2.56, -2.56, 10.0),
    7: (0.02, 10.24, -10.24, 10.0),
    8: (0.005, 2.56, -2.56, 15.0),
}
# Table 3, NDSIA columns: n_id %, n<3° %, t_avg ms (C++, i5-2400)
PAPER = {
    1: (84.2, 100.0, 2.812),
    2: (79.4, 100.0, 3.799),
    3: (21.5, 100.0, 24.261),
    4: (81.8, 100.0, 3.403),
    5: (53.5, 100.0, 12.606),
    6: (77.2, 100.0, 4.319),
    7: (14.7, 100.0, 29.381),
    8: (75.9, 100.0, 7.057),
}
PAPER_DB = (2_762_895, 99.46, 901.0)


def actual_camera(test: int) -> Camera:
    df, dx, dy, _ = TESTS[test]
    return Camera.pinhole(
        NOMINAL.focal_length_px * (1 + df), NOMINAL.width_px, NOMINAL.height_px, NOMINAL.cx_px + dx, NOMINAL.cy_px + dy
    )


def make_frames(catalog, test: int, runs: int, seed: int):
    rng = np.random.default_rng([seed, test])
    act = actual_camera(test)
    sigma = TESTS[test][3]
    return [
        observe_vectors(catalog, R, NOMINAL, act, sigma, rng, int(rng.integers(0, 6)))
        for R in random_attitudes(rng, runs)
    ]


def run_rule(db, frames, sigma_arcsec: float, eps_sigma: float) -> dict:
    eps = eps_sigma * sigma_arcsec * ARCSEC
    n_id = n3 = wrong = stars_ok = stars_true = 0
    times, cpu = [], []
    for f in frames:
        c0, t0 = time.process_time(), time.perf_counter()
        res = identify_ndsia(f.vectors_cam, db, sigma_arcsec=sigma_arcsec, epsilon_rad=eps)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if not res.ok:
            continue
        n_id += 1
        n3 += attitude_error_deg(res.R_cam_icrs, f.R_cam_icrs) < 3.0
        got = res.hip >= 0
        wrong += int(np.count_nonzero(res.hip[got] != f.hip[got]))
        stars_ok += int(np.count_nonzero(res.hip[got] == f.hip[got]))
        stars_true += int(np.count_nonzero(f.hip >= 0))
    t = np.array(times) * 1e3
    n = len(frames)
    return {
        "n_id": 100.0 * n_id / n,
        "n3": 100.0 * n3 / n_id if n_id else float("nan"),
        "wrong": wrong,
        "stars": 100.0 * stars_ok / stars_true if stars_true else float("nan"),
        "t_avg": float(t.mean()),
        "t_p99": float(np.percentile(t, 99)),
        "t_cpu": float(np.mean(cpu)) * 1e3,
    }


def _robust(v, db, sigma_arcsec: float):
    return identify_ndsia_robust(
        v,
        db,
        sigma_arcsec=sigma_arcsec,
        focal_fraction=0.03,
        oa_offset_rad=0.03 * 512 / NOMINAL.focal_length_px,
        time_budget_ms=None,
    )


def run_robust(db, inputs, sigma_arcsec: float) -> dict:
    """Robust NDSIA on (vectors, hip or None) inputs: identified %, wrong HIPs, times (ms)."""
    n_id = wrong = 0
    times, cpu = [], []
    for v, hip in inputs:
        c0, t0 = time.process_time(), time.perf_counter()
        res = _robust(v, db, sigma_arcsec)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if res.ok:
            n_id += 1
            got = res.hip >= 0
            wrong += int(np.count_nonzero(got)) if hip is None else int(np.count_nonzero(res.hip[got] != hip[got]))
    t, c = np.array(times) * 1e3, np.array(cpu) * 1e3
    return {
        "n_id": 100.0 * n_id / len(inputs),
        "wrong": wrong,
        "t_med": float(np.median(t)),
        "t_avg": float(t.mean()),
        "t_cpu": float(c.mean()),
        "t_p99": float(np.percentile(t, 99)),
    }


def print_robust(db, cat, args) -> None:
    hdr = f"{'input':>6} | {'n_id%':>6} {'wrong':>5} {'t_med':>7} {'t_avg':>7} {'t_cpu':>7} {'t_p99':>7}"
    print("\nrobust NDSIA (ms; 3 % focal length, 15.4 px optical axis stated; no time budget)")
    print(f"{hdr}\n{'-' * len(hdr)}")
    rows = [
        (f"test{t}", [(f.vectors_cam, f.hip) for f in make_frames(cat, t, args.runs, args.seed)], TESTS[t][3])
        for t in args.tests
    ]
    rng = np.random.default_rng([args.seed, 99])
    noise = [
        (NOMINAL.unproject(rng.uniform(-0.5, NOMINAL.width_px - 0.5, (int(rng.integers(10, 61)), 2))), None)
        for _ in range(args.noise_fields)
    ]
    rows.append(("noise", noise, 10.0))
    for name, inputs, sigma in rows:
        if not inputs:
            continue
        r = run_robust(db, inputs, sigma)
        print(
            f"{name:>6} | {r['n_id']:>6.1f} {r['wrong']:>5d} {r['t_med']:>7.2f} {r['t_avg']:>7.2f} "
            f"{r['t_cpu']:>7.2f} {r['t_p99']:>7.1f}",
            flush=True,
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="NDSIA on the paper's tests 1-8 (vector level)")
    ap.add_argument("--runs", type=int, default=200, help="frames per test (the paper: 1000)")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--tests", type=int, nargs="*", default=list(TESTS))
    ap.add_argument(
        "--eps-sigma",
        type=float,
        nargs="*",
        default=[3.0, 9.0, 12.0],
        help="tolerance rules as multiples of σ (3 = the paper's rule)",
    )
    ap.add_argument("--no-build", action="store_true", help="skip timing an uncached database build")
    ap.add_argument("--robust", action="store_true", help="also time the robust NDSIA (frames and noise fields)")
    ap.add_argument("--noise-fields", type=int, default=100, help="random-vector fields for --robust (must fail)")
    args = ap.parse_args(argv)

    cat = load_catalog(5.10)
    fov = np.radians(NOMINAL.fov_deg()["diagonal"])
    if not args.no_build:
        db_fresh = build_triangle_database(cat, fov, use_cache=False)
        print(
            f"database: {len(cat):,} stars (Hp <= 5.10), {len(db_fresh):,} triangles, "
            f"{db_fresh.nbytes / 1e6:.2f} MB table ({db_fresh.nbytes_total / 1e6:.2f} MB with the NDKV), "
            f"built in {db_fresh.build_seconds:.2f} s; {db_fresh.excluded.size} close-double stars left out"
            f"  [paper: {PAPER_DB[0]:,} triangles, {PAPER_DB[1]} MB, {PAPER_DB[2]:.0f} s]"
        )
        del db_fresh
    db = build_triangle_database(cat, fov)
    # warm-up: numba compilation and the kernel orders (precomputed tables on a real tracker)
    for n in range(5, 61):
        pattern_shifting_array(n)
    warm = make_frames(cat, 1, 3, args.seed + 99)
    for f in warm:
        identify_ndsia(f.vectors_cam, db)
        if args.robust:
            _robust(f.vectors_cam, db, 10.0)

    hdr = (
        f"{'test':>4} {'rule':>5} | {'n_id%':>6} {'n<3°%':>6} {'wrong':>5} {'stars%':>6} {'t_avg':>7} "
        f"{'t_cpu':>7} {'t_p99':>7} | paper {'n_id%':>6} {'n<3°%':>6} {'t_avg':>7}"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"{args.runs} runs per test; times in ms (this machine, Python+numba, load average {load:.1f} on "
        f"{os.cpu_count()} CPUs; t_avg is wall time, t_cpu the process CPU time; the paper: C++ wall time)"
    )
    print(hdr)
    print("-" * len(hdr))
    for test in args.tests:
        frames = make_frames(cat, test, args.runs, args.seed)
        sigma = TESTS[test][3]
        for k in args.eps_sigma:
            r = run_rule(db, frames, sigma, k)
            p = PAPER[test]
            print(
                f"{test:>4} {k:>4g}σ | {r['n_id']:>6.1f} {r['n3']:>6.1f} {r['wrong']:>5d} {r['stars']:>6.1f} "
                f"{r['t_avg']:>7.3f} {r['t_cpu']:>7.3f} {r['t_p99']:>7.2f} |       "
                f"{p[0]:>6.1f} {p[1]:>6.1f} {p[2]:>7.3f}",
                flush=True,
            )
    if args.robust:
        print_robust(db, cat, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
