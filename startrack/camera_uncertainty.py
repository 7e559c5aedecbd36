"""How well a camera model file says its pinhole terms are known, and the solver's defaults from it.

``startrack calibrate`` writes the 1σ of every fitted term into the model file's note
(:meth:`startrack.calibrate.result.CalibrationResult.sigma_table`), as comment lines after a
header::

    # startrack calibration, 1-sigma of the fitted terms (px for f, fx, fy, cx, cy):
    #   fx = 5118.74918 +- 0.106
    #   fy = 5117.31228 +- 0.138
    #   cx = 521.623384 +- 1.56  (prior 521.5 +- 20.9)
    #   cy = 397.065753 +- 2.05
    #   warning: ...

:func:`read_stated_sigma` reads them back (:class:`StatedSigma`, each term None when the file does
not state it); :func:`default_focal_uncertainty` and :func:`default_oa_uncertainty_px` turn them
into ``SolverConfig.focal_uncertainty`` and ``oa_uncertainty_px`` (1σ: the final fit's priors and the
camera uncertainty the attitude covariance is marginal over, docs/architecture.md), with a floor for
the drift of a camera after its calibration (:data:`DRIFT_FRACTION`), and today's 3 % rules for a
camera that states nothing (a datasheet or plate-scale model).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

SIGMA_HEADER = "startrack calibration, 1-sigma of the fitted terms"
"""The line that opens the σ table of a calibrated model's note."""

DEFAULT_FOCAL_UNCERTAINTY = 0.03
"""Focal-length 1σ (fraction) of a camera whose file states none (a datasheet model)."""

DEFAULT_OA_FRACTION = 0.03
"""Optical-axis 1σ of such a camera, as a fraction of half the imager's larger side (15 px on 1024²)."""

DRIFT_FRACTION = 1e-4
"""Floor of a calibrated camera's focal 1σ (fraction of f) and of its axis 1σ (this fraction of f, px).

A calibration's σ says how well the frames it used determined the camera, not how far the camera
moves afterwards. The per-frame fits of the real sets (``startrack calibrate``'s consistency test,
docs/real-data.md) scatter beyond their own σ: f by 0.9e-4 (esa_tetra3), 1.7e-4 (science_cam) and
3.0e-4 (granasat_dmk, a ground camera under refraction) of f, 2 to 7 times the joint fit's σ_f/f;
their principal point's scatter is within its (large, 0.6–90 px) per-frame σ in x and 1.9 px
(granasat_dmk) beyond it in y. The smallest excess measured, 1e-4 of f, is the floor of the focal
σ, and the same fraction of f, applied across the axis (a lens moved sideways as far as its
focal length moved), the floor of the axis σ: 0.28 px on the paper's camera (f = 2804 px), below
what 20 frames calibrate it to (0.35 px); it binds only for cameras calibrated better than their
frames can show they stay.
"""

_TERMS = ("f", "fx", "fy", "cx", "cy")
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LINE = re.compile(rf"^\s*(?P<name>\w+)\s*=\s*(?P<value>{_NUM})\s*\+-\s*(?P<sigma>{_NUM})(?P<rest>.*)$")


@dataclass(frozen=True)
class StatedSigma:
    """The 1σ a camera model states for its pinhole terms (px; None: not stated).

    Attributes
    ----------
    f_px, fx_px, fy_px, cx_px, cy_px : float or None
        1σ of the mean focal length (``f``: fx and fy fitted as one), of fx and fy (fitted
        separately) and of the principal point, px.
    prior : tuple of str
        The terms whose σ is a posterior with a prior (the stars alone determined them weakly).
    """

    f_px: float | None = None
    fx_px: float | None = None
    fy_px: float | None = None
    cx_px: float | None = None
    cy_px: float | None = None
    prior: tuple = ()

    def focal_fraction_of(self, fx_px: float, fy_px: float) -> float | None:
        """The larger relative 1σ of fx and fy (``f``'s when one f was fitted); None when not stated."""
        if self.f_px is not None:
            return self.f_px / (0.5 * (fx_px + fy_px))
        parts = [s / v for s, v in ((self.fx_px, fx_px), (self.fy_px, fy_px)) if s is not None]
        return max(parts) if parts else None

    @property
    def axis_px(self) -> float | None:
        """The larger of the principal point's 1σ in x and y, px (None when neither is stated)."""
        parts = [s for s in (self.cx_px, self.cy_px) if s is not None]
        return max(parts) if parts else None

    @property
    def empty(self) -> bool:
        return all(getattr(self, f"{n}_px") is None for n in _TERMS)


