"""``startrack identify``: inputs, exit status, --jsonl, the output format and its schema, --plot, data safety."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _helpers import first_difference

from startrack.cli import main

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "docs" / "schema"
OPTS = ["--mag-limit", "5.1", "--sigma-arcsec", "10"]


# ---- a small validator for the subset of JSON Schema the schemas use ---------------------------------
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _is_type(value, name: str) -> bool:
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[name])


def validate(value, schema: dict, where: str = "$") -> None:
    """Raise AssertionError naming the path of the first value that breaks ``schema``
    (type, const, enum, required, properties, additionalProperties, items, minItems, maxItems)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        assert any(_is_type(value, t) for t in types), f"{where}: {value!r} is not of type {types}"
    if "const" in schema:
        assert value == schema["const"], f"{where}: {value!r} != {schema['const']!r}"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        _validate_object(value, schema, where)
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0), f"{where}: too few items"
        assert len(value) <= schema.get("maxItems", len(value)), f"{where}: too many items"
        for i, item in enumerate(value):
            if "items" in schema:
                validate(item, schema["items"], f"{where}[{i}]")


def _validate_object(value: dict, schema: dict, where: str) -> None:
    props = schema.get("properties", {})
    for key in schema.get("required", []):
        assert key in value, f"{where}: missing {key!r}"
    extra = schema.get("additionalProperties", True)
    for key, item in value.items():
        if key in props:
            validate(item, props[key], f"{where}.{key}")
        elif extra is False:
            raise AssertionError(f"{where}: {key!r} is not in the schema")
        elif isinstance(extra, dict):
            validate(item, extra, f"{where}.{key}")


def _schema(name: str) -> dict:
    return json.loads((SCHEMA_DIR / f"{name}.json").read_text())


def _strict_json(text: str):
    """JSON that refuses NaN / Infinity (what a strict reader does)."""

    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_validator_rejects_what_it_should():
    s = {
        "type": "object",
        "required": ["a"],
        "additionalProperties": False,
        "properties": {"a": {"type": ["integer", "null"]}},
    }
    validate({"a": None}, s)
    for bad in ({}, {"a": 1.5}, {"a": 1, "b": 2}, {"a": True}):
        with pytest.raises(AssertionError):
            validate(bad, s)


def test_every_schema_field_has_a_description():
    def walk(s, where):
        for key, sub in s.get("properties", {}).items():
            assert sub.get("description"), f"{where}.{key} has no description"
            walk(sub, f"{where}.{key}")
        if isinstance(s.get("items"), dict):
            walk(s["items"], where + "[]")

    for name in ("identify-1", "centroid-1"):
        walk(_schema(name), name)


# ---- data -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """Two simulated frames of the paper's Test 1 (with truth and nominal.cameramodel)."""
    out = tmp_path_factory.mktemp("ident") / "sim"
    assert main(["simulate", "paper/test1", "-o", str(out), "--frames", "2", "--seed", "5", "--quiet"]) == 0
    return out


def _frames(sim):
    return sorted(str(p) for p in sim.glob("frame_*.png"))


