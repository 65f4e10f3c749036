"""A frozen picture ends (issue 6): the first changed picture is paired again, at once.

The reader's frozen state is derived from the time of the last change of the picture, and the
pair grabber refuses repeated pictures; neither waits out a timer once the picture changes,
even after the reader called the stream frozen (frozen_after_s, 0.8 s in these tests).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest
from rtsp_helpers import CounterSource

from towerwatch.capture.errors import StreamFrozen
from towerwatch.capture.pair import PairGrabber
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.sim.faults import Faults
from towerwatch.sim.rtsp_server import RtspServer

Serve = Callable[..., RtspServer]
Read = Callable[..., RtspReader]


def test_the_first_changed_picture_after_a_freeze_is_paired(serve: Serve, read: Read) -> None:
    faults = Faults()
    left_srv = serve(CounterSource(640, 360, seed=1), name="left", faults=faults)
    right_srv = serve(CounterSource(640, 360, seed=2), name="right")
    left, right = read("left", left_srv.url), read("right", right_srv.url)
    assert left.wait_state({StreamState.STREAMING}, 10)
    assert right.wait_state({StreamState.STREAMING}, 10)
    grabber = PairGrabber(left, right, max_skew_s=0.1, timeout_s=2.0)
    faults.frozen_frame = True
    assert left.wait_state({StreamState.FROZEN}, 5)
    with pytest.raises(StreamFrozen):
        grabber.grab_pair(timeout_s=0.5)
    faults.frozen_frame = False
    off = time.monotonic()
    pair = grabber.grab_pair(off)
    # A frame or two still on their way, then the next changed picture: well under a second.
    assert pair.left.t_mono - off < 1.0
    assert not pair.left.repeated and left.state is StreamState.STREAMING
