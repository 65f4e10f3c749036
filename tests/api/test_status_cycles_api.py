"""GET /status (daemon state joined with the database) and the cycle history routes."""

from __future__ import annotations

from dataclasses import replace
from datetime import timedelta
from pathlib import Path

import pytest
from api_fakes import (
    CURSOR_KEY,
    SECRET,
    T0,
    FakeMonitor,
    add_cycle,
    auth,
    cycle_record,
)
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.monitoring.detector import Candidate
from towerwatch.storage.calibrations import activate_calibration, add_calibration
from towerwatch.storage.cycles import finish_cycle, start_cycle

STATUS = "/api/v1/status"
CYCLES = "/api/v1/cycles"


@pytest.fixture
def monitor(factory: sessionmaker[Session]) -> FakeMonitor:
    return FakeMonitor(factory, views=("span12", "span13"))


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    path = tmp_path / "data"
    path.mkdir()
    return path


def _client(factory, monitor=None, data_dir=None) -> TestClient:
    app = create_app(
        factory, cursor_key=CURSOR_KEY, monitor=monitor, data_dir=data_dir, tower_id="T-api"
    )
    return TestClient(app)


def _get(client: TestClient, tokens: dict[str, str], url: str, **params):
    return client.get(url, params=params, headers=auth(tokens["viewer"]))


def _activate_one(factory: sessionmaker[Session], view: str) -> int:
    with factory.begin() as s:
        cal = add_calibration(s, view, {"format": "x"}, "resection", 0.4, "admin", T0)
        activate_calibration(
            s,
            cal.id,
            ptz_poses={},
            reference_left_path=f"calibrations/cal-{cal.id}.left.png",
            reference_right_path=f"calibrations/cal-{cal.id}.right.png",
            who="admin",
            at=T0 + timedelta(minutes=1),
        )
        return cal.id


# -- status -------------------------------------------------------------------------------


