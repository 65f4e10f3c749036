"""Matching one left-image point into the right image along its epipolar curve, by ZNCC.

The left pixel is undistorted and back-projected to a ray; points on the ray at depths (z in
the left camera frame, metres) are projected into the right camera, with its distortion,
which traces the epipolar curve. The curve is sampled every `step_px` (0.25 px) of arc
length; the score of a sample is the zero-mean normalized cross-correlation (ZNCC) of the
square gray window read there with bicubic interpolation (cv2.remap) against the left window
around `uv_left`. Both images are first smoothed by a Gaussian of about a pixel. Following the
exact (distorted) curve in the original images is equivalent to rectifying both images and
searching along a row, without resampling every image once more before the sub-pixel reads.

Coarse to fine: scoring all ~2600 samples of a 650 px segment would read as many bicubic
windows. Instead a proxy is computed first: ZNCC at every integer pixel of a thin band around
the curve (cv2.matchTemplate, piece by piece), interpolated bilinearly at the samples. It
equals the exact score at integer positions and underrates a peak between them by at most
about k/8 per axis (k = -d2(ZNCC)/ds2, below 0.5 per px^2 once smoothed by a pixel), so a peak
of the exact score shows in the proxy within about a pixel, lowered by less than
`coarse_slack` (0.15). The best proxy peak, and every other whose proxy comes within
`min_margin + coarse_slack` of it (at most `max_refined`, 2 px apart), are refined by exact
samples, climbing to the local maximum of the exact score. The best peak, its parabola,
its runner-up and its fall half a window away are then read from exact samples only, as the
exhaustive search (`MatchParams(exhaustive=True)`, the reference of the tests) does.

Sub-pixel refinement, and why it does not pixel-lock: a least-squares parabola is fitted to
the score samples within +-1 px of the best one. Pixel locking, the pull of a sub-pixel
estimate towards integer (or half-integer) positions, has two sources: a three-point parabola
on integer samples of a peak that is not parabolic, and interpolation that smooths the image,
and averages its noise, by an amount that depends on the fractional offset, so the score
itself ripples with a one-pixel period. Here the samples are a quarter pixel apart and the fit
spans two pixels, so the ripple averages out and the parabola only interpolates near the top
of the peak; the pre-smoothing makes the noise correlated over a pixel already, and bicubic
reading barely smooths further, so the ripple is small to begin with. The tests measure
no bias by fractional position on exactly shifted images (RMS 0.04 px).

The search runs wider than the range asked for (from near / search_near_factor to effectively
infinity), so that a point whose true depth lies outside the range is refused instead of being
matched to the best look-alike inside it. A match is refused (`uv_right` None, with a
`reason` starting with one of the constants below) rather than guessed when: the query or its
window leaves the image; the window is textureless; the best score is low; a second distinct
peak (more than half a window away) competes; the best lies outside the depth range or at an
end of the searched curve; the peak is flat (the score hardly falls within half a window, as
along an edge parallel to the epipolar line, or the peak is much flatter than the window's own
texture implies, as for a look-alike); the halves of the window disagree on where the match
lies (a depth edge or an occlusion: see `_halves_disagree`); or matching back from the right
point along its epipolar curve in the left image does not land within `max_lr_px` of
`uv_left`, or lands there with a second distinct peak competing (`unique_back`: the right
window matches two places of the left, as when the point is hidden in the right view and a
twin member of a lattice beside it was matched). On the Middlebury 2014 motorcycle pair the
half-window check cuts the share of answers wrong by more than 2 px from 10 % to 5 %
(benchmarks/run_match.py).
Images in, numbers out: no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, normalized_from_pixels, project

Array = NDArray[np.float64]
Gray = NDArray[np.uint8]
Index = NDArray[np.intp]

_DENSE_SAMPLES = 513  # inverse-depth samples used to measure the curve before resampling
_CUBIC_MARGIN_PX = 2.0  # bicubic reading needs two pixels beyond the window
_REMAP_ROWS = 30000  # cv2.remap refuses maps with SHRT_MAX rows or more
_FAR_EXTENSION = 100.0  # the search runs to 100 x the far depth: effectively infinity
_PIECE_MAX_PX = 256.0  # longest piece of curve scored by one cv2.matchTemplate call ...
_PIECE_ACROSS_PX = 8.0  # ... and the most it may run across its main axis (a thin band)
_NMS_PX = 2.0  # proxy peaks closer than this to a better one climb to the same exact peak
_MAX_CLIMB = 16  # steps of one pixel an exact climb may take from a proxy peak
_FLAT_STD = 1e-3  # a window with a gray std below this scores 0 (float32 rounding)
_BACK_TOPS = 3  # proxy peaks refined for the back-match

# reasons (each message starts with one of these words)
OUTSIDE = "outside image"
BORDER = "window crosses the border"
TEXTURELESS = "textureless"
NO_SEGMENT = "epipolar segment outside the right image"
LOW_SCORE = "low score"
AMBIGUOUS = "ambiguous"
AT_END = "peak at end of search range"
OUT_OF_RANGE = "outside depth range"
FLAT = "flat peak"
LEFT_RIGHT = "left-right check failed"
DEPTH_EDGE = "depth edge"


@dataclass(frozen=True)
class MatchParams:
    """Tuning of `match_along_epipolar`; defaults suit 1920 x 1080 frames at f ~ 5000 px.

    `noise_gray` is the sensor noise of one gray image (grey levels, 1-sigma): the sigma_px
    model below rests on it. A BGR sensor with 2 grey levels per channel gives about 1.3 in gray.
    """

    window_px: int = 15  # side of the square ZNCC window (odd)
    step_px: float = 0.25  # arc-length step of the samples along the epipolar curve
    min_std: float = 3.0  # gray std of the left window below which it is textureless
    min_score: float = 0.8  # ZNCC the best peak needs
    min_margin: float = 0.1  # best minus second-best distinct peak that settles it ...
    max_ratio: float = 0.25  # ... or (1 - best) at most this times (1 - second-best)
    end_margin_px: float = 1.0  # a peak this close to an end of the searched segment is refused
    fit_half_px: float = 1.0  # the peak parabola is fitted to the samples within this distance
    presmooth_px: float = 1.0  # Gaussian sigma applied to both images before matching (0: none)
    max_lr_px: float = 1.0  # left-right consistency: back-match within this of uv_left
    search_near_factor: float = 1.5  # the search starts at near / this (see OUT_OF_RANGE)
    lr_depth_factor: float = 1.5  # the back search widens the depth range by this factor
    noise_gray: float = 1.3  # gray-level noise of one image, 1-sigma
    min_sigma_px: float = 0.1  # floor of sigma_px (interpolation, rendering and model error)
    max_sigma_px: float = 1.0  # a peak locating the match worse than this is refused
    min_drop: float = 0.025  # the score must fall this much half a window either side of the peak
    min_curvature_ratio: float = 0.15  # peak curvature / the curvature the window's texture implies
    exhaustive: bool = False  # score every sample exactly (the slow reference of the tests)
    coarse_slack: float = 0.15  # proxy error allowed for when choosing the peaks to refine
    max_refined: int = 12  # proxy peaks refined at most, best first (best and rivals)
    half_tol_px: float = 0.5  # half-windows' mean peak this close to the peak (0: no check) ...
    max_slant_px: float = 3.0  # ... and the two of a pair this close to each other ...
    half_reach_px: float = 3.0  # ... searched this far either side of it (see DEPTH_EDGE)
    # sigma_px also scaled by the peak's excess residual (`_excess_residual`); off in the
    # daemon's own matching until its far-object sigmas are checked (see the module notes)
    residual_sigma: bool = False
    # the back search's own ambiguity test: a right window matching two places of the left
    # curve (a point hidden in the right view whose twin was matched instead) is refused
    unique_back: bool = True

    def __post_init__(self) -> None:
        if self.window_px < 3 or self.window_px % 2 == 0:
            raise ValueError(f"window_px must be odd and >= 3, got {self.window_px}")
        if not 0.0 < self.step_px <= 1.0:
            raise ValueError(f"step_px must be in (0, 1], got {self.step_px}")
        if self.presmooth_px < 0.0 or self.fit_half_px < self.step_px:
            raise ValueError("presmooth_px must be >= 0 and fit_half_px >= step_px")
        if self.lr_depth_factor < 1.0 or self.search_near_factor < 1.0:
            raise ValueError("lr_depth_factor and search_near_factor must be >= 1")
        if self.coarse_slack < 0.0 or self.max_refined < 2:
            raise ValueError("coarse_slack must be >= 0 and max_refined >= 2")
        if self.half_tol_px < 0.0 or self.max_slant_px <= 0.0 or self.half_reach_px < 1.0:
            raise ValueError("half_tol_px must be >= 0, max_slant_px > 0, half_reach_px >= 1")


@dataclass(frozen=True)
class EpipolarMatch:
    """The right-image point matching a left one, or None with the reason it was refused."""

    uv_right: tuple[float, float] | None  # None: no reliable match
    score: float  # ZNCC of the best peak (nan when none)
    sigma_px: float  # 1-sigma of uv_right along the epipolar line (nan when none)
    reason: str  # "" when matched, else why not ("textureless", "ambiguous", ...)


@dataclass(frozen=True)
class _Ray:
    """The viewing ray of a pixel: GCS centre and direction along which z_cam grows by 1."""

    center_gcs: Array
    d_gcs: Array


@dataclass(frozen=True)
class _Curve:
    """Samples of an epipolar segment: pixels (n, 2), inverse depths (n,), arc length (n,)."""

    ray: _Ray  # the ray whose image the curve is
    uv: Array
    inv_depth: Array
    s_px: Array


@dataclass(frozen=True)
class _Peak:
    """The refined best peak of a score curve."""

    index: int
    offset_px: float  # sub-sample offset along the arc, pixels
    score: float
    curvature: float  # -d2(score)/ds2 at the peak, per px^2
    second: float  # best distinct local maximum elsewhere (-inf when none)
    drop: float  # least fall of the score from the peak to half a window away on either side


def _refuse(reason: str, score: float = math.nan) -> EpipolarMatch:
    return EpipolarMatch(None, score, math.nan, reason)


def _check_gray(image: object, what: str) -> Gray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{what} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {image.dtype}")
    if image.ndim != 2:
        raise ValueError(f"{what} must be a 2-D gray image, got shape {image.shape}")
    if image.shape[0] < 3 or image.shape[1] < 3:
        raise ValueError(f"{what} is too small: shape {image.shape}")
    out: Gray = image
    return out


@functools.lru_cache(maxsize=8)
def _offsets(window_px: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Window offsets (du, dv), each (window_px**2,), row-major (cached: read-only)."""
    h = window_px // 2
    dv, du = np.mgrid[-h : h + 1, -h : h + 1].astype(np.float32)
    du, dv = du.ravel(), dv.ravel()
    du.flags.writeable = False
    dv.flags.writeable = False
    return du, dv


