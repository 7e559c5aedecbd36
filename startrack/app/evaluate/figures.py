"""The attitude-error histograms of an evaluation (the paper's Figures 1–16); matplotlib is imported only here."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.app.evaluate.config import LEVEL_LABELS
from startrack.app.evaluate.stats import LIMIT_ARCSEC, algorithm_label
from startrack.geometry import ARCSEC_PER_RAD


def figure_name(level: str, test: int, algorithm: str) -> str:
    """``fig_test1_pyramid.png`` (vector level) or ``fig_images_test1_pyramid.png``."""
    alg = algorithm.replace("peer:", "").replace(":", "_")
    return f"fig_test{test}_{alg}.png" if level == "vectors" else f"fig_{level}_test{test}_{alg}.png"


def plot_histogram(errors_arcsec, path, title: str, runs: int) -> None:
    """Histogram of attitude errors (arcsec, log axis from 0.1″ to 180°) with the 3° limit marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from startrack.io_util import atomic_path

    e = np.asarray(errors_arcsec, float)
    e = e[np.isfinite(e)]
    fig, ax = plt.subplots(figsize=(5.0, 3.2), dpi=100)
    bins = np.logspace(-1, np.log10(np.pi * ARCSEC_PER_RAD), 61)  # 0.1″ to 180°
    ax.hist(np.clip(e, bins[0], bins[-1]), bins=bins, color="#3a6ea5", edgecolor="white", linewidth=0.3)
    ax.set_xscale("log")
    ax.axvline(LIMIT_ARCSEC, color="#c0392b", linestyle="--", linewidth=1.0)
    ax.text(LIMIT_ARCSEC, ax.get_ylim()[1] * 0.95, " 3°", color="#c0392b", va="top", fontsize=8)
    med = f", median {np.median(e):.1f}″" if e.size else ""
    ax.set_title(f"{title}\n{e.size} of {runs} runs completed{med}", fontsize=9)
    ax.set_xlabel("attitude error (arcsec)", fontsize=8)
    ax.set_ylabel("runs", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})
    plt.close(fig)


def write_figures(result, folder) -> list[dict]:
    """One histogram per (level, test, algorithm) and per peer of an ``EvalResult`` into ``folder``.

    Returns ``[{"level", "test", "algorithm", "file"}]`` (file: the PNG's name in ``folder``).
    """
    folder = Path(folder)
    names = []
    groups: dict[tuple, list] = {}
    for r in result.records:
        if r["table"] in ("3", "peers"):
            groups.setdefault((r["level"], r["test"], r["algorithm"]), []).append(r)
    for (level, test, alg), rs in sorted(groups.items()):
        e = [r["attitude_error_arcsec"] for r in rs if r["ok"] and r["attitude_error_arcsec"] is not None]
        name = figure_name(level, test, alg)
        plot_histogram(e, folder / name, f"Test {test}: {algorithm_label(alg)} ({LEVEL_LABELS[level]})", len(rs))
        names.append({"level": level, "test": test, "algorithm": alg, "file": name})
    return names
