"""Checkerboard (Zhang) stereo calibration: the paper's baseline and the lab intrinsics route.

Each view is one board pose seen by both cameras: object points (N, 3) in the board frame
(metres, z = 0 on the board), their pixels in the left and right image (N, 2). Each camera is
calibrated alone (`cv2.calibrateCamera`), then the pair is tied together by `cv2.stereoCalibrate`
with those intrinsics fixed. There is no GCS here: the result is in WCS, the left camera's frame
(left R = I, t = 0; right x_cam = R @ X_wcs + t). Distortion is radial `k1, k2` (k3 and the
tangential terms are held at zero: a zoomed dome's narrow field cannot separate them from the
principal point), or none with `fix_distortion=True`.

Views whose reprojection RMS is far above the others (a detection gone wrong, the board moved
between the two exposures) are dropped one at a time, worst first, and named in `outliers`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from towerwatch.geometry.calibration import CameraFit, StereoCalibration
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.errors import DegenerateSurvey, InputError

Array = NDArray[np.float64]

MIN_VIEWS = 3
MIN_CORNERS = 4
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
_RADIAL_ONLY = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
_NO_DISTORTION = _RADIAL_ONLY | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
_MIN_TILT_SPREAD_DEG = 5.0


@dataclass(frozen=True)
class _View:
    """One board view as OpenCV wants it: float32 (N, 1, 3) and (N, 1, 2) arrays."""

    name: str
    obj: NDArray[np.float32]
    uv_left: NDArray[np.float32]
    uv_right: NDArray[np.float32]


@dataclass(frozen=True)
class _Fit:
    """Both cameras, the board poses in WCS and the per-view RMS of one estimation round."""

    left: Camera
    right: Camera
    R_wcs_from_board: list[Array]
    t_wcs_from_board: list[Array]
    opencv_stereo_rms_px: float
    mono_rms_px: dict[str, float]
    intrinsics_sigma: dict[str, dict[str, float]]
    refined_jointly: bool


def view_rms_limit_px(view_rms_px: ArrayLike, ratio: float = 3.0, floor_px: float = 0.5) -> float:
    """Robust outlier limit on per-view RMS (pixels): `ratio` x the median, at least `floor_px`.

    >>> view_rms_limit_px([0.25, 0.5, 0.5, 9.0])
    1.5
    >>> view_rms_limit_px([0.01, 0.02, 0.01])
    0.5
    """
    values = np.asarray(view_rms_px, dtype=np.float64)
    return float(max(floor_px, ratio * float(np.median(values))))


def _as_view(name: str, obj: ArrayLike, uv_l: ArrayLike, uv_r: ArrayLike) -> _View:
    """Validate one view's arrays and convert them to OpenCV's float32 layout."""
    o = np.asarray(obj, dtype=np.float64)
    pl = np.asarray(uv_l, dtype=np.float64)
    pr = np.asarray(uv_r, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise InputError(f"board view {name}: object points must be (N, 3), got {o.shape}", [name])
    n = o.shape[0]
    for side, p in (("left", pl), ("right", pr)):
        if p.ndim != 2 or p.shape[1] != 2:
            raise InputError(
                f"board view {name}: {side} pixels must be (N, 2), got {p.shape}", [name]
            )
        if p.shape[0] != n:
            raise InputError(
                f"board view {name}: {n} object points but {p.shape[0]} {side} pixels", [name]
            )
    if n < MIN_CORNERS:
        raise InputError(f"board view {name}: {n} corners, need at least {MIN_CORNERS}", [name])
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(pl)) and np.all(np.isfinite(pr))):
        raise InputError(f"board view {name}: NaN or infinite coordinates", [name])
    if np.any(o[:, 2] != 0.0):
        raise InputError(
            f"board view {name}: object points must lie on the board plane z = 0", [name]
        )
    return _View(
        name,
        o.astype(np.float32).reshape(-1, 1, 3),
        pl.astype(np.float32).reshape(-1, 1, 2),
        pr.astype(np.float32).reshape(-1, 1, 2),
    )


def _views(
    object_points: Sequence[ArrayLike],
    uv_left: Sequence[ArrayLike],
    uv_right: Sequence[ArrayLike],
    names: Sequence[str] | None,
) -> list[_View]:
    """All views, validated; InputError on mismatched counts or duplicate names."""
    n = len(object_points)
    if len(uv_left) != n or len(uv_right) != n:
        raise InputError(
            f"board views: {n} object point sets, {len(uv_left)} left and "
            f"{len(uv_right)} right pixel sets; they must match"
        )
    view_names = [f"view{i:02d}" for i in range(n)] if names is None else [str(s) for s in names]
    if len(view_names) != n:
        raise InputError(f"board views: {n} views but {len(view_names)} names")
    duplicates = {s for s in view_names if view_names.count(s) > 1}
    if duplicates:
        raise InputError("board views: duplicate view names", duplicates)
    return [
        _as_view(s, o, pl, pr)
        for s, o, pl, pr in zip(view_names, object_points, uv_left, uv_right, strict=True)
    ]


def _finite_camera(K: Array, dist: Array, R: Array, t: Array, side: str) -> Camera:
    """A Camera from OpenCV outputs; DegenerateSurvey when they are not a usable camera."""
    d = np.zeros(5)
    flat = np.asarray(dist, dtype=np.float64).ravel()[:5]
    d[: flat.size] = flat
    try:
        return Camera(np.asarray(K, dtype=np.float64), d, R, np.asarray(t, dtype=np.float64))
    except InputError as exc:
        raise DegenerateSurvey(
            f"checkerboard calibration gave no usable {side} camera: {exc}"
        ) from None


def _mono(
    views: list[_View], side: str, image_size: tuple[int, int], flags: int
) -> tuple[Array, Array, float, dict[str, float], list[Array]]:
    """(K, dist, OpenCV RMS, intrinsic 1-sigmas, board normals in the camera) of one camera."""
    obj = [v.obj for v in views]
    uv = [v.uv_left if side == "left" else v.uv_right for v in views]
    try:
        rms, K, dist, rvecs, _tvecs, std_in, _std_ex, _per_view = cv2.calibrateCameraExtended(
            obj, uv, image_size, np.zeros((3, 3)), np.zeros(5), flags=flags, criteria=_CRITERIA
        )
    except cv2.error as exc:
        raise DegenerateSurvey(
            f"{side} camera: OpenCV calibration failed: {exc.err}", [v.name for v in views]
        ) from None
    s = np.asarray(std_in, dtype=np.float64).ravel()
    sigma = {k: float(s[i]) for i, k in enumerate(("fx", "fy", "cx", "cy", "k1", "k2"))}
    normals = [np.asarray(cv2.Rodrigues(r)[0], dtype=np.float64)[:, 2] for r in rvecs]
    return (
        np.asarray(K, dtype=np.float64),
        np.asarray(dist, dtype=np.float64),
        float(rms),
        sigma,
        normals,
    )


def _check_tilts(normals: list[Array], names: list[str]) -> None:
    """DegenerateSurvey when every board is (nearly) parallel: Zhang's method then has no focal."""
    spread = max(
        float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))
        for a in normals
        for b in normals
    )
    if spread < _MIN_TILT_SPREAD_DEG:
        raise DegenerateSurvey(
            f"board views are all parallel (largest angle between boards {spread:.1f} deg, "
            f"need {_MIN_TILT_SPREAD_DEG:.0f}): tilt the board between views",
            names,
        )