def parse_stated_sigma(note: str) -> StatedSigma | None:
    """The σ table of a model file's note (comment lines with or without their ``#``).

    Only the lines after :data:`SIGMA_HEADER` that read ``name = value +- sigma`` count (a user's
    note before the header with the same shape is ignored); the table ends at the first line of
    another shape (the ``warning:`` lines). Distortion terms are skipped; a σ that is not a
    positive finite number counts as not stated. None when the note has no table.
    """
    lines = [ln.lstrip("#").rstrip() for ln in note.splitlines()]
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip().startswith(SIGMA_HEADER))
    except StopIteration:
        return None
    found, prior = {}, []
    for ln in lines[start + 1 :]:
        m = _LINE.match(ln)
        if m is None:
            break
        name, sigma = m["name"], float(m["sigma"])
        if name in _TERMS and 0 < sigma < float("inf") and name not in found:
            found[f"{name}_px"] = sigma
            if "prior" in m["rest"]:
                prior.append(name)
    return StatedSigma(**found, prior=tuple(prior))


def read_stated_sigma(path) -> StatedSigma | None:
    """:func:`parse_stated_sigma` of an mrcal ``.cameramodel`` file's leading comment lines (its note)."""
    note = []
    for ln in Path(path).read_text(errors="replace").splitlines():
        s = ln.strip()
        if s and not s.startswith("#"):
            break
        note.append(s)
    return parse_stated_sigma("\n".join(note))


def rule_oa_uncertainty_px(camera) -> float:
    """The optical-axis 1σ of a camera that states none: :data:`DEFAULT_OA_FRACTION` of half the
    imager's larger side, px (15.36 px on 1024²; also the width NDSIA's searches allow, whatever
    the file states: see docs/architecture.md)."""
    return float(DEFAULT_OA_FRACTION * max(camera.width_px, camera.height_px) / 2)


def default_focal_uncertainty(camera, stated: StatedSigma | None = None) -> float:
    """``SolverConfig.focal_uncertainty`` (fraction, 1σ) for ``camera``.

    The calibrated σ_f / f when ``stated`` (default ``camera.stated_sigma``) gives it, at least
    :data:`DRIFT_FRACTION`; else :data:`DEFAULT_FOCAL_UNCERTAINTY`.
    """
    stated = getattr(camera, "stated_sigma", None) if stated is None else stated
    frac = None if stated is None else stated.focal_fraction_of(camera.fx_px, camera.fy_px)
    if frac is None:
        return DEFAULT_FOCAL_UNCERTAINTY
    return float(max(frac, DRIFT_FRACTION))


def default_oa_uncertainty_px(camera, stated: StatedSigma | None = None) -> float:
    """``SolverConfig.oa_uncertainty_px`` (px, 1σ per axis) for ``camera``.

    The larger calibrated σ of cx, cy when ``stated`` (default ``camera.stated_sigma``) gives
    them, at least :data:`DRIFT_FRACTION` · f; else :data:`DEFAULT_OA_FRACTION` of half the
    imager's larger side.
    """
    stated = getattr(camera, "stated_sigma", None) if stated is None else stated
    axis = None if stated is None else stated.axis_px
    if axis is None:
        return rule_oa_uncertainty_px(camera)
    return float(max(axis, DRIFT_FRACTION * camera.focal_length_px))
