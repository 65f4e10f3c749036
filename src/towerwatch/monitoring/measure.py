"""Candidates of one cycle -> measured objects: detectors, epipolar match, triangulation, clearance.

Every candidate ends either `Measured` (a GCS top point with covariance, its height and its
clearance to the nearest conductor) or `NotMeasured` with the stage and reason: a candidate
without a reliable right-image match is never triangulated from a guess.

Heights are z in GCS, i.e. above the ground datum at the tower base (CONTRACTS.md), not above
the local ground under the object.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.conductor import (
    Catenary,
    Clearance,
    clearance_bounds,
    nearest_clearance,
)
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.triangulation import triangulate
from towerwatch.monitoring.detector import Candidate, DetectionInput, Detector
from towerwatch.monitoring.rules import Footprint, MeasuredObject, Refusal, box_overlap
from towerwatch.storage.cycles import MeasurementRecord
from towerwatch.vision.epipolar import MatchParams, match_along_epipolar

logger = logging.getLogger(__name__)

# Depth along the optical axis is a little less than the distance from the tower for points
# off the axis (half the diagonal field of view is ~12 deg at zoom 3): widen the near end.
NEAR_DEPTH_FACTOR = 0.9
# What a detector may raise on bad or unusual pictures; anything else is a bug and propagates.
DETECTOR_ERRORS: tuple[type[BaseException], ...] = (ValueError, ArithmeticError, cv2.error)


@dataclass(frozen=True)
class NotMeasured:
    """A candidate that gave no trustworthy measurement: where it stopped and why."""

    candidate: Candidate
    uv_left: tuple[float, float]
    stage: str  # "match", "triangulation", "clearance", "consistency"
    reason: str


@dataclass(frozen=True, eq=False)
class Measured:
    """A candidate reconstructed in GCS: its pixels, the sigma used, and the measured object."""

    candidate: Candidate
    uv_left: tuple[float, float]
    uv_right: tuple[float, float]
    sigma_px: float
    match_score: float | None  # ZNCC of the epipolar match; None when the source gave uv_right
    obj: MeasuredObject
    sigma_gcs_m: tuple[float, float, float]


def depth_range_m(corridor_near_m: float, corridor_far_m: float) -> tuple[float, float]:
    """Depth range (m along the optical axis) to search a match in, from the view's corridor.

    >>> depth_range_m(20.0, 400.0)
    (18.0, 400.0)
    """
    return (NEAR_DEPTH_FACTOR * corridor_near_m, corridor_far_m)


def _gray(image_bgr: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(float(v)) for v in values)


def measure_candidates(
    candidates: Sequence[Candidate],
    left_bgr: NDArray[np.uint8],
    right_bgr: NDArray[np.uint8],
    calibration: StereoCalibration,
    conductors: Sequence[Catenary],
    depth_range: tuple[float, float],
    *,
    sigma_px: float = 0.5,
    min_sigma_px: float = 0.3,
    match_params: MatchParams | None = None,
    view: str = "",
    corridor_m: tuple[float, float] | None = None,
    bound: tuple[float, float] | None = None,
) -> tuple[list[Measured], list[NotMeasured]]:
    """Match, triangulate (drift-corrected `calibration`, GCS) and measure each candidate.

    With `bound` (above_sigma_m, k_sigmas), a point whose largest clearance sigma exceeds
    above_sigma_m gets its `clearance_bounds` within k_sigmas (the rules' max_sigma_m and
    bound_sigmas): the rules may still trust it as clear.

    With `corridor_m` (near, far: ground distance from the cameras, metres), points outside
    the watched corridor, and points far from the depth of the rest of their group (a
    mismatch on a repetitive structure puts one point of an object at the wrong range), are
    not measured.
    """
    grays: tuple[NDArray[np.uint8], NDArray[np.uint8]] | None = None
    measured: list[Measured] = []
    failed: list[NotMeasured] = []
    for cand in candidates:
        uv_left = cand.top_uv_left
        score: float | None = None
        if cand.unmeasured is not None:  # the source saw it and could not match it
            failed.append(NotMeasured(cand, uv_left, "match", cand.unmeasured))
            continue
        if cand.uv_right is not None:
            # The source's own sigma (a matcher's), never below the floor for window shear.
            own = cand.sigma_px
            uv_right, sigma = cand.uv_right, sigma_px if own is None else max(own, min_sigma_px)
        else:
            if grays is None:
                grays = (_gray(left_bgr), _gray(right_bgr))
            match = match_along_epipolar(
                grays[0],
                grays[1],
                uv_left,
                calibration.left,
                calibration.right,
                depth_range,
                match_params,
            )
            if match.uv_right is None:
                failed.append(NotMeasured(cand, uv_left, "match", match.reason or "no match"))
                continue
            uv_right, score = match.uv_right, match.score
            ok = math.isfinite(match.sigma_px) and match.sigma_px > 0
            sigma = max(match.sigma_px, min_sigma_px) if ok else sigma_px
        try:
            rec = triangulate(calibration, [uv_left], [uv_right], sigma)
        except InputError as exc:  # TriangulationError: parallel rays, behind a camera ...
            failed.append(NotMeasured(cand, uv_left, "triangulation", str(exc)))
            continue
        X = rec.X[0]
        cov = rec.cov[0:3, 0:3]
        if not (_finite(X.tolist()) and np.all(np.isfinite(cov))):
            failed.append(NotMeasured(cand, uv_left, "triangulation", "non-finite point"))
            continue
        try:
            clearance = nearest_clearance(conductors, X, cov)
        except InputError as exc:  # no conductors, or a covariance that is not PSD
            failed.append(NotMeasured(cand, uv_left, "clearance", str(exc)))
            continue
        X_gcs = (float(X[0]), float(X[1]), float(X[2]))
        worst: tuple[Clearance, ...] = ()
        sigma_max_m = max(
            clearance.sigma_distance_m, clearance.sigma_vertical_m, clearance.sigma_horizontal_m
        )
        if bound is not None and sigma_max_m > bound[0]:
            worst = clearance_bounds(conductors, X, cov, bound[1])
        obj = MeasuredObject(
            cand.object_class,
            X_gcs,
            cov,
            clearance,
            height_m=X_gcs[2],
            group=cand.group,
            region_left=cand.region_left,
            clearance_bounds=worst,
        )
        sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        measured.append(
            Measured(
                cand,
                uv_left,
                (float(uv_right[0]), float(uv_right[1])),
                float(sigma),
                score,
                obj,
                (float(sig[0]), float(sig[1]), float(sig[2])),
            )
        )
    if corridor_m is not None:
        measured = _consistent(measured, failed, calibration, corridor_m)
    for nm in failed:
        logger.info(
            "view %s: %s candidate at (%.1f, %.1f) not measured (%s): %s",
            view,
            nm.candidate.source,
            nm.uv_left[0],
            nm.uv_left[1],
            nm.stage,
            nm.reason,
        )
    return measured, failed


GROUP_DEPTH_TOLERANCE_M = 15.0
GROUP_DEPTH_TOLERANCE_FRACTION = 0.15


def _consistent(
    measured: list[Measured],
    failed: list[NotMeasured],
    calibration: StereoCalibration,
    corridor_m: tuple[float, float],
) -> list[Measured]:
    """The measured points inside the corridor and at their group's range; the rest to failed."""
    near_m, far_m = corridor_m
    base_xy = 0.5 * (calibration.left.center_gcs[:2] + calibration.right.center_gcs[:2])

    def range_m(m: Measured) -> float:
        return float(np.hypot(*(np.asarray(m.obj.X_gcs[:2]) - base_xy)))

    by_group: dict[str, list[float]] = {}
    for m in measured:
        if m.obj.group is not None:
            by_group.setdefault(m.obj.group, []).append(range_m(m))
    kept: list[Measured] = []
    for m in measured:
        d = range_m(m)
        if not near_m <= d <= far_m:
            reason = f"at {d:.0f} m, outside the watched corridor ({near_m:.0f}-{far_m:.0f} m)"
            failed.append(NotMeasured(m.candidate, m.uv_left, "consistency", reason))
            continue
        ranges = by_group.get(m.obj.group or "", [])
        if len(ranges) == 2:
            # No majority, and a median half-way between would pass two objects 70 m apart
            # (a hook at 253 m grouped with the tree 320 m behind it): each point against the
            # other, the metres for an object's extent doubled as the two ends' spread.
            other = ranges[1] if ranges[0] == d else ranges[0]
            tol = max(2.0 * GROUP_DEPTH_TOLERANCE_M, GROUP_DEPTH_TOLERANCE_FRACTION * min(d, other))
            if abs(d - other) > tol:
                reason = (
                    f"at {d:.0f} m, but the other point of its object is at {other:.0f} m: "
                    "two objects or a mismatch"
                )
                failed.append(NotMeasured(m.candidate, m.uv_left, "consistency", reason))
                continue
        elif len(ranges) > 2:
            median = float(np.median(ranges))
            tol = max(GROUP_DEPTH_TOLERANCE_M, GROUP_DEPTH_TOLERANCE_FRACTION * median)
            if abs(d - median) > tol:
                reason = f"at {d:.0f} m, but its object stands at {median:.0f} m: a mismatch"
                failed.append(NotMeasured(m.candidate, m.uv_left, "consistency", reason))
                continue
        kept.append(m)
    return kept


