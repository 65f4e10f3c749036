"""A frame held up on its way is as old as its capture, not its arrival (issue 6).

In the soak, after a preset drift ended, a frame the simulator had taken just before its head
turned back reached the daemon after the presets had settled, and the cycle measured the
drifted view (camera_moved, 1.107 deg: the drift's 1.11). The reader now gives each live frame
its delay behind the stream's quickest recent frames (by the stream clock), and the pair
grabber pairs only frames captured after `after_mono`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from rtsp_helpers import CounterSource, decode_counter

from towerwatch.capture.pair import PairGrabber
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.sim.rtsp_server import RtspServer

Serve = Callable[..., RtspServer]
Read = Callable[..., RtspReader]
HOLD_S = 0.8  # one frame's encoding held up this long (under the readers' 1.5 s read timeout)


class _HeldOnce(CounterSource):
    """A counter source whose frame number `held` takes HOLD_S to draw (a busy encoder)."""

    held = -1

    def __call__(self) -> np.ndarray:
        image = super().__call__()
        if self.count == self.held:
            time.sleep(HOLD_S)
        return image


def test_a_frame_captured_before_the_settle_but_arriving_after_it_is_not_paired(
    serve: Serve, read: Read
) -> None:
    source = _HeldOnce(640, 360, seed=1)
    left_srv = serve(source, name="left")
    right_srv = serve(CounterSource(640, 360, seed=2), name="right")
    left, right = read("left", left_srv.url), read("right", right_srv.url)
    assert left.wait_state({StreamState.STREAMING}, 10)
    assert right.wait_state({StreamState.STREAMING}, 10)
    held = source.held = source.count + 10  # a second ahead, after the reader's warm-up
    deadline = time.monotonic() + 5.0
    while held not in source.rendered_mono:
        assert time.monotonic() < deadline, "the held frame was never drawn"
        time.sleep(0.01)
    # Settled after the held frame was captured, long before it arrives.
    settled = source.rendered_mono[held] + 0.3
    pair = PairGrabber(left, right, max_skew_s=0.1, timeout_s=3.0).grab_pair(settled)
    assert decode_counter(pair.left.image) > held
    late = left.latest()
    assert late is not None and late.t_mono - late.delay_s >= settled
