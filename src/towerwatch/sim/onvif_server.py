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
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from xml.sax.saxutils import escape, quoteattr

from towerwatch.devices import onvif_spaces as spaces
from towerwatch.devices.base import DeviceInfo, PTZPosition
from towerwatch.sim.faults import Faults
from towerwatch.sim.ptz_model import SimulatedPTZ

logger = logging.getLogger(__name__)

SOAP12_NS = "http://www.w3.org/2003/05/soap-envelope"
WSSE_NS = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
WSU_NS = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"
DIGEST_TYPE_SUFFIX = "#PasswordDigest"
DEVICE_NS = "http://www.onvif.org/ver10/device/wsdl"
MEDIA_NS = "http://www.onvif.org/ver10/media/wsdl"
PTZ_NS = "http://www.onvif.org/ver20/ptz/wsdl"

DEVICE_PATH = "/onvif/device_service"
MEDIA_PATH = "/onvif/Media"
PTZ_PATH = "/onvif/PTZ"
SNAPSHOT_PATH = "/onvif-http/snapshot"
PROFILE_TOKEN = "Profile_1"
MAX_BODY_BYTES = 1 << 20
ZULU_CREATED = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d{1,9})?Z$")

DEFAULT_DEVICE_INFO = DeviceInfo(
    manufacturer="HIKVISION",
    model="DS-2DE4220IW-D",
    firmware="V5.5.0 build 170725",
    serial="DS-2DE4220IW-D20170823AAWR123456789",
    hardware_id="88",
)

# Hikvision's envelope opening, namespace list as in the GetProfiles capture.
_NAMESPACES = {
    "env": SOAP12_NS,
    "soapenc": "http://www.w3.org/2003/05/soap-encoding",
    "xsi": "http://www.w3.org/2001/XMLSchema-instance",
    "xs": "http://www.w3.org/2001/XMLSchema",
    "tt": "http://www.onvif.org/ver10/schema",
    "tds": DEVICE_NS,
    "trt": MEDIA_NS,
    "timg": "http://www.onvif.org/ver20/imaging/wsdl",
    "tev": "http://www.onvif.org/ver10/events/wsdl",
    "tptz": PTZ_NS,
    "tan": "http://www.onvif.org/ver20/analytics/wsdl",
    "ter": "http://www.onvif.org/ver10/error",
    "tns1": "http://www.onvif.org/ver10/topics",
    "tnshik": "http://www.hikvision.com/2011/event/topics",
    "hikwsd": "http://www.onvifext.com/onvif/ext/ver10/wsdl",
    "hikxsd": "http://www.onvifext.com/onvif/ext/ver10/schema",
    "tr2": "http://www.onvif.org/ver20/media/wsdl",
}
_ENVELOPE_OPEN = (
    '<?xml version="1.0" encoding="UTF-8"?>\n<env:Envelope '
    + " ".join(f'xmlns:{p}="{u}"' for p, u in _NAMESPACES.items())
    + "><env:Body>"
)
_ENVELOPE_CLOSE = "</env:Body>\n</env:Envelope>\n"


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
        inner = ""
        for sub in reversed(self.subcodes):
            inner = f"<env:Subcode><env:Value>{sub}</env:Value>{inner}</env:Subcode>"
        return (
            f"{_ENVELOPE_OPEN}<env:Fault><env:Code><env:Value>{self.code}</env:Value>{inner}"
            f'</env:Code><env:Reason><env:Text xml:lang="en">{escape(self.reason)}</env:Text>'
            f"</env:Reason></env:Fault>{_ENVELOPE_CLOSE}"
        )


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


