"""Objects standing in the corridor: above-ground dense points, clustered, measured roughly.

`object_mask` keeps the dense points (`vision.dense.DenseCloud`) worth clustering and says
why the others go:
- the sky and whatever the matcher could not trust: no valid disparity (textureless blocks,
  SGBM's uniqueness and left-right checks);
- the tower's own structure and anything else nearer than `near_m`, and the background
  beyond `far_m` (horizontal range from the cameras' base, metres);
- the conductors themselves: a band `band_px` (processing pixels) either side of each
  conductor's projection (the band in the rectified image is the band in the left image,
  resampled);
- the ground: points not above the ground model (`vision.ground.above_ground`).

`find_objects` clusters the kept pixels into 8-connected components of the rectified image
(after an opening that cuts one-pixel bridges and spurs), splits a component where its
points' ranges jump (a near object seen against a far one touches it in the image only),
then joins pieces of one object (a jib cut by a conductor's band, a lattice's gaps) whose
points come within `merge_m` of each other across the line of sight and in height, and
within the range tolerance along it (single linkage in GCS, range being stereo's noisy
direction), and drops objects of fewer than `min_pixels`. Per object: the top point (highest
GCS z, ranked at a robust 5 x 5 median disparity so that a thin member with too small a
disparity against the sky does not win) and the point of least 3-D clearance to the
conductors (a KD-tree of conductor samples every 0.25 m, then the exact clearance), each with
a few alternates (the next highest, the next nearest, a few pixels apart, none too near the
image edge to refine) for a caller whose refinement refuses the first; all mapped back to
full-size left-image pixels exactly (rectified ray -> left camera -> distortion -> K).

The class is a rough guess from shape, no more (see `guess_class`): "crane" for a tall
object that is slender (height >= 3 x width), narrow over most of its height (a mast under a
jib) or sparse in its image box, "tree" for a compact object (convex hull >= half its image
box) of tree-like proportions and height, "other" otherwise (boxes, vehicles, poles).

Helpers for full-size refinement of a top point: `snap_top_edge` moves it onto the upper
edge against a plain background (sky), `top_row_by_consistency` finds the first row that
belongs to the object at a known depth against a textured background, `point_at_depth`.

Arrays in, arrays out: no I/O, no logging.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from towerwatch.geometry.camera import Camera, normalized_from_pixels, project
from towerwatch.geometry.camera import depth_m as camera_depth_m
from towerwatch.geometry.conductor import Catenary, Clearance, nearest_clearance
from towerwatch.vision.dense import DenseCloud, Rectification, Roi
from towerwatch.vision.ground import GroundModel, GroundParams, above_ground

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

_SAMPLE_M = 0.25  # conductor sampling for the vectorised clearance search
_CLIP_PX = 1 << 20  # projected conductor points are clipped to this before drawing


@dataclass(frozen=True)
class ObjectParams:
    """Tuning of `object_mask` and `find_objects`."""

    band_px: int = 4  # half-width of the masked band around each conductor, processing px
    open_px: int = 3  # side of the opening that cuts one-pixel bridges (0: none)
    min_pixels: int = 25  # smaller objects are dropped (processing pixels) ...
    min_piece_pixels: int = 6  # ... but pieces this large may join into one
    merge_m: float = 3.0  # pieces this close (across the view, in z) belong to one object
    range_gap_m: float = 8.0  # a cluster splits where sorted ranges jump by more than this ...
    range_gap_fraction: float = 0.08  # ... or this fraction of the range
    alternates: int = 6  # extra points per kind (top, nearest) offered for refinement
    alternate_spacing_px: float = 2.0  # between alternates, processing pixels
    edge_margin_px: float = 12.0  # points this near the image edge (full size) are not offered
    max_objects: int = 32  # the largest this many clusters are measured
    float_m: float = 6.0  # an object whose lowest point is higher may be floating ...
    float_margin: float = 0.1  # ... if right below it the disparities are this much smaller
    float_valid_fraction: float = 0.2  # ... or fewer than this share of them is valid (sky)

    def __post_init__(self) -> None:
        if self.band_px < 0 or self.open_px < 0 or min(self.min_pixels, self.min_piece_pixels) < 1:
            raise ValueError("ObjectParams: band_px, open_px >= 0 and min_pixels >= 1")
        if self.merge_m < 0:
            raise ValueError(f"ObjectParams.merge_m must be >= 0, got {self.merge_m}")
        if self.range_gap_m <= 0 or self.range_gap_fraction < 0 or self.max_objects < 1:
            raise ValueError("ObjectParams: range_gap_m > 0, range_gap_fraction >= 0")


@dataclass(frozen=True, eq=False)
class MaskStats:
    """How many ROI pixels each exclusion removed (in this order), and how many were kept."""

    invalid: int  # no valid disparity (sky, textureless, refused by SGBM)
    out_of_range: int  # nearer than near_m (tower), beyond far_m, or off the ground grid
    conductor_band: int
    ground: int  # valid, in range, but not above the ground model
    kept: int


@dataclass(frozen=True, eq=False)
class Selection:
    """The kept pixels (ROI mask), their height above ground (m, NaN elsewhere), the stats."""

    mask: Mask
    height_above_m: NDArray[np.float32]
    stats: MaskStats


@dataclass(frozen=True, eq=False)
class ObjectPoint:
    """A point of an object: GCS (m), full-size left pixel, canvas pixel, disparity (px)."""

    X_gcs: Array
    uv_left: tuple[float, float]
    uv_rect: tuple[float, float]
    disparity_px: float


@dataclass(frozen=True, eq=False)
class DetectedObject:
    """One cluster of above-ground points and its rough measurements (GCS, metres)."""

    index: int
    n_pixels: int
    top: ObjectPoint  # highest z
    nearest: ObjectPoint  # least 3-D clearance to a conductor
    clearance: Clearance  # of `nearest`, exact (no covariance)
    top_alternates: tuple[ObjectPoint, ...]
    nearest_alternates: tuple[ObjectPoint, ...]
    range_m: float  # median horizontal range from the cameras' base
    depth_m: float  # median depth (left camera z) of its points
    height_m: float  # top z minus the ground under the top
    width_m: float  # extent across the line of sight (5-95 %)
    fill: float  # convex hull over the image box area
    box_left: tuple[float, float, float, float]  # u0, v0, u1, v1, full-size left pixels
    object_class: str
    floating: bool  # high above the ground with farther background or the sky right below
    # it: a dense mismatch (a lattice seen at the wrong period), a piece of a jib, or
    # something in the air
    sample_gcs: Array  # up to 256 of its GCS points (m), for distances between objects
    top_in_view: bool  # False: the object reaches the top edge of the image; its top is
    # the highest point seen, the object may be taller
    held_by: int | None = None  # floating: the index of the standing object holding it up
    # (set by the detector, which then counts both as one object)


def base_xy(rect: Rectification) -> Array:
    """The cameras' base: the mean of both optical centres' (x, y), GCS metres."""
    out: Array = 0.5 * (rect.left.center_gcs[:2] + rect.right.center_gcs[:2])
    return out


def conductor_band(
    rect: Rectification, roi: Roi, conductors: Sequence[Catenary], half_width_px: int
) -> Mask:
    """ROI mask of the band `half_width_px` either side of each conductor's projection."""
    u0, v0, u1, v1 = roi
    band = np.zeros((v1 - v0, u1 - u0), dtype=np.uint8)
    for cat in conductors:
        n = max(int(cat.span_m / 0.5), 64)
        uv, z = rect.rect_from_gcs(cat.sample(n))
        front = z > 1.0
        # draw each run of samples in front of the camera as one polyline
        edges = np.flatnonzero(np.diff(np.r_[0, front.astype(np.int8), 0]))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a < 2:
                continue
            pts = np.clip(uv[a:b] - [u0, v0], -_CLIP_PX, _CLIP_PX)
            cv2.polylines(
                band, [np.rint(pts).astype(np.int32).reshape(-1, 1, 2)], False, 1,
                thickness=2 * half_width_px + 1, lineType=cv2.LINE_8,
            )  # fmt: skip
    return band > 0


