"""White pole markers for the pole calibration: sub-pixel centres and their survey ids.

A calibration pole is a thin dark cylinder with short white bands centred on the surveyed
marker points (the paper's "white attachment each 1 m"). Seen from the tower a band is a small
bright bar on a near-vertical dark line, a few pixels across. `measure_marker` takes a rough
position and returns the band centre on the pole axis: the axis comes from the dark pole
itself (edge midpoints row by row above and below the band, a robust line), which the texture
beside the narrow band cannot bias; the position along the axis is the midpoint of the band's
two half-level edges sampled on that line, each edge against the pole level next to it, so a
symmetric blur does not move it. `detect_markers` finds candidates by a white top-hat.

`associate` gives detections their survey ids from an approximate ("nominal") camera, e.g.
the PTZ reading and the focal length of the zoom, whose pose may be off by about half a
degree and whose focal length by a few per cent. Two-point similarity hypotheses between the
projected survey and the detections find the alignment most markers agree on; the camera's
rotation and focal length are then corrected by least squares on the agreeing markers and the
matching is redone with a tight gate, twice. Each pole's markers must then lie on one image
line in the order of their surveyed heights. A marker that is unseen, ambiguous or not
measurable keeps no pixel and gets a reason: nothing is guessed. `propose_survey` does both
images of a pair and returns a `Survey` for staff to review. Images in, arrays out: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from towerwatch.geometry.calibration import rotation_from_vector
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import SIDES, Side, Survey, SurveyPoint

Array = NDArray[np.float64]
Gray = NDArray[np.float32]


@dataclass(frozen=True)
class MarkerParams:
    """Marker geometry (metres), detection thresholds (grey levels) and association limits."""

    band_length_m: float = 0.12  # white band along the pole (the simulator's defaults)
    band_diameter_m: float = 0.08
    pole_diameter_m: float = 0.06
    min_contrast: float = 80.0  # band over the dark pole (top-hat), grey levels
    min_pole_contrast: float = 20.0  # background beside the pole over the pole
    max_pose_error_deg: float = 0.6  # how far the nominal camera's pose may be off
    max_focal_error: float = 0.06  # relative
    align_gate_px: float = 3.0  # inlier distance of the similarity hypotheses
    gate_px: float = 1.0  # final matching distance (widened to 4x the fit's RMS if larger)
    min_matches: int = 6  # fewer associated markers in an image: refuse it
    min_match_fraction: float = 0.6  # of the markers predicted in view; fewer: refuse
    max_residual_px: float = 0.5  # RMS of the matched markers under the corrected camera
    max_sigma_px: float = 0.3  # a centre less certain than this is not proposed
    min_pole_rows: int = 6  # pole rows (above and below the band) the axis needs


@dataclass(frozen=True)
class MarkerDetection:
    """A measured band: centre (pixels), its 1-sigma (px per axis) and sizes; `problem` if any."""

    uv: tuple[float, float]
    sigma_px: float
    band_length_px: float
    pole_width_px: float
    contrast: float
    problem: str | None = None
    band_width_px: float = math.nan


@dataclass(frozen=True)
class MarkerMatch:
    """One survey marker in one image: its pixel, or None with the reason."""

    id: str
    uv: tuple[float, float] | None
    sigma_px: float | None = None
    reason: str | None = None


@dataclass(frozen=True)
class Association:
    """Matches of one image, the corrected nominal camera and the fit's diagnostics."""

    matches: tuple[MarkerMatch, ...]
    camera: Camera  # the nominal camera with its rotation and focal length corrected
    rotation_deg: float  # size of the rotation correction
    focal_scale: float  # corrected / nominal focal length
    residual_rms_px: float  # robust RMS distance of the matched markers, corrected camera
    detections: int

    def found(self) -> int:
        """How many survey markers got a pixel."""
        return sum(m.uv is not None for m in self.matches)


@dataclass(frozen=True)
class Unresolved:
    """A marker left without a pixel in one image, and why."""

    id: str
    side: Side
    reason: str


@dataclass(frozen=True)
class ProposedSurvey:
    """A survey proposed from a calibration pair, with what is left for staff to resolve."""

    survey: Survey
    unresolved: tuple[Unresolved, ...]
    associations: dict[str, Association]
    centroid_sigma_px: float  # median 1-sigma (per axis) of the proposed centres


# ---------------------------------------------------------------------------------------------
# Images


