"""Every field of ``extract_centroids``' result on frame folders, saved by one revision and compared bit for bit
by another (a speed change to the centroid stage must leave its answers exactly as they were).

Usage (the baseline from a checkout of it, run from a folder outside this repository so that its code is
imported)::

    PYTHONPATH=BASELINE python benchmarks/centroid_identity.py save base.pkl FOLDER ...
    python benchmarks/centroid_identity.py cmp base.pkl FOLDER ...

Each image (``*.png``, ``*.tif*``, ``*.jpg``) of each FOLDER is read with ``startrack.imageio.read_image`` and
centroided with the defaults and a few option variants (Gaussian refinement, k_sigma 3 with max_stars,
filter_px 5 and 1), and as read by OpenCV unchanged (8/16-bit, colour); small synthetic frames (degenerate
cell grids, NaN/inf) are added. ``cmp`` prints each differing field and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

PATTERNS = ("*.png", "*.tif", "*.tiff", "*.jpg")


def frames(folders):
    for folder in folders:
        for pat in PATTERNS:
            yield from (str(p) for p in sorted(Path(folder).glob(pat)))


def variants(path):
    import cv2

    from startrack.imageio import read_image

    im = read_image(path)
    yield "f32", im, {}
    yield "f32_gauss", im, {"refine": "gaussian"}
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is not None and raw.ndim == 2:
        yield "native", raw, {}
    elif raw is not None:
        yield "colour", raw[:, :, ::-1][:, :, :3], {}
    yield "f32_k3_max50", im, {"k_sigma": 3.0, "max_stars": 50}
    yield "f32_filter5", im, {"filter_px": 5}
    yield "f32_filter1", im, {"filter_px": 1}


def synthetic():
    """Small and odd-shaped frames (degenerate cell grids, borders), integer and float, with NaN/inf."""
    rng = np.random.default_rng(11)
    for shape in [(1, 1), (2, 3), (3, 3), (5, 5), (7, 400), (400, 7), (50, 70), (64, 1), (130, 97), (33, 200)]:
        img = rng.normal(100, 3, shape)
        for _ in range(max(1, img.size // 400)):
            y, x = rng.integers(0, shape[0]), rng.integers(0, shape[1])
            img[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2] += rng.uniform(50, 3000)
        yield f"syn{shape}_f64", img, {}
        yield f"syn{shape}_u16", np.clip(np.round(img), 0, 65535).astype(np.uint16), {}
        f = img.astype(np.float32)
        f.flat[rng.integers(0, f.size)] = np.nan
        yield f"syn{shape}_nan", f, {}
        g = np.round(img).astype(np.float32)
        g.flat[rng.integers(0, g.size)] = -np.inf
        yield f"syn{shape}_ninf", g, {}


def flatten(res) -> dict:
    """The result's fields (the background map's arrays apart), without the timings."""
    out = {}
    for k, v in vars(res).items():
        if k == "timings_ms":
            continue
        if k == "background" and v is not None:
            out.update({"bg." + kk: vv for kk, vv in vars(v).items() if not kk.startswith("_")})
            continue
        out[k] = v
    return out


def run(folders) -> dict:
    from startrack.centroid import extract_centroids

    data = {("synthetic", name): flatten(extract_centroids(im, **kw)) for name, im, kw in synthetic()}
    for p in frames(folders):
        for name, im, kw in variants(p):
            data[(p, name)] = flatten(extract_centroids(im, **kw))
    return data


def same(a, b) -> bool:
    """Bit for bit (arrays: dtype, shape and bytes; floats: their bytes)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, float) and isinstance(b, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()
    return type(a) is type(b) and a == b


def compare(base: dict, data: dict) -> int:
    """Print the differences; their number."""
    bad = 0
    if set(base) != set(data):
        print("different cases:", sorted(set(base) ^ set(data)))
        bad += 1
    for key in sorted(set(base) & set(data)):
        a, b = base[key], data[key]
        if set(a) != set(b):
            print(key, "fields differ:", sorted(set(a) ^ set(b)))
            bad += 1
            continue
        for f in a:
            if not same(a[f], b[f]):
                print(key, f, "differs")
                bad += 1
    n_stars = sum(len(v["x"]) for v in data.values())
    print(f"{len(data)} cases, {n_stars} stars, {bad} differences")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("save", "cmp"))
    ap.add_argument("pickle", type=Path)
    ap.add_argument("folders", nargs="+", type=Path)
    args = ap.parse_args(argv)
    data = run(args.folders)
    if args.mode == "save":
        args.pickle.write_bytes(pickle.dumps(data))
        print(f"saved {len(data)} results to {args.pickle}")
        return 0
    return 1 if compare(pickle.loads(args.pickle.read_bytes()), data) else 0


if __name__ == "__main__":
    sys.exit(main())
