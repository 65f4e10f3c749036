"""A simulated dome's optics at any PTZ pose: dome pose -> Camera (GCS -> pixels).

The scene's CameraSpec gives the pose and intrinsics at its calibrated preset. At another pose
the focal length scales with zoom, pan turns about GCS z and tilt about the camera's x axis;
the optical centre stays put (the small offset of a real dome's centre is ignored).
"""

from __future__ import annotations

import numpy as np

from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.ptz import R_from_pan_tilt
from towerwatch.sim.scene import CameraSpec


def preset_position(spec: CameraSpec) -> PTZPosition:
    """The dome pose (as the dome reports it) of the spec's calibrated preset."""
    return PTZPosition((spec.pan_deg + spec.pan_zero_deg) % 360.0, spec.tilt_deg, spec.zoom)


def camera_at(spec: CameraSpec, pose: PTZPosition, distortion: bool = False) -> Camera:
    """The true camera of a simulated dome at a dome pose."""
    f = spec.focal_px * pose.zoom / spec.zoom
    K = np.array(
        [
            [f, 0.0, spec.principal_point_px[0]],
            [0.0, f, spec.principal_point_px[1]],
            [0.0, 0.0, 1.0],
        ]
    )
    pan_gcs = (pose.pan_deg - spec.pan_zero_deg + 180.0) % 360.0 - 180.0
    R = R_from_pan_tilt(pan_gcs, pose.tilt_deg, spec.roll_deg)
    C = np.asarray(spec.position_gcs, dtype=np.float64)
    dist = np.asarray(spec.dist_example if distortion else spec.dist, dtype=np.float64)
    return Camera(K, dist, R, -R @ C)
