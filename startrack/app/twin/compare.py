"""Real against twin, frame by frame: the comparison of ``startrack fit-scene --report``.

The fitted scene is rendered at each identified real frame's attitude (refitted to the scene's camera),
exposure and sky level with
:func:`startrack.app.twin.replay.replay`, into ``SCENE.twin/`` beside the scene (the simulated
frames keep the real frames' stems). Both frames of a pair go through the same centroider and
identification (the fit's :class:`~startrack.app.solver.Solver`); per pair: background, noise, PSF σ
(the centroider's), detections, identified stars, and the photometric offset ``median(-2.5 log10
flux - Hp)`` over identified unsaturated stars. The summary gives the median twin/real ratios (the
offset difference in mag) against the targets of issue 19.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: targets: |median ratio - 1| (offset: |difference| in mag)
TARGETS = {
    "background_adu": 0.10,
    "psf_sigma_px": 0.10,
    "noise_adu": 0.20,
    "detections": 0.25,
    "identified": 0.25,
    "zero_point_mag": 0.10,
}


def frame_stats(res) -> dict:
    """Centroider and identification numbers of one :class:`~startrack.app.solver.FrameResult`."""
    c = res.centroids
    out = {
        "background_adu": float(c.background_adu),
        "noise_adu": float(c.noise_adu),
        "psf_sigma_px": float(c.psf_sigma_px),
        "detections": int(len(c)),
        "identified": int(np.count_nonzero(res.identification.hip >= 0)) if res.ok else 0,
        "zero_point_mag": None,
        "hp": [],
        "inst_mag": [],
    }
    if not res.ok:
        return out
    hip = res.identification.hip
    sel = (hip >= 0) & (c.flux > 0) & ((c.flags & 1) == 0)
    if np.count_nonzero(sel) >= 3:
        hp = res.catalog.mag[res.catalog.rows_of(hip[sel])]
        inst = -2.5 * np.log10(c.flux[sel])
        out.update(zero_point_mag=float(np.median(inst - hp)), hp=hp.tolist(), inst_mag=inst.tolist())
    return out


def _ratio(sim, real):
    if sim is None or real is None or not real:
        return None
    return float(sim / real)


def summarise(pairs: list) -> dict:
    """Median twin/real ratio per quantity (the zero point: median difference, mag), and whether it meets its target."""
    out = {}
    for key, tol in TARGETS.items():
        if key == "zero_point_mag":
            d = [
                p["twin"][key] - p["real"][key]
                for p in pairs
                if p["twin"][key] is not None and p["real"][key] is not None
            ]
            val = float(np.median(d)) if d else None
            out[key] = {"median_difference_mag": val, "target": tol, "met": val is not None and abs(val) <= tol}
            continue
        r = [x for x in (_ratio(p["twin"][key], p["real"][key]) for p in pairs) if x is not None]
        val = float(np.median(r)) if r else None
        out[key] = {"median_ratio": val, "target": tol, "met": val is not None and abs(val - 1) <= tol}
    return out


def twin_sources(scene, frames, exposures, skies=None, rates=None, scales=None) -> list:
    """One :class:`~startrack.app.twin.replay.ReplaySource` per measured frame, for ``scene``'s actual camera.

    The attitude is the solver's refitted to the scene's camera from the frame's identified stars
    (:func:`~startrack.app.twin.replay_sources.refit_result_attitude`; the solver's own refers to its
    in-frame camera fit); ``exposures`` (s), ``skies`` (e⁻/s, None: the scene's) and ``rates`` (the
    frames' own body rates, deg/s; None: the scene's) and ``scales`` (zero-point scales, a folder mixing gains;
    None: 1) per frame; each twin frame draws as many false stars as
    its real frame has false detections.
    """
    from startrack.app.twin.replay import ReplaySource
    from startrack.app.twin.replay_sources import refit_result_attitude

    camera = scene.actual_camera()
    skies = [None] * len(frames) if skies is None else list(skies)
    rates = [None] * len(frames) if rates is None else list(rates)
    scales = [None] * len(frames) if scales is None else list(scales)
    out = []
    for f, t, sky, rate, scale in zip(frames, exposures, skies, rates, scales):
        R, info = (None, {})
        if f.identified:
            R, info = refit_result_attitude(f.result, camera)
        ok_sky = sky is not None and np.isfinite(sky)
        out.append(
            ReplaySource(
                image=f.path,
                stem=Path(f.path).stem,
                R_cam_icrs=R,
                exposure_s=t,
                obstime_utc=getattr(f.result, "obstime_utc", None),
                sky_e_per_s=max(float(sky), 0.0) if ok_sky else None,
                angular_rate_deg_per_s=None if rate is None else tuple(float(v) for v in rate),
                zero_point_scale=None if scale is None else float(scale),
                false_stars=f.false_stars_drawn if f.identified else None,
                reason="" if f.identified else f.reason,
                identification=info,
            )
        )
    return out


def compare_twin(
    scene_path, frames, exposures, solver, out_dir, progress: bool = False, skies=None, rates=None, scales=None
) -> dict:
    """Replay the scene at the identified frames' attitudes into ``out_dir`` and compare pair by pair.

    ``frames``: :class:`~startrack.app.twin.measure.FrameMeasurement` s (their ``result`` kept),
    ``exposures``: each frame's exposure (s); ``skies``: each frame's sky (e⁻/s, the fit's
    ``frames[].sky_e_per_s``; None: the scene's one level); ``rates``: each frame's own body rate (deg/s,
    the fit's ``frames[].angular_rate_deg_per_s``; None: the scene's); ``scales``: each frame's zero-point
    scale (the fit's ``frames[].zero_point_scale``; None: 1). Returns ``{"folder", "pairs", "summary"}``.
    """
    from startrack.app.twin.replay import replay
    from startrack.scene import load_scene

    scene = load_scene(scene_path)
    sources = twin_sources(scene, frames, exposures, skies, rates, scales)
    result = replay(scene, sources, out_dir, progress=progress)
    by_image = {f.path: f for f in frames}
    pairs = []
    for rf in result.frames:
        real = by_image[rf.source.image]
        twin = solver.identify_image(rf.image_path, name=rf.image_path.name)
        pairs.append(
            {
                "frame": real.name,
                "twin_image": str(rf.image_path),
                "real": frame_stats(real.result),
                "twin": frame_stats(twin),
            }
        )
    return {"folder": str(out_dir), "pairs": pairs, "summary": summarise(pairs)}


def plot_flux_magnitude(comparison: dict, path) -> Path:
    """PNG: instrumental magnitude against Hp of the identified stars, real and twin (all pairs)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from startrack.io_util import atomic_path

    fig = Figure(figsize=(6.0, 4.5), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    for side, colour in (("real", "tab:blue"), ("twin", "tab:orange")):
        hp = np.concatenate([np.asarray(p[side]["hp"], float) for p in comparison["pairs"]] + [np.zeros(0)])
        mi = np.concatenate([np.asarray(p[side]["inst_mag"], float) for p in comparison["pairs"]] + [np.zeros(0)])
        ax.scatter(hp, mi, s=6, alpha=0.6, color=colour, label=f"{side} ({hp.size} stars)")
    ax.set_xlabel("catalogue Hp (mag)")
    ax.set_ylabel("-2.5 log10 flux (ADU)")
    ax.legend(loc="upper left")
    ax.set_title("identified stars: flux against magnitude")
    p = Path(path)
    with atomic_path(p) as tmp:
        fig.savefig(tmp, format="png")
    return p


def comparison_markdown(comparison: dict, plot_name: str | None = None) -> str:
    """Markdown: one row per pair (twin / real), then the summary against the targets."""

    def cell(p, key, fmt):
        a, b = p["twin"][key], p["real"][key]
        return f"{'–' if a is None else format(a, fmt)} / {'–' if b is None else format(b, fmt)}"

    lines = [
        "## Real against twin",
        "",
        f"Twin frames: `{comparison['folder']}` (rendered at each real frame's attitude, refitted to the "
        "scene's camera, and at its exposure and sky level). "
        "Each cell: twin / real, both measured by startrack's centroider and identification.",
        "",
        "| frame | background ADU | noise ADU | PSF σ px | detections | identified | zero point mag |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in comparison["pairs"]:
        lines.append(
            f"| {p['frame']} | {cell(p, 'background_adu', '.1f')} | {cell(p, 'noise_adu', '.2f')} | "
            f"{cell(p, 'psf_sigma_px', '.3f')} | {cell(p, 'detections', 'd')} | {cell(p, 'identified', 'd')} | "
            f"{cell(p, 'zero_point_mag', '.3f')} |"
        )
    lines += ["", "| quantity | median twin/real | target | met |", "|---|---|---|---|"]
    for key, s in comparison["summary"].items():
        val = s.get("median_ratio", s.get("median_difference_mag"))
        shown = "–" if val is None else (f"{val:+.3f} mag" if key == "zero_point_mag" else f"{val:.3f}")
        tol = f"± {s['target']:.2f}" + (" mag" if key == "zero_point_mag" else "")
        lines.append(f"| {key} | {shown} | {tol} | {'yes' if s['met'] else 'no'} |")
    if plot_name:
        lines += ["", f"![flux against magnitude]({plot_name})"]
    return "\n".join(lines) + "\n"


__all__ = [
    "TARGETS",
    "frame_stats",
    "summarise",
    "twin_sources",
    "compare_twin",
    "plot_flux_magnitude",
    "comparison_markdown",
]