@dataclass(frozen=True)
class _Patch:
    """A smoothed float crop of an image and the image pixel of its top-left corner."""

    image: NDArray[np.float32]
    u0: int
    v0: int


def _patch(image: Gray, uv: Array, reach_px: float, sigma_px: float) -> _Patch:
    """The crop covering pixels uv (n, 2) and reach_px around them, smoothed by sigma_px.

    Smoothing first matters for sub-pixel work: interpolation averages noise by an amount
    that depends on the fractional position, which would make the score ripple with a period
    of one pixel; after a Gaussian of about a pixel, the noise is already correlated over that
    scale and the ripple, and with it the pull towards half-pixel positions, mostly goes.
    The crop reaches 4 sigma (OpenCV's float kernel radius) beyond, so that it is smoothed as
    the whole image would be.
    """
    h, w = image.shape
    pad = reach_px + (math.ceil(4.0 * sigma_px) if sigma_px > 0 else 0) + 1
    u0 = max(0, math.floor(float(uv[:, 0].min()) - pad))
    v0 = max(0, math.floor(float(uv[:, 1].min()) - pad))
    u1 = min(w, math.ceil(float(uv[:, 0].max()) + pad) + 1)
    v1 = min(h, math.ceil(float(uv[:, 1].max()) + pad) + 1)
    crop = np.ascontiguousarray(image[v0:v1, u0:u1], dtype=np.float32)
    if sigma_px > 0:
        crop = np.asarray(
            cv2.GaussianBlur(crop, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT),
            dtype=np.float32,
        )
    return _Patch(crop, u0, v0)


