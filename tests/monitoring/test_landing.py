"""A calibration turned from its survey pose onto its references' landing, on rendered frames.

Truth: the demo domes surveyed at their presets (pole in view), then turned about their
centres by known small rotations (a preset recall) for the clear reference frames.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from cycle_fixtures import survey_from  # noqa: E402

from towerwatch.formats.calibration_file import (  # noqa: E402
    SURVEY_FRAMES_KEY,
    calibration_to_dict,
)
from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector  # noqa: E402
from towerwatch.geometry.camera import Camera, project  # noqa: E402
from towerwatch.geometry.errors import InputError  # noqa: E402
from towerwatch.geometry.triangulation import linear_point  # noqa: E402
from towerwatch.monitoring.landing import (  # noqa: E402
    EXTRAS_KEY,
    correct_landing,
    landed_document,
    read_survey_frames,
)
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import PoleGrid, load_scene  # noqa: E402
from towerwatch.vision.registration import rotation_angle_deg  # noqa: E402

SIDES = ("left", "right")
# What a preset recall does to each dome, (x, y, z) of the camera frame in deg: the right
# one's pan (about y) is what moves range along the lines.
TURNS_DEG = {"left": (0.02, -0.04, 0.01), "right": (-0.03, 0.06, -0.02)}


@dataclasses.dataclass(frozen=True)
class Setup:
    surveyed: dict[str, Camera]
    landed: dict[str, Camera]
    cal: StereoCalibration
    survey_frames: dict[str, np.ndarray]
    references: dict[str, np.ndarray]


def _turned(cam: Camera, turn_deg: tuple[float, float, float]) -> Camera:
    R = rotation_from_vector(np.radians(turn_deg)) @ cam.R
    return cam.with_pose(R, -R @ cam.center_gcs)


@pytest.fixture(scope="module")
def setup() -> Setup:
    scene = load_scene("demo")
    surveyed = {s: camera_at(getattr(scene, s), preset_position(getattr(scene, s))) for s in SIDES}
    landed = {s: _turned(surveyed[s], TURNS_DEG[s]) for s in SIDES}
    with_pole = Renderer(dataclasses.replace(scene, obstacles=(), check_poles=()))
    clear = Renderer(
        dataclasses.replace(scene, obstacles=(), check_poles=(), poles=PoleGrid((), ()))
    )
    cal = calibrate_survey(survey_from(scene, surveyed, np.random.default_rng(2027), 0.3))
    return Setup(
        surveyed,
        landed,
        cal,
        {
            s: with_pole.render(surveyed[s], np.random.default_rng([1, k]))
            for k, s in enumerate(SIDES)
        },
        {s: clear.render(landed[s], np.random.default_rng([2, k])) for k, s in enumerate(SIDES)},
    )


def _range_error_m(true: dict[str, Camera], cal: StereoCalibration, depth_m: float) -> float:
    """Median 3-D error (m) of true pixel pairs of points at depth_m across the left image."""
    errors = []
    for u in range(200, 1800, 400):
        for v in range(200, 1000, 200):
            ray = np.linalg.solve(true["left"].K, np.array([u, v, 1.0]))
            X = true["left"].R.T @ (depth_m * ray / ray[2] - true["left"].t)
            uv_l, uv_r = project(true["left"], X[None])[0], project(true["right"], X[None])[0]
            Xc = linear_point(cal, (uv_l[0], uv_l[1]), (uv_r[0], uv_r[1]))
            errors.append(float(np.linalg.norm(Xc - X)))
    return float(np.median(errors))


def test_each_domes_turn_is_measured_and_its_camera_turned_by_it(setup: Setup) -> None:
    out = correct_landing(setup.cal, setup.survey_frames, setup.references)
    assert out.accepted, out.reason
    assert out.calibration is not None
    for side in SIDES:
        true_turn = setup.landed[side].R @ setup.surveyed[side].R.T
        measured = out.calibration.camera(side).R @ setup.cal.camera(side).R.T
        assert rotation_angle_deg(measured.T @ true_turn) < 0.002, side  # 0.2 px at f 5200
        assert np.allclose(
            out.calibration.camera(side).center_gcs, setup.cal.camera(side).center_gcs
        )
        assert np.allclose(out.calibration.camera(side).K, setup.cal.camera(side).K)
    record = out.calibration.extras[EXTRAS_KEY]
    assert record["accepted"] and record["right"]["inliers"] >= 40
    assert abs(record["right"]["angle_deg"] - np.linalg.norm(TURNS_DEG["right"])) < 0.002


def test_the_turned_calibration_measures_range_as_the_survey_did_before_the_turn(
    setup: Setup,
) -> None:
    """The survey's own range error comes back; uncorrected, the turn adds metres to it."""
    out = correct_landing(setup.cal, setup.survey_frames, setup.references)
    assert out.calibration is not None
    as_surveyed = _range_error_m(setup.surveyed, setup.cal, 160.0)
    uncorrected = _range_error_m(setup.landed, setup.cal, 160.0)
    corrected = _range_error_m(setup.landed, out.calibration, 160.0)
    assert uncorrected > as_surveyed + 3.0, (uncorrected, as_surveyed)
    assert abs(corrected - as_surveyed) < 0.1 * as_surveyed + 0.1, (corrected, as_surveyed)


