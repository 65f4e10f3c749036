"""Resection calibration on the seeded paper scene: accuracy, honest sigmas, outliers, degeneracy.

Truth: the paper scene's domes (f = 5184.2 / 5088.2 px, centres (-1, 0, 13) and (1, 0, 13) m in
GCS) and its 5 x 5 pole grid, 4 markers a pole, 75-95 m in front of the tower.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from towerwatch.geometry.calibration import CameraFit, StereoCalibration, perturbed
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import DegenerateSurvey, InputError
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.geometry.resection import (
    ResectionOptions,
    calibrate_resection,
    check_spread,
    dlt_camera,
    outlier_limit_sigma,
)
from towerwatch.geometry.survey import SIDES, Intrinsics, Survey, SurveyPoint
from towerwatch.sim.observe import simulate_survey, true_cameras
from towerwatch.sim.scene import Scene, load_scene

ROW_1 = {f"P1{c}" for c in range(1, 6)}  # the five poles nearest the tower, all at y = 75 m
# markers of the scene's check poles C1-C5 (between the grid poles), not part of any survey
CHECK_POINTS = np.array(
    [
        [x, y, z]
        for x, y in ((-2.5, 77.5), (7.5, 82.5), (-7.5, 87.5), (2.5, 92.5), (0.0, 85.0))
        for z in (1.0, 4.0)
    ]
)


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module")
def truth(scene: Scene) -> dict[str, Camera]:
    left, right = true_cameras(scene)
    return {"left": left, "right": right}


def survey_of(scene: Scene, seed: int, sigma_px: float = 0.5, **kwargs: object) -> Survey:
    return simulate_survey(scene, np.random.default_rng(seed), sigma_px=sigma_px, **kwargs)


@cache
def clean_calibration(seed: int) -> tuple[Survey, StereoCalibration]:
    """The paper survey clicked with 0.5 px noise and its default calibration (cached)."""
    survey = survey_of(load_scene("paper"), seed)
    return survey, calibrate_resection(survey)


def misclicked(survey: Survey, pid: str, side: str, du: float) -> Survey:
    """The survey with one marker's pixel moved by du pixels along u."""
    pts = []
    for p in survey.points:
        if p.id == pid:
            u, v = p.uv(side)
            p = replace(p, **{f"uv_{side}": (u + du, v)})
        pts.append(p)
    return replace(survey, points=tuple(pts))


def centre_sigma(cam: Camera, fit: CameraFit) -> np.ndarray:
    """1-sigma of the optical centre (x, y, z), metres, propagated from the fit's covariance."""
    assert fit.covariance is not None
    n = len(fit.param_names)
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1e-7
        up = perturbed(cam, fit.param_names, e).center_gcs
        dn = perturbed(cam, fit.param_names, -e).center_gcs
        cols.append((up - dn) / 2e-7)
    J = np.stack(cols, axis=1)
    return np.sqrt(np.diag(J @ fit.covariance @ J.T))


def z_scores(cal: StereoCalibration, truth: dict[str, Camera]) -> list[float]:
    """(estimate - truth) / predicted sigma of f, cx, cy and the centre, both cameras."""
    out = []
    for side in SIDES:
        cam, true, fit = cal.camera(side), truth[side], cal.fits[side]
        for name, est, ref in (
            ("f", cam.focal_px, true.focal_px),
            ("cx", cam.K[0, 2], true.K[0, 2]),
            ("cy", cam.K[1, 2], true.K[1, 2]),
        ):
            sig = fit.sigma_of(name)
            assert sig is not None and sig > 0
            out.append((est - ref) / sig)
        out += list((cam.center_gcs - true.center_gcs) / centre_sigma(cam, fit))
    return out


# --------------------------------------------------------------------------- noise-free


