"""`towerwatch demo` end to end: ready line, a crane alarm, ack, resolve, recalibration, stop.

The whole product runs in a subprocess on the simulated pair (real ONVIF, ISAPI and RTSP on
loopback, SQLite in tmp_path); the test talks to it only through its API and the simulator's
control endpoint, as a user would.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import requests

from net_support import SIM_OFFSETS, free_base_port
from towerwatch.devices.base import PTZPosition
from towerwatch.formats.survey_file import survey_to_dict
from towerwatch.sim.demo_site import survey_seen_by
from towerwatch.sim.optics import camera_at
from towerwatch.sim.scene import load_scene

CYCLE_INTERVAL_S = 10.0
ALARM_DEADLINE_S = 120.0  # the promise: an alarm within two minutes
VIEW = "span-ahead"


def _free_ports() -> tuple[int, int]:
    """(API port, simulator base port) with the simulator's offsets and base + 40 free now."""
    base = free_base_port((*SIM_OFFSETS, 40))
    return base + 40, base


class Demo:
    """A running `towerwatch demo` and what its ready line said."""

    def __init__(self, proc: subprocess.Popen[str], ready: dict[str, Any], base: int, log: Path):
        self.proc, self.ready, self.base, self.log = proc, ready, base, log

    def get(self, role: str, path: str, **params: Any) -> requests.Response:
        headers = {"Authorization": f"Bearer {self.ready['keys'][role]}"}
        return requests.get(
            f"{self.ready['api']}{path}", headers=headers, params=params, timeout=30
        )

    def post(self, role: str, path: str, body: Any, **params: Any) -> requests.Response:
        headers = {"Authorization": f"Bearer {self.ready['keys'][role]}"}
        return requests.post(
            f"{self.ready['api']}{path}", headers=headers, json=body, params=params, timeout=60
        )


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Demo]:
    workdir = tmp_path_factory.mktemp("demo")
    port, base = _free_ports()
    log = workdir / "demo.log"
    argv = [
        sys.executable,
        "-m",
        "towerwatch.cli",
        "demo",
        "--workdir",
        str(workdir),
        "--port",
        str(port),
        "--sim-base-port",
        str(base),
        "--interval-s",
        str(CYCLE_INTERVAL_S),
        "--crane-delay-s",
        "5",
    ]
    with log.open("w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            line = proc.stdout.readline() if proc.stdout else ""
            if not line:
                proc.wait(timeout=30)
                pytest.fail(f"demo exited {proc.returncode}: {log.read_text()[-3000:]}")
            yield Demo(proc, json.loads(line), base, log)
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()


def _wait_for(fn: Any, deadline_s: float, what: str, explain: Any = None) -> Any:
    t_end = time.monotonic() + deadline_s
    while time.monotonic() < t_end:
        value = fn()
        if value:
            return value
        time.sleep(1.0)
    pytest.fail(f"{what} within {deadline_s:.0f} s" + (f"; {explain()}" if explain else ""))


def _recent_cycles(demo: Demo, n: int = 12) -> str:
    """The view's last n cycles (outcome, fault text, stage times): why a wait ran out."""
    r = demo.get("viewer", "/api/v1/cycles", view=VIEW, limit=str(n))
    if r.status_code != 200:
        return f"cycles: HTTP {r.status_code}"
    rows = [
        f"#{c['id']} {c['started'][11:19]} {c['trigger']} {c['outcome']}: "
        f"{(c['fault'] or '')[:160]} {c.get('stage_timings_s')}"
        for c in r.json()["items"]
    ]
    return "last cycles, newest first: " + " | ".join(rows)


def test_ready_line_names_the_api_and_one_key_per_role(demo: Demo) -> None:
    assert demo.ready["api"].startswith("http://127.0.0.1:")
    assert set(demo.ready["keys"]) == {"viewer", "operator", "admin"}
    assert requests.get(demo.ready["api"] + "/healthz", timeout=5).json() == {"status": "ok"}
    cals = demo.get("viewer", "/api/v1/calibrations").json()["items"]
    active = [c for c in cals if c["active"]]
    assert len(active) == 1 and active[0]["view"] == "span-ahead"  # calibrated via the admin API


def _on_the_crane(alarm: dict[str, Any]) -> bool:
    x, y, _ = alarm["position_gcs"]
    return -35.0 < x < 0.0 and 230.0 < y < 275.0  # mast at (-24, 250), jib tip near (-5, 261)


def _ground_sigma_m(demo: Demo, alarm: dict[str, Any]) -> float:
    """The larger ground sigma of the measurement the alarm's position came from."""
    detail = demo.get("viewer", f"/api/v1/alarms/{alarm['id']}").json()
    here = np.asarray(alarm["position_gcs"], dtype=float)
    m = min(
        detail["measurements"], key=lambda m: np.linalg.norm(np.subtract(m["position_gcs"], here))
    )
    return max(float(v or 0.0) for v in m["sigma_gcs_m"][:2])


def _on_a_scene_object(demo: Demo, alarm: dict[str, Any]) -> bool:
    """Whether an alarm's point lies on one of the demo scene's standing objects (no ghost).

    Within the object's size plus 4 m, or plus three of the point's own ground sigmas: a
    tree 320 m out is ranged to +-5 m (1 sigma) by a 2 m baseline.
    """
    x, y, _ = alarm["position_gcs"]
    scene = load_scene("demo")
    slack_m: float | None = None
    for o in scene.obstacles:
        d = np.hypot(x - o.foot_gcs[0], y - o.foot_gcs[1]) - 0.5 * max(o.width_m, o.length_m)
        if d <= 4.0:
            return True
        if d <= 20.0:  # near enough to be this object mis-ranged: ask its sigma
            slack_m = 3.0 * _ground_sigma_m(demo, alarm) if slack_m is None else slack_m
            if d <= slack_m:
                return True
    # the demo leaves its calibration and check poles standing (4 m, in the corridor)
    poles = [(px, py) for px in scene.poles.x_m for py in scene.poles.y_m]
    poles += [c.foot_gcs[:2] for c in scene.check_poles]
    return any(np.hypot(x - px, y - py) <= 3.0 for px, py in poles)


def test_the_crane_raises_a_clearance_alarm_within_two_minutes(demo: Demo) -> None:
    def crane_alarms() -> list[dict[str, Any]]:
        r = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="active")
        assert r.status_code == 200
        items: list[dict[str, Any]] = r.json()["items"]
        return [a for a in items if _on_the_crane(a)]

    alarms = _wait_for(crane_alarms, ALARM_DEADLINE_S, "no clearance alarm on the crane")
    alarm = alarms[0]
    assert alarm["view"] == "span-ahead"
    assert alarm["conductor"] == "A"  # the crane stands beside phase A
    assert alarm["clearance_m"] < 15.0  # inside the 220 kV protection zone
    # The stereo detector also reports what stands in the protection zone all along (tree T3
    # 6.6 m under phase C, the truck under phase A: notices); ghosts: the next test.
    everything = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="active")
    assert any(_on_a_scene_object(demo, a) for a in everything.json()["items"]), everything.text
    snap = demo.get("viewer", f"/api/v1/alarms/{alarm['id']}/snapshot")
    assert snap.status_code == 200 and snap.headers["content-type"] == "image/jpeg"
    assert snap.content[:2] == b"\xff\xd8"
    assert (
        demo.post("viewer", f"/api/v1/alarms/{alarm['id']}/ack", {"comment": "x"}).status_code
        == 403
    )
    acked = demo.post("operator", f"/api/v1/alarms/{alarm['id']}/ack", {"comment": "crew called"})
    assert acked.status_code == 200 and acked.json()["acknowledged"] is True
    assert acked.json()["active"] is True  # acknowledged and active are separate
    status = demo.get("viewer", "/api/v1/status").json()
    assert "sim-Passw0rd" not in json.dumps(status)


