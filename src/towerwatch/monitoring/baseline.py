"""`BaselineDetector`: what changed since the clear-corridor reference, matched left to right.

The simple detector of the surveillance cycle (the dense-stereo one comes later). Per cycle:

1. changed regions of each current frame against its calibration reference frame
   (`vision.change.changed_regions`, with the registration rotation of that camera);
2. for each left region, largest first: its top point, then well-textured corners inside it
   (Shi-Tomasi, the upper part of the region first, since the top is what is measured);
3. each point is matched into the right image along its epipolar curve within the corridor's
   depth range (`vision.epipolar.match_along_epipolar`, drift-corrected cameras), and the match
   is kept only if it lands inside a (dilated) changed region of the right image: a change seen
   by one camera only, or a match on static background, is not an object. Nor is a match
   the reference pair explains at least as well, window for window (`static_check`): a
   region's top where a crane's mast comes out from behind a nearer tree has the tree's edge
   in its window, and matches at the tree's range (the soak's nearer crane, 50 m in front).

A region none of whose points matched, where the right image changed on their curves, is
tried again with the curves moved a little across themselves (`across_steps_px`, each
match's checks unchanged, the best score kept): a survey calibration fits its markers near the
ground but its epipolar geometry can be 1-3 px off high in the image and far away, where a
crane's thin members then lie beside the curve (the soak's crane at 250 m, issue 6). Not
when the calibration was moved onto its reference pair (`monitoring.orientation`): its
curves are then right there, and the moved curves would only let a window slide onto the
static edge beside the object.

A region with no reliable match is never guessed at. When the right image changed somewhere
on its top's epipolar curve (within the searched depths), both cameras may be seeing it, so it
goes out as an unmeasured candidate (`Candidate.unmeasured`, the refusals as the reason): the
cycle records it as not measured, which holds the open alarms it may be looking at (a crane's
jib matched in one cycle and not in the next must not count as gone). A region with no
change on that curve is seen by one camera only and yields nothing. Other candidates carry
the right point, so the cycle triangulates them directly.

4. regions of one object share a group (one alarm): a crane falls apart into several changed
   regions (its hook block hangs on a rope too thin to change, a conductor's band or a gap
   cuts its jib). Two regions are one object when their left boxes come within
   `merge_gap_px` of each other and the median ground ranges of their matched points agree
   within `merge_range_fraction`: one in front of the other is two objects.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera
from towerwatch.geometry.errors import TriangulationError
from towerwatch.geometry.relative_orientation import EXTRAS_KEY as ORIENTED_KEY
from towerwatch.geometry.triangulation import linear_point
from towerwatch.monitoring.detector import Candidate, DetectionInput
from towerwatch.vision.change import ChangedRegion, ChangeParams, changed_regions
from towerwatch.vision.epipolar import (
    MatchParams,
    epipolar_segment_px,
    match_along_epipolar,
    shifted_across,
)
from towerwatch.vision.registration import rotation_homography

logger = logging.getLogger(__name__)

_CORNER_PAD_PX = 4  # context around a region's box for the corner measure


@dataclass(frozen=True)
class BaselineParams:
    """Tuning of `BaselineDetector`."""

    max_regions: int = 8  # left regions examined per cycle, largest first
    points_per_region: int = 5  # the top point plus up to this many minus one corners
    upper_fraction: float = 0.5  # corners in this upper fraction of a region's box come first
    corner_quality: float = 0.05  # cv2.goodFeaturesToTrack qualityLevel
    corner_distance_px: int = 10  # between chosen corners
    depth_margin: float = 1.25  # search depths (near / margin, far * margin) of the corridor
    min_depth_m: float = 1.0  # never search closer than this
    right_dilate_px: int = 15  # a match must land within this (px) of a right changed region
    merge_gap_px: int = 20  # regions whose boxes come this near ...
    merge_range_fraction: float = 0.06  # ... at median ranges this close are one object
    # A region none of whose points matched on the calibrated epipolar curves, where the
    # right image changed too, is matched again with the curves moved across themselves by
    # these distances (px), on either side, outward while the score rises: a survey
    # calibration fits its markers near the ground, but its epipolar geometry can be 1-3 px
    # off high in the image and far away (a crane's jib at 250 m), where a thin member no
    # longer lies on the curve. Every check of the match still holds.
    across_steps_px: tuple[float, ...] = (0.75, 1.5, 2.25, 3.0)
    # Refuse a match whose windows' ZNCC in the reference pair (same pixels, mapped to the
    # reference pose) is at least their ZNCC in the current pair: the static scene explains it.
    static_check: bool = True
    change: ChangeParams = field(default_factory=ChangeParams)
    match: MatchParams = field(default_factory=MatchParams)

    def __post_init__(self) -> None:
        if self.max_regions < 1 or self.points_per_region < 1:
            raise ValueError("max_regions and points_per_region must be >= 1")
        if not 0.0 < self.upper_fraction <= 1.0:
            raise ValueError(f"upper_fraction must be in (0, 1], got {self.upper_fraction}")
        if self.depth_margin < 1.0 or self.min_depth_m <= 0 or self.right_dilate_px < 0:
            raise ValueError("depth_margin must be >= 1, min_depth_m > 0, right_dilate_px >= 0")
        steps = self.across_steps_px
        if not all(0.0 <= a < b <= 10.0 for a, b in zip((0.0, *steps), steps, strict=False)):
            raise ValueError(f"across_steps_px must rise from above 0 to at most 10, got {steps}")
        if not (self.merge_gap_px >= 0 and 0.0 <= self.merge_range_fraction < 1.0):
            raise ValueError(
                "merge_gap_px must be >= 0 and merge_range_fraction in [0, 1), got "
                f"{self.merge_gap_px} and {self.merge_range_fraction}"
            )


@dataclass(frozen=True)
class _Views:
    """What one cycle's points are matched in: its input, both gray images and the right
    image's (undilated) change mask."""

    inp: DetectionInput
    left_gray: NDArray[np.uint8]
    right_gray: NDArray[np.uint8]
    right_changed: NDArray[np.uint8]
    # smoothed float gray of the current and reference frames, and each side's homography
    # from current to reference pixels (None: static_check off)
    smoothed: dict[str, NDArray[np.float32]] | None = None
    to_reference: dict[str, NDArray[np.float64]] | None = None


