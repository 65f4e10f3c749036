"""PTZ pose <-> rotation and zoom <-> focal length (GCS z up, pan clockwise from +y, tilt down)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.ptz import (
    DS2DE4220_MAX_ZOOM,
    R_from_pan_tilt,
    angle_between_rotations_deg,
    focal_px_from_zoom,
    nominal_camera,
    pan_tilt_from_R,
    zoom_from_focal_px,
)
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.scene import load_scene


def _wrap(a: float) -> float:
    """Angle difference wrapped into [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


# --------------------------------------------------------------------------- known values


def test_zero_pose_is_the_contract_rotation() -> None:
    np.testing.assert_array_equal(R_from_pan_tilt(0, 0), [[1, 0, 0], [0, 0, -1], [0, 1, 0]])


@pytest.mark.parametrize(
    ("pan", "tilt", "forward"),
    [
        (0.0, 0.0, [0.0, 1.0, 0.0]),  # 0 looks along +y
        (90.0, 0.0, [1.0, 0.0, 0.0]),  # clockwise from above: +y turns to +x
        (-90.0, 0.0, [-1.0, 0.0, 0.0]),
        (180.0, 0.0, [0.0, -1.0, 0.0]),
        (0.0, 30.0, [0.0, math.cos(math.radians(30)), -0.5]),  # positive tilt looks down
        (0.0, -30.0, [0.0, math.cos(math.radians(30)), 0.5]),
    ],
)
def test_optical_axis_direction(pan: float, tilt: float, forward: list) -> None:
    R = R_from_pan_tilt(pan, tilt)
    np.testing.assert_allclose(R[2], forward, atol=1e-12)  # third row = optical axis in GCS


def test_image_down_points_down_in_gcs_when_level() -> None:
    R = R_from_pan_tilt(37.0, 0.0)
    np.testing.assert_allclose(R[1], [0.0, 0.0, -1.0], atol=1e-12)  # camera y (down) = -z


def test_roll_turns_about_the_optical_axis_only() -> None:
    R0, R1 = R_from_pan_tilt(10.0, 5.0), R_from_pan_tilt(10.0, 5.0, 2.5)
    np.testing.assert_allclose(R1[2], R0[2], atol=1e-12)
    assert angle_between_rotations_deg(R0, R1) == pytest.approx(2.5, abs=1e-9)


def test_doctest_example_values() -> None:
    pan, tilt, roll = pan_tilt_from_R(R_from_pan_tilt(-3.0, 2.0, 0.3))
    assert (pan, tilt, roll) == pytest.approx((-3.0, 2.0, 0.3), abs=1e-9)
    assert focal_px_from_zoom(3.0) == pytest.approx(4.7 * 3.0 / 2.8e-3)
    assert focal_px_from_zoom(1.0) == pytest.approx(1678.571428, abs=1e-5)


def test_zoom_below_one_is_rejected() -> None:
    with pytest.raises(ValueError, match="below 1"):
        focal_px_from_zoom(0.5)


# --------------------------------------------------------------------------- properties


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-179.9, 179.9),
    st.floats(-85.0, 85.0),
    st.floats(-170.0, 170.0),
)
def test_pan_tilt_round_trip(pan: float, tilt: float, roll: float) -> None:
    R = R_from_pan_tilt(pan, tilt, roll)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    p, t, r = pan_tilt_from_R(R)
    assert _wrap(p - pan) == pytest.approx(0.0, abs=1e-7)
    assert t == pytest.approx(tilt, abs=1e-7)
    assert _wrap(r - roll) == pytest.approx(0.0, abs=1e-7)
    np.testing.assert_allclose(R_from_pan_tilt(p, t, r), R, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-180.0, 180.0), st.floats(-5.0, 5.0))
def test_angle_between_level_pans_is_the_pan_difference(pan: float, d: float) -> None:
    a = angle_between_rotations_deg(R_from_pan_tilt(pan, 0.0), R_from_pan_tilt(pan + d, 0.0))
    assert a == pytest.approx(abs(d), abs=1e-5)


@settings(max_examples=200, deadline=None)
@given(st.floats(1.0, DS2DE4220_MAX_ZOOM), st.floats(2.0, 10.0), st.floats(1.0, 5.0))
def test_zoom_focal_round_trip(zoom: float, f_wide_mm: float, pitch_um: float) -> None:
    f = focal_px_from_zoom(zoom, f_wide_mm, pitch_um)
    assert f == pytest.approx(f_wide_mm * zoom / (pitch_um * 1e-3), rel=1e-12)
    assert zoom_from_focal_px(f, f_wide_mm, pitch_um) == pytest.approx(zoom, rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(1.0, DS2DE4220_MAX_ZOOM), st.floats(1.0, DS2DE4220_MAX_ZOOM))
def test_focal_is_proportional_to_zoom(z1: float, z2: float) -> None:
    assert focal_px_from_zoom(z2) / focal_px_from_zoom(z1) == pytest.approx(z2 / z1, rel=1e-12)


def test_the_nominal_camera_of_a_mount_is_the_simulated_dome_but_for_the_lens_table() -> None:
    """With the mount surveyed (position, pan zero, roll), the PTZ reading gives the dome's
    pose exactly; the focal length is the lens table's, a few per cent off the true one."""
    scene = load_scene("demo")
    for spec in (scene.left, scene.right):
        for pose in (preset_position(spec), PTZPosition(spec.pan_deg + 40.0, 12.0, 7.5)):
            true = camera_at(spec, pose)
            cam = nominal_camera(
                spec.position_gcs, pose.pan_deg, pose.tilt_deg, pose.zoom, scene.image_size,
                spec.pan_zero_deg, spec.roll_deg,
            )  # fmt: skip
            assert np.allclose(cam.R, true.R, rtol=0.0, atol=1e-12)
            assert np.allclose(cam.center_gcs, true.center_gcs)
            assert abs(cam.focal_px / true.focal_px - 1.0) < 0.04
            assert cam.K[0, 2] == 959.5 and cam.K[1, 2] == 539.5
    with pytest.raises(ValueError, match="below 1"):
        nominal_camera((0.0, 0.0, 13.0), 0.0, 0.0, 0.5, (1920, 1080))
