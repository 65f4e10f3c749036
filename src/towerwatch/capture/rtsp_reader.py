"""One camera's RTSP reader: a thread that keeps the latest decoded frame, reconnects, watches.

OpenCV's FFmpeg backend does the RTSP (over TCP), RTP and decoding; open and read timeouts bound
every blocking call. The reader thread publishes only live frames: right after an open FFmpeg
hands out frames it buffered while probing, and their arrival time says nothing about when they
were captured, so a frame is published only once its lag behind the stream clock (arrival time
minus `CAP_PROP_POS_MSEC`) stops shrinking. `Frame.t_mono` is the arrival time of a live frame:
capture time plus a transport and decode latency that is about equal for both cameras; a frame
held up on the way (a busy encoder or link) also carries `delay_s`, its lag beyond the quickest
of the last LAG_WINDOW_FRAMES, so that it counts as old as it is.

Frames are decoded into a small `FramePool` of reused arrays: a published frame's array is
written again only once nobody holds it, so a consumer may keep a frame as long as it likes.

A watchdog thread derives the state (connecting, streaming, stalled, frozen, down) from the
timestamps and logs every change. A stalled stream is ended by FFmpeg's read timeout and
reopened with exponential backoff; a frozen one is reported (the pair grabber refuses it).
"""

from __future__ import annotations

import logging
import os
import random
import socket
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from urllib.parse import quote, unquote, urlsplit, urlunsplit

import cv2
import numpy as np

from towerwatch.capture.frame_pool import FramePool

logger = logging.getLogger(__name__)

FFMPEG_OPTIONS_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"
# rtsp_transport: RTP interleaved on the RTSP connection (no UDP ports, no loss on loopback).
# fpsprobesize: do not read 20 frames at open to guess the frame rate (2 s at 10 fps).
FFMPEG_DEFAULTS = {"rtsp_transport": "tcp", "fpsprobesize": "0"}
# Live frames whose lag (arrival minus stream clock) gives the quickest recent delivery: 5 s
# at 10 fps, short against any clock drift between camera and host.
LAG_WINDOW_FRAMES = 50
# Decode targets per reader: its latest frame, the cycle's pair, one in decoding, one spare.
POOL_FRAMES = 4
_ENV_LOCK = threading.Lock()


class StreamState(StrEnum):
    """Health of one reader, as the watchdog sees it."""

    CONNECTING = "connecting"  # opening, no failure yet
    STREAMING = "streaming"  # fresh, changing frames
    STALLED = "stalled"  # no new frame for stall_after_s
    FROZEN = "frozen"  # frames come but the picture has not changed for frozen_after_s
    DOWN = "down"  # the last open attempt failed; retrying with backoff


@dataclass(frozen=True, repr=False, eq=False)
class Frame:
    """A decoded BGR frame with its arrival times (monotonic and UTC) and per-reader number."""

    image: np.ndarray
    t_mono: float
    t_utc: datetime
    seq: int
    camera: str = ""
    repeated: bool = False  # same picture as the frame before (cheap checksum)
    # How much later than the stream's quickest recent frames it arrived, by the stream clock:
    # the frame was captured about t_mono - delay_s (a frame held up in an encoder or a busy
    # link keeps its capture time; the pair grabber judges `after_mono` by it).
    delay_s: float = 0.0

    def __repr__(self) -> str:
        shape = "x".join(str(n) for n in self.image.shape)
        return f"Frame(camera={self.camera!r}, seq={self.seq}, t_mono={self.t_mono:.3f}, {shape})"


@dataclass(frozen=True)
class ReaderHealth:
    """Snapshot of a reader's health for status pages and fault reports."""

    camera: str
    state: StreamState
    last_error: str | None
    reconnects: int  # successful re-opens after a lost or failed stream
    open_failures: int
    frames: int  # live frames published
    last_frame_age_s: float | None


def wait_newer(
    cond: threading.Condition,
    latest: Callable[[], Frame | None],
    after_seq: int,
    timeout_s: float,
    stop: threading.Event | None = None,
) -> Frame | None:
    """Wait on `cond` until `latest()` has seq > after_seq; None on timeout or stop."""
    deadline = time.monotonic() + timeout_s
    with cond:
        while (frame := latest()) is None or frame.seq <= after_seq:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or (stop is not None and stop.is_set()):
                return None
            cond.wait(remaining)
        return frame