def _stereo(
    views: list[_View],
    image_size: tuple[int, int],
    intrinsics: tuple[Array, Array, Array, Array],
    R_T: tuple[Array, Array],
    flags: int,
) -> tuple[float, Camera, Camera, list[Array], list[Array]]:
    """One cv2.stereoCalibrateExtended run: (RMS, left, right, board R and t in WCS)."""
    names = [v.name for v in views]
    try:
        out = cv2.stereoCalibrateExtended(
            [v.obj for v in views],
            [v.uv_left for v in views],
            [v.uv_right for v in views],
            *intrinsics,
            image_size,
            *R_T,
            flags=flags,
            criteria=_CRITERIA,
        )
    except cv2.error as exc:
        raise DegenerateSurvey(f"OpenCV stereo calibration failed: {exc.err}", names) from None
    rms, K1, d1, K2, d2, R, T, _E, _F, rvecs, tvecs, _per_view = out
    left = _finite_camera(
        np.asarray(K1, dtype=np.float64),
        np.asarray(d1, dtype=np.float64),
        np.eye(3),
        np.zeros(3),
        "left",
    )
    right = _finite_camera(
        np.asarray(K2, dtype=np.float64),
        np.asarray(d2, dtype=np.float64),
        _nearest_rotation(np.asarray(R, dtype=np.float64)),
        np.asarray(T, dtype=np.float64).ravel(),
        "right",
    )
    R_boards = [np.asarray(cv2.Rodrigues(r)[0], dtype=np.float64) for r in rvecs]
    t_boards = [np.asarray(t, dtype=np.float64).ravel() for t in tvecs]
    return float(rms), left, right, R_boards, t_boards


