"""Epipolar ZNCC matching against known truth: rendered walls, exact synthetic shifts, refusals."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, normalized_from_pixels, project
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import Obstacle, PoleGrid, Scene, load_scene
from towerwatch.vision.epipolar import (
    AMBIGUOUS,
    AT_END,
    BORDER,
    DEPTH_EDGE,
    LEFT_RIGHT,
    NO_SEGMENT,
    OUT_OF_RANGE,
    OUTSIDE,
    TEXTURELESS,
    EpipolarMatch,
    MatchParams,
    epipolar_segment_px,
    match_along_epipolar,
    shifted_across,
)

Gray = NDArray[np.uint8]
DEPTHS = (25.0, 500.0)
SCALED = MatchParams(residual_sigma=True)  # sigma_px scaled by the peak's excess residual
# fronto-parallel textured walls (x, y of the face centre, width), 14 m tall, side by side
WALLS = ((-7.8, 60.0, 6.0), (-3.0, 100.0, 8.0), (7.5, 150.0, 9.0), (31.0, 250.0, 18.0))
WALL_HEIGHT_M = 14.0
WALL_DEPTH_M = 0.4


@pytest.fixture(scope="module")
def walls_scene() -> Scene:
    """The demo site with nothing on it but four textured walls facing the cameras."""
    demo = load_scene("demo")
    walls = tuple(
        Obstacle(f"wall{i}", (x, y, 0.0), WALL_HEIGHT_M, "box", w, WALL_DEPTH_M, 0.0)
        for i, (x, y, w) in enumerate(WALLS)
    )
    return dataclasses.replace(
        demo,
        obstacles=walls,
        conductors=(),
        check_poles=(),
        poles=PoleGrid(x_m=(), y_m=()),
    )


@pytest.fixture(scope="module")
def cameras(walls_scene: Scene) -> tuple[Camera, Camera]:
    s = walls_scene
    return camera_at(s.left, preset_position(s.left)), camera_at(s.right, preset_position(s.right))


@pytest.fixture(scope="module")
def renderer(walls_scene: Scene) -> Renderer:
    return Renderer(walls_scene)


@pytest.fixture(scope="module")
def grays(renderer: Renderer, cameras: tuple[Camera, Camera]) -> tuple[Gray, Gray]:
    left = renderer.render(cameras[0], rng=np.random.default_rng(11))
    right = renderer.render(cameras[1], rng=np.random.default_rng(12))
    return (
        np.asarray(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)),
        np.asarray(cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)),
    )


def _visible(X: NDArray[np.float64], own: int, cams: tuple[Camera, Camera]) -> bool:
    """Whether no other wall hides the wall point X from either camera."""
    for cam in cams:
        C = cam.center_gcs
        for k, (x0, y0, w) in enumerate(WALLS):
            if k == own:
                continue
            s = (y0 - WALL_DEPTH_M / 2 - C[1]) / (X[1] - C[1])
            hit = C + s * (X - C)
            if 0 < s < 1 and abs(hit[0] - x0) < w / 2 + 0.3 and hit[2] < WALL_HEIGHT_M + 0.3:
                return False
    return True


def _wall_points(cams: tuple[Camera, Camera], n_per_wall: int = 40) -> list[NDArray[np.float64]]:
    rng = np.random.default_rng(0)
    out = []
    for k, (x0, y0, w) in enumerate(WALLS):
        for _ in range(n_per_wall):
            X = np.array(
                [x0 + rng.uniform(-0.45, 0.45) * w, y0 - WALL_DEPTH_M / 2, rng.uniform(0.5, 13.5)]
            )
            uv = project(cams[0], X)[0]
            if _visible(X, k, cams) and 20 < uv[0] < 1900 and 20 < uv[1] < 1060:
                out.append(X)
    return out


def test_rendered_wall_points_match_their_projection(
    grays: tuple[Gray, Gray], cameras: tuple[Camera, Camera]
) -> None:
    points = _wall_points(cameras)
    assert len(points) > 100
    errors, sigmas, refused = [], [], []
    for X in points:
        uv_l, uv_r = project(cameras[0], X)[0], project(cameras[1], X)[0]
        m = match_along_epipolar(grays[0], grays[1], (uv_l[0], uv_l[1]), *cameras, DEPTHS)
        if m.uv_right is None:
            refused.append(m.reason)
            continue
        assert m.reason == "" and m.score >= MatchParams().min_score
        errors.append(np.array(m.uv_right) - uv_r)
        sigmas.append(m.sigma_px)
    err = np.array(errors)
    rms_px = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    z = err[:, 0] / np.array(sigmas)
    print(
        f"\nwall points: {len(err)} of {len(points)} matched, RMS {rms_px:.3f} px, "
        f"median |e| {np.median(np.abs(err[:, 0])):.3f} px, max {np.abs(err).max():.2f} px, "
        f"RMS(e / sigma_px) {np.sqrt(np.mean(z**2)):.2f}, max {np.abs(z).max():.1f}"
    )
    assert len(err) >= 0.55 * len(points), refused
    assert rms_px < 0.3
    # no gross mismatch among the accepted: every error within 1.5 px and 4 of its own sigmas
    assert np.abs(err).max() < 1.5
    assert np.abs(z).max() < 4.0
    assert np.abs(err[:, 1]).max() < 0.01  # on the epipolar curve by construction
    assert 0.5 < float(np.sqrt(np.mean(z**2))) < 2.0  # sigma_px tells the error's size


def test_sigma_px_grows_with_a_difference_between_the_views_that_noise_does_not_explain(
    renderer: Renderer, cameras: tuple[Camera, Camera]
) -> None:
    """The right view carries 2.5x the gray noise the matcher is told of (another sensor,
    JPEG, lighting): sigma_px from the noise model alone is too small (RMS(e / sigma_px)
    1.6 here, most sigmas at the 0.1 px floor); scaled by the peak's own residual it still
    tells the error's size."""
    left = renderer.render(cameras[0], rng=np.random.default_rng(21))
    right = renderer.render(cameras[1], rng=np.random.default_rng(22))
    extra = np.random.default_rng(23).normal(0.0, 5.0, right.shape)
    right = np.clip(right.astype(np.float64) + extra, 0, 255).astype(np.uint8)
    g = [np.asarray(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY)) for x in (left, right)]
    errors, sigmas, plain_sigmas = [], [], []
    for X in _wall_points(cameras):
        uv_l, uv_r = project(cameras[0], X)[0], project(cameras[1], X)[0]
        m = match_along_epipolar(g[0], g[1], (uv_l[0], uv_l[1]), *cameras, DEPTHS, SCALED)
        if m.uv_right is None:
            continue
        plain = match_along_epipolar(g[0], g[1], (uv_l[0], uv_l[1]), *cameras, DEPTHS)
        assert plain.uv_right == m.uv_right and plain.sigma_px <= m.sigma_px
        errors.append(m.uv_right[0] - uv_r[0])
        sigmas.append(m.sigma_px)
        plain_sigmas.append(plain.sigma_px)
    err, sig = np.array(errors), np.array(sigmas)
    z_rms = float(np.sqrt(np.mean((err / sig) ** 2)))
    print(f"\n{len(err)} matched with extra noise: RMS(e / sigma_px) {z_rms:.2f}")
    assert len(err) > 50
    assert 0.5 < z_rms < 1.3
    # the noise model alone gives most sigmas at the floor, and too small ones
    p = MatchParams()
    assert float(np.median(sig)) > 2.0 * p.min_sigma_px
    assert float(np.median(plain_sigmas)) == p.min_sigma_px
    assert float(np.sqrt(np.mean((err / np.array(plain_sigmas)) ** 2))) > 1.4


