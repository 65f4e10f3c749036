"""Moving a survey calibration onto the tie points of a reference pair.

A pole survey pins each camera well near its markers, which stand near the ground, and less
well across the lines away from them: there the calibrated epipolar curves can be several
pixels off (docs/benchmarks.md, "epipolar offset across the lines"). Tie points of a clear
reference pair (`vision.tiepoints`) say where the curves must run, everywhere in the frame
and at every depth. They observe only the relative orientation (five directions of the two
cameras' parameters); the survey holds the rest.

So this is a maximum a posteriori update: each camera's parameters start at the survey
estimate, with the survey's covariance as their prior, and move to fit the tie points'
epipolar constraint (each right pixel's distance from its epipolar line). Through the
covariance, a correction the tie points ask for moves the correlated parameters with it, as
the markers would. Gross tie points are down-weighted (Huber, iteratively re-weighted) and
then dropped.

A PTZ dome recalled to its preset lands a little off the pose it was surveyed at
(`pointing_sigma_deg`, the dome's repeatability): that rotation about the optical centre, in
the two axes that move the view across the epipolar lines, is added to each camera's prior,
so the tie points can take it out. A change the prior still
makes improbable is refused, not applied: the cameras have moved since the survey, or the
tie points are wrong. The caller keeps the survey calibration
then and says why.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.stats import chi2

from towerwatch.geometry.calibration import StereoCalibration, perturbed
from towerwatch.geometry.camera import Camera, normalized_from_pixels
from towerwatch.geometry.survey import SIDES

Array = NDArray[np.float64]

# The relative orientation of two calibrated cameras has five degrees of freedom (the
# essential matrix): the most the tie points can move the pair along.
OBSERVED_DOF = 5
EXTRAS_KEY = "relative_orientation"
_START_SIGMA_PX = 0.25  # the first round's tie-point sigma when it is estimated


@dataclass(frozen=True)
class RelativeOrientationParams:
    """Tunables of the update."""

    # 1-sigma of a tie point across its epipolar line; None: estimated from the tie points'
    # scatter about the fit (robustly), no lower than sigma_floor_px.
    sigma_px: float | None = None
    sigma_floor_px: float = 0.05
    huber_sigma: float = 2.0  # residuals beyond this many sigma weigh less
    inlier_sigma: float = 4.0  # and beyond this many after the fit are dropped
    min_inliers: int = 40
    irls_rounds: int = 4
    max_prior_p: float = 1e-6  # refuse a change less probable than this under the prior
    # 1-sigma of a preset recall's pointing, per axis (DS-2DE4220IW-D: +/- 0.1 deg preset
    # accuracy, taken as 2 sigma); 0 when the reference frames were grabbed without moving.
    pointing_sigma_deg: float = 0.05

    def __post_init__(self) -> None:
        if not (self.sigma_px is None or self.sigma_px > 0) or self.sigma_floor_px <= 0:
            raise ValueError("sigma_px and sigma_floor_px must be positive")
        if not 0 < self.huber_sigma <= self.inlier_sigma:
            raise ValueError("need 0 < huber_sigma <= inlier_sigma")
        if self.pointing_sigma_deg < 0:
            raise ValueError("pointing_sigma_deg must be >= 0")
        if self.min_inliers < 10 or self.irls_rounds < 1 or not 0 < self.max_prior_p < 1:
            raise ValueError("need min_inliers >= 10, irls_rounds >= 1, 0 < max_prior_p < 1")


@dataclass(frozen=True)
class RelativeOrientation:
    """The outcome: `calibration` is the updated one when accepted, the input's otherwise."""

    calibration: StereoCalibration
    accepted: bool
    reason: str
    tie_points: int
    inliers: int
    rms_before_px: float  # the inliers' epipolar distance (px), survey calibration
    rms_after_px: float  # and after the update
    prior_chi2: float  # Mahalanobis^2 of the change under the survey covariance
    prior_p: float  # its probability of being exceeded, OBSERVED_DOF degrees of freedom
    max_before_px: float  # the inliers' largest epipolar distance, survey calibration
    sigma_px: float  # the tie points' sigma the update weighed them with

    def summary(self) -> dict[str, Any]:
        """What a calibration's extras and /status record of it (JSON-ready)."""
        out = {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.name != "calibration"
        }
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in out.items()
        }


