"""``startrack simulate [SCENE.toml] -o OUT/``: render a scene into a frame folder.

Writes ``frame_NNNN.png`` + ``frame_NNNN.json`` per frame, ``nominal.cameramodel``,
``actual.cameramodel`` and ``scene.toml`` (see startrack.frames). Frame ``i``
draws everything from ``numpy.random.default_rng([seed, i])``: the same seed
gives the same bytes.

With ``--attitudes-from DIR`` (a folder of real frames, identify JSON, or a fit-scene report) one frame is rendered per
identified real frame, at its attitude, named with its stem (startrack.app.twin.replay, which does
the work; this module parses and prints).

Data safety: a non-empty output folder is written into only when it holds the
same scene with the same frames (a re-run rewrites the same bytes; for a replay, the same
``--attitudes-from``); any other content (another scene, another frame count or seed, unrelated
files) is refused unless ``--overwrite``, which first removes the old frame files. While
it writes, the folder holds ``.startrack.lock`` (created exclusively) so that two
runs into one folder cannot interleave.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from startrack.cli import CliError, add_viz_options, viz_from_args
from startrack.cli.safety import add_quiet_option, check_outputs, epilog, wrap
from startrack.folders import FolderLock, check_frame_folder


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="render a scene into a folder of frames",
        description=wrap(
            "Render star-tracker frames of a scene (default: the packaged demo scene) into a folder: "
            "16-bit PNG images, truth JSON, nominal and actual camera models, and the scene. "
            "A folder that holds anything else than this scene's frames is refused unless --overwrite."
        ),
        epilog=epilog("it wrote the frames", "another run holds the folder's lock file (.startrack.lock)"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "scene",
        nargs="?",
        default="demo",
        help="scene file, or a packaged scene name (demo, paper/test1 ... paper/test8); default demo. "
        "An existing file of that name wins over the packaged scene",
    )
    p.add_argument(
        "-o", "--output", default="out/simulate", metavar="OUT/", help="output folder (default out/simulate)"
    )
    p.add_argument("--frames", type=int, metavar="N", help="number of frames (default: the scene's [frames] count)")
    p.add_argument("--seed", type=int, metavar="S", help="random seed (default: the scene's [frames] seed)")
    p.add_argument(
        "--attitudes-from",
        metavar="DIR",
        help="render one frame per identified real frame of DIR (identified with the scene's nominal camera), "
        "at its attitude, exposure time and epoch, named with its stem; DIR may also be identify JSON "
        "(a .jsonl/.json file or a folder of .json files, format startrack.identify/1), or the SCENE.fit.json "
        "of startrack fit-scene (each frame at its own attitude, exposure and sky level)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="write into a folder that holds another scene or other frames (its old frame files are removed first)",
    )
    add_quiet_option(p, "no progress bar or summary")
    add_viz_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from startrack.scene import load_scene

    if getattr(args, "attitudes_from", None) is not None:
        return _run_replay(args)
    scene = load_scene(args.scene).with_frames(count=args.frames, seed=args.seed)
    if Path(args.scene).is_dir() and not args.quiet:
        print(
            f"startrack simulate: {args.scene} is a folder, not a scene file: using the packaged scene "
            f"({scene.source})",
            file=sys.stderr,
        )
    out = Path(args.output)
    replaced = check_frame_folder(out, scene.to_toml(), getattr(args, "overwrite", False), "--overwrite")
    if replaced is None:
        from startrack.app.twin.replay import check_replay_folder

        replaced = check_replay_folder(out, None, getattr(args, "overwrite", False))
    _check_recording(args, scene, out)
    v = viz_from_args(args, f"startrack simulate {scene.name}")
    try:
        with FolderLock(out, "startrack simulate"):
            if replaced is not None:
                from startrack.app.twin.replay import remove_replayed

                remove_replayed(out)
            summary = _render(scene, out, v, args.quiet, replaced is not None)
    finally:
        v.close()
    if not args.quiet:
        _print_summary(scene, out, v, summary, replaced)
    return 0


def _check_recording(args, scene, out: Path) -> None:
    """Refuse a ``--rrd`` that is the scene file or a file this run writes (``CliError``)."""
    from startrack.frames import ACTUAL_CAMERA, NOMINAL_CAMERA, SCENE_COPY, frame_stem

    if getattr(args, "rrd", None) is None:
        return
    from startrack.frames import IMAGE_SUFFIX

    written = [out / n for n in (NOMINAL_CAMERA, ACTUAL_CAMERA, SCENE_COPY)]
    suffixes = (IMAGE_SUFFIX[scene.output.file_format], ".json")
    written += [out / f"{frame_stem(i)}{ext}" for i in range(scene.frames.count) for ext in suffixes]
    scene_file = [Path(args.scene)] if Path(args.scene).is_file() else []
    check_outputs({"scene file": scene_file, "file this run writes": written}, {"--rrd": args.rrd})


def _render(scene, out: Path, v, quiet: bool, remove_old: bool) -> dict:
    """Render every frame of ``scene`` into ``out`` (old frames removed first when ``remove_old``)."""
    from tqdm import tqdm

    from startrack.app import viz
    from startrack.frames import remove_stale_frames, scene_fits_cards, write_folder_header, write_frame
    from startrack.render import Renderer

    t0 = time.perf_counter()
    renderer = Renderer(scene)
    n = scene.frames.count
    removed = remove_stale_frames(out, keep=0 if remove_old else n) if out.is_dir() else 0
    write_folder_header(out, scene, renderer.nominal, renderer.actual)
    n_stars, n_spikes = [], []
    bar = tqdm(range(n), desc=f"simulate {scene.name}", unit="frame", disable=quiet or n < 2, file=sys.stderr)
    cards = scene_fits_cards(scene)
    for i in bar:
        fr = renderer.render_index(i)
        write_frame(out, i, fr.stored, fr.truth, output=scene.output, fits_cards=cards)
        viz.log_frame(v, i, fr.image, fr.truth)
        n_stars.append(len(fr.truth["stars"]))
        n_spikes.append(len(fr.truth["spikes"]))
    return {
        "renderer": renderer,
        "n_stars": n_stars,
        "n_spikes": n_spikes,
        "removed": removed,
        "seconds": time.perf_counter() - t0,
    }


def _print_summary(scene, out: Path, v, s: dict, replaced: str | None) -> None:
    nom, act = s["renderer"].nominal, s["renderer"].actual
    n_stars, n = s["n_stars"], scene.frames.count
    dx, dy = scene.delta_xy_px
    print(f"scene      {scene.name} ({scene.source})")
    print(
        f"camera     {nom.width_px}x{nom.height_px} px, nominal f {nom.focal_length_px:.2f} px, "
        f"actual f {act.focal_length_px:.2f} px (δf {scene.delta_f_px:+.2f} px), "
        f"OA offset ({dx:+.2f}, {dy:+.2f}) px, FOV {nom.fov_deg()['horizontal']:.2f} deg"
    )
    print(f"catalogue  {len(s['renderer'].catalog)} stars with Hp <= {scene.render_mag_limit:g} rendered")
    print(
        f"frames     {n} (seed {scene.frames.seed}), stars per frame {min(n_stars)}..{max(n_stars)} "
        f"(mean {sum(n_stars) / n:.1f}), spikes {sum(s['n_spikes'])} in total"
    )
    if replaced:
        print(f"replaced   {s['removed']} frame files of {replaced} (--overwrite)")
    print(f"wrote      {out}/ in {s['seconds']:.1f} s" + (f"; recording {v.rrd_path}" if v.rrd_path else ""))


def _run_replay(args) -> int:
    """``--attitudes-from``: render the scene at the real frames' attitudes (startrack.app.twin.replay)."""
    from startrack.app.twin.replay import (
        attitude_sources,
        check_replay_folder,
        remove_replayed,
        require_identified,
        write_replay,
    )
    from startrack.frames import remove_stale_frames
    from startrack.scene import load_scene

    if args.frames is not None:
        raise CliError("--frames does not apply with --attitudes-from (one frame per identified real frame)")
    scene = load_scene(args.scene).with_frames(seed=args.seed)
    src = Path(args.attitudes_from)
    if not src.exists():
        raise CliError(f"--attitudes-from {src}: no such file or folder")
    out = Path(args.output)
    if out.resolve() == src.resolve():
        raise CliError(f"-o {out} is the --attitudes-from folder: write the simulated frames elsewhere")
    overwrite = getattr(args, "overwrite", False)
    replaced = check_frame_folder(out, scene.to_toml(), overwrite, "--overwrite")
    replaced = replaced or check_replay_folder(out, str(src.resolve()), overwrite)
    try:  # identify first: nothing is written when no frame is identified
        sources, mode = attitude_sources(scene, src, progress=not args.quiet)
        require_identified(sources, src)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    v = viz_from_args(args, f"startrack simulate {scene.name} --attitudes-from {src}")
    t0 = time.perf_counter()
    try:
        with FolderLock(out, "startrack simulate"):
            removed = 0
            if replaced is not None:
                removed = remove_replayed(out) + remove_stale_frames(out, keep=0)
            result = write_replay(
                scene,
                sources,
                mode,
                src,
                out,
                progress=not args.quiet,
                on_frame=(lambda i, img, t: _log_pair(v, out, i, t)) if v.enabled else None,
            )
    finally:
        v.close()
    if not args.quiet:
        _print_replay(scene, out, result, removed if replaced else None, time.perf_counter() - t0)
    return 0


