"""The paper's WCS -> GCS step (section 3.2, Eq. 6-8): rotate the reconstruction onto the datum.

A WCS calibration (left camera frame: x right, y down, z forward, metres) reconstructs the
surveyed markers as `X_wcs`. The paper rotates them about X, Y and Z until they lie on the
"ideal datum-based points" (the surveyed GCS points seen from the left camera station), then
reverses the vertical axis and moves the origin down by the camera height (13 m) to the datum.
Here the same map is written `X_gcs = M X_wcs + C` with

    M = Rz(az) Ry(ay) Rx(ax) B,   B = the fixed axis reversal (x -> x, y down -> -z, z -> y),

so the angles (ax, ay, az) turn a level camera looking along GCS +y into the left camera
(close to (-tilt, roll, -pan) of `geometry.ptz` for small angles), and C is the left camera
station in GCS. The angles minimize the paper's objective, from the least-squares rigid fit:

    H_n = 0.5 sqrt(sum_j |M X_wcs_nj + C - X_gcs_nj|^2)  (markers j of pole n),  H = max_n H_n.

The station C is given (`left_station_gcs`); or its height is (`camera_height_m`, the paper's
shift by 13 m) and x, y are estimated; or all of it is estimated. Estimated coordinates come
from the least-squares rigid fit by default. Adding them to the minimax unknowns instead
(`station_objective="minimax"`) is available but measured worse: the worst-pole objective is
nearly flat along "raise the station, tilt down", and on the paper scene at 0.5 px it moved
the station up to 3.7 m and the marker heights by 0.3-0.5 m RMS, against 6-8 cm with the
least-squares station.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, minimize

from towerwatch.geometry.calibration import (
    CameraFit,
    StereoCalibration,
    camera_fit_from_residuals,
    reprojection_residuals,
)
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.errors import CalibrationError, InputError, TriangulationError
from towerwatch.geometry.survey import SIDES, Survey
from towerwatch.geometry.triangulation import triangulate

Array = NDArray[np.float64]
StationObjective = Literal["least_squares", "minimax"]

# WCS (camera: x right, y down, z forward) -> GCS axes of a level camera looking along +y.
B_GCS_FROM_CAM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_MAX_STEP_RAD = 0.2  # bound on the rotation refinement around the least-squares start
_MAX_SHIFT_M = 20.0  # bound on the station refinement around the least-squares start


def R_from_angles(angles_rad: Sequence[float] | Array) -> Array:
    """Rz(az) @ Ry(ay) @ Rx(ax) for angles (ax, ay, az) in radians about GCS X, Y, Z.

    >>> R_from_angles([0.0, 0.0, math.pi / 2]).round(12).tolist()
    [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    """
    ax, ay, az = (float(a) for a in angles_rad)
    cx, sx, cy, sy, cz, sz = (
        math.cos(ax),
        math.sin(ax),
        math.cos(ay),
        math.sin(ay),
        math.cos(az),
        math.sin(az),
    )
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    R: Array = Rz @ Ry @ Rx
    return R


def angles_from_R(R: Array) -> Array:
    """(ax, ay, az) radians with R = Rz Ry Rx; inverse of R_from_angles (|ay| < 90 deg).

    >>> angles_from_R(R_from_angles([0.1, -0.2, 0.3])).round(12).tolist()
    [0.1, -0.2, 0.3]
    """
    ay = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    ax = math.atan2(float(R[2, 1]), float(R[2, 2]))
    az = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return np.array([ax, ay, az])


@dataclass(frozen=True)
class PoleError:
    """The paper's Eq. 7-8 in metres: H_n per pole and H = max_n H_n."""

    H_m: float
    H_n_m: dict[str, float]

    @property
    def worst_pole(self) -> str:
        """The pole that sets H."""
        return max(self.H_n_m, key=lambda k: self.H_n_m[k])


def _groups(survey: Survey, ids: Sequence[str]) -> dict[str, list[int]]:
    """Row indices per pole (a marker without a pole is its own group)."""
    pole_of = {p.id: p.pole or p.id for p in survey.points}
    out: dict[str, list[int]] = {}
    for i, pid in enumerate(ids):
        out.setdefault(pole_of[pid], []).append(i)
    return out


def pole_error_from_points(
    X_gcs_est: Array, X_gcs_true: Array, groups: dict[str, list[int]]
) -> PoleError:
    """H_n = 0.5 sqrt(sum_j |X_est - X_true|^2) over each pole's rows, and H = max_n H_n (m).

    >>> pole_error_from_points(np.zeros((4, 3)), np.ones((4, 3)), {"P1": [0, 1, 2, 3]}).H_m
    1.7320508075688772
    """
    d2 = np.sum((np.asarray(X_gcs_est) - np.asarray(X_gcs_true)) ** 2, axis=1)
    H_n = {n: 0.5 * math.sqrt(float(np.sum(d2[rows]))) for n, rows in groups.items()}
    return PoleError(max(H_n.values()), H_n)


def _stereo_markers(survey: Survey) -> tuple[list[str], Array, Array, Array]:
    pts = [p for p in survey.points if p.uv_left is not None and p.uv_right is not None]
    if len(pts) < 3:
        raise InputError(
            f"only {len(pts)} markers are seen in both images; at least 3 are "
            "needed to place the reconstruction in GCS",
            [p.id for p in pts],
        )
    return (
        [p.id for p in pts],
        np.array([p.xyz_gcs for p in pts], dtype=np.float64),
        np.array([p.uv_left for p in pts], dtype=np.float64),
        np.array([p.uv_right for p in pts], dtype=np.float64),
    )


def _reconstruct(cal: StereoCalibration, survey: Survey) -> tuple[list[str], Array, Array]:
    """(ids, X in the calibration's frame, X_gcs surveyed) of the markers seen in both images.

    Markers that cannot be triangulated (behind a camera, parallel rays) are left out.
    """
    ids, X_gcs, uv_l, uv_r = _stereo_markers(survey)
    keep = list(range(len(ids)))
    for _ in range(2):
        try:
            rec = triangulate(cal, uv_l[keep], uv_r[keep], ids=[ids[i] for i in keep])
        except TriangulationError as exc:
            bad = set(exc.ids)
            keep = [i for i in keep if ids[i] not in bad]
            if len(keep) < 3:
                raise
            continue
        return [ids[i] for i in keep], rec.X, X_gcs[keep]
    raise CalibrationError("markers keep failing to triangulate")


def pole_error_m(cal: StereoCalibration, survey: Survey) -> PoleError:
    """The paper's H (Eq. 8) of a GCS calibration: triangulated markers against the survey (m)."""
    if cal.frame != "gcs":
        raise InputError(f"pole_error_m needs a GCS calibration, got frame {cal.frame!r}")
    ids, X_est, X_gcs = _reconstruct(cal, survey)
    return pole_error_from_points(X_est, X_gcs, _groups(survey, ids))


def alignment_error(cal: StereoCalibration, survey: Survey) -> float:
    """H = max_n H_n (Eq. 8, metres) of a GCS calibration against a survey (compares methods)."""
    return pole_error_m(cal, survey).H_m


@dataclass(frozen=True)
class Alignment:
    """X_gcs = M @ X_wcs + C (metres), with the Eq. 6-8 objective it reached."""

    M: Array
    C: Array
    angles_rad: Array
    error: PoleError
    start_error: PoleError
    station_estimated: tuple[bool, bool, bool]
    success: bool


def _kabsch(X_wcs: Array, P: Array, center: bool) -> tuple[Array, Array]:
    """(M, C) least-squares rigid map P ~ M X + C (C = 0 unless center)."""
    mx = X_wcs.mean(axis=0) if center else np.zeros(3)
    mp = P.mean(axis=0) if center else np.zeros(3)
    U, _, Vt = np.linalg.svd((P - mp).T @ (X_wcs - mx))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    M = U @ D @ Vt
    return M, mp - M @ mx


def _least_squares_start(
    X_wcs: Array, X_gcs: Array, station: tuple[float | None, float | None, float | None]
) -> tuple[Array, Array]:
    """(M, C) minimizing sum |M X_wcs + C - X_gcs|^2 with the given station coordinates held."""
    free = np.array([c is None for c in station])
    fixed = np.array([0.0 if c is None else float(c) for c in station])
    if not free.any():
        M0, _ = _kabsch(X_wcs, X_gcs - fixed, center=False)
        return M0, fixed
    M0, C0 = _kabsch(X_wcs, X_gcs, center=True)
    if free.all():
        return M0, C0

    def residuals(z: Array) -> Array:
        C = fixed.copy()
        C[free] = z[3:]
        r: Array = (X_wcs @ (R_from_angles(z[:3]) @ M0).T + C - X_gcs).ravel()
        return r

    z = least_squares(residuals, np.concatenate([np.zeros(3), C0[free]]), method="lm").x
    C = fixed.copy()
    C[free] = z[3:]
    return R_from_angles(z[:3]) @ M0, C


def align_points(
    X_wcs: Array,
    X_gcs: Array,
    groups: dict[str, list[int]],
    station_gcs: Sequence[float | None] = (None, None, None),
    station_objective: StationObjective = "least_squares",
) -> Alignment:
    """X_gcs = M X_wcs + C minimizing H = max_n H_n of Eq. 6-8 over the angles, metres.

    `station_gcs` is the left camera station in GCS, None for each coordinate to estimate.
    Unknown coordinates come from the least-squares rigid fit and are held while the angles
    minimize H ("least_squares", the default), or join the minimax unknowns ("minimax").
    """
    X_wcs = np.asarray(X_wcs, dtype=np.float64)
    X_gcs = np.asarray(X_gcs, dtype=np.float64)
    sx, sy, sz = station_gcs
    station = (sx, sy, sz)
    free = (sx is None, sy is None, sz is None)
    M0, C0 = _least_squares_start(X_wcs, X_gcs, station)
    idx_free = [k for k in range(3) if free[k]] if station_objective == "minimax" else []
    rows = list(groups.values())

    def unpack(z: Array) -> tuple[Array, Array]:
        C = C0.copy()
        C[idx_free] = z[3:]
        return R_from_angles(z[:3]) @ M0, C

    def h2(z: Array) -> Array:  # H_n^2 per pole: smooth, unlike H_n at 0 and max over n
        M, C = unpack(z)
        d2 = np.sum((X_wcs @ M.T + C - X_gcs) ** 2, axis=1)
        return np.array([0.25 * float(np.sum(d2[r])) for r in rows])

    # max_n H_n is not differentiable where the worst pole changes, so a quasi-Newton method
    # applied to it directly stalls at the kinks. The epigraph form (minimize t subject to
    # H_n^2 <= t for every pole) has a smooth objective and smooth constraints, and SLSQP (a
    # quasi-Newton SQP method: BFGS on the Lagrangian) solves it; H = sqrt(t) at the optimum.
    # The unknowns are rotation increments about GCS X, Y, Z applied to the least-squares
    # start (bounded, so the periodic angles cannot run away), plus the station coordinates
    # for "minimax".
    z0 = np.concatenate([np.zeros(3), C0[idx_free]])
    t0 = max(float(np.max(h2(z0))), 1e-12)
    n = z0.size
    bounds = (
        [(-_MAX_STEP_RAD, _MAX_STEP_RAD)] * 3
        + [(c - _MAX_SHIFT_M, c + _MAX_SHIFT_M) for c in C0[idx_free]]
        + [(0.0, None)]
    )
    res = minimize(
        lambda v: v[-1] / t0,
        np.append(z0, t0),
        jac=lambda _v: np.append(np.zeros(n), 1.0 / t0),
        method="SLSQP",
        bounds=bounds,
        constraints=[{"type": "ineq", "fun": lambda v: (v[-1] - h2(v[:n])) / t0}],
        options={"maxiter": 300, "ftol": 1e-12},
    )
    z = res.x[:n] if float(np.max(h2(res.x[:n]))) <= t0 else z0
    M, C = unpack(z)
    start = pole_error_from_points(X_wcs @ M0.T + C0, X_gcs, groups)
    error = pole_error_from_points(X_wcs @ M.T + C, X_gcs, groups)
    angles = angles_from_R(M @ B_GCS_FROM_CAM.T)
    return Alignment(M, C, angles, error, start, free, bool(res.success))


def _station_request(
    cal: StereoCalibration, camera_height_m: float | None, left_station_gcs: Sequence[float] | None
) -> tuple[float | None, float | None, float | None]:
    hint = cal.extras.get("gcs_hint", {})
    station = left_station_gcs if left_station_gcs is not None else hint.get("left_station_gcs")
    if station is not None:
        xyz = [float(v) for v in station]
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            raise InputError(f"left_station_gcs must be 3 finite numbers, got {list(station)}")
        return xyz[0], xyz[1], xyz[2]
    height = camera_height_m if camera_height_m is not None else hint.get("camera_height_m")
    if height is not None and not math.isfinite(float(height)):
        raise InputError(f"camera_height_m must be finite, got {height}")
    return None, None, None if height is None else float(height)


def gcs_cameras(cal_wcs: StereoCalibration, M: Array, C: Array) -> tuple[Camera, Camera]:
    """Both cameras re-expressed in GCS (x_cam = R X_gcs + t) given X_gcs = M X_wcs + C."""
    out = []
    for cam in (cal_wcs.left, cal_wcs.right):
        R = cam.R @ M.T
        out.append(Camera(cam.K, cam.dist, R, cam.t - R @ C))
    return out[0], out[1]


def gcs_from_wcs(
    cal_wcs: StereoCalibration,
    survey: Survey,
    *,
    camera_height_m: float | None = None,
    left_station_gcs: Sequence[float] | None = None,
    station_objective: StationObjective = "least_squares",
) -> StereoCalibration:
    """A WCS calibration moved to GCS by the paper's minimax rotation onto the surveyed markers.

    The station defaults to the calibration's extras["gcs_hint"]; unknown coordinates are
    estimated (see `align_points`). `fits` become the GCS reprojection residuals of the
    surveyed markers (the WCS plane-view RMS is kept in extras["wcs_rms_px"]).
    """
    if cal_wcs.frame != "wcs":
        raise InputError(f"gcs_from_wcs needs a WCS calibration, got frame {cal_wcs.frame!r}")
    station = _station_request(cal_wcs, camera_height_m, left_station_gcs)
    ids, X_wcs, X_gcs = _reconstruct(cal_wcs, survey)
    al = align_points(X_wcs, X_gcs, _groups(survey, ids), station, station_objective)
    left, right = gcs_cameras(cal_wcs, al.M, al.C)
    fits: dict[str, CameraFit] = {}
    for side, cam in zip(SIDES, (left, right), strict=True):
        r_ids, res = reprojection_residuals(cam, survey, side)
        fits[side] = camera_fit_from_residuals(r_ids, res)
    extras: dict[str, Any] = dict(cal_wcs.extras)
    extras["wcs_rms_px"] = cal_wcs.rms_px()
    extras["gcs_alignment"] = {
        "H_m": al.error.H_m,
        "H_n_m": al.error.H_n_m,
        "worst_pole": al.error.worst_pole,
        "start_H_m": al.start_error.H_m,
        "angles_deg": [math.degrees(a) for a in al.angles_rad],
        "station_gcs": [float(c) for c in al.C],
        "station_estimated": [a for a, f in zip("xyz", al.station_estimated, strict=True) if f],
        "station_objective": station_objective,
        "markers": len(ids),
        "not_triangulated": sorted(
            {p.id for p in survey.points if p.uv_left is not None and p.uv_right is not None}
            - set(ids)
        ),
        "converged": al.success,
    }
    return replace(cal_wcs, left=left, right=right, frame="gcs", fits=fits, extras=extras)
