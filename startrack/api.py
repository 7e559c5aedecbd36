"""The Python API: identify images or centroids, calibrate a folder, simulate a scene (docs/api.md).

A thin layer over the application layer (docs/architecture.md): it adds no algorithm, only
argument handling and a per-process cache of solvers. ``import startrack`` loads this module on
first use of one of its names (:mod:`startrack`'s ``__getattr__``), so that importing the package
stays cheap.

* :func:`identify_image`, :func:`identify_centroids` → :class:`IdentifyResult` (``.ok``,
  ``.attitude``, ``.stars``, ``.frame`` the full :class:`~startrack.app.solver.FrameResult`).
* :func:`calibrate_folder` → the report dict of :func:`startrack.app.calibrate_folder.calibrate_folder`.
* :func:`simulate` → a :class:`Simulation` (rendered images + truth, cameras, written paths).

Options are keywords: the fields of :class:`~startrack.app.solver.SolverConfig` and the keyword
arguments of :func:`startrack.centroid.extract_centroids`; a keyword that is neither raises
``TypeError`` naming it. ``max_stars`` is in both: it goes to the solver (the brightest centroids
searched); every centroid is still extracted and used by the extension.

Solvers, with their catalogues and databases, are cached per (camera, configuration) in the
process (:data:`MAX_CACHED_SOLVERS`, least recently used dropped; :func:`clear_cache`), so that
repeated calls do not rebuild them. Solvers are not thread-safe: use one thread per process.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from startrack.app.solver import FrameResult, Solver, SolverConfig
from startrack.camera import Camera

if TYPE_CHECKING:
    from startrack.scene import Scene, load_scene  # noqa: F401 (loaded on first use: __getattr__)

MAX_CACHED_SOLVERS = 8
"""Solvers kept by the per-process cache (least recently used dropped first)."""

_lock = threading.Lock()
_solvers: OrderedDict = OrderedDict()
_store = None  # the DatabaseStore every cached solver shares


# ---- results ------------------------------------------------------------------
@dataclass(frozen=True)
class Attitude:
    """The attitude of an identified frame (the numbers of the identify JSON, see README "Output formats").

    Attributes
    ----------
    ra_deg, dec_deg, roll_deg : float
        Boresight (camera +z) right ascension and declination, and roll, in degrees (ICRS).
    center_ra_deg, center_dec_deg : float
        RA/Dec of the imager centre pixel ((W-1)/2, (H-1)/2) with the solved camera, degrees.
    R_cam_icrs : (3, 3) ndarray
        Rotation mapping ICRS unit vectors into the camera frame.
    quaternion_wxyz : (4,) ndarray
        The same rotation as a scalar-first quaternion.
    fov_deg : float
        Horizontal field of view of the solved camera, degrees.
    covariance_arcsec2 : (3, 3) ndarray or None
        Covariance of the rotation (small-angle vector about the camera x, y, z axes), arcsec².
    sigma_boresight_arcsec, sigma_roll_arcsec : float or None
        1σ of the boresight direction and of the roll, arcsec (None without a covariance).
    """

    ra_deg: float
    dec_deg: float
    roll_deg: float
    center_ra_deg: float
    center_dec_deg: float
    R_cam_icrs: np.ndarray
    quaternion_wxyz: np.ndarray
    fov_deg: float
    covariance_arcsec2: np.ndarray | None = None
    sigma_boresight_arcsec: float | None = None
    sigma_roll_arcsec: float | None = None

    @classmethod
    def from_dict(cls, d: dict) -> Attitude:
        """From the ``"attitude"`` object of :func:`startrack.app.output.frame_result_to_dict`."""
        cov = d.get("covariance_arcsec2")
        return cls(
            ra_deg=d["ra_deg"],
            dec_deg=d["dec_deg"],
            roll_deg=d["roll_deg"],
            center_ra_deg=d["center_ra_deg"],
            center_dec_deg=d["center_dec_deg"],
            R_cam_icrs=np.array(d["R_cam_icrs"], float),
            quaternion_wxyz=np.array(d["quaternion_wxyz"], float),
            fov_deg=d["fov_deg"],
            covariance_arcsec2=None if cov is None else np.array(cov, float),
            sigma_boresight_arcsec=d.get("sigma_boresight_arcsec"),
            sigma_roll_arcsec=d.get("sigma_roll_arcsec"),
        )


@dataclass(frozen=True)
class Star:
    """An identified star: centroid ``x``, ``y`` (px; x the column, y the row, (0, 0) the centre of the
    top-left pixel), ``flux`` (the centroider's, ADU; 1 when none was given), Hipparcos number ``hip``
    and catalogue magnitude ``mag`` (Hp)."""

    x: float
    y: float
    hip: int
    mag: float
    flux: float


class IdentifyResult:
    """The answer for one frame: :attr:`ok`, :attr:`attitude`, :attr:`stars`, and :attr:`frame` the full
    :class:`~startrack.app.solver.FrameResult`.

    The values are those of the identify JSON (:meth:`to_dict`, the object ``startrack identify --json``
    prints for the frame).
    """

    def __init__(self, frame: FrameResult, config: SolverConfig | None = None):
        self.frame = frame
        self.config = config
        self._dict = None

    def to_dict(self) -> dict:
        """The identify JSON object of the frame (:func:`startrack.app.output.frame_result_to_dict`)."""
        if self._dict is None:
            from startrack.app.output import frame_result_to_dict

            self._dict = frame_result_to_dict(self.frame, self.config)
        return self._dict

    @property
    def ok(self) -> bool:
        """True when the frame was identified (an accepted answer with an attitude)."""
        return self.frame.ok

    @property
    def status(self) -> str:
        return self.to_dict()["status"]

    @property
    def reason(self) -> str:
        """Why the frame failed ("" when identified)."""
        return self.to_dict()["reason"]

    @property
    def method(self) -> str | None:
        """The algorithm that identified the frame (e.g. ``"pyramid"``), None when nothing ran."""
        return self.to_dict()["method"]

    @property
    def n_identified(self) -> int:
        return self.to_dict()["n_identified"]

    @property
    def residual_rms_arcsec(self) -> float | None:
        """RMS angle between the identified stars and their catalogue directions after the fit, arcsec."""
        return self.to_dict()["residual_rms_arcsec"]

    @property
    def attitude(self) -> Attitude | None:
        """The :class:`Attitude`, None when the frame was not identified."""
        a = self.to_dict()["attitude"]
        return None if a is None else Attitude.from_dict(a)

    @property
    def stars(self) -> list[Star]:
        """The identified stars (brightest first), as :class:`Star`."""
        return [
            Star(x=s["x"], y=s["y"], hip=s["hip"], mag=s.get("mag", float("nan")), flux=s["flux"])
            for s in self.to_dict()["stars"]
            if s["hip"] is not None
        ]

    @property
    def camera_fit(self):
        """The in-frame camera fit (:class:`~startrack.identify.result.CameraFit`) or None."""
        ident = self.frame.identification
        return None if ident is None else ident.camera_fit

    def __repr__(self) -> str:
        if not self.ok:
            return f"IdentifyResult({self.frame.name!r}, failed: {self.reason})"
        a = self.attitude
        return (
            f"IdentifyResult({self.frame.name!r}, {self.n_identified} stars by {self.method}, "
            f"RA {a.ra_deg:.4f} Dec {a.dec_deg:+.4f} roll {a.roll_deg:.3f} deg)"
        )


@dataclass
class Simulation:
    """Rendered frames of a scene.

    Attributes
    ----------
    scene : Scene
        The scene rendered (with the frame count and seed used).
    nominal, actual : Camera
        The camera the tracker believes in (identify with this one) and the one that rendered the images.
    frames : list of startrack.render.RenderedFrame
        ``frames[i].image`` (H, W) uint16 ADU and ``frames[i].truth`` (the truth JSON dict) of frame ``i``.
    output : Path or None
        The folder written (``startrack simulate`` layout), None when nothing was written.
    image_paths : list of Path
        The images written (empty without ``output``).
    """

    scene: Scene
    nominal: Camera
    actual: Camera
    frames: list
    output: Path | None = None
    image_paths: list = dataclasses.field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)


# ---- arguments ----------------------------------------------------------------
def _solver_fields() -> set[str]:
    return {f.name for f in dataclasses.fields(SolverConfig)}


def _centroid_options() -> set[str]:
    from startrack.centroid import extract_centroids

    params = inspect.signature(extract_centroids).parameters.values()
    return {p.name for p in params if p.kind is inspect.Parameter.KEYWORD_ONLY}


def _unknown(func: str, names, allowed: str) -> TypeError:
    listed = ", ".join(repr(n) for n in sorted(names))
    return TypeError(f"{func}() got unknown option(s) {listed}: expected {allowed}")


def split_options(options: dict, func: str = "identify_image", centroid: bool = True) -> tuple[dict, dict]:
    """Route keyword ``options`` to (SolverConfig fields, extract_centroids keywords).

    A name that is a SolverConfig field goes to the solver (``max_stars`` included); with
    ``centroid``, the remaining ones that :func:`startrack.centroid.extract_centroids` takes go to
    the centroider. Raises ``TypeError`` naming any other.
    """
    solver_names = _solver_fields()
    cent_names = _centroid_options() if centroid else set()
    solver = {k: v for k, v in options.items() if k in solver_names}
    cent = {k: v for k, v in options.items() if k not in solver_names and k in cent_names}
    unknown = set(options) - set(solver) - set(cent)
    if unknown:
        allowed = "SolverConfig fields" + (" or extract_centroids keyword arguments" if centroid else "")
        raise _unknown(func, unknown, allowed)
    return solver, cent


def as_camera(camera, default_path=None) -> Camera:
    """A :class:`Camera` from a Camera, a ``.cameramodel`` path, or None (then ``default_path`` if it exists).

    Raises ``TypeError`` for another type, ``FileNotFoundError``/``ValueError`` for a missing or bad file.
    """
    if camera is None and default_path is not None and Path(default_path).is_file():
        camera = default_path
    if isinstance(camera, Camera):
        return camera
    if isinstance(camera, (str, os.PathLike)):
        return Camera.read(camera)
    if camera is None:
        where = f" (and there is no {default_path})" if default_path is not None else ""
        raise TypeError(f"camera= is required: a .cameramodel path or a startrack.Camera{where}")
    raise TypeError(
        f"camera must be a .cameramodel path or a startrack.Camera, got {type(camera).__name__} {camera!r:.80}"
    )


def make_config(config: SolverConfig | None = None, **fields) -> SolverConfig:
    """``config`` (default ``SolverConfig()``) with ``fields`` replaced (validated by SolverConfig)."""
    if config is not None and not isinstance(config, SolverConfig):
        raise TypeError(f"config must be a SolverConfig, got {type(config).__name__}")
    return dataclasses.replace(config or SolverConfig(), **fields)


# ---- the solver cache ---------------------------------------------------------
def _cache_key(camera: Camera, config: SolverConfig) -> tuple:
    return (camera.lensmodel, tuple(camera.intrinsics.tolist()), camera.width_px, camera.height_px, repr(config))


def get_solver(camera: Camera, config: SolverConfig | None = None) -> Solver:
    """The cached :class:`~startrack.app.solver.Solver` of (``camera``, ``config``), built on first use.

    Every cached solver shares one :class:`~startrack.app.databases.DatabaseStore`, so solvers of the same
    catalogue and field of view (e.g. two methods) share their databases.
    """
    global _store
    config = config or SolverConfig()
    key = _cache_key(camera, config)
    with _lock:
        solver = _solvers.get(key)
        if solver is not None:
            _solvers.move_to_end(key)
            return solver
        if _store is None:
            from startrack.app.databases import DatabaseStore

            _store = DatabaseStore()
        solver = Solver(camera, dataclasses.replace(config), databases=_store)
        _solvers[key] = solver
        while len(_solvers) > MAX_CACHED_SOLVERS:
            _solvers.popitem(last=False)
        return solver


def clear_cache() -> None:
    """Drop the cached solvers and their databases (memory is freed once no result refers to them)."""
    global _store
    with _lock:
        _solvers.clear()
        _store = None


# ---- identification -----------------------------------------------------------
def identify_image(
    image_or_path, camera=None, *, config: SolverConfig | None = None, name: str | None = None, **options
) -> IdentifyResult:
    """Centroid and identify one image, as ``startrack identify IMAGE`` does.

    Parameters
    ----------
    image_or_path : path or (H, W) / (H, W, 3) array
        An image file (PNG/TIFF/FITS, 8/16-bit) or its pixels in ADU.
    camera : path, Camera or None
        The nominal camera: an mrcal ``.cameramodel`` path or a :class:`~startrack.camera.Camera`;
        None: ``nominal.cameramodel`` beside the image file (a ``startrack simulate`` folder).
    config : SolverConfig, optional
        Base identification settings; ``options`` naming its fields replace them.
    name : str, optional
        The frame's name in the result (default the path, or "").
    **options
        :class:`~startrack.app.solver.SolverConfig` fields (``method="pyramid"``, ``sigma_arcsec=...``)
        and :func:`startrack.centroid.extract_centroids` keywords (``k_sigma=...``, ``refine="gaussian"``).

    Returns
    -------
    IdentifyResult

    Raises
    ------
    TypeError
        An unknown option (named) or a camera that is neither a path nor a Camera.
    ValueError, OSError
        A bad option value, an unreadable image, or an image of another size than the camera's.
    """
    solver_opts, cent_opts = split_options(options, "identify_image")
    beside = (
        Path(image_or_path).parent / "nominal.cameramodel" if isinstance(image_or_path, (str, os.PathLike)) else None
    )
    cam = as_camera(camera, beside)
    solver = get_solver(cam, make_config(config, **solver_opts))
    path_or_array = Path(image_or_path) if isinstance(image_or_path, os.PathLike) else image_or_path
    return IdentifyResult(solver.identify_image(path_or_array, name=name, **cent_opts), solver.config)


def identify_centroids(
    x_px, y_px, flux=None, camera=None, *, config: SolverConfig | None = None, name: str = "", sigma_px=None, **options
) -> IdentifyResult:
    """Identify a list of centroids, as ``startrack identify --centroids FILE.json`` does.

    Parameters
    ----------
    x_px, y_px : (N,) array_like
        Centroids in px (x the column, y the row, (0, 0) the centre of the top-left pixel).
    flux : (N,) array_like, optional
        Brightness, to order the centroids (brightest are searched first); default: the given order.
    camera : path or Camera
        The nominal camera (an mrcal ``.cameramodel`` path or a :class:`~startrack.camera.Camera`).
    config : SolverConfig, optional
        Base identification settings; ``options`` replace its fields.
    name : str
        The frame's name in the result.
    sigma_px : (N,) array_like, optional
        Each centroid's 1σ per axis in px, weights of the final fit.
    **options
        :class:`~startrack.app.solver.SolverConfig` fields.

    Returns
    -------
    IdentifyResult
    """
    solver_opts, _ = split_options(options, "identify_centroids", centroid=False)
    solver = get_solver(as_camera(camera), make_config(config, **solver_opts))
    return IdentifyResult(solver.identify_centroids(x_px, y_px, flux, name=name, sigma_px=sigma_px), solver.config)


# ---- calibration --------------------------------------------------------------
def calibrate_folder(folder, camera=None, output=None, *, config: SolverConfig | None = None, **options) -> dict:
    """Identify every image of ``folder``, fit the camera, write it, re-identify (``startrack calibrate DIR``).

    Parameters
    ----------
    folder : path
        Folder of frames (PNG/TIFF/FITS; a ``startrack simulate`` folder works as is).
    camera : path, Camera or None
        Nominal camera; default ``folder/nominal.cameramodel``.
    output : path, optional
        Calibrated ``.cameramodel`` to write (default ``folder/calibrated.cameramodel``); the report goes
        to ``report.json`` beside it unless ``report_path`` is given.
    config : SolverConfig, optional
        Base identification settings; ``options`` replace its fields.
    **options
        :class:`~startrack.app.solver.SolverConfig` fields, and the keywords of
        :func:`startrack.app.calibrate_folder.calibrate_folder` (``model`` ("pinhole" ...),
        ``fit_fxfy_separately``, ``report_path``, ``progress`` (default False here: no progress bar),
        ``consistency_alpha``, ``max_birge_ratio``, ``max_residual_ratio`` ...).

    Returns
    -------
    dict
        The report: ``report["written"]`` whether the camera was written, ``report["not_written"]`` why not,
        ``report["calibration"]``, ``report["consistency"]``, ``report["summary_text"]`` ...
    """
    from startrack.app.calibrate_folder import calibrate_folder as run

    solver_names = _solver_fields()
    cal_names = sorted(
        p.name
        for p in inspect.signature(run).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name != "config"
    )
    solver_opts = {k: v for k, v in options.items() if k in solver_names}
    cal_opts = {k: v for k, v in options.items() if k in cal_names and k not in solver_names}
    unknown = set(options) - set(solver_opts) - set(cal_opts)
    if unknown:
        raise _unknown("calibrate_folder", unknown, f"SolverConfig fields or {', '.join(cal_names)}")
    folder = Path(folder)
    cam = as_camera(camera, folder / "nominal.cameramodel")
    out = Path(output) if output is not None else folder / "calibrated.cameramodel"
    cal_opts.setdefault("progress", False)
    cfg = make_config(config, **solver_opts)
    if isinstance(camera, (str, os.PathLike)):
        return run(folder, Path(camera), out, config=cfg, **cal_opts)
    with tempfile.TemporaryDirectory(prefix="startrack-api-") as tmp:
        path = Path(tmp) / "nominal.cameramodel"
        cam.write(path)
        return run(folder, path, out, config=cfg, **cal_opts)


def __getattr__(name: str):
    """``Scene`` and ``load_scene`` (re-exported) load :mod:`startrack.scene` on first use: identifying
    needs no scene."""
    if name in ("Scene", "load_scene"):
        from startrack import scene

        return getattr(scene, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---- simulation ---------------------------------------------------------------
def as_scene(scene) -> Scene:
    """A :class:`~startrack.scene.Scene` from a Scene, a scene file path or a packaged name (``"demo"``)."""
    from startrack.scene import Scene, load_scene

    if isinstance(scene, Scene):
        return scene
    if isinstance(scene, (str, os.PathLike)):
        return load_scene(scene)
    raise TypeError(
        f"scene must be a packaged scene name, a .toml path or a startrack.Scene, "
        f"got {type(scene).__name__} {scene!r:.80}"
    )


def simulate(
    scene="demo", output=None, frames: int | None = None, seed: int | None = None, *, overwrite: bool = False
) -> Simulation:
    """Render the frames of a scene, as ``startrack simulate`` does (the same seed gives the same bytes).

    Parameters
    ----------
    scene : str, path or Scene
        A packaged scene name (``"demo"``, ``"paper/test1"`` ...), a scene ``.toml`` file, or a
        :class:`~startrack.scene.Scene` (e.g. ``load_scene("demo").with_section("sensor", ...)``).
    output : path, optional
        Folder to write (``frame_NNNN.png`` + ``.json``, ``nominal.cameramodel``, ``actual.cameramodel``,
        ``scene.toml``). None: nothing is written. As for ``startrack simulate``, a non-empty folder is
        written into only when it holds this very scene (same frames and seed), and the folder is
        locked (``.startrack.lock``) while the frames are written (:mod:`startrack.folders`).
    frames, seed : int, optional
        Frame count and seed (default the scene's ``[frames]``); frame ``i`` draws from
        ``numpy.random.default_rng([seed, i])``.
    overwrite : bool
        Write into a folder that holds another scene or other files (its old ``frame_NNNN`` files are
        removed first).

    Returns
    -------
    Simulation
        The images (kept in memory: 2 bytes a pixel a frame) with their truth, and the cameras.

    Raises
    ------
    startrack.folders.FolderRefused
        (a ``ValueError``) ``output`` is a file, or holds another scene or other files and ``overwrite``
        is False.
    FileExistsError
        Another run is writing into ``output`` (its lock file names the process), or a stale lock is left.
    """
    from startrack.folders import FolderLock, check_frame_folder
    from startrack.render import Renderer

    sc = as_scene(scene).with_frames(count=frames, seed=seed)
    out = None if output is None else Path(output)
    replaced = None if out is None else check_frame_folder(out, sc.to_toml(), overwrite)
    renderer = Renderer(sc)
    sim = Simulation(scene=sc, nominal=renderer.nominal, actual=renderer.actual, frames=[], output=out)
    if out is None:
        sim.frames.extend(renderer.render_index(i) for i in range(sc.frames.count))
        return sim
    with FolderLock(out, "startrack.simulate"):
        _write_frames(sim, renderer, out, remove_old=replaced is not None)
    return sim


def _write_frames(sim: Simulation, renderer, out: Path, remove_old: bool) -> None:
    """Render every frame of ``sim.scene`` into ``out`` (the caller holds its lock), keeping them in ``sim``."""
    from startrack.frames import remove_stale_frames, scene_fits_cards, write_folder_header, write_frame

    n = sim.scene.frames.count
    remove_stale_frames(out, keep=0 if remove_old else n)
    write_folder_header(out, sim.scene, renderer.nominal, renderer.actual)
    for i in range(n):
        fr = renderer.render_index(i)
        sim.frames.append(fr)
        paths = write_frame(
            out, i, fr.stored, fr.truth, output=sim.scene.output, fits_cards=scene_fits_cards(sim.scene)
        )
        sim.image_paths.append(paths[0])


__all__ = [
    "identify_image",
    "identify_centroids",
    "calibrate_folder",
    "simulate",
    "IdentifyResult",
    "Attitude",
    "Star",
    "Simulation",
    "get_solver",
    "clear_cache",
    "split_options",
    "as_camera",
    "as_scene",
    "make_config",
    "MAX_CACHED_SOLVERS",
    "Camera",
    "Scene",
    "load_scene",
    "SolverConfig",
    "FrameResult",
]
