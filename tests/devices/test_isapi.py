"""The ISAPI adapter against the simulated dome on loopback, with the real requests client."""

from __future__ import annotations

import hashlib
import logging
import re
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Any

import cv2
import numpy as np
import pytest
import requests

from towerwatch.devices.base import PTZCamera, PTZPosition
from towerwatch.devices.errors import (
    AuthFailed,
    DeviceError,
    DeviceRefused,
    DeviceTimeout,
    MalformedResponse,
    NotSupported,
    Unreachable,
)
from towerwatch.devices.isapi import IsapiCamera
from towerwatch.devices.verify import pose_error_deg, wait_for_preset
from towerwatch.sim.faults import Faults
from towerwatch.sim.isapi_server import IsapiDeviceInfo, IsapiServer
from towerwatch.sim.ptz_model import SimPreset, SimulatedPTZ

USER = "admin"
PASSWORD = "Tw-s3cret!Pa55word"
WRONG_PASSWORD = "Wr0ng-Guess!xyz"
HOME = PTZPosition(10.0, 5.0, 1.0)
PRESETS = [
    SimPreset("1", "span left", PTZPosition(32.0, 14.0, 3.0)),
    SimPreset("2", "tower base", PTZPosition(350.0, 40.0, 2.0)),
]
IMAGE = np.random.default_rng(3).integers(0, 255, (90, 160, 3), dtype=np.uint8)


def encode_jpeg() -> bytes:
    """A small JPEG standing in for the renderer."""
    ok, buf = cv2.imencode(".jpg", IMAGE)
    assert ok
    return buf.tobytes()


@pytest.fixture
def faults() -> Faults:
    return Faults()


@pytest.fixture
def ptz(faults: Faults) -> SimulatedPTZ:
    return SimulatedPTZ(HOME, PRESETS, faults, np.random.default_rng(11), speed_deg_s=80.0)


ServerFactory = Callable[..., IsapiServer]


@pytest.fixture
def make_server(ptz: SimulatedPTZ, faults: Faults) -> Iterator[ServerFactory]:
    started: list[IsapiServer] = []

    def make(**kwargs: Any) -> IsapiServer:
        srv = IsapiServer(
            "127.0.0.1", 0, ptz, faults, encode_jpeg, USER, PASSWORD, name="left", **kwargs
        )
        srv.start()
        started.append(srv)
        return srv

    yield make
    for srv in started:
        srv.stop()


@pytest.fixture
def server(make_server: ServerFactory) -> IsapiServer:
    return make_server()


def connect(srv: IsapiServer, password: str = PASSWORD, **kwargs: Any) -> IsapiCamera:
    """An adapter with short test timeouts."""
    kwargs.setdefault("connect_timeout_s", 0.5)
    kwargs.setdefault("read_timeout_s", 2.0)
    return IsapiCamera("left", srv.base_url, USER, password, **kwargs)


@pytest.fixture
def camera(server: IsapiServer) -> Iterator[IsapiCamera]:
    cam = connect(server)
    yield cam
    cam.close()


# ---- the calls ---------------------------------------------------------------------------


def test_adapter_implements_the_ptz_camera_protocol(server: IsapiServer) -> None:
    cam: PTZCamera = connect(server)  # mypy checks the structure; the loop checks it at runtime
    for method in ("device_info", "clock_utc", "presets", "goto_preset", "absolute_move"):
        assert callable(getattr(cam, method))
    assert callable(cam.status) and callable(cam.snapshot_jpeg) and cam.name == "left"


def test_device_info_names_the_dome(camera: IsapiCamera) -> None:
    info = camera.device_info()
    d = IsapiDeviceInfo()
    assert (info.manufacturer, info.model, info.serial) == ("Hikvision", d.model, d.serial_number)
    assert info.firmware == f"{d.firmware_version} {d.firmware_released_date}"


