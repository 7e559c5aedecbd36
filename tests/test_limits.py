"""The memory budget (startrack.limits): images, databases, scenes and centroid lists that would not fit
are refused or scaled down before anything large is allocated."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest

from startrack import limits
from startrack.app.databases import PYRAMID_SHARE, DatabaseStore, database_bytes
from startrack.camera import Camera, stars_in_view
from startrack.catalog import load_catalog
from startrack.identify import sizing

DIAG_RAD = np.radians(28.959)  # the paper camera's diagonal FOV


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def huge_png(path: Path, width: int, height: int, depth: int = 16) -> Path:
    """A small, well-formed PNG file whose header declares ``width`` × ``height`` grey pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    idat = zlib.compress(bytes(width * depth // 8 + 1))  # one zero row: the rest is missing
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")
    )
    return path


# ---- the budget ------------------------------------------------------------------------
def test_budget_default_env_and_argument(monkeypatch):
    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    assert limits.budget_bytes() == 2048 * 2**20
    monkeypatch.setenv(limits.ENV_VAR, "1500")
    assert limits.budget_bytes() == 1500 * 2**20
    assert limits.budget_bytes(64) == 64 * 2**20  # the argument wins
    for bad in ("lots", "0", "-5", "nan"):
        monkeypatch.setenv(limits.ENV_VAR, bad)
        with pytest.raises(ValueError, match=limits.ENV_VAR):
            limits.budget_bytes()


def test_image_size_limit_and_message(monkeypatch):
    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    with pytest.raises(ValueError) as err:
        limits.check_image_size(20000, 20000, 1, 1, "IMAGE")
    msg = str(err.value)
    assert msg.startswith("IMAGE: 20000x20000 pixels need ~") and "2 GB (STARTRACK_MEMORY_BUDGET_MB)" in msg
    assert limits.image_bytes(20000, 20000, 1, 1) == 20000 * 20000 * (1 + 4 + 8 * limits.CENTROID_WORK_COPIES)
    # the pixel limit is the boundary of the check
    n = limits.max_image_pixels(3, 2, budget_mb=10)
    limits.check_image_size(n, 1, 3, 2, budget_mb=10)
    with pytest.raises(ValueError, match="over the memory budget"):
        limits.check_image_size(n + 1, 1, 3, 2, budget_mb=10)
    with pytest.raises(ValueError, match="width"):
        limits.check_image_size(0, 10)


def test_centroider_stays_within_the_documented_copies():
    from startrack.centroid import extract_centroids

    rng = np.random.default_rng(3)
    n = 512
    img = (100 + rng.normal(0, 5, (n, n))).astype(np.float32)
    yy, xx = np.mgrid[:n, :n]
    for x0, y0 in rng.uniform(20, n - 20, (15, 2)):
        img += (3000 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / 2.0)).astype(np.float32)
    del xx, yy
    # the first call also allocates for imports (and, in a process on numba, compiles what the frame's
    # size and types need): the peak of the second is the centroider's working memory alone
    extract_centroids(img)
    tracemalloc.start()
    try:
        cents = extract_centroids(img)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(cents.x) >= 10
    assert peak <= 8 * limits.CENTROID_WORK_COPIES * n * n


