"""Camera twins of the real sets: ``startrack fit-scene`` on each, real against twin frame by frame (issue 19).

For each set of ../shared/real (the sets and nominal cameras of benchmarks/bench_real.py) the nominal
camera is written with ``startrack camera``, then ``startrack fit-scene DIR -o SET.toml --nominal
NOMINAL --report SET.md`` calibrates it, fits the scene and compares the twin (replayed at every
identified frame's attitude, exposure and sky level) with the real frames through one centroider and
solver: the medians over pairs, and pair by pair.

    python benchmarks/bench_twin.py [DATA] [--markdown docs/camera-twin.md] [--keep OUT/] [--evaluate-runs N]

DATA defaults to $STARTRACK_REAL_DATA, else ../shared/real. With ``--markdown`` the page (and the
flux-magnitude figures in docs/figures/) is written; with ``--evaluate-runs N`` each fitted scene is
also run through ``startrack evaluate`` (N runs, both levels, no peers) and the page gets its table.
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import sys
import tempfile
import time
from contextlib import redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from startrack.app.twin.report_md import format_value  # noqa: E402 - after the path set-up

TERMS = [
    ("sensor.gain_e_per_adu", "gain, e/ADU"),
    ("sensor.read_noise_e", "read noise, e"),
    ("sensor.bias_adu", "bias, ADU"),
    ("output.dark_subtract_adu", "dark subtraction, ADU"),
    ("output.gamma", "tone curve γ"),
    ("sensor.exposure_s", "exposure, s"),
    ("background.sky_e_per_s", "sky, e/s"),
    ("background.gradient_fraction", "gradient [gx, gy]"),
    ("optics.psf_sigma_px", "PSF σ, px"),
    ("optics.psf_sigma_radial_fraction", "PSF radial fraction"),
    ("optics.psf_ellipticity", "PSF ellipticity"),
    ("optics.psf_angle_deg", "PSF angle, deg"),
    ("optics.psf_halo_fraction", "PSF halo share of the light"),
    ("optics.psf_halo_sigma_px", "PSF halo σ, px"),
    ("optics.position_scatter_px", "stars' position scatter, px per axis"),
    ("sensor.zero_point_photons_per_s", "zero point, e/s at Hp 0"),
    ("photometry.colour_term", "colour term (B-V)"),
    ("photometry.faint_knee_e", "faint-end knee F_k, e"),
    ("photometry.faint_slope", "faint-end slope p"),
    ("diagnostics.flux_scatter_mag", "star-to-star flux scatter, mag (not rendered)"),
    ("vignetting.radial_coeffs", "vignetting [v2, v4]"),
    ("sensor.hot_pixel_map", "hot pixels"),
    ("catalog.mag_limit", "magnitude limit"),
    ("catalog.render_mag_limit", "render magnitude limit"),
    ("false_stars.max_count", "false stars max_count"),
    ("sensor.noise_correlation_px", "noise correlation σ, px (white: 0)"),
    ("diagnostics.noise_correlation", "4 var(2×2 bins)/var(pixels) (white: 1)"),
    ("diagnostics.false_star_sigma_px", "compact false detections' σ, px (not rendered)"),
]


def _cli(argv) -> int:
    from startrack.cli import main

    buf = io.StringIO()
    with redirect_stdout(buf):
        return main([str(a) for a in argv])


def _sets():
    import bench_real

    return bench_real._sets(bench_real._refs())


EVAL_ALGORITHMS = ("pyramid", "ndsia", "auto")


def run_evaluate(scene: Path, runs: int, out: Path) -> dict:
    """``startrack evaluate SCENE --runs N --level both --no-peers``: the fitted camera's Monte-Carlo results."""
    argv = ["evaluate", scene, "--runs", runs, "--level", "both", "--no-peers", "--no-figures", "-q"]
    t0 = time.perf_counter()
    rc = _cli([*argv, "--algorithms", ",".join(EVAL_ALGORITHMS), "-o", out])
    if rc != 0:
        raise RuntimeError(f"evaluate {scene} exited {rc}")
    res = json.loads((out / "results.json").read_text())
    res["_seconds"] = time.perf_counter() - t0
    return res


