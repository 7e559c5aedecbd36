"""Detector model: photon/shot noise, dark current, read noise, gain, bit depth, saturation.

The model of one pixel whose expected charge is λ electrons (signal + sky +
dark current, over the exposure)::

    charge = min(Poisson(λ), full_well_e)                  # shot noise, full-well saturation
    v      = charge + N(0, read_noise_e²)                   # read noise
    adu    = clip(floor(v / gain_e_per_adu + bias_adu + ½), 0, 2**bit_depth - 1)   # ADC

Two samplers draw from exactly this model:

* :func:`sample_adu` for any array of λ (numpy's Poisson and normal draws);
* :class:`ConstantLevelSampler` for the many pixels that share one λ (a
  star-free frame with a flat sky): it computes the model's ADU distribution
  once and draws from it by inverse CDF with a 2**16-entry table refined to
  32-bit resolution, about ten times faster than Poisson + normal draws.
  Pixels with other λ (stars, hot pixels) are drawn with :func:`sample_adu`;
  the sum of independent Poisson variables is Poisson, so splitting the frame
  this way changes nothing in the model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln, ndtr, pdtrc, xlogy


@dataclass(frozen=True)
class SensorModel:
    """Read-out parameters (the [sensor] section of a scene, without the photometry)."""

    read_noise_e: float = 10.0
    gain_e_per_adu: float = 5.0
    bias_adu: float = 100.0
    bit_depth: int = 12
    full_well_e: float = 20000.0

    def __post_init__(self):
        if not (
            self.read_noise_e >= 0
            and self.gain_e_per_adu > 0
            and self.bias_adu >= 0
            and 1 <= self.bit_depth <= 16
            and self.full_well_e > 0
        ):
            raise ValueError(f"invalid sensor parameters: {self}")

    @classmethod
    def of_scene(cls, sensor_spec) -> SensorModel:
        """The read-out parameters of a scene's ``[sensor]`` (:class:`startrack.scene.SensorSpec`)."""
        s = sensor_spec
        return cls(s.read_noise_e, s.gain_e_per_adu, s.bias_adu, s.bit_depth, s.full_well_e)

    @property
    def max_adu(self) -> int:
        return (1 << int(self.bit_depth)) - 1

    def digitise(self, charge_e) -> np.ndarray:
        """The ADC of a charge (electrons, read noise included): ``clip(floor(v/gain + bias + ½), 0, max_adu)``
        (float; the full-well clip is the caller's, before the read noise)."""
        return np.clip(
            np.floor(np.asarray(charge_e, float) / self.gain_e_per_adu + self.bias_adu + 0.5), 0, self.max_adu
        )

    def electrons_to_adu(self, charge_e) -> np.ndarray:
        """Noise-free ADC of a charge (electrons), with the full-well and ADC clips."""
        return self.digitise(np.minimum(np.asarray(charge_e, float), self.full_well_e))


def charge_map(lam_e) -> np.ndarray:
    """``lam_e`` as a float (H, W) array of expected charges (e), checked: 2-D, finite, >= 0 (ValueError)."""
    lam = np.asarray(lam_e, float)
    if lam.ndim != 2:
        raise ValueError(f"expected charges must be an (H, W) array, got shape {lam.shape}")
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise ValueError("expected charges must be finite and >= 0")
    return lam


