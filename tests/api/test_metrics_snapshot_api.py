"""GET /metrics (Prometheus text, values from the database and the daemon) and alarm
snapshots confined to data_dir."""

from __future__ import annotations

import logging
from datetime import timedelta
from pathlib import Path

import pytest
from api_fakes import (
    CURSOR_KEY,
    T0,
    FakeMonitor,
    add_cycle,
    auth,
    database_copy,
    seed_keys,
)
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import text
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.monitoring.detector import Candidate
from towerwatch.storage.alarms import (
    ClearanceObservation,
    resolve_device_alarm,
    upsert_clearance_alarm,
    upsert_device_alarm,
)
from towerwatch.storage.models import Alarm

METRICS = "/metrics"


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    path = tmp_path / "data"
    path.mkdir()
    return path


def _clearance(fingerprint: str, severity: str, snapshot_path: str | None = None):
    return ClearanceObservation(
        view="span12",
        fingerprint=fingerprint,
        severity=severity,
        clearance_m=4.0,
        height_m=16.0,
        position_gcs=(1.0, 60.0, 16.0),
        seen_at=T0,
        conductor="A",
        snapshot_path=snapshot_path,
    )


def _scrape(client: TestClient, tokens: dict[str, str]) -> dict[tuple[str, tuple], float]:
    response = client.get(METRICS, headers=auth(tokens["viewer"]))
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
    samples: dict[tuple[str, tuple], float] = {}
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            samples[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return samples


def _value(samples, name: str, **labels: str) -> float:
    return samples[(name, tuple(sorted(labels.items())))]


# -- metrics ------------------------------------------------------------------------------


def test_metrics_have_the_seeded_values(
    factory: sessionmaker[Session], tokens: dict[str, str]
) -> None:
    with factory.begin() as s:
        upsert_clearance_alarm(s, _clearance("span12:clearance:0:30", "critical"))
        upsert_clearance_alarm(s, _clearance("span12:clearance:1:30", "critical"))
        upsert_clearance_alarm(s, _clearance("span12:clearance:2:30", "warning"))
        upsert_device_alarm(s, "span12", "camera_offline", "notice", "left offline", T0)
        upsert_device_alarm(s, "span13", "camera_moved", "warning", "moved", T0)
        resolve_device_alarm(s, "span13", "camera_moved", T0 + timedelta(minutes=1))
    for i, outcome in enumerate(["clear", "clear", "alarm", "device_fault"]):
        add_cycle(factory, "span12", T0 + timedelta(minutes=5 * i), outcome)
    add_cycle(factory, "span13", T0, "clear")
    monitor = FakeMonitor(factory, views=("span12", "span13"))
    monitor.busy.add("span13")
    monitor.flag("span12", Candidate(uv_left=(1.0, 2.0)))
    monitor.flag("span12", Candidate(uv_left=(3.0, 4.0)))
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor)) as c:
        samples = _scrape(c, tokens)
    active = "towerwatch_alarms_active"
    assert _value(samples, active, kind="clearance", severity="critical") == 2
    assert _value(samples, active, kind="clearance", severity="warning") == 1
    assert _value(samples, active, kind="clearance", severity="notice") == 0
    assert _value(samples, active, kind="device", severity="notice") == 1
    assert _value(samples, active, kind="device", severity="warning") == 0  # resolved
    cycles = "towerwatch_cycles_total"
    assert _value(samples, cycles, view="span12", outcome="clear") == 2
    assert _value(samples, cycles, view="span12", outcome="alarm") == 1
    assert _value(samples, cycles, view="span12", outcome="device_fault") == 1
    assert _value(samples, cycles, view="span13", outcome="clear") == 1
    assert _value(samples, cycles, view="span13", outcome="alarm") == 0
    last = "towerwatch_last_cycle_timestamp_seconds"
    assert (
        _value(samples, last, view="span12") == (T0 + timedelta(minutes=15, seconds=3)).timestamp()
    )
    assert _value(samples, "towerwatch_camera_online", camera="left") == 1
    assert _value(samples, "towerwatch_camera_online", camera="right") == 0
    assert _value(samples, "towerwatch_view_running", view="span12") == 0
    assert _value(samples, "towerwatch_view_running", view="span13") == 1
    assert _value(samples, "towerwatch_flags_pending", view="span12") == 2
    assert _value(samples, "towerwatch_database_up") == 1
    assert any(name == "process_resident_memory_bytes" for name, _ in samples)


def test_metrics_are_per_app_and_live(
    factory: sessionmaker[Session], tokens: dict[str, str], template_db: Path, tmp_path: Path
) -> None:
    other_dir = tmp_path / "other"
    other_dir.mkdir()
    with database_copy(template_db, other_dir) as other:
        other_tokens = seed_keys(other)
        with factory.begin() as s:
            upsert_clearance_alarm(s, _clearance("span12:clearance:0:30", "critical"))
        first = TestClient(create_app(factory, cursor_key=CURSOR_KEY))
        second = TestClient(create_app(other, cursor_key=CURSOR_KEY))
        with first, second:
            name, labels = "towerwatch_alarms_active", {"kind": "clearance", "severity": "critical"}
            assert _value(_scrape(first, tokens), name, **labels) == 1
            assert _value(_scrape(second, other_tokens), name, **labels) == 0
            with factory.begin() as s:  # a write here drops the cached counts
                upsert_clearance_alarm(s, _clearance("span12:clearance:5:30", "critical"))
            assert _value(_scrape(first, tokens), name, **labels) == 2
            # Without a daemon there are no camera or view gauges.
            assert not any(n.startswith("towerwatch_camera") for n, _ in _scrape(first, tokens))


