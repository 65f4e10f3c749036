"""Matching one left-image point into the right image along its epipolar curve, by ZNCC.

The left pixel is undistorted and back-projected to a ray; points on the ray at depths (z in
the left camera frame, metres) are projected into the right camera, with its distortion,
which traces the epipolar curve. The curve is resampled every `step_px` (0.25 px) of arc
length, and at each sample the zero-mean normalized cross-correlation (ZNCC) of a square gray
window against the left window around `uv_left` is scored. Both images are first smoothed by a
Gaussian of about a pixel, and windows are read with bicubic interpolation (cv2.remap).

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
texture implies, as for a look-alike); or matching back from the right point along its
epipolar curve in the left image does not land within `max_lr_px` of `uv_left`.
Images in, numbers out: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, normalized_from_pixels, project

Array = NDArray[np.float64]
Gray = NDArray[np.uint8]

_DENSE_SAMPLES = 513  # inverse-depth samples used to measure the curve before resampling
_CUBIC_MARGIN_PX = 2.0  # bicubic reading needs two pixels beyond the window
_REMAP_ROWS = 30000  # cv2.remap refuses maps with SHRT_MAX rows or more
_FAR_EXTENSION = 100.0  # the search runs to 100 x the far depth: effectively infinity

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

    def __post_init__(self) -> None:
        if self.window_px < 3 or self.window_px % 2 == 0:
            raise ValueError(f"window_px must be odd and >= 3, got {self.window_px}")
        if not 0.0 < self.step_px <= 1.0:
            raise ValueError(f"step_px must be in (0, 1], got {self.step_px}")
        if self.presmooth_px < 0.0 or self.fit_half_px < self.step_px:
            raise ValueError("presmooth_px must be >= 0 and fit_half_px >= step_px")
        if self.lr_depth_factor < 1.0 or self.search_near_factor < 1.0:
            raise ValueError("lr_depth_factor and search_near_factor must be >= 1")


@dataclass(frozen=True)
class EpipolarMatch:
    """The right-image point matching a left one, or None with the reason it was refused."""

    uv_right: tuple[float, float] | None  # None: no reliable match
    score: float  # ZNCC of the best peak (nan when none)
    sigma_px: float  # 1-sigma of uv_right along the epipolar line (nan when none)
    reason: str  # "" when matched, else why not ("textureless", "ambiguous", ...)


@dataclass(frozen=True)
class _Curve:
    """Samples of an epipolar segment: pixels (n, 2), inverse depths (n,), arc length (n,)."""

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


def _offsets(window_px: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Window offsets (du, dv), each (window_px**2,), row-major."""
    h = window_px // 2
    dv, du = np.mgrid[-h : h + 1, -h : h + 1].astype(np.float32)
    return du.ravel(), dv.ravel()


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
    """
    h, w = image.shape
    pad = reach_px + (math.ceil(3.0 * sigma_px) if sigma_px > 0 else 0) + 1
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
    """ZNCC (n,) of one template (m,) against windows (n, m); 0 where a window is flat."""
    a = template.astype(np.float64) - float(template.mean())
    a_norm = float(np.linalg.norm(a))
    b = windows.astype(np.float64)
    b -= b.mean(axis=1, keepdims=True)
    b_norm = np.linalg.norm(b, axis=1)
    den = a_norm * b_norm
    num = b @ a
    out: Array = np.where(den > 1e-9, num / np.maximum(den, 1e-9), 0.0)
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


def _points_on_ray(cam: Camera, uv: tuple[float, float], inv_depth: Array) -> Array:
    """GCS points (n, 3) on the ray of pixel uv at camera-frame depths 1 / inv_depth."""
    xn = normalized_from_pixels(cam, np.array([uv], dtype=np.float64))[0]
    d_gcs = cam.R.T @ np.array([xn[0], xn[1], 1.0])  # z_cam grows by 1 per unit along d_gcs
    X: Array = cam.center_gcs[None, :] + (1.0 / inv_depth)[:, None] * d_gcs[None, :]
    return X


def _curve(
    cam_from: Camera,
    cam_to: Camera,
    uv_from: tuple[float, float],
    depth_range_m: tuple[float, float],
    step_px: float,
) -> _Curve | None:
    """The epipolar segment of uv_from in cam_to, resampled every step_px; None if behind."""
    near, far = depth_range_m
    w_dense = np.linspace(1.0 / near, 1.0 / far, _DENSE_SAMPLES)
    X = _points_on_ray(cam_from, uv_from, w_dense)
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
    uv = project(cam_to, _points_on_ray(cam_from, uv_from, w))
    return _Curve(uv, w, s)


def _at_arc(
    curve: _Curve,
    cam_from: Camera,
    cam_to: Camera,
    uv_from: tuple[float, float],
    s_px: float,
) -> tuple[float, float]:
    """The point of the curve at arc length s_px (pixels in cam_to)."""
    w = float(np.interp(s_px, curve.s_px, curve.inv_depth))
    uv = project(cam_to, _points_on_ray(cam_from, uv_from, np.array([w])))[0]
    return float(uv[0]), float(uv[1])


def _peak(
    scores: Array, valid: NDArray[np.bool_], step_px: float, exclude_px: float, fit_half_px: float
) -> _Peak:
    """The best valid sample, refined by a parabola over +-fit_half_px, and its competition."""
    masked = np.where(valid, scores, -np.inf)
    k = int(np.argmax(masked))
    half = max(1, round(fit_half_px / step_px))
    lo, hi = max(0, k - half), min(len(scores), k + half + 1)
    idx = np.arange(lo, hi)
    idx = idx[valid[lo:hi]]
    offset, curvature, best = 0.0, math.nan, float(scores[k])
    if len(idx) >= 3:
        x = (idx - k) * step_px
        a, b, c = np.polyfit(x, scores[idx], 2)
        if a < 0:
            offset = float(np.clip(-b / (2 * a), -fit_half_px, fit_half_px))
            curvature = float(-2 * a)
            best = min(float(c - b * b / (4 * a)), 1.0)  # ZNCC <= 1; the vertex may overshoot
    # runner-up: the best local maximum farther than exclude_px from the peak
    inner = masked[1:-1]
    local = np.zeros(len(scores), dtype=bool)
    if len(scores) >= 3:
        local[1:-1] = (inner >= masked[:-2]) & (inner >= masked[2:]) & np.isfinite(inner)
    far = np.abs(np.arange(len(scores)) - k) * step_px > exclude_px
    rivals = masked[local & far]
    second = float(rivals.max()) if rivals.size else -math.inf
    # the fall of the score half a window away (or at the last valid sample before that)
    n_half = max(1, round(exclude_px / step_px))
    drops = []
    for side in (masked[max(0, k - n_half) : k][::-1], masked[k + 1 : k + n_half + 1]):
        seen = np.flatnonzero(np.isfinite(side))
        drops.append(best - float(side[seen[-1]]) if seen.size else math.inf)
    return _Peak(k, offset, best, curvature, second, min(drops))


def _search(
    template: NDArray[np.float32],
    image: Gray,
    curve: _Curve,
    params: MatchParams,
) -> tuple[Array, NDArray[np.bool_]]:
    """ZNCC scores along the curve, and which samples had their window inside the image."""
    h, w = image.shape
    half = params.window_px // 2
    valid = _inside(curve.uv, (w, h), half + _CUBIC_MARGIN_PX)
    scores = np.full(len(curve.uv), -np.inf)
    if np.any(valid):
        patch = _patch(image, curve.uv[valid], half + _CUBIC_MARGIN_PX, params.presmooth_px)
        scores[valid] = _zncc(template, _windows(patch, curve.uv[valid], params.window_px))
    return scores, valid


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
    on the smoothed images, n on the raw ones; on rendered frames the RMS of error / sigma_px
    comes out at 0.8-1.0, see the tests).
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
    curve = _curve(cam_left, cam_right, (u, v), searched, p.step_px)
    if curve is None:
        return _refuse(f"{NO_SEGMENT}: the depth range lies behind the right camera")
    scores, valid = _search(template, right, curve, p)
    if not np.any(valid):
        return _refuse(f"{NO_SEGMENT}: no window of the segment fits in the right image")
    half_px = float(p.window_px // 2)
    peak = _peak(scores, valid, p.step_px, half_px, p.fit_half_px)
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
    if _at_end(peak, valid, p.step_px, p.end_margin_px):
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
    s_best = float(curve.s_px[peak.index]) + peak.offset_px
    uv_right = _at_arc(curve, cam_left, cam_right, (u, v), s_best)

    back = _match_back(left, right, uv_right, (u, v), cam_left, cam_right, depths, p)
    if back is None:
        return _refuse(f"{LEFT_RIGHT}: no back-match for ({uv_right[0]:.1f}, {uv_right[1]:.1f})")
    miss = math.hypot(back[0] - u, back[1] - v)
    if miss > p.max_lr_px:
        return _refuse(f"{LEFT_RIGHT}: back-match lands {miss:.1f} px from uv_left", peak.score)
    return EpipolarMatch(uv_right, peak.score, sigma, "")


def _match_back(
    left: Gray,
    right: Gray,
    uv_right: tuple[float, float],
    uv_left: tuple[float, float],
    cam_left: Camera,
    cam_right: Camera,
    depths_left: tuple[float, float],
    p: MatchParams,
) -> tuple[float, float] | None:
    """Where the right window at uv_right matches best along its epipolar curve in the left."""
    h, w = right.shape
    if not _inside(np.array([uv_right]), (w, h), p.window_px // 2 + _CUBIC_MARGIN_PX)[0]:
        return None
    # the right camera's depths of the ends of the left ray, widened so the truth is inside
    X_ends = _points_on_ray(cam_left, uv_left, 1.0 / np.array(depths_left))
    z_right = (X_ends @ cam_right.R.T + cam_right.t)[:, 2]
    if np.any(z_right <= 0):
        return None
    near = float(z_right.min()) / p.lr_depth_factor
    far = float(z_right.max()) * p.lr_depth_factor
    curve = _curve(cam_right, cam_left, uv_right, (near, far), p.step_px)
    if curve is None:
        return None
    template = _template(right, uv_right, p)
    scores, valid = _search(template, left, curve, p)
    if not np.any(valid):
        return None
    peak = _peak(scores, valid, p.step_px, float(p.window_px // 2), p.fit_half_px)
    s_best = float(curve.s_px[peak.index]) + peak.offset_px
    return _at_arc(curve, cam_right, cam_left, uv_right, s_best)
