"""`StereoDetector`: objects standing in the corridor, from dense stereo against a ground model.

Per cycle (see `vision.dense`, `vision.ground`, `vision.objects` for each step):

1. the ground model of the view is learned once from the calibration's reference pair (the
   clear corridor, the reference cameras) and cached until a different pair of
   `ReferenceFrame` objects arrives (0.3-0.5 s);
2. the current pair is rectified with the drift-corrected calibration at half size, only
   over the rectified region covering the corridor volume (the conductors' span within
   near-far, widened by `max_clearance_m`, from below the ground to `corridor_top_m` above
   the highest conductor), and cv2.StereoSGBM gives disparities from infinity to the
   corridor's near end (x `near_depth_factor`); they become GCS points;
3. the frame is refused (`FrameRefused`) when it cannot be trusted, see below;
4. points above the ground model (more than `GroundParams.threshold_m` = 2 m plus 3 sigma),
   inside the corridor's ranges and off the conductors' image band cluster into objects; an
   object farther than `max_clearance_m` from every conductor is not reported, nor is an
   object floating in front of a farther background or the sky (`DetectedObject.floating`)
   that no object standing on the ground holds up (one within `attach_m` in GCS whose top
   is not more than `attach_above_m` below the floating object): a lattice matched at the
   wrong period (a piece of a jib cut off by a conductor's band floats too, but beside its
   mast's top; a suspended load hangs under its jib). Something truly in the air (a
   balloon, a drone) that nothing holds up is dropped with the ghosts: the detector is for
   what stands;
5. per object, least clearance first, its top point and its point of least clearance are
   refined at full size with `vision.epipolar.match_along_epipolar` (drift-corrected cameras,
   depths within a few dense sigmas of the point's and the object's dense depth): the first
   of the point and its alternates that refines goes out with `uv_right` and `sigma_px`;
   see `StereoDetector._refine` for the steps (edge snapping of a top against the sky, a
   silhouette re-matched without the depth-edge check, inset points whose depth is
   transferred to the point, the top row placed by photo-consistency against textured
   ground). A transferred right pixel gets sigma_px >= `transfer_sigma_px`. When nothing
   refines (or the budget of `max_matches` matcher calls per cycle is spent), the point goes
   out without `uv_right`: the cycle's own matcher tries and, failing, records it as not
   measured (never a guess). When an object's points match elsewhere in the corridor (with
   every check) more often than at its dense depth, its dense depth is a mismatch (a
   repetitive lattice seen at the wrong period): all its points go out unrefined.

Candidates: `source="stereo"`, `group="stereo:<k>"` (k: object rank, least clearance first;
a held piece's candidates carry its holder's k, so the rules give the whole object one alarm),
`object_class` the rough shape guess of `vision.objects.guess_class` ("crane", "tree",
"other"), `score` the ZNCC of the refinement (None when not refined).

Refusals: `detect` raises `FrameRefused` (a ValueError, so the current cycle's
`run_detectors` records it among its detector errors: the cycle is "not_measured" and holds
every open alarm) with `reason` one of `REFUSAL_REASONS`:
- "dark": the left frame's mean grey level is below `min_mean_gray` (night);
- "low_texture": less than `min_textured_fraction` of the rectified corridor region is
  textured (fog, a blank, covered or defocused lens);
- "few_disparities": valid disparities over the region are fewer than `min_valid_ratio`
  times the reference pair's (fog, rain, glare, a changed view);
- "reference_unusable": the reference pair gives no ground model, or the corridor is not
  in the view.
The last refusal also stays in `StereoDetector.last_refusal` (None after a cycle that was
not refused); `last_objects`, `last_timings_s` and `last_region_px` describe the last cycle.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from towerwatch.capture.registration import ReferenceFrame
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, depth_m, project, rays_gcs
from towerwatch.geometry.conductor import Catenary
from towerwatch.monitoring.detector import Candidate, DetectionInput
from towerwatch.vision.dense import (
    DenseCloud,
    DenseParams,
    Rectification,
    Roi,
    dense_points,
    rectify,
    roi_of_points,
)
from towerwatch.vision.epipolar import (
    DEPTH_EDGE,
    OUT_OF_RANGE,
    EpipolarMatch,
    MatchParams,
    match_along_epipolar,
)
from towerwatch.vision.ground import GroundModel, GroundParams, fit_ground
from towerwatch.vision.objects import (
    DetectedObject,
    ObjectParams,
    ObjectPoint,
    Selection,
    base_xy,
    conductor_band,
    find_objects,
    object_mask,
    plain_above,
    point_at_depth,
    snap_top_edge,
    top_row_by_consistency,
)

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

DARK = "dark"
LOW_TEXTURE = "low_texture"
FEW_DISPARITIES = "few_disparities"
REFERENCE_UNUSABLE = "reference_unusable"
REFUSAL_REASONS = (DARK, LOW_TEXTURE, FEW_DISPARITIES, REFERENCE_UNUSABLE)


class FrameRefused(ValueError):
    """The detector cannot trust this frame (or its references): nothing was measured."""

    def __init__(self, view: str, reason: str, detail: str) -> None:
        self.view = view
        self.reason = reason
        self.detail = detail
        super().__init__(f"view {view}: stereo detector refused the frame ({reason}): {detail}")


@dataclass(frozen=True)
class StereoParams:
    """Tuning of `StereoDetector` (and of the vision steps it runs)."""

    max_clearance_m: float = 20.0  # objects farther than this from every conductor: not reported
    corridor_top_m: float = 15.0  # the region searched reaches this far above the conductors
    near_depth_factor: float = 0.9  # disparities reach depth corridor_near * this
    min_mean_gray: float = 25.0  # a darker left frame (mean grey level) is refused: night
    min_textured_fraction: float = 0.15  # of the region: less is fog or a blank frame
    min_valid_ratio: float = 0.5  # valid disparities, as a fraction of the reference pair's
    refine: bool = True  # refine the points at full size (uv_right given) ...
    refine_min_margin: float = 0.03  # ... within the dense depth * (1 -+ margin), margin the
    refine_k_sigma: float = 4.0  # larger of this and k x the dense depth's relative 1-sigma
    inset_px: float = 8.0  # refinement falls back to points this far inside the object ...
    inset_steps: int = 2  # ... this many of them
    transfer_sigma_px: float = 0.5  # floor of sigma_px for a right pixel transferred by depth
    max_matches: int = 60  # epipolar matches per cycle at most (objects nearest first)
    attach_m: float = 12.0  # a floating object this near a standing one is kept (a jib piece)
    attach_above_m: float = 1.5  # ... unless it floats higher than this above that one's top
    dense: DenseParams = field(default_factory=DenseParams)
    ground: GroundParams = field(default_factory=GroundParams)
    objects: ObjectParams = field(default_factory=ObjectParams)
    match: MatchParams = field(default_factory=MatchParams)

    def __post_init__(self) -> None:
        if not (self.max_clearance_m > 0 and self.corridor_top_m >= 0):
            raise ValueError("StereoParams: max_clearance_m must be > 0, corridor_top_m >= 0")
        if not 0 < self.near_depth_factor <= 1:
            raise ValueError("StereoParams.near_depth_factor must be in (0, 1]")
        if not (0 <= self.min_textured_fraction <= 1 and 0 <= self.min_valid_ratio <= 1):
            raise ValueError("StereoParams: fractions must lie in [0, 1]")
        if not (0 < self.refine_min_margin < 1 and self.refine_k_sigma > 0):
            raise ValueError("StereoParams: refine_min_margin in (0, 1), refine_k_sigma > 0")
        if not (self.attach_m >= 0 and self.attach_above_m >= 0):
            raise ValueError("StereoParams: attach_m and attach_above_m must be >= 0")


@dataclass(frozen=True, eq=False)
class ViewGround:
    """What the detector learned from one reference pair: ground, bounds, reference stats."""

    left: ReferenceFrame
    right: ReferenceFrame
    ground: GroundModel
    bounds_xy_m: tuple[float, float, float, float]
    valid_fraction: float  # of the reference pair's dense pass over its region
    n_points: int


def _gray(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if image.ndim == 2:
        return image
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


class StereoDetector:
    """Dense-stereo detector of objects in a view's corridor; see the module doc."""

    name = "stereo"

    def __init__(self, conductors: Sequence[Catenary], params: StereoParams | None = None) -> None:
        if not conductors:
            raise ValueError("StereoDetector needs the view's conductors")
        self.conductors = tuple(conductors)
        self.params = params if params is not None else StereoParams()
        self._lock = threading.Lock()
        self._ground: ViewGround | None = None
        self.last_refusal: FrameRefused | None = None
        self.last_objects: tuple[DetectedObject, ...] = ()
        self.last_timings_s: dict[str, float] = {}
        self.last_region_px: Roi | None = None  # rectified half-size region of the dense pass
        self._budget = 0
        self._tally = {"ok": 0, "elsewhere": 0, "probes": 0}
        self._corridor_depths = (1.0, 2.0)

    # --- geometry of the corridor ---------------------------------------------------------

    def ground_bounds_m(self, cal: StereoCalibration, near_m: float, far_m: float) -> Array:
        """(x0, x1, y0, y1), GCS m: the conductors within range, widened by max_clearance_m."""
        base = 0.5 * (cal.left.center_gcs[:2] + cal.right.center_gcs[:2])
        pts = np.vstack([c.sample(max(int(c.span_m), 2)) for c in self.conductors])
        r = np.hypot(*(pts[:, :2] - base).T)
        inside = pts[(r >= near_m) & (r <= far_m)]
        if inside.shape[0] == 0:
            raise ValueError(
                f"no conductor lies {near_m:.0f}-{far_m:.0f} m from the cameras: "
                "the corridor and the conductors do not agree"
            )
        pad = self.params.max_clearance_m + self.params.ground.cell_m
        lo, hi = inside[:, :2].min(axis=0) - pad, inside[:, :2].max(axis=0) + pad
        return np.array([lo[0], hi[0], lo[1], hi[1]])

    def _corridor_box(self, bounds: Array, z_lo: float) -> Array:
        """Sample points (N, 3) of the corridor volume: the bounds, ground to above the lines."""
        z_top = max(float(c.sample(64)[:, 2].max()) for c in self.conductors)
        z_hi = z_top + self.params.corridor_top_m
        xs = np.linspace(bounds[0], bounds[1], 9)
        ys = np.linspace(bounds[2], bounds[3], 33)
        zs = np.linspace(z_lo, z_hi, 9)
        g = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
        return g

    def _roi(self, rect: Rectification, box: Array, near_m: float, far_m: float) -> Roi | None:
        r = np.hypot(*(box[:, :2] - base_xy(rect)).T)
        return roi_of_points(rect, box[(r >= near_m) & (r <= far_m)], margin_px=16)

    def _dense(
        self,
        left: NDArray[np.uint8],
        right: NDArray[np.uint8],
        cam_left: Camera,
        cam_right: Camera,
        image_size: tuple[int, int],
        bounds: Array,
        z_lo: float,
        near_m: float,
        far_m: float,
    ) -> DenseCloud | None:
        p = self.params
        rect = rectify(cam_left, cam_right, image_size, p.dense.scale)
        roi = self._roi(rect, self._corridor_box(bounds, z_lo), near_m, far_m)
        if roi is None:
            return None
        return dense_points(left, right, rect, near_m * p.near_depth_factor, roi, p.dense)

    # --- the ground model, once per reference pair ----------------------------------------

    def ground_for(self, inp: DetectionInput) -> ViewGround:
        """The view's ground model from its reference pair (cached per pair of objects)."""
        refs = inp.references
        if "left" not in refs or "right" not in refs:
            raise ValueError(f"view {inp.view}: the stereo detector needs both reference frames")
        with self._lock:
            g = self._ground
            if g is not None and g.left is refs["left"] and g.right is refs["right"]:
                return g
            g = self._learn_ground(inp)
            self._ground = g
            return g

    def _learn_ground(self, inp: DetectionInput) -> ViewGround:
        p = self.params
        ref_l, ref_r = inp.references["left"], inp.references["right"]
        near, far = inp.corridor_near_m, inp.corridor_far_m
        bounds = self.ground_bounds_m(inp.calibration, near, far)
        w, h = inp.calibration.image_size
        t0 = time.perf_counter()
        cloud = self._dense(
            ref_l.image, ref_r.image, ref_l.camera, ref_r.camera, (w, h), bounds,
            -20.0, near, far,
        )  # fmt: skip
        if cloud is None:
            raise FrameRefused(inp.view, REFERENCE_UNUSABLE, "the corridor is not in the view")
        X = cloud.X_gcs[cloud.valid].astype(np.float64)
        r = np.hypot(*(X[:, :2] - base_xy(cloud.rect)).T)
        band = conductor_band(cloud.rect, cloud.roi_px, self.conductors, p.objects.band_px)
        off_band = ~band[cloud.valid]
        X = X[(r >= near) & (r <= far) & off_band]
        try:
            ground = fit_ground(X, (bounds[0], bounds[1], bounds[2], bounds[3]), p.ground)
        except ValueError as exc:
            raise FrameRefused(inp.view, REFERENCE_UNUSABLE, str(exc)) from None
        logger.info(
            "view %s: ground model from %d reference points, %.0f %% of cells with data, "
            "plane z = %.4f x + %.4f y + %.2f (%.2f s)",
            inp.view,
            X.shape[0],
            100 * ground.coverage,
            *ground.plane_abc,
            time.perf_counter() - t0,
        )
        b = (float(bounds[0]), float(bounds[1]), float(bounds[2]), float(bounds[3]))
        return ViewGround(ref_l, ref_r, ground, b, cloud.valid_fraction, int(X.shape[0]))

    # --- one cycle --------------------------------------------------------------------------

    def _check_frame(self, inp: DetectionInput, cloud: DenseCloud, vg: ViewGround) -> None:
        """FrameRefused when the frame cannot be trusted (night, fog, blank, few disparities)."""
        p = self.params
        left = _gray(inp.pair.left.image)
        mean = float(cv2.mean(left)[0])
        if mean < p.min_mean_gray:
            raise FrameRefused(
                inp.view, DARK, f"mean grey level {mean:.0f} < {p.min_mean_gray:.0f} (night?)"
            )
        tex = cloud.textured_fraction
        if tex < p.min_textured_fraction:
            raise FrameRefused(
                inp.view,
                LOW_TEXTURE,
                f"{100 * tex:.0f} % of the corridor region is textured, "
                f"{100 * p.min_textured_fraction:.0f} % needed (fog, a blank or covered lens?)",
            )
        need = p.min_valid_ratio * vg.valid_fraction
        if cloud.valid_fraction < need:
            raise FrameRefused(
                inp.view,
                FEW_DISPARITIES,
                f"{100 * cloud.valid_fraction:.0f} % valid disparities against "
                f"{100 * vg.valid_fraction:.0f} % in the reference pair "
                f"({100 * need:.0f} % needed)",
            )

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        """Candidates (left pixels, refined right pixels) of objects in the corridor."""
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        self.last_refusal = None
        self.last_objects = ()
        try:
            vg = self.ground_for(inp)
            timings["ground"] = time.perf_counter() - t0
            cands = self._detect(inp, vg, timings)
        except FrameRefused as exc:
            self.last_refusal = exc
            logger.warning("%s", exc)
            raise
        finally:
            timings["total"] = time.perf_counter() - t0
            self.last_timings_s = timings
        return cands

    def _detect(
        self, inp: DetectionInput, vg: ViewGround, timings: dict[str, float]
    ) -> list[Candidate]:
        p = self.params
        cal = inp.calibration
        near, far = inp.corridor_near_m, inp.corridor_far_m
        t = time.perf_counter()
        z_lo = float(np.min(vg.ground.height_m)) - 5.0
        bounds = np.asarray(vg.bounds_xy_m)
        cloud = self._dense(
            inp.pair.left.image, inp.pair.right.image, cal.left, cal.right, cal.image_size,
            bounds, z_lo, near, far,
        )  # fmt: skip
        if cloud is None:
            raise FrameRefused(inp.view, REFERENCE_UNUSABLE, "the corridor is not in the view")
        timings["dense"] = time.perf_counter() - t
        timings["sgbm"] = cloud.sgbm_s
        self.last_region_px = cloud.roi_px
        self._check_frame(inp, cloud, vg)
        t = time.perf_counter()
        sel: Selection = object_mask(
            cloud, vg.ground, self.conductors, (near, far), p.dense.sigma_disparity_px,
            p.objects, p.ground,
        )  # fmt: skip
        found = find_objects(cloud, sel, vg.ground, self.conductors, p.objects)
        kept, floating = _attach(found, p.attach_m, p.attach_above_m)
        if floating:
            logger.info(
                "view %s: stereo: %d floating objects dropped (dense mismatches): %s",
                inp.view,
                len(floating),
                ", ".join(f"{o.range_m:.0f} m, {o.clearance.distance_m:.1f} m" for o in floating),
            )
        near_line = [o for o in kept if o.clearance.distance_m <= p.max_clearance_m]
        renumbered = {o.index: k for k, o in enumerate(near_line)}
        objects = [
            replace(o, index=k, held_by=None if o.held_by is None else renumbered.get(o.held_by))
            for k, o in enumerate(near_line)
        ]
        self.last_objects = tuple(objects)
        timings["objects"] = time.perf_counter() - t
        t = time.perf_counter()
        out: list[Candidate] = []
        grays = (_gray(inp.pair.left.image), _gray(inp.pair.right.image))
        self._budget = p.max_matches
        self._corridor_depths = (near * p.near_depth_factor, far)
        n_refined = 0
        for k, obj in enumerate(objects):
            self._tally = {"ok": 0, "elsewhere": 0, "probes": 0}
            points = [
                (obj.top, obj.top_alternates, True),
                (obj.nearest, obj.nearest_alternates, False),
            ]
            if np.hypot(*np.subtract(obj.top.uv_left, obj.nearest.uv_left)) < 2.0:
                points = points[:1]  # the top is the nearest point
            mine = [self._candidate(grays, cal, obj, k, *pts) for pts in points]
            if self._tally["elsewhere"] > self._tally["ok"]:
                # its points match elsewhere in the corridor more often than at the dense
                # depth: a dense mismatch (a repetitive lattice); the cycle's matcher decides
                logger.info(
                    "view %s: stereo object %d: %d refinements place it away from its dense "
                    "depth %.0f m, %d at it; its points go out unrefined",
                    inp.view, k, self._tally["elsewhere"], obj.depth_m, self._tally["ok"],
                )  # fmt: skip
                mine = [replace(c, uv_right=None, score=None, sigma_px=None) for c in mine]
            n_refined += sum(c.uv_right is not None for c in mine)
            out.extend(mine)
        timings["refine"] = time.perf_counter() - t
        logger.info(
            "view %s: stereo: %d objects (%s), %d candidates (%d refined); %.0f %% valid "
            "disparities; kept %d px; %.2f s (SGBM %.2f s)",
            inp.view,
            len(objects),
            ", ".join(f"{o.object_class} {o.clearance.distance_m:.1f} m" for o in objects)
            or "none",
            len(out),
            n_refined,
            100 * cloud.valid_fraction,
            sel.stats.kept,
            sum(v for k, v in timings.items() if k in ("dense", "objects", "refine")),
            cloud.sgbm_s,
        )
        return out

    def _match(
        self,
        grays: tuple[NDArray[np.uint8], NDArray[np.uint8]],
        cal: StereoCalibration,
        uv: tuple[float, float],
        depths_m: tuple[float, float, float],
        params: MatchParams,
    ) -> EpipolarMatch | None:
        """One epipolar match between depths (lo, hi, relative margin); None over budget."""
        if self._budget <= 0:
            return None
        self._budget -= 1
        lo, hi, m = depths_m
        match = match_along_epipolar(
            grays[0], grays[1], uv, cal.left, cal.right, (lo * (1 - m), hi * (1 + m)), params
        )
        if match.uv_right is not None:
            self._tally["ok"] += 1
        elif match.reason.startswith(OUT_OF_RANGE) and self._tally["probes"] < 2:
            # does the point match, with every check, somewhere else in the corridor? (a
            # window seeing the far background through a lattice does not: no evidence)
            self._tally["probes"] += 1
            if self._budget > 0:
                self._budget -= 1
                probe = match_along_epipolar(
                    grays[0], grays[1], uv, cal.left, cal.right, self._corridor_depths, params
                )
                self._tally["elsewhere"] += probe.uv_right is not None
        return match

    def _refine(
        self,
        grays: tuple[NDArray[np.uint8], NDArray[np.uint8]],
        cal: StereoCalibration,
        pt: ObjectPoint,
        is_top: bool,
        inward: Array,
        z_obj_dense: float,
    ) -> tuple[tuple[float, float], tuple[float, float], float, float] | None:
        """(uv_left, uv_right, score, sigma_px) of a refined point, or None.

        1. A top is first moved onto the object's upper edge against a plain background.
        2. The point is matched (vision.epipolar defaults); accepted: done.
        3. Refused as straddling a depth edge (a silhouette: a smooth crown against textured
           ground is refused whichever side its centre lies), it is matched again with that
           check off; the depth range around the dense depth keeps the foreground's depth.
        4. Else points `inset_px` apart inside the object (down from a top, towards the
           object's centre from a nearest point) are matched, and the point's right pixel is
           transferred from the first accepted depth (its ray at that depth, projected).
        After 3 or 4 a top against a textured background (not plain) is placed on the row where the
        object begins (`vision.objects.top_row_by_consistency`) at that depth.
        """
        p = self.params
        z_pt = float(depth_m(cal.left, pt.X_gcs)[0])
        if not (math.isfinite(z_pt) and z_pt > 0):
            return None
        # the point's dense depth may be an outlier: search to the object's median depth too;
        # the margin follows the dense depth's noise (relative 1-sigma = sigma_d / d)
        rel = p.dense.sigma_disparity_px / max(pt.disparity_px, 1e-6)
        margin = min(max(p.refine_min_margin, p.refine_k_sigma * rel), 0.5)
        z = (min(z_pt, z_obj_dense), max(z_pt, z_obj_dense), margin)
        plain = is_top and plain_above(grays[0], pt.uv_left)
        uv = snap_top_edge(grays[0], pt.uv_left) if plain else pt.uv_left
        first = self._match(grays, cal, uv, z, p.match)
        if first is None:
            return None
        if first.uv_right is not None:
            return uv, first.uv_right, first.score, first.sigma_px
        found: tuple[EpipolarMatch, tuple[float, float]] | None = None
        if first.reason.startswith(DEPTH_EDGE):
            again = self._match(grays, cal, uv, z, replace(p.match, half_tol_px=0.0))
            if again is not None and again.uv_right is not None:
                found = (again, uv)
        k = 1
        while found is None and k <= p.inset_steps:
            uv_k = (uv[0] + k * p.inset_px * inward[0], uv[1] + k * p.inset_px * inward[1])
            m = self._match(grays, cal, uv_k, z, p.match)
            if m is None:
                return None
            if m.uv_right is not None:
                found = (m, uv_k)
            k += 1
        if found is None:
            return None
        match, uv_matched = found
        assert match.uv_right is not None
        z_obj = float(depth_m(cal.left, _midpoint(cal, uv_matched, match.uv_right))[0])
        sigma = max(match.sigma_px, p.transfer_sigma_px)
        if is_top and not plain:
            row = top_row_by_consistency(grays[0], grays[1], cal.left, cal.right, uv, z_obj)
            uv = row if row is not None else uv
        if uv == uv_matched:
            return uv, match.uv_right, match.score, match.sigma_px
        X = point_at_depth(cal.left, uv, z_obj)
        uv_r = project(cal.right, X)[0]
        return uv, (float(uv_r[0]), float(uv_r[1])), match.score, sigma

    def _candidate(
        self,
        grays: tuple[NDArray[np.uint8], NDArray[np.uint8]],
        cal: StereoCalibration,
        obj: DetectedObject,
        k: int,
        first: ObjectPoint,
        alternates: tuple[ObjectPoint, ...],
        is_top: bool,
    ) -> Candidate:
        """The first of a point and its alternates that refines (`_refine`), else the point."""
        p = self.params
        # a held piece is its holder's: one object, so one alarm (a crane's jib cut off its
        # mast by a gap in the dense match must not open a second alarm along the jib)
        group = f"stereo:{obj.held_by if obj.held_by is not None else k}"
        if p.refine:
            if is_top:
                inward = np.array([0.0, 1.0])
            else:
                c = np.array([0.5 * (obj.box_left[0] + obj.box_left[2]),
                              0.5 * (obj.box_left[1] + obj.box_left[3])])  # fmt: skip
                d = c - np.asarray(first.uv_left)
                n = float(np.hypot(*d))
                inward = d / n if n > 1.0 else np.array([0.0, 1.0])
            for pt in (first, *alternates):
                res = self._refine(grays, cal, pt, is_top, inward, obj.depth_m)
                if res is None:
                    if self._budget <= 0:
                        break
                    continue
                uv_l, uv_r, score, sigma = res
                return Candidate(
                    uv_left=uv_l,
                    uv_right=uv_r,
                    object_class=obj.object_class,
                    source="stereo",
                    score=score,
                    sigma_px=sigma,
                    group=group,
                    region_left=obj.box_left,
                )
        return Candidate(
            uv_left=first.uv_left,
            object_class=obj.object_class,
            source="stereo",
            group=group,
            region_left=obj.box_left,
        )


