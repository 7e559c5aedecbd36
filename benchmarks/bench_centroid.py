"""Centroiding benchmark: speed, accuracy and recall of startrack.centroid and its peers.

Frames: startrack.render's demo scene (the paper's camera: 1024×1024 px, f = 2803.9 px,
12-bit sensor in 16-bit frames, read/shot noise, hot pixels, false stars, slow roll),
and for the error-vs-SNR curve a dense synthetic grid of isolated stars (the
generator of tests/test_centroid.py). Peers are measured on the same frames in
the same run when installed: cedar-solve (``tetra3.get_centroids_from_image``,
defaults) and ``tetra3rs.extract_centroids`` (defaults, one thread). Every
method runs on one core (OpenCV and tetra3rs limited to one thread).

SNR of a true star: F / sqrt(F + 4π(σ² + 1/12)(B + R²)) in electrons (F star flux,
σ PSF, B background per pixel, R read noise): the optimal PSF-fit SNR.

Speed on the same frames for startrack and tetra3rs: the demo frames above, the paper's
Test 1 frames (rendered here) and, when STARTRACK_REAL_DATA points at the real frames
(../shared/real), every real frame, with startrack's per-stage timings (``timings_ms``).
Wall time is the median of ``--repeat`` calls; CPU time (process time, all threads) is what
a busy machine inflates least.

Usage: .venv/bin/python benchmarks/run.py centroid      (or this file with --frames N)
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]


def _methods():
    """name → function(image uint16) -> (N, 2) [x, y] in startrack's pixel convention, brightest first."""
    import cv2

    cv2.setNumThreads(1)
    from startrack.centroid import extract_centroids

    m = {
        "startrack": lambda im: extract_centroids(im).xy,
        "startrack gauss": lambda im: extract_centroids(im, refine="gaussian").xy,
    }
    try:
        import tetra3rs

        def t3rs(im):
            r = tetra3rs.extract_centroids(im, threads=1)
            h, w = im.shape
            return np.array([[c.x + (w - 1) / 2.0, c.y + (h - 1) / 2.0] for c in r.centroids]).reshape(-1, 2)

        m["tetra3rs"] = t3rs
    except ImportError:
        print("(tetra3rs not installed: skipped)")
    try:
        import tetra3

        def cedar(im):  # (y, x) with pixel centres at +0.5
            c = np.asarray(tetra3.get_centroids_from_image(im), float).reshape(-1, 2)
            return c[:, ::-1] - 0.5

        m["cedar-solve"] = cedar
    except ImportError:
        print("(cedar-solve / tetra3 not installed: skipped)")
    return m


