"""Checkerboard stereo calibration against seeded synthetic corners from known cameras.

Lab range (board ~1 m at 2-6 m) recovers the cameras; the paper's 3 m x 4 m board at 80 m
(section 2.1) fits its own corners to sub-pixel RMS yet reconstructs everything else wrongly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.geometry.boards import calibrate_boards, view_rms_limit_px
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, normalized_from_pixels, project
from towerwatch.geometry.errors import DegenerateSurvey, InputError
from towerwatch.sim.board_images import LabRig, board_points, lab_rig, random_board_poses
from towerwatch.sim.observe import (
    board_corners_gcs,
    obstacle_end_points,
    pole_markers,
    true_cameras,
)
from towerwatch.sim.scene import load_scene

PATTERN = (9, 6)
SQUARE_M = 0.1
N_CORNERS = PATTERN[0] * PATTERN[1]


def lab_views(
    rig: LabRig, n: int, seed: int, sigma_px: float
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[str]]:
    """(object points, left pixels, right pixels, names) of n seeded noisy board views."""
    rng = np.random.default_rng(seed)
    poses = random_board_poses(rig, n, rng, PATTERN, SQUARE_M)
    obj = board_points(PATTERN, SQUARE_M)
    uv_l = [p.uv_left + rng.normal(0.0, sigma_px, p.uv_left.shape) for p in poses]
    uv_r = [p.uv_right + rng.normal(0.0, sigma_px, p.uv_right.shape) for p in poses]
    return [obj] * n, uv_l, uv_r, [p.name for p in poses]


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a R_b^T, degrees."""
    c = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def triangulate_linear(cal: StereoCalibration, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of pixel pairs (N, 2) in the calibration's frame, metres."""
    out = []
    for a, b in zip(uv_l, uv_r, strict=True):
        rows = []
        for cam, uv in ((cal.left, a), (cal.right, b)):
            xn = normalized_from_pixels(cam, uv[None])[0]
            P = np.hstack([cam.R, cam.t[:, None]])
            rows += [xn[0] * P[2] - P[0], xn[1] * P[2] - P[1]]
        X = np.linalg.svd(np.array(rows))[2][-1]
        out.append(X[:3] / X[3])
    return np.array(out)


# --- lab range -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("f_left", "f_right", "converge_m", "dist"),
    [
        (1500.0, 1530.0, 3.0, (0.0,) * 5),
        (2400.0, 2450.0, 4.0, (-0.12, 0.2, 0.0, 0.0, 0.0)),
        (5200.0, 5100.0, 5.0, (0.0,) * 5),  # the paper's working zoom
    ],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lab_range_recovers_focal_and_baseline(
    f_left: float, f_right: float, converge_m: float, dist: tuple[float, ...], seed: int
) -> None:
    # measured over 8 seeds at 0.1 px: |df/f| <= 0.11 %, |dB/B| <= 0.08 %
    rig = lab_rig(f_left, f_right, 0.5, converge_m, dist_left=dist, dist_right=dist)
    obj, uv_l, uv_r, names = lab_views(rig, 15, seed, sigma_px=0.1)
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert cal.outliers == ()
    assert abs(cal.left.focal_px / rig.left.focal_px - 1) < 0.005
    assert abs(cal.right.focal_px / rig.right.focal_px - 1) < 0.005
    true_baseline = float(np.linalg.norm(rig.right.center_gcs - rig.left.center_gcs))
    assert abs(cal.baseline_m / true_baseline - 1) < 0.01
    assert rotation_error_deg(cal.right.R, rig.right.R) < 0.05
    assert np.allclose(cal.left.K[:2, 2], rig.left.K[:2, 2], atol=5.0)
    assert cal.extras["stereo_rms_px"] == pytest.approx(0.1 * np.sqrt(2), rel=0.2)


def test_noise_free_views_are_recovered_exactly() -> None:
    rig = lab_rig(2400.0, 2450.0, 0.5, 4.0, dist_left=(-0.1, 0.15, 0, 0, 0))
    obj, uv_l, uv_r, names = lab_views(rig, 10, seed=4, sigma_px=0.0)
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert np.allclose(cal.left.K, rig.left.K, rtol=1e-6, atol=1e-4)
    assert np.allclose(cal.right.K, rig.right.K, rtol=1e-6, atol=1e-4)
    assert np.allclose(cal.left.dist, rig.left.dist, atol=1e-4)  # k2 is weak in a narrow field
    assert np.allclose(cal.right.R, rig.right.R, atol=1e-6)  # float32 pixels inside OpenCV
    assert np.allclose(cal.right.t, rig.right.t, atol=1e-6)
    assert cal.extras["stereo_rms_px"] < 1e-4


def test_result_is_in_wcs_with_diagnostics_and_round_trips() -> None:
    rig = lab_rig()
    obj, uv_l, uv_r, names = lab_views(rig, 6, seed=7, sigma_px=0.2)
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert (cal.frame, cal.method, cal.image_size) == ("wcs", "checkerboard", (1920, 1080))
    assert np.array_equal(cal.left.R, np.eye(3)) and np.array_equal(cal.left.t, np.zeros(3))
    for side in ("left", "right"):
        fit = cal.fits[side]
        assert len(fit.residuals_px) == 6 * N_CORNERS
        assert f"{names[2]}:{N_CORNERS - 1}" in fit.residuals_px
        res = np.array(list(fit.residuals_px.values()))
        assert fit.rms_px == pytest.approx(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    ex = cal.extras
    assert ex["views_used"] == names and ex["views_rejected"] == []
    assert set(ex["view_rms_px"]) == set(names)
    assert ex["stereo_rms_px"] == pytest.approx(ex["opencv_stereo_rms_px"], rel=1e-3)
    back = calibration_from_dict(json.loads(json.dumps(calibration_to_dict(cal))))
    assert back.frame == "wcs" and back.method == "checkerboard"
    assert np.allclose(back.right.K, cal.right.K) and np.allclose(back.right.t, cal.right.t)
    assert back.baseline_m == pytest.approx(cal.baseline_m)


def test_default_names_and_fixed_distortion() -> None:
    rig = lab_rig(dist_left=(-0.3, 0.0, 0, 0, 0))
    obj, uv_l, uv_r, _ = lab_views(rig, 5, seed=3, sigma_px=0.1)
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, fix_distortion=True)
    free = calibrate_boards(obj, uv_l, uv_r, rig.image_size)
    assert cal.extras["views_used"] == [f"view{i:02d}" for i in range(5)]
    assert not np.any(cal.left.dist) and not np.any(cal.right.dist)
    assert free.left.dist[0] == pytest.approx(-0.3, abs=0.03)
    # the left lens does distort: forcing zero distortion shows up in the residuals
    assert cal.fits["left"].rms_px > 1.5 * free.fits["left"].rms_px


# --- outlier views -------------------------------------------------------------------------


def test_board_moved_between_exposures_is_rejected() -> None:
    rig = lab_rig()
    obj, uv_l, uv_r, names = lab_views(rig, 10, seed=11, sigma_px=0.1)
    _, _, uv_r_other, _ = lab_views(rig, 10, seed=12, sigma_px=0.1)
    uv_r[4] = uv_r_other[4]  # right image of view 4 shows the board at another pose
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert cal.outliers == (names[4],)
    assert names[4] not in cal.extras["views_used"]
    assert cal.extras["rejected_view_rms_px"][names[4]] > cal.extras["view_rms_limit_px"]
    assert not any(k.startswith(f"{names[4]}:") for k in cal.fits["left"].residuals_px)
    assert abs(cal.right.focal_px / rig.right.focal_px - 1) < 0.005


def test_reversed_corner_order_in_one_image_is_rejected() -> None:
    rig = lab_rig()
    obj, uv_l, uv_r, names = lab_views(rig, 8, seed=5, sigma_px=0.1)
    uv_r[2] = uv_r[2][::-1].copy()
    cal = calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert cal.outliers == (names[2],)
    assert abs(cal.baseline_m / 0.5 - 1) < 0.01


def test_rejection_that_leaves_too_few_views_is_degenerate() -> None:
    rig = lab_rig()
    obj, uv_l, uv_r, names = lab_views(rig, 3, seed=2, sigma_px=0.1)
    uv_r[1] = uv_r[1][::-1].copy()
    with pytest.raises(DegenerateSurvey, match="only 2 remain") as err:
        calibrate_boards(obj, uv_l, uv_r, rig.image_size, names=names)
    assert names[1] in err.value.ids


def test_view_rms_limit_is_robust() -> None:
    assert view_rms_limit_px([0.1, 0.12, 0.11, 0.1, 50.0]) == pytest.approx(0.5)
    assert view_rms_limit_px([0.4, 0.5, 0.6, 30.0, 40.0]) == pytest.approx(1.8)
    assert view_rms_limit_px([0.0, 0.0, 0.0], floor_px=0.25) == 0.25


# --- bad input -----------------------------------------------------------------------------


@pytest.fixture
def views() -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[str]]:
    return lab_views(lab_rig(), 5, seed=9, sigma_px=0.1)


