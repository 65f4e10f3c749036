"""Reference frames kept with a calibration: written at calibration time, read at each cycle.

Each camera's frame is saved as a lossless PNG beside the calibration file; the calibration
document records the file names under `reference_frames` (CONTRACTS.md allows extra fields).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from towerwatch.capture.registration import ReferenceFrame
from towerwatch.fileio import write_atomic
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import SIDES

FIELD = "reference_frames"


def save_reference_frames(
    cal_path: str | Path, images: dict[str, np.ndarray], doc: dict[str, Any]
) -> dict[str, Any]:
    """Write each side's frame as `<calibration stem>.<side>.png`; return `doc` with their names."""
    cal_path = Path(cal_path)
    names: dict[str, str] = {}
    for side in SIDES:
        image = images.get(side)
        if image is None:
            raise InputError(f"no reference frame for the {side} camera")
        ok, buf = cv2.imencode(".png", image)
        if not ok:
            raise InputError(f"the {side} reference frame cannot be encoded")
        name = f"{cal_path.stem}.{side}.png"
        write_atomic(cal_path.with_name(name), buf.tobytes())
        names[side] = name
    return {**doc, FIELD: names}


def load_reference_frames(
    cal_path: str | Path, doc: dict[str, Any], cal: StereoCalibration
) -> dict[str, ReferenceFrame]:
    """The reference frames a calibration document names, with the cameras they belong to."""
    names = doc.get(FIELD)
    if not isinstance(names, dict) or set(names) != set(SIDES):
        raise InputError(f"the calibration has no {FIELD} for both cameras")
    out: dict[str, ReferenceFrame] = {}
    for side in SIDES:
        path = Path(cal_path).with_name(str(names[side]))
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"reference frame {path} is missing or unreadable")
        w, h = cal.image_size
        if image.shape[:2] != (h, w):
            raise InputError(
                f"reference frame {path} is {image.shape[1]}x{image.shape[0]}, "
                f"the calibration is for {w}x{h}"
            )
        out[side] = ReferenceFrame(side, cal.camera(side), np.asarray(image, dtype=np.uint8))
    return out
