"""Catenary conductor model and clearances against known truth (GCS metres, z up)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from towerwatch.geometry import conductor as conductor_module
from towerwatch.geometry.conductor import (
    Catenary,
    Clearance,
    clearance_bounds,
    clearance_to,
    nearest_clearance,
)
from towerwatch.geometry.errors import InputError

# a level span laid diagonally in GCS so that x and y both matter
THETA = np.deg2rad(30.0)
U = np.array([np.cos(THETA), np.sin(THETA), 0.0])
N = np.array([-U[1], U[0], 0.0])
A_LEVEL = np.array([10.0, -5.0, 32.0])
B_LEVEL = A_LEVEL + 300.0 * U


@pytest.fixture
def level() -> Catenary:
    return Catenary.from_sag("L1", A_LEVEL, B_LEVEL, 9.0)


@pytest.fixture
def inclined() -> Catenary:
    return Catenary.from_sag("L2", [0.0, 0.0, 20.0], [0.0, 250.0, 45.0], 7.0)


def brute_distance(cat: Catenary, X: np.ndarray, n: int = 200_001) -> float:
    P = cat.sample(n)
    return float(np.sqrt(np.min(np.sum((P - X) ** 2, axis=1))))


# --- the curve ---------------------------------------------------------------------------------


def test_level_span_lowest_point_at_mid_span_with_given_sag(level: Catenary) -> None:
    assert level.span_m == pytest.approx(300.0, abs=1e-12)
    assert abs(level.z_at(0.0) - 32.0) < 1e-9
    assert abs(level.z_at(300.0) - 32.0) < 1e-9
    assert abs(level.z_at(150.0) - 23.0) < 1e-9
    assert abs(level.lowest_s_m - 150.0) < 1e-6
    np.testing.assert_allclose(level.lowest_gcs, A_LEVEL + 150.0 * U - [0, 0, 9.0], atol=1e-9)
    np.testing.assert_allclose(level.point_at(0.0), A_LEVEL, atol=1e-9)
    np.testing.assert_allclose(level.point_at(300.0), B_LEVEL, atol=1e-9)


def test_is_a_true_catenary_not_a_parabola() -> None:
    L, sag = 100.0, 20.0
    cat = Catenary.from_sag("deep", [0, 0, 50], [L, 0, 50], sag)
    # independent solution of a (cosh(L / 2a) - 1) = sag for a level span
    a = brentq(lambda a: a * (np.cosh(L / (2 * a)) - 1) - sag, 1.0, 1e4, xtol=1e-14)
    assert cat.a_m == pytest.approx(a, rel=1e-10)
    s = np.linspace(0, L, 11)
    z_true = 50.0 - sag + a * (np.cosh((s - L / 2) / a) - 1)
    np.testing.assert_allclose(cat.z_at(s), z_true, atol=1e-9)
    np.testing.assert_allclose(cat.c_m + cat.a_m * np.cosh((s - cat.s0_m) / cat.a_m), z_true)
    assert abs(cat.z_at(25.0) - (50.0 - 0.75 * sag)) > 0.05  # parabola is visibly different


def test_inclined_span_sag_is_measured_from_the_chord(inclined: Catenary) -> None:
    assert abs(inclined.z_at(0.0) - 20.0) < 1e-9
    assert abs(inclined.z_at(250.0) - 45.0) < 1e-9
    assert abs(inclined.z_at(125.0) - (32.5 - 7.0)) < 1e-9
    assert inclined.lowest_s_m < 125.0  # the vertex moves towards the lower attachment
    s = np.linspace(0, 250, 7)
    c, a, s0 = inclined.c_m, inclined.a_m, inclined.s0_m
    np.testing.assert_allclose(inclined.z_at(s), c + a * np.cosh((s - s0) / a), atol=1e-9)
    # the lowest point is a minimum of the curve
    assert inclined.z_at(inclined.lowest_s_m) <= inclined.z_at(s).min() + 1e-12


def test_steep_span_with_vertex_outside_span() -> None:
    cat = Catenary.from_sag("steep", [0, 0, 0], [100, 0, 80], 2.0)
    assert cat.s0_m < 0.0
    assert cat.lowest_s_m == 0.0
    assert abs(cat.z_at(100.0) - 80.0) < 1e-9
    assert abs(cat.z_at(50.0) - 38.0) < 1e-9


def test_sample_and_point_at_shapes(level: Catenary) -> None:
    P = level.sample(5)
    assert P.shape == (5, 3)
    np.testing.assert_allclose(P[0], A_LEVEL, atol=1e-9)
    np.testing.assert_allclose(P[-1], B_LEVEL, atol=1e-9)
    assert level.point_at(np.array([0.0, 10.0])).shape == (2, 3)
    np.testing.assert_allclose(level.s_from_gcs(P), np.linspace(0, 300, 5), atol=1e-9)


# --- clearances --------------------------------------------------------------------------------


def test_point_directly_below_mid_span_distance_is_vertical_gap(level: Catenary) -> None:
    X = A_LEVEL + 150.0 * U
    X[2] = 4.5
    c = clearance_to(level, X)
    assert isinstance(c, Clearance)
    assert c.conductor == "L1"
    assert abs(c.distance_m - (23.0 - 4.5)) < 1e-9
    assert abs(c.vertical_m - (23.0 - 4.5)) < 1e-9
    assert c.horizontal_m < 1e-9
    np.testing.assert_allclose(c.nearest_gcs, level.lowest_gcs, atol=1e-6)
    assert c.sigma_distance_m == c.sigma_vertical_m == c.sigma_horizontal_m == 0.0


def test_point_beside_span_gives_horizontal_offset(level: Catenary) -> None:
    X = level.point_at(150.0) + 6.0 * N
    c = clearance_to(level, X)
    assert abs(c.distance_m - 6.0) < 1e-9
    assert abs(c.horizontal_m - 6.0) < 1e-9
    assert abs(c.vertical_m) < 1e-9


def test_point_above_conductor_has_negative_vertical(inclined: Catenary) -> None:
    X = inclined.point_at(60.0) + [0, 0, 3.0]
    c = clearance_to(inclined, X)
    assert abs(c.vertical_m + 3.0) < 1e-9
    assert c.distance_m <= 3.0 + 1e-12


def test_point_beyond_the_span_end_is_nearest_to_the_attachment(level: Catenary) -> None:
    X = A_LEVEL - 20.0 * U + [0, 0, 1.0]
    c = clearance_to(level, X)
    np.testing.assert_allclose(c.nearest_gcs, A_LEVEL, atol=1e-9)
    assert abs(c.distance_m - np.hypot(20.0, 1.0)) < 1e-9
    assert abs(c.vertical_m - (-1.0)) < 1e-9  # s_P clamped to 0: the conductor there is at A


@pytest.mark.parametrize(
    "A, B, sag",
    [
        (A_LEVEL, B_LEVEL, 9.0),
        ([0.0, 0.0, 20.0], [0.0, 250.0, 45.0], 7.0),
        ([0.0, 0.0, 40.0], [60.0, 0.0, 40.0], 25.0),  # deep bowl: two local minima above it
    ],
)
def test_clearance_matches_brute_force_dense_sampling(A: object, B: object, sag: float) -> None:
    rng = np.random.default_rng(20240607)
    cat = Catenary.from_sag("X", A, B, sag)
    L = cat.span_m
    s = rng.uniform(-0.2 * L, 1.2 * L, 60)
    X = cat.A_gcs + s[:, None] * cat.direction_gcs
    X += rng.normal(0, 4.0, 60)[:, None] * cat.normal_gcs
    X[:, 2] = cat.z_at(np.clip(s, 0, L)) + rng.uniform(-25.0, 25.0, 60)
    # points on the bowl's axis, above the vertex, slightly off-centre
    axis = cat.point_at(cat.lowest_s_m) + np.array([0, 0, 1.0]) * rng.uniform(5, 30, (10, 1))
    X = np.vstack([X, axis + rng.normal(0, 0.3, (10, 1)) * cat.direction_gcs])
    for x in X:
        c = clearance_to(cat, x)
        d_brute = brute_distance(cat, x)
        assert c.distance_m <= d_brute + 1e-9
        assert d_brute - c.distance_m < 1e-5
        assert abs(np.linalg.norm(x - c.nearest_gcs) - c.distance_m) < 1e-12


def test_sigmas_match_monte_carlo(inclined: Catenary) -> None:
    rng = np.random.default_rng(7)
    X = inclined.point_at(230.0) + 3.0 * inclined.normal_gcs - [0, 0, 6.0]
    L = np.array([[0.4, 0.0, 0.0], [0.5, 0.9, 0.0], [0.1, -0.2, 0.3]])  # along-span sigma ~1 m
    cov = L @ L.T
    c = clearance_to(inclined, X, cov)
    samples = rng.multivariate_normal(X, cov, 3000)
    mc = np.array(
        [
            (k.distance_m, k.vertical_m, k.horizontal_m)
            for k in (clearance_to(inclined, x) for x in samples)
        ]
    )
    std = mc.std(axis=0, ddof=1)
    predicted = np.array([c.sigma_distance_m, c.sigma_vertical_m, c.sigma_horizontal_m])
    np.testing.assert_allclose(predicted, std, rtol=0.10)
    # the slope term matters here: ignoring it would under-predict the vertical sigma
    assert c.sigma_vertical_m > 1.2 * np.sqrt(cov[2, 2])


def test_nearest_clearance_picks_the_closest_phase() -> None:
    phases = [
        Catenary.from_sag(name, [x, 0, 30], [x, 300, 30], 8.0)
        for name, x in (("L1", -5.0), ("L2", 0.0), ("L3", 5.0))
    ]
    c = nearest_clearance(phases, [4.0, 150.0, 12.0])
    assert c.conductor == "L3"
    assert abs(c.horizontal_m - 1.0) < 1e-9
    assert c.distance_m == min(clearance_to(p, [4.0, 150.0, 12.0]).distance_m for p in phases)


@settings(max_examples=60, deadline=None)
@given(
    s=st.floats(-50.0, 350.0),
    offset=st.floats(-20.0, 20.0),
    dz=st.floats(-30.0, 30.0),
    sag=st.floats(0.5, 60.0),
)
def test_clearance_bounds_property(s: float, offset: float, dz: float, sag: float) -> None:
    cat = Catenary.from_sag("P", [0.0, 0.0, 30.0], [0.0, 300.0, 38.0], sag)
    X = cat.point_at(float(np.clip(s, 0, 300))) + [offset, 0.0, dz]
    X[1] = s
    c = clearance_to(cat, X)
    excess = s - np.clip(s, 0, 300)
    assert c.horizontal_m <= c.distance_m + 1e-9
    assert c.distance_m <= np.sqrt(c.horizontal_m**2 + c.vertical_m**2 + excess**2) + 1e-9
    assert c.distance_m <= min(np.linalg.norm(X - cat.A_gcs), np.linalg.norm(X - cat.B_gcs)) + 1e-9
    assert c.distance_m <= brute_distance(cat, X, 20_001) + 1e-9


# --- bounds within k sigma ---------------------------------------------------------------------


def ellipsoid_samples(X: np.ndarray, cov: np.ndarray, k: float, n: int, seed: int) -> np.ndarray:
    """n points within k sigma of X, half of them on the k-sigma surface."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d[n // 2 :] *= rng.uniform(0.0, 1.0, size=(n - n // 2, 1)) ** (1 / 3)
    w, V = np.linalg.eigh(cov)
    return X + k * (d * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def sampled_minima(cat: Catenary, points: np.ndarray) -> np.ndarray:
    """Smallest 3-D distance (dense curve: at most 4 cm long), vertical and horizontal."""
    curve = cat.sample(4_001)
    d = np.sqrt(np.min(np.sum((points[:, None, :] - curve[None, :, :]) ** 2, axis=2), axis=1))
    s = np.clip(cat.s_from_gcs(points), 0.0, cat.span_m)
    vertical = cat.z_at(s) - points[:, 2]
    horizontal = np.abs((points[:, :2] - cat.A_gcs[:2]) @ cat.normal_gcs[:2])
    return np.array([d.min(), vertical.min(), horizontal.min()])


COMPONENTS = ("distance_m", "vertical_m", "horizontal_m")


def test_clearance_bounds_hold_over_random_ellipsoids() -> None:
    """Seeded points near three phases, covariances up to cigars of tens of metres: no point
    within 3 sigma has a smaller clearance component than the bound, and the 3-D bound is
    tight (the conductor's distance to the ellipsoid, solved, not guessed)."""
    phases = [
        Catenary.from_sag("A", [0, -6, 30], [300, -6, 30], 9.0),
        Catenary.from_sag("B", [0, 0, 36], [300, 0, 36], 9.0),
        Catenary.from_sag("C", [0, 6, 30], [300, 6, 30], 9.0),
    ]
    rng = np.random.default_rng(20261214)
    slack = []
    for trial in range(25):
        X = np.array([rng.uniform(-20, 320), rng.uniform(-25, 25), rng.uniform(0, 40)])
        A = rng.normal(size=(3, 3)) * rng.uniform(0.1, 6.0, size=3)
        cov = A @ A.T
        points = ellipsoid_samples(X, cov, 3.0, 300, trial)
        for cat, bound in zip(phases, clearance_bounds(phases, X, cov, 3.0), strict=True):
            assert bound.conductor == cat.name
            got = np.array([getattr(bound, f) for f in COMPONENTS])
            truth = sampled_minima(cat, points)
            assert np.all(got <= truth + 1e-9), (trial, cat.name, got, truth)
            slack.append(truth[0] - got[0])
    assert float(np.median(slack)) < 0.5  # 300 samples miss the exact minimum by a little


def test_clearance_bounds_solve_the_curve_where_its_minimum_can_be_and_match_all_of_it() -> None:
    """The pruned solve (points whose distance to the ellipsoid may be the least) gives the
    distance and nearest point of solving all 2049 samples, from spheres to long cigars."""
    cat = Catenary.from_sag("A", [0, -6, 30], [300, -6, 30], 9.0)
    rng = np.random.default_rng(7)
    curve = cat.point_at(np.linspace(0.0, cat.span_m, conductor_module._N_BOUND))
    half_step = 0.5 * float(np.max(np.linalg.norm(np.diff(curve, axis=0), axis=1)))
    for trial in range(40):
        X = np.array([rng.uniform(-20, 320), rng.uniform(-25, 25), rng.uniform(0, 40)])
        A = rng.normal(size=(3, 3)) * rng.uniform(0.01, 8.0, size=3)
        cov = A @ A.T
        (bound,) = clearance_bounds([cat], X, cov, 3.0)
        full = conductor_module._distance_to_ellipsoid(curve, X, cov, 3.0)
        k = int(np.argmin(full))
        assert bound.distance_m == pytest.approx(max(full[k] - half_step, 0.0), abs=1e-12), trial
        assert np.array_equal(bound.nearest_gcs, curve[k]), trial


SAG_SPAN = Catenary.from_sag("A", [0, 0, 30], [300, 0, 30], 9.0)
RAY_UP = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)


