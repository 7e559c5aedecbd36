"""Scene files: the TOML schema of a simulated star tracker, with validation.

A scene names the *nominal* camera (what the tracker's software believes) and
the perturbations that give the *actual* camera (which renders the images), the
sensor, optics, sky background, catalogue limits, attitude sampling, false
stars, motion, the vector-level centroid noise and how many frames to make.

Every section and key is declared once, below, as a dataclass field whose
metadata holds its type, range and documentation; ``docs/scene-format.md`` is
generated from it (:func:`schema_markdown`). Loading is strict: an unknown
section or key, a wrong type or an out-of-range value raises ``ValueError``
naming the file, the key, the value and what is allowed.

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
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

from startrack.camera import Camera
from startrack.limits import budget_bytes, budget_text, check_image_size, format_bytes

_REQUIRED = object()

RENDER_BYTES_PER_STAMP_PX = 72
"""Bytes a rendered star needs per pixel of its PSF stamp and smear step (measured 64 with tracemalloc)."""
TRUTH_BYTES_PER_STAR = 1024
"""Bytes a rendered star takes in the frame's truth (a Python dict, then JSON text)."""
SKY_DENSITY_FACTOR = 3.0
"""Stars in the densest field (the galactic plane) over the sky average, for planning (Hipparcos: ~2-3)."""
HIPPARCOS_STARS = 117955
"""Stars in Hipparcos-2: no scene draws more."""


def _key(default=_REQUIRED, doc: str = "", kind: str = "float", lo=None, hi=None, lo_open=False,
         hi_open=False, choices=None, lengths=None):
    """A schema key: a dataclass field with validation metadata.

    ``kind`` is one of ``float``, ``int``, ``str``, ``floats`` (a list of
    numbers), ``strs``. ``lo``/``hi`` bound numbers (each element of a list);
    ``lengths`` lists the allowed lengths of a list.
    """
    meta = dict(doc=doc, kind=kind, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices,
                lengths=lengths, required=default is _REQUIRED)
    if default is _REQUIRED:
        return field(default=None, metadata=meta)
    if isinstance(default, list):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


# ---- sections -------------------------------------------------------------
@dataclass(frozen=True)
class SceneInfo:
    """[scene]: a name and a description, for reports."""

    name: str = _key("", "short name of the scene", kind="str")
    description: str = _key("", "free text", kind="str")


@dataclass(frozen=True)
class CameraSpec:
    """[camera]: the nominal camera (datasheet values the tracker's software uses).

    Give either ``focal_length_mm`` and ``pixel_pitch_mm``, or ``focal_length_px``.
    """

    width_px: int = _key(doc="imager width (columns)", kind="int", lo=2, hi=65535)
    height_px: int = _key(doc="imager height (rows)", kind="int", lo=2, hi=65535)
    focal_length_mm: float | None = _key(None, "focal length (needs pixel_pitch_mm)", lo=0, lo_open=True,
                                         hi=10000)
    pixel_pitch_mm: float | None = _key(None, "pixel pitch (square pixels)", lo=0, lo_open=True, hi=1)
    focal_length_px: float | None = _key(None, "focal length in pixels (instead of mm and pitch)", lo=0,
                                         lo_open=True, hi=1e7)
    cx_px: float | None = _key(None, "nominal principal point x; default the imager centre (W-1)/2")
    cy_px: float | None = _key(None, "nominal principal point y; default the imager centre (H-1)/2")


@dataclass(frozen=True)
class PerturbationSpec:
    """[perturbation]: how the actual camera differs from the nominal one (paper Eq. 3).

    Focal error: ``delta_f_px`` or ``delta_f_fraction`` (of the nominal focal
    length), not both. Optical-axis (principal point) offset per axis:
    ``delta_x_px`` or ``delta_x_fraction`` (of half the imager width), and
    ``delta_y_px`` or ``delta_y_fraction`` (of half the imager height).
    The actual principal point is the nominal one plus (δx, δy).
    """

    delta_f_px: float | None = _key(None, "focal length error f_actual - f_nominal, px", lo=-1e6, hi=1e6)
    delta_f_fraction: float | None = _key(None, "focal length error as a fraction of f (0.02 = +2 %)",
                                          lo=-0.5, hi=0.5)
    delta_x_px: float | None = _key(None, "optical-axis offset along +x, px", lo=-1e5, hi=1e5)
    delta_y_px: float | None = _key(None, "optical-axis offset along +y (down), px", lo=-1e5, hi=1e5)
    delta_x_fraction: float | None = _key(None, "optical-axis offset along +x as a fraction of half the width",
                                          lo=-1, hi=1)
    delta_y_fraction: float | None = _key(None, "optical-axis offset along +y as a fraction of half the height",
                                          lo=-1, hi=1)
    distortion: tuple = _key([], "OPENCV distortion of the actual camera: k1, k2, p1, p2[, k3[, k4, k5, k6]] "
                             "(empty: pinhole)", kind="floats", lo=-10, hi=10, lengths=(0, 4, 5, 8))