def _identify(capsys, *argv):
    capsys.readouterr()
    rc = main(["identify", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# ---- inputs, quiet, output format -------------------------------------------------------------------
def test_files_folders_and_globs_alike_and_the_output_format(sim, capsys):
    from startrack import __version__
    from startrack.app.solver import SolverConfig

    frames = _frames(sim)
    rc, out, err = _identify(capsys, str(sim), "--json", "--quiet", *OPTS)
    assert rc == 0 and err == ""  # --quiet: nothing on stderr
    data = _strict_json(out)
    assert [d["image"] for d in data] == frames
    rc2, out2, _ = _identify(capsys, str(sim / "frame_*.png"), "--json", "--quiet", *OPTS)  # unexpanded glob
    assert rc2 == 0 and [d["image"] for d in _strict_json(out2)] == frames
    schema = _schema("identify-1")
    config = json.loads(json.dumps(dataclasses.asdict(SolverConfig(mag_limit=5.1, sigma_arcsec=10.0))))
    for d in data:
        validate(d, schema)
        assert d["format"] == "startrack.identify/1" and d["startrack_version"] == __version__
        assert d["config"] == config
        assert d["camera"]["lensmodel"] == "LENSMODEL_PINHOLE" and d["camera"]["distortion"] == []
        truth = json.loads(Path(d["image"]).with_suffix(".json").read_text())
        dra = (d["attitude"]["center_ra_deg"] - truth["ra_deg"] + 180) % 360 - 180
        assert abs(dra) * np.cos(np.radians(truth["dec_deg"])) < 0.01
        assert abs(d["attitude"]["center_dec_deg"] - truth["dec_deg"]) < 0.01


def test_progress_bar_on_stderr_for_several_frames_unless_quiet(sim, capsys):
    rc, out, err = _identify(capsys, *_frames(sim), "--json", *OPTS)
    assert rc == 0 and "/2 [" in err  # tqdm on stderr
    assert len(_strict_json(out)) == 2


def test_jsonl_one_object_per_line_equal_to_json(sim, capsys):
    _, out, _ = _identify(capsys, *_frames(sim), "--json", "--quiet", *OPTS)
    listed = _strict_json(out)
    rc, out, err = _identify(capsys, *_frames(sim), "--jsonl", "--quiet", *OPTS)
    lines = out.splitlines()
    assert rc == 0 and err == "" and len(lines) == 2
    streamed = [_strict_json(line) for line in lines]
    for a, b in zip(listed, streamed):
        assert a["image"] == b["image"] and a["status"] == b["status"] == "identified"
        assert [(s["x"], s["y"]) for s in a["stars"]] == [(s["x"], s["y"]) for s in b["stars"]]
        assert np.allclose(a["attitude"]["R_cam_icrs"], b["attitude"]["R_cam_icrs"], atol=1e-6)
    with pytest.raises(SystemExit) as exc:
        main(["identify", *_frames(sim), "--json", "--jsonl"])
    assert exc.value.code == 2


def test_text_prints_the_image_centre_and_the_optical_axis_separately():
    from startrack.cli.identify import summary_line

    d = {
        "status": "identified",
        "image": "f.png",
        "n_identified": 5,
        "stars": [{}] * 6,
        "method": "pyramid",
        "attitude": {"center_ra_deg": 10.25, "center_dec_deg": -5.5, "ra_deg": 10.5, "dec_deg": -5.25, "roll_deg": 3.0},
        "residual_rms_arcsec": 1.0,
        "timings_ms": {"total": 2.0},
    }
    line = summary_line(d)
    assert "centre RA 10.2500 Dec -5.5000" in line and "optical axis RA 10.5000 Dec -5.2500" in line


# ---- exit status ------------------------------------------------------------------------------------
def test_exit_status_0_3_1_2(sim, tmp_path, capsys):
    frames = _frames(sim)
    cam = str(sim / "nominal.cameramodel")
    noise = tmp_path / "noise.npy"
    np.save(noise, np.random.default_rng(1).normal(1000, 10, (1024, 1024)).clip(0).astype(np.uint16))
    rc, out, _ = _identify(capsys, frames[0], str(noise), "--camera", cam, "--json", "--quiet", *OPTS)
    assert rc == 3  # one identified, one not: both reported
    assert [d["status"] for d in _strict_json(out)] == ["identified", "failed"]
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")
    rc, out, err = _identify(capsys, str(broken), frames[0], "--camera", cam, "--json", "--quiet", *OPTS)
    assert rc == 1 and "broken.png" in err  # reported, and the other image still processed
    assert [d["image"] for d in _strict_json(out)] == [frames[0]]
    rc, _, err = _identify(capsys, str(tmp_path / "nothing*.png"), "--camera", cam)
    assert rc == 2 and "matches" in err
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["identify", "--help"])
    assert exc.value.code == 0
    help_text = capsys.readouterr().out
    assert "exit status" in help_text and "3  some inputs were not identified" in help_text


def test_a_folder_read_ahead_gives_what_frames_one_by_one_give(sim, tmp_path, capsys):
    """Several images are read one ahead in a thread (startrack.app.prefetch): the same answers, in
    order, and a broken file between two good ones still reported at its place."""
    frames = _frames(sim)
    cam = str(sim / "nominal.cameramodel")
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"not a png")

    def without_timings(d):
        return {k: v for k, v in d.items() if k != "timings_ms"}

    alone = []
    for f in frames:
        rc, out, _ = _identify(capsys, f, "--camera", cam, "--json", "--quiet", *OPTS)
        assert rc == 0
        alone += [without_timings(d) for d in _strict_json(out)]
    rc, out, err = _identify(capsys, frames[0], str(broken), frames[1], "--camera", cam, "--json", "--quiet", *OPTS)
    assert rc == 1 and "broken.png" in err and len(err.strip().splitlines()) == 1
    together = _strict_json(out)
    # the same stars and answers; floats to 1e-9 (numpy's SIMD sums differ in the last bit with the arrays'
    # memory alignment, which differs between calls; _helpers.first_difference): it failed once in a full run
    assert first_difference([without_timings(d) for d in together], alone, rel=1e-9) is None
    assert all(d["timings_ms"]["read"] > 0 for d in together)  # the read is timed in the thread that did it