def _f6(v: float) -> str:
    return f"{v:.6f}"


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
            start = answer.index("<", len(_ENVELOPE_OPEN))
            tag = answer[start + 1 : answer.index(">", start)].split()[0]
            return f"{_ENVELOPE_OPEN}<{tag}></{tag}>{_ENVELOPE_CLOSE}"
        return answer

    # --- device service -------------------------------------------------------------------

    def _get_system_date_and_time(self, _request: ET.Element) -> str:
        now = self.camera_now()

        def stamp(tag: str) -> str:
            return (
                f"<tt:{tag}><tt:Time><tt:Hour>{now.hour}</tt:Hour>\n<tt:Minute>{now.minute}"
                f"</tt:Minute>\n<tt:Second>{now.second}</tt:Second>\n</tt:Time>\n<tt:Date>"
                f"<tt:Year>{now.year}</tt:Year>\n<tt:Month>{now.month}</tt:Month>\n<tt:Day>"
                f"{now.day}</tt:Day>\n</tt:Date>\n</tt:{tag}>\n"
            )

        return _envelope(
            "<tds:GetSystemDateAndTimeResponse><tds:SystemDateAndTime>"
            "<tt:DateTimeType>Manual</tt:DateTimeType>\n"
            "<tt:DaylightSavings>false</tt:DaylightSavings>\n"
            "<tt:TimeZone><tt:TZ>CST-0:00:00</tt:TZ>\n</tt:TimeZone>\n"
            + stamp("UTCDateTime")
            + stamp("LocalDateTime")
            + "</tds:SystemDateAndTime>\n</tds:GetSystemDateAndTimeResponse>\n"
        )

    def _get_capabilities(self, request: ET.Element) -> str:
        category = (request.findtext(f"{{{DEVICE_NS}}}Category") or "All").strip()
        parts = {
            "Device": (
                f"<tt:Device><tt:XAddr>{self.base_url}{DEVICE_PATH}</tt:XAddr>\n"
                "<tt:Network><tt:IPFilter>true</tt:IPFilter>\n"
                "<tt:ZeroConfiguration>true</tt:ZeroConfiguration>\n"
                "<tt:IPVersion6>true</tt:IPVersion6>\n<tt:DynDNS>true</tt:DynDNS>\n"
                "</tt:Network>\n<tt:System><tt:DiscoveryResolve>false</tt:DiscoveryResolve>\n"
                "<tt:DiscoveryBye>true</tt:DiscoveryBye>\n"
                "<tt:RemoteDiscovery>false</tt:RemoteDiscovery>\n"
                "<tt:SystemBackup>false</tt:SystemBackup>\n"
                "<tt:SystemLogging>true</tt:SystemLogging>\n"
                "<tt:FirmwareUpgrade>true</tt:FirmwareUpgrade>\n"
                "<tt:SupportedVersions><tt:Major>2</tt:Major>\n<tt:Minor>60</tt:Minor>\n"
                "</tt:SupportedVersions>\n</tt:System>\n<tt:IO><tt:InputConnectors>1"
                "</tt:InputConnectors>\n<tt:RelayOutputs>1</tt:RelayOutputs>\n</tt:IO>\n"
                "<tt:Security><tt:TLS1.1>false</tt:TLS1.1>\n<tt:TLS1.2>false</tt:TLS1.2>\n"
                "<tt:OnboardKeyGeneration>false</tt:OnboardKeyGeneration>\n"
                "<tt:AccessPolicyConfig>false</tt:AccessPolicyConfig>\n"
                "<tt:X.509Token>false</tt:X.509Token>\n<tt:SAMLToken>false</tt:SAMLToken>\n"
                "<tt:KerberosToken>false</tt:KerberosToken>\n<tt:RELToken>false</tt:RELToken>\n"
                "</tt:Security>\n</tt:Device>\n"
            ),
            "Media": (
                f"<tt:Media><tt:XAddr>{self.base_url}{MEDIA_PATH}</tt:XAddr>\n"
                "<tt:StreamingCapabilities><tt:RTPMulticast>true</tt:RTPMulticast>\n"
                "<tt:RTP_TCP>true</tt:RTP_TCP>\n<tt:RTP_RTSP_TCP>true</tt:RTP_RTSP_TCP>\n"
                "</tt:StreamingCapabilities>\n</tt:Media>\n"
            ),
            "PTZ": f"<tt:PTZ><tt:XAddr>{self.base_url}{PTZ_PATH}</tt:XAddr>\n</tt:PTZ>\n",
        }
        if category != "All" and category not in parts:
            raise _receiver(
                f"no {category} capability", "ter:ActionNotSupported", "ter:NoSuchService"
            )
        chosen = parts.values() if category == "All" else [parts[category]]
        return _envelope(
            "<tds:GetCapabilitiesResponse><tds:Capabilities>"
            + "".join(chosen)
            + "</tds:Capabilities>\n</tds:GetCapabilitiesResponse>\n"
        )

    def _get_services(self, _request: ET.Element) -> str:
        if not self.get_services_supported:
            raise _receiver("GetServices not implemented", "ter:ActionNotSupported")
        services = [
            (DEVICE_NS, DEVICE_PATH, 17, 12),
            (MEDIA_NS, MEDIA_PATH, 17, 12),
            (PTZ_NS, PTZ_PATH, 17, 12),
        ]
        return _envelope(
            "<tds:GetServicesResponse>"
            + "".join(
                f"<tds:Service><tds:Namespace>{ns}</tds:Namespace>\n<tds:XAddr>{self.base_url}"
                f"{path}</tds:XAddr>\n<tds:Version><tt:Major>{major}</tt:Major>\n<tt:Minor>"
                f"{minor}</tt:Minor>\n</tds:Version>\n</tds:Service>\n"
                for ns, path, major, minor in services
            )
            + "</tds:GetServicesResponse>\n"
        )

    def _get_device_information(self, _request: ET.Element) -> str:
        d = self.device_info
        return _envelope(
            "<tds:GetDeviceInformationResponse>"
            f"<tds:Manufacturer>{escape(d.manufacturer)}</tds:Manufacturer>\n"
            f"<tds:Model>{escape(d.model)}</tds:Model>\n"
            f"<tds:FirmwareVersion>{escape(d.firmware)}</tds:FirmwareVersion>\n"
            f"<tds:SerialNumber>{escape(d.serial)}</tds:SerialNumber>\n"
            f"<tds:HardwareId>{escape(d.hardware_id)}</tds:HardwareId>\n"
            "</tds:GetDeviceInformationResponse>\n"
        )

    # --- media service --------------------------------------------------------------------

    def _get_profiles(self, _request: ET.Element) -> str:
        return _envelope(f"<trt:GetProfilesResponse>{_PROFILE_XML}</trt:GetProfilesResponse>\n")

    def _get_stream_uri(self, request: ET.Element) -> str:
        _check_profile(request)
        return _envelope(_media_uri("GetStreamUriResponse", self.stream_uri_value, "PT60S"))

    def _get_snapshot_uri(self, request: ET.Element) -> str:
        _check_profile(request)
        return _envelope(_media_uri("GetSnapshotUriResponse", self.snapshot_uri, "PT0S"))

    # --- PTZ service ----------------------------------------------------------------------

    def _get_presets(self, _request: ET.Element) -> str:
        items = "".join(
            f"<tptz:Preset token={quoteattr(p.id)}><tt:Name>{escape(p.name)}</tt:Name>\n"
            f"<tt:PTZPosition>{_vector_xml(p.position)}</tt:PTZPosition>\n</tptz:Preset>\n"
            for p in self.ptz.presets()
        )
        return _envelope(f"<tptz:GetPresetsResponse>{items}</tptz:GetPresetsResponse>\n")

    def _goto_preset(self, request: ET.Element) -> str:
        token = (request.findtext(f"{{{PTZ_NS}}}PresetToken") or "").strip()
        try:
            self.ptz.goto_preset(token)
        except KeyError:
            raise _sender(f"no preset {token!r}", "ter:InvalidArgVal", "ter:NoToken") from None
        return _envelope("<tptz:GotoPresetResponse></tptz:GotoPresetResponse>\n")

    def _absolute_move(self, request: ET.Element) -> str:
        position = request.find(f"{{{PTZ_NS}}}Position")
        if position is None:
            raise _sender("AbsoluteMove without Position", "ter:InvalidArgVal", "ter:NoEntity")
        now = self.ptz.position()
        pan_x, tilt_y, zoom_x = spaces.generic_from_position(_clamped(now))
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
        return _envelope("<tptz:AbsoluteMoveResponse></tptz:AbsoluteMoveResponse>\n")

    def _get_status(self, _request: ET.Element) -> str:
        state = "MOVING" if self.ptz.reported_moving() else "IDLE"
        utc = self.camera_now().strftime("%Y-%m-%dT%H:%M:%SZ")
        return _envelope(
            "<tptz:GetStatusResponse><tptz:PTZStatus><tt:Position>"
            f"{_vector_xml(self.ptz.position())}</tt:Position>\n"
            f"<tt:MoveStatus><tt:PanTilt>{state}</tt:PanTilt>\n<tt:Zoom>{state}</tt:Zoom>\n"
            f"</tt:MoveStatus>\n<tt:UtcTime>{utc}</tt:UtcTime>\n"
            "</tptz:PTZStatus>\n</tptz:GetStatusResponse>\n"
        )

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


