"""The paper's pole-plane calibration (section 2.2): Zhang's method on coplanar pole groups.

Vertical poles whose feet are collinear on the ground carry coplanar markers, so each such group
is one planar "view" for Zhang's method, as in the paper (6 planes of 4 poles x 4 markers; a pole
may sit in several planes). Every plane gets a local frame: `s` metres along its ground line,
`h` metres up (GCS z), and 0 off the plane, the object points OpenCV expects. Each camera is
calibrated alone (`cv2.calibrateCamera`), then `cv2.stereoCalibrate` ties the views into one
rigid pair. The result is in WCS (the left camera frame: left R = I, t = 0); the paper's
WCS -> GCS rotation lives in `geometry.gcs_align`.

Conditioning: all planes are vertical, so Zhang's constraints come only from their different
azimuths; parallel planes repeat the same constraints and edge-on planes collapse to a line in
the image. Planes are therefore chosen for a wide image footprint, diverse azimuths and pole
coverage, and at least two non-parallel planes among >= 3 are required.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import CameraFit, StereoCalibration
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import DegenerateSurvey
from towerwatch.geometry.survey import SIDES, Side, Survey, SurveyPoint, validate_survey

Array = NDArray[np.float64]

# Regulation (geometry.regulation) resizes the right image by k; the paper finds fl/fr < 1.2.
_MIN_PLANES = 3
_MIN_POLE_MARKERS = 2  # a pole needs vertical extent to anchor its plane's h axis


@dataclass(frozen=True)
class CalibrationPlane:
    """A vertical calibration plane: poles with collinear feet and a local (s, h) frame (GCS m)."""

    name: str
    poles: tuple[str, ...]
    ids: tuple[str, ...]  # markers seen in both images, pole by pole
    origin_gcs: tuple[float, float, float]  # s = 0 at the first pole's foot line, h = 0 at z = 0
    s_axis_gcs: tuple[float, float, float]  # unit horizontal direction along the line
    direction_deg: float  # azimuth of the s axis in [0, 180), from GCS +x towards +y
    footprint: float  # image area over a fronto-parallel plane's, worst camera (0 = edge-on)
    flatness_m: float  # largest distance of a marker from the plane

    def local_from_gcs(self, X_gcs: Array) -> Array:
        """Object points (N, 3) = (s, h, 0) in metres of GCS points (N, 3) on this plane.

        >>> p = CalibrationPlane("A-B", ("A", "B"), (), (0.0, 75.0, 0.0), (0.6, 0.8, 0.0), 53.1,
        ...                      1.0, 0.0)
        >>> p.local_from_gcs(np.array([[3.0, 79.0, 2.0]])).tolist()
        [[5.0, 2.0, 0.0]]
        """
        d = np.asarray(X_gcs, dtype=np.float64).reshape(-1, 3) - np.asarray(self.origin_gcs)
        s = d @ np.asarray(self.s_axis_gcs)
        return np.stack([s, d[:, 2], np.zeros_like(s)], axis=1)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready description (for calibration extras and reports)."""
        return {
            "name": self.name,
            "poles": list(self.poles),
            "ids": list(self.ids),
            "origin_gcs": list(self.origin_gcs),
            "s_axis_gcs": list(self.s_axis_gcs),
            "direction_deg": self.direction_deg,
            "footprint": self.footprint,
            "flatness_m": self.flatness_m,
        }


@dataclass(frozen=True)
class _Pole:
    name: str
    foot_xy: Array
    points: tuple[SurveyPoint, ...]


def _stereo_poles(survey: Survey, tol_m: float) -> list[_Pole]:
    """Poles with their markers seen in both images; pole-less markers are grouped by x, y."""
    groups: dict[str, list[SurveyPoint]] = {}
    for p in survey.points:
        if p.uv_left is None or p.uv_right is None:
            continue
        key = p.pole
        if key is None:  # a marker without a pole joins the first group standing at its x, y
            key = next(
                (
                    k
                    for k, g in groups.items()
                    if k.startswith("~") and math.dist(g[0].xyz_gcs[:2], p.xyz_gcs[:2]) <= tol_m
                ),
                f"~{p.id}",
            )
        groups.setdefault(key, []).append(p)
    poles = []
    for name, pts in groups.items():
        if len(pts) < _MIN_POLE_MARKERS:
            continue
        xy = np.array([q.xyz_gcs[:2] for q in pts], dtype=np.float64)
        poles.append(_Pole(name, xy.mean(axis=0), tuple(pts)))
    return sorted(poles, key=lambda q: q.name)


