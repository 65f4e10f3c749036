"""The ONVIF adapter: a Hikvision dome's PTZ over ONVIF, offered as the synchronous PTZCamera.

Built on onvif-zeep-async (see docs/onvif_client_choice.md): its coroutines run on a private
event loop on a dedicated thread and every call waits at most `timeout_s`. On connect the
library reads GetSystemDateAndTime without auth and shifts its WS-Security Created
timestamps by the camera's clock offset (`adjust_time`), then finds the media and PTZ
services with GetServices, falling back to GetCapabilities on firmware that lacks it. zeep
answers become devices.base dataclasses in the `*_from_reply` helpers, and the library's
failures become devices.errors exceptions in `device_error`.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any, TypeVar
from urllib.parse import urlsplit, urlunsplit

import aiohttp
import lxml.etree
import zeep.exceptions

from towerwatch.devices import onvif_spaces as spaces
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


def _import_onvif_quietly() -> Any:
    """Import the `onvif` package without its import-time logging.basicConfig taking effect."""
    root = logging.getLogger()
    guard = None if root.handlers else logging.NullHandler()
    if guard is not None:
        root.addHandler(guard)  # basicConfig() does nothing while root has a handler
    try:
        import onvif
        import onvif.exceptions
    finally:
        if guard is not None:
            root.removeHandler(guard)
    return onvif


_onvif = _import_onvif_quietly()
ONVIFCamera = _onvif.ONVIFCamera
ONVIFError = _onvif.exceptions.ONVIFError
ONVIFAuthError = _onvif.exceptions.ONVIFAuthError
ONVIFTimeoutError = _onvif.exceptions.ONVIFTimeoutError

logger = logging.getLogger(__name__)

PTZ_NS = "http://www.onvif.org/ver20/ptz/wsdl"
MEDIA_NS = "http://www.onvif.org/ver10/media/wsdl"
JPEG_SOI = b"\xff\xd8"


class _Malformed(Exception):
    """An answer lacks what the adapter needs (raised by the *_from_reply helpers)."""


class _Refused(Exception):
    """A non-SOAP refusal (an HTTP status) to report as DeviceRefused."""

    def __init__(self, message: str, status: str) -> None:
        self.status = status
        super().__init__(message)


# Every failure the library, zeep, aiohttp or our parsing may raise for a camera call; each
# becomes a devices.errors exception in device_error(). Anything else is a bug and propagates.
EXPECTED_ERRORS: tuple[type[BaseException], ...] = (
    ONVIFError,
    zeep.exceptions.Error,
    aiohttp.ClientError,
    lxml.etree.LxmlError,
    TimeoutError,
    OSError,
    _Malformed,
    _Refused,
)

_T = TypeVar("_T")


def device_error(camera: str, operation: str, err: BaseException) -> DeviceError:
    """The devices.errors exception for a failure in `EXPECTED_ERRORS` (never with secrets)."""
    cause = err
    while isinstance(cause, ONVIFError) and isinstance(cause.__cause__, Exception):
        cause = cause.__cause__  # the library wraps the real error
    what = f"{operation}: {type(cause).__name__}: {_short(cause)}"
    if isinstance(cause, TimeoutError | ONVIFTimeoutError):
        return DeviceTimeout(camera, f"{operation}: no answer in time")
    if isinstance(cause, zeep.exceptions.Fault):
        subcodes = [_local(q) for q in (cause.subcodes or [])]
        if "NotAuthorized" in subcodes:
            return AuthFailed(camera, f"{operation}: camera refused the credentials")
        if "ActionNotSupported" in subcodes:
            return NotSupported(camera, f"{operation}: not supported ({cause.message})")
        return DeviceRefused(
            camera,
            f"{operation}: SOAP fault {cause.message}",
            status_code=_local(cause.code) if cause.code else None,
            sub_status=subcodes[-1] if subcodes else None,
        )
    if isinstance(cause, _Refused):
        return DeviceRefused(camera, f"{operation}: {cause}", status_code=cause.status)
    if isinstance(cause, ONVIFAuthError):
        return AuthFailed(camera, f"{operation}: camera refused the credentials")
    if isinstance(cause, zeep.exceptions.TransportError):
        if cause.status_code == 401:
            return AuthFailed(camera, f"{operation}: HTTP 401")
        if cause.content:
            return MalformedResponse(camera, f"{operation}: answer is not valid XML")
        if cause.status_code in (404, 405, 501):
            return NotSupported(camera, f"{operation}: HTTP {cause.status_code}")
        return DeviceRefused(camera, what, status_code=str(cause.status_code))
    if isinstance(
        cause, zeep.exceptions.XMLSyntaxError | zeep.exceptions.XMLParseError | lxml.etree.LxmlError
    ):
        return MalformedResponse(camera, f"{operation}: answer is not valid XML")
    if isinstance(cause, zeep.exceptions.Error | _Malformed):
        return MalformedResponse(camera, what)
    if isinstance(cause, aiohttp.ClientError | OSError):
        return Unreachable(camera, what)
    return DeviceError(camera, what)


# --- zeep answers -> dataclasses ------------------------------------------------------------


def _need(obj: Any, *path: str) -> Any:
    """obj.path[0].path[1]...; _Malformed names the first missing element."""
    for name in path:
        obj = getattr(obj, name, None)
        if obj is None:
            raise _Malformed(f"answer lacks {name}")
    return obj


def info_from_reply(reply: Any) -> DeviceInfo:
    """DeviceInfo from a GetDeviceInformationResponse."""
    return DeviceInfo(
        manufacturer=str(_need(reply, "Manufacturer")),
        model=str(_need(reply, "Model")),
        firmware=str(getattr(reply, "FirmwareVersion", "") or ""),
        serial=str(getattr(reply, "SerialNumber", "") or ""),
        hardware_id=str(getattr(reply, "HardwareId", "") or ""),
    )


def clock_from_reply(reply: Any) -> datetime:
    """The camera's UTC clock from a GetSystemDateAndTimeResponse (SystemDateAndTime)."""
    utc = _need(reply, "UTCDateTime")
    d, t = _need(utc, "Date"), _need(utc, "Time")
    try:
        return datetime(
            int(d.Year), int(d.Month), int(d.Day), int(t.Hour), int(t.Minute), int(t.Second),
            tzinfo=UTC,
        )  # fmt: skip
    except (TypeError, ValueError) as exc:
        raise _Malformed(f"bad UTCDateTime: {exc}") from exc


