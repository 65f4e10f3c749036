"""ONVIF parsing against real device captures, and the simulated dome's answers beside them.

The captures (shared/fixtures/onvif, see its SOURCES.txt) go through the same zeep
deserializer the library uses on the wire, then through the adapter's *_from_reply helpers.
"""

from __future__ import annotations

import asyncio
import re
import xml.etree.ElementTree as ET
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import lxml.etree
import numpy as np
import pytest

from towerwatch.devices import onvif as adapter
from towerwatch.devices.base import PTZPosition
from towerwatch.sim.faults import Faults
from towerwatch.sim.onvif_server import OnvifServer
from towerwatch.sim.ptz_model import SimPreset, SimulatedPTZ

FIXTURES = Path(__file__).parents[3] / "shared" / "fixtures" / "onvif"
pytestmark = pytest.mark.skipif(not FIXTURES.is_dir(), reason=f"no captures at {FIXTURES}")

HIK = FIXTURES / "hikvision"
OTHER = FIXTURES / "other"
SOAP_NS = "http://www.w3.org/2003/05/soap-envelope"


def _reply(service: str, operation: str, content: bytes) -> Any:
    """Deserialize an answer with the library's own WSDL documents and zeep binding."""
    from onvif import SERVICES, ONVIFService
    from onvif.client import _WSDL_PATH

    definition = SERVICES[service]
    binding = f"{{{definition['ns']}}}{definition['binding']}"

    async def parse() -> Any:
        svc = ONVIFService(
            "http://127.0.0.1:9/unused",
            "user",
            "unused",
            str(Path(_WSDL_PATH) / definition["wsdl"]),
            no_cache=True,
            binding_name=binding,
        )
        await svc.setup()
        try:
            op = svc.zeep_client.wsdl.bindings[binding].get(operation)
            return op.process_reply(lxml.etree.fromstring(content))
        finally:
            await svc.close()

    adapter.check_soap_answer(content)  # what the adapter checks before zeep
    return asyncio.run(parse())


def _capture(path: Path, service: str, operation: str) -> Any:
    return _reply(service, operation, path.read_bytes())


# --- real captures through the adapter's parsing ---------------------------------------------


@pytest.mark.parametrize(
    ("name", "manufacturer", "model", "serial"),
    [
        ("ex_onvif_get_device_information.xml", "Milesight Technology Co.,Ltd.", "MS-C8165-PE",
         "EM82V102329001403"),
        ("onvifcamerakotlin_deviceInfo.xml", "AXIS", "M2025-LE", "B8A44F26437D"),
    ],
)  # fmt: skip
def test_device_information(name: str, manufacturer: str, model: str, serial: str) -> None:
    info = adapter.info_from_reply(_capture(OTHER / name, "devicemgmt", "GetDeviceInformation"))
    assert (info.manufacturer, info.model, info.serial) == (manufacturer, model, serial)


def test_system_date_and_time() -> None:
    reply = _capture(
        OTHER / "ex_onvif_get_system_date_and_time.xml", "devicemgmt", "GetSystemDateAndTime"
    )
    assert adapter.clock_from_reply(reply) == datetime(2024, 7, 9, 19, 49, 6, tzinfo=UTC)


def test_ptz_status() -> None:
    status = adapter.status_from_reply(
        _capture(OTHER / "ex_onvif_get_ptz_status.xml", "ptz", "GetStatus")
    )
    # x 0.164178 -> (1.164178) * 180 deg; y -0.618316 -> -15 + 1.618316 * 52.5 deg; zoom 0 -> 1
    assert status.position.pan_deg == pytest.approx(209.55204)
    assert status.position.tilt_deg == pytest.approx(69.961590)
    assert status.position.zoom == 1.0
    assert status.moving is False
    assert status.utc == datetime(2025, 4, 5, 20, 37, 31, tzinfo=UTC)


def test_presets_with_positions() -> None:
    presets = adapter.presets_from_reply(
        _capture(OTHER / "ex_onvif_get_ptz_presets.xml", "ptz", "GetPresets")
    )
    assert [(p.id, p.name) for p in presets] == [
        ("PresetToken001", "Entrance"),
        ("PresetToken002", "Parking"),
    ]
    assert presets[0].position == PTZPosition(270.0, 24.375, 1.0)  # y 0.25 -> -15 + 0.75 * 52.5
    assert presets[1].position is not None and presets[1].position.zoom == pytest.approx(10.5)


