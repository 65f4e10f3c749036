"""Test doubles and fixtures' helpers of the API tests: a FakeMonitor, database copies, keys.

`FakeMonitor` implements `monitoring.service.MonitorService` with switchable failures: a busy
view, a failing reference capture, unusable images, a failing daemon. Its cycles are written
to the database for real (through storage.cycles), from its own sessions, like the daemon's.
"""

from __future__ import annotations

import functools
import shutil
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.formats.survey_file import survey_to_dict
from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.monitoring.detector import Candidate, FlaggedPoints
from towerwatch.monitoring.service import (
    CameraHealth,
    CaptureFailed,
    CycleBusy,
    MonitorError,
    MonitorService,
    MonitorStatus,
    NotAtPresets,
    NotCalibrated,
    ReferenceCapture,
    UnknownConductor,
    UnknownView,
    ViewRuntime,
)
from towerwatch.sim.observe import simulate_survey
from towerwatch.sim.scene import load_scene
from towerwatch.storage import migrate
from towerwatch.storage.alarms import ClearanceObservation, upsert_clearance_alarm
from towerwatch.storage.apikeys import create_api_key, revoke_api_key
from towerwatch.storage.calibrations import add_calibration, get_active_calibration
from towerwatch.storage.cycles import (
    CycleRecord,
    MeasurementRecord,
    add_measurement,
    finish_cycle,
    start_cycle,
)
from towerwatch.storage.engine import make_engine, make_session_factory

CURSOR_KEY = b"api-test-cursor-key-0123456789"
T0 = datetime(2025, 6, 1, 12, 0, tzinfo=UTC)
ROLES = ("viewer", "operator", "admin")
SECRET = "hunter2-camera-password"
IMAGE_SIZE = (1920, 1080)  # the demo scene's (width, height)


# -- database -----------------------------------------------------------------------------


def migrate_template(directory: Path) -> Path:
    """A database file migrated to head; tests work on copies of it."""
    path = directory / "template.db"
    migrate.upgrade(f"sqlite:///{path}")
    return path


@contextmanager
def database_copy(template: Path, directory: Path) -> Iterator[sessionmaker[Session]]:
    """A session factory over a fresh copy of the template database."""
    path = directory / "api.db"
    shutil.copy(template, path)
    engine = make_engine(f"sqlite:///{path}")
    try:
        yield make_session_factory(engine)
    finally:
        engine.dispose()


def seed_keys(factory: sessionmaker[Session]) -> dict[str, str]:
    """Tokens of one key per role ("<role>-key") and of a revoked admin key ("revoked")."""
    tokens: dict[str, str] = {}
    with factory.begin() as s:
        for role in ROLES:
            tokens[role], _ = create_api_key(s, f"{role}-key", role)
        tokens["revoked"], revoked = create_api_key(s, "old-admin", "admin")
        revoke_api_key(s, revoked.id)
    return tokens


def auth(token: str) -> dict[str, str]:
    """The Authorization header of a token."""
    return {"Authorization": f"Bearer {token}"}


def count_rows(factory: sessionmaker[Session], model: type[Any]) -> int:
    """How many rows a table holds."""
    with factory() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def add_cycle(
    factory: sessionmaker[Session],
    view: str,
    started: datetime,
    outcome: str = "clear",
    *,
    snapshot_path: str | None = None,
    measurements: int = 0,
    trigger: str = "schedule",
) -> int:
    """A finished cycle (with some measurements), committed; its id."""
    with factory.begin() as s:
        active = get_active_calibration(s, view)
        cycle = start_cycle(s, view, None if active is None else active.id, started, trigger)
        for i in range(measurements):
            add_measurement(s, cycle.id, measurement(started, clearance_m=5.0 + i))
        finish_cycle(
            s, cycle.id, cycle_record(started + timedelta(seconds=3), outcome, snapshot_path)
        )
        return cycle.id


def cycle_record(finished: datetime, outcome: str, snapshot_path: str | None = None) -> CycleRecord:
    """A plausible finished-cycle record."""
    return CycleRecord(
        finished=finished,
        outcome=outcome,
        fault="left camera offline" if outcome == "device_fault" else None,
        capture_left_at=finished - timedelta(seconds=1),
        capture_right_at=finished - timedelta(seconds=1) + timedelta(milliseconds=8),
        skew_s=0.008,
        ptz_poses={"left": {"pan_deg": 10.0, "tilt_deg": -5.0, "zoom": 1.0}},
        registration_residual_px=0.4,
        stage_timings_s={"capture": 0.2, "triangulate": 0.01},
        snapshot_path=snapshot_path,
        detections=1,
    )


