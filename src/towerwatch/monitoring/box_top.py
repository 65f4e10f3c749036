"""The top of an object that an operator or an ML detector boxed, measured from its silhouette.

A box says where an object is, not which pixel is its top: the box's top centre is rarely
on the object, and matched along its epipolar line it gave 1 of 90 heights in the paper
scene (docs/benchmarks.md). So, per box:

1. the object is the changed region against the reference frame (registered to the capture)
   that covers most of the box in the left image;
2. its counterpart in the right image is the changed region whose top lies nearest the
   epipolar curve of the left region's top, within the corridor's depths;
3. each silhouette's top is fitted to hundredths of a pixel (`vision.silhouette`, one blur for
   the pair: the median of free fits), and the farther of its two top corners (the nearer
   one's top edge is often the object's front face) goes out with its right pixel.

A box where any step fails goes out as not measured, with the reason: never its top centre.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.survey import Side
from towerwatch.geometry.triangulation import triangulate
from towerwatch.monitoring.detector import Candidate, DetectionInput
from towerwatch.vision.change import ChangedRegion, changed_regions
from towerwatch.vision.epipolar import epipolar_segment_px
from towerwatch.vision.registration import rotation_homography
from towerwatch.vision.silhouette import SilhouetteTop, silhouette_top

Array = NDArray[np.float64]
Image = NDArray[np.uint8]
CORNERS = ("left", "right")  # a silhouette top's corners
SIDES: tuple[Side, ...] = ("left", "right")


@dataclass(frozen=True)
class BoxTopParams:
    """Tunables of `box_top`."""

    min_cover: float = 0.3  # share of the box the left region must cover
    max_across_px: float = 4.0  # right region's top from the left top's epipolar curve
    sigma_px: float = 0.15  # 1-sigma of a fitted silhouette corner (paper scene: ~0.1 px)


@dataclass(frozen=True, eq=False)
class PairTop:
    """An object's top from its silhouettes in both images (pixels; GCS metres)."""

    uv_left: tuple[float, float]
    uv_right: tuple[float, float]
    X_gcs: Array
    corner: str  # "left" or "right": the farther of the two top corners
    heights_m: dict[str, float]  # GCS z of both corners
    tops: tuple[SilhouetteTop, SilhouetteTop]


def vertical_slope(cam: Camera, X_gcs: Array) -> float:
    """du/dv of the GCS vertical through X_gcs in the camera's image."""
    a, b = project(cam, np.array([X_gcs, X_gcs - np.array([0.0, 0.0, 1.0])]))
    return float((b[0] - a[0]) / (b[1] - a[1]))


def pair_top(
    cal: StereoCalibration,
    references: tuple[Image, Image],
    currents: tuple[Image, Image],
    regions: tuple[ChangedRegion, ChangedRegion],
    sigma_px: float,
) -> PairTop:
    """The farther top corner of one object seen as `regions` (left, right) against the
    references (registered to the currents); SilhouetteRefused or InputError (ValueErrors)
    when a silhouette gives no trustworthy top."""
    rough = triangulate(cal, [regions[0].top_uv], [regions[1].top_uv], 1.0).X[0]
    slopes = [vertical_slope(cam, rough) for cam in (cal.left, cal.right)]
    sides = list(zip(references, currents, regions, slopes, strict=True))
    free = [silhouette_top(ref, cur, reg, s) for ref, cur, reg, s in sides]
    blur = float(np.median([b for t in free for b in t.blur_px]))
    tops = (
        silhouette_top(*sides[0], blur),
        silhouette_top(*sides[1], blur),
    )
    rec = triangulate(
        cal, [tops[0].corner(c) for c in CORNERS], [tops[1].corner(c) for c in CORNERS], sigma_px
    )
    ranges = np.linalg.norm(rec.X[:, :2] - cal.left.center_gcs[:2], axis=1)
    k = int(np.argmax(ranges))
    return PairTop(
        tops[0].corner(CORNERS[k]),
        tops[1].corner(CORNERS[k]),
        rec.X[k].copy(),
        CORNERS[k],
        {c: float(rec.X[i, 2]) for i, c in enumerate(CORNERS)},
        tops,
    )


def _cover(region: ChangedRegion, box: tuple[float, float, float, float]) -> float:
    """Share of the box (pixels) the region's mask covers."""
    h, w = region.mask.shape[:2]
    u0, v0 = max(int(box[0]), 0), max(int(box[1]), 0)
    u1, v1 = min(int(np.ceil(box[2])), w), min(int(np.ceil(box[3])), h)
    if u1 <= u0 or v1 <= v0:
        return 0.0
    return float(np.count_nonzero(region.mask[v0:v1, u0:u1])) / float((u1 - u0) * (v1 - v0))


