"""Focal-length regulation (paper section 3.1, Eq. 1-5): the k rule, the pixel scaling, the loop."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np
import pytest

from towerwatch.geometry.calibration import RegulationStep, StereoCalibration
from towerwatch.geometry.camera import Camera, project, rays_gcs
from towerwatch.geometry.regulation import (
    camera_in_unscaled_pixels,
    next_k,
    regulate_focal,
    scale_matrix,
    scaled_right_survey,
)
from towerwatch.geometry.resection import calibrate_resection
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.geometry.triangulation import triangulate
from towerwatch.sim.observe import obstacle_end_points, simulate_survey, true_cameras
from towerwatch.sim.scene import Scene, load_scene

ALPHA = 1.5


def S(i: int, k: float, fl: float, fr: float) -> RegulationStep:
    return RegulationStep(i, k, fl, fr)


# --------------------------------------------------------------------------- next_k, by branch


def test_eq1_first_step_is_the_focal_ratio() -> None:
    # the paper's own numbers: fl1 = 5184.2, fr1 = 5088.2
    assert next_k([S(1, 1.0, 5184.2, 5088.2)], ALPHA) == pytest.approx(5184.2 / 5088.2)


def test_eq1_scales_a_first_k_other_than_one() -> None:
    assert next_k([S(1, 1.01, 5200.0, 5100.0)], ALPHA) == pytest.approx(1.01 * 5200 / 5100)


def test_eq2_amplifies_when_still_short_at_the_largest_k() -> None:
    h = [S(1, 1.0, 5184.2, 5088.2), S(2, 1.02, 5184.0, 5180.0)]  # fl > fr, k2 is the largest
    assert next_k(h, ALPHA) == pytest.approx(ALPHA * (1.02 - 1.0) + 1.0)  # 1.03
    assert next_k(h, 2.0) == pytest.approx(1.04)


def test_eq2_falls_back_to_the_ratio_when_amplifying_would_not_grow_k() -> None:
    # k below 1 at the top of the bracket: alpha (k - 1) + 1 < k, so step by the ratio instead
    h = [S(1, 0.95, 5000.0, 5100.0), S(2, 0.97, 5100.0, 5000.0)]
    assert next_k(h, ALPHA) == pytest.approx(0.97 * 5100.0 / 5000.0)


def test_eq3_bisects_toward_the_next_larger_k() -> None:
    h = [
        S(1, 1.0, 5184.2, 5088.2),  # fl > fr
        S(2, 1.03, 5184.0, 5240.0),  # overshoot: fl < fr
        S(3, 1.015, 5184.0, 5160.0),  # fl > fr again, but 1.015 is not the largest k
    ]
    assert next_k(h, ALPHA) == pytest.approx((1.015 + 1.03) / 2)


def test_eq4_bisects_toward_the_next_smaller_k_after_an_overshoot() -> None:
    h = [S(1, 1.0, 5184.2, 5088.2), S(2, 1.03, 5184.0, 5240.0)]  # fl < fr
    assert next_k(h, ALPHA) == pytest.approx((1.03 + 1.0) / 2)


def test_eq4_uses_the_sorted_ks_not_the_history_order() -> None:
    h = [
        S(1, 1.0, 5184.2, 5088.2),
        S(2, 1.04, 5184.0, 5260.0),  # fl < fr
        S(3, 1.02, 5184.0, 5170.0),  # fl > fr
        S(4, 1.03, 5184.0, 5200.0),  # fl < fr: the next smaller k is 1.02, not 1.0 or 1.04
    ]
    assert next_k(h, ALPHA) == pytest.approx((1.03 + 1.02) / 2)


def test_below_every_k_tried_steps_proportionally() -> None:
    h = [S(1, 1.0, 5000.0, 5100.0), S(2, 0.98, 5000.0, 5050.0)]  # fl < fr at the smallest k
    assert next_k(h, ALPHA) == pytest.approx(0.98 * 5000.0 / 5050.0)


def test_epsilon_is_eq5() -> None:
    assert S(1, 1.0, 5184.2, 5088.2).epsilon_px == pytest.approx(96.0)


# --------------------------------------------------------------------------- pixel scaling


@pytest.mark.parametrize("k", [0.5, 1.0, 1.0189, 2.0, 3.0])
def test_scale_matrix_maps_pixel_centres_about_the_top_left_corner(k: float) -> None:
    M = scale_matrix(k)
    # the top-left corner of the image, (-0.5, -0.5), stays put; so does nothing else
    np.testing.assert_allclose(M @ [-0.5, -0.5, 1.0], [-0.5, -0.5, 1.0], atol=1e-12)
    # the bottom-right corner of a 1920 x 1080 image goes to that of the resized image
    np.testing.assert_allclose(M @ [1919.5, 1079.5, 1.0], [1920 * k - 0.5, 1080 * k - 0.5, 1.0])
    # pixel centres: u' = k (u + 0.5) - 0.5
    for u, v in ((0.0, 0.0), (959.5, 539.5), (12.25, 1000.0)):
        np.testing.assert_allclose(M @ [u, v, 1.0], [k * (u + 0.5) - 0.5, k * (v + 0.5) - 0.5, 1])


def test_scale_matrix_doubling_puts_pixel_zero_between_new_pixels_zero_and_one() -> None:
    np.testing.assert_allclose(scale_matrix(2.0) @ [0.0, 0.0, 1.0], [0.5, 0.5, 1.0])


@pytest.mark.parametrize("k", [1.5, 2.0])
def test_scale_matrix_agrees_with_an_actual_image_resize(k: float) -> None:
    """cv2.resize with linear interpolation moves a blob's centroid exactly as scale_matrix."""
    h, w = 120, 160
    u0, v0 = 61.3, 47.8
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    img = np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * 4.0**2))
    big = cv2.resize(img, (int(w * k), int(h * k)), interpolation=cv2.INTER_LINEAR)
    vb, ub = np.mgrid[0 : big.shape[0], 0 : big.shape[1]].astype(float)
    centroid = [np.sum(ub * big) / big.sum(), np.sum(vb * big) / big.sum()]
    np.testing.assert_allclose(centroid, (scale_matrix(k) @ [u0, v0, 1.0])[:2], atol=0.02)


