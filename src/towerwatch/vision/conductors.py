"""Conductors found in a stereo pair: thin dark lines traced, matched, and a catenary refitted.

The sag of a span changes with conductor temperature and load (metres between a cold night and
a hot afternoon), and every clearance is measured against it. This module measures it from the
cameras' own frames, in two ways:
- `refit_conductor`: from the configured model (surveyed attachments plus a sag). Its image is
  predicted in the left frame, the real line is found across it at samples along the span, each
  found point is matched into the right frame, the points are triangulated and a catenary is
  fitted through the surveyed attachments: the new sag, with its sigma.
- `fit_conductor_from_marks`: from a few left-image points staff marked on the line, with no
  model. Each mark is refined onto the line and matched the same way; the catenary is fitted
  through the attachments if given, else freely (at least three points).

Finding the line across (`_across_line`): a profile is read (bilinear) across the line's
direction at `step_px`; the response at each position is the mean of the two flanks
(`flank_px`) minus the mean of the centre (`core_px`): a dark line on the sky, or on a hill,
peaks there. The best peak is refined by a parabola; a second peak within `ambiguity` of it is
refused (another conductor, an edge), as is a response below `min_contrast` grey levels.

Matching into the right frame (`_match_right`): the left pixel's ray, over the range of
distances the model (or `distance_range_m`) allows, traces the epipolar curve in the right
frame. The line is found along it the same way, then refined across its own direction there,
and the final right pixel is where the epipolar curve crosses that refined line. Where the
line runs nearly along the epipolar curve (`min_angle_deg`), the crossing is ill-defined: the
point is refused, not guessed. The right pixel's sigma grows as 1/sin of that angle.

Refusals carry reasons: "outside" (the point or its search leaves the image), "not_found"
(no line contrast), "ambiguous", "parallel", "outlier" (far from the fitted curve). A refit
with too few points, or whose sag sigma or residual is too large, raises `RefitRefused`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, depth_m, project, rays_gcs
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.errors import GeometryError, InputError
from towerwatch.geometry.triangulation import triangulate

Array = NDArray[np.float64]
Gray = NDArray[np.float32]

OUTSIDE = "outside"
NOT_FOUND = "not_found"
AMBIGUOUS = "ambiguous"
PARALLEL = "parallel"
OUTLIER = "outlier"


class RefitRefused(GeometryError):
    """The conductor could not be measured well enough to replace its model."""


@dataclass(frozen=True)
class LineParams:
    """How lines are found and matched (pixels, grey levels, metres)."""

    step_px: float = 0.25  # profile sampling
    core_px: float = 1.0  # half-width of the line's core in the response
    flank_px: tuple[float, float] = (2.5, 5.0)  # the flanks compared with it
    smooth_px: float = 0.8  # Gaussian pre-smoothing
    min_contrast: float = 6.0  # grey levels the core is darker than its flanks
    ambiguity: float = 0.6  # a rival peak above this share of the best: refused
    search_px: float = 60.0  # half-width of the search across the predicted line
    refine_px: float = 4.0  # half-width of the final search across a found line
    min_angle_deg: float = 15.0  # line vs epipolar curve in the right frame
    max_turn_deg: float = 25.0  # the line's direction, left frame vs right frame (gross only:
    # near the bottom of a far span's V the same line turns by 15 deg between the frames)
    distance_margin: float = 0.25  # the model's ray distance +- this share (right search)
    swing_m: float = 2.0  # ... and wherever the ray is within this of the span's plane
    distance_range_m: tuple[float, float] = (20.0, 800.0)  # without a model
    n_samples: int = 48  # samples along the span (refit)
    margin_px: float = 8.0  # samples this close to the border are skipped

    def __post_init__(self) -> None:
        if not (0 < self.step_px <= 1 and 0 < self.core_px < self.flank_px[0] < self.flank_px[1]):
            raise ValueError("LineParams: need 0 < step <= 1 and core < flank inner < flank outer")
        if not (0 < self.ambiguity < 1 and self.min_contrast > 0 and self.search_px > 0):
            raise ValueError("LineParams: ambiguity in (0, 1), positive contrast and search")
        if not (0 < self.min_angle_deg < 90 and self.n_samples >= 3):
            raise ValueError("LineParams: min_angle_deg in (0, 90) and n_samples >= 3")


@dataclass(frozen=True)
class LineMatch:
    """One conductor point: where it is in both frames, or why it is not used."""

    uv_left: tuple[float, float] | None
    uv_right: tuple[float, float] | None
    sigma_px: float  # 1-sigma of the pair's pixels, isotropic (the larger side)
    angle_deg: float  # between the line and the epipolar curve in the right frame
    contrast: float
    reason: str | None = None  # None: usable

    @property
    def ok(self) -> bool:
        """Matched in both frames and kept."""
        return self.reason is None


@dataclass(frozen=True)
class ConductorFit:
    """A conductor measured from images: the fitted catenary and what it rests on."""

    catenary: Catenary
    sag_m: float
    sigma_sag_m: float  # attached: of the sag; free: of the lowest point's height (see below)
    rms_m: float  # vertical residual of the used points
    points_gcs: Array  # (N, 3) the used points
    matches: tuple[LineMatch, ...] = field(default_factory=tuple)

    @property
    def refused(self) -> dict[str, int]:
        """Count of unused points by reason."""
        out: dict[str, int] = {}
        for m in self.matches:
            if m.reason is not None:
                key = m.reason.split(":", 1)[0]
                out[key] = out.get(key, 0) + 1
        return out


# ---------------------------------------------------------------- finding a line on a profile


def gray_for_lines(image: NDArray[np.generic], params: LineParams = LineParams()) -> Gray:  # noqa: B008
    """Float gray, pre-smoothed; raises InputError on what is not an image."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        a = cv2.cvtColor(a.astype(np.uint8) if a.dtype != np.uint8 else a, cv2.COLOR_BGR2GRAY)
    if a.ndim != 2 or min(a.shape) < 16:
        raise InputError(f"expected a gray or BGR image, got shape {list(np.shape(image))}")
    g = a.astype(np.float32)
    return np.asarray(cv2.GaussianBlur(g, (0, 0), params.smooth_px), dtype=np.float32)


