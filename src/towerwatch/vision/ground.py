"""A local ground model learned from reference points of the clear corridor: a GCS height map.

`fit_ground` bins reference GCS points (metres, z up) on a regular x-y grid of `cell_m`
cells and takes a low percentile of z per cell (the ground, not what stands on it), for
cells with at least `min_points` points. What stood in the corridor when the references were
taken (trees, sheds) is then removed by a grey-scale morphological opening of the height
map with a flat square `opening_m` wide (a minimum filter, then a maximum filter): bumps
narrower than that go, planes and slopes stay exactly (an opening preserves linear
functions), convex hill tops are shaved a little (the model then errs low, so objects look
taller: conservative). Cells without data take the height of the nearest cell with data
within `fill_m`; farther cells, and everything outside the grid, fall back to a least-squares
plane through the cells with data. A light Gaussian (`smooth_cells`) removes cell noise.
The terrain need not be flat.

`above_ground` decides which points stand above the model: height above the model greater
than `threshold_m` plus `k_sigma` times the height's 1-sigma, which combines the model's
own noise (`ground_sigma_m`) and the point's disparity noise. A point at disparity d moves
along its ray by (X - C) sigma_d / d, so its height above a ground of gradient g changes by
((X - C)_z - g . (X - C)_xy) sigma_d / d: small for points level with the cameras, growing
with range (depth noise grows with Z^2).

Arrays in, arrays out: no I/O, no logging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GroundParams:
    """Tuning of `fit_ground` and `above_ground`."""

    cell_m: float = 2.0  # grid cell side, metres
    percentile: float = 10.0  # of z per cell: the ground under whatever stands on it
    min_points: int = 4  # a cell with fewer points has no data of its own
    opening_m: float = 20.0  # objects in the references narrower than this are not ground
    fill_m: float = 40.0  # empty cells this near to data take the nearest cell's height
    smooth_cells: float = 1.0  # Gaussian sigma of the final smoothing, cells (0: none)
    min_cells: int = 10  # fewer cells with data: no model (ValueError)
    threshold_m: float = 2.0  # a point higher than this above the model is above ground ...
    k_sigma: float = 3.0  # ... by this many of its 1-sigma more
    ground_sigma_m: float = 0.2  # 1-sigma of the model's height itself

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and self.opening_m >= 0 and self.fill_m >= 0):
            raise ValueError("GroundParams: cell_m must be > 0, opening_m and fill_m >= 0")
        if not 0.0 <= self.percentile <= 100.0:
            raise ValueError(f"GroundParams.percentile must be in [0, 100]: {self.percentile}")
        if self.min_points < 1 or self.min_cells < 3:
            raise ValueError("GroundParams: min_points must be >= 1 and min_cells >= 3")
        if self.threshold_m < 0 or self.k_sigma < 0 or self.ground_sigma_m < 0:
            raise ValueError("GroundParams: threshold_m, k_sigma and ground_sigma_m must be >= 0")


@dataclass(frozen=True, eq=False)
class GroundModel:
    """Ground height z (GCS, m) on a grid: cell (i, j) is centred on (x0 + j c, y0 + i c).

    `height_m` (ny, nx) is finite everywhere; `support` marks cells with data of their own
    (after the opening), `filled` those given the nearest data; the rest follow `plane_abc`
    (z = a x + b y + c), as does everything outside the grid.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    height_m: Array
    support: NDArray[np.bool_]
    filled: NDArray[np.bool_]
    plane_abc: tuple[float, float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) of the grid."""
        ny, nx = self.height_m.shape
        return ny, nx

    @property
    def bounds_xy_m(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1): the area the grid covers (cell edges), GCS metres."""
        ny, nx = self.shape
        h = 0.5 * self.cell_m
        return (self.x0_m - h, self.x0_m + (nx - 1) * self.cell_m + h,
                self.y0_m - h, self.y0_m + (ny - 1) * self.cell_m + h)  # fmt: skip

    @property
    def coverage(self) -> float:
        """Fraction of grid cells with data of their own."""
        return float(self.support.mean())

    def _plane(self, xy: Array) -> Array:
        a, b, c = self.plane_abc
        out: Array = a * xy[:, 0] + b * xy[:, 1] + c
        return out

    def sample(self, xy: Array) -> tuple[Array, Array]:
        """(ground z (N,), gradient (dz/dx, dz/dy) (N, 2)) at GCS points xy (N, 2), metres.

        Bilinear inside the grid (the gradient is that of the bilinear patch), the plane
        outside.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        a, b, _ = self.plane_abc
        z = self._plane(xy)
        grad = np.tile([a, b], (xy.shape[0], 1))
        col = (xy[:, 0] - self.x0_m) / self.cell_m
        row = (xy[:, 1] - self.y0_m) / self.cell_m
        ny, nx = self.shape
        inside = (col >= 0) & (col <= nx - 1) & (row >= 0) & (row <= ny - 1)
        if np.any(inside):
            ci, ri = col[inside], row[inside]
            j0 = np.minimum(ci.astype(np.intp), max(nx - 2, 0))
            i0 = np.minimum(ri.astype(np.intp), max(ny - 2, 0))
            j1, i1 = np.minimum(j0 + 1, nx - 1), np.minimum(i0 + 1, ny - 1)
            fx, fy = ci - j0, ri - i0
            H = self.height_m
            h00, h01, h10, h11 = H[i0, j0], H[i0, j1], H[i1, j0], H[i1, j1]
            top = h00 + (h01 - h00) * fx
            bottom = h10 + (h11 - h10) * fx
            z[inside] = top + (bottom - top) * fy
            grad[inside, 0] = ((h01 - h00) * (1 - fy) + (h11 - h10) * fy) / self.cell_m
            grad[inside, 1] = (bottom - top) / self.cell_m
        return z, grad

    def height_at(self, xy: Array) -> Array:
        """Ground z (N,) at GCS points xy (N, 2), metres (bilinear; the plane outside)."""
        return self.sample(xy)[0]

    def gradient_at(self, xy: Array) -> Array:
        """Ground gradient (dz/dx, dz/dy) (N, 2) at GCS points xy (N, 2)."""
        return self.sample(xy)[1]

    def height_above(self, X_gcs: Array) -> Array:
        """Height (N,) of GCS points (N, 3) above the modelled ground, metres."""
        X = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3)
        out: Array = X[:, 2] - self.height_at(X[:, :2])
        return out


def _odd_cells(length_m: float, cell_m: float) -> int:
    n = max(1, int(round(length_m / cell_m)))
    return n if n % 2 == 1 else n + 1


def _opening(z: Array, size: int) -> Array:
    """Grey-scale opening of a height map with NaN holes (NaN stays NaN)."""
    if size <= 1:
        return z.copy()
    holes = ~np.isfinite(z)
    eroded = ndimage.minimum_filter(np.where(holes, np.inf, z), size=size, mode="nearest")
    eroded[holes] = -np.inf
    opened = ndimage.maximum_filter(eroded, size=size, mode="nearest")
    opened = np.minimum(opened, np.where(holes, np.inf, z))  # an opening never rises
    opened[holes | ~np.isfinite(opened)] = np.nan
    out: Array = np.asarray(opened, dtype=np.float64)
    return out


def _cell_percentiles(
    rows: NDArray[np.intp], cols: NDArray[np.intp], z: Array, shape: tuple[int, int], q: float,
    min_points: int,
) -> Array:  # fmt: skip
    """Per-cell q-th percentile of z (NaN where a cell has fewer than min_points)."""
    ny, nx = shape
    flat = rows * nx + cols
    order = np.lexsort((z, flat))
    flat_s, z_s = flat[order], z[order]
    starts = np.flatnonzero(np.r_[True, flat_s[1:] != flat_s[:-1]])
    counts = np.diff(np.r_[starts, flat_s.size])
    out = np.full(ny * nx, np.nan)
    keep = counts >= min_points
    # the percentile of a sorted run, by linear interpolation like np.percentile
    pos = starts[keep] + (counts[keep] - 1) * (q / 100.0)
    lo = np.floor(pos).astype(np.intp)
    hi = np.minimum(lo + 1, starts[keep] + counts[keep] - 1)
    frac = pos - lo
    out[flat_s[starts[keep]]] = z_s[lo] * (1.0 - frac) + z_s[hi] * frac
    return out.reshape(ny, nx)


def _fit_plane(x: Array, y: Array, z: Array) -> tuple[float, float, float]:
    """Least-squares plane z = a x + b y + c (one Huber reweighting pass against outliers)."""
    A = np.column_stack([x, y, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    r = z - A @ coef
    scale = max(1.4826 * float(np.median(np.abs(r))), 1e-3)
    w = np.minimum(1.0, 1.5 * scale / np.maximum(np.abs(r), 1e-12))
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(A * sw[:, None], z * sw, rcond=None)
    return float(coef[0]), float(coef[1]), float(coef[2])


def fit_ground(
    X_gcs: Array,
    bounds_xy_m: tuple[float, float, float, float],
    params: GroundParams | None = None,
) -> GroundModel:
    """The ground model of reference GCS points (N, 3) over bounds (x0, x1, y0, y1), metres.

    ValueError when fewer than `min_cells` cells have data.
    """
    p = params if params is not None else GroundParams()
    x_lo, x_hi, y_lo, y_hi = bounds_xy_m
    if not (x_hi > x_lo and y_hi > y_lo):
        raise ValueError(f"ground bounds {bounds_xy_m} are empty")
    c = p.cell_m
    nx = int(math.floor((x_hi - x_lo) / c)) + 1
    ny = int(math.floor((y_hi - y_lo) / c)) + 1
    x0, y0 = x_lo + 0.5 * c, y_lo + 0.5 * c
    X = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3)
    X = X[np.all(np.isfinite(X), axis=1)]
    cols = np.floor((X[:, 0] - x_lo) / c).astype(np.intp)
    rows = np.floor((X[:, 1] - y_lo) / c).astype(np.intp)
    inside = (cols >= 0) & (cols < nx) & (rows >= 0) & (rows < ny)
    raw = _cell_percentiles(
        rows[inside], cols[inside], X[inside, 2], (ny, nx), p.percentile, p.min_points
    )
    opened = _opening(raw, _odd_cells(p.opening_m, c))
    support = np.isfinite(opened)
    n_cells = int(support.sum())
    if n_cells < p.min_cells:
        raise ValueError(
            f"ground model: {n_cells} grid cells have reference points, at least "
            f"{p.min_cells} needed (is the reference frame blank, foggy or dark?)"
        )
    ii, jj = np.nonzero(support)
    plane = _fit_plane(
        (x0 + jj * c).astype(np.float64), (y0 + ii * c).astype(np.float64), opened[support]
    )
    dist_cells, (near_i, near_j) = ndimage.distance_transform_edt(~support, return_indices=True)
    height = opened[near_i, near_j]
    filled = ~support & (dist_cells * c <= p.fill_m)
    far = ~support & ~filled
    if np.any(far):
        fi, fj = np.nonzero(far)
        a, b, c0 = plane
        height[far] = a * (x0 + fj * c) + b * (y0 + fi * c) + c0
    if p.smooth_cells > 0:
        height = ndimage.gaussian_filter(height, p.smooth_cells, mode="nearest")
    return GroundModel(x0, y0, c, np.asarray(height, dtype=np.float64), support, filled, plane)


@dataclass(frozen=True, eq=False)
class AboveGround:
    """Per point: height above the model (m), its 1-sigma (m), and the decision."""

    height_m: Array
    sigma_m: Array
    above: NDArray[np.bool_]


def above_ground(
    ground: GroundModel,
    X_gcs: Array,
    center_gcs: Array,
    disparity_px: Array,
    sigma_disparity_px: float,
    params: GroundParams | None = None,
) -> AboveGround:
    """Which GCS points (N, 3), seen at disparities (N,) from centre C, stand above ground.

    Above means height above the model > threshold_m + k_sigma * sigma, with sigma the
    1-sigma of that height (see the module doc).

    >>> g = GroundModel(0.0, 0.0, 1.0, np.zeros((3, 3)), np.ones((3, 3), bool),
    ...                 np.zeros((3, 3), bool), (0.0, 0.0, 0.0))
    >>> r = above_ground(g, np.array([[1.0, 1.0, 2.5], [1.0, 1.0, 3.5]]),
    ...                 np.array([1.0, -100.0, 1.0]), np.array([50.0, 50.0]), 0.3)
    >>> r.above.tolist(), round(float(r.sigma_m[0]), 3)
    ([False, True], 0.2)
    """
    p = params if params is not None else GroundParams()
    X = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(disparity_px, dtype=np.float64).reshape(-1)
    if d.shape[0] != X.shape[0]:
        raise ValueError(f"{X.shape[0]} points but {d.shape[0]} disparities")
    z_ground, g = ground.sample(X[:, :2])
    h = X[:, 2] - z_ground
    rel = X - np.asarray(center_gcs, dtype=np.float64).reshape(3)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_point = np.abs(rel[:, 2] - np.sum(g * rel[:, :2], axis=1)) * sigma_disparity_px / d
    sigma = np.sqrt(s_point**2 + p.ground_sigma_m**2)
    above = np.isfinite(h) & np.isfinite(sigma) & (h > p.threshold_m + p.k_sigma * sigma)
    return AboveGround(h, sigma, above)