def gray_image(image: NDArray[np.generic]) -> Gray:
    """A float32 single-channel copy of a gray, BGR or BGRA 8-bit image."""
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if arr.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        arr = cv2.cvtColor(arr.astype(np.uint8, copy=False), code)
    elif arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2 or arr.size == 0:
        raise InputError(f"expected a gray or colour image, got an array of shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def check_image(gray: Gray, image_size: tuple[int, int], what: str) -> None:
    """InputError naming the image when it has the wrong size or is blank or overexposed."""
    h, w = gray.shape
    if (w, h) != tuple(image_size):
        raise InputError(
            f"{what} is {w}x{h}, expected {image_size[0]}x{image_size[1]} (the nominal "
            "calibration's size)"
        )
    if float(np.mean(gray >= 250.0)) > 0.5:
        raise InputError(f"{what} is overexposed (over half the pixels saturated)")
    if float(np.mean(gray <= 5.0)) > 0.5:
        raise InputError(f"{what} is underexposed (over half the pixels black)")
    if float(np.std(gray)) < 2.0 or float(np.ptp(gray)) < 20.0:
        raise InputError(f"{what} is blank (no contrast): no markers can be seen")


# ---------------------------------------------------------------------------------------------
# Measuring one band


def _crossing(p: Array, i: int, step: int, level: float, rising: bool) -> float | None:
    """Sub-pixel index where p crosses `level` walking from i by `step` (linear interpolation).

    `rising`: p starts below the level (dark core) and the crossing is where it rises above.
    """
    n = len(p)

    def beyond(x: float) -> bool:
        return x > level if rising else x < level

    while 0 <= i + step < n and not beyond(float(p[i + step])):
        i += step
    if not 0 <= i + step < n:
        return None
    a, b = float(p[i]), float(p[i + step])
    frac = 0.5 if a == b else (level - a) / (b - a)
    return i + step * min(max(frac, 0.0), 1.0)


def _sample(p: Array, x: float) -> float:
    """Linear interpolation of p at fractional index x (clamped)."""
    return float(np.interp(x, np.arange(len(p)), p))


def _row_centre(
    g: Gray, v: int, u: float, half: int, min_contrast: float
) -> tuple[float, float] | None:
    """(centre u, width) of the dark pole strip in image row v near u, or None if not clean."""
    W = g.shape[1]
    iu = int(round(u))
    u0, u1 = iu - half - 5, iu + half + 5
    if u0 < 0 or u1 >= W:
        return None
    p = g[v, u0 : u1 + 1].astype(np.float64)
    c = iu - u0
    ic = c - 1 + int(np.argmin(p[c - 1 : c + 2]))
    lo = float(np.mean(np.sort(p[c - half : c + half + 1])[:2]))
    crude = 0.5 * (lo + float(np.median(np.r_[p[:3], p[-3:]])))
    el, er = _crossing(p, ic, -1, crude, True), _crossing(p, ic, 1, crude, True)
    if el is None or er is None or el < 2.5 or er > len(p) - 3.5:
        return None
    bl = 0.5 * (_sample(p, el - 1.5) + _sample(p, el - 2.0))  # background right beside it
    br = 0.5 * (_sample(p, er + 1.5) + _sample(p, er + 2.0))
    if min(bl, br) - lo < min_contrast:
        return None
    el = _crossing(p, ic, -1, 0.5 * (lo + bl), True)
    er = _crossing(p, ic, 1, 0.5 * (lo + br), True)
    if el is None or er is None:
        return None
    return u0 + 0.5 * (el + er), er - el


def _walk_pole(
    g: Gray, u: float, v: int, step: int, max_rows: int, half: int, min_contrast: float
) -> tuple[list[int], list[float], list[float]]:
    """Pole rows walking away from the band: (rows, centres, widths) until the pole is lost."""
    rows: list[int] = []
    us: list[float] = []
    widths: list[float] = []
    misses = 0
    for k in range(max_rows):
        vk = v + step * k
        if not 0 <= vk < g.shape[0]:
            break
        r = _row_centre(g, vk, u, half, min_contrast)
        if r is None or abs(r[0] - u) > (1.0 if rows else 2.5):  # the start may be off
            misses += 1
            if misses >= 2:
                break
            continue
        misses = 0
        rows.append(vk)
        us.append(r[0])
        widths.append(r[1])
        u = r[0]
    return rows, us, widths


def _robust_line(v: Array, u: Array, v0: float) -> tuple[Array, float, int]:
    """u = a + b (v - v0) by least squares with 3-sigma clipping: ((a, b), row sigma, rows)."""
    A = np.column_stack([np.ones_like(v), v - v0])
    keep = np.ones(len(v), dtype=bool)
    coef = np.zeros(2)
    s = 0.0
    for _ in range(4):
        coef = np.asarray(np.linalg.lstsq(A[keep], u[keep], rcond=None)[0], dtype=np.float64)
        res = u - A @ coef
        s = float(1.4826 * np.median(np.abs(res[keep]))) + 1e-3
        new = np.abs(res) < 3.0 * s + 0.05
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return coef, s, int(keep.sum())


def _axis_profile(g: Gray, coef: Array, v0: float, rows: Array) -> Array:
    """Mean grey level along the pole axis (u = a + b (v - v0)) over the core +-0.5 px."""
    u = coef[0] + coef[1] * (rows - v0)
    xs = np.clip(u[:, None] + np.array([-0.5, 0.0, 0.5]), 0.0, g.shape[1] - 1.001)
    i = xs.astype(np.intp)
    a = xs - i
    r = rows.astype(np.intp)[:, None]
    vals = g[r, i] * (1.0 - a) + g[r, i + 1] * a
    out: Array = vals.mean(axis=1)
    return out


def _band_extent(p: Array, i0: int, min_contrast: float) -> tuple[int, int, float, float] | None:
    """(first, last index above half level, band level, pole level) of the band around i0."""
    lo_win = max(i0 - 2, 0)
    imax = lo_win + int(np.argmax(p[lo_win : i0 + 3]))
    lo = float(np.percentile(p, 15))
    hi = float(p[imax])
    if hi - lo < min_contrast:
        return None
    level = 0.5 * (hi + lo)
    top = imax
    while top > 0 and p[top - 1] > level:
        top -= 1
    bot = imax
    while bot < len(p) - 1 and p[bot + 1] > level:
        bot += 1
    if top == 0 or bot == len(p) - 1:
        return None
    inner = p[top + 1 : bot] if bot - top >= 2 else p[top : bot + 1]
    return top, bot, float(np.median(inner)), lo


def _band_middle(g: Gray, u: float, top: int, bot: int, h: float) -> tuple[float, float]:
    """(middle u, width) of the bright band between rows top and bot: half-level crossings."""
    iu, r = int(round(u)), int(math.ceil(h)) + 3
    p = g[top : bot + 1, iu - r : iu + r + 1].mean(axis=0).astype(np.float64)
    i = int(np.argmax(p[r - 2 : r + 3])) + r - 2
    level = 0.5 * (float(p[i]) + float(np.min(p)))
    el, er = _crossing(p, i, -1, level, False), _crossing(p, i, 1, level, False)
    if el is None or er is None:
        return u, math.nan
    return iu - r + 0.5 * (el + er), er - el


def measure_marker(
    gray: Gray, uv: tuple[float, float], band_length_px: float, params: MarkerParams
) -> MarkerDetection:
    """The centre (pixels) of the band near `uv`, on the pole axis; `problem` says if unusable.

    `band_length_px` is the expected band length, within a factor of 1.5 or so.
    """
    H, W = gray.shape
    u0, v0 = float(uv[0]), float(uv[1])
    h = max(float(band_length_px), 2.0)
    pole_px = h * params.pole_diameter_m / params.band_length_m
    half = int(math.ceil(pole_px / 2.0 + 1.0))
    span = int(math.ceil(1.6 * h)) + 6

    def fail(problem: str, uv_f: tuple[float, float] = (u0, v0)) -> MarkerDetection:
        return MarkerDetection(uv_f, math.inf, math.nan, math.nan, 0.0, problem)

    iv = int(round(v0))
    margin = max(half + 8, int(math.ceil(h)) + 6)
    if not (margin <= u0 <= W - margin - 1 and span <= iv < H - span):
        return fail("too close to the image edge")
    rows = np.arange(iv - span, iv + span + 1).astype(np.float64)
    column = _axis_profile(gray, np.array([u0, 0.0]), v0, rows)
    crude = _band_extent(column, span, 0.5 * params.min_contrast)
    if crude is None:
        return fail("no bright band on a dark pole")
    top, bot = int(rows[crude[0]]), int(rows[crude[1]])
    u0, band_w = _band_middle(gray, u0, top, bot, h)  # the seed may be a pixel or two off
    walk = int(math.ceil(3.0 * h))
    up = _walk_pole(gray, u0, top - 3, -1, walk, half, params.min_pole_contrast)
    down = _walk_pole(gray, u0, bot + 3, 1, walk, half, params.min_pole_contrast)
    pv = np.array(up[0] + down[0], dtype=np.float64)
    pu = np.array(up[1] + down[1])
    pw = np.array(up[2] + down[2])
    pole_w = float(np.median(pw)) if len(pw) else math.nan
    # a row where a dark patch touches the pole is wider than the rest: its middle is off
    clean = np.abs(pw - pole_w) <= 0.15 * pole_w + 0.25
    if clean.sum() < params.min_pole_rows:
        return fail("no clean stretch of pole above or below the band (hidden, or another pole)")
    coef, s_row, n_rows = _robust_line(pv[clean], pu[clean], v0)
    if n_rows < params.min_pole_rows:
        return fail("the pole is not straight above and below the band")
    prof = _axis_profile(gray, coef, v0, rows)
    band = _band_extent(prof, span, params.min_contrast)
    if band is None:
        return fail("the band is not brighter than the pole by the minimum contrast")
    i_top, i_bot, hi, _ = band
    mid = (i_top + i_bot) // 2
    et0 = _crossing(prof, mid, -1, 0.5 * (hi + crude[3]), False)
    eb0 = _crossing(prof, mid, 1, 0.5 * (hi + crude[3]), False)
    if et0 is None or eb0 is None or et0 < 2.5 or eb0 > len(prof) - 3.5:
        return fail("the band's ends are not clear")
    lo_t = 0.5 * (_sample(prof, et0 - 1.5) + _sample(prof, et0 - 2.0))  # pole level beside it
    lo_b = 0.5 * (_sample(prof, eb0 + 1.5) + _sample(prof, eb0 + 2.0))
    et = _crossing(prof, mid, -1, 0.5 * (hi + lo_t), False)
    eb = _crossing(prof, mid, 1, 0.5 * (hi + lo_b), False)
    if et is None or eb is None:
        return fail("the band's ends are not clear")
    v_c = float(rows[0]) + 0.5 * (et + eb)
    u_c = float(coef[0] + coef[1] * (v_c - v0))
    length = eb - et
    contrast = hi - max(lo_t, lo_b)
    # per-axis 1-sigma; the floors and the factor (row errors correlate over a few rows) were
    # measured against the truth on rendered frames
    sigma_u = math.hypot(0.028, s_row * math.sqrt(10.0 / n_rows))
    sigma = math.sqrt(0.5 * (sigma_u**2 + 0.04**2))
    problem = None
    ratio = pole_w / length
    expected = params.pole_diameter_m / params.band_length_m
    if not 0.55 * expected <= ratio <= 1.6 * expected:
        problem = f"the pole is {ratio / expected:.1f}x as wide as expected: not one pole"
    elif abs(u_c - u0) > 0.75 * h + 2.0 or abs(v_c - v0) > 0.75 * h + 2.0:
        problem = "the band is not where it was looked for"
    return MarkerDetection((u_c, v_c), sigma, length, pole_w, contrast, problem, band_w)


# ---------------------------------------------------------------------------------------------
# Finding candidates


def detect_markers(
    gray: Gray,
    band_length_px: tuple[float, float],
    params: MarkerParams,
    near_uv: Array | None = None,
    radius_px: float = 0.0,
) -> list[MarkerDetection]:
    """Bands (of length within `band_length_px` = (min, max)) in the image, optionally only
    within `radius_px` of the points `near_uv` (N, 2)."""
    lo, hi = float(band_length_px[0]), float(band_length_px[1])
    k = 2 * int(math.ceil(1.2 * hi)) + 3
    tophat = cv2.morphologyEx(
        gray, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    )
    smooth = cv2.GaussianBlur(tophat, (0, 0), max(0.25 * lo, 0.7))
    m = max(3, 2 * int(0.3 * lo) + 1)
    peaks = (smooth >= cv2.dilate(smooth, np.ones((m, m), np.uint8))) & (
        smooth >= 0.8 * params.min_contrast
    )
    vs, us = np.nonzero(peaks)
    seeds = np.column_stack([us, vs]).astype(np.float64)
    if near_uv is not None:
        near = np.asarray(near_uv, dtype=np.float64).reshape(-1, 2)
        if len(near) == 0 or len(seeds) == 0:
            return []
        d, _ = cKDTree(near).query(seeds, distance_upper_bound=radius_px)
        seeds = seeds[np.isfinite(d)]
    order = np.argsort(-smooth[seeds[:, 1].astype(int), seeds[:, 0].astype(int)])
    out: list[MarkerDetection] = []
    taken = np.zeros(gray.shape, dtype=bool)  # around bands already measured
    reach_v = max(1, int(0.4 * lo))
    for u, v in seeds[order]:
        if taken[int(v), int(u)]:
            continue  # a band already measured from a brighter seed
        det = measure_marker(gray, (u, v), 0.5 * (lo + hi), params)
        if det.problem == "no bright band on a dark pole" or (
            det.problem is None and not 0.7 * lo <= det.band_length_px <= 1.4 * hi
        ):
            continue
        cu, cv = int(round(det.uv[0])), int(round(det.uv[1]))
        if not (0 <= cu < gray.shape[1] and 0 <= cv < gray.shape[0]) or taken[cv, cu]:
            continue
        taken[max(cv - reach_v, 0) : cv + reach_v + 1, max(cu - 1, 0) : cu + 2] = True
        out.append(det)
    return out


# ---------------------------------------------------------------------------------------------
# Association with the survey


def corrected_camera(nominal: Camera, p: Array) -> Camera:
    """The nominal camera turned about its centre by the rotation vector p[:3] (radians, on
    the left: R' = exp([p]x) R) with its focal length scaled by exp(p[3]).

    >>> cam = Camera(np.array([[1000.0, 0, 500], [0, 1000, 400], [0, 0, 1]]), t=[0, 0, 0.0])
    >>> project(corrected_camera(cam, np.array([0, 0, 0, math.log(1.1)])), [[1.0, 0, 10]])
    array([[610., 400.]])
    """
    R = rotation_from_vector(p[:3]) @ nominal.R
    K = nominal.K.copy()
    K[0, :2] *= math.exp(float(p[3]))
    K[1, 1] *= math.exp(float(p[3]))
    return Camera.trusted(K, nominal.dist, R, -R @ nominal.center_gcs)


def _fit_correction(nominal: Camera, X: Array, uv: Array, p0: Array) -> tuple[Array, Array]:
    """(p, residuals (N, 2) px) of the rotation/focal correction that best maps X to uv."""

    def fun(p: Array) -> Array:
        out: Array = (project(corrected_camera(nominal, p), X) - uv).ravel()
        return out

    sol = least_squares(fun, p0, loss="soft_l1", f_scale=0.5, x_scale=1e-3)
    p: Array = sol.x
    return p, fun(p).reshape(-1, 2)


def _farthest_points(P: Array, k: int) -> list[int]:
    """Indices of k well spread rows of P (farthest-point sampling from the most remote)."""
    first = int(np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1)))
    chosen = [first]
    d = np.linalg.norm(P - P[first], axis=1)
    while len(chosen) < min(k, len(P)):
        nxt = int(np.argmax(d))
        if d[nxt] <= 0:
            break
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(P - P[nxt], axis=1))
    return chosen


