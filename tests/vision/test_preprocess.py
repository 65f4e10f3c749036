"""Image pre-processing against rendered truth: averaging, registration, anti-shake, defog."""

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
from towerwatch.sim.scene import PoleGrid, Scene, load_scene
from towerwatch.vision.preprocess import (
    AverageParams,
    DefogParams,
    DenoiseParams,
    NoFrameRegistered,
    PreprocessParams,
    ShiftParams,
    average_frames,
    check_frames,
    dark_channel,
    defog,
    denoise,
    estimate_noise_sigma,
    guided_filter,
    preprocess,
    register_frame,
    stabilise,
)

Image = NDArray[np.uint8]
N_FRAMES = 8
HAZE_M = 300.0
SWAY_DEG = ((0.0, 0.0), (0.012, -0.018), (-0.02, 0.006))  # (pan, tilt) offsets of a burst


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def renderer(demo: Scene) -> Renderer:
    return Renderer(demo)


def _at(demo: Scene, dpan_deg: float = 0.0, dtilt_deg: float = 0.0) -> Camera:
    home = preset_position(demo.left)
    pose = PTZPosition(home.pan_deg + dpan_deg, home.tilt_deg + dtilt_deg, home.zoom)
    return camera_at(demo.left, pose)


@pytest.fixture(scope="module")
def clean(renderer: Renderer, demo: Scene) -> Image:
    """The noise-free frame of the left camera at its preset."""
    return np.asarray(renderer.static_frame(_at(demo)))


@pytest.fixture(scope="module")
def burst(renderer: Renderer, demo: Scene) -> list[Image]:
    """N_FRAMES frames at the preset, each with its own sensor noise (sigma 2 per channel)."""
    cam = _at(demo)
    return [renderer.render(cam, np.random.default_rng(k)) for k in range(N_FRAMES)]


@pytest.fixture(scope="module")
def swayed(renderer: Renderer, demo: Scene) -> tuple[list[Camera], list[Image]]:
    """A burst whose camera sways by SWAY_DEG (first frame at the preset)."""
    cams = [_at(demo, dp, dt) for dp, dt in SWAY_DEG]
    return cams, [renderer.render(c, np.random.default_rng(50 + k)) for k, c in enumerate(cams)]


def _noise(image: Image, truth: Image) -> float:
    return float(np.std(image.astype(np.float64) - truth))


def test_averaging_eight_frames_halves_the_noise(burst: list[Image], clean: Image) -> None:
    single = _noise(burst[-1], clean)
    assert 1.8 < single < 2.2  # the demo's sensor noise, sigma 2
    for method in ("mean", "median", "clipped"):
        avg = average_frames(burst, AverageParams(method=method))
        print(f"\n{method}: noise {single:.2f} -> {_noise(avg, clean):.2f} grey levels")
        assert _noise(avg, clean) <= single / 2.0, method
        assert abs(float(np.mean(avg.astype(np.float64) - clean))) < 0.1  # no bias
    result = preprocess(burst)  # default: anti-shake + clipped mean
    assert result.used == tuple(range(N_FRAMES)) and result.refused == ()
    assert np.abs(result.shifts_px).max() < 0.02  # a static camera does not move
    assert _noise(result.image, clean) <= single / 2.0
    assert 1.6 < result.noise_sigma < 2.4
    assert result.output_noise_sigma == pytest.approx(result.noise_sigma / np.sqrt(N_FRAMES))


def test_robust_averages_drop_a_passer_by(burst: list[Image], clean: Image) -> None:
    """A bright square in one frame of eight: a 1/8 ghost in the mean, gone in the others."""
    frames = [f.copy() for f in burst]
    frames[3][500:540, 900:940] = 255
    region = (slice(500, 540), slice(900, 940))
    ghost = {
        m: float(
            np.mean(
                average_frames(frames, AverageParams(method=m))[region]
                - clean[region].astype(float)
            )
        )
        for m in ("mean", "median", "clipped")
    }
    print(f"\nghost of a one-frame passer-by, grey levels: {ghost}")
    assert ghost["mean"] > 5.0
    assert abs(ghost["median"]) < 1.0 and abs(ghost["clipped"]) < 1.0


def _fourier_shift(image: Image, d_px: tuple[float, float]) -> NDArray[np.float64]:
    """The image with its content moved by d_px = (du, dv), exactly (band-limited)."""
    h, w = image.shape[:2]
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    phase = np.exp(-2j * np.pi * (fx * d_px[0] + fy * d_px[1]))
    return np.real(np.fft.ifft2(np.fft.fft2(image.astype(np.float64)) * phase))


