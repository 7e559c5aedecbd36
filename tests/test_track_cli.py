"""Tracking mode end to end (issue 16): ``[sequence]`` scenes, ``startrack simulate`` of a sequence,
``startrack identify --track`` against the simulated truth, and ``viz.log_tracking``.

The truth is independent of the tracker: the renderer connects frames with the scene's rate, every
frame's JSON holds the true star pixels (HIP), the time and the rate.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from startrack.app.tracker import TrackResult
from startrack.cli import main
from startrack.frames import write_image
from startrack.geometry import rotation_exp
from startrack.scene import load_scene, parse_scene

N_FRAMES = 6
MATCH_PX = 2.0  # a centroid is of the truth star within this distance (mid-exposure positions)

SEQ = """
[camera]
width_px = 64
height_px = 48
focal_length_px = 100.0

[sequence]
"""


@pytest.fixture(scope="module")
def fast_folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("seq") / "fast"
    assert main(["simulate", "sequence/fast", "-o", str(out), "--frames", str(N_FRAMES), "--seed", "3", "--quiet"]) == 0
    return out


def truths(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("frame_*.json"))]


def identify(capsys, *argv) -> tuple[int, list[dict]]:
    rc = main(["identify", *map(str, argv), "--track", "--json", "--quiet"])
    return rc, json.loads(capsys.readouterr().out)


def score(d: dict, truth: dict) -> tuple[int, int]:
    """(correct, wrong) ids of one frame's JSON: a HIP is correct when the truth star nearest the centroid
    (within MATCH_PX) has it, wrong otherwise (another star, or a spike or hot pixel)."""
    tx = np.array([[s["x"], s["y"]] for s in truth["stars"]])
    th = np.array([s["hip"] for s in truth["stars"]])
    ok = bad = 0
    for s in d["stars"]:
        if s["hip"] is None:
            continue
        dist = np.hypot(*(tx - [s["x"], s["y"]]).T)
        j = int(np.argmin(dist))
        good = dist[j] <= MATCH_PX and th[j] == s["hip"]
        ok, bad = ok + good, bad + (not good)
    return ok, bad


# ---- scenes and rendering ------------------------------------------------------------------------
def test_sequence_section_is_validated_and_old_scenes_are_unchanged():
    s = parse_scene(SEQ + "frame_interval_s = 0.5\nbody_rate_deg_s = [0.1, 0.0, -0.2]\n")
    assert s.is_sequence and s.sequence.body_rate_deg_s == (0.1, 0.0, -0.2)
    assert parse_scene(s.to_toml()) == parse_scene(s.to_toml())  # round trip keeps the section
    assert parse_scene(s.to_toml(), "<string>").sequence == s.sequence
    for text, match in (
        (SEQ + "body_rate_deg_s = [1.0, 0.0, 0.0]\n", "needs frame_interval_s"),
        (SEQ + "frame_interval_s = 0.0\n", r"frame_interval_s = 0\.0 is not allowed"),
        (SEQ + "frame_interval_s = 0.1\nbody_rate_deg_s = [1.0, 0.0]\n", "of length 3"),
        (SEQ + "frame_interval_s = 0.1\nrate_noise_deg_s = -1.0\n", "rate_noise_deg_s"),
        (SEQ + "frame_interval_s = 0.1\nspeed = 1\n", "unknown key 'speed'"),
        (
            SEQ + "frame_interval_s = 0.1\n[motion]\nangular_rate_deg_per_s = [0.0, 0.0, 1.0]\n",
            r"not allowed with \[sequence\]",
        ),
    ):
        with pytest.raises(ValueError, match=match):
            parse_scene(text)
    demo = load_scene("demo")
    assert not demo.is_sequence and "[sequence]" not in demo.to_toml()


def test_sequence_frames_follow_the_rate_and_record_time(fast_folder):
    scene = load_scene("sequence/fast")
    dt = scene.sequence.frame_interval_s
    ts = truths(fast_folder)
    rates = [np.array(t["body_rate_deg_s"]) for t in ts]
    assert [t["time_s"] for t in ts] == pytest.approx([k * dt for k in range(N_FRAMES)])
    base = np.array(scene.sequence.body_rate_deg_s)
    assert 0 < np.std(np.array(rates) - base) < 5 * scene.sequence.rate_noise_deg_s  # the jitter is there
    for k in range(1, N_FRAMES):
        R0, R1 = np.array(ts[k - 1]["R_cam_icrs"]), np.array(ts[k]["R_cam_icrs"])
        assert np.abs(rotation_exp(-np.radians(rates[k]) * dt) @ R0 - R1).max() < 1e-12
    # the same star moves between frames as the attitudes say
    a = {s["hip"]: (s["x"], s["y"]) for s in ts[0]["stars"]}
    b = {s["hip"]: (s["x"], s["y"]) for s in ts[1]["stars"]}
    moved = [np.hypot(b[h][0] - a[h][0], b[h][1] - a[h][1]) for h in set(a) & set(b)]
    expect_px = np.radians(np.linalg.norm(rates[1][:2])) * dt * 2803.9
    assert np.median(moved) == pytest.approx(expect_px, rel=0.2)


def test_smear_follows_the_sequence_rate(fast_folder):
    """The trail of a bright star lies along its frame-to-frame motion, as long as exposure/interval of it."""
    from startrack.frames import read_image

    scene = load_scene("sequence/fast")
    frac = scene.sensor.exposure_s / scene.sequence.frame_interval_s
    ts = truths(fast_folder)
    img = read_image(fast_folder / "frame_0002.png").astype(float) - scene.sensor.bias_adu
    prev = {s["hip"]: np.array([s["x"], s["y"]]) for s in ts[1]["stars"]}
    nxt = {s["hip"]: np.array([s["x"], s["y"]]) for s in ts[3]["stars"]}
    checked = 0
    for s in ts[2]["stars"][:40]:
        x, y, h = int(round(s["x"])), int(round(s["y"])), s["hip"]
        if h not in prev or h not in nxt or not (15 <= x < 1009 and 15 <= y < 1009) or s["mag"] > 4.5:
            continue
        cut = img[y - 12 : y + 13, x - 12 : x + 13]
        cut = np.where(cut > 8.0, cut, 0.0)  # 4x the read noise (2 ADU): the noise would widen the moments
        if cut.max() >= 2**scene.sensor.bit_depth - 1 - scene.sensor.bias_adu:
            continue  # saturated: the moments are clipped
        yy, xx = np.mgrid[-12:13, -12:13]
        w = cut / cut.sum()
        mx, my = (w * xx).sum(), (w * yy).sum()
        cov = np.array(
            [
                [(w * (xx - mx) ** 2).sum(), (w * (xx - mx) * (yy - my)).sum()],
                [(w * (xx - mx) * (yy - my)).sum(), (w * (yy - my) ** 2).sum()],
            ]
        )
        vals, vecs = np.linalg.eigh(cov)
        motion = (nxt[h] - prev[h]) / 2  # px per frame interval
        length = np.linalg.norm(motion) * frac
        assert abs(vecs[:, 1] @ motion) / np.linalg.norm(motion) > 0.95
        # a uniform trail of length L on the PSF: variance sigma^2 + L^2 / 12 along it
        assert np.sqrt(12 * max(vals[1] - vals[0], 0)) == pytest.approx(length, rel=0.15)
        assert np.sqrt(vals[0]) == pytest.approx(scene.optics.psf_sigma_px, rel=0.15)  # across: the PSF alone
        checked += 1
    assert checked >= 2


# ---- identify --track ---------------------------------------------------------------------------
def test_track_identifies_the_sequence_with_no_wrong_ids_and_the_truth_times(fast_folder, capsys):
    rc, out = identify(capsys, fast_folder)
    assert rc == 0 and len(out) == N_FRAMES
    ts = truths(fast_folder)
    modes = [d["tracking"]["mode"] for d in out]
    assert modes[:2] == ["lost_in_space"] * 2 and modes[2:] == ["track"] * (N_FRAMES - 2)
    for k, (d, t) in enumerate(zip(out, ts)):
        ok, bad = score(d, t)
        assert bad == 0 and ok >= 0.8 * d["n_identified"] > 10, (k, ok, bad)
        assert d["tracking"]["index"] == k and d["tracking"]["time_s"] == pytest.approx(t["time_s"])
        if modes[k] == "track":
            assert d["method"] == "track" and d["tracking"]["predicted_from"] == k - 1
            assert d["tracking"]["window_px"] > 0
        if k >= 1:  # the rate from this frame and the one before: the truth rate of that interval
            w, s = np.array(d["tracking"]["rate_deg_s"]), np.array(d["tracking"]["rate_sigma_deg_s"])
            assert d["tracking"]["rate_deg_per_frame"] is None
            assert np.all(np.abs(w - t["body_rate_deg_s"]) < 5 * s + 1e-3)


def test_dt_overrides_and_no_times_gives_a_rate_per_frame(fast_folder, tmp_path, capsys):
    ts = truths(fast_folder)
    dt = load_scene("sequence/fast").sequence.frame_interval_s
    _, out = identify(capsys, fast_folder, "--dt", 2 * dt)  # told twice the real interval: half the rate
    w = np.array(out[3]["tracking"]["rate_deg_s"])
    assert out[3]["tracking"]["time_s"] is None
    assert np.allclose(w, np.array(ts[3]["body_rate_deg_s"]) / 2, atol=0.05)
    for p in sorted(fast_folder.glob("frame_*.png"))[:4]:
        shutil.copy(p, tmp_path / p.name)  # images only: no time anywhere
    rc, out = identify(capsys, *sorted(tmp_path.glob("*.png")), "--camera", fast_folder / "nominal.cameramodel")
    assert rc == 0 and out[3]["tracking"]["mode"] == "track" and out[3]["tracking"]["rate_deg_s"] is None
    assert np.allclose(out[3]["tracking"]["rate_deg_per_frame"], np.array(ts[3]["body_rate_deg_s"]) * dt, atol=5e-3)


def test_a_blank_frame_drops_lock_and_the_next_frame_recovers(fast_folder, tmp_path, capsys):
    folder = tmp_path / "blank"
    shutil.copytree(fast_folder, folder)
    bias = load_scene("sequence/fast").sensor.bias_adu
    write_image(folder / "frame_0003.png", np.full((1024, 1024), int(bias), np.uint16))
    rc, out = identify(capsys, folder)
    assert rc == 3  # one frame not identified
    modes = [d["tracking"]["mode"] for d in out]
    assert out[3]["status"] != "identified" and modes[3] == "none"
    assert out[4]["status"] == "identified" and modes[4] == "lost_in_space"  # within one frame
    assert modes[5] == "track" and out[5]["tracking"]["predicted_from"] == 4
    ts = truths(folder)
    for k in (4, 5):
        assert score(out[k], ts[k])[1] == 0


def test_text_output_and_the_rerun_log(fast_folder, tmp_path, capsys):
    pytest.importorskip("rerun")
    rrd = tmp_path / "track.rrd"
    frames = sorted(fast_folder.glob("frame_*.png"))[:3]
    assert main(["identify", *map(str, frames), "--track", "--rrd", str(rrd), "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and "by track" in lines[2] and "by track" not in lines[0]
    assert rrd.stat().st_size > 0


def test_log_tracking_marks_tracked_frames_and_logs_the_rate():
    from startrack.app import viz
    from startrack.identify.result import Identification

    class Recorded(viz.Viz):  # keeps (frame, path, value) instead of writing a recording
        frame, logged = None, []

        def set_frame(self, index):
            self.frame = index

        def log_scalar(self, path, value):
            self.logged.append((self.frame, path, float(value)))

        def log_text(self, path, text, markdown=False):
            self.logged.append((self.frame, path, text))

    v = Recorded(recording=object())
    ident = Identification.failed("none", 0, "no usable stars")
    common = dict(x_px=np.zeros(0), y_px=np.zeros(0), flux=np.zeros(0), identification=ident, catalog=None, camera=None)
    tracked = TrackResult(
        name="a",
        **common,
        index=4,
        mode="track",
        predicted_from=3,
        R_predicted=np.eye(3),
        window_px=4.0,
        time_s=0.4,
        rate_deg_s=np.array([0.1, 0.2, 0.3]),
        rate_sigma_deg_s=np.array([0.01, 0.01, 0.05]),
    )
    lost = TrackResult(name="b", **common, index=5, mode="lost_in_space")
    viz.log_tracking(v, 4, tracked)
    viz.log_tracking(v, 5, lost)
    got = {(t, p): val for t, p, val in v.logged}
    assert got[4, "identify/tracked"] == 1.0 and got[5, "identify/tracked"] == 0.0
    assert got[4, "identify/track/rate_deg_s/wz"] == 0.3 and got[4, "identify/track/rate_sigma_deg_s/wx"] == 0.01
    assert got[4, "identify/track/time_s"] == 0.4 and (4, "identify/track/predicted/ra_deg") in got
    assert "tracked from frame 3" in got[4, "identify/track/status"]
    assert "lost-in-space" in got[5, "identify/track/status"]
    assert not any(t == 5 and "rate" in p for t, p in got)
    viz.log_tracking(viz.disabled(), 0, tracked)  # a disabled Viz takes the call and does nothing


def test_track_acceptance_choices_are_the_trackers():
    from startrack.app.tracker import ACCEPTANCE_MODES
    from startrack.cli.identify import TRACK_ACCEPTANCE_MODES

    assert TRACK_ACCEPTANCE_MODES == ACCEPTANCE_MODES


@pytest.mark.parametrize(
    "argv, match",
    [(["--dt", "0"], "--dt 0 is not allowed"), (["--max-window-px", "1"], "smaller than --window-floor-px")],
)
def test_bad_track_options_are_usage_errors(fast_folder, argv, match, capsys):
    assert main(["identify", str(fast_folder), "--track", *argv]) == 2
    assert match in capsys.readouterr().err


def test_frame_times_from_the_files_else_the_truth_else_none(tmp_path):
    from startrack.cli.identify import frame_times_s

    paths = []
    for k, t in enumerate((5.0, 5.5, 6.25)):
        p = tmp_path / f"frame_{k:04d}.png"
        write_image(p, np.zeros((8, 8), np.uint16))
        p.with_suffix(".json").write_text(json.dumps({"time_s": t}))
        paths.append(p)
    assert frame_times_s(paths) == ([5.0, 5.5, 6.25], "truth JSON time_s")
    paths[2].with_suffix(".json").write_text(json.dumps({"time_s": 5.5}))
    times, why = frame_times_s(paths)
    assert times == [None] * 3 and "do not increase" in why and "frame_0002.png at 5.5 s" in why
    paths[2].with_suffix(".json").unlink()  # one frame without a time: none are used
    assert frame_times_s(paths)[0] == [None] * 3
    fits = pytest.importorskip("astropy.io.fits")
    fpaths = []
    for k, stamp in enumerate(("2025-03-20T12:00:00", "2025-03-20T12:00:00.25", "2025-03-20T12:00:01.5")):
        hdu = fits.PrimaryHDU(np.zeros((8, 8), np.uint16))
        hdu.header["DATE-OBS"] = stamp
        fpaths.append(tmp_path / f"f{k}.fits")
        hdu.writeto(fpaths[-1])
    times, why = frame_times_s(fpaths)
    assert times == pytest.approx([0.0, 0.25, 1.5]) and why.startswith("image times")