def _attach(
    objects: Sequence[DetectedObject], attach_m: float, above_m: float
) -> tuple[list[DetectedObject], list[DetectedObject]]:
    """(kept, dropped): a floating object is dropped unless a standing object holds it up,
    one within attach_m (GCS, m) whose top is no more than above_m below the floating
    object's lowest point. A held object is part of what holds it: it takes the nearest
    holder's class and index (`held_by`): a jib piece cut off its mast is the crane's,
    whatever its own shape.

    A piece of a jib the conductors' band (or a gap in the dense match) cut off floats too,
    but beside its mast's top; a load hangs below its jib. A lattice matched a period off
    floats in front of its own object, tens of metres away in range; range noise can bring it
    within attach_m of a standing tree, but it hangs in the air above that tree's top, which
    holds nothing there.
    """
    standing = [(o, cKDTree(o.sample_gcs)) for o in objects if not o.floating]
    kept: list[DetectedObject] = []
    dropped: list[DetectedObject] = []
    for o in objects:
        if not o.floating:
            kept.append(o)
            continue
        lowest_z = float(np.min(o.sample_gcs[:, 2]))
        gaps = [
            (float(np.min(tree.query(o.sample_gcs)[0])), s)
            for s, tree in standing
            if lowest_z <= float(s.top.X_gcs[2]) + above_m
        ]
        near = [gs for gs in gaps if gs[0] <= attach_m]
        if near:
            holder = min(near, key=lambda gs: gs[0])[1]
            kept.append(replace(o, object_class=holder.object_class, held_by=holder.index))
        else:
            dropped.append(o)
    return kept, dropped


def _midpoint(
    cal: StereoCalibration, uv_left: tuple[float, float], uv_right: tuple[float, float]
) -> Array:
    """The GCS point halfway between the closest points of two pixels' rays (metres)."""
    c1, c2 = cal.left.center_gcs, cal.right.center_gcs
    d1 = rays_gcs(cal.left, np.array([uv_left]))[0]
    d2 = rays_gcs(cal.right, np.array([uv_right]))[0]
    b = c2 - c1
    a11, a12, a22 = d1 @ d1, -(d1 @ d2), d2 @ d2
    det = a11 * a22 - a12 * a12
    if abs(det) < 1e-15:
        raise ArithmeticError("parallel rays: the pair cannot be triangulated")
    s = (b @ d1 * a22 - a12 * -(b @ d2)) / det
    t = (a11 * -(b @ d2) - a12 * (b @ d1)) / det
    out: Array = 0.5 * ((c1 + s * d1) + (c2 + t * d2))
    return out