def test_camera_in_unscaled_pixels_undoes_the_scaling() -> None:
    left, right = true_cameras(load_scene("paper"))
    k = 1.0189
    scaled = Camera(scale_matrix(k) @ right.K, right.dist, right.R, right.t)
    X = np.array([[-10.0, 75.0, 1.0], [10.0, 95.0, 4.0], [0.0, 85.0, 1.72]])
    uv_scaled = project(scaled, X)
    np.testing.assert_allclose(
        np.hstack([uv_scaled, np.ones((3, 1))]) @ np.linalg.inv(scale_matrix(k)).T,
        np.hstack([project(right, X), np.ones((3, 1))]),
        atol=1e-9,
    )
    back = camera_in_unscaled_pixels(scaled, k)
    np.testing.assert_allclose(back.K, right.K, atol=1e-9)
    np.testing.assert_allclose(project(back, X), project(right, X), atol=1e-9)


def test_scaled_right_survey_touches_only_right_pixels() -> None:
    survey = simulate_survey(load_scene("paper"), np.random.default_rng(0), sigma_px=0.5)
    survey = survey.without({"P11.1"}, "right")
    k = 1.02
    out = scaled_right_survey(survey, k)
    for a, b in zip(survey.points, out.points, strict=True):
        assert a.id == b.id and a.xyz_gcs == b.xyz_gcs and a.uv_left == b.uv_left
        if a.uv_right is None:
            assert b.uv_right is None
        else:
            assert b.uv_right == pytest.approx(tuple(k * (c + 0.5) - 0.5 for c in a.uv_right))
    assert next(p for p in out.points if p.id == "P11.1").uv_right is None


