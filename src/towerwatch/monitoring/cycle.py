"""One surveillance cycle of one view: presets, pair, registration, detection, rules, storage.

`run_cycle` goes through the stages of DESIGN.md and times each (`stage_timings_s`: "ptz",
"capture", "preprocess", "registration", "detection", "measurement", "rules", "snapshot",
"storage"; a stage that did not run is absent, "preprocess" runs only when the view's
`[views.preprocess]` is on: see `_Run.process_burst`; "confirmation" runs when an automatic
detector's alarming point needs a second pair: see `ConfirmParams`). The cycle row is
committed first ("running"), so a crash leaves a row the daemon marks interrupted at
restart; everything the cycle found is written at the end in one transaction, so a cycle is
never half-written.

Fault mapping (`rules.DeviceFault`; the cycle then measures nothing, counts no clear cycle):
- no active calibration -> "no_active_calibration" (the cameras are not moved);
- a device error on goto or while polling the pose (unreachable, timeout, auth, refused ...)
  or a preset id the adapter refuses -> "camera_offline";
- the dome settled away from the calibration's recorded pose (`PresetNotReached`, settled) ->
  "camera_moved"; still moving when the move timeout ends -> "camera_offline": the camera
  answers but does not carry out the command (PTZ not under our control, e.g. manual
  operation or a mechanical fault), and the view stays blind until someone looks;
- no pair (stream down, stalled, frozen, skew too large), also on any pair of a
  pre-processing burst -> "camera_offline" of that camera;
- a burst none of whose frames but the first registers to it, one refused for moving (the
  picture moves while the PTZ reports still) -> "camera_moved";
- registration refused (`CameraMoved`: the rotation measured beyond the drift limit, or the
  view no longer matches its reference) -> "camera_moved".
Not a fault: a frame that does not register but whose view is in place, or shows nothing
(`ViewObscured`: rain, fog, night) is "not_measured" with the reason; no device alarm opens,
camera_moved is not resolved by it, and every open clearance alarm is held.
A detector raising an expected error is logged and recorded and the others still run; the
cycle is then "not_measured" (unless it alarms) and counts as clear for no open alarm.

Clear cycles: a fault-free cycle counts as clear for an open clearance alarm only when nothing
it saw may be that alarm's object: alarming and refused measurements hold their fingerprints
(rules), a candidate that could not be measured holds it when it lies within
`CycleParams.hold_radius_px` of the vertical of the alarm's position or of a point of its
footprint in the left image, or when its object's box overlaps one of the footprint's boxes
(`measure.held_by_unmeasured`), and a failed detector holds them all. A point the
confirmation dropped (`ConfirmParams`: not found again on a second pair) holds only the open
alarm it would have refreshed: a rain streak beside a crane that left must not keep its
alarm open.

Shutdown: the event is checked between stages (and while waiting for a preset); set before
the final transaction, the cycle is finished "interrupted" with no alarm written.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.capture.errors import CaptureError
from towerwatch.capture.pair import FramePair, PairGrabber
from towerwatch.capture.registration import CameraMoved, ReferenceFrame, ViewObscured, reregister
from towerwatch.config.models import PreprocessConfig, ThresholdsConfig, ViewConfig
from towerwatch.devices.base import PTZCamera, PTZPosition, PTZStatus
from towerwatch.devices.errors import DeviceError
from towerwatch.devices.verify import PresetNotReached, wait_for_preset
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.relative_orientation import RelativeOrientation
from towerwatch.geometry.survey import SIDES, Side
from towerwatch.monitoring.box_top import box_tops
from towerwatch.monitoring.detector import Candidate, DetectionInput, Detector
from towerwatch.monitoring.measure import (
    Measured,
    NotMeasured,
    depth_range_m,
    held_by_unmeasured,
    measure_candidates,
    measurement_record,
    run_detectors,
    unmeasured_notes,
)
from towerwatch.monitoring.orientation import ReferenceOrientationParams, orient_on_references
from towerwatch.monitoring.rules import (
    DEVICE_CODES,
    CycleResult,
    Decision,
    DeviceCode,
    DeviceDecision,
    DeviceFault,
    Footprint,
    Refusal,
    RuleParams,
    device_decisions,
    evaluate_cycle,
    resolved_device_codes,
)
from towerwatch.monitoring.snapshot import SnapshotError, annotate_fig17, write_snapshot
from towerwatch.storage import alarms as alarm_store
from towerwatch.storage import calibrations as calibration_store
from towerwatch.storage import cycles as cycle_store
from towerwatch.storage.forward import (
    CycleReport,
    DeviceAlarmRecord,
    ObservedAlarm,
    StoreAndForward,
    database_unavailable,
)
from towerwatch.vision.epipolar import MatchParams
from towerwatch.vision.preprocess import (
    AverageParams,
    DenoiseParams,
    PreprocessParams,
    PreprocessResult,
    preprocess,
)
from towerwatch.vision.registration import RegistrationParams

logger = logging.getLogger(__name__)

# The keys of stage_timings_s, in order (a stage that did not run is absent; "preprocess"
# runs only when the view's pre-processing is on).
STAGES: tuple[str, ...] = (
    *("ptz", "capture", "preprocess", "registration", "detection"),
    *("measurement", "rules", "confirmation", "snapshot", "storage"),
)
_MAX_FAULT_TEXT = 2000
FOOTPRINT_POINTS = 64  # per open alarm: about a dozen cycles of an object's points
FOOTPRINT_BOXES = 8  # ... and its latest boxes in the left image
# The next pair of a burst: frames newer than the previous pair's newer frame by this much.
_NEXT_FRAME_S = 1e-3


@dataclass(frozen=True)
class Preprocessing:
    """The capture's pre-processing (`vision.preprocess`): `frames` synchronized pairs grabbed
    in a row, each camera's burst made into one image by `params` (see `preprocessing_of`)."""

    frames: int = 1  # 1 (and neither defog nor denoise): the first pair as grabbed
    params: PreprocessParams = PreprocessParams()  # anti-shake + clipped averaging

    def __post_init__(self) -> None:
        if not 1 <= self.frames <= 64:
            raise ValueError(f"Preprocessing.frames must be 1..64, got {self.frames!r}")

    @property
    def enabled(self) -> bool:
        """Whether the pair is changed at all."""
        return self.frames > 1 or self.params.defog or self.params.denoise