def test_lens_distortion_is_followed_along_the_curve(
    walls_scene: Scene, renderer: Renderer
) -> None:
    """Distorted frames (the domes' example coefficients) matched with the distorted models."""
    s = walls_scene
    cams = (
        camera_at(s.left, preset_position(s.left), distortion=True),
        camera_at(s.right, preset_position(s.right), distortion=True),
    )
    assert np.any(cams[0].dist) and np.any(cams[1].dist)
    lg, rg = (
        np.asarray(
            cv2.cvtColor(renderer.render(c, rng=np.random.default_rng(k)), cv2.COLOR_BGR2GRAY)
        )
        for k, c in enumerate(cams)
    )
    errors = []
    for X in _wall_points(cams, 15):
        uv_l, uv_r = project(cams[0], X)[0], project(cams[1], X)[0]
        m = match_along_epipolar(lg, rg, (uv_l[0], uv_l[1]), *cams, DEPTHS)
        if m.uv_right is not None:
            errors.append(np.array(m.uv_right) - uv_r)
    err = np.array(errors)
    assert len(err) >= 25
    # the curve bends with the lens (up to 0.6 px in v and 1.2 px in u for these points)
    assert float(np.sqrt(np.mean(np.sum(err**2, axis=1)))) < 0.3
    assert np.abs(err[:, 1]).max() < 0.1