def position_from_vector(vector: Any) -> PTZPosition:
    """A dome pose from a PTZVector (PanTilt x, y and Zoom x in the generic spaces)."""
    pantilt = _need(vector, "PanTilt")
    zoom = getattr(vector, "Zoom", None)
    try:
        return spaces.position_from_generic(
            float(pantilt.x), float(pantilt.y), 0.0 if zoom is None else float(zoom.x)
        )
    except (TypeError, ValueError) as exc:
        raise _Malformed(f"bad PTZ position: {exc}") from exc


def status_from_reply(reply: Any) -> PTZStatus:
    """PTZStatus from a GetStatusResponse (PTZStatus); moving is None without MoveStatus."""
    position = position_from_vector(_need(reply, "Position"))
    move = getattr(reply, "MoveStatus", None)
    moving = None
    if move is not None:
        states = [str(s).upper() for s in (move.PanTilt, move.Zoom) if s is not None]
        moving = any(s == "MOVING" for s in states) if states else None
    utc = getattr(reply, "UtcTime", None)
    if isinstance(utc, datetime) and utc.tzinfo is None:
        utc = utc.replace(tzinfo=UTC)
    return PTZStatus(position, moving, utc if isinstance(utc, datetime) else None)


def presets_from_reply(reply: Any) -> list[Preset]:
    """Presets from a GetPresetsResponse; a position off the generic ranges becomes None."""
    presets = []
    for p in reply or []:
        token = getattr(p, "token", None)
        if not token:
            raise _Malformed("preset without token")
        position = None
        vector = getattr(p, "PTZPosition", None)
        if vector is not None:
            try:
                position = position_from_vector(vector)
            except _Malformed:
                position = None
        presets.append(Preset(str(token), str(getattr(p, "Name", None) or token), position))
    return presets


