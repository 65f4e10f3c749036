"""Synchronized left/right pairs from two frame readers, within a skew limit, after a given time.

The grabber looks only at each reader's latest frame and waits on the camera whose frame is
older: a newer frame from that camera is the only thing that can shrink the skew. Frames
captured before `after_mono` (the moment both PTZs settled; arrival time less the frame's
`delay_s`, so a frame held up on its way counts as old as it is), repeat the previous picture,
or come from a reader the watchdog calls frozen are never paired.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

from towerwatch.capture.errors import (
    CaptureError,
    SkewTooLarge,
    StreamDown,
    StreamFrozen,
    StreamStalled,
)
from towerwatch.capture.rtsp_reader import Frame, ReaderHealth, StreamState

DEFAULT_MAX_SKEW_S = 0.040
_WAIT_SLICE_S = 0.1


class FrameReader(Protocol):
    """What the grabber needs of a reader (RtspReader, or a snapshot or test fake)."""

    name: str

    def latest(self) -> Frame | None:
        """The latest live frame."""
        ...

    def wait_frame(self, after_seq: int = 0, timeout_s: float = 1.0) -> Frame | None:
        """Wait for a frame newer than after_seq."""
        ...

    def health(self) -> ReaderHealth:
        """State and last error."""
        ...


@dataclass(frozen=True)
class FramePair:
    """A left/right pair and the difference of their capture times."""

    left: Frame
    right: Frame
    skew_s: float

    @property
    def t_mono(self) -> float:
        """Mean monotonic time of the two frames."""
        return 0.5 * (self.left.t_mono + self.right.t_mono)


class PairGrabber:
    """Grabs synchronized pairs from a left and a right reader."""

    def __init__(
        self,
        left: FrameReader,
        right: FrameReader,
        *,
        max_skew_s: float = DEFAULT_MAX_SKEW_S,
        timeout_s: float = 3.0,
    ) -> None:
        self.left = left
        self.right = right
        self.max_skew_s = max_skew_s
        self.timeout_s = timeout_s

    def grab_pair(
        self,
        after_mono: float | None = None,
        *,
        max_skew_s: float | None = None,
        timeout_s: float | None = None,
    ) -> FramePair:
        """A pair of frames captured after `after_mono` (default: now) within `max_skew_s`."""
        max_skew_s = self.max_skew_s if max_skew_s is None else max_skew_s
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        after = time.monotonic() if after_mono is None else after_mono
        deadline = time.monotonic() + timeout_s
        best_skew_s = math.inf
        lagging = self.left
        while True:
            l_frame = self._fresh(self.left, after)
            r_frame = self._fresh(self.right, after)
            if l_frame is not None and r_frame is not None:
                skew_s = abs(l_frame.t_mono - r_frame.t_mono)
                if skew_s <= max_skew_s:
                    return FramePair(l_frame, r_frame, skew_s)
                best_skew_s = min(best_skew_s, skew_s)
                lagging = self.left if l_frame.t_mono < r_frame.t_mono else self.right
            else:
                lagging = self.left if l_frame is None else self.right
            remaining_s = deadline - time.monotonic()
            if remaining_s <= 0:
                fresh = (l_frame is not None, r_frame is not None)
                raise self._failure(fresh, after, best_skew_s, max_skew_s, lagging, timeout_s)
            current = lagging.latest()
            lagging.wait_frame(current.seq if current else 0, min(remaining_s, _WAIT_SLICE_S))

    @staticmethod
    def _fresh(reader: FrameReader, after_mono: float) -> Frame | None:
        """The reader's latest frame if it may be paired, else None."""
        frame = reader.latest()
        if frame is None or frame.t_mono - frame.delay_s < after_mono or frame.repeated:
            return None
        return None if reader.health().state is StreamState.FROZEN else frame

    def _failure(
        self,
        fresh: tuple[bool, bool],
        after_mono: float,
        best_skew_s: float,
        max_skew_s: float,
        lagging: FrameReader,
        timeout_s: float,
    ) -> CaptureError:
        for reader, ok in zip((self.left, self.right), fresh, strict=True):
            if ok:
                continue
            h = reader.health()
            waited = f"within {timeout_s:g} s"
            if h.state in (StreamState.DOWN, StreamState.CONNECTING):
                return StreamDown(reader.name, f"stream {h.state.value} {waited} ({h.last_error})")
            latest = reader.latest()
            if h.state is StreamState.FROZEN or (
                latest is not None and latest.t_mono >= after_mono and latest.repeated
            ):
                return StreamFrozen(reader.name, f"picture unchanged, no fresh frame {waited}")
            age = "never" if h.last_frame_age_s is None else f"{h.last_frame_age_s:.1f} s ago"
            return StreamStalled(reader.name, f"no fresh frame {waited} (last frame {age})")
        other = self.right if lagging is self.left else self.left
        return SkewTooLarge(
            lagging.name,
            f"no pair with {other.name} within {max_skew_s * 1000:.0f} ms in {timeout_s:g} s "
            f"(best {best_skew_s * 1000:.0f} ms)",
            best_skew_s,
            max_skew_s,
        )


def grab_pair(
    left: FrameReader,
    right: FrameReader,
    after_mono: float | None = None,
    *,
    max_skew_s: float = DEFAULT_MAX_SKEW_S,
    timeout_s: float = 3.0,
) -> FramePair:
    """One pair from two readers (see `PairGrabber.grab_pair`)."""
    return PairGrabber(left, right).grab_pair(
        after_mono, max_skew_s=max_skew_s, timeout_s=timeout_s
    )