def _band_limited(shape: tuple[int, int], shift_u: float, seed: int = 1) -> NDArray[np.float64]:
    """A smooth random texture, shifted exactly by shift_u pixels along u (Fourier shift)."""
    h, w = shape
    F = np.fft.fft2(np.random.default_rng(seed).normal(size=shape))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    F *= np.exp(-(fx**2 + fy**2) / (2 * 0.08**2)) * np.exp(-2j * np.pi * fx * shift_u)
    img = np.real(np.fft.ifft2(F))
    out: NDArray[np.float64] = 128.0 + 40.0 * img / img.std()
    return out


def _rectified_pair(f_px: float = 1000.0, baseline_m: float = 0.5) -> tuple[Camera, Camera]:
    K = np.array([[f_px, 0.0, 319.5], [0.0, f_px, 239.5], [0.0, 0.0, 1.0]])
    return Camera(K), Camera(K, t=np.array([-baseline_m, 0.0, 0.0]))  # right centre at +x


def test_exact_subpixel_shift_is_recovered_without_pixel_locking() -> None:
    left_cam, right_cam = _rectified_pair()
    rng = np.random.default_rng(3)
    errors, fractions = [], []
    for depth_m in (20.0, 33.3, 47.1, 61.7):
        d_px = 1000.0 * 0.5 / depth_m
        left = _band_limited((480, 640), 0.0)
        right = _band_limited((480, 640), -d_px)
        lg = np.clip(left + rng.normal(0, 1.0, left.shape), 0, 255).round().astype(np.uint8)
        rg = np.clip(right + rng.normal(0, 1.0, left.shape), 0, 255).round().astype(np.uint8)
        for _ in range(30):
            u, v = rng.uniform(150, 600), rng.uniform(30, 450)
            m = match_along_epipolar(lg, rg, (u, v), left_cam, right_cam, (10.0, 100.0))
            assert m.uv_right is not None, m.reason
            errors.append(m.uv_right[0] - (u - d_px))
            fractions.append((u - d_px) % 1.0)
    err, frac = np.array(errors), np.array(fractions)
    rms_px = float(np.sqrt(np.mean(err**2)))
    print(f"\nexact shifts: RMS {rms_px:.3f} px over {len(err)} points")
    assert rms_px < 0.08
    # pixel locking would bias the error by the fractional position: none beyond noise
    for lo in (0.0, 0.25, 0.5, 0.75):
        sel = (frac >= lo) & (frac < lo + 0.25)
        assert abs(float(err[sel].mean())) < 0.04


def test_sky_is_textureless(grays: tuple[Gray, Gray], cameras: tuple[Camera, Camera]) -> None:
    m = match_along_epipolar(grays[0], grays[1], (1500.0, 40.0), *cameras, DEPTHS)
    assert m.uv_right is None and m.reason.startswith(TEXTURELESS)
    assert math.isnan(m.score) and math.isnan(m.sigma_px)


def test_repetitive_stripes_are_ambiguous() -> None:
    left_cam, right_cam = _rectified_pair()
    u = np.arange(640)
    row = 128 + 60 * np.sin(2 * np.pi * u / 12.0)  # period 12 px, shorter than the search
    stripes = np.tile(row, (480, 1)).round().astype(np.uint8)
    m = match_along_epipolar(stripes, stripes, (320.0, 240.0), left_cam, right_cam, (5.0, 100.0))
    assert m.uv_right is None and m.reason.startswith(AMBIGUOUS), m