def _windows(patch: _Patch, uv: Array, window_px: int) -> NDArray[np.float32]:
    """Bicubic windows (n, window_px**2) of a patch centred on image pixels uv (n, 2)."""
    du, dv = _offsets(window_px)
    out = np.empty((len(uv), du.size), dtype=np.float32)
    for i0 in range(0, len(uv), _REMAP_ROWS):
        part = uv[i0 : i0 + _REMAP_ROWS]
        map_u = (part[:, 0:1] - patch.u0).astype(np.float32) + du[None, :]
        map_v = (part[:, 1:2] - patch.v0).astype(np.float32) + dv[None, :]
        out[i0 : i0 + len(part)] = cv2.remap(
            patch.image, map_u, map_v, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
        )
    return out


def _zncc(template: NDArray[np.float32], windows: NDArray[np.float32]) -> Array:
    """ZNCC (n,) of one template (m,) against windows (n, m), in float32; 0 where flat."""
    a = template - np.float32(template.mean())
    b = windows - windows.mean(axis=1, keepdims=True, dtype=np.float32)
    a_norm = float(np.sqrt(a @ a))
    b_norm = np.sqrt(np.einsum("ij,ij->i", b, b)).astype(np.float64)
    num = (b @ a).astype(np.float64)
    flat = _FLAT_STD * math.sqrt(template.size)
    ok = (b_norm > flat) & (a_norm > flat)
    out: Array = np.where(ok, num / np.maximum(a_norm * b_norm, 1e-30), 0.0)
    return out


def _inside(uv: Array, size: tuple[int, int], margin: float) -> NDArray[np.bool_]:
    """Whether pixels (n, 2) lie at least `margin` inside an image of size (w, h)."""
    w, h = size
    return np.asarray(
        (uv[:, 0] >= margin)
        & (uv[:, 0] <= w - 1 - margin)
        & (uv[:, 1] >= margin)
        & (uv[:, 1] <= h - 1 - margin),
        dtype=np.bool_,
    )


def _ray(cam: Camera, uv: tuple[float, float]) -> _Ray:
    """The ray of pixel uv (undistorted once: the iteration costs more than a whole curve)."""
    xn = normalized_from_pixels(cam, np.array([uv], dtype=np.float64))[0]
    return _Ray(cam.center_gcs, cam.R.T @ np.array([xn[0], xn[1], 1.0]))


def _points_on_ray(ray: _Ray, inv_depth: Array) -> Array:
    """GCS points (n, 3) on the ray at camera-frame depths 1 / inv_depth."""
    X: Array = ray.center_gcs[None, :] + (1.0 / inv_depth)[:, None] * ray.d_gcs[None, :]
    return X


def _curve(
    ray: _Ray,
    cam_to: Camera,
    depth_range_m: tuple[float, float],
    step_px: float,
) -> _Curve | None:
    """The epipolar segment of a ray in cam_to, resampled every step_px; None if behind."""
    near, far = depth_range_m
    w_dense = np.linspace(1.0 / near, 1.0 / far, _DENSE_SAMPLES)
    X = _points_on_ray(ray, w_dense)
    in_front = (X @ cam_to.R.T + cam_to.t)[:, 2] > 1e-3
    if not np.any(in_front):
        return None
    w_dense = w_dense[in_front]
    uv_dense = project(cam_to, X[in_front])
    seg = np.linalg.norm(np.diff(uv_dense, axis=0), axis=1)
    s_dense = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(s_dense[-1] / step_px) + 1)
    s: Array = np.arange(n, dtype=np.float64) * step_px
    s = s[s <= s_dense[-1] + 1e-9] if s_dense[-1] > 0 else s[:1]
    # depths from arc length, then projected exactly, so every sample lies on the curve
    w: Array = np.asarray(np.interp(s, s_dense, w_dense), dtype=np.float64)
    uv = project(cam_to, _points_on_ray(ray, w))
    return _Curve(ray, uv, w, s)


