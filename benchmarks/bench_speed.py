"""Speed: startrack beside tetra3rs and cedar-solve, stage by stage, on the same frames, in one run (issue 13).

Frame sets: (a) a drifted simulated folder (the paper's camera, ``scenes/paper/test7.toml``: +2 % focal
length, optical axis moved (10.24, −10.24) px; stars drawn to Hp ≤ 6; identified with the nominal
camera), (b) a nominal simulated folder (``paper/test1``), (c) the real sets under
``$STARTRACK_REAL_DATA`` (default ``../shared/real``), each skipped when absent.

Per set, median per frame of each stage, in this process, one warm-up frame per tool first:

* read: startrack's ``read_image`` beside ``cv2.imread`` (what the tetra3rs script reads with);
* centroid: startrack's ``extract_centroids`` (``timings_ms["centroid"]`` of the solver) beside
  tetra3rs's ``extract_centroids`` (one thread) and cedar-solve's own extraction (``T_extract``);
* identify: everything after centroiding (``timings_ms["identify"]``) beside the peers' solve from
  their own centroids (tetra3rs ``solve_from_centroids``, cedar-solve ``T_solve``), and tetra3rs on
  startrack's centroids (the same input);

then whole processes (start-up included, caches warm): ``startrack identify FRAMES --json`` beside a
tetra3rs script doing the same work (read, extract, solve every frame), on the folder and on one
frame, with each child's peak resident memory (GNU ``time``'s maximum RSS; MB = 10⁶ bytes); and the
database set-up of the paper camera (beside tetra3rs's) and of each real set's nominal camera in a child
process, cold (``STARTRACK_CACHE_DIR`` a fresh folder: the catalogue parsed, the databases built) and
warm (the same folder again: loaded), each the median of three, each after ``sync`` (the files the runs
before it wrote already on disk, the cold runs' folders before it removed: a run pays for writing its own
database, not another's). Every tool sees the same pixels (colour files: the mean of the channels).
Identification counts sit beside the times so that speed is compared at equal work. OpenCV and tetra3rs
run on one thread in this process, whose allocator keeps freed buffers mapped (:func:`steady_allocator`:
every tool warm); the child processes run with their defaults (all cores).

Usage: .venv/bin/python benchmarks/run.py speed
       .venv/bin/python benchmarks/bench_speed.py [--quick] [--data DIR] [--sets drifted nominal esa_tetra3 ...]
                                                  [--jit] [--markdown docs/performance.md]
"""