def test_too_few_views_is_degenerate(views) -> None:
    obj, uv_l, uv_r, names = views
    with pytest.raises(DegenerateSurvey, match="at least 3 board views, got 2"):
        calibrate_boards(obj[:2], uv_l[:2], uv_r[:2], (1920, 1080), names=names[:2])


def test_nan_pixel_names_the_view(views) -> None:
    obj, uv_l, uv_r, names = views
    uv_r[3] = uv_r[3].copy()
    uv_r[3][7, 1] = np.nan
    with pytest.raises(InputError, match="NaN") as err:
        calibrate_boards(obj, uv_l, uv_r, (1920, 1080), names=names)
    assert err.value.ids == [names[3]]


def test_mismatched_view_counts(views) -> None:
    obj, uv_l, uv_r, names = views
    with pytest.raises(InputError, match="5 object point sets, 5 left and 4 right"):
        calibrate_boards(obj, uv_l, uv_r[:4], (1920, 1080))
    with pytest.raises(InputError, match="5 views but 4 names"):
        calibrate_boards(obj, uv_l, uv_r, (1920, 1080), names=names[:4])


def test_mismatched_corner_counts_within_a_view(views) -> None:
    obj, uv_l, uv_r, names = views
    uv_l[1] = uv_l[1][:-1]
    with pytest.raises(InputError, match=f"{N_CORNERS} object points but {N_CORNERS - 1} left"):
        calibrate_boards(obj, uv_l, uv_r, (1920, 1080), names=names)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("nonplanar", "board plane z = 0"),
        ("duplicate", "duplicate view names"),
        ("shape", r"must be \(N, 2\)"),
        ("size", "image_size"),
        ("size3", "image_size"),
    ],
)
def test_malformed_input(views, change: str, message: str) -> None:
    obj, uv_l, uv_r, names = views
    obj = [o.copy() for o in obj]
    size = (1920, 1080)
    if change == "nonplanar":
        obj[0][5, 2] = 0.01
    elif change == "duplicate":
        names = [names[0]] * len(names)
    elif change == "shape":
        uv_l[0] = np.hstack([uv_l[0], np.ones((N_CORNERS, 1))])
    elif change == "size":
        size = (0, 1080)
    elif change == "size3":
        size = (1920, 1080, 3)
    with pytest.raises(InputError, match=message):
        calibrate_boards(obj, uv_l, uv_r, size, names=names)


