"""rerun logging shared by every command (``--rrd FILE.rrd`` or ``--rerun``).

Usage::

    from startrack.app import viz
    v = viz.init("startrack simulate", rrd="out.rrd")     # or spawn=True, or viz.disabled()
    v.set_frame(3)                                          # the "frame" sequence timeline
    v.log_image("frame/image", image)
    v.log_points("frame/stars", xy_px, labels=["HIP 32349", ...])
    v.log_attitude("frame/attitude", R_cam_icrs)
    v.close()

A disabled :class:`Viz` accepts every call and does nothing, so callers never
test whether logging is on. Pixel positions are given in startrack's
convention ((0, 0) the centre of the top-left pixel) and shifted by +0.5 px
for rerun, whose pixel centres are at half-integers, so that points sit on the
image where they belong.

Works with rerun-sdk 0.23 and later: it uses only ``RecordingStream`` with
``save``/``connect_grpc``/``set_time(timeline, sequence=...)``/``log`` (``--rerun`` starts the
``rerun`` viewer itself, bound to 127.0.0.1, and reports a viewer that does not start) and the
archetypes ``Image``, ``Points2D``, ``TextDocument``, ``Scalars`` (``Scalar``
before 0.23).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from startrack.attitude import quaternion_from_matrix, radec_roll_from_R

FRAME_TIMELINE = "frame"
RERUN_PIXEL_OFFSET = 0.5


class Viz:
    """A rerun recording, or a no-op when ``recording`` is None."""

    def __init__(self, recording=None, rrd_path: Path | None = None):
        self.rec = recording
        self.rrd_path = rrd_path

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    def set_frame(self, index: int) -> None:
        """Set the ``frame`` sequence time of what is logged next."""
        if self.rec is not None:
            self.rec.set_time(FRAME_TIMELINE, sequence=int(index))

    def log_image(self, path: str, image) -> None:
        """Log an image (H, W) or (H, W, 3) of any integer or float dtype, as is."""
        if self.rec is not None:
            import rerun as rr

            self.rec.log(path, rr.Image(np.ascontiguousarray(image)))

    def log_points(self, path: str, xy_px, labels=None, colors=None, radii=None, show_labels=None) -> None:
        """Log 2-D points (N, 2) in startrack pixel coordinates, with optional labels and colours.

        ``colors`` is one RGB(A) triple for all points or (N, 3|4) uint8; ``radii``
        is in px (a scalar or (N,)).
        """
        if self.rec is None:
            return
        import rerun as rr

        xy = np.asarray(xy_px, float).reshape(-1, 2) + RERUN_PIXEL_OFFSET
        kw = {}
        if labels is not None:
            kw["labels"] = [str(s) for s in labels]
        if colors is not None:
            c = np.asarray(colors, np.uint8)
            kw["colors"] = np.broadcast_to(c, (len(xy), c.shape[-1])) if c.ndim == 1 else c
        if radii is not None:
            kw["radii"] = np.broadcast_to(np.asarray(radii, np.float32), (len(xy),))
        if show_labels is not None:
            kw["show_labels"] = bool(show_labels)
        self.rec.log(path, rr.Points2D(xy, **kw))

    def log_text(self, path: str, text: str, markdown: bool = False) -> None:
        if self.rec is not None:
            import rerun as rr

            self.rec.log(path, rr.TextDocument(text, media_type="text/markdown" if markdown else "text/plain"))

    def log_scalar(self, path: str, value: float) -> None:
        """Log one number on a time series (``Scalars`` in rerun >= 0.23, ``Scalar`` before)."""
        if self.rec is None:
            return
        import rerun as rr

        arch = rr.Scalars(float(value)) if hasattr(rr, "Scalars") else rr.Scalar(float(value))
        self.rec.log(path, arch)

    def log_attitude(self, path: str, R_cam_icrs, label: str = "attitude") -> None:
        """Log an attitude: a text panel (RA/Dec/roll, quaternion, matrix) and ra/dec/roll time series."""
        if self.rec is None:
            return
        R = np.asarray(R_cam_icrs, float)
        ra, dec, roll = radec_roll_from_R(R)
        q = quaternion_from_matrix(R)
        text = (
            f"{label}\nRA {ra:.6f} deg  Dec {dec:+.6f} deg  roll {roll:.6f} deg\n"
            f"q_wxyz [{q[0]:.9f}, {q[1]:.9f}, {q[2]:.9f}, {q[3]:.9f}]\nR_cam_icrs\n"
            + "\n".join("  " + "  ".join(f"{x:+.9f}" for x in row) for row in R)
        )
        self.log_text(f"{path}/text", text)
        for name, val in (("ra_deg", ra), ("dec_deg", dec), ("roll_deg", roll)):
            self.log_scalar(f"{path}/{name}", val)

    def close(self) -> None:
        """Flush and finish the recording (the .rrd file is complete afterwards)."""
        if self.rec is not None:
            try:
                self.rec.flush()
            finally:
                self.rec.disconnect()
            self.rec = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def disabled() -> Viz:
    """A Viz that logs nothing."""
    return Viz(None)


VIEWER_HOST = "127.0.0.1"
"""The address the spawned viewer's gRPC server binds to: this machine only (rerun's default is 0.0.0.0)."""
VIEWER_PORT = 9876
"""rerun's default port; a viewer already listening there on this machine is reused."""
VIEWER_START_TIMEOUT_S = 20.0
"""How long to wait for a spawned viewer to listen, s."""
VIEWER_SETTLE_S = 1.0
"""How long a viewer must stay alive once it listens before it counts as started (one without a display
listens, then exits), s."""