def test_presets_list_ids_and_names(camera: IsapiCamera) -> None:
    presets = camera.presets()
    assert [(p.id, p.name, p.position) for p in presets] == [
        ("1", "span left", None),
        ("2", "tower base", None),
    ]


def test_presets_with_position_carry_the_stored_pose(make_server: ServerFactory) -> None:
    with connect(make_server(presets_with_position=True)) as cam:
        assert cam.presets()[1].position == PTZPosition(350.0, 40.0, 2.0)


def test_goto_then_verify_lands_within_the_pointing_error(
    camera: IsapiCamera, ptz: SimulatedPTZ
) -> None:
    expected = PRESETS[0].position
    t0 = time.monotonic()
    camera.goto_preset("1")
    moving_for_s = ptz.settle_time_s()
    assert moving_for_s > 0.1  # finite speed: the dome is still on its way
    assert pose_error_deg(camera.status().position, expected) > 1.0
    st = wait_for_preset(camera, expected, tolerance_deg=0.15, settle_s=0.3, poll_s=0.05)
    assert time.monotonic() - t0 >= moving_for_s
    assert pose_error_deg(st.position, expected) <= 0.15
    assert pose_error_deg(st.position, ptz.position()) <= 0.05 + 1e-9  # tenths as reported
    assert st.position.zoom == pytest.approx(3.0) and st.moving is None


def test_absolute_move_reaches_the_pose_in_tenths(camera: IsapiCamera, ptz: SimulatedPTZ) -> None:
    camera.absolute_move(PTZPosition(-10.04, 20.06, 4.5))  # pan wraps to 349.96 -> 3500
    time.sleep(ptz.settle_time_s() + 0.02)
    assert ptz.position() == PTZPosition(350.0, 20.1, 4.5)
    pos = camera.status().position
    assert (pos.pan_deg, pos.tilt_deg, pos.zoom) == pytest.approx((350.0, 20.1, 4.5))


def test_status_near_north_reports_azimuth_below_3600(faults: Faults) -> None:
    ptz = SimulatedPTZ(PTZPosition(359.97, 0.0, 1.0), [], faults, np.random.default_rng(0))
    with IsapiServer("127.0.0.1", 0, ptz, faults, encode_jpeg, USER, PASSWORD) as srv:
        s = requests.Session()
        s.trust_env = False
        s.auth = requests.auth.HTTPDigestAuth(USER, PASSWORD)
        body = s.get(srv.base_url + "/ISAPI/PTZCtrl/channels/1/status").text
    assert "<azimuth>0</azimuth>" in body and "<elevation>0</elevation>" in body


def test_absolute_move_outside_the_domes_range_is_refused(camera: IsapiCamera) -> None:
    with pytest.raises(DeviceRefused) as e:
        camera.absolute_move(PTZPosition(10.0, -30.0, 1.0))  # the dome tilts up only to -15°
    assert (e.value.status_code, e.value.sub_status) == ("6", "badParameters")
    with pytest.raises(ValueError):
        camera.absolute_move(PTZPosition(float("nan"), 0.0, 1.0))


def test_snapshot_is_a_jpeg(camera: IsapiCamera) -> None:
    jpeg = camera.snapshot_jpeg()
    assert jpeg[:2] == b"\xff\xd8"
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == IMAGE.shape


def test_snapshot_source_failure_is_a_device_error(ptz: SimulatedPTZ, faults: Faults) -> None:
    def broken() -> bytes:
        raise RuntimeError("renderer crashed")

    with IsapiServer("127.0.0.1", 0, ptz, faults, broken, USER, PASSWORD) as srv:
        with pytest.raises(DeviceRefused) as e:
            connect(srv).snapshot_jpeg()
    assert e.value.sub_status == "deviceError"


def test_unknown_endpoint_names_are_refused(ptz: SimulatedPTZ, faults: Faults) -> None:
    with pytest.raises(ValueError, match="continuous"):
        IsapiServer(
            "127.0.0.1", 0, ptz, faults, encode_jpeg, USER, PASSWORD, unsupported=["continuous"]
        )


