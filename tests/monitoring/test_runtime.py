"""The daemon's Monitor on the simulated pair: real adapters and readers, a migrated SQLite DB.

Faults are switched on in the simulator (auth refused, slow answers, a stopped camera) and
the Monitor must report them as device alarms or clear errors, never crash, never leak the
camera password.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from cycle_fixtures import READER_OPTIONS
from sqlalchemy import select

from net_support import free_base_port
from towerwatch.app import build_camera
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.config.loader import config_from_dict
from towerwatch.config.models import TowerConfig
from towerwatch.devices.base import PTZCamera, PTZPosition
from towerwatch.fileio import write_json_atomic
from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.formats.survey_proposal import points_from_markers
from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import project
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.errors import InputError
from towerwatch.monitoring.cycle import CycleParams
from towerwatch.monitoring.detector import Candidate
from towerwatch.monitoring.orientation import ReferenceOrientationParams
from towerwatch.monitoring.runtime import Monitor
from towerwatch.monitoring.service import (
    CaptureFailed,
    CycleBusy,
    NotAtPresets,
    NotCalibrated,
    UnknownView,
)
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.demo_site import demo_config, survey_where_heads_stand
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.optics import camera_at
from towerwatch.sim.scene import load_scene
from towerwatch.storage import calibrations as calibration_store
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.migrate import upgrade
from towerwatch.storage.models import Alarm, Cycle
from towerwatch.vision.markers import propose_survey
from towerwatch.vision.registration import rotation_angle_deg

PASSWORD = "Runtime-S3cret-pw"
VIEWS = ("span-a", "span-b")
SIDES = ("left", "right")
FAST = CycleParams(settle_s=0.3, poll_s=0.1, move_timeout_s=15.0, grab_timeout_s=20.0)
WAIT_S = 60.0


@dataclasses.dataclass
class Site:
    """A simulated pair with the daemon's adapters and readers on it."""

    pair: SimulatedPair
    cameras: dict[str, PTZCamera]
    readers: dict[str, RtspReader]

    def wait_streaming(self) -> None:
        for reader in self.readers.values():
            assert reader.wait_state({StreamState.STREAMING}, WAIT_S), reader.health()

    def stop(self) -> None:
        for reader in self.readers.values():
            reader.stop()
        for cam in self.cameras.values():
            close = getattr(cam, "close", None)
            if close is not None:
                close()
        self.pair.stop()


def _config(pair: SimulatedPair, data_dir: Path, **view_fields: Any) -> TowerConfig:
    data = demo_config(pair.scene, pair, data_dir, api_port=1)
    template = data["views"][0]
    data["views"] = [{**template, "name": name, **view_fields} for name in VIEWS]
    return config_from_dict(data, env={}, base_dir=data_dir)


def _start_site() -> Site:
    pair = SimulatedPair(load_scene("demo"), base_port=free_base_port(), password=PASSWORD)
    pair.start()
    cfg = _config(pair, Path("/nonexistent"))
    cams = {"left": cfg.cameras.left, "right": cfg.cameras.right}
    cameras = {side: build_camera(side, cams[side]) for side in SIDES}
    readers = {
        side: RtspReader(
            side,
            str(cams[side].rtsp_url),
            username=cams[side].username,
            password=cams[side].password.get_secret_value(),
            **READER_OPTIONS,  # type: ignore[arg-type]
        ).start()
        for side in SIDES
    }
    return Site(pair, cameras, readers)


@pytest.fixture(scope="module")
def site() -> Iterator[Site]:
    s = _start_site()
    try:
        s.wait_streaming()
        yield s
    finally:
        s.stop()


