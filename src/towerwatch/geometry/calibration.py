"""A stereo calibration result and the small-perturbation parameterisation of its cameras.

Covariances are expressed over named parameters of one camera: `f`, `cx`, `cy` (pixels),
`k1`, `k2` (distortion), `wx`, `wy`, `wz` (radians, a rotation increment applied on the left,
R' = exp([w]x) R) and `tx`, `ty`, `tz` (metres, added to t). `perturbed` applies such a vector,
so any consumer can propagate a covariance by finite differences without knowing the estimator.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.survey import SIDES, Side, Survey

Array = NDArray[np.float64]
Frame = Literal["gcs", "wcs"]
PARAM_NAMES = ("f", "cx", "cy", "k1", "k2", "wx", "wy", "wz", "tx", "ty", "tz")


def rotation_from_vector(w: Array) -> Array:
    """Rotation matrix of a rotation vector (radians), Rodrigues' formula.

    >>> rotation_from_vector(np.zeros(3)).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    R, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def perturbed(cam: Camera, names: tuple[str, ...], delta: Array) -> Camera:
    """The camera with the parameter increments `delta` (same order as `names`) applied."""
    K = cam.K.copy()
    dist = cam.dist.copy()
    w = np.zeros(3)
    dt = np.zeros(3)
    for name, d in zip(names, np.asarray(delta, dtype=np.float64), strict=True):
        if name == "f":
            K[0, 0] += d
            K[1, 1] += d
        elif name == "cx":
            K[0, 2] += d
        elif name == "cy":
            K[1, 2] += d
        elif name == "k1":
            dist[0] += d
        elif name == "k2":
            dist[1] += d
        elif name in ("wx", "wy", "wz"):
            w["xyz".index(name[1])] += d
        elif name in ("tx", "ty", "tz"):
            dt["xyz".index(name[1])] += d
        else:
            raise KeyError(f"unknown camera parameter {name!r}")
    R = rotation_from_vector(w) @ cam.R if np.any(w) else cam.R
    return Camera.trusted(K, dist, R, cam.t + dt)


@dataclass(frozen=True)
class CameraFit:
    """Diagnostics of one camera's estimate: residuals (pixels) and parameter covariance."""

    rms_px: float
    residuals_px: dict[str, tuple[float, float]] = field(default_factory=dict)
    sigma_px: float | None = None
    param_names: tuple[str, ...] = ()
    covariance: Array | None = None

    def sigma_of(self, name: str) -> float | None:
        """1-sigma of one parameter, or None when it was not estimated."""
        if self.covariance is None or name not in self.param_names:
            return None
        i = self.param_names.index(name)
        return float(np.sqrt(self.covariance[i, i]))


@dataclass(frozen=True)
class RegulationStep:
    """One calibration of the focal-length regulation loop (paper Fig. 6, Eq. 1-5)."""

    iteration: int
    k: float
    fl_px: float
    fr_px: float

    @property
    def epsilon_px(self) -> float:
        """Eq. 5: fl - fr in pixels (the right focal in the k-scaled image)."""
        return self.fl_px - self.fr_px


@dataclass(frozen=True)
class StereoCalibration:
    """Both cameras of a view, in GCS (or WCS = left camera frame), with diagnostics."""

    image_size: tuple[int, int]
    left: Camera
    right: Camera
    frame: Frame = "gcs"
    method: str = "manual"
    fits: dict[str, CameraFit] = field(default_factory=dict)
    outliers: tuple[str, ...] = ()
    regulation: tuple[RegulationStep, ...] = ()
    extras: dict[str, Any] = field(default_factory=dict)

    def camera(self, side: Side) -> Camera:
        """The camera of `side`."""
        return self.left if side == "left" else self.right

    @property
    def baseline_m(self) -> float:
        """Distance between the optical centres, metres."""
        return float(np.linalg.norm(self.left.center_gcs - self.right.center_gcs))

    def rms_px(self) -> dict[str, float | None]:
        """Reprojection RMS per camera (pixels), None where unknown."""
        return {s: (self.fits[s].rms_px if s in self.fits else None) for s in SIDES}


def reprojection_residuals(cam: Camera, survey: Survey, side: Side) -> tuple[list[str], Array]:
    """(ids, residuals (N, 2) = projected - observed, pixels) of the markers seen by `side`."""
    ids, xyz, uv = survey.arrays(side)
    if not ids:
        return ids, np.zeros((0, 2))
    return ids, project(cam, xyz) - uv


def camera_fit_from_residuals(ids: list[str], res: Array, **kwargs: Any) -> CameraFit:
    """A CameraFit with the per-point residuals and their RMS (pixels)."""
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1)))) if len(ids) else float("nan")
    per_point = {i: (float(r[0]), float(r[1])) for i, r in zip(ids, res, strict=True)}
    return CameraFit(rms_px=rms, residuals_px=per_point, **kwargs)
