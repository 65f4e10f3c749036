"""Stereo triangulation and heights in GCS against seeded truth: exactness, honest sigmas, errors.

The paper scene: two domes 2 m apart 13 m up, obstacles 1.72 m tall 77-93 m away, check poles
with markers at 1-4 m. Pixel noise 0.5 px per axis, in the survey and in the measured points.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import InputError, TriangulationError
from towerwatch.geometry.measure import (
    Measured,
    one_point_height,
    two_point_distance,
    two_point_vertical,
)
from towerwatch.geometry.resection import calibrate_resection
from towerwatch.geometry.triangulation import (
    Reconstruction,
    VerticalLine,
    triangulate,
    triangulate_vertical,
)
from towerwatch.sim.observe import (
    observe_points,
    obstacle_end_points,
    simulate_survey,
    true_cameras,
)
from towerwatch.sim.scene import Scene, load_scene

SIGMA_PX = 0.5
N_SEEDS = 30


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module")
def exact(scene: Scene) -> StereoCalibration:
    """The true cameras as a calibration without covariance."""
    left, right = true_cameras(scene)
    return StereoCalibration(scene.image_size, left, right)


def pixels(cams: tuple[Camera, Camera], X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return project(cams[0], X), project(cams[1], X)


# --------------------------------------------------------------------------- noise-free


def test_noise_free_reconstruction_is_exact(exact: StereoCalibration) -> None:
    X = np.array(
        [
            [x, y, z]
            for x in (-10.0, 0.0, 7.5)
            for y in (40.0, 85.0, 150.0)
            for z in (0.0, 1.72, 12.0)
        ]
    )
    uv_l, uv_r = pixels((exact.left, exact.right), X)
    rec = triangulate(exact, uv_l, uv_r, SIGMA_PX)
    np.testing.assert_allclose(rec.X, X, atol=1e-7)
    np.testing.assert_allclose(rec.residuals_px, 0.0, atol=1e-7)
    np.testing.assert_array_equal(rec.cov_calibration, 0.0)  # the calibration has no covariance
    np.testing.assert_allclose(rec.cov, rec.cov_pixel)
    for i, Xi in enumerate(X):
        assert one_point_height(rec, i).value_m == pytest.approx(Xi[2], abs=1e-7)


def test_noise_free_with_distortion_is_exact(scene: Scene) -> None:
    left, right = true_cameras(scene, distortion=True)
    assert np.any(left.dist)
    cal = StereoCalibration(scene.image_size, left, right)
    X = np.array([[-9.0, 76.0, 0.5], [9.5, 94.0, 4.0], [0.0, 85.0, 1.72]])
    rec = triangulate(cal, *pixels((left, right), X))
    np.testing.assert_allclose(rec.X, X, atol=1e-6)


def test_noise_free_calibrated_pipeline_is_exact(scene: Scene) -> None:
    cal = calibrate_resection(simulate_survey(scene, np.random.default_rng(0), sigma_px=0.0))
    ends = obstacle_end_points(scene)
    X = np.array([p for _, foot, top in ends for p in (foot, top)])
    rec = triangulate(cal, *pixels(true_cameras(scene), X))
    np.testing.assert_allclose(rec.X, X, atol=1e-5)
    for k in range(len(ends)):
        assert two_point_vertical(rec, 2 * k, 2 * k + 1).value_m == pytest.approx(1.72, abs=1e-5)
        assert two_point_distance(rec, 2 * k, 2 * k + 1).value_m == pytest.approx(1.72, abs=1e-5)


def test_noise_free_vertical_line_is_exact(exact: StereoCalibration) -> None:
    X = np.array([[2.5, 92.5, z] for z in (0.0, 1.0, 2.5, 4.0)])
    line = triangulate_vertical(exact, *pixels((exact.left, exact.right), X), ids=list("abcd"))
    np.testing.assert_allclose(line.xy, [2.5, 92.5], atol=1e-7)
    np.testing.assert_allclose(line.z, X[:, 2], atol=1e-7)
    np.testing.assert_allclose(line.X, X, atol=1e-7)
    h, sig = line.height_between(0, 3)
    assert h == pytest.approx(4.0, abs=1e-7) and sig > 0


def test_pixel_sigma_scales_the_pixel_covariance(exact: StereoCalibration) -> None:
    X = np.array([[1.0, 85.0, 1.72]])
    uv = pixels((exact.left, exact.right), X)
    a = triangulate(exact, *uv, sigma_px=0.5)
    b = triangulate(exact, *uv, sigma_px=1.0)
    np.testing.assert_allclose(b.cov, 4 * a.cov, rtol=1e-6)
    # depth (y, away from the tower) is by far the weakest axis at 85 m with a 2 m baseline;
    # z inherits a little of it through the 7 degree downward tilt
    sx, sy, sz = a.sigma(0)
    assert sy > 50 * sx and sy > 5 * sz
    # first-order depth sigma: Z^2 / (f B) * sigma_disparity, disparity sigma sqrt(2) * 0.5
    assert sy == pytest.approx(85.0**2 / (5136.0 * 2.0) * np.sqrt(2) * 0.5, rel=0.1)


# --------------------------------------------------------------------------- seeded runs


@dataclass
class Run:
    cal: StereoCalibration
    rec: Reconstruction  # 9 obstacles as (foot, top) pairs: rows 2k, 2k + 1
    true_X: np.ndarray
    # per check pole: its markers at 1 m and 4 m on one vertical line, and as two free points
    lines: list[tuple[VerticalLine, Reconstruction | None]]


@pytest.fixture(scope="module")
def runs(scene: Scene) -> list[Run]:
    out = []
    ends = obstacle_end_points(scene)
    named = [(f"{n}.{k}", p) for n, foot, top in ends for k, p in (("foot", foot), ("top", top))]
    for seed in range(N_SEEDS):
        rng = np.random.default_rng(1000 + seed)
        cal = calibrate_resection(simulate_survey(scene, rng, sigma_px=SIGMA_PX))
        pairs = observe_points(scene, named, rng, SIGMA_PX)
        rec = triangulate(
            cal,
            [p.uv_left for p in pairs],
            [p.uv_right for p in pairs],
            SIGMA_PX,
            [p.id for p in pairs],
        )
        lines = []
        for pole in scene.check_poles:
            foot = np.asarray(pole.foot_gcs)
            pp = observe_points(
                scene, [("lo", foot + [0, 0, 1.0]), ("hi", foot + [0, 0, 4.0])], rng, SIGMA_PX
            )
            uv = ([p.uv_left for p in pp], [p.uv_right for p in pp])
            free = triangulate(cal, *uv, SIGMA_PX) if seed < 5 else None
            lines.append((triangulate_vertical(cal, *uv, SIGMA_PX), free))
        out.append(Run(cal, rec, np.array([p.X_gcs for p in pairs]), lines))
    return out


def test_one_point_heights_are_honest_about_their_sigma(runs: list[Run]) -> None:
    """About 68 % of true heights fall inside +/- 1 sigma (calibration and pixel noise)."""
    inside = [
        one_point_height(r.rec, i).covers(r.true_X[i, 2])
        for r in runs
        for i in range(1, 18, 2)  # the obstacle tops
    ]
    assert len(inside) == 9 * N_SEEDS
    assert 0.55 <= np.mean(inside) <= 0.8, np.mean(inside)


def test_xyz_errors_are_honest_per_axis(runs: list[Run]) -> None:
    z = np.vstack([(r.rec.X - r.true_X) / np.sqrt(np.diag(r.rec.cov)).reshape(-1, 3) for r in runs])
    assert np.all(np.abs(z) < 5.0)
    for axis in range(3):
        assert 0.7 < np.sqrt(np.mean(z[:, axis] ** 2)) < 1.4, axis


def test_one_point_heights_are_accurate(runs: list[Run]) -> None:
    err = np.array(
        [one_point_height(r.rec, i).value_m - r.true_X[i, 2] for r in runs for i in range(1, 18, 2)]
    )
    assert abs(err.mean()) < 0.05
    assert np.sqrt(np.mean(err**2)) < 0.12


def test_calibration_uncertainty_is_part_of_the_sigma(runs: list[Run]) -> None:
    for r in runs[:5]:
        rec = r.rec
        assert np.all(np.diag(rec.cov_calibration) > 0)
        # points measured with the same cameras share calibration errors: correlated heights
        c = rec.cov_calibration
        corr = c[5, 11] / np.sqrt(c[5, 5] * c[11, 11])
        assert corr > 0.1


def test_two_point_vertical_sigma_matches_the_spread(runs: list[Run]) -> None:
    z = [
        (m.value_m - 1.72) / m.sigma_m
        for r in runs
        for k in range(9)
        for m in [two_point_vertical(r.rec, 2 * k, 2 * k + 1)]
    ]
    assert 0.6 < np.std(z) < 1.5
    assert abs(np.mean(z)) < 0.5


def test_vertical_line_recovers_a_3_m_pole(runs: list[Run]) -> None:
    err, z = [], []
    for r in runs:
        for line, _ in r.lines:
            h, sig = line.height_between(0, 1)
            err.append(h - 3.0)
            z.append((h - 3.0) / sig)
            assert line.X[0, 0] == line.X[1, 0] and line.X[0, 1] == line.X[1, 1]
    assert np.mean(np.abs(err)) < 0.03, np.mean(np.abs(err))
    assert 0.6 < np.std(z) < 1.6


def test_vertical_line_beats_two_free_points(runs: list[Run]) -> None:
    """Sharing x and y, the height difference rests on an angle, not on two depths."""
    for r in runs[:5]:
        for line, free in r.lines:
            _, sig_line = line.height_between(0, 1)
            assert sig_line < 0.5 * two_point_vertical(free, 0, 1).sigma_m


def test_two_point_sigmas_match_monte_carlo(exact: StereoCalibration) -> None:
    """Pixel noise only (exact cameras): the predicted sigma equals the spread of 300 draws."""
    X = np.array([[-2.0, 80.0, 0.0], [3.0, 90.0, 1.72]])
    uv_l, uv_r = pixels((exact.left, exact.right), X)
    rng = np.random.default_rng(11)
    dist, vert = [], []
    for _ in range(300):
        rec = triangulate(
            exact,
            uv_l + rng.normal(0, SIGMA_PX, uv_l.shape),
            uv_r + rng.normal(0, SIGMA_PX, uv_r.shape),
            SIGMA_PX,
        )
        dist.append(two_point_distance(rec, 0, 1))
        vert.append(two_point_vertical(rec, 0, 1))
    for ms, truth in ((dist, float(np.linalg.norm(X[1] - X[0]))), (vert, 1.72)):
        values = np.array([m.value_m for m in ms])
        predicted = np.mean([m.sigma_m for m in ms])
        assert np.std(values) == pytest.approx(predicted, rel=0.15)
        assert abs(values.mean() - truth) < 4 * predicted / np.sqrt(len(values)) + 0.01


def test_propagate_agrees_with_the_closed_forms(runs: list[Run]) -> None:
    rec = runs[0].rec
    v = two_point_vertical(rec, 0, 1)
    value, cov = rec.propagate(lambda X: np.array([X[1, 2] - X[0, 2]]))
    assert value[0] == pytest.approx(v.value_m)
    assert np.sqrt(cov[0, 0]) == pytest.approx(v.sigma_m, rel=1e-5)
    h = one_point_height(rec, 1)
    assert h.sigma_m == pytest.approx(rec.sigma(1)[2])


def test_measured_covers() -> None:
    m = Measured(1.70, 0.05)
    assert m.covers(1.74) and m.covers(1.66) and not m.covers(1.76)
    assert m.covers(1.79, k=2.0) and not m.covers(1.81, k=2.0)


# --------------------------------------------------------------------------- errors


def _pair(exact: StereoCalibration, X: list[list[float]]) -> tuple[np.ndarray, np.ndarray]:
    return pixels((exact.left, exact.right), np.array(X, dtype=float))


def test_nan_pixels_are_named(exact: StereoCalibration) -> None:
    uv_l, uv_r = _pair(exact, [[0, 80, 1], [1, 85, 2], [2, 90, 0]])
    uv_l[1, 0] = np.nan
    uv_r[2, 1] = np.inf
    with pytest.raises(TriangulationError, match="NaN or infinite") as info:
        triangulate(exact, uv_l, uv_r, ids=["A", "B", "C"])
    assert info.value.ids == ["B", "C"]


def test_mismatched_counts(exact: StereoCalibration) -> None:
    uv_l, uv_r = _pair(exact, [[0, 80, 1], [1, 85, 2], [2, 90, 0]])
    with pytest.raises(TriangulationError, match="3 left pixels but 2 right pixels"):
        triangulate(exact, uv_l, uv_r[:2])


def test_point_behind_the_camera_is_named(exact: StereoCalibration) -> None:
    uv_l, uv_r = _pair(exact, [[0, 80, 1], [2, 80, 1.72]])
    uv_l[1, 0] -= 400.0  # the rays now diverge: they meet behind the tower
    with pytest.raises(TriangulationError, match="behind") as info:
        triangulate(exact, uv_l, uv_r, ids=["ok", "T7"])
    assert info.value.ids == ["T7"]


def test_exactly_parallel_rays_are_named(exact: StereoCalibration) -> None:
    d = np.array([0.1, 1.0, 0.05])
    uv_l = project(exact.left, exact.left.center_gcs + 50.0 * d)
    uv_r = project(exact.right, exact.right.center_gcs + 50.0 * d)
    with pytest.raises(TriangulationError, match="parallel") as info:
        triangulate(exact, uv_l, uv_r, ids=["Far"])
    assert info.value.ids == ["Far"]


def test_nearly_parallel_rays_are_named(exact: StereoCalibration) -> None:
    # 100 km away the rays meet at 2e-5 rad: no usable depth
    uv_l, uv_r = _pair(exact, [[0, 85, 1], [0.0, 1e5, 13.0]])
    with pytest.raises(TriangulationError, match="parallel") as info:
        triangulate(exact, uv_l, uv_r, ids=["near", "horizon"])
    assert info.value.ids == ["horizon"]
    # 1 km is fine
    rec = triangulate(exact, *_pair(exact, [[0.0, 1000.0, 13.0]]))
    np.testing.assert_allclose(rec.X, [[0.0, 1000.0, 13.0]], atol=1e-4)


@pytest.mark.parametrize("sigma", [0.0, -0.5, np.nan, [0.5, 0.0]])
def test_invalid_pixel_sigma(exact: StereoCalibration, sigma: object) -> None:
    uv_l, uv_r = _pair(exact, [[0, 80, 1], [1, 85, 2]])
    with pytest.raises(TriangulationError, match="sigma"):
        triangulate(exact, uv_l, uv_r, sigma_px=sigma)


def test_triangulation_errors_are_input_errors() -> None:
    assert issubclass(TriangulationError, InputError)  # the CLI maps them to exit status 2


def test_vertical_line_needs_two_points_and_gcs(exact: StereoCalibration) -> None:
    uv_l, uv_r = _pair(exact, [[0, 80, 1], [0, 80, 3]])
    with pytest.raises(TriangulationError, match="at least two") as info:
        triangulate_vertical(exact, uv_l[:1], uv_r[:1], ids=["lonely"])
    assert info.value.ids == ["lonely"]
    with pytest.raises(TriangulationError, match="GCS"):
        triangulate_vertical(replace(exact, frame="wcs"), uv_l, uv_r)


def test_heights_need_gcs(exact: StereoCalibration) -> None:
    rec = triangulate(exact, *_pair(exact, [[0, 80, 1], [0, 80, 3]]))
    with pytest.raises(InputError, match="GCS"):
        one_point_height(rec, 0, frame="wcs")
    with pytest.raises(InputError, match="GCS"):
        two_point_vertical(rec, 0, 1, frame="wcs")
    assert two_point_distance(rec, 0, 1).value_m == pytest.approx(2.0, abs=1e-6)


def test_pixels_of_the_wrong_shape_are_refused(exact: StereoCalibration) -> None:
    uv = [[900.0, 500.0, 1.0], [950.0, 520.0, 1.0]]
    with pytest.raises(TriangulationError):
        triangulate(exact, uv, [[880.0, 500.0, 1.0], [930.0, 520.0, 1.0]])