@pytest.mark.parametrize(
    ("X", "cov", "component", "tight_m"),
    [
        # A jib 5 m above the conductor's lowest point, its range sigma along the span: the
        # conductor rises towards it on both sides, which first order (gradient straight
        # down) cannot see.
        ([150.0, 0.0, 26.0], np.diag([20.0**2, 0.1**2, 0.1**2]), 0, 0.2),
        # Under the conductor near its tower, the sigma along a rising ray past the
        # attachment: beyond it the conductor stops rising, which first order (the span's
        # slope carried on) cannot see.
        ([295.0, 0.0, 25.0], 10.0**2 * np.outer(RAY_UP, RAY_UP) + 0.05**2 * np.eye(3), 1, 0.1),
    ],
    ids=["distance above the sag", "vertical past the attachment"],
)
def test_clearance_bounds_hold_where_first_order_does_not(
    X: list[float], cov: np.ndarray, component: int, tight_m: float
) -> None:
    first = clearance_to(SAG_SPAN, X, cov)
    linear = [
        first.distance_m - 3.0 * first.sigma_distance_m,
        first.vertical_m - 3.0 * first.sigma_vertical_m,
    ]
    truth = sampled_minima(SAG_SPAN, ellipsoid_samples(np.asarray(X), cov, 3.0, 2000, 1))
    assert linear[component] > truth[component] + 0.5  # first order is no bound here
    (bound,) = clearance_bounds([SAG_SPAN], X, cov, 3.0)
    got = np.array([getattr(bound, f) for f in COMPONENTS])
    assert np.all(got <= truth)
    assert got[component] >= truth[component] - tight_m