def test_clock_offset_is_read_and_large_offsets_warned(
    make_server: ServerFactory, faults: Faults, caplog: pytest.LogCaptureFixture
) -> None:
    cam = connect(make_server(utc_offset_s=8 * 3600))  # localTime in +08:00, timeZone CST-8
    with caplog.at_level(logging.WARNING, logger="towerwatch.devices.isapi"):
        assert abs(cam.measure_clock_offset_s()) < 1.5
        assert not caplog.records
        faults.update({"clock_offset_s": 120.0})
        utc = cam.clock_utc()
    assert utc.tzinfo is not None
    assert (utc - datetime.now(UTC)).total_seconds() == pytest.approx(120.0, abs=1.5)
    assert cam.clock_offset_s == pytest.approx(120.0, abs=1.5)
    assert "left" in caplog.text and "off UTC" in caplog.text


def test_naive_local_time_is_read_in_the_posix_timezone(
    make_server: ServerFactory, faults: Faults
) -> None:
    faults.update({"clock_offset_s": -30.0})
    cam = connect(make_server(utc_offset_s=-5 * 3600, local_time_with_offset=False))
    assert cam.measure_clock_offset_s() == pytest.approx(-30.0, abs=1.5)


def test_stream_uri_uses_the_rtsp_port_of_admin_accesses(make_server: ServerFactory) -> None:
    cam = connect(make_server(rtsp_port=8554))
    assert cam.stream_uri() == "rtsp://127.0.0.1:8554/Streaming/Channels/101"
    cam = connect(make_server(unsupported=["adminAccesses"]))
    assert cam.stream_uri() == "rtsp://127.0.0.1:554/Streaming/Channels/101"


# ---- bad input and faults, each by name ----------------------------------------------------


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port: int = s.getsockname()[1]
    s.close()
    return port


def test_unreachable_host_is_unreachable() -> None:
    cam = IsapiCamera("left", f"http://127.0.0.1:{closed_port()}", USER, PASSWORD)
    t0 = time.monotonic()
    with pytest.raises(Unreachable, match="left"):
        cam.status()
    assert time.monotonic() - t0 < 2.0


def test_wrong_password_is_auth_failed(server: IsapiServer) -> None:
    with pytest.raises(AuthFailed, match="401"):
        connect(server, password=WRONG_PASSWORD).device_info()


def test_auth_fail_fault_refuses_good_credentials(camera: IsapiCamera, faults: Faults) -> None:
    camera.status()
    faults.update({"auth_fail": True})
    with pytest.raises(AuthFailed):
        camera.status()
    faults.update({"auth_fail": False})
    camera.status()  # the session recovers with a fresh challenge


def test_unsupported_call_is_not_supported(make_server: ServerFactory) -> None:
    cam = connect(make_server(unsupported=["absolute", "picture"]))
    with pytest.raises(NotSupported, match="notSupport"):
        cam.absolute_move(PTZPosition(1.0, 1.0, 1.0))
    with pytest.raises(NotSupported):
        cam.snapshot_jpeg()
    cam.status()  # the rest still works


def test_unknown_path_and_wrong_method_answer_like_hikvision(server: IsapiServer) -> None:
    s = requests.Session()
    s.trust_env = False
    s.auth = requests.auth.HTTPDigestAuth(USER, PASSWORD)
    r = s.put(server.base_url + "/ISAPI/PTZCtrl/channels/1/continuous", data=b"<PTZData/>")
    assert r.status_code == 403 and "<subStatusCode>notSupport</subStatusCode>" in r.text
    assert "hikvision.com/ver20/XMLSchema" in r.text and r.headers["Server"] == "App-webs/"
    r = s.get(server.base_url + "/ISAPI/PTZCtrl/channels/1/absolute")
    assert r.status_code == 405 and "methodNotAllowed" in r.text
    r = s.put(server.base_url + "/ISAPI/PTZCtrl/channels/1/absolute", data=b"<PTZData><oops")
    assert r.status_code == 400 and "badXmlFormat" in r.text
    r = s.put(server.base_url + "/ISAPI/PTZCtrl/channels/1/presets/999/goto")
    assert r.status_code == 400 and "badParameters" in r.text
    r = s.get(server.base_url + "/isapi/ptzctrl/channels/1/STATUS")  # paths ignore case
    assert r.status_code == 200 and "<PTZStatus" in r.text