def init(name: str, rrd=None, spawn: bool = False, recording_id: str | None = None, port: int | None = None) -> Viz:
    """Start a recording named ``name``: saved to ``rrd`` (a path), or streamed to a viewer.

    With ``spawn``, a viewer already listening on ``VIEWER_HOST:port`` (default :data:`VIEWER_PORT`) is
    used; else one is started, bound to :data:`VIEWER_HOST` (never all interfaces), and ``RuntimeError``
    says why when it does not start (no display, no ``rerun`` executable) instead of a recording that
    goes nowhere.
    With neither, returns a disabled Viz. ``recording_id`` makes the recording id
    deterministic (default: rerun picks one).
    """
    if rrd is None and not spawn:
        return disabled()
    import rerun as rr

    kw = {"recording_id": recording_id} if recording_id else {}
    rec = rr.RecordingStream(name, **kw)
    path = None
    if rrd is not None:
        path = Path(rrd)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(path))
    else:
        port = VIEWER_PORT if port is None else int(port)
        try:
            _spawn_viewer(port)
        except RuntimeError as exc:
            raise RuntimeError(
                f"--rerun could not start the rerun viewer ({exc}); save a recording with "
                "--rrd FILE.rrd and open it with `rerun FILE.rrd`"
            ) from exc
        rec.connect_grpc(f"rerun+http://{VIEWER_HOST}:{port}/proxy")
    return Viz(rec, path)


def _listening(port: int) -> bool:
    import socket

    try:
        with socket.create_connection((VIEWER_HOST, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def _viewer_executable() -> str:
    """The ``rerun`` viewer: on PATH, or installed beside this Python (a venv not on PATH)."""
    import shutil
    import sys

    exe = shutil.which("rerun")
    here = Path(sys.executable).parent / "rerun"
    if exe is None and here.exists():
        exe = str(here)
    if exe is None:
        raise RuntimeError("no `rerun` viewer executable on PATH (pip install rerun-sdk)")
    return exe


def viewer_command(exe: str, port: int) -> list[str]:
    """The command line of a viewer that listens on ``VIEWER_HOST:port`` only."""
    return [exe, "--bind", VIEWER_HOST, "--port", str(int(port)), "--expect-data-soon", "--memory-limit", "75%"]


def _spawn_viewer(port: int) -> None:
    """Start a detached viewer on ``VIEWER_HOST:port`` (or reuse a listening one); ``RuntimeError`` with the
    viewer's own error when it exits or does not listen in :data:`VIEWER_START_TIMEOUT_S`."""
    import subprocess
    import tempfile
    import time

    if _listening(port):
        return
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        viewer_command(_viewer_executable(), port),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=log,
        start_new_session=True,
    )
    deadline = time.monotonic() + VIEWER_START_TIMEOUT_S
    while time.monotonic() < deadline and proc.poll() is None:
        if _listening(port):
            time.sleep(VIEWER_SETTLE_S)
            if proc.poll() is None:
                log.close()
                return
            break
        time.sleep(0.1)
    if proc.poll() is None:  # neither listening nor exited: stop the viewer this call started
        proc.terminate()
        log.close()
        raise RuntimeError(f"the viewer did not listen on {VIEWER_HOST}:{port} within {VIEWER_START_TIMEOUT_S:g} s")
    log.seek(0)
    text = log.read().decode("utf-8", "replace")
    log.close()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and " INFO " not in ln]
    raise RuntimeError(f"the viewer exited with status {proc.returncode}" + (f": {lines[-1]}" if lines else ""))