import argparse
import datetime
import importlib.util
import io
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
#: the paper camera's scenes and the magnitude the issue's frames show stars to
DRIFTED_SCENE, NOMINAL_SCENE, RENDER_MAG_LIMIT = "paper/test7", "paper/test1", 6.0
#: frames per simulated set: (full run, --quick)
FRAMES = {"drifted": (60, 10), "nominal": (20, 5)}
#: real frames per set in --quick (a full run takes them all)
QUICK_REAL_FRAMES = 2
#: real sets: folder under the data directory, file pattern, ``startrack camera`` arguments of the nominal camera
REAL_SETS = {
    "esa_tetra3": ("esa_tetra3", "*.tiff", ["--focal-mm", "35", "--pixel-um", "6.9", "--size", "1024x768"]),
    "science_cam": (
        "openstartracker/science_cam_0.1s_gain40",
        "*.png",
        ["--pixscale-arcsec", "15.71", "--size", "1392x1040"],
    ),
    "feb16": ("openstartracker/feb16", "*.png", ["--pixscale-arcsec", "34.3", "--size", "1392x1040"]),
    "granasat_dmk": ("granasat_dmk", "*.jpg", ["--fov-deg", "27.5", "--size", "1280x960"]),
}
#: GNU time, for the peak memory of a child process (see :func:`run_child`)
GNU_TIME = "/usr/bin/time" if Path("/usr/bin/time").is_file() else None
#: environment variables that change how the libraries thread or tune; the page lists those set
THREAD_ENV = (
    "OPENBLAS_CORETYPE",
    "OPENBLAS_L2_SIZE",
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "RAYON_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)


def _bench_real():
    """benchmarks/bench_real.py as a module: the peers' settings on real frames come from there (one source)."""
    spec = importlib.util.spec_from_file_location("_bench_real", ROOT / "benchmarks" / "bench_real.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---- targets, rows and their verdicts -------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """A goal of the issue for one row.

    Attributes
    ----------
    against : str
        ``"tetra3rs"`` or ``"cedar"``: the goal bounds the ratio startrack / that peer;
        ``"value"``: it bounds startrack's own value (in the row's unit).
    goal : float
        The value to reach (ratio or value, ≤).
    floor : float or None
        The weaker bound the issue accepts ("at least"), or None.
    """

    against: str
    goal: float
    floor: float | None = None

    def __post_init__(self):
        if self.against not in ("tetra3rs", "cedar", "value"):
            raise ValueError(f"Target.against must be 'tetra3rs', 'cedar' or 'value', got {self.against!r}")
        if not self.goal > 0 or (self.floor is not None and not self.floor >= self.goal):
            raise ValueError(f"Target needs goal > 0 and floor >= goal (or None), got {self.goal}, {self.floor}")

    def text(self, unit: str) -> str:
        """The goal as the page states it, e.g. ``≤ 1.0× tetra3rs (at least ≤ 1.5×)`` or ``≤ 200 MB``."""
        if self.against == "value":
            s = f"≤ {self.goal:g} {unit}"
            return s + (f" (at least ≤ {self.floor:g} {unit})" if self.floor is not None else "")
        peer = "tetra3rs" if self.against == "tetra3rs" else "cedar-solve"
        s = f"≤ {self.goal:g}× {peer}"
        return s + (f" (at least ≤ {self.floor:g}×)" if self.floor is not None else "")


@dataclass
class Row:
    """One measured quantity of one frame set: startrack's value beside the peers'.

    Times are in ms, memory in MB, counts in frames or stars (``unit``). NaN: not measured.
    ``work`` is startrack's identified-star count over the peer's on the same frames, when known.
    """

    group: str
    quantity: str
    ours: float
    tetra3rs: float = math.nan
    cedar: float = math.nan
    unit: str = "ms"
    target: Target | None = None
    work: str = ""
    note: str = ""


def ratio(ours: float, theirs: float) -> float:
    """``ours / theirs``; NaN when either is missing (NaN/None) or ``theirs`` is not > 0."""
    if ours is None or theirs is None or not (math.isfinite(ours) and math.isfinite(theirs)) or theirs <= 0:
        return math.nan
    return float(ours) / float(theirs)


def measured(row: Row) -> float:
    """The number a row's target bounds: startrack / peer for a ratio target, startrack's value otherwise."""
    if row.target is None:
        return math.nan
    if row.target.against == "value":
        return float(row.ours)
    return ratio(row.ours, row.tetra3rs if row.target.against == "tetra3rs" else row.cedar)


def verdict(row: Row) -> str:
    """``"met"``, ``"at least"`` (within the weaker bound only), ``"missed"``, ``"–"`` (no target or no value)."""
    x = measured(row)
    if row.target is None or not math.isfinite(x):
        return "–"
    if x <= row.target.goal:
        return "met"
    if row.target.floor is not None and x <= row.target.floor:
        return "at least"
    return "missed"


def median(values) -> float:
    """Median of the finite values (NaN when there are none)."""
    v = np.asarray([x for x in values if x is not None], float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def _cell(x: float, unit: str = "ms") -> str:
    if x is None or not math.isfinite(x):
        return "–"
    if unit in ("frames", "stars"):
        return f"{x:.0f}"
    return f"{x:.0f}" if abs(x) >= 100 else f"{x:.3g}"


def _ratio_cell(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.2f}×"


COLUMNS = (
    "set",
    "quantity",
    "unit",
    "startrack",
    "tetra3rs",
    "ratio",
    "cedar-solve",
    "ratio",
    "stars ours/theirs",
    "target",
    "verdict",
)


def row_cells(row: Row) -> list[str]:
    """The cells of one row, in :data:`COLUMNS` order."""
    return [
        row.group,
        row.quantity + (f" ({row.note})" if row.note else ""),
        row.unit,
        _cell(row.ours, row.unit),
        _cell(row.tetra3rs, row.unit),
        _ratio_cell(ratio(row.ours, row.tetra3rs)),
        _cell(row.cedar, row.unit),
        _ratio_cell(ratio(row.ours, row.cedar)),
        row.work or "–",
        row.target.text(row.unit) if row.target else "",
        verdict(row) if row.target else "",
    ]


def text_table(rows: list[Row]) -> str:
    """The rows as an aligned plain-text table (what the benchmark prints)."""
    cells = [list(COLUMNS)] + [row_cells(r) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(COLUMNS))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(COLUMNS))).rstrip() for c in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(rows: list[Row]) -> list[str]:
    """The rows as a markdown table (lines)."""
    out = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    out += ["| " + " | ".join(c.replace("|", "/") for c in row_cells(r)) + " |" for r in rows]
    return out


def target_summary(rows: list[Row]) -> list[str]:
    """One markdown line per row with a target: the goal beside the measured ratio or value and the verdict."""
    out = []
    for r in rows:
        if r.target is None:
            continue
        x = measured(r)
        shown = _ratio_cell(x) if r.target.against != "value" else f"{_cell(x, r.unit)} {r.unit}"
        out.append(f"- {r.group}, {r.quantity}: target {r.target.text(r.unit)}; measured {shown} → **{verdict(r)}**")
    return out


# ---- frame sets ----------------------------------------------------------------------------------
@dataclass
class FrameSet:
    """Frames with the nominal camera every tool is given."""

    name: str
    images: list
    camera_path: Path
    fov_deg: float
    width_px: int
    height_px: int
    tetra3rs_fov_deg: tuple
    cedar_kwargs: dict = field(default_factory=dict)
    kind: str = "real"  # "drifted", "nominal" or "real"


def _frame_set(name, images, cam_path, tetra3rs_fov, kind, cedar_kwargs=None) -> FrameSet:
    from startrack.camera import Camera

    cam = Camera.read(cam_path)
    return FrameSet(
        name,
        list(images),
        Path(cam_path),
        cam.fov_deg()["horizontal"],
        cam.width_px,
        cam.height_px,
        tuple(tetra3rs_fov),
        dict(cedar_kwargs or {}),
        kind,
    )


def simulate_set(kind: str, n_frames: int, folder: Path) -> FrameSet:
    """Render ``n_frames`` of the drifted (test 7) or nominal (test 1) paper scene, stars to Hp ≤ 6, seed 1."""
    from startrack.app.peers import TETRA3RS_DB_OPTIONS
    from startrack.frames import list_frames, write_folder_header, write_frame
    from startrack.render import Renderer
    from startrack.scene import load_scene

    scene = load_scene(DRIFTED_SCENE if kind == "drifted" else NOMINAL_SCENE)
    scene = scene.with_section("catalog", render_mag_limit=RENDER_MAG_LIMIT).with_frames(count=n_frames, seed=1)
    renderer = Renderer(scene)
    write_folder_header(folder, scene, renderer.nominal, renderer.actual)
    for i in range(n_frames):
        fr = renderer.render_index(i)
        write_frame(folder, i, fr.image, fr.truth)
    fov = (TETRA3RS_DB_OPTIONS["min_fov_deg"], TETRA3RS_DB_OPTIONS["max_fov_deg"])
    return _frame_set(kind, list_frames(folder), folder / "nominal.cameramodel", fov, kind)


def nominal_camera(cam_args, path: Path) -> Path:
    """``startrack camera ARGS -o path`` (in this process)."""
    from startrack.cli import main as cli

    with redirect_stdout(io.StringIO()):
        rc = cli(["camera", *cam_args, "-o", str(path)])
    if rc != 0:
        raise RuntimeError(f"startrack camera {' '.join(cam_args)} failed (exit {rc})")
    return path


def real_sets(data: Path | None, names, tmp: Path, max_frames: int | None) -> tuple[list[FrameSet], list[str]]:
    """The real sets present under ``data`` (and a note per absent one)."""
    br = _bench_real()
    out, notes = [], []
    for name in names:
        sub, pattern, cam_args = REAL_SETS[name]
        folder = None if data is None else data / sub
        images = sorted(folder.glob(pattern)) if folder is not None and folder.is_dir() else []
        if not images:
            notes.append(f"{name}: no {pattern} frames under {folder}; skipped")
            continue
        cam = nominal_camera(cam_args, tmp / f"{name}.cameramodel")
        fs = _frame_set(name, images[:max_frames], cam, br.TETRA3RS_FOV_DEG, "real", br.CEDAR_KWARGS.get(name))
        out.append(fs)
    return out, notes


# ---- in-process stages ------------------------------------------------------------------------------
def _peer_read(path):
    """What the tetra3rs script reads with: ``cv2.imread`` (unchanged depth); colour becomes the mean of the
    colour channels, as startrack's ``read_image`` does, so that every tool sees the same pixels."""
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise ValueError(f"cv2.imread could not read {path}")
    if im.ndim == 3:
        im = im[:, :, :3].mean(axis=2, dtype=np.float32)
    return im


def _ours_frame(solver, path) -> dict:
    res = solver.identify_image(path, name=Path(path).name)
    t = res.timings_ms
    return {
        "read": t.get("read", math.nan),
        "centroid": t.get("centroid", math.nan),
        "identify": t.get("identify", math.nan),
        "ok": res.ok,
        "n_id": res.identification.n_identified if res.ok else 0,
        "res": res,
    }


def _tetra3rs_frame(db, fs: FrameSet, path, res) -> dict:
    from startrack.app.peers import tetra3rs_solve_centroids, tetra3rs_solve_image

    t0 = time.perf_counter()
    im = _peer_read(path)
    read_ms = (time.perf_counter() - t0) * 1e3
    fov = fs.fov_deg
    own = tetra3rs_solve_image(db, im, fov, 0.1 * fov, threads=1)
    on_ours = tetra3rs_solve_centroids(db, res.x_px, res.y_px, fs.width_px, fs.height_px, fov, 0.1 * fov, flux=res.flux)
    return {
        "read": read_ms,
        "centroid": own.extract_ms,
        "identify": own.solve_ms,
        "ok": own.ok,
        "n_id": own.n_matches,
        "on_ours_ms": on_ours.solve_ms,
        "on_ours_ok": on_ours.ok,
        "on_ours_n": on_ours.n_matches,
    }


def _cedar_frame(t3, fs: FrameSet, path) -> dict:
    from startrack.app.peers import cedar_solve_image

    sol = cedar_solve_image(t3, _peer_read(path), fov_estimate_deg=fs.fov_deg, **fs.cedar_kwargs)
    return {"centroid": sol.extract_ms, "identify": sol.solve_ms, "ok": sol.ok, "n_id": sol.n_matches}


def run_stages(fs: FrameSet, solver, db, t3) -> dict:
    """Per-frame stage times and identifications of each tool (one warm-up frame each, not kept)."""
    out = {"ours": [], "tetra3rs": [], "cedar": []}
    for i, path in enumerate([fs.images[0], *fs.images]):
        o = _ours_frame(solver, path)
        t = _tetra3rs_frame(db, fs, path, o.pop("res")) if db is not None else None
        c = _cedar_frame(t3, fs, path) if t3 is not None else None
        if i == 0:
            continue
        out["ours"].append(o)
        if t is not None:
            out["tetra3rs"].append(t)
        if c is not None:
            out["cedar"].append(c)
    return out


def _col(frames, key) -> float:
    return median([f[key] for f in frames]) if frames else math.nan


def _total(frames, key) -> float:
    return float(sum(f[key] for f in frames)) if frames else math.nan


def _stars_work(ours_n: float, theirs_n: float) -> str:
    if not (math.isfinite(ours_n) and math.isfinite(theirs_n)):
        return ""
    return f"{ours_n:.0f}/{theirs_n:.0f}"


def _stage_targets(kind: str) -> dict:
    """The issue's targets for the in-process rows of a set of this kind."""
    t = {"centroid": Target("tetra3rs", 1.0)}
    if kind == "drifted":
        t["identify"] = Target("tetra3rs", 2.0, 3.0)
    elif kind == "nominal":
        t["identify"] = Target("tetra3rs", 1.0)
    else:
        t["per frame"] = Target("cedar", 1.0)
    return t


def stage_rows(fs: FrameSet, st: dict) -> list[Row]:
    """Rows of the in-process stages of one set: medians per frame, counts of identified frames and stars."""
    o, t, c = st["ours"], st["tetra3rs"], st["cedar"]
    tg = _stage_targets(fs.kind)
    n = len(o)
    work = _stars_work(_total(o, "n_id"), _total(t, "n_id"))
    per_frame = [f["centroid"] + f["identify"] for f in o]
    rows = [
        Row(fs.name, "frames solved", _total(o, "ok"), _total(t, "ok"), _total(c, "ok"), "frames", note=f"of {n}"),
        Row(fs.name, "stars identified", _total(o, "n_id"), _total(t, "n_id"), _total(c, "n_id"), "stars"),
        Row(fs.name, "read, median", _col(o, "read"), _col(t, "read"), math.nan, work=work, note="peer: cv2.imread"),
        Row(
            fs.name,
            "centroid, median",
            _col(o, "centroid"),
            _col(t, "centroid"),
            _col(c, "centroid"),
            target=tg["centroid"],
            work=work,
        ),
        Row(
            fs.name,
            "identify, median",
            _col(o, "identify"),
            _col(t, "identify"),
            _col(c, "identify"),
            target=tg.get("identify"),
            work=work,
        ),
        Row(
            fs.name,
            "identify, tetra3rs on our centroids",
            _col(o, "identify"),
            _col(t, "on_ours_ms"),
            work=_stars_work(_total(o, "n_id"), _total(t, "on_ours_n")),
            note=f"tetra3rs solved {_cell(_total(t, 'on_ours_ok'), 'frames')}/{n}",
        ),
    ]
    rows.append(
        Row(
            fs.name,
            "centroid + identify, median",
            median(per_frame),
            median([f["centroid"] + f["identify"] for f in t]) if t else math.nan,
            median([f["centroid"] + f["identify"] for f in c]) if c else math.nan,
            target=tg.get("per frame"),
            work=work,
        )
    )
    return rows


def carried_camera_row(fs: FrameSet, solver, st: dict) -> Row:
    """``identify`` with ``--carry-camera`` (each frame tried first with the camera the last answer fitted) on
    the same frames in the same order (one warm-up frame), beside tetra3rs's solve; no target: the default
    row above, frames identified independently, holds the verdict."""
    from startrack.app.solver import Solver, SolverConfig

    carried = Solver(solver.camera, SolverConfig(carry_camera=True), databases=solver.databases)
    frames = [_ours_frame(carried, p) for p in [fs.images[0], *fs.images]][1:]
    solved, n_id = _total(frames, "ok"), _total(frames, "n_id")
    return Row(
        fs.name,
        "identify, median, camera carried from frame to frame (`--carry-camera`)",
        _col(frames, "identify"),
        _col(st["tetra3rs"], "identify"),
        _col(st["cedar"], "identify"),
        work=_stars_work(n_id, _total(st["tetra3rs"], "n_id")),
        note=f"solved {_cell(solved, 'frames')}/{len(frames)}, {_cell(n_id, 'stars')} stars (default: "
        f"{_cell(_total(st['ours'], 'ok'), 'frames')}, {_cell(_total(st['ours'], 'n_id'), 'stars')})",
    )


# ---- child processes --------------------------------------------------------------------------------
#: the tetra3rs user's script: read (cv2), extract, solve every frame; JSON list of {image, status, matches}
TETRA3RS_SCRIPT = r"""
import json, sys
import cv2, tetra3rs
db_path, fov = sys.argv[1], float(sys.argv[2])
db = tetra3rs.SolverDatabase.load_from_file(db_path)
out = []
for p in sys.argv[3:]:
    im = cv2.imread(p, cv2.IMREAD_UNCHANGED)
    if im.ndim == 3:  # colour: the mean of the colour channels, as startrack reads it (the same pixels)
        im = im[:, :, :3].mean(axis=2, dtype="float32")
    h, w = im.shape
    cents = tetra3rs.extract_centroids(im).centroids
    sol = db.solve_from_centroids(cents, fov_estimate_deg=fov, image_width=w, image_height=h,
                                  fov_max_error_deg=0.1 * fov)
    # success as startrack.app.peers.solved defines it (this script does not import startrack)
    ok = bool(sol) and hasattr(sol, "ra_deg") and str(getattr(sol, "status", "match_found")) == "match_found"
    out.append({"image": p, "ok": ok, "matches": int(sol.num_matches) if ok else 0})
json.dump(out, sys.stdout)
"""

#: database set-up in a child: startrack's Solver databases for a camera, or tetra3rs's through the adapter
SETUP_SCRIPT = r"""
import json, sys, time
t0 = time.perf_counter()
if sys.argv[1] == "startrack":
    from startrack.app.solver import Solver
    from startrack.camera import Camera
    t1 = time.perf_counter()
    s = Solver(Camera.read(sys.argv[2]))
    _ = (s.pyramid_db, s.nd_db)
else:
    from startrack.app.peers import tetra3rs_database
    t1 = time.perf_counter()
    tetra3rs_database(float(sys.argv[2]), float(sys.argv[3]))
t2 = time.perf_counter()
print(json.dumps({"import_ms": (t1 - t0) * 1e3, "setup_ms": (t2 - t1) * 1e3}))
"""


@dataclass
class ChildRun:
    """One finished child process: wall time (ms, start-up included), peak RSS (MB), exit code, stdout, and
    the CPU time (ms, user + system, its threads and children included)."""

    wall_ms: float
    peak_mb: float
    returncode: int
    stdout: str
    stderr: str
    cpu_ms: float = math.nan


def run_child(argv, env=None) -> ChildRun:
    """Run ``argv`` to completion and measure its wall time and peak resident memory.

    The peak comes from GNU ``/usr/bin/time -f %M`` when present: a child forked from this
    (large) process would report this process's resident size as its own peak (Linux keeps the
    high-water mark across fork and exec), ``time`` is small. Without it, ``os.wait4`` of the
    child (then the peak is at least this process's size at the fork).
    """
    with tempfile.TemporaryDirectory(prefix="child_") as d:
        rss_file = Path(d) / "rss"
        wrap = [GNU_TIME, "-f", "%M", "-o", str(rss_file)] if GNU_TIME else []
        with open(Path(d) / "out", "w+") as out, open(Path(d) / "err", "w+") as err:
            t0 = time.perf_counter()
            proc = subprocess.Popen(wrap + [str(a) for a in argv], stdout=out, stderr=err, env=env)
            _, status, usage = os.wait4(proc.pid, 0)
            wall_ms = (time.perf_counter() - t0) * 1e3
            proc.returncode = os.waitstatus_to_exitcode(status)
            out.seek(0)
            err.seek(0)
            text, errors = out.read(), err.read()
        rusage_kb = usage.ru_maxrss / (1.0 if sys.platform == "linux" else 1024.0)  # kB on Linux, bytes on macOS
        peak_kb = _time_peak_kb(rss_file) if GNU_TIME else rusage_kb
    cpu_ms = (usage.ru_utime + usage.ru_stime) * 1e3  # wait4: the child's and its waited-for children's
    return ChildRun(wall_ms, peak_kb * 1024.0 / 1e6, proc.returncode, text, errors, cpu_ms)


def _time_peak_kb(path: Path) -> float:
    """The peak RSS (kB) GNU time wrote: the last line (an earlier one says when the child failed)."""
    try:
        return float(path.read_text().strip().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        return math.nan


def _json_or_raise(run: ChildRun, what: str):
    try:
        return json.loads(run.stdout)
    except json.JSONDecodeError:
        last = (run.stderr.strip().splitlines() or ["no error output"])[-1]  # the exception's own line
        raise RuntimeError(f"{what} exited {run.returncode} without JSON: {last[:300]}") from None


def ours_process(fs: FrameSet, images) -> tuple[ChildRun, int, int]:
    """``startrack identify IMAGES --camera CAM --json``: (the run, frames identified, stars identified)."""
    run = run_child([VENV_BIN / "startrack", "identify", *images, "--camera", fs.camera_path, "--json"])
    d = _json_or_raise(run, "startrack identify")
    ok = [x for x in d if x.get("status") == "identified"]
    return run, len(ok), sum(int(x.get("n_identified", 0)) for x in ok)


def tetra3rs_process(fs: FrameSet, images, db_path: Path, script: Path) -> tuple[ChildRun, int, int]:
    """The tetra3rs script on ``images``: (the run, frames solved, stars matched)."""
    run = run_child([sys.executable, script, db_path, f"{fs.fov_deg:.6f}", *images])
    d = _json_or_raise(run, "the tetra3rs script")
    return run, sum(x["ok"] for x in d), sum(x["matches"] for x in d)


def process_rows(
    fs: FrameSet, db_path: Path | None, script: Path, one_frame_runs: int = 3, unrecorded: int = 1
) -> list[Row]:
    """Whole processes on one frame (median of ``one_frame_runs``, after ``unrecorded`` runs) and on the folder.

    The caches on disk are warm already (the in-process stages built them); the unrecorded runs warm the
    operating system's file cache for the programs' own files.
    """
    one = [fs.images[0]]
    tgt_mem = Target("value", 200.0, 250.0)
    n_runs = one_frame_runs + unrecorded
    ours_one = [ours_process(fs, one) for _ in range(n_runs)][unrecorded:]
    t3_one = [tetra3rs_process(fs, one, db_path, script) for _ in range(n_runs)][unrecorded:] if db_path else []
    ours_all = ours_process(fs, fs.images)
    t3_all = tetra3rs_process(fs, fs.images, db_path, script) if db_path else None
    n = len(fs.images)
    folder_target = Target("tetra3rs", 1.0, 1.5) if fs.kind == "drifted" and n >= 60 else None
    t3_wall = t3_all[0].wall_ms if t3_all else math.nan
    return [
        Row(
            fs.name,
            "process, one frame",
            median([r[0].wall_ms for r in ours_one]),
            median([r[0].wall_ms for r in t3_one]),
            target=Target("value", 1000.0),
            work=_stars_work(ours_one[0][2], t3_one[0][2] if t3_one else math.nan),
            note="warm",
        ),
        Row(
            fs.name,
            f"process, folder of {n}",
            ours_all[0].wall_ms,
            t3_wall,
            target=folder_target,
            work=_stars_work(ours_all[2], t3_all[2] if t3_all else math.nan),
            note=f"solved {ours_all[1]} vs {t3_all[1] if t3_all else '–'}",
        ),
        Row(fs.name, "process, folder, per frame", ours_all[0].wall_ms / n, t3_wall / n),
        Row(
            fs.name,
            "process, folder, CPU time (user + system)",
            ours_all[0].cpu_ms,
            t3_all[0].cpu_ms if t3_all else math.nan,
            note="startrack reads the next image in a thread while it identifies one: wall < CPU",
        ),
        Row(
            fs.name,
            "peak memory, folder process",
            ours_all[0].peak_mb,
            t3_all[0].peak_mb if t3_all else math.nan,
            unit="MB",
            target=tgt_mem,
        ),
        Row(
            fs.name,
            "peak memory, one-frame process",
            ours_one[0][0].peak_mb,
            t3_one[0][0].peak_mb if t3_one else math.nan,
            unit="MB",
            target=tgt_mem,
        ),
    ]


def _setup(kind: str, args, cache: Path) -> tuple[float, float]:
    """(set-up ms inside the child, its peak MB) of one database set-up with ``STARTRACK_CACHE_DIR=cache``."""
    from startrack.compiled import kernels_dir

    # a cold database, not uncompiled code: the kernels' build stays where it is (as numba's cache does)
    env = dict(os.environ, STARTRACK_CACHE_DIR=str(cache), STARTRACK_KERNELS_DIR=str(kernels_dir()))
    if hasattr(os, "sync"):  # the earlier set-ups' cache files written out first: their writeback is theirs
        os.sync()
    run = run_child([sys.executable, "-c", SETUP_SCRIPT, kind, *args], env=env)
    return float(_json_or_raise(run, f"{kind} database set-up")["setup_ms"]), run.peak_mb


#: database set-ups timed per camera and kind (cold: each in a fresh cache folder); the rows give their median
SETUP_REPEATS = 3


def _setups(kind: str, args, folders, keep: Path | None = None) -> tuple[float, float, str]:
    """(median set-up ms, median peak MB, "range a–b ms") of one set-up per cache folder of ``folders`` in turn.

    ``keep``: when given, every other folder is removed once its set-up ran (the warm set-ups read ``keep``):
    on this project's machine the page cache of database files written moments before slowed writing new
    ones 3-4 times (esa_tetra3's cold set-up: 6-7 s after two others kept, 1.8-2.7 s after them removed, the
    code before and after a change alike), so that each cold set-up starts as the first did."""
    runs = []
    for f in folders:
        runs.append(_setup(kind, args, f))
        if keep is not None and f != keep:
            shutil.rmtree(f, ignore_errors=True)
    ms = [r[0] for r in runs]
    return float(np.median(ms)), float(np.median([r[1] for r in runs])), f"{min(ms):.0f}–{max(ms):.0f} ms"


def database_rows(
    camera_path: Path, tetra3rs_fov, tmp: Path, with_tetra3rs: bool, label: str = "paper camera"
) -> list[Row]:
    """Database set-up of a camera (``label``) in a child, cold (a fresh cache folder) and warm (the last such
    folder again), each :data:`SETUP_REPEATS` times, their medians (one cold set-up varies by up to 2× on
    this project's machine, whose fresh memory costs ~7 ms a MB at first touch: docs/architecture.md);
    tetra3rs's for ``tetra3rs_fov`` beside it when ``with_tetra3rs``."""
    key = label.replace(" ", "-")
    fov = [f"{tetra3rs_fov[0]:g}", f"{tetra3rs_fov[1]:g}"]
    nan = (math.nan, math.nan, "")
    out = {}
    for kind, args, run in (("startrack", [camera_path], True), ("tetra3rs", fov, with_tetra3rs)):
        folders = [tmp / f"cache-{kind}-{key}-{k}" for k in range(SETUP_REPEATS)]
        warm_folders = folders[-1:] * SETUP_REPEATS
        first = _setups(kind, args, folders, keep=folders[-1]) if run else nan
        out[kind] = (first, _setups(kind, args, warm_folders)) if run else (nan, nan)
    (cold, cold_mb, cold_range), (warm, warm_mb, warm_range) = out["startrack"]
    (t_cold, t_cold_mb, _), (t_warm, t_warm_mb, _) = out["tetra3rs"]
    g = f"databases ({label})"
    reps = f"median of {SETUP_REPEATS}"
    return [
        Row(
            g,
            "set-up, cold",
            cold,
            t_cold,
            target=Target("value", 2000.0),
            note=f"{reps}, ours {cold_range}; tetra3rs: generate_from_gaia {fov[0]}–{fov[1]}°",
        ),
        Row(g, "set-up, warm", warm, t_warm, note=f"{reps}, ours {warm_range}"),
        Row(g, "peak memory, cold set-up", cold_mb, t_cold_mb, unit="MB", note=reps),
        Row(g, "peak memory, warm set-up", warm_mb, t_warm_mb, unit="MB", note=reps),
    ]


# ---- the run -----------------------------------------------------------------------------------------
def _peers(with_peers: bool):
    """(tetra3rs database loader or None, cedar-solve solver or None, notes)."""
    from startrack.app.peers import available_peers, cedar_solver

    have = available_peers() if with_peers else []
    notes = [] if with_peers else ["peers skipped (--no-peers)"]
    t3 = None
    if "cedar-fov" in have:
        try:
            t3 = cedar_solver()
        except Exception as exc:  # noqa: BLE001 - a peer's problem must not stop the benchmark
            notes.append(f"cedar-solve failed to load: {type(exc).__name__}: {exc}")
    elif with_peers:
        notes.append("cedar-solve not installed")
    if with_peers and "tetra3rs" not in have:
        notes.append("tetra3rs not installed")
    return "tetra3rs" in have, t3, notes


def _tetra3rs_db(fov_range, tmp: Path, cache: dict):
    """(tetra3rs database for ``fov_range`` through the adapter, and a copy of it on disk for the script)."""
    if fov_range not in cache:
        from startrack.app.peers import tetra3rs_database

        db = tetra3rs_database(*fov_range)
        path = tmp / f"tetra3rs_{fov_range[0]:g}-{fov_range[1]:g}.bin"
        db.save_to_file(str(path))
        cache[fov_range] = (db, path)
    return cache[fov_range]


def measure_set(
    fs: FrameSet, tmp: Path, have_tetra3rs: bool, t3, db_cache: dict, script: Path, quick: bool = False
) -> list[Row]:
    """Every row of one frame set (in-process stages, then the child processes; ``quick``: one run of each)."""
    from startrack.app.solver import Solver
    from startrack.camera import Camera

    db, db_path = _tetra3rs_db(fs.tetra3rs_fov_deg, tmp, db_cache) if have_tetra3rs else (None, None)
    solver = Solver(Camera.read(fs.camera_path))
    _ = (solver.pyramid_db, solver.nd_db)
    print(f"{fs.name}: {len(fs.images)} frames, nominal FOV {fs.fov_deg:.2f}°", flush=True)
    st = run_stages(fs, solver, db, t3)
    rows = stage_rows(fs, st) + [carried_camera_row(fs, solver, st)]
    try:
        return rows + process_rows(fs, db_path, script, *((1, 0) if quick else (3, 1)))
    except RuntimeError as exc:  # a child that failed: say so in the table and go on with the next set
        return rows + [Row(fs.name, "processes", math.nan, note=f"failed: {exc}"[:300])]


def build_kernels(jit: bool) -> str:
    """Build the kernels ahead of time in a child (``python -m startrack.app.kernels``), as an install
    would, or with ``jit`` set ``STARTRACK_JIT=1`` for this process and its children; the page's note."""
    if jit:
        os.environ["STARTRACK_JIT"] = "1"
        return "kernels: compiled by numba on first use in every process (`--jit`, `STARTRACK_JIT=1`)"
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "startrack.app.kernels"], capture_output=True, text=True)
    took = time.perf_counter() - t0
    # bytecode as an install (and scripts/setup.sh) writes it: with PYTHONDONTWRITEBYTECODE set, a child
    # would otherwise compile startrack's sources at every start (the peers' packages have theirs)
    root = Path(__file__).resolve().parent.parent
    folders = [str(root / d) for d in ("startrack", "render", "centroid", "identify", "calibrate")]
    subprocess.run([sys.executable, "-m", "compileall", "-q", *folders], capture_output=True)
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or ["no message"])[-1]
        return f"kernels: the ahead-of-time build failed ({last[:200]}); numba compiles them on first use"
    return (
        f"kernels: built ahead of time first (`python -m startrack.app.kernels`, {took:.0f} s, as an install "
        "would), so that no startrack process imports numba, and the sources' bytecode compiled (`compileall`, "
        "as scripts/setup.sh does); `--jit` measures numba's compilation on first use"
    )


