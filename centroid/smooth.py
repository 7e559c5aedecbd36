"""The detection image: the image smoothed with a square box, held as box sums and their divisor.

Stage 1 of :func:`startrack.centroid.extract_centroids` smooths the image with a ``filter_px``
box (reflected border, OpenCV's ``BORDER_REFLECT``). The box *mean* in ADU at a pixel is
``float32(sum / divisor)``; it is computed only where it is used (the detection kernel, the
background's sub-sample, the local maxima of the components), which saves a full-image
division pass. Pixel convention of docs/architecture.md: ``image[y, x]``, x the column, y the row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BoxSums:
    """The smoothed image as box sums.

    Attributes
    ----------
    sum_adu : (H, W) float32
        Box sums of the image (ADU), or box means when ``divisor`` is 1.
    divisor : numpy.float32
        The box mean is ``sum_adu / divisor`` rounded to float32 (the correctly rounded quotient).
    """

    sum_adu: np.ndarray
    divisor: np.float32

    @property
    def shape(self) -> tuple:
        return self.sum_adu.shape

    def at(self, y_px, x_px) -> np.ndarray:
        """Box means (float32, ADU) at integer pixels ``(y_px, x_px)``."""
        return self.sum_adu[y_px, x_px] / self.divisor

    def scale(self, values: np.ndarray) -> np.ndarray:
        """Box sums ``values`` (float32, e.g. gathered from ``sum_adu``) as means, in place."""
        if self.divisor != 1:
            np.divide(values, self.divisor, out=values)
        return values

    def mean(self) -> np.ndarray:
        """The (H, W) float32 box-mean image (a full-image pass: for tests and inspection)."""
        return self.scale(self.sum_adu.copy()) if self.divisor != 1 else self.sum_adu


def box_sums(img: np.ndarray, filter_px: int, cv2=None) -> BoxSums:
    """The ``filter_px`` box smoothing of ``img`` (reflected border) as :class:`BoxSums`.

    float32 images are summed with a separable filter of ones (OpenCV's box filter of float32
    accumulates in float64, 2-3x slower); for integer-valued pixels the sums are exact, so the
    means are the correctly rounded ones, those of the box filter. Integer images (uint8, uint16)
    go through OpenCV's integer box filter, normalised (divisor 1). ``filter_px`` 1: the image itself.
    """
    if cv2 is None:
        import cv2
    one = np.float32(1.0)
    if filter_px <= 1:
        return BoxSums(img.astype(np.float32, copy=False), one)
    if img.dtype != np.float32:
        mean = cv2.boxFilter(img, cv2.CV_32F, (filter_px, filter_px), normalize=True, borderType=cv2.BORDER_REFLECT)
        return BoxSums(mean, one)
    ones = np.ones(filter_px, np.float32)
    sums = cv2.sepFilter2D(img, cv2.CV_32F, ones, ones, borderType=cv2.BORDER_REFLECT)
    return BoxSums(sums, np.float32(filter_px * filter_px))


__all__ = ["BoxSums", "box_sums"]