def _skew(t: Array) -> Array:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def epipolar_distance_px(left: Camera, right: Camera, uv_left: Array, uv_right: Array) -> Array:
    """Signed distance (n,) of each right pixel from the epipolar line of its left pixel, in
    right-image pixels (undistorted; normalized units times the right focal length): how
    far across its search curve the epipolar matcher would have to look."""
    xl = np.column_stack([normalized_from_pixels(left, uv_left), np.ones(len(uv_left))])
    xr = np.column_stack([normalized_from_pixels(right, uv_right), np.ones(len(uv_right))])
    R = right.R @ left.R.T
    E = _skew(right.t - R @ left.t) @ R
    lines = xl @ E.T  # the epipolar line of each left point, in the right camera
    num = np.sum(xr * lines, axis=1)
    den = np.hypot(lines[:, 0], lines[:, 1])
    d: Array = num / np.maximum(den, 1e-300) * right.focal_px
    return d


def _pointing_covariance(
    cam: Camera, other: Camera, names: tuple[str, ...], sigma_rad: float
) -> Array:
    """Covariance, in the parameters `names`, of a rotation about the camera's centre with
    sigma_rad per axis across the epipolar lines: w moves by the rotation and t by w x t, so
    the centre stays. The axis that turns the view along the baseline is left out: the tie
    points cannot see it, and would only fit their noise with it (range would suffer)."""
    z = np.array([0.0, 0.0, 1.0])
    baseline_cam = cam.R @ (other.center_gcs - cam.center_gcs)
    along = np.cross(z, baseline_cam)
    along /= max(float(np.linalg.norm(along)), 1e-12)
    P = np.eye(3) - np.outer(along, along)
    J = np.zeros((len(names), 3))
    for k, axis in enumerate("xyz"):
        if f"w{axis}" in names:
            J[names.index(f"w{axis}")] = P[k]
    dt_dw = -_skew(cam.t) @ P  # d(w x t)/dw, w restricted to the plane
    for k, axis in enumerate("xyz"):
        if f"t{axis}" in names:
            J[names.index(f"t{axis}")] = dt_dw[k]
    cov: Array = sigma_rad**2 * (J @ J.T)
    return cov


class _Prior:
    """Both cameras' survey parameters: names, whitening of their covariance (plus the
    preset recall's pointing)."""

    def __init__(self, cal: StereoCalibration, pointing_sigma_deg: float) -> None:
        self.names: dict[str, tuple[str, ...]] = {}
        blocks: list[Array] = []
        for side in SIDES:
            fit = cal.fits.get(side)
            if fit is None or fit.covariance is None or not fit.param_names:
                raise ValueError(f"the {side} camera has no survey covariance to weigh against")
            names = tuple(fit.param_names)
            cov = np.asarray(fit.covariance, dtype=np.float64)
            other = cal.right if side == "left" else cal.left
            cov = cov + _pointing_covariance(
                cal.camera(side), other, names, math.radians(pointing_sigma_deg)
            )
            # A whisker of jitter keeps a rank-deficient covariance invertible.
            cov = cov + np.eye(len(cov)) * 1e-12 * max(float(np.max(np.diag(cov))), 1e-30)
            L = np.linalg.cholesky(cov)
            self.names[side] = names
            blocks.append(np.linalg.inv(L))
        n = sum(len(b) for b in blocks)
        self.whiten = np.zeros((n, n))
        i = 0
        for b in blocks:
            self.whiten[i : i + len(b), i : i + len(b)] = b
            i += len(b)
        self.split = len(self.names["left"])

    def cameras(self, cal: StereoCalibration, x: Array) -> tuple[Camera, Camera]:
        return (
            perturbed(cal.left, self.names["left"], x[: self.split]),
            perturbed(cal.right, self.names["right"], x[self.split :]),
        )