# --------------------------------------------------------------------------- the loop


def _fake_calibrate(
    fl: float, fr_of_k: Callable[[float], float]
) -> Callable[[Survey], StereoCalibration]:
    """A calibrate() whose right focal responds to the right-pixel scale k (read off P11.1)."""
    left, right = true_cameras(load_scene("paper"))
    ref: list[float] = []

    def calibrate(survey: Survey) -> StereoCalibration:
        p = next(q for q in survey.points if q.id == "P11.1")
        assert p.uv_right is not None
        if not ref:
            ref.append(p.uv_right[0])  # the first call is unscaled (k = 1)
        k = (p.uv_right[0] + 0.5) / (ref[0] + 0.5)
        fr = fr_of_k(k)
        K_l = left.K.copy()
        K_l[0, 0] = K_l[1, 1] = fl
        K_r = right.K.copy()
        K_r[0, 0] = K_r[1, 1] = fr
        return StereoCalibration((1920, 1080), replace(left, K=K_l), replace(right, K=K_r))

    return calibrate


@pytest.fixture(scope="module")
def survey() -> Survey:
    return simulate_survey(load_scene("paper"), np.random.default_rng(0), sigma_px=0.0)


def test_loop_with_a_proportional_response_converges_in_two_calibrations(survey: Survey) -> None:
    cal = regulate_focal(_fake_calibrate(5184.2, lambda k: 5088.2 * k), survey)
    assert [s.iteration for s in cal.regulation] == [1, 2]
    assert cal.regulation[0].k == 1.0
    assert cal.regulation[1].k == pytest.approx(5184.2 / 5088.2)
    assert abs(cal.regulation[-1].epsilon_px) < 1.0
    assert cal.extras["regulation"]["converged"] is True
    assert cal.extras["regulation"]["k"] == pytest.approx(5184.2 / 5088.2)


@pytest.mark.parametrize(
    ("power", "first_move"),
    [(2.5, "overshoot"), (0.5, "undershoot")],  # fr ~ k^power: over- and under-responsive
)
def test_loop_trace_follows_next_k_through_every_branch(
    survey: Survey, power: float, first_move: str
) -> None:
    cal = regulate_focal(_fake_calibrate(5184.2, lambda k: 5088.2 * k**power), survey)
    trace = list(cal.regulation)
    assert len(trace) >= 4
    for i in range(1, len(trace)):
        assert trace[i].iteration == i + 1
        assert trace[i].k == pytest.approx(next_k(trace[:i], ALPHA), rel=1e-9)
    if first_move == "overshoot":
        assert trace[1].epsilon_px < 0  # Eq. 1 went too far: Eq. 4 bisects back
        assert trace[2].k == pytest.approx((trace[1].k + 1.0) / 2)
    else:
        assert trace[1].epsilon_px > 0  # not far enough: Eq. 2 amplifies
        assert trace[2].k == pytest.approx(ALPHA * (trace[1].k - 1.0) + 1.0)
    assert abs(trace[-1].epsilon_px) < 1.0
    assert all(abs(s.epsilon_px) >= 1.0 for s in trace[:-1])
    k_true = (5184.2 / 5088.2) ** (1 / power)
    assert cal.extras["regulation"]["k"] == pytest.approx(k_true, rel=1e-4)


def test_loop_that_cannot_converge_returns_the_best_step(survey: Survey) -> None:
    cal = regulate_focal(
        _fake_calibrate(5184.2, lambda k: 5000.0 + 0.0 * k), survey, max_iterations=5
    )
    assert len(cal.regulation) == 5
    assert cal.extras["regulation"]["converged"] is False


# --------------------------------------------------------------------------- with resection


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module", params=[0, 1])
def pair(request: pytest.FixtureRequest, scene: Scene) -> tuple:
    survey = simulate_survey(scene, np.random.default_rng(request.param), sigma_px=0.5)
    return calibrate_resection(survey), regulate_focal(calibrate_resection, survey)


