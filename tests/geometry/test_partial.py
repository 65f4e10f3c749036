"""Partial-calibration statistics: hull ratio, worst-10 % trimming, exponential fit."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.geometry.errors import InputError
from towerwatch.geometry.partial import (
    area_ratio_percent,
    fit_exponential,
    hull_area_m2,
    keep_best,
)

GRID = np.array([[x, y] for x in (-10, -5, 0, 5, 10) for y in (75, 80, 85, 90, 95)], float)


def test_full_grid_hull_is_the_papers_400_m2() -> None:
    assert hull_area_m2(GRID) == pytest.approx(400.0)


def test_corner_block_is_a_quarter_of_the_area() -> None:
    block = GRID[(GRID[:, 0] <= 0) & (GRID[:, 1] <= 85)]
    assert area_ratio_percent(block, GRID) == pytest.approx(25.0)


@pytest.mark.parametrize(
    "pts", [GRID[:1], GRID[:2], GRID[GRID[:, 0] == 0]], ids=["one", "two", "collinear"]
)
def test_degenerate_hulls_have_no_area(pts: np.ndarray) -> None:
    assert hull_area_m2(pts) == 0.0


def test_collinear_full_layout_is_refused() -> None:
    with pytest.raises(InputError, match="collinear"):
        area_ratio_percent(GRID[:2], GRID[GRID[:, 0] == 0])


def test_keep_best_drops_the_worst_tenth_per_group_and_failures_first() -> None:
    errors = [float(i) for i in range(20)] + [float("nan")] + list(range(9))
    groups = [0] * 20 + [1] * 10
    keep = keep_best(errors, groups)
    assert not keep[18] and not keep[19] and keep[:18].all()  # group 0: 2 of 20 dropped
    assert not keep[20] and keep[21:].all()  # group 1: the failed (NaN) sample goes first


def test_exponential_fit_recovers_known_curve_with_honest_bounds() -> None:
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(40):
        x = rng.uniform(0, 100, 120)
        E = 0.5 * np.exp(-0.03 * x) * (1 + rng.normal(0, 0.05, x.size))
        fit = fit_exponential(x, E)
        hits += fit.b_ci[0] <= 0.03 <= fit.b_ci[1]
        assert fit.a == pytest.approx(0.5, rel=0.1)
        assert fit.b == pytest.approx(0.03, rel=0.15)
    assert hits >= 33  # a 95 % interval covers the truth in most of 40 trials


def test_exponential_fit_needs_three_distinct_points() -> None:
    with pytest.raises(InputError):
        fit_exponential([1.0, 1.0, 1.0], [0.2, 0.3, 0.1])