def _sample(gray: Gray, uv: Array) -> Array:
    pts = np.asarray(uv, dtype=np.float32).reshape(-1, 1, 2)
    out = cv2.remap(
        gray, pts[:, :, 0], pts[:, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return np.asarray(out, dtype=np.float64).ravel()


def _inside(gray: Gray, uv: Array, margin: float) -> bool:
    h, w = gray.shape
    u, v = np.asarray(uv, dtype=np.float64).reshape(-1, 2).T
    return bool(
        np.all((u >= margin) & (u <= w - 1 - margin) & (v >= margin) & (v <= h - 1 - margin))
    )


@dataclass(frozen=True)
class _Peak:
    t: float  # position along the profile, px
    contrast: float
    rival: float  # the best response away from the peak
    reason: str | None


def _line_peak(
    profile: Array,
    t: Array,
    params: LineParams,
    allowed: Callable[[float], bool] | None = None,
) -> _Peak:
    """The darkest thin line along a profile sampled at positions t (uniform step).

    `allowed(t)` may rule lines out (the right frame: a line turned otherwise than the left
    one is another conductor); the best and its rivals are then taken among the rest.
    """
    step = float(t[1] - t[0])
    core = max(1, round(params.core_px / step))
    f0, f1 = (max(core + 1, round(f / step)) for f in params.flank_px)
    n = len(profile)
    c = np.cumsum(np.concatenate([[0.0], profile]))

    def mean(lo: NDArray[np.intp], hi: NDArray[np.intp]) -> Array:  # mean of profile[lo:hi]
        return np.asarray((c[hi] - c[lo]) / np.maximum(hi - lo, 1), dtype=np.float64)

    idx = np.arange(f1, n - f1)
    if idx.size < 3:
        return _Peak(math.nan, 0.0, 0.0, OUTSIDE)
    centre = mean(idx - core, idx + core + 1)
    flanks = 0.5 * (mean(idx - f1, idx - f0 + 1) + mean(idx + f0, idx + f1 + 1))
    r = flanks - centre
    local = np.zeros(len(r), dtype=bool)
    local[1:-1] = (r[1:-1] >= r[:-2]) & (r[1:-1] >= r[2:])
    if allowed is not None:
        for i in np.nonzero(local & (r >= params.min_contrast))[0]:
            local[i] = allowed(float(t[idx[i]]))
        if not np.any(local):
            return _Peak(math.nan, float(r.max()), 0.0, NOT_FOUND)
        k = int(np.nonzero(local)[0][np.argmax(r[local])])
    else:
        k = int(np.argmax(r))
    best = float(r[k])
    # Rivals: other local maxima past the core and inner flank (one line's own response is
    # negative there), so a second line a few pixels away (the two branches of a far span's V)
    # counts, whatever its distance.
    away = local & (np.abs(np.arange(len(r)) - k) > core + f0)
    rival = float(r[away].max()) if np.any(away) else 0.0
    if best < params.min_contrast:
        return _Peak(math.nan, best, rival, NOT_FOUND)
    if rival > params.ambiguity * best:
        return _Peak(math.nan, best, rival, AMBIGUOUS)
    if k == 0 or k == len(r) - 1:
        return _Peak(math.nan, best, rival, OUTSIDE)  # at the end of the search
    lo, hi = max(0, k - core), min(len(r), k + core + 1)  # parabola over the core's width
    x = np.arange(lo, hi) - k
    a, b, _ = np.polyfit(x, r[lo:hi], 2)
    off = float(np.clip(-b / (2 * a), -1.0, 1.0)) if a < 0 else 0.0
    return _Peak(float(t[idx[k]] + off * step), best, rival, None)


def _across_line(
    gray: Gray, uv: Array, normal: Array, half_px: float, params: LineParams
) -> tuple[Array | None, _Peak]:
    """The line's centre found across `normal` within +-half_px of uv."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    reach = half_px + params.flank_px[1] + 1.0
    t = np.arange(-reach, reach + params.step_px / 2, params.step_px)
    pts = uv[None, :] + t[:, None] * n[None, :]
    if not _inside(gray, pts, 1.0):
        return None, _Peak(math.nan, 0.0, 0.0, OUTSIDE)
    peak = _line_peak(_sample(gray, pts), t, params)
    if peak.reason is not None:
        return None, peak
    return uv + peak.t * n, peak


def _sigma_across(gray: Gray, uv: Array, normal: Array, peak: _Peak, params: LineParams) -> float:
    """1-sigma of a found centre across the line, px: noise over the response's sharpness."""
    n = normal / np.linalg.norm(normal)
    t = np.arange(-3.0, 3.0 + 1e-9, 0.5)
    flank = _sample(gray, uv[None, :] + (params.flank_px[1] + 2.0 + t[:, None]) * n[None, :])
    noise = max(float(np.std(np.diff(flank))) / math.sqrt(2.0), 0.5)
    # A line of contrast C and width ~2 core: the centre moves ~core * noise / C per profile;
    # the core averages (2 core / step) samples, correlated over the smoothing.
    return max(0.03, params.core_px * noise / max(peak.contrast, 1e-6) / math.sqrt(2.0))


def line_normal(gray: Gray, uv: Array, sigma_px: float = 1.5) -> Array:
    """Unit normal of the line through uv, from the Hessian (dark line: largest curvature)."""
    r = int(math.ceil(3 * sigma_px)) + 2
    u0, v0 = (round(float(c)) for c in uv)
    h, w = gray.shape
    if not (r <= u0 < w - r and r <= v0 < h - r):
        raise InputError(f"point {np.round(uv, 1).tolist()} too close to the image border")
    patch = np.asarray(gray[v0 - r : v0 + r + 1, u0 - r : u0 + r + 1], dtype=np.float64)
    p = cv2.GaussianBlur(patch, (0, 0), sigma_px)
    dvv = p[r + 1, r] - 2 * p[r, r] + p[r - 1, r]
    duu = p[r, r + 1] - 2 * p[r, r] + p[r, r - 1]
    duv = 0.25 * (p[r + 1, r + 1] - p[r + 1, r - 1] - p[r - 1, r + 1] + p[r - 1, r - 1])
    vals, vecs = np.linalg.eigh(np.array([[duu, duv], [duv, dvv]]))
    return np.asarray(vecs[:, int(np.argmax(vals))], dtype=np.float64)


def _normal_at(gray: Gray, uv: Array, fallback: Array) -> Array:
    """The line's normal measured at uv (Hessian), else the one it was searched across."""
    try:
        return line_normal(gray, uv)
    except InputError:
        return fallback


# ---------------------------------------------------------------- the right frame


def _epipolar(
    cam_l: Camera, cam_r: Camera, uv_left: Array, dist_m: tuple[float, float], step_px: float
) -> Array | None:
    """The right-frame epipolar curve of uv_left over ray distances dist_m, uniform in arc."""
    C = cam_l.center_gcs
    ray = rays_gcs(cam_l, uv_left[None, :])[0]
    inv = np.linspace(1.0 / dist_m[0], 1.0 / dist_m[1], 512)
    X = C[None, :] + (1.0 / inv)[:, None] * ray[None, :]
    ahead = depth_m(cam_r, X) > 0.5
    if ahead.sum() < 2:
        return None
    uv = project(cam_r, X[ahead])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(uv, axis=0), axis=1))])
    if arc[-1] < 4.0:
        return None
    s = np.arange(0.0, arc[-1], step_px)
    return np.stack([np.interp(s, arc, uv[:, 0]), np.interp(s, arc, uv[:, 1])], axis=1)


