"""ISAPI snapshot fallback: stills through the real ISAPI adapter feed the pair grabber."""

from __future__ import annotations

import time
from collections.abc import Iterator
from datetime import UTC, datetime

import cv2
import numpy as np
import pytest

from towerwatch.capture.pair import PairGrabber
from towerwatch.capture.rtsp_reader import StreamState
from towerwatch.capture.snapshot_reader import SnapshotReader
from towerwatch.devices.base import DeviceInfo, Preset, PTZPosition, PTZStatus
from towerwatch.devices.errors import DeviceTimeout


class FakeStillCamera:
    """A camera whose stills carry a counter in their brightness; can be made to fail."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.calls = 0
        self.fail = False

    def snapshot_jpeg(self) -> bytes:
        self.calls += 1
        if self.fail:
            raise DeviceTimeout(self.name, "picture request timed out")
        img = np.full((60, 80, 3), (self.calls * 10) % 250, np.uint8)
        return bytes(cv2.imencode(".jpg", img)[1].tobytes())

    # the rest of PTZCamera, unused here
    def device_info(self) -> DeviceInfo:
        return DeviceInfo("x", "y", "z", "s")

    def clock_utc(self) -> datetime:
        return datetime.now(UTC)

    def presets(self) -> list[Preset]:
        return []

    def goto_preset(self, preset_id: str) -> None:
        del preset_id

    def absolute_move(self, position: PTZPosition) -> None:
        del position

    def status(self) -> PTZStatus:
        return PTZStatus(PTZPosition(0.0, 0.0))

    def stream_uri(self) -> str:
        return ""


@pytest.fixture
def readers() -> Iterator[tuple[FakeStillCamera, SnapshotReader, SnapshotReader]]:
    cam_l, cam_r = FakeStillCamera("left"), FakeStillCamera("right")
    left = SnapshotReader("left", cam_l, period_s=0.02).start()
    right = SnapshotReader("right", cam_r, period_s=0.02).start()
    yield cam_l, left, right
    left.stop()
    right.stop()


def test_stills_are_decoded_and_numbered(readers: tuple) -> None:
    _, left, _ = readers
    first = left.wait_frame(timeout_s=2)
    assert first is not None and first.image.shape == (60, 80, 3)
    second = left.wait_frame(after_seq=first.seq, timeout_s=2)
    assert second is not None and second.seq > first.seq and second.t_mono > first.t_mono
    assert left.health().state is StreamState.STREAMING


def test_the_pair_grabber_takes_snapshot_readers(readers: tuple) -> None:
    _, left, right = readers
    pair = PairGrabber(left, right, max_skew_s=0.2, timeout_s=3).grab_pair(time.monotonic())
    assert pair.skew_s <= 0.2
    assert pair.left.camera == "left" and pair.right.camera == "right"


def test_a_failing_camera_reports_down_with_the_error(readers: tuple) -> None:
    cam_l, left, _ = readers
    cam_l.fail = True
    deadline = time.monotonic() + 3
    while left.health().state is not StreamState.DOWN and time.monotonic() < deadline:
        time.sleep(0.02)
    health = left.health()
    assert health.state is StreamState.DOWN and "timed out" in (health.last_error or "")
    cam_l.fail = False
    last = left.latest()
    assert left.wait_frame(after_seq=last.seq if last else 0, timeout_s=6) is not None
    assert left.health().state is StreamState.STREAMING