def _log_pair(v, out: Path, index: int, truth: dict) -> None:
    """rerun: the real frame beside its twin (``frames/real``, ``frames/twin``), both as startrack reads them."""
    from startrack.app import viz
    from startrack.imageio import read_image

    def read(path):
        try:
            return read_image(path)
        except (OSError, ValueError):
            return None

    real = read(truth.get("source_image", ""))
    viz.log_replay_pair(v, index, real, read(out / truth["image"]), truth)


def _print_replay(scene, out: Path, result, removed: int | None, seconds: float) -> None:
    n, k = len(result.frames), len(result.skipped)
    print(f"scene      {scene.name} ({scene.source})")
    how = {"images": "identified with the scene's nominal camera", "fit-json": "from the fit-scene report"}.get(
        result.mode, "from identify JSON"
    )
    print(f"attitudes  {result.attitudes_from} ({how}): {n} of {n + k} frames")
    for s in result.skipped:
        print(f"skipped    {s.image}: {s.reason}")
    for f in result.frames:
        exposure, sky = f.truth["exposure_s"], f.truth.get("sky_e_per_s")
        sky_text = "" if sky is None else f", sky {sky:.4g} e/s"
        print(
            f"frame      {f.image_path.name} <- {f.source.image}: {f.n_stars} stars, exposure {exposure:g} s{sky_text}"
        )
    if removed is not None:
        print(f"replaced   {removed} frame files (--overwrite)")
    print(f"wrote      {out}/ in {seconds:.1f} s (listing {out / 'replay.json'})")
