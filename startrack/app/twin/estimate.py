"""One estimated quantity of a camera twin: value, 1σ, whether it was measured or assumed, and why.

Every term :mod:`startrack.app.twin.fit` writes into a fitted scene is an :class:`Estimate`, so that
the scene's comments and the JSON report say the same thing (docs/architecture.md, app/twin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Estimate:
    """A fitted (or assumed) value.

    Attributes
    ----------
    value : float, int, bool, str or tuple
        The value written to the scene.
    sigma : float, tuple or None
        1σ uncertainty in the value's unit (None when assumed or not applicable).
    status : {"measured", "assumed", "derived"}
        ``measured``: from the frames; ``assumed``: the frames do not determine it; ``derived``:
        computed from measured values (e.g. a count from a rate).
    note : str
        How it was obtained, or what was assumed and why.
    """

    value: object
    sigma: object = None
    status: str = "measured"
    note: str = ""

    def __post_init__(self):
        if self.status not in ("measured", "assumed", "derived"):
            raise ValueError(f"status must be measured, assumed or derived, got {self.status!r}")

    def to_dict(self) -> dict:
        """JSON-ready: ``value``, ``sigma``, ``status``, ``note`` (non-finite numbers as None)."""
        return {"value": _json(self.value), "sigma": _json(self.sigma), "status": self.status, "note": self.note}

    def comment(self) -> str:
        """The TOML comment: ``± σ, measured: note``."""
        parts = []
        if self.sigma is not None:
            parts.append("± " + _fmt(self.sigma))
        parts.append(self.status + (f": {self.note}" if self.note else ""))
        return ", ".join(parts)


def assumed(value, note: str) -> Estimate:
    """An :class:`Estimate` the frames do not determine."""
    return Estimate(value=value, sigma=None, status="assumed", note=note)


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.3g}" if math.isfinite(v) else "nan"
    return str(v)


def _json(v):
    if isinstance(v, (list, tuple)):
        return [_json(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):  # numpy scalars
        return _json(v.item())
    return v


__all__ = ["Estimate", "assumed"]
