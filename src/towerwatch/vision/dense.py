"""Dense stereo of a calibrated pair: rectification, semi-global matching, GCS points.

`rectify` builds a rectified geometry for two cameras (GCS -> camera as in `geometry.camera`)
at a processing scale: both images are first reduced with area averaging (so noise averages
out instead of aliasing), then warped onto a common pair of parallel image planes
(cv2.stereoRectify's rotations R1, R2, one shared camera matrix `K_rect` whose focal length
is the larger of the two reduced ones, and a canvas large enough to hold the whole left image,
so nothing is cropped). In the rectified frames the right camera sits at (B, 0, 0) of the
left one; a point at rectified depth Z has disparity d = u_left - u_right = f B / Z (px at the
processing scale).

`dense_points` runs cv2.StereoSGBM on a region of interest of the rectified canvas only: the
rows and columns asked for, plus, on the left, as many columns as the largest disparity so
that pixels at the left edge of the region still see their match. Disparities run from 0
(infinity: background beyond the corridor is represented, not forced into the corridor's
range) to f B / near (the near end of the depth range). A disparity is kept only when
- SGBM's uniqueness test and its left-right consistency check (`disp12MaxDiff`) accept it,
  and its speckle filter does not remove it;
- the left window is textured: grey-level std over the block at least `min_std` (sky, fog
  and blank frames give no disparity rather than a smoothed guess);
- both the left pixel and its match lie inside their source images.
Kept pixels become GCS points X_gcs = C_left + M (B / d) (u - cx, v - cy, f), M = R_left^T
R1^T. Their 1-sigma along the viewing ray follows from the disparity noise: a point moves by
(X - C) sigma_d / d, hence depth noise grows with Z^2.

Images in, arrays out: no I/O, no logging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, distort_normalized

Array = NDArray[np.float64]
Gray = NDArray[np.uint8]
Roi = tuple[int, int, int, int]  # u0, v0, u1, v1 (u1, v1 exclusive), rectified canvas pixels

_DISP_SCALE = 16  # cv2.StereoSGBM returns disparities in 1/16 px
_MAX_BASELINE_TILT = 1e-3  # |T_rect_yz| / |T_rect| above this: rectification failed


@dataclass(frozen=True)
class DenseParams:
    """Tuning of `dense_points`; defaults suit 1920 x 1080 pairs at f ~ 5200 px, B ~ 2 m."""

    scale: float = 0.5  # processing scale of the dense pass (refinement happens at full size)
    block_px: int = 5  # SGBM block side (odd), processing pixels
    p1_per_px: float = 8.0  # SGBM P1 = p1_per_px * block_px^2 (small disparity changes)
    p2_per_px: float = 32.0  # SGBM P2 = p2_per_px * block_px^2 (jumps)
    uniqueness_pct: int = 10  # SGBM uniquenessRatio: the best cost must win by this margin
    lr_max_diff_px: int = 1  # SGBM disp12MaxDiff: left-right consistency, processing pixels
    pre_filter_cap: int = 31
    speckle_window_px: int = 80  # connected regions of fewer pixels are dropped (0: off)
    speckle_range_px: int = 2  # ... a region's disparity varies by at most this
    min_std: float = 2.0  # grey-level std below which a pixel is textureless ...
    texture_px: int = 3  # ... over this window (smaller than the block: less edge fattening)
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY
    sigma_disparity_px: float = 0.3  # 1-sigma disparity noise (processing pixels) for sigmas

    def __post_init__(self) -> None:
        if not 0.1 <= self.scale <= 1.0:
            raise ValueError(f"DenseParams.scale must be in [0.1, 1], got {self.scale}")
        if self.block_px < 1 or self.block_px % 2 == 0:
            raise ValueError(f"DenseParams.block_px must be odd and >= 1, got {self.block_px}")
        if not 0.0 < self.p1_per_px < self.p2_per_px:
            raise ValueError("DenseParams needs 0 < p1_per_px < p2_per_px")
        if self.texture_px < 1 or self.texture_px % 2 == 0:
            raise ValueError(f"DenseParams.texture_px must be odd, got {self.texture_px}")
        if self.min_std < 0 or self.sigma_disparity_px <= 0:
            raise ValueError("DenseParams: min_std must be >= 0 and sigma_disparity_px > 0")


@dataclass(frozen=True, eq=False)
class Rectification:
    """A rectified pair at a processing scale: rotations, shared K, baseline, canvas size.

    `R1` / `R2` take left / right camera-frame coordinates to the rectified frames; `K_rect`
    (processing pixels) is shared; `baseline_m` = B; `canvas_px` = (w, h) of the rectified
    canvas holding the whole left image; `K_left` / `K_right` are the cameras' K at the
    processing scale (the distortion coefficients do not change with scale).
    """

    left: Camera
    right: Camera
    image_size_px: tuple[int, int]  # full-size (w, h) of the source images
    scale_xy: tuple[float, float]
    proc_size_px: tuple[int, int]
    K_left: Array
    K_right: Array
    R1: Array
    R2: Array
    K_rect: Array
    baseline_m: float
    canvas_px: tuple[int, int]

    @property
    def f_px(self) -> float:
        """Rectified focal length, processing pixels."""
        return float(self.K_rect[0, 0])

    @property
    def fb_px_m(self) -> float:
        """f B (pixel metres): disparity = fb / depth."""
        return self.f_px * self.baseline_m

    def disparity_at(self, depth_m: float) -> float:
        """Disparity (processing px) of a point at rectified depth `depth_m` (m)."""
        return self.fb_px_m / depth_m

    @property
    def R_gcs_from_rect(self) -> Array:
        """Rotation taking rectified left-frame vectors to GCS, R_left^T R1^T."""
        R: Array = self.left.R.T @ self.R1.T
        return R

    def rect_from_gcs(self, X_gcs: Array) -> tuple[Array, Array]:
        """(rectified canvas pixels (N, 2), rectified depth (N,)) of GCS points (N, 3)."""
        X = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3)
        x_rect = (X @ self.left.R.T + self.left.t) @ self.R1.T
        z = x_rect[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = x_rect[:, :2] / z[:, None] * self.f_px + self.K_rect[:2, 2]
        return uv, z

    def left_pixels(self, uv_rect: Array) -> Array:
        """Full-size original left-image pixels (N, 2) of rectified canvas pixels (N, 2)."""
        uv = np.asarray(uv_rect, dtype=np.float64).reshape(-1, 2)
        rays = np.column_stack(
            [(uv - self.K_rect[:2, 2]) / self.f_px, np.ones(uv.shape[0], dtype=np.float64)]
        )
        x_cam = rays @ self.R1  # R1^T applied to each row
        xn = x_cam[:, :2] / x_cam[:, 2:3]
        xd = distort_normalized(xn, self.left.dist)
        K = self.left.K
        u = K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2]
        v = K[1, 1] * xd[:, 1] + K[1, 2]
        return np.column_stack([u, v])


def _scaling(scale_xy: tuple[float, float]) -> Array:
    """Full-size pixel -> reduced pixel for cv2.INTER_AREA (pixel centres), 3x3."""
    sx, sy = scale_xy
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def rectify(
    left: Camera, right: Camera, image_size: tuple[int, int], scale: float = 0.5
) -> Rectification:
    """Rectified geometry of a camera pair (GCS) for images of `image_size` (w, h), reduced.

    ValueError when the baseline is degenerate or the left camera is not on the left.
    """
    w, h = image_size
    if w < 8 or h < 8:
        raise ValueError(f"image size {image_size} is too small for dense stereo")
    pw, ph = max(round(w * scale), 8), max(round(h * scale), 8)
    scale_xy = (pw / w, ph / h)
    S = _scaling(scale_xy)
    K_l, K_r = S @ left.K, S @ right.K
    R = right.R @ left.R.T
    T = right.t - R @ left.t
    if not np.linalg.norm(T) > 1e-6:
        raise ValueError("the two cameras share their optical centre: no baseline")
    R1_raw, R2_raw, _, _, _, _, _ = cv2.stereoRectify(
        K_l, left.dist, K_r, right.dist, (pw, ph), R, T.reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1,
    )  # fmt: skip
    R1: Array = np.asarray(R1_raw, dtype=np.float64)
    R2: Array = np.asarray(R2_raw, dtype=np.float64)
    T_rect = R2 @ T
    B = -float(T_rect[0])
    if abs(T_rect[0]) < abs(T_rect[1]):
        raise ValueError("the baseline is more vertical than horizontal: not a side-by-side pair")
    if not B > 0:
        raise ValueError("the left camera lies to the right of the right camera: swap them")
    if float(np.hypot(T_rect[1], T_rect[2])) > _MAX_BASELINE_TILT * float(np.linalg.norm(T)):
        raise ValueError("rectification failed: the baseline is not along the rectified x axis")
    f = float(max(K_l[0, 0], K_l[1, 1], K_r[0, 0], K_r[1, 1]))
    # the canvas holds the whole rectified left image (its border, sampled)
    edge = np.concatenate(
        [
            np.column_stack([np.linspace(0, pw - 1, 64), np.zeros(64)]),
            np.column_stack([np.linspace(0, pw - 1, 64), np.full(64, ph - 1.0)]),
            np.column_stack([np.zeros(64), np.linspace(0, ph - 1, 64)]),
            np.column_stack([np.full(64, pw - 1.0), np.linspace(0, ph - 1, 64)]),
        ]
    )
    P0 = np.array([[f, 0.0, 0.0], [0.0, f, 0.0], [0.0, 0.0, 1.0]])
    mapped = cv2.undistortPoints(edge.reshape(-1, 1, 2), K_l, left.dist, R=R1, P=P0)
    mapped = np.asarray(mapped, dtype=np.float64).reshape(-1, 2)
    lo = np.floor(mapped.min(axis=0))
    hi = np.ceil(mapped.max(axis=0))
    K_rect = np.array([[f, 0.0, -lo[0]], [0.0, f, -lo[1]], [0.0, 0.0, 1.0]])
    canvas = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
    return Rectification(
        left, right, (w, h), scale_xy, (pw, ph), K_l, K_r, R1, R2, K_rect, B, canvas
    )


@dataclass(frozen=True, eq=False)
class DenseCloud:
    """Dense disparities and GCS points over a region of the rectified canvas.

    Arrays are (h, w) of the ROI `roi_px` = (u0, v0, u1, v1) in canvas pixels: row r, column
    c is canvas pixel (u0 + c, v0 + r). `disparity_px` (processing px) and `X_gcs` (m) are NaN
    where `valid` is False. `textured` marks pixels whose block is textured, `in_view` those
    inside the left source image (the region a valid fraction is counted over).
    """

    rect: Rectification
    roi_px: Roi
    disparity_px: NDArray[np.float32]
    valid: NDArray[np.bool_]
    textured: NDArray[np.bool_]
    in_view: NDArray[np.bool_]
    X_gcs: NDArray[np.float32]
    max_disparity_px: float  # the largest disparity present (processing px)
    sgbm_s: float  # time of the cv2.StereoSGBM call alone (seconds)

    @property
    def valid_fraction(self) -> float:
        """Valid disparities over pixels inside the left image."""
        n = int(self.in_view.sum())
        return float(self.valid.sum()) / n if n else 0.0

    @property
    def textured_fraction(self) -> float:
        """Textured pixels over pixels inside the left image."""
        n = int(self.in_view.sum())
        return float((self.textured & self.in_view).sum()) / n if n else 0.0

    def canvas_uv(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> Array:
        """Canvas pixels (N, 2) of ROI array indices."""
        u0, v0, _, _ = self.roi_px
        return np.column_stack([cols + u0, rows + v0]).astype(np.float64)


def full_roi(rect: Rectification) -> Roi:
    """The whole rectified canvas as a region of interest."""
    return (0, 0, rect.canvas_px[0], rect.canvas_px[1])


def roi_of_points(rect: Rectification, X_gcs: Array, margin_px: int = 8) -> Roi | None:
    """The canvas region (clipped) covering GCS points in front of the camera; None if none."""
    uv, z = rect.rect_from_gcs(X_gcs)
    front = z > 0.1
    if not np.any(front):
        return None
    uv = uv[front]
    w, h = rect.canvas_px
    u0 = int(np.clip(math.floor(float(uv[:, 0].min())) - margin_px, 0, w))
    u1 = int(np.clip(math.ceil(float(uv[:, 0].max())) + margin_px + 1, 0, w))
    v0 = int(np.clip(math.floor(float(uv[:, 1].min())) - margin_px, 0, h))
    v1 = int(np.clip(math.ceil(float(uv[:, 1].max())) + margin_px + 1, 0, h))
    if u1 - u0 < 8 or v1 - v0 < 8:
        return None
    return (u0, v0, u1, v1)


def _gray(image: NDArray[np.uint8], what: str) -> Gray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValueError(f"{what} must be a uint8 image")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    if image.ndim == 3 and image.shape[2] == 1:
        return np.ascontiguousarray(image[..., 0])
    raise ValueError(f"{what} must be gray (h, w) or BGR (h, w, 3), got shape {image.shape}")


def reduce(image: NDArray[np.uint8], rect: Rectification, what: str = "image") -> Gray:
    """A frame (gray or BGR, full size) as gray at the processing scale (area averaging)."""
    gray = _gray(image, what)
    pw, ph = rect.proc_size_px
    w, h = rect.image_size_px
    if gray.shape != (h, w):
        raise ValueError(f"{what} is {gray.shape[1]}x{gray.shape[0]}, the calibration is {w}x{h}")
    if (pw, ph) == (w, h):
        return gray
    return np.asarray(cv2.resize(gray, (pw, ph), interpolation=cv2.INTER_AREA), dtype=np.uint8)


def _roi_maps(
    K_src: Array, dist: Array, R_rect: Array, K_rect: Array, roi: Roi
) -> tuple[NDArray[np.int16], NDArray[np.uint16]]:
    """Rectification maps of one camera for the canvas region `roi` only."""
    u0, v0, u1, v1 = roi
    K_roi = K_rect.copy()
    K_roi[0, 2] -= u0
    K_roi[1, 2] -= v0
    m1, m2 = cv2.initUndistortRectifyMap(
        K_src, dist, R_rect, K_roi, (u1 - u0, v1 - v0), cv2.CV_16SC2
    )
    return np.asarray(m1, dtype=np.int16), np.asarray(m2, dtype=np.uint16)


def _warp(
    gray: Gray, maps: tuple[NDArray[np.int16], NDArray[np.uint16]], block_px: int
) -> tuple[Gray, Gray]:
    """(rectified image, 255 where a whole block reads inside the source) of a reduced image.

    The image is extended by replication, so its edge is no contrast for SGBM to match; the
    mask keeps a block's reach away from the edge.
    """
    out = cv2.remap(gray, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = cv2.remap(
        np.full_like(gray, 255), maps[0], maps[1], cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT, borderValue=0,
    )  # fmt: skip
    reach = block_px + 2
    inside = cv2.erode(
        inside, np.ones((reach, reach), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0
    )
    return np.asarray(out, dtype=np.uint8), np.asarray(inside, dtype=np.uint8)


def _local_std(gray: Gray, block_px: int) -> NDArray[np.float32]:
    g = gray.astype(np.float32)
    mean = cv2.boxFilter(g, cv2.CV_32F, (block_px, block_px))
    mean_sq = cv2.boxFilter(g * g, cv2.CV_32F, (block_px, block_px))
    var = np.maximum(mean_sq - mean * mean, 0.0)
    return np.asarray(np.sqrt(var), dtype=np.float32)


def num_disparities(rect: Rectification, near_m: float) -> int:
    """SGBM's disparity count (a multiple of 16) reaching depth `near_m` (m)."""
    if not near_m > 0:
        raise ValueError(f"near depth must be positive, got {near_m}")
    d_max = rect.disparity_at(near_m)
    return max(16, int(math.ceil((d_max + 1.0) / 16.0)) * 16)


