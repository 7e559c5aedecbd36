"""startrack.render: render star-tracker frames, and the paper's vector-level model.

* :mod:`startrack.render.renderer`: :class:`Renderer`, :func:`render_frame` (images + truth).
* :mod:`startrack.render.psf`: pixel-integrated Gaussian PSF (circular or elliptical, σ per source).
* :mod:`startrack.render.optics`: field radius, PSF width across the field, vignetting.
* :mod:`startrack.render.sensor`: shot/read noise, gain, bit depth, saturation.
* :mod:`startrack.render.correlated`: the same noise correlated between neighbouring pixels.
* :mod:`startrack.render.output`: the camera's tone curve, dark subtraction and sample type.
* :mod:`startrack.render.motion`: motion smear from a body rate.
* :mod:`startrack.render.vectors`: Eq. 2-3 observation model (unit vectors, no pixels).
"""

from startrack.render.renderer import RenderedFrame, Renderer, frame_attitude, frame_rng, render_frame, star_flux_e

__all__ = ["Renderer", "RenderedFrame", "render_frame", "frame_rng", "frame_attitude", "star_flux_e"]