def _affine_footprint(obj: Array, uv: Array) -> float:
    """|det A| / |a_h|^2 of the affine fit uv = A (s, h) + b: cos of the plane's obliquity."""
    M = np.hstack([obj[:, :2], np.ones((len(obj), 1))])
    coef, *_ = np.linalg.lstsq(M, uv, rcond=None)
    A = coef[:2].T  # columns: d uv / d s, d uv / d h
    a_h = float(np.dot(A[:, 1], A[:, 1]))
    if a_h <= 0:
        return 0.0
    return float(abs(np.linalg.det(A)) / a_h)


def _make_plane(poles: Sequence[_Pole], tol_m: float) -> CalibrationPlane | None:
    """The plane through poles with collinear feet, or None when they are not coplanar."""
    feet = np.stack([q.foot_xy for q in poles])
    c = feet.mean(axis=0)
    _, _, vt = np.linalg.svd(feet - c)
    e = vt[0] if vt[0][1] > 1e-12 or (abs(vt[0][1]) <= 1e-12 and vt[0][0] > 0) else -vt[0]
    s_axis = np.array([e[0], e[1], 0.0])
    n_axis = np.array([-e[1], e[0], 0.0])
    pts = [p for q in poles for p in q.points]
    X = np.array([p.xyz_gcs for p in pts], dtype=np.float64)
    flat = float(np.max(np.abs((X[:, :2] - c) @ n_axis[:2])))
    if flat > tol_m:
        return None
    s_feet = (feet - c) @ e
    order = np.argsort(s_feet)
    poles = [poles[i] for i in order]
    pts = [p for q in poles for p in q.points]
    origin = np.array([*(c + s_feet[order[0]] * e), 0.0])
    plane = CalibrationPlane(
        name="-".join(q.name for q in poles),
        poles=tuple(q.name for q in poles),
        ids=tuple(p.id for p in pts),
        origin_gcs=(float(origin[0]), float(origin[1]), 0.0),
        s_axis_gcs=(float(s_axis[0]), float(s_axis[1]), 0.0),
        direction_deg=float(math.degrees(math.atan2(e[1], e[0])) % 180.0),
        footprint=0.0,
        flatness_m=flat,
    )
    obj = plane.local_from_gcs(np.array([p.xyz_gcs for p in pts]))
    footprint = min(
        _affine_footprint(obj, np.array([p.uv(side) for p in pts], dtype=np.float64))
        for side in SIDES
    )
    return replace(plane, footprint=footprint)


def _spread_subset(poles: list[_Pole], n: int) -> list[_Pole]:
    """n poles spread along the line: both ends, then farthest-point sampling along s."""
    if len(poles) <= n:
        return poles
    feet = np.stack([q.foot_xy for q in poles])
    _, _, vt = np.linalg.svd(feet - feet.mean(axis=0))
    s = (feet - feet.mean(axis=0)) @ vt[0]
    chosen = [int(np.argmin(s)), int(np.argmax(s))]
    while len(chosen) < n:
        gaps = [
            min(abs(s[i] - s[j]) for j in chosen) if i not in chosen else -1.0
            for i in range(len(poles))
        ]
        chosen.append(int(np.argmax(gaps)))
    return [poles[i] for i in sorted(chosen)]


def candidate_planes(
    survey: Survey, poles_per_plane: int = 4, tol_m: float = 0.1, min_footprint: float = 0.25
) -> tuple[list[CalibrationPlane], list[CalibrationPlane]]:
    """(usable, rejected) vertical planes of >= 2 poles with collinear feet (within tol_m)."""
    poles = _stereo_poles(survey, tol_m)
    lines: set[frozenset[int]] = set()
    for i in range(len(poles)):
        for j in range(i + 1, len(poles)):
            d = poles[j].foot_xy - poles[i].foot_xy
            length = float(np.linalg.norm(d))
            if length <= tol_m:
                continue
            n = np.array([-d[1], d[0]]) / length
            lines.add(
                frozenset(
                    k
                    for k, q in enumerate(poles)
                    if abs(float((q.foot_xy - poles[i].foot_xy) @ n)) <= tol_m
                )
            )
    maximal = [a for a in lines if not any(a < b for b in lines)]
    usable: list[CalibrationPlane] = []
    rejected: list[CalibrationPlane] = []
    for members in sorted(maximal, key=lambda m: sorted(poles[k].name for k in m)):
        chosen = _spread_subset([poles[k] for k in sorted(members)], poles_per_plane)
        plane = _make_plane(chosen, tol_m)
        if plane is None:
            continue
        (usable if plane.footprint >= min_footprint else rejected).append(plane)
    return usable, rejected