def preprocessing_of(cfg: PreprocessConfig) -> Preprocessing:
    """A view's `[views.preprocess]` table as the cycle's Preprocessing."""
    return Preprocessing(
        frames=cfg.frames,
        params=PreprocessParams(
            average_frames=True,
            anti_shake=cfg.anti_shake,
            defog=cfg.defog,
            denoise=cfg.denoise != "off",
            average=AverageParams(method=cfg.average),
            noise=DenoiseParams(method="nlm" if cfg.denoise == "nlm" else "bilateral"),
        ),
    )


@dataclass(frozen=True)
class Preprocessed:
    """What pre-processing made of one camera's burst (`CycleOutcome.preprocessed`)."""

    frames: int  # grabbed
    used: tuple[int, ...]  # burst indices averaged into the image (0: the first pair's frame)
    refused: tuple[tuple[int, str], ...]  # (index, reason) left out by anti-shake
    noise_sigma: float  # estimated sensor noise of one frame, grey levels
    output_noise_sigma: float  # expected noise of the image (before denoise)
    moved: tuple[int, ...] = ()  # refused indices whose shift exceeded max_shift_px
    note: str | None = None  # why the first frame went out unprocessed, when it did

    def to_record(self) -> dict[str, Any]:
        """The side's entry of the cycle row's `preprocess` column (plain JSON)."""
        return {
            "frames": int(self.frames),
            "used": [int(i) for i in self.used],
            "refused": [{"index": int(i), "reason": str(r)} for i, r in self.refused],
            "moved": [int(i) for i in self.moved],
            "note": self.note,
        }


@dataclass(frozen=True)
class ConfirmParams:
    """An alarming point of an automatic detector that no earlier cycle vouches for is
    confirmed on a second pair.

    Rain, snow, insects and birds are in one pair and gone from the next: drops near the
    lens are bright streaks that differ between the cameras, and dense stereo pairs some of
    them into "objects" near the conductors (critical alarms from light rain, without this).
    An object that stands is found again where it was: a measured point of the second pair
    within `max_gcs_m` (or `sigma_k` combined sigmas) in GCS and `max_left_px` in the left
    image. Only candidates of the detectors re-run are confirmed (operator and ML flags are
    not). A point that opens a new alarm is a suspect; so is one that refreshes an open
    alarm away from where its object was measured: farther than `max_gcs_m`, and than
    `sigma_k` sigmas of its covariance doubled, from every point of the alarm's footprint
    (in 3-D; a streak inside an open alarm's region refreshed it unconfirmed in 6 of 75
    light-rain cycles while only new alarms were confirmed). The object, not the point,
    vouches: a tree's dense-stereo top wanders over its crown from pair to pair, and stays
    on its footprint.
    """

    delay_s: float = 0.15  # the second pair is grabbed at least this long after the first
    max_gcs_m: float = 1.0
    sigma_k: float = 3.0
    max_left_px: float = 12.0
    detectors: tuple[str, ...] = ("stereo", "baseline")


@dataclass(frozen=True)
class CycleParams:
    """Tunables of one cycle; the defaults suit the DS-2DE4220IW-D pair at zoom 3."""

    preset_tolerance_deg: float = 0.5  # = RegistrationParams.max_angle_deg: beyond, it moved
    zoom_tolerance: float = 0.15  # zoom factor
    # The pose must be still this long before frames count; keep it above the stream's
    # latency, so a frame arriving after verification was captured while still.
    settle_s: float = 0.5
    move_timeout_s: float = 30.0  # longest wait for a preset to settle
    poll_s: float = 0.2  # status polling period while waiting (ISAPI answers in ~50 ms)
    max_skew_s: float | None = None  # None: the grabber's own limit
    grab_timeout_s: float | None = None  # None: the grabber's own timeout
    sigma_px: float = 0.5  # 1-sigma pixel noise of candidates whose source gave uv_right
    min_sigma_px: float = 0.3  # floor under a match's own sigma (sub-pixel is optimistic)
    resolve_after_n: int = 3  # consecutive clear cycles before a clearance alarm resolves
    hold_radius_px: float = 100.0  # an unmeasured candidate this near an open alarm holds it
    rules: RuleParams = RuleParams()
    registration: RegistrationParams | None = None  # None: vision.registration defaults
    match: MatchParams | None = None  # None: vision.epipolar defaults
    # The capture's pre-processing; the runtime sets it per view from [views.preprocess].
    preprocess: Preprocessing = Preprocessing()
    # The calibration's relative orientation updated on its reference pair when it is loaded
    # (monitoring.orientation); None: used as stored.
    orientation: ReferenceOrientationParams | None = ReferenceOrientationParams()
    # Alarming points no open alarm vouches for confirmed on a second pair (rain and the
    # like); None: not confirmed.
    confirm: ConfirmParams | None = ConfirmParams()
    # A view whose frames stay obscured this long opens a view_obscured device alarm; a
    # night is dark (the dome's IR reaches 30 m), so keep it above the longest night.
    obscured_alarm_after_s: float = 24 * 3600.0

    def __post_init__(self) -> None:
        positive = {
            "preset_tolerance_deg": self.preset_tolerance_deg,
            "zoom_tolerance": self.zoom_tolerance,
            "move_timeout_s": self.move_timeout_s,
            "poll_s": self.poll_s,
            "sigma_px": self.sigma_px,
            "min_sigma_px": self.min_sigma_px,
            "obscured_alarm_after_s": self.obscured_alarm_after_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CycleParams.{name} must be positive, got {value!r}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"CycleParams.settle_s must be >= 0, got {self.settle_s!r}")
        if self.hold_radius_px < 0:
            raise ValueError(f"CycleParams.hold_radius_px must be >= 0: {self.hold_radius_px}")
        if self.resolve_after_n < 1:
            raise ValueError(f"CycleParams.resolve_after_n must be >= 1: {self.resolve_after_n}")


# ---------------------------------------------------------------- the active calibration


class CalibrationUnusable(InputError):
    """The view's active calibration cannot be used (document, poses or reference frames)."""


@dataclass(frozen=True, eq=False)
class ActiveCalibration:
    """A view's active calibration with its reference frames and recorded PTZ poses."""

    id: int
    view: str
    calibration: StereoCalibration
    references: dict[str, ReferenceFrame]
    ptz_poses: dict[str, PTZPosition]
    # The update of the survey calibration on the reference pair (None: not attempted);
    # `calibration` is the updated one when it was accepted.
    orientation: RelativeOrientation | None = None


