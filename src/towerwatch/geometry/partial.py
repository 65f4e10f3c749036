"""Partial calibration statistics (paper section 3.3, Fig. 11-13, Eq. 9).

When terrain keeps poles out of part of the field, calibration uses a subset. The paper
relates the measurement error to the distribution-area ratio x (convex hull of the chosen pole
feet over the hull of all feet, in percent), drops the worst 10 % of samples per pole count and
fits E = a * exp(-b * x) with 95 % confidence bounds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats
from scipy.optimize import curve_fit
from scipy.spatial import ConvexHull, QhullError

from towerwatch.geometry.errors import InputError

Array = NDArray[np.float64]


def hull_area_m2(xy: Array) -> float:
    """Area of the convex hull of ground points (N, 2), m^2; 0 for fewer than 3 or collinear.

    >>> round(hull_area_m2(np.array([[0.0, 0], [20, 0], [20, 20], [0, 20], [5, 5]])), 9)
    400.0
    """
    pts = np.unique(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)
    if len(pts) < 3:
        return 0.0
    try:
        return float(ConvexHull(pts).volume)  # in 2-D, "volume" is the area
    except QhullError:
        return 0.0


def area_ratio_percent(subset_xy: Array, all_xy: Array) -> float:
    """Distribution-area ratio of a pole subset, percent of the hull of all poles.

    >>> square = np.array([[0, 0], [20, 0], [0, 20], [20, 20]])
    >>> round(area_ratio_percent(np.array([[0, 0], [10, 0], [0, 10]]), square), 9)
    12.5
    """
    total = hull_area_m2(all_xy)
    if total <= 0:
        raise InputError("the full pole layout has no area (poles collinear)")
    return 100.0 * hull_area_m2(subset_xy) / total


def keep_best(
    errors: Sequence[float], groups: Sequence[int], drop_fraction: float = 0.1
) -> NDArray[np.bool_]:
    """Mask that drops the largest `drop_fraction` of errors within each group (paper: 10 %).

    Non-finite errors (failed calibrations) count as the largest.

    >>> keep_best([1, 2, 3, 4, 5, 6, 7, 8, 9, 10], [0] * 10).tolist()
    [True, True, True, True, True, True, True, True, True, False]
    """
    e = np.asarray(errors, dtype=np.float64)
    g = np.asarray(groups)
    keep = np.ones(e.size, dtype=bool)
    for grp in np.unique(g):
        idx = np.flatnonzero(g == grp)
        n_drop = int(round(drop_fraction * idx.size))
        if n_drop == 0:
            continue
        order = idx[np.argsort(np.where(np.isfinite(e[idx]), e[idx], np.inf), kind="stable")]
        keep[order[idx.size - n_drop :]] = False
    return keep


@dataclass(frozen=True)
class ExponentialFit:
    """E = a * exp(-b * x) with 95 % confidence bounds on a and b."""

    a: float
    b: float
    a_ci: tuple[float, float]
    b_ci: tuple[float, float]
    n: int
    rms: float

    def __call__(self, x: Array) -> Array:
        """The fitted curve at x."""
        out: Array = self.a * np.exp(-self.b * np.asarray(x, dtype=np.float64))
        return out


def fit_exponential(x: Sequence[float], E: Sequence[float]) -> ExponentialFit:
    """Least-squares fit of E = a exp(-b x), started from a log-linear fit.

    >>> fit = fit_exponential([0, 10, 20, 30, 40], [65.0, 8.4, 1.08, 0.14, 0.018])
    >>> round(fit.a, 1), round(fit.b, 3)
    (65.0, 0.205)
    """
    xs = np.asarray(x, dtype=np.float64)
    es = np.asarray(E, dtype=np.float64)
    ok = np.isfinite(xs) & np.isfinite(es) & (es > 0)
    xs, es = xs[ok], es[ok]
    if xs.size < 3 or np.ptp(xs) <= 0:
        raise InputError("an exponential fit needs at least 3 positive errors at distinct x")
    slope, intercept = np.polyfit(xs, np.log(es), 1)

    def model(xv: Array, a: float, b: float) -> Array:
        out: Array = a * np.exp(-b * xv)
        return out

    (a, b), cov = curve_fit(
        model, xs, es, p0=(float(np.exp(intercept)), float(-slope)), maxfev=10000
    )
    se = np.sqrt(np.diag(cov))
    tq = float(stats.t.ppf(0.975, max(xs.size - 2, 1)))
    rms = float(np.sqrt(np.mean((model(xs, a, b) - es) ** 2)))
    return ExponentialFit(
        float(a),
        float(b),
        (float(a - tq * se[0]), float(a + tq * se[0])),
        (float(b - tq * se[1]), float(b + tq * se[1])),
        int(xs.size),
        rms,
    )
