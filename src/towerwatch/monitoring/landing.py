"""A calibration carried from its survey pose to where the domes stand for its references.

A calibration made from a pole survey holds the cameras as they pointed when the markers
were clicked. The daemon imports a calibration file after recalling the view's presets, and a
dome lands only within about 0.05 deg of where it was. The relative orientation update takes
the part across the epipolar lines out, but the pans move range along them, where tie points
are blind: 12.9 m at 160 m (docs/benchmarks.md). When the file names its survey frames (the
images the markers were found in), each dome's turn between its survey frame and the fresh
reference frame is measured (`vision.registration`: a rotation about the optical centre has
no parallax) and its camera turned by it. The pole stands in the survey frames only; the
rotation's RANSAC drops it like any other object that moved.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.formats.calibration_file import SURVEY_FRAMES_KEY
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import Side
from towerwatch.vision.registration import (
    Registration,
    RegistrationParams,
    correct_extrinsics,
    estimate_rotation,
)

EXTRAS_KEY = "landing"  # the stored calibration's record of the correction
SIDES: tuple[Side, ...] = ("left", "right")


def read_survey_frames(
    cal_path: Path, document: dict[str, Any], image_size: tuple[int, int]
) -> dict[str, NDArray[np.uint8]] | None:
    """The survey frames a calibration file names (paths relative to the file), or None when
    it names none; InputError naming the file and the frame when one cannot be used."""
    raw = document.get(SURVEY_FRAMES_KEY)
    if raw is None:
        return None
    if not isinstance(raw, dict) or set(raw) != set(SIDES):
        raise InputError(
            f"calibration file {cal_path}: {SURVEY_FRAMES_KEY} must name a left and a right image"
        )
    frames: dict[str, NDArray[np.uint8]] = {}
    for side in SIDES:
        if not isinstance(raw[side], str) or not raw[side]:
            raise InputError(
                f"calibration file {cal_path}: {SURVEY_FRAMES_KEY}.{side} must be a path"
            )
        path = Path(cal_path).parent / raw[side]
        try:
            data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
        except OSError as exc:
            raise InputError(
                f"calibration file {cal_path}: {side} survey frame {path}: {exc.strerror}"
            ) from None
        image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
        if image is None:
            raise InputError(
                f"calibration file {cal_path}: {side} survey frame {path} is not a readable image"
            )
        h, w = image.shape[:2]
        if (w, h) != tuple(image_size):
            raise InputError(
                f"calibration file {cal_path}: {side} survey frame {path} is {w}x{h}, the "
                f"calibration's image_size is {image_size[0]}x{image_size[1]}"
            )
        frames[side] = np.asarray(image, dtype=np.uint8)
    return frames


@dataclass(frozen=True, eq=False)
class LandingCorrection:
    """Each camera turned from its survey pose to its reference frame's, or the refusal."""

    calibration: StereoCalibration | None  # None when refused
    reason: str  # "" when accepted; else which side failed and why
    registrations: dict[str, Registration] = field(default_factory=dict)

    @property
    def accepted(self) -> bool:
        return self.calibration is not None

    def summary(self) -> dict[str, Any]:
        """What the stored calibration records of the correction (JSON-ready)."""
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            **{
                side: {
                    "angle_deg": r.angle_deg,
                    "sigma_deg": r.sigma_deg,
                    "residual_px": r.residual_px,
                    "inliers": r.inliers,
                    "tracked": r.tracked,
                }
                for side, r in self.registrations.items()
            },
        }


def correct_landing(
    cal: StereoCalibration,
    survey_frames: dict[str, NDArray[np.uint8]],
    references: dict[str, NDArray[np.uint8]],
    params: RegistrationParams | None = None,
) -> LandingCorrection:
    """`cal` (surveyed in `survey_frames`) with each camera turned as its dome turned between
    the survey frame and its reference frame; refused, with the side and reason, when either
    turn cannot be trusted (then nothing is turned)."""
    regs: dict[str, Registration] = {}
    for side in SIDES:
        cam = cal.camera(side)
        try:
            reg = estimate_rotation(
                survey_frames[side], references[side], cam.K, cam.dist, None, params
            )
        except ValueError as exc:  # frames of different sizes or kinds
            return LandingCorrection(None, f"{side}: {exc}", regs)
        regs[side] = reg
        if not reg.ok:
            return LandingCorrection(None, f"{side} survey frame: {reg.reason}", regs)
    turned = {side: correct_extrinsics(cal.camera(side), regs[side].R_delta) for side in SIDES}
    record = LandingCorrection(cal, "", regs).summary()
    landed = dataclasses.replace(
        cal, left=turned["left"], right=turned["right"], extras={**cal.extras, EXTRAS_KEY: record}
    )
    return LandingCorrection(landed, "", regs)


def landed_document(document: dict[str, Any], landing: LandingCorrection) -> dict[str, Any]:
    """The calibration file's document with the turned cameras' R, t and centre and the
    correction's record in extras; every other field is kept as the file has it."""
    if landing.calibration is None:
        raise ValueError(f"the landing correction was refused: {landing.reason}")
    out = copy.deepcopy(document)
    for side in SIDES:
        cam = landing.calibration.camera(side)
        out[side] = {
            **out[side],
            "R": cam.R.tolist(),
            "t": cam.t.tolist(),
            "center_gcs": cam.center_gcs.tolist(),
        }
    out["extras"] = {**out.get("extras", {}), EXTRAS_KEY: landing.summary()}
    return out
