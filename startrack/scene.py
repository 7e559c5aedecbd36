"""Scene files: the TOML schema of a simulated star tracker, with validation.

A scene names the *nominal* camera (what the tracker's software believes) and
the perturbations that give the *actual* camera (which renders the images), the
sensor, optics, sky background, catalogue limits, attitude sampling, false
stars, motion, the vector-level centroid noise and how many frames to make.

Every section and key is declared once, in :mod:`startrack.scene_schema`, as a
dataclass field whose metadata holds its type, range and documentation;
``docs/scene-format.md`` is generated from it (:func:`schema_markdown`, re-exported
here with the section classes). This module holds the :class:`Scene`, the checks
across keys and sections, the memory planning and the loaders; the files a scene names (camera
model, hot-pixel map) are read and checked in :mod:`startrack.scene_files`. Loading is strict:
an unknown section or key, a wrong type or an out-of-range value raises
``ValueError`` naming the file, the key, the value and what is allowed.

Conventions (docs/architecture.md): pixels (x, y) with (0, 0) the centre of the top-left
pixel; the imager centre is ((W-1)/2, (H-1)/2). The actual camera is a pinhole
(or OPENCV model with distortion) with focal length ``f + δf`` and principal
point ``(cx + δx, cy + δy)``: the paper's Eq. 3 carried into image space.

Usage::

    from startrack.scene import load_scene
    scene = load_scene("demo")                 # packaged scene (or "paper/test7", or a path)
    nominal, actual = scene.nominal_camera(), scene.actual_camera()
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from startrack.aberration import format_obstime, observer_velocity_kms, parse_obstime
from startrack.camera import Camera
from startrack.limits import budget_bytes, budget_text, check_image_size, format_bytes
from startrack.scene_files import (
    HOT_PIXEL_MAP_HEADER,
    _check_camera_model,
    _check_output,
    _resolve_files,
    read_camera_model,
    read_hot_pixel_map,
)
from startrack.scene_schema import (
    SECTIONS,
    AttitudeSpec,
    BackgroundSpec,
    CameraSpec,
    CatalogSpec,
    CentroidNoiseSpec,
    FalseStarSpec,
    FramesSpec,
    IdentifySpec,
    MotionSpec,
    ObserverSpec,
    OpticsSpec,
    OutputSpec,
    PerturbationSpec,
    PhotometrySpec,
    SceneInfo,
    SensorSpec,
    SequenceSpec,
    VignettingSpec,
    _build_section,
    _section_as_dict,
    _toml_value,
    schema_markdown,
)

RENDER_BYTES_PER_STAMP_PX = 72
"""Bytes a rendered star needs per pixel of its PSF stamp and smear step (measured 64 with tracemalloc)."""
TRUTH_BYTES_PER_STAR = 1024
"""Bytes a rendered star takes in the frame's truth (a Python dict, then JSON text)."""
SKY_DENSITY_FACTOR = 3.0
"""Stars in the densest field (the galactic plane) over the sky average, for planning (Hipparcos: ~2-3)."""
HIPPARCOS_STARS = 117955
"""Stars in Hipparcos-2: no scene draws more."""