def epipolar_segment_px(
    cam_from: Camera,
    cam_to: Camera,
    uv_from: tuple[float, float],
    depth_range_m: tuple[float, float],
    step_px: float = 2.0,
) -> Array:
    """Pixels (n, 2) of cam_to where the scene point seen at uv_from in cam_from can appear
    within depth_range_m (cam_from's z, metres), every step_px along the curve; (0, 2) when
    that whole stretch of the ray is behind cam_to."""
    near, far = depth_range_m
    if not (0.0 < near < far and step_px > 0.0):
        raise ValueError(f"need 0 < near < far and step_px > 0, got {depth_range_m}, {step_px}")
    curve = _curve(_ray(cam_from, uv_from), cam_to, depth_range_m, step_px)
    return curve.uv if curve is not None else np.empty((0, 2), dtype=np.float64)


def shifted_across(
    cam_from: Camera,
    cam_to: Camera,
    uv_from: tuple[float, float],
    depth_range_m: tuple[float, float],
    offset_px: float,
) -> Camera:
    """cam_to with its principal point moved offset_px across the epipolar curve of uv_from
    (its chord's left normal), so that the whole curve, and the back curves of its pixels,
    move with it: the epipolar geometry of a calibration that is off by that much there."""
    seg = epipolar_segment_px(cam_from, cam_to, uv_from, depth_range_m, step_px=8.0)
    if len(seg) < 2 or offset_px == 0.0:
        return cam_to
    chord = seg[-1] - seg[0]
    length = float(np.hypot(*chord))
    if length < 1e-9:
        return cam_to
    normal = np.array([-chord[1], chord[0]]) / length
    K = cam_to.K.copy()
    K[:2, 2] += offset_px * normal
    return Camera(K, cam_to.dist, cam_to.R, cam_to.t)


def _at_arc(curve: _Curve, cam_to: Camera, s_px: float) -> tuple[float, float]:
    """The point of the curve at arc length s_px (pixels in cam_to)."""
    w = float(np.interp(s_px, curve.s_px, curve.inv_depth))
    uv = project(cam_to, _points_on_ray(curve.ray, np.array([w])))[0]
    return float(uv[0]), float(uv[1])


class _Scores:
    """Exact ZNCC at the samples of a curve, computed on demand and kept.

    `values` is nan where not computed yet and -inf where the window leaves the image.
    """

    def __init__(
        self, template: NDArray[np.float32], patch: _Patch, curve: _Curve, valid: NDArray[np.bool_]
    ) -> None:
        self.template = template
        self.window_px = math.isqrt(template.size)
        self.patch = patch
        self.uv = curve.uv
        self.valid = valid
        self.values: Array = np.where(valid, math.nan, -math.inf)

    def ensure(self, idx: Index) -> None:
        """Compute the scores of samples idx (indices within the curve) not known yet."""
        todo = np.unique(idx[np.isnan(self.values[idx])])
        if todo.size:
            windows = _windows(self.patch, self.uv[todo], self.window_px)
            self.values[todo] = _zncc(self.template, windows)

    def span(self, lo: int, hi: int) -> Array:
        """The scores of samples lo..hi (inclusive, clipped to the curve), computing the missing."""
        lo, hi = max(0, lo), min(len(self.values) - 1, hi)
        self.ensure(np.arange(lo, hi + 1))
        out: Array = self.values[lo : hi + 1]
        return out

    def climb(self, start: int, reach: int) -> int:
        """The local maximum of the exact score reached uphill from sample `start`."""
        n = len(self.values)
        lo, hi = start - reach, start + reach
        j = start
        for _ in range(_MAX_CLIMB):
            lo, hi = max(0, lo), min(n - 1, hi)
            j = lo + int(np.argmax(self.span(lo, hi)))
            if j == lo and lo > 0 and self.valid[lo - 1]:
                lo -= reach
            elif j == hi and hi < n - 1 and self.valid[hi + 1]:
                hi += reach
            else:
                break
        return j


def _proxy(
    template: NDArray[np.float32], patch: _Patch, curve: _Curve, valid: NDArray[np.bool_]
) -> Array:
    """ZNCC at integer pixels near the curve (cv2.matchTemplate), bilinear at the samples.

    -inf where invalid. The curve is cut into pieces short enough that each one's bounding
    band stays thin, so that few off-curve pixels are scored.
    """
    size = math.isqrt(template.size)
    half = size // 2
    templ = template.reshape(size, size)
    out = np.full(len(curve.uv), -np.inf)
    idx = np.flatnonzero(valid)
    chord = curve.uv[idx[-1]] - curve.uv[idx[0]]
    across = min(abs(chord[0]), abs(chord[1])) / max(float(np.hypot(*chord)), 1e-9)
    piece_px = min(_PIECE_MAX_PX, _PIECE_ACROSS_PX / max(across, 1e-9))
    step_px = float(curve.s_px[1] - curve.s_px[0]) if len(curve.s_px) > 1 else 1.0
    n_piece = max(4, int(piece_px / step_px))
    for i0 in range(0, len(idx), n_piece):
        sel = idx[i0 : i0 + n_piece]
        u = curve.uv[sel, 0] - patch.u0
        v = curve.uv[sel, 1] - patch.v0
        iu0, iv0 = math.floor(float(u.min())), math.floor(float(v.min()))
        iu1, iv1 = math.floor(float(u.max())) + 1, math.floor(float(v.max())) + 1
        region = patch.image[iv0 - half : iv1 + half + 1, iu0 - half : iu1 + half + 1]
        res = np.asarray(cv2.matchTemplate(region, templ, cv2.TM_CCOEFF_NORMED), np.float64)
        fu, fv = u - iu0, v - iv0
        a = np.minimum(fu.astype(np.intp), res.shape[1] - 2)
        b = np.minimum(fv.astype(np.intp), res.shape[0] - 2)
        tu, tv = fu - a, fv - b
        out[sel] = (1 - tv) * ((1 - tu) * res[b, a] + tu * res[b, a + 1]) + tv * (
            (1 - tu) * res[b + 1, a] + tu * res[b + 1, a + 1]
        )
    return out


