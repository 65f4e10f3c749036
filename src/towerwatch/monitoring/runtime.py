"""The daemon's monitor: per-view state around `run_cycle`, camera health, reference captures.

`Monitor` implements `monitoring.service.MonitorService` for the API and offers
`run_view_cycle` and `health_check` to the scheduler. Per view it keeps a `ViewContext`, the
view's `FlaggedPoints` queue, a non-blocking lock (a second cycle or reference capture of a
view that holds it gets `CycleBusy`) and a cache of its active calibration, reloaded after
`calibration_changed` or when the database names another active calibration (one indexed
query per cycle). Views share the two domes, so a view's cycle also holds the camera lock for
its whole run: cycles of different views run one after the other, never interleaved.

A view with no active calibration but a configured `calibration_file` gets it imported
(`who="config"`): both domes go to the view's presets, a reference pair and the reported poses
are captured, the calibration is stored and activated. A camera that is offline at start only
postpones the import to the view's next cycle; an unreadable file is an `InputError` naming it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.capture.errors import CaptureError
from towerwatch.capture.pair import FrameReader, PairGrabber
from towerwatch.capture.rtsp_reader import StreamState
from towerwatch.config.models import TowerConfig, ViewConfig
from towerwatch.devices.base import PTZCamera, PTZPosition
from towerwatch.devices.errors import DeviceError
from towerwatch.devices.verify import pose_error_deg, wait_for_preset
from towerwatch.fileio import read_json, write_atomic
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.ptz import nominal_camera
from towerwatch.monitoring.conductor_check import measure_view_conductors
from towerwatch.monitoring.cycle import (
    ActiveCalibration,
    CalibrationUnusable,
    CycleOutcome,
    CycleParams,
    ViewContext,
    load_active_calibration,
    preprocessing_of,
    run_cycle,
)
from towerwatch.monitoring.detector import Candidate, Detector, FlaggedPoints
from towerwatch.monitoring.landing import correct_landing, landed_document, read_survey_frames
from towerwatch.monitoring.rules import DEFAULT_DEVICE_SEVERITY
from towerwatch.monitoring.service import (
    CameraHealth,
    CaptureFailed,
    CycleBusy,
    MonitorError,
    MonitorStatus,
    NotAtPresets,
    NotCalibrated,
    ReferenceCapture,
    UnknownConductor,
    UnknownView,
    ViewRuntime,
)
from towerwatch.storage import alarms as alarm_store
from towerwatch.storage import calibrations as calibration_store
from towerwatch.storage.forward import StoreAndForward
from towerwatch.storage.models import Calibration

logger = logging.getLogger(__name__)

SIDES = ("left", "right")
GRAB_TIMEOUT_S = 20.0  # a fresh pair; the first frame after a move can take seconds
CAMERA_WAIT_SLICE_S = 0.5  # how often a view waiting for the cameras checks for shutdown
REFERENCE_CAMERA_WAIT_S = 5.0  # a reference capture waits this long for another view's cycle
STILL_EPS_DEG = 0.1  # a pose that changed more than this during a capture: the dome moved
STILL_EPS_ZOOM = 0.1
IMPORT_SETTLE_S = 2.0  # a preset with no reported pose: still this long counts as arrived

DetectorFactory = Callable[[], Detector]  # called once per view: detectors keep view state


def config_conductors(config: TowerConfig) -> tuple[Catenary, ...]:
    """The span's conductors as catenaries (GCS)."""
    return tuple(Catenary.from_sag(c.name, c.A_gcs, c.B_gcs, c.sag_m) for c in config.conductors)


@dataclass(frozen=True)
class _CameraCheck:
    """The last health check of one camera."""

    online: bool
    error: str | None
    checked_at: datetime
    position: PTZPosition | None


@dataclass(frozen=True, eq=False)
class CalibrationFile:
    """A view's configured calibration file, parsed, with the survey frames it names."""

    path: Path
    document: dict[str, Any]
    calibration: StereoCalibration
    survey_frames: dict[str, NDArray[np.uint8]] | None = None  # monitoring.landing