def uri_from_reply(reply: Any) -> str:
    """The URI of a GetStreamUri/GetSnapshotUri answer, '&amp;' unescaped, credentials dropped."""
    uri = getattr(reply, "Uri", None)
    if uri is None:
        uri = _need(reply, "MediaUri", "Uri")
    uri = str(uri).strip().replace("&amp;", "&")  # some firmware escapes twice
    parts = urlsplit(uri)
    if not parts.scheme or not parts.hostname:
        raise _Malformed("URI without scheme or host")
    if "@" in parts.netloc:
        parts = parts._replace(netloc=parts.netloc.rsplit("@", 1)[1])
    return urlunsplit(parts)


def ptz_profile_token(profiles: Any, wanted: str | None = None) -> str:
    """The media profile to drive: `wanted`, else the first with a PTZConfiguration."""
    for p in profiles or []:
        token = getattr(p, "token", None)
        if wanted is not None and token == wanted:
            return str(token)
        if wanted is None and token and getattr(p, "PTZConfiguration", None) is not None:
            return str(token)
    raise LookupError(f"profile {wanted}" if wanted else "no profile with a PTZConfiguration")


# --- the adapter ----------------------------------------------------------------------------


class _Secret:
    """A password that shows as '***' in reprs, vars() and tracebacks."""

    __slots__ = ("_value",)

    def __init__(self, value: str) -> None:
        self._value = value

    def reveal(self) -> str:
        """The secret itself, for the library only."""
        return self._value

    def __repr__(self) -> str:
        return "'***'"


SOAP12_ENVELOPE = "{http://www.w3.org/2003/05/soap-envelope}Envelope"
SOAP12_BODY = "{http://www.w3.org/2003/05/soap-envelope}Body"


def check_soap_answer(content: bytes) -> None:
    """Raise _Malformed unless content is well-formed SOAP 1.2 with a Body element child.

    zeep parses leniently (lxml recover mode, as the library sets strict=False for Hikvision's
    schema quirks) and then fails on a cut-off answer with TypeError or IndexError, or keeps
    half of a list; this strict check runs first.
    """
    try:
        parser = lxml.etree.XMLParser(resolve_entities=False, no_network=True)
        root = lxml.etree.fromstring(content, parser=parser)
    except lxml.etree.XMLSyntaxError as exc:
        raise _Malformed(f"answer is not well-formed XML: {exc}") from exc
    body = root.find(SOAP12_BODY)
    if (
        root.tag != SOAP12_ENVELOPE
        or body is None
        or not any(isinstance(child.tag, str) for child in body)
    ):
        raise _Malformed("answer is not a SOAP 1.2 envelope with a body")


class _StrictONVIFCamera(ONVIFCamera):  # type: ignore[misc, valid-type]
    """The library's camera, with every SOAP answer checked by check_soap_answer first."""

    async def create_onvif_service(self, *args: Any, **kwargs: Any) -> Any:
        """The library's service, its transport wrapped once."""
        service = await super().create_onvif_service(*args, **kwargs)
        transport = service.transport
        if not getattr(transport, "_towerwatch_strict", False):
            post_xml = transport.post_xml

            async def strict_post_xml(address: str, envelope: Any, headers: Any) -> Any:
                response = await post_xml(address, envelope, headers)
                if response.content:
                    check_soap_answer(response.content)
                return response

            transport.post_xml = strict_post_xml
            transport._towerwatch_strict = True
        return service


class _LoopThread:
    """A private asyncio event loop on a daemon thread."""

    def __init__(self, name: str) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, _T], timeout_s: float) -> _T:
        """Run coro on the loop; TimeoutError after timeout_s."""
        if self.loop.is_closed():
            coro.close()
            raise RuntimeError("the ONVIF adapter is closed")
        future = asyncio.run_coroutine_threadsafe(asyncio.wait_for(coro, timeout_s), self.loop)
        try:
            return future.result(timeout_s + 1.0)
        except TimeoutError:
            future.cancel()
            raise

    def close(self) -> None:
        """Stop the loop and its thread."""
        if self.loop.is_closed():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        self.loop.close()


@dataclass
class _Session:
    """One connection: the library objects, the profile to drive, the clock offset."""

    camera: Any  # onvif.ONVIFCamera
    media: Any  # onvif.ONVIFService (media)
    ptz: Any  # onvif.ONVIFService (PTZ)
    profile_token: str
    clock_offset: timedelta | None
    http: aiohttp.ClientSession  # snapshots with HTTP digest auth

    async def close(self) -> None:
        """Close the library's and our HTTP sessions."""
        await self.http.close()
        await self.camera.close()


