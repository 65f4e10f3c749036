"""`towerwatch calibrate SURVEY.json -o CAL.json [--method resection|planes] [--regulate-focal]`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from towerwatch.fileio import read_json, write_json_atomic
from towerwatch.formats.calibration_file import SURVEY_FRAMES_KEY, calibration_to_dict
from towerwatch.formats.survey_file import SURVEY_IMAGES_KEY, survey_from_dict
from towerwatch.geometry.calibrate import METHODS, CalibrateOptions, calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.resection import ResectionOptions


def register(sub: Any) -> None:
    """Add the `calibrate` subcommand."""
    p = sub.add_parser("calibrate", help="calibrate a camera pair from a pole survey")
    p.add_argument("survey", help="survey file (towerwatch.survey/1)")
    p.add_argument("-o", "--output", required=True, help="calibration file to write")
    p.add_argument("--method", choices=METHODS, default="resection")
    p.add_argument(
        "--regulate-focal",
        action="store_true",
        help="the paper's focal-length regulation loop (alpha 1.5, |fl-fr| < 1 px)",
    )
    p.add_argument(
        "--distortion",
        type=int,
        choices=(0, 1, 2),
        default=0,
        help="resection: distortion terms to estimate (0 none, 1 k1, 2 k1+k2)",
    )
    p.add_argument(
        "--intrinsics",
        choices=("prior", "fixed"),
        default="prior",
        help="how to use the survey's lab intrinsics, if it has them",
    )
    p.add_argument(
        "--camera-height-m",
        type=float,
        default=None,
        help="planes: left camera height above the datum (default: estimated)",
    )
    p.set_defaults(run=run)


def summary(cal: StereoCalibration) -> dict[str, Any]:
    """The JSON summary printed after a calibration (CONTRACTS.md keys first)."""
    out: dict[str, Any] = {
        "rms_px": cal.rms_px(),
        "focal_px": {"left": cal.left.focal_px, "right": cal.right.focal_px},
        "baseline_m": cal.baseline_m,
        "outliers": list(cal.outliers),
        "method": cal.method,
        "frame": cal.frame,
        "sigma_px": {s: f.sigma_px for s, f in cal.fits.items()},
        "center_gcs": {
            "left": cal.left.center_gcs.tolist(),
            "right": cal.right.center_gcs.tolist(),
        },
    }
    if cal.regulation:
        out["regulation"] = [
            {"iteration": s.iteration, "k": s.k, "fl_px": s.fl_px, "fr_px": s.fr_px}
            for s in cal.regulation
        ]
    if "gcs_alignment" in cal.extras:
        out["gcs_alignment_H_m"] = cal.extras["gcs_alignment"].get("H_m")
    return out


def survey_frames(
    document: dict[str, Any], survey_path: Path, output: Path
) -> tuple[dict[str, str] | None, str | None]:
    """The survey's images as the calibration file names them (relative to `output`), or
    None and why not: none named, or a named image is not there."""
    images = document.get(SURVEY_IMAGES_KEY)
    if images is None:
        return None, None
    if not isinstance(images, dict) or not all(
        isinstance(images.get(side), str) and images[side] for side in ("left", "right")
    ):
        raise InputError(f"survey.{SURVEY_IMAGES_KEY}: expected a left and a right image path")
    out_dir = output.resolve().parent
    frames = {}
    for side in ("left", "right"):
        path = (survey_path.resolve().parent / images[side]).resolve()
        if not path.is_file():
            return None, f"the survey's {side} image {path} is not there"
        frames[side] = os.path.relpath(path, out_dir)
    return frames, None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Read the survey, calibrate, write the calibration atomically, return the summary."""
    document = read_json(args.survey, "survey")
    survey = survey_from_dict(document)
    frames, missing = survey_frames(document, Path(args.survey), Path(args.output))
    options = CalibrateOptions(
        method=args.method,
        regulate_focal=args.regulate_focal,
        resection=ResectionOptions(
            distortion_terms=args.distortion, intrinsics_mode=args.intrinsics
        ),
        camera_height_m=args.camera_height_m,
    )
    cal = calibrate_survey(survey, options)
    out = calibration_to_dict(cal)
    if frames is not None:
        out[SURVEY_FRAMES_KEY] = frames  # the daemon turns the import onto the landing
    elif missing is not None:
        print(
            f"towerwatch calibrate: {missing}; the calibration names no survey frames, so "
            "an import after a preset recall keeps the landing's error",
            file=sys.stderr,
        )
    write_json_atomic(args.output, out)
    return {**summary(cal), SURVEY_FRAMES_KEY: frames, "output": str(args.output)}
