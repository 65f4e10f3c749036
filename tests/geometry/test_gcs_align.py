"""The paper's WCS -> GCS step (section 3.2, Eq. 6-8) against seeded synthetic truth.

Measured on the paper scene at 0.5 px (10 seeds, camera height 13 m given): marker heights
from the calibration alone (noise-free evaluation pixels) 1-10 cm RMS, mean 5 cm; check poles
1-10 cm, mean 4 cm. H before / after focal regulation 1.04-1.94 m / 0.71-1.17 m, where the
true cameras give 0.72-1.21 m (the triangulation noise floor). The tests assert on a few fixed
seeds with margins over those numbers.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.gcs_align import (
    B_GCS_FROM_CAM,
    R_from_angles,
    align_points,
    angles_from_R,
    gcs_from_wcs,
    pole_error_from_points,
    pole_error_m,
)
from towerwatch.geometry.planes import calibrate_planes
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.geometry.regulation import regulate_focal
from towerwatch.geometry.survey import Intrinsics, Survey
from towerwatch.geometry.triangulation import triangulate
from towerwatch.sim.observe import observe_points, pole_markers, simulate_survey, true_cameras
from towerwatch.sim.scene import Scene, load_scene

STATION = np.array([-1.0, 0.0, 13.0])  # the paper scene's left camera


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module")
def exact_wcs(scene: Scene) -> tuple[Survey, StereoCalibration]:
    """Noise-free survey with lab distortion and its exact WCS calibration."""
    survey = simulate_survey(scene, np.random.default_rng(0), sigma_px=0.0, distortion=True)
    left, right = true_cameras(scene, distortion=True)
    lab = {"left": Intrinsics(left.K, left.dist), "right": Intrinsics(right.K, right.dist)}
    survey = replace(survey, intrinsics=lab)
    return survey, calibrate_planes(survey, same_focal=False)


@pytest.fixture(scope="module")
def noisy_cals(scene: Scene) -> dict[int, tuple[Survey, StereoCalibration, StereoCalibration]]:
    """(survey, unregulated, regulated) WCS calibrations at 0.5 px for a few seeds."""
    out = {}
    for seed in (0, 1, 2):
        survey = simulate_survey(scene, np.random.default_rng(seed), sigma_px=0.5)
        out[seed] = (survey, calibrate_planes(survey), regulate_focal(calibrate_planes, survey))
    return out


def height_rms_m(
    scene: Scene, cal: StereoCalibration, points: list[tuple[str, np.ndarray]]
) -> float:
    pairs = observe_points(scene, points, np.random.default_rng(5), sigma_px=0.0)
    X = triangulate(cal, [p.uv_left for p in pairs], [p.uv_right for p in pairs]).X
    dz = X[:, 2] - np.array([p.X_gcs[2] for p in pairs])
    return float(np.sqrt(np.mean(dz**2)))


def check_points(scene: Scene) -> list[tuple[str, np.ndarray]]:
    return [
        (f"{c.name}.{h}", np.array(c.foot_gcs) + [0.0, 0.0, h])
        for c in scene.check_poles
        for h in c.marker_heights_m
    ]


def markers(scene: Scene) -> list[tuple[str, np.ndarray]]:
    return [(m, X) for m, _, X in pole_markers(scene)]


# --- rotations and the objective ---------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.4, 1.4), st.floats(-3.0, 3.0))
def test_angles_round_trip(ax: float, ay: float, az: float) -> None:
    R = R_from_angles([ax, ay, az])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
    assert np.allclose(R_from_angles(angles_from_R(R)), R, atol=1e-9)


def test_pole_error_is_eq7_and_eq8() -> None:
    est = np.zeros((8, 3))
    true = np.zeros((8, 3))
    true[:4, 2] = 0.1  # pole A: four markers 0.1 m off -> H_A = 0.5 sqrt(4 * 0.01) = 0.1
    true[4:, 0] = [0.3, 0.0, 0.0, 0.0]  # pole B: one marker 0.3 m off -> H_B = 0.15
    err = pole_error_from_points(est, true, {"A": [0, 1, 2, 3], "B": [4, 5, 6, 7]})
    assert err.H_n_m == pytest.approx({"A": 0.1, "B": 0.15})
    assert err.H_m == pytest.approx(0.15) and err.worst_pole == "B"


def synthetic_alignment(
    seed: int, noise_m: float
) -> tuple[np.ndarray, np.ndarray, dict[str, list[int]], np.ndarray]:
    rng = np.random.default_rng(seed)
    feet = [(x, y) for x in (-10, -5, 0, 5, 10) for y in (75, 80, 85, 90, 95)]
    X_gcs = np.array([[x, y, h] for x, y in feet for h in (1.0, 2.0, 3.0, 4.0)])
    groups = {f"P{i}": list(range(4 * i, 4 * i + 4)) for i in range(len(feet))}
    M_true = R_from_angles(np.radians([-7.4, 0.3, -0.7])) @ B_GCS_FROM_CAM
    X_wcs = (X_gcs - STATION) @ M_true + rng.normal(0.0, noise_m, X_gcs.shape)
    return X_wcs, X_gcs, groups, M_true


@pytest.mark.parametrize(
    "station",
    [(None, None, None), (None, None, 13.0), (-1.0, 0.0, 13.0)],
    ids=["estimated", "height-given", "given"],
)
def test_exact_points_give_the_exact_map(station: tuple[float | None, ...]) -> None:
    X_wcs, X_gcs, groups, M_true = synthetic_alignment(0, 0.0)
    al = align_points(X_wcs, X_gcs, groups, station)
    assert np.allclose(al.M, M_true, atol=1e-8)
    assert np.allclose(al.C, STATION, atol=1e-6)
    assert al.error.H_m < 1e-6
    assert np.degrees(al.angles_rad) == pytest.approx([-7.4, 0.3, -0.7], abs=1e-6)


def test_minimax_lowers_the_worst_pole_and_balances_it() -> None:
    X_wcs, X_gcs, groups, _ = synthetic_alignment(1, 0.05)
    al = align_points(X_wcs, X_gcs, groups, (-1.0, 0.0, 13.0))
    assert al.error.H_m < al.start_error.H_m  # better than the least-squares start
    # at a minimax optimum over 3 angles several poles share the largest H_n
    top = sorted(al.error.H_n_m.values())[-2:]
    assert top[0] == pytest.approx(top[1], rel=1e-3)
    # and nearby rotations are all worse
    for axis in range(3):
        for step in (-1e-3, 1e-3):
            M = R_from_angles(np.eye(3)[axis] * step) @ al.M
            worse = pole_error_from_points(X_wcs @ M.T + al.C, X_gcs, groups)
            assert worse.H_m >= al.error.H_m - 1e-9


# --- gcs_from_wcs on the paper scene ------------------------------------------------------------


def test_exact_calibration_lands_on_the_true_cameras(
    scene: Scene, exact_wcs: tuple[Survey, StereoCalibration]
) -> None:
    survey, cal_wcs = exact_wcs
    cal = gcs_from_wcs(cal_wcs, survey)
    left, right = true_cameras(scene, distortion=True)
    assert cal.frame == "gcs" and cal.method == "planes"
    for est, true in ((cal.left, left), (cal.right, right)):
        assert np.allclose(est.center_gcs, true.center_gcs, atol=1e-6)
        assert angle_between_rotations_deg(est.R, true.R) < 1e-6
    a = cal.extras["gcs_alignment"]
    assert a["H_m"] < 1e-6
    assert a["station_gcs"] == pytest.approx(STATION.tolist(), abs=1e-6)
    assert a["station_estimated"] == ["x", "y", "z"]
    # left camera: tilt 7.3733 down, roll -0.1, pan 0.674 (ptz); our Rz Ry Rx angles
    assert a["angles_deg"] == pytest.approx([-7.3733, -0.0992, -0.6612], abs=1e-3)
    assert set(a["H_n_m"]) == {f"P{r}{c}" for r in range(1, 6) for c in range(1, 6)}
    assert max(cal.rms_px().values()) < 1e-6  # type: ignore[type-var]
    json.dumps(cal.extras)


def test_given_station_is_kept_and_hint_is_used(
    exact_wcs: tuple[Survey, StereoCalibration],
) -> None:
    survey, cal_wcs = exact_wcs
    given = gcs_from_wcs(cal_wcs, survey, left_station_gcs=[-1.0, 0.0, 13.0])
    assert given.left.center_gcs == pytest.approx([-1.0, 0.0, 13.0], abs=1e-12)
    assert given.extras["gcs_alignment"]["station_estimated"] == []
    hinted = replace(cal_wcs, extras={**cal_wcs.extras, "gcs_hint": {"camera_height_m": 12.5}})
    cal = gcs_from_wcs(hinted, survey)
    assert cal.left.center_gcs[2] == pytest.approx(12.5, abs=1e-9)  # imposed, not estimated
    assert cal.extras["gcs_alignment"]["H_m"] > 0.01  # measured 0.059 m (exact data: 1e-10)


def test_frames_are_checked(exact_wcs: tuple[Survey, StereoCalibration]) -> None:
    survey, cal_wcs = exact_wcs
    with pytest.raises(InputError, match="WCS"):
        gcs_from_wcs(gcs_from_wcs(cal_wcs, survey), survey)
    with pytest.raises(InputError, match="GCS"):
        pole_error_m(cal_wcs, survey)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_heights_to_a_few_centimetres_at_half_a_pixel(
    scene: Scene, noisy_cals: dict, seed: int
) -> None:
    survey, _, regulated = noisy_cals[seed]
    cal = gcs_from_wcs(regulated, survey, camera_height_m=13.0)
    # measured seeds 0, 1, 2: check poles 2.6, 4.7, 1.2 cm; markers 3.6, 6.5, 1.9 cm
    assert height_rms_m(scene, cal, check_points(scene)) < 0.08
    assert height_rms_m(scene, cal, markers(scene)) < 0.09
    assert cal.left.center_gcs[2] == pytest.approx(13.0, abs=1e-9)
    assert np.linalg.norm(cal.left.center_gcs - STATION) < 1.0  # measured 0.08-0.58 m


@pytest.mark.parametrize("seed", [0, 2])
def test_estimated_station_least_squares_beats_minimax_on_heights(
    scene: Scene, noisy_cals: dict, seed: int
) -> None:
    survey, _, regulated = noisy_cals[seed]
    ls = gcs_from_wcs(regulated, survey)
    mm = gcs_from_wcs(regulated, survey, station_objective="minimax")
    # measured: station height 12.95 / 13.12 m (least squares) vs 16.7 / 16.6 m (minimax)
    assert abs(ls.left.center_gcs[2] - 13.0) < 0.3
    assert height_rms_m(scene, ls, markers(scene)) < 0.09
    assert height_rms_m(scene, mm, markers(scene)) > 2 * height_rms_m(scene, ls, markers(scene))
    assert mm.extras["gcs_alignment"]["H_m"] <= ls.extras["gcs_alignment"]["H_m"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_regulation_lowers_H(noisy_cals: dict, seed: int) -> None:
    survey, unregulated, regulated = noisy_cals[seed]
    H_before = pole_error_m(gcs_from_wcs(unregulated, survey, camera_height_m=13.0), survey)
    H_after = pole_error_m(gcs_from_wcs(regulated, survey, camera_height_m=13.0), survey)
    # measured seeds 0, 1, 2: 1.21 -> 0.95, 1.41 -> 0.80, 1.60 -> 0.90 m (paper: 3.04 -> 0.27)
    assert H_after.H_m < 0.85 * H_before.H_m
    assert H_after.H_m < 1.2


def test_pole_error_of_the_true_cameras_is_the_noise_floor(scene: Scene, noisy_cals: dict) -> None:
    survey = noisy_cals[0][0]
    left, right = true_cameras(scene)
    truth = StereoCalibration(survey.image_size, left, right)
    H = pole_error_m(truth, survey).H_m
    est = gcs_from_wcs(noisy_cals[0][2], survey, camera_height_m=13.0)
    assert 0.3 < H < 1.3  # triangulation noise alone at 85 m and 0.5 px: measured 0.72-1.21
    assert est.extras["gcs_alignment"]["H_m"] == pytest.approx(
        pole_error_m(est, survey).H_m, rel=0.05
    )
    assert math.isfinite(H)
