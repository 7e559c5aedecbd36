"""The scene schema: every section and key of a scene file, with its type, range and documentation.

Each section is a frozen dataclass whose fields carry validation metadata
(:func:`startrack.scene_keys._key`; the imaging sections ``[optics]``, ``[vignetting]``,
``[photometry]`` and ``[output]`` are declared in :mod:`startrack.scene_optics`); :data:`SECTIONS`
maps TOML table names to them. This module
checks single values and builds sections from TOML tables
(:func:`_build_section`), writes values back as TOML (:func:`_toml_value`) and
generates the scene-format reference ``docs/scene-format.md``
(:func:`schema_markdown`). Cross-key checks, loading and the :class:`Scene`
itself are in :mod:`startrack.scene`, which re-exports the public names here.

Conventions (docs/architecture.md): pixels (x, y) with (0, 0) the centre of the
top-left pixel; the imager centre is ((W-1)/2, (H-1)/2).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from importlib import resources
from typing import Any

from startrack.scene_keys import _REQUIRED, _key  # noqa: F401  (_REQUIRED: re-exported with _key)
from startrack.scene_optics import OpticsSpec, OutputSpec, PhotometrySpec, VignettingSpec


# ---- sections -------------------------------------------------------------
@dataclass(frozen=True)
class SceneInfo:
    """[scene]: a name and a description, for reports."""

    name: str = _key("", "short name of the scene", kind="str")
    description: str = _key("", "free text", kind="str")


@dataclass(frozen=True)
class CameraSpec:
    """[camera]: the nominal camera (datasheet values the tracker's software uses).

    Give either ``focal_length_mm`` and ``pixel_pitch_mm``, or ``focal_length_px``, or
    ``cameramodel``: an mrcal ``.cameramodel`` file (path relative to the scene file) whose lens
    model, distortion, focal lengths, principal point and imager size make the nominal camera
    (``width_px``/``height_px`` may then be left out; given, they must match the file).
    ``[perturbation]`` applies on top of either.
    """

    width_px: int = _key(
        None, "imager width (columns); required unless cameramodel gives it", kind="int", lo=2, hi=65535
    )
    height_px: int = _key(
        None, "imager height (rows); required unless cameramodel gives it", kind="int", lo=2, hi=65535
    )
    focal_length_mm: float | None = _key(None, "focal length (needs pixel_pitch_mm)", lo=0, lo_open=True, hi=10000)
    pixel_pitch_mm: float | None = _key(None, "pixel pitch (square pixels)", lo=0, lo_open=True, hi=1)
    focal_length_px: float | None = _key(
        None, "focal length in pixels (instead of mm and pitch)", lo=0, lo_open=True, hi=1e7
    )
    cx_px: float | None = _key(None, "nominal principal point x; default the imager centre (W-1)/2")
    cy_px: float | None = _key(None, "nominal principal point y; default the imager centre (H-1)/2")
    cameramodel: str | None = _key(
        None,
        "mrcal .cameramodel file of the nominal camera (PINHOLE or OPENCV4/5/8/12), relative to the scene "
        "file; instead of focal_length_* and cx_px/cy_px",
        kind="str",
        omit_default=True,
    )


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
    delta_f_fraction: float | None = _key(None, "focal length error as a fraction of f (0.02 = +2 %)", lo=-0.5, hi=0.5)
    delta_x_px: float | None = _key(None, "optical-axis offset along +x, px", lo=-1e5, hi=1e5)
    delta_y_px: float | None = _key(None, "optical-axis offset along +y (down), px", lo=-1e5, hi=1e5)
    delta_x_fraction: float | None = _key(
        None, "optical-axis offset along +x as a fraction of half the width", lo=-1, hi=1
    )
    delta_y_fraction: float | None = _key(
        None, "optical-axis offset along +y as a fraction of half the height", lo=-1, hi=1
    )
    distortion: tuple = _key(
        [],
        "OPENCV distortion of the actual camera: k1, k2, p1, p2[, k3[, k4, k5, k6]] (empty: pinhole)",
        kind="floats",
        lo=-10,
        hi=10,
        lengths=(0, 4, 5, 8),
    )


@dataclass(frozen=True)
class SensorSpec:
    """[sensor]: detector and read-out.

    A star of magnitude m yields ``zero_point_photons_per_s * quantum_efficiency
    * 10**(-0.4 m) * exposure_s`` electrons. Pixel values are ADU:
    ``round(e / gain_e_per_adu + bias_adu)`` with the collected charge clipped at
    ``full_well_e`` and the result clipped to ``[0, 2**bit_depth - 1]``. With
    ``noise_correlation_px`` σ > 0 the shot and read noise are convolved with a pixel-sampled
    Gaussian of that σ normalised to keep each pixel's noise σ (demosaiced, resampled or
    compressed frames: neighbours share noise, so a detection filter sees more of it);
    m×m block means then have ``R_m`` times the variance of white noise's (startrack.render.correlated).
    """

    exposure_s: float = _key(0.1, "exposure time, s", lo=0, lo_open=True, hi=3600)
    zero_point_photons_per_s: float = _key(
        6.0e6, "photons/s reaching the detector from an Hp = 0 star", lo=0, lo_open=True, hi=1e15
    )
    quantum_efficiency: float = _key(0.6, "electrons per photon", lo=0, lo_open=True, hi=1)
    read_noise_e: float = _key(10.0, "read noise, electrons rms", lo=0, hi=1e4)
    dark_current_e_per_s: float = _key(5.0, "dark current, electrons/s/pixel", lo=0, hi=1e7)
    gain_e_per_adu: float = _key(5.0, "electrons per ADU", lo=0, lo_open=True, hi=1e5)
    bias_adu: float = _key(100.0, "bias (offset) level, ADU", lo=0, hi=65535)
    bit_depth: int = _key(12, "ADC bits; values are clipped to 2**bit_depth - 1", kind="int", lo=8, hi=16)
    full_well_e: float = _key(20000.0, "full-well capacity, electrons (saturation)", lo=0, lo_open=True, hi=1e8)
    hot_pixel_count: int = _key(
        0, "number of hot pixels (fixed positions for a given hot_pixel_seed)", kind="int", lo=0, hi=100000
    )
    hot_pixel_e_per_s: float = _key(2000.0, "extra dark current of a hot pixel, electrons/s", lo=0, hi=1e9)
    hot_pixel_seed: int = _key(
        1, "seed of the hot-pixel positions (a property of the sensor, not the frame)", kind="int", lo=0, hi=2**63 - 1
    )
    hot_pixel_map: str | None = _key(
        None,
        "CSV file of measured hot pixels, relative to the scene file: header x_px,y_px,e_per_s, one pixel a "
        "row (integer column and row on the imager, extra dark current e/s >= 0); added to the "
        "hot_pixel_count random ones (rates add where both fall)",
        kind="str",
        omit_default=True,
    )
    noise_correlation_px: float = _key(
        0.0,
        "σ of the Gaussian that correlates the pixel noise between neighbours, px (0: white); every pixel "
        "keeps its noise σ",
        lo=0,
        hi=4,
        omit_default=True,
    )


@dataclass(frozen=True)
class BackgroundSpec:
    """[background]: sky and stray light.

    The rate at pixel (x, y) is ``sky_e_per_s * (1 + gx (x/(W-1) - 1/2) + gy (y/(H-1) - 1/2))``
    with ``gradient_fraction = [gx, gy]`` (|gx| + |gy| <= 2 keeps it >= 0).
    """

    sky_e_per_s: float = _key(2.0, "mean sky background, electrons/s/pixel", lo=0, hi=1e9)
    gradient_fraction: tuple = _key(
        [0.0, 0.0],
        "linear gradient [gx, gy]: relative change across the imager",
        kind="floats",
        lo=-2,
        hi=2,
        lengths=(2,),
    )


@dataclass(frozen=True)
class CatalogSpec:
    """[catalog]: Hipparcos-2 star selection.

    ``mag_limit`` is the tracker's catalogue (what identification databases
    hold); ``render_mag_limit`` (default: ``mag_limit``) is how faint the
    renderer draws stars, so that images may hold stars the database lacks.
    """

    mag_limit: float = _key(6.0, "faintest Hp magnitude in the tracker's catalogue", lo=-2, hi=12)
    render_mag_limit: float | None = _key(None, "faintest Hp magnitude rendered (default mag_limit)", lo=-2, hi=12)
    epoch_jyear: float = _key(2025.0, "Julian epoch of the star positions (proper motion applied)", lo=1900, hi=2200)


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

    max_count: int = _key(0, "spikes per frame are drawn from U[0, max_count] (integers)", kind="int", lo=0, hi=10000)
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

    angular_rate_deg_per_s: tuple = _key(
        [0.0, 0.0, 0.0], "camera-frame rate [wx, wy, wz], deg/s", kind="floats", lo=-90, hi=90, lengths=(3,)
    )


@dataclass(frozen=True)
class CentroidNoiseSpec:
    """[centroid_noise]: the paper's vector-level centroid error (Eq. 2), used without pixels."""

    sigma_arcsec: float = _key(10.0, "1-sigma angular centroid error", lo=0, hi=3600)