def _sin_between(a_deg: float, b_deg: float) -> float:
    return abs(math.sin(math.radians(a_deg - b_deg)))


def _obliquity_quality(plane: CalibrationPlane) -> float:
    """sin(2 theta) of the plane's tilt theta to the image plane: 0 fronto-parallel or edge-on.

    A fronto-parallel plane's homography is a similarity that says nothing about the focal
    length (it trades against distance); Zhang's constraints are strongest near 45 degrees.
    """
    theta = math.acos(min(1.0, max(0.0, plane.footprint)))
    return math.sin(2.0 * theta)


def _score(
    plane: CalibrationPlane, chosen: list[CalibrationPlane], covered: set[str], poles_per_plane: int
) -> tuple[float, str]:
    """Greedy preference: pole count first, then informative new azimuths, then coverage."""
    fill = min(len(plane.poles), poles_per_plane) / poles_per_plane
    novelty = min((_sin_between(plane.direction_deg, c.direction_deg) for c in chosen), default=1.0)
    cover = len(set(plane.poles) - covered) / len(plane.poles)
    return (3.0 * fill + _obliquity_quality(plane) * (1.0 + novelty) + cover, plane.name)


def group_planes(
    survey: Survey,
    max_planes: int = 6,
    poles_per_plane: int = 4,
    *,
    tol_m: float = 0.1,
    min_footprint: float = 0.25,
    min_angle_deg: float = 10.0,
) -> list[CalibrationPlane]:
    """Up to max_planes well-conditioned vertical calibration planes of a survey (GCS metres).

    Candidates are lines of pole feet (collinear within tol_m) of markers seen in both images;
    planes whose image footprint is thinner than min_footprint (about the sine of the angle
    between plane and line of sight) are rejected. The rest are taken greedily by pole count,
    then azimuth novelty weighted by obliquity, then new pole coverage. Raises DegenerateSurvey
    naming the poles when fewer than 3 planes, or only parallel ones, are usable.
    """
    usable, rejected = candidate_planes(survey, poles_per_plane, tol_m, min_footprint)
    chosen: list[CalibrationPlane] = []
    covered: set[str] = set()
    pool = list(usable)
    while pool and len(chosen) < max_planes:
        best = max(pool, key=lambda p: _score(p, chosen, covered, poles_per_plane))
        chosen.append(best)
        covered |= set(best.poles)
        pool.remove(best)
    names = ", ".join(q.name for q in _stereo_poles(survey, tol_m)) or "none"
    ids = [i for p in chosen for i in p.ids]
    if len(chosen) < _MIN_PLANES:
        thin = ", ".join(f"{p.name} (footprint {p.footprint:.2f})" for p in rejected)
        raise DegenerateSurvey(
            f"only {len(chosen)} usable calibration planes, at least {_MIN_PLANES} are needed: "
            f"poles seen in both images are {names}"
            + (f"; planes rejected as seen edge-on: {thin}" if thin else ""),
            ids,
        )
    dirs = [p.direction_deg for p in chosen]
    if max(_sin_between(a, b) for a in dirs for b in dirs) < math.sin(math.radians(min_angle_deg)):
        raise DegenerateSurvey(
            f"all usable calibration planes are parallel (within {min_angle_deg:g} deg), so "
            f"Zhang's method has no second orientation: poles {names}",
            ids,
        )
    return chosen


def _flags(has_dist: bool, square_pixels: bool, fix_principal_point: bool) -> int:
    flags = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
    flags |= cv2.CALIB_FIX_TANGENT_DIST if has_dist else cv2.CALIB_ZERO_TANGENT_DIST
    if square_pixels:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    return flags