def _pose(d: Any, what: str) -> PTZPosition:
    try:
        pose = PTZPosition(float(d["pan_deg"]), float(d["tilt_deg"]), float(d["zoom"]))
    except (KeyError, TypeError, ValueError):
        raise CalibrationUnusable(f"{what}: expected pan_deg, tilt_deg and zoom") from None
    if not all(math.isfinite(v) for v in (pose.pan_deg, pose.tilt_deg, pose.zoom)):
        raise CalibrationUnusable(f"{what}: not finite")
    return pose


def _reference_image(
    data_dir: Path, rel: str | None, side: Side, cal: StereoCalibration, what: str
) -> NDArray[np.uint8]:
    if not rel:
        raise CalibrationUnusable(f"{what}: no {side} reference frame recorded")
    path = Path(data_dir) / rel
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise CalibrationUnusable(f"{what}: {side} reference frame {rel} is missing or unreadable")
    w, h = cal.image_size
    if image.shape[:2] != (h, w):
        raise CalibrationUnusable(
            f"{what}: {side} reference frame {rel} is {image.shape[1]}x{image.shape[0]}, "
            f"the calibration is for {w}x{h}"
        )
    return np.asarray(image, dtype=np.uint8)


def load_active_calibration(
    session_factory: sessionmaker[Session],
    view: str,
    data_dir: Path,
    orientation: ReferenceOrientationParams | None = None,
) -> ActiveCalibration | None:
    """The view's active calibration, ready for cycles; None if none; CalibrationUnusable.

    With `orientation`, the calibration is updated on its reference pair first
    (`monitoring.orientation`); a refused update keeps the stored one."""
    with session_factory() as session:
        row = calibration_store.get_active_calibration(session, view)
        if row is None:
            return None
        cal_id, document, poses = row.id, row.document, row.ptz_poses
        paths = {"left": row.reference_left_path, "right": row.reference_right_path}
    what = f"view {view}: active calibration {cal_id}"
    try:
        cal = calibration_from_dict(document)
    except InputError as exc:
        raise CalibrationUnusable(f"{what}: {exc}") from None
    if not isinstance(poses, dict):
        raise CalibrationUnusable(f"{what}: no PTZ poses recorded")
    ptz: dict[str, PTZPosition] = {
        side: _pose(poses.get(side), f"{what}: {side} PTZ pose") for side in SIDES
    }
    images: dict[str, NDArray[np.uint8]] = {
        side: _reference_image(data_dir, paths[side], side, cal, what) for side in SIDES
    }
    oriented = None
    if orientation is not None:
        oriented = orient_on_references(cal, images, orientation)
        if oriented.accepted:
            cal = oriented.calibration
            logger.info(
                "%s: relative orientation updated on the reference pair: %d of %d tie points, "
                "epipolar distance RMS %.2f -> %.2f px",
                what,
                oriented.inliers,
                oriented.tie_points,
                oriented.rms_before_px,
                oriented.rms_after_px,
            )
        else:
            logger.warning("%s: survey calibration kept as stored: %s", what, oriented.reason)
    refs: dict[str, ReferenceFrame] = {
        side: ReferenceFrame(side, cal.camera(side), images[side]) for side in SIDES
    }
    return ActiveCalibration(cal_id, view, cal, refs, ptz, oriented)


# ---------------------------------------------------------------- the cycle


@dataclass
class ViewContext:
    """What a view's cycles need, built once per view by the runtime."""

    view: ViewConfig
    cameras: dict[str, PTZCamera]  # "left", "right"
    grabber: PairGrabber
    conductors: tuple[Catenary, ...]
    thresholds: ThresholdsConfig
    detectors: Sequence[Detector]
    session_factory: sessionmaker[Session]
    data_dir: Path
    params: CycleParams = field(default_factory=CycleParams)
    # Where results go: the database, or a spool while it is away (None: the database only).
    store: StoreAndForward | None = None
    # The view's open clearance alarms as last read; rules use it while the database is away.
    known_alarms: dict[str, tuple[float, float]] = field(default_factory=dict)
    # Per open alarm, where the latest cycles saw its object (rules' footprints; in memory
    # only: after a restart an alarm snaps at its stored point until it is seen again).
    alarm_footprints: dict[str, Footprint] = field(default_factory=dict)
    # Alarms raised by reports still queued on disk (the database does not have them yet).
    queued_alarms: dict[str, tuple[float, float]] = field(default_factory=dict)
    # When the view's frames began to come obscured, without a registered frame since
    # (memory only: a restart starts the count again).
    obscured_since: datetime | None = None

    @property
    def writer(self) -> StoreAndForward:
        """The store-and-forward writer (without a spool when none is configured)."""
        if self.store is None:
            self.store = StoreAndForward(self.session_factory, None)
        return self.store

    @property
    def forwards(self) -> bool:
        """Whether results are queued on disk while the database is away."""
        return self.store is not None and self.store.spool is not None


@dataclass(frozen=True)
class CycleOutcome:
    """What one cycle did; `alarms_raised` are the alarms (clearance and device) it
    opened or refreshed."""

    cycle_id: int | None  # None: queued on disk before its row could be written
    view: str
    outcome: str  # storage.cycles.CYCLE_OUTCOMES
    fault: str | None
    alarms_raised: tuple[int, ...]
    stage_timings_s: dict[str, float]
    faults: tuple[DeviceFault, ...] = ()
    measured: tuple[Measured, ...] = ()
    not_measured: tuple[NotMeasured, ...] = ()
    refusals: tuple[Refusal, ...] = ()
    detector_errors: dict[str, str] = field(default_factory=dict)
    snapshot_path: str | None = None
    resolved_alarms: tuple[int, ...] = ()
    queued: bool = False  # the database was away: the results wait in the spool
    preprocessed: dict[str, Preprocessed] = field(default_factory=dict)  # per side, when on
    obscured: dict[str, str] = field(default_factory=dict)  # per side: why it did not register


class _Interrupted(Exception):
    """Shutdown was requested; unwinds the stages."""


def _now() -> datetime:
    return datetime.now(UTC)


def _pose_dict(p: PTZPosition) -> dict[str, float]:
    return {"pan_deg": p.pan_deg, "tilt_deg": p.tilt_deg, "zoom": p.zoom}