def mask_url(url: str) -> str:
    """The URL with any password replaced by `***` (for logs, errors and reprs).

    >>> mask_url("rtsp://admin:s%40cret@10.0.0.5:554/Streaming/Channels/101")
    'rtsp://admin:***@10.0.0.5:554/Streaming/Channels/101'
    """
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.netloc.rpartition("@")[2]
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


def ensure_ffmpeg_capture_options(defaults: dict[str, str] | None = None) -> str:
    """Add our FFmpeg options to OPENCV_FFMPEG_CAPTURE_OPTIONS, keeping every key already set."""
    wanted = FFMPEG_DEFAULTS if defaults is None else defaults
    with _ENV_LOCK:
        current = os.environ.get(FFMPEG_OPTIONS_ENV, "")
        items = [item for item in current.split("|") if item]
        keys = {item.split(";", 1)[0] for item in items}
        items += [f"{k};{v}" for k, v in wanted.items() if k not in keys]
        value = "|".join(items)
        if value != current:
            os.environ[FFMPEG_OPTIONS_ENV] = value
        return value


def _with_credentials(url: str, username: str | None, password: str | None) -> str:
    if username is None:
        return url
    parts = urlsplit(url)
    host = parts.netloc.rpartition("@")[2]
    userinfo = quote(username, safe="")
    if password is not None:
        userinfo += ":" + quote(password, safe="")
    return urlunsplit(parts._replace(netloc=f"{userinfo}@{host}"))


def picture_checksum(image: np.ndarray, stride_px: int = 8) -> int:
    """CRC-32 of a strided pixel sample: equal for identical pictures, cheap at 1080p."""
    return zlib.crc32(np.ascontiguousarray(image[::stride_px, ::stride_px]).data)


