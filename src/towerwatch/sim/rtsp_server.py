"""A simulated camera's RTSP server (RFC 2326): MJPEG (RFC 2435) over RTP interleaved on TCP.

One server serves one stream path (Hikvision's `/Streaming/Channels/101` by default) to any
number of clients. A producer thread ticks at `fps` on a grid of the monotonic clock (so two
servers in one process are frame-locked, like cameras with synchronized clocks; `phase_s`
shifts the grid; a starved server ticks on a coarser grid of the same clock, see
`next_tick`), asks `frame_source()` for a BGR image one tick ahead, encodes it once and
fans the RTP packets out to every playing session. Each session has its own sender thread and
a two-frame queue, so a slow client loses whole frames and never delays the others.

Faults (read from a `Faults` at every tick): `stream_drop` closes every session and resets new
connections, `stream_stall` sends nothing, `frozen_frame` re-sends the last encoded frame,
`auth_fail` answers 401 to every authenticated request.
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
import secrets
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from email.utils import formatdate
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from towerwatch.sim.faults import Faults
from towerwatch.sim.rtp_jpeg import (
    PAYLOAD_TYPE_JPEG,
    RTP_CLOCK_HZ,
    encode_jpeg,
    parse_baseline_jpeg,
    rtp_payloads,
)

logger = logging.getLogger(__name__)

STREAM_PATH = "/Streaming/Channels/101"
TRACK = "trackID=1"
_METHODS = "OPTIONS, DESCRIBE, SETUP, PLAY, PAUSE, GET_PARAMETER, TEARDOWN"
_MAX_HEADER_BYTES = 16_384
_POLL_S = 0.2


@dataclass(frozen=True)
class _EncodedFrame:
    payloads: tuple[bytes, ...]  # RFC 2435 payloads, without RTP headers
    n_bytes: int


@dataclass(frozen=True)
class _Request:
    method: str
    uri: str
    headers: dict[str, str]  # lower-case names

    @property
    def cseq(self) -> str:
        return self.headers.get("cseq", "0")


class RtspServer:
    """RTSP/MJPEG server for one simulated camera; `start()` returns once it listens."""

    def __init__(
        self,
        host: str,
        port: int,
        frame_source: Callable[[], np.ndarray],
        faults: Faults | None = None,
        *,
        fps: float = 10.0,
        credentials: tuple[str, str] | None = None,
        path: str = STREAM_PATH,
        jpeg_quality: int = 85,
        max_packet_bytes: int = 1400,
        phase_s: float = 0.0,
        name: str = "camera",
        session_timeout_s: float = 60.0,
        send_timeout_s: float = 5.0,
    ) -> None:
        if not 0 < fps <= 60:
            raise ValueError(f"fps must be in (0, 60], got {fps}")
        self.host = host
        self.port = port
        self.frame_source = frame_source
        self.faults = faults if faults is not None else Faults()
        self.fps = float(fps)
        self.path = "/" + path.strip("/")
        self.jpeg_quality = jpeg_quality
        self.max_packet_bytes = max_packet_bytes
        self.phase_s = phase_s
        self.name = name
        self.realm = f"IP Camera({name})"
        self.session_timeout_s = session_timeout_s
        self.send_timeout_s = send_timeout_s
        self._credentials = credentials
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._connections: set[_Connection] = set()
        self._last_frame: _EncodedFrame | None = None
        self.frames_encoded = 0
        self.encode_s_total = 0.0
        self.last_encode_s = 0.0  # JPEG encoding of the last frame, without the source
        self.source_errors = 0

    def __repr__(self) -> str:
        auth = "digest" if self._credentials else "none"
        return f"RtspServer(name={self.name!r}, url={self.url!r}, fps={self.fps}, auth={auth})"

    @property
    def url(self) -> str:
        """The stream URL (without credentials)."""
        return f"rtsp://{self.host}:{self.port}{self.path}"

    @property
    def clients(self) -> int:
        """Number of open RTSP connections."""
        with self._lock:
            return len(self._connections)

    def start(self) -> RtspServer:
        """Bind, listen and start the accept and producer threads."""
        if self._listener is not None:
            raise RuntimeError(f"{self.name}: RTSP server already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host, self.port))
            sock.listen(16)
        except OSError:
            sock.close()
            raise
        sock.settimeout(_POLL_S)
        first = self._encode()  # the SDP's size and a frame for frozen_frame
        if first is None:
            sock.close()
            raise RuntimeError(f"{self.name}: the frame source gave no usable frame")
        self._last_frame = first
        self._listener = sock
        self.port = sock.getsockname()[1]
        self._stop.clear()
        for target, what in ((self._accept_loop, "accept"), (self._produce_loop, "producer")):
            t = threading.Thread(target=target, name=f"rtsp-{what}-{self.name}", daemon=True)
            t.start()
            self._threads.append(t)
        logger.info("%s: RTSP server listening on %s at %.1f fps", self.name, self.url, self.fps)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close every session and the listener; wait (bounded) for the threads."""
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                logger.warning("%s: RTSP thread %s did not stop in time", self.name, t.name)
        self._threads.clear()
        self._close_all()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> RtspServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- connections -------------------------------------------------------------------

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError as e:
                if not self._stop.is_set():
                    logger.error("%s: RTSP accept failed: %s", self.name, e)
                return
            if self.faults.stream_drop:
                _reset(sock)
                continue
            conn = _Connection(self, sock, f"{addr[0]}:{addr[1]}")
            with self._lock:
                self._connections.add(conn)
            conn.start()

    def _forget(self, conn: _Connection) -> None:
        with self._lock:
            self._connections.discard(conn)

    def _close_all(self) -> None:
        with self._lock:
            conns = list(self._connections)
        for c in conns:
            c.close()
        for c in conns:
            c.join(2.0)

    def _playing(self) -> list[_Connection]:
        with self._lock:
            return [c for c in self._connections if c.playing]

    def authorized(self, req: _Request, nonces: set[str]) -> bool:
        """Whether the request carries valid digest credentials (always False under auth_fail)."""
        if self.faults.auth_fail:
            return False
        if self._credentials is None:
            return True
        header = req.headers.get("authorization", "")
        if not header.lower().startswith("digest "):
            return False
        fields = {k.lower(): v1 or v2 for k, v1, v2 in _AUTH_FIELD.findall(header[7:])}
        user, password = self._credentials
        if fields.get("username") != user or fields.get("realm") != self.realm:
            return False
        if fields.get("nonce") not in nonces:
            return False
        ha1 = _md5(f"{user}:{self.realm}:{password}")
        ha2 = _md5(f"{req.method}:{fields.get('uri', '')}")
        if fields.get("qop"):
            tail = f"{fields.get('nc', '')}:{fields.get('cnonce', '')}:{fields['qop']}:{ha2}"
            expected = _md5(f"{ha1}:{fields['nonce']}:{tail}")
        else:
            expected = _md5(f"{ha1}:{fields['nonce']}:{ha2}")
        return secrets.compare_digest(expected, fields.get("response", ""))

    def sdp(self) -> str:
        """The session description DESCRIBE answers."""
        w, h = self._frame_size()
        session = secrets.randbelow(2**31)
        lines = [
            "v=0",
            f"o=- {session} 1 IN IP4 {self.host}",
            f"s=towerwatch simulated camera {self.name}",
            "c=IN IP4 0.0.0.0",
            "t=0 0",
            "a=control:*",
            "a=range:npt=now-",
            f"m=video 0 RTP/AVP {PAYLOAD_TYPE_JPEG}",
            f"a=rtpmap:{PAYLOAD_TYPE_JPEG} JPEG/{RTP_CLOCK_HZ}",
            f"a=control:{TRACK}",
            f"a=framerate:{self.fps:g}",
            f"a=x-dimensions:{w},{h}",
        ]
        return "\r\n".join(lines) + "\r\n"

    def path_matches(self, uri: str, track: bool = False) -> bool:
        """Whether an RTSP URI names this stream (or its track); case-insensitive like Hikvision."""
        path = urlsplit(uri).path.rstrip("/").lower()
        want = self.path.lower() + (f"/{TRACK}".lower() if track else "")
        return path == want or (track and path == self.path.lower())

    # --- producer ----------------------------------------------------------------------

    def _frame_size(self) -> tuple[int, int]:
        last = self._last_frame
        if last is not None:
            head = last.payloads[0]
            return head[6] * 8, head[7] * 8
        return 1920, 1080

    def _encode(self) -> _EncodedFrame | None:
        t0 = time.perf_counter()
        try:
            image = np.ascontiguousarray(self.frame_source())
            t_image = time.perf_counter()  # the source may wait for a paint: not the encoder's
            parts = parse_baseline_jpeg(encode_jpeg(image, self.jpeg_quality))
        except Exception:  # a renderer bug must not kill the stream thread: logged and counted
            self.source_errors += 1
            if self.source_errors in (1, 10, 100) or self.source_errors % 1000 == 0:
                logger.exception(
                    "%s: frame source failed (%d times)", self.name, self.source_errors
                )
            return None
        frame = _EncodedFrame(tuple(rtp_payloads(parts, self.max_packet_bytes)), len(parts.scan))
        self.frames_encoded += 1
        t1 = time.perf_counter()
        self.encode_s_total += t1 - t0
        self.last_encode_s = t1 - t_image
        return frame

    def _produce_loop(self) -> None:
        pending: _EncodedFrame | None = None
        period = 1.0 / self.fps
        encode_s = 0.0  # a decaying maximum of the encode time, for the next tick's grid
        tick = next_tick(time.monotonic(), period, self.phase_s, encode_s)
        dropped = False
        while not self._stop.is_set():
            if pending is None and self._playing() and not self.faults.stream_stall:
                pending = self._last_frame if self.faults.frozen_frame else None
                if pending is None:
                    pending = self._encode()
                    encode_s = max(self.last_encode_s, ENCODE_DECAY * encode_s)
            if self._stop.wait(max(0.0, tick - time.monotonic())):
                return
            if self.faults.stream_drop:
                if not dropped:
                    logger.info("%s: stream_drop on, closing all RTSP sessions", self.name)
                self._close_all()
                dropped, pending = True, None
            elif self.faults.stream_stall:
                pending = None
            else:
                dropped = False
                if pending is not None:
                    self._last_frame = pending
                    for conn in self._playing():
                        conn.offer(pending, tick)
                    pending = None
            tick = next_tick(max(tick, time.monotonic()), period, self.phase_s, encode_s)


