"""Background and noise maps on a coarse grid of cells.

The image is cut into cells of about ``cell_px`` pixels; in each cell a fixed
sub-sample of pixels gives a sigma-clipped median (the background level) and a
robust spread (the noise), from the 15.87 % and 84.13 % points, which stars
(a few bright pixels per cell) barely move. A 3×3 median filter over the grid
removes cells taken over by a very bright star; the map is then interpolated
bilinearly between cell centres. This follows gradients and stray light on
scales larger than a cell, unlike one global number.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from startrack.centroid.row_stats import robust_level_noise_rows
from startrack.compiled import njit


@dataclass(frozen=True)
class BackgroundMap:
    """A coarse background level and noise map.

    Attributes
    ----------
    level_adu : (ny, nx) float32
        Background level per cell.
    noise_adu : (ny, nx) float32
        1σ per-pixel noise per cell.
    y_edges_px, x_edges_px : (ny+1,), (nx+1,) int
        Cell boundaries in pixel indices (cell j spans rows ``y_edges_px[j]:y_edges_px[j+1]``).
    shape : (int, int)
        (H, W) of the image.
    """

    level_adu: np.ndarray
    noise_adu: np.ndarray
    y_edges_px: np.ndarray
    x_edges_px: np.ndarray
    shape: tuple

    @property
    def median_level_adu(self) -> float:
        return float(np.median(self.level_adu))

    @property
    def median_noise_adu(self) -> float:
        return float(np.median(self.noise_adu))

    @cached_property
    def _centres(self):
        """(x, y) cell centres in px (float64) of :func:`_interp_index`, for :func:`_sample_kernel`."""
        return tuple(0.5 * (e[:-1] + e[1:]) - 0.5 for e in (self.x_edges_px, self.y_edges_px))

    @cached_property
    def _f8(self):
        """``level_adu`` and ``noise_adu`` as contiguous float64 grids (for :func:`_sample_kernel`), by identity."""
        return {id(g): (g, np.ascontiguousarray(g, np.float64)) for g in (self.level_adu, self.noise_adu)}

    def _grid_f8(self, grid: np.ndarray) -> np.ndarray:
        hit = self._f8.get(id(grid))
        if hit is not None and hit[0] is grid:
            return hit[1]
        return np.ascontiguousarray(grid, np.float64)

    def sample(self, grid: np.ndarray, x_px, y_px) -> np.ndarray:
        """Bilinear interpolation of a (ny, nx) ``grid`` (e.g. ``level_adu``) at pixel positions.

        Between cell centres the map is bilinear; beyond the outermost centres
        (the half cell at the image border) it is extrapolated linearly.
        """
        f8 = np.float64
        if type(x_px) is np.ndarray and type(y_px) is np.ndarray and x_px.ndim == 1 and x_px.shape == y_px.shape:
            xc, yc = self._centres  # point lists: one compiled pass (the same arithmetic as below)
            xk, yk = np.ascontiguousarray(x_px, f8), np.ascontiguousarray(y_px, f8)
            return _sample_kernel(self._grid_f8(grid), xc, yc, xk, yk)
        x = np.atleast_1d(np.asarray(x_px, float))
        y = np.atleast_1d(np.asarray(y_px, float))
        shape = np.broadcast(np.asarray(x_px), np.asarray(y_px)).shape
        if x.ndim == 1 and x.shape == y.shape:
            xc, yc = self._centres
            g, xk, yk = (np.ascontiguousarray(a, f8) for a in (grid, x, y))
            return _sample_kernel(g, xc, yc, xk, yk).reshape(shape)
        g = grid.astype(float)
        ny, nx = g.shape
        j0, fx = _interp_index(x, self.x_edges_px)
        i0, fy = _interp_index(y, self.y_edges_px)
        j1, i1 = np.minimum(j0 + 1, nx - 1), np.minimum(i0 + 1, ny - 1)
        out = (1 - fy) * ((1 - fx) * g[i0, j0] + fx * g[i0, j1]) + fy * ((1 - fx) * g[i1, j0] + fx * g[i1, j1])
        return out.reshape(shape)

    def upsample(self, grid: np.ndarray | None = None) -> np.ndarray:
        """The (H, W) float32 map of ``grid`` (default ``level_adu``), bilinear between cell centres."""
        import cv2

        g = self.level_adu if grid is None else grid
        h, w = self.shape
        return upsample_grid(np.asarray(g, np.float32), h, w, cv2)


@njit(cache=True, nogil=True)
def _interp_at(c, centres):  # pragma: no cover - compiled
    """(lower index, fraction) of :func:`_interp_index` at one coordinate (its arithmetic)."""
    n = centres.size
    if n == 1:
        return 0, 0.0
    i0 = min(max(np.searchsorted(centres, c, side="right") - 1, 0), n - 2)
    return i0, (c - centres[i0]) / (centres[i0 + 1] - centres[i0])


@njit(cache=True, nogil=True)
def _sample_kernel(g, xc, yc, x, y):  # pragma: no cover - compiled
    """:meth:`BackgroundMap.sample` of the (ny, nx) float64 grid ``g`` at the points (x, y) (float64, px)."""
    ny, nx = g.shape
    out = np.empty(x.size)
    for k in range(x.size):
        j0, fx = _interp_at(x[k], xc)
        i0, fy = _interp_at(y[k], yc)
        j1, i1 = min(j0 + 1, nx - 1), min(i0 + 1, ny - 1)
        out[k] = (1 - fy) * ((1 - fx) * g[i0, j0] + fx * g[i0, j1]) + fy * ((1 - fx) * g[i1, j0] + fx * g[i1, j1])
    return out


def _interp_index(coords: np.ndarray, edges: np.ndarray):
    """Lower cell index and (unclipped) fraction of linear interpolation between cell centres."""
    centres = 0.5 * (edges[:-1] + edges[1:]) - 0.5
    n = centres.size
    if n == 1:
        return np.zeros(coords.shape, int), np.zeros(coords.shape)
    i0 = np.clip(np.searchsorted(centres, coords, side="right") - 1, 0, n - 2)
    f = (coords - centres[i0]) / (centres[i0 + 1] - centres[i0])
    return i0, f


def _extrapolate_pad(grid: np.ndarray) -> np.ndarray:
    """Pad a grid by one cell on every side, extrapolating linearly (replicating along a 1-cell axis)."""
    g = grid.astype(np.float32)
    if g.shape[0] > 1:
        g = np.vstack([2 * g[:1] - g[1:2], g, 2 * g[-1:] - g[-2:-1]])
    else:
        g = np.vstack([g, g, g])
    if g.shape[1] > 1:
        g = np.hstack([2 * g[:, :1] - g[:, 1:2], g, 2 * g[:, -1:] - g[:, -2:-1]])
    else:
        g = np.hstack([g, g, g])
    return g


def upsample_grid(grid: np.ndarray, h: int, w: int, cv2=None) -> np.ndarray:
    """Resize a (ny, nx) cell grid to (h, w) float32: bilinear between cell centres, linear beyond them.

    Assumes near-equal cells (``cell_edges``); OpenCV's resize of the grid padded
    by one linearly extrapolated cell, cropped to the image.
    """
    if cv2 is None:
        import cv2
    ny, nx = grid.shape
    if ny == 1 and nx == 1:
        return np.full((h, w), grid[0, 0], np.float32)
    cy, cx = h / ny, w / nx
    oy, ox = int(round(cy)), int(round(cx))
    big = cv2.resize(_extrapolate_pad(grid), (w + 2 * ox, h + 2 * oy), interpolation=cv2.INTER_LINEAR)
    return big[oy : oy + h, ox : ox + w]


def cell_edges(n_px: int, cell_px: int) -> np.ndarray:
    """Boundaries of about ``n_px / cell_px`` (at least 1) near-equal cells along one axis."""
    return _cell_edges(int(n_px), cell_px).copy()


@lru_cache(maxsize=32)
def _cell_edges(n_px: int, cell_px) -> np.ndarray:
    n_cells = max(1, int(round(n_px / float(cell_px))))
    return np.round(np.linspace(0, n_px, n_cells + 1)).astype(int)


def _sample_index(edges: np.ndarray, m: int) -> np.ndarray:
    """``m`` evenly spread pixel indices inside each cell, shape (n_cells, m)."""
    lo = edges[:-1, None].astype(float)
    size = (edges[1:] - edges[:-1])[:, None].astype(float)
    return (lo + np.floor((np.arange(m) + 0.5) * size / m)).astype(int)


def sample_grid(y_edges: np.ndarray, x_edges: np.ndarray, samples_per_axis: int = 16):
    """Row and column indices of the per-cell sub-sample: ``iy`` (ny*my,), ``ix`` (nx*mx,), and (my, mx)."""
    iy, ix, m = _sample_grid(tuple(int(e) for e in y_edges), tuple(int(e) for e in x_edges), int(samples_per_axis))
    return iy.copy(), ix.copy(), m


def _read_only(*arrays):
    for a in arrays:
        a.setflags(write=False)
    return arrays


@lru_cache(maxsize=16)
def _sample_grid(y_edges: tuple, x_edges: tuple, samples_per_axis: int):
    ye, xe = np.asarray(y_edges), np.asarray(x_edges)
    my = int(min(samples_per_axis, np.min(np.diff(ye))))
    mx = int(min(samples_per_axis, np.min(np.diff(xe))))
    # cached, not to be modified (writable: a compiled kernel's signature holds writable arrays)
    return _sample_index(ye, my).ravel(), _sample_index(xe, mx).ravel(), (my, mx)


def gather_grid(img: np.ndarray, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
    """``img[np.ix_(iy, ix)]`` as float32 (one compiled pass, no index arrays of the grid's size)."""
    return _gather_kernel(np.ascontiguousarray(img), np.asarray(iy, np.int64), np.asarray(ix, np.int64))


@njit(cache=True, nogil=True)
def _gather_kernel(img, iy, ix):  # pragma: no cover - compiled
    out = np.empty((iy.size, ix.size), np.float32)
    for a in range(iy.size):
        row = img[iy[a]]
        for b in range(ix.size):
            out[a, b] = row[ix[b]]
    return out


def to_cells(values: np.ndarray, n_cells: tuple, m: tuple) -> np.ndarray:
    """(ny*my, nx*mx) sample values → (ny, nx, my*mx), one row of samples per cell."""
    ny, nx = n_cells
    my, mx = m
    return values.reshape(ny, my, nx, mx).transpose(0, 2, 1, 3).reshape(ny, nx, my * mx)


def grid_at(grid: np.ndarray, y_edges: np.ndarray, x_edges: np.ndarray, iy: np.ndarray, ix: np.ndarray):
    """Bilinear interpolation (extrapolated beyond the outer cell centres) of a cell grid on the pixel grid
    ``iy × ix``: (len(iy), len(ix)) float32."""
    g = grid.astype(np.float32)
    ny, nx = g.shape
    i0, i1, fy = _axis_weights(np.asarray(iy, float), y_edges, ny)
    j0, j1, fx = _axis_weights(np.asarray(ix, float), x_edges, nx)
    rows = g[:, j0] * (1 - fx[None, :]) + g[:, j1] * fx[None, :]  # along x on the grid's rows first, then along y
    return rows[i0] * (1 - fy[:, None]) + rows[i1] * fy[:, None]


def _axis_weights(coords: np.ndarray, edges: np.ndarray, n_cells: int):
    """(i0, i1, f float32) of :func:`grid_at` along one axis."""
    i0, f = _interp_index(coords, edges)
    return i0, np.minimum(i0 + 1, n_cells - 1), f.astype(np.float32)


@lru_cache(maxsize=16)
def _level_weights(y_edges: tuple, x_edges: tuple, samples_per_axis: int):
    """:func:`_axis_weights` of both axes on the sub-sample grid of :func:`sample_grid`, cached per cell grid."""
    iy, ix, _ = _sample_grid(y_edges, x_edges, samples_per_axis)
    ye, xe = np.asarray(y_edges), np.asarray(x_edges)
    wy = _read_only(*_axis_weights(iy.astype(float), ye, ye.size - 1))
    wx = _read_only(*_axis_weights(ix.astype(float), xe, xe.size - 1))
    return wy, wx


@lru_cache(maxsize=16)
def _kernel_level_weights(y_edges: tuple, x_edges: tuple, samples_per_axis: int):
    """:func:`_level_weights` as (i0, i1, fy, j0, j1, fx) contiguous int64/float32 arrays for
    :func:`_residual_cells`; cached, not to be modified (writable: a compiled kernel's signature holds
    writable arrays)."""
    (i0, i1, fy), (j0, j1, fx) = _level_weights(y_edges, x_edges, samples_per_axis)
    i64, f32 = np.int64, np.float32
    return tuple(np.array(a, t) for a, t in ((i0, i64), (i1, i64), (fy, f32), (j0, i64), (j1, i64), (fx, f32)))


def _grid_at_weights(grid: np.ndarray, weights) -> np.ndarray:
    """:func:`grid_at` with the weights of :func:`_level_weights` (the same arithmetic)."""
    (i0, i1, fy), (j0, j1, fx) = weights
    g = grid.astype(np.float32)
    rows = g[:, j0] * (1 - fx[None, :]) + g[:, j1] * fx[None, :]
    return rows[i0] * (1 - fy[:, None]) + rows[i1] * fy[:, None]


def robust_level_noise(samples: np.ndarray, clip_sigma: float = 3.0, tail_clip_sigma: float = 5.0):
    """Sigma-clipped median and robust 1σ noise along the last axis (float32 arithmetic).

    On each row sorted: a first median and spread (half the 15.87–84.13 % range; when that is 0, more than
    68 % equal values, the 97.72 % point minus the median) give one clipping pass at ``clip_sigma``; the
    level is the median of the kept samples. The noise is the larger of the kept samples' central spread
    and the upper spread ``(p97.72 − median) / 2`` of the samples below ``tail_clip_sigma``: equal for
    Gaussian noise, but the upper spread is the honest one for images whose noise has a heavy positive
    tail (warm pixels, debayering) or whose low side is clipped at zero (dark-subtracted frames). The rows
    are not sorted: :mod:`startrack.centroid.row_stats` reads the same order statistics from bucketed rows.
    """
    a = np.asarray(samples, np.float32)
    s = np.ascontiguousarray(a.reshape(-1, a.shape[-1]))
    level, noise = robust_level_noise_rows(s, clip_sigma, tail_clip_sigma)
    return level.reshape(a.shape[:-1]), noise.reshape(a.shape[:-1])


def _median3(grid: np.ndarray) -> np.ndarray:
    """3×3 median of a cell grid, edges repeated (scipy's ``median_filter(size=3, mode="nearest")``).

    The 5th of the 9 sorted neighbours (:func:`_median3_kernel`; a grid holding NaN goes through numpy's
    partition, which orders NaN last): the grids are small, and scipy.ndimage costs ~40 ms to import.
    """
    if grid.shape[0] < 3 and grid.shape[1] < 3:
        return grid
    g = np.ascontiguousarray(grid)
    if g.dtype == np.float32:
        out, ok = _median3_kernel(g)
        if ok:
            return out
    idx = _median3_index(grid.shape)
    return np.partition(grid.ravel()[idx], 4, axis=0)[4].reshape(grid.shape)


@njit(cache=True, nogil=True)
def _median3_kernel(g):  # pragma: no cover - compiled
    """(the 3×3 medians of a float32 grid, edges repeated; False when it holds NaN): each cell's 9 neighbours
    by insertion sort, the 5th kept (the order statistic ``np.partition`` finds)."""
    h, w = g.shape
    out = np.empty((h, w), np.float32)
    buf = np.empty(9, np.float32)
    for y in range(h):
        for x in range(w):
            k = 0
            for dy in range(-1, 2):
                yy = min(max(y + dy, 0), h - 1)
                for dx in range(-1, 2):
                    v = g[yy, min(max(x + dx, 0), w - 1)]
                    if v != v:
                        return out, False
                    j = k - 1
                    while j >= 0 and buf[j] > v:
                        buf[j + 1] = buf[j]
                        j -= 1
                    buf[j + 1] = v
                    k += 1
            out[y, x] = buf[4]
    return out, True


@lru_cache(maxsize=16)
def _median3_index(shape: tuple) -> np.ndarray:
    """(9, h*w) flat indices of the 3×3 neighbours of every cell (edges repeated), read-only."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    idx = np.stack(
        [
            (np.clip(yy + dy, 0, h - 1) * w + np.clip(xx + dx, 0, w - 1)).ravel()
            for dy in (-1, 0, 1)
            for dx in (-1, 0, 1)
        ]
    )
    return _read_only(idx)[0]


def _replace_outlier_cells(level: np.ndarray, noise: np.ndarray, k: float = 5.0) -> np.ndarray:
    """Replace cells more than ``k``·noise above the median of their 3×3 neighbourhood by that median.

    A cell taken over by a very bright star or its halo stands out upwards; a
    plain 3×3 median filter would instead bend real gradients at the border.
    """
    med = _median3(level)
    if med is level:
        return level
    return np.where(level - med > k * noise, med, level).astype(np.float32)


def background_and_noise(
    images, y_edges, x_edges, samples_per_axis: int = 16, clip_sigma: float = 3.0, sampled: bool = False
):
    """Level map of ``images[0]`` and noise maps of every image in ``images``, on one cell grid.

    With ``sampled=True`` the entries of ``images`` are already their values on the
    sub-sample grid ``np.ix_(iy, ix)`` of :func:`sample_grid` (float32), not whole images.

    The level (sigma-clipped median per cell, outlier cells replaced) comes from
    ``images[0]``; the noise of each image is the robust spread of its samples
    *minus the interpolated level*, so that a gradient inside a cell (stray
    light, vignetting) does not count as noise.

    Returns (level (ny, nx), [noise (ny, nx) per image]).
    """
    grid_key = (tuple(int(e) for e in y_edges), tuple(int(e) for e in x_edges), int(samples_per_axis))
    iy, ix, m = _sample_grid(*grid_key)
    nc = (y_edges.size - 1, x_edges.size - 1)

    def samples(img):
        return img if sampled else gather_grid(img, iy, ix)

    first = samples(images[0])
    level, nse0 = robust_level_noise(to_cells(first, nc, m), clip_sigma)
    level = _replace_outlier_cells(level, _median3(nse0))
    i0, i1, fy, j0, j1, fx = _kernel_level_weights(*grid_key)
    # all residual sets in one call: (n_images * ny, nx, m) cells of (samples - interpolated level)
    res = np.empty((len(images) * nc[0], nc[1], m[0] * m[1]), np.float32)
    lev = np.ascontiguousarray(level, np.float32)
    for k, img in enumerate(images):
        s = np.ascontiguousarray(first if k == 0 else samples(img), np.float32)
        _residual_cells(s, lev, i0, i1, fy, j0, j1, fx, m[0], m[1], res[k * nc[0] : (k + 1) * nc[0]])
    _, nse = robust_level_noise(res, clip_sigma)
    return level, [_median3(nse[k * nc[0] : (k + 1) * nc[0]]) for k in range(len(images))]


@njit(cache=True, nogil=True)
def _residual_cells(samples, level, i0, i1, fy, j0, j1, fx, my, mx, out):  # pragma: no cover - compiled
    """``to_cells(samples - _grid_at_weights(level, weights), ...)`` into ``out`` (ny, nx, my*mx) float32:
    the level interpolated along x on the grid's rows first, then along y, in float32 (the same arithmetic
    as :func:`_grid_at_weights`), subtracted and written in cell order."""
    ny, nx = level.shape
    n_sy, n_sx = samples.shape
    one = np.float32(1.0)
    rows = np.empty((ny, n_sx), np.float32)
    for k in range(ny):
        for q in range(n_sx):
            rows[k, q] = level[k, j0[q]] * (one - fx[q]) + level[k, j1[q]] * fx[q]
    lev = np.empty(n_sx, np.float32)
    for p in range(n_sy):
        w0 = one - fy[p]
        w1 = fy[p]
        ra = rows[i0[p]]
        rb = rows[i1[p]]
        for q in range(n_sx):
            lev[q] = ra[q] * w0 + rb[q] * w1
        cy, sy = p // my, p % my
        for cx in range(nx):
            o = out[cy, cx, sy * mx : (sy + 1) * mx]
            sp = samples[p, cx * mx : (cx + 1) * mx]
            lp = lev[cx * mx : (cx + 1) * mx]
            for t in range(mx):
                o[t] = sp[t] - lp[t]


def estimate_background(
    image: np.ndarray,
    cell_px: int = 64,
    samples_per_axis: int = 16,
    noise_floor_adu: float = 0.0,
    clip_sigma: float = 3.0,
) -> BackgroundMap:
    """Estimate a coarse background level and noise map of ``image``.

    Parameters
    ----------
    image : (H, W) float array
        Finite values (replace NaNs first).
    cell_px : int
        Target cell size in pixels (the map resolves structure larger than this).
    samples_per_axis : int
        Samples per cell along each axis (16 → 256 values per cell).
    noise_floor_adu : float
        Lower bound of the noise (e.g. the quantisation noise, 1/√12 ADU for integer data).
    clip_sigma : float
        Sigma-clipping limit of the one clipping pass.

    Returns
    -------
    BackgroundMap
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"expected a non-empty 2-D image, got shape {img.shape}")
    h, w = img.shape
    ye = cell_edges(h, cell_px)
    xe = cell_edges(w, cell_px)
    level, (noise,) = background_and_noise([img], ye, xe, samples_per_axis, clip_sigma)
    noise = np.maximum(noise, np.float32(noise_floor_adu))
    return BackgroundMap(level_adu=level, noise_adu=noise, y_edges_px=ye, x_edges_px=xe, shape=(h, w))


__all__ = [
    "BackgroundMap",
    "estimate_background",
    "background_and_noise",
    "robust_level_noise",
    "cell_edges",
    "sample_grid",
    "grid_at",
    "upsample_grid",
]
