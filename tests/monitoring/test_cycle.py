"""Surveillance cycles on the simulated pair over loopback, with the real protocols and database.

One module-wide rig (`cycle_fixtures.start_rig`): the demo scene's domes driven over ONVIF (left)
and ISAPI (right), RTSP readers, a migrated SQLite database, one view calibrated the way
production does. Tests run in file order and share the database; each looks only at the rows
its own cycles wrote, and leaves no clearance alarm open behind it.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from cycle_fixtures import (
    FAST,
    SIM_LANDING_SIGMA_DEG,
    VIEW,
    Calibrated,
    Rig,
    crane_geometry,
    ray_hit,
    stands_in_scene,
    start_rig,
)
from sqlalchemy import func, select

from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.camera import Camera, cam_from_gcs, project, rays_gcs
from towerwatch.geometry.conductor import clearance_to, nearest_clearance
from towerwatch.monitoring import cycle as cycle_mod
from towerwatch.monitoring import snapshot as snapshot_mod
from towerwatch.monitoring.baseline import BaselineDetector
from towerwatch.monitoring.cycle import (
    ActiveCalibration,
    CalibrationUnusable,
    ConfirmParams,
    CycleOutcome,
    ViewContext,
    load_active_calibration,
    run_cycle,
)
from towerwatch.monitoring.detector import Candidate, DetectionInput
from towerwatch.monitoring.stereo_detector import StereoDetector
from towerwatch.sim.optics import camera_at
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import Obstacle
from towerwatch.storage import calibrations as calibration_store
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.forward import StoreAndForward
from towerwatch.storage.models import Alarm, Cycle, Measurement
from towerwatch.storage.spool import Spool

STAGES = ("ptz", "capture", "registration", "detection", "measurement", "rules", "storage")


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    r = start_rig(tmp_path_factory.mktemp("cycle"))
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(scope="module")
def calibrated(rig: Rig) -> Calibrated:
    """Calibrated where the domes landed; later gotos land exactly on the preset (a fixed
    offset from that pose, which registration corrects), unless a test scatters them."""
    cal = rig.calibrate(seed=3)
    rig.set_landing_sigma(0.0)
    return cal


@pytest.fixture
def scattered(rig: Rig) -> Iterator[None]:
    """Preset landings scatter as the sim's (and a real dome's) do: a new pose every goto."""
    rig.set_landing_sigma(SIM_LANDING_SIGMA_DEG)
    try:
        yield
    finally:
        rig.set_landing_sigma(0.0)


@pytest.fixture(scope="module")
def active(rig: Rig, calibrated: Calibrated) -> ActiveCalibration:
    act = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert act is not None and act.id == calibrated.id
    return act


# ---------------------------------------------------------------- helpers


def _true_camera(rig: Rig, side: str = "left") -> Camera:
    """Where the dome points now (the sim head's true pose)."""
    spec = rig.scene.left if side == "left" else rig.scene.right
    return camera_at(spec, rig.sim.cameras[side].ptz.position())


def _billboard_point(cam: Camera, uv: tuple[float, float], depth_of: np.ndarray) -> np.ndarray:
    """The GCS point seen at pixel uv at the camera depth of `depth_of` (a tree crown disc)."""
    ray = rays_gcs(cam, [uv])[0]
    z_target = cam_from_gcs(cam, depth_of[None])[0, 2]
    step = z_target / float((cam.R @ ray)[2])
    return cam.center_gcs + step * ray


def _alarms(rig: Rig, **where: Any) -> list[Alarm]:
    with rig.session_factory() as s:
        stmt = select(Alarm).where(*(getattr(Alarm, k) == v for k, v in where.items()))
        return list(s.scalars(stmt.order_by(Alarm.id)))


def _cycle_row(rig: Rig, cycle_id: int) -> Cycle:
    with rig.session_factory() as s:
        row = s.get(Cycle, cycle_id)
        assert row is not None
        return row


def _measurements(rig: Rig, cycle_id: int) -> list[Measurement]:
    with rig.session_factory() as s:
        stmt = select(Measurement).where(Measurement.cycle_id == cycle_id)
        return list(s.scalars(stmt.order_by(Measurement.id)))


def _count(rig: Rig, model: type) -> int:
    with rig.session_factory() as s:
        return int(s.scalar(select(func.count()).select_from(model)) or 0)


def _clear_all(rig: Rig, active: ActiveCalibration) -> CycleOutcome:
    """One clean cycle resolving every open clearance alarm of the view (resolve after 1)."""
    out = run_cycle(rig.context(params=replace(FAST, resolve_after_n=1)), active)
    assert out.outcome == "clear", out.fault
    assert not _alarms(rig, kind="clearance", active=True)
    assert not _alarms(rig, kind="device", active=True)
    return out


class _Spy:
    """A PTZ camera wrapper counting goto_preset calls."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.name, self.gotos = inner, inner.name, 0

    def goto_preset(self, preset_id: str) -> None:
        self.gotos += 1
        self.inner.goto_preset(preset_id)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class _Failing:
    """A detector that fails like a detector meeting a picture it cannot handle."""

    name = "broken"

    def detect(self, inp: DetectionInput) -> list[Candidate]:  # noqa: ARG002
        raise ValueError("cannot read this picture")


class _Trigger:
    """A detector that sets the shutdown event (as SIGTERM would mid-cycle) and flags a point."""

    name = "trigger"

    def __init__(self, event: threading.Event, candidate: Candidate) -> None:
        self.event, self.candidate = event, candidate

    def detect(self, inp: DetectionInput) -> list[Candidate]:  # noqa: ARG002
        self.event.set()
        return [self.candidate]


class _Projecting:
    """An external detector that knows GCS points: their pixels in this capture's images.

    It projects with the capture's drift-corrected cameras (`inp.calibration`), as a detector
    that found the point in both images would report it; `with_right` gives the right pixel
    too (no matching needed).
    """

    name = "projecting"

    def __init__(self, points: list[np.ndarray], with_right: bool = True) -> None:
        self.points, self.with_right = points, with_right

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        out = []
        for X in self.points:
            uv_l = project(inp.calibration.left, X[None])[0]
            uv_r = project(inp.calibration.right, X[None])[0]
            out.append(
                Candidate(
                    uv_left=(float(uv_l[0]), float(uv_l[1])),
                    uv_right=(float(uv_r[0]), float(uv_r[1])) if self.with_right else None,
                    object_class="tree",
                    source="ml:test",
                )
            )
        return out


# T3 grows under phase C: crown centre (6, 230, 7), radius 3 m; its top is 6.6 m below C.
T3_CENTRE = np.array([6.0, 230.0, 7.0])
T3_UPPER = T3_CENTRE + np.array([0.0, 0.0, 2.0])


def _tree_alarm() -> _Projecting:
    """A detector reporting a point high on T3's crown: a notice alarm under phase C."""
    return _Projecting([T3_UPPER])


# ---------------------------------------------------------------- the active calibration


def test_no_calibration_loads_as_none_and_a_broken_one_is_refused_by_name(rig: Rig) -> None:
    assert load_active_calibration(rig.session_factory, "nowhere", rig.data_dir) is None
    from datetime import UTC, datetime

    now = datetime.now(UTC)
    with rig.session_factory() as s:
        row = calibration_store.add_calibration(
            s, "broken", {"format": "nope"}, "resection", 0.3, "test", now
        )
        calibration_store.activate_calibration(
            s,
            row.id,
            ptz_poses={},
            reference_left_path="calibrations/missing.left.png",
            reference_right_path="calibrations/missing.right.png",
            who="test",
            at=now,
        )
        s.commit()
    with pytest.raises(CalibrationUnusable, match="view broken: active calibration"):
        load_active_calibration(rig.session_factory, "broken", rig.data_dir)


def test_the_active_calibration_brings_its_references_and_poses(
    active: ActiveCalibration, calibrated: Calibrated
) -> None:
    assert set(active.references) == {"left", "right"}
    for side in ("left", "right"):
        ref = active.references[side]
        assert ref.image.shape == (1080, 1920, 3) and ref.name == side
        assert ref.camera is active.calibration.camera(side)
        pose = active.ptz_poses[side]
        assert isinstance(pose, PTZPosition)
        assert abs(pose.pan_deg - calibrated.poses[side].pan_deg) < 0.11  # ISAPI: 0.1 deg steps
    # The calibration made from the survey matches the true cameras at that pose.
    for side in ("left", "right"):
        fitted, truth = active.calibration.camera(side), calibrated.true_cameras[side]
        assert np.linalg.norm(fitted.center_gcs - truth.center_gcs) < 0.5


# ---------------------------------------------------------------- cycles


@pytest.mark.usefixtures("scattered")
def test_a_clear_cycle_records_its_captures_poses_and_stages(
    rig: Rig, active: ActiveCalibration
) -> None:
    out = run_cycle(rig.context(), active, trigger="manual")
    assert out.outcome == "clear" and out.fault is None and out.alarms_raised == ()
    assert set(out.stage_timings_s) == set(STAGES)
    row = _cycle_row(rig, out.cycle_id)
    assert row.state == "done" and row.outcome == "clear" and row.trigger == "manual"
    assert row.calibration_id == active.id and row.view == VIEW
    assert row.capture_left_at is not None and row.capture_right_at is not None
    assert row.skew_s is not None and 0 <= row.skew_s <= 0.1
    assert row.finished is not None and row.finished >= row.capture_left_at >= row.started
    assert row.registration_residual_px is not None and row.registration_residual_px < 0.5
    assert set(row.ptz_poses or {}) == {"left", "right"}
    assert set(row.stage_timings_s or {}) == set(STAGES)
    assert row.detections == 0 and row.snapshot_path is None
    assert not _alarms(rig, kind="clearance")


@pytest.mark.usefixtures("scattered")
def test_flagged_points_on_a_tree_top_are_measured_against_the_truth_or_not_at_all(
    rig: Rig, active: ActiveCalibration
) -> None:
    # Nine points on the upper crown of T3, clicked where the dome points now; the next
    # landing moves the picture by a few pixels, so the truth is computed after the cycle.
    # The crown's leaf texture repeats: some points may be refused as ambiguous, never guessed.
    for dx in (-1.0, 0.0, 1.0):
        for dz in (1.5, 2.0, 2.5):
            uv = project(_true_camera(rig), (T3_CENTRE + [dx, 0.0, dz])[None])[0]
            point = (float(uv[0]), float(uv[1]))
            rig.flagged.flag(Candidate(uv_left=point, object_class="tree", source="operator"))
    out = run_cycle(rig.context(), active)
    cam_now = _true_camera(rig)
    assert len(out.measured) + len(out.not_measured) == 9 and len(out.measured) >= 1
    assert all(nm.stage == "match" for nm in out.not_measured)
    rows = _measurements(rig, out.cycle_id)
    assert len(rows) == len(out.measured)
    for m, row in zip(out.measured, rows, strict=True):
        truth = _billboard_point(cam_now, m.uv_left, T3_CENTRE)
        assert row.source == "operator" and row.object_class == "tree"
        sigma = np.array([row.sigma_x_m, row.sigma_y_m, row.sigma_z_m])
        error = np.abs(np.array(row.position_gcs) - truth)
        assert np.all(error <= 3 * sigma + 0.1), (row.position_gcs, truth, sigma)
        assert row.height_m == pytest.approx(row.z_gcs) and abs(row.height_m - truth[2]) < 0.5
        true_clearance = nearest_clearance(rig.conductors, truth)
        assert row.conductor == true_clearance.conductor == "C"
        assert row.clearance_sigma_m is not None and row.clearance_m is not None
        assert abs(row.clearance_m - true_clearance.distance_m) <= 3 * row.clearance_sigma_m + 0.1
    # 6.6-8 m under phase C: inside the 15 m protection zone, a notice for a tree.
    assert out.outcome == "alarm" and out.alarms_raised
    alarms = _alarms(rig, kind="clearance", active=True)
    assert {a.id for a in alarms} == set(out.alarms_raised)
    assert all(a.severity == "notice" and a.conductor == "C" for a in alarms)
    linked = {row.alarm_id for row in _measurements(rig, out.cycle_id)}
    assert {a.id for a in alarms} <= linked
    assert out.snapshot_path is not None
    assert all(a.snapshot_path == out.snapshot_path for a in alarms)
    assert _cycle_row(rig, out.cycle_id).snapshot_path == out.snapshot_path
    image = cv2.imread(str(rig.data_dir / out.snapshot_path))
    assert image is not None and image.shape == (1080, 1920, 3)
    _clear_all(rig, active)


def test_a_flagged_box_goes_through_the_silhouette_top_never_its_top_centre(
    rig: Rig, active: ActiveCalibration
) -> None:
    """The cycle hands a flagged box to `monitoring.box_top`. A boxed 1.72 m person 78 m out
    is measured at its head's fitted top (1.672 m, sigma 0.041 m, in one run), or, when the
    13 px head gives the side fits too few rows (as in a CI run), not measured with that
    reason: never a guess. A box on empty ground is not measured, with the reason. The
    measurement itself is tested on the paper site (tests/vision/test_height_e2e.py)."""
    person = Obstacle("person", (2.0, 78.0, 0.0), 1.72, kind="person", width_m=0.5)
    rig.sim.put_obstacle(person)
    try:
        rig.flush_frames()
        cam = _true_camera(rig)
        corners = np.array(
            [[2.0 + dx, 78.0 + dy, z] for dx in (-0.4, 0.4) for dy in (-0.4, 0.4) for z in (0, 1.8)]
        )
        uv = project(cam, corners)
        box = (*uv.min(axis=0) - 6.0, *uv.max(axis=0) + 6.0)
        rig.flagged.flag(Candidate(box_left=box, object_class="person", source="operator"))
        empty = (box[0] + 300.0, box[1], box[2] + 300.0, box[3])  # the same size, 300 px right
        rig.flagged.flag(Candidate(box_left=empty, object_class="person", source="operator"))
        out = run_cycle(rig.context(), active)
    finally:
        rig.sim.remove_obstacle("person")
        rig.flush_frames()
    reasons = {
        nm.candidate.region_left or nm.candidate.box_left: nm.reason for nm in out.not_measured
    }
    assert reasons.pop(empty) == "flagged box: nothing in it differs from the reference frame"
    if out.measured:
        (m,) = out.measured
        assert m.candidate.region_left == box and m.candidate.sigma_px == 0.15  # box_top's
        assert abs(m.obj.X_gcs[2] - 1.72) <= 0.1 + 3 * m.sigma_gcs_m[2], m.obj.X_gcs
        assert np.hypot(m.obj.X_gcs[0] - 2.0, m.obj.X_gcs[1] - 78.0) < 0.5 + 3 * max(m.sigma_gcs_m)
    else:
        assert reasons.pop(box).startswith("flagged box: no trustworthy silhouette top")
    assert not reasons


def test_a_point_found_in_both_images_is_triangulated_without_matching(
    rig: Rig, active: ActiveCalibration
) -> None:
    out = run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    (m,) = out.measured
    assert m.match_score is None and m.sigma_px == FAST.sigma_px
    error = np.abs(np.array(m.obj.X_gcs) - T3_UPPER)
    assert np.all(error <= 3 * np.array(m.sigma_gcs_m) + 0.1), (m.obj.X_gcs, m.sigma_gcs_m)
    assert _measurements(rig, out.cycle_id)[0].source == "ml:test"
    c = clearance_to(rig.conductors[2], T3_UPPER)
    assert abs(m.obj.clearance.distance_m - c.distance_m) <= 3 * m.obj.clearance.sigma_distance_m
    _clear_all(rig, active)


def test_a_point_matched_along_its_epipolar_line_is_measured_or_refused(
    rig: Rig, active: ActiveCalibration
) -> None:
    # The crown's centre usually matches cleanly; at some landings its leaf texture repeats
    # along the line, and then the match is refused, not guessed.
    out = run_cycle(rig.context(detectors=[_Projecting([T3_CENTRE], with_right=False)]), active)
    if out.not_measured:
        assert out.not_measured[0].stage == "match" and out.measured == ()
    else:
        (m,) = out.measured
        assert m.match_score is not None and m.match_score > 0.8
        assert m.sigma_px >= FAST.min_sigma_px
        error = np.abs(np.array(m.obj.X_gcs) - T3_CENTRE)
        assert np.all(error <= 3 * np.array(m.sigma_gcs_m) + 0.1), (m.obj.X_gcs, m.sigma_gcs_m)
    _clear_all(rig, active)


def test_a_textureless_point_is_not_measured_never_guessed(
    rig: Rig, active: ActiveCalibration
) -> None:
    rig.flagged.flag(Candidate(uv_left=(900.0, 25.0), object_class="other", source="operator"))
    out = run_cycle(rig.context(), active)
    assert out.outcome == "not_measured" and out.measured == ()
    (nm,) = out.not_measured
    assert nm.stage == "match" and "textureless" in nm.reason
    assert _measurements(rig, out.cycle_id) == []
    assert out.fault is not None and "textureless" in out.fault
    assert _cycle_row(rig, out.cycle_id).outcome == "not_measured"


def test_an_unmeasured_point_near_an_open_alarm_keeps_it_from_resolving(
    rig: Rig, active: ActiveCalibration
) -> None:
    run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    (alarm,) = _alarms(rig, kind="clearance", active=True)
    once = replace(FAST, resolve_after_n=1)
    # Sky straight above the tree: cannot be matched, and may be what the alarm was about.
    u_tree = float(project(_true_camera(rig), T3_CENTRE[None])[0, 0])
    rig.flagged.flag(Candidate(uv_left=(u_tree, 30.0), source="operator"))
    held = run_cycle(rig.context(params=once), active)
    assert held.outcome == "not_measured" and held.not_measured[0].stage == "match"
    (still,) = _alarms(rig, kind="clearance", active=True)
    assert still.id == alarm.id and still.clear_cycles == 0
    # Sky far to the side of it: says nothing about the tree, the alarm resolves.
    rig.flagged.flag(Candidate(uv_left=(100.0, 30.0), source="operator"))
    far = run_cycle(rig.context(params=once), active)
    assert far.outcome == "not_measured" and alarm.id in far.resolved_alarms
    assert not _alarms(rig, kind="clearance", active=True)


def test_a_failing_detector_is_recorded_and_the_others_still_run(
    rig: Rig, active: ActiveCalibration
) -> None:
    out = run_cycle(rig.context(detectors=[_Failing(), _tree_alarm()]), active)
    assert out.detector_errors == {"broken": "ValueError: cannot read this picture"}
    assert len(out.measured) == 1 and out.outcome == "alarm"
    assert out.fault is not None and "detector broken failed" in out.fault
    # Alone, the failing detector did not look: not a clear cycle for the open alarm.
    (alarm,) = _alarms(rig, kind="clearance", active=True)
    blind = run_cycle(rig.context([_Failing()], replace(FAST, resolve_after_n=1)), active)
    assert blind.outcome == "not_measured" and blind.resolved_alarms == ()
    (still,) = _alarms(rig, kind="clearance", active=True)
    assert still.id == alarm.id and still.clear_cycles == 0
    _clear_all(rig, active)


def test_a_snapshot_that_cannot_be_written_never_loses_the_alarm(
    rig: Rig, active: ActiveCalibration, monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(*_a: object, **_k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(snapshot_mod, "write_atomic", disk_full)
    out = run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    assert out.outcome == "alarm" and out.snapshot_path is None
    (alarm,) = _alarms(rig, kind="clearance", active=True)
    assert alarm.id in out.alarms_raised and alarm.snapshot_path is None
    assert "snapshot" in out.stage_timings_s
    monkeypatch.undo()
    _clear_all(rig, active)


def test_a_failure_while_persisting_writes_nothing_but_the_interrupted_row(
    rig: Rig, active: ActiveCalibration, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(*_a: object, **_k: object) -> None:
        raise RuntimeError("database went away")

    monkeypatch.setattr(cycle_mod.alarm_store, "record_clear_cycle", broken)
    alarms_before = _count(rig, Alarm)
    with pytest.raises(RuntimeError, match="went away"):
        run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    monkeypatch.undo()
    with rig.session_factory() as s:
        row = s.scalars(select(Cycle).order_by(Cycle.id.desc())).first()
    assert row is not None and row.state == "interrupted" and row.outcome == "interrupted"
    assert "went away" in (row.fault or "")
    assert _measurements(rig, row.id) == [] and _count(rig, Alarm) == alarms_before


def test_with_the_database_locked_the_results_wait_on_disk_and_arrive_once_it_is_back(
    rig: Rig, active: ActiveCalibration, tmp_path: Path
) -> None:
    if not rig.database_url.startswith("sqlite:///"):
        pytest.skip("locks the SQLite file")
    engine = make_engine(rig.database_url, connect_args={"timeout": 0.2})
    factory = make_session_factory(engine)
    ctx = rig.context(detectors=[_tree_alarm()])
    ctx.session_factory = factory
    ctx.store = StoreAndForward(factory, Spool(tmp_path / "spool"))
    cycles_before, alarms_before = _count(rig, Cycle), _count(rig, Alarm)
    lock = sqlite3.connect(rig.database_url.removeprefix("sqlite:///"), timeout=1)
    lock.execute("BEGIN EXCLUSIVE")  # another process holds the file past the busy timeout
    try:
        out = run_cycle(ctx, active)
        assert out.queued and out.cycle_id is None and out.outcome == "alarm"
        assert out.snapshot_path is not None and (rig.data_dir / out.snapshot_path).exists()
        assert ctx.store.stats().records == 1  # type: ignore[union-attr]
        assert ctx.store.drain().remaining == 1  # still locked: kept
        # Still locked (WAL still serves reads): a cycle seeing the tree 1 m over, in the
        # next 2 m cell, knows the queued cycle's alarm and refreshes it.
        ctx.detectors = [_Projecting([T3_UPPER - np.array([1.0, 0.0, 0.0])])]
        locked_again = run_cycle(ctx, active)
        assert locked_again.queued and ctx.store.stats().records == 2  # type: ignore[union-attr]
    finally:
        lock.rollback()
        lock.close()
    try:
        # Back: the next cycle writes the queued reports before its rules look for open
        # alarms, so its point (1 m over again) refreshes the same alarm.
        again = run_cycle(ctx, active)
        assert not again.queued and ctx.store.stats().records == 0  # type: ignore[union-attr]
        assert _count(rig, Cycle) == cycles_before + 3
        with factory() as s:
            first_row = s.scalars(
                select(Cycle).where(Cycle.snapshot_path == out.snapshot_path)
            ).one()
            assert first_row.state == "done" and first_row.outcome == "alarm"
            assert first_row.report_uid
            second_row = s.get(Cycle, again.cycle_id)
            assert second_row is not None and second_row.outcome == "alarm"
        (alarm,) = _alarms(rig, kind="clearance", active=True)
        assert _count(rig, Alarm) == alarms_before + 1 and alarm.count == 3
        assert _measurements(rig, first_row.id)[0].alarm_id == alarm.id
        assert _measurements(rig, second_row.id)[0].alarm_id == alarm.id
    finally:
        engine.dispose()
    _clear_all(rig, active)


# ---------------------------------------------------------------- the crane (baseline detector)

CRANE_IN = (-24.0, 250.0, 0.0)  # its jib then reaches over phase A (the demo scene's note)


def _crane(rig: Rig) -> Obstacle:
    return next(o for o in rig.scene.obstacles if o.name == "crane")


def test_a_crane_driving_in_raises_an_alarm_that_updates_then_resolves(
    rig: Rig, active: ActiveCalibration
) -> None:
    parked = _crane(rig)
    crane = replace(parked, foot_gcs=CRANE_IN)
    ctx = rig.context(detectors=[BaselineDetector()])
    rig.sim.put_obstacle(crane)
    try:
        rig.flush_frames()  # no frame of the old scene may count
        first = run_cycle(ctx, active)
        assert first.outcome == "alarm", first.fault
        alarms = _alarms(rig, kind="clearance", active=True)
        assert alarms and {a.id for a in alarms} == set(first.alarms_raised)
        # Every point the baseline measured lies on the crane, within its uncertainty.
        cam = _true_camera(rig)
        geometry = crane_geometry(crane, cam)
        truth: dict[int, np.ndarray] = {}
        for k, m in enumerate(first.measured):
            assert m.candidate.source == "baseline"
            X_true, miss_m = ray_hit(cam, m.uv_left, geometry)
            assert miss_m < 0.3, f"pixel {m.uv_left} does not look at the crane"
            error = np.abs(np.array(m.obj.X_gcs) - X_true)
            assert np.all(error <= 3 * np.array(m.sigma_gcs_m) + 0.2), (m.obj.X_gcs, X_true)
            truth[k] = X_true
        # The alarm: near phase A, its clearance that of the crane point it measured.
        worst = min(alarms, key=lambda a: a.min_clearance_m or np.inf)
        assert worst.conductor == "A" and worst.view == VIEW
        k = next(k for k, m in enumerate(first.measured) if m.obj.X_gcs == worst.position_gcs)
        m = first.measured[k]
        true_clearance = nearest_clearance(rig.conductors, truth[k])
        sigma = m.obj.clearance.sigma_distance_m
        assert true_clearance.conductor == "A"
        assert abs(worst.min_clearance_m - true_clearance.distance_m) <= 3 * sigma + 0.2
        image = cv2.imread(str(rig.data_dir / str(worst.snapshot_path)))
        assert image is not None and image.shape == (1080, 1920, 3)
        # A second cycle updates the same alarm.
        second = run_cycle(ctx, active)
        assert worst.id in second.alarms_raised
        (again,) = (a for a in _alarms(rig, kind="clearance", active=True) if a.id == worst.id)
        assert again.count == 2 and again.last_seen > worst.last_seen
    finally:
        rig.sim.put_obstacle(parked)
    rig.flush_frames()
    # Gone: the alarm resolves after resolve_after_n clear cycles, not before.
    n = FAST.resolve_after_n
    for k in range(1, n + 1):
        out = run_cycle(ctx, active)
        assert out.outcome == "clear", out.fault
        (row,) = _alarms(rig, id=worst.id)
        assert row.active is (k < n) and row.clear_cycles == k
    assert row.resolved_at is not None and not _alarms(rig, kind="clearance", active=True)


@pytest.mark.parametrize("drops", [400, 2500], ids=["light", "heavy"])
def test_rain_raises_no_clearance_alarm(rig: Rig, active: ActiveCalibration, drops: int) -> None:
    """Rain over the corridor (sim weather): its streaks pair into "objects" near the
    conductors that a second pair does not show again (or the frame is refused). What is
    measured, and so every alarm, stands in the scene (trees under the phases, poles)."""
    assert rig.pair is not None
    ctx = rig.context(detectors=[StereoDetector(rig.conductors), BaselineDetector()])
    for side in ("left", "right"):
        rig.pair.cameras[side].faults.update({"rain_drops": drops})
    try:
        rig.flush_frames()
        outs = [run_cycle(ctx, active) for _ in range(3)]
    finally:
        for side in ("left", "right"):
            rig.pair.cameras[side].faults.update({"rain_drops": 0})
        rig.flush_frames()
    for out in outs:
        for m in out.measured:  # what rain lets through stands in the scene
            X, sigma = np.array(m.obj.X_gcs), m.sigma_gcs_m
            assert stands_in_scene(rig.scene, X, sigma), (m.uv_left, m.obj.X_gcs, sigma)
    # The confirmation dropped what rain made (without it, light rain raised critical
    # alarms near the conductors), or the stereo detector refused the frames.
    # Heavy rain can also leave too few corners to register a frame: the view is in place
    # but hidden, so nothing is measured and no device alarm opens (it was camera_moved).
    dropped = [nm for out in outs for nm in out.not_measured if nm.stage == "confirmation"]
    refused = [out for out in outs if "stereo" in out.detector_errors]
    hidden = [out for out in outs if out.obscured]
    assert all(out.outcome != "device_fault" for out in outs), [out.fault for out in outs]
    assert all(out.outcome == "not_measured" and not out.measured for out in hidden)
    assert dropped or refused or (drops > 1000 and hidden), [out.fault for out in outs]
    assert all("transient" in nm.reason for nm in dropped)
    # Leave no alarm open: the baseline detector, against references that hold T3, sees
    # nothing, and what stood there dry resolves.
    clean = rig.context(detectors=[BaselineDetector()])
    for _ in range(FAST.resolve_after_n):
        assert run_cycle(clean, active).outcome == "clear"
    assert not _alarms(rig, kind="clearance", active=True)


class _Flicker(_Projecting):
    """A stand-in for an automatic detector (named as one the confirmation re-runs): it sees
    `points` in every pair, and `phantoms` only in the next pair it is given (a rain streak
    pair, gone from the confirmation's pair)."""

    name = "flicker"

    def __init__(self, points: list[np.ndarray]) -> None:
        super().__init__(points)
        self.phantoms: list[np.ndarray] = []

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        shown, self.phantoms = self.points + self.phantoms, []
        return [replace(c, source=self.name) for c in _Projecting(shown).detect(inp)]


def _flicker_context(rig: Rig, flicker: _Flicker) -> ViewContext:
    params = replace(FAST, confirm=ConfirmParams(detectors=(flicker.name,)))
    return rig.context(detectors=[flicker], params=params)


def test_a_point_off_an_open_alarms_footprint_is_confirmed_one_on_it_is_not(
    rig: Rig, active: ActiveCalibration
) -> None:
    """Rain refreshed open alarms with streak points while only new alarms were confirmed
    (benchmarks/run_rain.py). A point that falls inside an open alarm but away from where
    its object was measured (here above the crown, nearer phase C) is confirmed on a second
    pair and dropped; the crown, on the alarm's footprint, needs no second pair."""
    _clear_all(rig, active)  # whatever an earlier test left open
    flicker = _Flicker([T3_UPPER])
    ctx = _flicker_context(rig, flicker)
    first = run_cycle(ctx, active)
    assert "confirmation" in first.stage_timings_s  # a new alarm
    (alarm,) = _alarms(rig, kind="clearance", active=True)
    again = run_cycle(ctx, active)
    assert "confirmation" not in again.stage_timings_s  # on the alarm's footprint
    phantom = T3_UPPER + np.array([0.0, 0.0, 4.0])
    flicker.phantoms = [phantom]
    out = run_cycle(ctx, active)
    assert "confirmation" in out.stage_timings_s, out.stage_timings_s
    (gone,) = [nm for nm in out.not_measured if nm.stage == "confirmation"]
    assert "transient" in gone.reason
    (m,) = out.measured
    assert np.allclose(m.obj.X_gcs, T3_UPPER, atol=0.5)  # the alarm keeps the crown's point
    (row,) = _alarms(rig, kind="clearance", active=True)
    assert row.id == alarm.id and row.count == 3
    linked = [r for r in _measurements(rig, out.cycle_id) if r.alarm_id == alarm.id]
    assert linked and all(abs(r.z_gcs - T3_UPPER[2]) < 0.5 for r in linked)
    # The dropped point did not join the footprint: the same streak again is confirmed again.
    flicker.phantoms = [phantom]
    assert "confirmation" in run_cycle(ctx, active).stage_timings_s
    _clear_all(rig, active)


def test_a_transient_holds_only_the_open_alarm_it_was_on(
    rig: Rig, active: ActiveCalibration
) -> None:
    """After the object leaves, streaks that open nothing must not keep its alarm open: a
    transient of a new alarm, in the left image right beside the open alarm's vertical,
    holds nothing, and the alarm resolves after resolve_after_n cycles. (Held by image
    proximity, as other unmeasured candidates are, it never resolved while it rained.)"""
    _clear_all(rig, active)  # whatever an earlier test left open
    flicker = _Flicker([T3_UPPER])
    ctx = _flicker_context(rig, flicker)
    run_cycle(ctx, active)
    (alarm,) = _alarms(rig, kind="clearance", active=True)
    # A streak 2 m under phase C, 50 m nearer the cameras than the crown.
    phase = rig.conductors[2].sample(400)
    streak = phase[np.argmin(np.abs(phase[:, 1] - 180.0))] - np.array([0.0, 0.0, 2.0])
    cam = active.calibration.left
    u_crown, u_streak = project(cam, np.array([T3_UPPER, streak]))[:, 0]
    assert abs(u_streak - u_crown) < FAST.hold_radius_px  # beside the alarm's vertical
    flicker.points = []  # the tree is gone
    n = FAST.resolve_after_n
    for k in range(1, n + 1):
        flicker.phantoms = [streak]
        out = run_cycle(ctx, active)
        (gone,) = [nm for nm in out.not_measured if nm.stage == "confirmation"]
        assert "transient" in gone.reason and not out.measured
        (row,) = _alarms(rig, id=alarm.id)
        assert row.clear_cycles == k, (k, row.clear_cycles)
    assert row.resolved_at is not None and not _alarms(rig, kind="clearance", active=True)


def _clearance_ids(rig: Rig) -> set[int]:
    return {a.id for a in _alarms(rig, kind="clearance")}


# ---------------------------------------------------------------- device faults


def _open_device_codes(rig: Rig) -> set[str]:
    return {a.fingerprint.rsplit(":", 1)[1] for a in _alarms(rig, kind="device", active=True)}


def test_no_active_calibration_raises_its_device_alarm_without_moving_the_cameras(
    rig: Rig, active: ActiveCalibration
) -> None:
    ctx = rig.context()
    spies = {side: _Spy(cam) for side, cam in ctx.cameras.items()}
    ctx.cameras = spies  # type: ignore[assignment]
    out = run_cycle(ctx, None, calibration_problem="reference frame missing")
    assert out.outcome == "device_fault" and [f.code for f in out.faults] == [
        "no_active_calibration"
    ]
    assert all(spy.gotos == 0 for spy in spies.values())
    assert _open_device_codes(rig) == {"no_active_calibration"}
    (alarm,) = _alarms(rig, kind="device", active=True)
    assert alarm.severity == "warning" and "reference frame missing" in (alarm.message or "")
    assert _cycle_row(rig, out.cycle_id).calibration_id is None
    back = run_cycle(rig.context(), active)
    assert back.outcome == "clear" and alarm.id in back.resolved_alarms
    assert _open_device_codes(rig) == set()


def test_a_dropped_stream_is_camera_offline_and_counts_no_clear_cycle(
    rig: Rig, active: ActiveCalibration
) -> None:
    run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    (open_alarm,) = _alarms(rig, kind="clearance", active=True)
    rig.sim.cameras["right"].faults.update({"stream_drop": True})
    try:
        # The grab waits its timeout for the right stream; the left one is fresh by then.
        params = replace(FAST, resolve_after_n=1, grab_timeout_s=4.0)
        out = run_cycle(rig.context(detectors=[_tree_alarm()], params=params), active)
    finally:
        rig.sim.cameras["right"].faults.update({"stream_drop": False})
    assert out.outcome == "device_fault" and out.measured == ()
    assert [(f.code, f.camera) for f in out.faults] == [("camera_offline", "right")]
    assert _open_device_codes(rig) == {"camera_offline"}
    (still,) = _alarms(rig, kind="clearance", active=True)
    assert still.id == open_alarm.id and still.clear_cycles == 0 and still.count == 1
    assert _measurements(rig, out.cycle_id) == []
    rig.wait_streaming()
    _clear_all(rig, active)


def test_a_preset_that_lands_off_its_pose_is_camera_moved(
    rig: Rig, active: ActiveCalibration
) -> None:
    rig.sim.cameras["left"].faults.update({"preset_drift_deg": (1.0, 0.0)})
    try:
        out = run_cycle(rig.context(params=replace(FAST, move_timeout_s=3.0)), active)
    finally:
        rig.sim.cameras["left"].faults.update({"preset_drift_deg": (0.0, 0.0)})
        rig.flush_frames()
    assert [(f.code, f.camera) for f in out.faults] == [("camera_moved", "left")]
    assert "capture" not in out.stage_timings_s
    row = _cycle_row(rig, out.cycle_id)
    assert row.outcome == "device_fault" and "camera_moved" in (row.fault or "")
    assert _open_device_codes(rig) == {"camera_moved"}
    _clear_all(rig, active)


def test_a_view_that_no_longer_matches_its_reference_is_camera_moved(
    rig: Rig, active: ActiveCalibration, calibrated: Calibrated
) -> None:
    # References taken 1 deg further right than the dome points now, as after a knock to the
    # mount that the pan encoder does not see: registration refuses the rotation.
    pose = calibrated.poses["right"]
    moved = camera_at(rig.scene.right, replace(pose, pan_deg=pose.pan_deg + 1.0))
    image = Renderer(rig.scene).render(moved, rng=np.random.default_rng(5))
    refs = {**active.references, "right": replace(active.references["right"], image=image)}
    out = run_cycle(rig.context(), replace(active, references=refs))
    assert [(f.code, f.camera) for f in out.faults] == [("camera_moved", "right")]
    assert "registration" in out.stage_timings_s and "detection" not in out.stage_timings_s
    _clear_all(rig, active)


def test_fog_is_not_measured_holds_open_alarms_and_is_no_device_fault(
    rig: Rig, active: ActiveCalibration
) -> None:
    """Fog hides the corners registration needs (the view has not moved): the cycle measures
    nothing and says why, opens no device alarm, counts no clear cycle for an open clearance
    alarm, and does not resolve an open camera_moved (it cannot show the pose is back)."""
    run_cycle(rig.context(detectors=[_tree_alarm()]), active)
    (open_alarm,) = _alarms(rig, kind="clearance", active=True)
    rig.sim.cameras["left"].faults.update({"preset_drift_deg": (1.0, 0.0)})
    try:
        moved = run_cycle(rig.context(params=replace(FAST, move_timeout_s=3.0)), active)
    finally:
        rig.sim.cameras["left"].faults.update({"preset_drift_deg": (0.0, 0.0)})
    assert [f.code for f in moved.faults] == ["camera_moved"]
    params = replace(FAST, resolve_after_n=1)
    for side in ("left", "right"):
        rig.sim.cameras[side].faults.update({"fog_density": 0.85})
    try:
        rig.flush_frames()
        out = run_cycle(rig.context(detectors=[_tree_alarm()], params=params), active)
    finally:
        for side in ("left", "right"):
            rig.sim.cameras[side].faults.update({"fog_density": 0.0})
        rig.flush_frames()
    assert out.outcome == "not_measured" and out.faults == () and out.measured == ()
    assert set(out.obscured) == {"left", "right"}, out.fault
    assert all("in place but hidden" in why for why in out.obscured.values())
    assert "detection" not in out.stage_timings_s
    row = _cycle_row(rig, out.cycle_id)
    assert row.outcome == "not_measured" and "view obscured" in (row.fault or "")
    (still,) = _alarms(rig, kind="clearance", active=True)
    assert still.id == open_alarm.id and still.clear_cycles == 0
    assert _open_device_codes(rig) == {"camera_moved"}  # not shown back on its pose
    _clear_all(rig, active)


def test_a_view_obscured_too_long_opens_view_obscured_until_a_frame_registers(
    rig: Rig, active: ActiveCalibration
) -> None:
    """A view hidden for longer than CycleParams.obscured_alarm_after_s (a day by default: a
    night is dark) opens a view_obscured device alarm, still without a device fault; a frame
    that registers resolves it, and a restart starts the count again."""
    _clear_all(rig, active)  # whatever an earlier test left open
    params = replace(FAST, obscured_alarm_after_s=0.5, resolve_after_n=1)
    ctx = rig.context(params=params)
    for side in ("left", "right"):
        rig.sim.cameras[side].faults.update({"fog_density": 0.85})
    try:
        rig.flush_frames()
        first = run_cycle(ctx, active)
        assert first.outcome == "not_measured" and first.obscured, first.fault
        assert "view_obscured" not in _open_device_codes(rig)  # not yet long enough
        time.sleep(0.6)
        second = run_cycle(ctx, active)
        assert second.outcome == "not_measured" and second.faults == (), second.fault
        (alarm,) = _alarms(
            rig, kind="device", active=True, fingerprint=f"{VIEW}:device:view_obscured"
        )
        assert alarm.severity == "warning" and "obscured for" in (alarm.message or "")
        assert alarm.id in second.alarms_raised
        run_cycle(ctx, active)
        (again,) = _alarms(rig, id=alarm.id)
        assert again.active and again.count == 2
        restarted = run_cycle(rig.context(params=params), active)  # a new daemon's memory
        assert restarted.obscured and _alarms(rig, id=alarm.id)[0].count == 2
    finally:
        for side in ("left", "right"):
            rig.sim.cameras[side].faults.update({"fog_density": 0.0})
        rig.flush_frames()
    back = run_cycle(ctx, active)
    assert back.outcome == "clear" and not back.obscured, back.fault
    assert alarm.id in back.resolved_alarms
    assert "view_obscured" not in _open_device_codes(rig)
    _clear_all(rig, active)


def test_ptz_refusing_commands_is_camera_offline(rig: Rig, active: ActiveCalibration) -> None:
    rig.sim.cameras["right"].faults.update({"ptz_fail": True})
    try:
        out = run_cycle(rig.context(), active)
    finally:
        rig.sim.cameras["right"].faults.update({"ptz_fail": False})
    assert [(f.code, f.camera) for f in out.faults] == [("camera_offline", "right")]
    _clear_all(rig, active)


# ---------------------------------------------------------------- shutdown


def test_shutdown_before_the_cycle_moves_nothing_and_leaves_an_interrupted_row(
    rig: Rig, active: ActiveCalibration
) -> None:
    stop = threading.Event()
    stop.set()
    ctx = rig.context()
    spies = {side: _Spy(cam) for side, cam in ctx.cameras.items()}
    ctx.cameras = spies  # type: ignore[assignment]
    out = run_cycle(ctx, active, shutdown=stop)
    assert out.outcome == "interrupted" and all(s.gotos == 0 for s in spies.values())
    row = _cycle_row(rig, out.cycle_id)
    assert row.state == "interrupted" and "shutdown" in (row.fault or "")


def test_shutdown_mid_cycle_finishes_interrupted_with_no_alarm(
    rig: Rig, active: ActiveCalibration
) -> None:
    stop = threading.Event()
    cand = Candidate(uv_left=(1100.0, 300.0), uv_right=(1080.0, 300.0), source="ml:test")
    alarms_before, measurements_before = _count(rig, Alarm), _count(rig, Measurement)
    out = run_cycle(rig.context(detectors=[_Trigger(stop, cand)]), active, shutdown=stop)
    assert out.outcome == "interrupted" and out.alarms_raised == ()
    row = _cycle_row(rig, out.cycle_id)
    assert row.state == "interrupted" and row.outcome == "interrupted"
    assert row.capture_left_at is not None and "detection" in (row.stage_timings_s or {})
    assert _count(rig, Alarm) == alarms_before and _count(rig, Measurement) == measurements_before


def test_the_data_dir_holds_only_relative_snapshot_paths(rig: Rig) -> None:
    for alarm in _alarms(rig, kind="clearance"):
        if alarm.snapshot_path is not None:
            assert not Path(alarm.snapshot_path).is_absolute()
            assert (rig.data_dir / alarm.snapshot_path).is_file()
