"""Change detection on rendered demo frames: the crane drives in, nothing else moves."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.camera import Camera, project
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import Scene, load_scene
from towerwatch.vision.change import ChangeParams, changed_regions

Image = NDArray[np.uint8]
CRANE_FOOT = (-24.0, 250.0, 0.0)  # where the demo drives the crane
DRIFT_DEG = (0.05, -0.03)  # pan, tilt of the current frame against the reference


def _with_crane(scene: Scene) -> Scene:
    obstacles = tuple(
        dataclasses.replace(o, foot_gcs=CRANE_FOOT) if o.name == "crane" else o
        for o in scene.obstacles
    )
    return dataclasses.replace(scene, obstacles=obstacles)


def _crane_top_gcs(scene: Scene) -> NDArray[np.float64]:
    crane = next(o for o in _with_crane(scene).obstacles if o.name == "crane")
    return np.array(crane.foot_gcs) + np.array([0.0, 0.0, crane.height_m])


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def renderers(demo: Scene) -> tuple[Renderer, Renderer]:
    """(clear corridor, crane driven in), sharing the painted ground."""
    clear = Renderer(demo)
    return clear, clear.with_scene(_with_crane(demo))


@pytest.fixture(scope="module")
def cams(demo: Scene) -> tuple[Camera, Camera]:
    """(reference camera, the same dome drifted by DRIFT_DEG)."""
    home = preset_position(demo.left)
    drifted = PTZPosition(home.pan_deg + DRIFT_DEG[0], home.tilt_deg + DRIFT_DEG[1], home.zoom)
    return camera_at(demo.left, home), camera_at(demo.left, drifted)


@pytest.fixture(scope="module")
def reference(renderers: tuple[Renderer, Renderer], cams: tuple[Camera, Camera]) -> Image:
    return renderers[0].render(cams[0], rng=np.random.default_rng(100))


def _R_delta(ref: Camera, cur: Camera) -> NDArray[np.float64]:
    R: NDArray[np.float64] = cur.R @ ref.R.T  # x_cam_cur = R_delta x_cam_ref
    return R


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_unchanged_scene_gives_no_region(
    renderers: tuple[Renderer, Renderer],
    cams: tuple[Camera, Camera],
    reference: Image,
    seed: int,
) -> None:
    current = renderers[0].render(cams[0], rng=np.random.default_rng(seed))
    assert changed_regions(reference, current, cams[0].K, np.eye(3)) == []


@pytest.mark.parametrize("seed", [4, 5])
def test_unchanged_scene_with_rotation_drift_gives_no_region(
    renderers: tuple[Renderer, Renderer],
    cams: tuple[Camera, Camera],
    reference: Image,
    seed: int,
) -> None:
    current = renderers[0].render(cams[1], rng=np.random.default_rng(seed))
    R_delta = _R_delta(*cams)
    assert changed_regions(reference, current, cams[0].K, R_delta) == []
    # without the drift correction the whole textured view "changes": the warp matters
    assert changed_regions(reference, current, cams[0].K, np.eye(3)) != []


@pytest.mark.parametrize("drifted", [False, True])
def test_crane_driving_in_is_found_in_current_pixels(
    demo: Scene,
    renderers: tuple[Renderer, Renderer],
    cams: tuple[Camera, Camera],
    reference: Image,
    drifted: bool,
) -> None:
    cam_now = cams[1] if drifted else cams[0]
    current = renderers[1].render(cam_now, rng=np.random.default_rng(7))
    R_delta = _R_delta(cams[0], cam_now)
    regions = changed_regions(reference, current, cams[0].K, R_delta)
    assert regions, "the crane was not seen"
    areas = [r.area_px for r in regions]
    assert areas == sorted(areas, reverse=True)
    crane = regions[0]
    # in CURRENT pixels: the drifted camera sees the top ~4 px away from where the reference did
    top_now = project(cam_now, _crane_top_gcs(demo))[0]
    foot_now = project(cam_now, np.array(CRANE_FOOT))[0]
    assert abs(crane.top_uv[0] - top_now[0]) < 8.0 and -5.0 < top_now[1] - crane.top_uv[1] < 5.0
    u0, v0, u1, v1 = crane.bbox_px
    assert u0 <= foot_now[0] < u1 and v0 <= top_now[1] + 3 and foot_now[1] - 10 < v1
    assert crane.mask.shape == current.shape[:2] and crane.mask.dtype == np.uint8
    assert int(np.count_nonzero(crane.mask)) == crane.area_px
    assert set(np.unique(crane.mask).tolist()) == {0, 255}
    fu, fv = np.round(foot_now).astype(int)
    assert crane.mask[fv - 6 : fv + 1, fu - 10 : fu + 11].any()  # the mast's foot is in it
    # nothing else changed: every region lies on the crane (the hook hangs from its jib)
    for region in regions:
        ru0, rv0, ru1, rv1 = region.bbox_px
        assert u0 - 5 <= ru0 and ru1 <= u1 + 5 + 400 and rv1 <= foot_now[1] + 10


def test_mask_excludes_watched_area(
    renderers: tuple[Renderer, Renderer], cams: tuple[Camera, Camera], reference: Image
) -> None:
    current = renderers[1].render(cams[0], rng=np.random.default_rng(8))
    full = changed_regions(reference, current, cams[0].K, np.eye(3))
    assert full
    mask = np.full(reference.shape[:2], 255, np.uint8)
    for region in full:
        u0, v0, u1, v1 = region.bbox_px
        mask[max(v0 - 10, 0) : v1 + 10, max(u0 - 10, 0) : u1 + 10] = 0
    assert changed_regions(reference, current, cams[0].K, np.eye(3), mask=mask) == []


def test_regions_are_capped_largest_first_and_tiny_ones_dropped() -> None:
    rng = np.random.default_rng(0)
    ref = rng.integers(90, 110, size=(300, 400, 3)).astype(np.uint8)
    cur = ref.copy()
    sizes = (30, 24, 18, 12, 3)  # squares; the last stays below min_area_px (blurred: 25 px)
    for i, s in enumerate(sizes):
        cur[40 : 40 + s, 20 + 70 * i : 20 + 70 * i + s] = 250
    K = np.array([[500.0, 0, 199.5], [0, 500.0, 149.5], [0, 0, 1]])
    regions = changed_regions(ref, cur, K, np.eye(3), params=ChangeParams(max_regions=3))
    assert [r.area_px for r in regions] == sorted((r.area_px for r in regions), reverse=True)
    assert len(regions) == 3
    # the blur before differencing widens a region by a pixel or two, never more
    assert np.allclose([r.bbox_px[0] for r in regions], [20, 90, 160], atol=3)
    assert np.allclose(regions[0].bbox_px, (20, 40, 50, 70), atol=3)
    assert abs(regions[0].top_uv[0] - 34.5) <= 1 and 37 <= regions[0].top_uv[1] <= 40
    assert len(changed_regions(ref, cur, K, np.eye(3))) == 4  # the 3 x 3 square is dropped


def test_change_at_the_frame_edge_after_drift_is_ignored() -> None:
    """Pixels the warped current frame does not cover never count, whatever they hold."""
    rng = np.random.default_rng(1)
    ref = rng.integers(90, 110, size=(300, 400, 3)).astype(np.uint8)
    K = np.array([[500.0, 0, 199.5], [0, 500.0, 149.5], [0, 0, 1]])
    shift = 0.04  # rad about y: the current view turned right by 20 px
    R = np.array([[np.cos(shift), 0, -np.sin(shift)], [0, 1, 0], [np.sin(shift), 0, np.cos(shift)]])
    H_inv = np.linalg.inv(K @ R @ np.linalg.inv(K))
    cur = cv2.warpPerspective(ref, np.linalg.inv(H_inv), (400, 300), borderValue=(255, 255, 255))
    assert changed_regions(ref, cur, K, R) == []


def test_bad_input_raises_value_errors() -> None:
    img = np.zeros((50, 60, 3), np.uint8)
    K, eye = np.eye(3), np.eye(3)
    with pytest.raises(ValueError, match="differ"):
        changed_regions(img, img[:40], K, eye)
    with pytest.raises(ValueError, match="current_bgr must be uint8"):
        changed_regions(img, img.astype(np.float32), K, eye)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="reference_bgr must be a gray or BGR"):
        changed_regions(np.zeros((50, 60, 2), np.uint8), img, K, eye)
    with pytest.raises(ValueError, match="R_delta must be a finite 3x3"):
        changed_regions(img, img, K, np.eye(2))
    with pytest.raises(ValueError, match="K must be a finite 3x3"):
        changed_regions(img, img, np.full((3, 3), np.nan), eye)
    with pytest.raises(ValueError, match="mask must be a 50 x 60"):
        changed_regions(img, img, K, eye, mask=np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="max_regions"):
        ChangeParams(max_regions=0)
