"""Stereo reconstruction that minimizes reprojection error in both images, with uncertainty.

Each point starts from the linear (DLT) triangulation of undistorted pixels and is refined by
Gauss-Newton on its four pixel residuals. Its 1-sigma covariance has two parts: pixel noise
(`sigma_px` per axis) through the point's own Jacobian, and the calibration covariance through
the implicit-function derivative dX/dtheta = -(J^T J)^-1 J^T dr/dtheta. The calibration part
correlates points measured with the same cameras, so joint covariances are kept for
derived quantities (two-point heights, distances).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from towerwatch.geometry.calibration import StereoCalibration, perturbed
from towerwatch.geometry.camera import Camera, depth_m, normalized_from_pixels, project
from towerwatch.geometry.errors import TriangulationError
from towerwatch.geometry.survey import SIDES

Array = NDArray[np.float64]

_MIN_ANGLE_RAD = 1e-4  # rays closer to parallel than this give no depth
_PARAM_STEP = {"f": 1e-2, "cx": 1e-2, "cy": 1e-2, "k1": 1e-6, "k2": 1e-6}


@dataclass(frozen=True)
class Reconstruction:
    """Points in the calibration's frame (N, 3) with a joint covariance (3N, 3N), metres."""

    X: Array
    cov: Array
    cov_pixel: Array
    cov_calibration: Array
    residuals_px: Array  # (N, 4): left u, v, right u, v reprojection residuals

    def sigma(self, i: int) -> Array:
        """1-sigma (x, y, z) of point i, metres."""
        return np.sqrt(np.diag(self.cov)[3 * i : 3 * i + 3])

    def propagate(self, fn: Callable[[Array], Array]) -> tuple[Array, Array]:
        """(value, covariance) of a function of all points, first order (central differences)."""
        x0 = self.X.ravel()
        value = np.atleast_1d(fn(self.X))
        h = 1e-6
        cols = []
        for i in range(x0.size):
            e = np.zeros_like(x0)
            e[i] = h
            cols.append(
                (
                    np.atleast_1d(fn((x0 + e).reshape(-1, 3)))
                    - np.atleast_1d(fn((x0 - e).reshape(-1, 3)))
                )
                / (2 * h)
            )
        G = np.stack(cols, axis=1)
        return value, G @ self.cov @ G.T


def _linear_point(cams: tuple[Camera, Camera], uvs: tuple[Array, Array]) -> Array:
    """Linear triangulation from undistorted normalized coordinates."""
    rows = []
    for cam, uv in zip(cams, uvs, strict=True):
        xn = normalized_from_pixels(cam, uv[None, :])[0]
        P = np.hstack([cam.R, cam.t[:, None]])
        rows.append(xn[0] * P[2] - P[0])
        rows.append(xn[1] * P[2] - P[1])
    _, _, vt = np.linalg.svd(np.asarray(rows))
    Xh = vt[-1]
    if abs(Xh[3]) < 1e-12:
        raise TriangulationError("the two rays are parallel: the point is at infinity")
    return np.asarray(Xh[:3] / Xh[3], dtype=np.float64)


def linear_point(
    cal: StereoCalibration, uv_left: tuple[float, float], uv_right: tuple[float, float]
) -> Array:
    """The linear (DLT) point of one pixel pair, unrefined, in the calibration's frame (m):
    cheap enough for a detector's rough depth; TriangulationError for parallel rays."""
    uvs = (np.asarray(uv_left, dtype=np.float64), np.asarray(uv_right, dtype=np.float64))
    return _linear_point((cal.left, cal.right), uvs)


PointsFromParams = Callable[[Array], Array]


def _residuals(cams: tuple[Camera, Camera], X: Array, uvs: tuple[Array, Array]) -> Array:
    """Stacked [left (u, v), right (u, v)] residuals (K, 4) of points X (K, 3)."""
    return np.hstack([project(c, X) - uv for c, uv in zip(cams, uvs, strict=True)])


