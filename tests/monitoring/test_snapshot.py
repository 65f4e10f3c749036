"""The Fig. 17 snapshot: what is drawn where, and the atomic write under data_dir."""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

from towerwatch.geometry.camera import Camera, project, rays_gcs
from towerwatch.geometry.conductor import Catenary, clearance_to
from towerwatch.geometry.ptz import R_from_pan_tilt
from towerwatch.monitoring import snapshot as snapshot_mod
from towerwatch.monitoring.rules import Decision
from towerwatch.monitoring.snapshot import annotate_fig17, snapshot_relpath, write_snapshot

AT = datetime(2026, 6, 1, 12, 30, 5, tzinfo=UTC)
GREY = 90


@pytest.fixture(scope="module")
def camera() -> Camera:
    """A camera 13 m up at the GCS origin looking along +y, slightly down (demo-like)."""
    K = np.array([[5200.0, 0.0, 960.0], [0.0, 5200.0, 540.0], [0.0, 0.0, 1.0]])
    R = R_from_pan_tilt(0.0, 3.5, 0.0)
    return Camera(K, np.zeros(5), R, -R @ np.array([-1.0, 0.0, 13.0]))


@pytest.fixture(scope="module")
def conductors() -> tuple[Catenary, ...]:
    return tuple(
        Catenary.from_sag(name, [x, 0.0, z], [x, 380.0, z + 2.0], 10.0)
        for name, x, z in (("A", -7.0, 25.0), ("B", 0.0, 29.0), ("C", 7.0, 25.0))
    )


def _decision(X: tuple[float, float, float], cat: Catenary, severity: str = "critical") -> Decision:
    c = clearance_to(cat, X)
    return Decision(
        view="span1",
        fingerprint="span1:clearance:0:0",
        object_class="crane",
        severity=severity,  # type: ignore[arg-type]
        clearance_m=c.distance_m,
        vertical_m=c.vertical_m,
        horizontal_m=c.horizontal_m,
        conservative_clearance_m=c.distance_m - 0.2,
        conservative_vertical_m=c.vertical_m - 0.2,
        sigma_clearance_m=0.2,
        sigma_vertical_m=0.2,
        height_m=X[2],
        position_gcs=X,
        conductor=cat.name,
    )


def _colour_near(img: np.ndarray, uv: np.ndarray, bgr: tuple[int, int, int], r: int) -> int:
    """Pixels within r of uv close to colour bgr."""
    u, v = int(round(uv[0])), int(round(uv[1]))
    patch = img[max(v - r, 0) : v + r + 1, max(u - r, 0) : u + r + 1].astype(int)
    return int(np.sum(np.all(np.abs(patch - np.array(bgr)) < 40, axis=2)))


def test_top_point_nearest_conductor_point_and_conductors_are_drawn_where_they_project(
    camera: Camera, conductors: tuple[Catenary, ...]
) -> None:
    image = np.full((1080, 1920, 3), GREY, np.uint8)
    top = (-5.0, 250.0, 21.0)
    d = _decision(top, conductors[0])
    out = annotate_fig17(image, camera, [d], conductors, view="span1", at=AT)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.array_equal(image, np.full_like(image, GREY)), "the input must not be drawn on"
    uv_top = project(camera, np.array([top]))[0]
    near = clearance_to(conductors[0], top).nearest_gcs
    uv_near = project(camera, near[None])[0]
    radius = 14
    # The red circle ring passes ~radius px from the top point, the blue one from the nearest.
    assert _colour_near(out, uv_top, snapshot_mod._RED, radius + 3) > 20
    assert _colour_near(out, uv_near, snapshot_mod._BLUE, radius + 3) > 20
    assert _colour_near(out, uv_top, snapshot_mod._BLUE, 3) == 0
    # The clearance segment passes through the midpoint of the two.
    mid = 0.5 * (uv_top + uv_near)
    assert _colour_near(out, mid, snapshot_mod._LINE, 3) > 0
    # Conductor B is drawn (white) where it projects, far from any annotation.
    on_b = project(camera, conductors[1].point_at(300.0)[None])[0]
    assert _colour_near(out, on_b, snapshot_mod._CONDUCTOR, 2) > 0
    # The panel darkens the upper-left corner and carries text.
    corner = out[15:60, 15:400]
    assert corner.mean() < GREY and (corner > 200).any()


