"""Synthetic observations of a scene: true cameras, clicked survey pixels, obstacle end points.

Everything is deterministic given a numpy Generator. Click noise is isotropic Gaussian with
`sigma_px` per axis; `distortion=True` uses each camera's `dist_example` coefficients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.ptz import R_from_pan_tilt
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.sim.scene import CameraSpec, Checkerboard, Scene

Array = NDArray[np.float64]


def camera_from_spec(spec: CameraSpec, distortion: bool = False) -> Camera:
    """The true Camera of a simulated dome (GCS -> pixels)."""
    K = np.array(
        [
            [spec.focal_px, 0.0, spec.principal_point_px[0]],
            [0.0, spec.focal_px, spec.principal_point_px[1]],
            [0.0, 0.0, 1.0],
        ]
    )
    R = R_from_pan_tilt(spec.pan_deg, spec.tilt_deg, spec.roll_deg)
    C = np.asarray(spec.position_gcs, dtype=np.float64)
    dist = np.asarray(spec.dist_example if distortion else spec.dist, dtype=np.float64)
    return Camera(K, dist, R, -R @ C)


def true_cameras(scene: Scene, distortion: bool = False) -> tuple[Camera, Camera]:
    """(left, right) true cameras of the scene."""
    return camera_from_spec(scene.left, distortion), camera_from_spec(scene.right, distortion)


def pole_markers(scene: Scene) -> list[tuple[str, str, Array]]:
    """(marker id, pole name, xyz_gcs) of every calibration marker; poles are named P{row}{col}.

    Rows count along y (away from the tower) and columns along x, both from 1.
    """
    out = []
    g = scene.poles
    for r, y in enumerate(g.y_m, start=1):
        for c, x in enumerate(g.x_m, start=1):
            pole = f"P{r}{c}"
            for j, h in enumerate(g.marker_heights_m, start=1):
                out.append((f"{pole}.{j}", pole, np.array([x, y, g.ground_z_m + h])))
    return out


def _observe(
    cam: Camera, X: Array, size: tuple[int, int], rng: np.random.Generator, sigma_px: float
) -> tuple[float, float] | None:
    """A noisy click of X, or None when X is behind the camera or outside the image."""
    if depth_m(cam, X)[0] <= 0:
        return None
    uv = project(cam, X)[0] + rng.normal(0.0, sigma_px, 2)
    w, h = size
    if not (0 <= uv[0] <= w - 1 and 0 <= uv[1] <= h - 1):
        return None
    return float(uv[0]), float(uv[1])


def simulate_survey(
    scene: Scene,
    rng: np.random.Generator,
    sigma_px: float = 0.5,
    distortion: bool = False,
    poles: set[str] | None = None,
) -> Survey:
    """A pole survey of the scene with clicked pixels; `poles` restricts it to some poles."""
    left, right = true_cameras(scene, distortion)
    pts = []
    for mid, pole, X in pole_markers(scene):
        if poles is not None and pole not in poles:
            continue
        uv_l = _observe(left, X, scene.image_size, rng, sigma_px)
        uv_r = _observe(right, X, scene.image_size, rng, sigma_px)
        xyz = (float(X[0]), float(X[1]), float(X[2]))
        pts.append(SurveyPoint(mid, xyz, uv_l, uv_r, pole))
    return Survey(scene.image_size, tuple(pts))


@dataclass(frozen=True)
class PointPair:
    """A true GCS point and its clicked pixels in both images."""

    id: str
    X_gcs: Array
    uv_left: Array
    uv_right: Array


def observe_points(
    scene: Scene,
    named_points: list[tuple[str, Array]],
    rng: np.random.Generator,
    sigma_px: float,
    distortion: bool = False,
) -> list[PointPair]:
    """Noisy pixel pairs of named GCS points (points must be visible in both images)."""
    left, right = true_cameras(scene, distortion)
    out = []
    for name, X in named_points:
        X = np.asarray(X, dtype=np.float64)
        uv_l = project(left, X)[0] + rng.normal(0.0, sigma_px, 2)
        uv_r = project(right, X)[0] + rng.normal(0.0, sigma_px, 2)
        out.append(PointPair(name, X, uv_l, uv_r))
    return out


def obstacle_end_points(scene: Scene) -> list[tuple[str, Array, Array]]:
    """(name, foot_gcs, top_gcs) of each obstacle."""
    out = []
    for ob in scene.obstacles:
        foot = np.asarray(ob.foot_gcs, dtype=np.float64)
        out.append((ob.name, foot, foot + np.array([0.0, 0.0, ob.height_m])))
    return out


def board_corners_gcs(board: Checkerboard) -> tuple[Array, Array]:
    """(object points (N, 3) in the board frame, same corners in GCS) of a board's inner corners.

    The board frame has x along the rows, y down the board, z = 0 on the board, origin at the
    first inner corner (top-left seen from the front), as OpenCV's calibration expects.
    """
    cols, rows = board.squares
    w, h = board.size_m
    sq_x, sq_y = w / cols, h / rows
    obj = np.array(
        [[i * sq_x, j * sq_y, 0.0] for j in range(1, rows) for i in range(1, cols)], dtype=float
    )
    # Board axes in GCS before rotation: x across (+x), y down (-z), normal toward the tower (-y).
    yaw, pitch = math.radians(board.yaw_deg), math.radians(board.pitch_deg)
    Rz = np.array(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    )
    Rx = np.array(
        [[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]]
    )
    axes = Rz @ Rx @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]]).T  # columns: bx, by, bn
    local = obj[:, :2] - np.array([w / 2, h / 2])  # from the board centre, x right, y down
    X = np.asarray(board.center_gcs) + local[:, :1] * axes[:, 0] + local[:, 1:2] * axes[:, 1]
    return obj, X