def _envelope(body: str) -> str:
    return _ENVELOPE_OPEN + body + _ENVELOPE_CLOSE


def _check_profile(request: ET.Element) -> None:
    token = next((el.text for el in request if _local(el.tag) == "ProfileToken"), None)
    if token is not None and token.strip() != PROFILE_TOKEN:
        raise _sender(f"no profile {token!r}", "ter:InvalidArgVal", "ter:NoProfile")


def _clamped(p: PTZPosition) -> PTZPosition:
    """A pose clamped to the ranges the generic spaces cover."""
    tilt = min(max(p.tilt_deg, spaces.TILT_MIN_DEG), spaces.TILT_MAX_DEG)
    return PTZPosition(p.pan_deg, tilt, min(max(p.zoom, spaces.ZOOM_MIN), spaces.ZOOM_MAX))


def _vector_xml(p: PTZPosition) -> str:
    x, y, z = spaces.generic_from_position(_clamped(p))
    return (
        f'<tt:PanTilt x="{_f6(x)}" y="{_f6(y)}" space="{spaces.PANTILT_POSITION_SPACE}"/>\n'
        f'<tt:Zoom x="{_f6(z)}" space="{spaces.ZOOM_POSITION_SPACE}"/>\n'
    )


def _media_uri(response: str, uri: str, timeout: str) -> str:
    return (
        f"<trt:{response}><trt:MediaUri><tt:Uri>{escape(uri)}</tt:Uri>\n"
        "<tt:InvalidAfterConnect>false</tt:InvalidAfterConnect>\n"
        "<tt:InvalidAfterReboot>false</tt:InvalidAfterReboot>\n"
        f"<tt:Timeout>{timeout}</tt:Timeout>\n</trt:MediaUri>\n</trt:{response}>\n"
    )