def _gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return np.ascontiguousarray(image[..., 0])
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def _smoothed(gray: NDArray[np.uint8], sigma_px: float) -> NDArray[np.float32]:
    g = gray.astype(np.float32)
    if sigma_px > 0:
        g = np.asarray(cv2.GaussianBlur(g, (0, 0), sigma_px), dtype=np.float32)
    return g


def _zncc_at(
    a: NDArray[np.float32],
    b: NDArray[np.float32],
    uv_a: tuple[float, float],
    uv_b: tuple[float, float],
    window_px: int,
) -> float:
    """ZNCC of the window_px windows of a at uv_a and b at uv_b (subpixel); nan if flat."""
    wa = cv2.getRectSubPix(a, (window_px, window_px), uv_a).astype(np.float64)
    wb = cv2.getRectSubPix(b, (window_px, window_px), uv_b).astype(np.float64)
    wa -= wa.mean()
    wb -= wb.mean()
    den = float(np.sqrt(np.sum(wa * wa) * np.sum(wb * wb)))
    return float(np.sum(wa * wb) / den) if den > 1e-9 else float("nan")


def _mapped(H: NDArray[np.float64], uv: tuple[float, float]) -> tuple[float, float]:
    x = H @ np.array([uv[0], uv[1], 1.0])
    return float(x[0] / x[2]), float(x[1] / x[2])


def _near_change(changed: NDArray[np.uint8], uv: tuple[float, float], radius_px: int) -> bool:
    """Whether a changed pixel lies within radius_px (a square) of pixel uv."""
    h, w = changed.shape
    u, v = round(uv[0]), round(uv[1])
    u0, v0 = max(u - radius_px, 0), max(v - radius_px, 0)
    u1, v1 = min(u + radius_px + 1, w), min(v + radius_px + 1, h)
    return u0 < u1 and v0 < v1 and bool(changed[v0:v1, u0:u1].any())


def _unmatched(region: ChangedRegion, n_points: int, why: dict[str, int]) -> Candidate:
    """A changed region both cameras may see, none of whose points matched: not measured."""
    reasons = ", ".join(f"{key} {n}" for key, n in sorted(why.items())) or "none tried"
    return Candidate(
        uv_left=region.top_uv,
        source="baseline",
        region_left=tuple(float(x) for x in region.bbox_px),  # type: ignore[arg-type]
        unmeasured=f"no reliable match for any of the changed region's {n_points} points "
        f"({reasons})",
    )