def test_status_joins_the_daemon_and_the_database(
    factory: sessionmaker[Session], tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    cal_id = _activate_one(factory, "span12")
    add_cycle(factory, "span12", T0, "clear")
    last = add_cycle(factory, "span12", T0 + timedelta(minutes=5), "alarm")
    monitor.busy.add("span13")
    monitor.flag("span12", _candidate())
    with _client(factory, monitor) as c:
        response = _get(c, tokens, STATUS)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["tower_id"] == "T-042"  # the daemon's
    assert body["monitor"] is True
    assert body["started_at"] == "2025-05-31T12:00:00Z"
    assert body["database"] == {"ok": True, "detail": None}
    assert [camera["name"] for camera in body["cameras"]] == ["left", "right"]
    assert [camera["online"] for camera in body["cameras"]] == [True, False]
    views = {view["name"]: view for view in body["views"]}
    assert list(views) == ["span12", "span13"]  # config order
    span12, span13 = views["span12"], views["span13"]
    assert (span12["enabled"], span12["interval_s"], span12["running"]) == (True, 300.0, False)
    assert span12["next_run"] == "2025-06-01T12:05:00Z"
    assert span12["pending_flags"] == 1
    assert span12["last_cycle"]["id"] == last
    assert span12["last_cycle"]["outcome"] == "alarm"
    assert span12["last_cycle"]["skew_s"] == 0.008
    assert span12["last_cycle"]["stage_timings_s"] == {"capture": 0.2, "triangulate": 0.01}
    assert span12["active_calibration"] == {
        "id": cal_id,
        "created": "2025-06-01T12:00:00Z",
        "method": "resection",
        "rms_px": 0.4,
        "activated_at": "2025-06-01T12:01:00Z",
    }
    assert span13["running"] is True
    assert span13["last_cycle"] is None and span13["active_calibration"] is None


def test_status_never_shows_camera_credentials(
    factory: sessionmaker[Session], tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    with _client(factory, monitor) as c:
        response = _get(c, tokens, STATUS)
    assert SECRET not in response.text
    right = response.json()["cameras"][1]
    assert right["last_error"] == "rtsp://***@192.0.2.7:554/Streaming/101 timed out"
    assert right["stream_state"] == "down" and right["pan_deg"] == 11.0


def test_status_without_a_daemon_lists_the_views_the_database_knows(
    factory: sessionmaker[Session], tokens: dict[str, str]
) -> None:
    add_cycle(factory, "span13", T0)
    _activate_one(factory, "span12")
    with _client(factory) as c:
        body = _get(c, tokens, STATUS).json()
    assert body["tower_id"] == "T-api"
    assert body["monitor"] is False and body["cameras"] == []
    views = {view["name"]: view for view in body["views"]}
    assert set(views) == {"span12", "span13"}
    assert views["span12"]["next_run"] is None and views["span12"]["running"] is None
    assert views["span12"]["active_calibration"] is not None
    assert views["span13"]["last_cycle"]["view"] == "span13"


def test_status_with_a_failing_daemon_is_503(
    factory: sessionmaker[Session], tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    monitor.daemon_error = "daemon stopping"
    with _client(factory, monitor) as c:
        assert _get(c, tokens, STATUS).status_code == 503


def test_status_shows_a_running_cycle(
    factory: sessionmaker[Session], tokens: dict[str, str], monitor: FakeMonitor
) -> None:
    add_cycle(factory, "span12", T0)
    with factory.begin() as s:
        running = start_cycle(s, "span12", None, T0 + timedelta(minutes=5)).id
    with _client(factory, monitor) as c:
        last = _get(c, tokens, STATUS).json()["views"][0]["last_cycle"]
    assert (last["id"], last["state"], last["finished"], last["outcome"]) == (
        running,
        "running",
        None,
        None,
    )


def _candidate() -> Candidate:
    return Candidate(uv_left=(10.0, 20.0), source="operator")


# -- cycles -------------------------------------------------------------------------------


@pytest.fixture
def cycles(factory: sessionmaker[Session]) -> dict[str, list[int]]:
    """Seven cycles in span12 and three in span13, interleaved in time."""
    ids: dict[str, list[int]] = {"span12": [], "span13": []}
    for i in range(10):
        view = "span13" if i % 3 == 2 else "span12"
        outcome = "device_fault" if i == 4 else "clear"
        ids[view].append(
            add_cycle(factory, view, T0 + timedelta(minutes=5 * i), outcome, measurements=i % 2)
        )
    return ids


def test_cycle_list_walks_every_cycle_once_newest_first(
    factory: sessionmaker[Session], tokens: dict[str, str], cycles: dict[str, list[int]]
) -> None:
    everything = sorted(cycles["span12"] + cycles["span13"], reverse=True)
    with _client(factory) as c:
        seen: list[int] = []
        before = None
        for _ in range(10):
            params = {"limit": 3, **({"before": before} if before else {})}
            body = _get(c, tokens, CYCLES, **params).json()
            seen += [item["id"] for item in body["items"]]
            before = body["next_before"]
            if before is None:
                break
        assert seen == everything
        span13 = _get(c, tokens, CYCLES, view="span13").json()
        assert [item["id"] for item in span13["items"]] == sorted(cycles["span13"], reverse=True)
        assert span13["next_before"] is None
        exact = _get(c, tokens, CYCLES, view="span13", limit=3).json()
        assert exact["next_before"] is None  # no empty last page
        assert _get(c, tokens, CYCLES, view="span99").json() == {"items": [], "next_before": None}


def test_cycle_detail_has_its_measurements(
    factory: sessionmaker[Session], tokens: dict[str, str], cycles: dict[str, list[int]]
) -> None:
    cycle_id = cycles["span12"][1]  # i == 1: one measurement
    with _client(factory) as c:
        body = _get(c, tokens, f"{CYCLES}/{cycle_id}").json()
        fault = _get(c, tokens, f"{CYCLES}/{cycles['span12'][3]}").json()  # i == 4
    assert body["view"] == "span12" and body["state"] == "done"
    assert body["capture_left_at"] == "2025-06-01T12:05:02Z"
    assert body["ptz_poses"] == {"left": {"pan_deg": 10.0, "tilt_deg": -5.0, "zoom": 1.0}}
    assert body["registration_residual_px"] == 0.4 and body["detections"] == 1
    (m,) = body["measurements"]
    assert m["clearance_m"] == 5.0 and m["height_m"] == 15.0
    assert m["position_gcs"] == [1.0, 60.0, 15.0]
    assert m["sigma_gcs_m"] == [0.1, 0.3, 0.1]
    assert (m["source"], m["object_class"], m["conductor"]) == ("baseline", "crane", "A")
    assert (fault["outcome"], fault["fault"]) == ("device_fault", "left camera offline")


PREPROCESS = {
    "left": {
        "frames": 4,
        "used": [0, 1, 3],
        "refused": [{"index": 2, "reason": "shift 60.0 px beyond 8.0 px"}],
        "moved": [2],
        "note": None,
    },
    "right": {"frames": 4, "used": [0, 1, 2, 3], "refused": [], "moved": [], "note": None},
}


def test_cycles_show_the_burst_preprocessing(
    factory: sessionmaker[Session], tokens: dict[str, str]
) -> None:
    plain = add_cycle(factory, "span12", T0)
    with factory.begin() as s:
        row = start_cycle(s, "span12", None, T0 + timedelta(minutes=5))
        record = cycle_record(T0 + timedelta(minutes=5, seconds=3), "clear")
        finish_cycle(s, row.id, replace(record, preprocess=PREPROCESS))
        burst = row.id
    with _client(factory) as c:
        items = {i["id"]: i for i in _get(c, tokens, CYCLES, view="span12").json()["items"]}
        detail = _get(c, tokens, f"{CYCLES}/{burst}").json()
        status = _get(c, tokens, STATUS).json()
    assert items[burst]["preprocess"] == PREPROCESS
    assert items[plain]["preprocess"] is None  # pre-processing off
    assert detail["preprocess"] == PREPROCESS
    (span12,) = [v for v in status["views"] if v["name"] == "span12"]
    assert span12["last_cycle"]["preprocess"] == PREPROCESS


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"limit": 0}, "limit"),
        ({"limit": 201}, "limit"),
        ({"limit": "all"}, "limit"),
        ({"before": 0}, "before"),
        ({"before": 2**31}, "before"),
        ({"view": "../etc"}, "view"),
        ({"view": "v" * 65}, "view"),
    ],
)
def test_bad_cycle_query_is_422(
    factory: sessionmaker[Session], tokens: dict[str, str], params, field: str
) -> None:
    with _client(factory) as c:
        response = _get(c, tokens, CYCLES, **params)
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["query", field]