def object_mask(
    cloud: DenseCloud,
    ground: GroundModel,
    conductors: Sequence[Catenary],
    range_m: tuple[float, float],
    sigma_disparity_px: float,
    params: ObjectParams | None = None,
    ground_params: GroundParams | None = None,
) -> Selection:
    """The dense pixels standing above ground inside the corridor; see the module doc."""
    p = params if params is not None else ObjectParams()
    gp = ground_params if ground_params is not None else GroundParams()
    near_m, far_m = range_m
    valid = cloud.valid
    n_invalid = int(valid.size - valid.sum())
    X = cloud.X_gcs
    bx, by = base_xy(cloud.rect).astype(np.float32)
    with np.errstate(invalid="ignore"):
        r = np.hypot(X[..., 0] - bx, X[..., 1] - by)
        # the ground grid spans the conductors widened by the largest clearance reported
        x_lo, x_hi, y_lo, y_hi = ground.bounds_xy_m
        in_range = (r >= near_m) & (r <= far_m)
        in_range &= (X[..., 0] >= x_lo) & (X[..., 0] <= x_hi)
        in_range &= (X[..., 1] >= y_lo) & (X[..., 1] <= y_hi)
    n_range = int(valid.sum() - in_range.sum())
    band = conductor_band(cloud.rect, cloud.roi_px, conductors, p.band_px)
    keep = in_range & ~band
    n_band = int(in_range.sum() - keep.sum())
    n_before = int(keep.sum())
    # only points higher than the lowest ground plus the threshold can stand above it
    with np.errstate(invalid="ignore"):
        keep &= X[..., 2] > np.float32(float(ground.height_m.min()) + gp.threshold_m)
    height = np.full(valid.shape, np.nan, dtype=np.float32)
    rows, cols = np.nonzero(keep)
    if rows.size:
        res = above_ground(
            ground,
            X[rows, cols].astype(np.float64),
            cloud.rect.left.center_gcs,
            cloud.disparity_px[rows, cols].astype(np.float64),
            sigma_disparity_px,
            gp,
        )
        height[rows, cols] = res.height_m
        keep[rows[~res.above], cols[~res.above]] = False
    n_ground = int(n_before - keep.sum())
    stats = MaskStats(n_invalid, n_range, n_band, n_ground, int(keep.sum()))
    return Selection(keep, height, stats)


