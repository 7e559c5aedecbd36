"""Stellar aberration: where a moving observer sees the stars.

An observer moving at velocity ``v`` with respect to the solar-system
barycentre sees a star whose (barycentric, ICRS) direction is ``u`` at the
apparent direction ``u'``, displaced towards the direction of motion (the
apex) by ``≈ |β| sin θ`` (θ the angle from the apex, β = v/c). Earth's orbital
motion (~29.8 km/s) gives the annual aberration, up to 20.5″; a spacecraft in
low Earth orbit adds up to ~5″ more. Across a field of view the displacement
varies, so the apparent pairwise angles near the apex shrink (and near the
antapex grow) by ``≈ |β| cos θ ≈ 1e-4``: an apparent change of focal-length
scale that a calibration must not absorb.

Functions:

- :func:`parse_obstime`: an ISO 8601 UTC time (``"2025-03-20T12:00:00"``) as a
  time-zone aware :class:`datetime.datetime` in UTC;
- :func:`observer_velocity_kms`: Earth's barycentric velocity at that time
  (astropy ephemeris, the ``fits`` extra) plus an optional spacecraft velocity
  relative to Earth, km/s, ICRS axes;
- :func:`aberrate` / :func:`unaberrate`: the special-relativistic aberration of
  unit vectors (ICRS ↔ apparent), vectorised, exact inverses of each other;
- :func:`apparent_catalog`: a catalogue with its stars moved to their apparent
  directions (what the renderer images).

Conventions: directions are unit vectors from the observer towards the star in
ICRS axes (the GCRS axes are parallel to them); velocities in km/s in the same
axes. Gravitational light deflection (by the Sun: ~4 mas at 90° from it, 1.75″
at the limb) is not modelled; nor is parallax (the catalogue directions are
barycentric).
"""

from __future__ import annotations

import dataclasses
import functools
from datetime import UTC, datetime

import numpy as np

from startrack.geometry import vectors_to_radec

SPEED_OF_LIGHT_KMS = 299792.458
"""Speed of light in vacuum, km/s (exact)."""


# ---- time -------------------------------------------------------------------------
def parse_obstime(text) -> datetime:
    """Parse an ISO 8601 UTC observation time.

    Parameters
    ----------
    text : str or datetime.datetime
        ``"2025-03-20T12:00:00"``, ``"2025-03-20 12:00:00.25"``, ``"2025-03-20T12:00:00Z"`` or with an
        explicit offset (``"+02:00"``, converted to UTC); a time without zone is taken as UTC. A
        ``datetime`` is accepted as well (naive: taken as UTC).

    Returns
    -------
    datetime.datetime
        Time-zone aware, in UTC.

    Raises
    ------
    ValueError
        If ``text`` is not an ISO 8601 date and time (the message quotes it).
    """
    if isinstance(text, datetime):
        dt = text
    else:
        if not isinstance(text, str):
            raise ValueError(
                f"observation time {text!r} is not allowed: expected an ISO 8601 UTC string "
                f"such as '2025-03-20T12:00:00'"
            )
        s = text.strip()
        if s.endswith(("Z", "z")):
            s = s[:-1] + "+00:00"
        try:
            dt = datetime.fromisoformat(s)
        except ValueError:
            raise ValueError(
                f"observation time {text!r} is not an ISO 8601 UTC date and time: expected e.g. "
                f"'2025-03-20T12:00:00' or '2025-03-20T12:00:00.5Z'"
            ) from None
    if dt.tzinfo is None:
        return dt.replace(tzinfo=UTC)
    return dt.astimezone(UTC)


def format_obstime(obstime_utc) -> str:
    """The ISO 8601 text of a UTC time, without zone suffix: ``"2025-03-20T12:00:00"`` (microseconds if any)."""
    return parse_obstime(obstime_utc).replace(tzinfo=None).isoformat()


@functools.lru_cache(maxsize=256)
def _earth_velocity_kms(iso_utc: str) -> tuple[float, float, float]:
    try:
        from astropy import units as u
        from astropy.coordinates import get_body_barycentric_posvel
        from astropy.time import Time
    except ImportError:
        raise ImportError(
            "Earth's velocity (stellar aberration) needs astropy: pip install 'startrack[fits]' "
            "(or pip install astropy)"
        ) from None
    _, vel = get_body_barycentric_posvel("earth", Time(iso_utc, format="isot", scale="utc"))
    return tuple(float(x) for x in vel.xyz.to_value(u.km / u.s))