@dataclass(frozen=True)
class IdentifySpec:
    """[identify]: tolerances the identification assumes (the paper's ε = 3σ, Table 4's sweep)."""

    assumed_sigma_arcsec: float | None = _key(
        None, "sigma the star-ID assumes (default centroid_noise.sigma_arcsec)", lo=0, lo_open=True, hi=3600
    )
    epsilon_factor: float = _key(
        3.0, "range-search half width ε = epsilon_factor * assumed sigma", lo=0, lo_open=True, hi=100
    )


@dataclass(frozen=True)
class ObserverSpec:
    """[observer]: the observer's motion, which displaces the stars by stellar aberration (startrack.aberration).

    With ``obstime_utc`` the stars are imaged where an observer moving with Earth
    (barycentric velocity from astropy's ephemeris, the ``fits`` extra) sees them at
    that time: up to 20.5″ of annual aberration. ``velocity_kms`` adds a spacecraft
    velocity relative to Earth (GCRS axes, parallel to ICRS); given alone, it is the
    whole observer velocity with respect to the barycentre. Without either (the
    default, and every scene without this section) no aberration is rendered. The
    truth attitude stays ``R_cam_icrs``, the camera's attitude in ICRS.
    """

    obstime_utc: str | None = _key(
        None,
        'observation time, ISO 8601 UTC, e.g. "2025-03-20T12:00:00" (none: Earth\'s motion not modelled)',
        kind="str",
    )
    velocity_kms: tuple | None = _key(
        None,
        "spacecraft velocity relative to Earth [vx, vy, vz], GCRS/ICRS axes, "
        "km/s (none: at rest with respect to Earth)",
        kind="floats",
        lo=-1e4,
        hi=1e4,
        lengths=(3,),
    )