def read_calibration_file(path: Path) -> CalibrationFile:
    """Parse a towerwatch.calibration/1 file; InputError naming the file when unusable."""
    document = read_json(path, "calibration")
    try:
        calibration = calibration_from_dict(document)
    except InputError as exc:
        raise InputError(f"calibration file {path}: {exc}") from None
    frames = read_survey_frames(Path(path), document, calibration.image_size)
    return CalibrationFile(Path(path), document, calibration, frames)


@dataclass(eq=False)
class _ViewState:
    """One view's runtime state."""

    config: ViewConfig
    flagged: FlaggedPoints
    context: ViewContext
    lock: threading.Lock = field(default_factory=threading.Lock)
    active: ActiveCalibration | None = None
    stale: bool = True  # reload the active calibration before the next cycle
    calibration_problem: str | None = None  # why the active calibration cannot be used
    calibration_file: CalibrationFile | None = None  # to import while none is active
    import_problem: str | None = None  # why the calibration file could not be imported


def _pose_dict(p: PTZPosition) -> dict[str, float]:
    return {"pan_deg": p.pan_deg, "tilt_deg": p.tilt_deg, "zoom": p.zoom}


def _png(image: np.ndarray, side: str) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise CaptureFailed(f"the {side} reference frame cannot be encoded as PNG")
    return bytes(buf.tobytes())


