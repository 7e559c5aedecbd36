"""Pyramid speed and the paper's Table 3 / Table 4 rows at the vector level.

Prints
* the Pyramid database build time (target <= 1 s) for the paper's camera;
* for Tests 1-8 (Section 3 of the paper; setups defined below from the Table 2
  camera): n_id % (runs identified), n_<3° % (identified runs with attitude
  error < 3°), t_avg ms (mean identify time per frame, best of ``--repeats`` passes,
  target <= 0.14 ms on Test 1), next to the paper's Pyramid values, plus what the paper does not
  report: runs with any wrong HIP and the share of true stars identified;
* the Table 4 sweep: the σ Pyramid assumes, 10-40", on Test 6.

Frames come from :func:`startrack.render.vectors.observe_vectors` (Eq. 2-3):
random attitudes, U[0, 5] spikes, seeded. Perturbations are applied to the
*actual* camera: δf = +0.5 % / +2 % of f; the optical axis moves by 0.5 % / 2 %
of half the imager width (2.56 / 10.24 px) in +x and -y. ``--df-sign -1``
flips δf (the paper gives no sign).

Two modes: "strict" is :func:`identify_pyramid` as shipped; "paper" switches off
the checks this project adds (post-fit residual/scale/presence checks, the
fifth star, close doubles) to compare with the paper's Pyramid, and shows why
they exist (its wrongHIP column).

Usage: .venv/bin/python benchmarks/bench_pyramid.py [--runs 200|1000] [--seed 1] [--tests 1,2,...]
       [--checks strict|paper|both] [--df-sign 1|-1] [--from-scenes] [--no-sweep]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from startrack.attitude import attitude_error_deg, random_attitudes
from startrack.camera import Camera
from startrack.catalog import load_catalog
from startrack.identify.pairs import build_pyramid_database, max_pair_angle_deg
from startrack.identify.pyramid import identify_pyramid
from startrack.render.vectors import observe_vectors

F_MM, PITCH_MM, W, H = 50.47, 0.018, 1024, 1024
MAG_LIMIT = 5.10  # Hp <= 5.10 gives the paper's ~1,673 stars (V <= 5.0 in its catalogue)
EPOCH = 2000.0
N_SPIKES_MAX = 5

# test number: (δf fraction of f, OA offset fraction of half width, sensor σ", Pyramid σ")
TESTS = {
    1: (0.0, 0.0, 10.0, 10.0),
    2: (0.005, 0.0, 10.0, 10.0),
    3: (0.02, 0.0, 10.0, 10.0),
    4: (0.0, 0.005, 10.0, 10.0),
    5: (0.0, 0.02, 10.0, 10.0),
    6: (0.005, 0.005, 10.0, 10.0),
    7: (0.02, 0.02, 10.0, 10.0),
    8: (0.005, 0.005, 15.0, 15.0),
}
# the paper's Table 3, Pyramid columns: n_id %, n_<3° %, t_avg ms
PAPER_TABLE3 = {
    1: (100.0, 100.0, 0.139),
    2: (41.8, 96.651, 10.833),
    3: (9.2, 50.0, 27.778),
    4: (100.0, 100.0, 0.141),
    5: (100.0, 100.0, 0.140),
    6: (41.7, 96.163, 10.887),
    7: (10.2, 42.157, 27.641),
    8: (75.5, 96.026, 6.918),
}
# "paper" mode: the paper's Pyramid, without this project's extra checks (post-fit residual, focal scale,
# predicted stars present, a fifth star, close doubles); "strict" is identify_pyramid's defaults
CHECKS = {
    "strict": {},
    "paper": dict(
        max_residual_sigma=1e9,
        max_rms_sigma=1e9,
        max_scale_sigma=None,
        min_present_fraction=0.0,
        min_identified=4,
        double_sigma=0.0,
    ),
}
PAPER_TABLE4 = {
    10: (41.7, 96.163, 10.887),
    15: (74.6, 96.515, 7.155),
    20: (93.3, 95.498, 3.629),
    25: (98.2, 94.603, 2.648),
    30: (99.3, 95.972, 2.931),
    35: (99.8, 94.890, 4.045),
    40: (99.9, 94.494, 7.264),
}


def cameras(df_frac: float, oa_frac: float, df_sign: float = 1.0) -> tuple[Camera, Camera]:
    """Nominal and actual cameras of a test (actual: f·(1 + δf), principal point + (δ, -δ))."""
    nominal = Camera.from_mm(F_MM, PITCH_MM, W, H)
    d_px = oa_frac * W / 2.0
    cx0, cy0 = nominal.center_px
    actual = Camera.pinhole(nominal.focal_length_px * (1.0 + df_sign * df_frac), W, H, cx0 + d_px, cy0 - d_px)
    return nominal, actual


def scene_setup(test: int):
    """(nominal, actual, sensor σ", Pyramid σ", catalogue) of ``scenes/paper/test<N>.toml``."""
    from startrack.scene import load_scene

    s = load_scene(f"paper/test{test}")
    return (
        s.nominal_camera(),
        s.actual_camera(),
        float(s.centroid_noise.sigma_arcsec),
        float(s.assumed_sigma_arcsec),
        s.load_catalog(),
    )


def make_frames(catalog, nominal, actual, sigma_arcsec, runs, seed):
    rng = np.random.default_rng(seed)
    Rs = random_attitudes(rng, runs)
    return [
        observe_vectors(catalog, R, nominal, actual, sigma_arcsec, rng, int(rng.integers(0, N_SPIKES_MAX + 1)))
        for R in Rs
    ]


def run_frames(frames, db, pyramid_sigma_arcsec, repeats=3, **kw):
    """Identify every frame; returns dict of n_id %, n_<3° %, t_avg ms, wrong-HIP runs, star recall %.

    The frames are identified ``repeats`` times and t_avg is the best pass's
    mean (the machine is shared; the results are the same in every pass).
    """
    t_total = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        results = [identify_pyramid(obs.vectors_cam, db, sigma_arcsec=pyramid_sigma_arcsec, **kw) for obs in frames]
        t_total = min(t_total, time.perf_counter() - t0)
    n_id = n_ok3 = n_wrong = 0
    recall = []
    for obs, res in zip(frames, results):
        if not res.ok:
            continue
        n_id += 1
        n_ok3 += attitude_error_deg(res.R_cam_icrs, obs.R_cam_icrs) < 3.0
        m = res.hip >= 0
        n_wrong += bool(np.any(res.hip[m] != obs.hip[m]))
        recall.append(np.count_nonzero(m & (res.hip == obs.hip)) / max(1, np.count_nonzero(obs.hip >= 0)))
    n = len(frames)
    return {
        "n_id": 100.0 * n_id / n,
        "n_3deg": 100.0 * n_ok3 / n_id if n_id else float("nan"),
        "t_ms": 1e3 * t_total / n,
        "wrong_runs": n_wrong,
        "recall": 100.0 * float(np.mean(recall)) if recall else float("nan"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="frames per test (the paper: 1000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tests", default="1,2,3,4,5,6,7,8")
    ap.add_argument(
        "--from-scenes",
        action="store_true",
        help="take Tests 1-8 from the packaged scenes/paper/test<N>.toml instead of the built-in setups",
    )
    ap.add_argument("--repeats", type=int, default=3, help="timing passes per table row (best is printed)")
    ap.add_argument("--df-sign", type=float, default=1.0, choices=(1.0, -1.0))
    ap.add_argument("--no-sweep", action="store_true", help="skip the Table 4 sweep")
    ap.add_argument(
        "--checks",
        choices=("strict", "paper", "both"),
        default="both",
        help="strict: identify_pyramid's defaults; paper: without the extra post-fit checks",
    )
    args = ap.parse_args(argv)

    catalog = load_catalog(MAG_LIMIT, EPOCH)
    nominal, _ = cameras(0.0, 0.0)
    max_angle = max_pair_angle_deg(nominal)
    build_pyramid_database(catalog, max_angle)  # warm-up (imports, page cache)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        db = build_pyramid_database(catalog, max_angle)
        times.append(time.perf_counter() - t0)
    print(
        f"catalogue Hp <= {MAG_LIMIT}: {len(catalog)} stars; pairs <= {max_angle:.3f} deg (diagonal FOV): "
        f"{db.n_pairs}; database build {min(times) * 1e3:.1f} ms (best of 3, target <= 1000 ms, no cache)"
    )
    # compile the numba core outside the timings
    warm = make_frames(catalog, nominal, nominal, 10.0, 3, 0)
    run_frames(warm, db, 10.0)

    modes = ["strict", "paper"] if args.checks == "both" else [args.checks]
    for mode in modes:
        kw = CHECKS[mode]
        print(
            f"\nTable 3 (Pyramid, {mode} checks), {args.runs} runs per test, seed {args.seed}, "
            f"delta-f sign {args.df_sign:+.0f}"
        )
        hdr = (
            f"{'test':>4} {'df%':>5} {'oa px':>6} {'sig':>4} | {'n_id%':>6} {'n<3deg%':>8} {'t_avg ms':>9} "
            f"{'wrongHIP':>8} {'stars%':>6} | paper: {'n_id%':>6} {'n<3deg%':>8} {'t_avg':>7}"
        )
        print(hdr)
        print("-" * len(hdr))
        for t in [int(x) for x in args.tests.split(",") if x.strip()]:
            df, oa, sig, psig = TESTS[t]
            if args.from_scenes:
                nom, act, sig, psig, scat = scene_setup(t)
                df = act.focal_length_px / nom.focal_length_px - 1.0
                oa = (act.cx_px - nom.cx_px) / (W / 2)
                sdb = build_pyramid_database(scat, max_pair_angle_deg(nom), use_cache=True)
                frames = make_frames(scat, nom, act, sig, args.runs, args.seed + 1000 * t)
                r = run_frames(frames, sdb, psig, args.repeats, **kw)
            else:
                nom, act = cameras(df, oa, args.df_sign)
                frames = make_frames(catalog, nom, act, sig, args.runs, args.seed + 1000 * t)
                r = run_frames(frames, db, psig, args.repeats, **kw)
            p = PAPER_TABLE3[t]
            print(
                f"{t:>4} {100 * df * (1 if args.from_scenes else args.df_sign):>5.1f} {oa * W / 2:>6.2f} "
                f"{sig:>4.0f} | {r['n_id']:>6.1f} "
                f"{r['n_3deg']:>8.3f} {r['t_ms']:>9.3f} {r['wrong_runs']:>8d} {r['recall']:>6.1f} | "
                f"       {p[0]:>6.1f} {p[1]:>8.3f} {p[2]:>7.3f}",
                flush=True,
            )

        if not args.no_sweep:
            print(f"\nTable 4 (Pyramid range-search sigma on Test 6, {mode} checks), {args.runs} runs")
            hdr = (
                f"{'sigma':>5} | {'n_id%':>6} {'n<3deg%':>8} {'t_avg ms':>9} {'wrongHIP':>8} {'stars%':>6} | "
                f"paper: {'n_id%':>6} {'n<3deg%':>8} {'t_avg':>7}"
            )
            print(hdr)
            print("-" * len(hdr))
            df, oa, sig, _ = TESTS[6]
            nom, act = cameras(df, oa, args.df_sign)
            frames = make_frames(catalog, nom, act, sig, args.runs, args.seed + 6000)
            for psig in (10, 15, 20, 25, 30, 35, 40):
                r = run_frames(frames, db, float(psig), args.repeats, **kw)
                p = PAPER_TABLE4[psig]
                print(
                    f"{psig:>5} | {r['n_id']:>6.1f} {r['n_3deg']:>8.3f} {r['t_ms']:>9.3f} {r['wrong_runs']:>8d} "
                    f"{r['recall']:>6.1f} |        {p[0]:>6.1f} {p[1]:>8.3f} {p[2]:>7.3f}",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