def _structure_residuals(
    cams: tuple[Camera, Camera],
    g: PointsFromParams,
    p: Array,
    uvs: tuple[Array, Array],
    w: Array,
) -> Array:
    return (_residuals(cams, g(p), uvs) * w[:, None]).ravel()


def _jacobian(f: Callable[[Array], Array], p: Array, h: float = 1e-5) -> Array:
    cols = []
    for i in range(p.size):
        e = np.zeros_like(p)
        e[i] = h
        cols.append((f(p + e) - f(p - e)) / (2 * h))
    return np.stack(cols, axis=1)


def fit_structure(
    cams: tuple[Camera, Camera],
    g: PointsFromParams,
    p0: Array,
    uvs: tuple[Array, Array],
    sigma_px: Array,
    iterations: int = 15,
) -> tuple[Array, Array, Array]:
    """Gauss-Newton for structure parameters p whose points g(p) (K, 3) best fit both images.

    Returns (p, J, w): the solution, the weighted residual Jacobian and the row weights 1/sigma.
    """
    w = 1.0 / np.asarray(sigma_px, dtype=np.float64)

    def f(q: Array) -> Array:
        return _structure_residuals(cams, g, q, uvs, w)

    p = p0.astype(np.float64).copy()
    for _ in range(iterations):
        J = _jacobian(f, p)
        step, *_ = np.linalg.lstsq(J, -f(p), rcond=None)
        p = p + step
        if np.linalg.norm(step) < 1e-10 * max(1.0, float(np.linalg.norm(p))):
            break
    return p, _jacobian(f, p), w


def _ray_angle(cams: tuple[Camera, Camera], X: Array) -> float:
    a = X - cams[0].center_gcs
    b = X - cams[1].center_gcs
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.arccos(min(1.0, max(-1.0, c))))


def _calibration_jacobian(cal: StereoCalibration, X: Array, w: Array) -> tuple[Array, Array]:
    """(d weighted residuals / d theta (4K, P), Sigma_theta (P, P)) over both cameras."""
    blocks_J = []
    blocks_cov = []
    for k, side in enumerate(SIDES):
        fit = cal.fits.get(side)
        if fit is None or fit.covariance is None:
            continue
        cam = cal.camera(side)
        names = fit.param_names
        J = np.zeros((X.shape[0], 4, len(names)))
        for i, name in enumerate(names):
            h = _PARAM_STEP.get(name, 1e-7 if name.startswith("w") else 1e-5)
            e = np.zeros(len(names))
            e[i] = h
            up = project(perturbed(cam, names, e), X)
            dn = project(perturbed(cam, names, -e), X)
            J[:, 2 * k : 2 * k + 2, i] = (up - dn) / (2 * h) * w[:, None]
        blocks_J.append(J.reshape(-1, len(names)))
        blocks_cov.append(fit.covariance)
    if not blocks_J:
        return np.zeros((4 * X.shape[0], 0)), np.zeros((0, 0))
    return np.hstack(blocks_J), _block_diag(blocks_cov)


def _block_diag(blocks: list[Array]) -> Array:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    o = 0
    for b in blocks:
        out[o : o + b.shape[0], o : o + b.shape[0]] = b
        o += b.shape[0]
    return out


def _check_points(cal: StereoCalibration, X: Array, names: list[str]) -> None:
    cams = (cal.left, cal.right)
    behind = [
        n
        for n, z1, z2 in zip(names, depth_m(cal.left, X), depth_m(cal.right, X), strict=True)
        if z1 <= 0 or z2 <= 0
    ]
    if behind:
        raise TriangulationError("points reconstruct behind a camera", behind)
    parallel = [n for n, Xi in zip(names, X, strict=True) if _ray_angle(cams, Xi) < _MIN_ANGLE_RAD]
    if parallel:
        raise TriangulationError("rays are nearly parallel: no usable depth", parallel)


