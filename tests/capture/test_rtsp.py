"""RTSP reader against the simulated camera's server on loopback: OpenCV/FFmpeg on the wire."""

from __future__ import annotations

import json
import logging
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from rtsp_helpers import CounterSource, decode_counter, psnr_db

from towerwatch.capture.errors import StreamDown, StreamStalled
from towerwatch.capture.pair import grab_pair
from towerwatch.capture.rtsp_reader import (
    FFMPEG_OPTIONS_ENV,
    RtspReader,
    StreamState,
    ensure_ffmpeg_capture_options,
    mask_url,
)
from towerwatch.sim.faults import Faults
from towerwatch.sim.rtsp_server import RtspServer

Serve = Callable[..., RtspServer]
Read = Callable[..., RtspReader]
USER, PASSWORD = "admin", "Tw0:w@tch/%x"


def _frames(reader: RtspReader, n: int, timeout_s: float = 5.0) -> list:
    frames, seq = [], 0
    for _ in range(n):
        f = reader.wait_frame(seq, timeout_s)
        assert f is not None, f"{reader.name}: no frame within {timeout_s} s ({reader.health()})"
        frames.append(f)
        seq = f.seq
    return frames


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_opencv_reads_full_hd_frames_with_the_content_sent(serve: Serve, read: Read) -> None:
    source = CounterSource(1920, 1080)
    server = serve(source)
    reader = read("left", server.url)
    frames = _frames(reader, 5)
    counters = [decode_counter(f.image) for f in frames]
    assert counters == sorted(counters) and len(set(counters)) == 5
    for f, n in zip(frames, counters, strict=True):
        assert f.image.shape == (1080, 1920, 3) and f.image.dtype.name == "uint8"
        assert psnr_db(f.image, source.sent[n]) > 30.0  # the picture sent, through JPEG
        assert f.t_utc.tzinfo is not None and not f.repeated
    assert [f.seq for f in frames] == sorted({f.seq for f in frames})
    assert reader.state is StreamState.STREAMING


def test_frames_buffered_while_ffmpeg_probes_are_not_published(
    serve: Serve, read: Read, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(FFMPEG_OPTIONS_ENV, "fpsprobesize;20")  # FFmpeg's default: 2 s at 10 fps
    source = CounterSource(640, 360)
    reader = read("left", serve(source).url, open_timeout_s=5.0)
    first = reader.wait_frame(0, 10.0)
    assert first is not None
    # Drawn one tick (0.1 s) ahead of its send time; buffered frames would be up to 2 s old.
    assert first.t_mono - source.rendered_mono[decode_counter(first.image)] < 0.3


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="ffprobe missing (apt: ffmpeg)")
def test_ffprobe_sees_mjpeg_1920x1080(serve: Serve) -> None:
    server = serve(CounterSource(1920, 1080), credentials=(USER, PASSWORD))
    url = server.url.replace("rtsp://", "rtsp://admin:Tw0%3Aw%40tch%2F%25x@")
    cmd = ["ffprobe", "-v", "error", "-rtsp_transport", "tcp", "-select_streams", "v:0"]
    cmd += ["-show_entries", "stream=codec_name,width,height", "-of", "json", url]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=20, check=True)
    (stream,) = json.loads(out.stdout)["streams"]
    assert (stream["codec_name"], stream["width"], stream["height"]) == ("mjpeg", 1920, 1080)