def refine_relative_orientation(
    cal: StereoCalibration,
    uv_left: Array,
    uv_right: Array,
    params: RelativeOrientationParams | None = None,
) -> RelativeOrientation:
    """The calibration moved onto the tie points (raw pixels, (n, 2) each), or the input with
    the reason it was kept. ValueError for arrays of the wrong shape."""
    p = params if params is not None else RelativeOrientationParams()
    uv_left = np.asarray(uv_left, dtype=np.float64)
    uv_right = np.asarray(uv_right, dtype=np.float64)
    if uv_left.ndim != 2 or uv_left.shape[1:] != (2,) or uv_left.shape != uv_right.shape:
        raise ValueError(
            f"tie points must be two (n, 2) arrays, got {uv_left.shape}, {uv_right.shape}"
        )
    n = len(uv_left)
    before = epipolar_distance_px(cal.left, cal.right, uv_left, uv_right) if n else np.zeros(0)

    def kept(reason: str, inl: NDArray[np.bool_] | None = None) -> RelativeOrientation:
        rms = (
            float(np.sqrt(np.mean(before[inl] ** 2))) if inl is not None and inl.any() else math.nan
        )
        return RelativeOrientation(
            cal,
            False,
            reason,
            n,
            0 if inl is None else int(inl.sum()),
            rms,
            rms,
            math.nan,
            math.nan,
            math.nan,
            math.nan,
        )

    if n < p.min_inliers:
        return kept(f"{n} tie points; at least {p.min_inliers} are needed")
    try:
        prior = _Prior(cal, p.pointing_sigma_deg)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return kept(str(exc))

    weights = np.ones(n)
    use = np.ones(n, dtype=bool)
    sigma = p.sigma_px if p.sigma_px is not None else _START_SIGMA_PX

    def fun(x: Array) -> Array:
        left, right = prior.cameras(cal, x)
        r = epipolar_distance_px(left, right, uv_left[use], uv_right[use]) / sigma
        return np.concatenate([r * np.sqrt(weights[use]), prior.whiten @ x])

    def fit(x0: Array) -> tuple[Array, Array]:
        x = least_squares(fun, x0, method="lm", x_scale="jac", max_nfev=400).x
        left, right = prior.cameras(cal, x)
        return x, epipolar_distance_px(left, right, uv_left, uv_right)

    x = np.zeros(len(prior.whiten))
    for _ in range(p.irls_rounds):
        x, after = fit(x)
        if p.sigma_px is None:  # robust scatter: the median absolute residual, as a sigma
            sigma = max(p.sigma_floor_px, 1.4826 * float(np.median(np.abs(after))))
        z = np.abs(after) / sigma
        weights = np.where(z <= p.huber_sigma, 1.0, p.huber_sigma / np.maximum(z, 1e-12))
    use = z <= p.inlier_sigma
    if int(use.sum()) < p.min_inliers:
        return kept(
            f"{int(use.sum())} of {n} tie points agree with any one relative orientation; "
            f"at least {p.min_inliers} are needed",
            use,
        )
    weights = np.ones(n)
    x, after = fit(x)
    left, right = prior.cameras(cal, x)
    use = np.abs(after) / sigma <= p.inlier_sigma
    chi2_prior = float(np.sum((prior.whiten @ x) ** 2))
    p_prior = float(chi2.sf(chi2_prior, OBSERVED_DOF))
    updated = dataclasses.replace(cal, left=left, right=right)
    out = RelativeOrientation(
        updated,
        True,
        "",
        n,
        int(use.sum()),
        float(np.sqrt(np.mean(before[use] ** 2))),
        float(np.sqrt(np.mean(after[use] ** 2))),
        chi2_prior,
        p_prior,
        float(np.max(np.abs(before[use]))),
        sigma,
    )
    if p_prior < p.max_prior_p:
        return dataclasses.replace(
            out,
            calibration=cal,
            accepted=False,
            reason=(
                f"the reference pair disagrees with the survey calibration (chi^2 "
                f"{chi2_prior:.1f} for {OBSERVED_DOF} degrees of freedom, p = {p_prior:.1e}): "
                "the cameras may have moved since the survey"
            ),
        )
    extras = {**cal.extras, EXTRAS_KEY: out.summary()}
    return dataclasses.replace(out, calibration=dataclasses.replace(updated, extras=extras))