# ---- the scene --------------------------------------------------------------
@dataclass(frozen=True)
class Scene:
    """A validated scene. Build with :func:`load_scene` or :func:`parse_scene`.

    Attributes are the sections (``scene.sensor.read_noise_e`` ...); ``source``
    is the file it came from (or ``"<string>"``).
    """

    scene: SceneInfo
    camera: CameraSpec
    perturbation: PerturbationSpec
    sensor: SensorSpec
    optics: OpticsSpec
    vignetting: VignettingSpec
    photometry: PhotometrySpec
    background: BackgroundSpec
    catalog: CatalogSpec
    attitude: AttitudeSpec
    false_stars: FalseStarSpec
    motion: MotionSpec
    centroid_noise: CentroidNoiseSpec
    identify: IdentifySpec
    observer: ObserverSpec
    sequence: SequenceSpec
    frames: FramesSpec
    output: OutputSpec
    source: str = "<string>"

    # ---- resolved values ----------------------------------------------
    @property
    def name(self) -> str:
        return self.scene.name or Path(self.source).stem

    @property
    def focal_length_px(self) -> float:
        """Nominal focal length, px (the mean of fx and fy of a ``cameramodel``)."""
        c = self.camera
        if c.cameramodel is not None:
            return read_camera_model(c.cameramodel).focal_length_px
        if c.focal_length_px is not None:
            return float(c.focal_length_px)
        return float(c.focal_length_mm) / float(c.pixel_pitch_mm)

    @property
    def delta_f_px(self) -> float:
        p = self.perturbation
        if p.delta_f_px is not None:
            return float(p.delta_f_px)
        return float(p.delta_f_fraction or 0.0) * self.focal_length_px

    @property
    def delta_xy_px(self) -> tuple[float, float]:
        """Optical-axis offset (δx, δy) of the actual camera, px."""
        p = self.perturbation
        dx = p.delta_x_px if p.delta_x_px is not None else (p.delta_x_fraction or 0.0) * self.camera.width_px / 2
        dy = p.delta_y_px if p.delta_y_px is not None else (p.delta_y_fraction or 0.0) * self.camera.height_px / 2
        return float(dx), float(dy)

    @property
    def render_mag_limit(self) -> float:
        c = self.catalog
        return float(c.mag_limit if c.render_mag_limit is None else c.render_mag_limit)

    @property
    def spike_mag_range(self) -> tuple[float, float]:
        f = self.false_stars
        if f.mag_max is None:  # default: up to the faintest rendered star (never brighter than mag_min)
            return float(f.mag_min), float(max(f.mag_min, self.render_mag_limit))
        return float(f.mag_min), float(f.mag_max)

    @property
    def spike_sigma_px(self) -> float:
        s = self.false_stars.sigma_px
        return float(self.optics.psf_sigma_px if s is None else s)

    @property
    def assumed_sigma_arcsec(self) -> float:
        s = self.identify.assumed_sigma_arcsec
        return float(self.centroid_noise.sigma_arcsec if s is None else s)

    @property
    def epsilon_arcsec(self) -> float:
        """Half width of the identification range searches (ε = epsilon_factor × assumed σ)."""
        return self.identify.epsilon_factor * self.assumed_sigma_arcsec

    @property
    def has_aberration(self) -> bool:
        """Whether frames render stellar aberration (``[observer]`` gives a time and/or a velocity)."""
        return self.observer.obstime_utc is not None or self.observer.velocity_kms is not None

    @property
    def obstime_utc(self) -> str | None:
        """The ``[observer]`` observation time as normalised ISO 8601 UTC text, or None."""
        t = self.observer.obstime_utc
        return None if t is None else format_obstime(t)

    def observer_velocity_kms(self):
        """The observer's velocity w.r.t. the barycentre, (3,) km/s in ICRS axes, or None without aberration.

        Earth's velocity at ``[observer] obstime_utc`` (needs astropy) plus ``velocity_kms``; with
        only ``velocity_kms``, that velocity alone (see :mod:`startrack.aberration`).
        """
        o = self.observer
        if o.obstime_utc is not None:
            return observer_velocity_kms(o.obstime_utc, o.velocity_kms)
        if o.velocity_kms is not None:
            return np.array(o.velocity_kms, float)
        return None

    @property
    def is_sequence(self) -> bool:
        """True when ``[sequence]`` connects the frames (its ``frame_interval_s`` is given)."""
        return self.sequence.frame_interval_s is not None

    @property
    def max_rate_deg_s(self) -> float:
        """Planning bound on the body rate during an exposure, deg/s: ``[motion]``, or the sequence's rate + 4σ."""
        if not self.is_sequence:
            return math.hypot(*self.motion.angular_rate_deg_per_s)
        q = self.sequence
        return math.hypot(*(q.body_rate_deg_s or (0.0, 0.0, 0.0))) + 4.0 * math.sqrt(3.0) * (q.rate_noise_deg_s or 0.0)

    def sequence_rates_deg_s(self, count: int, seed: int | None = None) -> np.ndarray:
        """Body rate (count, 3) of frames 0 … count-1 of the ``[sequence]``, deg/s, camera axes.

        Frame ``i``'s rate is ``body_rate_deg_s`` plus Gaussian noise of ``rate_noise_deg_s`` per axis
        drawn from ``numpy.random.default_rng([seed, i, 1])`` (``seed``: default ``[frames] seed``).
        """
        if not self.is_sequence:
            raise ValueError(f"{self.source}: the scene has no [sequence] frame_interval_s: its frames are independent")
        if int(count) < 0:
            raise ValueError(f"count must be >= 0, got {count}")
        q = self.sequence
        seed = self.frames.seed if seed is None else int(seed)
        base = np.array(q.body_rate_deg_s or (0.0, 0.0, 0.0), float)
        sigma = float(q.rate_noise_deg_s or 0.0)
        out = np.tile(base, (int(count), 1))
        if sigma > 0:
            for i in range(int(count)):
                out[i] += np.random.default_rng([seed, i, 1]).normal(0.0, sigma, 3)
        return out

    def nominal_camera(self) -> Camera:
        """The camera the tracker's software believes in: a pinhole, or the ``cameramodel`` file's camera."""
        c = self.camera
        if c.cameramodel is not None:
            return read_camera_model(c.cameramodel)
        return Camera.pinhole(self.focal_length_px, c.width_px, c.height_px, c.cx_px, c.cy_px)

    def actual_camera(self) -> Camera:
        """The camera that images the sky: f + δf, principal point + (δx, δy), optional distortion.

        With a ``cameramodel`` the file's lens model and distortion are kept (fx and fy scaled
        together to f + δf); ``[perturbation] distortion`` is allowed only on a pinhole model.
        """
        nom = self.nominal_camera()
        dx, dy = self.delta_xy_px
        if self.camera.cameramodel is not None:
            cam = nom.with_pinhole_terms(self.focal_length_px + self.delta_f_px, nom.cx_px + dx, nom.cy_px + dy)
            if not self.perturbation.distortion:
                return cam
            return Camera.pinhole(
                cam.fx_px,
                cam.width_px,
                cam.height_px,
                cam.cx_px,
                cam.cy_px,
                list(self.perturbation.distortion),
                fy_px=cam.fy_px,
            )
        return Camera.pinhole(
            self.focal_length_px + self.delta_f_px,
            nom.width_px,
            nom.height_px,
            nom.cx_px + dx,
            nom.cy_px + dy,
            distortion=list(self.perturbation.distortion) or None,
        )

    def load_catalog(self, render: bool = False):
        """The scene's Hipparcos-2 catalogue: the tracker's (``mag_limit``) or, with ``render``, the rendered one."""
        from startrack.catalog import load_catalog

        lim = self.render_mag_limit if render else self.catalog.mag_limit
        return load_catalog(mag_limit=lim, epoch_jyear=self.catalog.epoch_jyear)

    def with_frames(self, count: int | None = None, seed: int | None = None) -> Scene:
        """A copy with another frame count and/or seed (validated)."""
        fr = self.frames
        new = {"count": fr.count if count is None else count, "seed": fr.seed if seed is None else seed}
        checked = _build_section("frames", FramesSpec, new, f"{self.source} (command line)")
        return replace(self, frames=checked)

    def with_section(self, name: str, **values) -> Scene:
        """A copy with keys of section ``name`` changed (validated like a file)."""
        cls = SECTIONS[name]
        old = _section_as_dict(getattr(self, name))
        old.update(values)
        s = _build_section(name, cls, old, f"{self.source} (override)")
        new = replace(self, **{name: s})
        _check_scene(new, f"{self.source} (override)")
        return new

    def hot_pixel_map(self) -> tuple[np.ndarray, np.ndarray]:
        """``(flat_index (M,) int64, e_per_s (M,))`` of the ``[sensor] hot_pixel_map`` file (empty without one).

        Flat indices are ``y * W + x``, sorted and unique (rows naming one pixel twice are summed).
        """
        path = self.sensor.hot_pixel_map
        if path is None:
            return np.zeros(0, np.int64), np.zeros(0)
        return read_hot_pixel_map(path, self.camera.width_px, self.camera.height_px)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The scene as TOML-ready tables (keys left at None, and newer keys at their default, are omitted)."""
        out = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            d = {
                f.name: getattr(sec, f.name)
                for f in fields(sec)
                if not (f.metadata["omit_default"] and getattr(sec, f.name) == _default_of(f))
            }
            if name == "sequence" and all(v is None for v in d.values()):
                continue  # scenes without a sequence read and write as before the section existed
            table = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if v is not None}
            if table or d:
                out[name] = table
        return out

    def to_toml(self) -> str:
        """TOML text that :func:`parse_scene` reads back to an equal scene."""
        lines = [f"# startrack scene (written by startrack; source: {self.source})"]
        for name, table in self.to_dict().items():
            lines.append(f"\n[{name}]")
            for k, v in table.items():
                lines.append(f"{k} = {_toml_value(v)}")
        return "\n".join(lines) + "\n"


def _default_of(f):
    """The default of a schema field (its factory's value for a list)."""
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def _exclusive(where: str, section: str, obj, a: str, b: str):
    if getattr(obj, a) is not None and getattr(obj, b) is not None:
        raise ValueError(
            f"{where}: [{section}] give {a} or {b}, not both (got {a} = {getattr(obj, a)!r}, {b} = {getattr(obj, b)!r})"
        )


def _check_camera(s: Scene, where: str) -> None:
    """``[camera]``: the imager size, and one way of giving the focal length (keys, or a cameramodel)."""
    c = s.camera
    for key in ("width_px", "height_px"):
        if getattr(c, key) is None:
            raise ValueError(f"{where}: [camera] {key} is required (or a cameramodel that gives it)")
    if c.cameramodel is not None:
        _check_camera_model(s, where)
        return
    has_mm = c.focal_length_mm is not None or c.pixel_pitch_mm is not None
    if c.focal_length_px is not None and has_mm:
        raise ValueError(f"{where}: [camera] give focal_length_px, or focal_length_mm and pixel_pitch_mm, not both")
    if c.focal_length_px is None and (c.focal_length_mm is None or c.pixel_pitch_mm is None):
        raise ValueError(
            f"{where}: [camera] needs focal_length_mm and pixel_pitch_mm (both), or focal_length_px, or cameramodel"
        )
    for key, size in (("cx_px", c.width_px), ("cy_px", c.height_px)):
        v = getattr(c, key)
        if v is not None and not (-0.5 <= v <= size - 0.5):
            raise ValueError(
                f"{where}: [camera] {key} = {v!r} is not allowed: expected a number in "
                f"[-0.5, {size - 0.5}] (on the imager)"
            )


def _check_scene(s: Scene, where: str) -> None:
    _check_camera(s, where)
    p = s.perturbation
    _exclusive(where, "perturbation", p, "delta_f_px", "delta_f_fraction")
    _exclusive(where, "perturbation", p, "delta_x_px", "delta_x_fraction")
    _exclusive(where, "perturbation", p, "delta_y_px", "delta_y_fraction")
    if s.focal_length_px + s.delta_f_px <= 0:
        raise ValueError(
            f"{where}: [perturbation] delta_f_px = {s.delta_f_px!r} makes the actual focal length "
            f"<= 0 (nominal {s.focal_length_px:.6g} px)"
        )
    g = s.background.gradient_fraction
    if abs(g[0]) + abs(g[1]) > 2:
        raise ValueError(
            f"{where}: [background] gradient_fraction = {list(g)!r} is not allowed: "
            "expected |gx| + |gy| <= 2 (the sky rate would go negative)"
        )
    a = s.attitude
    n = {len(a.ra_deg), len(a.dec_deg), len(a.roll_deg)}
    if a.mode == "fixed":
        if len(n) != 1 or 0 in n:
            raise ValueError(
                f'{where}: [attitude] mode = "fixed" needs ra_deg, dec_deg and roll_deg lists of '
                f"one equal, non-zero length (got {len(a.ra_deg)}, {len(a.dec_deg)}, {len(a.roll_deg)})"
            )
    elif n != {0}:
        raise ValueError(
            f'{where}: [attitude] ra_deg/dec_deg/roll_deg are only used with mode = "fixed" (mode is {a.mode!r})'
        )
    o = s.optics
    if o.psf_halo_fraction > 0 and o.psf_halo_sigma_px < o.psf_sigma_px:
        raise ValueError(
            f"{where}: [optics] psf_halo_sigma_px = {o.psf_halo_sigma_px!r} is narrower than the core's "
            f"psf_sigma_px = {o.psf_sigma_px!r}: the halo (psf_halo_fraction > 0) must be at least as wide"
        )
    ph = s.photometry
    if ph.faint_slope > 0 and ph.faint_knee_e <= 0:
        raise ValueError(
            f"{where}: [photometry] faint_slope = {ph.faint_slope!r} needs faint_knee_e > 0 (the star flux, "
            "electrons, below which faint stars lose light)"
        )
    if s.output.channel_noise_correlation < 1 and not s.output.rgb:
        raise ValueError(
            f"{where}: [output] channel_noise_correlation = {s.output.channel_noise_correlation!r} needs rgb = true "
            "(the colour channels whose noise it correlates)"
        )
    lo, hi = s.spike_mag_range
    if lo > hi:
        raise ValueError(f"{where}: [false_stars] mag_min = {lo!r} is fainter than mag_max = {hi!r}")
    if s.observer.obstime_utc is not None:
        try:
            parse_obstime(s.observer.obstime_utc)
        except ValueError as exc:
            raise ValueError(f"{where}: [observer] obstime_utc: {exc}") from None
    _check_sequence(s, where)
    _check_output(s, where)
    _check_memory(s, where)


def _check_sequence(s: Scene, where: str) -> None:
    """``[sequence]``: its rate keys need ``frame_interval_s``, and ``[motion]`` must not give a second rate."""
    q = s.sequence
    if not s.is_sequence:
        given = [k for k in ("body_rate_deg_s", "rate_noise_deg_s") if getattr(q, k) is not None]
        if given:
            raise ValueError(
                f"{where}: [sequence] {', '.join(given)} needs frame_interval_s (the time between frames, s > 0)"
            )
        return
    if any(s.motion.angular_rate_deg_per_s):
        raise ValueError(
            f"{where}: [motion] angular_rate_deg_per_s = {list(s.motion.angular_rate_deg_per_s)!r} "
            "is not allowed with [sequence]: give the rate as [sequence] body_rate_deg_s (the smear "
            "follows the sequence's rate)"
        )


def _fov_fraction(s: Scene) -> float:
    """Fraction of the sphere the actual camera's imager sees (a rectangular pyramid's solid angle / 4π)."""
    f = s.focal_length_px + s.delta_f_px
    a = math.atan(s.camera.width_px / (2.0 * f))
    b = math.atan(s.camera.height_px / (2.0 * f))
    return 4.0 * math.asin(math.sin(a) * math.sin(b)) / (4.0 * math.pi)


def expected_stars_per_frame(s: Scene, n_catalog: int | None = None) -> float:
    """Planning bound on the catalogue stars in one rendered frame.

    ``n_catalog`` stars with Hp <= ``render_mag_limit`` (default: counted in Hipparcos-2)
    spread over the sphere, times :data:`SKY_DENSITY_FACTOR` for the densest field, capped
    at the catalogue.
    """
    if n_catalog is None:
        from startrack.catalog import load_raw_catalog

        n_catalog = int(sum(load_raw_catalog()["mag"] <= s.render_mag_limit))
    return float(min(n_catalog, SKY_DENSITY_FACTOR * n_catalog * _fov_fraction(s)))


def render_star_bytes(s: Scene, n_stars: float) -> float:
    """Bytes that drawing ``n_stars`` stars (PSF stamps, smear steps, truth) needs (planning); with a halo
    (``[optics] psf_halo_fraction`` > 0) its stamps and smear steps too."""
    o = s.optics
    growth = 1.0 + max(0.0, o.psf_sigma_radial_fraction)
    widest = growth / math.sqrt(1.0 - o.psf_ellipticity)  # σ_major / σ
    rate_rad = math.radians(s.max_rate_deg_s)
    f = s.focal_length_px + s.delta_f_px
    smear_px = rate_rad * s.sensor.exposure_s * max(f, math.hypot(s.camera.width_px, s.camera.height_px) / 2)

    def stamp_px(sigma_px: float, step_sigma_px: float) -> float:
        side = 2 * max(2, math.ceil(5.0 * sigma_px)) + 1
        return side * side * min(512, max(1, math.ceil(smear_px / (0.25 * step_sigma_px))))

    px = stamp_px(max(o.psf_sigma_px, s.spike_sigma_px) * widest, o.psf_sigma_px)
    if o.psf_halo_fraction > 0:
        px += stamp_px(o.psf_halo_sigma_px * growth, o.psf_halo_sigma_px)
    n = n_stars + s.false_stars.max_count
    return n * (px * RENDER_BYTES_PER_STAMP_PX + TRUTH_BYTES_PER_STAR)


def _check_memory(s: Scene, where: str) -> None:
    """Refuse a scene whose frames would need more memory than the budget of :mod:`startrack.limits`."""
    c = s.camera
    check_image_size(c.width_px, c.height_px, 1, 2, name=f"{where}: [camera] width_px x height_px")
    limit = budget_bytes()
    if render_star_bytes(s, expected_stars_per_frame(s, HIPPARCOS_STARS)) <= limit:
        return  # even every Hipparcos star in the densest field fits: no need to count
    n = expected_stars_per_frame(s)
    need = render_star_bytes(s, n)
    if need > limit:
        key = "render_mag_limit" if s.catalog.render_mag_limit is not None else "mag_limit"
        raise ValueError(
            f"{where}: [catalog] {key} = {s.render_mag_limit:g} would draw up to ~{n:.3g} stars a frame "
            f"(field of view {100 * _fov_fraction(s):.2g} % of the sky), which need ~"
            f"{format_bytes(need)} to render, over {budget_text()}: lower {key}, the PSF size "
            f"or the motion smear"
        )


def parse_scene(text: str, source: str = "<string>") -> Scene:
    """Validate TOML ``text`` into a :class:`Scene`; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: not valid TOML: {exc}") from exc
    for name, table in data.items():
        if name not in SECTIONS:
            raise ValueError(f"{source}: unknown section [{name}]; allowed sections: {', '.join(SECTIONS)}")
        if not isinstance(table, dict):
            raise ValueError(f"{source}: {name} must be a [{name}] table, got {table!r}")
    if "camera" not in data:
        raise ValueError(f"{source}: the [camera] section is required")
    sections = {name: _build_section(name, cls, data.get(name, {}), source) for name, cls in SECTIONS.items()}
    _resolve_files(sections, source)
    scene = Scene(**sections, source=str(source))
    _check_scene(scene, source)
    return scene


def packaged_scenes() -> list[str]:
    """Names of the scenes shipped in the package: ``demo``, ``paper/test1`` ..., ``sequence/slow`` ..."""
    root = resources.files("startrack.scenes")
    names = [p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")]
    for sub in ("paper", "sequence"):
        names += [f"{sub}/" + p.name[:-5] for p in root.joinpath(sub).iterdir() if p.name.endswith(".toml")]
    return sorted(names)


def load_scene(path_or_name="demo") -> Scene:
    """Load a scene file, or a packaged scene by name (``"demo"``, ``"paper/test7"``).

    Precedence: an existing *file* at ``path_or_name`` wins; a packaged scene of that name is used
    only when no such file exists (a folder of that name, e.g. ``./demo/``, does not hide the
    packaged ``demo``). The returned scene's ``source`` says which was used: the file's path, or
    ``startrack.scenes:NAME.toml``.

    Raises ``FileNotFoundError`` for a missing file (or a folder that is no packaged name),
    ``ValueError`` for an invalid one.
    """
    p = Path(path_or_name)
    if p.is_file():
        return parse_scene(p.read_text(encoding="utf-8"), str(p))
    if not p.is_absolute():
        name = str(path_or_name).replace("\\", "/").removesuffix(".toml").removeprefix("scenes/")
        res = resources.files("startrack.scenes").joinpath(*(name + ".toml").split("/"))
        if res.is_file():
            return parse_scene(res.read_text(encoding="utf-8"), f"startrack.scenes:{name}.toml")
    if p.is_dir():
        raise FileNotFoundError(f"scene {p} is a folder, expected a .toml file")
    raise FileNotFoundError(f"scene file not found: {p} (packaged scenes: {', '.join(packaged_scenes())})")


__all__ = [
    "Scene",
    "SECTIONS",
    "expected_stars_per_frame",
    "render_star_bytes",
    "load_scene",
    "parse_scene",
    "read_camera_model",
    "read_hot_pixel_map",
    "HOT_PIXEL_MAP_HEADER",
    "packaged_scenes",
    "schema_markdown",
]
