"""A simulated Hikvision ISAPI endpoint for one dome, over HTTP with digest auth.

Wire units (devices.base conventions, integers as DS-2DE firmware reports them):
`azimuth` = pan_deg * 10 (0..3600, clockwise), `elevation` = tilt_deg * 10 (positive looking
down), `absoluteZoom` = zoom * 10 (10 = 1x). Reported positions are therefore quantised to 0.1°.

Hikvision habits reproduced: every resource needs digest auth (RFC 7616/2617, MD5, qop="auth",
no opaque, hex-encoded nonces that expire and come back with stale="TRUE"); errors are a
`<ResponseStatus>` with statusCode/statusString/subStatusCode and an HTTP status to match
(403 notSupport, 400 badXmlFormat/badXmlContent/badParameters, 405 methodNotAllowed, 500
deviceError); paths are matched case-insensitively; `Server: App-webs/`; /ISAPI/System/time
carries `localTime` with its offset and a POSIX-inverted `timeZone` ("CST-8:00:00" is UTC+8);
the status document carries no move state (a client must watch the position settle).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import math
import re
import secrets
import socket
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Collection
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta, timezone
from http.server import BaseHTTPRequestHandler
from typing import Any
from urllib.parse import urlsplit
from xml.sax.saxutils import escape

from towerwatch.devices.base import PTZPosition
from towerwatch.sim.faults import Faults
from towerwatch.sim.http_server import QuietThreadingHTTPServer
from towerwatch.sim.ptz_model import SimulatedPTZ

logger = logging.getLogger(__name__)

HIKVISION_NS = "http://www.hikvision.com/ver20/XMLSchema"
ISAPI_NS = "http://www.isapi.org/ver20/XMLSchema"
MAX_BODY_BYTES = 64 * 1024
MAX_PRESET_ID = 300
XML_TYPE = 'application/xml; charset="UTF-8"'
ENDPOINTS = (
    "deviceInfo",
    "time",
    "adminAccesses",
    "status",
    "absolute",
    "presets",
    "goto",
    "picture",
)
_STATUS_STRINGS = {
    1: "OK",
    2: "Device Busy",
    3: "Device Error",
    4: "Invalid Operation",
    5: "Invalid XML Format",
    6: "Invalid XML Content",
    7: "Reboot Required",
}


@dataclass(frozen=True)
class IsapiDeviceInfo:
    """What GET /ISAPI/System/deviceInfo reports (made-up identity of a DS-2DE4220IW-D)."""

    device_name: str = "IP PTZ Camera"
    device_id: str = "3f1c2a7e-5b7d-4e21-9c55-0a1b2c3d4e5f"
    model: str = "DS-2DE4220IW-D"
    serial_number: str = "DS-2DE4220IW-D20180423CCWRC00000001"
    mac_address: str = "c0:56:e3:00:00:01"
    firmware_version: str = "V5.5.0"
    firmware_released_date: str = "build 170725"
    encoder_version: str = "V7.3"
    encoder_released_date: str = "build 170512"
    hardware_version: str = "0x0"
    device_type: str = "IPDome"


@dataclass(frozen=True)
class PtzLimits:
    """Absolute ranges the dome accepts, in wire units (tenths of a degree, zoom x10)."""

    elevation_tenths: tuple[int, int] = (-150, 900)  # DS-2DE4220IW-D: -15° .. 90° (down)
    zoom_x10: tuple[int, int] = (10, 200)  # 1x .. 20x optical


class _IsapiError(Exception):
    """An answer that is a <ResponseStatus> error."""

    def __init__(self, http_status: int, status_code: int, sub_status: str) -> None:
        super().__init__(sub_status)
        self.http_status = http_status
        self.status_code = status_code
        self.sub_status = sub_status


def tenths(value: float) -> int:
    """Round a value to the nearest integer tenth (half away from zero), as firmware reports.

    >>> tenths(12.34), tenths(-1.25), tenths(3.0)
    (123, -13, 30)
    """
    return int(math.copysign(math.floor(abs(value) * 10.0 + 0.5), value))


def posix_timezone(utc_offset_s: int) -> str:
    """Hikvision's POSIX-inverted timeZone string for a UTC offset ('CST-8:00:00' is UTC+8).

    >>> posix_timezone(8 * 3600), posix_timezone(-5 * 3600 - 1800)
    ('CST-8:00:00', 'CST+5:30:00')
    """
    sign = "-" if utc_offset_s >= 0 else "+"
    h, rest = divmod(abs(int(utc_offset_s)), 3600)
    m, s = divmod(rest, 60)
    return f"CST{sign}{h}:{m:02d}:{s:02d}"


_AUTH_PARAM = re.compile(r'(\w+)\s*=\s*(?:"((?:[^"\\]|\\.)*)"|([^\s,]*))')


class DigestAuthority:
    """Server side of HTTP Digest (MD5, qop="auth") with expiring nonces and replay checks."""

    def __init__(
        self,
        realm: str,
        username: str,
        password: str,
        nonce_ttl_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
        max_nonces: int = 1024,
    ) -> None:
        self.realm = realm
        self._username = username
        self._ha1 = hashlib.md5(f"{username}:{realm}:{password}".encode()).hexdigest()
        self._ttl_s = nonce_ttl_s
        self._clock = clock
        self._max = max_nonces
        self._lock = threading.Lock()
        self._nonces: dict[str, tuple[float, set[tuple[str, str]]]] = {}

    def __repr__(self) -> str:
        return f"DigestAuthority(realm={self.realm!r})"

    def challenge(self, stale: bool = False) -> str:
        """A fresh WWW-Authenticate value, worded as Hikvision words it."""
        now = self._clock()
        raw = f"{secrets.token_hex(8)}:{int(time.time()):x}".encode()
        nonce = base64.b64encode(raw).hex()
        with self._lock:
            expired = [n for n, (t, _) in self._nonces.items() if now - t > 2 * self._ttl_s]
            for n in expired:
                del self._nonces[n]
            while len(self._nonces) >= self._max:
                del self._nonces[next(iter(self._nonces))]
            self._nonces[nonce] = (now, set())
        flag = "TRUE" if stale else "FALSE"
        return f'Digest qop="auth", realm="{self.realm}", nonce="{nonce}", stale="{flag}"'

    def check(self, method: str, target: str, header: str | None) -> str:
        """Judge an Authorization header: 'ok', 'stale' (right digest, old nonce) or 'bad'."""
        if not header or not header[:7].lower() == "digest ":
            return "bad"
        p = {
            m[1].lower(): (m[2] if m[2] is not None else m[3]) for m in _AUTH_PARAM.finditer(header)
        }
        needed = ("username", "realm", "nonce", "uri", "response", "qop", "nc", "cnonce")
        if any(k not in p for k in needed):
            return "bad"
        if p.get("algorithm", "MD5").upper() != "MD5" or p["qop"] != "auth":
            return "bad"
        if not hmac.compare_digest(p["username"], self._username) or p["realm"] != self.realm:
            return "bad"
        if p["uri"] != target:
            return "bad"
        ha2 = hashlib.md5(f"{method}:{p['uri']}".encode()).hexdigest()
        bit = f"{self._ha1}:{p['nonce']}:{p['nc']}:{p['cnonce']}:auth:{ha2}"
        if not hmac.compare_digest(hashlib.md5(bit.encode()).hexdigest(), p["response"].lower()):
            return "bad"
        with self._lock:
            entry = self._nonces.get(p["nonce"])
            if entry is None:
                return "bad"
            issued, seen = entry
            if self._clock() - issued > self._ttl_s:
                return "stale"
            if (p["nc"], p["cnonce"]) in seen:
                return "bad"  # a replayed request
            seen.add((p["nc"], p["cnonce"]))
        return "ok"


class _Handler(BaseHTTPRequestHandler):
    """Hands every request to the IsapiServer that owns the listening socket."""

    protocol_version = "HTTP/1.1"
    timeout = 10.0  # idle keep-alive connections are closed after this many seconds
    server: _HttpServer

    def setup(self) -> None:
        super().setup()
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms stalls
        self.server.track(self.connection, True)

    def finish(self) -> None:
        self.server.track(self.connection, False)
        super().finish()

    def do_GET(self) -> None:
        self.server.isapi.serve(self)

    do_PUT = do_POST = do_DELETE = do_GET

    def version_string(self) -> str:
        return "App-webs/"

    def log_message(self, format: str, *args: Any) -> None:
        logger.debug("%s: %s", self.server.isapi.name, format % args)


class _HttpServer(QuietThreadingHTTPServer):
    """A threading HTTP server that knows its IsapiServer and its open connections."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 32

    def __init__(self, address: tuple[str, int], isapi: IsapiServer) -> None:
        self.isapi = isapi
        self._conn_lock = threading.Lock()
        self.connections: set[socket.socket] = set()
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, _Handler)

    def track(self, conn: socket.socket, open_: bool) -> None:
        """Remember or forget an accepted connection (so stop() can cut keep-alives)."""
        with self._conn_lock:
            if open_:
                self.connections.add(conn)
            else:
                self.connections.discard(conn)

    def cut_connections(self) -> None:
        """Shut every open connection down."""
        with self._conn_lock:
            conns = list(self.connections)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already closed by the peer

    def handle_error(self, request: Any, client_address: Any) -> None:
        if isinstance(sys.exc_info()[1], ConnectionError | TimeoutError):
            super().handle_error(request, client_address)  # a client that hung up: one line
            return
        logger.exception("%s: error serving %s", self.isapi.name, client_address)


