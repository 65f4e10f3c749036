"""Tie points of a stereo pair: 2-D correspondences found across, not only along, the
calibration's epipolar curves.

The epipolar matcher searches the calibrated curve, so it cannot see how far the calibration
is off across it. Here each textured corner of the left frame is searched in a band about its
curve, a few pixels wide, so the right pixel lands where the scene puts it. The pairs feed
`geometry.relative_orientation`, which moves the calibration onto them.

Each corner is located by normalized cross-correlation over the band, kept only when its peak
is high and clearly above the next one, refined to subpixel by Lucas-Kanade (no pixel-locking
bias, unlike a parabola through the correlation peak) and checked back from right to left.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera
from towerwatch.vision.epipolar import epipolar_segment_px

Array = NDArray[np.float64]
Gray = NDArray[np.uint8]


@dataclass(frozen=True)
class TiePointParams:
    """Tunables of the tie-point search; the defaults suit 1920 x 1080 frames."""

    max_corners: int = 700
    min_distance_px: float = 20.0  # spread the corners over the frame
    min_corner_eig: float = 5e-4  # textured in both directions (cornerMinEigenVal, 7 px block)
    template_px: int = 21  # odd
    band_px: float = 14.0  # searched each side of the calibrated curve
    depth_range_m: tuple[float, float] = (12.0, 3000.0)  # left camera z
    min_score: float = 0.9  # ZNCC of the peak
    min_margin: float = 0.04  # the peak above the best score outside its neighbourhood
    peak_exclusion_px: int = 4  # that neighbourhood's half size
    max_refine_px: float = 1.5  # Lucas-Kanade may move the integer peak at most this far
    max_back_px: float = 0.3  # right -> left must come back this close

    def __post_init__(self) -> None:
        if self.template_px < 7 or self.template_px % 2 == 0:
            raise ValueError(f"template_px must be odd and >= 7, got {self.template_px}")
        near, far = self.depth_range_m
        if not 0.0 < near < far:
            raise ValueError(f"depth_range_m must have 0 < near < far, got {self.depth_range_m}")
        if self.band_px <= 0 or self.max_corners < 1:
            raise ValueError("band_px must be positive and max_corners at least 1")


@dataclass(frozen=True)
class TiePoints:
    """Corresponding pixels (raw, distorted), with what the search made of the corners."""

    uv_left: Array  # (n, 2)
    uv_right: Array  # (n, 2)
    score: Array  # (n,) ZNCC of each peak
    corners: int  # corners tried
    refused: dict[str, int]  # reason -> corners refused for it

    def __len__(self) -> int:
        return len(self.uv_left)


def _gray(image: NDArray[np.generic], what: str) -> Gray:
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    if a.ndim != 2 or a.dtype != np.uint8 or min(a.shape) < 32:
        raise ValueError(f"{what}: expected an 8-bit gray or BGR image, got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a)


def _corners(gray: Gray, p: TiePointParams, margin: int) -> NDArray[np.float32]:
    eig = cv2.cornerMinEigenVal(gray, 7, ksize=3)
    usable = (eig > p.min_corner_eig).astype(np.uint8)
    usable[:margin], usable[-margin:], usable[:, :margin], usable[:, -margin:] = 0, 0, 0, 0
    found = cv2.goodFeaturesToTrack(
        gray, p.max_corners, 1e-4, p.min_distance_px, mask=usable, blockSize=7
    )
    if found is None:
        return np.zeros((0, 2), np.float32)
    return np.asarray(found.reshape(-1, 2), dtype=np.float32)


def _band_peak(
    left: Gray, right: Gray, uv: NDArray[np.float32], curve: Array, p: TiePointParams
) -> tuple[tuple[float, float] | None, float, str]:
    """The integer peak of the template of uv within the band about curve, or a refusal."""
    half = p.template_px // 2
    h, w = right.shape
    u, v = int(round(float(uv[0]))), int(round(float(uv[1])))
    template = left[v - half : v + half + 1, u - half : u + half + 1]
    reach = p.band_px + half + 1
    u0 = max(0, int(np.floor(curve[:, 0].min() - reach)))
    u1 = min(w, int(np.ceil(curve[:, 0].max() + reach)) + 1)
    v0 = max(0, int(np.floor(curve[:, 1].min() - reach)))
    v1 = min(h, int(np.ceil(curve[:, 1].max() + reach)) + 1)
    if u1 - u0 < p.template_px + 2 or v1 - v0 < p.template_px + 2:
        return None, float("nan"), "band outside the right frame"
    window = right[v0:v1, u0:u1]
    scores = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)
    # Keep only the band: template centres within band_px of the curve.
    band = np.zeros(scores.shape, np.uint8)
    pts = np.round(curve - [u0 + half, v0 + half]).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(band, [pts], False, 1, thickness=int(2 * p.band_px + 1))
    scores = np.where(band > 0, np.nan_to_num(scores, nan=-1.0), -1.0)
    k = int(np.argmax(scores))
    pv, pu = divmod(k, scores.shape[1])
    best = float(scores[pv, pu])
    if best < p.min_score:
        return None, best, "no peak above min_score"
    e = p.peak_exclusion_px
    rest = scores.copy()
    rest[max(0, pv - e) : pv + e + 1, max(0, pu - e) : pu + e + 1] = -1.0
    if best - float(rest.max()) < p.min_margin:
        return None, best, "ambiguous: a second peak as high"
    if pu in (0, scores.shape[1] - 1) or pv in (0, scores.shape[0] - 1):
        return None, best, "peak at the edge of the band"
    return (float(u0 + half + pu), float(v0 + half + pv)), best, ""


def _refine(
    left: Gray,
    right: Gray,
    uv_l: NDArray[np.float32],
    uv_r0: NDArray[np.float32],
    p: TiePointParams,
) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.bool_]]:
    """Lucas-Kanade from the integer peaks, and back: (right pixels, moved ok, came back)."""
    win = (p.template_px, p.template_px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.001)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(
        left,
        right,
        uv_l.reshape(-1, 1, 2),
        uv_r0.reshape(-1, 1, 2).copy(),
        winSize=win,
        maxLevel=0,
        criteria=crit,
        flags=flags,
    )
    back, st2, _ = cv2.calcOpticalFlowPyrLK(
        right,
        left,
        fwd,
        uv_l.reshape(-1, 1, 2).copy(),
        winSize=win,
        maxLevel=0,
        criteria=crit,
        flags=flags,
    )
    fwd = np.asarray(fwd, dtype=np.float32).reshape(-1, 2)
    back = np.asarray(back, dtype=np.float32).reshape(-1, 2)
    moved = np.linalg.norm(fwd - uv_r0, axis=1) <= p.max_refine_px
    came_back = np.linalg.norm(back - uv_l, axis=1) <= p.max_back_px
    ok: NDArray[np.bool_] = np.asarray((st1.ravel() == 1) & moved, dtype=np.bool_)
    good: NDArray[np.bool_] = np.asarray(ok & (st2.ravel() == 1) & came_back, dtype=np.bool_)
    return fwd, ok, good


def find_tie_points(
    left_image: NDArray[np.generic],
    right_image: NDArray[np.generic],
    cam_left: Camera,
    cam_right: Camera,
    params: TiePointParams | None = None,
) -> TiePoints:
    """Tie points of a pair whose calibration (cam_left, cam_right) is roughly right: each
    right pixel is searched within `band_px` of its left corner's epipolar curve."""
    p = params if params is not None else TiePointParams()
    left, right = _gray(left_image, "left frame"), _gray(right_image, "right frame")
    if left.shape != right.shape:
        raise ValueError(f"the frames differ in size: {left.shape} and {right.shape}")
    half = p.template_px // 2
    corners = _corners(left, p, margin=half + 2)
    refused: dict[str, int] = {}
    uv_l: list[NDArray[np.float32]] = []
    uv_r0: list[tuple[float, float]] = []
    scores: list[float] = []
    for uv in corners:
        curve = epipolar_segment_px(
            cam_left, cam_right, (float(uv[0]), float(uv[1])), p.depth_range_m, step_px=4.0
        )
        if len(curve) < 2:
            refused["ray behind the right camera"] = (
                refused.get("ray behind the right camera", 0) + 1
            )
            continue
        peak, score, why = _band_peak(left, right, uv, curve, p)
        if peak is None:
            refused[why] = refused.get(why, 0) + 1
            continue
        uv_l.append(uv)
        uv_r0.append(peak)
        scores.append(score)
    if not uv_l:
        empty = np.zeros((0, 2))
        return TiePoints(empty, empty, np.zeros(0), len(corners), refused)
    a_l = np.asarray(uv_l, np.float32)
    a_r0 = np.asarray(uv_r0, np.float32)
    a_r, moved, good = _refine(left, right, a_l, a_r0, p)
    if int(np.sum(~moved)):
        refused["subpixel refinement diverged"] = int(np.sum(~moved))
    if int(np.sum(moved & ~good)):
        refused["not found back from the right"] = int(np.sum(moved & ~good))
    return TiePoints(
        a_l[good].astype(np.float64),
        a_r[good].astype(np.float64),
        np.asarray(scores)[good],
        len(corners),
        refused,
    )
