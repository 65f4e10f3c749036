"""Simulated RTSP server on the wire, with a raw socket client: RFC 2326 dialogue, RFC 2435 RTP."""

from __future__ import annotations

import hashlib
import re
import socket
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

from towerwatch.sim.faults import Faults
from towerwatch.sim.rtp_jpeg import encode_jpeg, parse_baseline_jpeg
from towerwatch.sim.rtsp_server import ENCODE_DECAY, RtspServer, next_tick

USER, PASSWORD = "admin", "secret"


class Source:
    """640x360 frames, each a different flat grey, kept to compare with what comes back."""

    def __init__(self) -> None:
        self.sent: list[np.ndarray] = []

    def __call__(self) -> np.ndarray:
        img = np.full((360, 640, 3), (len(self.sent) * 7) % 256, np.uint8)
        img[:, :32] = 255
        self.sent.append(img)
        return img


class Client:
    """Just enough RTSP client to talk to the server and read interleaved RTP."""

    def __init__(self, url: str) -> None:
        m = re.match(r"rtsp://([^:/]+):(\d+)", url)
        assert m
        self.url = url
        self.sock = socket.create_connection((m[1], int(m[2])), timeout=5)
        self.buf = b""
        self.cseq = 0

    def _fill(self, n: int) -> None:
        while len(self.buf) < n:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("server closed the connection")
            self.buf += data

    def request(self, method: str, uri: str | None = None, **headers: str) -> tuple[int, dict, str]:
        self.cseq += 1
        lines = [f"{method} {uri or self.url} RTSP/1.0", f"CSeq: {self.cseq}"]
        lines += [f"{k.replace('_', '-')}: {v}" for k, v in headers.items()]
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        while True:
            if self.buf.startswith(b"$"):  # RTP still arriving from PLAY
                self._fill(4)
                n = struct.unpack("!H", self.buf[2:4])[0]
                self._fill(4 + n)
                self.buf = self.buf[4 + n :]
                continue
            self._fill(1)
            if b"\r\n\r\n" in self.buf:
                break
            self._fill(len(self.buf) + 1)
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        status, *rest = head.decode().split("\r\n")
        hdrs = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in rest)}
        n = int(hdrs.get("content-length", 0))
        self._fill(n)
        body, self.buf = self.buf[:n].decode(), self.buf[n:]
        assert hdrs["cseq"] == str(self.cseq)
        return int(status.split()[1]), hdrs, body

    def packet(self) -> tuple[int, bytes]:
        self._fill(4)
        assert self.buf[:1] == b"$"
        channel, n = self.buf[1], struct.unpack("!H", self.buf[2:4])[0]
        self._fill(4 + n)
        pkt, self.buf = self.buf[4 : 4 + n], self.buf[4 + n :]
        return channel, pkt


def digest(method: str, uri: str, challenge: str, password: str = PASSWORD) -> str:
    realm = re.search(r'realm="([^"]*)"', challenge)[1]  # type: ignore[index]
    nonce = re.search(r'nonce="([^"]*)"', challenge)[1]  # type: ignore[index]

    def md5(s: str) -> str:
        return hashlib.md5(s.encode()).hexdigest()

    response = md5(f"{md5(f'{USER}:{realm}:{password}')}:{nonce}:{md5(f'{method}:{uri}')}")
    return (
        f'Digest username="{USER}", realm="{realm}", nonce="{nonce}", uri="{uri}", '
        f'response="{response}"'
    )


@pytest.fixture
def server() -> Iterator[RtspServer]:
    s = RtspServer("127.0.0.1", 0, Source(), Faults(), fps=10.0, credentials=(USER, PASSWORD))
    s.start()
    yield s
    s.stop()


def test_describe_needs_digest_and_answers_the_sdp(server: RtspServer) -> None:
    c = Client(server.url)
    code, hdrs, _ = c.request("OPTIONS")
    assert code == 200 and "GET_PARAMETER" in hdrs["public"] and "TEARDOWN" in hdrs["public"]
    code, hdrs, _ = c.request("DESCRIBE", Accept="application/sdp")
    assert code == 401 and hdrs["www-authenticate"].startswith("Digest ")
    challenge = hdrs["www-authenticate"]
    bad = digest("DESCRIBE", server.url, challenge, password="wrong")
    assert c.request("DESCRIBE", Authorization=bad)[0] == 401
    code, hdrs, sdp = c.request("DESCRIBE", Authorization=digest("DESCRIBE", server.url, challenge))
    assert code == 200 and hdrs["content-type"] == "application/sdp"
    for line in (
        "m=video 0 RTP/AVP 26",
        "a=rtpmap:26 JPEG/90000",
        "a=control:trackID=1",
        "a=framerate:10",
        "a=x-dimensions:640,360",
    ):
        assert line in sdp.splitlines()
    other = server.url.replace("101", "102")
    auth = digest("DESCRIBE", other, challenge)
    assert c.request("DESCRIBE", other, Authorization=auth)[0] == 404


