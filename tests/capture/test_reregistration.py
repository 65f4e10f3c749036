"""Capture-time re-registration: cameras corrected against their reference frames, or refused."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.capture.errors import CaptureError
from towerwatch.capture.registration import (
    CameraMoved,
    ReferenceFrame,
    ViewObscured,
    corrected_camera,
    corrected_pair,
    reregister,
)
from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CameraSpec, Scene, load_scene
from towerwatch.sim.weather import fog, rain


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def renderer(demo: Scene) -> Renderer:
    return Renderer(demo)


def _at(spec: CameraSpec, dpan_deg: float = 0.0, dtilt_deg: float = 0.0) -> Camera:
    home = preset_position(spec)
    pose = PTZPosition(home.pan_deg + dpan_deg, home.tilt_deg + dtilt_deg, home.zoom)
    return camera_at(spec, pose)


def _reference(renderer: Renderer, name: str, spec: CameraSpec) -> ReferenceFrame:
    cam = _at(spec)
    return ReferenceFrame(name, cam, renderer.render(cam, np.random.default_rng(20)))


def _frame(renderer: Renderer, cam: Camera, seed: int) -> NDArray[np.uint8]:
    return renderer.render(cam, np.random.default_rng(seed))


def test_a_drifted_pair_gets_cameras_that_match_where_the_domes_point(
    renderer: Renderer, demo: Scene
) -> None:
    refs = (_reference(renderer, "left", demo.left), _reference(renderer, "right", demo.right))
    moved = (_at(demo.left, 0.09, -0.04), _at(demo.right, -0.06, 0.1))
    left, right = corrected_pair(
        refs, (_frame(renderer, moved[0], 1), _frame(renderer, moved[1], 2))
    )
    for fixed, truth, ref in zip((left, right), moved, refs, strict=True):
        assert angle_between_rotations_deg(fixed.R, truth.R) < 0.005
        assert angle_between_rotations_deg(ref.camera.R, truth.R) > 0.09
        assert np.allclose(fixed.center_gcs, truth.center_gcs)
        assert np.array_equal(fixed.K, ref.camera.K)


def test_a_camera_that_moved_raises_with_its_name_angle_and_residual(
    renderer: Renderer, demo: Scene
) -> None:
    ref = _reference(renderer, "left", demo.left)
    with pytest.raises(CameraMoved) as err:
        corrected_camera(ref, _frame(renderer, _at(demo.left, 1.5, 0.0), 3))
    e = err.value
    assert isinstance(e, CaptureError) and e.camera == "left"
    assert e.angle_deg == pytest.approx(1.5, abs=0.02)
    assert e.residual_px < 0.5
    assert "left" in str(e) and "1.5" in str(e) and "camera moved" in e.reason


def test_a_blank_frame_is_obscured_not_moved(renderer: Renderer, demo: Scene) -> None:
    """A blank picture shows nothing that says the camera moved: it cannot be measured."""
    ref = _reference(renderer, "right", demo.right)
    blank = np.full_like(ref.image, 90)
    with pytest.raises(ViewObscured, match="right: view obscured.*no structure") as err:
        corrected_camera(ref, blank)
    assert isinstance(err.value, CaptureError) and err.value.check.flat
    assert "tracked" in err.value.reason


@pytest.mark.parametrize("weather", ["rain", "fog"])
def test_weather_that_defeats_registration_is_obscured_with_the_reason(
    renderer: Renderer, demo: Scene, weather: str
) -> None:
    ref = _reference(renderer, "left", demo.left)
    rng = np.random.default_rng(4)
    cur = _frame(renderer, _at(demo.left, 0.04, 0.02), 5)
    cur = rain(cur, rng, 2500) if weather == "rain" else fog(cur, rng, 0.8)
    with pytest.raises(ViewObscured, match="left: view obscured.*in place but hidden") as err:
        reregister(ref, cur)
    assert err.value.check.in_place and err.value.check.zncc >= 0.4


def test_a_camera_that_moved_in_the_rain_is_still_camera_moved(
    renderer: Renderer, demo: Scene
) -> None:
    """Rain also defeats the fine registration of a knocked camera; the coarse view shows
    the move, so the refusal stays CameraMoved, with both reasons."""
    ref = _reference(renderer, "left", demo.left)
    cur = rain(_frame(renderer, _at(demo.left, 1.2, 0.0), 6), np.random.default_rng(7), 2500)
    with pytest.raises(CameraMoved) as err:
        reregister(ref, cur)
    reason = err.value.reason
    assert "does not match its reference" in reason or "exceeds" in reason, reason