def guess_class(height_m: float, width_m: float, fill: float, narrow: float) -> str:
    """A rough class from shape: "crane", "tree" or "other" (see the module doc).

    `narrow` is the fraction of the object's height where it is narrower than 0.3 of its
    widest (a mast under a jib: most of it; a trunk under a crown: a third or less).

    >>> guess_class(22.0, 14.0, 0.5, 0.8), guess_class(10.0, 6.0, 0.7, 0.3)
    ('crane', 'tree')
    >>> guess_class(3.0, 7.0, 0.9, 0.0), guess_class(12.0, 0.4, 0.9, 0.0)
    ('other', 'crane')
    """
    slender = height_m >= 3.0 * max(width_m, 0.5)
    if height_m >= 10.0 and (slender or narrow >= 0.5 or fill < 0.35):
        return "crane"
    tree_like = 0.5 * width_m <= height_m <= 3.0 * width_m
    if fill >= 0.5 and narrow < 0.5 and 5.0 <= height_m <= 40.0 and tree_like:
        return "tree"
    return "other"


def _narrow_fraction(z: Array, lateral: Array, bin_m: float = 1.0) -> float:
    """Fraction of 1 m height bins where the object is narrower than 0.3 of its widest."""
    k = np.floor((z - z.min()) / bin_m).astype(np.intp)
    n = int(k.max()) + 1
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, k, lateral)
    np.maximum.at(hi, k, lateral)
    used = np.isfinite(lo)
    width = (hi - lo)[used]
    if width.size < 3 or not float(width.max()) > 0:
        return 0.0
    return float(np.mean(width < 0.3 * float(width.max())))


