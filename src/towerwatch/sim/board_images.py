"""Synthetic images of a checkerboard seen by a Camera, with the true corner pixels, for tests.

The board frame is OpenCV's: x along a row of inner corners, y down the board, z = 0 on the
board, origin at the first inner corner (top-left seen from the front); `pattern` is
(cols, rows) of inner corners, so the board has (cols + 1) x (rows + 1) squares and a white
border around them. A board pose maps board points to the world (the camera's "GCS", here a lab
frame): X_world = R_world_from_board @ X_board + t_world_from_board.

Rendering warps a sharp board texture into a supersampled ideal (distortion-free) image with the
board's homography K [r1 r2 t], averages it down (anti-aliasing), applies the camera's lens
distortion by remapping when it has any, and adds Gaussian sensor noise from a seeded Generator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import RectBivariateSpline

from towerwatch.geometry.camera import Camera, depth_m, project, undistort_pixels

Array = NDArray[np.float64]
Image = NDArray[np.uint8]


def board_points(pattern: tuple[int, int], square_m: float) -> Array:
    """Inner corners (cols * rows, 3) in the board frame, metres, row by row from top-left."""
    cols, rows = pattern
    return np.array(
        [[i * square_m, j * square_m, 0.0] for j in range(rows) for i in range(cols)],
        dtype=np.float64,
    )


def board_outline(pattern: tuple[int, int], square_m: float, border_squares: float) -> Array:
    """The 4 outer corners (4, 3) of the board including its white border, board frame, metres."""
    cols, rows = pattern
    m = (1.0 + border_squares) * square_m
    x0, y0, x1, y1 = -m, -m, (cols - 1) * square_m + m, (rows - 1) * square_m + m
    return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])


def board_texture(
    pattern: tuple[int, int],
    px_per_square: int,
    border_squares: float,
    black: int = 25,
    white: int = 230,
) -> Image:
    """The board image (uint8): (cols + 1) x (rows + 1) squares, black first, inside a border."""
    cols, rows = pattern
    border_px = round(border_squares * px_per_square)
    j, i = np.mgrid[0 : (rows + 1) * px_per_square, 0 : (cols + 1) * px_per_square]
    squares = np.where(((i // px_per_square) + (j // px_per_square)) % 2 == 0, black, white)
    padded: Image = np.pad(squares.astype(np.uint8), border_px, constant_values=white)
    return padded


def _texture_to_board(pattern_square_m: float, px_per_square: int, border_squares: float) -> Array:
    """3x3 map from texture pixels (OpenCV centres) to board-frame metres (x, y, 1)."""
    s = pattern_square_m / px_per_square
    origin = -(1.0 + round(border_squares * px_per_square) / px_per_square) * pattern_square_m
    return np.array([[s, 0.0, origin + 0.5 * s], [0.0, s, origin + 0.5 * s], [0.0, 0.0, 1.0]])


def board_homography(cam: Camera, R_world_from_board: Array, t_world_from_board: Array) -> Array:
    """3x3 homography from board-plane metres (x, y, 1) to ideal (undistorted) pixels."""
    R = cam.R @ R_world_from_board
    t = cam.R @ t_world_from_board + cam.t
    return np.asarray(cam.K @ np.column_stack([R[:, 0], R[:, 1], t]), dtype=np.float64)


def render_board(
    cam: Camera,
    image_size: tuple[int, int],
    pattern: tuple[int, int],
    square_m: float,
    R_world_from_board: Array,
    t_world_from_board: Array,
    rng: np.random.Generator,
    *,
    noise_sigma: float = 2.0,
    border_squares: float = 1.0,
    supersample: int = 4,
    px_per_square: int = 96,
    background: int = 120,
    blur_sigma_px: float = 1.0,
) -> Image:
    """Grayscale uint8 image (height, width) of the board at a pose, as `cam` sees it."""
    width, height = image_size
    tex = board_texture(pattern, px_per_square, border_squares)
    H_board = board_homography(cam, R_world_from_board, t_world_from_board)
    ss = supersample
    # ideal-image pixel u -> supersampled pixel ss*u + (ss-1)/2 (same area, OpenCV centres)
    S = np.array([[ss, 0.0, (ss - 1) / 2.0], [0.0, ss, (ss - 1) / 2.0], [0.0, 0.0, 1.0]])
    H = S @ H_board @ _texture_to_board(square_m, px_per_square, border_squares)
    hi = cv2.warpPerspective(
        tex,
        H,
        (width * ss, height * ss),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=background,
    )
    ideal = cv2.resize(hi.astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
    if blur_sigma_px > 0:  # the lens's point spread: real edges are never one pixel sharp
        ideal = cv2.GaussianBlur(ideal, (0, 0), blur_sigma_px)
    if np.any(cam.dist):
        map_u, map_v = _ideal_from_distorted_maps(cam, image_size)
        ideal = cv2.remap(
            ideal,
            map_u,
            map_v,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=background,
        )
    noisy = np.asarray(ideal, dtype=np.float64) + rng.normal(0.0, noise_sigma, ideal.shape)
    out: Image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return out


def _ideal_from_distorted_maps(
    cam: Camera, image_size: tuple[int, int], step_px: int = 8
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """cv2.remap maps: for each (distorted) pixel, where the ideal image has it.

    The undistortion is solved on a grid every `step_px` pixels and interpolated by bicubic
    splines (the map is smooth; the interpolation error is far below a thousandth of a pixel).
    """
    width, height = image_size
    us = np.unique(np.append(np.arange(0, width, step_px), width - 1)).astype(np.float64)
    vs = np.unique(np.append(np.arange(0, height, step_px), height - 1)).astype(np.float64)
    gu, gv = np.meshgrid(us, vs)
    src = undistort_pixels(cam, np.column_stack([gu.ravel(), gv.ravel()]))
    maps = []
    for k in (0, 1):
        spline = RectBivariateSpline(vs, us, src[:, k].reshape(len(vs), len(us)))
        full = spline(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64))
        maps.append(np.asarray(full, dtype=np.float32))
    return maps[0], maps[1]


def true_corners(
    cam: Camera,
    pattern: tuple[int, int],
    square_m: float,
    R_world_from_board: Array,
    t_world_from_board: Array,
) -> Array:
    """True pixels (cols * rows, 2) of the inner corners, in `board_points` order."""
    X = board_points(pattern, square_m) @ R_world_from_board.T + t_world_from_board
    return project(cam, X)


@dataclass(frozen=True)
class LabRig:
    """Two cameras in a lab frame = the left camera's frame (WCS), and their image size."""

    left: Camera
    right: Camera
    image_size: tuple[int, int]
    converge_m: float


