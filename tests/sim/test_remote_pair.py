"""`RemotePair` (`towerwatch demo --sim-process`): the simulated pair in a child process,
driven over ISAPI and the control endpoint as the demo drives the in-process pair."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace

import pytest

from net_support import free_base_port
from towerwatch.sim.remote_pair import RemotePair
from towerwatch.sim.scene import load_scene

SETTLE_S = 30.0


@pytest.fixture
def pair() -> Iterator[RemotePair]:
    remote = RemotePair("demo", load_scene("demo"), base_port=free_base_port())
    remote.start()
    yield remote
    remote.stop()


def test_the_child_serves_what_the_demo_uses(pair: RemotePair) -> None:
    ends = pair.cameras["left"].endpoints()
    assert set(ends) == {"onvif", "isapi", "rtsp", "username", "password"}
    assert pair.cameras["right"].spec == pair.scene.right
    for cam in pair.cameras.values():
        cam.ptz.goto_preset("1")
    deadline = time.monotonic() + SETTLE_S
    while any(cam.ptz.moving() for cam in pair.cameras.values()):
        assert time.monotonic() < deadline, "the heads did not settle"
        time.sleep(0.05)
    state = pair.state()
    for side, cam in pair.cameras.items():
        assert cam.ptz.position().pan_deg == state["cameras"][side]["position"]["pan_deg"]

    crane = next(o for o in pair.scene.obstacles if o.name == "crane")
    moved = replace(crane, foot_gcs=(4.0, 120.0, 0.0))
    pair.put_obstacle(moved)
    served = next(o for o in pair.state()["obstacles"] if o["name"] == "crane")
    assert served["foot_gcs"] == [4.0, 120.0, 0.0]
    assert next(o for o in pair.scene.obstacles if o.name == "crane").foot_gcs == moved.foot_gcs


def test_stop_ends_the_child(pair: RemotePair) -> None:
    child = pair._child
    assert child is not None and child.poll() is None
    pair.stop()
    assert child.poll() is not None
