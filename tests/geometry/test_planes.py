"""Pole-plane calibration (paper section 2.2) against seeded synthetic truth of the paper scene.

Tolerances come from measurements on the paper scene (5 x 5 poles at 75-95 m, f ~ 5100 px,
2 m baseline); the numbers quoted in each test are what the implementation gave, so a test
fails when the estimate gets clearly worse, not on noise.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import DegenerateSurvey, InputError
from towerwatch.geometry.planes import (
    CalibrationPlane,
    calibrate_planes,
    candidate_planes,
    group_planes,
)
from towerwatch.geometry.regulation import regulate_focal, scaled_right_survey
from towerwatch.geometry.survey import Survey
from towerwatch.geometry.triangulation import triangulate
from towerwatch.sim.observe import observe_points, pole_markers, simulate_survey, true_cameras
from towerwatch.sim.scene import Scene, load_scene

F_LEFT, F_RIGHT = 5184.2, 5088.2  # the paper scene's true focal lengths (paper's first fl, fr)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module")
def clean(scene: Scene) -> Survey:
    return simulate_survey(scene, np.random.default_rng(0), sigma_px=0.0)


def noisy(scene: Scene, seed: int, poles: set[str] | None = None) -> Survey:
    return simulate_survey(scene, np.random.default_rng(seed), sigma_px=0.5, poles=poles)


def plane_xyz(survey: Survey, plane: CalibrationPlane) -> np.ndarray:
    by_id = {p.id: p for p in survey.points}
    return np.array([by_id[i].xyz_gcs for i in plane.ids])


def assert_coplanar(survey: Survey, plane: CalibrationPlane) -> None:
    X = plane_xyz(survey, plane)
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    assert sv[2] < 1e-9 * sv[0], f"{plane.name}: markers are not coplanar"
    obj = plane.local_from_gcs(X)
    assert np.all(obj[:, 2] == 0.0)
    # the local frame is metric: distances in (s, h) equal GCS distances
    d_gcs = np.linalg.norm(X[:, None] - X[None], axis=2)
    d_obj = np.linalg.norm(obj[:, None, :2] - obj[None, :, :2], axis=2)
    assert np.allclose(d_gcs, d_obj, atol=1e-9)


def wcs_truth(scene: Scene, X_gcs: np.ndarray) -> np.ndarray:
    left, _ = true_cameras(scene)
    return np.asarray(X_gcs @ left.R.T + left.t)


# --- grouping ----------------------------------------------------------------------------------


def test_full_grid_gives_six_planes_of_four_poles_with_coplanar_markers(clean: Survey) -> None:
    planes = group_planes(clean)
    assert len(planes) == 6
    for plane in planes:
        assert len(plane.poles) == 4
        assert len(plane.ids) == 16
        assert {i.split(".")[0] for i in plane.ids} == set(plane.poles)
        assert_coplanar(clean, plane)
    # a pole may be in several planes, but the planes differ
    assert len({p.poles for p in planes}) == 6
    # on the 5 x 5 grid the best-conditioned choice is the six 45-degree diagonals of 4 poles
    assert sorted({round(p.direction_deg) for p in planes}) == [45, 135]
    assert len({q for p in planes for q in p.poles}) >= 16


def test_columns_seen_edge_on_are_rejected(clean: Survey) -> None:
    usable, rejected = candidate_planes(clean)
    columns = {f"P1{c}-P2{c}-P3{c}-P5{c}" for c in range(1, 6)} | {
        f"P1{c}-P2{c}-P4{c}-P5{c}" for c in range(1, 6)
    }
    rejected_columns = [p for p in rejected if p.name in columns]
    assert len(rejected_columns) == 5  # every column runs along the line of sight
    assert all(p.footprint < 0.12 for p in rejected_columns)  # measured 0.012 - 0.106
    assert not any(abs(p.direction_deg - 90.0) < 1.0 for p in usable)
    assert all(p.footprint >= 0.25 for p in usable)


def test_footprint_is_the_cosine_of_the_plane_obliquity(scene: Scene, clean: Survey) -> None:
    left, _ = true_cameras(scene)
    usable, _ = candidate_planes(clean)
    by_name = {p.name: p for p in usable}
    for name in ("P11-P12-P13-P15", "P12-P23-P34-P45", "P14-P23-P32-P41", "P11-P34"):
        plane = by_name[name]
        X = plane_xyz(clean, plane)
        sight = X.mean(axis=0) - left.center_gcs
        sight /= np.linalg.norm(sight)
        s = np.asarray(plane.s_axis_gcs)
        normal = np.cross(s, [0.0, 0.0, 1.0])
        expected = abs(float(normal @ sight))
        assert plane.footprint == pytest.approx(expected, abs=0.03), name


def test_only_markers_seen_in_both_images_count(clean: Survey) -> None:
    hidden = {"P12.4", "P23.1", "P34.2"}
    survey = clean.without(hidden, side="right")
    for plane in group_planes(survey):
        assert not hidden & set(plane.ids)
        assert_coplanar(survey, plane)


def test_partial_subset_planes_have_two_to_four_poles(scene: Scene) -> None:
    survey = noisy(scene, 0, poles=set(scene.partial_poles))
    planes = group_planes(survey)
    assert 3 <= len(planes) <= 6
    for plane in planes:
        assert 2 <= len(plane.poles) <= 4
        assert set(plane.poles) <= set(scene.partial_poles)
        assert_coplanar(survey, plane)


def test_random_subsets_either_group_or_fail_by_name(clean: Survey) -> None:
    rng = np.random.default_rng(7)
    names = sorted({p.pole for p in clean.points if p.pole})
    grouped = 0
    for _ in range(12):
        poles = set(rng.choice(names, size=int(rng.integers(3, 9)), replace=False).tolist())
        survey = clean.subset({p.id for p in clean.points if p.pole in poles})
        try:
            planes = group_planes(survey)
        except DegenerateSurvey as exc:
            assert all(q in str(exc) for q in poles)
            continue
        grouped += 1
        assert len(planes) >= 3
        assert len({round(p.direction_deg) for p in planes}) >= 2
        for plane in planes:
            assert 2 <= len(plane.poles) <= 4
            assert_coplanar(survey, plane)
        cal = calibrate_planes(survey, planes=planes, same_focal=False, fix_principal_point=False)
        assert cal.extras["mono_focal_px"]["left"] == pytest.approx(F_LEFT, abs=0.05)
        assert cal.extras["mono_focal_px"]["right"] == pytest.approx(F_RIGHT, abs=0.05)
    assert grouped >= 6


# --- degenerate surveys, by name -------------------------------------------------------------


def test_all_poles_on_one_line_is_degenerate(scene: Scene) -> None:
    survey = noisy(scene, 0, poles={f"P1{c}" for c in range(1, 6)})
    with pytest.raises(DegenerateSurvey, match=r"only 1 usable calibration planes") as info:
        group_planes(survey)
    assert all(f"P1{c}" in str(info.value) for c in range(1, 6))
    with pytest.raises(DegenerateSurvey):
        calibrate_planes(survey)


def test_one_line_of_sight_is_degenerate_and_says_edge_on(scene: Scene) -> None:
    survey = noisy(scene, 0, poles={"P13", "P23", "P33", "P43"})
    with pytest.raises(DegenerateSurvey, match=r"only 0 usable .* edge-on: P13-P23-P33-P43"):
        group_planes(survey)


def test_too_few_planes_is_degenerate(scene: Scene) -> None:
    # P11-P12 and P12-P21 are usable, P11-P21 runs along the line of sight: two planes
    survey = noisy(scene, 0, poles={"P11", "P12", "P21"})
    with pytest.raises(DegenerateSurvey, match=r"only 2 usable .* P11, P12, P21.*P11-P21"):
        group_planes(survey)


def test_only_parallel_planes_is_degenerate(scene: Scene) -> None:
    # with a strict footprint only the three fronto-parallel rows survive: one orientation
    poles = {f"P{r}{c}" for r in (1, 3, 5) for c in range(1, 6)}
    survey = noisy(scene, 0, poles=poles)
    with pytest.raises(DegenerateSurvey, match="parallel"):
        group_planes(survey, min_footprint=0.95)


@pytest.mark.parametrize(("side", "u"), [("left", 1950.0), ("right", 1950.0)])
def test_pixel_outside_the_image_is_rejected_by_name(clean: Survey, side: str, u: float) -> None:
    p = clean.points[0]
    bad = replace(clean, points=(replace(p, **{f"uv_{side}": (u, 500.0)}), *clean.points[1:]))
    with pytest.raises(InputError, match=rf"pixels outside .*{p.id}:{side}"):
        calibrate_planes(bad)


def test_right_pixels_of_a_resized_image_are_accepted(clean: Survey) -> None:
    # regulation resizes the right image by k: its pixels are checked against the resized size
    from towerwatch.geometry.regulation import scaled_right_survey

    scaled = scaled_right_survey(clean, 1.05)
    assert scaled.image_size_of("right") == (2016, 1134)
    calibrate_planes(scaled)  # must not raise


# --- calibration -------------------------------------------------------------------------------


def test_noise_free_recovers_focals_principal_points_and_baseline(
    scene: Scene, clean: Survey
) -> None:
    cal = calibrate_planes(clean, same_focal=False, fix_principal_point=False)
    left, right = true_cameras(scene)
    assert np.allclose(cal.left.K, left.K, atol=1e-3)
    assert np.allclose(cal.right.K, right.K, atol=1e-3)
    assert cal.baseline_m == pytest.approx(2.0, abs=1e-6)
    # WCS: the right camera's centre is the true one seen from the left camera
    C_r_wcs = left.R @ (right.center_gcs - left.center_gcs)
    assert np.allclose(cal.right.center_gcs, C_r_wcs, atol=1e-6)
    assert max(cal.rms_px().values()) < 1e-6  # type: ignore[type-var]


def test_default_fixed_principal_point_costs_little_without_noise(clean: Survey) -> None:
    # the principal point is held at the image centre (3.5 px / 3.2 px from the truth):
    # measured focal errors 0.24 px and 0.18 px, baseline 1.9988 m
    cal = calibrate_planes(clean, same_focal=False)
    mono = cal.extras["mono_focal_px"]
    assert mono["left"] == pytest.approx(F_LEFT, abs=1.0)
    assert mono["right"] == pytest.approx(F_RIGHT, abs=1.0)
    assert cal.baseline_m == pytest.approx(2.0, abs=0.005)
    assert cal.left.K[0, 2] == 959.5 and cal.left.K[1, 2] == 539.5


def test_result_is_in_wcs_with_mono_focals_planes_and_fits(clean: Survey) -> None:
    cal = calibrate_planes(clean)
    assert isinstance(cal, StereoCalibration)
    assert cal.frame == "wcs" and cal.method == "planes"
    assert np.array_equal(cal.left.R, np.eye(3)) and np.array_equal(cal.left.t, np.zeros(3))
    assert set(cal.extras["mono_focal_px"]) == {"left", "right"}
    assert [p["name"] for p in cal.extras["planes"]] == [p.name for p in group_planes(clean)]
    ids = {i for p in cal.extras["planes"] for i in p["ids"]}
    for side in ("left", "right"):
        fit = cal.fits[side]
        assert set(fit.residuals_px) == ids and fit.covariance is None
    json.dumps(cal.extras)  # the calibration file writer dumps extras as they are


def test_lab_intrinsics_fix_distortion_and_seed_the_focal(scene: Scene) -> None:
    from towerwatch.geometry.survey import Intrinsics

    survey = simulate_survey(scene, np.random.default_rng(0), sigma_px=0.0, distortion=True)
    left, right = true_cameras(scene, distortion=True)
    K_guess = left.K.copy()
    K_guess[0, 0] = K_guess[1, 1] = 5000.0  # a lab focal 3.5 % off: only a starting value
    lab = {"left": Intrinsics(K_guess, left.dist), "right": Intrinsics(right.K, right.dist)}
    cal = calibrate_planes(replace(survey, intrinsics=lab), same_focal=False)
    assert np.array_equal(cal.left.dist, left.dist)
    assert cal.extras["mono_focal_px"]["left"] == pytest.approx(F_LEFT, abs=1e-3)
    assert cal.extras["mono_focal_px"]["right"] == pytest.approx(F_RIGHT, abs=1e-3)
    # without the lab distortion the same data is fitted worse (measured 0.12 px rms)
    plain = calibrate_planes(survey, same_focal=False)
    assert min(plain.rms_px().values()) > 0.05  # type: ignore[type-var]
    assert max(cal.rms_px().values()) < 1e-6  # type: ignore[type-var]


def test_same_focal_model_pushes_the_right_camera_forward(clean: Survey) -> None:
    # the paper's Fig. 5a: with unequal true focals the ideal model puts the right camera ahead
    cal = calibrate_planes(clean, same_focal=True)
    assert cal.left.K[0, 0] == cal.right.K[0, 0]
    assert cal.right.center_gcs[2] < -1.0  # measured -1.6 m: ahead of the left camera
    assert cal.extras["mono_focal_px"]["left"] == pytest.approx(F_LEFT, abs=1.0)


def test_scaled_right_pixels_beyond_the_image_are_accepted(clean: Survey) -> None:
    k = 1.2  # right pixels reach u = 1948 > 1920
    scaled = scaled_right_survey(clean, k)
    assert max(p.uv_right[0] for p in scaled.points if p.uv_right) > 1920
    cal = calibrate_planes(scaled, same_focal=False, fix_principal_point=False)
    assert cal.extras["mono_focal_px"]["right"] == pytest.approx(k * F_RIGHT, abs=1e-2)


def test_regulation_trace_follows_the_paper(clean: Survey) -> None:
    cal = regulate_focal(calibrate_planes, clean)
    steps = cal.regulation
    assert steps[0].k == 1.0
    assert steps[1].k == pytest.approx(steps[0].fl_px / steps[0].fr_px)  # Eq. 1
    assert abs(steps[-1].epsilon_px) < 1.0 and cal.extras["regulation"]["converged"]
    assert len(steps) <= 10  # measured 8 (the paper needed 9)
    assert cal.extras["regulation"]["k"] == pytest.approx(F_LEFT / F_RIGHT, rel=1e-3)
    # folded back to original pixels the right focal is the true one (measured 5085.9)
    assert cal.right.focal_px == pytest.approx(F_RIGHT, rel=2e-3)
    assert cal.baseline_m == pytest.approx(2.0, abs=0.01)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_regulated_beats_unregulated_on_marker_positions(scene: Scene, seed: int) -> None:
    survey = noisy(scene, seed)
    marks = observe_points(
        scene, [(m, X) for m, _, X in pole_markers(scene)], np.random.default_rng(99), sigma_px=0.0
    )
    X_true = wcs_truth(scene, np.array([p.X_gcs for p in marks]))
    uv_l = [p.uv_left for p in marks]
    uv_r = [p.uv_right for p in marks]

    def rms_m(cal: StereoCalibration) -> float:
        X = triangulate(cal, uv_l, uv_r).X
        return float(np.sqrt(np.mean(np.sum((X - X_true) ** 2, axis=1))))

    unregulated = rms_m(calibrate_planes(survey))
    regulated = rms_m(regulate_focal(calibrate_planes, survey))
    # measured (seeds 0-9): unregulated 0.57-1.41 m, regulated 0.11-0.41 m, ratio <= 0.38
    assert unregulated > 0.5
    assert regulated < 0.25
    assert regulated < 0.5 * unregulated


def test_mono_focal_noise_at_half_a_pixel(scene: Scene) -> None:
    # 20 seeds measured: focal error sd 11 px (left) and 17 px (right), |max| < 45 px
    errors = []
    for seed in range(5):
        mono = calibrate_planes(noisy(scene, seed), same_focal=False).extras["mono_focal_px"]
        errors += [mono["left"] - F_LEFT, mono["right"] - F_RIGHT]
    assert max(abs(e) for e in errors) < 45.0
    assert math.sqrt(np.mean(np.square(errors))) < 25.0