def test_noise_free_survey_recovers_the_true_cameras(scene: Scene, truth: dict) -> None:
    survey = survey_of(scene, 0, sigma_px=0.0)
    cal = calibrate_resection(survey)
    assert cal.frame == "gcs" and cal.method == "resection"
    assert cal.outliers == ()
    for side in SIDES:
        cam, true = cal.camera(side), truth[side]
        assert cam.focal_px == pytest.approx(true.focal_px, abs=1e-4)
        np.testing.assert_allclose(cam.K, true.K, atol=1e-4)
        np.testing.assert_allclose(cam.center_gcs, true.center_gcs, atol=1e-6)
        assert angle_between_rotations_deg(cam.R, true.R) < 1e-7
        assert cal.fits[side].rms_px < 1e-6
        assert set(cal.fits[side].residuals_px) == {p.id for p in survey.seen(side)}
    assert cal.baseline_m == pytest.approx(2.0, abs=1e-6)


def test_noise_free_projection_of_unseen_points_is_exact(scene: Scene, truth: dict) -> None:
    cal = calibrate_resection(survey_of(scene, 0, sigma_px=0.0))
    X = np.array([[-7.5, 77.5, 1.72], [7.5, 92.5, 0.0], [0.0, 150.0, 10.0]])  # off the grid
    for side in SIDES:
        np.testing.assert_allclose(project(cal.camera(side), X), project(truth[side], X), atol=1e-5)