def test_a_folder_without_images_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("x")
    rc, _, err = _identify(capsys, str(tmp_path), "--camera", "c.cameramodel")
    assert rc == 2 and "no image files" in err


# ---- centroid lists ----------------------------------------------------------------------------------
def test_centroid_far_outside_the_imager_is_a_clear_per_frame_error(sim, tmp_path, capsys):
    cam = str(sim / "nominal.cameramodel")
    _, out, _ = _identify(capsys, _frames(sim)[0], "--json", "--quiet", *OPTS)
    stars = [{"x": s["x"], "y": s["y"], "flux": s["flux"]} for s in _strict_json(out)[0]["stars"]]
    good, far = tmp_path / "good.json", tmp_path / "far.json"
    good.write_text(json.dumps(stars))
    far.write_text(json.dumps(stars + [{"x": 1e300, "y": 3.0, "flux": 1.0}]))
    rc, out, err = _identify(
        capsys, "--centroids", str(far), "--centroids", str(good), "--camera", cam, "--json", "--quiet", *OPTS
    )
    assert rc == 1 and "far.json" in err and "1e+300" in err and "Traceback" not in err
    data = _strict_json(out)
    assert [d["image"] for d in data] == [str(good)] and data[0]["status"] == "identified"
    # a file of two frames, one with the bad centroid: the other frame is still identified
    two = tmp_path / "two.json"
    two.write_text(
        json.dumps([{"image": "bad", "stars": stars + [{"x": -1e300, "y": 0.0}]}, {"image": "good", "stars": stars}])
    )
    rc, out, err = _identify(capsys, "--centroids", str(two), "--camera", cam, "--json", "--quiet", *OPTS)
    assert rc == 1 and "bad: centroid" in err
    assert [(d["image"], d["status"]) for d in _strict_json(out)] == [("good", "identified")]


@pytest.mark.parametrize(
    "text, expected",
    [
        ('[[{"x": 1, "y": 2}], {"x": 1, "y": 2}]', "every centroid"),
        ("[" * 100000 + "]" * 100000, "nested too deeply"),
        ('[{"stars": []}, [1]]', "every frame"),
    ],
)
def test_mixed_or_deeply_nested_centroid_json_is_a_clear_error(sim, tmp_path, capsys, text, expected):
    bad = tmp_path / "bad.json"
    bad.write_text(text)
    rc, _, err = _identify(capsys, "--centroids", str(bad), "--camera", str(sim / "nominal.cameramodel"))
    assert rc == 1 and expected in err and "Traceback" not in err