ENCODE_DECAY = 0.5  # per frame: one slow encode is soon forgotten, steady starvation is not
MAX_STRIDE = 16  # ticks: the slowest a starved stream gets, 1.6 s at 10 fps
HEADROOM = 1.2  # a stride's period over the encode time it must fit


def next_tick(after: float, period_s: float, phase_s: float, encode_s: float) -> float:
    """The next tick an encode of `encode_s` started at `after` can make, on a grid that every
    server of the process shares (phase_s aside).

    While encoding keeps up the grid is every period; a starved stream (the box is loaded, the
    encode takes longer than a period) ticks on the smallest power-of-two multiple of the period
    that fits the encode, so the two streams of a starved pair fall back to common ticks, as
    synchronized cameras would, instead of drifting onto different ones that no pair grab
    within its skew limit can match.

    >>> round(next_tick(10.03, 0.1, 0.0, 0.02), 3), round(next_tick(10.03, 0.1, 0.0, 0.25), 3)
    (10.1, 10.4)
    """
    stride = 1
    while stride * period_s < HEADROOM * encode_s and stride < MAX_STRIDE:
        stride *= 2
    grid = stride * period_s
    return (math.floor((after + encode_s - phase_s) / grid) + 1) * grid + phase_s


_AUTH_FIELD = re.compile(r'(\w+)\s*=\s*(?:"([^"]*)"|([^\s,]+))')


