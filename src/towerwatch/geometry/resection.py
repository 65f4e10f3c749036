"""Direct calibration of both cameras in GCS from surveyed markers (the default method).

Every marker has surveyed GCS coordinates, so each camera is estimated straight in GCS: a
normalized DLT on non-coplanar points (or PnP when lab intrinsics are given) starts a joint
Levenberg-Marquardt adjustment of both cameras with a robust loss; markers whose residual is
far beyond the robust noise level are named as outliers and dropped, and the final linear-loss
fit gives per-point residuals and the parameter covariance (a-posteriori variance factor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy import stats
from scipy.optimize import least_squares

from towerwatch.geometry.calibration import (
    CameraFit,
    StereoCalibration,
    camera_fit_from_residuals,
    perturbed,
)
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.errors import DegenerateSurvey, InputError
from towerwatch.geometry.survey import SIDES, Intrinsics, Side, Survey, validate_survey

Array = NDArray[np.float64]

_MIN_POINTS = 6


def outlier_limit_sigma(n_points: int, n_residuals: int, false_alarm: float = 0.01) -> float:
    """Residual-norm limit, in robust sigmas, that flags a clean survey with prob. `false_alarm`.

    The budget is split over the n points (Bonferroni). The noise is estimated from the
    residuals by the MAD (about 37 % efficient), so |r|^2 / (2 sigma^2) is taken as
    F(2, 0.37 * n_residuals) rather than chi-square: the limit widens for small surveys.

    >>> round(outlier_limit_sigma(200, 400), 2)
    4.6
    """
    dof = max(0.37 * n_residuals, 2.0)
    q = 1.0 - false_alarm / max(n_points, 1)
    return float(np.sqrt(2.0 * stats.f.ppf(q, 2, dof)))


@dataclass(frozen=True)
class ResectionOptions:
    """Choices of the resection estimator."""

    distortion_terms: int = 0  # 0: hold distortion fixed; 1: estimate k1; 2: k1 and k2
    intrinsics_mode: Literal["prior", "fixed"] = "prior"
    outlier_false_alarm: float = 0.01  # chance that a clean survey names any outlier
    max_outlier_fraction: float = 0.2  # more disagreeing markers than this: refuse the survey
    outlier_floor_px: float = 1.0
    max_outlier_rounds: int = 3
    max_relative_sigma_f: float = 0.05
    max_condition: float = 1e12
    default_prior_sigma_f_rel: float = 0.005
    default_prior_sigma_c_px: float = 10.0
    nominal_sigma_px: float = 0.5


def check_spread(ids: list[str], xyz: Array, side: str) -> None:
    """Raise DegenerateSurvey when the points are collinear or coplanar (relative thickness)."""
    centred = xyz - xyz.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] <= 1e-9 or s[1] / s[0] < 1e-3:
        raise DegenerateSurvey(f"{side} camera: the points are collinear", ids)
    if s[2] / s[0] < 1e-3:
        raise DegenerateSurvey(
            f"{side} camera: the points are coplanar; resection without intrinsics needs "
            "points off one plane (or give lab intrinsics)",
            ids,
        )


def _normalizer(p: Array) -> Array:
    """Similarity that moves points to their centroid and scales mean distance to sqrt(dim)."""
    dim = p.shape[1]
    c = p.mean(axis=0)
    d = np.mean(np.linalg.norm(p - c, axis=1))
    s = np.sqrt(dim) / d
    T = np.eye(dim + 1)
    T[:dim, :dim] *= s
    T[:dim, dim] = -s * c
    return T


def dlt_camera(xyz: Array, uv: Array) -> tuple[Array, Array, Array]:
    """(K, R, t) from >= 6 non-coplanar GCS points and their pixels by the normalized DLT.

    Distortion is ignored; the result seeds the bundle adjustment.
    """
    T2, T3 = _normalizer(uv), _normalizer(xyz)
    Xh = np.hstack([xyz, np.ones((len(xyz), 1))]) @ T3.T
    xh = np.hstack([uv, np.ones((len(uv), 1))]) @ T2.T
    rows = []
    for X, x in zip(Xh, xh, strict=True):
        rows.append(np.concatenate([np.zeros(4), -x[2] * X, x[1] * X]))
        rows.append(np.concatenate([x[2] * X, np.zeros(4), -x[0] * X]))
    _, _, vt = np.linalg.svd(np.asarray(rows))
    P = np.linalg.inv(T2) @ vt[-1].reshape(3, 4) @ T3
    w = np.hstack([xyz, np.ones((len(xyz), 1))]) @ P[2]
    if np.median(w) < 0:
        P = -P
    M = P[:, :3]
    if np.linalg.det(M) < 0:
        raise DegenerateSurvey(
            "the DLT gives a mirrored camera: markers behind the camera, or too close to one "
            "plane to fix the camera"
        )
    K, R = scipy.linalg.rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    return K / scale, R, t


def _initial_camera(
    side: Side, ids: list[str], xyz: Array, uv: Array, lab: Intrinsics | None
) -> Camera:
    """A starting camera: PnP with lab intrinsics, else the DLT with square pixels, no skew."""
    if lab is not None:
        ok, rvec, tvec = cv2.solvePnP(xyz, uv, lab.K, lab.dist, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise DegenerateSurvey(f"{side} camera: PnP failed with the lab intrinsics", ids)
        R, _ = cv2.Rodrigues(rvec)
        return Camera(
            lab.K,
            lab.dist,
            np.asarray(R, dtype=np.float64),
            np.asarray(tvec, dtype=np.float64).ravel(),
        )
    check_spread(ids, xyz, side)
    try:
        K, R, t = dlt_camera(xyz, uv)
    except DegenerateSurvey as exc:
        raise DegenerateSurvey(f"{side} camera: {exc}", ids) from None
    f = 0.5 * (K[0, 0] + K[1, 1])
    if not np.isfinite(f) or f <= 0:
        raise DegenerateSurvey(f"{side} camera: the DLT gives no usable focal length", ids)
    K_sq = np.array([[f, 0.0, K[0, 2]], [0.0, f, K[1, 2]], [0.0, 0.0, 1.0]])
    return Camera(K_sq, np.zeros(5), R, t)


def _param_names(options: ResectionOptions, lab: Intrinsics | None) -> tuple[str, ...]:
    names: list[str] = []
    if lab is None or options.intrinsics_mode == "prior":
        names += ["f", "cx", "cy"]
    names += ["k1", "k2"][: options.distortion_terms]
    return (*names, "wx", "wy", "wz", "tx", "ty", "tz")


@dataclass
class _Block:
    """One camera's part of the joint adjustment."""

    side: Side
    ids: list[str]
    xyz: Array
    uv: Array
    cam0: Camera
    names: tuple[str, ...]
    lab: Intrinsics | None
    prior_sigma: dict[str, float]

    def residuals(self, delta: Array, nominal_sigma_px: float) -> Array:
        cam = perturbed(self.cam0, self.names, delta)
        r = (project(cam, self.xyz) - self.uv).ravel()
        if not self.prior_sigma or self.lab is None:
            return r
        # Priors pull toward the lab values, scaled to pixel residuals at the nominal noise.
        lab_K = self.lab.K
        values = {
            "f": (cam.focal_px, 0.5 * (lab_K[0, 0] + lab_K[1, 1])),
            "cx": (cam.K[0, 2], lab_K[0, 2]),
            "cy": (cam.K[1, 2], lab_K[1, 2]),
        }
        prior = [
            nominal_sigma_px * (values[n][0] - values[n][1]) / sig
            for n, sig in self.prior_sigma.items()
        ]
        return np.concatenate([r, prior])