@pytest.mark.parametrize("shift_px", [(0.3, -0.2), (1.25, 0.5), (-2.6, 1.7), (7.4, -3.1)])
def test_registration_recovers_known_subpixel_shifts(
    clean: Image, shift_px: tuple[float, float]
) -> None:
    gray = np.asarray(cv2.cvtColor(clean, cv2.COLOR_BGR2GRAY))[200:800, 400:1400]
    rng = np.random.default_rng(7)
    moved = _fourier_shift(gray, shift_px)
    crop = (slice(30, -30), slice(30, -30))  # away from the wrap-around of the Fourier shift

    def noisy(x: NDArray[np.float64]) -> Image:
        return np.clip(np.rint(x + rng.normal(0, 1.3, x.shape)), 0, 255).astype(np.uint8)

    shift = register_frame(noisy(gray[crop].astype(np.float64)), noisy(moved[crop]))
    assert shift.ok, shift.reason
    err = np.subtract(shift.shift_px, shift_px)
    print(f"\nshift {shift_px}: recovered {np.round(shift.shift_px, 4)}, error {err.round(4)}")
    assert np.abs(err).max() < 0.03
    assert shift.roll_deg == 0.0 and shift.correlation > 0.95


def test_euclidean_registration_recovers_a_small_roll(clean: Image) -> None:
    gray = np.asarray(cv2.cvtColor(clean, cv2.COLOR_BGR2GRAY))
    M = cv2.getRotationMatrix2D((960.0, 540.0), 0.08, 1.0)  # 0.08 deg: 0.75 px at the corners
    M[:, 2] += (0.6, -0.4)
    rolled = np.asarray(cv2.warpAffine(gray, M, (1920, 1080), flags=cv2.INTER_CUBIC), np.uint8)
    crop = (slice(20, -20), slice(20, -20))
    shift = register_frame(gray[crop], rolled[crop], ShiftParams(motion="euclidean"))
    assert shift.ok, shift.reason
    # warpAffine moves content by M: the frame's pixel of a reference pixel x is M x; the
    # registration returns the same map (about the crop's origin)
    assert abs(shift.roll_deg + 0.08) < 0.003
    x_ref = np.array([500.0, 300.0])
    x_frame = M[:, :2] @ (x_ref + 20) + M[:, 2] - 20
    assert np.allclose(shift.warp[:, :2] @ x_ref + shift.warp[:, 2], x_frame, atol=0.03)


def _true_shift(ref: Camera, cur: Camera) -> NDArray[np.float64]:
    """Mean image motion (du, dv) of far points spread over the reference frame."""
    u, v = np.meshgrid(np.linspace(300, 1600, 5), np.linspace(200, 900, 4))
    uv = np.column_stack([u.ravel(), v.ravel()])
    rays = np.linalg.inv(ref.K) @ np.vstack([uv.T, np.ones(len(uv))])
    X = ref.center_gcs[:, None] + ref.R.T @ (rays * 1e5)  # far: pure rotation, no parallax
    motion: NDArray[np.float64] = (project(cur, X.T) - uv).mean(axis=0)
    return motion


def test_anti_shake_returns_the_sway_and_undoes_it(
    swayed: tuple[list[Camera], list[Image]], renderer: Renderer
) -> None:
    cams, frames = swayed
    st = stabilise(frames)
    assert st.used == (0, 1, 2) and st.refused == ()
    truth = np.array([_true_shift(cams[0], c) for c in cams])
    print(
        f"\nsway shifts px: true {truth.round(3).tolist()}, found {st.shifts_px.round(3).tolist()}"
    )
    assert np.abs(st.shifts_px - truth).max() < 0.05
    assert np.abs(truth[1:]).max() > 1.0  # the sway is worth undoing
    reference = np.asarray(renderer.static_frame(cams[0]), np.float64)
    inner = (slice(10, -10), slice(10, -10))
    for k in (1, 2):
        raw = np.abs(frames[k][inner] - reference[inner]).mean()
        fixed = np.abs(st.frames[k][inner] - reference[inner]).mean()
        assert fixed < 0.6 * raw, (k, raw, fixed)
    # the pipeline: averaging after anti-shake beats averaging the swayed frames as they are
    steady = preprocess(frames)
    smeared = preprocess(frames, PreprocessParams(anti_shake=False))
    assert steady.shifts_px.shape == (3, 2) and smeared.shifts == ()
    assert _noise(steady.image[inner], reference[inner].astype(np.uint8)) < 0.7 * _noise(
        smeared.image[inner], reference[inner].astype(np.uint8)
    )
    # an external reference (e.g. the calibration's reference frame) gives the same shifts
    against = stabilise(frames[1:], reference=frames[0])
    assert against.used == (0, 1) and np.abs(against.shifts_px - truth[1:]).max() < 0.05
    # without averaging, the newest frame is brought into the first one's geometry
    newest = preprocess(frames, PreprocessParams(average_frames=False))
    assert newest.used == (2,) and np.allclose(newest.shifts_px, st.shifts_px[2:], atol=1e-6)