def _base_uri(uri: str) -> str:
    """The request URI without query and trailing slash (Hikvision URIs may carry a query)."""
    parts = urlsplit(uri)
    return urlunsplit((parts.scheme, parts.netloc, parts.path.rstrip("/"), "", ""))


def _md5(text: str) -> str:
    return hashlib.md5(text.encode()).hexdigest()


def _reset(sock: socket.socket) -> None:
    """Close with RST, so the client sees a refused connection at once."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    finally:
        sock.close()


class _Connection:
    """One client TCP connection: the RTSP dialogue, at most one session, its RTP sender."""

    def __init__(self, server: RtspServer, sock: socket.socket, peer: str) -> None:
        self.server = server
        self.sock = sock
        self.peer = peer
        self.sock.settimeout(server.send_timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.session_id: str | None = None
        self.channel = 0
        self.ssrc = secrets.randbits(32)
        self.seq = secrets.randbits(16)
        self.ts_offset = secrets.randbits(32)
        self.nonces: set[str] = set()
        self.playing = False
        self._send_lock = threading.Lock()
        self._queue: deque[tuple[_EncodedFrame, float]] = deque(maxlen=2)
        self._wake = threading.Condition()
        self._closed = threading.Event()
        self._reader = threading.Thread(target=self._read_loop, name=f"rtsp-conn-{peer}")
        self._sender = threading.Thread(target=self._send_loop, name=f"rtsp-send-{peer}")
        self._reader.daemon = self._sender.daemon = True

    def start(self) -> None:
        self._reader.start()
        self._sender.start()

    def join(self, timeout_s: float) -> None:
        for t in (self._reader, self._sender):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout_s)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self.playing = False
        with self._wake:
            self._wake.notify_all()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass  # already disconnected
        self.sock.close()
        self.server._forget(self)

    def offer(self, frame: _EncodedFrame, t_mono: float) -> None:
        """Queue a frame for this session (the oldest is dropped when the client lags)."""
        with self._wake:
            self._queue.append((frame, t_mono))
            self._wake.notify()

    # --- sending -----------------------------------------------------------------------

    def _rtp_timestamp(self, t_mono: float) -> int:
        return (self.ts_offset + round(t_mono * RTP_CLOCK_HZ)) & 0xFFFFFFFF

    def _packets(self, frame: _EncodedFrame, t_mono: float) -> bytes:
        ts = self._rtp_timestamp(t_mono)
        out = []
        last = len(frame.payloads) - 1
        for k, payload in enumerate(frame.payloads):
            marker = 0x80 if k == last else 0
            rtp = struct.pack("!BBHII", 0x80, marker | PAYLOAD_TYPE_JPEG, self.seq, ts, self.ssrc)
            self.seq = (self.seq + 1) & 0xFFFF
            out.append(struct.pack("!cBH", b"$", self.channel, len(rtp) + len(payload)))
            out.append(rtp)
            out.append(payload)
        return b"".join(out)

    def _send_loop(self) -> None:
        while not self._closed.is_set():
            with self._wake:
                while not self._queue and not self._closed.is_set():
                    self._wake.wait(_POLL_S)
                if self._closed.is_set():
                    return
                frame, t_mono = self._queue.popleft()
            if not self.playing:
                continue
            try:
                self._send(self._packets(frame, t_mono))
            except OSError as e:
                logger.info(
                    "%s: RTSP client %s lost while sending: %s", self.server.name, self.peer, e
                )
                self.close()
                return

    def _send(self, data: bytes) -> None:
        with self._send_lock:
            self.sock.sendall(data)

    # --- the RTSP dialogue -------------------------------------------------------------

    def _read_loop(self) -> None:
        buf = bytearray()
        last_heard = time.monotonic()
        try:
            while not self._closed.is_set():
                ready, _, _ = select.select([self.sock], [], [], _POLL_S)
                if not ready:
                    if time.monotonic() - last_heard > self.server.session_timeout_s:
                        logger.info("%s: RTSP client %s timed out", self.server.name, self.peer)
                        return
                    continue
                data = self.sock.recv(65536)
                if not data:
                    return
                last_heard = time.monotonic()
                buf += data
                if not self._consume(buf):
                    return
        except (OSError, ValueError) as e:  # ValueError: select on a socket closed by close()
            if not self._closed.is_set():
                logger.info("%s: RTSP client %s dropped: %s", self.server.name, self.peer, e)
        finally:
            self.close()

    def _consume(self, buf: bytearray) -> bool:
        """Handle every complete message in buf; False when the connection must close."""
        while buf:
            if buf[0] == 0x24:  # '$': interleaved RTCP from the client, ignored
                if len(buf) < 4:
                    return True
                n = struct.unpack_from("!H", buf, 2)[0]
                if len(buf) < 4 + n:
                    return True
                del buf[: 4 + n]
                continue
            if buf[:2] == b"\r\n":
                del buf[:2]
                continue
            end = buf.find(b"\r\n\r\n")
            if end < 0:
                return len(buf) <= _MAX_HEADER_BYTES
            lines = bytes(buf[:end]).decode("utf-8", "replace").split("\r\n")
            headers = {}
            for line in lines[1:]:
                k, _, v = line.partition(":")
                headers[k.strip().lower()] = v.strip()
            n_body = int(headers.get("content-length", "0") or 0)
            if len(buf) < end + 4 + n_body:
                return True
            del buf[: end + 4 + n_body]
            parts = lines[0].split()
            if len(parts) != 3:
                self._respond("0", 400, "Bad Request")
                return False
            if not self._handle(_Request(parts[0].upper(), parts[1], headers), parts[2]):
                return False
        return True

    def _respond(
        self, cseq: str, code: int, reason: str, extra: dict[str, str] | None = None, body: str = ""
    ) -> None:
        lines = [f"RTSP/1.0 {code} {reason}", f"CSeq: {cseq}", "Server: towerwatch-sim"]
        lines.append(f"Date: {formatdate(usegmt=True)}")
        lines += [f"{k}: {v}" for k, v in (extra or {}).items()]
        if body:
            lines.append(f"Content-Length: {len(body.encode())}")
        self._send(("\r\n".join(lines) + "\r\n\r\n" + body).encode())

    def _session_header(self) -> str:
        return f"{self.session_id};timeout={int(self.server.session_timeout_s)}"

    def _handle(self, req: _Request, version: str) -> bool:
        """Answer one request; False when the connection must close."""
        srv = self.server
        if version != "RTSP/1.0":
            self._respond(req.cseq, 505, "RTSP Version Not Supported")
            return True
        if req.method == "OPTIONS":
            self._respond(req.cseq, 200, "OK", {"Public": _METHODS})
            return True
        if req.method not in _METHODS.split(", "):
            self._respond(req.cseq, 501, "Not Implemented", {"Public": _METHODS})
            return True
        if not srv.authorized(req, self.nonces):
            nonce = secrets.token_hex(16)
            self.nonces.add(nonce)
            challenge = f'Digest realm="{srv.realm}", nonce="{nonce}", stale="FALSE"'
            self._respond(req.cseq, 401, "Unauthorized", {"WWW-Authenticate": challenge})
            return True
        if req.method == "DESCRIBE":
            if not srv.path_matches(req.uri):
                self._respond(req.cseq, 404, "Not Found")
                return True
            extra = {"Content-Base": _base_uri(req.uri) + "/", "Content-Type": "application/sdp"}
            self._respond(req.cseq, 200, "OK", extra, srv.sdp())
            return True
        session = req.headers.get("session", "").split(";")[0].strip()
        if req.method == "SETUP":
            return self._setup(req, session)
        if self.session_id is None or session != self.session_id:
            self._respond(req.cseq, 454, "Session Not Found")
            return True
        if req.method == "PLAY":
            ts = self._rtp_timestamp(time.monotonic())
            info = f"url={_base_uri(req.uri)}/{TRACK};seq={self.seq};rtptime={ts}"
            extra = {"Session": self._session_header(), "Range": "npt=0.000-", "RTP-Info": info}
            self._respond(req.cseq, 200, "OK", extra)
            self.playing = True
            logger.info("%s: RTSP client %s playing", srv.name, self.peer)
            return True
        if req.method == "PAUSE":
            self.playing = False
        self._respond(req.cseq, 200, "OK", {"Session": self._session_header()})
        return req.method != "TEARDOWN"

    def _setup(self, req: _Request, session: str) -> bool:
        if not self.server.path_matches(req.uri, track=True):
            self._respond(req.cseq, 404, "Not Found")
            return True
        if self.session_id is not None and session != self.session_id:
            self._respond(req.cseq, 459, "Aggregate Operation Not Allowed")
            return True
        transport = req.headers.get("transport", "")
        m = re.search(r"interleaved=(\d+)(?:-(\d+))?", transport)
        if "RTP/AVP/TCP" not in transport.upper() or m is None:
            self._respond(req.cseq, 461, "Unsupported Transport")
            return True
        self.channel = int(m.group(1))
        rtcp = int(m.group(2)) if m.group(2) else self.channel + 1
        self.session_id = self.session_id or secrets.token_hex(8).upper()
        answer = f"RTP/AVP/TCP;unicast;interleaved={self.channel}-{rtcp};ssrc={self.ssrc:08X}"
        self._respond(req.cseq, 200, "OK", {"Transport": answer, "Session": self._session_header()})
        return True