#: glibc's mmap and trim thresholds (bytes) fixed in this process by :func:`steady_allocator`
STEADY_MMAP_THRESHOLD, STEADY_TRIM_THRESHOLD = 32 << 20, 64 << 20


def steady_allocator() -> str:
    """Fix glibc's mmap and trim thresholds in this process (``mallopt``); the page's note.

    With glibc's defaults, an allocation above a threshold that moves with what the process freed
    before is a fresh mapping, paid in page faults when touched. tetra3rs's ``extract_centroids``
    allocates ~9 MB a call on a 1024² frame: ~2300 page faults (10.5 against 5.9 ms of CPU a frame on a
    loaded 2-core VM) or none, depending on what ran earlier in the process (its own script pays them on
    every frame; this process, after the solver's work, sometimes not). Fixed thresholds keep freed
    buffers mapped, so that both tools' in-process stages are measured warm whatever ran before. The
    child processes keep the defaults.
    """
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(-3, STEADY_MMAP_THRESHOLD) == 1 and libc.mallopt(-1, STEADY_TRIM_THRESHOLD) == 1
    except (OSError, AttributeError):  # not glibc
        ok = False
    if not ok:
        return "allocator: the C library's defaults (no glibc mallopt); in-process stages may pay page faults"
    return (
        f"allocator: glibc's mmap threshold fixed at {STEADY_MMAP_THRESHOLD >> 20} MB and its trim threshold at "
        f"{STEADY_TRIM_THRESHOLD >> 20} MB in this process (`mallopt`), so that no tool's in-process stage pays "
        "page faults for buffers mapped afresh depending on what ran before (tetra3rs's extraction: ~2300 a "
        "1024² frame otherwise); the child processes keep the defaults"
    )