def test_frames_that_do_not_register_are_refused(burst: list[Image]) -> None:
    moved = np.roll(burst[1], 120, axis=1)  # a camera that moved, not sway
    other = np.ascontiguousarray(burst[2][::-1, ::-1])  # another view altogether
    st = stabilise([burst[0], moved, other, burst[3]])
    assert st.used == (0, 3)
    reasons = dict(st.refused)
    assert set(reasons) == {1, 2}
    assert "moved" in reasons[1]
    assert reasons[2]  # a reason is given, whichever test failed
    assert not st.shifts[1].ok and not st.shifts[2].ok
    result = preprocess([burst[0], moved, other, burst[3]])
    assert result.used == (0, 3) and dict(result.refused).keys() == {1, 2}
    with pytest.raises(NoFrameRegistered, match="no frame registered"):
        stabilise([moved, other], reference=burst[0])


@pytest.fixture(scope="module")
def bare(demo: Scene, renderer: Renderer) -> tuple[Camera, Image, Image, Image]:
    """Ground, ridges and sky only: (camera, clear, hazy, clear noise-free) frames."""
    scene = dataclasses.replace(
        demo, obstacles=(), conductors=(), check_poles=(), poles=PoleGrid(x_m=(), y_m=())
    )
    hazy_scene = dataclasses.replace(
        scene, appearance=dataclasses.replace(scene.appearance, haze_m=HAZE_M)
    )
    cam = _at(demo)
    clear_r = renderer.with_scene(scene)
    hazy_r = Renderer(hazy_scene)
    return (
        cam,
        clear_r.render(cam, np.random.default_rng(1)),
        hazy_r.render(cam, np.random.default_rng(2)),
        np.asarray(clear_r.static_frame(cam)),
    )


# ground from about 150 m (row 600) to 400 m (row 330) out
GROUND = (slice(330, 600), slice(0, 1920))


def _contrast(image: Image) -> tuple[float, float]:
    """(local RMS contrast, gradient energy) of the ground band's gray, smoothed against noise.

    Local: about a 10 px blur, so the brightening towards the horizon does not count.
    """
    g = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 1.5)
    detail = g - cv2.GaussianBlur(g, (0, 0), 10.0)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
    return float(detail[GROUND].std()), float(np.mean((gx * gx + gy * gy)[GROUND]))


def test_defog_restores_contrast_of_a_hazy_render(
    bare: tuple[Camera, Image, Image, Image],
) -> None:
    _, clear, hazy, clear0 = bare
    c_clear, c_hazy = _contrast(clear), _contrast(hazy)
    print(f"\nlocal RMS contrast, gradient energy: clear {c_clear}, hazy {c_hazy}")
    assert c_hazy[0] < 0.6 * c_clear[0]  # the haze is real
    for ref in (None, clear):
        out = defog(hazy, clear_reference=ref)
        c_out = _contrast(out.image)
        print(
            f"\ndefog ({'classic' if ref is None else 'clear reference'}): RMS contrast "
            f"{c_hazy[0]:.1f} -> {c_out[0]:.1f} (clear {c_clear[0]:.1f}), gradient energy "
            f"{c_hazy[1]:.0f} -> {c_out[1]:.0f} (clear {c_clear[1]:.0f}), A {out.atmosphere_bgr}"
        )
        assert abs(c_out[0] - c_clear[0]) < 0.5 * abs(c_hazy[0] - c_clear[0])
        assert abs(c_out[1] - c_clear[1]) < 0.5 * abs(c_hazy[1] - c_clear[1])
        err_out = np.abs(out.image[GROUND].astype(np.float64) - clear0[GROUND]).mean()
        err_hazy = np.abs(hazy[GROUND].astype(np.float64) - clear0[GROUND]).mean()
        assert err_out < 0.5 * err_hazy
        # the atmospheric light is the haze colour (the horizon sky, BGR 226, 216, 206)
        assert np.allclose(out.atmosphere_bgr, (226, 216, 206), atol=6)
        assert out.transmission.shape == hazy.shape[:2]
        assert 0.1 <= float(out.transmission.min()) and float(out.transmission.max()) <= 1.0