def _crossing(curve: Array, p: Array, tangent: Array) -> Array | None:
    """Where the polyline `curve` crosses the straight line through p along tangent."""
    n = np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
    d = (curve - p[None, :]) @ n
    sign = np.nonzero(np.diff(np.sign(d)) != 0)[0]
    if sign.size == 0:
        return None
    i = int(sign[np.argmin(np.abs(d[sign]))])
    f = d[i] / (d[i] - d[i + 1])
    return np.asarray(curve[i] + f * (curve[i + 1] - curve[i]), dtype=np.float64)


def _turn_deg(a: Array, b: Array) -> float:
    """Angle between two undirected lines' normals, degrees (0-90)."""
    cos = abs(float(a @ b)) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, cos)))


def _match_right(
    gray_r: Gray,
    cal: StereoCalibration,
    uv_left: Array,
    normal_left: Array,
    sigma_left: float,
    dist_m: tuple[float, float],
    params: LineParams,
) -> LineMatch:
    uvl = (float(uv_left[0]), float(uv_left[1]))
    curve = _epipolar(cal.left, cal.right, uv_left, dist_m, params.step_px)
    if curve is None or len(curve) < 16:
        return LineMatch(uvl, None, math.nan, math.nan, 0.0, f"{OUTSIDE}: no epipolar segment")
    h, w = gray_r.shape
    m = params.flank_px[1] + 2
    keep = (curve[:, 0] >= m) & (curve[:, 0] <= w - 1 - m) & (curve[:, 1] >= m)
    keep &= curve[:, 1] <= h - 1 - m
    if keep.sum() < 16:
        return LineMatch(uvl, None, math.nan, math.nan, 0.0, f"{OUTSIDE}: right search off-image")
    curve = curve[keep]
    t = np.arange(len(curve), dtype=np.float64) * params.step_px

    def same_turn(ti: float) -> bool:  # the same conductor turns alike in both frames
        at = curve[min(len(curve) - 1, round(ti / params.step_px))]
        try:
            return _turn_deg(line_normal(gray_r, at), normal_left) <= params.max_turn_deg
        except InputError:
            return False

    peak = _line_peak(_sample(gray_r, curve), t, params, allowed=same_turn)
    if peak.reason is not None:
        return LineMatch(uvl, None, math.nan, math.nan, peak.contrast, f"{peak.reason}: right")
    rough = curve[min(len(curve) - 1, round(peak.t / params.step_px))]
    try:
        normal = line_normal(gray_r, rough)
    except InputError:
        return LineMatch(uvl, None, math.nan, math.nan, peak.contrast, f"{OUTSIDE}: right border")
    tangent_epi = curve[-1] - curve[0]
    tangent_line = np.array([-normal[1], normal[0]])
    cos = abs(float(tangent_epi @ tangent_line)) / float(np.linalg.norm(tangent_epi))
    angle = math.degrees(math.acos(min(1.0, cos)))
    if angle < params.min_angle_deg:
        return LineMatch(
            uvl, None, math.nan, angle, peak.contrast, f"{PARALLEL}: {angle:.0f} deg to epipolar"
        )
    found, fine = _across_line(gray_r, rough, normal, params.refine_px, params)
    if found is None:
        return LineMatch(uvl, None, math.nan, angle, fine.contrast, f"{fine.reason}: right")
    cross = _crossing(curve, found, tangent_line)
    if cross is None:
        return LineMatch(uvl, None, math.nan, angle, fine.contrast, f"{OUTSIDE}: no crossing")
    sigma_r = _sigma_across(gray_r, found, normal, fine, params)
    sin = math.sin(math.radians(angle))
    sigma = max(sigma_left, math.hypot(sigma_r, sigma_left) / sin)
    return LineMatch(uvl, (float(cross[0]), float(cross[1])), sigma, angle, fine.contrast)


