"""The faint end of the camera's response: real against twin light of the same catalogue stars, by flux.

A twin whose zero point is fitted on the brighter, well-measured stars can still be too bright at the
detection limit: a camera that loses part of a faint star's light (science_cam: real/twin 3×3 box light
0.98 at Hp 6.5, 0.82 at 7, 0.68 at 8) detects fewer stars than a linear twin. Forced photometry takes it
without a selection bias: in each of up to ``n_frames`` twin frames (rendered at its real frame's
attitude, exposure, sky and trail) every rendered catalogue star with no other within
:data:`BLEND_PX`, its 3×3 box light (less the annulus background, :mod:`startrack.app.twin.concentration`)
is measured at its rendered position in the twin (rendered without flux scatter) and in the real frame.
Grouped by the twin star's electrons F (bins of :data:`BIN_DEX` dex, at least :data:`MIN_PER_BIN` stars,
the twin's median box at least :data:`MIN_BOX_SNR` times the box sum's noise), the ratio of the medians
real/twin is fitted by ``c (1 + F_k/F)**(-p)`` (:func:`fit_faint_end`); F_k and p: the ``[photometry]`` term
(startrack.render.renderer.faint_end_flux_e), kept when the faint end's loss is more than
:data:`MIN_LOSS` beyond c, c is within :data:`SCALE_RANGE` (the bright stars agree with the twin, whose zero
point is matched on them) and the model fits the bins within :data:`MAX_RMS_LN` (a response that is not
this shape, feb16's super-linear bright end, is left linear). The stars the PSF and zero point are matched
on then change, so the caller matches those again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from startrack.app.twin.estimate import Estimate
from startrack.app.twin.matching import NO_SCATTER, spread, twin_renders
from startrack.app.twin.scene_writer import write_scene

BLEND_PX = 6.0
BIN_DEX = 0.2
MIN_PER_BIN = 8
MIN_BOX_SNR = 3.0
MIN_LOSS = 0.1
#: the bright bins must agree with the twin (its zero point is matched on them) within this scale
SCALE_RANGE = (0.8, 1.25)
#: and the model fit the bins within this RMS of ln(real/twin)
MAX_RMS_LN = 0.2


@dataclass(frozen=True)
class FaintEnd:
    """The fit: knee F_k (electrons over the exposure), slope p, scale c; per bin the twin's median F, real/twin."""

    knee_e: float
    slope: float
    scale: float
    bin_flux_e: np.ndarray
    bin_ratio: np.ndarray
    bin_count: np.ndarray
    loss_at_faintest: float  # 1 − model/c at the faintest bin
    rms_ln: float  # RMS of the bins' ln(real/twin) about the model
    kept: bool


def forced_box_pairs(scene_path, ident, indices, exposures_s, skies_e_per_s=None, rates_deg_per_s=None, scales=None):
    """``(F_e, real_box, twin_box, box_noise)`` (M,) each over the twin frames ``indices``' isolated catalogue
    stars (module docstring); None when the scene cannot be rendered."""
    from startrack.app.twin.concentration import box_and_aperture
    from startrack.imageio import read_image

    frames = twin_renders(scene_path, indices, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales, **NO_SCATTER)
    if frames is None:
        return None
    out = []
    for i, fr in zip(indices, frames):
        st = fr.truth["stars"]
        if len(st) < 2:
            continue
        x = np.array([s["x"] for s in st], float)
        y = np.array([s["y"] for s in st], float)
        F = np.array([s["flux_e"] for s in st], float)
        d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
        np.fill_diagonal(d, np.inf)
        alone = d.min(axis=1) > BLEND_PX
        R = max(int(ident[i].concentration_radius_px), 3)
        real = np.asarray(read_image(ident[i].path), float)
        br, _ = box_and_aperture(real, x[alone], y[alone], R)
        bt, _ = box_and_aperture(fr.image, x[alone], y[alone], R)
        noise = np.full(br.size, 9.0 * float(ident[i].detection_noise_adu))
        out.append(np.column_stack([F[alone], br, bt, noise]))
    if not out:
        return np.zeros((4, 0))
    a = np.concatenate(out)
    a = a[np.all(np.isfinite(a), axis=1)]
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3]


def _model(logF, logc, logk, p):
    return np.exp(logc) * (1.0 + np.exp(logk - logF)) ** (-p)