@dataclass(frozen=True)
class SequenceSpec:
    """[sequence]: frames of a stream connected by a body rate (tracking mode).

    Without this section (or without ``frame_interval_s``) frames are independent. With it, frame 0
    takes the ``[attitude]`` of frame 0 and frame ``i`` is at time ``i * frame_interval_s``, with
    attitude ``R_i = exp(-[ω_i Δt ×]) R_(i-1)`` (the convention of startrack.app.tracker: ω in
    camera axes, a fixed star's camera direction moves as ``db/dt = -ω × b``), where
    ``ω_i = body_rate_deg_s + n_i`` holds over the interval before frame ``i`` and during its
    exposure (the motion smear follows it; ``[motion]`` must then stay zero). ``n_i`` is Gaussian
    with ``rate_noise_deg_s`` per axis, drawn from ``numpy.random.default_rng([seed, i, 1])``
    (frame 0's rate too), so the frames' own draws are unchanged.
    """

    frame_interval_s: float | None = _key(
        None, "time between frames, s (none: no sequence)", lo=0, lo_open=True, hi=86400
    )
    body_rate_deg_s: tuple | None = _key(
        None, "body rate [wx, wy, wz], camera axes, deg/s (default zero)", kind="floats", lo=-90, hi=90, lengths=(3,)
    )
    rate_noise_deg_s: float | None = _key(
        None, "1-sigma per axis of each frame's rate about body_rate_deg_s, deg/s (default 0)", lo=0, hi=90
    )


