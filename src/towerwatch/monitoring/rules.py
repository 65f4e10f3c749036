"""Pure alarm rules of one surveillance cycle: measured objects in, alarm decisions out.

No I/O, no database, no clock: the cycle passes in what it measured and gets back small frozen
dataclasses that map one to one onto the storage services (`ClearanceObservation` for
`upsert_clearance_alarm`, `DeviceDecision` for `upsert_device_alarm`).

The uncertainty rule (conservative comparison). Every clearance the geometry layer measures
carries a first-order 1-sigma value. The severity is decided on the *pessimistic* clearances

    distance_c = distance_m   - k * sigma_distance_m
    vertical_c = vertical_m   - k * sigma_vertical_m
    horizontal_c = max(horizontal_m - k * sigma_horizontal_m, 0)

with `k = RuleParams.k_sigma` (default 1.0: an object whose clearance is one sigma inside a
limit counts as inside). The vertical limits of the standards apply to objects *under* a
conductor; they are used only when `horizontal_c <= RuleParams.vertical_corridor_m` (default
3.0 m, an allowance for conductor blow-out); beside the line only the 3-D limits apply. The
stored `clearance_m` is the measured (best-estimate) 3-D distance; the conservative values are
kept in the `Decision` as the basis of the severity.

Trust: a measurement whose largest clearance sigma exceeds `RuleParams.max_sigma_m` (default
1.0 m) is refused unless that sigma cannot change the verdict: when its `clearance_bounds`
(per conductor, the smallest clearance components anywhere within `RuleParams.bound_sigmas`,
default 3, of the point, which the measuring stage computes for such points) are clear of
every limit, it is a trusted "clear" (a counter-jib 22 m from every conductor, 280 m out,
has a clearance sigma of 1.4 m and nothing to report). A measurement whose numbers are not
finite, whose covariance is not a finite symmetric PSD 3x3 matrix, or whose top point lies
clearly below the ground, is refused with a reason (`Refusal`): it is reported, never an
alarm. Its fingerprint is still "held" so that an untrustworthy cycle never counts towards
resolving an open alarm at that place.

Fingerprints: `clearance_fingerprint` (view + GCS ground cell of `cell_m`) with hysteresis: a
point near an already open alarm of the view (positions passed in as `known`), or near a point
placed earlier in the same cycle, takes that fingerprint, so measurement noise does not split
one object into two alarms. "Near" is within `snap_radius_m`, or within `snap_sigmas` of the
point's own ground covariance (capped at `snap_max_m`): a far point's depth scatters by metres
(the soak saw a crane jib 300 m out with sigma_y 6.5 m), and a fixed radius let it open a
second alarm while the first resolved under a standing crane. Points of one
`group` (one object, as its detector saw it) all take the fingerprint of the group's first
point.

Footprints: an alarm stores one position (its latest worst point), but an object measures
at different points from cycle to cycle (a crane's jib tip one cycle, only its hook block
ten metres away the next). `evaluate_cycle(footprints=...)` takes, per open alarm, a
`Footprint`: the ground points where earlier cycles measured its object and the object's
left-image boxes (`CycleResult.footprints` gives this cycle's). An alarming point near any
of those points is near that alarm (only alarming ones: a footprint never holds an alarm, so
a refused or clear point there cannot keep it from resolving). An alarming group none of
whose points comes near an open alarm takes the
alarm whose boxes its own box overlaps (by `region_overlap` of the smaller box) when one of
its points lies within `snap_max_m` of that alarm's points: the same object seen at a part
never measured before; one far in front of or behind it is another.

A cycle with any device fault yields no clearance decisions and must not be counted as a clear
cycle (`CycleResult.clearance_evaluated` is False).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from towerwatch.config.models import ThresholdsConfig
from towerwatch.geometry.conductor import Clearance
from towerwatch.storage.alarms import ClearanceObservation, clearance_fingerprint

Severity = Literal["notice", "warning", "critical"]
SEVERITIES: tuple[Severity, ...] = ("notice", "warning", "critical")
SEVERITY_RANK: dict[str, int] = {name: rank for rank, name in enumerate(SEVERITIES)}
_SEVERITY_BY_NAME: dict[str, Severity] = {name: name for name in SEVERITIES}

RefusalReason = Literal["non_finite", "bad_covariance", "sigma_too_large", "below_ground"]

DeviceCode = Literal["camera_offline", "camera_moved", "no_active_calibration", "view_obscured"]
DEVICE_CODES: tuple[DeviceCode, ...] = (
    "camera_offline",
    "camera_moved",
    "no_active_calibration",
    "view_obscured",
)
DEFAULT_DEVICE_SEVERITY: dict[str, Severity] = {
    "camera_offline": "critical",  # the view is blind
    "camera_moved": "warning",  # measurements withheld until the pose is restored
    "no_active_calibration": "warning",  # nothing can be measured until staff calibrate
    # In place but hidden (fog, a covered or dirty lens) for longer than a night: not a
    # fault of the cycle (it still runs), a sign someone should look.
    "view_obscured": "warning",
}


Box = tuple[float, float, float, float]  # u0, v0, u1, v1, left-image pixels


@dataclass(frozen=True)
class Footprint:
    """Where earlier cycles saw an open alarm's object: ground points (x, y), metres, and
    left-image boxes; the newest last. `heights_m` gives each point's z when every point's
    is known (else it is empty)."""

    points_xy: tuple[tuple[float, float], ...] = ()
    boxes_left: tuple[Box, ...] = ()
    heights_m: tuple[float, ...] = ()

    def extended(self, newer: Footprint, max_points: int, max_boxes: int) -> Footprint:
        """This footprint and a newer one, keeping the newest max_points and max_boxes."""
        keep = max_points > 0
        points = (self.points_xy + newer.points_xy)[-max_points:] if keep else ()
        boxes = (self.boxes_left + newer.boxes_left)[-max_boxes:] if max_boxes > 0 else ()
        heights: tuple[float, ...] = ()
        if keep and all(len(f.heights_m) == len(f.points_xy) for f in (self, newer)):
            heights = (self.heights_m + newer.heights_m)[-max_points:]
        return Footprint(points, boxes, heights)

    @property
    def points_gcs(self) -> tuple[tuple[float, ...], ...]:
        """The points as (x, y, z) when their heights are known, else as (x, y)."""
        if len(self.heights_m) != len(self.points_xy):
            return self.points_xy
        return tuple((x, y, z) for (x, y), z in zip(self.points_xy, self.heights_m, strict=True))


@dataclass(frozen=True)
class RuleParams:
    """Tunable constants of the clearance rules (metres, sigmas)."""

    k_sigma: float = 1.0  # sigmas subtracted from each clearance before comparing
    max_sigma_m: float = 1.0  # a clearance sigma above this: "cannot measure"
    cell_m: float = 2.0  # fingerprint ground cell
    snap_radius_m: float = 1.5  # hysteresis: reuse an open alarm's fingerprint within this
    snap_sigmas: float = 3.0  # ... or within this many of the point's ground sigmas
    snap_max_m: float = 20.0  # ... but never farther than this
    vertical_corridor_m: float = 3.0  # vertical limits apply within this horizontal offset
    below_ground_m: float = 1.0  # a top point lower than this below ground is refused
    region_overlap: float = 0.3  # a group's box over this share of an alarm's box: its object
    bound_sigmas: float = 3.0  # over max_sigma_m, still "clear" if clear this many sigmas out

    def __post_init__(self) -> None:
        checks = {
            "k_sigma": 0.0 <= self.k_sigma <= 10.0,
            "max_sigma_m": self.max_sigma_m > 0.0,
            "cell_m": self.cell_m > 0.0,
            "snap_radius_m": self.snap_radius_m >= 0.0,
            "snap_sigmas": self.snap_sigmas >= 0.0,
            "snap_max_m": self.snap_max_m >= self.snap_radius_m,
            "vertical_corridor_m": self.vertical_corridor_m >= 0.0,
            "below_ground_m": self.below_ground_m >= 0.0,
            "region_overlap": 0.0 < self.region_overlap <= 1.0,
            "bound_sigmas": self.k_sigma <= self.bound_sigmas <= 10.0,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ValueError(f"RuleParams.{name} out of range: {value!r}")


@dataclass(frozen=True, eq=False)
class MeasuredObject:
    """One object measured in a cycle: class, top point (GCS, m) with covariance, clearance."""

    object_class: str
    X_gcs: tuple[float, float, float]
    cov_gcs: ArrayLike  # 3x3 covariance of X_gcs, m^2
    clearance: Clearance  # to the nearest conductor, with sigmas
    height_m: float  # height of the top point above ground
    group: str | None = None  # points of one object (e.g. one changed region) share a group
    region_left: Box | None = None  # the object's left-image box (u0, v0, u1, v1), pixels
    # per conductor, the smallest clearance components within RuleParams.bound_sigmas of X_gcs
    # (no sigmas); the measuring stage computes them when a clearance sigma exceeds max_sigma_m
    clearance_bounds: tuple[Clearance, ...] = ()


@dataclass(frozen=True)
class Decision:
    """The verdict on one trusted measurement; `severity` None means "clear"."""

    view: str
    fingerprint: str
    object_class: str
    severity: Severity | None
    clearance_m: float  # measured 3-D distance to the nearest conductor
    vertical_m: float
    horizontal_m: float
    conservative_clearance_m: float  # clearance_m - k * sigma
    conservative_vertical_m: float  # vertical_m - k * sigma
    sigma_clearance_m: float
    sigma_vertical_m: float
    height_m: float
    position_gcs: tuple[float, float, float]
    conductor: str

    @property
    def alarms(self) -> bool:
        """True when this decision raises (or refreshes) a clearance alarm."""
        return self.severity is not None

    def to_observation(
        self,
        seen_at: datetime,
        snapshot_path: str | None = None,
        measurement_id: int | None = None,
    ) -> ClearanceObservation:
        """The storage DTO of an alarming decision; ValueError for a clear one."""
        if self.severity is None:
            raise ValueError(f"decision {self.fingerprint} is clear: no alarm to store")
        return ClearanceObservation(
            view=self.view,
            fingerprint=self.fingerprint,
            severity=self.severity,
            clearance_m=self.clearance_m,
            height_m=self.height_m,
            position_gcs=self.position_gcs,
            seen_at=seen_at,
            conductor=self.conductor,
            snapshot_path=snapshot_path,
            measurement_id=measurement_id,
        )


@dataclass(frozen=True)
class Refusal:
    """A measurement too uncertain (or malformed) to alarm on: reported, never an alarm."""

    view: str
    fingerprint: str | None  # None when the position itself is not finite
    object_class: str
    reason: RefusalReason
    detail: str


@dataclass(frozen=True)
class DeviceFault:
    """A fault the cycle ran into; `camera` is "left"/"right" or None for the view."""

    code: DeviceCode
    detail: str = ""
    camera: str | None = None


@dataclass(frozen=True)
class DeviceDecision:
    """A device alarm to open or refresh (`upsert_device_alarm(view, code, severity, ...)`)."""

    view: str
    code: DeviceCode
    severity: Severity
    message: str

    @property
    def fingerprint(self) -> str:
        """The fingerprint storage gives this device alarm."""
        return f"{self.view}:device:{self.code}"


@dataclass(frozen=True)
class CycleResult:
    """Everything the rules decided for one cycle of one view."""

    view: str
    clearance_evaluated: bool  # False for a faulted cycle: do not record a clear cycle
    decisions: tuple[Decision, ...] = ()
    refusals: tuple[Refusal, ...] = ()
    device: tuple[DeviceDecision, ...] = ()
    _held: frozenset[str] = field(default=frozenset(), repr=False)
    _points: tuple[tuple[str, tuple[float, float, float], Box | None], ...] = field(
        default=(), repr=False
    )
    # One verdict per object passed in, in order (the collapsed `decisions` lose which
    # object took which fingerprint).
    verdicts: tuple[Decision | Refusal, ...] = field(default=(), repr=False)

    @property
    def alarming(self) -> tuple[Decision, ...]:
        """Decisions that raise or refresh an alarm."""
        return tuple(d for d in self.decisions if d.alarms)

    @property
    def fingerprints_seen(self) -> frozenset[str]:
        """Fingerprints not to count as clear: alarming decisions and refused measurements."""
        return frozenset(d.fingerprint for d in self.alarming) | self._held

    @property
    def footprints(self) -> dict[str, Footprint]:
        """Per alarming fingerprint, where this cycle saw its object: the ground (x, y) of
        every trusted point (not the refused) under it, and their objects' boxes."""
        alarming = {d.fingerprint for d in self.alarming}
        points: dict[str, list[tuple[float, float, float]]] = {}
        boxes: dict[str, list[Box]] = {}
        for fingerprint, xyz, box in self._points:
            if fingerprint in alarming:
                points.setdefault(fingerprint, []).append(xyz)
                if box is not None and box not in boxes.setdefault(fingerprint, []):
                    boxes[fingerprint].append(box)
        return {
            fp: Footprint(
                tuple((x, y) for x, y, _ in xyz),
                tuple(boxes.get(fp, ())),
                tuple(z for _, _, z in xyz),
            )
            for fp, xyz in points.items()
        }

    def observations(self, seen_at: datetime) -> list[ClearanceObservation]:
        """Storage DTOs of the alarming decisions."""
        return [d.to_observation(seen_at) for d in self.alarming]


