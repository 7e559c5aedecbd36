"""Render star-tracker frames of a scene: stars, false stars, background, hot pixels, sensor noise.

One frame (see startrack.scene for the parameters):

1. the catalogue stars (Hp <= render_mag_limit) whose apparent direction falls on
   the imager of the *actual* camera, at mid-exposure attitude ``R_cam_icrs``;
   the apparent direction is the catalogue one displaced by stellar aberration
   when the scene's ``[observer]`` gives a time and/or a velocity
   (startrack.aberration), else the catalogue direction itself;
2. their flux ``zero_point_photons_per_s * quantum_efficiency * 10**(-0.4 m) * exposure_s``
   electrons, with ``m = mag + colour_term * (B−V)`` (``[photometry]``; B−V 0.6 where the
   catalogue has none), times the vignetting throughput at the star (``[vignetting]``, then the
   ``[photometry]`` faint-end term and flux scatter when set,
   startrack.render.optics), spread by the pixel-integrated Gaussian PSF (startrack.render.psf;
   its σ may grow across the field and it may be elliptical, ``[optics]``; with
   ``psf_halo_fraction`` h > 0 a share h of the light goes to a broad circular halo Gaussian) along
   the path the body rate sweeps (startrack.render.motion);
3. false stars ("spikes"): U[0, max_count] point sources, uniform on the
   imager, magnitude uniform in the scene's spike range, not smeared;
4. sky background (optionally a linear gradient, vignetted), dark current, hot pixels
   (random ones and those of the ``hot_pixel_map`` file);
5. the detector (startrack.render.sensor): Poisson shot noise, full well,
   read noise, gain, bias, bit depth; with ``[sensor] noise_correlation_px`` > 0 the noise is
   correlated between neighbouring pixels at the same per-pixel σ (startrack.render.correlated);
   with ``rgb`` and ``[output] channel_noise_correlation`` < 1 three colour channels, each with a
   noise of its own (startrack.render.channels);
6. the camera's output (startrack.render.output, ``[output]``): tone curve, dark subtraction,
   the file's sample type (per channel; the frame's ``image`` is then the channels' mean, as
   startrack's reader makes it).

Random draws, in order, come from the one generator given: spikes (count,
positions, magnitudes), the stars' flux scatter (only with ``[photometry] flux_scatter_mag`` > 0),
their position scatter (only with ``[optics] position_scatter_px`` > 0), then the pixel noise.
``frame_rng(seed, i)`` is the generator of frame ``i`` of a scene, so frames are independent of how many are
made; ``frame_attitude`` draws frame ``i``'s attitude from it first.

A scene with ``[sequence]`` connects its frames: frame 0 has the attitude above,
frame ``i`` is at ``i * frame_interval_s`` with ``R_i = exp(-[ω_i Δt ×]) R_(i-1)``
(ω_i the frame's rate, camera axes, :meth:`Scene.sequence_rates_deg_s`; the
convention of startrack.app.tracker and of the smear, startrack.render.motion:
a fixed star's camera direction moves as ``b(τ) = exp(-[ω×] τ) b(0)``), and the
exposure is smeared with ω_i. Each frame still draws (and, after frame 0,
discards) its random attitude first, so its spikes and noise are the same draws
as without the sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from startrack.aberration import apparent_catalog
from startrack.attitude import R_from_radec_roll, quaternion_from_matrix, radec_roll_from_R, random_attitudes
from startrack.camera import stars_in_view
from startrack.geometry import rotation_exp
from startrack.imageio import to_grey
from startrack.render.channels import channel_adu
from startrack.render.correlated import correlated_adu
from startrack.render.motion import smear_steps, smeared_positions, trail_ends
from startrack.render.optics import psf_sigma_at, throughput_map, vignetting_throughput
from startrack.render.output import stored_levels
from startrack.render.psf import accumulate, psf_stamps
from startrack.render.sensor import ConstantLevelSampler, SensorModel, sample_adu

B_V_DEFAULT = 0.6
"""B−V (mag) of a star the catalogue gives none for, in the colour term (every Hipparcos-2 entry has one)."""


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame ``index`` of a scene with seed ``seed``."""
    return np.random.default_rng([int(seed), int(index)])