def test_parallel_boards_are_degenerate() -> None:
    rig = lab_rig()
    obj = board_points(PATTERN, SQUARE_M)
    uv_l, uv_r = [], []
    for k in range(5):  # the same frontal board slid around: no perspective, no focal length
        t = np.array([-0.4 + 0.05 * k, -0.25 + 0.03 * k, 3.0 + 0.4 * k])
        X = obj + t
        uv_l.append(project(rig.left, X))
        uv_r.append(project(rig.right, X))
    with pytest.raises(DegenerateSurvey):
        calibrate_boards([obj] * 5, uv_l, uv_r, rig.image_size)


# --- the paper's 80 m board (section 2.1) ------------------------------------------------


def paper_board_calibration(seed: int, **kwargs) -> tuple[StereoCalibration, Camera, Camera]:
    """Calibrate from the paper scene's five 4 m x 3 m boards at 80 m with 0.5 px click noise."""
    scene = load_scene("paper")
    left, right = true_cameras(scene)
    rng = np.random.default_rng(seed)
    obj, uv_l, uv_r = [], [], []
    for board in scene.checkerboards:
        o, X = board_corners_gcs(board)
        obj.append(o)
        uv_l.append(project(left, X) + rng.normal(0.0, 0.5, (len(X), 2)))
        uv_r.append(project(right, X) + rng.normal(0.0, 0.5, (len(X), 2)))
    names = [b.name for b in scene.checkerboards]
    return calibrate_boards(obj, uv_l, uv_r, scene.image_size, names=names, **kwargs), left, right


