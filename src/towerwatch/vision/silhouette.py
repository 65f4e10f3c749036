"""The top of an object's silhouette against a reference frame, to a few hundredths of a pixel.

A one-point height is the GCS z of the silhouette's top corner, and in the paper's geometry
one pixel on the top row is about 0.9 % of a person's height and one pixel of disparity about
5 %: the integer row and column where a thresholded difference starts (up to 0.5 px off, made
worse by blur) would spend the whole error budget. So each boundary of the silhouette's top
is fitted with a model of how a lens forms it, over all the lines of pixels that cross it:

- the sharp image is composited, by the share of each pixel it covers, from the background
  (read from the reference frame of the empty scene, so a textured background costs nothing),
  a narrow band of one colour (a side face seen obliquely) and the object's own colour of
  that line, then blurred across the boundary by one Gaussian whose width is fitted too;
  blurring the composite, not the coverage alone, keeps the background's own edges from
  pulling the boundary;
- the boundary is straight: on line j it sits at offset + shifts[j]; the colours enter
  linearly and are solved inside each evaluation (variable projection), so the search runs
  over the offset, the band width and the blur only.

`silhouette_top` fits the top edge across the columns of the top, and the left and right
boundaries across the rows below it (they run along the image slope of the vertical, which
the caller gives), then reports the top row and where each side boundary meets it.

The colours are held within 0-255 (a thin band's colour could run off and act as a free line
at the boundary: seen in some top-row fits of the paper scene). Against a flat background a
band is kept only on evidence (see `fit_boundary`): there a band of the background's colour,
or a thin one of an extreme colour, trades off against the offset and slid the boundary by
up to its width (3.5 px before this rule).

Inputs that are not what the functions take (wrong dtype or shape, frames of different
sizes, a region outside the image) raise `InputError`; frames that cannot give a trustworthy
top (nothing changed, no contrast, the object at the image edge or too narrow) raise
`SilhouetteRefused`. Both are `ValueError`s. Images in, numbers out: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.special import ndtr

from towerwatch.geometry.errors import InputError
from towerwatch.vision.change import ChangedRegion

Array = NDArray[np.float64]
Image = NDArray[np.uint8]

_SQRT_2PI = math.sqrt(2.0 * math.pi)
_KERNEL_RADIUS = 3  # the blur kernel's half width, px: 2 sigma at the largest blur fitted
BLUR_RANGE_PX = (0.3, 1.5)  # the blur (Gaussian sigma) the fits search and accept
MAX_BAND_PX = 4.0  # the widest band (a side face seen obliquely) a boundary fit allows
MIN_FLAT_BAND_PX = 1.0  # ... and the narrowest against a flat background


class SilhouetteRefused(InputError):
    """The frames cannot give a trustworthy silhouette top (no contrast, at the edge, ...)."""


# ---------------------------------------------------------------------------------------------
# The boundary model


def _integrated_step(x: Array, sigma: float) -> Array:
    z = x / sigma
    out: Array = sigma * (z * ndtr(z) + np.exp(-0.5 * z * z) / _SQRT_2PI)
    return out


def coverage(x: Array, sigma: float) -> Array:
    """Share of a pixel covered by a Gaussian-blurred step, object at x > 0 (x: centre - edge).

    >>> [round(float(c), 3) for c in coverage(np.array([-3.0, 0.0, 3.0]), 0.6)]
    [0.0, 0.5, 1.0]
    """
    return _integrated_step(x + 0.5, sigma) - _integrated_step(x - 0.5, sigma)


def _pixel_coverage(x: Array) -> Array:
    """Share of a pixel covered by a sharp step, object at x > 0 (x: centre - edge)."""
    out: Array = np.clip(x + 0.5, 0.0, 1.0)
    return out


def _blur_kernel(sigma: float, radius: int = _KERNEL_RADIUS) -> Array:
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    out: Array = k / k.sum()
    return out


def _blur_lines(a: Array, kernel: Array) -> Array:
    """Convolve each line (axis 1) with the kernel, keeping only fully covered pixels."""
    r = len(kernel) // 2
    n = a.shape[1] - 2 * r
    out: Array = kernel[0] * a[:, 0:n]
    for i in range(1, len(kernel)):
        out = out + kernel[i] * a[:, i : i + n]
    return out


@dataclass(frozen=True)
class Boundary:
    """A straight boundary fitted over several lines of pixels (coordinates along the lines)."""

    offset_px: float  # the boundary on a line is offset_px + that line's shift
    band_px: float  # width of the narrow band next to it (a side face seen obliquely)
    blur_px: float
    rms: float  # residual, grey levels per channel


def _check_blur(blur_px: float | None) -> None:
    lo, hi = BLUR_RANGE_PX
    if blur_px is not None and not lo <= blur_px <= hi:  # also refuses NaN
        raise InputError(f"blur_px must be None or within {lo}-{hi} px, got {blur_px!r}")


def _check_lines(
    cur: object, ref: object, shifts: object, side: int, first_inside: Sequence[int]
) -> tuple[Array, Array, Array]:
    """(cur, ref, shifts) as float arrays; InputError unless they describe the same lines."""
    c = np.asarray(cur, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    s = np.asarray(shifts, dtype=np.float64)
    if c.ndim != 3 or c.shape != r.shape or c.shape[0] == 0:
        raise InputError(
            f"cur and ref must be (lines, length, channels) of one shape, got {c.shape}, {r.shape}"
        )
    if s.shape != (c.shape[0],) or len(first_inside) != c.shape[0]:
        raise InputError(
            f"{c.shape[0]} lines need as many shifts and first_inside, "
            f"got {s.shape} and {len(first_inside)}"
        )
    if side not in (1, -1):
        raise InputError(f"side must be +1 or -1, got {side!r}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(np.isfinite(s))):
        raise InputError("cur, ref and shifts must be finite")
    return c, r, s


def fit_boundary(
    cur: Array,
    ref: Array,
    shifts: Array,
    side: int,
    first_inside: Sequence[int],
    blur_px: float | None = None,
    n_out: int = 3,
    n_in: int = 3,
) -> Boundary:
    """Fit one straight boundary across lines of pixels (cur, ref: (lines, length, channels)).

    The object lies towards increasing index when side = +1, decreasing when -1; pixel k of
    line j sees the boundary at offset + shifts[j] (see the module's docstring for the model).
    `first_inside` is a rough first object pixel per line; the fit reads n_out pixels outside
    it and n_in inside (plus the blur kernel's reach), which must lie on the lines. The search
    runs over the offset, the band width (0-MAX_BAND_PX) and, unless `blur_px` is given, the
    blur; against a flat background the band is kept only on evidence.
    """
    cur, ref, shifts = _check_lines(cur, ref, shifts, side, first_inside)
    _check_blur(blur_px)
    n = len(first_inside)
    channels = cur.shape[2]
    radius = _KERNEL_RADIUS
    steps = np.arange(-n_out - radius, n_in + radius + 1)
    idx = np.asarray(first_inside, dtype=np.intp)[:, None] + side * steps[None, :]
    if n_out < 0 or n_in < 0 or idx.min() < 0 or idx.max() >= cur.shape[1]:
        raise InputError(
            f"the fit reads pixels {idx.min()}-{idx.max()} of lines of {cur.shape[1]}: "
            "first_inside too near the lines' ends"
        )
    rows = np.arange(n)[:, None]
    bg, obs = ref[rows, idx], cur[rows, idx][:, radius:-radius]  # (lines, pixels, channels)
    m = obs.shape[1]
    line_of = np.repeat(np.arange(n), m)
    obs_flat = obs.reshape(-1, channels)

    def solve(p: Array) -> tuple[Array, Array]:
        e, w = float(p[0]), float(p[1])
        kernel = _blur_kernel(float(p[2]) if blur_px is None else blur_px, radius)
        x = side * (idx - (e + shifts[:, None]))
        outer, inner = _pixel_coverage(x), _pixel_coverage(x - w)
        a_band = _blur_lines(outer - inner, kernel).ravel()
        a_obj = _blur_lines(inner, kernel).ravel()
        rest = np.stack(
            [_blur_lines((1.0 - outer) * bg[..., c], kernel) for c in range(channels)], -1
        )
        # obs = blur(band share) c_band + blur(object share) c_obj[line] + blur(rest of bg)
        Y = obs_flat - rest.reshape(-1, channels)
        coef = _colours(a_band, a_obj.reshape(n, m), Y.reshape(n, m, channels))
        fit = a_band[:, None] * coef[0] + a_obj[:, None] * coef[1 + line_of]
        r: Array = (fit - Y).ravel()
        return r, coef

    def fitted(min_band_px: float, max_band_px: float) -> Boundary:
        lo = np.array([e0 - 3.0, min_band_px, BLUR_RANGE_PX[0]])
        hi = np.array([e0 + 3.0, max(max_band_px, min_band_px + 1e-9), BLUR_RANGE_PX[1]])
        # the cost has kinks where the boundary crosses pixel edges: start from a coarse grid
        grid = [
            np.array([e, w, 0.6])[:k]
            for e in np.arange(e0 - 2.0, e0 + 2.01, 0.25)
            for w in (0.0, 0.75, 1.5, 2.5)
            if min_band_px <= w <= max_band_px
        ]
        p0 = min(grid, key=lambda p: float(np.sum(solve(p)[0] ** 2)))
        res = least_squares(lambda p: solve(p)[0], p0, bounds=(lo[:k], hi[:k]), diff_step=1e-3)
        blur = float(res.x[2]) if blur_px is None else blur_px
        rms = float(np.sqrt(np.mean(res.fun**2)))
        return Boundary(float(res.x[0]), float(res.x[1]) if max_band_px > 0 else 0.0, blur, rms)

    e0 = float(np.median(np.asarray(first_inside) - shifts)) - 0.5 * side
    k = 3 if blur_px is None else 2
    with_band = fitted(0.0, MAX_BAND_PX)
    outside = bg[:, : n_out + radius].reshape(-1, channels)
    if with_band.band_px <= 0.0 or float(outside.std(axis=0).mean()) > 3.0 * max(
        with_band.rms, 1.0
    ):
        return with_band  # a textured background tells a band from the boundary's position
    # Against a flat background a band trades off against the offset and slides the boundary
    # by up to its width, so there it is kept only on evidence: not of the background's
    # colour behind it (such a band fits the current frame better than the noisy reference
    # does, and is background), and lowering the sum of squares by more than chance would:
    # the Bayesian information criterion for its 1 + channels parameters (width, colour),
    # plus the reference's own noise over its area (about half the residual variance where
    # the background is read from the reference), which any constant there removes. A band
    # under a pixel wide cannot be told from the blur and the offset there at all.
    with_band = fitted(MIN_FLAT_BAND_PX, MAX_BAND_PX)
    x = side * (idx - (with_band.offset_px + shifts[:, None]))
    share = (_pixel_coverage(x) - _pixel_coverage(x - with_band.band_px))[:, radius:-radius]
    coef = solve(np.array([with_band.offset_px, with_band.band_px, with_band.blur_px])[:k])[1]
    behind = (share[..., None] * bg[:, radius:-radius]).sum(axis=(0, 1)) / float(share.sum())
    like_background = np.all(np.abs(coef[0] - behind) <= 3.0 * max(with_band.rms, 1.0))
    without = fitted(0.0, 0.0)
    n_res = obs_flat.size
    noise2 = max(with_band.rms, 1e-6) ** 2
    gain = n_res * (without.rms**2 - with_band.rms**2)
    by_chance = (math.log(n_res) * (1 + channels) + 0.5 * float(share.sum()) * channels) * noise2
    return with_band if gain > by_chance and not like_background else without


def _colours(a_band: Array, a_obj: Array, Y: Array) -> Array:
    """Band colour (row 0) and each line's object colour (rows 1..n) that best explain Y
    (lines, pixels, channels) as a_band c_band + a_obj c_obj[line], within grey levels 0-255.

    Least squares over both, then, where the band's colour leaves 0-255 (a band too thin to
    be seen, whose colour would otherwise run off and act as a free line at the boundary), the
    band's colour is held at the bound and the object colours solved again.
    """
    n, m, channels = Y.shape
    band = a_band.reshape(n, m)
    # normal equations of the block structure: one band column, one object column per line
    s_oo = np.einsum("lp,lp->l", a_obj, a_obj)  # (n,)
    s_bo = np.einsum("lp,lp->l", band, a_obj)
    s_bb = float(np.sum(band * band))
    y_o = np.einsum("lp,lpc->lc", a_obj, Y)  # (n, channels)
    y_b = np.einsum("lp,lpc->c", band, Y)
    safe = np.where(s_oo > 1e-12, s_oo, 1.0)
    # eliminate the object colours: (s_bb - sum s_bo^2 / s_oo) c_b = y_b - sum s_bo y_o / s_oo
    schur = s_bb - float(np.sum(np.where(s_oo > 1e-12, s_bo * s_bo / safe, 0.0)))
    rhs = y_b - np.sum(np.where(s_oo[:, None] > 1e-12, s_bo[:, None] * y_o / safe[:, None], 0), 0)
    c_band = rhs / schur if schur > 1e-9 else np.zeros(channels)
    c_band = np.clip(c_band, 0.0, 255.0)
    c_obj = np.where(
        s_oo[:, None] > 1e-12, (y_o - s_bo[:, None] * c_band[None, :]) / safe[:, None], 0.0
    )
    out: Array = np.vstack([c_band[None, :], np.clip(c_obj, 0.0, 255.0)])
    return out


# ---------------------------------------------------------------------------------------------
# The silhouette's top


@dataclass(frozen=True)
class SilhouetteTop:
    """The top of an object's silhouette: the top row and the left and right boundaries there."""

    v_top_px: float
    u_left_px: float  # left boundary where it meets the top row
    u_right_px: float
    rows: int  # lines the side boundaries were fitted on
    blur_px: tuple[float, float, float]  # (top, left, right) fits
    rms: float  # worst fit residual, grey levels

    def corner(self, which: str) -> tuple[float, float]:
        """The top-left or top-right corner (pixels)."""
        return (self.u_left_px if which == "left" else self.u_right_px), self.v_top_px


def _check_image(image: object, what: str) -> Image:
    """A uint8 gray or BGR image as (H, W, channels); InputError otherwise."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        kind = image.dtype if isinstance(image, np.ndarray) else type(image).__name__
        raise InputError(f"{what} must be a uint8 gray or BGR image, got {kind}")
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3) or min(image.shape[:2]) < 1:
        raise InputError(f"{what} must be a gray or BGR image, got shape {image.shape}")
    out: Image = image
    return out


def _check_region(region: ChangedRegion, shape: tuple[int, ...]) -> None:
    H, W = shape[:2]
    u, v = region.top_uv
    if not (math.isfinite(u) and math.isfinite(v) and 0 <= u < W and 0 <= v < H):
        raise InputError(f"region top ({u:g}, {v:g}) lies outside the {W} x {H} image")
    if region.mask.shape[:2] != (H, W):
        raise InputError(f"region's mask is {region.mask.shape[:2]}, the images {(H, W)}")


def silhouette_top(
    reference: Image,
    current: Image,
    region: ChangedRegion,
    du_dv: float,
    blur_px: float | None = None,
    threshold: float = 15.0,
    min_rows: int = 4,
) -> SilhouetteTop:
    """Sub-pixel top of one changed region (pixels of `current`); SilhouetteRefused if unsure.

    `reference` is the same view without the object, registered to `current`. The side
    boundaries are fitted on the rows below the top band down to where the object widens (a
    head on shoulders) and run along `du_dv`, the image slope of the vertical there (du/dv).
    `threshold` (grey levels, largest channel) marks the rough object pixels; `blur_px` fixes
    the blur (e.g. one for both images of a pair) instead of fitting it per boundary.
    """
    current = _check_image(current, "current")
    reference = _check_image(reference, "reference")
    if reference.shape != current.shape:
        raise InputError(f"reference and current differ: {reference.shape} and {current.shape}")
    _check_region(region, current.shape)
    if not math.isfinite(du_dv):
        raise InputError(f"du_dv must be finite, got {du_dv!r}")
    _check_blur(blur_px)
    if not (threshold > 0 and math.isfinite(threshold)) or min_rows < 1:
        raise InputError(f"need threshold > 0 and min_rows >= 1, got {threshold!r}, {min_rows!r}")
    H, W = current.shape[:2]
    reach = 25  # the object's top may be this wide either side of the region's top point
    u_c, v_c = round(region.top_uv[0]), int(region.top_uv[1])
    if not (reach + 12 <= u_c < W - reach - 12 and 16 <= v_c < H - 56):
        raise SilhouetteRefused(f"region top ({u_c}, {v_c}) is too near the image edge")
    # work in a window around the top; (u0, v0) is its corner in the image
    u0, v0 = u_c - reach - 10, v_c - 14
    win = (slice(v0, v_c + 56), slice(u0, u_c + reach + 11))
    C = current[win].astype(np.float64)
    B = reference[win].astype(np.float64)
    D = np.abs(C - B).max(axis=2)
    h = D.shape[0]
    iu, iv = u_c - u0, v_c - v0
    # rough top row: first row of the column band around the top point that differs; the
    # search starts 6 rows above it so the fits' reach above r0 stays inside the window
    column = D[iv - 6 : iv + 10, iu - 2 : iu + 3].mean(axis=1)
    above = np.flatnonzero(column > threshold)
    if above.size == 0:
        raise SilhouetteRefused("no contrast at the region's top")
    r0 = iv - 6 + int(above[0])

    # the object's pixels, a codec's speckle opened away: through the stream (JPEG 4:2:0)
    # single differing pixels a few px off the object widened a row's extent, and the side
    # fits then got 1-2 rows
    on_mask = cv2.morphologyEx(
        (D > threshold).astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)
    )

    def extent(v: int) -> tuple[int, int] | None:
        on = np.flatnonzero(on_mask[v, iu - reach : iu + reach + 1])
        if on.size == 0 or on[0] == 0 or on[-1] == 2 * reach:
            return None
        return iu - reach + int(on[0]), iu - reach + int(on[-1])

    first = extent(r0 + 4)
    if first is None:
        raise SilhouetteRefused("no object row below the top")
    width0 = first[1] - first[0]
    rows, lefts, rights = [], [], []
    for v in range(r0 + 4, h - 4):
        ext = extent(v)
        if ext is None or ext[1] - ext[0] > width0 + 3 or ext[1] - ext[0] < width0 - 3:
            break
        rows.append(v)
        lefts.append(ext[0])
        rights.append(ext[1])
    rows, lefts, rights = rows[:-1], lefts[:-1], rights[:-1]  # the last one may be blurred
    if len(rows) < min_rows:
        raise SilhouetteRefused(f"only {len(rows)} rows below the top to fit its sides on")
    if width0 < 6:
        raise SilhouetteRefused(f"the top is {width0} px wide: too narrow to fit its top row")
    r = np.array(rows)
    shifts = du_dv * (r - r0)
    left = fit_boundary(C[r], B[r], shifts, +1, lefts, blur_px)
    right = fit_boundary(C[r], B[r], shifts, -1, rights, blur_px)
    cols = np.arange(first[0] + 2, first[1] - 1)
    Ct = np.transpose(C[:, cols], (1, 0, 2))
    Bt = np.transpose(B[:, cols], (1, 0, 2))
    top = fit_boundary(Ct, Bt, np.zeros(len(cols)), +1, [r0] * len(cols), blur_px, 4, 4)
    v_top = top.offset_px
    return SilhouetteTop(
        v_top + v0,
        left.offset_px + du_dv * (v_top - r0) + u0,
        right.offset_px + du_dv * (v_top - r0) + u0,
        len(rows),
        (top.blur_px, left.blur_px, right.blur_px),
        max(top.rms, left.rms, right.rms),
    )
