"""`towerwatch propose-survey MARKERS.json LEFT RIGHT --nominal NOMINAL_CAL.json -o SURVEY.json`.

Finds the surveyed pole markers in a calibration pair and writes a survey
(`towerwatch.survey/1`) with their pixels for staff to review before `towerwatch calibrate`.
MARKERS.json is `{"points": [{"id", "pole", "xyz"}]}` or a survey file (its pixels, if any,
are replaced). NOMINAL_CAL.json holds the approximate cameras (PTZ reading, focal length of
the zoom) in GCS. Markers left without a pixel are listed with the reason in the output and
under "unresolved" in SURVEY.json; nothing is guessed.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.fileio import read_json, write_json_atomic
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.formats.survey_file import SURVEY_IMAGES_KEY
from towerwatch.formats.survey_proposal import points_from_markers, survey_document
from towerwatch.geometry.errors import InputError
from towerwatch.vision.markers import MarkerParams, propose_survey


def _positive(text: str) -> float:
    """A finite number > 0 (argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def register(sub: Any) -> None:
    """Add the `propose-survey` subcommand."""
    d = MarkerParams()
    p = sub.add_parser(
        "propose-survey",
        help="find the surveyed pole markers in a calibration pair (survey for review)",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("markers", help='{"points": [{"id", "pole", "xyz"}]} or a survey file')
    p.add_argument("left_image", help="left calibration image")
    p.add_argument("right_image", help="right calibration image")
    p.add_argument(
        "--nominal", required=True, help="approximate cameras (towerwatch.calibration/1, GCS)"
    )
    p.add_argument("-o", "--output", required=True, help="survey file to write")
    p.add_argument(
        "--max-pose-error-deg",
        type=_positive,
        default=d.max_pose_error_deg,
        help="how far the nominal cameras' pose may be off (degrees)",
    )
    p.add_argument(
        "--max-focal-error",
        type=_positive,
        default=d.max_focal_error,
        help="how far the nominal focal lengths may be off (relative)",
    )
    p.add_argument(
        "--min-match-fraction",
        type=_positive,
        default=d.min_match_fraction,
        help="refuse an image where fewer of the markers predicted in view are found "
        "(a pole grid can line up with itself shifted; lower it only for heavy occlusion)",
    )
    p.add_argument("--band-length-m", type=_positive, default=d.band_length_m)
    p.add_argument("--band-diameter-m", type=_positive, default=d.band_diameter_m)
    p.add_argument("--pole-diameter-m", type=_positive, default=d.pole_diameter_m)
    p.set_defaults(run=run)


def _read_image(path: str, side: str) -> NDArray[np.uint8]:
    """An image file as BGR; InputError naming it when missing or not an image."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{side} image file not found: {p}")
    try:
        raw = np.fromfile(p, dtype=np.uint8)
    except OSError as exc:
        raise InputError(f"cannot read {side} image {p}: {exc.strerror}") from None
    img = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if img is None:
        raise InputError(f"{side} image {p} is not a readable image")
    return np.asarray(img, dtype=np.uint8)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Read everything, find and associate the markers, write the survey, answer a summary."""
    points, given = points_from_markers(read_json(args.markers, "markers"))
    nominal = calibration_from_dict(read_json(args.nominal, "nominal calibration"))
    if nominal.frame != "gcs":
        raise InputError(
            "nominal calibration: its cameras are in the left camera's frame (wcs); "
            "the survey needs cameras in GCS"
        )
    size = nominal.image_size
    if given is not None and given.image_size != size:
        raise InputError(
            f"the survey's image_size {list(given.image_size)} differs from the nominal "
            f"calibration's {list(size)}"
        )
    left = _read_image(args.left_image, "left")
    right = _read_image(args.right_image, "right")
    params = MarkerParams(
        band_length_m=args.band_length_m,
        band_diameter_m=args.band_diameter_m,
        pole_diameter_m=args.pole_diameter_m,
        max_pose_error_deg=args.max_pose_error_deg,
        max_focal_error=args.max_focal_error,
        min_match_fraction=min(args.min_match_fraction, 1.0),
    )
    result = propose_survey(left, right, points, nominal.left, nominal.right, size, params)
    if given is not None and given.intrinsics:
        result = replace(result, survey=replace(result.survey, intrinsics=given.intrinsics))
    images = {"left": str(args.left_image), "right": str(args.right_image)}
    document = survey_document(result, images)
    # The frames the pixels were found in, for `calibrate` to name as the survey frames.
    out_dir = Path(args.output).resolve().parent
    document[SURVEY_IMAGES_KEY] = {
        side: os.path.relpath(Path(path).resolve(), out_dir) for side, path in images.items()
    }
    write_json_atomic(args.output, document)
    return {
        "found": {side: a.found() for side, a in result.associations.items()},
        "markers": len(points),
        "unresolved": [{"id": u.id, "side": u.side, "reason": u.reason} for u in result.unresolved],
        "centroid_sigma_px": result.centroid_sigma_px,
        "nominal_correction": {
            side: {"rotation_deg": a.rotation_deg, "focal_scale": a.focal_scale}
            for side, a in result.associations.items()
        },
        "output": str(args.output),
    }
