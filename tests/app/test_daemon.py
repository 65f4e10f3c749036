"""The composition root: its small parts in process, and `towerwatch run` end to end.

End to end: the simulated pair runs in this process, the daemon in a subprocess on a config
that imports a calibration file, with a NOTIFY_SOCKET stand-in. It is stopped with SIGTERM
while a cycle runs; the database must stay consistent.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import stat
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import requests
from sqlalchemy import select

from daemon_helpers import (
    DaemonProcess,
    NotifyListener,
    calibration_file,
    config_dict,
    free_port,
    write_config,
)
from net_support import free_base_port
from towerwatch.app import (
    CURSOR_KEY_BYTES,
    ensure_bootstrap_key,
    load_cursor_key,
)
from towerwatch.geometry.errors import InputError
from towerwatch.sdnotify import Notifier, watchdog_interval_s
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.scene import load_scene
from towerwatch.storage import migrate
from towerwatch.storage.apikeys import authenticate, create_api_key
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.models import ApiKey, Audit

CAMERA_PASSWORD = "Daemon-Test-S3cret"
ADMIN_KEY = "tw_bootstrap-admin-key-for-tests-0123456789"
VIEW = "span-ahead"


# --- in process ------------------------------------------------------------------------------


@pytest.mark.parametrize("abstract", [False, True])
def test_sd_notify_reaches_the_socket(tmp_path: Path, abstract: bool) -> None:
    path = f"@towerwatch-test-{uuid.uuid4().hex}" if abstract else str(tmp_path / "notify")
    listener = NotifyListener(path)
    try:
        notifier = Notifier(path)
        assert notifier.ready("up") and notifier.watchdog() and notifier.stopping()
        assert listener.wait_for("READY=1", 5) and listener.wait_for("STATUS=up", 5)
        assert listener.wait_for("WATCHDOG=1", 5) and listener.wait_for("STOPPING=1", 5)
        notifier.close()
    finally:
        listener.close()


def test_sd_notify_without_a_socket_is_quiet(tmp_path: Path) -> None:
    assert not Notifier(None).ready()
    missing = Notifier(str(tmp_path / "nobody-listens"))
    assert not missing.notify("READY=1")  # logged once, never raised
    assert not missing.notify("WATCHDOG=1")


def test_watchdog_interval() -> None:
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "3000000"}) == 1.5
    mine = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_interval_s(mine) == 1.5


def test_cursor_key_is_made_once_and_private(tmp_path: Path) -> None:
    key = load_cursor_key(tmp_path)
    path = tmp_path / "cursor.key"
    assert len(key) == CURSOR_KEY_BYTES
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_cursor_key(tmp_path) == key  # survives a restart
    path.write_bytes(b"short")
    with pytest.raises(InputError, match="cursor.key"):
        load_cursor_key(tmp_path)


def test_bootstrap_key_stored_hashed_once(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite3'}"
    migrate.upgrade(url)
    engine = make_engine(url)
    try:
        factory = make_session_factory(engine)
        assert ensure_bootstrap_key(factory, ADMIN_KEY)
        assert not ensure_bootstrap_key(factory, ADMIN_KEY)
        with factory.begin() as session:
            keys = list(session.scalars(select(ApiKey)))
            assert [(k.role, k.revoked) for k in keys] == [("admin", False)]
            assert ADMIN_KEY not in keys[0].digest
            key = authenticate(session, ADMIN_KEY)
            assert key is not None and key.role == "admin"
            assert [a.action for a in session.scalars(select(Audit))] == ["apikey.create"]
        with pytest.raises(InputError, match="bootstrap_admin_key"):
            ensure_bootstrap_key(factory, "short")
    finally:
        engine.dispose()


# --- end to end ------------------------------------------------------------------------------


@pytest.fixture
def pair() -> Iterator[SimulatedPair]:
    p = SimulatedPair(load_scene("demo"), base_port=free_base_port(), password=CAMERA_PASSWORD)
    p.start()
    yield p
    p.stop()


@pytest.fixture
def idle_pair() -> SimulatedPair:
    """A pair whose ports name nobody (never started): enough for config-only tests."""
    return SimulatedPair(load_scene("demo"), base_port=free_base_port(), password=CAMERA_PASSWORD)


def _env(notify: str | None = None, watchdog_usec: int | None = None) -> dict[str, str]:
    env = {"TW_TEST_CAMERA_PASSWORD": CAMERA_PASSWORD, "TW_TEST_ADMIN_KEY": ADMIN_KEY}
    env = {**env, "PYTHONUNBUFFERED": "1"}
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    return env


def _cycle_states(db: Path) -> list[tuple[int, str, str | None]]:
    with sqlite3.connect(db) as conn:
        return conn.execute("SELECT id, state, outcome FROM cycles ORDER BY id").fetchall()


@pytest.mark.slow
def test_run_serves_and_stops_cleanly_on_sigterm_during_a_cycle(
    pair: SimulatedPair, tmp_path: Path
) -> None:
    data_dir = tmp_path / "state"
    data = config_dict(pair, data_dir, free_port())
    data["views"][0]["calibration_file"] = str(calibration_file(pair, tmp_path / "span.json"))
    data["api"]["bootstrap_admin_key"] = {"env": "TW_TEST_ADMIN_KEY"}
    del data["cameras"]["right"]["rtsp_url"]  # the daemon asks the camera (ISAPI) for it
    config = write_config(tmp_path / "tower.toml", data)
    notify = NotifyListener(str(tmp_path / "notify"))
    daemon = DaemonProcess(config, tmp_path / "stderr.log", _env(notify.path, 2_000_000))
    try:
        ready = json.loads(daemon.ready_line())
        api = ready["api"]
        assert ready["views"] == [VIEW]
        assert notify.wait_for("READY=1", 5)
        assert requests.get(f"{api}/healthz", timeout=5).status_code == 200

        db = data_dir / "towerwatch.sqlite3"
        url = f"sqlite:///{db}"
        assert migrate.current_revision(url) == migrate.head_revision()
        assert stat.S_IMODE(data_dir.stat().st_mode) == 0o750
        assert stat.S_IMODE((data_dir / "cursor.key").stat().st_mode) == 0o600
        engine = make_engine(url)
        try:
            with make_session_factory(engine).begin() as session:
                viewer, _ = create_api_key(session, "test-viewer", "viewer")
        finally:
            engine.dispose()
        answer = requests.get(
            f"{api}/api/v1/status", headers={"Authorization": f"Bearer {viewer}"}, timeout=10
        )
        assert answer.status_code == 200, answer.text
        status = answer.json()
        assert {c["name"] for c in status["cameras"]} == {"left", "right"}
        (view,) = status["views"]
        assert view["name"] == VIEW and view["next_run"] is not None
        assert view["active_calibration"] is not None  # imported from the config's file
        assert CAMERA_PASSWORD not in answer.text

        # Run a cycle now through the admin API (the bootstrap key) and SIGTERM it midway.
        admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
        answers: list[int] = []

        def run_now() -> None:
            try:
                r = requests.post(
                    f"{api}/api/v1/admin/cycles", json={"view": VIEW}, headers=admin, timeout=120
                )
                answers.append(r.status_code)
            except requests.RequestException:
                answers.append(-1)  # the daemon stopped under it

        poster = threading.Thread(target=run_now, daemon=True)
        poster.start()
        deadline = time.monotonic() + 90
        while not any(state == "running" for _, state, _ in _cycle_states(db)):
            assert time.monotonic() < deadline, _cycle_states(db)
            time.sleep(0.02)
        assert notify.wait_for("WATCHDOG=1", 10)
        assert daemon.terminate() == 0, daemon.stderr()
        poster.join(30)
    finally:
        daemon.kill()
        notify.close()
    assert notify.seen("STOPPING=1") == 1
    states = _cycle_states(db)
    assert states, "no cycle was recorded"
    assert {state for _, state, _ in states} <= {"done", "interrupted"}, states
    assert all(outcome is not None for _, _, outcome in states), states
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    log = daemon.stderr()
    assert CAMERA_PASSWORD not in log and ADMIN_KEY not in log


def test_run_refuses_a_bad_config_before_anything_runs(
    idle_pair: SimulatedPair, tmp_path: Path
) -> None:
    data_dir = tmp_path / "state"
    data = config_dict(idle_pair, data_dir, free_port())
    data["views"][0]["interval_s"] = 1.0
    config = write_config(tmp_path / "tower.toml", data)
    daemon = DaemonProcess(config, tmp_path / "stderr.log", _env())
    try:
        assert daemon.proc.wait(timeout=60) == 2
    finally:
        daemon.kill()
    lines = daemon.stderr().strip().splitlines()
    assert len(lines) == 1 and "views[0].interval_s" in lines[0], lines
    assert not data_dir.exists()


@pytest.mark.parametrize("problem", ["calibration_file", "api.port", "bootstrap_admin_key"])
def test_run_refuses_unusable_inputs_before_anything_runs(
    idle_pair: SimulatedPair, tmp_path: Path, problem: str
) -> None:
    data_dir = tmp_path / "state"
    data = config_dict(idle_pair, data_dir, free_port())
    busy = socket.socket()
    expected = problem
    if problem == "calibration_file":
        (tmp_path / "cal.json").write_text("{not json")
        data["views"][0]["calibration_file"] = str(tmp_path / "cal.json")
        expected = str(tmp_path / "cal.json")
    elif problem == "api.port":
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        data["api"]["port"] = busy.getsockname()[1]
    else:
        data["api"]["bootstrap_admin_key"] = "too-short"
    config = write_config(tmp_path / "tower.toml", data)
    daemon = DaemonProcess(config, tmp_path / "stderr.log", _env())
    try:
        assert daemon.proc.wait(timeout=60) == 2
    finally:
        daemon.kill()
        busy.close()
    lines = daemon.stderr().strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], lines
    assert "too-short" not in lines[0]
    assert not data_dir.exists()


def test_run_check_prints_a_summary_without_secrets(
    idle_pair: SimulatedPair, tmp_path: Path
) -> None:
    data = config_dict(idle_pair, tmp_path / "state", free_port())
    data["api"]["bootstrap_admin_key"] = {"env": "TW_TEST_ADMIN_KEY"}
    config = write_config(tmp_path / "tower.toml", data)
    done = subprocess.run(
        [sys.executable, "-m", "towerwatch.cli", "run", "--config", str(config), "--check"],
        capture_output=True,
        text=True,
        env={**os.environ, **_env()},
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    out = done.stdout
    summary = json.loads(out)
    assert summary["tower_id"] and [v["name"] for v in summary["views"]] == [VIEW]
    assert summary["secrets"]["api.bootstrap_admin_key"] == "set"
    assert CAMERA_PASSWORD not in out and ADMIN_KEY not in out
    assert not (tmp_path / "state").exists()


@pytest.mark.slow
def test_unreachable_cameras_do_not_stop_the_daemon(
    idle_pair: SimulatedPair, tmp_path: Path
) -> None:
    """No camera answers at start: the daemon serves and reports camera_offline; once the
    cameras come up it connects to them (stream URI asked again) and the alarm resolves."""
    data_dir = tmp_path / "state"
    data = config_dict(idle_pair, data_dir, free_port(), interval_s=3600.0)
    del data["cameras"]["right"]["rtsp_url"]  # asks the (dead) camera for its stream URI
    data["schedule"]["health_interval_s"] = 5.0
    config = write_config(tmp_path / "tower.toml", data)
    daemon = DaemonProcess(config, tmp_path / "stderr.log", _env())
    db = data_dir / "towerwatch.sqlite3"

    def offline_alarms() -> list[tuple[str, int, str]]:
        with sqlite3.connect(db) as conn:
            return conn.execute(
                "SELECT view, active, message FROM alarms "
                "WHERE kind = 'device' AND fingerprint LIKE '%:camera_offline'"
            ).fetchall()

    def wait_until(predicate: Callable[[], bool], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, daemon.stderr()[-4000:]
            time.sleep(0.2)

    started = False
    try:
        api = json.loads(daemon.ready_line())["api"]
        wait_until(lambda: bool(offline_alarms()), 90)
        rows = offline_alarms()
        assert [(v, a) for v, a, _ in rows] == [(VIEW, 1)]
        assert "left" in rows[0][2] and "right" in rows[0][2]
        assert requests.get(f"{api}/healthz", timeout=5).status_code == 200
        idle_pair.start()
        started = True
        wait_until(lambda: [a for _, a, _ in offline_alarms()] == [0], 150)
        assert daemon.terminate() == 0, daemon.stderr()
    finally:
        daemon.kill()
        if started:
            idle_pair.stop()
    assert CAMERA_PASSWORD not in daemon.stderr()
