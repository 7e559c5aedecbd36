"""Tracking mode against lost-in-space on the same frames (issue 16).

Sequences are simulated at the vector level: the paper's camera (1024 × 1024 px,
f = 2803.9 px), Hipparcos-2 stars to Hp 6.0 projected with the actual camera,
0.1 px centroid noise per axis and three false stars per frame; attitudes from a
random start connected by a constant body rate (0.5 deg/s about a random axis,
camera axes) at 10 frames/s. Each sequence is fed to a
:class:`startrack.app.tracker.Tracker` (lost-in-space to acquire, then tracking),
and every frame that was tracked is identified again lost-in-space
(:meth:`Solver.identify_centroids`) from the same centroids. Reported per set:
the median ``timings_ms["identify"]`` of the tracked frames and of lost-in-space on
the same frames, their ratio (the issue's target: ≤ 0.25, goal 0.1), the same
for the process CPU time of the whole calls (insensitive to other load), frames
identified by each and wrong ids (against the simulated truth). Sets: ``nominal``
(the nominal camera), ``drifted`` (+2 % f, optical axis moved 10 px in x; identified
with the nominal camera) and ``sparse`` (the nominal camera, only the five brightest
stars of each frame after the first three).

Usage: .venv/bin/python benchmarks/run.py track
       .venv/bin/python benchmarks/bench_track.py [--quick] [--sequences N] [--frames N] [--seed S]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from startrack.app.solver import Solver, SolverConfig
from startrack.app.tracker import Tracker
from startrack.attitude import random_attitudes
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog
from startrack.geometry import rotation_exp

FOCAL_PX, SIZE_PX = 2803.9, 1024
DT_S, RATE_DEG_S, NOISE_PX, N_FALSE = 0.1, 0.5, 0.1, 3
SPARSE_STARS, SPARSE_FROM = 5, 3
TARGET_RATIO, GOAL_RATIO = 0.25, 0.1
SETS = ("nominal", "drifted", "sparse")


def simulate_sequence(catalog, camera: Camera, n_frames: int, rng: np.random.Generator, keep=None):
    """Frames (x, y, flux, true hip per centroid (-1: false star)) of one constant-rate sequence."""
    R0 = random_attitudes(rng, 1)[0]
    axis = rng.normal(size=3)
    omega = np.radians(RATE_DEG_S) * axis / np.linalg.norm(axis)
    frames = []
    for k in range(n_frames):
        rows, _, px = stars_in_view(catalog, rotation_exp(-omega * DT_S * k) @ R0, camera)
        order = np.argsort(catalog.mag[rows], kind="stable")
        rows, px = rows[order], px[order]
        if keep is not None and k >= SPARSE_FROM:
            rows, px = rows[:keep], px[:keep]
        q = np.vstack([px + rng.normal(0, NOISE_PX, px.shape), rng.uniform(10, SIZE_PX - 11, (N_FALSE, 2))])
        flux = np.concatenate([10 ** (-0.4 * catalog.mag[rows]), rng.uniform(1e-4, 2e-3, N_FALSE)])
        hip = np.concatenate([catalog.hip[rows], np.full(N_FALSE, -1)])
        order = np.argsort(-flux, kind="stable")  # the order the solver and the tracker use
        frames.append((q[order, 0], q[order, 1], flux[order], hip[order]))
    return frames


def _wrong(ident, hip_true) -> int:
    h = ident.hip
    return int(np.count_nonzero((h >= 0) & (h != hip_true))) if ident is not None and ident.ok else 0


def run_set(name: str, solver: Solver, catalog, n_seq: int, n_frames: int, seed: int) -> dict:
    """Tracked vs lost-in-space on the tracked frames of ``n_seq`` sequences of set ``name``."""
    cam = solver.camera
    actual = (
        cam.with_pinhole_terms(1.02 * cam.focal_length_px, cam.cx_px + 10.0, cam.cy_px) if name == "drifted" else cam
    )
    rng = np.random.default_rng(seed)
    out = {
        "set": name,
        "frames": 0,
        "tracked": 0,
        "track_ok": 0,
        "lis_ok": 0,
        "track_wrong": 0,
        "lis_wrong": 0,
        "track_ms": [],
        "lis_ms": [],
        "track_cpu_ms": [],
        "lis_cpu_ms": [],
    }
    for _ in range(n_seq):
        frames = simulate_sequence(catalog, actual, n_frames, rng, keep=SPARSE_STARS if name == "sparse" else None)
        tracker = Tracker(solver, dt_s=DT_S)
        for x, y, f, hip in frames:
            c0 = time.process_time()
            r = tracker.feed(x, y, f)
            c1 = time.process_time()
            out["frames"] += 1
            if r.mode != "track":
                continue
            ref = solver.identify_centroids(x, y, f)
            c2 = time.process_time()
            out["track_cpu_ms"].append((c1 - c0) * 1e3)
            out["lis_cpu_ms"].append((c2 - c1) * 1e3)
            out["tracked"] += 1
            out["track_ok"] += int(r.ok)
            out["lis_ok"] += int(ref.ok)
            out["track_wrong"] += _wrong(r.identification, hip)
            out["lis_wrong"] += _wrong(ref.identification, hip)
            out["track_ms"].append(r.timings_ms["identify"])
            out["lis_ms"].append(ref.timings_ms["identify"])
    return out


def _median(values) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def _fmt_row(o: dict) -> str:
    tm, lm = _median(o["track_ms"]), _median(o["lis_ms"])
    tc, lc = _median(o["track_cpu_ms"]), _median(o["lis_cpu_ms"])
    ratio = tm / lm if lm > 0 else float("nan")
    verdict = "goal" if ratio <= GOAL_RATIO else ("target" if ratio <= TARGET_RATIO else "MISSED")
    if o["set"] == "sparse":
        verdict = "n/a"  # lost-in-space gives up early on a few centroids: not the same work
    return (
        f"| {o['set']:<8} | {o['frames']:>6} | {o['tracked']:>7} | {tm:>8.2f} | {lm:>8.2f} | {ratio:>6.3f} "
        f"{verdict:<6} | {tc:>7.2f} | {lc:>7.2f} | {tc / lc if lc > 0 else float('nan'):>9.3f} "
        f"| {o['track_ok']:>8} | {o['lis_ok']:>6} | {o['track_wrong']:>11} | {o['lis_wrong']:>9} |"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 sequences of 12 frames per set")
    ap.add_argument("--sequences", type=int, default=None, help="sequences per set (default 10)")
    ap.add_argument("--frames", type=int, default=None, help="frames per sequence (default 30)")
    ap.add_argument("--seed", type=int, default=16)
    ap.add_argument("--sets", nargs="+", choices=SETS, default=list(SETS))
    args = ap.parse_args(argv)
    n_seq = args.sequences or (3 if args.quick else 10)
    n_frames = args.frames or (12 if args.quick else 30)
    if n_seq < 1 or n_frames < 3:
        ap.error(f"need --sequences >= 1 and --frames >= 3, got {n_seq} and {n_frames}")
    cam = Camera.pinhole(FOCAL_PX, SIZE_PX, SIZE_PX)
    solver = Solver(cam, SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))
    catalog = load_catalog(6.0, 2025.0)
    t0 = time.perf_counter()
    solver.identify_centroids(*simulate_sequence(catalog, cam, 1, np.random.default_rng(0))[0][:3])  # warm-up
    print(
        f"set-up and warm-up {time.perf_counter() - t0:.1f} s; {n_seq} sequences x {n_frames} frames per set, "
        f"{RATE_DEG_S} deg/s, dt {DT_S} s, noise {NOISE_PX} px, {N_FALSE} false stars; target ratio "
        f"<= {TARGET_RATIO} (goal {GOAL_RATIO})"
    )
    print(
        "| set      | frames | tracked | track ms | LIS ms   | ratio         | track CPU | LIS CPU | CPU ratio "
        "| track ok | LIS ok | track wrong | LIS wrong |"
    )
    print(
        "|----------|-------:|--------:|---------:|---------:|--------------:|----------:|--------:|----------:"
        "|---------:|-------:|------------:|----------:|"
    )
    for i, name in enumerate(args.sets):
        print(_fmt_row(run_set(name, solver, catalog, n_seq, n_frames, args.seed + i)), flush=True)
    print(
        "track/LIS ms: median timings_ms['identify'] over the tracked frames (LIS: the same frames and centroids);\n"
        "CPU: median process CPU ms of the whole calls (feed, identify_centroids), steadier under load;\n"
        "sparse: no verdict, lost-in-space fails fast on eight centroids (the point there is frames identified)."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
