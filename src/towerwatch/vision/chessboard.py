"""Checkerboard inner-corner detection with sub-pixel refinement (images in, arrays out).

`pattern` is (cols, rows) of inner corners, OpenCV's `patternSize`. Corners come back row by
row, `cols` per row, in pixels (u right, v down, (0, 0) the centre of the top-left pixel), the
first corner the one nearest the image's top-left: the same order in a left and a right image
of one board, and the order of `board_object_points`.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.errors import InputError

Array = NDArray[np.float64]

_CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE  # cornerSubPix refines afterwards
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
_CLASSIC_MAX_SIDE_PX = 800


def _check_pattern(pattern: tuple[int, int]) -> tuple[int, int]:
    """(cols, rows) as ints; InputError unless both are at least 3."""
    if len(pattern) != 2:
        raise InputError(f"pattern must be (cols, rows) of inner corners, got {pattern!r}")
    cols, rows = int(pattern[0]), int(pattern[1])
    if cols < 3 or rows < 3 or (cols, rows) != tuple(pattern):
        raise InputError(f"pattern needs at least 3 x 3 inner corners, got {pattern!r}")
    return cols, rows


def board_object_points(pattern: tuple[int, int], square_m: float) -> Array:
    """Inner corners (cols * rows, 3) in the board frame (metres, z = 0), row by row.

    >>> board_object_points((3, 3), 0.5)[[0, 1, 3, 8]].tolist()
    [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0], [1.0, 1.0, 0.0]]
    """
    cols, rows = _check_pattern(pattern)
    if not (np.isfinite(square_m) and square_m > 0):
        raise InputError(f"square size must be a positive number of metres, got {square_m!r}")
    j, i = np.mgrid[0:rows, 0:cols]
    xy = np.column_stack([i.ravel(), j.ravel()]).astype(np.float64) * float(square_m)
    return np.column_stack([xy, np.zeros(cols * rows)])


def as_gray_u8(image: NDArray[np.generic]) -> NDArray[np.uint8]:
    """An 8-bit single-channel view of a grayscale, BGR or BGRA image (others are rescaled)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or img.size == 0:
        raise InputError(f"expected a grayscale or colour image, got an array of shape {img.shape}")
    if img.dtype != np.uint8:
        f = img.astype(np.float64)
        lo, hi = float(np.min(f)), float(np.max(f))
        f = (f - lo) * (255.0 / (hi - lo)) if hi > lo else np.zeros_like(f)
        img = np.clip(np.rint(f), 0, 255)
    out: NDArray[np.uint8] = np.ascontiguousarray(img, dtype=np.uint8)
    return out


def _spacing_px(grid: Array) -> float:
    """Smallest distance between neighbouring corners of a (rows, cols, 2) grid, pixels."""
    d_row = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    d_col = np.linalg.norm(np.diff(grid, axis=0), axis=2)
    return float(min(d_row.min(), d_col.min()))


def _canonical_order(corners: Array, cols: int, rows: int) -> Array:
    """Corners re-ordered so rows run right and down as on the board's face, first top-left.

    Seen from its front, the board's x (along a row) and y (down) keep the image's handedness;
    a detector may return the grid mirrored or turned by 180 degrees, which left and right
    images would then disagree on. Of the two orders left, the first corner is the one nearer
    the image's top-left.
    """
    grid = corners.reshape(rows, cols, 2)
    a = grid[0, -1] - grid[0, 0]  # along the first row
    b = grid[-1, 0] - grid[0, 0]  # down the first column
    if a[0] * b[1] - a[1] * b[0] < 0:
        grid = grid[::-1, :]
    if float(np.sum(grid[-1, -1])) < float(np.sum(grid[0, 0])):
        grid = grid[::-1, ::-1]
    return np.ascontiguousarray(grid.reshape(-1, 2))