def test_the_panel_leaves_the_upper_left_corner_when_it_would_hide_a_point(
    camera: Camera, conductors: tuple[Catenary, ...]
) -> None:
    image = np.full((1080, 1920, 3), GREY, np.uint8)
    ray = rays_gcs(camera, [(60.0, 60.0)])[0]
    top = tuple(float(v) for v in camera.center_gcs + 150.0 * ray)
    out = annotate_fig17(image, camera, [_decision(top, conductors[0])], conductors, at=AT)
    uv = project(camera, np.array([top]))[0]
    assert _colour_near(out, uv, snapshot_mod._RED, 17) > 20  # the circle shows
    assert out[1000:1060, 15:300].mean() < GREY - 10  # the panel went to the lower left


def test_labels_of_nearby_alarms_are_stacked_not_overlaid() -> None:
    image = np.full((300, 600, 3), GREY, np.uint8)
    placed: list[tuple[int, int, int, int]] = []
    for text in ("#1 10.10 +/- 0.60 m", "#2 10.22 +/- 0.60 m", "#3 9.90 +/- 0.50 m"):
        snapshot_mod._label(image, text, (100, 100), (0, 215, 255), 1.0, placed)
    for i, a in enumerate(placed):
        for b in placed[i + 1 :]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (a, b)
    assert [r[1] for r in placed] == sorted(r[1] for r in placed)  # each below the last


def test_points_behind_the_camera_or_unknown_conductors_do_not_break_the_drawing(
    camera: Camera, conductors: tuple[Catenary, ...]
) -> None:
    image = np.full((540, 960, 3), GREY, np.uint8)
    behind = _decision((0.0, -50.0, 10.0), conductors[1])
    unknown = Decision(**{**_decision((3.0, 200.0, 8.0), conductors[2]).__dict__, "conductor": "Z"})
    out = annotate_fig17(image, camera, [behind, unknown], conductors, at=AT)
    assert out.shape == image.shape
    assert not np.array_equal(out, image)


def test_a_grey_or_wrong_shape_image_is_refused(camera: Camera) -> None:
    with pytest.raises(ValueError, match="uint8 image"):
        annotate_fig17(np.zeros((100, 100), np.uint8), camera, [], ())


def test_write_snapshot_puts_a_decodable_jpeg_at_the_dated_relative_path(tmp_path: Path) -> None:
    image = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    rel = write_snapshot(tmp_path, "span1", 42, image, at=AT)
    assert rel == "snapshots/span1/2026-06-01/cycle-42.jpg"
    back = cv2.imread(str(tmp_path / rel))
    assert back is not None and back.shape == image.shape
    assert [p.name for p in (tmp_path / rel).parent.iterdir()] == ["cycle-42.jpg"]  # no temp left


def test_the_relative_path_uses_the_utc_date_and_refuses_path_like_views() -> None:
    from datetime import timedelta, timezone

    late = datetime(2026, 6, 1, 23, 30, tzinfo=UTC).astimezone(timezone(timedelta(hours=8)))
    assert snapshot_relpath("v", 1, late).as_posix() == "snapshots/v/2026-06-01/cycle-1.jpg"
    for bad in ("", "a/b", ".."):
        with pytest.raises(ValueError, match="directory name"):
            snapshot_relpath(bad, 1, AT)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_a_read_only_data_dir_raises_oserror_and_leaves_nothing(tmp_path: Path) -> None:
    (tmp_path / "snapshots").mkdir()
    (tmp_path / "snapshots").chmod(0o500)
    try:
        with pytest.raises(OSError):
            write_snapshot(tmp_path, "span1", 1, np.zeros((8, 8, 3), np.uint8), at=AT)
    finally:
        (tmp_path / "snapshots").chmod(0o700)
    assert not list((tmp_path / "snapshots").rglob("*.jpg"))


def test_a_failing_write_raises_oserror(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def full(*_a: object, **_k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(snapshot_mod, "write_atomic", full)
    with pytest.raises(OSError, match="No space"):
        write_snapshot(tmp_path, "span1", 1, np.zeros((8, 8, 3), np.uint8), at=AT)