def _same_point(a: Measured, b: Measured, c: ConfirmParams) -> bool:
    """b measures the point a does: near in GCS (metres, or combined sigmas) and in the left
    image."""
    d_gcs = float(np.linalg.norm(np.subtract(a.obj.X_gcs, b.obj.X_gcs)))
    sigma = float(np.linalg.norm(np.hypot(a.sigma_gcs_m, b.sigma_gcs_m)))
    d_px = float(np.hypot(*np.subtract(a.uv_left, b.uv_left)))
    return d_gcs <= max(c.max_gcs_m, c.sigma_k * sigma) and d_px <= c.max_left_px


class _Run:
    """The state of one running cycle; one method per stage."""

    def __init__(
        self,
        ctx: ViewContext,
        active: ActiveCalibration | None,
        shutdown: threading.Event | None,
    ) -> None:
        self.ctx, self.active, self.params = ctx, active, ctx.params
        self.name = ctx.view.name
        self.shutdown = shutdown or threading.Event()
        self.timings: dict[str, float] = {}
        self.faults: list[DeviceFault] = []
        self.poses: dict[str, dict[str, float]] = {}
        self.pair: FramePair | None = None
        self.burst: list[FramePair] = []  # the pairs grabbed (one unless pre-processing)
        self.preprocessed: dict[str, Preprocessed] = {}
        self.calibration: StereoCalibration | None = None  # drift-corrected
        self.residual_px: float | None = None
        self.obscured: dict[str, str] = {}  # side -> why its frame, in place, did not register
        self.R_delta: dict[str, NDArray[np.float64]] = {}
        self.candidates: list[Candidate] = []
        self.detector_errors: dict[str, str] = {}
        self.measured: list[Measured] = []
        self.not_measured: list[NotMeasured] = []
        self.known: dict[str, tuple[float, float]] = {}
        self.result: CycleResult | None = None
        self.suspects: list[tuple[Measured, str]] = []  # (point, its fingerprint) to confirm
        self.held_by_transients: set[str] = set()  # open alarms unconfirmed points were on
        self.snapshot_path: str | None = None
        self.stage_now = "start"
        self.uid = str(uuid.uuid4())  # the cycle report's (and an unnumbered snapshot's) name
        self.started = _now()
        self.trigger = "schedule"

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time a stage; check for shutdown before it starts."""
        if self.shutdown.is_set():
            raise _Interrupted(name)
        self.stage_now = name
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = time.perf_counter() - t0

    def fault(self, code: DeviceCode, detail: str, camera: str | None = None) -> None:
        """Record a device fault (logged once here)."""
        logger.warning("view %s: %s (%s): %s", self.name, code, camera or "view", detail)
        self.faults.append(DeviceFault(code, detail, camera))

    # --- stages 3-5: presets, pair, registration ---------------------------------------

    def _sleep(self, seconds: float) -> None:
        if self.shutdown.wait(seconds):
            raise _Interrupted("ptz")

    def _goto_and_wait(self, side: str, preset_id: str, expected: PTZPosition) -> PTZStatus:
        cam = self.ctx.cameras[side]
        cam.goto_preset(preset_id)
        p = self.params
        return wait_for_preset(
            cam,
            expected,
            tolerance_deg=p.preset_tolerance_deg,
            settle_s=p.settle_s,
            timeout_s=p.move_timeout_s,
            poll_s=p.poll_s,
            zoom_tolerance=p.zoom_tolerance,
            sleep=self._sleep,
        )

    def ptz(self, active: ActiveCalibration) -> float:
        """Both cameras to their presets at once; the monotonic time both were verified."""
        presets = {"left": self.ctx.view.left_preset_id, "right": self.ctx.view.right_preset_id}
        interrupted = False
        with ThreadPoolExecutor(2, thread_name_prefix=f"ptz-{self.name}") as pool:
            futures = {
                side: pool.submit(self._goto_and_wait, side, presets[side], active.ptz_poses[side])
                for side in SIDES
            }
            for side, fut in futures.items():
                try:
                    self.poses[side] = _pose_dict(fut.result().position)
                except _Interrupted:
                    interrupted = True
                except PresetNotReached as exc:
                    self.poses[side] = _pose_dict(exc.last_position)
                    self.fault("camera_moved" if exc.settled else "camera_offline", str(exc), side)
                except DeviceError as exc:
                    self.fault("camera_offline", str(exc), side)
                except ValueError as exc:  # a preset id the adapter refuses (ISAPI 1..300)
                    self.fault("camera_offline", f"cannot go to preset: {exc}", side)
        if interrupted:
            raise _Interrupted("ptz")
        return time.monotonic()

    def _side_of(self, reader_name: str) -> str | None:
        if reader_name == self.ctx.grabber.left.name:
            return "left"
        if reader_name == self.ctx.grabber.right.name:
            return "right"
        return None

    def capture(self, after_mono: float) -> None:
        """A synchronized pair captured after both presets settled; with pre-processing,
        `frames` pairs in a row, each captured after the previous one. A capture error on
        any of them is camera_offline, as for the single pair (nothing is measured)."""
        p = self.params
        after = after_mono
        burst: list[FramePair] = []
        try:
            for _ in range(p.preprocess.frames):
                if burst and self.shutdown.is_set():
                    raise _Interrupted("capture")
                pair = self.ctx.grabber.grab_pair(
                    after, max_skew_s=p.max_skew_s, timeout_s=p.grab_timeout_s
                )
                burst.append(pair)
                after = max(pair.left.t_mono, pair.right.t_mono) + _NEXT_FRAME_S
        except CaptureError as exc:
            self.fault("camera_offline", str(exc), self._side_of(exc.camera))
            return
        self.burst = burst
        self.pair = burst[0]

    def process_burst(self, active: ActiveCalibration) -> None:
        """Each camera's burst made into one image (`vision.preprocess`, both sides at once);
        the pair keeps the first pair's times, skew and frame numbers.

        Anti-shake registers the burst to its first frame, not to the calibration's reference
        frame: the image then keeps the geometry of the first pair (the capture whose times
        are recorded), and the drift re-registration against the reference still judges, as
        for a single grab, whether the camera moved since calibration. A frame that does not
        register is left out. When no frame but the first registers and one of them was
        refused for moving (beyond `ShiftParams.max_shift_px`), the picture moved during the
        burst while the PTZ head reported it still: the mount shakes or the camera was
        knocked, and the cycle treats it as it treats a view that no longer matches its
        reference, camera_moved (nothing measured, a device alarm). Refusals for low
        correlation or no convergence (noise, a changing view) leave the first frame alone,
        which is the single grab the cycle would have used without pre-processing; so does a
        burst `preprocess` refuses as input (a blank frame), for the detectors to refuse by
        name as they do today.
        """
        pp = self.params.preprocess
        first = self.burst[0]
        with ThreadPoolExecutor(2, thread_name_prefix=f"pre-{self.name}") as pool:
            futures = {
                side: pool.submit(
                    self._preprocess_side,
                    [getattr(pair, side).image for pair in self.burst],
                    active.references[side].image,
                    pp.params,
                )
                for side in SIDES
            }
        self.burst = []  # the frames are no longer needed (16 pairs are ~200 MB)
        images: dict[str, NDArray[np.uint8] | None] = {}
        for side, fut in futures.items():
            result, done = fut.result()
            self.preprocessed[side] = done
            images[side] = result.image if result is not None else None
            if done.note is not None:
                logger.warning("view %s: %s burst used as grabbed: %s", self.name, side, done.note)
            if done.refused:
                logger.warning(
                    "view %s: %s: %d of %d frames of the burst left out: %s",
                    self.name,
                    side,
                    len(done.refused),
                    done.frames,
                    "; ".join(f"frame {i}: {r}" for i, r in done.refused),
                )
            if done.frames > 1 and done.used == (0,) and done.moved:
                self.fault(
                    "camera_moved",
                    f"the picture moved during the {done.frames}-frame burst while the PTZ "
                    "reported it still (the mount shakes, or the camera was knocked): "
                    + "; ".join(f"frame {i}: {r}" for i, r in done.refused if i in done.moved),
                    side,
                )
        if self.faults:
            return
        left, right = images["left"], images["right"]
        self.pair = replace(
            first,
            left=first.left if left is None else replace(first.left, image=left),
            right=first.right if right is None else replace(first.right, image=right),
        )

    @staticmethod
    def _preprocess_side(
        frames: list[NDArray[np.uint8]], reference: NDArray[np.uint8], params: PreprocessParams
    ) -> tuple[PreprocessResult | None, Preprocessed]:
        """One camera's burst pre-processed; (None, why) when `preprocess` refuses the input."""
        clear = reference if reference.shape == frames[0].shape else None
        try:
            result = preprocess(frames, params, clear_reference=clear)
        except ValueError as exc:  # a blank or odd frame: the first frame goes out as grabbed
            return None, Preprocessed(len(frames), (0,), (), math.nan, math.nan, note=str(exc))
        limit = params.shift.max_shift_px
        tried = result.shifts if len(result.shifts) == len(frames) else ()  # index order
        moved = tuple(
            i
            for i, shift in enumerate(tried)
            if not shift.ok and not math.hypot(*shift.shift_px) <= limit
        )
        return result, Preprocessed(
            len(frames),
            result.used,
            result.refused,
            result.noise_sigma,
            result.output_noise_sigma,
            moved,
        )

    def register(self, active: ActiveCalibration, pair: FramePair) -> None:
        """Drift-correct both cameras against the references; CameraMoved -> camera_moved,
        ViewObscured -> nothing measured, no fault."""
        fixed: dict[str, Camera] = {}
        R_delta: dict[str, NDArray[np.float64]] = {}
        residuals: list[float] = []
        images = {"left": pair.left.image, "right": pair.right.image}
        with ThreadPoolExecutor(2, thread_name_prefix=f"reg-{self.name}") as pool:
            # OpenCV releases the GIL: the two registrations run side by side.
            futures = {
                side: pool.submit(
                    reregister, active.references[side], images[side], self.params.registration
                )
                for side in SIDES
            }
        for side, fut in futures.items():
            try:
                reg = fut.result()
            except CameraMoved as exc:
                self.fault("camera_moved", str(exc), side)
                continue
            except ViewObscured as exc:
                logger.warning("view %s: %s camera not measured: %s", self.name, side, exc)
                self.obscured[side] = str(exc)
                continue
            fixed[side], R_delta[side] = reg.camera, reg.registration.R_delta
            residuals.append(reg.registration.residual_px)
        if residuals:
            self.residual_px = float(np.mean(residuals))
        if len(fixed) == 2:
            self.calibration = replace(active.calibration, left=fixed["left"], right=fixed["right"])
            self.R_delta = R_delta

    # --- stages 6-9 ----------------------------------------------------------------------

    def detect(self, active: ActiveCalibration, pair: FramePair, cal: StereoCalibration) -> None:
        """Every detector's candidates; an expected detector error is recorded, not fatal."""
        view = self.ctx.view
        inp = DetectionInput(
            self.name,
            pair,
            cal,
            active.references,
            self.R_delta,
            view.corridor_near_m,
            view.corridor_far_m,
        )
        found, self.detector_errors = run_detectors(self.ctx.detectors, inp)
        depths = depth_range_m(view.corridor_near_m, view.corridor_far_m)
        # a box without a point: its object's silhouette top (monitoring.box_top)
        self.candidates = box_tops(found, inp, depths)

    def measure(self, pair: FramePair, cal: StereoCalibration) -> None:
        """Match, triangulate and measure the candidates."""
        view, p = self.ctx.view, self.params
        self.measured, self.not_measured = measure_candidates(
            self.candidates,
            pair.left.image,
            pair.right.image,
            cal,
            self.ctx.conductors,
            depth_range_m(view.corridor_near_m, view.corridor_far_m),
            sigma_px=p.sigma_px,
            min_sigma_px=p.min_sigma_px,
            match_params=p.match,
            view=self.name,
            corridor_m=(view.corridor_near_m, view.corridor_far_m),
            bound=(p.rules.max_sigma_m, p.rules.bound_sigmas),
        )

    def needs_confirmation(self) -> bool:
        """Some alarming point of a detector the confirmation re-runs is a suspect."""
        c = self.params.confirm
        if c is None or self.result is None or self.pair is None or self.calibration is None:
            return False
        self.suspects = self._suspects(c, self.result)
        return bool(self.suspects)

    def _suspects(self, c: ConfirmParams, result: CycleResult) -> list[tuple[Measured, str]]:
        """Alarming points of the re-run detectors on a new alarm, or on an open one away
        from its footprint (earlier cycles' points; this cycle's are not in it yet)."""
        out: list[tuple[Measured, str]] = []
        if not result.clearance_evaluated:
            return out
        for m, verdict in zip(self.measured, result.verdicts, strict=True):
            if m.candidate.source not in c.detectors or not isinstance(verdict, Decision):
                continue
            fingerprint = verdict.fingerprint
            if not verdict.alarms or self._vouched(m, fingerprint, c):
                continue
            out.append((m, fingerprint))
        return out

    def _vouched(self, m: Measured, fingerprint: str, c: ConfirmParams) -> bool:
        """m lies where the open alarm `fingerprint` measured its object before: near a
        point of its footprint, in 3-D (a streak above a crown is nearer the conductor)."""
        footprint = self.ctx.alarm_footprints.get(fingerprint)
        if fingerprint not in self.known or footprint is None or not footprint.points_xy:
            return False
        seen = np.array(footprint.points_gcs, dtype=np.float64)
        k = seen.shape[1]  # 3, or 2 where the heights are not known
        d_m = seen - np.asarray(m.obj.X_gcs[:k], dtype=np.float64)
        if np.min(np.linalg.norm(d_m, axis=1)) <= c.max_gcs_m:
            return True
        # Within sigma_k of the point's covariance, doubled for the earlier point's own error
        # (far points scatter by metres in depth, but hardly in height).
        cov = 2.0 * np.asarray(m.obj.cov_gcs, dtype=np.float64)[:k, :k]
        try:
            r2 = np.einsum("ni,ij,nj->n", d_m, np.linalg.inv(cov), d_m)
        except np.linalg.LinAlgError:
            return False
        return bool(np.min(r2) <= c.sigma_k**2)

    def confirm(self, active: ActiveCalibration) -> None:
        """Grab a second pair, detect and measure again with the re-run detectors; their
        points not found again go to not_measured ("transient"), and the rules decide anew.
        Alarming points an open alarm's footprint vouches for are kept (a tree's wandering
        top must not count as gone). A transient holds only the open alarm it would have
        refreshed (clear and refused points hold nothing)."""
        c, p = self.params.confirm, self.params
        assert c is not None and self.pair is not None and self.calibration is not None
        assert self.result is not None
        first_mono = max(self.pair.left.t_mono, self.pair.right.t_mono)
        suspect = {id(m) for m, _ in self.suspects}
        mine = [
            m
            for m, verdict in zip(self.measured, self.result.verdicts, strict=True)
            if m.candidate.source in c.detectors
            and (id(m) in suspect or not (isinstance(verdict, Decision) and verdict.alarms))
        ]
        self.held_by_transients = {fp for _, fp in self.suspects if fp in self.known}
        try:
            second = self.ctx.grabber.grab_pair(
                first_mono + c.delay_s, max_skew_s=p.max_skew_s, timeout_s=p.grab_timeout_s
            )
        except CaptureError as exc:
            self._unconfirmed(mine, f"not confirmed: no second pair ({exc})")
            return
        view = self.ctx.view
        inp = DetectionInput(
            self.name, second, self.calibration, active.references, self.R_delta,
            view.corridor_near_m, view.corridor_far_m,
        )  # fmt: skip
        rerun = [d for d in self.ctx.detectors if d.name in c.detectors]
        again, _ = run_detectors(rerun, inp)
        saved = (self.candidates, self.measured, self.not_measured)
        self.candidates = again
        self.measure(second, self.calibration)
        seen = self.measured
        self.candidates, self.measured, self.not_measured = saved
        dt = max(second.left.t_mono, second.right.t_mono) - first_mono
        gone = [m for m in mine if not any(_same_point(m, n, c) for n in seen)]
        self.held_by_transients = {fp for m, fp in self.suspects if fp in self.known and m in gone}
        self._unconfirmed(
            gone,
            f"transient: not found again in a pair {dt:.2f} s later (rain, snow, a bird?)",
        )
        logger.info(
            "view %s: confirmation on a pair %.2f s later: %d of %d points found "
            "again (%d measured in it)",
            self.name, dt, len(mine) - len(gone), len(mine), len(seen),
        )  # fmt: skip
        self.rules()

    def _unconfirmed(self, gone: list[Measured], reason: str) -> None:
        """Move measurements to not_measured with the reason (`held` lets them hold only
        the open alarms they were on: a streak must not keep a crane's alarm open)."""
        if not gone:
            return
        ids = {id(m) for m in gone}
        self.measured = [m for m in self.measured if id(m) not in ids]
        self.not_measured += [
            NotMeasured(m.candidate, m.uv_left, "confirmation", reason) for m in gone
        ]
        logger.warning("view %s: %d measured points %s", self.name, len(gone), reason)

    def rules(self) -> None:
        """The alarm decisions (device decisions only when faulted)."""
        if not self.faults:
            self.known = self._open_alarms()
        footprints = self.ctx.alarm_footprints
        if not self.faults:  # self.known is fresh: forget the footprints of closed alarms
            for gone in set(footprints) - set(self.known):
                del footprints[gone]
        self.result = evaluate_cycle(
            self.name,
            [m.obj for m in self.measured],
            self.ctx.thresholds,
            faults=self.faults,
            known=self.known,
            params=self.params.rules,
            footprints=footprints,
        )

    def remember_footprints(self, result: CycleResult) -> None:
        """Add this cycle's points to its alarms' footprints (after the confirmation: a
        suspect must not vouch for itself)."""
        footprints = self.ctx.alarm_footprints
        for fingerprint, seen in result.footprints.items():
            before = footprints.get(fingerprint, Footprint())
            footprints[fingerprint] = before.extended(seen, FOOTPRINT_POINTS, FOOTPRINT_BOXES)

    def _open_alarms(self) -> dict[str, tuple[float, float]]:
        """The view's open clearance alarms; the last known ones while the database is away.

        Reports queued while it was away are written first: an alarm a queued cycle raised
        is open, and this cycle must see it (else its object opens a second alarm). While
        some stay queued (a locked SQLite file still serves reads), their alarms are added."""
        store = self.ctx.store
        if store is not None and store.spool is not None and len(store.spool):
            store.drain()
        if store is None or store.spool is None or not len(store.spool):
            self.ctx.queued_alarms.clear()
        try:
            with self.ctx.session_factory() as session:
                known = alarm_store.open_clearance_positions(session, self.name)
        except Exception as exc:
            if not (self.ctx.forwards and database_unavailable(exc)):
                raise
            logger.warning("view %s: database away, rules use the last known alarms", self.name)
            return {**self.ctx.known_alarms, **self.ctx.queued_alarms}
        self.ctx.known_alarms = {**self.ctx.queued_alarms, **known}
        return dict(self.ctx.known_alarms)

    def snapshot(self, result: CycleResult, cycle_id: int | None) -> None:
        """The Fig. 17 snapshot of the alarming decisions; a write failure is only logged."""
        if self.pair is None or self.calibration is None:
            return
        at = self.pair.left.t_utc
        try:
            image = annotate_fig17(
                self.pair.left.image,
                self.calibration.left,
                result.alarming,
                self.ctx.conductors,
                view=self.name,
                at=at,
            )
            self.snapshot_path = write_snapshot(
                self.ctx.data_dir,
                self.name,
                cycle_id if cycle_id is not None else self.uid,
                image,
                at=at,
            )
        except (OSError, SnapshotError) as exc:
            logger.error(
                "view %s: snapshot of cycle %s not written, alarm kept without it: %s",
                self.name,
                cycle_id if cycle_id is not None else self.uid,
                exc,
            )

    def acquire(self, active: ActiveCalibration) -> None:
        """Stages 3-7: presets, pair, registration, detection, measurement; a fault ends them."""
        with self.stage("ptz"):
            settled_mono = self.ptz(active)
        if self.faults:
            return
        with self.stage("capture"):
            self.capture(settled_mono)
        if self.faults or self.pair is None:
            return
        if self.params.preprocess.enabled:
            with self.stage("preprocess"):
                self.process_burst(active)
            if self.faults:
                return
        with self.stage("registration"):
            self.register(active, self.pair)
        if self.faults or self.calibration is None:
            return
        with self.stage("detection"):
            self.detect(active, self.pair, self.calibration)
        with self.stage("measurement"):
            self.measure(self.pair, self.calibration)

    def execute(self, cycle_id: int | None) -> CycleResult:
        """Stages 2-9; the rules' result (device decisions only when faulted)."""
        if self.active is not None:
            self.acquire(self.active)
        with self.stage("rules"):
            self.rules()
        if self.active is not None and self.needs_confirmation():
            with self.stage("confirmation"):
                self.confirm(self.active)
        assert self.result is not None
        self.remember_footprints(self.result)
        if self.result.alarming:
            with self.stage("snapshot"):
                self.snapshot(self.result, cycle_id)
        if self.shutdown.is_set():
            raise _Interrupted("storage")
        return self.result

    # --- stage 10 ------------------------------------------------------------------------

    def outcome(self, result: CycleResult) -> tuple[str, str | None]:
        """(outcome, fault text) of a completed cycle."""
        if self.faults:
            return "device_fault", "; ".join(d.message for d in result.device)
        parts = [f"{side} camera: {why}" for side, why in self.obscured.items()]
        parts.append(unmeasured_notes(self.detector_errors, self.not_measured, result.refusals))
        notes = "; ".join(part for part in parts if part)
        text = notes[:_MAX_FAULT_TEXT] or None
        if result.alarming:
            return "alarm", text
        if self.obscured or self.not_measured or result.refusals or self.detector_errors:
            return "not_measured", text
        return "clear", text

    def held(self) -> frozenset[str]:
        """Open alarms this cycle cannot show are gone: all of them when a frame was obscured
        or a detector failed (nothing looked), else those an unmeasured candidate may be
        looking at."""
        if self.detector_errors or self.obscured:
            return frozenset(self.known)
        if self.calibration is None:
            return frozenset()
        unmeasured = [nm for nm in self.not_measured if nm.stage != "confirmation"]
        return frozenset(self.held_by_transients) | held_by_unmeasured(
            unmeasured,
            self.known,
            self.calibration.left,
            self.params.hold_radius_px,
            self.ctx.conductors,
            self.ctx.alarm_footprints,
            self.params.rules.region_overlap,
        )

    def report(
        self, cycle_id: int | None, result: CycleResult | None, outcome: str, fault: str | None
    ) -> CycleReport:
        """Everything the cycle writes at its end (alarms only when `result` is given)."""
        now = _now()
        seen_at = self.pair.left.t_utc if self.pair is not None else now
        base = CycleReport(
            view=self.name,
            started=self.started,
            trigger=self.trigger,
            calibration_id=self.active.id if self.active is not None else None,
            cycle_id=cycle_id,
            record=self.record(outcome, fault, now),
            at=now,
            uid=self.uid,
        )
        if result is None:
            return base
        index: dict[tuple[float, float, float], int] = {}
        for k, m in enumerate(self.measured):
            index.setdefault(m.obj.X_gcs, k)
        alarms = tuple(
            ObservedAlarm(d.to_observation(seen_at, self.snapshot_path), index.get(d.position_gcs))
            for d in result.alarming
        )
        return replace(
            base,
            measurements=tuple(measurement_record(m, seen_at) for m in self.measured),
            alarms=alarms,
            clear_evaluated=result.clearance_evaluated,
            fingerprints_seen=tuple(
                sorted(result.fingerprints_seen | self.held()) if result.clearance_evaluated else ()
            ),
            resolve_after_n=self.params.resolve_after_n,
            device_alarms=tuple(
                DeviceAlarmRecord(dd.code, dd.severity, dd.message)
                for dd in (*result.device, *self.obscured_too_long(now))
            ),
            resolved_device_codes=tuple(sorted(self.resolved_codes())),
        )

    def obscured_too_long(self, now: datetime) -> tuple[DeviceDecision, ...]:
        """The view_obscured device alarm, once frames have stayed obscured (in place but
        hidden) for CycleParams.obscured_alarm_after_s; a registered frame ends the count."""
        if self.faults:
            return ()  # a faulted cycle shows neither
        if not self.obscured:
            self.ctx.obscured_since = None
            return ()
        since = self.ctx.obscured_since = self.ctx.obscured_since or now
        hidden_s = (now - since).total_seconds()
        if hidden_s < self.params.obscured_alarm_after_s:
            return ()
        sides = ", ".join(sorted(self.obscured))
        why = f"{sides} camera obscured for {hidden_s / 3600:.1f} h (fog, a covered or dirty lens?)"
        return device_decisions(self.name, [DeviceFault("view_obscured", why)])

    def resolved_codes(self) -> frozenset[DeviceCode]:
        """Device codes this cycle showed back to normal; an obscured frame does not show
        that its camera is back on its pose, nor that the view is clear again."""
        if not self.obscured:
            return resolved_device_codes(self.faults)
        unshown = ("camera_moved", "view_obscured")
        return resolved_device_codes(
            self.faults, checked=[c for c in DEVICE_CODES if c not in unshown]
        )

    def persist(self, cycle_id: int | None, result: CycleResult) -> CycleOutcome:
        """Measurements, alarms, clear-cycle counts and the cycle row in one transaction
        (queued on disk while the database is away)."""
        self.stage_now = "storage"
        t0 = time.perf_counter()
        outcome, fault_text = self.outcome(result)
        report = self.report(cycle_id, result, outcome, fault_text)
        # The row's own "storage" figure stops before the row is written.
        report = replace(
            report,
            record=replace(
                report.record,
                stage_timings_s={**self.timings, "storage": time.perf_counter() - t0},
            ),
        )
        written = self.ctx.writer.write(report)
        self.timings["storage"] = time.perf_counter() - t0
        # applied or queued, these alarms are open: the next cycles' rules must know them
        raised = {a.observation.fingerprint: a.observation.position_gcs[:2] for a in report.alarms}
        self.ctx.known_alarms.update(raised)
        if written.applied is None:
            self.ctx.queued_alarms.update(raised)
            return self.to_outcome(cycle_id, outcome, fault_text, queued=True)
        applied = written.applied
        return self.to_outcome(
            applied.cycle_id,
            outcome,
            fault_text,
            applied.alarms_raised,
            applied.alarms_resolved,
        )

    def record(self, outcome: str, fault: str | None, now: datetime) -> cycle_store.CycleRecord:
        """The cycle row's final values."""
        pair = self.pair
        return cycle_store.CycleRecord(
            finished=now,
            outcome=outcome,
            fault=fault,
            capture_left_at=pair.left.t_utc if pair is not None else None,
            capture_right_at=pair.right.t_utc if pair is not None else None,
            skew_s=pair.skew_s if pair is not None else None,
            ptz_poses=dict(self.poses) or None,
            registration_residual_px=self.residual_px,
            stage_timings_s=dict(self.timings),
            snapshot_path=self.snapshot_path,
            detections=len(self.candidates),
            # Whatever sides were pre-processed, also when the cycle faulted after (or during)
            # the burst; None when pre-processing is off or did not get to run.
            preprocess={side: done.to_record() for side, done in self.preprocessed.items()} or None,
        )

    def to_outcome(
        self,
        cycle_id: int | None,
        outcome: str,
        fault: str | None,
        raised: Sequence[int] = (),
        resolved: Sequence[int] = (),
        *,
        queued: bool = False,
    ) -> CycleOutcome:
        """The caller's summary."""
        return CycleOutcome(
            cycle_id,
            self.name,
            outcome,
            fault,
            tuple(raised),
            dict(self.timings),
            faults=tuple(self.faults),
            measured=tuple(self.measured),
            not_measured=tuple(self.not_measured),
            refusals=self.result.refusals if self.result is not None else (),
            detector_errors=dict(self.detector_errors),
            snapshot_path=self.snapshot_path,
            resolved_alarms=tuple(resolved),
            queued=queued,
            preprocessed=dict(self.preprocessed),
            obscured=dict(self.obscured),
        )

    def finish_interrupted(self, cycle_id: int | None, why: str) -> CycleOutcome:
        """Finish the row as interrupted, writing no alarm."""
        written = self.ctx.writer.write(self.report(cycle_id, None, "interrupted", why))
        if written.applied is None:
            return self.to_outcome(cycle_id, "interrupted", why, queued=True)
        return self.to_outcome(written.applied.cycle_id, "interrupted", why)