def test_point_beyond_the_depth_range_is_refused(
    grays: tuple[Gray, Gray], cameras: tuple[Camera, Camera]
) -> None:
    """Distant ridges (1400 m and more) searched within 25-500 m: no match, not a wrong one."""
    reasons = []
    for u in np.linspace(100, 1800, 24):
        # 15 m above the cameras at 1400 m: above the walls' tops, on a ridge or the one behind
        X = np.array([float(u - 960) * 1400 / 5200, 1400.0, 28.0])
        if not _visible(X, -1, cameras):
            continue
        uv = project(cameras[0], X)[0]
        m = match_along_epipolar(grays[0], grays[1], (uv[0], uv[1]), *cameras, DEPTHS)
        assert m.uv_right is None, (uv, m)
        reasons.append(m.reason.split(":")[0])
    assert len(reasons) >= 10
    assert OUT_OF_RANGE in reasons


def test_left_right_check_rejects_a_match_that_points_back_elsewhere() -> None:
    """The left patch at p1 (noisy) matches the right at q; from q, an exact copy at p2 wins."""
    left_cam, right_cam = _rectified_pair()
    rng = np.random.default_rng(5)
    left = _band_limited((200, 400), 0.0, seed=7)
    right = _band_limited((200, 400), 0.0, seed=8)
    patch = _band_limited((25, 25), 0.0, seed=9)
    v, q, p1, p2 = 100, 150, 165, 195  # disparities 15 px (33 m) and 45 px (11 m)
    right[v - 12 : v + 13, q - 12 : q + 13] = patch
    left[v - 12 : v + 13, p2 - 12 : p2 + 13] = patch
    left[v - 12 : v + 13, p1 - 12 : p1 + 13] = patch + rng.normal(0, 12, patch.shape)
    lg = np.clip(left, 0, 255).round().astype(np.uint8)
    rg = np.clip(right, 0, 255).round().astype(np.uint8)
    m = match_along_epipolar(lg, rg, (float(p1), float(v)), left_cam, right_cam, (10.0, 50.0))
    assert m.uv_right is None and m.reason.startswith(LEFT_RIGHT), m
    # the same query without the decoy copy matches q
    left[v - 12 : v + 13, p2 - 12 : p2 + 13] = _band_limited((25, 25), 0.0, seed=10)
    lg = np.clip(left, 0, 255).round().astype(np.uint8)
    m = match_along_epipolar(lg, rg, (float(p1), float(v)), left_cam, right_cam, (10.0, 50.0))
    assert m.uv_right is not None and abs(m.uv_right[0] - q) < 0.3, m


def test_a_point_hidden_in_the_right_view_is_not_matched_to_its_twin() -> None:
    """Two like members of a lattice, A and B, 30 px apart along the line in the left image; in
    the right, A is hidden behind something nearer and only B shows. A's window finds B's as
    the one peak, and B's window matches back to A best (A happens to look more like it), so
    the left-right check alone passes a point 30 px off in disparity. B's window also matches
    B in the left: the right window matches two places, and the point is refused."""
    left_cam, right_cam = _rectified_pair()
    rng = np.random.default_rng(6)
    left = _band_limited((200, 400), 0.0, seed=17)
    right = _band_limited((200, 400), 0.0, seed=18)
    member = _band_limited((25, 25), 0.0, seed=19)
    v, q, a, b = 100, 150, 165, 195  # B's disparity 45 px (11 m); A's truth is hidden
    right[v - 12 : v + 13, q - 12 : q + 13] = member
    left[v - 12 : v + 13, a - 12 : a + 13] = member + rng.normal(0, 2, member.shape)
    left[v - 12 : v + 13, b - 12 : b + 13] = member + rng.normal(0, 6, member.shape)
    lg = np.clip(left, 0, 255).round().astype(np.uint8)
    rg = np.clip(right, 0, 255).round().astype(np.uint8)
    query = (float(a), float(v))
    m = match_along_epipolar(lg, rg, query, left_cam, right_cam, (8.0, 60.0))
    assert m.uv_right is None and m.reason.startswith(LEFT_RIGHT), m
    assert "also matches elsewhere" in m.reason
    lax = MatchParams(unique_back=False)
    m = match_along_epipolar(lg, rg, query, left_cam, right_cam, (8.0, 60.0), lax)
    assert m.uv_right is not None and abs(m.uv_right[0] - q) < 0.5, m  # the twin, passed


