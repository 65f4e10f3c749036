"""Hikvision ISAPI adapter: requests with HTTP digest auth, XML turned into devices.base types.

Wire units: `azimuth` = pan_deg * 10 (0..3600, clockwise), `elevation` = tilt_deg * 10 (positive
looking down), `absoluteZoom` = zoom * 10, all integers (so positions come back to 0.1°).
Namespaces differ between firmware (hikvision.com/ver20, isapi.org/ver20, none), so every
document is read by local element names. Error answers are `<ResponseStatus>` documents, with
an HTTP error status or, on some firmware, with HTTP 200; both are mapped onto devices.errors.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta, timezone
from typing import Any
from urllib.parse import urlsplit

import requests
import urllib3.exceptions
from requests.auth import HTTPDigestAuth

from towerwatch.devices.base import DeviceInfo, Preset, PTZPosition, PTZStatus
from towerwatch.devices.errors import (
    AuthFailed,
    DeviceError,
    DeviceRefused,
    DeviceTimeout,
    MalformedResponse,
    NotSupported,
    Unreachable,
)

logger = logging.getLogger(__name__)

DEFAULT_RTSP_PORT = 554
SPECIAL_PRESETS = range(33, 106)  # Hikvision built-in commands (94 reboots the dome)
MAX_PRESET_ID = 300
MAX_XML_BYTES = 1 << 20
MAX_JPEG_BYTES = 16 << 20
_NOT_SUPPORTED = {"notsupport", "methodnotallowed", "notfound"}
_AUTH_REFUSED = {"badauthorization", "lowprivilege", "insufficientpermission", "userlocked"}
_BROKEN_BODY = (requests.exceptions.ChunkedEncodingError, requests.exceptions.ContentDecodingError)
_POSIX_TZ = re.compile(r"^[A-Za-z]*\s*([+-]?)(\d{1,2})(?::(\d{2}))?(?::(\d{2}))?")


@dataclass(frozen=True)
class ResponseStatus:
    """An ISAPI <ResponseStatus>: statusCode 1 is success."""

    status_code: int
    status_string: str
    sub_status: str
    request_url: str = ""
    error_msg: str = ""


# ---- XML reading (pure functions, tested on hand-written samples) ---------------------------


def local_name(tag: str) -> str:
    """An element tag without its {namespace} or prefix.

    >>> local_name("{http://www.isapi.org/ver20/XMLSchema}azimuth"), local_name("azimuth")
    ('azimuth', 'azimuth')
    """
    return tag.rsplit("}", 1)[-1].rsplit(":", 1)[-1]


def parse_xml(body: bytes | str, camera: str) -> ET.Element:
    """Parse a camera's XML answer and strip every namespace; MalformedResponse if broken."""
    text = body.decode("utf-8", errors="replace") if isinstance(body, bytes) else body
    head = text.lstrip("\ufeff \t\r\n")[:512].lower()
    if not head.startswith("<"):
        raise MalformedResponse(camera, f"answer is not XML (starts with {text[:20]!r})")
    if "<!doctype" in head or "<!entity" in text.lower():
        raise MalformedResponse(camera, "answer is an HTML page or carries a DTD, not ISAPI XML")
    try:
        root = ET.fromstring(body)
    except ET.ParseError as exc:
        raise MalformedResponse(camera, f"unparsable XML: {exc}") from None
    for el in root.iter():
        el.tag = local_name(el.tag)
    if root.tag.lower() == "html":
        raise MalformedResponse(camera, "answer is an HTML page, not ISAPI XML")
    return root


def _child(el: ET.Element, name: str) -> ET.Element | None:
    return next((c for c in el if c.tag == name), None)


def _text(el: ET.Element, camera: str, *path: str, default: str | None = None) -> str:
    node: ET.Element | None = el
    for name in path:
        node = _child(node, name) if node is not None else None
    if node is None or node.text is None or not node.text.strip():
        if default is not None:
            return default
        raise MalformedResponse(camera, f"<{el.tag}> lacks {'/'.join(path)}")
    return node.text.strip()