def fit_faint_end(F_e, real_box, twin_box, box_noise) -> FaintEnd | None:
    """Bin and fit (module docstring); None with fewer than 3 bins."""
    from scipy.optimize import least_squares

    F, br, bt, nz = (np.asarray(v, float) for v in (F_e, real_box, twin_box, box_noise))
    ok = F > 0
    F, br, bt, nz = F[ok], br[ok], bt[ok], nz[ok]
    if F.size < 3 * MIN_PER_BIN:
        return None
    lf = np.log10(F)
    edges = np.arange(np.floor(lf.min() / BIN_DEX) * BIN_DEX, lf.max() + BIN_DEX, BIN_DEX)
    fx, rx, nx = [], [], []
    for lo in edges:
        s = (lf >= lo) & (lf < lo + BIN_DEX)
        if s.sum() < MIN_PER_BIN:
            continue
        mt = float(np.median(bt[s]))
        if mt < MIN_BOX_SNR * float(np.median(nz[s])) or mt <= 0:
            continue
        fx.append(float(np.median(F[s])))
        rx.append(float(np.median(br[s])) / mt)
        nx.append(int(s.sum()))
    if len(fx) < 3:
        return None
    fx, rx, nx = np.array(fx), np.array(rx), np.array(nx)
    logF = np.log(fx)
    w = np.sqrt(nx)

    def res(q):
        return w * (np.log(np.maximum(_model(logF, q[0], q[1], q[2]), 1e-9)) - np.log(np.maximum(rx, 1e-3)))

    best = None
    for k0 in np.log(np.percentile(fx, [10, 50, 90])):
        x0 = np.clip([np.log(max(rx[-1], 1e-3)), k0, 0.3], [-2.9, 0.1, 0.0], [2.9, 39.9, 3.0])
        sol = least_squares(res, x0, bounds=([-3, 0, 0], [3, 40, 3]))
        if best is None or sol.cost < best.cost:
            best = sol
    logc, logk, p = best.x
    loss = float(1.0 - _model(logF[0], 0.0, logk, p))
    rms = float(np.sqrt(np.sum((best.fun / w) ** 2 * nx) / nx.sum()))
    c = float(np.exp(logc))
    kept = loss > MIN_LOSS and SCALE_RANGE[0] <= c <= SCALE_RANGE[1] and rms <= MAX_RMS_LN
    return FaintEnd(float(np.exp(logk)), float(p), c, fx, rx, nx, loss, rms, bool(kept))


def match_faint_end(
    scene_path,
    sections: dict,
    header: str,
    ident,
    exposures_s,
    n_frames: int = 8,
    skies_e_per_s=None,
    rates_deg_per_s=None,
    scales=None,
) -> FaintEnd | None:
    """Fit the faint-end term on the twin as the scene stands and write it into ``[photometry]`` when kept
    (module docstring); returns the fit (None: too few stars, or the scene cannot be rendered)."""
    idx = spread(len(ident), n_frames)
    pairs = forced_box_pairs(scene_path, ident, idx, exposures_s, skies_e_per_s, rates_deg_per_s, scales=scales)
    if pairs is None:
        return None
    fit = fit_faint_end(*pairs)
    if fit is None or not fit.kept:
        return fit
    bins = ", ".join(f"{f:.3g} e: {r:.2f}" for f, r in zip(fit.bin_flux_e, fit.bin_ratio))
    note = (
        f"forced 3×3 box photometry of {int(fit.bin_count.sum())} isolated catalogue stars in {len(idx)} real "
        f"frame(s) and their linear twins, real/twin by the twin star's electrons ({bins}) fitted by "
        f"c (1 + F_k/F)^-p, c {fit.scale:.3f}, RMS {fit.rms_ln:.3f} in ln; the faintest bin loses "
        f"{100 * fit.loss_at_faintest:.0f} % beyond c"
    )
    sections["photometry"]["faint_knee_e"] = Estimate(fit.knee_e, None, "measured", note)
    sections["photometry"]["faint_slope"] = Estimate(fit.slope, None, "measured", note)
    write_scene(scene_path, sections, header)
    return fit


__all__ = ["FaintEnd", "forced_box_pairs", "fit_faint_end", "match_faint_end", "MIN_LOSS"]