def test_wrong_password_fails_right_password_works_and_no_secret_leaks(
    serve: Serve, read: Read, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    server = serve(credentials=(USER, PASSWORD))
    wrong = read("wrong", server.url, username=USER, password="guess")
    anonymous = read("anonymous", server.url)
    right = read("right", server.url, username=USER, password=PASSWORD)
    assert right.wait_state({StreamState.STREAMING}, 10)
    assert wrong.wait_state({StreamState.DOWN}, 10)
    assert anonymous.wait_state({StreamState.DOWN}, 10)
    time.sleep(0.5)  # a second failed attempt: still down, never a frame
    assert wrong.state is StreamState.DOWN and wrong.latest() is None
    assert "RTSP open failed" in (wrong.health().last_error or "")
    embedded = RtspReader("embedded", server.url.replace("//", f"//{USER}:Tw0%3Aw%40tch%2F%25x@"))
    for text in (caplog.text, repr(right), str(right.health()), right.url, repr(embedded)):
        assert PASSWORD not in text and "Tw0%3A" not in text and "guess" not in text
    assert "***" in mask_url(embedded._url_with_credentials)


def test_auth_fail_fault_refuses_the_right_password(serve: Serve, read: Read) -> None:
    faults = Faults(auth_fail=True)
    server = serve(credentials=(USER, PASSWORD), faults=faults)
    reader = read("left", server.url, username=USER, password=PASSWORD)
    assert reader.wait_state({StreamState.DOWN}, 10)
    faults.auth_fail = False
    assert reader.wait_state({StreamState.STREAMING}, 10)


def test_dropped_stream_goes_down_then_recovers_after_the_server_returns(
    serve: Serve, read: Read
) -> None:
    faults = Faults()
    server = serve(faults=faults)
    reader = read("left", server.url)
    assert reader.wait_state({StreamState.STREAMING}, 10)
    faults.stream_drop = True
    assert reader.wait_state({StreamState.DOWN}, 5)
    assert server.clients == 0
    time.sleep(1.0)  # several refused attempts with backoff
    assert reader.state is StreamState.DOWN and reader.health().open_failures >= 2
    seq_down = reader.latest().seq
    faults.stream_drop = False
    assert reader.wait_state({StreamState.STREAMING}, 10)  # the target: within 10 s
    h = reader.health()
    assert h.reconnects >= 1 and h.frames > seq_down


def test_stall_is_detected_and_clears(serve: Serve, read: Read) -> None:
    faults = Faults()
    server = serve(faults=faults)
    reader = read("left", server.url)
    assert reader.wait_state({StreamState.STREAMING}, 10)
    faults.stream_stall = True
    assert reader.wait_state({StreamState.STALLED}, 5)
    assert server.clients >= 1  # the server kept the session; only the watchdog noticed
    faults.stream_stall = False
    assert reader.wait_state({StreamState.STREAMING}, 10)


def test_frozen_picture_is_detected_and_clears(serve: Serve, read: Read) -> None:
    faults = Faults()
    server = serve(faults=faults)
    reader = read("left", server.url)
    assert reader.wait_state({StreamState.STREAMING}, 10)
    faults.frozen_frame = True
    assert reader.wait_state({StreamState.FROZEN}, 5)
    latest = reader.latest()
    assert latest is not None and latest.repeated
    assert reader.wait_frame(latest.seq, 2.0) is not None  # frames still come: frozen, not stalled
    faults.frozen_frame = False
    assert reader.wait_state({StreamState.STREAMING}, 10)


def test_unreachable_port_is_down_with_a_clear_error(read: Read) -> None:
    reader = read("left", f"rtsp://127.0.0.1:{_free_port()}/Streaming/Channels/101")
    assert reader.wait_state({StreamState.DOWN}, 5)
    assert "cannot connect to 127.0.0.1" in (reader.health().last_error or "")


def test_silent_server_gives_a_typed_error_within_the_timeout(read: Read) -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    accepted: list[socket.socket] = []

    def accept_and_say_nothing() -> None:
        listener.settimeout(0.2)
        while listener.fileno() != -1:
            try:
                accepted.append(listener.accept()[0])
            except TimeoutError:
                continue
            except OSError:
                return

    t = threading.Thread(target=accept_and_say_nothing, daemon=True)
    t.start()
    try:
        port = listener.getsockname()[1]
        left = read("left", f"rtsp://127.0.0.1:{port}/Streaming/Channels/101", open_timeout_s=1)
        right = read("right", f"rtsp://127.0.0.1:{port}/Streaming/Channels/101", open_timeout_s=1)
        t0 = time.monotonic()
        with pytest.raises(StreamDown, match="left"):
            grab_pair(left, right, timeout_s=2.0)
        assert time.monotonic() - t0 < 4.0  # the timeout holds (a hang guard, not a benchmark)
    finally:
        listener.close()
        t.join(2)
        for s in accepted:
            s.close()


def test_stream_that_never_sends_a_frame_is_stalled_not_hung(serve: Serve, read: Read) -> None:
    server = serve(faults=Faults(stream_stall=True))
    left = read("left", server.url, open_timeout_s=1.0, read_timeout_s=1.0)
    right = read("right", server.url, open_timeout_s=1.0, read_timeout_s=1.0)
    t0 = time.monotonic()
    with pytest.raises(StreamStalled) as err:
        grab_pair(left, right, timeout_s=2.0)
    assert err.value.camera == "left" and time.monotonic() - t0 < 4.0
    t0 = time.monotonic()
    left.stop()
    assert time.monotonic() - t0 < 3.0  # bounded by the read timeout


def test_several_clients_share_one_encode_per_frame(serve: Serve, read: Read) -> None:
    server = serve(fps=10.0)
    readers = [read(f"client{i}", server.url) for i in range(3)]
    for r in readers:
        assert r.wait_state({StreamState.STREAMING}, 10)
    n0, t0 = server.frames_encoded, time.monotonic()
    for r in readers:
        _frames(r, 5)
    ticks = (time.monotonic() - t0) * server.fps
    assert server.clients == 3
    assert server.frames_encoded - n0 <= ticks + 2  # once per tick, not once per client


def test_stop_is_bounded_and_leaves_no_threads() -> None:
    faults = Faults()
    server = RtspServer("127.0.0.1", 0, CounterSource(640, 360), faults).start()
    reader = RtspReader("left", server.url, open_timeout_s=2, read_timeout_s=2).start()
    assert reader.wait_state({StreamState.STREAMING}, 10)
    t0 = time.monotonic()
    reader.stop()
    server.stop()
    assert time.monotonic() - t0 < 5.0
    alive = [t.name for t in threading.enumerate() if t.name.startswith("rtsp-")]
    assert alive == []


def test_ffmpeg_options_are_merged_not_clobbered(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(FFMPEG_OPTIONS_ENV, "rtsp_transport;udp|stimeout;1000")
    assert ensure_ffmpeg_capture_options() == "rtsp_transport;udp|stimeout;1000|fpsprobesize;0"
    monkeypatch.delenv(FFMPEG_OPTIONS_ENV)
    assert ensure_ffmpeg_capture_options() == "rtsp_transport;tcp|fpsprobesize;0"
    assert ensure_ffmpeg_capture_options() == "rtsp_transport;tcp|fpsprobesize;0"  # idempotent


def test_mask_url_hides_only_the_password() -> None:
    assert mask_url("rtsp://admin:pa%40ss@10.0.0.5:554/x") == "rtsp://admin:***@10.0.0.5:554/x"
    assert mask_url("rtsp://10.0.0.5/x") == "rtsp://10.0.0.5/x"


def test_hikvision_style_url_with_query_and_lower_case_path(serve: Serve, read: Read) -> None:
    server = serve()
    url = server.url.replace("Channels", "channels") + "?transportmode=unicast"
    reader = read("left", url)
    assert reader.wait_state({StreamState.STREAMING}, 10)


def test_frames_are_decoded_into_reused_buffers_and_a_held_frame_is_never_overwritten(
    serve: Serve, read: Read
) -> None:
    """The reader decodes into a pool of four arrays. Frames let go of are decoded into
    again; one kept (here for 30 frames more) keeps its picture, and no later frame shares
    its memory."""
    reader = read("left", serve(CounterSource(640, 360)).url)
    kept = _frames(reader, 1)[0]
    number = decode_counter(kept.image)
    later, seq = [], kept.seq
    for _ in range(30):
        f = reader.wait_frame(seq, 5.0)
        assert f is not None, reader.health()
        assert not np.shares_memory(f.image, kept.image)
        later.append(decode_counter(f.image))
        seq = f.seq
        del f  # let it go: its buffer may be decoded into again
    assert decode_counter(kept.image) == number < later[0]
    assert later == sorted(later) and len(set(later)) == 30
    assert reader.pool.reused >= 20 and len(reader.pool) <= 4, vars(reader.pool)