def _split_by_range(r: Array, p: ObjectParams, min_size: int) -> list[NDArray[np.intp]]:
    """Index groups (of at least min_size) of a cluster's points split where ranges jump."""
    order = np.argsort(r, kind="stable")
    rs = r[order]
    gaps = np.diff(rs) > np.maximum(p.range_gap_m, p.range_gap_fraction * rs[:-1])
    cuts = np.flatnonzero(gaps) + 1
    return [g for g in np.split(order, cuts) if g.size >= min_size]


def _pick(
    order: NDArray[np.intp], uv: Array, count: int, spacing_px: float, usable: Mask
) -> list[int]:
    """The first `count` usable indices of `order` at least `spacing_px` apart in the image.

    When none is usable (all too near the image edge to refine), the first ones are taken.
    """
    chosen: list[int] = []
    ok = order[usable[order]]
    for i in (ok if ok.size else order)[: 50 * count]:
        if all(float(np.hypot(*(uv[i] - uv[j]))) >= spacing_px for j in chosen):
            chosen.append(int(i))
            if len(chosen) == count:
                break
    return chosen


class _ConductorIndex:
    """Dense conductor samples in a KD-tree: approximate clearance of many points at once."""

    def __init__(self, conductors: Sequence[Catenary]) -> None:
        if not conductors:
            raise ValueError("no conductors given: clearance cannot be measured")
        pts = [c.sample(max(int(c.span_m / _SAMPLE_M), 2) + 1) for c in conductors]
        self.tree = cKDTree(np.vstack(pts))

    def distance_m(self, X: Array) -> Array:
        d, _ = self.tree.query(X)
        out: Array = np.asarray(d, dtype=np.float64)
        return out


def _range_key(r: Array, merge_m: float, p: ObjectParams) -> Array:
    """A monotonic map of range in which the range tolerance becomes merge_m everywhere.

    Its slope is merge_m / max(range_gap_m, range_gap_fraction * r): linear up to the range
    where the fraction takes over, logarithmic beyond.
    """
    if p.range_gap_fraction <= 0:
        out: Array = r * (merge_m / p.range_gap_m)
        return out
    r_star = p.range_gap_m / p.range_gap_fraction
    lin = r * (merge_m / p.range_gap_m)
    log = merge_m * (
        r_star / p.range_gap_m + np.log(np.maximum(r, 1e-9) / r_star) / p.range_gap_fraction
    )
    out = np.where(r <= r_star, lin, log)
    return out


def _merge_keys(X: Array, base: Array, merge_m: float, p: ObjectParams) -> Array:
    """Coordinates in which pieces of one object lie within merge_m of each other.

    (across the line of sight, z, range mapped by `_range_key`): range is the noisy direction
    of stereo, so pieces of one object may spread along it by the range tolerance.
    """
    rel = X[:, :2] - base
    r = np.hypot(rel[:, 0], rel[:, 1])
    theta = np.arctan2(rel[:, 0], rel[:, 1])
    return np.column_stack([theta * r, X[:, 2], _range_key(r, merge_m, p)])