def test_malformed_xml_is_malformed_response(camera: IsapiCamera, server: IsapiServer) -> None:
    server.malformed_xml = True
    for call in (
        camera.status,
        camera.device_info,
        camera.presets,
        lambda: camera.goto_preset("1"),
    ):
        with pytest.raises(MalformedResponse, match="left"):
            call()
    server.malformed_xml = False
    camera.status()


def test_preset_that_does_not_exist_is_refused(camera: IsapiCamera) -> None:
    with pytest.raises(DeviceRefused) as e:
        camera.goto_preset("7")
    assert (e.value.status_code, e.value.sub_status) == ("4", "invalidOperation")
    for bad in ("0", "301", "home", "94"):  # out of range, not an id, a reboot command
        with pytest.raises(ValueError):
            camera.goto_preset(bad)


def test_ptz_fail_fault_is_device_refused(camera: IsapiCamera, faults: Faults) -> None:
    faults.update({"ptz_fail": True})
    with pytest.raises(DeviceRefused) as e:
        camera.goto_preset("1")
    assert (e.value.status_code, e.value.sub_status) == ("3", "deviceError")
    camera.device_info()  # not a PTZ call


def test_slow_response_is_device_timeout(server: IsapiServer, faults: Faults) -> None:
    faults.update({"slow_response_s": 1.5})
    cam = connect(server, read_timeout_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="0.2 s"):
        cam.status()
    assert time.monotonic() - t0 < 1.0
    faults.update({"slow_response_s": 0.0})
    cam.status()


def test_password_never_in_logs_exceptions_or_reprs(
    make_server: ServerFactory, faults: Faults, caplog: pytest.LogCaptureFixture
) -> None:
    srv = make_server()
    caught: list[BaseException] = []

    def attempt(call: Callable[[], object]) -> None:
        try:
            call()
        except (DeviceError, ValueError) as exc:
            caught.append(exc)

    with caplog.at_level(logging.DEBUG):
        good = connect(srv, read_timeout_s=0.2)
        wrong = connect(srv, password=WRONG_PASSWORD)
        gone = IsapiCamera("left", f"http://127.0.0.1:{closed_port()}", USER, PASSWORD)
        attempt(good.status)
        attempt(good.clock_utc)
        attempt(wrong.status)
        attempt(gone.status)
        attempt(lambda: good.goto_preset("7"))
        attempt(lambda: good.goto_preset("94"))
        srv.malformed_xml = True
        attempt(good.status)
        srv.malformed_xml = False
        faults.update({"slow_response_s": 0.5})
        attempt(good.status)
        faults.update({"slow_response_s": 0.0, "clock_offset_s": 999.0})
        attempt(good.clock_utc)
    assert len(caught) == 6
    texts = [caplog.text, repr(good), str(good), repr(wrong), repr(srv)]
    for exc in caught:
        chain: BaseException | None = exc
        while chain is not None:
            texts += [str(chain), repr(chain)]
            chain = chain.__cause__ or chain.__context__
    for secret in (PASSWORD, WRONG_PASSWORD):
        assert all(secret not in t for t in texts)
    assert "left" in caplog.text  # the logs did record the calls


def test_settings_style_secret_is_accepted(server: IsapiServer) -> None:
    class Secret:
        def get_secret_value(self) -> str:
            return PASSWORD

        def __repr__(self) -> str:
            return "Secret('**********')"

    status = IsapiCamera("left", server.base_url, USER, Secret()).status()
    assert 0.0 <= status.position.pan_deg < 360.0