def frame_attitude(scene, index: int, rng: np.random.Generator) -> np.ndarray:
    """``R_cam_icrs`` of frame ``index``: uniform random (drawn from ``rng``) or the scene's fixed list."""
    a = scene.attitude
    if a.mode == "fixed":
        k = int(index) % len(a.ra_deg)
        return R_from_radec_roll(a.ra_deg[k], a.dec_deg[k], a.roll_deg[k])
    return random_attitudes(rng, 1)[0]


def star_flux_e(mag, scene) -> np.ndarray:
    """Electrons collected over the exposure from stars of (effective) magnitude ``mag``, before vignetting."""
    s = scene.sensor
    return s.zero_point_photons_per_s * s.quantum_efficiency * s.exposure_s * 10.0 ** (-0.4 * np.asarray(mag, float))


def faint_end_flux_e(flux_e, knee_e: float, slope: float) -> np.ndarray:
    """Star fluxes (electrons) through the ``[photometry]`` faint-end term: ``F (1 + knee_e/F)**(-slope)``
    (F where ``knee_e`` or ``slope`` is 0)."""
    f = np.asarray(flux_e, float)
    if knee_e <= 0 or slope <= 0:
        return f
    with np.errstate(divide="ignore"):
        return np.where(f > 0, f * (1.0 + float(knee_e) / np.maximum(f, 1e-300)) ** (-float(slope)), 0.0)


def effective_mag(mag, b_v, scene) -> np.ndarray:
    """The magnitude the camera sees: ``mag + colour_term * (B−V)`` (B−V :data:`B_V_DEFAULT` where NaN)."""
    c = scene.photometry.colour_term
    mag = np.asarray(mag, float)
    if c == 0:
        return mag
    bv = np.asarray(b_v, float)
    return mag + c * np.where(np.isfinite(bv), bv, B_V_DEFAULT)


def hot_pixel_table(scene) -> tuple[np.ndarray, np.ndarray]:
    """``(flat_index (M,) int64, e_per_s (M,))``: the random hot pixels and those of the map, sorted, rates summed."""
    idx = hot_pixel_positions(scene)
    rates = np.full(idx.size, float(scene.sensor.hot_pixel_e_per_s))
    map_idx, map_rates = scene.hot_pixel_map()
    if map_idx.size == 0:
        return idx, rates
    both = np.union1d(idx, map_idx)
    total = np.zeros(both.size)
    np.add.at(total, np.searchsorted(both, idx), rates)
    np.add.at(total, np.searchsorted(both, map_idx), map_rates)
    return both, total


def hot_pixel_positions(scene) -> np.ndarray:
    """Flat indices (row * W + col) of the scene's hot pixels, fixed by ``hot_pixel_seed``."""
    s, c = scene.sensor, scene.camera
    n = int(s.hot_pixel_count)
    npx = c.width_px * c.height_px
    if n > npx:
        raise ValueError(f"{scene.source}: [sensor] hot_pixel_count = {n} exceeds the {npx} pixels of the imager")
    if n == 0:
        return np.zeros(0, np.int64)
    return np.sort(np.random.default_rng(s.hot_pixel_seed).choice(npx, size=n, replace=False)).astype(np.int64)


def background_rate_e_per_s(scene) -> np.ndarray | float:
    """Sky + dark rate per pixel (e/s): a float when flat, else a (H, W) map (gradient, vignetting)."""
    b, c = scene.background, scene.camera
    base = b.sky_e_per_s
    gx, gy = b.gradient_fraction
    dark = scene.sensor.dark_current_e_per_s
    vig = scene.vignetting
    vignetted = vig.applies_to_background and any(vig.radial_coeffs) and base != 0
    if ((gx == 0 and gy == 0) or base == 0) and not vignetted:
        return float(base + dark)
    x = np.arange(c.width_px) / (c.width_px - 1) - 0.5
    y = np.arange(c.height_px) / (c.height_px - 1) - 0.5
    sky = base * (1.0 + gx * x[None, :] + gy * y[:, None])
    if vignetted:
        sky = sky * throughput_map(vig.radial_coeffs, c.width_px, c.height_px)
    return sky + dark


@dataclass
class RenderedFrame:
    """One rendered frame: the image (H, W) as the camera stores it (uint16 ADU; uint8 when ``bit_depth = 8``;
    through the ``[output]`` tone curve) and its truth (see :meth:`Renderer.render`).

    With colour channels of their own noise (``[output] channel_noise_correlation`` < 1) ``channels`` holds
    the stored (H, W, 3) samples and ``image`` is what startrack's reader makes of them (their mean, float32,
    :func:`startrack.imageio.to_grey`); otherwise ``channels`` is None."""

    image: np.ndarray
    truth: dict = field(repr=False)
    channels: np.ndarray | None = field(default=None, repr=False)

    @property
    def stored(self) -> np.ndarray:
        """The samples the file holds: ``channels`` where the channels differ, else ``image``."""
        return self.image if self.channels is None else self.channels