def _is_saddle_grid(gray: NDArray[np.uint8], corners: Array, cols: int, rows: int) -> bool:
    """Whether every corner has dark and bright squares in alternation around it.

    Guards against detectors that extend the grid onto the white border: the four square
    centres around each corner (half a step along both grid directions) must alternate with a
    contrast of at least a third of the board's.
    """
    grid = corners.reshape(rows, cols, 2)
    step_row = np.asarray(np.gradient(grid, axis=1), dtype=np.float64)
    step_col = np.asarray(np.gradient(grid, axis=0), dtype=np.float64)
    size = max(1, int(0.2 * _spacing_px(grid)))
    h, w = gray.shape
    samples = np.zeros((rows, cols, 4))
    for k, (sa, sb) in enumerate(((1, 1), (-1, -1), (1, -1), (-1, 1))):
        centres = grid + 0.5 * (sa * step_row + sb * step_col)
        for r in range(rows):
            for c in range(cols):
                u, v = centres[r, c]
                if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
                    return False
                patch = cv2.getRectSubPix(gray, (size, size), (float(u), float(v)))
                samples[r, c, k] = float(np.mean(patch))
    board_contrast = float(np.percentile(samples, 95) - np.percentile(samples, 5))
    if board_contrast <= 0:
        return False
    same_a, same_b = samples[..., 0], samples[..., 1]  # one diagonal
    other_a, other_b = samples[..., 2], samples[..., 3]  # the other diagonal
    lo_1, hi_1 = np.minimum(same_a, same_b), np.maximum(same_a, same_b)
    lo_2, hi_2 = np.minimum(other_a, other_b), np.maximum(other_a, other_b)
    gap = np.maximum(lo_2 - hi_1, lo_1 - hi_2)  # > 0 when the diagonals separate
    return bool(np.all(gap > board_contrast / 3.0))


def find_corners(image: NDArray[np.generic], pattern: tuple[int, int]) -> Array | None:
    """Inner-corner pixels (cols * rows, 2), refined to sub-pixel, or None without a whole board."""
    cols, rows = _check_pattern(pattern)
    gray = as_gray_u8(image)
    for detector in (_classic, _sector_based):  # the second only when the first fails
        corners = detector(gray, cols, rows)
        if corners is not None and _is_saddle_grid(gray, corners, cols, rows):
            return _canonical_order(corners, cols, rows)
    return None


def _refine(gray: NDArray[np.uint8], corners: Array, cols: int, rows: int) -> Array | None:
    """cv2.cornerSubPix with a window under half a square; None for corners off the image."""
    h, w = gray.shape
    if not (
        np.all(np.isfinite(corners))
        and np.all(corners >= 0)
        and np.all(corners[:, 0] <= w - 1)
        and np.all(corners[:, 1] <= h - 1)
    ):
        return None
    pts = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    half = int(np.clip(round(0.35 * _spacing_px(corners.reshape(rows, cols, 2))), 2, 11))
    refined = cv2.cornerSubPix(gray, pts, (half, half), (-1, -1), _SUBPIX_CRITERIA)
    out = np.asarray(refined, dtype=np.float64).reshape(-1, 2)
    return out if np.all(np.isfinite(out)) else None


def _classic(gray: NDArray[np.uint8], cols: int, rows: int) -> Array | None:
    """cv2.findChessboardCorners on a reduced copy, refined at full resolution, or None.

    The classic detector's quad linking takes tens of seconds on a large image that shows a
    board of another size or none; at most `_CLASSIC_MAX_SIDE_PX` it answers in well under one.
    Boards too small for the reduced copy are left to the sector-based detector.
    """
    h, w = gray.shape
    scale = min(1.0, _CLASSIC_MAX_SIDE_PX / max(h, w))
    small = (
        gray
        if scale == 1.0
        else cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    )
    found, raw = cv2.findChessboardCorners(small, (cols, rows), flags=_CLASSIC_FLAGS)
    if not found or raw is None or len(raw) != cols * rows:
        return None
    sx, sy = w / small.shape[1], h / small.shape[0]
    uv_small = np.asarray(raw, dtype=np.float64).reshape(-1, 2)
    # pixel centres: full-resolution u = (u_small + 0.5) * sx - 0.5
    uv = np.column_stack([(uv_small[:, 0] + 0.5) * sx - 0.5, (uv_small[:, 1] + 0.5) * sy - 0.5])
    return _refine(gray, uv, cols, rows)


def _sector_based(gray: NDArray[np.uint8], cols: int, rows: int) -> Array | None:
    """cv2.findChessboardCornersSB refined to sub-pixel, or None."""
    found, raw = cv2.findChessboardCornersSB(gray, (cols, rows), flags=_SB_FLAGS)
    if not found or raw is None or len(raw) != cols * rows:
        return None
    return _refine(gray, np.asarray(raw, dtype=np.float64).reshape(-1, 2), cols, rows)
