"""The tracking test of ``startrack evaluate`` (startrack.app.evaluate.tracking) on a tiny case."""

import numpy as np
import pytest

from startrack.app.evaluate.tracking import (
    run_tracking_evaluation,
    score_frame,
    sequence_seed,
    tracking_markdown,
)
from startrack.scene import load_scene

FRAMES = 4


@pytest.fixture(scope="module")
def summary():
    return run_tracking_evaluation(["sequence/slow"], runs=2, seed=7, frames=FRAMES)


def test_tracking_evaluation_counts_frames_ids_and_rates(summary):
    (row,) = summary["scenes"]
    assert row["scene"] == "sequence/slow" and row["runs"] == 2 and row["frames"] == 2 * FRAMES
    # two frames to acquire (lost-in-space, then the rate), the others tracked; nothing wrong
    assert row["identified"] == row["frames"] and row["lost_in_space"] == 4 and row["tracked"] == 2 * (FRAMES - 2)
    assert row["wrong_ids"] == 0 and row["correct_ids"] > 10 * row["frames"]
    assert row["lis_on_tracked_identified"] == row["tracked"] and row["lis_on_tracked_wrong_ids"] == 0
    assert row["track_time_ms_median"] > 0 and row["lis_time_ms_median_on_tracked"] > 0
    assert row["track_over_lis"] == pytest.approx(row["track_time_ms_median"] / row["lis_time_ms_median_on_tracked"])
    rate = np.linalg.norm(load_scene("sequence/slow").sequence.body_rate_deg_s)
    assert row["rate_estimates"] == 2 * (FRAMES - 1) and row["rate_error_deg_s_median"] < 0.2 * rate
    assert 0.1 < row["rate_z_rms"] < 3.0  # the rate's σ is neither far too small nor far too large


def test_tracking_markdown_shows_every_scene(summary):
    md = tracking_markdown(summary)
    row = summary["scenes"][0]
    assert md.startswith("## Tracking mode") and "| sequence/slow | 8 | 8 | 4 | 4 | 0 |" in md
    assert f"{row['track_over_lis']:.3f}" in md


def test_runs_are_seeded_apart_and_bad_input_is_refused():
    seeds = {sequence_seed(0, i, r) for i in range(3) for r in range(20)}
    assert len(seeds) == 60 and all(0 <= s < 2**63 for s in seeds)
    assert sequence_seed(5, 1, 2) == sequence_seed(5, 1, 2)
    with pytest.raises(ValueError, match="runs must be >= 1"):
        run_tracking_evaluation(["sequence/slow"], runs=0)
    with pytest.raises(ValueError, match=r"needs a scene with a \[sequence\]"):
        run_tracking_evaluation(["demo"], runs=1, frames=1)


def test_score_frame_against_brute_force():
    rng = np.random.default_rng(1)
    stars = [
        {"hip": int(h), "x": float(x), "y": float(y)}
        for h, (x, y) in zip(range(100, 130), rng.uniform(0, 500, (30, 2)))
    ]
    truth = {"stars": stars}
    x = np.array([s["x"] for s in stars[:10]]) + 0.3
    y = np.array([s["y"] for s in stars[:10]])
    hip = np.array([s["hip"] for s in stars[:10]])
    hip[3], hip[5] = stars[20]["hip"], -1  # one wrong, one unidentified
    x = np.append(x, 1000.0)  # an identified centroid that is no star
    y, hip = np.append(y, 1000.0), np.append(hip, 555)
    assert score_frame(x, y, hip, truth) == (8, 2)
    assert score_frame(x, y, np.full(x.size, -1), truth) == (0, 0)


def test_evaluate_cli_adds_the_tracking_section(tmp_path):
    import json

    from startrack.cli import main

    out = tmp_path / "ev"
    assert (
        main(
            [
                "evaluate",
                "scenes/paper",
                "--tests",
                "1",
                "--runs",
                "2",
                "--level",
                "vectors",
                "--no-figures",
                "--no-progress",
                "--tracking",
                "1",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    assert "## Tracking mode" in (out / "results.md").read_text()
    tracking = json.loads((out / "results.json").read_text())["tracking"]
    assert tracking["runs"] == 1
    assert main(["evaluate", "scenes/paper", "--tracking", "-1", "-o", str(out)]) == 2