@pytest.mark.parametrize(
    ("uv", "reason"),
    [
        ((-5.0, 500.0), OUTSIDE),
        ((1920.0, 5.0), OUTSIDE),
        ((900.0, 1200.0), OUTSIDE),
        ((3.0, 500.0), BORDER),
        ((900.0, 1077.0), BORDER),
    ],
)
def test_queries_outside_or_at_the_border_give_none(
    grays: tuple[Gray, Gray], cameras: tuple[Camera, Camera], uv: tuple[float, float], reason: str
) -> None:
    m = match_along_epipolar(grays[0], grays[1], uv, *cameras, DEPTHS)
    assert m == EpipolarMatch(None, m.score, m.sigma_px, m.reason)
    assert m.uv_right is None and m.reason.startswith(reason)


def test_peak_where_the_search_leaves_the_image_is_refused() -> None:
    """The true match lies just past the right image's edge: the best valid sample is at the end."""
    left_cam, right_cam = _rectified_pair()
    lg = _band_limited((480, 640), 0.0).round().astype(np.uint8)
    rg = _band_limited((480, 640), -20.0).round().astype(np.uint8)  # true match at u - 20 px
    m = match_along_epipolar(lg, rg, (28.0, 240.0), left_cam, right_cam, (10.0, 100.0))
    assert m.uv_right is None and m.reason.startswith(AT_END), m
    assert m.score <= 1.0
    m = match_along_epipolar(lg, rg, (32.0, 240.0), left_cam, right_cam, (10.0, 100.0))
    assert m.uv_right is not None and abs(m.uv_right[0] - 12.0) < 0.1  # window fits: matched


def test_segment_outside_the_right_image_gives_none() -> None:
    left_cam, _ = _rectified_pair()
    a = math.radians(30.0)  # the right camera turned 30 deg away from the left's view
    R = np.array(
        [[math.cos(a), 0.0, -math.sin(a)], [0.0, 1.0, 0.0], [math.sin(a), 0.0, math.cos(a)]]
    )
    far_right = Camera(left_cam.K, R=R, t=-R @ np.array([0.5, 0.0, 0.0]))
    img = _band_limited((480, 640), 0.0).astype(np.uint8)
    m = match_along_epipolar(img, img, (320.0, 240.0), left_cam, far_right, (10.0, 40.0))
    assert m.uv_right is None and m.reason.startswith(NO_SEGMENT)


def test_bad_arrays_raise_value_errors_naming_the_problem() -> None:
    cam_l, cam_r = _rectified_pair()
    good = np.zeros((100, 120), np.uint8)
    with pytest.raises(ValueError, match="left_gray must be uint8"):
        match_along_epipolar(good.astype(np.float32), good, (50.0, 50.0), cam_l, cam_r, DEPTHS)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="right_gray must be a 2-D"):
        match_along_epipolar(
            good, np.zeros((100, 120, 3), np.uint8), (5.0, 5.0), cam_l, cam_r, DEPTHS
        )
    with pytest.raises(ValueError, match="differ in size"):
        match_along_epipolar(good, good[:90], (50.0, 50.0), cam_l, cam_r, DEPTHS)
    with pytest.raises(ValueError, match="left_gray must be a numpy array"):
        match_along_epipolar([[1]], good, (50.0, 50.0), cam_l, cam_r, DEPTHS)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="uv_left must be finite"):
        match_along_epipolar(good, good, (math.nan, 50.0), cam_l, cam_r, DEPTHS)
    with pytest.raises(ValueError, match="depth_range_m"):
        match_along_epipolar(good, good, (50.0, 50.0), cam_l, cam_r, (30.0, 10.0))
    with pytest.raises(ValueError, match="depth_range_m"):
        match_along_epipolar(good, good, (50.0, 50.0), cam_l, cam_r, (0.0, 10.0))
    with pytest.raises(ValueError, match="window_px"):
        MatchParams(window_px=14)
    with pytest.raises(ValueError, match="half_tol_px"):
        MatchParams(half_tol_px=-0.5)
    with pytest.raises(ValueError, match="max_refined"):
        MatchParams(max_refined=1)