# ---------------------------------------------------------------- from a model


def _ray_distance_to(cam: Camera, uv: Array, cat: Catenary) -> float:
    """Distance along the left ray of uv to its closest approach to the catenary, metres."""
    C = cam.center_gcs
    ray = rays_gcs(cam, uv[None, :])[0]
    X = cat.sample(max(64, math.ceil(cat.span_m)))
    along = (X - C[None, :]) @ ray
    miss = np.linalg.norm((X - C[None, :]) - along[:, None] * ray[None, :], axis=1)
    return float(along[int(np.argmin(miss))])


def _distance_window(
    cam: Camera, uv: Array, model: Catenary, params: LineParams
) -> tuple[float, float]:
    """Ray distances the right search covers: near the model, or near the span's plane.

    The model alone is not enough: with the sag off by metres, the ray meets the model at
    another place (a far span's V has two branches), and a search bounded there finds the
    wrong branch. The conductor hangs in its vertical plane give or take a swing, whatever
    its sag, so the window also covers where the ray passes within `swing_m` of that plane.
    """
    r0 = _ray_distance_to(cam, uv, model)
    lo, hi = r0 * (1.0 - params.distance_margin), r0 * (1.0 + params.distance_margin)
    C = cam.center_gcs
    ray = rays_gcs(cam, uv[None, :])[0]
    along = np.append((model.B_gcs - model.A_gcs)[:2], 0.0)
    n = np.array([-along[1], along[0], 0.0]) / np.linalg.norm(along)
    across = float(n @ ray)
    off = float(n @ (C - model.A_gcs))
    far_lo, far_hi = params.distance_range_m
    if abs(across) < 1e-9:
        lo, hi = far_lo, far_hi
    else:
        d = sorted(((-params.swing_m - off) / across, (params.swing_m - off) / across))
        lo, hi = min(lo, d[0]), max(hi, d[1])
    return max(lo, far_lo, 1.0), min(max(hi, lo + 1.0), far_hi)


