"""``startrack centroid``: inputs (files, folders, globs), --quiet, option checks, exit status, and data safety."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from startrack.cli import main
from startrack.cli.safety import check_outputs
from startrack.frames import write_image

STARS_XY = [(20.3, 30.7), (70.1, 15.2), (40.6, 80.4), (85.5, 60.9)]


def _star_image(seed: int) -> np.ndarray:
    """A 100 x 100 16-bit frame: background 1000 ± 5 ADU and four Gaussian stars (σ 1.2 px) at STARS_XY."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:100, 0:100]
    img = rng.normal(1000.0, 5.0, (100, 100))
    for x, y in STARS_XY:
        img += 3000.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.2**2))
    return img.clip(0, 65535).astype(np.uint16)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for i in range(3):
        write_image(d / f"f{i}.png", _star_image(i))
    (d / "notes.txt").write_text("not an image")
    return d


def _centroid(capsys, *argv):
    capsys.readouterr()
    rc = main(["centroid", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_folder_glob_and_files_alike(folder, capsys):
    names = [str(folder / f"f{i}.png") for i in range(3)]
    results = []
    for argv in ([str(folder)], [str(folder / "f*.png")], names):
        rc, out, err = _centroid(capsys, *argv, "--json", "--quiet")
        assert rc == 0 and err == ""
        data = json.loads(out)
        assert [d["image"] for d in data] == names
        results.append(data)
    assert results[0] == results[1] == results[2]
    for d in results[0]:  # the stars that were drawn, found
        got = np.array([[s["x"], s["y"]] for s in d["stars"]])
        assert len(got) == len(STARS_XY)
        dist = np.linalg.norm(got[:, None, :] - np.array(STARS_XY)[None], axis=2).min(axis=0)
        assert dist.max() < 0.3


def test_progress_bar_unless_quiet(folder, capsys):
    rc, out, err = _centroid(capsys, str(folder), "--limit", "2")
    assert rc == 0 and "/3 [" in err  # tqdm on stderr
    assert out.count("4 stars") == 3  # the tables on stdout
    rc, out, err = _centroid(capsys, str(folder), "--quiet")
    assert rc == 0 and err == ""


def test_rrd_over_an_input_is_refused_and_the_input_kept(folder, capsys):
    img = folder / "f0.png"
    before = img.read_bytes()
    for target in (str(img), f"{folder}/./f0.png", os.path.relpath(img)):
        rc, _, err = _centroid(capsys, str(folder), "--rrd", target)
        assert rc == 2 and "overwrite an input" in err
    assert img.read_bytes() == before


def test_check_outputs_compares_resolved_paths(tmp_path):
    a = tmp_path / "a.png"
    check_outputs([a], [tmp_path / "b.rrd", tmp_path / "c.wcs", None])
    from startrack.cli import CliError

    with pytest.raises(CliError, match="would overwrite the input"):
        check_outputs([a], [tmp_path / "sub" / ".." / "a.png"])
    with pytest.raises(CliError, match="is also another output"):
        check_outputs([a], [tmp_path / "x.json", tmp_path / "./x.json"])


@pytest.mark.parametrize(
    "option, value",
    [
        ("--saturation", "0"),
        ("--saturation", "-5"),
        ("--k-sigma", "0"),
        ("--k-sigma", "nan"),
        ("--psf-sigma", "-1"),
        ("--gain", "inf"),
        ("--min-area", "0"),
        ("--max-stars", "0"),
    ],
)
def test_nonsense_options_are_refused(folder, capsys, option, value):
    rc, out, err = _centroid(capsys, str(folder), option, value)
    assert rc == 2 and option in err and out == ""


def test_max_area_below_min_area_is_refused(folder, capsys):
    rc, _, err = _centroid(capsys, str(folder), "--min-area", "10", "--max-area", "5")
    assert rc == 2 and "--max-area" in err


def test_an_unreadable_image_is_reported_and_the_others_processed(folder, capsys):
    (folder / "f1.png").write_bytes(b"broken")
    rc, out, err = _centroid(capsys, str(folder), "--json", "--quiet")
    assert rc == 1 and "f1.png" in err
    assert [Path(d["image"]).name for d in json.loads(out)] == ["f0.png", "f2.png"]


def test_pattern_without_match_and_empty_folder_are_usage_errors(tmp_path, capsys):
    rc, _, err = _centroid(capsys, str(tmp_path / "none*.png"))
    assert rc == 2 and "no file matches" in err
    rc, _, err = _centroid(capsys, str(tmp_path))
    assert rc == 2 and "no image files" in err


def test_json_into_a_closed_pipe_is_quiet(folder):
    exe = Path(sys.executable).parent / "startrack"
    # the reader leaves before the first byte is written; the writer must stop without a traceback
    proc = subprocess.run(
        f"'{exe}' centroid '{folder}' --json --quiet | true; echo \"${{PIPESTATUS[0]}}\"",
        shell=True,
        executable="/bin/bash",
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.stdout.strip() == "141"
    assert "Traceback" not in proc.stderr and "Broken pipe" not in proc.stderr


def test_an_output_in_a_missing_folder_under_a_file_is_one_line(folder, capsys):
    # --rrd under a path whose parent is a regular file: an OSError (NotADirectoryError), not a traceback
    rc, out, err = _centroid(capsys, str(folder), "--rrd", str(folder / "notes.txt" / "x.rrd"))
    assert rc == 1 and out == "" and "notes.txt" in err and len(err.strip().splitlines()) == 1