class Renderer:
    """Renders frames of one scene; holds what frames share (catalogue, cameras, noise tables).

    Parameters
    ----------
    scene : startrack.scene.Scene
    catalog : startrack.catalog.Catalog, optional
        Stars to draw; default the scene's catalogue at ``render_mag_limit``.

    Attributes
    ----------
    velocity_kms : (3,) ndarray or None
        The observer's velocity w.r.t. the barycentre (km/s, ICRS axes) that aberrates the
        stars, from the scene's ``[observer]``; None: no aberration.
    apparent : startrack.catalog.Catalog
        ``catalog`` at the apparent directions (``catalog`` itself without aberration).
    """

    def __init__(self, scene, catalog=None):
        self.scene = scene
        self.catalog = scene.load_catalog(render=True) if catalog is None else catalog
        self.velocity_kms = scene.observer_velocity_kms()
        self.apparent = apparent_catalog(self.catalog, self.velocity_kms)
        self.nominal = scene.nominal_camera()
        self.actual = scene.actual_camera()
        s = scene.sensor
        self.sensor = SensorModel.of_scene(s)
        self.hot_pixels, self.hot_rates_e_per_s = hot_pixel_table(scene)
        rate = background_rate_e_per_s(scene)
        self.background_e = rate * s.exposure_s  # expected charge per pixel (float or (H, W))
        self.noise_correlation_px = float(s.noise_correlation_px)
        o = scene.output
        self.channel_rho = float(o.channel_noise_correlation) if o.rgb else 1.0  # < 1: channels of their own noise
        white_flat = np.isscalar(self.background_e) and self.noise_correlation_px == 0 and self.channel_rho == 1
        self._sampler = ConstantLevelSampler(self.background_e, self.sensor) if white_flat else None
        self.rate_rad_per_s = np.radians(np.asarray(scene.motion.angular_rate_deg_per_s, float))
        self._sequence: dict[int, tuple[list, np.ndarray]] = {}  # seed -> (attitudes so far, rates deg/s)

    @property
    def shape(self) -> tuple[int, int]:
        return self.actual.height_px, self.actual.width_px

    def signal_e(self, R_cam_icrs, rng: np.random.Generator, n_spikes: int | None = None, rate_rad_per_s=None):
        """Noise-free signal of the stars and spikes: sparse (flat index, electrons) and the truth lists.

        ``n_spikes`` fixes the number of spikes; default U[0, max_count] from ``rng``.
        ``rate_rad_per_s`` (camera axes) smears the stars; default the scene's ``[motion]`` rate.
        """
        sc = self.scene
        rate = self.rate_rad_per_s if rate_rad_per_s is None else np.asarray(rate_rad_per_s, float)
        W, H = self.actual.width_px, self.actual.height_px
        R = np.asarray(R_cam_icrs, float)
        rows, v, px = stars_in_view(self.apparent, R, self.actual)
        mag = self.catalog.mag[rows]
        # the false stars' draws come first (the star stamps draw nothing), then the stars' flux scatter
        n = int(rng.integers(0, sc.false_stars.max_count + 1)) if n_spikes is None else int(n_spikes)
        sx = rng.uniform(-0.5, W - 0.5, n)
        sy = rng.uniform(-0.5, H - 0.5, n)
        lo, hi = sc.spike_mag_range
        smag = rng.uniform(lo, hi, n)
        sflux = star_flux_e(smag, sc)
        flux = self._star_flux_e(rows, px, rng)
        o = sc.optics
        offset = None
        if o.position_scatter_px > 0:  # each star's image off the camera model's point (truth: where it lands)
            offset = rng.normal(0.0, o.position_scatter_px, px.shape)
            px = px + offset
        shape = {"ellipticity": o.psf_ellipticity, "angle_deg": o.psf_angle_deg}
        h = float(o.psf_halo_fraction)
        core = flux if h == 0 else flux * (1.0 - h)
        n_steps, fs, vs = self._smeared_stamps(px, v, core, rate, o.psf_sigma_px, shape, offset)
        if h > 0:  # the PSF's wings: a broad circular Gaussian with its own (fewer) smear steps
            _, f_h, v_h = self._smeared_stamps(px, v, flux * h, rate, o.psf_halo_sigma_px, {}, offset)
            fs, vs = np.concatenate([fs, f_h]), np.concatenate([vs, v_h])
        if n:
            if sc.false_stars.sigma_px is None:  # the PSF's shape
                ssig = psf_sigma_at(sx, sy, o.psf_sigma_px, o.psf_sigma_radial_fraction, W, H)
                f2, v2 = psf_stamps(sx, sy, sflux if h == 0 else sflux * (1.0 - h), ssig, W, H, **shape)
                if h > 0:
                    hsig = psf_sigma_at(sx, sy, o.psf_halo_sigma_px, o.psf_sigma_radial_fraction, W, H)
                    f3, v3 = psf_stamps(sx, sy, sflux * h, hsig, W, H)
                    f2, v2 = np.concatenate([f2, f3]), np.concatenate([v2, v3])
            else:
                f2, v2 = psf_stamps(sx, sy, sflux, sc.spike_sigma_px, W, H)
            fs, vs = np.concatenate([fs, f2]), np.concatenate([vs, v2])
        idx, val = accumulate(fs, vs)
        stars = [
            {"hip": int(h), "x": float(p[0]), "y": float(p[1]), "mag": float(m), "flux_e": float(f)}
            for h, p, m, f in zip(self.catalog.hip[rows], px, mag, flux)
        ]
        if n_steps > 1:  # a trailed star's light lies along its trail: the truth records its ends
            ends = trail_ends(self.actual, v, rate, sc.sensor.exposure_s)
            if offset is not None:
                ends = ends + offset
            for s, a, b in zip(stars, ends[0], ends[1]):
                s["trail_px"] = [[float(a[0]), float(a[1])], [float(b[0]), float(b[1])]]
        spikes = [
            {"x": float(x), "y": float(y), "mag": float(m), "flux_e": float(f)}
            for x, y, m, f in zip(sx, sy, smag, sflux)
        ]
        return idx, val, stars, spikes

    def _star_flux_e(self, rows, px, rng: np.random.Generator) -> np.ndarray:
        """Electrons over the exposure of the catalogue stars ``rows`` at pixels ``px`` (N, 2): colour term,
        vignetting, the ``[photometry]`` faint-end term and flux scatter (drawn from ``rng`` when set)."""
        sc, W, H = self.scene, self.actual.width_px, self.actual.height_px
        flux = star_flux_e(effective_mag(self.catalog.mag[rows], self.catalog.b_v[rows], sc), sc)
        if any(sc.vignetting.radial_coeffs):
            flux = flux * vignetting_throughput(px[:, 0], px[:, 1], sc.vignetting.radial_coeffs, W, H)
        ph = sc.photometry
        if ph.faint_knee_e > 0 and ph.faint_slope > 0:
            flux = faint_end_flux_e(flux, ph.faint_knee_e, ph.faint_slope)
        if ph.flux_scatter_mag > 0:
            flux = flux * 10.0 ** (-0.4 * rng.normal(0.0, ph.flux_scatter_mag, flux.size))
        return flux

    def _smeared_stamps(self, px, v, flux, rate, sigma0_px: float, shape: dict, offset=None):
        """``(n_steps, flat_index, value)``: Gaussian stamps of σ ``sigma0_px`` (px, at the imager centre; the
        scene's radial growth applied) of stars at ``px`` (N, 2; directions ``v`` (N, 3)) along the path the
        ``rate`` (rad/s) sweeps, in as many smear steps as resolve the narrowest σ; ``offset`` (N, 2) px, when
        given, moves each star's path as it moved ``px`` (the position scatter)."""
        o, W, H, t = self.scene.optics, self.actual.width_px, self.actual.height_px, self.scene.sensor.exposure_s
        sigma_min = sigma0_px * min(1.0, 1.0 + o.psf_sigma_radial_fraction)  # the smear steps resolve it
        n_steps = smear_steps(self.actual, v, rate, t, sigma_min)
        if n_steps > 1:
            path = smeared_positions(self.actual, v, rate, t, n_steps)
            if offset is not None:
                path = path + offset
            x, y = path[..., 0].ravel(), path[..., 1].ravel()
            sigma = psf_sigma_at(x, y, sigma0_px, o.psf_sigma_radial_fraction, W, H)
            return n_steps, *psf_stamps(x, y, np.tile(flux / n_steps, n_steps), sigma, W, H, **shape)
        sigma = psf_sigma_at(px[:, 0], px[:, 1], sigma0_px, o.psf_sigma_radial_fraction, W, H)
        return n_steps, *psf_stamps(px[:, 0], px[:, 1], flux, sigma, W, H, **shape)

    def expose(self, signal_index, signal_e, rng: np.random.Generator) -> np.ndarray:
        """Add background, dark current, hot pixels and detector noise to a sparse signal: (H, W) uint16 ADU.

        ``signal_index`` holds unique flat indices, as :meth:`signal_e` gives them. With colour channels of
        their own noise, (H, W, 3) (:func:`startrack.render.channels.channel_adu`).
        """
        H, W = self.shape
        t = self.scene.sensor.exposure_s
        hot_e = self.hot_rates_e_per_s * t
        if self._sampler is None:  # varying background or correlated noise: every pixel drawn
            lam = np.array(np.broadcast_to(self.background_e, (H, W)), float).reshape(-1)
            lam[signal_index] += signal_e  # the indices are unique (psf.accumulate): one addition each, as np.add.at
            lam[self.hot_pixels] += hot_e
            if self.channel_rho < 1:
                return channel_adu(lam.reshape(H, W), self.sensor, self.channel_rho, rng, self.noise_correlation_px)
            if self.noise_correlation_px > 0:
                return correlated_adu(lam.reshape(H, W), self.sensor, self.noise_correlation_px, rng)
            return sample_adu(lam, self.sensor, rng).reshape(H, W)
        img = self._sampler.sample(H * W, rng)
        if len(self.hot_pixels):
            idx = np.union1d(signal_index, self.hot_pixels)
            sig = np.zeros(idx.size)
            sig[np.searchsorted(idx, signal_index)] = signal_e
            sig[np.searchsorted(idx, self.hot_pixels)] += hot_e
        else:
            idx, sig = signal_index, signal_e
        if idx.size:
            img[idx] = sample_adu(self.background_e + sig, self.sensor, rng)
        return img.reshape(H, W)

    def render(
        self,
        R_cam_icrs,
        rng: np.random.Generator,
        n_spikes: int | None = None,
        frame_index: int | None = None,
        rate_deg_s=None,
        time_s: float | None = None,
    ) -> RenderedFrame:
        """Render one frame at attitude ``R_cam_icrs`` (ICRS → camera, at mid-exposure).

        ``rate_deg_s`` (3,), camera axes, smears the exposure instead of the scene's ``[motion]``
        rate; with ``time_s`` (s) too, the truth records both (frames of a ``[sequence]``).

        Returns
        -------
        RenderedFrame
            ``image``: (H, W) uint16 ADU (uint8 when ``bit_depth = 8``), after the ``[output]`` tone
            curve and dark subtraction (the file's values; rgb and JPEG coding happen when it is
            written, startrack.frames). ``truth``: a JSON-ready dict with
            ``R_cam_icrs`` (3×3 list), ``quaternion_wxyz``, ``ra_deg``, ``dec_deg``,
            ``roll_deg`` (boresight, tetra3 roll), ``stars`` (every rendered
            catalogue star, brightest first: ``hip``, ``x``, ``y`` (px, actual
            camera, mid-exposure), ``mag`` (Hp), ``flux_e`` (expected electrons, colour term
            and vignetting included), and ``trail_px`` when the rate smears the stars: the
            trail's ends ``[[x, y] at the exposure's start, [x, y] at its end]``, px, between
            which its light lies, :func:`startrack.render.motion.trail_ends`), ``spikes``
            (``x``, ``y``, ``mag``, ``flux_e``),
            ``hot_pixels`` (``x``, ``y``, and ``e_per_s`` with a hot-pixel map),
            ``obstime_utc`` (ISO 8601 UTC of the scene's ``[observer]``, or None) and
            ``observer_velocity_kms`` (the velocity that aberrated the stars, km/s, ICRS
            axes, or None), and ``frame``, ``scene``, ``image_shape``. Star pixels are
            at the apparent (aberrated) directions; ``R_cam_icrs`` maps ICRS to the camera.
        """
        R = np.asarray(R_cam_icrs, float)
        rate_rad = None if rate_deg_s is None else np.radians(np.asarray(rate_deg_s, float))
        idx, val, stars, spikes = self.signal_e(R, rng, n_spikes, rate_rad_per_s=rate_rad)
        image = stored_levels(self.expose(idx, val, rng), self.scene.output, self.scene.sensor.bit_depth)
        channels = None
        if image.ndim == 3:  # colour channels of their own noise: the frame is what the reader makes of them
            channels, image = image, to_grey(image)
        ra, dec, roll = radec_roll_from_R(R)
        W = self.actual.width_px
        truth = {
            "frame": None if frame_index is None else int(frame_index),
            "scene": self.scene.name,
            "image_shape": [int(image.shape[0]), int(image.shape[1])],
            "R_cam_icrs": R.tolist(),
            "quaternion_wxyz": quaternion_from_matrix(R).tolist(),
            "ra_deg": ra,
            "dec_deg": dec,
            "roll_deg": roll,
            "stars": stars,
            "spikes": spikes,
            "hot_pixels": self._hot_pixel_truth(W),
            "obstime_utc": self.scene.obstime_utc,
            "observer_velocity_kms": None if self.velocity_kms is None else [float(x) for x in self.velocity_kms],
        }
        if time_s is not None:
            truth["time_s"] = float(time_s)
        if rate_deg_s is not None:
            truth["body_rate_deg_s"] = [float(w) for w in rate_deg_s]
        return RenderedFrame(image=image, truth=truth, channels=channels)

    def _hot_pixel_truth(self, W: int) -> list[dict]:
        """``{x, y}`` of every hot pixel, with its ``e_per_s`` when the scene has a hot-pixel map."""
        if self.scene.sensor.hot_pixel_map is None:
            return [{"x": int(i % W), "y": int(i // W)} for i in self.hot_pixels]
        return [
            {"x": int(i % W), "y": int(i // W), "e_per_s": float(r)}
            for i, r in zip(self.hot_pixels, self.hot_rates_e_per_s)
        ]

    def render_index(self, index: int, seed: int | None = None) -> RenderedFrame:
        """Frame ``index`` of the scene: its generator ``frame_rng(seed, index)``, attitude, then render."""
        seed = self.scene.frames.seed if seed is None else int(seed)
        rng = frame_rng(seed, index)
        R = frame_attitude(self.scene, index, rng)
        if not self.scene.is_sequence:
            return self.render(R, rng, frame_index=index)
        R, rate_deg_s = self.sequence_state(index, seed)
        return self.render(
            R, rng, frame_index=index, rate_deg_s=rate_deg_s, time_s=index * self.scene.sequence.frame_interval_s
        )

    def sequence_state(self, index: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(R_cam_icrs, rate_deg_s)`` of frame ``index`` of the scene's ``[sequence]`` (module docstring).

        Attitudes are propagated from frame 0 and kept, so a whole sequence costs one step a frame.
        """
        if int(index) < 0:
            raise ValueError(f"frame index must be >= 0, got {index}")
        seed = self.scene.frames.seed if seed is None else int(seed)
        Rs, rates = self._sequence.get(seed, (None, None))
        if Rs is None or rates.shape[0] <= index:
            n = max(int(index) + 1, self.scene.frames.count)
            rates = self.scene.sequence_rates_deg_s(n, seed)
            Rs = Rs or [frame_attitude(self.scene, 0, frame_rng(seed, 0))]
            self._sequence[seed] = (Rs, rates)
        dt = self.scene.sequence.frame_interval_s
        while len(Rs) <= index:
            k = len(Rs)
            Rs.append(rotation_exp(-np.radians(rates[k]) * dt) @ Rs[-1])
        return Rs[index], rates[index]


def render_frame(
    scene, R_cam_icrs, rng: np.random.Generator, catalog=None, n_spikes: int | None = None
) -> tuple[np.ndarray, dict]:
    """Render one frame of ``scene``: ``(image uint16 (H, W), truth dict)``; see :meth:`Renderer.render`.

    For many frames build one :class:`Renderer` and call its ``render`` (it
    loads the catalogue and noise tables once).
    """
    fr = Renderer(scene, catalog).render(R_cam_icrs, rng, n_spikes=n_spikes)
    return fr.image, fr.truth


__all__ = [
    "Renderer",
    "RenderedFrame",
    "render_frame",
    "frame_rng",
    "frame_attitude",
    "star_flux_e",
    "effective_mag",
    "faint_end_flux_e",
    "hot_pixel_positions",
    "hot_pixel_table",
    "B_V_DEFAULT",
    "background_rate_e_per_s",
]