def test_play_sends_rfc2435_packets_over_the_rtsp_connection(server: RtspServer) -> None:
    source = server.frame_source
    assert isinstance(source, Source)
    c = Client(server.url)
    challenge = c.request("DESCRIBE")[1]["www-authenticate"]
    track = server.url + "/trackID=1"

    def auth(method: str, uri: str) -> str:
        return digest(method, uri, challenge)

    udp = "RTP/AVP;unicast;client_port=5000-5001"
    assert c.request("SETUP", track, Transport=udp, Authorization=auth("SETUP", track))[0] == 461
    tcp = "RTP/AVP/TCP;unicast;interleaved=0-1"
    code, hdrs, _ = c.request("SETUP", track, Transport=tcp, Authorization=auth("SETUP", track))
    assert code == 200 and "interleaved=0-1" in hdrs["transport"]
    session = hdrs["session"].split(";")[0]
    wrong = {"Session": "nope", "Authorization": auth("PLAY", server.url)}
    assert c.request("PLAY", **wrong)[0] == 454
    code, hdrs, _ = c.request("PLAY", Session=session, Authorization=auth("PLAY", server.url))
    assert code == 200 and "rtptime=" in hdrs["rtp-info"]

    frames: list[tuple[int, bytes]] = []  # (rtp timestamp, scan)
    scan, seq, ts = b"", None, None
    while len(frames) < 4:
        channel, pkt = c.packet()
        assert channel == 0 and len(pkt) + 4 <= 1400 + 4
        v_p_x_cc, m_pt, pkt_seq, pkt_ts = struct.unpack("!BBHI", pkt[:8])
        assert v_p_x_cc == 0x80 and m_pt & 0x7F == 26
        assert seq is None or pkt_seq == (seq + 1) & 0xFFFF
        assert ts is None or scan == b"" or pkt_ts == ts  # one timestamp per frame
        seq, ts = pkt_seq, pkt_ts
        payload = pkt[12:]
        offset = struct.unpack("!I", payload[:4])[0] & 0xFFFFFF
        assert offset == len(scan) and payload[5] >= 128
        data = payload[8 + 132 :] if offset == 0 else payload[8:]
        scan += data
        if m_pt & 0x80:  # marker: last packet of the frame
            frames.append((pkt_ts, scan))
            scan = b""
    steps = {(b[0] - a[0]) & 0xFFFFFFFF for a, b in zip(frames, frames[1:], strict=False)}
    assert steps == {9000}  # 90 kHz clock at 10 fps
    scans = {parse_baseline_jpeg(encode_jpeg(img, server.jpeg_quality)).scan for img in source.sent}
    assert all(s in scans for _, s in frames)  # exactly the encoded frames, nothing lost

    ka = c.request(
        "GET_PARAMETER", Session=session, Authorization=auth("GET_PARAMETER", server.url)
    )
    assert ka[0] == 200
    bye = c.request("TEARDOWN", Session=session, Authorization=auth("TEARDOWN", server.url))
    assert bye[0] == 200
    deadline = time.monotonic() + 3
    with pytest.raises(ConnectionError):
        while time.monotonic() < deadline:
            c.packet()


def test_auth_fail_refuses_good_credentials_and_drop_resets_connections(
    server: RtspServer,
) -> None:
    c = Client(server.url)
    challenge = c.request("DESCRIBE")[1]["www-authenticate"]
    server.faults.auth_fail = True
    assert c.request("DESCRIBE", Authorization=digest("DESCRIBE", server.url, challenge))[0] == 401
    server.faults.auth_fail = False
    server.faults.stream_drop = True
    deadline = time.monotonic() + 2
    while server.clients and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.clients == 0
    with pytest.raises((ConnectionError, OSError)):  # refused at connect or reset at once
        Client(server.url).request("OPTIONS")


def offered_ticks(encode_s: float, seconds: float, seed: int, period_s: float = 0.1) -> list[float]:
    """The ticks a stream offers frames at when each encode takes encode_s +- 20 %, scheduled
    as the producer loop does: encode, wait for the tick, offer, pick the next tick."""
    rng = np.random.default_rng(seed)
    now, estimate, ticks = 0.0, 0.0, []
    tick = next_tick(now, period_s, 0.0, estimate)
    while tick < seconds:
        spent = encode_s * rng.uniform(0.8, 1.2)
        now += spent
        estimate = max(spent, ENCODE_DECAY * estimate)
        now = max(now, tick)
        ticks.append(round(tick / period_s))
        tick = next_tick(max(tick, now), period_s, 0.0, estimate)
    return ticks


def test_a_stream_that_keeps_up_ticks_every_period() -> None:
    ticks = offered_ticks(0.02, 30.0, seed=1)
    assert set(np.diff(ticks)) == {1} and len(ticks) >= 299


def test_two_starved_streams_fall_back_to_common_ticks() -> None:
    """A loaded box: each encode takes two periods or more, differently per stream. Their
    frames still share ticks (as synchronized cameras dropping frames would), so a pair grab
    finds two frames of one instant; each stream keeps at least a third of the rate it can."""
    left, right = offered_ticks(0.17, 60.0, seed=2), offered_ticks(0.23, 60.0, seed=3)
    common = set(left) & set(right)
    assert len(common) >= 0.9 * min(len(left), len(right))
    assert len(left) >= 60.0 / 0.17 / 3 and len(right) >= 60.0 / 0.23 / 3