def sgbm_matcher(params: DenseParams, n_disp: int) -> cv2.StereoSGBM:
    """The configured cv2.StereoSGBM (disparities 0 .. n_disp - 1)."""
    b = params.block_px
    return cv2.StereoSGBM.create(
        minDisparity=0,
        numDisparities=n_disp,
        blockSize=b,
        P1=int(params.p1_per_px * b * b),
        P2=int(params.p2_per_px * b * b),
        disp12MaxDiff=params.lr_max_diff_px,
        preFilterCap=params.pre_filter_cap,
        uniquenessRatio=params.uniqueness_pct,
        speckleWindowSize=params.speckle_window_px,
        speckleRange=params.speckle_range_px,
        mode=params.mode,
    )


def dense_points(
    left_image: NDArray[np.uint8],
    right_image: NDArray[np.uint8],
    rect: Rectification,
    near_m: float,
    roi: Roi | None = None,
    params: DenseParams | None = None,
) -> DenseCloud:
    """Dense disparities and GCS points (m) of a pair (full-size gray or BGR) over `roi`.

    `near_m` bounds the largest disparity searched (rectified depth, metres); `roi` is a region
    of the rectified canvas (default: all of it).
    """
    p = params if params is not None else DenseParams()
    left_small = reduce(left_image, rect, "left image")
    right_small = reduce(right_image, rect, "right image")
    u0, v0, u1, v1 = roi if roi is not None else full_roi(rect)
    if not (0 <= u0 < u1 <= rect.canvas_px[0] and 0 <= v0 < v1 <= rect.canvas_px[1]):
        raise ValueError(f"region {roi} is not inside the rectified canvas {rect.canvas_px}")
    n_disp = num_disparities(rect, near_m)
    # the left extension gives the left edge of the region its matches; SGBM fills nothing there
    wide = (u0 - n_disp, v0, u1, v1)
    lmaps = _roi_maps(rect.K_left, rect.left.dist, rect.R1, rect.K_rect, wide)
    rmaps = _roi_maps(rect.K_right, rect.right.dist, rect.R2, rect.K_rect, wide)
    left_r, left_in = _warp(left_small, lmaps, p.block_px)
    right_r, right_in = _warp(right_small, rmaps, p.block_px)
    matcher = sgbm_matcher(p, n_disp)
    t0 = cv2.getTickCount()
    raw = matcher.compute(left_r, right_r)
    sgbm_s = (cv2.getTickCount() - t0) / cv2.getTickFrequency()
    raw = np.asarray(raw, dtype=np.int16)[:, n_disp:]
    disp: NDArray[np.float32] = raw.astype(np.float32) / np.float32(_DISP_SCALE)
    h, w = disp.shape
    in_view = left_in[:, n_disp:] > 0
    textured = _local_std(left_r, p.texture_px)[:, n_disp:] >= p.min_std
    valid = (raw > 0) & in_view & textured
    # the match u - d must read inside the right image
    u_match = np.arange(n_disp, n_disp + w, dtype=np.float32)[None, :] - disp
    idx = np.clip(np.rint(u_match), 0, right_in.shape[1] - 1).astype(np.intp)
    valid &= (u_match >= -0.5) & (right_in[np.arange(h)[:, None], idx] > 0)
    return cloud_from_disparity(rect, (u0, v0, u1, v1), disp, valid, textured, in_view, sgbm_s)


