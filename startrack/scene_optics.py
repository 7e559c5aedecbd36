"""Scene sections of how the camera images and stores a frame: ``[optics]`` (the PSF and its variation
across the field), ``[vignetting]``, ``[photometry]`` (the colour term) and ``[output]`` (tone curve and
file), the terms a camera twin fits (docs/architecture.md, app/twin).

Declared like every section (:func:`startrack.scene_keys._key`); :mod:`startrack.scene_schema` lists
them in ``SECTIONS`` and re-exports them.
"""

from __future__ import annotations

from dataclasses import dataclass

from startrack.scene_keys import _key


@dataclass(frozen=True)
class OpticsSpec:
    """[optics]: the point spread function (pixel-integrated Gaussian, circular by default).

    At normalised field radius ρ (distance of the star from the imager centre ((W-1)/2, (H-1)/2)
    over the half-diagonal ½·hypot(W, H), so ρ = 1 at the imager's outer corners) the PSF's
    σ is ``psf_sigma_px * (1 + psf_sigma_radial_fraction * ρ²)``. With ``psf_ellipticity`` e > 0
    the Gaussian is elliptical, e = 1 - σ_minor/σ_major, σ = sqrt(σ_major σ_minor) (so
    σ_major = σ/sqrt(1-e), σ_minor = σ sqrt(1-e)), its major axis at ``psf_angle_deg`` from +x
    towards +y (image y is down). False stars without their own ``sigma_px`` take the same shape.

    With ``psf_halo_fraction`` h > 0 the PSF has wings: a share h of each star's light is spread
    by a broad circular Gaussian of σ ``psf_halo_sigma_px`` (times the same ``1 + a ρ²``), the rest
    1 − h by the core above (both pixel-integrated, both along the smear path), so the PSF is
    ``(1 − h) G(σ_core) + h G(σ_halo)``: the core sets the centroider's windowed σ and the bright stars'
    peaks, the halo the share of a faint star's light a small box holds.

    With ``position_scatter_px`` s > 0 each catalogue star's image is moved, frame by frame, by an offset
    drawn from N(0, s²) in x and in y (its whole trail with it): where a real camera's stars scatter about
    its model beyond the centroider's own error (a fitted twin's, startrack.app.twin.position_scatter). The
    truth lists the moved positions (where the light lands); false stars are not moved.
    """

    psf_sigma_px: float = _key(1.0, "PSF standard deviation at the imager centre, px", lo=0.05, hi=50)
    psf_sigma_radial_fraction: float = _key(
        0.0,
        "a in σ(ρ) = psf_sigma_px (1 + a ρ²): relative growth of σ at the corners",
        lo=-0.9,
        hi=10,
        omit_default=True,
    )
    psf_ellipticity: float = _key(0.0, "e = 1 - σ_minor/σ_major", lo=0, hi=0.9, omit_default=True)
    psf_angle_deg: float = _key(
        0.0, "angle of the major axis from +x towards +y, deg", lo=-360, hi=360, omit_default=True
    )
    psf_halo_fraction: float = _key(
        0.0,
        "h: share of a star's light in the PSF's broad halo (0: a single Gaussian)",
        lo=0,
        hi=0.99,
        omit_default=True,
    )
    psf_halo_sigma_px: float = _key(
        4.0, "σ of the halo's circular Gaussian at the imager centre, px", lo=0.1, hi=50, omit_default=True
    )
    position_scatter_px: float = _key(
        0.0,
        "σ of each star's image offset off the camera model, per axis, frame by frame, px",
        lo=0,
        hi=50,
        omit_default=True,
    )


@dataclass(frozen=True)
class VignettingSpec:
    """[vignetting]: relative throughput across the field.

    At normalised field radius ρ (as in ``[optics]``) the optics pass ``max(0, 1 + v2 ρ² + v4 ρ⁴)``
    of the light, with ``radial_coeffs = [v2, v4]``: star fluxes (at the star's mid-exposure
    position) are multiplied by it, and, with ``applies_to_background``, the sky background too
    (dark current, hot pixels and false stars are not).
    """

    radial_coeffs: tuple = _key(
        [0.0, 0.0],
        "[v2, v4]: throughput 1 + v2 ρ² + v4 ρ⁴ (clipped at 0)",
        kind="floats",
        lo=-10,
        hi=10,
        lengths=(2,),
        omit_default=True,
    )
    applies_to_background: bool = _key(
        True, "vignette the sky background as well as the stars", kind="bool", omit_default=True
    )