@pytest.fixture
def make_monitor(tmp_path: Path) -> Iterator[Callable[..., Monitor]]:
    engines = []

    def make(site: Site, params: CycleParams = FAST, **view_fields: Any) -> Monitor:
        data_dir = tmp_path / "data"
        data_dir.mkdir(exist_ok=True)
        cfg = _config(site.pair, data_dir, **view_fields)
        assert cfg.storage.database_url is not None
        upgrade(cfg.storage.database_url)
        engine = make_engine(cfg.storage.database_url)
        engines.append(engine)
        # The sim paints the first frame at a new pose slowly on busy cores: long grab timeout.
        return Monitor(
            cfg,
            make_session_factory(engine),
            site.cameras,
            site.readers,
            params=params,
            grab_timeout_s=30.0,
        )

    yield make
    for engine in engines:
        engine.dispose()


def _faults(site: Site, side: str, **changes: Any) -> None:
    site.pair.cameras[side].faults.update(changes)


@pytest.fixture(autouse=True)
def _clear_faults(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    if "site" in request.fixturenames:
        s = request.getfixturevalue("site")
        for side in SIDES:
            _faults(s, side, auth_fail=False, slow_response_s=0.0)


def _device_alarms(monitor: Monitor, code: str) -> list[Alarm]:
    with monitor.session_factory() as session:
        stmt = select(Alarm).where(Alarm.kind == "device", Alarm.fingerprint.like(f"%:{code}"))
        return list(session.scalars(stmt.order_by(Alarm.view)))


def _no_secret(*things: object) -> None:
    for thing in things:
        text = thing if isinstance(thing, str) else repr(thing)
        assert PASSWORD not in text, text


def _status_json(monitor: Monitor) -> str:
    return json.dumps(dataclasses.asdict(monitor.status()), default=str)


# --- views, flags, busy ----------------------------------------------------------------------


def test_unknown_view_and_flags(site: Site, make_monitor: Callable[..., Monitor]) -> None:
    monitor = make_monitor(site)
    assert monitor.view_names() == list(VIEWS)
    for call in (monitor.run_cycle_now, monitor.capture_reference, monitor.calibration_changed):
        with pytest.raises(UnknownView):
            call("nope")
    monitor.flag("span-b", Candidate(uv_left=(100.0, 200.0), source="operator"))
    pending = {v.name: v.pending_flags for v in monitor.status().views}
    assert pending == {"span-a": 0, "span-b": 1}


def test_a_busy_view_refuses_a_second_run(site: Site, make_monitor: Callable[..., Monitor]) -> None:
    monitor = make_monitor(site)
    _faults(site, "left", slow_response_s=1.5)  # the capture holds the view for seconds
    errors: list[BaseException] = []

    def capture() -> None:
        try:
            monitor.capture_reference("span-a")
        except BaseException as exc:  # reported below
            errors.append(exc)

    t = threading.Thread(target=capture)
    t.start()
    deadline = time.monotonic() + WAIT_S
    while not next(v for v in monitor.status().views if v.name == "span-a").running:
        assert time.monotonic() < deadline and t.is_alive()
        time.sleep(0.02)
    with pytest.raises(CycleBusy):
        monitor.run_view_cycle("span-a")
    with pytest.raises(CycleBusy):
        monitor.run_cycle_now("span-a")
    with pytest.raises(CycleBusy):
        monitor.capture_reference("span-a")
    t.join(WAIT_S)
    assert not errors
    assert not any(v.running for v in monitor.status().views)


def test_no_active_calibration_is_a_device_alarm(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    monitor = make_monitor(site)
    cycle_id = monitor.run_cycle_now("span-a")
    with monitor.session_factory() as session:
        cycle = session.get(Cycle, cycle_id)
        assert cycle is not None
        assert (cycle.state, cycle.outcome, cycle.trigger) == ("done", "device_fault", "api")
    alarms = _device_alarms(monitor, "no_active_calibration")
    assert [(a.view, a.active) for a in alarms] == [("span-a", True)]


# --- reference capture -----------------------------------------------------------------------


def test_capture_reference_does_not_move_the_heads(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    monitor = make_monitor(site)
    heads = {side: site.pair.cameras[side].ptz for side in SIDES}
    homes = {side: heads[side].position() for side in SIDES}
    try:
        # Off the preset (within its 0.5 deg tolerance), so a capture that moved them to it
        # would show.
        _move_heads(site, dict.fromkeys(SIDES, (0.3, -0.2)))
        before = {side: heads[side].position() for side in SIDES}
        capture = monitor.capture_reference("span-a")
        after = {side: heads[side].position() for side in SIDES}
    finally:
        for side in SIDES:
            heads[side].goto_preset("1")
    assert after == before
    assert homes != before
    w, h = site.pair.scene.image_size
    for side in SIDES:
        image = capture.images[side]
        assert image.shape == (h, w, 3) and image.dtype == np.uint8
        pose = capture.ptz_poses[side]
        assert abs(pose["pan_deg"] - before[side].pan_deg) < 0.15
        assert abs(pose["tilt_deg"] - before[side].tilt_deg) < 0.15
        assert abs(pose["zoom"] - before[side].zoom) < 0.15
    assert capture.captured_at.tzinfo is not None
    assert not monitor.status().views[0].running


def _move_heads(site: Site, offsets_deg: dict[str, tuple[float, float]]) -> None:
    """Each head turned by (pan, tilt) deg from its preset; returns once both stand."""
    for side, (dpan, dtilt) in offsets_deg.items():
        ptz = site.pair.cameras[side].ptz
        preset = ptz.presets()[0].position
        ptz.absolute_move(PTZPosition(preset.pan_deg + dpan, preset.tilt_deg + dtilt, preset.zoom))
    deadline = time.monotonic() + WAIT_S
    while any(site.pair.cameras[side].ptz.moving() for side in SIDES):
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_capture_reference_refuses_a_dome_off_the_views_preset(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    """As after another view's cycle: the frames would belong to another pose. The left dome
    speaks ONVIF, whose presets report their poses; the right one's ISAPI list does not, and
    it cannot be checked."""
    monitor = make_monitor(site)
    heads = {side: site.pair.cameras[side].ptz for side in SIDES}
    try:
        _move_heads(site, {"left": (1.5, 0.8)})
        before = heads["left"].position()
        with pytest.raises(NotAtPresets, match=r"the left dome stands 1\.50° .* preset 1"):
            monitor.capture_reference("span-a")
        assert heads["left"].position() == before  # not moved
        assert not monitor.status().views[0].running  # the lock was released
        heads["left"].goto_preset("1")
        _move_heads(site, {"right": (1.5, 0.8)})
        assert monitor.capture_reference("span-a").ptz_poses["right"]["pan_deg"] == pytest.approx(
            heads["right"].position().pan_deg, abs=0.15
        )
    finally:
        for side in SIDES:
            heads[side].goto_preset("1")


def test_the_mounts_and_ptz_poses_give_nominal_cameras_the_markers_are_found_with(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    """A first calibration: no active one, no nominal document; the demo config's mounts."""
    monitor = make_monitor(site)
    capture = monitor.capture_reference("span-a")
    nominal = monitor.nominal_cameras(capture)
    assert nominal is not None and nominal.image_size == site.pair.scene.image_size
    for side in SIDES:
        head = site.pair.cameras[side]
        true = camera_at(head.spec, head.ptz.position())
        cam = nominal.camera(side)
        assert rotation_angle_deg(cam.R @ true.R.T) < 0.05, side  # the pose read back
        assert np.allclose(cam.center_gcs, true.center_gcs)
        assert abs(cam.focal_px / true.focal_px - 1.0) < 0.05  # the lens table's focal
    points, _ = points_from_markers(
        {
            "points": [
                {"id": mid, "pole": pole, "xyz": [float(v) for v in X]}
                for mid, pole, X in pole_markers(site.pair.scene)
            ]
        }
    )
    result = propose_survey(
        capture.images["left"], capture.images["right"], points, nominal.left, nominal.right,
        nominal.image_size,
    )  # fmt: skip
    for side in SIDES:
        assert result.associations[side].found() >= 0.8 * len(points), side
    # Without a mount for one camera there is no nominal.
    no_mount = make_monitor(site)
    no_mount.config = no_mount.config.model_copy(
        update={
            "cameras": no_mount.config.cameras.model_copy(
                update={"right": no_mount.config.cameras.right.model_copy(update={"mount": None})}
            )
        }
    )
    assert no_mount.nominal_cameras(capture) is None


def test_capture_reference_fails_with_the_reason(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    monitor = make_monitor(site)
    _faults(site, "right", auth_fail=True)
    with pytest.raises(CaptureFailed, match="right") as info:
        monitor.capture_reference("span-b")
    _no_secret(str(info.value))
    assert not monitor.status().views[1].running  # the lock was released


# --- health ----------------------------------------------------------------------------------


def _wait_health(monitor: Monitor, online: bool) -> None:
    """Run health checks until both cameras are (or one is not) online."""
    deadline = time.monotonic() + WAIT_S
    while all(h.online for h in monitor.health_check()) != online:
        assert time.monotonic() < deadline, monitor.status()
        time.sleep(0.5)


def test_health_check_opens_and_resolves_camera_offline(
    site: Site, make_monitor: Callable[..., Monitor]
) -> None:
    monitor = make_monitor(site)
    _wait_health(monitor, online=True)
    assert _device_alarms(monitor, "camera_offline") == []
    _faults(site, "left", auth_fail=True)
    health = {h.name: h for h in monitor.health_check()}
    assert not health["left"].online and health["right"].online
    assert health["left"].last_error and health["left"].checked_at is not None
    alarms = _device_alarms(monitor, "camera_offline")
    assert [(a.view, a.active) for a in alarms] == [(v, True) for v in VIEWS]
    assert all("left" in a.message for a in alarms)
    status = monitor.status()
    _no_secret(status, _status_json(monitor), monitor, *alarms, *(a.message for a in alarms))
    assert not next(c for c in status.cameras if c.name == "left").online
    _faults(site, "left", auth_fail=False)
    _wait_health(monitor, online=True)  # the stream reconnects with backoff
    alarms = _device_alarms(monitor, "camera_offline")
    assert [(a.view, a.active) for a in alarms] == [(v, False) for v in VIEWS]
    assert all(a.resolved_at is not None for a in alarms)
    health = {h.name: h for h in monitor.status().cameras}
    assert health["left"].pan_deg is not None and health["left"].stream_state == "streaming"


@pytest.mark.slow
def test_a_stopped_camera_is_offline(make_monitor: Callable[..., Monitor]) -> None:
    own = _start_site()
    try:
        own.wait_streaming()
        monitor = make_monitor(own)
        _wait_health(monitor, online=True)
        own.pair.cameras["right"].stop()
        _wait_health(monitor, online=False)
        health = {h.name: h for h in monitor.status().cameras}
        assert not health["right"].online and health["left"].online
        assert all(a.active for a in _device_alarms(monitor, "camera_offline"))
        _no_secret(_status_json(monitor))
    finally:
        own.stop()


# --- calibrations ----------------------------------------------------------------------------


def _calibration_file(site: Site, path: Path) -> Path:
    """A calibration file of the heads where they stand (the preset), from the pole survey."""
    survey = survey_where_heads_stand(site.pair, np.random.default_rng(3))
    write_json_atomic(path, calibration_to_dict(calibrate_survey(survey)))
    return path


def test_a_bad_calibration_file_is_named(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    bad = tmp_path / "broken.json"
    bad.write_text('{"format": "towerwatch.calibration/1", "image_size": [10]}')
    monitor = make_monitor(site, calibration_file=str(bad))
    with pytest.raises(InputError, match="broken.json"):
        monitor.load_calibration_files()


@pytest.mark.slow
def test_calibration_import_cache_and_unusable_references(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    for side in SIDES:
        site.pair.cameras[side].ptz.goto_preset("1")
    cal_path = _calibration_file(site, tmp_path / "span.json")
    monitor = make_monitor(site, calibration_file=str(cal_path))
    assert monitor.load_calibration_files() == list(VIEWS)
    # A camera that refuses us postpones the import; nothing is activated.
    _faults(site, "left", auth_fail=True)
    assert monitor.import_pending_calibrations() == {}
    _faults(site, "left", auth_fail=False)
    imported: dict[str, int] = {}
    deadline = time.monotonic() + WAIT_S
    while set(imported) != set(VIEWS):  # retried, as before each cycle, until the stream is back
        assert time.monotonic() < deadline, imported
        imported.update(monitor.import_pending_calibrations())
    assert monitor.load_calibration_files() == []  # both views have one active now

    first = monitor.run_view_cycle("span-a")
    assert first.outcome != "device_fault", first.fault
    with monitor.session_factory() as session:
        row = calibration_store.get_active_calibration(session, "span-a")
        assert row is not None and row.id == imported["span-a"]
        cycle = session.get(Cycle, first.cycle_id)
        assert cycle is not None and cycle.calibration_id == row.id
        # Another calibration becomes active behind the monitor's back: the next cycle sees it.
        now = cycle.started
        second = calibration_store.add_calibration(
            session, "span-a", row.document, row.method, row.rms_px, "test", now
        )
        calibration_store.activate_calibration(
            session,
            second.id,
            ptz_poses=dict(row.ptz_poses or {}),
            reference_left_path=str(row.reference_left_path),
            reference_right_path=str(row.reference_right_path),
            who="test",
            at=now,
        )
        session.commit()
        second_id, left_ref = second.id, str(row.reference_left_path)
    outcome = monitor.run_view_cycle("span-a")
    with monitor.session_factory() as session:
        cycle = session.get(Cycle, outcome.cycle_id)
        assert cycle is not None and cycle.calibration_id == second_id

    # Its reference frame goes missing: after calibration_changed the cycle reports it.
    (monitor.data_dir / left_ref).unlink()
    monitor.calibration_changed("span-a")
    broken = monitor.run_view_cycle("span-a")
    assert broken.outcome == "device_fault"
    problems = monitor.status().extra["calibration_problems"]
    assert "reference frame" in problems["span-a"]
    alarms = _device_alarms(monitor, "no_active_calibration")
    assert [(a.view, a.active) for a in alarms] == [("span-a", True)]
    assert "reference frame" in alarms[0].message


@pytest.mark.slow
def test_the_loaded_calibration_is_oriented_on_its_reference_pair(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    for side in SIDES:
        site.pair.cameras[side].ptz.goto_preset("1")
    cal_path = _calibration_file(site, tmp_path / "span.json")
    survey = calibration_from_dict(json.loads(cal_path.read_text()))
    assert FAST.orientation == ReferenceOrientationParams()  # on by default
    monitor = make_monitor(site, calibration_file=str(cal_path))
    monitor.load_calibration_files()
    deadline = time.monotonic() + WAIT_S
    while "span-a" not in monitor.import_pending_calibrations():
        assert time.monotonic() < deadline
    outcome = monitor.run_view_cycle("span-a")
    assert outcome.outcome != "device_fault", outcome.fault
    status = {v.name: v for v in monitor.status().views}
    ro = status["span-a"].relative_orientation
    assert ro is not None and ro["accepted"], ro
    assert ro["inliers"] >= 100 and ro["rms_after_px"] < ro["rms_before_px"]
    # The stored calibration is untouched; the daemon's is the updated one.
    with monitor.session_factory() as session:
        row = calibration_store.get_active_calibration(session, "span-a")
        assert row is not None
        stored = calibration_from_dict(row.document)
    assert np.allclose(stored.right.R, survey.right.R)
    loaded = monitor._views["span-a"].active
    assert loaded is not None and not np.allclose(loaded.calibration.right.R, survey.right.R)
    assert loaded.references["right"].camera is loaded.calibration.right
    # Switched off, the calibration is used as stored and /status says nothing of it.
    plain = make_monitor(
        site, params=dataclasses.replace(FAST, orientation=None), calibration_file=str(cal_path)
    )
    assert plain.run_view_cycle("span-a").outcome != "device_fault"
    assert {v.name: v for v in plain.status().views}["span-a"].relative_orientation is None


@pytest.mark.slow
def test_an_imported_calibration_is_turned_onto_the_landing_its_survey_frames_show(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    """Surveyed at the presets exactly, imported after a recall that lands 0.03-0.06 deg off
    (the preset drift fault, no random part): the stored cameras are turned as the heads did."""
    heads = {side: site.pair.cameras[side] for side in SIDES}
    sigmas = {side: heads[side].ptz._sigma for side in SIDES}
    drift = {"left": (-0.04, 0.03), "right": (0.06, -0.03)}  # pan, tilt, deg
    try:
        for side in SIDES:
            heads[side].ptz._sigma = 0.0
            heads[side].ptz.goto_preset("1")
        time.sleep(max(heads[side].ptz.settle_time_s() for side in SIDES) + 0.05)
        surveyed = {side: camera_at(heads[side].spec, heads[side].ptz.position()) for side in SIDES}
        cal_path = _calibration_file(site, tmp_path / "span.json")
        document = json.loads(cal_path.read_text())
        for side in SIDES:
            assert cv2.imwrite(str(tmp_path / f"survey-{side}.png"), heads[side].frame())
        document["survey_frames"] = {side: f"survey-{side}.png" for side in SIDES}
        write_json_atomic(cal_path, document)
        for side in SIDES:
            _faults(site, side, preset_drift_deg=drift[side])
        monitor = make_monitor(site, calibration_file=str(cal_path))
        monitor.load_calibration_files()
        deadline = time.monotonic() + WAIT_S
        while "span-a" not in monitor.import_pending_calibrations():
            assert time.monotonic() < deadline, monitor.status().extra
        landed = {side: camera_at(heads[side].spec, heads[side].ptz.position()) for side in SIDES}
    finally:
        for side in SIDES:
            heads[side].ptz._sigma = sigmas[side]
            _faults(site, side, preset_drift_deg=(0.0, 0.0))
    survey = calibration_from_dict(document)
    with monitor.session_factory() as session:
        row = calibration_store.get_active_calibration(session, "span-a")
        assert row is not None
        stored = calibration_from_dict(row.document)
        record = row.document["extras"]["landing"]
    assert record["accepted"], record
    for side in SIDES:
        true_turn = landed[side].R @ surveyed[side].R.T
        applied = stored.camera(side).R @ survey.camera(side).R.T
        assert rotation_angle_deg(true_turn) > 0.03, side
        assert rotation_angle_deg(applied.T @ true_turn) < 0.003, (side, record[side])
    assert row.document["survey_frames"] == document["survey_frames"]
    assert monitor.run_view_cycle("span-a").outcome != "device_fault"


@pytest.mark.slow
def test_an_unrelated_survey_frame_stops_the_import_and_says_why(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    cal_path = _calibration_file(site, tmp_path / "span.json")
    document = json.loads(cal_path.read_text())
    frame = np.zeros((1080, 1920, 3), np.uint8)
    cv2.putText(frame, "another view", (300, 600), cv2.FONT_HERSHEY_SIMPLEX, 8, (255, 255, 255), 20)
    for side in SIDES:
        assert cv2.imwrite(str(tmp_path / f"survey-{side}.png"), frame)
    document["survey_frames"] = {side: f"survey-{side}.png" for side in SIDES}
    write_json_atomic(cal_path, document)
    monitor = make_monitor(site, calibration_file=str(cal_path))
    assert monitor.load_calibration_files() == list(VIEWS)
    assert monitor.import_pending_calibrations() == {}
    problem = monitor.status().extra["calibration_problems"]["span-a"]
    assert "not imported: the domes' turn since its survey cannot be measured" in problem
    assert "left survey frame" in problem
    with monitor.session_factory() as session:
        assert calibration_store.get_active_calibration(session, "span-a") is None
    outcome = monitor.run_view_cycle("span-a")  # retried, refused again: nothing measured
    assert outcome.outcome == "device_fault" and outcome.fault is not None
    assert "turn since its survey cannot be measured" in outcome.fault


@pytest.mark.slow
def test_the_conductors_are_measured_at_the_presets_against_the_active_calibration(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    # Exact landings: the import's own goto must land where this calibration was taken (a
    # landing 0.05 deg off is ~5 px at the conductors, more than registration takes out there).
    sigmas = {side: site.pair.cameras[side].ptz._sigma for side in SIDES}
    for side in SIDES:
        site.pair.cameras[side].ptz._sigma = 0.0
        site.pair.cameras[side].ptz.goto_preset("1")
    # An earlier test may have left a head elsewhere: read the poses once both stand still.
    time.sleep(max(site.pair.cameras[side].ptz.settle_time_s() for side in SIDES) + 0.05)
    try:
        _measure_conductors_at_presets(site, make_monitor, tmp_path)
    finally:
        for side in SIDES:
            site.pair.cameras[side].ptz._sigma = sigmas[side]


def _measure_conductors_at_presets(
    site: Site, make_monitor: Callable[..., Monitor], tmp_path: Path
) -> None:
    # The heads' true cameras: a calibration from the pole survey fits the corridor, and
    # extrapolated to the top rows where the conductors hang it gives sags with sigmas of
    # 1-3 m, which are refused (the unit tests cover refusals); here the plumbing is tested.
    cams = {s: camera_at(c.spec, c.ptz.position()) for s, c in site.pair.cameras.items()}
    cal = StereoCalibration(site.pair.scene.image_size, cams["left"], cams["right"])
    cal_path = tmp_path / "span.json"
    write_json_atomic(cal_path, calibration_to_dict(cal))
    monitor = make_monitor(site, calibration_file=str(cal_path))
    with pytest.raises(NotCalibrated, match="no active calibration"):
        monitor.measure_conductors("span-a")
    with pytest.raises(UnknownView):
        monitor.measure_conductors("nowhere")
    monitor.load_calibration_files()
    deadline = time.monotonic() + WAIT_S
    while "span-a" not in monitor.import_pending_calibrations():
        assert time.monotonic() < deadline, "the calibration file was not imported"
    answer = monitor.measure_conductors("span-a")
    with monitor.session_factory() as session:
        active = calibration_store.get_active_calibration(session, "span-a")
        assert active is not None and answer["calibration_id"] == active.id
    by_name = {c["name"]: c for c in answer["conductors"]}
    assert set(by_name) == {"A", "B", "C"}
    true_sag_m = {c.name: c.sag_m for c in site.pair.scene.conductors}
    for name in ("A", "C"):  # well seen; B (straight ahead, a narrow V) may be refused
        c = by_name[name]
        assert c["error"] is None, c
        assert abs(c["sag_m"] - true_sag_m[name]) <= min(0.15, 3 * c["sigma_sag_m"] + 0.05), c
    # Staff marks on phase A only: only A is answered, fitted to the marks.
    spec = next(c for c in site.pair.scene.conductors if c.name == "A")
    truth = Catenary.from_sag("A", spec.A_gcs, spec.B_gcs, spec.sag_m)
    uv = project(cal.left, truth.point_at(np.linspace(60.0, 360.0, 31)))
    seen = (uv[:, 1] > 20) & (uv[:, 1] < 1060) & (uv[:, 0] > 20) & (uv[:, 0] < 1900)
    marks = {"A": [(float(u), float(v)) for u, v in uv[seen][::2]]}
    assert len(marks["A"]) >= 6
    marked = monitor.measure_conductors("span-a", marks)
    (a,) = marked["conductors"]
    assert a["name"] == "A" and abs(a["sag_m"] - spec.sag_m) <= 3 * a["sigma_sag_m"] + 0.1, a
