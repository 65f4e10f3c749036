"""Changed regions of a current frame against a reference frame of the same, slightly turned camera.

A dome back at its preset has turned by a small rotation R_delta about its optical centre
(x_cam_now = R_delta @ x_cam_ref, see `vision.registration`), so static background moves by
the homography H = K R_delta K^-1 whatever its depth. The current frame is warped into the
reference frame's geometry with H (each reference pixel reads the current pixel H maps it to),
both are smoothed, and each pixel's difference is how far one frame's value lies outside the
range the other frame has within a pixel of it (largest channel, both ways), so sub-pixel
registration error and interpolation at edges do not count while anything new does. The
difference is thresholded relative to a robust noise estimate of the difference image
(median + k * 1.4826 * MAD, with a floor in grey levels); the mask is closed so thin members
of one object (a lattice mast) join into one region, split into connected components, and
small components are dropped. Regions are returned in CURRENT image pixels, largest first, so
callers can match them in that frame. Pixels the warped frame does not cover, next to either
frame's edge, or outside the caller's mask never count.

Lens distortion is ignored by the warp: it moves a pixel by the rotation's effect on the
distortion field only, far below a pixel for sub-degree drift and OpenCV's usual coefficients.
Images in, arrays out: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.vision.registration import rotation_homography

Array = NDArray[np.float64]
Mask = NDArray[np.uint8]

_NOISE_SAMPLE_STEP = 4  # the noise estimate reads every 4th pixel along both axes


@dataclass(frozen=True)
class ChangeParams:
    """Tuning of `changed_regions`; defaults suit 1920 x 1080 frames with 1-3 grey levels noise."""

    blur_px: float = 1.5  # Gaussian sigma applied to both frames before differencing
    tolerance_px: int = 1  # misalignment the difference tolerates (0: plain |difference|)
    k_mad: float = 8.0  # threshold = median + k_mad * 1.4826 * MAD of the difference image
    min_threshold: float = 16.0  # floor of the threshold, grey levels
    close_px: int = 9  # side of the closing element that joins thin members of one object
    border_px: int = 8  # pixels this close to either frame's edge never count
    min_area_px: int = 40  # smaller components are dropped (after closing)
    max_regions: int = 16  # at most this many regions, the largest

    def __post_init__(self) -> None:
        if self.blur_px < 0 or self.k_mad <= 0 or self.min_threshold < 0:
            raise ValueError("blur_px and min_threshold must be >= 0, k_mad > 0")
        if min(self.close_px, self.border_px, self.tolerance_px) < 0 or self.min_area_px < 1:
            raise ValueError("close_px, border_px, tolerance_px must be >= 0, min_area_px >= 1")
        if self.max_regions < 1:
            raise ValueError(f"max_regions must be >= 1, got {self.max_regions}")


@dataclass(frozen=True, eq=False)
class ChangedRegion:
    """One connected changed region, in current image pixels."""

    bbox_px: tuple[int, int, int, int]  # u0, v0, u1, v1 (exclusive ends), current image pixels
    area_px: int
    top_uv: tuple[float, float]  # highest point of the region, current image pixels
    mask: NDArray[np.uint8]  # full-size 0/255 mask of this region (current image)


def _check_bgr(image: object, what: str) -> NDArray[np.uint8]:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{what} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        raise ValueError(f"{what} must be a gray or BGR image, got shape {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"{what} is too small: shape {image.shape}")
    out: NDArray[np.uint8] = image
    return out


def _check_matrix(M: object, what: str) -> Array:
    arr = np.asarray(M, dtype=np.float64)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a finite 3x3 matrix, got shape {arr.shape}")
    return arr


def _blurred(image: NDArray[np.uint8], sigma_px: float) -> NDArray[np.uint8]:
    # uint8 throughout: OpenCV's 8-bit paths are several times faster than float ones, and
    # rounding (+-0.5 grey levels) is far below any threshold used here
    if sigma_px <= 0:
        return image
    return np.asarray(cv2.GaussianBlur(image, (0, 0), sigma_px), dtype=np.uint8)


def _outside_range(
    x: NDArray[np.uint8], lo: NDArray[np.uint8], hi: NDArray[np.uint8]
) -> NDArray[np.uint8]:
    """How far x lies outside [lo, hi], per pixel and channel (saturating uint8)."""
    return np.asarray(cv2.max(cv2.subtract(x, hi), cv2.subtract(lo, x)), dtype=np.uint8)


def _difference(a: NDArray[np.uint8], b: NDArray[np.uint8], tolerance_px: int) -> NDArray[np.uint8]:
    """Per-pixel largest channel difference of a and b, tolerating tolerance_px misalignment.

    With a tolerance, a pixel of one frame counts as changed only by how far it lies outside
    the range of the other frame's values within tolerance_px, taken both ways and the larger
    kept: sub-pixel registration error and interpolation at edges then cost nothing (an edge
    moved by less than the tolerance stays inside the range both ways), while an object that
    appeared, even one a pixel thin, stands far outside anything the reference had nearby.
    """
    if tolerance_px <= 0:
        d = np.asarray(cv2.absdiff(a, b), dtype=np.uint8)
    else:
        k = np.ones((2 * tolerance_px + 1, 2 * tolerance_px + 1), np.uint8)
        lo_b, hi_b = np.asarray(cv2.erode(b, k), np.uint8), np.asarray(cv2.dilate(b, k), np.uint8)
        lo_a, hi_a = np.asarray(cv2.erode(a, k), np.uint8), np.asarray(cv2.dilate(a, k), np.uint8)
        d_ab = _outside_range(a, lo_b, hi_b)
        d_ba = _outside_range(b, lo_a, hi_a)
        d = np.asarray(cv2.max(d_ab, d_ba), dtype=np.uint8)
    if d.ndim == 2:
        return d
    out = d[..., 0]
    for c in range(1, d.shape[2]):
        out = np.asarray(cv2.max(out, d[..., c]), dtype=np.uint8)
    return np.ascontiguousarray(out)


def _threshold(diff: NDArray[np.uint8], usable: Mask, params: ChangeParams) -> float:
    """The change threshold: median + k * 1.4826 * MAD of a sample of usable pixels, floored."""
    step = _NOISE_SAMPLE_STEP
    sample = diff[::step, ::step][usable[::step, ::step] > 0].astype(np.float32)
    if sample.size == 0:
        return float("inf")
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med)))
    return max(params.min_threshold, med + params.k_mad * 1.4826 * mad)


def _top_point(mask: Mask, bbox: tuple[int, int, int, int]) -> tuple[float, float]:
    """The highest point of a region: the middle of its top row's pixels."""
    u0, v0, u1, _ = bbox
    cols = np.flatnonzero(mask[v0, u0:u1])
    return float(u0 + 0.5 * (cols[0] + cols[-1])), float(v0)


