"""Pair grabber: skew limit, frames only after the settle time, typed errors naming the camera."""

from __future__ import annotations

import statistics
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np
import pytest
from rtsp_helpers import CounterSource

from towerwatch.capture.errors import (
    CaptureError,
    SkewTooLarge,
    StreamDown,
    StreamFrozen,
    StreamStalled,
)
from towerwatch.capture.pair import PairGrabber
from towerwatch.capture.rtsp_reader import Frame, ReaderHealth, RtspReader, StreamState
from towerwatch.sim.rtsp_server import RtspServer

IMAGE = np.zeros((8, 8, 3), np.uint8)


class FakeReader:
    """A reader whose latest frame and state the test sets."""

    def __init__(self, name: str, state: StreamState = StreamState.STREAMING) -> None:
        self.name = name
        self.state = state
        self.frame: Frame | None = None
        self.error: str | None = None
        self._seq = 0

    def put(self, t_mono: float, repeated: bool = False) -> Frame:
        self._seq += 1
        self.frame = Frame(IMAGE, t_mono, datetime.now(UTC), self._seq, self.name, repeated)
        return self.frame

    def latest(self) -> Frame | None:
        return self.frame

    def wait_frame(self, after_seq: int = 0, timeout_s: float = 1.0) -> Frame | None:
        time.sleep(min(timeout_s, 0.01))
        return self.frame if self.frame and self.frame.seq > after_seq else None

    def health(self) -> ReaderHealth:
        age = None if self.frame is None else time.monotonic() - self.frame.t_mono
        return ReaderHealth(self.name, self.state, self.error, 0, 0, self._seq, age)


def _pair() -> tuple[FakeReader, FakeReader, PairGrabber]:
    left, right = FakeReader("left"), FakeReader("right")
    return left, right, PairGrabber(left, right, max_skew_s=0.040, timeout_s=0.3)


def test_pair_within_skew_is_returned_with_its_skew() -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now + 0.010)
    right.put(now + 0.035)
    pair = grabber.grab_pair(after_mono=now)
    assert pair.left is left.frame and pair.right is right.frame
    assert pair.skew_s == pytest.approx(0.025)


def test_frames_before_the_settle_time_are_never_used() -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now - 0.001)
    right.put(now + 0.001)
    with pytest.raises(StreamStalled) as err:
        grabber.grab_pair(after_mono=now)
    assert err.value.camera == "left"


def test_grabber_waits_for_the_lagging_camera() -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now)
    right.put(now + 0.100)  # too far apart: only a newer left frame can help
    timer = threading.Timer(0.05, lambda: left.put(now + 0.110))
    timer.start()
    pair = grabber.grab_pair(after_mono=now, timeout_s=2.0)
    timer.join()
    assert pair.left.seq == 2 and pair.skew_s == pytest.approx(0.010)


def test_skew_too_large_names_the_lagging_camera_and_the_best_skew() -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now + 0.100)
    right.put(now + 0.030)
    with pytest.raises(SkewTooLarge) as err:
        grabber.grab_pair(after_mono=now)
    assert err.value.camera == "right"
    assert err.value.skew_s == pytest.approx(0.070) and err.value.max_skew_s == 0.040
    assert "left" in str(err.value)


@pytest.mark.parametrize(
    ("state", "age_s", "repeated", "error"),
    [
        (StreamState.DOWN, 1.0, False, StreamDown),
        (StreamState.CONNECTING, None, False, StreamDown),
        (StreamState.STALLED, 1.0, False, StreamStalled),
        (StreamState.FROZEN, -0.01, False, StreamFrozen),
        (StreamState.STREAMING, -0.01, True, StreamFrozen),
    ],
)
def test_unusable_camera_gives_its_typed_error(
    state: StreamState, age_s: float | None, repeated: bool, error: type[CaptureError]
) -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now + 0.01)
    if age_s is not None:  # older than the settle time, or (negative) a fresh frame
        right.put(now - age_s, repeated=repeated)
    right.state = state
    right.error = "cannot connect to 10.0.0.5:554: Connection refused"
    with pytest.raises(error) as err:
        grabber.grab_pair(after_mono=now)
    assert err.value.camera == "right" and type(err.value) is error
    if error is StreamDown:
        assert "Connection refused" in str(err.value)


def test_a_fresh_frame_stays_usable_when_the_link_drops_afterwards() -> None:
    left, right, grabber = _pair()
    now = time.monotonic()
    left.put(now + 0.01)
    right.put(now + 0.02)
    right.state = StreamState.DOWN
    assert grabber.grab_pair(after_mono=now).skew_s == pytest.approx(0.01)


Serve = Callable[..., RtspServer]
Read = Callable[..., RtspReader]


@pytest.mark.slow
def test_pair_skew_on_loopback_full_hd_10_fps(serve: Serve, read: Read) -> None:
    left_srv = serve(CounterSource(1920, 1080, seed=1), name="left")
    right_srv = serve(CounterSource(1920, 1080, seed=2), name="right")
    left, right = read("left", left_srv.url), read("right", right_srv.url)
    assert left.wait_state({StreamState.STREAMING}, 10)
    assert right.wait_state({StreamState.STREAMING}, 10)
    grabber = PairGrabber(left, right, max_skew_s=0.040, timeout_s=2.0)
    skews_s, seqs = [], []
    for _ in range(100):
        settled = time.monotonic()
        pair = grabber.grab_pair(after_mono=settled)
        assert pair.left.t_mono >= settled and pair.right.t_mono >= settled
        assert pair.skew_s == pytest.approx(abs(pair.left.t_mono - pair.right.t_mono))
        skews_s.append(pair.skew_s)
        seqs.append(pair.left.seq)
    assert max(skews_s) <= 0.040
    assert seqs == sorted(set(seqs))  # every grab got a fresh frame


def test_cameras_out_of_phase_give_skew_too_large(serve: Serve, read: Read) -> None:
    left_srv = serve(name="left", fps=10.0, phase_s=0.0)
    right_srv = serve(name="right", fps=10.0, phase_s=0.050)  # half a frame apart
    left, right = read("left", left_srv.url), read("right", right_srv.url)
    assert left.wait_state({StreamState.STREAMING}, 10)
    assert right.wait_state({StreamState.STREAMING}, 10)
    # Half a frame apart on the wire; arrival stamps jitter on a loaded machine, so the
    # skew is judged by its median over a few pairs, not by one.
    loose = PairGrabber(left, right, max_skew_s=1.0, timeout_s=2.0)
    skews = [loose.grab_pair().skew_s for _ in range(5)]
    assert 0.030 < statistics.median(skews) < 0.070, skews
    # With a 10 ms limit: refused with the skew it saw, or (jitter lined two frames up)
    # a pair within the limit; never a pair beyond it.
    try:
        pair = PairGrabber(left, right, max_skew_s=0.010, timeout_s=1.0).grab_pair()
    except SkewTooLarge as err:
        assert err.skew_s > 0.010 and err.max_skew_s == 0.010
    else:
        assert pair.skew_s <= 0.010