def evaluate_table(results: dict) -> list[str]:
    """Markdown: per set, level and algorithm, the identification rate and the attitude error."""
    lines = [
        "| set | level | algorithm | runs | n_id % | att. err. median ″ | att. err. p99 ″ | wrong ids |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n, r in results.items():
        ev = r.get("_evaluate")
        if ev is None:
            continue
        for row in ev["summary"]:
            if row["table"] != "3":
                continue
            med, p99 = row["attitude_error_median_arcsec"], row["attitude_error_p99_arcsec"]
            lines.append(
                f"| {n} | {row['level']} | {row['algorithm']} | {row['runs']} | {row['n_id_pct']:.0f} | "
                f"{'–' if med is None else format(med, '.3g')} | {'–' if p99 is None else format(p99, '.3g')} | "
                f"{row['wrong_ids']} |"
            )
    return lines


def run_set(name, spec, data: Path, out: Path) -> dict:
    folder, cam_args = spec[0], spec[1]
    out.mkdir(parents=True, exist_ok=True)
    nominal = out / "nominal.cameramodel"
    if _cli(["camera", *cam_args, "-o", nominal]) != 0:
        raise RuntimeError(f"startrack camera {' '.join(cam_args)} failed")
    scene = out / f"{name}.toml"
    t0 = time.perf_counter()
    rc = _cli(["fit-scene", data / folder, "-o", scene, "--nominal", nominal, "--report", out / f"{name}.md", "-q"])
    if rc != 0:
        raise RuntimeError(f"fit-scene {folder} exited {rc}")
    rep = json.loads(scene.with_name(f"{name}.fit.json").read_text())
    rep["_seconds"] = time.perf_counter() - t0
    rep["_folder"], rep["_cam_args"] = folder, cam_args
    return rep


PAIR_KEYS = ("background_adu", "noise_adu", "psf_sigma_px", "detections", "identified", "zero_point_mag")


def pair_deviations(comparison: dict, key: str) -> list[float]:
    """Per pair: |twin/real - 1| (the zero point: |twin - real|, mag); pairs missing either side left out."""
    out = []
    for p in comparison["pairs"]:
        a, b = p["twin"].get(key), p["real"].get(key)
        if a is None or b is None or (key != "zero_point_mag" and not b):
            continue
        out.append(abs(a - b) if key == "zero_point_mag" else abs(a / b - 1))
    return out


def pair_table(results: dict) -> list[str]:
    """Markdown: per quantity and set, the pairs within the target and the worst pair's deviation."""
    names = list(results)
    targets = results[names[0]]["comparison"]["summary"]
    lines = [
        "| quantity | target | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for key in PAIR_KEYS:
        tol = targets[key]["target"]
        unit = " mag" if key == "zero_point_mag" else ""
        cells = []
        for n in names:
            d = pair_deviations(results[n]["comparison"], key)
            ok = sum(x <= tol for x in d)
            cells.append(f"{ok}/{len(d)}, worst {max(d):.3f}{unit}" if d else "–")
        lines.append(f"| {key} | ± {tol:g}{unit} | " + " | ".join(cells) + " |")
    return lines


def markdown(results: dict, figures: dict, evaluate_runs: int = 0) -> list[str]:
    names = list(results)
    command_tail = f" --evaluate-runs {evaluate_runs}" if evaluate_runs else ""
    lines = [
        "# Camera twins of the real sets",
        "",
        f"Generated by `python benchmarks/bench_twin.py --markdown docs/camera-twin.md{command_tail}` (issue 19): for "
        "each set of",
        "`../shared/real`, `startrack fit-scene DIR -o SET.toml --nominal NOMINAL --report SET.md` with the set's",
        "nominal camera (`startrack camera ...`, as in docs/real-data.md), calibrated on the frames first. Each",
        "value is the fit's, ± 1σ where the frames determine it; *assumed* where they do not (the scene's",
        "comments and `SET.fit.json` say why). Then the twin is rendered at every identified frame's attitude",
        "(refitted to the twin's camera from the identified stars), exposure and sky level (the fit's",
        "`frames[].sky_e_per_s`; where a folder mixes gains, each frame's zero point too:",
        "`frames[].zero_point_scale`), and both frames of each pair go through startrack's centroider and",
        "identification.",
        "",
        "## Real against twin (medians over frame pairs of twin / real)",
        "",
        "| quantity | target | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    first = results[names[0]]["comparison"]["summary"]
    for key in first:
        tol = first[key]["target"]
        cells = []
        for n in names:
            s = results[n]["comparison"]["summary"][key]
            v = s.get("median_ratio", s.get("median_difference_mag"))
            shown = "–" if v is None else (f"{v:+.3f} mag" if key == "zero_point_mag" else f"{v:.3f}")
            cells.append(f"{shown} {'✓' if s['met'] else '✗'}")
        unit = " mag" if key == "zero_point_mag" else ""
        lines.append(f"| {key} | ± {tol:g}{unit} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Pair by pair (pairs within the target, and the worst pair's |twin/real − 1|)",
        "",
        *pair_table(results),
        "",
        "Each twin frame is rendered at its real frame's own sky level and exposure, so background and noise",
        "are compared pair by pair (ESA's sky varies 3× between frames). Where the frames' noise is",
        "correlated between pixels (openstartracker's demosaiced and median-subtracted PNGs: R_3 = 9 ×",
        "var(3×3 block means)/var(pixels) above white noise's), the twin renders it correlated by a",
        "Gaussian (`[sensor] noise_correlation_px`, moved until the twin's R_3 is the real frames'), and on",
        "dark-subtracted or quantised frames the read noise is matched on the noise the centroider's",
        "detection sees (the 3×3 box-filtered image's), alternating with the bias that keeps the clipped",
        "background level.",
        "",
        "## Monte-Carlo results for the camera",
        "",
        "A fitted scene is a scene like any other: `startrack evaluate SET.toml --runs 1000 --level both",
        "-o OUT/` gives Tables 3–4-style results (identification rate, attitude error, per-star precision,",
        "the Cramér–Rao bound) for that camera at uniform random attitudes, with its fitted sensor, optics,",
        "false stars (at their fitted magnitudes at the vector level too) and, at the vector level, its",
        "fitted centroid error (`[centroid_noise] sigma_arcsec`: the real frames' median residual).",
        "",
        *(
            [
                f"With `--evaluate-runs {evaluate_runs}` (`startrack evaluate SET.toml --runs {evaluate_runs} "
                "--level both --no-peers`; few runs: a percentage's binomial error is up to "
                f"{50 / evaluate_runs**0.5:.0f} points):",
                "",
                *evaluate_table(results),
                "",
                "A wrong id here is a centroid farther than the match radius (the scene's PSF σ, at least 1.5 px,",
                "`truth.match_radius_px`) from the rendered position of the star it was identified as: on feb16's",
                "twin, whose stars hold 0.80 of their light in a 4.5 px halo, a right star centroided farther off",
                "than that scores as wrong (12 other random frames of the same scene checked by hand on",
                "2026-12-17: 4 of 264 identified stars, each its own star at 1.7–3.5 px, none another star).",
                "feb16's attitude errors are those of stars that scatter 2.5 px about the camera, as its real",
                "frames' do (`[optics] position_scatter_px`; the twin's residual RMS median 106″ against the real",
                "frames' 103–155″).",
                "",
            ]
            if evaluate_runs
            else []
        ),
        "## Fitted terms",
        "",
        "| term | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key, label in TERMS:
        cells = []
        for n in names:
            e = results[n]["estimates"].get(key)
            if key == "sensor.hot_pixel_map":
                cells.append(f"{results[n]['hot_pixels']} (m)")
                continue
            if e is None:
                cells.append("–")
                continue
            sig = "" if e["sigma"] is None else f" ± {format_value(e['sigma'])}"
            cells.append(f"{format_value(e['value'])}{sig} ({e['status'][0]})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "(m) measured, (d) derived, (a) assumed.",
        "",
        "## What a twin does not reproduce yet",
        "",
        "- One scene holds one sky level: the replay (`--report`, or `startrack simulate SET.toml",
        "  --attitudes-from SET.fit.json`) renders each frame at its own, a plain `startrack simulate` or",
        "  `evaluate` at the median; the gradient is one plane for all frames.",
        "- Noise correlation is one Gaussian fitted to R_3: science_cam's real noise also has a negative",
        "  correlation two pixels apart (about −0.09), which a Gaussian cannot give.",
        "- Colour files: the openstartracker frames' three channels differ (the reader's mean has 1/3-ADU",
        "  steps; their noise correlates by 0.45 on feb16, 0.57 on science_cam). feb16's twin draws each",
        "  channel's noise of its own and digitises each (`[output] channel_noise_correlation`, fitted through",
        "  a rendered patch: 0.70), so that at its 0.33-ADU noise the centroider sees 1/3-ADU steps as on the",
        "  real frames rather than integers at its quantisation floor (1/√12 ADU; with three equal channels",
        "  the twin's noise was that floor, 0.866× the real). science_cam (2.7 ADU of noise) keeps three equal",
        "  channels: with the term its faint-end fit was not kept and its twin detected 1.25× the real stars.",
        "- The tone curve: `[output] gamma` is fitted by forced aperture photometry of every isolated catalogue",
        "  star, detected or not (the γ whose linearised light M (v/M)^γ is proportional to the catalogue flux",
        "  within each frame, so the bias of faint detections does not enter; clipped stars left out), and",
        "  written where it departs from 1 clearly (3σ on 8-bit or JPEG input, 5σ and 0.1 otherwise). No set",
        "  here does: granasat_dmk 1.086 ± 0.050, esa_tetra3 1.12 ± 1.19; science_cam and feb16 have too few",
        "  isolated stars (feb16's response is the stars' power instead, below). Where a γ ≠ 1 is written, the",
        "  sensor, sky, zero-point and hot-pixel",
        "  inputs are linearised first, but the renderer applies the curve after its ADC's quantisation at the",
        "  scene's bit depth, which would posterise an 8-bit twin's dark levels (a curve before the",
        "  quantisation would be a render change). Bias and read noise trade off along the photon-transfer",
        "  intercept without dark frames.",
        "- Folders mixing gains and exposures (granasat_dmk: 1–30 s, several gains; its frames' zero points",
        "  spread by 1.1 mag) render each frame with its own zero point (the report's",
        "  `frames[].zero_point_scale`: forced photometry of the frame's catalogue stars against the median",
        "  frame's, put onto the scene's zero point; the comparison and `simulate --attitudes-from",
        "  SET.fit.json` use it, a plain `simulate` or `evaluate` the scene's). The noise is still one sensor's",
        "  (read noise and the sky's shot noise at one gain), and two bright-background frames",
        "  (sagittarius*_gainmax, 125–130 ADU) have no unclipped star to measure their offset on: they keep",
        "  the scene's zero point.",
        "- feb16's median-subtracted 8-bit frames have a background of ~0.1 ADU and a noise of ~0.3 ADU, below",
        "  the file's 1-ADU step: levels and noises that small are coarse ratios.",
        "- feb16's response is not linear: forced aperture photometry (r = 10 px, annulus mean subtracted) of its",
        "  414 isolated unsaturated catalogue stars gives a median light of 21,800, 4,330, 243, 52 and 6 ADU at",
        "  Hp 3.5, 4.5, 5.5, 6.5 and 7.5 (3,600× over 4 mag, where a linear response gives 40×). The binned",
        "  tone-curve fit does not see it (at γ = 1 only 4–6 bins reach its SNR of 5; below γ = 1 linearising the",
        "  0–1 ADU background lifts its noise, and the fit runs to its bound). fit-scene therefore takes the stars'",
        "  own power where the frames are dark-subtracted (`twin/power_response`): their light grows as",
        "  flux^1.89 ± 0.09 star by star (0.77–0.87 on the other sets, which selecting bright-enough stars biases",
        "  low: feb16's may be low by as much), so the scene gets `[output] gamma` = 1/p = 0.53, the curve",
        "  v = M (a/M)^p put on the sensor's ADU with the dark level removed before it (`dark_subtract_adu` 0),",
        "  and the sensor's level and noise before the curve (3.5 and 5.8 ADU) are those whose curve gives the",
        "  star-free pixels' shares at file levels 0 and ≤ 1. The model's shares at 2 and 3 (0.0119, 0.0005) are",
        "  then the measured ones (0.0120, 0.0004): the curve is what makes the 8-bit copy's noise 0.33 ADU.",
        "  The linear twin it replaces met detections (0.90) but not identified (1.29) or the zero point",
        "  (−0.105 mag); with the curve the PSF σ is the one row left (below). Where a binned fit does give a γ",
        "  on dark-subtracted frames, their sensor goes under that curve the same way (the linear model's bias",
        "  removed again after the curve left such a twin's background at 0).",
        "- PSF wings: where the stars are round, the stacked encircled-energy profile of the isolated",
        "  identified stars is fitted by a core + halo Gaussian pair (`[optics] psf_halo_fraction`,",
        "  `psf_halo_sigma_px`; the halo holds 0.17–0.44 of the light in esa_tetra3, science_cam and",
        "  granasat_dmk, whose profiles one Gaussian misses by 45–3,500× the pair's squared residual, and 0.80",
        "  in feb16, 6×), and the core σ, halo share and zero point are then moved together until the twin gives",
        "  the centroider's σ, the detection's 3×3 box and the centroider's window what the real frames give",
        "  them; of the six renders the one kept is the one whose misses, each over what its row allows",
        "  (σ 10 %, window 0.1 mag, box 0.25 mag), are smallest (`halo_match.miss_score`: ranked by the",
        "  misses in their own units, feb16 had kept a twin whose σ was 1.17× the real one for a box 0.17 mag",
        "  off). One halo Gaussian for the whole field: the wings' variation across it is not fitted.",
        "- The faint end: science_cam's real faint stars hold less light than linear (forced 3×3 box",
        "  photometry at the twin's star positions, real/twin ~0.6 at 50 e⁻ against ~0.93 above 200 e⁻), which",
        "  `[photometry] faint_knee_e`, `faint_slope` render (F (1 + F_k/F)^-p; the fit reaches the slope's",
        "  bound, 3: only the curve's shape over 50–500 e⁻ is determined). Where the real response is not that",
        "  shape the response stays linear (the report's `faint_end`): granasat_dmk's pooled real/twin, 2.4–3.4",
        "  at 100–1,200 e⁻ falling to 0.9 above 5,000 e⁻ with one zero point (its twin then detected 0.70× the",
        "  real detections), was its frames' gains and the clip at 255 of its bright-background frames, not a",
        "  tone curve: with each frame's zero point it is 1.26 at 125 e⁻ and 0.94–1.09 over 300–7,000 e⁻.",
        "- Trails: fit-scene fits a body rate to the stars' trails (`[motion]`, only where it is not one",
        "  constant elongation an elliptical PSF gives: the other sets' 1-px elongations stay the PSF's, and",
        "  only where the brightest stars are at least as wide as a trail of the fitted length L makes a point",
        "  source, √(L²/24 + 1/12) px: every star of a frame trails alike). feb16's trailed-PSF fits give",
        "  ~6.4 px trails differing between frames, but its brightest stars (the centroider's σ on the 8",
        "  brightest unsaturated: ~10 px diffuse blobs with a compact 2×2 px core) are 1.05–1.4 px, median",
        "  1.21, below the 1.34 px such a trail gives: the fainter stars' elongation is their diffuse shape",
        "  (~10 px flat blobs whose 3×3 box holds 0.145 of their light), and feb16 gets the wings above",
        "  instead, a 1.2 px core in a halo of h = 0.80 (σ 4.5 px). The trailed twin it replaces (each frame",
        "  its own rate over an assumed 1 s exposure, one Gaussian) gave its bright stars 1.8–1.9 px: the PSF",
        "  σ row at 1.44–1.59×, the one row it missed. Its stars scatter by 0.36 mag about their frame's",
        "  photometric fit (`diagnostics.flux_scatter_mag`; the renderer draws `[photometry]",
        "  flux_scatter_mag`, but with it the star-by-star box match did not settle: detections 0.59,",
        "  identified 0.66 in one run, so it is reported, not written).",
        "- Star positions: the real frames' identified stars lie farther off the fitted camera (2-D RMS at",
        "  each frame's refitted attitude) than their twins' (esa_tetra3 0.19 px against 0.09, science_cam",
        "  0.27 against 0.20, granasat_dmk 0.21 against 0.11; feb16 3.5 against 0.66 px, uncorrelated",
        "  between neighbouring stars: not a distortion the camera model could take); fit-scene moves each",
        "  rendered star's image by",
        "  `[optics] position_scatter_px` per axis (`twin/position_scatter`: the excess variance over what a",
        "  render at a first guess gives back; feb16 2.5 ± 0.2 px), so that the twin's identified stars, and",
        "  the attitudes `evaluate` gives for the camera, scatter as the real frames' do. The Monte-Carlo",
        "  attitude errors above grew with it (image level, auto: esa_tetra3 1.6″ → 9.1″ median, science_cam",
        "  7.8″ → 14.5″, granasat_dmk 3.6″ → 11.4″, feb16 39″ → 201″ with its trail gone too): mostly roll,",
        "  which a star's offset moves by its offset over its distance from the boresight.",
        "- The twin's own noise crosses the detection threshold ~37 times a frame on feb16 (its",
        "  correlation is fitted to R_3 and its levels to the file's, not to the threshold's tail), more than",
        "  the real frames' 31 false detections in all: the fit draws each frame's false detections less the",
        "  twin's own (`startrack.app.twin.false_rate`; feb16: 8 in one frame, none in five), which took its",
        "  detections from 1.24× to 0.99× and identified from 1.10× to 1.00× (science_cam: 1.05× and 1.08× to",
        "  0.97× and 1.00×; the other two sets' twins have almost none of their own).",
        "- At the vector level `evaluate` draws feb16's centroid error (`[centroid_noise]`, its real",
        "  residuals) and assumes the widened σ, which leaves Pyramid's triangles ambiguous among the fitted",
        "  false stars (the auto chain's in-frame fit still identifies); its images, whose stars scatter as",
        "  much, the same.",
        "- The vector level (`evaluate --level vectors`) draws no halo, faint-end loss or flux scatter: it",
        "  keeps the catalogue stars to the scene's `mag_limit`.",
        "- `evaluate` caps the databases by the memory budget (`STARTRACK_MEMORY_BUDGET_MB`): NDSIA's",
        "  triangles reach Hp ≈ 6 only for these fields, hence its low rates; a fitted scene is Test 1",
        "  (only `test<N>.toml` names a number), never with the paper's values beside it.",
        "",
        "## Sets",
        "",
    ]
    for n in names:
        r = results[n]
        n_id = sum(f["identified"] for f in r["frames"])
        cam = "calibrated on the frames" if r["camera"].startswith("calibrated") else r["camera"]
        lines += [
            f"### {n}",
            "",
            f"`{r['_folder']}`: {len(r['frames'])} frames, {n_id} identified; nominal `startrack camera "
            f"{' '.join(r['_cam_args'])}`, {cam}; "
            f"sensor model {r['sensor_mode']}; {r['_seconds']:.0f} s.",
            "",
        ]
        if n in figures:
            lines += [f"![{n}: flux against magnitude, real and twin](figures/{figures[n]})", ""]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", help="the real-data folder (default $STARTRACK_REAL_DATA or ../shared/real)")
    ap.add_argument("--markdown", metavar="FILE.md", help="write the page (figures into its figures/ folder)")
    ap.add_argument("--keep", metavar="OUT/", help="keep the scenes, reports and twin frames here")
    ap.add_argument(
        "--evaluate-runs",
        type=int,
        default=0,
        metavar="N",
        help="also run startrack evaluate on each fitted scene, N runs at both levels (default 0: not)",
    )
    ap.add_argument("--only", metavar="SET", action="append", help="run this set only (repeatable; default: all)")
    args = ap.parse_args(argv)
    import bench_real

    data = bench_real._data_dir(args.data)
    if data is None:
        print("no real-data folder (give DATA or set STARTRACK_REAL_DATA)", file=sys.stderr)
        return 2
    tmp = None if args.keep else tempfile.TemporaryDirectory()
    base = Path(args.keep or tmp.name)
    results, figures = {}, {}
    try:
        for name, spec in _sets().items():
            if not (data / spec[0]).is_dir() or (args.only and name not in args.only):
                continue
            print(f"{name}: fit-scene ...", flush=True)
            results[name] = run_set(name, spec, data, base / name)
            summ = results[name]["comparison"]["summary"]
            print("  " + ", ".join(f"{k} {'met' if s['met'] else 'NOT met'}" for k, s in summ.items()), flush=True)
            if args.evaluate_runs > 0:
                scene = base / name / f"{name}.toml"
                results[name]["_evaluate"] = run_evaluate(scene, args.evaluate_runs, base / name / "evaluate")
                print(f"  evaluate: {results[name]['_evaluate']['_seconds']:.0f} s", flush=True)
        if args.markdown:
            md = Path(args.markdown)
            figdir = md.parent / "figures"
            figdir.mkdir(parents=True, exist_ok=True)
            for name in results:
                png = base / name / f"{name}_flux.png"
                if png.is_file():
                    figures[name] = f"camera-twin-{name}.png"
                    shutil.copy(png, figdir / figures[name])
            md.write_text("\n".join(markdown(results, figures, args.evaluate_runs)) + "\n")
            print(f"wrote {md}")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