class Monitor:
    """The running monitor of one tower (implements monitoring.service.MonitorService)."""

    def __init__(
        self,
        config: TowerConfig,
        session_factory: sessionmaker[Session],
        cameras: Mapping[str, PTZCamera],
        readers: Mapping[str, FrameReader],
        detector_factories: Sequence[DetectorFactory] = (),
        *,
        shutdown: threading.Event | None = None,
        params: CycleParams | None = None,
        grab_timeout_s: float = GRAB_TIMEOUT_S,
        store: StoreAndForward | None = None,
    ) -> None:
        for what, given in (("cameras", cameras), ("readers", readers)):
            if set(given) != set(SIDES):
                raise ValueError(f"{what} must be given for left and right, got {sorted(given)}")
        self.config = config
        self.session_factory = session_factory
        self.cameras = dict(cameras)
        self.readers = dict(readers)
        self.shutdown = shutdown if shutdown is not None else threading.Event()
        self.started_at = datetime.now(UTC)
        self.data_dir = Path(config.data_dir)
        self.store = store  # None: results go straight to the database
        self.grabber = PairGrabber(
            readers["left"],
            readers["right"],
            max_skew_s=config.cameras.max_skew_s,
            timeout_s=grab_timeout_s,
        )
        if params is None:
            move_timeout_s = max(
                config.cameras.left.move_timeout_s, config.cameras.right.move_timeout_s
            )
            params = CycleParams(move_timeout_s=move_timeout_s)
        self.params = params
        conductors = config_conductors(config)
        self._views: dict[str, _ViewState] = {}
        for view in config.views:
            flagged = FlaggedPoints(view.name)
            detectors: list[Detector] = [flagged, *(make() for make in detector_factories)]
            context = ViewContext(
                view=view,
                cameras=self.cameras,
                grabber=self.grabber,
                conductors=conductors,
                thresholds=config.thresholds,
                detectors=detectors,
                session_factory=session_factory,
                data_dir=self.data_dir,
                # The view's [views.preprocess] decides its capture, whatever params held.
                params=replace(params, preprocess=preprocessing_of(view.preprocess)),
                store=store,
            )
            self._views[view.name] = _ViewState(view, flagged, context)
        self._camera_lock = threading.Lock()  # the domes: one view at a time
        self._camera_holder: str | None = None
        self._checks: dict[str, _CameraCheck] = {}
        self._check_lock = threading.Lock()
        self._next_runs: Callable[[], Mapping[str, datetime | None]] | None = None
        self._secrets = [
            s
            for s in (
                config.cameras.left.password.get_secret_value(),
                config.cameras.right.password.get_secret_value(),
            )
            if s
        ]

    def __repr__(self) -> str:
        return f"Monitor(tower_id={self.config.tower_id!r}, views={list(self._views)!r})"

    # --- wiring ----------------------------------------------------------------------------

    def set_next_runs(self, next_runs: Callable[[], Mapping[str, datetime | None]]) -> None:
        """Where status() reads the views' next scheduled runs (the scheduler)."""
        self._next_runs = next_runs

    def load_calibration_files(self) -> list[str]:
        """Parse every view's configured calibration file (InputError naming a bad one);
        the views that have none active and so will import theirs."""
        pending: list[str] = []
        for name, state in self._views.items():
            path = state.config.calibration_file
            if path is None:
                continue
            state.calibration_file = read_calibration_file(path)
            if self._active_calibration_id(name) is None:
                pending.append(name)
        return pending

    def import_pending_calibrations(self) -> dict[str, int]:
        """Import the configured calibration of every view that has none active (best
        effort: a camera problem is logged and the import retried before the next cycle)."""
        imported: dict[str, int] = {}
        for name, state in self._views.items():
            if state.calibration_file is None or self.shutdown.is_set():
                continue
            if not state.lock.acquire(blocking=False):
                continue  # a cycle of the view runs; it imports itself
            try:
                with self._hold_cameras(name):
                    cal_id = self._import_if_needed(state)
            except CycleBusy as exc:
                logger.info("view %s: calibration import postponed: %s", name, exc)
                continue
            finally:
                state.lock.release()
            if cal_id is not None:
                imported[name] = cal_id
            elif self._active_calibration_id(name) is None:
                break  # the domes failed: the other views would wait out the same timeouts
        return imported

    # --- MonitorService --------------------------------------------------------------------

    def view_names(self) -> list[str]:
        """Configured views, in config order."""
        return list(self._views)

    def status(self) -> MonitorStatus:
        """Cameras (reader health and the last health check) and views (schedule, queue)."""
        runs: Mapping[str, datetime | None] = self._next_runs() if self._next_runs else {}
        views = tuple(
            ViewRuntime(
                name=name,
                enabled=state.config.enabled,
                interval_s=state.config.interval_s,
                running=state.lock.locked(),
                next_run=runs.get(name),
                pending_flags=state.flagged.pending,
                relative_orientation=(
                    state.active.orientation.summary()
                    if state.active is not None and state.active.orientation is not None
                    else None
                ),
            )
            for name, state in self._views.items()
        )
        problems = {
            name: state.calibration_problem
            for name, state in self._views.items()
            if state.calibration_problem
        }
        extra: dict[str, Any] = {}
        if problems:
            extra["calibration_problems"] = problems
        if self._camera_holder is not None:
            extra["cameras_held_by"] = self._camera_holder
        stats = self.store.stats() if self.store is not None else None
        if stats is not None:
            extra["store_and_forward"] = {
                "queued": stats.records,
                "bytes": stats.bytes,
                "oldest_age_s": stats.oldest_age_s,
                "dropped": stats.dropped_total,
                "rejected": stats.rejected_total,
            }
        cameras = tuple(self._camera_health(side) for side in SIDES)
        return MonitorStatus(self.config.tower_id, self.started_at, cameras, views, extra)

    def flag(self, view: str, candidate: Candidate) -> None:
        """Queue an externally flagged point for the view's next cycle (FlagQueueFull)."""
        self._state(view).flagged.flag(candidate)

    def run_cycle_now(self, view: str) -> int:
        """Run one cycle of the view now (trigger "api") and wait for it; its cycle id.

        MonitorError when the database was away and the results were queued on disk."""
        outcome = self.run_view_cycle(view, "api")
        if outcome.cycle_id is None:
            raise MonitorError(
                f"view {view}: the database is unavailable; the cycle ran ({outcome.outcome}) "
                "and its results are queued on disk until it returns"
            )
        return outcome.cycle_id

    def drain_spool(self) -> None:
        """Write queued cycle reports to the database (the scheduler's store-and-forward job)."""
        if self.store is not None:
            self.store.drain()

    def capture_reference(self, view: str) -> ReferenceCapture:
        """Frames and reported poses of both domes where they stand (they are not moved);
        NotAtPresets when a dome stands off the view's preset (another view's cycle, or a
        hand on the dome's web page, turned it): such frames would calibrate another pose."""
        state = self._state(view)
        if not state.lock.acquire(blocking=False):
            raise CycleBusy(f"view {view} is in a cycle or a reference capture")
        try:
            if not self._camera_lock.acquire(timeout=REFERENCE_CAMERA_WAIT_S):
                raise CycleBusy(f"the cameras are in a cycle of view {self._camera_holder}")
            self._camera_holder = view
            try:
                capture = self._capture(view)
                self._check_at_presets(state.config, capture)
                return capture
            finally:
                self._camera_holder = None
                self._camera_lock.release()
        finally:
            state.lock.release()

    def calibration_changed(self, view: str) -> None:
        """Drop the cached active calibration of the view; the next cycle reloads it."""
        self._state(view).stale = True

    def nominal_cameras(self, capture: ReferenceCapture) -> StereoCalibration | None:
        """The cameras as the config's mounts and the capture's PTZ poses put them (GCS,
        nominal), or None when a camera has no mount."""
        mounts = {"left": self.config.cameras.left.mount, "right": self.config.cameras.right.mount}
        h, w = capture.images["left"].shape[:2]
        cams = {}
        for side in SIDES:
            mount, pose = mounts[side], capture.ptz_poses[side]
            if mount is None:
                return None
            cams[side] = nominal_camera(
                mount.position_gcs,
                pose["pan_deg"],
                pose["tilt_deg"],
                pose["zoom"],
                (w, h),
                mount.pan_zero_deg,
                mount.roll_deg,
                mount.f_wide_mm,
                mount.pixel_pitch_um,
            )
        return StereoCalibration((w, h), cams["left"], cams["right"], method="ptz-mount")

    def measure_conductors(
        self, view: str, marks: Mapping[str, Sequence[tuple[float, float]]] | None = None
    ) -> dict[str, Any]:
        """The view's presets, a fresh pair, each phase's sag measured (nothing is changed)."""
        state = self._state(view)
        phases = {c.name for c in state.context.conductors}
        unknown = sorted(set(marks or {}) - phases)
        if unknown:
            raise UnknownConductor(
                f"no conductor {', '.join(unknown)} in the config "
                f"(it lists {', '.join(sorted(phases))})"
            )
        with self._view_at_work(state):
            active = self._current_calibration(state)
            if active is None:
                raise NotCalibrated(
                    state.calibration_problem or f"view {view} has no active calibration"
                )
            try:
                self._goto_presets(state.config)
            except (DeviceError, ValueError) as exc:  # ValueError: a bad preset id
                raise CaptureFailed(f"view {view}: {self._scrub(str(exc))}") from None
            capture = self._capture(view)
        # The fit runs with the cameras and the view free: it is CPU only.
        return measure_view_conductors(
            view, capture, active, state.context.conductors, marks, self.params.registration
        )

    # --- scheduler entry points ------------------------------------------------------------

    def run_view_cycle(self, view: str, trigger: str = "schedule") -> CycleOutcome:
        """One cycle of the view (CycleBusy when the view is busy or the daemon stops)."""
        state = self._state(view)
        with self._view_at_work(state):
            if state.calibration_file is not None:
                self._import_if_needed(state)
            active = self._current_calibration(state)
            outcome = run_cycle(
                state.context,
                active,
                trigger=trigger,
                shutdown=self.shutdown,
                calibration_problem=state.calibration_problem,
            )
        logger.info(
            "view %s: cycle %s (%s) %s%s%s",
            view,
            outcome.cycle_id if outcome.cycle_id is not None else "(no row yet)",
            trigger,
            outcome.outcome,
            f": {outcome.fault}" if outcome.fault else "",
            " [queued: database away]" if outcome.queued else "",
        )
        return outcome

    def health_check(self) -> tuple[CameraHealth, ...]:
        """Ask each dome for its pose; open camera_offline on every view while one is offline
        (device call failed or its stream is down), resolve it once both are back."""
        now = datetime.now(UTC)
        # Both at once: an unreachable dome costs its whole connect timeout.
        with ThreadPoolExecutor(len(self.cameras), thread_name_prefix="health") as pool:
            for future in [
                pool.submit(self._check_camera, side, camera, now)
                for side, camera in self.cameras.items()
            ]:
                future.result()
        health = tuple(self._camera_health(side) for side in SIDES)
        offline = [h for h in health if not h.online]
        message = "; ".join(f"{h.name} camera offline: {h.last_error}" for h in offline)
        with self.session_factory.begin() as session:
            for name in self._views:
                if offline:
                    alarm_store.upsert_device_alarm(
                        session,
                        name,
                        "camera_offline",
                        DEFAULT_DEVICE_SEVERITY["camera_offline"],
                        message,
                        now,
                    )
                else:
                    alarm_store.resolve_device_alarm(session, name, "camera_offline", now)
        return health

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no view holds its lock (a cycle started from the API has ended)."""
        deadline = time.monotonic() + timeout_s
        for state in self._views.values():
            if not state.lock.acquire(timeout=max(0.0, deadline - time.monotonic())):
                return False
            state.lock.release()
        return True

    # --- internals -------------------------------------------------------------------------

    def _state(self, view: str) -> _ViewState:
        try:
            return self._views[view]
        except KeyError:
            raise UnknownView(f"no view named {view!r}") from None

    def _scrub(self, text: str) -> str:
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return text

    @contextmanager
    def _view_at_work(self, state: _ViewState) -> Iterator[None]:
        """The view's lock (CycleBusy if taken or the daemon stops), then the domes."""
        view = state.config.name
        if self.shutdown.is_set():
            raise CycleBusy("the daemon is stopping")
        if not state.lock.acquire(blocking=False):
            raise CycleBusy(f"view {view} is in a cycle or a reference capture")
        try:
            with self._hold_cameras(view):
                yield
        finally:
            state.lock.release()

    @contextmanager
    def _hold_cameras(self, view: str) -> Iterator[None]:
        """Hold the domes for a view; waits for another view's cycle, gives up on shutdown."""
        while not self._camera_lock.acquire(timeout=CAMERA_WAIT_SLICE_S):
            if self.shutdown.is_set():
                raise CycleBusy("the daemon is stopping")
        self._camera_holder = view
        try:
            yield
        finally:
            self._camera_holder = None
            self._camera_lock.release()

    def _active_calibration_id(self, view: str) -> int | None:
        with self.session_factory() as session:
            stmt = select(Calibration.id).where(
                Calibration.view == view, Calibration.active.is_(True)
            )
            return session.scalars(stmt).one_or_none()

    def _current_calibration(self, state: _ViewState) -> ActiveCalibration | None:
        """The view's active calibration, from the cache unless changed; None when there is
        none or it cannot be loaded (then `calibration_problem` says why)."""
        name = state.config.name
        active_id = self._active_calibration_id(name)
        if active_id is None:
            state.active, state.calibration_problem = None, state.import_problem
            return None
        cached = state.active
        stale, state.stale = state.stale, False  # a change notified during the load re-arms it
        if not stale and cached is not None and cached.id == active_id:
            return cached
        try:
            state.active = load_active_calibration(
                self.session_factory, name, self.data_dir, self.params.orientation
            )
        except CalibrationUnusable as exc:
            state.active, state.stale = None, True  # retried next cycle (files may come back)
            state.calibration_problem = str(exc).removeprefix(f"view {name}: ")
            logger.error("view %s: %s", name, state.calibration_problem)
            return None
        state.calibration_problem = None
        if state.active is not None:
            logger.info("view %s: calibration %d loaded", name, state.active.id)
        return state.active

    def _capture(self, view: str) -> ReferenceCapture:
        """Poses before and after one fresh pair; CaptureFailed on any device or stream error."""
        try:
            before = {side: cam.status().position for side, cam in self.cameras.items()}
            pair = self.grabber.grab_pair(time.monotonic())
            after = {side: cam.status().position for side, cam in self.cameras.items()}
        except (DeviceError, CaptureError) as exc:
            raise CaptureFailed(f"view {view}: {self._scrub(str(exc))}") from None
        for side in SIDES:
            moved_deg = pose_error_deg(before[side], after[side])
            zoomed = abs(before[side].zoom - after[side].zoom)
            if moved_deg > STILL_EPS_DEG or zoomed > STILL_EPS_ZOOM:
                raise CaptureFailed(
                    f"view {view}: the {side} camera moved during the capture "
                    f"({moved_deg:.2f}°, zoom {zoomed:.2f}); let it settle and retry"
                )
        return ReferenceCapture(
            images={"left": pair.left.image, "right": pair.right.image},
            ptz_poses={side: _pose_dict(after[side]) for side in SIDES},
            captured_at=min(pair.left.t_utc, pair.right.t_utc),
        )

    def _import_if_needed(self, state: _ViewState) -> int | None:
        """Import the view's calibration file when none is active (caller holds the view and
        camera locks); the new calibration id, or None (one is active, or the capture failed)."""
        cal_file = state.calibration_file
        name = state.config.name
        if cal_file is None or self._active_calibration_id(name) is not None:
            return None
        try:
            self._goto_presets(state.config)
            capture = self._capture(name)
        except (DeviceError, CaptureFailed, ValueError) as exc:  # ValueError: a bad preset id
            logger.warning(
                "view %s: calibration file %s not imported yet: %s",
                name,
                cal_file.path,
                self._scrub(str(exc)),
            )
            return None
        document = cal_file.document
        if cal_file.survey_frames is not None:
            landing = correct_landing(
                cal_file.calibration,
                cal_file.survey_frames,
                capture.images,
                self.params.registration,
            )
            if not landing.accepted:
                state.import_problem = state.calibration_problem = (
                    f"calibration file {cal_file.path} not imported: the domes' turn since its "
                    f"survey cannot be measured ({landing.reason})"
                )
                logger.warning("view %s: %s", name, state.import_problem)
                return None
            document = landed_document(document, landing)
            logger.info(
                "view %s: calibration file %s turned onto the presets' landing: %s",
                name,
                cal_file.path,
                ", ".join(
                    f"{side} {r.angle_deg:.4f} deg" for side, r in landing.registrations.items()
                ),
            )
        try:
            cal_id = self._store_import(name, cal_file, document, capture)
        except (OSError, CaptureFailed) as exc:  # rolled back: nothing is active
            logger.error(
                "view %s: calibration file %s not imported, reference frames not written: %s",
                name,
                cal_file.path,
                exc,
            )
            return None
        state.stale, state.import_problem = True, None
        logger.info("view %s: calibration file %s imported as %d", name, cal_file.path, cal_id)
        return cal_id

    def _store_import(
        self,
        name: str,
        cal_file: CalibrationFile,
        document: dict[str, Any],
        capture: ReferenceCapture,
    ) -> int:
        """Store `document` (the file's, landing-corrected when it names survey frames), write
        the reference frames, activate, in one transaction; the new id."""
        now = datetime.now(UTC)
        rms = [v for v in cal_file.calibration.rms_px().values() if v is not None]
        with self.session_factory.begin() as session:
            row = calibration_store.add_calibration(
                session,
                name,
                document,
                cal_file.calibration.method or "file",
                max(rms) if rms else None,
                "config",
                now,
            )
            paths = {side: calibration_store.reference_path(row.id, side) for side in SIDES}
            for side in SIDES:
                write_atomic(self.data_dir / paths[side], _png(capture.images[side], side))
            calibration_store.activate_calibration(
                session,
                row.id,
                ptz_poses=capture.ptz_poses,
                reference_left_path=paths["left"],
                reference_right_path=paths["right"],
                who="config",
                at=now,
            )
            return row.id

    def _check_at_presets(self, view: ViewConfig, capture: ReferenceCapture) -> None:
        """NotAtPresets unless each dome stands within the preset tolerance of the view's
        preset (a dome that reports no pose for it cannot be checked, and passes)."""
        presets = {"left": view.left_preset_id, "right": view.right_preset_id}
        p = self.params
        for side in SIDES:
            try:
                known = {q.id: q.position for q in self.cameras[side].presets()}
            except DeviceError as exc:
                raise CaptureFailed(f"view {view.name}: {self._scrub(str(exc))}") from None
            target = known.get(presets[side])
            if target is None:
                continue
            pose = capture.ptz_poses[side]
            at = PTZPosition(pose["pan_deg"], pose["tilt_deg"], pose["zoom"])
            off_deg = pose_error_deg(at, target)
            if off_deg > p.preset_tolerance_deg or abs(at.zoom - target.zoom) > p.zoom_tolerance:
                raise NotAtPresets(
                    f"view {view.name}: the {side} dome stands {off_deg:.2f}° (zoom "
                    f"{at.zoom:.2f} for {target.zoom:.2f}) from its preset {presets[side]}; "
                    "drive both domes to the view's presets (a cycle of the view does) and "
                    "retry without moving them"
                )

    def _goto_presets(self, view: ViewConfig) -> None:
        """Both domes to the view's presets, waiting until each stands at (or still near) it."""
        presets = {"left": view.left_preset_id, "right": view.right_preset_id}
        for side in SIDES:
            self.cameras[side].goto_preset(presets[side])
        for side in SIDES:
            camera = self.cameras[side]
            known = {p.id: p.position for p in camera.presets()}
            target = known.get(presets[side])
            p = self.params
            if target is not None:
                wait_for_preset(
                    camera,
                    target,
                    tolerance_deg=p.preset_tolerance_deg,
                    settle_s=p.settle_s,
                    timeout_s=p.move_timeout_s,
                    poll_s=p.poll_s,
                    zoom_tolerance=p.zoom_tolerance,
                )
            else:  # the dome does not report preset poses: wait until it stands still
                wait_for_preset(
                    camera,
                    camera.status().position,
                    tolerance_deg=360.0,
                    settle_s=IMPORT_SETTLE_S,
                    timeout_s=p.move_timeout_s,
                    poll_s=p.poll_s,
                    zoom_tolerance=math.inf,
                )

    def _check_camera(self, side: str, camera: PTZCamera, now: datetime) -> None:
        """Record one camera's health check; log when it goes offline or comes back."""
        try:
            position = camera.status().position
            previous = self._checks.get(side)
            if previous is None or not previous.online:
                info = camera.device_info()
                logger.info(
                    "%s camera online: %s %s, firmware %s",
                    side,
                    info.manufacturer,
                    info.model,
                    info.firmware,
                )
            check = _CameraCheck(True, None, now, position)
        except DeviceError as exc:
            check = _CameraCheck(False, self._scrub(str(exc)), now, None)
        with self._check_lock:
            previous = self._checks.get(side)
            self._checks[side] = check
        if not check.online and (previous is None or previous.online):
            logger.warning("%s camera offline: %s", side, check.error)

    def _camera_health(self, side: str) -> CameraHealth:
        """A camera as last seen: device check (if any) and the reader's health now."""
        reader = self.readers[side].health()
        with self._check_lock:
            check = self._checks.get(side)
        stream_down = reader.state is StreamState.DOWN
        if check is None:
            online = reader.state is StreamState.STREAMING
        else:
            online = check.online and not stream_down
        error = check.error if check is not None and check.error else None
        if error is None and stream_down:
            error = f"stream down: {reader.last_error}"
        position = check.position if check is not None else None
        return CameraHealth(
            name=side,
            online=online,
            stream_state=reader.state.value,
            last_frame_age_s=reader.last_frame_age_s,
            last_error=self._scrub(error) if error else None,
            checked_at=check.checked_at if check is not None else None,
            pan_deg=position.pan_deg if position else None,
            tilt_deg=position.tilt_deg if position else None,
            zoom=position.zoom if position else None,
        )
