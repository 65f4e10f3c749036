"""The daemon's update of a calibration on its reference pair: frames it cannot use."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from cycle_fixtures import survey_from  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.monitoring.orientation import orient_on_references  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402


@pytest.fixture(scope="module")
def survey_cal() -> StereoCalibration:
    scene = load_scene("demo")
    true = {
        s: camera_at(getattr(scene, s), preset_position(getattr(scene, s)))
        for s in ("left", "right")
    }
    return calibrate_survey(survey_from(scene, true, np.random.default_rng(2027), 0.3))


def test_frames_of_the_wrong_kind_keep_the_calibration_with_the_reason(
    survey_cal: StereoCalibration,
) -> None:
    frame = np.zeros((1080, 1920, 3), np.float32)
    out = orient_on_references(survey_cal, {"left": frame, "right": frame})  # type: ignore[dict-item]
    assert not out.accepted and out.calibration is survey_cal
    assert "cannot be used for tie points" in out.reason and "8-bit" in out.reason


def test_blank_frames_keep_the_calibration_and_say_what_the_search_found(
    survey_cal: StereoCalibration,
) -> None:
    night = np.full((1080, 1920, 3), 3, np.uint8)
    out = orient_on_references(survey_cal, {"left": night, "right": night})
    assert not out.accepted and out.calibration is survey_cal
    assert "0 tie points" in out.reason and "0 corners in the left frame" in out.reason
