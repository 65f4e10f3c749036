"""Reference frames round-trip beside a calibration file and feed re-registration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from towerwatch.capture.reference import load_reference_frames, save_reference_frames
from towerwatch.capture.registration import corrected_camera
from towerwatch.devices.base import PTZPosition
from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import load_scene


@pytest.fixture(scope="module")
def setup() -> tuple:
    scene = load_scene("demo")
    renderer = Renderer(scene)
    poses = {s: preset_position(getattr(scene, s)) for s in ("left", "right")}
    cams = {s: camera_at(getattr(scene, s), p) for s, p in poses.items()}
    cal = StereoCalibration(scene.image_size, cams["left"], cams["right"])
    images = {s: renderer.render(c) for s, c in cams.items()}
    return scene, renderer, cal, images


def test_saved_frames_come_back_lossless_with_their_cameras(tmp_path: Path, setup: tuple) -> None:
    _, _, cal, images = setup
    cal_path = tmp_path / "view1.json"
    doc = save_reference_frames(cal_path, images, calibration_to_dict(cal))
    cal_path.write_text(json.dumps(doc))
    assert doc["reference_frames"] == {"left": "view1.left.png", "right": "view1.right.png"}
    back = json.loads(cal_path.read_text())
    refs = load_reference_frames(cal_path, back, calibration_from_dict(back))
    for side in ("left", "right"):
        assert np.array_equal(refs[side].image, images[side])
        assert np.allclose(refs[side].camera.R, cal.camera(side).R)


def test_a_drifted_view_is_corrected_against_the_stored_frame(tmp_path: Path, setup: tuple) -> None:
    scene, renderer, cal, images = setup
    cal_path = tmp_path / "v.json"
    doc = save_reference_frames(cal_path, images, calibration_to_dict(cal))
    refs = load_reference_frames(cal_path, doc, cal)
    p = preset_position(scene.left)
    drifted = camera_at(scene.left, PTZPosition(p.pan_deg + 0.1, p.tilt_deg - 0.05, p.zoom))
    fixed = corrected_camera(refs["left"], renderer.render(drifted))
    assert angle_between_rotations_deg(fixed.R, drifted.R) < 0.005


def test_missing_or_wrong_size_frames_are_refused(tmp_path: Path, setup: tuple) -> None:
    _, _, cal, images = setup
    cal_path = tmp_path / "c.json"
    with pytest.raises(InputError, match="reference_frames"):
        load_reference_frames(cal_path, calibration_to_dict(cal), cal)
    doc = save_reference_frames(cal_path, {s: im[::2, ::2] for s, im in images.items()}, {})
    with pytest.raises(InputError, match="calibration is for 1920x1080"):
        load_reference_frames(cal_path, doc, cal)
    (tmp_path / "c.left.png").unlink()
    with pytest.raises(InputError, match="missing or unreadable"):
        load_reference_frames(cal_path, doc, cal)
