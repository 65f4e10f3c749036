"""Pinhole camera with OpenCV distortion: round trips, known values, invalid input (GCS, z up)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from towerwatch.geometry.camera import (
    Camera,
    cam_from_gcs,
    depth_m,
    distort_normalized,
    normalized_from_pixels,
    project,
    rays_gcs,
    undistort_normalized,
    undistort_pixels,
)
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.ptz import R_from_pan_tilt

# The camera of the CONTRACTS.md calibration example.
K_CONTRACT = np.array([[5390.0, 0, 960.0], [0, 5390.0, 540.0], [0, 0, 1]])
R_CONTRACT = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
T_CONTRACT = np.array([1.0, 13.0, 0.0])


@pytest.fixture
def contract_cam() -> Camera:
    return Camera(K_CONTRACT, np.zeros(5), R_CONTRACT, T_CONTRACT)


# --------------------------------------------------------------------------- known values


def test_contract_example_centre_is_minus_one_zero_thirteen(contract_cam: Camera) -> None:
    np.testing.assert_allclose(contract_cam.center_gcs, [-1.0, 0.0, 13.0], atol=1e-12)
    assert contract_cam.focal_px == 5390.0


def test_contract_example_looks_along_plus_y_with_z_up(contract_cam: Camera) -> None:
    # straight ahead of the centre along +y lands on the principal point
    ahead = np.array([[-1.0, 100.0, 13.0]])
    np.testing.assert_allclose(project(contract_cam, ahead), [[960.0, 540.0]], atol=1e-9)
    assert depth_m(contract_cam, ahead)[0] == pytest.approx(100.0)
    # 1 m higher (z up) goes up in the image (smaller v), 1 m to +x goes right (larger u)
    up = project(contract_cam, [[-1.0, 100.0, 14.0]])[0]
    right = project(contract_cam, [[0.0, 100.0, 13.0]])[0]
    np.testing.assert_allclose(up, [960.0, 540.0 - 53.9], atol=1e-9)
    np.testing.assert_allclose(right, [960.0 + 53.9, 540.0], atol=1e-9)


def test_contract_rotation_equals_ptz_zero_pose() -> None:
    np.testing.assert_array_equal(R_from_pan_tilt(0.0, 0.0), R_CONTRACT)


def test_projection_matrix_agrees_with_project(contract_cam: Camera) -> None:
    X = np.array([[3.0, 80.0, 1.7], [-6.0, 95.0, 0.0]])
    xh = np.hstack([X, np.ones((2, 1))]) @ contract_cam.P.T
    np.testing.assert_allclose(xh[:, :2] / xh[:, 2:], project(contract_cam, X), atol=1e-9)


def test_project_matches_opencv_with_distortion() -> None:
    R = R_from_pan_tilt(3.0, 7.0, 0.4)
    C = np.array([-1.0, 0.0, 13.0])
    dist = np.array([-0.08, 0.4, 0.001, -0.0005, 0.02])
    cam = Camera(np.array([[5184.2, 0.0, 963.5], [0, 5184.2, 541.2], [0, 0, 1]]), dist, R, -R @ C)
    X = np.array([[x, y, z] for x in (-10.0, 0.0, 10.0) for y in (75.0, 95.0) for z in (0.0, 4.0)])
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(project(cam, X), ref.reshape(-1, 2), atol=1e-6)


def test_distort_known_value() -> None:
    out = distort_normalized(np.array([[0.1, 0.0]]), np.array([0.5, 0, 0, 0, 0]))
    np.testing.assert_allclose(out, [[0.1 * (1 + 0.5 * 0.01), 0.0]], atol=1e-15)


def test_short_distortion_is_padded_with_zeros() -> None:
    cam = Camera(K_CONTRACT, [-0.1, 0.2, 0.0, 0.0])
    np.testing.assert_array_equal(cam.dist, [-0.1, 0.2, 0.0, 0.0, 0.0])


def test_depth_is_negative_behind_the_camera(contract_cam: Camera) -> None:
    np.testing.assert_allclose(depth_m(contract_cam, [[-1.0, -20.0, 13.0]]), [-20.0])


def test_with_pose_keeps_intrinsics() -> None:
    cam = Camera(K_CONTRACT, [0.01, 0, 0, 0, 0])
    moved = cam.with_pose(R_CONTRACT, T_CONTRACT)
    np.testing.assert_array_equal(moved.K, K_CONTRACT)
    np.testing.assert_array_equal(moved.dist, cam.dist)
    np.testing.assert_allclose(moved.center_gcs, [-1.0, 0.0, 13.0])


# --------------------------------------------------------------------------- invalid input


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"K": [[np.nan, 0, 960], [0, 5390, 540], [0, 0, 1]]}, "nan"),
        ({"t": [1.0, np.inf, 0.0]}, "nan"),
        ({"dist": [0.0, np.nan, 0, 0, 0]}, "nan"),
        ({"R": [[1.0, 0, 0], [0, 0, -1], [0, 1, np.nan]]}, "nan"),
        ({"R": [[1.0, 0, 0], [0, 1, 0], [0, 0, 2.0]]}, "rotation"),  # not orthonormal
        ({"R": [[1.0, 0, 0], [0, 1, 0], [0, 0, -1.0]]}, "rotation"),  # a reflection
        ({"R": [[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]}, "rotation"),  # sheared
        ({"K": [[-5390.0, 0, 960], [0, 5390, 540], [0, 0, 1]]}, "focal"),
        ({"K": [[0.0, 0, 960], [0, 5390, 540], [0, 0, 1]]}, "focal"),
        ({"dist": [0.0] * 6}, "coefficients"),
    ],
)
def test_invalid_camera_raises_input_error(kwargs: dict, words: str) -> None:
    args = {"K": K_CONTRACT, "dist": np.zeros(5), "R": R_CONTRACT, "t": T_CONTRACT, **kwargs}
    with pytest.raises(InputError, match=f"(?i){words}"):
        Camera(**args)


def test_points_of_the_wrong_shape_raise_input_error(contract_cam: Camera) -> None:
    with pytest.raises(InputError, match="shape"):
        project(contract_cam, np.zeros((4, 2)))
    with pytest.raises(InputError, match="shape"):
        rays_gcs(contract_cam, np.zeros((4, 3)))


# --------------------------------------------------------------------------- round trips

angles = st.floats(-180.0, 180.0, allow_nan=False)
tilts = st.floats(-60.0, 80.0, allow_nan=False)
rolls = st.floats(-10.0, 10.0, allow_nan=False)
moderate_dist = st.tuples(
    st.floats(-0.25, 0.25),
    st.floats(-0.1, 0.1),
    st.floats(-0.005, 0.005),
    st.floats(-0.005, 0.005),
    st.floats(-0.05, 0.05),
)


@st.composite
def cameras(draw: st.DrawFn) -> Camera:
    f = draw(st.floats(500.0, 20000.0))
    aspect = draw(st.floats(0.95, 1.05))
    cx, cy = draw(st.floats(800.0, 1100.0)), draw(st.floats(450.0, 650.0))
    skew = draw(st.floats(-2.0, 2.0))
    K = np.array([[f, skew, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])
    R = R_from_pan_tilt(draw(angles), draw(tilts), draw(rolls))
    C = np.array(draw(st.tuples(*[st.floats(-50.0, 50.0)] * 3)))
    dist = np.array(draw(st.one_of(st.just((0.0,) * 5), moderate_dist)))
    return Camera(K, dist, R, -R @ C)


@st.composite
def cameras_and_points(draw: st.DrawFn) -> tuple[Camera, np.ndarray]:
    """A camera and points in its field of view (|x/z|, |y/z| <= 0.3), 1 to 500 m away."""
    cam = draw(cameras())
    n = draw(st.integers(1, 6))
    xs = draw(
        st.lists(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), min_size=n, max_size=n)
    )
    zs = draw(st.lists(st.floats(1.0, 500.0), min_size=n, max_size=n))
    x_cam = np.array([[a * z, b * z, z] for (a, b), z in zip(xs, zs, strict=True)])
    X_gcs = (x_cam - cam.t) @ cam.R  # R^T (x_cam - t)
    return cam, X_gcs


@settings(max_examples=150, deadline=None)
@given(cameras_and_points())
def test_project_then_back_project_hits_the_point_direction(case: tuple) -> None:
    cam, X = case
    np.testing.assert_allclose(cam_from_gcs(cam, X)[:, 2], depth_m(cam, X))
    rays = rays_gcs(cam, project(cam, X))
    want = X - cam.center_gcs
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    # angle between ray and true direction below 1e-8 rad
    np.testing.assert_allclose(rays, want, atol=1e-8)


@settings(max_examples=150, deadline=None)
@given(cameras_and_points())
def test_undistort_pixels_is_the_ideal_pinhole_projection(case: tuple) -> None:
    cam, X = case
    ideal = Camera(cam.K, np.zeros(5), cam.R, cam.t)
    np.testing.assert_allclose(undistort_pixels(cam, project(cam, X)), project(ideal, X), atol=1e-5)


@settings(max_examples=300, deadline=None)
@given(
    moderate_dist,
    st.lists(st.tuples(st.floats(-0.35, 0.35), st.floats(-0.35, 0.35)), min_size=1, max_size=8),
)
def test_distort_undistort_round_trip(dist: tuple, pts: list) -> None:
    d = np.array(dist)
    x = np.array(pts, dtype=np.float64)
    np.testing.assert_allclose(undistort_normalized(distort_normalized(x, d), d), x, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(moderate_dist, st.tuples(st.floats(-0.35, 0.35), st.floats(-0.35, 0.35)))
def test_undistort_agrees_with_opencv(dist: tuple, pt: tuple) -> None:
    d = np.array(dist)
    xd = distort_normalized(np.array([pt]), d)
    ref = cv2.undistortPoints(
        xd.reshape(-1, 1, 2),
        np.eye(3),
        d,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14),
    )
    np.testing.assert_allclose(undistort_normalized(xd, d), ref.reshape(-1, 2), atol=1e-8)


def test_zero_distortion_undistort_is_identity_copy() -> None:
    x = np.array([[0.2, -0.1]])
    out = undistort_normalized(x, np.zeros(5))
    np.testing.assert_array_equal(out, x)
    assert out is not x


def test_normalized_from_pixels_inverts_K_with_skew() -> None:
    K = np.array([[1000.0, 3.0, 960.0], [0.0, 1010.0, 540.0], [0.0, 0.0, 1.0]])
    cam = Camera(K)
    xn = np.array([[0.1, -0.2], [0.0, 0.0], [-0.3, 0.25]])
    uv = np.hstack([xn, np.ones((3, 1))]) @ K.T
    np.testing.assert_allclose(normalized_from_pixels(cam, uv[:, :2]), xn, atol=1e-12)


@pytest.mark.parametrize(
    "K",
    [
        [[1000.0, 0, 960], [0, 1000, 540], [0, 0, 2.0]],
        [[1000.0, 0, 960], [5.0, 1000, 540], [0, 0, 1]],
        [[1000.0, 0, 960], [0, 1000, 540], [0.001, 0, 1]],
    ],
    ids=["K22_is_2", "K10_nonzero", "K20_nonzero"],
)
def test_non_normalized_K_is_refused_or_projected_consistently(K: list) -> None:
    X = np.array([[0.1, 0.2, 10.0]])
    try:
        cam = Camera(np.array(K))
    except InputError:
        return
    xh = np.hstack([X, np.ones((1, 1))]) @ cam.P.T
    np.testing.assert_allclose(project(cam, X), xh[:, :2] / xh[:, 2:], atol=1e-9)