@dataclass(frozen=True)
class SensorSpec:
    """[sensor]: detector and read-out.

    A star of magnitude m yields ``zero_point_photons_per_s * quantum_efficiency
    * 10**(-0.4 m) * exposure_s`` electrons. Pixel values are ADU:
    ``round(e / gain_e_per_adu + bias_adu)`` with the collected charge clipped at
    ``full_well_e`` and the result clipped to ``[0, 2**bit_depth - 1]``.
    """

    exposure_s: float = _key(0.1, "exposure time, s", lo=0, lo_open=True, hi=3600)
    zero_point_photons_per_s: float = _key(6.0e6, "photons/s reaching the detector from an Hp = 0 star",
                                           lo=0, lo_open=True, hi=1e15)
    quantum_efficiency: float = _key(0.6, "electrons per photon", lo=0, lo_open=True, hi=1)
    read_noise_e: float = _key(10.0, "read noise, electrons rms", lo=0, hi=1e4)
    dark_current_e_per_s: float = _key(5.0, "dark current, electrons/s/pixel", lo=0, hi=1e7)
    gain_e_per_adu: float = _key(5.0, "electrons per ADU", lo=0, lo_open=True, hi=1e5)
    bias_adu: float = _key(100.0, "bias (offset) level, ADU", lo=0, hi=65535)
    bit_depth: int = _key(12, "ADC bits; values are clipped to 2**bit_depth - 1", kind="int", lo=8, hi=16)
    full_well_e: float = _key(20000.0, "full-well capacity, electrons (saturation)", lo=0, lo_open=True, hi=1e8)
    hot_pixel_count: int = _key(0, "number of hot pixels (fixed positions for a given hot_pixel_seed)",
                                kind="int", lo=0, hi=100000)
    hot_pixel_e_per_s: float = _key(2000.0, "extra dark current of a hot pixel, electrons/s", lo=0, hi=1e9)
    hot_pixel_seed: int = _key(1, "seed of the hot-pixel positions (a property of the sensor, not the frame)",
                               kind="int", lo=0, hi=2**63 - 1)


@dataclass(frozen=True)
class OpticsSpec:
    """[optics]: the point spread function (pixel-integrated circular Gaussian)."""

    psf_sigma_px: float = _key(1.0, "PSF standard deviation, px", lo=0.05, hi=50)


@dataclass(frozen=True)
class BackgroundSpec:
    """[background]: sky and stray light.

    The rate at pixel (x, y) is ``sky_e_per_s * (1 + gx (x/(W-1) - 1/2) + gy (y/(H-1) - 1/2))``
    with ``gradient_fraction = [gx, gy]`` (|gx| + |gy| <= 2 keeps it >= 0).
    """

    sky_e_per_s: float = _key(2.0, "mean sky background, electrons/s/pixel", lo=0, hi=1e9)
    gradient_fraction: tuple = _key([0.0, 0.0], "linear gradient [gx, gy]: relative change across the imager",
                                    kind="floats", lo=-2, hi=2, lengths=(2,))


@dataclass(frozen=True)
class CatalogSpec:
    """[catalog]: Hipparcos-2 star selection.

    ``mag_limit`` is the tracker's catalogue (what identification databases
    hold); ``render_mag_limit`` (default: ``mag_limit``) is how faint the
    renderer draws stars, so that images may hold stars the database lacks.
    """

    mag_limit: float = _key(6.0, "faintest Hp magnitude in the tracker's catalogue", lo=-2, hi=12)
    render_mag_limit: float | None = _key(None, "faintest Hp magnitude rendered (default mag_limit)", lo=-2, hi=12)
    epoch_jyear: float = _key(2025.0, "Julian epoch of the star positions (proper motion applied)", lo=1900,
                              hi=2200)