def _across_px(curve: Array, uv: tuple[float, float]) -> float:
    """Distance (px) of uv from a sampled curve."""
    if len(curve) == 0:
        return float("inf")
    return float(np.min(np.linalg.norm(curve - np.asarray(uv), axis=1)))


def _registered(reference: Image, K: Array, R_delta: Array) -> Image:
    """The reference frame in the current frame's pixels (x_cur = H x_ref)."""
    h, w = reference.shape[:2]
    H = rotation_homography(K, R_delta)
    return np.asarray(cv2.warpPerspective(reference, H, (w, h), flags=cv2.INTER_LINEAR))


@dataclass(frozen=True, eq=False)
class PairChanges:
    """What a cycle's boxes share: each image's changed regions against its reference, and
    the references registered to the capture (computed once, not once per box)."""

    regions: tuple[list[ChangedRegion], list[ChangedRegion]]
    references: tuple[Image, Image]


def pair_changes(inp: DetectionInput) -> PairChanges:
    """The changed regions and registered references of the capture; ValueError when the
    frames cannot be compared."""
    eye = np.eye(3)
    R = {side: inp.R_delta.get(side, eye) for side in SIDES}
    images = (inp.pair.left.image, inp.pair.right.image)
    refs = [inp.references[side] for side in SIDES]
    regions = [
        changed_regions(ref.image, images[k], inp.calibration.camera(side).K, R[side])
        for k, (side, ref) in enumerate(zip(SIDES, refs, strict=True))
    ]
    registered = [
        _registered(ref.image, ref.camera.K, R[side]) for side, ref in zip(SIDES, refs, strict=True)
    ]
    return PairChanges((regions[0], regions[1]), (registered[0], registered[1]))


def box_tops(
    cands: list[Candidate], inp: DetectionInput, depth_range_m: tuple[float, float]
) -> list[Candidate]:
    """Each box without a point given its silhouette top (`box_top`), the others as they are;
    the capture's changes are computed once, and only when there is a box."""
    if not any(c.box_left is not None and c.uv_left is None for c in cands):
        return cands
    try:
        changes: PairChanges | str = pair_changes(inp)
    except ValueError as exc:
        changes = f"frames unusable ({exc})"
    out = []
    for c in cands:
        if c.box_left is None or c.uv_left is not None:
            out.append(c)
        elif isinstance(changes, str):
            out.append(dataclasses.replace(c, unmeasured=f"flagged box: {changes}"))
        else:
            out.append(box_top(c, inp, depth_range_m, changes))
    return out


def box_top(
    cand: Candidate,
    inp: DetectionInput,
    depth_range_m: tuple[float, float],
    changes: PairChanges,
    params: BoxTopParams | None = None,
) -> Candidate:
    """`cand` (a box, no point) with its object's silhouette top in both images, or marked
    unmeasured with the reason."""
    p = params if params is not None else BoxTopParams()
    box = cand.box_left
    assert box is not None
    cal = inp.calibration
    images = (inp.pair.left.image, inp.pair.right.image)

    def unmeasured(reason: str) -> Candidate:
        return dataclasses.replace(cand, unmeasured=f"flagged box: {reason}")

    found = changes.regions
    left = max(found[0], key=lambda r: _cover(r, box), default=None)
    if left is None or _cover(left, box) < p.min_cover:
        return unmeasured("nothing in it differs from the reference frame")
    curve = epipolar_segment_px(cal.left, cal.right, left.top_uv, depth_range_m, step_px=0.5)
    right = min(found[1], key=lambda r: _across_px(curve, r.top_uv), default=None)
    if right is None or _across_px(curve, right.top_uv) > p.max_across_px:
        return unmeasured("no changed region in the right image on its top's epipolar curve")
    try:
        top = pair_top(cal, changes.references, images, (left, right), p.sigma_px)
    except ValueError as exc:  # SilhouetteRefused, InputError
        return unmeasured(f"no trustworthy silhouette top ({exc})")
    return dataclasses.replace(  # a point now; the box stays as its object's region
        cand,
        uv_left=top.uv_left,
        box_left=None,
        uv_right=top.uv_right,
        sigma_px=p.sigma_px,
        region_left=cand.region_left if cand.region_left is not None else box,
    )