def from_args(args, name: str) -> Viz:
    """The Viz that a command's ``--rrd FILE`` / ``--rerun`` options ask for (``startrack.cli.add_viz_options``).

    Raises ``RuntimeError`` when the viewer cannot be started (the CLI reports it as a usage error).
    """
    return init(name, rrd=getattr(args, "rrd", None), spawn=bool(getattr(args, "rerun", False)))


def log_frame(v: Viz, index: int, image, truth: dict, prefix: str = "frame") -> None:
    """Log a rendered frame: the image (unless None), true stars labelled with HIP numbers, spikes, hot
    pixels, attitude."""
    if not v.enabled:
        return
    v.set_frame(index)
    if image is not None:
        v.log_image(f"{prefix}/image", image)
    stars = truth.get("stars", [])
    v.log_points(
        f"{prefix}/image/stars",
        [[s["x"], s["y"]] for s in stars],
        labels=[f"HIP {s['hip']}" for s in stars],
        colors=[80, 220, 80],
        radii=4.0,
    )
    spikes = truth.get("spikes", [])
    v.log_points(
        f"{prefix}/image/spikes",
        [[s["x"], s["y"]] for s in spikes],
        labels=["spike"] * len(spikes),
        colors=[240, 70, 70],
        radii=4.0,
    )
    hot = truth.get("hot_pixels", [])
    if hot:
        v.log_points(f"{prefix}/image/hot_pixels", [[h["x"], h["y"]] for h in hot], colors=[240, 200, 40], radii=2.0)
    v.log_attitude(f"{prefix}/attitude", truth["R_cam_icrs"], label="true attitude (ICRS -> camera)")
    v.log_scalar(f"{prefix}/n_stars", len(stars))
    v.log_scalar(f"{prefix}/n_spikes", len(spikes))


def _display_array(image) -> np.ndarray:
    """An image as rerun shows it best: integral values in 0..255 as uint8, in 0..65535 as uint16, else float32."""
    a = np.asarray(image)
    if a.dtype.kind in "ui":
        return a
    f = np.asarray(a, np.float32)
    if f.size and np.all(np.isfinite(f)) and np.all(f == np.round(f)) and f.min() >= 0:
        top = float(f.max())
        if top <= 255:
            return f.astype(np.uint8)
        if top <= 65535:
            return f.astype(np.uint16)
    return f


def log_replay_pair(v: Viz, index: int, real_image, twin_image, truth: dict, prefix: str = "frames") -> None:
    """Log a replayed pair side by side: ``{prefix}/real/image`` and ``{prefix}/twin/image``.

    ``real_image`` (None: not readable) and ``twin_image`` are (H, W) arrays as startrack's reader gives
    them (the same units the centroider sees). The twin is logged as :func:`log_frame` logs a frame
    (under ``{prefix}/twin``: its rendered stars, spikes, hot pixels, attitude); the twin's stars are
    drawn on the real image too (``{prefix}/real/image/twin_stars``), so that an offset between the
    frames shows; ``{prefix}/pair`` names the real frame, exposure and sky.
    """
    if not v.enabled:
        return
    v.set_frame(index)
    stars = truth.get("stars", [])
    if real_image is not None:
        v.log_image(f"{prefix}/real/image", _display_array(real_image))
        v.log_points(
            f"{prefix}/real/image/twin_stars",
            [[s["x"], s["y"]] for s in stars],
            labels=[f"HIP {s['hip']}" for s in stars],
            colors=[80, 220, 80],
            radii=4.0,
            show_labels=False,
        )
    log_frame(v, index, None if twin_image is None else _display_array(twin_image), truth, prefix=f"{prefix}/twin")
    sky = truth.get("sky_e_per_s")
    v.log_text(
        f"{prefix}/pair",
        f"real  {truth.get('source_image', '?')}\ntwin  {truth.get('image', '?')}\n"
        f"exposure {truth.get('exposure_s', float('nan')):g} s"
        + ("" if sky is None else f", sky {sky:.4g} e/s")
        + f", {len(stars)} stars rendered",
    )