class IsapiServer:
    """One simulated dome's ISAPI service, backed by a SimulatedPTZ and its Faults."""

    def __init__(
        self,
        host: str,
        port: int,
        ptz: SimulatedPTZ,
        faults: Faults,
        snapshot_jpeg: Callable[[], bytes],
        username: str,
        password: str,
        device_info: IsapiDeviceInfo | None = None,
        *,
        name: str = "camera",
        namespace: str = HIKVISION_NS,
        utc_offset_s: int = 0,
        local_time_with_offset: bool = True,
        rtsp_port: int = 554,
        limits: PtzLimits | None = None,
        nonce_ttl_s: float = 60.0,
        unsupported: Collection[str] = (),
        presets_with_position: bool = False,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        unknown = set(unsupported) - set(ENDPOINTS)
        if unknown:
            raise ValueError(f"unknown endpoints {sorted(unknown)}; known: {list(ENDPOINTS)}")
        self.name = name
        self._host = host
        self._port = port
        self._ptz = ptz
        self._faults = faults
        self._snapshot = snapshot_jpeg
        self._info = device_info or IsapiDeviceInfo()
        self._ns = namespace
        self._utc_offset_s = utc_offset_s
        self._with_offset = local_time_with_offset
        self._rtsp_port = rtsp_port
        self._limits = limits or PtzLimits()
        self._unsupported = frozenset(unsupported)
        self._presets_with_position = presets_with_position
        self._wall_clock = wall_clock
        self._auth = DigestAuthority(
            f"IP Camera({self._info.serial_number[-5:]})", username, password, nonce_ttl_s
        )
        self.malformed_xml = False  # test switch: cut every XML answer short (broken firmware)
        self._stopping = threading.Event()
        self._httpd: _HttpServer | None = None
        self._thread: threading.Thread | None = None
        self._routes: list[tuple[str, re.Pattern[str], str, Callable[..., tuple[str, bytes]]]] = [
            ("GET", re.compile(r"/ISAPI/System/deviceInfo", re.I), "deviceInfo", self._device),
            ("GET", re.compile(r"/ISAPI/System/time", re.I), "time", self._time),
            ("GET", re.compile(r"/ISAPI/Security/adminAccesses", re.I), "adminAccesses", self._ac),
            ("GET", re.compile(r"/ISAPI/PTZCtrl/channels/1/status", re.I), "status", self._status),
            ("PUT", re.compile(r"/ISAPI/PTZCtrl/channels/1/absolute", re.I), "absolute", self._abs),
            ("GET", re.compile(r"/ISAPI/PTZCtrl/channels/1/presets", re.I), "presets", self._list),
            (
                "PUT",
                re.compile(r"/ISAPI/PTZCtrl/channels/1/presets/(?P<preset_id>[^/]+)/goto", re.I),
                "goto",
                self._goto,
            ),
            (
                "GET",
                re.compile(r"/ISAPI/Streaming/channels/101/picture", re.I),
                "picture",
                self._picture,
            ),
        ]

    def __repr__(self) -> str:
        return f"IsapiServer(name={self.name!r}, host={self._host!r}, port={self._port})"

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Bind, listen and serve in a background thread; returns once connections are accepted."""
        if self._httpd is not None:
            raise RuntimeError(f"{self.name}: ISAPI server already started")
        self._stopping.clear()
        self._httpd = _HttpServer((self._host, self._port), self)
        self._port = self._httpd.server_address[1]
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            name=f"isapi-{self.name}",
            daemon=True,
        )
        self._thread.start()
        logger.info("%s: ISAPI listening on %s", self.name, self.base_url)

    def stop(self) -> None:
        """Stop serving, cut open connections and release the port (idempotent)."""
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        self._stopping.set()
        httpd.shutdown()
        httpd.cut_connections()
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        logger.info("%s: ISAPI stopped", self.name)

    def __enter__(self) -> IsapiServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The TCP port (the real one once started with port 0)."""
        return self._port

    @property
    def base_url(self) -> str:
        """http://host:port of this server."""
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"http://{host}:{self._port}"

    # ---- request handling ------------------------------------------------------------------

    def serve(self, h: BaseHTTPRequestHandler) -> None:
        """Answer one request: body, injected delay, digest auth, routing, fault switches."""
        try:
            body = self._read_body(h)
        except _IsapiError as e:
            h.close_connection = True
            self._send(h, e.http_status, XML_TYPE, self._status_xml(h.path, e))
            return
        delay_s = float(self._faults.slow_response_s)
        if delay_s > 0 and self._stopping.wait(delay_s):
            h.close_connection = True
            return
        path = urlsplit(h.path).path
        if not path.lower().startswith("/isapi/"):
            page = b"<html><body><h2>404 -- Not Found</h2></body></html>"
            self._send(h, 404, "text/html", page)
            return
        verdict = (
            "bad"
            if self._faults.auth_fail
            else self._auth.check(h.command, h.path, h.headers.get("Authorization"))
        )
        if verdict != "ok":
            doc = self._xml(
                "userCheck",
                "<statusValue>401</statusValue><statusString>Unauthorized</statusString>",
            )
            challenge = self._auth.challenge(stale=verdict == "stale")
            self._send(h, 401, XML_TYPE, doc, [("WWW-Authenticate", challenge)])
            return
        try:
            ctype, payload = self._route(h.command, path, body)
            status = 200
        except _IsapiError as e:
            status, ctype, payload = e.http_status, XML_TYPE, self._status_xml(path, e)
        if self.malformed_xml and ctype == XML_TYPE:
            payload = payload[: len(payload) // 2]
        self._send(h, status, ctype, payload)

    def _read_body(self, h: BaseHTTPRequestHandler) -> bytes:
        if "chunked" in h.headers.get("Transfer-Encoding", "").lower():
            raise _IsapiError(411, 5, "badXmlFormat")
        try:
            n = int(h.headers.get("Content-Length") or 0)
        except ValueError:
            raise _IsapiError(400, 5, "badXmlFormat") from None
        if n < 0 or n > MAX_BODY_BYTES:
            raise _IsapiError(413, 5, "badXmlFormat")
        return h.rfile.read(n) if n else b""

    def _route(self, method: str, path: str, body: bytes) -> tuple[str, bytes]:
        known_path = False
        for route_method, pattern, endpoint, handler in self._routes:
            m = pattern.fullmatch(path)
            if m is None:
                continue
            known_path = True
            if route_method != method:
                continue
            if endpoint in self._unsupported:
                raise _IsapiError(403, 4, "notSupport")
            if path.lower().startswith("/isapi/ptzctrl/") and self._faults.ptz_fail:
                raise _IsapiError(500, 3, "deviceError")
            return handler(body, **m.groupdict())
        if known_path:
            raise _IsapiError(405, 4, "methodNotAllowed")
        raise _IsapiError(403, 4, "notSupport")

    def _send(
        self,
        h: BaseHTTPRequestHandler,
        status: int,
        content_type: str,
        payload: bytes,
        headers: list[tuple[str, str]] | None = None,
    ) -> None:
        try:
            h.send_response(status)
            h.send_header("Content-Type", content_type)
            h.send_header("Content-Length", str(len(payload)))
            for k, v in headers or []:
                h.send_header(k, v)
            if h.close_connection:
                h.send_header("Connection", "close")
            h.end_headers()
            h.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):
            h.close_connection = True
            logger.debug("%s: client went away before the answer", self.name)

    # ---- documents -------------------------------------------------------------------------

    def _xml(self, root: str, inner: str) -> bytes:
        head = '<?xml version="1.0" encoding="UTF-8"?>\n'
        return f'{head}<{root} version="2.0" xmlns="{self._ns}">\n{inner}\n</{root}>\n'.encode()

    def _ok(self, path: str) -> bytes:
        return self._status_xml(path, None)

    def _status_xml(self, path: str, err: _IsapiError | None) -> bytes:
        code, sub = (1, "ok") if err is None else (err.status_code, err.sub_status)
        return self._xml(
            "ResponseStatus",
            f"<requestURL>{escape(path)}</requestURL>\n<statusCode>{code}</statusCode>\n"
            f"<statusString>{_STATUS_STRINGS[code]}</statusString>\n"
            f"<subStatusCode>{sub}</subStatusCode>",
        )

    @staticmethod
    def _absolute_high(p: PTZPosition) -> str:
        return (
            f"<AbsoluteHigh>\n<elevation>{tenths(p.tilt_deg)}</elevation>\n"
            f"<azimuth>{tenths(p.pan_deg) % 3600}</azimuth>\n"
            f"<absoluteZoom>{tenths(p.zoom)}</absoluteZoom>\n</AbsoluteHigh>"
        )

    def _device(self, _body: bytes) -> tuple[str, bytes]:
        i = self._info
        fields = [
            ("deviceName", i.device_name),
            ("deviceID", i.device_id),
            ("deviceDescription", "IPDome"),
            ("deviceLocation", "hangzhou"),
            ("systemContact", "Hikvision.China"),
            ("model", i.model),
            ("serialNumber", i.serial_number),
            ("macAddress", i.mac_address),
            ("firmwareVersion", i.firmware_version),
            ("firmwareReleasedDate", i.firmware_released_date),
            ("encoderVersion", i.encoder_version),
            ("encoderReleasedDate", i.encoder_released_date),
            ("bootVersion", "V1.3.4"),
            ("bootReleasedDate", "100316"),
            ("hardwareVersion", i.hardware_version),
            ("deviceType", i.device_type),
            ("telecontrolID", "88"),
            ("supportBeep", "false"),
            ("supportVideoLoss", "false"),
        ]
        inner = "\n".join(f"<{k}>{escape(v)}</{k}>" for k, v in fields)
        return XML_TYPE, self._xml("DeviceInfo", inner)

    def _time(self, _body: bytes) -> tuple[str, bytes]:
        utc = datetime.fromtimestamp(self._wall_clock() + float(self._faults.clock_offset_s), UTC)
        zone = timezone(timedelta(seconds=self._utc_offset_s))
        local = utc.astimezone(zone).replace(microsecond=0)
        stamp = local.isoformat() if self._with_offset else local.replace(tzinfo=None).isoformat()
        inner = (
            f"<timeMode>NTP</timeMode>\n<localTime>{stamp}</localTime>\n"
            f"<timeZone>{posix_timezone(self._utc_offset_s)}</timeZone>"
        )
        return XML_TYPE, self._xml("Time", inner)

    def _ac(self, _body: bytes) -> tuple[str, bytes]:
        ports = [
            ("HTTP", self._port),
            ("HTTPS", 443),
            ("DEV_MANAGE", 8000),
            ("RTSP", self._rtsp_port),
        ]
        inner = "\n".join(
            f'<AdminAccessProtocol version="2.0">\n<id>{n}</id>\n<enabled>true</enabled>\n'
            f"<protocol>{proto}</protocol>\n<portNo>{port}</portNo>\n</AdminAccessProtocol>"
            for n, (proto, port) in enumerate(ports, start=1)
        )
        return XML_TYPE, self._xml("AdminAccessProtocolList", inner)

    def _status(self, _body: bytes) -> tuple[str, bytes]:
        return XML_TYPE, self._xml("PTZStatus", self._absolute_high(self._ptz.position()))

    def _list(self, _body: bytes) -> tuple[str, bytes]:
        items = []
        for p in self._ptz.presets():
            pose = "\n" + self._absolute_high(p.position) if self._presets_with_position else ""
            items.append(
                f'<PTZPreset version="2.0">\n<enabled>true</enabled>\n<id>{escape(p.id)}</id>\n'
                f"<presetName>{escape(p.name)}</presetName>{pose}\n</PTZPreset>"
            )
        return XML_TYPE, self._xml("PTZPresetList", "\n".join(items))

    def _goto(self, _body: bytes, preset_id: str) -> tuple[str, bytes]:
        if not preset_id.isdigit() or not 1 <= int(preset_id) <= MAX_PRESET_ID:
            raise _IsapiError(400, 6, "badParameters")
        try:
            self._ptz.goto_preset(str(int(preset_id)))
        except KeyError:
            raise _IsapiError(403, 4, "invalidOperation") from None
        return XML_TYPE, self._ok(f"/ISAPI/PTZCtrl/channels/1/presets/{preset_id}/goto")

    def _abs(self, body: bytes) -> tuple[str, bytes]:
        try:
            root = ET.fromstring(body)
        except ET.ParseError:
            raise _IsapiError(400, 5, "badXmlFormat") from None
        values: dict[str, int] = {}
        if _local(root.tag) != "PTZData":
            raise _IsapiError(400, 6, "badXmlContent")
        high = next((c for c in root if _local(c.tag) == "AbsoluteHigh"), None)
        for child in high if high is not None else ():
            try:
                values[_local(child.tag)] = int((child.text or "").strip())
            except ValueError:
                raise _IsapiError(400, 6, "badXmlContent") from None
        if {"elevation", "azimuth", "absoluteZoom"} - set(values):
            raise _IsapiError(400, 6, "badXmlContent")
        lo_el, hi_el = self._limits.elevation_tenths
        lo_z, hi_z = self._limits.zoom_x10
        az, el, zm = values["azimuth"], values["elevation"], values["absoluteZoom"]
        if not (0 <= az <= 3600 and lo_el <= el <= hi_el and lo_z <= zm <= hi_z):
            raise _IsapiError(400, 6, "badParameters")
        self._ptz.absolute_move(PTZPosition(az / 10.0, el / 10.0, zm / 10.0))
        return XML_TYPE, self._ok("/ISAPI/PTZCtrl/channels/1/absolute")

    def _picture(self, _body: bytes) -> tuple[str, bytes]:
        try:
            jpeg = self._snapshot()
        except Exception:  # the renderer broke: a camera-side device error, logged in full
            logger.exception("%s: snapshot source failed", self.name)
            raise _IsapiError(500, 3, "deviceError") from None
        return "image/jpeg", jpeg


def _local(tag: str) -> str:
    """Element name without its {namespace}."""
    return tag.rsplit("}", 1)[-1]