def _side_extremes(region: ChangedRegion, upper_fraction: float) -> list[tuple[float, float]]:
    """Leftmost and rightmost pixels of the region's upper part: the tips of a jib or a boom.

    A horizontal member is ambiguous along a near-horizontal epipolar line everywhere but at
    its end, where the window holds the member's end against the background.
    """
    u0, v0, u1, v1 = region.bbox_px
    split = int(v0 + upper_fraction * (v1 - v0)) + 1
    vs, us = np.nonzero(region.mask[v0:split, u0:u1])
    if us.size == 0:
        return []
    out = []
    for k in (int(np.argmin(us)), int(np.argmax(us))):
        out.append((float(us[k] + u0), float(vs[k] + v0)))
    return out


def _boxes_near(a: tuple[int, int, int, int], b: tuple[int, int, int, int], gap_px: int) -> bool:
    """Whether two (u0, v0, u1, v1) boxes overlap once each is widened by gap_px."""
    return (
        a[0] - gap_px < b[2] + gap_px
        and b[0] - gap_px < a[2] + gap_px
        and a[1] - gap_px < b[3] + gap_px
        and b[1] - gap_px < a[3] + gap_px
    )


def object_groups(
    boxes: list[tuple[int, int, int, int]],
    ranges_m: list[float],
    gap_px: int,
    range_fraction: float,
) -> list[int]:
    """For each region, the first region of its object (transitively: near boxes, close
    median ranges).

    >>> object_groups([(0, 0, 10, 10), (15, 0, 20, 5), (100, 0, 110, 5)], [100, 103, 100], 10, 0.05)
    [0, 0, 2]
    >>> object_groups([(0, 0, 10, 10), (5, 5, 20, 20)], [100.0, 150.0], 10, 0.05)
    [0, 1]
    """
    root = list(range(len(boxes)))

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            close = abs(ranges_m[i] - ranges_m[j]) <= range_fraction * min(ranges_m[i], ranges_m[j])
            if close and _boxes_near(boxes[i], boxes[j], gap_px):
                ri, rj = find(i), find(j)
                root[max(ri, rj)] = min(ri, rj)
    return [find(i) for i in range(len(boxes))]


