"""The ONVIF adapter against the simulated Hikvision dome on loopback, real library on the wire."""

from __future__ import annotations

import base64
import hashlib
import logging
import os
import socket
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from towerwatch.devices import onvif_spaces as spaces
from towerwatch.devices.base import PTZPosition
from towerwatch.devices.errors import (
    AuthFailed,
    DeviceError,
    DeviceRefused,
    DeviceTimeout,
    MalformedResponse,
    NotSupported,
    Unreachable,
)
from towerwatch.devices.onvif import OnvifPTZCamera
from towerwatch.sim.faults import Faults
from towerwatch.sim.onvif_server import OnvifServer
from towerwatch.sim.ptz_model import SimPreset, SimulatedPTZ, angular_distance_deg

USER = "admin"
PASSWORD = "Pw-7f3c!tower-secret"
STREAM_URI = "rtsp://127.0.0.1:8554/Streaming/Channels/101?transportmode=unicast&profile=Profile_1"
JPEG = b"\xff\xd8\xff\xe0 simulated frame \xff\xd9"
PRESETS = [
    SimPreset("1", "span-left", PTZPosition(30.0, 10.0, 4.0)),
    SimPreset("2", "span-right", PTZPosition(300.0, 25.0, 12.0)),
]
SOAP_NS = "http://www.w3.org/2003/05/soap-envelope"
ERROR_NS = "http://www.onvif.org/ver10/error"
WSSE = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-secext-1.0.xsd"
WSU = "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-1.0.xsd"
DIGEST = (
    "http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0"
    "#PasswordDigest"
)


@dataclass
class Rig:
    """One simulated dome and an adapter connected to it."""

    faults: Faults
    ptz: SimulatedPTZ
    server: OnvifServer
    camera: OnvifPTZCamera


def _server(faults: Faults, **kwargs: object) -> OnvifServer:
    ptz = SimulatedPTZ(
        PTZPosition(90.0, 30.0, 1.0), PRESETS, faults, np.random.default_rng(7), speed_deg_s=150.0
    )
    server = OnvifServer(
        "127.0.0.1", 0, ptz, faults, USER, PASSWORD, STREAM_URI, snapshot_jpeg=lambda: JPEG,
        **kwargs,
    )  # fmt: skip
    server.start()
    return server


def _camera(
    server: OnvifServer, password: str = PASSWORD, timeout_s: float = 2.0
) -> OnvifPTZCamera:
    return OnvifPTZCamera("left", "127.0.0.1", server.port, USER, password, timeout_s=timeout_s)


@pytest.fixture
def rig() -> Iterator[Rig]:
    faults = Faults()
    server = _server(faults)
    camera = _camera(server)
    yield Rig(faults, server.ptz, server, camera)
    camera.close()
    server.stop()


def _settle(camera: OnvifPTZCamera, timeout_s: float = 5.0) -> PTZPosition:
    """Poll status until the reported pose stops changing (MoveStatus is not trusted)."""
    last = camera.status().position
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
        now = camera.status().position
        if angular_distance_deg(now, last) < 1e-6 and abs(now.zoom - last.zoom) < 1e-6:
            return now
        last = now
    raise AssertionError("pose did not settle")


# --- raw SOAP, for what the library cannot be made to send ----------------------------------


def _token(created: str, nonce: bytes, password: str = PASSWORD) -> str:
    digest = base64.b64encode(hashlib.sha1(nonce + created.encode() + password.encode()).digest())
    return (
        f'<s:Header><wsse:Security xmlns:wsse="{WSSE}" xmlns:wsu="{WSU}"><wsse:UsernameToken>'
        f"<wsse:Username>{USER}</wsse:Username>"
        f'<wsse:Password Type="{DIGEST}">{digest.decode()}</wsse:Password>'
        f"<wsse:Nonce>{base64.b64encode(nonce).decode()}</wsse:Nonce>"
        f"<wsu:Created>{created}</wsu:Created></wsse:UsernameToken></wsse:Security></s:Header>"
    )


def _raw(url: str, body: str, header: str = "") -> tuple[int, ET.Element]:
    envelope = f'<s:Envelope xmlns:s="{SOAP_NS}">{header}<s:Body>{body}</s:Body></s:Envelope>'
    request = urllib.request.Request(
        url, envelope.encode(), {"Content-Type": "application/soap+xml; charset=utf-8"}
    )
    try:
        with urllib.request.urlopen(request, timeout=3.0) as response:
            return response.status, ET.fromstring(response.read())
    except urllib.error.HTTPError as err:
        return err.code, ET.fromstring(err.read())