def reference_workload_ms(n_values: int = 1 << 21, fresh_mb: int = 64, repeats: int = 3) -> tuple[float, float]:
    """``(sort ms, fresh-memory ms)``, medians of ``repeats``: numpy's sort of ``n_values`` seeded float64 values
    (one thread) and the first touch of ``fresh_mb`` MB of fresh anonymous pages, a fixed workload timed beside
    the rows. The cold set-ups are absolute times dominated by both (sorting and fresh memory: ~7 ms a MB at
    first touch on some machines, docs/architecture.md): a page whose reference is slower was measured on a
    slower machine, whatever the code."""
    import mmap

    values = np.random.default_rng(0).random(int(n_values))
    sort_ms, fresh_ms = [], []
    for _ in range(int(repeats)):
        t = time.perf_counter()
        np.sort(values)
        sort_ms.append((time.perf_counter() - t) * 1e3)
        with mmap.mmap(-1, int(fresh_mb) << 20) as m:  # anonymous: fresh pages whatever the allocator keeps
            t = time.perf_counter()
            np.frombuffer(m, np.uint8)[:: mmap.PAGESIZE] = 1
            fresh_ms.append((time.perf_counter() - t) * 1e3)
    return float(np.median(sort_ms)), float(np.median(fresh_ms))