def _voxels(keys: Array, size_m: float) -> Array:
    """One representative per occupied voxel of side size_m (fewer points for the merge)."""
    cells = np.floor(keys / size_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    out: Array = keys[np.sort(first)]
    return out


def _merged(pieces: list[NDArray[np.intp]], keys: list[Array], merge_m: float) -> list[list[int]]:
    """Groups of piece indices whose keys come within merge_m (single linkage)."""
    parent = list(range(len(pieces)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    if len(pieces) > 1 and merge_m > 0:
        reps = [_voxels(k, 0.5 * merge_m) for k in keys]
        owner = np.concatenate([np.full(len(r), i) for i, r in enumerate(reps)])
        pairs = cKDTree(np.vstack(reps)).query_pairs(merge_m, output_type="ndarray")
        for a, b in owner[pairs] if len(pairs) else []:
            ra, rb = root(int(a)), root(int(b))
            if ra != rb:
                parent[rb] = ra
    groups: dict[int, list[int]] = {}
    for i in range(len(pieces)):
        groups.setdefault(root(i), []).append(i)
    return list(groups.values())


def find_objects(
    cloud: DenseCloud,
    selection: Selection,
    ground: GroundModel,
    conductors: Sequence[Catenary],
    params: ObjectParams | None = None,
) -> list[DetectedObject]:
    """Objects of the selected pixels, nearest to a conductor first; see the module doc."""
    p = params if params is not None else ObjectParams()
    mask = selection.mask.astype(np.uint8)
    if p.open_px > 1:
        kernel = np.ones((p.open_px, p.open_px), dtype=np.uint8)
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel), dtype=np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return []
    base = base_xy(cloud.rect)
    rows_all, cols_all = np.nonzero(labels)
    lab_all = labels[rows_all, cols_all]
    order = np.argsort(lab_all, kind="stable")
    rows_all, cols_all, lab_all = rows_all[order], cols_all[order], lab_all[order]
    starts = np.searchsorted(lab_all, np.arange(n + 1))
    X_all = cloud.X_gcs[rows_all, cols_all].astype(np.float64)
    r_all = np.hypot(*(X_all[:, :2] - base).T)
    # pieces: components split where their ranges jump, then pieces of one object re-joined
    pieces: list[NDArray[np.intp]] = []
    for lab in range(1, n):
        if stats[lab, cv2.CC_STAT_AREA] < p.min_piece_pixels:
            continue
        idx = np.arange(starts[lab], starts[lab + 1])
        pieces += [idx[g] for g in _split_by_range(r_all[idx], p, p.min_piece_pixels)]
    if not pieces:
        return []
    keys = [_merge_keys(X_all[g], base, p.merge_m, p) for g in pieces]
    objects = [np.concatenate([pieces[i] for i in grp]) for grp in _merged(pieces, keys, p.merge_m)]
    objects = sorted((o for o in objects if o.size >= p.min_pixels), key=len, reverse=True)
    if not objects:
        return []
    index = _ConductorIndex(conductors)
    # the local median over the kept pixels only (the background behind must not count)
    d16 = np.where(mask > 0, np.rint(np.nan_to_num(cloud.disparity_px) * 16.0), 0.0)
    local = cv2.medianBlur(np.clip(d16, 0, 65535).astype(np.uint16), 5)
    local_disp = np.asarray(local, dtype=np.float32) / np.float32(16.0)
    found = [
        _measure(
            cloud,
            rows_all[o],
            cols_all[o],
            X_all[o],
            r_all[o],
            ground,
            index,
            conductors,
            p,
            local_disp,
            selection.height_above_m[rows_all[o], cols_all[o]],
        )
        for o in objects[: p.max_objects]
    ]
    found.sort(key=lambda o: o.clearance.distance_m)
    return [replace(o, index=k) for k, o in enumerate(found)]


def _filled_fraction(rows: NDArray[np.intp], cols: NDArray[np.intp]) -> float:
    """Area of the object's convex hull in the image over its image box area.

    A smooth crown has disparities only along its outline (often broken): its hull is a
    disc, 0.6-0.8 of its box; a crane's mast and jib make an L or T, about half or less.
    """
    pts = np.column_stack([cols, rows]).astype(np.int32).reshape(-1, 1, 2)
    hull = cv2.convexHull(pts)
    area = float(cv2.contourArea(hull)) + 0.5 * float(cv2.arcLength(hull, True)) + 1.0
    box = float((np.ptp(rows) + 1) * (np.ptp(cols) + 1))
    return min(area / box, 1.0)


def _floating(
    cloud: DenseCloud,
    rows: NDArray[np.intp],
    cols: NDArray[np.intp],
    disp: Array,
    lowest_m: float,
    p: ObjectParams,
) -> bool:
    """Whether an object hangs in the air in front of a farther background or the sky.

    Its lowest point stands more than `float_m` above the ground, and right below its lower
    edge in the image (2-8 px) the valid disparities are mostly smaller than its own (the
    background is farther), or hardly any is valid (the sky above the horizon): nothing
    nearer hides a support. A periodic structure matched at the wrong period makes such a
    ghost; a mast hidden by a nearer tree does not. An object cut off by the canvas's lower
    edge cannot be judged and is not floating.
    """
    if not lowest_m > p.float_m:
        return False
    h, _ = cloud.disparity_px.shape
    c0 = int(cols.min())
    bottom = np.full(int(cols.max()) - c0 + 1, -1, dtype=np.intp)
    np.maximum.at(bottom, cols - c0, rows)
    have = np.flatnonzero(bottom >= 0)
    below_r = (bottom[have][:, None] + np.arange(2, 9)[None, :]).ravel()
    below_c = np.repeat(have + c0, 7)
    inside = below_r < h
    if int(inside.sum()) < 10:
        return False
    d = cloud.disparity_px[below_r[inside], below_c[inside]]
    d = d[np.isfinite(d)]
    if d.size < p.float_valid_fraction * int(inside.sum()):
        return True  # the sky (or nothing matched) right below: no support is seen
    if d.size < 10:
        return False
    own = float(np.median(disp))
    return bool(np.mean(d < (1.0 - p.float_margin) * own) > 0.5)


def _measure(
    cloud: DenseCloud,
    rows: NDArray[np.intp],
    cols: NDArray[np.intp],
    X: Array,
    r: Array,
    ground: GroundModel,
    index: _ConductorIndex,
    conductors: Sequence[Catenary],
    p: ObjectParams,
    local_disp: NDArray[np.float32],
    height_above: NDArray[np.float32],
) -> DetectedObject:
    """Top, nearest point, extent and class of one cluster."""
    uv_rect = cloud.canvas_uv(rows, cols)
    uv_left = cloud.rect.left_pixels(uv_rect)
    disp = cloud.disparity_px[rows, cols].astype(np.float64)

    def point(i: int) -> ObjectPoint:
        return ObjectPoint(
            X[i].copy(),
            (float(uv_left[i, 0]), float(uv_left[i, 1])),
            (float(uv_rect[i, 0]), float(uv_rect[i, 1])),
            float(disp[i]),
        )

    k = p.alternates + 1
    w, h = cloud.rect.image_size_px
    m = p.edge_margin_px
    usable = (
        (uv_left[:, 0] >= m) & (uv_left[:, 0] <= w - 1 - m)
        & (uv_left[:, 1] >= m) & (uv_left[:, 1] <= h - 1 - m)
    )  # fmt: skip
    # rank heights at a robust disparity (the 5 x 5 median, else the object's median): a thin
    # member against the sky may get too small a disparity, which would lift its point
    C_z = float(cloud.rect.left.center_gcs[2])
    d_rob = local_disp[rows, cols].astype(np.float64)
    d_rob = np.where(d_rob > 0, d_rob, float(np.median(disp)))
    z_rank = C_z + (X[:, 2] - C_z) * disp / d_rob
    tops = _pick(np.argsort(-z_rank, kind="stable"), uv_rect, k, p.alternate_spacing_px, usable)
    dist = index.distance_m(X)
    nears = _pick(np.argsort(dist, kind="stable"), uv_rect, k, p.alternate_spacing_px, usable)
    top, nearest = point(tops[0]), point(nears[0])
    clearance = nearest_clearance(conductors, nearest.X_gcs)
    height_m = float(X[tops[0], 2] - ground.height_at(X[tops[0] : tops[0] + 1, :2])[0])
    # extent across the line of sight: horizontal, perpendicular to the mean viewing direction
    base = base_xy(cloud.rect)
    view = np.mean(X[:, :2] - base, axis=0)
    across = np.array([-view[1], view[0]]) / max(float(np.hypot(*view)), 1e-9)
    lateral = (X[:, :2] - base) @ across
    width_m = float(np.percentile(lateral, 95) - np.percentile(lateral, 5))
    fill = _filled_fraction(rows, cols)
    lo, hi = uv_left.min(axis=0), uv_left.max(axis=0)
    return DetectedObject(
        0,
        int(rows.size),
        top,
        nearest,
        clearance,
        tuple(point(i) for i in tops[1:]),
        tuple(point(i) for i in nears[1:]),
        float(np.median(r)),
        float(np.median(camera_depth_m(cloud.rect.left, X))),
        height_m,
        width_m,
        fill,
        (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        guess_class(height_m, width_m, fill, _narrow_fraction(X[:, 2], lateral)),
        _floating(cloud, rows, cols, disp, float(np.nanmin(height_above)), p),
        X[:: max(1, X.shape[0] // 256)][:256].copy(),
        bool(lo[1] >= m),
    )


def _column_profile(
    gray: NDArray[np.uint8], uv: tuple[float, float], search_px: int, background_rows: int
) -> Array | None:
    """Mean of a 3-pixel-wide column from search_px + background_rows above uv to search_px
    below (None near the image edge)."""
    h, w = gray.shape
    u, v = int(round(uv[0])), int(round(uv[1]))
    top = v - search_px - background_rows
    if u < 1 or u > w - 2 or top < 0 or v + search_px >= h:
        return None
    out: Array = gray[top : v + search_px + 1, u - 1 : u + 2].astype(np.float64).mean(axis=1)
    return out


def plain_above(
    gray: NDArray[np.uint8],
    uv: tuple[float, float],
    search_px: int = 6,
    background_rows: int = 4,
    noise_gray: float = 1.3,
) -> bool:
    """Whether the background rows above a top point are plain (sky): a spread of at most
    6 x the noise (grey levels) over `background_rows` rows, `search_px` above uv."""
    profile = _column_profile(gray, uv, search_px, background_rows)
    if profile is None:
        return False
    return float(np.ptp(profile[:background_rows])) <= 6.0 * max(noise_gray, 1.0)


def snap_top_edge(
    gray: NDArray[np.uint8],
    uv: tuple[float, float],
    search_px: int = 6,
    background_rows: int = 4,
    noise_gray: float = 1.3,
    k_noise: float = 5.0,
) -> tuple[float, float]:
    """The top point of an object moved onto its upper edge against a plain background.

    The dense pass works at reduced size and its blocks fatten objects, so its top pixel may
    lie a few full-size pixels above the object. Down a 3-pixel-wide column from `search_px`
    above `uv` (full-size left pixels), the first row differing from the background (the
    mean of the `background_rows` rows above the search, which must be plain, see
    `plain_above`) by more than `k_noise` times the column-mean noise is the edge. Without a
    plain background or a clear edge within +-search_px, `uv` is returned.

    >>> img = np.full((40, 40), 200, np.uint8); img[20:, 18:23] = 90
    >>> snap_top_edge(img, (20.0, 16.0))
    (20.0, 20.0)
    """
    profile = _column_profile(gray, uv, search_px, background_rows)
    if profile is None or not plain_above(gray, uv, search_px, background_rows, noise_gray):
        return uv
    level = float(profile[:background_rows].mean())
    diff = np.abs(profile[background_rows:] - level)
    hit = np.flatnonzero(diff > k_noise * max(noise_gray / np.sqrt(3.0), 0.5))
    if hit.size == 0:
        return uv
    return (float(uv[0]), float(int(round(uv[1])) - search_px + int(hit[0])))


def point_at_depth(cam: Camera, uv: tuple[float, float], depth_m: float) -> Array:
    """The GCS point (3,) seen at pixel uv (full size) at depth `depth_m` (camera z, m)."""
    xn = normalized_from_pixels(cam, np.array([uv], dtype=np.float64))[0]
    x_cam = np.array([xn[0], xn[1], 1.0]) * depth_m
    out: Array = cam.R.T @ (x_cam - cam.t)
    return out


def _strip_sad(
    left: NDArray[np.float32],
    right: NDArray[np.float32],
    cam_left: Camera,
    cam_right: Camera,
    us: Array,
    v: float,
    inv_depths: Array,
) -> Array:
    """Mean |left - right| of a row strip of left pixels (us, v) at each inverse depth (K,)."""
    xn = normalized_from_pixels(cam_left, np.column_stack([us, np.full(us.shape, v)]))
    rays = np.column_stack([xn, np.ones(len(us))])  # camera frame, depth 1
    X = (rays[None, :, :] / inv_depths[:, None, None] - cam_left.t) @ cam_left.R  # (K, n, 3)
    uv_r = project(cam_right, X.reshape(-1, 3)).astype(np.float32)
    vals = cv2.remap(
        right, uv_r[:, 0].reshape(1, -1), uv_r[:, 1].reshape(1, -1), cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    row = cv2.remap(
        left, us.astype(np.float32).reshape(1, -1), np.full((1, len(us)), v, np.float32),
        cv2.INTER_LINEAR,
    )  # fmt: skip
    diff = np.abs(np.asarray(vals).reshape(len(inv_depths), len(us)) - np.asarray(row))
    out: Array = diff.mean(axis=1).astype(np.float64)
    return out


def top_row_by_consistency(
    left_gray: NDArray[np.uint8],
    right_gray: NDArray[np.uint8],
    cam_left: Camera,
    cam_right: Camera,
    uv_top: tuple[float, float],
    depth_m: float,
    search_px: int = 6,
    half_width_px: int = 7,
    margin_gray: float = 1.0,
) -> tuple[float, float] | None:
    """The object's top row near uv_top (full size) by photo-consistency at its depth (m).

    For an object standing against a textured background, a row strip of the left image
    around uv_top belongs to the object when it matches the right image at the object's
    depth better (by `margin_gray`) than at any depth behind it (the background). The first
    row from `search_px` above uv_top that does so, with the row below, is the top; None
    when no row within +-search_px does (the caller keeps its point).
    """
    h, w = left_gray.shape
    u, v0 = float(uv_top[0]), int(round(uv_top[1]))
    if not (half_width_px + 1 <= u <= w - half_width_px - 2):
        return None
    if v0 - search_px < 0 or v0 + search_px + 1 >= h or not depth_m > 0:
        return None
    left = left_gray.astype(np.float32)
    right = right_gray.astype(np.float32)
    us = u + np.arange(-half_width_px, half_width_px + 1, dtype=np.float64)
    inv_obj = np.array([1.0 / depth_m])
    inv_bg = np.linspace(1.0 / (1.15 * depth_m), 1e-4, 24)
    is_obj = []
    for v in range(v0 - search_px, v0 + search_px + 2):
        sad_obj = _strip_sad(left, right, cam_left, cam_right, us, float(v), inv_obj)[0]
        sad_bg = float(_strip_sad(left, right, cam_left, cam_right, us, float(v), inv_bg).min())
        is_obj.append(sad_obj + margin_gray < sad_bg)
    for k in range(len(is_obj) - 1):
        if is_obj[k] and is_obj[k + 1]:
            return (u, float(v0 - search_px + k))
    return None
