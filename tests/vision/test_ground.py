"""The ground model on synthetic reference point clouds with known terrain."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.vision.ground import GroundModel, GroundParams, above_ground, fit_ground

Array = NDArray[np.float64]
BOUNDS = (-30.0, 30.0, 60.0, 400.0)
TREES = [(10.0, 150.0), (-12.0, 230.0), (0.0, 320.0)]  # (x, y) of 6 m wide, 10 m tall crowns


def _terrain(x: Array, y: Array) -> Array:
    """A slope with a long swell: not flat, smooth on the scale of trees."""
    out: Array = 0.02 * x + 0.03 * y + 1.5 * np.sin(2 * np.pi * y / 250.0)
    return out


def _cloud(rng: np.random.Generator, n: int = 60000, trees: bool = True) -> Array:
    x = rng.uniform(BOUNDS[0], BOUNDS[1], n)
    y = rng.uniform(BOUNDS[2], BOUNDS[3], n)
    pts = [np.column_stack([x, y, _terrain(x, y) + rng.normal(0.0, 0.08, n)])]
    if trees:
        for tx, ty in TREES:  # crowns seen from the front: many points, densely
            m = 3000
            a = rng.uniform(0, 2 * np.pi, m)
            r = 3.0 * np.sqrt(rng.uniform(0, 1, m))
            px, py = tx + r * np.cos(a), ty + r * np.sin(a)
            pz = _terrain(px, py) + rng.uniform(2.0, 10.0, m)
            pts.append(np.column_stack([px, py, pz]))
    return np.vstack(pts)


@pytest.fixture(scope="module")
def model() -> GroundModel:
    return fit_ground(_cloud(np.random.default_rng(1)), BOUNDS)


def test_sloped_swelling_terrain_is_recovered(model: GroundModel) -> None:
    rng = np.random.default_rng(2)
    xy = np.column_stack([rng.uniform(-25, 25, 2000), rng.uniform(70, 390, 2000)])
    err = model.height_at(xy) - _terrain(xy[:, 0], xy[:, 1])
    print(f"\nground error: median {np.median(err):+.3f} m, max |err| {np.abs(err).max():.3f} m")
    # the 10th percentile of the points sits ~1.3 sigma (0.08 m here) below their mean
    assert np.abs(np.median(err)) < 0.15
    assert np.abs(err).max() < 0.35


def test_trees_in_the_references_are_not_ground(model: GroundModel) -> None:
    xy = np.array(TREES)
    err = model.height_at(xy) - _terrain(xy[:, 0], xy[:, 1])
    assert np.abs(err).max() < 0.35, err


def test_gradient_follows_the_slope(model: GroundModel) -> None:
    g = model.gradient_at(np.array([[0.0, 125.0], [5.0, 250.0]]))  # swell extremes near there
    assert np.allclose(g[:, 0], 0.02, atol=0.01)


def test_holes_are_filled_and_the_outside_follows_the_plane() -> None:
    rng = np.random.default_rng(3)
    X = _cloud(rng, trees=False)
    hole = (np.abs(X[:, 0]) < 15) & (np.abs(X[:, 1] - 200) < 15)
    g = fit_ground(X[~hole], BOUNDS)
    i = round((200.0 - g.y0_m) / g.cell_m)
    j = round((0.0 - g.x0_m) / g.cell_m)
    assert not g.support[i, j] and g.filled[i, j]
    inside = np.array([[0.0, 200.0]])
    assert abs(float(g.height_at(inside)[0]) - float(_terrain(inside[:, 0], inside[:, 1])[0])) < 0.6
    a, b, c = g.plane_abc
    far = np.array([[500.0, 1000.0]])
    assert float(g.height_at(far)[0]) == pytest.approx(a * 500 + b * 1000 + c)
    assert abs(a - 0.02) < 0.01 and abs(b - 0.03) < 0.01


def test_too_few_reference_points_is_refused() -> None:
    X = np.array([[0.0, 100.0, 0.0]] * 50)
    with pytest.raises(ValueError, match="grid cells have reference points"):
        fit_ground(X, BOUNDS)
    with pytest.raises(ValueError, match="empty"):
        fit_ground(X, (0.0, 0.0, 1.0, 2.0))


def test_above_ground_is_uncertainty_aware() -> None:
    """2.8 m above flat ground: above when seen at 100 m, not at 400 m (sigma grows with Z^2)."""
    flat = GroundModel(
        -30.0, 60.0, 2.0, np.zeros((171, 31)), np.ones((171, 31), bool),
        np.zeros((171, 31), bool), (0.0, 0.0, 0.0),
    )  # fmt: skip
    C = np.array([0.0, 0.0, 13.0])
    X = np.array([[0.0, 100.0, 2.8], [0.0, 400.0, 2.8]])
    d = 2603.0 * 2.0 / X[:, 1]  # disparities at half size, f = 2603 px, B = 2 m
    res = above_ground(flat, X, C, d, 0.3)
    assert res.above.tolist() == [True, False]
    assert res.sigma_m[1] > res.sigma_m[0]
    assert np.allclose(res.height_m, 2.8)
    low = above_ground(flat, X, C, d, 0.3, GroundParams(threshold_m=1.0))
    assert low.above.tolist() == [True, True]
    with pytest.raises(ValueError, match="disparities"):
        above_ground(flat, X, C, d[:1], 0.3)


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="cell_m"):
        GroundParams(cell_m=0.0)
    with pytest.raises(ValueError, match="percentile"):
        GroundParams(percentile=120.0)