@pytest.mark.parametrize(("cycle_id", "code"), [("999999", 404), ("0", 422), ("1.5", 422)])
def test_bad_cycle_id(factory, tokens: dict[str, str], cycle_id: str, code: int) -> None:
    with _client(factory) as c:
        assert _get(c, tokens, f"{CYCLES}/{cycle_id}").status_code == code
        assert _get(c, tokens, f"{CYCLES}/{cycle_id}/snapshot").status_code == code


def test_cycle_snapshot(factory, tokens: dict[str, str], data_dir: Path) -> None:
    jpeg = b"\xff\xd8\xff\xe0 fake jpeg"
    (data_dir / "snapshots" / "span12").mkdir(parents=True)
    (data_dir / "snapshots/span12/cycle-1.jpg").write_bytes(jpeg)
    with_file = add_cycle(factory, "span12", T0, snapshot_path="snapshots/span12/cycle-1.jpg")
    gone = add_cycle(factory, "span12", T0, snapshot_path="snapshots/span12/cycle-2.jpg")
    without = add_cycle(factory, "span12", T0)
    with _client(factory, data_dir=data_dir) as c:
        response = _get(c, tokens, f"{CYCLES}/{with_file}/snapshot")
        assert response.status_code == 200
        assert response.headers["content-type"] == "image/jpeg"
        assert response.content == jpeg
        assert _get(c, tokens, f"{CYCLES}/{with_file}").json()["has_snapshot"] is True
        assert _get(c, tokens, f"{CYCLES}/{gone}/snapshot").status_code == 404
        assert _get(c, tokens, f"{CYCLES}/{without}/snapshot").status_code == 404
    with _client(factory) as c:  # no data_dir configured
        assert _get(c, tokens, f"{CYCLES}/{with_file}/snapshot").status_code == 404