class BaselineDetector:
    """Changed regions in both images, matched along epipolar curves; see the module doc."""

    name = "baseline"

    def __init__(self, params: BaselineParams | None = None) -> None:
        self.params = params if params is not None else BaselineParams()
        # per side: the reference image last smoothed for static_check, and its smoothing
        # (the references stay the same from cycle to cycle)
        self._ref_smoothed: dict[str, tuple[NDArray[np.uint8], NDArray[np.float32]]] = {}

    def _reference_smoothed(
        self, inp: DetectionInput, side: str, sigma_px: float
    ) -> NDArray[np.float32]:
        image = inp.references[side].image
        cached = self._ref_smoothed.get(side)
        if cached is None or cached[0] is not image:
            cached = (image, _smoothed(_gray(image), sigma_px))
            self._ref_smoothed[side] = cached
        return cached[1]

    def depth_range_m(self, inp: DetectionInput) -> tuple[float, float]:
        """The depths (m, left camera z) searched: the corridor widened by depth_margin."""
        p = self.params
        near = max(p.min_depth_m, inp.corridor_near_m / p.depth_margin)
        far = max(near * 1.01, inp.corridor_far_m * p.depth_margin)
        return near, far

    def _regions(self, inp: DetectionInput, side: str) -> list[ChangedRegion]:
        if side not in inp.references or side not in inp.R_delta:
            raise ValueError(f"view {inp.view}: no {side} reference frame or R_delta to compare")
        ref = inp.references[side]
        current = inp.pair.left.image if side == "left" else inp.pair.right.image
        return changed_regions(
            ref.image, current, ref.camera.K, inp.R_delta[side], ref.mask, self.params.change
        )

    def _points(self, gray: NDArray[np.uint8], region: ChangedRegion) -> list[tuple[float, float]]:
        """The region's top point, then its corners, the upper part of its box first."""
        p = self.params
        points = [region.top_uv]
        if p.points_per_region == 1:
            return points
        points.extend(_side_extremes(region, p.upper_fraction))
        # on the region's box only: the corner measure over the whole frame costs 30 ms
        h, w = gray.shape
        u0, v0, u1, v1 = region.bbox_px
        cu0, cv0 = max(u0 - _CORNER_PAD_PX, 0), max(v0 - _CORNER_PAD_PX, 0)
        cu1, cv1 = min(u1 + _CORNER_PAD_PX, w), min(v1 + _CORNER_PAD_PX, h)
        found = cv2.goodFeaturesToTrack(
            np.ascontiguousarray(gray[cv0:cv1, cu0:cu1]),
            maxCorners=4 * p.points_per_region,
            qualityLevel=p.corner_quality,
            minDistance=p.corner_distance_px,
            mask=np.ascontiguousarray(region.mask[cv0:cv1, cu0:cu1]),
            blockSize=5,
        )
        if found is None:
            return points
        corners = found.reshape(-1, 2).astype(np.float64) + np.array([cu0, cv0], dtype=np.float64)
        split = v0 + p.upper_fraction * (v1 - v0)
        upper = corners[:, 1] <= split
        # upper part first, each part by how textured it is (goodFeaturesToTrack's order)
        ordered = np.vstack([corners[upper], corners[~upper]])
        top = np.array(region.top_uv)
        for uv in ordered:
            if len(points) >= p.points_per_region:
                break
            if float(np.hypot(*(uv - top))) < p.corner_distance_px:
                continue
            points.append((float(uv[0]), float(uv[1])))
        return points

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        """Candidates (left pixels, with their right match) of objects new since the reference."""
        t0 = time.perf_counter()
        p = self.params
        left_regions = self._regions(inp, "left")
        if not left_regions:
            logger.info("view %s: baseline found no change", inp.view)
            return []
        right_regions = self._regions(inp, "right")
        if not right_regions:
            logger.info(
                "view %s: baseline: %d changed regions left, none right",
                inp.view,
                len(left_regions),
            )
            return []
        right_changed = np.zeros_like(right_regions[0].mask)
        for region in right_regions:
            right_changed = np.asarray(cv2.max(right_changed, region.mask), dtype=np.uint8)
        left_gray = _gray(inp.pair.left.image)
        right_gray = _gray(inp.pair.right.image)
        smoothed, to_reference = None, None
        if p.static_check:
            sigma = p.match.presmooth_px
            smoothed = {
                "left": _smoothed(left_gray, sigma),
                "right": _smoothed(right_gray, sigma),
                "ref_left": self._reference_smoothed(inp, "left", sigma),
                "ref_right": self._reference_smoothed(inp, "right", sigma),
            }
            to_reference = {
                side: np.asarray(
                    np.linalg.inv(
                        rotation_homography(inp.references[side].camera.K, inp.R_delta[side])
                    ),
                    dtype=np.float64,
                )
                for side in ("left", "right")
            }
        views = _Views(inp, left_gray, right_gray, right_changed, smoothed, to_reference)
        # The band makes up for a survey's curves off across the lines; a calibration moved
        # onto its reference pair's tie points is within 0.3 px there, and the band would
        # only let a window slide onto what it should not match.
        band = bool(p.across_steps_px) and ORIENTED_KEY not in inp.calibration.extras
        depths = self.depth_range_m(inp)
        cal = inp.calibration
        found: dict[int, list[tuple[Candidate, float]]] = {}  # region: (candidate, range m)
        refused: dict[str, int] = {}
        base = 0.5 * (cal.left.center_gcs[:2] + cal.right.center_gcs[:2])
        unmatched: list[Candidate] = []
        for k, region in enumerate(left_regions[: p.max_regions]):
            points = self._points(left_gray, region)
            why: dict[str, int] = {}  # this region's refusals
            tried = [self._match(views, uv, why) for uv in points]
            matched = [hit for hit, _ in tried]
            if not any(matched) and self._seen_right(region, right_changed, inp, depths):
                if band:
                    matched = [
                        self._match_band(views, uv, score, why)
                        for uv, (_, score) in zip(points, tried, strict=True)
                    ]
                if not any(matched):
                    unmatched.append(_unmatched(region, len(points), why))
            for key, n in why.items():
                refused[key] = refused.get(key, 0) + n
            hits = [m for m in matched if m is not None]
            if hits:
                found[k] = [(c, float(np.hypot(*(X[:2] - base)))) for c, X in hits]
        out = self._grouped(left_regions, found)
        logger.info(
            "view %s: baseline: %d regions left, %d right, %d candidates in %.2f s "
            "(%d objects, %d unmatched); refused %s",
            inp.view,
            len(left_regions),
            len(right_regions),
            len(out),
            time.perf_counter() - t0,
            len({c.group for c in out}),
            len(unmatched),
            refused or "none",
        )
        return out + unmatched

    def _match(
        self,
        views: _Views,
        uv: tuple[float, float],
        why: dict[str, int],
        cam_right: Camera | None = None,
    ) -> tuple[tuple[Candidate, NDArray[np.float64]] | None, float]:
        """uv matched into the right image (against cam_right, the calibration's by default)
        and triangulated with the calibration, with the match's score (nan: no peak); None,
        its refusal counted in `why`."""
        cal = views.inp.calibration
        m = match_along_epipolar(
            views.left_gray,
            views.right_gray,
            uv,
            cal.left,
            cal.right if cam_right is None else cam_right,
            self.depth_range_m(views.inp),
            self.params.match,
        )
        key = m.reason.split(":")[0]
        if m.uv_right is not None and not _near_change(
            views.right_changed, m.uv_right, self.params.right_dilate_px
        ):
            key = "outside right change"
        elif m.uv_right is not None and self._static(views, uv, m.uv_right):
            key = "the reference pair matches there as well"
        elif m.uv_right is not None:
            try:
                X = linear_point(cal, uv, m.uv_right)
            except TriangulationError:
                key = "parallel rays"
            else:
                cand = Candidate(
                    uv_left=uv,
                    uv_right=m.uv_right,
                    object_class="other",
                    source="baseline",
                    score=m.score,
                    sigma_px=m.sigma_px,
                )
                return (cand, X), m.score
        why[key] = why.get(key, 0) + 1
        return None, m.score

    def _static(
        self, views: _Views, uv_left: tuple[float, float], uv_right: tuple[float, float]
    ) -> bool:
        """Whether the reference pair's windows at the match (mapped to the reference pose)
        agree at least as well as the current pair's: the match is of the static scene."""
        if views.smoothed is None or views.to_reference is None:
            return False
        n = self.params.match.window_px
        g = views.smoothed
        now = _zncc_at(g["left"], g["right"], uv_left, uv_right, n)
        then = _zncc_at(
            g["ref_left"],
            g["ref_right"],
            _mapped(views.to_reference["left"], uv_left),
            _mapped(views.to_reference["right"], uv_right),
            n,
        )
        return bool(np.isfinite(now) and np.isfinite(then) and then >= now)

    def _match_band(
        self,
        views: _Views,
        uv: tuple[float, float],
        score_on_line: float,
        why: dict[str, int],
    ) -> tuple[Candidate, NDArray[np.float64]] | None:
        """uv matched with the epipolar curve moved across itself by `across_steps_px` on
        either side, outward while the score rises (past the member it only falls); the
        best-scoring match kept. A point with no peak on the line (textureless, at the
        border) is not tried."""
        cal, depths = views.inp.calibration, self.depth_range_m(views.inp)
        best: tuple[Candidate, NDArray[np.float64]] | None = None
        if np.isfinite(score_on_line):
            for side in (-1.0, 1.0):
                before = score_on_line
                for step in self.params.across_steps_px:
                    cam = shifted_across(cal.left, cal.right, uv, depths, side * step)
                    hit, score = self._match(views, uv, {}, cam)
                    if hit is not None and (best is None or score > (best[0].score or 0.0)):
                        best = hit
                    if not score > before:
                        break
                    before = score
        if best is None:
            why["refused across the band too"] = why.get("refused across the band too", 0) + 1
        return best

    def _seen_right(
        self,
        region: ChangedRegion,
        right_changed: NDArray[np.uint8],
        inp: DetectionInput,
        depths: tuple[float, float],
    ) -> bool:
        """Whether the right image changed anywhere the region's top may appear: on its
        epipolar curve within the searched depths."""
        step = float(max(self.params.right_dilate_px, 1))
        curve = epipolar_segment_px(
            inp.calibration.left, inp.calibration.right, region.top_uv, depths, step
        )
        return any(
            _near_change(right_changed, (float(u), float(v)), self.params.right_dilate_px)
            for u, v in curve
        )

    def _grouped(
        self, regions: list[ChangedRegion], found: dict[int, list[tuple[Candidate, float]]]
    ) -> list[Candidate]:
        """The candidates, each with the group of its object (`object_groups`)."""
        ks = sorted(found)
        boxes = [regions[k].bbox_px for k in ks]
        roots = object_groups(
            boxes,
            [float(np.median([r for _, r in found[k]])) for k in ks],
            self.params.merge_gap_px,
            self.params.merge_range_fraction,
        )
        union: dict[int, tuple[float, float, float, float]] = {}
        for box, root in zip(boxes, roots, strict=True):
            a = union.get(root, tuple(float(v) for v in box))
            union[root] = (
                min(a[0], box[0]),
                min(a[1], box[1]),
                max(a[2], box[2]),
                max(a[3], box[3]),
            )
        return [
            replace(cand, group=f"baseline:{ks[root]}", region_left=union[root])
            for k, root in zip(ks, roots, strict=True)
            for cand, _ in found[k]
        ]
