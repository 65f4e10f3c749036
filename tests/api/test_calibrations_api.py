"""Recalibration through the API: survey upload (422 / inactive), list, detail, activation.

The survey comes from the demo scene's simulated poles; the daemon is a FakeMonitor whose
reference capture can fail, be busy or return unusable frames.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from api_fakes import (
    CURSOR_KEY,
    T0,
    FakeMonitor,
    auth,
    count_rows,
    fake_images,
    good_survey,
)
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api import create_app
from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import project
from towerwatch.sim.observe import pole_markers, true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import load_scene
from towerwatch.storage.alarms import (
    ClearanceObservation,
    clearance_fingerprint,
    upsert_clearance_alarm,
)
from towerwatch.storage.calibrations import add_calibration, get_active_calibration
from towerwatch.storage.models import Audit, Calibration

UPLOAD = "/api/v1/admin/calibrations"
LIST = "/api/v1/calibrations"
VIEW = "span12"


@pytest.fixture
def monitor(factory: sessionmaker[Session]) -> FakeMonitor:
    return FakeMonitor(factory, views=(VIEW,))


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    path = tmp_path / "data"
    path.mkdir()
    return path


@pytest.fixture
def client(
    factory: sessionmaker[Session], monitor: FakeMonitor, data_dir: Path
) -> Iterator[TestClient]:
    app = create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor, data_dir=data_dir)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def survey() -> dict[str, Any]:
    return good_survey(seed=3)


def _upload(client: TestClient, tokens: dict[str, str], body: Any, **params: Any):
    return client.post(UPLOAD, json=body, params=params, headers=auth(tokens["admin"]))


def _activate(client: TestClient, tokens: dict[str, str], calibration_id: int):
    return client.post(f"{UPLOAD}/{calibration_id}/activate", headers=auth(tokens["admin"]))


def _seed_active(client: TestClient, tokens: dict[str, str], survey: dict[str, Any]) -> int:
    """Upload and activate one calibration through the API; its id."""
    cal_id = _upload(client, tokens, survey).json()["id"]
    assert _activate(client, tokens, cal_id).status_code == 200
    return int(cal_id)


# -- upload -------------------------------------------------------------------------------


def test_good_survey_is_stored_inactive_with_residuals(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], survey
) -> None:
    response = _upload(client, tokens, survey)
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["view"] == VIEW  # the daemon's only view
    assert body["active"] is False and body["activated_at"] is None
    assert body["method"] == "resection"
    # 0.3 px click noise: both cameras reproject at about that.
    assert set(body["rms_px"]) == {"left", "right"}
    assert all(0.1 < body["rms_px"][side] < 0.8 for side in ("left", "right"))
    assert body["baseline_m"] == pytest.approx(2.0, abs=0.5)
    assert all(body["focal_px"][side] > 1000 for side in ("left", "right"))
    ids = {p["id"] for p in survey["points"] if p["left"] is not None}
    assert set(body["residuals_px"]["left"]) == ids
    assert body["residuals"]["left"]["points"] == len(ids)
    du, dv = body["residuals_px"]["left"][next(iter(ids))]
    assert math.hypot(du, dv) <= body["residuals"]["left"]["max_px"] + 1e-9
    with factory() as s:
        row = s.get(Calibration, body["id"])
        assert row is not None and row.active is False
        assert row.document["format"] == "towerwatch.calibration/1"
        assert row.rms_px == pytest.approx(max(body["rms_px"].values()))
        audit = s.scalars(select(Audit).where(Audit.action == "calibration.upload")).one()
        assert (audit.who, audit.target) == ("admin-key", f"calibration:{body['id']}")


def test_upload_options_reach_the_calibration(
    client: TestClient, tokens: dict[str, str], survey
) -> None:
    response = _upload(client, tokens, survey, method="planes", regulate_focal="true")
    assert response.status_code == 201, response.text
    assert response.json()["method"].startswith("planes")


def _survey_with(survey: dict[str, Any], **changes: Any) -> dict[str, Any]:
    return {**survey, **changes}


BAD_SURVEYS = {
    "wrong-format": lambda s: _survey_with(s, format="towerwatch.survey/0"),
    "no-points": lambda s: _survey_with(s, points=[]),
    "three-points": lambda s: _survey_with(s, points=s["points"][:3]),
    "point-without-id": lambda s: _survey_with(s, points=[{"xyz": [0, 0, 0]}, *s["points"]]),
    "text-coordinate": lambda s: _survey_with(
        s, points=[{**s["points"][0], "xyz": ["a", 1, 2]}, *s["points"][1:]]
    ),
    "all-markers-one-spot": lambda s: _survey_with(
        s, points=[{**p, "xyz": [0.0, 50.0, 1.0], "left": [900.0, 500.0]} for p in s["points"]]
    ),
    "no-right-image": lambda s: _survey_with(s, points=[{**p, "right": None} for p in s["points"]]),
    "bad-image-size": lambda s: _survey_with(s, image_size=[0, 1080]),
    # Lab intrinsics that pass parsing but break OpenCV's PnP: still a 422, not a 500.
    "zero-lab-K": lambda s: _survey_with(
        s, intrinsics={"left": {"K": [[0, 0, 0], [0, 0, 0], [0, 0, 1]], "dist": [0] * 5}}
    ),
}


@pytest.mark.parametrize("make_bad", list(BAD_SURVEYS.values()), ids=list(BAD_SURVEYS))
def test_survey_that_cannot_calibrate_is_422_and_nothing_changes(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], survey, make_bad
) -> None:
    active_id = _seed_active(client, tokens, survey)
    stored = count_rows(factory, Calibration)
    response = _upload(client, tokens, make_bad(survey))
    assert response.status_code == 422, response.text
    (error,) = response.json()["detail"]
    assert error["loc"] == ["body"]
    assert error["msg"] and "\n" not in error["msg"]
    assert count_rows(factory, Calibration) == stored
    with factory() as s:
        active = get_active_calibration(s, VIEW)
        assert active is not None and active.id == active_id


@pytest.mark.parametrize(
    "raw",
    [b"[]", b'"survey"', b"{not json", b"", b'{"format": "towerwatch.survey/1", "x": 1e999999}'],
)
def test_junk_upload_body_is_422_never_5xx(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], raw: bytes
) -> None:
    headers = {**auth(tokens["admin"]), "Content-Type": "application/json"}
    response = client.post(UPLOAD, content=raw, headers=headers)
    assert response.status_code == 422, response.text
    assert count_rows(factory, Calibration) == 0


def test_huge_survey_is_413(client: TestClient, tokens: dict[str, str], survey) -> None:
    points = survey["points"] * 200  # about 1 MB
    response = _upload(client, tokens, _survey_with(survey, points=points))
    assert response.status_code == 413


def test_upload_view_rules(
    factory: sessionmaker[Session], tokens: dict[str, str], data_dir: Path, survey
) -> None:
    def upload(monitor: FakeMonitor | None, **params: Any):
        app = create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor, data_dir=data_dir)
        with TestClient(app) as c:
            return _upload(c, tokens, survey, **params)

    two = FakeMonitor(factory, views=("span12", "span13"))
    for response in (upload(None), upload(two), upload(two, view="span99")):
        assert response.status_code == 422, response.text
        assert response.json()["detail"][0]["loc"] == ["query", "view"]
    assert upload(two, view="span13").json()["view"] == "span13"
    assert upload(None, view="anything").json()["view"] == "anything"
    bad = upload(None, view="../x")
    assert bad.status_code == 422
    assert bad.json()["detail"][0]["loc"] == ["query", "view"]
    assert upload(two, view="span13", method="bundle").status_code == 422


# -- list and detail ----------------------------------------------------------------------


def test_list_and_detail(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], survey
) -> None:
    first = _seed_active(client, tokens, survey)
    second = _upload(client, tokens, survey).json()["id"]
    with factory.begin() as s:  # a hand-written document with only the required fields
        minimal = add_calibration(
            s, "span13", {"format": "towerwatch.calibration/1"}, "manual", None, "cli", T0
        ).id
    headers = auth(tokens["viewer"])
    items = client.get(LIST, headers=headers).json()["items"]
    assert {item["id"] for item in items} == {first, second, minimal}
    assert "document" not in items[0]
    by_id = {item["id"]: item for item in items}
    assert by_id[first]["active"] is True and by_id[second]["active"] is False
    assert by_id[minimal]["rms_px"] == {"left": None, "right": None}
    assert by_id[minimal]["residuals"]["left"] == {"points": 0, "rms_px": None, "max_px": None}
    only = client.get(LIST, params={"view": "span13"}, headers=headers).json()["items"]
    assert [item["id"] for item in only] == [minimal]
    detail = client.get(f"{LIST}/{first}", headers=headers).json()
    assert detail["document"]["format"] == "towerwatch.calibration/1"
    assert detail["reference_frames"] == {
        "left": f"calibrations/cal-{first}.left.png",
        "right": f"calibrations/cal-{first}.right.png",
    }
    assert detail["ptz_poses"]["left"]["pan_deg"] == 12.5


@pytest.mark.parametrize(("path", "code"), [("999999", 404), ("0", 422), ("x", 422)])
def test_bad_calibration_ids(client: TestClient, tokens: dict[str, str], path, code) -> None:
    assert client.get(f"{LIST}/{path}", headers=auth(tokens["viewer"])).status_code == code
    assert client.post(f"{UPLOAD}/{path}/activate", headers=auth(tokens["admin"])).status_code == (
        code
    )


# -- activation ---------------------------------------------------------------------------


def test_recalibration_flow(
    client: TestClient,
    tokens: dict[str, str],
    factory: sessionmaker[Session],
    monitor: FakeMonitor,
    data_dir: Path,
    survey,
) -> None:
    old = _seed_active(client, tokens, survey)
    # A bad survey: refused, nothing stored, the old calibration stays.
    stored = count_rows(factory, Calibration)
    bad = _upload(client, tokens, _survey_with(survey, points=survey["points"][:2]))
    assert bad.status_code == 422
    assert count_rows(factory, Calibration) == stored
    new = _upload(client, tokens, good_survey(seed=4)).json()["id"]
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == old  # type: ignore[union-attr]
    response = _activate(client, tokens, new)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["active"] is True and body["activated_at"].endswith("Z")
    assert body["ptz_poses"] == monitor.ptz_poses
    for side in ("left", "right"):
        rel = f"calibrations/cal-{new}.{side}.png"
        assert body["reference_frames"][side] == rel
        written = cv2.imread(str(data_dir / rel), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(written, monitor.images[side])  # PNG: lossless
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == new  # type: ignore[union-attr]
        assert s.get(Calibration, old).active is False  # type: ignore[union-attr]
        audit = s.scalars(select(Audit).where(Audit.action == "calibration.activate")).all()
        assert [a.target for a in audit] == [f"calibration:{old}", f"calibration:{new}"]
        assert audit[-1].details["previous"] == [old]  # type: ignore[index]
        assert audit[-1].who == "admin-key"
    # The daemon was told after the commit: reloading then finds the new calibration.
    assert monitor.changed[-1] == (VIEW, new)


@pytest.mark.parametrize(
    ("failure", "code"),
    [
        ("capture", 503),
        ("off-preset", 409),
        ("busy", 409),
        ("images", 503),
        ("daemon", 503),
        ("gone-view", 409),
    ],
)
def test_failed_activation_keeps_the_old_calibration(
    client: TestClient,
    tokens: dict[str, str],
    factory: sessionmaker[Session],
    monitor: FakeMonitor,
    data_dir: Path,
    survey,
    failure: str,
    code: int,
) -> None:
    old = _seed_active(client, tokens, survey)
    new = _upload(client, tokens, survey).json()["id"]
    notified = len(monitor.changed)
    if failure == "capture":
        monitor.capture_error = "right camera not at its preset"
    elif failure == "off-preset":
        monitor.off_preset = "the left dome stands 7.50° from its preset 1"
    elif failure == "busy":
        monitor.busy.add(VIEW)
    elif failure == "images":
        monitor.images = {"left": monitor.images["left"], "right": np.zeros((0, 0), np.uint8)}
    elif failure == "daemon":
        monitor.daemon_error = "daemon stopping"
    else:
        monitor.views = ("span13",)
    response = _activate(client, tokens, new)
    assert response.status_code == code, response.text
    if failure == "capture":
        assert "right camera not at its preset" in response.json()["detail"]
    if failure == "off-preset":
        assert "stands 7.50° from its preset 1" in response.json()["detail"]
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == old  # type: ignore[union-attr]
        assert s.get(Calibration, new).active is False  # type: ignore[union-attr]
        assert s.get(Calibration, new).reference_left_path is None  # type: ignore[union-attr]
    assert not (data_dir / f"calibrations/cal-{new}.right.png").exists()
    assert len(monitor.changed) == notified


@pytest.mark.parametrize("problem", ["document", "frame-size"])
def test_calibration_that_cannot_serve_the_cameras_is_not_activated(
    client: TestClient,
    tokens: dict[str, str],
    factory: sessionmaker[Session],
    monitor: FakeMonitor,
    survey,
    problem: str,
) -> None:
    old = _seed_active(client, tokens, survey)
    if problem == "document":  # e.g. a row written by another tool
        with factory.begin() as s:
            document = {"format": "towerwatch.calibration/1", "image_size": [1920, 1080]}
            new = add_calibration(s, VIEW, document, "manual", None, "cli", T0).id
    else:  # the cameras stream at another resolution than the survey's
        new = _upload(client, tokens, survey).json()["id"]
        monitor.images = fake_images((1280, 720))
    response = _activate(client, tokens, new)
    assert response.status_code == 409, response.text
    expected = "calibration.left" if problem == "document" else "1280x720"
    assert expected in response.json()["detail"]
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == old  # type: ignore[union-attr]


def test_activation_needs_a_daemon_and_a_data_dir(
    factory: sessionmaker[Session], tokens: dict[str, str], data_dir: Path
) -> None:
    with factory.begin() as s:
        cal_id = add_calibration(s, VIEW, {"format": "x"}, "manual", None, "cli", T0).id
    monitor = FakeMonitor(factory, views=(VIEW,))
    for app in (
        create_app(factory, cursor_key=CURSOR_KEY, data_dir=data_dir),
        create_app(factory, cursor_key=CURSOR_KEY, monitor=monitor),
    ):
        with TestClient(app) as c:
            response = _activate(c, tokens, cal_id)
        assert response.status_code == 503, response.text
    with factory() as s:
        assert get_active_calibration(s, VIEW) is None


def test_reactivating_switches_back(
    client: TestClient, tokens: dict[str, str], factory: sessionmaker[Session], survey
) -> None:
    first = _seed_active(client, tokens, survey)
    second = _seed_active(client, tokens, survey)
    assert _activate(client, tokens, first).status_code == 200
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == first  # type: ignore[union-attr]
        assert s.get(Calibration, second).active is False  # type: ignore[union-attr]


def test_activation_over_an_active_clearance_alarm_needs_force(
    client: TestClient,
    tokens: dict[str, str],
    factory: sessionmaker[Session],
    monitor: FakeMonitor,
    data_dir: Path,
    survey,
) -> None:
    old = _seed_active(client, tokens, survey)
    new = _upload(client, tokens, survey).json()["id"]
    with factory() as s:
        upsert_clearance_alarm(
            s,
            ClearanceObservation(
                view=VIEW,
                fingerprint=clearance_fingerprint(VIEW, -24.0, 250.0),
                severity="critical",
                clearance_m=3.7,
                height_m=21.0,
                position_gcs=(-24.0, 250.0, 21.0),
                seen_at=T0,
                conductor="A",
            ),
        )
        s.commit()
    notified = len(monitor.changed)
    refused = _activate(client, tokens, new)
    assert refused.status_code == 409, refused.text
    assert "1 active clearance alarm" in refused.json()["detail"]
    assert "force=true" in refused.json()["detail"]
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == old  # type: ignore[union-attr]
    assert not (data_dir / f"calibrations/cal-{new}.left.png").exists()
    assert len(monitor.changed) == notified
    forced = client.post(
        f"{UPLOAD}/{new}/activate", params={"force": "true"}, headers=auth(tokens["admin"])
    )
    assert forced.status_code == 200, forced.text
    with factory() as s:
        assert get_active_calibration(s, VIEW).id == new  # type: ignore[union-attr]
        audit = s.scalars(select(Audit).where(Audit.action == "calibration.activate")).all()
        assert audit[-1].details["forced_over_alarms"] == 1  # type: ignore[index]
        assert "forced_over_alarms" not in audit[0].details  # type: ignore[operator]


# -- proposals ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def demo_frames() -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Rendered demo frames at the true cameras, the markers to find, nominal cameras off
    by 0.2 deg and 2 % in focal (a PTZ reading and the focal of its zoom)."""
    scene = load_scene("demo")
    renderer = Renderer(scene)
    cams = dict(zip(("left", "right"), true_cameras(scene), strict=True))
    images = {
        side: renderer.render(cam, np.random.default_rng(k))
        for k, (side, cam) in enumerate(cams.items())
    }
    turn = cv2.Rodrigues(np.radians([0.2, -0.1, 0.05]).reshape(3, 1))[0]
    nominal = {}
    for side, cam in cams.items():
        K = cam.K.copy()
        K[0, 0] *= 1.02
        K[1, 1] *= 1.02
        nominal[side] = replace(cam, K=K).with_pose(turn @ cam.R, turn @ cam.t)
    document = calibration_to_dict(
        StereoCalibration(scene.image_size, nominal["left"], nominal["right"])
    )
    markers = {
        "points": [
            {"id": marker_id, "pole": pole, "xyz": [float(v) for v in X]}
            for marker_id, pole, X in pole_markers(scene)
        ]
    }
    return images, markers, document