def _similarity_inliers(
    pred: Array, det: Array, centre: Array, radius: Array, params: MarkerParams, f_px: float
) -> tuple[complex, complex, int] | None:
    """Best image similarity d = m p + T (complex) from two-point hypotheses, with inliers."""
    if len(det) < 2 or len(pred) < 2:
        return None
    tree = cKDTree(det)
    zp = pred[:, 0] + 1j * pred[:, 1]
    zd = det[:, 0] + 1j * det[:, 1]
    zc = complex(centre[0], centre[1])
    anchors = _farthest_points(pred, 6)
    cands = {}
    for a in anchors:  # the 40 nearest detections within reach of each anchor
        near = np.array(tree.query_ball_point(pred[a], float(radius[a])), dtype=np.intp)
        dist = np.abs(zd[near] - zp[a])
        cands[a] = [int(j) for j in near[np.argsort(dist)][:40]]
    spread = float(np.ptp(pred, axis=0).max())
    max_angle = math.radians(params.max_pose_error_deg) + 0.002
    max_shift = f_px * math.tan(math.radians(params.max_pose_error_deg)) + 5.0
    hyps: list[tuple[complex, complex]] = []
    for ia, a in enumerate(anchors):
        for b in anchors[ia + 1 :]:
            dp = zp[b] - zp[a]
            if abs(dp) < 0.25 * spread:
                continue
            for j in cands[a]:
                for k in cands[b]:
                    if j == k:
                        continue
                    m = (zd[k] - zd[j]) / dp
                    if abs(abs(m) - 1.0) > params.max_focal_error + 0.01:
                        continue
                    if abs(math.atan2(m.imag, m.real)) > max_angle:
                        continue
                    T = zd[j] - m * zp[a]
                    if abs(m * zc + T - zc) > max_shift:
                        continue
                    hyps.append((m, T))
    if not hyps:
        return None
    Hm = np.array([h[0] for h in hyps])
    HT = np.array([h[1] for h in hyps])
    moved = Hm[:, None] * zp[None, :] + HT[:, None]
    pts = np.column_stack([moved.real.ravel(), moved.imag.ravel()])
    d, _ = tree.query(pts, distance_upper_bound=params.align_gate_px)
    d = d.reshape(len(hyps), len(pred))
    hit = np.isfinite(d)
    score = hit.sum(axis=1) - 0.01 * np.where(hit, d, 0.0).sum(axis=1) / params.align_gate_px
    best = int(np.argmax(score))
    return complex(Hm[best]), complex(HT[best]), int(hit[best].sum())


