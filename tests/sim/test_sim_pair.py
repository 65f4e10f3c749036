"""The whole simulated pair driven by the production clients, as a new user would."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest

from net_support import free_base_port
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.devices.base import PTZPosition
from towerwatch.devices.isapi import IsapiCamera
from towerwatch.devices.onvif import OnvifPTZCamera
from towerwatch.devices.verify import wait_for_preset
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.scene import load_scene


@pytest.fixture(scope="module")
def pair() -> Iterator[SimulatedPair]:
    p = SimulatedPair(load_scene("demo"), base_port=free_base_port(), fps=5.0)
    p.start()
    yield p
    p.stop()


def _post(url: str, body: object) -> object:
    req = urllib.request.Request(
        url,
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=5) as r:
        return json.loads(r.read())


def test_ready_line_names_every_endpoint(pair: SimulatedPair) -> None:
    line = pair.ready_line()
    for side in ("left", "right"):
        cam = line["cameras"][side]
        assert cam["onvif"].endswith("/onvif/device_service")
        assert cam["isapi"].startswith("http://") and cam["rtsp"].startswith("rtsp://")
        assert cam["username"] and cam["password"]


def test_both_adapters_drive_the_same_head(pair: SimulatedPair) -> None:
    ends = pair.ready_line()["cameras"]["left"]
    host, port = ends["onvif"].split("/")[2].split(":")
    with (
        OnvifPTZCamera("left", host, int(port), ends["username"], ends["password"]) as onvif,
        IsapiCamera("left", ends["isapi"], ends["username"], ends["password"]) as isapi,
    ):
        presets = onvif.presets()
        assert presets and presets[0].id
        onvif.goto_preset(presets[0].id)
        expected = pair.cameras["left"].ptz.presets()[0].position
        status = wait_for_preset(isapi, expected, tolerance_deg=0.2, timeout_s=10, poll_s=0.1)
        assert abs(status.position.pan_deg - expected.pan_deg) < 0.2
        assert isapi.snapshot_jpeg()[:2] == b"\xff\xd8"


def test_stream_shows_the_rendered_scene_and_obeys_faults(pair: SimulatedPair) -> None:
    ends = pair.ready_line()["cameras"]["right"]
    reader = RtspReader(
        "right",
        ends["rtsp"],
        username=ends["username"],
        password=ends["password"],
        open_timeout_s=5,
        read_timeout_s=3,
        stall_after_s=1.5,
        backoff_min_s=0.2,
        backoff_max_s=1.0,
    )
    reader.start()
    try:
        frame = reader.wait_frame(timeout_s=15)
        assert frame is not None and frame.image.shape == (1080, 1920, 3)
        assert float(np.std(frame.image)) > 10  # a textured scene, not a blank picture
        _post(f"{pair.control.url}/cameras/right/faults", {"stream_drop": True})
        assert reader.wait_state(
            {StreamState.DOWN, StreamState.CONNECTING, StreamState.STALLED}, timeout_s=10
        )
        _post(f"{pair.control.url}/cameras/right/faults", {"stream_drop": False})
        assert reader.wait_state({StreamState.STREAMING}, timeout_s=15)
    finally:
        reader.stop()


def test_control_endpoint_refuses_unknown_switches(pair: SimulatedPair) -> None:
    with pytest.raises(urllib.error.HTTPError) as info:
        _post(f"{pair.control.url}/cameras/left/faults", {"no_such_switch": True})
    assert info.value.code == 422


@pytest.mark.slow
def test_sim_cameras_command_prints_the_ready_line_and_stops_on_sigterm() -> None:
    base = free_base_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "towerwatch.cli",
            "sim-cameras",
            "--scene",
            "demo",
            "--base-port",
            str(base),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ},
    )
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        ready = json.loads(line)
        assert set(ready["cameras"]) == {"left", "right"}
        with urllib.request.urlopen(ready["control"] + "/state", timeout=5) as r:
            assert json.loads(r.read())["cameras"]["left"]["faults"]["stream_drop"] is False
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=15) == 0
        finally:
            if proc.poll() is None:
                proc.kill()


def test_isapi_snapshot_fallback_reads_the_rendered_view(pair: SimulatedPair) -> None:
    from towerwatch.capture.snapshot_reader import SnapshotReader

    ends = pair.ready_line()["cameras"]["left"]
    with IsapiCamera("left", ends["isapi"], ends["username"], ends["password"]) as isapi:
        reader = SnapshotReader("left", isapi, period_s=0.2).start()
        try:
            frame = reader.wait_frame(timeout_s=10)
        finally:
            reader.stop()
    assert frame is not None and frame.image.shape == (1080, 1920, 3)
    assert float(np.std(frame.image)) > 10


def test_control_state_answers_while_a_head_moves(pair: SimulatedPair) -> None:
    # The PTZ model's times are numpy floats: /state once failed with "bool is not JSON".
    cam = pair.cameras["left"]
    cam.ptz.absolute_move(PTZPosition(cam.ptz.position().pan_deg + 5.0, 3.0, 3.0))
    cam.ptz.goto_preset("1")  # lands with numpy pointing noise
    with urllib.request.urlopen(pair.ready_line()["control"] + "/state", timeout=5) as r:
        state = json.loads(r.read())
    assert state["cameras"]["left"]["moving"] in (True, False)