def _synth_module():
    spec = importlib.util.spec_from_file_location("_test_centroid_gen", ROOT / "tests" / "test_centroid.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _render_frames(n_frames: int):
    from startrack.render.renderer import Renderer
    from startrack.scene import load_scene

    scene = load_scene("demo")
    r = Renderer(scene)
    frames = [r.render_index(i) for i in range(n_frames)]
    return scene, r, frames


def _truth_arrays(scene, renderer, truth):
    s = scene.sensor
    sig = scene.optics.psf_sigma_px
    stars = truth["stars"]
    xy = np.array([[t["x"], t["y"]] for t in stars], float).reshape(-1, 2)
    f = np.array([t["flux_e"] for t in stars], float)
    bg_e = float(np.mean(renderer.background_e))
    snr = f / np.sqrt(f + 4 * np.pi * (sig**2 + 1 / 12) * (bg_e + s.read_noise_e**2))
    peak_e = f * 0.147 / sig**2 + bg_e
    sat = (peak_e >= s.full_well_e) | (peak_e / s.gain_e_per_adu + s.bias_adu >= 2**s.bit_depth - 1)
    spikes = np.array([[t["x"], t["y"]] for t in truth["spikes"]], float).reshape(-1, 2)
    hot = np.array([[t["x"], t["y"]] for t in truth["hot_pixels"]], float).reshape(-1, 2)
    h, w = truth["image_shape"]
    inside = (xy[:, 0] > 4) & (xy[:, 0] < w - 5) & (xy[:, 1] > 4) & (xy[:, 1] < h - 5)
    tree = cKDTree(xy) if len(xy) else None
    crowd = np.array([len(tree.query_ball_point(p, 6.0)) > 1 for p in xy]) if len(xy) else np.zeros(0, bool)
    return xy, snr, sat, inside & ~crowd, spikes, hot


def _time(fn, img, repeat):
    """Wall and process CPU times (s) of ``repeat`` calls; CPU time is what a busy machine cannot inflate much."""
    ts, cs = [], []
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = fn(img)
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return out, ts, cs


def bench_frames(methods, n_frames, repeat):
    scene, renderer, frames = _render_frames(n_frames)
    n_stars = [len(f.truth["stars"]) for f in frames]
    print(
        f"demo scene: {n_frames} frames 1024x1024 uint16 (12-bit), f = {scene.focal_length_px:.1f} px, "
        f"PSF sigma {scene.optics.psf_sigma_px} px, stars per frame {min(n_stars)}-{max(n_stars)} "
        f"(median {int(np.median(n_stars))}), {len(frames[0].truth['hot_pixels'])} hot pixels"
    )
    rows = []
    for name, fn in methods.items():
        fn(frames[0].image)  # warm-up (imports, JIT, caches)
        times, cpus, hits, errs_hi, errs_mid, n_false, hot_rep, hot_n, sat_ok, sat_n = [], [], [], [], [], 0, 0, 0, 0, 0
        for fr in frames:
            xy_det, ts, cs = _time(fn, fr.image, repeat)
            times.extend(ts)
            cpus.extend(cs)
            xy, snr, sat, clean, spikes, hot = _truth_arrays(scene, renderer, fr.truth)
            if len(xy_det) == 0:
                hits.append(np.zeros(int(np.sum(clean & ~sat & (snr >= 10))), bool))
                continue
            tree = cKDTree(xy_det)
            d, j = tree.query(xy)
            sel = clean & ~sat & (snr >= 10)
            hits.append(d[sel] < 1.5)
            errs_hi.append(d[clean & ~sat & (snr >= 50) & (d < 1.5)])
            errs_mid.append(d[clean & ~sat & (snr >= 20) & (snr < 50) & (d < 1.5)])
            for k in np.nonzero(sat & clean)[0]:
                near = tree.query_ball_point(xy[k], 8.0)
                sat_n += 1
                sat_ok += int(len(near) == 1 and d[k] <= 0.3)
            src = np.vstack([xy, spikes])
            dd = cKDTree(src).query(xy_det)[0]
            real = dd < 3.0
            if len(hot):
                far = cKDTree(src).query(hot)[0] > 4
                dh = tree.query(hot[far])[0]
                hot_rep += int(np.sum(dh < 1.5))
                hot_n += int(far.sum())
                real |= cKDTree(hot).query(xy_det)[0] < 1.5
            n_false += int(np.sum(~real))
        hits = np.concatenate(hits)
        e_hi = np.concatenate(errs_hi) if errs_hi else np.zeros(0)
        e_mid = np.concatenate(errs_mid) if errs_mid else np.zeros(0)
        rows.append(
            (
                name,
                np.median(times) * 1e3,
                np.min(times) * 1e3,
                np.median(cpus) * 1e3,
                hits.mean() if hits.size else np.nan,
                hits.size,
                np.sqrt(np.mean(e_hi**2)) if e_hi.size else np.nan,
                e_hi.size,
                np.sqrt(np.mean(e_mid**2)) if e_mid.size else np.nan,
                e_mid.size,
                hot_rep / hot_n if hot_n else np.nan,
                n_false / len(frames),
                sat_ok,
                sat_n,
            )
        )
    print(
        f"\n{'method':16s} {'median ms':>9s} {'min ms':>7s} {'cpu ms':>7s} {'recall SNR>=10':>15s} "
        f"{'rms SNR>=50':>13s} {'rms SNR 20-50':>14s} {'hot reported':>12s} {'false/frame':>11s} "
        f"{'saturated ok':>12s}"
    )
    base, base_cpu = rows[0][1], rows[0][3]
    for r in rows:
        print(
            f"{r[0]:16s} {r[1]:9.2f} {r[2]:7.2f} {r[3]:7.2f} {r[4]:7.4f} (n={r[5]:3d}) {r[6]:6.3f} (n={r[7]:3d}) "
            f"{r[8]:6.3f} (n={r[9]:3d}) {r[10]:12.3f} {r[11]:11.2f} {r[12]:5d}/{r[13]:<6d}"
        )
    print(
        "\ntime ratio to startrack (median wall / median cpu):",
        ", ".join(f"{r[0]} {r[1] / base:.2f}x / {r[3] / base_cpu:.2f}x" for r in rows),
    )
    return rows


def bench_saturated(methods):
    """Frames centred near the brightest stars (saturated at 4095 ADU): one centroid within 0.3 px?"""
    from startrack.attitude import R_from_radec_roll
    from startrack.render.renderer import Renderer
    from startrack.scene import load_scene

    scene = load_scene("demo").with_section("motion", angular_rate_deg_per_s=[0.0, 0.0, 0.0])
    r = Renderer(scene)
    targets = [
        (101.287, -16.716),
        (95.988, -52.696),
        (213.915, 19.182),
        (279.235, 38.784),
        (78.634, -8.202),
        (114.825, 5.225),
        (88.793, 7.407),
        (24.429, -57.237),
    ]  # Sirius Canopus Arcturus Vega Rigel ...
    frames = [
        r.render(R_from_radec_roll(ra + 0.4, dec - 0.3, 30.0 * k), np.random.default_rng(k), n_spikes=0)
        for k, (ra, dec) in enumerate(targets)
    ]
    n_clip = sum(
        int(
            fr.image[int(round(fr.truth["stars"][0]["y"])), int(round(fr.truth["stars"][0]["x"]))]
            >= 2**scene.sensor.bit_depth - 1
        )
        for fr in frames
    )
    mags = [fr.truth["stars"][0]["mag"] for fr in frames]
    print(
        f"\nsaturated bright stars: {len(frames)} frames near the brightest stars (Hp {min(mags):.1f}.."
        f"{max(mags):.1f}); {n_clip} of them clipped at {2**scene.sensor.bit_depth - 1} ADU at the star's centre"
    )
    print(f"{'method':16s} {'one centroid <= 0.3 px':>23s} {'centroids within 8 px':>22s} {'error px':>9s}")
    for name, fn in methods.items():
        good, counts, errs = 0, [], []
        for fr in frames:
            st = fr.truth["stars"][0]
            det = fn(fr.image)
            d = np.hypot(det[:, 0] - st["x"], det[:, 1] - st["y"]) if len(det) else np.array([np.inf])
            counts.append(int(np.sum(d < 8)))
            errs.append(float(d.min()))
            good += int(counts[-1] == 1 and d.min() <= 0.3)
        print(f"{name:16s} {good:>17d}/{len(frames):<5d} {'/'.join(map(str, counts)):>22s} {np.median(errs):9.3f}")


def bench_snr_curve(methods, seed=1):
    gen = _synth_module()
    bins = [(5, 10), (10, 15), (15, 20), (20, 30), (30, 50), (50, 100), (100, 300), (300, 1000)]
    sigma, bg_e, read_e = 1.0, gen.BG_E, gen.READ_E
    rng = np.random.default_rng(seed)
    shape = (1024, 1024)
    table = {name: [] for name in methods}
    for lo, hi in bins:
        xs, ys = gen.grid_positions(rng, shape, 24)
        snr = rng.uniform(lo, hi, xs.size)
        img = gen.synth_frame(rng, shape, xs, ys, gen.flux_for_snr(snr, sigma, bg_e, read_e), sigma, bg_e, read_e)
        for name, fn in methods.items():
            det = fn(img)
            if len(det) == 0:
                table[name].append((0.0, np.nan))
                continue
            d = cKDTree(det).query(np.column_stack([xs, ys]))[0]
            ok = d < 1.5
            table[name].append((ok.mean(), np.sqrt(np.mean(d[ok] ** 2)) if ok.any() else np.nan))
    print(
        f"\nerror vs SNR: synthetic grid, PSF sigma {sigma} px, background {bg_e:.0f} e, read noise {read_e:.0f} e, "
        f"{xs.size} isolated stars per bin; cells: recall / RMS error px"
    )
    print(f"{'SNR':>9s} " + " ".join(f"{n:>19s}" for n in methods))
    for k, (lo, hi) in enumerate(bins):
        print(f"{lo:>4d}-{hi:<4d} " + " ".join(f"{table[n][k][0]:8.3f} / {table[n][k][1]:7.4f}" for n in methods))
    return table


def _speed_row(name, fn, img, repeat):
    """(name, median wall ms, median CPU ms, detections) of ``fn(img)``."""
    fn(img)
    out, ts, cs = _time(fn, img, repeat)
    return name, np.median(ts) * 1e3, np.median(cs) * 1e3, len(out)


def _stage_ms(img, repeat):
    """startrack's median ``timings_ms`` per stage over ``repeat`` calls."""
    from startrack.centroid import extract_centroids

    runs = [extract_centroids(img).timings_ms for _ in range(repeat)]
    return {k: float(np.median([r.get(k, np.nan) for r in runs])) for k in ("background", "detect", "measure")}


def _paper_frames(n_frames: int):
    from startrack.render.renderer import Renderer
    from startrack.scene import load_scene

    r = Renderer(load_scene("paper/test1"))
    return [(f"paper test1 #{i}", r.render_index(i).image) for i in range(n_frames)]


def _real_frames():
    """(label, image) of every real frame under $STARTRACK_REAL_DATA, or [] without it."""
    root = os.environ.get("STARTRACK_REAL_DATA")
    if not root or not Path(root).is_dir():
        print("\n(STARTRACK_REAL_DATA not set: real frames skipped)")
        return []
    from startrack.imageio import read_image

    paths = sorted(p for ext in ("*.tiff", "*.png", "*.jpg") for p in Path(root).rglob(ext))
    return [(f"{p.parent.name}/{p.name}", read_image(p)) for p in paths]


def bench_speed_same_frames(methods, n_paper: int, repeat: int):
    """Per frame: startrack vs tetra3rs (wall / CPU ms, detections) and startrack's stage times."""
    names = [n for n in ("startrack", "tetra3rs") if n in methods]
    frames = _paper_frames(n_paper) + _real_frames()
    print(f"\nspeed on the same frames (median of {repeat}; wall / CPU ms, detections; startrack stages ms)")
    print(
        f"{'frame':46s} {'shape':>10s} "
        + " ".join(f"{n:>22s}" for n in names)
        + f" {'background':>10s} {'detect':>7s} {'measure':>7s}"
    )
    ratios = {}
    for label, img in frames:
        rows = [_speed_row(n, methods[n], img, repeat) for n in names]
        st = _stage_ms(img, repeat)
        group = label.split(" #")[0].split("/")[0]
        ratios.setdefault(group, []).append(rows[0][2] / rows[-1][2])
        print(
            f"{label[-46:]:46s} {str(img.shape[1]) + 'x' + str(img.shape[0]):>10s} "
            + " ".join(f"{r[1]:7.2f} / {r[2]:6.2f} {r[3]:5d}" for r in rows)
            + f" {st['background']:10.2f} {st['detect']:7.2f} {st['measure']:7.2f}"
        )
    if len(names) == 2:
        print(
            "CPU time startrack / tetra3rs (median per group): "
            + ", ".join(f"{g} {np.median(v):.2f}x" for g, v in ratios.items())
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_centroid", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--no-curve", action="store_true")
    p.add_argument("--paper-frames", type=int, default=5, help="paper Test 1 frames in the same-frames speed table")
    p.add_argument("--speed-only", action="store_true", help="only the same-frames speed table")
    a = p.parse_args([] if argv is None else argv)
    methods = _methods()
    if a.speed_only:
        bench_speed_same_frames(methods, a.paper_frames, a.repeat)
        return 0
    bench_frames(methods, a.frames, a.repeat)
    bench_saturated(methods)
    if not a.no_curve:
        bench_snr_curve(methods)
    bench_speed_same_frames(methods, a.paper_frames, a.repeat)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