def sample_adu(lam_e, sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Draw ADU values (uint16, shape of ``lam_e``) for expected charges ``lam_e`` (electrons)."""
    from startrack.render.sensor_kernels import _digitise

    lam = np.asarray(lam_e, float)
    if lam.size and not (lam.min() >= 0 and lam.max() < np.inf):  # NaN fails both
        raise ValueError("expected charges must be finite and >= 0")
    counts = np.asarray(rng.poisson(lam)).reshape(-1)
    z = rng.standard_normal(lam.size) if sensor.read_noise_e > 0 else np.zeros(0)
    out = np.empty(lam.size, np.uint16)
    s = sensor
    _digitise(
        counts,
        z,
        float(s.read_noise_e),
        float(s.full_well_e),
        float(s.gain_e_per_adu),
        float(s.bias_adu),
        float(s.max_adu),
        out,
    )
    return out.reshape(lam.shape)


def _poisson_pmf(c, lam: float) -> np.ndarray:
    """Poisson probabilities of the integers ``c`` (>= 0) at mean ``lam`` (>= 0): scipy.stats.poisson.pmf's
    formula, ``exp(xlogy(c, lam) - gammaln(c + 1) - lam)``, the same values without importing scipy.stats
    (~1 s: every process that renders a frame would pay it)."""
    return np.exp(xlogy(c, lam) - gammaln(c + 1) - lam)


def adu_distribution(lam_e: float, sensor: SensorModel) -> tuple[np.ndarray, np.ndarray]:
    """The exact ADU distribution of a pixel with expected charge ``lam_e``.

    Returns
    -------
    adu : (K,) int64
        Consecutive ADU values.
    pmf : (K,) float64
        Their probabilities (sum 1 up to ~1e-15; tails beyond 12σ are dropped).
    """
    lam = float(lam_e)
    if not (lam >= 0 and np.isfinite(lam)):
        raise ValueError(f"expected charge must be finite and >= 0, got {lam_e!r}")
    spread = 12.0 * np.sqrt(lam) + 12.0
    c = np.arange(max(0, int(np.floor(lam - spread))), int(np.ceil(lam + spread)) + 1)
    pc = _poisson_pmf(c, lam)
    fw = sensor.full_well_e
    if c[-1] >= fw:  # charges at or above the full well are read as full_well_e
        above = c >= fw
        charge = np.concatenate([c[~above].astype(float), [fw]])
        pc = np.concatenate([pc[~above], [pc[above].sum() + pdtrc(float(c[-1]), lam)]])
    else:
        charge = c.astype(float)
    g, b, sr = sensor.gain_e_per_adu, sensor.bias_adu, sensor.read_noise_e
    lo, hi = (int(sensor.digitise(v)) for v in (charge.min() - 12 * sr, charge.max() + 12 * sr))
    adu = np.arange(lo, hi + 1)
    if sr == 0:
        a = sensor.digitise(charge).astype(np.int64)
        pmf = np.bincount(a - lo, weights=pc, minlength=adu.size)
    else:
        # P(adu = a | charge) = Φ((g(a + ½ - b) - charge)/σ) - Φ((g(a - ½ - b) - charge)/σ)
        edges = g * (np.arange(lo, hi + 2) - 0.5 - b)
        cdf = ndtr((edges[None, :] - charge[:, None]) / sr)
        cdf[:, 0] = 0.0  # the lowest ADU takes everything below (the ADC clip, or a tail < 1e-30)
        cdf[:, -1] = 1.0  # the highest takes everything above
        pmf = pc @ np.diff(cdf, axis=1)
    pmf = np.clip(pmf, 0.0, None)
    return adu.astype(np.int64), pmf / pmf.sum()


class ConstantLevelSampler:
    """Fast exact draws of ADU values for pixels that all have expected charge ``lam_e``.

    Inverse-CDF sampling with 32-bit uniform integers: the top 16 bits index a
    table that settles almost every draw; the few draws whose table slot spans
    a CDF step get their low 16 bits and are settled by a binary search on the
    full 32 bits (probabilities are resolved to 2**-32).
    """

    def __init__(self, lam_e: float, sensor: SensorModel):
        adu, pmf = adu_distribution(lam_e, sensor)
        self.lam_e = float(lam_e)
        self.adu = adu.astype(np.uint16)
        cdf = np.cumsum(pmf)[:-1]
        # draw u in [0, 2^32): value index = #thresholds <= u
        self._thresholds = np.round(cdf * 2.0**32).astype(np.uint64)
        slots = np.arange(1 << 16, dtype=np.uint64) << np.uint64(16)
        first = np.searchsorted(self._thresholds, slots, side="right")
        last = np.searchsorted(self._thresholds, slots + np.uint64(0xFFFF), side="right")
        # slots whose range spans a CDF step hold a sentinel: an ADU value outside the support
        lo, hi = int(self.adu[0]), int(self.adu[-1])
        self._sentinel = np.uint16(hi + 1 if hi < 65535 else lo - 1)
        self._table = np.where(first == last, self.adu[np.minimum(first, len(self.adu) - 1)], self._sentinel).astype(
            np.uint16
        )

    def sample(self, shape, rng: np.random.Generator) -> np.ndarray:
        """ADU values (uint16) of the given shape."""
        # the top 16 bits of a 32-bit uniform draw; the low 16 bits are drawn only where needed
        from startrack.render.sensor_kernels import _lookup_marking

        n = int(np.prod(shape))
        head, body = uint16_draws(rng, n)
        out = np.empty(n, np.uint16)
        marked = np.empty(n, np.int64)
        amb = marked[: _lookup_marking(self._table, head, body, out, self._sentinel, marked)]
        if amb.size:
            k = int(np.searchsorted(amb, head.size))  # amb is increasing: its first k draws are in head
            hi16 = np.concatenate([head[amb[:k]], body[amb[k:] - head.size]])
            lo16 = rng.integers(0, 1 << 16, size=amb.size, dtype=np.uint64)
            u = (hi16.astype(np.uint64) << np.uint64(16)) | lo16
            out[amb] = self.adu[np.searchsorted(self._thresholds, u, side="right")]
        return out.reshape(shape)


def uint16_draws(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``rng.integers(0, 2**16, size=n, dtype=np.uint16)`` as ``head ++ body[:n - head.size]`` (uint16).

    The same draws, leaving ``rng`` in the same state. For numpy's PCG64 (``default_rng``) they are read
    from the 64-bit outputs directly, about twice as fast: numpy splits each 64-bit output into two
    32-bit ones (low half first, the high half kept in the generator for its next 32-bit draw) and each
    32-bit draw into two 16-bit ones (low half first), so the draws are the little-endian 16-bit words
    of the outputs, after the two of a 32-bit half the generator still holds (``head``). Other bit
    generators (and tiny ``n``) draw through ``rng.integers`` (``head`` empty).
    """
    n = int(n)
    bg = rng.bit_generator
    if type(bg) is not np.random.PCG64 or n < 8:
        return np.zeros(0, np.uint16), rng.integers(0, 1 << 16, size=n, dtype=np.uint16)
    state = bg.state
    head = np.zeros(0, np.uint16)
    if state["has_uint32"]:
        head = np.array([state["uinteger"]], np.uint32).view(np.uint16)
    n32 = (n - head.size + 1) // 2  # 32-bit draws taken from new outputs
    raw = bg.random_raw((n32 + 1) // 2)
    after = bg.state
    after["has_uint32"] = n32 % 2  # an odd count leaves the last output's high half held
    after["uinteger"] = int(raw[-1] >> np.uint64(32))
    bg.state = after
    return head, raw.view(np.uint16)


__all__ = ["SensorModel", "charge_map", "sample_adu", "adu_distribution", "ConstantLevelSampler", "uint16_draws"]
