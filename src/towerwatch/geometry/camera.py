"""Pinhole camera with OpenCV's 5-coefficient distortion, in the frames of CONTRACTS.md.

A camera maps a GCS point X (metres, z up) to the camera frame (x right, y down, z forward) by
`x_cam = R @ X_gcs + t`, then to pixels by the distortion `[k1, k2, p1, p2, k3]` and `K`.
Pixels follow OpenCV: u right, v down, (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.errors import InputError

Array = NDArray[np.float64]


def _as_points(a: object, width: int) -> Array:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise InputError(f"expected an (N, {width}) array of points, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class Camera:
    """One calibrated camera: intrinsics `K`, distortion `dist`, pose `R`, `t` (GCS -> camera)."""

    K: Array
    dist: Array = field(default_factory=lambda: np.zeros(5))
    R: Array = field(default_factory=lambda: np.eye(3))
    t: Array = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        d = np.zeros(5)
        given = np.asarray(self.dist, dtype=np.float64).ravel()
        if given.size > 5:
            raise InputError(f"distortion has {given.size} coefficients; at most 5 are supported")
        d[: given.size] = given
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "R", np.asarray(self.R, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.float64).reshape(3))
        arrays = (self.K, self.dist, self.R, self.t)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise InputError("camera parameters contain NaN or infinite values")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-6 or not np.allclose(
            self.R @ self.R.T, np.eye(3), atol=1e-6
        ):
            raise InputError("camera rotation R is not a proper rotation matrix")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise InputError("camera focal length must be positive")
        if self.K[1, 0] != 0 or not np.allclose(self.K[2], [0.0, 0.0, 1.0]):
            raise InputError("camera matrix K must be upper triangular with last row [0, 0, 1]")

    @property
    def focal_px(self) -> float:
        """Mean focal length in pixels, (fx + fy) / 2."""
        return float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    @property
    def center_gcs(self) -> Array:
        """Optical centre in GCS metres, C = -R^T t."""
        return -self.R.T @ self.t

    @property
    def P(self) -> Array:
        """3x4 projection matrix K [R | t] (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @classmethod
    def trusted(cls, K: Array, dist: Array, R: Array, t: Array) -> Camera:
        """A camera from already-valid float arrays, skipping validation (optimizer inner loops)."""
        cam = object.__new__(cls)
        for name, value in (("K", K), ("dist", dist), ("R", R), ("t", t)):
            object.__setattr__(cam, name, value)
        return cam

    def with_pose(self, R: Array, t: Array) -> Camera:
        """The same intrinsics at another pose."""
        return Camera(self.K, self.dist, R, t)


def cam_from_gcs(cam: Camera, X_gcs: object) -> Array:
    """Camera-frame coordinates (N, 3) of GCS points (N, 3), metres."""
    X = _as_points(X_gcs, 3)
    return X @ cam.R.T + cam.t


def distort_normalized(xn: Array, dist: Array) -> Array:
    """Apply OpenCV's distortion to normalized image points (N, 2).

    >>> distort_normalized(np.array([[0.1, 0.0]]), np.array([0.5, 0, 0, 0, 0]))
    array([[0.1005, 0.    ]])
    """
    k1, k2, p1, p2, k3 = dist
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort_normalized(xd: Array, dist: Array, iterations: int = 20) -> Array:
    """Invert `distort_normalized` by fixed-point iteration (exact for small distortion)."""
    if not np.any(dist):
        return xd.copy()
    k1, k2, p1, p2, k3 = dist
    x, y = xd[:, 0].copy(), xd[:, 1].copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (xd[:, 0] - dx) / radial
        y = (xd[:, 1] - dy) / radial
    return np.stack([x, y], axis=1)


def project(cam: Camera, X_gcs: object) -> Array:
    """Pixels (N, 2) of GCS points (N, 3); points must lie in front of the camera.

    >>> cam = Camera(K=np.array([[1000.0, 0, 960], [0, 1000, 540], [0, 0, 1]]))
    >>> project(cam, [[0.0, 0.0, 10.0], [1.0, -0.5, 10.0]]).tolist()
    [[960.0, 540.0], [1060.0, 490.0]]
    """
    x_cam = cam_from_gcs(cam, X_gcs)
    xn = x_cam[:, :2] / x_cam[:, 2:3]
    xd = distort_normalized(xn, cam.dist)
    K = cam.K
    u = K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2]
    v = K[1, 1] * xd[:, 1] + K[1, 2]
    return np.stack([u, v], axis=1)


def normalized_from_pixels(cam: Camera, uv: object) -> Array:
    """Undistorted normalized image coordinates (N, 2) of pixels (N, 2)."""
    px = _as_points(uv, 2)
    K = cam.K
    yd = (px[:, 1] - K[1, 2]) / K[1, 1]
    xd = (px[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    return undistort_normalized(np.stack([xd, yd], axis=1), cam.dist)


def undistort_pixels(cam: Camera, uv: object) -> Array:
    """Pixels (N, 2) an ideal (distortion-free) camera with the same K would have seen."""
    xn = normalized_from_pixels(cam, uv)
    K = cam.K
    return np.stack(
        [K[0, 0] * xn[:, 0] + K[0, 1] * xn[:, 1] + K[0, 2], K[1, 1] * xn[:, 1] + K[1, 2]], axis=1
    )


def rays_gcs(cam: Camera, uv: object) -> Array:
    """Unit viewing directions (N, 3) in GCS of pixels (N, 2): back-projection.

    >>> cam = Camera(K=np.array([[1000.0, 0, 960], [0, 1000, 540], [0, 0, 1]]))
    >>> rays_gcs(cam, [[960.0, 540.0]])
    array([[0., 0., 1.]])
    """
    xn = normalized_from_pixels(cam, uv)
    d_cam = np.hstack([xn, np.ones((xn.shape[0], 1))])
    d: Array = d_cam @ cam.R  # R^T d for each row
    out: Array = d / np.linalg.norm(d, axis=1, keepdims=True)
    return out


def depth_m(cam: Camera, X_gcs: object) -> Array:
    """Depth z_cam (N,) of GCS points along the optical axis, metres; <= 0 means behind."""
    return cam_from_gcs(cam, X_gcs)[:, 2]