def changed_regions(
    reference_bgr: NDArray[np.uint8],
    current_bgr: NDArray[np.uint8],
    K: Array,
    R_delta: Array,
    mask: NDArray[np.uint8] | None = None,
    params: ChangeParams | None = None,
) -> list[ChangedRegion]:
    """Regions (current image pixels) where the current frame differs from the reference.

    `K` is the reference camera's matrix, `R_delta` the rotation x_cam_now = R_delta x_cam_ref;
    `mask` (reference image pixels, nonzero = watched, e.g. ReferenceFrame.mask) limits where
    changes count. Largest region first, at most params.max_regions.
    """
    p = params if params is not None else ChangeParams()
    ref = _check_bgr(reference_bgr, "reference_bgr")
    cur = _check_bgr(current_bgr, "current_bgr")
    if ref.shape != cur.shape:
        raise ValueError(f"reference and current frames differ: {ref.shape} and {cur.shape}")
    H = rotation_homography(_check_matrix(K, "K"), _check_matrix(R_delta, "R_delta"))
    h, w = ref.shape[:2]
    if mask is not None:
        if not isinstance(mask, np.ndarray) or mask.shape[:2] != (h, w) or mask.ndim != 2:
            shape = getattr(mask, "shape", None)
            raise ValueError(f"mask must be a {h} x {w} single-channel array, got {shape}")

    size = (w, h)
    # reference pixel x reads current pixel H x: WARP_INVERSE_MAP takes H as dst -> src
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    ref_f = _blurred(ref, p.blur_px)
    cur_f = _blurred(cur, p.blur_px)
    warped = np.asarray(cv2.warpPerspective(cur_f, H, size, flags=flags), dtype=np.uint8)
    # usable: inside the warped current frame and the reference, away from both edges (where
    # the blur saw past the frame) by border_px
    inner = np.zeros((h, w), np.uint8)
    b = p.border_px
    inner[b : h - b, b : w - b] = 255
    usable = np.asarray(
        cv2.warpPerspective(inner, H, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP),
        dtype=np.uint8,
    )
    usable = np.asarray(cv2.min(usable, inner), dtype=np.uint8)
    if mask is not None:
        usable[mask == 0] = 0

    diff = _difference(ref_f, warped, p.tolerance_px)
    threshold = _threshold(diff, usable, p)
    changed = np.where(diff > threshold, usable, np.uint8(0)).astype(np.uint8)
    if p.close_px > 1:
        element = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (p.close_px, p.close_px))
        changed = np.asarray(cv2.morphologyEx(changed, cv2.MORPH_CLOSE, element), dtype=np.uint8)
        changed[usable == 0] = 0
    # back to the current frame: a current pixel x shows what reference pixel H^-1 x showed
    changed_now = np.asarray(cv2.warpPerspective(changed, H, size, flags=cv2.INTER_NEAREST))
    return _components(changed_now.astype(np.uint8), p)


def _components(changed: Mask, p: ChangeParams) -> list[ChangedRegion]:
    """Connected components of a 0/255 mask as regions, largest first, tiny ones dropped."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(changed, connectivity=8)
    order = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= p.min_area_px]
    order.sort(key=lambda i: -int(stats[i, cv2.CC_STAT_AREA]))
    regions = []
    for i in order[: p.max_regions]:
        u0, v0 = int(stats[i, cv2.CC_STAT_LEFT]), int(stats[i, cv2.CC_STAT_TOP])
        bbox = (
            u0,
            v0,
            u0 + int(stats[i, cv2.CC_STAT_WIDTH]),
            v0 + int(stats[i, cv2.CC_STAT_HEIGHT]),
        )
        region_mask = (labels == i).astype(np.uint8) * 255
        regions.append(
            ChangedRegion(
                bbox_px=bbox,
                area_px=int(stats[i, cv2.CC_STAT_AREA]),
                top_uv=_top_point(region_mask, bbox),
                mask=region_mask,
            )
        )
    return regions