@dataclass(frozen=True)
class AttitudeSpec:
    """[attitude]: the true attitude of each frame.

    ``mode = "random"``: uniform on SO(3), drawn from the frame's generator.
    ``mode = "fixed"``: boresight RA/Dec and roll (tetra3's roll, see
    startrack.attitude) from the lists; frame i uses entry ``i % len``.
    """

    mode: str = _key("random", "random or fixed", kind="str", choices=("random", "fixed"))
    ra_deg: tuple = _key([], "boresight right ascensions (fixed mode)", kind="floats", lo=-360, hi=360)
    dec_deg: tuple = _key([], "boresight declinations (fixed mode)", kind="floats", lo=-90, hi=90)
    roll_deg: tuple = _key([], "rolls (fixed mode)", kind="floats", lo=-360, hi=360)


@dataclass(frozen=True)
class FalseStarSpec:
    """[false_stars]: spikes, false point sources: U[0, max_count] per frame as in the paper.

    Placed uniformly on the imager with a magnitude uniform in
    [mag_min, mag_max]; rendered with ``sigma_px`` (default the PSF's, so that
    they pass a centroider like stars do).
    """

    max_count: int = _key(0, "spikes per frame are drawn from U[0, max_count] (integers)", kind="int", lo=0,
                          hi=10000)
    mag_min: float = _key(1.0, "brightest spike magnitude", lo=-2, hi=20)
    mag_max: float | None = _key(None, "faintest spike magnitude (default render_mag_limit)", lo=-2, hi=20)
    sigma_px: float | None = _key(None, "spike blob standard deviation, px (default psf_sigma_px)", lo=0.05, hi=50)


@dataclass(frozen=True)
class MotionSpec:
    """[motion]: body rate during the exposure (motion smear).

    The camera turns at ``angular_rate_deg_per_s`` (camera-frame axes) about the
    attitude of the frame, which is the attitude at mid-exposure; truth pixel
    positions are at mid-exposure.
    """

    angular_rate_deg_per_s: tuple = _key([0.0, 0.0, 0.0], "camera-frame rate [wx, wy, wz], deg/s",
                                         kind="floats", lo=-90, hi=90, lengths=(3,))


@dataclass(frozen=True)
class CentroidNoiseSpec:
    """[centroid_noise]: the paper's vector-level centroid error (Eq. 2), used without pixels."""

    sigma_arcsec: float = _key(10.0, "1-sigma angular centroid error", lo=0, hi=3600)


@dataclass(frozen=True)
class IdentifySpec:
    """[identify]: tolerances the identification assumes (the paper's ε = 3σ, Table 4's sweep)."""

    assumed_sigma_arcsec: float | None = _key(None, "sigma the star-ID assumes (default centroid_noise.sigma_arcsec)",
                                              lo=0, lo_open=True, hi=3600)
    epsilon_factor: float = _key(3.0, "range-search half width ε = epsilon_factor * assumed sigma", lo=0,
                                 lo_open=True, hi=100)


@dataclass(frozen=True)
class FramesSpec:
    """[frames]: how many frames and the seed of every random draw."""

    count: int = _key(10, "number of frames", kind="int", lo=1, hi=10_000_000)
    seed: int = _key(0, "seed: frame i uses numpy.random.default_rng([seed, i])", kind="int", lo=0,
                     hi=2**63 - 1)