def log_arrows(v: Viz, path: str, origins_px, vectors_px, colors=None, labels=None) -> None:
    """Log 2-D arrows from ``origins_px`` (N, 2) along ``vectors_px`` (N, 2), startrack pixel coordinates."""
    if not v.enabled:
        return
    import rerun as rr

    o = np.asarray(origins_px, float).reshape(-1, 2) + RERUN_PIXEL_OFFSET
    kw = {}
    if colors is not None:
        kw["colors"] = np.broadcast_to(np.asarray(colors, np.uint8), (len(o), len(colors)))
    if labels is not None:
        kw["labels"] = [str(x) for x in labels]
    v.rec.log(path, rr.Arrows2D(origins=o, vectors=np.asarray(vectors_px, float).reshape(-1, 2), **kw))


def log_identification(v: Viz, index: int, res, prefix: str = "identify", residual_gain: float = 100.0) -> None:
    """Log one identified frame (a :class:`startrack.app.solver.FrameResult`).

    The image (when the frame came from one), every centroid, the identified stars
    labelled with HIP number and magnitude, the catalogue stars re-projected with the
    solved attitude through the camera it refers to (the in-frame fit when one was
    made), residual arrows (predicted − observed) magnified ``residual_gain`` times,
    and the attitude.
    """
    if not v.enabled:
        return
    v.set_frame(index)
    if getattr(res, "image", None) is not None:
        v.log_image(f"{prefix}/image", res.image)
    xy = np.column_stack([res.x_px, res.y_px])
    v.log_points(f"{prefix}/image/centroids", xy, colors=[120, 160, 255], radii=5.0)
    ident = res.identification
    v.log_text(
        f"{prefix}/status",
        f"{res.name}: {ident.status} by {ident.method}" + (f" ({ident.reason})" if ident.reason else ""),
    )
    acc = getattr(ident, "acceptance", None)
    if acc is not None:
        v.log_scalar(f"{prefix}/log10_false_match_probability", acc.log10_false_match_probability)
        v.log_text(f"{prefix}/acceptance", "\n".join(f"{k}: {val}" for k, val in acc.to_dict().items()))
    if not ident.ok:
        v.log_scalar(f"{prefix}/n_identified", 0)
        return
    cam = res.solved_camera
    sel = ident.hip >= 0
    rows = res.catalog.rows_of(ident.hip[sel])
    labels = [f"HIP {h} ({res.catalog.mag[r]:.1f})" for h, r in zip(ident.hip[sel], rows)]
    v.log_points(f"{prefix}/image/identified", xy[sel], labels=labels, colors=[80, 220, 80], radii=7.0)
    from startrack.camera import stars_in_view

    _, _, pred = stars_in_view(res.catalog, ident.R_cam_icrs, cam)
    v.log_points(f"{prefix}/image/catalogue", pred, colors=[240, 200, 40], radii=3.0)
    proj = cam.project(res.catalog.vectors_icrs[rows] @ np.asarray(ident.R_cam_icrs).T)
    log_arrows(
        v,
        f"{prefix}/image/residuals_x{residual_gain:g}",
        xy[sel],
        (proj - xy[sel]) * residual_gain,
        colors=[255, 90, 200],
    )
    v.log_attitude(f"{prefix}/attitude", ident.R_cam_icrs, label=f"solved attitude ({ident.method})")
    v.log_scalar(f"{prefix}/n_identified", int(sel.sum()))
    v.log_scalar(f"{prefix}/residual_rms_arcsec", float(ident.residual_rms_arcsec))
    log_sky_view(v, index, res)


