"""The residual map of a calibration as a PNG: mean residual vectors per imager cell, flagged cells outlined.

matplotlib is imported only when a figure is drawn (it is slow to import).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def residual_png_path(report_path) -> Path:
    """Where the residual map goes: ``report_residuals.png`` beside ``report.json`` (``STEM_residuals.png``)."""
    p = Path(report_path)
    return p.with_name(f"{p.stem}_residuals.png")


def plot_residual_map(rmap, path, title: str = "", scale_px: float | None = None) -> Path:
    """Draw a :class:`startrack.calibrate.selection.ResidualMap` into ``path`` (PNG), atomically.

    Arrows are the cells' mean residuals ``project - observed`` (px), magnified so that the largest
    spans about one cell (the key gives the scale); flagged cells (mean beyond 3 standard errors) are
    outlined in red; the count of stars is written in each cell. Image axes: x right, y down.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from startrack.io_util import atomic_path

    xe, ye = rmap.x_edges_px, rmap.y_edges_px
    xc, yc = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1])
    X, Y = np.meshgrid(xc, yc)
    U, V = rmap.mean_px[..., 0], rmap.mean_px[..., 1]
    mag = np.hypot(U, V)
    big = float(np.nanmax(mag)) if np.any(np.isfinite(mag)) else 0.0
    scale_px = scale_px or (big if big > 0 else 1.0)
    cell = min(xe[1] - xe[0], ye[1] - ye[0])
    k = 0.9 * cell / scale_px
    fig, ax = plt.subplots(figsize=(8, 8 * (ye[-1] - ye[0]) / (xe[-1] - xe[0]) + 0.8))
    ok = np.isfinite(U) & np.isfinite(V)
    ax.quiver(X[ok], Y[ok], k * U[ok], k * V[ok], angles="xy", scale_units="xy", scale=1, color="tab:blue")
    for j, i in zip(*np.nonzero(rmap.flagged)):
        ax.add_patch(Rectangle((xe[i], ye[j]), xe[i + 1] - xe[i], ye[j + 1] - ye[j], fill=False, ec="red", lw=2))
    for j in range(len(yc)):
        for i in range(len(xc)):
            ax.text(xe[i] + 4, ye[j] + 4, str(int(rmap.count[j, i])), fontsize=7, va="top", color="grey")
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[-1], ye[0])
    ax.set_xticks(xe)
    ax.set_yticks(ye)
    ax.grid(True, lw=0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    ax.set_title(
        (title + "\n" if title else "") + f"mean residual per cell (arrow of one cell = {scale_px:.3g} px); "
        f"red: beyond 3 standard errors",
        fontsize=9,
    )
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path


__all__ = ["plot_residual_map", "residual_png_path"]