def _mutual_matches(pred: Array, det: Array, gate: float) -> list[tuple[int, int]]:
    """(prediction, detection) index pairs that are each other's only partner within gate."""
    if len(pred) == 0 or len(det) == 0:
        return []
    tp, td = cKDTree(pred), cKDTree(det)
    near_p = tp.query_ball_point(det, gate)  # predictions near each detection
    near_d = td.query_ball_point(pred, gate)  # detections near each prediction
    return [(i, ds[0]) for i, ds in enumerate(near_d) if len(ds) == 1 and len(near_p[ds[0]]) == 1]


def _in_image(uv: Array, size: tuple[int, int], margin: float) -> NDArray[np.bool_]:
    w, h = size
    out: NDArray[np.bool_] = (
        (uv[:, 0] >= -margin)
        & (uv[:, 0] <= w - 1 + margin)
        & (uv[:, 1] >= -margin)
        & (uv[:, 1] <= h - 1 + margin)
    )
    return out


def _fmt(uv: Sequence[float]) -> str:
    return f"({uv[0]:.1f}, {uv[1]:.1f})"


def _pole_checks(
    points: Sequence[SurveyPoint],
    uv: list[tuple[float, float] | None],
    reasons: list[str | None],
    sigma: list[float | None],
    cam: Camera,
) -> None:
    """Each pole's matched markers must follow its surveyed heights along one image line."""
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        if p.pole is not None:
            groups.setdefault(p.pole, []).append(i)
    for pole, idx in groups.items():
        have = [i for i in idx if uv[i] is not None]
        if len(have) < 2:
            continue
        have.sort(key=lambda i: points[i].xyz_gcs[2])
        ends = project(cam, np.array([points[have[0]].xyz_gcs, points[have[-1]].xyz_gcs]))
        up = ends[1] - ends[0]
        norm = float(np.hypot(*up))
        if norm < 1e-6:
            continue
        up /= norm
        xy = np.array([uv[i] for i in have], dtype=np.float64)
        s = (xy - ends[0]) @ up
        if np.any(np.diff(s) <= 0):
            for i in have:
                uv[i], sigma[i] = None, None
                reasons[i] = (
                    f"pole {pole}: the bands found are not in the order of the surveyed heights"
                )
            continue
        if len(have) < 3:
            continue
        centre = xy.mean(axis=0)
        direction = np.linalg.svd(xy - centre)[2][0]
        off = (xy - centre) @ np.array([-direction[1], direction[0]])
        for i, o in zip(have, off, strict=True):
            if abs(o) > max(1.0, 5.0 * float(sigma[i] or 0.0)):
                uv[i], sigma[i] = None, None
                reasons[i] = f"{abs(o):.1f} px off the line of pole {pole}'s other markers"