def run_detectors(
    detectors: Sequence[Detector], inp: DetectionInput
) -> tuple[list[Candidate], dict[str, str]]:
    """Every detector's candidates, and {detector name: error} of those that failed."""
    found: list[Candidate] = []
    errors: dict[str, str] = {}
    for det in detectors:
        try:
            candidates = det.detect(inp)
        except DETECTOR_ERRORS as exc:
            logger.warning("view %s: detector %s failed: %s", inp.view, det.name, exc)
            errors[det.name] = f"{type(exc).__name__}: {exc}"
            continue
        logger.debug("view %s: detector %s: %d candidates", inp.view, det.name, len(candidates))
        found.extend(candidates)
    return found, errors


def measurement_record(m: Measured, at: datetime) -> MeasurementRecord:
    """The storage row of a measured candidate."""
    c = m.obj.clearance
    return MeasurementRecord(
        measured_at=at,
        X_gcs=m.obj.X_gcs,
        sigma_gcs_m=m.sigma_gcs_m,
        height_m=m.obj.height_m,
        clearance_m=c.distance_m,
        clearance_sigma_m=c.sigma_distance_m,
        clearance_vertical_m=c.vertical_m,
        clearance_vertical_sigma_m=c.sigma_vertical_m,
        clearance_horizontal_m=c.horizontal_m,
        clearance_horizontal_sigma_m=c.sigma_horizontal_m,
        conductor=c.conductor,
        object_class=m.obj.object_class,
        source=m.candidate.source,
    )


