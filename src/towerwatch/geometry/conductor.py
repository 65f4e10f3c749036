"""Catenary model of one conductor (phase) and clearances of GCS points to it.

A conductor hangs in the vertical plane through its attachment points A and B (GCS, metres,
z up). Along the horizontal span coordinate s in [0, L] (s = 0 below A, s = L below B) its
height is the true catenary z(s) = c + a cosh((s - s0) / a): `a_m` > 0 is the catenary
parameter (horizontal tension over weight per metre) and `s0_m` the vertex, possibly outside
the span. Sag is the vertical distance from the chord's midpoint down to the curve at s = L / 2.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq, least_squares, minimize_scalar

from towerwatch.geometry.errors import InputError

Array = NDArray[np.float64]

MIN_SPAN_M = 1e-3  # shortest horizontal distance A-B accepted as a span
MAX_SAG_RATIO = 0.5  # largest sag accepted, as a fraction of the horizontal span
_MIN_SAG_RATIO = 1e-6  # a fit whose points sag less than this fraction of the span is refused
_MAX_HALF_SPAN_OVER_A = 50.0  # bound on L / (2 a): keeps cosh finite, far beyond real sags
_N_SEARCH = 513  # dense samples per span for the nearest-point search


def _vector3(v: object, what: str) -> Array:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,):
        raise InputError(f"{what} must be a 3-vector, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what} contains NaN or infinite values")
    return arr


def _rise(s: ArrayLike, a: float, s0: float) -> Array:
    """z(s) - z(0) of a catenary with parameter a and vertex s0, free of cancellation."""
    s_arr = np.asarray(s, dtype=np.float64)
    return 2.0 * a * np.sinh((s_arr - 2.0 * s0) / (2.0 * a)) * np.sinh(s_arr / (2.0 * a))


def _s0_from_a(a: float, span_m: float, rise_m: float) -> float:
    """Vertex s0 of the catenary with parameter a through (0, 0) and (span_m, rise_m)."""
    q = span_m / (2.0 * a)
    return float(span_m / 2.0 - a * np.arcsinh(rise_m / (2.0 * a * np.sinh(q))))


def _sag_from_a(a: float, span_m: float, rise_m: float) -> float:
    """Mid-span sag below the chord of that catenary; decreases monotonically with a."""
    q = span_m / (2.0 * a)
    return float(np.hypot(a, rise_m / (2.0 * np.sinh(q))) * 2.0 * np.sinh(q / 2.0) ** 2)


def _a_from_sag(sag_m: float, span_m: float, rise_m: float) -> float:
    """Catenary parameter a giving `sag_m` on the span, by brentq on log(sag(a) / sag_m)."""
    chord_m = float(np.hypot(span_m, rise_m))
    a_lo = span_m / (2.0 * _MAX_HALF_SPAN_OVER_A)
    a_hi = span_m * chord_m / (2.0 * sag_m)  # L / (2 q) with q = sag / chord: sag(a_hi) < sag_m

    def f(a: float) -> float:
        return float(np.log(_sag_from_a(a, span_m, rise_m) / sag_m))

    if not f(a_lo) > 0.0 > f(a_hi):
        raise InputError(f"cannot solve a catenary with sag {sag_m:g} m on a {span_m:g} m span")
    return float(brentq(f, a_lo, a_hi, xtol=1e-13 * a_lo, rtol=4 * np.finfo(float).eps))


@dataclass(frozen=True, eq=False)
class Catenary:
    """One conductor between attachments A and B (GCS, metres) with mid-span sag `sag_m`."""

    name: str
    A_gcs: Array
    B_gcs: Array
    sag_m: float
    fit_rms_m: float | None = None  # RMS of vertical residuals when built by `fit`
    a_m: float = field(init=False)
    s0_m: float = field(init=False)

    def __post_init__(self) -> None:
        A = _vector3(self.A_gcs, f"conductor {self.name!r}: attachment A_gcs")
        B = _vector3(self.B_gcs, f"conductor {self.name!r}: attachment B_gcs")
        object.__setattr__(self, "A_gcs", A)
        object.__setattr__(self, "B_gcs", B)
        span_m = float(np.hypot(*(B[:2] - A[:2])))
        if not span_m > MIN_SPAN_M:
            raise InputError(
                f"conductor {self.name!r}: attachments are {span_m:.3g} m apart horizontally; "
                f"a span needs more than {MIN_SPAN_M} m"
            )
        sag_m = float(self.sag_m)
        if not (np.isfinite(sag_m) and sag_m > 0.0):
            raise InputError(f"conductor {self.name!r}: sag must be positive, got {sag_m}")
        if sag_m > MAX_SAG_RATIO * span_m:
            raise InputError(
                f"conductor {self.name!r}: sag {sag_m:g} m exceeds {MAX_SAG_RATIO:g} of the "
                f"{span_m:g} m span; not a plausible conductor"
            )
        object.__setattr__(self, "sag_m", sag_m)
        a = _a_from_sag(sag_m, span_m, float(B[2] - A[2]))
        object.__setattr__(self, "a_m", a)
        object.__setattr__(self, "s0_m", _s0_from_a(a, span_m, float(B[2] - A[2])))

    @classmethod
    def from_sag(cls, name: str, A_gcs: ArrayLike, B_gcs: ArrayLike, sag_m: float) -> Catenary:
        """Catenary through A and B (GCS, m) sagging `sag_m` below the chord at mid-span.

        >>> cat = Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 9.0)
        >>> round(cat.z_at(150.0), 9), round(cat.z_at(0.0), 9), round(cat.z_at(300.0), 9)
        (21.0, 30.0, 30.0)
        """
        return cls(name, np.asarray(A_gcs, dtype=np.float64), np.asarray(B_gcs, np.float64), sag_m)

    @property
    def span_m(self) -> float:
        """Horizontal span length L between A and B, metres."""
        return float(np.hypot(*(self.B_gcs[:2] - self.A_gcs[:2])))

    @property
    def direction_gcs(self) -> Array:
        """Horizontal unit vector (3,) from A towards B in GCS."""
        d = np.zeros(3)
        d[:2] = (self.B_gcs[:2] - self.A_gcs[:2]) / self.span_m
        return d

    @property
    def normal_gcs(self) -> Array:
        """Horizontal unit normal (3,) of the conductor's vertical plane (z x direction)."""
        u = self.direction_gcs
        return np.array([-u[1], u[0], 0.0])

    @property
    def c_m(self) -> float:
        """Offset c of z(s) = c + a cosh((s - s0) / a), metres."""
        return float(self.A_gcs[2] - self.a_m * np.cosh(self.s0_m / self.a_m))

    def s_from_gcs(self, X_gcs: ArrayLike) -> Array:
        """Along-span coordinate s (N,) of GCS points (N, 3) on the span line, unclamped, m."""
        X = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(X)):
            raise InputError(f"conductor {self.name!r}: points contain NaN or infinite values")
        return np.asarray((X[:, :2] - self.A_gcs[:2]) @ self.direction_gcs[:2])

    @overload
    def z_at(self, s_m: float) -> float: ...
    @overload
    def z_at(self, s_m: Array) -> Array: ...
    def z_at(self, s_m: float | Array) -> float | Array:
        """Conductor height z (GCS, m) at along-span coordinate(s) s (m from A)."""
        s = np.asarray(s_m, dtype=np.float64)
        if not np.all(np.isfinite(s)):
            raise InputError(f"conductor {self.name!r}: span coordinate is NaN or infinite")
        z = self.A_gcs[2] + _rise(s, self.a_m, self.s0_m)
        return float(z) if z.ndim == 0 else z

    def slope_at(self, s_m: float) -> float:
        """Slope dz/ds of the conductor at along-span coordinate s (m from A)."""
        return float(np.sinh((s_m - self.s0_m) / self.a_m))

    def point_at(self, s_m: float | Array) -> Array:
        """GCS point (3,) at a scalar s, or points (N, 3) at an array s (m from A)."""
        s = np.asarray(s_m, dtype=np.float64)
        z = np.asarray(self.z_at(s))
        X = self.A_gcs + s[..., None] * self.direction_gcs
        X[..., 2] = z
        return X

    def sample(self, n: int) -> Array:
        """GCS points (n, 3) equally spaced in s over the span, A and B included."""
        if n < 2:
            raise InputError(f"conductor {self.name!r}: need at least 2 samples, got {n}")
        return self.point_at(np.linspace(0.0, self.span_m, n))

    @property
    def lowest_s_m(self) -> float:
        """Along-span coordinate of the lowest point of the span (vertex or lower end)."""
        return float(np.clip(self.s0_m, 0.0, self.span_m))

    @property
    def lowest_gcs(self) -> Array:
        """Lowest GCS point of the conductor within the span.

        >>> Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 9.0).lowest_gcs.round(9).tolist()
        [150.0, 0.0, 21.0]
        """
        return self.point_at(self.lowest_s_m)

    @classmethod
    def fit(
        cls,
        name: str,
        X_gcs_points: ArrayLike,
        A_gcs: ArrayLike | None = None,
        B_gcs: ArrayLike | None = None,
    ) -> Catenary:
        """Least-squares catenary through conductor points (N, 3) in GCS; residual in `fit_rms_m`.

        Without attachments the vertical plane comes from a PCA line fit on (x, y) and the span
        runs between the extreme points; with A and B given the curve passes through them.
        """
        X = np.asarray(X_gcs_points, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3:
            raise InputError(f"conductor {name!r}: expected (N, 3) points, got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise InputError(f"conductor {name!r}: points contain NaN or infinite values")
        if X.shape[0] < 3:
            raise InputError(f"conductor {name!r}: {X.shape[0]} points; a fit needs at least 3")
        if (A_gcs is None) != (B_gcs is None):
            raise InputError(f"conductor {name!r}: give both attachments or neither")
        z = X[:, 2]
        if A_gcs is None or B_gcs is None:
            centre = X[:, :2].mean(axis=0)
            _, sv, Vt = np.linalg.svd(X[:, :2] - centre, full_matrices=False)
            u = Vt[0] if Vt[0][np.argmax(np.abs(Vt[0]))] > 0 else -Vt[0]
            s = (X[:, :2] - centre) @ u
            _check_spread(name, s)
            if sv[1] > 0.5 * sv[0]:
                raise InputError(f"conductor {name!r}: points do not lie along a horizontal line")
            s_lo, span_m = float(s.min()), float(np.ptp(s))
            t = s - s_lo
            z_start, slope, kappa = _fit_free(t, z, span_m, name)
            a = 1.0 / kappa
            s0 = -a * float(np.arcsinh(slope))
            rise_m = float(_rise(span_m, a, s0))
            A = np.append(centre + s_lo * u, z_start)
            B = np.append(centre + (s_lo + span_m) * u, z_start + rise_m)
        else:
            A = _vector3(A_gcs, f"conductor {name!r}: attachment A_gcs")
            B = _vector3(B_gcs, f"conductor {name!r}: attachment B_gcs")
            span_m = float(np.hypot(*(B[:2] - A[:2])))
            if not span_m > MIN_SPAN_M:
                raise InputError(f"conductor {name!r}: attachments have no horizontal span")
            t = (X[:, :2] - A[:2]) @ ((B[:2] - A[:2]) / span_m)
            _check_spread(name, t)
            z_start, rise_m = float(A[2]), float(B[2] - A[2])
            a = 1.0 / _fit_attached(t, z - z_start, span_m, rise_m, name)
            s0 = _s0_from_a(a, span_m, rise_m)
        residual = z - z_start - _rise(t, a, s0)
        sag_m = rise_m / 2.0 - float(_rise(span_m / 2.0, a, s0))
        try:
            return cls(name, A, B, sag_m, fit_rms_m=float(np.sqrt(np.mean(residual**2))))
        except InputError as exc:
            raise InputError(f"fitted catenary is not plausible: {exc}") from exc


def _check_spread(name: str, s: Array) -> None:
    if np.ptp(s) <= MIN_SPAN_M or np.unique(np.round(s / MIN_SPAN_M)).size < 3:
        raise InputError(f"conductor {name!r}: points do not span the line (need 3 positions)")


def _kappa_bounds(span_m: float) -> tuple[float, float]:
    return 1e-12 / span_m, 2.0 * _MAX_HALF_SPAN_OVER_A / span_m


def _fit_free(t: Array, z: Array, span_m: float, name: str) -> tuple[float, float, float]:
    """(z at t=0, slope at t=0, curvature 1/a) of the least-squares catenary z(t)."""
    p2, p1, p0 = np.polyfit(t, z, 2)
    if not p2 * span_m**2 / 4.0 > _MIN_SAG_RATIO * span_m:
        raise InputError(f"conductor {name!r}: points do not sag (straight or bent upward)")
    lo, hi = _kappa_bounds(span_m)

    def residual(p: Array) -> Array:
        a = 1.0 / float(p[2])
        return float(p[0]) + _rise(t, a, -a * float(np.arcsinh(p[1]))) - z

    x0 = np.array([p0, p1, np.clip(2.0 * p2, 2 * lo, hi / 2)])
    res = least_squares(residual, x0, bounds=([-np.inf, -np.inf, lo], [np.inf, np.inf, hi]))
    return float(res.x[0]), float(res.x[1]), float(res.x[2])


def _fit_attached(t: Array, dz: Array, span_m: float, rise_m: float, name: str) -> float:
    """Curvature 1/a of the least-squares catenary through (0, 0) and (span_m, rise_m)."""
    g = 4.0 * t * (span_m - t) / span_m**2  # parabolic sag shape, 1 at mid-span
    sag0 = float(np.sum((rise_m * t / span_m - dz) * g) / np.sum(g * g))
    if not sag0 > _MIN_SAG_RATIO * span_m:
        raise InputError(f"conductor {name!r}: points do not sag below the chord A-B")
    lo, hi = _kappa_bounds(span_m)

    def residual(p: Array) -> Array:
        a = 1.0 / float(p[0])
        return _rise(t, a, _s0_from_a(a, span_m, rise_m)) - dz

    x0 = np.clip(8.0 * sag0 / span_m**2, 2 * lo, hi / 2)
    return float(least_squares(residual, [x0], bounds=([lo], [hi])).x[0])


@dataclass(frozen=True, eq=False)
class Clearance:
    """Clearance of a GCS point to one conductor, metres, with first-order 1-sigma values."""

    conductor: str
    distance_m: float  # minimum 3-D distance to the curve over the span
    vertical_m: float  # z_conductor(s_P) - z_P; negative when the point is above the conductor
    horizontal_m: float  # distance to the conductor's vertical plane
    nearest_gcs: Array  # nearest conductor point, GCS
    sigma_distance_m: float = 0.0
    sigma_vertical_m: float = 0.0
    sigma_horizontal_m: float = 0.0


def _covariance(cov_gcs: ArrayLike | None) -> Array | None:
    if cov_gcs is None:
        return None
    cov = np.asarray(cov_gcs, dtype=np.float64)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise InputError(f"point covariance must be a finite 3x3 matrix, got shape {cov.shape}")
    tol = 1e-9 * max(float(np.abs(cov).max()), 1e-300)
    if not np.allclose(cov, cov.T, rtol=0.0, atol=tol) or np.linalg.eigvalsh(cov).min() < -tol:
        raise InputError("point covariance is not symmetric positive semi-definite")
    sym: Array = 0.5 * (cov + cov.T)
    return sym


def _nearest_s(cat: Catenary, X: Array) -> float:
    """Along-span s of the conductor point nearest to X: dense samples, then refine per basin."""
    s = np.linspace(0.0, cat.span_m, _N_SEARCH)
    d2 = np.sum((cat.point_at(s) - X) ** 2, axis=1)
    local = np.flatnonzero((d2 <= np.r_[np.inf, d2[:-1]]) & (d2 <= np.r_[d2[1:], np.inf]))
    best = local[np.argsort(d2[local])[:4]]  # sampled local minima, endpoints included
    s_x, z_x = float(cat.s_from_gcs(X)[0]), float(X[2])

    def f(si: float) -> float:
        return float(np.sum((cat.point_at(si) - X) ** 2))

    def df(si: float) -> float:  # d f / d s / 2; the offset from the plane does not depend on s
        return (si - s_x) + (cat.z_at(si) - z_x) * cat.slope_at(si)

    candidates = [0.0, cat.span_m]
    for i in best:
        lo, hi = float(s[max(i - 1, 0)]), float(s[min(i + 1, s.size - 1)])
        candidates.append(float(s[i]))
        if df(lo) < 0.0 < df(hi):
            candidates.append(float(brentq(df, lo, hi, xtol=1e-12)))
        else:
            opt = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
            candidates.append(float(opt.x))
    return min(candidates, key=f)


def clearance_to(
    catenary: Catenary, X_gcs: ArrayLike, cov_gcs: ArrayLike | None = None
) -> Clearance:
    """Clearance of GCS point X_gcs (3,) to a conductor, 1-sigma from covariance cov_gcs (3, 3).

    >>> cat = Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 9.0)
    >>> c = clearance_to(cat, [150, 0, 1], cov_gcs=np.diag([0.01, 0.01, 0.04]))
    >>> round(c.distance_m, 9), round(c.vertical_m, 9), c.horizontal_m, c.sigma_vertical_m
    (20.0, 20.0, 0.0, 0.2)
    """
    X = _vector3(X_gcs, "point X_gcs")
    cov = _covariance(cov_gcs)
    span_m, u, n = catenary.span_m, catenary.direction_gcs, catenary.normal_gcs
    s_raw = float(catenary.s_from_gcs(X)[0])
    s_p = float(np.clip(s_raw, 0.0, span_m))
    vertical_m = catenary.z_at(s_p) - float(X[2])
    horizontal_m = abs(float((X[:2] - catenary.A_gcs[:2]) @ n[:2]))
    nearest = catenary.point_at(_nearest_s(catenary, X))
    diff = X - nearest
    distance_m = float(np.linalg.norm(diff))
    sig = [0.0, 0.0, 0.0]
    if cov is not None:
        slope = catenary.slope_at(s_p) if 0.0 < s_raw < span_m else 0.0
        g_vert = np.array([slope * u[0], slope * u[1], -1.0])
        g_dist = diff / distance_m if distance_m > 0.0 else None
        var_dist = g_dist @ cov @ g_dist if g_dist is not None else np.linalg.eigvalsh(cov)[-1]
        variances = (var_dist, g_vert @ cov @ g_vert, n @ cov @ n)
        sig = [float(np.sqrt(max(float(v), 0.0))) for v in variances]
    return Clearance(catenary.name, distance_m, vertical_m, horizontal_m, nearest, *sig)


def nearest_clearance(
    catenaries: Iterable[Catenary], X_gcs: ArrayLike, cov_gcs: ArrayLike | None = None
) -> Clearance:
    """Clearance of GCS point X_gcs (3,) to the nearest of several conductors (phases)."""
    found = [clearance_to(cat, X_gcs, cov_gcs) for cat in catenaries]
    if not found:
        raise InputError("no conductors given")
    return min(found, key=lambda c: c.distance_m)


_N_BOUND = 2049  # conductor samples per span for the distance bound (0.15 m over 300 m)


def _distance_to_ellipsoid(Q: Array, X: Array, cov: Array, k_sigma: float) -> Array:
    """Distances (m,) of points Q (m, 3) to the ellipsoid {X + d : d' cov^-1 d <= k^2}."""
    w, V = np.linalg.eigh(cov)
    a = np.maximum(k_sigma * np.sqrt(np.clip(w, 0.0, None)), 1e-9)  # semi-axes
    y = (Q - X) @ V
    outside = np.sum((y / a) ** 2, axis=1) > 1.0
    # Nearest point a^2 y / (a^2 + t): t > 0 solves sum (a y / (a^2 + t))^2 = 1, decreasing
    # in t; bisection, vectorised over the points.
    lo = np.zeros(len(Q))
    hi = np.sqrt(3.0) * np.max(a * np.abs(y), axis=1) + 1e-9
    for _ in range(64):
        t = 0.5 * (lo + hi)
        g = np.sum((a * y / (a**2 + t[:, None])) ** 2, axis=1)
        lo = np.where(g > 1.0, t, lo)
        hi = np.where(g > 1.0, hi, t)
    p = a**2 * y / (a**2 + hi[:, None])
    return np.where(outside, np.linalg.norm(y - p, axis=1), 0.0)


def _golden_min(f: Callable[[float], float], lo: float, hi: float, iters: int = 60) -> float:
    """Minimum of a convex f over [lo, hi]."""
    r = 0.5 * (math.sqrt(5.0) - 1.0)
    a, b = lo, hi
    for _ in range(iters):
        c, d = b - r * (b - a), a + r * (b - a)
        if f(c) <= f(d):
            b = d
        else:
            a = c
    return min(f(lo), f(hi), f(0.5 * (a + b)))


def _vertical_bound(cat: Catenary, X: Array, cov: Array, k_sigma: float) -> float:
    """Smallest z_conductor(clip(s)) - z over the k-sigma ellipsoid around X."""
    u = np.array([cat.direction_gcs[0], cat.direction_gcs[1], 0.0])  # ds/dX
    ez = np.array([0.0, 0.0, 1.0])
    s0 = float(cat.s_from_gcs(X)[0])
    q = float(u @ cov @ u)
    czu, czz = float(ez @ cov @ u), float(cov[2, 2])
    if q <= 1e-12 * max(czz, 1e-300):  # no spread along the span: one slice
        z_top = float(X[2]) + k_sigma * math.sqrt(czz)
        return float(cat.z_at(min(max(s0, 0.0), cat.span_m))) - z_top
    rest = math.sqrt(max(czz - czu**2 / q, 0.0))
    half = k_sigma * math.sqrt(q)  # the ellipsoid's extent in s

    def vertical(t: float) -> float:  # at s0 + t: the conductor less the slice's highest point
        top = czu * t / q + math.sqrt(max(k_sigma**2 - t * t / q, 0.0)) * rest
        return float(cat.z_at(min(max(s0 + t, 0.0), cat.span_m))) - (float(X[2]) + top)

    cuts = sorted({-half, half, *(c for c in (-s0, cat.span_m - s0) if -half < c < half)})
    return min(_golden_min(vertical, a, b) for a, b in zip(cuts, cuts[1:], strict=False))


def clearance_bounds(
    catenaries: Iterable[Catenary], X_gcs: ArrayLike, cov_gcs: ArrayLike, k_sigma: float
) -> tuple[Clearance, ...]:
    """Per conductor, the smallest clearance components anywhere within `k_sigma` sigmas of
    X_gcs: a bound that holds however large the sigma (no sigmas in the results).

    First order alone is no bound when the sigma is large: a far point's range sigma runs to
    tens of metres, and its ellipsoid reaches past one phase towards another. So:
    - 3-D distance: the distance of the conductor (sampled, less half a sample step: the
      distance is 1-Lipschitz along the curve) to the k-sigma ellipsoid, solved exactly;
    - horizontal: |offset| - k sigma, exact (the offset from the conductor's plane is linear);
    - vertical: z_conductor(s) - z, minimised over slices of the ellipsoid across the span
      (on each slice the highest point is closed-form; over s the function is convex on the
      span and beyond each end, so golden-section search is exact there).

    >>> cat = Catenary.from_sag("L1", [0, 0, 30], [300, 0, 30], 9.0)
    >>> (b,) = clearance_bounds([cat], [150, 0, 1], np.diag([0.01, 0.01, 0.04]), 3.0)
    >>> round(b.distance_m, 3), round(b.vertical_m, 6), b.horizontal_m  # 19.4, less 0.074
    (19.326, 19.4, 0.0)
    """
    X = _vector3(X_gcs, "point X_gcs")
    cov = _covariance(cov_gcs)
    if cov is None or not (math.isfinite(k_sigma) and k_sigma >= 0.0):
        raise InputError(f"a clearance bound needs a covariance and k_sigma >= 0, got {k_sigma!r}")
    bounds = []
    w = np.linalg.eigvalsh(cov)
    a_min, a_max = k_sigma * np.sqrt(np.clip(w[[0, -1]], 0.0, None))  # semi-axes
    for cat in catenaries:
        at_x = clearance_to(cat, X, cov)
        curve = cat.point_at(np.linspace(0.0, cat.span_m, _N_BOUND))
        half_step = 0.5 * float(np.max(np.linalg.norm(np.diff(curve, axis=0), axis=1)))
        # Solved only where the minimum can be: the ellipsoid holds the ball of radius a_min
        # and lies in the one of a_max, so r - a_max <= distance <= max(r - a_min, 0).
        r = np.linalg.norm(curve - X, axis=1)
        can = np.flatnonzero(r - a_max <= np.min(np.maximum(r - a_min, 0.0)) + 1e-9)
        to_ellipsoid = _distance_to_ellipsoid(curve[can], X, cov, k_sigma)
        nearest = int(can[np.argmin(to_ellipsoid)])
        distance_m = max(float(np.min(to_ellipsoid)) - half_step, 0.0)
        vertical_m = _vertical_bound(cat, X, cov, k_sigma)
        horizontal_m = max(at_x.horizontal_m - k_sigma * at_x.sigma_horizontal_m, 0.0)
        # a copy: a row view would keep the whole 2049-point curve alive with the result
        nearest_gcs = curve[nearest].copy()
        bounds.append(Clearance(cat.name, distance_m, vertical_m, horizontal_m, nearest_gcs))
    if not bounds:
        raise InputError("no conductors given")
    return tuple(bounds)