def test_a_survey_frame_of_another_view_refuses_and_turns_nothing(setup: Setup) -> None:
    swapped = {
        "left": setup.survey_frames["left"],
        "right": np.fliplr(setup.survey_frames["right"]),
    }
    out = correct_landing(setup.cal, swapped, setup.references)
    assert not out.accepted and out.calibration is None
    assert out.reason.startswith("right survey frame: ")
    assert out.registrations["left"].ok and not out.registrations["right"].ok
    with pytest.raises(ValueError, match="refused"):
        landed_document(calibration_to_dict(setup.cal), out)


def test_a_blank_or_wrong_size_survey_frame_is_refused_with_the_side(setup: Setup) -> None:
    blank = {s: np.full_like(setup.survey_frames[s], 90) for s in SIDES}
    out = correct_landing(setup.cal, blank, setup.references)
    assert not out.accepted and out.reason.startswith("left survey frame: featureless")
    small = {s: setup.survey_frames[s][::2, ::2] for s in SIDES}
    out = correct_landing(setup.cal, small, setup.references)
    assert not out.accepted and out.reason.startswith("left: frames differ in size")


def test_the_landed_document_keeps_the_files_other_fields(setup: Setup) -> None:
    out = correct_landing(setup.cal, setup.survey_frames, setup.references)
    assert out.calibration is not None
    document = {**calibration_to_dict(setup.cal), "site_note": "span 12-13"}
    document["left"]["operator"] = "mk"
    landed = landed_document(document, out)
    assert landed["site_note"] == "span 12-13" and landed["left"]["operator"] == "mk"
    assert landed["right"]["K"] == document["right"]["K"]
    assert np.allclose(landed["right"]["R"], out.calibration.right.R)
    assert landed["extras"][EXTRAS_KEY]["accepted"]
    assert "R" in document["right"] and np.allclose(document["right"]["R"], setup.cal.right.R)


def _write_cal(tmp_path: Path, frames: object) -> tuple[Path, dict[str, object]]:
    document = {"format": "towerwatch.calibration/1", SURVEY_FRAMES_KEY: frames}
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(document))
    return path, document


def test_survey_frames_are_read_relative_to_the_calibration_file(
    setup: Setup, tmp_path: Path
) -> None:
    (tmp_path / "frames").mkdir()
    for side in SIDES:
        cv2.imwrite(str(tmp_path / "frames" / f"{side}.png"), setup.survey_frames[side])
    path, doc = _write_cal(tmp_path, {s: f"frames/{s}.png" for s in SIDES})
    frames = read_survey_frames(path, doc, (1920, 1080))
    assert frames is not None
    assert all(np.array_equal(frames[s], setup.survey_frames[s]) for s in SIDES)
    assert read_survey_frames(path, {"format": "towerwatch.calibration/1"}, (1920, 1080)) is None


@pytest.mark.parametrize(
    ("frames", "message"),
    [
        ({"left": "l.png"}, "must name a left and a right image"),
        ("both.png", "must name a left and a right image"),
        ({"left": "l.png", "right": 3}, "survey_frames.right must be a path"),
        ({"left": "missing.png", "right": "r.png"}, r"left survey frame .*missing.png: No such"),
        ({"left": "text.png", "right": "r.png"}, "text.png is not a readable image"),
        ({"left": "l.png", "right": "small.png"}, "small.png is 64x48, the calibration's"),
    ],
)
def test_an_unusable_survey_frame_is_named(tmp_path: Path, frames: object, message: str) -> None:
    frame = np.full((1080, 1920, 3), 80, np.uint8)
    cv2.imwrite(str(tmp_path / "l.png"), frame)
    cv2.imwrite(str(tmp_path / "r.png"), frame)
    cv2.imwrite(str(tmp_path / "small.png"), frame[:48, :64])
    (tmp_path / "text.png").write_text("not a picture")
    path, doc = _write_cal(tmp_path, frames)
    with pytest.raises(InputError, match=message) as info:
        read_survey_frames(path, doc, (1920, 1080))
    assert str(path) in str(info.value)