@dataclass(frozen=True)
class _Views:
    obj: list[Array]  # per plane (N, 3) float64 object points
    uv: dict[Side, list[Array]]
    ids: list[list[str]]


def _views(survey: Survey, planes: Sequence[CalibrationPlane]) -> _Views:
    by_id = {p.id: p for p in survey.points}
    obj: list[Array] = []
    uv: dict[Side, list[Array]] = {"left": [], "right": []}
    ids: list[list[str]] = []
    for plane in planes:
        pts = [
            by_id[i]
            for i in plane.ids
            if i in by_id and by_id[i].uv_left is not None and by_id[i].uv_right is not None
        ]
        if len(pts) < 4:
            raise DegenerateSurvey(
                f"plane {plane.name} has {len(pts)} markers seen in both images; at least 4 "
                "are needed",
                [p.id for p in pts],
            )
        obj.append(plane.local_from_gcs(np.array([p.xyz_gcs for p in pts])))
        for side in SIDES:
            uv[side].append(np.array([p.uv(side) for p in pts], dtype=np.float64))
        ids.append([p.id for p in pts])
    return _Views(obj, uv, ids)


def _view_fit(
    views: _Views, cam: Camera, poses: list[tuple[Array, Array]], side: Side
) -> tuple[CameraFit, list[float]]:
    """Residuals of every plane view; a marker in several planes keeps its largest residual."""
    worst: dict[str, tuple[float, float]] = {}
    sq, n, per_view = 0.0, 0, []
    for obj, uv, ids, (R, t) in zip(views.obj, views.uv[side], views.ids, poses, strict=True):
        res = project(cam.with_pose(R, t), obj) - uv
        per_view.append(float(np.sqrt(np.mean(np.sum(res**2, axis=1)))))
        sq += float(np.sum(res**2))
        n += len(ids)
        for pid, r in zip(ids, res, strict=True):
            if pid not in worst or np.hypot(*r) > np.hypot(*worst[pid]):
                worst[pid] = (float(r[0]), float(r[1]))
    return CameraFit(rms_px=math.sqrt(sq / n), residuals_px=worst), per_view


def _mono_calibrate(
    survey: Survey, views: _Views, side: Side, flags: int, K0: Array, d0: Array
) -> Array:
    """Zhang's method for one camera over the plane views: its K."""
    try:
        _, K, _, _, _ = cv2.calibrateCamera(
            views.obj, views.uv[side], survey.image_size_of(side), K0.copy(), d0.copy(), flags=flags
        )
    except cv2.error as exc:
        raise DegenerateSurvey(
            f"{side} camera: Zhang's method failed ({exc.msg.strip()})",
            [i for ids in views.ids for i in ids],
        ) from None
    return np.asarray(K, dtype=np.float64)


@dataclass(frozen=True)
class _Stereo:
    left: Camera
    right: Camera
    poses_left: list[tuple[Array, Array]]  # per view: plane frame -> left camera (R, t)


