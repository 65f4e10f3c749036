"""PTZ pose <-> camera rotation and focal length, the way the domes report their pose.

Conventions (GCS z up): `pan_deg` turns clockwise seen from above, 0 looks along GCS +y;
`tilt_deg` is positive looking down (Hikvision's elevation), 0 is horizontal; `roll_deg` is the
mounting roll about the optical axis, positive turning the image clockwise. A dome reports pan
relative to its own zero: `pan_gcs_deg = pan_device_deg - pan_zero_deg`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera

Array = NDArray[np.float64]

# DS-2DE4220IW-D: 4.7-94 mm lens (20x optical), 1/2.8" sensor of 1920 x 1080 at about 2.8 um.
DS2DE4220_F_WIDE_MM = 4.7
DS2DE4220_PIXEL_PITCH_UM = 2.8
DS2DE4220_MAX_ZOOM = 20.0


def R_from_pan_tilt(pan_deg: float, tilt_deg: float, roll_deg: float = 0.0) -> Array:
    """Rotation camera-from-GCS for a camera at pan/tilt/roll (degrees, conventions above).

    >>> R_from_pan_tilt(0.0, 0.0).astype(int).tolist()
    [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    """
    p, t, r = (math.radians(a) for a in (pan_deg, tilt_deg, roll_deg))
    forward = np.array([math.sin(p) * math.cos(t), math.cos(p) * math.cos(t), -math.sin(t)])
    right = np.array([math.cos(p), -math.sin(p), 0.0])
    down = np.cross(forward, right)
    right_r = math.cos(r) * right + math.sin(r) * down
    down_r = -math.sin(r) * right + math.cos(r) * down
    R = np.vstack([right_r, down_r, forward])
    R[np.abs(R) < 1e-15] = 0.0
    return R


def pan_tilt_from_R(R: Array) -> tuple[float, float, float]:
    """(pan_deg, tilt_deg, roll_deg) of a camera-from-GCS rotation; inverse of R_from_pan_tilt.

    >>> [round(a, 6) for a in pan_tilt_from_R(R_from_pan_tilt(357.0 - 360, 2.0, 0.3))]
    [-3.0, 2.0, 0.3]
    """
    forward = R[2]
    tilt = math.asin(max(-1.0, min(1.0, -float(forward[2]))))
    pan = math.atan2(float(forward[0]), float(forward[1]))
    right0 = np.array([math.cos(pan), -math.sin(pan), 0.0])
    down0 = np.cross(forward, right0)
    roll = math.atan2(float(R[0] @ down0), float(R[0] @ right0))
    return math.degrees(pan), math.degrees(tilt), math.degrees(roll)


def focal_px_from_zoom(
    zoom: float,
    f_wide_mm: float = DS2DE4220_F_WIDE_MM,
    pixel_pitch_um: float = DS2DE4220_PIXEL_PITCH_UM,
) -> float:
    """Nominal focal length in pixels at a zoom factor (f = f_wide * zoom / pitch).

    >>> round(focal_px_from_zoom(3.0))
    5036
    """
    if zoom < 1.0:
        raise ValueError(f"zoom factor {zoom} is below 1")
    return f_wide_mm * zoom / (pixel_pitch_um * 1e-3)


def zoom_from_focal_px(
    focal_px: float,
    f_wide_mm: float = DS2DE4220_F_WIDE_MM,
    pixel_pitch_um: float = DS2DE4220_PIXEL_PITCH_UM,
) -> float:
    """Zoom factor that gives a focal length in pixels; inverse of focal_px_from_zoom.

    >>> round(zoom_from_focal_px(focal_px_from_zoom(7.5)), 9)
    7.5
    """
    return focal_px * pixel_pitch_um * 1e-3 / f_wide_mm


def nominal_camera(
    position_gcs: tuple[float, float, float],
    pan_device_deg: float,
    tilt_deg: float,
    zoom: float,
    image_size: tuple[int, int],
    pan_zero_deg: float = 0.0,
    roll_deg: float = 0.0,
    f_wide_mm: float = DS2DE4220_F_WIDE_MM,
    pixel_pitch_um: float = DS2DE4220_PIXEL_PITCH_UM,
) -> Camera:
    """The camera (GCS -> pixels) a dome at `position_gcs` (m) nominally is at a PTZ reading:
    R from the pan (less the dome's zero), tilt and roll, f from the zoom, the principal point
    at the image centre, no distortion. Good to the mount's and the lens table's accuracy.

    >>> cam = nominal_camera((0.0, 0.0, 13.0), 90.0, 0.0, 3.0, (1920, 1080), pan_zero_deg=90.0)
    >>> cam.R[2].round(6).tolist(), round(cam.focal_px)  # looks along GCS +y
    ([0.0, 1.0, 0.0], 5036)
    """
    f = focal_px_from_zoom(zoom, f_wide_mm, pixel_pitch_um)
    w, h = image_size
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    pan_gcs = (pan_device_deg - pan_zero_deg + 180.0) % 360.0 - 180.0
    R = R_from_pan_tilt(pan_gcs, tilt_deg, roll_deg)
    C = np.asarray(position_gcs, dtype=np.float64)
    return Camera(K, np.zeros(5), R, -R @ C)


def angle_between_rotations_deg(R_a: Array, R_b: Array) -> float:
    """Angle in degrees of the rotation that takes R_a to R_b.

    >>> round(angle_between_rotations_deg(R_from_pan_tilt(0, 0), R_from_pan_tilt(0.1, 0)), 6)
    0.1
    """
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))