def _analytics_module(name: str, kind: str, sens: str, layout: str) -> str:
    return (
        f'<tt:AnalyticsModule Name="{name}" Type="{kind}"><tt:Parameters>'
        f'<tt:SimpleItem Name="Sensitivity" Value="{sens}"/>\n{layout}'
        "</tt:Parameters>\n</tt:AnalyticsModule>\n"
    )


def _transform(name: str, sx: str, sy: str, field: list[tuple[str, str]]) -> str:
    points = "".join(f'<tt:Point x="{x}" y="{y}"/>\n' for x, y in field)
    return (
        f'<tt:ElementItem Name="{name}"><tt:Transformation>'
        '<tt:Translate x="-1.000000" y="-1.000000"/>\n'
        f'<tt:Scale x="{sx}" y="{sy}"/>\n</tt:Transformation>\n</tt:ElementItem>\n'
        '<tt:ElementItem Name="Field"><tt:PolygonConfiguration><tt:Polygon>'
        f"{points}</tt:Polygon>\n</tt:PolygonConfiguration>\n</tt:ElementItem>\n"
    )


_SQUARE = [("0", "0"), ("0", "1000"), ("1000", "1000"), ("1000", "0")]
_PAL = [("0", "0"), ("0", "576"), ("704", "576"), ("704", "0")]
_ZERO = [("0", "0")] * 4
_GENERIC = "http://www.onvif.org/ver10/tptz"

