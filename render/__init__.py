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

__all__ = ["Renderer", "RenderedFrame", "render_frame", "frame_rng", "frame_attitude", "star_flux_e"]


def __getattr__(name: str):
    # the renderer is imported on first use (PEP 562): the vector-level model (startrack.render.vectors)
    # needs none of it, and its PSF and noise pull scipy.special (~0.2 s)
    if name in __all__:
        from startrack.render import renderer

        return getattr(renderer, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