def observer_velocity_kms(obstime_utc, extra_velocity_kms=None) -> np.ndarray:
    """The observer's velocity with respect to the solar-system barycentre, km/s, ICRS axes.

    Parameters
    ----------
    obstime_utc : str or datetime.datetime
        Observation time, ISO 8601 UTC (see :func:`parse_obstime`).
    extra_velocity_kms : (3,) array_like, optional
        The spacecraft's velocity relative to Earth (GCRS axes, parallel to ICRS), km/s, e.g. a
        low-Earth orbit's ~7.5 km/s. Added to Earth's velocity (the relativistic composition
        differs by ~|v_E||v_sc|/c² ≈ 2e-9 of the velocity: below 0.001″ of aberration).

    Returns
    -------
    (3,) ndarray
        Earth's barycentric velocity at ``obstime_utc`` (astropy's built-in ERFA ephemeris,
        ~1 m/s accurate) plus ``extra_velocity_kms``, km/s.

    Raises
    ------
    ValueError
        For a bad time or velocity.
    ImportError
        When astropy (the ``fits`` extra) is not installed.
    """
    v = np.array(_earth_velocity_kms(format_obstime(obstime_utc)), float)
    if extra_velocity_kms is not None:
        v = v + _velocity(extra_velocity_kms, "extra_velocity_kms")
    return v


# ---- aberration ---------------------------------------------------------------------
def _velocity(velocity_kms, name: str = "velocity_kms") -> np.ndarray:
    v = np.asarray(velocity_kms, float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} = {velocity_kms!r} is not allowed: expected 3 finite numbers (km/s)")
    if np.linalg.norm(v) >= SPEED_OF_LIGHT_KMS:
        raise ValueError(
            f"{name} = {velocity_kms!r} is not allowed: its speed must be below c = {SPEED_OF_LIGHT_KMS} km/s"
        )
    return v


def _unit_vectors(vectors, name: str) -> np.ndarray:
    u = np.asarray(vectors, float)
    if u.shape[-1:] != (3,) or u.ndim not in (1, 2):
        raise ValueError(f"{name} must be a (3,) or (N, 3) array of unit vectors, got shape {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError(f"{name} holds non-finite values")
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError(f"{name} holds a zero vector (expected unit vectors)")
    return u / norm


def _boost(u: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Direction of light seen from a frame moving at ``beta`` (v/c) relative to the frame where it is ``u``."""
    b2 = float(beta @ beta)
    inv_gamma = np.sqrt(1.0 - b2)
    ub = u @ beta
    out = (u * inv_gamma + (1.0 + ub / (1.0 + inv_gamma))[..., None] * beta) / (1.0 + ub)[..., None]
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def aberrate(vectors_icrs, velocity_kms) -> np.ndarray:
    """Apparent directions of stars seen by an observer moving at ``velocity_kms``.

    The special-relativistic formula (Kaplan et al. 1989; ERFA ``ab`` without light deflection):
    ``u' = (u/γ + (1 + (u·β)/(1 + 1/γ)) β) / (1 + u·β)``, β = v/c, γ = 1/sqrt(1 - β²).

    Parameters
    ----------
    vectors_icrs : (3,) or (N, 3) array_like
        Directions to the stars (barycentric, ICRS axes); normalised here.
    velocity_kms : (3,) array_like
        Observer velocity with respect to the barycentre, km/s, ICRS axes
        (:func:`observer_velocity_kms`).

    Returns
    -------
    ndarray, the shape of ``vectors_icrs``
        Apparent unit vectors, ICRS axes.
    """
    u = _unit_vectors(vectors_icrs, "vectors_icrs")
    return _boost(u, _velocity(velocity_kms) / SPEED_OF_LIGHT_KMS)


def unaberrate(apparent, velocity_kms) -> np.ndarray:
    """Inverse of :func:`aberrate`: catalogue (barycentric) directions from apparent ones.

    The inverse Lorentz boost (velocity ``-v``), exact: ``unaberrate(aberrate(u, v), v) == u`` to
    rounding (~1e-16 rad).

    Parameters
    ----------
    apparent : (3,) or (N, 3) array_like
        Apparent directions (ICRS axes); normalised here.
    velocity_kms : (3,) array_like
        The observer velocity used by :func:`aberrate`, km/s.
    """
    u = _unit_vectors(apparent, "apparent")
    return _boost(u, -_velocity(velocity_kms) / SPEED_OF_LIGHT_KMS)


def apparent_catalog(catalog, velocity_kms):
    """A copy of ``catalog`` whose ``vectors_icrs`` (and RA/Dec) are the apparent directions.

    Parameters
    ----------
    catalog : startrack.catalog.Catalog
    velocity_kms : (3,) array_like or None
        Observer velocity, km/s, ICRS axes; None returns ``catalog`` itself.

    Returns
    -------
    startrack.catalog.Catalog
        Same stars (HIP, magnitudes, order), moved to where the moving observer sees them.
    """
    if velocity_kms is None or len(catalog) == 0:
        return catalog
    v = aberrate(catalog.vectors_icrs, velocity_kms)
    ra, dec = vectors_to_radec(v)
    return dataclasses.replace(catalog, vectors_icrs=v, ra_rad=ra, dec_rad=dec)


__all__ = [
    "SPEED_OF_LIGHT_KMS",
    "parse_obstime",
    "format_obstime",
    "observer_velocity_kms",
    "aberrate",
    "unaberrate",
    "apparent_catalog",
]
