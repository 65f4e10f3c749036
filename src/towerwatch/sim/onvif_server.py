"""A simulated Hikvision dome's ONVIF device, media and PTZ services (SOAP 1.2 over HTTP).

Answers keep the structure of real Hikvision captures (shared/fixtures/onvif): the `env:`
envelope with Hikvision's namespace list, one `Profile_1` with a PTZConfiguration, services at
`/onvif/device_service`, `/onvif/Media` and `/onvif/PTZ`, `&amp;` in URIs, MoveStatus that
stays IDLE during a move (`Faults.stale_move_status`). Auth is WS-UsernameToken
PasswordDigest, refused unless Created is UTC in 'Z' form, within `max_clock_skew_s` of the
camera clock (`Faults.clock_offset_s`), and its nonce unused. GetSystemDateAndTime needs no
auth. `/onvif-http/snapshot` serves a JPEG behind HTTP digest auth when `snapshot_jpeg` is set.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import re
import secrets
import socket
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler

from towerwatch.devices import onvif_spaces as spaces
from towerwatch.devices.base import DeviceInfo
from towerwatch.sim import onvif_templates as tpl
from towerwatch.sim.faults import Faults
from towerwatch.sim.http_server import QuietThreadingHTTPServer
from towerwatch.sim.onvif_templates import DEVICE_NS as DEVICE_NS
from towerwatch.sim.onvif_templates import DEVICE_PATH as DEVICE_PATH
from towerwatch.sim.onvif_templates import MEDIA_NS as MEDIA_NS
from towerwatch.sim.onvif_templates import MEDIA_PATH as MEDIA_PATH
from towerwatch.sim.onvif_templates import PROFILE_TOKEN as PROFILE_TOKEN
from towerwatch.sim.onvif_templates import PTZ_NS as PTZ_NS
from towerwatch.sim.onvif_templates import PTZ_PATH as PTZ_PATH
from towerwatch.sim.onvif_templates import SOAP12_NS as SOAP12_NS
from towerwatch.sim.ptz_model import SimulatedPTZ

logger = logging.getLogger(__name__)

WSSE_NS = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
WSU_NS = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"
DIGEST_TYPE_SUFFIX = "#PasswordDigest"
SNAPSHOT_PATH = "/onvif-http/snapshot"
MAX_BODY_BYTES = 1 << 20
ZULU_CREATED = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d{1,9})?Z$")

DEFAULT_DEVICE_INFO = DeviceInfo(
    manufacturer="HIKVISION",
    model="DS-2DE4220IW-D",
    firmware="V5.5.0 build 170725",
    serial="DS-2DE4220IW-D20170823AAWR123456789",
    hardware_id="88",
)


class SoapFault(Exception):
    """A SOAP 1.2 fault to answer: code, ONVIF subcodes, reason, HTTP status."""

    def __init__(self, code: str, subcodes: tuple[str, ...], reason: str, http_status: int):
        self.code = code
        self.subcodes = subcodes
        self.reason = reason
        self.http_status = http_status
        super().__init__(reason)

    def xml(self) -> str:
        """The fault as a complete envelope."""
        return tpl.fault(self.code, self.subcodes, self.reason)


def not_authorized(reason: str) -> SoapFault:
    """The fault Hikvision answers to a refused UsernameToken."""
    return SoapFault("env:Sender", ("ter:NotAuthorized",), f"Sender not Authorized: {reason}", 401)


def _sender(reason: str, *subcodes: str) -> SoapFault:
    return SoapFault("env:Sender", subcodes, reason, 400)


def _receiver(reason: str, *subcodes: str) -> SoapFault:
    return SoapFault("env:Receiver", subcodes, reason, 500)


@dataclass(frozen=True)
class TokenSeen:
    """One UsernameToken the server judged (for diagnostics): operation, Created, verdict."""

    operation: str
    created: str | None
    verdict: str


class UsernameTokenVerifier:
    """WS-Security UsernameToken digest checks as a Hikvision dome makes them."""

    def __init__(
        self,
        username: str,
        password: str,
        camera_now: Callable[[], datetime],
        max_clock_skew_s: float,
    ) -> None:
        self._username = username
        self._password = password.encode("utf-8")
        self._camera_now = camera_now
        self._max_skew_s = max_clock_skew_s
        self._lock = threading.Lock()
        self._nonces: dict[bytes, float] = {}  # nonce -> monotonic expiry

    def verify(self, header: ET.Element | None) -> str:
        """Return the Created value of an accepted token; raise SoapFault(NotAuthorized)."""
        token = None if header is None else header.find(f".//{{{WSSE_NS}}}UsernameToken")
        if token is None:
            raise not_authorized("no UsernameToken")
        username = token.findtext(f"{{{WSSE_NS}}}Username", "")
        password_el = token.find(f"{{{WSSE_NS}}}Password")
        nonce_b64 = token.findtext(f"{{{WSSE_NS}}}Nonce")
        created = token.findtext(f"{{{WSU_NS}}}Created")
        if password_el is None or not password_el.get("Type", "").endswith(DIGEST_TYPE_SUFFIX):
            raise not_authorized("PasswordDigest required")
        if nonce_b64 is None or created is None:
            raise not_authorized("Nonce and Created required")
        created = created.strip()
        if not ZULU_CREATED.match(created):
            raise not_authorized(f"Created {created!r} is not UTC in 'Z' form")
        skew_s = (_parse_zulu(created) - self._camera_now()).total_seconds()
        if abs(skew_s) > self._max_skew_s:
            raise not_authorized(f"Created {created!r} is {skew_s:+.1f} s off the camera clock")
        try:
            nonce = base64.b64decode(nonce_b64.strip(), validate=True)
        except ValueError as exc:
            raise not_authorized("Nonce is not base64") from exc
        expected = base64.b64encode(
            hashlib.sha1(nonce + created.encode("utf-8") + self._password).digest()
        )
        given = (password_el.text or "").strip().encode("ascii", "replace")
        user_ok = hmac.compare_digest(username.strip().encode(), self._username.encode())
        if not (user_ok and hmac.compare_digest(given, expected)):
            raise not_authorized("wrong username or password")
        self._remember(nonce)
        return created

    def _remember(self, nonce: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            for n in [n for n, exp in self._nonces.items() if exp < now]:
                del self._nonces[n]
            if nonce in self._nonces:
                raise not_authorized("nonce replayed")
            self._nonces[nonce] = now + 4.0 * self._max_skew_s + 60.0


def _parse_zulu(created: str) -> datetime:
    """Parse a 'Z' timestamp (sub-second digits beyond microseconds dropped) as aware UTC."""
    head, _, frac = created[:-1].partition(".")
    dt = datetime.strptime(head, "%Y-%m-%dT%H:%M:%S").replace(tzinfo=UTC)
    return dt + timedelta(microseconds=int((frac + "000000")[:6])) if frac else dt


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


class OnvifServer:
    """The ONVIF services of one simulated dome on a loopback HTTP port."""

    def __init__(
        self,
        host: str,
        port: int,
        ptz: SimulatedPTZ,
        faults: Faults,
        username: str,
        password: str,
        stream_uri: str,
        snapshot_uri: str | None = None,
        device_info: DeviceInfo = DEFAULT_DEVICE_INFO,
        *,
        name: str = "onvif-sim",
        snapshot_jpeg: Callable[[], bytes] | None = None,
        get_services_supported: bool = True,
        max_clock_skew_s: float = 5.0,
    ) -> None:
        self.name = name
        self.host = host
        self.ptz = ptz
        self.faults = faults
        self.stream_uri_value = stream_uri
        self.snapshot_jpeg = snapshot_jpeg
        self.device_info = device_info
        self.get_services_supported = get_services_supported  # False: firmware lacking it
        self.malformed: str | None = None  # test switch: None, "truncated" or "hollow"
        self.tokens_seen: deque[TokenSeen] = deque(maxlen=200)
        self._username = username
        self._password = password
        self._snapshot_uri = snapshot_uri
        self._verifier = UsernameTokenVerifier(
            username, password, self.camera_now, max_clock_skew_s
        )
        self._realm = f"IP Camera({device_info.serial[-5:]})"
        self._digest_nonces: deque[str] = deque(maxlen=64)
        self._httpd = _HTTPServer((host, port), _Handler, self)
        self._thread: threading.Thread | None = None

    def __repr__(self) -> str:
        return f"OnvifServer(name={self.name!r}, url={self.device_service_url!r})"

    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self._httpd.server_address[1])

    @property
    def base_url(self) -> str:
        """http://host:port of the services."""
        return f"http://{self.host}:{self.port}"

    @property
    def device_service_url(self) -> str:
        """The ONVIF device service address."""
        return self.base_url + DEVICE_PATH

    @property
    def snapshot_uri(self) -> str:
        """What GetSnapshotUri answers."""
        return self._snapshot_uri or f"{self.base_url}{SNAPSHOT_PATH}?{PROFILE_TOKEN}"

    def camera_now(self) -> datetime:
        """The camera's clock: UTC shifted by the `clock_offset_s` fault."""
        return datetime.now(UTC) + timedelta(seconds=self.faults.clock_offset_s)

    def start(self) -> None:
        """Serve on a background thread (the socket is listening once this returns)."""
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            name=f"{self.name}-onvif",
            daemon=True,
        )
        self._thread.start()
        logger.info("%s: ONVIF services at %s", self.name, self.device_service_url)

    def stop(self) -> None:
        """Stop serving, close open connections and the socket."""
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join(timeout=5.0)
            self._thread = None
        self._httpd.close_connections()
        self._httpd.server_close()

    # --- dispatch -------------------------------------------------------------------------

    def handle_soap(self, path: str, body: bytes) -> tuple[int, str]:
        """Answer one SOAP request: (HTTP status, envelope text)."""
        try:
            root = ET.fromstring(body)
        except ET.ParseError as exc:
            fault = _sender(f"not well-formed XML: {exc}", "ter:WellFormed")
            return fault.http_status, fault.xml()
        header = root.find(f"{{{SOAP12_NS}}}Header")
        body_el = root.find(f"{{{SOAP12_NS}}}Body")
        if body_el is None or len(body_el) == 0:
            fault = _sender("no SOAP 1.2 Body", "ter:InvalidArgs")
            return fault.http_status, fault.xml()
        request = body_el[0]
        op = _local(request.tag)
        handler = self._operations().get((path, op))
        try:
            if op != "GetSystemDateAndTime":
                self._authenticate(op, header)
            if handler is None:
                raise _receiver(f"{op} not supported at {path}", "ter:ActionNotSupported")
            answer = handler(request)
        except SoapFault as fault:
            logger.debug("%s: %s -> fault %s", self.name, op, fault.reason)
            return fault.http_status, fault.xml()
        return 200, self._maybe_malform(answer)

    def _authenticate(self, op: str, header: ET.Element | None) -> None:
        created_el = None if header is None else header.find(f".//{{{WSU_NS}}}Created")
        created = None if created_el is None else created_el.text
        try:
            if self.faults.auth_fail:
                raise not_authorized("credentials refused (auth_fail)")
            self._verifier.verify(header)
        except SoapFault as fault:
            self.tokens_seen.append(TokenSeen(op, created, fault.reason))
            logger.info("%s: %s refused: %s", self.name, op, fault.reason)
            raise
        self.tokens_seen.append(TokenSeen(op, created, "accepted"))

    def _operations(self) -> dict[tuple[str, str], Callable[[ET.Element], str]]:
        return {
            (DEVICE_PATH, "GetSystemDateAndTime"): self._get_system_date_and_time,
            (DEVICE_PATH, "GetCapabilities"): self._get_capabilities,
            (DEVICE_PATH, "GetServices"): self._get_services,
            (DEVICE_PATH, "GetDeviceInformation"): self._get_device_information,
            (MEDIA_PATH, "GetProfiles"): self._get_profiles,
            (MEDIA_PATH, "GetStreamUri"): self._get_stream_uri,
            (MEDIA_PATH, "GetSnapshotUri"): self._get_snapshot_uri,
            (PTZ_PATH, "GetPresets"): self._ptz(self._get_presets),
            (PTZ_PATH, "GotoPreset"): self._ptz(self._goto_preset),
            (PTZ_PATH, "AbsoluteMove"): self._ptz(self._absolute_move),
            (PTZ_PATH, "GetStatus"): self._ptz(self._get_status),
        }

    def _ptz(self, op: Callable[[ET.Element], str]) -> Callable[[ET.Element], str]:
        def wrapped(request: ET.Element) -> str:
            if self.faults.ptz_fail:
                raise _receiver("PTZ device error (ptz_fail)", "ter:Action", "ter:PTZError")
            _check_profile(request)
            return op(request)

        return wrapped

    def _maybe_malform(self, answer: str) -> str:
        if self.malformed == "truncated":
            return answer[: len(answer) // 2]
        if self.malformed == "hollow":
            start = answer.index("<", len(tpl.ENVELOPE_OPEN))
            tag = answer[start + 1 : answer.index(">", start)].split()[0]
            return f"{tpl.ENVELOPE_OPEN}<{tag}></{tag}>{tpl.ENVELOPE_CLOSE}"
        return answer

    # --- device service -------------------------------------------------------------------

    def _get_system_date_and_time(self, _request: ET.Element) -> str:
        return tpl.system_date_and_time(self.camera_now())

    def _get_capabilities(self, request: ET.Element) -> str:
        category = (request.findtext(f"{{{DEVICE_NS}}}Category") or "All").strip()
        parts = tpl.capability_parts(self.base_url)
        if category != "All" and category not in parts:
            raise _receiver(
                f"no {category} capability", "ter:ActionNotSupported", "ter:NoSuchService"
            )
        chosen = parts.values() if category == "All" else [parts[category]]
        return tpl.capabilities(chosen)

    def _get_services(self, _request: ET.Element) -> str:
        if not self.get_services_supported:
            raise _receiver("GetServices not implemented", "ter:ActionNotSupported")
        return tpl.services(self.base_url)

    def _get_device_information(self, _request: ET.Element) -> str:
        return tpl.device_information(self.device_info)

    # --- media service --------------------------------------------------------------------

    def _get_profiles(self, _request: ET.Element) -> str:
        return tpl.envelope(
            f"<trt:GetProfilesResponse>{tpl.PROFILE_XML}</trt:GetProfilesResponse>\n"
        )

    def _get_stream_uri(self, request: ET.Element) -> str:
        _check_profile(request)
        return tpl.envelope(tpl.media_uri("GetStreamUriResponse", self.stream_uri_value, "PT60S"))

    def _get_snapshot_uri(self, request: ET.Element) -> str:
        _check_profile(request)
        return tpl.envelope(tpl.media_uri("GetSnapshotUriResponse", self.snapshot_uri, "PT0S"))

    # --- PTZ service ----------------------------------------------------------------------

    def _get_presets(self, _request: ET.Element) -> str:
        return tpl.presets(self.ptz.presets())

    def _goto_preset(self, request: ET.Element) -> str:
        token = (request.findtext(f"{{{PTZ_NS}}}PresetToken") or "").strip()
        try:
            self.ptz.goto_preset(token)
        except KeyError:
            raise _sender(f"no preset {token!r}", "ter:InvalidArgVal", "ter:NoToken") from None
        return tpl.envelope("<tptz:GotoPresetResponse></tptz:GotoPresetResponse>\n")

    def _absolute_move(self, request: ET.Element) -> str:
        position = request.find(f"{{{PTZ_NS}}}Position")
        if position is None:
            raise _sender("AbsoluteMove without Position", "ter:InvalidArgVal", "ter:NoEntity")
        now = self.ptz.position()
        pan_x, tilt_y, zoom_x = spaces.generic_from_position(tpl.clamped(now))
        pantilt = next((el for el in position if _local(el.tag) == "PanTilt"), None)
        zoom = next((el for el in position if _local(el.tag) == "Zoom"), None)
        try:
            if pantilt is not None:
                pan_x, tilt_y = float(pantilt.get("x", "")), float(pantilt.get("y", ""))
            if zoom is not None:
                zoom_x = float(zoom.get("x", ""))
            target = spaces.position_from_generic(pan_x, tilt_y, zoom_x)
        except ValueError as exc:
            raise _sender(
                f"position off range: {exc}", "ter:InvalidArgVal", "ter:InvalidPosition"
            ) from exc
        self.ptz.absolute_move(target)
        return tpl.envelope("<tptz:AbsoluteMoveResponse></tptz:AbsoluteMoveResponse>\n")

    def _get_status(self, _request: ET.Element) -> str:
        state = "MOVING" if self.ptz.reported_moving() else "IDLE"
        utc = self.camera_now().strftime("%Y-%m-%dT%H:%M:%SZ")
        return tpl.status(self.ptz.position(), state, utc)

    # --- snapshot over HTTP digest --------------------------------------------------------

    def handle_snapshot(self, authorization: str | None) -> tuple[int, dict[str, str], bytes]:
        """Answer GET /onvif-http/snapshot: (status, headers, body)."""
        if self.snapshot_jpeg is None:
            return 404, {"Content-Type": "text/plain"}, b"no snapshot source\n"
        if self.faults.auth_fail or not self._digest_ok(authorization):
            nonce = secrets.token_hex(16)
            self._digest_nonces.append(nonce)
            challenge = f'Digest realm="{self._realm}", qop="auth", nonce="{nonce}", stale="FALSE"'
            return 401, {"WWW-Authenticate": challenge, "Content-Type": "text/plain"}, b"401\n"
        return 200, {"Content-Type": "image/jpeg"}, self.snapshot_jpeg()

    def _digest_ok(self, authorization: str | None) -> bool:
        if not authorization or not authorization.startswith("Digest "):
            return False
        fields = dict(re.findall(r'(\w+)="?([^",]*)"?', authorization[7:]))
        need = ("username", "realm", "nonce", "uri", "response", "nc", "cnonce", "qop")
        if any(k not in fields for k in need) or fields["nonce"] not in self._digest_nonces:
            return False

        def md5(s: str) -> str:
            return hashlib.md5(s.encode("utf-8")).hexdigest()

        ha1 = md5(f"{self._username}:{self._realm}:{self._password}")
        ha2 = md5(f"GET:{fields['uri']}")
        expected = md5(
            f"{ha1}:{fields['nonce']}:{fields['nc']}:{fields['cnonce']}:{fields['qop']}:{ha2}"
        )
        return fields["username"] == self._username and hmac.compare_digest(
            expected, fields["response"]
        )


def _check_profile(request: ET.Element) -> None:
    token = next((el.text for el in request if _local(el.tag) == "ProfileToken"), None)
    if token is not None and token.strip() != PROFILE_TOKEN:
        raise _sender(f"no profile {token!r}", "ter:InvalidArgVal", "ter:NoProfile")


class _HTTPServer(QuietThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, address: tuple[str, int], handler: type, onvif: OnvifServer) -> None:
        self.onvif = onvif
        self._conns: set[socket.socket] = set()
        self._conns_lock = threading.Lock()
        super().__init__(address, handler)

    def process_request(self, request: socket.socket, client_address: tuple[str, int]) -> None:  # type: ignore[override]
        with self._conns_lock:
            self._conns.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request: socket.socket) -> None:  # type: ignore[override]
        with self._conns_lock:
            self._conns.discard(request)
        super().shutdown_request(request)

    def close_connections(self) -> None:
        with self._conns_lock:
            conns, self._conns = list(self._conns), set()
        for conn in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already closed by the peer


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: _HTTPServer
    server_version = "App-webs/"  # what Hikvision answers in its Server header
    sys_version = ""

    def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
        onvif = self.server.onvif
        length = int(self.headers.get("Content-Length") or 0)
        if length <= 0 or length > MAX_BODY_BYTES:
            self._send(411 if length <= 0 else 413, {"Content-Type": "text/plain"}, b"")
            return
        body = self.rfile.read(length)
        if onvif.faults.slow_response_s > 0:
            time.sleep(onvif.faults.slow_response_s)
        path = self.path.split("?", 1)[0]
        if path not in (DEVICE_PATH, MEDIA_PATH, PTZ_PATH):
            self._send(404, {"Content-Type": "text/plain"}, b"not found\n")
            return
        status, text = onvif.handle_soap(path, body)
        self._send(
            status, {"Content-Type": "application/soap+xml; charset=utf-8"}, text.encode("utf-8")
        )

    def do_GET(self) -> None:  # noqa: N802
        onvif = self.server.onvif
        if onvif.faults.slow_response_s > 0:
            time.sleep(onvif.faults.slow_response_s)
        if self.path.split("?", 1)[0] != SNAPSHOT_PATH:
            self._send(404, {"Content-Type": "text/plain"}, b"not found\n")
            return
        status, headers, body = onvif.handle_snapshot(self.headers.get("Authorization"))
        self._send(status, headers, body)

    def _send(self, status: int, headers: dict[str, str], body: bytes) -> None:
        try:
            self.send_response(status)
            for k, v in headers.items():
                self.send_header(k, v)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            logger.debug("%s: client left before the answer", self.server.onvif.name)
            self.close_connection = True

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        logger.debug("%s: %s %s", self.server.onvif.name, self.address_string(), format % args)
