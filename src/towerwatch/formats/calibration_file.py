"""The calibration file (`towerwatch.calibration/1`, CONTRACTS.md) <-> StereoCalibration.

Only `format`, `image_size` and each camera's K, dist, R, t are required; diagnostics
(residuals, covariance, regulation trace, outliers, method) are written and read back when
present.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np

from towerwatch.formats.values import parse_camera_matrix, parse_matrix, parse_vector
from towerwatch.geometry.calibration import CameraFit, RegulationStep, StereoCalibration
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.errors import InputError

CALIBRATION_FORMAT = "towerwatch.calibration/1"
# Optional: {"left": path, "right": path}, the images the survey's pixels were found in,
# relative to the calibration file (monitoring.landing turns an import onto the landing).
SURVEY_FRAMES_KEY = "survey_frames"


def _camera_to_dict(cam: Camera, fit: CameraFit | None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "K": cam.K.tolist(),
        "dist": cam.dist.tolist(),
        "R": cam.R.tolist(),
        "t": cam.t.tolist(),
        "center_gcs": cam.center_gcs.tolist(),
    }
    if fit is not None:
        out["rms_px"] = fit.rms_px
        out["sigma_px"] = fit.sigma_px
        out["residuals_px"] = {k: list(v) for k, v in fit.residuals_px.items()}
        if fit.covariance is not None:
            out["covariance"] = {
                "params": list(fit.param_names),
                "matrix": fit.covariance.tolist(),
            }
    return out


def calibration_to_dict(cal: StereoCalibration) -> dict[str, Any]:
    """The calibration document of a StereoCalibration."""
    return {
        "format": CALIBRATION_FORMAT,
        "image_size": list(cal.image_size),
        "frame": cal.frame,
        "method": cal.method,
        "created": datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z"),
        "baseline_m": cal.baseline_m,
        "outliers": list(cal.outliers),
        "left": _camera_to_dict(cal.left, cal.fits.get("left")),
        "right": _camera_to_dict(cal.right, cal.fits.get("right")),
        "regulation": [
            {"iteration": s.iteration, "k": s.k, "fl_px": s.fl_px, "fr_px": s.fr_px}
            for s in cal.regulation
        ],
        "extras": cal.extras,
    }


def _camera_from_dict(d: Any, side: str) -> tuple[Camera, CameraFit | None]:
    if not isinstance(d, dict):
        raise InputError(f"calibration.{side}: expected an object with K, dist, R, t")
    for key in ("K", "dist", "R", "t"):
        if key not in d:
            raise InputError(f"calibration.{side}: missing {key!r}")
    K = parse_camera_matrix(d["K"], f"calibration.{side}.K")
    dist_raw = d["dist"]
    if not isinstance(dist_raw, list) or not 4 <= len(dist_raw) <= 5:
        raise InputError(f"calibration.{side}.dist: expected 4 or 5 coefficients")
    dist = np.asarray(parse_vector(dist_raw, len(dist_raw), f"calibration.{side}.dist"))
    R = parse_matrix(d["R"], (3, 3), f"calibration.{side}.R")
    t = np.asarray(parse_vector(d["t"], 3, f"calibration.{side}.t"))
    try:
        cam = Camera(K, dist, R, t)
    except InputError as exc:
        raise InputError(f"calibration.{side}: {exc}") from None
    try:
        fit = _fit_from_dict(d)
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise InputError(f"calibration.{side}: malformed fit diagnostics ({exc})") from None
    return cam, fit


def _fit_from_dict(d: dict[str, Any]) -> CameraFit | None:
    if "rms_px" not in d:
        return None
    cov = d.get("covariance")
    return CameraFit(
        rms_px=float(d["rms_px"]),
        residuals_px={k: (float(v[0]), float(v[1])) for k, v in d.get("residuals_px", {}).items()},
        sigma_px=None if d.get("sigma_px") is None else float(d["sigma_px"]),
        param_names=tuple(cov["params"]) if cov else (),
        covariance=np.asarray(cov["matrix"], dtype=np.float64) if cov else None,
    )


def calibration_from_dict(d: Any) -> StereoCalibration:
    """Parse a calibration document; InputError names the field at fault."""
    if not isinstance(d, dict):
        raise InputError("calibration: expected a JSON object")
    if d.get("format") != CALIBRATION_FORMAT:
        raise InputError(
            f"calibration: format is {d.get('format')!r}, expected {CALIBRATION_FORMAT!r}"
        )
    size = parse_vector(d.get("image_size"), 2, "calibration.image_size")
    assert size is not None
    left, fit_l = _camera_from_dict(d.get("left"), "left")
    right, fit_r = _camera_from_dict(d.get("right"), "right")
    fits = {k: v for k, v in (("left", fit_l), ("right", fit_r)) if v is not None}
    frame = d.get("frame", "gcs")
    if frame not in ("gcs", "wcs"):
        raise InputError(f"calibration.frame must be 'gcs' or 'wcs', got {frame!r}")
    try:
        reg = tuple(
            RegulationStep(int(s["iteration"]), float(s["k"]), float(s["fl_px"]), float(s["fr_px"]))
            for s in d.get("regulation", [])
        )
        outliers = tuple(str(i) for i in d.get("outliers", []))
        extras = dict(d.get("extras", {}))
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise InputError(f"calibration: malformed regulation, outliers or extras ({exc})") from None
    return StereoCalibration(
        image_size=(int(size[0]), int(size[1])),
        left=left,
        right=right,
        frame=frame,
        method=str(d.get("method", "manual")),
        fits=fits,
        outliers=outliers,
        regulation=reg,
        extras=extras,
    )