# ---------------------------------------------------------------- clearance rules


def conservative_severity(
    thresholds: ThresholdsConfig,
    object_class: str,
    clearance: Clearance,
    params: RuleParams = RuleParams(),  # noqa: B008 - frozen, immutable default
) -> Severity | None:
    """Severity of a clearance after subtracting k sigma from each component (see module doc).

    >>> from towerwatch.config.models import default_threshold_tree
    >>> t = ThresholdsConfig(**default_threshold_tree(220))
    >>> c = Clearance("A", 4.2, 20.0, 4.2, np.zeros(3), sigma_distance_m=0.3)
    >>> conservative_severity(t, "tree", c), conservative_severity(t, "tree", c, RuleParams(0.0))
    ('critical', 'warning')
    """
    k = params.k_sigma
    distance_c = clearance.distance_m - k * clearance.sigma_distance_m
    vertical_c = clearance.vertical_m - k * clearance.sigma_vertical_m
    horizontal_c = max(clearance.horizontal_m - k * clearance.sigma_horizontal_m, 0.0)
    if horizontal_c > params.vertical_corridor_m:
        vertical_c = math.inf  # beside the line: the vertical limits do not apply
    level = thresholds.for_class(object_class).severity(vertical_c, distance_c)
    if level is None:
        return None
    if level not in _SEVERITY_BY_NAME:
        raise ValueError(f"unknown severity {level!r} from thresholds")
    return _SEVERITY_BY_NAME[level]