def test_metrics_negotiate_openmetrics(
    factory: sessionmaker[Session], tokens: dict[str, str]
) -> None:
    accept = "application/openmetrics-text; version=1.0.0"
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY)) as c:
        response = c.get(METRICS, headers={**auth(tokens["viewer"]), "Accept": accept})
    assert response.headers["content-type"].startswith("application/openmetrics-text")
    assert response.text.rstrip().endswith("# EOF")
    assert "towerwatch_alarms_active" in response.text


def test_metrics_survive_a_failing_database(
    factory: sessionmaker[Session], tokens: dict[str, str]
) -> None:
    with factory.begin() as s:  # the key table still answers, the alarm table is gone
        s.execute(text("DROP TABLE measurements"))
        s.execute(text("DROP TABLE alarms"))
    monitor = FakeMonitor(factory)
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor)) as c:
        samples = _scrape(c, tokens)
    assert _value(samples, "towerwatch_database_up") == 0
    assert not any(name == "towerwatch_alarms_active" for name, _ in samples)
    assert _value(samples, "towerwatch_camera_online", camera="left") == 1


def test_metrics_need_a_key(factory: sessionmaker[Session], tokens: dict[str, str]) -> None:
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY)) as c:
        assert c.get(METRICS).status_code == 401
        assert c.get(METRICS, headers=auth(tokens["revoked"])).status_code == 401
        assert c.get("/api/v1/metrics", headers=auth(tokens["viewer"])).status_code == 404


# -- alarm snapshots ----------------------------------------------------------------------


def _alarm_with_snapshot(factory: sessionmaker[Session], snapshot_path: str | None) -> int:
    with factory.begin() as s:
        alarm = upsert_clearance_alarm(s, _clearance("span12:clearance:0:30", "warning"))
        alarm.snapshot_path = snapshot_path  # raw, as a damaged or hostile row could hold
        return alarm.id


def _snapshot(client: TestClient, tokens: dict[str, str], alarm_id: int):
    return client.get(f"/api/v1/alarms/{alarm_id}/snapshot", headers=auth(tokens["viewer"]))


def test_alarm_snapshot_is_served(
    factory: sessionmaker[Session], tokens: dict[str, str], data_dir: Path
) -> None:
    jpeg = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 10
    (data_dir / "snapshots/span12").mkdir(parents=True)
    (data_dir / "snapshots/span12/alarm.jpg").write_bytes(jpeg)
    alarm_id = _alarm_with_snapshot(factory, "snapshots/span12/alarm.jpg")
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY, data_dir=data_dir)) as c:
        response = _snapshot(c, tokens, alarm_id)
        assert response.status_code == 200
        assert response.headers["content-type"] == "image/jpeg"
        assert response.headers["x-content-type-options"] == "nosniff"
        assert response.content == jpeg
        (data_dir / "snapshots/span12/alarm.jpg").unlink()  # retention removed it
        assert _snapshot(c, tokens, alarm_id).status_code == 404
        assert _snapshot(c, tokens, 999_999).status_code == 404


@pytest.mark.parametrize(
    "snapshot_path",
    [
        "../../etc/passwd",
        "snapshots/../../secret.txt",
        "/etc/passwd",
        "{outside}",  # absolute path to a real file outside data_dir
        "escape/secret.txt",  # a symlinked directory leading out of data_dir
        "link.jpg",  # a symlink to a file outside data_dir
        "snapshots\\..\\..\\secret.txt",
        "snap\x00shot.jpg",
        "",
        ".",
        "snapshots",  # a directory, not a file
    ],
)
def test_alarm_snapshot_stays_inside_data_dir(
    factory: sessionmaker[Session],
    tokens: dict[str, str],
    data_dir: Path,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    snapshot_path: str,
) -> None:
    outside = tmp_path / "secret.txt"
    outside.write_bytes(b"\xff\xd8 not yours")
    (data_dir / "snapshots").mkdir()
    (data_dir / "escape").symlink_to(tmp_path, target_is_directory=True)
    (data_dir / "link.jpg").symlink_to(outside)
    alarm_id = _alarm_with_snapshot(factory, snapshot_path.format(outside=outside))
    with (
        TestClient(create_app(factory, cursor_key=CURSOR_KEY, data_dir=data_dir)) as c,
        caplog.at_level(logging.WARNING, logger="towerwatch.api.files"),
    ):
        response = _snapshot(c, tokens, alarm_id)
    assert response.status_code == 404, response.text
    assert b"not yours" not in response.content
    if snapshot_path not in (".", "snapshots"):
        assert caplog.records, "a refused path is logged"


def test_alarm_without_snapshot_is_404(
    factory: sessionmaker[Session], tokens: dict[str, str], data_dir: Path
) -> None:
    alarm_id = _alarm_with_snapshot(factory, None)
    with TestClient(create_app(factory, cursor_key=CURSOR_KEY, data_dir=data_dir)) as c:
        assert _snapshot(c, tokens, alarm_id).status_code == 404
    with factory() as s:
        assert s.get(Alarm, alarm_id) is not None
