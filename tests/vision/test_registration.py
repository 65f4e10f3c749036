"""Drift re-registration on rendered frames of the demo scene with known PTZ offsets."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CameraSpec, Scene, load_scene
from towerwatch.sim.weather import fog, rain
from towerwatch.vision.registration import (
    RegistrationParams,
    check_overview,
    correct_extrinsics,
    estimate_rotation,
    prepare_reference,
    rotation_homography,
)

Image = NDArray[np.uint8]
TOLERANCE_DEG = 0.005  # the target: 0.5 px at f = 5200 px


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def renderer(demo: Scene) -> Renderer:
    return Renderer(demo)


@pytest.fixture(scope="module")
def spec(demo: Scene) -> CameraSpec:
    return demo.left


def _offset(spec: CameraSpec, dpan_deg: float, dtilt_deg: float) -> Camera:
    home = preset_position(spec)
    return camera_at(
        spec, PTZPosition(home.pan_deg + dpan_deg, home.tilt_deg + dtilt_deg, home.zoom)
    )


@pytest.fixture(scope="module")
def reference(renderer: Renderer, spec: CameraSpec) -> tuple[Camera, Image]:
    cam = _offset(spec, 0.0, 0.0)
    return cam, renderer.render(cam, np.random.default_rng(100))


def _true_delta(ref: Camera, cur: Camera) -> NDArray[np.float64]:
    R: NDArray[np.float64] = cur.R @ ref.R.T  # x_cam_cur = R x_cam_ref (same optical centre)
    return R


@pytest.mark.parametrize(
    ("dpan_deg", "dtilt_deg"),
    [(0.1, 0.0), (0.0, -0.1), (-0.07, 0.07), (0.02, 0.0), (0.0, 0.02), (0.2, -0.15)],
)
def test_known_pan_tilt_offsets_are_recovered(
    renderer: Renderer,
    spec: CameraSpec,
    reference: tuple[Camera, Image],
    dpan_deg: float,
    dtilt_deg: float,
) -> None:
    ref_cam, ref_img = reference
    cur_cam = _offset(spec, dpan_deg, dtilt_deg)
    cur = renderer.render(cur_cam, np.random.default_rng(1))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert reg.ok, reg.reason
    truth = _true_delta(ref_cam, cur_cam)
    assert angle_between_rotations_deg(reg.R_delta, truth) < TOLERANCE_DEG
    assert reg.angle_deg == pytest.approx(math.hypot(dpan_deg, dtilt_deg), abs=2e-3)
    assert reg.residual_px < 0.3 and reg.inliers > 300 and reg.sigma_deg < 5e-4


def test_corrected_camera_projects_like_the_moved_one(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image], demo: Scene
) -> None:
    ref_cam, ref_img = reference
    cur_cam = _offset(spec, 0.1, 0.05)
    cur = renderer.render(cur_cam, np.random.default_rng(2))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    fixed = correct_extrinsics(ref_cam, reg.R_delta)
    X = np.array([m[2] for m in pole_markers(demo)])
    before = np.linalg.norm(project(ref_cam, X) - project(cur_cam, X), axis=1)
    after = np.linalg.norm(project(fixed, X) - project(cur_cam, X), axis=1)
    assert before.min() > 9.0  # 0.11 deg of drift: about 10 px
    assert after.max() < 0.5
    assert np.allclose(fixed.center_gcs, ref_cam.center_gcs)


def test_lens_distortion_is_taken_into_account(renderer: Renderer, spec: CameraSpec) -> None:
    ref_cam = camera_at(spec, preset_position(spec), distortion=True)
    home = preset_position(spec)
    cur_cam = camera_at(
        spec, PTZPosition(home.pan_deg - 0.1, home.tilt_deg + 0.04, home.zoom), distortion=True
    )
    ref = renderer.render(ref_cam, np.random.default_rng(3))
    cur = renderer.render(cur_cam, np.random.default_rng(4))
    reg = estimate_rotation(ref, cur, ref_cam.K, ref_cam.dist)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam)) < TOLERANCE_DEG
    ignored = estimate_rotation(ref, cur, ref_cam.K)  # pretending there is no distortion
    assert angle_between_rotations_deg(ignored.R_delta, _true_delta(ref_cam, cur_cam)) > (
        angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam))
    )


def test_heavy_noise_and_jpeg_artefacts(
    renderer: Renderer, spec: CameraSpec, demo: Scene, reference: tuple[Camera, Image]
) -> None:
    ref_cam, _ = reference
    noisy = renderer.with_scene(
        dataclasses.replace(demo, appearance=dataclasses.replace(demo.appearance, noise_sigma=8.0))
    )
    cur_cam = _offset(spec, -0.1, 0.0)

    def jpeg(img: Image) -> Image:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 60])
        assert ok
        out: Image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return out

    ref = jpeg(noisy.render(ref_cam, np.random.default_rng(5)))
    cur = jpeg(noisy.render(cur_cam, np.random.default_rng(6)))
    reg = estimate_rotation(ref, cur, ref_cam.K, ref_cam.dist)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam)) < TOLERANCE_DEG


def test_a_crane_moving_in_the_view_does_not_bias_it(
    renderer: Renderer, spec: CameraSpec, demo: Scene, reference: tuple[Camera, Image]
) -> None:
    ref_cam, ref_img = reference
    crane = next(o for o in demo.obstacles if o.kind == "crane")
    moved = dataclasses.replace(crane, foot_gcs=(-12.0, 240.0, 0.0), azimuth_deg=120.0)
    scene = dataclasses.replace(
        demo, obstacles=(*(o for o in demo.obstacles if o is not crane), moved)
    )
    cur_cam = _offset(spec, 0.08, 0.03)
    cur = renderer.with_scene(scene).render(cur_cam, np.random.default_rng(7))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam)) < TOLERANCE_DEG
    assert reg.inliers < reg.tracked  # the crane's corners were outliers


def test_trees_swaying_a_fraction_of_a_pixel_do_not_fail_it(
    renderer: Renderer, spec: CameraSpec, demo: Scene, reference: tuple[Camera, Image]
) -> None:
    """Wind moves every tree by 2-5 cm (about 0.4-1.5 px at 130-320 m): its corners fall
    inside the fixed RANSAC threshold (1.5 px), and kept they pushed the residual past its
    0.5 px limit (the clear-corridor false-alarm benchmark: 1480 of 3000 cycles refused as
    camera_moved). The refinement's threshold follows the inliers' own scatter instead."""
    ref_cam, ref_img = reference
    rng = np.random.default_rng(5)
    swayed = []
    for o in demo.obstacles:
        if o.kind == "tree":
            dx, dy = rng.uniform(0.02, 0.05, 2) * rng.choice([-1.0, 1.0], 2)
            o = dataclasses.replace(o, foot_gcs=(o.foot_gcs[0] + dx, o.foot_gcs[1] + dy, 0.0))
        swayed.append(o)
    scene = dataclasses.replace(demo, obstacles=tuple(swayed))
    cur_cam = _offset(spec, 0.03, -0.02)
    cur = renderer.with_scene(scene).render(cur_cam, np.random.default_rng(8))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam)) < TOLERANCE_DEG
    # with the refinement held at the RANSAC threshold, the swaying corners stay in
    fixed = RegistrationParams(min_inlier_px=1.5)
    loose = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist, params=fixed)
    assert loose.residual_px > reg.residual_px


def test_a_large_unknown_change_is_refused_with_its_size(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image]
) -> None:
    ref_cam, ref_img = reference
    cur = renderer.render(_offset(spec, 2.0, -0.5), np.random.default_rng(8))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert not reg.ok and reg.moved
    assert "camera moved" in reg.reason
    assert reg.angle_deg == pytest.approx(math.hypot(2.0, 0.5), abs=0.05)


def test_another_view_altogether_is_refused(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image]
) -> None:
    ref_cam, ref_img = reference
    cur = renderer.render(_offset(spec, 35.0, 2.0), np.random.default_rng(9))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert not reg.ok and "view changed" in reg.reason and not reg.moved


def test_a_displaced_camera_is_not_mistaken_for_a_rotation(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image]
) -> None:
    """A camera that moved 1 m sees parallax between near poles and far hills: no single
    rotation explains it."""
    ref_cam, ref_img = reference
    shifted = dataclasses.replace(
        spec, position_gcs=(spec.position_gcs[0] + 1.0, *spec.position_gcs[1:])
    )
    cur = renderer.render(camera_at(shifted, preset_position(shifted)), np.random.default_rng(10))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
    assert not reg.ok and reg.reason


def test_blank_frames_are_refused_as_featureless(reference: tuple[Camera, Image]) -> None:
    ref_cam, ref_img = reference
    rng = np.random.default_rng(11)
    blank = np.clip(128 + rng.normal(0, 2, ref_img.shape), 0, 255).astype(np.uint8)
    reg = estimate_rotation(blank, blank.copy(), ref_cam.K)
    assert not reg.ok and "featureless" in reg.reason
    assert np.array_equal(reg.R_delta, np.eye(3)) and math.isnan(reg.angle_deg)
    reg = estimate_rotation(ref_img, blank, ref_cam.K)  # the current frame went blank
    assert not reg.ok and "tracked" in reg.reason


def _night(image: Image, rng: np.random.Generator, light: float) -> Image:
    out = light * image.astype(np.float64) + rng.normal(0.0, 2.0, image.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


@pytest.mark.parametrize(
    ("weather", "in_place"),
    [
        (lambda im, rng: rain(im, rng, 2500), True),  # heavy rain: 0.70 here
        (lambda im, rng: rain(im, rng, 4000), True),
        (lambda im, rng: fog(im, rng, 0.5), True),
        (lambda im, rng: fog(im, rng, 0.9), True),
        (lambda im, rng: _night(im, rng, 0.05), True),  # dusk: dim, still there
        (lambda im, rng: _night(im, rng, 0.01), False),  # night: nothing left but noise
        (lambda im, _rng: np.full_like(im, 90), False),  # a blank picture
    ],
    ids=["rain-2500", "rain-4000", "fog-0.5", "fog-0.9", "dusk", "night", "blank"],
)
def test_a_hidden_view_that_did_not_move_is_told_from_a_moved_camera(
    renderer: Renderer,
    spec: CameraSpec,
    reference: tuple[Camera, Image],
    weather: Callable[[Image, np.random.Generator], Image],
    in_place: bool,
) -> None:
    """Weather that defeats the fine registration (it refuses every one of these) leaves
    the coarse view where the reference has it, or shows nothing at all: hidden, not moved."""
    ref_cam, ref_img = reference
    rng = np.random.default_rng(30)
    cur = weather(renderer.render(_offset(spec, 0.03, -0.02), rng), rng)
    prepared = prepare_reference(ref_img)
    reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist, prepared=prepared)
    assert not reg.ok and not reg.moved, reg.reason
    check = check_overview(prepared, cur, ref_cam.K)
    assert check is not None and check.hidden, check
    assert check.in_place is in_place and check.flat is not in_place, check
    if in_place:  # the coarse shift is the drift, to the overview's 8 px
        assert abs(check.shift_px[0] - ref_cam.K[0, 0] * math.radians(-0.03)) <= 12.0
    assert ("in place" if in_place else "no structure") in check.describe()


@pytest.mark.parametrize(
    ("dpan_deg", "dtilt_deg", "drops"),
    [(1.0, 0.0, 0), (1.0, 0.0, 2500), (0.6, 0.0, 2500), (3.0, 0.0, 2500), (0.0, -20.0, 0)],
    ids=["1deg", "1deg-rain", "0.6deg-rain", "3deg-rain", "up-20deg"],
)
def test_a_moved_camera_is_not_hidden_by_weather(
    renderer: Renderer,
    spec: CameraSpec,
    reference: tuple[Camera, Image],
    dpan_deg: float,
    dtilt_deg: float,
    drops: int,
) -> None:
    """Beyond the 0.5 deg drift limit, in rain or not, and tilted up to show mostly sky,
    the coarse view does not match in place and is not flat: the camera moved."""
    ref_cam, ref_img = reference
    rng = np.random.default_rng(31)
    cur = renderer.render(_offset(spec, dpan_deg, dtilt_deg), rng)
    cur = rain(cur, rng, drops) if drops else cur
    check = check_overview(prepare_reference(ref_img), cur, ref_cam.K)
    assert check is not None and not check.hidden, check
    assert "does not match" in check.describe()


def test_the_overview_check_needs_a_reference_with_structure(
    reference: tuple[Camera, Image],
) -> None:
    ref_cam, ref_img = reference
    blank = np.full_like(ref_img, 120)
    assert check_overview(prepare_reference(blank), ref_img, ref_cam.K) is None
    with pytest.raises(ValueError, match="differ in size"):
        check_overview(prepare_reference(ref_img), ref_img[:540, :960], ref_cam.K)


def test_sky_only_frame(renderer: Renderer, spec: CameraSpec) -> None:
    """Degenerate case: the dome looks up into a textureless sky."""
    home = preset_position(spec)
    up = camera_at(spec, PTZPosition((home.pan_deg + 90.0) % 360.0, -30.0, home.zoom))
    up2 = camera_at(spec, PTZPosition((home.pan_deg + 90.05) % 360.0, -30.0, home.zoom))
    a = renderer.render(up, np.random.default_rng(12))
    assert a.std(axis=(0, 1)).max() < 8.0  # nothing but sky
    reg = estimate_rotation(a, renderer.render(up2, np.random.default_rng(13)), up.K)
    assert not reg.ok and "featureless" in reg.reason


def test_a_mask_restricts_registration_to_static_background(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image]
) -> None:
    ref_cam, ref_img = reference
    cur_cam = _offset(spec, 0.05, 0.05)
    cur = renderer.render(cur_cam, np.random.default_rng(14))
    lower = np.zeros(ref_img.shape[:2], dtype=bool)
    lower[600:] = True  # the ground in front only
    reg = estimate_rotation(ref_img, cur, ref_cam.K, mask=lower)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, _true_delta(ref_cam, cur_cam)) < TOLERANCE_DEG
    speck = np.zeros(ref_img.shape[:2], dtype=bool)
    speck[700:760, 900:960] = True  # one small patch: too few corners, too bunched
    reg = estimate_rotation(ref_img, cur, ref_cam.K, mask=speck)
    assert not reg.ok and reg.reason


def test_limits_are_configurable(
    renderer: Renderer, spec: CameraSpec, reference: tuple[Camera, Image]
) -> None:
    ref_cam, ref_img = reference
    cur = renderer.render(_offset(spec, 0.2, 0.0), np.random.default_rng(15))
    reg = estimate_rotation(ref_img, cur, ref_cam.K, params=RegistrationParams(max_angle_deg=0.1))
    assert not reg.ok and "0.200 deg exceeds" in reg.reason


def test_frames_of_different_sizes_are_an_error(reference: tuple[Camera, Image]) -> None:
    ref_cam, ref_img = reference
    with pytest.raises(ValueError, match="size"):
        estimate_rotation(ref_img, ref_img[:, :-2], ref_cam.K)


def test_rotation_homography_maps_pixels_like_the_cameras() -> None:
    spec = load_scene("demo").left
    ref = camera_at(spec, preset_position(spec))
    cur = _offset(spec, 0.3, -0.2)
    X = np.array([[5.0, 120.0, 0.0], [-20.0, 300.0, 10.0], [0.0, 1500.0, 40.0]])
    H = rotation_homography(ref.K, _true_delta(ref, cur))
    p = np.column_stack([project(ref, X), np.ones(3)]) @ H.T
    assert np.allclose(p[:, :2] / p[:, 2:], project(cur, X), atol=1e-6)


def test_a_gust_moving_half_the_corners_together_does_not_bend_it() -> None:
    """Seen in the clear-corridor false-alarm benchmark (seed 9, 5 of 3000 cycles refused as
    camera_moved): in a gust every crown moves with the wind, 1.1-1.4 px, inside RANSAC's
    1.5 px; refitted with them the rotation split the difference and every corner sat
    0.5-0.8 px off, past the residual limit. Synthetic: a textured view turned 0.02 deg, the
    left half of it (the "crowns") shifted 1.2 px more."""
    rng = np.random.default_rng(3)
    h, w = 1080, 1920
    ref = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    ref = cv2.normalize(ref, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    K = np.array([[5000.0, 0.0, w / 2], [0.0, 5000.0, h / 2], [0.0, 0.0, 1.0]])
    R_true, _ = cv2.Rodrigues(np.radians([0.0, 0.02, 0.0]))
    H = rotation_homography(K, R_true)
    turned = cv2.warpPerspective(ref, H, (w, h), flags=cv2.INTER_CUBIC)
    shift = np.float32([[1, 0, 1.2], [0, 1, 0.3]])
    gust = cv2.warpAffine(turned, shift, (w, h), flags=cv2.INTER_CUBIC)
    cur = turned.copy()
    cur[:, : w // 2] = gust[:, : w // 2]
    cur = np.clip(cur + rng.normal(0, 1.0, cur.shape), 0, 255).astype(np.uint8)
    reg = estimate_rotation(ref, cur, K)
    assert reg.ok, reg.reason
    assert angle_between_rotations_deg(reg.R_delta, R_true) < TOLERANCE_DEG
    assert reg.residual_px < 0.2


@pytest.mark.parametrize(
    "bad", [{"scatter_quantile": 0.0}, {"scatter_quantile": 1.0}, {"score_px": 0.0}]
)
def test_bad_tuning_is_refused_by_name(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        RegistrationParams(**bad)