def cloud_from_disparity(
    rect: Rectification,
    roi: Roi,
    disparity_px: NDArray[np.float32],
    valid: NDArray[np.bool_],
    textured: NDArray[np.bool_] | None = None,
    in_view: NDArray[np.bool_] | None = None,
    sgbm_s: float = 0.0,
) -> DenseCloud:
    """A DenseCloud of disparities (processing px) over `roi`: GCS points of the valid ones.

    X_gcs = C + (B / d) M (u - cx, v - cy, f) with M = R_gcs_from_rect, per canvas pixel.
    """
    u0, v0, u1, v1 = roi
    h, w = v1 - v0, u1 - u0
    if disparity_px.shape != (h, w) or valid.shape != (h, w):
        raise ValueError(f"disparities {disparity_px.shape} do not fit the region {roi}")
    valid = valid & np.isfinite(disparity_px) & (disparity_px > 0)
    disp = np.where(valid, disparity_px, np.float32(np.nan)).astype(np.float32)
    M = rect.R_gcs_from_rect.astype(np.float32)
    du = (np.arange(u0, u1, dtype=np.float32) - np.float32(rect.K_rect[0, 2]))[None, :, None]
    dv = (np.arange(v0, v1, dtype=np.float32) - np.float32(rect.K_rect[1, 2]))[:, None, None]
    direction = du * M[:, 0] + dv * M[:, 1] + np.float32(rect.f_px) * M[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        scale_m = np.float32(rect.baseline_m) / disp
    X = np.asarray(
        direction * scale_m[..., None] + rect.left.center_gcs.astype(np.float32), dtype=np.float32
    )
    ones = np.ones((h, w), dtype=bool)
    return DenseCloud(
        rect,
        roi,
        disp,
        valid,
        textured if textured is not None else ones,
        in_view if in_view is not None else ones,
        X,
        float(np.nanmax(disp)) if np.any(valid) else 0.0,
        float(sgbm_s),
    )


def point_sigma_m(cloud: DenseCloud, sigma_disparity_px: float) -> NDArray[np.float32]:
    """1-sigma displacement (m, along the ray) of each valid point for a disparity noise (px).

    A point at disparity d moves by |X - C| sigma_d / d; NaN where invalid.
    """
    C = cloud.rect.left.center_gcs.astype(np.float32)
    dist = np.linalg.norm(cloud.X_gcs - C, axis=2)
    out: NDArray[np.float32] = (dist * sigma_disparity_px / cloud.disparity_px).astype(np.float32)
    return out