def _survey_where_the_heads_stand(demo: Demo) -> dict[str, Any]:
    """A fresh pole survey from the heads' poses as the simulator's control endpoint reports."""
    control = f"http://127.0.0.1:{demo.base + 20}"

    def still() -> dict[str, Any] | None:
        state: dict[str, Any] = requests.get(f"{control}/state", timeout=10).json()
        return None if any(c["moving"] for c in state["cameras"].values()) else state

    state = _wait_for(still, 30.0, "the heads did not come to rest")
    scene = load_scene("demo")
    left, right = (
        camera_at(spec, PTZPosition(**state["cameras"][side]["position"]))
        for side, spec in (("left", scene.left), ("right", scene.right))
    )
    return survey_to_dict(survey_seen_by(scene, left, right, np.random.default_rng(77)))


def _upload_fresh_survey(demo: Demo) -> int:
    upload = demo.post(
        "admin", "/api/v1/admin/calibrations", _survey_where_the_heads_stand(demo), view=VIEW
    )
    assert upload.status_code == 201, upload.text
    assert upload.json()["active"] is False
    return int(upload.json()["id"])


def _active_calibration(demo: Demo) -> int:
    items = demo.get("viewer", "/api/v1/calibrations").json()["items"]
    return int(next(c["id"] for c in items if c["active"]))


def _ghosts(demo: Demo) -> list[dict[str, Any]]:
    """Open clearance alarms on neither the crane nor any object of the scene."""
    r = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="active")
    assert r.status_code == 200
    items: list[dict[str, Any]] = r.json()["items"]
    return [a for a in items if not (_on_the_crane(a) or _on_a_scene_object(demo, a))]


def test_no_ghost_alarm_while_the_crane_stands(demo: Demo) -> None:
    # Seen once in CI (a critical alarm 18 m up at 148 m, on the ray of the crane's jib at
    # 250 m: the lattice matched a period off). The floating-object filter's two gaps are
    # closed and tested on a rendered stand-in in test_stereo_detector.py; the xfail went
    # after four clean-clone runs in a row passed.
    assert _ghosts(demo) == []