def _pole_hints(
    points: Sequence[SurveyPoint],
    uv: list[tuple[float, float] | None],
    reasons: list[str | None],
    cam: Camera,
    detections: Sequence[MarkerDetection],
) -> None:
    """Tell staff when an unmatched marker's pole carries an unclaimed band near its place.

    A band on the pole's image line between the neighbouring markers but off the predicted
    position usually means a wrong surveyed height; it is named, never taken.
    """
    claimed = {m for m in uv if m is not None}
    free = np.array(
        [d.uv for d in detections if d.problem is None and d.uv not in claimed], dtype=np.float64
    ).reshape(-1, 2)
    if len(free) == 0:
        return
    groups: dict[str, list[int]] = {}
    for i, p in enumerate(points):
        if p.pole is not None:
            groups.setdefault(p.pole, []).append(i)
    for pole, idx in groups.items():
        if len(idx) < 2:
            continue
        idx = sorted(idx, key=lambda i: points[i].xyz_gcs[2])
        X = np.array([points[i].xyz_gcs for i in idx], dtype=np.float64)
        if np.any(depth_m(cam, X) <= 0.5):
            continue
        q = project(cam, X)
        up = q[-1] - q[0]
        length = float(np.hypot(*up))
        if length < 1e-6:
            continue
        up /= length
        normal = np.array([-up[1], up[0]])
        half_gap = 0.5 * length / (len(idx) - 1)
        for k, i in enumerate(idx):
            if uv[i] is not None or not (reasons[i] or "").startswith("no marker found"):
                continue
            rel = free - q[k]
            near = (np.abs(rel @ normal) < 1.5) & (np.abs(rel @ up) < half_gap)
            if near.any():
                j = int(np.argmin(np.where(near, np.abs(rel @ up), np.inf)))
                reasons[i] = (
                    f"{reasons[i]}; a band on pole {pole}'s line lies "
                    f"{float(np.hypot(*rel[j])):.1f} px away at {_fmt(free[j])}: check its "
                    "surveyed height"
                )