def _subcodes(root: ET.Element) -> list[str]:
    values = root.iter(f"{{{SOAP_NS}}}Value")
    return [v.text.rsplit(":", 1)[-1] for v in values if v.text and ":" in v.text]


DEVICE_INFO_BODY = '<GetDeviceInformation xmlns="http://www.onvif.org/ver10/device/wsdl"/>'


def _camera_created(server: OnvifServer, shift_s: float = 0.0, zulu: bool = True) -> str:
    now = server.camera_now() + timedelta(seconds=shift_s)
    text = now.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3]
    return text + ("Z" if zulu else "+00:00")


# --- the protocol on the wire ---------------------------------------------------------------


def test_device_info(rig: Rig) -> None:
    info = rig.camera.device_info()
    assert info == rig.server.device_info
    assert (info.manufacturer, info.model) == ("HIKVISION", "DS-2DE4220IW-D")


def test_stream_and_snapshot_uris_are_unescaped(rig: Rig) -> None:
    assert rig.camera.stream_uri() == STREAM_URI
    assert rig.camera.snapshot_jpeg() == JPEG
    status, root = _raw(
        rig.server.base_url + "/onvif/Media",
        '<GetStreamUri xmlns="http://www.onvif.org/ver10/media/wsdl">'
        "<ProfileToken>Profile_1</ProfileToken></GetStreamUri>",
        _token(_camera_created(rig.server), os.urandom(16)),
    )
    assert status == 200
    # On the wire the '&' is escaped like a real dome's answer; the adapter hands out '&'.
    uri = root.find(".//{http://www.onvif.org/ver10/schema}Uri")
    assert uri is not None and uri.text == STREAM_URI
    assert "&amp;" in ET.tostring(root, encoding="unicode")


def test_presets(rig: Rig) -> None:
    presets = rig.camera.presets()
    assert [(p.id, p.name) for p in presets] == [(p.id, p.name) for p in PRESETS]
    for got, want in zip(presets, PRESETS, strict=True):
        assert got.position is not None
        assert angular_distance_deg(got.position, want.position) < 5e-4
        assert got.position.zoom == pytest.approx(want.position.zoom, abs=1e-4)


@pytest.mark.parametrize("stale", [True, False])
def test_goto_preset_then_status(rig: Rig, stale: bool) -> None:
    rig.faults.stale_move_status = stale
    rig.camera.goto_preset("1")
    first = rig.camera.status()
    assert angular_distance_deg(first.position, PRESETS[0].position) > 1.0  # still on its way
    assert first.moving is (not stale)  # Hikvision's stale MoveStatus says IDLE mid-move
    assert first.utc is not None and abs(first.utc - datetime.now(UTC)) < timedelta(seconds=3)
    landed = _settle(rig.camera)
    assert angular_distance_deg(landed, PRESETS[0].position) < 0.2  # sigma 0.03 deg landing
    assert angular_distance_deg(landed, rig.ptz.position()) < 5e-4
    assert rig.camera.status().moving is False


def test_absolute_move_round_trip(rig: Rig) -> None:
    target = PTZPosition(271.25, 62.5, 7.5)
    rig.camera.absolute_move(target)
    landed = _settle(rig.camera)
    truth = rig.ptz.position()  # the dome decoded the generic x, y, zoom with the same mapping
    assert angular_distance_deg(truth, target) < 1e-6 and truth.zoom == pytest.approx(7.5)
    assert angular_distance_deg(landed, target) < 5e-4  # 6 decimals on the wire
    assert landed.zoom == pytest.approx(7.5, abs=1e-4)
    status, root = _raw(
        rig.server.base_url + "/onvif/PTZ",
        '<GetStatus xmlns="http://www.onvif.org/ver20/ptz/wsdl">'
        "<ProfileToken>Profile_1</ProfileToken></GetStatus>",
        _token(_camera_created(rig.server), os.urandom(16)),
    )
    pantilt = root.find(".//{http://www.onvif.org/ver10/schema}PanTilt")
    assert status == 200 and pantilt is not None
    x, y, _ = spaces.generic_from_position(target)
    assert float(pantilt.get("x", "nan")) == pytest.approx(x, abs=1e-6)
    assert float(pantilt.get("y", "nan")) == pytest.approx(y, abs=1e-6)