def test_coarse_to_fine_search_agrees_with_the_exhaustive_one(
    grays: tuple[Gray, Gray], cameras: tuple[Camera, Camera]
) -> None:
    """The proxy only picks where to look: answers equal scoring every sample exactly."""
    exhaustive = MatchParams(exhaustive=True)
    same, n = 0, 0
    for X in _wall_points(cameras, 20):
        uv = project(cameras[0], X)[0]
        fast = match_along_epipolar(grays[0], grays[1], (uv[0], uv[1]), *cameras, DEPTHS)
        ref = match_along_epipolar(grays[0], grays[1], (uv[0], uv[1]), *cameras, DEPTHS, exhaustive)
        n += 1
        assert fast.reason.split(":")[0] == ref.reason.split(":")[0], (fast, ref)
        if ref.uv_right is not None:
            assert fast.uv_right is not None
            assert np.allclose(fast.uv_right, ref.uv_right, atol=1e-4)
            assert fast.score == pytest.approx(ref.score, abs=1e-4)
            same += 1
    assert n >= 50 and same >= 0.5 * n


@pytest.mark.parametrize("exhaustive", [False, True])
@pytest.mark.parametrize("decoy_frac_px", [0.0, 0.5])
def test_a_rival_between_pixels_is_still_seen(exhaustive: bool, decoy_frac_px: float) -> None:
    """An exact copy of the patch half a pixel off the integer grid still makes it ambiguous.

    The coarse proxy reads integer pixels, where such a rival scores lowest; it must still be
    refined and counted as the runner-up.
    """
    left_cam, right_cam = _rectified_pair()
    rng = np.random.default_rng(6)
    left = _band_limited((200, 400), 0.0, seed=11)
    right = _band_limited((200, 400), 0.0, seed=12)
    field = _band_limited((25, 200), 0.0, seed=13)
    shifted = _band_limited((25, 200), decoy_frac_px, seed=13)  # the field moved by the fraction
    rows = slice(88, 113)
    left[rows, 188:213] = field[:, 50:75]  # the query's patch, centred on u = 200
    right[rows, 138:163] = field[:, 50:75]  # its copy at disparity 50 px (10 m) ...
    right[rows, 168:193] = shifted[:, 50:75]  # ... and a decoy centred on 180 + fraction
    lg = np.clip(left + rng.normal(0, 1.0, left.shape), 0, 255).round().astype(np.uint8)
    rg = np.clip(right + rng.normal(0, 1.0, left.shape), 0, 255).round().astype(np.uint8)
    params = MatchParams(exhaustive=exhaustive)
    m = match_along_epipolar(lg, rg, (200.0, 100.0), left_cam, right_cam, (5.0, 100.0), params)
    assert m.uv_right is None and m.reason.startswith(AMBIGUOUS), m
    assert m.score > 0.95


def _depth_step_pair(d_back_px: float, d_front_px: float) -> tuple[Gray, Gray, int]:
    """A contrasty background plane and a faint foreground slab, columns [300, 500) in the left."""
    back_l, back_r = (_band_limited((480, 640), -s, seed=21) for s in (0.0, d_back_px))
    front_l, front_r = (
        128 + 0.2 * (_band_limited((480, 640), -s, seed=22) - 128) for s in (0.0, d_front_px)
    )
    u = np.arange(640)[None, :]
    edge = 500
    left = np.where((u >= 300) & (u < edge), front_l, back_l)
    right = np.where((u >= 300 - d_front_px) & (u < edge - d_front_px), front_r, back_r)
    rng = np.random.default_rng(0)
    lg, rg = (
        np.clip(im + rng.normal(0, 1.0, im.shape), 0, 255).round().astype(np.uint8)
        for im in (left, right)
    )
    return lg, rg, edge


