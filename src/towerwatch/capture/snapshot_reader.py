"""Fallback capture: poll a camera's still-image endpoint (ISAPI picture) instead of RTSP.

It offers the same `FrameReader` calls as the RTSP reader, so the pair grabber takes either.
Stills are slower (one HTTP round trip each) and their capture time is the answer's arrival,
so the grabber's skew limit still decides whether a pair is usable.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import UTC, datetime

import cv2
import numpy as np

from towerwatch.capture.rtsp_reader import Frame, ReaderHealth, StreamState, wait_newer
from towerwatch.devices.base import PTZCamera
from towerwatch.devices.errors import DeviceError

logger = logging.getLogger(__name__)


class SnapshotReader:
    """Polls `camera.snapshot_jpeg()` every `period_s` on a background thread."""

    def __init__(
        self, name: str, camera: PTZCamera, period_s: float = 0.5, backoff_max_s: float = 5.0
    ) -> None:
        self.name = name
        self._camera = camera
        self._period_s = period_s
        self._backoff_max_s = backoff_max_s
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._seq = 0
        self._errors = 0
        self._last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> SnapshotReader:
        """Start polling."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"snapshot-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop polling and wait for the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def _run(self) -> None:
        delay = self._period_s
        while not self._stop.is_set():
            try:
                jpeg = self._camera.snapshot_jpeg()
                image = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)
                if image is None:
                    raise ValueError("the snapshot is not a decodable JPEG")
            except (DeviceError, ValueError) as exc:
                self._errors += 1
                self._last_error = str(exc)
                logger.warning("%s: snapshot failed: %s", self.name, exc)
                delay = min(self._backoff_max_s, max(delay * 2, self._period_s))
            else:
                with self._cond:
                    self._seq += 1
                    self._latest = Frame(
                        image, time.monotonic(), datetime.now(UTC), self._seq, camera=self.name
                    )
                    self._last_error = None
                    self._cond.notify_all()
                delay = self._period_s
            self._stop.wait(delay)

    def latest(self) -> Frame | None:
        """The latest still."""
        with self._cond:
            return self._latest

    def wait_frame(self, after_seq: int = 0, timeout_s: float = 1.0) -> Frame | None:
        """Wait for a still newer than after_seq; None on timeout or stop."""
        return wait_newer(self._cond, lambda: self._latest, after_seq, timeout_s, self._stop)

    def health(self) -> ReaderHealth:
        """State and last error, in the RTSP reader's terms."""
        with self._cond:
            latest = self._latest
            age = None if latest is None else time.monotonic() - latest.t_mono
            if self._last_error is not None:
                state = StreamState.DOWN
            elif latest is None:
                state = StreamState.CONNECTING
            elif age is not None and age > 3 * self._period_s + 5.0:
                state = StreamState.STALLED
            else:
                state = StreamState.STREAMING
            return ReaderHealth(self.name, state, self._last_error, 0, self._errors, self._seq, age)