def test_regulated_resection_converges(pair: tuple) -> None:
    plain, reg = pair
    assert len(reg.regulation) >= 2
    first, last = reg.regulation[0], reg.regulation[-1]
    assert first.k == 1.0
    assert first.fl_px == pytest.approx(plain.left.focal_px, abs=1e-6)
    assert first.fr_px == pytest.approx(plain.right.focal_px, abs=1e-6)
    assert abs(last.fl_px - last.fr_px) < 1.0
    assert reg.extras["regulation"]["converged"] is True
    k = reg.extras["regulation"]["k"]
    assert k == pytest.approx(last.k)
    assert k == pytest.approx(plain.left.focal_px / plain.right.focal_px, rel=1e-3)


def test_regulated_right_camera_is_in_original_pixels(pair: tuple) -> None:
    """Resection is equivariant under image scaling: folding k back gives the same camera."""
    plain, reg = pair
    assert reg.right.focal_px == pytest.approx(plain.right.focal_px, abs=0.05)
    np.testing.assert_allclose(reg.right.K, plain.right.K, atol=0.05)
    np.testing.assert_allclose(reg.right.center_gcs, plain.right.center_gcs, atol=1e-4)
    np.testing.assert_allclose(reg.left.center_gcs, plain.left.center_gcs, atol=1e-4)
    fit_p, fit_r = plain.fits["right"], reg.fits["right"]
    assert fit_r.rms_px == pytest.approx(fit_p.rms_px, rel=1e-3)
    assert fit_r.sigma_px == pytest.approx(fit_p.sigma_px, rel=1e-3)
    assert fit_r.sigma_of("f") == pytest.approx(fit_p.sigma_of("f"), rel=0.01)
    assert fit_r.sigma_of("tz") == pytest.approx(fit_p.sigma_of("tz"), rel=0.01)
    for pid, (u, v) in fit_p.residuals_px.items():
        assert fit_r.residuals_px[pid] == pytest.approx((u, v), abs=1e-3)


def test_regulated_and_plain_reconstructions_agree_within_a_millimetre(
    pair: tuple, scene: Scene
) -> None:
    plain, reg = pair
    left, right = true_cameras(scene)
    X = np.array([p for _, foot, top in obstacle_end_points(scene) for p in (foot, top)])
    uv_l, uv_r = project(left, X), project(right, X)
    a, b = triangulate(plain, uv_l, uv_r), triangulate(reg, uv_l, uv_r)
    np.testing.assert_allclose(b.X, a.X, atol=1e-3)
    np.testing.assert_allclose(np.sqrt(np.diag(b.cov)), np.sqrt(np.diag(a.cov)), rtol=0.02)


def test_regulation_keeps_a_marker_near_the_right_image_edge(scene: Scene) -> None:
    """Scaling the right pixels by k > 1 moves a marker at u = 1915 past 1919.5: the scaled
    survey is a resized image, so that marker must still count as inside it."""
    survey = simulate_survey(scene, np.random.default_rng(5), sigma_px=0.5)
    _, right = true_cameras(scene)
    ray = rays_gcs(right, [[1915.0, 600.0]])[0]
    X = right.center_gcs + 85.0 / ray[1] * ray
    edge = SurveyPoint("EDGE.1", tuple(map(float, X)), None, (1915.0, 600.0), "EDGE")
    survey = replace(survey, points=(*survey.points, edge))
    plain = calibrate_resection(survey)
    reg = regulate_focal(calibrate_resection, survey)
    k = reg.extras["regulation"]["k"]
    assert k * (1915.0 + 0.5) - 0.5 > 1919.5  # the scaled pixel lies beyond the original image
    assert "EDGE.1" in reg.fits["right"].residuals_px
    assert reg.right.focal_px == pytest.approx(plain.right.focal_px, abs=0.05)