def _make_block(survey: Survey, side: Side, options: ResectionOptions, dropped: set[str]) -> _Block:
    ids, xyz, uv = survey.arrays(side)
    keep = [i for i, pid in enumerate(ids) if pid not in dropped]
    ids = [ids[i] for i in keep]
    xyz, uv = xyz[keep], uv[keep]
    if len(ids) < _MIN_POINTS:
        raise DegenerateSurvey(
            f"{side} camera has {len(ids)} usable points; at least {_MIN_POINTS} are needed",
            ids,
        )
    lab = (survey.intrinsics or {}).get(side)
    cam0 = _initial_camera(side, ids, xyz, uv, lab)
    names = _param_names(options, lab)
    prior: dict[str, float] = {}
    if lab is not None and options.intrinsics_mode == "prior":
        f0 = 0.5 * (lab.K[0, 0] + lab.K[1, 1])
        prior["f"] = lab.sigma_f_px or options.default_prior_sigma_f_rel * f0
        prior["cx"] = lab.sigma_c_px or options.default_prior_sigma_c_px
        prior["cy"] = prior["cx"]
    if 2 * len(ids) <= len(names) - len(prior):
        raise DegenerateSurvey(f"{side} camera: too few points for {len(names)} parameters", ids)
    return _Block(side, ids, xyz, uv, cam0, names, lab, prior)


