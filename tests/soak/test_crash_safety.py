"""Crash safety: SIGKILL the daemon at random points of its cycles, restart it, check the store.

The simulated pair runs in this process with the demo crane standing in the corridor, so
cycles raise and update clearance alarms; the daemon (`towerwatch run`) runs in a subprocess
over SQLite. Each round starts the daemon, asks for a cycle through the admin API, and kills
the daemon with SIGKILL after a random delay (seeded): before, during or after the cycle's
write. After every kill the database must pass its integrity check and hold every alarm it
held before, with counts that never went down and at most one open alarm per fingerprint;
after every restart the cycles the kill left running are marked interrupted; and after the
last round the scheduler still runs cycles to the end.

TW_TEST_CRASH_ROUNDS sets the number of kills (default 50, the issue's figure).
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import requests

from daemon_helpers import DaemonProcess, calibration_file, config_dict, free_port, write_config
from net_support import free_base_port
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.scene import load_scene

ROUNDS = int(os.environ.get("TW_TEST_CRASH_ROUNDS", "50"))
CAMERA_PASSWORD = "Crash-Test-S3cret"
ADMIN_KEY = "tw_crash-test-admin-key-0123456789abcdef"
VIEW = "span-ahead"
CRANE = {
    "kind": "crane",
    "foot_gcs": [-24.0, 250.0, 0.0],
    "height_m": 22.0,
    "width_m": 1.6,
    "jib_m": 22.0,
    "azimuth_deg": 60.0,
}


def _query(db: Path, sql: str) -> list[tuple[object, ...]]:
    with sqlite3.connect(db, timeout=10) as conn:
        return conn.execute(sql).fetchall()


def _alarms(db: Path) -> dict[int, tuple[str, int, int]]:
    """alarm id -> (fingerprint, count, active)."""
    rows = _query(db, "SELECT id, fingerprint, count, active FROM alarms")
    return {int(i): (str(f), int(c), int(a)) for i, f, c, a in rows}  # type: ignore[call-overload]


def _check_store(db: Path, before: dict[int, tuple[str, int, int]], round_no: int) -> None:
    assert _query(db, "PRAGMA integrity_check") == [("ok",)], f"round {round_no}"
    after = _alarms(db)
    lost = set(before) - set(after)
    assert not lost, f"round {round_no}: alarms {sorted(lost)} lost"
    for alarm_id, (fingerprint, count, _) in before.items():
        assert after[alarm_id][0] == fingerprint, f"round {round_no}: alarm {alarm_id} changed"
        assert after[alarm_id][1] >= count, f"round {round_no}: alarm {alarm_id} count fell"
    doubled = _query(
        db,
        "SELECT fingerprint, count(*) FROM alarms WHERE active = 1 "
        "GROUP BY fingerprint HAVING count(*) > 1",
    )
    assert not doubled, f"round {round_no}: open alarms duplicated: {doubled}"


@pytest.mark.slow
def test_sigkill_at_random_points_of_cycles_loses_nothing(tmp_path: Path) -> None:
    rng = np.random.default_rng(2026)
    pair = SimulatedPair(load_scene("demo"), base_port=free_base_port(), password=CAMERA_PASSWORD)
    for cam in pair.cameras.values():
        cam.ptz._sigma = 0.0  # exact preset landings: frames from the sim's per-pose cache
    pair.start()
    try:
        data_dir = tmp_path / "state"
        data = config_dict(pair, data_dir, free_port())
        data["views"][0]["calibration_file"] = str(calibration_file(pair, tmp_path / "cal.json"))
        data["api"]["bootstrap_admin_key"] = {"env": "TW_TEST_ADMIN_KEY"}
        config = write_config(tmp_path / "tower.toml", data)
        env = {
            "TW_TEST_CAMERA_PASSWORD": CAMERA_PASSWORD,
            "TW_TEST_ADMIN_KEY": ADMIN_KEY,
            "PYTHONUNBUFFERED": "1",
        }
        db = data_dir / "towerwatch.sqlite3"
        # Setup: the first cycle imports the calibration with reference frames of the clear
        # corridor; then the crane drives in.
        daemon = DaemonProcess(config, tmp_path / "stderr-setup.log", env)
        try:
            api = json.loads(daemon.ready_line())["api"]
            t0 = time.monotonic()
            _run_cycle_now(api)
            # Kills land up to about one cycle after the request: before, during and after
            # the write, whatever this machine's speed (this cycle also imported the
            # calibration, so it is a little longer than the others).
            max_kill_delay_s = min(max(time.monotonic() - t0, 2.0), 20.0)
            assert _query(db, "SELECT count(*) FROM calibrations WHERE active = 1") == [(1,)]
            assert daemon.terminate() == 0, daemon.stderr()
        finally:
            daemon.kill()
        put = requests.put(f"{pair.control.url}/scene/obstacles/crane", json=CRANE, timeout=10)
        assert put.status_code == 200, put.text
        known: dict[int, tuple[str, int, int]] = {}
        left_running: list[int] = []  # cycles a kill interrupted
        for round_no in range(ROUNDS):
            daemon = DaemonProcess(config, tmp_path / f"stderr-{round_no}.log", env)
            try:
                api = json.loads(daemon.ready_line())["api"]
                # Startup closed what the last kill left running, before it served.
                still = _query(db, "SELECT id FROM cycles WHERE state = 'running'")
                stale = [int(i) for (i,) in still if int(i) in left_running]  # type: ignore[call-overload]
                assert not stale, f"round {round_no}: cycles {stale} still running"
                _check_store(db, known, round_no)
                known = _alarms(db)
                threading.Thread(
                    target=_run_cycle_now, args=(api,), daemon=True, name=f"post-{round_no}"
                ).start()
                time.sleep(float(rng.uniform(0.0, max_kill_delay_s)))
            finally:
                daemon.kill()  # SIGKILL
            _check_store(db, known, round_no)
            running = _query(db, "SELECT id FROM cycles WHERE state = 'running'")
            left_running += [int(i) for (i,) in running]  # type: ignore[call-overload]
            known = _alarms(db)

        # The last restart: the scheduler resumes and a cycle completes.
        daemon = DaemonProcess(config, tmp_path / "stderr-final.log", env)
        try:
            api = json.loads(daemon.ready_line())["api"]
            last = _query(db, "SELECT coalesce(max(id), 0) FROM cycles")[0][0]
            _run_cycle_now(api)
            done = _query(db, f"SELECT outcome FROM cycles WHERE id > {last} AND state = 'done'")
            assert ("alarm",) in done, done
            assert daemon.terminate() == 0, daemon.stderr()
            known = _alarms(db)
        finally:
            daemon.kill()
    finally:
        pair.stop()

    _check_store(db, known, ROUNDS)
    states = dict(_query(db, "SELECT state, count(*) FROM cycles GROUP BY state"))
    assert set(states) <= {"done", "interrupted"}, states
    interrupted = {
        int(i) for (i,) in _query(db, "SELECT id FROM cycles WHERE state = 'interrupted'")
    }  # type: ignore[call-overload]
    assert set(left_running) <= interrupted
    # The kills must have hit cycles in flight, not only idle daemons (how many finished
    # before their kill depends on the machine's load: reported, not asserted).
    assert len(left_running) >= ROUNDS // 5, (len(left_running), states)
    clearance = _query(db, "SELECT count(*) FROM alarms WHERE kind = 'clearance'")[0][0]
    assert clearance, "the crane raised no clearance alarm"
    print(  # the figures the note and docs/reliability.md quote (pytest -s)
        json.dumps(
            {
                "rounds": ROUNDS,
                "cycles": states,
                "killed_mid_cycle": len(left_running),
                "max_kill_delay_s": round(max_kill_delay_s, 2),
                "alarms": len(known),
            }
        )
    )


def _run_cycle_now(api: str) -> None:
    try:
        requests.post(
            f"{api}/api/v1/admin/cycles",
            json={"view": VIEW},
            headers={"Authorization": f"Bearer {ADMIN_KEY}"},
            timeout=120,
        )
    except requests.RequestException:
        pass  # the daemon was killed under it