def _number(el: ET.Element, camera: str, *path: str) -> float:
    raw = _text(el, camera, *path)
    try:
        value = float(raw)
    except ValueError:
        raise MalformedResponse(camera, f"{'/'.join(path)} is not a number: {raw[:20]!r}") from None
    if not math.isfinite(value):
        raise MalformedResponse(camera, f"{'/'.join(path)} is not finite: {raw[:20]!r}")
    return value


def _expect_root(root: ET.Element, camera: str, name: str) -> None:
    if root.tag != name:
        raise MalformedResponse(camera, f"expected <{name}>, got <{root.tag}>")


def position_from_absolute_high(el: ET.Element, camera: str) -> PTZPosition:
    """Dome pose from an <AbsoluteHigh> element (tenths of a degree, zoom x10)."""
    return PTZPosition(
        pan_deg=(_number(el, camera, "azimuth") / 10.0) % 360.0,
        tilt_deg=_number(el, camera, "elevation") / 10.0,
        zoom=_number(el, camera, "absoluteZoom") / 10.0,
    )


def parse_response_status(root: ET.Element) -> ResponseStatus | None:
    """The <ResponseStatus> of a stripped document, or None if it is another document."""
    if root.tag != "ResponseStatus":
        return None
    raw = _text(root, "", "statusCode", default="0")
    return ResponseStatus(
        status_code=int(raw) if raw.isdigit() else 0,
        status_string=_text(root, "", "statusString", default=""),
        sub_status=_text(root, "", "subStatusCode", default=""),
        request_url=_text(root, "", "requestURL", default=""),
        error_msg=_text(root, "", "errorMsg", default=""),
    )


def parse_ptz_status(body: bytes | str, camera: str) -> PTZStatus:
    """PTZStatus from GET .../status; ISAPI reports no move state, so `moving` is None."""
    root = parse_xml(body, camera)
    _expect_root(root, camera, "PTZStatus")
    high = _child(root, "AbsoluteHigh")
    if high is None:
        raise MalformedResponse(camera, "<PTZStatus> lacks AbsoluteHigh")
    return PTZStatus(position=position_from_absolute_high(high, camera), moving=None)


def parse_presets(body: bytes | str, camera: str) -> list[Preset]:
    """Presets from GET .../presets (disabled slots left out; pose only where reported)."""
    root = parse_xml(body, camera)
    _expect_root(root, camera, "PTZPresetList")
    out = []
    for p in root:
        if p.tag != "PTZPreset":
            continue
        if _text(p, camera, "enabled", default="true").lower() == "false":
            continue
        high = _child(p, "AbsoluteHigh")
        pose = position_from_absolute_high(high, camera) if high is not None else None
        out.append(Preset(_text(p, camera, "id"), _text(p, camera, "presetName", default=""), pose))
    return out


def parse_device_info(body: bytes | str, camera: str) -> DeviceInfo:
    """DeviceInfo from GET /ISAPI/System/deviceInfo (firmware as 'V5.5.0 build 170725')."""
    root = parse_xml(body, camera)
    _expect_root(root, camera, "DeviceInfo")
    firmware = _text(root, camera, "firmwareVersion")
    released = _text(root, camera, "firmwareReleasedDate", default="")
    return DeviceInfo(
        manufacturer=_text(root, camera, "manufacturer", default="Hikvision"),
        model=_text(root, camera, "model"),
        firmware=f"{firmware} {released}".strip(),
        serial=_text(root, camera, "serialNumber"),
        hardware_id=_text(root, camera, "hardwareVersion", default=""),
    )


def posix_tz_offset_s(tz: str) -> int | None:
    """UTC offset in seconds of Hikvision's POSIX-inverted timeZone ('CST-8:00:00' is +8 h).

    >>> posix_tz_offset_s("CST-8:00:00"), posix_tz_offset_s("CST+5:30:00"), posix_tz_offset_s("")
    (28800, -19800, None)
    """
    m = _POSIX_TZ.match(tz.strip())
    if not m:
        return None
    sign, h, mnt, s = m.groups()
    seconds = int(h) * 3600 + int(mnt or 0) * 60 + int(s or 0)
    return seconds if sign == "-" else -seconds


