"""``startrack identify --plot``: a PNG of one frame for people without rerun.

The image (grey, stretched from its median to its 99.95th percentile) when there is one, else a blank
imager; detected centroids (circles), identified stars (green, labelled with their HIP number) and the
catalogue stars predicted by the solved attitude and camera (red crosses). matplotlib loads on first use
(the ``Agg`` back end: no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.camera import stars_in_view
from startrack.io_util import atomic_path


def plot_frame(res, path, image=None, width_in: float = 8.0) -> Path:
    """Write a PNG of frame ``res`` (a :class:`~startrack.app.solver.FrameResult`) to ``path``, atomically.

    Parameters
    ----------
    res : FrameResult
    path : str or Path
        Output PNG.
    image : (H, W) or (H, W, 3) array, optional
        The pixels (default ``res.image``); without one the imager is drawn blank.
    width_in : float
        Figure width in inches (100 dpi); the height follows the imager's aspect ratio.

    Returns
    -------
    Path
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    cam = res.camera
    w_px, h_px = cam.width_px, cam.height_px
    fig = Figure(figsize=(width_in, width_in * h_px / w_px), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    img = res.image if image is None else image
    if img is not None:
        grey = np.asarray(img, float)
        grey = grey.mean(axis=2) if grey.ndim == 3 else grey
        lo, hi = np.nanpercentile(grey, [50.0, 99.95]) if np.isfinite(grey).any() else (0.0, 1.0)
        ax.imshow(grey, cmap="gray", vmin=lo, vmax=max(hi, lo + 1e-9), interpolation="nearest")
    else:
        ax.imshow(np.zeros((h_px, w_px)), cmap="gray", vmin=0, vmax=1)
    ax.set_xlim(-0.5, w_px - 0.5)
    ax.set_ylim(h_px - 0.5, -0.5)  # y down, (0, 0) the centre of the top-left pixel
    _draw_stars(ax, res)
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


def _draw_stars(ax, res) -> None:
    """Detected, identified (HIP labels) and predicted stars on ``ax``."""
    ax.scatter(
        res.x_px,
        res.y_px,
        s=60,
        facecolors="none",
        edgecolors="#4fa3ff",
        linewidths=0.8,
        label=f"detected ({res.x_px.size})",
    )
    ident = res.identification
    title = f"{Path(str(res.name)).name}: " + (ident.status if ident is not None else f"failed ({res.error})")
    if ident is not None and ident.ok:
        _, _, px = stars_in_view(res.catalog, ident.R_cam_icrs, res.solved_camera)
        ax.scatter(px[:, 0], px[:, 1], marker="x", s=30, c="#ff5050", linewidths=0.8, label=f"predicted ({len(px)})")
        sel = ident.hip >= 0
        ax.scatter(
            res.x_px[sel],
            res.y_px[sel],
            s=90,
            facecolors="none",
            edgecolors="#40e040",
            linewidths=1.2,
            label=f"identified ({int(sel.sum())})",
        )
        for x, y, h in zip(res.x_px[sel], res.y_px[sel], ident.hip[sel]):
            ax.annotate(f"HIP {int(h)}", (x, y), xytext=(6, 6), textcoords="offset points", color="#40e040", fontsize=7)
        title += f" by {ident.method}, {int(sel.sum())} stars"
    ax.legend(loc="lower right", fontsize=7, framealpha=0.6)
    ax.text(
        0.01,
        0.99,
        title,
        transform=ax.transAxes,
        va="top",
        ha="left",
        color="white",
        fontsize=8,
        bbox=dict(facecolor="black", alpha=0.5, edgecolor="none"),
    )


__all__ = ["plot_frame"]
