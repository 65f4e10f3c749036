"""Drift re-registration at capture time: a camera's extrinsics corrected against its reference.

The calibration keeps one reference frame per camera, taken at the calibrated preset. A dome
recalls a preset only to about 0.1 deg (some 9 px at f = 5200 px), so after each capture
`corrected_camera` estimates the small rotation between the reference frame and the new one
(`vision.registration`) and returns the calibrated camera turned by it. When the rotation
cannot be trusted, or is larger than a preset recall may drift, the cycle must not measure
with that camera. Two refusals are told apart (`vision.registration.check_overview`):
`CameraMoved` when the rotation was measured beyond the limit or the view no longer matches
its reference (a device fault), and `ViewObscured` when the view is in place but hidden, or
shows nothing at all (rain, fog, night: a frame that cannot be measured, not a fault).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from towerwatch.capture.errors import CaptureError
from towerwatch.geometry.camera import Camera
from towerwatch.vision.registration import (
    OverviewCheck,
    ReferenceFeatures,
    Registration,
    RegistrationParams,
    check_overview,
    correct_extrinsics,
    estimate_rotation,
    prepare_reference,
)

logger = logging.getLogger(__name__)


class CameraMoved(CaptureError):
    """A camera's view no longer matches its reference frame closely enough to measure."""

    def __init__(self, camera: str, angle_deg: float, residual_px: float, reason: str) -> None:
        self.angle_deg = angle_deg
        self.residual_px = residual_px
        self.reason = reason
        angle = "unknown" if math.isnan(angle_deg) else f"{angle_deg:.4f} deg"
        residual = "unknown" if math.isnan(residual_px) else f"{residual_px:.2f} px"
        super().__init__(
            camera,
            f"camera moved or cannot be registered: {reason} "
            f"(rotation {angle}, residual {residual})",
        )


class ViewObscured(CaptureError):
    """A camera's frame cannot be registered, but its view has not moved: it is hidden."""

    def __init__(self, camera: str, reason: str, check: OverviewCheck) -> None:
        self.reason = reason
        self.check = check
        super().__init__(
            camera, f"view obscured, cannot be registered: {reason}; {check.describe()}"
        )


@dataclass(frozen=True, eq=False)
class ReferenceFrame:
    """What calibration keeps per camera: its name, calibrated model and the frame it saw.

    `mask` (same size as the image, nonzero = usable) may exclude parts of the view that
    move, such as the conductors or a road.
    """

    name: str
    camera: Camera
    image: NDArray[np.uint8]
    mask: NDArray[np.uint8] | None = None
    _features: dict[RegistrationParams, ReferenceFeatures] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _lock: threading.Lock = field(
        default_factory=threading.Lock, init=False, repr=False, compare=False
    )

    def features(self, params: RegistrationParams | None = None) -> ReferenceFeatures:
        """Corners of this reference for `params`, computed on first use."""
        p = params if params is not None else RegistrationParams()
        with self._lock:
            if p not in self._features:
                self._features[p] = prepare_reference(self.image, self.mask, p)
            return self._features[p]


@dataclass(frozen=True, eq=False)
class Reregistered:
    """A camera corrected for drift, and the registration that corrected it."""

    camera: Camera
    registration: Registration


def reregister(
    reference: ReferenceFrame,
    current: NDArray[np.uint8],
    params: RegistrationParams | None = None,
) -> Reregistered:
    """The reference camera turned by the drift seen in `current`; CameraMoved or ViewObscured
    when refused."""
    cam = reference.camera
    prepared = reference.features(params)
    reg = estimate_rotation(
        reference.image, current, cam.K, cam.dist, reference.mask, params, prepared=prepared
    )
    if not reg.ok:
        check = None if reg.moved else check_overview(prepared, current, cam.K)
        if check is not None and check.hidden:
            raise ViewObscured(reference.name, reg.reason, check)
        reason = reg.reason if check is None else f"{reg.reason}; {check.describe()}"
        raise CameraMoved(reference.name, reg.angle_deg, reg.residual_px, reason)
    logger.info(
        "camera %s: drift %.4f deg corrected (residual %.2f px, %d of %d corners)",
        reference.name,
        reg.angle_deg,
        reg.residual_px,
        reg.inliers,
        reg.tracked,
    )
    return Reregistered(correct_extrinsics(cam, reg.R_delta), reg)


def corrected_camera(
    reference: ReferenceFrame,
    current: NDArray[np.uint8],
    params: RegistrationParams | None = None,
) -> Camera:
    """The camera for measuring in `current` (GCS -> pixels); CameraMoved or ViewObscured
    when refused."""
    return reregister(reference, current, params).camera


def corrected_pair(
    references: tuple[ReferenceFrame, ReferenceFrame],
    frames: tuple[NDArray[np.uint8], NDArray[np.uint8]],
    params: RegistrationParams | None = None,
) -> tuple[Camera, Camera]:
    """(left, right) cameras for measuring in a captured pair; the refusal names the first."""
    left = corrected_camera(references[0], frames[0], params)
    right = corrected_camera(references[1], frames[1], params)
    return left, right