def test_recalibration_is_refused_while_the_crane_alarm_is_active(demo: Demo) -> None:
    old = _active_calibration(demo)
    new = _upload_fresh_survey(demo)
    activated = demo.post("admin", f"/api/v1/admin/calibrations/{new}/activate", None)
    # References taken now would contain the crane and hide it from the detector.
    assert activated.status_code == 409, activated.text
    assert "active clearance alarm" in activated.json()["detail"]
    assert _active_calibration(demo) == old


def test_the_alarm_resolves_after_the_crane_leaves(demo: Demo) -> None:
    control = f"http://127.0.0.1:{demo.base + 20}"

    def crane_arrived() -> bool:
        state = requests.get(f"{control}/state", timeout=10).json()
        crane = next(o for o in state["obstacles"] if o["name"] == "crane")
        return bool(crane["foot_gcs"] == [-24.0, 250.0, 0.0])

    _wait_for(crane_arrived, 60.0, "the demo crane did not arrive")  # else it drives back in
    assert requests.delete(f"{control}/scene/obstacles/crane", timeout=10).status_code == 200

    def resolved() -> bool:
        r = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="active")
        return r.status_code == 200 and not any(_on_the_crane(a) for a in r.json()["items"])

    _wait_for(
        resolved,
        6 * CYCLE_INTERVAL_S + 30.0,
        "the crane's alarm did not resolve",
        lambda: _recent_cycles(demo),
    )
    gone = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="resolved").json()
    crane = [a for a in gone["items"] if _on_the_crane(a)]
    assert crane and all(a["resolved_at"] for a in crane)


def _when_free(send: Any, within_s: float = 90.0) -> Any:
    """send(), asked again after Retry-After while a scheduled cycle (or a reference capture)
    holds the view: 409 busy, with Retry-After, is the API's answer then."""
    deadline = time.monotonic() + within_s
    while True:
        r = send()
        busy = r.status_code == 409 and "Retry-After" in r.headers
        if not busy or time.monotonic() > deadline:
            return r
        assert "in a cycle or a reference capture" in r.text, r.text
        time.sleep(float(r.headers["Retry-After"]))


def _cycle_now(demo: Demo, within_s: float = 90.0) -> Any:
    """POST /admin/cycles once the view is free."""
    return _when_free(lambda: demo.post("admin", "/api/v1/admin/cycles", {"view": VIEW}), within_s)


def test_recalibrating_over_standing_alarms_needs_force_and_keeps_seeing_them(
    demo: Demo,
) -> None:
    old = _active_calibration(demo)
    new = _upload_fresh_survey(demo)
    path = f"/api/v1/admin/calibrations/{new}/activate"
    assert demo.post("operator", path, None).status_code == 403
    # The notices of the objects standing in the zone stay open: activating needs force ...
    # (a scheduled cycle holding the view answers 409 busy too: asked again then)
    refused = _when_free(lambda: demo.post("admin", path, None))
    assert refused.status_code == 409 and "force" in refused.text, refused.text
    activated = _when_free(lambda: demo.post("admin", path, None, force="true"))
    assert activated.status_code == 200, f"{activated.text}; {_recent_cycles(demo)}"
    assert _active_calibration(demo) == new != old
    cycle = _cycle_now(demo)
    assert cycle.status_code == 200, f"{cycle.text}; {_recent_cycles(demo)}"
    body = cycle.json()
    assert body["calibration_id"] == new
    assert body["registration_residual_px"] < 0.5
    # ... and the stereo detector, which learns the ground and not the objects from the new
    # reference frames, still sees them; the crane is gone.
    assert body["outcome"] == "alarm", body
    still = demo.get("viewer", "/api/v1/alarms", kind="clearance", state="active").json()
    assert still["items"], still
    assert not [a for a in still["items"] if _on_the_crane(a)], still
    assert any(_on_a_scene_object(demo, a) for a in still["items"]), still


def test_sigterm_stops_cleanly(demo: Demo) -> None:
    demo.proc.send_signal(signal.SIGTERM)
    assert demo.proc.wait(timeout=60) == 0, demo.log.read_text()[-3000:]
    db = next(Path(demo.log.parent).glob("*.sqlite3"))
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        running = conn.execute("SELECT count(*) FROM cycles WHERE state = 'running'").fetchone()
        assert running[0] == 0
    assert "Traceback" not in demo.log.read_text()


def test_demo_refuses_a_port_clash_in_one_line(tmp_path: Path) -> None:
    port, base = _free_ports()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "towerwatch.cli",
            "demo",
            "--workdir",
            str(tmp_path),
            "--port",
            str(base + 1),
            "--sim-base-port",
            str(base),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ},
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "collides" in result.stderr