def _parse_pixels(
    uv_left: ArrayLike,
    uv_right: ArrayLike,
    sigma_px: ArrayLike,
    ids: Sequence[str] | None,
) -> tuple[Array, Array, Array, list[str]]:
    L = np.atleast_2d(np.asarray(uv_left, dtype=np.float64))
    Rt = np.atleast_2d(np.asarray(uv_right, dtype=np.float64))
    if L.ndim != 2 or L.shape[1] != 2 or Rt.ndim != 2 or Rt.shape[1] != 2:
        raise TriangulationError(
            f"pixels must be (N, 2) arrays, got {list(L.shape)} and {list(Rt.shape)}"
        )
    n = len(L)
    if len(Rt) != n:
        raise TriangulationError(f"{n} left pixels but {len(Rt)} right pixels")
    names = list(ids) if ids is not None else [str(i) for i in range(n)]
    bad = [
        names[i] for i in range(n) if not (np.all(np.isfinite(L[i])) and np.all(np.isfinite(Rt[i])))
    ]
    if bad:
        raise TriangulationError("NaN or infinite pixel coordinates", bad)
    sig = np.array(np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (n,)))
    if np.any(~np.isfinite(sig)) or np.any(sig <= 0):
        raise TriangulationError("pixel sigma must be positive and finite", names)
    return L, Rt, sig, names


def _sensitivities(
    cal: StereoCalibration, g: PointsFromParams, p: Array, J: Array, w: Array
) -> tuple[Array, Array, Array]:
    """(pixel-noise covariance of p, dp/dtheta, Sigma_theta) at a structure solution p."""
    JtJ_inv: Array = np.asarray(np.linalg.inv(J.T @ J), dtype=np.float64)
    Jt, cov_theta = _calibration_jacobian(cal, g(p), w)
    D: Array = -JtJ_inv @ J.T @ Jt
    return JtJ_inv, D, cov_theta


def _calibration_part(D: Array, cov_theta: Array) -> Array:
    """Covariance D Sigma_theta D^T, zero when the calibration carries no covariance."""
    if not cov_theta.size:
        return np.zeros((D.shape[0], D.shape[0]))
    out: Array = D @ cov_theta @ D.T
    return out


def _refine_points(
    cams: tuple[Camera, Camera], X: Array, uvs: tuple[Array, Array], iterations: int = 15
) -> tuple[Array, Array]:
    """Gauss-Newton on N independent points at once: (X (N, 3), Jacobians (N, 4, 3) in px/m)."""
    h = 1e-5

    def jac(Xc: Array) -> Array:
        cols = []
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            cols.append((_residuals(cams, Xc + e, uvs) - _residuals(cams, Xc - e, uvs)) / (2 * h))
        return np.stack(cols, axis=2)

    for _ in range(iterations):
        J = jac(X)
        r = _residuals(cams, X, uvs)
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtr = np.einsum("nki,nk->ni", J, r)
        # A tiny Levenberg damping keeps a degenerate point from stopping the others.
        damp = 1e-12 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        step = -np.linalg.solve(JtJ + damp + 1e-300 * np.eye(3), Jtr[..., None])[..., 0]
        X = X + step
        if not np.all(np.isfinite(X)) or np.max(np.linalg.norm(step, axis=1)) < 1e-9:
            break
    return X, jac(X)