def measurement(at: datetime, clearance_m: float, source: str = "baseline") -> MeasurementRecord:
    """A measured point below conductor A (GCS metres)."""
    return MeasurementRecord(
        measured_at=at,
        X_gcs=(1.0, 60.0, 20.0 - clearance_m),
        sigma_gcs_m=(0.1, 0.3, 0.1),
        height_m=20.0 - clearance_m,
        clearance_m=clearance_m,
        clearance_sigma_m=0.2,
        clearance_vertical_m=clearance_m,
        clearance_vertical_sigma_m=0.2,
        clearance_horizontal_m=None,
        clearance_horizontal_sigma_m=None,
        conductor="A",
        object_class="crane",
        source=source,
    )


# -- surveys ------------------------------------------------------------------------------


def good_survey(seed: int = 0) -> dict[str, Any]:
    """The demo scene's pole survey with 0.3 px click noise (it calibrates)."""
    survey = simulate_survey(load_scene("demo"), np.random.default_rng(seed), sigma_px=0.3)
    return survey_to_dict(survey)


def good_calibration_document(seed: int = 0) -> dict[str, Any]:
    """The calibration document of good_survey(seed) (towerwatch.calibration/1)."""
    survey = simulate_survey(load_scene("demo"), np.random.default_rng(seed), sigma_px=0.3)
    return calibration_to_dict(calibrate_survey(survey))


# -- the fake daemon ----------------------------------------------------------------------


def fake_images(size: tuple[int, int] = IMAGE_SIZE, seed: int = 7) -> dict[str, NDArray[np.uint8]]:
    """Seeded BGR frames of size (width, height), one per side: stripes plus sparse noise."""
    return {side: image.copy() for side, image in _fake_images(size, seed).items()}