def test_presets_without_positions() -> None:
    reply = _capture(OTHER / "agsh_GetPresets.xml", "ptz", "GetPresets")
    presets = adapter.presets_from_reply(reply)
    assert len(presets) == 45
    assert (presets[0].id, presets[0].name, presets[0].position) == ("P001", "P001", None)
    assert presets[-1].id == "Home"


def test_goto_preset_answers_are_empty() -> None:
    for path in (OTHER / "agsh_GotoPreset.xml", OTHER / "ex_onvif_goto_ptz_preset.xml"):
        assert _capture(path, "ptz", "GotoPreset") is None


def test_stream_uri() -> None:
    reply = _capture(OTHER / "agsh_GetStreamUri.xml", "media", "GetStreamUri")
    assert adapter.uri_from_reply(reply) == "rtsp://192.168.68.111/h264main"


def _agsh_snapshot(repaired: bool) -> bytes:
    """agsh's GetSnapshotUri capture; it uses the SOAP-ENV prefix without declaring it."""
    content = (OTHER / "agsh_GetSnapshotUri.xml").read_bytes()
    if repaired:
        content = content.replace(
            b"<SOAP-ENV:Envelope ", f'<SOAP-ENV:Envelope xmlns:SOAP-ENV="{SOAP_NS}" '.encode(), 1
        )
    return content


def test_undeclared_envelope_prefix_is_malformed() -> None:
    with pytest.raises(adapter.EXPECTED_ERRORS) as caught:
        adapter.check_soap_answer(_agsh_snapshot(repaired=False))
    error = adapter.device_error("left", "GetSnapshotUri", caught.value)
    assert type(error).__name__ == "MalformedResponse"


def test_snapshot_uri_is_unescaped() -> None:
    reply = _reply("media", "GetSnapshotUri", _agsh_snapshot(repaired=True))
    assert adapter.uri_from_reply(reply) == (
        "http://192.168.68.111/onvif-cgi/jpg/image.cgi?resolution=800x600&compression=20&camera=1"
    )


class _Uri:
    Uri = "rtsp://admin:hunter2@10.0.0.5/ch1?a=1&amp;b=2"  # '&amp;amp;' on the wire


def test_uri_escaped_twice_and_credentials_are_cleaned() -> None:
    assert adapter.uri_from_reply(_Uri()) == "rtsp://10.0.0.5/ch1?a=1&b=2"


@pytest.mark.parametrize(
    ("path", "token"),
    [
        (HIK / "GetProfiles_hikvision_sharponvif.xml", None),  # a fixed camera: no PTZ
        (OTHER / "onvifcamerakotlin_profiles.xml", None),
        (OTHER / "onvifcamerakotlin_lorex.xml", "Profile000"),
    ],
)
def test_profiles(path: Path, token: str | None) -> None:
    profiles = _capture(path, "media", "GetProfiles")
    assert len(profiles) == 2
    if token is None:
        with pytest.raises(LookupError):
            adapter.ptz_profile_token(profiles)
    else:
        assert adapter.ptz_profile_token(profiles) == token
    assert adapter.ptz_profile_token(profiles, wanted=profiles[1].token) == profiles[1].token


def test_hikvision_encoding_quirk_parses() -> None:
    profiles = _capture(HIK / "GetProfiles_hikvision_sharponvif.xml", "media", "GetProfiles")
    encoder = profiles[0].VideoEncoderConfiguration
    assert (encoder.Encoding, encoder.Resolution.Width) == ("H264", 1920)  # attribute says H265