def trace_model(
    left: NDArray[np.generic],
    right: NDArray[np.generic],
    cal: StereoCalibration,
    model: Catenary,
    params: LineParams = LineParams(),  # noqa: B008 - frozen
    search_px: float | None = None,
) -> list[LineMatch]:
    """Conductor points found across the model's predicted image and matched into the right."""
    gl, gr = gray_for_lines(left, params), gray_for_lines(right, params)
    cam = cal.left
    s = np.linspace(0.0, model.span_m, params.n_samples + 2)[1:-1]
    X = model.point_at(s)
    ds = 0.5 * model.span_m / (params.n_samples + 1)
    ahead = (depth_m(cam, X) > 1.0) & (depth_m(cam, model.point_at(s + ds)) > 1.0)
    out: list[LineMatch] = []
    half = params.search_px if search_px is None else search_px
    for si, Xi, ok in zip(s, X, ahead, strict=True):
        if not ok:
            out.append(LineMatch(None, None, math.nan, math.nan, 0.0, f"{OUTSIDE}: behind"))
            continue
        uv = project(cam, Xi[None, :])[0]
        uv_next = project(cam, model.point_at(si + ds)[None, :])[0]
        tangent = uv_next - uv
        if not _inside(gl, uv[None, :], params.margin_px) or np.linalg.norm(tangent) < 1e-6:
            out.append(LineMatch(None, None, math.nan, math.nan, 0.0, f"{OUTSIDE}: left"))
            continue
        normal = np.array([-tangent[1], tangent[0]]) / np.linalg.norm(tangent)
        found, peak = _across_line(gl, uv, normal, half, params)
        if found is None:
            out.append(LineMatch(None, None, math.nan, math.nan, peak.contrast, f"{peak.reason}"))
            continue
        sigma_l = _sigma_across(gl, found, normal, peak, params)
        window = _distance_window(cam, found, model, params)
        out.append(
            _match_right(gr, cal, found, _normal_at(gl, found, normal), sigma_l, window, params)
        )
    return out