def test_clearance_bounds_need_a_covariance_and_a_sane_k(level: Catenary) -> None:
    X = [150.0, 0.0, 1.0]
    with pytest.raises(InputError, match="covariance"):
        clearance_bounds([level], X, None, 3.0)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="k_sigma"):
        clearance_bounds([level], X, np.eye(3), float("nan"))
    with pytest.raises(InputError, match="no conductors"):
        clearance_bounds([], X, np.eye(3), 3.0)


# --- fitting -----------------------------------------------------------------------------------


def truth_points(cat: Catenary, n: int, noise_m: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = cat.point_at(np.sort(rng.uniform(0.0, cat.span_m, n)))
    return P + rng.normal(0.0, noise_m, P.shape)


def test_fit_recovers_exact_catenary(inclined: Catenary) -> None:
    P = truth_points(inclined, 40, 0.0, 1)
    fit = Catenary.fit("L2", P)
    assert fit.fit_rms_m is not None and fit.fit_rms_m < 1e-6
    assert abs(fit.a_m - inclined.a_m) < 1e-4 * inclined.a_m
    fitted_z = fit.z_at(fit.s_from_gcs(P))
    np.testing.assert_allclose(fitted_z, P[:, 2], atol=1e-6)


def test_fit_recovers_known_catenary_from_noisy_samples(inclined: Catenary) -> None:
    noise = 0.03
    P = truth_points(inclined, 120, noise, 2)
    fit = Catenary.fit("L2", P)
    assert fit.fit_rms_m is not None and 0.5 * noise < fit.fit_rms_m < 1.5 * noise
    assert abs(fit.direction_gcs @ inclined.direction_gcs) > 1 - 1e-6
    grid = inclined.sample(50)[2:-2]
    np.testing.assert_allclose(fit.z_at(fit.s_from_gcs(grid)), grid[:, 2], atol=0.03)
    # with the surveyed attachments, the sag itself is recovered
    attached = Catenary.fit("L2", P, A_gcs=inclined.A_gcs, B_gcs=inclined.B_gcs)
    assert abs(attached.sag_m - inclined.sag_m) < 0.02
    assert attached.fit_rms_m is not None and attached.fit_rms_m < 1.5 * noise


# --- bad input, by name ------------------------------------------------------------------------


def test_zero_span_is_refused() -> None:
    with pytest.raises(InputError, match="horizontally"):
        Catenary.from_sag("L1", [5, 5, 10], [5, 5, 30], 2.0)


@pytest.mark.parametrize("sag", [-1.0, 0.0, float("nan"), float("inf")])
def test_non_positive_sag_is_refused(sag: float) -> None:
    with pytest.raises(InputError, match="sag"):
        Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], sag)