def _reference_text(ref: tuple[float, float], fresh_mb: int = 64) -> str:
    return f"{ref[0]:.0f} ms to sort 2²¹ floats, {ref[1]:.0f} ms to touch {fresh_mb} MB of fresh pages"


def _load_average() -> str:
    try:
        return "(" + ", ".join(f"{x:.1f}" for x in os.getloadavg()) + ")"
    except OSError:
        return "unknown"


def _environment_notes() -> list[str]:
    return [f"`{k}={os.environ[k]}`" for k in THREAD_ENV if k in os.environ]


def markdown_page(rows: list[Row], notes: list[str], command: str, started: datetime.datetime) -> str:
    """The generated page (docs/performance.md): machine, command, date, commit, the table and the targets."""
    from startrack.app.evaluate.report import code_version, machine_description

    m, c = machine_description(), code_version()
    commit = c.get("git_commit", "unknown")[:12]
    if c.get("git_modified_files"):
        commit += f" with {len(c['git_modified_files'])} modified tracked file(s)"
    env = _environment_notes()
    libs = ", ".join(f"{k} {v}" for k, v in m.items() if k not in ("cpu", "cores", "usable_cores", "os"))
    out = [
        "# Performance: startrack beside tetra3rs and cedar-solve",
        "",
        f"<!-- generated by `{command}`; do not edit by hand -->",
        "",
        f"- Date: {started:%Y-%m-%d %H:%M} UTC",
        f"- Command: `{command}`",
        f"- Commit: {commit}",
        f"- Machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable, possibly shared), {m['os']}",
        f"- Software: {libs}",
        "- Thread/tuning environment: " + (", ".join(env) if env else "none of " + ", ".join(THREAD_ENV) + " set"),
        "",
        (__doc__ or "").split("\n\n", 1)[1].split("\nUsage:")[0].strip(),
        "",
        "Ratios are startrack / peer (below 1: startrack faster). `stars ours/theirs`: stars startrack identified "
        "over those tetra3rs matched on the same frames (its own centroids; on our centroids for that row); "
        "the whole-process rows count the processes' own output.",
        "",
    ]
    out += [f"- {n}" for n in notes] + ([""] if notes else [])
    out += ["## Measurements", "", *markdown_table(rows), "", "## The issue's targets", "", *target_summary(rows), ""]
    return "\n".join(out)


