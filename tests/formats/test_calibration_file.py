"""Calibration file parsing: malformed optional fields are refused by name, never a TypeError."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.sim.observe import true_cameras
from towerwatch.sim.scene import load_scene


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    scene = load_scene("demo")
    left, right = true_cameras(scene)
    return calibration_to_dict(StereoCalibration(scene.image_size, left, right))


def test_round_trip_keeps_the_cameras(doc: dict[str, Any]) -> None:
    cal = calibration_from_dict(doc)
    again = calibration_to_dict(cal)
    np.testing.assert_allclose(again["left"]["K"], doc["left"]["K"])
    np.testing.assert_allclose(again["right"]["t"], doc["right"]["t"])


@pytest.mark.parametrize(
    ("patch", "message"),
    [
        ({"regulation": "x"}, "regulation"),
        ({"regulation": [{"k": 1.0}]}, "regulation"),
        ({"extras": [1, 2]}, "extras"),
        ({"outliers": 5}, "outliers"),
    ],
)
def test_malformed_optional_fields_are_input_errors(
    doc: dict[str, Any], patch: dict[str, Any], message: str
) -> None:
    bad = {**copy.deepcopy(doc), **patch}
    with pytest.raises(InputError, match=message):
        calibration_from_dict(bad)


def test_malformed_fit_diagnostics_name_the_camera(doc: dict[str, Any]) -> None:
    bad = copy.deepcopy(doc)
    bad["left"]["rms_px"] = 0.3
    bad["left"]["residuals_px"] = {"P1": "x"}
    with pytest.raises(InputError, match="calibration.left"):
        calibration_from_dict(bad)


def test_zero_focal_length_is_refused(doc: dict[str, Any]) -> None:
    bad = copy.deepcopy(doc)
    bad["right"]["K"] = [[0, 0, 960], [0, 0, 540], [0, 0, 1]]
    with pytest.raises(InputError, match="calibration.right.K"):
        calibration_from_dict(bad)