def test_defog_with_a_clear_reference_leaves_a_clear_frame_alone(
    bare: tuple[Camera, Image, Image, Image], burst: list[Image]
) -> None:
    _, clear, _, _ = bare
    again = defog(clear, clear_reference=clear)
    assert np.abs(again.image.astype(np.float64) - clear).mean() < 0.5
    # another noisy frame of the clear view against the reference: still nearly unchanged
    other = defog(burst[0], clear_reference=burst[1])
    change = np.abs(other.image.astype(np.float64) - burst[0]).mean()
    classic = np.abs(defog(burst[0]).image.astype(np.float64) - burst[0]).mean()
    print(f"\nclear frame mean change: with reference {change:.2f}, classic {classic:.1f} levels")
    assert change < 1.5
    assert classic > 10 * change  # why the reference matters: the prior misreads pale ground


def test_denoise_lowers_noise(renderer: Renderer, demo: Scene, clean: Image) -> None:
    noisy_scene = dataclasses.replace(
        demo, appearance=dataclasses.replace(demo.appearance, noise_sigma=8.0)
    )
    noisy = renderer.with_scene(noisy_scene).render(_at(demo), np.random.default_rng(3))
    sigma = estimate_noise_sigma(noisy)
    assert 7.0 < sigma < 9.0
    before = _noise(noisy, clean)
    bil = denoise(noisy)
    assert _noise(bil, clean) < 0.75 * before
    crop = (slice(300, 570), slice(700, 1180))  # non-local means costs ~3 s a full frame
    nlm = denoise(np.ascontiguousarray(noisy[crop]), DenoiseParams(method="nlm", noise_sigma=8.0))
    assert _noise(nlm, clean[crop]) < 0.75 * _noise(noisy[crop], clean[crop])
    print(f"\ndenoise sigma 8: {before:.2f} -> bilateral {_noise(bil, clean):.2f}")


def test_dark_channel_and_guided_filter_on_small_arrays() -> None:
    img = np.full((20, 20, 3), 0.8, np.float32)
    img[10, 10] = (0.8, 0.1, 0.8)
    dark = dark_channel(img, 5)
    assert dark[10, 10] == pytest.approx(0.1) and dark[8, 12] == pytest.approx(0.1)
    assert dark[0, 0] == pytest.approx(0.8)
    guide = np.zeros((40, 40), np.float32)
    guide[:, 20:] = 1.0
    src = guide + np.random.default_rng(0).normal(0, 0.05, guide.shape).astype(np.float32)
    out = guided_filter(guide, src, 4, 1e-3)
    assert np.abs(out - guide).max() < 0.06 and np.std(out - guide) < 0.3 * np.std(src - guide)


def test_bad_input_is_named(burst: list[Image]) -> None:
    frame = burst[0]
    with pytest.raises(ValueError, match="no frames"):
        preprocess([])
    with pytest.raises(ValueError, match="differ in size"):
        preprocess([frame, frame[:-2]])
    with pytest.raises(ValueError, match="uint8"):
        preprocess([frame.astype(np.float32)])
    with pytest.raises(ValueError, match="frame 1 is blank"):
        preprocess([frame, np.zeros_like(frame)])
    with pytest.raises(ValueError, match="sequence of images"):
        check_frames(frame)
    with pytest.raises(ValueError, match="gray .* or BGR"):
        preprocess([np.zeros((100, 100, 4), np.uint8)])
    with pytest.raises(ValueError, match="too small"):
        preprocess([frame[:10, :10]])
    with pytest.raises(ValueError, match="numpy array"):
        average_frames([frame.tolist()])
    with pytest.raises(ValueError, match="differ in size"):
        preprocess([frame], reference=frame[:-2])
    with pytest.raises(ValueError, match="clear_reference"):
        defog(frame, clear_reference=frame[:-2])
    with pytest.raises(ValueError, match="smooth_px"):
        ShiftParams(smooth_px=4)
    with pytest.raises(ValueError, match="method"):
        AverageParams(method="mode")
    with pytest.raises(ValueError, match="omega"):
        DefogParams(omega=0.0)
    with pytest.raises(ValueError, match="method"):
        DenoiseParams(method="wavelet")