def _solve(blocks: list[_Block], options: ResectionOptions, robust: bool) -> list[Array]:
    """Joint LM over the blocks; returns each block's parameter increment."""
    sizes = [len(b.names) for b in blocks]
    splits = np.cumsum(sizes)[:-1]

    def fun(x: Array) -> Array:
        parts = np.split(x, splits)
        return np.concatenate(
            [b.residuals(d, options.nominal_sigma_px) for b, d in zip(blocks, parts, strict=True)]
        )

    x0 = np.zeros(sum(sizes))
    kwargs: dict[str, object] = {"x_scale": "jac", "max_nfev": 200}
    if robust:
        res = least_squares(fun, x0, method="trf", loss="huber", f_scale=1.0, **kwargs)
    else:
        res = least_squares(fun, x0, method="lm", **kwargs)
    return list(np.split(res.x, splits))


def _numeric_jacobian(block: _Block, options: ResectionOptions) -> Array:
    """d residuals / d parameters at the block's current camera (central differences)."""
    steps = {"f": 1e-2, "cx": 1e-2, "cy": 1e-2, "k1": 1e-6, "k2": 1e-6}
    n = len(block.names)
    cols = []
    for i, name in enumerate(block.names):
        h = steps.get(name, 1e-7 if name.startswith("w") else 1e-5)
        e = np.zeros(n)
        e[i] = h
        rp = block.residuals(e, options.nominal_sigma_px)
        rm = block.residuals(-e, options.nominal_sigma_px)
        cols.append((rp - rm) / (2 * h))
    return np.stack(cols, axis=1)


def _fit_block(block: _Block, options: ResectionOptions) -> CameraFit:
    """Residuals, noise estimate and covariance of a converged block (its cam0 is the solution)."""
    cam = block.cam0
    n_obs = 2 * len(block.ids)
    res = project(cam, block.xyz) - block.uv
    dof = n_obs - (len(block.names) - len(block.prior_sigma))
    sigma = float(np.sqrt(np.sum(res**2) / dof))
    J = _numeric_jacobian(block, options)
    # Weight pixel rows by the estimated noise and prior rows by their own sigma (undo the
    # nominal scaling); a floor keeps noise-free data from hiding an ill-conditioned survey.
    sigma_eff = max(sigma, 0.1 * options.nominal_sigma_px)
    w = np.full(J.shape[0], 1.0 / sigma_eff)
    w[n_obs:] = 1.0 / options.nominal_sigma_px
    Jw = J * w[:, None]
    info = Jw.T @ Jw
    d = np.sqrt(np.diag(info))
    if np.any(d <= 0):
        raise DegenerateSurvey(f"{block.side} camera: some parameters are not observed", block.ids)
    cond = float(np.linalg.cond(info / np.outer(d, d)))
    if not np.isfinite(cond) or cond > options.max_condition:
        raise DegenerateSurvey(
            f"{block.side} camera: ill-conditioned geometry (condition number {cond:.3g})",
            block.ids,
        )
    cov = np.linalg.inv(info)
    fit = camera_fit_from_residuals(
        block.ids, res, sigma_px=sigma, param_names=block.names, covariance=cov
    )
    sig_f = fit.sigma_of("f")
    if sig_f is not None and sig_f > options.max_relative_sigma_f * cam.focal_px:
        raise DegenerateSurvey(
            f"{block.side} camera: ill-conditioned geometry, focal length "
            f"{cam.focal_px:.0f} px is known only to +/- {sig_f:.0f} px",
            block.ids,
        )
    return fit