def log_sky_view(v: Viz, index: int, res, prefix: str = "sky", field_factor: float = 1.5) -> None:
    """The camera on the celestial sphere (3-D): catalogue stars around the boresight as points on the
    unit sphere (ICRS), the identified ones highlighted, and the camera as a ``Transform3D`` (camera →
    ICRS rotation) with a ``Pinhole`` of the camera the attitude refers to, so rerun draws its frustum."""
    if not v.enabled or not res.ok:
        return
    import rerun as rr

    v.set_frame(index)
    cam = res.solved_camera
    R = np.asarray(res.identification.R_cam_icrs, float)
    cat = res.catalog
    half_fov = np.radians(cam.fov_deg()["diagonal"]) / 2 * field_factor
    near = cat.vectors_icrs @ R[2] > np.cos(min(half_fov, np.pi / 2))
    mags = cat.mag[near]
    v.rec.log(
        f"{prefix}/stars",
        rr.Points3D(cat.vectors_icrs[near], radii=np.clip(0.004 * (7.0 - mags), 5e-4, 0.02), colors=[200, 200, 255]),
    )
    ids = res.identification.hip[res.identification.hip >= 0]
    v.rec.log(
        f"{prefix}/identified",
        rr.Points3D(cat.vectors_of(ids), radii=0.006, colors=[80, 220, 80], labels=[f"HIP {h}" for h in ids]),
    )
    v.rec.log(f"{prefix}/camera", rr.Transform3D(mat3x3=R.T, translation=[0.0, 0.0, 0.0]))
    v.rec.log(
        f"{prefix}/camera",
        rr.Pinhole(
            focal_length=[cam.fx_px, cam.fy_px],
            principal_point=[cam.cx_px + RERUN_PIXEL_OFFSET, cam.cy_px + RERUN_PIXEL_OFFSET],
            width=cam.width_px,
            height=cam.height_px,
            image_plane_distance=0.3,
        ),
    )


def log_tracking(v: Viz, index: int, track_result, prefix: str = "identify") -> None:
    """Log the tracking state of one frame of a stream (a :class:`startrack.app.tracker.TrackResult`).

    On the ``frame`` timeline: ``{prefix}/tracked`` (1 for a tracked frame, 0 for lost-in-space or no
    usable stars), ``{prefix}/track/status`` (text: mode, result, the frame the prediction came from,
    the window), ``{prefix}/track/time_s`` (s, when known), the estimated body rate (camera axes) and its
    1σ per axis ``{prefix}/track/rate_deg_s/{wx,wy,wz}`` and ``.../rate_sigma_deg_s/...`` (or
    ``rate_deg_per_frame`` without frame times), and the predicted attitude of a tracked frame
    (``{prefix}/track/predicted``). The solved attitude itself is :func:`log_identification`'s.
    """
    if not v.enabled:
        return
    r = track_result
    v.set_frame(index)
    tracked = r.mode == "track"
    v.log_scalar(f"{prefix}/tracked", 1.0 if tracked else 0.0)
    ident = r.identification
    status = "identified" if r.ok else f"failed ({ident.reason if ident is not None else r.error})"
    how = {
        "track": f"tracked from frame {r.predicted_from} (window {r.window_px:.1f} px)" if tracked else "",
        "lost_in_space": "lost-in-space",
        "none": "no usable stars",
    }.get(r.mode, r.mode)
    v.log_text(
        f"{prefix}/track/status",
        f"frame {r.index} {r.name}: {how}, {status}" + ("" if r.time_s is None else f", t = {r.time_s:.6g} s"),
    )
    if r.time_s is not None:
        v.log_scalar(f"{prefix}/track/time_s", float(r.time_s))
    if tracked and r.R_predicted is not None:
        v.log_attitude(f"{prefix}/track/predicted", r.R_predicted, label=f"predicted from frame {r.predicted_from}")
    for name in ("rate_deg_s", "rate_sigma_deg_s", "rate_deg_per_frame", "rate_sigma_deg_per_frame"):
        w = getattr(r, name, None)
        if w is not None:
            for axis, val in zip(("wx", "wy", "wz"), np.asarray(w, float)):
                v.log_scalar(f"{prefix}/track/{name}/{axis}", float(val))


