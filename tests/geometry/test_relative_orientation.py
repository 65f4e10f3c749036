"""The survey calibration moved onto tie points: seeded demo surveys against the true cameras."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "monitoring"))
from cycle_fixtures import survey_from  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector  # noqa: E402
from towerwatch.geometry.camera import Camera, normalized_from_pixels, project  # noqa: E402
from towerwatch.geometry.relative_orientation import (  # noqa: E402
    EXTRAS_KEY,
    epipolar_distance_px,
    refine_relative_orientation,
)
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402

W, H = 1920, 1080


@pytest.fixture(scope="module")
def true_cameras() -> dict[str, Camera]:
    scene = load_scene("demo")
    return {
        s: camera_at(getattr(scene, s), preset_position(getattr(scene, s)))
        for s in ("left", "right")
    }


def _survey_calibration(true: dict[str, Camera], seed: int) -> StereoCalibration:
    return calibrate_survey(survey_from(load_scene("demo"), true, np.random.default_rng(seed), 0.3))


def _scene_points(left: Camera, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    xn = np.column_stack([normalized_from_pixels(left, uv), np.ones(len(uv))])
    return (depth_m[:, None] * xn - left.t) @ left.R  # R^T (z x - t), row-wise


def _ties(
    true: dict[str, Camera], rng: np.random.Generator, n: int = 400, noise_px: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Tie points of a corridor: ground near the bottom of the frame, far hills above."""
    uv = np.column_stack([rng.uniform(40, W - 40, n), rng.uniform(60, H - 40, n)])
    depth = np.exp(rng.uniform(np.log(25.0), np.log(800.0), n))
    X = _scene_points(true["left"], uv, depth)
    uv_r = project(true["right"], X)
    keep = (uv_r[:, 0] > 0) & (uv_r[:, 0] < W - 1) & (uv_r[:, 1] > 0) & (uv_r[:, 1] < H - 1)
    return (
        uv[keep] + rng.normal(0, noise_px, (int(keep.sum()), 2)),
        uv_r[keep] + rng.normal(0, noise_px, (int(keep.sum()), 2)),
    )


def _offsets_px(
    true: dict[str, Camera], cal: StereoCalibration, depths: tuple[float, ...]
) -> np.ndarray:
    """|epipolar distance| under cal of true pixel pairs on a grid of the frame, per depth."""
    u, v = np.meshgrid(np.linspace(100, W - 100, 7), np.linspace(80, H - 80, 6))
    uv = np.column_stack([u.ravel(), v.ravel()])
    out = []
    for z in depths:
        X = _scene_points(true["left"], uv, np.full(len(uv), z))
        out.append(np.abs(epipolar_distance_px(cal.left, cal.right, uv, project(true["right"], X))))
    return np.asarray(out)


def test_epipolar_distance_is_zero_for_true_pairs_and_measures_a_shift_across(
    true_cameras: dict[str, Camera],
) -> None:
    rng = np.random.default_rng(1)
    uv_l, uv_r = _ties(true_cameras, rng, noise_px=0.0)
    d = epipolar_distance_px(true_cameras["left"], true_cameras["right"], uv_l, uv_r)
    assert np.max(np.abs(d)) < 1e-6
    # The baseline is horizontal: a vertical shift of the right pixel is across the lines.
    d = epipolar_distance_px(true_cameras["left"], true_cameras["right"], uv_l, uv_r + [0, 2.0])
    assert np.allclose(np.abs(d), 2.0, atol=0.1)


@pytest.mark.parametrize("seed", [2027, 4])
def test_the_update_brings_the_curves_onto_the_scene_across_the_frame(
    true_cameras: dict[str, Camera], seed: int
) -> None:
    cal = _survey_calibration(true_cameras, seed)
    before = _offsets_px(true_cameras, cal, (30.0, 120.0, 400.0))
    assert before.max() > 3.0  # the survey's known weakness, away from its markers
    uv_l, uv_r = _ties(true_cameras, np.random.default_rng(seed))
    ro = refine_relative_orientation(cal, uv_l, uv_r)
    assert ro.accepted, ro.reason
    after = _offsets_px(true_cameras, ro.calibration, (30.0, 120.0, 400.0))
    assert after.max() < 0.3, after.max()
    assert ro.rms_after_px < 0.1 < ro.rms_before_px
    assert ro.prior_p > 1e-3  # a change the survey's own covariance finds plausible
    assert ro.calibration.extras[EXTRAS_KEY]["inliers"] == ro.inliers
    assert ro.calibration.fits == cal.fits  # the survey's diagnostics are kept as they were


def test_gross_tie_points_are_dropped_not_fitted(true_cameras: dict[str, Camera]) -> None:
    cal = _survey_calibration(true_cameras, 2027)
    rng = np.random.default_rng(3)
    uv_l, uv_r = _ties(true_cameras, rng)
    bad = rng.choice(len(uv_l), len(uv_l) // 6, replace=False)
    uv_r[bad, 1] += rng.choice([-1.0, 1.0], len(bad)) * rng.uniform(3.0, 12.0, len(bad))
    ro = refine_relative_orientation(cal, uv_l, uv_r)
    assert ro.accepted, ro.reason
    assert ro.inliers <= len(uv_l) - len(bad) + 3
    assert _offsets_px(true_cameras, ro.calibration, (30.0, 120.0, 400.0)).max() < 0.4


def test_too_few_tie_points_keep_the_survey_calibration(true_cameras: dict[str, Camera]) -> None:
    cal = _survey_calibration(true_cameras, 2027)
    uv_l, uv_r = _ties(true_cameras, np.random.default_rng(5), n=30)
    ro = refine_relative_orientation(cal, uv_l, uv_r)
    assert not ro.accepted and ro.calibration is cal
    assert "at least 40 are needed" in ro.reason


def test_cameras_moved_since_the_survey_are_refused_not_fitted(
    true_cameras: dict[str, Camera],
) -> None:
    cal = _survey_calibration(true_cameras, 2027)
    # The right dome turned by 0.4 degrees (tilt) after the survey, as a bumped camera would.
    moved = dict(true_cameras)
    R = rotation_from_vector(np.array([np.radians(0.4), 0.0, 0.0])) @ true_cameras["right"].R
    moved["right"] = true_cameras["right"].with_pose(R, true_cameras["right"].t)
    uv_l, uv_r = _ties(moved, np.random.default_rng(6))
    ro = refine_relative_orientation(cal, uv_l, uv_r)
    assert not ro.accepted and ro.calibration is cal
    assert "disagrees with the survey calibration" in ro.reason
    assert ro.prior_p < 1e-6


def test_a_calibration_without_covariance_is_kept_with_the_reason(
    true_cameras: dict[str, Camera],
) -> None:
    cal = dataclasses.replace(_survey_calibration(true_cameras, 2027), fits={})
    uv_l, uv_r = _ties(true_cameras, np.random.default_rng(7))
    ro = refine_relative_orientation(cal, uv_l, uv_r)
    assert not ro.accepted and ro.calibration is cal
    assert "no survey covariance" in ro.reason
    assert ro.summary()["rms_after_px"] is None  # JSON-ready: no NaN


def test_tie_point_arrays_of_the_wrong_shape_are_a_clear_error(
    true_cameras: dict[str, Camera],
) -> None:
    cal = _survey_calibration(true_cameras, 2027)
    with pytest.raises(ValueError, match="two \\(n, 2\\) arrays"):
        refine_relative_orientation(cal, np.zeros((50, 2)), np.zeros((49, 2)))