def _check_in_front(block: _Block, survey: Survey) -> None:
    """Every marker the camera is said to see, outliers included, must lie in front of it."""
    ids, xyz, _ = survey.arrays(block.side)
    behind = [pid for pid, z in zip(ids, depth_m(block.cam0, xyz), strict=True) if z <= 0]
    if behind:
        raise InputError(f"points behind the {block.side} camera", behind)


def calibrate_resection(
    survey: Survey, options: ResectionOptions | None = None, validate: bool = True
) -> StereoCalibration:
    """Both cameras in GCS from a survey; outliers are dropped and named."""
    options = options or ResectionOptions()
    if validate:
        validate_survey(survey, _MIN_POINTS)
    dropped: dict[Side, set[str]] = {s: set() for s in SIDES}
    blocks = [_make_block(survey, s, options, dropped[s]) for s in SIDES]
    # The false-alarm budget covers the whole survey, both cameras.
    n_points = sum(len(b.ids) for b in blocks)
    k_sigma = {
        b.side: outlier_limit_sigma(n_points, 2 * len(b.ids), options.outlier_false_alarm)
        for b in blocks
    }
    for _ in range(options.max_outlier_rounds):
        deltas = _solve(blocks, options, robust=True)
        new = False
        for b, d in zip(blocks, deltas, strict=True):
            cam = perturbed(b.cam0, b.names, d)
            norms = np.linalg.norm(project(cam, b.xyz) - b.uv, axis=1)
            sigma_rob = 1.4826 * float(np.median(np.abs(project(cam, b.xyz) - b.uv)))
            limit = max(k_sigma[b.side] * sigma_rob, options.outlier_floor_px)
            bad = {pid for pid, e in zip(b.ids, norms, strict=True) if e > limit}
            if bad - dropped[b.side]:
                dropped[b.side] |= bad
                new = True
        if not new:
            break
        for side in SIDES:
            n_seen = len(survey.seen(side))
            if len(dropped[side]) > options.max_outlier_fraction * n_seen:
                raise DegenerateSurvey(
                    f"{side} camera: {len(dropped[side])} of {n_seen} markers disagree with "
                    "any one camera model; the survey is inconsistent (wrong ids or xyz?)",
                    dropped[side],
                )
        blocks = [_make_block(survey, s, options, dropped[s]) for s in SIDES]
    deltas = _solve(blocks, options, robust=False)
    fits: dict[str, CameraFit] = {}
    for b, d in zip(blocks, deltas, strict=True):
        b.cam0 = perturbed(b.cam0, b.names, d)
        _check_in_front(b, survey)
        fits[b.side] = _fit_block(b, options)
    outliers = tuple(sorted(dropped["left"] | dropped["right"]))
    return StereoCalibration(
        image_size=survey.image_size,
        left=blocks[0].cam0,
        right=blocks[1].cam0,
        frame="gcs",
        method="resection",
        fits=fits,
        outliers=outliers,
        extras={"outliers_by_side": {s: sorted(dropped[s]) for s in SIDES}},
    )