# ---------------------------------------------------------------- fitting


def _fit(name: str, X: Array, attachments: tuple[Array, Array] | None) -> Catenary:
    try:
        if attachments is None:
            return Catenary.fit(name, X)
        return Catenary.fit(name, X, attachments[0], attachments[1])
    except InputError as exc:  # too few points, no spread, an implausible curve
        raise RefitRefused(str(exc)) from None


def _fit_matches(
    name: str,
    cal: StereoCalibration,
    matches: list[LineMatch],
    attachments: tuple[Array, Array] | None,
    min_points: int,
    max_sigma_sag_m: float,
    max_rms_m: float,
) -> ConductorFit:
    ok = [i for i, m in enumerate(matches) if m.ok]
    if len(ok) < min_points:
        raise RefitRefused(
            f"conductor {name!r}: {len(ok)} points matched in both frames; at least "
            f"{min_points} are needed"
        )
    L = np.array([matches[i].uv_left for i in ok], dtype=np.float64)
    R = np.array([matches[i].uv_right for i in ok], dtype=np.float64)
    sig = np.array([matches[i].sigma_px for i in ok])
    try:
        rec = triangulate(cal, L, R, sig)
    except GeometryError as exc:
        raise RefitRefused(f"conductor {name!r}: {exc}") from exc
    keep = np.ones(len(ok), dtype=bool)
    for _ in range(3):  # robust: drop points far off the fitted curve, refit
        cat = _fit(name, rec.X[keep], attachments)
        dz = rec.X[:, 2] - cat.z_at(cat.s_from_gcs(rec.X))
        sz = np.sqrt(np.diag(rec.cov)[2::3])
        scale = max(1.4826 * float(np.median(np.abs(dz[keep]))), 0.02)
        new = np.abs(dz) <= np.maximum(3.0 * scale, 3.0 * sz)
        if np.array_equal(new, keep) or new.sum() < min_points:
            break
        keep = new
    matches = list(matches)
    for j, i in enumerate(ok):
        if not keep[j]:
            m = matches[i]
            matches[i] = LineMatch(
                m.uv_left,
                m.uv_right,
                m.sigma_px,
                m.angle_deg,
                m.contrast,
                f"{OUTLIER}: off the curve",
            )
    if keep.sum() < min_points:
        raise RefitRefused(f"conductor {name!r}: {int(keep.sum())} points agree; need {min_points}")
    cat = _fit(name, rec.X[keep], attachments)
    idx = np.nonzero(keep)[0]

    def sag_of(Xall: Array) -> Array:
        # A free fit's sag hangs from its own extreme points, which move with every point:
        # what it pins down, and what clearance needs, is the height of the lowest point.
        c = _fit(name, Xall[idx], attachments)
        return np.array([c.sag_m if attachments is not None else float(c.lowest_gcs[2])])

    try:
        _, cov = rec.propagate(sag_of)
        sigma_sag = float(np.sqrt(max(cov[0, 0], 0.0)))
    except GeometryError:
        sigma_sag = math.inf
    # Honest sigma: where the points scatter more than their pixel sigmas say (an edge taken
    # for the line, a blur), the scatter counts.
    dz = (rec.X[:, 2] - cat.z_at(cat.s_from_gcs(rec.X)))[keep]
    sz = np.sqrt(np.diag(rec.cov)[2::3])[keep]
    dof = max(int(keep.sum()) - (1 if attachments is not None else 3), 1)
    sigma_sag *= max(1.0, math.sqrt(float(np.sum((dz / sz) ** 2)) / dof))
    rms = float(cat.fit_rms_m) if cat.fit_rms_m is not None else math.nan
    if not sigma_sag <= max_sigma_sag_m:
        raise RefitRefused(
            f"conductor {name!r}: sag {cat.sag_m:.2f} m with sigma {sigma_sag:.2f} m exceeds "
            f"the {max_sigma_sag_m:.2f} m limit ({int(keep.sum())} points, {rms:.2f} m RMS)"
        )
    if not rms <= max_rms_m:
        raise RefitRefused(
            f"conductor {name!r}: points lie {rms:.2f} m RMS off the fitted catenary "
            f"(limit {max_rms_m:.2f} m)"
        )
    return ConductorFit(cat, float(cat.sag_m), sigma_sag, rms, rec.X[keep], tuple(matches))