SECTIONS: dict[str, type] = {
    "scene": SceneInfo, "camera": CameraSpec, "perturbation": PerturbationSpec, "sensor": SensorSpec,
    "optics": OpticsSpec, "background": BackgroundSpec, "catalog": CatalogSpec, "attitude": AttitudeSpec,
    "false_stars": FalseStarSpec, "motion": MotionSpec, "centroid_noise": CentroidNoiseSpec,
    "identify": IdentifySpec, "frames": FramesSpec,
}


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
    background: BackgroundSpec
    catalog: CatalogSpec
    attitude: AttitudeSpec
    false_stars: FalseStarSpec
    motion: MotionSpec
    centroid_noise: CentroidNoiseSpec
    identify: IdentifySpec
    frames: FramesSpec
    source: str = "<string>"

    # ---- resolved values ----------------------------------------------
    @property
    def name(self) -> str:
        return self.scene.name or Path(self.source).stem

    @property
    def focal_length_px(self) -> float:
        """Nominal focal length, px."""
        c = self.camera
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

    def nominal_camera(self) -> Camera:
        """The camera the tracker's software believes in (pinhole)."""
        c = self.camera
        return Camera.pinhole(self.focal_length_px, c.width_px, c.height_px, c.cx_px, c.cy_px)

    def actual_camera(self) -> Camera:
        """The camera that images the sky: f + δf, principal point + (δx, δy), optional distortion."""
        nom = self.nominal_camera()
        dx, dy = self.delta_xy_px
        return Camera.pinhole(self.focal_length_px + self.delta_f_px, nom.width_px, nom.height_px,
                              nom.cx_px + dx, nom.cy_px + dy, distortion=list(self.perturbation.distortion) or None)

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

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The scene as TOML-ready tables (keys left at None are omitted)."""
        out = {}
        for name in SECTIONS:
            d = _section_as_dict(getattr(self, name))
            out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items() if v is not None}
        return out

    def to_toml(self) -> str:
        """TOML text that :func:`parse_scene` reads back to an equal scene."""
        lines = [f"# startrack scene (written by startrack; source: {self.source})"]
        for name, table in self.to_dict().items():
            lines.append(f"\n[{name}]")
            for k, v in table.items():
                lines.append(f"{k} = {_toml_value(v)}")
        return "\n".join(lines) + "\n"


def _section_as_dict(obj) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


# ---- validation ---------------------------------------------------------------
def _allowed_text(meta) -> str:
    kind = meta["kind"]
    if meta["choices"]:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    base = {"float": "a number", "int": "an integer", "str": "a string", "floats": "a list of numbers",
            "strs": "a list of strings"}[kind]
    lo, hi = (None if v is None else (f"{v:g}" if isinstance(v, float) else str(v)) for v in (meta["lo"], meta["hi"]))
    rng = ""
    if lo is not None and hi is not None:
        rng = f" in {'(' if meta['lo_open'] else '['}{lo}, {hi}{')' if meta['hi_open'] else ']'}"
    elif lo is not None:
        rng = f" {'>' if meta['lo_open'] else '>='} {lo}"
    elif hi is not None:
        rng = f" {'<' if meta['hi_open'] else '<='} {hi}"
    if kind == "floats":
        ln = meta["lengths"]
        lens = f" of length {' or '.join(str(n) for n in ln)}" if ln else ""
        return f"{base}{lens}" + (f", each{rng}" if rng else "")
    return base + rng


def _in_range(x: float, meta) -> bool:
    if not math.isfinite(x):
        return False
    lo, hi = meta["lo"], meta["hi"]
    if lo is not None and (x <= lo if meta["lo_open"] else x < lo):
        return False
    if hi is not None and (x >= hi if meta["hi_open"] else x > hi):
        return False
    return True


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_value(section: str, key: str, value, meta, where: str):
    kind = meta["kind"]

    def bad():
        return ValueError(f"{where}: [{section}] {key} = {value!r} is not allowed: expected {_allowed_text(meta)}")

    if kind == "float":
        if not _is_number(value) or not _in_range(float(value), meta):
            raise bad()
        return float(value)
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool) or not _in_range(value, meta):
            raise bad()
        return int(value)
    if kind == "str":
        if not isinstance(value, str) or (meta["choices"] and value not in meta["choices"]):
            raise bad()
        return value
    if kind == "floats":
        if not isinstance(value, (list, tuple)) or not all(_is_number(x) and _in_range(float(x), meta) for x in value):
            raise bad()
        if meta["lengths"] and len(value) not in meta["lengths"]:
            raise bad()
        return tuple(float(x) for x in value)
    raise AssertionError(kind)  # pragma: no cover


def _build_section(name: str, cls, table: dict, where: str):
    flds = {f.name: f for f in fields(cls)}
    for key in table:
        if key not in flds:
            raise ValueError(f"{where}: unknown key {key!r} in [{name}]; allowed keys: {', '.join(flds)}")
    values = {}
    for key, f in flds.items():
        meta = f.metadata
        if key in table and table[key] is not None:
            values[key] = _check_value(name, key, table[key], meta, where)
        elif meta["required"]:
            raise ValueError(f"{where}: [{name}] {key} is required: expected {_allowed_text(meta)}")
    return cls(**values)


def _exclusive(where: str, section: str, obj, a: str, b: str):
    if getattr(obj, a) is not None and getattr(obj, b) is not None:
        raise ValueError(f"{where}: [{section}] give {a} or {b}, not both "
                         f"(got {a} = {getattr(obj, a)!r}, {b} = {getattr(obj, b)!r})")


def _check_scene(s: Scene, where: str) -> None:
    c = s.camera
    has_mm = c.focal_length_mm is not None or c.pixel_pitch_mm is not None
    if c.focal_length_px is not None and has_mm:
        raise ValueError(f"{where}: [camera] give focal_length_px, or focal_length_mm and pixel_pitch_mm, not both")
    if c.focal_length_px is None and (c.focal_length_mm is None or c.pixel_pitch_mm is None):
        raise ValueError(f"{where}: [camera] needs focal_length_mm and pixel_pitch_mm (both), or focal_length_px")
    for key, size in (("cx_px", c.width_px), ("cy_px", c.height_px)):
        v = getattr(c, key)
        if v is not None and not (-0.5 <= v <= size - 0.5):
            raise ValueError(f"{where}: [camera] {key} = {v!r} is not allowed: expected a number in "
                             f"[-0.5, {size - 0.5}] (on the imager)")
    p = s.perturbation
    _exclusive(where, "perturbation", p, "delta_f_px", "delta_f_fraction")
    _exclusive(where, "perturbation", p, "delta_x_px", "delta_x_fraction")
    _exclusive(where, "perturbation", p, "delta_y_px", "delta_y_fraction")
    if s.focal_length_px + s.delta_f_px <= 0:
        raise ValueError(f"{where}: [perturbation] delta_f_px = {s.delta_f_px!r} makes the actual focal length "
                         f"<= 0 (nominal {s.focal_length_px:.6g} px)")
    g = s.background.gradient_fraction
    if abs(g[0]) + abs(g[1]) > 2:
        raise ValueError(f"{where}: [background] gradient_fraction = {list(g)!r} is not allowed: "
                         "expected |gx| + |gy| <= 2 (the sky rate would go negative)")
    a = s.attitude
    n = {len(a.ra_deg), len(a.dec_deg), len(a.roll_deg)}
    if a.mode == "fixed":
        if len(n) != 1 or 0 in n:
            raise ValueError(f"{where}: [attitude] mode = \"fixed\" needs ra_deg, dec_deg and roll_deg lists of "
                             f"one equal, non-zero length (got {len(a.ra_deg)}, {len(a.dec_deg)}, {len(a.roll_deg)})")
    elif n != {0}:
        raise ValueError(f"{where}: [attitude] ra_deg/dec_deg/roll_deg are only used with mode = \"fixed\" "
                         f"(mode is {a.mode!r})")
    lo, hi = s.spike_mag_range
    if lo > hi:
        raise ValueError(f"{where}: [false_stars] mag_min = {lo!r} is fainter than mag_max = {hi!r}")
    _check_memory(s, where)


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
    """Bytes that drawing ``n_stars`` stars (PSF stamps, smear steps, truth) needs (planning)."""
    sigma = max(s.optics.psf_sigma_px, s.spike_sigma_px)
    side = 2 * max(2, math.ceil(5.0 * sigma)) + 1
    rate_rad = math.radians(math.hypot(*s.motion.angular_rate_deg_per_s))
    f = s.focal_length_px + s.delta_f_px
    smear_px = rate_rad * s.sensor.exposure_s * max(f, math.hypot(s.camera.width_px, s.camera.height_px) / 2)
    steps = min(512, max(1, math.ceil(smear_px / (0.25 * s.optics.psf_sigma_px))))
    n = n_stars + s.false_stars.max_count
    return n * (side * side * steps * RENDER_BYTES_PER_STAMP_PX + TRUTH_BYTES_PER_STAR)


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
        raise ValueError(f"{where}: [catalog] {key} = {s.render_mag_limit:g} would draw up to ~{n:.3g} stars a frame "
                         f"(field of view {100 * _fov_fraction(s):.2g} % of the sky), which need ~"
                         f"{format_bytes(need)} to render, over {budget_text()}: lower {key}, the PSF size "
                         f"or the motion smear")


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
    scene = Scene(**sections, source=str(source))
    _check_scene(scene, source)
    return scene


def packaged_scenes() -> list[str]:
    """Names of the scenes shipped in the package: ``demo``, ``paper/test1`` ..."""
    root = resources.files("startrack.scenes")
    names = [p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml")]
    names += ["paper/" + p.name[:-5] for p in root.joinpath("paper").iterdir() if p.name.endswith(".toml")]
    return sorted(names)


def load_scene(path_or_name="demo") -> Scene:
    """Load a scene file, or a packaged scene by name (``"demo"``, ``"paper/test7"``).

    Raises ``FileNotFoundError`` for a missing file, ``ValueError`` for an invalid one.
    """
    p = Path(path_or_name)
    if p.is_file():
        return parse_scene(p.read_text(encoding="utf-8"), str(p))
    if p.is_dir():
        raise FileNotFoundError(f"scene {p} is a folder, expected a .toml file")
    if not p.is_absolute():
        name = str(path_or_name).replace("\\", "/").removesuffix(".toml").removeprefix("scenes/")
        res = resources.files("startrack.scenes").joinpath(*(name + ".toml").split("/"))
        if res.is_file():
            return parse_scene(res.read_text(encoding="utf-8"), f"startrack.scenes:{name}.toml")
    raise FileNotFoundError(f"scene file not found: {p} (packaged scenes: {', '.join(packaged_scenes())})")


# ---- documentation --------------------------------------------------------------
def schema_markdown() -> str:
    """The scene-format reference (``docs/scene-format.md``), generated from the schema."""
    out = ["# Scene files (`startrack simulate SCENE.toml`)", "",
           "<!-- generated by startrack.scene.schema_markdown(); edit the schema, not this file -->", "",
           "A scene is a TOML file. Every section is optional except `[camera]`; a key left out takes its "
           "default. An unknown section or key, a wrong type or an out-of-range value is an error that names "
           "the file, the key, the value and what is allowed. Packaged scenes: `demo` (the default of "
           "`startrack simulate`) and `paper/test1` ... `paper/test8` (the paper's Table 2 camera and "
           "its eight tests).", "",
           "Pixels are (x, y), x right, y down, (0, 0) the centre of the top-left pixel. The *nominal* camera "
           "is what the tracker's software believes; the *actual* camera renders the images: focal length "
           "f + δf, principal point (cx + δx, cy + δy), optional OPENCV distortion.", ""]
    for name, cls in SECTIONS.items():
        doc = (cls.__doc__ or "").strip()
        head, _, rest = doc.partition("\n")
        out.append(f"## `[{name}]`")
        out.append("")
        head = head.split(":", 1)[1].strip() if ":" in head else head
        out.append(head[:1].upper() + head[1:])
        if rest.strip():
            out.append("")
            out.append(" ".join(line.strip() for line in rest.strip().splitlines()))
        out.append("")
        out.append("| key | type / allowed | default | meaning |")
        out.append("|---|---|---|---|")
        for f in fields(cls):
            m = f.metadata
            if m["required"]:
                default = "required"
            elif f.default is not dataclasses.MISSING:
                default = "—" if f.default is None else f"`{_toml_value(f.default)}`"
            else:
                default = f"`{_toml_value(list(f.default_factory()))}`"
            out.append(f"| `{f.name}` | {_allowed_text(m)} | {default} | {m['doc']} |")
        out.append("")
    demo = resources.files("startrack.scenes").joinpath("demo.toml").read_text(encoding="utf-8")
    out += ["## Example: the packaged demo scene (`scenes/demo.toml`)", "", "```toml", demo.strip(), "```", "",
            "## What `startrack simulate` writes", "",
            "See `startrack.frames`: one folder per run, every file written atomically.", "", "```text"]
    from startrack import frames
    body = frames.__doc__.split("A frame folder holds::", 1)[1].split("Every file is written", 1)[0]
    out += [line[4:] if line.startswith("    ") else line for line in body.strip("\n").splitlines()]
    out += ["```", ""]
    return "\n".join(out)


__all__ = ["Scene", "SECTIONS", "expected_stars_per_frame", "render_star_bytes",
           "load_scene", "parse_scene", "packaged_scenes", "schema_markdown"]