def run_cycle(
    ctx: ViewContext,
    active: ActiveCalibration | None,
    *,
    trigger: str = "schedule",
    shutdown: threading.Event | None = None,
    calibration_problem: str | None = None,
) -> CycleOutcome:
    """Run one surveillance cycle of ctx's view against `active` (None: device fault).

    `calibration_problem` (e.g. a CalibrationUnusable message) is the detail of the
    no_active_calibration fault when `active` is None.
    """
    run = _Run(ctx, active, shutdown)
    run.trigger = trigger
    cycle_id = _open_cycle_row(run)
    if active is None:
        detail = calibration_problem or "no active calibration: calibrate the view"
        run.fault("no_active_calibration", detail)
    try:
        try:
            result = run.execute(cycle_id)
        except _Interrupted as stop:
            logger.info("view %s: cycle %s interrupted before %s", run.name, cycle_id, stop)
            return run.finish_interrupted(cycle_id, f"shutdown requested (before {stop})")
        return run.persist(cycle_id, result)
    except BaseException as exc:
        _finish_after_error(run, cycle_id, exc)
        raise


def _open_cycle_row(run: _Run) -> int | None:
    """The cycle's "running" row (crash evidence); None while the database is away and a
    spool takes the results."""
    try:
        with run.ctx.session_factory() as session:
            row = cycle_store.start_cycle(
                session,
                run.name,
                run.active.id if run.active else None,
                run.started,
                run.trigger,
            )
            session.commit()
            return row.id
    except Exception as exc:
        if not (run.ctx.forwards and database_unavailable(exc)):
            raise
        logger.warning(
            "view %s: database away at cycle start (%s); results will be queued",
            run.name,
            str(exc).splitlines()[0][:200],
        )
        return None


def _finish_after_error(run: _Run, cycle_id: int | None, exc: BaseException) -> None:
    """Best effort: a cycle that failed is finished "interrupted" with the reason."""
    why = f"cycle failed during {run.stage_now}: {type(exc).__name__}: {exc}"[:_MAX_FAULT_TEXT]
    logger.error("view %s: cycle %s %s", run.name, cycle_id, why)
    try:
        run.finish_interrupted(cycle_id, why)
    except (SQLAlchemyError, ValueError) as db_exc:  # database down, or row already finished
        logger.error(
            "view %s: cycle %s not finished as interrupted: %s", run.name, cycle_id, db_exc
        )