@functools.cache
def _fake_images(size: tuple[int, int], seed: int) -> dict[str, NDArray[np.uint8]]:
    rng = np.random.default_rng(seed)
    width, height = size
    u = np.arange(width)[None, :]
    v = np.arange(height)[:, None]
    images = {}
    for k, side in enumerate(("left", "right")):
        image = np.empty((height, width, 3), np.uint8)
        image[..., 0] = (u // 8 + k) % 256
        image[..., 1] = (v // 8) % 256
        image[..., 2] = ((u + v) // 16) % 256
        image[::97, ::89] = rng.integers(0, 256, image[::97, ::89].shape, dtype=np.uint8)
        images[side] = image
    return images


class FakeMonitor:
    """A MonitorService whose failures are switched on by attributes.

    - ``busy``: views whose cycle lock is held (run_cycle_now / capture_reference: CycleBusy)
    - ``capture_error``: reason of CaptureFailed from capture_reference
    - ``off_preset``: reason of NotAtPresets from capture_reference
    - ``daemon_error``: reason of a plain MonitorError from every call but view_names
    - ``images``: what capture_reference returns (replace to test unusable frames)
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        views: tuple[str, ...] = ("span12",),
        *,
        max_pending: int = 4,
        tower_id: str = "T-042",
    ) -> None:
        self.session_factory = session_factory
        self.views = views
        self.tower_id = tower_id
        self.started_at = T0 - timedelta(days=1)
        self.queues = {view: FlaggedPoints(view, max_pending) for view in views}
        self.busy: set[str] = set()
        self.capture_error: str | None = None
        self.off_preset: str | None = None  # NotAtPresets from capture_reference
        self.mount_nominal: StereoCalibration | None = None  # nominal_cameras' answer
        self.nominal_asked_for: dict[str, Any] | None = None
        self.conductor_error: str | None = None  # NotCalibrated from measure_conductors
        self.conductor_calls: list[tuple[str, dict[str, Any] | None]] = []
        self.conductor_answer: dict[str, Any] = {
            "calibration_id": 1,
            "measured": 1,
            "conductors": [
                {
                    "name": "A",
                    "model_sag_m": 10.0,
                    "sag_m": 11.42,
                    "sigma_sag_m": 0.03,
                    "rms_m": 0.05,
                    "points_used": 19,
                    "refused": {"ambiguous": 9},
                    "error": None,
                }
            ],
        }
        self.daemon_error: str | None = None
        self.images: dict[str, Any] = fake_images()
        self.ptz_poses = {
            "left": {"pan_deg": 12.5, "tilt_deg": -4.0, "zoom": 1.0},
            "right": {"pan_deg": 11.0, "tilt_deg": -4.2, "zoom": 1.0},
        }
        self.cameras = (
            CameraHealth("left", True, "live", 0.2, None, T0),
            CameraHealth(
                "right",
                False,
                "down",
                None,
                f"rtsp://admin:{SECRET}@192.0.2.7:554/Streaming/101 timed out",
                T0,
                pan_deg=11.0,
            ),
        )
        self.cycle_outcome = "clear"
        self.cycles_run: list[int] = []
        self.extra: dict[str, Any] = {}  # MonitorStatus.extra (e.g. store_and_forward)
        # (view, id of the view's active calibration as the daemon could read it then)
        self.changed: list[tuple[str, int | None]] = []
        self._lock = threading.Lock()

    def _check(self, view: str) -> None:
        if self.daemon_error is not None:
            raise MonitorError(self.daemon_error)
        if view not in self.views:
            raise UnknownView(f"no view {view!r}")

    def _hold(self, view: str) -> None:
        self._check(view)
        if view in self.busy:
            raise CycleBusy(f"view {view} is in a cycle")

    def view_names(self) -> list[str]:
        """Configured views, in config order."""
        return list(self.views)

    def status(self) -> MonitorStatus:
        """Cameras and views as they are now."""
        if self.daemon_error is not None:
            raise MonitorError(self.daemon_error)
        views = tuple(
            ViewRuntime(
                name=view,
                enabled=True,
                interval_s=300.0,
                running=view in self.busy,
                next_run=T0 + timedelta(minutes=5),
                pending_flags=self.queues[view].pending,
            )
            for view in self.views
        )
        return MonitorStatus(self.tower_id, self.started_at, self.cameras, views, dict(self.extra))

    def flag(self, view: str, candidate: Candidate) -> None:
        """Queue a candidate (FlagQueueFull past max_pending)."""
        self._check(view)
        self.queues[view].flag(candidate)

    def taken(self, view: str) -> list[Candidate]:
        """Everything flagged for the view so far (emptying its queue), for assertions."""
        return self.queues[view].detect()

    def run_cycle_now(self, view: str) -> int:
        """Write one finished cycle of the view (from the daemon's own session); its id."""
        self._hold(view)
        with self._lock:
            started = datetime.now(UTC)
            with self.session_factory.begin() as s:
                active = get_active_calibration(s, view)
                cycle = start_cycle(s, view, active.id if active else None, started, "api")
                add_measurement(s, cycle.id, measurement(started, 7.5, source="flagged"))
                finish_cycle(s, cycle.id, cycle_record(datetime.now(UTC), self.cycle_outcome))
                cycle_id = cycle.id
            self.cycles_run.append(cycle_id)
        return cycle_id

    def capture_reference(self, view: str) -> ReferenceCapture:
        """The frames and poses where the cameras stand (CaptureFailed when switched on)."""
        self._hold(view)
        if self.capture_error is not None:
            raise CaptureFailed(self.capture_error)
        if self.off_preset is not None:
            raise NotAtPresets(self.off_preset)
        return ReferenceCapture(dict(self.images), dict(self.ptz_poses), datetime.now(UTC))

    def measure_conductors(
        self, view: str, marks: Mapping[str, Sequence[tuple[float, float]]] | None = None
    ) -> dict[str, Any]:
        """`conductor_answer` for the view (NotCalibrated / UnknownConductor / CaptureFailed
        when `conductor_error` / an unknown mark / `capture_error` say so)."""
        self._hold(view)
        self.conductor_calls.append((view, None if marks is None else dict(marks)))
        if self.capture_error is not None:
            raise CaptureFailed(self.capture_error)
        if self.conductor_error is not None:
            raise NotCalibrated(self.conductor_error)
        unknown = set(marks or {}) - {"A", "B", "C"}
        if unknown:
            raise UnknownConductor(f"no conductor {', '.join(sorted(unknown))} in the config")
        return {"view": view, **self.conductor_answer}

    def nominal_cameras(self, capture: ReferenceCapture) -> StereoCalibration | None:
        """`mount_nominal`: what the config's mounts would give (None: no mounts); the
        capture's poses are kept in `nominal_asked_for`."""
        self.nominal_asked_for = dict(capture.ptz_poses)
        return self.mount_nominal

    def calibration_changed(self, view: str) -> None:
        """Record the call and which calibration the daemon would load now."""
        self._check(view)
        with self.session_factory() as s:
            active = get_active_calibration(s, view)
            self.changed.append((view, None if active is None else active.id))


def as_service(monitor: FakeMonitor) -> MonitorService:
    """The fake, typed as the protocol (mypy checks that it conforms)."""
    return monitor


def seed_world(
    factory: sessionmaker[Session], data_dir: Path, view: str, document: dict[str, Any]
) -> dict[str, Any]:
    """One cycle with a snapshot file, its active clearance alarm and an inactive calibration
    of `view`; the ids a route's path needs (alarm_id, cycle_id, calibration_id, view)."""
    (data_dir / "snapshots").mkdir(parents=True)
    (data_dir / "snapshots/a.jpg").write_bytes(b"\xff\xd8\xff\xe0 jpeg")
    cycle_id = add_cycle(factory, view, T0, snapshot_path="snapshots/a.jpg", measurements=1)
    with factory.begin() as s:
        alarm = upsert_clearance_alarm(
            s,
            ClearanceObservation(
                view=view,
                fingerprint=f"{view}:clearance:0:30",
                severity="warning",
                clearance_m=5.0,
                height_m=15.0,
                position_gcs=(1.0, 60.0, 15.0),
                seen_at=T0,
                snapshot_path="snapshots/a.jpg",
            ),
        )
        calibration = add_calibration(s, view, document, "resection", 0.3, "cli", T0)
        return {
            "alarm_id": alarm.id,
            "cycle_id": cycle_id,
            "calibration_id": calibration.id,
            "view": view,
        }