class OnvifPTZCamera:
    """A PTZ dome over ONVIF (devices.base.PTZCamera); every call waits at most timeout_s."""

    def __init__(
        self,
        name: str,
        host: str,
        port: int,
        username: str,
        password: str,
        *,
        timeout_s: float = 5.0,
        connect_timeout_s: float | None = None,
        profile_token: str | None = None,
    ) -> None:
        self.name = name
        self.host = host
        self.port = port
        self.username = username
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s or 3.0 * timeout_s
        self.profile_token = profile_token
        self._password = _Secret(password)  # never logged nor shown in repr
        self._loop = _LoopThread(f"onvif-{name}")
        self._lock = threading.Lock()
        self._session: _Session | None = None

    def __repr__(self) -> str:
        return (
            f"OnvifPTZCamera(name={self.name!r}, host={self.host!r}, port={self.port}, "
            f"username={self.username!r})"
        )

    def __enter__(self) -> OnvifPTZCamera:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection and the private event loop."""
        with self._lock:
            self._drop_session()
        self._loop.close()

    # --- the PTZCamera protocol -------------------------------------------------------------

    def device_info(self) -> DeviceInfo:
        """Manufacturer, model, firmware, serial (GetDeviceInformation)."""

        async def call(s: _Session) -> DeviceInfo:
            dm = await s.camera.create_devicemgmt_service()
            return info_from_reply(await dm.GetDeviceInformation())

        return self._call("GetDeviceInformation", call)

    def clock_utc(self) -> datetime:
        """The camera's clock (GetSystemDateAndTime, no auth needed)."""

        async def call(s: _Session) -> datetime:
            dm = await s.camera.create_devicemgmt_service()
            return clock_from_reply(await dm.authless_GetSystemDateAndTime())

        return self._call("GetSystemDateAndTime", call)

    def presets(self) -> list[Preset]:
        """Stored presets (GetPresets)."""

        async def call(s: _Session) -> list[Preset]:
            return presets_from_reply(await s.ptz.GetPresets({"ProfileToken": s.profile_token}))

        return self._call("GetPresets", call)

    def goto_preset(self, preset_id: str) -> None:
        """Start moving to a preset (GotoPreset; returns before the move ends)."""

        async def call(s: _Session) -> None:
            await s.ptz.GotoPreset({"ProfileToken": s.profile_token, "PresetToken": preset_id})

        self._call("GotoPreset", call)

    def absolute_move(self, position: PTZPosition) -> None:
        """Start moving to an absolute pose (AbsoluteMove; ValueError when off the dome's range)."""
        pan_x, tilt_y, zoom_x = spaces.generic_from_position(position)
        vector = {
            "PanTilt": {"x": pan_x, "y": tilt_y, "space": spaces.PANTILT_POSITION_SPACE},
            "Zoom": {"x": zoom_x, "space": spaces.ZOOM_POSITION_SPACE},
        }

        async def call(s: _Session) -> None:
            await s.ptz.AbsoluteMove({"ProfileToken": s.profile_token, "Position": vector})

        self._call("AbsoluteMove", call)

    def status(self) -> PTZStatus:
        """Current pose and the dome's (possibly stale) move state (GetStatus)."""

        async def call(s: _Session) -> PTZStatus:
            return status_from_reply(await s.ptz.GetStatus({"ProfileToken": s.profile_token}))

        return self._call("GetStatus", call)

    def stream_uri(self) -> str:
        """RTSP URI of the driven profile's stream, unescaped, without credentials."""

        async def call(s: _Session) -> str:
            setup = {"Stream": "RTP-Unicast", "Transport": {"Protocol": "RTSP"}}
            reply = await s.media.GetStreamUri(
                {"StreamSetup": setup, "ProfileToken": s.profile_token}
            )
            return uri_from_reply(reply)

        return self._call("GetStreamUri", call)

    def snapshot_jpeg(self) -> bytes:
        """One JPEG from the camera's snapshot URI (GetSnapshotUri, then HTTP digest auth)."""

        async def call(s: _Session) -> bytes:
            uri = uri_from_reply(await s.media.GetSnapshotUri({"ProfileToken": s.profile_token}))
            async with s.http.get(uri) as response:
                body = await response.read()
                if response.status == 401:
                    raise ONVIFAuthError("snapshot: HTTP 401")
                if response.status != 200:
                    raise _Refused(f"snapshot: HTTP {response.status}", str(response.status))
            if not body.startswith(JPEG_SOI):
                raise _Malformed("snapshot is not a JPEG")
            return body

        return self._call("GetSnapshot", call)

    @property
    def clock_offset_s(self) -> float | None:
        """Camera clock minus local UTC as measured on connect (None before)."""
        s = self._session
        return None if s is None or s.clock_offset is None else s.clock_offset.total_seconds()

    # --- plumbing ---------------------------------------------------------------------------

    def _call(self, operation: str, fn: Callable[[_Session], Coroutine[Any, Any, _T]]) -> _T:
        """Run one camera call; on an auth refusal of a live session re-read the clock once."""
        for attempt in (1, 2):
            session, fresh = self._ensure_session()
            try:
                return self._loop.run(fn(session), self.timeout_s)
            except EXPECTED_ERRORS as err:
                error = device_error(self.name, operation, err)
            logger.debug("%s: %s failed: %s", self.name, operation, error)
            if isinstance(error, AuthFailed | Unreachable | DeviceTimeout):
                with self._lock:
                    if self._session is session:
                        self._drop_session()
            if isinstance(error, AuthFailed) and not fresh and attempt == 1:
                logger.warning(
                    "%s: %s refused the credentials; re-reading the camera clock",
                    self.name,
                    operation,
                )
                continue
            raise error from None
        raise AssertionError("unreachable")  # pragma: no cover

    def _ensure_session(self) -> tuple[_Session, bool]:
        """The live session, or a new one (True when just made)."""
        with self._lock:
            if self._session is not None:
                return self._session, False
            try:
                self._session = self._loop.run(self._connect(), self.connect_timeout_s)
            except _NoPTZ as err:
                raise NotSupported(self.name, str(err)) from None
            except EXPECTED_ERRORS as err:
                raise device_error(self.name, "connect", err) from None
            return self._session, True

    async def _connect(self) -> _Session:
        """Clock offset, service addresses, the PTZ profile; the library does the first two."""
        camera = _StrictONVIFCamera(
            self.host,
            self.port,
            self.username,
            self._password.reveal(),
            no_cache=True,
            adjust_time=True,
        )
        try:
            await camera.update_xaddrs()
            if PTZ_NS not in camera.xaddrs or MEDIA_NS not in camera.xaddrs:
                raise _NoPTZ("camera offers no ONVIF media and PTZ services")
            media = await camera.create_media_service()
            try:
                token = ptz_profile_token(await media.GetProfiles(), self.profile_token)
            except LookupError as err:
                raise _NoPTZ(str(err)) from None
            ptz = await camera.create_ptz_service()
        except BaseException:
            await camera.close()
            raise
        offset = camera.dt_diff
        logger.info(
            "%s: ONVIF connected at %s:%s, profile %s, camera clock %+.1f s from local UTC",
            self.name,
            self.host,
            self.port,
            token,
            0.0 if offset is None else offset.total_seconds(),
        )
        http = aiohttp.ClientSession(
            middlewares=(aiohttp.DigestAuthMiddleware(self.username, self._password.reveal()),),
            timeout=aiohttp.ClientTimeout(total=self.timeout_s),
        )
        return _Session(camera, media, ptz, token, offset, http)

    def _drop_session(self) -> None:
        """Close and forget the session (the next call reconnects); caller holds the lock."""
        session, self._session = self._session, None
        if session is None or self._loop.loop.is_closed():
            return
        try:
            self._loop.run(session.close(), self.timeout_s)
        except EXPECTED_ERRORS as err:
            logger.debug("%s: closing the ONVIF session: %s", self.name, err)


class _NoPTZ(Exception):
    """The camera lacks the services or profile this adapter drives."""


def _local(qname: Any) -> str:
    """The local part of a QName, 'prefix:name' or '{ns}name'."""
    text = getattr(qname, "localname", None) or str(qname)
    return text.rsplit("}", 1)[-1].rsplit(":", 1)[-1]


def _short(err: BaseException, limit: int = 200) -> str:
    """An error's message cut to limit characters (answers can be long)."""
    text = str(err).replace("\n", " ")
    return text if len(text) <= limit else text[:limit] + "..."