def _stereo_calibrate(
    survey: Survey, views: _Views, flags: int, K: dict[Side, Array], d: dict[Side, Array]
) -> _Stereo:
    """cv2.stereoCalibrate from the mono intrinsics: both cameras in WCS and the plane poses."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    try:
        out = cv2.stereoCalibrateExtended(
            views.obj,
            views.uv["left"],
            views.uv["right"],
            K["left"].copy(),
            d["left"].copy(),
            K["right"].copy(),
            d["right"].copy(),
            survey.image_size,
            np.eye(3),
            np.zeros((3, 1)),
            flags=flags,
            criteria=criteria,
        )
    except cv2.error as exc:
        raise DegenerateSurvey(
            f"stereo calibration failed ({exc.msg.strip()})", [i for ids in views.ids for i in ids]
        ) from None
    _, K_l, dist_l, K_r, dist_r, R, T, _, _, rvecs, tvecs, _ = out
    f64 = np.float64
    R_lr: Array = np.asarray(R, dtype=f64)
    T_lr: Array = np.asarray(T, dtype=f64).ravel()
    if not (np.all(np.isfinite(R_lr)) and np.all(np.isfinite(T_lr))) or not np.any(T_lr):
        raise DegenerateSurvey("stereo calibration gives no usable baseline")
    left = Camera(np.asarray(K_l, dtype=f64), np.asarray(dist_l, dtype=f64).ravel())
    right = Camera(np.asarray(K_r, dtype=f64), np.asarray(dist_r, dtype=f64).ravel(), R_lr, T_lr)
    poses = [
        (np.asarray(cv2.Rodrigues(rv)[0], dtype=f64), np.asarray(tv, dtype=f64).ravel())
        for rv, tv in zip(rvecs, tvecs, strict=True)
    ]
    return _Stereo(left, right, poses)


def calibrate_planes(
    survey: Survey,
    *,
    planes: Sequence[CalibrationPlane] | None = None,
    same_focal: bool = True,
    camera_height_m: float | None = None,
    left_station_gcs: Sequence[float] | None = None,
    validate: bool = True,
    square_pixels: bool = True,
    fix_principal_point: bool = True,
) -> StereoCalibration:
    """Stereo calibration in WCS (left camera frame, metres) by Zhang's method on pole planes.

    Distortion is held at zero, or at the survey's lab values (whose K seeds the estimate and
    gives the principal point). The principal point is otherwise held at the image centre:
    vertical planes seen through a narrow lens barely observe it. With same_focal the stereo
    step enforces fl = fr (the paper's ideal stereo model), which focal regulation
    (`regulate_focal(calibrate_planes, survey)`) corrects; the per-camera Zhang focal lengths
    are in extras["mono_focal_px"]. camera_height_m and left_station_gcs are only recorded
    (extras["gcs_hint"]) as defaults for `gcs_align.gcs_from_wcs`.
    """
    if validate:
        validate_survey(survey)
    planes = list(planes) if planes is not None else group_planes(survey)
    views = _views(survey, planes)
    lab = survey.intrinsics or {}
    K0: dict[Side, Array] = {}
    d0: dict[Side, Array] = {}
    mono: dict[Side, Array] = {}
    flags = _flags(bool(lab), square_pixels, fix_principal_point)
    for side in SIDES:
        li = lab.get(side)
        K0[side] = np.array(li.K, dtype=np.float64) if li is not None else np.eye(3)
        d0[side] = np.zeros(5)
        if li is not None:
            d = np.asarray(li.dist, dtype=np.float64).ravel()[:5]
            d0[side][: d.size] = d
        guess = cv2.CALIB_USE_INTRINSIC_GUESS if li is not None else 0
        mono[side] = _mono_calibrate(survey, views, side, flags | guess, K0[side], d0[side])
    stereo_flags = flags | cv2.CALIB_USE_INTRINSIC_GUESS
    if same_focal:
        stereo_flags |= cv2.CALIB_SAME_FOCAL_LENGTH
    st = _stereo_calibrate(survey, views, stereo_flags, mono, d0)
    poses_r = [(st.right.R @ R, st.right.R @ t + st.right.t) for R, t in st.poses_left]
    behind = [
        p.name
        for p, obj, (R, t) in zip(planes, views.obj, st.poses_left, strict=True)
        if np.any((obj @ R.T + t)[:, 2] <= 0)
    ]
    if behind:
        raise DegenerateSurvey(
            f"stereo calibration puts planes behind the left camera: {', '.join(behind)}"
        )
    fit_l, view_l = _view_fit(views, st.left, st.poses_left, "left")
    fit_r, view_r = _view_fit(views, st.right, poses_r, "right")
    extras: dict[str, Any] = {
        "mono_focal_px": {s: 0.5 * float(mono[s][0, 0] + mono[s][1, 1]) for s in SIDES},
        "mono_principal_point_px": {s: [float(mono[s][0, 2]), float(mono[s][1, 2])] for s in SIDES},
        "planes": [p.as_dict() for p in planes],
        "plane_rms_px": {p.name: [a, b] for p, a, b in zip(planes, view_l, view_r, strict=True)},
        "same_focal": same_focal,
    }
    hint: dict[str, Any] = {}
    if camera_height_m is not None:
        hint["camera_height_m"] = float(camera_height_m)
    if left_station_gcs is not None:
        hint["left_station_gcs"] = [float(v) for v in left_station_gcs]
    if hint:
        extras["gcs_hint"] = hint
    return StereoCalibration(
        image_size=survey.image_size,
        left=st.left,
        right=st.right,
        frame="wcs",
        method="planes",
        fits={"left": fit_l, "right": fit_r},
        extras=extras,
    )
