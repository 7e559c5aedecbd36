"""``startrack simulate [SCENE.toml] -o OUT/``: render a scene into a frame folder.

Writes ``frame_NNNN.png`` + ``frame_NNNN.json`` per frame, ``nominal.cameramodel``,
``actual.cameramodel`` and ``scene.toml`` (see startrack.frames). Frame ``i``
draws everything from ``numpy.random.default_rng([seed, i])``: the same seed
gives the same bytes, and ``--frames`` only adds or drops frames at the end.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from startrack.cli import add_viz_options, viz_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="render a scene into a folder of frames",
        description="Render star-tracker frames of a scene (default: the packaged demo scene) into a folder: "
                    "16-bit PNG images, truth JSON, nominal and actual camera models, and the scene.")
    p.add_argument("scene", nargs="?", default="demo",
                   help="scene file, or a packaged scene name (demo, paper/test1 ... paper/test8); default demo")
    p.add_argument("-o", "--output", default="out/simulate", metavar="OUT/",
                   help="output folder (default out/simulate)")
    p.add_argument("--frames", type=int, metavar="N", help="number of frames (default: the scene's [frames] count)")
    p.add_argument("--seed", type=int, metavar="S", help="random seed (default: the scene's [frames] seed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    add_viz_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from startrack.app import viz
    from startrack.frames import remove_stale_frames, write_folder_header, write_frame
    from startrack.render import Renderer
    from startrack.scene import load_scene

    scene = load_scene(args.scene).with_frames(count=args.frames, seed=args.seed)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output {out} exists and is not a folder")
    t0 = time.perf_counter()
    renderer = Renderer(scene)
    write_folder_header(out, scene, renderer.nominal, renderer.actual)
    n = scene.frames.count
    stale = remove_stale_frames(out, keep=n)
    v = viz_from_args(args, f"startrack simulate {scene.name}")
    n_stars, n_spikes = [], []
    try:
        bar = tqdm(range(n), desc=f"simulate {scene.name}", unit="frame", disable=args.quiet or n < 2,
                   file=sys.stderr)
        for i in bar:
            fr = renderer.render_index(i)
            write_frame(out, i, fr.image, fr.truth)
            viz.log_frame(v, i, fr.image, fr.truth)
            n_stars.append(len(fr.truth["stars"]))
            n_spikes.append(len(fr.truth["spikes"]))
    finally:
        v.close()
    dt = time.perf_counter() - t0
    if not args.quiet:
        nom, act = renderer.nominal, renderer.actual
        dx, dy = scene.delta_xy_px
        print(f"scene      {scene.name} ({scene.source})")
        print(f"camera     {nom.width_px}x{nom.height_px} px, nominal f {nom.focal_length_px:.2f} px, "
              f"actual f {act.focal_length_px:.2f} px (δf {scene.delta_f_px:+.2f} px), "
              f"OA offset ({dx:+.2f}, {dy:+.2f}) px, FOV {nom.fov_deg()['horizontal']:.2f} deg")
        print(f"catalogue  {len(renderer.catalog)} stars with Hp <= {scene.render_mag_limit:g} rendered")
        print(f"frames     {n} (seed {scene.frames.seed}), stars per frame {min(n_stars)}..{max(n_stars)} "
              f"(mean {sum(n_stars) / n:.1f}), spikes {sum(n_spikes)} in total")
        if stale:
            print(f"removed    {stale} stale frame files of an earlier run")
        print(f"wrote      {out}/ in {dt:.1f} s" + (f"; recording {v.rrd_path}" if v.rrd_path else ""))
    return 0
