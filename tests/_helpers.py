"""Small helpers shared by test modules (import as ``from _helpers import ...``)."""

import math


def first_difference(a, b, rel: float = 1e-6, path: str = "") -> str | None:
    """Where two nested results (dicts, lists, scalars) first differ, or None when they agree.

    Floats agree within ``rel`` relative (or ``rel`` absolute near zero) and NaN equals NaN;
    everything else must be equal. numpy's SIMD sums differ in the last bit between processes
    (memory alignment) and the free-camera attitude bounds amplify that to ~1e-9 relative, so
    results from two processes are compared this way, never by rounding (a value on a rounding
    boundary would round two ways).
    """
    if isinstance(a, dict) and isinstance(b, dict):
        if sorted(a) != sorted(b):
            return f"{path}: keys {sorted(set(a) ^ set(b))}"
        for k in sorted(a):
            d = first_difference(a[k], b[k], rel, f"{path}.{k}")
            if d is not None:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            d = first_difference(x, y, rel, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    if isinstance(a, float) or isinstance(b, float):
        if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
            return None if a == b else f"{path}: {a!r} != {b!r}"
        if math.isnan(a) and math.isnan(b):
            return None
        return None if math.isclose(a, b, rel_tol=rel, abs_tol=rel) else f"{path}: {a!r} != {b!r}"
    return None if a == b else f"{path}: {a!r} != {b!r}"


def without(rows, drop):
    """Rows (dicts, or one dict) without the keys in ``drop`` (timings, which always differ)."""
    if isinstance(rows, dict):
        return {k: v for k, v in rows.items() if k not in drop}
    return [{k: v for k, v in r.items() if k not in drop} for r in rows]


def modules_after(code: str) -> set[str]:
    """Every module a fresh interpreter has imported after running ``code``."""
    import json
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json; print(json.dumps(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    )
    return set(json.loads(out.stdout.splitlines()[-1]))


def trailed_scene_text(name: str, frames: int) -> str:
    """A scene file's text: a 512×384 camera (f 900 px), a 16-bit sensor of no dark current, stars to Hp 7
    (rendered to 7.5), no false stars, ``frames`` frames; the twin's trail tests add their [motion]."""
    return (
        f'[scene]\nname = "{name}"\n'
        + """[camera]
width_px = 512
height_px = 384
focal_length_px = 900.0
[sensor]
exposure_s = 1.0
zero_point_photons_per_s = 3.0e6
read_noise_e = 5.0
dark_current_e_per_s = 0.0
gain_e_per_adu = 2.0
bias_adu = 100.0
bit_depth = 16
full_well_e = 1.0e8
[optics]
psf_sigma_px = 1.0
[background]
sky_e_per_s = 50.0
[catalog]
mag_limit = 7.0
render_mag_limit = 7.5
[false_stars]
max_count = 0
"""
        + f"[frames]\ncount = {frames}\n"
    )