def test_absolute_move_off_range_is_a_value_error(rig: Rig) -> None:
    with pytest.raises(ValueError, match="tilt_deg"):
        rig.camera.absolute_move(PTZPosition(10.0, 95.0, 1.0))


# --- clock and WS-Security ------------------------------------------------------------------


def test_camera_clock_30_s_off_still_authenticates() -> None:
    faults = Faults(clock_offset_s=30.0)
    server = _server(faults)
    with _camera(server) as camera:
        assert camera.device_info().model == "DS-2DE4220IW-D"
        assert camera.clock_offset_s == pytest.approx(30.0, abs=1.5)
        assert abs(camera.clock_utc() - server.camera_now()) < timedelta(seconds=2)
        assert all(t.verdict == "accepted" for t in server.tokens_seen)
    # A client that does not correct its clock is refused by the same camera.
    now_local = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    status, root = _raw(server.device_service_url, DEVICE_INFO_BODY, _token(now_local, b"n1"))
    server.stop()
    assert status == 401 and "NotAuthorized" in _subcodes(root)


def test_clock_jump_after_connect_is_resynced(rig: Rig) -> None:
    rig.camera.device_info()
    rig.faults.clock_offset_s = -40.0
    assert rig.camera.status().position is not None  # refused once, clock re-read, retried
    assert rig.camera.clock_offset_s == pytest.approx(-40.0, abs=1.5)


def test_non_zulu_created_is_refused(rig: Rig) -> None:
    url = rig.server.device_service_url
    offset_form = _camera_created(rig.server, zulu=False)  # 2026-...T..:..:..+00:00
    status, root = _raw(url, DEVICE_INFO_BODY, _token(offset_form, os.urandom(16)))
    assert status == 401 and "NotAuthorized" in _subcodes(root)
    assert "'Z' form" in rig.server.tokens_seen[-1].verdict
    status, _ = _raw(url, DEVICE_INFO_BODY, _token(_camera_created(rig.server), os.urandom(16)))
    assert status == 200  # the same request in 'Z' form passes


def test_created_off_the_camera_clock_is_refused(rig: Rig) -> None:
    stale = _camera_created(rig.server, shift_s=-20.0)
    status, root = _raw(rig.server.device_service_url, DEVICE_INFO_BODY, _token(stale, b"n2"))
    assert status == 401 and "NotAuthorized" in _subcodes(root)


def test_replayed_nonce_is_refused(rig: Rig) -> None:
    header = _token(_camera_created(rig.server), os.urandom(16))
    first, _ = _raw(rig.server.device_service_url, DEVICE_INFO_BODY, header)
    second, root = _raw(rig.server.device_service_url, DEVICE_INFO_BODY, header)
    assert (first, second) == (200, 401)
    assert "NotAuthorized" in _subcodes(root)
    assert "replayed" in rig.server.tokens_seen[-1].verdict


def test_system_date_and_time_needs_no_auth(rig: Rig) -> None:
    status, root = _raw(
        rig.server.device_service_url,
        '<GetSystemDateAndTime xmlns="http://www.onvif.org/ver10/device/wsdl"/>',
    )
    assert status == 200 and root.find(".//{http://www.onvif.org/ver10/schema}UTCDateTime")
    status, _ = _raw(rig.server.device_service_url, DEVICE_INFO_BODY)
    assert status == 401


def test_wrong_password_is_auth_failed() -> None:
    server = _server(Faults())
    with _camera(server, password="not-the-password") as camera, pytest.raises(AuthFailed):
        camera.device_info()
    server.stop()


def test_auth_fail_fault_is_auth_failed(rig: Rig) -> None:
    rig.faults.auth_fail = True
    with pytest.raises(AuthFailed):
        rig.camera.presets()
    with pytest.raises(AuthFailed):
        rig.camera.snapshot_jpeg()


# --- transport faults -----------------------------------------------------------------------


def test_unreachable() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with OnvifPTZCamera("left", "127.0.0.1", port, USER, PASSWORD, timeout_s=1.0) as camera:
        with pytest.raises(Unreachable):
            camera.status()