@dataclass(frozen=True)
class PhotometrySpec:
    """[photometry]: the passband of the camera against the catalogue's Hp.

    A star of Hp magnitude ``mag`` and colour index ``B−V`` (Hipparcos-2) is rendered at the
    effective magnitude ``mag + colour_term * (B−V)``: its flux changes by
    ``10**(-0.4 colour_term (B−V))``. A star without B−V takes ``B−V = 0.6`` (every Hipparcos-2
    entry has one). False stars have no colour.

    A faint-end term (``faint_knee_e`` F_k > 0 and ``faint_slope`` p > 0) makes faint stars fainter than
    linear: a star that would collect F electrons over the exposure (after the colour term and vignetting)
    is rendered with ``F (1 + F_k/F)**(-p)``: F itself well above the knee, ∝ F**(1+p) well below it
    (a camera's low-signal loss; false stars are not affected). With the defaults (0) the response is linear.
    ``flux_scatter_mag`` σ > 0 scatters each catalogue star's flux, frame by frame, by ``10**(-0.4 δ)``,
    δ ~ N(0, σ) mag (what a catalogue's magnitudes, a passband or the sky leave unexplained).
    """

    colour_term: float = _key(0.0, "c in m = Hp + c (B−V), mag per mag of B−V", lo=-5, hi=5, omit_default=True)
    faint_knee_e: float = _key(
        0.0,
        "F_k: star flux (electrons over the exposure) below which the faint-end loss sets in",
        lo=0,
        hi=1e12,
        omit_default=True,
    )
    faint_slope: float = _key(
        0.0, "p: a star of F electrons is rendered with F (1 + F_k/F)**(-p)", lo=0, hi=3, omit_default=True
    )
    flux_scatter_mag: float = _key(
        0.0, "σ of each star's flux scatter, frame by frame, mag (0: none)", lo=0, hi=3, omit_default=True
    )


@dataclass(frozen=True)
class OutputSpec:
    """[output]: the file the camera writes (the frame's ADU through its tone curve).

    From the sensor's ADU ``a`` (``[sensor] bit_depth``, max ``M = 2**bit_depth - 1``) the stored
    value is ``clip(round(M (a/M)**(1/gamma) - dark_subtract_adu), 0, M)``; with the defaults it
    is ``a`` itself. ``png``, ``tiff`` and ``fits`` store 16-bit unsigned samples (8-bit when
    ``bit_depth = 8``; FITS with EXPTIME, and DATE-OBS when the frame has a time), ``jpeg``
    8-bit (needs ``bit_depth = 8``; lossy, ``jpeg_quality``). ``rgb`` writes the mono image as
    three equal colour channels (a colour JPEG's layout); startrack's reader averages them back. With
    ``rgb`` and ``channel_noise_correlation`` ρ < 1 each channel gets its own noise, sharing the share ρ
    of its variance with the others, and is digitised on its own (a demosaiced colour camera:
    startrack.render.channels), so the reader's grey levels come in steps of 1/3 ADU.
    """

    file_format: str = _key(
        "png", "png, tiff, fits or jpeg", kind="str", choices=("png", "tiff", "fits", "jpeg"), omit_default=True
    )
    jpeg_quality: int = _key(90, 'JPEG quality (file_format = "jpeg")', kind="int", lo=1, hi=100, omit_default=True)
    gamma: float = _key(1.0, "tone curve: out = M (adu/M)**(1/gamma)", lo=0.1, hi=10, omit_default=True)
    rgb: bool = _key(False, "write three equal colour channels instead of one", kind="bool", omit_default=True)
    channel_noise_correlation: float = _key(
        1.0,
        "rgb: correlation of the colour channels' noise (1: three equal channels; below: each its own noise)",
        lo=0,
        hi=1,
        omit_default=True,
    )
    dark_subtract_adu: float = _key(
        0.0, "constant subtracted after the tone curve (clipped at 0), ADU", lo=0, hi=65535, omit_default=True
    )


__all__ = ["OpticsSpec", "VignettingSpec", "PhotometrySpec", "OutputSpec"]