# Profile_1 as the Hikvision capture has it (including the encoding="H265" attribute beside
# <tt:Encoding>H264), plus the PTZConfiguration a dome adds.
_PROFILE_XML = (
    f'<trt:Profiles token="{PROFILE_TOKEN}" fixed="true"><tt:Name>mainStream</tt:Name>\n'
    '<tt:VideoSourceConfiguration token="VideoSourceToken"><tt:Name>VideoSourceConfig</tt:Name>\n'
    "<tt:UseCount>2</tt:UseCount>\n<tt:SourceToken>VideoSource_1</tt:SourceToken>\n"
    '<tt:Bounds x="0" y="0" width="1920" height="1080"></tt:Bounds>\n'
    "</tt:VideoSourceConfiguration>\n"
    '<tt:VideoEncoderConfiguration token="VideoEncoderToken_1" encoding="H265">'
    "<tt:Name>VideoEncoder_1</tt:Name>\n<tt:UseCount>1</tt:UseCount>\n"
    "<tt:Encoding>H264</tt:Encoding>\n<tt:Resolution><tt:Width>1920</tt:Width>\n"
    "<tt:Height>1080</tt:Height>\n</tt:Resolution>\n<tt:Quality>5.000000</tt:Quality>\n"
    "<tt:RateControl><tt:FrameRateLimit>10</tt:FrameRateLimit>\n"
    "<tt:EncodingInterval>1</tt:EncodingInterval>\n<tt:BitrateLimit>4096</tt:BitrateLimit>\n"
    "</tt:RateControl>\n<tt:H264><tt:GovLength>10</tt:GovLength>\n"
    "<tt:H264Profile>Main</tt:H264Profile>\n</tt:H264>\n"
    "<tt:Multicast><tt:Address><tt:Type>IPv4</tt:Type>\n"
    "<tt:IPv4Address>0.0.0.0</tt:IPv4Address>\n</tt:Address>\n<tt:Port>8860</tt:Port>\n"
    "<tt:TTL>128</tt:TTL>\n<tt:AutoStart>false</tt:AutoStart>\n</tt:Multicast>\n"
    "<tt:SessionTimeout>PT5S</tt:SessionTimeout>\n</tt:VideoEncoderConfiguration>\n"
    '<tt:VideoAnalyticsConfiguration token="VideoAnalyticsToken">'
    "<tt:Name>VideoAnalyticsName</tt:Name>\n<tt:UseCount>2</tt:UseCount>\n"
    "<tt:AnalyticsEngineConfiguration>"
    + _analytics_module(
        "MyCellMotionModule",
        "tt:CellMotionEngine",
        "80",
        '<tt:ElementItem Name="Layout"><tt:CellLayout Columns="22" Rows="18"><tt:Transformation>'
        '<tt:Translate x="-1.000000" y="-1.000000"/>\n<tt:Scale x="0.090909" y="0.111111"/>\n'
        "</tt:Transformation>\n</tt:CellLayout>\n</tt:ElementItem>\n",
    )
    + _analytics_module(
        "MyLineDetectorModule",
        "tt:LineDetectorEngine",
        "50",
        _transform("Layout", "0.002000", "0.002000", _SQUARE),
    )
    + _analytics_module(
        "MyFieldDetectorModule",
        "tt:FieldDetectorEngine",
        "50",
        _transform("Layout", "0.002000", "0.002000", _SQUARE),
    )
    + _analytics_module(
        "MyTamperDetecModule",
        "hikxsd:TamperEngine",
        "0",
        _transform("Transformation", "0.002841", "0.003472", _PAL),
    )
    + "</tt:AnalyticsEngineConfiguration>\n<tt:RuleEngineConfiguration>"
    '<tt:Rule Name="MyMotionDetectorRule" Type="tt:CellMotionDetector"><tt:Parameters>'
    '<tt:SimpleItem Name="MinCount" Value="5"/>\n'
    '<tt:SimpleItem Name="AlarmOnDelay" Value="1000"/>\n'
    '<tt:SimpleItem Name="AlarmOffDelay" Value="1000"/>\n'
    '<tt:SimpleItem Name="ActiveCells" Value="0P8A8A=="/>\n</tt:Parameters>\n</tt:Rule>\n'
    '<tt:Rule Name="MyTamperDetectorRule" Type="hikxsd:TamperDetector"><tt:Parameters>'
    '<tt:ElementItem Name="Field"><tt:PolygonConfiguration><tt:Polygon>'
    + "".join(f'<tt:Point x="{x}" y="{y}"/>\n' for x, y in _ZERO)
    + "</tt:Polygon>\n</tt:PolygonConfiguration>\n</tt:ElementItem>\n</tt:Parameters>\n"
    "</tt:Rule>\n</tt:RuleEngineConfiguration>\n</tt:VideoAnalyticsConfiguration>\n"
    '<tt:PTZConfiguration token="PTZToken"><tt:Name>PTZ</tt:Name>\n'
    "<tt:UseCount>1</tt:UseCount>\n<tt:NodeToken>PTZNODETOKEN</tt:NodeToken>\n"
    f"<tt:DefaultAbsolutePantTiltPositionSpace>{spaces.PANTILT_POSITION_SPACE}"
    "</tt:DefaultAbsolutePantTiltPositionSpace>\n"
    f"<tt:DefaultAbsoluteZoomPositionSpace>{spaces.ZOOM_POSITION_SPACE}"
    "</tt:DefaultAbsoluteZoomPositionSpace>\n"
    f"<tt:DefaultRelativePanTiltTranslationSpace>{_GENERIC}/PanTiltSpaces/"
    "TranslationGenericSpace</tt:DefaultRelativePanTiltTranslationSpace>\n"
    f"<tt:DefaultRelativeZoomTranslationSpace>{_GENERIC}/ZoomSpaces/TranslationGenericSpace"
    "</tt:DefaultRelativeZoomTranslationSpace>\n"
    f"<tt:DefaultContinuousPanTiltVelocitySpace>{_GENERIC}/PanTiltSpaces/VelocityGenericSpace"
    "</tt:DefaultContinuousPanTiltVelocitySpace>\n"
    f"<tt:DefaultContinuousZoomVelocitySpace>{_GENERIC}/ZoomSpaces/VelocityGenericSpace"
    "</tt:DefaultContinuousZoomVelocitySpace>\n"
    f'<tt:DefaultPTZSpeed><tt:PanTilt x="0.100000" y="0.100000" space="{_GENERIC}/PanTiltSpaces/'
    'GenericSpeedSpace"/>\n'
    f'<tt:Zoom x="1.000000" space="{_GENERIC}/ZoomSpaces/ZoomGenericSpeedSpace"/>\n'
    "</tt:DefaultPTZSpeed>\n<tt:DefaultPTZTimeout>PT300S</tt:DefaultPTZTimeout>\n"
    f"<tt:PanTiltLimits><tt:Range><tt:URI>{spaces.PANTILT_POSITION_SPACE}</tt:URI>\n"
    "<tt:XRange><tt:Min>-1.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:XRange>\n"
    "<tt:YRange><tt:Min>-1.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:YRange>\n"
    "</tt:Range>\n</tt:PanTiltLimits>\n"
    f"<tt:ZoomLimits><tt:Range><tt:URI>{spaces.ZOOM_POSITION_SPACE}</tt:URI>\n"
    "<tt:XRange><tt:Min>0.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:XRange>\n"
    "</tt:Range>\n</tt:ZoomLimits>\n</tt:PTZConfiguration>\n"
    "<tt:Extension></tt:Extension>\n</trt:Profiles>\n"
)


class _HTTPServer(ThreadingHTTPServer):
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
