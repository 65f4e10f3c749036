"""One entry point for calibrating a survey by any method, always ending in GCS.

`resection` (default) estimates both cameras directly in GCS. `planes` is the paper's method:
Zhang's method on coplanar pole groups and a stereo calibration in WCS, then the paper's
WCS -> GCS rotation. `--regulate-focal` wraps either in the focal-length regulation loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.gcs_align import gcs_from_wcs
from towerwatch.geometry.planes import calibrate_planes
from towerwatch.geometry.regulation import regulate_focal
from towerwatch.geometry.resection import ResectionOptions, calibrate_resection
from towerwatch.geometry.survey import Survey, validate_survey

Method = Literal["resection", "planes"]
METHODS: tuple[Method, ...] = ("resection", "planes")


@dataclass(frozen=True)
class CalibrateOptions:
    """Choices common to every method."""

    method: Method = "resection"
    regulate_focal: bool = False
    resection: ResectionOptions = ResectionOptions()
    camera_height_m: float | None = None  # planes: the left camera's height for the datum


def calibrate_survey(survey: Survey, options: CalibrateOptions | None = None) -> StereoCalibration:
    """Calibrate a validated survey; the result is in GCS."""
    options = options or CalibrateOptions()
    validate_survey(survey)
    if options.method == "resection":

        def run(s: Survey) -> StereoCalibration:
            return calibrate_resection(s, options.resection, validate=False)

    else:

        def run(s: Survey) -> StereoCalibration:
            return calibrate_planes(s, validate=False)

    cal = regulate_focal(run, survey) if options.regulate_focal else run(survey)
    if cal.frame == "wcs":
        cal = gcs_from_wcs(cal, survey, camera_height_m=options.camera_height_m)
    return cal