def log_calibration(v: Viz, cal, matches, prefix: str = "calibrate", residual_gain: float = 100.0) -> None:
    """Log a calibration: per frame the residual vectors before and after (magnified), and
    the convergence of f, cx, cy and the cost per solver iteration (timeline ``iteration``)."""
    if not v.enabled:
        return
    for i, (fr, fm) in enumerate(zip(cal.frames, matches)):
        v.set_frame(i)
        px = np.asarray(fm.px, float)
        if fr.residuals_before_px is not None:
            log_arrows(
                v,
                f"{prefix}/residuals_before_x{residual_gain:g}",
                px,
                fr.residuals_before_px * residual_gain,
                colors=[255, 120, 60],
            )
        if fr.residuals_after_px is not None:
            log_arrows(
                v,
                f"{prefix}/residuals_after_x{residual_gain:g}",
                px,
                fr.residuals_after_px * residual_gain,
                colors=[60, 200, 255],
            )
        v.log_points(
            f"{prefix}/stars",
            px,
            labels=[f"HIP {h}" for h in (fm.hip if fm.hip is not None else [])] or None,
            colors=[80, 220, 80],
            radii=4.0,
        )
        v.log_scalar(f"{prefix}/frame_rms_before_px", fr.rms_before_px)
        v.log_scalar(f"{prefix}/frame_rms_after_px", fr.rms_after_px)
    for k, rec in enumerate(cal.history):
        v.rec.set_time("iteration", sequence=k)
        for key in ("fx_px", "fy_px", "cx_px", "cy_px", "cost"):
            if key in rec and rec[key] is not None:
                v.log_scalar(f"{prefix}/convergence/{key}", float(rec[key]))
    v.log_text(
        f"{prefix}/result", "\n".join(f"{n} = {cal.estimate[n]:.6g} ± {cal.sigma[n]:.3g}" for n in cal.param_names)
    )


def set_sequence(v: Viz, timeline: str, value: int) -> None:
    """Set the sequence time ``value`` on ``timeline`` (e.g. ``"test"``) for what is logged next."""
    if v.enabled:
        v.rec.set_time(timeline, sequence=int(value))


def log_bar_chart(v: Viz, path: str, values, color=None) -> None:
    """Log a bar chart of ``values`` (1-D; the bars are in their order, NaN drawn as 0)."""
    if not v.enabled:
        return
    import rerun as rr

    vals = np.nan_to_num(np.asarray(values, float).ravel(), nan=0.0, posinf=0.0, neginf=0.0)
    kw = {} if color is None else {"color": [int(c) for c in color]}
    v.rec.log(path, rr.BarChart(vals, **kw))


def log_sample_identification(v: Viz, prefix: str, catalogue_px, catalogue_hip, observed_px, hip, true_hip) -> None:
    """Log one identified sample frame as 2-D points (startrack pixel coordinates, no image needed).

    ``{prefix}/catalogue``: the catalogue stars in view at the true attitude (``catalogue_px`` (M, 2),
    labelled with ``catalogue_hip``); ``{prefix}/observed``: every observation (``observed_px`` (N, 2):
    centroids, false stars too); ``{prefix}/identified``: the observations given a HIP number ``hip``
    (N,; -1 for none), green where it is ``true_hip`` (N,; -1 for a false star), red where wrong.
    """
    if not v.enabled:
        return
    cat = np.asarray(catalogue_px, float).reshape(-1, 2)
    v.log_points(
        f"{prefix}/catalogue", cat, labels=[f"HIP {h}" for h in catalogue_hip], colors=[240, 200, 40], radii=3.0
    )
    obs = np.asarray(observed_px, float).reshape(-1, 2)
    v.log_points(f"{prefix}/observed", obs, colors=[120, 160, 255], radii=5.0)
    hip, true_hip = np.asarray(hip, np.int64), np.asarray(true_hip, np.int64)
    sel = hip >= 0
    good = hip[sel] == true_hip[sel]
    colors = np.where(good[:, None], np.array([[80, 220, 80]]), np.array([[240, 70, 70]])).astype(np.uint8)
    labels = [
        f"HIP {h}" + ("" if ok else f" (wrong; true {t if t >= 0 else 'false star'})")
        for h, t, ok in zip(hip[sel], true_hip[sel], good)
    ]
    v.log_points(f"{prefix}/identified", obs[sel], labels=labels, colors=colors.reshape(-1, 3), radii=7.0)


__all__ = [
    "Viz",
    "init",
    "disabled",
    "from_args",
    "log_frame",
    "log_arrows",
    "log_identification",
    "log_tracking",
    "log_calibration",
    "log_bar_chart",
    "log_sample_identification",
    "set_sequence",
    "FRAME_TIMELINE",
]
