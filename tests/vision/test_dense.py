"""Rectification geometry and dense stereo on a rendered clear corridor (ground truth: z = 0)."""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, project
from towerwatch.sim.observe import camera_from_spec
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import PoleGrid, Scene, load_scene
from towerwatch.vision.dense import (
    DenseParams,
    Rectification,
    dense_points,
    num_disparities,
    point_sigma_m,
    rectify,
)

Array = NDArray[np.float64]
SIZE = (1920, 1080)
NEAR_M = 54.0


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def cams(demo: Scene) -> tuple[Camera, Camera]:
    return tuple(camera_at(s, preset_position(s)) for s in (demo.left, demo.right))  # type: ignore[return-value]


@pytest.fixture(scope="module")
def pair(demo: Scene, cams: tuple[Camera, Camera]) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The clear corridor (ground, ridges, sky, conductors), rendered once."""
    clear = dataclasses.replace(demo, obstacles=(), check_poles=(), poles=PoleGrid((), ()))
    r = Renderer(clear)
    return r.render(cams[0], np.random.default_rng(1)), r.render(cams[1], np.random.default_rng(2))


def _points(rng: np.random.Generator, n: int = 200) -> Array:
    return np.column_stack(
        [rng.uniform(-30, 30, n), rng.uniform(60, 400, n), rng.uniform(0, 30, n)]
    )


def _rect_right(rect: Rectification, X: Array) -> Array:
    x = (X @ rect.right.R.T + rect.right.t) @ rect.R2.T
    uv: Array = x[:, :2] / x[:, 2:3] * rect.f_px + rect.K_rect[:2, 2]
    return uv


@pytest.mark.parametrize("distorted", [False, True])
def test_rectified_rows_agree_and_disparity_is_f_b_over_z(demo: Scene, distorted: bool) -> None:
    left, right = (camera_from_spec(s, distortion=distorted) for s in (demo.left, demo.right))
    rect = rectify(left, right, SIZE, 0.5)
    X = _points(np.random.default_rng(0))
    uv_l, z = rect.rect_from_gcs(X)
    uv_r = _rect_right(rect, X)
    assert np.abs(uv_l[:, 1] - uv_r[:, 1]).max() < 1e-6
    assert np.allclose(uv_l[:, 0] - uv_r[:, 0], rect.fb_px_m / z, atol=1e-6)
    assert rect.baseline_m == pytest.approx(2.0, abs=1e-9)
    # back to the original left image, distortion included
    assert np.abs(rect.left_pixels(uv_l) - project(left, X)).max() < 1e-6


def test_degenerate_pairs_are_refused(cams: tuple[Camera, Camera]) -> None:
    left, right = cams
    with pytest.raises(ValueError, match="left camera lies to the right"):
        rectify(right, left, SIZE)
    with pytest.raises(ValueError, match="no baseline"):
        rectify(left, left, SIZE)
    with pytest.raises(ValueError, match="scale"):
        DenseParams(scale=2.0)
    rect = rectify(left, right, SIZE)
    with pytest.raises(ValueError, match="calibration is 1920x1080"):
        dense_points(np.zeros((100, 100), np.uint8), np.zeros((100, 100), np.uint8), rect, 50.0)


def test_disparity_range_reaches_the_near_end(cams: tuple[Camera, Camera]) -> None:
    rect = rectify(*cams, SIZE)
    n = num_disparities(rect, NEAR_M)
    assert n % 16 == 0 and rect.disparity_at(NEAR_M) < n <= rect.disparity_at(NEAR_M) + 17


def _true_ground(rect: Rectification, rows: Array, cols: Array, roi: tuple[int, ...]) -> Array:
    """Where each canvas pixel's ray meets the ground z = 0 (GCS), NaN when it does not."""
    u = cols + roi[0] - rect.K_rect[0, 2]
    v = rows + roi[1] - rect.K_rect[1, 2]
    d = np.column_stack([u, v, np.full(u.shape, rect.f_px)]) @ rect.R_gcs_from_rect.T
    C = rect.left.center_gcs
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -C[2] / d[:, 2]
    out: Array = C + s[:, None] * d
    out[~(s > 0)] = np.nan
    return out


def test_dense_ground_points_lie_on_the_ground(
    cams: tuple[Camera, Camera], pair: tuple[NDArray[np.uint8], NDArray[np.uint8]]
) -> None:
    rect = rectify(*cams, SIZE)
    t0 = time.perf_counter()
    cloud = dense_points(*pair, rect, NEAR_M)
    print(f"\ndense pass {time.perf_counter() - t0:.2f} s (SGBM {cloud.sgbm_s:.2f} s)")
    assert cloud.valid_fraction > 0.6
    rows, cols = np.nonzero(cloud.valid)
    truth = _true_ground(rect, rows.astype(float), cols.astype(float), cloud.roi_px)
    X = cloud.X_gcs[rows, cols].astype(np.float64)
    r_true = np.hypot(truth[:, 0], truth[:, 1])
    ground = np.isfinite(r_true) & (r_true > 90) & (r_true < 350)  # ridges and sky excluded
    assert ground.sum() > 100000
    rel = np.linalg.norm(X[ground] - truth[ground], axis=1) / r_true[ground]
    z = X[ground, 2]
    print(f"range error median {100 * np.median(rel):.2f} %, |z| median {np.median(abs(z)):.3f} m")
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.05
    assert np.median(np.abs(z)) < 0.1
    # the 1-sigma along the ray grows with Z^2: about 6 x from 120 m to 300 m
    sig = point_sigma_m(cloud, 0.3)[rows, cols][ground]
    r = r_true[ground]
    ratio = np.median(sig[np.abs(r - 300) < 10]) / np.median(sig[np.abs(r - 120) < 10])
    assert ratio == pytest.approx((300 / 120) ** 2, rel=0.1)


def test_a_region_of_interest_gives_the_same_disparities(
    cams: tuple[Camera, Camera], pair: tuple[NDArray[np.uint8], NDArray[np.uint8]]
) -> None:
    rect = rectify(*cams, SIZE)
    full = dense_points(*pair, rect, NEAR_M)
    roi = (40, 250, 400, 450)  # at the left edge: its matches lie left of it
    part = dense_points(*pair, rect, NEAR_M, roi)
    assert part.disparity_px.shape == (200, 360)
    sub = full.disparity_px[250:450, 40:400]
    both = np.isfinite(sub) & np.isfinite(part.disparity_px)
    both[:, :8] = both[:, -8:] = False  # SGBM's paths start afresh at the region's edges
    assert both.mean() > 0.5
    assert np.median(np.abs(sub[both] - part.disparity_px[both])) < 0.1


def test_textureless_pair_has_no_disparity(cams: tuple[Camera, Camera]) -> None:
    rng = np.random.default_rng(3)
    blank = [np.clip(128 + rng.normal(0, 1.5, (1080, 1920)), 0, 255).astype(np.uint8)]
    blank.append(np.asarray(cv2.flip(blank[0], 1)))
    cloud = dense_points(blank[0], blank[1], rectify(*cams, SIZE), NEAR_M)
    assert cloud.valid_fraction < 0.01 and cloud.textured_fraction < 0.05