def test_base_url_with_credentials_is_refused() -> None:
    with pytest.raises(ValueError) as e:
        IsapiCamera("left", f"http://{USER}:{PASSWORD}@127.0.0.1:80", USER, PASSWORD)
    assert PASSWORD not in str(e.value)


# ---- digest auth on the wire -------------------------------------------------------------


def challenge(resp: requests.Response) -> dict[str, str]:
    header = resp.headers["WWW-Authenticate"]
    assert header.startswith("Digest ")
    return dict(re.findall(r'(\w+)="([^"]*)"', header))


def authorization(
    method: str, uri: str, chal: dict[str, str], nc: str = "00000001", cnonce: str = "0a4f113b"
) -> str:
    """A digest Authorization header computed by hand (RFC 7616, MD5, qop=auth)."""

    def md5(s: str) -> str:
        return hashlib.md5(s.encode()).hexdigest()

    ha1, ha2 = md5(f"{USER}:{chal['realm']}:{PASSWORD}"), md5(f"{method}:{uri}")
    resp = md5(f"{ha1}:{chal['nonce']}:{nc}:{cnonce}:auth:{ha2}")
    return (
        f'Digest username="{USER}", realm="{chal["realm"]}", nonce="{chal["nonce"]}", '
        f'uri="{uri}", response="{resp}", qop=auth, nc={nc}, cnonce="{cnonce}"'
    )


def test_digest_challenge_replay_and_stale_nonce(make_server: ServerFactory) -> None:
    srv = make_server(nonce_ttl_s=0.3)
    uri = "/ISAPI/PTZCtrl/channels/1/status"
    s = requests.Session()
    s.trust_env = False
    first = s.get(srv.base_url + uri)
    chal = challenge(first)
    assert first.status_code == 401 and chal["qop"] == "auth" and chal["stale"] == "FALSE"
    assert chal["realm"].startswith("IP Camera(") and "opaque" not in chal
    auth = authorization("GET", uri, chal)
    assert s.get(srv.base_url + uri, headers={"Authorization": auth}).status_code == 200
    replay = s.get(srv.base_url + uri, headers={"Authorization": auth})
    assert replay.status_code == 401
    other_uri = authorization("GET", "/ISAPI/System/deviceInfo", chal, nc="00000002")
    assert s.get(srv.base_url + uri, headers={"Authorization": other_uri}).status_code == 401
    time.sleep(0.4)
    late = s.get(
        srv.base_url + uri, headers={"Authorization": authorization("GET", uri, chal, "3")}
    )
    assert late.status_code == 401 and challenge(late)["stale"] == "TRUE"


def test_expired_nonces_are_renewed_transparently(make_server: ServerFactory) -> None:
    cam = connect(make_server(nonce_ttl_s=0.2))
    first = cam.status()
    time.sleep(0.3)
    again = cam.status()  # stale="TRUE" -> requests answers the fresh challenge
    assert again.position == first.position


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_curl_with_digest_reads_the_status(server: IsapiServer) -> None:
    def curl(password: str, *extra: str) -> tuple[str, str]:
        cmd = ["curl", "--silent", "--show-error", "--noproxy", "*", "--max-time", "5"]
        cmd += ["--digest", "-u", f"{USER}:{password}", "-w", "\n%{http_code}", *extra]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=10, check=True)
        body, _, code = out.stdout.rpartition("\n")
        return code, body

    code, body = curl(PASSWORD, server.base_url + "/ISAPI/PTZCtrl/channels/1/status")
    assert code == "200" and "<azimuth>100</azimuth>" in body
    code, body = curl(
        PASSWORD, "-X", "PUT", server.base_url + "/ISAPI/PTZCtrl/channels/1/presets/2/goto"
    )
    assert code == "200" and "<statusCode>1</statusCode>" in body
    code, _ = curl(WRONG_PASSWORD, server.base_url + "/ISAPI/System/deviceInfo")
    assert code == "401"