def parse_camera_time(body: bytes | str, camera: str) -> datetime:
    """The camera's clock as aware UTC from GET /ISAPI/System/time.

    localTime carries its offset on most firmware; a naive localTime is read in the POSIX
    timeZone (DST rules ignored), and as UTC if there is none.
    """
    root = parse_xml(body, camera)
    _expect_root(root, camera, "Time")
    raw = _text(root, camera, "localTime")
    try:
        stamp = datetime.fromisoformat(raw)
    except ValueError:
        raise MalformedResponse(camera, f"localTime is not ISO 8601: {raw[:40]!r}") from None
    if stamp.tzinfo is None:
        offset_s = posix_tz_offset_s(_text(root, camera, "timeZone", default=""))
        stamp = stamp.replace(tzinfo=timezone(timedelta(seconds=offset_s or 0)))
    return stamp.astimezone(UTC)


def parse_rtsp_port(body: bytes | str, camera: str) -> int:
    """The RTSP port from GET /ISAPI/Security/adminAccesses."""
    root = parse_xml(body, camera)
    _expect_root(root, camera, "AdminAccessProtocolList")
    for proto in root:
        if _text(proto, camera, "protocol", default="").upper() == "RTSP":
            return int(_number(proto, camera, "portNo"))
    raise MalformedResponse(camera, "adminAccesses lists no RTSP port")


def absolute_high_xml(position: PTZPosition) -> bytes:
    """PUT .../absolute body: no namespace, elements in firmware order."""
    for v in (position.pan_deg, position.tilt_deg, position.zoom):
        if not math.isfinite(v):
            raise ValueError(f"position must be finite, got {position}")
    az = round(position.pan_deg % 360.0 * 10.0) % 3600
    el = round(position.tilt_deg * 10.0)
    zoom = round(position.zoom * 10.0)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<PTZData><AbsoluteHigh>'
        f"<elevation>{el}</elevation><azimuth>{az}</azimuth><absoluteZoom>{zoom}</absoluteZoom>"
        "</AbsoluteHigh></PTZData>"
    ).encode()


def error_from_status(camera: str, where: str, status: ResponseStatus) -> DeviceError:
    """The typed error for a failed <ResponseStatus>."""
    sub = status.sub_status.lower()
    text = f"{where}: {status.status_string or 'error'} ({status.status_code}/{status.sub_status})"
    if sub in _NOT_SUPPORTED:
        return NotSupported(camera, text)
    if sub in _AUTH_REFUSED:
        return AuthFailed(camera, text)
    return DeviceRefused(camera, text, str(status.status_code), status.sub_status)


# ---- the adapter ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Answer:
    status: int
    content_type: str
    content: bytes