# ---- outputs ----------------------------------------------------------------------------------------
def test_same_stem_in_two_folders_gives_two_wcs_files(sim, tmp_path, capsys):
    pytest.importorskip("astropy")
    frames = _frames(sim)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a, b = tmp_path / "a" / "frame_0000.png", tmp_path / "b" / "frame_0000.png"
    shutil.copy(frames[0], a)
    shutil.copy(frames[1], b)  # a different frame under the same name
    out = tmp_path / "out"
    out.mkdir()
    rc, _, err = _identify(
        capsys, str(a), str(b), "--camera", str(sim / "nominal.cameramodel"), "--wcs", str(out), "--json", *OPTS
    )
    assert rc == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == ["b_frame_0000.wcs", "frame_0000.wcs"]
    from startrack.wcs import read_wcs

    centres = [read_wcs(out / n).wcs.crval for n in ("frame_0000.wcs", "b_frame_0000.wcs")]
    assert np.degrees(np.arccos(np.clip(np.dot(_unit(*centres[0]), _unit(*centres[1])), -1, 1))) > 1.0
    assert "b_frame_0000.wcs" in err


def _unit(ra_deg, dec_deg):
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    return np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def test_non_ascii_image_name_does_not_abort_the_run(sim, tmp_path, capsys):
    pytest.importorskip("astropy")
    img = tmp_path / "étoile_ü.png"
    shutil.copy(_frames(sim)[0], img)
    rc, out, err = _identify(
        capsys,
        str(img),
        "--camera",
        str(sim / "nominal.cameramodel"),
        "--wcs",
        str(tmp_path / "w") + "/",
        "--json",
        *OPTS,
    )
    assert rc == 0, err
    assert _strict_json(out)[0]["image"] == str(img)
    assert (tmp_path / "w" / "étoile_ü.wcs").is_file()


def test_unwritable_wcs_folder_is_refused_before_starting(sim, tmp_path, capsys, monkeypatch):
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = os.access
    # as root every folder is writable: pretend this one is not
    monkeypatch.setattr(os, "access", lambda path, mode, **kw: Path(path) != ro and real_access(path, mode, **kw))
    rc, out, err = _identify(capsys, _frames(sim)[0], "--wcs", str(ro), "--json", *OPTS)
    assert rc == 1 and out == "" and "not writable" in err and str(ro) in err
    assert len(err.strip().splitlines()) == 1


def test_a_failed_per_frame_write_is_reported_and_the_run_goes_on(sim, tmp_path, capsys, monkeypatch):
    pytest.importorskip("astropy")
    import startrack.cli.identify as cli

    real = cli._write_wcs

    def flaky(out, res):
        if "0000" in out.name:
            raise OSError(28, "No space left on device", str(out))
        real(out, res)

    monkeypatch.setattr(cli, "_write_wcs", flaky)
    rc, out, err = _identify(capsys, *_frames(sim), "--wcs", str(tmp_path) + "/", "--json", "--quiet", *OPTS)
    assert rc == 1 and "No space left on device" in err and "frame_0000" in err
    assert len(_strict_json(out)) == 2 and (tmp_path / "frame_0001.wcs").is_file()


def test_an_output_that_is_an_input_is_refused(sim, capsys):
    frame = _frames(sim)[0]
    before = Path(frame).read_bytes()
    for opt in ("--rrd", "--wcs", "--plot"):
        rc, _, err = _identify(capsys, frame, opt, frame, *OPTS)
        assert rc == 2 and "overwrite an input" in err
    assert Path(frame).read_bytes() == before


