"""The output-folder safety of startrack.folders, shared by ``startrack simulate`` and ``startrack.simulate``:
two runs into one folder never interleave, and a folder of another scene is replaced only when asked."""

import threading

import pytest

import startrack
from startrack import frames as frames_mod
from startrack.cli import main
from startrack.folders import LOCK_NAME, FolderLock, FolderRefused, check_frame_folder


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_concurrent_simulate_calls_into_one_folder_do_not_interleave(tmp_path, monkeypatch, capsys):
    """The first call is held inside its first frame write; the second (API and CLI) is refused meanwhile."""
    out = tmp_path / "frames"
    entered, release = threading.Event(), threading.Event()
    real_write = frames_mod.write_frame

    def held_write(folder, i, image, truth, **options):
        if threading.current_thread().name == "first":
            entered.set()
            assert release.wait(60), "the test never released the first run"
        return real_write(folder, i, image, truth, **options)

    monkeypatch.setattr(frames_mod, "write_frame", held_write)
    result = {}

    def first():
        try:
            result["sim"] = startrack.simulate("demo", output=out, frames=2, seed=3)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            result["error"] = exc

    t = threading.Thread(target=first, name="first")
    t.start()
    try:
        assert entered.wait(120), result.get("error")
        assert (out / LOCK_NAME).is_file()
        before = _names(out)
        with pytest.raises(FileExistsError, match="being written by another startrack run") as exc:
            startrack.simulate("demo", output=out, frames=2, seed=3)
        assert str(out / LOCK_NAME) in str(exc.value)
        with pytest.raises(FileExistsError, match="another startrack run"):  # another scene: the same answer
            startrack.simulate("paper/test1", output=out, frames=1, overwrite=True)
        rc = main(["simulate", "demo", "-o", str(out), "--frames", "2", "--seed", "3", "--quiet"])
        err = capsys.readouterr().err
        assert rc == 1 and "being written by another startrack run" in err and "Traceback" not in err
        assert _names(out) == before  # the refused runs wrote nothing
    finally:
        release.set()
        t.join(120)
    assert "error" not in result, result.get("error")
    sim = result["sim"]
    assert len(sim.image_paths) == 2 and not (out / LOCK_NAME).exists()
    assert _names(out) == sorted(
        ["actual.cameramodel", "nominal.cameramodel", "scene.toml"]
        + [f"frame_000{i}.{ext}" for i in range(2) for ext in ("json", "png")]
    )


def test_api_refuses_a_folder_of_another_scene_unless_overwrite(tmp_path):
    out = tmp_path / "frames"
    first = startrack.simulate("demo", output=out, frames=2, seed=1)
    png0 = (out / "frame_0000.png").read_bytes()
    again = startrack.simulate("demo", output=out, frames=2, seed=1)  # the same scene: rewritten, same bytes
    assert (out / "frame_0000.png").read_bytes() == png0 and len(again) == len(first) == 2
    for other in (dict(frames=1, seed=1), dict(frames=2, seed=2)):
        with pytest.raises(FolderRefused, match="holds another scene.*give overwrite=True"):
            startrack.simulate("demo", output=out, **other)
    assert (out / "frame_0000.png").read_bytes() == png0 and (out / "frame_0001.png").is_file()
    replaced = startrack.simulate("demo", output=out, frames=1, seed=2, overwrite=True)
    assert replaced.image_paths == [out / "frame_0000.png"]
    assert not (out / "frame_0001.png").exists() and not (out / "frame_0001.json").exists()  # none left mixed in
    assert (out / "frame_0000.png").read_bytes() != png0
    assert not (out / LOCK_NAME).exists()


def test_api_refuses_unrelated_files_and_a_file(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FolderRefused, match="1 files that are not a startrack frame folder"):
        startrack.simulate("demo", output=tmp_path, frames=1)
    assert _names(tmp_path) == ["notes.txt"]
    with pytest.raises(FolderRefused, match="is not a folder"):
        startrack.simulate("demo", output=tmp_path / "notes.txt", frames=1)
    assert isinstance(FolderRefused("x"), ValueError)  # the CLI's usage error (exit 2)


def test_check_frame_folder_and_stale_lock(tmp_path):
    toml = startrack.load_scene("demo").to_toml()
    assert check_frame_folder(tmp_path / "new", toml, False) is None
    assert check_frame_folder(tmp_path, toml, False) is None  # empty
    (tmp_path / "scene.toml").write_text("# copied from elsewhere\n" + toml)
    assert check_frame_folder(tmp_path, toml, False) is None  # comments aside, the same scene
    (tmp_path / "scene.toml").write_text(toml.replace("[frames]", "[frames]\n# x", 1) + "\n[extra]\n")
    with pytest.raises(FolderRefused, match="--overwrite"):
        check_frame_folder(tmp_path, toml, False, "--overwrite")
    assert "another scene" in check_frame_folder(tmp_path, toml, True)
    (tmp_path / LOCK_NAME).write_text("999999999 startrack simulate\n")  # no such process
    with pytest.raises(FileExistsError, match="stale lock file"):
        check_frame_folder(tmp_path, toml, True)
    with pytest.raises(FileExistsError, match="stale lock file"):
        FolderLock(tmp_path).__enter__()
