"""Write a fitted scene: TOML sections whose values carry their uncertainty and status as comments.

``write_scene(path, sections, header)``: ``sections`` maps a TOML table name to ``{key: value}``,
each value an :class:`~startrack.app.twin.estimate.Estimate` (written with ``# ± σ, measured: note``)
or a plain value. Written to a temporary name and renamed (docs/architecture.md, determinism).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from startrack.app.twin.estimate import Estimate


def toml_value(v) -> str:
    """A TOML literal of a bool, int, float, string or list of them."""
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write the non-finite number {v} to a scene")
        return repr(round(v, 10)) if abs(v) >= 1e-6 or v == 0 else repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _comment(text: str) -> str:
    return text.replace("\n", " ")


def scene_text(sections: dict, header: str = "") -> str:
    """The TOML text (see the module docstring)."""
    lines = [f"# {_comment(line)}" for line in header.splitlines()] if header else []
    for name, keys in sections.items():
        if not keys:
            continue
        lines += ["", f"[{name}]"]
        for key, val in keys.items():
            if isinstance(val, Estimate):
                lines.append(f"{key} = {toml_value(val.value)}  # {_comment(val.comment())}")
            else:
                lines.append(f"{key} = {toml_value(val)}")
    return "\n".join(lines) + "\n"


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, p)


def write_scene(path, sections: dict, header: str = "") -> None:
    """Write the scene file (see :func:`scene_text`)."""
    write_text_atomic(path, scene_text(sections, header))


__all__ = ["toml_value", "scene_text", "write_scene", "write_text_atomic"]