def associate(
    detections: Sequence[MarkerDetection],
    points: Sequence[SurveyPoint],
    nominal: Camera,
    image_size: tuple[int, int],
    params: MarkerParams | None = None,
) -> Association:
    """Survey ids for detected bands, from a nominal camera that may be somewhat off.

    InputError when fewer than `params.min_matches` markers can be associated (the nominal
    camera is too far off, or the image is not of the surveyed poles).
    """
    params = params or MarkerParams()
    n = len(points)
    X = np.array([p.xyz_gcs for p in points], dtype=np.float64).reshape(-1, 3)
    front = depth_m(nominal, X) > 0.5 if n else np.zeros(0, dtype=bool)
    good = [d for d in detections if d.problem is None and d.sigma_px <= params.max_sigma_px]
    det_good = np.array([d.uv for d in good], dtype=np.float64).reshape(-1, 2)
    f_px = nominal.focal_px
    centre = nominal.K[:2, 2]
    pred0 = np.full((n, 2), np.nan)
    if front.any():
        pred0[front] = project(nominal, X[front])
    radius = (
        f_px * math.tan(math.radians(params.max_pose_error_deg))
        + params.max_focal_error * np.linalg.norm(pred0 - centre, axis=1)
        + 5.0
    )
    usable = front & _in_image(np.nan_to_num(pred0, nan=-1e9), image_size, 0.0)
    sim = _similarity_inliers(pred0[usable], det_good, centre, radius[usable], params, f_px)
    if sim is None or sim[2] < params.min_matches:
        found = 0 if sim is None else sim[2]
        raise InputError(
            f"only {found} of {int(usable.sum())} survey markers line up with the "
            f"{len(good)} bands found: the nominal camera is off by more than "
            f"{params.max_pose_error_deg:g} deg / {100 * params.max_focal_error:g} % or the "
            "image does not show the surveyed poles"
        )
    m, T, _ = sim
    zp = pred0[:, 0] + 1j * pred0[:, 1]
    moved = m * zp + T
    pred = np.column_stack([moved.real, moved.imag])
    p = np.zeros(4)
    gate = params.align_gate_px
    residual_rms = math.nan
    for _ in range(3):
        ok = np.flatnonzero(front)
        pairs = _mutual_matches(pred[ok], det_good, gate)
        if len(pairs) < params.min_matches:
            raise InputError(
                f"only {len(pairs)} survey markers could be matched while correcting the "
                "nominal camera"
            )
        ii = np.array([ok[a] for a, _ in pairs])
        jj = np.array([b for _, b in pairs])
        p, res = _fit_correction(nominal, X[ii], det_good[jj], p)
        # robust RMS of the distances: a foreign band that slipped into the gate weighs little
        residual_rms = float(np.sqrt(np.median(np.sum(res**2, axis=1)) / math.log(2.0)))
        gate = max(params.gate_px, 4.0 * residual_rms)
        cam = corrected_camera(nominal, p)
        pred = np.full((n, 2), np.nan)
        pred[front] = project(cam, X[front])
    cam = corrected_camera(nominal, p)
    _check_alignment(p, residual_rms, len(pairs), pred, front, image_size, params)
    matches = _final_matches(detections, points, X, front, cam, image_size, gate, params)
    return Association(
        matches=matches,
        camera=cam,
        rotation_deg=math.degrees(float(np.linalg.norm(p[:3]))),
        focal_scale=math.exp(float(p[3])),
        residual_rms_px=residual_rms,
        detections=len(detections),
    )


