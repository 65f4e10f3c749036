"""The ISAPI parsers on hand-written samples in both namespaces (and none), good and broken."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from towerwatch.devices.base import PTZPosition
from towerwatch.devices.errors import (
    AuthFailed,
    DeviceRefused,
    MalformedResponse,
    NotSupported,
)
from towerwatch.devices.isapi import (
    absolute_high_xml,
    error_from_status,
    parse_camera_time,
    parse_device_info,
    parse_presets,
    parse_ptz_status,
    parse_response_status,
    parse_rtsp_port,
    parse_xml,
)

NAMESPACES = [
    ' xmlns="http://www.hikvision.com/ver20/XMLSchema"',
    ' xmlns="http://www.isapi.org/ver20/XMLSchema"',
    "",
]


def doc(root: str, inner: str, ns: str) -> str:
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<{root} version="2.0"{ns}>{inner}</{root}>'


@pytest.mark.parametrize("ns", NAMESPACES)
def test_ptz_status_in_tenths(ns: str) -> None:
    body = doc(
        "PTZStatus",
        "<AbsoluteHigh><elevation>182</elevation><azimuth>3202</azimuth>"
        "<absoluteZoom>172</absoluteZoom></AbsoluteHigh>",
        ns,
    )
    st = parse_ptz_status(body.encode(), "left")
    assert st.position == PTZPosition(320.2, 18.2, 17.2) and st.moving is None


def test_ptz_status_with_prefixed_namespace_and_negative_elevation() -> None:
    body = (
        '<h:PTZStatus xmlns:h="http://www.isapi.org/ver20/XMLSchema"><h:AbsoluteHigh>'
        "<h:elevation>-150</h:elevation><h:azimuth>3600</h:azimuth>"
        "<h:absoluteZoom>10</h:absoluteZoom></h:AbsoluteHigh></h:PTZStatus>"
    )
    assert parse_ptz_status(body, "left").position == PTZPosition(0.0, -15.0, 1.0)


@pytest.mark.parametrize("ns", NAMESPACES)
def test_presets_skip_disabled_slots_and_read_optional_poses(ns: str) -> None:
    body = doc(
        "PTZPresetList",
        '<PTZPreset version="2.0"><enabled>true</enabled><id>1</id>'
        "<presetName>Gate</presetName></PTZPreset>"
        "<PTZPreset><enabled>false</enabled><id>2</id><presetName></presetName></PTZPreset>"
        "<PTZPreset><id>3</id><presetName>Span &amp; tower</presetName><AbsoluteHigh>"
        "<elevation>90</elevation><azimuth>15</azimuth><absoluteZoom>30</absoluteZoom>"
        "</AbsoluteHigh></PTZPreset>",
        ns,
    )
    presets = parse_presets(body, "left")
    assert [(p.id, p.name) for p in presets] == [("1", "Gate"), ("3", "Span & tower")]
    assert presets[0].position is None and presets[1].position == PTZPosition(1.5, 9.0, 3.0)


@pytest.mark.parametrize("ns", NAMESPACES)
def test_device_info(ns: str) -> None:
    body = doc(
        "DeviceInfo",
        "<deviceName>IP PTZ Camera</deviceName><model>DS-2DE4220IW-D</model>"
        "<serialNumber>DS-2DE4220IW-D20180423CCWRC00000001</serialNumber>"
        "<firmwareVersion>V5.5.0</firmwareVersion>"
        "<firmwareReleasedDate>build 170725</firmwareReleasedDate>"
        "<hardwareVersion>0x0</hardwareVersion><deviceType>IPDome</deviceType>",
        ns,
    )
    info = parse_device_info(body, "left")
    assert (info.manufacturer, info.model, info.firmware, info.hardware_id) == (
        "Hikvision",
        "DS-2DE4220IW-D",
        "V5.5.0 build 170725",
        "0x0",
    )


@pytest.mark.parametrize(
    ("local_time", "zone", "utc"),
    [
        ("2024-05-01T12:34:56+08:00", "CST-8:00:00", datetime(2024, 5, 1, 4, 34, 56, tzinfo=UTC)),
        ("2024-05-01T04:34:56Z", "CST+0:00:00", datetime(2024, 5, 1, 4, 34, 56, tzinfo=UTC)),
        ("2024-05-01T12:34:56", "CST-8:00:00", datetime(2024, 5, 1, 4, 34, 56, tzinfo=UTC)),
        ("2024-05-01T06:04:56", "CST+1:30:00", datetime(2024, 5, 1, 7, 34, 56, tzinfo=UTC)),
        ("2024-05-01T04:34:56", "", datetime(2024, 5, 1, 4, 34, 56, tzinfo=UTC)),
    ],
)
def test_camera_time_with_offset_naive_and_posix_zone(
    local_time: str, zone: str, utc: datetime
) -> None:
    for ns in NAMESPACES:
        body = doc(
            "Time",
            f"<timeMode>NTP</timeMode><localTime>{local_time}</localTime>"
            f"<timeZone>{zone}</timeZone>",
            ns,
        )
        assert parse_camera_time(body, "left") == utc


def test_rtsp_port_from_admin_accesses() -> None:
    body = doc(
        "AdminAccessProtocolList",
        "<AdminAccessProtocol><id>1</id><protocol>HTTP</protocol><portNo>80</portNo>"
        "</AdminAccessProtocol><AdminAccessProtocol><id>4</id><protocol>RTSP</protocol>"
        "<portNo>8554</portNo></AdminAccessProtocol>",
        NAMESPACES[1],
    )
    assert parse_rtsp_port(body, "left") == 8554


@pytest.mark.parametrize(
    ("code", "sub", "kind"),
    [
        ("4", "notSupport", NotSupported),
        ("4", "methodNotAllowed", NotSupported),
        ("4", "invalidOperation", DeviceRefused),
        ("6", "badXmlContent", DeviceRefused),
        ("3", "deviceError", DeviceRefused),
        ("4", "lowPrivilege", AuthFailed),
    ],
)
def test_response_status_maps_to_typed_errors(code: str, sub: str, kind: type) -> None:
    for ns in NAMESPACES:
        body = doc(
            "ResponseStatus",
            f"<requestURL>/ISAPI/PTZCtrl/channels/1/continuous</requestURL>"
            f"<statusCode>{code}</statusCode><statusString>Invalid Operation</statusString>"
            f"<subStatusCode>{sub}</subStatusCode>",
            ns,
        )
        status = parse_response_status(parse_xml(body, "left"))
        assert status is not None and status.sub_status == sub
        err = error_from_status("left", "PUT /x", status)
        assert type(err) is kind and str(err).startswith("left: PUT /x")
        if isinstance(err, DeviceRefused):
            assert (err.status_code, err.sub_status) == (code, sub)


def test_ok_status_and_other_documents() -> None:
    ok = doc("ResponseStatus", "<statusCode>1</statusCode><subStatusCode>ok</subStatusCode>", "")
    assert parse_response_status(parse_xml(ok, "left")).status_code == 1  # type: ignore[union-attr]
    assert parse_response_status(parse_xml(doc("PTZStatus", "", ""), "left")) is None


@pytest.mark.parametrize(
    "body",
    [
        b"",
        b"garbage",
        b'<?xml version="1.0"?><PTZStatus><AbsoluteHigh><elevation>1',  # cut short
        b"<!DOCTYPE html><html><body>Login</body></html>",  # web login page
        b"<html><body>Login</body></html>",
        b'<!DOCTYPE x [<!ENTITY a "aaaa">]><PTZStatus>&a;</PTZStatus>',  # entities refused
        doc("DeviceInfo", "<model>x</model>", "").encode(),  # wrong document
        doc("PTZStatus", "<elevation>1</elevation>", "").encode(),  # no AbsoluteHigh
        doc(
            "PTZStatus",
            "<AbsoluteHigh><elevation>a</elevation><azimuth>1</azimuth>"
            "<absoluteZoom>10</absoluteZoom></AbsoluteHigh>",
            "",
        ).encode(),
        doc(
            "PTZStatus",
            "<AbsoluteHigh><elevation>nan</elevation><azimuth>1</azimuth>"
            "<absoluteZoom>10</absoluteZoom></AbsoluteHigh>",
            "",
        ).encode(),
        doc("PTZStatus", "<AbsoluteHigh><azimuth>1</azimuth></AbsoluteHigh>", "").encode(),
    ],
)
def test_broken_status_documents_are_malformed(body: bytes) -> None:
    with pytest.raises(MalformedResponse, match="^left: "):
        parse_ptz_status(body, "left")


def test_broken_time_and_presets_are_malformed() -> None:
    with pytest.raises(MalformedResponse, match="ISO 8601"):
        parse_camera_time(doc("Time", "<localTime>yesterday</localTime>", ""), "left")
    with pytest.raises(MalformedResponse, match="id"):
        parse_presets(
            doc("PTZPresetList", "<PTZPreset><presetName>a</presetName></PTZPreset>", ""), "left"
        )


def test_absolute_body_is_integers_in_firmware_order() -> None:
    body = absolute_high_xml(PTZPosition(-0.04, 12.34, 3.0)).decode()  # pan 359.96 -> 3600 -> 0
    assert body.endswith(
        "<PTZData><AbsoluteHigh><elevation>123</elevation><azimuth>0</azimuth>"
        "<absoluteZoom>30</absoluteZoom></AbsoluteHigh></PTZData>"
    )
    assert "xmlns" not in body
    with pytest.raises(ValueError):
        absolute_high_xml(PTZPosition(0.0, float("inf"), 1.0))