def unmeasured_notes(
    detector_errors: Mapping[str, str],
    not_measured: Sequence[NotMeasured],
    refusals: Sequence[Refusal],
) -> str:
    """One line on what the cycle could not measure (empty when everything was)."""
    notes = [f"detector {n} failed: {e}" for n, e in detector_errors.items()]
    notes += [
        f"{nm.candidate.source} at ({nm.uv_left[0]:.0f}, {nm.uv_left[1]:.0f}) not measured "
        f"({nm.stage}): {nm.reason}"
        for nm in not_measured
    ]
    notes += [f"{r.object_class} refused ({r.reason}): {r.detail}" for r in refusals]
    return "; ".join(notes)


def _distance_to_segment_px(
    p: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0.0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def held_by_unmeasured(
    not_measured: Sequence[NotMeasured],
    known: Mapping[str, tuple[float, float]],
    camera_left: Camera,
    radius_px: float,
    conductors: Sequence[Catenary],
    footprints: Mapping[str, Footprint] | None = None,
    min_overlap: float = 0.3,
) -> frozenset[str]:
    """Open alarms an unmeasured candidate may be looking at: not to count as clear.

    An open alarm knows its ground position (x, y), and its footprint (`footprints`) the
    ground points and left-image boxes where earlier cycles measured its object. The
    vertical at each such point, from the ground to 10 m above the highest conductor,
    projects to a segment in the left image. A candidate that could not be measured within
    `radius_px` of one of those segments, or whose object's box (`Candidate.region_left`)
    overlaps one of those boxes by `min_overlap` of the smaller (`rules.box_overlap`: the
    same object, another part), cannot show that the alarm's object is gone.
    """
    if not not_measured or not known:
        return frozenset()
    z_max_m = max((float(c.sample(64)[:, 2].max()) for c in conductors), default=0.0) + 10.0
    uvs = np.asarray([nm.uv_left for nm in not_measured], dtype=np.float64)
    boxes = [nm.candidate.region_left for nm in not_measured if nm.candidate.region_left]
    held: set[str] = set()
    for fingerprint, xy in known.items():
        footprint = (footprints or {}).get(fingerprint, Footprint())
        if any(box_overlap(a, b) >= min_overlap for a in boxes for b in footprint.boxes_left):
            held.add(fingerprint)
            continue
        for x, y in (xy, *footprint.points_xy):
            ends = np.array([[x, y, 0.0], [x, y, z_max_m]])
            if np.any(depth_m(camera_left, ends) <= 0.1):
                continue
            a, b = project(camera_left, ends)
            if any(_distance_to_segment_px(p, a, b) <= radius_px for p in uvs):
                held.add(fingerprint)
                break
    return frozenset(held)