def test_huge_declared_png_is_refused_without_allocating(tmp_path, monkeypatch):
    from startrack.imageio import load_image, read_image_header

    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    p = huge_png(tmp_path / "huge.png", 40000, 30000)
    assert p.stat().st_size < 1000
    h = read_image_header(p)
    assert (h.width_px, h.height_px, h.channels, h.bytes_per_sample) == (40000, 30000, 1, 2)
    tracemalloc.start()
    try:
        with pytest.raises(ValueError) as err:
            load_image(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(p) in str(err.value) and "40000x30000 pixels need ~" in str(err.value)
    assert peak < 1e6  # the decoded image would be 2.4 GB


def test_image_over_an_explicit_budget_is_refused(tmp_path, monkeypatch):
    import cv2

    from startrack.imageio import read_image

    p = tmp_path / "small.png"
    a = np.arange(128 * 96, dtype=np.uint16).reshape(96, 128)
    assert cv2.imwrite(str(p), a)
    np.testing.assert_array_equal(read_image(p), a)  # within the default budget
    monkeypatch.setenv(limits.ENV_VAR, str(limits.image_bytes(128, 96, 1, 2) / 2**20 * 0.99))
    with pytest.raises(ValueError, match="128x96 pixels"):
        read_image(p)


# ---- databases --------------------------------------------------------------------------
def test_pair_estimate_matches_brute_force():
    for mag, rel in ((5.0, 0.0), (7.0, 0.02)):  # exact below 5000 stars, sampled above
        cat = load_catalog(mag, 2025.0)
        chord = 2 * np.sin(DIAG_RAD / 2) * (1 + 1e-9)
        exact = (cat.tree.count_neighbors(cat.tree, chord) - len(cat)) / 2
        assert sizing.estimate_pairs(cat, DIAG_RAD) == pytest.approx(exact, rel=rel, abs=0.5)


def test_database_bytes_per_item():
    from startrack.identify.pairs import build_pyramid_database
    from startrack.identify.triangles import build_triangle_database, estimate_triangles

    cat = load_catalog(4.0, 2025.0)
    db = build_pyramid_database(cat, np.degrees(DIAG_RAD))
    stored = db.kvector.to_arrays(with_values=False)  # its values are pair_angle_rad
    held = db.pair_rows.nbytes + db.pair_angle_rad.nbytes + sum(a.nbytes for a in stored.values())
    assert held <= sizing.PAIR_BYTES * db.n_pairs + 64
    assert sizing.estimate_pairs(cat, DIAG_RAD) == db.n_pairs
    tri = build_triangle_database(cat, DIAG_RAD)
    assert tri.nbytes_total <= sizing.TRIANGLE_BYTES * len(tri)
    assert sizing.estimate_triangles(cat, DIAG_RAD) == pytest.approx(estimate_triangles(cat, DIAG_RAD))
    assert sizing.estimate_triangles(cat, DIAG_RAD) == pytest.approx(len(tri), rel=0.15)


def test_pyramid_database_over_budget_uses_brighter_stars_and_still_identifies(monkeypatch, capsys):
    from startrack.app.solver import Solver, SolverConfig
    from startrack.attitude import random_attitudes

    monkeypatch.setenv(limits.ENV_VAR, "300")  # Pyramid share: ~37 MiB, ~1.9e5 pairs
    max_pairs = database_bytes(PYRAMID_SHARE) / sizing.PAIR_BUILD_BYTES
    cam = Camera.pinhole(2803.9, 1024, 1024)
    solver = Solver(
        cam, SolverConfig(method="pyramid", mag_limit=7.0, extend=False, sigma_arcsec=5.0), databases=DatabaseStore()
    )
    db = solver.pyramid_db
    err = capsys.readouterr().err
    assert "Pyramid database at Hp <= 7" in err and "STARTRACK_MEMORY_BUDGET_MB" in err
    used = float(err.rsplit("using Hp <= ", 1)[1].split()[0])
    assert used < 7.0 and (used * 4) == int(used * 4)  # on the 0.25 mag grid
    full = solver.catalog
    assert set(db.catalog_hip) == set(full.hip[full.mag <= used])  # every star to the lowered limit
    assert db.n_pairs <= max_pairs
    brighter_plus = full.subset(full.mag <= used + 0.25)  # the next limit up would not fit
    assert sizing.estimate_pairs(brighter_plus, np.radians(db.max_angle_deg)) > max_pairs
    # Pyramid identifies against the stars its database holds
    R = random_attitudes(np.random.default_rng(7), 1)[0]
    bright = full.subset(full.mag <= min(used, 5.5))
    rows, _, px = stars_in_view(bright, R, cam, margin_px=5)
    assert rows.size >= 6
    res = solver.identify_centroids(px[:, 0], px[:, 1], -bright.mag[rows])
    assert res.ok
    order = np.argsort(bright.mag[rows], kind="stable")
    got = res.identification.hip
    truth = bright.hip[rows][order]
    assert np.all((got == truth) | (got < 0)) and np.sum(got == truth) >= 6


def test_identify_mag_limit_9_stays_within_the_budget(tmp_path):
    """The command that needed 24 GB: in a child whose peak RSS is measured, under a 1000 MB budget."""
    budget_mb = 1000
    cam = Camera.pinhole(2803.9, 1024, 1024)
    cam.write(tmp_path / "cam.cameramodel")
    rng = np.random.default_rng(1)
    cents = [
        {"x": float(x), "y": float(y), "flux": float(f)}
        for x, y, f in zip(*rng.uniform(0, 1023, (2, 12)), rng.uniform(1, 100, 12))
    ]
    (tmp_path / "c.json").write_text(json.dumps(cents))
    exe = Path(sys.executable).parent / "startrack"
    cmd = [
        str(exe),
        "identify",
        "--centroids",
        str(tmp_path / "c.json"),
        "--camera",
        str(tmp_path / "cam.cameramodel"),
        "--mag-limit",
        "9",
        "--json",
    ]
    # a wrapper process whose only child is the command: its RUSAGE_CHILDREN is the command's own peak;
    # RLIMIT_AS keeps a regression from taking the machine down
    wrapper = (
        "import json, resource, subprocess, sys\n"
        "lim = lambda: resource.setrlimit(resource.RLIMIT_AS, (16 * 2**30, 16 * 2**30))\n"
        "r = subprocess.run(sys.argv[1:], capture_output=True, text=True, preexec_fn=lim)\n"
        "print(json.dumps({'rc': r.returncode, 'err': r.stderr, 'out': r.stdout,\n"
        "                  'maxrss_kb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))\n"
    )
    env = {**os.environ, limits.ENV_VAR: str(budget_mb)}
    run = subprocess.run([sys.executable, "-c", wrapper, *cmd], capture_output=True, text=True, env=env, timeout=300)
    rep = json.loads(run.stdout)
    assert rep["rc"] in (0, 1, 3), rep["err"]  # 3: some frame not identified
    out = json.loads(rep["out"])
    assert len(out) == 1 and out[0]["image"].endswith("c.json")
    assert "the Pyramid database at Hp <= 9" in rep["err"] and "using Hp <= " in rep["err"]
    assert rep["maxrss_kb"] * 1024 < budget_mb * 2**20, rep["err"]


# ---- scenes --------------------------------------------------------------------------------
SCENE = """
[camera]
width_px = {w}
height_px = {h}
focal_length_px = {f}
[optics]
psf_sigma_px = {sigma}
[catalog]
mag_limit = 12
"""


def test_scene_with_a_huge_imager_is_refused(tmp_path, monkeypatch):
    from startrack.scene import load_scene

    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    p = tmp_path / "huge.toml"
    p.write_text(SCENE.format(w=40000, h=40000, f=100000.0, sigma=1.0))
    with pytest.raises(ValueError) as err:
        load_scene(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: [camera] width_px x height_px") and "40000x40000 pixels" in msg
    assert "STARTRACK_MEMORY_BUDGET_MB" in msg


def test_scene_drawing_too_many_stars_is_refused(tmp_path, monkeypatch):
    from startrack.scene import load_scene

    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    p = tmp_path / "wide.toml"
    p.write_text(SCENE.format(w=2048, h=2048, f=600.0, sigma=4.0))  # ~120° field, 41² px stamps
    with pytest.raises(ValueError) as err:
        load_scene(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: [catalog] mag_limit = 12 would draw up to ~") and "memory budget" in msg
    p.write_text(SCENE.format(w=2048, h=2048, f=600.0, sigma=4.0).replace("mag_limit = 12", "mag_limit = 6"))
    assert load_scene(p).catalog.mag_limit == 6


def test_star_count_bound_holds_for_rendered_fields():
    from startrack.attitude import random_attitudes
    from startrack.scene import expected_stars_per_frame, load_scene

    scene = load_scene("paper/test1").with_section("catalog", mag_limit=8.0)
    cat = load_catalog(8.0, 2025.0)
    bound = expected_stars_per_frame(scene)
    rng = np.random.default_rng(11)
    counts = [stars_in_view(cat, R, scene.actual_camera())[0].size for R in random_attitudes(rng, 200)]
    assert max(counts) <= bound
    assert np.mean(counts) >= bound / 10  # a bound, not a gross overestimate


# ---- centroid lists -------------------------------------------------------------------------
def test_centroid_file_over_the_size_limit_is_refused(tmp_path):
    from startrack.cli.identify import read_centroid_file

    p = tmp_path / "big.json"
    with open(p, "wb") as fh:  # a sparse file: no disk space used
        fh.truncate(limits.MAX_CENTROID_FILE_BYTES + 1)
    with pytest.raises(ValueError, match="over the limit of 200 MB"):
        read_centroid_file(p)


def test_too_many_centroids_in_a_frame_are_refused(tmp_path, monkeypatch):
    import startrack.cli.identify as cli

    monkeypatch.setattr(cli, "MAX_CENTROIDS_PER_FRAME", 10)
    p = tmp_path / "c.json"
    p.write_text(json.dumps([{"x": float(i), "y": 1.0} for i in range(10)]))
    assert cli.read_centroid_file(p)[0][1].size == 10
    p.write_text(json.dumps([{"image": "a.png", "stars": [{"x": float(i), "y": 1.0} for i in range(11)]}]))
    with pytest.raises(ValueError, match="frame a.png lists 11 centroids, over the limit of 10"):
        cli.read_centroid_file(p)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[" * 200000 + "]" * 200000, "nested too deeply"),
        ('[{"x": 1, "y": 2}, [3, 4]]', "every centroid must be an object"),
        ('[[{"x": 1, "y": 2}]]', "every centroid must be an object"),
        ('[{"stars": [{"x": 1, "y": 2}]}, [1]]', "every frame must be an object with a 'stars' list"),
        ('[{"stars": [{"x": 1, "y": 2}]}, {"stars": 5}]', "every frame must be an object with a 'stars' list"),
        ('{"x": 1}', "expected a JSON list"),
        ('[{"x": 1}]', "numeric 'x' and 'y'"),
    ],
)
def test_malformed_centroid_files_raise_value_error(tmp_path, text, match):
    from startrack.cli.identify import read_centroid_file

    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_centroid_file(p)