#: the sections this script writes; any other ``## `` section of the page (e.g. the scale-out table of
#: benchmarks/bench_scale.py) is kept when the page is regenerated
OWN_SECTIONS = ("## Measurements", "## The issue's targets")


def kept_sections(path: Path) -> str:
    """The sections of an existing page that this script does not write, in their order ("" if none)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return ""
    parts = text.split("\n## ")[1:]
    kept = ["## " + x.rstrip() for x in parts if not any(("## " + x).startswith(o) for o in OWN_SECTIONS)]
    return "".join("\n" + x + "\n" for x in kept)


def build_sets(args, tmp: Path) -> tuple[list[FrameSet], list[str]]:
    """The frame sets asked for (simulated ones rendered into ``tmp``), and notes on the skipped ones."""
    q = 1 if args.quick else 0
    names = args.sets or ["drifted", "nominal", *REAL_SETS]
    unknown = [n for n in names if n not in FRAMES and n not in REAL_SETS]
    if unknown:
        raise SystemExit(f"unknown set(s) {unknown}; have {['drifted', 'nominal', *REAL_SETS]}")
    sets = []
    for kind in ("drifted", "nominal"):
        if kind in names:
            n = args.frames or FRAMES[kind][q]
            print(f"rendering {n} {kind} frames ...", flush=True)
            sets.append(simulate_set(kind, n, tmp / kind))
    data = _data_dir(args.data)
    real, notes = real_sets(data, [n for n in names if n in REAL_SETS], tmp, QUICK_REAL_FRAMES if args.quick else None)
    return sets + real, notes


def _data_dir(arg):
    for cand in (arg, os.environ.get("STARTRACK_REAL_DATA"), ROOT.parent / "shared" / "real"):
        if cand and Path(cand).is_dir():
            return Path(cand).resolve()
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="fewer frames (10 drifted, 5 nominal, 2 per real set) and one run of each process",
    )
    ap.add_argument("--frames", type=int, help="frames per simulated set (default 60 drifted, 20 nominal)")
    ap.add_argument("--data", help="the real-data folder (default $STARTRACK_REAL_DATA or ../shared/real)")
    ap.add_argument("--sets", nargs="*", help="sets to run: drifted nominal " + " ".join(REAL_SETS))
    ap.add_argument("--no-peers", action="store_true", help="startrack only")
    ap.add_argument("--markdown", metavar="FILE.md", help="also write the page (docs/performance.md)")
    ap.add_argument(
        "--jit", action="store_true", help="no ahead-of-time kernel build: numba compiles (STARTRACK_JIT=1)"
    )
    args = ap.parse_args([] if argv is None else argv)
    if args.frames is not None and args.frames < 1:
        raise SystemExit(f"--frames must be >= 1, got {args.frames}")
    import cv2

    cv2.setNumThreads(1)
    started = datetime.datetime.now(datetime.UTC)
    command = "python benchmarks/bench_speed.py " + " ".join(argv or [])
    have_tetra3rs, t3, notes = _peers(not args.no_peers)
    notes.append(build_kernels(args.jit))
    notes.append(steady_allocator())
    load_start = _load_average()
    ref_start = reference_workload_ms()
    rows, db_cache = [], {}
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmpname:
        tmp = Path(tmpname)
        script = tmp / "tetra3rs_identify.py"
        script.write_text(TETRA3RS_SCRIPT)
        sets, skipped = build_sets(args, tmp)
        notes += skipped
        for fs in sets:
            rows += measure_set(fs, tmp, have_tetra3rs, t3, db_cache, script, quick=args.quick)
        paper = next((fs for fs in sets if fs.kind in ("drifted", "nominal")), None)
        if paper is not None:
            from startrack.app.peers import TETRA3RS_DB_OPTIONS

            rows += database_rows(
                paper.camera_path,
                (TETRA3RS_DB_OPTIONS["min_fov_deg"], TETRA3RS_DB_OPTIONS["max_fov_deg"]),
                tmp,
                have_tetra3rs,
            )
        for fs in sets:  # each real camera's own databases: what a user with that camera pays once
            if fs.kind == "real":
                rows += database_rows(fs.camera_path, fs.tetra3rs_fov_deg, tmp, False, label=fs.name)
    notes.append(
        f"load average (1, 5, 15 min) at the start {load_start}, at the end {_load_average()} on "
        f"{os.cpu_count()} CPUs: other work on the machine slows every tool; the per-frame stages of "
        "the tools run interleaved frame by frame, so their ratios suffer least from it"
    )
    notes.append(
        f"reference workload (`reference_workload_ms`: the machine's speed beside the absolute rows, the cold "
        f"set-ups above all) at the start {_reference_text(ref_start)}, at the end "
        f"{_reference_text(reference_workload_ms())}"
    )
    print()
    print(text_table(rows))
    for n in notes:
        print(f"note: {n}")
    if args.markdown:
        page = markdown_page(rows, notes, command.strip(), started)
        Path(args.markdown).write_text(page + kept_sections(Path(args.markdown)), encoding="utf-8")
        print(f"wrote {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