def triangulate(
    cal: StereoCalibration,
    uv_left: ArrayLike,
    uv_right: ArrayLike,
    sigma_px: ArrayLike = 0.5,
    ids: Sequence[str] | None = None,
) -> Reconstruction:
    """Reconstruct N point pairs (pixels (N, 2) each) in the calibration's frame, metres."""
    L, Rt, sig, names = _parse_pixels(uv_left, uv_right, sigma_px, ids)
    cams = (cal.left, cal.right)
    n = len(L)
    X0 = np.zeros((n, 3))
    for i in range(n):
        try:
            X0[i] = _linear_point(cams, (L[i], Rt[i]))
        except TriangulationError:
            raise TriangulationError("the two rays are parallel", [names[i]]) from None
    X, J = _refine_points(cams, X0, (L, Rt))
    JtJ = np.einsum("nki,nkj->nij", J, J)
    unstable = [
        names[i]
        for i in range(n)
        if not (
            np.all(np.isfinite(X[i]))
            and np.all(np.isfinite(JtJ[i]))
            and np.linalg.cond(JtJ[i]) < 1e12
        )
    ]
    if unstable:
        raise TriangulationError("no stable reconstruction (rays do not pin the point)", unstable)
    _check_points(cal, X, names)
    # Pixel parts are independent per point; the calibration part correlates the points.
    Jw = J / sig[:, None, None]
    JtJ_inv = np.linalg.inv(np.einsum("nki,nkj->nij", Jw, Jw))  # (N, 3, 3)
    cov_pix = np.zeros((3 * n, 3 * n))
    for i in range(n):
        cov_pix[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = JtJ_inv[i]
    Jt, cov_theta = _calibration_jacobian(cal, X, 1.0 / sig)  # (4N, P), rows point-major
    if cov_theta.size:
        Jt3 = Jt.reshape(n, 4, -1)
        D = -np.einsum("nij,nkj,nkp->nip", JtJ_inv, Jw, Jt3).reshape(3 * n, -1)
        cov_cal = _calibration_part(D, cov_theta)
    else:
        cov_cal = np.zeros_like(cov_pix)
    res = _residuals(cams, X, (L, Rt))
    return Reconstruction(X, cov_pix + cov_cal, cov_pix, cov_cal, res)


def _one_point(p: Array) -> Array:
    return p.reshape(1, 3)


@dataclass(frozen=True)
class VerticalLine:
    """Points on one vertical line: shared (x, y), heights z (K,), joint covariance (2+K)."""

    xy: Array
    z: Array
    cov: Array
    residuals_px: Array

    @property
    def X(self) -> Array:
        """The K points (K, 3)."""
        return np.column_stack(
            [np.full(self.z.size, self.xy[0]), np.full(self.z.size, self.xy[1]), self.z]
        )

    def height_between(self, i: int, j: int) -> tuple[float, float]:
        """(z_j - z_i, 1-sigma) in metres."""
        a, b = 2 + i, 2 + j
        var = self.cov[a, a] + self.cov[b, b] - 2 * self.cov[a, b]
        return float(self.z[j] - self.z[i]), float(np.sqrt(max(var, 0.0)))


def triangulate_vertical(
    cal: StereoCalibration,
    uv_left: ArrayLike,
    uv_right: ArrayLike,
    sigma_px: ArrayLike = 0.5,
    ids: Sequence[str] | None = None,
) -> VerticalLine:
    """Reconstruct K >= 2 points known to lie on one vertical line (a pole, an upright object).

    The points share x and y, so their depth is estimated from all 4K pixel coordinates
    together; their height difference then rests on the angle between them, not on two
    independent depths. Only meaningful in a GCS calibration (z up).
    """
    if cal.frame != "gcs":
        raise TriangulationError("vertical-line reconstruction needs a calibration in GCS")
    L, Rt, sig, names = _parse_pixels(uv_left, uv_right, sigma_px, ids)
    if len(L) < 2:
        raise TriangulationError("a vertical line needs at least two points", names)
    free = triangulate(cal, L, Rt, list(sig), names)
    k = len(L)

    def g(p: Array) -> Array:
        return np.column_stack([np.full(k, p[0]), np.full(k, p[1]), p[2:]])

    p0 = np.concatenate([free.X[:, :2].mean(axis=0), free.X[:, 2]])
    cams = (cal.left, cal.right)
    p, J, w = fit_structure(cams, g, p0, (L, Rt), sig)
    _check_points(cal, g(p), names)
    cov_pix, D, cov_theta = _sensitivities(cal, g, p, J, w)
    cov = cov_pix + _calibration_part(D, cov_theta)
    return VerticalLine(p[:2], p[2:], cov, _residuals(cams, g(p), (L, Rt)))