class IsapiCamera:
    """One Hikvision dome over ISAPI; implements devices.base.PTZCamera.

    Calls are serialised per camera (domes dislike concurrent PTZ requests); each has a
    connect timeout, a read timeout and an overall deadline for the body.
    """

    def __init__(
        self,
        name: str,
        base_url: str,
        username: str,
        password: Any,
        *,
        connect_timeout_s: float = 3.0,
        read_timeout_s: float = 5.0,
        snapshot_read_timeout_s: float = 10.0,
        max_clock_offset_s: float = 5.0,
        channel: int = 1,
        stream_id: int = 101,
        allow_special_presets: bool = False,
    ) -> None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"{name}: base_url must be http(s)://host[:port], got {base_url!r}")
        if parts.username or parts.password:
            raise ValueError(f"{name}: base_url must not carry credentials")
        secret = password.get_secret_value() if hasattr(password, "get_secret_value") else password
        self.name = name
        self.base_url = base_url.rstrip("/")
        self._host = parts.hostname
        self._connect_s = connect_timeout_s
        self._read_s = read_timeout_s
        self._snapshot_read_s = snapshot_read_timeout_s
        self._max_offset_s = max_clock_offset_s
        self._channel = channel
        self._stream_id = stream_id
        self._allow_special = allow_special_presets
        self._secret = str(secret)
        self._session = requests.Session()
        self._session.trust_env = False  # no proxies or .netrc from the environment
        self._session.auth = HTTPDigestAuth(username, self._secret)
        self._session.headers["Accept"] = "application/xml, image/jpeg"
        self._lock = threading.Lock()
        self._clock_offset_s: float | None = None

    def __repr__(self) -> str:
        return f"IsapiCamera(name={self.name!r}, base_url={self.base_url!r})"

    def close(self) -> None:
        """Close pooled connections."""
        self._session.close()

    def __enter__(self) -> IsapiCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- PTZCamera ----

    def device_info(self) -> DeviceInfo:
        """Manufacturer, model, firmware, serial from /ISAPI/System/deviceInfo."""
        return parse_device_info(self._xml("GET", "/ISAPI/System/deviceInfo"), self.name)

    def clock_utc(self) -> datetime:
        """The camera's clock (aware UTC); records the offset and warns when it is large."""
        return self._read_clock()[0]

    @property
    def clock_offset_s(self) -> float | None:
        """Camera clock minus local UTC at the last clock read, seconds (±1 s resolution)."""
        return self._clock_offset_s

    def measure_clock_offset_s(self) -> float:
        """Read the camera clock now and return its offset from local UTC, seconds."""
        return self._read_clock()[1]

    def _read_clock(self) -> tuple[datetime, float]:
        t0 = time.time()
        body = self._xml("GET", "/ISAPI/System/time")
        t1 = time.time()
        camera_utc = parse_camera_time(body, self.name)
        offset_s = camera_utc.timestamp() - 0.5 * (t0 + t1)
        self._clock_offset_s = offset_s
        if abs(offset_s) > self._max_offset_s:
            logger.warning(
                "%s: camera clock is %.1f s off UTC (limit %.1f s); its timestamps are wrong",
                self.name,
                offset_s,
                self._max_offset_s,
            )
        return camera_utc, offset_s

    def presets(self) -> list[Preset]:
        """Stored presets."""
        return parse_presets(self._xml("GET", self._ptz("presets")), self.name)

    def goto_preset(self, preset_id: str) -> None:
        """Start moving to a stored preset (1..300; Hikvision's command presets are refused)."""
        text = str(preset_id).strip()
        if not text.isdigit() or not 1 <= int(text) <= MAX_PRESET_ID:
            raise ValueError(f"{self.name}: ISAPI preset ids are 1..{MAX_PRESET_ID}, got {text!r}")
        if int(text) in SPECIAL_PRESETS and not self._allow_special:
            raise ValueError(
                f"{self.name}: preset {text} is a Hikvision command (33..105), not a stored pose"
            )
        self._xml("PUT", self._ptz(f"presets/{int(text)}/goto"), body=b"")

    def absolute_move(self, position: PTZPosition) -> None:
        """Start moving to an absolute pose."""
        self._xml("PUT", self._ptz("absolute"), body=absolute_high_xml(position))

    def status(self) -> PTZStatus:
        """Current pose (0.1° resolution); move state unknown (ISAPI does not report it)."""
        return parse_ptz_status(self._xml("GET", self._ptz("status")), self.name)

    def snapshot_jpeg(self) -> bytes:
        """One JPEG still of the main stream."""
        path = f"/ISAPI/Streaming/channels/{self._stream_id}/picture"
        answer = self._call("GET", path, read_s=self._snapshot_read_s, max_bytes=MAX_JPEG_BYTES)
        self._raise_for_answer("GET", path, answer)
        if not answer.content.startswith(b"\xff\xd8"):
            raise MalformedResponse(self.name, f"GET {path}: answer is not a JPEG")
        return answer.content

    def stream_uri(self) -> str:
        """rtsp://host:port/Streaming/Channels/<id>, the port read from adminAccesses."""
        try:
            body = self._xml("GET", "/ISAPI/Security/adminAccesses")
            port = parse_rtsp_port(body, self.name)
        except NotSupported:
            logger.debug("%s: no adminAccesses; RTSP port %d", self.name, DEFAULT_RTSP_PORT)
            port = DEFAULT_RTSP_PORT
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"rtsp://{host}:{port}/Streaming/Channels/{self._stream_id}"

    # ---- transport ----

    def _ptz(self, tail: str) -> str:
        return f"/ISAPI/PTZCtrl/channels/{self._channel}/{tail}"

    def _xml(self, method: str, path: str, body: bytes | None = None) -> bytes:
        """Do a call whose answer is XML; raise the typed error for any failure status."""
        answer = self._call(method, path, body=body)
        self._raise_for_answer(method, path, answer)
        if method != "GET" and answer.content.strip():
            parse_xml(answer.content, self.name)  # a PUT's ResponseStatus must parse too
        return answer.content

    def _call(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        read_s: float | None = None,
        max_bytes: int = MAX_XML_BYTES,
    ) -> _Answer:
        read_s = self._read_s if read_s is None else read_s
        headers = {"Content-Type": 'application/xml; charset="UTF-8"'} if body is not None else {}
        t0 = time.monotonic()
        deadline = t0 + self._connect_s + read_s
        with self._lock:
            try:
                resp = self._session.request(
                    method,
                    self.base_url + path,
                    data=body,
                    headers=headers,
                    timeout=(self._connect_s, read_s),
                    stream=True,
                    allow_redirects=False,
                )
                try:
                    content = self._read_body(resp, method, path, deadline, max_bytes)
                finally:
                    resp.close()
            except requests.RequestException as exc:
                raise self._transport_error(exc, method, path, read_s) from exc
        logger.debug(
            "%s: %s %s -> HTTP %d, %d bytes in %.0f ms",
            self.name,
            method,
            path,
            resp.status_code,
            len(content),
            1000.0 * (time.monotonic() - t0),
        )
        return _Answer(resp.status_code, resp.headers.get("Content-Type", ""), content)

    def _read_body(
        self, resp: requests.Response, method: str, path: str, deadline: float, max_bytes: int
    ) -> bytes:
        chunks: list[bytes] = []
        size = 0
        for chunk in resp.iter_content(64 * 1024):
            chunks.append(chunk)
            size += len(chunk)
            if size > max_bytes:
                raise MalformedResponse(self.name, f"{method} {path}: answer over {max_bytes} B")
            if time.monotonic() > deadline:
                raise DeviceTimeout(
                    self.name, f"{method} {path}: answer still arriving at deadline"
                )
        return b"".join(chunks)

    def _transport_error(
        self, exc: requests.RequestException, method: str, path: str, read_s: float
    ) -> DeviceError:
        where = f"{method} {path}"
        if isinstance(exc, requests.ConnectTimeout):
            return Unreachable(self.name, f"{where}: no connection within {self._connect_s:g} s")
        read_timeout = isinstance(exc, requests.Timeout) or any(
            isinstance(a, urllib3.exceptions.ReadTimeoutError) for a in exc.args
        )
        if read_timeout:
            return DeviceTimeout(self.name, f"{where}: no answer within {read_s:g} s")
        if isinstance(exc, _BROKEN_BODY):
            return MalformedResponse(self.name, f"{where}: broken HTTP body ({type(exc).__name__})")
        if isinstance(exc, requests.ConnectionError):
            return Unreachable(self.name, f"{where}: {self._redact(str(exc))}")
        return DeviceError(self.name, f"{where}: {type(exc).__name__}: {self._redact(str(exc))}")

    def _redact(self, text: str) -> str:
        return text.replace(self._secret, "***") if self._secret else text

    def _raise_for_answer(self, method: str, path: str, answer: _Answer) -> None:
        where = f"{method} {path}"
        if answer.status == 401:
            raise AuthFailed(self.name, f"{where}: HTTP 401, digest credentials refused")
        status = None
        if answer.content.lstrip()[:1] == b"<" and "html" not in answer.content_type.lower():
            try:
                status = parse_response_status(parse_xml(answer.content, self.name))
            except MalformedResponse:
                if 200 <= answer.status < 300:
                    raise
        if status is not None and status.status_code != 1:
            raise error_from_status(self.name, f"{where}: HTTP {answer.status}", status)
        if 200 <= answer.status < 300:
            if "html" in answer.content_type.lower():
                raise MalformedResponse(self.name, f"{where}: HTML page instead of ISAPI XML")
            return
        if answer.status in (404, 405, 501):
            raise NotSupported(self.name, f"{where}: HTTP {answer.status}")
        raise DeviceRefused(self.name, f"{where}: HTTP {answer.status}", str(answer.status))