def refit_conductor(
    left: NDArray[np.generic],
    right: NDArray[np.generic],
    cal: StereoCalibration,
    model: Catenary,
    params: LineParams = LineParams(),  # noqa: B008 - frozen
    min_points: int = 6,
    max_sigma_sag_m: float = 0.5,
    max_rms_m: float = 0.5,
) -> ConductorFit:
    """The model's sag measured again from a pair (attachments kept); RefitRefused if unsure.

    Three passes: `search_px` across the model's prediction, then half and a quarter of it
    across the previous pass's fit, so a sag off by metres is still found and the last pass
    reads the line where it is.
    """
    attachments = (np.asarray(model.A_gcs), np.asarray(model.B_gcs))
    current = model
    for half in (params.search_px, params.search_px / 2):
        found = trace_model(left, right, cal, current, params, search_px=half)
        current = _fit_matches(
            model.name, cal, found, attachments, min_points, math.inf, math.inf
        ).catenary
    last = trace_model(left, right, cal, current, params, search_px=params.search_px / 4)
    return _fit_matches(model.name, cal, last, attachments, min_points, max_sigma_sag_m, max_rms_m)


def fit_conductor_from_marks(
    left: NDArray[np.generic],
    right: NDArray[np.generic],
    cal: StereoCalibration,
    name: str,
    marks_left: Sequence[tuple[float, float]],
    attachments: tuple[Sequence[float], Sequence[float]] | None = None,
    params: LineParams = LineParams(),  # noqa: B008 - frozen
    max_sigma_sag_m: float = 0.5,
    max_rms_m: float = 0.5,
) -> ConductorFit:
    """A conductor fitted to staff marks on the left frame, each refined onto the line.

    With the surveyed `attachments` the catenary passes through them and `sigma_sag_m` is
    the sag's; without, it is fitted freely (span between the extreme points) and
    `sigma_sag_m` is the sigma of its lowest point's height.
    """
    marks = np.asarray(marks_left, dtype=np.float64)
    if marks.ndim != 2 or marks.shape[1] != 2 or not np.all(np.isfinite(marks)):
        raise InputError(f"marks must be finite (N, 2) pixels, got shape {list(marks.shape)}")
    gl, gr = gray_for_lines(left, params), gray_for_lines(right, params)
    matches: list[LineMatch] = []
    for uv in marks:
        if not _inside(gl, uv[None, :], params.margin_px):
            matches.append(LineMatch(None, None, math.nan, math.nan, 0.0, f"{OUTSIDE}: left"))
            continue
        normal = line_normal(gl, uv)
        found, peak = _across_line(gl, uv, normal, params.refine_px, params)
        if found is None:
            matches.append(
                LineMatch(None, None, math.nan, math.nan, peak.contrast, str(peak.reason))
            )
            continue
        sigma_l = _sigma_across(gl, found, normal, peak, params)
        matches.append(
            _match_right(
                gr,
                cal,
                found,
                _normal_at(gl, found, normal),
                sigma_l,
                params.distance_range_m,
                params,
            )
        )
    att = None
    if attachments is not None:
        att = (
            np.asarray(attachments[0], dtype=np.float64),
            np.asarray(attachments[1], dtype=np.float64),
        )
    min_points = 3  # the least a catenary fit takes (through the attachments, or free)
    return _fit_matches(name, cal, matches, att, min_points, max_sigma_sag_m, max_rms_m)