def test_a_proposal_finds_the_markers_in_the_cameras_frames(
    client: TestClient,
    tokens: dict[str, str],
    monitor: FakeMonitor,
    factory: sessionmaker[Session],
    demo_frames,
) -> None:
    images, markers, nominal = demo_frames
    monitor.images = {side: image.copy() for side, image in images.items()}
    proposals = f"{UPLOAD}/proposals"
    answer = client.post(
        proposals, json={**markers, "nominal": nominal}, headers=auth(tokens["admin"])
    )
    assert answer.status_code == 200, answer.text
    body = answer.json()
    n = len(markers["points"])
    assert body["found"]["left"] >= 0.8 * n and body["found"]["right"] >= 0.8 * n, body["found"]
    assert body["centroid_sigma_px"] < 0.2
    survey = body["survey"]
    scene = load_scene("demo")
    truth = dict(zip(("left", "right"), true_cameras(scene), strict=True))
    xyz = {p["id"]: np.array(p["xyz"]) for p in markers["points"]}
    for point in survey["points"]:
        for side in ("left", "right"):
            if point[side] is not None:  # found: within a fraction of a pixel of the truth
                true_uv = project(truth[side], xyz[point["id"]][None])[0]
                assert np.hypot(*(np.array(point[side]) - true_uv)) < 0.5, point
    unresolved = {(u["id"], u["side"]) for u in body["unresolved"]}
    nulls = {(p["id"], s) for p in survey["points"] for s in ("left", "right") if p[s] is None}
    assert unresolved == nulls  # every null is listed with its reason
    # The reviewed survey uploads and calibrates; nothing was stored by the proposal itself.
    uploaded = _upload(client, tokens, survey)
    assert uploaded.status_code == 201, uploaded.text
    with factory() as s:
        audit = s.scalars(select(Audit).where(Audit.action == "calibration.propose")).all()
        assert len(audit) == 1 and audit[0].who == "admin-key"
    # Without nominal cameras, an active calibration or mounts: 409 naming the problem.
    refused = client.post(proposals, json=markers, headers=auth(tokens["admin"]))
    assert refused.status_code == 409 and "nominal" in refused.json()["detail"]
    assert "mount" in refused.json()["detail"]
    # With the cameras' mounts in the config, their PTZ poses give the nominal.
    monitor.mount_nominal = calibration_from_dict(nominal)
    by_mounts = client.post(proposals, json=markers, headers=auth(tokens["admin"]))
    assert by_mounts.status_code == 200, by_mounts.text
    assert by_mounts.json()["found"] == body["found"]
    assert monitor.nominal_asked_for == by_mounts.json()["ptz_poses"]  # the capture's poses
    assert client.post(proposals, json=markers, headers=auth(tokens["operator"])).status_code == 403


def test_a_proposal_on_frames_without_markers_is_422_with_the_reason(
    client: TestClient, tokens: dict[str, str], demo_frames
) -> None:
    _, markers, nominal = demo_frames  # the fake daemon's striped frames show no poles
    answer = client.post(
        f"{UPLOAD}/proposals", json={**markers, "nominal": nominal}, headers=auth(tokens["admin"])
    )
    assert answer.status_code == 422, answer.text
    assert "line up" in answer.json()["detail"][0]["msg"]
    bad = client.post(f"{UPLOAD}/proposals", json={"points": []}, headers=auth(tokens["admin"]))
    assert bad.status_code == 422 and "markers" in bad.json()["detail"][0]["msg"]