def _check_alignment(
    p: Array,
    residual_rms: float,
    n_matched: int,
    pred: Array,
    front: NDArray[np.bool_],
    image_size: tuple[int, int],
    params: MarkerParams,
) -> None:
    """Refuse an alignment that may be a wrong one: a regular pole grid can line up with
    itself shifted, but then few markers match, loosely, or the correction is too large."""
    in_view = int(np.sum(front & _in_image(np.nan_to_num(pred, nan=-1e9), image_size, 0.0)))
    hint = "the nominal camera is off by more than the limits or the image is not of the poles"
    if n_matched < params.min_match_fraction * in_view:
        raise InputError(
            f"only {n_matched} of the {in_view} survey markers predicted in view match a band "
            f"(fewer than {100 * params.min_match_fraction:g} %): {hint}"
        )
    if residual_rms > params.max_residual_px:
        raise InputError(
            f"the matched bands fit no camera near the nominal one ({residual_rms:.2f} px RMS, "
            f"limit {params.max_residual_px:g} px): {hint}"
        )
    angle = math.degrees(float(np.linalg.norm(p[:3])))
    scale = math.exp(float(p[3]))
    if angle > 1.25 * params.max_pose_error_deg or abs(scale - 1.0) > 1.25 * params.max_focal_error:
        raise InputError(
            f"the correction found ({angle:.2f} deg, focal x{scale:.3f}) exceeds the limits "
            f"({params.max_pose_error_deg:g} deg, {100 * params.max_focal_error:g} %): {hint}"
        )