def test_slow_camera_times_out(rig: Rig) -> None:
    rig.camera.device_info()
    rig.faults.slow_response_s = 1.5
    fast = OnvifPTZCamera("left", "127.0.0.1", rig.server.port, USER, PASSWORD, timeout_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        fast.status()  # connect times out
    rig.camera.timeout_s = 0.3
    with pytest.raises(DeviceTimeout):
        rig.camera.status()  # a live session times out
    assert time.monotonic() - t0 < 3.0
    fast.close()


def test_ptz_fail_is_device_refused(rig: Rig) -> None:
    rig.faults.ptz_fail = True
    with pytest.raises(DeviceRefused) as refused:
        rig.camera.goto_preset("1")
    assert refused.value.status_code == "Receiver"
    with pytest.raises(DeviceRefused):
        rig.camera.absolute_move(PTZPosition(10.0, 10.0, 1.0))
    assert rig.camera.device_info().model  # the device service still answers


def test_unknown_preset_is_device_refused(rig: Rig) -> None:
    with pytest.raises(DeviceRefused) as refused:
        rig.camera.goto_preset("99")
    assert refused.value.sub_status == "NoToken"


def test_unsupported_call_is_not_supported(rig: Rig) -> None:
    with pytest.raises(NotSupported):
        rig.camera._call("GetNodes", lambda s: s.ptz.GetNodes())


def test_firmware_without_get_services_falls_back_to_get_capabilities() -> None:
    server = _server(Faults(), get_services_supported=False)
    with _camera(server) as camera:
        assert camera.device_info().model == "DS-2DE4220IW-D"
        camera.goto_preset("2")
        assert camera.status().position is not None
    seen = [t.operation for t in server.tokens_seen]
    server.stop()
    assert "GetServices" in seen and "GetCapabilities" in seen


@pytest.mark.parametrize(
    ("mode", "call"),
    [
        ("truncated", OnvifPTZCamera.device_info),
        ("truncated", OnvifPTZCamera.status),
        ("hollow", OnvifPTZCamera.status),
        ("hollow", OnvifPTZCamera.device_info),
        ("hollow", OnvifPTZCamera.stream_uri),
    ],
)
def test_malformed_answer(rig: Rig, mode: str, call: object) -> None:
    rig.camera.device_info()
    rig.server.malformed = mode
    with pytest.raises(MalformedResponse):
        call(rig.camera)  # type: ignore[operator]


def test_snapshot_that_is_not_jpeg_is_malformed(rig: Rig) -> None:
    rig.server.snapshot_jpeg = lambda: b"<html>login</html>"
    with pytest.raises(MalformedResponse):
        rig.camera.snapshot_jpeg()


# --- secrets --------------------------------------------------------------------------------


def test_password_never_in_logs_exceptions_or_reprs(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    faults = Faults(clock_offset_s=12.0)
    server = _server(faults)
    errors: list[DeviceError] = []
    with _camera(server) as camera:
        camera.device_info()
        camera.presets()
        camera.snapshot_jpeg()
        reprs = [repr(camera), str(vars(camera))]
        for switch in ({"ptz_fail": True}, {"auth_fail": True}, {"slow_response_s": 1.0}):
            faults.update(switch)
            camera.timeout_s = 0.3
            try:
                camera.goto_preset("1")
            except DeviceError as err:
                errors.append(err)
            faults.update({"ptz_fail": False, "auth_fail": False, "slow_response_s": 0.0})
    with _camera(server, password=PASSWORD + "x") as wrong:
        with pytest.raises(AuthFailed) as refused:
            wrong.status()
        errors.append(refused.value)
        reprs.append(repr(wrong))
    server.stop()
    assert len(errors) == 4
    texts = [caplog.text, *reprs, *map(str, errors), *map(repr, errors), repr(server)]
    assert caplog.text  # the adapter and the server did log
    for text in texts:
        assert PASSWORD not in text


def test_no_wsdl_is_fetched_at_run_time() -> None:
    import onvif.client
    import onvif.transport

    wsdl_dir = onvif.client._WSDL_PATH
    assert os.path.isfile(os.path.join(wsdl_dir, "ptz.wsdl"))
    with pytest.raises(RuntimeError, match="not supported"):
        onvif.transport.ASYNC_TRANSPORT.load("http://www.onvif.org/ver20/ptz/wsdl/ptz.wsdl")