def _fit(views: list[_View], image_size: tuple[int, int], flags: int) -> _Fit:
    """One estimation round: each camera alone, the pair with those intrinsics fixed, then all
    parameters refined together (kept only when that lowers the RMS)."""
    names = [v.name for v in views]
    K1, d1, rms1, sig1, normals = _mono(views, "left", image_size, flags)
    K2, d2, rms2, sig2, _ = _mono(views, "right", image_size, flags)
    _check_tilts(normals, names)
    fixed = _stereo(
        views, image_size, (K1, d1, K2, d2), (np.eye(3), np.zeros((3, 1))), cv2.CALIB_FIX_INTRINSIC
    )
    rms, left, right, R_boards, t_boards = fixed
    refined = False
    try:
        joint = _stereo(
            views,
            image_size,
            (left.K, left.dist, right.K, right.dist),
            (right.R, right.t.reshape(3, 1)),
            flags | cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_USE_EXTRINSIC_GUESS,
        )
    except DegenerateSurvey:
        joint = None  # the joint problem diverged; the fixed-intrinsics answer stands
    if joint is not None and joint[0] <= rms:
        rms, left, right, R_boards, t_boards = joint
        refined = True
    return _Fit(
        left=left,
        right=right,
        R_wcs_from_board=R_boards,
        t_wcs_from_board=t_boards,
        opencv_stereo_rms_px=rms,
        mono_rms_px={"left": rms1, "right": rms2},
        intrinsics_sigma={"left": sig1, "right": sig2},
        refined_jointly=refined,
    )


def _nearest_rotation(R: Array) -> Array:
    """The proper rotation nearest to R (SVD), removing float noise from OpenCV's output."""
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0:
        U[:, -1] *= -1
        out = U @ Vt
    return np.asarray(out, dtype=np.float64)


def _residuals(fit: _Fit, views: list[_View]) -> dict[str, tuple[Array, Array]]:
    """Per view, (left, right) residuals (N, 2) = projected - observed, pixels, stereo model."""
    out = {}
    for v, R_b, t_b in zip(views, fit.R_wcs_from_board, fit.t_wcs_from_board, strict=True):
        X_wcs = v.obj.reshape(-1, 3).astype(np.float64) @ R_b.T + t_b
        res = []
        for cam, uv in ((fit.left, v.uv_left), (fit.right, v.uv_right)):
            proj, _ = cv2.projectPoints(
                X_wcs.reshape(-1, 1, 3), cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist
            )
            res.append(
                np.asarray(proj, dtype=np.float64).reshape(-1, 2)
                - uv.reshape(-1, 2).astype(np.float64)
            )
        out[v.name] = (res[0], res[1])
    return out


def _rms(res: Array) -> float:
    """Root mean square of residual vectors (N, 2), pixels."""
    return float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


