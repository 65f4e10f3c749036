"""Drift re-registration: the small rotation of a camera about its optical centre between frames.

A dome that recalls a preset lands within about 0.1 deg of where it was calibrated. Between
the calibration's reference frame and a current frame, static background then moves by the
homography H = K R_delta K^-1 whatever its depth (a rotation about the optical centre has no
parallax), where R_delta takes reference camera-frame coordinates to current ones:
x_cam_cur = R_delta @ x_cam_ref (camera frame: x right, y down, z forward; pixels as OpenCV).

`estimate_rotation` tracks textured corners of the reference frame into the current one
(Shi-Tomasi corners, pyramidal Lucas-Kanade seeded by phase correlation, forward-backward
check), undistorts them, finds the rotation most corners agree on by RANSAC over 2-point
rotations (moving objects and swaying trees drop out), refines it by Gauss-Newton on the
inliers' pixel residuals, and refuses, with a reason, when the answer cannot be trusted.
`correct_extrinsics` applies R_delta to a calibrated camera.

A refusal is not yet a moved camera: rain, fog, night or a covered lens hide the corners a
rotation needs while the dome still points where it did. `check_overview` tells the two
apart on a coarse, high-passed copy of both frames (1/8 scale, so rain streaks and sensor
noise average away while hills, roads and trees stay): the reference's structure is found
again within the drift limit (in place), or the current frame has next to no structure left
(flat: nothing says it moved), or neither (the view changed: moved). Images in, arrays out:
no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, normalized_from_pixels

Array = NDArray[np.float64]
Image = NDArray[np.uint8]


@dataclass(frozen=True)
class RegistrationParams:
    """Limits and tuning of `estimate_rotation`; the defaults suit 1920 x 1080 at f ~ 5000 px."""

    max_angle_deg: float = 0.5  # a larger rotation means the camera moved, not preset drift
    max_residual_px: float = 0.5  # RMS pixel residual of the inliers (0.03-0.3 when sound)
    max_sigma_deg: float = 0.002  # 1-sigma of the worst-determined rotation component
    min_inliers: int = 40
    min_inlier_fraction: float = 0.3  # of the tracked corners
    score_px: float = 0.5  # RANSAC scores a hypothesis by its errors truncated here (MSAC)
    inlier_px: float = 1.5  # RANSAC inlier threshold, pixels; the refinement's at most this ...
    min_inlier_px: float = 0.25  # ... and at least this (3 sigma of the inliers' scatter between)
    refine_rounds: int = 5
    scatter_quantile: float = 0.25  # of the inliers' distances, for their scatter (see above)
    max_corners: int = 1500
    min_corner_eig: float = 2e-3  # cv2.cornerMinEigenVal (block 7) a corner needs; sky is ~1e-4
    min_distance_px: int = 12  # between selected corners
    max_forward_backward_px: float = 0.5
    window_px: int = 21  # Lucas-Kanade window side
    pyramid_levels: int = 3
    ransac_hypotheses: int = 300
    seed: int = 0  # RANSAC sampling, so results are reproducible
    # check_overview: ZNCC of the coarse views a hidden but unmoved frame keeps (heavy rain
    # 0.5-0.7, fog 0.8-1.0; a 1 deg move drops it to 0.3, a changed view to < 0.1) ...
    overview_min_zncc: float = 0.4
    # ... and the share of the reference's coarse contrast below which a frame is flat
    # (a dark night, dense fog, a blank picture: 0-0.04; a view of the sky keeps 0.2)
    overview_flat_contrast: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 < self.scatter_quantile < 1.0:
            raise ValueError(f"scatter_quantile must be in (0, 1), got {self.scatter_quantile}")
        if not self.score_px > 0.0:
            raise ValueError(f"score_px must be > 0, got {self.score_px}")


@dataclass(frozen=True)
class Registration:
    """Result of `estimate_rotation`: x_cam_cur = R_delta @ x_cam_ref when `ok`.

    When not `ok`, `reason` says why; `R_delta` and `angle_deg` then hold the best estimate
    there was (identity and nan when there was none).
    """

    ok: bool
    reason: str
    R_delta: Array
    angle_deg: float
    residual_px: float  # RMS over inliers of |observed - predicted| pixel distance
    inliers: int
    tracked: int  # corners tracked both ways
    sigma_deg: float  # 1-sigma of the worst-determined rotation component
    # refused because a soundly determined rotation exceeds max_angle_deg: a measured move,
    # not a frame that could not be registered
    moved: bool = False


def rotation_homography(K: Array, R_delta: Array) -> Array:
    """Homography H = K R_delta K^-1 mapping ideal reference pixels to ideal current pixels.

    >>> K = np.array([[1000.0, 0, 500], [0, 1000, 400], [0, 0, 1]])
    >>> rotation_homography(K, np.eye(3)).tolist() == np.eye(3).tolist()
    True
    """
    H: Array = K @ R_delta @ np.linalg.inv(K)
    return H


def rotation_angle_deg(R: Array) -> float:
    """Angle in degrees of a rotation matrix.

    >>> round(rotation_angle_deg(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])), 9)
    90.0
    """
    c = (float(np.trace(R)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def correct_extrinsics(camera: Camera, R_delta: Array) -> Camera:
    """The camera after rotating about its optical centre: R' = R_delta R, t' = R_delta t (GCS).

    >>> cam = Camera(K=np.eye(3), t=np.array([0.0, 0.0, 5.0]))
    >>> turned = correct_extrinsics(cam, np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]))
    >>> np.allclose(turned.center_gcs, cam.center_gcs)
    True
    """
    R_delta = np.asarray(R_delta, dtype=np.float64)
    return camera.with_pose(R_delta @ camera.R, R_delta @ camera.t)


def _gray(image: NDArray[np.generic], what: str) -> Image:
    """An 8-bit single-channel view of an image (BGR or gray; floats are clipped to 0..255)."""
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        arr = cv2.cvtColor(
            arr.astype(np.uint8) if arr.dtype != np.uint8 else arr,
            cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY,
        )
    if arr.ndim != 2:
        raise ValueError(f"{what}: expected a gray or BGR image, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(np.nan_to_num(arr.astype(np.float64)), 0, 255).astype(np.uint8)
    out: Image = np.ascontiguousarray(arr)
    return out


def _refusal(
    reason: str,
    R: Array | None = None,
    residual_px: float = math.nan,
    inliers: int = 0,
    tracked: int = 0,
    sigma_deg: float = math.nan,
) -> Registration:
    R_out = np.eye(3) if R is None else R
    angle = math.nan if R is None else rotation_angle_deg(R)
    return Registration(False, reason, R_out, angle, residual_px, inliers, tracked, sigma_deg)


_COARSE_SCALE = 4


@dataclass(frozen=True, eq=False)
class ReferenceFeatures:
    """What registration needs of a reference frame, computed once and reused every cycle.

    The reference does not change between cycles, so its gray image, and its corners are
    prepared once (`prepare_reference`) instead of per capture.
    """

    gray: Image
    corners: NDArray[np.float32]  # (N, 1, 2) reference pixels
    coarse: NDArray[np.float32]  # downscaled gray for the phase-correlation seed
    window: NDArray[np.float32]
    params: RegistrationParams
    overview: NDArray[np.float32]  # 1/8 scale, high-passed (`check_overview`)


def _coarse(gray: Image) -> NDArray[np.float32]:
    small = cv2.resize(
        gray, None, fx=1 / _COARSE_SCALE, fy=1 / _COARSE_SCALE, interpolation=cv2.INTER_AREA
    )
    out: NDArray[np.float32] = small.astype(np.float32)
    return out


def prepare_reference(
    reference: NDArray[np.generic],
    mask: NDArray[np.generic] | None = None,
    params: RegistrationParams | None = None,
) -> ReferenceFeatures:
    """Gray image and corners of a reference frame (mask nonzero = usable)."""
    p = params if params is not None else RegistrationParams()
    ref = _gray(reference, "reference")
    m = None
    if mask is not None:
        m = _gray(
            np.asarray(mask).astype(np.uint8) * 255 if np.asarray(mask).dtype == bool else mask,
            "mask",
        )
        if m.shape != ref.shape:
            raise ValueError(f"mask is {m.shape}, frames are {ref.shape}")
    eig = cv2.cornerMinEigenVal(ref, 7, ksize=3)
    usable = (eig > p.min_corner_eig).astype(np.uint8)
    if m is not None:
        usable &= (m > 0).astype(np.uint8)
    found = cv2.goodFeaturesToTrack(
        ref, p.max_corners, 1e-4, p.min_distance_px, mask=usable, blockSize=7
    )
    corners = (
        np.zeros((0, 1, 2), np.float32)
        if found is None
        else found.reshape(-1, 1, 2).astype(np.float32)
    )
    coarse = _coarse(ref)
    window = np.asarray(
        cv2.createHanningWindow((coarse.shape[1], coarse.shape[0]), cv2.CV_32F), dtype=np.float32
    )
    return ReferenceFeatures(ref, corners, coarse, window, p, _overview(ref))


def _coarse_shift(ref: ReferenceFeatures, cur: Image) -> tuple[float, float]:
    """Whole-image shift (du, dv) of `cur` against the reference in pixels, by phase correlation."""
    (du, dv), _ = cv2.phaseCorrelate(ref.coarse, _coarse(cur), ref.window)
    return float(du) * _COARSE_SCALE, float(dv) * _COARSE_SCALE


def _track(ref: ReferenceFeatures, cur: Image) -> tuple[Array, Array, int]:
    """(reference pixels, current pixels, corners found) of corners tracked both ways."""
    params = ref.params
    if len(ref.corners) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), 0
    p_ref = ref.corners
    du, dv = _coarse_shift(ref, cur)
    guess = p_ref + np.array([du, dv], dtype=np.float32)
    win = (params.window_px, params.window_px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.003)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    levels = params.pyramid_levels
    p_cur, st1, _ = cv2.calcOpticalFlowPyrLK(
        ref.gray,
        cur,
        p_ref,
        guess.copy(),
        winSize=win,
        maxLevel=levels,
        criteria=crit,
        flags=flags,
    )
    p_back, st2, _ = cv2.calcOpticalFlowPyrLK(
        cur,
        ref.gray,
        p_cur,
        p_ref.copy(),
        winSize=win,
        maxLevel=levels,
        criteria=crit,
        flags=flags,
    )
    p_cur, p_back = np.asarray(p_cur), np.asarray(p_back)
    fb = np.linalg.norm((p_back - p_ref).reshape(-1, 2), axis=1)
    h, w = ref.gray.shape
    inside = np.all((p_cur.reshape(-1, 2) >= 0) & (p_cur.reshape(-1, 2) <= [w - 1, h - 1]), axis=1)
    good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < params.max_forward_backward_px)
    good &= inside
    return (
        p_ref.reshape(-1, 2)[good].astype(np.float64),
        p_cur.reshape(-1, 2)[good].astype(np.float64),
        int(len(p_ref)),
    )


def _kabsch(a: Array, b: Array) -> Array:
    """Rotations R (..., 3, 3) minimizing sum |R a_i - b_i|^2 over unit vectors (..., N, 3)."""
    Hm = np.swapaxes(a, -1, -2) @ b  # sum a_i b_i^T
    U, _, Vt = np.linalg.svd(Hm)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(Hm.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R: Array = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    return R


def _predict(K: Array, R: Array, b_ref: Array) -> Array:
    """Ideal pixels (..., N, 2) of rotated reference bearings (N, 3) for rotations (..., 3, 3)."""
    q = b_ref @ np.swapaxes(R, -1, -2)
    x, y = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def _refine(
    K: Array, R: Array, b_ref: Array, uv_cur: Array, iterations: int = 4
) -> tuple[Array, Array]:
    """Gauss-Newton on pixel residuals over a small rotation of the current camera.

    Returns the refined R and the normal matrix J^T J (px^2 per rad^2) at the solution.
    """
    JtJ = np.eye(3)
    for _ in range(iterations):
        q = b_ref @ R.T
        x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        r = (uv_cur - _predict(K, R, b_ref)).ravel()
        f = K[0, 0]
        J = np.empty((2 * len(x), 3))
        J[0::2] = f * np.column_stack([-x * y, 1 + x * x, -y])
        J[1::2] = f * np.column_stack([-(1 + y * y), x * y, x])
        JtJ = J.T @ J
        omega = np.linalg.solve(JtJ, J.T @ r)
        dR, _ = cv2.Rodrigues(omega.reshape(3, 1))
        R = np.asarray(dR, dtype=np.float64) @ R
        if float(np.linalg.norm(omega)) < 1e-12:
            break
    return R, JtJ


def _tight_px(err_px: Array, inl: NDArray[np.bool_], p: RegistrationParams) -> float:
    """The refinement's inlier threshold: 3 sigma of the static corners' scatter, within
    [min_inlier_px, inlier_px].

    Corners on swaying crowns move a fraction of RANSAC's threshold, and kept, they make a
    sound rotation look bad (and, refitted, bend it). In a gust the crowns all move with the
    wind, and where they hold most of the corners their motion would set the median; a lower
    quantile q of the distances (a 2-D Gaussian's is sigma * sqrt(-2 ln(1 - q))) stays the
    static ground's and hills' while they hold more than that share.
    """
    if not inl.any():
        return p.min_inlier_px
    q = p.scatter_quantile
    sigma_axis_px = float(np.quantile(err_px[inl], q)) / math.sqrt(-2.0 * math.log1p(-q))
    return min(p.inlier_px, max(p.min_inlier_px, 3.0 * sigma_axis_px))


def estimate_rotation(
    reference: NDArray[np.generic],
    current: NDArray[np.generic],
    K: Array,
    dist: Array | None = None,
    mask: NDArray[np.generic] | None = None,
    params: RegistrationParams | None = None,
    prepared: ReferenceFeatures | None = None,
) -> Registration:
    """Rotation R_delta (x_cam_cur = R_delta x_cam_ref) between two frames of one camera.

    `K` and `dist` are the camera's intrinsics (pixels; OpenCV's 5 coefficients); `mask`
    (same size, nonzero = usable) marks static background in the reference frame. `prepared`
    (from `prepare_reference` with the same reference, mask and params) saves recomputing it.
    """
    p = params if params is not None else RegistrationParams()
    ref = prepared if prepared is not None else prepare_reference(reference, mask, p)
    cur = _gray(current, "current")
    if ref.gray.shape != cur.shape:
        raise ValueError(f"frames differ in size: {ref.gray.shape} and {cur.shape}")
    K = np.asarray(K, dtype=np.float64)
    cam = Camera(K, np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64))
    uv_ref, uv_cur, found = _track(ref, cur)
    if found < p.min_inliers:
        return _refusal(
            f"featureless frame: {found} textured corners in the reference "
            f"(need {p.min_inliers}); sky only, blank or out of focus?"
        )
    if len(uv_ref) < p.min_inliers:
        return _refusal(
            f"only {len(uv_ref)} of {found} corners could be tracked into the "
            f"current frame (need {p.min_inliers}): the view changed",
            tracked=len(uv_ref),
        )
    xn_ref = normalized_from_pixels(cam, uv_ref)
    xn_cur = normalized_from_pixels(cam, uv_cur)
    b_ref = np.column_stack([xn_ref, np.ones(len(xn_ref))])
    b_ref /= np.linalg.norm(b_ref, axis=1, keepdims=True)
    b_cur = np.column_stack([xn_cur, np.ones(len(xn_cur))])
    b_cur /= np.linalg.norm(b_cur, axis=1, keepdims=True)
    ideal_cur = np.column_stack(
        [
            K[0, 0] * xn_cur[:, 0] + K[0, 1] * xn_cur[:, 1] + K[0, 2],
            K[1, 1] * xn_cur[:, 1] + K[1, 2],
        ]
    )
    n = len(b_ref)
    rng = np.random.default_rng(p.seed)
    pairs = rng.integers(0, n, size=(p.ransac_hypotheses, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    hyps = _kabsch(b_ref[pairs], b_cur[pairs])
    err = np.linalg.norm(_predict(K, hyps, b_ref) - ideal_cur, axis=-1)  # (hyps, n)
    # MSAC: the truncated squared error at score_px picks the hypothesis. A count within
    # inlier_px preferred a compromise between the static ground and crowns all moving with
    # a gust (every corner 0.5-0.8 px off) to the ground's own rotation (the crowns 1 px off).
    cost = np.minimum(err, p.score_px) ** 2
    best = int(np.argmin(cost.sum(axis=1)))
    R = hyps[best]
    inl = err[best] < p.inlier_px
    inl = err[best] < _tight_px(err[best], inl, p)  # before the first refit, not after it
    JtJ = np.eye(3)
    for _ in range(p.refine_rounds):
        if inl.sum() < 3:
            break
        R, JtJ = _refine(K, R, b_ref[inl], ideal_cur[inl])
        err_px = np.linalg.norm(_predict(K, R, b_ref) - ideal_cur, axis=1)
        inl = err_px < _tight_px(err_px, inl, p)
    n_in = int(inl.sum())
    res = np.linalg.norm(_predict(K, R, b_ref[inl]) - ideal_cur[inl], axis=1)
    residual = float(np.sqrt(np.mean(res**2))) if n_in else math.nan
    sigma_px = residual / math.sqrt(2.0) if n_in else math.nan  # per axis
    try:
        cov = np.linalg.inv(JtJ) * sigma_px**2
        sigma_deg = math.degrees(math.sqrt(float(np.max(np.linalg.eigvalsh(cov)))))
    except np.linalg.LinAlgError:
        sigma_deg = math.inf
    angle = rotation_angle_deg(R)
    partial = {
        "R": R,
        "residual_px": residual,
        "inliers": n_in,
        "tracked": n,
        "sigma_deg": sigma_deg,
    }
    if n_in < p.min_inliers:
        return _refusal(
            f"only {n_in} of {n} tracked corners agree on one rotation "
            f"(need {p.min_inliers}): the view changed",
            **partial,
        )
    if n_in < p.min_inlier_fraction * n:
        return _refusal(
            f"only {n_in} of {n} tracked corners ({100 * n_in / n:.0f} %) agree on "
            f"one rotation: much of the scene moved",
            **partial,
        )
    if residual > p.max_residual_px:
        return _refusal(
            f"residual {residual:.2f} px exceeds {p.max_residual_px} px: not a "
            f"rotation about the optical centre",
            **partial,
        )
    if sigma_deg > p.max_sigma_deg:
        return _refusal(
            f"rotation poorly determined (1-sigma {sigma_deg:.4f} deg > "
            f"{p.max_sigma_deg} deg): inliers too few or bunched",
            **partial,
        )
    if angle > p.max_angle_deg:
        return replace(
            _refusal(
                f"camera moved: rotation {angle:.3f} deg exceeds the "
                f"{p.max_angle_deg} deg a preset recall may drift",
                **partial,
            ),
            moved=True,
        )
    return Registration(True, "ok", R, angle, residual, n_in, n, sigma_deg)


_OVERVIEW_SCALE = 8
_OVERVIEW_HIGHPASS_SIGMA = 3.0  # overview pixels: removes a fog veil and slow shading


def _overview(gray: Image) -> NDArray[np.float32]:
    small = cv2.resize(
        gray, None, fx=1 / _OVERVIEW_SCALE, fy=1 / _OVERVIEW_SCALE, interpolation=cv2.INTER_AREA
    ).astype(np.float32)
    out: NDArray[np.float32] = small - cv2.GaussianBlur(small, (0, 0), _OVERVIEW_HIGHPASS_SIGMA)
    return out


@dataclass(frozen=True)
class OverviewCheck:
    """Whether a frame that did not register still shows the reference's view in place.

    `zncc` is the best normalized correlation of the coarse views over shifts up to the
    drift limit, found at `shift_px` (full-resolution pixels); `contrast` is the current
    frame's coarse contrast over the reference's.
    """

    zncc: float
    shift_px: tuple[float, float]
    contrast: float
    in_place: bool  # the reference's structure is there, within the drift limit
    flat: bool  # the frame shows next to no structure (nothing says it moved)

    @property
    def hidden(self) -> bool:
        """The view is hidden, not moved: a frame to report as unmeasurable, not a fault."""
        return self.in_place or self.flat

    def describe(self) -> str:
        """One line for logs and cycle notes."""
        if self.in_place:
            what = "the view is in place but hidden (rain, fog, night or a dirty lens?)"
        elif self.flat:
            what = "the frame shows next to no structure (night, dense fog, a covered lens?)"
        else:
            what = "the view does not match its reference within the drift limit"
        return (
            f"{what}: coarse correlation {self.zncc:.2f} at "
            f"({self.shift_px[0]:.0f}, {self.shift_px[1]:.0f}) px, "
            f"contrast {100 * self.contrast:.0f} % of the reference's"
        )


def check_overview(
    reference: ReferenceFeatures, current: NDArray[np.generic], K: Array
) -> OverviewCheck | None:
    """The coarse view of `current` against the reference's (see the module docstring);
    None when the reference itself has no coarse structure to compare."""
    p = reference.params
    ref = reference.overview
    cur = _overview(_gray(current, "current"))
    if cur.shape != ref.shape:
        raise ValueError(f"frames differ in size: {ref.shape} and {cur.shape} (overview)")
    ref_std = float(ref.std())
    if not ref_std > 1e-3:
        return None
    contrast = float(cur.std()) / ref_std
    limit = float(K[0, 0]) * math.tan(math.radians(p.max_angle_deg)) / _OVERVIEW_SCALE
    m = int(math.ceil(limit)) + 1  # one more, so a peak at the limit is seen as beyond it
    h, w = ref.shape
    if h <= 2 * m + 8 or w <= 2 * m + 8:
        return None
    if not float(cur.std()) > 1e-6:
        zncc, dx, dy = 0.0, 0.0, 0.0
    else:
        scores = cv2.matchTemplate(cur, ref[m : h - m, m : w - m], cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(scores)
        zncc, dx, dy = float(best), float(bx - m), float(by - m)
    in_place = zncc >= p.overview_min_zncc and math.hypot(dx, dy) <= limit
    return OverviewCheck(
        zncc,
        (dx * _OVERVIEW_SCALE, dy * _OVERVIEW_SCALE),
        contrast,
        in_place,
        not in_place and contrast < p.overview_flat_contrast,
    )