def lab_rig(
    focal_left_px: float = 2400.0,
    focal_right_px: float = 2450.0,
    baseline_m: float = 0.5,
    converge_m: float = 4.0,
    image_size: tuple[int, int] = (1920, 1080),
    dist_left: tuple[float, ...] = (0.0,) * 5,
    dist_right: tuple[float, ...] = (0.0,) * 5,
) -> LabRig:
    """A stereo pair on a lab bench, in the left camera's frame, both looking at one point.

    The right camera stands `baseline_m` along +x, toed in to meet the left optical axis at
    `converge_m`; principal points sit a few pixels off the image centre.
    """
    w, h = image_size

    def K(f: float, du: float, dv: float) -> Array:
        return np.array([[f, 0.0, (w - 1) / 2 + du], [0.0, f, (h - 1) / 2 + dv], [0.0, 0, 1]])

    left = Camera(K(focal_left_px, 3.5, -2.0), np.asarray(dist_left, dtype=np.float64))
    yaw = math.atan2(baseline_m, converge_m)
    # camera-from-world rotation: look along +z turned by -yaw about the (down) y axis
    c, s = math.cos(yaw), math.sin(yaw)
    R_right = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    C_right = np.array([baseline_m, 0.0, 0.0])
    right = Camera(
        K(focal_right_px, -4.0, 2.5),
        np.asarray(dist_right, dtype=np.float64),
        R_right,
        -R_right @ C_right,
    )
    return LabRig(left, right, image_size, converge_m)