@dataclass(frozen=True)
class ConductorResult:
    """One configured phase measured from a pair, or why not."""

    model: Catenary
    fit: ConductorFit | None
    error: str | None

    def as_dict(self) -> dict[str, object]:
        """The JSON answer of `towerwatch fit-conductors` and the admin API."""
        f = self.fit
        return {
            "name": self.model.name,
            "model_sag_m": self.model.sag_m,
            "sag_m": None if f is None else round(f.sag_m, 4),
            "sigma_sag_m": None if f is None else round(f.sigma_sag_m, 4),
            "rms_m": None if f is None else round(f.rms_m, 4),
            "points_used": 0 if f is None else len(f.points_gcs),
            "refused": {} if f is None else f.refused,
            "error": self.error,
        }


def measure_conductors(
    left: NDArray[np.generic],
    right: NDArray[np.generic],
    cal: StereoCalibration,
    models: Sequence[Catenary],
    marks: Mapping[str, Sequence[tuple[float, float]]] | None = None,
    params: LineParams = LineParams(),  # noqa: B008 - frozen
) -> list[ConductorResult]:
    """Every model refitted from the pair; with `marks`, only the phases marked, from them."""
    out = []
    for model in models:
        if marks is not None and model.name not in marks:
            continue
        try:
            if marks is None:
                fit = refit_conductor(left, right, cal, model, params)
            else:
                attachments = (model.A_gcs.tolist(), model.B_gcs.tolist())
                fit = fit_conductor_from_marks(
                    left, right, cal, model.name, marks[model.name], attachments, params
                )
        except RefitRefused as exc:
            out.append(ConductorResult(model, None, str(exc)))
            continue
        out.append(ConductorResult(model, fit, None))
    return out