def test_window_straddling_a_depth_edge_is_refused() -> None:
    """Foreground pixels near its edge, whose window sees the contrasty background: no fattening.

    Without the half-window check their windows match at the background's disparity, 3 px off.
    """
    left_cam, right_cam = _rectified_pair()
    d_back, d_front = 10.0, 13.0
    lg, rg, edge = _depth_step_pair(d_back, d_front)
    wrong_without, wrong, answered, edge_refusals, n = 0, 0, 0, 0, 0
    for v in (120.0, 240.0, 360.0):
        for u in range(edge - 14, edge + 12):
            truth = u - (d_front if u < edge else d_back)
            off = match_along_epipolar(
                lg,
                rg,
                (float(u), v),
                left_cam,
                right_cam,
                (10.0, 100.0),
                MatchParams(half_tol_px=0),
            )
            m = match_along_epipolar(lg, rg, (float(u), v), left_cam, right_cam, (10.0, 100.0))
            n += 1
            if off.uv_right is not None and abs(off.uv_right[0] - truth) > 2.0:
                wrong_without += 1
            if m.uv_right is None:
                edge_refusals += m.reason.startswith(DEPTH_EDGE)
                continue
            answered += 1
            wrong += abs(m.uv_right[0] - truth) > 1.0
    assert wrong_without >= 9  # the trap is real
    assert wrong == 0
    assert edge_refusals >= wrong_without
    assert answered >= 0.5 * n


def test_the_epipolar_segment_holds_the_right_pixel_of_every_depth_in_range(
    cameras: tuple[Camera, Camera],
) -> None:
    """Points on one left ray at 40-400 m project within a step of the returned curve; the
    curve ends where the depth range does."""
    left, right = cameras
    uv = (900.0, 500.0)
    curve = epipolar_segment_px(left, right, uv, (40.0, 400.0), step_px=2.0)
    assert curve.shape[1] == 2 and len(curve) > 10
    xn = np.append(normalized_from_pixels(left, np.array([uv]))[0], 1.0)  # undistorted
    for z in (40.0, 90.0, 400.0):
        X = left.center_gcs + left.R.T @ (z * xn)
        uv_r = project(right, X[None])[0]
        assert float(np.min(np.linalg.norm(curve - uv_r, axis=1))) <= 2.0 + 1e-6  # a step
    X_far = left.center_gcs + left.R.T @ (2000.0 * xn)  # beyond the range: off the curve's end
    assert float(np.min(np.linalg.norm(curve - project(right, X_far[None])[0], axis=1))) > 2.0
    with pytest.raises(ValueError, match="near < far"):
        epipolar_segment_px(left, right, uv, (400.0, 40.0))


def test_shifted_across_moves_the_whole_curve_across_itself(
    cameras: tuple[Camera, Camera],
) -> None:
    """The right camera shifted by 1.5 px across the curve of a left pixel: every point of
    the curve moves 1.5 px along its normal and none along it; a back-projected pixel keeps
    its ray when moved with the shift (the back curves move with it); 0 px is the camera."""
    left, right = cameras
    uv, depths = (900.0, 500.0), (40.0, 400.0)
    moved = shifted_across(left, right, uv, depths, 1.5)
    before = epipolar_segment_px(left, right, uv, depths, step_px=8.0)
    after = epipolar_segment_px(left, moved, uv, depths, step_px=8.0)
    chord = before[-1] - before[0]
    normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
    shift = after[0] - before[0]
    assert shift @ normal == pytest.approx(1.5, abs=1e-6)
    assert abs(shift @ (chord / np.linalg.norm(chord))) < 1e-6
    xn = np.append(normalized_from_pixels(left, np.array([uv]))[0], 1.0)
    for z in (40.0, 150.0, 400.0):  # each depth's pixel moves by the same 1.5 px
        X = left.center_gcs + left.R.T @ (z * xn)
        d = project(moved, X[None])[0] - project(right, X[None])[0]
        assert d == pytest.approx(1.5 * normal, abs=1e-6)
    ray = normalized_from_pixels(right, np.array([[1000.0, 400.0]]))
    ray_moved = normalized_from_pixels(moved, np.array([[1000.0, 400.0]]) + 1.5 * normal)
    assert ray_moved == pytest.approx(ray, abs=1e-9)
    assert shifted_across(left, right, uv, depths, 0.0) is right