def _ground_sigmas(d_xy: np.ndarray, cov_xy: np.ndarray | None) -> float:
    """How many sigmas of `cov_xy` (2x2, m^2) the ground offset `d_xy` is; inf if unknown."""
    if cov_xy is None:
        return math.inf
    try:
        solved = np.linalg.solve(cov_xy, d_xy)
    except np.linalg.LinAlgError:
        return math.inf
    m2 = float(d_xy @ solved)
    return math.sqrt(m2) if math.isfinite(m2) and m2 >= 0.0 else math.inf


Footprints = Mapping[str, Footprint]


def _snap_points(
    known: Mapping[str, tuple[float, float]] | None, footprints: Footprints | None
) -> list[tuple[str, tuple[float, float]]]:
    """(fingerprint, (x, y)) of every open alarm's position and its footprint's points."""
    points = list((known or {}).items())
    for fingerprint, footprint in (footprints or {}).items():
        if fingerprint in (known or {}):
            points.extend((fingerprint, (float(x), float(y))) for x, y in footprint.points_xy)
    return points


def box_overlap(a: Box, b: Box) -> float:
    """The intersection of two boxes over the smaller one's area (0-1)."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0 or h <= 0:
        return 0.0
    smaller = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return float(w * h / max(smaller, 1.0))


def _region_alarm(
    members: Sequence[MeasuredObject],
    known: Mapping[str, tuple[float, float]],
    footprints: Footprints,
    params: RuleParams,
) -> str | None:
    """The open alarm whose object a group is by its image box (see the module doc)."""
    boxes = {o.region_left for o in members if o.region_left is not None}
    xy = np.array([o.X_gcs[:2] for o in members], dtype=np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if not boxes or not len(xy):
        return None
    best: tuple[float, str] | None = None
    for fingerprint, footprint in footprints.items():
        if fingerprint not in known or not footprint.boxes_left:
            continue
        share = max(box_overlap(a, b) for a in boxes for b in footprint.boxes_left)
        theirs = np.array([known[fingerprint], *footprint.points_xy], dtype=np.float64)
        gap_m = float(np.min(np.linalg.norm(xy[:, None, :] - theirs[None, :, :], axis=2)))
        if share >= params.region_overlap and gap_m <= params.snap_max_m:
            if best is None or (share, fingerprint) > best:
                best = (share, fingerprint)
    return best[1] if best is not None else None


def assign_fingerprint(
    view: str,
    x_gcs: float,
    y_gcs: float,
    known: Mapping[str, tuple[float, float]] | None = None,
    params: RuleParams = RuleParams(),  # noqa: B008 - frozen, immutable default
    cov_xy_m2: ArrayLike | None = None,
    footprints: Footprints | None = None,
) -> str:
    """Fingerprint of a ground position: the nearest known one it may be, else its cell.

    A known position (an open alarm's, or a point of its footprint) is one it may be when it
    lies within `snap_radius_m`, or within `snap_sigmas` of the point's ground covariance
    `cov_xy_m2` (2x2) and `snap_max_m`.

    >>> assign_fingerprint("v", 4.1, 1.0)
    'v:clearance:2:0'
    >>> assign_fingerprint("v", 4.1, 1.0, known={"v:clearance:1:0": (3.9, 1.0)})
    'v:clearance:1:0'
    >>> far = {"v:clearance:1:0": (4.1, 6.0)}  # 5 m off in y, where sigma_y is 3 m
    >>> assign_fingerprint("v", 4.1, 1.0, far, cov_xy_m2=[[0.01, 0.0], [0.0, 9.0]])
    'v:clearance:1:0'
    """
    cov = None
    if cov_xy_m2 is not None:
        cov = np.asarray(cov_xy_m2, dtype=np.float64)
        cov = cov if cov.shape == (2, 2) and np.all(np.isfinite(cov)) else None
    best: tuple[float, float, str] | None = None  # (sigmas, metres, fingerprint)
    for fingerprint, (x, y) in _snap_points(known, footprints):
        d_xy = np.array([x - x_gcs, y - y_gcs])
        d = math.hypot(*d_xy)
        sigmas = _ground_sigmas(d_xy, cov)
        near = d <= params.snap_radius_m or (
            sigmas <= params.snap_sigmas and d <= params.snap_max_m
        )
        # Nearest in sigmas, so a point picks the alarm its own uncertainty favours.
        key = (min(sigmas, d / max(params.snap_radius_m, 1e-9)), d, fingerprint)
        if near and (best is None or key < best):
            best = key
    if best is not None:
        return best[2]
    return clearance_fingerprint(view, x_gcs, y_gcs, cell_m=params.cell_m)


def _cov_xy(obj: MeasuredObject) -> np.ndarray | None:
    cov = np.asarray(obj.cov_gcs, dtype=np.float64)
    return cov[:2, :2] if cov.shape == (3, 3) else None


def _clear_at_bound(obj: MeasuredObject, thresholds: ThresholdsConfig, params: RuleParams) -> bool:
    """Whether the object is clear of every limit anywhere within bound_sigmas of its point."""
    if not obj.clearance_bounds:
        return False
    for bound in obj.clearance_bounds:
        values = (bound.distance_m, bound.vertical_m, bound.horizontal_m)
        if not all(math.isfinite(float(v)) for v in values):
            return False
        if conservative_severity(thresholds, obj.object_class, bound, params) is not None:
            return False
    return True


def _refusal_reason(
    obj: MeasuredObject, thresholds: ThresholdsConfig, params: RuleParams
) -> tuple[RefusalReason, str] | None:
    c = obj.clearance
    values = (
        *obj.X_gcs,
        obj.height_m,
        c.distance_m,
        c.vertical_m,
        c.horizontal_m,
        c.sigma_distance_m,
        c.sigma_vertical_m,
        c.sigma_horizontal_m,
    )
    if not all(math.isfinite(float(v)) for v in values):
        return "non_finite", "position, height or clearance is NaN or infinite"
    cov = np.asarray(obj.cov_gcs, dtype=np.float64)
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return "bad_covariance", f"covariance must be a finite 3x3 matrix, got {cov.shape}"
    tol = 1e-9 * max(float(np.abs(cov).max()), 1e-300)
    if not np.allclose(cov, cov.T, rtol=0.0, atol=tol) or np.linalg.eigvalsh(cov).min() < -tol:
        return "bad_covariance", "covariance is not symmetric positive semi-definite"
    sigma = max(c.sigma_distance_m, c.sigma_vertical_m, c.sigma_horizontal_m)
    if sigma > params.max_sigma_m and not _clear_at_bound(obj, thresholds, params):
        detail = f"clearance sigma {sigma:.2f} m exceeds the {params.max_sigma_m:.2f} m limit"
        if obj.clearance_bounds:
            near = min(obj.clearance_bounds, key=lambda b: b.distance_m)
            detail += (
                f", and within {params.bound_sigmas:g} sigma the point may come within a limit "
                f"({near.distance_m:.1f} m from conductor {near.conductor})"
            )
        return "sigma_too_large", detail
    if obj.height_m < -params.below_ground_m:
        return "below_ground", f"top point {-obj.height_m:.2f} m below ground: a mismatch"
    return None


def decide_object(
    view: str,
    obj: MeasuredObject,
    thresholds: ThresholdsConfig,
    known: Mapping[str, tuple[float, float]] | None = None,
    params: RuleParams = RuleParams(),  # noqa: B008 - frozen, immutable default
    footprints: Footprints | None = None,
) -> Decision | Refusal:
    """The verdict on one measured object: a Decision, or a Refusal with its reason."""
    x, y, z = (float(v) for v in obj.X_gcs)
    finite_xy = math.isfinite(x) and math.isfinite(y)
    fingerprint = assign_fingerprint(view, x, y, known, params, _cov_xy(obj)) if finite_xy else None
    refused = _refusal_reason(obj, thresholds, params)
    if refused is not None:
        return Refusal(view, fingerprint, obj.object_class, refused[0], refused[1])
    assert fingerprint is not None  # finite positions pass _refusal_reason only
    c = obj.clearance
    k = params.k_sigma
    severity = conservative_severity(thresholds, obj.object_class, c, params)
    if severity is not None and footprints:
        # footprints keep an alarming part on its object's alarm; they never hold an alarm
        # (a refused or clear point near an old footprint must not keep it from resolving)
        fingerprint = assign_fingerprint(view, x, y, known, params, _cov_xy(obj), footprints)
    return Decision(
        view=view,
        fingerprint=fingerprint,
        object_class=obj.object_class,
        severity=severity,
        clearance_m=c.distance_m,
        vertical_m=c.vertical_m,
        horizontal_m=c.horizontal_m,
        conservative_clearance_m=c.distance_m - k * c.sigma_distance_m,
        conservative_vertical_m=c.vertical_m - k * c.sigma_vertical_m,
        sigma_clearance_m=c.sigma_distance_m,
        sigma_vertical_m=c.sigma_vertical_m,
        height_m=float(obj.height_m),
        position_gcs=(x, y, z),
        conductor=c.conductor,
    )


def _worse(a: Decision, b: Decision) -> Decision:
    """The more severe of two decisions on one fingerprint (then the smaller clearance)."""

    def key(d: Decision) -> tuple[int, float]:
        rank = SEVERITY_RANK[d.severity] if d.severity is not None else -1
        return (rank, -d.conservative_clearance_m)

    return a if key(a) >= key(b) else b


def _group_fingerprints(
    objects: Sequence[MeasuredObject],
    verdicts: list[Decision | Refusal],
    known: Mapping[str, tuple[float, float]],
    footprints: Footprints | None = None,
    params: RuleParams = RuleParams(),  # noqa: B008 - frozen, immutable default
) -> list[Decision | Refusal]:
    """One fingerprint per group: an open alarm a member snapped to, else the one its image
    box overlaps (`_region_alarm`), else its worst member's.

    The alarm stores its worst point, so next cycle the worst member snaps back to it even
    when the group's other points (or their order) change. A refused member that snapped
    still keeps the group on that alarm: the object is the same, only that point is doubtful.
    """
    chosen: dict[str, str] = {}
    for group in {o.group for o in objects if o.group is not None}:
        members = [v for o, v in zip(objects, verdicts, strict=True) if o.group == group]
        with_fp = [v for v in members if v.fingerprint is not None]
        if not with_fp:
            continue
        decisions = [v for v in with_fp if isinstance(v, Decision)]
        snapped = [v for v in decisions if v.fingerprint in known]
        snapped_refusals = [v for v in with_fp if v.fingerprint in known]
        if not snapped_refusals and footprints and any(v.alarms for v in decisions):
            mine = [o for o in objects if o.group == group]
            region = _region_alarm(mine, known, footprints, params)
            if region is not None:
                chosen[group] = region
                continue
        if snapped or (decisions and not snapped_refusals):
            best = min(snapped or decisions, key=lambda d: d.conservative_clearance_m)
            chosen[group] = best.fingerprint
        else:  # an open alarm only a refusal reached, or only refusals: hold that place
            fingerprint = (snapped_refusals or with_fp)[0].fingerprint
            assert fingerprint is not None
            chosen[group] = fingerprint
    return [
        replace(v, fingerprint=chosen[o.group])
        if o.group is not None and o.group in chosen and v.fingerprint is not None
        else v
        for o, v in zip(objects, verdicts, strict=True)
    ]


def evaluate_cycle(
    view: str,
    objects: Sequence[MeasuredObject],
    thresholds: ThresholdsConfig,
    *,
    faults: Iterable[DeviceFault] = (),
    known: Mapping[str, tuple[float, float]] | None = None,
    params: RuleParams = RuleParams(),  # noqa: B008 - frozen, immutable default
    footprints: Footprints | None = None,
) -> CycleResult:
    """All decisions of one cycle; with any device fault, device decisions only.

    `known` maps the fingerprints of the view's open clearance alarms to their ground (x, y);
    `footprints` adds, per open alarm, ground points its object was measured at before.
    Objects sharing a fingerprint in one cycle collapse into the worst decision.
    """
    fault_list = list(faults)
    if fault_list:
        return CycleResult(view, False, device=device_decisions(view, fault_list))
    known_now = dict(known or {})
    verdicts = [
        decide_object(view, obj, thresholds, known_now, params, footprints) for obj in objects
    ]
    verdicts = _group_fingerprints(objects, verdicts, known_now, footprints, params)
    by_fingerprint: dict[str, Decision] = {}
    refusals: list[Refusal] = []
    final: list[Decision | Refusal] = []
    points: list[tuple[str, tuple[float, float, float], Box | None]] = []
    placed = dict(known_now)  # grows with this cycle's points, so neighbours share a cell
    for obj, verdict in zip(objects, verdicts, strict=True):
        x, y = float(obj.X_gcs[0]), float(obj.X_gcs[1])
        if obj.group is None and verdict.fingerprint is not None:
            alarming = isinstance(verdict, Decision) and verdict.alarms
            fingerprint = assign_fingerprint(
                view, x, y, placed, params, _cov_xy(obj), footprints if alarming else None
            )
            verdict = replace(verdict, fingerprint=fingerprint)
            placed.setdefault(fingerprint, (x, y))
        final.append(verdict)
        if isinstance(verdict, Decision):
            points.append((verdict.fingerprint, (x, y, float(obj.X_gcs[2])), obj.region_left))
        if isinstance(verdict, Refusal):
            refusals.append(verdict)
            continue
        prev = by_fingerprint.get(verdict.fingerprint)
        by_fingerprint[verdict.fingerprint] = verdict if prev is None else _worse(prev, verdict)
    held = frozenset(r.fingerprint for r in refusals if r.fingerprint is not None)
    return CycleResult(
        view,
        True,
        decisions=tuple(by_fingerprint.values()),
        refusals=tuple(refusals),
        _held=held,
        _points=tuple(points),
        verdicts=tuple(final),
    )


# ---------------------------------------------------------------- device rules


def device_decisions(
    view: str,
    faults: Iterable[DeviceFault],
    severities: Mapping[str, Severity] = DEFAULT_DEVICE_SEVERITY,
) -> tuple[DeviceDecision, ...]:
    """One device decision per fault code (details of both cameras merged), in code order.

    >>> [d.fingerprint for d in device_decisions("v", [DeviceFault("camera_moved")])]
    ['v:device:camera_moved']
    """
    details: dict[str, list[str]] = {}
    for fault in faults:
        if fault.code not in DEVICE_CODES:
            raise ValueError(f"unknown device fault code {fault.code!r}")
        who = f"{fault.camera} camera" if fault.camera else f"view {view}"
        text = f"{who}: {fault.detail}" if fault.detail else who
        details.setdefault(fault.code, [])
        if text not in details[fault.code]:
            details[fault.code].append(text)
    return tuple(
        DeviceDecision(view, code, severities[code], f"{code}: " + "; ".join(details[code]))
        for code in DEVICE_CODES
        if code in details
    )


def resolved_device_codes(
    faults: Iterable[DeviceFault], checked: Iterable[str] | None = None
) -> frozenset[DeviceCode]:
    """Device codes that returned to normal: checked this cycle and not faulted.

    Without `checked`, a fault-free cycle verified every code and a faulted one none (a camera
    that is offline cannot show it has not moved).

    >>> sorted(resolved_device_codes([]))
    ['camera_moved', 'camera_offline', 'no_active_calibration', 'view_obscured']
    >>> sorted(resolved_device_codes([DeviceFault("camera_moved")], checked=["camera_offline"]))
    ['camera_offline']
    """
    faulted = {f.code for f in faults}
    if checked is None:
        return frozenset() if faulted else frozenset(DEVICE_CODES)
    checked_set = set(checked)
    return frozenset(c for c in DEVICE_CODES if c in checked_set and c not in faulted)
