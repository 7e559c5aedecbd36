"""Closing the loop: scene terms moved until the centroider measures on the twin what it measures on real frames.

Some terms are defined by what the centroider sees rather than by a model the frames determine: the
PSF σ (real PSFs have wings and trails a Gaussian fit to the core leaves out) and, on 8-bit, JPEG
or dark-subtracted frames, the noise (clipping at 0 and compression make the per-pixel noise no
Gaussian σ). Up to ``n_frames`` twin frames are rendered at the real attitudes (the scene's
``[attitude]``), exposures and sky levels, centroided, and the term moved, up to ``n_iter`` times,
the scene rewritten each time (:func:`match_psf`, :func:`match_noise`).
Nothing changes when the scene cannot be rendered.
"""

from __future__ import annotations

import numpy as np

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.scene_writer import write_scene

#: section overrides of a render that measures every catalogue star (no selection): no star-to-star flux scatter
#: (``[photometry] flux_scatter_mag``), which would only add noise. The star-by-star matches keep it: their real
#: stars are selected (SNR, isolation) and so scattered bright, which a twin without scatter would not follow
NO_SCATTER = {"photometry": {"flux_scatter_mag": 0.0}}


def spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``n <= k``)."""
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})


def _frame_scene(scene, t: float, sky, rate_deg_per_s=None, scale=None):
    """The scene of one twin frame: its exposure ``t`` (s), sky (e⁻/s), body rate (deg/s, (3,); None: the
    scene's) and zero-point scale (its stars' light against the scene's zero point, a folder mixing gains:
    :func:`startrack.app.twin.frame_gain.frame_scales`; None: 1)."""
    s = scene if t == scene.sensor.exposure_s else scene.with_section("sensor", exposure_s=t)
    if sky is not None and np.isfinite(sky) and sky != scene.background.sky_e_per_s:
        s = s.with_section("background", sky_e_per_s=max(float(sky), 0.0))
    if rate_deg_per_s is not None:
        s = s.with_section("motion", angular_rate_deg_per_s=[float(v) for v in rate_deg_per_s])
    if scale is not None and scale != 1.0:
        s = s.with_section("sensor", zero_point_photons_per_s=float(scene.sensor.zero_point_photons_per_s) * scale)
    return s


def frame_key(exposures_s, skies_e_per_s, rates_deg_per_s, i: int, scales=None) -> tuple:
    """``(t, sky, rate, scale)`` of frame ``i``: what its scene differs from the others by (a renderer's key);
    ``scales``: the frames' zero-point scales (None: the scene's zero point for all)."""
    sky = None if skies_e_per_s is None else skies_e_per_s[i]
    rate = (
        None if rates_deg_per_s is None or rates_deg_per_s[i] is None else tuple(float(v) for v in rates_deg_per_s[i])
    )
    scale = None if scales is None or scales[i] is None else float(scales[i])
    return float(exposures_s[i]), sky, rate, scale


def twin_renders(
    scene_path, indices, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None, **section_overrides
):
    """The rendered frames (:meth:`startrack.render.Renderer.render_index`) of the scene's frames ``indices``
    (attitude ``i`` of its ``[attitude]`` list), each at its real frame's exposure (s), sky (e⁻/s), own
    trail rate (deg/s; None: the scene's) and zero-point scale (``scales``, :func:`_frame_scene`);
    ``section_overrides`` (``optics={"psf_sigma_px": 2.0}``) replace
    scene keys. None when the scene cannot be rendered."""
    from startrack.render import Renderer
    from startrack.scene import load_scene

    try:
        scene = load_scene(scene_path)
        for sec, keys in section_overrides.items():
            scene = scene.with_section(sec, **keys)
        renderers, out = {}, []
        for i in indices:
            key = frame_key(exposures_s, skies_e_per_s, rates_deg_per_s, i, scales)
            if key not in renderers:
                renderers[key] = Renderer(_frame_scene(scene, *key))
            out.append(renderers[key].render_index(i))
        return out
    except (ValueError, KeyError, OSError):
        return None


def twin_frames(scene_path, indices, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None):
    """``(image, centroids)`` of :func:`twin_renders`; None when the scene cannot be rendered."""
    from startrack.centroid import extract_centroids

    frames = twin_renders(scene_path, indices, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
    if frames is None:
        return None
    return [(fr.image, extract_centroids(fr.image)) for fr in frames]


def twin_centroids(scene_path, indices, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None):
    """The centroid results of :func:`twin_frames` (None when the scene cannot be rendered)."""
    frames = twin_frames(scene_path, indices, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
    return None if frames is None else [c for _, c in frames]


def twin_detection_noise(scene_path, indices, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None):
    """(k,) :func:`startrack.app.twin.noise.detection_noise` of :func:`twin_frames` (None: not rendered)."""
    from startrack.app.twin.measure import star_free_mask
    from startrack.app.twin.noise import detection_noise

    frames = twin_frames(scene_path, indices, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
    if frames is None:
        return None
    return np.array([detection_noise(img, star_free_mask(c, img.shape)) for img, c in frames], float)


def match_psf(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 3,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
):
    """Move ``[optics] psf_sigma_px`` by the difference of the centroider's σ² (real minus twin).

    Pair by pair, as the comparison takes it: up to ``n_frames`` frames, the twin's σ against its real
    frame's, their median ratio ``q`` taken as a twin σ of ``q`` times the real frames' median, and the
    σ whose ``|q − 1|`` came closest kept (the centroider's σ, a median over a frame's few brightest
    stars, scatters by a few % from frame to frame: the last step alone would keep that noise).
    """
    est = sections["optics"]["psf_sigma_px"]
    idx = spread(len(ident), n_frames)
    k = len(idx)
    real_i = np.array([ident[i].psf_sigma_centroider_px for i in idx], float)
    real = float(np.median(real_i))
    fitted = sigma = float(est.value)
    tried = []  # (|q - 1|, σ)
    for _ in range(n_iter):
        cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
        if cents is None:
            return
        q = float(np.median(np.array([c.psf_sigma_px for c in cents], float) / real_i))
        tried.append((abs(q - 1.0), sigma))
        new = float(np.sqrt(max(sigma**2 + real**2 - (q * real) ** 2, 0.05**2)))
        if abs(new - sigma) < 0.005 * sigma:
            break
        sigma = new
        _write_psf(scene_path, sections, header, est, fitted, sigma, real, k)
    best = min(tried)[1] if tried else sigma
    if best != sigma:
        _write_psf(scene_path, sections, header, est, fitted, best, real, k)


def _write_psf(scene_path, sections, header, est, fitted: float, sigma: float, real: float, k: int) -> None:
    note = (
        f"{est.note}; fitted core σ {fitted:.4g} px moved to {sigma:.4g} px so that the centroider "
        f"measures the real frames' σ (median {real:.3g} px) on {k} twin frame(s), pair by pair"
    )
    sections["optics"]["psf_sigma_px"] = Estimate(sigma, est.sigma, est.status, note) if sigma != fitted else est
    write_scene(scene_path, sections, header)


def twin_box_stars(
    scene_path,
    indices,
    radii_px,
    exposures_s,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    mag_limits=None,
    scales=None,
    **section_overrides,
) -> list | None:
    """Per frame of ``indices``: ``{hip: (box_mag, window_mag, concentration)}``
    (:mod:`startrack.app.twin.concentration`; the window magnitude ``−2.5 log10 flux − Hp`` with the
    centroider's window flux) of the twin frame's isolated, unflagged stars that are rendered catalogue
    stars (not false ones; their truth magnitude and HIP), in its real frame's aperture (``radii_px[i]``),
    and under ``"zero_point_mag"`` the median window magnitude of its unsaturated catalogue stars to
    ``mag_limits[i]`` (the comparison's zero point, :func:`startrack.app.twin.compare.frame_stats`, on the
    stars the real frame identified: none fainter than its faintest), under ``"psf_sigma_px"`` the
    centroider's σ; ``section_overrides`` as :func:`twin_renders`'. None when the scene cannot be rendered."""
    from startrack.app.twin.concentration import box_and_aperture, isolated, truth_matched
    from startrack.app.twin.measure import EXCLUDED_FLAGS
    from startrack.centroid import extract_centroids

    frames = twin_renders(
        scene_path, indices, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales, **section_overrides
    )
    if frames is None:
        return None
    mag_limits = [np.inf] * (max(indices) + 1) if mag_limits is None else mag_limits
    out = []
    for i, fr in zip(indices, frames):
        c = extract_centroids(fr.image)
        R = int(radii_px[i])
        matched, hp, hip = truth_matched(c, fr.truth, with_hip=True)
        idx = np.flatnonzero(((c.flags & EXCLUDED_FLAGS) == 0) & matched & (c.flux > 0))
        idx = idx[isolated(c.x[idx], c.y[idx], c.x, c.y, R)]
        box, flux = box_and_aperture(fr.image, c.x[idx], c.y[idx], R)
        ok = (box > 0) & (flux > 0)
        bm = -2.5 * np.log10(box[ok]) - hp[idx][ok]
        wm = -2.5 * np.log10(c.flux[idx][ok]) - hp[idx][ok]
        stars = {int(h): (b, w, q) for h, b, w, q in zip(hip[idx][ok], bm, wm, box[ok] / flux[ok])}
        stars["psf_sigma_px"] = float(c.psf_sigma_px)
        unsat = matched & (c.flux > 0) & ((c.flags & 1) == 0) & (hp <= float(mag_limits[i]))
        stars["zero_point_mag"] = (
            float(np.median(-2.5 * np.log10(c.flux[unsat]) - hp[unsat])) if unsat.sum() >= 3 else float("nan")
        )
        out.append(stars)
    return out


def _pooled(frames, idx, name: str) -> np.ndarray:
    v = np.concatenate([np.asarray(getattr(frames[i], name), float) for i in idx] + [np.zeros(0)])
    return v[np.isfinite(v)]


def paired_misses(ident, indices, twin: list) -> tuple[float, float, int, float]:
    """``(box, window, n, c)``: the medians over the stars measured in both (the same HIP in a real frame of
    ``indices`` and in its twin, :func:`twin_box_stars`) of twin − real box and window magnitude (mag;
    > 0: the twin's fainter), how many stars, and the twin's median concentration."""
    db, dw, cs = [], [], []
    for i, t in zip(indices, twin):
        f = ident[i]
        t = {k: v for k, v in t.items() if not isinstance(k, str)}
        for h, b, w in zip(np.asarray(f.box_hip), np.asarray(f.box_mag), np.asarray(f.window_mag)):
            got = t.get(int(h))
            if got is not None and np.isfinite(b) and np.isfinite(w):
                db.append(got[0] - b)
                dw.append(got[1] - w)
                cs.append(got[2])
    if not db:
        return float("nan"), float("nan"), 0, float("nan")
    return float(np.median(db)), float(np.median(dw)), len(db), float(np.median(cs))


def zero_point_miss(ident, indices, twin: list) -> float:
    """Median over frames of twin − real zero point (mag, :func:`startrack.app.twin.compare.frame_stats`'s:
    the median window magnitude of the identified unsaturated stars; the twin's from :func:`twin_box_stars`)."""
    from startrack.app.twin.compare import frame_stats

    d = [
        t["zero_point_mag"] - (frame_stats(ident[i].result)["zero_point_mag"] or np.nan)
        for i, t in zip(indices, twin)
        if getattr(ident[i], "result", None) is not None
    ]
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else float("nan")


def match_box_magnitude(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 6,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
) -> None:
    """Move ``[optics] psf_sigma_px`` and ``[sensor] zero_point_photons_per_s`` until the twin's stars give
    the detection's 3×3 box, and the centroider's window, what the real ones give them: star by star (the
    same catalogue stars, the real frame's isolated PSF stars found again in its twin), the medians of the
    twin − real box and window magnitudes (``−2.5 log10 box − Hp``, ``−2.5 log10 flux − Hp``,
    :mod:`startrack.app.twin.concentration`) are 0. Used in place of :func:`match_psf` on trailed frames,
    where the centroider's σ does not describe the faint stars.

    Each step scales the zero point by the window's miss (the same stars: their window flux follows it)
    and moves σ by a secant of the box's miss less the window's against ln σ (2.17 mag to start: a wide
    round Gaussian's box holds ∝ σ⁻²; kept within [0.3, 4]; a step of at most ±0.3 in ln σ, σ within a
    factor 2 of the fitted one), the search stopping where fewer than half the first render's stars are left in
    both. Planes fitted to every render's misses then give the pair where both vanish, kept after one render
    more (:func:`_plane_solution`: each render's medians scatter by ~0.1 mag, so the render that missed least
    is mostly its noise: feb16's fits landed 0.17 mag apart on inputs 1e-4 apart); without it, the pair whose
    larger miss came closest. Nothing changes with fewer than 5 stars in common or when the scene cannot be
    rendered.
    """
    est, zp_est = sections["optics"]["psf_sigma_px"], sections["sensor"]["zero_point_photons_per_s"]
    idx = spread(len(ident), n_frames)
    real_c = _pooled(ident, idx, "concentration")
    radii = [int(f.concentration_radius_px) for f in ident]
    limits = [float(np.max(f.identified_hp)) if np.size(f.identified_hp) else np.inf for f in ident]
    sigma, zp = float(est.value), float(zp_est.value)
    bounds = (max(0.3, 0.5 * sigma), min(20.0, 2.0 * sigma))  # within a factor 2 of the fitted σ
    tried, prev = [], None  # (larger miss, σ, zp, box miss, window miss, n, twin c); (ln σ, box − window miss)

    def judged(sigma: float, zp: float):
        """``(larger miss, σ, zp, box miss, window miss, n, twin c, zero-point miss)`` of a render, or None when it
        fails or leaves too few stars in both to judge by (fewer than 5, or than half the first render's)."""
        over = {"optics": {"psf_sigma_px": sigma}, "sensor": {"zero_point_photons_per_s": zp}}
        twin = twin_box_stars(
            scene_path, idx, radii, exposures_s, skies_e_per_s, rates_deg_per_s, limits, scales=scales, **over
        )
        if twin is None:
            return None
        miss_b, miss_w, n, c = paired_misses(ident, idx, twin)
        if n < 5 or (tried and n < 0.5 * tried[0][5]):
            return None
        return (max(abs(miss_b), abs(miss_w)), sigma, zp, miss_b, miss_w, n, c, zero_point_miss(ident, idx, twin))

    for _ in range(n_iter):
        row = judged(sigma, zp)
        if row is None:
            break
        tried.append(row)
        miss_b, miss_w = row[3], row[4]
        miss_d = miss_b - miss_w  # the PSF's shape: box against window, star by star
        if row[0] < 0.02:
            break
        slope = 5.0 / np.log(10.0)
        if prev is not None and abs(np.log(sigma) - prev[0]) > 1e-6:
            slope = float(np.clip((miss_d - prev[1]) / (np.log(sigma) - prev[0]), 0.3, 4.0))
        prev = (float(np.log(sigma)), miss_d)
        # at most ±0.3 in ln σ a step: the paired medians of a few tens of stars scatter by ~0.1 mag
        sigma = float(np.clip(sigma * np.exp(np.clip(-miss_d / slope, -0.3, 0.3)), *bounds))
        zp = zp * 10.0 ** (0.4 * miss_w)
    if not tried:
        return
    refined = _plane_solution(tried, bounds, (0.5 * float(zp_est.value), 2.0 * float(zp_est.value)))
    row = None if refined is None else judged(*refined)  # the misses' planes in (ln σ, ln zp): where both are 0
    if row is not None:  # kept: the planes pool every render, the least miss is one render's noise
        tried = [(0.0, *row[1:])]
    _, best, best_zp, mb, mw, n, c_best, mz = min(tried)
    what = (
        f"so that {len(idx)} twin frame(s) give the detection's 3×3 box and the centroider's window the real "
        f"stars' signal, star by star ({n} stars in both: twin − real median box {mb:+.3f} mag, window "
        f"{mw:+.3f} mag; share of the light in the box real {float(np.median(real_c)):.3f}, twin {c_best:.3f}; "
        f"the identified stars' zero point, which the real stars' flux scatter biases bright near the limit, "
        f"twin − real {mz:+.3f} mag)"
    )
    sections["optics"]["psf_sigma_px"] = Estimate(
        best, est.sigma, est.status, f"{est.note}; moved from {float(est.value):.4g} to {best:.4g} px {what}"
    )
    sections["sensor"]["zero_point_photons_per_s"] = Estimate(
        best_zp,
        zp_est.sigma,
        zp_est.status,
        f"{zp_est.note}; moved from {float(zp_est.value):.4g} to {best_zp:.4g} e/s with [optics] psf_sigma_px {what}",
    )
    _shift_false_magnitudes(sections, 2.5 * np.log10(best_zp / float(zp_est.value)))
    write_scene(scene_path, sections, header)


def _plane_solution(tried, sigma_bounds, zp_bounds):
    """``(σ, zp)`` where planes fitted to the box and window misses of every render tried (against ln σ and ln zp,
    least squares) are both 0, within the bounds; None with fewer than 4 renders or planes that do not fix a point
    (each render's misses are medians over a few tens of stars, ~0.1 mag apart on a tiny change of the inputs:
    the planes pool them)."""
    if len(tried) < 4:
        return None
    t = np.asarray([row[1:5] for row in tried], float)  # σ, zp, box miss, window miss
    X = np.column_stack([np.ones(len(t)), np.log(t[:, 0]), np.log(t[:, 1])])
    if np.linalg.cond(X) > 1e6:
        return None
    cb = np.linalg.lstsq(X, t[:, 2], rcond=None)[0]
    cw = np.linalg.lstsq(X, t[:, 3], rcond=None)[0]
    A = np.array([cb[1:], cw[1:]])
    if not np.all(np.isfinite(A)) or abs(np.linalg.det(A)) < 1e-3:
        return None
    ln_s, ln_z = np.linalg.solve(A, -np.array([cb[0], cw[0]]))
    return float(np.clip(np.exp(ln_s), *sigma_bounds)), float(np.clip(np.exp(ln_z), *zp_bounds))


def _shift_false_magnitudes(sections: dict, dmag: float) -> None:
    """False stars' magnitudes + ``dmag``: the electrons they are rendered with stay the real detections'
    (their Hp-equivalents were taken through the zero point that moved by ``dmag``)."""
    fs = sections.get("false_stars", {})
    for key in ("mag_min", "mag_max"):
        e = fs.get(key)
        if isinstance(e, Estimate) and dmag:
            note = f"{e.note}; + {dmag:.3f} mag with the zero point's move (the same electrons)"
            fs[key] = Estimate(round(float(e.value) + dmag, 2), e.sigma, e.status, note)


def read_noise_for_ratio(sim_adu, real_adu, read_noise_e: float, gain_e_per_adu: float) -> float:
    """The read noise (e) that brings the median over frames of twin/real noise to 1, predicted from one render.

    Each frame's twin variance is split into the read noise's share ``(r/g)²`` and the rest ``q``
    (sky and dark shot noise, quantisation), which is kept: the twin's noise at read noise ``r'`` is
    predicted as ``sim · sqrt((q + r'²/g²) / (q + r²/g²))`` (proportional to ``r'`` where clipping at 0
    makes the measured noise smaller than the read noise itself, ``q = 0``). The median ratio grows
    with the read noise, so the root is found by bisection; 0 when even no read noise leaves the twin
    noisier than the real frames.
    """
    sim, real = np.asarray(sim_adu, float), np.asarray(real_adu, float)
    g = float(gain_e_per_adu)
    v_read = (float(read_noise_e) / g) ** 2
    rest = np.maximum(sim**2 - v_read, 0.0)
    base = np.maximum(rest + v_read, 1e-300)

    def ratio(r):
        return float(np.median(sim * np.sqrt((rest + (r / g) ** 2) / base) / real))

    if ratio(0.0) >= 1.0:
        return 0.0
    lo, hi = 0.0, g * 4.0 * float(real.max()) * max(1.0, float(np.max(np.sqrt(base) / sim)))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ratio(mid) < 1.0 else (lo, mid)
    return 0.5 * (lo + hi)


def match_noise(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 3,
    skies_e_per_s=None,
    detection: bool = False,
    rates_deg_per_s=None,
    scales=None,
):
    """Move ``[sensor] read_noise_e`` until the median over frames of the twin/real background noise is 1.

    Each twin frame is rendered at its real frame's exposure and sky (``skies_e_per_s``), so the
    ratio is taken pair by pair, as the comparison does (:func:`read_noise_for_ratio`); the read noise
    cannot go below 0, so a twin noisier than the real frames with no read noise left stays as it is.
    The noise is the centroider's per-pixel one, or with ``detection`` the noise its detection sees
    (:func:`startrack.app.twin.noise.detection_noise`: the 3×3 box-filtered image's, where correlated,
    clipped or quantised noise is not in the white ratio to the per-pixel noise).
    """
    est = sections["sensor"]["read_noise_e"]
    g = float(sections["sensor"]["gain_e_per_adu"].value)
    idx = spread(len(ident), n_frames)
    k = len(idx)
    if detection:
        real = np.array([ident[i].detection_noise_adu for i in idx], float)
    else:
        real = np.array([ident[i].result.centroids.noise_adu for i in idx], float)
    start = r = float(est.value)
    tried = []  # (|median ratio - 1|, read noise) of every rendered read noise
    for it in range(n_iter + 1):
        if detection:
            sim = twin_detection_noise(scene_path, idx, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
        else:
            cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
            sim = None if cents is None else np.array([c.noise_adu for c in cents], float)
        if sim is None:
            break
        ok = (sim > 0) & (real > 0)
        if not ok.any():
            break
        miss = abs(float(np.median(sim[ok] / real[ok])) - 1)
        tried.append((miss, r))
        new = read_noise_for_ratio(sim[ok], real[ok], r, g)
        if it == n_iter or miss < 0.02 or abs(new - r) < 1e-3 * max(r, 1e-3):
            break
        r = new
        _write_read_noise(scene_path, sections, header, est, start, r, k, detection)
    if tried:  # the centroider's noise is quantised on 8-bit frames: keep the best read noise rendered
        best = min(tried)[1]
        if best != r:
            _write_read_noise(scene_path, sections, header, est, start, best, k, detection)


def _write_read_noise(scene_path, sections, header, est, start: float, r: float, k: int, detection=False) -> None:
    what = "detection (3×3 box-filtered) noise" if detection else "background noise"
    note = (
        f"{est.note}; moved from {start:.4g} to {r:.4g} e so that the centroider's {what} on "
        f"{k} twin frame(s), each at its real frame's exposure and sky, is the real frames' (median ratio)"
    )
    sections["sensor"]["read_noise_e"] = Estimate(r, None, est.status, note) if r != start else est
    write_scene(scene_path, sections, header)


def match_background(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    n_iter: int = 3,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
):
    """Move ``[sensor] bias_adu`` until the median over frames of the twin−real centroider background is 0.

    Only for dark-subtracted frames (``[output] dark_subtract_adu`` > 0): there the background is a
    noise distribution clipped at 0, whose level grows with the noise the other matches set; the bias
    moves the distribution under the clip (a secant on the measured level, slope 1 to start).
    """
    out = sections.get("output", {})
    dark = out.get("dark_subtract_adu")
    if dark is None or float(getattr(dark, "value", dark)) <= 0:
        return
    est = sections["sensor"]["bias_adu"]
    idx = spread(len(ident), n_frames)
    real = np.array([ident[i].result.centroids.background_adu for i in idx], float)
    start = b = float(est.value)
    tried, prev = [], None  # (|median difference|, bias); (bias, difference) of the previous render
    for _ in range(n_iter + 1):
        cents = twin_centroids(scene_path, idx, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
        if cents is None:
            break
        diff = float(np.median(np.array([c.background_adu for c in cents], float) - real))
        tried.append((abs(diff), b))
        if abs(diff) < 0.01 * max(float(np.median(real)), 1.0):
            break
        slope = 1.0
        if prev is not None and abs(b - prev[0]) > 1e-6:
            slope = float(np.clip((diff - prev[1]) / (b - prev[0]), 0.1, 2.0))
        prev = (b, diff)
        b = max(b - diff / slope, 0.0)
        _write_bias(scene_path, sections, header, est, start, b, len(idx))
    if tried and min(tried)[1] != b:
        _write_bias(scene_path, sections, header, est, start, min(tried)[1], len(idx))


def _write_bias(scene_path, sections, header, est, start: float, b: float, k: int) -> None:
    note = (
        f"{est.note}; moved from {start:.4g} to {b:.4g} ADU so that the centroider's background on {k} twin "
        "frame(s), each at its real frame's exposure and sky, is the real frames' (median difference)"
    )
    sections["sensor"]["bias_adu"] = Estimate(b, None, est.status, note) if b != start else est
    write_scene(scene_path, sections, header)


__all__ = [
    "spread",
    "NO_SCATTER",
    "frame_key",
    "twin_renders",
    "twin_frames",
    "twin_centroids",
    "twin_detection_noise",
    "match_psf",
    "twin_box_stars",
    "paired_misses",
    "match_box_magnitude",
    "read_noise_for_ratio",
    "match_noise",
]