class RtspReader:
    """Reads one camera's RTSP stream in a background thread and keeps the latest live frame."""

    def __init__(
        self,
        name: str,
        url: str,
        *,
        username: str | None = None,
        password: str | None = None,
        open_timeout_s: float = 5.0,
        read_timeout_s: float = 5.0,
        stall_after_s: float = 3.0,
        frozen_after_s: float = 10.0,
        backoff_min_s: float = 0.5,
        backoff_max_s: float = 5.0,
        watchdog_period_s: float = 0.2,
        burst_tolerance_s: float = 0.02,
    ) -> None:
        if not 0 < backoff_min_s <= backoff_max_s:
            raise ValueError("need 0 < backoff_min_s <= backoff_max_s")
        parts = urlsplit(url)
        if parts.password is not None and password is None:
            password = unquote(parts.password)
        if parts.username is not None and username is None:
            username = unquote(parts.username)
        bare = urlunsplit(parts._replace(netloc=parts.netloc.rpartition("@")[2]))
        self.name = name
        self.url = bare  # without credentials
        self._url_with_credentials = _with_credentials(bare, username, password)
        self._secrets = [s for s in (password, quote(password or "", safe="")) if s]
        self.open_timeout_s = open_timeout_s
        self.read_timeout_s = read_timeout_s
        self.stall_after_s = stall_after_s
        self.frozen_after_s = frozen_after_s
        self.backoff_min_s = backoff_min_s
        self.backoff_max_s = backoff_max_s
        self.watchdog_period_s = watchdog_period_s
        self.burst_tolerance_s = burst_tolerance_s
        self._rng = random.Random()
        self.pool = FramePool(POOL_FRAMES)
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._latest: Frame | None = None
        self._seq = 0
        self._link = StreamState.CONNECTING  # CONNECTING, STREAMING (open) or DOWN
        self._progress_mono = time.monotonic()  # last frame or last successful open
        self._change_mono: float | None = None  # last time the picture changed
        self._link_has_frame = False  # a live frame came on the current connection
        self._checksum: int | None = None
        self._last_error: str | None = None
        self._reconnects = 0
        self._open_failures = 0
        self._state = StreamState.CONNECTING

    def __repr__(self) -> str:
        return f"RtspReader(name={self.name!r}, url={self.url!r}, state={self.state.value!r})"

    # --- public API --------------------------------------------------------------------

    def start(self) -> RtspReader:
        """Start the reader and watchdog threads (returns at once; state starts `connecting`)."""
        if self._threads:
            raise RuntimeError(f"{self.name}: reader already started")
        ensure_ffmpeg_capture_options()
        self._stop.clear()
        self._reset_counters()
        for target, what in ((self._run, "reader"), (self._watch, "watchdog")):
            t = threading.Thread(target=target, name=f"rtsp-{what}-{self.name}", daemon=True)
            t.start()
            self._threads.append(t)
        logger.info("%s: reading %s", self.name, mask_url(self._url_with_credentials))
        return self

    def stop(self) -> None:
        """Stop the threads; waits at most one open or read timeout for the reader thread."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        deadline = time.monotonic() + max(self.open_timeout_s, self.read_timeout_s) + 1.0
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                logger.warning("%s: thread %s did not stop in time", self.name, t.name)
        self._threads.clear()

    def __enter__(self) -> RtspReader:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def latest(self) -> Frame | None:
        """The latest live frame (None before the first)."""
        with self._cond:
            return self._latest

    def wait_frame(self, after_seq: int = 0, timeout_s: float = 1.0) -> Frame | None:
        """Wait for a frame with seq > after_seq; None on timeout or stop."""
        return wait_newer(self._cond, lambda: self._latest, after_seq, timeout_s, self._stop)

    @property
    def state(self) -> StreamState:
        """Current state, evaluated now."""
        with self._cond:
            return self._evaluate(time.monotonic())

    def health(self) -> ReaderHealth:
        """State, last error, reconnect and frame counts, age of the latest frame."""
        now = time.monotonic()
        with self._cond:
            age = None if self._latest is None else now - self._latest.t_mono
            return ReaderHealth(
                self.name,
                self._evaluate(now),
                self._last_error,
                self._reconnects,
                self._open_failures,
                self._seq,
                age,
            )

    def wait_state(self, states: set[StreamState], timeout_s: float) -> bool:
        """Poll until the state is one of `states`; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while self.state not in states:
            if time.monotonic() >= deadline:
                return False
            time.sleep(min(0.05, self.watchdog_period_s))
        return True

    # --- state -------------------------------------------------------------------------

    def _evaluate(self, now: float) -> StreamState:
        """The state from the timestamps (caller holds the lock)."""
        if self._link is StreamState.DOWN:
            return StreamState.DOWN
        if now - self._progress_mono >= self.stall_after_s:
            return StreamState.STALLED
        if self._link is StreamState.CONNECTING or not self._link_has_frame:
            return StreamState.CONNECTING
        if self._change_mono is not None and now - self._change_mono >= self.frozen_after_s:
            return StreamState.FROZEN
        return StreamState.STREAMING

    def _watch(self) -> None:
        while not self._stop.wait(self.watchdog_period_s):
            with self._cond:
                state = self._evaluate(time.monotonic())
                previous, self._state = self._state, state
                error = self._last_error
            if state is previous:
                continue
            if state in (StreamState.STREAMING, StreamState.CONNECTING):
                logger.info("%s: stream %s (was %s)", self.name, state.value, previous.value)
            else:
                logger.warning(
                    "%s: stream %s (was %s; last error: %s)",
                    self.name,
                    state.value,
                    previous.value,
                    error,
                )

    def _scrub(self, text: str) -> str:
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return text

    def _fail(self, message: str, link: StreamState) -> None:
        with self._cond:
            self._last_error = self._scrub(message)
            self._link = link

    # --- the reader thread -------------------------------------------------------------

    def _backoff_s(self, failures: int) -> float:
        delay = min(self.backoff_max_s, self.backoff_min_s * 2.0 ** max(0, failures - 1))
        return max(self.backoff_min_s, delay * self._rng.uniform(0.75, 1.0))

    def _open(self) -> cv2.VideoCapture | None:
        params = [
            cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
            int(self.open_timeout_s * 1000),
            cv2.CAP_PROP_READ_TIMEOUT_MSEC,
            int(self.read_timeout_s * 1000),
        ]
        try:
            cap = cv2.VideoCapture(self._url_with_credentials, cv2.CAP_FFMPEG, params)
        except cv2.error as e:
            self._fail(f"OpenCV could not open the stream: {e}", StreamState.DOWN)
            return None
        if cap.isOpened():
            return cap
        cap.release()
        self._fail(self._diagnose(), StreamState.DOWN)
        return None

    def _diagnose(self) -> str:
        """Why an open failed, as far as a plain TCP connect can tell (FFmpeg does not say)."""
        parts = urlsplit(self.url)
        host, port = parts.hostname or "", parts.port or 554
        try:
            with socket.create_connection((host, port), timeout=min(2.0, self.open_timeout_s)):
                pass
        except OSError as e:
            return f"cannot connect to {host}:{port}: {e.strerror or e}"
        return (
            f"{host}:{port} accepts connections but the RTSP open failed (unauthorized, "
            f"not found, refused or no frame within {self.open_timeout_s:g} s)"
        )

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # a bug: record it in the health, log it, let it surface
            self._fail(f"reader thread crashed: {type(e).__name__}: {e}", StreamState.DOWN)
            logger.exception("%s: reader thread crashed", self.name)
            raise

    def _loop(self) -> None:
        failures = 0
        ever_streamed = False
        last_link_empty = False  # the previous connection opened but delivered no frame
        while not self._stop.is_set():
            with self._cond:
                if self._link is not StreamState.DOWN:
                    self._link = StreamState.CONNECTING
            cap = self._open()
            if cap is None:
                failures += 1
                with self._cond:
                    self._open_failures += 1
                delay = self._backoff_s(failures)
                log = logger.warning if failures == 1 else logger.debug
                log("%s: %s; retry %d in %.1f s", self.name, self._last_error, failures, delay)
                self._stop.wait(delay)
                continue
            with self._cond:
                self._link = StreamState.STREAMING
                self._link_has_frame = False
                if not last_link_empty:  # a silent server stays stalled across reopens
                    self._progress_mono = time.monotonic()
                if ever_streamed or failures:
                    self._reconnects += 1
            if ever_streamed or failures:
                logger.info("%s: reconnected (attempt %d)", self.name, failures + 1)
            try:
                got_frames = self._stream(cap)
            finally:
                cap.release()
            ever_streamed = ever_streamed or got_frames
            last_link_empty = not got_frames
            failures = 0 if got_frames else failures + 1
            if not self._stop.is_set() and not got_frames:
                self._stop.wait(self._backoff_s(failures))

    def _stream(self, cap: cv2.VideoCapture) -> bool:
        """Read until the stream fails or stop; True if any live frame was published."""
        prev_lag_s: float | None = None
        recent_lags_s: deque[float] = deque(maxlen=LAG_WINDOW_FRAMES)
        published = False
        image: np.ndarray | None = None
        while not self._stop.is_set():
            image = None  # the last frame's buffer: free again once no Frame holds it
            target = self.pool.free()
            ok, image = cap.read(target) if target is not None else cap.read()
            t_mono = time.monotonic()
            t_utc = datetime.now(UTC)
            if not ok or image is None:
                if not self._stop.is_set():
                    self._fail(
                        f"stream ended or no frame within {self.read_timeout_s:g} s",
                        StreamState.CONNECTING,
                    )
                    logger.warning("%s: %s; reconnecting", self.name, self._last_error)
                return published
            self.pool.decoded(image, target)
            target = None
            lag_s = t_mono - cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            live = prev_lag_s is not None and lag_s > prev_lag_s - self.burst_tolerance_s
            prev_lag_s = lag_s
            if not live:
                continue  # buffered during the open: its arrival time is not its capture time
            recent_lags_s.append(lag_s)
            delay_s = lag_s - min(recent_lags_s)
            checksum = picture_checksum(image)
            with self._cond:
                repeated = checksum == self._checksum
                if not repeated or self._change_mono is None:
                    self._checksum = checksum
                    self._change_mono = t_mono
                self._link_has_frame = True
                self._seq += 1
                self._progress_mono = t_mono
                self._latest = Frame(image, t_mono, t_utc, self._seq, self.name, repeated, delay_s)
                self._cond.notify_all()
            published = True
        return published