@dataclass(frozen=True)
class FramesSpec:
    """[frames]: how many frames and the seed of every random draw."""

    count: int = _key(10, "number of frames", kind="int", lo=1, hi=10_000_000)
    seed: int = _key(0, "seed: frame i uses numpy.random.default_rng([seed, i])", kind="int", lo=0, hi=2**63 - 1)


SECTIONS: dict[str, type] = {
    "scene": SceneInfo,
    "camera": CameraSpec,
    "perturbation": PerturbationSpec,
    "sensor": SensorSpec,
    "optics": OpticsSpec,
    "vignetting": VignettingSpec,
    "photometry": PhotometrySpec,
    "background": BackgroundSpec,
    "catalog": CatalogSpec,
    "attitude": AttitudeSpec,
    "false_stars": FalseStarSpec,
    "motion": MotionSpec,
    "centroid_noise": CentroidNoiseSpec,
    "identify": IdentifySpec,
    "observer": ObserverSpec,
    "sequence": SequenceSpec,
    "frames": FramesSpec,
    "output": OutputSpec,
}


# ---- TOML values ----------------------------------------------------------------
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
    base = {
        "float": "a number",
        "int": "an integer",
        "bool": "true or false",
        "str": "a string",
        "floats": "a list of numbers",
        "strs": "a list of strings",
    }[kind]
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
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad()
        return value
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


# ---- documentation --------------------------------------------------------------
def schema_markdown() -> str:
    """The scene-format reference (``docs/scene-format.md``), generated from the schema."""
    out = [
        "# Scene files (`startrack simulate SCENE.toml`)",
        "",
        "<!-- generated by startrack.scene.schema_markdown(); edit the schema, not this file -->",
        "",
        "A scene is a TOML file. Every section is optional except `[camera]`; a key left out takes its "
        "default. An unknown section or key, a wrong type or an out-of-range value is an error that names "
        "the file, the key, the value and what is allowed. Packaged scenes: `demo` (the default of "
        "`startrack simulate`), `paper/test1` ... `paper/test8` (the paper's Table 2 camera and "
        "its eight tests) and `sequence/slow`, `sequence/fast`, `sequence/drifted` (frame sequences for "
        "tracking mode, `[sequence]`).",
        "",
        "Pixels are (x, y), x right, y down, (0, 0) the centre of the top-left pixel. The *nominal* camera "
        "is what the tracker's software believes; the *actual* camera renders the images: focal length "
        "f + δf, principal point (cx + δx, cy + δy), optional OPENCV distortion.",
        "",
    ]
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
    out += [
        "## Example: the packaged demo scene (`scenes/demo.toml`)",
        "",
        "```toml",
        demo.strip(),
        "```",
        "",
        "## What `startrack simulate` writes",
        "",
        "See `startrack.frames`: one folder per run, every file written atomically.",
        "",
        "```text",
    ]
    from startrack import frames

    body = frames.__doc__.split("A frame folder holds::", 1)[1].split("Every file is written", 1)[0]
    out += [line[4:] if line.startswith("    ") else line for line in body.strip("\n").splitlines()]
    out += ["```", ""]
    return "\n".join(out)


__all__ = [
    "SECTIONS",
    "SceneInfo",
    "CameraSpec",
    "PerturbationSpec",
    "SensorSpec",
    "OpticsSpec",
    "VignettingSpec",
    "PhotometrySpec",
    "OutputSpec",
    "BackgroundSpec",
    "CatalogSpec",
    "AttitudeSpec",
    "FalseStarSpec",
    "MotionSpec",
    "CentroidNoiseSpec",
    "IdentifySpec",
    "ObserverSpec",
    "SequenceSpec",
    "FramesSpec",
    "schema_markdown",
]