def test_paper_boards_are_refused_by_default() -> None:
    with pytest.raises(DegenerateSurvey, match="do not determine the left focal length"):
        paper_board_calibration(seed=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_boards_at_80m_give_a_wrong_reconstruction(seed: int) -> None:
    cal, left, right = paper_board_calibration(seed, max_focal_sigma_ratio=None)
    scene = load_scene("paper")

    # the fit looks fine: residuals at the click noise (0.5 px per axis -> ~0.7 px)
    assert cal.extras["stereo_rms_px"] < 1.0
    sigma = cal.extras["mono_intrinsics_sigma_px"]["left"]["fx"] / cal.left.focal_px
    assert sigma > 0.05  # measured 9.4-11.8 %; lab range gives 0.1-0.4 %

    # ... but the cameras are wrong (measured, seeds 0-2: focal 5.9-15.0 % off; right camera
    # 3.9-19.2 m from where it is, 2 m to the left's right: "not left and right as in reality")
    f_err = max(
        abs(cal.left.focal_px / left.focal_px - 1), abs(cal.right.focal_px / right.focal_px - 1)
    )
    assert f_err > 0.04
    C_right_wcs = left.R @ (right.center_gcs - left.center_gcs)
    assert np.linalg.norm(cal.right.center_gcs - C_right_wcs) > 2.0  # more than the baseline
    assert abs(cal.baseline_m - 2.0) > 1.0

    # corners on the board itself reconstruct well (P1..P6 as in Table 1: within 0.1 m)
    _, X_board = board_corners_gcs(scene.checkerboards[0])
    P = X_board[[0, 3, 6, 28, 31, 34]]  # a 3 x 2 grid of inner corners, 1.5 m x 2 m apart
    P_rec = triangulate_linear(cal, project(left, P), project(right, P))
    edges = [(0, 1), (1, 2), (2, 5), (0, 3), (3, 4), (4, 5)]
    d_true = np.array([np.linalg.norm(P[i] - P[j]) for i, j in edges])
    d_rec = np.array([np.linalg.norm(P_rec[i] - P_rec[j]) for i, j in edges])
    assert np.max(np.abs(d_rec - d_true)) < 0.1

    # ... but off the board the site is distorted: pole-marker distances (measured mean error
    # 25-33 m) and the 1.72 m obstacle heights (measured mean error 1.9-17 m; paper: 16.58 m)
    M = np.array([m[2] for m in pole_markers(scene)])
    M_rec = triangulate_linear(cal, project(left, M), project(right, M))
    i, j = np.triu_indices(len(M), 1)
    d_err = np.abs(
        np.linalg.norm(M_rec[i] - M_rec[j], axis=1) - np.linalg.norm(M[i] - M[j], axis=1)
    )
    assert np.mean(d_err) > 10.0
    ends = obstacle_end_points(scene)
    foot = np.array([e[1] for e in ends])
    top = np.array([e[2] for e in ends])
    h = np.linalg.norm(
        triangulate_linear(cal, project(left, top), project(right, top))
        - triangulate_linear(cal, project(left, foot), project(right, foot)),
        axis=1,
    )
    assert np.mean(np.abs(h - 1.72)) > 1.0


def test_true_cameras_reconstruct_the_paper_site() -> None:
    """The yardstick for the failure above: with the true cameras the same checks pass."""
    scene = load_scene("paper")
    left, right = true_cameras(scene)
    R_wcs = left.R
    truth = StereoCalibration(
        scene.image_size,
        Camera(left.K, left.dist),
        Camera(right.K, right.dist, right.R @ R_wcs.T, right.t - right.R @ R_wcs.T @ left.t),
        frame="wcs",
    )
    M = np.array([m[2] for m in pole_markers(scene)])
    M_rec = triangulate_linear(truth, project(left, M), project(right, M))
    i, j = np.triu_indices(len(M), 1)
    d_err = np.abs(
        np.linalg.norm(M_rec[i] - M_rec[j], axis=1) - np.linalg.norm(M[i] - M[j], axis=1)
    )
    assert np.max(d_err) < 1e-6