def test_implausibly_large_sag_is_refused() -> None:
    with pytest.raises(InputError, match="plausible"):
        Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 200.0)


def test_nan_inputs_are_refused(level: Catenary) -> None:
    with pytest.raises(InputError, match="NaN"):
        Catenary.from_sag("L1", [0, np.nan, 30], [300, 0, 30], 5.0)
    with pytest.raises(InputError, match="NaN"):
        clearance_to(level, [1.0, np.inf, 3.0])
    with pytest.raises(InputError, match="covariance"):
        clearance_to(level, [1.0, 2.0, 3.0], np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="NaN"):
        level.z_at(float("nan"))
    with pytest.raises(InputError, match="NaN"):
        Catenary.fit("L1", [[0, 0, 1], [1, 0, 0.5], [2, 0, np.nan]])


def test_bad_covariance_is_refused(level: Catenary) -> None:
    with pytest.raises(InputError, match="semi-definite"):
        clearance_to(level, [1.0, 2.0, 3.0], np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(InputError, match="3x3"):
        clearance_to(level, [1.0, 2.0, 3.0], np.eye(2))


def test_fit_with_too_few_points_is_refused(level: Catenary) -> None:
    with pytest.raises(InputError, match="at least 3"):
        Catenary.fit("L1", level.sample(2))


def test_fit_of_points_that_do_not_span_the_line_is_refused() -> None:
    stacked = [[1.0, 2.0, z] for z in (10.0, 11.0, 12.0, 13.0)]
    with pytest.raises(InputError, match="do not span"):
        Catenary.fit("L1", stacked)
    with pytest.raises(InputError, match="do not span"):
        Catenary.fit("L1", [[0, 0, 5], [0, 0, 5], [100, 0, 5]])


def test_fit_of_points_without_sag_is_refused() -> None:
    straight = [[s, 0.0, 10.0 + 0.1 * s] for s in np.linspace(0, 100, 10)]
    with pytest.raises(InputError, match="sag"):
        Catenary.fit("L1", straight)
    with pytest.raises(InputError, match="sag"):
        Catenary.fit("L1", straight, A_gcs=[0, 0, 10], B_gcs=[100, 0, 20])


def test_fit_with_one_attachment_is_refused(level: Catenary) -> None:
    with pytest.raises(InputError, match="both"):
        Catenary.fit("L1", level.sample(10), A_gcs=A_LEVEL)


def test_nearest_clearance_of_no_conductors_is_refused() -> None:
    with pytest.raises(InputError, match="no conductors"):
        nearest_clearance([], [0.0, 0.0, 0.0])


def test_a_clearance_bound_keeps_only_its_own_nearest_point() -> None:
    """The result owns a 3-vector, not a view into the sampled curve: a cycle's results are
    kept after it (status, alarms) and 2049 samples per conductor would stay with them."""
    cat = Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 9.0)
    (b,) = clearance_bounds([cat], [150, 0, 1], np.diag([0.01, 0.01, 0.04]), 3.0)
    assert b.nearest_gcs.shape == (3,) and b.nearest_gcs.base is None