def test_dlt_alone_recovers_K_R_t_from_exact_points(scene: Scene, truth: dict) -> None:
    survey = survey_of(scene, 0, sigma_px=0.0)
    _, xyz, uv = survey.arrays("right")
    K, R, t = dlt_camera(xyz, uv)
    true = truth["right"]
    np.testing.assert_allclose(K, true.K, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(R, true.R, atol=1e-8)
    np.testing.assert_allclose(t, true.t, atol=1e-5)


# --------------------------------------------------------------------------- 0.5 px noise


@pytest.fixture(scope="module")
def noisy_calibrations() -> list[tuple[Survey, StereoCalibration]]:
    return [clean_calibration(seed) for seed in range(10)]


def test_noisy_errors_are_within_a_few_predicted_sigmas(
    noisy_calibrations: list, truth: dict
) -> None:
    z = np.array([z_scores(cal, truth) for _, cal in noisy_calibrations])
    assert z.shape == (10, 12)
    assert np.all(np.abs(z) < 4.5), np.round(z, 2)
    # honest, not inflated: the spread of the z-scores is about one
    rms = float(np.sqrt(np.mean(z**2)))
    assert 0.6 < rms < 1.6, rms


def test_noisy_calibration_is_accurate_in_absolute_terms(
    noisy_calibrations: list, truth: dict
) -> None:
    for _, cal in noisy_calibrations:
        for side in SIDES:
            cam, true = cal.camera(side), truth[side]
            assert abs(cam.focal_px - true.focal_px) < 60.0  # about 1 %
            # f and the distance along the view trade off: 0.4 % of f is 0.35 m at 85 m
            assert np.linalg.norm(cam.center_gcs - true.center_gcs) < 0.6
            # the principal point and the rotation trade off at this narrow field of view (cy
            # errors of 100 px, a degree, are within its sigma), but the rays come out right:
            # check-pole markers, never used in calibration, reproject within 2 px
            err = np.linalg.norm(project(cam, CHECK_POINTS) - project(true, CHECK_POINTS), axis=1)
            assert err.max() < 2.0, err
        assert cal.baseline_m == pytest.approx(2.0, abs=0.1)


def test_noisy_residual_sigma_estimates_the_click_noise(noisy_calibrations: list) -> None:
    sig = np.array([[cal.fits[s].sigma_px for s in SIDES] for _, cal in noisy_calibrations])
    assert np.all((sig > 0.4) & (sig < 0.6)), sig
    assert np.mean(sig) == pytest.approx(0.5, abs=0.03)
    rms = np.array([[cal.fits[s].rms_px for s in SIDES] for _, cal in noisy_calibrations])
    # rms is of the residual vector norm: about sqrt(2) * sigma per axis
    assert np.mean(rms) == pytest.approx(np.sqrt(2) * 0.5, abs=0.05)


def test_clean_surveys_name_no_outlier_for_most_seeds() -> None:
    flagged = [cal.outliers for _, cal in map(clean_calibration, range(20)) if cal.outliers]
    assert len(flagged) <= 4, flagged
    for outliers in flagged:
        assert len(outliers) <= 2


@pytest.mark.slow
def test_clean_survey_false_alarm_rate_matches_the_option() -> None:
    """ResectionOptions.outlier_false_alarm = 0.01 is 'the chance that a clean survey names any
    outlier'. Allow 2 of 40 seeded clean surveys (P = 0.045 at even a 2 % rate, as two cameras
    at 1 % each would give); seeds 0-39 flag 4 today."""
    flagged = [s for s in range(40) if clean_calibration(s)[1].outliers]
    assert len(flagged) <= 2, flagged


# --------------------------------------------------------------------------- outliers


@pytest.mark.parametrize(
    ("seed", "pid", "side"), [(0, "P33.2", "left"), (2, "P52.4", "right"), (3, "P14.1", "left")]
)
def test_a_misclicked_marker_is_named_and_the_calibration_stays_accurate(
    scene: Scene, truth: dict, seed: int, pid: str, side: str
) -> None:
    clean = survey_of(scene, seed)
    cal = calibrate_resection(misclicked(clean, pid, side, 15.0))
    assert pid in cal.outliers
    assert pid in cal.extras["outliers_by_side"][side]
    assert pid not in cal.fits[side].residuals_px
    # as good as a calibration that never saw the bad click
    ref = calibrate_resection(clean.without({pid}, side))
    for s in SIDES:
        assert cal.camera(s).focal_px == pytest.approx(ref.camera(s).focal_px, abs=1.0)
        np.testing.assert_allclose(cal.camera(s).center_gcs, ref.camera(s).center_gcs, atol=0.01)
    assert all(abs(z) < 4.5 for z in z_scores(cal, truth))


def test_two_misclicks_in_both_images_are_named(scene: Scene, truth: dict) -> None:
    survey = misclicked(
        misclicked(survey_of(scene, 4), "P22.3", "left", -12.0), "P45.1", "right", 20.0
    )
    cal = calibrate_resection(survey)
    assert {"P22.3", "P45.1"} <= set(cal.outliers)
    assert "P22.3" in cal.extras["outliers_by_side"]["left"]
    assert "P45.1" in cal.extras["outliers_by_side"]["right"]
    assert all(abs(z) < 4.5 for z in z_scores(cal, truth))


def test_outlier_limit_sigma_values() -> None:
    # with a well-known sigma (many residuals) it is the chi-square Bonferroni limit
    for n, fa in ((10, 0.05), (100, 0.01), (1000, 0.001)):
        k = outlier_limit_sigma(n, 10**9, fa)
        assert n * np.exp(-(k**2) / 2) == pytest.approx(fa, rel=1e-4)
    assert outlier_limit_sigma(0, 100) == outlier_limit_sigma(1, 100)  # no division by zero
    ks = [outlier_limit_sigma(n, 400) for n in (6, 25, 100, 400)]
    assert ks == sorted(ks)
    # fewer residuals to estimate sigma from: a wider limit
    assert (
        outlier_limit_sigma(100, 24)
        > outlier_limit_sigma(100, 200)
        > outlier_limit_sigma(100, 10**9)
    )


def test_outlier_limit_sigma_matches_monte_carlo() -> None:
    # the whole-survey false-alarm rate, with sigma estimated by the MAD as resection does
    rng = np.random.default_rng(5)
    n, fa, trials = 100, 0.05, 4000
    k = outlier_limit_sigma(n, 2 * n, fa)
    r = rng.normal(size=(trials, n, 2))
    sigma = 1.4826 * np.median(np.abs(r).reshape(trials, -1), axis=1)
    flagged = np.any(np.linalg.norm(r, axis=2) > k * sigma[:, None], axis=1)
    assert np.mean(flagged) == pytest.approx(fa, abs=0.015)


# --------------------------------------------------------------------------- degenerate surveys


def test_one_pole_row_is_coplanar(scene: Scene) -> None:
    survey = survey_of(scene, 0, poles=ROW_1)
    with pytest.raises(DegenerateSurvey, match="coplanar") as info:
        calibrate_resection(survey)
    assert "P11.1" in info.value.ids and "P15.4" in info.value.ids
    assert "intrinsics" in str(info.value)  # says how to make it usable


def test_points_on_one_pole_are_collinear(truth: dict) -> None:
    pts = []
    for j, h in enumerate(np.linspace(0.5, 4.0, 8)):
        X = np.array([0.0, 85.0, h])
        uv = {s: tuple(project(truth[s], X)[0]) for s in SIDES}
        pts.append(SurveyPoint(f"Q.{j}", tuple(X), uv["left"], uv["right"], "Q"))
    with pytest.raises(DegenerateSurvey, match="collinear") as info:
        calibrate_resection(Survey((1920, 1080), tuple(pts)))
    assert info.value.ids == [f"Q.{j}" for j in range(8)]


def test_one_pole_of_four_markers_is_too_few(scene: Scene) -> None:
    with pytest.raises(InputError, match="4 usable points; at least 6") as info:
        calibrate_resection(survey_of(scene, 0, poles={"P33"}))
    assert info.value.ids == ["P33.1", "P33.2", "P33.3", "P33.4"]


def test_fewer_than_six_points(scene: Scene) -> None:
    survey = survey_of(scene, 0)
    keep = {"P11.1", "P22.2", "P33.3", "P44.4", "P55.1"}
    with pytest.raises(InputError, match="5 usable points") as info:
        calibrate_resection(survey.subset(keep))
    assert set(info.value.ids) == keep


def test_fewer_than_six_after_validation_is_skipped(scene: Scene) -> None:
    survey = survey_of(scene, 0).subset({"P11.1", "P22.2", "P33.3", "P44.4", "P55.1"})
    with pytest.raises(DegenerateSurvey, match="5 usable points"):
        calibrate_resection(survey, validate=False)


def test_six_well_spread_points_suffice(scene: Scene, truth: dict) -> None:
    survey = survey_of(scene, 0, sigma_px=0.0).subset(
        {"P11.1", "P15.4", "P33.2", "P51.4", "P55.1", "P23.3", "P44.2"}
    )
    cal = calibrate_resection(survey)
    assert cal.left.focal_px == pytest.approx(truth["left"].focal_px, abs=1e-3)


def _behind(survey: Survey, pid: str) -> Survey:
    """Type the marker's y as -50 m (behind the tower) and keep its pixels."""
    pts = tuple(
        replace(p, xyz_gcs=(p.xyz_gcs[0], -50.0, p.xyz_gcs[2])) if p.id == pid else p
        for p in survey.points
    )
    return replace(survey, points=pts)


def test_a_marker_behind_the_camera_is_refused_by_name(scene: Scene) -> None:
    with pytest.raises(InputError, match="behind") as info:
        calibrate_resection(_behind(survey_of(scene, 0), "P13.3"))
    assert "P13.3" in info.value.ids


def test_every_marker_behind_the_camera_is_degenerate(scene: Scene) -> None:
    survey = survey_of(scene, 0)
    mirrored = replace(
        survey,
        points=tuple(
            replace(p, xyz_gcs=(p.xyz_gcs[0], -p.xyz_gcs[1], p.xyz_gcs[2])) for p in survey.points
        ),
    )
    with pytest.raises(InputError):
        calibrate_resection(mirrored)


def test_mirrored_dlt_error_names_the_camera_and_ids(scene: Scene) -> None:
    survey = survey_of(scene, 0)
    mirrored = replace(
        survey,
        points=tuple(
            replace(p, xyz_gcs=(p.xyz_gcs[0], -p.xyz_gcs[1], p.xyz_gcs[2])) for p in survey.points
        ),
    )
    with pytest.raises(InputError) as info:
        calibrate_resection(mirrored)
    assert info.value.ids and "camera" in str(info.value)


def test_check_spread_by_name() -> None:
    ids = [f"A{i}" for i in range(6)]
    line = np.array([[0.0, 80.0, z] for z in range(6)])
    plane = np.array([[x, 80.0, z] for x in (0.0, 5.0) for z in (1.0, 2.0, 3.0)])
    solid = plane + np.array([[0, 0, 0], [0, 5.0, 0], [0, 0, 0], [0, 0, 0], [0, 3.0, 0], [0, 0, 0]])
    with pytest.raises(DegenerateSurvey, match="collinear"):
        check_spread(ids, line, "left")
    with pytest.raises(DegenerateSurvey, match="coplanar"):
        check_spread(ids, plane, "right")
    with pytest.raises(DegenerateSurvey, match="collinear"):
        check_spread(ids, np.zeros((6, 3)), "left")
    check_spread(ids, solid, "left")


# --------------------------------------------------------------------------- lab intrinsics


def _with_lab(survey: Survey, truth: dict, **kw: float) -> Survey:
    lab = {s: Intrinsics(truth[s].K, truth[s].dist, **kw) for s in SIDES}
    return replace(survey, intrinsics=lab)


@pytest.mark.parametrize("seed", [0, 1])
def test_lab_intrinsics_fixed_make_a_coplanar_survey_usable(
    scene: Scene, truth: dict, seed: int
) -> None:
    survey = _with_lab(survey_of(scene, seed, poles=ROW_1), truth)
    cal = calibrate_resection(survey, ResectionOptions(intrinsics_mode="fixed"))
    for side in SIDES:
        np.testing.assert_array_equal(cal.camera(side).K, truth[side].K)  # held, not estimated
        assert "f" not in cal.fits[side].param_names
        assert cal.fits[side].sigma_of("f") is None
        assert np.linalg.norm(cal.camera(side).center_gcs - truth[side].center_gcs) < 1.0
        assert angle_between_rotations_deg(cal.camera(side).R, truth[side].R) < 0.5
        assert 0.35 < cal.fits[side].sigma_px < 0.65


@pytest.mark.parametrize("seed", [0, 1])
def test_lab_intrinsics_prior_make_a_coplanar_survey_usable(
    scene: Scene, truth: dict, seed: int
) -> None:
    survey = _with_lab(survey_of(scene, seed, poles=ROW_1), truth)
    cal = calibrate_resection(survey, ResectionOptions(intrinsics_mode="prior"))
    for side in SIDES:
        fit = cal.fits[side]
        assert "f" in fit.param_names
        sig_f = fit.sigma_of("f")
        assert sig_f is not None
        # the plane alone cannot pin f: the prior (0.5 % of f by default) dominates
        assert sig_f <= 0.005 * truth[side].focal_px * 1.01
        assert abs(cal.camera(side).focal_px - truth[side].focal_px) < 3 * sig_f
        assert np.linalg.norm(cal.camera(side).center_gcs - truth[side].center_gcs) < 1.0


def test_tight_prior_sigma_is_honoured(scene: Scene, truth: dict) -> None:
    survey = _with_lab(survey_of(scene, 0, poles=ROW_1), truth, sigma_f_px=2.0, sigma_c_px=1.0)
    cal = calibrate_resection(survey, ResectionOptions(intrinsics_mode="prior"))
    for side in SIDES:
        assert cal.fits[side].sigma_of("f") <= 2.0 + 1e-9
        assert cal.fits[side].sigma_of("cx") <= 1.0 + 1e-9
        assert abs(cal.camera(side).focal_px - truth[side].focal_px) < 6.0


def test_prior_on_a_full_survey_pulls_toward_a_wrong_lab_value(truth: dict) -> None:
    """A full 3-D survey determines f itself; a lab f 2 % off with a loose prior barely moves
    it, a tight prior drags it to the lab value."""
    survey, free = clean_calibration(2)
    wrong = {}
    for s in SIDES:
        K = truth[s].K.copy()
        K[0, 0] *= 1.02
        K[1, 1] *= 1.02
        wrong[s] = Intrinsics(K, truth[s].dist, sigma_c_px=1000.0)
    loose = calibrate_resection(
        replace(survey, intrinsics={s: replace(w, sigma_f_px=1000.0) for s, w in wrong.items()})
    )
    tight = calibrate_resection(
        replace(survey, intrinsics={s: replace(w, sigma_f_px=0.1) for s, w in wrong.items()})
    )
    for side in SIDES:
        f_free, f_lab = free.camera(side).focal_px, 1.02 * truth[side].focal_px
        assert loose.camera(side).focal_px == pytest.approx(f_free, abs=1.0)
        assert tight.camera(side).focal_px == pytest.approx(f_lab, abs=1.0)


# --------------------------------------------------------------------------- distortion


def _k1_only(scene: Scene) -> Scene:
    return replace(
        scene,
        left=replace(scene.left, dist_example=(-0.08, 0.0, 0.0, 0.0, 0.0)),
        right=replace(scene.right, dist_example=(-0.06, 0.0, 0.0, 0.0, 0.0)),
    )


def test_distortion_terms_1_recovers_k1_noise_free(scene: Scene) -> None:
    sc = _k1_only(scene)
    cal = calibrate_resection(
        survey_of(sc, 0, sigma_px=0.0, distortion=True), ResectionOptions(distortion_terms=1)
    )
    true_l, true_r = true_cameras(sc, distortion=True)
    assert cal.left.dist[0] == pytest.approx(-0.08, abs=1e-6)
    assert cal.right.dist[0] == pytest.approx(-0.06, abs=1e-6)
    assert cal.left.dist[1] == 0.0  # k2 is held
    assert cal.left.focal_px == pytest.approx(true_l.focal_px, abs=1e-3)
    assert cal.right.focal_px == pytest.approx(true_r.focal_px, abs=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_distortion_terms_1_k1_within_its_sigma_with_noise(scene: Scene, seed: int) -> None:
    cal = calibrate_resection(
        survey_of(_k1_only(scene), seed, distortion=True), ResectionOptions(distortion_terms=1)
    )
    for side, k1 in (("left", -0.08), ("right", -0.06)):
        sig = cal.fits[side].sigma_of("k1")
        assert sig is not None and 0 < sig < 0.05
        assert abs(cal.camera(side).dist[0] - k1) < 4 * sig


def test_distortion_terms_2_recovers_the_scene_k1_and_k2(scene: Scene) -> None:
    cal = calibrate_resection(
        survey_of(scene, 0, sigma_px=0.0, distortion=True), ResectionOptions(distortion_terms=2)
    )
    np.testing.assert_allclose(cal.left.dist[:2], scene.left.dist_example[:2], atol=1e-5)
    np.testing.assert_allclose(cal.right.dist[:2], scene.right.dist_example[:2], atol=1e-5)


def test_ignoring_real_distortion_leaves_a_residual(scene: Scene) -> None:
    survey = survey_of(_k1_only(scene), 0, sigma_px=0.0, distortion=True)
    held = calibrate_resection(survey)
    fitted = calibrate_resection(survey, ResectionOptions(distortion_terms=1))
    assert held.fits["left"].rms_px > 100 * max(fitted.fits["left"].rms_px, 1e-6)
    assert np.all(held.left.dist == 0.0)
