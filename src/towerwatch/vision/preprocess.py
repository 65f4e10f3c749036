"""Image pre-processing before calibration and matching (seed paper §4.4): anti-shake,
registered multi-frame averaging, de-fogging and de-noising, each switchable.

`preprocess(frames, params)` runs, in this order, the steps `PreprocessParams` switches on:

1. Anti-shake (`stabilise`): each frame of a burst is registered to the reference (the first
   frame, or a given reference such as the calibration's reference frame) and warped into its
   geometry. Registration is a whole-image translation (or, `motion="euclidean"`, translation
   plus roll): phase correlation on a 1/4-scale image seeds ECC (`cv2.findTransformECC`) at full
   resolution, which converges to about 0.01 px on textured frames. Every frame is registered
   to the reference, not to its predecessor, so errors do not accumulate along the burst. A
   frame that does not converge, correlates poorly or moved more than `max_shift_px` is
   refused with its reason and left out. Over the few-pixel sway of a tower the motion is a
   rotation about the optical centre, which near the image centre is a translation: at
   f ~ 5000 px the difference from a translation at the image edge is ~3 % of the shift.
2. Averaging (`average_frames`): the scene is static over a second, so averaging N registered
   frames cuts sensor noise by sqrt(N). Methods, the trade-off being noise against smearing of
   whatever moved: "mean" (noise / sqrt(N), but a passer-by leaves a 1/N ghost); "median"
   (robust while a pixel is disturbed in fewer than half the frames, but noise only falls to
   about 1.2 / sqrt(N) for Gaussian noise, N = 8); "clipped" (default: the mean of the samples
   within `clip_k` robust sigmas of the per-pixel median, as quiet as the mean where nothing
   moved and as robust as the median where something did; it also rejects real changes, e.g.
   a light switched on for part of the burst, which then follow the majority of the frames).
   Without averaging, the newest frame (stabilised when anti-shake is on) is the output.
3. De-fogging (`defog`): the dark-channel prior of He et al. (2009) with the transmission
   refined by their guided filter (2010), written with cv2.boxFilter. Averaging comes first
   because de-fogging amplifies noise by 1 / t.
4. De-noising (`denoise`): bilateral filter (~40 ms CPU per 1920 x 1080 frame) or non-local
   means (`cv2.fastNlMeansDenoisingColored`, ~3 s per frame), at a strength set from the noise
   left after the earlier steps. Last, because de-fogging amplifies noise.

What they buy (benchmarks/run_preprocess.py, rendered truth): anti-shake is what keeps
matches and marker centres from silently carrying the sway (2 px off without it); averaging
matters when noise is high (sigma 8: median match error halved, far fewer refusals); defog
does not make ZNCC matches more accurate (ZNCC ignores local contrast) but brings back matches
and marker detections that absolute contrast thresholds refused in fog; denoising did not
help matching or markers. Cost is mostly registration, ~0.1 s CPU a frame.

Frames are uint8 BGR (or gray) arrays of one size. Bad input raises ValueError naming the
problem (no frames, mismatched sizes, not uint8, a blank frame). Images in, arrays out: no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]
F32 = NDArray[np.float32]
Array = NDArray[np.float64]

AverageMethod = Literal["mean", "median", "clipped"]
MotionModel = Literal["translation", "euclidean"]
DenoiseMethod = Literal["bilateral", "nlm"]

MIN_FRAME_STD = 1.0  # grey levels: a frame whose gray std is below this is blank
MIN_SIZE_PX = 32
_NETWORK_MAX_FRAMES = 16  # up to this many frames the median uses a sorting network


@dataclass(frozen=True)
class ShiftParams:
    """Tuning of frame registration (`register_frame`); defaults suit 1920 x 1080 frames."""

    motion: MotionModel = "translation"
    max_shift_px: float = 40.0  # a larger shift is a moved camera, not sway
    min_correlation: float = 0.8  # ECC's correlation coefficient a frame needs (noise lowers it)
    coarse_scale: int = 4  # the phase-correlation seed runs at 1 / coarse_scale
    iterations: int = 30
    eps_px: float = 1e-3  # ECC stops when the update is smaller than this
    smooth_px: int = 5  # ECC's Gaussian pre-filter size (odd; 1: none)

    def __post_init__(self) -> None:
        if self.smooth_px < 1 or self.smooth_px % 2 == 0:
            raise ValueError(f"smooth_px must be odd and >= 1, got {self.smooth_px}")
        if self.coarse_scale < 1 or self.max_shift_px <= 0 or self.iterations < 1:
            raise ValueError("coarse_scale, iterations must be >= 1 and max_shift_px > 0")


@dataclass(frozen=True)
class AverageParams:
    """How `average_frames` combines registered frames (see the module docstring)."""

    method: AverageMethod = "clipped"
    clip_k: float = 3.0  # "clipped": keep samples within clip_k robust sigmas of the median
    min_clip_gray: float = 1.5  # "clipped": never clip closer than this (quantisation)

    def __post_init__(self) -> None:
        if self.method not in ("mean", "median", "clipped"):
            raise ValueError(f"method must be mean, median or clipped, got {self.method!r}")
        if self.clip_k <= 0:
            raise ValueError(f"clip_k must be > 0, got {self.clip_k}")


@dataclass(frozen=True)
class DefogParams:
    """Dark-channel de-fogging (He et al.); defaults follow the paper, scaled to 1920 x 1080.

    `patch_px`: side of the minimum filter of the dark channel (the paper's 15). `omega`: the
    share of the haze removed (0.95 keeps a trace, so distance still reads). `t_min`: floor
    of the transmission, which bounds the noise gain at 1 / t_min. `top_fraction`: the
    atmospheric light is the mean colour of this brightest share of the dark channel (the
    paper takes the single brightest pixel among them; the mean is steadier under noise).
    `guided_radius_px`, `guided_eps`: the guided filter's window radius and regulariser
    (intensities 0..1); the larger eps, the smoother the transmission. `min_reference_gap`:
    with a clear reference, pixels whose reference dark channel is within this of the
    atmospheric light (sky, white paint) carry no haze signal and are left as they are.
    """

    patch_px: int = 15
    omega: float = 0.95
    t_min: float = 0.1
    top_fraction: float = 0.001
    guided_radius_px: int = 40
    guided_eps: float = 1e-3
    min_reference_gap: float = 0.15

    def __post_init__(self) -> None:
        if self.patch_px < 1 or self.guided_radius_px < 1:
            raise ValueError("patch_px and guided_radius_px must be >= 1")
        if not (0.0 < self.omega <= 1.0 and 0.0 < self.t_min < 1.0):
            raise ValueError(
                f"need 0 < omega <= 1 and 0 < t_min < 1, got {self.omega}, {self.t_min}"
            )
        if not 0.0 < self.top_fraction < 1.0 or self.guided_eps <= 0:
            raise ValueError("need 0 < top_fraction < 1 and guided_eps > 0")


@dataclass(frozen=True)
class DenoiseParams:
    """De-noising: method and strength (grey levels of noise per channel; None: estimated).

    Bilateral: range sigma `bilateral_factor` x noise, spatial sigma `bilateral_space_px`.
    Non-local means: h = `nlm_factor` x noise (OpenCV's h, for luminance and colour), 7 px
    templates searched over 21 px.
    """

    method: DenoiseMethod = "bilateral"
    noise_sigma: float | None = None
    bilateral_factor: float = 3.5
    bilateral_space_px: float = 1.5
    nlm_factor: float = 0.7

    def __post_init__(self) -> None:
        if self.method not in ("bilateral", "nlm"):
            raise ValueError(f"method must be bilateral or nlm, got {self.method!r}")
        if self.noise_sigma is not None and not self.noise_sigma >= 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma}")


@dataclass(frozen=True)
class PreprocessParams:
    """Which steps `preprocess` runs (in this order: anti-shake, averaging, defog, denoise),
    and their tuning. The defaults suit a burst of a static view: registered, averaged."""

    average_frames: bool = True
    anti_shake: bool = True
    defog: bool = False
    denoise: bool = False
    shift: ShiftParams = field(default_factory=ShiftParams)
    average: AverageParams = field(default_factory=AverageParams)
    fog: DefogParams = field(default_factory=DefogParams)
    noise: DenoiseParams = field(default_factory=DenoiseParams)


@dataclass(frozen=True)
class FrameShift:
    """Registration of one frame to the reference: frame(W @ [x, y, 1]) ~ reference(x, y).

    `shift_px` (du, dv) is W's translation: the frame shows the reference's content displaced
    by it. When not `ok`, `reason` says why and the numbers hold the best estimate there was.
    """

    ok: bool
    reason: str
    shift_px: tuple[float, float]
    roll_deg: float  # 0 for the translation model
    correlation: float  # ECC's enhanced correlation coefficient (nan when none)
    warp: Array  # 2 x 3: frame pixel from reference pixel


@dataclass(frozen=True)
class Stabilised:
    """Frames of a burst warped into the reference's geometry (anti-shake)."""

    frames: tuple[Image, ...]  # the accepted frames, registered
    used: tuple[int, ...]  # their indices in the input
    shifts: tuple[FrameShift, ...]  # one per frame tried (all, or `only`), in index order
    refused: tuple[tuple[int, str], ...]  # (index, reason) of the frames left out

    @property
    def shifts_px(self) -> Array:
        """(N, 2) estimated (du, dv) of each frame tried against the reference, pixels."""
        return np.array([s.shift_px for s in self.shifts], dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class Defogged:
    """A de-fogged image, the refined transmission (H x W, 0..1) and the atmospheric light."""

    image: Image
    transmission: F32
    atmosphere_bgr: tuple[float, ...]  # 0..255 per channel


@dataclass(frozen=True)
class PreprocessResult:
    """What `preprocess` made of a burst, and which frames it used."""

    image: Image
    used: tuple[int, ...]  # input frames that went into the image
    refused: tuple[tuple[int, str], ...]  # (index, reason) of frames left out
    shifts: tuple[FrameShift, ...]  # anti-shake: every frame (averaging) or the newest; else ()
    noise_sigma: float  # estimated sensor noise of one input frame, grey levels per channel
    output_noise_sigma: float  # expected noise after averaging and defog (before denoise)
    transmission: F32 | None  # when defog ran

    @property
    def shifts_px(self) -> Array:
        """(N, 2) estimated (du, dv) of the frames in `shifts` against the reference, pixels."""
        return np.array([s.shift_px for s in self.shifts], dtype=np.float64).reshape(-1, 2)


class NoFrameRegistered(ValueError):
    """No frame of a burst could be registered to the given reference."""


# --- validation -------------------------------------------------------------------------------


def _check_image(image: object, what: str) -> Image:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{what} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{what} must be gray (H, W) or BGR (H, W, 3), got shape {image.shape}")
    if min(image.shape[:2]) < MIN_SIZE_PX:
        raise ValueError(f"{what} is too small: shape {image.shape}, need {MIN_SIZE_PX} px a side")
    std = float(np.std(_gray(image)[::4, ::4]))
    if std < MIN_FRAME_STD:
        raise ValueError(f"{what} is blank: gray std {std:.2f} < {MIN_FRAME_STD} grey levels")
    out: Image = np.ascontiguousarray(image)
    return out


def check_frames(frames: Sequence[Image]) -> list[Image]:
    """The frames of a burst, validated: uint8, gray or BGR, one size, none blank."""
    if isinstance(frames, np.ndarray) and frames.ndim in (2, 3):
        raise ValueError(
            f"frames must be a sequence of images, got one image array of shape {frames.shape}"
        )
    if len(frames) == 0:
        raise ValueError("no frames: need at least one image")
    out = [_check_image(f, f"frame {i}") for i, f in enumerate(frames)]
    for i, f in enumerate(out[1:], start=1):
        if f.shape != out[0].shape:
            raise ValueError(
                f"frames differ in size: frame 0 is {out[0].shape}, frame {i} {f.shape}"
            )
    return out


def _check_reference(reference: object, frame: Image) -> Image:
    ref = _check_image(reference, "reference")
    if ref.shape != frame.shape:
        raise ValueError(f"reference and frames differ in size: {ref.shape} and {frame.shape}")
    return ref


def _gray(image: Image) -> Image:
    if image.ndim == 2:
        return image
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


# --- registration and anti-shake --------------------------------------------------------------


def _coarse_shift(ref: F32, cur: F32, scale: int) -> tuple[float, float]:
    """Whole-image shift of `cur` against `ref` by phase correlation at 1 / scale, pixels."""
    if scale > 1:
        ref = np.asarray(
            cv2.resize(ref, None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA),
            dtype=np.float32,
        )
        cur = np.asarray(
            cv2.resize(cur, None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA),
            dtype=np.float32,
        )
    window = cv2.createHanningWindow((ref.shape[1], ref.shape[0]), cv2.CV_32F)
    (du, dv), _ = cv2.phaseCorrelate(ref, cur, window)
    return float(du) * scale, float(dv) * scale


def _shift_result(ok: bool, reason: str, W: Array, correlation: float) -> FrameShift:
    roll = math.degrees(math.atan2(float(W[1, 0]), float(W[0, 0])))
    return FrameShift(ok, reason, (float(W[0, 2]), float(W[1, 2])), roll, correlation, W)


def _register_gray(ref: F32, cur: F32, p: ShiftParams) -> FrameShift:
    du, dv = _coarse_shift(ref, cur, p.coarse_scale)
    W0 = np.array([[1.0, 0.0, du], [0.0, 1.0, dv]], dtype=np.float32)
    if math.hypot(du, dv) > p.max_shift_px:
        return _shift_result(
            False,
            f"moved {math.hypot(du, dv):.1f} px (phase correlation) > {p.max_shift_px} px: "
            f"the camera moved, or the frames do not overlap",
            W0.astype(np.float64),
            math.nan,
        )
    motion = cv2.MOTION_TRANSLATION if p.motion == "translation" else cv2.MOTION_EUCLIDEAN
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, p.iterations, p.eps_px)
    mask = np.full(ref.shape, 255, dtype=np.uint8)  # every reference pixel counts
    try:
        cc, W = cv2.findTransformECC(ref, cur, W0.copy(), motion, criteria, mask, p.smooth_px)
    except cv2.error as exc:
        text = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        return _shift_result(
            False, f"registration did not converge: {text}", W0.astype(np.float64), math.nan
        )
    W64 = np.asarray(W, dtype=np.float64)
    shift = math.hypot(float(W64[0, 2]), float(W64[1, 2]))
    if not math.isfinite(shift) or shift > p.max_shift_px:
        return _shift_result(
            False, f"moved {shift:.1f} px > {p.max_shift_px} px: the camera moved", W64, cc
        )
    if cc < p.min_correlation:
        return _shift_result(
            False,
            f"correlation {cc:.3f} < {p.min_correlation} after registration: the view changed "
            f"or the frame is too noisy",
            W64,
            cc,
        )
    return _shift_result(True, "ok", W64, float(cc))


def register_frame(reference: Image, frame: Image, params: ShiftParams | None = None) -> FrameShift:
    """Sub-pixel registration of `frame` to `reference` (pixels; see `FrameShift`)."""
    p = params if params is not None else ShiftParams()
    ref, cur = check_frames([reference, frame])
    return _register_gray(_gray(ref).astype(np.float32), _gray(cur).astype(np.float32), p)


def warp_to_reference(frame: Image, shift: FrameShift, fill: Image | None = None) -> Image:
    """`frame` resampled (bicubic) into the reference's geometry; pixels it does not cover
    keep `fill` (e.g. the reference itself), or replicate the border when none is given."""
    h, w = frame.shape[:2]
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    if fill is None:
        out = cv2.warpAffine(
            frame, shift.warp, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE
        )
        return np.asarray(out, dtype=np.uint8)
    dst = fill.copy()
    cv2.warpAffine(frame, shift.warp, (w, h), dst, flags=flags, borderMode=cv2.BORDER_TRANSPARENT)
    return dst


def _identity_shift(reason: str = "ok") -> FrameShift:
    return FrameShift(True, reason, (0.0, 0.0), 0.0, 1.0, np.array([[1.0, 0, 0], [0, 1.0, 0]]))


def stabilise(
    frames: Sequence[Image],
    params: ShiftParams | None = None,
    reference: Image | None = None,
    only: Sequence[int] | None = None,
) -> Stabilised:
    """Anti-shake: every frame registered to `reference` (default: the first frame) and warped.

    A frame that fails to register is refused (listed with its reason) and left out. The
    strip along the edge that a warped frame does not cover (as wide as its shift) takes the
    first frame's pixels, or with an external reference the frame's own edge pixels
    (replicated), so that an old reference's content does not leak into the burst. `only`
    restricts the work to some frame indices (the others are neither registered nor
    returned). Raises NoFrameRegistered when a reference is given and no frame registers.
    """
    p = params if params is not None else ShiftParams()
    imgs = check_frames(frames)
    external = reference is not None
    ref_img = _check_reference(reference, imgs[0]) if reference is not None else imgs[0]
    ref_gray = _gray(ref_img).astype(np.float32)
    wanted = range(len(imgs)) if only is None else sorted(set(only))
    kept: list[Image] = []
    used: list[int] = []
    shifts: list[FrameShift] = []
    refused: list[tuple[int, str]] = []
    for i in wanted:
        if i == 0 and not external:
            shift = _identity_shift("reference frame")
        else:
            shift = _register_gray(ref_gray, _gray(imgs[i]).astype(np.float32), p)
        shifts.append(shift)
        if not shift.ok:
            refused.append((i, shift.reason))
            continue
        used.append(i)
        if i == 0 and not external:
            kept.append(imgs[i])
        else:  # uncovered edge pixels: the burst's first frame, or the frame's own edge
            kept.append(warp_to_reference(imgs[i], shift, None if external else ref_img))
    if external and not kept:
        reasons = "; ".join(f"frame {i}: {r}" for i, r in refused)
        raise NoFrameRegistered(f"no frame registered to the reference ({reasons})")
    return Stabilised(tuple(kept), tuple(used), tuple(shifts), tuple(refused))


# --- averaging --------------------------------------------------------------------------------


def _sorted_planes(planes: list[Image]) -> list[Image]:
    """The frames sorted per pixel (ascending) by a compare-exchange network (N < ~16)."""
    a = [x.copy() for x in planes]
    n = len(a)
    for i in range(n):
        for j in range(n - 1 - i):
            lo = np.minimum(a[j], a[j + 1])
            np.maximum(a[j], a[j + 1], out=a[j + 1])
            a[j] = lo
    return a


def _median(planes: list[Image]) -> Image:
    """Per-pixel median of the planes (the mean of the middle two for even N, rounded)."""
    n = len(planes)
    if n <= _NETWORK_MAX_FRAMES:
        s = _sorted_planes(planes)
        lo, hi = s[(n - 1) // 2], s[n // 2]
    else:
        st = np.sort(np.stack(planes), axis=0)
        lo, hi = st[(n - 1) // 2], st[n // 2]
    return lo if lo is hi else np.asarray(cv2.addWeighted(lo, 0.5, hi, 0.5, 0.0), np.uint8)


def _u8(x: object, shape: tuple[int, ...]) -> Image:
    out: Image = np.asarray(x, dtype=np.uint8).reshape(shape)
    return out


def average_frames(
    frames: Sequence[Image], params: AverageParams | None = None, noise_sigma: float | None = None
) -> Image:
    """The per-pixel average of registered frames (uint8), by params.method: mean, median, or
    clipped (the mean of the samples within clip_k noise sigmas of the per-pixel median).

    `noise_sigma` (grey levels per channel, one frame) sets the clipping; None: estimated
    from the first frame (`estimate_noise_sigma`).
    """
    p = params if params is not None else AverageParams()
    imgs = check_frames(frames)
    shape = imgs[0].shape
    if len(imgs) == 1:
        return imgs[0].copy()
    planes = [f.reshape(shape[0], -1) for f in imgs]  # (H, W*C): one channel for cv2 masks
    if p.method == "mean":
        acc = np.zeros(planes[0].shape, np.float32)
        for x in planes:
            cv2.accumulate(x, acc)
        return _u8(cv2.convertScaleAbs(acc, alpha=1.0 / len(planes)), shape)
    med = _median(planes)
    if p.method == "median":
        return med.reshape(shape)
    sigma = noise_sigma if noise_sigma is not None else estimate_noise_sigma(imgs[0])
    tau = max(p.clip_k * sigma, p.min_clip_gray)
    acc = np.zeros(planes[0].shape, np.float32)
    count = np.zeros(planes[0].shape, np.uint8)
    for x in planes:
        keep = (cv2.absdiff(x, med) <= tau).astype(np.uint8)
        cv2.accumulate(x, acc, keep)
        count += keep
    mean = cv2.divide(acc, count, dtype=cv2.CV_32F)  # 0 where no sample was kept
    out = np.where(count > 0, mean, med)
    return _u8(cv2.convertScaleAbs(out.astype(np.float32)), shape)


def estimate_noise_sigma(image: Image) -> float:
    """Sensor noise (grey levels, 1-sigma per channel) of one image, by Immerkaer's Laplacian
    difference with a median of absolute values (robust to edges; texture adds ~0.3)."""
    img = _check_image(image, "image")
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)
    r = np.asarray(cv2.filter2D(img, cv2.CV_16S, k), dtype=np.int16)[1:-1:2, 1:-1:2]
    # |kernel| has norm 6 for white noise; every other pixel suffices for the median
    return 1.4826 * float(np.median(np.abs(r))) / 6.0


# --- de-fogging -------------------------------------------------------------------------------


def dark_channel(image01: F32, patch_px: int) -> F32:
    """He's dark channel: the minimum over colour channels and a patch_px square (0..1).

    >>> img = np.full((5, 5, 3), 0.8, np.float32)
    >>> img[2, 2, 1] = 0.25
    >>> dark = dark_channel(img, 3)
    >>> float(dark[1, 1]), float(dark[0, 0])
    (0.25, 0.800000011920929)
    """
    if image01.ndim == 2:
        low = image01
    else:  # pairwise minima of channel views: numpy's reduce over axis 2 is ~20x slower
        low = np.minimum(np.minimum(image01[..., 0], image01[..., 1]), image01[..., 2])
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (patch_px, patch_px))
    return np.asarray(cv2.erode(low, kernel, borderType=cv2.BORDER_REPLICATE), dtype=np.float32)


def guided_filter(guide: F32, src: F32, radius_px: int, eps: float) -> F32:
    """He's guided filter of `src` by a gray `guide` (both H x W float, same units).

    Locally src ~ a * guide + b over (2 radius + 1)^2 windows, a = cov / (var + eps); the
    output follows the guide's edges while smoothing src. Box filters make it O(1) per pixel.
    """
    k = (2 * radius_px + 1, 2 * radius_px + 1)

    def box(x: F32) -> F32:
        return np.asarray(
            cv2.boxFilter(x, cv2.CV_32F, k, borderType=cv2.BORDER_REFLECT), dtype=np.float32
        )

    mean_i, mean_p = box(guide), box(src)
    var_i = box(guide * guide) - mean_i * mean_i
    cov_ip = box(guide * src) - mean_i * mean_p
    a = (cov_ip / (var_i + np.float32(eps))).astype(np.float32)
    b = mean_p - a * mean_i
    out: F32 = box(a) * guide + box(b)
    return out


def _atmosphere(image01: F32, dark: F32, top_fraction: float) -> F32:
    """Mean colour (0..1) of the brightest top_fraction of the dark channel."""
    flat = dark.ravel()
    n = max(1, int(round(top_fraction * flat.size)))
    idx = np.argpartition(flat, flat.size - n)[flat.size - n :]
    pixels = image01.reshape(flat.size, -1)[idx]
    A: F32 = np.maximum(pixels.mean(axis=0), np.float32(1e-3)).astype(np.float32)
    return A


def defog(
    image: Image, params: DefogParams | None = None, clear_reference: Image | None = None
) -> Defogged:
    """De-fogged image by the dark-channel prior with guided-filter refinement.

    Haze model I = J t + A (1 - t). Without a reference, t = 1 - omega dark(I / A) assumes
    haze-free surfaces have a dark channel near 0; surfaces that do not (sky, white paint,
    pale soil) are taken for haze and over-corrected, so even a clear frame changes. With
    `clear_reference` (the same view in clear weather, e.g. the calibration's reference
    frame), t = (1 - dark(I / A)) / (1 - dark(J_ref / A)) measures the haze relative to that
    view: a clear frame is left nearly unchanged, and pixels with no haze signal (reference
    dark channel within min_reference_gap of 1) are left alone. Changed surfaces (a parked
    truck) are mis-corrected locally.
    """
    p = params if params is not None else DefogParams()
    img = _check_image(image, "image")
    I = img.astype(np.float32) / np.float32(255.0)  # noqa: E741 (He's notation)
    dark = dark_channel(I, p.patch_px)
    A = _atmosphere(I, dark, p.top_fraction)
    # min and clipping commute, so clip the (one-channel) dark channel, not the image
    haze_free = 1.0 - np.minimum(dark_channel(I / A, p.patch_px), 1.0)  # t (1 - dark(J / A))
    if clear_reference is None:
        t_raw = 1.0 - p.omega * (1.0 - haze_free)
    else:
        ref = _check_image(clear_reference, "clear_reference")
        if ref.shape != img.shape:
            raise ValueError(f"clear_reference is {ref.shape}, image is {img.shape}")
        R = ref.astype(np.float32) / np.float32(255.0)
        gap = 1.0 - np.minimum(dark_channel(R / A, p.patch_px), 1.0)
        t_rel = np.where(gap > p.min_reference_gap, haze_free / np.maximum(gap, 1e-6), 1.0)
        t_raw = 1.0 - p.omega * (1.0 - np.minimum(t_rel, 1.0))
    guide = I if I.ndim == 2 else np.asarray(cv2.cvtColor(I, cv2.COLOR_BGR2GRAY), np.float32)
    t = guided_filter(guide, t_raw.astype(np.float32), p.guided_radius_px, p.guided_eps)
    t = np.clip(t, p.t_min, 1.0).astype(np.float32)
    A255 = A * np.float32(255.0)
    J = img.astype(np.float32)  # J = (I - A) / t + A in grey levels, in place
    J -= A255
    J /= t if I.ndim == 2 else t[..., None]
    J += A255 + np.float32(0.5)
    out = np.clip(J, 0, 255).astype(np.uint8)
    return Defogged(out, t, tuple(float(a) for a in np.atleast_1d(A255)))


# --- de-noising -------------------------------------------------------------------------------


def denoise(image: Image, params: DenoiseParams | None = None) -> Image:
    """The image de-noised by params.method at a strength set from its noise (grey levels)."""
    p = params if params is not None else DenoiseParams()
    img = _check_image(image, "image")
    sigma = p.noise_sigma if p.noise_sigma is not None else estimate_noise_sigma(img)
    if sigma <= 0:
        return img.copy()
    if p.method == "bilateral":
        d = 2 * math.ceil(2 * p.bilateral_space_px) + 1
        out = cv2.bilateralFilter(img, d, p.bilateral_factor * sigma, p.bilateral_space_px)
    else:
        h = p.nlm_factor * sigma
        if img.ndim == 2:
            out = cv2.fastNlMeansDenoising(img, None, h, 7, 21)
        else:
            out = cv2.fastNlMeansDenoisingColored(img, None, h, h, 7, 21)
    return np.asarray(out, dtype=np.uint8)


# --- the pipeline -----------------------------------------------------------------------------

_MEDIAN_NOISE_FACTOR = 1.2  # noise of an N = 8 median relative to the mean's, Gaussian noise


def preprocess(
    frames: Sequence[Image],
    params: PreprocessParams | None = None,
    reference: Image | None = None,
    clear_reference: Image | None = None,
) -> PreprocessResult:
    """One image from a burst of frames of a static view, by the steps params switches on.

    `reference` (optional) is the frame whose geometry the output takes (anti-shake target;
    default the first frame); `clear_reference` is passed to `defog`.
    """
    p = params if params is not None else PreprocessParams()
    imgs = check_frames(frames)
    if reference is not None:
        _check_reference(reference, imgs[0])
    noise = estimate_noise_sigma(imgs[-1])
    shifts: tuple[FrameShift, ...] = ()
    refused: tuple[tuple[int, str], ...] = ()
    only = None if p.average_frames else [len(imgs) - 1]
    if p.anti_shake and (reference is not None or len(imgs) > 1):
        st = stabilise(imgs, p.shift, reference, only)
        kept, used, shifts, refused = list(st.frames), st.used, st.shifts, st.refused
        if not kept:  # only the newest was asked for and it did not register: fall back
            st = stabilise(imgs, p.shift, reference, [0]) if reference is None else st
            kept, used = list(st.frames), st.used
    else:
        kept = list(imgs) if p.average_frames else [imgs[-1]]
        used = tuple(range(len(imgs))) if p.average_frames else (len(imgs) - 1,)
    if p.average_frames and len(kept) > 1:
        image = average_frames(kept, p.average, noise)
        factor = _MEDIAN_NOISE_FACTOR if p.average.method == "median" else 1.0
        out_noise = noise * factor / math.sqrt(len(kept))
    else:
        image = kept[-1].copy()
        out_noise = noise
    transmission = None
    if p.defog:
        fogless = defog(image, p.fog, clear_reference)
        image, transmission = fogless.image, fogless.transmission
        out_noise = out_noise / max(float(np.median(transmission)), p.fog.t_min)
    if p.denoise:
        strength = p.noise.noise_sigma if p.noise.noise_sigma is not None else out_noise
        image = denoise(image, dataclasses.replace(p.noise, noise_sigma=strength))
    return PreprocessResult(image, tuple(used), refused, shifts, noise, out_noise, transmission)
