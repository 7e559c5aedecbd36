"""Rendered frames (image bytes and truth) saved by one revision and compared bit for bit by another (a speed
change to the renderer must draw the same random numbers in the same order and do the same arithmetic).

Usage (the baseline from a checkout of it, run from a folder outside this repository so that its code is
imported)::

    PYTHONPATH=BASELINE python benchmarks/render_identity.py save base.pkl
    python benchmarks/render_identity.py cmp base.pkl

Frames 0-2 of seeds 0, 5 and 11 (``Renderer.render_index``) of the paper's eight tests and of variants of the
demo scene that take the renderer's other paths: hot pixels and a trail (the demo itself), a faster trail,
no motion, a sky gradient (every pixel drawn), an elliptical PSF, correlated noise, a tone curve with dark
subtraction, a PSF with a halo, faint-end loss and flux scatter (where the revision has these keys). ``cmp``
prints each differing image and truth key (numbers: the largest difference) and exits 1 on any difference; frames
only the new revision renders are listed, not counted.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
from pathlib import Path

import numpy as np

SEEDS = (0, 5, 11)
FRAMES = 3


def scenes():
    from startrack.scene import load_scene

    for t in range(1, 9):
        yield f"paper/test{t}", load_scene(f"paper/test{t}")
    d = load_scene("demo")
    yield "demo", d
    yield "demo trailed fast", d.with_section("motion", angular_rate_deg_per_s=(0.3, -0.2, 0.5))
    yield "demo still", d.with_section("motion", angular_rate_deg_per_s=(0.0, 0.0, 0.0))
    yield "demo gradient", d.with_section("background", gradient_fraction=(0.2, -0.1))
    yield "demo elliptical", d.with_section("optics", psf_ellipticity=0.3, psf_angle_deg=25.0)
    yield "demo correlated", d.with_section("sensor", noise_correlation_px=0.7)
    yield "demo tone curve", d.with_section("output", gamma=2.2, dark_subtract_adu=20.0)
    try:  # keys a revision may not have yet: skipped there (``cmp`` lists them as new frames)
        yield "demo halo", d.with_section("optics", psf_halo_fraction=0.4, psf_halo_sigma_px=3.0)
        yield (
            "demo photometry",
            d.with_section("photometry", faint_knee_e=2000.0, faint_slope=0.3, flux_scatter_mag=0.2),
        )
    except (TypeError, ValueError):
        pass


def frames() -> dict:
    """``{(scene, seed, index): (image sha256 with dtype and shape, truth JSON)}``."""
    from startrack.render import Renderer

    out = {}
    for name, sc in scenes():
        r = Renderer(sc)
        for seed in SEEDS:
            for i in range(FRAMES):
                f = r.render_index(i, seed=seed)
                im = np.ascontiguousarray(f.image)
                h = hashlib.sha256(im.tobytes() + f"{im.dtype} {im.shape}".encode()).hexdigest()
                out[(name, seed, i)] = (h, json.dumps(f.truth, sort_keys=True))
    return out


def _largest_difference(a, b) -> float | None:
    """The largest |a - b| over the numbers of two JSON values of one structure; None when the structures differ."""
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return abs(float(a) - float(b))
    if isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys():
        d = [_largest_difference(a[k], b[k]) for k in a]
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        d = [_largest_difference(x, y) for x, y in zip(a, b)]
    else:
        return 0.0 if a == b else None
    return None if any(x is None for x in d) else max(d, default=0.0)


def compare(old: dict, new: dict) -> int:
    """Print every difference; the number of differing frames."""
    bad = 0
    for key in sorted(set(old) | set(new)):
        if key not in old:  # a variant the old revision cannot render: nothing to compare
            print(f"{key}: only in new")
            continue
        if key not in new:
            print(f"{key}: only in old")
            bad += 1
            continue
        (ha, ta), (hb, tb) = old[key], new[key]
        msgs = [] if ha == hb else ["image differs"]
        if ta != tb:
            a, b = json.loads(ta), json.loads(tb)
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    d = _largest_difference(a.get(k), b.get(k))
                    msgs.append(f"truth {k} differs" + ("" if d is None else f" (largest difference {d:.3g})"))
        if msgs:
            print(f"{key}: " + "; ".join(msgs))
            bad += 1
    print(f"{len(new)} frames, {bad} differ")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("save", "cmp"))
    ap.add_argument("pickle", type=Path)
    args = ap.parse_args(argv)
    got = frames()
    if args.mode == "save":
        args.pickle.write_bytes(pickle.dumps(got))
        print(f"saved {len(got)} frames to {args.pickle}")
        return 0
    return 1 if compare(pickle.loads(args.pickle.read_bytes()), got) else 0


if __name__ == "__main__":
    sys.exit(main())