def test_os_errors_give_one_line_and_a_closed_pipe_is_quiet(monkeypatch, capsys, tmp_path):
    import startrack.cli.identify as cli

    for exc, code in (
        (IsADirectoryError(21, "Is a directory", "out.json"), 1),
        (PermissionError(13, "Permission denied", "/ro/x"), 1),
        (BrokenPipeError(32, "Broken pipe"), 141),
    ):

        def boom(args, exc=exc):
            raise exc

        monkeypatch.setattr(cli, "run", boom)
        capsys.readouterr()
        assert main(["identify", "x.png"]) == code
        err = capsys.readouterr().err
        if code == 141:
            assert err == ""
        else:
            assert len(err.strip().splitlines()) == 1 and exc.filename in err


# ---- --plot -----------------------------------------------------------------------------------------
def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plot_png_of_an_image_and_of_a_centroid_list(sim, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    frame = _frames(sim)[0]
    rc, _, _ = _identify(capsys, frame, "--plot", str(tmp_path / "p.png"), "--quiet", *OPTS)
    w, h = _png_size(tmp_path / "p.png")
    assert rc == 0 and abs(w / h - 1.0) < 0.01  # the 1024 x 1024 image
    # a 1280 x 800 camera and a centroid list (no image): the plot keeps the imager's aspect
    from startrack.camera import Camera

    cam = tmp_path / "wide.cameramodel"
    Camera.pinhole(2000.0, 1280, 800).write(cam)
    rng = np.random.default_rng(2)
    cl = tmp_path / "c.json"
    cl.write_text(json.dumps([{"x": float(x), "y": float(y)} for x, y in rng.uniform(0, 800, (8, 2))]))
    rc, _, _ = _identify(
        capsys, "--centroids", str(cl), "--camera", str(cam), "--plot", str(tmp_path / "q.png"), "--quiet"
    )
    w, h = _png_size(tmp_path / "q.png")
    assert rc == 3 and abs(w / h - 1280 / 800) < 0.01
    # several frames: FILE_<stem>.png
    rc, _, _ = _identify(capsys, *_frames(sim), "--plot", str(tmp_path / "m.png"), "--quiet", *OPTS)
    assert rc == 0 and sorted(p.name for p in tmp_path.glob("m_*.png")) == ["m_frame_0000.png", "m_frame_0001.png"]


# ---- centroid output against its schema -------------------------------------------------------------
def test_centroid_json_validates_and_an_all_nan_image_gives_null(sim, tmp_path, capsys):
    nan = tmp_path / "nan.npy"
    np.save(nan, np.full((64, 64), np.nan))
    capsys.readouterr()
    rc = main(["centroid", _frames(sim)[0], str(nan), "--json", "--quiet"])
    out = capsys.readouterr().out
    data = _strict_json(out)
    schema = _schema("centroid-1")
    for d in data:
        validate(d, schema)
    assert rc == 0 and len(data) == 2
    assert data[1]["background"] is None and data[1]["noise"] is None  # all-NaN: null, not NaN
    assert data[0]["format"] == "startrack.centroid/1" and data[0]["config"]["k_sigma"] == 5.0
    assert len(data[0]["stars"]) > 5


def test_identify_and_calibrate_take_the_centroid_options(tmp_path, capsys):
    """--k-sigma and friends reach the centroider from identify and calibrate; bad values are usage errors."""
    import json

    from startrack.cli import main

    sim = tmp_path / "sim"
    assert main(["simulate", "paper/test1", "-o", str(sim), "--frames", "1", "--seed", "3", "--quiet"]) == 0
    frame = str(sim / "frame_0000.png")
    capsys.readouterr()
    main(["identify", frame, "--json", "--quiet"])
    n_default = len(json.loads(capsys.readouterr().out)[0]["stars"])
    main(["identify", frame, "--json", "--quiet", "--k-sigma", "200"])
    n_strict = len(json.loads(capsys.readouterr().out)[0]["stars"])
    assert 0 < n_strict < n_default
    assert main(["identify", frame, "--k-sigma", "0"]) == 2
    assert main(["calibrate", str(sim), "--min-area", "0", "-o", str(tmp_path / "c.cameramodel")]) == 2
