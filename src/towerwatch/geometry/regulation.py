"""Focal-length regulation (paper section 3.1, Fig. 6, Eq. 1-5).

The right image's points are scaled by a factor k (as resizing the image would: about the
top-left pixel corner) and the survey is calibrated again, until the calibrated focal lengths
of the two cameras agree to `tol_px`. k follows the paper's bracketing rule with amplifying
coefficient alpha = 1.5. The final right camera is folded back to original pixels
(K = S^-1 K_scaled), so the calibration file needs no k to be used.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import RegulationStep, StereoCalibration
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.survey import Survey

Array = NDArray[np.float64]


def scale_matrix(k: float) -> Array:
    """Pixel map of an image resized by k: u' = k (u + 0.5) - 0.5 (pixel centres at integers).

    >>> (scale_matrix(2.0) @ np.array([0.0, 0.0, 1.0])).tolist()
    [0.5, 0.5, 1.0]
    """
    c = 0.5 * (k - 1.0)
    return np.array([[k, 0.0, c], [0.0, k, c], [0.0, 0.0, 1.0]])


def scaled_right_survey(survey: Survey, k: float) -> Survey:
    """The survey with its right image resized by k: pixels, lab K and `right_scale`."""
    S = scale_matrix(k)
    pts = []
    for p in survey.points:
        uv = p.uv_right
        if uv is not None:
            q = S @ np.array([uv[0], uv[1], 1.0])
            uv = (float(q[0]), float(q[1]))
        pts.append(replace(p, uv_right=uv))
    intrinsics = survey.intrinsics
    if intrinsics and "right" in intrinsics:
        lab = intrinsics["right"]
        sig_f = None if lab.sigma_f_px is None else lab.sigma_f_px * k
        sig_c = None if lab.sigma_c_px is None else lab.sigma_c_px * k
        intrinsics = {
            **intrinsics,
            "right": replace(lab, K=S @ lab.K, sigma_f_px=sig_f, sigma_c_px=sig_c),
        }
    return replace(
        survey, points=tuple(pts), intrinsics=intrinsics, right_scale=survey.right_scale * k
    )


def camera_in_unscaled_pixels(cam: Camera, k: float) -> Camera:
    """The camera expressed in the original (unscaled) pixels of a k-scaled image."""
    return Camera(np.linalg.inv(scale_matrix(k)) @ cam.K, cam.dist, cam.R, cam.t)


def _mono_focals(cal: StereoCalibration) -> tuple[float, float]:
    mono = cal.extras.get("mono_focal_px")
    if mono:
        return float(mono["left"]), float(mono["right"])
    return cal.left.focal_px, cal.right.focal_px


def next_k(history: list[RegulationStep], alpha: float) -> float:
    """The paper's rule for k_{i+1} from the steps so far (Eq. 1-4).

    >>> round(next_k([RegulationStep(1, 1.0, 5184.2, 5088.2)], 1.5), 6)  # Eq. 1: k2 = fl1/fr1
    1.018867
    """
    last = history[-1]
    if len(history) == 1:
        return last.k * last.fl_px / last.fr_px
    ks = sorted({s.k for s in history})
    pos = ks.index(last.k)
    if last.fl_px > last.fr_px:  # the right image must grow
        if pos == len(ks) - 1:
            grown = alpha * (last.k - 1.0) + 1.0  # Eq. 2
            return grown if grown > last.k else last.k * last.fl_px / last.fr_px
        return 0.5 * (last.k + ks[pos + 1])  # Eq. 3
    if pos == 0:  # below every k tried: step proportionally (the paper assumes fl1 > fr1)
        return last.k * last.fl_px / last.fr_px
    return 0.5 * (last.k + ks[pos - 1])  # Eq. 4


def regulate_focal(
    calibrate: Callable[[Survey], StereoCalibration],
    survey: Survey,
    alpha: float = 1.5,
    tol_px: float = 1.0,
    max_iterations: int = 20,
) -> StereoCalibration:
    """Calibrate repeatedly with the right points scaled by k until |fl - fr| < tol_px."""
    history: list[RegulationStep] = []
    results: list[StereoCalibration] = []
    k = 1.0
    for i in range(1, max_iterations + 1):
        cal = calibrate(scaled_right_survey(survey, k) if k != 1.0 else survey)
        fl, fr = _mono_focals(cal)
        history.append(RegulationStep(i, k, fl, fr))
        results.append(cal)
        if abs(fl - fr) < tol_px:
            break
        k = next_k(history, alpha)
    best = min(range(len(history)), key=lambda j: abs(history[j].epsilon_px))
    cal, k = results[best], history[best].k
    fit_r = cal.fits.get("right")
    fits = dict(cal.fits)
    if fit_r is not None:
        cov = fit_r.covariance
        if cov is not None:  # f, cx, cy shrink by 1/k with the pixels; pose terms do not
            J = np.diag([1.0 / k if n in ("f", "cx", "cy") else 1.0 for n in fit_r.param_names])
            cov = J @ cov @ J.T
        fits["right"] = replace(
            fit_r,
            rms_px=fit_r.rms_px / k,
            residuals_px={p: (u / k, v / k) for p, (u, v) in fit_r.residuals_px.items()},
            sigma_px=None if fit_r.sigma_px is None else fit_r.sigma_px / k,
            covariance=cov,
        )
    extras = dict(cal.extras)
    extras["regulation"] = {
        "k": k,
        "converged": abs(history[best].epsilon_px) < tol_px,
        "alpha": alpha,
        "tol_px": tol_px,
    }
    return replace(
        cal,
        right=camera_in_unscaled_pixels(cal.right, k),
        fits=fits,
        regulation=tuple(history),
        extras=extras,
    )