def _proxy_tops(proxy: Array, step_px: float, within: float, n_max: int) -> list[int]:
    """Samples where the proxy peaks, best first: within `within` of the best, n_max at most.

    A peak closer than _NMS_PX to a better one is dropped (its climb would end on the same
    exact peak). Ends of the curve count as peaks when the proxy rises towards them.
    """
    padded = np.concatenate([[-np.inf], proxy, [-np.inf]])
    inner = padded[1:-1]
    local = (inner >= padded[:-2]) & (inner >= padded[2:]) & np.isfinite(inner)
    cand = np.flatnonzero(local & (inner >= float(inner.max()) - within))
    cand = cand[np.argsort(-proxy[cand], kind="stable")]
    sep = _NMS_PX / step_px
    kept: list[int] = []
    for i in cand.tolist():
        if all(abs(i - j) > sep for j in kept):
            kept.append(i)
            if len(kept) == n_max:
                break
    return kept


def _peak(scores: _Scores, tops: list[int], step_px: float, p: MatchParams) -> _Peak:
    """The best of the exact local maxima `tops`, refined by a parabola, and its competition.

    The runner-up is the best of `tops` farther than half a window from the best (and not at
    an end of the curve); the drop is read at half a window on either side.
    """
    vals = scores.values
    n = len(vals)
    k = max(tops, key=lambda i: float(vals[i]))
    half = max(1, round(p.fit_half_px / step_px))
    exclude_px = float(p.window_px // 2)
    n_half = max(1, round(exclude_px / step_px))
    lo, hi = max(0, k - half), min(n, k + half + 1)
    # the farthest valid samples within half a window on either side, for the drop
    sides = (np.arange(max(0, k - n_half), k), np.arange(min(n - 1, k + n_half), k, -1))
    far = [int(side[scores.valid[side]][0]) for side in sides if np.any(scores.valid[side])]
    scores.ensure(np.concatenate([np.arange(lo, hi), np.array(far, dtype=np.intp)]))
    idx = np.arange(lo, hi)[scores.valid[lo:hi]]
    offset, curvature, best = 0.0, math.nan, float(vals[k])
    if len(idx) >= 3:
        x = (idx - k) * step_px
        a, b, c = np.polyfit(x, vals[idx], 2)
        if a < 0:
            offset = float(np.clip(-b / (2 * a), -p.fit_half_px, p.fit_half_px))
            curvature = float(-2 * a)
            best = min(float(c - b * b / (4 * a)), 1.0)  # ZNCC <= 1; the vertex may overshoot
    rivals = [float(vals[i]) for i in tops if 0 < i < n - 1 and abs(i - k) * step_px > exclude_px]
    second = max(rivals, default=-math.inf)
    # the fall of the score half a window away (or at the last valid sample before that)
    drop = min((best - float(vals[i]) for i in far), default=math.inf)
    return _Peak(k, offset, best, curvature, second, drop)


@dataclass(frozen=True)
class _Found:
    """The outcome of one search: the peak, which samples were valid, the smoothed crop."""

    peak: _Peak
    valid: NDArray[np.bool_]
    patch: _Patch


def _search(
    template: NDArray[np.float32],
    image: Gray,
    curve: _Curve,
    p: MatchParams,
    rivals: bool,
) -> _Found | None:
    """The best ZNCC peak along the curve (and, if `rivals`, honest competition); None if off.

    The crop reaches fit_half_px (rounded up) further than the windows need, so that a
    template can be read from it at the refined peak.
    """
    h, w = image.shape
    half = p.window_px // 2
    valid = _inside(curve.uv, (w, h), half + _CUBIC_MARGIN_PX)
    if not np.any(valid):
        return None
    reach = half + _CUBIC_MARGIN_PX + math.ceil(p.fit_half_px)
    patch = _patch(image, curve.uv[valid], reach, p.presmooth_px)
    scores = _Scores(template, patch, curve, valid)
    if p.exhaustive:
        vals = scores.span(0, len(valid) - 1)
        inner = vals[1:-1]
        local = (inner >= vals[:-2]) & (inner >= vals[2:]) & np.isfinite(inner)
        tops = sorted({int(np.argmax(vals)), *(1 + np.flatnonzero(local)).tolist()})
    else:
        within = p.min_margin + p.coarse_slack if rivals else p.coarse_slack
        n_max = p.max_refined if rivals else _BACK_TOPS
        starts = _proxy_tops(_proxy(template, patch, curve, valid), p.step_px, within, n_max)
        step_reach = max(1, round(1.0 / p.step_px))
        around = np.add.outer(np.array(starts), np.arange(-step_reach, step_reach + 1)).ravel()
        scores.ensure(np.clip(around, 0, len(valid) - 1))  # one batch; climbs add few
        tops = sorted({scores.climb(i, step_reach) for i in starts})
    return _Found(_peak(scores, tops, p.step_px, p), valid, patch)


def _excess_residual(score: float, std: float, p: MatchParams) -> float:
    """How much more the two windows differ at the peak than image noise explains (>= 1).

    With noise n in both images, smoothed by a Gaussian of sigma s (variance n^2 / (4 pi s^2)
    per pixel, the continuous approximation, at most n^2), a true match scores
    1 - ZNCC ~ n_s^2 / std^2 for a window of gray std `std`. The ratio of the observed
    residual to that is a reduced chi-square: about 1 on rendered frames, 1.5 after JPEG at
    quality 85, and 20 (median) on a real pair, where perspective across the window, lighting
    and resampling make the views differ by more than sensor noise. sigma_px grows with its
    square root, as a fit's parameter sigma does with its residual.
    """
    s = p.presmooth_px
    kept = min(1.0, 1.0 / (4.0 * math.pi * s * s)) if s > 0 else 1.0
    expected = p.noise_gray**2 * kept / max(std * std, 1e-12)
    observed = max(1.0 - score, 0.0)
    return max(1.0, observed / expected) if expected > 0 else 1.0


def _template(image: Gray, uv: tuple[float, float], params: MatchParams) -> NDArray[np.float32]:
    """The smoothed window (window_px**2,) of image around pixel uv."""
    at = np.array([uv], dtype=np.float64)
    patch = _patch(image, at, params.window_px // 2 + _CUBIC_MARGIN_PX, params.presmooth_px)
    out: NDArray[np.float32] = _windows(patch, at, params.window_px)[0]
    return out


def _texture_curvature(template: NDArray[np.float32], window_px: int, tangent: Array) -> float:
    """-d2(ZNCC)/ds2 of the template against itself shifted along `tangent` (per px^2).

    1 - ZNCC(d) ~ d^2 sum(g_t^2) / (2 N s^2) for the template's gradient g_t along the shift,
    N pixels and std s. A true match's score curve is this autocorrelation plus noise; a peak
    much flatter than it is a look-alike (the same edge elsewhere, a blend), not the point.
    """
    T = template.reshape(window_px, window_px).astype(np.float64)
    gy, gx = np.gradient(T)
    g_t = gx * tangent[0] + gy * tangent[1]
    var = float(T.var())
    return float(np.sum(g_t**2)) / (T.size * var) if var > 0 else 0.0


def _halves_disagree(
    found: _Found, curve: _Curve, template: NDArray[np.float32], peak: _Peak, p: MatchParams
) -> str:
    """Why the window's halves disagree on the match ("" when they agree).

    A window that straddles a depth edge matches where its more textured side does, which is
    wrong for a centre on the other side (foreground fattening); an occluded centre matches
    a look-alike. Either way the halves of the window (left and right, top and bottom, each
    with the centre column or row) peak at different places along the curve, and one of them
    where the whole window does: the pair is off-centre. On a slanted surface the halves of
    a pair peak apart too, but symmetrically about the whole window's peak. Each textured
    half is scored on the exact samples within half_reach_px of the peak and located by a
    parabola; a pair whose mean lies more than half_tol_px from the peak, whose halves lie
    more than max_slant_px apart, or one of which keeps rising to the reach, refutes the match.
    """
    n_w, c = p.window_px, p.window_px // 2
    reach = max(2, round(p.half_reach_px / p.step_px))
    lo, hi = max(0, peak.index - reach), min(len(curve.uv) - 1, peak.index + reach)
    idx = np.arange(lo, hi + 1)
    idx = idx[found.valid[idx]]
    windows = _windows(found.patch, curve.uv[idx], n_w).reshape(len(idx), n_w, n_w)
    T = template.reshape(n_w, n_w)
    s_peak = (peak.index - int(idx[0])) * p.step_px + peak.offset_px
    every, head, tail = slice(None), slice(None, c + 1), slice(c, None)
    pairs = (
        (("left", every, head), ("right", every, tail)),
        (("top", head, every), ("bottom", tail, every)),
    )
    for pair in pairs:
        offsets: list[float] = []
        variance = 0.0
        for name, rows, cols in pair:
            t = np.ascontiguousarray(T[rows, cols]).ravel()
            std = float(t.std())
            if std < p.min_std:
                break  # a flat half (sky above a top) says nothing about position
            z = _zncc(t, np.ascontiguousarray(windows[:, rows, cols]).reshape(len(idx), -1))
            j = int(np.argmax(z))
            if j in (0, len(z) - 1):
                return f"the {name} half of the window peaks beyond {p.half_reach_px:g} px"
            den = z[j - 1] - 2.0 * z[j] + z[j + 1]
            if not den < 0:
                break  # no curvature: no position either
            s_half = (j + 0.5 * (z[j - 1] - z[j + 1]) / den) * p.step_px
            offsets.append(s_half - s_peak)
            # the half's own noise sigma, as for the whole window (see match_along_epipolar)
            k_half = -den / p.step_px**2
            sigma = max(p.noise_gray * math.sqrt(2.0 / (k_half * t.size)) / std, p.min_sigma_px)
            variance += sigma**2
        if len(offsets) < 2:
            continue
        names = f"{pair[0][0]} and {pair[1][0]} halves"
        spread = 3.0 * math.sqrt(variance)  # 3 sigma of their difference
        if abs(offsets[1] - offsets[0]) > max(p.max_slant_px, spread):
            return f"the {names} peak {offsets[1] - offsets[0]:+.1f} px apart"
        if abs(0.5 * (offsets[0] + offsets[1])) > max(p.half_tol_px, 0.5 * spread):
            return f"the {names} peak off-centre ({offsets[0]:+.1f}, {offsets[1]:+.1f} px)"
    return ""


def _ambiguous(peak: _Peak, p: MatchParams) -> bool:
    """Whether a distinct second peak competes with the best.

    Either test settles it: an absolute margin of scores, or a dissimilarity ratio
    (1 - best) <= max_ratio (1 - second), which is what matters for contrasty windows where
    noise leaves the true peak within a few thousandths of 1 and a rival at 0.95 is no rival.
    """
    if peak.second <= peak.score - p.min_margin:
        return False
    return not (1.0 - peak.score) <= p.max_ratio * (1.0 - peak.second)


def _at_end(peak: _Peak, valid: NDArray[np.bool_], step_px: float, end_margin_px: float) -> bool:
    """Whether the peak lies within end_margin_px of an end of the valid searched samples."""
    n_end = max(1, math.ceil(end_margin_px / step_px))
    lo, hi = peak.index - n_end, peak.index + n_end
    if lo < 0 or hi >= len(valid):
        return True
    return not bool(np.all(valid[lo : hi + 1]))


def _validate(
    left_gray: object,
    right_gray: object,
    uv_left: tuple[float, float],
    depth_range_m: tuple[float, float],
) -> tuple[Gray, Gray, tuple[float, float], tuple[float, float]]:
    left = _check_gray(left_gray, "left_gray")
    right = _check_gray(right_gray, "right_gray")
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {left.shape} and {right.shape}")
    try:
        u, v = (float(x) for x in uv_left)
    except (TypeError, ValueError):
        raise ValueError(f"uv_left must be two numbers, got {uv_left!r}") from None
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"uv_left must be finite, got {uv_left!r}")
    try:
        near, far = (float(x) for x in depth_range_m)
    except (TypeError, ValueError):
        raise ValueError(f"depth_range_m must be (near, far), got {depth_range_m!r}") from None
    if not (math.isfinite(near) and math.isfinite(far) and 0.0 < near < far):
        raise ValueError(f"depth_range_m must satisfy 0 < near < far, got {depth_range_m!r}")
    return left, right, (u, v), (near, far)


def match_along_epipolar(
    left_gray: NDArray[np.uint8],
    right_gray: NDArray[np.uint8],
    uv_left: tuple[float, float],
    cam_left: Camera,
    cam_right: Camera,
    depth_range_m: tuple[float, float],
    params: MatchParams | None = None,
) -> EpipolarMatch:
    """The right pixel of the scene point seen at uv_left (pixels), searched between depths.

    `depth_range_m` bounds z in the left camera frame (metres). `sigma_px` of a match models
    noise only: for a window of N pixels with gray std s_w, image noise n (params.noise_gray)
    in both images and score curvature k = -d2(ZNCC)/ds2 at the peak, the gradient energy
    along the curve is sum(g^2) = k N s_w^2 (since 1 - ZNCC(d) ~ d^2 sum(g^2) / (2 N s_w^2)),
    and the SSD-alignment variance is 2 n^2 / sum(g^2); hence
    sigma_px = n sqrt(2 / (k N)) / s_w, floored at params.min_sigma_px (s_w and k are taken
    on the smoothed images, n on the raw ones), refused above params.max_sigma_px. With
    params.residual_sigma (as `towerwatch match` does) it is then scaled by the square root
    of the peak's excess residual (`_excess_residual`: how much more the windows differ than
    noise n explains), so that it also covers what noise does not. On rendered frames the RMS
    of error / sigma_px comes out at 0.8-1.0 either way; on a real pair (Middlebury) 1.2
    scaled and 4.2 from noise alone (see the tests and docs/benchmarks.md).

    The daemon's own matching keeps noise-only sigmas for now: scaled, a crane jib's lattice
    at 250-300 m (a window half sky or far hills, whose parallax differs from the jib's)
    scores residuals far above noise, and its clearance sigma passes the rules' 1 m limit, so
    the soak's far placements went unmeasured; whether those points' errors are really that
    large is not yet checked.
    """
    p = params if params is not None else MatchParams()
    left, right, (u, v), depths = _validate(left_gray, right_gray, uv_left, depth_range_m)
    h, w = left.shape
    if not (0.0 <= u <= w - 1 and 0.0 <= v <= h - 1):
        return _refuse(f"{OUTSIDE}: ({u:.1f}, {v:.1f}) not in a {w} x {h} image")
    margin = p.window_px // 2 + _CUBIC_MARGIN_PX
    if not _inside(np.array([[u, v]]), (w, h), margin)[0]:
        return _refuse(f"{BORDER}: ({u:.1f}, {v:.1f}) within {margin:.0f} px of the edge")
    template = _template(left, (u, v), p)
    std = float(template.std())
    if std < p.min_std:
        return _refuse(f"{TEXTURELESS}: window std {std:.1f} < {p.min_std}")

    # search wider than asked, so that a better match just outside the range is seen and the
    # point refused, instead of the best look-alike inside the range being taken
    near, far = depths
    searched = (near / p.search_near_factor, far * _FAR_EXTENSION)
    curve = _curve(_ray(cam_left, (u, v)), cam_right, searched, p.step_px)
    if curve is None:
        return _refuse(f"{NO_SEGMENT}: the depth range lies behind the right camera")
    found = _search(template, right, curve, p, rivals=True)
    if found is None:
        return _refuse(f"{NO_SEGMENT}: no window of the segment fits in the right image")
    peak = found.peak
    if peak.score < p.min_score:
        return _refuse(f"{LOW_SCORE}: {peak.score:.2f} < {p.min_score}", peak.score)
    if _ambiguous(peak, p):
        return _refuse(
            f"{AMBIGUOUS}: a second peak scores {peak.second:.2f} against {peak.score:.2f}",
            peak.score,
        )
    depth_m = 1.0 / float(curve.inv_depth[peak.index])
    if not near <= depth_m <= far:
        return _refuse(
            f"{OUT_OF_RANGE}: the best match lies at about {depth_m:.0f} m, outside {depths} m",
            peak.score,
        )
    if _at_end(peak, found.valid, p.step_px, p.end_margin_px):
        return _refuse(
            f"{AT_END}: the depth may lie outside {searched[0]:.1f}-{searched[1]:.0f} m",
            peak.score,
        )
    if not (math.isfinite(peak.curvature) and peak.curvature > 0):
        return _refuse(f"{FLAT}: no curvature at the peak", peak.score)
    if peak.drop < p.min_drop:
        return _refuse(
            f"{FLAT}: the score falls only {peak.drop:.3f} half a window from the peak "
            f"(a line along the epipolar curve?)",
            peak.score,
        )
    k = peak.index
    tangent = curve.uv[min(k + 1, len(curve.uv) - 1)] - curve.uv[max(k - 1, 0)]
    tangent = tangent / max(float(np.linalg.norm(tangent)), 1e-12)
    k_texture = _texture_curvature(template, p.window_px, tangent)
    if peak.curvature < p.min_curvature_ratio * k_texture:
        return _refuse(
            f"{FLAT}: the peak is {peak.curvature / k_texture:.2f} times as sharp as the "
            f"window's texture implies (a look-alike)",
            peak.score,
        )
    sigma = p.noise_gray * math.sqrt(2.0 / (peak.curvature * template.size)) / std
    sigma = max(sigma, p.min_sigma_px)
    if sigma > p.max_sigma_px:
        return _refuse(f"{FLAT}: sigma {sigma:.2f} px > {p.max_sigma_px} px", peak.score)
    if p.residual_sigma:
        sigma *= math.sqrt(_excess_residual(peak.score, std, p))
    s_best = float(curve.s_px[peak.index]) + peak.offset_px
    split = _halves_disagree(found, curve, template, peak, p) if p.half_tol_px > 0 else ""
    if split:
        return _refuse(f"{DEPTH_EDGE}: {split}", peak.score)
    uv_right = _at_arc(curve, cam_right, s_best)

    # the right template comes from the crop already smoothed for the search (it covers the
    # windows at the refined peak: see _search)
    template_right = _windows(found.patch, np.array([uv_right]), p.window_px)[0]
    back = _match_back(left, template_right, uv_right, curve.ray, cam_left, cam_right, depths, p)
    if back is None:
        return _refuse(f"{LEFT_RIGHT}: no back-match for ({uv_right[0]:.1f}, {uv_right[1]:.1f})")
    uv_back, back_peak = back
    miss = math.hypot(uv_back[0] - u, uv_back[1] - v)
    if miss > p.max_lr_px:
        return _refuse(f"{LEFT_RIGHT}: back-match lands {miss:.1f} px from uv_left", peak.score)
    if p.unique_back and _ambiguous(back_peak, p):
        return _refuse(
            f"{LEFT_RIGHT}: the right window also matches elsewhere in the left "
            f"({back_peak.second:.2f} against {back_peak.score:.2f}): a point hidden in the "
            "right view, its twin matched instead?",
            peak.score,
        )
    return EpipolarMatch(uv_right, peak.score, sigma, "")


def _match_back(
    left: Gray,
    template_right: NDArray[np.float32],
    uv_right: tuple[float, float],
    ray_left: _Ray,
    cam_left: Camera,
    cam_right: Camera,
    depths_left: tuple[float, float],
    p: MatchParams,
) -> tuple[tuple[float, float], _Peak] | None:
    """Where the right window at uv_right matches best along its epipolar curve in the left,
    with the peak (its rivals scored when `p.unique_back`)."""
    h, w = left.shape
    if not _inside(np.array([uv_right]), (w, h), p.window_px // 2 + _CUBIC_MARGIN_PX)[0]:
        return None
    # the right camera's depths of the ends of the left ray, widened so the truth is inside
    X_ends = _points_on_ray(ray_left, 1.0 / np.array(depths_left))
    z_right = (X_ends @ cam_right.R.T + cam_right.t)[:, 2]
    if np.any(z_right <= 0):
        return None
    near = float(z_right.min()) / p.lr_depth_factor
    far = float(z_right.max()) * p.lr_depth_factor
    curve = _curve(_ray(cam_right, uv_right), cam_left, (near, far), p.step_px)
    if curve is None:
        return None
    found = _search(template_right, left, curve, p, rivals=p.unique_back)
    if found is None:
        return None
    s_best = float(curve.s_px[found.peak.index]) + found.peak.offset_px
    return _at_arc(curve, cam_left, s_best), found.peak