def calibrate_boards(
    object_points: Sequence[ArrayLike],
    uv_left: Sequence[ArrayLike],
    uv_right: Sequence[ArrayLike],
    image_size: tuple[int, int],
    *,
    names: Sequence[str] | None = None,
    fix_distortion: bool = False,
    outlier_ratio: float = 3.0,
    outlier_floor_px: float = 0.5,
    max_focal_sigma_ratio: float | None = 0.02,
) -> StereoCalibration:
    """Stereo calibration from board views (board-frame metres, pixels) in WCS = left camera frame.

    `image_size` is (width, height) in pixels. A view is rejected when its RMS in either camera
    exceeds `view_rms_limit_px(outlier_ratio, outlier_floor_px)` of all views' RMS; the rejected
    names are the result's `outliers`. InputError on malformed input, DegenerateSurvey when
    fewer than 3 views remain, the boards are all parallel, or a focal length's 1-sigma exceeds
    `max_focal_sigma_ratio` of it (a board small and far, as in the paper; None disables that).
    """
    try:
        size = (int(image_size[0]), int(image_size[1]))
        valid = len(image_size) == 2 and min(size) > 0
    except (TypeError, ValueError, IndexError):
        valid = False
    if not valid:
        raise InputError(f"image_size must be (width, height) > 0, got {image_size!r}")
    views = _views(object_points, uv_left, uv_right, names)
    if len(views) < MIN_VIEWS:
        raise DegenerateSurvey(
            f"checkerboard calibration needs at least {MIN_VIEWS} board views, got {len(views)}",
            [v.name for v in views],
        )
    flags = _NO_DISTORTION if fix_distortion else _RADIAL_ONLY
    rejected: dict[str, float] = {}
    while True:
        fit = _fit(views, size, flags)
        residuals = _residuals(fit, views)
        view_rms = {s: (_rms(rl), _rms(rr)) for s, (rl, rr) in residuals.items()}
        worst_of_view = {s: max(pair) for s, pair in view_rms.items()}
        limit = view_rms_limit_px(list(worst_of_view.values()), outlier_ratio, outlier_floor_px)
        worst = max(worst_of_view, key=lambda s: worst_of_view[s])
        if worst_of_view[worst] <= limit:
            break
        rejected[worst] = worst_of_view[worst]
        views = [v for v in views if v.name != worst]
        if len(views) < MIN_VIEWS:
            raise DegenerateSurvey(
                f"after rejecting outlier board views only {len(views)} remain, need {MIN_VIEWS}",
                rejected,
            )
    if max_focal_sigma_ratio is not None:
        _check_focal_sigma(fit, [v.name for v in views], max_focal_sigma_ratio)
    return _result(fit, views, residuals, view_rms, limit, rejected, size)


def _check_focal_sigma(fit: _Fit, names: list[str], max_ratio: float) -> None:
    """DegenerateSurvey when the views leave a focal length uncertain beyond `max_ratio`."""
    for side, cam in (("left", fit.left), ("right", fit.right)):
        sigma = fit.intrinsics_sigma[side]
        ratio = max(sigma["fx"] / cam.K[0, 0], sigma["fy"] / cam.K[1, 1])
        if not ratio <= max_ratio:
            raise DegenerateSurvey(
                f"board views do not determine the {side} focal length: its 1-sigma is "
                f"{ratio:.1%} of f (limit {max_ratio:.1%}); the board is too small or too far "
                f"in the image, bring it closer and tilt it more",
                names,
            )


def _result(
    fit: _Fit,
    views: list[_View],
    residuals: dict[str, tuple[Array, Array]],
    view_rms: dict[str, tuple[float, float]],
    limit_px: float,
    rejected: dict[str, float],
    size: tuple[int, int],
) -> StereoCalibration:
    """Assemble the StereoCalibration with per-camera fits and the board diagnostics."""
    fits = {}
    for k, side in enumerate(("left", "right")):
        ids = [f"{v.name}:{i}" for v in views for i in range(v.obj.shape[0])]
        res = np.vstack([residuals[v.name][k] for v in views])
        per_point = {i: (float(r[0]), float(r[1])) for i, r in zip(ids, res, strict=True)}
        fits[side] = CameraFit(rms_px=_rms(res), residuals_px=per_point)
    all_res = np.vstack([np.vstack(pair) for pair in residuals.values()])
    extras: dict[str, Any] = {
        "stereo_rms_px": _rms(all_res),
        "opencv_stereo_rms_px": fit.opencv_stereo_rms_px,
        "mono_rms_px": fit.mono_rms_px,
        "views_used": [v.name for v in views],
        "views_rejected": list(rejected),
        "view_rms_px": {s: {"left": lr[0], "right": lr[1]} for s, lr in view_rms.items()},
        "rejected_view_rms_px": dict(rejected),
        "view_rms_limit_px": limit_px,
        "mono_intrinsics_sigma_px": fit.intrinsics_sigma,
        "intrinsics_refined_jointly": fit.refined_jointly,
        "board_poses_wcs": {
            v.name: {"R": R.tolist(), "t": t.tolist()}
            for v, R, t in zip(views, fit.R_wcs_from_board, fit.t_wcs_from_board, strict=True)
        },
    }
    return StereoCalibration(
        image_size=size,
        left=fit.left,
        right=fit.right,
        frame="wcs",
        method="checkerboard",
        fits=fits,
        outliers=tuple(rejected),
        extras=extras,
    )