def _final_matches(
    detections: Sequence[MarkerDetection],
    points: Sequence[SurveyPoint],
    X: Array,
    front: NDArray[np.bool_],
    cam: Camera,
    image_size: tuple[int, int],
    gate: float,
    params: MarkerParams,
) -> tuple[MarkerMatch, ...]:
    """Each survey marker's pixel under the corrected camera, or why it has none."""
    n = len(points)
    pred = np.full((n, 2), np.nan)
    depth = np.full(n, np.nan)
    if front.any():
        pred[front] = project(cam, X[front])
        depth[front] = depth_m(cam, X[front])
    det_uv = np.array([d.uv for d in detections], dtype=np.float64).reshape(-1, 2)
    tree = cKDTree(det_uv) if len(det_uv) else None
    pred_tree = cKDTree(pred[front]) if front.any() else None
    front_idx = np.flatnonzero(front)
    f_px = cam.focal_px
    uv: list[tuple[float, float] | None] = [None] * n
    sigma: list[float | None] = [None] * n
    reasons: list[str | None] = [None] * n
    for i in range(n):
        if not front[i]:
            reasons[i] = "behind the camera"
            continue
        q = pred[i]
        if not _in_image(q[None], image_size, -2.0)[0]:
            reasons[i] = f"outside the image or on its edge (predicted at {_fmt(q)})"
            continue
        band_px = f_px * params.band_length_m / depth[i]
        sep = max(2.0 * gate, 0.5 * band_px)
        assert pred_tree is not None
        close = [
            points[front_idx[k]].id for k in pred_tree.query_ball_point(q, sep) if front_idx[k] != i
        ]
        if close:
            reasons[i] = (
                f"too close to tell apart from {', '.join(sorted(close))} "
                f"(predicted within {sep:.1f} px)"
            )
            continue
        near = [] if tree is None else tree.query_ball_point(q, gate)
        if not near:
            reasons[i] = f"no marker found within {gate:.1f} px of its predicted position {_fmt(q)}"
            continue
        if len(near) > 1:
            reasons[i] = f"ambiguous: {len(near)} bands within {gate:.1f} px of {_fmt(q)}"
            continue
        det = detections[near[0]]
        if det.problem is not None:
            reasons[i] = f"band found but not measurable: {det.problem}"
            continue
        if det.sigma_px > params.max_sigma_px:
            reasons[i] = f"centre too uncertain ({det.sigma_px:.2f} px)"
            continue
        pole_px = f_px * params.pole_diameter_m / depth[i]
        if abs(det.band_length_px - band_px) > 0.5 + 0.04 * band_px:
            reasons[i] = (
                f"band is {det.band_length_px:.1f} px long, expected {band_px:.1f} px "
                "(partly hidden?)"
            )
            continue
        if abs(det.pole_width_px - pole_px) > 0.6 + 0.1 * pole_px:
            reasons[i] = (
                f"pole is {det.pole_width_px:.1f} px wide, expected {pole_px:.1f} px "
                "(another pole behind it?)"
            )
            continue
        band_w_px = f_px * params.band_diameter_m / depth[i]
        if det.band_width_px > 1.8 * band_w_px:  # a bright patch beside it widens it a little
            reasons[i] = (
                f"band is {det.band_width_px:.1f} px wide, expected {band_w_px:.1f} px "
                "(two bands side by side?)"
            )
            continue
        uv[i] = det.uv
        sigma[i] = det.sigma_px
    _pole_checks(points, uv, reasons, sigma, cam)
    _pole_hints(points, uv, reasons, cam, detections)
    return tuple(MarkerMatch(p.id, uv[i], sigma[i], reasons[i]) for i, p in enumerate(points))


def find_survey_markers(
    image: NDArray[np.generic],
    points: Sequence[SurveyPoint],
    nominal: Camera,
    image_size: tuple[int, int],
    params: MarkerParams | None = None,
    what: str = "image",
) -> Association:
    """Detect the bands near the survey's nominal projections and associate them."""
    params = params or MarkerParams()
    gray = gray_image(image)
    check_image(gray, image_size, what)
    X = np.array([p.xyz_gcs for p in points], dtype=np.float64).reshape(-1, 3)
    depth = depth_m(nominal, X)
    front = depth > 0.5
    if not front.any():
        raise InputError(f"{what}: every surveyed marker is behind the nominal camera")
    pred = project(nominal, X[front])
    lengths = nominal.focal_px * params.band_length_m / depth[front]
    f_px = nominal.focal_px
    reach = f_px * math.tan(math.radians(params.max_pose_error_deg)) + params.max_focal_error * (
        float(np.max(np.linalg.norm(pred - nominal.K[:2, 2], axis=1)))
    )
    lo = float(np.min(lengths)) / (1.0 + params.max_focal_error)
    hi = float(np.max(lengths)) * (1.0 + params.max_focal_error)
    detections = detect_markers(gray, (lo, hi), params, pred, reach + 2.0 * hi + 5.0)
    try:
        return associate(detections, points, nominal, image_size, params)
    except InputError as exc:
        raise InputError(f"{what}: {exc}") from None


def propose_survey(
    left_image: NDArray[np.generic],
    right_image: NDArray[np.generic],
    points: Sequence[SurveyPoint],
    nominal_left: Camera,
    nominal_right: Camera,
    image_size: tuple[int, int],
    params: MarkerParams | None = None,
) -> ProposedSurvey:
    """A survey with the pixels of the markers found in a calibration pair, for review."""
    if not points:
        raise InputError("the survey holds no markers")
    ids = [p.id for p in points]
    if len(set(ids)) != len(ids):
        raise InputError("duplicate marker ids", [i for i in ids if ids.count(i) > 1])
    assoc: dict[str, Association] = {}
    for side, image, cam in (
        ("left", left_image, nominal_left),
        ("right", right_image, nominal_right),
    ):
        assoc[side] = find_survey_markers(image, points, cam, image_size, params, f"{side} image")
    left = {m.id: m for m in assoc["left"].matches}
    right = {m.id: m for m in assoc["right"].matches}
    new_points = tuple(replace(p, uv_left=left[p.id].uv, uv_right=right[p.id].uv) for p in points)
    unresolved = tuple(
        Unresolved(p.id, side, m.reason or "not found")
        for p in points
        for side, m in zip(SIDES, (left[p.id], right[p.id]), strict=True)
        if m.uv is None
    )
    sigmas = [m.sigma_px for a in assoc.values() for m in a.matches if m.sigma_px is not None]
    return ProposedSurvey(
        survey=Survey(image_size, new_points),
        unresolved=unresolved,
        associations=assoc,
        centroid_sigma_px=float(np.median(sigmas)) if sigmas else math.nan,
    )
