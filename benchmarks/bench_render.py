"""Render benchmark: catalogue load from cache, one 1024x1024 paper-camera frame, the vector model.

Targets (issue 2): a frame of the paper's camera (mag <= 6, ~40 stars, noise,
5 spikes) renders in <= 20 ms median on one core; the catalogue loads from
cache in <= 50 ms.

    .venv/bin/python benchmarks/run.py render
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from startrack.attitude import random_attitudes
from startrack.catalog import load_catalog
from startrack.frames import write_image
from startrack.render import Renderer
from startrack.render.vectors import observe_vectors
from startrack.scene import load_scene


def _timeit(fn, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return np.array(out) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_render")
    ap.add_argument("--frames", type=int, default=60, help="frames per timing (default 60)")
    args = ap.parse_args(argv)
    n = args.frames

    load_catalog(6.0, 2025.0)  # make sure the cache exists
    t_cat = _timeit(lambda: load_catalog(6.0, 2025.0), 15)

    scene = load_scene("paper/test1").with_section("catalog", mag_limit=6.0)
    t0 = time.perf_counter()
    r = Renderer(scene)
    t_init = (time.perf_counter() - t0) * 1e3
    Rs = random_attitudes(np.random.default_rng(0), n)
    rngs = iter([np.random.default_rng(i) for i in range(10 * n)])
    r.render(Rs[0], next(rngs), n_spikes=5)  # warm-up
    counts = []

    calls = [0]

    def one():
        fr = r.render(Rs[calls[0] % n], next(rngs), n_spikes=5)
        counts.append(len(fr.truth["stars"]))
        calls[0] += 1

    t_frame = _timeit(one, n)
    t_signal = _timeit(lambda: r.signal_e(Rs[0], np.random.default_rng(1), n_spikes=5), n)
    idx, val, _, _ = r.signal_e(Rs[0], np.random.default_rng(1), n_spikes=5)
    t_expose = _timeit(lambda: r.expose(idx, val, np.random.default_rng(2)), n)

    demo = Renderer(load_scene("demo"))
    k = iter(range(10 * n))
    t_demo = _timeit(lambda: demo.render_index(next(k)), max(10, n // 3))

    grad = Renderer(scene.with_section("background", gradient_fraction=[0.3, -0.2]), catalog=r.catalog)
    t_grad = _timeit(lambda: grad.render(Rs[0], np.random.default_rng(5), n_spikes=5), max(5, n // 6))

    img = r.render(Rs[0], np.random.default_rng(3), n_spikes=5).image
    with tempfile.TemporaryDirectory() as d:
        t_png = _timeit(lambda: write_image(os.path.join(d, "f.png"), img), 10)

    cat5 = load_catalog(5.10, 2025.0)
    nom, act = scene.nominal_camera(), scene.actual_camera()
    rv = np.random.default_rng(4)
    t_vec = _timeit(lambda: observe_vectors(cat5, Rs[0], nom, act, 10.0, rv, n_spikes=5), n)

    rows = [
        (f"catalogue load from cache (Hp<=6, {len(r.catalog)} stars)", t_cat, 50.0),
        ("Renderer init (catalogue + noise tables)", np.array([t_init]), None),
        (
            f"render frame 1024x1024, paper camera, Hp<=6 (mean {np.mean(counts):.0f} stars), 5 spikes, noise",
            t_frame,
            20.0,
        ),
        ("  of which signal (stars in view, PSF stamps)", t_signal, None),
        ("  of which exposure (background, noise, ADC)", t_expose, None),
        ("render demo frame (with motion smear, hot pixels)", t_demo, None),
        ("render with a sky gradient (every pixel drawn by Poisson + normal)", t_grad, None),
        ("write 16-bit PNG (not part of the target)", t_png, None),
        ("vector model observe_vectors (Hp<=5.10)", t_vec, None),
    ]
    print(f"{'what':<86} {'median ms':>10} {'p90 ms':>8} {'target':>8} {'ok':>4}")
    for name, t, target in rows:
        med, p90 = np.median(t), np.percentile(t, 90)
        ok = "" if target is None else ("yes" if med <= target else "NO")
        tgt = "" if target is None else f"<= {target:g}"
        print(f"{name:<86} {med:>10.2f} {p90:>8.2f} {tgt:>8} {ok:>4}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
