"""Camera models: a thin, immutable wrapper around mrcal lens models.

Conventions (docs/architecture.md): pixel (x, y) with x to the right, y down, (0, 0) the
centre of the top-left pixel; camera frame +z along the boresight, +x along
image +x, +y along image +y. Projection and unprojection are mrcal's; files are
mrcal ``.cameramodel``. The model is LENSMODEL_PINHOLE, or LENSMODEL_OPENCVn
when distortion is present (intrinsics ``fx, fy, cx, cy, k1, k2, p1, p2[, k3 ...]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from startrack.camera_uncertainty import StatedSigma, read_stated_sigma
from startrack.geometry import ARCSEC_PER_RAD, angle_between_rad
from startrack.io_util import atomic_path
from startrack.mrcal_import import mrcal  # not plain ``import mrcal``: see startrack.mrcal_import

_OPENCV_BY_NDIST = {4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8", 12: "LENSMODEL_OPENCV12"}
SUPPORTED_LENSMODELS = ("LENSMODEL_PINHOLE",) + tuple(_OPENCV_BY_NDIST.values())
"""Lens models a camera file may have (:meth:`Camera.read` refuses others: the identification's
plate-scale, FOV and in-frame fits assume a pinhole with OPENCV distortion)."""


_NUM_PARAMS: dict[str, int] = {}


def _num_params(lensmodel: str) -> int:
    """mrcal's intrinsics count of ``lensmodel`` (remembered: a frame's identification derives a camera
    several times); ValueError for a model mrcal does not know."""
    n = _NUM_PARAMS.get(lensmodel) if isinstance(lensmodel, str) else None
    if n is None:
        try:
            n = _NUM_PARAMS[lensmodel] = int(mrcal.lensmodel_num_params(lensmodel))
        except Exception as exc:
            raise ValueError(f"unknown mrcal lens model {lensmodel!r}") from exc
    return n


@dataclass(frozen=True)
class Camera:
    """An intrinsic camera model (no extrinsics).

    Attributes
    ----------
    lensmodel : str
        mrcal lens model name, e.g. ``"LENSMODEL_PINHOLE"``.
    intrinsics : (4 + n,) float64
        ``fx, fy, cx, cy`` in px, then the lens model's distortion terms.
    width_px, height_px : int
        Imager size.
    stated_sigma : startrack.camera_uncertainty.StatedSigma or None
        The 1σ of f (or fx, fy), cx, cy that the model file states (a ``startrack calibrate``
        note, read by :meth:`read`); None when unknown. Not part of equality; cameras derived
        with other intrinsics (:meth:`with_intrinsics`) drop it.
    """

    lensmodel: str
    intrinsics: np.ndarray = field(repr=False)
    width_px: int
    height_px: int
    stated_sigma: StatedSigma | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        intr = np.array(self.intrinsics, dtype=float).ravel()
        n = _num_params(self.lensmodel)
        if intr.size != n:
            raise ValueError(f"{self.lensmodel} takes {n} intrinsics, got {intr.size}")
        if not all(map(math.isfinite, intr.tolist())):  # np.isfinite(intr).all() without its array calls
            raise ValueError(f"camera intrinsics must be finite, got {intr.tolist()}")
        if intr[0] <= 0 or intr[1] <= 0:
            raise ValueError(f"focal lengths fx, fy must be > 0 px, got {intr[0]}, {intr[1]}")
        if int(self.width_px) < 2 or int(self.height_px) < 2:
            raise ValueError(f"imager size must be at least 2x2 px, got {self.width_px}x{self.height_px}")
        intr.setflags(write=False)
        object.__setattr__(self, "intrinsics", intr)
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))

    def __eq__(self, other) -> bool:
        """Same lens model, intrinsics and imager size (``stated_sigma`` is not compared)."""
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.lensmodel == other.lensmodel
            and self.size_px == other.size_px
            and np.array_equal(self.intrinsics, other.intrinsics)
        )

    def __hash__(self) -> int:
        return hash((self.lensmodel, self.size_px, self.intrinsics.tobytes()))

    # ---- construction -------------------------------------------------
    @classmethod
    def pinhole(
        cls,
        focal_length_px: float,
        width_px: int,
        height_px: int,
        cx_px: float | None = None,
        cy_px: float | None = None,
        distortion=None,
        fy_px: float | None = None,
    ) -> Camera:
        """A pinhole camera, optionally with OPENCV distortion coefficients.

        ``cx_px, cy_px`` default to the imager centre ((W-1)/2, (H-1)/2).
        ``distortion`` is ``k1, k2, p1, p2[, k3[, k4, k5, k6]]`` (4, 5 or 8 numbers),
        selecting LENSMODEL_OPENCV4/5/8.
        """
        cx = (width_px - 1) / 2.0 if cx_px is None else float(cx_px)
        cy = (height_px - 1) / 2.0 if cy_px is None else float(cy_px)
        fy = float(focal_length_px) if fy_px is None else float(fy_px)
        intr = [float(focal_length_px), fy, cx, cy]
        if distortion is None or len(distortion) == 0:
            return cls("LENSMODEL_PINHOLE", np.array(intr), width_px, height_px)
        dist = [float(d) for d in distortion]
        if len(dist) not in _OPENCV_BY_NDIST:
            raise ValueError(f"distortion takes 4, 5, 8 or 12 OPENCV coefficients, got {len(dist)}")
        return cls(_OPENCV_BY_NDIST[len(dist)], np.array(intr + dist), width_px, height_px)

    @classmethod
    def from_mm(cls, focal_length_mm: float, pixel_pitch_mm: float, width_px: int, height_px: int, **kwargs) -> Camera:
        """A pinhole camera from a focal length and pixel pitch in mm."""
        if not (focal_length_mm > 0 and pixel_pitch_mm > 0):
            raise ValueError(f"focal_length_mm and pixel_pitch_mm must be > 0, got {focal_length_mm}, {pixel_pitch_mm}")
        return cls.pinhole(focal_length_mm / pixel_pitch_mm, width_px, height_px, **kwargs)

    @classmethod
    def read(cls, path) -> Camera:
        """Read an mrcal ``.cameramodel`` file; ``ValueError`` for a lens model not in :data:`SUPPORTED_LENSMODELS`
        (LATLON, STEREOGRAPHIC, splined ...).

        The 1σ of the pinhole terms that the file's note states (``startrack calibrate``'s σ
        table) becomes :attr:`stated_sigma` (None when the note has none).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"camera model file not found: {path}")
        try:
            m = mrcal.cameramodel(str(path))
        except Exception as exc:
            raise ValueError(f"{path}: not a readable mrcal .cameramodel file ({exc})") from exc
        lensmodel, intr = m.intrinsics()
        if lensmodel not in SUPPORTED_LENSMODELS:
            raise ValueError(
                f"{path}: lens model {lensmodel} is not supported (startrack reads "
                f"{', '.join(SUPPORTED_LENSMODELS)}); fit a pinhole or OPENCV model of the camera"
            )
        w, h = m.imagersize()
        stated = read_stated_sigma(path)
        return cls(lensmodel, intr, int(w), int(h), stated_sigma=None if stated is None or stated.empty else stated)

    def write(self, path, note: str | None = None) -> None:
        """Write an mrcal ``.cameramodel`` file atomically."""
        m = mrcal.cameramodel(
            intrinsics=(self.lensmodel, np.array(self.intrinsics)),
            imagersize=np.array([self.width_px, self.height_px]),
            extrinsics_rt_fromref=np.zeros(6),
        )
        with atomic_path(path, suffix=".cameramodel") as tmp:
            m.write(str(tmp), note=note)

    def with_intrinsics(self, intrinsics, lensmodel: str | None = None) -> Camera:
        """This camera with other intrinsics (and lens model); the stated σ is dropped."""
        return Camera(lensmodel or self.lensmodel, np.asarray(intrinsics, float), self.width_px, self.height_px)

    def with_pinhole_terms(
        self, focal_length_px: float, cx_px: float | None = None, cy_px: float | None = None
    ) -> Camera:
        """This camera with a new mean focal length (fx, fy scaled together, so fy/fx is kept) and
        principal point (unchanged where None); distortion terms are kept."""
        intr = np.array(self.intrinsics, float)
        intr[:2] *= float(focal_length_px) / self.focal_length_px
        if cx_px is not None:
            intr[2] = cx_px
        if cy_px is not None:
            intr[3] = cy_px
        return self.with_intrinsics(intr)

    # ---- properties ---------------------------------------------------
    @property
    def fx_px(self) -> float:
        return float(self.intrinsics[0])

    @property
    def fy_px(self) -> float:
        return float(self.intrinsics[1])

    @property
    def focal_length_px(self) -> float:
        """Mean of fx and fy."""
        return 0.5 * (self.fx_px + self.fy_px)

    @property
    def cx_px(self) -> float:
        return float(self.intrinsics[2])

    @property
    def cy_px(self) -> float:
        return float(self.intrinsics[3])

    @property
    def distortion(self) -> np.ndarray:
        return np.array(self.intrinsics[4:])

    @property
    def is_pinhole(self) -> bool:
        return self.lensmodel == "LENSMODEL_PINHOLE"

    @property
    def size_px(self) -> tuple[int, int]:
        return self.width_px, self.height_px

    @property
    def center_px(self) -> tuple[float, float]:
        """Centre of the imager, ((W-1)/2, (H-1)/2)."""
        return (self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0

    # ---- geometry -----------------------------------------------------
    def project(self, v_cam) -> np.ndarray:
        """Pixel coordinates (..., 2) of camera-frame directions (..., 3). Points behind give NaN."""
        v = np.asarray(v_cam, dtype=float)
        if self.lensmodel == "LENSMODEL_PINHOLE":
            if v.shape[-1:] != (3,):
                raise ValueError(f"directions must have shape (..., 3), got {v.shape}")
            from startrack.camera_kernels import project_pinhole

            return _pinhole(project_pinhole, v, 3, 2, self.intrinsics)
        q = mrcal.project(np.ascontiguousarray(v), self.lensmodel, np.array(self.intrinsics))
        q = np.array(q, dtype=float)
        q[v[..., 2] <= 0] = np.nan
        return q

    def unproject(self, q_px) -> np.ndarray:
        """Unit camera-frame directions (..., 3) of pixel coordinates (..., 2)."""
        q = np.ascontiguousarray(np.asarray(q_px, dtype=float))
        if q.shape[-1] != 2:
            raise ValueError(f"pixel coordinates must have shape (..., 2), got {q.shape}")
        if q.size == 0:
            return np.zeros(q.shape[:-1] + (3,))
        if self.lensmodel == "LENSMODEL_PINHOLE":
            from startrack.camera_kernels import unproject_pinhole

            return _pinhole(unproject_pinhole, q, 2, 3, self.intrinsics)
        return np.array(mrcal.unproject(q, self.lensmodel, np.array(self.intrinsics), normalize=True))

    def in_image(self, q_px, margin_px: float = 0.0) -> np.ndarray:
        """Boolean mask: pixel coordinates inside the imager (outer pixel edges), shrunk by ``margin_px``."""
        q = np.asarray(q_px, dtype=float)
        x, y = q[..., 0], q[..., 1]
        with np.errstate(invalid="ignore"):
            return (
                (x >= -0.5 + margin_px)
                & (x <= self.width_px - 0.5 - margin_px)
                & (y >= -0.5 + margin_px)
                & (y <= self.height_px - 0.5 - margin_px)
            )

    def corners_px(self) -> np.ndarray:
        """The imager's four outer corners (4, 2)."""
        w, h = self.width_px - 0.5, self.height_px - 0.5
        return np.array([[-0.5, -0.5], [w, -0.5], [w, h], [-0.5, h]])

    def fov_deg(self) -> dict[str, float]:
        """Field of view in degrees across the outer pixel edges: ``horizontal``, ``vertical``, ``diagonal``.

        Horizontal/vertical are measured through the principal point's row/column;
        diagonal is the largest corner-to-corner angle.
        """
        cx, cy = self.cx_px, self.cy_px
        w, h = self.width_px - 0.5, self.height_px - 0.5
        pts = np.array([[-0.5, cy], [w, cy], [cx, -0.5], [cx, h]])
        v = self.unproject(pts)
        c = self.unproject(self.corners_px())
        h, vert = np.degrees(angle_between_rad(v[[0, 2]], v[[1, 3]]))
        diag = np.degrees(angle_between_rad(c[[0, 1]], c[[2, 3]]))
        return {"horizontal": float(h), "vertical": float(vert), "diagonal": float(diag.max())}

    def boresight_offset_px(self) -> tuple[float, float]:
        """Principal point minus imager centre (px)."""
        cx0, cy0 = self.center_px
        return self.cx_px - cx0, self.cy_px - cy0

    def pixel_scale_arcsec(self) -> float:
        """Angular size of one pixel at the principal point (arcsec/px)."""
        return float(ARCSEC_PER_RAD / self.focal_length_px)

    def to_dict(self) -> dict:
        return {
            "lensmodel": self.lensmodel,
            "intrinsics": [float(x) for x in self.intrinsics],
            "width_px": self.width_px,
            "height_px": self.height_px,
        }


def pixel_columns(x_px, y_px) -> np.ndarray:
    """(N, 2) float64 pixels of the columns ``x_px``, ``y_px`` (N,): ``np.column_stack`` of them, without its
    Python layers (called a few times a frame)."""
    x = np.asarray(x_px, dtype=np.float64)
    y = np.asarray(y_px, dtype=np.float64)
    if x.ndim != 1 or y.shape != x.shape:
        raise ValueError(f"x_px and y_px must be (N,) arrays of one length, got {x.shape} and {y.shape}")
    q = np.empty((x.shape[0], 2))
    q[:, 0] = x
    q[:, 1] = y
    return q


def _pinhole(kernel, a, width_in: int, width_out: int, intrinsics) -> np.ndarray:
    """(..., ``width_in``) → (..., ``width_out``) through a pinhole kernel of :mod:`startrack.camera_kernels`
    (``project_pinhole``: mrcal's projection, NaN where ``z <= 0``; ``unproject_pinhole``: its normalised
    unprojection; bit for bit), on a writable C-contiguous float64 copy of ``a`` when ``a`` is not one (a
    read-only argument would need another compiled signature)."""
    flat = np.ascontiguousarray(a, dtype=float).reshape(-1, width_in)
    if not flat.flags.writeable:
        flat = flat.copy()
    out = np.empty((flat.shape[0], width_out))
    kernel(flat, np.array(intrinsics[:4], float), out)
    return out.reshape(a.shape[:-1] + (width_out,))


def stars_in_view(catalog, R_cam_icrs, camera: Camera, margin_px: float = 0.0):
    """Catalogue stars that ``camera`` images with attitude ``R_cam_icrs``.

    Parameters
    ----------
    catalog : startrack.catalog.Catalog
        Stars (``vectors_icrs`` (N, 3)).
    R_cam_icrs : (3, 3)
        Attitude, ICRS → camera.
    camera : Camera
    margin_px : float
        Keep pixels at least this far inside the imager edge (negative: outside too).

    Returns
    -------
    rows : (M,) int
        Catalogue rows of the stars in view.
    v_cam : (M, 3)
        Their unit vectors in the camera frame.
    px : (M, 2)
        Their pixels (x, y).
    """
    v = catalog.vectors_icrs @ np.asarray(R_cam_icrs, float).T
    half_diag = (
        np.hypot(camera.width_px, camera.height_px) / 2
        + abs(camera.cx_px - camera.center_px[0])
        + abs(camera.cy_px - camera.center_px[1])
    )
    cos_lim = np.cos(min(np.arctan(half_diag / camera.focal_length_px) * 1.5 + 0.02, np.pi / 2 - 1e-6))
    rows = np.flatnonzero(v[:, 2] > cos_lim)
    px = camera.project(v[rows])
    inside = camera.in_image(px, margin_px)
    return rows[inside], v[rows[inside]], px[inside]