@dataclass(frozen=True)
class BoardPose:
    """A board pose in the lab frame and the true inner-corner pixels in both cameras."""

    name: str
    R_world_from_board: Array
    t_world_from_board: Array
    uv_left: Array
    uv_right: Array


def _inside(cam: Camera, X: Array, image_size: tuple[int, int], margin_px: float) -> bool:
    """Whether all points are in front of the camera and inside the image with a margin."""
    if np.any(depth_m(cam, X) <= 0.1):
        return False
    uv = project(cam, X)
    w, h = image_size
    return bool(
        np.all(uv >= margin_px)
        and np.all(uv[:, 0] <= w - 1 - margin_px)
        and np.all(uv[:, 1] <= h - 1 - margin_px)
    )


def random_board_poses(
    rig: LabRig,
    n: int,
    rng: np.random.Generator,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.1,
    *,
    distance_m: tuple[float, float] = (2.0, 6.0),
    min_tilt_deg: float = 15.0,
    max_tilt_deg: float = 40.0,
    max_roll_deg: float = 15.0,
    border_squares: float = 1.0,
    margin_px: float = 12.0,
    max_tries: int = 20000,
) -> list[BoardPose]:
    """`n` seeded board poses at lab range that both cameras see whole (border included)."""
    cols, rows = pattern
    centre_board = np.array([(cols - 1) * square_m / 2, (rows - 1) * square_m / 2, 0.0])
    outline = board_outline(pattern, square_m, border_squares)
    poses: list[BoardPose] = []
    for _ in range(max_tries):
        if len(poses) == n:
            return poses
        d = rng.uniform(*distance_m)
        # aim around the convergence point; the lateral spread grows with distance
        centre = np.array([rng.uniform(-0.12, 0.12) * d, rng.uniform(-0.08, 0.08) * d, d])
        # tilt by min_tilt..max_tilt about a random in-plane axis: frontal boards tell nothing
        tilt = math.radians(rng.uniform(min_tilt_deg, max_tilt_deg))
        azimuth = rng.uniform(0.0, 2.0 * math.pi)
        roll = math.radians(rng.uniform(-max_roll_deg, max_roll_deg))
        axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        R = _rot_axis(axis, tilt) @ _rot_z(roll)
        t = centre - R @ centre_board
        X_out = outline @ R.T + t
        if not (
            _inside(rig.left, X_out, rig.image_size, margin_px)
            and _inside(rig.right, X_out, rig.image_size, margin_px)
        ):
            continue
        uv_l = true_corners(rig.left, pattern, square_m, R, t)
        uv_r = true_corners(rig.right, pattern, square_m, R, t)
        poses.append(BoardPose(f"pose{len(poses):02d}", R, t, uv_l, uv_r))
    if len(poses) < n:
        raise RuntimeError(
            f"found only {len(poses)} of {n} board poses visible to both cameras in "
            f"{max_tries} tries: widen distance_m or shrink the board"
        )
    return poses


def _rot_axis(axis: Array, angle: float) -> Array:
    """Rotation by `angle` radians about the unit `axis` (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    R: Array = np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
    return R


def _rot_z(a: float) -> Array:
    """Rotation by `a` radians about z."""
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


@dataclass(frozen=True)
class BoardImagePair:
    """A rendered left/right image pair of one board pose, with the true corner pixels."""

    pose: BoardPose
    left: Image
    right: Image


def lab_image_pairs(
    rig: LabRig,
    n: int,
    rng: np.random.Generator,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.1,
    *,
    noise_sigma: float = 2.0,
    distance_m: tuple[float, float] = (2.0, 6.0),
    supersample: int = 4,
) -> list[BoardImagePair]:
    """`n` rendered image pairs of a board at seeded lab-range poses, with true corners."""
    poses = random_board_poses(rig, n, rng, pattern, square_m, distance_m=distance_m)
    out = []
    for p in poses:
        images = [
            render_board(
                cam,
                rig.image_size,
                pattern,
                square_m,
                p.R_world_from_board,
                p.t_world_from_board,
                rng,
                noise_sigma=noise_sigma,
                supersample=supersample,
            )
            for cam in (rig.left, rig.right)
        ]
        out.append(BoardImagePair(p, images[0], images[1]))
    return out