def test_cut_off_capture_is_malformed() -> None:
    content = (HIK / "GetProfiles_hikvision_sharponvif.xml").read_bytes()
    with pytest.raises(adapter.EXPECTED_ERRORS) as caught:
        adapter.check_soap_answer(content[: len(content) // 2])
    error = adapter.device_error("left", "GetProfiles", caught.value)
    assert type(error).__name__ == "MalformedResponse"


# --- the simulated dome's answers have the captures' structure --------------------------------


def _paths(element: ET.Element, prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    """Every element path (local names) below element, attributes as '@name' leaves."""
    here = (*prefix, element.tag.rsplit("}", 1)[-1])
    out = {here} | {(*here, "@" + a.rsplit("}", 1)[-1]) for a in element.attrib}
    for child in element:
        out |= _paths(child, here)
    return out


def _body_child(content: bytes) -> ET.Element:
    body = ET.fromstring(content).find(f"{{{SOAP_NS}}}Body")
    assert body is not None and len(body) == 1
    return body[0]


@pytest.fixture(scope="module")
def sim() -> Any:
    faults = Faults()
    presets = [SimPreset("1", "span-left", PTZPosition(30.0, 10.0, 4.0))]
    ptz = SimulatedPTZ(PTZPosition(90.0, 30.0, 1.0), presets, faults, np.random.default_rng(1))
    server = OnvifServer(
        "127.0.0.1", 0, ptz, faults, "admin", "pw", "rtsp://127.0.0.1:8554/a?b=1&c=2"
    )
    yield server  # answers are built in-process: no socket traffic needed here
    server.stop()


def _sim_answer(server: OnvifServer, where: tuple[str, str], operation: str) -> bytes:
    """The simulated dome's answer, built in-process (auth is exercised in test_onvif.py)."""
    path, ns = where
    request = ET.fromstring(
        f'<{operation} xmlns="{ns}"><ProfileToken>Profile_1</ProfileToken></{operation}>'
    )
    return server._operations()[(path, operation)](request).encode()


DEVICE = ("/onvif/device_service", "http://www.onvif.org/ver10/device/wsdl")
MEDIA = ("/onvif/Media", "http://www.onvif.org/ver10/media/wsdl")
PTZ = ("/onvif/PTZ", "http://www.onvif.org/ver20/ptz/wsdl")


@pytest.mark.parametrize(
    ("where", "operation", "capture"),
    [
        (DEVICE, "GetSystemDateAndTime", OTHER / "ex_onvif_get_system_date_and_time.xml"),
        (MEDIA, "GetStreamUri", OTHER / "agsh_GetStreamUri.xml"),
        (PTZ, "GetPresets", OTHER / "ex_onvif_get_ptz_presets.xml"),
        (PTZ, "GetStatus", OTHER / "ex_onvif_get_ptz_status.xml"),
        (DEVICE, "GetDeviceInformation", OTHER / "ex_onvif_get_device_information.xml"),
    ],
)
def test_sim_answer_structure_matches_capture(
    sim: OnvifServer, where: tuple[str, str], operation: str, capture: Path
) -> None:
    ours = _sim_answer(sim, where, operation)
    assert _paths(_body_child(ours)) == _paths(_body_child(capture.read_bytes()))


def test_sim_snapshot_uri_structure_matches_capture(sim: OnvifServer) -> None:
    ours = _body_child(_sim_answer(sim, MEDIA, "GetSnapshotUri"))
    assert _paths(ours) == _paths(_body_child(_agsh_snapshot(repaired=True)))


def test_sim_profile_is_hikvision_profile_plus_ptz(sim: OnvifServer) -> None:
    ours = _body_child(_sim_answer(sim, MEDIA, "GetProfiles"))
    hik = _body_child((HIK / "GetProfiles_hikvision_sharponvif.xml").read_bytes())
    assert len(ours) == 1  # one profile, Profile_1, as the dome's main stream
    ours_paths = _paths(ours[0])
    ptz = {p for p in ours_paths if "PTZConfiguration" in p}
    assert ours_paths - ptz == _paths(hik[0])
    # The PTZConfiguration has the layout of a real GetConfigurations capture.
    conf = _body_child((OTHER / "ex_onvif_get_ptz_configurations.xml").read_bytes())
    assert {p[1:] for p in ptz} == _paths(conf[0])


def test_sim_envelope_uses_hikvision_prefixes(sim: OnvifServer) -> None:
    ours = _sim_answer(sim, MEDIA, "GetProfiles").decode()
    hik = (HIK / "GetProfiles_hikvision_sharponvif.xml").read_text()
    declared = dict(_namespaces(ours))
    assert declared["env"] == SOAP_NS and ours.count("<env:Body>") == 1
    assert declared.items() <= dict(_namespaces(hik)).items()
    assert 'encoding="H265"' in ours and "<tt:Encoding>H264</tt:Encoding>" in ours


def _namespaces(text: str) -> list[tuple[str, str]]:
    """The xmlns:prefix="uri" declarations in a document."""
    return re.findall(r'xmlns:([\w-]+)="([^"]+)"', text)


def test_sim_answers_parse_like_captures(sim: OnvifServer) -> None:
    status = adapter.status_from_reply(
        _reply("ptz", "GetStatus", _sim_answer(sim, PTZ, "GetStatus"))
    )
    assert status.position.pan_deg == pytest.approx(90.0, abs=2e-4)
    profiles = _reply("media", "GetProfiles", _sim_answer(sim, MEDIA, "GetProfiles"))
    assert adapter.ptz_profile_token(profiles) == "Profile_1"
    uri = _reply("media", "GetStreamUri", _sim_answer(sim, MEDIA, "GetStreamUri"))
    assert adapter.uri_from_reply(uri) == "rtsp://127.0.0.1:8554/a?b=1&c=2"
